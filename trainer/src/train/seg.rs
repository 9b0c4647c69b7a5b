//! `kreisel train seg`: the segmentation net ([`crate::nets::seg`]) trained on the synthetic
//! scenes of a dataset folder, exported as ONNX.
//!
//! Pixelwise class-weighted cross-entropy on the 1/4-resolution logits ([`coarse_labels`]),
//! bootstrapped over the hard pixels ([`HardPixels`], `--hard-pixels`), Adam with a short
//! warm-up and a cosine decay over the budget
//! (`--epochs`, `--minutes`, whichever ends first), augmentation in the loader threads
//! ([`super::data`]), validation every epoch on the held-out split, uninformed and informed
//! ([`super::metrics`]). A rerun of the same command resumes from the checkpoint
//! ([`super::checkpoint`]) and trains on until the (possibly larger) budget is spent.
//!
//! `--from NETS_DIR` (thesis 7.2.1) starts from a trained net whose classes are the first
//! classes of the dataset: the classifier grows for the new ones, every other weight is kept,
//! and each epoch takes every scene holding a new class plus `old_share` of the others.
//! `--freeze-backbone` keeps the starting net's backbone as it is (weights and batch-norm
//! statistics: [`SegNet::coarse_logits_frozen_backbone`]) and trains the refinement, the head
//! and the classifier only; a step then has no backward pass through the backbone.
//! `--probe-steps N` (with `--from`) trains the grown classifier alone for N steps on the
//! starting net's cached classifier inputs before the whole net trains ([`Probe`]).
//! `--crop WxH` trains on windows of the scenes ([`super::data::Crop`]), most of them centred on
//! a pixel of a new class (`--crop-focus`): onboarding's time budget then takes about four
//! times the steps, each holding more of what is new; validation and export stay on whole
//! frames. `--progress-val-every S` spaces the validations by S seconds of training.
//!
//! # The nets folder
//!
//! ```text
//! NETS_DIR/
//!   seg.onnx            the net: input `image` [1, 3, H, W] normalised as `kreisel.input`
//!                       says, output `logits` [1, classes, H, W]; metadata `kreisel.kind`,
//!                       `kreisel.classes`, `kreisel.input` (kreisel_models::onnx)
//!   seg_report.json     [`SegReport`]: validation mIoU (uninformed and informed), IoU per
//!                       class, training time and speed, the export check, the curve
//!   seg_curves.png      training loss and validation mIoU against training time
//!   seg_examples.png    the first validation scenes: image, the net's labels, the true labels
//!   seg_net.json        the architecture and classes ([`SegNetConfig`])
//!   seg.safetensors     the trained weights (burn module paths), for `--from` and the pose net
//!   checkpoint/         the run's checkpoint ([`super::checkpoint`])
//! ```

use super::checkpoint::{ids_from_paths, load_weights, save_weights, weights_bytes};
use super::curves::{render, Panel, Series};
use super::data::{Augment, Loader, LoaderSpec, Sample, SceneFiles, SegDataset};
use super::metrics::{argmax, Confusion};
use crate::error::{Result, TrainError};
use crate::nets::backbone::BackboneConfig;
use crate::nets::onnx::encode;
use crate::nets::parity::{max_abs_diff, run_tract, TOLERANCE};
use crate::nets::seg::{SegNet, SegNetConfig};
use crate::synth::run::Progress;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::log_softmax;
use burn::tensor::{Bytes, Device, Int, Tensor, TensorData};
use kreisel_hal::fsutil::{read_json, write_atomic, write_json_atomic, write_png_atomic};
use kreisel_models::classes::IGNORE_ID;
use kreisel_models::onnx::InputSpec;
use kreisel_runtime::overlay::class_colour;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Version of `checkpoint/state.json`.
pub const STATE_VERSION: u32 = 1;

/// Everything `kreisel train seg` can be told.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegTrainConfig {
    pub seed: u64,
    /// Stop after this many epochs …
    pub epochs: Option<u32>,
    /// … or this many minutes of training (validations included, the last one too: the steps
    /// stop early enough for it), whichever comes first.
    pub minutes: Option<f64>,
    pub batch: usize,
    pub learning_rate: f64,
    pub augment: Augment,
    /// Loader threads decoding PNGs ahead of the training thread.
    pub loader_threads: usize,
    /// Start from the net in this folder and grow it for the dataset's new classes.
    pub from: Option<PathBuf>,
    /// With `from`: share of the scenes without a new class used in each epoch.
    pub old_share: f64,
    pub backbone: BackboneConfig,
    pub refine_widths: [usize; 4],
    pub rcus_per_path: usize,
    pub crp_stages: usize,
    /// Initial backbone weights in torchvision's ResNet layout (`.pth` or `.safetensors`).
    pub backbone_weights: Option<PathBuf>,
    /// Seconds between checkpoints within an epoch (one is always written at its end).
    pub checkpoint_every_s: f64,
    /// Validate on at most this many scenes (all when `None`).
    pub val_limit: Option<usize>,
    /// The validations before the final one (the curve's points, the starting net's figure)
    /// use at most this many of those scenes; the final one, whose figures the report gives,
    /// uses `val_limit`. Under a time budget every validation is time not spent training: a
    /// short onboarding spends a sixth of its budget validating 256 scenes five times.
    #[serde(default)]
    pub progress_val_scenes: Option<usize>,
    /// Validations before the final one come at least this many seconds of training apart:
    /// an epoch that ends sooner after the previous validation ends without one. Short epochs
    /// (a [`super::data::Crop`]'s windows train an onboarding's epoch in ten seconds) would
    /// otherwise spend a quarter of a time budget validating. `None`: after every epoch.
    #[serde(default)]
    pub progress_val_every_s: Option<f64>,
    /// Train the refinement and the classifier only: the backbone keeps its weights and its
    /// running batch-norm statistics ([`SegNet::coarse_logits_frozen_backbone`]), and no
    /// gradient flows through it.
    #[serde(default)]
    pub freeze_backbone: bool,
    /// Bootstrapped cross-entropy: only the hard pixels enter the loss ([`HardPixels`]).
    #[serde(default)]
    pub hard_pixels: Option<HardPixels>,
    /// With `from`: steps of a linear probe before the whole net trains ([`Probe`]); 0 skips
    /// it.
    #[serde(default)]
    pub probe_steps: u32,
}

impl Default for SegTrainConfig {
    fn default() -> Self {
        let light = SegNetConfig::light(vec![], InputSpec::default());
        Self {
            seed: 0,
            epochs: None,
            minutes: None,
            batch: 8,
            learning_rate: 2e-3,
            augment: Augment::default(),
            loader_threads: 2,
            from: None,
            old_share: 0.25,
            backbone: light.backbone,
            refine_widths: light.refine_widths,
            rcus_per_path: light.rcus_per_path,
            crp_stages: light.crp_stages,
            backbone_weights: None,
            checkpoint_every_s: 120.0,
            val_limit: None,
            progress_val_scenes: None,
            progress_val_every_s: None,
            freeze_backbone: false,
            hard_pixels: Some(HardPixels::default()),
            probe_steps: 0,
        }
    }
}

/// Default budget when neither `epochs` nor `minutes` is given.
pub const DEFAULT_MINUTES: f64 = 15.0;

/// One validation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochPoint {
    /// Epochs completed (fractional when the budget ended one early).
    pub epoch: f64,
    pub steps: u64,
    /// Training seconds so far.
    pub seconds: f64,
    /// Mean training loss since the previous point.
    pub train_loss: Option<f64>,
    pub val_miou: f64,
    pub val_miou_informed: f64,
    /// Validation scenes scored (fewer than the report's before the final point when
    /// [`SegTrainConfig::progress_val_scenes`] is set; 0 in reports written before it was).
    #[serde(default)]
    pub val_scenes: usize,
}

