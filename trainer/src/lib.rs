//! # kreisel-trainer
//!
//! The offline trainer: background subtraction, view alignment, synthetic scene generation,
//! the segmentation and pose networks, training and ONNX export. Its capabilities arrive with
//! the object-model, synthetic-data and training issues.
//!
//! - [`mask`]: object masks of a capture by background subtraction with the turntable's
//!   rotation handled (thesis 3.1.2).

pub mod mask;
