//! Triangle meshes, materials, instances and scenes: the data the rasteriser draws.
//!
//! Why this module exists: the simulator builds every object of the rig (turntable, tag board,
//! backdrop, tote) and every procedural item from a handful of primitives (boxes, surfaces of
//! revolution, flat disks) merged under rigid transforms, and loads user meshes from OBJ. One
//! plain mesh type with per-triangle materials serves all of them and is what
//! [`super::raster::render`] consumes.
//!
//! Conventions: positions in metres in the object frame; per-vertex unit normals; texture
//! coordinates with `(0, 0)` at the bottom-left of the texture image and `v` up (the OBJ
//! convention); triangles wind counter-clockwise seen from outside (the rasteriser draws both
//! sides, the winding only orients normals, except on meshes flagged [`Mesh::closed`], whose
//! back faces it may skip).

use kreisel_hal::geometry::Pose;
use kreisel_hal::{HalError, Result};
use nalgebra::{Point3, Vector3};
use std::sync::Arc;

/// A surface material: linear albedo times an optional texture.
#[derive(Debug, Clone)]
pub struct Material {
    /// Linear albedo, each channel in `0..=1`; multiplies the texture when there is one.
    pub colour: [f32; 3],
    /// Optional sRGB texture, sampled bilinearly with wrap-around.
    pub texture: Option<Arc<image::RgbImage>>,
    /// Specular (metal, gloss): the SR300 model drops depth on such surfaces and the shader adds
    /// a highlight.
    pub shiny: bool,
}

impl Material {
    /// An untextured, matte material of linear albedo `colour`.
    pub fn matte(colour: [f32; 3]) -> Self {
        Material {
            colour,
            texture: None,
            shiny: false,
        }
    }

    /// An untextured shiny (specular) material of linear albedo `colour`.
    pub fn shiny(colour: [f32; 3]) -> Self {
        Material {
            colour,
            texture: None,
            shiny: true,
        }
    }

    /// A matte textured material; the texture is multiplied by white.
    pub fn textured(texture: Arc<image::RgbImage>) -> Self {
        Material {
            colour: [1.0; 3],
            texture: Some(texture),
            shiny: false,
        }
    }
}

/// A triangle mesh with per-vertex normals and texture coordinates and per-triangle materials.
///
/// All per-vertex vectors have the same length; `triangle_material` has one entry per
/// triangle indexing `materials`. [`Mesh::validate`] checks this.
#[derive(Debug, Clone, Default)]
pub struct Mesh {
    /// Vertex positions in metres (object frame).
    pub positions: Vec<[f32; 3]>,
    /// Unit vertex normals.
    pub normals: Vec<[f32; 3]>,
    /// Texture coordinates (`v` up, OBJ convention).
    pub uvs: Vec<[f32; 2]>,
    /// Vertex indices, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
    /// Material index of each triangle.
    pub triangle_material: Vec<u16>,
    /// The materials the triangles refer to.
    pub materials: Vec<Material>,
    /// Whether the mesh is known to bound a solid: closed (each edge, by vertex position, is
    /// shared by two triangles of opposite winding), counter-clockwise seen from outside and
    /// not self-intersecting. Then, seen from outside, every triangle facing away from the
    /// camera is hidden behind the mesh's own front faces, and the rasteriser skips those
    /// triangles when the whole instance lies in front of its near plane. Set by
    /// [`Mesh::cuboid`] and by [`Mesh::lathe`] for simple profiles from axis to axis, kept by
    /// [`Mesh::merge`] when both meshes have it; `false` by default. Code that edits the
    /// vectors directly must clear it unless it keeps those properties.
    pub closed: bool,
}

/// The six faces of an axis-aligned box, in the order [`Mesh::cuboid_with_uv_rects`] takes
/// their texture rectangles.
pub const BOX_FACES: [&str; 6] = ["+x", "-x", "+y", "-y", "+z", "-z"];

