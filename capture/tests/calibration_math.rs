//! Calibration on synthetic rigs with known truth: a board of nine tags on a ring, lying a
//! little tilted and off-centre on the platter (the operator never places it perfectly), two
//! cameras, 36 frames over a full turn, corners with 0.3 px Gaussian noise (seeded).

use kreisel_capture::calibration::synthetic::{ideal_detections, render_board_view};
use kreisel_capture::calibration::{
    calibrate, estimate_extrinsics, fit_axis, frames_from_detections, ground_truth_errors, report,
    tag_corners_board, AxisCheckConfig, Board, Calibration, ExtrinsicsConfig, ExtrinsicsPair,
    FrameDetections, TagDetection, TagDetector,
};
use kreisel_hal::geometry::{look_at, rotation_angle_between, Distortion, Intrinsics, Pose};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::collections::BTreeMap;

const NOISE_PX: f64 = 0.3;

fn ring_board(size_scale: f64) -> Board {
    let tags = (0..9u32)
        .map(|i| {
            let a = i as f64 * std::f64::consts::TAU / 9.0;
            let c = [0.15 * a.cos(), 0.15 * a.sin()];
            (i, tag_corners_board(0.05 * size_scale, c, a))
        })
        .collect::<BTreeMap<_, _>>();
    Board::new(tags).unwrap()
}

struct Rig {
    rgbd: Intrinsics,
    still: Intrinsics,
    rgbd_from_base: Pose,
    still_from_base: Pose,
    turntable_from_board: Pose,
}

/// The board lies 1.2° tilted and 7 mm off the axis; turntable x = board x projected, as the
/// calibration defines it.
fn rig() -> Rig {
    let tilt = UnitQuaternion::from_scaled_axis(
        Vector3::new(0.5f64.cos(), 0.5f64.sin(), 0.0) * 1.2f64.to_radians(),
    );
    let n = tilt * Vector3::z(); // the axis in board coordinates
    let x = (Vector3::x() - n * n.x).normalize();
    let y = n.cross(&x);
    let board_from_turntable = Isometry3::from_parts(
        Translation3::new(0.0055, -0.0043, 0.0),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
            Matrix3::from_columns(&[x, y, n]),
        )),
    );
    let rgbd = Intrinsics {
        width: 640,
        height: 480,
        fx: 617.3,
        fy: 616.1,
        cx: 318.6,
        cy: 242.2,
        distortion: Distortion {
            k1: 0.04,
            k2: -0.03,
            p1: 0.0005,
            p2: -0.0003,
            k3: 0.0,
        },
    };
    let still = Intrinsics {
        width: 1200,
        height: 800,
        fx: 1790.0,
        fy: 1790.0,
        cx: 601.0,
        cy: 398.5,
        distortion: Distortion {
            k1: -0.08,
            k2: 0.05,
            ..Distortion::default()
        },
    };
    Rig {
        rgbd,
        still,
        rgbd_from_base: look_at(
            &Point3::new(0.52, -0.05, 0.45),
            &Point3::new(0.0, 0.0, 0.02),
            &Vector3::z(),
        ),
        still_from_base: look_at(
            &Point3::new(0.62, 0.25, 0.55),
            &Point3::new(0.0, 0.0, 0.0),
            &Vector3::z(),
        ),
        turntable_from_board: board_from_turntable.inverse(),
    }
}

fn angle(i: usize, step_deg: f64) -> f64 {
    (i as f64 * step_deg).to_radians()
}

fn camera_from_board(rig: &Rig, camera_from_base: &Pose, angle_rad: f64) -> Pose {
    camera_from_base * Isometry3::rotation(Vector3::z() * angle_rad) * rig.turntable_from_board
}

fn noisy(dets: Vec<TagDetection>, rng: &mut rand_pcg::Pcg64Mcg) -> Vec<TagDetection> {
    let noise = Normal::new(0.0, NOISE_PX).unwrap();
    dets.into_iter()
        .map(|mut d| {
            for c in &mut d.corners_px {
                c[0] += noise.sample(rng);
                c[1] += noise.sample(rng);
            }
            d
        })
        .collect()
}