/// The learning curve.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Curve {
    /// `(training seconds, mean loss of the last steps)`: the cross-entropy over all weighted
    /// pixels, also when only the hard ones are trained on ([`HardPixels`]).
    pub loss: Vec<(f64, f64)>,
    pub validations: Vec<EpochPoint>,
}

/// What must be the same for a checkpoint to be resumed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunIdentity {
    pub dataset: PathBuf,
    pub net: SegNetConfig,
    pub seed: u64,
    pub batch: usize,
    pub learning_rate: f64,
    pub augment: Augment,
    pub from: Option<PathBuf>,
    pub old_share: f64,
    pub backbone_weights: Option<PathBuf>,
    #[serde(default)]
    pub freeze_backbone: bool,
    #[serde(default)]
    pub hard_pixels: Option<HardPixels>,
    #[serde(default)]
    pub probe_steps: u32,
}

/// `checkpoint/state.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub version: u32,
    pub identity: RunIdentity,
    /// Epochs completed.
    pub epoch: u32,
    /// Batches of epoch `epoch` completed.
    pub batch_in_epoch: usize,
    pub steps: u64,
    pub images: u64,
    /// Seconds in training steps (loader waits included).
    pub step_seconds: f64,
    /// Seconds of training in all (steps and validation), over every session.
    pub train_seconds: f64,
    pub curve: Curve,
    /// Files of this checkpoint, relative to the checkpoint folder.
    pub model_file: String,
    pub optimizer_file: String,
    /// The linear probe before the first step ([`Probe`]), when it ran.
    #[serde(default)]
    pub probe: Option<ProbeReport>,
}

/// What the linear probe ([`Probe`]) did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbeReport {
    pub steps: u32,
    /// Training windows whose classifier inputs were cached.
    pub windows: usize,
    /// The cross-entropy over the cached windows with the grown classifier and with the
    /// probed one.
    pub loss_before: f64,
    pub loss_after: f64,
    pub seconds: f64,
}

/// How the exported file compares with burn on a validation scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExportCheck {
    /// Largest |burn − tract| over the logits.
    pub max_abs_diff: f32,
    /// Share of pixels whose argmax agrees.
    pub argmax_agreement: f64,
}

/// `seg_report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegReport {
    /// Mean IoU over the classes (background included) on the validation split, argmax over
    /// all classes.
    pub val_miou: f64,
    /// The same, argmax only over the classes present in each scene.
    pub val_miou_informed: f64,
    /// Class name → IoU (uninformed), validation split.
    pub per_class_iou: BTreeMap<String, f64>,
    pub per_class_iou_informed: BTreeMap<String, f64>,
    /// Classes with no pixel in the validation split (no IoU).
    pub absent_classes: Vec<String>,
    pub val_pixel_accuracy: f64,
    pub val_scenes: usize,
    /// Seconds of training (steps and validation, every session of a resumed run). Under a
    /// `--minutes` budget this includes the last validation: the steps stop early enough for
    /// it, so the figure ends near the budget, not past it.
    pub train_seconds: f64,
    /// Training images per second of step time.
    pub images_per_s: f64,
    pub epochs: f64,
    pub steps: u64,
    pub images: u64,
    /// Classes added to `from`'s net (empty without `--from`).
    pub new_classes: Vec<String>,
    pub from: Option<PathBuf>,
    pub train_scenes_per_epoch: usize,
    pub parameters: usize,
    pub export: ExportCheck,
    /// Seconds after the training: the export, its check against tract, the files and the
    /// examples picture (0 in reports written before it was recorded).
    #[serde(default)]
    pub export_seconds: f64,
    pub config: SegTrainConfig,
    pub net: SegNetConfig,
    pub curve: Curve,
    /// The linear probe before training (`--probe-steps`), when it ran.
    #[serde(default)]
    pub probe: Option<ProbeReport>,
}

/// The devices: training (autodiff) and inference. burn's pure-Rust CPU backend (`flex`); built
/// with the trainer's `cuda` feature, `KREISEL_DEVICE=cuda` trains on the first NVIDIA GPU
/// instead (that feature cannot build offline, so CI never builds it).
pub(crate) fn devices() -> (Device, Device) {
    #[cfg(feature = "cuda")]
    if std::env::var("KREISEL_DEVICE").as_deref() == Ok("cuda") {
        let gpu = Device::cuda(0);
        return (gpu.clone().autodiff(), gpu);
    }
    let inference = Device::flex();
    (inference.clone().autodiff(), inference)
}

/// Pixelwise cross-entropy, each pixel weighted by `weight` (its class's weight; 0 where
/// ignored), normalised by the weights' sum; with `hard`, over the hard pixels only
/// ([`HardPixels`]). Returns the loss to differentiate and the cross-entropy over all
/// weighted pixels (what the curves show, comparable from step to step whether or not
/// pixels are mined).
fn cross_entropy(
    logits: Tensor<4>,
    labels: Tensor<4, Int>,
    weight: Tensor<4>,
    hard: Option<HardPixels>,
) -> (Tensor<1>, f64) {
    let logp = log_softmax(logits, 1);
    let picked = logp.gather(1, labels);
    let Some(hard) = hard else {
        let n = weight.clone().sum().clamp_min(1e-6);
        let loss = (picked * weight).sum().neg() / n;
        let value = f64::from(loss.clone().into_scalar::<f32>());
        return (loss, value);
    };
    let dims = weight.dims();
    let device = weight.device();
    let logp_true = picked
        .clone()
        .into_data()
        .try_into_vec::<f32>()
        .unwrap_or_default();
    let w = weight.into_data().try_into_vec::<f32>().unwrap_or_default();
    let (sum, n) = logp_true
        .iter()
        .zip(&w)
        .fold((0.0f64, 0.0f64), |(s, n), (&l, &w)| {
            (s - f64::from(w) * f64::from(l), n + f64::from(w))
        });
    let kept = Tensor::from_data(TensorData::new(hard.weights(&logp_true, &w), dims), &device);
    let n_kept = kept.clone().sum().clamp_min(1e-6);
    ((picked * kept).sum().neg() / n_kept, sum / n.max(1e-6))
}

/// Bootstrapped cross-entropy (online hard pixel mining; Wu, Shen & van den Hengel 2016, as
/// PSPNet's and OCNet's trainers use it): of the pixels that count, only those whose true
/// class the net gives less than `probability` enter the loss, but never fewer than the
/// `min_share` of them with the lowest probability. Pixels the net already gets right stop
/// pulling the gradient towards themselves: boundaries, small and dark objects take it over.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HardPixels {
    /// Pixels at or above this probability of their true class are easy.
    pub probability: f64,
    /// The least share of the counted pixels kept, the hardest first.
    pub min_share: f64,
}

impl Default for HardPixels {
    /// PSPNet's setting: pixels under 0.7, at least a quarter of them (session 16's
    /// onboarding runs: +0.01 mIoU on the bin scenes at the same cost; `BENCHMARKS.md`).
    fn default() -> Self {
        Self {
            probability: 0.7,
            min_share: 0.25,
        }
    }
}

impl std::str::FromStr for HardPixels {
    type Err = String;