impl Mesh {
    /// An empty mesh.
    pub fn new() -> Self {
        Mesh::default()
    }

    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// Number of vertices.
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    /// Adds a material and returns its index.
    pub fn add_material(&mut self, material: Material) -> u16 {
        self.materials.push(material);
        (self.materials.len() - 1) as u16
    }

    fn push_vertex(&mut self, p: [f32; 3], n: [f32; 3], uv: [f32; 2]) -> u32 {
        self.positions.push(p);
        self.normals.push(n);
        self.uvs.push(uv);
        (self.positions.len() - 1) as u32
    }

    fn push_triangle(&mut self, t: [u32; 3], material: u16) {
        self.triangles.push(t);
        self.triangle_material.push(material);
    }

    /// An axis-aligned box of edge lengths `size_m` centred on the origin, each face mapped to
    /// the whole texture (`(0,0)`–`(1,1)`).
    pub fn cuboid(size_m: [f32; 3], material: Material) -> Self {
        Mesh::cuboid_with_uv_rects(size_m, material, [[0.0, 0.0, 1.0, 1.0]; 6])
    }

    /// An axis-aligned box centred on the origin whose faces (in [`BOX_FACES`] order) map to the
    /// texture rectangles `[u0, v0, u1, v1]`. Seen from outside, each face's `u` runs left to
    /// right and `v` bottom to top; the ±x and ±y faces are upright (`v` along +z), the ±z faces
    /// have `u` along +x (+z) or +x (−z, seen from below).
    pub fn cuboid_with_uv_rects(
        size_m: [f32; 3],
        material: Material,
        uv_rects: [[f32; 4]; 6],
    ) -> Self {
        let mut mesh = Mesh::new();
        let m = mesh.add_material(material);
        let h = [size_m[0] / 2.0, size_m[1] / 2.0, size_m[2] / 2.0];
        // For each face: outward normal, the "right" (u) axis and the "up" (v) axis seen from
        // outside. right × up = normal, so the quad winds counter-clockwise from outside.
        let faces: [([f32; 3], [f32; 3], [f32; 3]); 6] = [
            ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
            ([-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]),
            ([0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
            ([0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
            ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
            ([0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]),
        ];
        for (f, (n, r, u)) in faces.iter().enumerate() {
            let [u0, v0, u1, v1] = uv_rects[f];
            let corner = |sr: f32, su: f32| {
                let mut p = [0.0f32; 3];
                for k in 0..3 {
                    p[k] = (n[k] + sr * r[k] + su * u[k]) * h[k];
                }
                p
            };
            let a = mesh.push_vertex(corner(-1.0, -1.0), *n, [u0, v0]);
            let b = mesh.push_vertex(corner(1.0, -1.0), *n, [u1, v0]);
            let c = mesh.push_vertex(corner(1.0, 1.0), *n, [u1, v1]);
            let d = mesh.push_vertex(corner(-1.0, 1.0), *n, [u0, v1]);
            mesh.push_triangle([a, b, c], m);
            mesh.push_triangle([a, c, d], m);
        }
        // Shared corners are computed bit-identically above; a box with a non-positive or
        // non-finite edge would be inside out or degenerate.
        mesh.closed = size_m.iter().all(|&e| e.is_finite() && e > 0.0);
        mesh
    }

    /// A surface of revolution about the object z axis: the polyline `profile` of `(r, z)`
    /// points (metres, `r >= 0`) swept through `segments` steps of a full turn.
    ///
    /// Each profile segment becomes a band with its own normals, so profile corners stay sharp
    /// while the circumference is smooth. A profile that starts and ends on the axis (`r = 0`)
    /// gives a closed solid (cylinder, bottle, dumbbell); one whose last point equals its first
    /// gives a closed ring (a tube with a hole). Walk the profile so that the outside lies to
    /// the right of the direction of travel in the `(r, z)` plane (e.g. bottom centre → rim →
    /// top centre) for outward normals. `u` runs around, `v` along the profile's length.
    pub fn lathe(profile: &[(f32, f32)], segments: u32, material: Material) -> Self {
        let mut mesh = Mesh::new();
        let m = mesh.add_material(material);
        let segments = segments.max(3);
        if profile.len() < 2 {
            return mesh;
        }
        let mut length = vec![0.0f32; profile.len()];
        for i in 1..profile.len() {
            let (dr, dz) = (
                profile[i].0 - profile[i - 1].0,
                profile[i].1 - profile[i - 1].1,
            );
            length[i] = length[i - 1] + (dr * dr + dz * dz).sqrt();
        }
        let total = length[profile.len() - 1].max(1e-12);
        for i in 0..profile.len() - 1 {
            let (r0, z0) = profile[i];
            let (r1, z1) = profile[i + 1];
            let (dr, dz) = (r1 - r0, z1 - z0);
            let len = (dr * dr + dz * dz).sqrt();
            if len <= 0.0 {
                continue;
            }
            // Outward normal in the (r, z) plane: travel direction rotated clockwise.
            let (nr, nz) = (dz / len, -dr / len);
            let base = mesh.positions.len() as u32;
            for k in 0..=segments {
                let (s, c) = ring_angle(k, segments);
                let n = [nr * c, nr * s, nz];
                let u = k as f32 / segments as f32;
                mesh.push_vertex(ring_point(r0, z0, k, segments), n, [u, length[i] / total]);
                mesh.push_vertex(
                    ring_point(r1, z1, k, segments),
                    n,
                    [u, length[i + 1] / total],
                );
            }
            for k in 0..segments {
                let a0 = base + 2 * k;
                let a1 = a0 + 1;
                let b0 = a0 + 2;
                let b1 = a0 + 3;
                // Quad a0 (ring i, angle k), b0 (ring i, k+1), b1 (ring i+1, k+1), a1.
                if r0 > 0.0 {
                    mesh.push_triangle([a0, b0, b1], m);
                }
                if r1 > 0.0 {
                    mesh.push_triangle([a0, b1, a1], m);
                }
            }
        }
        mesh.closed =
            profile_bounds_solid(profile) && mesh.edges_pair_up() && mesh.signed_volume_m3() > 0.0;
        mesh
    }

    /// Whether every directed edge `a → b` (by vertex position) has as many partners `b → a`,
    /// i.e. the surface is closed and consistently wound. False for invalid indices.
    fn edges_pair_up(&self) -> bool {
        use std::collections::HashMap;
        // -0.0 and 0.0 are the same position.
        let key = |p: [f32; 3]| p.map(|v| (v + 0.0).to_bits());
        let mut edges: HashMap<([u32; 3], [u32; 3]), i64> = HashMap::new();
        for t in &self.triangles {
            let Some(v) = t
                .iter()
                .map(|&i| self.positions.get(i as usize).copied().map(key))
                .collect::<Option<Vec<_>>>()
            else {
                return false;
            };
            for k in 0..3 {
                let (a, b) = (v[k], v[(k + 1) % 3]);
                if a == b {
                    continue;
                }
                // Count a → b as +1 under the key (min, max) oriented one way, −1 the other.
                if a < b {
                    *edges.entry((a, b)).or_default() += 1;
                } else {
                    *edges.entry((b, a)).or_default() -= 1;
                }
            }
        }
        edges.values().all(|&n| n == 0)
    }

    /// Signed enclosed volume in m³ (divergence theorem); positive for a closed mesh wound
    /// counter-clockwise seen from outside.
    fn signed_volume_m3(&self) -> f64 {
        let mut vol = 0.0f64;
        for t in &self.triangles {
            let v = t.map(|i| {
                self.positions
                    .get(i as usize)
                    .copied()
                    .unwrap_or([0.0; 3])
                    .map(f64::from)
            });
            vol += v[0][0] * (v[1][1] * v[2][2] - v[1][2] * v[2][1])
                - v[0][1] * (v[1][0] * v[2][2] - v[1][2] * v[2][0])
                + v[0][2] * (v[1][0] * v[2][1] - v[1][1] * v[2][0]);
        }
        vol / 6.0
    }

    /// A flat disk of `radius_m` in the plane `z = z_m` facing +z, with planar texture
    /// coordinates: the square `[-radius, radius]²` maps onto the whole texture (`u` along +x,
    /// `v` along +y). Its rim vertices coincide with those of [`Mesh::lathe`] at the same
    /// radius, height and `segments`, so the two join without a crack.
    pub fn disk_planar(radius_m: f32, z_m: f32, segments: u32, material: Material) -> Self {
        let mut mesh = Mesh::new();
        let m = mesh.add_material(material);
        let segments = segments.max(3);
        let n = [0.0, 0.0, 1.0];
        let centre = mesh.push_vertex([0.0, 0.0, z_m], n, [0.5, 0.5]);
        let uv = |p: [f32; 3]| [0.5 + p[0] / (2.0 * radius_m), 0.5 + p[1] / (2.0 * radius_m)];
        for k in 0..segments {
            let p = ring_point(radius_m, z_m, k, segments);
            mesh.push_vertex(p, n, uv(p));
        }
        for k in 0..segments {
            let a = centre + 1 + k;
            let b = centre + 1 + (k + 1) % segments;
            mesh.push_triangle([centre, a, b], m);
        }
        mesh
    }

    /// Appends `other` transformed by `this_from_other` (positions and normals), keeping its
    /// materials.
    pub fn merge(&mut self, other: &Mesh, this_from_other: &Pose) {
        // Rigid motions keep a solid a solid; an empty mesh adds nothing.
        self.closed = (self.closed || self.triangles.is_empty()) && other.closed;
        let vertex_offset = self.positions.len() as u32;
        let material_offset = self.materials.len() as u16;
        self.materials.extend(other.materials.iter().cloned());
        for (p, n) in other.positions.iter().zip(&other.normals) {
            let q =
                this_from_other * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let m = this_from_other.rotation
                * Vector3::new(f64::from(n[0]), f64::from(n[1]), f64::from(n[2]));
            self.positions.push([q.x as f32, q.y as f32, q.z as f32]);
            self.normals.push([m.x as f32, m.y as f32, m.z as f32]);
        }
        self.uvs.extend_from_slice(&other.uvs);
        for (t, &mat) in other.triangles.iter().zip(&other.triangle_material) {
            self.triangles.push([
                t[0] + vertex_offset,
                t[1] + vertex_offset,
                t[2] + vertex_offset,
            ]);
            self.triangle_material.push(mat + material_offset);
        }
    }

    /// The mesh merged with `other` under `this_from_other` (builder style).
    pub fn with(mut self, other: &Mesh, this_from_other: &Pose) -> Self {
        self.merge(other, this_from_other);
        self
    }

    /// Axis-aligned bounding box `(min, max)` of the vertices; `None` for an empty mesh.
    pub fn bounding_box(&self) -> Option<([f32; 3], [f32; 3])> {
        let first = *self.positions.first()?;
        let (mut lo, mut hi) = (first, first);
        for p in &self.positions {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        Some((lo, hi))
    }

    /// Moves the vertices by `offset_m`.
    pub fn translate(&mut self, offset_m: [f32; 3]) {
        for p in &mut self.positions {
            for k in 0..3 {
                p[k] += offset_m[k];
            }
        }
    }

    /// Scales the vertices uniformly about the origin by `factor` (> 0).
    pub fn scale(&mut self, factor: f32) {
        // A non-positive factor turns the mesh inside out or flattens it.
        self.closed &= factor > 0.0;
        for p in &mut self.positions {
            for v in p.iter_mut() {
                *v *= factor;
            }
        }
    }

    /// Moves the mesh so that its bounding-box centre is the origin (the object-frame
    /// convention of [`super::objects::SimObject`]) and returns the offset applied.
    pub fn centre_on_bounding_box(&mut self) -> [f32; 3] {
        let Some((lo, hi)) = self.bounding_box() else {
            return [0.0; 3];
        };
        let offset = [
            -(lo[0] + hi[0]) / 2.0,
            -(lo[1] + hi[1]) / 2.0,
            -(lo[2] + hi[2]) / 2.0,
        ];
        self.translate(offset);
        offset
    }

    /// Replaces the normals by smooth area-weighted vertex normals (for meshes loaded without
    /// normals).
    pub fn compute_vertex_normals(&mut self) {
        let mut acc = vec![[0.0f32; 3]; self.positions.len()];
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| self.positions[i as usize]);
            let e1 = sub(b, a);
            let e2 = sub(c, a);
            let n = cross(e1, e2); // length = 2 × area: area weighting
            for &i in t {
                for k in 0..3 {
                    acc[i as usize][k] += n[k];
                }
            }
        }
        self.normals = acc
            .into_iter()
            .map(|n| {
                let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if l > 0.0 {
                    [n[0] / l, n[1] / l, n[2] / l]
                } else {
                    [0.0, 0.0, 1.0]
                }
            })
            .collect();
    }

    /// Checks the mesh: consistent array lengths, indices in range, finite numbers, material
    /// indices in range, at least one triangle. `name` (file or object) appears in the error.
    pub fn validate(&self, name: &str) -> Result<()> {
        let bad = |reason: String| HalError::invalid(format!("mesh `{name}`"), reason);
        if self.triangles.is_empty() {
            return Err(bad("empty mesh (no triangles)".into()));
        }
        let n = self.positions.len();
        if self.normals.len() != n || self.uvs.len() != n {
            return Err(bad(format!(
                "{} positions but {} normals and {} uvs",
                n,
                self.normals.len(),
                self.uvs.len()
            )));
        }
        if self.triangle_material.len() != self.triangles.len() {
            return Err(bad(format!(
                "{} triangles but {} triangle materials",
                self.triangles.len(),
                self.triangle_material.len()
            )));
        }
        if let Some(i) = self
            .positions
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            return Err(bad(format!("vertex {i} has a non-finite position")));
        }
        if let Some(i) = self
            .normals
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            return Err(bad(format!("vertex {i} has a non-finite normal")));
        }
        if let Some(i) = self
            .uvs
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            return Err(bad(format!(
                "vertex {i} has non-finite texture coordinates"
            )));
        }
        for (t, tri) in self.triangles.iter().enumerate() {
            if let Some(&i) = tri.iter().find(|&&i| i as usize >= n) {
                return Err(bad(format!(
                    "triangle {t} refers to vertex {i}, but there are only {n} vertices"
                )));
            }
        }
        if let Some((t, &m)) = self
            .triangle_material
            .iter()
            .enumerate()
            .find(|(_, &m)| m as usize >= self.materials.len())
        {
            return Err(bad(format!(
                "triangle {t} uses material {m}, but there are only {} materials",
                self.materials.len()
            )));
        }
        for (i, m) in self.materials.iter().enumerate() {
            if m.colour.iter().any(|c| !c.is_finite() || *c < 0.0) {
                return Err(bad(format!("material {i} has colour {:?}", m.colour)));
            }
            if let Some(t) = &m.texture {
                if t.width() == 0 || t.height() == 0 {
                    return Err(bad(format!("material {i} has an empty texture")));
                }
            }
        }
        Ok(())
    }
}

