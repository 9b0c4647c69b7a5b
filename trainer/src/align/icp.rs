//! Registration of one cloud onto another: robust point-to-plane ICP (Huber weights,
//! correspondences by kiddo nearest neighbours, distance and normal gating), a score that adds
//! a colour residual to the geometric one (to break geometric symmetries such as a box's), and
//! a global initial guess from principal axes (the 24 proper axis permutations / sign flips).

use super::cloud::{voxel_downsample, PointCloud};
use super::kdtree::PointIndex;
use crate::error::{Result, TrainError};
use kreisel_hal::geometry::Pose;
use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Rotation3, SymmetricEigen, Translation3, UnitQuaternion,
    Vector3, Vector6,
};

/// A target cloud with its nearest-neighbour index, built once and registered against many
/// times.
pub struct IcpTarget {
    cloud: PointCloud,
    index: PointIndex,
    /// Per point, the gradient of each [`chromaticity`] channel in the tangent plane (1/m).
    colour_gradients: Vec<[Vector3<f64>; 3]>,
}

impl IcpTarget {
    /// Indexes `cloud`, which must have normals (point-to-plane).
    pub fn new(cloud: PointCloud) -> Result<Self> {
        cloud.validate("target")?;
        if !cloud.has_normals() {
            return Err(TrainError::invalid(
                "target.normals",
                "point-to-plane ICP needs a target with normals",
            ));
        }
        let index = PointIndex::new(&cloud.points_m);
        let colour_gradients = colour_gradients(&cloud, &index, 12);
        Ok(IcpTarget {
            cloud,
            index,
            colour_gradients,
        })
    }

    /// The indexed cloud.
    pub fn cloud(&self) -> &PointCloud {
        &self.cloud
    }
}

/// The gradient of each chromaticity channel in every point's tangent plane, by least squares
/// over its `k` nearest neighbours (as in Park, Zhou & Koltun, "Colored point cloud
/// registration revisited", ICCV 2017).
fn colour_gradients(cloud: &PointCloud, index: &PointIndex, k: usize) -> Vec<[Vector3<f64>; 3]> {
    let chroma: Vec<[f64; 3]> = cloud.colours_rgb.iter().map(|c| chromaticity(*c)).collect();
    cloud
        .points_m
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let n = cloud.normals[i];
            let tangent = Matrix3::identity() - n * n.transpose();
            let mut a = Matrix3::zeros();
            let mut b = [Vector3::zeros(); 3];
            for (j, _) in index
                .nearest_k(p, k + 1)
                .into_iter()
                .filter(|(j, _)| *j != i)
            {
                let u = tangent * (cloud.points_m[j] - p);
                a += u * u.transpose();
                for ch in 0..3 {
                    b[ch] += u * (chroma[j][ch] - chroma[i][ch]);
                }
            }
            // The normal direction is pinned to zero gradient; a small ridge keeps flat
            // neighbourhoods solvable.
            let a = a + n * n.transpose() * (a.trace() + 1e-12) + Matrix3::identity() * 1e-9;
            match a.try_inverse() {
                Some(inv) => [0, 1, 2].map(|ch| tangent * (inv * b[ch])),
                None => [Vector3::zeros(); 3],
            }
        })
        .collect()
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
    /// Weight of the colour residuals (chromaticity difference along the target's colour
    /// gradient, coloured ICP); 0 for geometry only. Constrains what geometry cannot: a box
    /// sliding along its faces, a cylinder turning about its axis.
    pub colour_weight: f64,
    /// Scale of a point-to-plane residual: residuals are divided by it, metres.
    pub geometric_sigma_m: f64,
    /// Scale of a chromaticity residual.
    pub colour_sigma: f64,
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
            colour_weight: 1.0,
            geometric_sigma_m: 0.001,
            colour_sigma: 0.05,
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
        return Err(TrainError::invalid("source", "the cloud is empty"));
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
            let jrow = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z) / config.geometric_sigma_m;
            let r = r / config.geometric_sigma_m;
            a += w * jrow * jrow.transpose();
            b -= w * r * jrow;
            pairs += 1;
            if config.colour_weight > 0.0 {
                let (cs, ct) = (
                    chromaticity(source.colours_rgb[i]),
                    chromaticity(target.cloud.colours_rgb[j]),
                );
                let d = q - target.cloud.points_m[j];
                let huber_c = 2.0;
                for ch in 0..3 {
                    let g = target.colour_gradients[j][ch];
                    let rc = (ct[ch] + g.dot(&d) - cs[ch]) / config.colour_sigma;
                    let wc = config.colour_weight
                        * if rc.abs() <= huber_c {
                            1.0
                        } else {
                            huber_c / rc.abs()
                        };
                    let gc = q.coords.cross(&g);
                    let jc = Vector6::new(gc.x, gc.y, gc.z, g.x, g.y, g.z) / config.colour_sigma;
                    a += wc * jc * jc.transpose();
                    b -= wc * rc * jc;
                }
            }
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
    /// RMS difference of the [`chromaticity`] of the inlier pairs (Euclidean over the three
    /// channels).
    pub colour_rms: f64,
    /// Fraction of source points with a target point within the inlier distance (and normals
    /// within the gate).
    pub overlap: f64,
    /// Number of inlier pairs.
    pub inliers: usize,
    /// Mean over the inliers of the truncated quadratic of the point-to-plane distance.
    pub geometric_cost: f64,
    /// Mean over the inliers of the truncated quadratic of the chromaticity difference.
    pub colour_cost: f64,
    /// The combined score (lower is better):
    /// `overlap_weight · (1 − overlap) + geometric_cost + colour_weight · colour_cost`.
    /// Non-overlap is only mildly penalised: two placements legitimately see different faces
    /// (each hides the face it stands on), and a geometrically symmetric but wrong candidate
    /// often overlaps *more* (a box's bottom laid onto its top), so colour must be able to win.
    pub score: f64,
}

