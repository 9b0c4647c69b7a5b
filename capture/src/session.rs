//! Running a capture session.

use crate::calibration::format::Calibration;
use crate::calibration::rotation::{calibrate_rig, RotationConfig};
use crate::shoot::{shoot_pair, Pair, Shooting, DEFAULT_ATTEMPTS};
use kreisel_hal::board::BoardLayout;
use kreisel_hal::capture::{
    background_dir, stop_dir, CameraRecord, CaptureFolder, CaptureSummary, FrameRecord, RgbdTimes,
    SessionRecord, StillTimes, TruthRecord, CAPTURE_FORMAT_VERSION,
};
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::frame::FrameTruth;
use kreisel_hal::fsutil::{write_atomic, write_json_atomic, write_png_atomic};
use kreisel_hal::geometry::PoseRecord;
use kreisel_hal::rig::{Operator, Rig};
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// What a capture is asked to do.
#[derive(Debug, Clone)]
pub struct CaptureConfig {
    /// Object name recorded in the folder (the class name later stages use).
    pub object: String,
    /// What the simulated object was loaded from (object file or mesh path), recorded as
    /// `object_source`; `None` for a procedural object recorded under its own name or a real
    /// rig (a procedural object under another class name records its procedural name).
    pub object_source: Option<String>,
    /// Problems met loading the object that did not stop the capture, recorded in
    /// `session.json`.
    pub warnings: Vec<String>,
    /// Placements of the object (faces up).
    pub sequences: u32,
    /// Turntable stops per placement, evenly spaced over a full turn.
    pub stops: u32,
    /// Pairs further apart than this are discarded.
    pub max_dt: Duration,
    /// Wait after the turntable reports standing still, before shooting.
    pub settle: Duration,
    /// Shots per stop before giving up on a stop whose stills never match.
    pub attempts_per_stop: u32,
    /// Overwrite an existing capture.
    pub force: bool,
    /// Seed of the simulated rig (recorded), if simulated.
    pub seed: Option<u64>,
    /// Where the calibration the poses come from is taken from.
    pub calibration: CalibrationSource,
    /// Set by another thread to stop the capture before its next stop (a pause): the stops
    /// already on disk stay, [`run_capture`] returns [`HalError::Interrupted`], and running it
    /// again resumes. `None`: the capture runs to its end.
    pub interrupt: Option<Arc<AtomicBool>>,
}

/// Where a capture's calibration comes from. Whichever it is, the capture folder keeps a copy
/// (`calibration/calibration.json`), so every capture carries the calibration of its poses.
#[derive(Debug, Clone, Default)]
pub enum CalibrationSource {
    /// None: the capture has no calibration (later stages refuse to make poses from it).
    #[default]
    None,
    /// A file written by `kreisel rig calibrate`.
    File(PathBuf),
    /// Calibrate first: one turn of the empty turntable, the tags of `board` detected.
    Turn {
        board: BoardLayout,
        rotation: RotationConfig,
    },
}

impl Default for CaptureConfig {
    fn default() -> Self {
        CaptureConfig {
            object: String::new(),
            object_source: None,
            warnings: Vec::new(),
            sequences: 2,
            stops: 20,
            max_dt: Duration::from_millis(20),
            settle: Duration::from_millis(300),
            attempts_per_stop: DEFAULT_ATTEMPTS,
            force: false,
            seed: None,
            calibration: CalibrationSource::None,
            interrupt: None,
        }
    }
}

impl CaptureConfig {
    /// How each stop's pair is shot.
    pub fn shooting(&self) -> Shooting {
        Shooting {
            max_dt: self.max_dt,
            attempts: self.attempts_per_stop,
        }
    }
}

/// What a running capture reports.
#[derive(Debug, Clone)]
pub enum Progress {
    /// The calibration turn: `done` of `total` stops.
    Calibrating { done: u32, total: u32 },
    /// The capture starts: `done` of `total` stops are already on disk.
    Started { total: u32, done: u32 },
    /// A sequence starts (the operator has placed the object).
    Sequence { sequence: u32 },
    /// A stop was captured.
    Stop {
        sequence: u32,
        stop: u32,
        dt_ms: f64,
        discarded: u32,
    },
}

