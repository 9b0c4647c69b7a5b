//! Pose samples against their own ground truth: the model's cloud re-projected with a sample's
//! pose and crop intrinsics lands on the pasted object's pixels; turning a sample back by its
//! in-plane angle gives the captured view's pose; seeds decide every byte.

use crate::common;

use image::GrayImage;
use kreisel_hal::fsutil::encode_png;
use kreisel_hal::geometry::{quaternion_from_wxyz, Pose};
use kreisel_models::classes::ClassList;
use kreisel_trainer::mask::morph::dilate_square;
use kreisel_trainer::synth::background::{BackgroundBank, BackgroundConfig};
use kreisel_trainer::synth::bin_views::{bin_views, MIN_AREA_SHARE};
use kreisel_trainer::synth::pose::*;
use kreisel_trainer::synth::rendered::{render_view, rendered_views};
use kreisel_trainer::synth::source::{load_model, ObjectModel, View};
use kreisel_trainer::synth::surfels::surfel_mesh;
use kreisel_trainer::synth::warp::Affine2;
use kreisel_trainer::synth::Split;
use nalgebra::{Matrix3, Point3};
use std::sync::Arc;

fn setup(object: &str) -> (ObjectModel, BackgroundBank) {
    let dir = common::model_dir(object, 8);
    let model = load_model(&dir, 1, 11, 0.25).expect("load model");
    let classes = ClassList::from_names(&[object]).unwrap();
    let bank = BackgroundBank::build(
        &BackgroundConfig {
            bin_scenes: 2,
            ..BackgroundConfig::default()
        },
        &classes,
        11,
    )
    .expect("backgrounds");
    (model, bank)
}

fn cam_k(r: &PoseSampleRecord) -> Matrix3<f64> {
    Matrix3::from_row_slice(&r.cam_k)
}

fn pose(r: &PoseSampleRecord) -> Pose {
    r.camera_from_object.to_pose("sample").unwrap()
}

/// The 3 × 3 dilation of a mask (one pixel of tolerance).
fn dilate(mask: &GrayImage) -> GrayImage {
    dilate_square(mask, 1)
}

#[test]
fn reprojected_ground_truth_lands_on_the_pasted_object_and_turning_back_recovers_the_view() {
    let (model, bank) = setup("drill_1");
    let config = PoseConfig {
        per_view: 12,
        ..PoseConfig::default()
    };
    let mut occluded = 0;
    for view_index in [0, 5, 11] {
        for k in [0, 3, 7, 11] {
            let (sample, _) =
                generate_pose_sample(3, &config, &model, view_index, k, 0, &bank).unwrap();
            let r = &sample.record;
            let view = &model.views[view_index];
            // Turning back by the in-plane angle gives the view's pose.
            let back = in_plane_turn(-r.in_plane_deg.to_radians()) * pose(r);
            let d = back.inverse() * view.camera_from_object;
            assert!(d.translation.vector.norm() < 1e-9 && d.rotation.angle() < 1e-9);
            // ... and turning the image back by the recorded angle and window lays the view's mask
            // onto the sample's: camera pixel p ↦ σ·(K·Rz·K⁻¹·p − window).
            let h = Affine2::in_plane(&model.intrinsics, r.in_plane_deg.to_radians());
            let sigma = r.size_px as f64 / r.window_px[2];
            let near = dilate(&sample.mask);
            let (mut landed, mut on) = (0usize, 0usize);
            for (x, y, p) in view.rgba.enumerate_pixels() {
                if p[3] == 0 {
                    continue;
                }
                let cam = (
                    (x as i32 + view.offset_px[0]) as f64 + 0.5,
                    (y as i32 + view.offset_px[1]) as f64 + 0.5,
                );
                let (u, v) = h.apply(cam.0, cam.1);
                let (u, v) = ((u - r.window_px[0]) * sigma, (v - r.window_px[1]) * sigma);
                if u < 0.0 || v < 0.0 || u >= 320.0 || v >= 320.0 {
                    continue;
                }
                landed += 1;
                if near.get_pixel(u as u32, v as u32)[0] != 0 {
                    on += 1;
                }
            }
            assert!(landed as f64 > 0.9 * view.mask_px as f64 && on as f64 > 0.99 * landed as f64);
            // The target quaternion is the pose's rotation (no symmetry declared).
            let q = quaternion_from_wxyz(r.quaternion_wxyz).unwrap();
            assert!(q.angle_to(&pose(r).rotation) < 1e-9);
            // The origin pixel is the projection of the pose's translation with the crop's K.
            let t = pose(r).translation.vector;
            let p = cam_k(r) * t;
            assert!((p.x / p.z - r.origin_px[0]).abs() < 1e-9);
            assert!((p.y / p.z - r.origin_px[1]).abs() < 1e-9);
            assert!((r.origin_unit[0] - (2.0 * r.origin_px[0] / 320.0 - 1.0)).abs() < 1e-12);
            assert_cloud_matches_mask(&model, &sample, &format!("view {view_index} k {k}"));
            // Occlusion bookkeeping.
            assert!(r.occlusion <= config.max_occlusion + 1e-9);
            let expect = 1.0 - r.px_count_visib as f64 / r.px_count_all as f64;
            assert!((r.occlusion - expect).abs() < 1e-12);
            if r.occluder_px.is_some() {
                occluded += 1;
            }
            // Non-object pixels are pushed towards red: red at least half way up.
            let near_object = dilate(&sample.mask);
            for (x, y, px) in sample.rgb.enumerate_pixels() {
                if near_object.get_pixel(x, y)[0] == 0 {
                    assert!(px[0] >= 127, "({x}, {y}) = {px:?}");
                }
            }
        }
    }
    assert!(occluded > 0, "no sample of 12 got an occluder");
}

