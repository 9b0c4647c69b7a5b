//! The symmetry of an object: which rotations of it look the same (thesis 7.1.7).
//!
//! A symmetry is an optional **continuous axis** (every rotation about it leaves the object
//! unchanged: a bottle, a roll) plus **discrete rotations**, given by generators
//! `{axis, order}` (a turn by `2π / order` about `axis`; order 2 is a flip). Real objects
//! often have both: a paper roll is symmetric about its axis and also end over end (a flip
//! about an axis perpendicular to it). BOP's `models_info.json` expresses this as
//! `symmetries_continuous` plus `symmetries_discrete`.
//!
//! Rules, checked when a symmetry is made or read:
//! - every axis is finite and non-zero (it is normalised);
//! - every order is at least 2;
//! - with a continuous axis, each discrete generator is a flip (order 2) about an axis
//!   perpendicular to it, or a rotation about the axis itself (already implied, kept as
//!   declared);
//! - without one, the generators must generate a finite group: its closure is computed and
//!   refused beyond [`MAX_DISCRETE_ELEMENTS`] rotations.
//!
//! The serde form (TOML or JSON), empty or omitted for no symmetry:
//!
//! ```toml
//! symmetry = { continuous_axis = [0, 0, 1], discrete = [{ axis = [1, 0, 0], order = 2 }] }
//! ```
//!
//! The older single-kind form `{ kind = "none" | "continuous" | "discrete", axis, order }` is
//! still read (and written back in the form above). Errors name the field at fault
//! (`symmetry.axis`, `symmetry.discrete[1].order`).
//!
//! All rotations are object-frame: the object in pose `R` looks exactly like the object in pose
//! `R·S` for every symmetry rotation `S`.

use nalgebra::{Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// The most rotations (the identity included) a discrete symmetry group may have: the
/// rotation group of the icosahedron, the largest finite one that is not cyclic or dihedral.
pub const MAX_DISCRETE_ELEMENTS: usize = 60;

/// Tolerance of the parallel / perpendicular checks between unit axes.
const AXIS_TOLERANCE: f64 = 1e-6;

/// Two unit quaternions with `|q₁·q₂|` above `1 −` this are the same rotation (about 1e-4 rad).
const SAME_ROTATION: f64 = 1e-9;

/// Differences below this count as ties in the canonical choice.
const TIE: f64 = 1e-12;

/// A refused symmetry declaration: the field at fault and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct SymmetryError {
    /// The field, e.g. `symmetry.discrete[1].order`.
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

impl SymmetryError {
    fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// A discrete generator: the turn by `2π / order` about `axis` (object frame, through the
/// origin). Order 2 is a flip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiscreteGenerator {
    /// Unit axis in the object frame.
    pub axis: [f64; 3],
    /// Turns per full turn (≥ 2).
    pub order: u32,
}

impl DiscreteGenerator {
    /// The generating rotation.
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(
            &Unit::new_normalize(Vector3::from(self.axis)),
            std::f64::consts::TAU / f64::from(self.order),
        )
    }
}

/// The symmetry of an object (see the module docs): an optional continuous axis and the finite
/// group of its discrete rotations. The default is no symmetry.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(try_from = "SymmetrySpec", into = "SymmetrySpec")]
pub struct Symmetry {
    continuous_axis: Option<Unit<Vector3<f64>>>,
    /// As declared (normalised).
    generators: Vec<DiscreteGenerator>,
    /// The non-identity discrete rotations: the whole finite group without a continuous axis;
    /// with one, a flip of the axis if there is one (every other rotation is the continuous
    /// part's, or the flip followed by one of them).
    elements: Vec<UnitQuaternion<f64>>,
    /// The object-frame reference direction of [`Symmetry::canonical`].
    reference: Vector3<f64>,
}

impl Symmetry {
    /// No symmetry: every rotation is distinguishable.
    pub fn none() -> Self {
        Self::default()
    }

    /// Symmetric under every rotation about `axis` (object frame).
    pub fn continuous(axis: [f64; 3]) -> Result<Self, SymmetryError> {
        Self::new(Some(axis), &[])
    }

    /// Symmetric under the turns by multiples of `2π / order` about `axis`.
    pub fn cyclic(axis: [f64; 3], order: u32) -> Result<Self, SymmetryError> {
        Self::new(None, &[DiscreteGenerator { axis, order }])
    }

