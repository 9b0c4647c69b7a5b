//! The segmentation scenes of a dataset folder (`kreisel train synth`, see [`crate::synth`]) and
//! the loader threads that feed the training thread (thesis figure 6.2).
//!
//! Loader threads decode the PNGs, augment and normalise; each sends its samples through its own
//! bounded queue, and the consumer takes them round-robin, so the order is fixed by the epoch's
//! shuffle (the same seed gives the same batches whatever the thread timing) while decoding
//! runs ahead of training by at most the queues' depth.

use crate::error::{Result, TrainError};
use crate::synth::run::Summary;
use crate::synth::seg::SegSceneRecord;
use crate::synth::{Split, SYNTH_FORMAT_VERSION};
use image::{GrayImage, RgbImage};
use kreisel_hal::fsutil::read_json;
use kreisel_models::classes::{ClassList, BACKGROUND_ID, IGNORE_ID};
use kreisel_models::onnx::{InputSpec, BACKGROUND_NAME};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

/// One scene's files and the classes it holds.
#[derive(Debug, Clone)]
pub struct SceneFiles {
    pub rgb: PathBuf,
    pub labels: PathBuf,
    /// Class ids present in the scene (its record's `class_pixels`): what an informed
    /// evaluation is told, as the robot is told which objects a bin holds.
    pub present: Vec<u8>,
}

/// The segmentation part of a dataset folder.
#[derive(Debug, Clone)]
pub struct SegDataset {
    pub root: PathBuf,
    /// Class names, index = id, background at 0.
    pub classes: Vec<String>,
    pub width: u32,
    pub height: u32,
    pub train: Vec<SceneFiles>,
    pub val: Vec<SceneFiles>,
    /// Labelled pixels per class id in the training scenes (`summary.json`; the background's
    /// is what the classes leave of the scenes' pixels).
    pub train_pixels: Vec<u64>,
}

fn scenes_of(root: &Path, split: Split, expected: u64) -> Result<Vec<SceneFiles>> {
    let dir = root.join("seg").join(split.name());
    let mut out = Vec::with_capacity(expected as usize);
    for i in 0..expected {
        let name = format!("{i:06}");
        let record_path = dir.join("scenes").join(format!("{name}.json"));
        let record: SegSceneRecord = read_json(&record_path)?;
        let files = SceneFiles {
            rgb: dir.join("rgb").join(format!("{name}.png")),
            labels: dir.join("labels").join(format!("{name}.png")),
            present: record.class_pixels.iter().map(|&(c, _)| c).collect(),
        };
        for p in [&files.rgb, &files.labels] {
            if !p.is_file() {
                return Err(TrainError::bad_file(
                    p,
                    "missing: the dataset is incomplete (rerun `kreisel train synth`)",
                ));
            }
        }
        out.push(files);
    }
    Ok(out)
}

/// `DIR/summary.json` of a finished dataset (it is written last), of this format version; the
/// error names the file.
pub fn read_summary(root: &Path) -> Result<Summary> {
    let summary_path = root.join("summary.json");
    if !summary_path.is_file() {
        return Err(TrainError::bad_file(
            &summary_path,
            "missing: not a finished dataset of `kreisel train synth`",
        ));
    }
    let summary: Summary = read_json(&summary_path)?;
    if summary.format_version != SYNTH_FORMAT_VERSION {
        return Err(TrainError::bad_file(
            &summary_path,
            format!(
                "format version {} (this trainer reads version {SYNTH_FORMAT_VERSION}): rebuild it with `kreisel train synth`",
                summary.format_version
            ),
        ));
    }
    Ok(summary)
}

