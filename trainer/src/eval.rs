//! Scoring the robot's runtime on freshly rendered bin scenes (`kreisel eval`).
//!
//! Each scene comes from `kreisel-sim` ([`render_bin_frame`]: 6–18 of the given objects heaped
//! in the tote, an SR300 view from above with its colour noise and depth model) on seeds no
//! training used, and goes through [`kreisel_runtime::Perception`] exactly as a frame from the
//! robot's camera would: uninformed, and informed with the scene's classes named present. The
//! ground truth only measures.
//!
//! `eval.json` ([`EvalReport`]):
//!
//! | field | meaning |
//! | --- | --- |
//! | `miou` | mean IoU over the classes in the scenes' truth (background included; a class the net only predicted has no IoU: its pixels count against the true classes they cover), full frame resolution, of the runtime's labels: their edges snapped to the depth edges ([`kreisel_runtime::snap`]) and, with ICP, the masks completed from the refined poses ([`kreisel_runtime::complete`]) |
//! | `miou_informed` | the same of a second run told the scene's classes, without poses (so the net's own labels, argmax over the present classes) |
//! | `miou_net`, `per_class_iou_net` | the same of the segmentation net's own labels, before the runtime snapped their edges to the depth ([`kreisel_runtime::snap`]) and completed them from poses |
//! | `per_class_iou`, `per_class_iou_informed` | class name → IoU |
//! | `confusion` | true class name → predicted class name → share of the true class's pixels (uninformed; shares below 0.001 left out) |
//! | `iou_losses`, `iou_losses_net` | class name → where its IoU is lost ([`IouLoss`], of the runtime's labels and of the net's own): shares of the class's union of truth and prediction that are false positives within [`BOUNDARY_BAND_PX`] of its true pixels (`fp_near`: past the object's edge) or farther (`fp_far`: specks, other objects), and false negatives within the band of its predicted pixels (`fn_near`: short of the edge) or farther (`fn_far`: parts and objects missed); with `iou` they sum to 1 |
//! | `per_class` | class name → [`ClassFigures`]: IoU, visible instances, instance recall (a detection of the class with mask IoU ≥ 0.5), and the pose figures |
//! | `overall` | the pose figures over every class |
//! | `groups` | named sets of classes (e.g. `known` / `new`) → their mIoU and pose figures |
//! | `runtime_ms` | mean milliseconds per frame and stage |
//! | `instances` | every matched, posed instance ([`InstanceEval`]): its scene, class, visible pixels, the net's and the refined pose's errors and ICP's fit (which start won, inliers, free space): what the medians are made of |
//!
//! Pose figures are `median_translation_mm`, `median_rotation_deg` (up to symmetry) and
//! `add_s_recall` (ADD for asymmetric objects, ADD-S for symmetric ones, below 10 % of the
//! diameter, on the model points the pose net carries), over the detections matched to a true
//! instance (mask IoU ≥ 0.5) that got a pose: without ICP (the pose net's own pose) and with it
//! (`*_icp`, [`kreisel_runtime::refine`], one run gives both). `posed` counts them; `posed_share`
//! is their share of the matched instances. The runtime's poses are in each object model's frame
//! (the alignment's: `trainer/src/object_model.rs`, whose origin is the turntable's centre, not
//! the object's), the bin scenes' truth in the simulator's object frame (origin at the mesh's
//! bounding-box centre, where its symmetry is defined); `pose_net.json` carries the transform
//! between the two for every class captured on the simulated rig
//! ([`crate::object_model::sim_from_model`]), and the errors are taken in the simulator's frame:
//! translation at the object's centre, rotation up to the simulator's symmetry. A class without
//! that transform has no pose figures. `pose_status` counts how instances were posed or why not
//! (`posed (ICP found no fit)`: ICP was asked for and kept the net's pose).

use crate::error::{Result, TrainError};
use crate::synth::background::{render_bin_frame, BinFrame};
use crate::train::metrics::{Confusion, IouLoss, IouLosses, BOUNDARY_BAND_PX};
use image::RgbImage;
use kreisel_hal::geometry::Pose;
use kreisel_runtime::overlay::{class_colour, overlay};
use kreisel_runtime::perception::pose_of;
pub use kreisel_runtime::perception::InstanceFlags;
pub use kreisel_runtime::refine::{RefineOptions, DEFAULT_HYPOTHESES};
use kreisel_runtime::{Detections, Perception, RunOptions, StageTimes};
use kreisel_sim::objects::SimObject;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Ground-truth instances smaller than this (visible pixels) are not counted for recall.
pub const MIN_VISIBLE_PIXELS: u64 = 400;

