//! What the zoo, onboarding and the demo share: the sizes of a learning run, the stages timed
//! as they end, and one learning run (synthetic data → segmentation net → pose net).

use anyhow::{Context, Result};
use kreisel_trainer::synth::run::{run_synth, Quiet, SynthConfig};
use kreisel_trainer::train::data::{Augment, Crop};
use kreisel_trainer::train::pose::{train_pose, PoseTrainConfig};
use kreisel_trainer::train::seg::{train_seg, SegTrainConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// One stage and its wall time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stage {
    pub name: String,
    pub seconds: f64,
}

/// The stages done so far, each told as it ends.
pub struct Stages<'a> {
    pub done: Vec<Stage>,
    pub say: &'a mut dyn FnMut(&str),
}

impl<'a> Stages<'a> {
    pub fn new(say: &'a mut dyn FnMut(&str)) -> Self {
        Stages {
            done: Vec::new(),
            say,
        }
    }

    /// Records a stage that began at `t`.
    pub fn record(&mut self, name: String, t: Instant) {
        self.push(name, t.elapsed().as_secs_f64());
    }

    /// Records a stage that took `seconds`.
    pub fn push(&mut self, name: String, seconds: f64) {
        (self.say)(&format!("{name:<44} {seconds:>8.1} s"));
        self.done.push(Stage { name, seconds });
    }

    /// Tells a line that is not a stage.
    pub fn note(&mut self, line: &str) {
        (self.say)(line);
    }
}

/// The sizes of one learning run (synthetic data and the two trainings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnSizes {
    /// Segmentation scenes synthesised (a fifth go to validation).
    pub seg_scenes: u32,
    /// Pose samples per object view.
    pub pose_per_view: u32,
    /// Pose sample size (pixels, the thesis's 320-px scale).
    pub pose_size: u32,
    /// Segmentation scene size = the net's input (width, height).
    pub scene: (u32, u32),
    /// Rendered empty-bin backgrounds among the synthesiser's backgrounds.
    pub bin_backgrounds: usize,
    /// Segmentation epochs …
    pub seg_epochs: u32,
    /// … or minutes, whichever ends first.
    pub seg_minutes: Option<f64>,
    /// Validations before the segmentation training's last on at most this many scenes
    /// (`SegTrainConfig::progress_val_scenes`): under a time budget they cost training.
    #[serde(default)]
    pub seg_progress_val_scenes: Option<usize>,
    /// … at least this many seconds of training apart (`SegTrainConfig::progress_val_every_s`).
    #[serde(default)]
    pub seg_progress_val_every_s: Option<f64>,
    pub seg_batch: usize,
    /// Segmentation trained on windows of the scenes (`kreisel train seg --crop`), centred
    /// on the new classes' pixels under `--from`; `None`: whole frames.
    #[serde(default)]
    pub seg_crop: Option<Crop>,
    pub pose_epochs: u32,
    /// The pose net's crop size (pixels).
    pub pose_px: u32,
    pub pose_batch: usize,
    /// Training views per object cut from simulated heaps of the object models for the pose
    /// set (`kreisel train synth --pose-bin-views`; 0: none, as cards written before it).
    #[serde(default)]
    pub pose_bin_views: u32,
    /// Onboarding (`--from`): the share of the scenes and pose samples without a new object
    /// that each epoch also takes (thesis 7.2.1: the old data in reduced share).
    #[serde(default = "default_old_share")]
    pub old_share: f64,
}

/// Pose training views cut from heaps per object ([`LearnSizes::pose_bin_views`]) in the zoo:
/// with 40, the zoo pose net's own rotation on 40 fresh bin scenes 60.7° → 47.3° (BENCHMARKS.md,
/// "Views cut from heaps") …
pub const ZOO_BIN_VIEWS: u32 = 40;
/// … and in its quick version (the tests': the path taken, and reproduced, in a second).
pub const QUICK_BIN_VIEWS: u32 = 2;

fn default_old_share() -> f64 {
    0.25
}

