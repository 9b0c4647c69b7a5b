//! The BOP export of the pose set, end to end: an object model built in-process from a small
//! simulated capture, hand-made pose samples whose masks are the model's cloud projected with a
//! known pose and intrinsics, written with `synth::bop`, read back with `read_scene` and — when
//! a Python with numpy and Pillow is available (`KREISEL_PEER_PYTHON`, else `python3`) — checked
//! by the independent peer `tools/bop_check.py`.

use crate::common;

use image::{GrayImage, Luma, Rgb, RgbImage};
use kreisel_hal::geometry::{quaternion_wxyz, PoseRecord};
use kreisel_trainer::synth::bop::{self, BopScene};
use kreisel_trainer::synth::pose::{PoseSample, PoseSampleRecord};
use kreisel_trainer::synth::source::{load_model, ObjectModel};
use kreisel_trainer::synth::Split;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const CLASS_ID: u8 = 3;
const SIZE_PX: u32 = 96;
const ROTATIONS_PER_VIEW: u32 = 3;

/// The spray bottle (2 sequences × 8 stops) as class 3, loaded once per test binary.
fn fixture() -> &'static ObjectModel {
    static MODEL: OnceLock<ObjectModel> = OnceLock::new();
    MODEL.get_or_init(|| {
        load_model(&common::model_dir("spray_bottle", 8), CLASS_ID, 5, 0.25).expect("load model")
    })
}

/// `[x, y, w, h]` counting pixels (the record's convention) and the pixel count.
fn mask_box(mask: &GrayImage) -> ([i32; 4], u32) {
    let (mut x0, mut y0, mut x1, mut y1, mut n) = (i32::MAX, i32::MAX, -1, -1, 0);
    for (x, y, p) in mask.enumerate_pixels() {
        if p[0] != 0 {
            n += 1;
            x0 = x0.min(x as i32);
            y0 = y0.min(y as i32);
            x1 = x1.max(x as i32);
            y1 = y1.max(y as i32);
        }
    }
    if n == 0 {
        return ([-1; 4], 0);
    }
    ([x0, y0, x1 - x0 + 1, y1 - y0 + 1], n)
}

/// A consistent hand-made sample: the view's pose turned in-plane by `angle_rad` about the
/// optical axis, a crop K centred on the object origin, the mask = pixels hit by the cloud
/// projected with that pose and K, an occluder over the left quarter of the mask's box.
fn make_sample(model: &ObjectModel, view_index: usize, image_id: u32, rotation: u32) -> PoseSample {
    let view = &model.views[view_index];
    let angle_rad = std::f64::consts::TAU * rotation as f64 / ROTATIONS_PER_VIEW as f64 + 0.3;
    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle_rad);
    let camera_from_object =
        Isometry3::from_parts(Default::default(), turn) * view.camera_from_object;
    let intr = &model.intrinsics;
    let o = camera_from_object.translation.vector;
    let (u0, v0) = (intr.fx * o.x / o.z + intr.cx, intr.fy * o.y / o.z + intr.cy);
    let side = model.pose_crop_px as f64;
    let (wx, wy) = (u0 - side / 2.0, v0 - side / 2.0);
    let s = SIZE_PX as f64 / side;
    let cam_k = [
        intr.fx * s,
        0.0,
        (intr.cx - wx) * s,
        0.0,
        intr.fy * s,
        (intr.cy - wy) * s,
        0.0,
        0.0,
        1.0,
    ];
    let mut mask = GrayImage::new(SIZE_PX, SIZE_PX);
    let mut rgb = RgbImage::from_pixel(SIZE_PX, SIZE_PX, Rgb([200, 30, 30]));
    for (p, c) in model.cloud.points_m.iter().zip(&model.cloud.colours_rgb) {
        let q = camera_from_object * p;
        if q.z <= 1e-6 {
            continue;
        }
        let u = cam_k[0] * q.x / q.z + cam_k[2];
        let v = cam_k[4] * q.y / q.z + cam_k[5];
        if u >= 0.0 && v >= 0.0 && u < SIZE_PX as f64 && v < SIZE_PX as f64 {
            mask.put_pixel(u as u32, v as u32, Luma([255]));
            rgb.put_pixel(u as u32, v as u32, Rgb(*c));
        }
    }
    let (bbox_obj, px_count_all) = mask_box(&mask);
    assert!(px_count_all > 50, "the fixture object must be visible");
    let occluder = [
        bbox_obj[0] as u32,
        bbox_obj[1] as u32,
        (bbox_obj[2] / 4).max(1) as u32,
        bbox_obj[3] as u32,
    ];
    let mut mask_visib = mask.clone();
    for y in occluder[1]..occluder[1] + occluder[3] {
        for x in occluder[0]..occluder[0] + occluder[2] {
            mask_visib.put_pixel(x, y, Luma([0]));
        }
    }
    let (bbox_visib, px_count_visib) = mask_box(&mask_visib);
    let origin_px = [(u0 - wx) * s, (v0 - wy) * s];
    let record = PoseSampleRecord {
        image_id,
        class_id: model.class_id,
        object: model.name.clone(),
        split: view.split,
        view: view.name.clone(),
        rotation_index: rotation,
        in_plane_deg: angle_rad.to_degrees(),
        window_px: [wx, wy, side],
        size_px: SIZE_PX,
        origin_px,
        origin_unit: [
            origin_px[0] / SIZE_PX as f64 * 2.0 - 1.0,
            origin_px[1] / SIZE_PX as f64 * 2.0 - 1.0,
        ],
        quaternion_wxyz: quaternion_wxyz(&camera_from_object.rotation),
        camera_from_object: PoseRecord::from(&camera_from_object),
        cam_k,
        occlusion: 1.0 - px_count_visib as f64 / px_count_all as f64,
        occluder_px: Some(occluder),
        px_count_all,
        px_count_visib,
        bbox_obj,
        bbox_visib,
        background: "flat red".into(),
    };
    PoseSample {
        rgb,
        mask,
        mask_visib,
        record,
    }
}