impl SegDataset {
    /// Opens the dataset at `root`: `summary.json` must be there (it is written last) and of
    /// this format version; `classes.json` gives the classes.
    pub fn open(root: &Path) -> Result<Self> {
        let summary = read_summary(root)?;
        let summary_path = root.join("summary.json");
        let classes_path = root.join("classes.json");
        let list: ClassList = read_json(&classes_path)?;
        let mut classes = vec![BACKGROUND_NAME.to_string()];
        for (i, c) in list.classes.iter().enumerate() {
            if usize::from(c.id) != i + 1 {
                return Err(TrainError::bad_file(
                    &classes_path,
                    format!("class `{}` has id {}, expected {}", c.name, c.id, i + 1),
                ));
            }
            classes.push(c.name.clone());
        }
        if classes.len() < 2 {
            return Err(TrainError::bad_file(&classes_path, "no classes"));
        }
        let count = |split: Split| {
            summary
                .splits
                .get(split.name())
                .and_then(|m| m.get("seg_scenes"))
                .copied()
                .unwrap_or(0)
        };
        let train = scenes_of(root, Split::Train, count(Split::Train))?;
        let val = scenes_of(root, Split::Val, count(Split::Val))?;
        if train.is_empty() {
            return Err(TrainError::bad_file(
                &summary_path,
                "no training scenes (seg_scenes of the train split is 0)",
            ));
        }
        let total = train.len() as u64
            * u64::from(summary.config.seg.width_px)
            * u64::from(summary.config.seg.height_px);
        let mut train_pixels = vec![0u64; classes.len()];
        for c in &summary.classes {
            if let Some(n) = train_pixels.get_mut(usize::from(c.id)) {
                *n = c.seg_pixels.train;
            }
        }
        train_pixels[0] = total.saturating_sub(train_pixels[1..].iter().sum());
        Ok(Self {
            root: root.to_path_buf(),
            classes,
            train_pixels,
            width: summary.config.seg.width_px,
            height: summary.config.seg.height_px,
            train,
            val,
        })
    }
}

/// How training samples are varied (validation samples are not).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augment {
    /// Probability of a left–right mirror.
    pub flip: f64,
    /// Brightness gain range (uniform).
    pub gain: (f32, f32),
    /// Per-channel extra gain `1 ± channel`.
    pub channel: f32,
    /// Contrast about the image mean `1 ± contrast`.
    pub contrast: f32,
    /// Train on windows of the scenes instead of whole frames ([`Crop`]).
    #[serde(default)]
    pub crop: Option<Crop>,
}

/// A window of each training scene instead of the whole frame: a step on a window of a
/// quarter of the pixels costs about a quarter, so a time budget takes four times the steps,
/// and a window centred on a focus class (under `--from`, the new classes) holds more of the
/// pixels that must be learnt than the whole frame does. The net is fully convolutional: what
/// it learns on windows it applies to the whole frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Crop {
    pub width: u32,
    pub height: u32,
    /// Probability that the window is centred on a pixel of a focus class (one drawn
    /// uniformly from the scene's pixels of those classes); otherwise, or when the scene holds
    /// none, the window lies anywhere in the frame.
    pub focus: f64,
}

impl Crop {
    /// The CLI's focus when none is given.
    pub const DEFAULT_FOCUS: f64 = 0.75;

    /// Checks the window against the frame `width × height`.
    pub fn check(&self, width: u32, height: u32) -> std::result::Result<(), String> {
        if self.width < 32 || self.height < 32 || self.width > width || self.height > height {
            return Err(format!(
                "{}×{}: must be at least 32×32 and within the net's input {width}×{height}",
                self.width, self.height
            ));
        }
        if !(0.0..=1.0).contains(&self.focus) {
            return Err(format!("focus {}: must be in [0, 1]", self.focus));
        }
        Ok(())
    }

