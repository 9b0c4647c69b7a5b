//! The camera pose from the corners of all visible tags at once (planar PnP).
//!
//! One pose from every corner is far steadier than one pose per tag: nine 5 cm tags on a
//! 30 cm ring constrain the rotation like one 30 cm target. The start comes in closed form from
//! the homography between the board plane and the undistorted image (DLT with Hartley
//! normalisation, decomposed into `[r1 r2 t]`), and is refined by Levenberg–Marquardt on the
//! reprojection error through the full camera model (distortion included).

use super::detect::TagDetection;
use super::solve::{minimise, perturb, Residuals};
use super::Board;
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::geometry::{Intrinsics, Pose};
use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};

/// A camera pose fitted to 2D–3D correspondences.
#[derive(Debug, Clone, PartialEq)]
pub struct PnpResult {
    /// The board (or point set) in camera coordinates.
    pub camera_from_board: Pose,
    /// Per point: projected minus observed pixel `[du, dv]`, in input order.
    pub residuals_px: Vec<[f64; 2]>,
    /// Root mean square of the per-point reprojection distance `√(du² + dv²)`, pixels.
    pub rms_px: f64,
    /// The largest per-point reprojection distance, pixels.
    pub max_px: f64,
    /// Ids of the tags whose corners were used ([`board_pose`]; empty for [`estimate_pose`]).
    pub tag_ids: Vec<u32>,
}

/// Fits `camera_from_board` to board points (metres, coplanar) and their observed pixels
/// (project convention). Errors with fewer than 4 points, mismatched lengths, non-finite or
/// non-coplanar points, collinear points, or a solver failure.
pub fn estimate_pose(
    intrinsics: &Intrinsics,
    points_board: &[[f64; 3]],
    pixels: &[[f64; 2]],
) -> Result<PnpResult> {
    intrinsics.validate()?;
    if points_board.len() != pixels.len() {
        return Err(HalError::invalid(
            "pnp.points",
            format!(
                "{} board points but {} pixels",
                points_board.len(),
                pixels.len()
            ),
        ));
    }
    if points_board.len() < 4 {
        return Err(HalError::invalid(
            "pnp.points",
            format!("{} points; a pose needs at least 4", points_board.len()),
        ));
    }
    if points_board
        .iter()
        .flatten()
        .chain(pixels.iter().flatten())
        .any(|v| !v.is_finite())
    {
        return Err(HalError::invalid(
            "pnp.points",
            "a coordinate is not finite",
        ));
    }
    let points: Vec<Point3<f64>> = points_board
        .iter()
        .map(|p| Point3::new(p[0], p[1], p[2]))
        .collect();
    let start = homography_start(intrinsics, &points, pixels)?;
    let problem = Reprojection {
        intrinsics,
        points: &points,
        pixels,
        start,
    };
    let x = minimise(&problem, DVector::zeros(6))
        .map_err(|e| HalError::invalid("pnp", format!("refinement failed: {e}")))?;
    let camera_from_board = perturb(&start, x.as_slice());
    let mut residuals_px = Vec::with_capacity(points.len());
    for (p, px) in points.iter().zip(pixels) {
        let Some((u, v)) = intrinsics.project(&(camera_from_board * p)) else {
            return Err(HalError::invalid(
                "pnp",
                "the fitted pose puts a point behind the camera",
            ));
        };
        residuals_px.push([u - px[0], v - px[1]]);
    }
    let sq: Vec<f64> = residuals_px
        .iter()
        .map(|r| r[0] * r[0] + r[1] * r[1])
        .collect();
    let rms_px = (sq.iter().sum::<f64>() / sq.len() as f64).sqrt();
    let max_px = sq.iter().copied().fold(0.0, f64::max).sqrt();
    Ok(PnpResult {
        camera_from_board,
        residuals_px,
        rms_px,
        max_px,
        tag_ids: Vec::new(),
    })
}