/// Writes a small BOP set under `out/pose` (three views per split, [`ROTATIONS_PER_VIEW`]
/// samples each); returns the pose root and the records per split.
fn write_dataset(out: &Path) -> (PathBuf, Vec<(Split, Vec<PoseSampleRecord>)>) {
    let model = fixture();
    let root = out.join("pose");
    bop::write_root(&root, std::slice::from_ref(model)).expect("write root");
    let mut scenes = Vec::new();
    for split in Split::ALL {
        let views: Vec<usize> = model.views_of(split).map(|(i, _)| i).take(3).collect();
        assert!(!views.is_empty(), "fixture has no {} views", split.name());
        let jobs: Vec<(usize, u32, u32)> = views
            .iter()
            .enumerate()
            .flat_map(|(k, &v)| {
                (0..ROTATIONS_PER_VIEW).map(move |r| (v, k as u32 * ROTATIONS_PER_VIEW + r, r))
            })
            .collect();
        let dir = bop::scene_dir(&root, split, model.class_id);
        let records: Vec<PoseSampleRecord> = jobs
            .par_iter()
            .map(|&(v, id, r)| {
                let sample = make_sample(model, v, id, r);
                bop::write_sample(&dir, &sample).expect("write sample");
                sample.record
            })
            .collect();
        // Out of order on purpose: the writer sorts by image id.
        let mut shuffled = records.clone();
        shuffled.reverse();
        bop::write_scene_files(&dir, &shuffled).expect("write scene files");
        scenes.push((split, records));
    }
    (root, scenes)
}

