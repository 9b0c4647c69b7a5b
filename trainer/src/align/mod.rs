//! View alignment (thesis 3.1.3): one coloured point cloud per capture sequence, the sequences
//! registered onto each other with no operator input, and the fused object model.
//!
//! Within a sequence the object stands still on the platter, so the views of a sequence need no
//! registration: the calibration (`camera_from_base`) and the reported turntable angle put every
//! masked depth pixel in the **sequence frame** (the turntable frame of that sequence, z up the
//! turntable axis, origin on the platter centre). Between sequences the object was placed with
//! another face up, so the sequence clouds differ by an unknown rigid transform
//! `seq0_from_seq_s`, found here globally (principal-axis candidates), refined by robust
//! point-to-plane ICP and chosen by a geometric + colour score.
//!
//! # The object frame
//!
//! As in the thesis, the first frame of the first sequence is the object's frame of reference:
//! the **object frame** is the base frame (fixed: origin on the turntable axis at the platter
//! surface, z up the axis, x and y as calibrated) at the moment the first stop of sequence 0
//! was shot. A point `p` of sequence `s` lies at
//! `object_from_seq0 · seq0_from_seq_s · p` with `object_from_seq0 = base_from_turntable(θ₀)`,
//! θ₀ the reported turntable angle of that first stop (0 on a capture that starts at 0°). The
//! camera of that first frame sees the object at `camera_from_base · p_object`.
//!
//! # Result and failures
//!
//! Every sequence gets a [`SequenceAlignment`]: the transform, the point-to-plane residual RMS
//! (mm), the overlap fraction and a status. An alignment whose overlap is below
//! [`AlignConfig::min_overlap`] or whose residual is above [`AlignConfig::max_residual_rms_mm`]
//! is [`AlignmentStatus::Failed`] (with its numbers), never good, and is left out of the model.
//! An operator override file ([`Overrides`]) wins over the automatic result.
//!
//! Ground truth (simulated captures) is used only to measure ([`truth`]), or in tests as the
//! stand-in for the masks ([`MaskDir::ground_truth`]).

#![warn(missing_docs)]

pub mod cloud;
pub mod icp;
pub(crate) use kreisel_runtime::kdtree;
pub mod ply;
pub mod truth;

pub use cloud::{
    backproject_view, estimate_normals, fuse_views, voxel_downsample, CloudConfig, MaskedView,
    PointCloud, ViewCloud,
};
pub use icp::{
    fit_quality, icp_point_to_plane, register, FitQuality, IcpConfig, IcpResult, IcpTarget,
    RegisterConfig, Registration, ScoreConfig,
};
pub use ply::{decode_ply, encode_ply, read_ply, write_ply};
pub use truth::{alignment_error, TruthError};

use crate::error::{Result, TrainError};
use kreisel_capture::calibration::format::Calibration;
use kreisel_hal::capture::{stop_dir, CaptureFolder};
use kreisel_hal::fsutil::{read_json, write_json_atomic};
use kreisel_hal::geometry::base_from_turntable;
use kreisel_hal::geometry::{Intrinsics, Pose, PoseRecord};
use kreisel_models::symmetry::Symmetry;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Where the object masks of a capture come from.
pub trait MaskSource {
    /// The mask of one stop (nonzero = object), the size of the RGB-D colour image.
    fn mask(&self, sequence: u32, stop: u32) -> Result<image::GrayImage>;
}

/// Masks stored as `ROOT/seq_SS/stop_MMM/mask.png` (the capture folder's layout).
#[derive(Debug, Clone)]
pub struct MaskDir {
    /// The folder holding `seq_SS/…`.
    pub root: PathBuf,
}

impl MaskDir {
    /// The simulator's exact masks of a capture (`ground_truth/`). A yardstick: for tests and
    /// measurements only, never for a real pipeline.
    pub fn ground_truth(capture: &CaptureFolder) -> Self {
        MaskDir {
            root: capture.root.join("ground_truth"),
        }
    }
}

impl MaskSource for MaskDir {
    fn mask(&self, sequence: u32, stop: u32) -> Result<image::GrayImage> {
        let path = self.root.join(stop_dir(sequence, stop)).join("mask.png");
        let img = image::ImageReader::open(&path)
            .map_err(|e| TrainError::file("open", &path, e))?
            .decode()
            .map_err(|e| TrainError::bad_file(&path, format!("mask: {e}")))?;
        Ok(img.into_luma8())
    }
}

