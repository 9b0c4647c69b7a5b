//! Multi-resolution fusion (RefineNet, thesis figure 4.2): a 3 × 3 convolution on every input
//! path to one width, the coarser paths resized (bilinear) to the finest path's size, summed.
//! The coarse path brings what the object is, the fine one where its edges are.

use super::layers::{add_onnx, conv, conv_onnx, resize, resize_onnx, Value};
use super::onnx::GraphBuilder;
use crate::error::{Result, TrainError};
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct Fusion {
    /// One per input path, finest first.
    pub convs: Vec<Conv2d>,
}

impl Fusion {
    /// Fuses paths of `widths` (finest first) into `width` channels.
    pub fn new(widths: &[usize], width: usize, device: &Device) -> Self {
        Self {
            convs: widths
                .iter()
                .map(|&w| conv(w, width, 3, 1, false, device))
                .collect(),
        }
    }

    /// `paths` finest first; the output has the first path's size.
    pub fn forward(&self, paths: Vec<Tensor<4>>) -> Tensor<4> {
        let [_, _, h, w] = paths[0].dims();
        let mut sum: Option<Tensor<4>> = None;
        for (conv, x) in self.convs.iter().zip(paths) {
            let y = resize(conv.forward(x), [h, w]);
            sum = Some(match sum {
                Some(s) => s + y,
                None => y,
            });
        }
        sum.expect("a fusion has at least one path")
    }

    pub fn onnx(&self, g: &mut GraphBuilder, paths: &[Value]) -> Result<Value> {
        if paths.len() != self.convs.len() || paths.is_empty() {
            return Err(TrainError::invalid(
                "fusion",
                format!(
                    "{} paths for {} convolutions",
                    paths.len(),
                    self.convs.len()
                ),
            ));
        }
        let size = paths[0].size();
        let mut sum: Option<Value> = None;
        for (conv, x) in self.convs.iter().zip(paths) {
            let y = conv_onnx(g, conv, x)?;
            let y = resize_onnx(g, &y, size);
            sum = Some(match sum {
                Some(s) => add_onnx(g, &s, &y)?,
                None => y,
            });
        }
        Ok(sum.expect("checked non-empty"))
    }
}

#[cfg(test)]
mod tests {
    use super::super::parity::{assert_parity, random_input};
    use super::*;

    #[test]
    fn burn_and_tract_agree_on_odd_sizes() {
        let device = Device::flex();
        let fusion = Fusion::new(&[4, 6], 5, &device);
        // 15 × 20 from 8 × 10: the non-integer ratio of a 240-row frame at 1/16 and 1/32.
        let fine = random_input([2, 4, 15, 20], 3, &device);
        let coarse = random_input([2, 6, 8, 10], 4, &device);
        let out = fusion.forward(vec![fine.clone(), coarse.clone()]);
        assert_eq!(out.dims(), [2, 5, 15, 20]);
        assert_parity(&[fine, coarse], out, |g, xs| fusion.onnx(g, xs));
    }
}