/// Detections of `n` frames, `step_deg` apart, of one camera.
fn frames(
    rig: &Rig,
    board_seen: &Board,
    intr: &Intrinsics,
    camera_from_base: &Pose,
    n: usize,
    step_deg: f64,
    seed: u64,
) -> Vec<FrameDetections> {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let pose = camera_from_board(rig, camera_from_base, angle(i, step_deg));
            FrameDetections {
                label: format!("stop {i:02}"),
                detections: noisy(ideal_detections(intr, &pose, board_seen), &mut rng),
                turntable_angle_rad: Some(angle(i, step_deg)),
            }
        })
        .collect()
}

fn centre_and_axis_errors(est: &Pose, truth: &Pose) -> (f64, f64) {
    let centre_mm = (est.translation.vector - truth.translation.vector).norm() * 1e3;
    let axis_deg = (est.rotation * Vector3::z())
        .angle(&(truth.rotation * Vector3::z()))
        .to_degrees();
    (centre_mm, axis_deg)
}

#[test]
fn full_turn_recovers_axis_and_extrinsics() {
    let rig = rig();
    let board = ring_board(1.0);
    // The same 36 stops seen by both cameras (labels pair them for the extrinsics).
    let rgbd_frames = frames(&rig, &board, &rig.rgbd, &rig.rgbd_from_base, 36, 10.0, 1);
    let still_frames = frames(&rig, &board, &rig.still, &rig.still_from_base, 36, 10.0, 2);
    for f in rgbd_frames.iter().chain(&still_frames) {
        assert_eq!(f.detections.len(), 9, "{}: all tags visible", f.label);
    }
    let started = std::time::Instant::now();
    let run = calibrate(
        &board,
        &rig.rgbd,
        &rgbd_frames,
        Some((&rig.still, &still_frames)),
        &AxisCheckConfig::default(),
        &ExtrinsicsConfig::default(),
    )
    .unwrap();
    let seconds = started.elapsed().as_secs_f64();
    let still_fit = run.still_fit.as_ref().unwrap();
    for (name, fit, truth) in [
        ("rgbd", &run.rgbd_fit, &rig.rgbd_from_base),
        ("still", still_fit, &rig.still_from_base),
    ] {
        let (centre_mm, axis_deg) = centre_and_axis_errors(&fit.camera_from_base, truth);
        let gs_mm = (Vector3::from(fit.grid_search.centre_camera_m) - truth.translation.vector)
            .norm()
            * 1e3;
        let rot_deg =
            rotation_angle_between(&fit.camera_from_base.rotation, &truth.rotation).to_degrees();
        let angle_err = fit
            .angle_errors_rad
            .as_ref()
            .unwrap()
            .iter()
            .fold(0.0f64, |m, e| m.max(e.abs()))
            .to_degrees();
        eprintln!(
            "{name}: centre {centre_mm:.3} mm, grid search {gs_mm:.3} mm, axis {axis_deg:.4}°, \
             full rotation {rot_deg:.4}°, radius {:.1} mm, radial RMS {:.3} mm, \
             worst angle error {angle_err:.4}°, mean frame RMS {:.3} px",
            fit.least_squares.radius_m * 1e3,
            fit.least_squares.residual_rms_mm,
            fit.frame_rms_px.iter().sum::<f64>() / 36.0
        );
        assert!(centre_mm < 1.0, "{name}: centre error {centre_mm} mm");
        assert!(axis_deg < 0.2, "{name}: axis error {axis_deg}°");
        assert!(gs_mm < 2.0, "{name}: grid search centre error {gs_mm} mm");
        // With reported angles the base frame's yaw is fixed too.
        assert!(rot_deg < 0.3, "{name}: rotation error {rot_deg}°");
        assert!(
            angle_err < 0.2,
            "{name}: recovered angles off by {angle_err}°"
        );
        assert!((fit.coverage_rad.to_degrees() - 350.0).abs() < 1.0);
        // turntable_from_board is the truth too (the board's tilt and offset).
        let dt = (fit.turntable_from_board.translation.vector
            - rig.turntable_from_board.translation.vector)
            .norm();
        let dr = rotation_angle_between(
            &fit.turntable_from_board.rotation,
            &rig.turntable_from_board.rotation,
        );
        assert!(
            dt < 1.5e-3 && dr < 0.2f64.to_radians(),
            "{name}: turntable_from_board off by {dt} m, {dr} rad"
        );
    }

    let extr = run.extrinsics.as_ref().unwrap();
    let true_extr = rig.still_from_base * rig.rgbd_from_base.inverse();
    let e_mm =
        (extr.still_from_rgbd.translation.vector - true_extr.translation.vector).norm() * 1e3;
    let e_deg =
        rotation_angle_between(&extr.still_from_rgbd.rotation, &true_extr.rotation).to_degrees();
    let m_mm =
        (extr.mean_still_from_rgbd.translation.vector - true_extr.translation.vector).norm() * 1e3;
    eprintln!(
        "extrinsics: joint {e_mm:.3} mm / {e_deg:.4}° (mean of frames {m_mm:.3} mm), \
         spread {:.2} mm / {:.3}°, joint RMS still {:.3} px rgbd {:.3} px; whole run {seconds:.2} s",
        extr.spread_mm, extr.spread_deg, extr.rms_px_still, extr.rms_px_rgbd,
    );
    assert_eq!(extr.frames.len(), 36);
    assert!(e_mm < 2.0 && e_deg < 0.3, "extrinsics {e_mm} mm {e_deg}°");
    // Per-point RMS of 2D noise with σ = 0.3 px per axis is 0.3·√2 ≈ 0.42 px.
    assert!(extr.rms_px_still > 0.35 && extr.rms_px_still < 0.5);

    // calibration.json round trip and the ground-truth errors.
    let mut cal = run.calibration.clone();
    let gt = ground_truth_errors(
        &cal,
        &rig.rgbd_from_base,
        Some(&rig.still_from_base),
        Some(&true_extr),
    )
    .unwrap();
    eprintln!("{gt:?}");
    assert!(gt.rgbd.centre_mm < 1.0 && gt.rgbd.axis_deg < 0.2);
    assert!(gt.still.unwrap().centre_mm < 1.0 && gt.still.unwrap().axis_deg < 0.2);
    assert!(gt.extrinsics_mm.unwrap() < 2.0 && gt.extrinsics_deg.unwrap() < 0.3);
    cal.error_vs_ground_truth = Some(gt);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("calibration.json");
    cal.save(&path).unwrap();
    let back = Calibration::load(&path).unwrap();
    // JSON keeps floats to ~1e-16 relative, not always bit for bit.
    let restored = back.board.to_board().unwrap();
    for (id, c) in board.tags() {
        let r = restored.corners(*id).unwrap();
        for (a, b) in c.iter().flatten().zip(r.iter().flatten()) {
            assert!((a - b).abs() < 1e-15);
        }
    }
    let p = back.rgbd.camera_from_base().unwrap();
    assert!(
        (p.translation.vector - run.rgbd_fit.camera_from_base.translation.vector).norm() < 1e-12
    );
    assert!(back.still_from_rgbd().unwrap().is_some());

    // A corrupted file names the file and the field.
    let text = std::fs::read_to_string(&path).unwrap();
    let bad = text.replacen("\"format_version\": 1", "\"format_version\": 7", 1);
    std::fs::write(&path, bad).unwrap();
    let err = Calibration::load(&path).unwrap_err().to_string();
    assert!(
        err.contains("format_version") && err.contains("calibration.json"),
        "{err}"
    );

    // The figure 3.7 plot.
    let png = dir.path().join("axis_rgbd.png");
    report::write_axis_plot(&png, &run.rgbd_fit, "SR300 AXIS FIT").unwrap();
    let img = image::open(&png).unwrap().to_rgb8();
    let has = |c: [u8; 3]| img.pixels().any(|p| p.0 == c);
    assert!(has([31, 119, 180]) && has([44, 160, 44]) && has([214, 39, 40]) && has([255, 127, 14]));
}

