//! The training backend's 2D max pool, forward and gradient, against direct maxima.
//!
//! Kreisel builds burn's CPU backend from `vendor/burn-flex`, whose max pool computes each
//! axis's window bounds once per call instead of per output element, and pools a 2D map along
//! one axis with stride 1 (`1 × k`, `k × 1`) in loops of its own. This checks it through
//! burn's public API and autodiff, on the pools the nets use: the stem's 3 × 3 stride 2 with
//! padding 1, and the chained residual pooling's separable 5 × 1 and 1 × 5 with "same" padding.

use crate::common;
use burn::tensor::module::max_pool2d;
use burn::tensor::ops::MaxPoolOptions;

/// Distinct values (a shuffled ramp): no ties, so the argmax is unique.
fn distinct(len: usize, seed: u64) -> Vec<f32> {
    let mut v: Vec<f32> = (0..len).map(|i| i as f32 / len as f32 - 0.5).collect();
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    for i in (1..len).rev() {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        v.swap(i, (s >> 33) as usize % (i + 1));
    }
    v
}

#[test]
fn max_pool_and_its_gradient_match_direct_maxima() {
    // (n, c, h, w, kernel, stride, padding)
    let cases = [
        (2, 3, 12, 16, [3, 3], [2, 2], [1, 1]),
        (2, 4, 15, 20, [5, 1], [1, 1], [2, 0]),
        (1, 5, 15, 20, [1, 5], [1, 1], [0, 2]),
        (2, 2, 7, 9, [3, 2], [2, 3], [1, 0]),
    ];
    // With ties too (values on a coarse grid): the first maximum in window order wins, so
    // the gradient goes where burn's generic loop sends it.
    for ((n, c, h, w, k, s, p), ties) in cases
        .iter()
        .copied()
        .flat_map(|case| [(case, false), (case, true)])
    {
        let out = |i: usize, size: usize| (size + 2 * p[i] - k[i]) / s[i] + 1;
        let (oh, ow) = (out(0, h), out(1, w));
        let mut xv = distinct(n * c * h * w, 7);
        if ties {
            xv.iter_mut().for_each(|v| *v = (*v * 6.0).round());
        }
        let rv = distinct(n * c * oh * ow, 11);
        let (got_y, got_dx) = common::values_and_gradient(&xv, [n, c, h, w], &rv, |x| {
            max_pool2d(x, MaxPoolOptions::new(k).with_stride(s).with_padding(p))
        });
        let mut want_y = vec![f32::NEG_INFINITY; n * c * oh * ow];
        let mut want_dx = vec![0.0f32; xv.len()];
        for plane in 0..n * c {
            for oy in 0..oh {
                for ox in 0..ow {
                    let o = plane * oh * ow + oy * ow + ox;
                    let mut best = None;
                    for ky in 0..k[0] {
                        for kx in 0..k[1] {
                            let iy = (oy * s[0] + ky) as isize - p[0] as isize;
                            let ix = (ox * s[1] + kx) as isize - p[1] as isize;
                            if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                continue;
                            }
                            let i = plane * h * w + iy as usize * w + ix as usize;
                            if best.is_none_or(|b: usize| xv[i] > xv[b]) {
                                best = Some(i);
                            }
                        }
                    }
                    let b = best.expect("every window overlaps the input");
                    want_y[o] = xv[b];
                    want_dx[b] += rv[o];
                }
            }
        }
        let case =
            format!("{n}×{c}×{h}×{w}, kernel {k:?}, stride {s:?}, padding {p:?}, ties {ties}");
        assert_eq!(got_y, want_y, "forward, {case}");
        for (i, (g, e)) in got_dx.iter().zip(&want_dx).enumerate() {
            assert!((g - e).abs() <= 1e-6, "dx[{i}] = {g}, want {e}, {case}");
        }
        // The gradient reaches more than one input per window row: the test can fail.
        assert!(want_dx.iter().filter(|v| **v != 0.0).count() > n * c);
    }
}
