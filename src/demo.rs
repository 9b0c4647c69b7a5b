//! `kreisel demo`: the thesis's scenario on the simulated rig (issue 13's skeleton).
//!
//! Known objects are learnt first (with `--from-scratch`: captured, modelled and trained here;
//! the shipped default nets of `models/zoo` are not there yet), then new objects are captured,
//! modelled and onboarded onto those nets — segmentation grown by the new classes, pose blocks
//! retained and copied (`--from`), new data with a share of the old — and the runtime is scored
//! on fresh rendered bin scenes that hold old and new objects (`kreisel eval`, groups `known`
//! and `new`).
//!
//! `DIR/`:
//!
//! ```text
//! calibration/        the rig's calibration turn (made once, used by every capture)
//! captures/NAME/      one capture per object (kreisel rig capture)
//! models/NAME/        one object model per object (kreisel train model)
//! known/data, known/nets    dataset and nets of the known objects
//! onboard/data, onboard/nets dataset of known + new objects, the onboarded nets
//! eval/eval.json, eval/eval_examples.png   the runtime on fresh bin scenes
//! summary.json        [`DemoSummary`]: stages with their wall time, onboarding_seconds, eval
//! ```
//!
//! Curves are beside each net (`seg_curves.png`, `pose_curves.png`).

use anyhow::{bail, Context, Result};
use kreisel_capture::calibration::rotation::{calibrate_rig, RotationConfig};
use kreisel_capture::session::{run_capture, CalibrationSource, CaptureConfig};
use kreisel_hal::board::BoardLayout;
use kreisel_sim::objects::{load_object, SimObject};
use kreisel_sim::rig::{SimRig, SimRigConfig};
use kreisel_trainer::eval::{evaluate, EvalOptions, EvalReport, RefineOptions};
use kreisel_trainer::object_model::{build_object_model, ObjectModelOptions};
use kreisel_trainer::synth::run::{run_synth, Quiet, SynthConfig};
use kreisel_trainer::train::pose::{train_pose, PoseTrainConfig};
use kreisel_trainer::train::seg::{train_seg, SegTrainConfig};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What `kreisel demo` was asked.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub out: PathBuf,
    pub quick: bool,
    pub known: Vec<String>,
    pub new: Vec<String>,
    pub from_scratch: bool,
    pub seed: u64,
    pub backgrounds: Vec<PathBuf>,
}

/// One stage and its wall time.
#[derive(Debug, Clone, Serialize)]
pub struct Stage {
    pub name: String,
    pub seconds: f64,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct DemoSummary {
    pub quick: bool,
    pub from_scratch: bool,
    pub seed: u64,
    pub known: Vec<String>,
    pub new: Vec<String>,
    pub stages: Vec<Stage>,
    /// From the last captured frame of the new objects to the onboarded `pose.onnx`.
    pub onboarding_seconds: f64,
    /// `kreisel eval` of the onboarded nets (groups `known` and `new`).
    pub eval: EvalReport,
}

/// The sizes of one run.
struct Sizes {
    stops: u32,
    calibration_stops: u32,
    seg_scenes: u32,
    pose_per_view: u32,
    pose_size: u32,
    scene: (u32, u32),
    bin_backgrounds: usize,
    seg_epochs: u32,
    /// A time budget for each segmentation training (minutes; whichever of it and the epochs
    /// comes first).
    seg_minutes: Option<f64>,
    seg_batch: usize,
    pose_epochs: u32,
    pose_px: u32,
    pose_batch: usize,
    bins: usize,
}

impl Sizes {
    fn of(quick: bool) -> Self {
        if quick {
            Sizes {
                stops: 6,
                calibration_stops: 12,
                seg_scenes: 40,
                pose_per_view: 4,
                pose_size: 64,
                scene: (160, 120),
                bin_backgrounds: 2,
                seg_epochs: 2,
                seg_minutes: None,
                seg_batch: 4,
                pose_epochs: 2,
                pose_px: 32,
                pose_batch: 8,
                bins: 2,
            }
        } else {
            Sizes {
                stops: 12,
                calibration_stops: 24,
                seg_scenes: 160,
                pose_per_view: 12,
                pose_size: 320,
                scene: (320, 240),
                bin_backgrounds: 12,
                seg_epochs: 40,
                seg_minutes: Some(2.5),
                seg_batch: 8,
                pose_epochs: 6,
                pose_px: 96,
                pose_batch: 32,
                bins: 10,
            }
        }
    }
}

/// Default known and new objects (procedural ones of `kreisel-sim`).
pub const DEFAULT_KNOWN: [&str; 3] = ["spray_bottle", "paper_roll", "epsom_salts"];
pub const DEFAULT_NEW: [&str; 2] = ["brush", "drill_1"];

/// The stages done so far, each told as it ends.
struct Stages<'a> {
    done: Vec<Stage>,
    say: &'a mut dyn FnMut(&str),
}

