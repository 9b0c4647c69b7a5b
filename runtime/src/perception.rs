//! The pipeline of one RGB-D frame (thesis figure 6.1): resize + normalise → segmentation
//! logits (tract) → argmax, uninformed or informed → labels at the frame's size (their class
//! boundaries guided by the frame's colour unless [`RunOptions::bilinear_labels`] asks otherwise) →
//! connected
//! components per class, cut at depth edges, into instances ([`crate::instances`]: a heap of
//! one class is one component of the label map) → observed depth over each → the pose stage.
//!
//! Every buffer is allocated when the first frame of a size arrives and reused for the next
//! frames (tract allocates its own intermediate tensors inside a run).
//!
//! The pose stage needs the pose network (`pose.onnx`, the pose trainer's file, [`crate::pose`]);
//! without it every instance says so in its `pose_status`, and still carries its observed depth
//! and the 3D point of its centroid. With it, each instance asked for (all by default) is
//! cropped and posed; the crops of a frame are shared between two tract states on two threads
//! (tract runs one plan on one core), the calling thread running the first share itself (tract
//! keeps its scratch buffers per thread: a thread started for the frame starts them cold). An
//! instance that cannot be posed says why.
//!
//! The work around the nets uses the second core too: the frame's scaling into the input
//! tensor and its labelling at the frame's size each run as two bands of rows on two threads
//! (`resample`, `labels`). tract's own thread pool (`multithread-mm`) was measured and left
//! off: on these small convolutions its per-operator dispatch kept 1.15 cores busy and the
//! segmentation no faster (BENCHMARKS.md, "Runtime").

use crate::complete::{complete_masks, Masks, Splats};
use crate::error::{Result, RuntimeError};
use crate::instances::{median_depths, Component, Components, DepthCut, DepthRule};
use crate::labels::{argmax, softmax, Upsampler};
use crate::net::{SegNet, SegSession};
use crate::pose::{crop_window, depth_near, pose_matrix, CropRefusal, PoseNet, PoseSession};
use crate::refine::{
    observed_points, refine, DepthView, ModelIndex, NoFit, Observed, RefineOptions, Refined,
};
use crate::resample::Resampler;
use crate::snap::{EdgeSnap, DEFAULT_EDGE_BAND_PX};
use image::GrayImage;
use kreisel_hal::frame::RgbdFrame;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// The segmentation file's name in a nets folder.
pub const SEG_FILE: &str = "seg.onnx";
/// The pose file's name in a nets folder.
pub const POSE_FILE: &str = "pose.onnx";

/// What the caller tells the pipeline about a frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunOptions {
    /// Informed segmentation: the class ids known to be in the scene (the background always
    /// is). `None`: every class competes.
    pub present: Option<Vec<u8>>,
    /// Components smaller than this are not instances (default [`DEFAULT_MIN_PIXELS`]).
    pub min_pixels: Option<u64>,
    /// Neighbouring pixels of one class whose depths differ by more than this many metres
    /// belong to different instances ([`crate::instances`]; default [`DEFAULT_DEPTH_JUMP_M`],
    /// infinite: the label map's components as they are).
    pub depth_jump_m: Option<f64>,
    /// Parts of that cut under this many pixels join the part beside them (default
    /// [`DEFAULT_FRAGMENT_PIXELS`]).
    pub fragment_pixels: Option<u64>,
    /// Object pixels within this many pixels of a label edge are checked against the depth
    /// edges ([`crate::snap`], with the depth jump above; default
    /// [`crate::snap::DEFAULT_EDGE_BAND_PX`], 0: the net's labels as they are).
    pub edge_band_px: Option<u32>,
    /// The masks' class boundaries from the bilinear logits alone. By default they follow
    /// the frame's colour ([`crate::labels::Upsampler::run_guided`]) while the instances are
    /// still parted, posed and refined on the bilinear labels
    /// ([`crate::instances::Components::adopt`]): on the nets measured (BENCHMARKS.md
    /// "Runtime") mIoU 0.010–0.015 higher with the mean average precision level; the guided
    /// labels alone would part thin and dark objects into more instances.
    pub bilinear_labels: bool,
    /// Class ids to pose (`None`: every class the pose net knows).
    pub pose_classes: Option<Vec<u8>>,
    /// Pose at most this many instances, the largest first (`None`: all).
    pub max_poses: Option<usize>,
    /// Refine each pose by ICP against the observed depth ([`crate::refine`]; `None`: the
    /// net's poses as they are).
    pub refine: Option<RefineOptions>,
}

/// Pose threads per pipeline.
pub const POSE_WORKERS: usize = 2;

/// Components below this many frame pixels are noise, not objects (an object 0.7 m from the
/// SR300 covering 12 × 12 pixels is under 2 cm across).
pub const DEFAULT_MIN_PIXELS: u64 = 150;

/// A depth step between neighbouring pixels beyond which one class's pixels are two instances:
/// more than a steep surface's step between pixels of the SR300 (about 7 mm at 0.7 m and 80°
/// from the view axis), less than the thickness of the objects it is meant to part.
pub const DEFAULT_DEPTH_JUMP_M: f64 = 0.02;

/// The command lines' flags for how instances are parted (`kreisel-perceive`, `kreisel eval`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct InstanceFlags {
    /// Neighbouring pixels of one class whose depths differ by more than this many
    /// millimetres are two instances (default 20).
    #[arg(long, conflicts_with = "no_depth_cut")]
    pub depth_jump_mm: Option<f64>,
    /// Instances are the label map's components as they are, not cut at depth edges.
    #[arg(long)]
    pub no_depth_cut: bool,
    /// Parts of a depth cut under this many pixels join the part beside them (default 1000).
    #[arg(long)]
    pub fragment_pixels: Option<u64>,
    /// Object pixels within this many pixels of a label edge are checked against the depth
    /// edges (default 20; 0: the net's labels as they are; off with `--no-depth-cut`).
    #[arg(long)]
    pub edge_band_px: Option<u32>,
    /// The masks' class boundaries from the bilinear logits alone, not following the frame's
    /// colour (the default: a joint bilateral upsampling of the logits).
    #[arg(long)]
    pub bilinear_labels: bool,
}

impl InstanceFlags {
    /// [`RunOptions::depth_jump_m`]; an error naming the flag for a value that is no distance.
    pub fn depth_jump_m(&self) -> std::result::Result<Option<f64>, String> {
        if self.no_depth_cut {
            return Ok(Some(f64::INFINITY));
        }
        match self.depth_jump_mm {
            Some(v) if !(v.is_finite() && v >= 0.0) => Err(format!(
                "--depth-jump-mm {v}: not a distance in millimetres"
            )),
            v => Ok(v.map(|v| v / 1e3)),
        }
    }
}

