//! # kreisel-runtime
//!
//! The robot's runtime: loads the trainer's ONNX files with tract and turns an RGB-D frame into
//! per-object masks and 6D poses. Its capabilities arrive with the runtime issue; this crate is
//! laid now so the workspace has its final shape.