    /// The window's corner in a `width × height` frame of `labels`, with class ids from
    /// `focus_from` on (the background and [`IGNORE_ID`] never) as the focus classes.
    fn corner(
        &self,
        labels: &[u8],
        width: u32,
        height: u32,
        focus_from: u8,
        rng: &mut Pcg64Mcg,
    ) -> (u32, u32) {
        let (cw, ch) = (self.width.min(width), self.height.min(height));
        let is_focus = |l: u8| l >= focus_from.max(1) && l != IGNORE_ID;
        let centre = if rng.random_bool(self.focus.clamp(0.0, 1.0)) {
            let count = labels.iter().filter(|&&l| is_focus(l)).count();
            (count > 0).then(|| {
                let k = rng.random_range(0..count);
                let i = labels
                    .iter()
                    .enumerate()
                    .filter(|(_, &l)| is_focus(l))
                    .nth(k)
                    .map_or(0, |(i, _)| i);
                ((i as u32 % width) as i64, (i as u32 / width) as i64)
            })
        } else {
            None
        };
        match centre {
            Some((x, y)) => (
                (x - i64::from(cw / 2)).clamp(0, i64::from(width - cw)) as u32,
                (y - i64::from(ch / 2)).clamp(0, i64::from(height - ch)) as u32,
            ),
            None => (
                rng.random_range(0..=width - cw),
                rng.random_range(0..=height - ch),
            ),
        }
    }
}

impl Default for Augment {
    fn default() -> Self {
        Self {
            flip: 0.5,
            gain: (0.75, 1.25),
            channel: 0.08,
            contrast: 0.2,
            crop: None,
        }
    }
}

/// A decoded, normalised sample.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Index in its split.
    pub index: usize,
    /// The sample's size: the net's input, or the [`Crop`]'s window.
    pub width: u32,
    pub height: u32,
    /// `3 × height × width`, normalised as the net's input spec says.
    pub image: Vec<f32>,
    /// `height × width` class ids.
    pub labels: Vec<u8>,
}

fn read_rgb(path: &Path) -> Result<RgbImage> {
    Ok(image::open(path)
        .map_err(|e| TrainError::image(path, e))?
        .to_rgb8())
}

fn read_labels(path: &Path) -> Result<GrayImage> {
    let img = image::open(path).map_err(|e| TrainError::image(path, e))?;
    match img {
        image::DynamicImage::ImageLuma8(g) => Ok(g),
        _ => Err(TrainError::bad_file(
            path,
            "labels must be an 8-bit grey PNG",
        )),
    }
}

/// `WIDTHxHEIGHT` (`160x128`), with [`Crop::DEFAULT_FOCUS`].
impl std::str::FromStr for Crop {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (w, h) = s
            .split_once('x')
            .and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)))
            .ok_or_else(|| format!("{s}: WIDTHxHEIGHT in pixels, e.g. 160x128"))?;
        Ok(Crop {
            width: w,
            height: h,
            focus: Self::DEFAULT_FOCUS,
        })
    }
}

/// How one training sample is varied: the augmentation, the first focus class of its
/// [`Crop`] and the generator.
pub struct Variation<'a> {
    pub augment: &'a Augment,
    pub focus_from: u8,
    pub rng: &'a mut Pcg64Mcg,
}

