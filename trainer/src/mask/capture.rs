//! Masks of a whole capture folder: loading at the edge, the automatic thresholds from a
//! sample of frames, every stop's masks, and writing them beside the capture.

use super::pipeline::*;
use super::settings::{MaskRecord, MaskSettings, ThresholdChoice};
use super::threshold::automatic_threshold;
use crate::error::{Result, TrainError};
use image::{GrayImage, RgbImage};
use kreisel_capture::calibration::format::Calibration;
use kreisel_hal::capture::{stop_dir, CaptureFolder, StoredFrame};
use kreisel_hal::frame::DepthImage;
use kreisel_hal::fsutil::write_png_atomic;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// The two masks of one stop (255 = object).
#[derive(Debug, Clone)]
pub struct StopMasks {
    /// Sequence index.
    pub sequence: u32,
    /// Stop index.
    pub stop: u32,
    /// The SR300 mask, 640×480 (the colour image's size).
    pub rgbd: GrayImage,
    /// The DSLR still's mask, the still's size.
    pub still: GrayImage,
}

/// The masks of a capture and the settings they were made with.
#[derive(Debug, Clone)]
pub struct CaptureMasks {
    /// Per captured stop, sequence-major.
    pub stops: Vec<StopMasks>,
    /// What was used (written as `masks/settings.json`).
    pub record: MaskRecord,
}

/// Folder of a capture's masks.
pub const MASKS_DIR: &str = "masks";

/// Reads an 8-bit RGB image, naming the file on failure.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    let img = image::open(path).map_err(|e| TrainError::image(path, e))?;
    Ok(img.into_rgb8())
}

/// Reads a 16-bit depth PNG, naming the file on failure (an 8-bit file is refused).
pub fn load_depth(path: &Path) -> Result<DepthImage> {
    let img = image::open(path).map_err(|e| TrainError::image(path, e))?;
    match img {
        image::DynamicImage::ImageLuma16(d) => Ok(d),
        other => Err(TrainError::bad_file(
            path,
            format!("depth must be 16-bit grey, found {:?}", other.color()),
        )),
    }
}

/// Reads a stored frame's images.
pub fn load_stop(frame: &StoredFrame) -> Result<StopImages> {
    Ok(StopImages {
        colour: load_rgb(&frame.dir.join("rgb.png"))?,
        depth: load_depth(&frame.dir.join("depth.png"))?,
        still: load_rgb(&frame.dir.join("still.jpg"))?,
        turntable_angle_rad: frame.record.turntable_angle_deg.to_radians(),
    })
}

/// Reads the capture's background frame.
pub fn load_background(folder: &CaptureFolder) -> Result<Background> {
    let bg = folder.background()?.ok_or_else(|| TrainError::Capture {
        path: folder.root.clone(),
        reason: "no background frame (background/frame.json)".into(),
    })?;
    let s = load_stop(&bg)?;
    Ok(Background {
        colour: s.colour,
        depth: s.depth,
        still: s.still,
        turntable_angle_rad: s.turntable_angle_rad,
    })
}

fn label(f: &StoredFrame) -> String {
    format!(
        "seq_{:02}/stop_{:03}",
        f.record.sequence.unwrap_or(0),
        f.record.stop
    )
}

