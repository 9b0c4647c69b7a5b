//! Masks of simulated captures against the simulator's exact masks, with the automatic
//! thresholds: every procedural object, both cameras. The ground truth is read here only, to
//! measure.
//!
//! `KREISEL_MASK_CAPTURES=DIR` keeps the captures in `DIR` (and reuses them on the next run);
//! `KREISEL_MASK_STOPS=N` captures N stops per placement instead of 2.

use image::GrayImage;
use kreisel_capture::calibration::format::Calibration;
use kreisel_capture::calibration::rotation::RotationConfig;
use kreisel_capture::session::{run_capture, CalibrationSource, CaptureConfig};
use kreisel_hal::board::BoardLayout;
use kreisel_hal::capture::{stop_dir, CaptureFolder};
use kreisel_sim::objects::procedural_names;
use kreisel_sim::rig::{SimRig, SimRigConfig};
use kreisel_trainer::mask::morph::convex_hull_mask;
use kreisel_trainer::mask::settings::ThresholdChoice;
use kreisel_trainer::mask::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Captures `object` into `out` (unless a finished capture is there), calibrating first or
/// taking `calibration` when given.
fn capture(object: &str, out: &Path, stops: u32, calibration: Option<&Path>) {
    if out.join("capture.json").exists() {
        return;
    }
    let rig = SimRig::new(SimRigConfig {
        object: object.into(),
        seed: 11,
        ..SimRigConfig::default()
    })
    .unwrap();
    let mut r = rig.rig().unwrap();
    let mut op = rig.operator();
    let config = CaptureConfig {
        object: object.into(),
        sequences: 2,
        stops,
        seed: Some(11),
        calibration: match calibration {
            Some(p) => CalibrationSource::File(p.to_path_buf()),
            None => CalibrationSource::Turn {
                board: BoardLayout::default(),
                rotation: RotationConfig {
                    stops: 12,
                    ..RotationConfig::default()
                },
            },
        },
        ..CaptureConfig::default()
    };
    run_capture(&mut r, &mut op, &config, out, &mut |_| {}).unwrap();
}