/// The model cloud projected with the sample's pose and crop intrinsics lands on the object's
/// mask, and covers it (the cloud's spacing is about a millimetre, two crop pixels here).
fn assert_cloud_matches_mask(model: &ObjectModel, sample: &PoseSample, what: &str) {
    let r = &sample.record;
    let size = r.size_px;
    let inside = |u: f64, v: f64| u >= 0.0 && v >= 0.0 && u < size as f64 && v < size as f64;
    let mask = dilate(&sample.mask);
    let (mut inside_image, mut on_mask) = (0usize, 0usize);
    for pt in model.cloud.points_m.iter().step_by(7) {
        let h = cam_k(r) * (pose(r) * Point3::from(pt.coords)).coords;
        let (u, v) = (h.x / h.z, h.y / h.z);
        if !inside(u, v) {
            continue;
        }
        inside_image += 1;
        if mask.get_pixel(u as u32, v as u32)[0] != 0 {
            on_mask += 1;
        }
    }
    let frac = on_mask as f64 / inside_image as f64;
    assert!(inside_image > 500 && frac > 0.97, "{what}: {frac}");
    assert_mask_covered_by_cloud(model, sample, what);
}

/// The sample's mask is covered by the model cloud projected with the sample's pose and crop
/// intrinsics (true of a mask hidden in part, too).
fn assert_mask_covered_by_cloud(model: &ObjectModel, sample: &PoseSample, what: &str) {
    let r = &sample.record;
    let size = r.size_px;
    let inside = |u: f64, v: f64| u >= 0.0 && v >= 0.0 && u < size as f64 && v < size as f64;
    let mut hit = GrayImage::new(size, size);
    for pt in &model.cloud.points_m {
        let h = cam_k(r) * (pose(r) * Point3::from(pt.coords)).coords;
        let (u, v) = (h.x / h.z, h.y / h.z);
        if inside(u, v) {
            hit.put_pixel(u as u32, v as u32, image::Luma([255]));
        }
    }
    let hit = dilate(&dilate(&hit));
    let covered = sample
        .mask
        .enumerate_pixels()
        .filter(|(x, y, p)| p[0] != 0 && hit.get_pixel(*x, *y)[0] != 0)
        .count();
    let cover = covered as f64 / r.px_count_all.max(1) as f64;
    assert!(cover > 0.95, "{what}: cover {cover}");
}

