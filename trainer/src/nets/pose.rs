//! The pose network (thesis chapter 5, figure 5.1): three convolutions and two fully connected
//! layers on the segmentation net's last feature maps of a red-pushed crop, and the output
//! layer: per block `x, y` of the object origin and a quaternion, normalised explicitly.
//!
//! [`PoseHead`] is what is trained (on cached features, [`crate::train::pose`]); [`PoseNet`]
//! is the segmentation net's feature extractor ([`SegNet::features`]) followed by the head,
//! the graph `pose.onnx` holds (crop in, pose vector out). Both write their ONNX nodes from the
//! same modules they compute with.
//!
//! Departures from the thesis, where it is silent: the convolutions are 3 × 3 with stride 2
//! (each halves the feature map; the thesis's figure gives no strides), ReLU after every layer
//! but the output, and the quaternion normalised as `q / sqrt(|q|² + 1e-8)`.

use super::layers::{conv, conv_onnx, relu_onnx, values, BatchNormMode, Value};
use super::onnx::{attr_int, GraphBuilder};
use super::seg::{SegNet, SegNetConfig};
use crate::error::{Result, TrainError};
use burn::module::{Module, Param};
use burn::nn::conv::Conv2d;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use kreisel_models::onnx::{InputSpec, NetKind, NetMetadata, INPUT_NAME, POSE_OUTPUT_NAME};
use kreisel_models::pose::PoseSpec;
use serde::{Deserialize, Serialize};
use tract_onnx::pb;

/// Values per output block: `x, y, qw, qx, qy, qz`.
pub const BLOCK: usize = 6;

/// Added to `|q|²` before the square root of the normalisation.
pub const QUATERNION_EPS: f32 = 1e-8;

/// The head's shape (`pose_net.json` beside its weights).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseHeadConfig {
    /// Channels of the feature maps it reads.
    pub features: usize,
    /// Side of the (square) feature maps.
    pub feature_px: usize,
    /// Widths of the three stride-2 convolutions.
    pub convs: [usize; 3],
    /// Widths of the two fully connected layers.
    pub fc: [usize; 2],
    /// Output blocks (1: single-block; the number of classes: multi-block).
    pub blocks: usize,
    /// Per-channel mean and standard deviation of the features (the training set's): the head
    /// standardises its input with them (fixed, not trained). Empty: no standardisation.
    #[serde(default)]
    pub feature_mean: Vec<f32>,
    #[serde(default)]
    pub feature_std: Vec<f32>,
}

impl PoseHeadConfig {
    /// The default head for `features × feature_px²` maps.
    pub fn light(features: usize, feature_px: usize, blocks: usize) -> Self {
        Self {
            features,
            feature_px,
            convs: [64, 96, 128],
            fc: [256, 128],
            blocks,
            feature_mean: vec![],
            feature_std: vec![],
        }
    }

    /// `(scale, shift)` per channel of the standardisation `x · scale + shift`.
    pub fn standardisation(&self) -> (Vec<f32>, Vec<f32>) {
        if self.feature_mean.len() != self.features || self.feature_std.len() != self.features {
            return (vec![1.0; self.features], vec![0.0; self.features]);
        }
        let scale: Vec<f32> = self.feature_std.iter().map(|s| 1.0 / s.max(1e-3)).collect();
        let shift = self
            .feature_mean
            .iter()
            .zip(&scale)
            .map(|(m, k)| -m * k)
            .collect();
        (scale, shift)
    }

    /// Side of the maps after the three convolutions.
    pub fn reduced_px(&self) -> usize {
        let half = |n: usize| n.div_ceil(2);
        half(half(half(self.feature_px)))
    }

    pub fn validate(&self) -> Result<()> {
        let ok = |v: usize| (1..=4096).contains(&v);
        if !ok(self.features)
            || !ok(self.feature_px)
            || !self.convs.iter().all(|&c| ok(c))
            || !self.fc.iter().all(|&c| ok(c))
            || !(1..=254).contains(&self.blocks)
        {
            return Err(TrainError::invalid(
                "pose head",
                format!("widths 1 ..= 4096 and 1 ..= 254 blocks: {self:?}"),
            ));
        }
        let stats = [&self.feature_mean, &self.feature_std];
        if stats
            .iter()
            .any(|v| !v.is_empty() && v.len() != self.features)
            || !self.feature_std.iter().all(|s| s.is_finite() && *s > 0.0)
            || !self.feature_mean.iter().all(|m| m.is_finite())
        {
            return Err(TrainError::invalid(
                "pose head.feature_mean / feature_std",
                format!("{} finite values each (std > 0)", self.features),
            ));
        }
        Ok(())
    }
}