/// Decodes scene `index` of `scenes`; with `vary`, varies it.
pub fn load_sample(
    scenes: &[SceneFiles],
    index: usize,
    input: &InputSpec,
    classes: usize,
    vary: Option<Variation>,
) -> Result<Sample> {
    let files = &scenes[index];
    let rgb = read_rgb(&files.rgb)?;
    let labels = read_labels(&files.labels)?;
    let (w, h) = (input.width, input.height);
    if rgb.dimensions() != (w, h) || labels.dimensions() != (w, h) {
        return Err(TrainError::bad_file(
            &files.rgb,
            format!(
                "{}×{} image / {}×{} labels, the net takes {w}×{h}",
                rgb.width(),
                rgb.height(),
                labels.width(),
                labels.height()
            ),
        ));
    }
    let (flip, gains, contrast, window) = match vary {
        Some(Variation {
            augment: a,
            focus_from,
            rng,
        }) => {
            let flip = rng.random_bool(a.flip.clamp(0.0, 1.0));
            let g = rng.random_range(a.gain.0..=a.gain.1.max(a.gain.0));
            let mut gains = [g; 3];
            for c in &mut gains {
                *c *= 1.0 + rng.random_range(-a.channel..=a.channel);
            }
            let contrast = 1.0 + rng.random_range(-a.contrast..=a.contrast);
            // Drawn last, so that without a crop the draws are those of the augmentation before.
            let window = a.crop.map(|c| {
                let (x0, y0) = c.corner(labels.as_raw(), w, h, focus_from, rng);
                (x0, y0, c.width.min(w), c.height.min(h))
            });
            (flip, gains, contrast, window)
        }
        None => (false, [1.0; 3], 1.0, None),
    };
    let (x0, y0, ow, oh) = window.unwrap_or((0, 0, w, h));
    let n = (ow * oh) as usize;
    let mut image = vec![0f32; 3 * n];
    let mut out_labels = vec![0u8; n];
    let raw = rgb.as_raw();
    let mean: [f32; 3] = if contrast != 1.0 {
        let mut s = [0f64; 3];
        for p in raw.chunks_exact(3) {
            for c in 0..3 {
                s[c] += f64::from(p[c]);
            }
        }
        s.map(|v| (v / (w * h) as f64) as f32)
    } else {
        [0.0; 3]
    };
    for y in 0..oh as usize {
        for x in 0..ow as usize {
            let sx = x0 as usize + if flip { ow as usize - 1 - x } else { x };
            let sy = y0 as usize + y;
            let src = sy * w as usize + sx;
            let dst = y * ow as usize + x;
            let l = labels.as_raw()[src];
            out_labels[dst] = if usize::from(l) < classes || l == IGNORE_ID {
                l
            } else {
                return Err(TrainError::bad_file(
                    &files.labels,
                    format!("label {l} at ({sx}, {sy}): the dataset has {classes} classes"),
                ));
            };
            let p = &raw[src * 3..src * 3 + 3];
            let mut v = [0u8; 3];
            for c in 0..3 {
                let f = f32::from(p[c]);
                let f = if contrast != 1.0 {
                    mean[c] + (f - mean[c]) * contrast
                } else {
                    f
                };
                v[c] = (f * gains[c]).round().clamp(0.0, 255.0) as u8;
            }
            let nv = input.normalise(v);
            for c in 0..3 {
                image[c * n + dst] = nv[c];
            }
        }
    }
    debug_assert!(out_labels
        .iter()
        .all(|&l| l == BACKGROUND_ID || usize::from(l) < classes || l == IGNORE_ID));
    Ok(Sample {
        index,
        width: ow,
        height: oh,
        image,
        labels: out_labels,
    })
}

/// Items made by loader threads, each sending through its own bounded queue, taken
/// round-robin: item `k` comes from thread `k % threads`, so the order never depends on thread
/// timing.
pub struct RoundRobin<T> {
    receivers: Vec<Receiver<Result<T>>>,
    next: usize,
    total: usize,
}

impl<T> RoundRobin<T> {
    /// `total` items from `receivers` (thread `t` sends items `t, t + threads, …`).
    pub fn new(receivers: Vec<Receiver<Result<T>>>, total: usize) -> Self {
        Self {
            receivers,
            next: 0,
            total,
        }
    }
}

impl<T> Iterator for RoundRobin<T> {
    type Item = Result<T>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.total || self.receivers.is_empty() {
            return None;
        }
        let rx = &self.receivers[self.next % self.receivers.len()];
        self.next += 1;
        Some(
            rx.recv()
                .unwrap_or_else(|_| Err(TrainError::invalid("loader", "a loader thread stopped"))),
        )
    }
}

/// Samples of `order` (indices into `scenes`) decoded by `threads` loader threads.
pub type Loader = RoundRobin<Sample>;

/// What the loader threads need.
#[derive(Clone)]
pub struct LoaderSpec {
    pub scenes: Arc<Vec<SceneFiles>>,
    pub input: InputSpec,
    pub classes: usize,
    /// `(augmentation, seed)`: scene `i` is varied with a generator of `(seed, i)` (the
    /// trainer mixes the epoch into the seed, so a resumed epoch sees the same variations).
    pub augment: Option<(Augment, u64)>,
    /// The first focus class of the augmentation's [`Crop`] (under `--from`, the first new
    /// class; otherwise 1, every object class).
    pub focus_from: u8,
    pub threads: usize,
    /// Samples each thread may have decoded ahead.
    pub depth: usize,
}

