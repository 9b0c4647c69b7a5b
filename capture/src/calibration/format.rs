//! `calibration.json`: what a calibration run measured, written once and read by every capture.
//!
//! Format (version 1), all lengths in metres unless the name says `_mm`, angles in degrees
//! (`_deg`), poses as [`PoseRecord`] (`translation_m`, `rotation_wxyz` with `w ≥ 0`):
//!
//! ```text
//! {
//!   "format_version": 1,
//!   "board": { "family": "tag36h11",
//!              "tags": [ { "id": 0, "size_m": 0.05, "corners_board_m": [[x,y,0] ×4] }, … ] },
//!   "rgbd":  CameraCalibration,            // the SR300's colour camera
//!   "still": CameraCalibration | null,     // the D3400, when it took part
//!   "still_from_rgbd": ExtrinsicsRecord | null,
//!   "error_vs_ground_truth": GroundTruthErrors | null   // simulation only
//! }
//! CameraCalibration = {
//!   "intrinsics": Intrinsics,              // as in geometry.rs
//!   "camera_from_base": PoseRecord,        // base: turntable centre on the platter top, z up
//!   "turntable_from_board": PoseRecord,    // the board on the platter (base_from_board at 0°)
//!   "axis_fit": { "axis_camera": [x,y,z], "coverage_deg": …,
//!                 "least_squares": Circle, "grid_search": Circle },
//!   "frames": [ { "label", "reprojection_rms_px", "radial_residual_mm",
//!                 "plane_residual_mm", "turntable_angle_deg" }, … ]
//! }
//! Circle = { "centre_camera_m": [x,y,z], "radius_m": …, "residual_rms_mm": … }
//! ExtrinsicsRecord = { "pose": PoseRecord, "frames": n, "spread_mm", "spread_deg",
//!                      "rms_px_still", "rms_px_rgbd" }
//! ```
//!
//! Corner order of `corners_board_m`: see [`super`] (bottom-left, bottom-right, top-right,
//! top-left seen from above). [`Calibration::load`] validates every field and names the one at
//! fault.

use super::axis::AxisFit;
use super::extrinsics::ExtrinsicsEstimate;
use super::{deg, Board};
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::fsutil::{read_json, write_json_atomic};
use kreisel_hal::geometry::{rotation_angle_between, Intrinsics, Pose, PoseRecord};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The version [`Calibration::load`] reads and [`Calibration::save`] writes.
pub const FORMAT_VERSION: u32 = 1;

/// The contents of `calibration.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Always [`FORMAT_VERSION`].
    pub format_version: u32,
    /// The tag board used.
    pub board: BoardRecord,
    /// The RGB-D camera (SR300 colour stream).
    pub rgbd: CameraCalibration,
    /// The still camera (D3400), when it took part.
    #[serde(default)]
    pub still: Option<CameraCalibration>,
    /// The RGB-D camera in still-camera coordinates.
    #[serde(default)]
    pub still_from_rgbd: Option<ExtrinsicsRecord>,
    /// In simulation: how far the result is from the simulator's truth.
    #[serde(default)]
    pub error_vs_ground_truth: Option<GroundTruthErrors>,
}

/// The board as written to the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoardRecord {
    /// Tag family, `"tag36h11"`.
    pub family: String,
    /// The tags, ascending by id.
    pub tags: Vec<TagRecord>,
}

/// One tag of the board.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TagRecord {
    /// Tag id in the family.
    pub id: u32,
    /// Side of the black square, metres.
    pub size_m: f64,
    /// Corners in the board frame (module-level corner order).
    pub corners_board_m: [[f64; 3]; 4],
}

impl BoardRecord {
    /// The record of a board.
    pub fn from_board(board: &Board) -> Self {
        BoardRecord {
            family: "tag36h11".into(),
            tags: board
                .tags()
                .iter()
                .map(|(&id, c)| TagRecord {
                    id,
                    size_m: board.tag_size_m(id).unwrap_or(0.0),
                    corners_board_m: *c,
                })
                .collect(),
        }
    }

