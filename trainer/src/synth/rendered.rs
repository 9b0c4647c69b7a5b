//! Views of an object rendered from its own object model, for the pose samples.
//!
//! Why: the turntable shows an object from the few directions of its stops (two or three
//! placements, stops 30° apart), and the pose net is asked about every direction in between —
//! and, in a bin, about orientations no placement showed. A small net does not interpolate the
//! rotation across 30° of view (issue 11's measurements: 2–3° on the training views, 20–45° on
//! the validation views between them). The object model's fused cloud holds the surface seen
//! from every stop; rendered as surfels ([`super::surfels`]) from directions spread evenly over
//! the whole sphere it gives views between and beyond the stops, with exact poses.
//!
//! How: `count` viewing directions on a Fibonacci sphere (even coverage, no clusters), the whole
//! set turned by a rotation drawn from `(seed, class)` so that classes and seeds differ; each view
//! looks at the centre of the cloud's box from the model's reference distance (the captures'
//! median) along its direction, turned about the optical axis by a random roll (the pose samples
//! add their own in-plane turns). The render is unlit (ambient 1, no point light): a surfel's
//! colour is its points' captured colour, which already holds the rig's light, so the rendered
//! view looks like a capture. The cut-out is the render's exact mask with the margin of the
//! captured cut-outs ([`super::source::CUTOUT_MARGIN_PX`]).
//!
//! The rendered views are training views only: the validation split stays the captured views
//! it was, so its figures still measure directions the net never saw an image of. (Their
//! surface is in the cloud: the object model fuses every captured view. What the robot sees in
//! a bin, measured by `kreisel eval` on scenes rendered from the simulator's meshes, is the
//! test that shares nothing with the model.)

use super::source::{rotated_extent, View, CUTOUT_MARGIN_PX};
use super::surfels::surfel_mesh;
use super::{sample_rng, Split, Stream};
use crate::align::PointCloud;
use crate::error::{Result, TrainError};
use crate::object_model::ViewRecord;
use image::{Rgba, RgbaImage};
use kreisel_hal::geometry::{Intrinsics, Pose, PoseRecord};
use kreisel_sim::mesh::{Instance, Mesh, Scene};
use kreisel_sim::raster::render;
use nalgebra::{Translation3, Unit, UnitQuaternion, Vector3};
use rand::Rng;
use std::f64::consts::{PI, TAU};
use std::sync::Arc;

/// `seq_` number given to rendered views in their [`ViewRecord`] (no capture sequence has it).
pub const RENDERED_SEQUENCE: u32 = 999;

/// Name of rendered view `index`.
pub fn rendered_view_name(index: u32) -> String {
    format!("render_{index:04}")
}

/// Direction `i` of `n` on the Fibonacci sphere (unit vectors, evenly spread).
pub fn fibonacci_direction(i: u32, n: u32) -> Vector3<f64> {
    let golden = PI * (3.0 - 5f64.sqrt());
    let z = 1.0 - 2.0 * (i as f64 + 0.5) / n.max(1) as f64;
    let r = (1.0 - z * z).max(0.0).sqrt();
    let phi = golden * i as f64;
    Vector3::new(r * phi.cos(), r * phi.sin(), z)
}

/// The rotation taking `from` (unit) onto `to` (unit), also for opposite vectors.
fn rotation_onto(from: &Vector3<f64>, to: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(from, to).unwrap_or_else(|| {
        // Opposite: half a turn about any axis across `from`.
        let helper = if from.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(from.cross(&helper)), PI)
    })
}

/// A rotation drawn uniformly (Shoemake's method).
fn uniform_rotation(rng: &mut impl Rng) -> UnitQuaternion<f64> {
    let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        a * (TAU * u2).sin(),
        a * (TAU * u2).cos(),
        b * (TAU * u3).sin(),
        b * (TAU * u3).cos(),
    ))
}

/// The camera poses of the `count` rendered views of class `class_id`: the camera at
/// `distance_m` from `centre` (object frame), looking at it.
pub fn rendered_poses(
    seed: u64,
    class_id: u8,
    count: u32,
    centre: [f64; 3],
    distance_m: f64,
) -> Vec<Pose> {
    let mut rng = sample_rng(seed, Stream::Rendered, class_id as u64);
    let turn = uniform_rotation(&mut rng);
    let back = -Vector3::z();
    (0..count)
        .map(|i| {
            // `v`: from the object towards the camera, object frame; the camera sees the
            // object along +z, so `v` must map onto −z.
            let v = turn * fibonacci_direction(i, count);
            let roll =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rng.random_range(0.0..TAU));
            let rotation = roll * rotation_onto(&v, &back);
            let c = Vector3::from(centre);
            let t = Vector3::new(0.0, 0.0, distance_m) - rotation * c;
            Pose::from_parts(Translation3::from(t), rotation)
        })
        .collect()
}

