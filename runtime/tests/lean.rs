//! The robot's binary stays lean: `kreisel-runtime`'s normal dependencies (default features)
//! must not reach the simulator, the trainer, the training framework, the capture-side
//! calibration (AprilTag C library, Levenberg–Marquardt) or mesh loading.

use std::process::Command;

/// Crates the runtime must never link, with the reason a reader of a failure needs.
const FORBIDDEN: &[(&str, &str)] = &[
    (
        "kreisel-sim",
        "the simulator (rasteriser, procedural objects)",
    ),
    ("kreisel-trainer", "the trainer"),
    ("kreisel-capture", "capture sessions and calibration"),
    ("apriltag", "the AprilTag C library (calibration)"),
    ("apriltag-sys", "the AprilTag C library (calibration)"),
    ("levenberg-marquardt", "the calibration solver"),
    ("tobj", "OBJ mesh loading (simulator)"),
    ("burn", "the training framework"),
    ("burn-core", "the training framework"),
];

#[test]
fn runtime_dependency_tree_has_no_simulator_trainer_or_calibration() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let out = Command::new(&cargo)
        .args([
            "tree",
            "-p",
            "kreisel-runtime",
            "-e",
            "normal",
            "--prefix",
            "none",
            "--format",
            "{p}",
            "--offline",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo tree runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "cargo tree failed: {stderr}");
    let tree = String::from_utf8_lossy(&out.stdout);
    let names: Vec<&str> = tree
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    assert!(
        names.contains(&"kreisel-runtime") && names.contains(&"kreisel-hal"),
        "cargo tree printed no tree for kreisel-runtime:\n{tree}"
    );
    let found: Vec<String> = FORBIDDEN
        .iter()
        .filter(|(name, _)| names.contains(name))
        .map(|(name, why)| format!("{name} ({why})"))
        .collect();
    assert!(
        found.is_empty(),
        "kreisel-runtime links what the robot must not: {}\n{tree}",
        found.join(", ")
    );
}