#[test]
fn rendered_images_through_the_detector_give_the_axis() {
    // The whole chain on rendered images: detector, PnP, axis fit (8 stops, 45° apart;
    // rendering with distortion costs ~0.3 s a frame).
    let rig = rig();
    let board = ring_board(1.0);
    let mut detector = TagDetector::new(Default::default()).unwrap();
    let mut dets = Vec::new();
    let mut detect_s = 0.0;
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(12);
    let pixel_noise = Normal::new(0.0, 3.0).unwrap();
    for i in 0..8 {
        let a = angle(i, 45.0);
        let pose = camera_from_board(&rig, &rig.rgbd_from_base, a);
        let mut img = render_board_view(&rig.rgbd, &pose, &board, 2).unwrap();
        // Sensor noise, σ = 3 grey levels.
        for p in img.pixels_mut() {
            p.0[0] = (p.0[0] as f64 + pixel_noise.sample(&mut rng))
                .round()
                .clamp(0.0, 255.0) as u8;
        }
        let t0 = std::time::Instant::now();
        let found = detector.detect(&img).unwrap();
        detect_s += t0.elapsed().as_secs_f64();
        assert_eq!(found.len(), 9, "stop {i}");
        dets.push(FrameDetections {
            label: format!("stop {i:02}"),
            detections: found,
            turntable_angle_rad: Some(a),
        });
    }
    let config = AxisCheckConfig::default();
    let poses = frames_from_detections(&rig.rgbd, &board, &dets, &config).unwrap();
    let fit = fit_axis(&poses, &config).unwrap();
    let (centre_mm, axis_deg) = centre_and_axis_errors(&fit.camera_from_base, &rig.rgbd_from_base);
    let rms = fit.frame_rms_px.iter().sum::<f64>() / 8.0;
    eprintln!(
        "rendered: centre {centre_mm:.3} mm, axis {axis_deg:.4}°, mean frame RMS {rms:.3} px, \
         detection {:.1} ms per 640×480 frame",
        detect_s / 8.0 * 1e3
    );
    assert!(
        centre_mm < 1.5 && axis_deg < 0.3,
        "{centre_mm} mm {axis_deg}°"
    );
}

