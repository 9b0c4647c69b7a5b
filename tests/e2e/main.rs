//! Kreisel's end-to-end tests on the simulated rig: the `kreisel` binary driven as its users
//! drive it (capture, calibration, object models, synthesis, training, the zoo, onboarding, the
//! demo and the console), one module per capability.
//!
//! One test binary instead of one per file: the files' tests share the two cores (a file whose
//! last test runs alone no longer leaves a core idle) and the workspace links one binary here,
//! not ten. Run one module with `cargo test --test e2e demo::`.

mod common;
mod console;
mod demo;
mod onboard;
#[path = "../../trainer/tests/stages/peer/mod.rs"]
mod peer;
mod rig_calibrate;
mod rig_capture;
mod rig_turntable;
mod train_model;
mod train_seg;
mod train_synth;
mod zoo;
