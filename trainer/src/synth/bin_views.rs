//! Views of each object model cut from simulated heaps of the object models, for the pose
//! samples.
//!
//! Why: the pose net is trained on the turntable's views — the object on one of two resting
//! faces, seen from the rig's camera at its one elevation, near the image centre, alone — and
//! asked on the robot about objects lying any way up in a heap, seen from above, anywhere in the
//! frame, partly hidden by their neighbours and lit by the bin's light. Its own rotation on the
//! rendered bin scenes stayed at about 60° (sessions 24–29, `BENCHMARKS.md`) however well it fit
//! its validation views (7.6°), and views rendered from the whole sphere ([`super::rendered`])
//! did not move it. These views are what the runtime crops from a heap.
//!
//! How: bin scenes ([`render_bin_frame_in`], their own random stream) heaped from the object
//! models' captured clouds as surfels ([`super::surfels`], never the simulator's meshes of the
//! objects: those are the evaluation's) and from the procedural objects that are no class
//! (clutter), seen by the simulated SR300 with its colour noise and depth. Every instance of a
//! class that does not touch the frame's border and shows at least [`MIN_AREA_SHARE`] of its
//! class's median captured mask (at the reference distance) becomes a view: its visible pixels,
//! scaled by `z / reference_distance` about the pixel of the model's centre (`z` the median of
//! the SR300's depth over the instance, as the runtime measures it), so the object appears at the
//! scale the runtime's crop gives it, and the true pose moved along the ray through that centre
//! to the same scale. Neighbours' pixels are left out of the cut-out (the pose crops push every
//! pixel off the mask to red), so what they leave is the mask's shape: the real occlusion of a
//! heap. Views are taken in frame order until each class has its count (or the frames run out),
//! so the same seed gives the same views.
//!
//! Training views only, like the rendered ones: the validation split stays the captured views.

use super::background::render_bin_frame_in;
use super::source::{rotated_extent, ObjectModel, View, CUTOUT_MARGIN_PX};
use super::surfels::surfel_mesh;
use super::{Split, Stream};
use crate::error::{Result, TrainError};
use crate::object_model::{cloud_bounds, ViewRecord};
use image::{Rgba, RgbaImage};
use kreisel_hal::geometry::{Pose, PoseRecord};
use kreisel_models::classes::BACKGROUND_ID;
use kreisel_sim::objects::{load_object, procedural_names, SimObject};
use nalgebra::{Point3, Translation3, Vector3};
use rayon::prelude::*;

/// `seq_` number given to bin views in their [`ViewRecord`] (no capture sequence has it).
pub const BIN_SEQUENCE: u32 = 998;

/// A heaped instance becomes a view when its visible pixels, scaled to the reference distance,
/// are at least this share of its class's median captured mask.
pub const MIN_AREA_SHARE: f64 = 0.35;

/// About this share of a heap are object models, the rest clutter.
pub const MODEL_SHARE: f64 = 0.75;

/// Bin frames rendered at a time (in parallel) before counting what they gave.
const FRAMES_PER_ROUND: u64 = 8;

/// Name of bin view `index` of a class.
pub fn bin_view_name(index: u32) -> String {
    format!("bin_{index:04}")
}

/// One class's model as a heap object: the model's surfels (the simulator centres a mesh on
/// its bounding box) and the offset from the model frame to that centred frame.
struct HeapObject {
    object: SimObject,
    /// `centred = model + offset` (metres).
    offset_m: Vector3<f64>,
    /// The centre of the cloud's bounding box, model frame (the point the pose net locates).
    centre_m: Point3<f64>,
}

fn heap_object(m: &ObjectModel) -> Result<HeapObject> {
    let what = m.dir.join("cloud.ply").display().to_string();
    let mesh = surfel_mesh(&m.cloud, &what)?;
    let (lo, hi) = mesh
        .bounding_box()
        .ok_or_else(|| TrainError::invalid(&what, "an empty surfel mesh"))?;
    let offset_m = Vector3::from_fn(|k, _| -(f64::from(lo[k]) + f64::from(hi[k])) / 2.0);
    let object = SimObject::from_mesh(&m.name, mesh, m.symmetry.clone())
        .map_err(|e| TrainError::invalid(&what, e.to_string()))?;
    let (lo, hi) = cloud_bounds(&m.cloud);
    let centre_m = Point3::from(Vector3::from_fn(|j, _| (lo[j] + hi[j]) / 2.0));
    Ok(HeapObject {
        object,
        offset_m,
        centre_m,
    })
}

