//! Integration tests of the simulator's rendering side: exact depth, object coordinates,
//! watertightness, clipping, z order, textures, objects, OBJ loading, board layout, bin scenes.

use kreisel_hal::board::{self as apriltag, BoardLayout};
use kreisel_hal::geometry::{look_at, Intrinsics, Pose};
use kreisel_models::symmetry::Symmetry;
use kreisel_sim::mesh::{Instance, Material, Mesh, Scene};
use kreisel_sim::objects::{self, load_object};
use kreisel_sim::raster::{render, RenderOutput, NEAR_PLANE_M};
use kreisel_sim::scene::{self, bin_scene, rig_scene, RigAssets, RigGeometry};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(name)
}

fn sr300() -> Intrinsics {
    Intrinsics {
        width: 640,
        height: 480,
        fx: 615.0,
        fy: 615.0,
        cx: 320.5,
        cy: 240.5,
        distortion: Default::default(),
    }
}

fn scene_of(instances: Vec<Instance>) -> Scene {
    Scene {
        instances,
        light_position_world: [0.3, -0.5, -1.0],
        light_intensity: 0.8,
        ambient: 0.3,
        background: [1, 2, 3],
    }
}

fn instance(mesh: Mesh, world_from_object: Pose, id: u16) -> Instance {
    Instance {
        mesh: Arc::new(mesh),
        world_from_object,
        instance_id: id,
        label: id as u8,
    }
}

/// Ray through the centre of pixel `(i, j)` in camera coordinates, z = 1.
fn ray(k: &Intrinsics, i: usize, j: usize) -> Vector3<f64> {
    Vector3::new(
        (i as f64 + 0.5 - k.cx) / k.fx,
        (j as f64 + 0.5 - k.cy) / k.fy,
        1.0,
    )
}

#[test]
fn cube_depth_equals_the_analytic_depth() {
    let k = sr300();
    let half = 0.1;
    let world_from_cube = Isometry3::from_parts(
        Translation3::new(0.02, -0.01, 0.0),
        UnitQuaternion::from_euler_angles(0.3, 0.5, 0.2),
    );
    let camera_from_world = look_at(
        &Point3::new(0.3, -0.6, 0.4),
        &Point3::origin(),
        &Vector3::z(),
    );
    let scene = scene_of(vec![instance(
        Mesh::cuboid([0.2; 3], Material::matte([0.7; 3])),
        world_from_cube,
        1,
    )]);
    let out = render(&scene, &camera_from_world, &k);
    let camera_from_cube = camera_from_world * world_from_cube;
    let cube_from_camera = camera_from_cube.inverse();
    let mut hits = 0;
    let mut worst = 0.0f64;
    for j in 0..480 {
        for i in 0..640 {
            // Slab intersection of the pixel ray with the cube in the cube frame.
            let o = cube_from_camera * Point3::origin();
            let d = cube_from_camera.rotation * ray(&k, i, j);
            let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
            for a in 0..3 {
                let (lo, hi) = ((-half - o[a]) / d[a], (half - o[a]) / d[a]);
                t0 = t0.max(lo.min(hi));
                t1 = t1.min(lo.max(hi));
            }
            let hit = t0 < t1;
            let idx = j * 640 + i;
            // Pixels whose ray passes within a hair of an edge may go either way.
            if hit && t1 - t0 > 1e-3 {
                assert_eq!(out.instance[idx], 1, "pixel ({i},{j}) should see the cube");
                // t is along a ray with z = 1 in the camera frame: t is the depth.
                worst = worst.max((f64::from(out.depth_m[idx]) - t0).abs());
                hits += 1;
            } else if !hit {
                assert_eq!(out.instance[idx], 0, "pixel ({i},{j}) should be empty");
                assert_eq!(out.depth_m[idx], 0.0);
                assert_eq!(out.colour.get_pixel(i as u32, j as u32).0, [1, 2, 3]);
            }
        }
    }
    assert!(hits > 20_000, "{hits}");
    assert!(worst < 2e-6, "depth error {worst} m");
}

