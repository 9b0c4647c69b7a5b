//! The object models a dataset is made from, loaded once: each captured SR300 view as a cut-out
//! (RGBA, alpha = mask, cropped to its mask box), its depth, its pose and its split.

use super::{sample_rng, Split, Stream};
use crate::align::{read_ply, PointCloud};
use crate::error::{Result, TrainError};
use crate::object_model::{ObjectModelRecord, ViewRecord};
use image::RgbaImage;
use kreisel_hal::fsutil::read_json;
use kreisel_hal::geometry::{Intrinsics, Pose};
use kreisel_models::symmetry::Symmetry;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Pixels kept around a view's mask box in its cut-out (room for bilinear sampling).
pub const CUTOUT_MARGIN_PX: u32 = 2;

/// Directions (over half a turn) over which a mask's extent is measured for the pose crop.
const EXTENT_DIRECTIONS: usize = 32;

/// One captured SR300 view of an object.
#[derive(Debug, Clone)]
pub struct View {
    /// `seq_SS_stop_MMM`.
    pub name: String,
    pub record: ViewRecord,
    pub split: Split,
    /// Where the cut-out's top-left pixel sits in the camera image.
    pub offset_px: [i32; 2],
    /// The cut-out: colour, alpha 255 on the object's mask and 0 elsewhere.
    pub rgba: RgbaImage,
    /// Depth in metres per cut-out pixel (0: none), when the model has depth cut-outs.
    pub depth_m: Option<Vec<f32>>,
    pub camera_from_object: Pose,
    /// Pixels of the mask.
    pub mask_px: u32,
    /// Largest side of the mask's bounding box over every in-plane rotation, pixels.
    pub rotated_extent_px: f64,
}

impl View {
    /// Distance of the object origin from the camera, metres.
    pub fn distance_m(&self) -> f64 {
        self.camera_from_object.translation.vector.norm()
    }

    /// The mask value (0 or 255) of cut-out pixel `(x, y)`.
    pub fn alpha(&self, x: u32, y: u32) -> u8 {
        self.rgba.get_pixel(x, y)[3]
    }
}

/// One class: an object model and its views.
#[derive(Debug, Clone)]
pub struct ObjectModel {
    /// Class id (1-based, the label value).
    pub class_id: u8,
    pub name: String,
    pub dir: PathBuf,
    pub record: ObjectModelRecord,
    /// The SR300 colour camera the views were taken with.
    pub intrinsics: Intrinsics,
    pub symmetry: Symmetry,
    pub views: Vec<View>,
    /// Views rendered from the model's cloud ([`super::rendered`]), then views cut from
    /// simulated heaps of the models ([`super::bin_views`]), for the pose samples, training
    /// split only; empty unless asked for. Indexed after `views` by
    /// [`ObjectModel::pose_view`].
    pub rendered: Vec<View>,
    /// The fused cloud of the model folder (object frame, metres).
    pub cloud: PointCloud,
    /// Side of the square pose crop in camera pixels: the largest rotated extent of any view
    /// plus 10 %, so every view fits under every in-plane rotation (thesis ch. 5).
    pub pose_crop_px: u32,
    /// Median distance of the object origin from the camera over the views, metres: the
    /// distance at which `pose_crop_px` holds (a runtime seeing the object at depth `z` scales
    /// its crop by `reference_distance_m / z` to give the network the same scale).
    pub reference_distance_m: f64,
}

impl ObjectModel {
    /// Views of one split.
    pub fn views_of(&self, split: Split) -> impl Iterator<Item = (usize, &View)> {
        self.views
            .iter()
            .enumerate()
            .filter(move |(_, v)| v.split == split)
    }

    /// The views pose samples are made from: the captured ones of `split`, then (training
    /// only) the rendered ones, each with its index for [`ObjectModel::pose_view`].
    pub fn pose_views_of(&self, split: Split) -> impl Iterator<Item = (usize, &View)> {
        let n = self.views.len();
        self.views_of(split).chain(
            self.rendered
                .iter()
                .enumerate()
                .filter(move |(_, v)| v.split == split)
                .map(move |(i, v)| (n + i, v)),
        )
    }