    /// The board, validated.
    pub fn to_board(&self) -> Result<Board> {
        if self.family != "tag36h11" {
            return Err(HalError::invalid(
                "board.family",
                format!("`{}`: only tag36h11 is supported", self.family),
            ));
        }
        let mut tags = BTreeMap::new();
        for t in &self.tags {
            if tags.insert(t.id, t.corners_board_m).is_some() {
                return Err(HalError::invalid(
                    format!("board.tags[{}]", t.id),
                    "id listed twice",
                ));
            }
        }
        let board = Board::new(tags)?;
        for t in &self.tags {
            let s = board.tag_size_m(t.id).unwrap_or(0.0);
            if !(t.size_m.is_finite() && (t.size_m - s).abs() < 1e-6 + 1e-3 * s) {
                return Err(HalError::invalid(
                    format!("board.tags[{}].size_m", t.id),
                    format!("{} does not match the corners ({s:.6} m)", t.size_m),
                ));
            }
        }
        Ok(board)
    }
}

/// One camera's calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraCalibration {
    /// The intrinsics the poses were fitted with.
    pub intrinsics: Intrinsics,
    /// The turntable base in camera coordinates.
    pub camera_from_base: PoseRecord,
    /// The board in turntable coordinates (`base_from_board` at turntable angle 0).
    pub turntable_from_board: PoseRecord,
    /// The axis fit.
    pub axis_fit: AxisFitRecord,
    /// Per frame of the rotation.
    pub frames: Vec<FrameRecord>,
}

/// The axis fit as written to the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AxisFitRecord {
    /// Axis direction (base z) in camera coordinates, unit.
    pub axis_camera: [f64; 3],
    /// How much of the turn the frames covered, degrees.
    pub coverage_deg: f64,
    /// The least-squares circle (used for `camera_from_base`).
    pub least_squares: CircleRecord,
    /// The thesis's grid search, for comparison.
    pub grid_search: CircleRecord,
}

/// A fitted circle of camera centres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CircleRecord {
    /// The base origin this centre implies, in camera coordinates, metres.
    pub centre_camera_m: [f64; 3],
    /// Radius of the camera's circle, metres.
    pub radius_m: f64,
    /// RMS radial residual, millimetres.
    pub residual_rms_mm: f64,
}

/// One frame of the rotation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// The frame's label (image name or stop).
    pub label: String,
    /// Reprojection RMS of the board pose, pixels.
    pub reprojection_rms_px: f64,
    /// Distance from the fitted circle (camera centre), millimetres.
    pub radial_residual_mm: f64,
    /// Distance from the fitted plane (camera centre), millimetres.
    pub plane_residual_mm: f64,
    /// Turntable angle recovered from the image, degrees.
    pub turntable_angle_deg: f64,
}

/// The extrinsics as written to the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExtrinsicsRecord {
    /// `still_from_rgbd`.
    pub pose: PoseRecord,
    /// Frames used.
    pub frames: usize,
    /// RMS translation difference of the per-frame estimates from `pose`, millimetres.
    pub spread_mm: f64,
    /// RMS rotation difference of the per-frame estimates from `pose`, degrees.
    pub spread_deg: f64,
    /// Reprojection RMS of the joint fit in the still camera, pixels.
    pub rms_px_still: f64,
    /// Reprojection RMS of the joint fit in the RGB-D camera, pixels.
    pub rms_px_rgbd: f64,
}

impl ExtrinsicsRecord {
    /// The record of an estimate.
    pub fn from_estimate(e: &ExtrinsicsEstimate) -> Self {
        ExtrinsicsRecord {
            pose: PoseRecord::from(&e.still_from_rgbd),
            frames: e.frames.len(),
            spread_mm: e.spread_mm,
            spread_deg: e.spread_deg,
            rms_px_still: e.rms_px_still,
            rms_px_rgbd: e.rms_px_rgbd,
        }
    }
}

