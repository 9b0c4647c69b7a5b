//! # kreisel-runtime
//!
//! The robot's runtime: loads the trainer's ONNX files with tract and turns an RGB-D frame into
//! per-object masks and 6D poses. It links `kreisel-hal` and `kreisel-models` only:
//! never the simulator, the capture-side calibration or the trainer (`tests/lean.rs` checks the
//! dependency tree).
//!
//! - [`net`]: a network file loaded into tract, checked against the `kreisel-models` contract;
//! - [`resample`]: the colour frame scaled and normalised into the input tensor;
//! - [`labels`]: argmax (uninformed or informed) and labels at the frame's size;
//! - [`snap`]: label edges snapped to the depth edges;
//! - [`instances`]: connected components per class, observed depth per instance;
//! - [`pose`]: the pose net, the crop of an instance and its `camera_from_object`;
//! - [`refine`]: ICP of the model points against the observed depth (optional);
//! - [`complete`]: masks completed from the refined poses where the depth agrees (or is missing);
//! - [`kdtree`]: nearest neighbours among 3-D points (kiddo);
//! - [`perception`]: the whole pipeline, [`Perception::run`] → [`Detections`];
//! - [`input`]: frames from image files (`CAMERA.json`) and capture folders;
//! - [`overlay`]: the picture of a result.
//!
//! The binary `kreisel-perceive` runs it over image files and capture folders and measures
//! each stage (`src/bin/kreisel-perceive.rs` documents its output files).

pub mod complete;
pub mod error;
pub mod input;
pub mod instances;
pub mod kdtree;
pub mod labels;
pub mod net;
pub mod overlay;
pub mod perception;
pub mod pose;
pub mod refine;
pub mod resample;
pub mod snap;

pub use error::{Result, RuntimeError};
pub use perception::{Detection, Detections, Perception, PoseStatus, RunOptions, StageTimes};
