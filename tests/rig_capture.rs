//! End-to-end tests of the capture rig through the `kreisel` binary, on the simulated rig:
//! capture, resume after a real kill, overwrite protection, and the render command.

mod common;

use common::{json, kreisel, run_err, run_ok};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn frame_dirs(root: &Path, sequences: u32, stops: u32) -> Vec<PathBuf> {
    let mut v = Vec::new();
    for s in 0..sequences {
        for m in 0..stops {
            v.push(
                root.join(format!("seq_{s:02}"))
                    .join(format!("stop_{m:03}")),
            );
        }
    }
    v
}

fn capture_args<'a>(out: &'a str, object: &'a str, seed: &'a str) -> Vec<&'a str> {
    vec![
        "rig",
        "capture",
        "--sim",
        "--object",
        object,
        "--sequences",
        "2",
        "--stops",
        "20",
        "--out",
        out,
        "--seed",
        seed,
    ]
}

#[test]
fn capture_on_the_simulated_rig_writes_a_complete_folder() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cap");
    let out_s = out.to_str().unwrap();
    run_ok(&capture_args(out_s, "drill_2", "7"));

    let summary = json(&out.join("capture.json"));
    assert_eq!(
        summary["matched_pairs"], 41,
        "40 stops + background: {summary}"
    );
    let max_kept = summary["max_kept_dt_ms"].as_f64().unwrap();
    assert!(max_kept > 0.0 && max_kept <= 20.0, "{summary}");
    assert!(summary["discarded_pairs"].as_u64().is_some());
    assert_eq!(summary["has_ground_truth"], true);

    // No --calibration: the simulated rig was calibrated first, and the capture keeps it.
    let cal = json(&out.join("calibration").join("calibration.json"));
    assert!(
        cal["error_vs_ground_truth"]["centre_mm"].as_f64().unwrap() <= 1.0,
        "{cal}"
    );
    assert!(out.join("calibration").join("rgbd_axis.png").is_file());

    let session = json(&out.join("session.json"));
    assert_eq!(session["rgbd"]["intrinsics"]["width"], 640);
    assert_eq!(session["object"], "drill_2");

    let mut masks_in_view = 0;
    for (i, d) in frame_dirs(&out, 2, 20).iter().enumerate() {
        let f = json(&d.join("frame.json"));
        let stop = (i % 20) as f64;
        let commanded = f["commanded_angle_deg"].as_f64().unwrap();
        assert!((commanded - stop * 18.0).abs() < 1e-9, "{f}");
        let reported = f["turntable_angle_deg"].as_f64().unwrap();
        let mut diff = (reported - commanded).rem_euclid(360.0);
        if diff > 180.0 {
            diff -= 360.0;
        }
        assert!(diff.abs() < 0.05, "reported {reported} for {commanded}");
        assert!(f["dt_ms"].as_f64().unwrap().abs() <= 20.0);
        // The still and the RGB-D frame are on the host clock within max dt of each other.
        let dt_ns = f["rgbd"]["host_time_ns"].as_i64().unwrap()
            - f["still"]["host_time_ns"].as_i64().unwrap();
        assert!((dt_ns as f64 / 1e6 - f["dt_ms"].as_f64().unwrap()).abs() < 1e-3);

        let rgb = image::open(d.join("rgb.png")).unwrap();
        assert_eq!((rgb.width(), rgb.height()), (640, 480));
        let depth = image::open(d.join("depth.png")).unwrap();
        assert!(
            matches!(depth, image::DynamicImage::ImageLuma16(_)),
            "depth must be 16-bit"
        );
        let still = image::open(d.join("still.jpg")).unwrap();
        assert_eq!((still.width(), still.height()), (1200, 800));

        // Ground truth sits apart, and agrees with what the rig recorded.
        let rel = d.strip_prefix(&out).unwrap();
        let gt = out.join("ground_truth").join(rel);
        let truth = json(&gt.join("truth.json"));
        let true_angle = truth["turntable_angle_deg"].as_f64().unwrap();
        let mut e = (true_angle - reported).rem_euclid(360.0);
        if e > 180.0 {
            e -= 360.0;
        }
        assert!(
            e.abs() < 0.05,
            "firmware reported {reported}, platter was at {true_angle}"
        );
        assert!(truth["rgbd_from_object"].is_object());
        let mask = image::open(gt.join("mask.png")).unwrap().to_luma8();
        let object_pixels = mask.pixels().filter(|p| p[0] == 255).count();
        if object_pixels > 500 {
            masks_in_view += 1;
        }
        assert!(
            !d.join("mask.png").exists(),
            "ground truth must not sit with the recording"
        );
    }
    assert_eq!(
        masks_in_view, 40,
        "the object must be in view at every stop"
    );
    // The background has no object.
    let bg = out.join("ground_truth").join("background");
    let mask = image::open(bg.join("mask.png")).unwrap().to_luma8();
    assert_eq!(mask.pixels().filter(|p| p[0] == 255).count(), 0);
}