#[derive(Module, Debug)]
pub struct PoseHead {
    /// The fixed standardisation of the input features (not trained).
    pub scale: Param<Tensor<1>>,
    pub shift: Param<Tensor<1>>,
    pub conv1: Conv2d,
    pub conv2: Conv2d,
    pub conv3: Conv2d,
    pub fc1: Linear,
    pub fc2: Linear,
    pub out: Linear,
}

fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out).init(device)
}

/// The `Gemm` of a burn linear layer (`weight` is `[in, out]`) on `x` (`[1, in]`).
fn linear_onnx(g: &mut GraphBuilder, layer: &Linear, x: &str) -> Result<String> {
    let [d_in, d_out] = layer.weight.dims();
    let w = g.weight(
        "fc_w",
        &[d_in as i64, d_out as i64],
        &values(layer.weight.val(), "linear.weight")?,
    )?;
    let b = match &layer.bias {
        Some(b) => g.weight("fc_b", &[d_out as i64], &values(b.val(), "linear.bias")?)?,
        None => g.weight("fc_b", &[d_out as i64], &vec![0.0; d_out])?,
    };
    Ok(g.node("Gemm", &[x, &w, &b], vec![]))
}

impl PoseHead {
    pub fn new(config: &PoseHeadConfig, device: &Device) -> Self {
        let [c1, c2, c3] = config.convs;
        let [f1, f2] = config.fc;
        let flat = c3 * config.reduced_px() * config.reduced_px();
        let (scale, shift) = config.standardisation();
        let fixed = |v: Vec<f32>| {
            let n = v.len();
            Param::from_tensor(Tensor::<1>::from_data(TensorData::new(v, [n]), device))
                .set_require_grad(false)
        };
        Self {
            scale: fixed(scale),
            shift: fixed(shift),
            conv1: conv(config.features, c1, 3, 2, true, device),
            conv2: conv(c1, c2, 3, 2, true, device),
            conv3: conv(c2, c3, 3, 2, true, device),
            fc1: linear(flat, f1, device),
            fc2: linear(f1, f2, device),
            out: linear(f2, BLOCK * config.blocks, device),
        }
    }

    /// Output blocks.
    pub fn blocks(&self) -> usize {
        self.out.weight.dims()[1] / BLOCK
    }

    /// The raw output `[batch, blocks · 6]` before the quaternions are normalised.
    fn raw(&self, x: Tensor<4>) -> Tensor<2> {
        let [c] = self.scale.dims();
        let x = x * self.scale.val().reshape([1, c, 1, 1]) + self.shift.val().reshape([1, c, 1, 1]);
        let y = relu(self.conv1.forward(x));
        let y = relu(self.conv2.forward(y));
        let y = relu(self.conv3.forward(y));
        let [b, c, h, w] = y.dims();
        let y = y.reshape([b, c * h * w]);
        let y = relu(self.fc1.forward(y));
        let y = relu(self.fc2.forward(y));
        self.out.forward(y)
    }