/// `(sin, cos)` of the `k`-th of `segments` steps around a full turn, exact at the quarter
/// turns and periodic in `k` (so the seam closes exactly).
fn ring_angle(k: u32, segments: u32) -> (f32, f32) {
    let k = k % segments;
    let a = std::f64::consts::TAU * f64::from(k) / f64::from(segments);
    let (s, c) = a.sin_cos();
    (s as f32, c as f32)
}

/// Whether a [`Mesh::lathe`] profile sweeps out a solid without self-intersections: it starts
/// and ends on the axis, keeps `r >= 0`, and its segments neither cross nor touch except at
/// the points they share with their neighbours (no fold-backs either). Orientation is checked
/// separately (signed volume).
fn profile_bounds_solid(profile: &[(f32, f32)]) -> bool {
    let pts: Vec<[f64; 2]> = profile
        .iter()
        .map(|&(r, z)| [f64::from(r), f64::from(z)])
        .collect();
    if pts.len() < 3
        || pts
            .iter()
            .any(|p| !(p[0] >= 0.0 && p[0].is_finite() && p[1].is_finite()))
        || pts[0][0] != 0.0
        || pts[pts.len() - 1][0] != 0.0
    {
        return false;
    }
    // Segments, zero-length ones dropped (the lathe skips them too).
    let mut seg: Vec<([f64; 2], [f64; 2])> = Vec::new();
    for w in pts.windows(2) {
        if w[0] != w[1] {
            seg.push((w[0], w[1]));
        }
    }
    let orient = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
        (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    };
    let on_segment = |a: [f64; 2], b: [f64; 2], p: [f64; 2]| {
        orient(a, b, p) == 0.0
            && p[0] >= a[0].min(b[0])
            && p[0] <= a[0].max(b[0])
            && p[1] >= a[1].min(b[1])
            && p[1] <= a[1].max(b[1])
    };
    let touch = |(a, b): ([f64; 2], [f64; 2]), (c, d): ([f64; 2], [f64; 2])| {
        let (o1, o2, o3, o4) = (
            orient(a, b, c),
            orient(a, b, d),
            orient(c, d, a),
            orient(c, d, b),
        );
        (o1 * o2 < 0.0 && o3 * o4 < 0.0)
            || on_segment(a, b, c)
            || on_segment(a, b, d)
            || on_segment(c, d, a)
            || on_segment(c, d, b)
    };
    for i in 0..seg.len() {
        if i + 1 < seg.len() {
            // Neighbours share a point; they must not run back over each other.
            let (a, b) = seg[i];
            let c = seg[i + 1].1;
            let back = (b[0] - a[0]) * (c[0] - b[0]) + (b[1] - a[1]) * (c[1] - b[1]);
            if orient(a, b, c) == 0.0 && back < 0.0 {
                return false;
            }
        }
        for j in i + 2..seg.len() {
            if touch(seg[i], seg[j]) {
                return false;
            }
        }
    }
    true
}

