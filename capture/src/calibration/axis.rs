//! The turntable axis from the board poses over one rotation, and `camera_from_base`.
//!
//! As in the thesis, the turntable is treated as fixed and the camera as moving: the camera
//! centres seen from the board, `c_i = board_from_camera_i · 0`, lie on a circle around the
//! axis. The plane of that circle (SVD) gives the axis direction; its centre gives a point on
//! the axis. The centre is found two ways and both are reported:
//! - least squares: the algebraic (Kåsa) circle fit, refined geometrically (Levenberg–Marquardt
//!   on `|p_i − c| − r`);
//! - the thesis's grid search: cells in a window around the centroid of the points, cost
//!   `Σ |r̄ − r_i|`, refined coarse to fine.
//!
//! `camera_from_base` uses the least-squares centre. Base frame: origin at the axis ∩ the
//! board plane (board `z = 0` is the platter top), `z` along the axis toward the camera, `x`
//! the board's `x` projected onto the plane normal to the axis *at turntable angle 0*.
//!
//! Every check that fails names the frames at fault, so the operator knows which images to
//! look at: too few frames, too few tags in a frame, a frame's reprojection error, a partial
//! rotation (with the covered range), circle residuals, reported angles that disagree.

use super::detect::TagDetection;
use super::pnp::{board_pose, PnpResult};
use super::solve::{minimise, Residuals};
use super::{deg, Board};
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::geometry::{Intrinsics, Pose};
use nalgebra::{
    DVector, Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use std::f64::consts::{PI, TAU};

/// One frame of the rotation: where the board was, how well it fitted, which tags were seen.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisFrame {
    /// A name for messages (the image file, or `"seq 0 stop 12"`).
    pub label: String,
    /// The board pose in this frame ([`PnpResult::camera_from_board`]).
    pub camera_from_board: Pose,
    /// The pose's reprojection RMS, pixels.
    pub rms_px: f64,
    /// The tags whose corners were used.
    pub tag_ids: Vec<u32>,
    /// The angle the turntable reported for this frame, if known (radians, counter-clockwise
    /// seen from above). Either every frame has one or none does.
    pub turntable_angle_rad: Option<f64>,
}

impl AxisFrame {
    /// The frame from a pose fit.
    pub fn from_pnp(
        label: impl Into<String>,
        pnp: &PnpResult,
        turntable_angle_rad: Option<f64>,
    ) -> Self {
        AxisFrame {
            label: label.into(),
            camera_from_board: pnp.camera_from_board,
            rms_px: pnp.rms_px,
            tag_ids: pnp.tag_ids.clone(),
            turntable_angle_rad,
        }
    }
}

/// The detections of one image of the rotation.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameDetections {
    /// A name for messages.
    pub label: String,
    /// What the detector found.
    pub detections: Vec<TagDetection>,
    /// The angle the turntable reported, if known (see [`AxisFrame::turntable_angle_rad`]).
    pub turntable_angle_rad: Option<f64>,
}

/// Thresholds of the checks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisCheckConfig {
    /// Fewer frames than this are refused.
    pub min_frames: usize,
    /// Board tags a frame must show (their corners fix the pose).
    pub min_tags_per_frame: usize,
    /// A frame whose pose reprojects worse than this (RMS, pixels) is refused: a wrong board
    /// description, a misdetection or a blurred image.
    pub max_frame_rms_px: f64,
    /// The frames must cover at least this much of the turn.
    pub min_coverage_rad: f64,
    /// RMS of the radial and out-of-plane residuals of the camera centres, millimetres.
    pub max_residual_rms_mm: f64,
    /// Largest radial or out-of-plane residual of one frame, millimetres.
    pub max_frame_residual_mm: f64,
    /// Largest disagreement between recovered and reported turntable angles (after removing
    /// their common offset), radians.
    pub max_angle_error_rad: f64,
    /// Half the side of the grid-search window around the centroid, metres; `None`: a quarter
    /// of the mean distance of the points from their centroid.
    pub grid_half_width_m: Option<f64>,
    /// Cells per side of the grid at each level (odd, ≥ 3).
    pub grid_cells: usize,
    /// Coarse-to-fine levels of the grid search.
    pub grid_levels: usize,
}

