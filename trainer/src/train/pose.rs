//! `kreisel train pose`: the pose net of thesis chapter 5 ([`crate::nets::pose`]) trained on
//! the pose samples of a dataset folder, on the cached features of a trained segmentation net
//! ([`super::pose_data`]), exported as one ONNX graph from the red-pushed crop to the pose.
//!
//! The loss (thesis 5.1, 7.1.5), summed over the batch as the thesis defines it, with `e_xy`
//! the squared error of `x, y` and `e_q` that of the quaternion:
//!
//! - [`LossForm::Weighted`] (7.1.5): `β·e_xy + (1 − β)·e_q`;
//! - [`LossForm::Inverse`] (chapter 5): `e_xy / β + e_q`.
//!
//! `e_q` is taken against the target and its negation, whichever is nearer (`q` and `−q` are one
//! rotation; the thesis compared against the target alone). Targets are the synthesiser's,
//! canonical over the object's symmetry; multi-block heads are scored on the object's block
//! only. Adam with a short warm-up and a cosine decay over the budget (`--epochs`,
//! `--minutes`, whichever ends first).
//!
//! Optionally (`fine_tune_epochs`, `--fine-tune-epochs`), the head's training is followed by
//! end-to-end epochs: a trainable copy of the segmentation net's feature extractor and the head
//! learn together on the crops themselves (decoded once into memory, [`CropStore`]), with their
//! own Adam, warm-up and cosine decay. The pose net then carries its own extractor: `pose.onnx`
//! holds it, `pose_features.safetensors` keeps its weights, `pose_net.json` names them
//! (`tuned_features`) and the report gains `fine_tune`.
//!
//! Two departures from the thesis, both recorded in `kreisel.pose`: the net locates the centre
//! of the model's bounding box (`PoseObject::point_m`), not the object origin, which on a
//! symmetric object is ambiguous (the procedural objects' origins lie at their base: two poses
//! that look alike put it at two places); and the crops are turned upright by their visible
//! mask's orientation first (`PoseTrainConfig::upright`, `kreisel_models::pose::Upright`), so
//! the in-plane rotation is the mask's and the net learns only what the mask does not say.
//!
//! Errors (thesis 5.2) are measured on the validation split at the thesis's 320-px crop scale:
//! the located point's pixel error (the origin's for the thesis's target), the quaternion's norm
//! error and the angle `2·acos(|<q1, q2>|)` up to the symmetry, and BOP's MSPD (pixels) and MSSD
//! (mm) on the object's model points, the symmetry taken about the located point. For those 6D
//! errors the point's depth is the true one: the net predicts no depth, the runtime reads it
//! from the depth image.
//!
//! The validation split holds whole captured views out (a fifth of them, chosen by the
//! synthesiser): each validation sample shows the object from a turntable angle the net never
//! saw. The thesis's figures (7.1) come from a different split: its validation drew from the
//! same captured frames as its training, at new in-plane rotations (more in-plane samples per
//! frame closed its validation gap, figure 7.1, which held-out views cannot show).
//! `seen_view_samples` (`--seen-view-samples M`) holds the last M samples of every captured
//! training view out of training and scores them as [`PoseReport::seen_views`], so both
//! figures stand side by side.
//!
//! # Files written to the nets folder
//!
//! ```text
//! NETS_DIR/
//!   pose.onnx           crop → pose: input `image` [1, 3, S, S], output `pose` [1, blocks, 6],
//!                       metadata kreisel.kind = pose, kreisel.classes, kreisel.input,
//!                       kreisel.pose (kreisel_models::pose::PoseSpec)
//!   pose_report.json    [`PoseReport`]: per class and overall `median_px`, `median_deg`, …,
//!                       `epoch_seconds`, the curve, the export check, `seen_views` (with
//!                       `--seen-view-samples`); written last
//!   pose_curves.png     training loss and validation medians against training time
//!   pose_net.json       [`PoseNetFile`]: head architecture, crop input, spec
//!   pose_head.safetensors  the head's weights (for `--from`)
//!   pose_features.safetensors  with fine-tuning only: the extractor's weights (the
//!                       segmentation net's layout; removed by a later run without it)
//!   pose_features/      the feature cache ([`super::pose_data`])
//! ```

use super::checkpoint::{
    ids_from_paths, load_weights, load_weights_bytes, save_weights, weights_bytes,
};
use super::curves::{render, Panel, Series};
use super::pose_data::{sha256_hex, CacheSource, CropStore, FeatureCache, PoseSet, SampleRef};
use super::seg::{devices, learning_rate, unit_hash};
use crate::error::{Result, TrainError};
use crate::nets::layers::values;
use crate::nets::onnx::encode;
use crate::nets::parity::{max_abs_diff, run_tract};
use crate::nets::pose::{features_model, PoseHead, PoseHeadConfig, PoseNet, TunedPose, BLOCK};
use crate::nets::seg::{SegNet, SegNetConfig};
use crate::synth::run::Progress;
use crate::synth::{is_captured_view, Split};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};
use kreisel_hal::fsutil::{read_json, write_atomic, write_json_atomic, write_png_atomic};
use kreisel_hal::geometry::PoseRecord;
use kreisel_models::onnx::InputSpec;
use kreisel_models::pose::{
    unit_to_xy, xy_to_unit, CropBackground, PoseBlocks, PoseSpec, Upright, XyScaling,
};
use kreisel_models::symmetry::Symmetry;
use nalgebra::{Matrix3, Point3, Quaternion, UnitQuaternion, Vector3};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The thesis's crop side: errors are reported at this scale.
pub const THESIS_CROP_PX: f64 = 320.0;

/// The two forms of the weighted loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossForm {
    /// `β·e_xy + (1 − β)·e_q` (thesis 7.1.5).
    Weighted,
    /// `e_xy / β + e_q` (thesis chapter 5).
    Inverse,
}

/// Which samples train (and which validate).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Occlusion {
    /// Every sample.
    All,
    /// Only samples without a synthetic occluder.
    Without,
}

/// Everything `kreisel train pose` can be told.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseTrainConfig {
    pub seed: u64,
    pub epochs: Option<u32>,
    pub minutes: Option<f64>,
    pub batch: usize,
    pub learning_rate: f64,
    pub blocks: PoseBlocks,
    pub xy: XyScaling,
    pub loss: LossForm,
    /// β of the loss.
    pub beta: f64,
    /// Side of the crop the net reads (the thesis: 320; errors are reported at 320).
    pub input_px: u32,
    /// The refine block whose output the head reads: 1 (1/4 of the crop, the last maps, as the
    /// thesis) to 4 (1/32).
    #[serde(default = "first_level")]
    pub feature_level: u8,
    pub loader_threads: usize,
    /// Training samples: all, or those without an occluder.
    pub train_occlusion: Occlusion,
    /// Only the first K in-plane rotations of each view train (thesis 7.1.2: 24 / 36 / 60).
    pub per_view: Option<u32>,
    /// Classes left out of training (evaluated only: thesis 7.1.6's unseen drill).
    pub unseen: Vec<String>,
    /// Start from the pose net in this folder: its head's weights are kept; a multi-block head
    /// gets a block per new class, copied from the old block that fits its samples best (or
    /// the old blocks' mean: [`nearest_block`]).
    pub from: Option<PathBuf>,
    /// With `from`: share of the old classes' samples used in each epoch.
    pub old_share: f64,
    /// Head widths (convolutions, fully connected).
    pub convs: [usize; 3],
    pub fc: [usize; 2],
    /// Rotation targets canonical over each object's symmetry (thesis 7.1.7's invariant ground
    /// truth); false trains on the true rotation (with `w ≥ 0`) and is only for comparing.
    pub canonical: bool,
    /// After the head has trained on the cached features: epochs of end-to-end training of the
    /// feature extractor and the head together on the crops (0: none, the features stay the
    /// segmentation net's).
    #[serde(default)]
    pub fine_tune_epochs: u32,
    /// Adam's peak learning rate of the fine-tuning (warm-up and cosine decay over its epochs).
    #[serde(default = "fine_tune_rate")]
    pub fine_tune_learning_rate: f64,
    /// Crops turned upright before the net (`kreisel_models::pose::Upright`): the in-plane
    /// rotation is then the mask's, not the net's to learn. With `from`, that net's choice
    /// holds.
    #[serde(default = "upright_default")]
    pub upright: bool,
    /// What the crops show outside the object's mask: [`CropBackground::Flat`] by default (one
    /// colour; with the synthesiser's pushed backgrounds the head learnt each sample's
    /// surroundings and missed new samples of the views it trained on by twice its training
    /// error, BENCHMARKS "Crops without their surroundings"). With `from`, that net's choice
    /// holds.
    #[serde(default)]
    pub background: CropBackground,
    /// The last M in-plane samples of every captured training view are held out of training
    /// and scored as a second validation, [`PoseReport::seen_views`]: the thesis's split
    /// (its 7.1 validation drew from the same captured frames as its training; more in-plane
    /// samples per frame closed its gap, figure 7.1), beside the held-out views of
    /// [`PoseReport::per_class`]. 0: none.
    #[serde(default)]
    pub seen_view_samples: u32,
}

fn upright_default() -> bool {
    true
}

fn fine_tune_rate() -> f64 {
    3e-4
}