impl RoundRobin<Sample> {
    pub fn spawn(spec: &LoaderSpec, order: Vec<usize>) -> Self {
        let threads = spec.threads.max(1);
        let total = order.len();
        let order = Arc::new(order);
        let mut receivers = Vec::with_capacity(threads);
        for t in 0..threads {
            let (tx, rx) = sync_channel(spec.depth.max(1));
            receivers.push(rx);
            let spec = spec.clone();
            let order = order.clone();
            std::thread::Builder::new()
                .name(format!("seg-loader-{t}"))
                .spawn(move || {
                    let mut p = t;
                    while p < order.len() {
                        let sample = match &spec.augment {
                            Some((a, seed)) => {
                                let mut rng = Pcg64Mcg::seed_from_u64(
                                    seed ^ (order[p] as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                                );
                                load_sample(
                                    &spec.scenes,
                                    order[p],
                                    &spec.input,
                                    spec.classes,
                                    Some(Variation {
                                        augment: a,
                                        focus_from: spec.focus_from,
                                        rng: &mut rng,
                                    }),
                                )
                            }
                            None => {
                                load_sample(&spec.scenes, order[p], &spec.input, spec.classes, None)
                            }
                        };
                        if tx.send(sample).is_err() {
                            return; // the consumer stopped early
                        }
                        p += threads;
                    }
                })
                .expect("spawning a loader thread");
        }
        Self::new(receivers, total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn augmentation_flips_labels_with_the_image() {
        let dir = tempfile::tempdir().unwrap();
        let mut rgb = RgbImage::new(4, 2);
        rgb.put_pixel(0, 0, image::Rgb([200, 10, 10]));
        let mut labels = GrayImage::new(4, 2);
        labels.put_pixel(0, 0, image::Luma([1]));
        rgb.save(dir.path().join("r.png")).unwrap();
        labels.save(dir.path().join("l.png")).unwrap();
        let scenes = vec![SceneFiles {
            rgb: dir.path().join("r.png"),
            labels: dir.path().join("l.png"),
            present: vec![0, 1],
        }];
        let input = InputSpec {
            width: 4,
            height: 2,
            ..InputSpec::default()
        };
        let always = Augment {
            flip: 1.0,
            gain: (1.0, 1.0),
            channel: 0.0,
            contrast: 0.0,
            crop: None,
        };
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let vary = |rng| Variation {
            augment: &always,
            focus_from: 1,
            rng,
        };
        let s = load_sample(&scenes, 0, &input, 2, Some(vary(&mut rng))).unwrap();
        assert_eq!(s.labels, vec![0, 0, 0, 1, 0, 0, 0, 0]);
        assert_eq!(s.image[3], input.normalise([200, 10, 10])[0]);
        // A label beyond the class list names the file.
        let e = load_sample(&scenes, 0, &input, 1, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("l.png") && e.contains("label 1"), "{e}");
    }

    #[test]
    fn a_focused_crop_is_centred_on_the_focus_class_and_keeps_labels_with_pixels() {
        let dir = tempfile::tempdir().unwrap();
        // A 64 × 48 scene: class 1 fills the left columns, class 2 a 4 × 4 square at (50, 30);
        // each pixel's red value encodes its column, green its row.
        let (w, h) = (64u32, 48u32);
        let rgb = RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8 * 3, y as u8 * 5, 0]));
        let labels = GrayImage::from_fn(w, h, |x, y| {
            image::Luma([if (50..54).contains(&x) && (30..34).contains(&y) {
                2
            } else if x < 8 {
                1
            } else {
                0
            }])
        });
        rgb.save(dir.path().join("r.png")).unwrap();
        labels.save(dir.path().join("l.png")).unwrap();
        let scenes = vec![SceneFiles {
            rgb: dir.path().join("r.png"),
            labels: dir.path().join("l.png"),
            present: vec![0, 1, 2],
        }];
        let input = InputSpec {
            width: w,
            height: h,
            mean: [0.0; 3],
            std: [1.0; 3],
            ..InputSpec::default()
        };
        let augment = Augment {
            flip: 0.5,
            gain: (1.0, 1.0),
            channel: 0.0,
            contrast: 0.0,
            crop: Some(Crop {
                width: 32,
                height: 32,
                focus: 1.0,
            }),
        };
        let sample = |augment: &Augment, seed: u64| {
            let mut rng = Pcg64Mcg::seed_from_u64(seed);
            let vary = Variation {
                augment,
                focus_from: 2,
                rng: &mut rng,
            };
            load_sample(&scenes, 0, &input, 3, Some(vary)).unwrap()
        };
        let scale = input.normalise([255, 0, 0])[0] / 255.0;
        let mut flips = [0; 2];
        for seed in 0..40 {
            let s = sample(&augment, seed);
            assert_eq!((s.width, s.height, s.labels.len()), (32, 32, 32 * 32));
            // Always the focus square (class 1 is not a focus class), whole within the window.
            assert_eq!(
                s.labels.iter().filter(|&&l| l == 2).count(),
                16,
                "seed {seed}"
            );
            // Each label sits with its own pixel: the decoded column and row say where from.
            let n = 32 * 32;
            let (mut xs, mut ys) = (vec![], vec![]);
            for (i, &l) in s.labels.iter().enumerate() {
                let sx = (s.image[i] / scale / 3.0).round() as u32;
                let sy = (s.image[n + i] / scale / 5.0).round() as u32;
                let want = labels.get_pixel(sx, sy)[0];
                assert_eq!(l, want, "seed {seed}: pixel {i} from ({sx}, {sy})");
                xs.push(sx);
                ys.push(sy);
            }
            // A window of 32 × 32 distinct source pixels, flipped or not.
            let flipped = xs[0] > xs[1];
            flips[usize::from(flipped)] += 1;
            assert_eq!(xs.iter().max().unwrap() - xs.iter().min().unwrap(), 31);
            assert_eq!(ys.iter().max().unwrap() - ys.iter().min().unwrap(), 31);
        }
        assert!(flips[0] > 5 && flips[1] > 5, "{flips:?}");
        // Without focus the windows spread over the frame, and mostly miss the square.
        let anywhere = Augment {
            crop: Some(Crop {
                focus: 0.0,
                ..augment.crop.unwrap()
            }),
            ..augment.clone()
        };
        let missed = (0..40)
            .filter(|&seed| !sample(&anywhere, seed).labels.contains(&2))
            .count();
        assert!(missed > 10, "{missed} of 40 windows missed the square");
        // A window larger than the frame is refused, naming its size.
        let e = Crop {
            width: 65,
            height: 32,
            focus: 0.5,
        }
        .check(w, h)
        .unwrap_err();
        assert!(e.contains("65×32"), "{e}");
    }

    #[test]
    fn the_loader_keeps_the_order_whatever_the_threads() {
        let dir = tempfile::tempdir().unwrap();
        let mut scenes = Vec::new();
        for i in 0..7u8 {
            let rgb = RgbImage::from_pixel(8, 8, image::Rgb([i * 30, 0, 0]));
            let r = dir.path().join(format!("{i}.png"));
            let l = dir.path().join(format!("{i}l.png"));
            rgb.save(&r).unwrap();
            GrayImage::new(8, 8).save(&l).unwrap();
            scenes.push(SceneFiles {
                rgb: r,
                labels: l,
                present: vec![0],
            });
        }
        let spec = LoaderSpec {
            scenes: Arc::new(scenes),
            input: InputSpec {
                width: 8,
                height: 8,
                ..InputSpec::default()
            },
            classes: 2,
            augment: None,
            focus_from: 1,
            threads: 3,
            depth: 1,
        };
        let order = vec![6, 2, 0, 5, 1, 4, 3];
        let got: Vec<usize> = Loader::spawn(&spec, order.clone())
            .map(|s| s.unwrap().index)
            .collect();
        assert_eq!(got, order);
    }
}
