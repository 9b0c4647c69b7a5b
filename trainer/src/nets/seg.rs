//! The segmentation network (thesis chapter 4): the residual [`super::backbone`] and a cascade
//! of four [`super::refine`] blocks from 1/32 up to 1/4 of the input, a residual unit, a 1 × 1
//! classifier and a bilinear resize back to the input size. Its output is per-pixel class
//! logits (no softmax or argmax: the runtime does those in plain Rust).
//!
//! [`SegNet::forward`] is what burn trains; [`SegNet::export`] writes the same computation as an
//! ONNX graph from the same module, block by block, so the two cannot drift apart.

use super::backbone::{Backbone, BackboneConfig};
use super::layers::{
    conv_onnx, conv_with_gain, relu_onnx, replace_param, resize, resize_onnx, BatchNormMode, Value,
};
use super::onnx::GraphBuilder;
use super::rcu::Rcu;
use super::refine::RefineBlock;
use crate::error::{Result, TrainError};
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use kreisel_models::onnx::{
    InputSpec, NetKind, NetMetadata, INPUT_NAME, SEG_COARSE_NAME, SEG_OUTPUT_NAME,
};
use serde::{Deserialize, Serialize};
use tract_onnx::pb;

/// The network's shape (`seg_net.json` beside its weights).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegNetConfig {
    /// Class names, index = class id, `background` at 0.
    pub classes: Vec<String>,
    /// Input size and normalisation.
    pub input: InputSpec,
    pub backbone: BackboneConfig,
    /// Widths of the refine blocks at 1/4, 1/8, 1/16 and 1/32.
    pub refine_widths: [usize; 4],
    /// Residual units per refine-block input path.
    pub rcus_per_path: usize,
    /// Stages of chained residual pooling per refine block.
    pub crp_stages: usize,
}

impl SegNetConfig {
    /// The light default for `classes` (background first) at `input`: narrow at 1/4 of the
    /// input, where a 3 × 3 convolution costs 16 times what it costs at 1/16 (32 channels there
    /// made a training step 1.5 times longer on burn's CPU backend: `benches/seg_ops.rs`).
    pub fn light(classes: Vec<String>, input: InputSpec) -> Self {
        Self {
            classes,
            input,
            backbone: BackboneConfig::light(),
            refine_widths: [16, 32, 48, 64],
            rcus_per_path: 1,
            crp_stages: 2,
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.backbone.validate()?;
        self.input
            .validate()
            .map_err(|e| TrainError::invalid("input", e))?;
        if self.classes.len() < 2 || self.classes.len() > 255 {
            return Err(TrainError::invalid(
                "classes",
                "2 ..= 255 classes (background included)",
            ));
        }
        if self.refine_widths.iter().any(|&w| w == 0 || w > 1024)
            || self.rcus_per_path > 8
            || self.crp_stages > 8
        {
            return Err(TrainError::invalid(
                "refine",
                "widths 1 ..= 1024, at most 8 residual units and 8 pooling stages",
            ));
        }
        Ok(())
    }

    /// The file's metadata.
    pub fn metadata(&self) -> NetMetadata {
        NetMetadata {
            kind: NetKind::Segmentation,
            classes: self.classes.clone(),
            input: self.input.clone(),
            coarse_logits: Some(SEG_COARSE_NAME.to_string()),
            pose: None,
        }
    }
}

#[derive(Module, Debug)]
pub struct SegNet {
    pub backbone: Backbone,
    /// At 1/32, 1/16, 1/8, 1/4.
    pub refine4: RefineBlock,
    pub refine3: RefineBlock,
    pub refine2: RefineBlock,
    pub refine1: RefineBlock,
    pub head: Rcu,
    pub classifier: Conv2d,
}

impl SegNet {
    pub fn new(config: &SegNetConfig, device: &Device) -> Self {
        let [w1, w2, w3, w4] = config.backbone.widths;
        let [r1, r2, r3, r4] = config.refine_widths;
        let (n, p) = (config.rcus_per_path, config.crp_stages);
        Self {
            backbone: Backbone::new(&config.backbone, device),
            refine4: RefineBlock::new(&[w4], r4, n, p, device),
            refine3: RefineBlock::new(&[w3, r4], r3, n, p, device),
            refine2: RefineBlock::new(&[w2, r3], r2, n, p, device),
            refine1: RefineBlock::new(&[w1, r2], r1, n, p, device),
            head: Rcu::new(r1, device),
            // Small logits at the start: the loss starts near ln(classes), not at the large
            // values the un-normalised refine sums would give through a full-scale classifier.
            classifier: conv_with_gain(r1, config.classes.len(), 1, 1, true, 0.05, device),
        }
    }

