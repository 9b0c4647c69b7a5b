//! The runtime's stages on a network with known logits (`common::colour_net`): instances,
//! boxes, depth and 3D positions, informed segmentation, the contract checks on loading, and
//! thousands of hostile frames that must give a result or a reasoned error, never a panic.

mod common;

use common::{
    colour_net, plate_points, pose_net, pose_net_with_points, scene, Tweak, CLASSES, POSE_OUT,
};
use kreisel_runtime::net::SegNet;
use kreisel_runtime::pose::PoseNet;
use kreisel_runtime::refine::RefineOptions;
use kreisel_runtime::{Perception, PoseStatus, RunOptions};
use proptest::prelude::*;
use std::path::Path;

fn perception(w: u32, h: u32) -> Perception {
    let bytes = colour_net(w, h, &Tweak::default());
    Perception::new(SegNet::from_bytes(Path::new("colour.onnx"), &bytes).unwrap()).unwrap()
}

#[test]
fn instances_boxes_depth_and_positions_come_out_of_the_frame() {
    let mut p = perception(320, 240);
    assert_eq!(p.classes(), CLASSES);
    let frame = scene();
    let d = p.run(&frame, &RunOptions::default()).unwrap();
    assert!(d.warnings.is_empty(), "{:?}", d.warnings);
    assert_eq!(d.instances.len(), 2, "{:#?}", d.instances);
    let by = |c: &str| d.instances.iter().find(|i| i.class == c).unwrap();
    let square = by("red_box");
    // 100 × 100 pixels; the 2× upsampling may move the edge by a pixel.
    assert!(
        (9_600..=10_400).contains(&square.pixels),
        "{}",
        square.pixels
    );
    for (got, want) in square.bbox.iter().zip([100, 80, 199, 179]) {
        assert!(got.abs_diff(want) <= 1, "box {:?}", square.bbox);
    }
    assert!(
        (square.depth_m.unwrap() - 0.8).abs() < 1e-9,
        "{:?}",
        square.depth_m
    );
    assert!(square.depth_coverage > 0.99);
    let pos = square.position_m.unwrap();
    // Centroid (150, 130) at 0.8 m with f = 600, c = (320, 240).
    assert!(
        (pos[0] - (150.0 - 320.0) / 600.0 * 0.8).abs() < 2e-3,
        "{pos:?}"
    );
    assert!(
        (pos[1] - (130.0 - 240.0) / 600.0 * 0.8).abs() < 2e-3,
        "{pos:?}"
    );
    assert_eq!(square.pose_status, PoseStatus::NoPoseNet);
    assert!(square.camera_from_object.is_none());
    let disc = by("green_disc");
    let area = std::f64::consts::PI * 60.0 * 60.0;
    assert!(
        (disc.pixels as f64 - area).abs() < 0.03 * area,
        "{}",
        disc.pixels
    );
    assert!(
        (disc.depth_m.unwrap() - 0.7).abs() < 1e-9,
        "{:?}",
        disc.depth_m
    );
    assert!(!disc.touches_border);
    // Labels at the frame's size; the instance map points into the instances.
    let labels = p.labels().unwrap();
    assert_eq!(labels.dimensions(), (640, 480));
    assert_eq!(labels.get_pixel(150, 130)[0], 1);
    assert_eq!(labels.get_pixel(420, 300)[0], 2);
    assert_eq!(labels.get_pixel(5, 5)[0], 0);
    let map = p.instance_map();
    let k = map[130 * 640 + 150] as usize;
    assert_eq!(d.instances[k - 1].class, "red_box");
    assert!(d.boundary_pixels > 0 && d.boundary_pixels < 5_000);
    assert!(d.times.total_ms >= d.times.segmentation_ms);
}

