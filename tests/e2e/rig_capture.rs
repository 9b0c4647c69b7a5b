//! End-to-end tests of the capture rig through the `kreisel` binary, on the simulated rig:
//! capture, resume after a real kill, overwrite protection, and the render command.

use crate::common;

use common::{json, kreisel, run_err, run_ok};
use kreisel_hal::fsutil::{is_temp_file_name, PAUSE_BEFORE_RENAME_ENV};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Files of a stop's recording folder and of its ground-truth folder (simulated rig).
const STOP_FILES: [&str; 4] = ["rgb.png", "depth.png", "still.jpg", "frame.json"];
const TRUTH_FILES: [&str; 5] = [
    "mask.png",
    "labels.png",
    "still_mask.png",
    "still_labels.png",
    "truth.json",
];

/// Every file under `dir`, recursively, sorted.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(p) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&p) else {
            continue;
        };
        for e in entries {
            let path = e.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                v.push(path);
            }
        }
    }
    v.sort();
    v
}

/// Temp files of interrupted atomic writes under `dir`.
fn temp_files(dir: &Path) -> Vec<PathBuf> {
    files_under(dir)
        .into_iter()
        .filter(|p| is_temp_file_name(&p.file_name().unwrap().to_string_lossy()))
        .collect()
}

/// The bytes of everything a capture folder holds as finished: `session.json`, the
/// calibration (once its `calibration.json` is there), and the recording and ground-truth
/// folders of the background and of every stop with a `frame.json`; relative paths. Each
/// finished stop must hold all its files.
fn finished_files(out: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut dirs = vec![];
    if out.join("calibration").join("calibration.json").is_file() {
        dirs.push(out.join("calibration"));
    }
    let mut stops = vec![PathBuf::from("background")];
    for seq in std::fs::read_dir(out).unwrap() {
        let seq = seq.unwrap().path();
        let name = seq.file_name().unwrap().to_string_lossy().to_string();
        if !name.starts_with("seq_") {
            continue;
        }
        for stop in std::fs::read_dir(&seq).unwrap() {
            stops.push(
                stop.unwrap()
                    .path()
                    .strip_prefix(out)
                    .unwrap()
                    .to_path_buf(),
            );
        }
    }
    for rel in stops {
        if !out.join(&rel).join("frame.json").is_file() {
            continue;
        }
        for f in STOP_FILES {
            assert!(
                out.join(&rel).join(f).is_file(),
                "{} lacks {f}",
                rel.display()
            );
        }
        for f in TRUTH_FILES {
            let truth = out.join("ground_truth").join(&rel);
            // The background has no still ground truth of its own to miss: it has what the rig
            // rendered, and at least the RGB-D mask.
            if rel != Path::new("background") || f == "mask.png" {
                assert!(truth.join(f).is_file(), "{} lacks {f}", truth.display());
            }
        }
        dirs.push(out.join(&rel));
        dirs.push(out.join("ground_truth").join(&rel));
    }
    let mut files = BTreeMap::new();
    files.insert(
        PathBuf::from("session.json"),
        std::fs::read(out.join("session.json")).unwrap(),
    );
    for d in dirs {
        for f in files_under(&d) {
            let rel = f.strip_prefix(out).unwrap().to_path_buf();
            files.insert(rel, std::fs::read(&f).unwrap());
        }
    }
    files
}

/// Every file of `before` is in `out` with the same bytes.
fn assert_unchanged(before: &BTreeMap<PathBuf, Vec<u8>>, out: &Path, when: &str) {
    for (rel, bytes) in before {
        let now = std::fs::read(out.join(rel))
            .unwrap_or_else(|e| panic!("{when}: {} gone: {e}", rel.display()));
        assert!(&now == bytes, "{when}: {} rewritten", rel.display());
    }
}