/// Parts of a depth cut smaller than this are pieces of the object beside them
/// ([`crate::instances::DepthCut::fragment_pixels`]).
pub const DEFAULT_FRAGMENT_PIXELS: u64 = 1000;

/// Why an instance has, or has no, pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseStatus {
    /// `camera_from_object` is given.
    Posed,
    /// No pose network was loaded (the nets folder has no `pose.onnx`).
    NoPoseNet,
    /// Not asked for (`pose_classes`, `max_poses`).
    NotRequested,
    /// No valid depth over the instance: its scale, and so its crop, is unknown.
    NoDepth,
    /// The frame's intrinsics are unusable.
    NoIntrinsics,
    /// The crop would be under `pose::MIN_CROP_PX` pixels.
    CropTooSmall,
    /// The crop would be many frames wide (a depth far too small for the object).
    CropTooLarge,
    /// The net's output was not finite.
    NoPoseOutput,
}

impl PoseStatus {
    /// The value in `detections.json` (`posed`, `no_pose_net`, …).
    pub fn name(self) -> &'static str {
        match self {
            PoseStatus::Posed => "posed",
            PoseStatus::NoPoseNet => "no_pose_net",
            PoseStatus::NotRequested => "not_requested",
            PoseStatus::NoDepth => "no_depth",
            PoseStatus::NoIntrinsics => "no_intrinsics",
            PoseStatus::CropTooSmall => "crop_too_small",
            PoseStatus::CropTooLarge => "crop_too_large",
            PoseStatus::NoPoseOutput => "no_pose_output",
        }
    }

    /// The reason in words.
    pub fn reason(self) -> &'static str {
        match self {
            PoseStatus::Posed => {
                "posed by the pose net; depth of the visible surface at the origin's pixel"
            }
            PoseStatus::NoPoseNet => "no pose network loaded (no pose.onnx beside seg.onnx)",
            PoseStatus::NotRequested => "not asked for (pose classes or the most poses per frame)",
            PoseStatus::NoDepth => "no valid depth over the instance: its crop scale is unknown",
            PoseStatus::NoIntrinsics => "the frame's intrinsics are unusable",
            PoseStatus::CropTooSmall => "the object is too far or too small to crop",
            PoseStatus::CropTooLarge => {
                "the crop would be far larger than the frame (depth too small for the object)"
            }
            PoseStatus::NoPoseOutput => "the pose net gave no finite pose",
        }
    }
}

/// One detected object instance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Class name.
    pub class: String,
    pub class_id: u8,
    /// Frame pixels labelled with it.
    pub pixels: u64,
    /// `[x_min, y_min, x_max, y_max]`, inclusive pixel coordinates in the frame.
    #[serde(rename = "box")]
    pub bbox: [u32; 4],
    /// Mean pixel position, `(x, y)`.
    pub centroid_px: [f64; 2],
    /// It touches the frame border, so it may be cut off.
    pub touches_border: bool,
    /// Median observed depth over its pixels, metres (`None`: no valid reading).
    pub depth_m: Option<f64>,
    /// Share of its pixels with a valid depth reading.
    pub depth_coverage: f64,
    /// Confidence in [0, 1]: the mean over its pixels of the segmentation net's softmax
    /// probability for its class (informed: over the present classes). Spilt bands, specks
    /// and the net's guesses on the bin floor score low; a robot picks the highest first.
    #[serde(default)]
    pub score: f64,
    /// The centroid's ray at the median depth, camera frame, metres.
    pub position_m: Option<[f64; 3]>,
    pub pose_status: PoseStatus,
    /// `pose_status` in words.
    pub pose_reason: String,
    /// The full 6D pose when posed: 4 × 4 row-major, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera_from_object: Option<[[f64; 4]; 4]>,
    /// When posed: the pixel in the frame the pose net located: its class's `point_m`
    /// (`kreisel.pose`; the model's centre, the object origin for nets written before it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub origin_px: Option<[f64; 2]>,
    /// When posed: the crop `[x0, y0, side]` in frame pixels.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub crop_px: Option<[f64; 3]>,
    /// The object is symmetric: the rotation is one of its equivalent ones.
    #[serde(default)]
    pub up_to_symmetry: bool,
    /// When posed and the pose file carries model points: the object's centre (the model
    /// points' bounding-box centre) in the camera frame, metres. The model frame's origin
    /// (`camera_from_object`'s translation) is where the capture rig's turntable centre was,
    /// not necessarily inside the object.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub centre_m: Option<[f64; 3]>,
    /// When the pose was refined by ICP: the fit and the net's pose before it
    /// (`camera_from_object` is then the refined one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refinement: Option<Refinement>,
    /// When ICP was asked for but found no fit: why, in words. `camera_from_object` is then
    /// the pose net's alone (centimetres and tens of degrees off on the zoo's nets): an
    /// instance that is often not the object it is labelled (a shadow, the bin's floor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refinement_failure: Option<String>,
    /// Other instances joined into this one because ICP put them on the same object
    /// ([`SAME_OBJECT_FRACTION`]); its pixels, box and depth are then those of all of them.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub joined_parts: u32,
    /// Pixels the net called background that the refined pose's model covers where the
    /// observed depth agrees or is missing, added to this instance ([`crate::complete`];
    /// counted in `pixels`).
    #[serde(default, skip_serializing_if = "is_zero_u64")]
    pub completed_pixels: u64,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

fn is_zero_u64(n: &u64) -> bool {
    *n == 0
}

/// How ICP changed a pose ([`crate::refine`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Refinement {
    /// The pose net's `camera_from_object` before refinement, 4 × 4 row-major, metres.
    pub net_camera_from_object: [[f64; 4]; 4],
    /// RMS point-to-plane distance of the inlier points, millimetres.
    pub rms_mm: f64,
    /// Share of the observed points within 5 mm of the model's surface.
    pub inlier_fraction: f64,
    /// Share of the model's camera-facing points in front of the observed surface.
    pub free_space_fraction: f64,
    /// The winning start: 0 the net's pose, 1 its rotation re-placed, 2… spread rotations.
    pub hypothesis: usize,
    /// Observed points used.
    pub points: usize,
}