    /// Feature maps `[batch, C, H, W]` → poses `[batch, blocks, 6]` (`x, y`, unit quaternion).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        let y = self.raw(x);
        let [b, _] = y.dims();
        let blocks = self.blocks();
        let y = y.reshape([b, blocks, BLOCK]);
        let xy = y.clone().slice([0..b, 0..blocks, 0..2]);
        let q = y.slice([0..b, 0..blocks, 2..BLOCK]);
        let norm = (q.clone() * q.clone())
            .sum_dim(2)
            .add_scalar(QUATERNION_EPS)
            .sqrt();
        Tensor::cat(vec![xy, q / norm], 2)
    }

    /// The nodes of [`PoseHead::forward`] on `x` (batch 1); the output's name, `[1, blocks, 6]`.
    pub fn onnx(&self, g: &mut GraphBuilder, x: &Value) -> Result<String> {
        let [c] = self.scale.dims();
        let dims = [1, c as i64, 1, 1];
        let scale = g.weight("scale", &dims, &values(self.scale.val(), "scale")?)?;
        let shift = g.weight("shift", &dims, &values(self.shift.val(), "shift")?)?;
        let y = g.node("Mul", &[&x.name, &scale], vec![]);
        let y = g.node("Add", &[&y, &shift], vec![]);
        let y = conv_onnx(g, &self.conv1, &Value::new(y, x.dims))?;
        let y = relu_onnx(g, &y);
        let y = conv_onnx(g, &self.conv2, &y)?;
        let y = relu_onnx(g, &y);
        let y = conv_onnx(g, &self.conv3, &y)?;
        let y = relu_onnx(g, &y);
        let flat = g.node("Flatten", &[&y.name], vec![attr_int("axis", 1)]);
        let y = linear_onnx(g, &self.fc1, &flat)?;
        let y = g.relu(&y);
        let y = linear_onnx(g, &self.fc2, &y)?;
        let y = g.relu(&y);
        let y = linear_onnx(g, &self.out, &y)?;
        let blocks = self.blocks() as i64;
        let shape = g.ints("shape", &[1, blocks, BLOCK as i64]);
        let y = g.node("Reshape", &[&y, &shape], vec![]);
        let axes = g.ints("axes", &[2]);
        let (s0, s2, s6) = (
            g.ints("start", &[0]),
            g.ints("at", &[2]),
            g.ints("end", &[6]),
        );
        let xy = g.node("Slice", &[&y, &s0, &s2, &axes], vec![]);
        let q = g.node("Slice", &[&y, &s2, &s6, &axes], vec![]);
        let qq = g.node("Mul", &[&q, &q], vec![]);
        let sum = g.node("ReduceSum", &[&qq, &axes], vec![attr_int("keepdims", 1)]);
        let eps = g.weight("eps", &[1], &[QUATERNION_EPS])?;
        let sum = g.node("Add", &[&sum, &eps], vec![]);
        let norm = g.node("Sqrt", &[&sum], vec![]);
        let q = g.node("Div", &[&q, &norm], vec![]);
        Ok(g.node("Concat", &[&xy, &q], vec![attr_int("axis", 2)]))
    }

    /// Adds blocks for `classes − blocks` new classes (multi-block, thesis 7.1.8): the old
    /// blocks keep their weights; each new block starts as a copy of the old blocks' mean
    /// ("copying weights"), which already predicts an average object's pose.
    #[allow(clippy::single_range_in_vec_init)] // burn's slices are arrays of ranges
    pub fn grow_blocks(mut self, blocks: usize) -> Result<Self> {
        let old = self.blocks();
        if blocks < old {
            return Err(TrainError::invalid(
                "blocks",
                format!("cannot shrink the output from {old} to {blocks} blocks"),
            ));
        }
        if blocks == old {
            return Ok(self);
        }
        // Room for the new blocks (zeros), then each filled by [`PoseHead::copy_block`].
        let [d_in, _] = self.out.weight.dims();
        let device = self.out.weight.device();
        let extra = (blocks - old) * BLOCK;
        let weight = Tensor::cat(
            vec![
                self.out.weight.val().detach(),
                Tensor::zeros([d_in, extra], &device),
            ],
            1,
        );
        self.out.weight = super::layers::replace_param(&self.out.weight, weight);
        if let Some(b) = &self.out.bias {
            let bias = Tensor::cat(vec![b.val().detach(), Tensor::zeros([extra], &device)], 0);
            self.out.bias = Some(super::layers::replace_param(b, bias));
        }
        let sources: Vec<usize> = (0..old).collect();
        (old..blocks).try_fold(self, |head, b| head.copy_block(b, &sources))
    }

    /// Sets block `target`'s output weights to the mean of `sources`' (copying weights to a
    /// block that was never trained, thesis 7.1.8).
    pub fn copy_block(mut self, target: usize, sources: &[usize]) -> Result<Self> {
        let blocks = self.blocks();
        if target >= blocks || sources.is_empty() || sources.iter().any(|&s| s >= blocks) {
            return Err(TrainError::invalid(
                "copy_block",
                format!("block {target} from {sources:?} of {blocks}"),
            ));
        }
        let [d_in, _] = self.out.weight.dims();
        let w = self
            .out
            .weight
            .val()
            .detach()
            .reshape([d_in, blocks, BLOCK]);
        let mean = Tensor::cat(
            sources
                .iter()
                .map(|&s| w.clone().slice([0..d_in, s..s + 1, 0..BLOCK]))
                .collect(),
            1,
        )
        .mean_dim(1);
        let w = w
            .slice_assign([0..d_in, target..target + 1, 0..BLOCK], mean)
            .reshape([d_in, blocks * BLOCK]);
        self.out.weight = super::layers::replace_param(&self.out.weight, w);
        if let Some(b) = &self.out.bias {
            let bv = b.val().detach().reshape([blocks, BLOCK]);
            let mean = Tensor::cat(
                sources
                    .iter()
                    .map(|&s| bv.clone().slice([s..s + 1, 0..BLOCK]))
                    .collect(),
                0,
            )
            .mean_dim(0);
            let bv = bv
                .slice_assign([target..target + 1, 0..BLOCK], mean)
                .reshape([blocks * BLOCK]);
            self.out.bias = Some(super::layers::replace_param(b, bv));
        }
        Ok(self)
    }
}