/// Up to `count` bin views of each of `models` (in their order; see the module documentation),
/// from bin frames of `seed`; at most `max_frames` frames are rendered.
pub fn bin_views(
    models: &[ObjectModel],
    count: u32,
    seed: u64,
    max_frames: u64,
) -> Result<Vec<Vec<View>>> {
    let mut out: Vec<Vec<View>> = vec![Vec::new(); models.len()];
    if count == 0 || models.is_empty() {
        return Ok(out);
    }
    let heap: Vec<HeapObject> = models.iter().map(heap_object).collect::<Result<_>>()?;
    let mut objects: Vec<SimObject> = procedural_names()
        .iter()
        .filter(|n| !models.iter().any(|m| m.name == **n))
        .map(|n| load_object(n).map_err(TrainError::from))
        .collect::<Result<_>>()?;
    let clutter = objects.len();
    let copies = super::background::model_copies(clutter, models.len(), MODEL_SHARE);
    for _ in 0..copies {
        objects.extend(heap.iter().map(|h| h.object.clone()));
    }
    // class ids only for the models; clutter is 0
    let class_of: Vec<u8> = (0..objects.len())
        .map(|i| {
            i.checked_sub(clutter)
                .map_or(BACKGROUND_ID, |k| models[k % models.len()].class_id)
        })
        .collect();
    let min_area: Vec<f64> = models
        .iter()
        .map(|m| {
            let mut a: Vec<u32> = m.views.iter().map(|v| v.mask_px).collect();
            a.sort_unstable();
            MIN_AREA_SHARE * f64::from(a.get(a.len() / 2).copied().unwrap_or(0))
        })
        .collect();
    let mut frame = 0u64;
    while frame < max_frames && out.iter().any(|v| (v.len() as u32) < count) {
        let end = (frame + FRAMES_PER_ROUND).min(max_frames);
        let found: Vec<Vec<(usize, View)>> = (frame..end)
            .into_par_iter()
            .map(|i| {
                let bin = render_bin_frame_in(&objects, &class_of, seed, Stream::BinViews, i);
                cut_views(&bin, models, &heap, clutter, &min_area)
            })
            .collect();
        for (k, view) in found.into_iter().flatten() {
            if (out[k].len() as u32) < count {
                let mut view = view;
                view.name = bin_view_name(out[k].len() as u32);
                view.record.stop = out[k].len() as u32;
                out[k].push(view);
            }
        }
        frame = end;
    }
    Ok(out)
}

/// The views one bin frame gives: `(model index, view)` in instance order.
fn cut_views(
    bin: &super::background::BinFrame,
    models: &[ObjectModel],
    heap: &[HeapObject],
    clutter: usize,
    min_area: &[f64],
) -> Vec<(usize, View)> {
    let f = &bin.frame;
    let (w, h) = (f.colour.width(), f.colour.height());
    // every instance's pixels and valid depths, in raster order, and whether it touches the
    // border: one pass over the frame
    let n = bin.instances.len();
    let mut pixels: Vec<Vec<(u32, u32)>> = vec![Vec::new(); n];
    let mut depths: Vec<Vec<f64>> = vec![Vec::new(); n];
    let mut touches = vec![false; n];
    for y in 0..h {
        for x in 0..w {
            let id = bin.instance_map[(y * w + x) as usize] as usize;
            let Some(i) = id.checked_sub(1).filter(|&i| i < n) else {
                continue;
            };
            touches[i] |= x == 0 || y == 0 || x + 1 == w || y + 1 == h;
            pixels[i].push((x, y));
            let d = f.depth.get_pixel(x, y).0[0];
            if d != 0 && d != u16::MAX {
                depths[i].push(f64::from(d) * f.depth_scale_m);
            }
        }
    }
    let mut views = Vec::new();
    for (i, inst) in bin.instances.iter().enumerate() {
        let Some(k) = inst.object.checked_sub(clutter).map(|k| k % models.len()) else {
            continue;
        };
        let id = i as u32 + 1;
        let (m, ho) = (&models[k], &heap[k]);
        let (pixels, depths) = (&pixels[i], &mut depths[i]);
        if touches[i] || pixels.is_empty() {
            continue;
        }
        let camera_from_model = inst.camera_from_object * Translation3::from(ho.offset_m);
        let z = if depths.is_empty() {
            camera_from_model.translation.z
        } else {
            depths.sort_by(|a, b| a.total_cmp(b));
            depths[depths.len() / 2]
        };
        let s = z / m.reference_distance_m;
        if !(s.is_finite() && s > 0.05) {
            continue;
        }
        if pixels.len() as f64 * s * s < min_area[k] {
            continue;
        }
        let c = camera_from_model * ho.centre_m;
        let Some(p0) = f.intrinsics.project(&c) else {
            continue;
        };
        if let Some(v) = scaled_view(bin, id, pixels, p0, s, camera_from_model, c.coords, m) {
            views.push((k, v));
        }
    }
    views
}