impl LearnSizes {
    /// Onboarding's pose samples per new object (full size): 4 of each of the 72 views that
    /// 36 stops in two sequences give, the set the onboarding's pose stage is timed on.
    pub const ONBOARD_POSE_SAMPLES: u32 = 288;

    /// Fits `pose_per_view` to captures of `views` views (the fewest of the new objects'), so
    /// that each new object gets about [`Self::ONBOARD_POSE_SAMPLES`] pose samples however
    /// many stops its capture made: 4 per view of 72 views, 12 of 24, 1 of 288 or more. The
    /// quick sizes keep theirs. `views` of 0 (no view) leaves the sizes as they are.
    pub fn fit_pose_views(&mut self, quick: bool, views: u32) {
        if !quick && views > 0 {
            self.pose_per_view = Self::ONBOARD_POSE_SAMPLES.div_ceil(views).clamp(1, 60);
        }
    }

    /// The default nets of `models/zoo` (`quick`: the tests' small version). Segmentation is
    /// bounded by epochs, not minutes, so that the nets do not depend on how busy the machine
    /// is. The zoo is made once, so it takes the onboarding's amount of data (1280 scenes, 48
    /// rendered bin backgrounds): against 480 scenes and 24 bins, the card's mIoU 0.811 →
    /// 0.862 (BENCHMARKS.md, "Zoo"). It trains on windows of the scenes as onboarding does
    /// ([`half_scene_crop`], three quarters centred on an object), in batches of 16: an epoch is
    /// one window per scene, and 60 of them took four fifths of the time of 20 epochs of whole
    /// frames in batches of 8 (980 s against 1224 s) for the card's mIoU 0.862 → 0.877. The
    /// validations before the last take 64 scenes (`seg_progress_val_scenes`); the last, all.
    /// Its pose net takes 20 samples of each of the 72 captured views (36 stops × 2
    /// placements) and of [`ZOO_BIN_VIEWS`] views per object cut from heaps, for 20 epochs, a
    /// few minutes: the zoo has no time budget.
    pub fn zoo(quick: bool) -> Self {
        if quick {
            LearnSizes {
                seg_scenes: 40,
                pose_per_view: 4,
                pose_size: 64,
                scene: (160, 120),
                bin_backgrounds: 2,
                seg_epochs: 4,
                seg_minutes: None,
                seg_progress_val_scenes: None,
                seg_progress_val_every_s: None,
                seg_batch: 4,
                seg_crop: Some(half_scene_crop((160, 120))),
                pose_epochs: 2,
                pose_px: 32,
                pose_batch: 8,
                pose_bin_views: QUICK_BIN_VIEWS,
                old_share: 0.25,
            }
        } else {
            LearnSizes {
                seg_scenes: 1280,
                pose_per_view: 20,
                pose_size: 320,
                scene: (320, 240),
                bin_backgrounds: 48,
                seg_epochs: 60,
                seg_minutes: None,
                seg_progress_val_scenes: Some(64),
                seg_progress_val_every_s: None,
                seg_batch: 16,
                seg_crop: Some(half_scene_crop((320, 240))),
                pose_epochs: 20,
                pose_px: 96,
                pose_batch: 32,
                pose_bin_views: ZOO_BIN_VIEWS,
                old_share: 0.25,
            }
        }
    }