    /// `PROBABILITY,SHARE`, e.g. `0.7,0.25`.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("`{s}`: want PROBABILITY,SHARE (e.g. 0.7,0.25) or `off`");
        let (p, share) = s.split_once(',').ok_or_else(bad)?;
        let (probability, min_share) = (
            p.trim().parse::<f64>().map_err(|_| bad())?,
            share.trim().parse::<f64>().map_err(|_| bad())?,
        );
        let hard = Self {
            probability,
            min_share,
        };
        hard.check().map_err(|e| format!("`{s}`: {e}"))?;
        Ok(hard)
    }
}

impl HardPixels {
    /// Whether the probability is in (0, 1] and the least share in [0, 1].
    pub fn check(&self) -> std::result::Result<(), String> {
        if self.probability > 0.0
            && self.probability <= 1.0
            && (0.0..=1.0).contains(&self.min_share)
        {
            Ok(())
        } else {
            Err(format!(
                "the probability {} must be in (0, 1] and the least share {} in [0, 1]",
                self.probability, self.min_share
            ))
        }
    }

    /// `weight` with the easy pixels zeroed: `logp_true[i]` is pixel `i`'s log-probability
    /// of its true class, `weight[i]` its class weight (0: not counted).
    pub fn weights(&self, logp_true: &[f32], weight: &[f32]) -> Vec<f32> {
        let counted: Vec<f32> = logp_true
            .iter()
            .zip(weight)
            .filter(|&(_, &w)| w > 0.0)
            .map(|(&l, _)| l)
            .collect();
        if counted.is_empty() || logp_true.len() != weight.len() {
            return weight.to_vec();
        }
        let min_kept = ((self.min_share.clamp(0.0, 1.0) * counted.len() as f64).ceil() as usize)
            .clamp(1, counted.len());
        // The log-probability below which a pixel is kept: the threshold's, or the
        // `min_kept`-th lowest when fewer than `min_kept` pixels fall under it.
        let mut threshold = self.probability.clamp(1e-12, 1.0).ln() as f32;
        let under = counted.iter().filter(|&&l| l < threshold).count();
        if under < min_kept {
            let mut sorted = counted;
            let (_, kth, _) = sorted.select_nth_unstable_by(min_kept - 1, |a, b| a.total_cmp(b));
            // Kept: strictly below the next value up, so exactly the lowest `min_kept`
            // (ties at the k-th value all stay).
            threshold = kth.next_up();
        }
        logp_true
            .iter()
            .zip(weight)
            .map(|(&l, &w)| if w > 0.0 && l < threshold { w } else { 0.0 })
            .collect()
    }
}

/// Class weights of the loss: `sqrt(median frequency / frequency)`, clamped to [0.05, 20]
/// (a softened median-frequency balancing, Eigen & Fergus 2015). The background covers most
/// pixels of a scene; unweighted, a net first learns to call everything background and takes
/// epochs to find the objects, while mean IoU weighs every class alike.
pub fn class_weights(pixels: &[u64]) -> Vec<f32> {
    let total: u64 = pixels.iter().sum();
    let freq: Vec<f64> = pixels
        .iter()
        .map(|&n| n as f64 / total.max(1) as f64)
        .collect();
    let mut present: Vec<f64> = freq.iter().copied().filter(|&f| f > 0.0).collect();
    present.sort_by(|a, b| a.total_cmp(b));
    let median = present.get(present.len() / 2).copied().unwrap_or(1.0);
    freq.iter()
        .map(|&f| {
            if f > 0.0 {
                (median / f).sqrt().clamp(0.05, 20.0) as f32
            } else {
                1.0
            }
        })
        .collect()
}

/// The size of the net's coarse logits (1/4 of the input, rounded up as the strided stem and
/// pool round).
pub fn coarse_size(input: &InputSpec) -> [usize; 2] {
    coarse_size_of(input.width, input.height)
}

/// [`coarse_size`] of an input `width × height` (a [`super::data::Crop`]'s window).
pub fn coarse_size_of(width: u32, height: u32) -> [usize; 2] {
    let quarter = |n: u32| (n as usize).div_ceil(2).div_ceil(2);
    [quarter(height), quarter(width)]
}

/// Labels of `width × height` reduced to `size` (`[height, width]`): each coarse pixel takes
/// the most frequent label of the 4 × 4 block it covers (ignored pixels do not vote; a block
/// of ignored pixels is ignored). The loss is taken on the 1/4-resolution logits, as
/// RefineNet's is: the final bilinear resize and a full-resolution softmax would cost a
/// quarter of a training step and teach nothing the resize does not give.
pub fn coarse_labels(labels: &[u8], width: usize, height: usize, size: [usize; 2]) -> Vec<u8> {
    let [ch, cw] = size;
    let mut out = vec![IGNORE_ID; ch * cw];
    // Votes of the block's labels; only the labels seen are counted, compared and reset (this
    // runs on the training thread, once per image and step).
    let mut votes = [0u16; 256];
    let mut seen = Vec::with_capacity(16);
    for cy in 0..ch {
        for cx in 0..cw {
            seen.clear();
            let (x0, x1) = ((cx * 4).min(width), ((cx + 1) * 4).min(width));
            for y in cy * 4..((cy + 1) * 4).min(height) {
                for &l in &labels[y * width + x0..y * width + x1] {
                    if l == IGNORE_ID {
                        continue;
                    }
                    if votes[usize::from(l)] == 0 {
                        seen.push(l);
                    }
                    votes[usize::from(l)] += 1;
                }
            }
            // The most frequent label, the smallest id among equals.
            let mut best: Option<(u16, u8)> = None;
            for &l in &seen {
                let n = std::mem::take(&mut votes[usize::from(l)]);
                if best.is_none_or(|(bn, bl)| n > bn || (n == bn && l < bl)) {
                    best = Some((n, l));
                }
            }
            if let Some((_, l)) = best {
                out[cy * cw + cx] = l;
            }
        }
    }
    out
}

/// A batch as tensors: images, labels (ignored pixels as 0) and each pixel's loss weight
/// (`weights[label]`, 0 where ignored; 1 without weights); with `coarse`, the labels at the
/// coarse size of the samples ([`coarse_labels`]). The samples are all of one size (the net's
/// input or one crop's).
fn batch_tensors(
    samples: &[Sample],
    coarse: bool,
    weights: Option<&[f32]>,
    device: &Device,
) -> (Tensor<4>, Tensor<4, Int>, Tensor<4>) {
    let (w, h) = samples
        .first()
        .map_or((0, 0), |s| (s.width as usize, s.height as usize));
    debug_assert!(samples
        .iter()
        .all(|s| (s.width as usize, s.height as usize) == (w, h)));
    let size = coarse.then(|| coarse_size_of(w as u32, h as u32));
    let [lh, lw] = size.unwrap_or([h, w]);
    let b = samples.len();
    let mut images = Vec::with_capacity(b * 3 * w * h);
    let mut labels = Vec::with_capacity(b * lw * lh);
    let mut valid = Vec::with_capacity(b * lw * lh);
    for s in samples {
        images.extend_from_slice(&s.image);
        let reduced;
        let ls: &[u8] = match size {
            Some(size) => {
                reduced = coarse_labels(&s.labels, w, h, size);
                &reduced
            }
            None => &s.labels,
        };
        for &l in ls {
            let ignore = l == IGNORE_ID;
            labels.push(if ignore { 0i64 } else { i64::from(l) });
            let w = weights.map_or(1.0, |w| w.get(usize::from(l)).copied().unwrap_or(1.0));
            valid.push(if ignore { 0f32 } else { w });
        }
    }
    (
        Tensor::from_data(TensorData::new(images, [b, 3, h, w]), device),
        Tensor::from_data(TensorData::new(labels, [b, 1, lh, lw]), device),
        Tensor::from_data(TensorData::new(valid, [b, 1, lh, lw]), device),
    )
}

