//! Segmentation training on the ten procedural objects, 2 cores: time to validation mIoU 0.9,
//! the mIoU after the budget, training images/s at the default input (320 × 240), peak memory,
//! and `--from` growth by two objects against a full retrain.
//!
//! `cargo bench --workspace --bench seg -- [--minutes M] [--objects N] [--scenes S]
//! [--work DIR] [--grow] [--stops K] [--bin-exclude NAME,...] [--bins B] [--crop WxH]
//! [--crop-focus P] [--batch N]`
//!
//! Object models are built from simulated captures (2 sequences × `--stops` stops) into
//! `--work` (kept between runs when given), a dataset is synthesised (`run_synth`, default
//! options at 320 × 240), and `train_seg` runs with the CLI's defaults; its report lands in
//! `WORK/nets*/seg_report.json`. With `--grow`, the last two objects are left out of a first
//! training and added with `--from` (time and mIoU against the full training).
//!
//! Afterwards the exported `seg.onnx` runs through the robot's runtime (`kreisel_runtime::
//! Perception`, tract) on `--bins` (default 24) freshly rendered bin scenes of new seeds
//! (`kreisel_trainer::eval`, as `kreisel eval`; `WORK/nets*/bin_eval.json`, `bin_examples.png`,
//! and the first three scenes as `kreisel-perceive image` inputs in `bin_scenes/`); classes named
//! in `--bin-exclude` are kept out of the training backgrounds, so they were only ever pasted,
//! and are reported apart. `--crop`, `--crop-focus` and `--batch` are `kreisel train seg`'s.

#[path = "common/mod.rs"]
mod bench_common;

use bench_common::{arg, Log};
use kreisel_trainer::eval::evaluate;
use kreisel_trainer::object_model::{build_object_model, ObjectModelOptions};
use kreisel_trainer::synth::run::{run_synth, SynthConfig};
use kreisel_trainer::train::data::{Augment, Crop};
use kreisel_trainer::train::seg::{train_seg, SegReport, SegTrainConfig};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[path = "../tests/stages/common/mod.rs"]
mod common;

const OBJECTS: [&str; 10] = [
    "drill_1",
    "drill_2",
    "drill_3",
    "drill_4",
    "drill_5",
    "epsom_salts",
    "paper_roll",
    "spray_bottle",
    "dumbbell",
    "brush",
];

fn model(work: &Path, object: &str, stops: u32) -> PathBuf {
    let out = work.join(format!("model_{object}"));
    if out.join("model.json").is_file() {
        return out;
    }
    let cap = work.join(format!("cap_{object}"));
    let _ = std::fs::remove_dir_all(&cap);
    common::simulated_capture(object, 2, stops, 2, &cap);
    build_object_model(&cap, &out, &ObjectModelOptions::default()).expect("model");
    out
}

