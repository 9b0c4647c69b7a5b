//! One simulated frame written as files a person can look at (`kreisel rig render`).

use crate::error::Result;
use crate::fsutil::{write_atomic, write_json_atomic, write_png_atomic};
use crate::geometry::PoseRecord;
use crate::sim::rig::SimRig;
use image::{Rgb, RgbImage};
use std::path::{Path, PathBuf};

/// Colours of the label map (`labels.png`): none, object, turntable, tags, backdrop.
pub const LABEL_COLOURS: [[u8; 3]; 5] = [
    [0, 0, 0],
    [230, 60, 40],
    [90, 90, 200],
    [240, 220, 60],
    [60, 160, 90],
];

/// A depth image as a colour ramp (near = warm, far = cold, no depth = black), for people.
pub fn depth_to_colour(
    depth: &crate::frame::DepthImage,
    scale_m: f64,
    near_m: f64,
    far_m: f64,
) -> RgbImage {
    RgbImage::from_fn(depth.width(), depth.height(), |x, y| {
        let d = depth.get_pixel(x, y)[0];
        if d == 0 {
            return Rgb([0, 0, 0]);
        }
        let t = ((d as f64 * scale_m - near_m) / (far_m - near_m)).clamp(0.0, 1.0);
        // A simple "turbo"-like ramp: red → yellow → green → blue.
        let (r, g, b) = if t < 0.33 {
            (1.0, t / 0.33, 0.0)
        } else if t < 0.66 {
            (1.0 - (t - 0.33) / 0.33, 1.0, (t - 0.33) / 0.33)
        } else {
            (0.0, 1.0 - (t - 0.66) / 0.34, 1.0)
        };
        Rgb([(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8])
    })
}

/// A label map in colour.
pub fn labels_to_colour(labels: &image::GrayImage) -> RgbImage {
    RgbImage::from_fn(labels.width(), labels.height(), |x, y| {
        let l = labels.get_pixel(x, y)[0] as usize;
        Rgb(*LABEL_COLOURS.get(l).unwrap_or(&[255, 255, 255]))
    })
}

#[derive(serde::Serialize)]
struct PreviewRecord {
    object: String,
    turntable_angle_deg: f64,
    rgbd_intrinsics: crate::geometry::Intrinsics,
    still_intrinsics: crate::geometry::Intrinsics,
    depth_scale_m: f64,
    rgbd_from_object: Option<PoseRecord>,
    still_from_object: Option<PoseRecord>,
    rgbd_from_base: PoseRecord,
    still_from_base: PoseRecord,
}

/// Renders the rig as it stands and writes `colour.png`, `depth.png` (16-bit, × depth_scale_m),
/// `depth_colour.png`, `mask.png`, `labels.png`, `still.jpg`, `still_mask.png` and `render.json`.
pub fn write_preview(rig: &SimRig, out: &Path) -> Result<Vec<PathBuf>> {
    let frame = rig.snapshot_rgbd();
    let still = rig.snapshot_still()?;
    let mut written = Vec::new();
    let mut put = |name: &str| {
        let p = out.join(name);
        written.push(p.clone());
        p
    };
    write_png_atomic(&put("colour.png"), &frame.colour)?;
    write_png_atomic(&put("depth.png"), &frame.depth)?;
    write_png_atomic(
        &put("depth_colour.png"),
        &depth_to_colour(&frame.depth, frame.depth_scale_m, 0.3, 1.2),
    )?;
    let truth = frame.truth.clone();
    let still_truth = still.truth.clone();
    if let Some(t) = &truth {
        write_png_atomic(&put("mask.png"), &t.mask)?;
        write_png_atomic(&put("labels.png"), &labels_to_colour(&t.labels))?;
    }
    write_atomic(&put("still.jpg"), &still.jpeg)?;
    if let Some(t) = &still_truth {
        write_png_atomic(&put("still_mask.png"), &t.mask)?;
    }
    let rt = rig.truth();
    let record = PreviewRecord {
        object: rig.object().name.clone(),
        turntable_angle_deg: truth
            .as_ref()
            .map(|t| t.turntable_angle_rad.to_degrees())
            .unwrap_or(0.0),
        rgbd_intrinsics: frame.intrinsics,
        still_intrinsics: still.intrinsics,
        depth_scale_m: frame.depth_scale_m,
        rgbd_from_object: truth
            .as_ref()
            .and_then(|t| t.camera_from_object.as_ref())
            .map(PoseRecord::from),
        still_from_object: still_truth
            .as_ref()
            .and_then(|t| t.camera_from_object.as_ref())
            .map(PoseRecord::from),
        rgbd_from_base: rt.rgbd_from_base,
        still_from_base: rt.still_from_base,
    };
    write_json_atomic(&put("render.json"), &record)?;
    Ok(written)
}
