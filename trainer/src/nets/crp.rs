//! Chained residual pooling (RefineNet, thesis figure 4.2): after a ReLU, a chain of
//! `5 × 5` stride-1 max pools each followed by a 3 × 3 convolution; every stage's output is
//! added to the running sum. It gathers context from a growing neighbourhood (the background
//! around an object) and lets the network weigh it.

use super::layers::{
    add_onnx, conv_onnx, conv_residual, pool_same, pool_same_onnx, relu_onnx, Value,
};
use super::onnx::GraphBuilder;
use crate::error::Result;
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// The pooling window of every stage.
pub const POOL: usize = 5;

#[derive(Module, Debug)]
pub struct Crp {
    pub convs: Vec<Conv2d>,
}

impl Crp {
    pub fn new(width: usize, stages: usize, device: &Device) -> Self {
        Self {
            convs: (0..stages)
                .map(|_| conv_residual(width, width, device))
                .collect(),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut sum = relu(x);
        let mut path = sum.clone();
        for conv in &self.convs {
            path = conv.forward(pool_same(path, POOL));
            sum = sum + path.clone();
        }
        sum
    }

    pub fn onnx(&self, g: &mut GraphBuilder, x: &Value) -> Result<Value> {
        let mut sum = relu_onnx(g, x);
        let mut path = sum.clone();
        for conv in &self.convs {
            let pooled = pool_same_onnx(g, &path, POOL);
            path = conv_onnx(g, conv, &pooled)?;
            sum = add_onnx(g, &sum, &path)?;
        }
        Ok(sum)
    }
}

#[cfg(test)]
mod tests {
    use super::super::parity::{assert_parity, random_input};
    use super::*;

    #[test]
    fn burn_and_tract_agree() {
        let device = Device::flex();
        let crp = Crp::new(6, 2, &device);
        // Negative values too: the ReLU and the pooling's padding must agree.
        let x = random_input([1, 6, 11, 7], 2, &device);
        let y = crp.forward(x.clone());
        assert_parity(std::slice::from_ref(&x), y, |g, xs| crp.onnx(g, &xs[0]));
    }
}
