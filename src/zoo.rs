//! The default nets (`models/zoo`): made by `kreisel zoo make`, described by their card.
//!
//! `kreisel zoo make --out DIR [--work W] [--seed S] [--quick]` captures the known procedural
//! objects on the simulated rig, builds their object models, learns both nets from nothing
//! ([`LearnSizes::zoo`]), scores them on fresh rendered bin scenes and writes into `DIR`:
//!
//! ```text
//! seg.onnx, pose.onnx              what kreisel-perceive loads
//! seg_net.json, seg.safetensors    what a later --from grows (segmentation)
//! pose_net.json, pose_head.safetensors   (pose; pose_net.json also holds the yardstick of eval)
//! seg_report.json, pose_report.json, seg_curves.png, pose_curves.png
//! eval_examples.png                a few of the card's bin scenes, masks and poses drawn
//! card.json                        [`ZooCard`]
//! CARD.md                          the card for people
//! ```
//!
//! The work (captures, object models, datasets, checkpoints) stays in `W` (default: the
//! system's temporary folder), so a killed run resumes there and the zoo folder only ever holds
//! complete nets: `card.json` is written last. A run that found earlier work in `W` says so
//! (`resumed` in the card): its stage times are then its own, not the whole work's.
//!
//! The card records what made the nets (objects, seed, sizes, the command), how long each stage
//! took, the nets' figures on the bin scenes, and each file's size and sha256; [`load_zoo`]
//! refuses a zoo whose files do not match their card.

use crate::learn::{deploy, learn, LearnRun, LearnSizes, Stage, Stages};
use crate::rig::{calibrate, capture_and_model, CaptureSizes};
use anyhow::{bail, Context, Result};
use kreisel_sim::objects::{load_object, SimObject};
use kreisel_trainer::eval::{evaluate, EvalOptions, EvalReport, RefineOptions};
use kreisel_trainer::train::pose_data::sha256_hex;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Version of `card.json`.
pub const CARD_VERSION: u32 = 1;

/// The card's file name in a zoo folder; written last, so its presence marks a complete zoo.
pub const CARD_FILE: &str = "card.json";

/// The known objects of the shipped zoo.
pub const ZOO_KNOWN: [&str; 4] = ["spray_bottle", "paper_roll", "epsom_salts", "dumbbell"];

/// Bin scenes the card's figures are measured on.
pub const CARD_BINS: usize = 20;

/// Where the shipped zoo is: `models/zoo` of the checkout in the current directory when it
/// holds one (a `card.json`), else `models/zoo` of the checkout this binary was built from.
///
/// The current directory comes first because a build folder outlives its checkout: a target
/// folder shared by several clones (CI's cache) may hold a binary built in another clone, whose
/// compile-time path is gone.
pub fn shipped_zoo() -> PathBuf {
    let here = Path::new("models").join("zoo");
    if here.join(CARD_FILE).is_file() {
        if let Ok(absolute) = std::path::absolute(&here) {
            return absolute;
        }
    }
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models")
        .join("zoo")
}

/// What `kreisel zoo make` is asked.
#[derive(Debug, Clone)]
pub struct ZooOptions {
    pub out: PathBuf,
    pub work: PathBuf,
    pub known: Vec<String>,
    pub seed: u64,
    pub quick: bool,
    pub backgrounds: Vec<PathBuf>,
    /// Procedural objects the zoo never sees, neither in its bins nor among its distractors:
    /// the ones it is to be taught later (`kreisel zoo make`: the demo's default new objects),
    /// so that onboarding them starts from nets that never called them background.
    pub unseen: Vec<String>,
}

/// One file of the zoo.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ZooFile {
    pub name: String,
    pub bytes: u64,
    pub sha256: String,
}