#[test]
fn bad_captures_give_clear_errors() {
    let rig = rig();
    let board = ring_board(1.0);
    let config = AxisCheckConfig::default();
    let intr = &rig.rgbd;
    let truth = &rig.rgbd_from_base;
    let fit = |dets: &[FrameDetections]| {
        frames_from_detections(intr, &board, dets, &config).and_then(|p| fit_axis(&p, &config))
    };

    // Too few frames.
    let err = fit(&frames(&rig, &board, intr, truth, 5, 72.0, 4))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("5 frames") && err.contains("at least 6"),
        "{err}"
    );

    // Half a turn.
    let err = fit(&frames(&rig, &board, intr, truth, 18, 10.0, 5))
        .unwrap_err()
        .to_string();
    eprintln!("{err}");
    assert!(
        err.contains("partial rotation") && err.contains("cover 170°"),
        "{err}"
    );
    assert!(err.contains("0° to 170°"), "{err}");

    // One frame sees only two tags.
    let mut dets = frames(&rig, &board, intr, truth, 36, 10.0, 6);
    dets[7].detections.retain(|d| d.id == 2 || d.id == 5);
    let err = fit(&dets).unwrap_err().to_string();
    eprintln!("{err}");
    assert!(
        err.contains("stop 07") && err.contains("2 of the board's tags seen"),
        "{err}"
    );
    assert!(
        err.contains("[2, 5]") && err.contains("4 required"),
        "{err}"
    );

    // The board described with tags 1.5× too large (their positions right).
    let wrong = ring_board(1.5);
    let dets = frames(&rig, &board, intr, truth, 36, 10.0, 7);
    let err = frames_from_detections(intr, &wrong, &dets, &config)
        .and_then(|p| fit_axis(&p, &config))
        .unwrap_err()
        .to_string();
    eprintln!("{err}");
    assert!(
        err.contains("reproject worse") && err.contains("stop "),
        "{err}"
    );

    // The camera was bumped by 2 cm along its optical axis during one frame (off the circle;
    // a sideways bump would look like a turntable angle error, caught below).
    let mut dets = frames(&rig, &board, intr, truth, 36, 10.0, 8);
    let bumped = Isometry3::translation(0.0, 0.0, 0.02) * truth;
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(9);
    dets[20].detections = noisy(
        ideal_detections(
            intr,
            &camera_from_board(&rig, &bumped, angle(20, 10.0)),
            &board,
        ),
        &mut rng,
    );
    let err = fit(&dets).unwrap_err().to_string();
    eprintln!("{err}");
    assert!(
        err.contains("do not lie on a circle") && err.contains("`stop 20`"),
        "{err}"
    );

    // The turntable reported a wrong angle for one frame.
    let mut dets = frames(&rig, &board, intr, truth, 36, 10.0, 10);
    dets[11].turntable_angle_rad = Some(angle(11, 10.0) + 5f64.to_radians());
    let err = fit(&dets).unwrap_err().to_string();
    eprintln!("{err}");
    assert!(
        err.contains("`stop 11`") && err.contains("reported"),
        "{err}"
    );

    // Extrinsics from pairs at different stops (the board moved between the two images).
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(11);
    let pairs: Vec<ExtrinsicsPair> = (0..8)
        .map(|i| {
            let a = angle(i, 45.0);
            let b = if i == 3 { a + 0.2 } else { a };
            ExtrinsicsPair {
                label: format!("stop {i}"),
                still: noisy(
                    ideal_detections(
                        &rig.still,
                        &camera_from_board(&rig, &rig.still_from_base, b),
                        &board,
                    ),
                    &mut rng,
                ),
                rgbd: noisy(
                    ideal_detections(
                        &rig.rgbd,
                        &camera_from_board(&rig, &rig.rgbd_from_base, a),
                        &board,
                    ),
                    &mut rng,
                ),
            }
        })
        .collect();
    let err = estimate_extrinsics(
        &rig.still,
        &rig.rgbd,
        &board,
        &pairs,
        &ExtrinsicsConfig::default(),
    )
    .unwrap_err()
    .to_string();
    eprintln!("{err}");
    assert!(
        err.contains("[stop 3]") && err.contains("differs from the joint estimate"),
        "{err}"
    );
}

