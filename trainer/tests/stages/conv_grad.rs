//! The training backend's 2D convolution, forward and both gradients, against direct sums.
//!
//! Kreisel builds burn's CPU backend with its own convolution path (`vendor/burn-flex`,
//! `src/ops/conv_gemm.rs`: im2col and one matrix product per batch item, forward and both
//! gradients). This checks it through burn's public API and autodiff, as the trainer uses it,
//! on the geometries the nets use (3 × 3 stride 1 and 2, the 7 × 7 stem, 1 × 1) and the ones they
//! might (dilation, groups, asymmetric padding, bias, a non-contiguous input), and that the
//! results do not depend on the number of threads.

use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor, TensorData};

#[derive(Clone, Copy)]
struct Case {
    n: usize,
    ci: usize,
    co: usize,
    h: usize,
    w: usize,
    k: [usize; 2],
    stride: [usize; 2],
    /// (begin, end) per axis.
    pad: [(usize, usize); 2],
    dilation: [usize; 2],
    groups: usize,
    bias: bool,
}

impl Case {
    fn out(&self) -> [usize; 2] {
        let o = |i: usize, size: usize| {
            (size + self.pad[i].0 + self.pad[i].1 - self.dilation[i] * (self.k[i] - 1) - 1)
                / self.stride[i]
                + 1
        };
        [o(0, self.h), o(1, self.w)]
    }
}

fn values(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")
}

/// Forward, dx, dw and db of `Σ r · conv(x, w, b)` by direct sums.
fn reference(
    c: &Case,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    r: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let [oh, ow] = c.out();
    let (cig, cog) = (c.ci / c.groups, c.co / c.groups);
    let mut y = vec![0.0f64; c.n * c.co * oh * ow];
    let mut dx = vec![0.0f64; x.len()];
    let mut dw = vec![0.0f64; w.len()];
    let mut db = vec![0.0f64; c.co];
    for n in 0..c.n {
        for o in 0..c.co {
            let g = o / cog;
            for oy in 0..oh {
                for ox in 0..ow {
                    let yi = ((n * c.co + o) * oh + oy) * ow + ox;
                    let ry = r[yi] as f64;
                    let mut acc = if c.bias { b[o] as f64 } else { 0.0 };
                    db[o] += ry;
                    for cl in 0..cig {
                        let ch = g * cig + cl;
                        for ky in 0..c.k[0] {
                            for kx in 0..c.k[1] {
                                let iy = (oy * c.stride[0] + ky * c.dilation[0]) as isize
                                    - c.pad[0].0 as isize;
                                let ix = (ox * c.stride[1] + kx * c.dilation[1]) as isize
                                    - c.pad[1].0 as isize;
                                if iy < 0 || ix < 0 || iy >= c.h as isize || ix >= c.w as isize {
                                    continue;
                                }
                                let xi = ((n * c.ci + ch) * c.h + iy as usize) * c.w + ix as usize;
                                let wi = ((o * cig + cl) * c.k[0] + ky) * c.k[1] + kx;
                                acc += x[xi] as f64 * w[wi] as f64;
                                dx[xi] += ry * w[wi] as f64;
                                dw[wi] += ry * x[xi] as f64;
                            }
                        }
                    }
                    y[yi] = acc;
                }
            }
        }
    }
    let f = |v: Vec<f64>| v.into_iter().map(|v| v as f32).collect();
    (f(y), f(dx), f(dw), f(db))
}

fn assert_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        err <= 1e-5 * scale,
        "{what}: max abs error {err:e} against a largest value of {scale}"
    );
}

