//! What the console's threshold slider costs on the workstation: a capture of the simulated rig
//! (quick sizes), then the masking of one frame — opening the capture (background, calibrated
//! views, the automatic threshold over its sample frames), the first look at a frame (loading
//! and subtracting it), and each slider move afterwards (threshold, clean-up, overlay, PNG),
//! which is what the page waits for.
//!
//! `cargo bench --bench console` (prints a table; BENCHMARKS.md "Console").

use kreisel::console::views::{png, MaskViews};
use kreisel::rig::{calibrate, capture, CaptureSizes};
use kreisel_trainer::mask::MaskShape;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let sizes = CaptureSizes::of(true);
    let calibration = calibrate(&dir.path().join("calibration"), 3, &sizes)?;
    let object = kreisel_sim::objects::load_object("spray_bottle")?;
    let cap = dir.path().join("capture");
    capture(&object, &cap, &calibration, 3, &sizes)?;

    let views = MaskViews::default();
    let t = Instant::now();
    let masking = views
        .capture(&cap)
        .map_err(|e| anyhow::anyhow!(e.message))?;
    let open_ms = t.elapsed().as_secs_f64() * 1e3;
    let auto = masking.automatic.value;
    let t = Instant::now();
    masking
        .overlay(&cap, 0, 1, auto, MaskShape::Holes)
        .map_err(|e| anyhow::anyhow!(e.message))?;
    let first_ms = t.elapsed().as_secs_f64() * 1e3;
    let (mut mask_ms, mut png_ms) = (Vec::new(), Vec::new());
    for i in 0..40 {
        let threshold = (auto + i as f32 * 0.5 - 10.0).clamp(0.0, 255.0);
        let shape = [MaskShape::Holes, MaskShape::Convex, MaskShape::Fill][i % 3];
        let t = Instant::now();
        let (img, _) = masking
            .overlay(&cap, 0, 1, threshold, shape)
            .map_err(|e| anyhow::anyhow!(e.message))?;
        mask_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let bytes = png(&img).map_err(|e| anyhow::anyhow!(e.message))?;
        png_ms.push(t.elapsed().as_secs_f64() * 1e3);
        assert!(!bytes.is_empty());
    }
    println!("| step | ms |\n| --- | --- |");
    println!(
        "| open the capture (background, views, automatic threshold {auto:.1}) | {open_ms:.0} |"
    );
    println!("| first look at a frame (load + subtract + mask) | {first_ms:.0} |");
    println!(
        "| a slider move: threshold + clean-up + overlay (median of 40, max) | {:.1} ({:.1}) |",
        median(mask_ms.clone()),
        mask_ms.iter().cloned().fold(0.0, f64::max)
    );
    println!(
        "| its PNG (640×480, median of 40) | {:.1} |",
        median(png_ms.clone())
    );
    println!(
        "| a slider move in all (median) | {:.1} |",
        median(mask_ms.iter().zip(&png_ms).map(|(a, b)| a + b).collect())
    );
    Ok(())
}
