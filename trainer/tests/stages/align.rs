//! Alignment of simulated capture sequences against the simulator's ground truth: small
//! captures made through the library (with the rig's calibration turn, made once, or a turn
//! of their own), masked by background
//! subtraction exactly as `kreisel train model` does it (`mask_capture`, `write_capture_masks`
//! into the model folder, read back through [`MaskDir`]), errors measured against
//! `truth.json`. The simulator's exact masks are never an input here. Targets: ≤ 1° and ≤ 2 mm
//! for every procedural object, symmetric ones up to their declared symmetry; failures
//! reported as failed with their residual.

use crate::common;

use kreisel_capture::calibration::format::Calibration;
use kreisel_hal::capture::CaptureFolder;
use kreisel_hal::geometry::{Pose, PoseRecord};
use kreisel_sim::objects::{load_object, procedural_names};
use kreisel_trainer::align::*;
use kreisel_trainer::mask::{mask_capture, write_capture_masks, MaskSettings, MASKS_DIR};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use std::path::Path;
use std::time::Instant;

use common::simulated_capture as capture;

/// Stops per sequence of the captures here.
const STOPS: u32 = 8;

struct Measured {
    aligned: AlignedCapture,
    errors: Vec<TruthError>,
}

/// The masks of a capture by background subtraction, as `kreisel train model` makes them:
/// [`mask_capture`] with the default settings, written with [`write_capture_masks`] into
/// `out` (a model folder), read back by the alignment through [`MaskDir`].
fn subtracted_masks(folder: &CaptureFolder, out: &Path) -> (MaskDir, f64) {
    let calibration = Calibration::load(&folder.root.join("calibration").join("calibration.json"))
        .expect("calibration");
    let t = Instant::now();
    let masks = mask_capture(folder, &calibration, &MaskSettings::default()).expect("masks");
    write_capture_masks(out, &masks).expect("write masks");
    let dir = MaskDir {
        root: out.join(MASKS_DIR),
    };
    (dir, t.elapsed().as_secs_f64())
}

fn align_object(object: &str, sequences: u32, stops: u32, seed: u64) -> Measured {
    let dir = tempfile::tempdir().expect("tempdir");
    let t = Instant::now();
    common::simulated_capture_calibrated(object, sequences, stops, seed, dir.path());
    let capture_s = t.elapsed().as_secs_f64();
    let folder = CaptureFolder::open(dir.path()).expect("open");
    let model = tempfile::tempdir().expect("tempdir");
    let (masks, masks_s) = subtracted_masks(&folder, model.path());
    eprintln!("{object}: masks {masks_s:.1} s");
    align_and_measure(object, capture_s, &folder, &masks, None)
}

fn align_and_measure(
    object: &str,
    capture_s: f64,
    folder: &CaptureFolder,
    masks: &dyn MaskSource,
    overrides: Option<&Path>,
) -> Measured {
    let t = Instant::now();
    let aligned =
        align_capture(&folder.root, masks, overrides, &AlignConfig::default()).expect("align");
    let align_s = t.elapsed().as_secs_f64();
    let symmetry = load_object(object).expect("object").symmetry;
    let errors = truth_errors(folder, &aligned.report.sequences, &symmetry).expect("truth");
    let mut log = format!("{object}: capture {capture_s:.1} s, align {align_s:.1} s\n");
    for a in &aligned.report.sequences {
        log += &format!(
            "  seq {} {:?} rms {:?} mm overlap {:.2} points {} time {:.2} s {:?}\n",
            a.sequence, a.status, a.residual_rms_mm, a.overlap, a.points, a.time_s, a.reason
        );
    }
    for e in &errors {
        log += &format!(
            "  seq {}: rotation {:.3} deg translation {:.3} mm axis {:?}\n",
            e.sequence, e.rotation_error_deg, e.translation_error_mm, e.axis_error_deg
        );
    }
    eprint!("{log}");
    Measured { aligned, errors }
}

/// Sequences captured of `object`: the box three times (geometrically it has four equally
/// good fits per pair, only its print tells them apart), every other object twice.
fn sequences_of(object: &str) -> u32 {
    if object == "epsom_salts" {
        3
    } else {
        2
    }
}

