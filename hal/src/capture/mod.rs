//! Capture sessions (thesis 3.1.1) and the capture folder every later stage reads.
//!
//! A session captures a background frame with no object on the turntable, then `sequences`
//! placements of the object (a different face up each time) × `stops` turntable angles. At every
//! stop the RGB-D stream and a DSLR still are matched by timestamp ([`crate::sync`]); a still with
//! no RGB-D frame close enough is discarded, counted, and the stop is shot again.
//!
//! # The capture folder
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
//! ```
//!
//! Every file is written atomically, and a stop's `frame.json` is written after its images and
//! ground truth: a stop is captured exactly when its `frame.json` exists. A capture killed or
//! interrupted by an unplugged device resumes by re-running the same command: stops with a
//! `frame.json` are kept, the rest are shot. A finished capture, or one made with other
//! settings, is never overwritten without `--force`.

mod folder;
pub(crate) mod session;

pub use folder::*;
pub use session::*;
