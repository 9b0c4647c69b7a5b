//! End to end: two simulated captures → `kreisel train model` → `kreisel train synth` (the
//! command outside checks run), its summary against the files on disk, the pose set through the
//! independent BOP peer check, the same seed giving the same bytes.

use crate::common;

use common::{json, object_model as model, run_err, run_ok};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn synth(models: &[&Path], out: &Path, seed: u64, extra: &[&str]) -> String {
    let seed = seed.to_string();
    let mut args = vec!["train", "synth"];
    args.extend(models.iter().map(|m| m.to_str().unwrap()));
    args.extend([
        "--out",
        out.to_str().unwrap(),
        "--seed",
        &seed,
        "--seg-scenes",
        "10",
        "--pose-per-view",
        "3",
        "--bin-backgrounds",
        "3",
    ]);
    args.extend(extra);
    run_ok(&args)
}

/// Every file under `root` (relative path → bytes), `timings.json` left out.
fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().unwrap() != "timings.json" {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

fn count(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|d| d.count() as u64)
        .unwrap_or(0)
}

#[test]
fn synthetic_dataset_from_two_object_models() {
    let dir = tempfile::tempdir().unwrap();
    let drill = model(dir.path(), "drill_1");
    let roll = model(dir.path(), "paper_roll");
    let out = dir.path().join("data");
    // Four views per object rendered from its model besides the captured ones.
    let rendered = ["--pose-rendered-views", "4"];
    let stdout = synth(&[&drill, &roll], &out, 7, &rendered);
    assert!(stdout.contains("pose samples/s"), "{stdout}");

    let summary = json(&out.join("summary.json"));
    let classes = summary["classes"].as_array().unwrap();
    assert_eq!(classes.len(), 2);
    assert_eq!(classes[0]["name"], "drill_1");
    assert_eq!(classes[1]["name"], "paper_roll");
    // The roll stands on the turntable: its axis is the model frame's vertical (as a line:
    // its flip turns it end over end), carried from the object file by registration.
    let axis: Vec<f64> = classes[1]["symmetry"]["continuous_axis"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(axis[2].abs() > 1f64.to_radians().cos(), "{axis:?}");
    assert_eq!(classes[1]["symmetry"]["discrete"][0]["order"], 2);
    let class_list = json(&out.join("classes.json"));
    assert_eq!(class_list["classes"][1]["id"], 2);
    for (i, c) in classes.iter().enumerate() {
        let id = i + 1;
        let (train_views, val_views) = (
            c["views"]["train"].as_u64().unwrap(),
            c["views"]["val"].as_u64().unwrap(),
        );
        assert_eq!(train_views + val_views, 12, "{c}");
        assert!(val_views >= 1, "{c}");
        assert_eq!(c["rendered_views"], 4, "{c}");
        for (split, views) in [("train", train_views + 4), ("val", val_views)] {
            // K samples per view, all written, as many as the summary says.
            let n = c["pose_samples"][split].as_u64().unwrap();
            assert_eq!(n, 3 * views, "{c}");
            let scene = out.join("pose").join(split).join(format!("{id:06}"));
            assert_eq!(count(&scene.join("rgb")), n);
            assert_eq!(count(&scene.join("mask_visib")), n);
            let samples = json(&scene.join("samples.json"));
            assert_eq!(samples.as_array().unwrap().len() as u64, n);
        }
        assert!(c["seg_instances"]["train"].as_u64().unwrap() > 0, "{c}");
    }
    for split in ["train", "val"] {
        let s = &summary["splits"][split];
        let scenes = s["seg_scenes"].as_u64().unwrap();
        let seg = out.join("seg").join(split);
        for sub in ["rgb", "labels", "instances", "scenes"] {
            assert_eq!(count(&seg.join(sub)), scenes, "{split}/{sub}");
        }
    }
    assert_eq!(
        summary["splits"]["train"]["seg_scenes"].as_u64().unwrap()
            + summary["splits"]["val"]["seg_scenes"].as_u64().unwrap(),
        10
    );
    for sheet in ["seg_contact_sheet.png", "pose_contact_sheet.png"] {
        let img = image::open(out.join(sheet)).unwrap();
        assert!(img.width() >= 320, "{sheet}");
    }
    // The validation split's views never appear in training samples.
    let splits = json(&out.join("splits.json"));
    for (i, c) in splits["classes"].as_array().unwrap().iter().enumerate() {
        let val: Vec<&str> = c["val"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        let train_samples = json(
            &out.join("pose/train")
                .join(format!("{:06}", i + 1))
                .join("samples.json"),
        );
        for s in train_samples.as_array().unwrap() {
            assert!(!val.contains(&s["view"].as_str().unwrap()), "{s}");
        }
        let rendered_samples = train_samples
            .as_array()
            .unwrap()
            .iter()
            .filter(|s| s["view"].as_str().unwrap().starts_with("render_"))
            .count();
        assert_eq!(rendered_samples, 4 * 3, "{}", c["name"]);
    }

    // The BOP peer check on the real generator's output.
    match std::env::var("KREISEL_PEER_PYTHON") {
        Ok(py) => {
            let tool = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/bop_check.py");
            let o = Command::new(&py)
                .arg(tool)
                .arg(out.join("pose"))
                .output()
                .expect("run the peer check");
            assert!(
                o.status.success(),
                "bop_check failed:\n{}\n{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            );
        }
        Err(_) => {
            // In CI the peer must run: a skip there would pass quietly.
            assert!(
                std::env::var_os("CI").is_none(),
                "CI is set but KREISEL_PEER_PYTHON is not (.ci/peer-venv.sh makes the venv)"
            );
            eprintln!(
                "SKIPPED the BOP peer check: KREISEL_PEER_PYTHON is not set (.ci/peer-venv.sh)"
            )
        }
    }

    // Same seed, same bytes (with another thread count too); another seed, other data.
    let again = dir.path().join("again");
    synth(
        &[&drill, &roll],
        &again,
        7,
        &[rendered[0], rendered[1], "--threads", "1"],
    );
    let (a, b) = (files(&out), files(&again));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert!(
            v == &b[k],
            "{} differs between two runs with seed 7",
            k.display()
        );
    }
    let other = dir.path().join("other");
    synth(&[&drill, &roll], &other, 8, &rendered);
    let c = files(&other);
    let differing = a
        .iter()
        .filter(|(k, v)| c.get(*k).is_some_and(|w| w != *v))
        .count();
    assert!(
        differing > a.len() / 2,
        "only {differing} of {} files differ",
        a.len()
    );

    // An existing dataset is kept unless --force.
    let err = run_err(&[
        "train",
        "synth",
        drill.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--seg-scenes",
        "2",
        "--pose-per-view",
        "1",
    ]);
    assert!(err.contains("--force"), "{err}");
    assert!(out.join("summary.json").is_file());
}

#[test]
fn bad_model_folders_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let not_a_model = dir.path().join("empty");
    std::fs::create_dir_all(&not_a_model).unwrap();
    let err = run_err(&[
        "train",
        "synth",
        not_a_model.to_str().unwrap(),
        "--out",
        dir.path().join("out").to_str().unwrap(),
    ]);
    assert!(err.contains("model.json"), "{err}");
    assert!(err.contains(not_a_model.to_str().unwrap()), "{err}");
    // Bad settings are refused before anything is written, naming the option.
    let out = dir.path().join("out2");
    for (flag, value, named) in [
        ("--size", "8", "size"),
        ("--pose-per-view", "0", "--pose-per-view"),
        ("--occlusion", "1.5", "--occlusion"),
        ("--val-fraction", "1", "val_fraction"),
    ] {
        let err = run_err(&[
            "train",
            "synth",
            not_a_model.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            flag,
            value,
        ]);
        assert!(err.contains(named), "{flag} {value}: {err}");
        assert!(!out.exists(), "{flag} {value} wrote {}", out.display());
    }
}
