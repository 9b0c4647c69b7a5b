//! End to end: a simulated capture → `kreisel train model` → the object model folder, measured
//! against the simulator's ground truth.

use crate::common;

use common::{json, run_err, run_ok};

#[test]
fn object_model_from_a_simulated_capture() {
    let dir = tempfile::tempdir().unwrap();
    let cap = dir.path().join("cap");
    let model = dir.path().join("model");
    run_ok(&[
        "rig",
        "capture",
        "--sim",
        "--object",
        "spray_bottle",
        "--sequences",
        "2",
        "--stops",
        "10",
        "--seed",
        "5",
        "--calibration-stops",
        "12",
        "--out",
        cap.to_str().unwrap(),
    ]);
    // Relative paths, from the folder above them: the model must still find its capture.
    let out = common::kreisel()
        .current_dir(dir.path())
        .args(["train", "model", "cap", "--out", "model"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let recorded = json(&model.join("model.json"))["capture"]
        .as_str()
        .unwrap()
        .to_string();
    let recorded = std::path::Path::new(&recorded);
    assert!(
        recorded.is_absolute() && recorded.join("session.json").is_file(),
        "{}",
        recorded.display()
    );
    let report = json(&model.join("report.json"));
    let iou = &report["mask_iou"];
    assert!(
        iou["median"].as_f64().unwrap() >= 0.97,
        "{report}\n{stdout}"
    );
    assert!(iou["min"].as_f64().unwrap() >= 0.93, "{report}");
    assert!(
        report["still_mask_iou"]["median"].as_f64().unwrap() >= 0.95,
        "{report}"
    );
    let a = &report["alignment"][0];
    assert_eq!(a["status"], "aligned", "{report}");
    assert!(a["rotation_deg"].as_f64().unwrap() <= 1.0, "{report}");
    assert!(a["translation_mm"].as_f64().unwrap() <= 2.0, "{report}");
    assert_eq!(report["views"], 20);

    let m = json(&model.join("model.json"));
    let size: Vec<f64> = m["size_m"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(size.iter().all(|&s| s > 0.02 && s < 0.4), "{size:?}");
    for f in [
        "cloud.ply",
        "preview.png",
        "contact_sheet.png",
        "alignment.json",
        "masks/settings.json",
    ] {
        assert!(model.join(f).is_file(), "{f} missing");
    }
    let view = json(&model.join("views/seq_01_stop_003/view.json"));
    assert!(
        view["rgbd_from_object"]["rotation_wxyz"][0]
            .as_f64()
            .unwrap()
            >= 0.0
    );
    let cut = image::open(model.join("views/seq_01_stop_003/rgb.png")).unwrap();
    assert!(
        matches!(cut, image::DynamicImage::ImageRgba8(_)),
        "cut-outs carry the mask as alpha"
    );
    let ply = std::fs::read(model.join("cloud.ply")).unwrap();
    assert!(ply.starts_with(b"ply"));

    // A capture without a calibration cannot make poses: said, not guessed.
    std::fs::remove_dir_all(cap.join("calibration")).unwrap();
    let e = run_err(&[
        "train",
        "model",
        cap.to_str().unwrap(),
        "--out",
        dir.path().join("m2").to_str().unwrap(),
    ]);
    assert!(e.contains("calibration"), "{e}");
}
