//! Background scenes for synthetic data: annotated ones (the simulator's bin scenes: exact
//! labels and depth, standing in for the thesis's hand-annotated real scenes) and unlabelled
//! clutter (real photos: the ones built in, plus any the operator adds).

use super::warp::{sample_label, sample_rgb, Affine2};
use super::{sample_rng, Stream};
use crate::error::{Result, TrainError};
use image::{GrayImage, Rgb, RgbImage};
use kreisel_hal::fsutil::read_json;
use kreisel_hal::geometry::{look_at, Intrinsics};
use kreisel_models::classes::{ClassList, BACKGROUND_ID};
use kreisel_sim::objects::{load_object, procedural_names};
use kreisel_sim::raster::render;
use kreisel_sim::scene::bin_scene;
use kreisel_sim::sensors::{noisy_colour, sr300_depth, Sr300Model};
use nalgebra::{Point3, Vector3};
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The photos built into the binary (`trainer/data/backgrounds/`, CC0).
pub const BUILT_IN_PHOTOS: [(&str, &[u8]); 5] = [
    (
        "coffee",
        include_bytes!("../../data/backgrounds/coffee.png"),
    ),
    (
        "chelsea",
        include_bytes!("../../data/backgrounds/chelsea.png"),
    ),
    ("brick", include_bytes!("../../data/backgrounds/brick.png")),
    (
        "gravel",
        include_bytes!("../../data/backgrounds/gravel.png"),
    ),
    ("grass", include_bytes!("../../data/backgrounds/grass.png")),
];

/// Where a background came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BackgroundSource {
    /// A simulated bin scene (annotated: labels of class objects in it, depth).
    BinScene { seed: u64, objects: usize },
    /// A built-in photo (unlabelled).
    BuiltIn { name: String },
    /// A photo from the operator's `--backgrounds` folder; annotated when a label map
    /// `NAME.labels.png` lies beside it (see [`LABELS_FILE`]).
    Photo {
        path: PathBuf,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        labels: Option<PathBuf>,
    },
}

/// One background image.
#[derive(Debug, Clone)]
pub struct Background {
    pub source: BackgroundSource,
    pub rgb: RgbImage,
    /// Class id per pixel where the scene is annotated (bin scenes); `None`: all background.
    pub labels: Option<GrayImage>,
    /// Depth in metres per pixel (0: none) where the source has it.
    pub depth_m: Option<Vec<f32>>,
    /// Focal length in pixels of the camera that took it, where known.
    pub focal_px: Option<f64>,
}

impl Background {
    /// Depth at continuous position `(x, y)` (nearest pixel), `None` outside or without depth.
    pub fn depth_at(&self, x: f64, y: f64) -> Option<f32> {
        let d = self.depth_m.as_ref()?;
        let (px, py) = super::warp::nearest(x, y, self.rgb.width(), self.rgb.height())?;
        let v = d[(py * self.rgb.width() + px) as usize];
        (v > 0.0).then_some(v)
    }

    /// A short name for records and logs.
    pub fn name(&self) -> String {
        match &self.source {
            BackgroundSource::BinScene { seed, .. } => format!("bin_{seed}"),
            BackgroundSource::BuiltIn { name } => name.clone(),
            BackgroundSource::Photo { path, .. } => path.display().to_string(),
        }
    }
}

/// What backgrounds to use.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackgroundConfig {
    /// Simulated bin scenes to render.
    pub bin_scenes: usize,
    /// Use the built-in photos.
    pub built_in_photos: bool,
    /// Folders of extra photos (PNG / JPEG; unlabelled).
    pub photo_dirs: Vec<PathBuf>,
    /// Procedural objects left out of the bin scenes and of the distractors (by name): classes
    /// among them are then only ever pasted, never rendered into a training background — what
    /// a newly captured object is, and the honest test of the segmentation net; other objects
    /// among them are never seen at all (the zoo keeps the demo's new objects out so).
    #[serde(default)]
    pub bin_exclude: Vec<String>,
    /// Heap the procedural objects that are not classes into the bin scenes too, as unlabelled
    /// clutter. Off (the default), a bin holds the dataset's classes only, as the thesis's
    /// annotated scenes held the known objects; objects that are not classes still reach the
    /// scenes as pasted distractors. Measured (`BENCHMARKS.md`, "Demo"): with the clutter, four
    /// drills like drill_1 lay in every onboarding bin as background, and drill_1's IoU on
    /// the evaluation's bins was 0.62 against 0.74 without. When no class can be heaped
    /// (neither a procedural class nor a `bin_models` entry), the clutter fills the bins.
    #[serde(default = "clutter_of_old_datasets")]
    pub bin_clutter: bool,
    /// Object model folders (`kreisel train model`) whose captured clouds are heaped into the
    /// bin scenes as well, as surfels ([`super::surfels`]), labelled with the class of the
    /// model's name. A procedural object of the same name is then left out of the bins: the
    /// capture stands for it.
    #[serde(default)]
    pub bin_models: Vec<PathBuf>,
    /// About this share of a bin scene's heap are `bin_models` (the rest the procedural
    /// objects): the heap draws uniformly from its list of objects, so each captured model is
    /// listed [`model_copies`] times. Measured (`BENCHMARKS.md`, "Demo"): onboarding two new
    /// objects among eight procedural ones, 0.5 gave both the new and the known objects more
    /// than the uniform draw (0.2) and more than 0.75.
    #[serde(default = "default_bin_model_share")]
    pub bin_model_share: f64,
}

