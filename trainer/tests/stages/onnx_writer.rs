//! The ONNX writer against tract: a graph of every operator the networks use, written by
//! `kreisel_trainer::nets::onnx`, loaded by tract from its bytes and run, agrees with a plain
//! f64 computation of the same layers; the metadata reads back through tract's model
//! properties into the `kreisel-models` contract; and the independent peer
//! (`tools/onnx_check.py`: `onnx.checker` with `full_check`, onnxruntime) accepts the file and
//! computes what tract computed, when `KREISEL_PEER_PYTHON` names a Python with onnx and
//! onnxruntime (`.ci/peer-venv.sh`; with `CI` set it must).

use kreisel_models::onnx::{InputSpec, NetKind, NetMetadata, INPUT_NAME, SEG_OUTPUT_NAME};
use kreisel_trainer::nets::onnx::{encode, GraphBuilder, ResizeMode};
use kreisel_trainer::nets::parity;
use std::collections::BTreeMap;

use crate::peer;
use peer::peer_check;

/// A small deterministic generator (no dependency needed for test data).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

/// NCHW tensor in f64 for the reference.
#[derive(Clone)]
struct T4 {
    h: usize,
    w: usize,
    v: Vec<f64>,
}
impl T4 {
    fn at(&self, c: usize, y: usize, x: usize) -> f64 {
        self.v[(c * self.h + y) * self.w + x]
    }
}

/// tract on the file: the output, its shape, and the metadata it reads back.
fn run_tract(
    bytes: &[u8],
    input: &[f32],
    shape: &[usize],
) -> (Vec<f32>, Vec<usize>, BTreeMap<String, String>) {
    let dims: [usize; 4] = shape.try_into().expect("NCHW");
    let (data, out_shape) =
        parity::run_tract(bytes, &[(input, dims)]).expect("tract runs the file");
    (
        data,
        out_shape,
        parity::metadata_props(bytes).expect("metadata"),
    )
}

fn meta(classes: usize) -> NetMetadata {
    let mut names = vec!["background".to_string()];
    names.extend((1..classes).map(|i| format!("object_{i}")));
    NetMetadata {
        kind: NetKind::Segmentation,
        classes: names,
        input: InputSpec {
            width: 8,
            height: 8,
            ..InputSpec::default()
        },
        coarse_logits: None,
        pose: None,
    }
}