impl CameraCalibration {
    /// The record of an axis fit made with `intrinsics`.
    pub fn from_fit(intrinsics: &Intrinsics, fit: &AxisFit) -> Self {
        let circle = |c: &super::axis::CircleFit| CircleRecord {
            centre_camera_m: c.centre_camera_m,
            radius_m: c.radius_m,
            residual_rms_mm: c.residual_rms_mm,
        };
        CameraCalibration {
            intrinsics: *intrinsics,
            camera_from_base: PoseRecord::from(&fit.camera_from_base),
            turntable_from_board: PoseRecord::from(&fit.turntable_from_board),
            axis_fit: AxisFitRecord {
                axis_camera: fit.axis_camera,
                coverage_deg: deg(fit.coverage_rad),
                least_squares: circle(&fit.least_squares),
                grid_search: circle(&fit.grid_search),
            },
            frames: (0..fit.labels.len())
                .map(|i| FrameRecord {
                    label: fit.labels[i].clone(),
                    reprojection_rms_px: fit.frame_rms_px[i],
                    radial_residual_mm: fit.radial_residuals_mm[i],
                    plane_residual_mm: fit.plane_residuals_mm[i],
                    turntable_angle_deg: deg(fit.angles_rad[i]),
                })
                .collect(),
        }
    }

    fn validate(&self, field: &str) -> Result<()> {
        self.intrinsics
            .validate()
            .map_err(|e| HalError::invalid(format!("{field}.intrinsics"), e.to_string()))?;
        self.camera_from_base
            .to_pose(&format!("{field}.camera_from_base"))?;
        self.turntable_from_board
            .to_pose(&format!("{field}.turntable_from_board"))?;
        let a = Vector3::from(self.axis_fit.axis_camera);
        if (a.norm() - 1.0).abs().is_nan() || (a.norm() - 1.0).abs() >= 1e-6 {
            return Err(HalError::invalid(
                format!("{field}.axis_fit.axis_camera"),
                "not a unit vector",
            ));
        }
        for (name, c) in [
            ("least_squares", &self.axis_fit.least_squares),
            ("grid_search", &self.axis_fit.grid_search),
        ] {
            let ok = c.centre_camera_m.iter().all(|v| v.is_finite())
                && c.radius_m.is_finite()
                && c.radius_m > 0.0
                && c.residual_rms_mm.is_finite();
            if !ok {
                return Err(HalError::invalid(
                    format!("{field}.axis_fit.{name}"),
                    "not a finite circle with a positive radius",
                ));
            }
        }
        for (i, f) in self.frames.iter().enumerate() {
            let ok = [
                f.reprojection_rms_px,
                f.radial_residual_mm,
                f.plane_residual_mm,
                f.turntable_angle_deg,
            ]
            .iter()
            .all(|v| v.is_finite());
            if !ok {
                return Err(HalError::invalid(
                    format!("{field}.frames[{i}]"),
                    "a number is not finite",
                ));
            }
        }
        Ok(())
    }

    /// `camera_from_base` as a pose.
    pub fn camera_from_base(&self) -> Result<Pose> {
        self.camera_from_base.to_pose("camera_from_base")
    }
}

/// Errors of one camera's axis fit against the truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisErrors {
    /// Distance between the estimated and the true base origin in camera coordinates.
    pub centre_mm: f64,
    /// The same for the grid-search centre.
    pub grid_search_centre_mm: f64,
    /// Angle between the estimated and the true axis (base z).
    pub axis_deg: f64,
}

/// How far a calibration is from the simulator's truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GroundTruthErrors {
    /// Distance between the estimated and the true turntable centre, millimetres: the worse
    /// of the two cameras' fits (each in its own camera frame).
    pub centre_mm: f64,
    /// Angle between the estimated and the true turntable axis, degrees: the worse camera.
    pub axis_deg: f64,
    /// The RGB-D camera's axis fit.
    pub rgbd: AxisErrors,
    /// The still camera's axis fit.
    pub still: Option<AxisErrors>,
    /// Translation difference of `still_from_rgbd`, millimetres.
    pub extrinsics_mm: Option<f64>,
    /// Rotation difference of `still_from_rgbd`, degrees.
    pub extrinsics_deg: Option<f64>,
}