impl Stages<'_> {
    fn record(&mut self, name: String, t: Instant) {
        let seconds = t.elapsed().as_secs_f64();
        (self.say)(&format!("{name:<40} {seconds:>8.1} s"));
        self.done.push(Stage { name, seconds });
    }
}

/// Runs the demo; `say` hears one line per stage.
pub fn run_demo(o: &DemoOptions, say: &mut dyn FnMut(&str)) -> Result<DemoSummary> {
    if !o.from_scratch {
        bail!(
            "the default nets of models/zoo are not shipped yet: run `kreisel demo --from-scratch` \
             (the known objects are then captured and trained here first)"
        );
    }
    let known_given = names_or_default(&o.known, &DEFAULT_KNOWN);
    let new_given = names_or_default(&o.new, &DEFAULT_NEW);
    // Everything that can be refused is refused before anything long starts.
    let load = |names: &[String], flag: &str| -> Result<Vec<SimObject>> {
        names
            .iter()
            .map(|n| load_object(n).with_context(|| format!("{flag} `{n}`")))
            .collect()
    };
    let known_objects = load(&known_given, "--known")?;
    let new_objects = load(&new_given, "--new")?;
    // Class names: a procedural object's name, an object file's `name`, an OBJ's file stem.
    let names =
        |objects: &[SimObject]| -> Vec<String> { objects.iter().map(|o| o.name.clone()).collect() };
    let (known, new) = (names(&known_objects), names(&new_objects));
    let mut all_names: Vec<String> = Vec::new();
    for obj in known_objects.iter().chain(&new_objects) {
        if all_names.contains(&obj.name) {
            bail!("`{}` is named twice among --known and --new", obj.name);
        }
        all_names.push(obj.name.clone());
    }
    for d in &o.backgrounds {
        if !d.is_dir() {
            bail!("--backgrounds {}: not a folder", d.display());
        }
    }
    let sizes = Sizes::of(o.quick);
    std::fs::create_dir_all(&o.out).with_context(|| format!("create {}", o.out.display()))?;
    let mut stages = Stages {
        done: Vec::new(),
        say,
    };

    let t = Instant::now();
    let calibration = calibrate(&o.out.join("calibration"), o.seed, sizes.calibration_stops)?;
    stages.record("calibration turn".into(), t);

    // The known objects: captured, modelled, learnt.
    let known_models = capture_and_model(&known_objects, o, &sizes, &calibration, &mut stages)?;
    let known_nets = learn(&known_models, None, &sizes, o, "known", &mut stages)?;

    // The new objects: captured and modelled; from the last captured frame on, onboarding.
    let new_models = capture_and_model(&new_objects, o, &sizes, &calibration, &mut stages)?;
    let onboard_start = Instant::now();
    let models: Vec<PathBuf> = known_models.iter().chain(&new_models).cloned().collect();
    let nets = learn(
        &models,
        Some(&known_nets),
        &sizes,
        o,
        "onboard",
        &mut stages,
    )?;
    // The object models of the new objects are part of onboarding (made after their capture).
    let model_seconds: f64 = stages
        .done
        .iter()
        .filter(|s| {
            new_objects
                .iter()
                .any(|n| s.name == format!("object model {}", n.name))
        })
        .map(|s| s.seconds)
        .sum();
    let onboarding_seconds = onboard_start.elapsed().as_secs_f64() + model_seconds;

    // The runtime on fresh bin scenes holding both.
    let t = Instant::now();
    let objects: Vec<SimObject> = known_objects.iter().chain(&new_objects).cloned().collect();
    let options = EvalOptions {
        scenes: sizes.bins,
        seed: o.seed ^ 0xE7A1,
        groups: vec![("known".into(), known.clone()), ("new".into(), new.clone())],
        examples: 3,
        save_frames: None,
        refine: Some(RefineOptions::default()),
    };
    let eval_dir = o.out.join("eval");
    std::fs::create_dir_all(&eval_dir).with_context(|| format!("create {}", eval_dir.display()))?;
    let (eval, sheet) = evaluate(&nets, &objects, &options, &mut |_, _| {})
        .context("evaluating the onboarded nets")?;
    if let Some(sheet) = sheet {
        kreisel_hal::fsutil::write_png_atomic(&eval_dir.join("eval_examples.png"), &sheet)?;
    }
    kreisel_hal::fsutil::write_json_atomic(&eval_dir.join("eval.json"), &eval)?;
    stages.record("evaluation on fresh bin scenes".into(), t);
    let summary = DemoSummary {
        quick: o.quick,
        from_scratch: o.from_scratch,
        seed: o.seed,
        known,
        new,
        stages: stages.done,
        onboarding_seconds,
        eval,
    };
    kreisel_hal::fsutil::write_json_atomic(&o.out.join("summary.json"), &summary)?;
    Ok(summary)
}

