//! The networks. Each block of the segmentation net is its own file holding both its burn
//! forward (what is trained) and its ONNX nodes (what is exported), side by side, with a test
//! that runs both on one input and compares them ([`parity`]):
//!
//! - [`layers`]: convolution, batch norm, ReLU, add, resize, max pool — burn and ONNX;
//! - [`backbone`]: the residual backbone in torchvision's ResNet layout;
//! - [`rcu`], [`fusion`], [`crp`]: residual conv unit, multi-resolution fusion, chained
//!   residual pooling (thesis figure 4.2); [`refine`]: the RefineNet block made of them;
//! - [`seg`]: the whole segmentation net and its export;
//! - [`pose`]: the pose head (thesis figure 5.1) and the pose graph (the segmentation net's
//!   features of a crop, then the head);
//! - [`onnx`]: the ONNX writer the blocks write with.

pub mod backbone;
pub mod crp;
pub mod fusion;
pub mod layers;
pub mod onnx;
pub mod parity;
pub mod pose;
pub mod rcu;
pub mod refine;
pub mod seg;