/// Errors of one camera's fit against the true `camera_from_base`: centre = distance between
/// the base origins in camera coordinates, axis = angle between the base z axes.
pub fn axis_errors(camera: &CameraCalibration, true_camera_from_base: &Pose) -> Result<AxisErrors> {
    let est = camera.camera_from_base()?;
    let truth_origin = true_camera_from_base.translation.vector;
    let gs = Vector3::from(camera.axis_fit.grid_search.centre_camera_m);
    let z_est = est.rotation * Vector3::z();
    let z_true = true_camera_from_base.rotation * Vector3::z();
    Ok(AxisErrors {
        centre_mm: (est.translation.vector - truth_origin).norm() * 1e3,
        grid_search_centre_mm: (gs - truth_origin).norm() * 1e3,
        axis_deg: deg(z_est.angle(&z_true)),
    })
}

/// Every error of `calibration` against the truth (the cameras' true `camera_from_base` and the
/// true `still_from_rgbd`); the still and extrinsics parts are `None` where either side lacks
/// them.
pub fn ground_truth_errors(
    calibration: &Calibration,
    true_rgbd_from_base: &Pose,
    true_still_from_base: Option<&Pose>,
    true_still_from_rgbd: Option<&Pose>,
) -> Result<GroundTruthErrors> {
    let rgbd = axis_errors(&calibration.rgbd, true_rgbd_from_base)?;
    let still = match (&calibration.still, true_still_from_base) {
        (Some(c), Some(t)) => Some(axis_errors(c, t)?),
        _ => None,
    };
    let (extrinsics_mm, extrinsics_deg) = match (&calibration.still_from_rgbd, true_still_from_rgbd)
    {
        (Some(e), Some(t)) => {
            let p = e.pose.to_pose("still_from_rgbd.pose")?;
            (
                Some((p.translation.vector - t.translation.vector).norm() * 1e3),
                Some(deg(rotation_angle_between(&p.rotation, &t.rotation))),
            )
        }
        _ => (None, None),
    };
    Ok(GroundTruthErrors {
        centre_mm: still.map_or(rgbd.centre_mm, |s| s.centre_mm.max(rgbd.centre_mm)),
        axis_deg: still.map_or(rgbd.axis_deg, |s| s.axis_deg.max(rgbd.axis_deg)),
        rgbd,
        still,
        extrinsics_mm,
        extrinsics_deg,
    })
}

impl Calibration {
    /// Checks every field; the error names the one at fault.
    pub fn validate(&self) -> Result<()> {
        if self.format_version != FORMAT_VERSION {
            return Err(HalError::invalid(
                "format_version",
                format!(
                    "{} is not supported (this build reads version {FORMAT_VERSION})",
                    self.format_version
                ),
            ));
        }
        self.board.to_board()?;
        self.rgbd.validate("rgbd")?;
        if let Some(s) = &self.still {
            s.validate("still")?;
        }
        if let Some(e) = &self.still_from_rgbd {
            e.pose.to_pose("still_from_rgbd.pose")?;
            if self.still.is_none() {
                return Err(HalError::invalid(
                    "still_from_rgbd",
                    "present without a `still` camera",
                ));
            }
        }
        Ok(())
    }

    /// Reads and validates `calibration.json`; errors name the file and the field.
    pub fn load(path: &Path) -> Result<Self> {
        let c: Calibration = read_json(path)?;
        c.validate()
            .map_err(|e| HalError::bad_file(path, e.to_string()))?;
        Ok(c)
    }