/// Validation result.
pub struct Evaluation {
    pub uninformed: Confusion,
    pub informed: Confusion,
    pub scenes: usize,
}

/// Evaluates the inference copy `net` on `scenes` (all, or the first `limit`).
pub fn evaluate(
    net: &SegNet,
    scenes: &Arc<Vec<SceneFiles>>,
    input: &InputSpec,
    classes: usize,
    threads: usize,
    limit: Option<usize>,
    device: &Device,
) -> Result<Evaluation> {
    let n = limit.map_or(scenes.len(), |l| l.min(scenes.len()));
    let spec = LoaderSpec {
        scenes: scenes.clone(),
        input: input.clone(),
        classes,
        augment: None,
        focus_from: 1,
        threads,
        depth: 4,
    };
    let mut uninformed = Confusion::new(classes);
    let mut informed = Confusion::new(classes);
    let mut loader = Loader::spawn(&spec, (0..n).collect());
    let mut pred = Vec::new();
    let pixels = (input.width * input.height) as usize;
    loop {
        let mut batch = Vec::new();
        for s in loader.by_ref().take(4) {
            batch.push(s?);
        }
        if batch.is_empty() {
            break;
        }
        let (x, _, _) = batch_tensors(&batch, false, None, device);
        let logits = crate::nets::layers::values(net.forward(x), "logits")?;
        for (k, s) in batch.iter().enumerate() {
            let l = &logits[k * classes * pixels..(k + 1) * classes * pixels];
            argmax(l, classes, None, &mut pred);
            uninformed.add(&pred, &s.labels);
            let mut allowed = vec![false; classes];
            allowed[0] = true;
            for &c in &scenes[s.index].present {
                if let Some(a) = allowed.get_mut(usize::from(c)) {
                    *a = true;
                }
            }
            argmax(l, classes, Some(&allowed), &mut pred);
            informed.add(&pred, &s.labels);
        }
    }
    Ok(Evaluation {
        uninformed,
        informed,
        scenes: n,
    })
}

fn per_class(c: &Confusion, names: &[String]) -> BTreeMap<String, f64> {
    names
        .iter()
        .enumerate()
        .filter_map(|(i, n)| c.iou(i).map(|v| (n.clone(), v)))
        .collect()
}

/// The scenes of one epoch, in order.
fn epoch_order(train: &[usize], seed: u64, epoch: u32) -> Vec<usize> {
    let mut order = train.to_vec();
    let mut rng = Pcg64Mcg::seed_from_u64(seed ^ 0x5e9_0000 ^ (u64::from(epoch) << 32));
    order.shuffle(&mut rng);
    order
}

