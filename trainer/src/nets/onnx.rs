//! Writing ONNX files: the graph builder every network block writes its nodes with.
//!
//! burn has no ONNX exporter, so the trainer writes the protobuf itself, with the prost types
//! that `tract-onnx` exposes (`tract_onnx::pb`; depending on them rather than on a copy of the
//! generated code). Files are opset [`kreisel_models::onnx::OPSET`], IR version 8 (the newest
//! that copy of the schema knows), fixed shapes, weights as initializers, and the metadata of
//! [`kreisel_models::onnx::NetMetadata`].
//!
//! The proto copy is proto3: zero values (`keepdims = 0`, say) are not written, which tract,
//! onnxruntime and the ONNX checker all read as the value 0; every attribute's `type` is set,
//! as IR ≥ 3 requires. The operator conventions that keep burn and ONNX in agreement:
//! - `Conv`: weights `[out, in / groups, kh, kw]`, `pads` as `[top, left, bottom, right]`;
//! - `BatchNormalization`: inference form (running mean and variance), epsilon as trained;
//! - `Resize` with `sizes` (never `scales`: non-integer ratios round differently), `nearest`
//!   with `asymmetric` + `floor` (tract's fast path), `linear` with `half_pixel` or
//!   `align_corners` as the layer was trained.

use crate::error::{Result, TrainError};
use kreisel_models::onnx::{NetMetadata, OPSET};
use prost::Message;
use std::path::Path;
use tract_onnx::pb;

/// ONNX's element type for f32 tensors.
const FLOAT: i32 = 1;
/// ONNX's element type for i64 tensors.
const INT64: i32 = 7;
/// The IR version written (the newest the schema copy in tract-onnx knows).
pub const IR_VERSION: i64 = 8;

/// How `Resize` interpolates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResizeMode {
    /// Nearest neighbour, `asymmetric` coordinates, `floor` (PyTorch's and burn's nearest).
    Nearest,
    /// Bilinear, `half_pixel` coordinates (`align_corners = false`).
    LinearHalfPixel,
    /// Bilinear, `align_corners` coordinates (burn's default bilinear).
    LinearAlignCorners,
}

/// A graph under construction: nodes in execution order, initializers, one input, outputs.
#[derive(Debug, Default)]
pub struct GraphBuilder {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
    inputs: Vec<pb::ValueInfoProto>,
    outputs: Vec<pb::ValueInfoProto>,
    counter: usize,
}

fn value_info(name: &str, shape: &[i64]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    pb::ValueInfoProto {
        name: name.to_string(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: FLOAT,
                shape: Some(pb::TensorShapeProto {
                    dim: shape
                        .iter()
                        .map(|&d| Dimension {
                            value: Some(Value::DimValue(d)),
                            ..Dimension::default()
                        })
                        .collect(),
                }),
            })),
            ..pb::TypeProto::default()
        }),
        ..pb::ValueInfoProto::default()
    }
}

/// An integer attribute.
pub fn attr_int(name: &str, value: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: value,
        ..pb::AttributeProto::default()
    }
}

/// A list-of-integers attribute.
pub fn attr_ints(name: &str, values: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: values.to_vec(),
        ..pb::AttributeProto::default()
    }
}

/// A float attribute.
pub fn attr_float(name: &str, value: f32) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Float as i32,
        f: value,
        ..pb::AttributeProto::default()
    }
}

/// A string attribute.
pub fn attr_string(name: &str, value: &str) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::String as i32,
        s: value.as_bytes().to_vec(),
        ..pb::AttributeProto::default()
    }
}

impl GraphBuilder {
    /// An empty graph.
    pub fn new() -> Self {
        Self::default()
    }

    fn fresh(&mut self, prefix: &str) -> String {
        self.counter += 1;
        format!("{prefix}_{}", self.counter)
    }

