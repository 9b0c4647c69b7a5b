//! The simulator's z-buffered rasteriser: colour plus exact per-pixel ground truth.
//!
//! Why our own rasteriser rather than a general one (euc, a GPU API): every test and accuracy
//! figure of the project is measured against what this module writes, so besides the colour
//! image it must deliver, for each pixel, the exact depth along the optical axis, the instance
//! and label that own it, the hit point in that instance's object frame, and the surface facts
//! the depth-sensor model needs (shininess, albedo, viewing angle). General rasterisers
//! interpolate user varyings in screen space at their own precision, give no control over the
//! fill rule and shade every fragment; here the visibility pass is exact integer arithmetic and
//! the ground truth comes from an exact ray–triangle solve, on one core, deterministically.
//!
//! How it works:
//! - Vertices go to camera coordinates (`f32`; the pose is composed in `f64`).
//! - **Clipping**: triangles are culled against the view frustum, clipped against the near
//!   plane [`NEAR_PLANE_M`] (crossing triangles are cut, not dropped) and against a guard band
//!   of [`GUARD_BAND_PX`] around the image (keeps the fixed-point coordinates bounded).
//!   Intersection points are always computed from the inside vertex towards the outside one,
//!   so two triangles sharing an edge cut it at bit-identical points.
//! - **Pass 1 (visibility)**: vertices snap to 1/256 pixel; integer edge functions with the
//!   top-left fill rule decide coverage at pixel centres `(i + 0.5, j + 0.5)`, so a pixel on an
//!   edge shared by two triangles belongs to exactly one of them (no cracks, no double pixels).
//!   1/z, which is affine in screen space, is interpolated for the depth test (nearer wins; on a
//!   tie the first drawn stays). Both faces of every triangle are drawn, so open meshes and
//!   views from inside closed ones work; only for meshes marked [`super::mesh::Mesh::closed`]
//!   and wholly in front of the near plane are back faces skipped (provably hidden, see
//!   `raster_triangle_with`). The pass stores 1/z and the triangle id per pixel.
//! - **Pass 2 (deferred shading)**: each covered pixel is shaded once. Its barycentrics are
//!   recovered by intersecting the pixel's ray with the triangle's plane in camera space —
//!   perspective-correct by construction (the ratio of two functions linear in the ray
//!   direction, set up once per triangle) — and from them the camera-space point, depth, object
//!   coordinates, normal and texture coordinates follow. This replaces storing barycentrics in
//!   pass 1: fewer bytes written per overdrawn fragment, and exact for clipped triangles, which
//!   keep the id of the original triangle.
//! - **Shading**: albedo = material colour × texture (bilinear, wrapping, sRGB texels decoded
//!   to linear); radiance = albedo × (ambient + intensity · max(0, n·l) / d²) from the point
//!   light (the LED panel), with a Blinn–Phong highlight on shiny materials; no shadows;
//!   encoded to sRGB `u8`. Normals are interpolated vertex normals, turned to face the camera.
//! - The image is the ideal pinhole image of `intrinsics` (lens distortion is not applied
//!   here; the sensor models resample if they want it).

use super::mesh::{Material, Scene};
use image::RgbImage;
use kreisel_hal::geometry::{Intrinsics, Pose};
use nalgebra::{Matrix3, Point3};

/// Near clipping plane in metres along the optical axis.
pub const NEAR_PLANE_M: f32 = 0.01;
/// Guard band around the image in pixels: geometry beyond it is clipped away before the
/// fixed-point stage.
pub const GUARD_BAND_PX: f32 = 2048.0;
const SUBPIXEL: f32 = 256.0;
const SUBPIXEL_I: i64 = 256;
const HALF_PIXEL_I: i64 = 128;

/// What one render delivers; every per-pixel vector is row-major with `width × height` entries.
#[derive(Debug, Clone)]
pub struct RenderOutput {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Shaded sRGB image; the scene's background where nothing is hit.
    pub colour: RgbImage,
    /// Depth along the optical axis (camera z) in metres; 0.0 where nothing is hit.
    pub depth_m: Vec<f32>,
    /// `Instance::instance_id` of the visible surface; 0 where nothing is hit.
    pub instance: Vec<u16>,
    /// `Instance::label` of the visible surface; 0 where nothing is hit.
    pub label: Vec<u8>,
    /// The visible point in the hit instance's object frame, metres; zero where nothing is hit.
    pub object_coords: Vec<[f32; 3]>,
    /// The material's `shiny` flag.
    pub shiny: Vec<bool>,
    /// Linear luminance of the albedo before lighting, × 255 (0 where nothing is hit).
    pub albedo_luma: Vec<u8>,
    /// Cosine between the (interpolated, camera-facing) surface normal and the ray back to the
    /// camera: 1 head-on, 0 at grazing angles and where nothing is hit.
    pub normal_dot_view: Vec<f32>,
}

impl RenderOutput {
    /// An empty output (0 × 0), to be filled by [`render_into`].
    pub fn empty() -> Self {
        RenderOutput {
            width: 0,
            height: 0,
            colour: RgbImage::new(0, 0),
            depth_m: Vec::new(),
            instance: Vec::new(),
            label: Vec::new(),
            object_coords: Vec::new(),
            shiny: Vec::new(),
            albedo_luma: Vec::new(),
            normal_dot_view: Vec::new(),
        }
    }

    /// 255 where `instance == instance_id`, 0 elsewhere.
    pub fn instance_mask(&self, instance_id: u16) -> image::GrayImage {
        let data = self
            .instance
            .iter()
            .map(|&i| if i == instance_id && i != 0 { 255 } else { 0 })
            .collect();
        image::GrayImage::from_raw(self.width, self.height, data)
            .unwrap_or_else(|| image::GrayImage::new(self.width, self.height))
    }

    /// 255 where `label == label_value`, 0 elsewhere.
    pub fn label_mask(&self, label_value: u8) -> image::GrayImage {
        let data = self
            .label
            .iter()
            .map(|&l| if l == label_value { 255 } else { 0 })
            .collect();
        image::GrayImage::from_raw(self.width, self.height, data)
            .unwrap_or_else(|| image::GrayImage::new(self.width, self.height))
    }

    /// The label map as a grey image.
    pub fn label_image(&self) -> image::GrayImage {
        image::GrayImage::from_raw(self.width, self.height, self.label.clone())
            .unwrap_or_else(|| image::GrayImage::new(self.width, self.height))
    }

    /// Number of pixels where something was hit.
    pub fn covered_pixels(&self) -> usize {
        self.instance.iter().filter(|&&i| i != 0).count()
    }
}

/// Renders `scene` as seen by a pinhole camera at `camera_from_world` with `intrinsics`
/// (distortion ignored). Deterministic: the same inputs give the same bytes.
pub fn render(scene: &Scene, camera_from_world: &Pose, intrinsics: &Intrinsics) -> RenderOutput {
    // Zeroed allocations (`vec![0; n]` is a calloc): fresh pages come zero from the OS, so
    // the buffers are written once, by the shading pass, instead of cleared first.
    let (w, h) = (intrinsics.width, intrinsics.height);
    let n = w as usize * h as usize;
    let mut out = RenderOutput {
        width: w,
        height: h,
        colour: RgbImage::new(w, h),
        depth_m: vec![0.0; n],
        instance: vec![0; n],
        label: vec![0; n],
        object_coords: vec![[0.0; 3]; n],
        shiny: vec![false; n],
        albedo_luma: vec![0; n],
        normal_dot_view: vec![0.0; n],
    };
    render_into(scene, camera_from_world, intrinsics, &mut out);
    out
}