    /// View `index` of [`ObjectModel::pose_views_of`]: a captured view below `views.len()`, a
    /// rendered one from there.
    pub fn pose_view(&self, index: usize) -> Option<&View> {
        self.views
            .get(index)
            .or_else(|| self.rendered.get(index.checked_sub(self.views.len())?))
    }
}

/// `splits.json`: per class, the views of each split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitRecord {
    pub val_fraction: f64,
    pub classes: Vec<ClassSplit>,
}

/// One class's split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassSplit {
    pub class_id: u8,
    pub name: String,
    pub train: Vec<String>,
    pub val: Vec<String>,
}

impl SplitRecord {
    pub fn of(models: &[ObjectModel], val_fraction: f64) -> Self {
        let names = |m: &ObjectModel, s| m.views_of(s).map(|(_, v)| v.name.clone()).collect();
        Self {
            val_fraction,
            classes: models
                .iter()
                .map(|m| ClassSplit {
                    class_id: m.class_id,
                    name: m.name.clone(),
                    train: names(m, Split::Train),
                    val: names(m, Split::Val),
                })
                .collect(),
        }
    }
}

/// How many of `n` views go to validation: `round(n · fraction)`, at least one when there are
/// two or more views and the fraction is positive, never all of them.
pub fn validation_count(n: usize, fraction: f64) -> usize {
    if n < 2 || fraction <= 0.0 {
        return 0;
    }
    ((n as f64 * fraction).round() as usize).clamp(1, n - 1)
}

/// Loads the model folder `dir` as class `class_id`, assigning its views to splits (a seeded
/// shuffle per class).
pub fn load_model(dir: &Path, class_id: u8, seed: u64, val_fraction: f64) -> Result<ObjectModel> {
    let record: ObjectModelRecord = read_json(&dir.join("model.json"))?;
    let intrinsics = record.calibration.rgbd.intrinsics;
    let views_dir = dir.join("views");
    let mut names: Vec<String> = std::fs::read_dir(&views_dir)
        .map_err(|e| TrainError::file("list", &views_dir, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("view.json").is_file())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(TrainError::bad_file(
            &views_dir,
            "no views (folders with a view.json): is this an object model folder (kreisel train model)?",
        ));
    }
    let mut views = Vec::with_capacity(names.len());
    for name in &names {
        views.push(load_view(&views_dir.join(name), name, &intrinsics)?);
    }
    let mut order: Vec<usize> = (0..views.len()).collect();
    order.shuffle(&mut sample_rng(seed, Stream::Split, class_id as u64));
    for &i in order
        .iter()
        .take(validation_count(views.len(), val_fraction))
    {
        views[i].split = Split::Val;
    }
    let extent = views
        .iter()
        .map(|v| v.rotated_extent_px)
        .fold(0.0f64, f64::max);
    let mut distances: Vec<f64> = views.iter().map(|v| v.distance_m()).collect();
    distances.sort_by(|a, b| a.total_cmp(b));
    let reference_distance_m = distances[distances.len() / 2];
    let cloud_path = dir.join("cloud.ply");
    let cloud = read_ply(&cloud_path)?;
    Ok(ObjectModel {
        class_id,
        name: record.name.clone(),
        dir: dir.to_path_buf(),
        symmetry: record.symmetry.clone(),
        intrinsics,
        views,
        rendered: Vec::new(),
        cloud,
        pose_crop_px: (extent * 1.1).ceil().max(8.0) as u32,
        reference_distance_m,
        record,
    })
}