/// Everything the alignment can be told.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignConfig {
    /// Back-projection and fusion.
    pub cloud: CloudConfig,
    /// Global registration and ICP.
    pub register: RegisterConfig,
    /// An alignment overlapping less than this fraction of the sequence's points fails.
    pub min_overlap: f64,
    /// An alignment with a larger point-to-plane residual RMS fails, millimetres.
    pub max_residual_rms_mm: f64,
    /// A sequence cloud with fewer points cannot be aligned.
    pub min_points: usize,
    /// Voxel of the fused object model, metres.
    pub model_voxel_m: f64,
}

impl Default for AlignConfig {
    fn default() -> Self {
        AlignConfig {
            cloud: CloudConfig::default(),
            register: RegisterConfig::default(),
            min_overlap: 0.5,
            max_residual_rms_mm: 1.2,
            min_points: 200,
            model_voxel_m: 0.002,
        }
    }
}

/// Reads the views of one sequence: colour, depth, the mask from `masks` and the reported
/// turntable angle of every captured stop.
pub fn load_sequence_views(
    capture: &CaptureFolder,
    masks: &dyn MaskSource,
    sequence: u32,
) -> Result<Vec<MaskedView>> {
    let mut views = Vec::new();
    for stop in 0..capture.session.stops {
        let Some(frame) = capture.frame(sequence, stop)? else {
            continue;
        };
        let rgb_path = frame.dir.join("rgb.png");
        let rgb = image::ImageReader::open(&rgb_path)
            .map_err(|e| TrainError::file("open", &rgb_path, e))?
            .decode()
            .map_err(|e| TrainError::bad_file(&rgb_path, format!("colour image: {e}")))?
            .into_rgb8();
        let depth_path = frame.dir.join("depth.png");
        let depth = match image::ImageReader::open(&depth_path)
            .map_err(|e| TrainError::file("open", &depth_path, e))?
            .decode()
            .map_err(|e| TrainError::bad_file(&depth_path, format!("depth image: {e}")))?
        {
            image::DynamicImage::ImageLuma16(d) => d,
            other => {
                return Err(TrainError::bad_file(
                    &depth_path,
                    format!("depth must be 16-bit grey, is {:?}", other.color()),
                ))
            }
        };
        let mask = masks.mask(sequence, stop)?;
        if mask.dimensions() != rgb.dimensions() {
            return Err(TrainError::invalid(
                format!("mask of sequence {sequence} stop {stop}"),
                format!(
                    "{}×{} does not match the colour image {}×{} of {}",
                    mask.width(),
                    mask.height(),
                    rgb.width(),
                    rgb.height(),
                    rgb_path.display()
                ),
            ));
        }
        views.push(MaskedView {
            rgb,
            depth,
            mask,
            turntable_angle_rad: frame.record.turntable_angle_deg.to_radians(),
        });
    }
    Ok(views)
}

/// The fused cloud of one sequence in its sequence frame.
pub fn sequence_cloud(
    views: &[MaskedView],
    intrinsics: &Intrinsics,
    camera_from_base: &Pose,
    depth_scale_m: f64,
    config: &CloudConfig,
) -> Result<PointCloud> {
    let clouds = views
        .iter()
        .map(|v| backproject_view(v, intrinsics, camera_from_base, depth_scale_m, config))
        .collect::<Result<Vec<_>>>()?;
    fuse_views(&clouds, config)
}

/// How a sequence's `seq0_from_seq` was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlignmentStatus {
    /// Sequence 0: identity by definition.
    Reference,
    /// Found automatically and within the overlap and residual limits.
    Aligned,
    /// Not aligned: too few points, too little overlap or too high a residual. The transform
    /// is the best found, for inspection only.
    Failed,
    /// Given by the operator (override file); residual and overlap are measured for it.
    Override,
}

/// The alignment of one sequence onto sequence 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceAlignment {
    /// The sequence `s`.
    pub sequence: u32,
    /// `seq0_from_seq_s`: sequence-`s` frame into sequence-0 frame.
    pub seq0_from_seq: PoseRecord,
    /// How it was obtained.
    pub status: AlignmentStatus,
    /// Point-to-plane residual RMS of the inlier pairs, millimetres (`null` when none).
    pub residual_rms_mm: Option<f64>,
    /// RMS chromaticity difference of the inlier pairs ([`icp::chromaticity`]).
    pub colour_rms: Option<f64>,
    /// Fraction of the sequence's points with a partner in sequence 0.
    pub overlap: f64,
    /// Points in the sequence's cloud.
    pub points: usize,
    /// Why it failed, when it did.
    pub reason: Option<String>,
    /// Wall time of the registration, seconds. Not written to `alignment.json` (the file is
    /// the same bytes for the same capture).
    #[serde(skip)]
    pub time_s: f64,
}

