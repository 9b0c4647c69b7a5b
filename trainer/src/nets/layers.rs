//! The layers every block is made of, each with its burn construction and forward and the ONNX
//! nodes that compute the same thing (the mapping of `nets::onnx`'s module docs): convolutions
//! with explicit padding, batch norm in its inference form, ReLU, residual add, bilinear
//! resizing with half-pixel centres, and the stride-1 max pool of chained residual pooling.
//!
//! A [`Value`] is a tensor of the ONNX graph under construction with its (fixed) NCHW shape,
//! so that a block can size what it writes (`Resize` takes `sizes`).

use super::onnx::{GraphBuilder, ResizeMode};
use crate::error::{Result, TrainError};
use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer, PaddingConfig2d};
use burn::tensor::module::{interpolate, max_pool2d};
use burn::tensor::ops::{InterpolateMode, InterpolateOptions, MaxPoolOptions};
use burn::tensor::{Device, Tensor};

/// A value of the graph being written: its name and its NCHW shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Value {
    pub name: String,
    pub dims: [usize; 4],
}

impl Value {
    pub fn new(name: impl Into<String>, dims: [usize; 4]) -> Self {
        Self {
            name: name.into(),
            dims,
        }
    }

    /// Spatial size `[height, width]`.
    pub fn size(&self) -> [usize; 2] {
        [self.dims[2], self.dims[3]]
    }

    fn with(&self, name: String, dims: [usize; 4]) -> Self {
        Self { name, dims }
    }
}

/// The values of a tensor, row-major, for writing as an initializer.
pub fn values<const D: usize>(tensor: Tensor<D>, what: &str) -> Result<Vec<f32>> {
    tensor
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| TrainError::invalid(what, format!("cannot read the tensor: {e:?}")))
}

/// A `kernel × kernel` convolution, `stride`, padded by `kernel / 2` on every side (so a
/// stride-1 convolution keeps the size), He-initialised as torchvision does for ResNets.
pub fn conv(
    channels_in: usize,
    channels_out: usize,
    kernel: usize,
    stride: usize,
    bias: bool,
    device: &Device,
) -> Conv2d {
    conv_with_gain(channels_in, channels_out, kernel, stride, bias, 1.0, device)
}

/// The last convolution of a residual branch (residual units, pooling stages): initialised
/// at a fifth of He's scale, so that each branch starts close to the identity and the
/// un-normalised RefineNet sums keep the scale of their input (Goyal et al. 2017 start such
/// branches at zero; a small scale keeps every weight's gradient alive from the first step).
pub fn conv_residual(channels_in: usize, channels_out: usize, device: &Device) -> Conv2d {
    conv_with_gain(channels_in, channels_out, 3, 1, false, 0.2, device)
}