#[test]
fn without_reported_angles_the_first_frame_is_angle_zero() {
    let rig = rig();
    let board = ring_board(1.0);
    let config = AxisCheckConfig::default();
    let start = 25f64.to_radians();
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(13);
    let dets: Vec<FrameDetections> = (0..36)
        .map(|i| {
            let a = start + angle(i, 10.0);
            let pose = camera_from_board(&rig, &rig.rgbd_from_base, a);
            FrameDetections {
                label: format!("stop {i:02}"),
                detections: noisy(ideal_detections(&rig.rgbd, &pose, &board), &mut rng),
                turntable_angle_rad: None,
            }
        })
        .collect();
    let poses = frames_from_detections(&rig.rgbd, &board, &dets, &config).unwrap();
    let fit = fit_axis(&poses, &config).unwrap();
    assert!(fit.angle_errors_rad.is_none());
    // Recovered angles are relative to the first frame and increase counter-clockwise.
    for (i, a) in fit.angles_rad.iter().enumerate() {
        let e = (a - angle(i, 10.0)).abs().to_degrees();
        assert!(e < 0.2, "frame {i}: {} vs {}", a.to_degrees(), i * 10);
    }
    // The base frame is the true one turned by the first frame's angle.
    let expected = rig.rgbd_from_base * Isometry3::rotation(Vector3::z() * start);
    let (centre_mm, axis_deg) = centre_and_axis_errors(&fit.camera_from_base, &expected);
    let rot_deg =
        rotation_angle_between(&fit.camera_from_base.rotation, &expected.rotation).to_degrees();
    assert!(
        centre_mm < 1.0 && axis_deg < 0.2 && rot_deg < 0.3,
        "{centre_mm} mm {axis_deg}° {rot_deg}°"
    );
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(12))]
    /// Exact corners, any board placement and camera: the axis and centre come out exact.
    #[test]
    fn clean_corners_give_the_exact_axis(tilt_deg in 0.0f64..4.0, tilt_dir in 0.0f64..std::f64::consts::TAU,
                                          ox in -0.02f64..0.02, oy in -0.02f64..0.02,
                                          az in 0.0f64..std::f64::consts::TAU, el_deg in 30.0f64..70.0,
                                          dist in 0.5f64..0.9) {
        let tilt = UnitQuaternion::from_scaled_axis(
            Vector3::new(tilt_dir.cos(), tilt_dir.sin(), 0.0) * tilt_deg.to_radians(),
        );
        let n = tilt * Vector3::z();
        let x = (Vector3::x() - n * n.x).normalize();
        let board_from_turntable = Isometry3::from_parts(
            Translation3::new(ox, oy, 0.0),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
                Matrix3::from_columns(&[x, n.cross(&x), n]),
            )),
        );
        let mut rig = rig();
        rig.turntable_from_board = board_from_turntable.inverse();
        let el = el_deg.to_radians();
        let eye = Point3::new(dist * el.cos() * az.cos(), dist * el.cos() * az.sin(), dist * el.sin());
        let truth = look_at(&eye, &Point3::origin(), &Vector3::z());
        let board = ring_board(1.0);
        let dets: Vec<FrameDetections> = (0..12)
            .map(|i| FrameDetections {
                label: format!("stop {i:02}"),
                detections: ideal_detections(&rig.rgbd, &camera_from_board(&rig, &truth, angle(i, 30.0)), &board),
                turntable_angle_rad: Some(angle(i, 30.0)),
            })
            .collect();
        let config = AxisCheckConfig::default();
        let poses = frames_from_detections(&rig.rgbd, &board, &dets, &config).unwrap();
        let fit = fit_axis(&poses, &config).unwrap();
        let (centre_mm, axis_deg) = centre_and_axis_errors(&fit.camera_from_base, &truth);
        proptest::prop_assert!(centre_mm < 1e-3 && axis_deg < 1e-4, "{} mm {}°", centre_mm, axis_deg);
        let gs = (Vector3::from(fit.grid_search.centre_camera_m) - truth.translation.vector).norm();
        proptest::prop_assert!(gs < 1e-5, "grid search {} m", gs);
        let rot = rotation_angle_between(&fit.camera_from_base.rotation, &truth.rotation);
        proptest::prop_assert!(rot < 1e-6, "rotation {}", rot);
    }
}

