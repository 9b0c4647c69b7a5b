//! The default segmentation net at the default input (320 × 240, eleven classes: the ten
//! procedural objects and the background) exported by the trainer: burn's forward, tract on the
//! exported file and onnxruntime (`tools/onnx_check.py`, with `onnx.checker` full check) agree
//! on the logits within 1e-4 per 10 of the largest logit (this untrained net's logits reach
//! ~100; `seg_train` checks 1e-4 absolute on a trained net) and on at least 99.99 % of the
//! argmax pixels; the metadata reads back into the `kreisel-models` contract.

use crate::peer;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use kreisel_models::onnx::{InputSpec, NetKind, NetMetadata, BACKGROUND_NAME};
use kreisel_trainer::nets::layers::values;
use kreisel_trainer::nets::onnx::encode;
use kreisel_trainer::nets::parity::{max_abs_diff, metadata_props, run_tract};
use kreisel_trainer::nets::seg::{SegNet, SegNetConfig};
use kreisel_trainer::synth::background::BUILT_IN_PHOTOS;
use kreisel_trainer::train::metrics::argmax;

fn classes() -> Vec<String> {
    let mut c = vec![BACKGROUND_NAME.to_string()];
    c.extend((1..=10).map(|i| format!("object_{i}")));
    c
}

#[test]
fn default_net_burn_tract_and_onnxruntime_agree() {
    let config = SegNetConfig::light(classes(), InputSpec::for_frame(640, 480, 320).unwrap());
    let train_device = Device::flex().autodiff();
    train_device.seed(3);
    let net = SegNet::new(&config, &train_device);
    // The input: real photos (the built-in CC0 backgrounds) scaled to the input and
    // normalised as the metadata says.
    let photos: Vec<Vec<f32>> = BUILT_IN_PHOTOS
        .iter()
        .map(|(_, bytes)| {
            let img = image::load_from_memory(bytes).unwrap().to_rgb8();
            let img =
                image::imageops::resize(&img, 320, 240, image::imageops::FilterType::Triangle);
            let mut v = vec![0f32; 3 * 320 * 240];
            for (i, p) in img.pixels().enumerate() {
                let n = config.input.normalise(p.0);
                for c in 0..3 {
                    v[c * 320 * 240 + i] = n[c];
                }
            }
            v
        })
        .collect();
    // Training-mode forwards move the batch-norm statistics to those of the photos (momentum
    // 0.1: 30 forwards take them 96 % of the way), so the export is checked with statistics
    // that matter.
    for s in 0..30 {
        let batch: Vec<f32> = [s % 4, (s + 1) % 4]
            .iter()
            .flat_map(|&i| photos[i].clone())
            .collect();
        let x = Tensor::<4>::from_data(TensorData::new(batch, [2, 3, 240, 320]), &train_device);
        let _ = net.forward(x);
    }
    let net = net.valid();
    let device = Device::flex();
    // The fifth photo was not used for the statistics.
    let input = photos[4].clone();
    let x = Tensor::<4>::from_data(TensorData::new(input.clone(), [1, 3, 240, 320]), &device);
    let burn = values(net.forward(x), "logits").unwrap();

    let model = net.export(&config).unwrap();
    let bytes = encode(&model);
    let (tract, shape) = run_tract(&bytes, &[(&input, [1, 3, 240, 320])]).unwrap();
    assert_eq!(shape, vec![1, 11, 240, 320]);
    let diff = max_abs_diff(&burn, &tract);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    argmax(&burn, 11, None, &mut a);
    argmax(&tract, 11, None, &mut b);
    let agree = a.iter().zip(&b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64;
    let largest = burn.iter().fold(0f32, |m, v| m.max(v.abs()));
    eprintln!(
        "burn vs tract: max |diff| {diff:.2e} (largest logit {largest:.1}), argmax agreement {agree:.6}; {} bytes",
        bytes.len()
    );
    // f32 rounding differs between the runtimes by a few parts in a million of the values'
    // magnitude: 1e-4 absolute on a trained net's logits (seg_train checks that on the net it
    // trains), here the same relative to an untrained net's larger logits.
    let atol = 1e-4 * (largest / 10.0).max(1.0);
    assert!(diff <= atol, "{diff} > {atol}");
    assert!(agree >= 0.9999, "{agree}");
    // The logits are not degenerate: several classes win somewhere.
    let winners: std::collections::BTreeSet<u8> = a.iter().copied().collect();
    assert!(winners.len() >= 2, "{winners:?}");

    // The metadata reads back through tract into the contract.
    let props = metadata_props(&bytes).unwrap();
    let meta = NetMetadata::from_props("seg.onnx", &props).unwrap();
    assert_eq!(meta.kind, NetKind::Segmentation);
    assert_eq!(meta.classes, classes());
    assert_eq!((meta.input.width, meta.input.height), (320, 240));
    assert_eq!(meta.coarse_logits.as_deref(), Some("coarse_logits"));

    // The robot's runtime cuts the graph at the coarse logits: burn's coarse logits, argmax
    // at 1/4, agree with what the runtime's plan gives.
    let seg =
        kreisel_runtime::net::SegNet::from_bytes(std::path::Path::new("seg.onnx"), &bytes).unwrap();
    assert_eq!(seg.logits_size(), (80, 60));
    let x = Tensor::<4>::from_data(TensorData::new(input.clone(), [1, 3, 240, 320]), &device);
    let coarse_burn = values(net.coarse_logits(x), "coarse logits").unwrap();
    let mut session = seg.session().unwrap();
    session.fill_input(|x| x.copy_from_slice(&input)).unwrap();
    let coarse_tract = session.run(|l| l.to_vec()).unwrap();
    let d = max_abs_diff(&coarse_burn, &coarse_tract);
    assert!(d <= atol, "coarse logits: {d} > {atol}");

    peer::peer_check_within(
        &bytes,
        &input,
        &[1, 3, 240, 320],
        &burn,
        &[1, 11, 240, 320],
        atol,
    );
}
