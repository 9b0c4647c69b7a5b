//! Masks completed from the refined poses.
//!
//! The segmentation net misses parts of objects it knows: a dark grip on the dark bin floor, a
//! thin handle, a face in shadow (`kreisel eval`'s `confusion`: a third of one object's pixels
//! taken for background). Once ICP has put the object's model on the observed depth, the model
//! says where the rest of the object is. For each instance whose refined pose explains the
//! observed surface (ICP's inliers minus the free space the model claims, at least
//! [`MIN_FIT`]):
//!
//! 1. **Render** the model's camera-facing points as oriented discs (surfels) of radius
//!    [`SPLAT_SCALE`] × the model's point spacing: each frame pixel near a point's projection
//!    casts its ray onto the point's tangent plane, and counts when it hits within the disc;
//!    the nearest hit per pixel is the model's depth there. Discs seen edge-on (their normal
//!    within [`MIN_COS`] of perpendicular to the ray) are left out: they would smear the
//!    silhouette outwards.
//! 2. **Check against the depth and the net**: a rendered pixel joins the instance only when
//!    the net called it background but still gave the object at least [`MIN_PROBABILITY`],
//!    and the observed depth there lies within [`DEPTH_TOLERANCE_M`] of the model's or is
//!    missing (the SR300 loses depth on the same dark, shiny and thin parts the net misses).
//!    Something in front (an occluder) or behind (the floor beside a silhouette) keeps the
//!    net's label; a pixel the net gave another object keeps it too. Where the depth is
//!    missing nothing contradicts the model, and the discs swell its silhouette by up to a
//!    radius: such pixels beside the object are claimed when the net gave the object
//!    [`MIN_PROBABILITY`] there. Shrinking the silhouette by a disc radius for them was
//!    measured and left out: it lost more of the objects' missing pixels than it kept floor
//!    (BENCHMARKS.md "Runtime", mask completion).
//!
//! The instance map, the instance's pixel count and box follow; `completed_pixels` counts what
//! was added. Best fits go first, so where two posed models overlap the better one claims the
//! pixel. The net's own labels stay available beside the completed ones
//! ([`crate::Perception::net_labels`]), so its figures can be told apart from the pipeline's.

use crate::perception::{pose_of, Detection};
use crate::refine::{DepthView, ModelIndex};
use nalgebra::Vector3;

/// Refined poses whose fit (inlier fraction − free-space fraction) is at least this complete
/// their masks: below it the model may sit on the wrong surface, and would claim its pixels.
pub const MIN_FIT: f64 = 0.5;

/// A rendered pixel joins the instance when the observed depth is within this of the model's,
/// metres: the SR300's noise at a bin's distance plus the discs' flatness on curved surfaces.
pub const DEPTH_TOLERANCE_M: f64 = 0.008;

/// Disc radius over the model's mean point spacing: large enough that neighbouring discs
/// overlap (the points are a thinned sample of the surface), small enough that the
/// silhouette does not swell by more than a spacing.
pub const SPLAT_SCALE: f64 = 0.8;

/// Discs whose normal is closer than this (cosine) to perpendicular to the ray are skipped.
pub const MIN_COS: f64 = 0.25;

/// The least probability the net must give the object at a pixel for completion to claim
/// it: the net's doubt, not its argmax, is the evidence. Measured on the demo's nets
/// (BENCHMARKS.md "Runtime", mask completion): with 0 (the depth alone decides) the known
/// objects' mean IoU fell 0.692 → 0.687; 0.02–0.05 kept it (0.692–0.693) and the new
/// objects' gain (0.594 → 0.638); 0.1 and 0.2 gave less of it (0.634, 0.622).
pub const MIN_PROBABILITY: f32 = 0.05;

/// The frame-size depth buffer the models are rendered into (reused between frames).
#[derive(Debug, Default)]
pub(crate) struct Splats {
    depth: Vec<f32>,
}

/// What [`complete_masks`] changes: the frame's labels and instance map.
pub(crate) struct Masks<'a> {
    pub labels: &'a mut [u8],
    pub map: &'a mut [u32],
    /// The net's probability of a class at a frame pixel.
    pub probability: &'a dyn Fn(u8, u32, u32) -> f32,
}

/// Whether `d`'s pose is trusted to complete its mask.
fn trusted(d: &Detection) -> Option<f64> {
    let r = d.refinement.as_ref()?;
    let fit = r.inlier_fraction - r.free_space_fraction;
    (fit >= MIN_FIT).then_some(fit)
}