fn truth_mask(root: &Path, sequence: u32, stop: u32, name: &str) -> GrayImage {
    let p = root
        .join("ground_truth")
        .join(stop_dir(sequence, stop))
        .join(name);
    image::open(&p).unwrap().to_luma8()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

struct Figures {
    rgbd: Vec<f64>,
    still: Vec<f64>,
    /// `(sequence, stop)` of each view, in the order of `rgbd` and `still`.
    views: Vec<(u32, u32)>,
}

/// Per-view floors, every view of every object: SR300 masks and DSLR still masks.
const MIN_VIEW_IOU_RGBD: f64 = 0.95;
const MIN_VIEW_IOU_STILL: f64 = 0.93;

/// The one known shortfall, kept visible rather than hidden in a lower floor for everyone:
/// epsom_salts's white faces match the white tag board so closely that the automatic still
/// threshold is ~7.5, and at stops away from the background's angle the board's shading (the
/// light does not turn with the platter) leaves a band of board right behind the box above it.
/// Those views get this floor; every other view of every object the full one.
const KNOWN_LOW_STILL: (&str, f64) = ("epsom_salts", 0.90);

fn captures_dir() -> (Option<tempfile::TempDir>, PathBuf) {
    match std::env::var_os("KREISEL_MASK_CAPTURES") {
        Some(d) => (None, PathBuf::from(d)),
        None => {
            let t = tempfile::tempdir().unwrap();
            let p = t.path().to_path_buf();
            (Some(t), p)
        }
    }
}

fn measure(root: &Path, settings: &MaskSettings) -> (Figures, CaptureMasks, f64) {
    let folder = CaptureFolder::open(root).unwrap();
    let calibration =
        Calibration::load(&root.join("calibration").join("calibration.json")).unwrap();
    let t = Instant::now();
    let masks = mask_capture(&folder, &calibration, settings).unwrap();
    let secs = t.elapsed().as_secs_f64();
    let mut f = Figures {
        rgbd: Vec::new(),
        still: Vec::new(),
        views: Vec::new(),
    };
    for s in &masks.stops {
        f.views.push((s.sequence, s.stop));
        f.rgbd.push(mask_iou(
            &s.rgbd,
            &truth_mask(root, s.sequence, s.stop, "mask.png"),
        ));
        f.still.push(mask_iou(
            &s.still,
            &truth_mask(root, s.sequence, s.stop, "still_mask.png"),
        ));
    }
    (f, masks, secs)
}

#[test]
fn automatic_masks_of_every_object_match_the_simulator() {
    let (_keep, dir) = captures_dir();
    let names = procedural_names();
    // Two placements × two stops each keeps the test quick; `KREISEL_MASK_STOPS=N` measures more.
    let stops = std::env::var("KREISEL_MASK_STOPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let dir = dir.join(format!("stops_{stops}"));
    let first = dir.join(names[0]);
    capture(names[0], &first, stops, None);
    let cal = first.join("calibration").join("calibration.json");
    let settings = MaskSettings::default();
    let mut medians = (Vec::new(), Vec::new());
    let mut report = String::new();
    let mut below = Vec::new();
    let (mut views, mut worst_r, mut worst_s) = (0, 1.0f64, 1.0f64);
    for name in names {
        let root = dir.join(name);
        capture(name, &root, stops, Some(&cal));
        let (mut f, masks, secs) = measure(&root, &settings);
        assert_eq!(masks.stops.len(), 2 * stops as usize);
        assert_eq!(f.views.len(), masks.stops.len());
        views += f.views.len();
        for (i, &(sq, st)) in f.views.iter().enumerate() {
            let (r, s) = (f.rgbd[i], f.still[i]);
            worst_r = worst_r.min(r);
            worst_s = worst_s.min(s);
            if r < MIN_VIEW_IOU_RGBD {
                below.push(format!("{name} seq {sq} stop {st}: SR300 IoU {r:.4}"));
            }
            let floor = if *name == KNOWN_LOW_STILL.0 {
                KNOWN_LOW_STILL.1
            } else {
                MIN_VIEW_IOU_STILL
            };
            if s < floor {
                below.push(format!("{name} seq {sq} stop {st}: still IoU {s:.4}"));
            }
        }
        let (rmin, smin) = (
            f.rgbd.iter().cloned().fold(1.0, f64::min),
            f.still.iter().cloned().fold(1.0, f64::min),
        );
        let (rmed, smed) = (median(&mut f.rgbd), median(&mut f.still));
        report += &format!(
            "{name:>13}: SR300 median {rmed:.4} min {rmin:.4} (t {:.1} {:?}) | still median {smed:.4} min {smin:.4} (t {:.1} {:?}) | {:.2} s\n",
            masks.record.rgbd_threshold.value,
            masks.record.rgbd_threshold.source,
            masks.record.still_threshold.value,
            masks.record.still_threshold.source,
            secs
        );
        medians.0.push(rmed);
        medians.1.push(smed);
        // The record says what was chosen, and round-trips through its file.
        write_capture_masks(&root, &masks).unwrap();
        let back = MaskRecord::load(&root.join("masks").join("settings.json")).unwrap();
        assert_eq!(back, masks.record);
        assert!(masks.record.turntable_radius_measured);
        assert!(
            (masks.record.turntable_radius_m - 0.2).abs() < 0.005,
            "{}",
            masks.record.turntable_radius_m
        );
    }
    println!(
        "{report}worst view of {views}: SR300 {worst_r:.4} (floor {MIN_VIEW_IOU_RGBD}), \
         still {worst_s:.4} (floor {MIN_VIEW_IOU_STILL})"
    );
    assert_eq!(views, names.len() * 2 * stops as usize);
    assert!(
        below.is_empty(),
        "views below the floor:\n{}\n{report}",
        below.join("\n")
    );
    let worst = |v: &[f64]| v.iter().cloned().fold(1.0, f64::min);
    let mut all_r = medians.0.clone();
    let mut all_s = medians.1.clone();
    assert!(
        worst(&medians.0) >= 0.93,
        "SR300 worst object median:\n{report}"
    );
    assert!(
        worst(&medians.1) >= 0.93,
        "still worst object median:\n{report}"
    );
    assert!(
        median(&mut all_r) >= 0.97,
        "SR300 median over objects:\n{report}"
    );
    assert!(
        median(&mut all_s) >= 0.97,
        "still median over objects:\n{report}"
    );
}

#[test]
fn operator_settings_contact_sheet_and_bad_folders() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("cap");
    capture("drill_3", &root, 2, None);
    let folder = CaptureFolder::open(&root).unwrap();
    let cal_path = root.join("calibration").join("calibration.json");
    let calibration = Calibration::load(&cal_path).unwrap();

    // The operator's thresholds and shape are used as given, and recorded.
    let settings = MaskSettings {
        threshold: Some(25.0),
        still_threshold: Some(30.0),
        shape: MaskShape::Convex,
        turntable_radius_m: Some(0.2),
        ..MaskSettings::default()
    };
    let masks = mask_capture(&folder, &calibration, &settings).unwrap();
    assert_eq!(masks.record.rgbd_threshold, ThresholdChoice::operator(25.0));
    assert_eq!(
        masks.record.still_threshold,
        ThresholdChoice::operator(30.0)
    );
    assert!(!masks.record.turntable_radius_measured);
    assert_eq!(masks.stops.len(), 4);
    for s in &masks.stops {
        // Convex: the hull adds (next to) nothing, and the mask still matches the object well.
        let count = |m: &GrayImage| m.pixels().filter(|p| p[0] != 0).count();
        let (n, hull) = (count(&s.rgbd), count(&convex_hull_mask(&s.rgbd)));
        assert!(n > 1000 && hull >= n && hull - n < n / 100, "{n} {hull}");
        // A drill is not convex: its hull holds the whole object and more.
        let truth = truth_mask(&root, s.sequence, s.stop, "mask.png");
        let covered = truth
            .pixels()
            .zip(s.rgbd.pixels())
            .filter(|(t, m)| t[0] != 0 && m[0] != 0)
            .count();
        let recall = covered as f64 / count(&truth) as f64;
        assert!(recall > 0.98, "{recall}");
        assert_eq!(s.still.dimensions(), (1200, 800));
    }

    // The contact sheet of one stop: frame, difference, five thresholds, the result.
    let auto = mask_capture(&folder, &calibration, &MaskSettings::default()).unwrap();
    let sheet = root.join("masks").join("contact_sheet.png");
    capture_contact_sheet(&folder, &calibration, &auto.record, 0, 1, &sheet).unwrap();
    let img = image::open(&sheet).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (4 * 324 + 4, 2 * 244 + 4));
    let err = kreisel_trainer::error::chain(
        &capture_contact_sheet(&folder, &calibration, &auto.record, 0, 7, &sheet).unwrap_err(),
    );
    assert!(err.contains("stop 7"), "{err}");

    // A calibration without the still camera cannot mask stills: the field is named.
    let mut no_still = calibration.clone();
    no_still.still = None;
    no_still.still_from_rgbd = None;
    let err =
        kreisel_trainer::error::chain(&mask_capture(&folder, &no_still, &settings).unwrap_err());
    assert!(err.contains("calibration.still"), "{err}");

    // Invalid settings are refused by field.
    let bad = MaskSettings {
        sample_frames: 0,
        ..MaskSettings::default()
    };
    let err =
        kreisel_trainer::error::chain(&mask_capture(&folder, &calibration, &bad).unwrap_err());
    assert!(err.contains("sample_frames"), "{err}");

    // A damaged stop names its file; a folder without background says so.
    let rgb = root.join(stop_dir(0, 1)).join("rgb.png");
    std::fs::write(&rgb, b"not a png").unwrap();
    let err =
        kreisel_trainer::error::chain(&mask_capture(&folder, &calibration, &settings).unwrap_err());
    assert!(err.contains("rgb.png"), "{err}");
    std::fs::remove_file(root.join("background").join("frame.json")).unwrap();
    let err =
        kreisel_trainer::error::chain(&mask_capture(&folder, &calibration, &settings).unwrap_err());
    assert!(err.contains("background"), "{err}");
}