/// [`render`] into an existing output, reusing its buffers (and a per-thread visibility
/// buffer): for render loops, it saves the page faults of fresh allocations every frame. The
/// result is identical to [`render`]'s.
pub fn render_into(
    scene: &Scene,
    camera_from_world: &Pose,
    intrinsics: &Intrinsics,
    out: &mut RenderOutput,
) {
    thread_local! {
        static VISIBILITY: std::cell::RefCell<Visibility> = const {
            std::cell::RefCell::new(Visibility {
                width: 0,
                height: 0,
                inv_z: Vec::new(),
                id: Vec::new(),
                clean: false,
            })
        };
    }
    let prepared = prepare(scene, camera_from_world);
    let cam = Camera::new(intrinsics);
    VISIBILITY.with(|cell| {
        // A re-entrant call (impossible today) would get a fresh buffer instead of panicking.
        let mut fresh;
        let mut borrowed = cell.try_borrow_mut().ok();
        let vis: &mut Visibility = match borrowed.as_deref_mut() {
            Some(v) => v,
            None => {
                fresh = Visibility {
                    width: 0,
                    height: 0,
                    inv_z: Vec::new(),
                    id: Vec::new(),
                    clean: false,
                };
                &mut fresh
            }
        };
        draw_frame(scene, &prepared, &cam, intrinsics, vis, out);
    });
}

/// Both passes of one frame, with the fastest instruction set the CPU offers. The AVX2 build
/// of the same code gives bit-identical results: it only widens the vectorised loops (no FMA,
/// which would change rounding).
fn draw_frame(
    scene: &Scene,
    prepared: &Prepared,
    cam: &Camera,
    intrinsics: &Intrinsics,
    vis: &mut Visibility,
    out: &mut RenderOutput,
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        unsafe { draw_frame_avx2(scene, prepared, cam, intrinsics, vis, out) };
        return;
    }
    draw_frame_generic(scene, prepared, cam, intrinsics, vis, out);
}

/// [`draw_frame_generic`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn draw_frame_avx2(
    scene: &Scene,
    prepared: &Prepared,
    cam: &Camera,
    intrinsics: &Intrinsics,
    vis: &mut Visibility,
    out: &mut RenderOutput,
) {
    draw_frame_generic(scene, prepared, cam, intrinsics, vis, out);
}

/// Pass 1 over every visible instance, then pass 2.
#[inline(always)]
fn draw_frame_generic(
    scene: &Scene,
    prepared: &Prepared,
    cam: &Camera,
    intrinsics: &Intrinsics,
    vis: &mut Visibility,
    out: &mut RenderOutput,
) {
    let width = intrinsics.width as usize;
    let height = intrinsics.height as usize;
    // The shading pass leaves the buffers cleared behind it; clear here only when it did not
    // (first frame, another size).
    if !(vis.clean && vis.width == width && vis.height == height) {
        vis.width = width;
        vis.height = height;
        vis.inv_z.clear();
        vis.inv_z.resize(width * height, 0.0);
        vis.id.clear();
        vis.id.resize(width * height, 0);
    }
    vis.clean = false;
    // Vertices are projected and snapped once (each is shared by several triangles);
    // triangles whose vertices all lie in front of the near plane and inside the guard
    // band take the fast path.
    let g = GUARD_BAND_PX;
    let mut screen: Vec<[i64; 2]> = Vec::new();
    let mut inv_z: Vec<f32> = Vec::new();
    let mut fast: Vec<bool> = Vec::new();
    let (max_x, max_y) = (
        i64::from(intrinsics.width) * SUBPIXEL_I,
        i64::from(intrinsics.height) * SUBPIXEL_I,
    );
    for (ii, inst) in scene.instances.iter().enumerate() {
        if !prepared.instance_visible[ii] {
            continue;
        }
        let vo = prepared.vertex_offset[ii] as usize;
        let to = prepared.triangle_offset[ii];
        let cull = prepared.cull_back_faces[ii];
        let pos = &prepared.camera_positions[vo..vo + inst.mesh.positions.len()];
        screen.clear();
        inv_z.clear();
        fast.clear();
        for p in pos {
            if p[2] >= NEAR_PLANE_M {
                let (u, v) = cam.project(*p);
                fast.push(u >= -g && v >= -g && u <= cam.width + g && v <= cam.height + g);
                screen.push(snap((u, v)));
                inv_z.push(1.0 / p[2]);
            } else {
                fast.push(false);
                screen.push([0, 0]);
                inv_z.push(0.0);
            }
        }
        for (t, tri) in inst.mesh.triangles.iter().enumerate() {
            let (a, b, c) = (tri[0] as usize, tri[1] as usize, tri[2] as usize);
            if a >= pos.len() || b >= pos.len() || c >= pos.len() {
                continue; // invalid mesh: skip the triangle rather than panic
            }
            let gid = to + t as u32 + 1;
            if fast[a] && fast[b] && fast[c] {
                let s = [screen[a], screen[b], screen[c]];
                let outside = (s[0][0] < 0 && s[1][0] < 0 && s[2][0] < 0)
                    || (s[0][1] < 0 && s[1][1] < 0 && s[2][1] < 0)
                    || (s[0][0] > max_x && s[1][0] > max_x && s[2][0] > max_x)
                    || (s[0][1] > max_y && s[1][1] > max_y && s[2][1] > max_y);
                if !outside {
                    raster_triangle(vis, s, [inv_z[a], inv_z[b], inv_z[c]], gid, cull);
                }
            } else {
                draw_triangle(cam, vis, [pos[a], pos[b], pos[c]], gid, cull);
            }
        }
    }
    shade(scene, prepared, cam, vis, out);
}

/// Camera constants in `f32`, plus the clip planes.
struct Camera {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: f32,
    height: f32,
    /// Near plane and guard band, `a·x + b·y + c·z + d >= 0` inside.
    clip_planes: [[f32; 4]; 5],
}

impl Camera {
    fn new(k: &Intrinsics) -> Self {
        let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
        let (w, h) = (k.width as f32, k.height as f32);
        let g = GUARD_BAND_PX;
        Camera {
            fx,
            fy,
            cx,
            cy,
            width: w,
            height: h,
            clip_planes: [
                [0.0, 0.0, 1.0, -NEAR_PLANE_M],
                [fx, 0.0, cx + g, 0.0],
                [-fx, 0.0, w + g - cx, 0.0],
                [0.0, fy, cy + g, 0.0],
                [0.0, -fy, h + g - cy, 0.0],
            ],
        }
    }

    /// Pixel coordinates (pixel-corner origin) of a camera-space point with `z > 0`.
    #[inline(always)]
    fn project(&self, p: [f32; 3]) -> (f32, f32) {
        let iz = 1.0 / p[2];
        (self.fx * p[0] * iz + self.cx, self.fy * p[1] * iz + self.cy)
    }
}

/// Pass-1 buffers: 1/z (0 = empty) and triangle id + 1 (0 = empty).
struct Visibility {
    width: usize,
    height: usize,
    inv_z: Vec<f32>,
    id: Vec<u32>,
    /// Both buffers are all zero at `width × height` (the shading pass clears each row after
    /// reading it, while it is in cache), so the next frame need not clear them.
    clean: bool,
}

