//! The residual backbone: a ResNet of basic blocks (He et al. 2016) in torchvision's layout
//! (`conv1`, `bn1`, `layer1` … `layer4`, each a list of blocks with `conv1`, `bn1`, `conv2`,
//! `bn2` and an optional `downsample`), with its width and depth configurable. The thesis used
//! an ImageNet-trained ResNet; [`Backbone::load_torchvision`] reads such weights from a
//! torchvision `.pth` or safetensors file when the configuration matches (ResNet-18:
//! widths 64 / 128 / 256 / 512, depths 2 / 2 / 2 / 2). The light default is sized for two CPU
//! cores and trained from scratch on the synthetic scenes.
//!
//! It returns the features at 1/4, 1/8, 1/16 and 1/32 of the input for the RefineNet blocks.

use super::layers::{
    add_onnx, batch_norm, batch_norm_forward, batch_norm_onnx, conv, conv_onnx, max_pool,
    max_pool_onnx, relu_onnx, BatchNormMode, Value,
};
use super::onnx::GraphBuilder;
use crate::error::{Result, TrainError};
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::BatchNorm;
use burn::store::{ModuleSnapshot, PyTorchToBurnAdapter, PytorchStore, SafetensorsStore};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Width and depth of the backbone.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BackboneConfig {
    /// Kernel of the stem convolution (7 in torchvision's ResNets).
    pub stem_kernel: usize,
    /// Channels of `layer1` … `layer4` (the stem has `widths[0]`).
    pub widths: [usize; 4],
    /// Basic blocks in `layer1` … `layer4`.
    pub depths: [usize; 4],
}

impl BackboneConfig {
    /// torchvision's ResNet-18.
    pub fn resnet18() -> Self {
        Self {
            stem_kernel: 7,
            widths: [64, 128, 256, 512],
            depths: [2, 2, 2, 2],
        }
    }

