//! Capture benchmark: what one simulated SR300 frame costs (render + sensor model), what one
//! simulated D3400 still costs (render + JPEG), and how many stops per second a whole capture
//! session runs on the unthrottled simulated clock (turntable over the pty, both cameras,
//! timestamp matching, PNG/JPEG writes, ground truth).
//!
//! `cargo bench -p kreisel-hal --bench capture` (add `-- --quick` for fewer repetitions).

use kreisel_capture::session::{run_capture, CaptureConfig};
use kreisel_hal::clock::Clock;
use kreisel_hal::device::{RgbdCamera, StillCamera, Turntable};
use kreisel_sim::rig::{SimRig, SimRigConfig};
use std::time::{Duration, Instant};

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let objects = ["epsom_salts", "drill_1", "spray_bottle"];
    let frames = if quick { 10 } else { 60 };
    println!("# kreisel capture benchmark ({} frames per object)", frames);
    for object in objects {
        let rig = match SimRig::new(SimRigConfig {
            object: object.into(),
            ..SimRigConfig::default()
        }) {
            Ok(r) => r,
            Err(e) => {
                eprintln!("{object}: {e}");
                std::process::exit(1);
            }
        };
        rig.place_object(0);
        let mut tt = rig.open_turntable().expect("turntable");
        tt.home().expect("home");
        let mut cam = rig.open_rgbd();
        cam.start().expect("start");
        // Each frame at a new angle, so no render is reused from the cache.
        let mut total = Duration::ZERO;
        for i in 0..frames {
            tt.rotate_to(i as f64 * 0.1).expect("rotate");
            rig.clock().sleep(Duration::from_millis(400));
            cam.flush().expect("flush");
            rig.clock().sleep(Duration::from_millis(40));
            let t = Instant::now();
            let f = cam.wait_frame(Duration::from_secs(1)).expect("frame");
            total += t.elapsed();
            std::hint::black_box(f);
        }
        let sr300_ms = total.as_secs_f64() * 1e3 / frames as f64;
        let mut still = rig.open_still();
        let t = Instant::now();
        for _ in 0..frames / 4 + 1 {
            std::hint::black_box(still.capture().expect("still"));
        }
        let still_ms = t.elapsed().as_secs_f64() * 1e3 / (frames / 4 + 1) as f64;
        println!(
            "{object:>14}: SR300 frame (640×480 render + sensor model) {sr300_ms:6.2} ms; \
             D3400 still ({}×{} render + JPEG) {still_ms:6.2} ms",
            still.intrinsics().width,
            still.intrinsics().height
        );
    }

    let stops = if quick { 10 } else { 40 };
    let rig = SimRig::new(SimRigConfig {
        object: "drill_1".into(),
        ..SimRigConfig::default()
    })
    .expect("rig");
    let dir = tempfile::tempdir().expect("tempdir");
    let mut r = rig.rig().expect("rig devices");
    let mut op = rig.operator();
    let config = CaptureConfig {
        object: "drill_1".into(),
        sequences: 2,
        stops: stops / 2,
        ..CaptureConfig::default()
    };
    let t = Instant::now();
    let summary = run_capture(&mut r, &mut op, &config, dir.path(), &mut |_| {}).expect("capture");
    let wall = t.elapsed().as_secs_f64();
    println!(
        "capture 2 sequences × {} stops (+ background): {:.2} s wall, {:.1} stops/s, \
         simulated rig time {:.1} s ({:.0}× real time); {} discarded",
        stops / 2,
        wall,
        summary.matched_pairs as f64 / wall,
        summary.rig_duration_s,
        summary.rig_duration_s / wall,
        summary.discarded_pairs
    );
}
