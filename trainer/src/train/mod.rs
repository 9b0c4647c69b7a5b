//! Training the networks on a dataset folder of `kreisel train synth`: the data loader
//! ([`data`]), metrics ([`metrics`]), checkpoints ([`checkpoint`]), the learning-curve PNG
//! ([`curves`]), the segmentation trainer ([`seg`]) and its evaluation on freshly rendered bin
//! scenes ([`bins`]).

pub mod bins;
pub mod checkpoint;
pub mod curves;
pub mod data;
pub mod metrics;
pub mod seg;