/// Scoring settings of [`fit_quality`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreConfig {
    /// A pair is an inlier when its points are this close, metres.
    pub inlier_m: f64,
    /// Scale of the geometric term: a distance of this many metres costs 1 (truncated there).
    pub geometric_scale_m: f64,
    /// Scale of the colour term ([`chromaticity`] difference): a difference of this costs 1
    /// (truncated).
    pub colour_scale: f64,
    /// Weight of the colour term against the geometric one.
    pub colour_weight: f64,
    /// Pairs with normals further apart than this angle are not inliers, radians.
    pub max_normal_angle_rad: f64,
    /// Weight of the non-overlapping fraction.
    pub overlap_weight: f64,
}

impl Default for ScoreConfig {
    fn default() -> Self {
        ScoreConfig {
            inlier_m: 0.004,
            geometric_scale_m: 0.004,
            colour_scale: 0.1,
            colour_weight: 2.0,
            max_normal_angle_rad: 60f64.to_radians(),
            overlap_weight: 0.5,
        }
    }
}

/// Colour without its brightness: `rgb / (r + g + b + 30)` (the offset keeps dark, noisy
/// pixels near grey). Shading differs between sequences (another face points at the light);
/// the hue of a print does not.
pub fn chromaticity(rgb: [u8; 3]) -> [f64; 3] {
    let [r, g, b] = rgb.map(|v| v as f64);
    let s = r + g + b + 30.0;
    [r / s, g / s, b / s]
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
            continue;
        };
        let n = target.cloud.normals[j];
        let normal_ok =
            !use_normals || (target_from_source.rotation * source.normals[i]).dot(&n) >= cos_gate;
        if d2 > config.inlier_m * config.inlier_m || !normal_ok {
            continue;
        }
        let r = n.dot(&(q - target.cloud.points_m[j]));
        sum_r2 += r * r;
        geo_cost += (r * r / (config.geometric_scale_m * config.geometric_scale_m)).min(1.0);
        let (cs, ct) = (source.colours_rgb[i], target.cloud.colours_rgb[j]);
        let (ks, kt) = (chromaticity(cs), chromaticity(ct));
        let dc2: f64 = (0..3).map(|k| (ks[k] - kt[k]).powi(2)).sum();
        sum_c2 += dc2;
        colour_cost += (dc2 / (config.colour_scale * config.colour_scale)).min(1.0);
        inliers += 1;
    }
    let n = source.len().max(1) as f64;
    let k = inliers.max(1) as f64;
    let overlap = inliers as f64 / n;
    let (geometric_cost, colour_cost) = if inliers > 0 {
        (geo_cost / k, colour_cost / k)
    } else {
        (1.0, 1.0)
    };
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
        overlap,
        inliers,
        geometric_cost,
        colour_cost,
        score: config.overlap_weight * (1.0 - overlap)
            + geometric_cost
            + config.colour_weight * colour_cost,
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