impl Default for PoseTrainConfig {
    fn default() -> Self {
        let light = PoseHeadConfig::light(1, 1, 1);
        Self {
            seed: 0,
            epochs: None,
            minutes: None,
            batch: 32,
            learning_rate: 1e-3,
            blocks: PoseBlocks::Multi,
            xy: XyScaling::Unit,
            loss: LossForm::Weighted,
            beta: 0.5,
            input_px: 96,
            feature_level: 1,
            loader_threads: 2,
            train_occlusion: Occlusion::All,
            per_view: None,
            unseen: vec![],
            from: None,
            old_share: 0.25,
            convs: light.convs,
            fc: light.fc,
            canonical: true,
            fine_tune_epochs: 0,
            fine_tune_learning_rate: fine_tune_rate(),
            upright: upright_default(),
            background: CropBackground::Flat,
            seen_view_samples: 0,
        }
    }
}

/// Default budget when neither `epochs` nor `minutes` is given.
pub const DEFAULT_MINUTES: f64 = 5.0;

/// The errors of a set of samples (medians; `None` without samples).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Figures {
    pub samples: usize,
    /// Origin pixel error at the 320-px crop scale.
    pub median_px: Option<f64>,
    /// Rotation angle up to the symmetry, degrees.
    pub median_deg: Option<f64>,
    /// `|q̂ − q|` (the nearer sign, up to the symmetry), the thesis's ·10⁻² figure divided by 100.
    pub median_quat_norm: Option<f64>,
    /// BOP's MSPD at the 320-px crop scale, pixels.
    pub median_mspd_px: Option<f64>,
    /// BOP's MSSD, millimetres.
    pub median_mssd_mm: Option<f64>,
    /// Share of samples within 5 px and 5°.
    pub within_5px_5deg: Option<f64>,
}

/// Figures per class, all samples and split by occlusion.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ClassFigures {
    #[serde(flatten)]
    pub all: Figures,
    pub unoccluded: Figures,
    pub occluded: Figures,
}

/// One sample's errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SampleError {
    pub class_id: u8,
    pub occlusion: f64,
    pub px: f64,
    pub deg: f64,
    pub quat_norm: f64,
    pub mspd_px: f64,
    pub mssd_mm: f64,
}

/// One validation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PosePoint {
    pub epoch: f64,
    pub seconds: f64,
    pub train_loss: Option<f64>,
    /// Mean training loss parts since the last point: `e_xy`, `e_q` per sample.
    pub train_xy: Option<f64>,
    pub train_q: Option<f64>,
    pub val_median_px: Option<f64>,
    pub val_median_deg: Option<f64>,
    /// Per class name: validation median `[px, deg]`.
    pub val_per_class: BTreeMap<String, [Option<f64>; 2]>,
}

/// The burn net against tract on the exported file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseExportCheck {
    pub max_abs_diff: f32,
    pub crops: usize,
}

fn first_level() -> u8 {
    1
}

/// `pose_net.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseNetFile {
    pub head: PoseHeadConfig,
    /// The refine block the head reads.
    #[serde(default = "first_level")]
    pub feature_level: u8,
    pub input: InputSpec,
    pub spec: PoseSpec,
    /// sha256 of the weights whose features the head first trained on: the segmentation net's
    /// `seg.safetensors`, or (`--from` a fine-tuned net) that net's `tuned_features`.
    pub seg_weights_sha256: String,
    /// With fine-tuning: the feature extractor's own weights (`pose_features.safetensors`, in
    /// the segmentation net's layout), which `pose.onnx` holds instead of the segmentation
    /// net's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tuned_features: Option<TunedFeatures>,
    /// Per class whose capture was simulated: the object model's frame in the simulator's
    /// object frame ([`crate::object_model::sim_from_model`]). Ground truth for `kreisel eval`
    /// only (the runtime never reads this file).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub sim_from_model: BTreeMap<String, PoseRecord>,
}

/// [`PoseNetFile::tuned_features`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TunedFeatures {
    /// File name in the nets folder.
    pub file: String,
    pub sha256: String,
    /// Epochs of end-to-end training.
    pub epochs: u32,
}

/// The fine-tuned feature extractor's weights file in a nets folder.
pub const TUNED_FEATURES_FILE: &str = "pose_features.safetensors";

/// [`PoseNetFile::sim_from_model`] of every class of the dataset at `root` whose object model
/// came from a simulated capture.
pub fn sim_truth(root: &Path) -> Result<BTreeMap<String, PoseRecord>> {
    let summary = super::data::read_summary(root)?;
    let mut out = BTreeMap::new();
    for c in &summary.classes {
        if let Some(p) = crate::object_model::sim_from_model(&c.model_dir)? {
            out.insert(c.name.clone(), PoseRecord::from(&p));
        }
    }
    Ok(out)
}

/// `pose_report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseReport {
    /// Per class name: validation figures at the 320-px scale.
    pub per_class: BTreeMap<String, ClassFigures>,
    /// Over every validation sample of the trained classes.
    pub overall: ClassFigures,
    /// The held-back samples of the training views ([`PoseTrainConfig::seen_view_samples`]),
    /// per class and overall: views the net trained on, at in-plane rotations, backgrounds and
    /// occluders it did not. Absent without held-back samples.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seen_views: Option<SeenViews>,
    /// Training-split figures (on up to [`TRAIN_FIGURE_SAMPLES`] samples), per class and overall.
    pub train_per_class: BTreeMap<String, Figures>,
    pub train_overall: Figures,
    /// Mean seconds of a training epoch (without validation).
    pub epoch_seconds: f64,
    pub epochs: f64,
    pub steps: u64,
    pub train_seconds: f64,
    pub samples_per_s: f64,
    pub train_samples_per_epoch: usize,
    /// Seconds computing the feature cache (0 when it was reused).
    pub feature_seconds: f64,
    pub feature_cache_reused: bool,
    /// Classes added to `from`'s net.
    pub new_classes: Vec<String>,
    /// Where each new class's block was copied from (multi block, [`nearest_block`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub copied_blocks: Vec<BlockCopy>,
    /// The end-to-end fine-tuning, when there was one (its epochs are the curve's last).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fine_tune: Option<FineTuneFigures>,
    pub parameters: usize,
    pub export: PoseExportCheck,
    pub config: PoseTrainConfig,
    pub net: PoseNetFile,
    pub curve: Vec<PosePoint>,
    /// `(seconds, loss)` every few steps.
    pub loss: Vec<(f64, f64)>,
}

/// [`PoseReport::seen_views`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeenViews {
    /// Held-back samples per captured training view.
    pub per_view: u32,
    pub per_class: BTreeMap<String, ClassFigures>,
    pub overall: ClassFigures,
}

/// [`PoseReport::fine_tune`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FineTuneFigures {
    pub epochs: u32,
    /// Mean seconds of an epoch (without validation).
    pub epoch_seconds: f64,
    pub samples_per_s: f64,
    /// Seconds decoding the crops into memory.
    pub crop_seconds: f64,
    pub learning_rate: f64,
}

/// Training samples evaluated for the training-split figures.
pub const TRAIN_FIGURE_SAMPLES: usize = 3000;

/// The segmentation net of a nets folder (`seg_net.json`, `seg.safetensors`) and the sha256
/// of its weights.
pub fn load_seg(nets: &Path, device: &Device) -> Result<(SegNet, SegNetConfig, String)> {
    let cfg_path = nets.join("seg_net.json");
    let config: SegNetConfig = read_json(&cfg_path)?;
    config
        .validate()
        .map_err(|e| TrainError::within(&cfg_path, e))?;
    let weights = nets.join("seg.safetensors");
    let bytes = std::fs::read(&weights).map_err(|e| TrainError::file("read", &weights, e))?;
    let mut net = ids_from_paths(SegNet::new(&config, device));
    load_weights(&mut net, &weights)?;
    Ok((net, config, sha256_hex(&bytes)))
}

/// The target of a record: `x, y` (as `xy` scales them for an `input_px` crop) and the
/// quaternion.
/// Where the object's point `point_m` (object frame, metres) lies in a sample's written crop,
/// `[-1, 1]` (the origin's `origin_unit` for the origin).
pub fn point_unit(record: &crate::synth::pose::PoseSampleRecord, point_m: [f64; 3]) -> [f64; 2] {
    if point_m == [0.0; 3] {
        return record.origin_unit;
    }
    let p = camera_point(record, point_m);
    let k = &record.cam_k;
    let size = record.size_px;
    [
        xy_to_unit(k[0] * p.x / p.z + k[2], size),
        xy_to_unit(k[4] * p.y / p.z + k[5], size),
    ]
}

/// The object-frame point `point_m` in the sample's camera frame, metres.
fn camera_point(record: &crate::synth::pose::PoseSampleRecord, point_m: [f64; 3]) -> Vector3<f64> {
    let (r, t) = true_pose(record);
    r * Vector3::from(point_m) + t
}

/// The sample's true `camera_from_object` (before canonicalisation): rotation, translation.
fn true_pose(record: &crate::synth::pose::PoseSampleRecord) -> (UnitQuaternion<f64>, Vector3<f64>) {
    let truth = &record.camera_from_object;
    let w = truth.rotation_wxyz;
    (
        UnitQuaternion::from_quaternion(Quaternion::new(w[0], w[1], w[2], w[3])),
        Vector3::from(truth.translation_m),
    )
}

fn target(
    record: &crate::synth::pose::PoseSampleRecord,
    xy: XyScaling,
    input_px: u32,
    canonical: bool,
    turn: Option<Upright>,
    point_m: [f64; 3],
) -> [f32; 6] {
    let q = if canonical {
        record.quaternion_wxyz
    } else {
        let q = record.camera_from_object.rotation_wxyz;
        if q[0] < 0.0 {
            q.map(|v| -v)
        } else {
            q
        }
    };
    let unit = point_unit(record, point_m);
    let ([x, y], q) = match turn {
        Some(t) => (t.to_turned(unit), t.to_turned_rotation(q)),
        None => (unit, q),
    };
    [
        xy.from_unit(x, input_px) as f32,
        xy.from_unit(y, input_px) as f32,
        q[0] as f32,
        q[1] as f32,
        q[2] as f32,
        q[3] as f32,
    ]
}

