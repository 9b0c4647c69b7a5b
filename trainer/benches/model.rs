//! Object-model benchmark: masks per second (SR300 640×480 colour + depth, and the DSLR still)
//! and alignment time per sequence pair, on a capture of the simulated rig.
//!
//! `cargo bench --workspace --bench model` (`-- --quick` for a smaller capture).

use kreisel_capture::calibration::format::Calibration;
use kreisel_hal::capture::CaptureFolder;
use kreisel_trainer::align::{align_capture, AlignConfig, MaskDir};
use kreisel_trainer::mask::capture::{load_background, load_stop};
use kreisel_trainer::mask::pipeline::Masker;
use kreisel_trainer::mask::{mask_capture, write_capture_masks, MaskSettings};
use std::time::Instant;

#[path = "../tests/stages/common/mod.rs"]
mod common;

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let stops = if quick { 6 } else { 12 };
    let dir = tempfile::tempdir().expect("tempdir");
    let cap = dir.path().join("cap");
    common::simulated_capture("drill_1", 3, stops, 1, &cap);
    let folder = CaptureFolder::open(&cap).expect("folder");
    let calibration =
        Calibration::load(&cap.join("calibration/calibration.json")).expect("calibration");
    let settings = MaskSettings::default();
    println!("# kreisel object-model benchmark (drill_1, 3 sequences × {stops} stops)");

    // One thread, images decoded beforehand: the cost of masking itself.
    let frames = folder.frames().expect("frames");
    let stops_loaded: Vec<_> = frames.iter().map(|f| load_stop(f).expect("stop")).collect();
    let (masker, _) = Masker::new(
        &calibration,
        load_background(&folder).expect("bg"),
        folder.session.depth_scale_m,
        &settings,
    )
    .expect("masker");
    let t = Instant::now();
    let mut analyses = Vec::new();
    for s in &stops_loaded {
        let a = masker.analyse_rgbd(s).expect("rgbd");
        std::hint::black_box(masker.rgbd_mask(&a, 15.0));
        analyses.push(a);
    }
    let rgbd_s = t.elapsed().as_secs_f64() / stops_loaded.len() as f64;
    let t = Instant::now();
    for (s, a) in stops_loaded.iter().zip(&analyses) {
        let m = masker.rgbd_mask(a, 15.0);
        let sa = masker.analyse_still(s, a, &m).expect("still");
        std::hint::black_box(masker.still_mask(&sa, 15.0));
    }
    let still_s = t.elapsed().as_secs_f64() / stops_loaded.len() as f64;
    println!(
        "masks, one thread: SR300 640×480 {:.1} ms = {:.0} masks/s; D3400 {}×{} {:.1} ms = {:.1} masks/s",
        rgbd_s * 1e3,
        1.0 / rgbd_s,
        folder.session.still.intrinsics.width,
        folder.session.still.intrinsics.height,
        still_s * 1e3,
        1.0 / still_s
    );

    // The whole capture as `kreisel train model` does it (file reading, automatic thresholds,
    // both cameras, rayon over the frames).
    let t = Instant::now();
    let masks = mask_capture(&folder, &calibration, &settings).expect("masks");
    let capture_s = t.elapsed().as_secs_f64();
    println!(
        "mask_capture (2 threads, incl. PNG/JPEG decoding and the automatic thresholds): {:.2} s for {} stops = {:.1} stops/s",
        capture_s,
        masks.stops.len(),
        masks.stops.len() as f64 / capture_s
    );
    let out = dir.path().join("model");
    write_capture_masks(&out, &masks).expect("write masks");
    let t = Instant::now();
    let aligned = align_capture(
        &cap,
        &MaskDir {
            root: out.join("masks"),
        },
        None,
        &AlignConfig::default(),
    )
    .expect("align");
    let align_s = t.elapsed().as_secs_f64();
    let pairs = aligned.report.sequences.len().saturating_sub(1).max(1);
    println!(
        "alignment (clouds of all sequences + global registration + ICP): {:.2} s, {:.2} s per sequence pair; statuses {:?}",
        align_s,
        align_s / pairs as f64,
        aligned.report.sequences.iter().map(|s| s.status).collect::<Vec<_>>()
    );
}
