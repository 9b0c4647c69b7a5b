//! Alignment error against the simulator's ground truth (a yardstick only, never an input).
//!
//! With `T_s = turntable_from_object` of sequence `s` (from `truth.json`), a point `x` of the
//! object lies at `T_0·x` in sequence 0 and at `T_s·x` in sequence `s`, so the true
//! `seq0_from_seq_s = T_0 · T_s⁻¹`.
//!
//! Errors of an estimate `E` of it:
//! - **translation error** (mm): `|E·o_s − T_0·T_s⁻¹·o_s| = |E·o_s − o_0|` with `o_s` the
//!   object's origin (its bounding-box centre) in sequence `s`: how far the estimate puts the
//!   object's centre from where it is. A symmetry rotation of the object fixes its origin, so
//!   this is the same for every equivalent truth.
//! - **rotation error** (deg): the angle of `E_R⁻¹ · R_0 · R_s⁻¹`; for an object with a
//!   symmetry the minimum over the symmetry rotations `S` of the object
//!   (`E_R⁻¹ · R_0 · S · R_s⁻¹`, [`Symmetry::angle_between`]: in closed form over a
//!   continuous axis, over every element of the discrete group).
//! - **axis error** (deg, objects with a continuous symmetry axis only): the angle between
//!   the axis of sequence `s` mapped by the estimate (`E_R·R_s·a`) and by the truth (`R_0·a`),
//!   as directions, or as lines (at most 90°) when the symmetry flips the axis end over end.
//!   For a continuous symmetry this is the rotation error (the minimum over the rotations
//!   about the axis, and the flips, equals the angle between the mapped axes).

use kreisel_hal::geometry::Pose;
use kreisel_models::symmetry::Symmetry;
use nalgebra::{Unit, Vector3};
use serde::{Deserialize, Serialize};

/// The error of one `seq0_from_seq_s` against the truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthError {
    /// The sequence `s`.
    pub sequence: u32,
    /// Rotation error up to the object's symmetry, degrees.
    pub rotation_error_deg: f64,
    /// Error at the object's origin, millimetres.
    pub translation_error_mm: f64,
    /// Angle between the estimated and true symmetry axis, degrees (symmetric objects only).
    pub axis_error_deg: Option<f64>,
}

/// The error of `estimate` (`seq0_from_seq_s`) given the true placements
/// `turntable_from_object` of sequence 0 (`t0`) and of sequence `s` (`ts`).
pub fn alignment_error(
    sequence: u32,
    estimate: &Pose,
    t0: &Pose,
    ts: &Pose,
    symmetry: &Symmetry,
) -> TruthError {
    let o_s = ts.translation.vector;
    let o_0 = t0.translation.vector;
    let mapped = estimate * nalgebra::Point3::from(o_s);
    let translation_error_mm = (mapped.coords - o_0).norm() * 1e3;
    // min_S angle(E_R⁻¹·R_0·S·R_s⁻¹) = min_S angle((R_0·S)⁻¹·E_R·R_s).
    let rotation_rad = symmetry.angle_between(&t0.rotation, &(estimate.rotation * ts.rotation));
    let axis_error_deg = symmetry.continuous_axis().map(|a| {
        let deg = axis_angle_deg(estimate, t0, ts, &a);
        if symmetry.flips_axis() {
            deg.min(180.0 - deg)
        } else {
            deg
        }
    });
    TruthError {
        sequence,
        rotation_error_deg: rotation_rad.to_degrees(),
        translation_error_mm,
        axis_error_deg,
    }
}