/// The `count` rendered views of an object model: its `cloud` as surfels, seen from
/// [`rendered_poses`] through `intrinsics` (see the module documentation). Views in which the
/// object leaves the image or covers nothing are left out, so fewer than `count` may return.
pub fn rendered_views(
    cloud: &PointCloud,
    what: &str,
    intrinsics: &Intrinsics,
    seed: u64,
    class_id: u8,
    count: u32,
    distance_m: f64,
) -> Result<Vec<View>> {
    if count == 0 {
        return Ok(Vec::new());
    }
    if !(distance_m.is_finite() && distance_m > 0.0) {
        return Err(TrainError::invalid(
            what,
            format!("reference distance {distance_m} m: cannot render views from it"),
        ));
    }
    let mesh = Arc::new(surfel_mesh(cloud, what)?);
    let (lo, hi) = crate::object_model::cloud_bounds(cloud);
    let centre: [f64; 3] = std::array::from_fn(|k| (lo[k] + hi[k]) / 2.0);
    let poses = rendered_poses(seed, class_id, count, centre, distance_m);
    Ok(poses
        .into_iter()
        .enumerate()
        .filter_map(|(i, pose)| render_view(&mesh, pose, intrinsics, i as u32))
        .collect())
}

/// The unlit render of `mesh` (an object model's surfels, [`surfel_mesh`]) seen from
/// `camera_from_object` as the cut-out of rendered view `index`; `None` when the object covers
/// nothing or reaches the image's border.
pub fn render_view(
    mesh: &Arc<Mesh>,
    camera_from_object: Pose,
    intrinsics: &Intrinsics,
    index: u32,
) -> Option<View> {
    let scene = Scene {
        instances: vec![Instance {
            mesh: Arc::clone(mesh),
            world_from_object: camera_from_object,
            instance_id: 1,
            label: 1,
        }],
        light_position_world: [0.0; 3],
        light_intensity: 0.0,
        ambient: 1.0,
        background: [0; 3],
    };
    let out = render(&scene, &Pose::identity(), intrinsics);
    cut_out(&out, index, camera_from_object, intrinsics)
}