#[test]
fn views_rendered_from_the_model_look_like_its_captures_and_their_samples_keep_the_truth() {
    let (mut model, bank) = setup("drill_1");
    let what = model.dir.join("cloud.ply").display().to_string();
    // Rendered from a captured view's own pose, the model looks like that capture: the same
    // silhouette (IoU 0.97 here) and, where both show the object, nearly the same colours (a
    // mean difference of 10 levels of 255: the surfels average their points' sensor noise).
    let mesh = Arc::new(surfel_mesh(&model.cloud, &what).unwrap());
    for view in model.views.iter().step_by(5) {
        let rendered = render_view(&mesh, view.camera_from_object, &model.intrinsics, 0)
            .expect("the captured view's pose keeps the object in the image");
        let at = |v: &View, x: u32, y: u32| {
            let (ox, oy) = (
                u32::try_from(x as i32 - v.offset_px[0]).ok()?,
                u32::try_from(y as i32 - v.offset_px[1]).ok()?,
            );
            (ox < v.rgba.width() && oy < v.rgba.height())
                .then(|| *v.rgba.get_pixel(ox, oy))
                .filter(|p| p[3] != 0)
        };
        let (mut both, mut either, mut diff) = (0usize, 0usize, 0.0f64);
        for y in 0..model.intrinsics.height {
            for x in 0..model.intrinsics.width {
                match (at(view, x, y), at(&rendered, x, y)) {
                    (Some(a), Some(b)) => {
                        both += 1;
                        either += 1;
                        diff += (0..3)
                            .map(|c| (a[c] as f64 - b[c] as f64).abs())
                            .sum::<f64>()
                            / 3.0;
                    }
                    (None, None) => {}
                    _ => either += 1,
                }
            }
        }
        let iou = both as f64 / either as f64;
        let mean_diff = diff / both as f64;
        assert!(iou > 0.93, "{}: silhouette IoU {iou}", view.name);
        assert!(
            mean_diff < 15.0,
            "{}: mean colour difference {mean_diff}",
            view.name
        );
    }
    // Samples of rendered views: training only, their truth consistent with their pixels.
    model.rendered = rendered_views(
        &model.cloud,
        &what,
        &model.intrinsics,
        3,
        1,
        8,
        model.reference_distance_m,
    )
    .unwrap();
    assert!(
        model.rendered.len() >= 6,
        "{} of 8 views inside the image",
        model.rendered.len()
    );
    let config = PoseConfig {
        per_view: 4,
        rendered_views: 8,
        ..PoseConfig::default()
    };
    let n = model.views.len();
    let pose_views: Vec<usize> = model.pose_views_of(Split::Train).map(|(i, _)| i).collect();
    assert_eq!(
        pose_views.len(),
        model.views_of(Split::Train).count() + model.rendered.len()
    );
    assert!(model.pose_views_of(Split::Val).all(|(i, _)| i < n));
    for view_index in (n..n + model.rendered.len()).step_by(2) {
        let (sample, _) =
            generate_pose_sample(3, &config, &model, view_index, 1, 0, &bank).unwrap();
        let r = &sample.record;
        assert!(r.view.starts_with("render_") && r.split == Split::Train);
        assert_cloud_matches_mask(&model, &sample, &r.view);
    }
    let past = n + model.rendered.len();
    let e = generate_pose_sample(3, &config, &model, past, 0, 0, &bank).unwrap_err();
    assert!(
        e.to_string().contains(&format!("no pose view {past}")),
        "{e}"
    );
}

