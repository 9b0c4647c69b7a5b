//! `kreisel`: the workstation command line. Thin: it parses arguments, calls the crates and
//! prints. Nothing a test needs lives here.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use kreisel::workstation::RigChoice;
use kreisel_capture::calibration::rotation::{calibrate_capture, calibrate_rig, RotationConfig};
use kreisel_capture::session::{run_capture, CalibrationSource, CaptureConfig, Progress};
use kreisel_hal::board::BoardLayout;
use kreisel_hal::capture::CaptureFolder;
use kreisel_hal::clock::Clock;
use kreisel_hal::device::Turntable;
use kreisel_models::pose::CropBackground;
use kreisel_sim::rig::{SimRig, SimRigConfig};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "kreisel",
    version,
    about = "Teach a robot a new object: capture, train, perceive"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The capture rig: cameras, turntable, capture sessions.
    #[command(subcommand)]
    Rig(RigCommand),
    /// The offline trainer: object models, (later) synthetic data and networks.
    #[command(subcommand)]
    Train(TrainCommand),
    /// Score the runtime (`kreisel-perceive`'s pipeline) on freshly rendered bin scenes
    /// holding the given objects: `DIR/eval.json` (mIoU uninformed and informed, per class IoU,
    /// instance recall, pose figures) and `DIR/eval_examples.png`.
    Eval(EvalArgs),
    /// The thesis's scenario on the simulated rig: known objects learnt, new objects captured
    /// and onboarded, the runtime scored on fresh bin scenes holding both; one table of stage
    /// times and figures, `DIR/summary.json`.
    Demo(DemoArgs),
    /// New objects learnt onto trained nets: object models of their captures, data of old and
    /// new objects, segmentation grown, pose blocks retained and copied, nets deployed into
    /// `--out` (`onboard.json` reports the time from the last captured frame to deployed nets).
    Onboard(OnboardArgs),
    /// The default nets (`models/zoo`).
    #[command(subcommand)]
    Zoo(ZooCommand),
    /// The operator's web page over a data folder: devices, captures (start, pause, resume),
    /// background subtraction, alignment, training curves, perception overlays. Serves on
    /// 127.0.0.1 and prints the URL; only `--data` is reachable from it.
    Console(ConsoleArgs),
}

#[derive(Args)]
struct ConsoleArgs {
    /// The data folder (captures, object models, nets, outputs); nothing outside it is read or
    /// written.
    #[arg(long)]
    data: PathBuf,
    /// Port on 127.0.0.1 (0: any free one).
    #[arg(long, default_value_t = 7878)]
    port: u16,
    /// Address to bind; anything but a loopback address exposes the rig to the network.
    #[arg(long, default_value = "127.0.0.1")]
    bind: std::net::IpAddr,
    /// Drive the simulated rig (SR300, D3400 and turntable firmware on a pseudo-terminal).
    #[arg(long)]
    sim: bool,
    /// Width of the simulated DSLR stills.
    #[arg(long, default_value_t = 1200)]
    still_width: u32,
    /// Run the simulated clock at this multiple of real time (default: as fast as possible).
    #[arg(long)]
    sim_speed: Option<f64>,
    #[command(flatten)]
    devices: RealRigArgs,
}

#[derive(Subcommand)]
enum ZooCommand {
    /// Make a zoo from nothing on the simulated rig: capture and model the known objects,
    /// train both nets, score them on fresh bin scenes, write the nets and their card
    /// (`card.json`, `CARD.md`). `kreisel zoo make --out models/zoo` made the shipped one.
    Make(ZooMakeArgs),
    /// Check a zoo's files against its card (sizes and sha256) and print the card's figures.
    Check(ZooCheckArgs),
}

#[derive(Args)]
struct ZooMakeArgs {
    /// The zoo folder (nets, card.json, CARD.md).
    #[arg(long)]
    out: PathBuf,
    /// Work folder (captures, object models, dataset, checkpoints; a rerun resumes there).
    /// Default: `kreisel-zoo-SEED` in the system's temporary folder.
    #[arg(long)]
    work: Option<PathBuf>,
    /// The known objects (procedural names or object / OBJ files).
    #[arg(long, value_delimiter = ',')]
    known: Vec<String>,
    #[command(flatten)]
    learn: LearnArgs,
}

/// What every learning command takes.
#[derive(Args)]
struct LearnArgs {
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Small sizes (for tests).
    #[arg(long)]
    quick: bool,
    /// Folders of background photos for the synthetic scenes.
    #[arg(long)]
    backgrounds: Vec<PathBuf>,
}

#[derive(Args)]
struct ZooCheckArgs {
    /// The zoo folder (default: the shipped `models/zoo`).
    dir: Option<PathBuf>,
}

#[derive(Args)]
struct OnboardArgs {
    /// The nets to start from (a zoo or an earlier onboarding's `--out`).
    #[arg(long)]
    models: PathBuf,
    /// Object model folders of every class the nets know.
    #[arg(long, num_args = 1.., required = true)]
    objects: Vec<PathBuf>,
    /// Finished capture folders of the new objects.
    #[arg(long, num_args = 1..)]
    new: Vec<PathBuf>,
    /// Where the onboarded nets go (and the work: object models, dataset, checkpoints).
    #[arg(long)]
    out: PathBuf,
    /// Pick up the capture folders in DIR as they complete (the rig may still be capturing).
    #[arg(long)]
    watch: Option<PathBuf>,
    /// With --watch: start training once this many new captures are in.
    #[arg(long)]
    expect: Option<usize>,
    /// With --watch and no --expect: seconds without change before the captures count as all
    /// there.
    #[arg(long, default_value_t = 10.0)]
    settle: f64,
    /// Segmentation time budget, minutes (default 3.75).
    #[arg(long)]
    seg_minutes: Option<f64>,
    /// Share of the old objects' scenes and pose samples (those without a new object) each
    /// epoch also takes (default 0.25).
    #[arg(long)]
    old_share: Option<f64>,
    #[command(flatten)]
    learn: LearnArgs,
}

#[derive(Args)]
struct DemoArgs {
    /// Output folder (captures, models, datasets, nets, eval, summary.json).
    #[arg(long)]
    out: PathBuf,
    /// Small sizes (for tests): a few stops, scenes and epochs.
    #[arg(long)]
    quick: bool,
    /// The zoo's objects: with --from-scratch those to learn first (procedural names or object
    /// / OBJ files); otherwise, if given, they must be those of the zoo.
    #[arg(long, value_delimiter = ',')]
    known: Vec<String>,
    /// Objects onboarded onto the known ones (default brush,drill_1).
    #[arg(long, value_delimiter = ',')]
    new: Vec<String>,
    /// Make the zoo here from nothing (as `kreisel zoo make` does) instead of starting from
    /// the shipped one; `--known` then chooses its objects.
    #[arg(long)]
    from_scratch: bool,
    /// The zoo to start from (default: the shipped `models/zoo`).
    #[arg(long)]
    zoo: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Folders of background photos for the synthetic scenes.
    #[arg(long)]
    backgrounds: Vec<PathBuf>,
}

