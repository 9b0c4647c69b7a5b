//! Object model fixtures for the synthetic-data tests: small simulated captures (calibration
//! turn first) turned into object model folders with the real pipeline, once per test binary.

#![allow(dead_code)]

use kreisel_capture::calibration::rotation::RotationConfig;
use kreisel_capture::session::{run_capture, CalibrationSource, CaptureConfig};
use kreisel_hal::board::BoardLayout;
use kreisel_sim::rig::{SimRig, SimRigConfig};
use kreisel_trainer::model::{build_model, ModelOptions};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

static ROOT: OnceLock<tempfile::TempDir> = OnceLock::new();
static MODELS: OnceLock<Mutex<HashMap<String, PathBuf>>> = OnceLock::new();

/// The model folder of `object` (2 sequences × `stops` stops, seed 5), built on first use.
pub fn model_dir(object: &str, stops: u32) -> PathBuf {
    let root = ROOT
        .get_or_init(|| tempfile::tempdir().expect("tempdir"))
        .path();
    let key = format!("{object}_{stops}");
    let models = MODELS.get_or_init(|| Mutex::new(HashMap::new()));
    // Hold the lock while building: tests of one binary run in parallel.
    let mut built = models.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(p) = built.get(&key) {
        return p.clone();
    }
    let capture = root.join(format!("capture_{key}"));
    let model = root.join(format!("model_{key}"));
    simulated_capture(object, 2, stops, 5, &capture);
    build_model(&capture, &model, &ModelOptions::default()).expect("build model");
    built.insert(key, model.clone());
    model
}

/// A simulated capture of `object` (calibration turn of 12 stops first) into `dir`.
pub fn simulated_capture(object: &str, sequences: u32, stops: u32, seed: u64, dir: &Path) {
    let rig = SimRig::new(SimRigConfig {
        object: object.into(),
        seed,
        ..SimRigConfig::default()
    })
    .expect("sim rig");
    let mut r = rig.rig().expect("rig devices");
    let mut op = rig.operator();
    let config = CaptureConfig {
        object: object.into(),
        sequences,
        stops,
        seed: Some(seed),
        calibration: CalibrationSource::Turn {
            board: BoardLayout::default(),
            rotation: RotationConfig {
                stops: 12,
                ..RotationConfig::default()
            },
        },
        ..CaptureConfig::default()
    };
    run_capture(&mut r, &mut op, &config, dir, &mut |_| {}).expect("capture");
}
