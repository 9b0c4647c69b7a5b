//! A short segmentation training on scenes synthesised from two simulated captures (the real
//! pipeline: capture → object model → `run_synth` → `train_seg`): the loss falls, validation
//! mIoU rises above the untrained net's, the exported file agrees with burn, a rerun with a
//! larger budget resumes from the checkpoint, `--from` grows the net for a new class, and bad
//! datasets are refused naming the file.

use crate::common;

use kreisel_trainer::synth::run::{run_synth, Quiet, SynthConfig};
use kreisel_trainer::train::data::Crop;
use kreisel_trainer::train::seg::{train_seg, SegReport, SegTrainConfig, TrainState};
use std::path::{Path, PathBuf};

fn dataset(models: &[PathBuf], dir: &Path, scenes: u32) {
    let mut c = SynthConfig {
        seed: 4,
        seg_scenes: scenes,
        val_fraction: 0.25,
        distractors: 4,
        ..SynthConfig::default()
    };
    (c.seg.width_px, c.seg.height_px) = (160, 120);
    c.pose.per_view = 1;
    c.pose.size_px = 32;
    c.backgrounds.bin_scenes = 2;
    run_synth(models, dir, &c, false, &Quiet).expect("synthetic data");
}

fn small(epochs: u32) -> SegTrainConfig {
    let mut c = SegTrainConfig {
        seed: 1,
        epochs: Some(epochs),
        batch: 4,
        learning_rate: 3e-3,
        loader_threads: 1,
        ..SegTrainConfig::default()
    };
    c.backbone.widths = [8, 16, 24, 32];
    c.refine_widths = [8, 16, 24, 24];
    c
}

fn read_state(out: &Path) -> TrainState {
    serde_json::from_slice(&std::fs::read(out.join("checkpoint/state.json")).unwrap()).unwrap()
}