/// The rotations `S` of a symmetry for MSSD / MSPD: the finite part, and the continuous axis
/// sampled every `step_deg` (BOP discretises continuous symmetries the same way).
pub fn symmetry_rotations(symmetry: &Symmetry, step_deg: f64) -> Vec<UnitQuaternion<f64>> {
    let mut finite = vec![UnitQuaternion::identity()];
    finite.extend(symmetry.discrete_elements().iter().copied());
    match symmetry.continuous_axis() {
        None => finite,
        Some(axis) => {
            let n = (360.0 / step_deg).round().max(1.0) as usize;
            let mut out = Vec::with_capacity(n * finite.len());
            for k in 0..n {
                let turn =
                    UnitQuaternion::from_axis_angle(&axis, (k as f64 * step_deg).to_radians());
                out.extend(finite.iter().map(|s| turn * s));
            }
            out
        }
    }
}

/// The errors of one prediction (`pred`: `x, y` of the object's point `point_m` as `[-1, 1]`
/// of the crop and a unit quaternion) against its record (see the module docs). The symmetry
/// is taken about `point_m` (the model's centre, on a symmetric object's axes).
pub fn sample_error(
    record: &crate::synth::pose::PoseSampleRecord,
    pred_unit: [f64; 2],
    pred_q: [f64; 4],
    symmetry: &Symmetry,
    point_m: [f64; 3],
    rotations: &[UnitQuaternion<f64>],
    points: &[Point3<f64>],
) -> SampleError {
    let size = record.size_px;
    let [tx, ty] = point_unit(record, point_m);
    let du = (pred_unit[0] - tx).hypot(pred_unit[1] - ty);
    let px = du * THESIS_CROP_PX / 2.0;
    let q_hat = UnitQuaternion::from_quaternion(Quaternion::new(
        pred_q[0], pred_q[1], pred_q[2], pred_q[3],
    ));
    let t = record.quaternion_wxyz;
    let q_true = UnitQuaternion::from_quaternion(Quaternion::new(t[0], t[1], t[2], t[3]));
    let deg = symmetry.angle_between(&q_hat, &q_true).to_degrees();
    let c = symmetry.canonical(&q_hat);
    let (a, b) = (c.into_inner().coords, q_true.into_inner().coords);
    let quat_norm = (a - b).norm().min((a + b).norm());
    // 6D: the predicted pixel of the point back-projected at the point's true depth, the
    // origin behind it by the predicted rotation.
    let k = Matrix3::from_row_slice(&record.cam_k);
    let (r_true, t_true) = true_pose(record);
    let (u, v) = (
        unit_to_xy(pred_unit[0], size),
        unit_to_xy(pred_unit[1], size),
    );
    let centre = Vector3::from(point_m);
    let z = (r_true * centre + t_true).z;
    let t_hat = Vector3::new(
        (u - k[(0, 2)]) / k[(0, 0)] * z,
        (v - k[(1, 2)]) / k[(1, 1)] * z,
        z,
    ) - q_hat * centre;
    // The predicted rotation is the canonical one; the true pose is the uncanonicalised one:
    // both are compared up to the symmetry.
    let project = |p: &Vector3<f64>| {
        let x = k * p;
        nalgebra::Vector2::new(x.x / x.z, x.y / x.z)
    };
    let mut mssd = f64::INFINITY;
    let mut mspd = f64::INFINITY;
    let scale = THESIS_CROP_PX / f64::from(size);
    for s in rotations {
        let (mut d3, mut d2) = (0f64, 0f64);
        for p in points {
            let a = q_hat * p.coords + t_hat;
            // the symmetric equivalent of the true pose, turned about the centre
            let b = r_true * (centre + s * (p.coords - centre)) + t_true;
            d3 = d3.max((a - b).norm());
            d2 = d2.max((project(&a) - project(&b)).norm());
        }
        mssd = mssd.min(d3);
        mspd = mspd.min(d2);
    }
    SampleError {
        class_id: record.class_id,
        occlusion: record.occlusion,
        px,
        deg,
        quat_norm,
        mspd_px: mspd * scale,
        mssd_mm: mssd * 1000.0,
    }
}

/// The median of the finite values (`None` for none).
pub(crate) fn median(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    })
}

/// Medians of `errors`.
pub fn figures(errors: &[&SampleError]) -> Figures {
    let get = |f: fn(&SampleError) -> f64| median(errors.iter().map(|e| f(e)).collect());
    Figures {
        samples: errors.len(),
        median_px: get(|e| e.px),
        median_deg: get(|e| e.deg),
        median_quat_norm: get(|e| e.quat_norm),
        median_mspd_px: get(|e| e.mspd_px),
        median_mssd_mm: get(|e| e.mssd_mm),
        within_5px_5deg: (!errors.is_empty()).then(|| {
            errors
                .iter()
                .filter(|e| e.px <= 5.0 && e.deg <= 5.0)
                .count() as f64
                / errors.len() as f64
        }),
    }
}

/// All / unoccluded / occluded figures of `errors`.
pub fn class_figures(errors: &[&SampleError]) -> ClassFigures {
    let un: Vec<&SampleError> = errors
        .iter()
        .copied()
        .filter(|e| e.occlusion <= 0.0)
        .collect();
    let oc: Vec<&SampleError> = errors
        .iter()
        .copied()
        .filter(|e| e.occlusion > 0.0)
        .collect();
    ClassFigures {
        all: figures(errors),
        unoccluded: figures(&un),
        occluded: figures(&oc),
    }
}

/// Per-class figures by name and over every error.
pub fn per_class<T>(
    errors: &[SampleError],
    classes: &[String],
    make: impl Fn(&[&SampleError]) -> T,
) -> (BTreeMap<String, T>, T) {
    let mut map = BTreeMap::new();
    for (id, name) in classes.iter().enumerate().skip(1) {
        let e: Vec<&SampleError> = errors
            .iter()
            .filter(|e| usize::from(e.class_id) == id)
            .collect();
        if !e.is_empty() {
            map.insert(name.clone(), make(&e));
        }
    }
    let all: Vec<&SampleError> = errors.iter().collect();
    (map, make(&all))
}

fn class_medians(errors: &[SampleError], classes: &[String]) -> BTreeMap<String, [Option<f64>; 2]> {
    per_class(errors, classes, figures)
        .0
        .into_iter()
        .map(|(k, f)| (k, [f.median_px, f.median_deg]))
        .collect()
}

/// Everything prepared for training: the set, the cache, the nets.
pub struct Prepared {
    pub set: PoseSet,
    pub cache: FeatureCache,
    pub seg: SegNet,
    pub seg_config: SegNetConfig,
    pub seg_sha: String,
    pub input: InputSpec,
    /// The refine block the features come from.
    pub level: u8,
    /// The crops are turned upright before the net (the set's turns are found).
    pub upright: bool,
    /// What the crops show outside the object's mask.
    pub background: CropBackground,
    /// When `seg` is not the segmentation net's extractor but a fine-tuned pose net's
    /// (`--from` a fine-tuned net): its file's entry and bytes.
    pub tuned: Option<(TunedFeatures, Vec<u8>)>,
}

/// The fine-tuned feature extractor of the pose net in `nets` (its `pose_net.json` naming
/// `tuned_features`), with the classifier grown to `classes` so that it has the shape of
/// `seg_config`'s net, and its file; `None` when that net reads the segmentation net's
/// features. Errors name the file.
pub fn load_tuned_features(
    nets: &Path,
    seg_config: &SegNetConfig,
    device: &Device,
) -> Result<Option<(SegNet, TunedFeatures, Vec<u8>)>> {
    let path = nets.join("pose_net.json");
    let file: PoseNetFile = read_json(&path)?;
    let Some(tuned) = file.tuned_features else {
        return Ok(None);
    };
    let weights = nets.join(&tuned.file);
    let bytes = std::fs::read(&weights).map_err(|e| TrainError::file("read", &weights, e))?;
    if sha256_hex(&bytes) != tuned.sha256 {
        return Err(TrainError::bad_file(
            &weights,
            format!("its sha256 is not the one {} names", path.display()),
        ));
    }
    let old_classes = file.spec.objects.len() + 1;
    if old_classes > seg_config.classes.len() {
        return Err(TrainError::bad_file(
            &path,
            format!(
                "{} classes, more than the segmentation net's {}",
                old_classes,
                seg_config.classes.len()
            ),
        ));
    }
    let old_config = SegNetConfig {
        classes: seg_config.classes[..old_classes].to_vec(),
        ..seg_config.clone()
    };
    let mut net = ids_from_paths(SegNet::new(&old_config, device));
    load_weights_bytes(&mut net, bytes.clone(), &weights)?;
    let net = ids_from_paths(net.grow_classes(seg_config.classes.len(), device)?);
    Ok(Some((net, tuned, bytes)))
}