/// Pose accuracy of a set of instances.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseFigures {
    /// Matched instances that got a 6D pose (and have a truth to score against).
    pub posed: usize,
    /// Their share of the matched instances.
    pub posed_share: Option<f64>,
    pub median_translation_mm: Option<f64>,
    pub median_rotation_deg: Option<f64>,
    pub add_s_recall: Option<f64>,
    pub median_translation_mm_icp: Option<f64>,
    pub median_rotation_deg_icp: Option<f64>,
    pub add_s_recall_icp: Option<f64>,
}

/// One class's figures.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ClassFigures {
    pub iou: Option<f64>,
    pub iou_informed: Option<f64>,
    /// Ground-truth instances with at least [`MIN_VISIBLE_PIXELS`] visible.
    pub instances: usize,
    /// Share of those found (uninformed): a detection of the class overlapping the instance's
    /// mask with IoU ≥ 0.5.
    pub instance_recall: Option<f64>,
    /// Detections of the class matching no instance (uninformed).
    pub false_detections: usize,
    /// Average precision of the class's detections ranked by their `score` (mask IoU ≥ 0.5,
    /// all-point interpolation: [`average_precision`]), uninformed.
    #[serde(default)]
    pub average_precision: Option<f64>,
    /// With ICP: the same, the detections ranked by `score` × ICP's fit (inlier fraction minus
    /// free-space fraction, [`verified_score`]): geometry checks what the net is sure of.
    #[serde(default)]
    pub average_precision_icp: Option<f64>,
    /// Detections of the class matching no instance among those scoring at least 0.5.
    #[serde(default)]
    pub false_detections_score_half: usize,
    /// Share of the instances found by a detection scoring at least 0.5.
    #[serde(default)]
    pub instance_recall_score_half: Option<f64>,
    #[serde(flatten)]
    pub pose: PoseFigures,
}

/// A named group of classes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupFigures {
    pub classes: Vec<String>,
    pub miou: f64,
    pub miou_informed: f64,
    /// `miou` of the net's own labels, before the depth edges and the poses changed them.
    #[serde(default)]
    pub miou_net: Option<f64>,
    pub instance_recall: Option<f64>,
    #[serde(flatten)]
    pub pose: PoseFigures,
}

/// `eval.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub models: PathBuf,
    pub scenes: usize,
    pub seed: u64,
    pub objects: Vec<String>,
    pub miou: f64,
    pub miou_informed: f64,
    /// `miou` of the segmentation net's own labels (before the depth edges and the poses
    /// changed them).
    #[serde(default)]
    pub miou_net: Option<f64>,
    pub per_class_iou: BTreeMap<String, f64>,
    pub per_class_iou_informed: BTreeMap<String, f64>,
    #[serde(default)]
    pub per_class_iou_net: BTreeMap<String, f64>,
    /// True class → predicted class → share of the true class's pixels (uninformed): what
    /// each class is taken for.
    #[serde(default)]
    pub confusion: BTreeMap<String, BTreeMap<String, f64>>,
    /// Class name → where its IoU is lost (uninformed, the runtime's labels).
    #[serde(default)]
    pub iou_losses: BTreeMap<String, IouLoss>,
    /// The same of the segmentation net's own labels.
    #[serde(default)]
    pub iou_losses_net: BTreeMap<String, IouLoss>,
    pub per_class: BTreeMap<String, ClassFigures>,
    /// Mean of the classes' `average_precision`.
    #[serde(default)]
    pub mean_average_precision: Option<f64>,
    /// Mean of the classes' `average_precision_icp`.
    #[serde(default)]
    pub mean_average_precision_icp: Option<f64>,
    pub overall: PoseFigures,
    pub groups: BTreeMap<String, GroupFigures>,
    /// Why instances were not posed: status → count (uninformed runs).
    pub pose_status: BTreeMap<String, usize>,
    /// Mean per stage over the uninformed runs.
    pub runtime_ms: StageTimes,
    /// The ICP settings the `*_icp` figures were made with (`None`: no ICP run).
    pub refine: Option<RefineOptions>,
    /// Every matched instance that got a pose, in scene order.
    #[serde(default)]
    pub instances: Vec<InstanceEval>,
}

/// One matched, posed instance of `eval.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InstanceEval {
    /// Scene index (0-based, of this run's seed).
    pub scene: usize,
    pub class: String,
    /// The true instance's visible pixels, and the detection's.
    pub visible_pixels: u64,
    pub detected_pixels: u64,
    /// The pose net's own pose.
    pub net: PoseError,
    /// The pose reported (after ICP when it ran; else the net's).
    pub refined: PoseError,
    /// ICP's fit, when it ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refinement: Option<kreisel_runtime::perception::Refinement>,
    /// When ICP ran: the true pose scored on the same observed points as ICP scored its
    /// hypotheses (`[score, inlier fraction, free-space fraction]`,
    /// [`kreisel_runtime::refine::fit`]), as it is and after ICP from it alone (the truth's
    /// own optimum: the object model's frame is known to a few millimetres only). When the
    /// refined truth scores below the refinement's own score (inliers minus free space) while
    /// the refinement is wrong, the score prefers the wrong pose; above it, the search missed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth_fit: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth_refined_fit: Option<[f64; 3]>,
}

