//! Pose samples (thesis 3.1.4 fig. 3.5, ch. 5, 7.1.2–7.1.7).

use super::Split;
use image::{GrayImage, RgbImage};
use kreisel_hal::geometry::PoseRecord;
use serde::{Deserialize, Serialize};

/// One pose sample's ground truth (an entry of `samples.json`; also the source of the BOP
/// files).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseSampleRecord {
    /// Image id within its BOP scene (the class's samples of one split, numbered from 0).
    pub image_id: u32,
    pub class_id: u8,
    pub object: String,
    pub split: Split,
    /// The captured view it was made from (`seq_SS_stop_MMM`).
    pub view: String,
    /// Which of the view's K in-plane rotations.
    pub rotation_index: u32,
    /// The in-plane rotation about the camera's optical axis (right-handed about +z), degrees.
    pub in_plane_deg: f64,
    /// The square window of the rotated camera image the crop covers: top-left corner and side
    /// in camera pixels.
    pub window_px: [f64; 3],
    /// Side of the written image, pixels.
    pub size_px: u32,
    /// The object origin in the written image, pixels (pixel-corner origin).
    pub origin_px: [f64; 2],
    /// The same in `[-1, 1]` (kreisel_models::pose::xy_to_unit).
    pub origin_unit: [f64; 2],
    /// The rotation target: `camera_from_object`'s rotation canonicalised over the object's
    /// symmetry, `(w, x, y, z)`, `w ≥ 0`.
    pub quaternion_wxyz: [f64; 4],
    /// The true pose of the object in the crop's camera (before canonicalisation), metres.
    pub camera_from_object: PoseRecord,
    /// Intrinsics of the written image (the camera's, rotated, shifted and scaled), row-major.
    pub cam_k: [f64; 9],
    /// Fraction of the object's pixels hidden by the synthetic occluder (0 without one).
    pub occlusion: f64,
    /// The occluder rectangle `[x, y, w, h]` in the written image, pixels.
    pub occluder_px: Option<[u32; 4]>,
    /// Object pixels in the written image without / with the occlusion.
    pub px_count_all: u32,
    pub px_count_visib: u32,
    /// Boxes `[x, y, w, h]` of the object's mask without / with the occlusion (BOP's bbox_obj,
    /// bbox_visib; `[-1, -1, -1, -1]` when empty).
    pub bbox_obj: [i32; 4],
    pub bbox_visib: [i32; 4],
    /// The background the crop was laid on.
    pub background: String,
}

/// A pose sample: the image, the masks, the ground truth.
#[derive(Debug, Clone)]
pub struct PoseSample {
    /// The crop, non-object pixels pushed towards red.
    pub rgb: RgbImage,
    /// The object's mask without the occlusion (255 on the object).
    pub mask: GrayImage,
    /// The visible part.
    pub mask_visib: GrayImage,
    pub record: PoseSampleRecord,
}

use super::background::BackgroundBank;
use super::source::{ObjectModel, View};
use super::warp::{sample_rgba, Affine2};
use super::{sample_rng, Stream};
use crate::error::{Result, TrainError};
use image::{Luma, Rgb};
use kreisel_hal::geometry::{quaternion_wxyz, Pose};
use kreisel_models::pose::{push_towards_red, xy_to_unit};
use kreisel_models::symmetry::Symmetry;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_pcg::Pcg64Mcg;

/// How pose samples are made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseConfig {
    /// In-plane rotations per captured view (K; the thesis compared 24, 36 and 60).
    pub per_view: u32,
    /// Side of the written crops, pixels.
    pub size_px: u32,
    /// Chance that a sample gets a synthetic occluder.
    pub occlusion_probability: f64,
    /// Draws hiding more than this fraction of the object are discarded (and redrawn).
    pub max_occlusion: f64,
    /// The object's brightness is scaled by a factor in `1 ± this`.
    pub brightness_jitter: f32,
    /// Views rendered from each object model's cloud, evenly spread over the sphere, added to
    /// the training split's captured views, `per_view` samples each ([`super::rendered`]; 0:
    /// captured views only, as the thesis, and as datasets written before this option).
    #[serde(default)]
    pub rendered_views: u32,
    /// Views of each object model cut from simulated heaps of the models' surfels, added to the
    /// training split's views, `per_view` samples each ([`super::bin_views`]: the object lying
    /// any way up, seen from the bin camera, partly hidden by its neighbours; 0: none, as
    /// datasets written before this option).
    #[serde(default)]
    pub bin_views: u32,
}

