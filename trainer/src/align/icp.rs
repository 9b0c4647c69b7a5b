//! Registration of one cloud onto another: robust point-to-plane ICP (Huber weights,
//! correspondences by kiddo nearest neighbours, distance and normal gating), a score that adds
//! a colour residual to the geometric one (to break geometric symmetries such as a box's), and
//! a global initial guess from principal axes (the 24 proper axis permutations / sign flips).

use super::cloud::{voxel_downsample, PointCloud};
use super::kdtree::PointIndex;
use kreisel_hal::geometry::Pose;
use kreisel_hal::{HalError, Result};
use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Rotation3, SymmetricEigen, Translation3, UnitQuaternion,
    Vector3, Vector6,
};

/// A target cloud with its nearest-neighbour index, built once and registered against many
/// times.
pub struct IcpTarget {
    cloud: PointCloud,
    index: PointIndex,
}

impl IcpTarget {
    /// Indexes `cloud`, which must have normals (point-to-plane).
    pub fn new(cloud: PointCloud) -> Result<Self> {
        cloud.validate("target")?;
        if !cloud.has_normals() {
            return Err(HalError::invalid(
                "target.normals",
                "point-to-plane ICP needs a target with normals",
            ));
        }
        let index = PointIndex::new(&cloud.points_m);
        Ok(IcpTarget { cloud, index })
    }

    /// The indexed cloud.
    pub fn cloud(&self) -> &PointCloud {
        &self.cloud
    }
}

/// Settings of [`icp_point_to_plane`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpConfig {
    /// Iterations at most.
    pub max_iterations: u32,
    /// Correspondences further apart than this are dropped in the first iteration, metres.
    pub start_correspondence_m: f64,
    /// The gate shrinks by `gate_shrink` per iteration down to this, metres.
    pub final_correspondence_m: f64,
    /// Factor the correspondence gate is multiplied by per iteration (0 < f ≤ 1).
    pub gate_shrink: f64,
    /// Huber threshold of the point-to-plane residual, metres.
    pub huber_m: f64,
    /// Correspondences whose normals differ by more than this angle are dropped, radians.
    pub max_normal_angle_rad: f64,
    /// Converged when an update moves by less than this rotation (radians) …
    pub converged_rotation_rad: f64,
    /// … and less than this translation (metres).
    pub converged_translation_m: f64,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            max_iterations: 40,
            start_correspondence_m: 0.03,
            final_correspondence_m: 0.005,
            gate_shrink: 0.8,
            huber_m: 0.002,
            max_normal_angle_rad: 60f64.to_radians(),
            converged_rotation_rad: 1e-5,
            converged_translation_m: 1e-6,
        }
    }
}

/// The outcome of ICP.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpResult {
    /// The estimated transform, `target_from_source`.
    pub target_from_source: Pose,
    /// Iterations run.
    pub iterations: u32,
    /// Whether the last update was below the convergence thresholds.
    pub converged: bool,
}

/// Robust point-to-plane ICP of `source` onto `target` from `initial` (`target_from_source`).
/// Each iteration pairs every source point with its nearest target point, drops pairs further
/// than the (shrinking) gate or with normals too far apart, and solves the linearised
/// point-to-plane least squares with Huber weights.
pub fn icp_point_to_plane(
    source: &PointCloud,
    target: &IcpTarget,
    initial: &Pose,
    config: &IcpConfig,
) -> Result<IcpResult> {
    source.validate("source")?;
    if source.is_empty() {
        return Err(HalError::invalid("source", "the cloud is empty"));
    }
    let use_normals = source.has_normals();
    let cos_gate = config.max_normal_angle_rad.cos();
    let mut t = *initial;
    let mut gate = config.start_correspondence_m;
    let mut converged = false;
    let mut iterations = 0;
    for _ in 0..config.max_iterations {
        iterations += 1;
        let mut a = Matrix6::<f64>::zeros();
        let mut b = Vector6::<f64>::zeros();
        let mut pairs = 0usize;
        for (i, p) in source.points_m.iter().enumerate() {
            let q = t * p;
            let Some((j, d2)) = target.index.nearest(&q) else {
                continue;
            };
            if d2 > gate * gate {
                continue;
            }
            let n = target.cloud.normals[j];
            if use_normals && (t.rotation * source.normals[i]).dot(&n) < cos_gate {
                continue;
            }
            let r = n.dot(&(q - target.cloud.points_m[j]));
            let w = if r.abs() <= config.huber_m {
                1.0
            } else {
                config.huber_m / r.abs()
            };
            let c = q.coords.cross(&n);
            let jrow = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
            a += w * jrow * jrow.transpose();
            b -= w * r * jrow;
            pairs += 1;
        }
        if pairs < 6 {
            break;
        }
        // Levenberg-style damping keeps degenerate directions (a plane slides) in place.
        let damping = 1e-9 * a.trace().max(1e-12);
        let a = a + Matrix6::identity() * damping;
        let Some(x) = a.cholesky().map(|c| c.solve(&b)) else {
            break;
        };
        let omega = Vector3::new(x[0], x[1], x[2]);
        let v = Vector3::new(x[3], x[4], x[5]);
        let step = Isometry3::from_parts(
            Translation3::from(v),
            UnitQuaternion::from_scaled_axis(omega),
        );
        t = step * t;
        gate = (gate * config.gate_shrink).max(config.final_correspondence_m);
        if omega.norm() < config.converged_rotation_rad
            && v.norm() < config.converged_translation_m
            && gate <= config.final_correspondence_m
        {
            converged = true;
            break;
        }
    }
    Ok(IcpResult {
        target_from_source: t,
        iterations,
        converged,
    })
}