/// The render's object as a [`View`] cut-out; `None` when it covers nothing or touches the
/// image's border (part of it outside).
fn cut_out(
    out: &kreisel_sim::raster::RenderOutput,
    index: u32,
    camera_from_object: Pose,
    intrinsics: &Intrinsics,
) -> Option<View> {
    let (w, h) = (out.width, out.height);
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0u32, 0u32);
    for y in 0..h {
        for x in 0..w {
            if out.instance[(y * w + x) as usize] != 0 {
                (x0, y0) = (x0.min(x), y0.min(y));
                (x1, y1) = (x1.max(x + 1), y1.max(y + 1));
            }
        }
    }
    if x0 >= x1 || x0 == 0 || y0 == 0 || x1 >= w || y1 >= h {
        return None;
    }
    let box_px = [x0, y0, x1 - x0, y1 - y0];
    let (cx0, cy0) = (
        x0.saturating_sub(CUTOUT_MARGIN_PX),
        y0.saturating_sub(CUTOUT_MARGIN_PX),
    );
    let (cx1, cy1) = (
        (x1 + CUTOUT_MARGIN_PX).min(w),
        (y1 + CUTOUT_MARGIN_PX).min(h),
    );
    let mut rgba = RgbaImage::new(cx1 - cx0, cy1 - cy0);
    let mut pixels = Vec::new();
    for y in cy0..cy1 {
        for x in cx0..cx1 {
            let k = (y * w + x) as usize;
            if out.instance[k] == 0 {
                continue;
            }
            let c = out.colour.get_pixel(x, y).0;
            rgba.put_pixel(x - cx0, y - cy0, Rgba([c[0], c[1], c[2], 255]));
            pixels.push([(x - cx0) as f64 + 0.5, (y - cy0) as f64 + 0.5]);
        }
    }
    let record = ViewRecord {
        sequence: RENDERED_SEQUENCE,
        stop: index,
        turntable_angle_deg: 0.0,
        rgbd_from_object: PoseRecord::from(&camera_from_object),
        still_from_object: None,
        rgbd_box_px: box_px,
        still_box_px: [0; 4],
        depth_scale_m: None,
    };
    Some(View {
        name: rendered_view_name(index),
        record,
        split: Split::Train,
        offset_px: [cx0 as i32, cy0 as i32],
        mask_px: pixels.len() as u32,
        rotated_extent_px: rotated_extent(&pixels, intrinsics),
        rgba,
        depth_m: None,
        camera_from_object,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn fibonacci_directions_are_unit_and_spread_over_the_sphere() {
        let n = 64;
        let dirs: Vec<Vector3<f64>> = (0..n).map(|i| fibonacci_direction(i, n)).collect();
        for d in &dirs {
            assert!((d.norm() - 1.0).abs() < 1e-12);
        }
        // Every direction has a neighbour within ~ 2·sqrt(4π/n) and none closer than half that.
        let spacing = (4.0 * PI / n as f64).sqrt();
        for (i, a) in dirs.iter().enumerate() {
            let nearest = dirs
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, b)| a.angle(b))
                .fold(f64::MAX, f64::min);
            assert!(
                nearest < 1.5 * spacing && nearest > 0.5 * spacing,
                "{i}: {nearest}"
            );
        }
        let mean: Vector3<f64> = dirs.iter().sum::<Vector3<f64>>() / n as f64;
        assert!(mean.norm() < 0.05, "balanced: {mean:?}");
    }

    #[test]
    fn rendered_poses_look_at_the_centre_from_the_distance() {
        let centre = [0.01, -0.02, 0.05];
        let poses = rendered_poses(3, 2, 20, centre, 0.6);
        assert_eq!(poses.len(), 20);
        for p in &poses {
            let c = p * Point3::from(centre);
            assert!(c.x.abs() < 1e-12 && c.y.abs() < 1e-12 && (c.z - 0.6).abs() < 1e-12);
        }
        // Seeded: the same seed and class give the same poses, another class others.
        assert_eq!(poses, rendered_poses(3, 2, 20, centre, 0.6));
        assert_ne!(poses, rendered_poses(3, 3, 20, centre, 0.6));
        // The directions the camera sits in (object frame) cover the sphere.
        let dirs: Vec<Vector3<f64>> = poses
            .iter()
            .map(|p| p.rotation.inverse() * -Vector3::z())
            .collect();
        for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
            for sign in [1.0, -1.0] {
                assert!(dirs.iter().any(|d| d.dot(&(axis * sign)) > 0.7));
            }
        }
    }

    /// A box's surface, 4 mm apart, each face in its own colour.
    fn box_cloud(size: [f64; 3]) -> PointCloud {
        let mut c = PointCloud {
            points_m: Vec::new(),
            normals: Vec::new(),
            colours_rgb: Vec::new(),
        };
        let step = 0.004;
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                let (nu, nv) = ((size[u] / step) as i32, (size[v] / step) as i32);
                for a in 0..=nu {
                    for b in 0..=nv {
                        let mut p = [0.0; 3];
                        p[axis] = sign * size[axis] / 2.0;
                        p[u] = -size[u] / 2.0 + a as f64 * step;
                        p[v] = -size[v] / 2.0 + b as f64 * step;
                        let mut n = Vector3::zeros();
                        n[axis] = sign;
                        c.points_m.push(Point3::from(p));
                        c.normals.push(n);
                        let shade = if sign > 0.0 { 220 } else { 90 };
                        let mut col = [40u8; 3];
                        col[axis] = shade;
                        c.colours_rgb.push(col);
                    }
                }
            }
        }
        c
    }

    #[test]
    fn rendered_views_show_the_cloud_in_its_colours_where_the_pose_projects_it() {
        let cloud = box_cloud([0.08, 0.05, 0.03]);
        // f = 300 px.
        let k = Intrinsics::from_hfov(320, 240, 2.0 * (160.0f64 / 300.0).atan());
        let views = rendered_views(&cloud, "box", &k, 1, 1, 12, 0.5).unwrap();
        assert_eq!(
            views.len(),
            12,
            "a small box at 0.5 m stays inside the image"
        );
        for v in &views {
            assert_eq!(v.split, Split::Train);
            // The box's centre projects to the principal point: the cut-out's mask surrounds it.
            let (ox, oy) = (v.offset_px[0] as f64, v.offset_px[1] as f64);
            let (cw, ch) = (v.rgba.width() as f64, v.rgba.height() as f64);
            assert!(ox < 160.0 && ox + cw > 160.0 && oy < 120.0 && oy + ch > 120.0);
            assert_eq!(v.alpha((160.0 - ox) as u32, (120.0 - oy) as u32), 255);
            // Unlit: the colours are the faces' own (each has one channel at 220 or 90, the
            // others at 40), but along the edges, where a surfel's colour is the mean over
            // points of two faces.
            let face_coloured = |p: &Rgba<u8>| {
                let mut c = [p[0], p[1], p[2]];
                c.sort_unstable();
                c[0].abs_diff(40) <= 2
                    && c[1].abs_diff(40) <= 2
                    && (c[2].abs_diff(220) <= 2 || c[2].abs_diff(90) <= 2)
            };
            let on = v.rgba.pixels().filter(|p| p[3] == 255);
            let plain = on.clone().filter(|p| face_coloured(p)).count();
            assert!(
                plain as f64 > 0.5 * on.clone().count() as f64,
                "{plain} of {}",
                v.mask_px
            );
            // Nothing darker or brighter than the faces (no light, no background inside).
            for p in on {
                assert!(p.0[..3].iter().all(|&c| (38..=222).contains(&c)), "{p:?}");
            }
            // Its size: the box's extent at 0.5 m is at most its diagonal × f / z.
            let diagonal = (0.08f64.powi(2) + 0.05f64.powi(2) + 0.03f64.powi(2)).sqrt();
            assert!(v.rotated_extent_px <= diagonal * k.fx / 0.45 + 4.0);
            assert!(v.mask_px > 200);
        }
        // A box larger than the image at this distance gives no views.
        let huge = box_cloud([0.8, 0.8, 0.8]);
        assert!(rendered_views(&huge, "huge", &k, 1, 1, 4, 0.5)
            .unwrap()
            .is_empty());
        assert!(rendered_views(&cloud, "box", &k, 1, 1, 4, f64::NAN).is_err());
    }
}