    /// The light default for two CPU cores: a 3 × 3 stem (burn's CPU convolution with three
    /// input channels costs in proportion to the kernel area, and the 7 × 7 stem alone took
    /// 14 % of a training step).
    pub fn light() -> Self {
        Self {
            stem_kernel: 3,
            widths: [16, 32, 64, 128],
            depths: [1, 1, 1, 1],
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.stem_kernel.is_multiple_of(2) || self.stem_kernel > 11 {
            return Err(TrainError::invalid(
                "backbone.stem_kernel",
                "must be odd and at most 11",
            ));
        }
        if self.widths.iter().any(|&w| w == 0 || w > 2048)
            || self.depths.iter().any(|&d| d == 0 || d > 16)
        {
            return Err(TrainError::invalid(
                "backbone",
                "widths must be 1 ..= 2048 and depths 1 ..= 16",
            ));
        }
        Ok(())
    }
}

/// The 1 × 1 strided projection of a block that changes width or size (torchvision's
/// `downsample.0` / `downsample.1`).
#[derive(Module, Debug)]
pub struct Downsample {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

/// A basic block: two 3 × 3 convolutions with batch norm, the input added back.
#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub downsample: Option<Downsample>,
}

impl BasicBlock {
    pub fn new(channels_in: usize, channels_out: usize, stride: usize, device: &Device) -> Self {
        let downsample = (stride != 1 || channels_in != channels_out).then(|| Downsample {
            conv: conv(channels_in, channels_out, 1, stride, false, device),
            bn: batch_norm(channels_out, device),
        });
        Self {
            conv1: conv(channels_in, channels_out, 3, stride, false, device),
            bn1: batch_norm(channels_out, device),
            conv2: conv(channels_out, channels_out, 3, 1, false, device),
            bn2: batch_norm(channels_out, device),
            downsample,
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_with(x, BatchNormMode::Burn)
    }

    /// [`BasicBlock::forward`] with its batch norms in `mode`.
    pub fn forward_with(&self, x: Tensor<4>, mode: BatchNormMode) -> Tensor<4> {
        let y = relu(batch_norm_forward(
            &self.bn1,
            self.conv1.forward(x.clone()),
            mode,
        ));
        let y = batch_norm_forward(&self.bn2, self.conv2.forward(y), mode);
        let skip = match &self.downsample {
            Some(d) => batch_norm_forward(&d.bn, d.conv.forward(x), mode),
            None => x,
        };
        relu(y + skip)
    }

    pub fn onnx(&self, g: &mut GraphBuilder, x: &Value) -> Result<Value> {
        let y = conv_onnx(g, &self.conv1, x)?;
        let y = batch_norm_onnx(g, &self.bn1, &y)?;
        let y = relu_onnx(g, &y);
        let y = conv_onnx(g, &self.conv2, &y)?;
        let y = batch_norm_onnx(g, &self.bn2, &y)?;
        let skip = match &self.downsample {
            Some(d) => {
                let s = conv_onnx(g, &d.conv, x)?;
                batch_norm_onnx(g, &d.bn, &s)?
            }
            None => x.clone(),
        };
        let sum = add_onnx(g, &y, &skip)?;
        Ok(relu_onnx(g, &sum))
    }
}

#[derive(Module, Debug)]
pub struct Backbone {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub layer1: Vec<BasicBlock>,
    pub layer2: Vec<BasicBlock>,
    pub layer3: Vec<BasicBlock>,
    pub layer4: Vec<BasicBlock>,
}

fn layer(
    channels_in: usize,
    channels_out: usize,
    depth: usize,
    stride: usize,
    device: &Device,
) -> Vec<BasicBlock> {
    (0..depth)
        .map(|i| {
            if i == 0 {
                BasicBlock::new(channels_in, channels_out, stride, device)
            } else {
                BasicBlock::new(channels_out, channels_out, 1, device)
            }
        })
        .collect()
}

fn run(blocks: &[BasicBlock], mut x: Tensor<4>, mode: BatchNormMode) -> Tensor<4> {
    for b in blocks {
        x = b.forward_with(x, mode);
    }
    x
}

fn run_onnx(blocks: &[BasicBlock], g: &mut GraphBuilder, x: Value) -> Result<Value> {
    let mut x = x;
    for b in blocks {
        x = b.onnx(g, &x)?;
    }
    Ok(x)
}

impl Backbone {
    pub fn new(config: &BackboneConfig, device: &Device) -> Self {
        let [w1, w2, w3, w4] = config.widths;
        let [d1, d2, d3, d4] = config.depths;
        Self {
            conv1: conv(3, w1, config.stem_kernel, 2, false, device),
            bn1: batch_norm(w1, device),
            layer1: layer(w1, w1, d1, 1, device),
            layer2: layer(w1, w2, d2, 2, device),
            layer3: layer(w2, w3, d3, 2, device),
            layer4: layer(w3, w4, d4, 2, device),
        }
    }

    /// Features at 1/4, 1/8, 1/16 and 1/32 of the input.
    pub fn forward(&self, x: Tensor<4>) -> [Tensor<4>; 4] {
        self.forward_with(x, BatchNormMode::Burn)
    }

    /// [`Backbone::forward`] with its batch norms in `mode`.
    pub fn forward_with(&self, x: Tensor<4>, mode: BatchNormMode) -> [Tensor<4>; 4] {
        let x = relu(batch_norm_forward(&self.bn1, self.conv1.forward(x), mode));
        let x = max_pool(x, 3, 2, 1);
        let f1 = run(&self.layer1, x, mode);
        let f2 = run(&self.layer2, f1.clone(), mode);
        let f3 = run(&self.layer3, f2.clone(), mode);
        let f4 = run(&self.layer4, f3.clone(), mode);
        [f1, f2, f3, f4]
    }