/// What is wrong with the alignment of `object` (empty: within every target). The rotation
/// error is the minimum over the object's declared symmetry ([`alignment_error`]), the axis
/// error (objects with a symmetry axis) compares the axes as the symmetry says.
fn misses(sequences: u32, m: &Measured) -> Vec<String> {
    let mut v = Vec::new();
    if m.aligned.report.sequences.len() != sequences as usize {
        v.push(format!(
            "{} sequences aligned, {sequences} captured",
            m.aligned.report.sequences.len()
        ));
    }
    if m.errors.len() != sequences as usize - 1 {
        v.push(format!("{} truth errors", m.errors.len()));
    }
    for a in m.aligned.report.sequences.iter().skip(1) {
        if a.status != AlignmentStatus::Aligned {
            v.push(format!("seq {}: {:?} {:?}", a.sequence, a.status, a.reason));
        }
        match a.residual_rms_mm {
            Some(rms) if rms < 1.0 => {}
            r => v.push(format!("seq {}: residual {r:?} mm", a.sequence)),
        }
        if a.overlap <= 0.6 {
            v.push(format!("seq {}: overlap {:.3}", a.sequence, a.overlap));
        }
    }
    for e in &m.errors {
        if e.rotation_error_deg > 1.0 || e.translation_error_mm > 2.0 {
            v.push(format!(
                "seq {}: rotation {:.3}° translation {:.3} mm",
                e.sequence, e.rotation_error_deg, e.translation_error_mm
            ));
        }
        if let Some(axis) = e.axis_error_deg {
            if axis > 1.0 {
                v.push(format!("seq {}: axis {axis:.3}°", e.sequence));
            }
        }
    }
    if m.aligned.model.len() <= m.aligned.sequence_clouds[0].len() {
        v.push("the model has no more points than sequence 0".into());
    }
    v
}

/// Every procedural object, captured, masked by background subtraction and aligned: within
/// 1° and 2 mm of the truth (up to its symmetry), each sequence reported aligned.
#[test]
fn every_procedural_object_is_aligned_on_subtracted_masks() {
    let t = Instant::now();
    let rows: Vec<(&str, Vec<TruthError>, Vec<String>)> = procedural_names()
        .par_iter()
        .map(|&object| {
            let sequences = sequences_of(object);
            let m = align_object(object, sequences, STOPS, 5);
            let misses = misses(sequences, &m);
            (object, m.errors, misses)
        })
        .collect();
    let mut table = String::new();
    let (mut worst_deg, mut worst_mm) = (0.0f64, 0.0f64);
    for (object, errors, _) in &rows {
        for e in errors {
            worst_deg = worst_deg.max(e.rotation_error_deg);
            worst_mm = worst_mm.max(e.translation_error_mm);
            table += &format!(
                "{object:>13} seq {}: rotation {:.3}° translation {:.3} mm axis {:?}\n",
                e.sequence, e.rotation_error_deg, e.translation_error_mm, e.axis_error_deg
            );
        }
    }
    println!(
        "{table}worst: rotation {worst_deg:.3}° translation {worst_mm:.3} mm ({} objects, {:.1} s)",
        rows.len(),
        t.elapsed().as_secs_f64()
    );
    assert_eq!(rows.len(), procedural_names().len());
    let failed: Vec<String> = rows
        .iter()
        .filter(|(_, _, m)| !m.is_empty())
        .map(|(o, _, m)| format!("{o}: {}", m.join("; ")))
        .collect();
    assert!(failed.is_empty(), "{}\n{table}", failed.join("\n"));
}

/// Masks of sequence `bogus` replaced: empty (nothing found), or with `swapped` the mask of
/// the stop half a turn away (a wrong segmentation: parts of the object and of the platter,
/// inconsistent from view to view).
struct Sabotaged {
    inner: MaskDir,
    bogus: u32,
    swapped: bool,
    stops: u32,
}

