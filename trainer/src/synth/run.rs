//! `kreisel train synth`: the whole dataset from object model folders (see the module docs of
//! [`crate::synth`] for the folder it writes).

use super::background::{BackgroundBank, BackgroundConfig};
use super::bin_views::bin_views;
use super::bop;
use super::pose::{generate_pose_sample, PoseConfig, PoseSampleRecord};
use super::rendered::rendered_views;
use super::seg::distractors::DistractorBank;
use super::seg::{generate_scene, write_scene, SegConfig, SegContext, SegSceneRecord};
use super::sheet;
use super::source::{load_model, ObjectModel, SplitRecord, View};
use super::{Split, SYNTH_FORMAT_VERSION};
use crate::error::{Result, TrainError};
use kreisel_hal::fsutil::write_json_atomic;
use kreisel_models::classes::ClassList;
use kreisel_models::symmetry::Symmetry;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything `kreisel train synth` can be told.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    pub seed: u64,
    /// Segmentation scenes in all (split by `val_fraction`).
    pub seg_scenes: u32,
    /// Share of each class's captured views (and of the segmentation scenes) for validation.
    pub val_fraction: f64,
    /// Distractor cut-outs rendered for the segmentation scenes.
    pub distractors: usize,
    pub seg: SegConfig,
    pub pose: PoseConfig,
    pub backgrounds: BackgroundConfig,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            seg_scenes: 1000,
            val_fraction: 0.2,
            distractors: 24,
            seg: SegConfig::default(),
            pose: PoseConfig::default(),
            backgrounds: BackgroundConfig::default(),
        }
    }
}

/// Long work reports here (the CLI draws progress bars).
pub trait Progress: Sync {
    /// A stage of `total` items begins.
    fn stage(&self, name: &str, total: u64);
    /// `n` more items of the current stage are done.
    fn advance(&self, n: u64);
    /// A line worth showing a person (a validation result, a resumed run).
    fn note(&self, _line: &str) {}
}

/// Progress reported nowhere.
pub struct Quiet;

impl Progress for Quiet {
    fn stage(&self, _: &str, _: u64) {}
    fn advance(&self, _: u64) {}
}

/// A count per split.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PerSplit {
    pub train: u64,
    pub val: u64,
}

impl PerSplit {
    pub fn add(&mut self, split: Split, n: u64) {
        match split {
            Split::Train => self.train += n,
            Split::Val => self.val += n,
        }
    }

    pub fn get(&self, split: Split) -> u64 {
        match split {
            Split::Train => self.train,
            Split::Val => self.val,
        }
    }

    pub fn total(&self) -> u64 {
        self.train + self.val
    }
}

/// One class in `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassSummary {
    pub id: u8,
    pub name: String,
    pub model_dir: PathBuf,
    pub symmetry: Symmetry,
    /// Side of the class's pose crop in camera pixels …
    pub pose_crop_px: u32,
    /// … at this distance of the object origin (the views' median), metres.
    pub pose_reference_distance_m: f64,
    /// Captured views per split.
    pub views: PerSplit,
    /// Views rendered from the object model for the pose samples (training split; fewer than
    /// asked when some left the image).
    #[serde(default)]
    pub rendered_views: u32,
    /// Views cut from simulated heaps of the object models for the pose samples (training
    /// split; fewer than asked when the heaps did not show the object often enough).
    #[serde(default)]
    pub bin_views: u32,
    /// Pasted instances in segmentation scenes.
    pub seg_instances: PerSplit,
    /// Labelled pixels in segmentation scenes (pasted and annotated in bin backgrounds).
    pub seg_pixels: PerSplit,
    /// Pose samples written.
    pub pose_samples: PerSplit,
    /// Pose samples with an occluder.
    pub pose_occluded: PerSplit,
    /// Occluder draws discarded for hiding more than the limit (each was redrawn).
    pub pose_discarded_draws: PerSplit,
}

/// `summary.json`: written last.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub format_version: u32,
    pub seed: u64,
    pub config: SynthConfig,
    pub classes: Vec<ClassSummary>,
    /// Totals per split: `views`, `seg_scenes`, `seg_instances`, `seg_distractors`,
    /// `pose_samples`.
    pub splits: BTreeMap<String, BTreeMap<String, u64>>,
    /// Backgrounds used: bin scenes (annotated) and photos.
    pub backgrounds: BTreeMap<String, u64>,
}