    /// Onboarding new objects onto nets whose input is `scene` and pose crop `pose_px`
    /// (`quick`: the tests' small version). Segmentation gets a time budget: onboarding must
    /// end within minutes. It trains on windows ([`half_scene_crop`]), three quarters of them
    /// centred on a new object, in batches of 16: against whole frames in batches of 8, 75
    /// instead of 17 images per second and the new objects' mIoU 0.62 → 0.65 on average over
    /// single runs (BENCHMARKS.md, "Demo"). Its pose set takes 4 samples of each captured
    /// view: with the 72 views of 36 stops as many as 12 of the 24 views of 12 stops took, in
    /// the same seconds; [`LearnSizes::fit_pose_views`] fits that to captures of other stops.
    /// No views cut from heaps: with 20 per object its six-epoch pose net gained nothing
    /// measurable on the demo's bins (the net's own angle and ADD(-S) after ICP moved either way
    /// by more than the views could explain) for 29 s more, past its 300-s goal (BENCHMARKS.md,
    /// "Views cut from heaps").
    pub fn onboard(quick: bool, scene: (u32, u32), pose_px: u32) -> Self {
        let crop = Some(half_scene_crop(scene));
        if quick {
            LearnSizes {
                seg_scenes: 40,
                pose_per_view: 4,
                pose_size: 64,
                scene,
                bin_backgrounds: 2,
                seg_epochs: 2,
                seg_minutes: None,
                seg_progress_val_scenes: None,
                seg_progress_val_every_s: None,
                seg_batch: 4,
                seg_crop: crop,
                pose_epochs: 2,
                pose_px,
                pose_batch: 8,
                pose_bin_views: 0,
                old_share: 0.25,
            }
        } else {
            LearnSizes {
                seg_scenes: 1280,
                pose_per_view: 4,
                pose_size: 320,
                scene,
                bin_backgrounds: 48,
                seg_epochs: 40,
                seg_minutes: Some(3.75),
                seg_progress_val_scenes: Some(64),
                seg_progress_val_every_s: None,
                seg_batch: 16,
                seg_crop: crop,
                pose_epochs: 6,
                pose_px,
                pose_batch: 32,
                pose_bin_views: 0,
                old_share: 0.25,
            }
        }
    }
}

/// The segmentation training's window on scenes of `scene` (width, height): half the width
/// and half the height rounded up to a multiple of 16 (160 × 128 of 320 × 240), at least 32 and
/// at most the scene; [`Crop::DEFAULT_FOCUS`] of them centred on a focus class's pixel.
pub fn half_scene_crop(scene: (u32, u32)) -> Crop {
    Crop {
        width: (scene.0 / 2).max(32).min(scene.0),
        height: (scene.1 / 2)
            .div_ceil(16)
            .saturating_mul(16)
            .max(32)
            .min(scene.1),
        focus: Crop::DEFAULT_FOCUS,
    }
}

/// Where one learning run writes, and from what.
pub struct LearnRun<'a> {
    /// Object model folders, in class order (class id = index + 1).
    pub models: &'a [PathBuf],
    /// Nets to start from (their classes must begin `models`' names).
    pub from: Option<&'a Path>,
    pub sizes: &'a LearnSizes,
    pub seed: u64,
    pub backgrounds: &'a [PathBuf],
    /// The dataset folder; a complete one (its `summary.json` written) is used as it is.
    pub data: &'a Path,
    /// The nets folder; a rerun resumes the trainings' checkpoints there.
    pub nets: &'a Path,
    /// Stage names begin with this (`known`, `onboard`).
    pub phase: &'a str,
    /// Procedural objects kept out of the rendered bin backgrounds and the distractors: the new
    /// objects of an onboarding (a newly captured object exists only in its capture, so its
    /// class must be learnt from its captured views and cloud alone; rendering the simulator's
    /// own mesh of it into the training backgrounds would feed the evaluation's ground truth
    /// into the training), and for the zoo the objects it is to be taught later.
    pub bin_exclude: &'a [String],
    /// Object model folders whose captured clouds are heaped into the rendered bin backgrounds
    /// (as surfels, labelled with their class): the new objects of an onboarding, shown lying in
    /// a bin as the known objects are, from what their capture holds and nothing else.
    pub bin_models: &'a [PathBuf],
}

