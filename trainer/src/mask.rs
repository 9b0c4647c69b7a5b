//! Object masks by background subtraction (thesis 3.1.2).
//!
//! Why this module exists: every later stage (view alignment, the object model, synthetic
//! scenes) needs to know which pixels of each captured view are the object. A capture has one
//! background frame with the turntable empty, but the platter carries a ring of tags and turns,
//! so at any other angle its pixels differ from the background even with no object. This module
//! subtracts a background *rotated to the frame's angle* (the platter is a plane: its image at
//! angle θ is the background warped by the plane-induced homography from the calibration), uses
//! the SR300's depth wherever it is certain (above the platter plane or in front of the
//! background's depth = object), thresholds the colour difference (automatically per capture:
//! Otsu, checked against the depth-certain pixels), cleans up (morphology, largest connected
//! component, the shape option), and masks the DSLR stills the same way in colour, seeded by the
//! SR300's depth points mapped through the calibration.
//!
//! Pure functions over typed images ([`pipeline::Masker`], [`morph::clean_mask`], [`threshold::otsu_threshold`], …);
//! files only at the edges ([`mask_capture`], [`write_capture_masks`], [`capture_contact_sheet`]).
//! Ground truth is never read here.

pub mod capture;
pub mod morph;
pub mod pipeline;
pub mod settings;
pub mod sheet;
pub mod subtract;
pub mod threshold;

// The entry points most callers need; everything else by its module's path.
pub use capture::{
    load_depth, load_rgb, mask_capture, mask_iou, write_capture_masks, CaptureMasks, StopMasks,
    MASKS_DIR,
};
pub use settings::{MaskRecord, MaskSettings, MaskShape};

use crate::error::{Result, TrainError};
use capture::{load_background, load_stop};
use kreisel_capture::calibration::format::Calibration;
use kreisel_hal::capture::CaptureFolder;
use pipeline::Masker;
use sheet::{contact_sheet, write_contact_sheet, SHEET_FACTORS};
use std::path::Path;

/// Writes the contact sheet of the SR300 frame of one stop (the masks at
/// [`sheet::SHEET_FACTORS`] × the threshold in `record`, the chosen one framed) to `out`.
pub fn capture_contact_sheet(
    folder: &CaptureFolder,
    calibration: &Calibration,
    record: &MaskRecord,
    sequence: u32,
    stop: u32,
    out: &Path,
) -> Result<()> {
    let frame = folder
        .frame(sequence, stop)?
        .ok_or_else(|| TrainError::Capture {
            path: folder.root.clone(),
            reason: format!("no stop {stop} in sequence {sequence}"),
        })?;
    let mut settings = record.settings.clone();
    settings.turntable_radius_m = Some(record.turntable_radius_m);
    let (masker, _) = Masker::new(
        calibration,
        load_background(folder)?,
        folder.session.depth_scale_m,
        &settings,
    )?;
    let images = load_stop(&frame)?;
    let a = masker.analyse_rgbd(&images)?;
    let t = record.rgbd_threshold.value;
    let masks: Vec<(f32, image::GrayImage)> = SHEET_FACTORS
        .iter()
        .map(|f| {
            let ti = (t * f).clamp(0.0, 255.0);
            (ti, masker.rgbd_mask(&a, ti))
        })
        .collect();
    let chosen = SHEET_FACTORS.iter().position(|&f| f == 1.0).unwrap_or(0);
    let sheet = contact_sheet(&images.colour, &a.difference, &masks, chosen, 320);
    write_contact_sheet(out, &sheet)
}
