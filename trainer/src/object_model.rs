//! The object model: everything later training stages need about one object, built from one
//! capture folder (thesis 3.1.2–3.1.3) with no operator input (the operator may override the
//! mask settings and the sequence alignment).
//!
//! # The object model folder
//!
//! ```text
//! DIR/
//!   model.json            name, size (m, in the object frame), symmetry, crop sizes, the
//!                         capture and calibration it came from, the alignment ([`ObjectModelRecord`])
//!   masks/                masks of every stop: seq_SS/stop_MMM/{mask,still_mask}.png, and
//!                         settings.json (the mask settings and the thresholds chosen)
//!   contact_sheet.png     one frame under several thresholds, the chosen one framed
//!   alignment.json        seq0_from_seq per sequence with residual, overlap and status
//!   views/seq_SS_stop_MMM/
//!     rgb.png             the SR300 cut-out: RGBA, alpha = mask
//!     still.png           the DSLR cut-out: RGBA, alpha = mask
//!     depth.png           the SR300 depth under the mask (16-bit, × `depth_scale_m` = metres,
//!                         0 outside the mask and where the camera measured nothing)
//!     view.json           camera_from_object of both cameras, the turntable angle, the
//!                         mask's bounding box ([`ViewRecord`])
//!   cloud.ply             the fused, coloured point cloud in the object frame
//!   preview.png           cut-outs of a dozen views for a person to look at
//!   report.json           how good it is ([`ObjectModelReport`]; against the simulator's ground truth
//!                         where the capture has it)
//! ```
//!
//! The operator's choices, when there are any, live in the capture folder beside what the
//! rig wrote: `mask_settings.json` ([`OPERATOR_MASK_SETTINGS`]) and `alignment_overrides.json`
//! ([`OPERATOR_ALIGNMENT`]), both written by `kreisel console` or by hand, and taken up by
//! [`ObjectModelOptions::of_capture`] (so `kreisel train model`, `kreisel onboard` and the
//! console build the same model from the same folder).
//!
//! The object frame is the alignment's (see [`crate::align`]): the base frame at the first stop
//! of sequence 0. A view of sequence `s` at turntable angle θ sees the object at
//! `camera_from_object = camera_from_base · base_from_turntable(θ) · (object_from_seq0 · seq0_from_seq_s)⁻¹`.
//! Views of a sequence whose alignment failed are left out (and listed in the report).

use crate::align::{self, AlignConfig, AlignmentStatus, MaskDir};
use crate::error::{Result, TrainError};
use crate::mask::{self, CaptureMasks, MaskSettings};
use image::{GrayImage, Rgba, RgbaImage};
use kreisel_capture::calibration::format::Calibration;
use kreisel_hal::capture::CaptureFolder;
use kreisel_hal::fsutil::{write_json_atomic, write_png_atomic};
use kreisel_hal::geometry::base_from_turntable;
use kreisel_hal::geometry::{Pose, PoseRecord};
use kreisel_models::symmetry::Symmetry;
use kreisel_sim::objects::load_object;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Version of the object model folder format.
pub const OBJECT_MODEL_FORMAT_VERSION: u32 = 1;

/// `model.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectModelRecord {
    pub format_version: u32,
    pub name: String,
    /// Extent of the fused cloud along the object frame's axes, metres.
    pub size_m: [f64; 3],
    /// Centre of the fused cloud's bounding box in the object frame, metres.
    pub centre_m: [f64; 3],
    /// As declared by the operator (an object file), `none` otherwise; in the object frame
    /// (the object file's declaration turned into it by [`carry_symmetry`]).
    pub symmetry: Symmetry,
    /// The square crop (pixels) that holds the object in every SR300 / DSLR view.
    pub rgbd_crop_px: u32,
    pub still_crop_px: u32,
    /// The capture (an absolute path; models written before session 24 may hold the path as it
    /// was given) and calibration the model was built from.
    pub capture: PathBuf,
    pub calibration: Calibration,
    /// `object_from_seq0` and `seq0_from_seq` of every sequence with its status.
    pub alignment: align::AlignmentReport,
    /// Views written (of usable sequences).
    pub views: u32,
}

