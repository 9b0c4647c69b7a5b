//! Segmentation scenes from a real (simulated-capture) object model: labels re-derived from the
//! scene records, determinism of the written files, the split, depth, missing views.

use crate::common;

use image::{GrayImage, RgbaImage};
use kreisel_models::classes::ClassList;
use kreisel_trainer::synth::background::{BackgroundBank, BackgroundConfig, Patch};
use kreisel_trainer::synth::seg::composite::jitter_colour;
use kreisel_trainer::synth::seg::distractors::DistractorBank;
use kreisel_trainer::synth::seg::placement::scale_for_distance;
use kreisel_trainer::synth::seg::*;
use kreisel_trainer::synth::source::{load_model, ObjectModel};
use kreisel_trainer::synth::warp::{sample_rgba, Affine2};
use kreisel_trainer::synth::Split;
use std::path::Path;
use std::sync::OnceLock;

struct Fixture {
    classes: ClassList,
    models: Vec<ObjectModel>,
    backgrounds: BackgroundBank,
    distractors: DistractorBank,
}

/// One captured object (spray_bottle, 2 × 8 views from the shared fixture, 25 % validation) as class 1, the same
/// views under a second class name as class 2, and a third class whose views are all training
/// views (no validation views: it must be skipped in validation scenes).
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let t = std::time::Instant::now();
        let model_dir = common::model_dir("spray_bottle", 8);
        eprintln!("fixture model: {:.1} s", t.elapsed().as_secs_f64());
        let first = load_model(&model_dir, 1, 5, 0.25).expect("load");
        assert!(first.views_of(Split::Val).count() >= 2);
        assert!(first.views.iter().any(|v| v.depth_m.is_some()));
        let mut second = first.clone();
        second.class_id = 2;
        second.name = "bottle_b".into();
        let mut third = load_model(&model_dir, 3, 5, 0.0).expect("load");
        third.name = "train_only".into();
        assert_eq!(third.views_of(Split::Val).count(), 0);
        let classes = ClassList::from_names(&["spray_bottle", "bottle_b", "train_only"]).unwrap();
        let backgrounds = BackgroundBank::build(
            &BackgroundConfig {
                bin_scenes: 5,
                built_in_photos: true,
                photo_dirs: vec![],
                bin_exclude: vec![],
                bin_clutter: true,
                bin_models: vec![],
                bin_model_share: 0.5,
            },
            &classes,
            9,
        )
        .expect("backgrounds");
        let distractors = DistractorBank::build(&classes, &backgrounds, 9, 12, &[]).expect("bank");
        Fixture {
            classes,
            models: vec![first, second, third],
            backgrounds,
            distractors,
        }
    })
}

fn ctx<'a>(f: &'a Fixture, config: &'a SegConfig, seed: u64) -> SegContext<'a> {
    SegContext {
        seed,
        config,
        classes: &f.classes,
        models: &f.models,
        backgrounds: &f.backgrounds,
        distractors: &f.distractors,
    }
}

/// The cut-out an instance record was pasted from.
fn cutout_of<'a>(f: &'a Fixture, rec: &SegInstanceRecord) -> &'a RgbaImage {
    if rec.distractor {
        &f.distractors.items[rec.distractor_index.unwrap() as usize].rgba
    } else {
        let m = f
            .models
            .iter()
            .find(|m| m.class_id == rec.class_id)
            .unwrap();
        let v = &m.views[rec.view_index.unwrap() as usize];
        assert_eq!(Some(&v.name), rec.view.as_ref());
        &v.rgba
    }
}

fn patch_of(rec: &SegSceneRecord) -> Patch {
    Patch {
        index: rec.background_index as usize,
        to_background: Affine2 {
            m: rec.background_to_source,
        },
        zoom: rec.background_zoom,
        flipped: rec.background_flipped,
    }
}