/// Captures and models each object; returns the model folders.
fn capture_and_model(
    objects: &[SimObject],
    o: &DemoOptions,
    sizes: &Sizes,
    calibration: &Path,
    stages: &mut Stages,
) -> Result<Vec<PathBuf>> {
    let mut models = Vec::new();
    for obj in objects {
        let t = Instant::now();
        let cap = o.out.join("captures").join(&obj.name);
        capture(obj, &cap, calibration, o.seed, sizes.stops)?;
        stages.record(format!("capture {}", obj.name), t);
        let t = Instant::now();
        let model = o.out.join("models").join(&obj.name);
        build_object_model(&cap, &model, &ObjectModelOptions::default())
            .with_context(|| format!("object model of {}", cap.display()))?;
        stages.record(format!("object model {}", obj.name), t);
        models.push(model);
    }
    Ok(models)
}

fn names_or_default(given: &[String], default: &[&str]) -> Vec<String> {
    if given.is_empty() {
        default.iter().map(|s| s.to_string()).collect()
    } else {
        given.to_vec()
    }
}

/// One calibration turn of the empty simulated turntable into `dir`.
fn calibrate(dir: &Path, seed: u64, stops: u32) -> Result<PathBuf> {
    let rig = SimRig::new(SimRigConfig {
        seed,
        ..SimRigConfig::default()
    })?;
    let mut r = rig.rig()?;
    let mut op = rig.operator();
    let rotation = RotationConfig {
        stops,
        ..RotationConfig::default()
    };
    calibrate_rig(
        &mut r,
        &mut op,
        &BoardLayout::default(),
        &rotation,
        dir,
        &mut |_, _| {},
    )
    .with_context(|| format!("calibration turn into {}", dir.display()))?;
    Ok(dir.join("calibration.json"))
}

/// A capture of `object` on the simulated rig (two placements).
fn capture(
    object: &SimObject,
    dir: &Path,
    calibration: &Path,
    seed: u64,
    stops: u32,
) -> Result<()> {
    let rig = SimRig::new(SimRigConfig {
        object: object
            .source
            .as_ref()
            .map_or(object.name.clone(), |p| p.display().to_string()),
        seed,
        ..SimRigConfig::default()
    })?;
    let mut r = rig.rig()?;
    let mut op = rig.operator();
    let config = CaptureConfig {
        object: object.name.clone(),
        object_source: object.source.as_ref().map(|p| p.display().to_string()),
        sequences: 2,
        stops,
        seed: Some(seed),
        calibration: CalibrationSource::File(calibration.to_path_buf()),
        ..CaptureConfig::default()
    };
    run_capture(&mut r, &mut op, &config, dir, &mut |_| {})
        .with_context(|| format!("capture into {}", dir.display()))?;
    Ok(())
}

/// Dataset (`DIR/PHASE/data`), segmentation and pose nets (`DIR/PHASE/nets`, returned) of
/// `models`, onto `from` when given.
fn learn(
    models: &[PathBuf],
    from: Option<&Path>,
    sizes: &Sizes,
    o: &DemoOptions,
    phase: &str,
    stages: &mut Stages,
) -> Result<PathBuf> {
    let (data, nets) = (
        o.out.join(phase).join("data"),
        o.out.join(phase).join("nets"),
    );
    let (data, nets) = (data.as_path(), nets.as_path());
    let t = Instant::now();
    let mut config = SynthConfig {
        seed: o.seed,
        seg_scenes: sizes.seg_scenes,
        ..SynthConfig::default()
    };
    config.pose.per_view = sizes.pose_per_view;
    config.pose.size_px = sizes.pose_size;
    (config.seg.width_px, config.seg.height_px) = sizes.scene;
    config.backgrounds.bin_scenes = sizes.bin_backgrounds;
    config.backgrounds.photo_dirs = o.backgrounds.clone();
    run_synth(models, data, &config, false, &Quiet)
        .with_context(|| format!("synthetic data into {}", data.display()))?;
    stages.record(format!("{phase}: synthetic data"), t);
    let t = Instant::now();
    let seg = SegTrainConfig {
        seed: o.seed,
        epochs: Some(sizes.seg_epochs),
        minutes: sizes.seg_minutes,
        batch: sizes.seg_batch,
        from: from.map(Path::to_path_buf),
        ..SegTrainConfig::default()
    };
    train_seg(data, nets, &seg, &Quiet)
        .with_context(|| format!("segmentation net into {}", nets.display()))?;
    stages.record(format!("{phase}: segmentation net"), t);
    let t = Instant::now();
    let pose = PoseTrainConfig {
        seed: o.seed,
        epochs: Some(sizes.pose_epochs),
        input_px: sizes.pose_px,
        batch: sizes.pose_batch,
        from: from.map(Path::to_path_buf),
        ..PoseTrainConfig::default()
    };
    train_pose(data, nets, nets, &pose, &Quiet)
        .with_context(|| format!("pose net into {}", nets.display()))?;
    stages.record(format!("{phase}: pose net"), t);
    Ok(nets.to_path_buf())
}
