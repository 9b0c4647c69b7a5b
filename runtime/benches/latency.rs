//! Latency of the runtime per stage on one SR300-sized frame, with onnxruntime on the same
//! segmentation file in the same run as the peer (1 and 2 threads), and the ratio.
//!
//! `cargo bench -p kreisel-runtime --bench latency -- [--models NETS_DIR] [--frames N]
//! [--poses N] [--rgb RGB.png --depth DEPTH.png --camera CAMERA.json]`
//!
//! The optional ICP refinement of the same poses is timed apart (`refine_ms`; from the net's
//! pose, and with the default 96 spread rotations, with and without the twins step).
//!
//! `--models` defaults to `models/zoo`. The peer is `tools/seg_latency_peer.py`, run with
//! `KREISEL_PEER_PYTHON` (a Python with numpy, onnx and onnxruntime; `.ci/peer-venv.sh` makes
//! one). Without files the frame is a deterministic 640 × 480 pattern: the nets' cost does
//! not depend on the pixels, the instance stage does (give a real frame to measure it).

use kreisel_runtime::input::{read_frame, CameraFile};
use kreisel_runtime::{Perception, RunOptions, StageTimes};
use std::path::PathBuf;
use std::process::Command;

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let models = arg("--models").map_or(root.join("models/zoo"), PathBuf::from);
    let frames: usize = arg("--frames").and_then(|v| v.parse().ok()).unwrap_or(100);
    let frame = match (arg("--rgb"), arg("--depth"), arg("--camera")) {
        (Some(r), Some(d), Some(c)) => {
            let cam = CameraFile::read(c.as_ref()).expect("camera file");
            read_frame(r.as_ref(), d.as_ref(), &cam).expect("frame files")
        }
        _ => kreisel_runtime::input::pattern_frame(),
    };
    let mut p = Perception::load(&models).expect("nets");
    let meta = p.seg().metadata().clone();
    // The frame: three posed objects (the three largest instances).
    let poses: usize = arg("--poses").and_then(|v| v.parse().ok()).unwrap_or(3);
    let options = RunOptions {
        max_poses: Some(poses),
        ..RunOptions::default()
    };
    for _ in 0..5 {
        p.run(&frame, &options).expect("run");
    }
    let mut times: Vec<StageTimes> = Vec::with_capacity(frames);
    let mut instances = 0;
    let mut posed = 0;
    for _ in 0..frames {
        let d = p.run(&frame, &options).expect("run");
        instances = d.instances.len();
        posed = d
            .instances
            .iter()
            .filter(|i| i.pose_status == kreisel_runtime::PoseStatus::Posed)
            .count();
        times.push(d.times);
    }
    // One crop on one thread: the pose net's own latency in tract (crop building included).
    let one = RunOptions {
        max_poses: Some(1),
        ..RunOptions::default()
    };
    let pose_one = median(
        (0..frames)
            .map(|_| p.run(&frame, &one).expect("run").times.pose_ms)
            .collect(),
    );
    // ICP over the same poses: from the net's pose only, and with the default spread rotations,
    // with and without the last step (the winner's twins polished by the colour score).
    let mut icp = |hypotheses: usize, polish: bool| {
        let o = RunOptions {
            refine: Some(kreisel_runtime::refine::RefineOptions {
                hypotheses,
                polish,
                ..Default::default()
            }),
            ..options.clone()
        };
        median(
            (0..frames.min(30))
                .map(|_| p.run(&frame, &o).expect("run").times.refine_ms)
                .collect(),
        )
    };
    let spread = kreisel_runtime::refine::DEFAULT_HYPOTHESES;
    let (icp_net, icp_spread) = (icp(0, true), icp(spread, true));
    let icp_unpolished = icp(spread, false);
    let m = |f: fn(&StageTimes) -> f64| median(times.iter().map(f).collect());
    println!(
        "kreisel-runtime (tract 0.23.10, 1 thread), {}×{} frame → {}×{} net, {} classes, {} \
         instances, median of {frames} frames:",
        frame.colour.width(),
        frame.colour.height(),
        meta.input.width,
        meta.input.height,
        meta.classes.len(),
        instances
    );
    println!(
        "  posed per frame: {posed} (asked for {poses}; pose net: {})",
        p.pose_net()
            .map_or("none".to_string(), |n| n.path().display().to_string())
    );
    let seg = m(|t| t.segmentation_ms);
    for (name, v) in [
        ("resize + normalise", m(|t| t.resize_ms)),
        ("segmentation (tract)", seg),
        ("argmax + labels", m(|t| t.labels_ms)),
        ("instances + depth", m(|t| t.instances_ms)),
        ("pose (2 threads)", m(|t| t.pose_ms)),
        ("one pose (1 thread)", pose_one),
        ("whole frame", m(|t| t.total_ms)),
        ("+ ICP from the net", icp_net),
        ("+ ICP, 96 hypotheses", icp_spread),
        ("+ ICP, 96, no twins", icp_unpolished),
    ] {
        println!("  {name:<22} {v:>8.2} ms");
    }
    for workers in [1, 2] {
        let fps = kreisel_runtime::perception::throughput(
            p.seg(),
            &RunOptions::default(),
            &frame,
            workers,
            frames,
        )
        .expect("throughput");
        println!("  throughput, {workers} pipeline(s) in parallel: {fps:>6.1} frames/s");
    }
    let python = std::env::var("KREISEL_PEER_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = root.join("tools/seg_latency_peer.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(models.join("seg.onnx"))
        .args(["--frames", &frames.to_string(), "--threads", "1,2"])
        .output();
    match out {
        Ok(o) if o.status.success() => {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("peer prints JSON");
            let cut = v.get("coarse_threads").is_some();
            for t in ["1", "2"] {
                let ort = v["threads"][t]["median_ms"].as_f64().unwrap_or(f64::NAN);
                let plural = if t == "1" { "" } else { "s" };
                println!(
                    "  onnxruntime {} ({t} thread{plural}), whole file      {ort:>8.2} ms",
                    v["onnxruntime"].as_str().unwrap_or("?")
                );
                if cut {
                    let c = v["coarse_threads"][t]["median_ms"]
                        .as_f64()
                        .unwrap_or(f64::NAN);
                    println!(
                        "  onnxruntime ({t} thread{plural}), cut at coarse logits {c:>8.2} ms → \
                         tract / onnxruntime on the same graph = {:.2}×",
                        seg / c
                    );
                } else {
                    println!("    tract / onnxruntime = {:.2}×", seg / ort);
                }
            }
        }
        Ok(o) => panic!(
            "peer {} failed: {}",
            script.display(),
            String::from_utf8_lossy(&o.stderr)
        ),
        Err(e) => panic!("cannot run `{python}` for the peer: {e}"),
    }
    let pose_file = models.join(kreisel_runtime::perception::POSE_FILE);
    if pose_file.is_file() {
        let o = Command::new(&python)
            .arg(&script)
            .arg(&pose_file)
            .args(["--frames", &frames.to_string(), "--threads", "1"])
            .output()
            .expect("run the peer on pose.onnx");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("peer prints JSON");
        let ort = v["threads"]["1"]["median_ms"].as_f64().unwrap_or(f64::NAN);
        println!(
            "  onnxruntime (1 thread), pose.onnx per crop {ort:>8.2} ms → tract (one pose, crop \
             included) / onnxruntime = {:.2}×",
            pose_one / ort
        );
    }
}