/// Guards of the synthetic full turn (36 stops, 0.3 px corner noise), near what it achieves
/// on every noise seed below (the worst seen is printed): centre of either camera, axis of
/// either camera, `still_from_rgbd`.
const SEED_CENTRE_MM: f64 = 0.2;
const SEED_AXIS_DEG: f64 = 0.02;
const SEED_EXTRINSICS_MM: f64 = 0.3;
const SEED_EXTRINSICS_DEG: f64 = 0.03;

#[test]
fn full_turns_on_several_noise_seeds_meet_tight_guards() {
    let rig = rig();
    let board = ring_board(1.0);
    let true_extr = rig.still_from_base * rig.rgbd_from_base.inverse();
    let mut worst = [0.0f64; 4];
    let mut table = String::new();
    for seed in 0..6u64 {
        let rgbd_frames = frames(
            &rig,
            &board,
            &rig.rgbd,
            &rig.rgbd_from_base,
            36,
            10.0,
            100 + 2 * seed,
        );
        let still_frames = frames(
            &rig,
            &board,
            &rig.still,
            &rig.still_from_base,
            36,
            10.0,
            101 + 2 * seed,
        );
        let run = calibrate(
            &board,
            &rig.rgbd,
            &rgbd_frames,
            Some((&rig.still, &still_frames)),
            &AxisCheckConfig::default(),
            &ExtrinsicsConfig::default(),
        )
        .unwrap();
        let gt = ground_truth_errors(
            &run.calibration,
            &rig.rgbd_from_base,
            Some(&rig.still_from_base),
            Some(&true_extr),
        )
        .unwrap();
        let row = [
            gt.centre_mm,
            gt.axis_deg,
            gt.extrinsics_mm.unwrap(),
            gt.extrinsics_deg.unwrap(),
        ];
        for (w, v) in worst.iter_mut().zip(row) {
            *w = w.max(v);
        }
        table += &format!(
            "seed {seed}: centre {:.4} mm (rgbd {:.4}, still {:.4}), axis {:.5}° (rgbd {:.5}, \
             still {:.5}), extrinsics {:.4} mm {:.5}°\n",
            row[0],
            gt.rgbd.centre_mm,
            gt.still.unwrap().centre_mm,
            row[1],
            gt.rgbd.axis_deg,
            gt.still.unwrap().axis_deg,
            row[2],
            row[3]
        );
    }
    eprintln!(
        "{table}worst: centre {:.4} mm, axis {:.5}°, extrinsics {:.4} mm {:.5}°",
        worst[0], worst[1], worst[2], worst[3]
    );
    assert!(worst[0] <= SEED_CENTRE_MM, "centre\n{table}");
    assert!(worst[1] <= SEED_AXIS_DEG, "axis\n{table}");
    assert!(worst[2] <= SEED_EXTRINSICS_MM, "extrinsics mm\n{table}");
    assert!(worst[3] <= SEED_EXTRINSICS_DEG, "extrinsics deg\n{table}");
}

