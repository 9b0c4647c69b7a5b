//! `kreisel demo --quick --from-scratch` (the command outside checks run): known objects
//! captured, modelled and learnt on the simulated rig, a new object (an OBJ mesh given by its
//! path, captured like a procedural object) onboarded onto their nets
//! (segmentation grown, pose blocks kept and added), the runtime scored on fresh bin scenes;
//! `summary.json` holds the stages, the onboarding time and the evaluation with `known` and
//! `new` groups. Bad input is refused before anything long starts.
//!
//! The quick sizes (6 stops, 40 scenes, 2 epochs) prove the pipeline, not accuracy: the floor
//! here is the background's IoU; the accuracy floors of the issue need the full demo.

mod common;

use common::{json, run_err, run_ok};
use std::time::Instant;

/// An L-shaped prism as a bare Wavefront OBJ (no material library): the new object, named
/// by its file stem.
fn ell_obj(dir: &std::path::Path) -> std::path::PathBuf {
    let boxes = [
        [0.0, 0.0, 0.0, 0.12, 0.04, 0.05],
        [0.0, 0.04, 0.0, 0.04, 0.10, 0.05],
    ];
    let mut obj = String::new();
    for (k, [x0, y0, z0, x1, y1, z1]) in boxes.iter().enumerate() {
        for (x, y, z) in [
            (x0, y0, z0),
            (x1, y0, z0),
            (x1, y1, z0),
            (x0, y1, z0),
            (x0, y0, z1),
            (x1, y0, z1),
            (x1, y1, z1),
            (x0, y1, z1),
        ] {
            obj.push_str(&format!("v {x} {y} {z}\n"));
        }
        let o = 8 * k;
        for f in [
            [1, 4, 3, 2],
            [5, 6, 7, 8],
            [1, 2, 6, 5],
            [2, 3, 7, 6],
            [3, 4, 8, 7],
            [4, 1, 5, 8],
        ] {
            obj.push_str(&format!(
                "f {} {} {} {}\n",
                f[0] + o,
                f[1] + o,
                f[2] + o,
                f[3] + o
            ));
        }
    }
    let path = dir.join("ell.obj");
    std::fs::write(&path, obj).unwrap();
    path
}

#[test]
fn the_quick_demo_onboards_a_new_object_and_scores_both_groups() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let ell = ell_obj(tmp.path());
    let t = Instant::now();
    run_ok(&[
        "demo",
        "--out",
        out.to_str().unwrap(),
        "--quick",
        "--from-scratch",
        "--known",
        "spray_bottle,paper_roll",
        "--new",
        ell.to_str().unwrap(),
    ]);
    let wall = t.elapsed().as_secs_f64();
    let s = json(&out.join("summary.json"));
    let names: Vec<&str> = s["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|st| st["name"].as_str().unwrap())
        .collect();
    for want in [
        "calibration turn",
        "capture spray_bottle",
        "object model paper_roll",
        "known: segmentation net",
        "known: pose net",
        "capture ell",
        "onboard: synthetic data",
        "onboard: segmentation net",
        "onboard: pose net",
        "evaluation on fresh bin scenes",
    ] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
    let total: f64 = s["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|st| st["seconds"].as_f64().unwrap())
        .sum();
    assert!(total <= wall + 1.0, "stages {total} s in a {wall} s run");
    let onboarding = s["onboarding_seconds"].as_f64().unwrap();
    assert!(
        onboarding > 0.0 && onboarding < total,
        "{onboarding} of {total}"
    );
    // The onboarded nets know every class, the new one after the known ones.
    let nets = out.join("onboard/nets");
    let seg_net = json(&nets.join("seg_net.json"));
    assert_eq!(
        seg_net["classes"],
        serde_json::json!(["background", "spray_bottle", "paper_roll", "ell"]),
        "{seg_net}"
    );
    assert!(nets.join("pose.onnx").is_file() && nets.join("pose_curves.png").is_file());
    let e = &s["eval"];
    assert_eq!(
        e["groups"]["known"]["classes"],
        serde_json::json!(["spray_bottle", "paper_roll"])
    );
    assert_eq!(e["groups"]["new"]["classes"], serde_json::json!(["ell"]));
    assert_eq!(s["new"], serde_json::json!(["ell"]));
    assert!(
        e["per_class_iou"]["background"].as_f64().unwrap() > 0.5,
        "{e}"
    );
    assert_eq!(json(&out.join("eval/eval.json")), *e);
    assert!(image::open(out.join("eval/eval_examples.png")).is_ok());
}

#[test]
fn bad_demo_input_is_refused_before_anything_long_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let o = out.to_str().unwrap();
    let e = run_err(&[
        "demo",
        "--out",
        o,
        "--quick",
        "--from-scratch",
        "--new",
        "no_such_thing",
    ]);
    assert!(e.contains("--new `no_such_thing`"), "{e}");
    let e = run_err(&[
        "demo",
        "--out",
        o,
        "--quick",
        "--from-scratch",
        "--known",
        "brush",
        "--new",
        "brush",
    ]);
    assert!(e.contains("named twice"), "{e}");
    let e = run_err(&["demo", "--out", o, "--quick"]);
    assert!(e.contains("--from-scratch"), "{e}");
    assert!(!out.exists(), "nothing written for refused input");
}
