//! # kreisel-models
//!
//! The contract between trainer and runtime:
//!
//! - [`classes`]: class lists (`classes.json`, label values);
//! - [`symmetry`]: object symmetry and the canonical pose targets over it;
//! - [`pose`]: the pose network's crop encoding and targets (what the trainer's synthetic data
//!   and the runtime's crops must agree on bit for bit);
//! - [`onnx`]: the network files' tensor names, metadata keys (`kreisel.coarse_logits`: where
//!   the runtime may cut a segmentation graph) and input normalisation.
//!
//! The shipped default networks (`models/zoo/`) arrive with the training.

pub mod classes;
pub mod onnx;
pub mod pose;
pub mod symmetry;
