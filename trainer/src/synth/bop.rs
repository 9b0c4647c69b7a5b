//! The pose set as a BOP dataset (bop.felk.cvut.cz; the files `bop_toolkit_lib.inout` reads),
//! so that BOP's loaders, pose-error metrics and evaluation scripts work on Kreisel's data.
//!
//! `DIR/pose/` is the dataset root (layout in the [`super`] module docs):
//!
//! - `camera.json`: `cx, cy, fx, fy, width, height, depth_scale` of the source SR300 colour
//!   camera (the first model's intrinsics). Lens distortion is not representable in BOP and is
//!   not written.
//! - `models/models_info.json`, `models/obj_NNNNNN.ply` (obj id = class id): the model's fused
//!   cloud in millimetres as an ASCII PLY with `x y z nx ny nz red green blue` vertex
//!   properties. It is a point cloud: the PLY has **no faces**. BOP's readers and the
//!   vertex-based pose errors (ADD, ADI, MSSD, MSPD) work on it; the renderer-based tools (VSD,
//!   `calc_gt_info`, `calc_gt_masks`) need a mesh and do not.
//! - `{train,val}/NNNNNN/` (scene id = class id): `rgb/NNNNNN.png`, `mask/NNNNNN_000000.png`,
//!   `mask_visib/NNNNNN_000000.png` (one annotated instance per image, gt id 0),
//!   `scene_gt.json`, `scene_camera.json`, `scene_gt_info.json` and Kreisel's own
//!   `samples.json` (the [`PoseSampleRecord`]s, ordered by image id).
//!
//! Conventions converted on the way out (and documented where they are read back):
//!
//! - **Pixel coordinates.** Kreisel puts pixel centres at `(i + 0.5, j + 0.5)`; BOP (like
//!   OpenCV) at integers. Every `cam_K` and `camera.json` therefore has `cx − 0.5, cy − 0.5`
//!   ([`pixel_corner_k`] converts back).
//! - **Boxes.** BOP's `[x, y, w, h]` (bop_toolkit's `calc_2d_bbox`) has `w = x_max − x_min`
//!   (no `+ 1`); the record's boxes count pixels (`w = x_max − x_min + 1`). Empty boxes stay
//!   `[-1, -1, -1, -1]`.
//! - **Units.** Translations and model points in millimetres, rotations as row-major 3 × 3
//!   `cam_R_m2c` (`camera_from_object`).
//! - **Depth.** No depth images are written: `depth_scale` is 1.0 and `px_count_valid` (pixels
//!   with valid depth in BOP) equals `px_count_all`.
//!
//! JSON objects keyed by image / object id are written in numeric key order (like bop_toolkit's
//! `save_scene_gt`), one entry per line.

use super::pose::{PoseSample, PoseSampleRecord};
use super::source::ObjectModel;
use super::Split;
use crate::align::PointCloud;
use crate::error::{Result, TrainError};
use kreisel_hal::fsutil::{read_json, write_atomic, write_json_atomic, write_png_atomic};
use kreisel_hal::geometry::Intrinsics;
use kreisel_models::symmetry::Symmetry;
use nalgebra::{Point3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Model points are rounded to this many millimetres before they are written (and before the
/// diameter and extents are computed from them, so the JSON matches the PLY exactly).
pub const MODEL_RESOLUTION_MM: f64 = 1e-4;

/// `DIR/pose/<split>/<class_id:06>`: the BOP scene of one class and split.
pub fn scene_dir(pose_root: &Path, split: Split, class_id: u8) -> PathBuf {
    pose_root.join(split.name()).join(format!("{class_id:06}"))
}

/// `rgb/NNNNNN.png` of image `image_id` in `scene_dir`.
pub fn rgb_path(scene_dir: &Path, image_id: u32) -> PathBuf {
    scene_dir.join("rgb").join(format!("{image_id:06}.png"))
}

/// `mask/NNNNNN_000000.png` (`visible` false) or `mask_visib/NNNNNN_000000.png` (true).
pub fn mask_path(scene_dir: &Path, image_id: u32, visible: bool) -> PathBuf {
    let folder = if visible { "mask_visib" } else { "mask" };
    scene_dir
        .join(folder)
        .join(format!("{image_id:06}_{:06}.png", 0))
}

/// Writes `rgb/`, `mask/` and `mask_visib/` of one sample (atomic PNG writes; safe to call in
/// parallel for different samples). Errors when the three images and the record's `size_px`
/// disagree.
pub fn write_sample(scene_dir: &Path, sample: &PoseSample) -> Result<()> {
    let id = sample.record.image_id;
    let dims = sample.rgb.dimensions();
    let field = |name: &str| format!("pose sample {id} ({}).{name}", scene_dir.display());
    if sample.mask.dimensions() != dims || sample.mask_visib.dimensions() != dims {
        return Err(TrainError::invalid(
            field("mask"),
            format!(
                "rgb is {dims:?} pixels, mask {:?}, mask_visib {:?}",
                sample.mask.dimensions(),
                sample.mask_visib.dimensions()
            ),
        ));
    }
    if dims != (sample.record.size_px, sample.record.size_px) {
        return Err(TrainError::invalid(
            field("size_px"),
            format!("{} but the image is {dims:?} pixels", sample.record.size_px),
        ));
    }
    write_png_atomic(&rgb_path(scene_dir, id), &sample.rgb)?;
    write_png_atomic(&mask_path(scene_dir, id, false), &sample.mask)?;
    Ok(write_png_atomic(
        &mask_path(scene_dir, id, true),
        &sample.mask_visib,
    )?)
}

/// One ground-truth instance of `scene_gt.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BopGt {
    /// `camera_from_object`'s rotation, 3 × 3 row-major.
    #[serde(rename = "cam_R_m2c")]
    pub cam_r_m2c: [f64; 9],
    /// `camera_from_object`'s translation, millimetres.
    pub cam_t_m2c: [f64; 3],
    /// The object (= class) id.
    pub obj_id: u32,
}

/// One image of `scene_camera.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BopCamera {
    /// Intrinsics, 3 × 3 row-major, BOP's pixel convention (pixel centres at integers; see
    /// [`pixel_corner_k`]).
    #[serde(rename = "cam_K")]
    pub cam_k: [f64; 9],
    /// Depth units per millimetre (1.0: no depth images are written).
    pub depth_scale: f64,
}

