//! Residual convolution unit (RefineNet, thesis figure 4.2): `x + conv(relu(conv(relu(x))))`
//! with two 3 × 3 convolutions that keep the width. It fine-tunes a path's features for the
//! segmentation task without losing what the backbone computed.

use super::layers::{add_onnx, conv, conv_onnx, conv_residual, relu_onnx, Value};
use super::onnx::GraphBuilder;
use crate::error::Result;
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct Rcu {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
}

impl Rcu {
    pub fn new(width: usize, device: &Device) -> Self {
        Self {
            conv1: conv(width, width, 3, 1, true, device),
            conv2: conv_residual(width, width, device),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.conv1.forward(relu(x.clone()));
        let y = self.conv2.forward(relu(y));
        x + y
    }

    pub fn onnx(&self, g: &mut GraphBuilder, x: &Value) -> Result<Value> {
        let y = relu_onnx(g, x);
        let y = conv_onnx(g, &self.conv1, &y)?;
        let y = relu_onnx(g, &y);
        let y = conv_onnx(g, &self.conv2, &y)?;
        add_onnx(g, x, &y)
    }
}

#[cfg(test)]
mod tests {
    use super::super::parity::{assert_parity, random_input};
    use super::*;

    #[test]
    fn burn_and_tract_agree() {
        let device = Device::flex();
        let rcu = Rcu::new(8, &device);
        let x = random_input([2, 8, 9, 13], 1, &device);
        let y = rcu.forward(x.clone());
        assert_parity(std::slice::from_ref(&x), y, |g, xs| rcu.onnx(g, &xs[0]));
    }
}