    /// An optional continuous axis plus discrete generators, validated (see the module docs).
    /// Errors name the field (`symmetry.continuous_axis`, `symmetry.discrete[i].axis`, …).
    pub fn new(
        continuous_axis: Option<[f64; 3]>,
        discrete: &[DiscreteGenerator],
    ) -> Result<Self, SymmetryError> {
        let continuous_axis = continuous_axis
            .map(|a| unit_axis("symmetry.continuous_axis", &a))
            .transpose()?;
        let mut generators = Vec::with_capacity(discrete.len());
        for (i, g) in discrete.iter().enumerate() {
            let axis = unit_axis(&format!("symmetry.discrete[{i}].axis"), &g.axis)?;
            check_order(&format!("symmetry.discrete[{i}].order"), i64::from(g.order))?;
            generators.push(DiscreteGenerator {
                axis: axis.into_inner().into(),
                order: g.order,
            });
        }
        Self::build(continuous_axis, generators)
    }

    fn build(
        continuous_axis: Option<Unit<Vector3<f64>>>,
        generators: Vec<DiscreteGenerator>,
    ) -> Result<Self, SymmetryError> {
        let elements = match continuous_axis {
            Some(a) => {
                let mut flip = None;
                for (i, g) in generators.iter().enumerate() {
                    let ga = Vector3::from(g.axis);
                    if ga.cross(&a).norm() < AXIS_TOLERANCE {
                        continue;
                    }
                    if ga.dot(&a).abs() >= AXIS_TOLERANCE {
                        return Err(SymmetryError::new(
                            format!("symmetry.discrete[{i}].axis"),
                            format!(
                                "{:?} is neither the continuous axis nor perpendicular to it: with \
                                 a continuous axis a discrete rotation must be a flip about a \
                                 perpendicular axis or a rotation about the axis",
                                g.axis
                            ),
                        ));
                    }
                    if g.order != 2 {
                        return Err(SymmetryError::new(
                            format!("symmetry.discrete[{i}].order"),
                            format!(
                                "{}: a rotation about an axis perpendicular to the continuous \
                                 axis must be a flip (order 2)",
                                g.order
                            ),
                        ));
                    }
                    flip.get_or_insert_with(|| g.rotation());
                }
                flip.into_iter().collect()
            }
            None => {
                let rotations: Vec<_> = generators.iter().map(|g| g.rotation()).collect();
                closure(&rotations).ok_or_else(|| {
                    SymmetryError::new(
                        "symmetry.discrete",
                        format!(
                            "the rotations generate more than {MAX_DISCRETE_ELEMENTS} distinct \
                             rotations (an infinite group, or a finer one than any object \
                             needs)"
                        ),
                    )
                })?
            }
        };
        let reference = match (continuous_axis, generators.first()) {
            (Some(a), _) => perpendicular_reference(&a),
            (None, Some(first)) if is_cyclic(&elements) => {
                perpendicular_reference(&Unit::new_normalize(Vector3::from(first.axis)))
            }
            (None, Some(_)) => generic_reference(&elements),
            (None, None) => Vector3::zeros(),
        };
        Ok(Self {
            continuous_axis,
            generators,
            elements,
            reference,
        })
    }

    /// The same symmetry in a frame where the object is turned by `r` (`new_from_old`): every
    /// axis `a` becomes `r·a`, so `S' = r·S·r⁻¹`.
    pub fn rotated(&self, r: &UnitQuaternion<f64>) -> Self {
        let continuous_axis = self
            .continuous_axis
            .map(|a| Unit::new_normalize(r * a.into_inner()));
        let generators = self
            .generators
            .iter()
            .map(|g| DiscreteGenerator {
                axis: (r * Vector3::from(g.axis)).into(),
                order: g.order,
            })
            .collect();
        // Rotating a valid declaration keeps it valid (angles between axes are kept).
        Self::build(continuous_axis, generators).unwrap_or_else(|_| self.clone())
    }

    /// True when every rotation is distinguishable.
    pub fn is_none(&self) -> bool {
        self.continuous_axis.is_none() && self.elements.is_empty()
    }

    /// The continuous axis (object frame, unit), if any.
    pub fn continuous_axis(&self) -> Option<Unit<Vector3<f64>>> {
        self.continuous_axis
    }

    /// The discrete generators as declared (axes normalised).
    pub fn generators(&self) -> &[DiscreteGenerator] {
        &self.generators
    }

    /// The non-identity discrete rotations (object frame), as BOP's `symmetries_discrete`
    /// lists them: without a continuous axis the whole finite group but the identity; with
    /// one, the flip of the axis if it has one (combined with the rotations about the axis
    /// they give every symmetry).
    pub fn discrete_elements(&self) -> &[UnitQuaternion<f64>] {
        &self.elements
    }