/// The Python of the peer check, if one with numpy and Pillow is available.
fn peer_python() -> Option<String> {
    let works = |py: &str| {
        Command::new(py)
            .args(["-c", "import numpy, PIL"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false)
    };
    // Named explicitly (CI does): it must work, a silent skip would hide a broken set-up.
    if let Ok(py) = std::env::var("KREISEL_PEER_PYTHON") {
        assert!(
            works(&py),
            "KREISEL_PEER_PYTHON={py} cannot import numpy and PIL"
        );
        return Some(py);
    }
    // In CI the peer must run: a skip there would pass quietly.
    assert!(
        std::env::var_os("CI").is_none(),
        "CI is set but KREISEL_PEER_PYTHON is not (.ci/peer-venv.sh makes the venv)"
    );
    works("python3").then(|| "python3".to_string())
}

/// Runs `tools/bop_check.py` on `root`: (exit success, stdout, stderr).
fn run_checker(py: &str, root: &Path) -> (bool, String, String) {
    let tool = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/bop_check.py");
    let out = Command::new(py)
        .arg(tool)
        .arg(root)
        .output()
        .expect("run bop_check.py");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn check_read_back(dir: &Path, records: &[PoseSampleRecord], scene: &BopScene) {
    assert_eq!(scene.images.len(), records.len());
    assert_eq!(scene.samples.as_deref(), Some(records));
    for (im, r) in scene.images.iter().zip(records) {
        assert_eq!(im.image_id, r.image_id);
        assert_eq!(im.gt.len(), 1);
        let g = &im.gt[0];
        assert_eq!(g.obj_id, CLASS_ID as u32);
        let pose = r.camera_from_object.to_pose("record").unwrap();
        let m = pose.rotation.to_rotation_matrix();
        for row in 0..3 {
            for col in 0..3 {
                assert!((g.cam_r_m2c[3 * row + col] - m[(row, col)]).abs() < 1e-12);
            }
            let t_mm = 1000.0 * r.camera_from_object.translation_m[row];
            assert!((g.cam_t_m2c[row] - t_mm).abs() < 1e-9);
        }
        let k = bop::pixel_corner_k(&im.camera.cam_k);
        for (a, b) in k.iter().zip(&r.cam_k) {
            assert!((a - b).abs() < 1e-9, "{k:?} vs {:?}", r.cam_k);
        }
        // The gt info against the written masks, in BOP's box convention.
        let info = &im.gt_info[0];
        for (visible, bbox, count) in [
            (false, info.bbox_obj, info.px_count_all),
            (true, info.bbox_visib, info.px_count_visib),
        ] {
            let mask = image::open(bop::mask_path(dir, r.image_id, visible))
                .unwrap()
                .into_luma8();
            assert_eq!(mask.dimensions(), (SIZE_PX, SIZE_PX));
            let (b, n) = mask_box(&mask);
            assert_eq!(count, n as u64);
            assert_eq!(bbox, [b[0], b[1], b[2] - 1, b[3] - 1]);
        }
        assert_eq!(info.px_count_valid, info.px_count_all);
        assert!(
            (info.visib_fract - info.px_count_visib as f64 / info.px_count_all as f64).abs()
                < 1e-15
        );
        let rgb = image::open(bop::rgb_path(dir, r.image_id)).unwrap();
        assert_eq!((rgb.width(), rgb.height()), (SIZE_PX, SIZE_PX));
    }
}

#[test]
fn bop_export_reads_back_and_passes_the_peer_check() {
    let out = tempfile::tempdir().unwrap();
    let (root, scenes) = write_dataset(out.path());
    let model = fixture();
    for (split, records) in &scenes {
        let dir = bop::scene_dir(&root, *split, CLASS_ID);
        assert!(dir.ends_with(format!("{}/000003", split.name())));
        let scene = bop::read_scene(&dir).expect("read scene");
        check_read_back(&dir, records, &scene);
    }
    let cam = bop::read_camera(&root).unwrap();
    assert_eq!(
        (cam.width, cam.height),
        (model.intrinsics.width, model.intrinsics.height)
    );
    assert!((cam.cx - (model.intrinsics.cx - 0.5)).abs() < 1e-12);
    let info = bop::read_models_info(&root).unwrap();
    let mi = &info[&(CLASS_ID as u32)];
    let pts: Vec<_> = model.cloud.points_m.iter().map(|p| p * 1000.0).collect();
    let (mut lo, mut hi) = (pts[0], pts[0]);
    for p in &pts {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    for a in 0..3 {
        assert!(([mi.min_x, mi.min_y, mi.min_z][a] - lo[a]).abs() < 1e-3);
        assert!(([mi.size_x, mi.size_y, mi.size_z][a] - (hi[a] - lo[a])).abs() < 1e-3);
    }
    // The diameter lies between the largest extent and the box diagonal, and no pair of a
    // subsample is farther apart.
    let max_size = mi.size_x.max(mi.size_y).max(mi.size_z);
    assert!(mi.diameter >= max_size - 1e-9 && mi.diameter <= (hi - lo).norm() + 1e-9);
    let sub: Vec<_> = pts.iter().step_by(pts.len() / 2000 + 1).collect();
    for p in &sub {
        for q in &sub {
            assert!((*p - *q).norm() <= mi.diameter + 1e-3);
        }
    }
    let ply = root.join("models/obj_000003.ply");
    let text = std::fs::read_to_string(&ply).unwrap();
    assert!(text.contains(&format!("element vertex {}\n", pts.len())));

    match peer_python() {
        Some(py) => {
            let (ok, stdout, stderr) = run_checker(&py, &root);
            eprintln!("bop_check.py:\n{stdout}{stderr}");
            assert!(ok, "peer check failed:\n{stdout}\n{stderr}");
            assert!(
                stdout.contains("train/000003:") && stdout.contains("val/000003:"),
                "{stdout}"
            );
            assert!(stdout.contains("0 problems"), "{stdout}");
        }
        None => {
            eprintln!(
                "SKIPPED the Python peer check (tools/bop_check.py): no KREISEL_PEER_PYTHON and no \
                 python3 with numpy and Pillow (.ci/peer-venv.sh makes one); the Rust read-back was checked"
            )
        }
    }
}

#[test]
fn peer_check_names_a_corrupted_pose_and_gt_info() {
    let out = tempfile::tempdir().unwrap();
    let (root, _) = write_dataset(out.path());
    let dir = bop::scene_dir(&root, Split::Train, CLASS_ID);
    // Move image 2's object 40 mm sideways: its model no longer projects onto its mask.
    let gt_path = dir.join("scene_gt.json");
    let mut gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&gt_path).unwrap()).unwrap();
    let t = gt["2"][0]["cam_t_m2c"][0].as_f64().unwrap();
    gt["2"][0]["cam_t_m2c"][0] = serde_json::json!(t + 40.0);
    std::fs::write(&gt_path, serde_json::to_vec(&gt).unwrap()).unwrap();
    // Still a well-formed scene for the Rust reader, with the corrupted number.
    let scene = bop::read_scene(&dir).unwrap();
    assert!((scene.images[2].gt[0].cam_t_m2c[0] - t - 40.0).abs() < 1e-9);
    let Some(py) = peer_python() else {
        eprintln!("SKIPPED the Python peer check: no python with numpy and Pillow");
        return;
    };
    let (ok, stdout, stderr) = run_checker(&py, &root);
    assert!(!ok, "the checker accepted a corrupted cam_t:\n{stdout}");
    assert!(
        stderr.contains("scene_gt.json: image 2:") && stderr.contains("land on mask"),
        "{stderr}"
    );
    assert!(
        stderr
            .lines()
            .all(|l| l.contains("scene_gt.json: image 2: gt 0:")),
        "only image 2 is wrong:\n{stderr}"
    );
    assert!(
        stdout.contains("train/000003:") && stdout.contains("FAILED"),
        "{stdout}"
    );

    // Image 5 half as far again (a scale error): the projection shrinks into the mask's middle,
    // and only the box comparison notices.
    for k in 0..3 {
        let t = gt["5"][0]["cam_t_m2c"][k].as_f64().unwrap();
        gt["5"][0]["cam_t_m2c"][k] = serde_json::json!(t * 1.5);
    }
    std::fs::write(&gt_path, serde_json::to_vec(&gt).unwrap()).unwrap();
    let (ok, _, stderr) = run_checker(&py, &root);
    assert!(!ok);
    assert!(
        stderr.contains("scene_gt.json: image 5: gt 0: the projected model spans"),
        "{stderr}"
    );

    // A wrong pixel count in the gt info of another image.
    let info_path = dir.join("scene_gt_info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    let n = info["4"][0]["px_count_visib"].as_u64().unwrap();
    info["4"][0]["px_count_visib"] = serde_json::json!(n + 1);
    std::fs::write(&info_path, serde_json::to_vec(&info).unwrap()).unwrap();
    let (ok, _, stderr) = run_checker(&py, &root);
    assert!(!ok);
    assert!(
        stderr.contains("scene_gt_info.json: image 4: gt 0: px_count_visib"),
        "{stderr}"
    );
    assert!(
        stderr.contains("scene_gt_info.json: image 4: gt 0: visib_fract"),
        "{stderr}"
    );
}

/// A roll's symmetry (continuous axis plus the end-over-end flip) is written as both
/// `symmetries_continuous` and `symmetries_discrete`, and the peer check reads both: it accepts
/// them, and refuses a discrete symmetry that moves the continuous axis.
#[test]
fn continuous_and_discrete_symmetries_are_written_together() {
    use kreisel_models::symmetry::{DiscreteGenerator, Symmetry};
    let out = tempfile::tempdir().unwrap();
    let (root, _) = write_dataset(out.path());
    let mut model = fixture().clone();
    let flip = DiscreteGenerator {
        axis: [1.0, 0.0, 0.0],
        order: 2,
    };
    model.symmetry = Symmetry::new(Some([0.0, 0.0, 1.0]), &[flip]).unwrap();
    bop::write_root(&root, std::slice::from_ref(&model)).expect("write root");
    let info = bop::read_models_info(&root).unwrap();
    let mi = &info[&(CLASS_ID as u32)];
    assert_eq!(mi.symmetries_continuous.len(), 1);
    assert_eq!(mi.symmetries_continuous[0].axis, [0.0, 0.0, 1.0]);
    assert_eq!(mi.symmetries_discrete.len(), 1);
    let d = mi.symmetries_discrete[0];
    // The flip about x: diag(1, -1, -1), translation 0.
    let expected = [
        1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    ];
    assert!(
        d.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-12),
        "{d:?}"
    );
    let Some(py) = peer_python() else {
        eprintln!("SKIPPED the Python peer check: no python with numpy and Pillow");
        return;
    };
    let (ok, stdout, stderr) = run_checker(&py, &root);
    assert!(ok && stdout.contains("0 problems"), "{stdout}\n{stderr}");
    // A quarter turn about x moves the axis: not a symmetry of a roll.
    let path = root.join("models/models_info.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    json[CLASS_ID.to_string()]["symmetries_discrete"][0] = serde_json::json!([
        1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
    ]);
    std::fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
    let (ok, stdout, stderr) = run_checker(&py, &root);
    assert!(
        !ok,
        "the checker accepted a discrete symmetry moving the axis:\n{stdout}"
    );
    assert!(
        stderr.contains("moves the continuous symmetry axis"),
        "{stderr}"
    );
}