#[test]
fn existing_captures_are_protected() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cap");
    let out_s = out.to_str().unwrap();
    let small = [
        "rig",
        "capture",
        "--sim",
        "--sequences",
        "1",
        "--stops",
        "3",
        "--out",
        out_s,
    ];
    run_ok(&small);
    let before = std::fs::read(out.join("seq_00/stop_001/rgb.png")).unwrap();
    let e = run_err(&small);
    assert!(
        e.contains("--force") && e.contains("finished capture"),
        "{e}"
    );
    let mut other = small.to_vec();
    other[6] = "4";
    let e = run_err(&other);
    assert!(e.contains("--force"), "{e}");
    assert_eq!(
        std::fs::read(out.join("seq_00/stop_001/rgb.png")).unwrap(),
        before
    );
    // A folder with something else in it is not taken.
    let foreign = dir.path().join("photos");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("holiday.jpg"), b"x").unwrap();
    let e = run_err(&[
        "rig",
        "capture",
        "--sim",
        "--stops",
        "2",
        "--out",
        foreign.to_str().unwrap(),
    ]);
    assert!(e.contains("not empty"), "{e}");
    assert!(foreign.join("holiday.jpg").exists());
    // --force starts over.
    let mut forced = other.clone();
    forced.push("--force");
    run_ok(&forced);
    assert_eq!(json(&out.join("capture.json"))["stops"], 4);
}

#[test]
fn a_killed_capture_resumes_without_losing_or_duplicating_frames() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cap");
    let out_s = out.to_str().unwrap();
    let mut args = capture_args(out_s, "spray_bottle", "3");
    args.extend(["--sim-speed", "15"]);
    let mut child = kreisel()
        .args(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let dirs = frame_dirs(&out, 2, 20);
    let t0 = Instant::now();
    loop {
        let done = dirs
            .iter()
            .filter(|d| d.join("frame.json").exists())
            .count();
        if done >= 6 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "capture made no progress"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "capture ended before it was killed"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL: no chance to clean up
    child.wait().unwrap();
    let kept: Vec<(PathBuf, Vec<u8>, Vec<u8>)> = dirs
        .iter()
        .filter(|d| d.join("frame.json").exists())
        .map(|d| {
            (
                d.clone(),
                std::fs::read(d.join("frame.json")).unwrap(),
                std::fs::read(d.join("rgb.png")).unwrap(),
            )
        })
        .collect();
    assert!(
        kept.len() >= 6 && kept.len() < 40,
        "killed after {} stops",
        kept.len()
    );
    assert!(!out.join("capture.json").exists());

    // The same command resumes.
    let args = capture_args(out_s, "spray_bottle", "3");
    run_ok(&args);
    let summary = json(&out.join("capture.json"));
    assert_eq!(summary["matched_pairs"], 41, "{summary}");
    assert_eq!(
        summary["resumed_stops"].as_u64().unwrap() as usize,
        kept.len()
    );
    for (d, frame, rgb) in &kept {
        assert_eq!(
            &std::fs::read(d.join("frame.json")).unwrap(),
            frame,
            "{} rewritten",
            d.display()
        );
        assert_eq!(&std::fs::read(d.join("rgb.png")).unwrap(), rgb);
    }
    let mut angles = std::collections::BTreeSet::new();
    for d in &dirs {
        let f = json(&d.join("frame.json"));
        let key = (f["sequence"].as_u64().unwrap(), f["stop"].as_u64().unwrap());
        assert!(angles.insert(key), "duplicate stop {key:?}");
    }
    assert_eq!(angles.len(), 40);
    // No temp file from the killed writer survives.
    let mut stack = vec![out.clone()];
    while let Some(p) = stack.pop() {
        for e in std::fs::read_dir(&p).unwrap() {
            let e = e.unwrap();
            let name = e.file_name().to_string_lossy().to_string();
            assert!(
                !name.ends_with(".tmp"),
                "temp file {name} left in {}",
                p.display()
            );
            if e.path().is_dir() {
                stack.push(e.path());
            }
        }
    }
}

#[test]
fn render_writes_pictures_for_a_person() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("render");
    let stdout = run_ok(&[
        "rig",
        "render",
        "--sim",
        "--object",
        "dumbbell",
        "--out",
        out.to_str().unwrap(),
    ]);
    for f in [
        "colour.png",
        "depth.png",
        "depth_colour.png",
        "mask.png",
        "labels.png",
        "still.jpg",
        "render.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing; printed:\n{stdout}");
    }
    let mask = image::open(out.join("mask.png")).unwrap().to_luma8();
    assert!(mask.pixels().filter(|p| p[0] == 255).count() > 1000);
    let depth = image::open(out.join("depth.png")).unwrap().to_luma16();
    let valid = depth.pixels().filter(|p| p[0] > 0).count();
    assert!(valid > 640 * 480 / 2, "only {valid} depth pixels");
}