    /// The refined feature maps at 1/4 of the input (the last ones).
    pub fn features(&self, x: Tensor<4>) -> Tensor<4> {
        self.features_at(x, 1)
    }

    /// The output of refine block `level` (1: at 1/4 of the input, the last; 2: at 1/8; 3: at
    /// 1/16; 4: at 1/32). Levels outside 1–4 are clamped.
    pub fn features_at(&self, x: Tensor<4>, level: u8) -> Tensor<4> {
        self.features_with(x, level, BatchNormMode::Burn)
    }

    /// [`SegNet::features_at`] with the backbone's batch norms in `mode`.
    pub fn features_with(&self, x: Tensor<4>, level: u8, mode: BatchNormMode) -> Tensor<4> {
        let f = self.backbone.forward_with(x, mode);
        self.refine(f, level)
    }

    /// Logits at 1/4 of the input with the backbone held fixed: it runs outside autodiff (its
    /// weights without gradients, its batch norms on their running statistics, which stay as
    /// they are) and its maps enter the graph as constants, so a loss on these logits trains
    /// only the refinement, the head and the classifier, and its backward pass stops where the
    /// backbone ends. (Detaching the backbone's outputs instead would still record its forward
    /// pass: burn keeps such a graph, never reached by a backward pass, alive, ~10 GB within
    /// an epoch here.)
    pub fn coarse_logits_frozen_backbone(&self, x: Tensor<4>) -> Tensor<4> {
        let f = self
            .backbone
            .valid()
            .forward_with(x.inner(), BatchNormMode::Frozen)
            .map(Tensor::autodiff);
        self.logits_of(self.refine(f, 1))
    }

    /// The refine blocks from the backbone's maps `[f1, f2, f3, f4]` up to `level`.
    fn refine(&self, [f1, f2, f3, f4]: [Tensor<4>; 4], level: u8) -> Tensor<4> {
        let y = self.refine4.forward(vec![f4]);
        if level >= 4 {
            return y;
        }
        let y = self.refine3.forward(vec![f3, y]);
        if level == 3 {
            return y;
        }
        let y = self.refine2.forward(vec![f2, y]);
        if level == 2 {
            return y;
        }
        self.refine1.forward(vec![f1, y])
    }

    /// Logits at 1/4 of the input.
    pub fn coarse_logits(&self, x: Tensor<4>) -> Tensor<4> {
        self.logits_of(self.features(x))
    }

    /// The head and the classifier on the last refined maps.
    fn logits_of(&self, features: Tensor<4>) -> Tensor<4> {
        self.classifier.forward(self.head_of(features))
    }

    /// The head on the last refined maps: the classifier's input.
    fn head_of(&self, features: Tensor<4>) -> Tensor<4> {
        relu(self.head.forward(features))
    }

    /// The classifier's input at 1/4 of the input (its logits are `classifier` of these).
    pub fn classifier_input(&self, x: Tensor<4>) -> Tensor<4> {
        self.head_of(self.features(x))
    }

    /// Per-pixel class logits `[batch, classes, height, width]` at the input's size.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        resize(self.coarse_logits(x), [h, w])
    }

    /// The nodes of [`SegNet::features`] on `x`.
    pub fn features_onnx(&self, g: &mut GraphBuilder, x: &Value) -> Result<Value> {
        self.features_at_onnx(g, x, 1)
    }