impl Default for AxisCheckConfig {
    fn default() -> Self {
        AxisCheckConfig {
            min_frames: 6,
            min_tags_per_frame: 4,
            max_frame_rms_px: 1.5,
            min_coverage_rad: 270f64.to_radians(),
            max_residual_rms_mm: 2.0,
            max_frame_residual_mm: 5.0,
            max_angle_error_rad: 1f64.to_radians(),
            grid_half_width_m: None,
            grid_cells: 21,
            grid_levels: 12,
        }
    }
}

/// A circle fitted to the camera centres in the plane normal to the axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CircleFit {
    /// The centre in the plane's 2D coordinates (see [`AxisFit::plane_origin_board_m`]).
    pub centre_plane_m: [f64; 2],
    /// The base origin this centre implies (the axis through it ∩ board `z = 0`), in camera
    /// coordinates (the reference camera of [`AxisFit::camera_from_base`]).
    pub centre_camera_m: [f64; 3],
    /// The same point in board coordinates.
    pub centre_board_m: [f64; 3],
    /// Radius in metres (the grid search: the mean distance to its centre).
    pub radius_m: f64,
    /// RMS of the radial residuals `|p_i − c| − r`, millimetres.
    pub residual_rms_mm: f64,
}

/// The axis fit of one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisFit {
    /// The turntable base in this camera's coordinates (least-squares centre).
    pub camera_from_base: Pose,
    /// The board in turntable coordinates (= `base_from_board` at turntable angle 0).
    pub turntable_from_board: Pose,
    /// The axis direction in board coordinates (unit, toward the camera).
    pub axis_board: [f64; 3],
    /// The axis direction in camera coordinates (unit, base `z`).
    pub axis_camera: [f64; 3],
    /// Origin of the 2D plane coordinates (the centroid of the camera centres), board frame.
    pub plane_origin_board_m: [f64; 3],
    /// First in-plane unit vector (the board's x projected onto the plane), board frame.
    pub plane_u_board: [f64; 3],
    /// Second in-plane unit vector, `axis × u`, board frame.
    pub plane_v_board: [f64; 3],
    /// The camera centres in plane coordinates, one per frame, in input order.
    pub points_plane_m: Vec<[f64; 2]>,
    /// Their centroid in plane coordinates (where the grid search starts).
    pub centroid_plane_m: [f64; 2],
    /// The least-squares circle.
    pub least_squares: CircleFit,
    /// The thesis's grid-search circle.
    pub grid_search: CircleFit,
    /// Per frame: distance to the least-squares circle minus its radius, millimetres.
    pub radial_residuals_mm: Vec<f64>,
    /// Per frame: signed distance from the fitted plane, millimetres.
    pub plane_residuals_mm: Vec<f64>,
    /// Per frame: the turntable angle recovered from the camera centre, radians. With reported
    /// angles, aligned to them (their mean offset removed); without, relative to the first
    /// frame; unwrapped along the frame order.
    pub angles_rad: Vec<f64>,
    /// Per frame: recovered minus reported angle (after removing the mean offset), radians;
    /// `None` when the turntable angles were not reported.
    pub angle_errors_rad: Option<Vec<f64>>,
    /// How much of the turn the frames cover (2π minus the largest gap), radians.
    pub coverage_rad: f64,
    /// Frame labels, in input order.
    pub labels: Vec<String>,
    /// Per frame: the board pose's reprojection RMS, pixels.
    pub frame_rms_px: Vec<f64>,
}