    /// Declares the graph input `name` of fixed `shape` (f32); returns its name.
    pub fn input(&mut self, name: &str, shape: &[i64]) -> String {
        self.inputs.push(value_info(name, shape));
        name.to_string()
    }

    /// Adds an f32 initializer (a weight) of `dims`; returns its name. Errors when the data does
    /// not fill the shape.
    pub fn weight(&mut self, prefix: &str, dims: &[i64], data: &[f32]) -> Result<String> {
        let count: i64 = dims.iter().product();
        if dims.iter().any(|&d| d < 0) || count as usize != data.len() {
            return Err(TrainError::invalid(
                prefix,
                format!("{} values for a {dims:?} tensor", data.len()),
            ));
        }
        let name = self.fresh(prefix);
        self.initializers.push(pb::TensorProto {
            name: name.clone(),
            dims: dims.to_vec(),
            data_type: FLOAT,
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..pb::TensorProto::default()
        });
        Ok(name)
    }

    /// Adds an i64 initializer (shapes, sizes); returns its name.
    pub fn ints(&mut self, prefix: &str, data: &[i64]) -> String {
        let name = self.fresh(prefix);
        self.initializers.push(pb::TensorProto {
            name: name.clone(),
            dims: vec![data.len() as i64],
            data_type: INT64,
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..pb::TensorProto::default()
        });
        name
    }

