//! What the data folder holds, found by the files each command writes: capture folders
//! (`session.json`), object models (`model.json`), nets folders (`seg.onnx`, a training's
//! `checkpoint/state.json` or its reports), perception outputs (`overlay.png`), evaluations
//! (`eval.json`). Wherever a command put them, up to [`MAX_DEPTH`] folders down.

use super::confine::DataRoot;
use serde::Serialize;
use serde_json::{json, Value};
use std::path::Path;
use std::time::SystemTime;

/// How deep the scan looks (an onboarding's work folder is `OUT/work/nets/…`).
pub const MAX_DEPTH: usize = 5;

/// Folders inside the recognised ones that are never searched further.
const INSIDE: &[&str] = &[
    "views",
    "masks",
    "checkpoint",
    "pose_features",
    "seg",
    "pose",
];

/// `GET /api/folders`.
#[derive(Debug, Default, Serialize)]
pub struct Folders {
    pub captures: Vec<Value>,
    pub objects: Vec<Value>,
    pub nets: Vec<Value>,
    pub perception: Vec<Value>,
    pub evals: Vec<Value>,
}

fn read(path: &Path) -> Option<Value> {
    serde_json::from_slice(&std::fs::read(path).ok()?).ok()
}

fn modified(path: &Path) -> f64 {
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(SystemTime::UNIX_EPOCH).ok())
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Everything recognisable under the data folder, newest first within each kind.
pub fn scan(root: &DataRoot) -> Folders {
    let mut out = Folders::default();
    walk(root, root.path(), 0, &mut out);
    for list in [
        &mut out.captures,
        &mut out.objects,
        &mut out.nets,
        &mut out.perception,
        &mut out.evals,
    ] {
        list.sort_by(|a, b| {
            let t = |v: &Value| v["modified"].as_f64().unwrap_or(0.0);
            t(b).total_cmp(&t(a))
        });
    }
    out
}

fn walk(root: &DataRoot, dir: &Path, depth: usize, out: &mut Folders) {
    let Some(rel) = root.relative(dir) else {
        return;
    };
    let file = |name: &str| format!("{rel}/{name}");
    if dir.join("session.json").is_file() {
        out.captures.push(capture(dir, &rel));
        return;
    }
    if dir.join("model.json").is_file() {
        let m = read(&dir.join("model.json")).unwrap_or(Value::Null);
        out.objects.push(json!({
            "path": rel,
            "name": m["name"],
            "views": m["views"],
            "sequences": m["alignment"]["sequences"],
            "complete": dir.join("report.json").is_file(),
            "preview": dir.join("preview.png").is_file().then(|| file("preview.png")),
            "modified": modified(&dir.join("model.json")),
        }));
        return;
    }
    let state = dir.join("checkpoint").join("state.json");
    let is_nets =
        dir.join("seg.onnx").is_file() || dir.join("seg_report.json").is_file() || state.is_file();
    if is_nets {
        let classes = read(&dir.join("seg_net.json"))
            .map(|n| n["classes"].clone())
            .unwrap_or(Value::Null);
        out.nets.push(json!({
            "path": rel,
            "classes": classes,
            "training": state.is_file() && !dir.join("seg_report.json").is_file(),
            "deployed": dir.join("seg.onnx").is_file(),
            "modified": modified(&dir.join("seg_report.json")).max(modified(&state)),
        }));
    }
    if dir.join("overlay.png").is_file() {
        out.perception.push(json!({
            "path": rel,
            "overlay": file("overlay.png"),
            "detections": dir.join("detections.json").is_file().then(|| file("detections.json")),
            "modified": modified(&dir.join("overlay.png")),
        }));
    }
    if dir.join("eval.json").is_file() {
        let e = read(&dir.join("eval.json")).unwrap_or(Value::Null);
        out.evals.push(json!({
            "path": rel,
            "miou": e["miou"],
            "examples": dir.join("eval_examples.png").is_file().then(|| file("eval_examples.png")),
            "modified": modified(&dir.join("eval.json")),
        }));
    }
    if depth >= MAX_DEPTH {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut subdirs: Vec<_> = entries
        .flatten()
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .filter(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            !name.starts_with('.') && !INSIDE.contains(&name.as_str())
        })
        .map(|e| e.path())
        .collect();
    subdirs.sort();
    for sub in subdirs {
        walk(root, &sub, depth + 1, out);
    }
}

fn capture(dir: &Path, rel: &str) -> Value {
    let session = read(&dir.join("session.json")).unwrap_or(Value::Null);
    let (frames, latest) = match kreisel_hal::capture::CaptureFolder::open(dir) {
        Ok(f) => {
            let frames = f.frames().unwrap_or_default();
            let latest = frames
                .iter()
                .max_by(|a, b| {
                    modified(&a.dir.join("frame.json"))
                        .total_cmp(&modified(&b.dir.join("frame.json")))
                })
                .map(|f| {
                    format!(
                        "{rel}/{}",
                        kreisel_hal::capture::stop_dir(
                            f.record.sequence.unwrap_or(0),
                            f.record.stop
                        )
                        .join("rgb.png")
                        .to_string_lossy()
                    )
                });
            (frames.len(), latest)
        }
        Err(_) => (0, None),
    };
    json!({
        "path": rel,
        "object": session["object"],
        "simulated": session["simulated"],
        "sequences": session["sequences"],
        "stops": session["stops"],
        "frames": frames,
        "complete": dir.join("capture.json").is_file(),
        "latest_frame": latest,
        "mask_settings": dir.join(kreisel_trainer::object_model::OPERATOR_MASK_SETTINGS).is_file(),
        "alignment_overrides": dir.join(kreisel_trainer::object_model::OPERATOR_ALIGNMENT).is_file(),
        "modified": modified(&dir.join("session.json")).max(modified(&dir.join("capture.json"))),
    })
}

/// `GET /api/training`: a nets folder's curves — the segmentation training's checkpoint
/// while it runs (`checkpoint/state.json`, one point per epoch), its report when done, and the
/// pose report's curve.
pub fn training(dir: &Path) -> Value {
    let state = read(&dir.join("checkpoint").join("state.json"));
    let seg_report = read(&dir.join("seg_report.json"));
    let pose_report = read(&dir.join("pose_report.json"));
    let seg_curve = seg_report
        .as_ref()
        .map(|r| r["curve"].clone())
        .or_else(|| state.as_ref().map(|s| s["curve"].clone()))
        .unwrap_or(Value::Null);
    json!({
        "running": state.is_some() && seg_report.is_none(),
        "seg": {
            "epoch": state.as_ref().map(|s| s["epoch"].clone()),
            "curve": seg_curve,
            "val_miou": seg_report.as_ref().map(|r| r["val_miou"].clone()),
            "per_class_iou": seg_report.as_ref().map(|r| r["per_class_iou"].clone()),
            "train_seconds": seg_report.as_ref().map(|r| r["train_seconds"].clone()),
        },
        "pose": pose_report.as_ref().map(|r| json!({
            "loss": r["loss"],
            "curve": r["curve"],
            "median_px": r["overall"]["median_px"],
            "median_deg": r["overall"]["median_deg"],
        })),
    })
}