    /// True when a continuous axis is declared together with a flip of it (end over end): the
    /// axis is then a line, not a direction.
    pub fn flips_axis(&self) -> bool {
        self.continuous_axis.is_some() && !self.elements.is_empty()
    }

    /// The identity and the discrete rotations.
    fn finite_part(&self) -> impl Iterator<Item = UnitQuaternion<f64>> + '_ {
        std::iter::once(UnitQuaternion::identity()).chain(self.elements.iter().copied())
    }

    /// The canonical representative of `r` (`camera_from_object`'s rotation) over the symmetry:
    /// one rotation `R·S` (`S` a symmetry) that is the same for every symmetric equivalent of
    /// `r`, so indistinguishable poses get one ground truth (thesis 7.1.7).
    ///
    /// - **Continuous axis `a`**: of the flips (if any), the one that turns the axis towards
    ///   the camera (smallest z of `R·S·a` in camera coordinates; ties by the largest x); then
    ///   the rotation about the axis that turns a fixed reference direction `e ⊥ a` most
    ///   towards the camera: `e` reaches `−z` projected onto the plane perpendicular to the
    ///   axis (`+x` projected when the axis looks straight at the camera).
    /// - **Discrete only**: the element maximising `−z·(R·S·e)` for a fixed reference `e`
    ///   (perpendicular to the axis of a cyclic group, a direction on no rotation axis
    ///   otherwise), ties broken by the larger x.
    ///
    /// Both commute with turns about the camera's optical axis:
    /// `canonical(Rz·R) = Rz·canonical(R)` (away from exact ties), so an in-plane rotated
    /// sample and its view have consistent targets.
    pub fn canonical(&self, r: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
        if let Some(a) = self.continuous_axis {
            let mut r = *r;
            if let Some(flip) = self.elements.first() {
                let a_cam = r * a.into_inner();
                if towards_camera(&-a_cam, &a_cam) {
                    r *= flip;
                }
            }
            let a_cam = r * a.into_inner();
            let mut target = -Vector3::z() + a_cam * a_cam.z;
            if target.norm() < 1e-9 {
                target = Vector3::x() - a_cam * a_cam.x;
            }
            let target = target.normalize();
            let e_cam = r * self.reference;
            let phi = e_cam.cross(&target).dot(&a_cam).atan2(e_cam.dot(&target));
            return r * UnitQuaternion::from_axis_angle(&a, phi);
        }
        let mut best = *r;
        let mut best_e = r * self.reference;
        for s in &self.elements {
            let candidate = r * s;
            let e = candidate * self.reference;
            if towards_camera(&e, &best_e) {
                best = candidate;
                best_e = e;
            }
        }
        best
    }

    /// The smallest angle (radians) between rotation `a` and the rotations `b·S` equivalent to
    /// `b`: `min_S angle(a⁻¹·b·S)`. For the relative rotation `q = (w, v)` and a continuous
    /// axis `c` the best turn about `c` leaves `2·acos(min(1, √(w² + (c·v)²)))`, computed as
    /// `2·atan2(|c × v|, √(w² + (c·v)²))` (accurate near 0); minimised over the discrete
    /// elements. For no symmetry it is the plain angle between `a` and `b`.
    pub fn angle_between(&self, a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
        let q = a.inverse() * b;
        self.finite_part()
            .map(|s| {
                let p = s * q;
                let (w, v) = (p.w, p.imag());
                match self.continuous_axis {
                    Some(c) => {
                        let along = c.dot(&v);
                        2.0 * c.cross(&v).norm().atan2((w * w + along * along).sqrt())
                    }
                    None => 2.0 * v.norm().atan2(w.abs()),
                }
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// True when direction `v` is preferred over `best`: it points more towards the camera
/// (smaller z), ties broken by the larger x, then the larger y.
fn towards_camera(v: &Vector3<f64>, best: &Vector3<f64>) -> bool {
    if (v.z - best.z).abs() > TIE {
        return v.z < best.z;
    }
    if (v.x - best.x).abs() > TIE {
        return v.x > best.x;
    }
    v.y > best.y + TIE
}

fn unit_axis(field: &str, axis: &[f64]) -> Result<Unit<Vector3<f64>>, SymmetryError> {
    if axis.len() != 3 {
        return Err(SymmetryError::new(
            field,
            format!("{axis:?} must have three components"),
        ));
    }
    let v = Vector3::new(axis[0], axis[1], axis[2]);
    if !v.iter().all(|c| c.is_finite()) {
        return Err(SymmetryError::new(field, format!("{axis:?} is not finite")));
    }
    let n = v.norm();
    if n < 1e-9 {
        return Err(SymmetryError::new(
            field,
            format!("{axis:?} is not a direction (zero length)"),
        ));
    }
    // Idempotent: an axis that is already unit keeps its exact bits (stable round trips).
    if (n - 1.0).abs() <= 4.0 * f64::EPSILON {
        Ok(Unit::new_unchecked(v))
    } else {
        Ok(Unit::new_unchecked(v / n))
    }
}

fn check_order(field: &str, order: i64) -> Result<u32, SymmetryError> {
    if order < 2 {
        return Err(SymmetryError::new(
            field,
            format!("{order} must be at least 2"),
        ));
    }
    u32::try_from(order).map_err(|_| SymmetryError::new(field, format!("{order} is too large")))
}

fn same_rotation(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> bool {
    a.coords.dot(&b.coords).abs() > 1.0 - SAME_ROTATION
}

/// The non-identity elements of the group generated by `generators`, or `None` beyond
/// [`MAX_DISCRETE_ELEMENTS`] (the identity counted).
fn closure(generators: &[UnitQuaternion<f64>]) -> Option<Vec<UnitQuaternion<f64>>> {
    let mut all = vec![UnitQuaternion::identity()];
    let mut i = 0;
    while i < all.len() {
        for g in generators {
            let p = UnitQuaternion::new_normalize((all[i] * g).into_inner());
            if !all.iter().any(|e| same_rotation(e, &p)) {
                if all.len() == MAX_DISCRETE_ELEMENTS {
                    return None;
                }
                all.push(p);
            }
        }
        i += 1;
    }
    all.remove(0);
    Some(all)
}

/// True when every element turns about the same line (a cyclic group).
fn is_cyclic(elements: &[UnitQuaternion<f64>]) -> bool {
    let axes: Vec<Vector3<f64>> = elements
        .iter()
        .filter_map(|e| e.axis().map(|a| a.into_inner()))
        .collect();
    axes.iter()
        .all(|a| a.cross(&axes[0]).norm() < AXIS_TOLERANCE)
}

/// A fixed unit vector perpendicular to `a`.
fn perpendicular_reference(a: &Unit<Vector3<f64>>) -> Vector3<f64> {
    let helper = if a.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    a.cross(&helper).normalize()
}

/// Of a few fixed directions, the one farthest from being fixed by any element (so the images
/// `S·e` of the elements are well apart).
fn generic_reference(elements: &[UnitQuaternion<f64>]) -> Vector3<f64> {
    let candidates = [
        Vector3::new(1.0, 0.31, 0.57),
        Vector3::new(0.29, 1.0, 0.43),
        Vector3::new(0.53, 0.17, 1.0),
        Vector3::new(0.71, -0.61, 0.37),
        Vector3::new(-0.23, 0.83, -0.47),
    ];
    let separation = |e: &Vector3<f64>| {
        elements
            .iter()
            .map(|s| (s * e - e).norm())
            .fold(f64::INFINITY, f64::min)
    };
    candidates
        .iter()
        .map(|c| c.normalize())
        .map(|c| (separation(&c), c))
        .fold((f64::NEG_INFINITY, Vector3::x()), |best, next| {
            if next.0 > best.0 {
                next
            } else {
                best
            }
        })
        .1
}

/// The serde form: the current fields and the older `kind` form.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SymmetrySpec {
    /// Older form: `none`, `continuous` or `discrete`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    kind: Option<String>,
    /// Older form: the axis of `continuous` or `discrete`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    axis: Option<Vec<f64>>,
    /// Older form: the order of `discrete`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    order: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    continuous_axis: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    discrete: Vec<GeneratorSpec>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GeneratorSpec {
    axis: Vec<f64>,
    order: i64,
}

impl TryFrom<SymmetrySpec> for Symmetry {
    type Error = SymmetryError;

    fn try_from(spec: SymmetrySpec) -> Result<Self, SymmetryError> {
        let Some(kind) = spec.kind.as_deref() else {
            for (present, field) in [
                (spec.axis.is_some(), "symmetry.axis"),
                (spec.order.is_some(), "symmetry.order"),
            ] {
                if present {
                    return Err(SymmetryError::new(
                        field,
                        "only with `kind` (the older form); give `continuous_axis` and/or \
                         `discrete = [{ axis, order }]`",
                    ));
                }
            }
            let continuous_axis = spec
                .continuous_axis
                .as_deref()
                .map(|a| unit_axis("symmetry.continuous_axis", a))
                .transpose()?;
            let mut generators = Vec::with_capacity(spec.discrete.len());
            for (i, g) in spec.discrete.iter().enumerate() {
                let axis = unit_axis(&format!("symmetry.discrete[{i}].axis"), &g.axis)?;
                let order = check_order(&format!("symmetry.discrete[{i}].order"), g.order)?;
                generators.push(DiscreteGenerator {
                    axis: axis.into_inner().into(),
                    order,
                });
            }
            return Symmetry::build(continuous_axis, generators);
        };
        for (present, field) in [
            (spec.continuous_axis.is_some(), "symmetry.continuous_axis"),
            (!spec.discrete.is_empty(), "symmetry.discrete"),
        ] {
            if present {
                return Err(SymmetryError::new(
                    field,
                    "cannot be combined with `kind` (the older form)",
                ));
            }
        }
        let axis = || -> Result<Unit<Vector3<f64>>, SymmetryError> {
            let a = spec.axis.as_deref().ok_or_else(|| {
                SymmetryError::new("symmetry.axis", format!("missing (kind `{kind}`)"))
            })?;
            unit_axis("symmetry.axis", a)
        };
        match kind {
            "none" => {
                for (present, field) in [
                    (spec.axis.is_some(), "symmetry.axis"),
                    (spec.order.is_some(), "symmetry.order"),
                ] {
                    if present {
                        return Err(SymmetryError::new(field, "not with kind `none`"));
                    }
                }
                Ok(Symmetry::none())
            }
            "continuous" => {
                if spec.order.is_some() {
                    return Err(SymmetryError::new(
                        "symmetry.order",
                        "not with kind `continuous`",
                    ));
                }
                Symmetry::build(Some(axis()?), Vec::new())
            }
            "discrete" => {
                let axis = axis()?;
                let order = spec.order.ok_or_else(|| {
                    SymmetryError::new("symmetry.order", "missing (kind `discrete`)")
                })?;
                let order = check_order("symmetry.order", order)?;
                Symmetry::build(
                    None,
                    vec![DiscreteGenerator {
                        axis: axis.into_inner().into(),
                        order,
                    }],
                )
                .map_err(|e| {
                    if e.field == "symmetry.discrete" {
                        SymmetryError::new("symmetry.order", e.reason)
                    } else {
                        e
                    }
                })
            }
            other => Err(SymmetryError::new(
                "symmetry.kind",
                format!("unknown `{other}` (none, continuous or discrete)"),
            )),
        }
    }
}

impl From<Symmetry> for SymmetrySpec {
    fn from(s: Symmetry) -> Self {
        SymmetrySpec {
            continuous_axis: s.continuous_axis.map(|a| a.iter().copied().collect()),
            discrete: s
                .generators
                .iter()
                .map(|g| GeneratorSpec {
                    axis: g.axis.to_vec(),
                    order: i64::from(g.order),
                })
                .collect(),
            ..SymmetrySpec::default()
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_rotated_symmetry_is_the_conjugated_one() {
        let r = UnitQuaternion::from_euler_angles(0.4, -1.1, 0.7);
        for sym in [
            Symmetry::new(
                Some([0.0, 0.0, 1.0]),
                &[DiscreteGenerator {
                    axis: [1.0, 0.0, 0.0],
                    order: 2,
                }],
            )
            .unwrap(),
            Symmetry::cyclic([0.0, 1.0, 0.0], 4).unwrap(),
        ] {
            let turned = sym.rotated(&r);
            // a and b are equivalent under `sym` iff r·a·r⁻¹ and r·b·r⁻¹ are under `turned`.
            let a = UnitQuaternion::from_euler_angles(0.2, 0.3, -0.5);
            let b = a * sym.discrete_elements().first().copied().unwrap_or_else(|| {
                UnitQuaternion::from_axis_angle(&sym.continuous_axis().unwrap(), 1.0)
            });
            assert!(sym.angle_between(&a, &b) < 1e-9);
            let (a2, b2) = (r * a * r.inverse(), r * b * r.inverse());
            assert!(turned.angle_between(&a2, &b2) < 1e-9, "{turned:?}");
            // Not equivalent in the wrong frame (the axes moved).
            assert!(sym.angle_between(&a2, &b2) > 1e-3);
        }
    }

    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::{FRAC_PI_2, PI, TAU};

    fn q(axis: [f64; 3], angle: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(Vector3::from(axis)), angle)
    }

    fn gen(axis: [f64; 3], order: u32) -> DiscreteGenerator {
        DiscreteGenerator { axis, order }
    }

    /// A roll: continuous about z, flipped end over end about x.
    fn roll() -> Symmetry {
        Symmetry::new(Some([0.0, 0.0, 1.0]), &[gen([1.0, 0.0, 0.0], 2)]).unwrap()
    }

    fn dihedral(n: u32) -> Symmetry {
        let half = PI / f64::from(n);
        Symmetry::new(
            None,
            &[
                gen([1.0, 0.0, 0.0], 2),
                gen([half.cos(), half.sin(), 0.0], 2),
            ],
        )
        .unwrap()
    }

    /// Symmetries to test: the ones objects declare and a few groups.
    fn zoo() -> Vec<Symmetry> {
        vec![
            Symmetry::continuous([0.0, 0.0, 1.0]).unwrap(),
            Symmetry::continuous([0.3, -0.4, 0.2]).unwrap(),
            roll(),
            Symmetry::new(Some([0.0, 1.0, 0.0]), &[gen([0.6, 0.0, 0.8], 2)]).unwrap(),
            Symmetry::cyclic([0.0, 1.0, 0.0], 4).unwrap(),
            Symmetry::cyclic([0.2, 0.5, -0.7], 3).unwrap(),
            dihedral(2),
            dihedral(5),
            Symmetry::new(None, &[gen([0.0, 0.0, 1.0], 4), gen([1.0, 0.0, 0.0], 4)]).unwrap(),
        ]
    }

    /// Every symmetry rotation for a given continuous angle and discrete index.
    fn symmetry_rotation(s: &Symmetry, angle: f64, index: usize) -> UnitQuaternion<f64> {
        let finite: Vec<_> = s.finite_part().collect();
        let d = finite[index % finite.len()];
        match s.continuous_axis() {
            Some(a) => d * UnitQuaternion::from_axis_angle(&a, angle),
            None => d,
        }
    }

    fn rotation_from(v: [f64; 4]) -> Option<UnitQuaternion<f64>> {
        let q = nalgebra::Quaternion::new(v[0], v[1], v[2], v[3]);
        (q.norm() > 0.1).then(|| UnitQuaternion::new_normalize(q))
    }

    #[test]
    fn closure_sizes_of_cyclic_and_dihedral_groups() {
        for n in [2, 3, 4, 6, 60] {
            let c = Symmetry::cyclic([0.0, 0.0, 1.0], n).unwrap();
            assert_eq!(c.discrete_elements().len() as u32, n - 1, "C{n}");
        }
        for n in [2, 3, 5, 6] {
            assert_eq!(
                dihedral(n).discrete_elements().len() as u32,
                2 * n - 1,
                "D{n}"
            );
        }
        // The rotations of a cube: 24.
        let cube = Symmetry::new(None, &[gen([0.0, 0.0, 1.0], 4), gen([1.0, 0.0, 0.0], 4)]);
        assert_eq!(cube.unwrap().discrete_elements().len(), 23);
        // The icosahedron's 60 are the most allowed.
        let phi = (1.0 + 5f64.sqrt()) / 2.0;
        let ico = Symmetry::new(None, &[gen([0.0, 1.0, phi], 5), gen([0.0, 0.0, 1.0], 2)]);
        assert_eq!(ico.unwrap().discrete_elements().len(), 59);
        // The elements are distinct and closed under composition.
        let d = dihedral(3);
        let all: Vec<_> = d.finite_part().collect();
        for a in &all {
            for b in &all {
                let p = a * b;
                assert_eq!(all.iter().filter(|e| same_rotation(e, &p)).count(), 1);
            }
        }
    }

    #[test]
    fn infinite_or_huge_groups_are_refused() {
        let e = Symmetry::new(
            None,
            &[
                gen([1.0, 0.0, 0.0], 2),
                gen([1f64.cos(), 1f64.sin(), 0.0], 2),
            ],
        )
        .unwrap_err();
        assert_eq!(e.field, "symmetry.discrete", "{e}");
        assert!(e.to_string().contains("60"), "{e}");
        let e = Symmetry::cyclic([0.0, 0.0, 1.0], 61).unwrap_err();
        assert_eq!(e.field, "symmetry.discrete");
        let text = "kind = \"discrete\"\naxis = [0, 0, 1]\norder = 100\n";
        let e = toml::from_str::<Symmetry>(text).unwrap_err().to_string();
        assert!(e.contains("symmetry.order"), "{e}");
    }

    #[test]
    fn invalid_specs_are_refused_naming_the_field() {
        let cases = [
            ("continuous_axis = [0, 0, 0]", "symmetry.continuous_axis"),
            ("continuous_axis = [0, 1]", "symmetry.continuous_axis"),
            ("continuous_axis = [0, nan, 1]", "symmetry.continuous_axis"),
            (
                "discrete = [{ axis = [1, 0, 0], order = 2 }, { axis = [0, 1, 0], order = 1 }]",
                "symmetry.discrete[1].order",
            ),
            (
                "discrete = [{ axis = [0, 0, 0], order = 2 }]",
                "symmetry.discrete[0].axis",
            ),
            (
                "continuous_axis = [0, 0, 1]\ndiscrete = [{ axis = [1, 0, 1], order = 2 }]",
                "symmetry.discrete[0].axis",
            ),
            (
                "continuous_axis = [0, 0, 1]\ndiscrete = [{ axis = [1, 0, 0], order = 3 }]",
                "symmetry.discrete[0].order",
            ),
            ("kind = \"continuous\"", "symmetry.axis"),
            ("kind = \"discrete\"\naxis = [0, 0, 1]", "symmetry.order"),
            (
                "kind = \"discrete\"\naxis = [0, 0, 1]\norder = -3",
                "symmetry.order",
            ),
            (
                "kind = \"discrete\"\naxis = [inf, 0, 1]\norder = 3",
                "symmetry.axis",
            ),
            ("kind = \"spherical\"", "symmetry.kind"),
            (
                "kind = \"none\"\ncontinuous_axis = [0, 0, 1]",
                "symmetry.continuous_axis",
            ),
            ("axis = [0, 0, 1]", "symmetry.axis"),
        ];
        for (text, field) in cases {
            let e = toml::from_str::<Symmetry>(text)
                .map(|s| format!("accepted: {s:?}"))
                .unwrap_or_else(|e| e.to_string());
            assert!(e.contains(&format!("{field}:")), "`{text}`: {e}");
        }
        let e = toml::from_str::<Symmetry>("turns = 3")
            .unwrap_err()
            .to_string();
        assert!(e.contains("turns"), "{e}");
    }

    #[test]
    fn both_forms_read_and_the_current_one_round_trips() {
        let old = |t: &str| toml::from_str::<Symmetry>(t).unwrap();
        assert!(old("kind = \"none\"").is_none());
        assert!(old("").is_none());
        assert!(serde_json::from_str::<Symmetry>("{}").unwrap().is_none());
        let c = old("kind = \"continuous\"\naxis = [0.0, 0.0, 2.0]");
        assert_eq!(c, Symmetry::continuous([0.0, 0.0, 1.0]).unwrap());
        assert!(c.discrete_elements().is_empty() && !c.flips_axis());
        let d = old("kind = \"discrete\"\naxis = [0, 1, 0]\norder = 4");
        assert_eq!(d, Symmetry::cyclic([0.0, 1.0, 0.0], 4).unwrap());
        assert_eq!(d.discrete_elements().len(), 3);
        let legacy_json: Symmetry =
            serde_json::from_str(r#"{"kind":"continuous","axis":[0.0,0.0,1.0]}"#).unwrap();
        assert_eq!(legacy_json.continuous_axis(), Some(Vector3::z_axis()));

        let text = "continuous_axis = [0, 0, 1]\ndiscrete = [{ axis = [1, 0, 0], order = 2 }]";
        let r = old(text);
        assert_eq!(r, roll());
        assert!(r.flips_axis());
        assert_eq!(r.discrete_elements().len(), 1);
        for s in zoo() {
            let json = serde_json::to_string(&s).unwrap();
            assert!(!json.contains("kind"), "{json}");
            assert_eq!(
                serde_json::from_str::<Symmetry>(&json).unwrap(),
                s,
                "{json}"
            );
            #[derive(Serialize, Deserialize)]
            struct File {
                symmetry: Symmetry,
            }
            let t = toml::to_string(&File {
                symmetry: s.clone(),
            })
            .unwrap();
            assert_eq!(toml::from_str::<File>(&t).unwrap().symmetry, s, "{t}");
        }
        assert_eq!(serde_json::to_string(&Symmetry::none()).unwrap(), "{}");
    }

    #[test]
    fn a_roll_is_canonical_with_its_axis_towards_the_camera() {
        let s = roll();
        // Axis pointing away from the camera (+z): the flip turns it round.
        let r = q([1.0, 0.0, 0.0], 0.3);
        let c = s.canonical(&r);
        assert!((c * Vector3::z()).z < 0.0);
        assert!(s.angle_between(&c, &r) < 1e-12);
        // The reference direction lies in the plane of the axis and −z, towards the camera.
        let e = c * s.reference;
        assert!(e.z < 0.0 && e.x.abs() < 1e-12, "{e:?}");
        // An object seen along its axis, with no flip, keeps the identity's choice (+x).
        let plain = Symmetry::continuous([0.0, 0.0, 1.0]).unwrap();
        let c = plain.canonical(&q([0.0, 0.0, 1.0], 1.0));
        assert!((c * plain.reference - Vector3::x()).norm() < 1e-12);
    }

    #[test]
    fn no_symmetry_changes_nothing() {
        let s = Symmetry::none();
        let r = q([0.3, -0.5, 0.8], 1.1);
        assert_eq!(s.canonical(&r), r);
        let b = q([0.1, 0.9, -0.2], -2.5);
        assert!((s.angle_between(&r, &b) - r.angle_to(&b)).abs() < 1e-12);
    }

    #[test]
    fn angle_between_forgives_exactly_the_symmetry() {
        let r = q([0.3, -0.5, 0.8], 1.1);
        // A roll forgives any turn about its axis and the end-over-end flip, not a tilt.
        let s = roll();
        assert!(s.angle_between(&r, &(r * q([0.0, 0.0, 1.0], 2.0))) < 1e-12);
        assert!(s.angle_between(&r, &(r * q([1.0, 1.0, 0.0], PI))) < 1e-12);
        let tilt = r * q([0.0, 1.0, 0.0], 0.2) * q([0.0, 0.0, 1.0], 1.0);
        assert!((s.angle_between(&r, &tilt) - 0.2).abs() < 1e-12);
        // A plain continuous symmetry does not forgive the flip: it is half a turn away.
        let c = Symmetry::continuous([0.0, 0.0, 1.0]).unwrap();
        assert!((c.angle_between(&r, &(r * q([1.0, 0.0, 0.0], PI))) - PI).abs() < 1e-9);
        // C4 forgives quarter turns; a third of a turn is 30° from the nearest.
        let c4 = Symmetry::cyclic([0.0, 0.0, 1.0], 4).unwrap();
        assert!(c4.angle_between(&r, &(r * q([0.0, 0.0, 1.0], FRAC_PI_2))) < 1e-12);
        let third = c4.angle_between(&r, &(r * q([0.0, 0.0, 1.0], TAU / 3.0)));
        assert!((third - PI / 6.0).abs() < 1e-12, "{third}");
    }

    proptest! {
        #[test]
        fn canonical_is_one_for_all_equivalents_and_commutes_with_in_plane_turns(
            v in prop::array::uniform4(-1.0f64..1.0),
            angle in -PI..PI,
            index in 0usize..64,
            turn in -PI..PI,
            which in 0usize..9,
        ) {
            let Some(r) = rotation_from(v) else { return Ok(()) };
            let s = &zoo()[which];
            let c = s.canonical(&r);
            // One of r's equivalents.
            prop_assert!(s.angle_between(&r, &c) < 1e-9);
            let equivalent = r * symmetry_rotation(s, angle, index);
            prop_assert!(s.canonical(&equivalent).angle_to(&c) < 1e-7, "{s:?}");
            let rz = q([0.0, 0.0, 1.0], turn);
            prop_assert!(s.canonical(&(rz * equivalent)).angle_to(&(rz * c)) < 1e-7, "{s:?}");
        }

        #[test]
        fn angle_between_is_zero_for_equivalents_and_at_most_the_plain_angle(
            v in prop::array::uniform4(-1.0f64..1.0),
            w in prop::array::uniform4(-1.0f64..1.0),
            angle in -PI..PI,
            index in 0usize..64,
            which in 0usize..9,
        ) {
            let (Some(a), Some(b)) = (rotation_from(v), rotation_from(w)) else { return Ok(()) };
            let s = &zoo()[which];
            let equivalent = a * symmetry_rotation(s, angle, index);
            prop_assert!(s.angle_between(&a, &equivalent) < 1e-7);
            let d = s.angle_between(&a, &b);
            prop_assert!(d <= a.angle_to(&b) + 1e-12);
            // Symmetric in its arguments and the same for b's equivalents.
            prop_assert!((d - s.angle_between(&b, &a)).abs() < 1e-9);
            let b2 = b * symmetry_rotation(s, -angle, index + 1);
            prop_assert!((d - s.angle_between(&a, &b2)).abs() < 1e-9);
            // The plain angle without a symmetry.
            let none = Symmetry::none();
            prop_assert!((none.angle_between(&a, &b) - a.angle_to(&b)).abs() < 1e-9);
        }
    }
}