/// Masks every stop of a capture: the SR300 mask and the still mask per stop, with the
/// thresholds of `settings` or, where it gives none, the automatic ones estimated from
/// `settings.sample_frames` frames spread over the capture. Frames run in parallel.
pub fn mask_capture(
    folder: &CaptureFolder,
    calibration: &Calibration,
    settings: &MaskSettings,
) -> Result<CaptureMasks> {
    let background = load_background(folder)?;
    let (masker, measured) = Masker::new(
        calibration,
        background,
        folder.session.depth_scale_m,
        settings,
    )
    .map_err(|e| TrainError::within(&folder.root, e))?;
    let frames = folder.frames()?;
    let in_frame = |f: &StoredFrame, e: TrainError| TrainError::within(&f.dir, e);

    // The sample the automatic thresholds come from.
    let sample = sample_of(&frames, settings.sample_frames);
    let need_auto = settings.threshold.is_none() || settings.still_threshold.is_none();
    let fpr = settings.max_false_positive_rate;
    // SR300 first: the still's seeds come from the SR300's masks at its threshold.
    let loaded: Vec<(&StoredFrame, StopImages, RgbdAnalysis)> = if need_auto {
        sample
            .par_iter()
            .map(|f| -> Result<_> {
                let stop = load_stop(f)?;
                let a = masker.analyse_rgbd(&stop).map_err(|e| in_frame(f, e))?;
                Ok((*f, stop, a))
            })
            .collect::<Result<Vec<_>>>()?
    } else {
        Vec::new()
    };
    let rgbd_threshold = match settings.threshold {
        Some(t) => ThresholdChoice::operator(t),
        None => rgbd_choice(loaded.iter().map(|(_, _, a)| a), fpr),
    };
    let still_threshold = match settings.still_threshold {
        Some(t) => ThresholdChoice::operator(t),
        None => {
            let analyses = loaded
                .par_iter()
                .map(|(f, stop, a)| -> Result<StillAnalysis> {
                    let m = masker.rgbd_mask(a, rgbd_threshold.value);
                    masker
                        .analyse_still(stop, a, &m)
                        .map_err(|e| in_frame(f, e))
                })
                .collect::<Result<Vec<_>>>()?;
            let mut h = [[0u64; 256]; 3];
            for s in &analyses {
                add_still_histograms(s, &mut h);
            }
            automatic_threshold(&h[0], &h[1], &h[2], fpr)
        }
    };
    drop(loaded);

    let stops = frames
        .par_iter()
        .map(|f| -> Result<StopMasks> {
            let stop = load_stop(f)?;
            let a = masker.analyse_rgbd(&stop).map_err(|e| in_frame(f, e))?;
            let rgbd = masker.rgbd_mask(&a, rgbd_threshold.value);
            let s = masker
                .analyse_still(&stop, &a, &rgbd)
                .map_err(|e| in_frame(f, e))?;
            Ok(StopMasks {
                sequence: f.record.sequence.unwrap_or(0),
                stop: f.record.stop,
                rgbd,
                still: masker.still_mask(&s, still_threshold.value),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(CaptureMasks {
        stops,
        record: MaskRecord {
            settings: settings.clone(),
            rgbd_threshold,
            still_threshold,
            turntable_radius_m: masker.rgbd_view.radius_m,
            turntable_radius_measured: measured,
            sample_frames: sample.iter().map(|f| label(f)).collect(),
        },
    })
}

/// `k` frames spread evenly over `frames` (all of them when there are fewer).
fn sample_of(frames: &[StoredFrame], k: usize) -> Vec<&StoredFrame> {
    let n = frames.len();
    let k = k.min(n);
    (0..k).map(|i| &frames[i * n / k.max(1)]).collect()
}

/// The automatic SR300 threshold from the analyses of the sampled frames.
fn rgbd_choice<'a>(analyses: impl Iterator<Item = &'a RgbdAnalysis>, fpr: f64) -> ThresholdChoice {
    let mut h = [[0u64; 256]; 3];
    for a in analyses {
        add_rgbd_histograms(a, &mut h);
    }
    automatic_threshold(&h[0], &h[1], &h[2], fpr)
}

/// The SR300 threshold [`mask_capture`] would choose for `folder` when its settings give none
/// (Otsu over `masker.settings.sample_frames` frames spread over the capture, checked against
/// depth): what an operator sees before overruling it.
pub fn automatic_rgbd_threshold(
    folder: &CaptureFolder,
    masker: &Masker,
) -> Result<ThresholdChoice> {
    let frames = folder.frames()?;
    let sample = sample_of(&frames, masker.settings.sample_frames);
    let analyses = sample
        .par_iter()
        .map(|f| -> Result<RgbdAnalysis> {
            let stop = load_stop(f)?;
            masker
                .analyse_rgbd(&stop)
                .map_err(|e| TrainError::within(&f.dir, e))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(rgbd_choice(
        analyses.iter(),
        masker.settings.max_false_positive_rate,
    ))
}

/// Where a stop's masks are written: `DIR/masks/seq_XX/stop_YYY/`.
pub fn stop_masks_dir(capture_root: &Path, sequence: u32, stop: u32) -> PathBuf {
    capture_root.join(MASKS_DIR).join(stop_dir(sequence, stop))
}

/// Writes `masks/settings.json` and every stop's `mask.png` and `still_mask.png`, atomically.
pub fn write_capture_masks(capture_root: &Path, masks: &CaptureMasks) -> Result<()> {
    for s in &masks.stops {
        let dir = stop_masks_dir(capture_root, s.sequence, s.stop);
        write_png_atomic(&dir.join("mask.png"), &s.rgbd)?;
        write_png_atomic(&dir.join("still_mask.png"), &s.still)?;
    }
    masks
        .record
        .save(&capture_root.join(MASKS_DIR).join("settings.json"))
}

/// Intersection over union of two masks (non-zero = object). Two empty masks agree (1.0);
/// masks of different sizes do not (0.0).
pub fn mask_iou(a: &GrayImage, b: &GrayImage) -> f64 {
    if a.dimensions() != b.dimensions() {
        return 0.0;
    }
    let (mut inter, mut union) = (0u64, 0u64);
    for (p, q) in a.pixels().zip(b.pixels()) {
        let (x, y) = (p[0] != 0, q[0] != 0);
        inter += (x && y) as u64;
        union += (x || y) as u64;
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Luma;

    #[test]
    fn iou_counts_overlap_over_union() {
        let mut a = GrayImage::new(10, 10);
        let mut b = GrayImage::new(10, 10);
        assert_eq!(mask_iou(&a, &b), 1.0);
        for x in 0..4 {
            a.put_pixel(x, 0, Luma([255]));
        }
        for x in 2..6 {
            b.put_pixel(x, 0, Luma([255]));
        }
        assert!((mask_iou(&a, &b) - 2.0 / 6.0).abs() < 1e-12);
        assert_eq!(mask_iou(&a, &a), 1.0);
        assert_eq!(mask_iou(&a, &GrayImage::new(10, 10)), 0.0);
        assert_eq!(mask_iou(&a, &GrayImage::new(5, 10)), 0.0);
    }

    #[test]
    fn an_eight_bit_depth_file_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("depth.png");
        GrayImage::new(4, 4).save(&p).unwrap();
        let e = load_depth(&p).unwrap_err().to_string();
        assert!(e.contains("depth.png") && e.contains("16-bit"), "{e}");
        let missing = dir.path().join("rgb.png");
        let e = load_rgb(&missing).unwrap_err().to_string();
        assert!(e.contains("rgb.png"), "{e}");
    }
}
