//! `kreisel onboard`: new objects learnt onto trained nets (thesis 7.2.1).
//!
//! Given nets (`--models`), the object models of the objects they know (`--objects`) and
//! captures of new objects (`--new`, and/or the capture folders appearing in `--watch DIR`),
//! it builds the new objects' object models, synthesises data of old and new objects, grows the
//! segmentation net by the new classes (every other weight kept; each epoch every scene with a
//! new object and a quarter of the others), grows the pose net by retaining its blocks and
//! copying one into each new block, and deploys the nets into `--out`.
//!
//! Everything that can be refused is refused before anything long starts: nets whose two files
//! disagree, `--objects` that are not exactly the nets' classes, a capture that cannot be read
//! or is unfinished, a new object named like a known one or twice.
//!
//! With `--watch DIR`, every capture folder in `DIR` is picked up as it completes (its
//! `capture.json` written) and its object model is built at once, while the rig may still be
//! capturing the next object; training starts when `--expect N` captures are in (without it:
//! when no capture in `DIR` is unfinished and nothing changed there for `--settle` seconds).
//! The trainings need every new class, so they start after the last capture.
//!
//! `NEW_NETS_DIR/`:
//!
//! ```text
//! work/objects/NAME/   the new objects' object models (kept for a later onboarding)
//! work/data/           the dataset of old and new objects
//! work/nets/           the trainings (their checkpoints: a rerun resumes them)
//! seg.onnx, pose.onnx, seg_net.json, …   the deployed nets (what kreisel-perceive loads)
//! onboard.json         [`OnboardReport`], written last
//! ```
//!
//! A killed onboarding is resumed by the same command: complete object models and a complete
//! dataset are kept, the trainings resume from their checkpoints. The deployed files are
//! copied one by one, atomically, `seg.onnx` last, so a folder holding `seg.onnx` holds
//! complete nets.

use crate::learn::{deploy, learn, LearnRun, LearnSizes, Stage, Stages};
use crate::rig::{model_complete, model_of};
use anyhow::{bail, Context, Result};
use kreisel_hal::capture::CaptureFolder;
use kreisel_trainer::nets::seg::SegNetConfig;
use kreisel_trainer::object_model::ObjectModelRecord;
use kreisel_trainer::train::pose::PoseNetFile;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

/// Version of `onboard.json`.
pub const ONBOARD_VERSION: u32 = 1;

/// What `kreisel onboard` is asked.
#[derive(Debug, Clone)]
pub struct OnboardOptions {
    /// The nets to start from.
    pub models: PathBuf,
    /// Object model folders of the classes the nets know (any order).
    pub objects: Vec<PathBuf>,
    /// Capture folders of the new objects.
    pub new: Vec<PathBuf>,
    /// A folder whose capture folders are picked up as they complete.
    pub watch: Option<PathBuf>,
    /// With `watch`: start training once this many new captures are in (`--new` included).
    pub expect: Option<usize>,
    /// With `watch` and no `expect`: seconds without change before the captures are taken
    /// as all there.
    pub settle_s: f64,
    pub out: PathBuf,
    pub seed: u64,
    pub quick: bool,
    /// Overrides the segmentation time budget.
    pub seg_minutes: Option<f64>,
    /// Overrides the share of old data per epoch ([`LearnSizes::old_share`]).
    pub old_share: Option<f64>,
    pub backgrounds: Vec<PathBuf>,
}

/// `onboard.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OnboardReport {
    pub format_version: u32,
    /// The nets started from.
    pub from: PathBuf,
    /// Classes the nets knew, in class order.
    pub known: Vec<String>,
    /// Classes added, in class order.
    pub new: Vec<String>,
    /// The new objects' captures and object models.
    pub captures: Vec<PathBuf>,
    pub object_models: Vec<PathBuf>,
    pub sizes: LearnSizes,
    pub stages: Vec<Stage>,
    /// When the last capture's last frame was written (its `capture.json`), Unix seconds.
    pub last_frame_unix_s: f64,
    /// When `seg.onnx` was deployed, Unix seconds.
    pub deployed_unix_s: f64,
    /// From the last captured frame to the deployed nets.
    pub onboarding_seconds: f64,
    /// Validation mIoU of the grown segmentation net (synthetic scenes).
    pub seg_val_miou: Option<f64>,
    /// Files deployed into the folder.
    pub files: Vec<String>,
}