    /// The nodes of [`SegNet::features_at`] on `x`.
    pub fn features_at_onnx(&self, g: &mut GraphBuilder, x: &Value, level: u8) -> Result<Value> {
        let [f1, f2, f3, f4] = self.backbone.onnx(g, x)?;
        let y = self.refine4.onnx(g, &[f4])?;
        if level >= 4 {
            return Ok(y);
        }
        let y = self.refine3.onnx(g, &[f3, y])?;
        if level == 3 {
            return Ok(y);
        }
        let y = self.refine2.onnx(g, &[f2, y])?;
        if level == 2 {
            return Ok(y);
        }
        self.refine1.onnx(g, &[f1, y])
    }

    /// The nodes of [`SegNet::forward`] on `x`.
    pub fn onnx(&self, g: &mut GraphBuilder, x: &Value) -> Result<Value> {
        let y = self.features_onnx(g, x)?;
        let y = self.head.onnx(g, &y)?;
        let y = relu_onnx(g, &y);
        let y = conv_onnx(g, &self.classifier, &y)?;
        Ok(resize_onnx(g, &y, x.size()))
    }

    /// The ONNX model: input [`INPUT_NAME`] `[1, 3, height, width]` (normalised as
    /// `config.input` says), output [`SEG_OUTPUT_NAME`] `[1, classes, height, width]`, the
    /// logits at 1/4 before the last `Resize` named [`SEG_COARSE_NAME`], the metadata of
    /// `config` (with `kreisel.coarse_logits` naming that tensor). Call on the inference copy ([`Module::valid`]).
    pub fn export(&self, config: &SegNetConfig) -> Result<pb::ModelProto> {
        let (w, h) = (config.input.width as usize, config.input.height as usize);
        let mut g = GraphBuilder::new();
        let input = Value::new(
            g.input(INPUT_NAME, &[1, 3, h as i64, w as i64]),
            [1, 3, h, w],
        );
        let out = self.onnx(&mut g, &input)?;
        // The classifier's output, the last Resize's input: named so a runtime can stop there.
        let coarse = g.input_of_last_node();
        if let Some(c) = coarse {
            g.rename(&c, SEG_COARSE_NAME);
        }
        if out.dims != [1, config.classes.len(), h, w] {
            return Err(TrainError::invalid(
                "segmentation net",
                format!("writes {:?} for {} classes", out.dims, config.classes.len()),
            ));
        }
        g.rename(&out.name, SEG_OUTPUT_NAME);
        g.output(
            SEG_OUTPUT_NAME,
            &[1, config.classes.len() as i64, h as i64, w as i64],
        );
        Ok(g.finish("kreisel_segmentation", &config.metadata()))
    }

    /// The classes this net tells apart (the classifier's outputs).
    pub fn num_classes(&self) -> usize {
        self.classifier.weight.dims()[0]
    }

    /// Grows the classifier to `classes` outputs (thesis 7.2.1): the existing classes keep
    /// their weights, the new ones start from a fresh initialisation; every other weight is
    /// kept.
    #[allow(clippy::single_range_in_vec_init)] // burn's slices are arrays of ranges
    pub fn grow_classes(mut self, classes: usize, device: &Device) -> Result<Self> {
        let old = self.num_classes();
        if classes < old {
            return Err(TrainError::invalid(
                "classes",
                format!("cannot shrink the classifier from {old} to {classes} classes"),
            ));
        }
        if classes == old {
            return Ok(self);
        }
        let [_, width, _, _] = self.classifier.weight.dims();
        let fresh = conv_with_gain(width, classes, 1, 1, true, 0.05, device);
        let weight = fresh.weight.val().slice_assign(
            [0..old, 0..width, 0..1, 0..1],
            self.classifier.weight.val().detach(),
        );
        let bias = match (&fresh.bias, &self.classifier.bias) {
            (Some(nb), Some(ob)) => Some(replace_param(
                nb,
                nb.val().slice_assign([0..old], ob.val().detach()),
            )),
            (nb, _) => nb.clone(),
        };
        self.classifier = Conv2d {
            weight: replace_param(&fresh.weight, weight),
            bias,
            ..fresh
        };
        Ok(self)
    }
}

