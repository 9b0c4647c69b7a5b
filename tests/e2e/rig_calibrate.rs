//! End-to-end tests of `kreisel rig calibrate` on the simulated rig (SR300 noise, the board
//! laid off-centre on the platter), against the simulator's ground truth.

use crate::common;

use common::{json, run as kreisel};
use serde_json::Value;

/// Guards near what the simulated rig achieves (worst of the seeds below, measured: centre
/// 0.047 mm, axis 0.0018°, extrinsics 0.032 mm and 0.0029°), about twice that.
const CENTRE_MM: f64 = 0.1;
const AXIS_DEG: f64 = 0.005;
const EXTRINSICS_MM: f64 = 0.1;
const EXTRINSICS_DEG: f64 = 0.01;

#[test]
fn calibration_on_the_simulated_rig_meets_the_accuracy_targets() {
    let dir = tempfile::tempdir().unwrap();
    let seeds = ["11", "3", "7"];
    // One calibration per seed (rig noise, board placement), side by side.
    let results: Vec<(String, Value)> = std::thread::scope(|scope| {
        let runs: Vec<_> = seeds
            .iter()
            .map(|&seed| {
                let out = dir.path().join(format!("cal_{seed}"));
                scope.spawn(move || {
                    let o = kreisel(&[
                        "rig",
                        "calibrate",
                        "--sim",
                        "--seed",
                        seed,
                        "--out",
                        out.to_str().unwrap(),
                    ]);
                    assert!(
                        o.status.success(),
                        "seed {seed}: {}",
                        String::from_utf8_lossy(&o.stderr)
                    );
                    (seed.to_string(), json(&out.join("calibration.json")))
                })
            })
            .collect();
        runs.into_iter().map(|r| r.join().unwrap()).collect()
    });
    let mut table = String::new();
    let mut worst = [0.0f64; 4];
    for (seed, c) in &results {
        let e = &c["error_vs_ground_truth"];
        let row = [
            e["centre_mm"].as_f64().unwrap(),
            e["axis_deg"].as_f64().unwrap(),
            e["extrinsics_mm"].as_f64().unwrap(),
            e["extrinsics_deg"].as_f64().unwrap(),
        ];
        table += &format!(
            "seed {seed}: centre {:.4} mm, axis {:.5}°, extrinsics {:.4} mm {:.5}°\n",
            row[0], row[1], row[2], row[3]
        );
        for (w, v) in worst.iter_mut().zip(row) {
            *w = w.max(v);
        }
        // Both methods are reported, so the thesis's grid search is measured against least
        // squares.
        assert!(e["rgbd"]["grid_search_centre_mm"].as_f64().is_some());
        assert!(c["rgbd"]["axis_fit"]["grid_search"]["residual_rms_mm"]
            .as_f64()
            .is_some());
    }
    eprint!("{table}");
    assert!(worst[0] <= CENTRE_MM, "centre (≤ {CENTRE_MM} mm):\n{table}");
    assert!(worst[1] <= AXIS_DEG, "axis (≤ {AXIS_DEG}°):\n{table}");
    assert!(
        worst[2] <= EXTRINSICS_MM,
        "extrinsics (≤ {EXTRINSICS_MM} mm):\n{table}"
    );
    assert!(
        worst[3] <= EXTRINSICS_DEG,
        "extrinsics (≤ {EXTRINSICS_DEG}°):\n{table}"
    );
    for png in ["rgbd_axis.png", "still_axis.png"] {
        let img = image::open(dir.path().join("cal_11").join(png)).unwrap();
        assert!(img.width() > 400, "{png}");
    }
}

#[test]
fn a_wrong_board_file_is_refused_not_calibrated() {
    let dir = tempfile::tempdir().unwrap();
    // The rig's board, but with tags 1.25× too large: every pose reprojects badly.
    let mut board: Value = serde_json::from_str(include_str!("../../hal/data/board.json")).unwrap();
    for t in board["tags"].as_array_mut().unwrap() {
        let s = t["size_m"].as_f64().unwrap();
        t["size_m"] = (s * 1.25).into();
    }
    let board_path = dir.path().join("board.json");
    std::fs::write(&board_path, serde_json::to_vec(&board).unwrap()).unwrap();
    let out = dir.path().join("cal");
    let o = kreisel(&[
        "rig",
        "calibrate",
        "--sim",
        "--board",
        board_path.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("stop") && err.contains("px"), "{err}");
    assert!(
        !out.join("calibration.json").exists(),
        "a bad calibration was written"
    );
}

#[test]
fn calibration_reads_a_capture_folder_and_refuses_a_partial_one() {
    let dir = tempfile::tempdir().unwrap();
    let cap = dir.path().join("cap");
    let cap_s = cap.to_str().unwrap();
    let o = kreisel(&[
        "rig",
        "capture",
        "--sim",
        "--sequences",
        "1",
        "--stops",
        "12",
        "--out",
        cap_s,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // The capture carries the calibration its poses come from.
    let inner = json(&cap.join("calibration/calibration.json"));
    assert!(
        inner["error_vs_ground_truth"]["centre_mm"]
            .as_f64()
            .unwrap()
            <= 1.0
    );

    let out = dir.path().join("cal");
    let o = kreisel(&[
        "rig",
        "calibrate",
        "--from",
        cap_s,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = &json(&out.join("calibration.json"))["error_vs_ground_truth"];
    assert!(e["centre_mm"].as_f64().unwrap() <= 1.0, "{e}");

    // Four stops cannot calibrate: the error says how many frames there are and need to be.
    let small = dir.path().join("small");
    let o = kreisel(&[
        "rig",
        "capture",
        "--sim",
        "--sequences",
        "1",
        "--stops",
        "4",
        "--out",
        small.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let o = kreisel(&[
        "rig",
        "calibrate",
        "--from",
        small.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("4 frames") || err.contains("at least 6"),
        "{err}"
    );

    // A capture made with a calibration file copies it.
    let with = dir.path().join("with");
    let cal_file = out.join("calibration.json");
    let o = kreisel(&[
        "rig",
        "capture",
        "--sim",
        "--sequences",
        "1",
        "--stops",
        "3",
        "--calibration",
        cal_file.to_str().unwrap(),
        "--out",
        with.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        json(&with.join("calibration/calibration.json"))["rgbd"],
        json(&cal_file)["rgbd"]
    );
}