fn rig_camera() -> Pose {
    look_at(
        &Point3::new(0.05, -0.5, 0.45),
        &Point3::new(0.0, 0.0, 0.05),
        &Vector3::z(),
    )
}

#[test]
fn object_coords_agree_with_backprojected_depth() {
    let k = sr300();
    let drill = load_object("drill_3").unwrap();
    let turntable_from_object = drill.resting_poses[0];
    let angle = 0.7;
    let scene = rig_scene(
        &RigGeometry::default(),
        &BoardLayout::default(),
        angle,
        Some((&drill, &turntable_from_object)),
    );
    let camera_from_world = rig_camera();
    let out = render(&scene, &camera_from_world, &k);
    let world_from_object = scene::world_from_turntable(angle) * turntable_from_object;
    let object_from_camera = (camera_from_world * world_from_object).inverse();
    let mut n = 0;
    let mut worst = 0.0f64;
    for j in 0..480 {
        for i in 0..640 {
            let idx = j * 640 + i;
            if out.instance[idx] != scene::OBJECT_INSTANCE_ID {
                continue;
            }
            assert_eq!(out.label[idx], scene::LABEL_OBJECT);
            let p = k.backproject(i as f64 + 0.5, j as f64 + 0.5, f64::from(out.depth_m[idx]));
            let q = object_from_camera * p;
            let c = out.object_coords[idx];
            let e = (q - Point3::new(f64::from(c[0]), f64::from(c[1]), f64::from(c[2]))).norm();
            worst = worst.max(e);
            n += 1;
        }
    }
    assert!(n > 2000, "object covers only {n} pixels");
    assert!(worst <= 1e-4, "object coordinates off by {worst} m");
    // The other parts of the rig are there too.
    for label in [
        scene::LABEL_TURNTABLE,
        scene::LABEL_TAG_BOARD,
        scene::LABEL_BACKDROP,
    ] {
        assert!(
            out.label.iter().filter(|&&l| l == label).count() > 1000,
            "label {label}"
        );
    }
}

/// A fine sphere (closed lathe) seen from outside: every row of its silhouette is one unbroken
/// run; seen from inside, no pixel shows the background.
#[test]
fn closed_meshes_have_no_cracks_from_outside_or_inside() {
    let k = sr300();
    let profile: Vec<(f32, f32)> = (0..=60)
        .map(|i| {
            let a = std::f32::consts::PI * (i as f32 / 60.0 - 0.5);
            (0.1 * a.cos().max(0.0), 0.1 * a.sin())
        })
        .collect();
    let sphere = Mesh::lathe(&profile, 90, Material::matte([0.6; 3]));
    assert!(sphere.triangle_count() > 10_000);
    let scene = scene_of(vec![instance(sphere, Pose::identity(), 1)]);
    let outside = look_at(
        &Point3::new(0.12, -0.25, 0.1),
        &Point3::origin(),
        &Vector3::z(),
    );
    let out = render(&scene, &outside, &k);
    let mut rows = 0;
    for j in 0..480 {
        let row = &out.instance[j * 640..(j + 1) * 640];
        let (Some(first), Some(last)) = (
            row.iter().position(|&i| i == 1),
            row.iter().rposition(|&i| i == 1),
        ) else {
            continue;
        };
        rows += 1;
        assert!(
            row[first..=last].iter().all(|&i| i == 1),
            "crack in row {j}"
        );
    }
    assert!(rows > 100);
    for eye in [Point3::new(0.0, 0.0, 0.0), Point3::new(0.03, -0.02, 0.05)] {
        let inside = look_at(&eye, &Point3::new(0.05, 0.08, -0.02), &Vector3::z());
        let out = render(&scene, &inside, &k);
        assert_eq!(
            out.covered_pixels(),
            640 * 480,
            "hole seen from inside at {eye}"
        );
    }
    // A box seen from inside (camera in the middle of a closed room).
    let room = scene_of(vec![instance(
        Mesh::cuboid([2.0, 3.0, 1.5], Material::matte([0.5; 3])),
        Pose::identity(),
        1,
    )]);
    let cam = look_at(
        &Point3::new(0.2, 0.1, 0.0),
        &Point3::new(1.0, 1.5, 0.7),
        &Vector3::z(),
    );
    assert_eq!(render(&room, &cam, &k).covered_pixels(), 640 * 480);
}