#[cfg(test)]
mod tests {
    use super::super::parity::{assert_parity, random_input};
    use super::*;

    fn tiny(classes: usize) -> SegNetConfig {
        let names = (0..classes).map(|i| format!("c{i}")).collect();
        SegNetConfig {
            classes: names,
            input: InputSpec {
                width: 40,
                height: 30,
                ..InputSpec::default()
            },
            backbone: BackboneConfig {
                stem_kernel: 3,
                widths: [4, 6, 8, 8],
                depths: [1, 1, 1, 1],
            },
            refine_widths: [4, 4, 6, 6],
            rcus_per_path: 1,
            crp_stages: 1,
        }
    }

    #[test]
    fn whole_net_burn_and_tract_agree_at_a_non_integer_scale() {
        let device = Device::flex();
        let net = SegNet::new(&tiny(3), &device);
        let x = random_input([1, 3, 30, 40], 11, &device);
        let out = net.forward(x.clone());
        assert_eq!(out.dims(), [1, 3, 30, 40]);
        assert_parity(&[x], out, |g, xs| net.onnx(g, &xs[0]));
    }

    /// The frozen-backbone logits are the inference net's, and a loss on them reaches the
    /// classifier and the refinement but no backbone weight; the backbone's statistics stay.
    #[test]
    fn a_frozen_backbone_gets_no_gradient_and_keeps_its_statistics() {
        let infer = Device::flex();
        let x = random_input([2, 3, 30, 40], 5, &infer);
        let train = infer.clone().autodiff();
        let net = SegNet::new(&tiny(3), &train);
        let want = net.valid().coarse_logits(x.clone());
        let want = want.into_data().try_to_vec::<f32>().unwrap();
        let xt = Tensor::<4>::from_data(x.to_data(), &train);
        let y = net.coarse_logits_frozen_backbone(xt);
        let got = y.clone().into_data().try_to_vec::<f32>().unwrap();
        let diff = want
            .iter()
            .zip(&got)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(diff < 1e-5, "frozen logits differ from inference by {diff}");
        let grads = y.sum().backward();
        assert!(net.classifier.weight.val().grad(&grads).is_some());
        assert!(net.refine4.out.conv1.weight.val().grad(&grads).is_some());
        assert!(net.backbone.conv1.weight.val().grad(&grads).is_none());
        assert!(net.backbone.bn1.gamma.val().grad(&grads).is_none());
    }

    #[test]
    fn every_feature_level_agrees_in_burn_and_tract() {
        let device = Device::flex();
        let net = SegNet::new(&tiny(3), &device);
        let x = random_input([1, 3, 32, 32], 13, &device);
        for (level, side) in [(1u8, 8), (2, 4), (3, 2), (4, 1)] {
            let out = net.features_at(x.clone(), level);
            assert_eq!(out.dims()[2..], [side, side], "level {level}");
            assert_parity(std::slice::from_ref(&x), out, |g, xs| {
                net.features_at_onnx(g, &xs[0], level)
            });
        }
    }

    #[test]
    fn growing_keeps_the_old_classes_logits() {
        let device = Device::flex();
        let net = SegNet::new(&tiny(3), &device);
        let x = random_input([1, 3, 30, 40], 12, &device);
        let before = net.forward(x.clone());
        let grown = net.grow_classes(5, &device).unwrap();
        assert_eq!(grown.num_classes(), 5);
        let after = grown.forward(x);
        assert_eq!(after.dims(), [1, 5, 30, 40]);
        let old = super::super::layers::values(before, "before").unwrap();
        let kept =
            super::super::layers::values(after.slice([0..1, 0..3, 0..30, 0..40]), "after").unwrap();
        assert!(super::super::parity::max_abs_diff(&old, &kept) < 1e-6);
        assert!(grown_refuses_to_shrink());
    }

    fn grown_refuses_to_shrink() -> bool {
        let device = Device::flex();
        SegNet::new(&tiny(3), &device)
            .grow_classes(2, &device)
            .is_err()
    }
}
