//! Training the networks on a dataset folder of `kreisel train synth`: the data loader
//! ([`data`]), metrics ([`metrics`]), checkpoints ([`checkpoint`]), the learning-curve PNG
//! ([`curves`]), the segmentation trainer ([`seg`]) and the pose trainer ([`pose`], on the
//! feature cache and loader of [`pose_data`]); `crate::eval` scores the exported nets through
//! the runtime on freshly rendered bin scenes.

pub mod checkpoint;
pub mod curves;
pub mod data;
pub mod metrics;
pub mod pose;
pub mod pose_data;
pub mod pose_experiments;
pub mod seg;