/// Every file under `out` other than temp files reads whole: images decode, JSON parses.
fn assert_nothing_half_written(out: &Path) {
    for f in files_under(out) {
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        if is_temp_file_name(&name) {
            continue;
        }
        match f.extension().and_then(|e| e.to_str()) {
            Some("png" | "jpg") => {
                image::open(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            }
            Some("json") => {
                json(&f);
            }
            _ => {}
        }
    }
}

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
fn killed_captures_resume_keeping_every_file_and_nothing_half_written() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cap");
    let out_s = out.to_str().unwrap();
    let (sequences, stops) = (2u32, 6u32);
    let args = [
        "rig",
        "capture",
        "--sim",
        "--object",
        "spray_bottle",
        "--sequences",
        "2",
        "--stops",
        "6",
        "--calibration-stops",
        "12",
        "--out",
        out_s,
        "--seed",
        "3",
    ];
    let dirs = frame_dirs(&out, sequences, stops);
    let done = || {
        dirs.iter()
            .filter(|d| d.join("frame.json").exists())
            .count()
    };
    // Killed (SIGKILL) four times, each time inside an atomic write on purpose: every write
    // pauses between its temp file and the rename, and the kill comes once the temp file of
    // the named file is seen after so many finished stops. Each resume runs the same command.
    let kills = [
        (1, "rgb.png"),
        (3, "still.jpg"),
        (6, "truth.json"),
        (8, "frame.json"),
    ];
    let mut before = BTreeMap::new();
    for (after, target) in kills {
        let mut child = kreisel()
            .args(args)
            .env(PAUSE_BEFORE_RENAME_ENV, "80")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let t0 = Instant::now();
        // This writer's temp files are named by its process id (a killed writer's are
        // removed by the resume, but maybe not yet).
        let wanted = format!(".{target}.{}.tmp", child.id());
        let tmp = loop {
            if done() >= after {
                let hit = temp_files(&out)
                    .into_iter()
                    .find(|p| p.file_name().unwrap().to_string_lossy() == wanted);
                if let Some(tmp) = hit {
                    child.kill().unwrap(); // SIGKILL: no chance to clean up
                    break tmp;
                }
            }
            assert!(
                t0.elapsed() < Duration::from_secs(120),
                "no write of {target} after {after} stops ({} done)",
                done()
            );
            assert!(
                child.try_wait().unwrap().is_none(),
                "capture ended before it was killed in a write of {target}"
            );
            std::thread::sleep(Duration::from_millis(1));
        };
        child.wait().unwrap();
        let n = done();
        // The kill landed inside the write: its temp file is still there, the file it was
        // to become is not (yet) replaced by it, and no file under a real name is partial.
        assert!(
            tmp.exists(),
            "{} vanished: not killed inside the write",
            tmp.display()
        );
        assert!(n >= after && n < (sequences * stops) as usize, "{n} stops");
        assert!(!out.join("capture.json").exists());
        assert_nothing_half_written(&out);
        // Nothing finished before an earlier kill was changed by the resume since.
        assert_unchanged(
            &before,
            &out,
            &format!("after the kill in {}", tmp.display()),
        );
        let now = finished_files(&out);
        assert!(
            now.len() > before.len(),
            "no progress before the kill in {target}"
        );
        eprintln!(
            "killed in {} after {n} stops, {:.1} s",
            tmp.strip_prefix(&out).unwrap().display(),
            t0.elapsed().as_secs_f64()
        );
        before = now;
    }
    let resumed = done();

    // The same command, without the pause, resumes and finishes.
    run_ok(&args);
    let summary = json(&out.join("capture.json"));
    assert_eq!(summary["matched_pairs"], 13, "{summary}");
    assert_eq!(summary["resumed_stops"].as_u64().unwrap() as usize, resumed);
    assert_unchanged(&before, &out, "after the last resume");
    let stop_files = before
        .keys()
        .filter(|p| p.starts_with("seq_00") || p.starts_with("ground_truth/seq_00"))
        .count();
    assert!(stop_files >= 9, "{:?}", before.keys().collect::<Vec<_>>());
    let mut angles = std::collections::BTreeSet::new();
    for d in &dirs {
        let f = json(&d.join("frame.json"));
        let key = (f["sequence"].as_u64().unwrap(), f["stop"].as_u64().unwrap());
        assert!(angles.insert(key), "duplicate stop {key:?}");
    }
    assert_eq!(angles.len(), (sequences * stops) as usize);
    // The resume removed the killed writers' temp files; everything reads whole.
    assert_eq!(temp_files(&out), Vec::<PathBuf>::new());
    assert_nothing_half_written(&out);
    // Every stop finished since the last kill adds its nine files.
    let added = ((sequences * stops) as usize - resumed) * (STOP_FILES.len() + TRUTH_FILES.len());
    assert_eq!(finished_files(&out).len(), before.len() + added);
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

/// A tmpfs mounted at `DIR/small-disk` while the value lives (mounting needs root, as in CI).
struct SmallDisk {
    mnt: PathBuf,
}

/// Runs `mount args…`; the error says why it did not work.
fn mount(args: &[&str], mnt: &Path) -> Result<(), String> {
    let out = Command::new("mount")
        .args(args)
        .arg(mnt)
        .output()
        .map_err(|e| format!("cannot run `mount`: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`mount {} {}` failed ({}): {}",
            args.join(" "),
            mnt.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl SmallDisk {
    fn mount(dir: &Path, size: &str) -> Result<Self, String> {
        let mnt = dir.join("small-disk");
        std::fs::create_dir_all(&mnt).map_err(|e| format!("{}: {e}", mnt.display()))?;
        mount(
            &["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"],
            &mnt,
        )?;
        Ok(SmallDisk { mnt })
    }

    /// Grows (or shrinks) the tmpfs in place, keeping its files.
    fn resize(&self, size: &str) -> Result<(), String> {
        mount(&["-o", &format!("remount,size={size}")], &self.mnt)
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.mnt).status();
    }
}

/// The paths between backticks in an error message.
fn quoted_paths(message: &str) -> Vec<PathBuf> {
    message
        .split('`')
        .skip(1)
        .step_by(2)
        .map(PathBuf::from)
        .collect()
}

#[test]
fn a_full_disk_is_reported_and_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let disk = SmallDisk::mount(dir.path(), FULL_DISK_SIZE).unwrap_or_else(|e| {
        panic!(
            "this test fills a small tmpfs and needs the rights to mount one (root, as in \
             CI): {e}"
        )
    });
    let out = disk.mnt.join("cap");
    let out_s = out.to_str().unwrap().to_string();
    let stops = 10;
    let args = [
        "rig",
        "capture",
        "--sim",
        "--sequences",
        "1",
        "--stops",
        "10",
        "--calibration-stops",
        "12",
        "--out",
        &out_s,
    ];
    let e = run_err(&args);
    assert!(e.contains("No space left"), "{e}");
    let dirs = frame_dirs(&out, 1, stops);
    let done = dirs
        .iter()
        .filter(|d| d.join("frame.json").exists())
        .count();
    // Frames were captured before the disk filled, and it filled before the end.
    assert!(
        done >= 2 && done < stops as usize,
        "{done} stops before the disk filled: {e}"
    );
    // The error names the file that did not fit: one of the first unfinished stop (stops are
    // shot in order), which the failed write left absent, without a temp file.
    let first_unfinished = PathBuf::from(format!("seq_00/stop_{done:03}"));
    let named: Vec<PathBuf> = quoted_paths(&e)
        .into_iter()
        .filter(|p| p.starts_with(&out))
        .collect();
    assert_eq!(named.len(), 1, "{e}");
    let rel = named[0].strip_prefix(&out).unwrap();
    let parent = rel.parent().unwrap();
    let name = rel.file_name().unwrap().to_string_lossy().to_string();
    assert!(
        (parent == first_unfinished && STOP_FILES.contains(&name.as_str()))
            || (parent == Path::new("ground_truth").join(&first_unfinished)
                && TRUTH_FILES.contains(&name.as_str())),
        "{e}"
    );
    assert!(!named[0].exists(), "{} exists: {e}", named[0].display());
    eprintln!(
        "{FULL_DISK_SIZE} full after {done} stops, in the write of {}",
        rel.display()
    );
    assert_eq!(temp_files(&out), Vec::<PathBuf>::new());
    assert_nothing_half_written(&out);
    let before = finished_files(&out);
    assert!(before.len() > done * (STOP_FILES.len() + TRUTH_FILES.len()));

    // More room, the same command: the capture resumes in place and keeps every byte.
    disk.resize("64m").unwrap_or_else(|e| panic!("{e}"));
    run_ok(&args);
    let summary = json(&out.join("capture.json"));
    assert_eq!(summary["matched_pairs"], stops + 1, "{summary}");
    assert_eq!(summary["resumed_stops"].as_u64().unwrap() as usize, done);
    assert_unchanged(&before, &out, "after resuming on the bigger disk");
    assert_nothing_half_written(&out);
    assert_eq!(temp_files(&out), Vec::<PathBuf>::new());
}

/// The tmpfs of the full-disk test: room for the calibration, the background and a few stops.
const FULL_DISK_SIZE: &str = "5m";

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

/// A box as a Wavefront OBJ whose material library is missing.
const BOX_OBJ: &str = "mtllib mug.mtl\n\
    v -1 -0.6 -0.4\nv 1 -0.6 -0.4\nv 1 0.6 -0.4\nv -1 0.6 -0.4\n\
    v -1 -0.6 0.4\nv 1 -0.6 0.4\nv 1 0.6 0.4\nv -1 0.6 0.4\n\
    usemtl glaze\n\
    f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\n\
    f 4 8 7\nf 4 7 3\nf 1 5 8\nf 1 8 4\nf 2 3 7\nf 2 7 6\n";

/// A capture of a mesh file records the file's stem as the object (the class name later on),
/// never its path; the path goes to `object_source`, and what loading it warned about (here the
/// missing material library) to `warnings`. `--name` names it explicitly.
#[test]
fn a_mesh_capture_is_named_by_the_file_stem_and_records_its_warnings() {
    let dir = tempfile::tempdir().unwrap();
    let nested = dir.path().join("some").join("folder");
    std::fs::create_dir_all(&nested).unwrap();
    let mesh = nested.join("mug.obj");
    std::fs::write(&mesh, BOX_OBJ).unwrap();
    let mesh_s = mesh.to_str().unwrap();
    let capture = |out: &Path, name: Option<&str>| {
        let out_s = out.to_str().unwrap();
        let mut args = vec![
            "rig",
            "capture",
            "--sim",
            "--object",
            mesh_s,
            "--sequences",
            "1",
            "--stops",
            "2",
            "--out",
            out_s,
        ];
        if let Some(n) = name {
            args.extend(["--name", n]);
        }
        run_ok(&args);
        json(&out.join("session.json"))
    };
    let session = capture(&dir.path().join("cap"), None);
    assert_eq!(session["object"], "mug", "{session}");
    assert_eq!(session["object_source"], mesh_s, "{session}");
    let warnings = session["warnings"].as_array().expect("warnings");
    assert_eq!(warnings.len(), 1, "{session}");
    let w = warnings[0].as_str().unwrap();
    assert!(w.contains("mug.obj") && w.contains("mug.mtl"), "{w}");
    let summary = json(&dir.path().join("cap").join("capture.json"));
    assert_eq!(summary["object"], "mug", "{summary}");

    let session = capture(&dir.path().join("named"), Some("coffee_mug"));
    assert_eq!(session["object"], "coffee_mug", "{session}");
    assert_eq!(session["object_source"], mesh_s, "{session}");

    // A procedural object records neither a source nor warnings.
    let out = dir.path().join("procedural");
    run_ok(&[
        "rig",
        "capture",
        "--sim",
        "--object",
        "brush",
        "--sequences",
        "1",
        "--stops",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    let session = json(&out.join("session.json"));
    assert_eq!(session["object"], "brush");
    assert!(session.get("object_source").is_none() && session.get("warnings").is_none());
}