/// How well `source` moved by `target_from_source` fits `target`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitQuality {
    /// RMS of the point-to-plane distances of the inlier pairs, metres.
    pub residual_rms_m: f64,
    /// RMS colour difference of the inlier pairs, RGB scaled to [0, 1] (Euclidean over the
    /// three channels).
    pub colour_rms: f64,
    /// Fraction of source points with a target point within the inlier distance (and normals
    /// within the gate).
    pub overlap: f64,
    /// Number of inlier pairs.
    pub inliers: usize,
    /// The combined score (lower is better): mean over source points of a truncated quadratic
    /// of the point-to-plane distance (1 for a point without a partner) plus `colour_weight` ×
    /// the mean over inliers of a truncated quadratic of the colour difference.
    pub score: f64,
}

/// Scoring settings of [`fit_quality`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreConfig {
    /// A pair is an inlier when its points are this close, metres.
    pub inlier_m: f64,
    /// Scale of the geometric term: a distance of this many metres costs 1 (truncated there).
    pub geometric_scale_m: f64,
    /// Scale of the colour term (RGB in [0, 1]): a difference of this costs 1 (truncated).
    pub colour_scale: f64,
    /// Weight of the colour term against the geometric one.
    pub colour_weight: f64,
    /// Pairs with normals further apart than this angle are not inliers, radians.
    pub max_normal_angle_rad: f64,
}

impl Default for ScoreConfig {
    fn default() -> Self {
        ScoreConfig {
            inlier_m: 0.004,
            geometric_scale_m: 0.004,
            colour_scale: 0.25,
            colour_weight: 1.0,
            max_normal_angle_rad: 60f64.to_radians(),
        }
    }
}

/// Residual, colour residual, overlap and score of a registration.
pub fn fit_quality(
    source: &PointCloud,
    target: &IcpTarget,
    target_from_source: &Pose,
    config: &ScoreConfig,
) -> FitQuality {
    let use_normals = source.has_normals();
    let cos_gate = config.max_normal_angle_rad.cos();
    let mut sum_r2 = 0.0;
    let mut sum_c2 = 0.0;
    let mut geo_cost = 0.0;
    let mut colour_cost = 0.0;
    let mut inliers = 0usize;
    for (i, p) in source.points_m.iter().enumerate() {
        let q = target_from_source * p;
        let Some((j, d2)) = target.index.nearest(&q) else {
            geo_cost += 1.0;
            continue;
        };
        let n = target.cloud.normals[j];
        let normal_ok =
            !use_normals || (target_from_source.rotation * source.normals[i]).dot(&n) >= cos_gate;
        if d2 > config.inlier_m * config.inlier_m || !normal_ok {
            geo_cost += 1.0;
            continue;
        }
        let r = n.dot(&(q - target.cloud.points_m[j]));
        sum_r2 += r * r;
        geo_cost += (r * r / (config.geometric_scale_m * config.geometric_scale_m)).min(1.0);
        let (cs, ct) = (source.colours_rgb[i], target.cloud.colours_rgb[j]);
        let dc2: f64 = (0..3)
            .map(|k| ((cs[k] as f64 - ct[k] as f64) / 255.0).powi(2))
            .sum();
        sum_c2 += dc2;
        colour_cost += (dc2 / (config.colour_scale * config.colour_scale)).min(1.0);
        inliers += 1;
    }
    let n = source.len().max(1) as f64;
    let k = inliers.max(1) as f64;
    FitQuality {
        residual_rms_m: if inliers > 0 {
            (sum_r2 / k).sqrt()
        } else {
            f64::INFINITY
        },
        colour_rms: if inliers > 0 {
            (sum_c2 / k).sqrt()
        } else {
            f64::INFINITY
        },
        overlap: inliers as f64 / n,
        inliers,
        score: geo_cost / n + config.colour_weight * colour_cost / k
            + if inliers == 0 { 1.0 } else { 0.0 },
    }
}

/// The principal axes of a cloud: centroid and a right-handed rotation whose columns are the
/// axes of decreasing variance.
pub fn principal_axes(cloud: &PointCloud) -> (Point3<f64>, Rotation3<f64>) {
    let c = cloud.centroid();
    let mut cov = Matrix3::zeros();
    for p in &cloud.points_m {
        let d = p - c;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|a, b| eig.eigenvalues[*b].total_cmp(&eig.eigenvalues[*a]));
    let mut m = Matrix3::from_columns(&[
        eig.eigenvectors.column(idx[0]).into_owned(),
        eig.eigenvectors.column(idx[1]).into_owned(),
        eig.eigenvectors.column(idx[2]).into_owned(),
    ]);
    if m.determinant() < 0.0 {
        m.set_column(2, &(-m.column(2).into_owned()));
    }
    (c, Rotation3::from_matrix_unchecked(m))
}