#[test]
fn a_graph_cut_at_its_coarse_logits_finds_the_same_instances() {
    // The same net with its logits at half resolution and a final bilinear Resize: the
    // runtime stops before the Resize and scales to the frame itself.
    let bytes = colour_net(
        320,
        240,
        &Tweak {
            coarse: true,
            ..Tweak::default()
        },
    );
    let seg = SegNet::from_bytes(Path::new("coarse.onnx"), &bytes).unwrap();
    assert_eq!(seg.logits_size(), (160, 120));
    let mut coarse = Perception::new(seg).unwrap();
    let mut full = perception(320, 240);
    let (a, b) = (
        coarse.run(&scene(), &RunOptions::default()).unwrap(),
        full.run(&scene(), &RunOptions::default()).unwrap(),
    );
    assert_eq!(a.instances.len(), 2, "{:#?}", a.instances);
    for (x, y) in a.instances.iter().zip(&b.instances) {
        assert_eq!(x.class, y.class);
        let d = x.pixels.abs_diff(y.pixels) as f64 / y.pixels as f64;
        assert!(d < 0.03, "{} vs {} pixels", x.pixels, y.pixels);
    }
    // A coarse tensor the graph lacks is named with its key.
    let bytes = colour_net(
        64,
        48,
        &Tweak {
            coarse: true,
            key_value: Some(("kreisel.coarse_logits", "features_9")),
            ..Tweak::default()
        },
    );
    let e = SegNet::from_bytes(Path::new("nets/seg.onnx"), &bytes)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("nets/seg.onnx")
            && e.contains("kreisel.coarse_logits")
            && e.contains("features_9"),
        "{e}"
    );
}

#[test]
fn informed_segmentation_only_finds_the_classes_said_present() {
    let mut p = perception(320, 240);
    let ids = p.class_ids(&["red_box"]).unwrap();
    let d = p
        .run(
            &scene(),
            &RunOptions {
                present: Some(ids),
                ..RunOptions::default()
            },
        )
        .unwrap();
    let classes: Vec<&str> = d.instances.iter().map(|i| i.class.as_str()).collect();
    assert_eq!(classes, ["red_box"]);
    assert_eq!(d.present.as_deref(), Some(&["red_box".to_string()][..]));
    let e = p.class_ids(&["drill_9"]).unwrap_err().to_string();
    assert!(e.contains("drill_9") && e.contains("red_box"), "{e}");
    let e = p
        .run(
            &scene(),
            &RunOptions {
                present: Some(vec![7]),
                ..RunOptions::default()
            },
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("present"), "{e}");
}

#[test]
fn an_object_cut_by_the_border_and_a_frame_without_depth_still_give_instances() {
    let mut p = perception(320, 240);
    let mut frame = scene();
    for y in 0..480 {
        for x in 600..640 {
            frame.colour.put_pixel(x, y, image::Rgb([230, 20, 20]));
        }
    }
    frame.depth.pixels_mut().for_each(|d| d[0] = 0);
    frame.depth_scale_m = f64::NAN;
    let d = p.run(&frame, &RunOptions::default()).unwrap();
    let cut = d
        .instances
        .iter()
        .find(|i| i.bbox[2] == 639)
        .expect("the strip at the border");
    assert!(cut.touches_border);
    assert!(d
        .instances
        .iter()
        .all(|i| i.depth_m.is_none() && i.position_m.is_none()));
    assert!(
        d.warnings.iter().any(|w| w.contains("depth_scale_m")),
        "{:?}",
        d.warnings
    );
}