/// Camera-space vertices of every instance, concatenated.
struct Prepared {
    camera_positions: Vec<[f32; 3]>,
    camera_normals: Vec<[f32; 3]>,
    vertex_offset: Vec<u32>,
    /// Prefix sums of triangle counts; `len = instances + 1`.
    triangle_offset: Vec<u32>,
    instance_visible: Vec<bool>,
    /// Closed meshes wholly in front of the near plane: their back-facing triangles are hidden.
    cull_back_faces: Vec<bool>,
    light_camera: [f32; 3],
}

fn prepare(scene: &Scene, camera_from_world: &Pose) -> Prepared {
    let total_vertices: usize = scene.instances.iter().map(|i| i.mesh.positions.len()).sum();
    let mut camera_positions = Vec::with_capacity(total_vertices);
    let mut camera_normals = Vec::with_capacity(total_vertices);
    let mut vertex_offset = Vec::with_capacity(scene.instances.len());
    let mut triangle_offset = Vec::with_capacity(scene.instances.len() + 1);
    let mut instance_visible = Vec::with_capacity(scene.instances.len());
    let mut cull_back_faces = Vec::with_capacity(scene.instances.len());
    let mut triangles = 0u32;
    for inst in &scene.instances {
        vertex_offset.push(camera_positions.len() as u32);
        triangle_offset.push(triangles);
        triangles += inst.mesh.triangles.len() as u32;
        let camera_from_object = camera_from_world * inst.world_from_object;
        let r: Matrix3<f64> = camera_from_object
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let t = camera_from_object.translation.vector;
        let r32 = r.map(|v| v as f32);
        let t32 = [t.x as f32, t.y as f32, t.z as f32];
        let (mut any_in_front, mut all_in_front) = (false, true);
        for p in &inst.mesh.positions {
            let q = [
                r32[(0, 0)] * p[0] + r32[(0, 1)] * p[1] + r32[(0, 2)] * p[2] + t32[0],
                r32[(1, 0)] * p[0] + r32[(1, 1)] * p[1] + r32[(1, 2)] * p[2] + t32[1],
                r32[(2, 0)] * p[0] + r32[(2, 1)] * p[1] + r32[(2, 2)] * p[2] + t32[2],
            ];
            any_in_front |= q[2] >= NEAR_PLANE_M;
            all_in_front &= q[2] >= NEAR_PLANE_M;
            camera_positions.push(q);
        }
        for n in &inst.mesh.normals {
            camera_normals.push([
                r32[(0, 0)] * n[0] + r32[(0, 1)] * n[1] + r32[(0, 2)] * n[2],
                r32[(1, 0)] * n[0] + r32[(1, 1)] * n[1] + r32[(1, 2)] * n[2],
                r32[(2, 0)] * n[0] + r32[(2, 1)] * n[1] + r32[(2, 2)] * n[2],
            ]);
        }
        // Meshes whose normal array is short (invalid) still render, with a default normal.
        camera_normals.resize(camera_positions.len(), [0.0, 0.0, -1.0]);
        instance_visible.push(any_in_front);
        cull_back_faces.push(inst.mesh.closed && all_in_front);
    }
    triangle_offset.push(triangles);
    let [lx, ly, lz] = scene.light_position_world;
    let l = camera_from_world * Point3::new(lx, ly, lz);
    Prepared {
        camera_positions,
        camera_normals,
        vertex_offset,
        triangle_offset,
        instance_visible,
        cull_back_faces,
        light_camera: [l.x as f32, l.y as f32, l.z as f32],
    }
}

#[inline(always)]
fn plane_distance(plane: &[f32; 4], p: [f32; 3]) -> f32 {
    plane[0] * p[0] + plane[1] * p[1] + plane[2] * p[2] + plane[3]
}

/// Culls, clips and rasterises one camera-space triangle with id `gid` (> 0); `cull_back`:
/// see [`raster_triangle_with`].
#[inline(always)]
fn draw_triangle(cam: &Camera, vis: &mut Visibility, v: [[f32; 3]; 3], gid: u32, cull_back: bool) {
    let near = NEAR_PLANE_M;
    let all_front = v[0][2] >= near && v[1][2] >= near && v[2][2] >= near;
    if all_front {
        let s = [cam.project(v[0]), cam.project(v[1]), cam.project(v[2])];
        let (mut lo_u, mut hi_u, mut lo_v, mut hi_v) = (s[0].0, s[0].0, s[0].1, s[0].1);
        for p in &s[1..] {
            lo_u = lo_u.min(p.0);
            hi_u = hi_u.max(p.0);
            lo_v = lo_v.min(p.1);
            hi_v = hi_v.max(p.1);
        }
        if hi_u < 0.0 || hi_v < 0.0 || lo_u > cam.width || lo_v > cam.height {
            return; // outside the image
        }
        let g = GUARD_BAND_PX;
        if lo_u >= -g && lo_v >= -g && hi_u <= cam.width + g && hi_v <= cam.height + g {
            raster_triangle(
                vis,
                [snap(s[0]), snap(s[1]), snap(s[2])],
                [1.0 / v[0][2], 1.0 / v[1][2], 1.0 / v[2][2]],
                gid,
                cull_back,
            );
            return;
        }
    } else if v[0][2] < near && v[1][2] < near && v[2][2] < near {
        return; // wholly behind the near plane
    }
    // Slow path: Sutherland–Hodgman against the near plane and the guard band.
    let mut poly = [[0.0f32; 3]; 9];
    let mut n = 3;
    poly[..3].copy_from_slice(&v);
    let mut next = [[0.0f32; 3]; 9];
    for plane in &cam.clip_planes {
        let mut m = 0;
        for i in 0..n {
            let a = poly[i];
            let b = poly[(i + 1) % n];
            let da = plane_distance(plane, a);
            let db = plane_distance(plane, b);
            if da >= 0.0 {
                next[m] = a;
                m += 1;
            }
            if (da >= 0.0) != (db >= 0.0) {
                // Always interpolate from the inside vertex, so shared edges cut identically.
                let (p, q, dp, dq) = if da >= 0.0 {
                    (a, b, da, db)
                } else {
                    (b, a, db, da)
                };
                let t = dp / (dp - dq);
                let mut x = [0.0f32; 3];
                for k in 0..3 {
                    x[k] = p[k] + t * (q[k] - p[k]);
                }
                if plane[2] == 1.0 && plane[0] == 0.0 && plane[1] == 0.0 {
                    x[2] = x[2].max(near); // exactly on the near plane despite rounding
                }
                next[m] = x;
                m += 1;
            }
        }
        n = m;
        if n < 3 {
            return;
        }
        poly[..n].copy_from_slice(&next[..n]);
    }
    let mut s = [[0i64; 2]; 9];
    let mut iz = [0.0f32; 9];
    for i in 0..n {
        let z = poly[i][2].max(near);
        let p = [poly[i][0], poly[i][1], z];
        s[i] = snap(cam.project(p));
        iz[i] = 1.0 / z;
    }
    for i in 1..n - 1 {
        raster_triangle(
            vis,
            [s[0], s[i], s[i + 1]],
            [iz[0], iz[i], iz[i + 1]],
            gid,
            cull_back,
        );
    }
}

#[inline(always)]
fn snap(p: (f32, f32)) -> [i64; 2] {
    [
        floor_i64(p.0 * SUBPIXEL + 0.5),
        floor_i64(p.1 * SUBPIXEL + 0.5),
    ]
}

/// `x.floor() as i64` without the libm call (the default x86-64 target has no `roundss`).
#[inline(always)]
fn floor_i64(x: f32) -> i64 {
    let i = x as i64;
    if (i as f32) > x {
        i - 1
    } else {
        i
    }
}