#[test]
fn triangles_crossing_the_near_plane_are_clipped_not_dropped() {
    let k = sr300();
    // A floor plane y = 0.05 (camera coordinates, below the camera) from 1 m behind the camera
    // to 3 m in front: every triangle of it crosses z = near.
    let mut floor = Mesh::new();
    floor.merge(
        &Mesh::cuboid([4.0, 0.001, 4.0], Material::matte([0.5; 3])),
        &Isometry3::translation(0.0, 0.05, 1.0),
    );
    let scene = scene_of(vec![instance(floor, Pose::identity(), 1)]);
    let out = render(&scene, &Pose::identity(), &k);
    let plane_y = 0.05 - 0.0005; // the upper face of the slab
    let mut n = 0;
    for j in 0..480 {
        for i in 0..640 {
            let idx = j * 640 + i;
            let d = ray(&k, i, j);
            if d.y <= 1e-3 {
                assert_eq!(out.instance[idx], 0, "above the horizon at ({i},{j})");
                continue;
            }
            let t = plane_y / d.y;
            if t > 2.9 || (t * d.x).abs() > 1.9 {
                continue; // beyond the far edge of the slab
            }
            assert_eq!(out.instance[idx], 1, "floor missing at ({i},{j})");
            assert!(out.depth_m[idx] >= NEAR_PLANE_M);
            assert!(
                (f64::from(out.depth_m[idx]) - t).abs() < 1e-5 * t.max(1.0),
                "({i},{j}) {} vs {t}",
                out.depth_m[idx]
            );
            n += 1;
        }
    }
    assert!(n > 50_000, "{n}");
    // The bottom row sees the floor 0.13 m in front of the camera.
    assert!((out.depth_m[479 * 640 + 320] - 0.1274).abs() < 1e-3);
}

#[test]
fn nearer_instance_wins_whatever_the_draw_order() {
    let k = sr300();
    let near = instance(
        Mesh::cuboid([0.2, 0.2, 0.01], Material::matte([0.9, 0.1, 0.1])),
        Isometry3::translation(0.05, 0.0, 0.8),
        7,
    );
    let far = instance(
        Mesh::cuboid([0.4, 0.4, 0.01], Material::matte([0.1, 0.1, 0.9])),
        Isometry3::translation(0.0, 0.0, 0.9),
        9,
    );
    let a = render(
        &scene_of(vec![near.clone(), far.clone()]),
        &Pose::identity(),
        &k,
    );
    let b = render(&scene_of(vec![far, near]), &Pose::identity(), &k);
    assert_eq!(a.instance, b.instance);
    assert_eq!(a.depth_m, b.depth_m);
    assert_eq!(a.instance[240 * 640 + 330], 7);
    assert_eq!(a.instance[240 * 640 + 200], 9); // only the far panel reaches there
    assert!((a.depth_m[240 * 640 + 330] - 0.795).abs() < 1e-5);
    assert_eq!(a.label[240 * 640 + 330], 7);
}