/// The whole pose graph: the segmentation net's features of the crop, then the head.
pub struct PoseNet<'a> {
    pub seg: &'a SegNet,
    pub head: &'a PoseHead,
    /// The refine block whose output the head reads ([`SegNet::features_at`]).
    pub level: u8,
}

impl PoseNet<'_> {
    /// Crops `[batch, 3, S, S]` (normalised) → poses `[batch, blocks, 6]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        self.head.forward(self.seg.features_at(x, self.level))
    }

    /// `pose.onnx`: input [`INPUT_NAME`] `[1, 3, S, S]`, output [`POSE_OUTPUT_NAME`]
    /// `[1, blocks, 6]`, the metadata `kreisel.kind = pose`, the classes, the crop's input
    /// spec and `spec` (`kreisel.pose`).
    pub fn export(
        &self,
        seg_config: &SegNetConfig,
        input: &InputSpec,
        spec: &PoseSpec,
    ) -> Result<pb::ModelProto> {
        let s = input.width as usize;
        if input.height as usize != s {
            return Err(TrainError::invalid("pose input", "the crop must be square"));
        }
        let blocks = spec.block_count();
        if blocks != self.head.blocks() {
            return Err(TrainError::invalid(
                "pose head",
                format!(
                    "{} output blocks, the spec says {blocks} ({:?})",
                    self.head.blocks(),
                    spec.blocks
                ),
            ));
        }
        let meta = NetMetadata {
            kind: NetKind::Pose,
            classes: seg_config.classes.clone(),
            input: input.clone(),
            coarse_logits: None,
            pose: Some(spec.clone()),
        };
        if let Err(e) = spec.validate(&meta.classes) {
            return Err(TrainError::invalid("kreisel.pose", e));
        }
        let mut g = GraphBuilder::new();
        let x = Value::new(
            g.input(INPUT_NAME, &[1, 3, s as i64, s as i64]),
            [1, 3, s, s],
        );
        let features = self.seg.features_at_onnx(&mut g, &x, self.level)?;
        let out = self.head.onnx(&mut g, &features)?;
        g.rename(&out, POSE_OUTPUT_NAME);
        g.output(POSE_OUTPUT_NAME, &[1, blocks as i64, BLOCK as i64]);
        Ok(g.finish("kreisel_pose", &meta))
    }
}

/// The feature extractor and the head as one module, trained together end to end on the
/// crops ([`crate::train::pose`]'s fine-tuning). The segmentation net's classifier and last
/// residual unit are carried along unused (no gradient reaches them), so the extractor's
/// weights stay in [`SegNet`]'s layout and export through [`PoseNet`].
#[derive(Module, Debug)]
pub struct TunedPose {
    pub seg: SegNet,
    pub head: PoseHead,
}

impl TunedPose {
    /// Crops `[batch, 3, S, S]` (normalised) → poses `[batch, blocks, 6]`, the head reading
    /// refine block `level`. The backbone's batch norms are frozen (running statistics, in
    /// training too): the head learnt on the features those statistics give, and the
    /// exported graph uses them.
    pub fn forward(&self, x: Tensor<4>, level: u8) -> Tensor<3> {
        self.head
            .forward(self.seg.features_with(x, level, BatchNormMode::Frozen))
    }
}

