//! `kreisel onboard` on the simulated rig (the command outside checks run): new objects' captures
//! learnt onto a zoo made by `kreisel zoo make --quick`, while the rig is still capturing
//! (`--watch`); a killed onboarding resumes without leaving nets that look complete; bad input is
//! refused before anything long starts.
//!
//! The quick sizes prove the plumbing (classes grown, blocks copied, files deployed, times
//! reported); accuracy is measured by the demo and the shipped zoo's test.

use crate::common;

use common::{json, kreisel, run_err, run_ok};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::OnceLock;
use std::time::Instant;

/// `kreisel zoo make --quick` of spray_bottle and paper_roll into `root/{zoo,work}`: `(zoo,
/// its object models)`.
fn make_zoo(root: &Path) -> (PathBuf, Vec<PathBuf>) {
    if root.exists() {
        std::fs::remove_dir_all(root).unwrap();
    }
    let (zoo, work) = (root.join("zoo"), root.join("work"));
    zoo_make(&zoo, &work);
    let models = ["spray_bottle", "paper_roll"]
        .iter()
        .map(|n| work.join("models").join(n))
        .collect();
    (zoo, models)
}

/// `kreisel zoo make --quick` of spray_bottle and paper_roll into `zoo`, working in `work`.
fn zoo_make(zoo: &Path, work: &Path) {
    run_ok(&[
        "zoo",
        "make",
        "--quick",
        "--known",
        "spray_bottle,paper_roll",
        "--out",
        zoo.to_str().unwrap(),
        "--work",
        work.to_str().unwrap(),
    ]);
}

/// The quick zoo, made once for this file's tests (under cargo's temporary folder for
/// integration tests).
fn zoo() -> &'static (PathBuf, Vec<PathBuf>) {
    static ZOO: OnceLock<(PathBuf, Vec<PathBuf>)> = OnceLock::new();
    ZOO.get_or_init(|| make_zoo(&Path::new(env!("CARGO_TARGET_TMPDIR")).join("onboard_zoo")))
}

/// The card's command reproduces its nets bit for bit: the same command again gives
/// byte-identical ONNX files and identical figures (the full-size command, 9 minutes, was
/// checked the same way: `BENCHMARKS.md` "Zoo"). An existing zoo is not overwritten; a run
/// that goes on from an earlier run's work folder says so in its card.
#[test]
fn the_zoo_command_reproduces_its_nets() {
    let (a, _) = zoo();
    let tmp = tempfile::tempdir().unwrap();
    let (b, _) = make_zoo(&tmp.path().join("again"));
    let (a, b) = (
        kreisel::zoo::load_zoo(a).unwrap().card,
        kreisel::zoo::load_zoo(&b).unwrap().card,
    );
    let sha = |c: &kreisel::zoo::ZooCard, n: &str| {
        c.files
            .iter()
            .find(|f| f.name == n)
            .map(|f| f.sha256.clone())
            .unwrap()
    };
    for n in ["seg.onnx", "pose.onnx"] {
        assert_eq!(sha(&a, n), sha(&b, n), "{n}");
    }
    assert_eq!(a.eval.per_class_iou, b.eval.per_class_iou);
    assert_eq!(a.eval.overall, b.eval.overall);
    assert_eq!(a.known, ["spray_bottle", "paper_roll"]);
    let again = run_err(&[
        "zoo",
        "make",
        "--quick",
        "--out",
        tmp.path().join("again/zoo").to_str().unwrap(),
    ]);
    assert!(again.contains("card.json"), "{again}");
    // Made again from the same work folder, the run goes on from the finished work: the same
    // nets, and a card that says its times are that run's alone.
    assert!(!a.resumed && !b.resumed);
    let resumed_zoo = tmp.path().join("again/zoo_resumed");
    zoo_make(&resumed_zoo, &tmp.path().join("again/work"));
    let c = kreisel::zoo::load_zoo(&resumed_zoo).unwrap().card;
    assert!(c.resumed);
    for n in ["seg.onnx", "pose.onnx"] {
        assert_eq!(sha(&c, n), sha(&b, n), "{n}");
    }
    let md = std::fs::read_to_string(resumed_zoo.join("CARD.md")).unwrap();
    assert!(md.contains("resumed from an earlier run's work"), "{md}");
}

/// A quick simulated capture of `object` into `dir` (as the rig does it).
fn capture(object: &str, dir: &Path) {
    common::sim_capture(dir, object, 5);
}