#[test]
fn views_cut_from_heaps_lie_where_their_pose_puts_the_model() {
    let (mut model, bank) = setup("brush");
    let what = model.dir.join("cloud.ply").display().to_string();
    let views = bin_views(std::slice::from_ref(&model), 6, 3, 64).unwrap();
    let views = views.into_iter().next().unwrap();
    assert_eq!(views.len(), 6, "64 heaps show the brush six times");
    let again = bin_views(std::slice::from_ref(&model), 6, 3, 64).unwrap();
    assert_eq!(again[0][0].rgba, views[0].rgba, "same seed, same views");
    let mut areas: Vec<u32> = model.views.iter().map(|v| v.mask_px).collect();
    areas.sort_unstable();
    let median_area = areas[areas.len() / 2] as f64;
    // Each view's mask is the visible part of the model rendered alone at the view's pose (the
    // heap hides some of it, never adds to it), at the captures' scale.
    let mesh = Arc::new(surfel_mesh(&model.cloud, &what).unwrap());
    let (mut compared, mut shares) = (0, Vec::new());
    for (i, v) in views.iter().enumerate() {
        assert_eq!(v.name, format!("bin_{i:04}"));
        assert_eq!(v.split, Split::Train);
        assert!(
            v.mask_px as f64 >= 0.9 * MIN_AREA_SHARE * median_area,
            "{}: {} px against the captures' median {median_area}",
            v.name,
            v.mask_px
        );
        let Some(alone) = render_view(&mesh, v.camera_from_object, &model.intrinsics, 0) else {
            continue;
        };
        compared += 1;
        let alone_at = |x: i32, y: i32| {
            let (ax, ay) = (x - alone.offset_px[0], y - alone.offset_px[1]);
            (0..alone.rgba.width() as i32).contains(&ax)
                && (0..alone.rgba.height() as i32).contains(&ay)
                && alone.alpha(ax as u32, ay as u32) != 0
        };
        let near_alone =
            |x: i32, y: i32| (-2..=2).any(|dy| (-2..=2).any(|dx| alone_at(x + dx, y + dy)));
        let (mut on, mut inside) = (0usize, 0usize);
        for (x, y, p) in v.rgba.enumerate_pixels() {
            if p[3] == 0 {
                continue;
            }
            on += 1;
            if near_alone(x as i32 + v.offset_px[0], y as i32 + v.offset_px[1]) {
                inside += 1;
            }
        }
        let frac = inside as f64 / on as f64;
        assert!(
            frac > 0.95,
            "{}: {frac} of its mask on the model alone",
            v.name
        );
        shares.push(v.mask_px as f64 / alone.mask_px as f64);
    }
    assert!(compared >= 3, "{compared} of 6 views rendered alone");
    assert!(
        shares.iter().all(|s| *s < 1.1),
        "visible shares {shares:?}: a view larger than the model at its pose"
    );
    assert!(
        shares.iter().sum::<f64>() / shares.len() as f64 > 0.5,
        "visible shares {shares:?}: the views are smaller than the model at their pose"
    );
    // Their samples: training only, the mask covered by the model at the sample's pose.
    let n = model.views.len();
    model.rendered = views;
    let config = PoseConfig {
        per_view: 4,
        bin_views: 6,
        ..PoseConfig::default()
    };
    for view_index in n..n + model.rendered.len() {
        let (sample, _) =
            generate_pose_sample(3, &config, &model, view_index, 2, 0, &bank).unwrap();
        let r = &sample.record;
        assert!(r.view.starts_with("bin_") && r.split == Split::Train);
        assert_mask_covered_by_cloud(&model, &sample, &r.view);
    }
}

#[test]
fn symmetric_targets_are_canonical_and_turn_with_the_sample() {
    let (model, bank) = setup("paper_roll");
    assert!(model.symmetry.continuous_axis().is_some() && model.symmetry.flips_axis());
    let config = PoseConfig {
        per_view: 6,
        ..PoseConfig::default()
    };
    for view_index in [1, 8] {
        let view = &model.views[view_index];
        let canonical_view = canonical_rotation(&view.camera_from_object.rotation, &model.symmetry);
        for k in 0..6 {
            let (sample, _) =
                generate_pose_sample(9, &config, &model, view_index, k, 0, &bank).unwrap();
            let r = &sample.record;
            let q = quaternion_from_wxyz(r.quaternion_wxyz).unwrap();
            let turn = in_plane_turn(r.in_plane_deg.to_radians()).rotation;
            assert!(q.angle_to(&(turn * canonical_view)) < 1e-9);
        }
    }
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let (model, bank) = setup("drill_1");
    let config = PoseConfig::default();
    let bytes = |seed| {
        let (s, _) = generate_pose_sample(seed, &config, &model, 2, 5, 0, &bank).unwrap();
        (
            encode_png(&s.rgb).unwrap(),
            encode_png(&s.mask_visib).unwrap(),
            serde_json::to_string(&s.record).unwrap(),
        )
    };
    assert_eq!(bytes(4), bytes(4));
    assert_ne!(bytes(4).0, bytes(5).0);
}
