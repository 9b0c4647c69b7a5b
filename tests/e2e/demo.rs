//! `kreisel demo --quick --from-scratch` (the command outside checks run): a zoo of known
//! objects made on the simulated rig (as `kreisel zoo make` does), a new object (an OBJ mesh
//! given by its path, captured like a procedural object) onboarded onto its nets
//! (segmentation grown, pose blocks kept and added), the runtime scored on fresh bin scenes;
//! `summary.json` holds the stages, the onboarding time and the evaluation with `known` and
//! `new` groups. Bad input is refused before anything long starts.
//!
//! The quick sizes (6 stops, 40 scenes, 2–4 short epochs) prove the pipeline, not accuracy:
//! the floor here is the background's IoU; the accuracy floors of the issue need the full demo.

use crate::common;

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

fn stage_names(summary: &serde_json::Value) -> Vec<&str> {
    summary["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|st| st["name"].as_str().unwrap())
        .collect()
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
    let names = stage_names(&s);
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
    // The zoo made here, with its card.
    let card = json(&out.join("zoo/card.json"));
    assert_eq!(
        card["known"],
        serde_json::json!(["spray_bottle", "paper_roll"])
    );
    assert_eq!(s["zoo"].as_str(), out.join("zoo").to_str());
    // The onboarded nets know every class, the new one after the known ones.
    let nets = out.join("onboard");
    assert!(nets.join("onboard.json").is_file());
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

/// The floors of the quick demo from the shipped zoo (2 short epochs of onboarding, 2 bin
/// scenes): the known objects keep at least `KNOWN_KEPT` of the card's mIoU, the new one
/// reaches `NEW_FLOOR`. Measured: see `BENCHMARKS.md` "Demo".
const KNOWN_KEPT: f64 = 0.5;
const NEW_FLOOR: f64 = 0.05;

#[test]
fn the_quick_demo_from_the_shipped_zoo_keeps_the_old_objects_and_learns_the_new_one() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    run_ok(&[
        "demo",
        "--out",
        out.to_str().unwrap(),
        "--quick",
        "--new",
        "brush",
    ]);
    let s = json(&out.join("summary.json"));
    let zoo = kreisel::zoo::load_zoo(&kreisel::zoo::shipped_zoo()).unwrap();
    assert_eq!(s["known"], serde_json::json!(zoo.card.known));
    // The known objects' models were made again with the card's seed: the same captures.
    let names = stage_names(&s);
    assert!(!names.iter().any(|n| n.starts_with("known: ")), "{names:?}");
    let zoo_known = s["zoo_known_miou"].as_f64().unwrap();
    let known = s["eval"]["groups"]["known"]["miou"].as_f64().unwrap();
    let new = s["eval"]["groups"]["new"]["miou"].as_f64().unwrap();
    assert!(
        known >= KNOWN_KEPT * zoo_known,
        "known objects' mIoU {known}, the zoo's {zoo_known}"
    );
    assert!(new >= NEW_FLOOR, "new object's mIoU {new}");
    // The known objects alone on the card's first scenes, beside the card's figure.
    let kept = s["known_on_zoo_scenes_miou"].as_f64().unwrap();
    assert!(kept >= KNOWN_KEPT * zoo_known, "{kept} against {zoo_known}");
    let ratio = s["known_retained"].as_f64().unwrap();
    assert!((ratio - kept / zoo_known).abs() < 1e-9, "{ratio}");
    let on_card = json(&out.join("eval/known_on_zoo_scenes.json"));
    assert_eq!(on_card["seed"], serde_json::json!(zoo.card.eval.seed));
    assert_eq!(on_card["scenes"], 2);
    assert!(on_card["per_class_iou"].get("brush").is_none(), "{on_card}");
    let seg_net = json(&out.join("onboard/seg_net.json"));
    let mut classes = vec!["background".to_string()];
    classes.extend(zoo.card.known.iter().cloned());
    classes.push("brush".into());
    assert_eq!(seg_net["classes"], serde_json::json!(classes));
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
    let nowhere = tmp.path().join("no_zoo");
    let e = run_err(&[
        "demo",
        "--out",
        o,
        "--quick",
        "--zoo",
        nowhere.to_str().unwrap(),
    ]);
    assert!(e.contains("card.json") && e.contains("no_zoo"), "{e}");
    // The shipped zoo knows its own objects; others need --from-scratch.
    let e = run_err(&["demo", "--out", o, "--quick", "--known", "brush"]);
    assert!(e.contains("--from-scratch") && e.contains("knows"), "{e}");
    assert!(!out.exists(), "nothing written for refused input");
}
