//! # kreisel-runtime
//!
//! The robot's runtime: loads the trainer's ONNX files with tract and turns an RGB-D frame into
//! per-object masks and 6D poses. It links `kreisel-hal` and `kreisel-models` only:
//! never the simulator, the capture-side calibration or the trainer (`tests/lean.rs` checks the
//! dependency tree).