/// Milliseconds spent per stage on one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// Scaling and normalising the colour frame into the input tensor.
    pub resize_ms: f64,
    /// tract on the segmentation net.
    pub segmentation_ms: f64,
    /// Argmax and labels at the frame's size.
    pub labels_ms: f64,
    /// Label edges snapped to the depth ([`crate::snap`]), connected components and depth per
    /// instance.
    pub instances_ms: f64,
    /// The pose network and the 6D poses.
    pub pose_ms: f64,
    /// ICP refinement of the poses (0 when not asked for).
    #[serde(default)]
    pub refine_ms: f64,
    /// Masks moved onto the colour-guided labels (unless [`RunOptions::bilinear_labels`]) and
    /// completed from the refined poses (0 when neither ran).
    #[serde(default)]
    pub complete_ms: f64,
    pub total_ms: f64,
}

impl StageTimes {
    /// The mean of each stage over `all` (zeros for none).
    pub fn mean(all: &[StageTimes]) -> StageTimes {
        let n = all.len().max(1) as f64;
        let mut m = StageTimes::default();
        for t in all {
            m.resize_ms += t.resize_ms / n;
            m.segmentation_ms += t.segmentation_ms / n;
            m.labels_ms += t.labels_ms / n;
            m.instances_ms += t.instances_ms / n;
            m.pose_ms += t.pose_ms / n;
            m.refine_ms += t.refine_ms / n;
            m.complete_ms += t.complete_ms / n;
            m.total_ms += t.total_ms / n;
        }
        m
    }
}

/// What one frame gave.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detections {
    pub width: u32,
    pub height: u32,
    /// The segmentation net's classes, index = class id.
    pub classes: Vec<String>,
    /// The classes the caller said are present (informed segmentation), if any.
    pub present: Option<Vec<String>>,
    pub instances: Vec<Detection>,
    /// Frame pixels whose label came from interpolated logits (class boundaries).
    pub boundary_pixels: usize,
    /// Frame pixels whose label the depth edges changed ([`crate::snap`]).
    #[serde(default)]
    pub snapped_pixels: u64,
    /// Problems with the frame that did not stop it (no depth, intrinsics of another size).
    pub warnings: Vec<String>,
    pub times: StageTimes,
}

/// Buffers for one frame size.
#[derive(Debug)]
struct FrameBuffers {
    resampler: Resampler,
    upsampler: Upsampler,
    labels: GrayImage,
    /// The net's labels before [`crate::complete`] changed `labels` (only then filled).
    net_labels: GrayImage,
    /// The colour-guided labels, unless [`RunOptions::bilinear_labels`] asks otherwise
    /// (`labels` then holds the bilinear ones until the instances are parted).
    guided: GrayImage,
}

/// The robot's perception: the nets and every buffer a frame needs.
#[derive(Debug)]
pub struct Perception {
    seg: SegNet,
    session: SegSession,
    net_labels: Vec<u8>,
    best: Vec<f32>,
    /// Softmax per class and net pixel of the last frame ([`softmax`]).
    probs: Vec<f32>,
    softmax_scratch: Vec<f32>,
    score_sums: Vec<(f64, u64)>,
    allowed: Vec<bool>,
    frame: Option<FrameBuffers>,
    components: Components,
    depth_scratch: Vec<Vec<f64>>,
    pose: Vec<PoseSession>,
    /// Per class (index = id − 1): the pose net's model points, indexed for ICP.
    models: Vec<Option<ModelIndex>>,
    splats: Splats,
    snap: EdgeSnap,
    /// The last frame's labels were changed after the net (edges snapped to the depth, masks
    /// completed from poses): `net_labels` holds the net's.
    labels_changed: bool,
}

impl Perception {
    /// Loads the nets of `dir`: `seg.onnx` (required) and `pose.onnx` (when there).
    pub fn load(dir: &Path) -> Result<Self> {
        let seg_path = dir.join(SEG_FILE);
        if !seg_path.is_file() {
            return Err(RuntimeError::bad_file(
                dir,
                format!("no {SEG_FILE}: not a nets folder of `kreisel train seg`"),
            ));
        }
        let perception = Self::new(SegNet::load(&seg_path)?)?;
        let pose_path = dir.join(POSE_FILE);
        if pose_path.is_file() {
            return perception.with_pose(PoseNet::load(&pose_path)?);
        }
        Ok(perception)
    }

    /// Adds the pose net; its classes must be the segmentation net's.
    pub fn with_pose(mut self, pose: PoseNet) -> Result<Self> {
        if pose.metadata().classes != self.seg.classes() {
            return Err(kreisel_models::onnx::MetadataError {
                file: pose.path().display().to_string(),
                key: kreisel_models::onnx::KEY_CLASSES.into(),
                reason: format!(
                    "{:?}, but `{}` has {:?}: the two files must agree",
                    &pose.metadata().classes[1..],
                    self.seg.path().display(),
                    &self.seg.classes()[1..]
                ),
            }
            .into());
        }
        self.models = pose
            .spec()
            .objects
            .iter()
            .map(|o| ModelIndex::new(&o.model_points, o.diameter_m))
            .collect();
        self.pose = (0..POSE_WORKERS)
            .map(|_| pose.session())
            .collect::<Result<_>>()?;
        Ok(self)
    }

    /// The pose net, when loaded.
    pub fn pose_net(&self) -> Option<&PoseNet> {
        self.pose.first().map(PoseSession::net)
    }

    /// Perception with the segmentation net `seg`.
    pub fn new(seg: SegNet) -> Result<Self> {
        let session = seg.session()?;
        let (lw, lh) = seg.logits_size();
        let n = (lw * lh) as usize;
        let classes = seg.classes().len();
        Ok(Perception {
            seg,
            session,
            net_labels: vec![0; n],
            best: vec![0.0; n],
            probs: vec![0.0; n * classes],
            softmax_scratch: Vec::with_capacity(2 * n),
            score_sums: Vec::new(),
            allowed: vec![false; classes],
            frame: None,
            components: Components::default(),
            depth_scratch: Vec::new(),
            pose: Vec::new(),
            models: Vec::new(),
            splats: Splats::default(),
            snap: EdgeSnap::default(),
            labels_changed: false,
        })
    }

    /// The segmentation net.
    pub fn seg(&self) -> &SegNet {
        &self.seg
    }

    /// Class names, index = id.
    pub fn classes(&self) -> &[String] {
        self.seg.classes()
    }

    /// The ids of the named classes; the error names the first unknown one and lists the
    /// known ones.
    pub fn class_ids<S: AsRef<str>>(&self, names: &[S]) -> Result<Vec<u8>> {
        names
            .iter()
            .map(|n| {
                let n = n.as_ref();
                self.classes()
                    .iter()
                    .position(|c| c == n)
                    .filter(|&i| i > 0)
                    .map(|i| i as u8)
                    .ok_or_else(|| {
                        RuntimeError::invalid(
                            "present",
                            format!(
                                "`{n}` is not a class of `{}` (its classes: {})",
                                self.seg.path().display(),
                                self.classes()[1..].join(", ")
                            ),
                        )
                    })
            })
            .collect()
    }