/// Completes the masks of the well-fitted instances (module docs); returns the pixels added.
pub(crate) fn complete_masks(
    models: &[Option<ModelIndex>],
    instances: &mut [Detection],
    masks: Masks,
    view: &DepthView,
    splats: &mut Splats,
) -> u64 {
    let (w, h) = view.depth.dimensions();
    let n = w as usize * h as usize;
    if masks.labels.len() != n || masks.map.len() != n {
        return 0;
    }
    splats.depth.clear();
    splats.depth.resize(n, f32::INFINITY);
    let mut order: Vec<(usize, f64)> = instances
        .iter()
        .enumerate()
        .filter_map(|(i, d)| trusted(d).map(|f| (i, f)))
        .collect();
    order.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut total = 0;
    for (i, _) in order {
        let d = &mut instances[i];
        let (Some(m), Some(Some(model))) = (
            d.camera_from_object,
            models.get(usize::from(d.class_id).wrapping_sub(1)),
        ) else {
            continue;
        };
        let Some(area) = render(model, &pose_of(&m), view, &mut splats.depth) else {
            continue;
        };
        let mut added = 0u64;
        let (mut sx, mut sy) = (0.0, 0.0);
        let mut bbox = d.bbox;
        for y in area[1]..=area[3] {
            for x in area[0]..=area[2] {
                let k = y as usize * w as usize + x as usize;
                let zr = std::mem::replace(&mut splats.depth[k], f32::INFINITY);
                if !zr.is_finite() || masks.labels[k] != 0 || masks.map[k] != 0 {
                    continue;
                }
                if (masks.probability)(d.class_id, x, y) < MIN_PROBABILITY {
                    continue;
                }
                // No reading at all is no contradiction (module docs).
                let observed = view.at(i64::from(x), i64::from(y));
                if observed.is_some_and(|zo| (zo - f64::from(zr)).abs() > DEPTH_TOLERANCE_M) {
                    continue;
                }
                masks.labels[k] = d.class_id;
                masks.map[k] = i as u32 + 1;
                added += 1;
                sx += f64::from(x);
                sy += f64::from(y);
                bbox = [
                    bbox[0].min(x),
                    bbox[1].min(y),
                    bbox[2].max(x),
                    bbox[3].max(y),
                ];
            }
        }
        if added > 0 {
            let all = (d.pixels + added) as f64;
            d.centroid_px = [
                (d.centroid_px[0] * d.pixels as f64 + sx) / all,
                (d.centroid_px[1] * d.pixels as f64 + sy) / all,
            ];
            d.pixels += added;
            d.bbox = bbox;
            d.touches_border |=
                bbox[0] == 0 || bbox[1] == 0 || bbox[2] + 1 >= w || bbox[3] + 1 >= h;
            d.completed_pixels += added;
            total += added;
        }
    }
    total
}

