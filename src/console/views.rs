//! What the page looks at, computed on the workstation: a frame with its mask at a threshold
//! the operator is trying (the subtraction of a frame is cached, so moving the slider only
//! thresholds and cleans up again), and the sequence clouds of an object model drawn from three
//! fixed viewpoints under the automatic or an entered transform, with its residual.

use super::ApiError;
use image::{GrayImage, Rgb, RgbImage};
use kreisel_capture::calibration::format::Calibration;
use kreisel_hal::capture::CaptureFolder;
use kreisel_hal::geometry::{Pose, PoseRecord};
use kreisel_trainer::align::cloud::PointCloud;
use kreisel_trainer::align::icp::{fit_quality, IcpTarget};
use kreisel_trainer::align::{self, AlignConfig, MaskDir, SequenceAlignment};
use kreisel_trainer::mask::capture::{automatic_rgbd_threshold, load_background, load_stop};
use kreisel_trainer::mask::pipeline::{Masker, RgbdAnalysis};
use kreisel_trainer::mask::settings::ThresholdChoice;
use kreisel_trainer::mask::{MaskSettings, MaskShape};
use kreisel_trainer::object_model::{ObjectModelRecord, OPERATOR_MASK_SETTINGS};
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Frames whose subtraction is kept per capture (the page looks at a few at a time).
const CACHED_FRAMES: usize = 16;

/// A frame's colour image and its subtraction, cached.
type Analysed = Arc<(RgbImage, RgbdAnalysis)>;

/// One capture's masking state: the masker (background, calibrated views), the automatic
/// threshold, and the subtraction of the frames looked at.
pub struct CaptureMasking {
    masker: Mutex<Masker>,
    /// The threshold `kreisel train model` would choose.
    pub automatic: ThresholdChoice,
    /// The settings the masker was made with (the capture's `mask_settings.json`, else the
    /// defaults).
    pub settings: MaskSettings,
    analyses: Mutex<HashMap<(u32, u32), Analysed>>,
}

/// `GET /api/mask/info`.
#[derive(Debug, Serialize)]
pub struct MaskInfo {
    /// The automatic SR300 threshold and how it was found.
    pub automatic: ThresholdChoice,
    /// The capture's `mask_settings.json`, when it has one.
    pub saved: Option<MaskSettings>,
    /// The stops on disk, as `[sequence, stop]`.
    pub frames: Vec<[u32; 2]>,
}

/// The cached masking of each capture looked at.
#[derive(Default)]
pub struct MaskViews {
    captures: Mutex<HashMap<PathBuf, Arc<CaptureMasking>>>,
}

fn internal(what: &str, e: impl std::fmt::Display) -> ApiError {
    ApiError::unprocessable(format!("{what}: {e}"))
}

impl MaskViews {
    /// The masking of the capture folder `dir` (made on first use).
    pub fn capture(&self, dir: &Path) -> Result<Arc<CaptureMasking>, ApiError> {
        if let Some(c) = self.lock().get(dir) {
            return Ok(c.clone());
        }
        let folder = CaptureFolder::open(dir).map_err(|e| ApiError::from_chain(&e))?;
        let calibration_path = dir.join("calibration").join("calibration.json");
        let calibration = Calibration::load(&calibration_path).map_err(|e| {
            ApiError::unprocessable(format!(
                "{}: {} (a capture needs its calibration for masks)",
                calibration_path.display(),
                kreisel_hal::error::chain(&e)
            ))
        })?;
        let saved = dir.join(OPERATOR_MASK_SETTINGS);
        let settings = if saved.is_file() {
            MaskSettings::load(&saved).map_err(|e| ApiError::from_chain(&e))?
        } else {
            MaskSettings::default()
        };
        let background = load_background(&folder).map_err(|e| ApiError::from_chain(&e))?;
        let (masker, _) = Masker::new(
            &calibration,
            background,
            folder.session.depth_scale_m,
            &MaskSettings {
                threshold: None,
                ..settings.clone()
            },
        )
        .map_err(|e| {
            internal(
                &dir.display().to_string(),
                kreisel_trainer::error::chain(&e),
            )
        })?;
        let automatic =
            automatic_rgbd_threshold(&folder, &masker).map_err(|e| ApiError::from_chain(&e))?;
        let c = Arc::new(CaptureMasking {
            masker: Mutex::new(masker),
            automatic,
            settings,
            analyses: Mutex::new(HashMap::new()),
        });
        self.lock().insert(dir.to_path_buf(), c.clone());
        Ok(c)
    }