/// Runs a capture into `out` (see the module docs for the folder), resuming one that was
/// interrupted.
pub fn run_capture(
    rig: &mut Rig,
    operator: &mut dyn Operator,
    config: &CaptureConfig,
    out: &Path,
    progress: &mut dyn FnMut(&Progress),
) -> Result<CaptureSummary> {
    validate(config)?;
    let session = SessionRecord {
        format_version: CAPTURE_FORMAT_VERSION,
        object: config.object.clone(),
        object_source: config.object_source.clone(),
        warnings: config.warnings.clone(),
        sequences: config.sequences,
        stops: config.stops,
        max_dt_ms: config.max_dt.as_secs_f64() * 1e3,
        seed: config.seed,
        simulated: rig.truth.is_some(),
        rgbd: CameraRecord {
            device: rig.rgbd.info(),
            intrinsics: rig.rgbd.intrinsics(),
        },
        still: CameraRecord {
            device: rig.still.info(),
            intrinsics: rig.still.intrinsics(),
        },
        turntable: rig.turntable.info(),
        depth_scale_m: rig.rgbd.depth_scale_m(),
    };
    prepare_folder(out, &session, config.force)?;

    let folder = CaptureFolder::open(out)?;
    let total = config.sequences * config.stops;
    let done_before = folder.frames()?.len() as u32;
    progress(&Progress::Started {
        total,
        done: done_before,
    });
    if let Some(truth) = &rig.truth {
        write_json_atomic(&out.join("ground_truth").join("rig.json"), truth)?;
    }

    let started_ns = rig.clock.now_ns();
    ensure_calibration(rig, operator, config, out, progress)?;
    rig.turntable.home()?;
    rig.rgbd.start()?;

    if folder.background()?.is_none() {
        operator.clear_turntable()?;
        let reached = rig.turntable.rotate_to(0.0)?;
        rig.clock.sleep(config.settle);
        let (pair, discarded) = shoot_pair(rig, &config.shooting(), "background")?;
        write_pair(
            out,
            &background_dir(),
            None,
            0,
            0.0,
            reached,
            &pair,
            discarded,
        )?;
    }

    for sequence in 0..config.sequences {
        let missing: Vec<u32> = (0..config.stops)
            .filter(|&m| !out.join(stop_dir(sequence, m)).join("frame.json").exists())
            .collect();
        if missing.is_empty() {
            continue;
        }
        let resuming = missing.len() < config.stops as usize;
        operator.place_object(sequence, resuming)?;
        progress(&Progress::Sequence { sequence });
        for stop in missing {
            if config
                .interrupt
                .as_ref()
                .is_some_and(|f| f.load(Ordering::SeqCst))
            {
                rig.rgbd.stop()?;
                return Err(HalError::Interrupted {
                    what: format!("capture into {}", out.display()),
                    done: CaptureFolder::open(out)?.frames()?.len() as u32,
                    total,
                });
            }
            let commanded = TAU * stop as f64 / config.stops as f64;
            let reached = rig.turntable.rotate_to(commanded)?;
            rig.clock.sleep(config.settle);
            let what = format!("sequence {sequence} stop {stop}");
            let (pair, discarded) = shoot_pair(rig, &config.shooting(), &what)?;
            write_pair(
                out,
                &stop_dir(sequence, stop),
                Some(sequence),
                stop,
                commanded,
                reached,
                &pair,
                discarded,
            )?;
            progress(&Progress::Stop {
                sequence,
                stop,
                dt_ms: pair.dt_ns as f64 / 1e6,
                discarded,
            });
        }
    }
    rig.rgbd.stop()?;

    // The summary is recomputed from what is on disk, so a resumed capture counts everything.
    let folder = CaptureFolder::open(out)?;
    let mut records: Vec<FrameRecord> = folder.frames()?.into_iter().map(|f| f.record).collect();
    if let Some(bg) = folder.background()? {
        records.push(bg.record);
    }
    let summary = CaptureSummary {
        format_version: CAPTURE_FORMAT_VERSION,
        object: config.object.clone(),
        sequences: config.sequences,
        stops: config.stops,
        matched_pairs: records.len() as u32,
        discarded_pairs: records.iter().map(|r| r.discarded_before).sum(),
        max_dt_ms: session.max_dt_ms,
        max_kept_dt_ms: records.iter().map(|r| r.dt_ms.abs()).fold(0.0, f64::max),
        resumed_stops: done_before,
        rig_duration_s: (rig.clock.now_ns() - started_ns) as f64 / 1e9,
        has_ground_truth: rig.truth.is_some(),
    };
    write_json_atomic(&out.join("capture.json"), &summary)?;
    Ok(summary)
}