/// `card.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ZooCard {
    pub format_version: u32,
    /// The command that made these nets.
    pub command: String,
    pub quick: bool,
    /// Class names, in class order (id = index + 1).
    pub known: Vec<String>,
    /// [`ZooOptions::unseen`].
    #[serde(default)]
    pub unseen: Vec<String>,
    pub seed: u64,
    pub capture: CaptureSizes,
    pub sizes: LearnSizes,
    /// Wall time of each stage.
    pub stages: Vec<Stage>,
    /// Sum of the stages' seconds.
    pub total_seconds: f64,
    /// The work folder held an earlier run's work, and this run went on from it: the stages'
    /// seconds are this run's alone, not what the whole work cost.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub resumed: bool,
    /// Logical cores of the machine that made them.
    pub cores: usize,
    /// `kreisel eval` of the nets on [`CARD_BINS`] fresh bin scenes holding the known objects
    /// (seed `seed ^ 0xCA4D`).
    pub eval: EvalReport,
    pub files: Vec<ZooFile>,
}

/// A zoo whose files match its card.
#[derive(Debug, Clone)]
pub struct Zoo {
    pub dir: PathBuf,
    pub card: ZooCard,
}

/// The procedural objects of `unseen` that are not `known` (those a zoo can keep out).
fn unseen_of(unseen: &[String], known: &[String]) -> Vec<String> {
    let procedural = kreisel_sim::objects::procedural_names();
    unseen
        .iter()
        .filter(|n| procedural.contains(&n.as_str()) && !known.contains(n))
        .cloned()
        .collect()
}

/// The command line that makes a zoo like `o`.
fn command_of(o: &ZooOptions) -> String {
    let mut c = format!(
        "kreisel zoo make --out {} --seed {}",
        o.out.display(),
        o.seed
    );
    if o.quick {
        c.push_str(" --quick");
    }
    if o.known != ZOO_KNOWN {
        c.push_str(&format!(" --known {}", o.known.join(",")));
    }
    for b in &o.backgrounds {
        c.push_str(&format!(" --backgrounds {}", b.display()));
    }
    c
}

/// What [`make_zoo`] made besides the zoo: the object models of its objects (for onboarding)
/// and the calibration its captures used.
pub struct MadeZoo {
    pub zoo: Zoo,
    pub object_models: Vec<PathBuf>,
    pub calibration: PathBuf,
}

