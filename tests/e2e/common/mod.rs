//! Helpers shared by the end-to-end tests: running the `kreisel` binary and reading its files.

#![allow(dead_code)]

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

/// The `kreisel` binary, with no standard input (as in CI).
pub fn kreisel() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_kreisel"));
    c.stdin(Stdio::null());
    c
}

/// Runs `kreisel args…`.
pub fn run(args: &[&str]) -> Output {
    kreisel().args(args).output().expect("run kreisel")
}

/// Runs `kreisel args…`, which must succeed; returns its standard output.
pub fn run_ok(args: &[&str]) -> String {
    let out = run(args);
    assert!(
        out.status.success(),
        "kreisel {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

/// Runs `kreisel args…`, which must fail; returns its standard error.
pub fn run_err(args: &[&str]) -> String {
    let out = run(args);
    assert!(!out.status.success(), "kreisel {args:?} should have failed");
    String::from_utf8_lossy(&out.stderr).to_string()
}

/// Reads a JSON file.
pub fn json(path: &Path) -> Value {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A quick simulated capture of `object` into `cap` through the CLI (2 placements × 6 stops,
/// seed `seed`, a 12-stop calibration turn).
pub fn sim_capture(cap: &Path, object: &str, seed: u64) {
    let seed = seed.to_string();
    run_ok(&[
        "rig",
        "capture",
        "--sim",
        "--object",
        object,
        "--sequences",
        "2",
        "--stops",
        "6",
        "--seed",
        &seed,
        "--calibration-stops",
        "12",
        "--out",
        cap.to_str().unwrap(),
    ]);
}

/// A simulated capture of `object` ([`sim_capture`], seed 3) and its object model, both
/// through the CLI, in `dir`; returns the model folder.
pub fn object_model(dir: &Path, object: &str) -> PathBuf {
    let cap = dir.join(format!("cap_{object}"));
    let model = dir.join(format!("model_{object}"));
    sim_capture(&cap, object, 3);
    run_ok(&[
        "train",
        "model",
        cap.to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
    ]);
    model
}