/// Puts the capture's calibration into `out/calibration/` unless it is there already (a
/// resumed capture keeps the calibration it started with).
fn ensure_calibration(
    rig: &mut Rig,
    operator: &mut dyn Operator,
    config: &CaptureConfig,
    out: &Path,
    progress: &mut dyn FnMut(&Progress),
) -> Result<()> {
    let dir = out.join("calibration");
    let path = dir.join("calibration.json");
    if path.exists() {
        Calibration::load(&path)?;
        return Ok(());
    }
    match &config.calibration {
        CalibrationSource::None => Ok(()),
        CalibrationSource::File(source) => {
            let calibration = Calibration::load(source)?;
            let rgbd = rig.rgbd.intrinsics();
            if calibration.rgbd.intrinsics.width != rgbd.width
                || calibration.rgbd.intrinsics.height != rgbd.height
            {
                return Err(HalError::bad_file(
                    source,
                    format!(
                        "rgbd.intrinsics are for {}×{} images, the camera delivers {}×{}",
                        calibration.rgbd.intrinsics.width,
                        calibration.rgbd.intrinsics.height,
                        rgbd.width,
                        rgbd.height
                    ),
                ));
            }
            calibration.save(&path)
        }
        CalibrationSource::Turn { board, rotation } => {
            calibrate_rig(rig, operator, board, rotation, &dir, &mut |done, total| {
                progress(&Progress::Calibrating { done, total })
            })?;
            Ok(())
        }
    }
}

fn validate(config: &CaptureConfig) -> Result<()> {
    if config.sequences == 0 || config.sequences > 99 {
        return Err(HalError::invalid(
            "sequences",
            format!("{} is not in 1..=99", config.sequences),
        ));
    }
    if config.stops == 0 || config.stops > 999 {
        return Err(HalError::invalid(
            "stops",
            format!("{} is not in 1..=999", config.stops),
        ));
    }
    if config.attempts_per_stop == 0 {
        return Err(HalError::invalid("attempts_per_stop", "must be at least 1"));
    }
    if config.max_dt.is_zero() {
        return Err(HalError::invalid("max_dt", "must be positive"));
    }
    Ok(())
}

/// Makes `out` ready: new, resumable (same settings, unfinished), or refused.
fn prepare_folder(out: &Path, session: &SessionRecord, force: bool) -> Result<()> {
    let session_path = out.join("session.json");
    let capture_err = |reason: String| HalError::Capture {
        path: out.to_path_buf(),
        reason,
    };
    if out.exists() && !out.is_dir() {
        return Err(capture_err("exists and is not a folder".into()));
    }
    let non_empty = out.is_dir()
        && std::fs::read_dir(out)
            .map_err(|e| HalError::file("read folder", out, e))?
            .next()
            .is_some();
    if non_empty && force {
        std::fs::remove_dir_all(out).map_err(|e| HalError::file("remove (--force)", out, e))?;
    } else if non_empty {
        if !session_path.exists() {
            return Err(capture_err(
                "folder is not empty and holds no capture; choose another folder or pass --force"
                    .into(),
            ));
        }
        let existing = CaptureFolder::open(out)?;
        if existing.is_complete() {
            return Err(capture_err(
                "a finished capture is already here; pass --force to overwrite it".into(),
            ));
        }
        if let Some(field) = differing_field(&existing.session, session) {
            return Err(capture_err(format!(
                "an unfinished capture with a different `{field}` is here; run it with the same \
                 settings to resume, or pass --force to start over"
            )));
        }
        remove_temp_files(out)?;
        return Ok(());
    }
    std::fs::create_dir_all(out).map_err(|e| HalError::file("create folder", out, e))?;
    write_json_atomic(&session_path, session)
}