/// `x - x.floor()`, the fractional part in `[0, 1)`, without the libm call.
#[inline(always)]
fn fract_positive(x: f32) -> f32 {
    let f = x - floor_i64(x) as f32;
    if f >= 1.0 {
        0.0
    } else {
        f
    }
}

/// Twice the signed area of `(a, b, c)` in fixed point; positive for the orientation the
/// rasteriser uses (the edge function of `a → b` at `c`).
#[inline(always)]
fn edge(a: [i64; 2], b: [i64; 2], c: [i64; 2]) -> i64 {
    (c[0] - a[0]) * (b[1] - a[1]) - (c[1] - a[1]) * (b[0] - a[0])
}

/// 0 if the edge `a → b` is a top or left edge (pixels exactly on it are drawn), 1 otherwise.
/// Orientation: the interior has positive edge functions; in y-down pixel coordinates a top
/// edge is horizontal and runs towards −x, a left edge runs towards +y.
#[inline(always)]
fn fill_bias(a: [i64; 2], b: [i64; 2]) -> i64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    if (dy == 0 && dx < 0) || dy > 0 {
        0
    } else {
        1
    }
}

/// Rasterises a fixed-point screen triangle into the visibility buffers.
#[inline(always)]
fn raster_triangle(
    vis: &mut Visibility,
    p: [[i64; 2]; 3],
    iz: [f32; 3],
    gid: u32,
    cull_back: bool,
) {
    raster_triangle_with(
        vis.width,
        vis.height,
        p,
        iz,
        cull_back,
        |start, count, z_start, dz_dx| {
            let depth = &mut vis.inv_z[start..start + count];
            let ids = &mut vis.id[start..start + count];
            // Branch-free depth test so the span loop vectorises.
            for (k, (zb, ib)) in depth.iter_mut().zip(ids.iter_mut()).enumerate() {
                // `as i32` first: int → float is one instruction from i32, several from usize.
                let z = z_start + k as i32 as f32 * dz_dx;
                let nearer = z > *zb;
                *zb = if nearer { z } else { *zb };
                *ib = if nearer { gid } else { *ib };
            }
        },
    );
}

/// The coverage loop: calls `span(first pixel index, pixel count, 1/z at the first pixel,
/// d(1/z)/dx)` for each row's run of covered pixel centres.
///
/// `cull_back` skips triangles whose snapped screen triangle faces away from the camera
/// (clockwise in pixel coordinates), for closed meshes wholly in front of the near plane
/// ([`super::mesh::Mesh::closed`]). That changes no pixel's coverage: the drawn triangles of
/// such a mesh pair up along shared edges (bit-identical snapped end points, clipped edges cut
/// identically), and the fill rule is a consistent tie-break, so at every pixel centre the
/// triangles covering it wind to zero in sum (the projection of a closed surface, whose
/// guard-band cuts lie outside the image): for each back face there is a front face of the
/// same mesh, and in exact arithmetic a front face is nearer (the camera is outside the
/// solid). Only the rounding of 1/z could have let a back face win.
#[inline(always)]
fn raster_triangle_with(
    width: usize,
    height: usize,
    p: [[i64; 2]; 3],
    iz: [f32; 3],
    cull_back: bool,
    mut span: impl FnMut(usize, usize, f32, f32),
) {
    let (mut p, mut iz) = (p, iz);
    let mut area = edge(p[0], p[1], p[2]);
    if area == 0 || (cull_back && area < 0) {
        return;
    }
    if area < 0 {
        p.swap(1, 2);
        iz.swap(1, 2);
        area = -area;
    }
    let min_x = p[0][0].min(p[1][0]).min(p[2][0]);
    let max_x = p[0][0].max(p[1][0]).max(p[2][0]);
    let min_y = p[0][1].min(p[1][1]).min(p[2][1]);
    let max_y = p[0][1].max(p[1][1]).max(p[2][1]);
    // Pixels whose centres i·256 + 128 lie in [min, max].
    let x0 = (min_x - HALF_PIXEL_I + SUBPIXEL_I - 1)
        .div_euclid(SUBPIXEL_I)
        .max(0);
    let x1 = (max_x - HALF_PIXEL_I)
        .div_euclid(SUBPIXEL_I)
        .min(width as i64 - 1);
    let y0 = (min_y - HALF_PIXEL_I + SUBPIXEL_I - 1)
        .div_euclid(SUBPIXEL_I)
        .max(0);
    let y1 = (max_y - HALF_PIXEL_I)
        .div_euclid(SUBPIXEL_I)
        .min(height as i64 - 1);
    if x0 > x1 || y0 > y1 {
        return;
    }
    // Edge k is opposite vertex k: e0 = v1→v2, e1 = v2→v0, e2 = v0→v1.
    let ea = [(p[1], p[2]), (p[2], p[0]), (p[0], p[1])];
    let bias = [
        fill_bias(ea[0].0, ea[0].1),
        fill_bias(ea[1].0, ea[1].1),
        fill_bias(ea[2].0, ea[2].1),
    ];
    let step_x = [
        (ea[0].1[1] - ea[0].0[1]) * SUBPIXEL_I,
        (ea[1].1[1] - ea[1].0[1]) * SUBPIXEL_I,
        (ea[2].1[1] - ea[2].0[1]) * SUBPIXEL_I,
    ];
    let inv_area = 1.0 / area as f32;
    let (iz0, iz1, iz2) = (iz[0] * inv_area, iz[1] * inv_area, iz[2] * inv_area);
    let dz_dx = step_x[0] as f32 * iz0 + step_x[1] as f32 * iz1 + step_x[2] as f32 * iz2;
    let start_x = x0 * SUBPIXEL_I + HALF_PIXEL_I;
    let columns = x1 - x0;
    for j in y0..=y1 {
        let py = j * SUBPIXEL_I + HALF_PIXEL_I;
        let c = [start_x, py];
        let w = [
            edge(ea[0].0, ea[0].1, c) - bias[0],
            edge(ea[1].0, ea[1].1, c) - bias[1],
            edge(ea[2].0, ea[2].1, c) - bias[2],
        ];
        // The covered pixels of a row form one span [lo, hi]. Narrow triangles find it by
        // testing pixels (cheap); wide ones solve w_k + n·step_k >= 0 for n (a division per
        // edge, but no per-pixel tests).
        let (mut lo, mut hi) = (0i64, columns);
        if columns < 24 {
            let covered = |n: i64| {
                (w[0] + n * step_x[0]) | (w[1] + n * step_x[1]) | (w[2] + n * step_x[2]) >= 0
            };
            while lo <= hi && !covered(lo) {
                lo += 1;
            }
            while hi >= lo && !covered(hi) {
                hi -= 1;
            }
        } else {
            for k in 0..3 {
                let (wk, sk) = (w[k], step_x[k]);
                if sk > 0 {
                    if wk < 0 {
                        lo = lo.max((-wk + sk - 1) / sk);
                    }
                } else if sk < 0 {
                    if wk < 0 {
                        hi = -1;
                    } else {
                        hi = hi.min(wk / -sk);
                    }
                } else if wk < 0 {
                    hi = -1;
                }
            }
        }
        if lo > hi {
            continue;
        }
        let row = j as usize * width + x0 as usize;
        // 1/z is affine along the span: exact at its start, then stepped.
        let (w0, w1, w2) = (
            w[0] + lo * step_x[0],
            w[1] + lo * step_x[1],
            w[2] + lo * step_x[2],
        );
        debug_assert!((w0 | w1 | w2) >= 0);
        let z_start = w0 as f32 * iz0 + w1 as f32 * iz1 + w2 as f32 * iz2;
        span(row + lo as usize, (hi - lo + 1) as usize, z_start, dz_dx);
    }
}

