//! Synthetic-data throughput: segmentation scenes/s (320×240) and pose samples/s (320×320), generation
//! alone and with PNG encoding, on one thread and on all cores, plus a whole `run_synth` to
//! disk; object models built from simulated captures first.
//!
//! `cargo bench --workspace --bench synth` (`-- --quick` for smaller models and counts).

use kreisel_hal::fsutil::encode_png;
use kreisel_models::classes::ClassList;
use kreisel_trainer::object_model::{build_object_model, ObjectModelOptions};
use kreisel_trainer::synth::background::{BackgroundBank, BackgroundConfig};
use kreisel_trainer::synth::pose::{generate_pose_sample, PoseConfig};
use kreisel_trainer::synth::run::{run_synth, Quiet, SynthConfig};
use kreisel_trainer::synth::seg::distractors::DistractorBank;
use kreisel_trainer::synth::seg::{generate_scene, SegConfig, SegContext};
use kreisel_trainer::synth::source::load_model;
use kreisel_trainer::synth::Split;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[path = "../tests/stages/common/mod.rs"]
mod common;

fn model(dir: &Path, object: &str, stops: u32) -> PathBuf {
    let cap = dir.join(format!("cap_{object}"));
    common::simulated_capture(object, 2, stops, 2, &cap);
    let out = dir.join(format!("model_{object}"));
    build_object_model(&cap, &out, &ObjectModelOptions::default()).expect("model");
    out
}

/// Items per second of `f` over `0..n` on the current rayon pool.
fn rate(n: u32, f: impl Fn(u32) + Sync + Send) -> f64 {
    let t = Instant::now();
    (0..n).into_par_iter().for_each(f);
    n as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let (stops, n) = if quick { (6, 100) } else { (12, 400) };
    let dir = tempfile::tempdir().expect("tempdir");
    let dirs: Vec<PathBuf> = ["drill_1", "spray_bottle", "brush"]
        .iter()
        .map(|o| model(dir.path(), o, stops))
        .collect();
    let models: Vec<_> = dirs
        .iter()
        .enumerate()
        .map(|(i, d)| load_model(d, i as u8 + 1, 0, 0.2).expect("load"))
        .collect();
    let names: Vec<&str> = models.iter().map(|m| m.name.as_str()).collect();
    let classes = ClassList::from_names(&names).expect("classes");
    let t = Instant::now();
    let backgrounds =
        BackgroundBank::build(&BackgroundConfig::default(), &classes, 0).expect("backgrounds");
    let distractors =
        DistractorBank::build(&classes, &backgrounds, 0, 24, &[]).expect("distractors");
    let bank_s = t.elapsed().as_secs_f64();
    let seg_config = SegConfig::default();
    let ctx = SegContext {
        seed: 0,
        config: &seg_config,
        classes: &classes,
        models: &models,
        backgrounds: &backgrounds,
        distractors: &distractors,
    };
    let pose_config = PoseConfig::default();
    let pose = |i: u32| {
        let m = &models[i as usize % models.len()];
        let v = (i as usize / models.len()) % m.views.len();
        generate_pose_sample(0, &pose_config, m, v, i % 60, 0, &backgrounds).expect("sample")
    };
    let cores = rayon::current_num_threads();
    println!(
        "# kreisel synthetic-data benchmark: 3 classes ({} views each), scenes 320×240, crops 320×320, {} backgrounds \
         + {} distractors built in {bank_s:.2} s",
        models[0].views.len(),
        backgrounds.items.len(),
        distractors.len()
    );
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    for (label, pool_threads) in [("1 thread", Some(&one)), ("all cores", None)] {
        let threads = if pool_threads.is_some() { 1 } else { cores };
        let run = |f: &(dyn Fn() -> f64 + Sync)| match pool_threads {
            Some(p) => p.install(f),
            None => f(),
        };
        let seg_gen = run(&|| {
            rate(n, |i| {
                std::hint::black_box(generate_scene(&ctx, Split::Train, i));
            })
        });
        let seg_png = run(&|| {
            rate(n, |i| {
                let s = generate_scene(&ctx, Split::Train, i);
                std::hint::black_box((
                    encode_png(&s.rgb).expect("png"),
                    encode_png(&s.labels).expect("png"),
                    encode_png(&s.instances).expect("png"),
                    s.depth.as_ref().map(|d| encode_png(d).expect("png")),
                ));
            })
        });
        let pose_gen = run(&|| {
            rate(n, |i| {
                std::hint::black_box(pose(i));
            })
        });
        let pose_png = run(&|| {
            rate(n, |i| {
                let (s, _) = pose(i);
                std::hint::black_box((
                    encode_png(&s.rgb).expect("png"),
                    encode_png(&s.mask).expect("png"),
                    encode_png(&s.mask_visib).expect("png"),
                ));
            })
        });
        println!(
            "{label} ({threads}): segmentation scenes {seg_gen:.0}/s generated, {seg_png:.0}/s \
             with PNG encoding; pose samples {pose_gen:.0}/s generated, {pose_png:.0}/s with PNG"
        );
    }
    // The whole command's work, written to disk.
    let out = dir.path().join("dataset");
    let config = SynthConfig {
        seg_scenes: n,
        pose: PoseConfig {
            per_view: if quick { 10 } else { 20 },
            ..PoseConfig::default()
        },
        ..SynthConfig::default()
    };
    let (summary, timings) = run_synth(&dirs, &out, &config, false, &Quiet).expect("run_synth");
    let pose_total: u64 = summary.classes.iter().map(|c| c.pose_samples.total()).sum();
    println!(
        "run_synth to disk ({} threads): {} scenes at {:.0}/s, {pose_total} pose samples at {:.0}/s \
         (backgrounds {:.2} s, contact sheets {:.2} s)",
        timings.threads,
        config.seg_scenes,
        timings.seg_scenes_per_s,
        timings.pose_samples_per_s,
        timings.backgrounds_s,
        timings.sheets_s
    );
}