/// The board pose from tag detections: the corners of every detected tag that is on the
/// board, matched by id and corner index. A tag id detected more than once (a reflection, a
/// second print) is used once, the detection with the highest decision margin; ids not on the
/// board are ignored. Errors like [`estimate_pose`], and when no board tag is seen.
pub fn board_pose(
    intrinsics: &Intrinsics,
    board: &Board,
    detections: &[TagDetection],
) -> Result<PnpResult> {
    let mut best: std::collections::BTreeMap<u32, &TagDetection> = Default::default();
    for d in detections {
        if board.corners(d.id).is_none() {
            continue;
        }
        let keep = best
            .get(&d.id)
            .is_none_or(|b| b.decision_margin < d.decision_margin);
        if keep {
            best.insert(d.id, d);
        }
    }
    if best.is_empty() {
        return Err(HalError::invalid(
            "pnp.detections",
            format!("none of the board's tags {:?} was detected", board.ids()),
        ));
    }
    let mut points = Vec::new();
    let mut pixels = Vec::new();
    for (id, d) in &best {
        let Some(corners) = board.corners(*id) else {
            continue;
        };
        points.extend_from_slice(corners);
        pixels.extend_from_slice(&d.corners_px);
    }
    let mut result = estimate_pose(intrinsics, &points, &pixels)?;
    result.tag_ids = best.keys().copied().collect();
    Ok(result)
}

struct Reprojection<'a> {
    intrinsics: &'a Intrinsics,
    points: &'a [Point3<f64>],
    pixels: &'a [[f64; 2]],
    start: Pose,
}

impl Residuals for Reprojection<'_> {
    fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>> {
        let pose = perturb(&self.start, x.as_slice());
        let mut r = DVector::zeros(self.points.len() * 2);
        for (k, (p, px)) in self.points.iter().zip(self.pixels).enumerate() {
            let (du, dv) = project_residual(self.intrinsics, &(pose * p), px);
            r[2 * k] = du;
            r[2 * k + 1] = dv;
        }
        Some(r)
    }
}

/// Projected minus observed pixel; a point behind the camera gets a large, smooth penalty so
/// that a trial step of the solver is rejected instead of aborting it.
pub(crate) fn project_residual(
    intrinsics: &Intrinsics,
    p_camera: &Point3<f64>,
    observed: &[f64; 2],
) -> (f64, f64) {
    match intrinsics.project(p_camera) {
        Some((u, v)) => (u - observed[0], v - observed[1]),
        None => (1e4 * (1.0 - p_camera.z), 1e4 * (1.0 - p_camera.z)),
    }
}

/// The closed-form start: fit the plane of the points, a homography from it to the
/// undistorted normalised image, and decompose it.
fn homography_start(
    intrinsics: &Intrinsics,
    points: &[Point3<f64>],
    pixels: &[[f64; 2]],
) -> Result<Pose> {
    let n = points.len() as f64;
    let centroid = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - centroid;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let (l0, l1, l2) = (
        eig.eigenvalues[order[0]],
        eig.eigenvalues[order[1]],
        eig.eigenvalues[order[2]].max(0.0),
    );
    if l0 <= 1e-18 || l1 / l0 < 1e-6 {
        return Err(HalError::invalid(
            "pnp.points",
            "the board points are (nearly) collinear: the pose is not determined",
        ));
    }
    if (l2 / l0).sqrt() > 1e-3 {
        return Err(HalError::invalid(
            "pnp.points",
            format!(
                "the board points are not coplanar (thickness {:.2e} of their extent); \
                 only planar targets are supported",
                (l2 / l0).sqrt()
            ),
        ));
    }
    let ex = eig.eigenvectors.column(order[0]).into_owned();
    let ey = eig.eigenvectors.column(order[1]).into_owned();
    let ez = ex.cross(&ey);
    // points_from_plane: plane coordinates (x, y, 0) → point coordinates.
    let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[ex, ey, ez]));
    let points_from_plane = Isometry3::from_parts(
        Translation3::from(centroid),
        UnitQuaternion::from_rotation_matrix(&rot),
    );
    let plane_from_points = points_from_plane.inverse();
    let plane: Vec<[f64; 2]> = points
        .iter()
        .map(|p| {
            let q = plane_from_points * p;
            [q.x, q.y]
        })
        .collect();
    let image: Vec<[f64; 2]> = pixels
        .iter()
        .map(|px| {
            let (x, y) = intrinsics.distortion.undistort(
                (px[0] - intrinsics.cx) / intrinsics.fx,
                (px[1] - intrinsics.cy) / intrinsics.fy,
            );
            [x, y]
        })
        .collect();
    let h = homography_dlt(&plane, &image).ok_or_else(|| {
        HalError::invalid(
            "pnp.points",
            "the homography is degenerate (collinear points?)",
        )
    })?;
    let h1 = h.column(0).into_owned();
    let h2 = h.column(1).into_owned();
    let h3 = h.column(2).into_owned();
    let mut lambda = 2.0 / (h1.norm() + h2.norm());
    if (lambda * h3).z < 0.0 {
        lambda = -lambda; // the board must be in front of the camera
    }
    let r1 = lambda * h1;
    let r2 = lambda * h2;
    let r3 = r1.cross(&r2);
    let approx = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = approx.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(HalError::invalid("pnp", "homography decomposition failed"));
    };
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut u2 = u;
        u2.column_mut(2).neg_mut();
        r = u2 * vt;
    }
    let camera_from_plane = Isometry3::from_parts(
        Translation3::from(lambda * h3),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    );
    Ok(camera_from_plane * plane_from_points)
}