fn load_view(dir: &Path, name: &str, intrinsics: &Intrinsics) -> Result<View> {
    let record: ViewRecord = read_json(&dir.join("view.json"))?;
    let rgb_path = dir.join("rgb.png");
    let full = image::open(&rgb_path)
        .map_err(|e| TrainError::image(&rgb_path, e))?
        .into_rgba8();
    if full.width() != intrinsics.width || full.height() != intrinsics.height {
        return Err(TrainError::bad_file(
            &rgb_path,
            format!(
                "{}×{} pixels, but the model's SR300 intrinsics are {}×{}",
                full.width(),
                full.height(),
                intrinsics.width,
                intrinsics.height
            ),
        ));
    }
    let [bx, by, bw, bh] = record.rgbd_box_px;
    // Checked: the box is read from a file, and a wrapped `bx + bw` (release builds) would
    // pass the bounds check.
    let inside =
        |start: u32, len: u32, size: u32| start.checked_add(len).is_some_and(|e| e <= size);
    if bw == 0 || bh == 0 || !inside(bx, bw, full.width()) || !inside(by, bh, full.height()) {
        return Err(TrainError::bad_file(
            dir.join("view.json"),
            format!(
                "rgbd_box_px {:?} is empty or outside the image",
                record.rgbd_box_px
            ),
        ));
    }
    let x0 = bx.saturating_sub(CUTOUT_MARGIN_PX);
    let y0 = by.saturating_sub(CUTOUT_MARGIN_PX);
    // Inside the image (checked above), so `bx + bw` fits; the margin saturates.
    let x1 = (bx + bw).saturating_add(CUTOUT_MARGIN_PX).min(full.width());
    let y1 = (by + bh)
        .saturating_add(CUTOUT_MARGIN_PX)
        .min(full.height());
    let rgba = image::imageops::crop_imm(&full, x0, y0, x1 - x0, y1 - y0).to_image();
    let depth_path = dir.join("depth.png");
    let depth_m = match record.depth_scale_m {
        Some(scale) if depth_path.is_file() => {
            let depth = crate::mask::load_depth(&depth_path)?;
            if depth.dimensions() != full.dimensions() {
                return Err(TrainError::bad_file(
                    &depth_path,
                    format!(
                        "{:?} pixels, rgb.png has {:?}",
                        depth.dimensions(),
                        full.dimensions()
                    ),
                ));
            }
            let mut d = Vec::with_capacity(rgba.len() / 4);
            for y in y0..y1 {
                for x in x0..x1 {
                    d.push((depth.get_pixel(x, y)[0] as f64 * scale) as f32);
                }
            }
            Some(d)
        }
        _ => None,
    };
    let mut pixels = Vec::new();
    for (x, y, p) in rgba.enumerate_pixels() {
        if p[3] != 0 {
            pixels.push([x as f64 + 0.5, y as f64 + 0.5]);
        }
    }
    if pixels.is_empty() {
        return Err(TrainError::bad_file(
            &rgb_path,
            "the cut-out's mask (alpha) is empty",
        ));
    }
    let camera_from_object = record.rgbd_from_object.to_pose("rgbd_from_object")?;
    Ok(View {
        name: name.to_string(),
        split: Split::Train,
        offset_px: [x0 as i32, y0 as i32],
        mask_px: pixels.len() as u32,
        rotated_extent_px: rotated_extent(&pixels, intrinsics),
        depth_m,
        rgba,
        camera_from_object,
        record,
    })
}

