//! Rendering speed of the simulator's rasteriser, one core: prints wall-clock ms/frame (median
//! and minimum of 40 frames after 3 warm-up frames) for the rig scene (640×480), the rig with
//! 20k triangles (640×480) and a bin scene, through `render` (fresh buffers) and `render_into`
//! (buffers reused).
//!
//! Run: `cargo bench -p kreisel-hal --bench render`.

use kreisel_hal::board::BoardLayout;
use kreisel_hal::geometry::{look_at, Intrinsics, Pose};
use kreisel_sim::mesh::{Instance, Material, Mesh, Scene};
use kreisel_sim::objects::load_object;
use kreisel_sim::raster::{render, render_into, RenderOutput};
use kreisel_sim::scene::{bin_scene, RigAssets, RigGeometry};
use nalgebra::{Isometry3, Point3, Vector3};
use std::sync::Arc;
use std::time::Instant;

fn time(label: &str, scene: &Scene, camera_from_world: &Pose, k: &Intrinsics, frames: usize) {
    let triangles: usize = scene
        .instances
        .iter()
        .map(|i| i.mesh.triangle_count())
        .sum();
    for _ in 0..3 {
        std::hint::black_box(render(scene, camera_from_world, k));
    }
    let mut ms = Vec::with_capacity(frames);
    let mut covered = 0;
    for _ in 0..frames {
        let t = Instant::now();
        let out = render(scene, camera_from_world, k);
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        covered = out.covered_pixels();
        std::hint::black_box(out);
    }
    ms.sort_by(f64::total_cmp);
    // The same with buffers reused across frames (render_into).
    let mut reuse = RenderOutput::empty();
    let mut reuse_ms = Vec::with_capacity(frames);
    for _ in 0..frames {
        let t = Instant::now();
        render_into(scene, camera_from_world, k, &mut reuse);
        reuse_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    reuse_ms.sort_by(f64::total_cmp);
    println!(
        "{label:<34} {}x{} {triangles:>6} triangles, {:>5.1}% covered: median {:.2} ms/frame wall \
         (min {:.2}); render_into (buffers reused): median {:.2} (min {:.2})",
        k.width,
        k.height,
        100.0 * covered as f64 / (k.width * k.height) as f64,
        ms[ms.len() / 2],
        ms[0],
        reuse_ms[reuse_ms.len() / 2],
        reuse_ms[0]
    );
}

fn main() {
    let k = Intrinsics {
        width: 640,
        height: 480,
        fx: 615.0,
        fy: 615.0,
        cx: 320.5,
        cy: 240.5,
        distortion: Default::default(),
    };
    let frames = 40;
    let assets = RigAssets::new(&RigGeometry::default(), &BoardLayout::default());
    let rig_camera = look_at(
        &Point3::new(0.05, -0.5, 0.45),
        &Point3::new(0.0, 0.0, 0.05),
        &Vector3::z(),
    );
    let drill = load_object("drill_1").unwrap_or_else(|e| panic!("{e}"));
    let rig = assets.scene(0.4, Some((&drill, &drill.resting_poses[0])));
    time("rig scene + drill_1", &rig, &rig_camera, &k, frames);

    // 20k triangles: the rig plus a finely tessellated bottle-like solid on the turntable.
    let profile: Vec<(f32, f32)> = (0..=50)
        .map(|i| {
            let t = i as f32 / 50.0;
            let r = if i == 0 || i == 50 {
                0.0
            } else {
                0.05 + 0.02 * (t * 9.0).sin()
            };
            (r, 0.22 * t)
        })
        .collect();
    let mut scene = rig.clone();
    let rig_triangles: usize = scene
        .instances
        .iter()
        .map(|i| i.mesh.triangle_count())
        .sum();
    let segments = ((20_000 - rig_triangles) as f32 / (2.0 * 49.0 + 2.0)).ceil() as u32;
    let bottle = Mesh::lathe(&profile, segments, Material::matte([0.6, 0.4, 0.2]));
    scene.instances.push(Instance {
        mesh: Arc::new(bottle),
        world_from_object: Isometry3::translation(0.08, 0.05, 0.0),
        instance_id: 2,
        label: 1,
    });
    time(
        "rig + drill + 20k-triangle solid",
        &scene,
        &rig_camera,
        &k,
        frames,
    );

    let objects: Vec<_> = [
        "epsom_salts",
        "paper_roll",
        "drill_1",
        "drill_4",
        "brush",
        "dumbbell",
        "spray_bottle",
    ]
    .iter()
    .map(|n| load_object(n).unwrap_or_else(|e| panic!("{e}")))
    .collect();
    let bin = bin_scene(&objects, 12, 1);
    let bin_camera = look_at(
        &Point3::new(0.0, -0.15, 0.95),
        &Point3::origin(),
        &Vector3::y(),
    );
    time(
        "bin scene (12 objects)",
        &bin.scene,
        &bin_camera,
        &k,
        frames,
    );
}