impl SequenceAlignment {
    /// The transform as a pose (checked).
    pub fn pose(&self) -> Result<Pose> {
        Ok(self
            .seq0_from_seq
            .to_pose(&format!("sequences[{}].seq0_from_seq", self.sequence))?)
    }

    /// Whether the sequence goes into the object model.
    pub fn usable(&self) -> bool {
        self.status != AlignmentStatus::Failed
    }
}

fn failed(sequence: u32, points: usize, reason: String) -> SequenceAlignment {
    SequenceAlignment {
        sequence,
        seq0_from_seq: PoseRecord::from(&Pose::identity()),
        status: AlignmentStatus::Failed,
        residual_rms_mm: None,
        colour_rms: None,
        overlap: 0.0,
        points,
        reason: Some(reason),
        time_s: 0.0,
    }
}

/// Judges a fit against the limits: the status and the reason for a failure.
fn judge(quality: &FitQuality, config: &AlignConfig) -> (AlignmentStatus, Option<String>) {
    let rms_mm = quality.residual_rms_m * 1e3;
    if quality.overlap < config.min_overlap {
        (
            AlignmentStatus::Failed,
            Some(format!(
                "overlap {:.2} below {:.2} (residual {rms_mm:.2} mm)",
                quality.overlap, config.min_overlap
            )),
        )
    } else if rms_mm.is_nan() || rms_mm > config.max_residual_rms_mm {
        (
            AlignmentStatus::Failed,
            Some(format!(
                "residual {rms_mm:.2} mm above {:.2} mm (overlap {:.2})",
                config.max_residual_rms_mm, quality.overlap
            )),
        )
    } else {
        (AlignmentStatus::Aligned, None)
    }
}

