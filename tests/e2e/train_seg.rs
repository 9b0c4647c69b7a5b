//! End to end: two simulated captures → `kreisel train model` → `kreisel train synth` →
//! `kreisel train seg` (the command outside checks run). A training killed with SIGKILL after
//! its first checkpoint resumes when the command is run again, and the finished folder holds
//! `seg.onnx` (checked by tract inside the trainer, and by `onnx.checker` + onnxruntime here),
//! `seg_report.json` with the fields the issue names, and the curves PNG. Bad input is
//! refused naming the file.

use crate::common;
use crate::peer;

use common::{json, kreisel, object_model as model, run_err, run_ok};
use kreisel_trainer::nets::parity::run_tract;
use std::path::Path;
use std::time::{Duration, Instant};

#[test]
fn train_seg_resumes_after_a_kill_and_writes_the_nets_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let a = model(tmp.path(), "spray_bottle");
    let b = model(tmp.path(), "brush");
    let data = tmp.path().join("data");
    run_ok(&[
        "train",
        "synth",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--out",
        data.to_str().unwrap(),
        "--seed",
        "2",
        "--seg-scenes",
        "40",
        "--pose-per-view",
        "4",
        "--pose-size",
        "32",
        "--bin-backgrounds",
        "2",
        "--size",
        "160x120",
    ]);
    let nets = tmp.path().join("nets");
    let (d, n) = (data.to_str().unwrap(), nets.to_str().unwrap());

    // Killed after its first checkpoint, long before the 40 epochs.
    let mut child = kreisel()
        .args([
            "train", "seg", d, "--out", n, "--epochs", "40", "--batch", "4", "--seed", "1",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let state = nets.join("checkpoint/state.json");
    let t = Instant::now();
    while !state.is_file() {
        assert!(
            t.elapsed() < Duration::from_secs(300),
            "no checkpoint after 300 s"
        );
        assert!(child.try_wait().unwrap().is_none(), "training ended early");
        std::thread::sleep(Duration::from_millis(100));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let killed = json(&state);
    let done_epochs = killed["epoch"].as_u64().unwrap();
    assert!((1..40).contains(&done_epochs), "{killed}");
    assert!(
        !nets.join("seg.onnx").exists(),
        "a killed training exports nothing"
    );
    // What the operator's console shows of a training in progress: its checkpoint's curve.
    let live = kreisel::console::scan::training(&nets);
    assert_eq!(live["running"], true, "{live}");
    assert_eq!(live["seg"]["epoch"].as_u64(), Some(done_epochs), "{live}");
    assert_eq!(
        live["seg"]["curve"]["validations"].as_array().map(Vec::len),
        killed["curve"]["validations"].as_array().map(Vec::len),
        "{live}"
    );
    assert!(!live["seg"]["curve"]["loss"].as_array().unwrap().is_empty());

    // The same command with a budget of two epochs more resumes.
    let epochs = (done_epochs + 2).to_string();
    let out = kreisel()
        .args([
            "train", "seg", d, "--out", n, "--epochs", &epochs, "--batch", "4", "--seed", "1",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resuming from"), "{stderr}");
    let report = json(&nets.join("seg_report.json"));
    let per_epoch = killed["steps"].as_u64().unwrap() / done_epochs;
    assert_eq!(
        report["steps"].as_u64().unwrap(),
        per_epoch * (done_epochs + 2),
        "{report}"
    );
    for key in ["val_miou", "train_seconds", "images_per_s"] {
        assert!(report[key].as_f64().unwrap() > 0.0, "{key}: {report}");
    }
    let per_class = report["per_class_iou"].as_object().unwrap();
    assert!(per_class.contains_key("background"), "{report}");
    assert!(
        report["export"]["max_abs_diff"].as_f64().unwrap() <= 1e-4,
        "{report}"
    );
    let png = image::open(nets.join("seg_curves.png")).unwrap();
    assert!(png.width() >= 200 && png.height() >= 200);
    // History from before the kill is kept: the untrained point, then one per epoch.
    assert_eq!(
        report["curve"]["validations"].as_array().unwrap().len() as u64,
        done_epochs + 3
    );
    onnx_peer_check(&nets.join("seg.onnx"));

    // The pose net on the segmentation net's features, into the same nets folder.
    run_ok(&[
        "train",
        "pose",
        d,
        "--seg",
        n,
        "--out",
        n,
        "--epochs",
        "2",
        "--input-px",
        "32",
        "--batch",
        "8",
    ]);
    let pose = json(&nets.join("pose_report.json"));
    for class in ["spray_bottle", "brush"] {
        for key in ["median_px", "median_deg"] {
            assert!(
                pose["per_class"][class][key].as_f64().is_some(),
                "{class}.{key}: {pose}"
            );
        }
    }
    assert!(pose["overall"]["median_px"].as_f64().is_some(), "{pose}");
    assert!(pose["epoch_seconds"].as_f64().unwrap() > 0.0, "{pose}");
    assert!(image::open(nets.join("pose_curves.png")).is_ok());
    let bytes = std::fs::read(nets.join("pose.onnx")).unwrap();
    let x: Vec<f32> = (0..3 * 32 * 32)
        .map(|i| (i % 17) as f32 / 8.0 - 1.0)
        .collect();
    let (y, shape) = run_tract(&bytes, &[(&x, [1, 3, 32, 32])]).unwrap();
    assert_eq!(shape, [1, 2, 6]);
    peer::peer_check(&bytes, &x, &[1, 3, 32, 32], &y, &shape);
    // The experiments runner on one experiment: its table beside the thesis's.
    let exp = tmp.path().join("experiments");
    run_ok(&[
        "train",
        "pose-experiments",
        d,
        "--seg",
        n,
        "--out",
        exp.to_str().unwrap(),
        "--epochs",
        "1",
        "--input-px",
        "32",
        "--batch",
        "8",
        "--only",
        "scaling,orientations,retain",
    ]);
    let md = std::fs::read_to_string(exp.join("report.md")).unwrap();
    assert!(md.contains("table 7.5") && md.contains("unscaled"), "{md}");
    // Adding brush to a net of spray_bottle: its block copied from the block that fits its
    // samples best and from the old blocks' mean, each retained run beside one from scratch.
    for row in [
        "| multi retained + copied from ",
        "| multi retained + mean of the old blocks |",
        "| multi from scratch |",
        "| single retained |",
    ] {
        assert!(md.contains(row), "{row}: {md}");
    }
    assert!(md.contains("mean loss per sample: "), "{md}");
    assert!(image::open(exp.join("retain.png")).is_ok());
    // The set holds 4 in-plane samples per view: K = 24 and 36 would be the whole set again.
    assert!(
        md.contains("holds 4 in-plane samples per view, so K = 24, 36")
            && md.contains("| 4 (all the set holds) |"),
        "{md}"
    );

    // The trained nets through the robot's pipeline on fresh bin scenes (`kreisel eval`).
    let eval = tmp.path().join("eval");
    run_ok(&[
        "eval",
        "--models",
        n,
        "--objects",
        "spray_bottle,brush",
        "--bins",
        "2",
        "--seed",
        "5",
        "--out",
        eval.to_str().unwrap(),
        "--save-frames",
        "1",
    ]);
    let e = json(&eval.join("eval.json"));
    for key in ["miou", "miou_informed"] {
        let v = e[key].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "{key}: {e}");
    }
    assert!(
        e["per_class_iou"]["background"].as_f64().unwrap() > 0.5,
        "{e}"
    );
    assert!(
        e["per_class"]["spray_bottle"]["instances"]
            .as_u64()
            .unwrap()
            > 0,
        "{e}"
    );
    // 6D figures: the nets' pose_net.json knows both objects' frames in the simulator's, so
    // every matched, posed instance is scored, with and without ICP.
    let pose_net = json(&Path::new(n).join("pose_net.json"));
    for name in ["spray_bottle", "brush"] {
        assert!(pose_net["sim_from_model"][name].is_object(), "{pose_net}");
    }
    assert!(e["refine"]["max_points"].as_u64().unwrap() > 0, "{e}");
    let overall = &e["overall"];
    if overall["posed"].as_u64().unwrap() > 0 {
        for key in [
            "median_translation_mm",
            "median_rotation_deg",
            "add_s_recall",
            "median_translation_mm_icp",
            "median_rotation_deg_icp",
            "add_s_recall_icp",
        ] {
            assert!(
                overall[key].as_f64().is_some_and(|v| v >= 0.0),
                "{key}: {e}"
            );
        }
    }
    // What the medians are made of: one record per matched, posed instance, the refined ones
    // with the truth scored as ICP scores its hypotheses.
    let instances = e["instances"].as_array().unwrap();
    assert_eq!(
        instances.len() as u64,
        overall["posed"].as_u64().unwrap(),
        "{e}"
    );
    for i in instances {
        assert!(i["refined"]["rotation_deg"].as_f64().is_some(), "{i}");
        if i["refinement"].is_object() {
            let fit = i["truth_fit"].as_array().unwrap();
            assert!(
                fit.iter().all(|v| v.as_f64().is_some_and(f64::is_finite)),
                "{i}"
            );
        }
    }
    assert!(
        e["runtime_ms"]["segmentation_ms"].as_f64().unwrap() > 0.0,
        "{e}"
    );
    let sheet = image::open(eval.join("eval_examples.png")).unwrap();
    assert_eq!((sheet.width(), sheet.height()), (1280, 960));
    // The robot's binary on a saved scene, and over a capture folder: every stop, then a
    // rerun that skips them.
    let perceive = Path::new(env!("CARGO_BIN_EXE_kreisel")).with_file_name("kreisel-perceive");
    assert!(
        perceive.is_file(),
        "{} is built by `cargo test --workspace`",
        perceive.display()
    );
    let scene = eval.join("scenes/scene_000");
    let o = std::process::Command::new(&perceive)
        .args(["image", "--models", n, "--rgb"])
        .arg(scene.join("rgb.png"))
        .arg("--depth")
        .arg(scene.join("depth.png"))
        .arg("--camera")
        .arg(scene.join("camera.json"))
        .arg("--out")
        .arg(tmp.path().join("one"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let one = json(&tmp.path().join("one/detections.json"));
    assert_eq!(
        (one["width"].as_u64(), one["height"].as_u64()),
        (Some(640), Some(480))
    );
    // With pose.onnx beside seg.onnx every instance is posed or says why not.
    for inst in one["instances"].as_array().unwrap() {
        let status = inst["pose_status"].as_str().unwrap();
        assert_ne!(status, "no_pose_net", "{inst}");
        if status == "posed" {
            let m = inst["camera_from_object"].as_array().unwrap();
            assert_eq!(m.len(), 4, "{inst}");
            assert!(m[2][3].as_f64().unwrap() > 0.1, "{inst}");
        }
    }
    let seen = tmp.path().join("seen");
    let cap = tmp.path().join("cap_brush");
    for _ in 0..2 {
        let o = std::process::Command::new(&perceive)
            .args(["capture", "--models", n, cap.to_str().unwrap(), "--out"])
            .arg(&seen)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let report = json(&seen.join("perceive.json"));
    assert_eq!(report["frames"], 12, "{report}");
    assert_eq!(
        report["skipped_done"], 12,
        "the rerun redid stops: {report}"
    );
    let stop = seen.join("seq_01/stop_005");
    assert!(json(&stop.join("detections.json"))["instances"].is_array());
    let labels = image::open(stop.join("labels.png")).unwrap();
    assert_eq!((labels.width(), labels.height()), (640, 480));

    // An object the nets do not know is refused, naming it and the classes.
    let err = run_err(&[
        "eval",
        "--models",
        n,
        "--objects",
        "drill_1",
        "--bins",
        "1",
        "--out",
        eval.to_str().unwrap(),
    ]);
    assert!(
        err.contains("drill_1") && err.contains("spray_bottle"),
        "{err}"
    );

    // A dataset folder without summary.json is refused, naming it.
    std::fs::remove_file(data.join("summary.json")).unwrap();
    let e = run_err(&[
        "train",
        "seg",
        d,
        "--out",
        tmp.path().join("n2").to_str().unwrap(),
        "--epochs",
        "1",
    ]);
    assert!(e.contains("summary.json"), "{e}");
}

/// `onnx.checker` (full check) and onnxruntime on the trained file, on a synthetic input,
/// against tract (`tools/onnx_check.py`).
fn onnx_peer_check(model: &Path) {
    let bytes = std::fs::read(model).unwrap();
    let x: Vec<f32> = (0..3 * 120 * 160)
        .map(|i| ((i * 7919) % 255) as f32 / 64.0 - 2.0)
        .collect();
    let (y, shape) = run_tract(&bytes, &[(&x, [1, 3, 120, 160])]).unwrap();
    peer::peer_check(&bytes, &x, &[1, 3, 120, 160], &y, &shape);
}