    /// Validates and writes the file atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.validate()?;
        write_json_atomic(path, self)
    }

    /// `still_from_rgbd` as a pose, if present.
    pub fn still_from_rgbd(&self) -> Result<Option<Pose>> {
        self.still_from_rgbd
            .as_ref()
            .map(|e| e.pose.to_pose("still_from_rgbd.pose"))
            .transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::tag_corners_board;
    use nalgebra::{Isometry3, Vector3};
    use proptest::prelude::*;

    fn camera(pose: &Pose) -> CameraCalibration {
        let circle = CircleRecord {
            centre_camera_m: [0.01, 0.02, 0.7],
            radius_m: 0.5,
            residual_rms_mm: 0.2,
        };
        CameraCalibration {
            intrinsics: Intrinsics::from_hfov(640, 480, 1.0),
            camera_from_base: PoseRecord::from(pose),
            turntable_from_board: PoseRecord::from(&Pose::identity()),
            axis_fit: AxisFitRecord {
                axis_camera: (pose.rotation * Vector3::z()).into(),
                coverage_deg: 350.0,
                least_squares: circle,
                grid_search: circle,
            },
            frames: vec![FrameRecord {
                label: "stop 00".into(),
                reprojection_rms_px: 0.4,
                radial_residual_mm: 0.1,
                plane_residual_mm: -0.1,
                turntable_angle_deg: 0.0,
            }],
        }
    }

    fn calibration(pose: &Pose) -> Calibration {
        let tags = BTreeMap::from([(0, tag_corners_board(0.05, [0.15, 0.0], 0.0))]);
        Calibration {
            format_version: FORMAT_VERSION,
            board: BoardRecord::from_board(&Board::new(tags).unwrap()),
            rgbd: camera(pose),
            still: None,
            still_from_rgbd: None,
            error_vs_ground_truth: None,
        }
    }

    proptest! {
        #[test]
        fn json_round_trip_keeps_poses(tx in -1.0f64..1.0, ty in -1.0f64..1.0, tz in 0.1f64..2.0,
                                       rx in -3.0f64..3.0, ry in -3.0f64..3.0, rz in -3.0f64..3.0) {
            let pose = Isometry3::new(Vector3::new(tx, ty, tz), Vector3::new(rx, ry, rz));
            let cal = calibration(&pose);
            let text = serde_json::to_string(&cal).unwrap();
            let back: Calibration = serde_json::from_str(&text).unwrap();
            back.validate().unwrap();
            let p = back.rgbd.camera_from_base().unwrap();
            prop_assert!((p.translation.vector - pose.translation.vector).norm() < 1e-12);
            prop_assert!(rotation_angle_between(&p.rotation, &pose.rotation) < 1e-7);
        }
    }

    #[test]
    fn validation_names_the_field() {
        let pose = Isometry3::new(Vector3::new(0.0, 0.1, 0.7), Vector3::new(2.5, 0.0, 0.0));
        let mut c = calibration(&pose);
        c.rgbd.camera_from_base.rotation_wxyz = [0.0; 4];
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains("rgbd.camera_from_base.rotation_wxyz"), "{err}");

        let mut c = calibration(&pose);
        c.rgbd.axis_fit.axis_camera = [0.0, 0.0, 2.0];
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("rgbd.axis_fit.axis_camera"));

        let mut c = calibration(&pose);
        c.board.tags[0].size_m = 0.075;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("board.tags[0].size_m"));

        let mut c = calibration(&pose);
        c.still_from_rgbd = Some(ExtrinsicsRecord {
            pose: PoseRecord::from(&pose),
            frames: 3,
            spread_mm: 1.0,
            spread_deg: 0.1,
            rms_px_still: 0.4,
            rms_px_rgbd: 0.4,
        });
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("without a `still`"));

        let mut c = calibration(&pose);
        c.rgbd.axis_fit.grid_search.radius_m = f64::NAN;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("rgbd.axis_fit.grid_search"));

        // Missing fields are parse errors naming the file.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("calibration.json");
        std::fs::write(&path, br#"{"format_version": 1}"#).unwrap();
        let err = Calibration::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("calibration.json") && err.contains("board"),
            "{err}"
        );
    }
}
