//! Running a written graph in tract and comparing it with burn: the check every block's test
//! makes, and the one `kreisel train seg` makes on the file it exports.

use super::layers::Value;
use super::onnx::{encode, GraphBuilder};
use crate::error::{Result, TrainError};
use burn::tensor::{Device, Distribution, Tensor};
use kreisel_models::onnx::{InputSpec, NetKind, NetMetadata};

/// The largest difference allowed between burn's and an ONNX runtime's outputs.
pub const TOLERANCE: f32 = 1e-4;

/// Runs the ONNX `bytes` in tract (optimised, as the runtime runs it) on `inputs` (values and
/// NCHW shapes, in the graph's input order); returns the first output's values and shape.
pub fn run_tract(bytes: &[u8], inputs: &[(&[f32], [usize; 4])]) -> Result<(Vec<f32>, Vec<usize>)> {
    use tract_onnx::prelude::*;
    let tract_err =
        |e: tract_onnx::prelude::TractError| TrainError::invalid("tract", format!("{e:#}"));
    let plan = tract_plan(bytes)?;
    let mut values = tvec!();
    for (data, shape) in inputs {
        let t = tract_onnx::prelude::Tensor::from_shape(shape, data).map_err(tract_err)?;
        values.push(TValue::from(t));
    }
    let out = plan.run(values).map_err(tract_err)?;
    let t = out[0].clone().into_tensor();
    let data = t
        .try_as_plain_ram()
        .map_err(tract_err)?
        .as_slice::<f32>()
        .map_err(tract_err)?
        .to_vec();
    Ok((data, t.shape().to_vec()))
}

/// The ONNX `bytes` optimised and made runnable in tract, as the runtime runs them.
pub fn tract_plan(bytes: &[u8]) -> Result<std::sync::Arc<tract_onnx::prelude::TypedSimplePlan>> {
    use tract_onnx::prelude::*;
    let tract_err =
        |e: tract_onnx::prelude::TractError| TrainError::invalid("tract", format!("{e:#}"));
    tract_onnx::onnx()
        .model_for_read(&mut std::io::Cursor::new(bytes))
        .map_err(tract_err)?
        .into_optimized()
        .map_err(tract_err)?
        .into_runnable()
        .map_err(tract_err)
}

/// The `metadata_props` of the ONNX `bytes` as tract reads them (`kreisel.kind`, …): the
/// runtime's own reader.
pub fn metadata_props(bytes: &[u8]) -> Result<std::collections::BTreeMap<String, String>> {
    Ok(kreisel_runtime::net::metadata_props(
        std::path::Path::new("<ONNX bytes>"),
        bytes,
    )?)
}

/// Largest absolute difference of two equally long slices (infinite when lengths differ or a
/// value is not finite).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() {
        return f32::INFINITY;
    }
    a.iter().zip(b).fold(0.0f32, |m, (x, y)| {
        let d = (x - y).abs();
        if d.is_nan() {
            f32::INFINITY
        } else {
            m.max(d)
        }
    })
}

/// A graph of `inputs` (the tensors' shapes) whose nodes `write` adds, its result the output;
/// the encoded model.
pub fn graph_of(
    inputs: &[[usize; 4]],
    write: impl FnOnce(&mut GraphBuilder, &[Value]) -> Result<Value>,
) -> Result<(Vec<u8>, [usize; 4])> {
    let mut g = GraphBuilder::new();
    let values: Vec<Value> = inputs
        .iter()
        .enumerate()
        .map(|(i, dims)| {
            let dims_i64: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
            Value::new(g.input(&format!("x{i}"), &dims_i64), *dims)
        })
        .collect();
    let out = write(&mut g, &values)?;
    g.rename(&out.name, "y");
    let dims_i64: Vec<i64> = out.dims.iter().map(|&d| d as i64).collect();
    g.output("y", &dims_i64);
    let meta = NetMetadata {
        kind: NetKind::Segmentation,
        classes: vec!["background".into()],
        input: InputSpec {
            width: 8,
            height: 8,
            ..InputSpec::default()
        },
        coarse_logits: None,
        pose: None,
    };
    Ok((encode(&g.finish("block", &meta)), out.dims))
}

/// Test helper: `burn_out` (burn's forward of `inputs`) against tract on the graph `write`
/// makes; panics with the difference when they disagree by more than [`TOLERANCE`] times the
/// largest output magnitude (at least 1).
pub fn assert_parity(
    inputs: &[Tensor<4>],
    burn_out: Tensor<4>,
    write: impl FnOnce(&mut GraphBuilder, &[Value]) -> Result<Value>,
) {
    let shapes: Vec<[usize; 4]> = inputs.iter().map(|t| t.dims()).collect();
    let (bytes, dims) = graph_of(&shapes, write).expect("the block writes its graph");
    assert_eq!(dims, burn_out.dims(), "the graph's output shape is burn's");
    let data: Vec<Vec<f32>> = inputs
        .iter()
        .map(|t| super::layers::values(t.clone(), "input").unwrap())
        .collect();
    let feed: Vec<(&[f32], [usize; 4])> = data.iter().map(|d| d.as_slice()).zip(shapes).collect();
    let (tract, shape) = run_tract(&bytes, &feed).expect("tract runs the block");
    assert_eq!(shape, dims.to_vec());
    let burn = super::layers::values(burn_out, "output").unwrap();
    let diff = max_abs_diff(&burn, &tract);
    // Untrained blocks can put out large values: f32 rounding grows with them.
    let scale = burn.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    assert!(
        diff <= TOLERANCE * scale,
        "burn and tract differ by {diff} (largest output {scale})"
    );
    assert!(
        burn.iter().any(|v| v.abs() > 1e-3),
        "the output is not all zero"
    );
}

/// A seeded standard-normal input of `dims`.
pub fn random_input(dims: [usize; 4], seed: u64, device: &Device) -> Tensor<4> {
    device.seed(seed);
    Tensor::random(dims, Distribution::Normal(0.0, 1.0), device)
}