#[test]
fn textures_are_sampled_upright_and_exactly() {
    let k = sr300();
    let tex = image::open(data("tests/data/quadrants.png"))
        .unwrap()
        .to_rgb8();
    // Seen from −y: the face's u runs along +x (image right), v along +z. Camera looks along +y
    // with image up = +z.
    let quad = Mesh::cuboid_with_uv_rects(
        [0.2, 0.01, 0.2],
        Material::textured(Arc::new(tex)),
        [[0.0, 0.0, 1.0, 1.0]; 6],
    );
    let mut scene = scene_of(vec![instance(quad, Pose::identity(), 1)]);
    scene.ambient = 1.0;
    scene.light_intensity = 0.0;
    let cam = look_at(
        &Point3::new(0.0, -0.5, 0.0),
        &Point3::origin(),
        &Vector3::z(),
    );
    let out = render(&scene, &cam, &k);
    let at = |u: f64, v: f64| {
        // Face point (x, z) → pixel.
        let p = cam * Point3::new(u, -0.005, v);
        let (x, y) = k.project(&p).unwrap();
        out.colour.get_pixel(x as u32, y as u32).0
    };
    // Texel centres of the 4×4 image (2×2 blocks): top-left red, top-right green, bottom-left
    // blue, bottom-right white; bilinear filtering reproduces them exactly at block centres.
    assert_eq!(at(-0.05, 0.05), [200, 30, 30]);
    assert_eq!(at(0.05, 0.05), [30, 200, 30]);
    assert_eq!(at(-0.05, -0.05), [30, 30, 200]);
    assert_eq!(at(0.05, -0.05), [230, 230, 230]);
    // Between blocks the filter blends (neither neighbour's exact colour).
    let mid = at(0.0, 0.05);
    assert!(
        mid[0] > 30 && mid[0] < 200 && mid[1] > 30 && mid[1] < 200,
        "{mid:?}"
    );
    // Albedo luminance is linear: red texel (200, 30, 30) decodes to (0.578, 0.0123, 0.0123),
    // luma 0.1326 → 34 of 255.
    let p = cam * Point3::new(-0.05, -0.005, 0.05);
    let (x, y) = k.project(&p).unwrap();
    let luma = out.albedo_luma[y as usize * 640 + x as usize];
    assert!((33..=35).contains(&luma), "{luma}");
}

#[test]
fn every_procedural_object_renders_on_the_rig() {
    let k = Intrinsics::from_hfov(320, 240, 1.0);
    let assets = RigAssets::new(&RigGeometry::default(), &BoardLayout::default());
    let cam = rig_camera();
    for name in objects::procedural_names() {
        let obj = load_object(name).unwrap();
        for (p, pose) in obj.resting_poses.iter().enumerate() {
            let out = render(&assets.scene(0.3, Some((&obj, pose))), &cam, &k);
            let mask = out.instance_mask(scene::OBJECT_INSTANCE_ID);
            let n = mask.pixels().filter(|p| p.0[0] == 255).count();
            assert!(n > 300, "{name} pose {p}: {n} pixels");
            assert_eq!(n, out.label.iter().filter(|&&l| l == 1).count());
        }
    }
    // Shiny and dark parts are flagged.
    let drill = load_object("drill_4").unwrap();
    let out = render(
        &assets.scene(0.0, Some((&drill, &drill.resting_poses[1]))),
        &cam,
        &sr300(),
    );
    let object: Vec<usize> = (0..out.instance.len())
        .filter(|&i| out.instance[i] == 1)
        .collect();
    assert!(object.iter().any(|&i| out.shiny[i]), "no shiny chuck");
    assert!(object.iter().filter(|&&i| out.albedo_luma[i] < 15).count() > object.len() / 2);
}