#[derive(Args)]
struct EvalArgs {
    /// The nets folder (`seg.onnx`, and `pose.onnx` when trained).
    #[arg(long)]
    models: PathBuf,
    /// The objects to heap in the bins: procedural names or OBJ / object files, each a class
    /// of the nets.
    #[arg(long, value_delimiter = ',', required = true)]
    objects: Vec<String>,
    /// Number of scenes.
    #[arg(long, default_value_t = 20)]
    bins: usize,
    /// Scene stream (use one no training used).
    #[arg(long, default_value_t = 0xE7A1)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
    /// Also write the first N scenes as `DIR/scenes/scene_NNN/{rgb.png, depth.png,
    /// camera.json, truth_labels.png}` (inputs of `kreisel-perceive image`), with the
    /// runtime's labels beside them (`labels.png`, and the net's own `net_labels.png`).
    #[arg(long, default_value_t = 0)]
    save_frames: usize,
    /// Rotations spread over SO(3) the ICP starts from besides the net's pose (`*_icp`).
    #[arg(long, default_value_t = kreisel_trainer::eval::DEFAULT_HYPOTHESES)]
    icp_hypotheses: usize,
    /// Score the net's poses only (no `*_icp` figures).
    #[arg(long)]
    no_icp: bool,
    /// Skip the ICP's last step (the winner's 180° twins and the polish by the score).
    #[arg(long)]
    icp_no_polish: bool,
    /// Keep instances apart that ICP put on the same object.
    #[arg(long)]
    icp_no_join: bool,
    /// No completion of the masks from the refined poses (the labels as the depth edges left
    /// them; with `--edge-band-px 0` too, `miou` is `miou_net`).
    #[arg(long)]
    icp_no_complete: bool,
    #[command(flatten)]
    instances: kreisel_trainer::eval::InstanceFlags,
}