/// One instance of `scene_gt_info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BopGtInfo {
    /// Box of the object's mask without occlusion, BOP's `[x, y, w, h]` (`w = x_max − x_min`;
    /// `[-1; 4]` when empty).
    pub bbox_obj: [i32; 4],
    /// Box of the visible mask, the same convention.
    pub bbox_visib: [i32; 4],
    /// Pixels of the mask without occlusion.
    pub px_count_all: u64,
    /// Pixels of the mask with valid depth: equal to `px_count_all` (no depth is written).
    pub px_count_valid: u64,
    /// Pixels of the visible mask.
    pub px_count_visib: u64,
    /// `px_count_visib / px_count_valid` (0 when nothing is valid).
    pub visib_fract: f64,
}

/// One image of a BOP scene as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct BopImage {
    pub image_id: u32,
    /// The instances (gt id = index).
    pub gt: Vec<BopGt>,
    pub camera: BopCamera,
    /// Per instance, the same order as `gt`.
    pub gt_info: Vec<BopGtInfo>,
}

/// A BOP scene as read back by [`read_scene`].
#[derive(Debug, Clone, PartialEq)]
pub struct BopScene {
    pub dir: PathBuf,
    /// Ordered by image id, which runs `0..images.len()`.
    pub images: Vec<BopImage>,
    /// `samples.json` (Kreisel's ground truth), ordered by image id; `None` when the scene has
    /// none (a BOP scene not written by Kreisel).
    pub samples: Option<Vec<PoseSampleRecord>>,
}

/// `camera.json` at the dataset root.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BopCameraFile {
    /// BOP's pixel convention (centres at integers).
    pub cx: f64,
    pub cy: f64,
    pub fx: f64,
    pub fy: f64,
    pub width: u32,
    pub height: u32,
    pub depth_scale: f64,
}

/// A continuous symmetry of `models_info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BopContinuousSymmetry {
    /// Unit axis, object frame.
    pub axis: [f64; 3],
    /// A point of the axis, millimetres.
    pub offset: [f64; 3],
}

/// One object of `models_info.json` (millimetres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BopModelInfo {
    /// Largest distance between two model points (exact over the written points: [`diameter`]).
    pub diameter: f64,
    pub min_x: f64,
    pub min_y: f64,
    pub min_z: f64,
    pub size_x: f64,
    pub size_y: f64,
    pub size_z: f64,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_continuous: Vec<BopContinuousSymmetry>,
    /// 4 × 4 row-major object-frame transforms (translation in mm), identity excluded.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_discrete: Vec<[f64; 16]>,
}

/// Kreisel's pixel-corner intrinsics (centres at `i + 0.5`) → BOP's (centres at integers).
pub fn bop_k(k: &[f64; 9]) -> [f64; 9] {
    let mut out = *k;
    out[2] -= 0.5 * k[8];
    out[5] -= 0.5 * k[8];
    out
}

/// BOP's intrinsics (pixel centres at integers) → Kreisel's pixel-corner convention.
pub fn pixel_corner_k(k: &[f64; 9]) -> [f64; 9] {
    let mut out = *k;
    out[2] += 0.5 * k[8];
    out[5] += 0.5 * k[8];
    out
}

/// A record's pixel-counting box `[x, y, w, h]` → BOP's (`w = x_max − x_min`); empty boxes
/// (`w` or `h` ≤ 0) become `[-1; 4]`.
pub fn bop_bbox(b: [i32; 4]) -> [i32; 4] {
    if b[2] <= 0 || b[3] <= 0 {
        [-1; 4]
    } else {
        [b[0], b[1], b[2] - 1, b[3] - 1]
    }
}

