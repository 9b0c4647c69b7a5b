//! Calibration benchmark: AprilTag detection per frame (SR300 640×480 and D3400 stills from the
//! simulated rig), and a full calibration from one turn: the turn itself on the simulated rig
//! (unthrottled clock), then detection + PnP + axis fits + extrinsics.
//!
//! `cargo bench -p kreisel-hal --bench calibration` (`-- --quick` for fewer repetitions).

use kreisel_capture::calibration::rotation::{
    board_from_layout, calibrate_frames, capture_rotation, RotationConfig,
};
use kreisel_capture::calibration::{AxisCheckConfig, DetectorConfig, TagDetector};
use kreisel_sim::rig::{SimRig, SimRigConfig};
use std::time::Instant;

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let rig = SimRig::new(SimRigConfig::default()).expect("rig");
    let mut devices = rig.rig().expect("devices");
    let mut operator = rig.operator();
    let stops = if quick { 12 } else { 24 };
    let t = Instant::now();
    let frames = capture_rotation(
        &mut devices,
        &mut operator,
        &RotationConfig {
            stops,
            ..RotationConfig::default()
        },
        &mut |_, _| {},
    )
    .expect("turn");
    let turn_s = t.elapsed().as_secs_f64();

    let mut detector = TagDetector::new(DetectorConfig::default()).expect("detector");
    let (mut rgbd_s, mut still_s, mut tags) = (0.0, 0.0, 0usize);
    for f in &frames {
        let t = Instant::now();
        tags += detector.detect(&f.rgbd).expect("detect").len();
        rgbd_s += t.elapsed().as_secs_f64();
        if let Some(s) = &f.still {
            let t = Instant::now();
            detector.detect(s).expect("detect");
            still_s += t.elapsed().as_secs_f64();
        }
    }
    let n = frames.len() as f64;
    let board = board_from_layout(rig.board()).expect("board");
    let t = Instant::now();
    let run = calibrate_frames(
        &board,
        &devices.rgbd.intrinsics(),
        Some(&devices.still.intrinsics()),
        &frames,
        &AxisCheckConfig::default(),
    )
    .expect("calibration");
    let calibrate_s = t.elapsed().as_secs_f64();
    let still = devices.still.intrinsics();
    println!("# kreisel calibration benchmark ({stops} stops, one full turn)");
    println!(
        "AprilTag 36h11 detection: SR300 640×480 {:.1} ms/frame ({:.1} tags/frame), D3400 {}×{} {:.1} ms/frame",
        rgbd_s * 1e3 / n,
        tags as f64 / n,
        still.width,
        still.height,
        still_s * 1e3 / n
    );
    println!(
        "calibration turn on the simulated rig: {turn_s:.2} s wall; detection + PnP + axis fits + \
         extrinsics: {calibrate_s:.2} s; SR300 circle residual {:.3} mm RMS",
        run.rgbd_fit.least_squares.residual_rms_mm
    );
}