/// Opens the dataset, checks it against the segmentation net, finds the crops' upright turns
/// when `upright` says, and opens or builds the feature cache in `cache_dir`. With
/// `features_from` (a nets folder whose pose net was fine-tuned), the features are that pose
/// net's own extractor's, not the segmentation net's.
#[allow(clippy::too_many_arguments)]
pub fn prepare(
    dataset_dir: &Path,
    seg_dir: &Path,
    cache_dir: &Path,
    input_px: u32,
    level: u8,
    upright: bool,
    background: CropBackground,
    features_from: Option<&Path>,
    progress: &dyn Progress,
) -> Result<Prepared> {
    if !(1..=4).contains(&level) {
        return Err(TrainError::invalid(
            "feature_level",
            format!("{level}: a refine block, 1 (1/4 of the crop, the last) ..= 4 (1/32)"),
        ));
    }
    if !(32..=512).contains(&input_px) || !input_px.is_multiple_of(4) {
        return Err(TrainError::invalid(
            "input_px",
            "a multiple of 4 in 32 ..= 512",
        ));
    }
    let mut set = PoseSet::open(dataset_dir)?;
    if upright {
        set.find_upright(progress)?;
    }
    let (_, infer) = devices();
    let (seg, seg_config, seg_sha) = load_seg(seg_dir, &infer)?;
    if seg_config.classes != set.classes {
        return Err(TrainError::bad_file(
            seg_dir.join("seg_net.json"),
            format!(
                "its classes {:?} differ from the dataset's {:?} ({})",
                &seg_config.classes[1..],
                &set.classes[1..],
                dataset_dir.join("classes.json").display()
            ),
        ));
    }
    let (seg, seg_sha, tuned) =
        match features_from.map(|d| load_tuned_features(d, &seg_config, &infer)) {
            Some(Err(e)) => return Err(e),
            Some(Ok(Some((net, tuned, bytes)))) => {
                let sha = tuned.sha256.clone();
                (net, sha, Some((tuned, bytes)))
            }
            Some(Ok(None)) | None => (seg, seg_sha, None),
        };
    let input = InputSpec {
        width: input_px,
        height: input_px,
        ..seg_config.input.clone()
    };
    let features_onnx = encode(&features_model(
        &seg,
        &seg_config,
        input_px as usize,
        level,
    )?);
    let cache = FeatureCache::open_or_build(
        cache_dir,
        &CacheSource {
            set: &set,
            seg_weights_sha256: seg_sha.clone(),
            input_px,
            level,
            upright,
            background,
            input: input.clone(),
            features_onnx,
        },
        progress,
    )?;
    Ok(Prepared {
        set,
        cache,
        seg,
        seg_config,
        seg_sha,
        input,
        level,
        upright,
        background,
        tuned,
    })
}

/// What predicts: the head on the cached features, or a fine-tuned whole net on the crops.
#[derive(Clone, Copy)]
pub enum Predictor<'a> {
    Head(&'a PoseHead),
    Whole(&'a TunedPose, &'a CropStore),
}

/// The predictions for `samples`: per sample `x, y` as `[-1, 1]` and the quaternion of the
/// sample's block.
pub fn predict(
    net: Predictor,
    prepared: &Prepared,
    samples: &[SampleRef],
    xy: XyScaling,
    blocks: PoseBlocks,
    threads: usize,
    device: &Device,
) -> Result<Vec<([f64; 2], [f64; 4])>> {
    let [c, h, w] = prepared.cache.manifest.dims;
    let chunk = 64;
    let batches: Vec<Vec<SampleRef>> = samples.chunks(chunk).map(|c| c.to_vec()).collect();
    let side = prepared.input.width as usize;
    let inputs: Box<dyn Iterator<Item = Result<Vec<f32>>>> = match net {
        Predictor::Head(_) => Box::new(prepared.cache.loader(batches.clone(), threads, 2)),
        Predictor::Whole(_, crops) => Box::new(batches.iter().map(|b| crops.batch(b))),
    };
    let mut out = Vec::with_capacity(samples.len());
    for (batch, x) in batches.iter().zip(inputs) {
        let x = x?;
        let n = batch.len();
        let (y, nb) = match net {
            Predictor::Head(head) => {
                let t = Tensor::<4>::from_data(TensorData::new(x, [n, c, h, w]), device);
                (head.forward(t), head.blocks())
            }
            Predictor::Whole(whole, _) => {
                let t = Tensor::<4>::from_data(TensorData::new(x, [n, 3, side, side]), device);
                (whole.forward(t, prepared.level), whole.head.blocks())
            }
        };
        let y = values(y, "pose")?;
        for (k, s) in batch.iter().enumerate() {
            let class = usize::from(prepared.set.record(*s).class_id);
            let b = match blocks {
                PoseBlocks::Single => 0,
                PoseBlocks::Multi => class - 1,
            };
            let v = &y[(k * nb + b) * BLOCK..(k * nb + b + 1) * BLOCK];
            let s_px = prepared.input.width;
            let unit = [
                xy.to_unit(f64::from(v[0]), s_px),
                xy.to_unit(f64::from(v[1]), s_px),
            ];
            let q = [v[2], v[3], v[4], v[5]].map(f64::from);
            out.push(match prepared.set.upright(*s) {
                Some(t) => (t.origin_unit(unit), t.rotation(q)),
                None => (unit, q),
            });
        }
    }
    Ok(out)
}

/// The errors of `samples` under `net`.
pub fn evaluate(
    net: Predictor,
    prepared: &Prepared,
    samples: &[SampleRef],
    config: &PoseTrainConfig,
    device: &Device,
) -> Result<Vec<SampleError>> {
    let preds = predict(
        net,
        prepared,
        samples,
        config.xy,
        config.blocks,
        config.loader_threads,
        device,
    )?;
    let rotations: Vec<Vec<UnitQuaternion<f64>>> = prepared
        .set
        .objects
        .iter()
        .map(|o| symmetry_rotations(&o.symmetry, 5.0))
        .collect();
    use rayon::prelude::*;
    Ok(samples
        .par_iter()
        .zip(preds.par_iter())
        .map(|(s, (u, q))| {
            let r = prepared.set.record(*s);
            let id = usize::from(r.class_id) - 1;
            let o = &prepared.set.objects[id];
            sample_error(
                r,
                *u,
                *q,
                &o.symmetry,
                o.point_m,
                &rotations[id],
                &prepared.set.points[id],
            )
        })
        .collect())
}

/// An epoch's training losses so far, and the window of the loss curve.
#[derive(Default)]
struct EpochLoss {
    /// Sum of the steps' per-sample losses, and of `e_xy`, `e_q` over every sample.
    sum: f64,
    sum_xy: f64,
    sum_q: f64,
    /// Steps.
    n: u64,
    window: (f64, u64),
}

impl EpochLoss {
    /// A step's loss `lv` over a batch of `b` and its parts' sums; every 20 steps a point of the
    /// loss curve at `seconds`.
    fn add(
        &mut self,
        lv: f64,
        exy: f64,
        eq: f64,
        b: usize,
        seconds: f64,
        curve: &mut Vec<(f64, f64)>,
    ) {
        self.sum += lv / b as f64;
        self.sum_xy += exy;
        self.sum_q += eq;
        self.n += 1;
        self.window.0 += lv / b as f64;
        self.window.1 += 1;
        if self.window.1 >= 20 {
            curve.push((seconds, self.window.0 / self.window.1 as f64));
            self.window = (0.0, 0);
        }
    }

    /// The curve's point after the epoch: these losses, the medians of `seen` (the trained
    /// classes' validation errors) and per class those of `errors`.
    fn point(
        &self,
        epoch: f64,
        seconds: f64,
        batch: usize,
        seen: &[SampleError],
        errors: &[SampleError],
        set: &PoseSet,
    ) -> PosePoint {
        let f = figures(&seen.iter().collect::<Vec<_>>());
        let n = self.n;
        let samples = (n as usize * batch) as f64;
        PosePoint {
            epoch,
            seconds,
            train_loss: (n > 0).then(|| self.sum / n as f64),
            train_xy: (n > 0).then(|| self.sum_xy / samples),
            train_q: (n > 0).then(|| self.sum_q / samples),
            val_median_px: f.median_px,
            val_median_deg: f.median_deg,
            val_per_class: class_medians(errors, &set.classes),
        }
    }
}

/// A curve point as a line of progress.
fn point_line(p: &PosePoint) -> String {
    format!(
        "loss {:.4}, val median {:.2} px, {:.2}°, {:.0} s",
        p.train_loss.unwrap_or(f64::NAN),
        p.val_median_px.unwrap_or(f64::NAN),
        p.val_median_deg.unwrap_or(f64::NAN),
        p.seconds
    )
}