    pub fn onnx(&self, g: &mut GraphBuilder, x: &Value) -> Result<[Value; 4]> {
        let y = conv_onnx(g, &self.conv1, x)?;
        let y = batch_norm_onnx(g, &self.bn1, &y)?;
        let y = relu_onnx(g, &y);
        let y = max_pool_onnx(g, &y, 3, 2, 1);
        let f1 = run_onnx(&self.layer1, g, y)?;
        let f2 = run_onnx(&self.layer2, g, f1.clone())?;
        let f3 = run_onnx(&self.layer3, g, f2.clone())?;
        let f4 = run_onnx(&self.layer4, g, f3.clone())?;
        Ok([f1, f2, f3, f4])
    }

    /// Loads weights in torchvision's ResNet layout from `path` (`.pth` / `.pt`: a PyTorch
    /// checkpoint; `.safetensors`). Every backbone tensor must be in the file with the shape
    /// this configuration gives it (the classifier `fc.*` is ignored).
    pub fn load_torchvision(&mut self, path: &Path) -> Result<()> {
        let remap = [
            (r"^(layer\d\.\d+\.downsample)\.0\.", "$1.conv."),
            (r"^(layer\d\.\d+\.downsample)\.1\.", "$1.bn."),
        ];
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or_default()
            .to_ascii_lowercase();
        let result = match ext.as_str() {
            "pth" | "pt" => {
                let mut store = PytorchStore::from_file(path)
                    .with_regex(r"^(conv1|bn1|layer[1-4])\.")
                    .allow_partial(false);
                for (from, to) in remap {
                    store = store.with_key_remapping(from, to);
                }
                self.load_from(&mut store).map_err(|e| format!("{e}"))
            }
            "safetensors" => {
                let mut store = SafetensorsStore::from_file(path)
                    .with_from_adapter(PyTorchToBurnAdapter)
                    .with_regex(r"^(conv1|bn1|layer[1-4])\.")
                    .allow_partial(false);
                for (from, to) in remap {
                    store = store.with_key_remapping(from, to);
                }
                self.load_from(&mut store).map_err(|e| format!("{e}"))
            }
            _ => {
                return Err(TrainError::BadFile {
                    path: path.to_path_buf(),
                    reason: "backbone weights must be a .pth, .pt or .safetensors file".into(),
                })
            }
        };
        let applied = result.map_err(|reason| TrainError::BadFile {
            path: path.to_path_buf(),
            reason,
        })?;
        if !applied.errors.is_empty() || !applied.missing.is_empty() {
            return Err(TrainError::BadFile {
                path: path.to_path_buf(),
                reason: format!(
                    "does not fit this backbone: {} tensors missing ({}), {} errors ({})",
                    applied.missing.len(),
                    applied
                        .missing
                        .iter()
                        .take(3)
                        .map(|m| format!("{m:?}"))
                        .collect::<Vec<_>>()
                        .join(", "),
                    applied.errors.len(),
                    applied
                        .errors
                        .iter()
                        .take(3)
                        .map(|e| format!("{e:?}"))
                        .collect::<Vec<_>>()
                        .join(", "),
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::parity::{assert_parity, random_input};
    use super::*;

    #[test]
    fn basic_block_burn_and_tract_agree() {
        let device = Device::flex();
        let block = BasicBlock::new(4, 6, 2, &device);
        let x = random_input([2, 4, 15, 10], 8, &device);
        let y = block.forward(x.clone());
        assert_parity(std::slice::from_ref(&x), y, |g, xs| {
            block.onnx(g, xs.first().unwrap())
        });
    }

    #[test]
    fn backbone_features_and_sizes() {
        let device = Device::flex();
        let config = BackboneConfig {
            stem_kernel: 3,
            widths: [4, 6, 8, 10],
            depths: [1, 2, 1, 1],
        };
        let net = Backbone::new(&config, &device);
        let x = random_input([1, 3, 60, 80], 9, &device);
        let f = net.forward(x.clone());
        assert_eq!(f[0].dims(), [1, 4, 15, 20]);
        assert_eq!(f[3].dims(), [1, 10, 2, 3]);
        let last = f[3].clone();
        assert_parity(&[x], last, |g, xs| Ok(net.onnx(g, &xs[0])?[3].clone()));
    }
}
