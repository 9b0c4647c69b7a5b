//! The pose network's input and target encoding (thesis ch. 5, 7.1.5).
//!
//! Input: a square crop of `crop_px × crop_px` pixels of the camera image, centred on the
//! centre of the object's (visible) mask box, `crop_px` fixed per class so that the object's
//! largest view under any in-plane rotation fits ("expected size of the object") at the class's
//! reference distance (the captured views' median; a runtime seeing the object at depth `z`
//! scales the crop by `reference / z`), resized to the network's input size. Pixels outside the object's mask are pushed towards red
//! ([`push_towards_red`]) so the network sees which pixels the segmentation gave it, or
//! replaced by one colour ([`CropBackground::Flat`]: Kreisel's default since session 33, the
//! head then cannot learn a sample's surroundings by heart).
//!
//! Target: the pixel of the object's point ([`PoseObject::point_m`]: its model's centre; the
//! origin in files before it) in the resized crop, scaled to `[-1, 1]` ([`xy_to_unit`]), and the unit quaternion `(w, x, y, z)`, `w ≥ 0`, of `camera_from_object`'s
//! rotation (canonicalised over the object's symmetry by the trainer). Depth is not predicted:
//! the runtime takes it from the depth image along the ray through the predicted pixel.
//!
//! A pose file's `kreisel.pose` metadata ([`PoseSpec`]) says how its output is laid out and
//! how each class is cropped.

use crate::symmetry::Symmetry;
use serde::{Deserialize, Serialize};

/// How far non-object pixels move towards pure red: `c' = c + s·(red − c)`.
pub const RED_SHIFT: f32 = 0.5;

/// A non-object pixel of a pose crop: moved [`RED_SHIFT`] of the way towards `(255, 0, 0)`,
/// rounded to nearest.
pub fn push_towards_red(rgb: [u8; 3]) -> [u8; 3] {
    let towards = |c: u8, target: f32| {
        let c = c as f32;
        (c + RED_SHIFT * (target - c)).round().clamp(0.0, 255.0) as u8
    };
    [
        towards(rgb[0], 255.0),
        towards(rgb[1], 0.0),
        towards(rgb[2], 0.0),
    ]
}

/// [`push_towards_red`] as a table per channel (`table[channel][value]`): the same values, for
/// code that pushes whole crops.
pub fn red_push_table() -> [[u8; 256]; 3] {
    let mut t = [[0u8; 256]; 3];
    for v in 0..=255u8 {
        let p = push_towards_red([v, v, v]);
        for c in 0..3 {
            t[c][usize::from(v)] = p[c];
        }
    }
    t
}

/// What a pose crop shows outside the object's mask ([`PoseSpec::background`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CropBackground {
    /// The frame's pixels [`push_towards_red`] (the thesis's crops; files written before the
    /// field existed).
    #[default]
    Pushed,
    /// One colour, [`FLAT_BACKGROUND`]: the net sees the mask's shape and nothing of what lies
    /// around it (neighbours in a heap, the bin, a synthetic sample's background photo).
    Flat,
}

impl CropBackground {
    pub fn is_pushed(&self) -> bool {
        *self == CropBackground::Pushed
    }

    /// A non-object pixel `rgb` as the crop shows it.
    pub fn pixel(self, rgb: [u8; 3]) -> [u8; 3] {
        match self {
            CropBackground::Pushed => push_towards_red(rgb),
            CropBackground::Flat => FLAT_BACKGROUND,
        }
    }

    /// [`CropBackground::pixel`] as a table per channel (`table[channel][value]`).
    pub fn table(self) -> [[u8; 256]; 3] {
        match self {
            CropBackground::Pushed => red_push_table(),
            CropBackground::Flat => FLAT_BACKGROUND.map(|c| [c; 256]),
        }
    }
}

/// The colour of [`CropBackground::Flat`]'s non-object pixels, and of every crop's pixels
/// beyond the frame: mid grey pushed towards red.
pub const FLAT_BACKGROUND: [u8; 3] = [192, 64, 64];

/// A pixel coordinate of a `size`-pixel crop (pixel-corner origin, `0..size`) as `[-1, 1]`.
pub fn xy_to_unit(px: f64, size: u32) -> f64 {
    2.0 * px / size as f64 - 1.0
}

/// The inverse of [`xy_to_unit`].
pub fn unit_to_xy(unit: f64, size: u32) -> f64 {
    (unit + 1.0) * size as f64 / 2.0
}