/// Re-derives labels and instances of a scene from its record alone, and the whole mask of
/// each instance (row-major, before occlusion).
fn rederive(f: &Fixture, rec: &SegSceneRecord) -> (GrayImage, GrayImage, Vec<Vec<bool>>) {
    let (width, height) = (rec.width_px, rec.height_px);
    let mut labels = f.backgrounds.patch_labels(&patch_of(rec), width, height);
    let mut instances = GrayImage::new(width, height);
    let mut masks = Vec::new();
    for (k, inst) in rec.instances.iter().enumerate() {
        assert_eq!(inst.instance as usize, k + 1);
        let mut mask = vec![false; (width * height) as usize];
        let cut = cutout_of(f, inst);
        let t = Affine2 { m: inst.to_source };
        let mut pasted = 0;
        for y in 0..height {
            for x in 0..width {
                let (sx, sy) = t.apply(x as f64 + 0.5, y as f64 + 0.5);
                if sample_rgba(cut, sx, sy).1 >= 0.5 {
                    labels.put_pixel(x, y, image::Luma([inst.class_id]));
                    instances.put_pixel(x, y, image::Luma([inst.instance]));
                    mask[(y * width + x) as usize] = true;
                    pasted += 1;
                }
            }
        }
        assert_eq!(pasted, inst.pasted_px, "instance {}", k + 1);
        masks.push(mask);
    }
    (labels, instances, masks)
}

/// Per pixel, the nearest (highest) instance whose blurred edge can reach it (0: none): its
/// mask dilated by the blur radius.
fn blur_reach(rec: &SegSceneRecord, masks: &[Vec<bool>]) -> Vec<u8> {
    let (width, height) = (rec.width_px as i64, rec.height_px as i64);
    let mut reach = vec![0u8; (width * height) as usize];
    for (inst, mask) in rec.instances.iter().zip(masks) {
        let Blend::Gaussian { sigma_px } = inst.blend else {
            continue;
        };
        let r = (3.0 * sigma_px).ceil() as i64 + 1;
        for y in 0..height {
            for x in 0..width {
                if !mask[(y * width + x) as usize] {
                    continue;
                }
                for yy in (y - r).max(0)..(y + r + 1).min(height) {
                    for xx in (x - r).max(0)..(x + r + 1).min(width) {
                        let p = &mut reach[(yy * width + xx) as usize];
                        *p = (*p).max(inst.instance);
                    }
                }
            }
        }
    }
    reach
}