#[test]
fn bad_input_gets_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x");
    let e = run_err(&[
        "rig",
        "capture",
        "--sim",
        "--object",
        "no_such_thing",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(e.contains("no_such_thing"), "{e}");
    let e = run_err(&[
        "rig",
        "turntable",
        "--device",
        "serial:/dev/does-not-exist",
        "status",
    ]);
    assert!(e.contains("/dev/does-not-exist"), "{e}");
    let e = run_err(&["rig", "turntable", "--device", "usb:3", "status"]);
    assert!(e.contains("usb:3"), "{e}");
    let e = run_err(&[
        "rig",
        "capture",
        "--sim",
        "--stops",
        "0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(e.contains("stops"), "{e}");
}

#[test]
fn turntable_commands_drive_the_simulated_turntable() {
    let s = run_ok(&["rig", "turntable", "--device", "sim:turntable", "status"]);
    assert!(s.contains("not homed") || s.contains("homed"), "{s}");
    let s = run_ok(&[
        "rig",
        "turntable",
        "--device",
        "sim:turntable",
        "goto",
        "90",
    ]);
    assert!(s.contains("at 90.0"), "{s}");
    let s = run_ok(&["rig", "devices", "--sim"]);
    assert!(
        s.contains("sim:sr300") && s.contains("sim:d3400") && s.contains("serial:"),
        "{s}"
    );
}

/// Mounts a small tmpfs (needs root, as in CI); `None` where mounting is not allowed.
fn small_disk(dir: &Path, size: &str) -> Option<PathBuf> {
    let mnt = dir.join("small-disk");
    std::fs::create_dir_all(&mnt).ok()?;
    let ok = Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
        .arg(&mnt)
        .stderr(Stdio::null())
        .status()
        .ok()?
        .success();
    ok.then_some(mnt)
}

#[test]
fn a_full_disk_is_reported_and_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let Some(mnt) = small_disk(dir.path(), "3m") else {
        eprintln!("SKIPPED: cannot mount a tmpfs here (not root); CI runs this as root");
        return;
    };
    let out = mnt.join("cap");
    let out_s = out.to_str().unwrap().to_string();
    let e = run_err(&[
        "rig",
        "capture",
        "--sim",
        "--sequences",
        "1",
        "--stops",
        "10",
        "--out",
        &out_s,
    ]);
    let copy = dir.path().join("copy");
    let status = Command::new("cp")
        .arg("-a")
        .arg(&out)
        .arg(&copy)
        .status()
        .unwrap();
    let _ = Command::new("umount").arg(&mnt).status();
    assert!(status.success());
    assert!(e.contains("No space left") && e.contains("cap"), "{e}");
    // What was captured is intact, and the capture resumes elsewhere.
    let done: Vec<_> = frame_dirs(&copy, 1, 10)
        .into_iter()
        .filter(|d| d.join("frame.json").exists())
        .collect();
    for d in &done {
        image::open(d.join("rgb.png")).unwrap();
        image::open(d.join("depth.png")).unwrap();
    }
    run_ok(&[
        "rig",
        "capture",
        "--sim",
        "--sequences",
        "1",
        "--stops",
        "10",
        "--out",
        copy.to_str().unwrap(),
    ]);
    let summary = json(&copy.join("capture.json"));
    assert_eq!(summary["matched_pairs"], 11);
    assert_eq!(
        summary["resumed_stops"].as_u64().unwrap() as usize,
        done.len()
    );
}

#[test]
fn a_corrupt_capture_folder_is_named_not_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cap");
    let out_s = out.to_str().unwrap();
    let args = [
        "rig",
        "capture",
        "--sim",
        "--sequences",
        "1",
        "--stops",
        "6",
        "--out",
        out_s,
    ];
    run_ok(&args);
    std::fs::remove_file(out.join("capture.json")).unwrap(); // as if interrupted at the end
    let frame = out.join("seq_00/stop_002/frame.json");
    std::fs::write(&frame, b"{\"sequence\": 0, \"stop\": ").unwrap();
    let e = run_err(&args);
    assert!(e.contains("seq_00/stop_002/frame.json"), "{e}");
    std::fs::write(out.join("session.json"), b"not json").unwrap();
    let e = run_err(&args);
    assert!(e.contains("session.json"), "{e}");
    assert!(
        out.join("seq_00/stop_003/rgb.png").exists(),
        "nothing may be deleted"
    );
}