/// The instance's pixels scaled by `s` about `p0` as a cut-out in the scaled camera's pixels,
/// with the pose moved along the ray through the centre `c` (camera frame) to depth `c.z / s`
/// (the cut-out may reach beyond the frame: the pose samples lay it on their own background);
/// `None` when no pixel is left.
#[allow(clippy::too_many_arguments)]
fn scaled_view(
    bin: &super::background::BinFrame,
    id: u32,
    pixels: &[(u32, u32)],
    p0: (f64, f64),
    s: f64,
    camera_from_model: Pose,
    c: Vector3<f64>,
    m: &ObjectModel,
) -> Option<View> {
    let f = &bin.frame;
    let (w, h) = (f.colour.width(), f.colour.height());
    let to_scaled = |x: f64, y: f64| (p0.0 + (x - p0.0) * s, p0.1 + (y - p0.1) * s);
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for &(x, y) in pixels {
        let (a, b) = to_scaled(f64::from(x), f64::from(y));
        let (c, d) = to_scaled(f64::from(x + 1), f64::from(y + 1));
        (x0, y0, x1, y1) = (x0.min(a), y0.min(b), x1.max(c), y1.max(d));
    }
    let margin = f64::from(CUTOUT_MARGIN_PX);
    let (cx0, cy0) = ((x0 - margin).floor(), (y0 - margin).floor());
    let (cx1, cy1) = ((x1 + margin).ceil(), (y1 + margin).ceil());
    let (ox, oy) = (cx0 as i32, cy0 as i32);
    let mut rgba = RgbaImage::new((cx1 - cx0) as u32, (cy1 - cy0) as u32);
    let mut centres = Vec::new();
    let (mut bx0, mut by0, mut bx1, mut by1) = (i32::MAX, i32::MAX, i32::MIN, i32::MIN);
    for yy in 0..rgba.height() {
        for xx in 0..rgba.width() {
            // the scaled pixel's centre in the frame (nearest pixel, as the runtime samples)
            let (gx, gy) = (ox + xx as i32, oy + yy as i32);
            let (sx, sy) = (f64::from(gx) + 0.5, f64::from(gy) + 0.5);
            let (fx, fy) = (p0.0 + (sx - p0.0) / s, p0.1 + (sy - p0.1) / s);
            if fx < 0.0 || fy < 0.0 || fx >= f64::from(w) || fy >= f64::from(h) {
                continue;
            }
            let (px, py) = (fx as u32, fy as u32);
            if bin.instance_map[(py * w + px) as usize] != id {
                continue;
            }
            let col = f.colour.get_pixel(px, py).0;
            rgba.put_pixel(xx, yy, Rgba([col[0], col[1], col[2], 255]));
            centres.push([f64::from(xx) + 0.5, f64::from(yy) + 0.5]);
            (bx0, by0, bx1, by1) = (bx0.min(gx), by0.min(gy), bx1.max(gx + 1), by1.max(gy + 1));
        }
    }
    if centres.is_empty() {
        return None;
    }
    // the centre on the same ray at depth c.z / s: the translation that puts it there
    let rotation = camera_from_model.rotation;
    let centre_model = camera_from_model.inverse() * Point3::from(c);
    let t = c / s - rotation * centre_model.coords;
    let camera_from_object = Pose::from_parts(Translation3::from(t), rotation);
    let record = ViewRecord {
        sequence: BIN_SEQUENCE,
        stop: 0,
        turntable_angle_deg: 0.0,
        rgbd_from_object: PoseRecord::from(&camera_from_object),
        still_from_object: None,
        // in the scaled camera's pixels, clamped to the frame as a box of a capture would be
        rgbd_box_px: [
            bx0.max(0) as u32,
            by0.max(0) as u32,
            (bx1 - bx0).max(0) as u32,
            (by1 - by0).max(0) as u32,
        ],
        still_box_px: [0; 4],
        depth_scale_m: None,
    };
    Some(View {
        name: String::new(),
        record,
        split: Split::Train,
        offset_px: [ox, oy],
        mask_px: centres.len() as u32,
        rotated_extent_px: rotated_extent(&centres, &m.intrinsics),
        rgba,
        depth_m: None,
        camera_from_object,
    })
}