#[test]
fn rendered_tags_read_back_through_their_corners() {
    let k = Intrinsics::from_hfov(1024, 1024, 0.75);
    let board = BoardLayout::default();
    let out = render(
        &rig_scene(&RigGeometry::default(), &board, 0.0, None),
        &look_at(
            &Point3::new(0.0, 0.0, 0.6),
            &Point3::origin(),
            &Vector3::y(),
        ),
        &k,
    );
    let cam = look_at(
        &Point3::new(0.0, 0.0, 0.6),
        &Point3::origin(),
        &Vector3::y(),
    );
    for tag in &board.tags {
        let c = board
            .corners_turntable(tag)
            .map(|p| Point3::new(p[0], p[1], p[2]));
        let px: Vec<(f64, f64)> = c.iter().map(|p| k.project(&(cam * p)).unwrap()).collect();
        // AprilTag reports corners counter-clockwise in the image (negative shoelace sum with
        // y down): the tag is seen unmirrored.
        let shoelace: f64 = (0..4)
            .map(|i| px[i].0 * px[(i + 1) % 4].1 - px[(i + 1) % 4].0 * px[i].1)
            .sum();
        assert!(shoelace < 0.0, "tag {} mirrored or misordered", tag.id);
        let mut cells = [[false; 10]; 10];
        for (y, row) in cells.iter_mut().enumerate() {
            for (x, v) in row.iter_mut().enumerate() {
                // Tag coordinates: black square = [-1, 1], cells of 0.25.
                let tx = (x as f64 + 0.5 - 5.0) / 4.0;
                let ty = (y as f64 + 0.5 - 5.0) / 4.0;
                let p =
                    c[0] + (c[1] - c[0]) * ((tx + 1.0) / 2.0) + (c[3] - c[0]) * ((1.0 - ty) / 2.0);
                let (u, w) = k.project(&(cam * p)).unwrap();
                *v = out.colour.get_pixel(u as u32, w as u32).0[0] > 128;
            }
        }
        assert_eq!(
            apriltag::read_code(&cells),
            apriltag::TAG36H11_CODES[tag.id as usize]
        );
        assert_eq!(cells[0], [true; 10]);
    }
}

#[test]
fn obj_files_load_with_materials_and_textures() {
    let obj = load_object(data("tests/data/crate.obj").to_str().unwrap()).unwrap();
    assert_eq!(obj.name, "crate");
    assert_eq!(obj.symmetry, Symmetry::none());
    assert!(obj.warnings.is_empty(), "{:?}", obj.warnings);
    assert!(obj
        .source
        .as_ref()
        .is_some_and(|p| p.ends_with("crate.obj")));
    assert!((obj.size_m[0] - 0.15).abs() < 1e-6 && (obj.size_m[1] - 0.075).abs() < 1e-6);
    assert_eq!(obj.mesh.triangle_count(), 12);
    assert!(obj.mesh.materials.iter().any(|m| m.texture.is_some()));
    assert!(obj.mesh.materials.iter().any(|m| m.shiny));
    assert!(obj.resting_poses.len() >= 2);
    let file = load_object(data("tests/data/crate.toml").to_str().unwrap()).unwrap();
    assert!((file.size_m[0] - 0.3).abs() < 1e-6);
    // The older `kind = "discrete"` form still reads.
    assert_eq!(file.symmetry, Symmetry::cyclic([0.0, 0.0, 1.0], 2).unwrap());
    assert_eq!(file.name, "crate");
    // It renders, texture and all.
    let out = render(
        &scene_of(vec![instance(
            (*obj.mesh).clone(),
            Isometry3::translation(0.0, 0.0, 0.5),
            1,
        )]),
        &Pose::identity(),
        &sr300(),
    );
    assert!(out.covered_pixels() > 5000);
}

