//! Pose training on 2 cores: feature caching time, epoch time and training samples/s of
//! Kreisel's head (burn `flex`), and PyTorch training the same head on the same cached
//! features in the same run (`tools/pose_torch_peer.py`), with the ratio.
//!
//! `cargo bench --workspace --bench pose -- --data DATASET --seg NETS --work DIR
//! [--epochs N] [--input-px S] [--feature-level L] [--peer PYTHON] [--rebuild]`
//!
//! `DIR` receives the nets (`DIR/pose.onnx`, `pose_report.json`, the feature cache); with
//! `--rebuild` the cache is made anew (its time is then measured). `--peer` names a Python
//! with torch (default: `KREISEL_TORCH_PYTHON`); without one the peer is reported missing.

mod common;

use common::{arg, Log};
use kreisel_models::pose::CropBackground;
use kreisel_trainer::train::pose::{prepare, train_prepared, write_outputs, PoseTrainConfig};
use std::path::PathBuf;
use std::time::Instant;

fn main() {
    let (Some(data), Some(seg), Some(work)) = (
        arg::<PathBuf>("--data"),
        arg::<PathBuf>("--seg"),
        arg::<PathBuf>("--work"),
    ) else {
        eprintln!("usage: --data DATASET --seg NETS --work DIR [--epochs N] [--input-px S] [--peer PYTHON] [--rebuild] [--no-upright] [--pushed]");
        return;
    };
    let epochs: u32 = arg("--epochs").unwrap_or(3);
    let input_px: u32 = arg("--input-px").unwrap_or(96);
    let level: u8 = arg("--feature-level").unwrap_or(1);
    let cache = work.join("pose_features");
    if std::env::args().any(|a| a == "--rebuild") {
        let _ = std::fs::remove_dir_all(&cache);
    }
    let t = Instant::now();
    let prepared = prepare(
        &data,
        &seg,
        &cache,
        input_px,
        level,
        !std::env::args().any(|a| a == "--no-upright"),
        if std::env::args().any(|a| a == "--pushed") {
            CropBackground::Pushed
        } else {
            CropBackground::Flat
        },
        None,
        &Log,
    )
    .expect("features");
    let prepare_s = t.elapsed().as_secs_f64();
    let samples: usize = prepared.set.scenes.iter().map(|s| s.records.len()).sum();
    let config = PoseTrainConfig {
        epochs: Some(epochs),
        input_px,
        feature_level: level,
        upright: prepared.upright,
        background: prepared.background,
        ..PoseTrainConfig::default()
    };
    let trained = train_prepared(&prepared, &config, &Log).expect("training");
    let report = write_outputs(
        &work,
        &prepared,
        &trained.head,
        trained.features.as_ref(),
        trained.report,
    )
    .expect("export");
    println!(
        "features: {samples} crops at {input_px} px → {:?} in {:.1} s ({}), {:.0} crops/s",
        prepared.cache.manifest.dims,
        prepared.cache.manifest.seconds,
        if prepared.cache.built {
            "built now"
        } else {
            "cached earlier"
        },
        samples as f64 / prepared.cache.manifest.seconds.max(1e-9)
    );
    println!("prepare (open or build): {prepare_s:.1} s");
    println!(
        "kreisel: {} epochs, {:.2} s per epoch, {:.0} samples/s, val median {:?} px {:?} deg",
        report.epochs,
        report.epoch_seconds,
        report.samples_per_s,
        report.overall.all.median_px,
        report.overall.all.median_deg
    );
    let peer = arg::<String>("--peer").or_else(|| std::env::var("KREISEL_TORCH_PYTHON").ok());
    let Some(py) = peer else {
        println!("peer: MISSING (no --peer or KREISEL_TORCH_PYTHON): no ratio");
        return;
    };
    let tool = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/pose_torch_peer.py");
    let out = std::process::Command::new(&py)
        .arg(tool)
        .arg(&work)
        .arg(&data)
        .args([
            "--batch",
            &config.batch.to_string(),
            "--steps",
            "300",
            "--threads",
            "2",
        ])
        .output()
        .expect("run the peer");
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        println!(
            "peer failed: {text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        return;
    }
    println!("peer: {}", text.trim());
    let peer_rate = serde_json::from_str::<serde_json::Value>(text.trim())
        .ok()
        .and_then(|v| v["samples_per_s"].as_f64())
        .unwrap_or(f64::NAN);
    println!(
        "ratio kreisel / pytorch samples/s: {:.2}×",
        report.samples_per_s / peer_rate
    );
}
