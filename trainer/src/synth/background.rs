//! Background scenes for synthetic data: annotated ones (the simulator's bin scenes: exact
//! labels and depth, standing in for the thesis's hand-annotated real scenes) and unlabelled
//! clutter (real photos: the ones built in, plus any the operator adds).

use super::warp::{sample_label, sample_rgb, Affine2};
use super::{sample_rng, Stream};
use image::{GrayImage, Rgb, RgbImage};
use kreisel_hal::geometry::{look_at, Intrinsics};
use kreisel_hal::sim::objects::{load_object, procedural_names};
use kreisel_hal::sim::raster::render;
use kreisel_hal::sim::scene::bin_scene;
use kreisel_hal::sim::sensors::{noisy_colour, sr300_depth, Sr300Model};
use kreisel_hal::{HalError, Result};
use kreisel_models::classes::{ClassList, BACKGROUND_ID};
use nalgebra::{Point3, Vector3};
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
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
    /// A photo from the operator's `--backgrounds` folder (unlabelled).
    Photo { path: PathBuf },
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
            BackgroundSource::Photo { path } => path.display().to_string(),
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
}

impl Default for BackgroundConfig {
    fn default() -> Self {
        Self {
            bin_scenes: 12,
            built_in_photos: true,
            photo_dirs: Vec::new(),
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
    /// there are clutter (label 0).
    pub fn build(config: &BackgroundConfig, classes: &ClassList, seed: u64) -> Result<Self> {
        let objects = procedural_names()
            .iter()
            .map(|n| load_object(n))
            .collect::<Result<Vec<_>>>()?;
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
                    .map_err(|e| {
                        HalError::invalid(format!("built-in photo {name}"), e.to_string())
                    })?
                    .into_rgb8();
                items.push(photo(BackgroundSource::BuiltIn { name: name.into() }, rgb));
            }
        }
        for dir in &config.photo_dirs {
            for path in photo_files(dir)? {
                let rgb = image::open(&path)
                    .map_err(|e| HalError::bad_file(&path, e.to_string()))?
                    .into_rgb8();
                if rgb.width() < 32 || rgb.height() < 32 {
                    return Err(HalError::bad_file(&path, "smaller than 32 × 32 pixels"));
                }
                items.push(photo(BackgroundSource::Photo { path }, rgb));
            }
        }
        if items.is_empty() {
            return Err(HalError::invalid(
                "backgrounds",
                "no backgrounds: ask for bin scenes, the built-in photos or a photo folder",
            ));
        }
        Ok(Self { items })
    }

    /// A random window of a random background for an output of `width × height`: zoomed so the
    /// window covers 35–100 % of the largest window that fits, anywhere, mirrored half the time.
    pub fn random_patch(&self, rng: &mut impl Rng, width: u32, height: u32) -> Patch {
        let index = rng.random_range(0..self.items.len());
        let bg = &self.items[index];
        let (bw, bh) = (bg.rgb.width() as f64, bg.rgb.height() as f64);
        let fit = (bw / width as f64).min(bh / height as f64);
        let zoom = fit * rng.random_range(0.35..=1.0);
        let (ww, wh) = (width as f64 * zoom, height as f64 * zoom);
        let x0 = rng.random_range(0.0..=(bw - ww).max(0.0));
        let y0 = rng.random_range(0.0..=(bh - wh).max(0.0));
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

    /// The patch's colour, bilinear.
    pub fn patch_rgb(&self, patch: &Patch, width: u32, height: u32) -> RgbImage {
        let bg = &self.items[patch.index];
        RgbImage::from_fn(width, height, |x, y| {
            let (bx, by) = patch.to_background.apply(x as f64 + 0.5, y as f64 + 0.5);
            let c = sample_rgb(&bg.rgb, bx, by);
            Rgb([c[0].round() as u8, c[1].round() as u8, c[2].round() as u8])
        })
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

/// PNG and JPEG files of `dir`, sorted (so the bank's order is deterministic).
fn photo_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| HalError::file("list", dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .map(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
                .unwrap_or(false)
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(HalError::bad_file(
            dir,
            "no PNG or JPEG photos in this folder",
        ));
    }
    Ok(files)
}

/// Bin scene `index`: 6–18 procedural objects in the tote, seen by the simulated SR300 from
/// 0.7–1.05 m above at a random tilt, with its colour noise and depth holes.
fn render_bin_background(
    objects: &[kreisel_hal::sim::objects::SimObject],
    class_of: &[u8],
    seed: u64,
    index: u64,
) -> Background {
    let mut rng = sample_rng(seed, Stream::Backgrounds, index);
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
    let labels = GrayImage::from_fn(out.width, out.height, |x, y| {
        let id = out.instance[(y * out.width + x) as usize] as usize;
        let class = if id >= 1 && id <= bin.placements.len() {
            class_of[bin.placements[id - 1].0]
        } else {
            BACKGROUND_ID
        };
        image::Luma([class])
    });
    let depth_m = depth
        .pixels()
        .map(|p| (p[0] as f64 * model.depth_scale_m) as f32)
        .collect();
    Background {
        source: BackgroundSource::BinScene {
            seed: scene_seed,
            objects: count,
        },
        rgb: colour,
        labels: Some(labels),
        depth_m: Some(depth_m),
        focal_px: Some(intrinsics.fx),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bin_backgrounds_label_class_objects_and_nothing_else() {
        let classes = ClassList::from_names(&["drill_1", "brush"]).unwrap();
        let config = BackgroundConfig {
            bin_scenes: 2,
            built_in_photos: true,
            photo_dirs: vec![],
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