pub use kreisel_runtime::refine::spread_rotations;

/// Initial guesses that turn the source about its centroid by [`spread_rotations`] and put
/// its centroid on the target's.
pub fn spread_candidates(source: &PointCloud, target: &PointCloud, n: usize) -> Vec<Pose> {
    let (cs, ct) = (source.centroid(), target.centroid());
    spread_rotations(n)
        .into_iter()
        .map(|q| {
            let t = ct.coords - (q * cs.coords);
            Isometry3::from_parts(Translation3::from(t), q)
        })
        .collect()
}

/// At most `max_points` of `cloud`: every k-th point (k as small as possible), in order.
fn thin(cloud: &PointCloud, max_points: usize) -> PointCloud {
    let n = cloud.len();
    if n <= max_points.max(1) {
        return cloud.clone();
    }
    let stride = n.div_ceil(max_points.max(1));
    let pick = |i: &usize| i.is_multiple_of(stride);
    PointCloud {
        points_m: (0..n).filter(pick).map(|i| cloud.points_m[i]).collect(),
        normals: if cloud.has_normals() {
            (0..n).filter(pick).map(|i| cloud.normals[i]).collect()
        } else {
            Vec::new()
        },
        colours_rgb: (0..n).filter(pick).map(|i| cloud.colours_rgb[i]).collect(),
    }
}

/// Settings of [`register`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegisterConfig {
    /// Voxel of the thinned clouds every candidate is tried on, metres.
    pub coarse_voxel_m: f64,
    /// ICP on the thinned clouds.
    pub coarse_icp: IcpConfig,
    /// Evenly spread rotations tried besides the 24 principal-axis candidates.
    pub spread_candidates: usize,
    /// Distinct candidates refined after the coarse round (on the source thinned to
    /// `medium_voxel_m`, against the full target); the best is polished at full resolution.
    pub refine_best: usize,
    /// Source points at most in the coarse round (4× that in the refinement round, 16× in the
    /// polish): an evenly strided subset beyond, so a huge bogus cloud costs no more than a
    /// real one.
    pub max_search_points: usize,
    /// Voxel of the source in the refinement round, metres.
    pub medium_voxel_m: f64,
    /// Coarse results closer than this rotation (radians) …
    pub distinct_rotation_rad: f64,
    /// … and this translation (metres) count as one candidate.
    pub distinct_translation_m: f64,
    /// ICP at full resolution.
    pub fine_icp: IcpConfig,
    /// Scoring (coarse and fine).
    pub score: ScoreConfig,
}