impl MaskSource for Sabotaged {
    fn mask(&self, sequence: u32, stop: u32) -> kreisel_trainer::error::Result<image::GrayImage> {
        let m = self.inner.mask(sequence, stop)?;
        if sequence != self.bogus {
            return Ok(m);
        }
        if !self.swapped {
            return Ok(image::GrayImage::new(m.width(), m.height()));
        }
        self.inner
            .mask(sequence, (stop + self.stops / 2) % self.stops)
    }
}

/// One drill_1 capture, three sequences: the aligned result within the targets, its PLY model,
/// an operator override that wins, and sabotaged sequences reported as failed.
#[test]
fn drill_1_end_to_end_model_overrides_and_failures() {
    let dir = tempfile::tempdir().expect("tempdir");
    let t = Instant::now();
    capture("drill_1", 3, STOPS, 7, dir.path());
    let capture_s = t.elapsed().as_secs_f64();
    let folder = CaptureFolder::open(dir.path()).expect("open");
    let model = tempfile::tempdir().expect("tempdir");
    let (masks, _) = subtracted_masks(&folder, model.path());
    let m = align_and_measure("drill_1", capture_s, &folder, &masks, None);
    for e in &m.errors {
        assert!(e.rotation_error_deg <= 1.0, "{e:?}");
        assert!(e.translation_error_mm <= 2.0, "{e:?}");
    }
    assert_eq!(
        m.aligned.report.sequences[0].status,
        AlignmentStatus::Reference
    );
    assert_eq!(m.aligned.report.model_points, m.aligned.model.len());

    // The model and the report, written atomically; the model reads back as a PLY, the
    // report as the same alignment (wall times are not written: same capture, same bytes).
    m.aligned.save(dir.path()).expect("save");
    let back = read_ply(&dir.path().join("model.ply")).expect("read ply");
    assert_eq!(back.len(), m.aligned.model.len());
    assert!(back.has_normals());
    assert_eq!(back.colours_rgb, m.aligned.model.colours_rgb);
    let reread: AlignmentReport =
        kreisel_hal::fsutil::read_json(&dir.path().join("alignment.json")).expect("reread");
    let mut expected = m.aligned.report.clone();
    for s in &mut expected.sequences {
        s.time_s = 0.0;
    }
    assert_eq!(reread, expected);
    // The model is in the object frame: the base frame at the first stop of sequence 0
    // (reported angle 0 here). Moved by the true placement of sequence 0 (in the calibrated
    // frame) into the object's own frame, the model fills the object's bounding box.
    assert_eq!(
        m.aligned.report.object_from_seq0,
        PoseRecord::from(&Pose::identity())
    );
    let calibration = kreisel_capture::calibration::Calibration::load(
        &dir.path().join("calibration").join("calibration.json"),
    )
    .expect("calibration");
    let y = calibration.rgbd.camera_from_base().expect("pose").inverse()
        * folder
            .rig_truth()
            .expect("rig")
            .expect("rig truth")
            .rgbd_from_base
            .to_pose("rig")
            .expect("pose");
    let t0 = folder
        .truth(0, 0)
        .expect("truth")
        .and_then(|t| t.turntable_from_object)
        .expect("placement")
        .to_pose("truth")
        .expect("pose");
    let size = load_object("drill_1").expect("object").size_m;
    let object_from_model = (y * t0).inverse();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &m.aligned.model.points_m {
        let q = object_from_model * p;
        for k in 0..3 {
            assert!(q[k].abs() <= size[k] / 2.0 + 0.004, "{q} outside {size:?}");
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    for k in 0..3 {
        // Every face seen by some sequence: the model spans (nearly) the whole box.
        assert!(
            hi[k] - lo[k] > size[k] - 0.01,
            "axis {k}: {lo:?} {hi:?} vs {size:?}"
        );
    }

    // An operator override wins and is measured: sequence 2 given 10° off about z.
    let auto = m.aligned.report.sequences[2].pose().expect("pose");
    let off: Pose = Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 10f64.to_radians()),
    ) * auto;
    let mut overrides = Overrides::default();
    overrides.seq0_from_seq.insert(2, PoseRecord::from(&off));
    // Sequence 1 kept as found (given too, so that it is not searched again).
    overrides
        .seq0_from_seq
        .insert(1, m.aligned.report.sequences[1].seq0_from_seq);
    let ofile = dir.path().join("overrides.json");
    kreisel_hal::fsutil::write_json_atomic(&ofile, &overrides).expect("overrides");
    let o = align_and_measure("drill_1", 0.0, &folder, &masks, Some(&ofile));
    let s2 = &o.aligned.report.sequences[2];
    assert_eq!(s2.status, AlignmentStatus::Override);
    assert_eq!(s2.seq0_from_seq, PoseRecord::from(&off));
    assert!(s2.overlap < m.aligned.report.sequences[2].overlap);
    assert!(
        (o.errors[1].rotation_error_deg - 10.0).abs() < 1.0,
        "{:?}",
        o.errors[1]
    );
    let (a1, b1) = (
        &o.aligned.report.sequences[1],
        &m.aligned.report.sequences[1],
    );
    assert_eq!(a1.status, AlignmentStatus::Override);
    assert_eq!(a1.seq0_from_seq, b1.seq0_from_seq);
    let (ra, rb) = (
        a1.residual_rms_mm.unwrap_or(9.0),
        b1.residual_rms_mm.unwrap_or(0.0),
    );
    assert!((ra - rb).abs() < 1e-6, "{ra} {rb}");
    // An override for a sequence the capture lacks is an error naming it.
    overrides.seq0_from_seq.insert(9, PoseRecord::from(&off));
    kreisel_hal::fsutil::write_json_atomic(&ofile, &overrides).expect("overrides");
    let err = align_capture(dir.path(), &masks, Some(&ofile), &AlignConfig::default())
        .expect_err("sequence 9 does not exist");
    let err = kreisel_trainer::error::chain(&err);
    assert!(err.contains("seq0_from_seq.9"), "{err}");

    // The failure cases keep sequence 2 as found (given as an override, so it is not
    // searched again).
    let mut keep2 = Overrides::default();
    keep2
        .seq0_from_seq
        .insert(2, m.aligned.report.sequences[2].seq0_from_seq);
    kreisel_hal::fsutil::write_json_atomic(&ofile, &keep2).expect("overrides");

    // Sequence 1 with empty masks: failed, with the reason, and left out of the model.
    let empty = Sabotaged {
        inner: masks.clone(),
        bogus: 1,
        swapped: false,
        stops: STOPS,
    };
    let f = align_and_measure("drill_1", 0.0, &folder, &empty, Some(&ofile));
    let s1 = &f.aligned.report.sequences[1];
    assert_eq!(s1.status, AlignmentStatus::Failed);
    assert_eq!(s1.points, 0);
    assert!(
        s1.reason.as_deref().unwrap_or("").contains("points"),
        "{s1:?}"
    );
    assert_eq!(
        f.aligned.report.sequences[2].status,
        AlignmentStatus::Override
    );
    assert!(f.aligned.report.sequences[2].residual_rms_mm.unwrap_or(9.0) < 1.0);

    // Sequence 1 with a wrong segmentation (a bogus sequence): failed with its residual and
    // overlap, never reported as good, and left out of the model.
    let swapped = Sabotaged {
        inner: masks.clone(),
        bogus: 1,
        swapped: true,
        stops: STOPS,
    };
    let b = align_and_measure("drill_1", 0.0, &folder, &swapped, Some(&ofile));
    let s1 = &b.aligned.report.sequences[1];
    assert_eq!(s1.status, AlignmentStatus::Failed, "{s1:?}");
    assert!(s1.points > 500, "{s1:?}");
    assert!(s1.residual_rms_mm.is_some(), "{s1:?}");
    assert!(s1.reason.as_deref().unwrap_or("").contains("mm"), "{s1:?}");
    let limits = AlignConfig::default();
    assert!(
        s1.overlap < limits.min_overlap
            || s1.residual_rms_mm.unwrap_or(f64::INFINITY) > limits.max_residual_rms_mm,
        "{s1:?}"
    );
    assert_eq!(b.aligned.model.len(), f.aligned.model.len());
}