    /// Adds a node with one output; returns the output's name. An empty input name stands for
    /// an omitted optional input.
    pub fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        attributes: Vec<pb::AttributeProto>,
    ) -> String {
        let output = self.fresh(&op.to_ascii_lowercase());
        self.nodes.push(pb::NodeProto {
            name: output.clone(),
            op_type: op.to_string(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.clone()],
            attribute: attributes,
            ..pb::NodeProto::default()
        });
        output
    }

    /// `Conv` with weights `[out, in / groups, kh, kw]`, optional bias, `stride`, `pads` as
    /// `[top, left, bottom, right]` and `groups`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv(
        &mut self,
        x: &str,
        weight_dims: [i64; 4],
        weight: &[f32],
        bias: Option<&[f32]>,
        stride: [i64; 2],
        pads: [i64; 4],
        groups: i64,
    ) -> Result<String> {
        let w = self.weight("conv_w", &weight_dims, weight)?;
        let b = match bias {
            Some(b) => Some(self.weight("conv_b", &[weight_dims[0]], b)?),
            None => None,
        };
        let mut inputs = vec![x, w.as_str()];
        if let Some(b) = &b {
            inputs.push(b);
        }
        Ok(self.node(
            "Conv",
            &inputs,
            vec![
                attr_ints("kernel_shape", &weight_dims[2..]),
                attr_ints("strides", &stride),
                attr_ints("pads", &pads),
                attr_ints("dilations", &[1, 1]),
                attr_int("group", groups),
            ],
        ))
    }

    /// `BatchNormalization` in its inference form.
    pub fn batch_norm(
        &mut self,
        x: &str,
        gamma: &[f32],
        beta: &[f32],
        mean: &[f32],
        var: &[f32],
        epsilon: f32,
    ) -> Result<String> {
        let c = [gamma.len() as i64];
        let g = self.weight("bn_gamma", &c, gamma)?;
        let b = self.weight("bn_beta", &c, beta)?;
        let m = self.weight("bn_mean", &c, mean)?;
        let v = self.weight("bn_var", &c, var)?;
        Ok(self.node(
            "BatchNormalization",
            &[x, &g, &b, &m, &v],
            vec![attr_float("epsilon", epsilon)],
        ))
    }

    /// `Relu`.
    pub fn relu(&mut self, x: &str) -> String {
        self.node("Relu", &[x], vec![])
    }

    /// `Add` (elementwise, same shapes).
    pub fn add(&mut self, a: &str, b: &str) -> String {
        self.node("Add", &[a, b], vec![])
    }

    /// `MaxPool` with a square `kernel`, `stride` and `pads` (`[top, left, bottom, right]`).
    pub fn max_pool(&mut self, x: &str, kernel: i64, stride: i64, pads: [i64; 4]) -> String {
        self.node(
            "MaxPool",
            &[x],
            vec![
                attr_ints("kernel_shape", &[kernel, kernel]),
                attr_ints("strides", &[stride, stride]),
                attr_ints("pads", &pads),
            ],
        )
    }

    /// `MaxPool` with a `[kh, kw]` kernel, stride 1 and `pads` (`[top, left, bottom, right]`).
    pub fn max_pool_rect(&mut self, x: &str, kernel: [i64; 2], pads: [i64; 4]) -> String {
        self.node(
            "MaxPool",
            &[x],
            vec![
                attr_ints("kernel_shape", &kernel),
                attr_ints("strides", &[1, 1]),
                attr_ints("pads", &pads),
            ],
        )
    }

    /// `Resize` to the full output shape `sizes` (`[n, c, h, w]`).
    pub fn resize(&mut self, x: &str, sizes: [i64; 4], mode: ResizeMode) -> String {
        let sizes = self.ints("resize_sizes", &sizes);
        let attributes = match mode {
            ResizeMode::Nearest => vec![
                attr_string("mode", "nearest"),
                attr_string("coordinate_transformation_mode", "asymmetric"),
                attr_string("nearest_mode", "floor"),
            ],
            ResizeMode::LinearHalfPixel => vec![
                attr_string("mode", "linear"),
                attr_string("coordinate_transformation_mode", "half_pixel"),
            ],
            ResizeMode::LinearAlignCorners => vec![
                attr_string("mode", "linear"),
                attr_string("coordinate_transformation_mode", "align_corners"),
            ],
        };
        // Inputs: X, roi (omitted), scales (omitted), sizes.
        self.node("Resize", &[x, "", "", &sizes], attributes)
    }

    /// Renames the value `from` (a node output) to `to`, e.g. to give the graph output its
    /// contract name.
    pub fn rename(&mut self, from: &str, to: &str) {
        for n in &mut self.nodes {
            for v in n.output.iter_mut().chain(n.input.iter_mut()) {
                if v == from {
                    *v = to.to_string();
                }
            }
        }
    }

    /// The first input of the last node added (e.g. the tensor a final `Resize` scales).
    pub fn input_of_last_node(&self) -> Option<String> {
        self.nodes.last().and_then(|n| n.input.first()).cloned()
    }

    /// Declares `name` a graph output of `shape` (f32).
    pub fn output(&mut self, name: &str, shape: &[i64]) {
        self.outputs.push(value_info(name, shape));
    }

    /// The model: this graph, opset [`OPSET`], IR [`IR_VERSION`], `metadata` as
    /// `metadata_props`.
    pub fn finish(self, graph_name: &str, metadata: &NetMetadata) -> pb::ModelProto {
        pb::ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![pb::OperatorSetIdProto {
                domain: String::new(),
                version: OPSET,
            }],
            producer_name: "kreisel-trainer".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            graph: Some(pb::GraphProto {
                name: graph_name.to_string(),
                node: self.nodes,
                initializer: self.initializers,
                input: self.inputs,
                output: self.outputs,
                ..pb::GraphProto::default()
            }),
            metadata_props: metadata
                .to_props()
                .into_iter()
                .map(|(key, value)| pb::StringStringEntryProto { key, value })
                .collect(),
            ..pb::ModelProto::default()
        }
    }
}

/// The model's bytes.
pub fn encode(model: &pb::ModelProto) -> Vec<u8> {
    model.encode_to_vec()
}

/// Writes the model to `path` atomically.
pub fn write_model(path: &Path, model: &pb::ModelProto) -> Result<()> {
    Ok(kreisel_hal::fsutil::write_atomic(path, &encode(model))?)
}