/// Per-triangle constants for pass 2, set up once per run of pixels on the same triangle.
/// Every interpolated quantity is stored as `q0 + b1·dq1 + b2·dq2`.
struct TriangleSetup<'a> {
    /// Barycentric numerators and the shared denominator as linear forms in the ray direction:
    /// `b1 = d·a1 / d·den`, `b2 = d·a2 / d·den`.
    a1: [f32; 3],
    a2: [f32; 3],
    den: [f32; 3],
    /// Camera-space position, object coordinates and normal, each `[q0, dq1, dq2]`.
    camera: [[f32; 3]; 3],
    object: [[f32; 3]; 3],
    normal: [[f32; 3]; 3],
    /// Texture coordinates `[uv0, duv1, duv2]`.
    uv: [[f32; 2]; 3],
    /// −1 when the camera sees the triangle's back (normals are turned to face the camera).
    facing: f32,
    instance_id: u16,
    label: u8,
    material: &'a Material,
}

#[inline(always)]
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `[v0, v1 − v0, v2 − v0]`.
#[inline(always)]
fn deltas(v: [[f32; 3]; 3]) -> [[f32; 3]; 3] {
    [v[0], sub(v[1], v[0]), sub(v[2], v[0])]
}

fn setup_triangle<'a>(
    scene: &'a Scene,
    prepared: &Prepared,
    fallback: &'a Material,
    gid: u32,
) -> TriangleSetup<'a> {
    // The instance whose triangle range holds gid.
    let instance = prepared.triangle_offset.partition_point(|&o| o <= gid) - 1;
    let inst = &scene.instances[instance];
    let t = (gid - prepared.triangle_offset[instance]) as usize;
    let tri = inst.mesh.triangles[t];
    let vo = prepared.vertex_offset[instance] as usize;
    let camera = tri.map(|i| prepared.camera_positions[vo + i as usize]);
    let normals = tri.map(|i| prepared.camera_normals[vo + i as usize]);
    let object = tri.map(|i| inst.mesh.positions[i as usize]);
    let uvs = tri.map(|i| inst.mesh.uvs.get(i as usize).copied().unwrap_or([0.0, 0.0]));
    let e1 = sub(camera[1], camera[0]);
    let e2 = sub(camera[2], camera[0]);
    // Möller–Trumbore with the ray origin at the camera centre, rewritten as linear forms in d:
    // det = e1·(d×e2) = d·(e2×e1), b1 = s·(d×e2)/det = d·(e2×s)/det, b2 = d·(s×e1)/det.
    let s = [-camera[0][0], -camera[0][1], -camera[0][2]];
    let geometric_normal = cross(e1, e2);
    // The view ray to any point p of the plane is −p; g·(−p) = g·s is the same for all of them.
    let facing = if dot(geometric_normal, s) < 0.0 {
        -1.0
    } else {
        1.0
    };
    let mut normal = deltas(normals);
    if normals.iter().all(|n| dot(*n, *n) < 1e-12) {
        normal = [geometric_normal, [0.0; 3], [0.0; 3]];
    }
    let material_index = inst.mesh.triangle_material.get(t).copied().unwrap_or(0) as usize;
    TriangleSetup {
        a1: cross(e2, s),
        a2: cross(s, e1),
        den: cross(e2, e1),
        camera: deltas(camera),
        object: deltas(object),
        normal,
        uv: [
            uvs[0],
            [uvs[1][0] - uvs[0][0], uvs[1][1] - uvs[0][1]],
            [uvs[2][0] - uvs[0][0], uvs[2][1] - uvs[0][1]],
        ],
        facing,
        instance_id: inst.instance_id,
        label: inst.label,
        material: inst.mesh.materials.get(material_index).unwrap_or(fallback),
    }
}

/// The per-pixel output slices of one run of pixels.
struct RunOutput<'o> {
    depth_m: &'o mut [f32],
    instance: &'o mut [u16],
    label: &'o mut [u8],
    object_coords: &'o mut [[f32; 3]],
    shiny: &'o mut [bool],
    albedo_luma: &'o mut [u8],
    normal_dot_view: &'o mut [f32],
    colour: &'o mut [u8],
}

/// Constants of the whole frame that shading needs.
struct ShadeConstants<'a> {
    light: [f32; 3],
    ambient: f32,
    intensity: f32,
    lut: &'a SrgbTables,
}

/// Pass 2: one shading evaluation per covered pixel, in runs of consecutive pixels on the same
/// triangle (per-triangle constants hoisted, branch-free inner loops).
#[inline(always)]
fn shade(
    scene: &Scene,
    prepared: &Prepared,
    cam: &Camera,
    vis: &mut Visibility,
    output: &mut RenderOutput,
) {
    let (w, h) = (vis.width, vis.height);
    let n = w * h;
    output.width = w as u32;
    output.height = h as u32;
    // Buffers keep their old contents: every pixel is written below (background runs too),
    // which saves clearing them first.
    let mut colour_raw = std::mem::replace(&mut output.colour, RgbImage::new(0, 0)).into_raw();
    colour_raw.resize(3 * n, 0);
    let RenderOutput {
        depth_m,
        instance,
        label,
        object_coords,
        shiny,
        albedo_luma,
        normal_dot_view,
        ..
    } = output;
    depth_m.resize(n, 0.0);
    instance.resize(n, 0);
    label.resize(n, 0);
    object_coords.resize(n, [0.0; 3]);
    shiny.resize(n, false);
    albedo_luma.resize(n, 0);
    normal_dot_view.resize(n, 0.0);
    let fallback = Material::matte([0.5; 3]);
    let ray_x: Vec<f32> = (0..w).map(|i| (i as f32 + 0.5 - cam.cx) / cam.fx).collect();
    let constants = ShadeConstants {
        light: prepared.light_camera,
        ambient: scene.ambient,
        intensity: scene.light_intensity,
        lut: SrgbTables::get(),
    };
    let pixels: &mut [u8] = &mut colour_raw;
    // Direct-mapped cache of triangle setups: a triangle's runs on the following rows reuse
    // its setup.
    const CACHE: usize = 256;
    let mut cache: Vec<Option<(u32, TriangleSetup)>> = (0..CACHE).map(|_| None).collect();
    for j in 0..h {
        let ray_y = (j as f32 + 0.5 - cam.cy) / cam.fy;
        let row = j * w;
        let ids = &vis.id[row..row + w];
        let mut i = 0;
        while i < w {
            let id = ids[i];
            let mut end = i + 1;
            while end < w && ids[end] == id {
                end += 1;
            }
            if id == 0 {
                let (a, b) = (row + i, row + end);
                depth_m[a..b].fill(0.0);
                instance[a..b].fill(0);
                label[a..b].fill(0);
                object_coords[a..b].fill([0.0; 3]);
                shiny[a..b].fill(false);
                albedo_luma[a..b].fill(0);
                normal_dot_view[a..b].fill(0.0);
                for px in pixels[3 * a..3 * b].chunks_exact_mut(3) {
                    px.copy_from_slice(&scene.background);
                }
                i = end;
                continue;
            }
            let gid = id - 1;
            let slot = &mut cache[gid as usize % CACHE];
            if slot.as_ref().map(|c| c.0) != Some(gid) {
                *slot = Some((gid, setup_triangle(scene, prepared, &fallback, gid)));
            }
            if let Some((_, tri)) = slot.as_ref() {
                let (a, b) = (row + i, row + end);
                let mut out = RunOutput {
                    depth_m: &mut depth_m[a..b],
                    instance: &mut instance[a..b],
                    label: &mut label[a..b],
                    object_coords: &mut object_coords[a..b],
                    shiny: &mut shiny[a..b],
                    albedo_luma: &mut albedo_luma[a..b],
                    normal_dot_view: &mut normal_dot_view[a..b],
                    colour: &mut pixels[3 * a..3 * b],
                };
                let rays = &ray_x[i..end];
                match (tri.material.texture.is_some(), tri.material.shiny) {
                    (false, false) => {
                        shade_run::<false, false>(tri, &constants, rays, ray_y, &mut out)
                    }
                    (false, true) => {
                        shade_run::<false, true>(tri, &constants, rays, ray_y, &mut out)
                    }
                    (true, false) => {
                        shade_run::<true, false>(tri, &constants, rays, ray_y, &mut out)
                    }
                    (true, true) => shade_run::<true, true>(tri, &constants, rays, ray_y, &mut out),
                }
            }
            i = end;
        }
        vis.id[row..row + w].fill(0);
        vis.inv_z[row..row + w].fill(0.0);
    }
    vis.clean = vis.id.len() == n && vis.inv_z.len() == n;
    output.colour = RgbImage::from_raw(w as u32, h as u32, colour_raw)
        .unwrap_or_else(|| RgbImage::new(w as u32, h as u32));
}