#[test]
fn training_learns_resumes_and_grows() {
    let tmp = tempfile::tempdir().unwrap();
    let bottle = common::model_dir("spray_bottle", 8);
    let brush = common::model_dir("brush", 8);
    let two = tmp.path().join("two");
    dataset(&[bottle.clone(), brush.clone()], &two, 96);

    let nets = tmp.path().join("nets");
    let t = std::time::Instant::now();
    let r: SegReport = train_seg(&two, &nets, &small(8), &Quiet).expect("training");
    eprintln!(
        "8 epochs in {:.1} s: mIoU {:.3} (informed {:.3}), {:.1} img/s, curve {:?}",
        t.elapsed().as_secs_f64(),
        r.val_miou,
        r.val_miou_informed,
        r.images_per_s,
        r.curve
            .validations
            .iter()
            .map(|p| (p.val_miou, p.train_loss))
            .collect::<Vec<_>>()
    );
    let v = &r.curve.validations;
    assert_eq!(
        v.len(),
        9,
        "the untrained net and every epoch are validated"
    );
    assert_eq!(v[0].steps, 0);
    let first_loss = r.curve.loss.first().unwrap().1;
    let last_loss = r.curve.loss.last().unwrap().1;
    assert!(
        last_loss < 0.7 * first_loss,
        "loss {first_loss} → {last_loss}"
    );
    assert!(
        r.val_miou > v[0].val_miou + 0.08,
        "mIoU {} → {}",
        v[0].val_miou,
        r.val_miou
    );
    assert!(r.val_miou_informed >= r.val_miou - 1e-9);
    assert!(r.per_class_iou.contains_key("spray_bottle") && r.per_class_iou.contains_key("brush"));
    assert!(
        r.export.max_abs_diff <= 1e-4 && r.export.argmax_agreement >= 0.9999,
        "{:?}",
        r.export
    );
    for f in [
        "seg.onnx",
        "seg_report.json",
        "seg_curves.png",
        "seg_examples.png",
        "seg_net.json",
        "seg.safetensors",
    ] {
        assert!(nets.join(f).is_file(), "{f}");
    }
    let png = image::open(nets.join("seg_curves.png")).unwrap();
    assert!(png.width() > 100);

    // A rerun with a larger budget resumes: the steps go on from the checkpoint.
    let before = read_state(&nets);
    assert_eq!(before.epoch, 8);
    let r7 = train_seg(&two, &nets, &small(10), &Quiet).expect("resumed training");
    assert_eq!(r7.steps, before.steps * 10 / 8);
    assert_eq!(r7.curve.validations.len(), 11);
    assert_eq!(
        &r7.curve.validations[..9],
        &r.curve.validations[..],
        "history kept"
    );
    // The same budget again trains nothing more.
    let again = train_seg(&two, &nets, &small(10), &Quiet).unwrap();
    assert_eq!(again.steps, r7.steps);
    // Another seed is another training: refused, naming the checkpoint.
    let mut other = small(10);
    other.seed = 9;
    let e = format!(
        "{:#}",
        anyhow_like(train_seg(&two, &nets, &other, &Quiet).unwrap_err())
    );
    assert!(e.contains("state.json"), "{e}");

    // --from: a third class grown into the classifier, the old ones kept.
    let roll = common::model_dir("paper_roll", 8);
    let three = tmp.path().join("three");
    dataset(&[bottle, brush, roll], &three, 96);
    let grown_dir = tmp.path().join("grown");
    let mut grow = small(3);
    grow.from = Some(nets.clone());
    let g = train_seg(&three, &grown_dir, &grow, &Quiet).expect("grown training");
    eprintln!(
        "grown: mIoU {:.3} per class {:?}",
        g.val_miou, g.per_class_iou
    );
    assert_eq!(g.new_classes, vec!["paper_roll".to_string()]);
    assert_eq!(g.net.classes.len(), 4);
    assert!(
        g.train_scenes_per_epoch < 72,
        "a reduced share of the old scenes"
    );
    assert!(
        g.per_class_iou["spray_bottle"] > 0.02,
        "{:?}",
        g.per_class_iou
    );
    // Before any step the grown net already knows an old class: a net that calls everything
    // background scores at most 1/4 with four classes.
    assert!(
        g.curve.validations[0].val_miou > 0.25,
        "{:?}",
        g.curve.validations[0]
    );

    // --freeze-backbone: the same growth, the backbone's weights and statistics exactly the
    // starting net's, the rest trained. Without a trained backbone to keep it is refused.
    // The validation before training runs on 4 scenes (`progress_val_scenes`), the final one
    // on all of them.
    let frozen_dir = tmp.path().join("frozen");
    let mut frozen = small(1);
    frozen.from = Some(nets.clone());
    frozen.freeze_backbone = true;
    frozen.progress_val_scenes = Some(4);
    let f = train_seg(&three, &frozen_dir, &frozen, &Quiet).expect("frozen-backbone training");
    let scenes: Vec<usize> = f.curve.validations.iter().map(|p| p.val_scenes).collect();
    assert_eq!(scenes, vec![4, f.val_scenes], "validations' scenes");
    assert!(f.val_scenes > 4);
    let start = std::fs::read(nets.join("seg.safetensors")).unwrap();
    let after = std::fs::read(frozen_dir.join("seg.safetensors")).unwrap();
    let (start, after) = (
        safetensors::SafeTensors::deserialize(&start).unwrap(),
        safetensors::SafeTensors::deserialize(&after).unwrap(),
    );
    let (mut kept, mut trained) = (0, 0);
    for (name, t) in after.tensors() {
        let Ok(s) = start.tensor(&name) else { continue };
        if name.starts_with("backbone.") {
            assert_eq!(s.data(), t.data(), "{name} moved with a frozen backbone");
            kept += 1;
        } else if s.data() != t.data() {
            trained += 1;
        }
    }
    assert!(kept > 10 && trained > 10, "kept {kept}, trained {trained}");
    let mut unfrozen = small(1);
    unfrozen.freeze_backbone = true;
    let e = format!(
        "{:#}",
        anyhow_like(train_seg(&three, &tmp.path().join("y"), &unfrozen, &Quiet).unwrap_err())
    );
    assert!(e.contains("freeze_backbone") && e.contains("--from"), "{e}");

    // --crop: the growth on windows of 80 × 64 centred on the new class, validated and
    // exported on whole frames; validations at least 1e6 s apart leave the one before
    // training and the last. A window larger than the frame is refused naming the option.
    // The linear probe before it (--probe-steps) lowers the loss on its cached windows.
    let mut cropped = small(2);
    cropped.probe_steps = 40;
    cropped.from = Some(nets.clone());
    cropped.augment.crop = Some(Crop {
        width: 80,
        height: 64,
        focus: 1.0,
    });
    cropped.progress_val_every_s = Some(1e6);
    let c = train_seg(&three, &tmp.path().join("cropped"), &cropped, &Quiet)
        .expect("training on windows");
    assert_eq!(
        c.curve
            .validations
            .iter()
            .map(|p| p.epoch)
            .collect::<Vec<_>>(),
        vec![0.0, 2.0],
        "validations"
    );
    assert!(c.per_class_iou.contains_key("paper_roll"));
    let probe = c.probe.as_ref().expect("the probe ran");
    assert_eq!(probe.steps, 40);
    assert!(probe.windows > 0, "{probe:?}");
    assert!(probe.loss_after < probe.loss_before, "{probe:?}");
    assert!(
        g.probe.is_none(),
        "no probe unless asked for: {:?}",
        g.probe
    );
    assert!(
        c.export.max_abs_diff <= 1e-4 && c.export.argmax_agreement >= 0.9999,
        "{:?}",
        c.export
    );
    assert_eq!(c.config.augment.crop, cropped.augment.crop);
    let mut too_wide = cropped.clone();
    too_wide.augment.crop = Some(Crop {
        width: 200,
        height: 64,
        focus: 0.5,
    });
    let e = format!(
        "{:#}",
        anyhow_like(train_seg(&three, &tmp.path().join("w"), &too_wide, &Quiet).unwrap_err())
    );
    assert!(e.contains("crop") && e.contains("200×64"), "{e}");
    assert!(!tmp.path().join("w").exists(), "refused before writing");

    // The classes of --from must begin the dataset's: the two-class net cannot grow into a
    // dataset that starts with another class.
    let swapped = tmp.path().join("swapped");
    dataset(
        &[roll_dir(), common::model_dir("spray_bottle", 8)],
        &swapped,
        16,
    );
    let e = format!(
        "{:#}",
        anyhow_like(train_seg(&swapped, &tmp.path().join("x"), &grow, &Quiet).unwrap_err())
    );
    assert!(
        e.contains("classes.json") && e.contains("seg_net.json"),
        "{e}"
    );
}

