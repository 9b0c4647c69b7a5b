//! # kreisel-trainer
//!
//! The offline trainer: background subtraction, view alignment, synthetic scene generation,
//! the segmentation and pose networks, training and ONNX export. Its capabilities arrive with
//! the object-model, synthetic-data and training issues; this crate is laid now so the
//! workspace has its final shape.

pub mod align;
