//! 2-D affine maps between continuous pixel coordinates (pixel-corner origin: pixel `(i, j)`
//! covers `[i, i+1) × [j, j+1)`, its centre is `(i + 0.5, j + 0.5)`) and bilinear sampling.

use image::{GrayImage, RgbImage, RgbaImage};
use kreisel_hal::geometry::Intrinsics;

/// `p' = A·p + b`, stored as the rows `[a00, a01, b0]`, `[a10, a11, b1]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Affine2 {
    pub m: [[f64; 3]; 2],
}

impl Affine2 {
    pub const IDENTITY: Affine2 = Affine2 {
        m: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
    };

    pub fn translation(dx: f64, dy: f64) -> Self {
        Self {
            m: [[1.0, 0.0, dx], [0.0, 1.0, dy]],
        }
    }

    /// Uniform scale about the origin.
    pub fn scale(s: f64) -> Self {
        Self {
            m: [[s, 0.0, 0.0], [0.0, s, 0.0]],
        }
    }

    /// Rotation by `angle` (radians) about `(cx, cy)`; with `v` pointing down a positive angle
    /// turns the image clockwise on screen.
    pub fn rotation_about(angle: f64, cx: f64, cy: f64) -> Self {
        let (s, c) = angle.sin_cos();
        Self::translation(cx, cy)
            .then_after(&Self {
                m: [[c, -s, 0.0], [s, c, 0.0]],
            })
            .then_after(&Self::translation(-cx, -cy))
    }

    /// The image-plane map of turning the camera's view by `angle` about its optical axis:
    /// `K · Rz(angle) · K⁻¹`. A point `X` of the camera frame projected at `p` is projected at
    /// `in_plane(angle)·p` after `X ↦ Rz(angle)·X`. Affine for every pinhole `K` (no lens
    /// distortion is modelled here).
    pub fn in_plane(intrinsics: &Intrinsics, angle: f64) -> Self {
        let (s, c) = angle.sin_cos();
        let (fx, fy, cx, cy) = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy);
        // u' = fx·(c·(u−cx)/fx − s·(v−cy)/fy) + cx ; v' = fy·(s·(u−cx)/fx + c·(v−cy)/fy) + cy
        let a00 = c;
        let a01 = -s * fx / fy;
        let a10 = s * fy / fx;
        let a11 = c;
        Self {
            m: [
                [a00, a01, cx - a00 * cx - a01 * cy],
                [a10, a11, cy - a10 * cx - a11 * cy],
            ],
        }
    }

    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let m = &self.m;
        (
            m[0][0] * x + m[0][1] * y + m[0][2],
            m[1][0] * x + m[1][1] * y + m[1][2],
        )
    }

    /// `self ∘ other`: apply `other` first, then `self`.
    pub fn then_after(&self, other: &Affine2) -> Affine2 {
        let a = &self.m;
        let b = &other.m;
        Affine2 {
            m: [
                [
                    a[0][0] * b[0][0] + a[0][1] * b[1][0],
                    a[0][0] * b[0][1] + a[0][1] * b[1][1],
                    a[0][0] * b[0][2] + a[0][1] * b[1][2] + a[0][2],
                ],
                [
                    a[1][0] * b[0][0] + a[1][1] * b[1][0],
                    a[1][0] * b[0][1] + a[1][1] * b[1][1],
                    a[1][0] * b[0][2] + a[1][1] * b[1][2] + a[1][2],
                ],
            ],
        }
    }

    /// The inverse map (`None` if singular).
    pub fn inverse(&self) -> Option<Affine2> {
        let m = &self.m;
        let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
        if det.abs() < 1e-15 || !det.is_finite() {
            return None;
        }
        let i00 = m[1][1] / det;
        let i01 = -m[0][1] / det;
        let i10 = -m[1][0] / det;
        let i11 = m[0][0] / det;
        Some(Affine2 {
            m: [
                [i00, i01, -(i00 * m[0][2] + i01 * m[1][2])],
                [i10, i11, -(i10 * m[0][2] + i11 * m[1][2])],
            ],
        })
    }

    /// Bounding box `(x0, y0, x1, y1)` of the image of the rectangle `[x0, x1) × [y0, y1)`.
    pub fn bounds_of(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> (f64, f64, f64, f64) {
        let mut b = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (x, y) in [(x0, y0), (x1, y0), (x0, y1), (x1, y1)] {
            let (u, v) = self.apply(x, y);
            b = (b.0.min(u), b.1.min(v), b.2.max(u), b.3.max(v));
        }
        b
    }
}

/// The four taps of bilinear interpolation at continuous position `(x, y)`: pixel indices and
/// weights, taps outside `width × height` dropped (their weight is lost).
#[inline]
pub fn bilinear_taps(x: f64, y: f64, width: u32, height: u32) -> [(u32, u32, f32); 4] {
    let (fx, fy) = (x - 0.5, y - 0.5);
    let (x0, y0) = (fx.floor(), fy.floor());
    let (tx, ty) = ((fx - x0) as f32, (fy - y0) as f32);
    let mut out = [(0, 0, 0.0f32); 4];
    let taps = [
        (x0, y0, (1.0 - tx) * (1.0 - ty)),
        (x0 + 1.0, y0, tx * (1.0 - ty)),
        (x0, y0 + 1.0, (1.0 - tx) * ty),
        (x0 + 1.0, y0 + 1.0, tx * ty),
    ];
    for (o, (px, py, w)) in out.iter_mut().zip(taps) {
        if px >= 0.0 && py >= 0.0 && px < width as f64 && py < height as f64 {
            *o = (px as u32, py as u32, w);
        }
    }
    out
}