#[derive(Subcommand)]
enum TrainCommand {
    /// Build the object model of a capture: masks, alignment of the sequences, cut-outs,
    /// point cloud; `DIR/report.json` says how good it is.
    Model(ModelArgs),
    /// Synthetic training data from object models: segmentation scenes, pose samples (a BOP
    /// dataset), contact sheets; `DIR/summary.json` counts them per class and split.
    Synth(SynthArgs),
    /// Train the segmentation net (RefineNet) on a dataset of `train synth`; writes
    /// `NETS_DIR/seg.onnx`, `seg_report.json`, `seg_curves.png` and a checkpoint. Rerun the same
    /// command to resume a killed training or to train on to a larger budget.
    Seg(SegArgs),
    /// Train the pose net (thesis chapter 5) on the pose samples of a dataset of `train synth`,
    /// on the features of the segmentation net in `--seg`; writes `NETS_DIR/pose.onnx`,
    /// `pose_report.json` (validation medians per class at the 320-px crop scale),
    /// `pose_curves.png` and the feature cache.
    Pose(PoseArgs),
    /// The thesis's pose experiments (7.1.1–7.1.8) on one dataset: `DIR/report.md` with
    /// Kreisel's numbers beside the thesis's, and the curves as PNG.
    PoseExperiments(PoseExperimentArgs),
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
enum Variant {
    /// One output block for every class.
    Single,
    /// One output block per class.
    Multi,
}

#[derive(Args)]
struct PoseArgs {
    /// The dataset folder (from `kreisel train synth`).
    dataset: PathBuf,
    /// The nets folder holding the trained segmentation net (`seg_net.json`,
    /// `seg.safetensors`) whose features the pose net reads.
    #[arg(long)]
    seg: PathBuf,
    /// Where the pose net goes (may be the --seg folder).
    #[arg(long)]
    out: PathBuf,
    /// Train for at most this many minutes (validation included; default 5 when --epochs is
    /// not given either).
    #[arg(long)]
    minutes: Option<f64>,
    /// Train for at most this many epochs.
    #[arg(long)]
    epochs: Option<u32>,
    /// Output layout: `multi` (a block per class) or `single`.
    #[arg(long, value_enum, default_value = "multi")]
    variant: Variant,
    /// Start from the pose net in this nets folder (its classes must begin the dataset's):
    /// its weights are retained, each new block copied from the old block that fits the new
    /// object's samples best (or the old blocks' mean).
    #[arg(long)]
    from: Option<PathBuf>,
    /// With --from: share of the old classes' samples used per epoch.
    #[arg(long, default_value_t = 0.25)]
    old_share: f64,
    /// Side of the crop the net reads, pixels (errors are reported at 320).
    #[arg(long, default_value_t = 96)]
    input_px: u32,
    /// The segmentation net's refine block whose output the pose head reads: 1 (the last, at
    /// 1/4 of the crop, as the thesis) to 4 (1/32).
    #[arg(long, default_value_t = 1)]
    feature_level: u8,
    /// Output x, y unscaled (pixels of the input crop) instead of in [-1, 1].
    #[arg(long)]
    unscaled: bool,
    /// β of the loss (weighted form: β·xy + (1 − β)·q; inverse form: xy / β + q). Default 0.5
    /// for the weighted form, 100 for the inverse one.
    #[arg(long)]
    beta: Option<f64>,
    /// The loss form of thesis chapter 5 (xy / β + q) instead of 7.1.5's.
    #[arg(long)]
    inverse_loss: bool,
    /// Train on samples without a synthetic occluder only.
    #[arg(long)]
    no_occlusion: bool,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Samples per step.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Adam's learning rate (decayed over the budget).
    #[arg(long, default_value_t = 1e-3)]
    learning_rate: f64,
    /// After the head: epochs training the feature extractor and the head together, end to
    /// end on the crops (the extractor then is the pose net's own, in `pose.onnx` and
    /// `pose_features.safetensors`), on top of the head's --minutes / --epochs; about 9× the
    /// head's time per epoch. 0: the segmentation net's features as they are.
    #[arg(long, default_value_t = 0)]
    fine_tune_epochs: u32,
    /// Adam's peak learning rate of the fine-tuning.
    #[arg(long, default_value_t = 3e-4)]
    fine_tune_learning_rate: f64,
    /// Feed the crops as they are, not turned upright by their mask's orientation first (the
    /// net then learns the in-plane rotation itself, as the thesis's did; for comparing).
    #[arg(long)]
    no_upright: bool,
    /// Show the crops' pixels outside the object's mask pushed towards red, as the thesis did,
    /// instead of one flat colour (for comparing: the head then learns the samples'
    /// surroundings). With --from, that net's choice holds.
    #[arg(long)]
    pushed_background: bool,
    /// Hold the last M in-plane samples of every captured training view out of training and
    /// score them apart (`seen_views` in the report): the thesis's split, whose validation
    /// drew from the frames it trained on, beside the held-out views of the main figures
    #[arg(long, default_value_t = 0)]
    seen_view_samples: u32,
    /// Compute threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Args)]
struct PoseExperimentArgs {
    /// The dataset folder (from `kreisel train synth`).
    dataset: PathBuf,
    /// The nets folder holding the trained segmentation net.
    #[arg(long)]
    seg: PathBuf,
    /// Where the report, the curves and each experiment's runs go.
    #[arg(long)]
    out: PathBuf,
    /// Epochs of each training run.
    #[arg(long, default_value_t = 12)]
    epochs: u32,
    /// Side of the crop the nets read, pixels.
    #[arg(long, default_value_t = 96)]
    input_px: u32,
    /// The refine block the heads read (1: the last).
    #[arg(long, default_value_t = 1)]
    feature_level: u8,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Samples per step.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Run only these experiments (comma-separated: blocks, occlusion, orientations, scaling,
    /// unseen, invariance, retain); all by default.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

#[derive(Args)]
struct SegArgs {
    /// The dataset folder (from `kreisel train synth`).
    dataset: PathBuf,
    /// Where the nets go.
    #[arg(long)]
    out: PathBuf,
    /// Train for at most this many minutes (the validations included, the last one too; the
    /// export's few seconds follow; default 15 when --epochs is not given either).
    #[arg(long)]
    minutes: Option<f64>,
    /// Train for at most this many epochs.
    #[arg(long)]
    epochs: Option<u32>,
    /// Grow the segmentation net in this nets folder for the dataset's new classes (its classes
    /// must be the dataset's first ones) instead of starting from nothing.
    #[arg(long)]
    from: Option<PathBuf>,
    /// With --from: share of the scenes without a new class used per epoch.
    #[arg(long, default_value_t = 0.25)]
    old_share: f64,
    /// Seed of the initialisation, the order and the augmentation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Images per step.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Adam's learning rate (decayed over the budget).
    #[arg(long, default_value_t = 2e-3)]
    learning_rate: f64,
    /// Backbone weights in torchvision's ResNet layout (.pth or .safetensors); needs
    /// --backbone resnet18.
    #[arg(long)]
    backbone_weights: Option<PathBuf>,
    /// Backbone: `light` (the default for two cores) or `resnet18`.
    #[arg(long, default_value = "light")]
    backbone: String,
    /// Validate on at most this many scenes.
    #[arg(long)]
    val_limit: Option<usize>,
    /// Validations before the final one (the curve's points) on at most this many scenes:
    /// under --minutes they are time taken from training.
    #[arg(long, value_name = "N")]
    progress_val_scenes: Option<usize>,
    /// Validations before the final one at least SECONDS of training apart (an epoch ending
    /// sooner ends without one; default: after every epoch).
    #[arg(long, value_name = "SECONDS")]
    progress_val_every: Option<f64>,
    /// Keep the backbone as it is (with --from: the starting net's; running batch-norm
    /// statistics) and train the refinement and the classifier only: no gradients through the
    /// backbone, so each step is cheaper.
    #[arg(long)]
    freeze_backbone: bool,
    /// Bootstrapped cross-entropy: only pixels whose true class gets less than PROBABILITY
    /// enter the loss, but at least the SHARE of them the net is least sure of
    /// (`PROBABILITY,SHARE`), or `off` for the plain cross-entropy over all pixels.
    #[arg(long, default_value = "0.7,0.25")]
    hard_pixels: String,
    /// With --from: train the grown classifier alone for STEPS on the starting net's features
    /// before the whole net trains (a linear probe, then fine-tuning); 0 skips it.
    #[arg(long, default_value_t = 0, value_name = "STEPS")]
    probe_steps: u32,
    /// Train on windows of WIDTHxHEIGHT pixels of each scene instead of the whole frame (the
    /// net applies what it learns to the whole frame): a step costs about the window's share
    /// of the pixels.
    #[arg(long, value_name = "WIDTHxHEIGHT")]
    crop: Option<String>,
    /// With --crop: probability that a window is centred on a pixel of a new class (with
    /// --from) or of any object (without).
    #[arg(long, default_value_t = kreisel_trainer::train::data::Crop::DEFAULT_FOCUS)]
    crop_focus: f64,
    /// Compute threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Args)]
struct SynthArgs {
    /// Object model folders (from `kreisel train model`), one class each, ids 1.. in this order.
    #[arg(required = true)]
    models: Vec<PathBuf>,
    /// Where the dataset goes.
    #[arg(long)]
    out: PathBuf,
    /// Seed of every random choice: the same seed writes the same bytes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Segmentation scenes in all (train + validation).
    #[arg(long, default_value_t = 1000)]
    seg_scenes: u32,
    /// In-plane rotations per captured view for the pose set (the thesis's K: 24, 36, 60).
    #[arg(long, default_value_t = 60)]
    pose_per_view: u32,
    /// Views rendered from each object model's cloud (directions spread over the whole
    /// sphere) added to the captured training views of the pose set, with `--pose-per-view`
    /// samples each: directions between the turntable's stops and beyond its placements.
    #[arg(long, default_value_t = 0)]
    pose_rendered_views: u32,
    /// Views of each object cut from simulated heaps of the object models (their captured
    /// clouds as surfels, lying any way up, seen from the bin camera, hidden in part by their
    /// neighbours) added to the pose set's training views, with `--pose-per-view` samples each.
    #[arg(long, default_value_t = 0)]
    pose_bin_views: u32,
    /// Size of the segmentation scenes, `WIDTHxHEIGHT` pixels: the segmentation net's input, a
    /// whole SR300 frame scaled down (a bare `WIDTH` keeps the SR300's 4:3).
    #[arg(long, default_value = "320x240", value_parser = parse_scene_size)]
    size: (u32, u32),
    /// Side of the pose crops, pixels.
    #[arg(long, default_value_t = 320)]
    pose_size: u32,
    /// Share of each class's captured views held out for validation.
    #[arg(long, default_value_t = 0.2)]
    val_fraction: f64,
    /// Simulated bin scenes rendered as annotated backgrounds.
    #[arg(long, default_value_t = 12)]
    bin_backgrounds: usize,
    /// A folder of extra background photos (PNG/JPEG; may repeat). A photo NAME.png with a
    /// label map NAME.labels.png beside it (8-bit, values named in the folder's labels.json,
    /// e.g. {"1": "drill_1"}) is an annotated scene: its class objects keep their labels.
    #[arg(long)]
    backgrounds: Vec<PathBuf>,
    /// Leave out the built-in CC0 photos.
    #[arg(long)]
    no_built_in_photos: bool,
    /// Procedural objects kept out of the bin-scene backgrounds and the distractors
    /// (comma-separated): classes among them are only pasted, as a newly captured object is.
    #[arg(long, value_delimiter = ',')]
    bin_exclude: Vec<String>,
    /// Heap the procedural objects that are not classes into the bin scenes as unlabelled
    /// clutter too (by default a bin holds the classes only; other objects come as pasted
    /// distractors)
    #[arg(long)]
    bin_clutter: bool,
    /// Object model folders (comma-separated; `kreisel train model`) whose captured clouds are
    /// heaped into the bin-scene backgrounds too, drawn as surfels and labelled with their
    /// class: a captured object shown lying in a bin, as the procedural ones are. A procedural
    /// object of the same name is then left out of the bins.
    #[arg(long, value_delimiter = ',')]
    bin_models: Vec<PathBuf>,
    /// About this share of each bin scene's heap are the --bin-models (0–1, exclusive).
    #[arg(long, default_value_t = 0.5)]
    bin_model_share: f64,
    /// Chance that a pose sample gets a synthetic occluder.
    #[arg(long, default_value_t = 0.5)]
    occlusion: f64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Replace a dataset already in --out.
    #[arg(long)]
    force: bool,
}

#[derive(Args)]
struct ModelArgs {
    /// The capture folder (from `kreisel rig capture`).
    capture: PathBuf,
    /// Where the object model goes.
    #[arg(long)]
    out: PathBuf,
    /// Mask settings (JSON; see trainer/src/mask/settings.rs); default: the capture's own
    /// `mask_settings.json` (written by `kreisel console`) if it has one, else automatic.
    #[arg(long)]
    mask_settings: Option<PathBuf>,
    /// The operator's SR300 threshold (instead of the automatic one).
    #[arg(long)]
    threshold: Option<f32>,
    /// Object shape for the masks: holes (keep holes), convex (convex hull), fill (fill holes).
    #[arg(long, value_enum)]
    shape: Option<ShapeArg>,
    /// The operator's transforms between sequences (JSON: {"seq0_from_seq": {"1": pose}}),
    /// which win over the automatic alignment; default: the capture's own
    /// `alignment_overrides.json` (written by `kreisel console`) if it has one.
    #[arg(long)]
    alignment: Option<PathBuf>,
}

/// `--shape`: how background subtraction shapes an object's mask.
#[derive(Clone, Copy, ValueEnum)]
enum ShapeArg {
    Holes,
    Convex,
    Fill,
}

impl From<ShapeArg> for kreisel_trainer::mask::MaskShape {
    fn from(s: ShapeArg) -> Self {
        match s {
            ShapeArg::Holes => Self::Holes,
            ShapeArg::Convex => Self::Convex,
            ShapeArg::Fill => Self::Fill,
        }
    }
}

#[derive(Subcommand)]
enum RigCommand {
    /// Capture an object: background frame, then sequences × turntable stops.
    Capture(CaptureArgs),
    /// Calibrate the rig from the AprilTag board on the turntable (one full turn).
    Calibrate(CalibrateArgs),
    /// Render one simulated frame (colour, depth, mask PNGs) for a person to look at.
    Render(RenderArgs),
    /// Drive the turntable.
    Turntable(TurntableArgs),
    /// List the devices this build can open.
    Devices(DevicesArgs),
}

#[derive(Args, Clone)]
struct SimArgs {
    /// Use the simulated rig (SR300, D3400 and turntable firmware on a pseudo-terminal).
    #[arg(long)]
    sim: bool,
    /// The object: on the simulated rig a procedural name, an object file (.toml) or an OBJ
    /// (default `epsom_salts`); on a real rig its name, recorded with the capture (required).
    #[arg(long)]
    object: Option<String>,
    /// Seed of the simulated rig.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Width of the simulated DSLR stills (the 6000×4000 sensor is rendered smaller).
    #[arg(long, default_value_t = 1200)]
    still_width: u32,
    /// Run the simulated clock at this multiple of real time (default: as fast as possible).
    #[arg(long)]
    sim_speed: Option<f64>,
}

/// The object a simulated rig shows when `--object` is not given.
const DEFAULT_SIM_OBJECT: &str = "epsom_salts";

impl SimArgs {
    fn config(&self) -> Result<SimRigConfig> {
        let mut config = SimRigConfig {
            seed: self.seed,
            object: self.object_name(),
            clock_speed: self.sim_speed,
            ..SimRigConfig::default()
        };
        if !(64..=6000).contains(&self.still_width) {
            bail!("--still-width {} is not in 64..=6000", self.still_width);
        }
        config.d3400.width = self.still_width;
        Ok(config)
    }

    fn object_name(&self) -> String {
        self.object
            .clone()
            .unwrap_or_else(|| DEFAULT_SIM_OBJECT.to_string())
    }

    fn rig(&self) -> Result<SimRig> {
        SimRig::new(self.config()?).context("starting the simulated rig")
    }

    /// The simulated rig with `--sim`, else the real devices.
    fn choice(&self, devices: &RealRigArgs) -> Result<RigChoice> {
        Ok(if self.sim {
            RigChoice::Sim(Box::new(self.config()?))
        } else {
            RigChoice::Real {
                rgbd: devices.rgbd.clone(),
                still: devices.still.clone(),
                turntable: devices.turntable.clone(),
            }
        })
    }
}

#[derive(Args)]
struct CaptureArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// Placements of the object (a different face up each).
    #[arg(long, default_value_t = 2)]
    sequences: u32,
    /// Turntable stops per placement.
    #[arg(long, default_value_t = 20)]
    stops: u32,
    /// The capture folder.
    #[arg(long)]
    out: PathBuf,
    /// The object's name recorded with the capture (its class name later on). Default: the
    /// object file's `name`, the mesh file's stem, or --object.
    #[arg(long)]
    name: Option<String>,
    /// Overwrite an existing capture in --out.
    #[arg(long)]
    force: bool,
    /// Pairs further apart than this are discarded, milliseconds.
    #[arg(long, default_value_t = 20.0)]
    max_dt_ms: f64,
    /// Wait after each turntable move, milliseconds.
    #[arg(long, default_value_t = 300)]
    settle_ms: u64,
    #[command(flatten)]
    devices: RealRigArgs,
    /// Calibration the poses come from (from `kreisel rig calibrate`). Without it, a simulated
    /// capture calibrates the rig first with one turn of the empty turntable.
    #[arg(long)]
    calibration: Option<PathBuf>,
    #[command(flatten)]
    turn: TurnArgs,
}

/// The devices of a real rig (ignored with --sim).
#[derive(Args, Clone)]
struct RealRigArgs {
    /// RGB-D camera of a real rig.
    #[arg(long, default_value = "realsense:auto")]
    rgbd: String,
    /// Still camera of a real rig.
    #[arg(long, default_value = "gphoto2:auto")]
    still: String,
    /// Turntable of a real rig.
    #[arg(long, default_value = "serial:/dev/ttyUSB0")]
    turntable: String,
}

#[derive(Args, Clone)]
struct TurnArgs {
    /// Tag board file (JSON, tag ids, sizes and positions); default: the rig's nine-tag ring.
    #[arg(long)]
    board: Option<PathBuf>,
    /// Turntable stops of a calibration turn.
    #[arg(long, default_value_t = 24)]
    calibration_stops: u32,
}

impl TurnArgs {
    fn board(&self) -> Result<BoardLayout> {
        match &self.board {
            Some(p) => Ok(BoardLayout::load(p)?),
            None => Ok(BoardLayout::default()),
        }
    }
    fn rotation(&self, settle_ms: u64, max_dt_ms: f64) -> Result<RotationConfig> {
        Ok(RotationConfig {
            stops: self.calibration_stops,
            settle: Duration::from_millis(settle_ms),
            max_dt: duration_ms(max_dt_ms, "--max-dt-ms")?,
        })
    }
}

/// `--size`: `320x240`, or `320` for the SR300's 4:3.
fn parse_scene_size(s: &str) -> std::result::Result<(u32, u32), String> {
    let number = |t: &str| {
        t.trim()
            .parse::<u32>()
            .map_err(|_| format!("`{s}`: expected WIDTHxHEIGHT (e.g. 320x240) or WIDTH"))
    };
    match s.split_once(['x', 'X']) {
        Some((w, h)) => Ok((number(w)?, number(h)?)),
        None => {
            // The contract's aspect-kept input of an SR300 frame (640 × 480).
            let spec = kreisel_models::onnx::InputSpec::for_frame(640, 480, number(s)?)
                .map_err(|e| format!("`{s}`: {e}"))?;
            Ok((spec.width, spec.height))
        }
    }
}

fn duration_ms(ms: f64, flag: &str) -> Result<Duration> {
    Duration::try_from_secs_f64(ms / 1e3)
        .map_err(|_| anyhow::anyhow!("{flag} {ms} is not a duration"))
}

#[derive(Args)]
struct CalibrateArgs {
    #[command(flatten)]
    sim: SimArgs,
    #[command(flatten)]
    turn: TurnArgs,
    /// Calibrate from the stops of a capture folder instead of turning the turntable now.
    #[arg(long)]
    from: Option<PathBuf>,
    /// Where calibration.json and the plots go.
    #[arg(long)]
    out: PathBuf,
    /// Wait after each turntable move, milliseconds.
    #[arg(long, default_value_t = 300)]
    settle_ms: u64,
    /// RGB-D frame and still further apart than this are not paired, milliseconds.
    #[arg(long, default_value_t = 20.0)]
    max_dt_ms: f64,
    #[command(flatten)]
    devices: RealRigArgs,
}

#[derive(Args)]
struct RenderArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// Output folder for the PNGs.
    #[arg(long)]
    out: PathBuf,
    /// Turntable angle, degrees.
    #[arg(long, default_value_t = 0.0)]
    angle_deg: f64,
    /// Placement (sequence) of the object.
    #[arg(long, default_value_t = 0)]
    sequence: u32,
    /// Also render a bin scene: a tote holding this many of the procedural objects (seeded).
    #[arg(long)]
    bin: Option<usize>,
}

#[derive(Args)]
struct TurntableArgs {
    #[command(subcommand)]
    action: TurntableAction,
    /// The turntable (`serial:/dev/ttyUSB0`), or `sim:turntable` for the simulated one.
    #[arg(long, global = true, default_value = "serial:/dev/ttyUSB0")]
    device: String,
}

#[derive(Subcommand)]
enum TurntableAction {
    /// Find the home position (waits for a motion under way first).
    Home,
    /// Turn the shortest way to an absolute angle (homes first if needed).
    Goto {
        /// Degrees; negative values are allowed (`goto -10` is 350°).
        #[arg(allow_negative_numbers = true)]
        angle_deg: f64,
    },
    /// Stop any motion; clears the FAULT state.
    Stop,
    /// Print the state, fault flags, angles and speed.
    Status,
}

#[derive(Args)]
struct DevicesArgs {
    /// Also list the simulated devices.
    #[arg(long)]
    sim: bool,
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("KREISEL_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Rig(RigCommand::Capture(a)) => capture(a),
        Command::Console(a) => console(a),
        Command::Rig(RigCommand::Render(a)) => render(a),
        Command::Rig(RigCommand::Calibrate(a)) => calibrate(a),
        Command::Rig(RigCommand::Turntable(a)) => turntable(a),
        Command::Rig(RigCommand::Devices(a)) => devices(a),
        Command::Train(TrainCommand::Model(a)) => train_model(a),
        Command::Train(TrainCommand::Synth(a)) => train_synth(a),
        Command::Train(TrainCommand::Seg(a)) => train_seg(a),
        Command::Train(TrainCommand::Pose(a)) => train_pose(a),
        Command::Train(TrainCommand::PoseExperiments(a)) => pose_experiments(a),
        Command::Eval(a) => eval(a),
        Command::Demo(a) => demo(a),
        Command::Onboard(a) => onboard(a),
        Command::Zoo(ZooCommand::Make(a)) => zoo_make(a),
        Command::Zoo(ZooCommand::Check(a)) => zoo_check(a),
    }
}

fn demo(a: DemoArgs) -> Result<()> {
    let options = kreisel::demo::DemoOptions {
        out: a.out.clone(),
        quick: a.quick,
        known: a.known,
        new: a.new,
        from_scratch: a.from_scratch,
        zoo: a.zoo,
        seed: a.seed,
        backgrounds: a.backgrounds,
    };
    let s = kreisel::demo::run_demo(&options, &mut |line| eprintln!("{line}"))?;
    println!("{:<40} {:>8}", "stage", "seconds");
    for st in &s.stages {
        println!("{:<40} {:>8.1}", st.name, st.seconds);
    }
    println!(
        "onboarding (last captured frame → deployed ONNX): {:.1} s",
        s.onboarding_seconds
    );
    println!(
        "{:<10} {:>6} {:>9} {:>10} {:>10} {:>10}",
        "group", "mIoU", "recall", "mm (ICP)", "° (ICP)", "ADD(-S)"
    );
    println!(
        "{:<10} {:>6.3}   (the zoo card's, bins of known objects alone)",
        "known/zoo", s.zoo_known_miou
    );
    println!(
        "{:<10} {:>6.3}   (the onboarded nets on the card's bins: {} of the zoo's)",
        "known/kept",
        s.known_on_zoo_scenes_miou,
        s.known_retained
            .map_or("n/a".to_string(), |r| format!("{:.1} %", 100.0 * r))
    );
    for (name, g) in &s.eval.groups {
        println!(
            "{name:<10} {:>6.3} {:>9} {:>10} {:>10} {:>10}",
            g.miou,
            fmt_opt(g.instance_recall),
            fmt_opt(g.pose.median_translation_mm_icp),
            fmt_opt(g.pose.median_rotation_deg_icp),
            fmt_opt(g.pose.add_s_recall_icp)
        );
    }
    println!("wrote {}", a.out.join("summary.json").display());
    Ok(())
}

fn onboard(a: OnboardArgs) -> Result<()> {
    let options = kreisel::onboard::OnboardOptions {
        models: a.models,
        objects: a.objects,
        new: a.new,
        watch: a.watch,
        expect: a.expect,
        settle_s: a.settle,
        out: a.out.clone(),
        seed: a.learn.seed,
        quick: a.learn.quick,
        seg_minutes: a.seg_minutes,
        old_share: a.old_share,
        backgrounds: a.learn.backgrounds,
    };
    let r = kreisel::onboard::onboard(&options, &mut |line| eprintln!("{line}"))?;
    println!(
        "onboarded {} onto {} ({}): last captured frame → deployed nets {:.1} s",
        r.new.join(", "),
        r.known.join(", "),
        r.from.display(),
        r.onboarding_seconds
    );
    if let Some(m) = r.seg_val_miou {
        println!("segmentation validation mIoU (synthetic scenes): {m:.3}");
    }
    println!("wrote {}", a.out.join("onboard.json").display());
    Ok(())
}

fn zoo_make(a: ZooMakeArgs) -> Result<()> {
    let options = kreisel::zoo::ZooOptions {
        out: a.out.clone(),
        work: a
            .work
            .unwrap_or_else(|| std::env::temp_dir().join(format!("kreisel-zoo-{}", a.learn.seed))),
        known: if a.known.is_empty() {
            kreisel::zoo::ZOO_KNOWN
                .iter()
                .map(|s| s.to_string())
                .collect()
        } else {
            a.known
        },
        seed: a.learn.seed,
        quick: a.learn.quick,
        backgrounds: a.learn.backgrounds,
        // The zoo never sees the objects `kreisel demo` teaches it by default.
        unseen: kreisel::demo::DEFAULT_NEW
            .iter()
            .map(|s| s.to_string())
            .collect(),
    };
    let made = kreisel::zoo::make_zoo(&options, &mut |line| eprintln!("{line}"))?;
    print!("{}", kreisel::zoo::card_markdown(&made.zoo.card));
    println!("wrote {}", a.out.join("card.json").display());
    Ok(())
}

fn zoo_check(a: ZooCheckArgs) -> Result<()> {
    let dir = a.dir.unwrap_or_else(kreisel::zoo::shipped_zoo);
    let zoo = kreisel::zoo::load_zoo(&dir)?;
    print!("{}", kreisel::zoo::card_markdown(&zoo.card));
    println!("{}: every file matches its card", dir.display());
    Ok(())
}

fn console(a: ConsoleArgs) -> Result<()> {
    let sim = SimArgs {
        sim: a.sim,
        object: None,
        seed: 0,
        still_width: a.still_width,
        sim_speed: a.sim_speed,
    };
    kreisel::console::serve(kreisel::console::ConsoleOptions {
        data: a.data,
        addr: std::net::SocketAddr::new(a.bind, a.port),
        rig: sim.choice(&a.devices)?,
    })
}

fn capture(a: CaptureArgs) -> Result<()> {
    let object = match (&a.sim.object, a.sim.sim) {
        (Some(name), _) => name.clone(),
        (None, true) => DEFAULT_SIM_OBJECT.to_string(),
        (None, false) => bail!(
            "a real rig needs --object NAME: the object's name is recorded with the capture and becomes its class name"
        ),
    };
    let mut config = CaptureConfig {
        object,
        sequences: a.sequences,
        stops: a.stops,
        max_dt: duration_ms(a.max_dt_ms, "--max-dt-ms")?,
        settle: Duration::from_millis(a.settle_ms),
        force: a.force,
        seed: a.sim.sim.then_some(a.sim.seed),
        calibration: match (&a.calibration, a.sim.sim) {
            (Some(p), _) => CalibrationSource::File(p.clone()),
            (None, true) => CalibrationSource::Turn {
                board: a.turn.board()?,
                rotation: a.turn.rotation(a.settle_ms, a.max_dt_ms)?,
            },
            (None, false) => bail!(
                "a real rig needs --calibration FILE: run `kreisel rig calibrate` after the cameras were last moved"
            ),
        },
        ..CaptureConfig::default()
    };
    let mut open = a.sim.choice(&a.devices)?.open()?;
    // The recorded name is the object's (file stem or object file name), never a path; the
    // path and what loading the object warned about are recorded beside it.
    if let Some(sim) = &open.sim {
        let object = sim.object();
        config.object = object.name.clone();
        config.object_source = object.source.as_ref().map(|p| p.display().to_string());
        config.warnings = object.warnings.clone();
    }
    if let Some(name) = &a.name {
        config.object = name.clone();
    }
    let bar = ProgressBar::new(u64::from(a.sequences * a.stops));
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} capture [{bar:40}] {pos}/{len} stops {msg} ({eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let mut on_progress = |p: &Progress| match p {
        Progress::Calibrating { done, total } => {
            bar.set_message(format!("calibration turn {done}/{total}"));
            bar.tick();
        }
        Progress::Started { total, done } => {
            bar.set_length(u64::from(*total));
            bar.set_position(u64::from(*done));
            if *done > 0 {
                bar.println(format!(
                    "resuming: {done} of {total} stops already captured"
                ));
            }
        }
        Progress::Sequence { sequence } => bar.set_message(format!("sequence {sequence}")),
        Progress::Stop {
            dt_ms, discarded, ..
        } => {
            bar.inc(1);
            if *discarded > 0 {
                bar.println(format!(
                    "{discarded} still(s) discarded, kept pair dt {dt_ms:.1} ms"
                ));
            }
        }
    };
    let summary = run_capture(
        &mut open.rig,
        open.operator.as_mut(),
        &config,
        &a.out,
        &mut on_progress,
    )
    .with_context(|| format!("capture into {}", a.out.display()))?;
    bar.finish_and_clear();
    println!(
        "captured {} pairs ({} discarded, largest kept dt {:.1} ms) into {}",
        summary.matched_pairs,
        summary.discarded_pairs,
        summary.max_kept_dt_ms,
        a.out.join("capture.json").display()
    );
    Ok(())
}

fn render(a: RenderArgs) -> Result<()> {
    if !a.sim.sim {
        bail!("`kreisel rig render` renders the simulated rig: pass --sim");
    }
    let sim = a.sim.rig()?;
    let mut tt = sim.open_turntable()?;
    tt.home()?;
    tt.rotate_to(a.angle_deg.to_radians())?;
    sim.clock().sleep(Duration::from_millis(500));
    sim.place_object(a.sequence);
    let mut written = kreisel_sim::preview::write_preview(&sim, &a.out)?;
    if let Some(count) = a.bin {
        if !(1..=60).contains(&count) {
            bail!("--bin {count} is not in 1..=60");
        }
        written.extend(kreisel_sim::preview::write_bin_preview(
            count, a.sim.seed, &a.out,
        )?);
    }
    for p in written {
        println!("{}", p.display());
    }
    Ok(())
}

fn train_model(a: ModelArgs) -> Result<()> {
    use kreisel_trainer::mask::MaskSettings;
    // The capture's own operator files (from `kreisel console`) first; flags win over them.
    let mut options = kreisel_trainer::object_model::ObjectModelOptions::of_capture(&a.capture)
        .with_context(|| format!("the operator's settings in {}", a.capture.display()))?;
    let mut masks = match &a.mask_settings {
        Some(p) => MaskSettings::load(p)?,
        None => options.masks.clone(),
    };
    if let Some(t) = a.threshold {
        masks.threshold = Some(t);
    }
    if let Some(shape) = a.shape {
        masks.shape = shape.into();
    }
    options.masks = masks;
    if let Some(p) = &a.alignment {
        options.alignment_overrides = Some(p.clone());
    }
    eprintln!("building the object model of {} …", a.capture.display());
    let report = kreisel_trainer::object_model::build_object_model(&a.capture, &a.out, &options)
        .with_context(|| format!("object model of {}", a.capture.display()))?;
    if let Some(m) = &report.mask_iou {
        println!(
            "SR300 mask IoU vs ground truth: median {:.4}, min {:.4} over {} views",
            m.median, m.min, m.views
        );
    }
    if let Some(m) = &report.still_mask_iou {
        println!(
            "D3400 mask IoU vs ground truth: median {:.4}, min {:.4}",
            m.median, m.min
        );
    }
    for s in &report.alignment {
        println!(
            "sequence {}: {:?}, residual {} mm, overlap {:.2}{}{}",
            s.sequence,
            s.status,
            s.residual_rms_mm
                .map(|r| format!("{r:.2}"))
                .unwrap_or_else(|| "-".into()),
            s.overlap,
            match (s.rotation_deg, s.translation_mm) {
                (Some(r), Some(t)) => format!("; vs ground truth {r:.3}° / {t:.2} mm"),
                _ => String::new(),
            },
            s.reason
                .as_ref()
                .map(|r| format!(" ({r})"))
                .unwrap_or_default()
        );
    }
    println!(
        "{} views, {} model points → {}",
        report.views,
        report.model_points,
        a.out.join("report.json").display()
    );
    Ok(())
}

/// indicatif bars for the synthetic-data stages.
struct SynthBars {
    bar: std::sync::Mutex<Option<ProgressBar>>,
}

impl kreisel_trainer::synth::run::Progress for SynthBars {
    fn stage(&self, name: &str, total: u64) {
        let mut slot = self.bar.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(old) = slot.take() {
            old.finish();
        }
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template(&format!(
                "{{spinner}} {name:<20} [{{bar:40}}] {{pos}}/{{len}} ({{per_sec}}, {{eta}})"
            ))
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        *slot = Some(bar);
    }

    fn advance(&self, n: u64) {
        if let Some(bar) = self.bar.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
            bar.inc(n);
        }
    }

    fn note(&self, line: &str) {
        match self.bar.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
            // A hidden bar (stderr not a terminal: a log file) drops what it is told to print.
            Some(bar) if !bar.is_hidden() => bar.println(line),
            _ => eprintln!("{line}"),
        }
    }
}

fn train_seg(a: SegArgs) -> Result<()> {
    use kreisel_trainer::nets::backbone::BackboneConfig;
    use kreisel_trainer::train::data::{Augment, Crop};
    use kreisel_trainer::train::seg::{train_seg, SegTrainConfig};
    let backbone = match a.backbone.as_str() {
        "light" => BackboneConfig::light(),
        "resnet18" => BackboneConfig::resnet18(),
        other => bail!("--backbone {other}: `light` or `resnet18`"),
    };
    let config = SegTrainConfig {
        seed: a.seed,
        epochs: a.epochs,
        minutes: a.minutes,
        batch: a.batch,
        learning_rate: a.learning_rate,
        from: a.from.clone(),
        old_share: a.old_share,
        backbone,
        backbone_weights: a.backbone_weights.clone(),
        val_limit: a.val_limit,
        progress_val_scenes: a.progress_val_scenes,
        progress_val_every_s: a.progress_val_every,
        freeze_backbone: a.freeze_backbone,
        probe_steps: a.probe_steps,
        hard_pixels: match a.hard_pixels.as_str() {
            "off" => None,
            v => Some(
                v.parse()
                    .map_err(|e| anyhow::anyhow!("--hard-pixels {e}"))?,
            ),
        },
        augment: Augment {
            crop: match &a.crop {
                None => None,
                Some(c) => Some(Crop {
                    focus: a.crop_focus,
                    ..c.parse::<Crop>()
                        .map_err(|e| anyhow::anyhow!("--crop {e}"))?
                }),
            },
            ..Augment::default()
        },
        ..SegTrainConfig::default()
    };
    let bars = SynthBars {
        bar: std::sync::Mutex::new(None),
    };
    if let Some(n) = a.threads {
        // burn's CPU backend computes on rayon's global pool.
        rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global()
            .context("--threads: starting the compute pool")?;
    }
    let report = train_seg(&a.dataset, &a.out, &config, &bars)
        .with_context(|| format!("training the segmentation net into {}", a.out.display()))?;
    if let Some(bar) = bars.bar.lock().unwrap_or_else(|e| e.into_inner()).take() {
        bar.finish();
    }
    for (name, iou) in &report.per_class_iou {
        println!("{name:<24} IoU {iou:.4}");
    }
    println!(
        "val mIoU {:.4} (informed {:.4}) after {:.2} epochs, {:.0} s, {:.1} images/s; export: tract within {:.1e} of burn → {}",
        report.val_miou,
        report.val_miou_informed,
        report.epochs,
        report.train_seconds,
        report.images_per_s,
        report.export.max_abs_diff,
        a.out.join("seg.onnx").display()
    );
    Ok(())
}

fn compute_threads(threads: Option<usize>) -> Result<()> {
    if let Some(n) = threads {
        // burn's CPU backend computes on rayon's global pool.
        rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global()
            .context("--threads: starting the compute pool")?;
    }
    Ok(())
}

fn train_pose(a: PoseArgs) -> Result<()> {
    use kreisel_models::pose::{PoseBlocks, XyScaling};
    use kreisel_trainer::train::pose::{train_pose, LossForm, Occlusion, PoseTrainConfig};
    let loss = if a.inverse_loss {
        LossForm::Inverse
    } else {
        LossForm::Weighted
    };
    let config = PoseTrainConfig {
        seed: a.seed,
        epochs: a.epochs,
        minutes: a.minutes,
        batch: a.batch,
        learning_rate: a.learning_rate,
        blocks: match a.variant {
            Variant::Single => PoseBlocks::Single,
            Variant::Multi => PoseBlocks::Multi,
        },
        xy: if a.unscaled {
            XyScaling::Pixels
        } else {
            XyScaling::Unit
        },
        loss,
        beta: a.beta.unwrap_or(match loss {
            LossForm::Weighted => 0.5,
            LossForm::Inverse => 100.0,
        }),
        input_px: a.input_px,
        feature_level: a.feature_level,
        train_occlusion: if a.no_occlusion {
            Occlusion::Without
        } else {
            Occlusion::All
        },
        from: a.from.clone(),
        old_share: a.old_share,
        fine_tune_epochs: a.fine_tune_epochs,
        fine_tune_learning_rate: a.fine_tune_learning_rate,
        upright: !a.no_upright,
        background: if a.pushed_background {
            CropBackground::Pushed
        } else {
            CropBackground::Flat
        },
        seen_view_samples: a.seen_view_samples,
        ..PoseTrainConfig::default()
    };
    compute_threads(a.threads)?;
    let bars = SynthBars {
        bar: std::sync::Mutex::new(None),
    };
    let report = train_pose(&a.dataset, &a.seg, &a.out, &config, &bars)
        .with_context(|| format!("training the pose net into {}", a.out.display()))?;
    if let Some(bar) = bars.bar.lock().unwrap_or_else(|e| e.into_inner()).take() {
        bar.finish();
    }
    let f = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.2}"));
    println!(
        "{:<20} {:>9} {:>9} {:>9} {:>9}",
        "class", "px", "deg", "px unocc", "deg unocc"
    );
    for (name, c) in &report.per_class {
        println!(
            "{name:<20} {:>9} {:>9} {:>9} {:>9}",
            f(c.all.median_px),
            f(c.all.median_deg),
            f(c.unoccluded.median_px),
            f(c.unoccluded.median_deg)
        );
    }
    println!(
        "val median {} px, {}° (320-px scale) after {:.1} epochs, {:.1} s per epoch, {:.0} samples/s; features {:.0} s{}; export: tract within {:.1e} of burn → {}",
        f(report.overall.all.median_px),
        f(report.overall.all.median_deg),
        report.epochs,
        report.epoch_seconds,
        report.samples_per_s,
        report.feature_seconds,
        if report.feature_cache_reused { " (cache reused)" } else { "" },
        report.export.max_abs_diff,
        a.out.join("pose.onnx").display()
    );
    if let Some(seen) = &report.seen_views {
        println!(
            "seen views ({} held-back samples per training view, {} samples): median {} px, {}°; unoccluded {} px, {}°",
            seen.per_view,
            seen.overall.all.samples,
            f(seen.overall.all.median_px),
            f(seen.overall.all.median_deg),
            f(seen.overall.unoccluded.median_px),
            f(seen.overall.unoccluded.median_deg)
        );
    }
    Ok(())
}

fn pose_experiments(a: PoseExperimentArgs) -> Result<()> {
    use kreisel_trainer::train::pose_experiments::{run_experiments, ExperimentConfig};
    let config = ExperimentConfig {
        epochs: a.epochs,
        input_px: a.input_px,
        feature_level: a.feature_level,
        seed: a.seed,
        batch: a.batch,
        only: a.only.clone(),
    };
    let bars = SynthBars {
        bar: std::sync::Mutex::new(None),
    };
    let summary = run_experiments(&a.dataset, &a.seg, &a.out, &config, &bars)
        .with_context(|| format!("running the pose experiments into {}", a.out.display()))?;
    if let Some(bar) = bars.bar.lock().unwrap_or_else(|e| e.into_inner()).take() {
        bar.finish();
    }
    println!("{summary}");
    println!("→ {}", a.out.join("report.md").display());
    Ok(())
}

fn train_synth(a: SynthArgs) -> Result<()> {
    use kreisel_trainer::synth::run::{run_synth, SynthConfig};
    if !(0.0..=1.0).contains(&a.occlusion) {
        bail!("--occlusion {}: a probability in [0, 1]", a.occlusion);
    }
    let mut config = SynthConfig {
        seed: a.seed,
        seg_scenes: a.seg_scenes,
        val_fraction: a.val_fraction,
        ..SynthConfig::default()
    };
    config.pose.per_view = a.pose_per_view;
    config.pose.rendered_views = a.pose_rendered_views;
    config.pose.bin_views = a.pose_bin_views;
    config.pose.size_px = a.pose_size;
    config.pose.occlusion_probability = a.occlusion;
    (config.seg.width_px, config.seg.height_px) = a.size;
    config.backgrounds.bin_scenes = a.bin_backgrounds;
    config.backgrounds.built_in_photos = !a.no_built_in_photos;
    config.backgrounds.bin_exclude = a.bin_exclude.clone();
    config.backgrounds.bin_clutter = a.bin_clutter;
    config.backgrounds.bin_models = a.bin_models.clone();
    config.backgrounds.bin_model_share = a.bin_model_share;
    config.backgrounds.photo_dirs = a.backgrounds.clone();
    if a.pose_per_view == 0 {
        bail!("--pose-per-view 0: at least one sample per view");
    }
    let bars = SynthBars {
        bar: std::sync::Mutex::new(None),
    };
    let run = || run_synth(&a.models, &a.out, &config, a.force, &bars);
    let (summary, timings) = match a.threads {
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build()
            .context("--threads: starting the worker pool")?
            .install(run),
        None => run(),
    }
    .with_context(|| format!("synthetic data into {}", a.out.display()))?;
    if let Some(bar) = bars.bar.lock().unwrap_or_else(|e| e.into_inner()).take() {
        bar.finish();
    }
    for c in &summary.classes {
        println!(
            "class {} {}: views {}/{} (train/val), seg instances {}/{}, pose samples {}/{}",
            c.id,
            c.name,
            c.views.train,
            c.views.val,
            c.seg_instances.train,
            c.seg_instances.val,
            c.pose_samples.train,
            c.pose_samples.val
        );
    }
    println!(
        "{:.1} segmentation scenes/s, {:.1} pose samples/s on {} threads → {}",
        timings.seg_scenes_per_s,
        timings.pose_samples_per_s,
        timings.threads,
        a.out.join("summary.json").display()
    );
    Ok(())
}

fn calibrate(a: CalibrateArgs) -> Result<()> {
    let board = a.turn.board()?;
    let done = if let Some(from) = &a.from {
        let folder = CaptureFolder::open(from)?;
        calibrate_capture(&folder, &board, &a.out)
            .with_context(|| format!("calibration from {}", from.display()))?
    } else {
        let mut open = a.sim.choice(&a.devices)?.open()?;
        let bar = ProgressBar::new(u64::from(a.turn.calibration_stops));
        let rotation = a.turn.rotation(a.settle_ms, a.max_dt_ms)?;
        let done = calibrate_rig(
            &mut open.rig,
            open.operator.as_mut(),
            &board,
            &rotation,
            &a.out,
            &mut |done, _| bar.set_position(u64::from(done)),
        )
        .context("calibration turn")?;
        bar.finish_and_clear();
        done
    };
    let (run, calibration, written) = (&done.run, &done.calibration, &done.written);
    let report = |name: &str, fit: &kreisel_capture::calibration::AxisFit| {
        println!(
            "{name}: turntable radius {:.1} mm seen from the camera, circle residual {:.2} mm RMS \
             (grid search {:.2} mm)",
            fit.least_squares.radius_m * 1e3,
            fit.least_squares.residual_rms_mm,
            fit.grid_search.residual_rms_mm
        );
    };
    report("SR300", &run.rgbd_fit);
    if let Some(f) = &run.still_fit {
        report("D3400", f);
    }
    if let Some(e) = &calibration.error_vs_ground_truth {
        println!(
            "against the simulator's truth: centre {:.3} mm, axis {:.4}°, extrinsics {:.3} mm / {:.4}°",
            e.centre_mm,
            e.axis_deg,
            e.extrinsics_mm.unwrap_or(f64::NAN),
            e.extrinsics_deg.unwrap_or(f64::NAN)
        );
    }
    for p in written {
        println!("{}", p.display());
    }
    Ok(())
}

fn turntable(a: TurntableArgs) -> Result<()> {
    use kreisel_hal::turntable::command::{self, Action};
    let action = match a.action {
        TurntableAction::Home => Action::Home,
        TurntableAction::Goto { angle_deg } => Action::Goto { angle_deg },
        TurntableAction::Stop => Action::Stop,
        TurntableAction::Status => Action::Status,
    };
    let sim;
    let mut tt = if a.device == "sim:turntable" {
        sim = SimRig::new(SimRigConfig::default())?;
        sim.open_turntable()?
    } else {
        command::open(&a.device)?
    };
    println!("{}", command::run(&mut tt, action)?);
    Ok(())
}

fn devices(a: DevicesArgs) -> Result<()> {
    println!("serial ports (turntables, serial:<path>):");
    print_devices(kreisel_hal::uri::list_serial_ports());
    println!("still cameras (gphoto2:):");
    #[cfg(feature = "gphoto2")]
    print_devices(kreisel_hal::gphoto::list_cameras());
    #[cfg(not(feature = "gphoto2"))]
    println!("  (this build has no gphoto2 support: build with --features gphoto2)");
    println!("RGB-D cameras (realsense:):");
    #[cfg(feature = "realsense")]
    print_devices(kreisel_hal::realsense::list_devices());
    #[cfg(not(feature = "realsense"))]
    println!("  (this build has no librealsense support: build with --features realsense)");
    if a.sim {
        let sim = SimRig::new(SimRigConfig::default())?;
        let mut tt = sim.open_turntable()?;
        println!("simulated rig (--sim):");
        for info in [
            kreisel_hal::device::RgbdCamera::info(&sim.open_rgbd()),
            kreisel_hal::device::StillCamera::info(&sim.open_still()),
            tt.info(),
        ] {
            println!(
                "  {} ({}, firmware {})",
                info.uri,
                info.model,
                info.firmware.unwrap_or_default()
            );
        }
        let _ = tt.status()?;
    }
    Ok(())
}

fn print_devices(found: kreisel_hal::Result<Vec<kreisel_hal::device::DeviceInfo>>) {
    match found {
        Ok(cams) if cams.is_empty() => println!("  none found"),
        Ok(cams) => cams
            .iter()
            .for_each(|c| println!("  {} ({})", c.uri, c.model)),
        Err(e) => println!("  cannot list: {e}"),
    }
}

fn eval(a: EvalArgs) -> Result<()> {
    let objects = a
        .objects
        .iter()
        .map(|o| kreisel_sim::objects::load_object(o).with_context(|| format!("--objects `{o}`")))
        .collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("create `{}`", a.out.display()))?;
    let bar = ProgressBar::new(a.bins as u64);
    // The pose goals are for asymmetric objects: both kinds are reported apart.
    let groups = [("asymmetric", true), ("symmetric", false)]
        .into_iter()
        .map(|(name, asymmetric)| {
            let members: Vec<String> = objects
                .iter()
                .filter(|o| o.symmetry.is_none() == asymmetric)
                .map(|o| o.name.clone())
                .collect();
            (name.to_string(), members)
        })
        .filter(|(_, m)| !m.is_empty())
        .collect();
    let options = kreisel_trainer::eval::EvalOptions {
        scenes: a.bins,
        seed: a.seed,
        groups,
        examples: 3,
        save_frames: (a.save_frames > 0).then(|| (a.out.join("scenes"), a.save_frames)),
        refine: (!a.no_icp).then(|| kreisel_trainer::eval::RefineOptions {
            hypotheses: a.icp_hypotheses,
            polish: !a.icp_no_polish,
            join_same_object: !a.icp_no_join,
            complete_masks: !a.icp_no_complete,
            ..Default::default()
        }),
        depth_jump_m: a.instances.depth_jump_m().map_err(anyhow::Error::msg)?,
        fragment_pixels: a.instances.fragment_pixels,
        edge_band_px: a.instances.edge_band_px,
        bilinear_labels: a.instances.bilinear_labels,
    };
    let (report, sheet) =
        kreisel_trainer::eval::evaluate(&a.models, &objects, &options, &mut |i, _| {
            bar.set_position(i as u64 + 1)
        })?;
    bar.finish_and_clear();
    if let Some(sheet) = sheet {
        kreisel_hal::fsutil::write_png_atomic(&a.out.join("eval_examples.png"), &sheet)?;
    }
    kreisel_hal::fsutil::write_json_atomic(&a.out.join("eval.json"), &report)?;
    println!(
        "{} bin scenes: mIoU {:.3} (informed {:.3}), {:.1} ms per frame (segmentation {:.1} ms)",
        report.scenes,
        report.miou,
        report.miou_informed,
        report.runtime_ms.total_ms,
        report.runtime_ms.segmentation_ms
    );
    for (name, c) in &report.per_class {
        println!(
            "  {name:<14} IoU {}  informed {}  instances {:>3}  recall {}  false detections {:>3}  AP {}  (score ≥ 0.5: recall {}, false {:>3})",
            fmt_opt(c.iou),
            fmt_opt(c.iou_informed),
            c.instances,
            fmt_opt(c.instance_recall),
            c.false_detections,
            fmt_opt(c.average_precision),
            fmt_opt(c.instance_recall_score_half),
            c.false_detections_score_half
        );
    }
    for (name, l) in report
        .iou_losses
        .iter()
        .filter(|(n, _)| n.as_str() != "background")
    {
        println!(
            "  {name:<14} IoU lost to: false positives at the edge {:.3}, farther {:.3}; false negatives at the edge {:.3}, farther {:.3}",
            l.fp_near, l.fp_far, l.fn_near, l.fn_far
        );
    }
    if let Some(map) = report.mean_average_precision {
        println!("  mean average precision (mask IoU ≥ 0.5, ranked by score) {map:.3}");
    }
    if let Some(map) = report.mean_average_precision_icp {
        println!("  … ranked by score × ICP's fit {map:.3}");
    }
    for (status, n) in &report.pose_status {
        println!("  pose: {n} instances {status}");
    }
    let all = std::iter::once(("all", &report.overall))
        .chain(report.groups.iter().map(|(n, g)| (n.as_str(), &g.pose)));
    for (name, p) in all.filter(|(_, p)| p.posed > 0) {
        println!(
            "  6D, {name}, {} posed instances: net {} mm {}° ADD(-S) {}; ICP {} mm {}° ADD(-S) {}",
            p.posed,
            fmt_opt(p.median_translation_mm),
            fmt_opt(p.median_rotation_deg),
            fmt_opt(p.add_s_recall),
            fmt_opt(p.median_translation_mm_icp),
            fmt_opt(p.median_rotation_deg_icp),
            fmt_opt(p.add_s_recall_icp),
        );
    }
    println!("wrote {}/eval.json, eval_examples.png", a.out.display());
    Ok(())
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("  -  ".to_string(), |v| format!("{v:.3}"))
}
