//! The trainer's integration tests, one module per stage (alignment, masks, synthesis, the
//! segmentation and pose trainers, the ONNX writer and its peers), each fed with what the stage
//! before it really produces.
//!
//! One test binary instead of one per file, so the stages' tests share the two cores and the
//! crate links one binary. Run one module with `cargo test --workspace --test stages seg_train::`
//! (`--workspace`, not `-p kreisel-trainer`: selecting the trainer alone resolves burn's features
//! differently, and cargo rebuilds burn's whole stack for it).

mod align;
mod backbone_weights;
mod batch_norm;
mod common;
mod conv_grad;
mod masks;
mod object_symmetry;
mod onnx_writer;
mod peer;
mod pool_grad;
mod pose_train;
mod resize_grad;
mod seg_export;
mod seg_train;
mod synth_bop;
mod synth_pose;
mod synth_seg;