/// Synthetic data, segmentation net and pose net of `run.models` into `run.nets`.
pub fn learn(run: &LearnRun, stages: &mut Stages) -> Result<()> {
    let (data, nets, phase, sizes) = (run.data, run.nets, run.phase, run.sizes);
    let t = Instant::now();
    if data.join("summary.json").is_file() {
        stages.note(&format!(
            "{phase}: using the complete dataset in {}",
            data.display()
        ));
    } else {
        let mut config = SynthConfig {
            seed: run.seed,
            seg_scenes: sizes.seg_scenes,
            ..SynthConfig::default()
        };
        config.pose.per_view = sizes.pose_per_view;
        config.pose.bin_views = sizes.pose_bin_views;
        config.pose.size_px = sizes.pose_size;
        (config.seg.width_px, config.seg.height_px) = sizes.scene;
        config.backgrounds.bin_scenes = sizes.bin_backgrounds;
        config.backgrounds.photo_dirs = run.backgrounds.to_vec();
        config.backgrounds.bin_exclude = run.bin_exclude.to_vec();
        config.backgrounds.bin_models = run.bin_models.to_vec();
        // An unfinished dataset (a killed run) is made again from nothing.
        run_synth(run.models, data, &config, true, &Quiet)
            .with_context(|| format!("synthetic data into {}", data.display()))?;
    }
    stages.record(format!("{phase}: synthetic data"), t);
    let t = Instant::now();
    let seg = SegTrainConfig {
        seed: run.seed,
        epochs: Some(sizes.seg_epochs),
        minutes: sizes.seg_minutes,
        progress_val_scenes: sizes.seg_progress_val_scenes,
        progress_val_every_s: sizes.seg_progress_val_every_s,
        batch: sizes.seg_batch,
        from: run.from.map(Path::to_path_buf),
        old_share: sizes.old_share,
        augment: Augment {
            crop: sizes.seg_crop,
            ..Augment::default()
        },
        ..SegTrainConfig::default()
    };
    train_seg(data, nets, &seg, &Quiet)
        .with_context(|| format!("segmentation net into {}", nets.display()))?;
    stages.record(format!("{phase}: segmentation net"), t);
    let t = Instant::now();
    let pose = PoseTrainConfig {
        seed: run.seed,
        epochs: Some(sizes.pose_epochs),
        input_px: sizes.pose_px,
        batch: sizes.pose_batch,
        from: run.from.map(Path::to_path_buf),
        old_share: sizes.old_share,
        ..PoseTrainConfig::default()
    };
    train_pose(data, nets, nets, &pose, &Quiet)
        .with_context(|| format!("pose net into {}", nets.display()))?;
    stages.record(format!("{phase}: pose net"), t);
    Ok(())
}

/// The files of a nets folder that the runtime, `kreisel eval` and a later `--from` need, in
/// the order they are deployed: the two ONNX files last, `seg.onnx` the very last, so a
/// folder with `seg.onnx` is complete. `pose_features.safetensors` exists only for a pose net
/// with its own fine-tuned extractor (which its `pose_net.json` names).
pub const DEPLOYED: [&str; 11] = [
    "seg_net.json",
    "seg.safetensors",
    "seg_report.json",
    "seg_curves.png",
    "pose_features.safetensors",
    "pose_net.json",
    "pose_head.safetensors",
    "pose_curves.png",
    "pose_report.json",
    "pose.onnx",
    "seg.onnx",
];