/// Pixels shaded together: the per-lane loops below compile to SIMD across pixels, which turns
/// the long per-pixel dependency chain (division, square roots) from latency- into
/// throughput-bound. Eight: one AVX2 register (two SSE2 ones).
const LANES: usize = 8;

/// Shades a run of pixels on one triangle: `rays_x[k]` is the normalised x of pixel k's ray,
/// `ray_y` the row's.
// Lanes are indexed on purpose (the loops vectorise); `max(0).min(1)` instead of `clamp`
// maps NaN to 0 instead of propagating it.
#[allow(clippy::needless_range_loop, clippy::manual_clamp)]
#[inline(always)]
fn shade_run<const TEXTURED: bool, const SHINY: bool>(
    tri: &TriangleSetup,
    c: &ShadeConstants,
    rays_x: &[f32],
    ray_y: f32,
    out: &mut RunOutput,
) {
    let material = tri.material;
    let texture = if TEXTURED {
        material.texture.as_deref()
    } else {
        None
    };
    // Row-constant parts of the linear forms d·a1, d·a2, d·den with d = (x, ray_y, 1).
    let (a1r, a2r, denr) = (
        tri.a1[1] * ray_y + tri.a1[2],
        tri.a2[1] * ray_y + tri.a2[2],
        tri.den[1] * ray_y + tri.den[2],
    );
    let len = rays_x.len();
    let mut start = 0;
    while start < len {
        let n = (len - start).min(LANES);
        let mut x = [rays_x[start + n - 1]; LANES];
        x[..n].copy_from_slice(&rays_x[start..start + n]);
        let mut b1 = [0.0f32; LANES];
        let mut b2 = [0.0f32; LANES];
        for l in 0..LANES {
            let inv = 1.0 / (tri.den[0] * x[l] + denr);
            // Pixels on the rim of a triangle can land a hair outside it in f32 (a degenerate
            // triangle gives NaN): clamp into the triangle (`max` drops NaN).
            let u = ((tri.a1[0] * x[l] + a1r) * inv).max(0.0);
            let v = ((tri.a2[0] * x[l] + a2r) * inv).max(0.0);
            let sum = u + v;
            let scale = if sum > 1.0 { 1.0 / sum } else { 1.0 };
            b1[l] = u * scale;
            b2[l] = v * scale;
        }
        let lerp = |q: &[[f32; 3]; 3], axis: usize, out: &mut [f32; LANES]| {
            for l in 0..LANES {
                out[l] = q[0][axis] + b1[l] * q[1][axis] + b2[l] * q[2][axis];
            }
        };
        let (mut px, mut py, mut pz) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
        lerp(&tri.camera, 0, &mut px);
        lerp(&tri.camera, 1, &mut py);
        lerp(&tri.camera, 2, &mut pz);
        let (mut ox, mut oy, mut oz) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
        lerp(&tri.object, 0, &mut ox);
        lerp(&tri.object, 1, &mut oy);
        lerp(&tri.object, 2, &mut oz);
        let (mut nx, mut ny, mut nz) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
        lerp(&tri.normal, 0, &mut nx);
        lerp(&tri.normal, 1, &mut ny);
        lerp(&tri.normal, 2, &mut nz);

        let mut albedo = [
            [material.colour[0]; LANES],
            [material.colour[1]; LANES],
            [material.colour[2]; LANES],
        ];
        if let Some(tex) = texture {
            for l in 0..n {
                let u = tri.uv[0][0] + b1[l] * tri.uv[1][0] + b2[l] * tri.uv[2][0];
                let v = tri.uv[0][1] + b1[l] * tri.uv[1][1] + b2[l] * tri.uv[2][1];
                let t = sample_bilinear(tex, u, v, c.lut);
                for ch in 0..3 {
                    albedo[ch][l] *= t[ch];
                }
            }
        }
        let mut luma = [0u8; LANES];
        let mut ndv = [0.0f32; LANES];
        let mut code = [[0u16; LANES]; 3];
        for l in 0..LANES {
            let y = 0.2126 * albedo[0][l] + 0.7152 * albedo[1][l] + 0.0722 * albedo[2][l];
            luma[l] = quantise_unit(y, 255.0) as u8;
            // Normal (unnormalised, turned to face the camera), view and light directions.
            let (mx, my, mz) = (nx[l] * tri.facing, ny[l] * tri.facing, nz[l] * tri.facing);
            let nn = (mx * mx + my * my + mz * mz).max(1e-30);
            let pp = (px[l] * px[l] + py[l] * py[l] + pz[l] * pz[l]).max(1e-30);
            let d = -(mx * px[l] + my * py[l] + mz * pz[l]) / (nn * pp).sqrt();
            ndv[l] = d.max(0.0);
            let (lx, ly, lz) = (c.light[0] - px[l], c.light[1] - py[l], c.light[2] - pz[l]);
            let ll = (lx * lx + ly * ly + lz * lz).max(1e-6);
            let nl = (mx * lx + my * ly + mz * lz).max(0.0);
            // cos(n, l) · intensity / d² in one division.
            let lambert = c.intensity * nl / ((nn * ll).sqrt() * ll);
            let shade = c.ambient + lambert;
            let mut spec = 0.0;
            if SHINY {
                // Blinn–Phong half vector between the unit light and view directions.
                let (il, ip) = (1.0 / ll.sqrt(), 1.0 / pp.sqrt());
                let (hx, hy, hz) = (
                    lx * il - px[l] * ip,
                    ly * il - py[l] * ip,
                    lz * il - pz[l] * ip,
                );
                let hh = (hx * hx + hy * hy + hz * hz).max(1e-30);
                let mut s = ((mx * hx + my * hy + mz * hz) / (nn * hh).sqrt()).max(0.0);
                if nl <= 0.0 {
                    s = 0.0;
                }
                for _ in 0..5 {
                    s *= s; // s^32
                }
                spec = 0.6 * s * c.intensity / ll;
            }
            for ch in 0..3 {
                let v = albedo[ch][l] * shade + spec;
                code[ch][l] = quantise_unit(v, 4095.0) as u16;
            }
        }
        for l in 0..n {
            let k = start + l;
            out.depth_m[k] = pz[l];
            out.instance[k] = tri.instance_id;
            out.label[k] = tri.label;
            out.object_coords[k] = [ox[l], oy[l], oz[l]];
            out.shiny[k] = SHINY;
            out.albedo_luma[k] = luma[l];
            out.normal_dot_view[k] = ndv[l];
            for ch in 0..3 {
                out.colour[3 * k + ch] = c.lut.encode_code(code[ch][l]);
            }
        }
        start += n;
    }
}

