//! The simulated rig's part of the zoo and the demo: one calibration turn, captures, object
//! models.

use crate::learn::Stages;
use anyhow::{Context, Result};
use kreisel_capture::calibration::rotation::{calibrate_rig, RotationConfig};
use kreisel_capture::session::{run_capture, CalibrationSource, CaptureConfig};
use kreisel_hal::board::BoardLayout;
use kreisel_sim::objects::SimObject;
use kreisel_sim::rig::{SimRig, SimRigConfig};
use kreisel_trainer::object_model::{build_object_model, ObjectModelOptions};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How much the simulated rig captures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptureSizes {
    /// Turntable stops per placement (two placements per object).
    pub stops: u32,
    /// Stops of the calibration turn.
    pub calibration_stops: u32,
}

impl CaptureSizes {
    pub fn of(quick: bool) -> Self {
        if quick {
            CaptureSizes {
                stops: 6,
                calibration_stops: 12,
            }
        } else {
            // 36 stops, 10° apart: the pose net's unseen views lie between captured ones
            // 10° away. Against 12 stops (30°) the same number of pose samples gave validation
            // medians of 11.7° against 23.4° (BENCHMARKS.md, "Pose training", session 28);
            // an object model takes about 6 s more to build.
            CaptureSizes {
                stops: 36,
                calibration_stops: 24,
            }
        }
    }
}

/// One calibration turn of the empty simulated turntable into `dir`; returns its
/// `calibration.json`.
pub fn calibrate(dir: &Path, seed: u64, sizes: &CaptureSizes) -> Result<PathBuf> {
    let rig = SimRig::new(SimRigConfig {
        seed,
        ..SimRigConfig::default()
    })?;
    let mut r = rig.rig()?;
    let mut op = rig.operator();
    let rotation = RotationConfig {
        stops: sizes.calibration_stops,
        ..RotationConfig::default()
    };
    calibrate_rig(
        &mut r,
        &mut op,
        &BoardLayout::default(),
        &rotation,
        dir,
        &mut |_, _| {},
    )
    .with_context(|| format!("calibration turn into {}", dir.display()))?;
    Ok(dir.join("calibration.json"))
}

/// A capture of `object` on the simulated rig into `dir` (two placements).
pub fn capture(
    object: &SimObject,
    dir: &Path,
    calibration: &Path,
    seed: u64,
    sizes: &CaptureSizes,
) -> Result<()> {
    let rig = SimRig::new(SimRigConfig {
        object: object
            .source
            .as_ref()
            .map_or(object.name.clone(), |p| p.display().to_string()),
        seed,
        ..SimRigConfig::default()
    })?;
    let mut r = rig.rig()?;
    let mut op = rig.operator();
    let config = CaptureConfig {
        object: object.name.clone(),
        object_source: object.source.as_ref().map(|p| p.display().to_string()),
        sequences: 2,
        stops: sizes.stops,
        seed: Some(seed),
        calibration: CalibrationSource::File(calibration.to_path_buf()),
        ..CaptureConfig::default()
    };
    run_capture(&mut r, &mut op, &config, dir, &mut |_| {})
        .with_context(|| format!("capture into {}", dir.display()))?;
    Ok(())
}

/// Captures each object into `captures/NAME` and builds its object model in `models/NAME`;
/// returns the model folders. An object whose model is complete already (its `report.json`, written last,
/// there, a resumed run) is kept as it is.
pub fn capture_and_model(
    objects: &[SimObject],
    captures: &Path,
    models: &Path,
    calibration: &Path,
    seed: u64,
    sizes: &CaptureSizes,
    stages: &mut Stages,
) -> Result<Vec<PathBuf>> {
    let mut dirs = Vec::new();
    for obj in objects {
        let model = models.join(&obj.name);
        if model_complete(&model) {
            stages.note(&format!("object model {}: complete already", obj.name));
            dirs.push(model);
            continue;
        }
        let t = Instant::now();
        let cap = captures.join(&obj.name);
        if cap.exists() {
            // An unfinished capture of a killed run: started again.
            std::fs::remove_dir_all(&cap).with_context(|| format!("remove {}", cap.display()))?;
        }
        capture(obj, &cap, calibration, seed, sizes)?;
        stages.record(format!("capture {}", obj.name), t);
        let t = Instant::now();
        model_of(&cap, &model)?;
        stages.record(format!("object model {}", obj.name), t);
        dirs.push(model);
    }
    Ok(dirs)
}

/// The object model of the capture `cap` into `model` (a half-made one there is replaced).
pub fn model_of(cap: &Path, model: &Path) -> Result<()> {
    if model.exists() {
        std::fs::remove_dir_all(model).with_context(|| format!("remove {}", model.display()))?;
    }
    let options = ObjectModelOptions::of_capture(cap)
        .with_context(|| format!("the operator's settings in {}", cap.display()))?;
    build_object_model(cap, model, &options)
        .with_context(|| format!("object model of {}", cap.display()))?;
    Ok(())
}

/// Whether the object model in `dir` was finished (`report.json` is its last file).
pub fn model_complete(dir: &Path) -> bool {
    dir.join("model.json").is_file() && dir.join("report.json").is_file()
}
