//! Alignment of simulated capture sequences against the simulator's ground truth.

use kreisel_hal::calibration::rotation::RotationConfig;
use kreisel_hal::capture::{run_capture, CalibrationSource, CaptureConfig, CaptureFolder};
use kreisel_hal::sim::apriltag::BoardLayout;
use kreisel_hal::sim::objects::load_object;
use kreisel_hal::sim::rig::{SimRig, SimRigConfig};
use kreisel_trainer::align::*;
use std::path::Path;
use std::time::Instant;

/// A simulated capture of `object` (calibration turn first) into `dir`.
fn capture(object: &str, sequences: u32, stops: u32, seed: u64, dir: &Path) {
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
        calibration: CalibrationSource::Turn {
            board: BoardLayout::default(),
            rotation: RotationConfig {
                stops: 12,
                ..RotationConfig::default()
            },
        },
        ..CaptureConfig::default()
    };
    run_capture(&mut r, &mut op, &config, dir, &mut |_| {}).expect("capture");
}

struct Measured {
    aligned: AlignedCapture,
    errors: Vec<TruthError>,
}

fn align_object(object: &str, sequences: u32, stops: u32, seed: u64) -> Measured {
    let dir = tempfile::tempdir().expect("tempdir");
    let t = Instant::now();
    capture(object, sequences, stops, seed, dir.path());
    let capture_s = t.elapsed().as_secs_f64();
    let folder = CaptureFolder::open(dir.path()).expect("open");
    let masks = MaskDir::ground_truth(&folder);
    let t = Instant::now();
    let aligned = align_capture(dir.path(), &masks, None, &AlignConfig::default()).expect("align");
    let align_s = t.elapsed().as_secs_f64();
    let symmetry = load_object(object).expect("object").symmetry;
    let errors = truth_errors(&folder, &aligned.report.sequences, &symmetry).expect("truth");
    eprintln!("{object}: capture {capture_s:.1} s, align {align_s:.1} s");
    for a in &aligned.report.sequences {
        eprintln!(
            "  seq {} {:?} rms {:?} mm overlap {:.2} points {} time {:.2} s {:?}",
            a.sequence, a.status, a.residual_rms_mm, a.overlap, a.points, a.time_s, a.reason
        );
    }
    for e in &errors {
        eprintln!(
            "  seq {}: rotation {:.3} deg translation {:.3} mm axis {:?}",
            e.sequence, e.rotation_error_deg, e.translation_error_mm, e.axis_error_deg
        );
    }
    Measured { aligned, errors }
}

#[test]
fn dev_probe() {
    for o in std::env::var("OBJS").unwrap_or("epsom_salts".into()).split(",") {
        let m = align_object(o, 3, 8, 5);
        let _ = m.aligned;
        let _ = m.errors;
    }
}