/// The 24 rotations of the cube: signed permutation matrices with determinant +1.
pub fn cube_rotations() -> Vec<Rotation3<f64>> {
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut out = Vec::with_capacity(24);
    for p in perms {
        for signs in 0..8u32 {
            let mut m = Matrix3::zeros();
            for (row, col) in p.iter().enumerate() {
                let s = if signs >> row & 1 == 1 { -1.0 } else { 1.0 };
                m[(row, *col)] = s;
            }
            if m.determinant() > 0.0 {
                out.push(Rotation3::from_matrix_unchecked(m));
            }
        }
    }
    out
}

/// Initial guesses of `target_from_source` from principal axes: every proper way of mapping
/// the source's axes onto the target's (24), centroid onto centroid.
pub fn principal_axis_candidates(source: &PointCloud, target: &PointCloud) -> Vec<Pose> {
    let (cs, es) = principal_axes(source);
    let (ct, et) = principal_axes(target);
    cube_rotations()
        .into_iter()
        .map(|p| {
            let r = et * p * es.inverse();
            let q = UnitQuaternion::from_rotation_matrix(&r);
            let t = ct.coords - (q * cs.coords);
            Isometry3::from_parts(Translation3::from(t), q)
        })
        .collect()
}

/// Settings of [`register`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegisterConfig {
    /// Voxel of the thinned clouds every candidate is tried on, metres.
    pub coarse_voxel_m: f64,
    /// ICP on the thinned clouds.
    pub coarse_icp: IcpConfig,
    /// Candidates refined at full resolution after the coarse round.
    pub refine_best: usize,
    /// ICP at full resolution.
    pub fine_icp: IcpConfig,
    /// Scoring (coarse and fine).
    pub score: ScoreConfig,
}

impl Default for RegisterConfig {
    fn default() -> Self {
        RegisterConfig {
            coarse_voxel_m: 0.006,
            coarse_icp: IcpConfig {
                max_iterations: 25,
                start_correspondence_m: 0.04,
                final_correspondence_m: 0.01,
                ..IcpConfig::default()
            },
            refine_best: 4,
            fine_icp: IcpConfig::default(),
            score: ScoreConfig::default(),
        }
    }
}

/// The result of [`register`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registration {
    /// The best `target_from_source` found.
    pub target_from_source: Pose,
    /// Its fit.
    pub quality: FitQuality,
    /// Candidates tried.
    pub candidates: usize,
}

/// Global registration with no initial guess: every principal-axis candidate (plus `extra`
/// guesses) is refined by ICP on thinned clouds and scored (geometry + colour); the best
/// `refine_best` are refined again at full resolution and the best score wins.
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    extra: &[Pose],
    config: &RegisterConfig,
) -> Result<Registration> {
    if source.is_empty() {
        return Err(HalError::invalid("source", "the cloud is empty"));
    }
    if target.is_empty() {
        return Err(HalError::invalid("target", "the cloud is empty"));
    }
    let coarse_source = voxel_downsample(source, config.coarse_voxel_m);
    let coarse_target = IcpTarget::new(voxel_downsample(target, config.coarse_voxel_m))?;
    let fine_target = IcpTarget::new(target.clone())?;
    let mut candidates = principal_axis_candidates(source, target);
    candidates.extend_from_slice(extra);
    let mut coarse: Vec<(Pose, f64)> = Vec::with_capacity(candidates.len());
    let coarse_score = ScoreConfig {
        inlier_m: config.score.inlier_m.max(config.coarse_voxel_m),
        geometric_scale_m: config.score.geometric_scale_m.max(config.coarse_voxel_m),
        ..config.score
    };
    for c in &candidates {
        let r = icp_point_to_plane(&coarse_source, &coarse_target, c, &config.coarse_icp)?;
        let q = fit_quality(
            &coarse_source,
            &coarse_target,
            &r.target_from_source,
            &coarse_score,
        );
        coarse.push((r.target_from_source, q.score));
    }
    coarse.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut best: Option<(Pose, FitQuality)> = None;
    for (pose, _) in coarse.iter().take(config.refine_best.max(1)) {
        let r = icp_point_to_plane(source, &fine_target, pose, &config.fine_icp)?;
        let q = fit_quality(source, &fine_target, &r.target_from_source, &config.score);
        if best.as_ref().is_none_or(|(_, b)| q.score < b.score) {
            best = Some((r.target_from_source, q));
        }
    }
    let (target_from_source, quality) = best.ok_or_else(|| {
        HalError::invalid("register", "no candidate survived (no correspondences)")
    })?;
    Ok(Registration {
        target_from_source,
        quality,
        candidates: candidates.len(),
    })
}