impl Default for PoseConfig {
    fn default() -> Self {
        Self {
            per_view: 60,
            size_px: 320,
            occlusion_probability: 0.5,
            max_occlusion: 0.5,
            brightness_jitter: 0.15,
            rendered_views: 0,
            bin_views: 0,
        }
    }
}

/// Redraws of a sample whose occluder hid too much before it is made without one.
pub const MAX_DRAWS: u32 = 8;

/// The canonical representative of `camera_from_object`'s rotation over the object's symmetry
/// (thesis 7.1.7: indistinguishable poses get one ground truth): [`Symmetry::canonical`], which
/// commutes with turns about the optical axis (`canonical(Rz·R) = Rz·canonical(R)`), so an
/// in-plane rotated sample and its view have consistent targets.
pub fn canonical_rotation(r: &UnitQuaternion<f64>, symmetry: &Symmetry) -> UnitQuaternion<f64> {
    symmetry.canonical(r)
}

/// The turn about the camera's optical axis by `angle` (radians) as a pose.
pub fn in_plane_turn(angle: f64) -> Pose {
    Pose::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle),
    )
}

/// The generator of sample `rotation_index` of view `view_index` of class `class_id`.
pub fn pose_rng(seed: u64, class_id: u8, view_index: usize, rotation_index: u32) -> Pcg64Mcg {
    let index = ((class_id as u64) << 48) | ((view_index as u64) << 24) | rotation_index as u64;
    sample_rng(seed, Stream::Pose, index)
}

/// An occluder: a rectangle `[x0, y0, x1, y1]` in rotated camera pixels.
type Rect = [f64; 4];

fn inside(r: &Rect, x: f64, y: f64) -> bool {
    x >= r[0] && x < r[2] && y >= r[1] && y < r[3]
}

/// A rectangle near one of the four sides of `b` (thesis 7.1.4): reaching 15–60 % into the box
/// from that side (starting up to 10 % outside it) and covering 30–100 % of the side's length.
fn occluder_near_side(rng: &mut impl Rng, b: &Rect) -> Rect {
    let (w, h) = (b[2] - b[0], b[3] - b[1]);
    let side = rng.random_range(0..4u8);
    let depth = rng.random_range(0.15..0.6);
    let along = rng.random_range(0.3..=1.0);
    let outside = rng.random_range(0.0..0.1);
    match side {
        0 | 1 => {
            // left / right: depth along x, extent along y
            let len = along * h;
            let y0 = b[1] + rng.random_range(0.0..=(h - len).max(0.0));
            let (x0, x1) = if side == 0 {
                (b[0] - outside * w, b[0] + depth * w)
            } else {
                (b[2] - depth * w, b[2] + outside * w)
            };
            [x0, y0, x1, y0 + len]
        }
        _ => {
            let len = along * w;
            let x0 = b[0] + rng.random_range(0.0..=(w - len).max(0.0));
            let (y0, y1) = if side == 2 {
                (b[1] - outside * h, b[1] + depth * h)
            } else {
                (b[3] - depth * h, b[3] + outside * h)
            };
            [x0, y0, x0 + len, y1]
        }
    }
}

/// BOP-style box `[x, y, w, h]` (w, h counting pixels; `[-1; 4]` when empty) and pixel count.
fn mask_box_i32(mask: &GrayImage) -> ([i32; 4], u32) {
    let n = mask.pixels().filter(|p| p[0] != 0).count() as u32;
    if n == 0 {
        return ([-1; 4], 0);
    }
    (crate::object_model::mask_box(mask).map(|v| v as i32), n)
}