fn axis_angle_deg(estimate: &Pose, t0: &Pose, ts: &Pose, a: &Unit<Vector3<f64>>) -> f64 {
    let est = estimate.rotation * (ts.rotation * a.into_inner());
    let tru = t0.rotation * a.into_inner();
    est.angle(&tru).to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use kreisel_models::symmetry::DiscreteGenerator;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    fn pose(axis: [f64; 3], angle_deg: f64, t: [f64; 3]) -> Pose {
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_axis_angle(
                &Unit::new_normalize(Vector3::from(axis)),
                angle_deg.to_radians(),
            ),
        )
    }

    #[test]
    fn the_true_transform_has_no_error_and_its_inverse_has() {
        let t0 = pose([0.0, 0.0, 1.0], 30.0, [0.01, -0.01, 0.05]);
        let ts = pose([1.0, 0.0, 0.2], 80.0, [-0.01, 0.005, 0.03]);
        let truth = t0 * ts.inverse();
        let e = alignment_error(1, &truth, &t0, &ts, &Symmetry::none());
        assert!(
            e.rotation_error_deg < 1e-4 && e.translation_error_mm < 1e-9,
            "{e:?}"
        );
        // The other direction (Ts · T0⁻¹) is wrong.
        let wrong = ts * t0.inverse();
        let e = alignment_error(1, &wrong, &t0, &ts, &Symmetry::none());
        assert!(e.rotation_error_deg > 10.0, "{e:?}");
    }

    #[test]
    fn a_known_perturbation_is_measured() {
        let t0 = pose([0.0, 0.0, 1.0], 10.0, [0.0, 0.0, 0.05]);
        let ts = pose([0.0, 1.0, 0.0], 90.0, [0.02, 0.0, 0.04]);
        // Turn by 3° about an axis through the object's centre in sequence 0, shift by 1.5 mm.
        let o0 = t0.translation.vector;
        let turn = Translation3::from(o0 + Vector3::new(0.0015, 0.0, 0.0))
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 3f64.to_radians())
            * Translation3::from(-o0);
        let estimate = turn * (t0 * ts.inverse());
        let e = alignment_error(2, &estimate, &t0, &ts, &Symmetry::none());
        assert!((e.rotation_error_deg - 3.0).abs() < 1e-9, "{e:?}");
        assert!((e.translation_error_mm - 1.5).abs() < 1e-9, "{e:?}");
    }

    #[test]
    fn symmetric_objects_are_measured_up_to_their_symmetry() {
        let t0 = pose([0.0, 0.0, 1.0], 10.0, [0.0, 0.0, 0.05]);
        let ts = pose([1.0, 0.0, 0.0], 90.0, [0.0, 0.0, 0.04]);
        let axis = [0.0, 0.0, 1.0];
        let spin = pose(axis, 77.0, [0.0, 0.0, 0.0]);
        let estimate = t0 * spin * ts.inverse();
        let asym = alignment_error(1, &estimate, &t0, &ts, &Symmetry::none());
        assert!((asym.rotation_error_deg - 77.0).abs() < 1e-6, "{asym:?}");
        let sym = alignment_error(1, &estimate, &t0, &ts, &Symmetry::continuous(axis).unwrap());
        assert!(sym.rotation_error_deg < 1e-4, "{sym:?}");
        assert!(sym.axis_error_deg.unwrap() < 1e-6);
        assert!(sym.translation_error_mm < 1e-9);
        // A tilt of the axis is not hidden by the symmetry.
        let tilt = pose([1.0, 0.0, 0.0], 2.0, [0.0, 0.0, 0.0]);
        let estimate = t0 * tilt * spin * ts.inverse();
        let e = alignment_error(1, &estimate, &t0, &ts, &Symmetry::continuous(axis).unwrap());
        assert!((e.rotation_error_deg - 2.0).abs() < 1e-4, "{e:?}");
        assert!((e.axis_error_deg.unwrap() - 2.0).abs() < 1e-6, "{e:?}");
        // A discrete symmetry forgives only its own steps.
        let quarter = pose(axis, 90.0, [0.0, 0.0, 0.0]);
        let estimate = t0 * quarter * ts.inverse();
        let d4 = Symmetry::cyclic(axis, 4).unwrap();
        let d3 = Symmetry::cyclic(axis, 3).unwrap();
        assert!(alignment_error(1, &estimate, &t0, &ts, &d4).rotation_error_deg < 1e-4);
        assert!(
            (alignment_error(1, &estimate, &t0, &ts, &d3).rotation_error_deg - 30.0).abs() < 1e-6
        );
        assert!(alignment_error(1, &estimate, &t0, &ts, &d4)
            .axis_error_deg
            .is_none());
        // End over end: a roll turned upside down (and spun) is no error, and its axis
        // compares as a line; without the flip it is half a turn off.
        let upside_down = pose([1.0, 1.0, 0.0], 180.0, [0.0, 0.0, 0.0]);
        let estimate = t0 * spin * upside_down * ts.inverse();
        let flip = DiscreteGenerator {
            axis: [1.0, 0.0, 0.0],
            order: 2,
        };
        let roll = Symmetry::new(Some(axis), &[flip]).unwrap();
        let e = alignment_error(1, &estimate, &t0, &ts, &roll);
        assert!(e.rotation_error_deg < 1e-4, "{e:?}");
        assert!(e.axis_error_deg.unwrap() < 1e-6, "{e:?}");
        let e = alignment_error(1, &estimate, &t0, &ts, &Symmetry::continuous(axis).unwrap());
        assert!((e.rotation_error_deg - 180.0).abs() < 1e-4, "{e:?}");
        assert!((e.axis_error_deg.unwrap() - 180.0).abs() < 1e-6, "{e:?}");
    }
}