    /// The labels of the last frame (class id per pixel, the frame's size), with their edges
    /// snapped to the depth ([`crate::snap`]) and the masks completed from the refined poses
    /// when that was asked for ([`crate::complete`]).
    pub fn labels(&self) -> Option<&GrayImage> {
        self.frame.as_ref().map(|f| &f.labels)
    }

    /// The segmentation net's own labels of the last frame, before the depth and the poses
    /// changed them (the same as [`Self::labels`] when nothing did).
    pub fn net_labels(&self) -> Option<&GrayImage> {
        self.frame.as_ref().map(|f| {
            if self.labels_changed {
                &f.net_labels
            } else {
                &f.labels
            }
        })
    }

    /// The last frame's instance map: per pixel the index + 1 of its instance in
    /// [`Detections::instances`] (0: none).
    pub fn instance_map(&self) -> &[u32] {
        self.components.map()
    }

    /// Runs the pipeline on `frame`.
    pub fn run(&mut self, frame: &RgbdFrame, options: &RunOptions) -> Result<Detections> {
        let start = Instant::now();
        self.labels_changed = false;
        let (fw, fh) = frame.colour.dimensions();
        if fw == 0 || fh == 0 {
            return Err(RuntimeError::invalid(
                "frame.colour",
                format!("the colour image is {fw}×{fh}: empty"),
            ));
        }
        let meta = self.seg.metadata();
        let (nw, nh) = (meta.input.width, meta.input.height);
        let mut warnings = Vec::new();
        let aspect = |w: u32, h: u32| f64::from(w) / f64::from(h);
        if (aspect(fw, fh) / aspect(nw, nh) - 1.0).abs() > 0.02 {
            warnings.push(format!(
                "the frame is {fw}×{fh} but the net's input is {nw}×{nh}: the image is \
                 stretched to fit"
            ));
        }
        let present = match &options.present {
            None => None,
            Some(ids) => {
                self.allowed.iter_mut().for_each(|a| *a = false);
                self.allowed[0] = true;
                for &id in ids {
                    match self.allowed.get_mut(usize::from(id)) {
                        Some(a) => *a = true,
                        None => {
                            return Err(RuntimeError::invalid(
                                "present",
                                format!(
                                    "class id {id}: the net has {} classes",
                                    meta.classes.len()
                                ),
                            ))
                        }
                    }
                }
                Some(
                    ids.iter()
                        .map(|&i| meta.classes[usize::from(i)].clone())
                        .collect::<Vec<_>>(),
                )
            }
        };
        if self
            .frame
            .as_ref()
            .is_none_or(|f| f.resampler.source_size() != (fw, fh))
        {
            self.frame = Some(FrameBuffers {
                resampler: Resampler::new((fw, fh), (nw, nh)),
                upsampler: Upsampler::new(self.seg.logits_size(), (fw, fh)),
                labels: GrayImage::new(fw, fh),
                net_labels: GrayImage::new(fw, fh),
                guided: GrayImage::new(fw, fh),
            });
        }
        let Some(buffers) = self.frame.as_mut() else {
            return Err(RuntimeError::invalid("frame", "no buffers"));
        };
        let mut times = StageTimes::default();
        let t = Instant::now();
        let ok = self
            .session
            .fill_input(|input| buffers.resampler.run(&frame.colour, &meta.input, input))?;
        if !ok {
            return Err(RuntimeError::invalid(
                "frame.colour",
                format!("{fw}×{fh} does not fit the resampler"),
            ));
        }
        times.resize_ms = ms(t);
        let t = Instant::now();
        let classes = meta.classes.len();
        let allowed = present.as_ref().map(|_| self.allowed.as_slice());
        let (net_labels, best) = (&mut self.net_labels, &mut self.best);
        let (probs, softmax_scratch) = (&mut self.probs, &mut self.softmax_scratch);
        let mut seg_ms = 0.0;
        let boundary = self.session.run(|logits| {
            seg_ms = ms(t);
            argmax(logits, classes, allowed, net_labels, best);
            softmax(logits, classes, allowed, probs, softmax_scratch);
            if options.bilinear_labels {
                buffers
                    .upsampler
                    .run(logits, net_labels, &mut buffers.labels)
            } else {
                buffers.upsampler.run_both(
                    logits,
                    net_labels,
                    frame.colour.as_raw(),
                    &mut buffers.labels,
                    &mut buffers.guided,
                )
            }
        })?;
        times.segmentation_ms = seg_ms;
        times.labels_ms = ms(t) - seg_ms;
        let t = Instant::now();
        let min_pixels = options.min_pixels.unwrap_or(DEFAULT_MIN_PIXELS);
        let rule = DepthRule::new(frame.depth_scale_m);
        if rule.is_none() {
            warnings.push(format!(
                "depth_scale_m {} is not a positive scale: no depth used",
                frame.depth_scale_m
            ));
        }
        let depth_fits = frame.depth.dimensions() == (fw, fh);
        if !depth_fits {
            warnings.push(format!(
                "the depth image is {}×{}, the colour image {fw}×{fh}: no depth used",
                frame.depth.width(),
                frame.depth.height()
            ));
        }
        let jump_m = options.depth_jump_m.unwrap_or(DEFAULT_DEPTH_JUMP_M);
        if jump_m.is_nan() || jump_m < 0.0 {
            warnings.push(format!(
                "depth_jump_m {jump_m} is not a distance: instances are not cut at depth edges"
            ));
        }
        let cut = rule
            .filter(|_| depth_fits && jump_m.is_finite() && jump_m >= 0.0)
            .map(|rule| DepthCut {
                raw: frame.depth.as_raw(),
                rule,
                jump_m,
                fragment_pixels: options.fragment_pixels.unwrap_or(DEFAULT_FRAGMENT_PIXELS),
            });
        let band = options.edge_band_px.unwrap_or(DEFAULT_EDGE_BAND_PX);
        let mut snapped_pixels = 0;
        let guided = !options.bilinear_labels;
        if guided {
            // The net's own labels are the guided ones; the bilinear ones only part instances.
            buffers.net_labels.clone_from(&buffers.guided);
            self.labels_changed = true;
        }
        if let Some(cut) = cut.as_ref().filter(|_| band > 0) {
            if !guided {
                buffers.net_labels.clone_from(&buffers.labels);
                self.labels_changed = true;
            }
            snapped_pixels = self.snap.run(
                &mut buffers.labels,
                fw as usize,
                cut.raw,
                cut.rule,
                cut.jump_m,
                band,
            );
            if guided {
                // The depth edge that took a pixel off a bilinear mask takes it off the
                // guided one (measured as good as snapping the guided labels on their own,
                // at a fraction of the cost: BENCHMARKS.md "Runtime").
                self.snap.repeat_on(&mut buffers.guided);
            }
        }
        let found = self
            .components
            .find(buffers.labels.as_raw(), fw, fh, min_pixels, cut);
        let depths = median_depths(
            self.components.map(),
            found.len(),
            &frame.depth,
            rule.filter(|_| depth_fits),
            &mut self.depth_scratch,
        );
        let intrinsics = usable_intrinsics(frame, &mut warnings);
        let mut instances: Vec<Detection> = found
            .iter()
            .zip(depths)
            .map(|(c, (depth_m, coverage))| {
                detection(c, &meta.classes, depth_m, coverage, &intrinsics)
            })
            .collect();
        let class_of: Vec<u8> = found.iter().map(|c| c.class_id).collect();
        let scores = buffers.upsampler.instance_scores(
            self.components.map(),
            &self.probs,
            &class_of,
            &mut self.score_sums,
        );
        for (d, score) in instances.iter_mut().zip(scores) {
            d.score = score;
        }
        times.instances_ms = ms(t);
        let t = Instant::now();
        if !self.pose.is_empty() {
            let depth = rule.filter(|_| depth_fits).map(|_| frame.depth_scale_m);
            pose_stage(
                &mut self.pose,
                &mut instances,
                frame,
                self.components.map(),
                depth,
                &intrinsics,
                options,
            )?;
        }
        times.pose_ms = ms(t);
        let t = Instant::now();
        let mut join_with = None;
        if let (Some(refine), Some(k), Some(rule)) = (
            options.refine.as_ref(),
            intrinsics.as_ref(),
            rule.filter(|_| depth_fits),
        ) {
            let view = DepthView {
                depth: &frame.depth,
                scale_m: rule.scale_m,
                intrinsics: k,
            };
            refine_stage(
                &self.models,
                &mut instances,
                &frame.colour,
                &view,
                self.components.map(),
                refine,
                &mut warnings,
            );
            join_with = refine.join_same_object.then_some(rule);
        }
        for d in instances.iter_mut() {
            let model = self.models.get(usize::from(d.class_id).wrapping_sub(1));
            if let (Some(m), Some(Some(model))) = (d.camera_from_object, model) {
                let c = pose_of(&m) * model.centre();
                d.centre_m = Some([c.x, c.y, c.z]);
            }
        }
        if let Some(rule) = join_with {
            join_same_objects(
                &self.models,
                &mut instances,
                &mut self.components,
                (&frame.depth, rule),
                &intrinsics,
                &mut self.depth_scratch,
            );
        }
        times.refine_ms = ms(t);
        let t = Instant::now();
        if guided {
            // The instances were parted, posed and refined on the bilinear labels; their masks
            // now take the guided labels' edges: the guided edges without the guided labels'
            // splits of thin and dark parts, and the pose net's crops as it was trained on.
            // An instance left with fewer than `min_pixels` is no instance any more.
            let class_of: Vec<u8> = instances.iter().map(|d| d.class_id).collect();
            let moved = self
                .components
                .adopt(buffers.guided.as_raw(), fw, fh, &class_of);
            let moved = if moved.len() == instances.len() {
                moved
            } else {
                Vec::new()
            };
            let mut new_id = vec![0u32; moved.len()];
            let mut kept = 0;
            for ((d, c), id) in instances.iter_mut().zip(&moved).zip(new_id.iter_mut()) {
                if c.pixels >= min_pixels.max(1) {
                    kept += 1;
                    *id = kept;
                    d.pixels = c.pixels;
                    d.bbox = c.bbox;
                    d.centroid_px = c.centroid_px;
                    d.touches_border = c.touches_border;
                }
            }
            if !moved.is_empty() && kept as usize != instances.len() {
                self.components.renumber(&new_id);
                let mut ids = new_id.iter();
                instances.retain(|_| ids.next().is_some_and(|&id| id > 0));
            }
            buffers.labels.clone_from(&buffers.guided);
        }
        if let (Some(refine), Some(k), Some(rule)) = (
            options.refine.as_ref(),
            intrinsics.as_ref(),
            rule.filter(|_| depth_fits),
        ) {
            if refine.complete_masks {
                if !self.labels_changed {
                    buffers.net_labels.clone_from(&buffers.labels);
                    self.labels_changed = true;
                }
                let view = DepthView {
                    depth: &frame.depth,
                    scale_m: rule.scale_m,
                    intrinsics: k,
                };
                let (upsampler, probs) = (&buffers.upsampler, &self.probs);
                let probability =
                    |c: u8, x: u32, y: u32| upsampler.probability(probs, c, x as usize, y as usize);
                complete_masks(
                    &self.models,
                    &mut instances,
                    Masks {
                        labels: &mut buffers.labels,
                        map: self.components.map_mut(),
                        probability: &probability,
                    },
                    &view,
                    &mut self.splats,
                );
            }
        }
        times.complete_ms = ms(t);
        times.total_ms = ms(start);
        Ok(Detections {
            width: fw,
            height: fh,
            classes: meta.classes.clone(),
            present,
            instances,
            boundary_pixels: boundary,
            snapped_pixels,
            warnings,
            times,
        })
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The frame's intrinsics scaled to its colour image, or `None` (with a warning) when they
/// cannot be used.
fn usable_intrinsics(
    frame: &RgbdFrame,
    warnings: &mut Vec<String>,
) -> Option<kreisel_hal::geometry::Intrinsics> {
    let k = frame.intrinsics;
    if let Err(e) = k.validate() {
        warnings.push(format!("{e}: no 3D positions"));
        return None;
    }
    let (fw, fh) = frame.colour.dimensions();
    if (k.width, k.height) != (fw, fh) {
        warnings.push(format!(
            "intrinsics are for {}×{}, the frame is {fw}×{fh}: scaled to the frame",
            k.width, k.height
        ));
        return Some(k.scaled_to(fw, fh));
    }
    Some(k)
}

/// The camera-frame point on `pixel`'s ray at depth `depth_m` (`None` without either, or
/// when not finite).
fn ray_point(
    pixel: [f64; 2],
    depth_m: Option<f64>,
    intrinsics: &Option<kreisel_hal::geometry::Intrinsics>,
) -> Option<[f64; 3]> {
    let (z, k) = (depth_m?, intrinsics.as_ref()?);
    let p = k.backproject(pixel[0], pixel[1], z);
    let v = [p.x, p.y, p.z];
    v.iter().all(|v| v.is_finite()).then_some(v)
}

fn detection(
    c: &Component,
    classes: &[String],
    depth_m: Option<f64>,
    coverage: f64,
    intrinsics: &Option<kreisel_hal::geometry::Intrinsics>,
) -> Detection {
    let position_m = ray_point(c.centroid_px, depth_m, intrinsics);
    let status = PoseStatus::NoPoseNet;
    Detection {
        class: classes
            .get(usize::from(c.class_id))
            .cloned()
            .unwrap_or_else(|| format!("class_{}", c.class_id)),
        class_id: c.class_id,
        pixels: c.pixels,
        bbox: c.bbox,
        centroid_px: c.centroid_px,
        touches_border: c.touches_border,
        depth_m,
        depth_coverage: coverage,
        score: 0.0,
        position_m,
        pose_status: status,
        pose_reason: status.reason().to_string(),
        camera_from_object: None,
        origin_px: None,
        crop_px: None,
        up_to_symmetry: false,
        centre_m: None,
        refinement: None,
        refinement_failure: None,
        joined_parts: 0,
        completed_pixels: 0,
    }
}

/// 4 × 4 row-major of a pose.
pub fn matrix_of(p: &kreisel_hal::geometry::Pose) -> [[f64; 4]; 4] {
    let m = p.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// The pose of a 4 × 4 row-major matrix (its rotation part re-orthonormalised).
pub fn pose_of(m: &[[f64; 4]; 4]) -> kreisel_hal::geometry::Pose {
    let r = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    let rotation = nalgebra::UnitQuaternion::from_matrix(&r);
    nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(m[0][3], m[1][3], m[2][3]),
        rotation,
    )
}

/// ICP over the posed instances, split between [`POSE_WORKERS`] threads.
fn refine_stage(
    models: &[Option<ModelIndex>],
    instances: &mut [Detection],
    colour: &image::RgbImage,
    view: &DepthView,
    map: &[u32],
    options: &RefineOptions,
    warnings: &mut Vec<String>,
) {
    let mut jobs = Vec::new();
    let mut missing = Vec::new();
    for (i, d) in instances.iter().enumerate() {
        let Some(m) = d.camera_from_object else {
            continue;
        };
        match models.get(usize::from(d.class_id).wrapping_sub(1)) {
            Some(Some(model)) => jobs.push((i, model, m)),
            _ => missing.push(d.class.clone()),
        }
    }
    missing.sort();
    missing.dedup();
    if !missing.is_empty() {
        warnings.push(format!(
            "pose.onnx carries no model points for {}: their poses are not refined",
            missing.join(", ")
        ));
    }
    let workers = POSE_WORKERS.min(jobs.len()).max(1);
    let results: Vec<Vec<(usize, Result<Refined, NoFit>)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let mine: Vec<_> = jobs
                    .iter()
                    .skip(w)
                    .step_by(workers)
                    .map(|&(i, model, m)| (i, model, m, instances[i].bbox, instances[i].pixels))
                    .collect();
                scope.spawn(move || {
                    let mut points = Observed::default();
                    mine.into_iter()
                        .map(|(i, model, m, bbox, pixels)| {
                            observed_points(
                                view,
                                Some(colour),
                                map,
                                i as u32 + 1,
                                bbox,
                                pixels,
                                options.max_points,
                                &mut points,
                            );
                            (i, refine(model, &points, view, &pose_of(&m), options))
                        })
                        .collect()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_default())
            .collect()
    });
    for (i, r) in results.into_iter().flatten() {
        let d = &mut instances[i];
        let Some(net) = d.camera_from_object else {
            continue;
        };
        match r {
            Ok(r) => {
                d.camera_from_object = Some(matrix_of(&r.camera_from_object));
                d.refinement = Some(Refinement {
                    net_camera_from_object: net,
                    rms_mm: r.rms_mm,
                    inlier_fraction: r.inlier_fraction,
                    free_space_fraction: r.free_space_fraction,
                    hypothesis: r.hypothesis,
                    points: r.points,
                });
                d.pose_reason = REFINED_REASON.to_string();
            }
            Err(why) => {
                let why = why.to_string();
                d.pose_reason = format!("{}; ICP found no fit: {why}", d.pose_reason);
                d.refinement_failure = Some(why);
            }
        }
    }
}

/// `pose_reason` of a pose ICP refined.
pub const REFINED_REASON: &str =
    "posed by the pose net and refined by ICP against the observed depth";

/// Instances of one class whose refined poses put the object's centre closer than this share
/// of its diameter are one object (two objects that close would interpenetrate): the depth cut
/// parts a dumbbell's disc from its bar, and ICP on either part finds the same dumbbell.
pub const SAME_OBJECT_FRACTION: f64 = 0.2;

/// Joins refined instances of one class that ICP put on the same object
/// ([`SAME_OBJECT_FRACTION`], measured between their `centre_m`): the one explaining most observed points (pixels × inlier
/// fraction) keeps its pose and takes the others' pixels; the instance map is renumbered and
/// the joined instances' depth and position are taken again over all their pixels.
fn join_same_objects(
    models: &[Option<ModelIndex>],
    instances: &mut Vec<Detection>,
    components: &mut Components,
    (depth, rule): (&kreisel_hal::frame::DepthImage, DepthRule),
    intrinsics: &Option<kreisel_hal::geometry::Intrinsics>,
    scratch: &mut Vec<Vec<f64>>,
) {
    let n = instances.len();
    // (support, centre, diameter) of each refined instance with a model (`centre_m` is set).
    let placed: Vec<Option<(f64, nalgebra::Point3<f64>, f64)>> = instances
        .iter()
        .map(|d| {
            let r = d.refinement.as_ref()?;
            let c = d.centre_m?;
            let model = models
                .get(usize::from(d.class_id).wrapping_sub(1))?
                .as_ref()?;
            let support = d.pixels as f64 * r.inlier_fraction;
            Some((support, c.into(), model.diameter_m()))
        })
        .collect();
    let mut order: Vec<usize> = (0..n).filter(|&i| placed[i].is_some()).collect();
    order.sort_by(|&a, &b| {
        let (sa, sb) = (
            placed[a].map_or(0.0, |p| p.0),
            placed[b].map_or(0.0, |p| p.0),
        );
        sb.total_cmp(&sa).then(a.cmp(&b))
    });
    let mut into: Vec<usize> = (0..n).collect();
    let mut kept: Vec<usize> = Vec::new();
    for &i in &order {
        let Some((_, c, diameter)) = placed[i] else {
            continue;
        };
        let same = kept.iter().copied().find(|&k| {
            instances[k].class_id == instances[i].class_id
                && placed[k]
                    .is_some_and(|(_, ck, _)| (ck - c).norm() < SAME_OBJECT_FRACTION * diameter)
        });
        match same {
            Some(k) => into[i] = k,
            None => kept.push(i),
        }
    }
    if (0..n).all(|i| into[i] == i) {
        return;
    }
    for i in 0..n {
        let k = into[i];
        if k == i {
            continue;
        }
        let part = instances[i].clone();
        let d = &mut instances[k];
        let total = (d.pixels + part.pixels) as f64;
        d.score = (d.score * d.pixels as f64 + part.score * part.pixels as f64) / total;
        for a in 0..2 {
            d.centroid_px[a] = (d.centroid_px[a] * d.pixels as f64
                + part.centroid_px[a] * part.pixels as f64)
                / total;
        }
        d.pixels += part.pixels;
        d.bbox = [
            d.bbox[0].min(part.bbox[0]),
            d.bbox[1].min(part.bbox[1]),
            d.bbox[2].max(part.bbox[2]),
            d.bbox[3].max(part.bbox[3]),
        ];
        d.touches_border |= part.touches_border;
        d.joined_parts += 1 + part.joined_parts;
    }
    let mut new_id = vec![0u32; n];
    let mut next = 0;
    for i in 0..n {
        if into[i] == i {
            next += 1;
            new_id[i] = next;
        }
    }
    for i in 0..n {
        new_id[i] = new_id[into[i]];
    }
    components.renumber(&new_id);
    let mut i = 0;
    instances.retain(|_| {
        i += 1;
        into[i - 1] == i - 1
    });
    let depths = median_depths(
        components.map(),
        instances.len(),
        depth,
        Some(rule),
        scratch,
    );
    for (d, (depth_m, coverage)) in instances.iter_mut().zip(depths) {
        if d.joined_parts == 0 {
            continue;
        }
        d.depth_m = depth_m;
        d.depth_coverage = coverage;
        d.position_m = ray_point(d.centroid_px, depth_m, intrinsics);
    }
}

/// The poses one thread made: detection index and its pose (`None`: no finite output).
type PoseResults = Vec<(usize, crate::pose::CropWindow, Option<crate::pose::RawPose>)>;

/// The pose stage over the frame's detections (see the module docs).
fn pose_stage(
    sessions: &mut [PoseSession],
    instances: &mut [Detection],
    frame: &RgbdFrame,
    map: &[u32],
    depth_scale: Option<f64>,
    intrinsics: &Option<kreisel_hal::geometry::Intrinsics>,
    options: &RunOptions,
) -> Result<()> {
    let Some(spec) = sessions.first().map(|s| s.net().spec()) else {
        return Ok(());
    };
    let mut order: Vec<usize> = (0..instances.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(instances[i].pixels));
    let mut jobs = Vec::new();
    for (rank, &i) in order.iter().enumerate() {
        let d = &mut instances[i];
        let set = |d: &mut Detection, s: PoseStatus| {
            d.pose_status = s;
            d.pose_reason = s.reason().to_string();
        };
        let asked = options
            .pose_classes
            .as_ref()
            .is_none_or(|c| c.contains(&d.class_id))
            && options.max_poses.is_none_or(|m| rank < m);
        if !asked {
            set(d, PoseStatus::NotRequested);
            continue;
        }
        let Some(object) = spec.objects.get(usize::from(d.class_id).wrapping_sub(1)) else {
            set(d, PoseStatus::NotRequested);
            continue;
        };
        d.up_to_symmetry = !object.symmetry.is_none();
        let Some(k) = intrinsics else {
            set(d, PoseStatus::NoIntrinsics);
            continue;
        };
        let (Some(z), Some(_)) = (d.depth_m, depth_scale) else {
            set(d, PoseStatus::NoDepth);
            continue;
        };
        match crop_window(d.bbox, z, object, k.fx, frame.colour.dimensions()) {
            Ok(w) => jobs.push((i, w)),
            Err(CropRefusal::TooSmall) => set(d, PoseStatus::CropTooSmall),
            Err(CropRefusal::TooLarge) => set(d, PoseStatus::CropTooLarge),
        }
    }
    let workers = sessions.len().min(jobs.len()).max(1);
    let share = |w: usize| -> Vec<(usize, crate::pose::CropWindow, u8)> {
        jobs.iter()
            .skip(w)
            .step_by(workers)
            .map(|&(i, win)| (i, win, instances[i].class_id))
            .collect()
    };
    let shares: Vec<_> = (0..workers).map(share).collect();
    let run_share = |session: &mut PoseSession, mine: Vec<(usize, crate::pose::CropWindow, u8)>| {
        mine.into_iter()
            .map(|(i, win, class)| {
                session
                    .run(&frame.colour, map, i as u32 + 1, class, win)
                    .map(|p| (i, win, p))
            })
            .collect::<Result<PoseResults>>()
    };
    // The calling thread runs the first share itself: a thread started for the frame finds
    // tract's scratch buffers cold (about 0.5 ms a crop measured on the pose net).
    let results: Vec<Result<PoseResults>> = std::thread::scope(|scope| {
        let mut shares = shares.into_iter();
        let mut sessions = sessions.iter_mut().take(workers);
        let (Some(first_share), Some(first_session)) = (shares.next(), sessions.next()) else {
            return Vec::new();
        };
        let handles: Vec<_> = sessions
            .zip(shares)
            .map(|(session, mine)| scope.spawn(move || run_share(session, mine)))
            .collect();
        let mut results = vec![run_share(first_session, first_share)];
        results.extend(handles.into_iter().map(|h| {
            h.join()
                .unwrap_or_else(|_| Err(RuntimeError::invalid("pose", "a pose thread panicked")))
        }));
        results
    });
    let mut scratch = Vec::new();
    for r in results {
        for (i, win, raw) in r? {
            let d = &mut instances[i];
            let status = match (raw, intrinsics, depth_scale) {
                (Some(p), Some(k), Some(scale)) => {
                    let z = depth_near(
                        &frame.depth,
                        scale,
                        map,
                        i as u32 + 1,
                        p.origin_px,
                        3,
                        &mut scratch,
                    )
                    .or(d.depth_m);
                    match z.and_then(|z| pose_matrix(k, p.origin_px, z, &p.rotation, p.point_m)) {
                        Some(m) => {
                            d.camera_from_object = Some(m);
                            d.origin_px = Some(p.origin_px);
                            d.crop_px = Some([win.x0, win.y0, win.side]);
                            PoseStatus::Posed
                        }
                        None => PoseStatus::NoPoseOutput,
                    }
                }
                _ => PoseStatus::NoPoseOutput,
            };
            d.pose_status = status;
            d.pose_reason = status.reason().to_string();
        }
    }
    Ok(())
}

/// Frames per second of `workers` pipelines sharing the plan of `seg`, each on its own thread
/// with its own tract state and buffers, `frames` runs of `frame` in all (alternating between
/// them): how many frames a second the robot keeps up with when frames overlap.
pub fn throughput(
    seg: &SegNet,
    options: &RunOptions,
    frame: &RgbdFrame,
    workers: usize,
    frames: usize,
) -> Result<f64> {
    let workers = workers.max(1);
    let start = Instant::now();
    std::thread::scope(|scope| -> Result<()> {
        let handles: Vec<_> = (0..workers)
            .map(|k| {
                let seg = seg.clone();
                scope.spawn(move || -> Result<()> {
                    let mut mine = Perception::new(seg)?;
                    for _ in (k..frames).step_by(workers) {
                        mine.run(frame, options)?;
                    }
                    Ok(())
                })
            })
            .collect();
        for h in handles {
            h.join()
                .map_err(|_| RuntimeError::invalid("workers", "a pipeline thread panicked"))??;
        }
        Ok(())
    })?;
    Ok(frames as f64 / start.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;
    use kreisel_hal::frame::DepthImage;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    /// ICP asked for on an instance with too few depth readings: the net's pose stays, and the
    /// instance says why it was not refined.
    #[test]
    fn an_instance_icp_cannot_fit_says_why() {
        let (w, h) = (8u32, 6u32);
        // A 4 × 3 instance (12 pixels, under MIN_REFINE_POINTS) at 0.6 m.
        let labels: Vec<u8> = (0..w * h)
            .map(|i| u8::from((2..6).contains(&(i % w)) && (1..4).contains(&(i / w))))
            .collect();
        let mut components = Components::default();
        let found = components.find(&labels, w, h, 1, None);
        assert_eq!(found.len(), 1);
        let classes = vec!["background".to_string(), "box".to_string()];
        let net = matrix_of(&Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.6),
            UnitQuaternion::identity(),
        ));
        let mut instances = vec![detection(&found[0], &classes, Some(0.6), 1.0, &None)];
        instances[0].camera_from_object = Some(net);
        instances[0].pose_status = PoseStatus::Posed;
        instances[0].pose_reason = PoseStatus::Posed.reason().to_string();
        let model =
            ModelIndex::new(&crate::refine::tests::box_points([0.1, 0.1, 0.1]), 0.15).unwrap();
        let depth = DepthImage::from_raw(w, h, vec![4800; (w * h) as usize]).unwrap();
        let k = kreisel_hal::geometry::Intrinsics {
            width: w,
            height: h,
            fx: 600.0,
            fy: 600.0,
            cx: 4.0,
            cy: 3.0,
            distortion: Default::default(),
        };
        let view = DepthView {
            depth: &depth,
            scale_m: 0.000125,
            intrinsics: &k,
        };
        let colour = image::RgbImage::new(w, h);
        let mut warnings = Vec::new();
        refine_stage(
            &[Some(model)],
            &mut instances,
            &colour,
            &view,
            components.map(),
            &RefineOptions::default(),
            &mut warnings,
        );
        let d = &instances[0];
        assert_eq!(d.pose_status, PoseStatus::Posed);
        assert_eq!(d.camera_from_object, Some(net), "the net's pose stays");
        assert!(d.refinement.is_none());
        let why = d.refinement_failure.as_deref().expect("a reason");
        assert!(why.starts_with("12 observed points"), "{why}");
        assert!(
            d.pose_reason.contains("ICP found no fit"),
            "{}",
            d.pose_reason
        );
        assert!(warnings.is_empty(), "{warnings:?}");
    }