/// The errors of one pose against the truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseError {
    pub translation_mm: f64,
    /// Up to the object's symmetry.
    pub rotation_deg: f64,
    /// ADD (asymmetric) or ADD-S (symmetric), millimetres.
    pub add_mm: f64,
    /// `add_mm` below 10 % of the diameter.
    pub add_ok: bool,
}

/// The errors of `estimate` against `truth`, both `camera_from_object` in the simulator's object
/// frame (origin at the mesh's bounding-box centre, where its `symmetry` is defined, so a
/// symmetry rotation leaves the origin in place), `points` the model points in that frame.
pub fn pose_error(
    estimate: &Pose,
    truth: &Pose,
    symmetry: &kreisel_models::symmetry::Symmetry,
    diameter_m: f64,
    points: &[Point3<f64>],
) -> PoseError {
    let translation_mm = (estimate.translation.vector - truth.translation.vector).norm() * 1e3;
    let rotation_deg = symmetry
        .angle_between(&truth.rotation, &estimate.rotation)
        .to_degrees();
    let add_m = if points.is_empty() {
        f64::NAN
    } else if symmetry.is_none() {
        points
            .iter()
            .map(|p| (estimate * p - truth * p).norm())
            .sum::<f64>()
            / points.len() as f64
    } else {
        let moved: Vec<Point3<f64>> = points.iter().map(|p| truth * p).collect();
        let index = kreisel_runtime::kdtree::PointIndex::new(&moved);
        points
            .iter()
            .filter_map(|p| index.nearest(&(estimate * p)).map(|(_, d2)| d2.sqrt()))
            .sum::<f64>()
            / points.len() as f64
    };
    PoseError {
        translation_mm,
        rotation_deg,
        add_mm: add_m * 1e3,
        add_ok: add_m < 0.1 * diameter_m,
    }
}

/// Net and ICP errors of a set of instances.
#[derive(Debug, Clone, Default)]
struct PoseTally {
    matched: usize,
    net: Vec<PoseError>,
    icp: Vec<PoseError>,
}

impl PoseTally {
    fn extend(&mut self, other: &PoseTally) {
        self.matched += other.matched;
        self.net.extend_from_slice(&other.net);
        self.icp.extend_from_slice(&other.icp);
    }

    fn figures(&self, with_icp: bool) -> PoseFigures {
        use crate::train::pose::median;
        let recall = |e: &[PoseError]| {
            (!e.is_empty()).then(|| e.iter().filter(|x| x.add_ok).count() as f64 / e.len() as f64)
        };
        let of = |e: &[PoseError]| {
            (
                median(e.iter().map(|x| x.translation_mm).collect()),
                median(e.iter().map(|x| x.rotation_deg).collect()),
                recall(e),
            )
        };
        let (t, r, a) = of(&self.net);
        let (ti, ri, ai) = if with_icp {
            of(&self.icp)
        } else {
            (None, None, None)
        };
        PoseFigures {
            posed: self.net.len(),
            posed_share: (self.matched > 0).then(|| self.net.len() as f64 / self.matched as f64),
            median_translation_mm: t,
            median_rotation_deg: r,
            add_s_recall: a,
            median_translation_mm_icp: ti,
            median_rotation_deg_icp: ri,
            add_s_recall_icp: ai,
        }
    }
}