    /// Forgets a capture (its settings file changed, or it was captured further).
    pub fn forget(&self, dir: &Path) {
        self.lock().remove(dir);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<PathBuf, Arc<CaptureMasking>>> {
        self.captures.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The stops of a capture on disk.
pub fn frames_of(dir: &Path) -> Result<Vec<[u32; 2]>, ApiError> {
    let folder = CaptureFolder::open(dir).map_err(|e| ApiError::from_chain(&e))?;
    Ok(folder
        .frames()
        .map_err(|e| ApiError::from_chain(&e))?
        .iter()
        .map(|f| [f.record.sequence.unwrap_or(0), f.record.stop])
        .collect())
}

impl CaptureMasking {
    /// The SR300 frame of `sequence`/`stop` with its mask at `threshold` and `shape` drawn
    /// over it (object tinted green, its outline red, the rest dimmed), and the mask's pixels.
    pub fn overlay(
        &self,
        dir: &Path,
        sequence: u32,
        stop: u32,
        threshold: f32,
        shape: MaskShape,
    ) -> Result<(RgbImage, u64), ApiError> {
        if !(threshold.is_finite() && (0.0..=255.0).contains(&threshold)) {
            return Err(ApiError::bad_request(format!(
                "`threshold` = {threshold}: not in 0..=255"
            )));
        }
        let analysed = self.analysis(dir, sequence, stop)?;
        let mask = {
            let mut masker = self.masker.lock().unwrap_or_else(|p| p.into_inner());
            masker.settings.shape = shape;
            masker.rgbd_mask(&analysed.1, threshold)
        };
        let pixels = mask.pixels().filter(|p| p[0] > 0).count() as u64;
        Ok((draw_mask(&analysed.0, &mask), pixels))
    }

    fn analysis(&self, dir: &Path, sequence: u32, stop: u32) -> Result<Analysed, ApiError> {
        let key = (sequence, stop);
        if let Some(a) = self.cache().get(&key) {
            return Ok(a.clone());
        }
        let folder = CaptureFolder::open(dir).map_err(|e| ApiError::from_chain(&e))?;
        let frame = folder
            .frame(sequence, stop)
            .map_err(|e| ApiError::from_chain(&e))?
            .ok_or_else(|| {
                ApiError::not_found(format!(
                    "{}: no stop {stop} in sequence {sequence}",
                    dir.display()
                ))
            })?;
        let images = load_stop(&frame).map_err(|e| ApiError::from_chain(&e))?;
        let a = self
            .masker
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .analyse_rgbd(&images)
            .map_err(|e| ApiError::from_chain(&e))?;
        let entry = Arc::new((images.colour, a));
        let mut cache = self.cache();
        if cache.len() >= CACHED_FRAMES {
            cache.clear();
        }
        cache.insert(key, entry.clone());
        Ok(entry)
    }

    fn cache(&self) -> std::sync::MutexGuard<'_, HashMap<(u32, u32), Analysed>> {
        self.analyses.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// `colour` with `mask` drawn over it.
pub fn draw_mask(colour: &RgbImage, mask: &GrayImage) -> RgbImage {
    let (w, h) = colour.dimensions();
    let inside = |x: i64, y: i64| -> bool {
        x >= 0
            && y >= 0
            && x < w as i64
            && y < h as i64
            && mask.get_pixel(x as u32, y as u32)[0] > 0
    };
    RgbImage::from_fn(w, h, |x, y| {
        let c = colour.get_pixel(x, y).0;
        let (xi, yi) = (x as i64, y as i64);
        if inside(xi, yi) {
            let edge = !(inside(xi - 1, yi)
                && inside(xi + 1, yi)
                && inside(xi, yi - 1)
                && inside(xi, yi + 1));
            if edge {
                Rgb([255, 40, 40])
            } else {
                Rgb([
                    (c[0] as u16 / 2) as u8,
                    ((c[1] as u16 + 200) / 2) as u8,
                    (c[2] as u16 / 2) as u8,
                ])
            }
        } else {
            Rgb([
                (c[0] as f32 * 0.55) as u8,
                (c[1] as f32 * 0.55) as u8,
                (c[2] as f32 * 0.55) as u8,
            ])
        }
    })
}

/// An object model's sequence clouds (each in its sequence frame) and what aligns them.
pub struct ModelClouds {
    /// The capture the model was built from.
    pub capture: PathBuf,
    clouds: Vec<PointCloud>,
    target: Option<IcpTarget>,
    /// The model's alignment (`alignment.json`).
    pub automatic: Vec<SequenceAlignment>,
    object_from_seq0: Pose,
    /// Sequence 0 in the object frame, as every preview draws it.
    reference: PointCloud,
}

/// What `POST /api/alignment/preview` measures for a transform.
#[derive(Debug, Clone, Serialize)]
pub struct Fit {
    pub sequence: u32,
    pub seq0_from_seq: PoseRecord,
    /// Point-to-plane residual RMS of the inlier pairs, millimetres (`null`: none).
    pub residual_rms_mm: Option<f64>,
    /// Share of the sequence's points with a partner in sequence 0.
    pub overlap: f64,
}

/// The cached clouds of each object model looked at.
#[derive(Default)]
pub struct AlignViews {
    models: Mutex<HashMap<PathBuf, Arc<ModelClouds>>>,
}

impl AlignViews {
    /// The clouds of the object model in `dir` (made on first use from its capture and masks);
    /// `capture_of` resolves (and confines) the capture path the model records.
    pub fn model(
        &self,
        dir: &Path,
        capture_of: impl Fn(&Path) -> Result<PathBuf, ApiError>,
    ) -> Result<Arc<ModelClouds>, ApiError> {
        if let Some(m) = self.lock().get(dir) {
            return Ok(m.clone());
        }
        let record_path = dir.join("model.json");
        let record: ObjectModelRecord =
            kreisel_hal::fsutil::read_json(&record_path).map_err(|e| ApiError::from_chain(&e))?;
        let capture = capture_of(&record.capture)?;
        let folder = CaptureFolder::open(&capture).map_err(|e| ApiError::from_chain(&e))?;
        let camera_from_base = record
            .calibration
            .rgbd
            .camera_from_base()
            .map_err(|e| ApiError::from_chain(&e))?;
        let intrinsics = record.calibration.rgbd.intrinsics;
        let masks = MaskDir {
            root: dir.join(kreisel_trainer::mask::MASKS_DIR),
        };
        let config = AlignConfig::default();
        let mut clouds = Vec::new();
        for s in 0..folder.session.sequences {
            let views = align::load_sequence_views(&folder, &masks, s)
                .map_err(|e| ApiError::from_chain(&e))?;
            clouds.push(
                align::sequence_cloud(
                    &views,
                    &intrinsics,
                    &camera_from_base,
                    folder.session.depth_scale_m,
                    &config.cloud,
                )
                .map_err(|e| ApiError::from_chain(&e))?,
            );
        }
        let target = match clouds.first() {
            Some(c) if c.has_normals() => {
                Some(IcpTarget::new(c.clone()).map_err(|e| ApiError::from_chain(&e))?)
            }
            _ => None,
        };
        let object_from_seq0 = record
            .alignment
            .object_from_seq0
            .to_pose("object_from_seq0")
            .map_err(|e| ApiError::from_chain(&e))?;
        let reference = clouds
            .first()
            .map(|c| c.transformed(&object_from_seq0))
            .unwrap_or_default();
        let m = Arc::new(ModelClouds {
            capture,
            clouds,
            target,
            automatic: record.alignment.sequences.clone(),
            object_from_seq0,
            reference,
        });
        self.lock().insert(dir.to_path_buf(), m.clone());
        Ok(m)
    }

    /// Forgets a model (it is being rebuilt).
    pub fn forget(&self, dir: &Path) {
        self.lock().remove(dir);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<PathBuf, Arc<ModelClouds>>> {
        self.models.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Side of one viewpoint's panel, pixels.
const PANEL: u32 = 300;

impl ModelClouds {
    /// Sequences the model has.
    pub fn sequences(&self) -> u32 {
        self.clouds.len() as u32
    }

    /// Sequence `sequence` under `seq0_from_seq` (the automatic one when `None`): its fit
    /// against sequence 0 (residual and overlap), and the transform as a pose.
    pub fn fit(
        &self,
        sequence: u32,
        seq0_from_seq: Option<&PoseRecord>,
    ) -> Result<(Fit, Pose), ApiError> {
        let cloud = self.clouds.get(sequence as usize).ok_or_else(|| {
            ApiError::not_found(format!(
                "`sequence` = {sequence}: the model has sequences 0..{}",
                self.clouds.len()
            ))
        })?;
        let record = match seq0_from_seq {
            Some(r) => *r,
            None => self
                .automatic
                .iter()
                .find(|a| a.sequence == sequence)
                .map(|a| a.seq0_from_seq)
                .unwrap_or_else(|| PoseRecord::from(&Pose::identity())),
        };
        let pose = record
            .to_pose("seq0_from_seq")
            .map_err(|e| ApiError::bad_request(kreisel_hal::error::chain(&e)))?;
        let quality = self
            .target
            .as_ref()
            .filter(|_| !cloud.is_empty())
            .map(|t| fit_quality(cloud, t, &pose, &AlignConfig::default().register.score));
        let fit = Fit {
            sequence,
            seq0_from_seq: record,
            residual_rms_mm: quality
                .map(|q| q.residual_rms_m * 1e3)
                .filter(|r| r.is_finite()),
            overlap: quality.map(|q| q.overlap).unwrap_or(0.0),
        };
        Ok((fit, pose))
    }

    /// [`ModelClouds::fit`], and both clouds drawn from the front, the side and above
    /// (sequence 0 tinted blue, the other orange).
    pub fn preview(
        &self,
        sequence: u32,
        seq0_from_seq: Option<&PoseRecord>,
    ) -> Result<(Fit, RgbImage), ApiError> {
        let (fit, pose) = self.fit(sequence, seq0_from_seq)?;
        let moved = self.clouds[sequence as usize].transformed(&(self.object_from_seq0 * pose));
        Ok((fit, draw_clouds(&self.reference, &moved)))
    }
}

/// Both clouds orthographically from the front (x right, z up), the side (y right, z up) and
/// above (x right, y up), a z-buffer per panel, scaled to the reference cloud's extent.
pub fn draw_clouds(reference: &PointCloud, moved: &PointCloud) -> RgbImage {
    let mut img = RgbImage::from_pixel(PANEL * 3, PANEL, Rgb([24, 24, 28]));
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in &reference.points_m {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    if !lo[0].is_finite() {
        return img;
    }
    let centre = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
    let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.01, f64::max) * 1.35;
    let scale = PANEL as f64 / extent;
    // (right axis, up axis, depth axis towards the viewer, sign of depth)
    let views: [(usize, usize, usize, f64); 3] = [(0, 2, 1, -1.0), (1, 2, 0, 1.0), (0, 1, 2, 1.0)];
    let mut depth = vec![f64::NEG_INFINITY; (PANEL * 3 * PANEL) as usize];
    for (cloud, tint) in [
        (reference, [70.0, 130.0, 255.0]),
        (moved, [255.0, 150.0, 40.0]),
    ] {
        for (p, c) in cloud.points_m.iter().zip(&cloud.colours_rgb) {
            let shade = [0, 1, 2].map(|k| (0.45 * c[k] as f64 + 0.55 * tint[k]) as u8);
            for (panel, &(r, u, d, sign)) in views.iter().enumerate() {
                let x = ((p[r] - centre[r]) * scale + PANEL as f64 / 2.0) as i64;
                let y = (PANEL as f64 / 2.0 - (p[u] - centre[u]) * scale) as i64;
                let z = sign * p[d];
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let (px, py) = (x + dx, y + dy);
                    if px < 0 || py < 0 || px >= PANEL as i64 || py >= PANEL as i64 {
                        continue;
                    }
                    let gx = panel as u32 * PANEL + px as u32;
                    let i = (py as u32 * PANEL * 3 + gx) as usize;
                    if z > depth[i] {
                        depth[i] = z;
                        img.put_pixel(gx, py as u32, Rgb(shade));
                    }
                }
            }
        }
    }
    for x in [PANEL, 2 * PANEL] {
        for y in 0..PANEL {
            img.put_pixel(x, y, Rgb([90, 90, 90]));
        }
    }
    img
}

/// PNG bytes of an image.
pub fn png(img: &RgbImage) -> Result<Vec<u8>, ApiError> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| internal("encoding PNG", e))?;
    Ok(out.into_inner())
}