fn default_bin_model_share() -> f64 {
    0.5
}

/// Datasets written before [`BackgroundConfig::bin_clutter`] had the clutter.
fn clutter_of_old_datasets() -> bool {
    true
}

/// How many times each of `captured` models is listed beside `procedural` objects so that about
/// `share` of a uniform draw from the list is a captured one (at least once each).
pub fn model_copies(procedural: usize, captured: usize, share: f64) -> usize {
    if procedural == 0 || captured == 0 {
        return 1;
    }
    let copies = share / (1.0 - share) * procedural as f64 / captured as f64;
    (copies.round() as usize).max(1)
}

impl Default for BackgroundConfig {
    fn default() -> Self {
        Self {
            bin_scenes: 12,
            built_in_photos: true,
            photo_dirs: Vec::new(),
            bin_exclude: Vec::new(),
            bin_clutter: false,
            bin_models: Vec::new(),
            bin_model_share: default_bin_model_share(),
        }
    }
}

/// The backgrounds of one dataset.
#[derive(Debug, Clone)]
pub struct BackgroundBank {
    pub items: Vec<Background>,
}

/// A window of a background mapped onto an output image.
#[derive(Debug, Clone, Copy)]
pub struct Patch {
    /// Index into [`BackgroundBank::items`].
    pub index: usize,
    /// Output pixel coordinates → background pixel coordinates.
    pub to_background: Affine2,
    /// Background pixels per output pixel.
    pub zoom: f64,
    pub flipped: bool,
}