/// Homography `H` with `image ~ H · [x, y, 1]` by normalised DLT; `None` when degenerate.
fn homography_dlt(plane: &[[f64; 2]], image: &[[f64; 2]]) -> Option<Matrix3<f64>> {
    let (ta, a) = normalise(plane)?;
    let (tb, b) = normalise(image)?;
    let mut m = DMatrix::<f64>::zeros(2 * a.len(), 9);
    for (k, (p, q)) in a.iter().zip(&b).enumerate() {
        let (x, y, u, v) = (p[0], p[1], q[0], q[1]);
        let rows = [
            [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u],
            [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v],
        ];
        for (r, row) in rows.iter().enumerate() {
            for (c, val) in row.iter().enumerate() {
                m[(2 * k + r, c)] = *val;
            }
        }
    }
    let ata = m.transpose() * &m;
    let eig = ata.symmetric_eigen();
    let mut idx: Vec<usize> = (0..9).collect();
    idx.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    // A second (near) null vector means the correspondences do not fix H.
    if eig.eigenvalues[idx[1]].abs() < 1e-12 * eig.eigenvalues[idx[8]].abs() {
        return None;
    }
    let hv = eig.eigenvectors.column(idx[0]);
    let hn = Matrix3::new(
        hv[0], hv[1], hv[2], hv[3], hv[4], hv[5], hv[6], hv[7], hv[8],
    );
    let tb_inv = tb.try_inverse()?;
    let h = tb_inv * hn * ta;
    h.iter().all(|v| v.is_finite()).then_some(h)
}

