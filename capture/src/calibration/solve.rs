//! A thin adapter from "a residual function of a parameter vector" to the
//! `levenberg-marquardt` crate, plus the small-rotation parametrisation the fits share.
//!
//! Every fit in calibration is small (tens of parameters), so a central-difference Jacobian is
//! accurate enough and keeps the residual code in one place; problems with block structure
//! (one pose per frame) supply their own Jacobian through [`Residuals::jacobian`].

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{
    storage::Owned, DMatrix, DVector, Dyn, Isometry3, Translation3, UnitQuaternion, Vector3,
};

/// A least-squares problem: residuals of a parameter vector.
pub(crate) trait Residuals {
    /// The residuals at `x`, or `None` where they are undefined (a point behind a camera).
    fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>>;

    /// The Jacobian at `x`; central differences by default.
    fn jacobian(&self, x: &DVector<f64>) -> Option<DMatrix<f64>> {
        numeric_jacobian(x, |p| self.residuals(p))
    }
}

/// Central-difference Jacobian of `f` at `x`.
pub(crate) fn numeric_jacobian(
    x: &DVector<f64>,
    f: impl Fn(&DVector<f64>) -> Option<DVector<f64>>,
) -> Option<DMatrix<f64>> {
    let r0 = f(x)?;
    let mut jac = DMatrix::zeros(r0.len(), x.len());
    let mut p = x.clone();
    for j in 0..x.len() {
        let h = 1e-6 * x[j].abs().max(1e-2);
        p[j] = x[j] + h;
        let plus = f(&p)?;
        p[j] = x[j] - h;
        let minus = f(&p)?;
        p[j] = x[j];
        if plus.len() != r0.len() || minus.len() != r0.len() {
            return None;
        }
        jac.set_column(j, &((plus - minus) / (2.0 * h)));
    }
    Some(jac)
}

struct Adapter<'a, P: Residuals> {
    problem: &'a P,
    x: DVector<f64>,
}

impl<P: Residuals> LeastSquaresProblem<f64, Dyn, Dyn> for Adapter<'_, P> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.x.copy_from(x);
    }

    fn params(&self) -> DVector<f64> {
        self.x.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        self.problem.residuals(&self.x)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        self.problem.jacobian(&self.x)
    }
}

/// Minimises `problem` from `x0`; returns the parameters or why the solver stopped.
pub(crate) fn minimise<P: Residuals>(
    problem: &P,
    x0: DVector<f64>,
) -> std::result::Result<DVector<f64>, String> {
    let (result, report) = LevenbergMarquardt::new()
        .with_patience(200)
        .minimize(Adapter { problem, x: x0 });
    if report.termination.was_successful()
        || matches!(
            report.termination,
            levenberg_marquardt::TerminationReason::LostPatience
        )
    {
        if result.x.iter().all(|v| v.is_finite()) {
            return Ok(result.x);
        }
        return Err("the solution is not finite".into());
    }
    Err(format!("{:?}", report.termination))
}

/// A pose perturbed by `(ω, δt)`: rotation `exp(ω)·R0`, translation `t0 + δt`.
///
/// Parametrising around the start keeps the rotation vector small, away from the `|ω| = π`
/// wrap of an absolute rotation vector (a camera looking down at the board is ~180° from it).
pub(crate) fn perturb(pose0: &Isometry3<f64>, p: &[f64]) -> Isometry3<f64> {
    let omega = Vector3::new(p[0], p[1], p[2]);
    let rot = UnitQuaternion::from_scaled_axis(omega) * pose0.rotation;
    let t = pose0.translation.vector + Vector3::new(p[3], p[4], p[5]);
    Isometry3::from_parts(Translation3::from(t), rot)
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Line {
        xs: Vec<f64>,
        ys: Vec<f64>,
    }

    impl Residuals for Line {
        fn residuals(&self, p: &DVector<f64>) -> Option<DVector<f64>> {
            Some(DVector::from_iterator(
                self.xs.len(),
                self.xs
                    .iter()
                    .zip(&self.ys)
                    .map(|(x, y)| p[0] * (p[1] * x).exp() - y),
            ))
        }
    }

    #[test]
    fn fits_an_exponential() {
        let xs: Vec<f64> = (0..20).map(|i| i as f64 * 0.1).collect();
        let ys = xs.iter().map(|x| 2.5 * (-0.7 * x).exp()).collect();
        let p = minimise(&Line { xs, ys }, DVector::from_vec(vec![1.0, 0.0])).unwrap();
        assert!(
            (p[0] - 2.5).abs() < 1e-8 && (p[1] + 0.7).abs() < 1e-8,
            "{p}"
        );
    }
}