/// `timings.json`: wall time per stage and throughput (not part of the data).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    pub threads: usize,
    pub load_s: f64,
    pub backgrounds_s: f64,
    pub seg_s: f64,
    pub pose_s: f64,
    /// Rendering the pose set's views from the object models (part of `pose_s`).
    #[serde(default)]
    pub rendered_views_s: f64,
    /// Cutting the pose set's views from simulated heaps (part of `pose_s`).
    #[serde(default)]
    pub bin_views_s: f64,
    pub sheets_s: f64,
    pub seg_scenes_per_s: f64,
    pub pose_samples_per_s: f64,
}

/// Entries of a dataset folder this command writes (and `force` replaces).
const OUTPUTS: [&str; 8] = [
    "summary.json",
    "classes.json",
    "timings.json",
    "splits.json",
    "seg_contact_sheet.png",
    "pose_contact_sheet.png",
    "seg",
    "pose",
];

/// Builds the dataset of `model_dirs` (one class each, ids in this order) into `out`.
/// An `out` holding a dataset is refused unless `force` (which replaces only this command's
/// files there).
pub fn run_synth(
    model_dirs: &[PathBuf],
    out: &Path,
    config: &SynthConfig,
    force: bool,
    progress: &dyn Progress,
) -> Result<(Summary, Timings)> {
    if model_dirs.is_empty() {
        return Err(TrainError::invalid(
            "MODEL_DIR",
            "give at least one object model folder",
        ));
    }
    if !(0.0..1.0).contains(&config.val_fraction) {
        return Err(TrainError::invalid(
            "val_fraction",
            format!("{} is not in [0, 1)", config.val_fraction),
        ));
    }
    if config.pose.size_px < 16 || config.seg.width_px < 16 || config.seg.height_px < 16 {
        return Err(TrainError::invalid(
            "size",
            "images must be at least 16 pixels wide",
        ));
    }
    if config.pose.size_px > 4096 {
        return Err(TrainError::invalid("pose.size_px", "at most 4096 pixels"));
    }
    if config.pose.per_view == 0 || config.pose.per_view >= 1 << 24 {
        return Err(TrainError::invalid(
            "pose.per_view",
            "must be 1 ..= 16777215",
        ));
    }
    if config.pose.bin_views > 100_000 {
        return Err(TrainError::invalid(
            "pose.bin_views",
            "at most 100000 per object",
        ));
    }
    if config.pose.rendered_views > 100_000 {
        return Err(TrainError::invalid(
            "pose.rendered_views",
            "at most 100000 per object",
        ));
    }
    if !(0.0..=1.0).contains(&config.pose.occlusion_probability)
        || !(0.0..=1.0).contains(&config.pose.max_occlusion)
    {
        return Err(TrainError::invalid(
            "pose.occlusion_probability / pose.max_occlusion",
            "must be in [0, 1]",
        ));
    }
    config.seg.validate()?;
    prepare_out(out, force)?;
    let mut timings = Timings {
        threads: rayon::current_num_threads(),
        ..Timings::default()
    };

    let t = Instant::now();
    progress.stage("loading models", model_dirs.len() as u64);
    let mut models: Vec<ObjectModel> = model_dirs
        .par_iter()
        .enumerate()
        .map(|(i, dir)| {
            let m = load_model(dir, (i + 1) as u8, config.seed, config.val_fraction);
            progress.advance(1);
            m
        })
        .collect::<Result<_>>()?;
    let names: Vec<&str> = models.iter().map(|m| m.name.as_str()).collect();
    let classes = ClassList::from_names(&names).ok_or_else(|| {
        TrainError::invalid(
            "MODEL_DIR",
            format!("object names must be unique and at most 254: {names:?}"),
        )
    })?;
    write_json_atomic(&out.join("classes.json"), &classes)?;
    write_json_atomic(
        &out.join("splits.json"),
        &SplitRecord::of(&models, config.val_fraction),
    )?;
    timings.load_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    progress.stage("backgrounds", 1);
    let backgrounds = BackgroundBank::build(&config.backgrounds, &classes, config.seed)?;
    let distractors = DistractorBank::build(
        &classes,
        &backgrounds,
        config.seed,
        config.distractors,
        &config.backgrounds.bin_exclude,
    )?;
    progress.advance(1);
    timings.backgrounds_s = t.elapsed().as_secs_f64();

    let mut class_summaries: Vec<ClassSummary> = models
        .iter()
        .map(|m| {
            let mut views = PerSplit::default();
            for v in &m.views {
                views.add(v.split, 1);
            }
            ClassSummary {
                id: m.class_id,
                name: m.name.clone(),
                model_dir: m.dir.clone(),
                symmetry: m.symmetry.clone(),
                pose_crop_px: m.pose_crop_px,
                pose_reference_distance_m: m.reference_distance_m,
                views,
                rendered_views: 0,
                bin_views: 0,
                seg_instances: PerSplit::default(),
                seg_pixels: PerSplit::default(),
                pose_samples: PerSplit::default(),
                pose_occluded: PerSplit::default(),
                pose_discarded_draws: PerSplit::default(),
            }
        })
        .collect();
    let mut splits: BTreeMap<String, BTreeMap<String, u64>> = BTreeMap::new();
    for s in Split::ALL {
        let entry = splits.entry(s.name().into()).or_default();
        entry.insert(
            "views".into(),
            class_summaries.iter().map(|c| c.views.get(s)).sum(),
        );
    }

    // Segmentation scenes.
    let t = Instant::now();
    let has_val_views = models
        .iter()
        .any(|m| m.views_of(Split::Val).next().is_some());
    let val_scenes = if has_val_views {
        (config.seg_scenes as f64 * config.val_fraction).round() as u32
    } else {
        0
    };
    let plan: Vec<(Split, u32)> = (0..config.seg_scenes - val_scenes)
        .map(|i| (Split::Train, i))
        .chain((0..val_scenes).map(|i| (Split::Val, i)))
        .collect();
    progress.stage("segmentation scenes", plan.len() as u64);
    let ctx = SegContext {
        seed: config.seed,
        config: &config.seg,
        classes: &classes,
        models: &models,
        backgrounds: &backgrounds,
        distractors: &distractors,
    };
    let seg_records: Vec<SegSceneRecord> = plan
        .par_iter()
        .map(|&(split, index)| {
            let scene = generate_scene(&ctx, split, index);
            write_scene(&out.join("seg").join(split.name()), &scene)?;
            progress.advance(1);
            Ok(scene.record)
        })
        .collect::<Result<_>>()?;
    for s in Split::ALL {
        let entry = splits.entry(s.name().into()).or_default();
        let of_split: Vec<&SegSceneRecord> = seg_records.iter().filter(|r| r.split == s).collect();
        entry.insert("seg_scenes".into(), of_split.len() as u64);
        let (mut instances, mut distractor_count) = (0u64, 0u64);
        for r in &of_split {
            for i in &r.instances {
                if i.distractor {
                    distractor_count += 1;
                } else {
                    instances += 1;
                    if let Some(c) = class_summaries.iter_mut().find(|c| c.id == i.class_id) {
                        c.seg_instances.add(s, 1);
                    }
                }
            }
            for (class_id, px) in r.class_pixels.iter() {
                if let Some(c) = class_summaries.iter_mut().find(|c| c.id == *class_id) {
                    c.seg_pixels.add(s, *px as u64);
                }
            }
        }
        entry.insert("seg_instances".into(), instances);
        entry.insert("seg_distractors".into(), distractor_count);
    }
    timings.seg_s = t.elapsed().as_secs_f64();
    timings.seg_scenes_per_s = rate(seg_records.len(), timings.seg_s);

    // Pose samples: one BOP scene per class and split, K per view, ids in (view, rotation) order.
    let t = Instant::now();
    if config.pose.rendered_views > 0 {
        let t_render = Instant::now();
        progress.stage("rendering pose views", models.len() as u64);
        let rendered: Vec<Vec<View>> = models
            .par_iter()
            .map(|m| {
                let what = m.dir.join("cloud.ply").display().to_string();
                let views = rendered_views(
                    &m.cloud,
                    &what,
                    &m.intrinsics,
                    config.seed,
                    m.class_id,
                    config.pose.rendered_views,
                    m.reference_distance_m,
                )?;
                progress.advance(1);
                Ok(views)
            })
            .collect::<Result<_>>()?;
        for ((m, views), c) in models
            .iter_mut()
            .zip(rendered)
            .zip(class_summaries.iter_mut())
        {
            c.rendered_views = views.len() as u32;
            m.rendered = views;
        }
        timings.rendered_views_s = t_render.elapsed().as_secs_f64();
    }
    if config.pose.bin_views > 0 {
        let t_bin = Instant::now();
        progress.stage("cutting pose views from heaps", 1);
        // enough frames for every class, with room for the ones the heaps seldom show whole
        let max_frames = 8 + u64::from(config.pose.bin_views) * (models.len() as u64).max(4);
        let views = bin_views(&models, config.pose.bin_views, config.seed, max_frames)?;
        progress.advance(1);
        for ((m, views), c) in models.iter_mut().zip(views).zip(class_summaries.iter_mut()) {
            c.bin_views = views.len() as u32;
            m.rendered.extend(views);
        }
        timings.bin_views_s = t_bin.elapsed().as_secs_f64();
    }
    let pose_root = out.join("pose");
    bop::write_root(&pose_root, &models)?;
    let k = config.pose.per_view;
    let mut jobs = Vec::new();
    for (mi, m) in models.iter().enumerate() {
        for s in Split::ALL {
            for (position, (view_index, _)) in m.pose_views_of(s).enumerate() {
                for r in 0..k {
                    jobs.push((mi, s, view_index, r, position as u32 * k + r));
                }
            }
        }
    }
    progress.stage("pose samples", jobs.len() as u64);
    let results: Vec<(PoseSampleRecord, u32)> = jobs
        .par_iter()
        .map(|&(mi, split, view_index, r, image_id)| {
            let m = &models[mi];
            let (sample, discarded) = generate_pose_sample(
                config.seed,
                &config.pose,
                m,
                view_index,
                r,
                image_id,
                &backgrounds,
            )?;
            bop::write_sample(&bop::scene_dir(&pose_root, split, m.class_id), &sample)?;
            progress.advance(1);
            Ok((sample.record, discarded))
        })
        .collect::<Result<_>>()?;
    let mut by_scene: BTreeMap<(u8, Split), Vec<PoseSampleRecord>> = BTreeMap::new();
    for (record, discarded) in results {
        if let Some(c) = class_summaries.iter_mut().find(|c| c.id == record.class_id) {
            c.pose_samples.add(record.split, 1);
            if record.occluder_px.is_some() {
                c.pose_occluded.add(record.split, 1);
            }
            c.pose_discarded_draws.add(record.split, discarded as u64);
        }
        by_scene
            .entry((record.class_id, record.split))
            .or_default()
            .push(record);
    }
    for ((class_id, split), mut records) in by_scene {
        records.sort_by_key(|r| r.image_id);
        bop::write_scene_files(&bop::scene_dir(&pose_root, split, class_id), &records)?;
    }
    for s in Split::ALL {
        let n = class_summaries.iter().map(|c| c.pose_samples.get(s)).sum();
        splits
            .entry(s.name().into())
            .or_default()
            .insert("pose_samples".into(), n);
    }
    timings.pose_s = t.elapsed().as_secs_f64();
    timings.pose_samples_per_s = rate(jobs.len(), timings.pose_s);

    let t = Instant::now();
    progress.stage("contact sheets", 2);
    let shown: Vec<(Split, u32)> = seg_records.iter().map(|r| (r.split, r.index)).collect();
    sheet::seg_contact_sheet(out, &shown, &out.join("seg_contact_sheet.png"))?;
    progress.advance(1);
    sheet::pose_contact_sheet(out, &models, &out.join("pose_contact_sheet.png"))?;
    progress.advance(1);
    timings.sheets_s = t.elapsed().as_secs_f64();

    let mut bg_counts = BTreeMap::new();
    for b in &backgrounds.items {
        let key = match b.source {
            super::background::BackgroundSource::BinScene { .. } => "bin_scenes",
            _ => "photos",
        };
        *bg_counts.entry(key.to_string()).or_insert(0) += 1;
    }
    let summary = Summary {
        format_version: SYNTH_FORMAT_VERSION,
        seed: config.seed,
        config: config.clone(),
        classes: class_summaries,
        splits,
        backgrounds: bg_counts,
    };
    write_json_atomic(&out.join("timings.json"), &timings)?;
    write_json_atomic(&out.join("summary.json"), &summary)?;
    Ok((summary, timings))
}

fn rate(n: usize, seconds: f64) -> f64 {
    if seconds > 0.0 {
        n as f64 / seconds
    } else {
        0.0
    }
}

/// Refuses an `out` that holds a dataset (or anything else) unless `force`; with `force`
/// removes only this command's entries.
fn prepare_out(out: &Path, force: bool) -> Result<()> {
    if out.exists() && !out.is_dir() {
        return Err(TrainError::bad_file(out, "exists and is not a folder"));
    }
    if out.is_dir() {
        let entries: Vec<PathBuf> = std::fs::read_dir(out)
            .map_err(|e| TrainError::file("list", out, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        if !entries.is_empty() && !force {
            return Err(TrainError::bad_file(
                out,
                "is not empty: pass --force to replace the dataset there",
            ));
        }
        for name in OUTPUTS {
            let p = out.join(name);
            let removed = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else if p.exists() {
                std::fs::remove_file(&p)
            } else {
                Ok(())
            };
            removed.map_err(|e| TrainError::file("remove", &p, e))?;
        }
    }
    std::fs::create_dir_all(out).map_err(|e| TrainError::file("create", out, e))
}