#[test]
fn bad_object_files_are_errors_naming_file_and_fault() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let quad = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\n";
    let p = write("index.obj", &format!("{quad}f 1 2 99\n"));
    let e = load_object(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(e.contains("index.obj"), "{e}");
    let p = write("empty.obj", quad);
    let e = load_object(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(e.contains("empty.obj") && e.contains("empty mesh"), "{e}");
    let p = write("nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n");
    let e = load_object(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(e.contains("nan.obj") && e.contains("non-finite"), "{e}");
    let p = write(
        "point.obj",
        "v 0.5 0.5 0.5\nv 0.5 0.5 0.5\nv 0.5 0.5 0.5\nf 1 2 3\n",
    );
    let e = load_object(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(e.contains("point.obj") && e.contains("zero extent"), "{e}");
    // Also through an object file: the error names the mesh.
    let p = write(
        "point.toml",
        "name = \"speck\"\nsize_m = [0.1, 0.1, 0.1]\nmesh = \"point.obj\"\n",
    );
    let e = load_object(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(e.contains("point.obj") && e.contains("zero extent"), "{e}");
    let e = load_object(dir.path().join("absent.obj").to_str().unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("absent.obj"), "{e}");
    let p = write("bad.toml", "name = \"x\"\nsize_m = [0.1, 0.1]\n");
    let e = load_object(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("size_m"), "{e}");
    let p = write(
        "nomesh.toml",
        "name = \"teapot\"\nsize_m = [0.1, 0.1, 0.1]\n",
    );
    let e = load_object(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(e.contains("nomesh.toml") && e.contains("mesh"), "{e}");
    let p = write("sym.toml", "name = \"dumbbell\"\nsize_m = [0.1, 0.1, 0.2]\nsymmetry = { kind = \"discrete\", axis = [0, 0, 0], order = 3 }\n");
    let e = load_object(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(e.contains("sym.toml") && e.contains("symmetry.axis"), "{e}");
    let p = write("flip.toml", "name = \"dumbbell\"\nsize_m = [0.1, 0.1, 0.2]\nsymmetry = { continuous_axis = [0, 0, 1], discrete = [{ axis = [1, 0, 0], order = 2 }, { axis = [0, 1, 0], order = 1 }] }\n");
    let e = load_object(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(
        e.contains("flip.toml") && e.contains("symmetry.discrete[1].order"),
        "{e}"
    );
}

/// A quad (two triangles, facing −z: towards a camera at the origin) with UVs, using material
/// `a`, after `header`.
fn red_quad_obj(header: &str) -> String {
    format!(
        "{header}v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
         usemtl a\nf 1/1 3/3 2/2\nf 1/1 4/4 3/3\n"
    )
}

/// Renders `obj` facing the camera, returns the mean colour of the covered pixels.
fn mean_covered_colour(obj: &objects::SimObject) -> [f64; 3] {
    let out = render(
        &scene_of(vec![instance(
            (*obj.mesh).clone(),
            Isometry3::translation(0.0, 0.0, 0.4),
            1,
        )]),
        &Pose::identity(),
        &sr300(),
    );
    assert!(out.covered_pixels() > 1000, "{}", out.covered_pixels());
    let (mut sum, mut n) = ([0.0; 3], 0.0);
    for (p, &i) in out.colour.pixels().zip(&out.instance) {
        if i != 0 {
            for (total, &v) in sum.iter_mut().zip(&p.0) {
                *total += f64::from(v);
            }
            n += 1.0;
        }
    }
    sum.map(|s| s / n)
}

#[test]
fn missing_materials_and_textures_are_warnings_and_the_mesh_renders() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    // The material library is there, its texture is not: the material's red colour is used.
    write(
        "m.mtl",
        "newmtl a\nKd 0.9 0.05 0.05\nmap_Kd missing_texture.png\n",
    );
    let p = write("tex.obj", &red_quad_obj("mtllib m.mtl\n"));
    let obj = load_object(p.to_str().unwrap()).expect("a missing texture is no error");
    assert_eq!(obj.name, "tex");
    assert_eq!(obj.warnings.len(), 1, "{:?}", obj.warnings);
    let w = &obj.warnings[0];
    assert!(
        w.contains("tex.obj") && w.contains("missing_texture.png") && w.contains("`a`"),
        "{w}"
    );
    assert!(obj.mesh.materials.iter().all(|m| m.texture.is_none()));
    let [r, g, b] = mean_covered_colour(&obj);
    assert!(r > 2.0 * g && r > 2.0 * b && r > 40.0, "{r} {g} {b}");

    // No material library at all: a default grey, and the warning names the library.
    let p = write("nolib.obj", &red_quad_obj("mtllib absent.mtl\n"));
    let obj = load_object(p.to_str().unwrap()).expect("a missing mtllib is no error");
    assert_eq!(obj.warnings.len(), 1, "{:?}", obj.warnings);
    let w = &obj.warnings[0];
    assert!(w.contains("nolib.obj") && w.contains("absent.mtl"), "{w}");
    let [r, g, b] = mean_covered_colour(&obj);
    assert!(
        (r - g).abs() < 0.1 * r && (r - b).abs() < 0.1 * r && r > 20.0,
        "{r} {g} {b}"
    );

    // Through an object file the warnings come along.
    let p = write(
        "nolib.toml",
        "name = \"plate\"\nsize_m = [0.1, 0.1, 0.01]\nmesh = \"nolib.obj\"\n",
    );
    let obj = load_object(p.to_str().unwrap()).unwrap();
    assert_eq!(obj.name, "plate");
    assert!(obj.warnings.iter().any(|w| w.contains("absent.mtl")));
    assert!(obj
        .source
        .as_ref()
        .is_some_and(|s| s.ends_with("nolib.toml")));
}

#[test]
fn shipped_data_files_are_valid() {
    let board = BoardLayout::load(&data("../hal/data/board.json")).unwrap();
    let default = BoardLayout::default();
    assert_eq!(board.tags.len(), default.tags.len());
    for (a, b) in board.tags.iter().zip(&default.tags) {
        assert_eq!(a.id, b.id);
        assert!((a.size_m - b.size_m).abs() < 1e-12);
        assert!((a.rotation_rad - b.rotation_rad).abs() < 1e-12);
        assert!((a.centre_m[0] - b.centre_m[0]).abs() < 1e-12);
        assert!((a.centre_m[1] - b.centre_m[1]).abs() < 1e-12);
    }
    let dir = data("data/objects");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let obj = load_object(path.to_str().unwrap()).unwrap();
        let procedural = load_object(&obj.name).unwrap();
        assert_eq!(
            obj.symmetry,
            procedural.symmetry,
            "{} symmetry disagrees with the procedural object",
            path.display()
        );
        for a in 0..3 {
            assert!(
                (obj.size_m[a] - procedural.size_m[a]).abs() < 1e-3,
                "{} size_m disagrees with the procedural object",
                path.display()
            );
        }
        n += 1;
    }
    assert_eq!(n, objects::procedural_names().len());
}

#[test]
fn bad_board_files_name_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let mut board = BoardLayout::default();
    board.tags[2].id = board.tags[0].id;
    let p = dir.path().join("board.json");
    std::fs::write(&p, serde_json::to_string(&board).unwrap()).unwrap();
    let e = BoardLayout::load(&p).unwrap_err().to_string();
    assert!(
        e.contains("board.json") && e.contains("board.tags[2].id"),
        "{e}"
    );
    std::fs::write(&p, "{\"family\": \"tag36h11\"}").unwrap();
    assert!(BoardLayout::load(&p)
        .unwrap_err()
        .to_string()
        .contains("board.json"));
}

fn bin_objects() -> Vec<objects::SimObject> {
    ["epsom_salts", "paper_roll", "drill_1", "brush", "dumbbell"]
        .iter()
        .map(|n| load_object(n).unwrap())
        .collect()
}

fn bin_camera() -> Pose {
    look_at(
        &Point3::new(0.0, -0.15, 0.95),
        &Point3::new(0.0, 0.0, 0.0),
        &Vector3::y(),
    )
}

#[test]
fn bin_scenes_are_deterministic_in_the_seed() {
    let objs = bin_objects();
    let k = Intrinsics::from_hfov(320, 240, 1.0);
    let render_bin = |seed| {
        let bin = bin_scene(&objs, 8, seed);
        (render(&bin.scene, &bin_camera(), &k), bin.placements)
    };
    let (a, pa) = render_bin(7);
    let (b, pb) = render_bin(7);
    let (c, pc) = render_bin(8);
    assert_eq!(a.colour.as_raw(), b.colour.as_raw());
    assert_eq!(a.depth_m, b.depth_m);
    assert_eq!(pa.len(), 8);
    assert_eq!(
        pa.iter().map(|p| p.1.to_homogeneous()).collect::<Vec<_>>(),
        pb.iter().map(|p| p.1.to_homogeneous()).collect::<Vec<_>>()
    );
    assert_ne!(a.colour.as_raw(), c.colour.as_raw());
    assert_ne!(pa[0].1.to_homogeneous(), pc[0].1.to_homogeneous());
    check_bin(&a, &pa, &objs);
}

fn check_bin(out: &RenderOutput, placements: &[(usize, Pose)], objs: &[objects::SimObject]) {
    // Labels follow 10 + object index; everything sits inside the tote.
    for (k, (oi, pose)) in placements.iter().enumerate() {
        let id = (k + 1) as u16;
        for (idx, &i) in out.instance.iter().enumerate() {
            if i == id {
                assert_eq!(out.label[idx], 10 + *oi as u8);
            }
        }
        for v in &objs[*oi].mesh.positions {
            let p = pose * Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2]));
            assert!(p.z >= -1e-6, "below the tote floor");
            assert!(p.x.abs() <= scene::TOTE_INNER_M[0] / 2.0 + 1e-6);
            assert!(p.y.abs() <= scene::TOTE_INNER_M[1] / 2.0 + 1e-6);
        }
    }
    assert!(out.label.contains(&scene::LABEL_BACKDROP), "tote visible");
    // Crowded: some objects got stacked on others (their lowest point is off the floor).
    let stacked = placements.iter().filter(|(oi, pose)| {
        let lowest = objs[*oi]
            .mesh
            .positions
            .iter()
            .map(|v| (pose * Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2]))).z)
            .fold(f64::INFINITY, f64::min);
        lowest > 0.01
    });
    assert!(stacked.count() >= 1, "nothing stacked");
}

