//! The simulated rig as a whole: sensor models against the renderer's exact truth, clocks and
//! timestamps, and the real turntable driver over the pty moving what the cameras see.

use kreisel_hal::clock::Clock;
use kreisel_hal::device::{RgbdCamera, StillCamera, Turntable};
use kreisel_hal::geometry::base_from_turntable;
use kreisel_hal::geometry::rotation_angle_between;
use kreisel_sim::rig::{SimRig, SimRigConfig};
use std::time::Duration;

fn rig(object: &str, seed: u64) -> SimRig {
    SimRig::new(SimRigConfig {
        object: object.into(),
        seed,
        ..SimRigConfig::default()
    })
    .unwrap()
}

#[test]
fn sr300_depth_is_noisy_truth_with_holes() {
    let r = rig("epsom_salts", 1);
    r.place_object(0);
    let mut cam = r.open_rgbd();
    cam.start().unwrap();
    let f = cam.wait_frame(Duration::from_secs(1)).unwrap();
    let truth = f.truth.clone().unwrap();
    let pose = truth.camera_from_object.unwrap();
    let k = f.intrinsics;
    // Depth at object pixels: back-project and compare with the object's distance.
    let (mut n, mut holes) = (0usize, 0usize);
    for (x, y, m) in truth.mask.enumerate_pixels() {
        if m[0] != 255 {
            continue;
        }
        n += 1;
        let d = f.depth.get_pixel(x, y)[0];
        if d == 0 {
            holes += 1;
            continue;
        }
        let z = d as f64 * f.depth_scale_m;
        let p = k.backproject(x as f64 + 0.5, y as f64 + 0.5, z);
        // The object's points are within its size of its centre.
        let centre = pose.translation.vector;
        assert!(
            (p.coords - centre).norm() < 0.2,
            "depth pixel far from the object"
        );
    }
    assert!(n > 2000, "object covers {n} px");
    let hole_fraction = holes as f64 / n as f64;
    assert!(
        hole_fraction > 0.001 && hole_fraction < 0.3,
        "holes {hole_fraction}"
    );
    // Out-of-range and beyond-backdrop pixels have no depth; most of the image has some.
    let valid = f.depth.pixels().filter(|p| p[0] > 0).count();
    assert!(valid > 640 * 480 / 2);
    for p in f.depth.pixels().filter(|p| p[0] > 0) {
        let z = p[0] as f64 * f.depth_scale_m;
        assert!(
            (0.2..=1.5 + 0.05).contains(&z),
            "depth {z} outside the SR300's range"
        );
    }
}

#[test]
fn frames_are_deterministic_per_seed_and_differ_between_seeds() {
    let grab = |seed| {
        let r = rig("drill_3", seed);
        r.place_object(1);
        let mut cam = r.open_rgbd();
        cam.start().unwrap();
        let f = cam.wait_frame(Duration::from_secs(1)).unwrap();
        (f.colour.into_raw(), f.depth.into_raw())
    };
    let a = grab(5);
    assert_eq!(a, grab(5));
    assert_ne!(a, grab(6));
}

#[test]
fn sr300_streams_at_30_hz_on_its_own_clock() {
    let r = rig("brush", 2);
    let mut cam = r.open_rgbd();
    cam.start().unwrap();
    r.clock().sleep(Duration::from_secs(2));
    let frames = cam.poll_frames().unwrap();
    // 2 s at 30 Hz span ~60 frame numbers; a few are lost on the (simulated) USB link.
    let span = frames.last().unwrap().frame_number - frames[0].frame_number + 1;
    assert!((57..=61).contains(&span), "{span} frame numbers in 2 s");
    assert!(
        frames.len() > 40 && frames.len() as u64 <= span,
        "{} frames in 2 s",
        frames.len()
    );
    for w in frames.windows(2) {
        let gap = w[1].frame_number - w[0].frame_number;
        let dt = (w[1].host_time_ns - w[0].host_time_ns) as f64 / 1e6;
        assert!((dt - 33.333 * gap as f64).abs() < 1.0, "gap {gap}, dt {dt}");
        // The device clock ticks the exact frame period, off by its drift (< 100 ppm); the host
        // stamps carry the driver's mapping error (< 1 ms).
        let ddev = (w[1].device_time_ns - w[0].device_time_ns) as f64 / 1e6;
        let period = 100.0 / 3.0 * gap as f64;
        assert!(
            (ddev - period).abs() < period * 1e-4 + 1e-5,
            "device dt {ddev}"
        );
    }
    assert!((frames[0].device_time_ns - frames[0].host_time_ns).abs() > 1_000_000_000);
}

#[test]
fn d3400_takes_one_to_two_seconds_and_sees_the_object() {
    let r = rig("paper_roll", 3);
    r.place_object(0);
    let mut cam = r.open_still();
    let t0 = r.clock().now_ns();
    let s = cam.capture().unwrap();
    let took = (r.clock().now_ns() - t0) as f64 / 1e9;
    assert!((0.9..=2.1).contains(&took), "capture took {took} s");
    let img = image::load_from_memory(&s.jpeg).unwrap();
    assert_eq!((img.width(), img.height()), (s.width, s.height));
    let truth = s.truth.unwrap();
    assert!(truth.mask.pixels().filter(|p| p[0] == 255).count() > 5000);
    assert!(s.host_time_ns > s.host_trigger_ns && s.host_time_ns < s.host_downloaded_ns);
}

#[test]
fn the_platter_turns_where_the_driver_says() {
    let r = rig("drill_1", 4);
    r.place_object(0);
    let mut tt = r.open_turntable().unwrap();
    tt.home().unwrap();
    let mut cam = r.open_rgbd();
    cam.start().unwrap();
    let mut first = None;
    for deg in [0.0f64, 90.0, 200.0] {
        let reached = tt.rotate_to(deg.to_radians()).unwrap();
        r.clock().sleep(Duration::from_millis(500));
        cam.flush().unwrap();
        let f = cam.wait_frame(Duration::from_secs(1)).unwrap();
        let truth = f.truth.unwrap();
        let e = (truth.turntable_angle_rad - reached).abs();
        assert!(
            e < 0.05f64.to_radians(),
            "platter {} vs reported {}",
            truth.turntable_angle_rad,
            reached
        );
        let camera_from_object = truth.camera_from_object.unwrap();
        // camera_from_object = camera_from_base · base_from_turntable(angle) · turntable_from_object
        let turntable_from_object = base_from_turntable(truth.turntable_angle_rad).inverse()
            * truth.camera_from_base.inverse()
            * camera_from_object;
        match first {
            None => first = Some(turntable_from_object),
            Some(f0) => {
                let d: nalgebra::Isometry3<f64> = f0;
                assert!(
                    (d.translation.vector - turntable_from_object.translation.vector).norm() < 1e-9
                );
                assert!(
                    rotation_angle_between(&d.rotation, &turntable_from_object.rotation) < 1e-9
                );
            }
        }
    }
}