/// Makes one pose sample (thesis fig. 3.5): the view turned by a random in-plane angle (the
/// `K` angles of a view are stratified: sample `k` lies in `[k, k+1)·360°/K`), a crop of the
/// class's fixed size centred on the visible mask's box, laid on a random background patch,
/// non-object pixels pushed towards red, maybe an occluder near one side of the object's box
/// (draws hiding more than `max_occlusion` are redrawn, up to [`MAX_DRAWS`], then made without
/// occluder). Returns the sample and how many draws were discarded. Deterministic in
/// `(seed, class, view, rotation)`.
pub fn generate_pose_sample(
    seed: u64,
    config: &PoseConfig,
    model: &ObjectModel,
    view_index: usize,
    rotation_index: u32,
    image_id: u32,
    backgrounds: &BackgroundBank,
) -> Result<(PoseSample, u32)> {
    let view = model.pose_view(view_index).ok_or_else(|| {
        TrainError::invalid(
            model.dir.display().to_string(),
            format!("no pose view {view_index}"),
        )
    })?;
    let mut rng = pose_rng(seed, model.class_id, view_index, rotation_index);
    let k = config.per_view.max(1);
    let angle = std::f64::consts::TAU * (rotation_index as f64 + rng.random::<f64>()) / k as f64;
    let gain = 1.0 + rng.random_range(-1.0f32..=1.0) * config.brightness_jitter;
    let patch = backgrounds.random_patch(&mut rng, config.size_px, config.size_px);
    let background = backgrounds.patch_rgb(&patch, config.size_px, config.size_px);
    // cut-out pixels → rotated camera pixels
    let to_rotated = Affine2::in_plane(&model.intrinsics, angle).then_after(&Affine2::translation(
        view.offset_px[0] as f64,
        view.offset_px[1] as f64,
    ));
    let centres = rotated_mask_centres(view, &to_rotated);
    let full_box = box_of(&centres, None);
    let mut discarded = 0;
    let mut occluder = None;
    for _ in 0..MAX_DRAWS {
        if !rng.random_bool(config.occlusion_probability.clamp(0.0, 1.0)) {
            occluder = None;
            break;
        }
        let r = occluder_near_side(&mut rng, &full_box);
        let hidden = centres.iter().filter(|c| inside(&r, c[0], c[1])).count();
        if (hidden as f64) <= config.max_occlusion * centres.len() as f64 {
            occluder = Some(r);
            break;
        }
        discarded += 1;
        occluder = None;
    }
    let visible_box = box_of(&centres, occluder.as_ref());
    let crop = model.pose_crop_px as f64;
    let window = [
        (visible_box[0] + visible_box[2]) / 2.0 - crop / 2.0,
        (visible_box[1] + visible_box[3]) / 2.0 - crop / 2.0,
    ];
    let size = config.size_px;
    let sigma = size as f64 / crop;
    // written pixels → rotated camera pixels → cut-out pixels
    let out_to_rotated =
        Affine2::translation(window[0], window[1]).then_after(&Affine2::scale(1.0 / sigma));
    let Some(rotated_to_cutout) = to_rotated.inverse() else {
        return Err(TrainError::bad_file(
            model.dir.join("model.json"),
            format!("the SR300 intrinsics {:?} are degenerate", model.intrinsics),
        ));
    };
    let out_to_cutout = rotated_to_cutout.then_after(&out_to_rotated);
    let mut mask = GrayImage::new(size, size);
    let mut mask_visib = GrayImage::new(size, size);
    // Every pixel starts as the background pushed towards red (through a table: the contract's
    // function for each 8-bit value) …
    let (mut to_red, mut to_zero) = ([0u8; 256], [0u8; 256]);
    for c in 0..=255u8 {
        let p = push_towards_red([c, c, c]);
        (to_red[c as usize], to_zero[c as usize]) = (p[0], p[1]);
    }
    let mut rgb = RgbImage::from_fn(size, size, |x, y| {
        let b = background.get_pixel(x, y).0;
        Rgb([
            to_red[b[0] as usize],
            to_zero[b[1] as usize],
            to_zero[b[2] as usize],
        ])
    });
    // … and only the cut-out's footprint (plus a pixel) is sampled.
    let Some(cutout_to_out) = out_to_cutout.inverse() else {
        return Err(TrainError::bad_file(
            model.dir.join("model.json"),
            format!("the SR300 intrinsics {:?} are degenerate", model.intrinsics),
        ));
    };
    let (fx0, fy0, fx1, fy1) = cutout_to_out.bounds_of(
        0.0,
        0.0,
        view.rgba.width() as f64,
        view.rgba.height() as f64,
    );
    let span = |lo: f64, hi: f64| {
        let lo = (lo.floor() - 1.0).clamp(0.0, size as f64) as u32;
        let hi = (hi.ceil() + 1.0).clamp(0.0, size as f64) as u32;
        lo..hi
    };
    for y in span(fy0, fy1) {
        for x in span(fx0, fx1) {
            let (qx, qy) = (x as f64 + 0.5, y as f64 + 0.5);
            let (sx, sy) = out_to_cutout.apply(qx, qy);
            let (colour, alpha) = sample_rgba(&view.rgba, sx, sy);
            if alpha <= 0.0 {
                continue;
            }
            let (rx, ry) = out_to_rotated.apply(qx, qy);
            let hidden = occluder.as_ref().is_some_and(|r| inside(r, rx, ry));
            if alpha >= 0.5 {
                mask.put_pixel(x, y, Luma([255]));
                if !hidden {
                    mask_visib.put_pixel(x, y, Luma([255]));
                }
            }
            if hidden {
                continue;
            }
            let red = rgb.get_pixel(x, y).0;
            let px = |c: usize| {
                let obj = (colour[c] * gain).clamp(0.0, 255.0);
                (alpha * obj + (1.0 - alpha) * red[c] as f32 + 0.5) as u8
            };
            rgb.put_pixel(x, y, Rgb([px(0), px(1), px(2)]));
        }
    }
    let (bbox_obj, px_count_all) = mask_box_i32(&mask);
    let (bbox_visib, px_count_visib) = mask_box_i32(&mask_visib);
    let occlusion = if px_count_all == 0 {
        0.0
    } else {
        1.0 - px_count_visib as f64 / px_count_all as f64
    };
    let camera_from_object = in_plane_turn(angle) * view.camera_from_object;
    let intr = &model.intrinsics;
    let cam_k = [
        sigma * intr.fx,
        0.0,
        sigma * (intr.cx - window[0]),
        0.0,
        sigma * intr.fy,
        sigma * (intr.cy - window[1]),
        0.0,
        0.0,
        1.0,
    ];
    let t = camera_from_object.translation.vector;
    let origin_px = [
        cam_k[0] * t.x / t.z + cam_k[2],
        cam_k[4] * t.y / t.z + cam_k[5],
    ];
    let canonical = canonical_rotation(&camera_from_object.rotation, &model.symmetry);
    let occluder_px = occluder.map(|r| {
        let to_out = |v: f64, o: f64| ((v - o) * sigma).clamp(0.0, size as f64);
        let (x0, y0) = (to_out(r[0], window[0]), to_out(r[1], window[1]));
        let (x1, y1) = (to_out(r[2], window[0]), to_out(r[3], window[1]));
        [
            x0.floor() as u32,
            y0.floor() as u32,
            (x1.ceil() - x0.floor()) as u32,
            (y1.ceil() - y0.floor()) as u32,
        ]
    });
    let record = PoseSampleRecord {
        image_id,
        class_id: model.class_id,
        object: model.name.clone(),
        split: view.split,
        view: view.name.clone(),
        rotation_index,
        in_plane_deg: angle.to_degrees(),
        window_px: [window[0], window[1], crop],
        size_px: size,
        origin_px,
        origin_unit: [
            xy_to_unit(origin_px[0], size),
            xy_to_unit(origin_px[1], size),
        ],
        quaternion_wxyz: quaternion_wxyz(&canonical),
        camera_from_object: PoseRecord::from(&camera_from_object),
        cam_k,
        occlusion,
        occluder_px,
        px_count_all,
        px_count_visib,
        bbox_obj,
        bbox_visib,
        background: backgrounds.items[patch.index].name(),
    };
    Ok((
        PoseSample {
            rgb,
            mask,
            mask_visib,
            record,
        },
        discarded,
    ))
}