/// `(x.max(0.0).min(1.0) * steps + 0.5) as i32`, the nearest of `0..=steps` to `x · steps`
/// (`x` clamped into `[0, 1]`, NaN counts as 0), for `steps` in `[0, 2^24]`.
// `max(0).min(1)` instead of `clamp`: maps NaN to 0 instead of propagating it.
#[allow(clippy::manual_clamp)]
#[inline(always)]
fn quantise_unit(x: f32, steps: f32) -> i32 {
    let y = x.max(0.0).min(1.0) * steps + 0.5;
    debug_assert!((0.0..=16_777_216.5).contains(&y));
    // SAFETY: `max` returns its non-NaN operand, so `y` is finite and within
    // `[0.5, steps + 0.5]`, which i32 represents; the plain `as i32` would add saturation
    // checks that keep the lane loops from vectorising well.
    unsafe { y.to_int_unchecked::<i32>() }
}

/// Lookup tables between sRGB `u8` and linear light.
struct SrgbTables {
    /// sRGB code → linear, 256 entries.
    decode: [f32; 256],
    /// Linear in `[0, 1]` at 4096 steps → sRGB code.
    encode: Vec<u8>,
}

impl SrgbTables {
    fn get() -> &'static SrgbTables {
        static TABLES: std::sync::OnceLock<SrgbTables> = std::sync::OnceLock::new();
        TABLES.get_or_init(|| {
            let mut decode = [0.0f32; 256];
            for (i, d) in decode.iter_mut().enumerate() {
                *d = srgb_to_linear(i as f32 / 255.0);
            }
            let encode = (0..4096)
                .map(|i| (linear_to_srgb(i as f32 / 4095.0) * 255.0 + 0.5) as u8)
                .collect();
            SrgbTables { decode, encode }
        })
    }

    /// sRGB code of a linear value quantised to `0..=4095`.
    #[inline(always)]
    fn encode_code(&self, code: u16) -> u8 {
        self.encode[(code as usize).min(4095)]
    }

    #[inline(always)]
    #[cfg(test)]
    fn encode(&self, linear: f32) -> u8 {
        let i = (linear.clamp(0.0, 1.0) * 4095.0 + 0.5) as usize;
        self.encode[i.min(4095)]
    }

    /// Linear value of an sRGB code given as a real number in `[0, 255]` (linear
    /// interpolation between table entries).
    #[inline(always)]
    fn decode_f(&self, code: f32) -> f32 {
        let c = code.clamp(0.0, 255.0);
        let i = (c as usize).min(254);
        let f = c - i as f32;
        self.decode[i] + f * (self.decode[i + 1] - self.decode[i])
    }
}

/// The sRGB transfer function, decoding: code value in `[0, 1]` → linear light.
pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// The sRGB transfer function, encoding: linear light in `[0, 1]` → code value in `[0, 1]`.
pub fn linear_to_srgb(l: f32) -> f32 {
    if l <= 0.003_130_8 {
        l * 12.92
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    }
}

/// Bilinear texture lookup with wrap-around; `v` up (row 0 is `v = 1`). Filters the sRGB codes
/// and decodes the result to linear light.
#[inline(always)]
fn sample_bilinear(tex: &RgbImage, u: f32, v: f32, lut: &SrgbTables) -> [f32; 3] {
    let (tw, th) = (tex.width() as usize, tex.height() as usize);
    if tw == 0 || th == 0 {
        return [1.0; 3];
    }
    let u = fract_positive(u);
    let v = fract_positive(v);
    let x = u * tw as f32 - 0.5;
    let y = (1.0 - v) * th as f32 - 0.5;
    let xf = floor_i64(x) as f32;
    let yf = floor_i64(y) as f32;
    let (fx, fy) = (x - xf, y - yf);
    // x ∈ [-0.5, tw - 0.5): xf ∈ [-1, tw - 1]; wrap without integer division.
    let wrap = |a: f32, n: usize| {
        let i = a as i64;
        if i < 0 || i as usize >= n {
            n - 1
        } else {
            i as usize
        }
    };
    let (x0, y0) = (wrap(xf, tw), wrap(yf, th));
    let x1 = if x0 + 1 == tw { 0 } else { x0 + 1 };
    let y1 = if y0 + 1 == th { 0 } else { y0 + 1 };
    let raw = tex.as_raw();
    let texel = |x: usize, y: usize| {
        let o = (y * tw + x) * 3;
        match raw.get(o..o + 3) {
            Some(t) => [f32::from(t[0]), f32::from(t[1]), f32::from(t[2])],
            None => [255.0; 3],
        }
    };
    let (t00, t10, t01, t11) = (texel(x0, y0), texel(x1, y0), texel(x0, y1), texel(x1, y1));
    let mut out = [0.0f32; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let top = t00[c] + fx * (t10[c] - t00[c]);
        let bottom = t01[c] + fx * (t11[c] - t01[c]);
        *o = lut.decode_f(top + fy * (bottom - top));
    }
    out
}