/// `kreisel zoo make` (see the module docs).
pub fn make_zoo(o: &ZooOptions, say: &mut dyn FnMut(&str)) -> Result<MadeZoo> {
    let objects: Vec<SimObject> = o
        .known
        .iter()
        .map(|n| load_object(n).with_context(|| format!("--known `{n}`")))
        .collect::<Result<_>>()?;
    for (i, a) in objects.iter().enumerate() {
        if objects[..i].iter().any(|b| b.name == a.name) {
            bail!("`{}` is named twice in --known", a.name);
        }
    }
    for d in &o.backgrounds {
        if !d.is_dir() {
            bail!("--backgrounds {}: not a folder", d.display());
        }
    }
    if o.out.join(CARD_FILE).exists() {
        bail!(
            "{}: a zoo is already there (card.json); remove it or choose another --out",
            o.out.display()
        );
    }
    let capture = CaptureSizes::of(o.quick);
    let sizes = LearnSizes::zoo(o.quick);
    let resumed = std::fs::read_dir(&o.work).is_ok_and(|mut d| d.next().is_some());
    std::fs::create_dir_all(&o.work).with_context(|| format!("create {}", o.work.display()))?;
    let mut stages = Stages::new(say);
    if resumed {
        stages.note(&format!(
            "{}: an earlier run's work is there and is gone on from; the card's timings will be              this run's alone (remove the folder, or pass another --work, to time the whole)",
            o.work.display()
        ));
    }

    let t = Instant::now();
    let calibration = calibrate(&o.work.join("calibration"), o.seed, &capture)?;
    stages.record("calibration turn".into(), t);
    let object_models = capture_and_model(
        &objects,
        &o.work.join("captures"),
        &o.work.join("models"),
        &calibration,
        o.seed,
        &capture,
        &mut stages,
    )?;
    let nets = o.work.join("nets");
    let unseen = unseen_of(&o.unseen, &o.known);
    learn(
        &LearnRun {
            models: &object_models,
            from: None,
            sizes: &sizes,
            seed: o.seed,
            backgrounds: &o.backgrounds,
            data: &o.work.join("data"),
            nets: &nets,
            phase: "known",
            bin_exclude: &unseen,
            // The known objects lie in the training bins as their captures show them (their
            // clouds as surfels), never as the simulator's meshes that the card's bins render:
            // what a real rig would have, and no ground truth in the training.
            bin_models: &object_models,
        },
        &mut stages,
    )?;

    let t = Instant::now();
    let options = EvalOptions {
        scenes: if o.quick { 2 } else { CARD_BINS },
        seed: o.seed ^ 0xCA4D,
        groups: vec![],
        examples: 1,
        save_frames: None,
        refine: Some(RefineOptions::default()),
        depth_jump_m: None,
        fragment_pixels: None,
        edge_band_px: None,
        bilinear_labels: false,
    };
    let (mut eval, sheet) = evaluate(&nets, &objects, &options, &mut |_, _| {})
        .context("scoring the zoo's nets on bin scenes")?;
    stages.record("card: evaluation on fresh bin scenes".into(), t);

    std::fs::create_dir_all(&o.out).with_context(|| format!("create {}", o.out.display()))?;
    let mut names = deploy(&nets, &o.out)?;
    if let Some(sheet) = sheet {
        kreisel_hal::fsutil::write_png_atomic(&o.out.join("eval_examples.png"), &sheet)?;
        names.push("eval_examples.png".into());
    }
    // The card names the zoo by where it is, not where it was made.
    eval.models = PathBuf::from(".");
    let files = names
        .iter()
        .map(|n| file_record(&o.out, n))
        .collect::<Result<Vec<_>>>()?;
    let total_seconds = stages.done.iter().map(|s| s.seconds).sum();
    let card = ZooCard {
        format_version: CARD_VERSION,
        command: command_of(o),
        quick: o.quick,
        known: objects.iter().map(|o| o.name.clone()).collect(),
        unseen: unseen.clone(),
        seed: o.seed,
        capture,
        sizes,
        stages: stages.done,
        total_seconds,
        resumed,
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        eval,
        files,
    };
    let md = card_markdown(&card);
    kreisel_hal::fsutil::write_atomic(&o.out.join("CARD.md"), md.as_bytes())?;
    kreisel_hal::fsutil::write_json_atomic(&o.out.join(CARD_FILE), &card)?;
    Ok(MadeZoo {
        zoo: Zoo {
            dir: o.out.clone(),
            card,
        },
        object_models,
        calibration,
    })
}

fn file_record(dir: &Path, name: &str) -> Result<ZooFile> {
    let path = dir.join(name);
    let bytes = std::fs::read(&path).with_context(|| format!("read {}", path.display()))?;
    Ok(ZooFile {
        name: name.to_string(),
        bytes: bytes.len() as u64,
        sha256: sha256_hex(&bytes),
    })
}

/// Opens the zoo in `dir`: its card read and every file it lists present with its sha256.
pub fn load_zoo(dir: &Path) -> Result<Zoo> {
    let card_path = dir.join(CARD_FILE);
    if !card_path.is_file() {
        bail!(
            "{}: no zoo here (card.json is missing; `kreisel zoo make --out {}` makes one)",
            dir.display(),
            dir.display()
        );
    }
    let card: ZooCard = kreisel_hal::fsutil::read_json(&card_path)
        .with_context(|| format!("read {}", card_path.display()))?;
    if card.format_version != CARD_VERSION {
        bail!(
            "{}: format_version {} (this build reads {CARD_VERSION})",
            card_path.display(),
            card.format_version
        );
    }
    for f in &card.files {
        let now = file_record(dir, &f.name)
            .with_context(|| format!("{}: a file it lists", card_path.display()))?;
        if now.sha256 != f.sha256 {
            bail!(
                "{}: its sha256 is {}, {} records {}",
                dir.join(&f.name).display(),
                now.sha256,
                card_path.display(),
                f.sha256
            );
        }
    }
    for needed in ["seg.onnx", "pose.onnx", "seg_net.json", "pose_net.json"] {
        if !card.files.iter().any(|f| f.name == needed) {
            bail!("{}: lists no `{needed}`", card_path.display());
        }
    }
    Ok(Zoo {
        dir: dir.to_path_buf(),
        card,
    })
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |v| format!("{v:.digits$}"))
}

