//! Calibrating a rig: one full turn of the turntable with the tag board on it, captured from a
//! [`Rig`] (real or simulated devices) or read from a capture folder, then detection, the axis
//! fits, the extrinsics, `calibration.json` and the figure-3.7 plots.

use super::format::{ground_truth_errors, Calibration};
use super::report::write_axis_plot;
use super::{
    calibrate, AxisCheckConfig, Board, CalibrationRun, DetectorConfig, ExtrinsicsConfig,
    FrameDetections, TagDetector,
};
use crate::shoot::{shoot_pair, Shooting, DEFAULT_ATTEMPTS};
use image::GrayImage;
use kreisel_hal::board::BoardLayout;
use kreisel_hal::capture::{CaptureFolder, RigTruth};
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::geometry::Intrinsics;
use kreisel_hal::rig::{Operator, Rig};
use std::collections::BTreeMap;
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// One turntable stop of a calibration turn.
#[derive(Debug, Clone)]
pub struct RotationFrame {
    /// A name for messages (`stop 07`).
    pub label: String,
    /// The angle the turntable reported.
    pub turntable_angle_rad: f64,
    /// The RGB-D camera's colour image, grey.
    pub rgbd: GrayImage,
    /// The still camera's image, grey, when it took part.
    pub still: Option<GrayImage>,
}

/// The board as the calibration needs it: tag id → corners on the platter.
pub fn board_from_layout(layout: &BoardLayout) -> Result<Board> {
    layout.validate()?;
    let tags: BTreeMap<u32, [[f64; 3]; 4]> = layout
        .tags
        .iter()
        .map(|t| (t.id, layout.corners_turntable(t)))
        .collect();
    Board::new(tags)
}

/// Settings of a calibration turn.
#[derive(Debug, Clone)]
pub struct RotationConfig {
    /// Stops over the full turn.
    pub stops: u32,
    /// Wait after each move before shooting.
    pub settle: Duration,
    /// Timestamp matching of the RGB-D frame and the still.
    pub max_dt: Duration,
}

impl Default for RotationConfig {
    fn default() -> Self {
        RotationConfig {
            stops: 24,
            settle: Duration::from_millis(300),
            max_dt: Duration::from_millis(20),
        }
    }
}

/// Captures one full turn with an empty turntable (the operator is asked to clear it).
pub fn capture_rotation(
    rig: &mut Rig,
    operator: &mut dyn Operator,
    config: &RotationConfig,
    progress: &mut dyn FnMut(u32, u32),
) -> Result<Vec<RotationFrame>> {
    if config.stops < 6 {
        return Err(HalError::invalid(
            "calibration stops",
            format!(
                "{} stops cannot show a full turn (at least 6)",
                config.stops
            ),
        ));
    }
    operator.clear_turntable()?;
    rig.turntable.home()?;
    rig.rgbd.start()?;
    let shoot = Shooting {
        max_dt: config.max_dt,
        attempts: DEFAULT_ATTEMPTS,
    };
    let mut frames = Vec::new();
    for stop in 0..config.stops {
        let reached = rig
            .turntable
            .rotate_to(TAU * stop as f64 / config.stops as f64)?;
        rig.clock.sleep(config.settle);
        let label = format!("stop {stop:02}");
        let (pair, _) = shoot_pair(rig, &shoot, &format!("calibration {label}"))?;
        let still = image::load_from_memory(&pair.still.jpeg)
            .map_err(|e| HalError::DeviceError {
                device: rig.still.info().uri,
                command: format!("decode still {}", pair.still.file_name),
                reason: e.to_string(),
            })?
            .to_luma8();
        frames.push(RotationFrame {
            label,
            turntable_angle_rad: reached,
            rgbd: image::DynamicImage::ImageRgb8(pair.rgbd.colour).to_luma8(),
            still: Some(still),
        });
        progress(stop + 1, config.stops);
    }
    rig.rgbd.stop()?;
    Ok(frames)
}

/// Reads the stops of a capture folder as calibration frames: every stop of every sequence
/// (the board does not move between sequences, only the object does).
pub fn rotation_from_capture(folder: &CaptureFolder) -> Result<Vec<RotationFrame>> {
    let mut frames = Vec::new();
    for f in folder.frames()? {
        let rgb_path = f.dir.join("rgb.png");
        let rgbd = image::open(&rgb_path)
            .map_err(|e| HalError::bad_file(&rgb_path, e.to_string()))?
            .to_luma8();
        let still_path = f.dir.join("still.jpg");
        let still = image::open(&still_path)
            .map_err(|e| HalError::bad_file(&still_path, e.to_string()))?
            .to_luma8();
        frames.push(RotationFrame {
            label: format!(
                "seq {} stop {:03}",
                f.record.sequence.unwrap_or(0),
                f.record.stop
            ),
            turntable_angle_rad: f.record.turntable_angle_deg.to_radians(),
            rgbd,
            still: Some(still),
        });
    }
    if frames.is_empty() {
        return Err(HalError::Capture {
            path: folder.root.clone(),
            reason: "holds no captured stops to calibrate from".into(),
        });
    }
    Ok(frames)
}

