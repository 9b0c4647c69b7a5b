//! `kreisel demo`: the thesis's scenario on the simulated rig.
//!
//! It starts from the default nets of `models/zoo` (with `--from-scratch`: from nets made here
//! by [`crate::zoo::make_zoo`], as the zoo itself is made), captures the new objects on the
//! simulated rig, onboards them with [`crate::onboard::onboard`] — segmentation grown by the new
//! classes, pose blocks retained and copied, new data with a share of the old — and scores the
//! runtime on fresh rendered bin scenes that hold old and new objects (`kreisel eval`, groups
//! `known` and `new`).
//!
//! Onboarding needs the object models of the objects the zoo knows (their data). A real rig
//! keeps them from its captures; the demo makes them again on the simulated rig with the
//! card's seed and sizes, which reproduces the zoo's own captures (stages `capture NAME` and
//! `object model NAME` of the known objects, not part of the onboarding time).
//!
//! `DIR/`:
//!
//! ```text
//! zoo/, zoo-work/          (--from-scratch) the zoo made here and its work folder
//! calibration/             the rig's calibration turn
//! captures/known/NAME/     captures of the zoo's objects (re-made; see above)
//! models/known/NAME/       their object models
//! captures/new/NAME/       captures of the new objects
//! onboard/                 kreisel onboard's folder: work/ (object models, dataset,
//!                          trainings) and the deployed nets, onboard.json
//! eval/eval.json, eval/eval_examples.png   the runtime on fresh bin scenes
//! summary.json             [`DemoSummary`]
//! ```
//!
//! Curves are beside each net (`seg_curves.png`, `pose_curves.png`).

use crate::learn::{Stage, Stages};
use crate::onboard::{onboard, OnboardOptions};
use crate::rig::{calibrate, capture, capture_and_model};
use crate::zoo::{load_zoo, make_zoo, shipped_zoo, Zoo, ZooOptions, ZOO_KNOWN};
use anyhow::{bail, Context, Result};
use kreisel_sim::objects::{load_object, SimObject};
use kreisel_trainer::eval::{evaluate, EvalOptions, EvalReport, RefineOptions};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

/// What `kreisel demo` was asked.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub out: PathBuf,
    pub quick: bool,
    /// With `from_scratch`: the objects learnt first (default [`ZOO_KNOWN`]); otherwise, if
    /// given, they must be the zoo's.
    pub known: Vec<String>,
    pub new: Vec<String>,
    pub from_scratch: bool,
    /// The zoo to start from (default: the shipped `models/zoo`).
    pub zoo: Option<PathBuf>,
    pub seed: u64,
    pub backgrounds: Vec<PathBuf>,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct DemoSummary {
    pub quick: bool,
    pub from_scratch: bool,
    pub seed: u64,
    /// The zoo started from.
    pub zoo: PathBuf,
    pub known: Vec<String>,
    pub new: Vec<String>,
    pub stages: Vec<Stage>,
    /// From the last captured frame of the new objects to the onboarded `seg.onnx`.
    pub onboarding_seconds: f64,
    /// The zoo card's figures of the known objects (bin scenes holding them alone): IoU per
    /// class and their mean.
    pub zoo_known_iou: BTreeMap<String, f64>,
    pub zoo_known_miou: f64,
    /// The onboarded nets on the zoo card's own scenes (its seed, its number of bins, the
    /// known objects alone; `eval/known_on_zoo_scenes.json`): IoU per known class and their
    /// mean, to be read beside `zoo_known_iou`, which those scenes gave the zoo's nets.
    pub known_on_zoo_scenes_iou: BTreeMap<String, f64>,
    pub known_on_zoo_scenes_miou: f64,
    /// `known_on_zoo_scenes_miou` over `zoo_known_miou`: the share of the known objects'
    /// accuracy onboarding kept (the goal: at least 0.95). `None` without the card's figures.
    pub known_retained: Option<f64>,
    /// `kreisel eval` of the onboarded nets (groups `known` and `new`) on fresh bin scenes
    /// holding old and new objects together.
    pub eval: EvalReport,
}