#[test]
fn dev_bbox() {
    let dir = tempfile::tempdir().expect("tempdir");
    capture("drill_1", 2, 10, 3, dir.path());
    let folder = CaptureFolder::open(dir.path()).expect("open");
    let masks = MaskDir::ground_truth(&folder);
    let aligned = align_capture(dir.path(), &masks, None, &AlignConfig::default()).expect("align");
    let obj = load_object("drill_1").unwrap();
    eprintln!("size {:?}", obj.size_m);
    for s in 0..2u32 {
        let t = folder.truth(s, 0).unwrap().unwrap();
        eprintln!("truth seq {s}: {:?} angle {}", t.turntable_from_object, t.turntable_angle_deg);
        let ts = t.turntable_from_object.unwrap().to_pose("x").unwrap();
        let c = aligned.sequence_clouds[s as usize].transformed(&ts.inverse());
        let mut lo = [f64::MAX; 3];
        let mut hi = [f64::MIN; 3];
        for p in &c.points_m {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        eprintln!("  bbox {lo:?} {hi:?}");
    }
    eprintln!("{:?}", aligned.report.sequences[1].seq0_from_seq);
}

#[test]
fn dev_dump() {
    let dir = Path::new("/tmp/align_dump");
    let _ = std::fs::remove_dir_all(dir);
    capture("drill_1", 2, 8, 3, dir);
}

#[test]
fn dev_icp() {
    let dir = Path::new("/tmp/align_dump");
    let folder = CaptureFolder::open(dir).expect("open");
    let masks = MaskDir::ground_truth(&folder);
    let aligned = align_capture(dir, &masks, None, &AlignConfig::default()).expect("align");
    let sym = load_object("drill_1").unwrap().symmetry;
    let t0 = folder.truth(0, 0).unwrap().unwrap().turntable_from_object.unwrap().to_pose("a").unwrap();
    let t1 = folder.truth(1, 0).unwrap().unwrap().turntable_from_object.unwrap().to_pose("a").unwrap();
    let truth = t0 * t1.inverse();
    let src = &aligned.sequence_clouds[1];
    let tgt = IcpTarget::new(aligned.sequence_clouds[0].clone()).unwrap();
    let est = aligned.report.sequences[1].pose().unwrap();
    let d = est.rotation.inverse() * truth.rotation;
    eprintln!("err axis {:?} angle {}", d.axis(), d.angle().to_degrees());
    let qt = fit_quality(src, &tgt, &truth, &ScoreConfig::default());
    let qe = fit_quality(src, &tgt, &est, &ScoreConfig::default());
    eprintln!("truth q {qt:?}\nest q {qe:?}");
    for (name, cfg) in [
        ("default", IcpConfig::default()),
        ("nohuber", IcpConfig { huber_m: 1.0, ..IcpConfig::default() }),
        ("gate3", IcpConfig { final_correspondence_m: 0.003, ..IcpConfig::default() }),
        ("iter200", IcpConfig { max_iterations: 200, ..IcpConfig::default() }),
    ] {
        for (start_name, start) in [("est", est), ("truth", truth)] {
            let r = icp_point_to_plane(src, &tgt, &start, &cfg).unwrap();
            let e = alignment_error(1, &r.target_from_source, &t0, &t1, &sym);
            let q = fit_quality(src, &tgt, &r.target_from_source, &ScoreConfig::default());
            eprintln!("{name} from {start_name}: it {} conv {} rot {:.3} tr {:.3} rms {:.3} score {:.4}", r.iterations, r.converged, e.rotation_error_deg, e.translation_error_mm, q.residual_rms_m*1e3, q.score);
        }
    }
}

#[test]
fn dev_truth() {
    let dir = Path::new("/tmp/align_dump");
    let folder = CaptureFolder::open(dir).expect("open");
    let rig = folder.rig_truth().unwrap().unwrap();
    let cfb = rig.rgbd_from_base.to_pose("a").unwrap();
    for s in 0..2 {
        for m in [0, 3] {
            let t = folder.truth(s, m).unwrap().unwrap();
            let f = folder.frame(s, m).unwrap().unwrap();
            let tto = t.turntable_from_object.unwrap().to_pose("a").unwrap();
            let rfo = t.rgbd_from_object.unwrap().to_pose("a").unwrap();
            let pred = cfb * kreisel_hal::sim::rig::base_from_turntable(t.turntable_angle_deg.to_radians()) * tto;
            let d = pred.inverse() * rfo;
            eprintln!("s{s} m{m} true angle {} reported {} diff rot {:.4} deg tr {:.4} mm", t.turntable_angle_deg, f.record.turntable_angle_deg, d.rotation.angle().to_degrees(), d.translation.vector.norm()*1e3);
        }
    }
}

#[test]
fn dev_mesh() {
    use nalgebra::Point3;
    let dir = Path::new("/tmp/align_dump");
    let folder = CaptureFolder::open(dir).expect("open");
    let masks = MaskDir::ground_truth(&folder);
    let aligned = align_capture(dir, &masks, None, &AlignConfig::default()).expect("align");
    let obj = load_object("drill_1").unwrap();
    let mut samples = Vec::new();
    for t in &obj.mesh.triangles {
        let v: Vec<Point3<f64>> = t.iter().map(|&i| { let p = obj.mesh.positions[i as usize]; Point3::new(p[0] as f64, p[1] as f64, p[2] as f64) }).collect();
        let n = 30;
        for a in 0..=n { for b in 0..=(n - a) {
            let (fa, fb) = (a as f64 / n as f64, b as f64 / n as f64);
            samples.push(v[0] + (v[1] - v[0]) * fa + (v[2] - v[0]) * fb);
        }}
    }
    let mesh_cloud = PointCloud { normals: estimate_normals(&samples, 8, None), colours_rgb: vec![[0;3]; samples.len()], points_m: samples };
    let tgt = IcpTarget::new(mesh_cloud).unwrap();
    for s in 0..2u32 {
        let t = folder.truth(s, 0).unwrap().unwrap().turntable_from_object.unwrap().to_pose("a").unwrap();
        let src = aligned.sequence_clouds[s as usize].clone();
        let q = fit_quality(&src, &tgt, &t.inverse(), &ScoreConfig { max_normal_angle_rad: 3.2, ..ScoreConfig::default() });
        let r = icp_point_to_plane(&src, &tgt, &t.inverse(), &IcpConfig { max_normal_angle_rad: 3.2, ..IcpConfig::default() }).unwrap();
        let d = t.inverse().inverse() * r.target_from_source;
        let q2 = fit_quality(&src, &tgt, &r.target_from_source, &ScoreConfig { max_normal_angle_rad: 3.2, ..ScoreConfig::default() });
        eprintln!("seq {s}: vs mesh at truth rms {:.3} overlap {:.3}; icp moves {:.3} deg {:.3} mm -> rms {:.3} overlap {:.3}", q.residual_rms_m*1e3, q.overlap, d.rotation.angle().to_degrees(), d.translation.vector.norm()*1e3, q2.residual_rms_m*1e3, q2.overlap);
    }
}

#[test]
fn dev_epsom() {
    let dir = Path::new("/tmp/align_epsom");
    if !dir.join("capture.json").exists() {
        let _ = std::fs::remove_dir_all(dir);
        capture("epsom_salts", 3, 8, 5, dir);
    }
    let folder = CaptureFolder::open(dir).expect("open");
    let masks = MaskDir::ground_truth(&folder);
    let aligned = align_capture(dir, &masks, None, &AlignConfig::default()).expect("align");
    let sym = load_object("epsom_salts").unwrap().symmetry;
    let errs = truth_errors(&folder, &aligned.report.sequences, &sym).unwrap();
    let tgt = IcpTarget::new(aligned.sequence_clouds[0].clone()).unwrap();
    eprintln!("{errs:?}");
    for seq in [2usize] {
    let src = &aligned.sequence_clouds[seq];
    let est = aligned.report.sequences[seq].pose().unwrap();
    for c in kreisel_trainer::align::icp::principal_axis_candidates(src, tgt.cloud()) {
        let r = icp_point_to_plane(src, &tgt, &c, &IcpConfig::default()).unwrap();
        let q = fit_quality(src, &tgt, &r.target_from_source, &ScoreConfig::default());
        let d = est.inverse() * r.target_from_source;
        if q.overlap > 0.5 {
            eprintln!("cand: vs est {:.1} deg  rms {:.3} colour {:.3} overlap {:.3} g {:.3} c {:.3} score {:.4}", d.rotation.angle().to_degrees(), q.residual_rms_m * 1e3, q.colour_rms, q.overlap, q.geometric_cost, q.colour_cost, q.score);
        }
    }
    }
}
