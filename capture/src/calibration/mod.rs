//! Rig calibration from AprilTags on the turntable (thesis section 3.2).
//!
//! Ground-truth object poses come from the turntable's kinematics:
//! `camera_from_object = camera_from_base · base_from_turntable(angle) · turntable_from_object`.
//! This module measures the two fixed parts of that chain, `camera_from_base` for each camera and
//! the camera-to-camera extrinsics `still_from_rgbd`, from images of a board of AprilTag 36h11
//! tags lying on the platter while the turntable makes one full turn.
//!
//! The steps are pure functions over typed inputs; files are read and written only at the
//! edges ([`format`](mod@format), [`report`]):
//!
//! 1. [`detect`]: tag detection (the AprilTag C library through the `apriltag` crate);
//! 2. [`pnp`]: the board pose in one image from all visible tag corners (homography start,
//!    Levenberg–Marquardt refinement of the reprojection error);
//! 3. [`axis`]: the turntable axis from the board poses over one rotation: the camera centres
//!    seen from the board lie on a circle around the axis (least squares and the thesis's grid
//!    search), giving `camera_from_base`;
//! 4. [`extrinsics`]: `still_from_rgbd` from frames where both cameras see the board;
//! 5. [`format`](mod@format): `calibration.json`; [`report`]: the figure 3.7 plot.
//!
//! [`synthetic`] renders tag images and board views, so that the detector and the whole chain
//! can be checked against known geometry.
//!
//! ## Frames
//! - *board*: the plane of the tag board, `z = 0` on the printed surface, `z` up (out of the
//!   printed face). The board lies on the platter, so board `z = 0` is the platter top.
//! - *base*: the turntable centre on the platter top, fixed, `z` up along the axis.
//! - *turntable*: rotates with the platter about base `z` by the turntable angle (positive
//!   counter-clockwise seen from above); at angle 0 it coincides with base.
//!
//! ## Corner order
//! A tag's four corners are given as `[[f64; 3]; 4]` in the board frame and must follow the
//! order of the AprilTag library: seen from above the printed face (board `z` toward the
//! viewer) with the tag upright (its top row of the printed pattern at the top), the corners
//! are **bottom-left, bottom-right, top-right, top-left**, i.e. counter-clockwise about `+z`.
//! In the tag's own frame (x right, y toward the tag's top, origin at the centre, `s` the
//! side of the black square) they are `(−s/2, −s/2)`, `(s/2, −s/2)`, `(s/2, s/2)`,
//! `(−s/2, s/2)`. [`tag_corners_board`] builds them from a size, centre and rotation.
//! In the image (y down) the detector returns the same corners in the same order, which
//! appears counter-clockwise on screen. A test in [`detect`] checks this against the library.

#![warn(missing_docs)]

pub mod axis;
pub mod detect;
pub mod extrinsics;
pub mod format;
pub mod pnp;
pub mod report;
pub mod synthetic;

pub mod rotation;
mod solve;

use kreisel_hal::error::{HalError, Result};
use kreisel_hal::geometry::Intrinsics;
use std::collections::BTreeMap;

pub use axis::{
    fit_axis, frames_from_detections, AxisCheckConfig, AxisFit, AxisFrame, CircleFit,
    FrameDetections,
};
pub use detect::{detect_tags, DetectorConfig, TagDetection, TagDetector};
pub use extrinsics::{estimate_extrinsics, ExtrinsicsConfig, ExtrinsicsEstimate, ExtrinsicsPair};
pub use format::{ground_truth_errors, Calibration, GroundTruthErrors};
pub use pnp::{board_pose, estimate_pose, PnpResult};

/// The tag board: tag id → the tag's four corners in the board frame (metres, order as in the
/// [module documentation](self)).
///
/// All corners must lie in the board plane `z = 0` (the platter top).
#[derive(Debug, Clone, PartialEq)]
pub struct Board {
    tags: BTreeMap<u32, [[f64; 3]; 4]>,
}

impl Board {
    /// A board from tag corners; checks that every corner is finite, on `z = 0`, and that each
    /// tag is a non-degenerate square-ish quad in the documented (counter-clockwise) order.
    pub fn new(tags: BTreeMap<u32, [[f64; 3]; 4]>) -> Result<Self> {
        if tags.is_empty() {
            return Err(HalError::invalid("board.tags", "the board has no tags"));
        }
        for (id, corners) in &tags {
            let field = format!("board.tags[{id}]");
            if corners.iter().flatten().any(|v| !v.is_finite()) {
                return Err(HalError::invalid(field, "a corner is not finite"));
            }
            if corners.iter().any(|c| c[2].abs() > 1e-6) {
                return Err(HalError::invalid(
                    field,
                    "corners must lie in the board plane z = 0",
                ));
            }
            // Shoelace area, positive for counter-clockwise about +z.
            let mut area2 = 0.0;
            for k in 0..4 {
                let a = corners[k];
                let b = corners[(k + 1) % 4];
                area2 += a[0] * b[1] - b[0] * a[1];
            }
            if area2 <= 1e-10 {
                return Err(HalError::invalid(
                    field,
                    format!(
                        "corners are degenerate or clockwise (signed area {:.3e} m²); \
                         expected bottom-left, bottom-right, top-right, top-left seen from above",
                        area2 / 2.0
                    ),
                ));
            }
        }
        Ok(Board { tags })
    }

    /// The tag ids on the board, ascending.
    pub fn ids(&self) -> Vec<u32> {
        self.tags.keys().copied().collect()
    }

    /// The corners of tag `id` in the board frame, or `None` if the tag is not on the board.
    pub fn corners(&self, id: u32) -> Option<&[[f64; 3]; 4]> {
        self.tags.get(&id)
    }