/// `views/…/view.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewRecord {
    pub sequence: u32,
    pub stop: u32,
    pub turntable_angle_deg: f64,
    pub rgbd_from_object: PoseRecord,
    pub still_from_object: Option<PoseRecord>,
    /// Bounding box of the SR300 mask: `[x, y, width, height]`, pixels.
    pub rgbd_box_px: [u32; 4],
    /// Bounding box of the DSLR mask.
    pub still_box_px: [u32; 4],
    /// Metres per unit of `depth.png` (absent in models written before depth cut-outs).
    #[serde(default)]
    pub depth_scale_m: Option<f64>,
}

/// `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectModelReport {
    pub object: String,
    pub views: u32,
    /// Against the simulator's exact masks (simulated captures only).
    pub mask_iou: Option<IouSummary>,
    pub still_mask_iou: Option<IouSummary>,
    /// One entry per sequence after the first.
    pub alignment: Vec<AlignmentOutcome>,
    pub model_points: usize,
    pub timings_s: Timings,
}

/// Median and minimum IoU over views.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IouSummary {
    pub median: f64,
    pub min: f64,
    pub views: usize,
}

/// The alignment of one sequence as reported.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlignmentOutcome {
    pub sequence: u32,
    pub status: AlignmentStatus,
    pub residual_rms_mm: Option<f64>,
    pub overlap: f64,
    pub reason: Option<String>,
    /// Against ground truth (simulated captures), up to the object's symmetry.
    pub rotation_deg: Option<f64>,
    pub translation_mm: Option<f64>,
    pub axis_deg: Option<f64>,
}

/// Wall time of the stages, seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    pub masks: f64,
    pub alignment: f64,
    pub writing: f64,
}

/// What `build_object_model` can be told.
#[derive(Debug, Clone, Default)]
pub struct ObjectModelOptions {
    pub masks: MaskSettings,
    /// Operator transforms per sequence (file of [`align::Overrides`]).
    pub alignment_overrides: Option<PathBuf>,
    /// The operator's symmetry declaration; `None`: from the object file of the capture's
    /// object if there is one.
    pub symmetry: Option<Symmetry>,
}

/// The operator's mask settings in a capture folder ([`MaskSettings`] as JSON), written by
/// `kreisel console` (or by hand); [`ObjectModelOptions::of_capture`] takes them up.
pub const OPERATOR_MASK_SETTINGS: &str = "mask_settings.json";

/// The operator's sequence transforms in a capture folder ([`align::Overrides`] as JSON),
/// written by `kreisel console` (or by hand); [`ObjectModelOptions::of_capture`] takes them up.
pub const OPERATOR_ALIGNMENT: &str = "alignment_overrides.json";

impl ObjectModelOptions {
    /// What a capture folder asks for: its operator's mask settings
    /// ([`OPERATOR_MASK_SETTINGS`]) and sequence transforms ([`OPERATOR_ALIGNMENT`]) where it
    /// holds them, the automatic defaults otherwise. A bad file is an error naming it and the
    /// field, never silently ignored.
    pub fn of_capture(capture_dir: &Path) -> Result<Self> {
        let settings = capture_dir.join(OPERATOR_MASK_SETTINGS);
        let masks = if settings.is_file() {
            MaskSettings::load(&settings)?
        } else {
            MaskSettings::default()
        };
        let alignment = capture_dir.join(OPERATOR_ALIGNMENT);
        let alignment_overrides = if alignment.is_file() {
            align::Overrides::load(&alignment)?;
            Some(alignment)
        } else {
            None
        };
        Ok(ObjectModelOptions {
            masks,
            alignment_overrides,
            symmetry: None,
        })
    }
}

/// What the capture's object was loaded from: its recorded source (an object file or mesh),
/// else its name (a procedural object).
fn object_source(folder: &CaptureFolder) -> &str {
    folder
        .session
        .object_source
        .as_deref()
        .unwrap_or(&folder.session.object)
}

