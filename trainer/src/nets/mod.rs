//! The networks: for now the ONNX writer ([`onnx`]) their blocks write themselves with. The
//! segmentation net (RefineNet blocks, each with its burn forward and its ONNX nodes side by
//! side) and the pose net land here next.

pub mod onnx;