/// Pose fits for every frame, with the per-frame checks (tags seen, reprojection RMS) that
/// need the board; errors name the frame.
pub fn frames_from_detections(
    intrinsics: &Intrinsics,
    board: &Board,
    frames: &[FrameDetections],
    config: &AxisCheckConfig,
) -> Result<Vec<AxisFrame>> {
    let mut out = Vec::with_capacity(frames.len());
    for f in frames {
        let mut seen: Vec<u32> = f
            .detections
            .iter()
            .map(|d| d.id)
            .filter(|id| board.corners(*id).is_some())
            .collect();
        seen.sort_unstable();
        seen.dedup();
        if seen.len() < config.min_tags_per_frame {
            let missing: Vec<u32> = board
                .ids()
                .into_iter()
                .filter(|i| !seen.contains(i))
                .collect();
            return Err(HalError::invalid(
                format!("calibration.frames[{}]", f.label),
                format!(
                    "{} of the board's tags seen (ids {:?}), {} required; missing ids {:?}",
                    seen.len(),
                    seen,
                    config.min_tags_per_frame,
                    missing
                ),
            ));
        }
        let pnp = board_pose(intrinsics, board, &f.detections).map_err(|e| {
            HalError::invalid(format!("calibration.frames[{}]", f.label), e.to_string())
        })?;
        out.push(AxisFrame::from_pnp(
            f.label.clone(),
            &pnp,
            f.turntable_angle_rad,
        ));
    }
    Ok(out)
}