/// The loss of a batch's predictions `[b, blocks, 6]` (module docs) and, as numbers, the loss
/// and its sums `Σ e_xy`, `Σ e_q`; a loss that is not finite is an error.
fn batch_loss(
    pred: Tensor<3>,
    batch: &[SampleRef],
    set: &PoseSet,
    config: &PoseTrainConfig,
    s_px: u32,
    step: u64,
    device: &Device,
) -> Result<(Tensor<1>, f64, f64, f64)> {
    let b = batch.len();
    let mut tv = Vec::with_capacity(b * BLOCK);
    let mut idx = Vec::with_capacity(b * BLOCK);
    for s in batch {
        let r = set.record(*s);
        tv.extend_from_slice(&target(
            r,
            config.xy,
            s_px,
            config.canonical,
            set.upright(*s),
            set.objects[usize::from(r.class_id) - 1].point_m,
        ));
        let block = match config.blocks {
            PoseBlocks::Single => 0,
            PoseBlocks::Multi => i64::from(r.class_id) - 1,
        };
        idx.extend(std::iter::repeat_n(block, BLOCK));
    }
    let tgt = Tensor::<2>::from_data(TensorData::new(tv, [b, BLOCK]), device);
    let pred = match config.blocks {
        PoseBlocks::Single => pred,
        PoseBlocks::Multi => pred.gather(
            1,
            Tensor::<3, Int>::from_data(TensorData::new(idx, [b, 1, BLOCK]), device),
        ),
    }
    .reshape([b, BLOCK]);
    let dxy = pred.clone().slice([0..b, 0..2]) - tgt.clone().slice([0..b, 0..2]);
    let pq = pred.slice([0..b, 2..BLOCK]);
    let tq = tgt.slice([0..b, 2..BLOCK]);
    let e_xy = (dxy.clone() * dxy).sum_dim(1);
    let dm = pq.clone() - tq.clone();
    let dp = pq + tq;
    let e_q = (dm.clone() * dm)
        .sum_dim(1)
        .min_pair((dp.clone() * dp).sum_dim(1));
    let exy_sum = e_xy.sum();
    let eq_sum = e_q.sum();
    let beta = config.beta as f32;
    let (w_xy, w_q) = match config.loss {
        LossForm::Weighted => (beta, 1.0 - beta),
        LossForm::Inverse => (1.0 / beta, 1.0),
    };
    let loss = exy_sum.clone().mul_scalar(w_xy) + eq_sum.clone().mul_scalar(w_q);
    let lv = f64::from(loss.clone().into_scalar::<f32>());
    if !lv.is_finite() {
        return Err(TrainError::invalid(
            "training",
            format!("the loss became {lv} at step {step} (lower the learning rate?)"),
        ));
    }
    Ok((
        loss,
        lv,
        f64::from(exy_sum.into_scalar::<f32>()),
        f64::from(eq_sum.into_scalar::<f32>()),
    ))
}

/// The block a new class's block was copied from ([`nearest_block`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlockCopy {
    /// The new class.
    pub class: String,
    /// The class whose block it copied, or [`MEAN_BLOCK`].
    pub from: String,
    /// Each candidate's mean loss on the new class's training samples (the training's
    /// weighted form, per sample), by the name [`BlockCopy::from`] would take.
    pub losses: BTreeMap<String, f64>,
    /// The samples it was measured on.
    pub samples: usize,
}

/// [`BlockCopy::from`] of a block that kept the old blocks' mean.
pub const MEAN_BLOCK: &str = "mean of the old blocks";

/// At most this many of the new class's training samples choose its block's copy.
pub const COPY_CHOICE_SAMPLES: usize = 512;

/// Which candidate block to copy into class `class_id`'s block (multi block, never trained
/// on it): the one that already predicts the class's training samples best (thesis 7.1.8 copied the block of the
/// drill it had for a new drill; here the features say which object is alike): each block of
/// `candidates` (0-based, the old classes' blocks, and the class's own block to keep it as it
/// is: the old blocks' mean after [`PoseHead::grow_blocks`]) is scored by the training's loss on
/// up to [`COPY_CHOICE_SAMPLES`] of the class's training samples, spread over them, and the
/// lowest taken (`None`: keep the class's own block). `head` is the inference copy; errors
/// name the feature cache.
pub fn nearest_block(
    head: &PoseHead,
    prepared: &Prepared,
    config: &PoseTrainConfig,
    class_id: u8,
    candidates: &[usize],
    device: &Device,
) -> Result<(Option<usize>, BlockCopy)> {
    let set = &prepared.set;
    let own = usize::from(class_id).wrapping_sub(1);
    let nb = head.blocks();
    if own >= nb || candidates.is_empty() || candidates.iter().any(|&b| b >= nb) {
        return Err(TrainError::invalid(
            "copy_block",
            format!("class {class_id} from blocks {candidates:?} of {nb}"),
        ));
    }
    let all: Vec<SampleRef> = set
        .samples(Split::Train)
        .into_iter()
        .filter(|s| set.record(*s).class_id == class_id)
        .collect();
    let stride = all.len().div_ceil(COPY_CHOICE_SAMPLES).max(1);
    let samples: Vec<SampleRef> = all.into_iter().step_by(stride).collect();
    let name_of = |b: usize| {
        if b == own {
            MEAN_BLOCK.to_string()
        } else {
            set.classes
                .get(b + 1)
                .cloned()
                .unwrap_or_else(|| format!("block {b}"))
        }
    };
    if samples.is_empty() {
        return Ok((
            None,
            BlockCopy {
                class: set.classes[own + 1].clone(),
                from: MEAN_BLOCK.to_string(),
                losses: BTreeMap::new(),
                samples: 0,
            },
        ));
    }
    let [c, h, w] = prepared.cache.manifest.dims;
    let s_px = prepared.input.width;
    // Each candidate's outputs scored as the training scores one block's.
    let single = PoseTrainConfig {
        blocks: PoseBlocks::Single,
        ..config.clone()
    };
    let batches: Vec<Vec<SampleRef>> = samples.chunks(64).map(|c| c.to_vec()).collect();
    let mut sums = vec![0f64; candidates.len()];
    let loader = prepared
        .cache
        .loader(batches.clone(), config.loader_threads, 2);
    for (batch, x) in batches.iter().zip(loader) {
        let n = batch.len();
        let t = Tensor::<4>::from_data(TensorData::new(x?, [n, c, h, w]), device);
        let y = head.forward(t);
        for (sum, &b) in sums.iter_mut().zip(candidates) {
            let pred = y.clone().slice([0..n, b..b + 1, 0..BLOCK]);
            // `batch_loss` refuses a loss that is not finite: that candidate cannot win.
            *sum += batch_loss(pred, batch, set, &single, s_px, 0, device)
                .map_or(f64::INFINITY, |(_, loss, _, _)| loss);
        }
    }
    let n = samples.len() as f64;
    let losses: Vec<f64> = sums.iter().map(|s| s / n).collect();
    let best = candidates
        .iter()
        .zip(&losses)
        .filter(|(_, l)| l.is_finite())
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map_or(own, |(&b, _)| b);
    Ok((
        (best != own).then_some(best),
        BlockCopy {
            class: set.classes[own + 1].clone(),
            from: name_of(best),
            losses: candidates.iter().map(|&b| name_of(b)).zip(losses).collect(),
            samples: samples.len(),
        },
    ))
}

fn check_config(config: &PoseTrainConfig) -> Result<()> {
    if config.batch == 0 || config.batch > 1024 {
        return Err(TrainError::invalid("batch", "must be 1 ..= 1024"));
    }
    if !(config.learning_rate > 0.0 && config.learning_rate < 1.0) {
        return Err(TrainError::invalid("learning_rate", "must be in (0, 1)"));
    }
    if config.epochs == Some(0) || config.minutes.is_some_and(|m| m.is_nan() || m <= 0.0) {
        return Err(TrainError::invalid("epochs / minutes", "must be positive"));
    }
    let beta_ok = match config.loss {
        LossForm::Weighted => config.beta > 0.0 && config.beta < 1.0,
        LossForm::Inverse => config.beta > 0.0 && config.beta.is_finite(),
    };
    if !beta_ok {
        return Err(TrainError::invalid(
            "beta",
            format!(
                "{}: in (0, 1) for the weighted loss, positive for the inverse one",
                config.beta
            ),
        ));
    }
    if !(0.0..=1.0).contains(&config.old_share) {
        return Err(TrainError::invalid("old_share", "must be in [0, 1]"));
    }
    if config.per_view == Some(0) {
        return Err(TrainError::invalid("per_view", "at least 1"));
    }
    Ok(())
}

/// The head to start from, its classes' count before growing and the new class names.
fn initial_head(
    config: &PoseTrainConfig,
    head_config: &PoseHeadConfig,
    classes: &[String],
    device: &Device,
) -> Result<(PoseHead, Vec<String>)> {
    device.seed(config.seed ^ 0x905e);
    let Some(from) = &config.from else {
        return Ok((ids_from_paths(PoseHead::new(head_config, device)), vec![]));
    };
    let path = from.join("pose_net.json");
    let old: PoseNetFile = read_json(&path)?;
    let n_old = old.spec.objects.len() + 1;
    let old_names: Vec<&str> = old.spec.objects.iter().map(|o| o.name.as_str()).collect();
    let new_names: Vec<&str> = classes[1..].iter().map(String::as_str).collect();
    if new_names.len() < old_names.len() || new_names[..old_names.len()] != old_names[..] {
        return Err(TrainError::bad_file(
            &path,
            format!("its classes {old_names:?} must begin the dataset's classes {new_names:?}"),
        ));
    }
    if old.spec.blocks != config.blocks || old.spec.xy != config.xy {
        return Err(TrainError::bad_file(
            &path,
            format!(
                "a {:?}-block net with {:?} output; asked for {:?} / {:?}",
                old.spec.blocks, old.spec.xy, config.blocks, config.xy
            ),
        ));
    }
    let same_shape = PoseHeadConfig {
        blocks: old.head.blocks,
        feature_mean: old.head.feature_mean.clone(),
        feature_std: old.head.feature_std.clone(),
        ..head_config.clone()
    };
    if old.head != same_shape {
        return Err(TrainError::bad_file(
            &path,
            format!("head {:?}, this run's is {:?}", old.head, same_shape),
        ));
    }
    let mut head = ids_from_paths(PoseHead::new(&old.head, device));
    load_weights(&mut head, &from.join("pose_head.safetensors"))?;
    let head = ids_from_paths(head.grow_blocks(head_config.blocks)?);
    Ok((head, classes[n_old..].to_vec()))
}