/// [`conv`] with He's scale times `gain`.
pub fn conv_with_gain(
    channels_in: usize,
    channels_out: usize,
    kernel: usize,
    stride: usize,
    bias: bool,
    gain: f64,
    device: &Device,
) -> Conv2d {
    let p = kernel / 2;
    Conv2dConfig::new([channels_in, channels_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(bias)
        .with_initializer(Initializer::KaimingNormal {
            gain: gain * std::f64::consts::SQRT_2,
            fan_out_only: true,
        })
        .init(device)
}

/// Batch norm over `channels` (PyTorch's defaults: epsilon 1e-5, momentum 0.1).
pub fn batch_norm(channels: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(channels).init(device)
}

/// Output size of a convolution or pooling along one axis.
fn out_len(len: usize, kernel: usize, stride: usize, pad_begin: usize, pad_end: usize) -> usize {
    (len + pad_begin + pad_end).saturating_sub(kernel) / stride + 1
}

/// The `Conv` node of a burn convolution.
pub fn conv_onnx(g: &mut GraphBuilder, conv: &Conv2d, x: &Value) -> Result<Value> {
    let PaddingConfig2d::Explicit(top, left, bottom, right) = conv.padding else {
        return Err(TrainError::invalid(
            "conv.padding",
            "only explicit padding is exported",
        ));
    };
    if conv.dilation != [1, 1] {
        return Err(TrainError::invalid(
            "conv.dilation",
            "only dilation 1 is exported",
        ));
    }
    let [o, i, kh, kw] = conv.weight.dims();
    if i * conv.groups != x.dims[1] {
        return Err(TrainError::invalid(
            "conv",
            format!(
                "{} input channels for a {:?} weight",
                x.dims[1],
                [o, i, kh, kw]
            ),
        ));
    }
    let weight = values(conv.weight.val(), "conv.weight")?;
    let bias = match &conv.bias {
        Some(b) => Some(values(b.val(), "conv.bias")?),
        None => None,
    };
    let name = g.conv(
        &x.name,
        [o as i64, i as i64, kh as i64, kw as i64],
        &weight,
        bias.as_deref(),
        [conv.stride[0] as i64, conv.stride[1] as i64],
        [top as i64, left as i64, bottom as i64, right as i64],
        conv.groups as i64,
    )?;
    let h = out_len(x.dims[2], kh, conv.stride[0], top, bottom);
    let w = out_len(x.dims[3], kw, conv.stride[1], left, right);
    Ok(x.with(name, [x.dims[0], o, h, w]))
}

/// How batch norms compute in a forward pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchNormMode {
    /// burn's own: batch statistics while training (updating the running ones), running
    /// statistics in inference.
    Burn,
    /// Always the running statistics, which stay as they are; only the scale and shift train
    /// ("frozen" batch norm: fine-tuning a trained net on small batches of other images, whose
    /// statistics would otherwise move every feature the next layers were trained on).
    Frozen,
}

/// `bn` on `x` as `mode` says.
pub fn batch_norm_forward(bn: &BatchNorm, x: Tensor<4>, mode: BatchNormMode) -> Tensor<4> {
    match mode {
        BatchNormMode::Burn => bn.forward(x),
        BatchNormMode::Frozen => {
            let c = bn.gamma.dims()[0];
            let scale = bn.gamma.val() / (bn.running_var.value() + bn.epsilon).sqrt();
            let shift = bn.beta.val() - bn.running_mean.value() * scale.clone();
            x * scale.reshape([1, c, 1, 1]) + shift.reshape([1, c, 1, 1])
        }
    }
}

/// The `BatchNormalization` node of a burn batch norm (its running statistics).
pub fn batch_norm_onnx(g: &mut GraphBuilder, bn: &BatchNorm, x: &Value) -> Result<Value> {
    let name = g.batch_norm(
        &x.name,
        &values(bn.gamma.val(), "bn.gamma")?,
        &values(bn.beta.val(), "bn.beta")?,
        &values(bn.running_mean.value(), "bn.running_mean")?,
        &values(bn.running_var.value(), "bn.running_var")?,
        bn.epsilon as f32,
    )?;
    Ok(x.with(name, x.dims))
}

/// `Relu`.
pub fn relu_onnx(g: &mut GraphBuilder, x: &Value) -> Value {
    x.with(g.relu(&x.name), x.dims)
}

/// `Add` of two values of one shape.
pub fn add_onnx(g: &mut GraphBuilder, a: &Value, b: &Value) -> Result<Value> {
    if a.dims != b.dims {
        return Err(TrainError::invalid(
            "add",
            format!("shapes {:?} and {:?} differ", a.dims, b.dims),
        ));
    }
    Ok(a.with(g.add(&a.name, &b.name), a.dims))
}

/// Bilinear resize to `size` (`[height, width]`) with half-pixel centres (PyTorch's
/// `align_corners = False`); the identity when the size is already right.
pub fn resize(x: Tensor<4>, size: [usize; 2]) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    if [h, w] == size {
        return x;
    }
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Bilinear)
            .with_align_corners(false)
            .with_output_size(size),
    )
}

/// The `Resize` node of [`resize`].
pub fn resize_onnx(g: &mut GraphBuilder, x: &Value, size: [usize; 2]) -> Value {
    if x.size() == size {
        return x.clone();
    }
    let dims = [x.dims[0], x.dims[1], size[0], size[1]];
    let name = g.resize(&x.name, dims.map(|d| d as i64), ResizeMode::LinearHalfPixel);
    x.with(name, dims)
}

/// Max pool over `kernel × kernel` (odd) windows with stride 1, padded to keep the size:
/// chained residual pooling's pooling. A square max is the max of row maxima, so it runs as a
/// `1 × kernel` then a `kernel × 1` pool: the same values for `2k` instead of `k²` comparisons
/// (burn's CPU pooling, backward included, costs in proportion to the window).
pub fn pool_same(x: Tensor<4>, kernel: usize) -> Tensor<4> {
    let p = kernel / 2;
    let rows = max_pool2d(
        x,
        MaxPoolOptions::new([1, kernel])
            .with_stride([1, 1])
            .with_padding_pairs([(0, 0), (p, p)]),
    );
    max_pool2d(
        rows,
        MaxPoolOptions::new([kernel, 1])
            .with_stride([1, 1])
            .with_padding_pairs([(p, p), (0, 0)]),
    )
}