    /// Three parts of one class; ICP put the largest and the second on the same object, the
    /// smallest 10 cm away: the second joins the largest, which explains more points.
    #[test]
    fn parts_icp_put_on_one_object_become_one_instance() {
        let (w, h) = (9u32, 2u32);
        // Parts of 6, 2 and 4 pixels in columns 0–2, 4, 6–7 (found largest first).
        #[rustfmt::skip]
        let labels = [
            1, 1, 1, 0, 1, 0, 1, 1, 0,
            1, 1, 1, 0, 1, 0, 1, 1, 0,
        ];
        let mut components = Components::default();
        let found = components.find(&labels, w, h, 1, None);
        assert_eq!(found.len(), 3);
        let model =
            ModelIndex::new(&crate::refine::tests::box_points([0.1, 0.1, 0.1]), 0.15).unwrap();
        let classes = vec!["background".to_string(), "box".to_string()];
        let at = |x: f64| {
            matrix_of(&Isometry3::from_parts(
                Translation3::new(x, 0.0, 0.6),
                UnitQuaternion::identity(),
            ))
        };
        let mut instances: Vec<Detection> = found
            .iter()
            .zip([0.0, 0.01, 0.1])
            .map(|(c, x)| {
                let mut d = detection(c, &classes, Some(0.6), 1.0, &None);
                d.camera_from_object = Some(at(x));
                // As `run` sets it: the box's centre is its origin.
                d.centre_m = Some([x, 0.0, 0.6]);
                d.refinement = Some(Refinement {
                    net_camera_from_object: at(0.0),
                    rms_mm: 1.0,
                    inlier_fraction: 0.9,
                    free_space_fraction: 0.0,
                    hypothesis: 0,
                    points: c.pixels as usize,
                });
                d
            })
            .collect();
        let depth = DepthImage::from_raw(w, h, vec![4800; (w * h) as usize]).unwrap();
        let rule = DepthRule::new(0.000125).unwrap();
        let mut scratch = Vec::new();
        join_same_objects(
            &[Some(model)],
            &mut instances,
            &mut components,
            (&depth, rule),
            &None,
            &mut scratch,
        );
        assert_eq!(instances.len(), 2, "{instances:?}");
        assert_eq!((instances[0].pixels, instances[0].joined_parts), (10, 1));
        assert_eq!(instances[0].bbox, [0, 0, 7, 1]);
        assert_eq!(instances[0].camera_from_object, Some(at(0.0)));
        assert_eq!((instances[1].pixels, instances[1].joined_parts), (2, 0));
        assert!((instances[0].depth_m.unwrap() - 0.6).abs() < 1e-9);
        let map = components.map();
        assert_eq!((map[0], map[4], map[6], map[8]), (1, 2, 1, 0));
    }
}