/// The `scene_gt.json` entry of a record.
pub fn gt_of(record: &PoseSampleRecord) -> Result<BopGt> {
    let pose = record
        .camera_from_object
        .to_pose(&format!("samples[{}].camera_from_object", record.image_id))?;
    let m = pose.rotation.to_rotation_matrix();
    let m = m.matrix();
    let mut r = [0.0; 9];
    for row in 0..3 {
        for col in 0..3 {
            r[row * 3 + col] = m[(row, col)];
        }
    }
    let t = pose.translation.vector * 1000.0;
    Ok(BopGt {
        cam_r_m2c: r,
        cam_t_m2c: [t.x, t.y, t.z],
        obj_id: record.class_id as u32,
    })
}

/// The `scene_gt_info.json` entry of a record.
pub fn gt_info_of(record: &PoseSampleRecord) -> BopGtInfo {
    let all = record.px_count_all as u64;
    let visib = record.px_count_visib as u64;
    BopGtInfo {
        bbox_obj: bop_bbox(record.bbox_obj),
        bbox_visib: bop_bbox(record.bbox_visib),
        px_count_all: all,
        px_count_valid: all,
        px_count_visib: visib,
        visib_fract: if all > 0 {
            visib as f64 / all as f64
        } else {
            0.0
        },
    }
}

/// A JSON object keyed by ids, in numeric order, one entry per line.
fn id_keyed_json<T: Serialize>(path: &Path, entries: &[(u32, T)]) -> Result<Vec<u8>> {
    let mut s = String::from("{");
    for (i, (id, value)) in entries.iter().enumerate() {
        let v = serde_json::to_string(value)
            .map_err(|e| TrainError::invalid("json", format!("{}: {e}", path.display())))?;
        let sep = if i + 1 < entries.len() { "," } else { "" };
        let _ = write!(s, "\n  \"{id}\": {v}{sep}");
    }
    s.push_str(if entries.is_empty() { "}\n" } else { "\n}\n" });
    Ok(s.into_bytes())
}

/// Writes `scene_gt.json`, `scene_camera.json`, `scene_gt_info.json` and `samples.json` of one
/// scene from its records (sorted by image id). Errors when the ids are not `0..n` without
/// gaps or repeats, or the records mix classes or splits.
pub fn write_scene_files(scene_dir: &Path, records: &[PoseSampleRecord]) -> Result<()> {
    let mut sorted: Vec<&PoseSampleRecord> = records.iter().collect();
    sorted.sort_by_key(|r| r.image_id);
    for (i, r) in sorted.iter().enumerate() {
        if r.image_id as usize != i {
            return Err(TrainError::invalid(
                format!("pose samples of {}", scene_dir.display()),
                format!(
                    "image ids must run 0..{} without gaps or repeats; position {i} has id {}",
                    sorted.len(),
                    r.image_id
                ),
            ));
        }
        if r.class_id != sorted[0].class_id || r.split != sorted[0].split {
            return Err(TrainError::invalid(
                format!("pose samples of {}", scene_dir.display()),
                format!(
                    "one scene is one class and split: image {} is class {} ({}), image 0 class {} ({})",
                    r.image_id,
                    r.class_id,
                    r.split.name(),
                    sorted[0].class_id,
                    sorted[0].split.name()
                ),
            ));
        }
    }
    let mut gt = Vec::with_capacity(sorted.len());
    let mut cam = Vec::with_capacity(sorted.len());
    let mut info = Vec::with_capacity(sorted.len());
    for r in &sorted {
        gt.push((r.image_id, [gt_of(r)?]));
        cam.push((
            r.image_id,
            BopCamera {
                cam_k: bop_k(&r.cam_k),
                depth_scale: 1.0,
            },
        ));
        info.push((r.image_id, [gt_info_of(r)]));
    }
    let path = scene_dir.join("scene_gt.json");
    write_atomic(&path, &id_keyed_json(&path, &gt)?)?;
    let path = scene_dir.join("scene_camera.json");
    write_atomic(&path, &id_keyed_json(&path, &cam)?)?;
    let path = scene_dir.join("scene_gt_info.json");
    write_atomic(&path, &id_keyed_json(&path, &info)?)?;
    let samples: Vec<&PoseSampleRecord> = sorted;
    Ok(write_json_atomic(
        &scene_dir.join("samples.json"),
        &samples,
    )?)
}

/// Reads an id-keyed BOP JSON file: keys must be decimal integers.
fn read_id_keyed<T: serde::de::DeserializeOwned>(path: &Path) -> Result<BTreeMap<u32, T>> {
    let raw: BTreeMap<String, T> = read_json(path)?;
    let mut out = BTreeMap::new();
    for (k, v) in raw {
        let id: u32 = k.parse().map_err(|_| {
            TrainError::bad_file(path, format!("key `{k}` is not an image / object id"))
        })?;
        if out.insert(id, v).is_some() {
            return Err(TrainError::bad_file(path, format!("id {id} appears twice")));
        }
    }
    Ok(out)
}