#[test]
fn files_that_break_the_contract_are_refused_naming_the_file_and_the_key() {
    let path = Path::new("nets/broken.onnx");
    let cases: Vec<(Tweak, &str)> = vec![
        (
            Tweak {
                kind: Some(kreisel_models::onnx::NetKind::Pose),
                ..Tweak::default()
            },
            // A file that says it is a pose net lacks the pose net's description.
            "kreisel.pose",
        ),
        (
            Tweak {
                drop_key: Some("kreisel.classes"),
                ..Tweak::default()
            },
            "kreisel.classes",
        ),
        (
            Tweak {
                key_value: Some(("kreisel.input", "{\"width\": 320}")),
                ..Tweak::default()
            },
            "kreisel.input",
        ),
        (
            Tweak {
                input_name: Some("data"),
                ..Tweak::default()
            },
            "`image`",
        ),
        (
            Tweak {
                output_name: Some("probabilities"),
                ..Tweak::default()
            },
            "`logits`",
        ),
        (
            Tweak {
                channels: Some(5),
                ..Tweak::default()
            },
            "kreisel.classes",
        ),
    ];
    for (tweak, needle) in cases {
        let bytes = colour_net(64, 48, &tweak);
        let e = SegNet::from_bytes(path, &bytes).unwrap_err().to_string();
        assert!(e.contains("nets/broken.onnx"), "{tweak:?}: {e}");
        assert!(e.contains(needle), "{tweak:?}: `{needle}` not in: {e}");
    }
    let e = SegNet::from_bytes(path, b"not a protobuf at all")
        .unwrap_err()
        .to_string();
    assert!(e.contains("nets/broken.onnx") && e.contains("ONNX"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let e = Perception::load(dir.path()).unwrap_err().to_string();
    assert!(e.contains("seg.onnx"), "{e}");
}

/// A frame of any size, colour and depth, with hostile scales and intrinsics.
fn hostile_frame() -> impl Strategy<Value = kreisel_hal::frame::RgbdFrame> {
    (
        (1u32..90, 1u32..70),
        any::<u64>(),
        prop_oneof![
            Just(f64::NAN),
            Just(0.0),
            Just(-1.0),
            Just(f64::INFINITY),
            Just(1.0 / 8000.0),
            Just(1e-3)
        ],
        prop_oneof![
            Just(f64::NAN),
            Just(0.0),
            Just(600.0),
            Just(1e-9),
            Just(1e12)
        ],
        any::<bool>(),
        any::<bool>(),
    )
        .prop_map(|((w, h), seed, scale, fx, depth_fits, intr_fits)| {
            let mut s = seed | 1;
            let mut next = move || {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                s
            };
            let colour = image::RgbImage::from_fn(w, h, |_, _| {
                let v = next();
                // Large blocks of one colour make instances; the rest is noise.
                image::Rgb([
                    (v & 0xFF) as u8,
                    ((v >> 8) & 0xFF) as u8,
                    ((v >> 16) & 0xFF) as u8,
                ])
            });
            let (dw, dh) = if depth_fits { (w, h) } else { (w + 1, h) };
            let depth = kreisel_hal::frame::DepthImage::from_fn(dw, dh, |_, _| {
                image::Luma([match next() % 4 {
                    0 => 0,
                    1 => u16::MAX,
                    _ => (next() & 0xFFFF) as u16,
                }])
            });
            let (iw, ih) = if intr_fits { (w, h) } else { (640, 480) };
            kreisel_hal::frame::RgbdFrame {
                frame_number: 0,
                colour,
                depth,
                depth_scale_m: scale,
                intrinsics: kreisel_hal::geometry::Intrinsics {
                    width: iw,
                    height: ih,
                    fx,
                    fy: fx,
                    cx: f64::from(iw) / 2.0,
                    cy: f64::from(ih) / 2.0,
                    distortion: Default::default(),
                },
                device_time_ns: 0,
                host_time_ns: 0,
                truth: None,
            }
        })
}

#[test]
fn poses_come_from_the_crop_the_depth_and_the_intrinsics() {
    let pose = PoseNet::from_bytes(Path::new("pose.onnx"), &pose_net(32, None)).unwrap();
    let mut p = perception(320, 240).with_pose(pose).unwrap();
    let frame = scene();
    let d = p.run(&frame, &RunOptions::default()).unwrap();
    let square = d.instances.iter().find(|i| i.class == "red_box").unwrap();
    assert_eq!(
        square.pose_status,
        PoseStatus::Posed,
        "{}",
        square.pose_reason
    );
    // Crop: 200 px at 0.8 m (the reference distance, f = focal) centred on the box centre
    // (150, 130); the net says (0.5, -0.5) of it: (150 + 50, 130 - 50).
    let [x0, y0, side] = square.crop_px.unwrap();
    assert!(
        (side - 200.0).abs() < 1e-9
            && (x0 + 100.0 - 150.0).abs() <= 1.0
            && (y0 + 100.0 - 130.0).abs() <= 1.0
    );
    let o = square.origin_px.unwrap();
    assert!(
        (o[0] - (x0 + 0.75 * side)).abs() < 1e-6 && (o[1] - (y0 + 0.25 * side)).abs() < 1e-6,
        "{o:?}"
    );
    // (200, 80) lies on the square's corner: the depth there is the square's (0.8 m).
    let m = square.camera_from_object.unwrap();
    assert!((m[2][3] - 0.8).abs() < 1e-9, "{m:?}");
    assert!((m[0][3] - (o[0] - 320.0) / 600.0 * 0.8).abs() < 1e-9);
    assert!((m[1][3] - (o[1] - 240.0) / 600.0 * 0.8).abs() < 1e-9);
    // POSE_OUT's quaternion (2, 0, 0, 0) normalised: the identity.
    assert_eq!(POSE_OUT[2], 2.0);
    for (r, row) in m.iter().take(3).enumerate() {
        for (c, v) in row.iter().take(3).enumerate() {
            assert!((v - f64::from(u8::from(r == c))).abs() < 1e-9);
        }
    }
    assert_eq!(m[3], [0.0, 0.0, 0.0, 1.0]);
    // Only the classes asked for, and at most one instance, are posed.
    let only_disc = p.class_ids(&["green_disc"]).unwrap();
    let d = p
        .run(
            &frame,
            &RunOptions {
                pose_classes: Some(only_disc),
                ..RunOptions::default()
            },
        )
        .unwrap();
    let status = |d: &kreisel_runtime::Detections, c: &str| {
        d.instances
            .iter()
            .find(|i| i.class == c)
            .unwrap()
            .pose_status
    };
    assert_eq!(status(&d, "red_box"), PoseStatus::NotRequested);
    assert_eq!(status(&d, "green_disc"), PoseStatus::Posed);
    let d = p
        .run(
            &frame,
            &RunOptions {
                max_poses: Some(1),
                ..RunOptions::default()
            },
        )
        .unwrap();
    // The disc (11 300 px) is larger than the square (10 000 px).
    assert_eq!(status(&d, "green_disc"), PoseStatus::Posed);
    assert_eq!(status(&d, "red_box"), PoseStatus::NotRequested);
    // No depth: no scale for the crop, a reasoned no-pose.
    let mut flat = scene();
    flat.depth.pixels_mut().for_each(|v| v.0[0] = 0);
    let d = p.run(&flat, &RunOptions::default()).unwrap();
    assert_eq!(status(&d, "red_box"), PoseStatus::NoDepth);
    assert!(d.times.pose_ms >= 0.0);
}

#[test]
fn icp_moves_the_net_s_pose_onto_the_observed_surface_and_reports_the_fit() {
    let bytes = pose_net_with_points(32, None, &plate_points());
    let pose = PoseNet::from_bytes(Path::new("pose.onnx"), &bytes).unwrap();
    let mut p = perception(320, 240).with_pose(pose).unwrap();
    let frame = scene();
    let options = RunOptions {
        refine: Some(RefineOptions::default()),
        pose_classes: Some(p.class_ids(&["red_box"]).unwrap()),
        ..RunOptions::default()
    };
    let d = p.run(&frame, &options).unwrap();
    let square = d.instances.iter().find(|i| i.class == "red_box").unwrap();
    let r = square.refinement.as_ref().expect("refined");
    // The net put the origin on the square's corner (200, 80); the plate's centre is the
    // square's (150, 130) at 0.8 m. The plate is coplanar with the grey wall behind it, so
    // ICP holds depth and tilt; the re-placed start (hypothesis 1) centres it.
    let m = square.camera_from_object.unwrap();
    let centre = [(150.0 - 320.0) / 600.0 * 0.8, (130.0 - 240.0) / 600.0 * 0.8];
    assert!((m[2][3] - 0.8).abs() < 0.002, "{m:?}");
    assert!(
        (m[0][3] - centre[0]).abs() < 0.01 && (m[1][3] - centre[1]).abs() < 0.01,
        "{m:?} vs {centre:?} ({r:?})"
    );
    assert!(m[2][2] > 0.999, "the plate still faces the camera: {m:?}");
    // The plate's points are centred on its origin: its centre is the pose's translation.
    let c = square.centre_m.expect("centre with model points");
    assert!(
        (0..3).all(|k| (c[k] - m[k][3]).abs() < 1e-3),
        "{c:?} vs {m:?}"
    );
    assert!(r.inlier_fraction > 0.9 && r.rms_mm < 1.0, "{r:?}");
    // The net's pose (at the corner, 50 px ≈ 6.7 cm off in x and y) is kept beside it.
    let net = r.net_camera_from_object;
    assert!((net[0][3] - m[0][3]).abs() > 0.05 && (net[1][3] - m[1][3]).abs() > 0.05);
    assert!(d.times.refine_ms > 0.0);
    // Without model points in the file: the net's pose stays, and a warning says why.
    let pose = PoseNet::from_bytes(Path::new("pose.onnx"), &pose_net(32, None)).unwrap();
    let mut p = perception(320, 240).with_pose(pose).unwrap();
    let d = p.run(&frame, &options).unwrap();
    let square = d.instances.iter().find(|i| i.class == "red_box").unwrap();
    assert!(square.refinement.is_none() && square.camera_from_object.is_some());
    assert!(
        d.warnings
            .iter()
            .any(|w| w.contains("no model points for red_box")),
        "{:?}",
        d.warnings
    );
}

#[test]
fn pose_files_that_break_the_contract_or_disagree_are_refused() {
    let path = Path::new("nets/pose.onnx");
    let other = pose_net(32, Some(&["background", "red_box", "blue_cup"]));
    let pose = PoseNet::from_bytes(path, &other).unwrap();
    let e = perception(320, 240)
        .with_pose(pose)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("nets/pose.onnx") && e.contains("kreisel.classes"),
        "{e}"
    );
    // A segmentation file is not a pose file.
    let seg = colour_net(32, 32, &Tweak::default());
    let e = PoseNet::from_bytes(path, &seg).unwrap_err().to_string();
    assert!(e.contains("kreisel.kind"), "{e}");
    // A pose file is not a segmentation file.
    let e = SegNet::from_bytes(Path::new("nets/seg.onnx"), &pose_net(32, None))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("kreisel.kind") && e.contains("nets/seg.onnx"),
        "{e}"
    );
    assert!(PoseNet::from_bytes(path, b"not onnx").is_err());
}

