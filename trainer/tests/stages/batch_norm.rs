//! The training backend's batch norm, against direct sums in f64: the training forward (the
//! batch's statistics), the gradients of the input, the scale and the shift, the running
//! statistics it leaves, and the inference form on those statistics.
//!
//! Kreisel builds burn's CPU backend from `vendor/burn-flex`, which computes batch norm in
//! fused kernels (`src/ops/batch_norm.rs` there) where burn composes it out of tensor
//! operations. This checks them through burn's public module and autodiff.

use burn::module::{Module, Param};
use burn::nn::BatchNormConfig;
use burn::tensor::{Device, Tensor, TensorData};

/// Values with a per-channel offset and spread, so that centring and scaling both matter.
fn values(n: usize, c: usize, block: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut out = Vec::with_capacity(n * c * block);
    for _ in 0..n {
        for ch in 0..c {
            for _ in 0..block {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let u = (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
                out.push((3.0 * ch as f64 - 2.0 + u * (1.0 + ch as f64)) as f32);
            }
        }
    }
    out
}

fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32")
}

fn assert_close(got: &[f32], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g as f64 - w).abs() <= tol * (1.0 + w.abs()),
            "{what}[{i}] = {g}, want {w}"
        );
    }
}

#[test]
fn batch_norm_training_gradients_and_inference_match_direct_sums() {
    let d = Device::flex().autodiff();
    let eps = 1e-5;
    for (n, c, h, w) in [(2, 3, 5, 7), (4, 2, 1, 1), (1, 5, 9, 3), (3, 4, 6, 10)] {
        let block = h * w;
        let xv = values(n, c, block, 7 + n as u64);
        let rv = values(n, c, block, 99 + c as u64);
        let gv: Vec<f32> = (0..c).map(|i| 0.5 + 0.25 * i as f32).collect();
        let bv: Vec<f32> = (0..c).map(|i| 0.1 - 0.2 * i as f32).collect();
        let mut bn = BatchNormConfig::new(c).init(&d);
        bn.gamma = Param::from_tensor(Tensor::from_data(TensorData::new(gv.clone(), [c]), &d));
        bn.beta = Param::from_tensor(Tensor::from_data(TensorData::new(bv.clone(), [c]), &d));
        let x =
            Tensor::<4>::from_data(TensorData::new(xv.clone(), [n, c, h, w]), &d).require_grad();
        let r = Tensor::<4>::from_data(TensorData::new(rv.clone(), [n, c, h, w]), &d);
        let y = bn.forward(x.clone());
        let grads = (y.clone() * r).sum().backward();

        // Direct sums.
        let at = |b: usize, ch: usize, i: usize| (b * c + ch) * block + i;
        let m = (n * block) as f64;
        let (mut want_y, mut want_dx) = (vec![0.0; xv.len()], vec![0.0; xv.len()]);
        let (mut want_dg, mut want_db) = (vec![0.0; c], vec![0.0; c]);
        let (mut means, mut vars) = (vec![0.0; c], vec![0.0; c]);
        for ch in 0..c {
            let all = || (0..n).flat_map(move |b| (0..block).map(move |i| at(b, ch, i)));
            let mean = all().map(|k| xv[k] as f64).sum::<f64>() / m;
            let var = all().map(|k| (xv[k] as f64 - mean).powi(2)).sum::<f64>() / m;
            let sd = (var + eps).sqrt();
            let xhat = |k: usize| (xv[k] as f64 - mean) / sd;
            let g = gv[ch] as f64;
            want_db[ch] = all().map(|k| rv[k] as f64).sum();
            want_dg[ch] = all().map(|k| rv[k] as f64 * xhat(k)).sum();
            for k in all() {
                want_y[k] = g * xhat(k) + bv[ch] as f64;
                want_dx[k] = g / sd * (rv[k] as f64 - want_db[ch] / m - xhat(k) * want_dg[ch] / m);
            }
            (means[ch], vars[ch]) = (mean, var);
        }
        let case = format!("{n}×{c}×{h}×{w}");
        assert_close(&vec_of(y), &want_y, 1e-5, &format!("y, {case}"));
        let dx = vec_of(x.grad(&grads).expect("x has a gradient"));
        assert_close(&dx, &want_dx, 1e-4, &format!("dx, {case}"));
        let dg = vec_of(bn.gamma.val().grad(&grads).expect("gamma has a gradient"));
        assert_close(&dg, &want_dg, 1e-4, &format!("dgamma, {case}"));
        let db = vec_of(bn.beta.val().grad(&grads).expect("beta has a gradient"));
        assert_close(&db, &want_db, 1e-4, &format!("dbeta, {case}"));

        // The running statistics moved by burn's momentum (0.1) from 0 and 1.
        let run_mean: Vec<f64> = means.iter().map(|v| 0.1 * v).collect();
        let run_var: Vec<f64> = vars.iter().map(|v| 0.9 + 0.1 * v).collect();
        let got_mean = vec_of(bn.running_mean.value_sync());
        let got_var = vec_of(bn.running_var.value_sync());
        assert_close(&got_mean, &run_mean, 1e-5, &format!("running mean, {case}"));
        assert_close(&got_var, &run_var, 1e-5, &format!("running var, {case}"));

        // Inference on another device: the running statistics.
        let infer = Device::flex();
        let xi = Tensor::<4>::from_data(TensorData::new(xv.clone(), [n, c, h, w]), &infer);
        let bn_i = bn.valid();
        let yi = vec_of(bn_i.forward(xi));
        let want_yi: Vec<f64> = (0..xv.len())
            .map(|k| {
                let ch = (k / block) % c;
                (xv[k] as f64 - run_mean[ch]) / (run_var[ch] + eps).sqrt() * gv[ch] as f64
                    + bv[ch] as f64
            })
            .collect();
        assert_close(&yi, &want_yi, 1e-5, &format!("inference, {case}"));
    }
}