/// The two descriptions of a nets folder (`seg_net.json`, `pose_net.json`), read once and
/// checked to agree, with the weights a growing run needs beside them.
pub fn read_nets(nets: &Path) -> Result<(SegNetConfig, PoseNetFile)> {
    let seg_path = nets.join("seg_net.json");
    let seg: SegNetConfig = kreisel_hal::fsutil::read_json(&seg_path)
        .with_context(|| format!("--models {}: read seg_net.json", nets.display()))?;
    let pose_path = nets.join("pose_net.json");
    let pose: PoseNetFile = kreisel_hal::fsutil::read_json(&pose_path)
        .with_context(|| format!("--models {}: read pose_net.json", nets.display()))?;
    let pose_names: Vec<&str> = pose.spec.objects.iter().map(|o| o.name.as_str()).collect();
    let seg_names: Vec<&str> = seg.classes.iter().skip(1).map(String::as_str).collect();
    if pose_names != seg_names {
        bail!(
            "{}: its classes {pose_names:?} are not those of {} {seg_names:?}",
            pose_path.display(),
            seg_path.display()
        );
    }
    let tuned = pose.tuned_features.as_ref().map(|t| t.file.as_str());
    for f in ["seg.safetensors", "pose_head.safetensors"]
        .into_iter()
        .chain(tuned)
    {
        if !nets.join(f).is_file() {
            bail!(
                "--models {}: no {f} (needed to grow the nets)",
                nets.display()
            );
        }
    }
    Ok((seg, pose))
}

/// The name of the object model in `dir` (`model.json`'s `name`).
fn model_name(dir: &Path) -> Result<String> {
    if !model_complete(dir) {
        bail!(
            "--objects {}: not a complete object model (model.json and report.json)",
            dir.display()
        );
    }
    let record = model_record(dir).with_context(|| format!("--objects {}", dir.display()))?;
    Ok(record.name)
}

/// The `model.json` of the object model in `dir`.
fn model_record(dir: &Path) -> Result<ObjectModelRecord> {
    Ok(kreisel_hal::fsutil::read_json(&dir.join("model.json"))?)
}

/// The known object models in the nets' class order; refuses any other set.
fn order_models(classes: &[String], objects: &[PathBuf], nets: &Path) -> Result<Vec<PathBuf>> {
    let named: Vec<(String, &PathBuf)> = objects
        .iter()
        .map(|d| Ok((model_name(d)?, d)))
        .collect::<Result<_>>()?;
    for (name, dir) in &named {
        if !classes.contains(name) {
            bail!(
                "--objects {}: its object `{name}` is not a class of --models {} ({classes:?})",
                dir.display(),
                nets.display()
            );
        }
    }
    classes
        .iter()
        .map(|c| {
            let found: Vec<&&PathBuf> = named
                .iter()
                .filter(|(n, _)| n == c)
                .map(|(_, d)| d)
                .collect();
            match found.as_slice() {
                [d] => Ok((**d).clone()),
                [] => bail!(
                    "--models {} knows `{c}`, but no --objects folder holds its object model",
                    nets.display()
                ),
                _ => bail!("--objects: `{c}` is given {} times", found.len()),
            }
        })
        .collect()
}

/// A finished capture of a new object: its folder, object name and when it was finished.
struct NewCapture {
    dir: PathBuf,
    name: String,
    finished: SystemTime,
}

/// Reads the capture in `dir`; `Ok(None)` while it is unfinished.
fn read_capture(dir: &Path) -> Result<Option<NewCapture>> {
    let folder = CaptureFolder::open(dir).with_context(|| format!("--new {}", dir.display()))?;
    if !folder.is_complete() {
        return Ok(None);
    }
    let done = dir.join("capture.json");
    let finished = std::fs::metadata(&done)
        .and_then(|m| m.modified())
        .with_context(|| format!("--new {}: time of capture.json", dir.display()))?;
    Ok(Some(NewCapture {
        dir: dir.to_path_buf(),
        name: folder.session.object.clone(),
        finished,
    }))
}

