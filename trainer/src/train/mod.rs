//! Training the networks on a dataset folder of `kreisel train synth`: the data loader
//! ([`data`]), metrics ([`metrics`]), checkpoints ([`checkpoint`]), the learning-curve PNG
//! ([`curves`]) and the segmentation trainer ([`seg`]); `crate::eval` scores the exported nets
//! through the runtime on freshly rendered bin scenes.

pub mod checkpoint;
pub mod curves;
pub mod data;
pub mod metrics;
pub mod seg;