impl BackgroundBank {
    /// Renders the bin scenes (in parallel) and decodes the photos. Class objects that appear in
    /// a bin scene (same name as a class) are labelled with their class id; the other objects
    /// there are clutter (label 0). The heaps draw from the procedural classes (all procedural
    /// objects with `bin_clutter`) less `bin_exclude` and those the `bin_models` stand for, and
    /// from the `bin_models`' surfels; a bin model that is not a class is refused.
    pub fn build(config: &BackgroundConfig, classes: &ClassList, seed: u64) -> Result<Self> {
        for name in &config.bin_exclude {
            if !procedural_names().contains(&name.as_str()) {
                return Err(TrainError::invalid(
                    "bin_exclude",
                    format!(
                        "`{name}` is not a procedural object ({})",
                        procedural_names().join(", ")
                    ),
                ));
            }
        }
        if !(config.bin_model_share > 0.0 && config.bin_model_share < 1.0) {
            return Err(TrainError::invalid(
                "bin_model_share",
                format!("{} is not a share in (0, 1)", config.bin_model_share),
            ));
        }
        let captured = config
            .bin_models
            .iter()
            .map(|dir| super::surfels::object_of_model(dir).map_err(|e| TrainError::within(dir, e)))
            .collect::<Result<Vec<_>>>()?;
        for (dir, c) in config.bin_models.iter().zip(&captured) {
            if classes.id_of(&c.name).is_none() {
                return Err(TrainError::invalid(
                    "bin_models",
                    format!(
                        "{}: `{}` is not one of the classes ({})",
                        dir.display(),
                        c.name,
                        classes
                            .classes
                            .iter()
                            .map(|e| e.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ));
            }
        }
        let heaped = |clutter: bool| {
            procedural_names()
                .iter()
                .filter(|n| !config.bin_exclude.iter().any(|e| e == *n))
                .filter(|n| !captured.iter().any(|c| c.name == **n))
                .filter(|n| clutter || classes.id_of(n).is_some())
                .copied()
                .collect::<Vec<&str>>()
        };
        let mut names = heaped(config.bin_clutter);
        if names.is_empty() && captured.is_empty() {
            names = heaped(true);
        }
        let mut objects = names
            .into_iter()
            .map(|n| load_object(n).map_err(TrainError::from))
            .collect::<Result<Vec<_>>>()?;
        let copies = model_copies(objects.len(), captured.len(), config.bin_model_share);
        for _ in 0..copies {
            objects.extend(captured.iter().cloned());
        }
        let class_of: Vec<u8> = objects
            .iter()
            .map(|o| classes.id_of(&o.name).unwrap_or(BACKGROUND_ID))
            .collect();
        let mut items: Vec<Background> = (0..config.bin_scenes)
            .into_par_iter()
            .map(|i| render_bin_background(&objects, &class_of, seed, i as u64))
            .collect();
        if config.built_in_photos {
            for (name, bytes) in BUILT_IN_PHOTOS {
                let rgb = image::load_from_memory(bytes)
                    .map_err(|e| TrainError::image(format!("built-in photo {name}"), e))?
                    .into_rgb8();
                items.push(photo(BackgroundSource::BuiltIn { name: name.into() }, rgb));
            }
        }
        for dir in &config.photo_dirs {
            items.extend(load_photo_dir(dir, classes)?);
        }
        if items.is_empty() {
            return Err(TrainError::invalid(
                "backgrounds",
                "no backgrounds: ask for bin scenes, the built-in photos or a photo folder",
            ));
        }
        Ok(Self { items })
    }

    /// A random window of a random background for an output of `width × height`, mirrored half
    /// the time. A background whose camera is known (a bin scene) is laid whole — the largest
    /// window of the output's aspect, centred — so that its objects and the pasted ones appear
    /// at the size the network sees in a whole camera frame on the robot; a photo is zoomed so
    /// the window covers 35–100 % of the largest that fits, anywhere.
    pub fn random_patch(&self, rng: &mut impl Rng, width: u32, height: u32) -> Patch {
        let index = rng.random_range(0..self.items.len());
        let bg = &self.items[index];
        let (bw, bh) = (bg.rgb.width() as f64, bg.rgb.height() as f64);
        let fit = (bw / width as f64).min(bh / height as f64);
        let whole = bg.focal_px.is_some();
        let zoom = if whole {
            fit
        } else {
            fit * rng.random_range(0.35..=1.0)
        };
        let (ww, wh) = (width as f64 * zoom, height as f64 * zoom);
        let (x0, y0) = if whole {
            (((bw - ww) / 2.0).max(0.0), ((bh - wh) / 2.0).max(0.0))
        } else {
            (
                rng.random_range(0.0..=(bw - ww).max(0.0)),
                rng.random_range(0.0..=(bh - wh).max(0.0)),
            )
        };
        let flipped = rng.random_bool(0.5);
        let to_background = if flipped {
            Affine2 {
                m: [[-zoom, 0.0, x0 + ww], [0.0, zoom, y0]],
            }
        } else {
            Affine2 {
                m: [[zoom, 0.0, x0], [0.0, zoom, y0]],
            }
        };
        Patch {
            index,
            to_background,
            zoom,
            flipped,
        }
    }

    /// The patch's colour, bilinear (clamped to the border). The axis-aligned windows
    /// [`Self::random_patch`] makes take their taps once per row and column; any other window
    /// is sampled pixel by pixel ([`Self::patch_rgb_per_pixel`]), with the same result.
    pub fn patch_rgb(&self, patch: &Patch, width: u32, height: u32) -> RgbImage {
        let m = &patch.to_background.m;
        if m[0][1] != 0.0 || m[1][0] != 0.0 {
            return self.patch_rgb_per_pixel(patch, width, height);
        }
        let bg = &self.items[patch.index].rgb;
        let (bw, bh) = (bg.width(), bg.height());
        // Taps along one axis: (index, index + 1, weight of the second) for output pixel centres.
        let taps = |scale: f64, offset: f64, count: u32, n: u32| -> Vec<(usize, usize, f32)> {
            (0..count)
                .map(|i| {
                    let v = (scale * (i as f64 + 0.5) + offset).clamp(0.5, n as f64 - 0.5) - 0.5;
                    let i0 = (v.floor() as usize).min(n as usize - 1);
                    let i1 = (i0 + 1).min(n as usize - 1);
                    (i0, i1, (v - i0 as f64) as f32)
                })
                .collect()
        };
        let xs = taps(m[0][0], m[0][2], width, bw);
        let ys = taps(m[1][1], m[1][2], height, bh);
        let raw = bg.as_raw();
        let stride = bw as usize * 3;
        let mut out = vec![0u8; width as usize * height as usize * 3];
        for (row, &(y0, y1, ty)) in out.chunks_exact_mut(width as usize * 3).zip(&ys) {
            let (r0, r1) = (&raw[y0 * stride..], &raw[y1 * stride..]);
            for (px, &(x0, x1, tx)) in row.chunks_exact_mut(3).zip(&xs) {
                let w00 = (1.0 - tx) * (1.0 - ty);
                let w10 = tx * (1.0 - ty);
                let w01 = (1.0 - tx) * ty;
                let w11 = tx * ty;
                for c in 0..3 {
                    let v = w00 * r0[x0 * 3 + c] as f32
                        + w10 * r0[x1 * 3 + c] as f32
                        + w01 * r1[x0 * 3 + c] as f32
                        + w11 * r1[x1 * 3 + c] as f32;
                    // Non-negative: + 0.5 and truncation round to nearest, no libm call.
                    px[c] = (v.clamp(0.0, 255.0) + 0.5) as u8;
                }
            }
        }
        RgbImage::from_raw(width, height, out)
            .unwrap_or_else(|| self.patch_rgb_per_pixel(patch, width, height))
    }

    /// [`Self::patch_rgb`] for any window, one bilinear sample per pixel.
    pub fn patch_rgb_per_pixel(&self, patch: &Patch, width: u32, height: u32) -> RgbImage {
        let bg = &self.items[patch.index];
        RgbImage::from_fn(width, height, |x, y| {
            let (bx, by) = patch.to_background.apply(x as f64 + 0.5, y as f64 + 0.5);
            let c = sample_rgb(&bg.rgb, bx, by);
            Rgb([(c[0] + 0.5) as u8, (c[1] + 0.5) as u8, (c[2] + 0.5) as u8])
        })
    }

    /// The patch's class labels and depth in metres (nearest pixel; labels all background for
    /// unlabelled sources, depth `None` where the source has none). Axis-aligned windows look
    /// their coordinates up once per row and column, others go through [`Self::patch_labels`]
    /// and [`Self::patch_depth`] — the same coordinates bit for bit.
    pub fn patch_labels_depth(
        &self,
        patch: &Patch,
        width: u32,
        height: u32,
    ) -> (GrayImage, Option<Vec<f32>>) {
        let m = &patch.to_background.m;
        let bg = &self.items[patch.index];
        if m[0][1] != 0.0 || m[1][0] != 0.0 || (bg.labels.is_none() && bg.depth_m.is_none()) {
            return (
                self.patch_labels(patch, width, height),
                self.patch_depth(patch, width, height),
            );
        }
        let (bw, bh) = (bg.rgb.width(), bg.rgb.height());
        // Index of the background pixel containing each output pixel centre's image (None outside).
        let axis = |scale: f64, offset: f64, count: u32, n: u32| -> Vec<Option<usize>> {
            (0..count)
                .map(|i| {
                    let v = scale * (i as f64 + 0.5) + offset;
                    (v >= 0.0 && v < n as f64).then_some(v as usize)
                })
                .collect()
        };
        let xs = axis(m[0][0], m[0][2], width, bw);
        let ys = axis(m[1][1], m[1][2], height, bh);
        let n = width as usize * height as usize;
        let mut labels = vec![BACKGROUND_ID; n];
        let mut depth = bg.depth_m.as_ref().map(|_| vec![0.0f32; n]);
        for (j, y) in ys.iter().enumerate() {
            let Some(y) = *y else { continue };
            for (i, x) in xs.iter().enumerate() {
                let Some(x) = *x else { continue };
                let src = y * bw as usize + x;
                let k = j * width as usize + i;
                if let Some(l) = &bg.labels {
                    labels[k] = l.as_raw()[src];
                }
                if let (Some(d), Some(out)) = (&bg.depth_m, depth.as_mut()) {
                    let v = d[src];
                    out[k] = if v > 0.0 { v } else { 0.0 };
                }
            }
        }
        let labels = GrayImage::from_raw(width, height, labels)
            .unwrap_or_else(|| self.patch_labels(patch, width, height));
        (labels, depth)
    }

    /// The patch's class labels (nearest pixel; all background for unlabelled sources).
    pub fn patch_labels(&self, patch: &Patch, width: u32, height: u32) -> GrayImage {
        let bg = &self.items[patch.index];
        match &bg.labels {
            None => GrayImage::new(width, height),
            Some(labels) => GrayImage::from_fn(width, height, |x, y| {
                let (bx, by) = patch.to_background.apply(x as f64 + 0.5, y as f64 + 0.5);
                image::Luma([sample_label(labels, bx, by).unwrap_or(BACKGROUND_ID)])
            }),
        }
    }

    /// The patch's depth in metres (nearest pixel), `None` where the source has none.
    pub fn patch_depth(&self, patch: &Patch, width: u32, height: u32) -> Option<Vec<f32>> {
        let bg = &self.items[patch.index];
        bg.depth_m.as_ref()?;
        let mut out = Vec::with_capacity((width * height) as usize);
        for y in 0..height {
            for x in 0..width {
                let (bx, by) = patch.to_background.apply(x as f64 + 0.5, y as f64 + 0.5);
                out.push(bg.depth_at(bx, by).unwrap_or(0.0));
            }
        }
        Some(out)
    }
}

fn photo(source: BackgroundSource, rgb: RgbImage) -> Background {
    Background {
        source,
        rgb,
        labels: None,
        depth_m: None,
        focal_px: None,
    }
}

/// In a `--backgrounds` folder: the names of the label values of its annotated photos, a JSON
/// object `{"1": "drill_1", "2": "brush"}` (value → object name). Objects that are not classes
/// of the dataset become background (clutter); value 0 is always background.
pub const LABELS_FILE: &str = "labels.json";

/// The label map of photo `NAME.png` / `NAME.jpg`: `NAME` + this (8-bit, same size).
pub const LABEL_MAP_SUFFIX: &str = ".labels.png";

/// The photos of an operator's folder (sorted by name), annotated where a label map lies
/// beside them (hand-annotated real scenes, as in the thesis).
fn load_photo_dir(dir: &Path, classes: &ClassList) -> Result<Vec<Background>> {
    let names_path = dir.join(LABELS_FILE);
    let names: Option<BTreeMap<u8, String>> = if names_path.is_file() {
        Some(read_json(&names_path)?)
    } else {
        None
    };
    let mut out = Vec::new();
    for path in photo_files(dir)? {
        let rgb = image::open(&path)
            .map_err(|e| TrainError::image(&path, e))?
            .into_rgb8();
        if rgb.width() < 32 || rgb.height() < 32 {
            return Err(TrainError::bad_file(&path, "smaller than 32 × 32 pixels"));
        }
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let label_path = dir.join(format!("{stem}{LABEL_MAP_SUFFIX}"));
        let labels = if label_path.is_file() {
            let Some(names) = &names else {
                return Err(TrainError::bad_file(
                    &label_path,
                    format!(
                        "a label map needs {} in its folder naming its values",
                        names_path.display()
                    ),
                ));
            };
            Some(class_labels(&label_path, &rgb, names, classes)?)
        } else {
            None
        };
        out.push(Background {
            source: BackgroundSource::Photo {
                path,
                labels: labels.as_ref().map(|_| label_path),
            },
            rgb,
            labels,
            depth_m: None,
            focal_px: None,
        });
    }
    Ok(out)
}

/// Reads a photo's label map and maps its values to the dataset's class ids.
fn class_labels(
    path: &Path,
    rgb: &RgbImage,
    names: &BTreeMap<u8, String>,
    classes: &ClassList,
) -> Result<GrayImage> {
    let img = image::open(path).map_err(|e| TrainError::image(path, e))?;
    let labels = match img {
        image::DynamicImage::ImageLuma8(l) => l,
        other => {
            return Err(TrainError::bad_file(
                path,
                format!("a label map must be 8-bit grey, found {:?}", other.color()),
            ))
        }
    };
    if labels.dimensions() != rgb.dimensions() {
        return Err(TrainError::bad_file(
            path,
            format!(
                "{:?} pixels, its photo has {:?}",
                labels.dimensions(),
                rgb.dimensions()
            ),
        ));
    }
    let mut table = [None; 256];
    table[BACKGROUND_ID as usize] = Some(BACKGROUND_ID);
    for (value, name) in names {
        table[*value as usize] = Some(classes.id_of(name).unwrap_or(BACKGROUND_ID));
    }
    let mut out = GrayImage::new(labels.width(), labels.height());
    for (o, (x, y, p)) in out.pixels_mut().zip(labels.enumerate_pixels()) {
        match table[p[0] as usize] {
            Some(id) => o[0] = id,
            None => {
                return Err(TrainError::bad_file(
                    path,
                    format!(
                        "pixel ({x}, {y}) has label {} which {LABELS_FILE} does not name",
                        p[0]
                    ),
                ))
            }
        }
    }
    Ok(out)
}

/// PNG and JPEG files of `dir` (label maps left out), sorted (so the bank's order is
/// deterministic).
fn photo_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| TrainError::file("list", dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .map(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
                .unwrap_or(false)
                && !p.to_string_lossy().ends_with(LABEL_MAP_SUFFIX)
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(TrainError::bad_file(
            dir,
            "no PNG or JPEG photos in this folder",
        ));
    }
    Ok(files)
}

/// One object of a rendered bin scene, as ground truth.
#[derive(Debug, Clone)]
pub struct BinInstance {
    /// Index into the objects the scene was made of.
    pub object: usize,
    /// Its class id (`class_of[object]`).
    pub class_id: u8,
    /// Its true pose in the camera.
    pub camera_from_object: kreisel_hal::geometry::Pose,
    /// Pixels where it is visible.
    pub visible_pixels: u64,
}

/// A rendered bin scene as the SR300 delivers it, with its ground truth apart.
#[derive(Debug, Clone)]
pub struct BinFrame {
    /// Colour with the sensor's noise, depth with its holes, the SR300's intrinsics.
    pub frame: kreisel_hal::frame::RgbdFrame,
    /// Class id per pixel (0: tote, clutter and objects without a class).
    pub labels: GrayImage,
    /// Instance per pixel: index + 1 into `instances` (0: none).
    pub instance_map: Vec<u32>,
    pub instances: Vec<BinInstance>,
    /// The scene's own seed.
    pub scene_seed: u64,
    /// How many objects the scene asked for (`instances` has those that could be placed).
    pub scene_objects: usize,
}

/// Bin scene `index` of stream `seed`: 6–18 of `objects` heaped in the tote, seen by the
/// simulated SR300 from 0.7–1.05 m above at a random tilt, with its colour noise and depth
/// model; labelled by `class_of` (the class id of each object; 0: clutter).
pub fn render_bin_frame(
    objects: &[kreisel_sim::objects::SimObject],
    class_of: &[u8],
    seed: u64,
    index: u64,
) -> BinFrame {
    render_bin_frame_in(objects, class_of, seed, Stream::Backgrounds, index)
}

/// [`render_bin_frame`] drawing from random stream `stream` (the pose set's bin views have
/// their own, so their heaps are not the backgrounds').
pub fn render_bin_frame_in(
    objects: &[kreisel_sim::objects::SimObject],
    class_of: &[u8],
    seed: u64,
    stream: Stream,
    index: u64,
) -> BinFrame {
    let mut rng = sample_rng(seed, stream, index);
    let count = rng.random_range(6..=18);
    let scene_seed: u64 = rng.random();
    let bin = bin_scene(objects, count, scene_seed);
    let model = Sr300Model::default();
    let eye = Point3::new(
        rng.random_range(-0.1..0.1),
        rng.random_range(-0.3..-0.05),
        rng.random_range(0.7..1.05),
    );
    let target = Point3::new(
        rng.random_range(-0.06..0.06),
        rng.random_range(-0.05..0.05),
        0.05,
    );
    let camera_from_world = look_at(&eye, &target, &Vector3::z());
    let intrinsics: Intrinsics = model.intrinsics;
    let out = render(&bin.scene, &camera_from_world, &intrinsics);
    let colour = noisy_colour(&out.colour, model.colour_noise, &mut rng);
    let depth = sr300_depth(&out, &model, &mut rng);
    let placed = bin.placements.len();
    let class_at = |id: usize| {
        if id >= 1 && id <= placed {
            class_of
                .get(bin.placements[id - 1].0)
                .copied()
                .unwrap_or(BACKGROUND_ID)
        } else {
            BACKGROUND_ID
        }
    };
    let labels = GrayImage::from_fn(out.width, out.height, |x, y| {
        image::Luma([class_at(
            out.instance[(y * out.width + x) as usize] as usize,
        )])
    });
    let mut visible = vec![0u64; placed];
    let instance_map: Vec<u32> = out
        .instance
        .iter()
        .map(|&id| {
            let id = id as usize;
            if id >= 1 && id <= placed {
                visible[id - 1] += 1;
                id as u32
            } else {
                0
            }
        })
        .collect();
    let instances = bin
        .placements
        .iter()
        .zip(visible)
        .map(
            |((object, world_from_object), visible_pixels)| BinInstance {
                object: *object,
                class_id: class_of.get(*object).copied().unwrap_or(BACKGROUND_ID),
                camera_from_object: camera_from_world * world_from_object,
                visible_pixels,
            },
        )
        .collect();
    BinFrame {
        frame: kreisel_hal::frame::RgbdFrame {
            frame_number: index,
            colour,
            depth,
            depth_scale_m: model.depth_scale_m,
            intrinsics,
            device_time_ns: 0,
            host_time_ns: 0,
            truth: None,
        },
        labels,
        instance_map,
        instances,
        scene_seed,
        scene_objects: count,
    }
}

/// Bin scene `index` of stream `seed` ([`render_bin_frame`]) as a training background.
pub fn render_bin_background(
    objects: &[kreisel_sim::objects::SimObject],
    class_of: &[u8],
    seed: u64,
    index: u64,
) -> Background {
    let bin = render_bin_frame(objects, class_of, seed, index);
    let scale = bin.frame.depth_scale_m;
    let depth_m = bin
        .frame
        .depth
        .pixels()
        .map(|p| (p[0] as f64 * scale) as f32)
        .collect();
    Background {
        source: BackgroundSource::BinScene {
            seed: bin.scene_seed,
            objects: bin.scene_objects,
        },
        focal_px: Some(bin.frame.intrinsics.fx),
        rgb: bin.frame.colour,
        labels: Some(bin.labels),
        depth_m: Some(depth_m),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn annotated_photos_map_their_names_to_classes_and_bad_maps_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let rgb = RgbImage::from_pixel(40, 36, Rgb([10, 20, 30]));
        rgb.save(dir.path().join("shelf.png")).unwrap();
        rgb.save(dir.path().join("plain.jpg")).unwrap();
        let mut labels = GrayImage::new(40, 36);
        labels.put_pixel(3, 4, image::Luma([7])); // drill_1
        labels.put_pixel(5, 4, image::Luma([9])); // a mug: not a class
        labels.save(dir.path().join("shelf.labels.png")).unwrap();
        std::fs::write(
            dir.path().join(LABELS_FILE),
            r#"{"7": "drill_1", "9": "mug"}"#,
        )
        .unwrap();
        let classes = ClassList::from_names(&["brush", "drill_1"]).unwrap();
        let bank = load_photo_dir(dir.path(), &classes).unwrap();
        assert_eq!(bank.len(), 2);
        assert!(
            bank[0].labels.is_none(),
            "plain.jpg sorts first and has no map"
        );
        let l = bank[1].labels.as_ref().unwrap();
        assert_eq!(l.get_pixel(3, 4)[0], 2);
        assert_eq!(l.get_pixel(5, 4)[0], 0);
        assert_eq!(l.pixels().filter(|p| p[0] != 0).count(), 1);
        // A value the names file does not know is an error naming the file and the pixel.
        labels.put_pixel(6, 6, image::Luma([8]));
        labels.save(dir.path().join("shelf.labels.png")).unwrap();
        let err = load_photo_dir(dir.path(), &classes)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("shelf.labels.png") && err.contains("(6, 6)"),
            "{err}"
        );
        // A map of another size too.
        GrayImage::new(10, 10)
            .save(dir.path().join("shelf.labels.png"))
            .unwrap();
        let err = load_photo_dir(dir.path(), &classes)
            .unwrap_err()
            .to_string();
        assert!(err.contains("shelf.labels.png"), "{err}");
        // A map without names.
        std::fs::remove_file(dir.path().join(LABELS_FILE)).unwrap();
        let err = load_photo_dir(dir.path(), &classes)
            .unwrap_err()
            .to_string();
        assert!(err.contains("labels.json"), "{err}");
    }

    #[test]
    fn captured_models_are_listed_often_enough_for_their_share() {
        // Two models among eight procedural objects at half the heap: four copies each.
        assert_eq!(model_copies(8, 2, 0.5), 4);
        let share = |p: usize, c: usize, s: f64| {
            let k = model_copies(p, c, s) * c;
            k as f64 / (k + p) as f64
        };
        for (p, c, s) in [(8, 2, 0.5), (8, 1, 0.3), (9, 3, 0.75), (2, 5, 0.5)] {
            assert!((share(p, c, s) - s).abs() < 0.15 || model_copies(p, c, s) == 1);
        }
        assert_eq!(model_copies(0, 2, 0.5), 1);
        assert_eq!(model_copies(8, 0, 0.5), 1);
    }

    #[test]
    fn fast_patch_lookups_match_the_per_pixel_ones() {
        let bank = BackgroundBank::build(
            &BackgroundConfig {
                bin_scenes: 1,
                built_in_photos: true,
                photo_dirs: vec![],
                bin_exclude: vec![],
                bin_clutter: true,
                bin_models: vec![],
                bin_model_share: 0.5,
            },
            &ClassList::from_names(&["drill_1"]).unwrap(),
            2,
        )
        .unwrap();
        let mut rng = sample_rng(4, Stream::SegTrain, 0);
        for _ in 0..12 {
            let p = bank.random_patch(&mut rng, 64, 64);
            let (labels, depth) = bank.patch_labels_depth(&p, 64, 64);
            assert_eq!(labels, bank.patch_labels(&p, 64, 64));
            assert_eq!(depth, bank.patch_depth(&p, 64, 64));
            let fast = bank.patch_rgb(&p, 64, 64);
            let slow = bank.patch_rgb_per_pixel(&p, 64, 64);
            for (a, b) in fast.pixels().zip(slow.pixels()) {
                for c in 0..3 {
                    assert!((a[c] as i32 - b[c] as i32).abs() <= 1, "{a:?} {b:?}");
                }
            }
        }
    }

    #[test]
    fn bin_backgrounds_label_class_objects_and_nothing_else() {
        let classes = ClassList::from_names(&["drill_1", "brush"]).unwrap();
        let config = BackgroundConfig {
            bin_scenes: 2,
            built_in_photos: true,
            photo_dirs: vec![],
            bin_exclude: vec![],
            bin_clutter: true,
            bin_models: vec![],
            bin_model_share: 0.5,
        };
        let bank = BackgroundBank::build(&config, &classes, 3).unwrap();
        assert_eq!(bank.items.len(), 2 + BUILT_IN_PHOTOS.len());
        for bg in &bank.items[..2] {
            let labels = bg.labels.as_ref().unwrap();
            assert!(labels.pixels().all(|p| p[0] <= 2));
            assert!(bg.depth_m.as_ref().unwrap().iter().any(|&d| d > 0.5));
        }
        // The same seed renders the same backgrounds.
        let again = BackgroundBank::build(&config, &classes, 3).unwrap();
        assert_eq!(bank.items[1].rgb, again.items[1].rgb);
        // Without the clutter every heaped object is a class: far more labelled pixels.
        let labelled = |bank: &BackgroundBank| -> usize {
            bank.items[..2]
                .iter()
                .map(|b| {
                    b.labels
                        .as_ref()
                        .unwrap()
                        .pixels()
                        .filter(|p| p[0] > 0)
                        .count()
                })
                .sum()
        };
        let classes_only = BackgroundBank::build(
            &BackgroundConfig {
                bin_clutter: false,
                ..config.clone()
            },
            &classes,
            3,
        )
        .unwrap();
        assert!(
            labelled(&classes_only) > 2 * labelled(&bank),
            "{} labelled pixels without the clutter, {} with",
            labelled(&classes_only),
            labelled(&bank)
        );
        let mut rng = sample_rng(1, Stream::SegTrain, 0);
        for _ in 0..20 {
            let p = bank.random_patch(&mut rng, 320, 320);
            let img = bank.patch_rgb(&p, 320, 320);
            assert_eq!(img.dimensions(), (320, 320));
            let (x0, y0, x1, y1) = p.to_background.bounds_of(0.0, 0.0, 320.0, 320.0);
            let bg = &bank.items[p.index];
            assert!(x0 >= -1e-9 && y0 >= -1e-9);
            assert!(x1 <= bg.rgb.width() as f64 + 1e-9 && y1 <= bg.rgb.height() as f64 + 1e-9);
        }
    }
}