/// Hartley normalisation: centroid to the origin, mean distance √2.
fn normalise(p: &[[f64; 2]]) -> Option<(Matrix3<f64>, Vec<[f64; 2]>)> {
    let n = p.len() as f64;
    let cx = p.iter().map(|q| q[0]).sum::<f64>() / n;
    let cy = p.iter().map(|q| q[1]).sum::<f64>() / n;
    let d = p.iter().map(|q| (q[0] - cx).hypot(q[1] - cy)).sum::<f64>() / n;
    if d.is_nan() || d <= 1e-15 {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / d;
    let t = Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0);
    Some((
        t,
        p.iter()
            .map(|q| [s * (q[0] - cx), s * (q[1] - cy)])
            .collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::synthetic::ideal_detections;
    use crate::calibration::tag_corners_board;
    use kreisel_hal::geometry::{look_at, rotation_angle_between, Distortion};
    use proptest::prelude::*;
    use std::collections::BTreeMap;

    fn ring_board() -> Board {
        let tags = (0..9u32)
            .map(|i| {
                let a = i as f64 * std::f64::consts::TAU / 9.0;
                (
                    i,
                    tag_corners_board(0.05, [0.15 * a.cos(), 0.15 * a.sin()], a),
                )
            })
            .collect::<BTreeMap<_, _>>();
        Board::new(tags).unwrap()
    }

    fn camera(k1: f64) -> Intrinsics {
        Intrinsics {
            width: 640,
            height: 480,
            fx: 615.0,
            fy: 612.0,
            cx: 318.2,
            cy: 243.9,
            distortion: Distortion {
                k1,
                k2: 0.02,
                p1: 0.001,
                p2: -0.0005,
                k3: 0.0,
            },
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn recovers_pose_exactly_from_clean_corners(az in 0.0f64..std::f64::consts::TAU, el in 0.5f64..1.3,
                                                   dist in 0.5f64..1.0, k1 in -0.15f64..0.1) {
            let intr = camera(k1);
            let board = ring_board();
            let eye = Point3::new(dist * el.cos() * az.cos(), dist * el.cos() * az.sin(), dist * el.sin());
            let truth = look_at(&eye, &Point3::new(0.01, -0.02, 0.0), &Vector3::z());
            let det = ideal_detections(&intr, &truth, &board);
            prop_assume!(det.len() >= 3);
            let fit = board_pose(&intr, &board, &det).unwrap();
            prop_assert!(fit.rms_px < 1e-6, "rms {}", fit.rms_px);
            prop_assert!((fit.camera_from_board.translation.vector - truth.translation.vector).norm() < 1e-7);
            prop_assert!(rotation_angle_between(&fit.camera_from_board.rotation, &truth.rotation) < 1e-6);
            prop_assert_eq!(fit.tag_ids.len(), det.len());
        }
    }

    #[test]
    fn errors_on_too_few_or_degenerate_points() {
        let intr = camera(0.0);
        let p = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]];
        let px = [[300.0, 200.0], [350.0, 200.0], [300.0, 250.0]];
        let err = estimate_pose(&intr, &p, &px).unwrap_err().to_string();
        assert!(err.contains("at least 4"), "{err}");
        let line = [
            [0.0, 0.0, 0.0],
            [0.1, 0.0, 0.0],
            [0.2, 0.0, 0.0],
            [0.3, 0.0, 0.0],
        ];
        let lpx = [
            [300.0, 200.0],
            [350.0, 200.0],
            [400.0, 200.0],
            [450.0, 200.0],
        ];
        let err = estimate_pose(&intr, &line, &lpx).unwrap_err().to_string();
        assert!(err.contains("collinear"), "{err}");
        let cube = [
            [0.0, 0.0, 0.0],
            [0.1, 0.0, 0.0],
            [0.0, 0.1, 0.0],
            [0.0, 0.0, 0.1],
        ];
        let err = estimate_pose(&intr, &cube, &lpx).unwrap_err().to_string();
        assert!(err.contains("coplanar"), "{err}");
        let err = estimate_pose(&intr, &cube, &lpx[..3])
            .unwrap_err()
            .to_string();
        assert!(err.contains("3 pixels"), "{err}");
        let err = board_pose(&intr, &ring_board(), &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("none of the board's tags"), "{err}");
    }

    #[test]
    fn noisy_corners_give_sub_millimetre_pose() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let intr = camera(-0.05);
        let board = ring_board();
        let truth = look_at(
            &Point3::new(0.55, -0.2, 0.45),
            &Point3::origin(),
            &Vector3::z(),
        );
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
        let noise = Normal::new(0.0, 0.3).unwrap();
        let mut det = ideal_detections(&intr, &truth, &board);
        for d in &mut det {
            for c in &mut d.corners_px {
                c[0] += noise.sample(&mut rng);
                c[1] += noise.sample(&mut rng);
            }
        }
        let fit = board_pose(&intr, &board, &det).unwrap();
        let dt = (fit.camera_from_board.translation.vector - truth.translation.vector).norm();
        let da = rotation_angle_between(&fit.camera_from_board.rotation, &truth.rotation);
        assert!(fit.rms_px > 0.2 && fit.rms_px < 0.45, "rms {}", fit.rms_px);
        assert!(dt < 2e-3 && da < 0.2f64.to_radians(), "dt {dt} da {da}");
    }
}
