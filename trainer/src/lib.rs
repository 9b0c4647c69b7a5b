//! # kreisel-trainer
//!
//! The offline trainer: background subtraction, view alignment, synthetic scene generation,
//! the segmentation and pose networks, their training and ONNX export.
//!
//! - [`mask`]: object masks of a capture by background subtraction with the turntable's
//!   rotation handled (thesis 3.1.2).
//! - [`align`]: the views of a capture in one object frame: kinematics within a sequence,
//!   global registration + point-to-plane ICP between sequences (thesis 3.1.3).
//! - [`object_model`]: the object model folder built from one capture.
//! - [`nets`]: the networks (RefineNet-style segmentation, the thesis's pose CNN) and the ONNX
//!   writer they export with.
//! - [`synth`]: synthetic segmentation scenes and pose samples from object models (thesis
//!   3.1.4).
//! - [`train`]: training the segmentation and pose nets on them.
//! - [`memory`]: the C allocator's settings a training process wants.
//! - [`eval`]: the runtime scored on freshly rendered bin scenes (`kreisel eval`).

pub mod align;
pub mod error;
pub mod eval;
pub mod mask;
pub mod memory;
pub mod nets;
pub mod object_model;
pub mod synth;
pub mod train;