/// The mean of the values that are there (`None` for none).
fn mean_of(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Vec<f64> = values.flatten().collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// A detection's score checked by its ICP refinement: `score` × the fit (inlier fraction minus
/// free-space fraction, clamped to [0, 1]); 0 when ICP found no fit; `score` when no ICP ran on
/// it (not posed).
pub fn verified_score(d: &kreisel_runtime::perception::Detection) -> f64 {
    match (&d.refinement, &d.refinement_failure) {
        (Some(r), _) => d.score * (r.inlier_fraction - r.free_space_fraction).clamp(0.0, 1.0),
        (None, Some(_)) => 0.0,
        (None, None) => d.score,
    }
}

/// Average precision of detections `ranked` as `(score, matches an instance)` against
/// `instances` true ones: the area under the precision–recall curve, precision taken as its
/// best at that recall or beyond (PASCAL VOC's all-point interpolation, as BOP and COCO use).
/// `None` without instances.
pub fn average_precision(ranked: &[(f64, bool)], instances: usize) -> Option<f64> {
    if instances == 0 {
        return None;
    }
    let mut order: Vec<&(f64, bool)> = ranked.iter().collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut recall = Vec::with_capacity(order.len());
    let mut precision = Vec::with_capacity(order.len());
    let mut hits = 0usize;
    for (k, &&(_, hit)) in order.iter().enumerate() {
        hits += usize::from(hit);
        recall.push(hits as f64 / instances as f64);
        precision.push(hits as f64 / (k + 1) as f64);
    }
    for k in (0..precision.len().saturating_sub(1)).rev() {
        precision[k] = precision[k].max(precision[k + 1]);
    }
    let mut before = 0.0;
    let mut ap = 0.0;
    for (r, p) in recall.into_iter().zip(precision) {
        ap += (r - before) * p;
        before = r;
    }
    Some(ap)
}

/// Matches detections to ground-truth instances by mask IoU ≥ 0.5 (same class); adds per
/// class (found, instances, false detections) to `tally` and returns the matched
/// `(detection, instance)` index pairs.
fn match_instances(
    bin: &BinFrame,
    detections: &Detections,
    map: &[u32],
    tally: &mut BTreeMap<u8, (usize, usize, usize)>,
) -> Vec<(usize, usize)> {
    let mut pairs = Vec::new();
    let mut overlap: BTreeMap<(u32, u32), u64> = BTreeMap::new();
    let mut det_pixels = vec![0u64; detections.instances.len()];
    for (&d, &t) in map.iter().zip(&bin.instance_map) {
        if d > 0 {
            det_pixels[d as usize - 1] += 1;
            if t > 0 {
                *overlap.entry((d, t)).or_insert(0) += 1;
            }
        }
    }
    let mut det_used = vec![false; detections.instances.len()];
    for (ti, truth) in bin.instances.iter().enumerate() {
        if truth.class_id == 0 || truth.visible_pixels < MIN_VISIBLE_PIXELS {
            continue;
        }
        let entry = tally.entry(truth.class_id).or_insert((0, 0, 0));
        entry.1 += 1;
        let hit = detections.instances.iter().enumerate().find(|(di, d)| {
            let inter = overlap
                .get(&(*di as u32 + 1, ti as u32 + 1))
                .copied()
                .unwrap_or(0);
            let union = det_pixels[*di] + truth.visible_pixels - inter;
            d.class_id == truth.class_id && union > 0 && inter * 2 >= union
        });
        if let Some((di, _)) = hit {
            entry.0 += 1;
            det_used[di] = true;
            pairs.push((di, ti));
        }
    }
    for (d, used) in detections.instances.iter().zip(det_used) {
        if !used {
            tally.entry(d.class_id).or_insert((0, 0, 0)).2 += 1;
        }
    }
    pairs
}

/// One row of the examples picture: the runtime's overlay beside the true labels.
fn example_row(bin: &BinFrame, overlay: &RgbImage) -> RgbImage {
    let (w, h) = overlay.dimensions();
    let mut row = RgbImage::new(2 * w, h);
    image::imageops::replace(&mut row, overlay, 0, 0);
    let truth = RgbImage::from_fn(w, h, |x, y| {
        let p = bin.frame.colour.get_pixel(x, y).0;
        let l = bin.labels.get_pixel(x, y).0[0];
        if l == 0 {
            image::Rgb(p.map(|v| v / 2))
        } else {
            let c = class_colour(l);
            image::Rgb(std::array::from_fn(|k| {
                ((u16::from(p[k]) + u16::from(c[k])) / 2) as u8
            }))
        }
    });
    image::imageops::replace(&mut row, &truth, i64::from(w), 0);
    kreisel_hal::draw::label(&mut row, 4, 4, "RUNTIME", [255; 3], [0; 3], 2);
    kreisel_hal::draw::label(&mut row, i64::from(w) + 4, 4, "TRUTH", [255; 3], [0; 3], 2);
    row
}

/// What [`evaluate`] renders and keeps.
#[derive(Debug, Clone, Default)]
pub struct EvalOptions {
    /// Number of bin scenes.
    pub scenes: usize,
    /// Their stream (one no training used).
    pub seed: u64,
    /// Named sets of classes reported apart.
    pub groups: Vec<(String, Vec<String>)>,
    /// The first this many scenes are drawn (the runtime's overlay beside the truth).
    pub examples: usize,
    /// The first `.1` scenes are written under `.0` as inputs of `kreisel-perceive image`
    /// ([`save_scene`]).
    pub save_frames: Option<(PathBuf, usize)>,
    /// ICP settings for the `*_icp` figures (`None`: the net's poses only).
    pub refine: Option<RefineOptions>,
    /// [`RunOptions::depth_jump_m`] (`None`: the runtime's default).
    pub depth_jump_m: Option<f64>,
    /// [`RunOptions::fragment_pixels`] (`None`: the runtime's default).
    pub fragment_pixels: Option<u64>,
    /// [`RunOptions::edge_band_px`] (`None`: the runtime's default).
    pub edge_band_px: Option<u32>,
    /// [`RunOptions::bilinear_labels`].
    pub bilinear_labels: bool,
}

/// Per class name: `sim_from_model` from the nets' `pose_net.json` (empty without one).
pub fn read_sim_truth(models: &Path) -> Result<BTreeMap<String, Pose>> {
    let path = models.join("pose_net.json");
    if !path.is_file() {
        return Ok(BTreeMap::new());
    }
    let file: crate::train::pose::PoseNetFile = kreisel_hal::fsutil::read_json(&path)?;
    file.sim_from_model
        .iter()
        .map(|(name, r)| {
            Ok((
                name.clone(),
                r.to_pose(&format!("sim_from_model.{name}"))
                    .map_err(|e| TrainError::bad_file(&path, e.to_string()))?,
            ))
        })
        .collect()
}

/// Writes a rendered scene as `kreisel-perceive image` reads it: `DIR/rgb.png`,
/// `DIR/depth.png`, `DIR/camera.json`, and its truth apart in `DIR/truth_labels.png`.
pub fn save_scene(bin: &BinFrame, dir: &Path) -> Result<()> {
    use kreisel_hal::fsutil::{write_json_atomic, write_png_atomic};
    std::fs::create_dir_all(dir).map_err(|e| TrainError::file("create", dir, e))?;
    let k = bin.frame.intrinsics;
    write_png_atomic(&dir.join("rgb.png"), &bin.frame.colour)?;
    write_png_atomic(&dir.join("depth.png"), &bin.frame.depth)?;
    write_png_atomic(&dir.join("truth_labels.png"), &bin.labels)?;
    write_json_atomic(
        &dir.join("camera.json"),
        &kreisel_runtime::input::CameraFile {
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            width: k.width,
            height: k.height,
            depth_scale_m: bin.frame.depth_scale_m,
        },
    )?;
    Ok(())
}

/// Renders `options.scenes` bin scenes holding `objects` and scores the nets of `models` on
/// them; returns the report and the examples picture; `progress` hears each scene done.
pub fn evaluate(
    models: &Path,
    objects: &[SimObject],
    options: &EvalOptions,
    progress: &mut dyn FnMut(usize, &Detections),
) -> Result<(EvalReport, Option<RgbImage>)> {
    let (scenes, seed, groups, examples) = (
        options.scenes,
        options.seed,
        &options.groups,
        options.examples,
    );
    let mut perception = Perception::load(models)?;
    let classes = perception.classes().to_vec();
    if objects.is_empty() {
        return Err(TrainError::invalid(
            "objects",
            "no objects to put in the bins",
        ));
    }
    let mut class_of = Vec::with_capacity(objects.len());
    for o in objects {
        let id = classes.iter().position(|c| c == &o.name).filter(|&i| i > 0);
        match id {
            Some(i) => class_of.push(i as u8),
            None => {
                return Err(TrainError::invalid(
                    "objects",
                    format!(
                        "`{}` is not a class of `{}` (its classes: {})",
                        o.name,
                        models.join(kreisel_runtime::perception::SEG_FILE).display(),
                        classes[1..].join(", ")
                    ),
                ))
            }
        }
    }
    for (name, members) in groups {
        if let Some(m) = members.iter().find(|m| !classes.contains(m)) {
            return Err(TrainError::invalid(
                format!("groups.{name}"),
                format!("`{m}` is not a class of the nets"),
            ));
        }
    }
    let sim_truth = read_sim_truth(models)?;
    // Per class name: the object's diameter, and the pose net's model points moved into the
    // simulator's object frame.
    let mut pose_objects: BTreeMap<String, (f64, Vec<Point3<f64>>)> = BTreeMap::new();
    if let Some(p) = perception.pose_net() {
        for o in &p.spec().objects {
            if let Some(sim_from_model) = sim_truth.get(&o.name) {
                let pts = o
                    .model_points
                    .points_m()
                    .map(|q| sim_from_model * Point3::from(q))
                    .collect();
                pose_objects.insert(o.name.clone(), (o.diameter_m, pts));
            }
        }
    }
    let mut pose_tally: BTreeMap<u8, PoseTally> = BTreeMap::new();
    let mut instance_evals = Vec::new();
    // Per class name: its model points indexed as the runtime's ICP indexes them.
    let fit_models: BTreeMap<String, kreisel_runtime::refine::ModelIndex> = perception
        .pose_net()
        .map(|p| {
            p.spec()
                .objects
                .iter()
                .filter_map(|o| {
                    kreisel_runtime::refine::ModelIndex::new(&o.model_points, o.diameter_m)
                        .map(|m| (o.name.clone(), m))
                })
                .collect()
        })
        .unwrap_or_default();
    let mut observed = kreisel_runtime::refine::Observed::default();
    let n = classes.len();
    let mut uninformed = Confusion::new(n);
    let mut informed = Confusion::new(n);
    let mut net_only = Confusion::new(n);
    let mut losses = IouLosses::new(n, BOUNDARY_BAND_PX);
    let mut losses_net = IouLosses::new(n, BOUNDARY_BAND_PX);
    let mut tally: BTreeMap<u8, (usize, usize, usize)> = BTreeMap::new();
    // Per class: every detection's (score, matches an instance), for the average precision.
    let mut ranked: BTreeMap<u8, Vec<(f64, bool)>> = BTreeMap::new();
    let mut ranked_icp: BTreeMap<u8, Vec<(f64, bool)>> = BTreeMap::new();
    let mut pose_status: BTreeMap<String, usize> = BTreeMap::new();
    let mut times = Vec::with_capacity(scenes);
    let mut rows: Vec<RgbImage> = Vec::new();
    for i in 0..scenes {
        let bin = render_bin_frame(objects, &class_of, seed, i as u64);
        if let Some((dir, n)) = &options.save_frames {
            if i < *n {
                save_scene(&bin, &dir.join(format!("scene_{i:03}")))?;
            }
        }
        let run_options = RunOptions {
            refine: options.refine,
            depth_jump_m: options.depth_jump_m,
            fragment_pixels: options.fragment_pixels,
            edge_band_px: options.edge_band_px,
            bilinear_labels: options.bilinear_labels,
            ..RunOptions::default()
        };
        let d = perception.run(&bin.frame, &run_options)?;
        let labels = perception
            .labels()
            .ok_or_else(|| TrainError::invalid("eval", "the runtime gave no labels"))?;
        let width = bin.labels.width() as usize;
        uninformed.add(labels.as_raw(), bin.labels.as_raw());
        losses.add(labels.as_raw(), bin.labels.as_raw(), width);
        let net_labels = perception
            .net_labels()
            .ok_or_else(|| TrainError::invalid("eval", "the runtime gave no labels"))?;
        net_only.add(net_labels.as_raw(), bin.labels.as_raw());
        losses_net.add(net_labels.as_raw(), bin.labels.as_raw(), width);
        if let Some((dir, n)) = &options.save_frames {
            if i < *n {
                let dir = dir.join(format!("scene_{i:03}"));
                kreisel_hal::fsutil::write_png_atomic(&dir.join("labels.png"), labels)?;
                kreisel_hal::fsutil::write_png_atomic(&dir.join("net_labels.png"), net_labels)?;
            }
        }
        if i < examples {
            rows.push(example_row(
                &bin,
                &overlay(
                    &bin.frame.colour,
                    perception.instance_map(),
                    &d,
                    Some(&bin.frame.intrinsics),
                ),
            ));
        }
        let pairs = match_instances(&bin, &d, perception.instance_map(), &mut tally);
        for (di, det) in d.instances.iter().enumerate() {
            let hit = pairs.iter().any(|&(k, _)| k == di);
            ranked
                .entry(det.class_id)
                .or_default()
                .push((det.score, hit));
            ranked_icp
                .entry(det.class_id)
                .or_default()
                .push((verified_score(det), hit));
        }
        for (di, ti) in pairs {
            let det = &d.instances[di];
            let truth = &bin.instances[ti];
            let (Some(sim_from_model), Some((diameter, points))) =
                (sim_truth.get(&det.class), pose_objects.get(&det.class))
            else {
                continue;
            };
            let symmetry = &objects[truth.object].symmetry;
            let entry = pose_tally.entry(det.class_id).or_default();
            entry.matched += 1;
            let Some(m) = det.camera_from_object else {
                continue;
            };
            // The runtime's poses are the model frame's: into the simulator's.
            let model_from_sim = sim_from_model.inverse();
            let net = det
                .refinement
                .as_ref()
                .map(|r| r.net_camera_from_object)
                .unwrap_or(m);
            let truth_pixels = truth.visible_pixels;
            let truth = &truth.camera_from_object;
            let score = |m: &[[f64; 4]; 4]| {
                pose_error(
                    &(pose_of(m) * model_from_sim),
                    truth,
                    symmetry,
                    *diameter,
                    points,
                )
            };
            let (net, refined) = (score(&net), score(&m));
            entry.net.push(net);
            entry.icp.push(refined);
            let (truth_fit, truth_refined_fit) = match (&options.refine, fit_models.get(&det.class))
            {
                (Some(refine), Some(model)) if det.refinement.is_some() => {
                    let view = kreisel_runtime::refine::DepthView {
                        depth: &bin.frame.depth,
                        scale_m: bin.frame.depth_scale_m,
                        intrinsics: &bin.frame.intrinsics,
                    };
                    kreisel_runtime::refine::observed_points(
                        &view,
                        Some(&bin.frame.colour),
                        perception.instance_map(),
                        di as u32 + 1,
                        det.bbox,
                        det.pixels,
                        refine.max_points,
                        &mut observed,
                    );
                    let truth_pose = *truth * sim_from_model;
                    let (s, inliers, free) =
                        kreisel_runtime::refine::fit(model, &observed, &view, &truth_pose);
                    let alone = RefineOptions {
                        hypotheses: 0,
                        ..*refine
                    };
                    let refined_truth = kreisel_runtime::refine::refine(
                        model,
                        &observed,
                        &view,
                        &truth_pose,
                        &alone,
                    )
                    .ok()
                    // ICP's fit of its result is `fit` there, already computed.
                    .map(|r| {
                        let (i, f) = (r.inlier_fraction, r.free_space_fraction);
                        [i - f, i, f]
                    });
                    (Some([s, inliers, free]), refined_truth)
                }
                _ => (None, None),
            };
            instance_evals.push(InstanceEval {
                scene: i,
                class: det.class.clone(),
                visible_pixels: truth_pixels,
                detected_pixels: det.pixels,
                net,
                refined,
                refinement: det.refinement.clone(),
                truth_fit,
                truth_refined_fit,
            });
        }
        for inst in &d.instances {
            let name = match inst.refinement_failure {
                Some(_) => format!("{} (ICP found no fit)", inst.pose_status.name()),
                None => inst.pose_status.name().to_string(),
            };
            *pose_status.entry(name).or_insert(0) += 1;
        }
        times.push(d.times);
        let mut present: Vec<u8> = bin
            .instances
            .iter()
            .filter(|t| t.class_id > 0 && t.visible_pixels > 0)
            .map(|t| t.class_id)
            .collect();
        present.sort_unstable();
        present.dedup();
        let options = RunOptions {
            present: Some(present),
            depth_jump_m: options.depth_jump_m,
            fragment_pixels: options.fragment_pixels,
            edge_band_px: options.edge_band_px,
            bilinear_labels: options.bilinear_labels,
            ..RunOptions::default()
        };
        perception.run(&bin.frame, &options)?;
        let labels = perception
            .labels()
            .ok_or_else(|| TrainError::invalid("eval", "the runtime gave no labels"))?;
        informed.add(labels.as_raw(), bin.labels.as_raw());
        progress(i, &d);
    }
    let with_icp = options.refine.is_some();
    let per = |c: &Confusion| by_class(&classes, |i| c.iou(i));
    let per_loss = |l: &IouLosses| by_class(&classes, |i| l.loss(i));
    let recall = |found: usize, total: usize| (total > 0).then(|| found as f64 / total as f64);
    let mut per_class = BTreeMap::new();
    for (id, name) in classes.iter().enumerate().skip(1) {
        let (found, total, false_det) = tally.get(&(id as u8)).copied().unwrap_or((0, 0, 0));
        let iou = uninformed.iou(id);
        if iou.is_none() && total == 0 {
            continue;
        }
        let dets = ranked
            .get(&(id as u8))
            .map(Vec::as_slice)
            .unwrap_or_default();
        let confident = || dets.iter().filter(|(score, _)| *score >= 0.5);
        per_class.insert(
            name.clone(),
            ClassFigures {
                iou,
                iou_informed: informed.iou(id),
                instances: total,
                instance_recall: recall(found, total),
                false_detections: false_det,
                average_precision: average_precision(dets, total),
                average_precision_icp: ranked_icp
                    .get(&(id as u8))
                    .filter(|_| with_icp)
                    .and_then(|v| average_precision(v, total)),
                false_detections_score_half: confident().filter(|(_, hit)| !hit).count(),
                instance_recall_score_half: recall(
                    confident().filter(|(_, hit)| *hit).count(),
                    total,
                ),
                pose: pose_tally
                    .get(&(id as u8))
                    .map(|t| t.figures(with_icp))
                    .unwrap_or_default(),
            },
        );
    }
    let group_miou =
        |c: &Confusion, ids: &[usize]| mean_of(ids.iter().map(|&i| c.iou(i))).unwrap_or(0.0);
    let mut out_groups = BTreeMap::new();
    for (name, members) in groups {
        let ids: Vec<usize> = members
            .iter()
            .filter_map(|m| classes.iter().position(|c| c == m))
            .collect();
        let (found, total) = ids.iter().fold((0, 0), |(f, t), &i| {
            let (a, b, _) = tally.get(&(i as u8)).copied().unwrap_or((0, 0, 0));
            (f + a, t + b)
        });
        let mut group_poses = PoseTally::default();
        for &i in &ids {
            if let Some(t) = pose_tally.get(&(i as u8)) {
                group_poses.extend(t);
            }
        }
        out_groups.insert(
            name.clone(),
            GroupFigures {
                classes: members.clone(),
                miou: group_miou(&uninformed, &ids),
                miou_informed: group_miou(&informed, &ids),
                miou_net: Some(group_miou(&net_only, &ids)),
                instance_recall: recall(found, total),
                pose: group_poses.figures(with_icp),
            },
        );
    }
    let mut all_poses = PoseTally::default();
    for t in pose_tally.values() {
        all_poses.extend(t);
    }
    let sheet = (!rows.is_empty()).then(|| {
        let (w, h) = rows[0].dimensions();
        let mut sheet = RgbImage::new(w, h * rows.len() as u32);
        for (k, r) in rows.iter().enumerate() {
            image::imageops::replace(&mut sheet, r, 0, i64::from(h) * k as i64);
        }
        sheet
    });
    let report = EvalReport {
        models: models.to_path_buf(),
        scenes,
        seed,
        objects: objects.iter().map(|o| o.name.clone()).collect(),
        miou: uninformed.miou(),
        miou_informed: informed.miou(),
        miou_net: Some(net_only.miou()),
        per_class_iou: per(&uninformed),
        per_class_iou_informed: per(&informed),
        per_class_iou_net: per(&net_only),
        confusion: classes
            .iter()
            .enumerate()
            .filter_map(|(t, name)| {
                let shares = uninformed.taken_for(t)?;
                let row = classes
                    .iter()
                    .zip(shares)
                    .filter(|(_, v)| *v >= 0.001)
                    .map(|(p, v)| (p.clone(), v))
                    .collect();
                Some((name.clone(), row))
            })
            .collect(),
        iou_losses: per_loss(&losses),
        iou_losses_net: per_loss(&losses_net),
        mean_average_precision: mean_of(per_class.values().map(|c| c.average_precision)),
        mean_average_precision_icp: mean_of(per_class.values().map(|c| c.average_precision_icp)),
        per_class,
        overall: all_poses.figures(with_icp),
        groups: out_groups,
        pose_status,
        runtime_ms: StageTimes::mean(&times),
        refine: options.refine,
        instances: instance_evals,
    };
    Ok((report, sheet))
}

/// Class name → `figure(class id)`, for the classes that have one.
fn by_class<T>(classes: &[String], figure: impl Fn(usize) -> Option<T>) -> BTreeMap<String, T> {
    classes
        .iter()
        .enumerate()
        .filter_map(|(i, name)| figure(i).map(|v| (name.clone(), v)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::{average_precision, verified_score};

    #[test]
    fn icp_checks_the_score_and_a_failed_fit_zeroes_it() {
        let mut d: kreisel_runtime::perception::Detection =
            serde_json::from_value(serde_json::json!({
                "class": "box", "class_id": 1, "pixels": 100, "box": [0, 0, 9, 9],
                "centroid_px": [5.0, 5.0], "touches_border": false, "depth_m": 0.6,
                "depth_coverage": 1.0, "position_m": null, "pose_status": "posed",
                "pose_reason": "", "score": 0.8
            }))
            .unwrap();
        assert_eq!(verified_score(&d), 0.8, "no ICP ran: the net's score");
        d.refinement_failure = Some("no fit".into());
        assert_eq!(verified_score(&d), 0.0);
        d.refinement = Some(kreisel_runtime::perception::Refinement {
            net_camera_from_object: [[0.0; 4]; 4],
            rms_mm: 1.0,
            inlier_fraction: 0.9,
            free_space_fraction: 0.4,
            hypothesis: 0,
            points: 100,
        });
        assert!((verified_score(&d) - 0.4).abs() < 1e-12);
    }

    #[test]
    fn average_precision_is_the_area_under_the_interpolated_curve() {
        // Hit, miss, hit of 3 instances: recall 1/3, 1/3, 2/3; precision 1, 1/2, 2/3, whose
        // envelope is 1, 2/3, 2/3: AP = 1/3 · 1 + 1/3 · 2/3.
        let ap = average_precision(&[(0.7, true), (0.9, true), (0.8, false)], 3).unwrap();
        assert!((ap - 5.0 / 9.0).abs() < 1e-12, "{ap}");
        // Every hit ranked first and all found: 1.
        let first = [(0.9, true), (0.8, true), (0.2, false)];
        assert_eq!(average_precision(&first, 2), Some(1.0));
        // A miss ranked first: precision 1/2 at recall 1/2, 2/3 at 1, whose envelope is 2/3.
        let last = [(0.1, true), (0.2, true), (0.9, false)];
        let ap = average_precision(&last, 2).unwrap();
        assert!((ap - 2.0 / 3.0).abs() < 1e-12, "{ap}");
        assert_eq!(average_precision(&[], 4), Some(0.0));
        assert_eq!(average_precision(&[(0.5, false)], 0), None);
    }
}