/// The symmetry `object` declares in its own file's frame, in the object model's frame: the
/// file's mesh registered onto the fused `cloud` (global registration, geometry only: symmetric
/// objects are why this is needed, and their symmetry cannot mislead it) gives
/// `model_from_file`, whose rotation turns every axis ([`Symmetry::rotated`]). The model frame
/// is the turntable's, so an object lying on its side has its axis horizontal there.
pub fn carry_symmetry(
    object: &kreisel_sim::objects::SimObject,
    cloud: &align::PointCloud,
) -> Result<Symmetry> {
    use align::icp::{register, RegisterConfig};
    let mesh = &object.mesh;
    let mut source = align::PointCloud::default();
    let v = |i: u32| {
        let p = mesh.positions[i as usize];
        nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
    };
    for t in &mesh.triangles {
        let (a, b, c) = (v(t[0]), v(t[1]), v(t[2]));
        let Some(n) = (b - a).cross(&(c - a)).try_normalize(1e-12) else {
            continue;
        };
        let longest = (b - a).norm().max((c - a).norm()).max((c - b).norm());
        let steps = (longest / 0.003).ceil().clamp(1.0, 200.0) as usize;
        for i in 0..=steps {
            for j in 0..=steps - i {
                let (u, w) = (i as f64 / steps as f64, j as f64 / steps as f64);
                source.points_m.push(a + (b - a) * u + (c - a) * w);
                source.normals.push(n);
                source.colours_rgb.push([128; 3]);
            }
        }
    }
    let mut config = RegisterConfig::default();
    config.coarse_icp.colour_weight = 0.0;
    config.fine_icp.colour_weight = 0.0;
    config.score.colour_weight = 0.0;
    let source = align::cloud::voxel_downsample(&source, 0.002);
    let r = register(&source, cloud, &[], &config)?;
    Ok(object.symmetry.rotated(&r.target_from_source.rotation))
}

/// Builds the object model of `capture_dir` into `out` (see the module docs).
pub fn build_object_model(
    capture_dir: &Path,
    out: &Path,
    options: &ObjectModelOptions,
) -> Result<ObjectModelReport> {
    let folder = CaptureFolder::open(capture_dir)?;
    let calibration_path = capture_dir.join("calibration").join("calibration.json");
    if !calibration_path.is_file() {
        return Err(TrainError::Capture {
            path: capture_dir.to_path_buf(),
            reason: "no calibration/calibration.json: capture with --calibration, or calibrate \
                     from it first (kreisel rig calibrate --from)"
                .into(),
        });
    }
    let calibration = Calibration::load(&calibration_path)?;

    let t = std::time::Instant::now();
    let masks = mask::mask_capture(&folder, &calibration, &options.masks)?;
    mask::write_capture_masks(out, &masks)?;
    if let Some(first) = masks.stops.first() {
        mask::capture_contact_sheet(
            &folder,
            &calibration,
            &masks.record,
            first.sequence,
            first.stop,
            &out.join("contact_sheet.png"),
        )?;
    }
    let masks_s = t.elapsed().as_secs_f64();

    let t = std::time::Instant::now();
    let mask_dir = MaskDir {
        root: out.join(mask::MASKS_DIR),
    };
    let aligned = align::align_capture(
        capture_dir,
        &mask_dir,
        options.alignment_overrides.as_deref(),
        &AlignConfig::default(),
    )?;
    aligned.report.save(&out.join("alignment.json"))?;
    let alignment_s = t.elapsed().as_secs_f64();

    let t = std::time::Instant::now();
    let declared = match options.symmetry.clone() {
        Some(s) => s,
        None => match load_object(object_source(&folder)) {
            Ok(o) if !o.symmetry.is_none() => carry_symmetry(&o, &aligned.model)?,
            Ok(o) => o.symmetry,
            Err(_) => Symmetry::none(),
        },
    };
    let (views, rgbd_crop, still_crop) =
        write_views(&folder, &calibration, &masks, &aligned.report, out)?;
    align::write_ply(&out.join("cloud.ply"), &aligned.model)?;
    let (lo, hi) = cloud_bounds(&aligned.model);
    let record = ObjectModelRecord {
        format_version: OBJECT_MODEL_FORMAT_VERSION,
        name: folder.session.object.clone(),
        size_m: [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]],
        centre_m: [
            (hi[0] + lo[0]) / 2.0,
            (hi[1] + lo[1]) / 2.0,
            (hi[2] + lo[2]) / 2.0,
        ],
        symmetry: declared,
        rgbd_crop_px: rgbd_crop,
        still_crop_px: still_crop,
        // Absolute: a relative path given on the command line names the capture from the
        // caller's folder, which readers of the model folder cannot know.
        capture: std::path::absolute(capture_dir).unwrap_or_else(|_| capture_dir.to_path_buf()),
        calibration,
        alignment: aligned.report.clone(),
        views,
    };
    write_json_atomic(&out.join("model.json"), &record)?;
    write_preview(out, &record)?;
    let writing_s = t.elapsed().as_secs_f64();

    let report = report(
        &folder,
        &masks,
        &aligned.report,
        views,
        aligned.model.len(),
        Timings {
            masks: masks_s,
            alignment: alignment_s,
            writing: writing_s,
        },
    )?;
    write_json_atomic(&out.join("report.json"), &report)?;
    Ok(report)
}

