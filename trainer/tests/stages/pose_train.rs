//! A short pose training on samples synthesised from two simulated captures, on the features
//! of a segmentation net trained on the same dataset (the real pipeline: capture → object model
//! → `run_synth` → `train_seg` → `train_pose`): the loss falls and the validation errors fall
//! below the untrained head's, the exported `pose.onnx` agrees with burn in tract and in
//! onnxruntime and reads back into the `kreisel-models` contract, the feature cache is reused,
//! `--from` adds a class keeping the old blocks, and bad input is refused naming the file.

use crate::common;
use crate::peer;

use kreisel_models::onnx::{NetKind, NetMetadata, POSE_OUTPUT_NAME};
use kreisel_models::pose::PoseBlocks;
use kreisel_trainer::nets::parity::{metadata_props, run_tract};
use kreisel_trainer::synth::run::{run_synth, Quiet, SynthConfig};
use kreisel_trainer::train::pose::{train_pose, PoseReport, PoseTrainConfig, MEAN_BLOCK};
use kreisel_trainer::train::seg::{train_seg, SegTrainConfig};
use std::path::{Path, PathBuf};

fn dataset(models: &[PathBuf], dir: &Path) {
    let mut c = SynthConfig {
        seed: 6,
        seg_scenes: 32,
        val_fraction: 0.25,
        distractors: 4,
        ..SynthConfig::default()
    };
    (c.seg.width_px, c.seg.height_px) = (160, 120);
    c.pose.per_view = 12;
    c.pose.size_px = 96;
    c.backgrounds.bin_scenes = 2;
    run_synth(models, dir, &c, false, &Quiet).expect("synthetic data");
}

fn seg_nets(data: &Path, out: &Path) {
    let mut c = SegTrainConfig {
        seed: 1,
        epochs: Some(1),
        batch: 4,
        learning_rate: 3e-3,
        loader_threads: 1,
        ..SegTrainConfig::default()
    };
    c.backbone.widths = [8, 16, 24, 32];
    c.refine_widths = [8, 16, 24, 24];
    train_seg(data, out, &c, &Quiet).expect("segmentation training");
}

fn small(epochs: u32) -> PoseTrainConfig {
    PoseTrainConfig {
        seed: 2,
        epochs: Some(epochs),
        batch: 16,
        learning_rate: 2e-3,
        input_px: 48,
        loader_threads: 2,
        convs: [16, 24, 32],
        fc: [64, 32],
        ..PoseTrainConfig::default()
    }
}

/// Sorted distances (mm) of `points` moved by `sim_from_model` to `mesh`'s surface (sampled
/// every millimetre or so).
fn distances_to_surface(
    mesh: &kreisel_sim::mesh::Mesh,
    sim_from_model: &kreisel_hal::geometry::Pose,
    points: &kreisel_models::pose::ModelPoints,
) -> Vec<f64> {
    use nalgebra::Point3;
    let v = |i: u32| {
        let p = mesh.positions[i as usize];
        Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
    };
    let mut samples = Vec::new();
    for t in &mesh.triangles {
        let (a, b, c) = (v(t[0]), v(t[1]), v(t[2]));
        let longest = (b - a).norm().max((c - a).norm()).max((c - b).norm());
        let n = (longest / 0.001).ceil().max(1.0) as usize;
        for i in 0..=n {
            for j in 0..=n - i {
                let (u, w) = (i as f64 / n as f64, j as f64 / n as f64);
                samples.push(a + (b - a) * u + (c - a) * w);
            }
        }
    }
    let index = kreisel_runtime::kdtree::PointIndex::new(&samples);
    let mut d: Vec<f64> = points
        .points_m()
        .map(|p| {
            let q = sim_from_model * Point3::from(p);
            index
                .nearest(&q)
                .map_or(f64::INFINITY, |(_, d2)| d2.sqrt() * 1e3)
        })
        .collect();
    d.sort_by(|a, b| a.total_cmp(b));
    d
}