#[test]
fn hostile_frames_give_a_result_never_a_panic() {
    use proptest::test_runner::{Config, TestRunner};
    // One perception over every frame size: its buffers are rebuilt when the size changes;
    // with a pose net, so crops leaving the frame, tiny and huge crops are driven too, and
    // with model points, so ICP runs on whatever depth the frame has (half the cases).
    let bytes = pose_net_with_points(16, None, &plate_points());
    let pose = PoseNet::from_bytes(Path::new("pose.onnx"), &bytes).unwrap();
    let p = std::cell::RefCell::new(perception(32, 24).with_pose(pose).unwrap());
    let mut runner = TestRunner::new(Config {
        cases: 2000,
        ..Config::default()
    });
    let strategy = (
        hostile_frame(),
        proptest::option::of(proptest::collection::vec(1u8..3, 0..3)),
        proptest::option::of(0u64..50),
        proptest::option::of(0usize..6),
    );
    runner
        .run(&strategy, |(frame, present, min_pixels, hypotheses)| {
            let mut p = p.borrow_mut();
            let options = RunOptions {
                present,
                min_pixels,
                refine: hypotheses.map(|hypotheses| RefineOptions {
                    hypotheses,
                    ..RefineOptions::default()
                }),
                ..RunOptions::default()
            };
            let d = p
                .run(&frame, &options)
                .expect("a non-empty frame always gives a result");
            let (w, h) = frame.colour.dimensions();
            prop_assert_eq!(p.labels().unwrap().dimensions(), (w, h));
            prop_assert_eq!(p.instance_map().len(), (w * h) as usize);
            let total: u64 = d.instances.iter().map(|i| i.pixels).sum();
            prop_assert!(total <= u64::from(w * h));
            for i in &d.instances {
                prop_assert!(i.pixels >= min_pixels.unwrap_or(150).max(1));
                prop_assert!(i.bbox[2] < w && i.bbox[3] < h);
                prop_assert!(i.depth_m.is_none_or(|z| z.is_finite() && z > 0.0));
                prop_assert!(i.position_m.is_none_or(|p| p.iter().all(|v| v.is_finite())));
                prop_assert!((0.0..=1.0).contains(&i.depth_coverage));
                prop_assert_eq!(
                    i.pose_status == PoseStatus::Posed,
                    i.camera_from_object.is_some()
                );
                prop_assert!(i
                    .camera_from_object
                    .is_none_or(|m| m.iter().flatten().all(|v| v.is_finite())));
                let fit_in_range = i.refinement.as_ref().is_none_or(|r| {
                    (0.0..=1.0).contains(&r.inlier_fraction)
                        && (0.0..=1.0).contains(&r.free_space_fraction)
                });
                prop_assert!(fit_in_range);
                prop_assert!(i.pose_status != PoseStatus::NoPoseNet && !i.pose_reason.is_empty());
            }
            prop_assert!(serde_json::to_string(&d).is_ok());
            Ok(())
        })
        .unwrap();
}

#[test]
fn an_empty_frame_is_an_error_that_says_so() {
    let mut p = perception(32, 24);
    let mut frame = scene();
    frame.colour = image::RgbImage::new(0, 0);
    let e = p
        .run(&frame, &RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame.colour") && e.contains("empty"), "{e}");
}
