//! Placing an instance in a scene: its new distance, the scale that distance implies, its
//! centre, in-plane angle, colour jitter and blend mode.

use super::{Blend, SegContext, SegInstanceRecord};
use crate::synth::background::{BackgroundBank, Patch};
use crate::synth::warp::Affine2;
use image::RgbaImage;
use kreisel_hal::geometry::Intrinsics;
use rand::Rng;

/// The paste scale of a cut-out seen at `view_distance_m` with focal `view_focal_px`, put at
/// `distance_m` in an output of focal `output_focal_px`: `(f_out / f_view) · (d_view / d_new)`.
pub fn scale_for_distance(
    output_focal_px: f64,
    view_focal_px: f64,
    view_distance_m: f64,
    distance_m: f64,
) -> f64 {
    (output_focal_px / view_focal_px) * (view_distance_m / distance_m)
}

/// The output image's focal length, so that objects appear at the size the network will see
/// them on the robot: there it segments the camera's whole frame scaled to the input width, a
/// focal of `fx · output_width / camera_width`. Bin scenes (camera known) are laid as whole
/// frames ([`BackgroundBank::random_patch`]), so their focal over the patch's zoom is exactly
/// that; photos (camera unknown, any window of them) get that focal directly.
pub fn output_focal_px(
    backgrounds: &BackgroundBank,
    patch: &Patch,
    view_intrinsics: &Intrinsics,
    output_width_px: u32,
) -> f64 {
    let bg = &backgrounds.items[patch.index];
    match bg.focal_px {
        Some(f) => f / patch.zoom,
        None => {
            view_intrinsics.fx * f64::from(output_width_px)
                / f64::from(view_intrinsics.width.max(1))
        }
    }
}

/// A cut-out to paste: a class view or a distractor.
pub(crate) struct Cutout<'a> {
    pub(crate) rgba: &'a RgbaImage,
    pub(crate) depth_m: Option<&'a [f32]>,
    pub(crate) intrinsics: &'a Intrinsics,
    pub(crate) distance_m: f64,
}

/// One instance before pasting.
pub(crate) struct Placement<'a> {
    pub(crate) cutout: Cutout<'a>,
    pub(crate) record: SegInstanceRecord,
    pub(crate) to_source: Affine2,
}

/// Median of the positive values (`None` if there are none).
pub(crate) fn median_positive(d: &[f32]) -> Option<f32> {
    let mut v: Vec<f32> = d.iter().copied().filter(|&x| x > 0.0).collect();
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    Some(*m)
}

/// Uniform in `[lo, hi]`; `lo` when the range is empty or not finite (a config that did not
/// pass [`SegConfig::validate`] must not panic here).
pub(crate) fn uniform(rng: &mut impl Rng, (lo, hi): (f64, f64)) -> f64 {
    if lo < hi && lo.is_finite() && hi.is_finite() {
        rng.random_range(lo..=hi)
    } else {
        lo
    }
}

/// Draws an instance's distance, scale, position, rotation, jitter and blend.
pub(crate) fn place<'a>(
    ctx: &SegContext,
    patch: &Patch,
    depth_m: Option<&[f32]>,
    median_depth: &mut Option<Option<f32>>,
    cutout: Cutout<'a>,
    mut record: SegInstanceRecord,
    rng: &mut impl Rng,
) -> Placement<'a> {
    let cfg = ctx.config;
    let (width, height) = (cfg.width_px.max(1), cfg.height_px.max(1));
    let (w, h) = (cutout.rgba.width() as f64, cutout.rgba.height() as f64);
    // Where it goes (in [0, 1]²); the background depth is read there.
    let u: (f64, f64) = (rng.random(), rng.random());
    let distance = match depth_m {
        Some(d) => {
            let px = ((u.0 * width as f64) as u32).min(width - 1);
            let py = ((u.1 * height as f64) as u32).min(height - 1);
            let here = d[(py * width + px) as usize];
            let behind = if here > 0.0 {
                Some(here)
            } else {
                *median_depth.get_or_insert_with(|| median_positive(d))
            };
            match behind {
                Some(b) => (b as f64 - uniform(rng, cfg.in_front_m)).max(0.05),
                None => uniform(rng, cfg.distance_m),
            }
        }
        None => uniform(rng, cfg.distance_m),
    };
    let f_out = output_focal_px(ctx.backgrounds, patch, cutout.intrinsics, width);
    let raw = scale_for_distance(f_out, cutout.intrinsics.fx, cutout.distance_m, distance);
    let scale = raw.min(cfg.scale.1).max(cfg.scale.0);
    // A clamped scale moves the object to the distance that gives it.
    let distance = if scale != raw {
        scale_for_distance(f_out, cutout.intrinsics.fx, cutout.distance_m, 1.0) / scale
    } else {
        distance
    };
    let radius = 0.5 * w.max(h) * scale;
    let out = cfg.outside_fraction * radius;
    let centre = [
        u.0 * (width as f64 + 2.0 * out) - out,
        u.1 * (height as f64 + 2.0 * out) - out,
    ];
    let angle = rng.random_range(0.0..std::f64::consts::TAU);
    let brightness = uniform(rng, (cfg.gain.0 as f64, cfg.gain.1 as f64)) as f32;
    let cj = cfg.channel_jitter.abs() as f64;
    let mut gain = [0.0f32; 3];
    for g in &mut gain {
        *g = brightness * (1.0 + uniform(rng, (-cj, cj)) as f32);
    }
    let sj = cfg.saturation_jitter.abs() as f64;
    let saturation = 1.0 + uniform(rng, (-sj, sj)) as f32;
    let blend = if rng.random::<f64>() < cfg.blur_probability {
        Blend::Gaussian {
            sigma_px: uniform(rng, cfg.blur_sigma_px),
        }
    } else {
        Blend::None
    };
    // Output = centre + scale · R(angle) · (source − source centre).
    let from_source = Affine2::translation(centre[0], centre[1])
        .then_after(&Affine2::rotation_about(angle, 0.0, 0.0))
        .then_after(&Affine2::scale(scale))
        .then_after(&Affine2::translation(-w / 2.0, -h / 2.0));
    let to_source = from_source.inverse().unwrap_or(Affine2::IDENTITY);
    record.distance_m = distance;
    record.source_distance_m = cutout.distance_m;
    record.scale = scale;
    record.in_plane_deg = angle.to_degrees();
    record.centre_px = centre;
    record.source_size_px = [cutout.rgba.width(), cutout.rgba.height()];
    record.to_source = to_source.m;
    record.gain = gain;
    record.saturation = saturation;
    record.blend = blend;
    Placement {
        cutout,
        record,
        to_source,
    }
}
