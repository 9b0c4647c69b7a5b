//! Pictures of a result: the frame with each instance's mask tinted in its class colour, its
//! box, and its class and depth written beside it.

use crate::perception::Detections;
use image::RgbImage;
use kreisel_hal::draw;

/// A colour per class id, well apart for neighbouring ids (golden-ratio hues); black for the
/// background.
pub fn class_colour(id: u8) -> [u8; 3] {
    if id == 0 {
        return [0, 0, 0];
    }
    let h = (f64::from(id) * 0.618_034) % 1.0 * 6.0;
    let x = (1.0 - (h % 2.0 - 1.0).abs()) * 255.0;
    let (r, g, b) = match h as u32 {
        0 => (255.0, x, 0.0),
        1 => (x, 255.0, 0.0),
        2 => (0.0, 255.0, x),
        3 => (0.0, x, 255.0),
        4 => (x, 0.0, 255.0),
        _ => (255.0, 0.0, x),
    };
    [r as u8, g as u8, b as u8]
}

/// `colour` with every instance of `map` (index + 1 per pixel into `detections.instances`)
/// tinted, outlined by its box and labelled.
/// With `intrinsics`, posed instances get their axes drawn ([`draw_axes`]).
pub fn overlay(
    colour: &RgbImage,
    map: &[u32],
    detections: &Detections,
    intrinsics: Option<&kreisel_hal::geometry::Intrinsics>,
) -> RgbImage {
    let mut out = colour.clone();
    let (w, h) = out.dimensions();
    if map.len() == (w * h) as usize {
        for (p, &m) in out.pixels_mut().zip(map) {
            let Some(d) = m
                .checked_sub(1)
                .and_then(|i| detections.instances.get(i as usize))
            else {
                continue;
            };
            let c = class_colour(d.class_id);
            for k in 0..3 {
                p[k] = ((u16::from(p[k]) + u16::from(c[k])) / 2) as u8;
            }
        }
    }
    let scale = if w >= 480 { 2 } else { 1 };
    for d in &detections.instances {
        let c = class_colour(d.class_id);
        let [x0, y0, x1, y1] = d.bbox.map(f64::from);
        for (a, b) in [
            ((x0, y0), (x1, y0)),
            ((x1, y0), (x1, y1)),
            ((x1, y1), (x0, y1)),
            ((x0, y1), (x0, y0)),
        ] {
            draw::line(&mut out, a, b, c, 1);
        }
        // Class, confidence (the instance's score) and depth.
        let confidence = (d.score * 100.0).round();
        let text = match d.depth_m {
            Some(z) => format!("{} {confidence}% {:.2}M", d.class.to_uppercase(), z),
            None => format!("{} {confidence}%", d.class.to_uppercase()),
        };
        draw::label(
            &mut out,
            i64::from(d.bbox[0]),
            i64::from(d.bbox[1]) - 9 * i64::from(scale),
            &text,
            [255, 255, 255],
            [c[0] / 2, c[1] / 2, c[2] / 2],
            scale,
        );
    }
    if let Some(k) = intrinsics {
        for d in &detections.instances {
            if let Some(m) = d.camera_from_object {
                draw_axes(&mut out, k, &m, d.centre_m, AXIS_M, i64::from(scale));
            }
        }
    }
    out
}

/// Length of the drawn pose axes, metres.
pub const AXIS_M: f64 = 0.05;

/// The object frame's axes of `camera_from_object` `m` (x red, y green, z blue), `length`
/// metres long, from `start` (camera frame; the frame's origin when `None`), projected with `k`;
/// axes behind the camera are left out.
pub fn draw_axes(
    out: &mut RgbImage,
    k: &kreisel_hal::geometry::Intrinsics,
    m: &[[f64; 4]; 4],
    start: Option<[f64; 3]>,
    length: f64,
    width: i64,
) {
    let project = |p: [f64; 3]| -> Option<(f64, f64)> {
        (p[2] > 1e-3).then(|| (k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy))
    };
    let origin = start.unwrap_or([m[0][3], m[1][3], m[2][3]]);
    let at = |local: [f64; 3]| -> [f64; 3] {
        std::array::from_fn(|r| {
            m[r][0] * local[0] + m[r][1] * local[1] + m[r][2] * local[2] + origin[r]
        })
    };
    let Some(o) = project(at([0.0; 3])) else {
        return;
    };
    for (axis, colour) in [
        ([length, 0.0, 0.0], [255, 40, 40]),
        ([0.0, length, 0.0], [40, 220, 40]),
        ([0.0, 0.0, length], [60, 120, 255]),
    ] {
        if let Some(e) = project(at(axis)) {
            let near = |p: (f64, f64)| p.0.abs() < 1e4 && p.1.abs() < 1e4;
            if near(o) && near(e) {
                draw::line(out, o, e, colour, width);
            }
        }
    }
}