impl Default for RegisterConfig {
    fn default() -> Self {
        RegisterConfig {
            coarse_voxel_m: 0.008,
            spread_candidates: 48,
            coarse_icp: IcpConfig {
                max_iterations: 15,
                colour_weight: 0.0,
                start_correspondence_m: 0.04,
                final_correspondence_m: 0.01,
                ..IcpConfig::default()
            },
            refine_best: 4,
            medium_voxel_m: 0.004,
            max_search_points: 1500,
            distinct_rotation_rad: 10f64.to_radians(),
            distinct_translation_m: 0.01,
            fine_icp: IcpConfig {
                max_iterations: 20,
                start_correspondence_m: 0.012,
                ..IcpConfig::default()
            },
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

/// Global registration with no initial guess: every principal-axis candidate, the evenly
/// spread rotations and the `extra` guesses are refined by ICP on thinned clouds and scored
/// (geometry + colour); the best `refine_best` distinct results are refined again on a
/// less thinned source, the best score wins and is polished at full resolution.
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    extra: &[Pose],
    config: &RegisterConfig,
) -> Result<Registration> {
    if source.is_empty() {
        return Err(TrainError::invalid("source", "the cloud is empty"));
    }
    if target.is_empty() {
        return Err(TrainError::invalid("target", "the cloud is empty"));
    }
    let coarse_source = thin(
        &voxel_downsample(source, config.coarse_voxel_m),
        config.max_search_points,
    );
    let coarse_target = IcpTarget::new(voxel_downsample(target, config.coarse_voxel_m))?;
    let fine_target = IcpTarget::new(target.clone())?;
    let mut candidates = principal_axis_candidates(source, target);
    candidates.extend(spread_candidates(source, target, config.spread_candidates));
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
    // Many candidates fall into the same minimum: keep the best of each distinct pose.
    let mut distinct: Vec<Pose> = Vec::new();
    for (pose, _) in &coarse {
        let same = distinct.iter().any(|d| {
            let delta = d.inverse() * pose;
            delta.rotation.angle() < config.distinct_rotation_rad
                && delta.translation.vector.norm() < config.distinct_translation_m
        });
        if !same {
            distinct.push(*pose);
            if distinct.len() >= config.refine_best.max(1) {
                break;
            }
        }
    }
    let medium_source = thin(
        &voxel_downsample(source, config.medium_voxel_m),
        4 * config.max_search_points,
    );
    let polish_source = thin(source, 16 * config.max_search_points);
    let mut best: Option<(Pose, f64)> = None;
    for pose in &distinct {
        let r = icp_point_to_plane(&medium_source, &fine_target, pose, &config.fine_icp)?;
        let q = fit_quality(
            &medium_source,
            &fine_target,
            &r.target_from_source,
            &config.score,
        );
        if best.as_ref().is_none_or(|(_, b)| q.score < *b) {
            best = Some((r.target_from_source, q.score));
        }
    }
    let best = match best {
        Some((pose, _)) => {
            let r = icp_point_to_plane(&polish_source, &fine_target, &pose, &config.fine_icp)?;
            let q = fit_quality(source, &fine_target, &r.target_from_source, &config.score);
            Some((r.target_from_source, q))
        }
        None => None,
    };
    let (target_from_source, quality) = best.ok_or_else(|| {
        TrainError::invalid("register", "no candidate survived (no correspondences)")
    })?;
    Ok(Registration {
        target_from_source,
        quality,
        candidates: candidates.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points every `step_m` on the six faces of an axis-aligned box, with outward normals and
    /// a colour per face.
    fn box_surface(centre: [f64; 3], size: [f64; 3], step_m: f64, cloud: &mut PointCloud) {
        let c = Vector3::from(centre);
        let h = Vector3::from(size) / 2.0;
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                let nu = (size[u] / step_m).round() as i64;
                let nv = (size[v] / step_m).round() as i64;
                for i in 0..=nu {
                    for j in 0..=nv {
                        let mut p = Vector3::zeros();
                        p[axis] = sign * h[axis];
                        p[u] = -h[u] + i as f64 * step_m;
                        p[v] = -h[v] + j as f64 * step_m;
                        let mut n = Vector3::zeros();
                        n[axis] = sign;
                        cloud.points_m.push(Point3::from(c + p));
                        cloud.normals.push(n);
                        let k = (axis * 2 + (sign > 0.0) as usize) as u8;
                        cloud.colours_rgb.push([40 * k, 200 - 30 * k, 90 + 20 * k]);
                    }
                }
            }
        }
    }

    /// An asymmetric object: a box with a smaller box standing off-centre on it.
    fn asymmetric_object() -> PointCloud {
        let mut c = PointCloud::default();
        box_surface([0.0, 0.0, 0.0], [0.12, 0.07, 0.04], 0.003, &mut c);
        box_surface([0.03, 0.015, 0.035], [0.04, 0.03, 0.03], 0.003, &mut c);
        c
    }

    fn pose(axis: Vector3<f64>, angle_deg: f64, t: [f64; 3]) -> Pose {
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_axis_angle(
                &nalgebra::Unit::new_normalize(axis),
                angle_deg.to_radians(),
            ),
        )
    }

    #[test]
    fn icp_recovers_a_known_transform() {
        let target = asymmetric_object();
        let target_from_source = pose(Vector3::new(0.3, -1.0, 0.5), 12.0, [0.012, -0.008, 0.005]);
        let source = target.transformed(&target_from_source.inverse());
        let t = IcpTarget::new(target).unwrap();
        let r = icp_point_to_plane(&source, &t, &Pose::identity(), &IcpConfig::default()).unwrap();
        let d = r.target_from_source.inverse() * target_from_source;
        assert!(d.rotation.angle() < 1e-5, "{}", d.rotation.angle());
        assert!(
            d.translation.vector.norm() < 1e-6,
            "{}",
            d.translation.vector.norm()
        );
        let q = fit_quality(&source, &t, &r.target_from_source, &ScoreConfig::default());
        assert!(q.residual_rms_m < 1e-6 && q.overlap > 0.9, "{q:?}");
        // From the wrong start it does not pretend: far off, the fit is visibly worse.
        let q_bad = fit_quality(&source, &t, &Pose::identity(), &ScoreConfig::default());
        assert!(q_bad.score > q.score + 0.1, "{q_bad:?}");
    }

    #[test]
    fn global_registration_needs_no_initial_guess() {
        let target = asymmetric_object();
        for (axis, angle) in [
            (Vector3::new(1.0, 0.2, 0.0), 170.0),
            (Vector3::new(0.0, 0.4, 1.0), 95.0),
            (Vector3::new(-0.5, 1.0, 0.7), 60.0),
        ] {
            let target_from_source = pose(axis, angle, [0.05, 0.02, -0.03]);
            let source = target.transformed(&target_from_source.inverse());
            let r = register(&source, &target, &[], &RegisterConfig::default()).unwrap();
            let d = r.target_from_source.inverse() * target_from_source;
            assert!(d.rotation.angle().to_degrees() < 0.01, "{angle}: {d:?}");
            assert!(d.translation.vector.norm() < 1e-4, "{angle}: {d:?}");
        }
    }

    #[test]
    fn the_24_cube_rotations_are_distinct_and_proper() {
        let r = cube_rotations();
        assert_eq!(r.len(), 24);
        for (i, a) in r.iter().enumerate() {
            assert!((a.matrix().determinant() - 1.0).abs() < 1e-12);
            for b in &r[i + 1..] {
                assert!(a.angle_to(b) > 1.0);
            }
        }
    }

    #[test]
    fn spread_rotations_cover_so3_without_clusters() {
        let r = spread_rotations(48);
        assert_eq!(r.len(), 48);
        let mut worst_gap: f64 = 0.0;
        for a in &r {
            for b in &r {
                if !std::ptr::eq(a, b) {
                    assert!(a.angle_to(b) > 10f64.to_radians());
                }
            }
        }
        // Every one of many test rotations has a sample within 60°.
        for t in spread_rotations(500) {
            let nearest = r
                .iter()
                .map(|a| a.angle_to(&t))
                .fold(f64::INFINITY, f64::min);
            worst_gap = worst_gap.max(nearest);
        }
        assert!(worst_gap < 60f64.to_radians(), "{}", worst_gap.to_degrees());
    }

    #[test]
    fn chromaticity_ignores_brightness() {
        let a = chromaticity([200, 100, 50]);
        let b = chromaticity([100, 50, 25]);
        let diff: f64 = (0..3).map(|k| (a[k] - b[k]).abs()).sum();
        assert!(diff < 0.1, "{a:?} {b:?}");
        let c = chromaticity([50, 100, 200]);
        assert!((a[2] - c[2]).abs() > 0.3);
    }
}