/// The yardstick itself: a calibration set to the truth measures zero, and the same moved by a
/// known offset (base origin, axis tilt, extrinsics) measures exactly that offset; a solved
/// calibration moved by 5 mm measures 5 mm give or take its own error.
#[test]
fn ground_truth_errors_report_a_known_offset() {
    let rig = rig();
    let board = ring_board(1.0);
    let true_extr = rig.still_from_base * rig.rgbd_from_base.inverse();
    let rgbd_frames = frames(&rig, &board, &rig.rgbd, &rig.rgbd_from_base, 36, 10.0, 1);
    let still_frames = frames(&rig, &board, &rig.still, &rig.still_from_base, 36, 10.0, 2);
    let run = calibrate(
        &board,
        &rig.rgbd,
        &rgbd_frames,
        Some((&rig.still, &still_frames)),
        &AxisCheckConfig::default(),
        &ExtrinsicsConfig::default(),
    )
    .unwrap();
    let errors = |c: &Calibration| {
        ground_truth_errors(
            c,
            &rig.rgbd_from_base,
            Some(&rig.still_from_base),
            Some(&true_extr),
        )
        .unwrap()
    };
    let set = |c: &mut Calibration, rgbd: &Pose, still: &Pose, extr: &Pose| {
        c.rgbd.camera_from_base = rgbd.into();
        c.still.as_mut().unwrap().camera_from_base = still.into();
        c.still_from_rgbd.as_mut().unwrap().pose = extr.into();
    };

    let mut exact = run.calibration.clone();
    set(
        &mut exact,
        &rig.rgbd_from_base,
        &rig.still_from_base,
        &true_extr,
    );
    let e = errors(&exact);
    assert!(e.centre_mm < 1e-9 && e.axis_deg < 1e-6, "{e:?}");
    assert!(
        e.extrinsics_mm.unwrap() < 1e-9 && e.extrinsics_deg.unwrap() < 1e-6,
        "{e:?}"
    );

    // The base origin 3 mm off (in the base's own frame, so every camera sees 3 mm) and its
    // axis tilted 0.5° for the SR300; 1.5 mm and 0.25° for the still camera; the extrinsics
    // 2 mm and 0.1° off.
    let shift = |mm: f64, dir: Vector3<f64>, deg: f64, about: Vector3<f64>| -> Pose {
        Isometry3::from_parts(
            Translation3::from(dir.normalize() * mm * 1e-3),
            UnitQuaternion::from_scaled_axis(about.normalize() * deg.to_radians()),
        )
    };
    let rgbd_off = rig.rgbd_from_base * shift(3.0, Vector3::new(1.0, 2.0, -0.5), 0.5, Vector3::x());
    let still_off =
        rig.still_from_base * shift(1.5, Vector3::new(-1.0, 0.3, 0.2), 0.25, Vector3::y());
    // The metric compares `still_from_rgbd`'s translations and rotations: 2 mm added to the
    // translation, 0.1° composed onto the rotation.
    let extr_off = shift(2.0, Vector3::new(0.2, -0.4, 1.0), 0.0, Vector3::z())
        * true_extr
        * shift(0.0, Vector3::x(), 0.1, Vector3::new(1.0, 1.0, 0.0));
    set(&mut exact, &rgbd_off, &still_off, &extr_off);
    let e = errors(&exact);
    let close = |a: f64, b: f64| (a - b).abs() < 1e-6;
    assert!(
        close(e.rgbd.centre_mm, 3.0) && close(e.rgbd.axis_deg, 0.5),
        "{e:?}"
    );
    let s = e.still.unwrap();
    assert!(close(s.centre_mm, 1.5) && close(s.axis_deg, 0.25), "{e:?}");
    assert!(
        close(e.centre_mm, 3.0) && close(e.axis_deg, 0.5),
        "worse camera: {e:?}"
    );
    assert!(close(e.extrinsics_mm.unwrap(), 2.0), "{e:?}");
    assert!(close(e.extrinsics_deg.unwrap(), 0.1), "{e:?}");

    // The solved calibration, its SR300 base origin moved 5 mm along base x.
    let solved = errors(&run.calibration);
    let mut moved = run.calibration.clone();
    let p = run.rgbd_fit.camera_from_base * shift(5.0, Vector3::x(), 0.0, Vector3::z());
    moved.rgbd.camera_from_base = (&p).into();
    let m = errors(&moved);
    assert!(
        (m.rgbd.centre_mm - 5.0).abs() <= solved.rgbd.centre_mm + 1e-9,
        "{solved:?} → {m:?}"
    );
    assert!(m.rgbd.centre_mm > 4.5, "{m:?}");
    assert!((m.rgbd.axis_deg - solved.rgbd.axis_deg).abs() < 1e-9);
    assert_eq!(m.still, solved.still);
}
