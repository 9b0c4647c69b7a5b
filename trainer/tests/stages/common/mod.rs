//! Fixtures: small simulated captures (calibration turn first, or the rig's calibration made
//! once per test binary) and object model folders built from them with the real pipeline,
//! once per test binary.

#![allow(dead_code)]

use kreisel_capture::calibration::rotation::{calibrate_rig, RotationConfig};
use kreisel_capture::session::{run_capture, CalibrationSource, CaptureConfig};
use kreisel_hal::board::BoardLayout;
use kreisel_sim::rig::{SimRig, SimRigConfig};
use kreisel_trainer::object_model::{build_object_model, ObjectModelOptions};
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
    build_object_model(&capture, &model, &ObjectModelOptions::default()).expect("build model");
    built.insert(key, model.clone());
    model
}

/// A simulated capture of `object` (calibration turn of 12 stops first) into `dir`.
pub fn simulated_capture(object: &str, sequences: u32, stops: u32, seed: u64, dir: &Path) {
    let calibration = CalibrationSource::Turn {
        board: BoardLayout::default(),
        rotation: RotationConfig {
            stops: 12,
            ..RotationConfig::default()
        },
    };
    capture_with(object, sequences, stops, seed, dir, calibration);
}

/// The calibration (`calibration.json`) of the simulated rig of `seed`: one turn of 12 stops
/// of the empty turntable, made on first use once per test binary and seed.
pub fn rig_calibration(seed: u64) -> PathBuf {
    static CALIBRATIONS: OnceLock<Mutex<HashMap<u64, PathBuf>>> = OnceLock::new();
    let root = ROOT
        .get_or_init(|| tempfile::tempdir().expect("tempdir"))
        .path();
    let all = CALIBRATIONS.get_or_init(|| Mutex::new(HashMap::new()));
    let mut made = all.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(p) = made.get(&seed) {
        return p.clone();
    }
    let rig = SimRig::new(SimRigConfig {
        seed,
        ..SimRigConfig::default()
    })
    .expect("sim rig");
    let mut r = rig.rig().expect("rig devices");
    let mut op = rig.operator();
    let out = root.join(format!("calibration_{seed}"));
    let rotation = RotationConfig {
        stops: 12,
        ..RotationConfig::default()
    };
    calibrate_rig(
        &mut r,
        &mut op,
        &BoardLayout::default(),
        &rotation,
        &out,
        &mut |_, _| {},
    )
    .expect("calibration turn");
    let path = out.join("calibration.json");
    made.insert(seed, path.clone());
    path
}

/// A simulated capture of `object` into `dir` that takes the calibration of its rig
/// ([`rig_calibration`] of the same seed) instead of turning again.
pub fn simulated_capture_calibrated(
    object: &str,
    sequences: u32,
    stops: u32,
    seed: u64,
    dir: &Path,
) {
    let calibration = CalibrationSource::File(rig_calibration(seed));
    capture_with(object, sequences, stops, seed, dir, calibration);
}

fn capture_with(
    object: &str,
    sequences: u32,
    stops: u32,
    seed: u64,
    dir: &Path,
    calibration: CalibrationSource,
) {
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
        calibration,
        ..CaptureConfig::default()
    };
    run_capture(&mut r, &mut op, &config, dir, &mut |_| {}).expect("capture");
}

/// `op` applied on the training backend (autodiff) to `x` (`[n, c, h, w]` = `shape`), and the
/// gradient of `Σ op(x) · r` with respect to `x`: the op's values and its vector-Jacobian
/// product with `r`, as the backend computes them.
pub fn values_and_gradient(
    x: &[f32],
    shape: [usize; 4],
    r: &[f32],
    op: impl Fn(burn::tensor::Tensor<4>) -> burn::tensor::Tensor<4>,
) -> (Vec<f32>, Vec<f32>) {
    use burn::tensor::{Device, Tensor, TensorData};
    let d = Device::flex().autodiff();
    let x = Tensor::<4>::from_data(TensorData::new(x.to_vec(), shape), &d).require_grad();
    let y = op(x.clone());
    let r = Tensor::<4>::from_data(TensorData::new(r.to_vec(), y.dims()), &d);
    let grads = (y.clone() * r).sum().backward();
    let values = y.into_data().try_to_vec::<f32>().expect("f32");
    let dx = x
        .grad(&grads)
        .expect("x has a gradient")
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32");
    (values, dx)
}