/// Deterministic values in [-1, 1) (a 64-bit LCG), so that runs can be compared bit for bit.
fn noise(len: usize, seed: u64) -> Vec<f32> {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn tensor<const D: usize>(shape: [usize; D], seed: u64, d: &Device) -> Tensor<D> {
    let len = shape.iter().product();
    Tensor::from_data(TensorData::new(noise(len, seed), shape), d)
}

/// Runs `c` through burn with autodiff; checks y, dx, dw, db against the direct sums and
/// returns them.
fn burn_run(c: &Case, transposed_input: bool, seed: u64) -> [Vec<f32>; 4] {
    let d = Device::flex().autodiff();
    let [oh, ow] = c.out();
    let x0 = if transposed_input {
        // Made as [n, ci, w, h] and swapped: a strided view, not contiguous.
        tensor([c.n, c.ci, c.w, c.h], seed, &d).swap_dims(2, 3)
    } else {
        tensor([c.n, c.ci, c.h, c.w], seed, &d)
    };
    let w0 = tensor([c.co, c.ci / c.groups, c.k[0], c.k[1]], seed + 1, &d);
    let b0 = tensor([c.co], seed + 2, &d);
    let r = tensor([c.n, c.co, oh, ow], seed + 3, &d);
    let x = x0.clone().require_grad();
    let w = w0.clone().require_grad();
    let b = b0.clone().require_grad();
    let options = ConvOptions::new_with_padding(c.stride, c.pad, c.dilation, c.groups);
    let y = conv2d(x.clone(), w.clone(), c.bias.then(|| b.clone()), options);
    let grads = (y.clone() * r.clone()).sum().backward();
    let (xv, wv, bv, rv) = (
        values(x0),
        values(w0),
        b0.into_data().try_to_vec::<f32>().expect("f32"),
        values(r),
    );
    let (ry, rdx, rdw, rdb) = reference(c, &xv, &wv, &bv, &rv);
    let got_y = values(y);
    let got_dx = values(x.grad(&grads).expect("x has a gradient"));
    let got_dw = values(w.grad(&grads).expect("w has a gradient"));
    assert_close("forward", &got_y, &ry);
    assert_close("input gradient", &got_dx, &rdx);
    assert_close("weight gradient", &got_dw, &rdw);
    let got_db = if c.bias {
        let db = b.grad(&grads).expect("b has a gradient");
        let db = db.into_data().try_to_vec::<f32>().expect("f32");
        assert_close("bias gradient", &db, &rdb);
        db
    } else {
        vec![]
    };
    [got_y, got_dx, got_dw, got_db]
}

fn case(ci: usize, co: usize, k: usize, stride: usize, pad: usize) -> Case {
    Case {
        n: 3,
        ci,
        co,
        h: 13,
        w: 17,
        k: [k, k],
        stride: [stride, stride],
        pad: [(pad, pad), (pad, pad)],
        dilation: [1, 1],
        groups: 1,
        bias: false,
    }
}

#[test]
fn convolutions_and_their_gradients_match_direct_sums() {
    let mut cases = vec![
        // The nets' own: 3 × 3 stride 1 and 2, the 7 × 7 / 2 stem from 3 channels, 1 × 1.
        case(8, 12, 3, 1, 1),
        case(16, 8, 3, 2, 1),
        case(3, 16, 7, 2, 3),
        case(3, 16, 3, 2, 1),
        case(12, 10, 1, 1, 0),
        case(9, 5, 1, 2, 0),
    ];
    cases.push(Case {
        dilation: [2, 3],
        ..case(6, 7, 3, 1, 2)
    });
    cases.push(Case {
        groups: 2,
        bias: true,
        ..case(8, 6, 3, 1, 1)
    });
    // A 3 × 5 kernel with uneven padding, stride 2 down the rows (im2col) and stride 1
    // (the shifted products, `conv_gemm.rs`).
    let uneven = Case {
        k: [3, 5],
        stride: [2, 1],
        pad: [(0, 2), (1, 3)],
        bias: true,
        ..case(5, 4, 3, 1, 1)
    };
    cases.push(uneven);
    cases.push(Case {
        stride: [1, 1],
        ..uneven
    });
    cases.push(Case {
        n: 1,
        h: 5,
        w: 4,
        ..case(4, 3, 3, 1, 1)
    });
    // More of the shifted products: no padding, padding wider than the kernel needs, a map
    // larger than one block of the products (100 × 102 padded positions, 5 461 a block for 12
    // channels), and 24 input channels (the weight gradient keeps im2col above 16).
    cases.push(case(5, 6, 3, 1, 0));
    cases.push(case(5, 6, 3, 1, 2));
    cases.push(Case {
        n: 2,
        h: 100,
        w: 100,
        ..case(12, 12, 3, 1, 1)
    });
    cases.push(Case {
        n: 2,
        h: 9,
        w: 11,
        ..case(24, 8, 3, 1, 1)
    });
    for (i, c) in cases.iter().enumerate() {
        burn_run(c, false, 7 + i as u64);
    }
    // A strided (transposed) input view.
    burn_run(&case(8, 12, 3, 1, 1), true, 99);
}

#[test]
fn gradients_do_not_depend_on_the_number_of_threads() {
    let c = Case {
        n: 5,
        ..case(16, 16, 3, 1, 1)
    };
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a 1-thread pool")
        .install(|| burn_run(&c, false, 5));
    let three = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .expect("a 3-thread pool")
        .install(|| burn_run(&c, false, 5));
    for (a, b) in one.iter().zip(&three) {
        assert!(
            a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "results differ between 1 and 3 threads"
        );
    }
}