/// How the pose net's output lays out its blocks (thesis 5.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseBlocks {
    /// One block of 6 for every class.
    Single,
    /// One block of 6 per class (index = class id − 1); only the object's block is read.
    Multi,
}

/// How the output's `x, y` are scaled (thesis 7.1.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum XyScaling {
    /// `[-1, 1]` over the crop ([`xy_to_unit`]).
    Unit,
    /// Pixels of the net's input crop (`0 ..` its side).
    Pixels,
}

impl XyScaling {
    /// An output coordinate as `[-1, 1]` of the crop, for a net whose input is `input_px` wide.
    pub fn to_unit(self, value: f64, input_px: u32) -> f64 {
        match self {
            XyScaling::Unit => value,
            XyScaling::Pixels => xy_to_unit(value, input_px),
        }
    }

    /// A `[-1, 1]` coordinate as this scaling's target.
    pub fn from_unit(self, unit: f64, input_px: u32) -> f64 {
        match self {
            XyScaling::Unit => unit,
            XyScaling::Pixels => unit_to_xy(unit, input_px),
        }
    }
}

/// What the pose net knows of one class: how to crop it and what is indistinguishable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseObject {
    /// The class name (as in `kreisel.classes`).
    pub name: String,
    /// Side of the square crop in camera pixels at [`PoseObject::reference_distance_m`]: the
    /// object's largest view under any in-plane rotation fits.
    pub crop_px: f64,
    /// The distance the crop side refers to; seen at depth `z` the crop side is
    /// `crop_px · reference_distance_m / z`.
    pub reference_distance_m: f64,
    /// Camera intrinsics' focal length the crop sizes were measured with (pixels); a camera
    /// with focal length `f` scales the crop by `f / focal_px`.
    pub focal_px: f64,
    /// The object's symmetry (poses are reported up to it).
    #[serde(default, skip_serializing_if = "Symmetry::is_none")]
    pub symmetry: Symmetry,
    /// The object's diameter, metres (ADD(-S) thresholds).
    pub diameter_m: f64,
    /// A few hundred points of the object model with their normals (object frame), for the
    /// runtime's ICP refinement and ADD(-S); empty in files written before they travelled with
    /// the net.
    #[serde(default, skip_serializing_if = "ModelPoints::is_empty")]
    pub model_points: ModelPoints,
    /// The object-frame point (metres) whose pixel the net's `x, y` give: the centre of the
    /// model's bounding box, which lies on a symmetric object's axes (its origin, often at the
    /// base, need not: two poses that look alike would put the origin at two places). Files
    /// written before it existed locate the origin (`[0, 0, 0]`). The pose's translation is
    /// `t = p − R·point_m`, `p` the point's position from its pixel and depth.
    #[serde(default, skip_serializing_if = "is_origin")]
    pub point_m: [f64; 3],
}

fn is_origin(p: &[f64; 3]) -> bool {
    *p == [0.0; 3]
}

/// Points on an object model's surface with their outward unit normals, object frame.
/// Millimetres (rounded to 0.1 mm in the file) keep the JSON short.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelPoints {
    pub points_mm: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    /// 8-bit RGB per point as captured (empty: no colours). Tells apart poses that geometry
    /// alone cannot (a box turned end over end).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub colours_rgb: Vec<[u8; 3]>,
}