#[test]
fn pose_training_learns_exports_and_grows() {
    let tmp = tempfile::tempdir().unwrap();
    let bottle = common::model_dir("spray_bottle", 8);
    let brush = common::model_dir("brush", 8);
    let two = tmp.path().join("two");
    dataset(&[bottle.clone(), brush.clone()], &two);
    let seg = tmp.path().join("seg");
    seg_nets(&two, &seg);

    let nets = tmp.path().join("nets");
    let r: PoseReport = train_pose(&two, &seg, &nets, &small(24), &Quiet).expect("pose training");
    let curve: Vec<_> = r
        .curve
        .iter()
        .map(|p| (p.train_loss, p.val_median_px, p.val_median_deg))
        .collect();
    eprintln!(
        "{} epochs, {:.2} s each, {:.0} samples/s: curve {curve:?}",
        r.epochs, r.epoch_seconds, r.samples_per_s
    );
    assert_eq!(r.curve.len(), 25, "the untrained head and every epoch");
    let (first, last) = (&r.curve[1], r.curve.last().unwrap());
    assert!(
        last.train_loss.unwrap() < 0.6 * first.train_loss.unwrap(),
        "training loss {:?} → {:?}",
        first.train_loss,
        last.train_loss
    );
    let untrained = &r.curve[0];
    assert!(
        last.val_median_px.unwrap() < 0.8 * untrained.val_median_px.unwrap(),
        "validation px {:?} → {:?}",
        untrained.val_median_px,
        last.val_median_px
    );
    // On two objects of 8 stops each the validation angle overfits after a few epochs and
    // drifts back up (137° → 104° at epoch 8 → 119° at 24 in one run), so the angle is judged
    // at its best epoch, the one early stopping would keep; the pixels at the last.
    let best_deg = r.curve[1..]
        .iter()
        .filter_map(|p| p.val_median_deg)
        .fold(f64::INFINITY, f64::min);
    assert!(
        best_deg < 0.8 * untrained.val_median_deg.unwrap(),
        "validation deg {:?} → best {best_deg} (last {:?})",
        untrained.val_median_deg,
        last.val_median_deg
    );
    for name in ["spray_bottle", "brush"] {
        let c = &r.per_class[name];
        assert!(
            c.all.median_px.is_some() && c.all.median_mssd_mm.is_some(),
            "{name}: {c:?}"
        );
        assert_eq!(c.all.samples, c.unoccluded.samples + c.occluded.samples);
    }
    assert!(r.epoch_seconds > 0.0 && r.feature_seconds > 0.0 && !r.feature_cache_reused);
    assert!(r.export.max_abs_diff < 1e-4, "{:?}", r.export);

    // The file: the contract's metadata and output, tract and onnxruntime agree.
    let bytes = std::fs::read(nets.join("pose.onnx")).unwrap();
    let meta = NetMetadata::from_props("pose.onnx", &metadata_props(&bytes).unwrap()).unwrap();
    assert_eq!(meta.kind, NetKind::Pose);
    assert_eq!(meta.classes, ["background", "spray_bottle", "brush"]);
    assert_eq!((meta.input.width, meta.input.height), (48, 48));
    let spec = meta.pose.unwrap();
    assert_eq!(spec.blocks, PoseBlocks::Multi);
    assert_eq!(spec.objects[1].name, "brush");
    assert!(spec
        .objects
        .iter()
        .all(|o| o.crop_px > 0.0 && o.diameter_m > 0.0));
    let x: Vec<f32> = (0..3 * 48 * 48)
        .map(|i| ((i % 97) as f32 / 48.0) - 1.0)
        .collect();
    let (y, shape) = run_tract(&bytes, &[(&x, [1, 3, 48, 48])]).unwrap();
    assert_eq!(shape, [1, 2, 6], "`{POSE_OUTPUT_NAME}` is 1 × blocks × 6");
    for b in y.chunks(6) {
        let n: f32 = b[2..].iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-4, "unit quaternion: {b:?}");
    }
    peer::peer_check(&bytes, &x, &[1, 3, 48, 48], &y, &[1, 2, 6]);
    for f in [
        "pose_report.json",
        "pose_curves.png",
        "pose_net.json",
        "pose_head.safetensors",
    ] {
        assert!(nets.join(f).is_file(), "{f}");
    }

    // The model points travel in the file, and pose_net.json knows where each object model's
    // frame lies in the simulator's: moved by it, the points lie on the simulator's mesh.
    let file: kreisel_trainer::train::pose::PoseNetFile =
        kreisel_hal::fsutil::read_json(&nets.join("pose_net.json")).unwrap();
    for (i, name) in ["spray_bottle", "brush"].iter().enumerate() {
        let points = &spec.objects[i].model_points;
        assert!(
            points.points_mm.len() >= 100 && points.points_mm.len() <= 600,
            "{name}: {} points",
            points.points_mm.len()
        );
        let sim_from_model = file.sim_from_model[*name].to_pose(name).unwrap();
        let mesh = kreisel_sim::objects::load_object(name).unwrap().mesh;
        let distances = distances_to_surface(&mesh, &sim_from_model, points);
        let (median, p90) = (
            distances[distances.len() / 2],
            distances[distances.len() * 9 / 10],
        );
        assert!(
            median < 3.0 && p90 < 6.0,
            "{name}: model points {median:.1} mm (median), {p90:.1} mm (90 %) from the mesh"
        );
    }

    // A rerun reuses the cache.
    let again = train_pose(&two, &seg, &tmp.path().join("nets_b"), &small(1), &Quiet);
    assert!(again.is_ok());
    let cached = train_pose(&two, &seg, &nets, &small(1), &Quiet).unwrap();
    assert!(cached.feature_cache_reused && cached.feature_seconds == 0.0);
    assert!(cached.seen_views.is_none());

    // The thesis's split: the last 3 of each captured training view's 12 samples are held out
    // of training and scored apart; the held-out views' figures stay where they were.
    let mut thesis = small(1);
    thesis.seen_view_samples = 3;
    let h = train_pose(&two, &seg, &tmp.path().join("nets_seen"), &thesis, &Quiet).unwrap();
    let splits: serde_json::Value =
        kreisel_hal::fsutil::read_json(&two.join("splits.json")).unwrap();
    let train_views: usize = splits["classes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["train"].as_array().unwrap().len())
        .sum();
    let seen = h.seen_views.as_ref().expect("seen-view figures");
    assert_eq!(seen.per_view, 3);
    assert_eq!(seen.overall.all.samples, 3 * train_views);
    assert_eq!(
        seen.per_class.keys().collect::<Vec<_>>(),
        ["brush", "spray_bottle"]
    );
    assert!(seen.overall.all.median_deg.is_some());
    let trained = h.train_samples_per_epoch;
    assert!(
        trained <= 9 * train_views && trained + 16 > 9 * train_views,
        "{trained} samples an epoch of the {} left",
        9 * train_views
    );
    assert_eq!(h.overall.all.samples, cached.overall.all.samples);
    // Holding back every sample of a view is refused.
    thesis.seen_view_samples = 12;
    let e = train_pose(&two, &seg, &tmp.path().join("z"), &thesis, &Quiet).unwrap_err();
    assert!(e.to_string().contains("seen_view_samples"), "{e}");

    // --from: a third class gets its own block; the others are kept.
    let roll = common::model_dir("paper_roll", 8);
    let three = tmp.path().join("three");
    dataset(&[bottle, brush, roll], &three);
    let seg3 = tmp.path().join("seg3");
    seg_nets(&three, &seg3);
    // A segmentation net of other classes is refused, naming its file.
    let e = train_pose(&three, &seg, &tmp.path().join("x"), &small(1), &Quiet).unwrap_err();
    assert!(e.to_string().contains("seg_net.json"), "{e}");
    // Pose nets from other segmentation features are trained anew from the kept weights.
    let mut grow = small(2);
    grow.from = Some(nets.clone());
    let g = train_pose(&three, &seg3, &tmp.path().join("grown"), &grow, &Quiet).expect("grow");
    assert_eq!(g.new_classes, ["paper_roll"]);
    assert_eq!(g.net.head.blocks, 3);
    // Its block starts from whichever candidate fits its samples best: an old class's block
    // or the old blocks' mean, each scored on the new class's training samples.
    let [copy] = &g.copied_blocks[..] else {
        panic!("one copied block: {:?}", g.copied_blocks);
    };
    assert_eq!(copy.class, "paper_roll");
    assert!(copy.samples > 0);
    assert_eq!(
        copy.losses.keys().map(String::as_str).collect::<Vec<_>>(),
        ["brush", MEAN_BLOCK, "spray_bottle"]
    );
    assert!(copy.losses.values().all(|l| l.is_finite() && *l > 0.0));
    let lowest = copy
        .losses
        .iter()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map(|(k, _)| k.clone());
    assert_eq!(Some(&copy.from), lowest.as_ref(), "{copy:?}");
    // Classes of --from that do not begin the dataset's are refused.
    let mut wrong = small(1);
    wrong.from = Some(tmp.path().join("grown"));
    let e = train_pose(&two, &seg, &tmp.path().join("y"), &wrong, &Quiet).unwrap_err();
    assert!(e.to_string().contains("pose_net.json"), "{e}");
}