#[test]
fn render_into_reused_buffers_matches_a_fresh_render() {
    let drill = load_object("drill_5").unwrap();
    let assets = RigAssets::new(&RigGeometry::default(), &BoardLayout::default());
    let with_object = assets.scene(0.2, Some((&drill, &drill.resting_poses[0])));
    let empty = assets.scene(1.0, None);
    let cam = rig_camera();
    let small = Intrinsics::from_hfov(200, 150, 0.9);
    let mut out = RenderOutput::empty();
    // Previous frames of other content and size leave nothing behind.
    kreisel_sim::raster::render_into(&with_object, &cam, &sr300(), &mut out);
    kreisel_sim::raster::render_into(&empty, &cam, &small, &mut out);
    let fresh = render(&empty, &cam, &small);
    assert_eq!((out.width, out.height), (200, 150));
    assert_eq!(out.colour.as_raw(), fresh.colour.as_raw());
    assert_eq!(out.depth_m, fresh.depth_m);
    assert_eq!(out.instance, fresh.instance);
    assert_eq!(out.label, fresh.label);
    assert_eq!(out.object_coords, fresh.object_coords);
    assert_eq!(out.shiny, fresh.shiny);
    assert_eq!(out.albedo_luma, fresh.albedo_luma);
    assert_eq!(out.normal_dot_view, fresh.normal_dot_view);
    assert!(fresh
        .instance
        .iter()
        .all(|&i| i != scene::OBJECT_INSTANCE_ID));
}