/// Trains on the dataset at `dataset_dir` with the features of the segmentation net in
/// `seg_dir`, into `out` (see the module docs).
pub fn train_pose(
    dataset_dir: &Path,
    seg_dir: &Path,
    out: &Path,
    config: &PoseTrainConfig,
    progress: &dyn Progress,
) -> Result<PoseReport> {
    // A training step allocates and frees hundreds of MB (`crate::memory`).
    crate::memory::keep_freed_memory();
    check_config(config)?;
    std::fs::create_dir_all(out).map_err(|e| TrainError::file("create", out, e))?;
    let report_path = out.join("pose_report.json");
    // A report left from an earlier run would look like this one's until it is rewritten.
    if report_path.is_file() {
        std::fs::remove_file(&report_path)
            .map_err(|e| TrainError::file("remove", &report_path, e))?;
    }
    // Nets grown from an earlier one read crops as it did, and locate its classes' points.
    let from_spec = match &config.from {
        Some(from) => Some(read_json::<PoseNetFile>(&from.join("pose_net.json"))?.spec),
        None => None,
    };
    let upright = from_spec.as_ref().map_or(config.upright, |s| s.upright);
    if upright != config.upright {
        progress.note(&format!(
            "crops {}turned upright, as the pose net in {} was trained",
            if upright { "" } else { "not " },
            config.from.as_deref().unwrap_or(out).display()
        ));
    }
    let background = from_spec
        .as_ref()
        .map_or(config.background, |s| s.background);
    if background != config.background {
        progress.note(&format!(
            "crops {} outside the mask, as the pose net in {} was trained",
            match background {
                CropBackground::Pushed => "pushed towards red",
                CropBackground::Flat => "flat",
            },
            config.from.as_deref().unwrap_or(out).display()
        ));
    }
    let mut prepared = prepare(
        dataset_dir,
        seg_dir,
        &out.join("pose_features"),
        config.input_px,
        config.feature_level,
        upright,
        background,
        config.from.as_deref(),
        progress,
    )?;
    if let Some(old) = &from_spec {
        for (o, was) in prepared.set.objects.iter_mut().zip(&old.objects) {
            if o.name == was.name {
                o.point_m = was.point_m;
            }
        }
    }
    let trained = train_prepared(&prepared, config, progress)?;
    write_outputs(
        out,
        &prepared,
        &trained.head,
        trained.features.as_ref(),
        trained.report,
    )
}

/// A finished training: the report (without the export check), the head (inference copy) and
/// its errors on every validation sample of the run.
pub struct Trained {
    pub report: PoseReport,
    pub head: PoseHead,
    /// The fine-tuned feature extractor (inference copy), when the run fine-tuned.
    pub features: Option<SegNet>,
    pub errors: Vec<SampleError>,
}

/// The training on prepared features (no files written).
pub fn train_prepared(
    prepared: &Prepared,
    config: &PoseTrainConfig,
    progress: &dyn Progress,
) -> Result<Trained> {
    train_prepared_from(prepared, config, None, progress)
}

