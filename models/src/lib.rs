//! # kreisel-models
//!
//! The contract between trainer and runtime (ONNX input/output names, metadata keys,
//! normalisation, class lists, pose encoding) and the shipped default models. Filled by the
//! training and runtime issues; laid now so the workspace has its final shape.