/// Fits the turntable axis to the frames of one camera and checks the result (see the module
/// docs); `config` sets the thresholds.
pub fn fit_axis(frames: &[AxisFrame], config: &AxisCheckConfig) -> Result<AxisFit> {
    let field = "calibration.frames";
    if frames.len() < config.min_frames.max(3) {
        return Err(HalError::invalid(
            field,
            format!(
                "{} frames; the axis fit needs at least {} spread over a full turn",
                frames.len(),
                config.min_frames.max(3)
            ),
        ));
    }
    if config.grid_cells < 3 || config.grid_cells.is_multiple_of(2) {
        return Err(HalError::invalid(
            "axis.grid_cells",
            format!("{} must be odd and ≥ 3", config.grid_cells),
        ));
    }
    let reported = frames
        .iter()
        .filter(|f| f.turntable_angle_rad.is_some())
        .count();
    if reported != 0 && reported != frames.len() {
        return Err(HalError::invalid(
            field,
            format!(
                "{reported} of {} frames have a turntable angle; give all or none",
                frames.len()
            ),
        ));
    }
    for f in frames {
        if f.tag_ids.len() < config.min_tags_per_frame {
            return Err(HalError::invalid(
                format!("calibration.frames[{}]", f.label),
                format!(
                    "{} tags seen (ids {:?}), {} required",
                    f.tag_ids.len(),
                    f.tag_ids,
                    config.min_tags_per_frame
                ),
            ));
        }
        let t = f.camera_from_board.translation.vector;
        if !(t.iter().all(|v| v.is_finite()) && f.rms_px.is_finite()) {
            return Err(HalError::invalid(
                format!("calibration.frames[{}]", f.label),
                "the pose is not finite",
            ));
        }
    }
    let mut bad: Vec<&AxisFrame> = frames
        .iter()
        .filter(|f| f.rms_px > config.max_frame_rms_px)
        .collect();
    if !bad.is_empty() {
        bad.sort_by(|a, b| b.rms_px.total_cmp(&a.rms_px));
        let list: Vec<String> = bad
            .iter()
            .take(5)
            .map(|f| format!("`{}` {:.2} px", f.label, f.rms_px))
            .collect();
        return Err(HalError::invalid(
            field,
            format!(
                "{} of {} frames reproject worse than {:.2} px RMS (worst: {}); \
                 check the board description (tag sizes and positions) and the intrinsics",
                bad.len(),
                frames.len(),
                config.max_frame_rms_px,
                list.join(", ")
            ),
        ));
    }

    // Camera centres in board coordinates.
    let centres: Vec<Vector3<f64>> = frames
        .iter()
        .map(|f| (f.camera_from_board.inverse() * Point3::origin()).coords)
        .collect();
    let n = centres.len() as f64;
    let mean = centres.iter().fold(Vector3::zeros(), |a, c| a + c) / n;
    let mut cov = Matrix3::zeros();
    for c in &centres {
        let d = c - mean;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let (l0, l1) = (eig.eigenvalues[order[0]], eig.eigenvalues[order[1]]);
    if !(l1 > 1e-12 && l1 / l0 > 1e-3) {
        return Err(HalError::invalid(
            field,
            "the camera centres do not span a circle (did the turntable turn?)",
        ));
    }
    let mut axis = eig.eigenvectors.column(order[2]).into_owned().normalize();
    // Toward the camera: the board lies below the camera centres.
    if axis.dot(&(mean - Vector3::zeros())) < 0.0 {
        axis = -axis;
    }
    // Plane coordinates: u = board x projected, v = axis × u.
    let ex = Vector3::x();
    let mut u = ex - axis * axis.dot(&ex);
    if u.norm() < 1e-6 {
        u = Vector3::y() - axis * axis.y;
    }
    let u = u.normalize();
    let v = axis.cross(&u);
    let points: Vec<[f64; 2]> = centres
        .iter()
        .map(|c| {
            let d = c - mean;
            [d.dot(&u), d.dot(&v)]
        })
        .collect();
    let plane_residuals_mm: Vec<f64> = centres
        .iter()
        .map(|c| (c - mean).dot(&axis) * 1e3)
        .collect();

    // Least squares: Kåsa, then geometric refinement.
    let (kc, kr) = kasa_fit(&points)
        .ok_or_else(|| HalError::invalid(field, "the camera centres are collinear in the plane"))?;
    let refined = minimise(
        &GeometricCircle { points: &points },
        DVector::from_vec(vec![kc[0], kc[1], kr]),
    )
    .map_err(|e| HalError::invalid(field, format!("circle refinement failed: {e}")))?;
    let ls_centre = [refined[0], refined[1]];
    let ls_radius = refined[2].abs();
    let radial_residuals_mm: Vec<f64> = points
        .iter()
        .map(|p| ((p[0] - ls_centre[0]).hypot(p[1] - ls_centre[1]) - ls_radius) * 1e3)
        .collect();

    // Coverage around the fitted centre.
    let phis: Vec<f64> = points
        .iter()
        .map(|p| (p[1] - ls_centre[1]).atan2(p[0] - ls_centre[0]))
        .collect();
    // Turntable angle relative to frame 0: the camera moves by −θ around the centre.
    let theta_rel: Vec<f64> = phis.iter().map(|p| wrap_2pi(phis[0] - p)).collect();
    let (coverage_rad, arc_start) = coverage(&theta_rel);
    if coverage_rad < config.min_coverage_rad {
        let start = wrap_pi(arc_start);
        return Err(HalError::invalid(
            field,
            format!(
                "partial rotation: the {} frames cover {:.0}° of the turn \
                 (turntable angles {:.0}° to {:.0}° relative to frame `{}`), {:.0}° required; \
                 capture a full rotation",
                frames.len(),
                deg(coverage_rad),
                deg(start),
                deg(start + coverage_rad),
                frames[0].label,
                deg(config.min_coverage_rad)
            ),
        ));
    }

    let rms = |r: &[f64]| (r.iter().map(|x| x * x).sum::<f64>() / r.len() as f64).sqrt();
    let residual_rms = rms(&radial_residuals_mm).hypot(rms(&plane_residuals_mm));
    let mut worst: Vec<(usize, f64)> = radial_residuals_mm
        .iter()
        .zip(&plane_residuals_mm)
        .map(|(r, p)| r.hypot(*p))
        .enumerate()
        .collect();
    worst.sort_by(|a, b| b.1.total_cmp(&a.1));
    if residual_rms > config.max_residual_rms_mm || worst[0].1 > config.max_frame_residual_mm {
        let list: Vec<String> = worst
            .iter()
            .take(3)
            .map(|(i, _)| {
                format!(
                    "`{}` radial {:+.1} mm, off-plane {:+.1} mm",
                    frames[*i].label, radial_residuals_mm[*i], plane_residuals_mm[*i]
                )
            })
            .collect();
        return Err(HalError::invalid(
            field,
            format!(
                "the camera centres do not lie on a circle: residual RMS {:.2} mm \
                 (limit {:.2} mm, per frame {:.2} mm); worst frames: {}. \
                 Did the board slip or the camera move during the turn?",
                residual_rms,
                config.max_residual_rms_mm,
                config.max_frame_residual_mm,
                list.join("; ")
            ),
        ));
    }

    // The thesis's grid search around the centroid.
    let centroid = [0.0, 0.0]; // the plane coordinates are centred on the centroid
    let mean_dist = points.iter().map(|p| p[0].hypot(p[1])).sum::<f64>() / n;
    let half = config.grid_half_width_m.unwrap_or(0.25 * mean_dist);
    if !(half.is_finite() && half > 0.0) {
        return Err(HalError::invalid(
            "axis.grid_half_width_m",
            format!("{half} is not a positive width"),
        ));
    }
    let gs_centre = grid_search(
        &points,
        centroid,
        half,
        config.grid_cells,
        config.grid_levels,
    );
    let gs_radii: Vec<f64> = points
        .iter()
        .map(|p| (p[0] - gs_centre[0]).hypot(p[1] - gs_centre[1]))
        .collect();
    let gs_radius = gs_radii.iter().sum::<f64>() / n;
    let gs_rms_mm = rms(&gs_radii
        .iter()
        .map(|r| (r - gs_radius) * 1e3)
        .collect::<Vec<_>>());

    // Base origin: the axis through a plane centre ∩ board z = 0.
    let origin_of = |c: [f64; 2]| -> Result<Vector3<f64>> {
        let p = mean + u * c[0] + v * c[1];
        if axis.z.abs() < 0.1 {
            return Err(HalError::invalid(
                field,
                "the axis is nearly parallel to the board plane: is the board on the platter?",
            ));
        }
        Ok(p - axis * (p.z / axis.z))
    };
    let origin = origin_of(ls_centre)?;
    let gs_origin = origin_of(gs_centre)?;
    let x_t = u; // board x projected onto the plane normal to the axis
    let y_t = axis.cross(&x_t);
    let board_from_turntable = Isometry3::from_parts(
        Translation3::from(origin),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
            Matrix3::from_columns(&[x_t, y_t, axis]),
        )),
    );
    let turntable_from_board = board_from_turntable.inverse();

    // Recovered angles: in the turntable frame the camera appears at −θ.
    let phi_t: Vec<f64> = centres
        .iter()
        .map(|c| {
            let p = turntable_from_board * Point3::from(*c);
            p.y.atan2(p.x)
        })
        .collect();
    let mut angles = Vec::with_capacity(frames.len());
    let mut acc = 0.0;
    for i in 0..frames.len() {
        if i > 0 {
            acc += wrap_pi(phi_t[i - 1] - phi_t[i]);
        }
        angles.push(acc);
    }
    let angle_errors = if reported == frames.len() {
        let rep: Vec<f64> = frames
            .iter()
            .filter_map(|f| f.turntable_angle_rad)
            .collect();
        let (s, c) = rep.iter().zip(&angles).fold((0.0, 0.0), |(s, c), (r, a)| {
            let d = r - a;
            (s + d.sin(), c + d.cos())
        });
        let offset = s.atan2(c);
        for a in &mut angles {
            *a += offset;
        }
        let errs: Vec<f64> = angles
            .iter()
            .zip(&rep)
            .map(|(a, r)| wrap_pi(a - r))
            .collect();
        let (worst_i, worst_e) = errs.iter().enumerate().fold((0, 0.0f64), |b, (i, e)| {
            if e.abs() > b.1.abs() {
                (i, *e)
            } else {
                b
            }
        });
        if worst_e.abs() > config.max_angle_error_rad {
            return Err(HalError::invalid(
                field,
                format!(
                    "frame `{}`: the recovered turntable angle differs from the reported one by \
                     {:+.2}° (limit {:.2}°): did the turntable slip or the frames get out of order?",
                    frames[worst_i].label,
                    deg(worst_e),
                    deg(config.max_angle_error_rad)
                ),
            ));
        }
        Some(errs)
    } else {
        None
    };
    let thetas: Vec<f64> = match &angle_errors {
        Some(_) => frames
            .iter()
            .filter_map(|f| f.turntable_angle_rad)
            .collect(),
        None => angles.clone(),
    };

    // camera_from_base = camera_from_board_i · board_from_turntable · Rz(−θ_i), averaged.
    let estimates: Vec<Pose> = frames
        .iter()
        .zip(&thetas)
        .map(|(f, th)| {
            let base_from_turntable = kreisel_hal::geometry::base_from_turntable(*th);
            f.camera_from_board * board_from_turntable * base_from_turntable.inverse()
        })
        .collect();
    let camera_from_base = average_poses(&estimates);
    let base_from_turntable0 = kreisel_hal::geometry::base_from_turntable(thetas[0]);
    let camera_from_board0 = camera_from_base * base_from_turntable0 * turntable_from_board;
    let circle = |c: [f64; 2], o: Vector3<f64>, r: f64, rms_mm: f64| CircleFit {
        centre_plane_m: c,
        centre_camera_m: {
            let p = camera_from_board0 * Point3::from(o);
            [p.x, p.y, p.z]
        },
        centre_board_m: [o.x, o.y, o.z],
        radius_m: r,
        residual_rms_mm: rms_mm,
    };
    let axis_camera = camera_from_base.rotation * Vector3::z();
    Ok(AxisFit {
        camera_from_base,
        turntable_from_board,
        axis_board: [axis.x, axis.y, axis.z],
        axis_camera: [axis_camera.x, axis_camera.y, axis_camera.z],
        plane_origin_board_m: [mean.x, mean.y, mean.z],
        plane_u_board: [u.x, u.y, u.z],
        plane_v_board: [v.x, v.y, v.z],
        points_plane_m: points,
        centroid_plane_m: centroid,
        least_squares: circle(ls_centre, origin, ls_radius, rms(&radial_residuals_mm)),
        grid_search: circle(gs_centre, gs_origin, gs_radius, gs_rms_mm),
        radial_residuals_mm,
        plane_residuals_mm,
        angles_rad: angles,
        angle_errors_rad: angle_errors,
        coverage_rad,
        labels: frames.iter().map(|f| f.label.clone()).collect(),
        frame_rms_px: frames.iter().map(|f| f.rms_px).collect(),
    })
}

