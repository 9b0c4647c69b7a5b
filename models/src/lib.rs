//! # kreisel-models
//!
//! The contract between trainer and runtime: class lists, the pose encoding and the input
//! encoding of the pose network's crops (what the trainer's synthetic data and the runtime's
//! crops must agree on bit for bit), and — once the networks land — ONNX
//! input/output names, metadata keys, normalisation and the shipped default models; and the
//! object symmetry both sides canonicalise poses over ([`symmetry`]).

pub mod classes;
pub mod pose;
pub mod symmetry;