/// Axis-aligned bounds of a cloud (zeros for an empty one).
/// The axis-aligned bounds `(lo, hi)` of `cloud` (zeros when empty).
pub(crate) fn cloud_bounds(cloud: &align::PointCloud) -> ([f64; 3], [f64; 3]) {
    if cloud.is_empty() {
        return ([0.0; 3], [0.0; 3]);
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &cloud.points_m {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// Bounding box `[x, y, w, h]` of the nonzero pixels (all zero for an empty mask).
pub fn mask_box(mask: &GrayImage) -> [u32; 4] {
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for (x, y, p) in mask.enumerate_pixels() {
        if p[0] != 0 {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
    }
    if x0 == u32::MAX {
        return [0; 4];
    }
    [x0, y0, x1 - x0 + 1, y1 - y0 + 1]
}

fn cut_out(colour: &image::RgbImage, mask: &GrayImage) -> RgbaImage {
    RgbaImage::from_fn(colour.width(), colour.height(), |x, y| {
        let c = colour.get_pixel(x, y);
        let a = mask
            .get_pixel_checked(x, y)
            .map(|p| if p[0] != 0 { 255 } else { 0 })
            .unwrap_or(0);
        Rgba([c[0], c[1], c[2], a])
    })
}

fn write_views(
    folder: &CaptureFolder,
    calibration: &Calibration,
    masks: &CaptureMasks,
    alignment: &align::AlignmentReport,
    out: &Path,
) -> Result<(u32, u32, u32)> {
    let rgbd_from_base = calibration.rgbd.camera_from_base()?;
    let still_from_base = calibration
        .still
        .as_ref()
        .map(|s| s.camera_from_base())
        .transpose()?;
    let object_from_seq0 = alignment
        .object_from_seq0
        .to_pose("alignment.object_from_seq0")?;
    let (mut views, mut rgbd_crop, mut still_crop) = (0u32, 0u32, 0u32);
    for stop in &masks.stops {
        let Some(a) = alignment
            .sequences
            .iter()
            .find(|a| a.sequence == stop.sequence)
        else {
            continue;
        };
        if !a.usable() {
            continue;
        }
        let Some(frame) = folder.frame(stop.sequence, stop.stop)? else {
            continue;
        };
        let seq_from_object: Pose = (object_from_seq0 * a.pose()?).inverse();
        let turn = base_from_turntable(frame.record.turntable_angle_deg.to_radians());
        let rgbd_from_object = rgbd_from_base * turn * seq_from_object;
        let still_from_object = still_from_base.map(|s| s * turn * seq_from_object);
        let dir = out
            .join("views")
            .join(format!("seq_{:02}_stop_{:03}", stop.sequence, stop.stop));
        let rgb = mask::load_rgb(&frame.dir.join("rgb.png"))?;
        let still = mask::load_rgb(&frame.dir.join("still.jpg"))?;
        write_png_atomic(&dir.join("rgb.png"), &cut_out(&rgb, &stop.rgbd))?;
        write_png_atomic(&dir.join("still.png"), &cut_out(&still, &stop.still))?;
        let mut depth = mask::load_depth(&frame.dir.join("depth.png"))?;
        for (d, m) in depth.pixels_mut().zip(stop.rgbd.pixels()) {
            if m[0] == 0 {
                d[0] = 0;
            }
        }
        write_png_atomic(&dir.join("depth.png"), &depth)?;
        let rgbd_box = mask_box(&stop.rgbd);
        let still_box = mask_box(&stop.still);
        rgbd_crop = rgbd_crop.max(rgbd_box[2].max(rgbd_box[3]));
        still_crop = still_crop.max(still_box[2].max(still_box[3]));
        write_json_atomic(
            &dir.join("view.json"),
            &ViewRecord {
                sequence: stop.sequence,
                stop: stop.stop,
                turntable_angle_deg: frame.record.turntable_angle_deg,
                rgbd_from_object: PoseRecord::from(&rgbd_from_object),
                still_from_object: still_from_object.as_ref().map(PoseRecord::from),
                rgbd_box_px: rgbd_box,
                still_box_px: still_box,
                depth_scale_m: Some(folder.session.depth_scale_m),
            },
        )?;
        views += 1;
    }
    // A margin of 10 % so that a crop of this size holds the object in every view.
    let margin = |px: u32| px + px / 10;
    Ok((views, margin(rgbd_crop), margin(still_crop)))
}

/// `preview.png`: up to 12 SR300 cut-outs on grey, 4 across, each cropped to the model's crop.
fn write_preview(out: &Path, record: &ObjectModelRecord) -> Result<()> {
    let dir = out.join("views");
    let mut names: Vec<PathBuf> = match std::fs::read_dir(&dir) {
        Ok(entries) => entries.filter_map(|e| e.ok().map(|e| e.path())).collect(),
        Err(_) => return Ok(()),
    };
    names.sort();
    let step = (names.len() / 12).max(1);
    let picked: Vec<&PathBuf> = names.iter().step_by(step).take(12).collect();
    let cell = record.rgbd_crop_px.clamp(32, 240);
    let cols = 4u32;
    let rows = (picked.len() as u32).div_ceil(cols).max(1);
    let mut sheet = image::RgbImage::from_pixel(cols * cell, rows * cell, image::Rgb([96, 96, 96]));
    for (i, view_dir) in picked.iter().enumerate() {
        let view: ViewRecord = kreisel_hal::fsutil::read_json(&view_dir.join("view.json"))?;
        let path = view_dir.join("rgb.png");
        let img = image::open(&path)
            .map_err(|e| TrainError::image(&path, e))?
            .into_rgba8();
        let [bx, by, bw, bh] = view.rgbd_box_px;
        let (cx, cy) = (bx + bw / 2, by + bh / 2);
        let (ox, oy) = ((i as u32 % cols) * cell, (i as u32 / cols) * cell);
        for dy in 0..cell {
            for dx in 0..cell {
                let sx = (cx + dx).checked_sub(cell / 2);
                let sy = (cy + dy).checked_sub(cell / 2);
                if let (Some(sx), Some(sy)) = (sx, sy) {
                    if let Some(p) = img.get_pixel_checked(sx, sy) {
                        if p[3] > 0 {
                            sheet.put_pixel(ox + dx, oy + dy, image::Rgb([p[0], p[1], p[2]]));
                        }
                    }
                }
            }
        }
    }
    Ok(write_png_atomic(&out.join("preview.png"), &sheet)?)
}

fn summary(mut v: Vec<f64>) -> Option<IouSummary> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Some(IouSummary {
        median: v[v.len() / 2],
        min: v[0],
        views: v.len(),
    })
}

/// Where the object model's frame lies in the simulator's object frame (`sim_from_model`),
/// from the capture's ground truth: per view of sequence 0, the true `rgbd_from_object` of its
/// stop against the model's `rgbd_from_object` (`sim_from_model = true⁻¹ · model`); the view
/// whose transform is nearest all others (the medoid) is taken. A yardstick for scoring poses
/// against rendered scenes (`kreisel eval`), never an input of training or perception.
/// `Ok(None)` for a capture without ground truth (a real rig).
pub fn sim_from_model(model_dir: &Path) -> Result<Option<Pose>> {
    let record: ObjectModelRecord = kreisel_hal::fsutil::read_json(&model_dir.join("model.json"))?;
    let capture = if record.capture.is_absolute() {
        record.capture.clone()
    } else {
        model_dir.join(&record.capture)
    };
    let folder = CaptureFolder::open(&capture).map_err(|e| {
        TrainError::bad_file(
            model_dir.join("model.json"),
            format!("its capture `{}`: {e}", capture.display()),
        )
    })?;
    if !folder.has_ground_truth() {
        return Ok(None);
    }
    let views = model_dir.join("views");
    let mut names: Vec<PathBuf> = std::fs::read_dir(&views)
        .map_err(|e| TrainError::file("list", &views, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("view.json").is_file())
        .collect();
    names.sort();
    let mut estimates = Vec::new();
    for dir in names {
        let view: ViewRecord = kreisel_hal::fsutil::read_json(&dir.join("view.json"))?;
        if view.sequence != 0 {
            continue;
        }
        let truth = folder
            .truth(view.sequence, view.stop)
            .map_err(|e| TrainError::bad_file(&dir, e.to_string()))?;
        let Some(t) = truth.and_then(|t| t.rgbd_from_object) else {
            continue;
        };
        let truth = t.to_pose("ground truth rgbd_from_object")?;
        let model = view.rgbd_from_object.to_pose("rgbd_from_object")?;
        estimates.push(truth.inverse() * model);
    }
    let distance = |a: &Pose, b: &Pose| {
        (a.translation.vector - b.translation.vector).norm() / 0.01
            + a.rotation.angle_to(&b.rotation).to_degrees()
    };
    Ok(estimates
        .iter()
        .min_by(|a, b| {
            let sa: f64 = estimates.iter().map(|o| distance(a, o)).sum();
            let sb: f64 = estimates.iter().map(|o| distance(b, o)).sum();
            sa.total_cmp(&sb)
        })
        .copied())
}

fn report(
    folder: &CaptureFolder,
    masks: &CaptureMasks,
    alignment: &align::AlignmentReport,
    views: u32,
    model_points: usize,
    timings_s: Timings,
) -> Result<ObjectModelReport> {
    let has_truth = folder.has_ground_truth();
    let (mut rgbd_iou, mut still_iou) = (Vec::new(), Vec::new());
    if has_truth {
        for s in &masks.stops {
            let dir = folder
                .root
                .join("ground_truth")
                .join(kreisel_hal::capture::stop_dir(s.sequence, s.stop));
            let load = |name: &str| -> Result<GrayImage> {
                let p = dir.join(name);
                Ok(image::open(&p)
                    .map_err(|e| TrainError::image(&p, e))?
                    .into_luma8())
            };
            rgbd_iou.push(mask::mask_iou(&s.rgbd, &load("mask.png")?));
            still_iou.push(mask::mask_iou(&s.still, &load("still_mask.png")?));
        }
    }
    // The yardstick's symmetry is the simulator's own object definition.
    let truth = if has_truth {
        let symmetry = load_object(object_source(folder))
            .map(|o| o.symmetry)
            .unwrap_or_default();
        align::truth_errors(folder, &alignment.sequences, &symmetry).ok()
    } else {
        None
    };
    let outcome = alignment
        .sequences
        .iter()
        .filter(|a| a.sequence > 0)
        .map(|a| {
            let e = truth
                .as_ref()
                .and_then(|t| t.iter().find(|e| e.sequence == a.sequence));
            AlignmentOutcome {
                sequence: a.sequence,
                status: a.status,
                residual_rms_mm: a.residual_rms_mm,
                overlap: a.overlap,
                reason: a.reason.clone(),
                rotation_deg: e.map(|e| e.rotation_error_deg),
                translation_mm: e.map(|e| e.translation_error_mm),
                axis_deg: e.and_then(|e| e.axis_error_deg),
            }
        })
        .collect();
    Ok(ObjectModelReport {
        object: folder.session.object.clone(),
        views,
        mask_iou: summary(rgbd_iou),
        still_mask_iou: summary(still_iou),
        alignment: outcome,
        model_points,
        timings_s,
    })
}