/// The chordal L2 mean of rotations (sign-aligned quaternion sum, normalised) and the mean of
/// translations.
pub(crate) fn average_poses(poses: &[Pose]) -> Pose {
    let Some(first) = poses.first() else {
        return Pose::identity();
    };
    let q0 = first.rotation.quaternion().coords;
    let mut q = nalgebra::Vector4::zeros();
    let mut t = Vector3::zeros();
    for p in poses {
        let c = p.rotation.quaternion().coords;
        q += if c.dot(&q0) < 0.0 { -c } else { c };
        t += p.translation.vector;
    }
    let rot = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q));
    Isometry3::from_parts(Translation3::from(t / poses.len() as f64), rot)
}

/// Algebraic circle fit `x² + y² + Dx + Ey + F = 0`; centre and radius.
fn kasa_fit(points: &[[f64; 2]]) -> Option<([f64; 2], f64)> {
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for p in points {
        let row = Vector3::new(p[0], p[1], 1.0);
        ata += row * row.transpose();
        atb += row * -(p[0] * p[0] + p[1] * p[1]);
    }
    let sol = ata.lu().solve(&atb)?;
    let (cx, cy) = (-sol[0] / 2.0, -sol[1] / 2.0);
    let r2 = cx * cx + cy * cy - sol[2];
    (r2 > 0.0 && r2.is_finite()).then(|| ([cx, cy], r2.sqrt()))
}

