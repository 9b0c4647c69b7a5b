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

/// A pixel coordinate of a `size`-pixel crop (pixel-corner origin, `0..size`) as `[-1, 1]`.
pub fn xy_to_unit(px: f64, size: u32) -> f64 {
    2.0 * px / size as f64 - 1.0
}

/// The inverse of [`xy_to_unit`].
pub fn unit_to_xy(unit: f64, size: u32) -> f64 {
    (unit + 1.0) * size as f64 / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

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