impl ModelPoints {
    /// Rounds `points_m` (metres) to 0.1 mm and the normals to 1e-4, as written.
    pub fn from_metres(points_m: &[[f64; 3]], normals: &[[f64; 3]]) -> Self {
        let round = |v: f64, step: f64| ((v / step).round() * step) as f32;
        ModelPoints {
            points_mm: points_m
                .iter()
                .map(|p| p.map(|v| round(v * 1e3, 0.1)))
                .collect(),
            normals: normals
                .iter()
                .map(|n| {
                    let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-12);
                    n.map(|v| round(v / l, 1e-4))
                })
                .collect(),
            colours_rgb: Vec::new(),
        }
    }

    /// The same with a colour per point.
    pub fn with_colours(mut self, colours_rgb: Vec<[u8; 3]>) -> Self {
        self.colours_rgb = colours_rgb;
        self
    }

    /// No points.
    pub fn is_empty(&self) -> bool {
        self.points_mm.is_empty()
    }

    /// The points in metres.
    pub fn points_m(&self) -> impl Iterator<Item = [f64; 3]> + '_ {
        self.points_mm
            .iter()
            .map(|p| p.map(|v| f64::from(v) * 1e-3))
    }

    /// As many normals as points, every value finite, normals of unit length (±1 %).
    pub fn validate(&self) -> Result<(), String> {
        if self.normals.len() != self.points_mm.len() {
            return Err(format!(
                "model_points: {} points but {} normals",
                self.points_mm.len(),
                self.normals.len()
            ));
        }
        if !self.colours_rgb.is_empty() && self.colours_rgb.len() != self.points_mm.len() {
            return Err(format!(
                "model_points: {} points but {} colours",
                self.points_mm.len(),
                self.colours_rgb.len()
            ));
        }
        if let Some(i) = self
            .points_mm
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            return Err(format!("model_points.points_mm[{i}] is not finite"));
        }
        if let Some(i) = self.normals.iter().position(|n| {
            let l = n.iter().map(|v| v * v).sum::<f32>().sqrt();
            !l.is_finite() || (l - 1.0).abs() > 0.01
        }) {
            return Err(format!("model_points.normals[{i}] is not a unit vector"));
        }
        Ok(())
    }
}

/// `kreisel.pose`: how to read a pose net's output (JSON in the file's metadata).
///
/// The output tensor `pose` is `1 × blocks × 6`: per block `x, y` of the object origin in the
/// crop (scaled as [`PoseSpec::xy`] says) and the unit quaternion `w, x, y, z` of
/// `camera_from_object`'s rotation (normalised in the graph; canonical over the symmetry, so
/// the sign of `w` is not meaningful). The input `image` is the crop, outside the object's
/// mask as [`PoseSpec::background`] says ([`push_towards_red`] or [`FLAT_BACKGROUND`]), scaled
/// to `kreisel.input`'s square size and normalised as it says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseSpec {
    pub blocks: PoseBlocks,
    pub xy: XyScaling,
    /// The crop is turned upright before the net ([`Upright`]): the input is the crop turned by
    /// `−φ` about its centre, `φ` the visible mask's [`MaskMoments::orientation`], and the
    /// output is in the turned crop (bring it back with [`Upright::origin_unit`] and
    /// [`Upright::rotation`]). Files written before it existed have none (`false`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub upright: bool,
    /// What the crop shows outside the object's mask. Files written before it existed have
    /// none (`pushed`).
    #[serde(default, skip_serializing_if = "CropBackground::is_pushed")]
    pub background: CropBackground,
    /// Index = class id − 1: every class of `kreisel.classes` but the background.
    pub objects: Vec<PoseObject>,
}

impl PoseSpec {
    /// Blocks in the output.
    pub fn block_count(&self) -> usize {
        match self.blocks {
            PoseBlocks::Single => 1,
            PoseBlocks::Multi => self.objects.len(),
        }
    }

    /// The output block of class `class_id` (≥ 1).
    pub fn block_of(&self, class_id: usize) -> usize {
        match self.blocks {
            PoseBlocks::Single => 0,
            PoseBlocks::Multi => class_id.saturating_sub(1),
        }
    }

    /// Checks the fields against the class names (background first); the error names the
    /// field.
    pub fn validate(&self, classes: &[String]) -> Result<(), String> {
        if self.objects.len() + 1 != classes.len() {
            return Err(format!(
                "objects: {} entries for {} classes besides the background",
                self.objects.len(),
                classes.len().saturating_sub(1)
            ));
        }
        for (i, o) in self.objects.iter().enumerate() {
            if o.name != classes[i + 1] {
                return Err(format!(
                    "objects[{i}].name: `{}` but class {} is `{}`",
                    o.name,
                    i + 1,
                    classes[i + 1]
                ));
            }
            let positive = |v: f64| v.is_finite() && v > 0.0;
            if !positive(o.crop_px)
                || !positive(o.reference_distance_m)
                || !positive(o.focal_px)
                || !positive(o.diameter_m)
            {
                return Err(format!(
                    "objects[{i}] ({}): crop_px, reference_distance_m, focal_px and diameter_m \
                     must be positive",
                    o.name
                ));
            }
            if !o.point_m.iter().all(|v| v.is_finite()) {
                return Err(format!("objects[{i}] ({}).point_m is not finite", o.name));
            }
            o.model_points
                .validate()
                .map_err(|e| format!("objects[{i}] ({}).{e}", o.name))?;
        }
        Ok(())
    }
}