fn dataset(
    work: &Path,
    name: &str,
    models: &[PathBuf],
    scenes: u32,
    exclude: &[String],
) -> PathBuf {
    let dir = work.join(name);
    if dir.join("summary.json").is_file() {
        return dir;
    }
    let mut config = SynthConfig {
        seed: 1,
        seg_scenes: scenes,
        ..SynthConfig::default()
    };
    config.backgrounds.bin_exclude = exclude.to_vec();
    let t = Instant::now();
    run_synth(models, &dir, &config, true, &Log).expect("synth");
    println!(
        "dataset {name}: {scenes} scenes in {:.0} s",
        t.elapsed().as_secs_f64()
    );
    dir
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .map(|l| l.to_string())
        })
        .and_then(|l| {
            l.split_whitespace()
                .nth(1)
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

fn time_to(report: &SegReport, target: f64) -> Option<f64> {
    report
        .curve
        .validations
        .iter()
        .find(|p| p.val_miou >= target)
        .map(|p| p.seconds)
}

fn show(name: &str, r: &SegReport) {
    println!(
        "{name}: val mIoU {:.4} (informed {:.4}), {:.2} epochs, {:.0} s, {:.2} train images/s, time to mIoU 0.9: {}",
        r.val_miou,
        r.val_miou_informed,
        r.epochs,
        r.train_seconds,
        r.images_per_s,
        time_to(r, 0.9).map_or("not reached".into(), |s| format!("{s:.0} s"))
    );
    for (c, iou) in &r.per_class_iou {
        println!("    {c:<14} {iou:.3}");
    }
}

fn main() {
    let minutes: f64 = arg("--minutes").unwrap_or(15.0);
    let n: usize = arg::<usize>("--objects").unwrap_or(10).clamp(1, 10);
    let scenes: u32 = arg("--scenes").unwrap_or(1000);
    let stops: u32 = arg("--stops").unwrap_or(12);
    let grow = std::env::args().any(|a| a == "--grow");
    let tmp;
    let work = match arg::<PathBuf>("--work") {
        Some(w) => w,
        None => {
            tmp = tempfile::tempdir().expect("tempdir");
            tmp.path().to_path_buf()
        }
    };
    std::fs::create_dir_all(&work).unwrap();
    println!(
        "# kreisel segmentation training benchmark: {n} objects, {scenes} scenes 320×240, {minutes} min, {} threads",
        rayon::current_num_threads()
    );
    let t = Instant::now();
    let models: Vec<PathBuf> = OBJECTS[..n]
        .iter()
        .map(|o| model(&work, o, stops))
        .collect();
    println!("object models in {:.0} s", t.elapsed().as_secs_f64());
    let exclude: Vec<String> = arg::<String>("--bin-exclude")
        .map(|s| {
            s.split(',')
                .map(|x| x.trim().to_string())
                .filter(|x| !x.is_empty())
                .collect()
        })
        .unwrap_or_default();
    let bins: usize = arg("--bins").unwrap_or(24);
    let tag = if exclude.is_empty() {
        String::new()
    } else {
        format!("_x{}", exclude.len())
    };
    let all = dataset(&work, &format!("data_{n}{tag}"), &models, scenes, &exclude);
    let defaults = SegTrainConfig::default();
    let crop = arg::<Crop>("--crop").map(|c| Crop {
        focus: arg("--crop-focus").unwrap_or(c.focus),
        ..c
    });
    let config = SegTrainConfig {
        minutes: Some(minutes),
        batch: arg("--batch").unwrap_or(defaults.batch),
        augment: Augment {
            crop,
            ..Augment::default()
        },
        ..defaults
    };
    let nets = work.join(format!("nets_{n}{tag}"));
    let full = train_seg(&all, &nets, &config, &Log).expect("training");
    show("full training", &full);
    println!("peak RSS {:.0} MB", peak_rss_mb());
    let in_bg: Vec<String> = OBJECTS[..n]
        .iter()
        .map(|s| s.to_string())
        .filter(|o| !exclude.contains(o))
        .collect();
    let groups = vec![
        ("in training backgrounds".to_string(), in_bg),
        ("only pasted".to_string(), exclude.clone()),
    ];
    let t = Instant::now();
    let objects: Vec<_> = OBJECTS[..n]
        .iter()
        .map(|o| kreisel_sim::objects::load_object(o).expect("procedural object"))
        .collect();
    let options = kreisel_trainer::eval::EvalOptions {
        scenes: bins,
        seed: 0xB1_2026,
        groups,
        examples: 3,
        save_frames: Some((nets.join("bin_scenes"), 3)),
        refine: None,
        depth_jump_m: None,
        fragment_pixels: None,
        edge_band_px: None,
        bilinear_labels: false,
    };
    let (eval, sheet) = evaluate(&nets, &objects, &options, &mut |_, _| {}).expect("bin scenes");
    if let Some(sheet) = sheet {
        kreisel_hal::fsutil::write_png_atomic(&nets.join("bin_examples.png"), &sheet)
            .expect("bin_examples.png");
    }
    println!(
        "fresh bin scenes ({} scenes, runtime {:.1} ms each, segmentation {:.1} ms, {:.0} s): \
         mIoU {:.4} (informed {:.4})",
        eval.scenes,
        eval.runtime_ms.total_ms,
        eval.runtime_ms.segmentation_ms,
        t.elapsed().as_secs_f64(),
        eval.miou,
        eval.miou_informed
    );
    for (g, f) in &eval.groups {
        println!(
            "    {g:<24} mIoU {:.4} (informed {:.4}), instance recall {:?} over {:?}",
            f.miou, f.miou_informed, f.instance_recall, f.classes
        );
    }
    for (c, iou) in &eval.per_class_iou {
        println!("    {c:<14} {iou:.3}");
    }
    kreisel_hal::fsutil::write_json_atomic(&nets.join("bin_eval.json"), &eval)
        .expect("bin_eval.json");
    if grow && n > 2 {
        let old = dataset(
            &work,
            &format!("data_{}{tag}", n - 2),
            &models[..n - 2],
            scenes,
            &exclude,
        );
        let base = train_seg(
            &old,
            &work.join(format!("nets_{}{tag}", n - 2)),
            &config,
            &Log,
        )
        .expect("base");
        show("without the last two", &base);
        let grow_config = SegTrainConfig {
            minutes: Some(minutes * 0.25),
            from: Some(work.join(format!("nets_{}{tag}", n - 2))),
            ..config.clone()
        };
        let grown = train_seg(
            &all,
            &work.join(format!("nets_{n}{tag}_grown")),
            &grow_config,
            &Log,
        )
        .expect("grown");
        show("grown by two with --from", &grown);
        println!(
            "grown / full mIoU: {:.3} in {:.0} s / {:.0} s of training ({:.0} %)",
            grown.val_miou / full.val_miou,
            grown.train_seconds,
            full.train_seconds,
            100.0 * grown.train_seconds / full.train_seconds
        );
    }
}