/// Renders `model`'s camera-facing discs at `camera_from_object` into `depth` (frame-size,
/// metres, nearest hit kept); the box `[x0, y0, x1, y1]` (inclusive) of what it touched, or
/// `None` when nothing fell into the frame.
fn render(
    model: &ModelIndex,
    camera_from_object: &kreisel_hal::geometry::Pose,
    view: &DepthView,
    depth: &mut [f32],
) -> Option<[u32; 4]> {
    let k = view.intrinsics;
    let (w, h) = view.depth.dimensions();
    let radius = model.spacing_m() * SPLAT_SCALE;
    if !(radius.is_finite() && radius > 0.0) {
        return None;
    }
    let r2 = radius * radius;
    let mut area: Option<[u32; 4]> = None;
    for (p, n) in model.points().iter().zip(model.normals()) {
        let c = camera_from_object * p;
        let nc: Vector3<f64> = camera_from_object.rotation * n;
        if c.z <= 1e-3 || nc.dot(&c.coords) >= 0.0 {
            continue;
        }
        if nc.dot(&c.coords).abs() < MIN_COS * c.coords.norm() {
            continue;
        }
        let Some((u0, v0)) = k.project(&c) else {
            continue;
        };
        // The disc's pixels: its radius in pixels at its depth, bounded by the frame.
        let rp = radius * k.fx.max(k.fy) / c.z;
        let (xa, xb) = ((u0 - rp).floor(), (u0 + rp).ceil());
        let (ya, yb) = ((v0 - rp).floor(), (v0 + rp).ceil());
        if xb < 0.0 || yb < 0.0 || xa >= f64::from(w) || ya >= f64::from(h) {
            continue;
        }
        let (xa, ya) = (xa.max(0.0) as u32, ya.max(0.0) as u32);
        let (xb, yb) = (
            (xb as u32).min(w.saturating_sub(1)),
            (yb as u32).min(h.saturating_sub(1)),
        );
        // Rays near the disc's centre, linearised about its projection (distortion changes
        // little over a disc's few pixels): normalised coordinates of the centre's ray plus
        // the pixel offset over the focal length.
        let (x0, y0) = (c.x / c.z, c.y / c.z);
        let plane = nc.dot(&c.coords);
        for y in ya..=yb {
            let ry = y0 + (f64::from(y) + 0.5 - v0) / k.fy;
            for x in xa..=xb {
                let rx = x0 + (f64::from(x) + 0.5 - u0) / k.fx;
                let ray = Vector3::new(rx, ry, 1.0);
                let denom = nc.dot(&ray);
                if denom.abs() < 1e-9 {
                    continue;
                }
                let t = plane / denom;
                if t <= 0.0 || (ray * t - c.coords).norm_squared() > r2 {
                    continue;
                }
                let i = y as usize * w as usize + x as usize;
                let z = t as f32;
                if z < depth[i] {
                    depth[i] = z;
                }
            }
        }
        area = Some(match area {
            None => [xa, ya, xb, yb],
            Some(a) => [a[0].min(xa), a[1].min(ya), a[2].max(xb), a[3].max(yb)],
        });
    }
    area
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::{matrix_of, PoseStatus, Refinement};
    use crate::refine::tests::{box_points, camera, render_box};
    use image::Luma;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    const SIZE: [f64; 3] = [0.12, 0.08, 0.05];
    const SCALE: f64 = 0.000125;

    fn pose() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.01, -0.005, 0.5),
            UnitQuaternion::from_euler_angles(0.5, -0.3, 0.4),
        )
    }

    fn detection(pose: &Isometry3<f64>, fit: f64, pixels: u64) -> Detection {
        Detection {
            class: "box".into(),
            class_id: 1,
            pixels,
            bbox: [0, 0, 0, 0],
            centroid_px: [0.0, 0.0],
            touches_border: false,
            depth_m: Some(0.5),
            depth_coverage: 1.0,
            score: 1.0,
            position_m: None,
            pose_status: PoseStatus::Posed,
            pose_reason: String::new(),
            camera_from_object: Some(matrix_of(pose)),
            origin_px: None,
            crop_px: None,
            up_to_symmetry: false,
            centre_m: None,
            refinement: Some(Refinement {
                net_camera_from_object: matrix_of(pose),
                rms_mm: 1.0,
                inlier_fraction: fit,
                free_space_fraction: 0.0,
                hypothesis: 0,
                points: 100,
            }),
            refinement_failure: None,
            joined_parts: 0,
            completed_pixels: 0,
        }
    }

    /// The box under [`pose`] over a floor 0.8 m away; the true box pixels; the net's labels
    /// and instance map holding only the box's left part (pixels left of column `split`).
    struct Scene {
        depth: image::ImageBuffer<Luma<u16>, Vec<u16>>,
        truth: Vec<bool>,
        labels: Vec<u8>,
        map: Vec<u32>,
    }

    fn scene(split: u32) -> Scene {
        let k = camera();
        let (mut depth, hit) = render_box(&k, SIZE, &pose());
        for p in depth.pixels_mut() {
            if p.0[0] == 0 {
                p.0[0] = (0.8 / SCALE) as u16;
            }
        }
        let truth: Vec<bool> = hit.iter().map(|&m| m == 1).collect();
        let w = k.width as usize;
        let labels: Vec<u8> = (0..truth.len())
            .map(|i| u8::from(truth[i] && ((i % w) as u32) < split))
            .collect();
        let map = labels.iter().map(|&l| u32::from(l)).collect();
        Scene {
            depth,
            truth,
            labels,
            map,
        }
    }

    fn complete(s: &mut Scene, d: &mut Detection) -> u64 {
        complete_with(s, d, &|_, _, _| 1.0)
    }

    fn complete_with(
        s: &mut Scene,
        d: &mut Detection,
        probability: &dyn Fn(u8, u32, u32) -> f32,
    ) -> u64 {
        let k = camera();
        let model = ModelIndex::new(&box_points(SIZE), 0.15).unwrap();
        let view = DepthView {
            depth: &s.depth,
            scale_m: SCALE,
            intrinsics: &k,
        };
        complete_masks(
            &[Some(model)],
            std::slice::from_mut(d),
            Masks {
                labels: &mut s.labels,
                map: &mut s.map,
                probability,
            },
            &view,
            &mut Splats::default(),
        )
    }

    fn iou(labels: &[u8], truth: &[bool]) -> f64 {
        let inter = labels
            .iter()
            .zip(truth)
            .filter(|(&l, &t)| l == 1 && t)
            .count();
        let union = labels
            .iter()
            .zip(truth)
            .filter(|(&l, &t)| l == 1 || t)
            .count();
        inter as f64 / union.max(1) as f64
    }

    #[test]
    fn a_well_fitted_pose_completes_its_mask_and_claims_no_floor() {
        let mut s = scene(160);
        let before = iou(&s.labels, &s.truth);
        let pixels = s.labels.iter().filter(|&&l| l == 1).count() as u64;
        let mut d = detection(&pose(), 0.9, pixels);
        let added = complete(&mut s, &mut d);
        let after = iou(&s.labels, &s.truth);
        assert!(before < 0.7, "the net's half mask: IoU {before}");
        assert!(after > 0.97, "IoU {before} -> {after}");
        let floor = s
            .labels
            .iter()
            .zip(&s.truth)
            .filter(|(&l, &t)| l == 1 && !t)
            .count();
        assert!(floor < 20, "{floor} floor pixels claimed");
        assert_eq!(d.pixels, pixels + added);
        assert_eq!(d.completed_pixels, added);
        // The instance map follows the labels.
        for (l, m) in s.labels.iter().zip(&s.map) {
            assert_eq!(u32::from(*l), *m);
        }
    }

    #[test]
    fn occluders_other_objects_and_poor_fits_keep_their_pixels() {
        let k = camera();
        let w = k.width as usize;
        // Something 5 cm in front of the box over its right rows, and another object's
        // label over some of its pixels.
        let mut s = scene(160);
        let mut occluded = Vec::new();
        let mut other = Vec::new();
        for i in 0..s.truth.len() {
            if !s.truth[i] || (i % w) < 170 {
                continue;
            }
            if (i / w).is_multiple_of(2) {
                let z = f64::from(s.depth.as_raw()[i]) * SCALE - 0.05;
                s.depth.as_mut()[i] = (z / SCALE) as u16;
                occluded.push(i);
            } else if (i / w) % 4 == 1 {
                s.labels[i] = 2;
                other.push(i);
            }
        }
        let mut d = detection(&pose(), 0.9, 1);
        complete(&mut s, &mut d);
        assert!(occluded.iter().all(|&i| s.labels[i] == 0));
        assert!(other.iter().all(|&i| s.labels[i] == 2 && s.map[i] == 0));
        // A fit under MIN_FIT changes nothing.
        let mut s = scene(160);
        let labels = s.labels.clone();
        let mut d = detection(&pose(), MIN_FIT - 0.01, 1);
        assert_eq!(complete(&mut s, &mut d), 0);
        assert_eq!(s.labels, labels);
        // A pose 3 cm off in depth finds no agreeing depth.
        let mut s = scene(160);
        let off = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.03),
            UnitQuaternion::identity(),
        ) * pose();
        let mut d = detection(&off, 0.9, 1);
        assert_eq!(complete(&mut s, &mut d), 0);
    }

    #[test]
    fn missing_depth_is_claimed_only_where_the_net_sees_the_object() {
        let k = camera();
        let w = k.width as usize;
        // The SR300 lost the depth on the box's right part and on a floor strip beside it.
        let mut s = scene(160);
        let mut holes = Vec::new();
        let mut floor_holes = Vec::new();
        for i in 0..s.truth.len() {
            if (i % w) < 170 {
                continue;
            }
            if s.truth[i] {
                s.depth.as_mut()[i] = 0;
                holes.push(i);
            } else if i % w < 200 && (i / w).is_multiple_of(3) {
                s.depth.as_mut()[i] = 0;
                floor_holes.push(i);
            }
        }
        let truth = s.truth.clone();
        let mut weak = scene(160);
        weak.depth = s.depth.clone();
        let mut d = detection(&pose(), 0.9, 1);
        complete(&mut s, &mut d);
        let claimed = holes.iter().filter(|&&i| s.labels[i] == 1).count();
        assert!(
            claimed as f64 > 0.95 * holes.len() as f64,
            "{claimed} of {} holes on the box",
            holes.len()
        );
        // Holes off the model's silhouette stay background: those claimed lie within the
        // discs' swell of the box (a radius: 4 mm, 2.4 px at 0.5 m).
        let near_box = |i: usize| {
            let (x, y) = ((i % w) as i64, (i / w) as i64);
            (-3..=3).any(|dy: i64| {
                (-3..=3).any(|dx: i64| {
                    let (xx, yy) = (x + dx, y + dy);
                    xx >= 0 && yy >= 0 && truth[yy as usize * w + xx as usize]
                })
            })
        };
        let off: Vec<usize> = floor_holes
            .iter()
            .copied()
            .filter(|&i| s.labels[i] == 1)
            .collect();
        assert!(off.iter().all(|&i| near_box(i)), "floor holes claimed");
        assert!(
            off.len() * 4 < floor_holes.len(),
            "{} floor holes",
            off.len()
        );
        // Where the net gives the object less than MIN_PROBABILITY, nothing is claimed.
        let mut d = detection(&pose(), 0.9, 1);
        let weakness = |_: u8, x: u32, y: u32| {
            if truth[y as usize * w + x as usize] && x >= 170 {
                MIN_PROBABILITY / 2.0
            } else {
                1.0
            }
        };
        complete_with(&mut weak, &mut d, &weakness);
        assert!(holes.iter().all(|&i| weak.labels[i] == 0));
    }
}