/// Moments of a mask's pixels up to the third order, summed pixel by pixel around a reference
/// point (any point near the mask: it keeps the sums small); image axes, `x` right, `y` down.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MaskMoments {
    n: f64,
    s: [f64; 9],
}

impl MaskMoments {
    /// Adds the pixel whose centre is `(x, y)`, relative to the reference point.
    pub fn add(&mut self, x: f64, y: f64) {
        let (xx, yy, xy) = (x * x, y * y, x * y);
        self.n += 1.0;
        for (s, v) in self
            .s
            .iter_mut()
            .zip([x, y, xx, xy, yy, xx * x, xx * y, x * yy, yy * y])
        {
            *s += v;
        }
    }

    /// Pixels added.
    pub fn count(&self) -> f64 {
        self.n
    }

    /// The direction `φ` (radians, in `(−π, π]`; a positive angle turns `+x` towards `+y`) of
    /// the mask's major axis, pointing to the side the mask's third central moment along the
    /// axis is positive (its longer tail); `None` for fewer than three pixels. Equivariant:
    /// the mask turned by `a` about any point has orientation `φ + a`. Nearly round or nearly
    /// symmetric masks have an unstable orientation, which costs the net nothing but data (the
    /// turn is the same in training and at run time).
    pub fn orientation(&self) -> Option<f64> {
        if self.n < 3.0 {
            return None;
        }
        let n = self.n;
        let [sx, sy, sxx, sxy, syy, sxxx, sxxy, sxyy, syyy] = self.s.map(|v| v / n);
        let (mx, my) = (sx, sy);
        let m20 = sxx - mx * mx;
        let m02 = syy - my * my;
        let m11 = sxy - mx * my;
        let m30 = sxxx - 3.0 * mx * sxx + 2.0 * mx.powi(3);
        let m03 = syyy - 3.0 * my * syy + 2.0 * my.powi(3);
        let m21 = sxxy - 2.0 * mx * sxy - my * sxx + 2.0 * mx * mx * my;
        let m12 = sxyy - 2.0 * my * sxy - mx * syy + 2.0 * mx * my * my;
        let phi = 0.5 * (2.0 * m11).atan2(m20 - m02);
        let (c, s) = (phi.cos(), phi.sin());
        let skew =
            c.powi(3) * m30 + 3.0 * c * c * s * m21 + 3.0 * c * s * s * m12 + s.powi(3) * m03;
        let phi = if skew < 0.0 {
            phi + std::f64::consts::PI
        } else {
            phi
        };
        let phi = if phi > std::f64::consts::PI {
            phi - std::f64::consts::TAU
        } else {
            phi
        };
        phi.is_finite().then_some(phi)
    }
}

/// A crop turned upright ([`PoseSpec::upright`]): the net's input is the crop turned by `−φ`
/// about its centre, so the visible mask's [`MaskMoments::orientation`] points along `+x`; a
/// turned-crop pixel `q` shows the crop's pixel `c + R(φ)·(q − c)` (pixels that fall outside
/// the crop are mid grey pushed towards red). Turning the image about the optical axis by `−φ`
/// is the rotation `R_z(−φ)` of the camera frame (`x` right, `y` down, `z` forward), so the
/// targets in the turned crop are the origin's `[-1, 1]` coordinates turned by `−φ` and
/// `R_z(−φ)·camera_from_object`; the methods here go both ways.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Upright {
    /// `φ`, radians.
    pub angle: f64,
}

impl Upright {
    /// The turned crop's pixel `(qx, qy)` (relative to the crop's centre) as the crop's pixel
    /// (relative to the same centre).
    pub fn source_of(&self, qx: f64, qy: f64) -> (f64, f64) {
        self.sampler().source_of(qx, qy)
    }

    /// [`Upright::source_of`] with the sine and cosine taken once, for code that turns every
    /// pixel of a crop.
    pub fn sampler(&self) -> UprightSampler {
        let (s, c) = self.angle.sin_cos();
        UprightSampler { s, c }
    }

    /// `[-1, 1]` coordinates (centred on the crop) of the crop as those of the turned crop.
    pub fn to_turned(&self, unit: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.angle.sin_cos();
        [c * unit[0] + s * unit[1], -s * unit[0] + c * unit[1]]
    }

