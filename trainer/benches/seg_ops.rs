//! Where the segmentation net's training time goes on burn's CPU backend: forward + backward
//! of each part at the default input (320 × 240, batch 8).
//!
//! `cargo bench --workspace --bench seg_ops`

use burn::tensor::{Device, Distribution, Tensor};
use kreisel_models::onnx::InputSpec;
use kreisel_trainer::nets::crp::Crp;
use kreisel_trainer::nets::layers::{conv, resize};
use kreisel_trainer::nets::rcu::Rcu;
use kreisel_trainer::nets::seg::{SegNet, SegNetConfig};
use std::time::Instant;

fn time(name: &str, reps: usize, f: impl Fn()) {
    f();
    let t = Instant::now();
    for _ in 0..reps {
        f();
    }
    println!(
        "{name:<48} {:8.1} ms",
        t.elapsed().as_secs_f64() * 1e3 / reps as f64
    );
}

fn main() {
    // As `train_seg` does (`kreisel_trainer::memory`).
    kreisel_trainer::memory::keep_freed_memory();
    let d = Device::flex().autodiff();
    let b = 8;
    let x = |c: usize, h: usize, w: usize| {
        Tensor::<4>::random([b, c, h, w], Distribution::Normal(0.0, 1.0), &d).require_grad()
    };
    let classes: Vec<String> = (0..11).map(|i| format!("c{i}")).collect();
    let cfg = SegNetConfig::light(classes, InputSpec::for_frame(640, 480, 320).unwrap());
    let net = SegNet::new(&cfg, &d);
    let img = x(3, 240, 320);
    time("whole net forward", 3, || {
        let _ = net.forward(img.clone()).into_data();
    });
    time("whole net forward + backward", 3, || {
        let _ = net.forward(img.clone()).sum().backward();
    });
    time("coarse logits (the training graph) f + b", 3, || {
        let _ = net.coarse_logits(img.clone()).sum().backward();
    });
    for widths in [[16, 32, 48, 64], [24, 24, 48, 64]] {
        let mut c = cfg.clone();
        c.refine_widths = widths;
        let n = SegNet::new(&c, &d);
        time(
            &format!("coarse logits f + b, refine widths {widths:?}"),
            3,
            || {
                let _ = n.coarse_logits(img.clone()).sum().backward();
            },
        );
    }
    time("backbone forward + backward", 3, || {
        let f = net.backbone.forward(img.clone());
        let _ = (f[0].clone().sum() + f[3].clone().sum()).backward();
    });
    for k in [7, 3] {
        let stem = conv(3, 16, k, 2, false, &d);
        time(&format!("stem conv {k}x{k}/2 3->16 f+b"), 3, || {
            let _ = stem.forward(img.clone()).sum().backward();
        });
    }
    let f32_ = x(32, 60, 80);
    let c3 = conv(32, 32, 3, 1, false, &d);
    time("conv 3x3 32->32 at 60x80 f+b", 5, || {
        let _ = c3.forward(f32_.clone()).sum().backward();
    });
    let rcu = Rcu::new(32, &d);
    time("RCU 32 at 60x80 f+b", 5, || {
        let _ = rcu.forward(f32_.clone()).sum().backward();
    });
    let crp = Crp::new(32, 2, &d);
    time("CRP 32, 2 stages at 60x80 f+b", 5, || {
        let _ = crp.forward(f32_.clone()).sum().backward();
    });
    time("max pool 5x5/1 at 60x80x32 f+b", 5, || {
        let _ = kreisel_trainer::nets::layers::pool_same(f32_.clone(), 5)
            .sum()
            .backward();
    });
    let l = x(11, 60, 80);
    time("bilinear resize 60x80 -> 240x320, 11 ch f+b", 5, || {
        let _ = resize(l.clone(), [240, 320]).sum().backward();
    });
    let big = x(11, 240, 320);
    time("log_softmax over 11 ch at 240x320 f+b", 5, || {
        let _ = burn::tensor::activation::log_softmax(big.clone(), 1)
            .sum()
            .backward();
    });
}