/// Bilinear sample of an RGBA cut-out at `(x, y)` with premultiplied alpha, so colour from
/// outside the mask never bleeds in: `(rgb, alpha)` with alpha in `0..=1` (0 outside).
#[inline]
pub fn sample_rgba(img: &RgbaImage, x: f64, y: f64) -> ([f32; 3], f32) {
    let mut acc = [0.0f32; 3];
    let mut alpha = 0.0f32;
    for (px, py, w) in bilinear_taps(x, y, img.width(), img.height()) {
        if w == 0.0 {
            continue;
        }
        let p = img.get_pixel(px, py);
        let a = w * p[3] as f32 / 255.0;
        alpha += a;
        acc[0] += a * p[0] as f32;
        acc[1] += a * p[1] as f32;
        acc[2] += a * p[2] as f32;
    }
    if alpha <= 1e-6 {
        return ([0.0; 3], 0.0);
    }
    ([acc[0] / alpha, acc[1] / alpha, acc[2] / alpha], alpha)
}

/// Bilinear sample of an RGB image at `(x, y)`, clamped to the border.
#[inline]
pub fn sample_rgb(img: &RgbImage, x: f64, y: f64) -> [f32; 3] {
    let cx = x.clamp(0.5, img.width() as f64 - 0.5);
    let cy = y.clamp(0.5, img.height() as f64 - 0.5);
    let mut acc = [0.0f32; 3];
    for (px, py, w) in bilinear_taps(cx, cy, img.width(), img.height()) {
        if w == 0.0 {
            continue;
        }
        let p = img.get_pixel(px, py);
        for c in 0..3 {
            acc[c] += w * p[c] as f32;
        }
    }
    acc
}

/// The pixel of `img` containing `(x, y)` (nearest neighbour), `None` outside.
#[inline]
pub fn nearest(x: f64, y: f64, width: u32, height: u32) -> Option<(u32, u32)> {
    if x < 0.0 || y < 0.0 || x >= width as f64 || y >= height as f64 {
        return None;
    }
    Some((x as u32, y as u32))
}

/// Nearest-neighbour sample of a grey (label) image, `None` outside.
#[inline]
pub fn sample_label(img: &GrayImage, x: f64, y: f64) -> Option<u8> {
    nearest(x, y, img.width(), img.height()).map(|(px, py)| img.get_pixel(px, py)[0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use kreisel_hal::geometry::{Intrinsics, Pose};
    use nalgebra::{Point3, UnitQuaternion, Vector3};

    #[test]
    fn inverse_and_composition_agree() {
        let a = Affine2::rotation_about(0.7, 100.0, 50.0)
            .then_after(&Affine2::scale(1.7))
            .then_after(&Affine2::translation(3.0, -4.0));
        let inv = a.inverse().unwrap();
        for (x, y) in [(0.0, 0.0), (12.5, 300.25), (-40.0, 7.0)] {
            let (u, v) = a.apply(x, y);
            let (bx, by) = inv.apply(u, v);
            assert!((bx - x).abs() < 1e-9 && (by - y).abs() < 1e-9);
        }
        let id = a.then_after(&inv);
        for r in 0..2 {
            for c in 0..3 {
                let e = if r == c { 1.0 } else { 0.0 };
                assert!((id.m[r][c] - e).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn in_plane_map_is_the_projection_of_a_turn_about_the_optical_axis() {
        let mut intr = Intrinsics::from_hfov(640, 480, 1.0);
        intr.fy *= 1.03; // non-square pixels too
        intr.cx += 4.0;
        let angle = 0.9;
        let h = Affine2::in_plane(&intr, angle);
        let turn = Pose::from_parts(
            nalgebra::Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle),
        );
        for p in [
            Point3::new(0.05, -0.02, 0.6),
            Point3::new(-0.1, 0.08, 0.9),
            Point3::new(0.0, 0.0, 0.4),
        ] {
            let (u, v) = intr.project(&p).unwrap();
            let (u2, v2) = intr.project(&(turn * p)).unwrap();
            let (hu, hv) = h.apply(u, v);
            assert!(
                (hu - u2).abs() < 1e-9 && (hv - v2).abs() < 1e-9,
                "{hu} {u2} {hv} {v2}"
            );
        }
    }

    #[test]
    fn premultiplied_sampling_ignores_colour_outside_the_mask() {
        let mut img = RgbaImage::new(2, 1);
        img.put_pixel(0, 0, image::Rgba([200, 100, 0, 255]));
        img.put_pixel(1, 0, image::Rgba([0, 0, 255, 0]));
        let (c, a) = sample_rgba(&img, 1.0, 0.5); // halfway between the two centres
        assert!((a - 0.5).abs() < 1e-6);
        assert!((c[0] - 200.0).abs() < 1e-3 && c[2].abs() < 1e-3);
        let (_, a) = sample_rgba(&img, 1.9, 0.5);
        assert!(a < 0.01);
    }
}