struct GeometricCircle<'a> {
    points: &'a [[f64; 2]],
}

impl Residuals for GeometricCircle<'_> {
    fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>> {
        Some(DVector::from_iterator(
            self.points.len(),
            self.points
                .iter()
                .map(|p| (p[0] - x[0]).hypot(p[1] - x[1]) - x[2]),
        ))
    }
}

/// The thesis's centre search: the cell minimising `Σ |r̄ − r_i|` in a `cells × cells` grid of
/// half-width `half` around `start`, repeated `levels` times on a window of two cells around
/// the best cell.
pub fn grid_search(
    points: &[[f64; 2]],
    start: [f64; 2],
    half: f64,
    cells: usize,
    levels: usize,
) -> [f64; 2] {
    let cost = |c: [f64; 2]| {
        let r: Vec<f64> = points
            .iter()
            .map(|p| (p[0] - c[0]).hypot(p[1] - c[1]))
            .collect();
        let mean = r.iter().sum::<f64>() / r.len().max(1) as f64;
        r.iter().map(|ri| (mean - ri).abs()).sum::<f64>()
    };
    let mut best = start;
    let mut half = half;
    let cells = cells.max(3);
    for _ in 0..levels.max(1) {
        let step = 2.0 * half / (cells - 1) as f64;
        let centre = best;
        let mut best_cost = f64::INFINITY;
        for j in 0..cells {
            for i in 0..cells {
                let c = [
                    centre[0] - half + i as f64 * step,
                    centre[1] - half + j as f64 * step,
                ];
                let k = cost(c);
                if k < best_cost {
                    best_cost = k;
                    best = c;
                }
            }
        }
        half = 2.0 * step;
    }
    best
}

