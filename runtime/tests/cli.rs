//! `kreisel-perceive image` and `bench` as a user runs them: the files they write, and the
//! errors for bad inputs, each naming the file and the field at fault.

mod common;

use common::{colour_net, scene, Tweak};
use std::path::Path;
use std::process::Command;

fn perceive(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_kreisel-perceive"))
        .args(args)
        .output()
        .expect("kreisel-perceive runs")
}

fn setup(dir: &Path) {
    std::fs::create_dir_all(dir.join("nets")).unwrap();
    std::fs::write(
        dir.join("nets/seg.onnx"),
        colour_net(320, 240, &Tweak::default()),
    )
    .unwrap();
    let frame = scene();
    frame.colour.save(dir.join("rgb.png")).unwrap();
    frame.depth.save(dir.join("depth.png")).unwrap();
    std::fs::write(
        dir.join("camera.json"),
        r#"{"fx": 600, "fy": 600, "cx": 320, "cy": 240, "width": 640, "height": 480, "depth_scale_m": 0.000125}"#,
    )
    .unwrap();
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `kreisel-perceive image` on the files of `setup(d)`, with `camera` and `depth` in place of
/// its own, into `out`, naming `present` classes.
fn image(
    d: &Path,
    camera: &Path,
    depth: &Path,
    out: &Path,
    present: Option<&str>,
) -> std::process::Output {
    let (nets, rgb) = (d.join("nets"), d.join("rgb.png"));
    let mut args = vec![
        "image",
        "--models",
        s(&nets),
        "--rgb",
        s(&rgb),
        "--depth",
        s(depth),
        "--camera",
        s(camera),
        "--out",
        s(out),
    ];
    if let Some(p) = present {
        args.extend(["--present", p]);
    }
    perceive(&args)
}

#[test]
fn image_writes_detections_labels_and_overlay() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    setup(d);
    let out = d.join("out");
    let (camera, depth) = (d.join("camera.json"), d.join("depth.png"));
    let o = image(d, &camera, &depth, &out, None);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("detections.json")).unwrap()).unwrap();
    let instances = json["instances"].as_array().unwrap();
    assert_eq!(instances.len(), 2, "{json:#}");
    for i in instances {
        for key in ["class", "pixels", "box", "pose_status"] {
            assert!(!i[key].is_null(), "{key} missing in {i}");
        }
        assert_eq!(i["pose_status"], "no_pose_net");
        assert!(i.get("camera_from_object").is_none());
    }
    let labels = image::open(out.join("labels.png")).unwrap();
    assert_eq!(labels.color(), image::ColorType::L8);
    assert_eq!((labels.width(), labels.height()), (640, 480));
    assert_eq!(labels.to_luma8().get_pixel(150, 130)[0], 1);
    let overlay = image::open(out.join("overlay.png")).unwrap();
    assert_eq!((overlay.width(), overlay.height()), (640, 480));
    // Informed: only the disc is present.
    let o = image(d, &camera, &depth, &d.join("informed"), Some("green_disc"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("informed/detections.json")).unwrap())
            .unwrap();
    assert_eq!(json["instances"].as_array().unwrap().len(), 1);
    assert_eq!(json["instances"][0]["class"], "green_disc");
}

#[test]
fn bad_inputs_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    setup(d);
    let run = |camera: &Path, depth: &Path, present: Option<&str>| {
        let o = image(d, camera, depth, &d.join("bad"), present);
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let cam = d.join("typo.json");
    std::fs::write(
        &cam,
        r#"{"fx": 600, "fy": 600, "cx": 320, "cy": 240, "width": 640, "height": 480, "depth_scale": 0.000125}"#,
    )
    .unwrap();
    let e = run(&cam, &d.join("depth.png"), None);
    assert!(e.contains("typo.json") && e.contains("depth_scale"), "{e}");
    let cam = d.join("nan.json");
    std::fs::write(
        &cam,
        r#"{"fx": -1, "fy": 600, "cx": 320, "cy": 240, "width": 640, "height": 480, "depth_scale_m": 0.000125}"#,
    )
    .unwrap();
    let e = run(&cam, &d.join("depth.png"), None);
    assert!(e.contains("nan.json") && e.contains("fx"), "{e}");
    let cam = d.join("small.json");
    std::fs::write(
        &cam,
        r#"{"fx": 600, "fy": 600, "cx": 320, "cy": 240, "width": 320, "height": 240, "depth_scale_m": 0.000125}"#,
    )
    .unwrap();
    let e = run(&cam, &d.join("depth.png"), None);
    assert!(e.contains("rgb.png") && e.contains("320×240"), "{e}");
    // An 8-bit depth image cannot hold depth.
    let depth8 = d.join("depth8.png");
    image::GrayImage::new(640, 480).save(&depth8).unwrap();
    let e = run(&d.join("camera.json"), &depth8, None);
    assert!(e.contains("depth8.png") && e.contains("16-bit"), "{e}");
    let e = run(&d.join("camera.json"), &d.join("missing.png"), None);
    assert!(e.contains("missing.png"), "{e}");
    let e = run(
        &d.join("camera.json"),
        &d.join("depth.png"),
        Some("drill_7"),
    );
    assert!(e.contains("drill_7") && e.contains("present"), "{e}");
    // A depth jump that is no distance.
    let (nets, rgb, depth, cam) = (
        d.join("nets"),
        d.join("rgb.png"),
        d.join("depth.png"),
        d.join("camera.json"),
    );
    let (bad, base) = (d.join("bad"), ["--rgb", s(&rgb), "--depth", s(&depth)]);
    for jump in ["--depth-jump-mm=-3", "--depth-jump-mm=NaN"] {
        let mut args = vec!["image", "--models", s(&nets), "--camera", s(&cam)];
        args.extend(base);
        args.extend(["--out", s(&bad), jump]);
        let o = perceive(&args);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains("--depth-jump-mm"), "{e}");
    }
    assert!(!d.join("bad/detections.json").exists());
}

#[test]
fn bench_reports_every_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    setup(d);
    let json = d.join("bench.json");
    let o = perceive(&[
        "bench",
        "--models",
        s(&d.join("nets")),
        "--frames",
        "5",
        "--json",
        s(&json),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    for stage in [
        "resize",
        "segmentation",
        "labels",
        "instances",
        "pose",
        "total",
    ] {
        assert!(v["stages"][stage]["median_ms"].is_number(), "{stage}: {v}");
    }
    assert_eq!(v["frames"], 5);
    assert!(v["throughput_fps"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["peak_rss_kib"].as_u64().unwrap() > 0);
}

#[test]
fn live_without_the_camera_feature_says_which_feature_is_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    setup(d);
    let o = perceive(&[
        "live",
        "--models",
        s(&d.join("nets")),
        "--camera",
        "realsense:auto",
        "--out",
        s(&d.join("live")),
        "--frames",
        "1",
    ]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("realsense:auto") && e.contains("realsense"),
        "{e}"
    );
    let o = perceive(&[
        "live",
        "--models",
        s(&d.join("nets")),
        "--camera",
        "webcam:0",
        "--out",
        s(&d.join("live")),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("webcam:0"));
}