/// `CARD.md`: the card for people.
pub fn card_markdown(c: &ZooCard) -> String {
    let mut s = String::new();
    s.push_str("# Kreisel default nets (zoo)\n\n");
    s.push_str(&format!(
        "Made by `{}`{} on {} logical cores in {:.0} s{}. `card.json` holds everything below.\n\n",
        c.command,
        if c.quick { " (quick sizes)" } else { "" },
        c.cores,
        c.total_seconds,
        if c.resumed {
            " (resumed from an earlier run's work: the times are this run's alone)"
        } else {
            ""
        }
    ));
    s.push_str(&format!(
        "**Objects** (class ids 1…): {}. Captured on the simulated rig ({} placements × {} \
         stops, seed {}), object models built, {} segmentation scenes of {}×{} synthesised \
         (the captured views pasted, the captured clouds heaped into {} rendered bin scenes), \
         segmentation trained {} epochs (batch {}{}), pose {} epochs on {}-px crops{}.\n\n",
        c.known.join(", "),
        2,
        c.capture.stops,
        c.seed,
        c.sizes.seg_scenes,
        c.sizes.scene.0,
        c.sizes.scene.1,
        c.sizes.bin_backgrounds,
        c.sizes.seg_epochs,
        c.sizes.seg_batch,
        match &c.sizes.seg_crop {
            Some(w) => format!(
                " of {}×{} windows, {:.0} % centred on an object",
                w.width,
                w.height,
                100.0 * w.focus
            ),
            None => String::new(),
        },
        c.sizes.pose_epochs,
        c.sizes.pose_px,
        match c.sizes.pose_bin_views {
            0 => String::new(),
            n => format!(
                " ({} samples per captured view, and {n} views per object cut from \
                 heaps of the object models)",
                c.sizes.pose_per_view
            ),
        }
    ));
    if !c.unseen.is_empty() {
        s.push_str(&format!(
            "Never shown to these nets, not even as background (the bins hold the known \
             objects only, and these are no distractors): {}, the objects they are to be \
             taught later (`kreisel demo`'s new ones).\n\n",
            c.unseen.join(", ")
        ));
    }
    s.push_str("| stage | seconds |\n|---|---:|\n");
    for st in &c.stages {
        s.push_str(&format!("| {} | {:.1} |\n", st.name, st.seconds));
    }
    let e = &c.eval;
    s.push_str(&format!(
        "\n**Figures** on {} fresh rendered bin scenes (seed {}), the runtime with ICP: mIoU {:.3} \
         (informed {:.3}).\n\n",
        e.scenes, e.seed, e.miou, e.miou_informed
    ));
    s.push_str(
        "| class | IoU | recall | mm (net) | ° (net) | mm (ICP) | ° (ICP) | ADD(-S) (ICP) |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (name, f) in &e.per_class {
        s.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} |\n",
            fmt(f.iou, 3),
            fmt(f.instance_recall, 2),
            fmt(f.pose.median_translation_mm, 1),
            fmt(f.pose.median_rotation_deg, 1),
            fmt(f.pose.median_translation_mm_icp, 1),
            fmt(f.pose.median_rotation_deg_icp, 1),
            fmt(f.pose.add_s_recall_icp, 2)
        ));
    }
    s.push_str("\n| file | bytes | sha256 |\n|---|---:|---|\n");
    for f in &c.files {
        s.push_str(&format!("| {} | {} | `{}` |\n", f.name, f.bytes, f.sha256));
    }
    s
}