fn finite_or_none(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// Aligns every sequence cloud onto `clouds[0]` (sequence indices are positions in `clouds`),
/// except those in `skip` (the operator overrides them: they get a failed placeholder for
/// [`apply_overrides`] to replace). Never fails as a whole: a sequence that cannot be aligned
/// is reported as failed.
pub fn align_sequences(
    clouds: &[PointCloud],
    skip: &[u32],
    config: &AlignConfig,
) -> Vec<SequenceAlignment> {
    let mut out = Vec::with_capacity(clouds.len());
    let Some(reference) = clouds.first() else {
        return out;
    };
    let ref_ok = reference.len() >= config.min_points && reference.has_normals();
    out.push(if ref_ok {
        SequenceAlignment {
            sequence: 0,
            seq0_from_seq: PoseRecord::from(&Pose::identity()),
            status: AlignmentStatus::Reference,
            residual_rms_mm: Some(0.0),
            colour_rms: Some(0.0),
            overlap: 1.0,
            points: reference.len(),
            reason: None,
            time_s: 0.0,
        }
    } else {
        failed(
            0,
            reference.len(),
            format!(
                "the reference sequence has {} points (at least {} with normals needed)",
                reference.len(),
                config.min_points
            ),
        )
    });
    for (s, cloud) in clouds.iter().enumerate().skip(1) {
        let s = s as u32;
        if skip.contains(&s) {
            out.push(failed(
                s,
                cloud.len(),
                "left to the operator's override".into(),
            ));
            continue;
        }
        if !ref_ok {
            out.push(failed(
                s,
                cloud.len(),
                "the reference sequence 0 has no usable cloud".into(),
            ));
            continue;
        }
        if cloud.len() < config.min_points || !cloud.has_normals() {
            out.push(failed(
                s,
                cloud.len(),
                format!(
                    "{} points (at least {} with normals needed)",
                    cloud.len(),
                    config.min_points
                ),
            ));
            continue;
        }
        let t = Instant::now();
        match register(cloud, reference, &[], &config.register) {
            Ok(r) => {
                let (status, reason) = judge(&r.quality, config);
                out.push(SequenceAlignment {
                    sequence: s,
                    seq0_from_seq: PoseRecord::from(&r.target_from_source),
                    status,
                    residual_rms_mm: finite_or_none(r.quality.residual_rms_m * 1e3),
                    colour_rms: finite_or_none(r.quality.colour_rms),
                    overlap: r.quality.overlap,
                    points: cloud.len(),
                    reason,
                    time_s: t.elapsed().as_secs_f64(),
                });
            }
            Err(e) => out.push(failed(s, cloud.len(), format!("registration: {e}"))),
        }
    }
    out
}

/// The operator's override file: `seq0_from_seq` per sequence, which wins over the automatic
/// alignment.
///
/// ```json
/// { "seq0_from_seq": { "1": { "translation_m": [0.01, 0.0, 0.05],
///                             "rotation_wxyz": [0.7071, 0.7071, 0.0, 0.0] } } }
/// ```
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Overrides {
    /// Sequence index → `seq0_from_seq`.
    pub seq0_from_seq: BTreeMap<u32, PoseRecord>,
}

impl Overrides {
    /// Reads and checks an override file; errors name the file and the sequence.
    pub fn load(path: &Path) -> Result<Self> {
        let o: Overrides = read_json(path)?;
        for (s, p) in &o.seq0_from_seq {
            p.to_pose(&format!("seq0_from_seq.{s}"))
                .map_err(|e| TrainError::within(path, e))?;
        }
        Ok(o)
    }
}

/// Replaces the alignments of the sequences named in `overrides` by the operator's transforms
/// (status [`AlignmentStatus::Override`]), measuring their residual and overlap against
/// sequence 0. A sequence the capture does not have is an error naming it.
pub fn apply_overrides(
    alignments: &mut [SequenceAlignment],
    clouds: &[PointCloud],
    overrides: &Overrides,
    config: &AlignConfig,
) -> Result<()> {
    let target = match clouds.first() {
        Some(c) if c.has_normals() => Some(IcpTarget::new(c.clone())?),
        _ => None,
    };
    for (s, record) in &overrides.seq0_from_seq {
        let pose = record.to_pose(&format!("seq0_from_seq.{s}"))?;
        let (Some(a), Some(cloud)) = (
            alignments.iter_mut().find(|a| a.sequence == *s),
            clouds.get(*s as usize),
        ) else {
            return Err(TrainError::invalid(
                format!("seq0_from_seq.{s}"),
                format!(
                    "the capture has no sequence {s} ({} sequences)",
                    clouds.len()
                ),
            ));
        };
        let quality = target
            .as_ref()
            .filter(|_| !cloud.is_empty())
            .map(|t| fit_quality(cloud, t, &pose, &config.register.score));
        a.seq0_from_seq = *record;
        a.status = AlignmentStatus::Override;
        a.reason = None;
        a.residual_rms_mm = quality.and_then(|q| finite_or_none(q.residual_rms_m * 1e3));
        a.colour_rms = quality.and_then(|q| finite_or_none(q.colour_rms));
        a.overlap = quality.map(|q| q.overlap).unwrap_or(0.0);
    }
    Ok(())
}

/// The fused object model: every usable sequence moved into the object frame
/// (`object_from_seq0 · seq0_from_seq_s`), voxel-downsampled to `voxel_m`.
pub fn object_model(
    clouds: &[PointCloud],
    alignments: &[SequenceAlignment],
    object_from_seq0: &Pose,
    voxel_m: f64,
) -> Result<PointCloud> {
    let mut all = PointCloud::default();
    for a in alignments.iter().filter(|a| a.usable()) {
        let Some(cloud) = clouds.get(a.sequence as usize) else {
            continue;
        };
        all.extend(&cloud.transformed(&(object_from_seq0 * a.pose()?)));
    }
    Ok(voxel_downsample(&all, voxel_m))
}

/// `alignment.json`: the alignment of a capture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlignmentReport {
    /// The object's name as the capture recorded it.
    pub object: String,
    /// `object_from_seq0 = base_from_turntable(θ₀)`, θ₀ the first stop's reported angle.
    pub object_from_seq0: PoseRecord,
    /// One entry per sequence, sequence 0 first.
    pub sequences: Vec<SequenceAlignment>,
    /// Points in the fused model.
    pub model_points: usize,
}

impl AlignmentReport {
    /// Writes the report as JSON, atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        Ok(write_json_atomic(path, self)?)
    }
}

/// A capture aligned: the report, the sequence clouds (sequence frames) and the model.
#[derive(Debug, Clone)]
pub struct AlignedCapture {
    /// Transforms, residuals, statuses.
    pub report: AlignmentReport,
    /// One fused cloud per sequence, in its sequence frame.
    pub sequence_clouds: Vec<PointCloud>,
    /// The fused model in the object frame.
    pub model: PointCloud,
}

impl AlignedCapture {
    /// Writes `alignment.json` (the report) and `model.ply` (the fused model, binary PLY) into
    /// `dir`, each atomically.
    pub fn save(&self, dir: &Path) -> Result<()> {
        self.report.save(&dir.join("alignment.json"))?;
        write_ply(&dir.join("model.ply"), &self.model)
    }
}