/// Coverage of a set of directions: `2π − largest gap`, and the direction where that gap ends
/// (relative to the first direction).
fn coverage(phis: &[f64]) -> (f64, f64) {
    let mut a: Vec<f64> = phis.iter().map(|p| wrap_2pi(p - phis[0])).collect();
    a.sort_by(f64::total_cmp);
    let mut gap = TAU - (a[a.len() - 1] - a[0]);
    let mut gap_end = a[0];
    for w in a.windows(2) {
        if w[1] - w[0] > gap {
            gap = w[1] - w[0];
            gap_end = w[1];
        }
    }
    (TAU - gap, gap_end)
}

fn wrap_2pi(a: f64) -> f64 {
    a.rem_euclid(TAU)
}

fn wrap_pi(a: f64) -> f64 {
    let w = a.rem_euclid(TAU);
    if w > PI {
        w - TAU
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle_points(n: usize, r: f64, c: [f64; 2], span: f64, noise: f64) -> Vec<[f64; 2]> {
        (0..n)
            .map(|i| {
                let a = i as f64 * span / n as f64;
                let wobble = noise * ((i * 7919) % 13) as f64 / 13.0 - noise / 2.0;
                [c[0] + (r + wobble) * a.cos(), c[1] + (r + wobble) * a.sin()]
            })
            .collect()
    }

    #[test]
    fn circle_fits_find_the_centre() {
        let pts = circle_points(36, 0.6, [0.012, -0.007], TAU, 0.0);
        let (c, r) = kasa_fit(&pts).unwrap();
        assert!(
            (c[0] - 0.012).abs() < 1e-12 && (c[1] + 0.007).abs() < 1e-12 && (r - 0.6).abs() < 1e-12
        );
        let g = grid_search(&pts, [0.0, 0.0], 0.15, 21, 12);
        assert!(
            (g[0] - 0.012).abs() < 1e-6 && (g[1] + 0.007).abs() < 1e-6,
            "{g:?}"
        );
        // With radial noise the grid search still lands within a fraction of the noise.
        let noisy = circle_points(36, 0.6, [0.012, -0.007], TAU, 0.002);
        let g = grid_search(&noisy, [0.0, 0.0], 0.15, 21, 12);
        assert!((g[0] - 0.012).hypot(g[1] + 0.007) < 1e-3, "{g:?}");
    }

    #[test]
    fn coverage_measures_the_largest_gap() {
        let full: Vec<f64> = (0..36).map(|i| i as f64 * 10f64.to_radians()).collect();
        assert!((coverage(&full).0 - 350f64.to_radians()).abs() < 1e-9);
        let half: Vec<f64> = (0..10)
            .map(|i| 1.0 + i as f64 * 20f64.to_radians())
            .collect();
        let (cov, _) = coverage(&half);
        assert!((cov - 180f64.to_radians()).abs() < 1e-9, "{}", deg(cov));
    }

    #[test]
    fn averaging_poses_handles_quaternion_signs() {
        let a = Isometry3::new(Vector3::new(0.1, 0.0, 0.0), Vector3::new(0.0, 0.0, 3.1));
        let b = Isometry3::new(Vector3::new(0.3, 0.0, 0.0), Vector3::new(0.0, 0.0, -3.1));
        let m = average_poses(&[a, b]);
        assert!((m.translation.vector.x - 0.2).abs() < 1e-12);
        // The mean of ±3.1 rad about z is π, not 0.
        assert!(
            (m.rotation.angle() - PI).abs() < 1e-9,
            "{}",
            m.rotation.angle()
        );
    }
}