#[test]
fn fine_tuning_trains_the_extractor_end_to_end_and_carries_it() {
    let tmp = tempfile::tempdir().unwrap();
    let two = tmp.path().join("two");
    dataset(
        &[
            common::model_dir("spray_bottle", 8),
            common::model_dir("brush", 8),
        ],
        &two,
    );
    let seg = tmp.path().join("seg");
    seg_nets(&two, &seg);
    let nets = tmp.path().join("nets");
    let mut config = small(12);
    config.fine_tune_epochs = 6;
    config.fine_tune_learning_rate = 1e-3;
    let r = train_pose(&two, &seg, &nets, &config, &Quiet).expect("fine-tuning");
    let curve: Vec<_> = r
        .curve
        .iter()
        .map(|p| (p.train_loss, p.val_median_px, p.val_median_deg))
        .collect();
    eprintln!("fine-tuning: {:?}, curve {curve:?}", r.fine_tune);
    let f = r.fine_tune.as_ref().expect("the report's fine_tune");
    assert_eq!(f.epochs, 6);
    assert!(f.samples_per_s > 0.0 && f.epoch_seconds > 0.0);
    assert_eq!(
        r.curve.len(),
        1 + 12 + 6,
        "untrained, head epochs, fine-tuning epochs"
    );
    let (untrained, tuning, last) = (&r.curve[0], &r.curve[13], r.curve.last().unwrap());
    // On this tiny set the runs vary with the threads' summation order: 73.6 → 54–61 px in
    // three local runs, 77.0 → 64.0 in one CI run (0.83×).
    assert!(
        last.val_median_px.unwrap() < 0.9 * untrained.val_median_px.unwrap(),
        "validation px {:?} → {:?}",
        untrained.val_median_px,
        last.val_median_px
    );
    // The fine-tuning learns: its training loss falls from its highest epoch to its last. Not
    // from its first: its warm-up first moves the head away from where it had settled, so the
    // loss rises for an epoch or two (0.19 → 0.34 in one run; 0.29 → 0.48 → 0.32 in a CI run
    // on the segmentation features of the bootstrapped loss).
    let peak = r.curve[13..]
        .iter()
        .filter_map(|p| p.train_loss)
        .fold(f64::MIN, f64::max);
    assert!(
        last.train_loss.unwrap() < 0.9 * peak,
        "training loss {:?} in the first fine-tuning epoch, at most {peak}, {:?} in the last",
        tuning.train_loss,
        last.train_loss
    );
    // The extractor is the pose net's own now: its weights are kept and named, they moved
    // away from the segmentation net's, and the exported graph computes with them.
    let file: kreisel_trainer::train::pose::PoseNetFile =
        kreisel_hal::fsutil::read_json(&nets.join("pose_net.json")).unwrap();
    let tuned = file.tuned_features.clone().expect("tuned_features");
    let weights = std::fs::read(nets.join(&tuned.file)).unwrap();
    assert_eq!(
        kreisel_trainer::train::pose_data::sha256_hex(&weights),
        tuned.sha256
    );
    assert_eq!(tuned.epochs, 6);
    let conv1 = |bytes: &[u8]| -> Vec<u8> {
        let t = safetensors::SafeTensors::deserialize(bytes).unwrap();
        t.tensor("backbone.conv1.weight").unwrap().data().to_vec()
    };
    let seg_weights = std::fs::read(seg.join("seg.safetensors")).unwrap();
    assert_ne!(conv1(&weights), conv1(&seg_weights), "the stem trained");
    assert!(r.export.max_abs_diff < 1e-4, "{:?}", r.export);

    // --from a fine-tuned net: its head is retained on its own extractor's features (the
    // cache is built from them, not from the segmentation net's), and the extractor travels on.
    let mut from = small(1);
    from.from = Some(nets.clone());
    let again = tmp.path().join("again");
    let g = train_pose(&two, &seg, &again, &from, &Quiet).expect("from a fine-tuned net");
    assert_eq!(g.net.seg_weights_sha256, tuned.sha256);
    assert!(g.fine_tune.is_none());
    let carried = g.net.tuned_features.expect("carried on");
    assert_eq!(carried.sha256, tuned.sha256);
    assert!(again.join(&carried.file).is_file());
    // A later run without fine-tuning into the first folder reads the segmentation net's
    // features again and leaves no extractor file behind.
    let plain = train_pose(&two, &seg, &nets, &small(1), &Quiet).unwrap();
    assert!(plain.net.tuned_features.is_none());
    assert!(!nets.join(&tuned.file).exists());
}