/// Refuses a new capture named like a known class or an earlier new one.
fn check_new_name(c: &NewCapture, known: &[String], earlier: &[NewCapture]) -> Result<()> {
    if known.contains(&c.name) {
        bail!(
            "--new {}: its object `{}` is already a class of the nets",
            c.dir.display(),
            c.name
        );
    }
    if let Some(e) = earlier.iter().find(|e| e.name == c.name) {
        bail!(
            "--new {} and {} both hold `{}`",
            e.dir.display(),
            c.dir.display(),
            c.name
        );
    }
    Ok(())
}

fn unix_s(t: SystemTime) -> f64 {
    t.duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// `kreisel onboard` (see the module docs); `say` hears one line per stage.
pub fn onboard(o: &OnboardOptions, say: &mut dyn FnMut(&str)) -> Result<OnboardReport> {
    let (seg, pose) = read_nets(&o.models)?;
    let known = seg.classes[1..].to_vec();
    let known_models = order_models(&known, &o.objects, &o.models)?;
    if o.new.is_empty() && o.watch.is_none() {
        bail!("give the new objects' captures (--new CAPTURE_DIR… or --watch DIR)");
    }
    if matches!((o.out.canonicalize(), o.models.canonicalize()), (Ok(a), Ok(b)) if a == b) {
        bail!("--out {}: the nets started from are there", o.out.display());
    }
    if o.out.join("onboard.json").exists() {
        bail!(
            "--out {}: an onboarding finished there already (onboard.json); choose another folder",
            o.out.display()
        );
    }
    if let Some(w) = &o.watch {
        if !w.is_dir() {
            bail!("--watch {}: not a folder", w.display());
        }
    }
    if o.expect == Some(0) {
        bail!("--expect: at least 1");
    }
    for d in &o.backgrounds {
        if !d.is_dir() {
            bail!("--backgrounds {}: not a folder", d.display());
        }
    }
    let mut sizes = LearnSizes::onboard(
        o.quick,
        (seg.input.width, seg.input.height),
        pose.input.width,
    );
    if let Some(m) = o.seg_minutes {
        if !m.is_finite() || m <= 0.0 {
            bail!("--seg-minutes: must be above 0");
        }
        sizes.seg_minutes = Some(m);
    }
    if let Some(share) = o.old_share {
        if !(0.0..=1.0).contains(&share) {
            bail!("--old-share {share}: must be in [0, 1]");
        }
        sizes.old_share = share;
    }
    // The given captures are checked whole before anything is built.
    let mut captures: Vec<NewCapture> = Vec::new();
    for dir in &o.new {
        let Some(c) = read_capture(dir)? else {
            bail!(
                "--new {}: the capture is unfinished (no capture.json): resume it with the same \
                 `kreisel rig capture` command, or pass its folder's parent as --watch",
                dir.display()
            );
        };
        check_new_name(&c, &known, &captures)?;
        captures.push(c);
    }

    let work = o.out.join("work");
    let objects_dir = work.join("objects");
    std::fs::create_dir_all(&objects_dir)
        .with_context(|| format!("create {}", objects_dir.display()))?;
    let mut stages = Stages::new(say);
    let mut new_models = Vec::new();
    for c in &captures {
        new_models.push(model_new(c, &objects_dir, &mut stages)?);
    }
    if let Some(w) = &o.watch {
        watch(
            w,
            o,
            &known,
            &mut captures,
            &mut new_models,
            &objects_dir,
            &mut stages,
        )?;
    }
    let last_frame = captures
        .iter()
        .map(|c| c.finished)
        .max()
        .context("no new capture")?;

    let models: Vec<PathBuf> = known_models.iter().chain(&new_models).cloned().collect();
    let views = new_models
        .iter()
        .map(|m| {
            let record =
                model_record(m).with_context(|| format!("object model {}", m.display()))?;
            Ok(record.views)
        })
        .collect::<Result<Vec<u32>>>()?;
    sizes.fit_pose_views(o.quick, views.into_iter().min().unwrap_or(0));
    let nets = work.join("nets");
    let procedural = kreisel_sim::objects::procedural_names();
    let bin_exclude: Vec<String> = captures
        .iter()
        .filter(|c| procedural.contains(&c.name.as_str()))
        .map(|c| c.name.clone())
        .collect();
    learn(
        &LearnRun {
            models: &models,
            from: Some(&o.models),
            sizes: &sizes,
            seed: o.seed,
            backgrounds: &o.backgrounds,
            data: &work.join("data"),
            nets: &nets,
            phase: "onboard",
            bin_exclude: &bin_exclude,
            bin_models: &new_models,
        },
        &mut stages,
    )?;
    let t = Instant::now();
    let files = deploy(&nets, &o.out)?;
    let deployed = SystemTime::now();
    stages.record("onboard: deploy".into(), t);
    let seg_val_miou =
        kreisel_hal::fsutil::read_json::<serde_json::Value>(&nets.join("seg_report.json"))
            .ok()
            .and_then(|v| v.get("val_miou").and_then(serde_json::Value::as_f64));
    let report = OnboardReport {
        format_version: ONBOARD_VERSION,
        from: o.models.clone(),
        known,
        new: captures.iter().map(|c| c.name.clone()).collect(),
        captures: captures.iter().map(|c| c.dir.clone()).collect(),
        object_models: new_models,
        sizes,
        stages: stages.done,
        last_frame_unix_s: unix_s(last_frame),
        deployed_unix_s: unix_s(deployed),
        onboarding_seconds: deployed
            .duration_since(last_frame)
            .unwrap_or_default()
            .as_secs_f64(),
        seg_val_miou,
        files,
    };
    kreisel_hal::fsutil::write_json_atomic(&o.out.join("onboard.json"), &report)?;
    Ok(report)
}

/// The object model of a new capture in `objects_dir/NAME` (kept when complete already).
fn model_new(c: &NewCapture, objects_dir: &Path, stages: &mut Stages) -> Result<PathBuf> {
    let model = objects_dir.join(&c.name);
    if model_complete(&model) {
        stages.note(&format!("object model {}: complete already", c.name));
    } else {
        let t = Instant::now();
        model_of(&c.dir, &model)?;
        stages.record(format!("object model {}", c.name), t);
    }
    Ok(model)
}

/// Picks up the capture folders of `dir` as they complete, each modelled at once.
fn watch(
    dir: &Path,
    o: &OnboardOptions,
    known: &[String],
    captures: &mut Vec<NewCapture>,
    models: &mut Vec<PathBuf>,
    objects_dir: &Path,
    stages: &mut Stages,
) -> Result<()> {
    let started = Instant::now();
    let mut last_change = Instant::now();
    let mut last_seen: Vec<PathBuf> = Vec::new();
    let mut told = String::new();
    loop {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("--watch {}: list", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        entries.sort();
        if entries != last_seen {
            last_change = Instant::now();
            last_seen = entries.clone();
        }
        let mut unfinished = 0;
        for e in &entries {
            if captures.iter().any(|c| &c.dir == e) {
                continue;
            }
            if !e.join("session.json").is_file() {
                // A capture just begun (or a folder that is none): not yet readable.
                unfinished += 1;
                continue;
            }
            match read_capture(e)? {
                Some(c) => {
                    check_new_name(&c, known, captures)?;
                    stages.note(&format!(
                        "watch: capture of `{}` complete after {:.1} s",
                        c.name,
                        started.elapsed().as_secs_f64()
                    ));
                    models.push(model_new(&c, objects_dir, stages)?);
                    captures.push(c);
                    last_change = Instant::now();
                }
                None => unfinished += 1,
            }
        }
        let enough = match o.expect {
            Some(n) => captures.len() >= n,
            None => {
                !captures.is_empty()
                    && unfinished == 0
                    && last_change.elapsed().as_secs_f64() >= o.settle_s
            }
        };
        if enough {
            return Ok(());
        }
        let line = format!(
            "watch {}: {} capture(s) in, {unfinished} unfinished{}",
            dir.display(),
            captures.len(),
            o.expect
                .map_or(String::new(), |n| format!(", waiting for {n}"))
        );
        if line != told {
            stages.note(&line);
            told = line;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}
