//! One simulated frame written as files a person can look at (`kreisel rig render`).

use crate::rig::SimRig;
use image::{Rgb, RgbImage};
use kreisel_hal::error::Result;
use kreisel_hal::fsutil::{write_atomic, write_json_atomic, write_png_atomic};
use kreisel_hal::geometry::PoseRecord;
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
    depth: &kreisel_hal::frame::DepthImage,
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
    rgbd_intrinsics: kreisel_hal::geometry::Intrinsics,
    still_intrinsics: kreisel_hal::geometry::Intrinsics,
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

#[derive(serde::Serialize)]
struct BinPreviewRecord {
    intrinsics: kreisel_hal::geometry::Intrinsics,
    camera_from_world: PoseRecord,
    depth_scale_m: f64,
    /// Per instance (id = index + 1): object name, label value in `bin_labels.png`, pose.
    instances: Vec<BinInstanceRecord>,
}

#[derive(serde::Serialize)]
struct BinInstanceRecord {
    instance_id: u16,
    object: String,
    label: u8,
    camera_from_object: PoseRecord,
    visible_pixels: usize,
}

/// Renders a bin scene (a tote with `count` of the procedural objects in random resting poses,
/// seeded) as the SR300 above the tote sees it, and writes `bin_colour.png`, `bin_depth.png`,
/// `bin_depth_colour.png`, `bin_instances.png` (colour per instance), `bin_labels.png` (8-bit
/// label map: 0 none, 4 tote, 10 + object index) and `bin.json`.
pub fn write_bin_preview(count: usize, seed: u64, out: &Path) -> Result<Vec<PathBuf>> {
    use crate::objects::{load_object, procedural_names};
    use crate::sensors::{frame_rng, noisy_colour, sr300_depth, Sr300Model};
    let objects = procedural_names()
        .iter()
        .map(|n| load_object(n))
        .collect::<Result<Vec<_>>>()?;
    let bin = crate::scene::bin_scene(&objects, count, seed);
    let model = Sr300Model::default();
    let camera_from_world = kreisel_hal::geometry::look_at(
        &nalgebra::Point3::new(0.0, -0.2, 1.0),
        &nalgebra::Point3::new(0.0, 0.0, 0.0),
        &nalgebra::Vector3::z(),
    );
    let render = crate::raster::render(&bin.scene, &camera_from_world, &model.intrinsics);
    let mut rng = frame_rng(seed, 9, 0);
    let colour = noisy_colour(&render.colour, model.colour_noise, &mut rng);
    let depth = sr300_depth(&render, &model, &mut rng);
    let instances = RgbImage::from_fn(render.width, render.height, |x, y| {
        let id = render.instance[(y * render.width + x) as usize];
        if id == 0 || id as usize > bin.placements.len() {
            return Rgb([0, 0, 0]);
        }
        Rgb(id_colour(id as u64))
    });
    let labels = render.label_image();
    let mut written = Vec::new();
    let mut put = |name: &str| {
        let p = out.join(name);
        written.push(p.clone());
        p
    };
    write_png_atomic(&put("bin_colour.png"), &colour)?;
    write_png_atomic(&put("bin_depth.png"), &depth)?;
    write_png_atomic(
        &put("bin_depth_colour.png"),
        &depth_to_colour(&depth, model.depth_scale_m, 0.7, 1.15),
    )?;
    write_png_atomic(&put("bin_instances.png"), &instances)?;
    write_png_atomic(&put("bin_labels.png"), &labels)?;
    let record = BinPreviewRecord {
        intrinsics: model.intrinsics,
        camera_from_world: PoseRecord::from(&camera_from_world),
        depth_scale_m: model.depth_scale_m,
        instances: bin
            .placements
            .iter()
            .enumerate()
            .map(|(k, (object, world_from_object))| {
                let id = (k + 1) as u16;
                BinInstanceRecord {
                    instance_id: id,
                    object: objects[*object].name.clone(),
                    label: crate::scene::LABEL_BIN_OBJECT_BASE + *object as u8,
                    camera_from_object: PoseRecord::from(&(camera_from_world * world_from_object)),
                    visible_pixels: render.instance.iter().filter(|&&i| i == id).count(),
                }
            })
            .collect(),
    };
    write_json_atomic(&put("bin.json"), &record)?;
    Ok(written)
}

/// A saturated colour per id with well-separated hues (golden-ratio steps), for instance and
/// label previews.
pub fn id_colour(id: u64) -> [u8; 3] {
    let h = (id as f64 * 0.618_034).fract() * 6.0;
    let f = |o: f64| ((((h + o) % 6.0) - 3.0).abs() - 1.0).clamp(0.0, 1.0);
    [
        (f(0.0) * 255.0) as u8,
        (f(4.0) * 255.0) as u8,
        (f(2.0) * 255.0) as u8,
    ]
}