#[test]
fn bad_pose_sets_and_caches_are_refused_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let bottle = common::model_dir("spray_bottle", 8);
    let brush = common::model_dir("brush", 8);
    let data = tmp.path().join("data");
    dataset(&[bottle, brush], &data);
    let seg = tmp.path().join("seg");
    seg_nets(&data, &seg);
    let nets = tmp.path().join("nets");
    train_pose(&data, &seg, &nets, &small(1), &Quiet).expect("one epoch");

    // A cache entry gone: refused naming it, and no report is left looking complete.
    let entry = nets.join("pose_features").join("val_000002.f16");
    std::fs::remove_file(&entry).unwrap();
    let e = train_pose(&data, &seg, &nets, &small(1), &Quiet).unwrap_err();
    assert!(e.to_string().contains("val_000002.f16"), "{e}");
    assert!(!nets.join("pose_report.json").exists());

    // A pose set without samples.json.
    let samples = data.join("pose/train/000001/samples.json");
    std::fs::rename(&samples, tmp.path().join("aside.json")).unwrap();
    let e = train_pose(&data, &seg, &tmp.path().join("n2"), &small(1), &Quiet).unwrap_err();
    assert!(e.to_string().contains("samples.json"), "{e}");
    std::fs::rename(tmp.path().join("aside.json"), &samples).unwrap();

    // A visible mask gone: the upright turn cannot be found, the mask is named.
    let mask = data.join("pose/val/000002/mask_visib/000000_000000.png");
    std::fs::rename(&mask, tmp.path().join("aside.png")).unwrap();
    let e = train_pose(&data, &seg, &tmp.path().join("n6"), &small(1), &Quiet).unwrap_err();
    assert!(
        e.to_string().contains("000000_000000.png") && e.to_string().contains("missing"),
        "{e}"
    );
    std::fs::rename(tmp.path().join("aside.png"), &mask).unwrap();

    // Bad options are named.
    let mut c = small(1);
    c.beta = 2.0;
    let e = train_pose(&data, &seg, &tmp.path().join("n3"), &c, &Quiet).unwrap_err();
    assert!(e.to_string().contains("beta"), "{e}");
    let mut c = small(1);
    c.input_px = 30;
    let e = train_pose(&data, &seg, &tmp.path().join("n4"), &c, &Quiet).unwrap_err();
    assert!(e.to_string().contains("input_px"), "{e}");
    // A dataset folder that is not one.
    let e = train_pose(tmp.path(), &seg, &tmp.path().join("n5"), &small(1), &Quiet).unwrap_err();
    assert!(e.to_string().contains("summary.json"), "{e}");
}