/// A deterministic number in [0, 1) from `(seed, index)`.
pub(crate) fn unit_hash(seed: u64, index: usize) -> f64 {
    let mut h = seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    h ^= h >> 33;
    h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

pub(crate) fn learning_rate(base: f64, steps: u64, progress: f64) -> f64 {
    let warm = ((steps + 1) as f64 / 20.0).min(1.0);
    let p = progress.clamp(0.0, 1.0);
    base * warm * (0.02 + 0.98 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
}

/// Windows whose classifier inputs [`Probe`] caches: batches of the training's size.
pub const PROBE_BATCHES: usize = 16;

/// Adam's learning rate in the probe (constant: a few hundred steps on a linear layer).
pub const PROBE_LEARNING_RATE: f64 = 1e-2;

/// The linear probe before fine-tuning (LP-FT, Kumar et al. 2022, "Fine-Tuning can Distort
/// Pretrained Features and Underperform Out-of-Distribution"): under `--from`, the grown
/// classifier's new rows start from noise, and the first steps of training the whole net
/// push large gradients from them into features the old classes rely on while the new
/// classes still lose every pixel to the background. The probe trains the classifier alone
/// (old rows and new) on the starting net's own classifier inputs, computed once for
/// `batches` training batches (the inference copy, running batch-norm statistics) and cached;
/// the whole net then trains from a classifier that already tells the new classes apart as
/// far as the old features allow. Its seconds count in the training's budget.
pub struct Probe {
    pub steps: u32,
    pub batches: usize,
    pub learning_rate: f64,
}

impl Probe {
    /// Trains a copy of `model`'s classifier on what `loader` yields; returns it with the
    /// loss over the cached batches before and after.
    fn run(
        &self,
        model: &SegNet,
        loader: Loader,
        batch: usize,
        weights: &[f32],
        hard: Option<HardPixels>,
        (device, infer_device): (&Device, &Device),
    ) -> Result<(burn::nn::conv::Conv2d, f64, f64)> {
        let valid = model.valid();
        let mut cached = Vec::with_capacity(self.batches);
        let mut samples = Vec::with_capacity(batch);
        let mut loader = loader.peekable();
        while loader.peek().is_some() {
            samples.clear();
            for s in loader.by_ref().take(batch) {
                samples.push(s?);
            }
            let (x, y, v) = batch_tensors(&samples, true, Some(weights), infer_device);
            let h = valid.classifier_input(x);
            let h = Tensor::<4>::from_data(h.into_data(), device);
            let y = Tensor::<4, Int>::from_data(y.into_data(), device);
            let v = Tensor::<4>::from_data(v.into_data(), device);
            cached.push((h, y, v));
        }
        if cached.is_empty() {
            return Err(TrainError::invalid(
                "probe",
                "no training window to probe on",
            ));
        }
        let mean_loss = |c: &burn::nn::conv::Conv2d| {
            let total: f64 = cached
                .iter()
                .map(|(h, y, v)| cross_entropy(c.forward(h.clone()), y.clone(), v.clone(), None).1)
                .sum();
            total / cached.len() as f64
        };
        let mut classifier = model.classifier.clone();
        let before = mean_loss(&classifier);
        let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
        for step in 0..self.steps as usize {
            let (h, y, v) = &cached[step % cached.len()];
            let (loss, value) =
                cross_entropy(classifier.forward(h.clone()), y.clone(), v.clone(), hard);
            if !value.is_finite() {
                return Err(TrainError::invalid(
                    "probe",
                    format!("the loss became {value} at step {step}"),
                ));
            }
            let grads = GradientsParams::from_grads(loss.backward(), &classifier);
            classifier = optim.step(self.learning_rate, classifier, grads);
        }
        let after = mean_loss(&classifier);
        Ok((classifier, before, after))
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| TrainError::file("read", path, e))
}

/// Saves a checkpoint of step `state.steps` into `dir`.
fn save_checkpoint(
    dir: &Path,
    state: &mut TrainState,
    model: &SegNet,
    optim: &ModuleOptimizer,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| TrainError::file("create", dir, e))?;
    let model_file = format!("model_{:08}.safetensors", state.steps);
    let optimizer_file = format!("optimizer_{:08}.bpk", state.steps);
    write_atomic(&dir.join(&model_file), &weights_bytes(model)?)?;
    let optim_bytes = optim
        .into_bytes()
        .map_err(|e| TrainError::invalid("optimizer", format!("cannot serialise: {e:?}")))?;
    write_atomic(&dir.join(&optimizer_file), &optim_bytes)?;
    state.model_file = model_file;
    state.optimizer_file = optimizer_file;
    write_json_atomic(&dir.join("state.json"), state)?;
    // Older files are garbage now that the state names the new ones.
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            let ours = name.starts_with("model_") || name.starts_with("optimizer_");
            if ours && name != state.model_file && name != state.optimizer_file {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    Ok(())
}

/// The net to start from and its configuration.
fn initial_net(
    dataset: &SegDataset,
    config: &SegTrainConfig,
    device: &Device,
) -> Result<(SegNet, SegNetConfig, Vec<String>)> {
    let input = InputSpec {
        width: dataset.width,
        height: dataset.height,
        ..InputSpec::default()
    };
    device.seed(config.seed);
    match &config.from {
        None => {
            let net_config = SegNetConfig {
                classes: dataset.classes.clone(),
                input,
                backbone: config.backbone.clone(),
                refine_widths: config.refine_widths,
                rcus_per_path: config.rcus_per_path,
                crp_stages: config.crp_stages,
            };
            net_config.validate()?;
            let mut net = SegNet::new(&net_config, device);
            if let Some(w) = &config.backbone_weights {
                net.backbone.load_torchvision(w)?;
            }
            Ok((ids_from_paths(net), net_config, vec![]))
        }
        Some(from) => {
            let cfg_path = from.join("seg_net.json");
            let old: SegNetConfig = read_json(&cfg_path)?;
            old.validate()
                .map_err(|e| TrainError::within(&cfg_path, e))?;
            let n_old = old.classes.len();
            if dataset.classes.len() < n_old || dataset.classes[..n_old] != old.classes[..] {
                return Err(TrainError::bad_file(
                    dataset.root.join("classes.json"),
                    format!(
                        "its classes {:?} must begin with the classes of `{}` {:?}, in that order",
                        &dataset.classes[1..],
                        cfg_path.display(),
                        &old.classes[1..]
                    ),
                ));
            }
            if old.input.width != input.width || old.input.height != input.height {
                return Err(TrainError::bad_file(
                    &cfg_path,
                    format!(
                        "the net takes {}×{}, the dataset's scenes are {}×{}",
                        old.input.width, old.input.height, input.width, input.height
                    ),
                ));
            }
            let mut net = ids_from_paths(SegNet::new(&old, device));
            load_weights(&mut net, &from.join("seg.safetensors"))?;
            let net = ids_from_paths(net.grow_classes(dataset.classes.len(), device)?);
            let new_classes = dataset.classes[n_old..].to_vec();
            let net_config = SegNetConfig {
                classes: dataset.classes.clone(),
                ..old
            };
            Ok((net, net_config, new_classes))
        }
    }
}

/// Seconds a time budget of `budget_s` keeps for its last validation on `final_scenes` scenes,
/// from a validation that took `seconds` on `scenes`: at the same rate, at most half the budget
/// (0 when nothing was measured).
pub fn final_validation_reserve(
    budget_s: f64,
    seconds: f64,
    scenes: usize,
    final_scenes: usize,
) -> f64 {
    if scenes == 0 || !seconds.is_finite() || seconds <= 0.0 {
        return 0.0;
    }
    (seconds / scenes as f64 * final_scenes as f64).min(budget_s / 2.0)
}

/// Trains on the dataset at `dataset_dir` into `out` (see the module docs).
pub fn train_seg(
    dataset_dir: &Path,
    out: &Path,
    config: &SegTrainConfig,
    progress: &dyn Progress,
) -> Result<SegReport> {
    // A training step allocates and frees hundreds of MB (`crate::memory`).
    crate::memory::keep_freed_memory();
    if config.batch == 0 || config.batch > 256 {
        return Err(TrainError::invalid("batch", "must be 1 ..= 256"));
    }
    if !(config.learning_rate > 0.0 && config.learning_rate < 1.0) {
        return Err(TrainError::invalid("learning_rate", "must be in (0, 1)"));
    }
    if config.epochs == Some(0) || config.minutes.is_some_and(|m| m.is_nan() || m <= 0.0) {
        return Err(TrainError::invalid("epochs / minutes", "must be positive"));
    }
    if !(0.0..=1.0).contains(&config.old_share) {
        return Err(TrainError::invalid("old_share", "must be in [0, 1]"));
    }
    if config.freeze_backbone && config.from.is_none() && config.backbone_weights.is_none() {
        return Err(TrainError::invalid(
            "freeze_backbone",
            "needs a trained backbone to keep: --from NETS_DIR or --backbone-weights",
        ));
    }
    let dataset = SegDataset::open(dataset_dir)?;
    let dataset_abs = std::fs::canonicalize(dataset_dir)
        .map_err(|e| TrainError::file("resolve", dataset_dir, e))?;
    let (device, infer_device) = devices();
    let (mut model, net_config, new_classes) = initial_net(&dataset, config, &device)?;
    let classes = net_config.classes.len();
    let input = net_config.input.clone();

    // The scenes of every epoch.
    let train_indices: Vec<usize> = (0..dataset.train.len())
        .filter(|&i| {
            if config.from.is_none() {
                return true;
            }
            let new_from = classes - new_classes.len();
            let has_new = dataset.train[i]
                .present
                .iter()
                .any(|&c| usize::from(c) >= new_from);
            has_new || unit_hash(config.seed, i) < config.old_share
        })
        .collect();
    if train_indices.len() < config.batch {
        return Err(TrainError::invalid(
            "batch",
            format!(
                "{} training scenes for batches of {}",
                train_indices.len(),
                config.batch
            ),
        ));
    }
    let batches_per_epoch = train_indices.len() / config.batch;
    let (max_epochs, max_seconds) = match (config.epochs, config.minutes) {
        (None, None) => (None, Some(DEFAULT_MINUTES * 60.0)),
        (e, m) => (e, m.map(|m| m * 60.0)),
    };

    let hard_pixels = config.hard_pixels;
    if let Some(h) = hard_pixels {
        h.check()
            .map_err(|e| TrainError::invalid("hard_pixels", e))?;
    }
    if let Some(crop) = &config.augment.crop {
        crop.check(input.width, input.height)
            .map_err(|e| TrainError::invalid("crop", e))?;
    }
    std::fs::create_dir_all(out).map_err(|e| TrainError::file("create", out, e))?;
    let ckpt_dir = out.join("checkpoint");
    let identity = RunIdentity {
        dataset: dataset_abs,
        net: net_config.clone(),
        seed: config.seed,
        batch: config.batch,
        learning_rate: config.learning_rate,
        augment: config.augment.clone(),
        from: config
            .from
            .as_ref()
            .map(|p| std::fs::canonicalize(p).unwrap_or_else(|_| p.clone())),
        old_share: config.old_share,
        backbone_weights: config.backbone_weights.clone(),
        freeze_backbone: config.freeze_backbone,
        hard_pixels,
        probe_steps: if new_classes.is_empty() {
            0
        } else {
            config.probe_steps
        },
    };
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let state_path = ckpt_dir.join("state.json");
    let mut state = if state_path.is_file() {
        let state: TrainState = read_json(&state_path)?;
        if state.version != STATE_VERSION {
            return Err(TrainError::bad_file(
                &state_path,
                format!(
                    "checkpoint version {}, expected {STATE_VERSION}",
                    state.version
                ),
            ));
        }
        if state.identity != identity {
            return Err(TrainError::bad_file(
                &state_path,
                "a checkpoint of another training (dataset, classes, architecture, seed or options differ): choose another --out or remove the checkpoint",
            ));
        }
        load_weights(&mut model, &ckpt_dir.join(&state.model_file))?;
        let opt_path = ckpt_dir.join(&state.optimizer_file);
        optim = optim
            .from_bytes(Bytes::from_bytes_vec(read_bytes(&opt_path)?))
            .map_err(|e| {
                TrainError::bad_file(&opt_path, format!("not an optimizer state: {e:?}"))
            })?;
        progress.note(&format!(
            "resuming from {} (epoch {}, step {}, {:.0} s trained)",
            state_path.display(),
            state.epoch,
            state.steps,
            state.train_seconds
        ));
        state
    } else {
        TrainState {
            version: STATE_VERSION,
            identity,
            epoch: 0,
            batch_in_epoch: 0,
            steps: 0,
            images: 0,
            step_seconds: 0.0,
            train_seconds: 0.0,
            curve: Curve::default(),
            model_file: String::new(),
            optimizer_file: String::new(),
            probe: None,
        }
    };

    // The crop's focus: the new classes under `--from`, every object class otherwise.
    let focus_from = if new_classes.is_empty() {
        1
    } else {
        u8::try_from(classes - new_classes.len()).unwrap_or(1)
    };
    let weights = class_weights(&dataset.train_pixels);
    progress.note(&format!("class weights of the loss: {weights:.2?}"));
    let train_scenes = Arc::new(dataset.train.clone());
    let val_scenes = Arc::new(dataset.val.clone());
    // Under a time budget the last validation (on the report's scenes) comes after the last
    // step and counts in the budget: the steps stop that much early, as the validations so far
    // measured it (at most half the budget, so a short one still trains).
    let final_val_scenes = config
        .val_limit
        .map_or(dataset.val.len(), |l| l.min(dataset.val.len()));
    let reserve = std::cell::Cell::new(0.0f64);
    let measured = |seconds: f64, scenes: usize| {
        if let Some(m) = max_seconds {
            reserve.set(final_validation_reserve(
                m,
                seconds,
                scenes,
                final_val_scenes,
            ));
        }
    };
    let budget_spent = |s: &TrainState| {
        max_epochs.is_some_and(|e| s.epoch >= e)
            || max_seconds.is_some_and(|m| s.train_seconds + reserve.get() >= m)
    };
    let progress_of = |s: &TrainState| {
        let by_epochs = max_epochs.map_or(0.0, |e| {
            (s.epoch as f64 + s.batch_in_epoch as f64 / batches_per_epoch as f64) / e as f64
        });
        let by_time = max_seconds.map_or(0.0, |m| s.train_seconds / m);
        by_epochs.max(by_time)
    };
    let progress_limit = match (config.val_limit, config.progress_val_scenes) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let validate = |model: &SegNet, limit: Option<usize>| -> Result<Evaluation> {
        if val_scenes.is_empty() {
            return Err(TrainError::bad_file(
                dataset.root.join("summary.json"),
                "no validation scenes",
            ));
        }
        let valid = model.valid();
        evaluate(
            &valid,
            &val_scenes,
            &input,
            classes,
            config.loader_threads,
            limit,
            &infer_device,
        )
        .map_err(|e| TrainError::within(dataset.root.join("seg").join("val"), e))
    };

    // The last validation: its step, and whether it ran on the final validation's scenes.
    let mut last_eval: Option<(u64, Evaluation, bool)> = None;
    if state.steps == 0 && state.curve.validations.is_empty() {
        // Where the net starts (for `--from`: what it already knows).
        let t = Instant::now();
        let eval = validate(&model, progress_limit)?;
        let seconds = t.elapsed().as_secs_f64();
        state.train_seconds += seconds;
        measured(seconds, eval.scenes);
        state.curve.validations.push(EpochPoint {
            epoch: 0.0,
            steps: 0,
            seconds: state.train_seconds,
            train_loss: None,
            val_miou: eval.uninformed.miou(),
            val_miou_informed: eval.informed.miou(),
            val_scenes: eval.scenes,
        });
        progress.note(&format!(
            "before training: val mIoU {:.4} (informed {:.4}, {} scenes)",
            eval.uninformed.miou(),
            eval.informed.miou(),
            eval.scenes
        ));
        last_eval = Some((0, eval, progress_limit == config.val_limit));
    }
    if state.steps == 0 && state.identity.probe_steps > 0 {
        let t = Instant::now();
        let probe = Probe {
            steps: state.identity.probe_steps,
            batches: PROBE_BATCHES,
            learning_rate: PROBE_LEARNING_RATE,
        };
        let spec = LoaderSpec {
            scenes: train_scenes.clone(),
            input: input.clone(),
            classes,
            augment: Some((config.augment.clone(), config.seed ^ 0x9b0b_e000)),
            focus_from,
            threads: config.loader_threads,
            depth: config.batch,
        };
        let order = epoch_order(&train_indices, config.seed ^ 0x9b0b_e000, 0);
        let take = (probe.batches * config.batch).min(order.len());
        let loader = Loader::spawn(&spec, order[..take].to_vec());
        let (classifier, before, after) = probe.run(
            &model,
            loader,
            config.batch,
            &weights,
            hard_pixels,
            (&device, &infer_device),
        )?;
        model.classifier = classifier;
        let seconds = t.elapsed().as_secs_f64();
        state.train_seconds += seconds;
        progress.note(&format!(
            "linear probe of the classifier: {} steps on {take} cached windows, loss {before:.4} -> {after:.4}, {seconds:.1} s",
            probe.steps
        ));
        state.probe = Some(ProbeReport {
            steps: probe.steps,
            windows: take,
            loss_before: before,
            loss_after: after,
            seconds,
        });
    }
    let mut loss_since = (0.0f64, 0u64);
    let mut loss_window = (0.0f64, 0u64);
    let mut since_checkpoint = Instant::now();
    while !budget_spent(&state) {
        let epoch = state.epoch;
        let order = epoch_order(&train_indices, config.seed, epoch);
        let skip = state.batch_in_epoch * config.batch;
        let spec = LoaderSpec {
            scenes: train_scenes.clone(),
            input: input.clone(),
            classes,
            augment: Some((
                config.augment.clone(),
                config.seed ^ (u64::from(epoch) << 40),
            )),
            focus_from,
            threads: config.loader_threads,
            depth: config.batch,
        };
        let mut loader = Loader::spawn(
            &spec,
            order[skip..batches_per_epoch * config.batch].to_vec(),
        );
        progress.stage(
            &format!("epoch {}", epoch + 1),
            (batches_per_epoch - state.batch_in_epoch) as u64,
        );
        let mut stopped_early = false;
        while state.batch_in_epoch < batches_per_epoch {
            let t = Instant::now();
            let mut batch = Vec::with_capacity(config.batch);
            for s in loader.by_ref().take(config.batch) {
                batch.push(s?);
            }
            let (x, y, valid) = batch_tensors(&batch, true, Some(&weights), &device);
            let logits = if config.freeze_backbone {
                model.coarse_logits_frozen_backbone(x)
            } else {
                model.coarse_logits(x)
            };
            let (loss, loss_value) = cross_entropy(logits, y, valid, hard_pixels);
            if !loss_value.is_finite() {
                return Err(TrainError::invalid(
                    "training",
                    format!(
                        "the loss became {loss_value} at step {} (lower --learning-rate?)",
                        state.steps
                    ),
                ));
            }
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            let lr = learning_rate(config.learning_rate, state.steps, progress_of(&state));
            model = optim.step(lr, model, grads);
            let dt = t.elapsed().as_secs_f64();
            state.steps += 1;
            state.images += batch.len() as u64;
            state.batch_in_epoch += 1;
            state.step_seconds += dt;
            state.train_seconds += dt;
            loss_since.0 += loss_value;
            loss_since.1 += 1;
            loss_window.0 += loss_value;
            loss_window.1 += 1;
            if loss_window.1 >= 10 || state.batch_in_epoch == batches_per_epoch {
                state
                    .curve
                    .loss
                    .push((state.train_seconds, loss_window.0 / loss_window.1 as f64));
                loss_window = (0.0, 0);
            }
            progress.advance(1);
            if budget_spent(&state) {
                stopped_early = state.batch_in_epoch < batches_per_epoch;
                break;
            }
            if since_checkpoint.elapsed().as_secs_f64() >= config.checkpoint_every_s {
                save_checkpoint(&ckpt_dir, &mut state, &model, &optim)?;
                since_checkpoint = Instant::now();
            }
        }
        drop(loader);
        if state.batch_in_epoch >= batches_per_epoch {
            state.epoch += 1;
            state.batch_in_epoch = 0;
        }
        // The last validation of the run scores on the report's scenes, the others on fewer.
        let last = stopped_early || budget_spent(&state);
        let since_validation =
            state.train_seconds - state.curve.validations.last().map_or(0.0, |p| p.seconds);
        if !last
            && config
                .progress_val_every_s
                .is_some_and(|s| since_validation < s)
        {
            continue;
        }
        let limit = if last {
            config.val_limit
        } else {
            progress_limit
        };
        let t = Instant::now();
        let eval = validate(&model, limit)?;
        let seconds = t.elapsed().as_secs_f64();
        state.train_seconds += seconds;
        measured(seconds, eval.scenes);
        let point = EpochPoint {
            epoch: state.epoch as f64 + state.batch_in_epoch as f64 / batches_per_epoch as f64,
            steps: state.steps,
            seconds: state.train_seconds,
            train_loss: (loss_since.1 > 0).then(|| loss_since.0 / loss_since.1 as f64),
            val_miou: eval.uninformed.miou(),
            val_miou_informed: eval.informed.miou(),
            val_scenes: eval.scenes,
        };
        progress.note(&format!(
            "epoch {:.2}: loss {:.4}, val mIoU {:.4} (informed {:.4}, {} scenes), {:.0} s",
            point.epoch,
            point.train_loss.unwrap_or(f64::NAN),
            point.val_miou,
            point.val_miou_informed,
            point.val_scenes,
            point.seconds
        ));
        state.curve.validations.push(point);
        loss_since = (0.0, 0);
        save_checkpoint(&ckpt_dir, &mut state, &model, &optim)?;
        since_checkpoint = Instant::now();
        last_eval = Some((state.steps, eval, limit == config.val_limit));
        // Once the last validation ran, the reserve it measured anew must not start more steps.
        if last {
            break;
        }
    }

    // The final net: evaluated (again only if the checkpoint's step was not), exported, checked.
    let eval = match last_eval {
        Some((steps, e, true)) if steps == state.steps => e,
        _ => validate(&model, config.val_limit)?,
    };
    let export_start = Instant::now();
    let valid = model.valid();
    let onnx = encode(&valid.export(&net_config)?);
    let export = check_export(&valid, &onnx, &val_scenes, &input, classes, &infer_device)?;
    if export.max_abs_diff > TOLERANCE {
        return Err(TrainError::invalid(
            "export",
            format!(
                "tract and burn differ by {} on the exported net (bug)",
                export.max_abs_diff
            ),
        ));
    }
    write_atomic(&out.join("seg.onnx"), &onnx)?;
    save_weights(&valid, &out.join("seg.safetensors"))?;
    write_json_atomic(&out.join("seg_net.json"), &net_config)?;
    let report = SegReport {
        val_miou: eval.uninformed.miou(),
        val_miou_informed: eval.informed.miou(),
        per_class_iou: per_class(&eval.uninformed, &net_config.classes),
        per_class_iou_informed: per_class(&eval.informed, &net_config.classes),
        absent_classes: (0..classes)
            .filter(|&c| eval.uninformed.iou(c).is_none())
            .map(|c| net_config.classes[c].clone())
            .collect(),
        val_pixel_accuracy: eval.uninformed.pixel_accuracy(),
        val_scenes: eval.scenes,
        train_seconds: state.train_seconds,
        images_per_s: if state.step_seconds > 0.0 {
            state.images as f64 / state.step_seconds
        } else {
            0.0
        },
        epochs: state.epoch as f64 + state.batch_in_epoch as f64 / batches_per_epoch as f64,
        steps: state.steps,
        images: state.images,
        new_classes,
        from: config.from.clone(),
        train_scenes_per_epoch: batches_per_epoch * config.batch,
        parameters: valid.num_params(),
        export,
        export_seconds: 0.0,
        config: config.clone(),
        net: net_config,
        curve: state.curve.clone(),
        probe: state.probe.clone(),
    };
    write_png_atomic(&out.join("seg_curves.png"), &curves_image(&report.curve))?;
    let examples = examples_image(
        &valid,
        &val_scenes,
        &input,
        &report.net.classes,
        &infer_device,
    )?;
    write_png_atomic(&out.join("seg_examples.png"), &examples)?;
    let report = SegReport {
        export_seconds: export_start.elapsed().as_secs_f64(),
        ..report
    };
    write_json_atomic(&out.join("seg_report.json"), &report)?;
    Ok(report)
}

/// burn against tract on the exported bytes, on the first validation scene.
fn check_export(
    net: &SegNet,
    onnx: &[u8],
    scenes: &Arc<Vec<SceneFiles>>,
    input: &InputSpec,
    classes: usize,
    device: &Device,
) -> Result<ExportCheck> {
    let sample = super::data::load_sample(scenes, 0, input, classes, None)?;
    let (x, _, _) = batch_tensors(std::slice::from_ref(&sample), false, None, device);
    let burn = crate::nets::layers::values(net.forward(x), "logits")?;
    let (tract, _) = run_tract(
        onnx,
        &[(
            &sample.image,
            [1, 3, input.height as usize, input.width as usize],
        )],
    )?;
    let (mut a, mut b) = (Vec::new(), Vec::new());
    argmax(&burn, classes, None, &mut a);
    argmax(&tract, classes, None, &mut b);
    let agree = a.iter().zip(&b).filter(|(x, y)| x == y).count();
    Ok(ExportCheck {
        max_abs_diff: max_abs_diff(&burn, &tract),
        argmax_agreement: agree as f64 / a.len().max(1) as f64,
    })
}

/// `seg_examples.png`: the first validation scenes, each as its image, the net's labels
/// over it and the true labels over it, the classes named in a legend.
fn examples_image(
    net: &SegNet,
    scenes: &Arc<Vec<SceneFiles>>,
    input: &InputSpec,
    classes: &[String],
    device: &Device,
) -> Result<image::RgbImage> {
    let (w, h) = (input.width, input.height);
    let n = scenes.len().min(4);
    let legend_h = 12 * classes.len().div_ceil(4) as u32 + 4;
    let mut sheet =
        image::RgbImage::from_pixel(3 * w, n as u32 * h + legend_h, image::Rgb([255, 255, 255]));
    let mut pred = Vec::new();
    for i in 0..n {
        let sample = super::data::load_sample(scenes, i, input, classes.len(), None)?;
        let rgb = image::open(&scenes[i].rgb)
            .map_err(|e| TrainError::image(&scenes[i].rgb, e))?
            .to_rgb8();
        let (x, _, _) = batch_tensors(std::slice::from_ref(&sample), false, None, device);
        let logits = crate::nets::layers::values(net.forward(x), "logits")?;
        argmax(&logits, classes.len(), None, &mut pred);
        for (col, labels) in [(0u32, None), (1, Some(&pred)), (2, Some(&sample.labels))] {
            for y in 0..h {
                for xx in 0..w {
                    let p = rgb.get_pixel(xx, y).0;
                    let v = match labels {
                        Some(l) if l[(y * w + xx) as usize] != 0 => {
                            let c = class_colour(l[(y * w + xx) as usize]);
                            [0, 1, 2].map(|k| ((u16::from(p[k]) + 2 * u16::from(c[k])) / 3) as u8)
                        }
                        Some(_) => p.map(|v| v / 2),
                        None => p,
                    };
                    sheet.put_pixel(col * w + xx, i as u32 * h + y, image::Rgb(v));
                }
            }
        }
    }
    for (k, name) in classes.iter().enumerate().skip(1) {
        let (cx, cy) = (
            ((k - 1) % 4) as i64 * (3 * w as i64 / 4),
            (n as u32 * h) as i64 + 4 + ((k - 1) / 4) as i64 * 12,
        );
        kreisel_hal::draw::fill_rect(
            &mut sheet,
            cx + 2,
            cy,
            cx + 10,
            cy + 8,
            class_colour(k as u8),
        );
        kreisel_hal::draw::text(&mut sheet, cx + 14, cy + 1, name, [0, 0, 0], 1);
    }
    Ok(sheet)
}

/// The learning-curve PNG of `curve`.
pub fn curves_image(curve: &Curve) -> image::RgbImage {
    let val: Vec<(f64, f64)> = curve
        .validations
        .iter()
        .map(|p| (p.seconds, p.val_miou))
        .collect();
    let informed: Vec<(f64, f64)> = curve
        .validations
        .iter()
        .map(|p| (p.seconds, p.val_miou_informed))
        .collect();
    render(&[
        Panel {
            title: "training loss",
            x_label: "training seconds",
            y_range: None,
            series: vec![Series {
                name: "cross-entropy",
                colour: [200, 40, 40],
                points: &curve.loss,
            }],
        },
        Panel {
            title: "validation mean IoU",
            x_label: "training seconds",
            y_range: Some((0.0, 1.0)),
            series: vec![
                Series {
                    name: "uninformed",
                    colour: [30, 90, 200],
                    points: &val,
                },
                Series {
                    name: "informed",
                    colour: [30, 160, 60],
                    points: &informed,
                },
            ],
        },
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_last_validation_is_reserved_at_the_measured_rate_within_half_the_budget() {
        // 64 scenes in 2 s, the last validation on 256: 8 s kept of a 225-s budget.
        assert!((final_validation_reserve(225.0, 2.0, 64, 256) - 8.0).abs() < 1e-12);
        // A validation slower than half the budget leaves the other half to training.
        assert_eq!(final_validation_reserve(10.0, 20.0, 4, 4), 5.0);
        // Nothing measured: nothing kept.
        assert_eq!(final_validation_reserve(225.0, 2.0, 0, 256), 0.0);
        assert_eq!(final_validation_reserve(225.0, f64::NAN, 64, 256), 0.0);
    }

    #[test]
    fn rare_classes_weigh_more_and_absent_ones_are_neutral() {
        let w = class_weights(&[900, 50, 25, 25, 0]);
        assert!(w[0] < 0.3 && w[0] >= 0.05, "{w:?}");
        // The median frequency (0.05, class 1) weighs 1; rarer classes more.
        assert!((w[1] - 1.0).abs() < 1e-6 && w[2] > w[1], "{w:?}");
        assert_eq!(w[4], 1.0);
    }

    #[test]
    fn hard_pixels_keep_the_unsure_ones_and_at_least_their_share() {
        let hard = HardPixels {
            probability: 0.7,
            min_share: 0.25,
        };
        // Probabilities of the true class; pixel 5 is not counted (weight 0).
        let p = [0.99f32, 0.5, 0.95, 0.2, 0.9, 0.01, 0.8, 0.6];
        let logp: Vec<f32> = p.iter().map(|p| p.ln()).collect();
        let w = [1.0f32, 2.0, 1.0, 0.5, 1.0, 0.0, 1.0, 1.0];
        // Three counted pixels are under 0.7 (more than a quarter of seven): those stay,
        // with their class weights.
        assert_eq!(
            hard.weights(&logp, &w),
            vec![0.0, 2.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0]
        );
        // A net sure of everything still learns from its least sure quarter (2 of 7).
        let sure = [0.99f32, 0.98, 0.97, 0.9, 0.95, 0.01, 0.999, 0.96];
        let logp: Vec<f32> = sure.iter().map(|p| p.ln()).collect();
        assert_eq!(
            hard.weights(&logp, &w),
            vec![0.0, 0.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0]
        );
        // Ties at the k-th value all stay; nothing counted gives the weights back.
        let tied = [0.9f32.ln(); 4];
        assert_eq!(hard.weights(&tied, &[1.0; 4]), vec![1.0; 4]);
        assert_eq!(hard.weights(&tied, &[0.0; 4]), vec![0.0; 4]);
        let all = HardPixels {
            probability: 1.0,
            min_share: 0.0,
        };
        let logp: Vec<f32> = p.iter().map(|p| p.ln()).collect();
        assert_eq!(all.weights(&logp, &w)[..5], [1.0, 2.0, 1.0, 0.5, 1.0]);
        // The command line's form.
        assert_eq!(
            " 0.7, 0.25".parse::<HardPixels>(),
            Ok(HardPixels::default())
        );
        for bad in ["0.7", "0.7,x", "1.5,0.25", "0,0.25", "0.7,1.5", "off"] {
            let e = bad.parse::<HardPixels>().unwrap_err();
            assert!(e.contains(bad), "{bad}: {e}");
        }
    }
    #[test]
    fn coarse_labels_take_the_majority_and_round_up_the_size() {
        let input = InputSpec {
            width: 10,
            height: 6,
            ..InputSpec::default()
        };
        assert_eq!(coarse_size(&input), [2, 3]);
        // 10 × 6: left block mostly 1, right edge block (2 columns) all 2, bottom row ignored.
        let mut l = vec![0u8; 60];
        for y in 0..4 {
            for x in 0..3 {
                l[y * 10 + x] = 1;
            }
            l[y * 10 + 8] = 2;
            l[y * 10 + 9] = 2;
        }
        for x in 0..10 {
            l[4 * 10 + x] = IGNORE_ID;
            l[5 * 10 + x] = IGNORE_ID;
        }
        let c = coarse_labels(&l, 10, 6, [2, 3]);
        assert_eq!(c, vec![1, 0, 2, IGNORE_ID, IGNORE_ID, IGNORE_ID]);
    }

    #[test]
    fn coarse_labels_match_a_full_vote_count_on_ragged_mixed_labels() {
        // The reference: count all 256 labels per block, the most votes, the smallest id.
        let reference = |labels: &[u8], w: usize, h: usize, [ch, cw]: [usize; 2]| {
            let mut out = vec![IGNORE_ID; ch * cw];
            for cy in 0..ch {
                for cx in 0..cw {
                    let mut votes = [0u32; 256];
                    for y in cy * 4..((cy + 1) * 4).min(h) {
                        for x in cx * 4..((cx + 1) * 4).min(w) {
                            votes[usize::from(labels[y * w + x])] += 1;
                        }
                    }
                    votes[usize::from(IGNORE_ID)] = 0;
                    let n = *votes.iter().max().unwrap();
                    if n > 0 {
                        out[cy * cw + cx] = votes.iter().position(|&v| v == n).unwrap() as u8;
                    }
                }
            }
            out
        };
        let (w, h): (usize, usize) = (23, 14);
        let mut state = 12345u32;
        let l: Vec<u8> = (0..w * h)
            .map(|_| {
                state = state.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                match (state >> 16) % 9 {
                    0 => IGNORE_ID,
                    k => (k % 4) as u8,
                }
            })
            .collect();
        let size = [h.div_ceil(4), w.div_ceil(4)];
        let got = coarse_labels(&l, w, h, size);
        assert_eq!(got, reference(&l, w, h, size));
    }
}