/// The first field of `session.json` that a resume would change.
fn differing_field(old: &SessionRecord, new: &SessionRecord) -> Option<&'static str> {
    let checks: [(&'static str, bool); 10] = [
        ("object", old.object == new.object),
        ("object_source", old.object_source == new.object_source),
        ("sequences", old.sequences == new.sequences),
        ("stops", old.stops == new.stops),
        ("max_dt_ms", old.max_dt_ms == new.max_dt_ms),
        ("seed", old.seed == new.seed),
        ("simulated", old.simulated == new.simulated),
        (
            "rgbd.intrinsics",
            old.rgbd.intrinsics == new.rgbd.intrinsics,
        ),
        (
            "still.intrinsics",
            old.still.intrinsics == new.still.intrinsics,
        ),
        ("depth_scale_m", old.depth_scale_m == new.depth_scale_m),
    ];
    checks.iter().find(|(_, same)| !same).map(|(f, _)| *f)
}

/// Removes temp files an interrupted atomic write may have left (`.name.PID.tmp`).
fn remove_temp_files(dir: &Path) -> Result<()> {
    let entries = std::fs::read_dir(dir).map_err(|e| HalError::file("read folder", dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| HalError::file("read folder", dir, e))?;
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().to_string();
        if path.is_dir() {
            remove_temp_files(&path)?;
        } else if name.starts_with('.') && name.ends_with(".tmp") {
            std::fs::remove_file(&path)
                .map_err(|e| HalError::file("remove temp file", &path, e))?;
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn write_pair(
    out: &Path,
    rel: &Path,
    sequence: Option<u32>,
    stop: u32,
    commanded_rad: f64,
    reached_rad: f64,
    pair: &Pair,
    discarded: u32,
) -> Result<()> {
    let dir = out.join(rel);
    write_png_atomic(&dir.join("rgb.png"), &pair.rgbd.colour)?;
    write_png_atomic(&dir.join("depth.png"), &pair.rgbd.depth)?;
    write_atomic(&dir.join("still.jpg"), &pair.still.jpeg)?;
    if let Some(truth) = &pair.rgbd.truth {
        let truth_dir = out.join("ground_truth").join(rel);
        write_truth(&truth_dir, truth, pair.still.truth.as_deref())?;
    }
    let record = FrameRecord {
        sequence,
        stop,
        commanded_angle_deg: commanded_rad.to_degrees(),
        turntable_angle_deg: reached_rad.to_degrees(),
        rgbd: RgbdTimes {
            frame_number: pair.rgbd.frame_number,
            device_time_ns: pair.rgbd.device_time_ns,
            host_time_ns: pair.rgbd.host_time_ns,
        },
        still: StillTimes {
            file_name: pair.still.file_name.clone(),
            width: pair.still.width,
            height: pair.still.height,
            device_time_ns: pair.still.device_time_ns,
            host_trigger_ns: pair.still.host_trigger_ns,
            host_downloaded_ns: pair.still.host_downloaded_ns,
            host_time_ns: pair.still.host_time_ns,
        },
        dt_ms: pair.dt_ns as f64 / 1e6,
        discarded_before: discarded,
    };
    // Last: its presence marks the stop as captured.
    write_json_atomic(&dir.join("frame.json"), &record)
}

fn write_truth(dir: &Path, rgbd: &FrameTruth, still: Option<&FrameTruth>) -> Result<()> {
    write_png_atomic(&dir.join("mask.png"), &rgbd.mask)?;
    write_png_atomic(&dir.join("labels.png"), &rgbd.labels)?;
    if let Some(s) = still {
        write_png_atomic(&dir.join("still_mask.png"), &s.mask)?;
        write_png_atomic(&dir.join("still_labels.png"), &s.labels)?;
    }
    let record = TruthRecord {
        turntable_angle_deg: rgbd.turntable_angle_rad.to_degrees(),
        rgbd_from_object: rgbd.camera_from_object.as_ref().map(PoseRecord::from),
        still_from_object: still
            .and_then(|s| s.camera_from_object.as_ref())
            .map(PoseRecord::from),
        turntable_from_object: rgbd
            .camera_from_object
            .as_ref()
            .map(|c| {
                let turntable_from_base = nalgebra::Isometry3::rotation(
                    nalgebra::Vector3::z() * -rgbd.turntable_angle_rad,
                );
                turntable_from_base * rgbd.camera_from_base.inverse() * c
            })
            .as_ref()
            .map(PoseRecord::from),
    };
    write_json_atomic(&dir.join("truth.json"), &record)
}