    /// `[-1, 1]` coordinates of the turned crop (the net's output) as those of the crop.
    pub fn origin_unit(&self, turned: [f64; 2]) -> [f64; 2] {
        let (x, y) = self.source_of(turned[0], turned[1]);
        [x, y]
    }

    /// `camera_from_object`'s rotation as the turned crop's target, `(w, x, y, z)`.
    pub fn to_turned_rotation(&self, wxyz: [f64; 4]) -> [f64; 4] {
        quaternion_times_z(-self.angle, wxyz)
    }

    /// The net's rotation in the turned crop, `(w, x, y, z)`, as `camera_from_object`'s.
    pub fn rotation(&self, turned_wxyz: [f64; 4]) -> [f64; 4] {
        quaternion_times_z(self.angle, turned_wxyz)
    }
}

/// An [`Upright`] turn's sine and cosine ([`Upright::sampler`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UprightSampler {
    s: f64,
    c: f64,
}

impl UprightSampler {
    /// [`Upright::source_of`].
    #[inline]
    pub fn source_of(&self, qx: f64, qy: f64) -> (f64, f64) {
        (self.c * qx - self.s * qy, self.s * qx + self.c * qy)
    }

    /// `(cos φ · v, sin φ · v)`: with `(cx, sx)` of `qx` and `(cy, sy)` of `qy`,
    /// [`UprightSampler::source_of`] is `(cx − sy, sx + cy)`, the same values, for loops that
    /// take a row's and a column's products once.
    #[inline]
    pub fn scaled(&self, v: f64) -> (f64, f64) {
        (self.c * v, self.s * v)
    }
}