/// Default new objects (procedural ones of `kreisel-sim` the zoo does not know).
pub const DEFAULT_NEW: [&str; 2] = ["brush", "drill_1"];

/// Bin scenes of the demo's evaluation.
fn bins(quick: bool) -> usize {
    if quick {
        2
    } else {
        20
    }
}

/// Runs the demo; `say` hears one line per stage.
pub fn run_demo(o: &DemoOptions, say: &mut dyn FnMut(&str)) -> Result<DemoSummary> {
    let new_given: Vec<String> = if o.new.is_empty() {
        DEFAULT_NEW.iter().map(|s| s.to_string()).collect()
    } else {
        o.new.clone()
    };
    // Everything that can be refused is refused before anything long starts.
    let load = |names: &[String], flag: &str| -> Result<Vec<SimObject>> {
        names
            .iter()
            .map(|n| load_object(n).with_context(|| format!("{flag} `{n}`")))
            .collect()
    };
    let new_objects = load(&new_given, "--new")?;
    let zoo_given = if o.from_scratch {
        None
    } else {
        let dir = o.zoo.clone().unwrap_or_else(shipped_zoo);
        Some(load_zoo(&dir).with_context(|| format!("the zoo to start from ({})", dir.display()))?)
    };
    let known_names: Vec<String> = match (&zoo_given, o.known.is_empty()) {
        (Some(z), true) => z.card.known.clone(),
        (Some(z), false) => {
            let asked: Vec<String> = load(&o.known, "--known")?
                .into_iter()
                .map(|k| k.name)
                .collect();
            if asked != z.card.known {
                bail!(
                    "--known {:?}: the zoo in {} knows {:?}; pass --from-scratch to learn others",
                    asked,
                    z.dir.display(),
                    z.card.known
                );
            }
            asked
        }
        (None, true) => ZOO_KNOWN.iter().map(|s| s.to_string()).collect(),
        (None, false) => o.known.clone(),
    };
    let known_objects = load(&known_names, "--known")?;
    let known: Vec<String> = known_objects.iter().map(|k| k.name.clone()).collect();
    let new: Vec<String> = new_objects.iter().map(|k| k.name.clone()).collect();
    for (i, name) in known.iter().chain(&new).enumerate() {
        if known.iter().chain(&new).take(i).any(|n| n == name) {
            bail!("`{name}` is named twice among the known and --new objects");
        }
    }
    for d in &o.backgrounds {
        if !d.is_dir() {
            bail!("--backgrounds {}: not a folder", d.display());
        }
    }
    if o.out.join("summary.json").exists() {
        bail!(
            "--out {}: a demo finished there already (summary.json); choose another folder",
            o.out.display()
        );
    }
    std::fs::create_dir_all(&o.out).with_context(|| format!("create {}", o.out.display()))?;
    let mut stages = Stages::new(say);

    // The zoo and the object models of the objects it knows.
    let (zoo, known_models, calibration): (Zoo, Vec<PathBuf>, PathBuf) = match zoo_given {
        None => {
            let made = make_zoo(
                &ZooOptions {
                    out: o.out.join("zoo"),
                    work: o.out.join("zoo-work"),
                    known: known.clone(),
                    seed: o.seed,
                    quick: o.quick,
                    backgrounds: o.backgrounds.clone(),
                    unseen: new.clone(),
                },
                &mut |line| (stages.say)(line),
            )?;
            for s in &made.zoo.card.stages {
                stages.done.push(s.clone());
            }
            (made.zoo, made.object_models, made.calibration)
        }
        Some(zoo) => {
            let card = &zoo.card;
            let t = Instant::now();
            let calibration = calibrate(&o.out.join("calibration"), card.seed, &card.capture)?;
            stages.record("calibration turn".into(), t);
            let models = capture_and_model(
                &known_objects,
                &o.out.join("captures").join("known"),
                &o.out.join("models").join("known"),
                &calibration,
                card.seed,
                &card.capture,
                &mut stages,
            )?;
            (zoo, models, calibration)
        }
    };

    // The new objects, captured on the same rig.
    let new_captures = o.out.join("captures").join("new");
    let mut capture_dirs = Vec::new();
    for obj in &new_objects {
        let t = Instant::now();
        let dir = new_captures.join(&obj.name);
        capture(obj, &dir, &calibration, o.seed, &zoo.card.capture)?;
        stages.record(format!("capture {}", obj.name), t);
        capture_dirs.push(dir);
    }

    // Onboarding: from the last captured frame to deployed nets.
    let nets = o.out.join("onboard");
    let report = onboard(
        &OnboardOptions {
            models: zoo.dir.clone(),
            objects: known_models,
            new: capture_dirs,
            watch: None,
            expect: None,
            settle_s: 0.0,
            out: nets.clone(),
            seed: o.seed,
            quick: o.quick,
            seg_minutes: None,
            old_share: None,
            backgrounds: o.backgrounds.clone(),
        },
        &mut |line| (stages.say)(line),
    )?;
    stages.done.extend(report.stages.iter().cloned());

    // The runtime on fresh bin scenes holding both.
    let t = Instant::now();
    let objects: Vec<SimObject> = known_objects.iter().chain(&new_objects).cloned().collect();
    let options = EvalOptions {
        scenes: bins(o.quick),
        seed: o.seed ^ 0xE7A1,
        groups: vec![("known".into(), known.clone()), ("new".into(), new.clone())],
        examples: 3,
        save_frames: None,
        refine: Some(RefineOptions::default()),
        depth_jump_m: None,
        fragment_pixels: None,
        edge_band_px: None,
        bilinear_labels: false,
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
    // The known objects alone on the very scenes the zoo card scored (its seed and count; the
    // quick demo its first two): what onboarding kept of them, told apart from what the new
    // objects' company costs them.
    let t = Instant::now();
    let card_scenes = EvalOptions {
        scenes: if o.quick {
            zoo.card.eval.scenes.min(bins(true))
        } else {
            zoo.card.eval.scenes
        },
        seed: zoo.card.eval.seed,
        groups: vec![],
        examples: 0,
        ..options
    };
    let (on_card, _) = evaluate(&nets, &known_objects, &card_scenes, &mut |_, _| {})
        .context("evaluating the onboarded nets on the zoo card's scenes")?;
    kreisel_hal::fsutil::write_json_atomic(&eval_dir.join("known_on_zoo_scenes.json"), &on_card)?;
    stages.record("known objects on the zoo card's scenes".into(), t);
    // The known classes' IoUs in a report, and their mean.
    let known_of = |per_class: &BTreeMap<String, f64>| -> (BTreeMap<String, f64>, f64) {
        let iou: BTreeMap<String, f64> = per_class
            .iter()
            .filter(|(k, _)| known.contains(k))
            .map(|(k, v)| (k.clone(), *v))
            .collect();
        let mean = if iou.is_empty() {
            0.0
        } else {
            iou.values().sum::<f64>() / iou.len() as f64
        };
        (iou, mean)
    };
    let (zoo_known_iou, zoo_known_miou) = known_of(&zoo.card.eval.per_class_iou);
    let (known_on_zoo_scenes_iou, known_on_zoo_scenes_miou) = known_of(&on_card.per_class_iou);
    let summary = DemoSummary {
        quick: o.quick,
        from_scratch: o.from_scratch,
        seed: o.seed,
        zoo: zoo.dir.clone(),
        known,
        new,
        stages: stages.done,
        onboarding_seconds: report.onboarding_seconds,
        zoo_known_iou,
        zoo_known_miou,
        known_on_zoo_scenes_iou,
        known_on_zoo_scenes_miou,
        known_retained: (zoo_known_miou > 0.0).then(|| known_on_zoo_scenes_miou / zoo_known_miou),
        eval,
    };
    kreisel_hal::fsutil::write_json_atomic(&o.out.join("summary.json"), &summary)?;
    Ok(summary)
}
