//! The capture folder: what a capture session (`kreisel-capture`) writes and every later stage
//! reads (the trainer, the runtime's capture-folder input).
//!
//! ```text
//! DIR/
//!   session.json               what was asked (object, sequences, stops, seed, max dt, devices,
//!                              intrinsics of both cameras); written first, checked on resume
//!   background/                the background frame (no object)
//!     rgb.png depth.png still.jpg frame.json
//!   seq_00/stop_000/           one matched pair per stop
//!     rgb.png                  SR300 colour, 8-bit RGB
//!     depth.png                SR300 depth registered to colour, 16-bit, × depth_scale_m = metres
//!     still.jpg                the DSLR still as downloaded
//!     frame.json               written last: angle, timestamps, dt ([`FrameRecord`])
//!   ground_truth/              simulated rigs only: never input to a later stage, only a yardstick
//!     rig.json                 true camera_from_base of both cameras ([`RigTruth`])
//!     background/…, seq_00/stop_000/
//!       truth.json             true poses and turntable angle ([`TruthRecord`])
//!       mask.png still_mask.png   exact object masks (255 = object)
//!       labels.png still_labels.png  exact labels (0 none, 1 object, 2 turntable, 3 tags, 4 backdrop)
//!   calibration/               the calibration the poses come from: calibration.json (a copy
//!                              of `--calibration FILE`, or made by a calibration turn of the
//!                              empty turntable at the start), rgbd_axis.png, still_axis.png
//!   capture.json               written when the capture is complete ([`CaptureSummary`])
//!   mask_settings.json         optional, the operator's: mask threshold and shape (written by
//!                              `kreisel console`; format in kreisel-trainer's `mask::settings`)
//!   alignment_overrides.json   optional, the operator's: sequence transforms (the console;
//!                              format in kreisel-trainer's `align::Overrides`)
//! ```
//!
//! Every file is written atomically, and a stop's `frame.json` is written after its images and
//! ground truth: a stop is captured exactly when its `frame.json` exists. A capture killed or
//! interrupted by an unplugged device resumes by re-running the same command: stops with a
//! `frame.json` are kept, the rest are shot (a pause, `CaptureConfig::interrupt` in
//! kreisel-capture, is such an interruption on purpose). A finished capture, or one made with other
//! settings, is never overwritten without `--force`.

//! The capture folder's records and its reading and validation.

use crate::clock::TimeNs;
use crate::device::DeviceInfo;
use crate::error::{HalError, Result};
use crate::fsutil::read_json;
use crate::geometry::{Intrinsics, PoseRecord};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Version of the capture folder format this code writes.
pub const CAPTURE_FORMAT_VERSION: u32 = 1;

/// `session.json`: what the capture was asked to do, and with what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionRecord {
    pub format_version: u32,
    /// The object's name: the class name later stages use (`--name`, else the object file's
    /// `name` or the mesh file's stem, else the name the operator gave).
    pub object: String,
    /// What the simulated object was loaded from (an object file or mesh path), when not a
    /// procedural name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_source: Option<String>,
    /// Problems met loading the object that did not stop the capture (a missing material
    /// library or texture: rendered with the material's colour or a default one).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    pub sequences: u32,
    pub stops: u32,
    /// Pairs further apart than this are discarded, milliseconds.
    pub max_dt_ms: f64,
    /// Seed of the simulated rig, if simulated.
    pub seed: Option<u64>,
    pub simulated: bool,
    pub rgbd: CameraRecord,
    pub still: CameraRecord,
    pub turntable: DeviceInfo,
    /// Metres per depth unit of `depth.png`.
    pub depth_scale_m: f64,
}

/// A camera as recorded in `session.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraRecord {
    pub device: DeviceInfo,
    pub intrinsics: Intrinsics,
}

/// `frame.json` of one stop (or of the background).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Sequence index, `None` for the background.
    pub sequence: Option<u32>,
    /// Stop index within the sequence (0 for the background).
    pub stop: u32,
    /// The angle the turntable asked for, degrees.
    pub commanded_angle_deg: f64,
    /// The angle the turntable reported having reached, degrees. What later stages use.
    pub turntable_angle_deg: f64,
    pub rgbd: RgbdTimes,
    pub still: StillTimes,
    /// `rgbd.host_time_ns − still.host_time_ns`, milliseconds.
    pub dt_ms: f64,
    /// Stills shot at this stop and discarded (no RGB-D frame within max dt) before this one.
    pub discarded_before: u32,
}

/// Timestamps and identity of the RGB-D frame of a pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RgbdTimes {
    pub frame_number: u64,
    pub device_time_ns: TimeNs,
    pub host_time_ns: TimeNs,
}

/// Timestamps and identity of the still of a pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StillTimes {
    pub file_name: String,
    pub width: u32,
    pub height: u32,
    pub device_time_ns: Option<TimeNs>,
    pub host_trigger_ns: TimeNs,
    pub host_downloaded_ns: TimeNs,
    pub host_time_ns: TimeNs,
}

/// `ground_truth/rig.json`: the simulated rig's true camera placement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigTruth {
    pub rgbd_from_base: PoseRecord,
    pub still_from_base: PoseRecord,
    /// Intrinsics the simulator really rendered with.
    pub rgbd_intrinsics: Intrinsics,
    pub still_intrinsics: Intrinsics,
}