/// Copies the deployed files of the nets folder `from` into `to`, each atomically, in the
/// order of [`DEPLOYED`]; files a net folder may lack (curves, a fine-tuned extractor) are
/// skipped, and an extractor left in `to` by earlier nets is removed. Returns the names copied.
pub fn deploy(from: &Path, to: &Path) -> Result<Vec<String>> {
    const OPTIONAL_FEATURES: &str = kreisel_trainer::train::pose::TUNED_FEATURES_FILE;
    std::fs::create_dir_all(to).with_context(|| format!("create {}", to.display()))?;
    let mut copied = Vec::new();
    for name in DEPLOYED {
        let src = from.join(name);
        if !src.is_file() {
            if name.ends_with(".png") {
                continue;
            }
            if name == OPTIONAL_FEATURES {
                let stale = to.join(name);
                if stale.is_file() {
                    std::fs::remove_file(&stale)
                        .with_context(|| format!("remove {}", stale.display()))?;
                }
                continue;
            }
            anyhow::bail!("{}: missing from the trained nets", src.display());
        }
        let bytes = std::fs::read(&src).with_context(|| format!("read {}", src.display()))?;
        kreisel_hal::fsutil::write_atomic(&to.join(name), &bytes)
            .with_context(|| format!("write {}", to.join(name).display()))?;
        copied.push(name.to_string());
    }
    Ok(copied)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn onboarding_fits_its_pose_samples_per_view_to_the_captures_views() {
        let full = |views| {
            let mut s = LearnSizes::onboard(false, (320, 240), 96);
            s.fit_pose_views(false, views);
            s.pose_per_view
        };
        // The default captures (36 stops, two sequences) keep the timed 4 per view.
        assert_eq!(
            full(72),
            LearnSizes::onboard(false, (320, 240), 96).pose_per_view
        );
        assert_eq!(full(72), 4);
        assert_eq!(full(24), 12);
        assert_eq!(full(25), 12);
        assert_eq!(full(1000), 1);
        assert_eq!(full(2), 60);
        assert_eq!(full(0), 4);
        let mut quick = LearnSizes::onboard(true, (160, 120), 64);
        quick.fit_pose_views(true, 24);
        assert_eq!(quick, LearnSizes::onboard(true, (160, 120), 64));
    }

    #[test]
    fn the_window_is_half_the_scene_in_rows_of_16_and_the_zoo_and_onboarding_share_it() {
        for (scene, want) in [
            ((320, 240), (160, 128)),
            ((160, 120), (80, 64)),
            ((640, 480), (320, 240)),
            ((48, 40), (32, 32)),
        ] {
            let c = half_scene_crop(scene);
            assert_eq!((c.width, c.height), want, "{scene:?}");
            assert_eq!(c.focus, Crop::DEFAULT_FOCUS);
            c.check(scene.0, scene.1).unwrap();
        }
        for quick in [false, true] {
            let zoo = LearnSizes::zoo(quick);
            assert_eq!(zoo.seg_crop, Some(half_scene_crop(zoo.scene)), "{quick}");
            let onboard = LearnSizes::onboard(quick, zoo.scene, zoo.pose_px);
            assert_eq!(onboard.seg_crop, zoo.seg_crop, "{quick}");
        }
    }

    #[test]
    fn deploy_copies_every_file_with_seg_onnx_last_and_names_a_missing_one() {
        let tmp = tempfile::tempdir().unwrap();
        let (from, to) = (tmp.path().join("nets"), tmp.path().join("out"));
        std::fs::create_dir_all(&from).unwrap();
        for name in DEPLOYED {
            if name != "pose_curves.png" && name != "pose_features.safetensors" {
                std::fs::write(from.join(name), name).unwrap();
            }
        }
        // An extractor of earlier nets in the target does not outlive them.
        std::fs::create_dir_all(&to).unwrap();
        std::fs::write(to.join("pose_features.safetensors"), "old").unwrap();
        let copied = deploy(&from, &to).unwrap();
        assert!(!to.join("pose_features.safetensors").exists());
        assert_eq!(copied.last().map(String::as_str), Some("seg.onnx"));
        assert!(!copied.contains(&"pose_curves.png".to_string()));
        assert_eq!(
            std::fs::read_to_string(to.join("pose.onnx")).unwrap(),
            "pose.onnx"
        );
        // Nothing half-written is left beside the files.
        let names: Vec<String> = std::fs::read_dir(&to)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        assert_eq!(names.len(), copied.len(), "{names:?}");

        std::fs::remove_file(from.join("pose.onnx")).unwrap();
        let other = tmp.path().join("other");
        let e = deploy(&from, &other).unwrap_err().to_string();
        assert!(e.contains("pose.onnx") && e.contains("missing"), "{e}");
        assert!(
            !other.join("seg.onnx").exists(),
            "seg.onnx marks complete nets"
        );
    }
}