    /// All tags, ascending by id.
    pub fn tags(&self) -> &BTreeMap<u32, [[f64; 3]; 4]> {
        &self.tags
    }

    /// The mean side length of tag `id` in metres.
    pub fn tag_size_m(&self, id: u32) -> Option<f64> {
        let c = self.tags.get(&id)?;
        let mut sum = 0.0;
        for k in 0..4 {
            let a = c[k];
            let b = c[(k + 1) % 4];
            sum += ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        }
        Some(sum / 4.0)
    }
}

/// The corners of a square tag of side `size_m` (the black square) centred at `centre_m` in
/// the board plane and rotated by `rotation_rad` about board `+z` (0: the tag's top toward
/// board `+y`), in the library's order (bottom-left, bottom-right, top-right, top-left).
pub fn tag_corners_board(size_m: f64, centre_m: [f64; 2], rotation_rad: f64) -> [[f64; 3]; 4] {
    let h = size_m / 2.0;
    let (s, c) = rotation_rad.sin_cos();
    let local = [[-h, -h], [h, -h], [h, h], [-h, h]];
    local.map(|[x, y]| {
        [
            centre_m[0] + c * x - s * y,
            centre_m[1] + s * x + c * y,
            0.0,
        ]
    })
}

/// Everything a calibration run computed: the file contents and the fits behind them (for
/// plots and diagnostics).
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationRun {
    /// What goes into `calibration.json` (`error_vs_ground_truth` left `None`).
    pub calibration: Calibration,
    /// The RGB-D camera's axis fit.
    pub rgbd_fit: AxisFit,
    /// The still camera's axis fit, when it took part.
    pub still_fit: Option<AxisFit>,
    /// The extrinsics, when the still camera took part.
    pub extrinsics: Option<ExtrinsicsEstimate>,
}

/// The whole calibration from tag detections: each camera's poses and axis fit over its own
/// frames, then `still_from_rgbd` from the frames both cameras share.
///
/// Frames of the two cameras are paired **by label**: a still frame and an RGB-D frame with the
/// same label must show the board at the same turntable stop (the turntable stood still between
/// the two exposures). Frames without a partner still count for their camera's axis fit.
pub fn calibrate(
    board: &Board,
    rgbd: &Intrinsics,
    rgbd_frames: &[FrameDetections],
    still: Option<(&Intrinsics, &[FrameDetections])>,
    axis_config: &AxisCheckConfig,
    extrinsics_config: &ExtrinsicsConfig,
) -> Result<CalibrationRun> {
    let fit_camera = |intr: &Intrinsics, frames: &[FrameDetections], name: &str| {
        frames_from_detections(intr, board, frames, axis_config)
            .and_then(|poses| fit_axis(&poses, axis_config))
            .map_err(|e| HalError::invalid(format!("calibration.{name}"), e.to_string()))
    };
    let rgbd_fit = fit_camera(rgbd, rgbd_frames, "rgbd")?;
    let (still_fit, extrinsics) = match still {
        None => (None, None),
        Some((still_intr, still_frames)) => {
            let fit = fit_camera(still_intr, still_frames, "still")?;
            let by_label: BTreeMap<&str, &FrameDetections> =
                rgbd_frames.iter().map(|f| (f.label.as_str(), f)).collect();
            let pairs: Vec<ExtrinsicsPair> = still_frames
                .iter()
                .filter_map(|s| {
                    by_label.get(s.label.as_str()).map(|r| ExtrinsicsPair {
                        label: s.label.clone(),
                        still: s.detections.clone(),
                        rgbd: r.detections.clone(),
                    })
                })
                .collect();
            let e = estimate_extrinsics(still_intr, rgbd, board, &pairs, extrinsics_config)?;
            (Some(fit), Some(e))
        }
    };
    let calibration = Calibration {
        format_version: format::FORMAT_VERSION,
        board: format::BoardRecord::from_board(board),
        rgbd: format::CameraCalibration::from_fit(rgbd, &rgbd_fit),
        still: match (&still, &still_fit) {
            (Some((intr, _)), Some(fit)) => Some(format::CameraCalibration::from_fit(intr, fit)),
            _ => None,
        },
        still_from_rgbd: extrinsics
            .as_ref()
            .map(format::ExtrinsicsRecord::from_estimate),
        error_vs_ground_truth: None,
    };
    Ok(CalibrationRun {
        calibration,
        rgbd_fit,
        still_fit,
        extrinsics,
    })
}

/// Degrees from radians, for messages and files.
pub(crate) fn deg(rad: f64) -> f64 {
    rad.to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn board_checks_corner_order_and_plane() {
        let c = tag_corners_board(0.05, [0.1, 0.0], 0.7);
        let board = Board::new(BTreeMap::from([(4, c)])).unwrap();
        assert!((board.tag_size_m(4).unwrap() - 0.05).abs() < 1e-12);
        // Corner 0 is bottom-left: for an unrotated tag, the smallest x and y.
        let u = tag_corners_board(0.05, [0.0, 0.0], 0.0);
        assert_eq!(u[0], [-0.025, -0.025, 0.0]);
        assert_eq!(u[2], [0.025, 0.025, 0.0]);
        let mut clockwise = c;
        clockwise.reverse();
        let err = Board::new(BTreeMap::from([(4, clockwise)]))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("board.tags[4]") && err.contains("clockwise"),
            "{err}"
        );
        let mut lifted = c;
        lifted[1][2] = 0.01;
        let err = Board::new(BTreeMap::from([(4, lifted)]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("z = 0"), "{err}");
        assert!(Board::new(BTreeMap::new()).is_err());
    }
}