#[test]
fn labels_are_the_top_most_transformed_masks() {
    let f = fixture();
    let config = SegConfig::default();
    let c = ctx(f, &config, 21);
    let mut seen_blend = [false; 2];
    let mut seen_distractor = false;
    let mut seen_annotated = false;
    let mut colour_checked = 0;
    for index in 0..12 {
        let scene = generate_scene(&c, Split::Train, index);
        let rec = &scene.record;
        assert_eq!(scene.rgb.dimensions(), (320, 240));
        let (labels, instances, masks) = rederive(f, rec);
        let reach = blur_reach(rec, &masks);
        assert!(labels == scene.labels, "scene {index}: labels differ");
        assert!(
            instances == scene.instances,
            "scene {index}: instances differ"
        );
        // Depth order: farther pasted first.
        for w in rec.instances.windows(2) {
            assert!(w[0].distance_m >= w[1].distance_m);
        }
        // Pixel counts agree with the maps.
        for inst in &rec.instances {
            let n = scene
                .instances
                .pixels()
                .filter(|p| p[0] == inst.instance)
                .count() as u32;
            assert_eq!(n, inst.visible_px);
            assert!(inst.visible_px <= inst.pasted_px && inst.pasted_px > 0);
            if inst.distractor {
                seen_distractor = true;
                assert_eq!(inst.class_id, 0);
            } else {
                assert!(inst.class_id >= 1 && inst.class_id <= 3);
            }
            seen_blend[matches!(inst.blend, Blend::None) as usize] = true;
        }
        let total: u32 = rec.class_pixels.iter().map(|c| c.1).sum();
        assert_eq!(total, 320 * 240);
        if rec.background_annotated
            && scene
                .labels
                .pixels()
                .zip(scene.instances.pixels())
                .any(|(l, i)| l[0] > 0 && i[0] == 0)
        {
            seen_annotated = true;
        }
        // Colour of visible pixels of hard-pasted class instances: the jittered source colour.
        for inst in &rec.instances {
            if inst.blend != Blend::None || inst.distractor {
                continue;
            }
            let cut = cutout_of(f, inst);
            let t = Affine2 { m: inst.to_source };
            for (x, y, p) in scene.instances.enumerate_pixels() {
                if p[0] != inst.instance {
                    continue;
                }
                assert_eq!(scene.labels.get_pixel(x, y)[0], inst.class_id);
                if reach[(y * rec.width_px + x) as usize] > inst.instance {
                    continue; // a nearer instance's blurred edge is composited over it
                }
                let (sx, sy) = t.apply(x as f64 + 0.5, y as f64 + 0.5);
                let (c, _) = sample_rgba(cut, sx, sy);
                let want = jitter_colour(c, inst.gain, inst.saturation);
                let got = scene.rgb.get_pixel(x, y);
                for k in 0..3 {
                    assert!(
                        (got[k] as f32 - want[k]).abs() <= 1.0,
                        "scene {index} ({x}, {y}): {got:?} vs {want:?}"
                    );
                }
                colour_checked += 1;
            }
        }
        // The transform: the centre lands on the cut-out's centre, scale and angle as recorded.
        for inst in &rec.instances {
            let t = Affine2 { m: inst.to_source };
            let (sx, sy) = t.apply(inst.centre_px[0], inst.centre_px[1]);
            let [w, h] = inst.source_size_px;
            assert!((sx - w as f64 / 2.0).abs() < 1e-6 && (sy - h as f64 / 2.0).abs() < 1e-6);
            let det = t.m[0][0] * t.m[1][1] - t.m[0][1] * t.m[1][0];
            assert!((det * inst.scale * inst.scale - 1.0).abs() < 1e-9);
            let a = inst.in_plane_deg.to_radians();
            assert!((t.m[0][0] - a.cos() / inst.scale).abs() < 1e-9);
            assert!((t.m[0][1] - a.sin() / inst.scale).abs() < 1e-9);
            assert!((config.scale.0..=config.scale.1).contains(&inst.scale));
        }
        // The scale follows from the distance.
        for inst in &rec.instances {
            let bg = &f.backgrounds.items[rec.background_index as usize];
            let f_view = if inst.distractor {
                f.distractors.items[inst.distractor_index.unwrap() as usize]
                    .intrinsics
                    .fx
            } else {
                f.models[0].intrinsics.fx
            };
            let f_out = match bg.focal_px {
                Some(fp) => fp / rec.background_zoom,
                None => f_view * 320.0 / 640.0,
            };
            // Objects appear at the size the network sees them on the robot: a whole SR300
            // frame (f = fx at 640 wide) scaled to the scene's 320 pixels, bin scenes (laid
            // whole) and photos alike.
            let robot_f = f.models[0].intrinsics.fx * 320.0 / 640.0;
            assert!(
                (f_out - robot_f).abs() < 1e-6 * robot_f,
                "{f_out} vs {robot_f}"
            );
            if bg.focal_px.is_some() {
                assert!((rec.background_zoom - bg.rgb.width() as f64 / 320.0).abs() < 1e-9);
            }
            let s = scale_for_distance(f_out, f_view, inst.source_distance_m, inst.distance_m);
            assert!((s - inst.scale).abs() < 1e-9 * s, "{s} {}", inst.scale);
        }
    }
    assert!(seen_blend[0] && seen_blend[1], "both blend modes");
    assert!(seen_distractor, "some distractor");
    assert!(seen_annotated, "some background-annotated pixels survive");
    assert!(colour_checked > 1000, "{colour_checked}");
}