/// [`train_prepared`] starting from the head weights in `start` (a `.safetensors` of
/// [`save_weights`] for a head of this run's shape; `config.from` is then ignored): what the
/// retain/copy experiment compares.
pub fn train_prepared_from(
    prepared: &Prepared,
    config: &PoseTrainConfig,
    start: Option<&Path>,
    progress: &dyn Progress,
) -> Result<Trained> {
    check_config(config)?;
    let set = &prepared.set;
    for u in &config.unseen {
        if !set.classes[1..].contains(u) {
            return Err(TrainError::invalid(
                "unseen",
                format!(
                    "`{u}` is not a class of the dataset ({:?})",
                    &set.classes[1..]
                ),
            ));
        }
    }
    let (device, infer) = devices();
    let objects = set.classes.len() - 1;
    let blocks = match config.blocks {
        PoseBlocks::Single => 1,
        PoseBlocks::Multi => objects,
    };
    let [c, h, w] = prepared.cache.manifest.dims;
    if h != w {
        return Err(TrainError::invalid(
            "features",
            format!("{h}×{w} maps are not square"),
        ));
    }
    let head_config = PoseHeadConfig {
        features: c,
        feature_px: h,
        convs: config.convs,
        fc: config.fc,
        blocks,
        feature_mean: prepared.cache.manifest.channel_mean.clone(),
        feature_std: prepared.cache.manifest.channel_std.clone(),
    };
    head_config.validate()?;
    let (mut head, new_classes) = match start {
        Some(weights) => {
            let mut h = ids_from_paths(PoseHead::new(&head_config, &device));
            load_weights(&mut h, weights)?;
            (h, vec![])
        }
        None => initial_head(config, &head_config, &set.classes, &device)?,
    };
    let first_new = set.classes.len() - new_classes.len();
    // Each new block (grown as the old blocks' mean) takes the old block that fits it best.
    let mut copied_blocks = Vec::new();
    if config.blocks == PoseBlocks::Multi && !new_classes.is_empty() {
        // Copying into one new block leaves the old blocks and the other new ones as they are.
        let grown = head.valid();
        for id in first_new..set.classes.len() {
            let candidates: Vec<usize> = (0..first_new - 1).chain([id - 1]).collect();
            let (best, copy) =
                nearest_block(&grown, prepared, config, id as u8, &candidates, &infer)?;
            if let Some(b) = best {
                head = head.copy_block(id - 1, &[b])?;
            }
            copied_blocks.push(copy);
        }
    }
    let unseen = |id: u8| config.unseen.contains(&set.classes[usize::from(id)]);
    let occlusion_ok =
        |s: &SampleRef| config.train_occlusion == Occlusion::All || set.record(*s).occlusion <= 0.0;
    // The thesis's split (`seen_view_samples`): the last M in-plane samples of each captured
    // training view are held back from training and scored on their own.
    let mut view_samples: BTreeMap<(u8, &str), u32> = BTreeMap::new();
    if config.seen_view_samples > 0 {
        for s in set.samples(Split::Train) {
            let r = set.record(s);
            let n = view_samples
                .entry((r.class_id, r.view.as_str()))
                .or_default();
            *n = (*n).max(r.rotation_index + 1);
        }
    }
    if let Some(((class_id, view), n)) = view_samples
        .iter()
        .find(|((_, v), n)| is_captured_view(v) && **n <= config.seen_view_samples)
    {
        return Err(TrainError::invalid(
            "seen_view_samples",
            format!(
                "{} of the {n} samples of {}'s view {view} would leave it none to train on",
                config.seen_view_samples,
                set.classes[usize::from(*class_id)]
            ),
        ));
    }
    let held_back = |s: &SampleRef| {
        let r = set.record(*s);
        config.seen_view_samples > 0
            && is_captured_view(&r.view)
            && r.rotation_index + config.seen_view_samples
                >= view_samples[&(r.class_id, r.view.as_str())]
    };
    let keep = |s: &SampleRef| {
        let r = set.record(*s);
        !unseen(r.class_id)
            && occlusion_ok(s)
            && config.per_view.is_none_or(|k| r.rotation_index < k)
            && !held_back(s)
    };
    let all_train: Vec<SampleRef> = set.samples(Split::Train).into_iter().filter(keep).collect();
    let held: Vec<SampleRef> = set
        .samples(Split::Train)
        .into_iter()
        .filter(|s| held_back(s) && occlusion_ok(s) && !unseen(set.record(*s).class_id))
        .collect();
    let train: Vec<SampleRef> = all_train
        .iter()
        .copied()
        .enumerate()
        .filter(|(i, s)| {
            config.from.is_none()
                || usize::from(set.record(*s).class_id) >= first_new
                || unit_hash(config.seed, *i) < config.old_share
        })
        .map(|(_, s)| s)
        .collect();
    let val: Vec<SampleRef> = set
        .samples(Split::Val)
        .into_iter()
        .filter(occlusion_ok)
        .collect();
    if train.len() < config.batch {
        return Err(TrainError::invalid(
            "batch",
            format!(
                "{} training samples for batches of {}",
                train.len(),
                config.batch
            ),
        ));
    }
    if val.is_empty() {
        return Err(TrainError::bad_file(
            set.root.join("pose").join("val"),
            "no validation samples",
        ));
    }
    let batches_per_epoch = train.len() / config.batch;
    let (max_epochs, max_seconds) = match (config.epochs, config.minutes) {
        (None, None) => (None, Some(DEFAULT_MINUTES * 60.0)),
        (e, m) => (e, m.map(|m| m * 60.0)),
    };
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let s_px = prepared.input.width;
    let val_seen: Vec<SampleRef> = val
        .iter()
        .copied()
        .filter(|s| !unseen(set.record(*s).class_id))
        .collect();
    let score = |head: &PoseHead| -> Result<Vec<SampleError>> {
        evaluate(
            Predictor::Head(&head.valid()),
            prepared,
            &val,
            config,
            &infer,
        )
    };
    let seen_errors = |errors: &[SampleError]| -> Vec<SampleError> {
        errors
            .iter()
            .copied()
            .filter(|e| !unseen(e.class_id))
            .collect()
    };
    let mut curve = Vec::new();
    let mut loss_points = Vec::new();
    let mut train_seconds = 0.0;
    let mut epoch_seconds = Vec::new();
    let mut step_seconds = 0.0;
    let (mut steps, mut samples_seen, mut epoch) = (0u64, 0u64, 0u32);
    let mut last_errors = None;
    let progress_of = |epoch: u32, batch: usize, seconds: f64| {
        let by_epochs = max_epochs.map_or(0.0, |e| {
            (f64::from(epoch) + batch as f64 / batches_per_epoch as f64) / f64::from(e)
        });
        let by_time = max_seconds.map_or(0.0, |m| seconds / m);
        by_epochs.max(by_time)
    };
    let spent = |epoch: u32, seconds: f64| {
        max_epochs.is_some_and(|e| epoch >= e) || max_seconds.is_some_and(|m| seconds >= m)
    };
    {
        let t = Instant::now();
        let e = score(&head)?;
        train_seconds += t.elapsed().as_secs_f64();
        let f = figures(&seen_errors(&e).iter().collect::<Vec<_>>());
        curve.push(PosePoint {
            epoch: 0.0,
            seconds: train_seconds,
            train_loss: None,
            train_xy: None,
            train_q: None,
            val_median_px: f.median_px,
            val_median_deg: f.median_deg,
            val_per_class: class_medians(&e, &set.classes),
        });
        progress.note(&format!(
            "before training: val median {:.1} px, {:.1}° ({} train samples, {} val)",
            f.median_px.unwrap_or(f64::NAN),
            f.median_deg.unwrap_or(f64::NAN),
            train.len(),
            val_seen.len()
        ));
    }
    let mut stopped_early = false;
    let mut fine_tune = None;
    while !spent(epoch, train_seconds) && !stopped_early {
        let mut order = train.clone();
        order.shuffle(&mut Pcg64Mcg::seed_from_u64(
            config.seed ^ 0x9053 ^ (u64::from(epoch) << 32),
        ));
        let batches: Vec<Vec<SampleRef>> = order
            .chunks_exact(config.batch)
            .map(|c| c.to_vec())
            .collect();
        let loader = prepared
            .cache
            .loader(batches.clone(), config.loader_threads, 4);
        progress.stage(&format!("pose epoch {}", epoch + 1), batches.len() as u64);
        let epoch_start = train_seconds;
        let mut losses = EpochLoss::default();
        for (bi, (batch, x)) in batches.iter().zip(loader).enumerate() {
            let t = Instant::now();
            let x = x?;
            let b = batch.len();
            let x = Tensor::<4>::from_data(TensorData::new(x, [b, c, h, w]), &device);
            let pred = head.forward(x);
            let (loss, lv, exy, eq) = batch_loss(pred, batch, set, config, s_px, steps, &device)?;
            let grads = GradientsParams::from_grads(loss.backward(), &head);
            let lr = learning_rate(
                config.learning_rate,
                steps,
                progress_of(epoch, bi, train_seconds),
            );
            head = optim.step(lr, head, grads);
            let dt = t.elapsed().as_secs_f64();
            steps += 1;
            samples_seen += b as u64;
            step_seconds += dt;
            train_seconds += dt;
            losses.add(lv, exy, eq, b, train_seconds, &mut loss_points);
            progress.advance(1);
            if max_seconds.is_some_and(|m| train_seconds >= m) && bi + 1 < batches.len() {
                stopped_early = true;
                break;
            }
        }
        let done = losses.n as f64 / batches_per_epoch as f64;
        if !stopped_early {
            epoch += 1;
            epoch_seconds.push(train_seconds - epoch_start);
        }
        let t = Instant::now();
        let e = score(&head)?;
        train_seconds += t.elapsed().as_secs_f64();
        let at = if stopped_early {
            f64::from(epoch) + done
        } else {
            f64::from(epoch)
        };
        let point = losses.point(at, train_seconds, config.batch, &seen_errors(&e), &e, set);
        progress.note(&format!("pose epoch {at:.2}: {}", point_line(&point)));
        curve.push(point);
        last_errors = Some(e);
    }
    let train_fig: Vec<SampleRef> = {
        let stride = all_train.len().div_ceil(TRAIN_FIGURE_SAMPLES).max(1);
        all_train.iter().copied().step_by(stride).collect()
    };
    let (valid, tuned) = if config.fine_tune_epochs == 0 {
        (head.valid(), None)
    } else {
        // End to end: the extractor (a trainable copy of the segmentation net's) and the
        // head together on the crops, decoded once.
        let t = Instant::now();
        let mut need = train.clone();
        need.extend_from_slice(&val);
        need.extend_from_slice(&train_fig);
        need.extend_from_slice(&held);
        let crops = CropStore::load(set, &need, &prepared.input, prepared.background, progress)?;
        let crop_seconds = t.elapsed().as_secs_f64();
        train_seconds += crop_seconds;
        let mut seg = ids_from_paths(SegNet::new(&prepared.seg_config, &device));
        load_weights_bytes(
            &mut seg,
            weights_bytes(&prepared.seg)?,
            Path::new("<the segmentation net's weights>"),
        )?;
        let mut whole = ids_from_paths(TunedPose { seg, head });
        let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
        let side = prepared.input.width as usize;
        let total = config.fine_tune_epochs;
        let (mut tune_steps, mut tune_samples, mut tune_step_seconds) = (0u64, 0u64, 0f64);
        let mut tune_epoch_seconds = Vec::new();
        for te in 0..total {
            let mut order = train.clone();
            order.shuffle(&mut Pcg64Mcg::seed_from_u64(
                config.seed ^ 0x7e57 ^ (u64::from(te) << 32),
            ));
            let batches: Vec<&[SampleRef]> = order.chunks_exact(config.batch).collect();
            progress.stage(
                &format!("pose fine-tuning epoch {}", te + 1),
                batches.len() as u64,
            );
            let epoch_start = train_seconds;
            let mut losses = EpochLoss::default();
            for (bi, batch) in batches.iter().enumerate() {
                let t = Instant::now();
                let b = batch.len();
                let x = Tensor::<4>::from_data(
                    TensorData::new(crops.batch(batch)?, [b, 3, side, side]),
                    &device,
                );
                let pred = whole.forward(x, prepared.level);
                let (loss, lv, exy, eq) =
                    batch_loss(pred, batch, set, config, s_px, steps, &device)?;
                let grads = GradientsParams::from_grads(loss.backward(), &whole);
                let lr = learning_rate(
                    config.fine_tune_learning_rate,
                    tune_steps,
                    (f64::from(te) + bi as f64 / batches.len() as f64) / f64::from(total),
                );
                whole = optim.step(lr, whole, grads);
                let dt = t.elapsed().as_secs_f64();
                steps += 1;
                tune_steps += 1;
                tune_samples += b as u64;
                tune_step_seconds += dt;
                train_seconds += dt;
                losses.add(lv, exy, eq, b, train_seconds, &mut loss_points);
                progress.advance(1);
            }
            epoch += 1;
            tune_epoch_seconds.push(train_seconds - epoch_start);
            let t = Instant::now();
            let e = evaluate(
                Predictor::Whole(&whole.valid(), &crops),
                prepared,
                &val,
                config,
                &infer,
            )?;
            train_seconds += t.elapsed().as_secs_f64();
            let point = losses.point(
                f64::from(epoch),
                train_seconds,
                config.batch,
                &seen_errors(&e),
                &e,
                set,
            );
            progress.note(&format!(
                "pose fine-tuning epoch {}: {}",
                te + 1,
                point_line(&point)
            ));
            curve.push(point);
            last_errors = Some(e);
        }
        let whole = whole.valid();
        fine_tune = Some(FineTuneFigures {
            epochs: total,
            epoch_seconds: tune_epoch_seconds.iter().sum::<f64>()
                / tune_epoch_seconds.len().max(1) as f64,
            samples_per_s: if tune_step_seconds > 0.0 {
                tune_samples as f64 / tune_step_seconds
            } else {
                0.0
            },
            crop_seconds,
            learning_rate: config.fine_tune_learning_rate,
        });
        (whole.head.clone(), Some((whole, crops)))
    };
    let predictor = match &tuned {
        Some((whole, crops)) => Predictor::Whole(whole, crops),
        None => Predictor::Head(&valid),
    };
    let errors = match last_errors {
        Some(e) => e,
        None => evaluate(predictor, prepared, &val, config, &infer)?,
    };
    let (per, _) = per_class(&errors, &set.classes, class_figures);
    let seen = seen_errors(&errors);
    let overall = class_figures(&seen.iter().collect::<Vec<_>>());
    let train_errors = evaluate(predictor, prepared, &train_fig, config, &infer)?;
    let (train_per_class, train_overall) = per_class(&train_errors, &set.classes, figures);
    let seen_views = if held.is_empty() {
        None
    } else {
        let e = evaluate(predictor, prepared, &held, config, &infer)?;
        let (per_class, overall) = per_class(&e, &set.classes, class_figures);
        Some(SeenViews {
            per_view: config.seen_view_samples,
            per_class,
            overall,
        })
    };
    let spec = PoseSpec {
        blocks: config.blocks,
        xy: config.xy,
        upright: prepared.upright,
        background: prepared.background,
        objects: set.objects.clone(),
    };
    let epochs_done = curve.last().map_or(0.0, |p| p.epoch);
    let report = PoseReport {
        per_class: per,
        overall,
        seen_views,
        train_per_class,
        train_overall,
        epoch_seconds: if epoch_seconds.is_empty() {
            0.0
        } else {
            epoch_seconds.iter().sum::<f64>() / epoch_seconds.len() as f64
        },
        epochs: epochs_done,
        steps,
        train_seconds,
        samples_per_s: if step_seconds > 0.0 {
            samples_seen as f64 / step_seconds
        } else {
            0.0
        },
        train_samples_per_epoch: batches_per_epoch * config.batch,
        feature_seconds: if prepared.cache.built {
            prepared.cache.manifest.seconds
        } else {
            0.0
        },
        feature_cache_reused: !prepared.cache.built,
        new_classes,
        copied_blocks,
        fine_tune,
        parameters: valid.num_params(),
        export: PoseExportCheck {
            max_abs_diff: f32::NAN,
            crops: 0,
        },
        config: config.clone(),
        net: PoseNetFile {
            head: head_config,
            feature_level: prepared.level,
            input: prepared.input.clone(),
            spec,
            seg_weights_sha256: prepared.seg_sha.clone(),
            tuned_features: None,
            sim_from_model: sim_truth(&prepared.set.root)?,
        },
        curve,
        loss: loss_points,
    };
    Ok(Trained {
        report,
        head: valid,
        features: tuned.map(|(whole, _)| whole.seg),
        errors,
    })
}

