//! `kreisel demo --quick --from-scratch` (the command outside checks run): known objects
//! captured, modelled and learnt on the simulated rig, a new object onboarded onto their nets
//! (segmentation grown, pose blocks kept and added), the runtime scored on fresh bin scenes;
//! `summary.json` holds the stages, the onboarding time and the evaluation with `known` and
//! `new` groups. Bad input is refused before anything long starts.
//!
//! The quick sizes (6 stops, 40 scenes, 2 epochs) prove the pipeline, not accuracy: the floor
//! here is the background's IoU; the accuracy floors of the issue need the full demo.

mod common;

use common::{json, run_err, run_ok};
use std::time::Instant;

#[test]
fn the_quick_demo_onboards_a_new_object_and_scores_both_groups() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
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
        "brush",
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
        "capture brush",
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
        serde_json::json!(["background", "spray_bottle", "paper_roll", "brush"]),
        "{seg_net}"
    );
    assert!(nets.join("pose.onnx").is_file() && nets.join("pose_curves.png").is_file());
    let e = &s["eval"];
    assert_eq!(
        e["groups"]["known"]["classes"],
        serde_json::json!(["spray_bottle", "paper_roll"])
    );
    assert_eq!(e["groups"]["new"]["classes"], serde_json::json!(["brush"]));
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
