//! The pose network's input and target encoding (thesis ch. 5, 7.1.5).
//!
//! Input: a square crop of `crop_px × crop_px` pixels of the camera image, centred on the
//! centre of the object's (visible) mask box, `crop_px` fixed per class so that the object's
//! largest view under any in-plane rotation fits ("expected size of the object") at the class's
//! reference distance (the captured views' median; a runtime seeing the object at depth `z`
//! scales the crop by `reference / z`), resized to the network's input size. Pixels outside the object's mask are pushed towards red
//! ([`push_towards_red`]) so the network sees which pixels the segmentation gave it.
//!
//! Target: the pixel of the object origin in the resized crop, scaled to `[-1, 1]`
//! ([`xy_to_unit`]), and the unit quaternion `(w, x, y, z)`, `w ≥ 0`, of `camera_from_object`'s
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
/// the sign of `w` is not meaningful). The input `image` is the red-pushed crop
/// ([`push_towards_red`] outside the object's mask) scaled to `kreisel.input`'s square size
/// and normalised as it says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseSpec {
    pub blocks: PoseBlocks,
    pub xy: XyScaling,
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
            o.model_points
                .validate()
                .map_err(|e| format!("objects[{i}] ({}).{e}", o.name))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