/// The feature extractor alone as a graph (`image` `[1, 3, S, S]` → `features`): what the
/// trainer runs in tract to cache the features of every crop.
pub fn features_model(
    seg: &SegNet,
    seg_config: &SegNetConfig,
    side: usize,
    level: u8,
) -> Result<pb::ModelProto> {
    let mut g = GraphBuilder::new();
    let x = Value::new(
        g.input(INPUT_NAME, &[1, 3, side as i64, side as i64]),
        [1, 3, side, side],
    );
    let f = seg.features_at_onnx(&mut g, &x, level)?;
    g.rename(&f.name, "features");
    g.output("features", &f.dims.map(|d| d as i64));
    let meta = NetMetadata {
        kind: NetKind::Segmentation,
        classes: seg_config.classes.clone(),
        input: InputSpec {
            width: side as u32,
            height: side as u32,
            ..seg_config.input.clone()
        },
        coarse_logits: None,
        pose: None,
    };
    Ok(g.finish("kreisel_pose_features", &meta))
}

#[cfg(test)]
mod tests {
    use super::super::onnx::encode;
    use super::super::parity::{max_abs_diff, random_input, run_tract};
    use super::*;

    fn tiny(blocks: usize) -> PoseHeadConfig {
        PoseHeadConfig {
            features: 5,
            feature_px: 12,
            convs: [6, 7, 8],
            fc: [16, 12],
            blocks,
            feature_mean: vec![0.5, -1.0, 2.0, 0.0, 3.0],
            feature_std: vec![1.0, 2.0, 0.5, 1.0, 4.0],
        }
    }

    fn tract_head(head: &PoseHead, x: &Tensor<4>) -> (Vec<f32>, Vec<usize>) {
        let dims = x.dims();
        let mut g = GraphBuilder::new();
        let input = Value::new(g.input("x", &dims.map(|d| d as i64)), dims);
        let out = head.onnx(&mut g, &input).unwrap();
        g.rename(&out, "y");
        g.output("y", &[1, head.blocks() as i64, BLOCK as i64]);
        let meta = NetMetadata {
            kind: NetKind::Segmentation,
            classes: vec!["background".into()],
            input: InputSpec::default(),
            coarse_logits: None,
            pose: None,
        };
        let bytes = encode(&g.finish("head", &meta));
        let data = values(x.clone(), "x").unwrap();
        run_tract(&bytes, &[(&data, dims)]).unwrap()
    }

    #[test]
    fn burn_and_tract_agree_and_quaternions_are_unit() {
        let device = Device::flex();
        for blocks in [1, 3] {
            let head = PoseHead::new(&tiny(blocks), &device);
            let x = random_input([1, 5, 12, 12], 7, &device);
            let burn = values(head.forward(x.clone()), "y").unwrap();
            let (tract, shape) = tract_head(&head, &x);
            assert_eq!(shape, vec![1, blocks, BLOCK]);
            assert!(max_abs_diff(&burn, &tract) < 1e-5, "{burn:?} {tract:?}");
            for b in burn.chunks(BLOCK) {
                let n: f32 = b[2..].iter().map(|v| v * v).sum();
                assert!((n - 1.0).abs() < 1e-4, "|q|² = {n}");
            }
        }
    }

    #[test]
    fn growing_keeps_old_blocks_and_copies_their_mean() {
        let device = Device::flex();
        let head = PoseHead::new(&tiny(2), &device);
        let x = random_input([1, 5, 12, 12], 9, &device);
        let before = values(head.raw(x.clone()), "before").unwrap();
        let grown = head.grow_blocks(4).unwrap();
        assert_eq!(grown.blocks(), 4);
        let after = values(grown.raw(x), "after").unwrap();
        assert!(max_abs_diff(&before, &after[..12]) < 1e-6);
        for k in 0..BLOCK {
            let mean = (before[k] + before[BLOCK + k]) / 2.0;
            assert!((after[2 * BLOCK + k] - mean).abs() < 1e-5);
            assert!((after[3 * BLOCK + k] - mean).abs() < 1e-5);
        }
        assert!(grown.grow_blocks(3).is_err());
        let copied = PoseHead::new(&tiny(3), &device)
            .copy_block(2, &[0, 1])
            .unwrap();
        let y = values(copied.raw(random_input([1, 5, 12, 12], 10, &device)), "y").unwrap();
        for k in 0..BLOCK {
            assert!((y[2 * BLOCK + k] - (y[k] + y[BLOCK + k]) / 2.0).abs() < 1e-5);
        }
    }

    #[test]
    fn three_convolutions_halve_the_maps_three_times() {
        assert_eq!(tiny(1).reduced_px(), 2);
    }
}