#[test]
fn conv_bn_relu_pool_resize_add_agree_with_a_reference_and_carry_the_metadata() {
    let (c_in, c_out, h, w) = (3usize, 4usize, 6usize, 7usize);
    let mut rng = Lcg(7);
    let x = rng.vec(c_in * h * w);
    let weight = rng.vec(c_out * c_in * 9);
    let bias = rng.vec(c_out);
    let gamma: Vec<f32> = rng.vec(c_out).iter().map(|v| 1.0 + 0.5 * v).collect();
    let beta = rng.vec(c_out);
    let mean = rng.vec(c_out);
    let var: Vec<f32> = rng.vec(c_out).iter().map(|v| 0.5 + 0.4 * v.abs()).collect();
    let eps = 1e-5f32;

    let mut g = GraphBuilder::new();
    let input = g.input(INPUT_NAME, &[1, c_in as i64, h as i64, w as i64]);
    let y1 = g
        .conv(
            &input,
            [c_out as i64, c_in as i64, 3, 3],
            &weight,
            Some(&bias),
            [1, 1],
            [1, 1, 1, 1],
            1,
        )
        .unwrap();
    let y2 = g.batch_norm(&y1, &gamma, &beta, &mean, &var, eps).unwrap();
    let y3 = g.relu(&y2);
    let y4 = g.max_pool(&y3, 3, 2, [1, 1, 1, 1]);
    let y5 = g.resize(
        &y4,
        [1, c_out as i64, h as i64, w as i64],
        ResizeMode::Nearest,
    );
    let y6 = g.add(&y5, &y3);
    g.rename(&y6, SEG_OUTPUT_NAME);
    g.output(SEG_OUTPUT_NAME, &[1, c_out as i64, h as i64, w as i64]);
    let m = meta(c_out);
    let model = g.finish("probe", &m);
    let bytes = encode(&model);
    let (got, shape, props) = run_tract(&bytes, &x, &[1, c_in, h, w]);
    assert_eq!(shape, vec![1, c_out, h, w]);
    // The metadata survives tract's reader and satisfies the contract.
    assert_eq!(NetMetadata::from_props("probe.onnx", &props).unwrap(), m);

    // The reference, in f64.
    let xin = T4 {
        h,
        w,
        v: x.iter().map(|&v| v as f64).collect(),
    };
    let mut y = T4 {
        h,
        w,
        v: vec![0.0; c_out * h * w],
    };
    for o in 0..c_out {
        for yy in 0..h {
            for xx in 0..w {
                let mut s = bias[o] as f64;
                for i in 0..c_in {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (sy, sx) = (yy as i64 + ky - 1, xx as i64 + kx - 1);
                            if sy < 0 || sx < 0 || sy >= h as i64 || sx >= w as i64 {
                                continue;
                            }
                            let wv = weight[((o * c_in + i) * 3 + ky as usize) * 3 + kx as usize];
                            s += wv as f64 * xin.at(i, sy as usize, sx as usize);
                        }
                    }
                }
                let bn = (s - mean[o] as f64) / (var[o] as f64 + eps as f64).sqrt()
                    * gamma[o] as f64
                    + beta[o] as f64;
                y.v[(o * h + yy) * w + xx] = bn.max(0.0);
            }
        }
    }
    let (ph, pw) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
    let mut pooled = vec![0.0f64; c_out * ph * pw];
    for o in 0..c_out {
        for py in 0..ph {
            for px in 0..pw {
                let mut best = f64::NEG_INFINITY;
                for ky in 0..3 {
                    for kx in 0..3 {
                        let (sy, sx) = ((py * 2 + ky) as i64 - 1, (px * 2 + kx) as i64 - 1);
                        if sy >= 0 && sx >= 0 && (sy as usize) < h && (sx as usize) < w {
                            best = best.max(y.at(o, sy as usize, sx as usize));
                        }
                    }
                }
                pooled[(o * ph + py) * pw + px] = best;
            }
        }
    }
    let mut worst = 0.0f64;
    for o in 0..c_out {
        for yy in 0..h {
            for xx in 0..w {
                // Nearest, asymmetric, floor: source = floor(dst · in / out).
                let (sy, sx) = ((yy * ph) / h, (xx * pw) / w);
                let want = pooled[(o * ph + sy) * pw + sx] + y.at(o, yy, xx);
                let got = got[(o * h + yy) * w + xx] as f64;
                worst = worst.max((want - got).abs());
            }
        }
    }
    assert!(worst < 1e-5, "largest difference {worst}");

    peer_check(&bytes, &x, &[1, c_in, h, w], &got, &shape);
}

#[test]
fn bilinear_resize_modes_match_their_definitions() {
    // [[0, 1], [2, 3]] upsampled: half_pixel to 4×4 (PyTorch, align_corners = False) and
    // align_corners to 3×3.
    let x = [0.0f32, 1.0, 2.0, 3.0];
    let cases: [(ResizeMode, usize, Vec<f32>); 2] = [
        (
            ResizeMode::LinearHalfPixel,
            4,
            vec![
                0.0, 0.25, 0.75, 1.0, 0.5, 0.75, 1.25, 1.5, 1.5, 1.75, 2.25, 2.5, 2.0, 2.25, 2.75,
                3.0,
            ],
        ),
        (
            ResizeMode::LinearAlignCorners,
            3,
            vec![0.0, 0.5, 1.0, 1.0, 1.5, 2.0, 2.0, 2.5, 3.0],
        ),
    ];
    for (mode, n, want) in cases {
        let mut g = GraphBuilder::new();
        let input = g.input(INPUT_NAME, &[1, 1, 2, 2]);
        let y = g.resize(&input, [1, 1, n as i64, n as i64], mode);
        g.rename(&y, SEG_OUTPUT_NAME);
        g.output(SEG_OUTPUT_NAME, &[1, 1, n as i64, n as i64]);
        let bytes = encode(&g.finish("resize", &meta(2)));
        let (got, shape, _) = run_tract(&bytes, &x, &[1, 1, 2, 2]);
        assert_eq!(shape, vec![1, 1, n, n]);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-6, "{mode:?}: {got:?} vs {want:?}");
        }
    }
}

#[test]
fn a_weight_that_does_not_fill_its_shape_is_refused_naming_it() {
    let mut g = GraphBuilder::new();
    let e = g.weight("conv_w", &[2, 3], &[1.0; 5]).unwrap_err();
    let e = kreisel_trainer::error::chain(&e);
    assert!(e.contains("conv_w") && e.contains("5 values"), "{e}");
}
