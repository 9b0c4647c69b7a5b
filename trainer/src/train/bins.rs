//! The segmentation net on freshly rendered bin scenes: what it will meet on the robot.
//!
//! Scenes come from `kreisel-sim` (6–18 of the net's procedural classes heaped in the bin, an
//! SR300 view from above with its noise), seeds the dataset never used; each 640 × 480 frame is
//! scaled to the net's input as the runtime does (triangle filter, then the file's
//! normalisation) and run through **tract on the exported ONNX file**; the labels are scaled by
//! nearest neighbour. IoU per class, uninformed and informed (the scene's classes known), and
//! per named group of classes (e.g. classes that appeared in the training backgrounds against
//! classes that were only pasted).

use super::metrics::{argmax, Confusion};
use crate::error::{Result, TrainError};
use crate::nets::parity::metadata_props;
use crate::synth::background::render_bin_background;
use image::imageops::{resize, FilterType};
use kreisel_models::onnx::{NetMetadata, INPUT_NAME};
use kreisel_sim::objects::{load_object, procedural_names};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Mean IoU of a group of classes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupFigures {
    pub classes: Vec<String>,
    pub miou: f64,
    pub miou_informed: f64,
}

/// `bin_eval.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BinEval {
    pub scenes: usize,
    pub seed: u64,
    /// Over every class (background included) that occurs.
    pub miou: f64,
    pub miou_informed: f64,
    pub per_class_iou: BTreeMap<String, f64>,
    pub per_class_iou_informed: BTreeMap<String, f64>,
    pub groups: BTreeMap<String, GroupFigures>,
    /// Milliseconds per tract inference (one thread), mean.
    pub tract_ms: f64,
}

/// Reads the `kreisel.*` metadata of an ONNX file's bytes (through tract).
pub fn read_metadata(path: &Path, bytes: &[u8]) -> Result<NetMetadata> {
    let props = metadata_props(bytes).map_err(|e| TrainError::within(path, e))?;
    NetMetadata::from_props(&path.display().to_string(), &props)
        .map_err(|e| TrainError::bad_file(path, e.to_string()))
}

fn group_miou(c: &Confusion, ids: &[usize]) -> f64 {
    let v: Vec<f64> = ids.iter().filter_map(|&i| c.iou(i)).collect();
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Evaluates the segmentation net `onnx_path` on `scenes` fresh bin scenes of stream `seed`;
/// `groups` name sets of classes to report apart.
pub fn eval_bins(
    onnx_path: &Path,
    scenes: usize,
    seed: u64,
    groups: &[(String, Vec<String>)],
) -> Result<BinEval> {
    use tract_onnx::prelude::*;
    let bytes = std::fs::read(onnx_path).map_err(|e| TrainError::file("read", onnx_path, e))?;
    let meta = read_metadata(onnx_path, &bytes)?;
    let classes = meta.classes.len();
    let (w, h) = (meta.input.width, meta.input.height);
    let tract_err = |e: TractError| TrainError::bad_file(onnx_path, format!("{e:#}"));
    let plan = tract_onnx::onnx()
        .model_for_read(&mut std::io::Cursor::new(&bytes))
        .map_err(tract_err)?
        .with_input_names([INPUT_NAME])
        .map_err(tract_err)?
        .into_optimized()
        .map_err(tract_err)?
        .into_runnable()
        .map_err(tract_err)?;
    // The scene objects: the net's classes that are procedural objects.
    let mut objects = Vec::new();
    let mut class_of = Vec::new();
    for (id, name) in meta.classes.iter().enumerate().skip(1) {
        if procedural_names().contains(&name.as_str()) {
            objects.push(load_object(name)?);
            class_of.push(id as u8);
        }
    }
    if objects.is_empty() {
        return Err(TrainError::bad_file(
            onnx_path,
            "none of its classes is a procedural object the simulator can render",
        ));
    }
    let mut uninformed = Confusion::new(classes);
    let mut informed = Confusion::new(classes);
    let mut pred = Vec::new();
    let mut tract_s = 0.0;
    let n = (w * h) as usize;
    for i in 0..scenes {
        let bg = render_bin_background(&objects, &class_of, seed, i as u64);
        let rgb = resize(&bg.rgb, w, h, FilterType::Triangle);
        let labels = bg.labels.as_ref().expect("bin scenes are labelled");
        let labels = resize(labels, w, h, FilterType::Nearest);
        let mut x = vec![0f32; 3 * n];
        for (p, px) in rgb.pixels().enumerate() {
            let v = meta.input.normalise(px.0);
            for c in 0..3 {
                x[c * n + p] = v[c];
            }
        }
        let t = std::time::Instant::now();
        let input = Tensor::from_shape(&[1, 3, h as usize, w as usize], &x).map_err(tract_err)?;
        let out = plan.run(tvec!(input.into())).map_err(tract_err)?;
        tract_s += t.elapsed().as_secs_f64();
        let out = out[0].clone().into_tensor();
        let logits = out
            .try_as_plain_ram()
            .map_err(tract_err)?
            .as_slice::<f32>()
            .map_err(tract_err)?;
        argmax(logits, classes, None, &mut pred);
        uninformed.add(&pred, labels.as_raw());
        let mut allowed = vec![false; classes];
        allowed[0] = true;
        for &l in labels.as_raw() {
            if let Some(a) = allowed.get_mut(usize::from(l)) {
                *a = true;
            }
        }
        argmax(logits, classes, Some(&allowed), &mut pred);
        informed.add(&pred, labels.as_raw());
    }
    let per = |c: &Confusion| -> BTreeMap<String, f64> {
        meta.classes
            .iter()
            .enumerate()
            .filter_map(|(i, name)| c.iou(i).map(|v| (name.clone(), v)))
            .collect()
    };
    let mut out_groups = BTreeMap::new();
    for (name, members) in groups {
        let ids: Vec<usize> = members
            .iter()
            .filter_map(|m| meta.classes.iter().position(|c| c == m))
            .collect();
        out_groups.insert(
            name.clone(),
            GroupFigures {
                classes: members.clone(),
                miou: group_miou(&uninformed, &ids),
                miou_informed: group_miou(&informed, &ids),
            },
        );
    }
    Ok(BinEval {
        scenes,
        seed,
        miou: uninformed.miou(),
        miou_informed: informed.miou(),
        per_class_iou: per(&uninformed),
        per_class_iou_informed: per(&informed),
        groups: out_groups,
        tract_ms: tract_s * 1e3 / scenes.max(1) as f64,
    })
}