/// `q_z(a) ⊗ q` for the turn `q_z(a)` about `+z` by `a` radians, quaternions `(w, x, y, z)`.
fn quaternion_times_z(a: f64, q: [f64; 4]) -> [f64; 4] {
    let (s, c) = (a / 2.0).sin_cos();
    let [w, x, y, z] = q;
    [c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w]
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Quaternion, UnitQuaternion, Vector3};

    fn moments(pixels: &[(f64, f64)]) -> MaskMoments {
        let mut m = MaskMoments::default();
        for &(x, y) in pixels {
            m.add(x, y);
        }
        m
    }

    /// An L-shaped mask: asymmetric, so its orientation is well defined.
    fn l_shape() -> Vec<(f64, f64)> {
        let mut p = Vec::new();
        for y in 0..8 {
            for x in 0..40 {
                p.push((f64::from(x) + 0.5, f64::from(y) + 0.5));
            }
        }
        for y in 8..20 {
            for x in 0..8 {
                p.push((f64::from(x) + 0.5, f64::from(y) + 0.5));
            }
        }
        p
    }

    #[test]
    fn the_orientation_turns_with_the_mask_and_ignores_the_reference_point() {
        let base = l_shape();
        let phi0 = moments(&base).orientation().unwrap();
        for a in [0.3f64, -1.2, 2.5, 3.0] {
            let (s, c) = a.sin_cos();
            for shift in [(0.0, 0.0), (-100.0, 37.0)] {
                let turned: Vec<(f64, f64)> = base
                    .iter()
                    .map(|&(x, y)| (c * x - s * y + shift.0, s * x + c * y + shift.1))
                    .collect();
                let phi = moments(&turned).orientation().unwrap();
                let d = (phi - phi0 - a).rem_euclid(std::f64::consts::TAU);
                let d = d.min(std::f64::consts::TAU - d);
                assert!(d < 1e-9, "turn {a}, shift {shift:?}: {phi} against {phi0}");
            }
        }
        // A bar along the diagonal, thicker towards +x +y: its tail points the other way.
        let mut bar = Vec::new();
        for k in 0..30 {
            let t = f64::from(k);
            bar.push((t, t));
            if k > 20 {
                bar.push((t + 1.0, t));
            }
        }
        let phi = moments(&bar).orientation().unwrap();
        assert!(
            (phi + 3.0 * std::f64::consts::FRAC_PI_4).abs() < 0.1,
            "{phi}"
        );
        assert_eq!(moments(&[(0.0, 0.0), (1.0, 1.0)]).orientation(), None);
    }

    #[test]
    fn upright_targets_are_the_turned_camera_and_come_back() {
        // A camera (fx = fy, principal point at the crop centre) sees a point; turning the image
        // by −φ about the centre moves its pixel where the camera turned by R_z(−φ) sees it.
        let f = 300.0;
        let r = UnitQuaternion::from_euler_angles(0.4, -0.7, 1.9);
        let t = Vector3::new(0.05, -0.03, 0.6);
        let project = |p: Vector3<f64>| (f * p.x / p.z, f * p.y / p.z);
        for angle in [0.0, 0.8, -2.2, 3.1] {
            let up = Upright { angle };
            let q = r.into_inner();
            let turned = up.to_turned_rotation([q.w, q.i, q.j, q.k]);
            let rt = UnitQuaternion::from_quaternion(Quaternion::new(
                turned[0], turned[1], turned[2], turned[3],
            ));
            let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -angle);
            for local in [[0.0, 0.0, 0.0], [0.03, 0.01, -0.02], [-0.02, 0.04, 0.01]] {
                let p = Point3::from(Vector3::from(local));
                let cam = r * p.coords + t;
                let (u, v) = project(cam);
                // where the turned crop shows it: the q with source_of(q) = (u, v)
                let back = Upright { angle: -angle }.source_of(u, v);
                let cam_turned = rt * p.coords + rz * t;
                let (ut, vt) = project(cam_turned);
                assert!((back.0 - ut).abs() < 1e-9 && (back.1 - vt).abs() < 1e-9);
                let (su, sv) = up.source_of(ut, vt);
                assert!((su - u).abs() < 1e-9 && (sv - v).abs() < 1e-9);
            }
            let unit = [0.3, -0.6];
            let there = up.to_turned(unit);
            let again = up.origin_unit(there);
            assert!((again[0] - unit[0]).abs() < 1e-12 && (again[1] - unit[1]).abs() < 1e-12);
            let q2 = up.rotation(turned);
            let d: f64 = q2
                .iter()
                .zip([q.w, q.i, q.j, q.k])
                .map(|(a, b)| (a - b).abs())
                .sum();
            assert!(d < 1e-12, "{q2:?}");
        }
    }

    #[test]
    fn red_push_table_is_push_towards_red() {
        let t = red_push_table();
        for r in (0..=255u8).step_by(3) {
            for g in (0..=255u8).step_by(5) {
                for b in (0..=255u8).step_by(7) {
                    let want = push_towards_red([r, g, b]);
                    let got = [
                        t[0][usize::from(r)],
                        t[1][usize::from(g)],
                        t[2][usize::from(b)],
                    ];
                    assert_eq!(got, want, "{r} {g} {b}");
                }
            }
        }
        assert_eq!(push_towards_red([0, 255, 255]), [128, 128, 128]);
    }

    #[test]
    fn crop_backgrounds_tables_are_their_pixels_and_flat_is_pushed_grey() {
        assert_eq!(FLAT_BACKGROUND, push_towards_red([128, 128, 128]));
        for bg in [CropBackground::Pushed, CropBackground::Flat] {
            let t = bg.table();
            for v in (0..=255u8).step_by(5) {
                let (r, g, b) = (v, v.wrapping_mul(7), v.wrapping_add(90));
                let got = [
                    t[0][usize::from(r)],
                    t[1][usize::from(g)],
                    t[2][usize::from(b)],
                ];
                assert_eq!(got, bg.pixel([r, g, b]), "{bg:?} {r} {g} {b}");
            }
        }
        assert_eq!(CropBackground::Flat.pixel([3, 200, 17]), FLAT_BACKGROUND);
        assert_eq!(
            serde_json::to_string(&CropBackground::Flat).unwrap(),
            "\"flat\""
        );
    }

    #[test]
    fn red_shift_halves_the_way_to_red() {
        assert_eq!(push_towards_red([0, 0, 0]), [128, 0, 0]);
        assert_eq!(push_towards_red([255, 255, 255]), [255, 128, 128]);
        assert_eq!(push_towards_red([255, 0, 0]), [255, 0, 0]);
        assert_eq!(push_towards_red([100, 50, 20]), [178, 25, 10]);
    }

    #[test]
    fn unit_coordinates_round_trip() {
        assert_eq!(xy_to_unit(0.0, 320), -1.0);
        assert_eq!(xy_to_unit(320.0, 320), 1.0);
        assert_eq!(xy_to_unit(160.0, 320), 0.0);
        for px in [0.0, 13.25, 160.0, 319.5] {
            assert!((unit_to_xy(xy_to_unit(px, 320), 320) - px).abs() < 1e-12);
        }
    }
}