fn onboard_args<'a>(zoo: &'a Path, models: &'a [PathBuf], out: &'a Path) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "onboard".into(),
        "--quick".into(),
        "--models".into(),
        zoo.display().to_string(),
        "--out".into(),
        out.display().to_string(),
        "--objects".into(),
    ];
    a.extend(models.iter().map(|m| m.display().to_string()));
    a
}

#[test]
fn onboarding_picks_up_captures_as_they_complete_and_grows_both_nets() {
    let (zoo, models) = zoo();
    let tmp = tempfile::tempdir().unwrap();
    let (watch, out) = (tmp.path().join("captures"), tmp.path().join("nets"));
    std::fs::create_dir_all(&watch).unwrap();
    let mut args = onboard_args(zoo, models, &out);
    args.extend(
        ["--watch", watch.to_str().unwrap(), "--expect", "2"]
            .iter()
            .map(|s| s.to_string()),
    );
    // Onboarding starts first and waits; the rig then captures one object after the other.
    let t = Instant::now();
    let child = kreisel()
        .args(&args)
        .stderr(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    capture("brush", &watch.join("brush"));
    let first_done = t.elapsed();
    capture("dumbbell", &watch.join("dumbbell"));
    let out_put = child.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&out_put.stderr);
    assert!(out_put.status.success(), "{log}");
    assert!(
        log.contains("watch: capture of `brush` complete")
            && log.contains("watch: capture of `dumbbell` complete"),
        "{log}"
    );
    assert!(first_done < t.elapsed());

    let r = json(&out.join("onboard.json"));
    assert_eq!(
        r["known"],
        serde_json::json!(["spray_bottle", "paper_roll"])
    );
    assert_eq!(r["new"], serde_json::json!(["brush", "dumbbell"]));
    assert_five_classes(&out);
    let pose = json(&out.join("pose_net.json"));
    let names: Vec<&str> = pose["spec"]["objects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["spray_bottle", "paper_roll", "brush", "dumbbell"]);
    // The time from the last frame to deployed nets is the trainings' and the last model's,
    // less than the whole run (which waited for both captures).
    let secs = r["onboarding_seconds"].as_f64().unwrap();
    let last = r["last_frame_unix_s"].as_f64().unwrap();
    let deployed = r["deployed_unix_s"].as_f64().unwrap();
    assert!(secs > 0.0 && (deployed - last - secs).abs() < 1e-3, "{r}");
    assert!(secs < t.elapsed().as_secs_f64(), "{r}");
    for f in [
        "seg.onnx",
        "pose.onnx",
        "seg.safetensors",
        "pose_head.safetensors",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    // The new objects' models are kept for the next onboarding.
    assert!(out.join("work/objects/brush/model.json").is_file());
}

#[test]
fn a_killed_onboarding_leaves_no_complete_looking_nets_and_resumes() {
    let (zoo, models) = zoo();
    let tmp = tempfile::tempdir().unwrap();
    let cap = tmp.path().join("cap_brush");
    capture("brush", &cap);
    let out = tmp.path().join("nets");
    let mut args = onboard_args(zoo, models, &out);
    args.extend(["--new".to_string(), cap.display().to_string()]);
    // Killed as the segmentation net starts to train: at once, since the quick onboarding's
    // trainings and deployment can end within a second of the dataset (a kill 1.5 s later found
    // finished nets on an idle machine).
    let mut child = kreisel()
        .args(&args)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut seen = String::new();
    for line in BufReader::new(stderr).lines() {
        let line = line.unwrap();
        seen.push_str(&line);
        seen.push('\n');
        if line.starts_with("onboard: synthetic data") {
            child.kill().unwrap();
            break;
        }
    }
    child.wait().unwrap();
    assert!(seen.contains("onboard: synthetic data"), "{seen}");
    for f in ["seg.onnx", "onboard.json"] {
        assert!(!out.join(f).exists(), "{f} after the kill:\n{seen}");
    }
    // The same command again: the object model and the dataset are kept, the nets finished.
    let o = kreisel().args(&args).output().unwrap();
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{log}");
    assert!(
        log.contains("object model brush: complete already"),
        "{log}"
    );
    assert!(log.contains("using the complete dataset"), "{log}");
    let r = json(&out.join("onboard.json"));
    assert_eq!(r["new"], serde_json::json!(["brush"]));
    assert!(out.join("seg.onnx").is_file() && out.join("pose.onnx").is_file());
    // A finished onboarding is not overwritten.
    let e = run_err(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("onboard.json"), "{e}");

    // The onboarded nets are a starting point like the zoo: one more object onto them, with
    // the object model the first onboarding kept.
    let cap2 = tmp.path().join("cap_dumbbell");
    capture("dumbbell", &cap2);
    let out2 = tmp.path().join("nets2");
    let mut all = models.clone();
    all.push(out.join("work/objects/brush"));
    let mut args2 = onboard_args(&out, &all, &out2);
    args2.extend(["--new".to_string(), cap2.display().to_string()]);
    run_ok(&args2.iter().map(String::as_str).collect::<Vec<_>>());
    assert_five_classes(&out2);
}

#[test]
fn bad_onboarding_input_is_refused_before_anything_long_starts() {
    let (zoo, models) = zoo();
    let tmp = tempfile::tempdir().unwrap();
    let cap = tmp.path().join("cap_brush");
    capture("brush", &cap);
    let out = tmp.path().join("nets");
    let run = |models: &[PathBuf], new: &[&Path], extra: &[&str]| -> String {
        let mut a = onboard_args(zoo, models, &out);
        for n in new {
            a.extend(["--new".to_string(), n.display().to_string()]);
        }
        a.extend(extra.iter().map(|s| s.to_string()));
        run_err(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    // --objects must be exactly the nets' classes.
    let e = run(&models[..1], &[&cap], &[]);
    assert!(
        e.contains("knows `paper_roll`") && e.contains("--objects"),
        "{e}"
    );
    let brush_model = tmp.path().join("model_brush");
    run_ok(&[
        "train",
        "model",
        cap.to_str().unwrap(),
        "--out",
        brush_model.to_str().unwrap(),
    ]);
    let mut extra = models.clone();
    extra.push(brush_model.clone());
    let e = run(&extra, &[&cap], &[]);
    assert!(
        e.contains(&format!("--objects {}", brush_model.display()))
            && e.contains("`brush` is not a class"),
        "{e}"
    );
    // A capture that is unfinished, or none at all.
    let unfinished = tmp.path().join("cap_unfinished");
    copy_dir(&cap, &unfinished);
    std::fs::remove_file(unfinished.join("capture.json")).unwrap();
    let e = run(models, &[&unfinished], &[]);
    assert!(
        e.contains(&format!("--new {}", unfinished.display())) && e.contains("unfinished"),
        "{e}"
    );
    let e = run(models, &[tmp.path()], &[]);
    assert!(
        e.contains(&format!("--new {}", tmp.path().display())),
        "{e}"
    );
    // A new object the nets know already, or twice.
    let known_cap = tmp.path().join("cap_paper_roll");
    capture("paper_roll", &known_cap);
    let e = run(models, &[&known_cap], &[]);
    assert!(e.contains("already a class of the nets"), "{e}");
    let again = tmp.path().join("cap_brush_again");
    copy_dir(&cap, &again);
    let e = run(models, &[&cap, &again], &[]);
    assert!(e.contains("both hold `brush`"), "{e}");
    // Nets whose two files disagree.
    let bad_zoo = tmp.path().join("bad_zoo");
    copy_dir(zoo, &bad_zoo);
    let mut pose = json(&bad_zoo.join("pose_net.json"));
    pose["spec"]["objects"][0]["name"] = "kettle".into();
    std::fs::write(bad_zoo.join("pose_net.json"), pose.to_string()).unwrap();
    let mut a = onboard_args(&bad_zoo, models, &out);
    a.extend(["--new".to_string(), cap.display().to_string()]);
    let e = run_err(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("pose_net.json") && e.contains("kettle"), "{e}");
    // Settings out of range.
    let e = run(models, &[&cap], &["--old-share", "2"]);
    assert!(e.contains("--old-share 2"), "{e}");
    let e = run(models, &[&cap], &["--seg-minutes", "0"]);
    assert!(e.contains("--seg-minutes"), "{e}");
    // No new captures at all.
    let e = run(models, &[], &[]);
    assert!(e.contains("--new") && e.contains("--watch"), "{e}");
    assert!(!out.exists(), "nothing written for refused input");
}

/// The segmentation net in `nets` knows the zoo's two objects, then brush and dumbbell.
fn assert_five_classes(nets: &Path) {
    let seg = json(&nets.join("seg_net.json"));
    let want = [
        "background",
        "spray_bottle",
        "paper_roll",
        "brush",
        "dumbbell",
    ];
    assert_eq!(
        seg["classes"],
        serde_json::json!(want),
        "{}",
        nets.display()
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}