/// Reads a BOP scene back: per image id the ground truth (`cam_R_m2c` row-major, `cam_t_m2c`
/// in mm, `obj_id`), the camera (`cam_K` in BOP's pixel convention) and the gt info, plus
/// `samples.json` when there is one. Errors name the file and id when the files disagree on
/// the image ids, the ids are not `0..n`, or an image's instance lists differ in length.
pub fn read_scene(scene_dir: &Path) -> Result<BopScene> {
    let gt_path = scene_dir.join("scene_gt.json");
    let cam_path = scene_dir.join("scene_camera.json");
    let info_path = scene_dir.join("scene_gt_info.json");
    let samples_path = scene_dir.join("samples.json");
    let gt: BTreeMap<u32, Vec<BopGt>> = read_id_keyed(&gt_path)?;
    let mut cam: BTreeMap<u32, BopCamera> = read_id_keyed(&cam_path)?;
    let mut info: BTreeMap<u32, Vec<BopGtInfo>> = read_id_keyed(&info_path)?;
    let samples: Option<Vec<PoseSampleRecord>> = if samples_path.exists() {
        Some(read_json(&samples_path)?)
    } else {
        None
    };
    for (path, n, ids) in [
        (
            &cam_path,
            cam.len(),
            cam.keys().copied().collect::<Vec<_>>(),
        ),
        (&info_path, info.len(), info.keys().copied().collect()),
    ] {
        if n != gt.len() || !ids.iter().zip(gt.keys()).all(|(a, b)| a == b) {
            return Err(TrainError::bad_file(
                path,
                format!(
                    "its image ids differ from scene_gt.json's ({n} ids, scene_gt.json has {})",
                    gt.len()
                ),
            ));
        }
    }
    let mut images = Vec::with_capacity(gt.len());
    for (i, (id, instances)) in gt.into_iter().enumerate() {
        if id as usize != i {
            return Err(TrainError::bad_file(
                &gt_path,
                format!("image ids must run 0..n without gaps: id {id} at position {i}"),
            ));
        }
        let camera = cam
            .remove(&id)
            .ok_or_else(|| TrainError::bad_file(&cam_path, format!("no entry for image {id}")))?;
        let gt_info = info
            .remove(&id)
            .ok_or_else(|| TrainError::bad_file(&info_path, format!("no entry for image {id}")))?;
        if gt_info.len() != instances.len() {
            return Err(TrainError::bad_file(
                &info_path,
                format!(
                    "image {id} has {} instances, scene_gt.json {}",
                    gt_info.len(),
                    instances.len()
                ),
            ));
        }
        images.push(BopImage {
            image_id: id,
            gt: instances,
            camera,
            gt_info,
        });
    }
    if let Some(samples) = &samples {
        if samples.len() != images.len()
            || samples
                .iter()
                .enumerate()
                .any(|(i, s)| s.image_id as usize != i)
        {
            return Err(TrainError::bad_file(
                &samples_path,
                format!(
                    "{} samples, not the {} images of scene_gt.json ordered by image id",
                    samples.len(),
                    images.len()
                ),
            ));
        }
    }
    Ok(BopScene {
        dir: scene_dir.to_path_buf(),
        images,
        samples,
    })
}

/// Writes `camera.json`, `models/models_info.json` and `models/obj_NNNNNN.ply` (obj id = class
/// id). The camera is the first model's SR300 colour camera.
pub fn write_root(pose_root: &Path, models: &[ObjectModel]) -> Result<()> {
    let objects: Vec<RootObject> = models
        .iter()
        .map(|m| RootObject {
            obj_id: m.class_id as u32,
            name: &m.name,
            cloud: &m.cloud,
            symmetry: &m.symmetry,
        })
        .collect();
    let camera = models
        .first()
        .map(|m| &m.intrinsics)
        .ok_or_else(|| TrainError::invalid("models", "no object models for the BOP export"))?;
    write_root_parts(pose_root, camera, &objects)
}

/// What [`write_root`] needs of one model.
struct RootObject<'a> {
    obj_id: u32,
    name: &'a str,
    cloud: &'a PointCloud,
    symmetry: &'a Symmetry,
}

fn write_root_parts(pose_root: &Path, camera: &Intrinsics, objects: &[RootObject]) -> Result<()> {
    let k = bop_k(&[
        camera.fx, 0.0, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0,
    ]);
    write_json_atomic(
        &pose_root.join("camera.json"),
        &BopCameraFile {
            cx: k[2],
            cy: k[5],
            fx: camera.fx,
            fy: camera.fy,
            width: camera.width,
            height: camera.height,
            depth_scale: 1.0,
        },
    )?;
    let models_dir = pose_root.join("models");
    let mut infos = Vec::with_capacity(objects.len());
    for o in objects {
        if infos.iter().any(|(id, _)| *id == o.obj_id) {
            return Err(TrainError::invalid(
                "models",
                format!("two models have class id {}", o.obj_id),
            ));
        }
        let field = format!("model {} (class {}).cloud", o.name, o.obj_id);
        let points_mm = model_points_mm(o.cloud);
        let (ply, info) = model_files(&field, o.cloud, &points_mm, o.symmetry)?;
        write_atomic(&models_dir.join(format!("obj_{:06}.ply", o.obj_id)), &ply)?;
        infos.push((o.obj_id, info));
    }
    infos.sort_by_key(|(id, _)| *id);
    let path = models_dir.join("models_info.json");
    Ok(write_atomic(&path, &id_keyed_json(&path, &infos)?)?)
}

/// Reads `models/models_info.json`.
pub fn read_models_info(pose_root: &Path) -> Result<BTreeMap<u32, BopModelInfo>> {
    read_id_keyed(&pose_root.join("models").join("models_info.json"))
}