fn dir_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for sub in ["rgb", "labels", "instances", "depth", "scenes"] {
        let d = dir.join(sub);
        if !d.is_dir() {
            continue;
        }
        let mut names: Vec<_> = std::fs::read_dir(&d)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        names.sort();
        for p in names {
            out.push((
                p.strip_prefix(dir).unwrap().display().to_string(),
                std::fs::read(&p).unwrap(),
            ));
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_different_seed_different_data() {
    let f = fixture();
    let config = SegConfig::default();
    let tmp = tempfile::tempdir().unwrap();
    let write = |seed: u64, name: &str| {
        let dir = tmp.path().join(name).join("seg").join("train");
        let c = ctx(f, &config, seed);
        for index in 0..8 {
            write_scene(&dir, &generate_scene(&c, Split::Train, index)).unwrap();
        }
        dir_bytes(&dir)
    };
    let a = write(3, "a");
    let b = write(3, "b");
    let c = write(4, "c");
    assert!(a.len() >= 8 * 4, "{}", a.len());
    assert!(a.iter().any(|(n, _)| n.starts_with("depth")), "some depth");
    assert!(a.iter().any(|(n, _)| n == "scenes/000005.json"));
    assert_eq!(a, b);
    for (n, bytes) in &c {
        if n.starts_with("rgb") {
            let same = a.iter().find(|x| &x.0 == n).map(|x| &x.1 == bytes);
            assert_ne!(same, Some(true), "{n} is the same under another seed");
        }
    }
    assert!(c.iter().filter(|(n, _)| n.starts_with("rgb")).count() == 8);
    // The JSON reads back.
    let rec: SegSceneRecord =
        kreisel_hal::fsutil::read_json(&tmp.path().join("a/seg/train/scenes/000002.json")).unwrap();
    assert_eq!(
        rec,
        generate_scene(&ctx(f, &config, 3), Split::Train, 2).record
    );
}

#[test]
fn validation_scenes_paste_only_validation_views_and_skip_classes_without_them() {
    let f = fixture();
    let config = SegConfig {
        objects: (4, 8),
        ..SegConfig::default()
    };
    let c = ctx(f, &config, 8);
    let mut pasted = 0;
    for index in 0..10 {
        for split in Split::ALL {
            let scene = generate_scene(&c, split, index);
            assert_eq!(scene.record.split, split);
            for inst in scene.record.instances.iter().filter(|i| !i.distractor) {
                let m = f
                    .models
                    .iter()
                    .find(|m| m.class_id == inst.class_id)
                    .unwrap();
                let v = &m.views[inst.view_index.unwrap() as usize];
                assert_eq!(v.split, split, "{} {}", m.name, v.name);
                if split == Split::Val {
                    assert_ne!(inst.class_id, 3, "class 3 has no validation views");
                    pasted += 1;
                }
            }
        }
    }
    assert!(pasted > 10, "{pasted}");
    // No class has views in the split at all: distractors only, no panic.
    let mut none = f.models.clone();
    for m in &mut none {
        for v in &mut m.views {
            v.split = Split::Train;
        }
    }
    let c = SegContext {
        models: &none,
        ..ctx(f, &config, 8)
    };
    for index in 0..4 {
        let scene = generate_scene(&c, Split::Val, index);
        assert!(scene.record.instances.iter().all(|i| i.distractor));
        assert!(scene.labels.pixels().all(|p| p[0] == 0) || scene.record.background_annotated);
    }
}

#[test]
fn pasted_depth_is_the_view_depth_moved_to_the_new_distance() {
    let f = fixture();
    let config = SegConfig::default();
    let c = ctx(f, &config, 5);
    let mut checked = 0;
    let mut scenes_with_depth = 0;
    for index in 0..16 {
        let scene = generate_scene(&c, Split::Train, index);
        let rec = &scene.record;
        let Some(depth) = &scene.depth else {
            assert!(rec.depth_scale_m.is_none() && !rec.background_annotated);
            continue;
        };
        scenes_with_depth += 1;
        let scale = rec.depth_scale_m.unwrap();
        for inst in &rec.instances {
            let (cut, dm): (&RgbaImage, &[f32]) = if inst.distractor {
                let d = &f.distractors.items[inst.distractor_index.unwrap() as usize];
                (&d.rgba, &d.depth_m)
            } else {
                let m = f
                    .models
                    .iter()
                    .find(|m| m.class_id == inst.class_id)
                    .unwrap();
                let v = &m.views[inst.view_index.unwrap() as usize];
                (&v.rgba, v.depth_m.as_deref().unwrap())
            };
            let t = Affine2 { m: inst.to_source };
            for (x, y, p) in scene.instances.enumerate_pixels() {
                if p[0] != inst.instance {
                    continue;
                }
                let (sx, sy) = t.apply(x as f64 + 0.5, y as f64 + 0.5);
                let (px, py) = (sx.floor() as u32, sy.floor() as u32);
                let src = dm[(py * cut.width() + px) as usize] as f64;
                let got = depth.get_pixel(x, y)[0] as f64 * scale;
                if src > 0.0 {
                    let want = src + inst.distance_m - inst.source_distance_m;
                    assert!((got - want).abs() <= scale, "{got} vs {want}");
                    checked += 1;
                } else {
                    assert_eq!(got, 0.0);
                }
            }
            // Placed in front of the bin's surface at about where it went.
            assert!(
                inst.distance_m > 0.05 && inst.distance_m < 1.2,
                "{}",
                inst.distance_m
            );
        }
    }
    assert!(scenes_with_depth >= 2, "{scenes_with_depth}");
    assert!(checked > 1000, "{checked}");
}

/// The captured cloud as surfels ([`kreisel_trainer::synth::surfels`]) renders where the
/// simulator's own mesh of the object renders, in about its colours: the same silhouette from
/// the bin camera's side of it (no holes, no fringe) at three views of the object lying in a
/// bin. The cloud comes from the real capture → object model pipeline; the simulator's mesh and
/// `sim_from_model` (the capture's ground truth) only measure it.
#[test]
fn captured_cloud_surfels_render_like_the_objects_mesh() {
    use kreisel_hal::geometry::look_at;
    use kreisel_sim::mesh::{Instance, Scene};
    use kreisel_sim::objects::load_object;
    use kreisel_sim::raster::render;
    use kreisel_sim::sensors::Sr300Model;
    use kreisel_trainer::align::read_ply;
    use kreisel_trainer::object_model::sim_from_model;
    use kreisel_trainer::synth::surfels::{object_of_model, surfel_mesh};
    use nalgebra::{Point3, Vector3};
    use std::sync::Arc;

    let dir = common::model_dir("spray_bottle", 8);
    let truth = load_object("spray_bottle").unwrap();
    let sim_from_model = sim_from_model(&dir).unwrap().expect("simulated capture");
    let cloud = read_ply(&dir.join("cloud.ply")).unwrap();
    let surfels = Arc::new(surfel_mesh(&cloud, "cloud.ply").unwrap());
    // The whole object as the bins get it: named after the model, resting poses of its own.
    let object = object_of_model(&dir).unwrap();
    assert_eq!(object.name, "spray_bottle");
    assert!(object.resting_poses.len() >= 2);

    let intrinsics = Sr300Model::default().intrinsics;
    for (k, (rest, eye)) in [
        (0, Point3::new(0.0, -0.05, 0.7)),
        (1, Point3::new(0.05, -0.3, 0.6)),
        (2, Point3::new(-0.2, 0.1, 0.8)),
    ]
    .into_iter()
    .enumerate()
    {
        let world_from_object = truth.resting_poses[rest % truth.resting_poses.len()];
        let scene = |mesh: Arc<kreisel_sim::mesh::Mesh>, pose| Scene {
            instances: vec![Instance {
                mesh,
                world_from_object: pose,
                instance_id: 1,
                label: 1,
            }],
            light_position_world: [0.1, -0.25, 1.3],
            light_intensity: 1.4,
            ambient: 0.25,
            background: [0, 0, 0],
        };
        let camera_from_world = look_at(&eye, &Point3::new(0.0, 0.0, 0.04), &Vector3::z());
        let a = render(
            &scene(truth.mesh.clone(), world_from_object),
            &camera_from_world,
            &intrinsics,
        );
        let b = render(
            &scene(surfels.clone(), world_from_object * sim_from_model),
            &camera_from_world,
            &intrinsics,
        );
        let (mut both, mut either) = (0usize, 0usize);
        let (mut sum_a, mut sum_b) = ([0.0f64; 3], [0.0f64; 3]);
        for (i, (&ia, &ib)) in a.instance.iter().zip(&b.instance).enumerate() {
            let (x, y) = (i as u32 % a.width, i as u32 / a.width);
            if ia == 1 && ib == 1 {
                both += 1;
                for c in 0..3 {
                    sum_a[c] += f64::from(a.colour.get_pixel(x, y)[c]);
                    sum_b[c] += f64::from(b.colour.get_pixel(x, y)[c]);
                }
            }
            if ia == 1 || ib == 1 {
                either += 1;
            }
        }
        let iou = both as f64 / either.max(1) as f64;
        assert!(both > 2000, "view {k}: {both} pixels of the object");
        assert!(iou > 0.9, "view {k}: silhouette IoU {iou:.3}");
        let mean = |s: [f64; 3]| s.map(|v| v / both as f64);
        let (ma, mb) = (mean(sum_a), mean(sum_b));
        for c in 0..3 {
            assert!(
                (ma[c] - mb[c]).abs() < 25.0,
                "view {k}: channel {c} mean {:.0} (surfels) against {:.0} (mesh)",
                mb[c],
                ma[c]
            );
        }
        eprintln!("view {k}: IoU {iou:.3}, mean colour {ma:.0?} (mesh) {mb:.0?} (surfels)");
    }
}

/// A captured model in `bin_models` lies in the rendered bins labelled with its class, in place
/// of the simulator's mesh of that name; a model that is no class, or no model at all, is
/// refused naming it.
#[test]
fn bin_models_lie_in_the_bins_labelled_with_their_class() {
    let dir = common::model_dir("spray_bottle", 8);
    let classes = ClassList::from_names(&["spray_bottle"]).unwrap();
    let config = |models: Vec<std::path::PathBuf>, exclude: Vec<String>| BackgroundConfig {
        bin_scenes: 3,
        built_in_photos: false,
        photo_dirs: vec![],
        bin_exclude: exclude,
        bin_clutter: true,
        bin_models: models,
        bin_model_share: 0.5,
    };
    let labelled = |bank: &BackgroundBank| -> usize {
        bank.items
            .iter()
            .filter_map(|b| b.labels.as_ref())
            .map(|l| l.pixels().filter(|p| p[0] == 1).count())
            .sum()
    };
    let without =
        BackgroundBank::build(&config(vec![], vec!["spray_bottle".into()]), &classes, 9).unwrap();
    assert_eq!(labelled(&without), 0, "the mesh is left out");
    let with = BackgroundBank::build(&config(vec![dir.clone()], vec![]), &classes, 9).unwrap();
    assert!(
        labelled(&with) > 3000,
        "{} pixels of the captured spray_bottle in 3 bins",
        labelled(&with)
    );

    let other = ClassList::from_names(&["brush"]).unwrap();
    let e = BackgroundBank::build(&config(vec![dir.clone()], vec![]), &other, 9)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("spray_bottle") && e.contains("not one of the classes"),
        "{e}"
    );
    let missing = dir.join("nothing_here");
    let e = BackgroundBank::build(&config(vec![missing], vec![]), &classes, 9)
        .unwrap_err()
        .to_string();
    assert!(e.contains("nothing_here"), "{e}");
}
