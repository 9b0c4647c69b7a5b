//! Geometry shared by every crate: pinhole intrinsics with distortion, poses and their
//! conventions.
//!
//! Conventions (see `ARCHITECTURE.md`):
//! - metres and radians inside the code, degrees only at the edges;
//! - pixels: `u` right, `v` down, origin at the top-left corner of the top-left pixel, so the
//!   centre of pixel `(i, j)` is `(i + 0.5, j + 0.5)`;
//! - cameras look along `+z`, `x` right, `y` down (OpenCV);
//! - poses are [`Pose`] (`nalgebra::Isometry3<f64>`) named `<to>_from_<from>`: a
//!   `camera_from_object` maps object coordinates into camera coordinates;
//! - rotations as unit quaternions `(w, x, y, z)` with `w >= 0` ([`quaternion_wxyz`]).

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A rigid transform, named `<to>_from_<from>`.
pub type Pose = Isometry3<f64>;

/// Brown–Conrady lens distortion (OpenCV's `k1, k2, p1, p2, k3`). All zero for an ideal lens.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// True when every coefficient is zero.
    pub fn is_zero(&self) -> bool {
        *self == Distortion::default()
    }

    /// Applies the distortion to normalised image coordinates `(x/z, y/z)`.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        (xd, yd)
    }

    /// Inverts [`Distortion::distort`] by fixed-point iteration (converges for the mild
    /// distortion of the rig's lenses; 20 iterations reach < 1e-9 for |k| < 0.5).
    pub fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        if self.is_zero() {
            return (xd, yd);
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
            let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            x = (xd - dx) / radial;
            y = (yd - dy) / radial;
        }
        (x, y)
    }
}

/// Pinhole camera intrinsics for an image of `width × height` pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    /// Focal lengths in pixels.
    pub fx: f64,
    pub fy: f64,
    /// Principal point in pixels (pixel-corner origin).
    pub cx: f64,
    pub cy: f64,
    #[serde(default)]
    pub distortion: Distortion,
}

impl Intrinsics {
    /// Intrinsics of an ideal lens with the given horizontal field of view, principal point at
    /// the image centre and square pixels.
    pub fn from_hfov(width: u32, height: u32, hfov_rad: f64) -> Self {
        let fx = width as f64 / 2.0 / (hfov_rad / 2.0).tan();
        Intrinsics {
            width,
            height,
            fx,
            fy: fx,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            distortion: Distortion::default(),
        }
    }

    /// The same camera imaged at `width × height` (e.g. a DSLR rendered below its sensor
    /// resolution): focal lengths and principal point scale with the image.
    pub fn scaled_to(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Intrinsics {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            distortion: self.distortion,
        }
    }

    /// Checks that the numbers describe a usable camera; names the bad field.
    pub fn validate(&self) -> crate::Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(crate::HalError::invalid(
                "intrinsics.width/height",
                format!("image size {}×{} is empty", self.width, self.height),
            ));
        }
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(crate::HalError::invalid(
                    format!("intrinsics.{name}"),
                    format!("{v} is not a positive focal length"),
                ));
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(crate::HalError::invalid(
                    format!("intrinsics.{name}"),
                    format!("{v} is not finite"),
                ));
            }
        }
        Ok(())
    }

    /// Projects a point in camera coordinates to pixel coordinates, or `None` behind the camera.
    pub fn project(&self, p_camera: &Point3<f64>) -> Option<(f64, f64)> {
        if p_camera.z <= 1e-9 {
            return None;
        }
        let (x, y) = self
            .distortion
            .distort(p_camera.x / p_camera.z, p_camera.y / p_camera.z);
        Some((self.fx * x + self.cx, self.fy * y + self.cy))
    }

    /// Back-projects pixel `(u, v)` at depth `depth_m` (along the optical axis) to camera
    /// coordinates.
    pub fn backproject(&self, u: f64, v: f64, depth_m: f64) -> Point3<f64> {
        let (x, y) = self
            .distortion
            .undistort((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        Point3::new(x * depth_m, y * depth_m, depth_m)
    }

    /// True when `(u, v)` lies inside the image.
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= 0.0 && v >= 0.0 && u < self.width as f64 && v < self.height as f64
    }
}

/// The rotation of a pose as `(w, x, y, z)` with `w >= 0` (the sign convention of the project).
pub fn quaternion_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    let c = q.quaternion().coords; // nalgebra stores (x, y, z, w)
    let s = if c.w < 0.0 { -1.0 } else { 1.0 };
    [s * c.w, s * c.x, s * c.y, s * c.z]
}

/// The unit quaternion from `(w, x, y, z)`, normalised; `None` for a zero or non-finite input.
pub fn quaternion_from_wxyz(wxyz: [f64; 4]) -> Option<UnitQuaternion<f64>> {
    let q = nalgebra::Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]);
    let n = q.norm();
    if !(n.is_finite() && n > 1e-12) {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(q))
}

/// Rotation angle between two rotations in radians: `2·acos(|<q1, q2>|)`.
pub fn rotation_angle_between(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    let dot = a.quaternion().coords.dot(&b.quaternion().coords).abs();
    2.0 * dot.min(1.0).acos()
}

/// A pose as it is written to JSON: translation in metres and rotation `(w, x, y, z)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseRecord {
    pub translation_m: [f64; 3],
    pub rotation_wxyz: [f64; 4],
}

