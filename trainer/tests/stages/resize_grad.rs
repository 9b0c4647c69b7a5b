//! The training backend's bilinear resize (half-pixel centres, `align_corners = false`: the
//! nets' [`kreisel_trainer::nets::layers::resize`]), forward and gradient, against the direct
//! definition.
//!
//! `vendor/burn-flex` computes each axis's source taps and weights once per call instead of
//! once per output element; the arithmetic per element is upstream's, in upstream's order, so
//! the forward pass must agree bit for bit and the gradient's sums to rounding.

use crate::common;
use kreisel_trainer::nets::layers::resize;

/// Source taps and the second tap's weight of output coordinate `o` (upstream's formula).
fn taps(o: usize, n_in: usize, n_out: usize) -> (usize, usize, f32) {
    let c = (o as f64 + 0.5) * (n_in as f64 / n_out as f64) - 0.5;
    let low = c.floor().max(0.0) as usize;
    (
        low,
        (low + 1).min(n_in - 1),
        (c - low as f64).max(0.0) as f32,
    )
}

#[test]
fn bilinear_resize_and_its_gradient_match_the_definition() {
    // (n, c, h, w) → (out h, out w): up ×2 and ×4 as the refinement and the logits use it, a
    // shrink, and sizes that are no multiple of each other.
    let cases = [
        ((2, 3, 8, 10), (16, 20)),
        ((1, 4, 6, 8), (24, 32)),
        ((2, 2, 15, 20), (8, 10)),
        ((1, 3, 7, 5), (11, 13)),
    ];
    for ((n, c, h, w), (oh, ow)) in cases {
        let xv: Vec<f32> = (0..n * c * h * w)
            .map(|i| ((i * 37 % 101) as f32 / 50.0 - 1.0) * 1.3)
            .collect();
        let rv: Vec<f32> = (0..n * c * oh * ow)
            .map(|i| (i * 53 % 97) as f32 / 97.0 - 0.4)
            .collect();
        let (got_y, got_dx) =
            common::values_and_gradient(&xv, [n, c, h, w], &rv, |x| resize(x, [oh, ow]));
        let mut want_y = vec![0.0f32; n * c * oh * ow];
        let mut want_dx = vec![0.0f32; xv.len()];
        for plane in 0..n * c {
            let at = |y: usize, x: usize| plane * h * w + y * w + x;
            for oy in 0..oh {
                let (y0, y1, wy) = taps(oy, h, oh);
                for ox in 0..ow {
                    let (x0, x1, wx) = taps(ox, w, ow);
                    let o = plane * oh * ow + oy * ow + ox;
                    want_y[o] = xv[at(y0, x0)] * (1.0 - wx) * (1.0 - wy)
                        + xv[at(y0, x1)] * wx * (1.0 - wy)
                        + xv[at(y1, x0)] * (1.0 - wx) * wy
                        + xv[at(y1, x1)] * wx * wy;
                    let g = rv[o];
                    want_dx[at(y0, x0)] += g * (1.0 - wx) * (1.0 - wy);
                    want_dx[at(y0, x1)] += g * wx * (1.0 - wy);
                    want_dx[at(y1, x0)] += g * (1.0 - wx) * wy;
                    want_dx[at(y1, x1)] += g * wx * wy;
                }
            }
        }
        let case = format!("{n}×{c}×{h}×{w} → {oh}×{ow}");
        let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got_y), bits(&want_y), "forward, {case}");
        for (i, (g, e)) in got_dx.iter().zip(&want_dx).enumerate() {
            assert!((g - e).abs() <= 1e-5, "dx[{i}] = {g}, want {e}, {case}");
        }
        // Not a copy: the output mixes neighbours.
        assert!(want_y.iter().filter(|v| !xv.contains(v)).count() > n * c);
    }
}