/// The point at radius `r`, height `z` and the `k`-th ring angle; every builder computes rims
/// through this one function so shared rims are bit-identical.
fn ring_point(r: f32, z: f32, k: u32, segments: u32) -> [f32; 3] {
    let (s, c) = ring_angle(k, segments);
    [r * c, r * s, z]
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// One placed copy of a mesh in a scene.
#[derive(Debug, Clone)]
pub struct Instance {
    /// The shared mesh.
    pub mesh: Arc<Mesh>,
    /// Where the mesh's object frame sits in the world.
    pub world_from_object: Pose,
    /// Written to [`super::raster::RenderOutput::instance`]; 0 is reserved for "nothing".
    pub instance_id: u16,
    /// Written to [`super::raster::RenderOutput::label`] (see [`super::scene`] for the scheme).
    pub label: u8,
}

/// Everything the rasteriser needs besides the camera.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The placed meshes.
    pub instances: Vec<Instance>,
    /// The point light (the rig's LED panel) in world coordinates, metres.
    pub light_position_world: [f64; 3],
    /// Irradiance of the light at 1 m, as a fraction of full white (inverse-square falloff).
    pub light_intensity: f32,
    /// Ambient light as a fraction of full white.
    pub ambient: f32,
    /// sRGB colour of pixels where nothing is hit.
    pub background: [u8; 3],
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Twice the signed volume enclosed (divergence theorem); also checks that every edge is
    /// used by exactly two triangles in opposite directions (closed, consistently wound) when
    /// positions are welded.
    fn closed_volume(mesh: &Mesh) -> (f64, bool) {
        use std::collections::HashMap;
        let key = |p: [f32; 3]| {
            (
                (p[0] + 0.0).to_bits(),
                (p[1] + 0.0).to_bits(),
                (p[2] + 0.0).to_bits(),
            )
        };
        let mut weld: HashMap<(u32, u32, u32), usize> = HashMap::new();
        let ids: Vec<usize> = mesh
            .positions
            .iter()
            .map(|&p| {
                let n = weld.len();
                *weld.entry(key(p)).or_insert(n)
            })
            .collect();
        let mut edges: HashMap<(usize, usize), i32> = HashMap::new();
        let mut vol = 0.0f64;
        for t in &mesh.triangles {
            let v = t.map(|i| mesh.positions[i as usize].map(f64::from));
            vol += (v[0][0] * (v[1][1] * v[2][2] - v[1][2] * v[2][1])
                - v[0][1] * (v[1][0] * v[2][2] - v[1][2] * v[2][0])
                + v[0][2] * (v[1][0] * v[2][1] - v[1][1] * v[2][0]))
                / 6.0;
            for k in 0..3 {
                let a = ids[t[k] as usize];
                let b = ids[t[(k + 1) % 3] as usize];
                *edges.entry((a, b)).or_default() += 1;
            }
        }
        let closed = edges
            .iter()
            .all(|(&(a, b), &n)| n == 1 && edges.get(&(b, a)) == Some(&1));
        (vol, closed)
    }

    #[test]
    fn cuboid_is_closed_with_its_volume() {
        let m = Mesh::cuboid([0.1, 0.2, 0.3], Material::matte([0.5; 3]));
        m.validate("cube").unwrap();
        assert_eq!(m.triangle_count(), 12);
        let (vol, closed) = closed_volume(&m);
        assert!(closed);
        assert!((vol - 0.006).abs() < 1e-7, "{vol}");
    }

    #[test]
    fn lathe_cylinder_and_tube_are_closed() {
        let (r, h) = (0.05f32, 0.1f32);
        let cyl = Mesh::lathe(
            &[(0.0, 0.0), (r, 0.0), (r, h), (0.0, h)],
            64,
            Material::matte([1.0; 3]),
        );
        cyl.validate("cyl").unwrap();
        let (vol, closed) = closed_volume(&cyl);
        assert!(closed);
        let polygon_area = 0.5 * 64.0 * (r as f64).powi(2) * (std::f64::consts::TAU / 64.0).sin();
        assert!((vol - polygon_area * h as f64).abs() < 1e-8, "{vol}");
        let tube = Mesh::lathe(
            &[(0.02, 0.0), (0.05, 0.0), (0.05, h), (0.02, h), (0.02, 0.0)],
            48,
            Material::matte([1.0; 3]),
        );
        let (vol, closed) = closed_volume(&tube);
        assert!(closed);
        assert!(vol > 0.0);
    }

    /// `closed` is set only where the builder guarantees a solid, and the guarantee holds.
    #[test]
    fn closed_flag_marks_solids_only() {
        let m = Material::matte([0.5; 3]);
        let cube = Mesh::cuboid([0.1, 0.2, 0.3], m.clone());
        assert!(cube.closed && closed_volume(&cube).1);
        assert!(!Mesh::cuboid([0.1, -0.2, 0.3], m.clone()).closed);
        let bottle = [
            (0.0, 0.0),
            (0.05, 0.0),
            (0.05, 0.1),
            (0.02, 0.14),
            (0.0, 0.14),
        ];
        let solid = Mesh::lathe(&bottle, 24, m.clone());
        let (vol, closed) = closed_volume(&solid);
        assert!(solid.closed && closed && vol > 0.0);
        // Walked the wrong way: closed but inside out.
        let reversed: Vec<_> = bottle.iter().rev().copied().collect();
        let inside_out = Mesh::lathe(&reversed, 24, m.clone());
        assert!(closed_volume(&inside_out).1 && !inside_out.closed);
        // Open profile, self-intersecting profile, fold-back, ring: not marked.
        assert!(!Mesh::lathe(&[(0.0, 0.0), (0.05, 0.0), (0.05, 0.1)], 24, m.clone()).closed);
        let crossing = [
            (0.0, 0.0),
            (0.05, 0.0),
            (0.01, 0.1),
            (0.06, 0.1),
            (0.0, 0.05),
        ];
        assert!(!Mesh::lathe(&crossing, 24, m.clone()).closed);
        let fold = [
            (0.0, 0.0),
            (0.05, 0.0),
            (0.05, 0.1),
            (0.05, 0.05),
            (0.0, 0.05),
        ];
        assert!(!Mesh::lathe(&fold, 24, m.clone()).closed);
        let tube = [
            (0.02, 0.0),
            (0.05, 0.0),
            (0.05, 0.1),
            (0.02, 0.1),
            (0.02, 0.0),
        ];
        assert!(!Mesh::lathe(&tube, 24, m.clone()).closed);
        assert!(!Mesh::disk_planar(0.1, 0.0, 24, m.clone()).closed);
        assert!(!Mesh::new().closed);
        // Merging keeps it only when both are solids; mirroring or flattening drops it.
        let pose = nalgebra::Isometry3::translation(0.3, 0.0, 0.0);
        let both = Mesh::new()
            .with(&cube, &pose)
            .with(&solid, &Pose::identity());
        assert!(both.closed && closed_volume(&both).1);
        assert!(
            !both
                .clone()
                .with(&Mesh::disk_planar(0.1, 0.0, 8, m), &pose)
                .closed
        );
        let mut scaled = solid.clone();
        scaled.scale(2.0);
        assert!(scaled.closed);
        scaled.scale(-1.0);
        assert!(!scaled.closed);
    }

    #[test]
    fn disk_rim_matches_lathe_rim() {
        let disk = Mesh::disk_planar(0.2, 0.0, 32, Material::matte([1.0; 3]));
        let side = Mesh::lathe(
            &[(0.0, -0.05), (0.2, -0.05), (0.2, 0.0)],
            32,
            Material::matte([1.0; 3]),
        );
        let merged = disk.with(&side, &Pose::identity());
        let (vol, closed) = closed_volume(&merged);
        assert!(closed, "disk + open cylinder should close");
        assert!(vol > 0.0);
    }

    #[test]
    fn validate_names_the_fault() {
        let mut m = Mesh::cuboid([0.1; 3], Material::matte([0.5; 3]));
        m.triangles[3][1] = 99;
        let e = m.validate("thing.obj").unwrap_err().to_string();
        assert!(e.contains("thing.obj") && e.contains("triangle 3"), "{e}");
        let mut m = Mesh::cuboid([0.1; 3], Material::matte([0.5; 3]));
        m.positions[0][0] = f32::NAN;
        assert!(m
            .validate("x")
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
        assert!(Mesh::new()
            .validate("e")
            .unwrap_err()
            .to_string()
            .contains("empty"));
    }

    proptest! {
        #[test]
        fn merge_transforms_bounding_box(x in -1.0f64..1.0, y in -1.0f64..1.0, z in -1.0f64..1.0, yaw in -3.0f64..3.0) {
            let cube = Mesh::cuboid([0.1, 0.1, 0.1], Material::matte([0.5; 3]));
            let pose = nalgebra::Isometry3::new(Vector3::new(x, y, z), Vector3::new(0.0, 0.0, yaw));
            let mut m = Mesh::new();
            m.merge(&cube, &pose);
            let (lo, hi) = m.bounding_box().unwrap();
            let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, (lo[2] + hi[2]) / 2.0];
            prop_assert!((c[0] as f64 - x).abs() < 1e-5 && (c[1] as f64 - y).abs() < 1e-5 && (c[2] as f64 - z).abs() < 1e-5);
            prop_assert!(((hi[2] - lo[2]) - 0.1).abs() < 1e-5);
            for n in &m.normals {
                prop_assert!(((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() - 1.0).abs() < 1e-5);
            }
        }
    }
}