/// Largest side of the bounding box of pixel squares centred at `centres` over in-plane
/// rotations (measured over `EXTENT_DIRECTIONS` directions; the pixel square adds one pixel's
/// diagonal). Anisotropic focal lengths stretch the rotation: the extent is measured in the
/// `fx` scale and converted back with the larger of the two.
pub fn rotated_extent(centres: &[[f64; 2]], intrinsics: &Intrinsics) -> f64 {
    let (sx, sy) = (1.0 / intrinsics.fx, 1.0 / intrinsics.fy);
    let f_max = intrinsics.fx.max(intrinsics.fy);
    let mut best = 0.0f64;
    for k in 0..EXTENT_DIRECTIONS {
        let a = std::f64::consts::PI * k as f64 / EXTENT_DIRECTIONS as f64;
        let (s, c) = a.sin_cos();
        let (mut lo0, mut hi0, mut lo1, mut hi1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for p in centres {
            let (x, y) = (p[0] * sx, p[1] * sy);
            let d0 = x * c + y * s;
            let d1 = -x * s + y * c;
            lo0 = lo0.min(d0);
            hi0 = hi0.max(d0);
            lo1 = lo1.min(d1);
            hi1 = hi1.max(d1);
        }
        best = best.max((hi0 - lo0).max(hi1 - lo1) * f_max);
    }
    // Sampling the directions misses at most a factor 1 / cos(π / 2N) of the true maximum.
    let slack = 1.0 / (std::f64::consts::PI / (2.0 * EXTENT_DIRECTIONS as f64)).cos();
    best * slack + std::f64::consts::SQRT_2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_takes_a_share_but_never_all() {
        assert_eq!(validation_count(0, 0.2), 0);
        assert_eq!(validation_count(1, 0.2), 0);
        assert_eq!(validation_count(2, 0.2), 1);
        assert_eq!(validation_count(40, 0.2), 8);
        assert_eq!(validation_count(40, 0.0), 0);
        assert_eq!(validation_count(3, 1.0), 2);
    }

    /// A view folder with a 64 × 48 cut-out (object in the bottom-right 10 × 10 corner) and
    /// `rgbd_box_px = box_px`.
    fn view_dir(dir: &Path, box_px: [u32; 4]) -> Intrinsics {
        let intr = Intrinsics::from_hfov(64, 48, 1.0);
        let rgba = RgbaImage::from_fn(64, 48, |x, y| {
            let a = if x >= 54 && y >= 38 { 255 } else { 0 };
            image::Rgba([10, 20, 30, a])
        });
        kreisel_hal::fsutil::write_png_atomic(&dir.join("rgb.png"), &rgba).unwrap();
        let record = ViewRecord {
            sequence: 0,
            stop: 0,
            turntable_angle_deg: 0.0,
            rgbd_from_object: kreisel_hal::geometry::PoseRecord::from(&Pose::identity()),
            still_from_object: None,
            rgbd_box_px: box_px,
            still_box_px: [0; 4],
            depth_scale_m: None,
        };
        kreisel_hal::fsutil::write_json_atomic(&dir.join("view.json"), &record).unwrap();
        intr
    }

    #[test]
    fn view_boxes_near_u32_max_are_refused_not_wrapped() {
        let tmp = tempfile::tempdir().unwrap();
        // The box that fits exactly at the image's corner loads.
        let intr = view_dir(tmp.path(), [54, 38, 10, 10]);
        let v = load_view(tmp.path(), "v", &intr).unwrap();
        assert_eq!(v.offset_px, [52, 36]);
        assert_eq!(v.rgba.dimensions(), (12, 12));
        assert_eq!(v.mask_px, 100);
        // `x + w` wraps to 4 (or `y + h` to 2) in u32: inside the image if added unchecked.
        for bad in [
            [u32::MAX - 5, 0, 10, 10],
            [0, u32::MAX - 7, 10, 10],
            [u32::MAX, u32::MAX, u32::MAX, u32::MAX],
            [1, 1, u32::MAX, 5],
            [55, 38, 10, 10],
            [54, 38, 0, 10],
        ] {
            let intr = view_dir(tmp.path(), bad);
            let err = load_view(tmp.path(), "v", &intr)
                .expect_err("box outside the image")
                .to_string();
            assert!(
                err.contains("rgbd_box_px") && err.contains("view.json"),
                "{bad:?}: {err}"
            );
        }
    }

    #[test]
    fn rotated_extent_of_a_bar_is_its_length_at_any_angle() {
        let intr = Intrinsics::from_hfov(640, 480, 1.0);
        // A 100 × 1 bar: its rotated extent is its length (plus the pixel diagonal).
        let bar: Vec<[f64; 2]> = (0..100).map(|x| [x as f64 + 0.5, 10.5]).collect();
        let e = rotated_extent(&bar, &intr);
        assert!((99.0..101.5).contains(&e), "{e}");
        // A 60 × 60 square reaches its diagonal at 45°.
        let mut square = Vec::new();
        for y in 0..60 {
            for x in 0..60 {
                square.push([x as f64 + 0.5, y as f64 + 0.5]);
            }
        }
        let e = rotated_extent(&square, &intr);
        let diag = 59.0 * std::f64::consts::SQRT_2;
        assert!(e >= diag && e < diag + 2.0, "{e}");
    }
}