/// The two `MaxPool` nodes of [`pool_same`].
pub fn pool_same_onnx(g: &mut GraphBuilder, x: &Value, kernel: usize) -> Value {
    let p = (kernel / 2) as i64;
    let k = kernel as i64;
    let rows = g.max_pool_rect(&x.name, [1, k], [0, p, 0, p]);
    x.with(g.max_pool_rect(&rows, [k, 1], [p, 0, p, 0]), x.dims)
}

/// Max pool `kernel`, `stride`, symmetric `pad` (the ResNet stem's 3 / 2 / 1).
pub fn max_pool(x: Tensor<4>, kernel: usize, stride: usize, pad: usize) -> Tensor<4> {
    max_pool2d(
        x,
        MaxPoolOptions::new([kernel, kernel])
            .with_stride([stride, stride])
            .with_padding([pad, pad]),
    )
}

/// The `MaxPool` node of [`max_pool`].
pub fn max_pool_onnx(
    g: &mut GraphBuilder,
    x: &Value,
    kernel: usize,
    stride: usize,
    pad: usize,
) -> Value {
    let p = pad as i64;
    let name = g.max_pool(&x.name, kernel as i64, stride as i64, [p, p, p, p]);
    let h = out_len(x.dims[2], kernel, stride, pad, pad);
    let w = out_len(x.dims[3], kernel, stride, pad, pad);
    x.with(name, [x.dims[0], x.dims[1], h, w])
}

/// A parameter replaced by `tensor` (detached: a leaf of the new graph), keeping its id.
pub fn replace_param<const D: usize>(
    param: &Param<Tensor<D>>,
    tensor: Tensor<D>,
) -> Param<Tensor<D>> {
    let mut p = Param::from_tensor(tensor.detach());
    p.id = param.id;
    p
}

#[cfg(test)]
mod tests {
    use super::super::parity::{max_abs_diff, random_input};
    use super::*;
    use burn::module::RunningState;

    fn trained_bn(device: &Device) -> BatchNorm {
        let mut bn = batch_norm(3, device);
        bn.running_mean = RunningState::new(Tensor::from_floats([0.5, -1.0, 2.0], device));
        bn.running_var = RunningState::new(Tensor::from_floats([0.25, 4.0, 1.5], device));
        bn.gamma = Param::from_tensor(Tensor::from_floats([1.5, 0.5, -2.0], device));
        bn.beta = Param::from_tensor(Tensor::from_floats([0.1, -0.3, 0.7], device));
        bn
    }

    #[test]
    fn frozen_batch_norm_is_the_inference_form_and_keeps_its_statistics() {
        let infer = Device::flex();
        let x = random_input([2, 3, 4, 5], 3, &infer);
        let bn = trained_bn(&infer);
        let inference = values(bn.forward(x.clone()), "burn").unwrap();
        let frozen = values(
            batch_norm_forward(&bn, x.clone(), BatchNormMode::Frozen),
            "frozen",
        )
        .unwrap();
        assert!(max_abs_diff(&inference, &frozen) < 1e-5);
        // While training: the same values (not the batch's statistics), the running statistics
        // untouched, and the scale still learns.
        let train = infer.clone().autodiff();
        let bn = trained_bn(&train);
        let xt = Tensor::<4>::from_data(x.to_data(), &train);
        let y = batch_norm_forward(&bn, xt.clone(), BatchNormMode::Frozen);
        assert!(max_abs_diff(&values(y.clone(), "y").unwrap(), &inference) < 1e-5);
        let grads = y.sum().backward();
        assert!(bn.gamma.val().grad(&grads).is_some());
        let mean = values(bn.running_mean.value(), "mean").unwrap();
        assert_eq!(mean, vec![0.5, -1.0, 2.0]);
        let batch = values(bn.forward(xt), "batch").unwrap();
        assert!(
            max_abs_diff(&batch, &inference) > 0.1,
            "burn's training form differs"
        );
    }
}