/// Reads `camera.json`.
pub fn read_camera(pose_root: &Path) -> Result<BopCameraFile> {
    Ok(read_json(&pose_root.join("camera.json"))?)
}

/// The cloud's points in millimetres, rounded to [`MODEL_RESOLUTION_MM`].
fn model_points_mm(cloud: &PointCloud) -> Vec<Point3<f64>> {
    // Dividing the integer count by 1/resolution is correctly rounded: the nearest double to
    // the 4-decimal value, so the JSON prints it without float noise.
    let per_mm = (1.0 / MODEL_RESOLUTION_MM).round();
    let q = |v: f64| (v * 1000.0 * per_mm).round() / per_mm;
    cloud
        .points_m
        .iter()
        .map(|p| Point3::new(q(p.x), q(p.y), q(p.z)))
        .collect()
}

/// The ASCII PLY and the models_info entry of one model.
fn model_files(
    field: &str,
    cloud: &PointCloud,
    points_mm: &[Point3<f64>],
    symmetry: &Symmetry,
) -> Result<(Vec<u8>, BopModelInfo)> {
    if points_mm.is_empty() {
        return Err(TrainError::invalid(field, "the cloud has no points"));
    }
    if points_mm
        .iter()
        .any(|p| !p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(TrainError::invalid(field, "a point is not finite"));
    }
    let n = points_mm.len();
    let normals = cloud.has_normals();
    if !cloud.normals.is_empty() && !normals {
        return Err(TrainError::invalid(
            field,
            format!("{} normals for {n} points", cloud.normals.len()),
        ));
    }
    let colours = !cloud.colours_rgb.is_empty();
    if colours && cloud.colours_rgb.len() != n {
        return Err(TrainError::invalid(
            field,
            format!("{} colours for {n} points", cloud.colours_rgb.len()),
        ));
    }
    let mut s = String::with_capacity(64 * n + 512);
    s.push_str("ply\nformat ascii 1.0\ncomment kreisel object model (point cloud, millimetres)\n");
    let _ = writeln!(s, "element vertex {n}");
    for p in ["x", "y", "z"] {
        let _ = writeln!(s, "property float {p}");
    }
    if normals {
        for p in ["nx", "ny", "nz"] {
            let _ = writeln!(s, "property float {p}");
        }
    }
    if colours {
        for p in ["red", "green", "blue"] {
            let _ = writeln!(s, "property uchar {p}");
        }
    }
    s.push_str("element face 0\nproperty list uchar int vertex_indices\nend_header\n");
    for (i, p) in points_mm.iter().enumerate() {
        let _ = write!(s, "{:.4} {:.4} {:.4}", p.x, p.y, p.z);
        if normals {
            let nv = cloud.normals[i];
            let _ = write!(s, " {:.6} {:.6} {:.6}", nv.x, nv.y, nv.z);
        }
        if colours {
            let [r, g, b] = cloud.colours_rgb[i];
            let _ = write!(s, " {r} {g} {b}");
        }
        s.push('\n');
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points_mm {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let mut info = BopModelInfo {
        diameter: diameter(points_mm),
        min_x: lo[0],
        min_y: lo[1],
        min_z: lo[2],
        size_x: tidy(hi[0] - lo[0]),
        size_y: tidy(hi[1] - lo[1]),
        size_z: tidy(hi[2] - lo[2]),
        symmetries_continuous: Vec::new(),
        symmetries_discrete: Vec::new(),
    };
    if let Some(axis) = symmetry.continuous_axis() {
        info.symmetries_continuous.push(BopContinuousSymmetry {
            axis: axis.into_inner().into(),
            offset: [0.0; 3],
        });
    }
    info.symmetries_discrete = symmetry
        .discrete_elements()
        .iter()
        .map(transform_rows)
        .collect();
    Ok((s.into_bytes(), info))
}

/// A difference of two [`MODEL_RESOLUTION_MM`]-rounded values, rounded the same way (removes
/// the subtraction's float noise; the value is unchanged beyond 1e-9 mm).
fn tidy(v: f64) -> f64 {
    let per_mm = (1.0 / MODEL_RESOLUTION_MM).round();
    (v * per_mm).round() / per_mm
}

/// A rotation about the object origin as BOP's 4 × 4 row-major transform, translation 0 mm.
pub fn transform_rows(rotation: &UnitQuaternion<f64>) -> [f64; 16] {
    let r = rotation.to_rotation_matrix();
    let m = r.matrix();
    let mut out = [0.0; 16];
    for row in 0..3 {
        for col in 0..3 {
            out[row * 4 + col] = m[(row, col)];
        }
    }
    out[15] = 1.0;
    out
}

/// The largest distance between two of `points` (0 for fewer than two), **exact** up to
/// floating-point rounding: a lower bound `L` comes from the extreme points along 13
/// directions; a point `p` can only end a pair longer than `L` if its upper bound (the smaller
/// of the distance to the farthest corner of the bounding box and `|p − c| + R` for the box
/// centre `c` and the cloud's radius `R` about it) reaches `L`; the exact maximum is then taken
/// over all pairs of those candidates (in parallel). Elongated and box-like clouds prune to a
/// few per cent; a ball-like cloud keeps most points and costs `O(n²)` (a 40 000-point cloud:
/// well under a second in an optimised build on two cores).
pub fn diameter(points: &[Point3<f64>]) -> f64 {
    if points.len() < 2 {
        return 0.0;
    }
    let mut lo = points[0];
    let mut hi = points[0];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let centre = nalgebra::center(&lo, &hi);
    let radius = points
        .iter()
        .map(|p| (p - centre).norm())
        .fold(0.0f64, f64::max);
    // Extremes along the axes, the face diagonals and the body diagonals.
    let mut extremes: Vec<usize> = Vec::new();
    for d in [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [1.0, 1.0, 0.0],
        [1.0, -1.0, 0.0],
        [1.0, 0.0, 1.0],
        [1.0, 0.0, -1.0],
        [0.0, 1.0, 1.0],
        [0.0, 1.0, -1.0],
        [1.0, 1.0, 1.0],
        [1.0, 1.0, -1.0],
        [1.0, -1.0, 1.0],
        [-1.0, 1.0, 1.0],
    ] {
        let d = Vector3::from(d);
        let (mut imin, mut imax) = (0, 0);
        for (i, p) in points.iter().enumerate() {
            if p.coords.dot(&d) < points[imin].coords.dot(&d) {
                imin = i;
            }
            if p.coords.dot(&d) > points[imax].coords.dot(&d) {
                imax = i;
            }
        }
        extremes.push(imin);
        extremes.push(imax);
    }
    let mut best_sq = 0.0f64;
    for &i in &extremes {
        for &j in &extremes {
            best_sq = best_sq.max((points[i] - points[j]).norm_squared());
        }
    }
    let lower = best_sq.sqrt();
    let candidates: Vec<Point3<f64>> = points
        .iter()
        .filter(|p| {
            let mut far_sq = 0.0;
            for a in 0..3 {
                let d = (p[a] - lo[a]).abs().max((hi[a] - p[a]).abs());
                far_sq += d * d;
            }
            let bound = far_sq.sqrt().min((*p - centre).norm() + radius);
            // A hair of slack so rounding in the bound never drops a true endpoint.
            bound >= lower * (1.0 - 1e-12)
        })
        .copied()
        .collect();
    let exact_sq = (0..candidates.len())
        .into_par_iter()
        .map(|i| {
            let p = candidates[i];
            candidates[i + 1..]
                .iter()
                .map(|q| (p - q).norm_squared())
                .fold(0.0f64, f64::max)
        })
        .reduce(|| 0.0, f64::max);
    exact_sq.max(best_sq).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use kreisel_hal::geometry::PoseRecord;
    use proptest::prelude::*;

    fn brute_diameter(points: &[Point3<f64>]) -> f64 {
        let mut best = 0.0f64;
        for p in points {
            for q in points {
                best = best.max((p - q).norm());
            }
        }
        best
    }

    proptest! {
        #[test]
        fn diameter_is_exact(
            pts in prop::collection::vec((-50.0..50.0f64, -20.0..20.0f64, -80.0..80.0f64), 1..200),
            ball in any::<bool>(),
        ) {
            let points: Vec<Point3<f64>> = pts
                .iter()
                .map(|&(x, y, z)| {
                    let p = Point3::new(x, y, z);
                    // Project onto a sphere to exercise the case where little is pruned.
                    if ball && p.coords.norm() > 1e-6 { Point3::from(p.coords.normalize() * 30.0) } else { p }
                })
                .collect();
            let d = diameter(&points);
            let b = brute_diameter(&points);
            prop_assert!((d - b).abs() <= 1e-9 * b.max(1.0), "{d} vs {b}");
        }
    }

    #[test]
    fn diameter_of_degenerate_clouds() {
        assert_eq!(diameter(&[]), 0.0);
        assert_eq!(diameter(&[Point3::new(1.0, 2.0, 3.0)]), 0.0);
        let same = vec![Point3::new(1.0, 2.0, 3.0); 5];
        assert_eq!(diameter(&same), 0.0);
        let seg = [Point3::new(0.0, 0.0, 0.0), Point3::new(3.0, 4.0, 12.0)];
        assert!((diameter(&seg) - 13.0).abs() < 1e-12);
    }

    #[test]
    fn discrete_symmetries_are_the_nontrivial_turns() {
        let info = |sym: &Symmetry| {
            let mut cloud = PointCloud::default();
            cloud.points_m.push(Point3::new(0.01, 0.0, 0.0));
            let points = model_points_mm(&cloud);
            model_files("m", &cloud, &points, sym).unwrap().1
        };
        assert!(info(&Symmetry::none()).symmetries_discrete.is_empty());
        let m = info(&Symmetry::cyclic([0.0, 0.0, 1.0], 4).unwrap()).symmetries_discrete;
        assert_eq!(m.len(), 3);
        // 90° about z: x → y.
        let quarter = [
            0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        assert!(
            m.iter()
                .any(|t| t.iter().zip(quarter).all(|(a, b)| (a - b).abs() < 1e-12)),
            "{m:?}"
        );
        // 180°: diag(-1, -1, 1).
        assert!(m
            .iter()
            .any(|t| (t[0] + 1.0).abs() < 1e-12 && (t[5] + 1.0).abs() < 1e-12 && t[10] == 1.0));
        // A roll: its axis as the continuous symmetry and the end-over-end flip (about x:
        // diag(1, -1, -1)) as the discrete one, both written.
        let flip = kreisel_models::symmetry::DiscreteGenerator {
            axis: [1.0, 0.0, 0.0],
            order: 2,
        };
        let roll = info(&Symmetry::new(Some([0.0, 0.0, 3.0]), &[flip]).unwrap());
        assert_eq!(roll.symmetries_continuous.len(), 1);
        assert_eq!(roll.symmetries_continuous[0].axis, [0.0, 0.0, 1.0]);
        assert_eq!(roll.symmetries_discrete.len(), 1);
        let d = roll.symmetries_discrete[0];
        let expected = [
            1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        assert!(
            d.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-12),
            "{d:?}"
        );
        let json = serde_json::to_value(&roll).unwrap();
        assert!(json["symmetries_continuous"].is_array() && json["symmetries_discrete"].is_array());
    }

    #[test]
    fn conventions_convert_both_ways() {
        let k = [600.0, 0.0, 320.0, 0.0, 610.0, 240.0, 0.0, 0.0, 1.0];
        let b = bop_k(&k);
        assert_eq!((b[2], b[5]), (319.5, 239.5));
        assert_eq!(pixel_corner_k(&b), k);
        assert_eq!(bop_bbox([3, 4, 10, 5]), [3, 4, 9, 4]);
        assert_eq!(bop_bbox([-1, -1, -1, -1]), [-1; 4]);
        assert_eq!(bop_bbox([0, 0, 0, 0]), [-1; 4]);
    }

    fn record(image_id: u32, class_id: u8) -> PoseSampleRecord {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1 + image_id as f64);
        let pose = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(0.01 * image_id as f64, -0.02, 0.6),
            q,
        );
        PoseSampleRecord {
            image_id,
            class_id,
            object: "thing".into(),
            split: Split::Train,
            view: "seq_00_stop_000".into(),
            rotation_index: image_id,
            in_plane_deg: 6.0 * image_id as f64,
            window_px: [100.0, 80.0, 200.0],
            size_px: 64,
            origin_px: [32.0, 31.0],
            origin_unit: [0.0, -0.03],
            quaternion_wxyz: kreisel_hal::geometry::quaternion_wxyz(&q),
            camera_from_object: PoseRecord::from(&pose),
            cam_k: [200.0, 0.0, 30.5, 0.0, 201.0, 33.25, 0.0, 0.0, 1.0],
            occlusion: 0.25,
            occluder_px: Some([0, 0, 10, 10]),
            px_count_all: 400,
            px_count_visib: 300,
            bbox_obj: [10, 12, 30, 20],
            bbox_visib: [14, 12, 26, 20],
            background: "photo_01".into(),
        }
    }

    #[test]
    fn scene_files_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let recs: Vec<_> = [2, 0, 1].iter().map(|&i| record(i, 7)).collect();
        write_scene_files(dir.path(), &recs).unwrap();
        let scene = read_scene(dir.path()).unwrap();
        assert_eq!(scene.images.len(), 3);
        for (i, im) in scene.images.iter().enumerate() {
            let r = record(i as u32, 7);
            assert_eq!(im.image_id, i as u32);
            assert_eq!(scene.samples.as_ref().unwrap()[i], r);
            let pose = r.camera_from_object.to_pose("t").unwrap();
            let m = pose.rotation.to_rotation_matrix();
            let g = &im.gt[0];
            assert_eq!(g.obj_id, 7);
            for row in 0..3 {
                for col in 0..3 {
                    assert!((g.cam_r_m2c[row * 3 + col] - m[(row, col)]).abs() < 1e-12);
                }
                assert!(
                    (g.cam_t_m2c[row] - 1000.0 * r.camera_from_object.translation_m[row]).abs()
                        < 1e-9
                );
            }
            assert_eq!(pixel_corner_k(&im.camera.cam_k), r.cam_k);
            assert_eq!(im.camera.depth_scale, 1.0);
            let info = &im.gt_info[0];
            assert_eq!(info.bbox_obj, [10, 12, 29, 19]);
            assert_eq!(info.bbox_visib, [14, 12, 25, 19]);
            assert_eq!(
                (info.px_count_all, info.px_count_valid, info.px_count_visib),
                (400, 400, 300)
            );
            assert!((info.visib_fract - 0.75).abs() < 1e-15);
        }
        // Keys are numeric strings in numeric order, as BOP writes them.
        let text = std::fs::read_to_string(dir.path().join("scene_gt.json")).unwrap();
        let positions: Vec<_> = ["\"0\"", "\"1\"", "\"2\""]
            .iter()
            .map(|k| text.find(k).unwrap())
            .collect();
        assert!(positions.windows(2).all(|w| w[0] < w[1]), "{text}");
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["1"][0]["cam_R_m2c"].as_array().unwrap().len(), 9);
    }

    #[test]
    fn empty_scene_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        write_scene_files(dir.path(), &[]).unwrap();
        assert!(read_scene(dir.path()).unwrap().images.is_empty());
        // A scene without Kreisel's samples.json (any BOP scene) reads, without samples.
        std::fs::remove_file(dir.path().join("samples.json")).unwrap();
        assert_eq!(read_scene(dir.path()).unwrap().samples, None);
    }

    #[test]
    fn gaps_and_mixed_classes_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let err = write_scene_files(dir.path(), &[record(0, 1), record(2, 1)]).unwrap_err();
        assert!(err.to_string().contains("without gaps"), "{err}");
        let err = write_scene_files(dir.path(), &[record(0, 1), record(0, 1)]).unwrap_err();
        assert!(err.to_string().contains("position 1 has id 0"), "{err}");
        let err = write_scene_files(dir.path(), &[record(0, 1), record(1, 2)]).unwrap_err();
        assert!(err.to_string().contains("one class"), "{err}");
    }

    #[test]
    fn read_scene_names_the_file_and_id_at_fault() {
        let dir = tempfile::tempdir().unwrap();
        write_scene_files(dir.path(), &[record(0, 1), record(1, 1)]).unwrap();
        let cam = dir.path().join("scene_camera.json");
        let text = std::fs::read_to_string(&cam)
            .unwrap()
            .replace("\"1\":", "\"5\":");
        std::fs::write(&cam, text).unwrap();
        let err = read_scene(dir.path()).unwrap_err().to_string();
        assert!(err.contains("scene_camera.json"), "{err}");
        let gt = dir.path().join("scene_gt.json");
        let text = std::fs::read_to_string(&gt)
            .unwrap()
            .replace("\"1\":", "\"x\":");
        std::fs::write(&gt, text).unwrap();
        let err = read_scene(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("scene_gt.json") && err.contains("`x`"),
            "{err}"
        );
    }

    #[test]
    fn root_files_describe_the_cloud() {
        let dir = tempfile::tempdir().unwrap();
        let mut cloud = PointCloud::default();
        for (i, p) in [
            [0.0, 0.0, 0.0],
            [0.03, 0.0, 0.0],
            [0.0, 0.04, 0.0],
            [0.0, 0.0, -0.012],
        ]
        .iter()
        .enumerate()
        {
            cloud.points_m.push(Point3::from(*p));
            cloud.normals.push(Vector3::z());
            cloud.colours_rgb.push([i as u8, 10, 20]);
        }
        let intr = Intrinsics::from_hfov(640, 480, 1.0);
        let sym = Symmetry::cyclic([0.0, 0.0, 2.0], 2).unwrap();
        let none = Symmetry::none();
        let objects = [
            RootObject {
                obj_id: 3,
                name: "b",
                cloud: &cloud,
                symmetry: &sym,
            },
            RootObject {
                obj_id: 1,
                name: "a",
                cloud: &cloud,
                symmetry: &none,
            },
        ];
        write_root_parts(dir.path(), &intr, &objects).unwrap();
        let cam = read_camera(dir.path()).unwrap();
        assert_eq!((cam.width, cam.height), (640, 480));
        assert!((cam.cx - (intr.cx - 0.5)).abs() < 1e-12);
        let info = read_models_info(dir.path()).unwrap();
        assert_eq!(info.keys().copied().collect::<Vec<_>>(), vec![1, 3]);
        let i3 = &info[&3];
        assert!((i3.diameter - 50.0).abs() < 1e-9, "{}", i3.diameter);
        assert_eq!((i3.min_x, i3.min_y, i3.min_z), (0.0, 0.0, -12.0));
        assert_eq!((i3.size_x, i3.size_y, i3.size_z), (30.0, 40.0, 12.0));
        assert_eq!(i3.symmetries_discrete.len(), 1);
        assert!((i3.symmetries_discrete[0][0] + 1.0).abs() < 1e-12);
        assert!(
            info[&1].symmetries_discrete.is_empty() && info[&1].symmetries_continuous.is_empty()
        );
        let ply = std::fs::read_to_string(dir.path().join("models/obj_000003.ply")).unwrap();
        assert!(ply.starts_with("ply\nformat ascii 1.0\n"));
        assert!(ply.contains("element vertex 4\n") && ply.contains("property float nx\n"));
        let body: Vec<&str> = ply.split("end_header\n").nth(1).unwrap().lines().collect();
        assert_eq!(body.len(), 4);
        assert_eq!(
            body[1],
            "30.0000 0.0000 0.0000 0.000000 0.000000 1.000000 1 10 20"
        );
        let dup = [
            RootObject {
                obj_id: 1,
                name: "a",
                cloud: &cloud,
                symmetry: &none,
            },
            RootObject {
                obj_id: 1,
                name: "b",
                cloud: &cloud,
                symmetry: &none,
            },
        ];
        assert!(write_root_parts(dir.path(), &intr, &dup).is_err());
        let empty = PointCloud::default();
        let bad = [RootObject {
            obj_id: 1,
            name: "a",
            cloud: &empty,
            symmetry: &none,
        }];
        let err = write_root_parts(dir.path(), &intr, &bad)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no points") && err.contains("model a"),
            "{err}"
        );
    }
}