/// Detects the tags in every frame and runs the calibration.
pub fn calibrate_frames(
    board: &Board,
    rgbd: &Intrinsics,
    still: Option<&Intrinsics>,
    frames: &[RotationFrame],
    axis: &AxisCheckConfig,
) -> Result<CalibrationRun> {
    let mut detector = TagDetector::new(DetectorConfig::default())?;
    let mut rgbd_frames = Vec::new();
    let mut still_frames = Vec::new();
    for f in frames {
        rgbd_frames.push(FrameDetections {
            label: f.label.clone(),
            detections: detector.detect(&f.rgbd)?,
            turntable_angle_rad: Some(f.turntable_angle_rad),
        });
        if let (Some(_), Some(img)) = (still, &f.still) {
            still_frames.push(FrameDetections {
                label: f.label.clone(),
                detections: detector.detect(img)?,
                turntable_angle_rad: Some(f.turntable_angle_rad),
            });
        }
    }
    let still_arg = still.map(|k| (k, still_frames.as_slice()));
    calibrate(
        board,
        rgbd,
        &rgbd_frames,
        still_arg,
        axis,
        &ExtrinsicsConfig::default(),
    )
}

/// Writes `calibration.json` (with `error_vs_ground_truth` when the rig's truth is known) and
/// the axis plots `rgbd_axis.png`, `still_axis.png` into `out`; returns what was written.
pub fn write_calibration(
    out: &Path,
    run: &CalibrationRun,
    truth: Option<&RigTruth>,
) -> Result<(Calibration, Vec<PathBuf>)> {
    let mut calibration = run.calibration.clone();
    if let Some(t) = truth {
        let rgbd_from_base = t.rgbd_from_base.to_pose("ground_truth.rgbd_from_base")?;
        let still_from_base = t.still_from_base.to_pose("ground_truth.still_from_base")?;
        let still_from_rgbd = still_from_base * rgbd_from_base.inverse();
        calibration.error_vs_ground_truth = Some(ground_truth_errors(
            &calibration,
            &rgbd_from_base,
            Some(&still_from_base),
            Some(&still_from_rgbd),
        )?);
    }
    let mut written = Vec::new();
    let path = out.join("calibration.json");
    calibration.save(&path)?;
    written.push(path);
    let p = out.join("rgbd_axis.png");
    write_axis_plot(
        &p,
        &run.rgbd_fit,
        "SR300: camera centres around the turntable axis",
    )?;
    written.push(p);
    if let Some(fit) = &run.still_fit {
        let p = out.join("still_axis.png");
        write_axis_plot(&p, fit, "D3400: camera centres around the turntable axis")?;
        written.push(p);
    }
    Ok((calibration, written))
}

/// A calibration made and written: the run (fits, extrinsics), `calibration.json` as written
/// (with `error_vs_ground_truth` on a simulated rig) and the files written.
#[derive(Debug, Clone)]
pub struct Calibrated {
    /// The fits and the extrinsics.
    pub run: CalibrationRun,
    /// `calibration.json` as written.
    pub calibration: Calibration,
    /// The files written: `calibration.json` and the axis plots.
    pub written: Vec<PathBuf>,
}

/// The whole calibration on a rig: one turn of the empty turntable, tag detection, the axis
/// fits and extrinsics, `out/calibration.json` and the plots. `progress(done, total)` after
/// each stop.
pub fn calibrate_rig(
    rig: &mut Rig,
    operator: &mut dyn Operator,
    board: &BoardLayout,
    rotation: &RotationConfig,
    out: &Path,
    progress: &mut dyn FnMut(u32, u32),
) -> Result<Calibrated> {
    let board = board_from_layout(board)?;
    let frames = capture_rotation(rig, operator, rotation, progress)?;
    let run = calibrate_frames(
        &board,
        &rig.rgbd.intrinsics(),
        Some(&rig.still.intrinsics()),
        &frames,
        &AxisCheckConfig::default(),
    )?;
    let truth = rig.truth.clone();
    finish(out, run, truth.as_ref())
}

/// The same from the stops of a capture folder (the board lay on the turntable during it).
pub fn calibrate_capture(
    folder: &CaptureFolder,
    board: &BoardLayout,
    out: &Path,
) -> Result<Calibrated> {
    let board = board_from_layout(board)?;
    let frames = rotation_from_capture(folder)?;
    let run = calibrate_frames(
        &board,
        &folder.session.rgbd.intrinsics,
        Some(&folder.session.still.intrinsics),
        &frames,
        &AxisCheckConfig::default(),
    )?;
    let truth = folder.rig_truth()?;
    finish(out, run, truth.as_ref())
}

fn finish(out: &Path, run: CalibrationRun, truth: Option<&RigTruth>) -> Result<Calibrated> {
    let (calibration, written) = write_calibration(out, &run, truth)?;
    Ok(Calibrated {
        run,
        calibration,
        written,
    })
}
