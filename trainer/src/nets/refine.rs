//! A RefineNet block (thesis figure 4.2, Lin et al. 2017): each input path gets an adapting
//! 3 × 3 convolution to the block's width and residual convolution units, the paths are fused
//! ([`super::fusion`]; a block with one path skips it), chained residual pooling
//! ([`super::crp`]) adds context, and one more residual unit ends the block.

use super::crp::Crp;
use super::fusion::Fusion;
use super::layers::{conv, conv_onnx, Value};
use super::onnx::GraphBuilder;
use super::rcu::Rcu;
use crate::error::{Result, TrainError};
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct RefinePath {
    pub adapt: Conv2d,
    pub rcus: Vec<Rcu>,
}

impl RefinePath {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = self.adapt.forward(x);
        for rcu in &self.rcus {
            x = rcu.forward(x);
        }
        x
    }

    fn onnx(&self, g: &mut GraphBuilder, x: &Value) -> Result<Value> {
        let mut x = conv_onnx(g, &self.adapt, x)?;
        for rcu in &self.rcus {
            x = rcu.onnx(g, &x)?;
        }
        Ok(x)
    }
}

#[derive(Module, Debug)]
pub struct RefineBlock {
    /// Finest first.
    pub paths: Vec<RefinePath>,
    pub fusion: Option<Fusion>,
    pub crp: Crp,
    pub out: Rcu,
}

impl RefineBlock {
    /// A block over inputs of `inputs` channels (finest first) of `width` channels, with
    /// `rcus` residual units per path and `crp_stages` pooling stages.
    pub fn new(
        inputs: &[usize],
        width: usize,
        rcus: usize,
        crp_stages: usize,
        device: &Device,
    ) -> Self {
        let paths = inputs
            .iter()
            .map(|&c| RefinePath {
                adapt: conv(c, width, 3, 1, false, device),
                rcus: (0..rcus).map(|_| Rcu::new(width, device)).collect(),
            })
            .collect::<Vec<_>>();
        let fusion =
            (inputs.len() > 1).then(|| Fusion::new(&vec![width; inputs.len()], width, device));
        Self {
            paths,
            fusion,
            crp: Crp::new(width, crp_stages, device),
            out: Rcu::new(width, device),
        }
    }

    /// `inputs` finest first; the output has the finest input's size.
    pub fn forward(&self, inputs: Vec<Tensor<4>>) -> Tensor<4> {
        let paths: Vec<Tensor<4>> = self
            .paths
            .iter()
            .zip(inputs)
            .map(|(p, x)| p.forward(x))
            .collect();
        let fused = match &self.fusion {
            Some(f) => f.forward(paths),
            None => paths.into_iter().next().expect("one path"),
        };
        self.out.forward(self.crp.forward(fused))
    }

    pub fn onnx(&self, g: &mut GraphBuilder, inputs: &[Value]) -> Result<Value> {
        if inputs.len() != self.paths.len() {
            return Err(TrainError::invalid(
                "refine block",
                format!("{} inputs for {} paths", inputs.len(), self.paths.len()),
            ));
        }
        let paths = self
            .paths
            .iter()
            .zip(inputs)
            .map(|(p, x)| p.onnx(g, x))
            .collect::<Result<Vec<_>>>()?;
        let fused = match &self.fusion {
            Some(f) => f.onnx(g, &paths)?,
            None => paths.into_iter().next().expect("one path"),
        };
        let pooled = self.crp.onnx(g, &fused)?;
        self.out.onnx(g, &pooled)
    }
}

#[cfg(test)]
mod tests {
    use super::super::parity::{assert_parity, random_input};
    use super::*;

    #[test]
    fn burn_and_tract_agree_with_two_paths() {
        let device = Device::flex();
        let block = RefineBlock::new(&[5, 7], 6, 2, 2, &device);
        let fine = random_input([1, 5, 12, 16], 5, &device);
        let coarse = random_input([1, 7, 6, 8], 6, &device);
        let out = block.forward(vec![fine.clone(), coarse.clone()]);
        assert_parity(&[fine, coarse], out, |g, xs| block.onnx(g, xs));
    }

    #[test]
    fn burn_and_tract_agree_with_one_path() {
        let device = Device::flex();
        let block = RefineBlock::new(&[9], 4, 1, 1, &device);
        let x = random_input([2, 9, 5, 7], 7, &device);
        let y = block.forward(vec![x.clone()]);
        assert_parity(std::slice::from_ref(&x), y, |g, xs| block.onnx(g, xs));
    }
}