/// Centres of the view's mask pixels in rotated camera pixels.
fn rotated_mask_centres(view: &View, to_rotated: &Affine2) -> Vec<[f64; 2]> {
    let mut out = Vec::with_capacity(view.mask_px as usize);
    for (x, y, p) in view.rgba.enumerate_pixels() {
        if p[3] != 0 {
            let (u, v) = to_rotated.apply(x as f64 + 0.5, y as f64 + 0.5);
            out.push([u, v]);
        }
    }
    out
}

/// Box `[x0, y0, x1, y1]` of the pixel squares around `centres` outside `hidden`.
fn box_of(centres: &[[f64; 2]], hidden: Option<&Rect>) -> Rect {
    let mut b = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    for c in centres {
        if hidden.is_some_and(|r| inside(r, c[0], c[1])) {
            continue;
        }
        b = [
            b[0].min(c[0] - 0.5),
            b[1].min(c[1] - 0.5),
            b[2].max(c[0] + 0.5),
            b[3].max(c[1] + 0.5),
        ];
    }
    if b[0] > b[2] {
        return [0.0; 4];
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Unit;

    fn q(axis: [f64; 3], angle: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(Vector3::from(axis)), angle)
    }

    #[test]
    fn canonical_rotation_is_the_same_for_symmetric_poses_and_commutes_with_in_plane_turns() {
        use kreisel_models::symmetry::DiscreteGenerator;
        let base = q([0.3, -0.5, 0.8], 1.1);
        let z = [0.0, 0.0, 1.0];
        let flip = DiscreteGenerator {
            axis: [1.0, 0.0, 0.0],
            order: 2,
        };
        let cases: [(Symmetry, Vec<UnitQuaternion<f64>>); 3] = [
            (
                Symmetry::continuous(z).unwrap(),
                [0.0, 0.4, 2.0, -2.9].iter().map(|&s| q(z, s)).collect(),
            ),
            (
                Symmetry::cyclic([0.0, 1.0, 0.0], 4).unwrap(),
                (0..4)
                    .map(|k| q([0.0, 1.0, 0.0], k as f64 * std::f64::consts::FRAC_PI_2))
                    .collect(),
            ),
            // A roll: any turn about its axis, also after the end-over-end flip.
            (
                Symmetry::new(Some(z), &[flip]).unwrap(),
                [0.0, 0.4, 2.0, -2.9]
                    .iter()
                    .flat_map(|&s| [q(z, s), q([1.0, 0.0, 0.0], std::f64::consts::PI) * q(z, s)])
                    .collect(),
            ),
        ];
        for (symmetry, equivalents) in cases {
            let c0 = canonical_rotation(&base, &symmetry);
            // The representative is one of the symmetric poses.
            assert!(symmetry.angle_between(&base, &c0) < 1e-9, "{symmetry:?}");
            for s in equivalents {
                let equivalent = base * s;
                let c = canonical_rotation(&equivalent, &symmetry);
                assert!(c.angle_to(&c0) < 1e-9, "{symmetry:?} {s:?}");
                for turn in [0.3, -2.0, 3.0] {
                    let rz = q(z, turn);
                    let lhs = canonical_rotation(&(rz * equivalent), &symmetry);
                    assert!(lhs.angle_to(&(rz * c0)) < 1e-9);
                }
            }
        }
        let plain = canonical_rotation(&base, &Symmetry::none());
        assert_eq!(plain, base);
    }

    #[test]
    fn occluders_touch_their_side_of_the_box() {
        let b = [100.0, 50.0, 180.0, 210.0];
        let mut rng = sample_rng(1, Stream::Pose, 0);
        for _ in 0..200 {
            let r = occluder_near_side(&mut rng, &b);
            assert!(r[0] < r[2] && r[1] < r[3]);
            let overlaps = r[0] < b[2] && r[2] > b[0] && r[1] < b[3] && r[3] > b[1];
            assert!(overlaps, "{r:?}");
            let near = (r[0] - b[0]).abs() < 0.11 * 80.0
                || (r[2] - b[2]).abs() < 0.11 * 80.0
                || (r[1] - b[1]).abs() < 0.11 * 160.0
                || (r[3] - b[3]).abs() < 0.11 * 160.0;
            assert!(near, "{r:?}");
        }
    }
}