/// Aligns a capture folder: sequence clouds from the masks, global registration onto
/// sequence 0, the operator's overrides (if a file is given), the fused model. Reads the
/// capture's own calibration (`calibration/calibration.json`).
pub fn align_capture(
    capture_dir: &Path,
    masks: &dyn MaskSource,
    overrides: Option<&Path>,
    config: &AlignConfig,
) -> Result<AlignedCapture> {
    let capture = CaptureFolder::open(capture_dir)?;
    let calibration_path = capture_dir.join("calibration").join("calibration.json");
    if !calibration_path.is_file() {
        return Err(TrainError::Capture {
            path: capture_dir.to_path_buf(),
            reason: "no calibration/calibration.json: poses cannot be made without one".into(),
        });
    }
    let calibration = Calibration::load(&calibration_path)?;
    let camera_from_base = calibration
        .rgbd
        .camera_from_base()
        .map_err(|e| TrainError::within(&calibration_path, e))?;
    let intrinsics = calibration.rgbd.intrinsics;
    let mut clouds = Vec::new();
    for s in 0..capture.session.sequences {
        let views = load_sequence_views(&capture, masks, s)?;
        clouds.push(sequence_cloud(
            &views,
            &intrinsics,
            &camera_from_base,
            capture.session.depth_scale_m,
            &config.cloud,
        )?);
    }
    let overrides = overrides
        .map(|path| Overrides::load(path).map(|o| (path, o)))
        .transpose()?;
    let skip: Vec<u32> = overrides
        .as_ref()
        .map(|(_, o)| o.seq0_from_seq.keys().copied().collect())
        .unwrap_or_default();
    let mut alignments = align_sequences(&clouds, &skip, config);
    if let Some((path, o)) = &overrides {
        apply_overrides(&mut alignments, &clouds, o, config)
            .map_err(|e| TrainError::within(path, e))?;
    }
    let first_angle_deg = (0..capture.session.stops)
        .find_map(|m| capture.frame(0, m).ok().flatten())
        .map(|f| f.record.turntable_angle_deg)
        .unwrap_or(0.0);
    let object_from_seq0 = base_from_turntable(first_angle_deg.to_radians());
    let model = object_model(
        &clouds,
        &alignments,
        &object_from_seq0,
        config.model_voxel_m,
    )?;
    Ok(AlignedCapture {
        report: AlignmentReport {
            object: capture.session.object.clone(),
            object_from_seq0: PoseRecord::from(&object_from_seq0),
            sequences: alignments,
            model_points: model.len(),
        },
        sequence_clouds: clouds,
        model,
    })
}

/// Errors of every aligned sequence against the ground truth of a simulated capture
/// (`ground_truth/seq_SS/stop_MMM/truth.json`, `turntable_from_object`), up to `symmetry`.
/// Failed sequences are measured too (their transform is the best found).
///
/// The sequence frames of the alignment are the turntable frames *as calibrated*: the
/// calibration fixes the base frame's x and y by the tag board, which the operator never lays
/// exactly square on the platter, so they differ from the simulator's turntable frame by a
/// fixed turn `Y = calibrated_base_from_true_base = camera_from_base⁻¹ · true camera_from_base`
/// (from `calibration/calibration.json` and `ground_truth/rig.json`). The true placements are
/// moved into the calibrated frames (`Y · T_s`) before they are compared.
pub fn truth_errors(
    capture: &CaptureFolder,
    alignments: &[SequenceAlignment],
    symmetry: &Symmetry,
) -> Result<Vec<TruthError>> {
    let calibration_path = capture.root.join("calibration").join("calibration.json");
    let camera_from_base = Calibration::load(&calibration_path)?
        .rgbd
        .camera_from_base()
        .map_err(|e| TrainError::within(&calibration_path, e))?;
    let rig = capture.rig_truth()?.ok_or_else(|| TrainError::Capture {
        path: capture.root.clone(),
        reason: "no ground_truth/rig.json: not a simulated capture".into(),
    })?;
    let true_camera_from_base = rig
        .rgbd_from_base
        .to_pose("ground_truth rig.json rgbd_from_base")?;
    let y = camera_from_base.inverse() * true_camera_from_base;
    let placement = |s: u32| -> Result<Pose> {
        let field = format!("ground_truth seq {s} turntable_from_object");
        let record = (0..capture.session.stops)
            .find_map(|m| capture.truth(s, m).transpose())
            .transpose()?
            .and_then(|t| t.turntable_from_object)
            .ok_or_else(|| TrainError::invalid(&field, "no truth.json with a placement"))?;
        Ok(y * record.to_pose(&field)?)
    };
    let t0 = placement(0)?;
    alignments
        .iter()
        .filter(|a| a.sequence > 0)
        .map(|a| {
            let ts = placement(a.sequence)?;
            Ok(alignment_error(a.sequence, &a.pose()?, &t0, &ts, symmetry))
        })
        .collect()
}