/// Exports the trained head with the segmentation features, checks tract against burn on
/// validation crops and writes the files of the module docs (the report last).
pub fn write_outputs(
    out: &Path,
    prepared: &Prepared,
    head: &PoseHead,
    features: Option<&SegNet>,
    mut report: PoseReport,
) -> Result<PoseReport> {
    // A head trained on a fine-tuned extractor's features (this run's, or `--from`'s) is
    // exported and kept with that extractor.
    let carried = features
        .is_none()
        .then_some(prepared.tuned.as_ref())
        .flatten();
    let features = features.or(carried.map(|_| &prepared.seg));
    let net = PoseNet {
        seg: features.unwrap_or(&prepared.seg),
        head,
        level: prepared.level,
    };
    let tuned_path = out.join(TUNED_FEATURES_FILE);
    report.net.tuned_features = None;
    if let Some((tuned, bytes)) = carried {
        // `--from`'s file as it is (its sha256 then still names it).
        write_atomic(&tuned_path, bytes)?;
        report.net.tuned_features = Some(TunedFeatures {
            file: TUNED_FEATURES_FILE.to_string(),
            ..tuned.clone()
        });
    } else if let Some(seg) = features {
        let bytes = weights_bytes(seg)?;
        write_atomic(&tuned_path, &bytes)?;
        report.net.tuned_features = Some(TunedFeatures {
            file: TUNED_FEATURES_FILE.to_string(),
            sha256: sha256_hex(&bytes),
            epochs: report.config.fine_tune_epochs
                + prepared.tuned.as_ref().map_or(0, |(t, _)| t.epochs),
        });
    } else if tuned_path.is_file() {
        // Left by an earlier fine-tuned run: this net does not read it.
        std::fs::remove_file(&tuned_path)
            .map_err(|e| TrainError::file("remove", &tuned_path, e))?;
    }
    let model = net.export(&prepared.seg_config, &prepared.input, &report.net.spec)?;
    let bytes = encode(&model);
    report.export = check_export(&net, &bytes, prepared)?;
    if report.export.max_abs_diff > 1e-3 {
        return Err(TrainError::invalid(
            "export",
            format!(
                "tract and burn differ by {} on the exported pose net (bug)",
                report.export.max_abs_diff
            ),
        ));
    }
    write_atomic(&out.join("pose.onnx"), &bytes)?;
    save_weights(head, &out.join("pose_head.safetensors"))?;
    write_json_atomic(&out.join("pose_net.json"), &report.net)?;
    write_png_atomic(&out.join("pose_curves.png"), &curves_image(&report))?;
    write_json_atomic(&out.join("pose_report.json"), &report)?;
    Ok(report)
}

/// burn's whole pose net (features and head) against tract on the exported bytes, on the first
/// validation crops.
fn check_export(net: &PoseNet, bytes: &[u8], prepared: &Prepared) -> Result<PoseExportCheck> {
    let (_, infer) = devices();
    let side = prepared.input.width as usize;
    let val = prepared.set.samples(Split::Val);
    let mut worst = 0f32;
    let crops = val.len().min(2);
    for sref in val.iter().take(crops) {
        let r = prepared.set.record(*sref);
        let x = super::pose_data::read_sample_crop(
            &prepared.set.scenes[sref.scene].dir,
            r.image_id,
            &prepared.input,
            prepared.set.upright(*sref),
            prepared.background,
        )?;
        let (tract, _) = run_tract(bytes, &[(&x, [1, 3, side, side])])?;
        let t = Tensor::<4>::from_data(TensorData::new(x, [1, 3, side, side]), &infer);
        let burn = values(net.forward(t), "pose")?;
        worst = worst.max(max_abs_diff(&burn, &tract));
    }
    Ok(PoseExportCheck {
        max_abs_diff: worst,
        crops,
    })
}

/// `pose_curves.png`: training loss, validation median pixel and angle errors.
pub fn curves_image(report: &PoseReport) -> image::RgbImage {
    let px: Vec<(f64, f64)> = report
        .curve
        .iter()
        .filter_map(|p| p.val_median_px.map(|v| (p.seconds, v)))
        .collect();
    let deg: Vec<(f64, f64)> = report
        .curve
        .iter()
        .filter_map(|p| p.val_median_deg.map(|v| (p.seconds, v)))
        .collect();
    render(&[
        Panel {
            title: "training loss (per sample)",
            x_label: "training seconds",
            y_range: None,
            series: vec![Series {
                name: "weighted loss",
                colour: [200, 40, 40],
                points: &report.loss,
            }],
        },
        Panel {
            title: "validation median errors (320-px crop scale)",
            x_label: "training seconds",
            y_range: None,
            series: vec![
                Series {
                    name: "centre [px]",
                    colour: [30, 90, 200],
                    points: &px,
                },
                Series {
                    name: "rotation [deg]",
                    colour: [30, 160, 60],
                    points: &deg,
                },
            ],
        },
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn continuous_symmetries_are_sampled_with_their_flip() {
        let s = Symmetry::new(
            Some([0.0, 0.0, 1.0]),
            &[kreisel_models::symmetry::DiscreteGenerator {
                axis: [1.0, 0.0, 0.0],
                order: 2,
            }],
        )
        .unwrap();
        assert_eq!(symmetry_rotations(&s, 10.0).len(), 72);
        assert_eq!(symmetry_rotations(&Symmetry::none(), 10.0).len(), 1);
    }

    /// A dumbbell-like object symmetric about its centre, the frame's origin at its base: the
    /// truth's symmetric twin, located by the centre's pixel, is no error at all.
    #[test]
    fn errors_take_the_symmetry_about_the_located_point() {
        use crate::synth::pose::PoseSampleRecord;
        use kreisel_hal::geometry::{quaternion_wxyz, PoseRecord};
        use kreisel_models::symmetry::DiscreteGenerator;
        let centre = [0.0, 0.0, 0.05];
        let flip = DiscreteGenerator {
            axis: [1.0, 0.0, 0.0],
            order: 2,
        };
        let symmetry = Symmetry::new(Some([0.0, 0.0, 1.0]), &[flip]).unwrap();
        // Two discs of points at z = 0.01 and z = 0.09: symmetric about the centre.
        let points: Vec<Point3<f64>> = (0..24)
            .flat_map(|k| {
                let a = f64::from(k) * std::f64::consts::TAU / 24.0;
                [0.01, 0.09].map(|z| Point3::new(0.03 * a.cos(), 0.03 * a.sin(), z))
            })
            .collect();
        let r = UnitQuaternion::from_euler_angles(0.4, -0.3, 1.2);
        let pose =
            nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(0.02, -0.01, 0.7), r);
        let cam_k = [500.0, 0.0, 160.0, 0.0, 500.0, 160.0, 0.0, 0.0, 1.0];
        let project = |p: Vector3<f64>| {
            [
                xy_to_unit(500.0 * p.x / p.z + 160.0, 320),
                xy_to_unit(500.0 * p.y / p.z + 160.0, 320),
            ]
        };
        let t = pose.translation.vector;
        let record = PoseSampleRecord {
            image_id: 0,
            class_id: 1,
            object: "dumbbell".into(),
            split: Split::Val,
            view: "seq_00_stop_000".into(),
            rotation_index: 0,
            in_plane_deg: 0.0,
            window_px: [0.0, 0.0, 320.0],
            size_px: 320,
            origin_px: [500.0 * t.x / t.z + 160.0, 500.0 * t.y / t.z + 160.0],
            origin_unit: project(t),
            quaternion_wxyz: quaternion_wxyz(&symmetry.canonical(&r)),
            camera_from_object: PoseRecord::from(&pose),
            cam_k,
            occlusion: 0.0,
            occluder_px: None,
            px_count_all: 1,
            px_count_visib: 1,
            bbox_obj: [0, 0, 1, 1],
            bbox_visib: [0, 0, 1, 1],
            background: "photo".into(),
        };
        let at_centre = project(r * Vector3::from(centre) + t);
        assert_eq!(point_unit(&record, centre), at_centre);
        assert_eq!(point_unit(&record, [0.0; 3]), record.origin_unit);
        let rotations = symmetry_rotations(&symmetry, 5.0);
        // The twin turned end over end: the same looks, the origin elsewhere.
        let twin = r * flip.rotation();
        let q = quaternion_wxyz(&twin);
        let e = sample_error(
            &record, at_centre, q, &symmetry, centre, &rotations, &points,
        );
        assert!(e.px < 1e-9 && e.deg < 1e-6, "{e:?}");
        assert!(e.mssd_mm < 1e-6 && e.mspd_px < 1e-6, "{e:?}");
        // Located at the origin's pixel instead, the twin is 10 cm off.
        let e = sample_error(
            &record,
            record.origin_unit,
            q,
            &symmetry,
            centre,
            &rotations,
            &points,
        );
        assert!(e.px > 10.0 && e.mssd_mm > 10.0, "{e:?}");
    }

    #[test]
    fn medians() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(vec![f64::NAN]), None);
    }
}