/// `ground_truth/…/truth.json` of one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthRecord {
    /// The angle the platter really had at the RGB-D exposure, degrees.
    pub turntable_angle_deg: f64,
    /// True object pose in the RGB-D camera; `None` for the background.
    pub rgbd_from_object: Option<PoseRecord>,
    /// True object pose in the still camera; `None` for the background.
    pub still_from_object: Option<PoseRecord>,
    /// True pose of the object on the platter for this sequence.
    pub turntable_from_object: Option<PoseRecord>,
}

/// `capture.json`: the summary of a finished capture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptureSummary {
    pub format_version: u32,
    pub object: String,
    pub sequences: u32,
    pub stops: u32,
    /// Stops captured (each one matched pair), plus the background pair.
    pub matched_pairs: u32,
    /// Stills discarded because no RGB-D frame was within `max_dt_ms`.
    pub discarded_pairs: u32,
    pub max_dt_ms: f64,
    /// The largest |dt| of a kept pair, milliseconds.
    pub max_kept_dt_ms: f64,
    /// Stops already on disk when this run started (resumed capture), else 0.
    pub resumed_stops: u32,
    /// Time the capture took on the rig's clock (simulated time on the simulated rig), seconds.
    pub rig_duration_s: f64,
    pub has_ground_truth: bool,
}

/// The folder of one stop, relative to the capture folder.
pub fn stop_dir(sequence: u32, stop: u32) -> PathBuf {
    PathBuf::from(format!("seq_{sequence:02}")).join(format!("stop_{stop:03}"))
}

/// The background's folder, relative to the capture folder.
pub fn background_dir() -> PathBuf {
    PathBuf::from("background")
}

/// A capture folder opened for reading.
#[derive(Debug, Clone)]
pub struct CaptureFolder {
    pub root: PathBuf,
    pub session: SessionRecord,
}

/// One stop as read back.
#[derive(Debug, Clone)]
pub struct StoredFrame {
    pub dir: PathBuf,
    pub record: FrameRecord,
}

impl CaptureFolder {
    /// Opens a capture folder, checking `session.json`.
    pub fn open(root: &Path) -> Result<Self> {
        let path = root.join("session.json");
        if !path.exists() {
            return Err(HalError::Capture {
                path: root.to_path_buf(),
                reason: "no session.json: not a capture folder".into(),
            });
        }
        let session: SessionRecord = read_json(&path)?;
        if session.format_version != CAPTURE_FORMAT_VERSION {
            return Err(HalError::bad_file(
                &path,
                format!(
                    "format_version {} (this build reads {CAPTURE_FORMAT_VERSION})",
                    session.format_version
                ),
            ));
        }
        session
            .rgbd
            .intrinsics
            .validate()
            .map_err(|e| HalError::bad_file(&path, format!("rgbd: {e}")))?;
        session
            .still
            .intrinsics
            .validate()
            .map_err(|e| HalError::bad_file(&path, format!("still: {e}")))?;
        Ok(CaptureFolder {
            root: root.to_path_buf(),
            session,
        })
    }

    /// Whether `capture.json` exists (the capture finished).
    pub fn is_complete(&self) -> bool {
        self.root.join("capture.json").exists()
    }

    /// The summary of a finished capture.
    pub fn summary(&self) -> Result<CaptureSummary> {
        read_json(&self.root.join("capture.json"))
    }

    /// The background frame's record, if captured.
    pub fn background(&self) -> Result<Option<StoredFrame>> {
        self.read_frame(&background_dir())
    }

    /// The record of one stop, if captured.
    pub fn frame(&self, sequence: u32, stop: u32) -> Result<Option<StoredFrame>> {
        self.read_frame(&stop_dir(sequence, stop))
    }

    fn read_frame(&self, rel: &Path) -> Result<Option<StoredFrame>> {
        let dir = self.root.join(rel);
        let path = dir.join("frame.json");
        if !path.exists() {
            return Ok(None);
        }
        let record: FrameRecord = read_json(&path)?;
        for f in ["rgb.png", "depth.png", "still.jpg"] {
            if !dir.join(f).is_file() {
                return Err(HalError::bad_file(
                    &path,
                    format!("frame recorded but `{f}` is missing beside it"),
                ));
            }
        }
        Ok(Some(StoredFrame { dir, record }))
    }

    /// Every captured stop in order, sequence-major.
    pub fn frames(&self) -> Result<Vec<StoredFrame>> {
        let mut out = Vec::new();
        for s in 0..self.session.sequences {
            for m in 0..self.session.stops {
                if let Some(f) = self.frame(s, m)? {
                    out.push(f);
                }
            }
        }
        Ok(out)
    }

    /// Whether the folder holds simulator ground truth.
    pub fn has_ground_truth(&self) -> bool {
        self.root.join("ground_truth").join("rig.json").is_file()
    }

    /// The ground truth of one stop (simulated captures only).
    pub fn truth(&self, sequence: u32, stop: u32) -> Result<Option<TruthRecord>> {
        let p = self
            .root
            .join("ground_truth")
            .join(stop_dir(sequence, stop))
            .join("truth.json");
        if !p.exists() {
            return Ok(None);
        }
        read_json(&p).map(Some)
    }

    /// The simulated rig's true camera placement.
    pub fn rig_truth(&self) -> Result<Option<RigTruth>> {
        let p = self.root.join("ground_truth").join("rig.json");
        if !p.exists() {
            return Ok(None);
        }
        read_json(&p).map(Some)
    }
}