/// Test hook: how many times each pixel centre is covered by the given camera-space
/// triangles, without depth test. Used to prove the fill rule (every pixel of a tiled region
/// exactly once).
#[doc(hidden)]
pub fn coverage_counts(intrinsics: &Intrinsics, triangles: &[[[f32; 3]; 3]]) -> Vec<u32> {
    let cam = Camera::new(intrinsics);
    let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
    let mut counts = vec![0u32; w * h];
    for tri in triangles {
        // Same projection and snapping as `draw_triangle`'s fast path.
        if tri.iter().any(|p| p[2] < NEAR_PLANE_M) {
            continue;
        }
        let s = tri.map(|p| snap(cam.project(p)));
        let iz = tri.map(|p| 1.0 / p[2]);
        raster_triangle_with(w, h, s, iz, false, |start, count, _, _| {
            for c in &mut counts[start..start + count] {
                *c += 1;
            }
        });
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn camera(w: u32, h: u32) -> Intrinsics {
        Intrinsics::from_hfov(w, h, 1.0)
    }

    /// Back-projects the pixel corner grid points to the plane z = 1.
    fn grid_point(k: &Intrinsics, u: f32, v: f32) -> [f32; 3] {
        [
            (u - k.cx as f32) / k.fx as f32,
            (v - k.cy as f32) / k.fy as f32,
            1.0,
        ]
    }

    proptest! {
        /// A jittered grid of (still convex) quads, each split into two triangles with random diagonals, tiles
        /// a rectangle: every pixel centre inside is covered exactly once, none outside.
        #[test]
        fn fill_rule_tiles_without_cracks_or_double_pixels(seed in 0u64..1000, wide in proptest::bool::ANY) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_pcg::Pcg32::seed_from_u64(seed);
            // Cells of 8 px exercise the per-pixel span search, cells of 40 px the solved spans.
            let spacing = if wide { 40.0f32 } else { 8.0 };
            let (nx, ny) = (7usize, 5usize);
            let (iw, ih) = (8 + nx as u32 * spacing as u32, 8 + ny as u32 * spacing as u32);
            let k = camera(iw, ih);
            let mut pts = vec![[0.0f32; 2]; (nx + 1) * (ny + 1)];
            for j in 0..=ny {
                for i in 0..=nx {
                    let mut u = 4.0 + i as f32 * spacing;
                    let mut v = 4.0 + j as f32 * spacing;
                    if i > 0 && i < nx { u += rng.random_range(-0.15 * spacing..0.15 * spacing); }
                    if j > 0 && j < ny { v += rng.random_range(-0.15 * spacing..0.15 * spacing); }
                    // Some vertices exactly on pixel centres / edges to exercise ties.
                    if i > 0 && i < nx && rng.random_bool(0.3) { u = u.round() + 0.5; }
                    if j > 0 && j < ny && rng.random_bool(0.3) { v = v.round(); }
                    pts[j * (nx + 1) + i] = [u, v];
                }
            }
            let mut tris = Vec::new();
            for j in 0..ny {
                for i in 0..nx {
                    let a = pts[j * (nx + 1) + i];
                    let b = pts[j * (nx + 1) + i + 1];
                    let c = pts[(j + 1) * (nx + 1) + i + 1];
                    let d = pts[(j + 1) * (nx + 1) + i];
                    let g = |p: [f32; 2]| grid_point(&k, p[0], p[1]);
                    if rng.random_bool(0.5) {
                        tris.push([g(a), g(b), g(c)]);
                        tris.push([g(a), g(c), g(d)]);
                    } else {
                        tris.push([g(a), g(b), g(d)]);
                        tris.push([g(d), g(b), g(c)]); // mixed winding too
                    }
                }
            }
            let counts = coverage_counts(&k, &tris);
            // Pixels inside the outer boundary [4, iw - 4] × [4, ih - 4] (straight: its
            // vertices are not jittered) exactly once, outside never.
            let (xr, yr) = ((iw - 4) as f32, (ih - 4) as f32);
            for y in 0..ih as usize {
                for x in 0..iw as usize {
                    let (cx, cy) = (x as f32 + 0.5, y as f32 + 0.5);
                    let c = counts[y * iw as usize + x];
                    if cx > 4.0 && cx < xr && cy > 4.0 && cy < yr {
                        prop_assert_eq!(c, 1, "pixel ({}, {})", x, y);
                    } else {
                        prop_assert_eq!(c, 0, "pixel ({}, {})", x, y);
                    }
                }
            }
        }
    }

    /// Skipping the back faces of closed meshes changes no pixel's owner: the same scene with
    /// `Mesh::closed` cleared (everything drawn) gives the same instances and labels
    /// everywhere and the same depth up to the rounding that may have let a back face win.
    #[test]
    fn back_face_culling_of_closed_meshes_keeps_every_pixel() {
        use super::super::mesh::{Instance, Mesh};
        use nalgebra::{Isometry3, Vector3};
        use rand::{Rng, SeedableRng};
        use std::sync::Arc;
        let k = camera(200, 150);
        let m = Material::matte([0.7, 0.5, 0.3]);
        let bottle = Mesh::lathe(
            &[
                (0.0, 0.0),
                (0.05, 0.0),
                (0.05, 0.1),
                (0.02, 0.14),
                (0.02, 0.16),
                (0.0, 0.16),
            ],
            40,
            m.clone(),
        );
        let block = Mesh::cuboid([0.08, 0.05, 0.03], m.clone()).with(
            &Mesh::cuboid([0.02, 0.02, 0.1], m),
            &Isometry3::translation(0.0, 0.0, 0.05),
        );
        assert!(bottle.closed && block.closed);
        let mut rng = rand_pcg::Pcg32::seed_from_u64(7);
        let mut differing = 0;
        let mut covered = 0;
        for view in 0..12 {
            let mut place = |mesh: &Mesh, id: u16, closed: bool| {
                let mut mesh = mesh.clone();
                mesh.closed = closed;
                Instance {
                    mesh: Arc::new(mesh),
                    world_from_object: Isometry3::new(
                        Vector3::new(
                            rng.random_range(-0.1..0.1),
                            rng.random_range(-0.1..0.1),
                            rng.random_range(-0.05..0.05),
                        ),
                        Vector3::new(
                            rng.random_range(-3.0..3.0),
                            rng.random_range(-3.0..3.0),
                            rng.random_range(-3.0..3.0),
                        ),
                    ),
                    instance_id: id,
                    label: id as u8 * 10,
                }
            };
            let culled = Scene {
                instances: vec![place(&bottle, 1, true), place(&block, 2, true)],
                light_position_world: [0.0, 0.0, 1.0],
                light_intensity: 0.5,
                ambient: 0.3,
                background: [0, 0, 0],
            };
            let mut drawn = culled.clone();
            for inst in &mut drawn.instances {
                let mut mesh = (*inst.mesh).clone();
                mesh.closed = false;
                inst.mesh = Arc::new(mesh);
            }
            // Views from far to so close that the near plane cuts the meshes (no culling then).
            let distance = 0.6 - 0.05 * view as f64;
            let eye = nalgebra::Point3::new(
                distance * (view as f64).cos(),
                distance * (view as f64).sin(),
                0.3 - 0.05 * view as f64,
            );
            let pose =
                kreisel_hal::geometry::look_at(&eye, &nalgebra::Point3::origin(), &Vector3::z());
            let a = render(&culled, &pose, &k);
            let b = render(&drawn, &pose, &k);
            assert_eq!(a.instance, b.instance, "view {view}");
            assert_eq!(a.label, b.label, "view {view}");
            for (da, db) in a.depth_m.iter().zip(&b.depth_m) {
                assert_eq!(*da == 0.0, *db == 0.0);
                if da != db {
                    differing += 1;
                    assert!(
                        (da - db).abs() <= 1e-3 * da.abs(),
                        "view {view}: {da} vs {db}"
                    );
                }
            }
            covered += a.covered_pixels();
        }
        assert!(covered > 20_000, "{covered}");
        assert!(differing * 1000 <= covered, "{differing} of {covered}");
    }

    /// The visibility buffers the shading pass leaves cleared are really clear: a frame after
    /// frames of other scenes and sizes equals the first one.
    #[test]
    fn frames_do_not_leak_into_each_other() {
        use super::super::mesh::{Instance, Mesh};
        use std::sync::Arc;
        let scene = |size: f32| Scene {
            instances: vec![Instance {
                mesh: Arc::new(Mesh::cuboid([size; 3], Material::matte([0.8; 3]))),
                world_from_object: nalgebra::Isometry3::translation(0.0, 0.0, 1.0),
                instance_id: 3,
                label: 4,
            }],
            light_position_world: [0.0, 0.0, 0.0],
            light_intensity: 0.5,
            ambient: 0.2,
            background: [9, 9, 9],
        };
        let (small, big) = (scene(0.2), scene(1.5));
        let pose = Pose::identity();
        let first = render(&small, &pose, &camera(64, 48));
        let mut other = RenderOutput::empty();
        render_into(&big, &pose, &camera(80, 60), &mut other);
        render_into(&big, &pose, &camera(64, 48), &mut other);
        assert!(other.covered_pixels() > first.covered_pixels());
        let again = render(&small, &pose, &camera(64, 48));
        assert!(first.covered_pixels() > 100);
        assert_eq!(first.instance, again.instance);
        assert_eq!(first.depth_m, again.depth_m);
        assert_eq!(first.colour, again.colour);
    }

    #[test]
    fn srgb_tables_round_trip() {
        let lut = SrgbTables::get();
        for c in 0..=255u8 {
            let l = lut.decode[c as usize];
            assert_eq!(lut.encode(l), c);
        }
    }
}