impl From<&Pose> for PoseRecord {
    fn from(p: &Pose) -> Self {
        let t = p.translation.vector;
        PoseRecord {
            translation_m: [t.x, t.y, t.z],
            rotation_wxyz: quaternion_wxyz(&p.rotation),
        }
    }
}

impl PoseRecord {
    /// The pose, or an error naming `field` when the quaternion is degenerate or a number is
    /// not finite.
    pub fn to_pose(&self, field: &str) -> crate::Result<Pose> {
        if self.translation_m.iter().any(|v| !v.is_finite()) {
            return Err(crate::HalError::invalid(
                format!("{field}.translation_m"),
                "not finite",
            ));
        }
        let q = quaternion_from_wxyz(self.rotation_wxyz).ok_or_else(|| {
            crate::HalError::invalid(format!("{field}.rotation_wxyz"), "not a rotation")
        })?;
        let [x, y, z] = self.translation_m;
        Ok(Isometry3::from_parts(Translation3::new(x, y, z), q))
    }
}

/// A camera pose `camera_from_world` for a camera at `eye` looking at `target`, with the image's
/// "up" (−y) as close to `up` as possible. Cameras look along +z with y down.
pub fn look_at(eye: &Point3<f64>, target: &Point3<f64>, up: &Vector3<f64>) -> Pose {
    let z = (target - eye).normalize();
    let x = z.cross(up).normalize(); // right
    let y = z.cross(&x); // down
    let world_from_camera_rot = nalgebra::Matrix3::from_columns(&[x, y, z]);
    let rot = UnitQuaternion::from_matrix(&world_from_camera_rot);
    let world_from_camera = Isometry3::from_parts(Translation3::from(eye.coords), rot);
    world_from_camera.inverse()
}

/// `base_from_turntable` for a platter angle: a rotation about the base's `z` axis (the
/// turntable axis, up), positive counter-clockwise seen from above; at angle 0 the turntable
/// frame coincides with the base frame.
pub fn base_from_turntable(angle_rad: f64) -> Pose {
    Isometry3::rotation(Vector3::z() * angle_rad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sr300() -> Intrinsics {
        Intrinsics {
            width: 640,
            height: 480,
            fx: 615.0,
            fy: 615.0,
            cx: 320.5,
            cy: 240.5,
            distortion: Distortion::default(),
        }
    }

    proptest! {
        #[test]
        fn project_backproject_roundtrip(u in 0.0f64..640.0, v in 0.0f64..480.0, z in 0.1f64..3.0,
                                         k1 in -0.2f64..0.2, p1 in -0.01f64..0.01) {
            let mut k = sr300();
            k.distortion.k1 = k1;
            k.distortion.p1 = p1;
            let p = k.backproject(u, v, z);
            let (u2, v2) = k.project(&p).unwrap();
            prop_assert!((u - u2).abs() < 1e-6 && (v - v2).abs() < 1e-6, "{u},{v} -> {u2},{v2}");
            prop_assert!((p.z - z).abs() < 1e-12);
        }

        #[test]
        fn quaternion_sign_convention(w in -1.0f64..1.0, x in -1.0f64..1.0, y in -1.0f64..1.0, z in -1.0f64..1.0) {
            prop_assume!(w * w + x * x + y * y + z * z > 1e-3);
            let q = quaternion_from_wxyz([w, x, y, z]).unwrap();
            let out = quaternion_wxyz(&q);
            prop_assert!(out[0] >= 0.0);
            let back = quaternion_from_wxyz(out).unwrap();
            prop_assert!(rotation_angle_between(&q, &back) < 1e-6);
        }
    }

    #[test]
    fn rotation_angle_matches_axis_angle() {
        let a = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3);
        let b = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3 + 0.25);
        assert!((rotation_angle_between(&a, &b) - 0.25).abs() < 1e-9);
        // q and -q are the same rotation.
        let neg = UnitQuaternion::new_unchecked(-*a.quaternion());
        assert!(rotation_angle_between(&a, &neg) < 1e-7);
    }

    #[test]
    fn look_at_puts_target_on_optical_axis() {
        let eye = Point3::new(0.5, -0.4, 0.3);
        let target = Point3::new(0.0, 0.0, 0.05);
        let camera_from_world = look_at(&eye, &target, &Vector3::z());
        let t = camera_from_world * target;
        assert!(t.x.abs() < 1e-9 && t.y.abs() < 1e-9 && t.z > 0.0);
        // A point above the target appears above the centre (smaller v, i.e. negative y).
        let above = camera_from_world * Point3::new(0.0, 0.0, 0.15);
        assert!(above.y < 0.0);
    }

    #[test]
    fn pose_record_roundtrip_and_errors() {
        let p = Isometry3::new(Vector3::new(0.1, -0.2, 0.7), Vector3::new(0.3, -0.1, 0.2));
        let r = PoseRecord::from(&p);
        let back = r.to_pose("x").unwrap();
        assert!((back.translation.vector - p.translation.vector).norm() < 1e-12);
        assert!(rotation_angle_between(&back.rotation, &p.rotation) < 1e-7);
        let bad = PoseRecord {
            translation_m: [0.0; 3],
            rotation_wxyz: [0.0; 4],
        };
        assert!(bad
            .to_pose("gt.camera_from_object")
            .unwrap_err()
            .to_string()
            .contains("gt.camera_from_object"));
    }
}