fn roll_dir() -> PathBuf {
    common::model_dir("paper_roll", 8)
}

/// The whole cause chain of an error, as the CLI prints it.
fn anyhow_like(e: kreisel_trainer::error::TrainError) -> String {
    kreisel_trainer::error::chain(&e)
}

#[test]
fn incomplete_or_foreign_datasets_are_refused_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let e = train_seg(tmp.path(), &tmp.path().join("n"), &small(1), &Quiet).unwrap_err();
    let text = anyhow_like(e);
    assert!(
        text.contains("summary.json") && text.contains("missing"),
        "{text}"
    );

    let bottle = common::model_dir("spray_bottle", 8);
    let d = tmp.path().join("d");
    dataset(&[bottle], &d, 12);
    let summary = d.join("summary.json");
    let text = std::fs::read_to_string(&summary).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["format_version"] = serde_json::json!(1);
    std::fs::write(&summary, serde_json::to_string(&v).unwrap()).unwrap();
    let e = anyhow_like(train_seg(&d, &tmp.path().join("n"), &small(1), &Quiet).unwrap_err());
    assert!(
        e.contains("summary.json") && e.contains("format version 1"),
        "{e}"
    );
    std::fs::write(&summary, text).unwrap();
    // A label PNG that is gone.
    std::fs::remove_file(d.join("seg/train/labels/000002.png")).unwrap();
    let e = anyhow_like(train_seg(&d, &tmp.path().join("n"), &small(1), &Quiet).unwrap_err());
    assert!(e.contains("000002.png"), "{e}");
}
