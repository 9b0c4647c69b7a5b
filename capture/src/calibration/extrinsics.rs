//! Camera-to-camera extrinsics `still_from_rgbd` (Nikon D3400 ↔ SR300) from frames where both
//! cameras see the tag board.
//!
//! Each such frame gives one estimate `still_from_board · rgbd_from_board⁻¹`. Their chordal L2
//! mean (rotation) and mean (translation) start a joint Levenberg–Marquardt refinement over
//! `still_from_rgbd` and one board pose per frame, minimising the reprojection error in both
//! cameras at once: a frame where the board is seen at a grazing angle by one camera then
//! weighs only as much as its pixels deserve. The spread of the per-frame estimates around the
//! result is reported (and checked), so a frame where a camera moved shows up by name.

use super::axis::average_poses;
use super::detect::TagDetection;
use super::pnp::{board_pose, project_residual};
use super::solve::{minimise, numeric_jacobian, perturb, Residuals};
use super::{deg, Board};
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::geometry::{rotation_angle_between, Intrinsics, Pose};
use nalgebra::{DMatrix, DVector, Point3};

/// The detections of both cameras for one board position (captured at the same turntable
/// stop, so the board did not move between the two images).
#[derive(Debug, Clone, PartialEq)]
pub struct ExtrinsicsPair {
    /// A name for messages.
    pub label: String,
    /// What the still camera (D3400) saw.
    pub still: Vec<TagDetection>,
    /// What the RGB-D camera's colour stream (SR300) saw.
    pub rgbd: Vec<TagDetection>,
}

/// Thresholds of the extrinsics checks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExtrinsicsConfig {
    /// Fewer usable pairs than this are refused.
    pub min_pairs: usize,
    /// Board tags each camera must see in a pair.
    pub min_tags: usize,
    /// A camera's pose in a pair must reproject better than this (RMS, pixels).
    pub max_frame_rms_px: f64,
    /// Largest distance of a per-frame estimate from the result, millimetres.
    pub max_spread_mm: f64,
    /// Largest rotation of a per-frame estimate from the result, radians.
    pub max_spread_rad: f64,
}

impl Default for ExtrinsicsConfig {
    fn default() -> Self {
        ExtrinsicsConfig {
            min_pairs: 3,
            min_tags: 4,
            max_frame_rms_px: 1.5,
            max_spread_mm: 15.0,
            max_spread_rad: 1f64.to_radians(),
        }
    }
}

/// How far one frame's estimate lies from the result.
#[derive(Debug, Clone, PartialEq)]
pub struct ExtrinsicsFrame {
    /// The pair's label.
    pub label: String,
    /// Translation difference, millimetres.
    pub translation_mm: f64,
    /// Rotation difference, degrees.
    pub rotation_deg: f64,
}

/// The refined extrinsics and how well they are determined.
#[derive(Debug, Clone, PartialEq)]
pub struct ExtrinsicsEstimate {
    /// The RGB-D camera in still-camera coordinates, jointly refined.
    pub still_from_rgbd: Pose,
    /// The mean of the per-frame estimates (the refinement's start).
    pub mean_still_from_rgbd: Pose,
    /// Per frame: distance of its own estimate from [`Self::still_from_rgbd`].
    pub frames: Vec<ExtrinsicsFrame>,
    /// RMS over frames of the translation differences, millimetres.
    pub spread_mm: f64,
    /// RMS over frames of the rotation differences, degrees.
    pub spread_deg: f64,
    /// Reprojection RMS of the joint fit in the still camera, pixels.
    pub rms_px_still: f64,
    /// Reprojection RMS of the joint fit in the RGB-D camera, pixels.
    pub rms_px_rgbd: f64,
}

/// Estimates `still_from_rgbd`; see the module docs. Errors name the pair at fault.
pub fn estimate_extrinsics(
    still: &Intrinsics,
    rgbd: &Intrinsics,
    board: &Board,
    pairs: &[ExtrinsicsPair],
    config: &ExtrinsicsConfig,
) -> Result<ExtrinsicsEstimate> {
    let field = "calibration.extrinsics";
    if pairs.len() < config.min_pairs.max(1) {
        return Err(HalError::invalid(
            field,
            format!(
                "{} frames where both cameras see the board; at least {} needed",
                pairs.len(),
                config.min_pairs.max(1)
            ),
        ));
    }
    let mut frames = Vec::with_capacity(pairs.len());
    for p in pairs {
        let at = |cam: &str| format!("calibration.extrinsics[{}].{cam}", p.label);
        let mut views = Vec::new();
        for (cam, intr, det) in [("still", still, &p.still), ("rgbd", rgbd, &p.rgbd)] {
            let mut ids: Vec<u32> = det
                .iter()
                .map(|d| d.id)
                .filter(|i| board.corners(*i).is_some())
                .collect();
            ids.sort_unstable();
            ids.dedup();
            if ids.len() < config.min_tags {
                return Err(HalError::invalid(
                    at(cam),
                    format!(
                        "{} of the board's tags seen (ids {ids:?}), {} required",
                        ids.len(),
                        config.min_tags
                    ),
                ));
            }
            let fit = board_pose(intr, board, det)
                .map_err(|e| HalError::invalid(at(cam), e.to_string()))?;
            if fit.rms_px > config.max_frame_rms_px {
                return Err(HalError::invalid(
                    at(cam),
                    format!(
                        "the board pose reprojects with {:.2} px RMS (limit {:.2} px)",
                        fit.rms_px, config.max_frame_rms_px
                    ),
                ));
            }
            views.push((fit, correspondences(board, det)));
        }
        let (rgbd_fit, rgbd_obs) = views
            .pop()
            .ok_or_else(|| HalError::invalid(field, "no view"))?;
        let (still_fit, still_obs) = views
            .pop()
            .ok_or_else(|| HalError::invalid(field, "no view"))?;
        frames.push(PairData {
            still_from_board: still_fit.camera_from_board,
            rgbd_from_board: rgbd_fit.camera_from_board,
            still_obs,
            rgbd_obs,
        });
    }
    let per_frame: Vec<Pose> = frames
        .iter()
        .map(|f| f.still_from_board * f.rgbd_from_board.inverse())
        .collect();
    let mean = average_poses(&per_frame);

    let problem = Joint {
        still,
        rgbd,
        start: mean,
        frames: &frames,
    };
    let x = minimise(&problem, DVector::zeros(6 + 6 * frames.len()))
        .map_err(|e| HalError::invalid(field, format!("joint refinement failed: {e}")))?;
    let still_from_rgbd = perturb(&mean, &x.as_slice()[..6]);
    let r = problem
        .residuals(&x)
        .ok_or_else(|| HalError::invalid(field, "residuals undefined"))?;
    let (mut ss, mut ns, mut sr, mut nr) = (0.0, 0usize, 0.0, 0usize);
    let mut off = 0;
    for f in &frames {
        let nr_k = 2 * f.rgbd_obs.len();
        let ns_k = 2 * f.still_obs.len();
        sr += r.rows(off, nr_k).norm_squared();
        ss += r.rows(off + nr_k, ns_k).norm_squared();
        nr += f.rgbd_obs.len();
        ns += f.still_obs.len();
        off += nr_k + ns_k;
    }
    let out_frames: Vec<ExtrinsicsFrame> = pairs
        .iter()
        .zip(&per_frame)
        .map(|(p, e)| ExtrinsicsFrame {
            label: p.label.clone(),
            translation_mm: (e.translation.vector - still_from_rgbd.translation.vector).norm()
                * 1e3,
            rotation_deg: deg(rotation_angle_between(
                &e.rotation,
                &still_from_rgbd.rotation,
            )),
        })
        .collect();
    let n = out_frames.len() as f64;
    let spread_mm = (out_frames
        .iter()
        .map(|f| f.translation_mm.powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    let spread_deg = (out_frames
        .iter()
        .map(|f| f.rotation_deg.powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    let worst = out_frames.iter().max_by(|a, b| {
        (a.translation_mm / config.max_spread_mm)
            .max(a.rotation_deg / deg(config.max_spread_rad))
            .total_cmp(
                &(b.translation_mm / config.max_spread_mm)
                    .max(b.rotation_deg / deg(config.max_spread_rad)),
            )
    });
    if let Some(w) = worst {
        if w.translation_mm > config.max_spread_mm || w.rotation_deg > deg(config.max_spread_rad) {
            return Err(HalError::invalid(
                format!("calibration.extrinsics[{}]", w.label),
                format!(
                    "its still_from_rgbd differs from the joint estimate by {:.1} mm / {:.2}° \
                     (limits {:.1} mm / {:.2}°): did a camera move, or are the two images from \
                     different turntable stops?",
                    w.translation_mm,
                    w.rotation_deg,
                    config.max_spread_mm,
                    deg(config.max_spread_rad)
                ),
            ));
        }
    }
    Ok(ExtrinsicsEstimate {
        still_from_rgbd,
        mean_still_from_rgbd: mean,
        frames: out_frames,
        spread_mm,
        spread_deg,
        rms_px_still: (ss / ns.max(1) as f64).sqrt(),
        rms_px_rgbd: (sr / nr.max(1) as f64).sqrt(),
    })
}

/// Board points and observed pixels of the best detection of each board tag.
fn correspondences(board: &Board, det: &[TagDetection]) -> Vec<(Point3<f64>, [f64; 2])> {
    let mut best: std::collections::BTreeMap<u32, &TagDetection> = Default::default();
    for d in det {
        if board.corners(d.id).is_some()
            && best
                .get(&d.id)
                .is_none_or(|b| b.decision_margin < d.decision_margin)
        {
            best.insert(d.id, d);
        }
    }
    let mut out = Vec::new();
    for (id, d) in best {
        if let Some(corners) = board.corners(id) {
            for (c, px) in corners.iter().zip(&d.corners_px) {
                out.push((Point3::new(c[0], c[1], c[2]), *px));
            }
        }
    }
    out
}

struct PairData {
    still_from_board: Pose,
    rgbd_from_board: Pose,
    still_obs: Vec<(Point3<f64>, [f64; 2])>,
    rgbd_obs: Vec<(Point3<f64>, [f64; 2])>,
}

/// Parameters: `still_from_rgbd` perturbation (6), then one `rgbd_from_board` perturbation (6)
/// per frame. Residuals: per frame, the RGB-D corners then the still corners.
struct Joint<'a> {
    still: &'a Intrinsics,
    rgbd: &'a Intrinsics,
    start: Pose,
    frames: &'a [PairData],
}

impl Joint<'_> {
    fn frame_residuals(&self, extr: &Pose, k: usize, p: &[f64], out: &mut Vec<f64>) {
        let f = &self.frames[k];
        let rgbd_from_board = perturb(&f.rgbd_from_board, p);
        let still_from_board = extr * rgbd_from_board;
        for (pt, px) in &f.rgbd_obs {
            let (du, dv) = project_residual(self.rgbd, &(rgbd_from_board * pt), px);
            out.extend([du, dv]);
        }
        for (pt, px) in &f.still_obs {
            let (du, dv) = project_residual(self.still, &(still_from_board * pt), px);
            out.extend([du, dv]);
        }
    }
}

impl Residuals for Joint<'_> {
    fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>> {
        let extr = perturb(&self.start, &x.as_slice()[..6]);
        let mut out = Vec::new();
        for k in 0..self.frames.len() {
            self.frame_residuals(&extr, k, &x.as_slice()[6 + 6 * k..12 + 6 * k], &mut out);
        }
        Some(DVector::from_vec(out))
    }

    /// Block-sparse: a frame's pose moves only that frame's residuals.
    fn jacobian(&self, x: &DVector<f64>) -> Option<DMatrix<f64>> {
        let extr_cols = numeric_jacobian(&x.rows(0, 6).into_owned(), |p| {
            let mut full = x.clone();
            full.rows_mut(0, 6).copy_from(p);
            self.residuals(&full)
        })?;
        let m = extr_cols.nrows();
        let mut jac = DMatrix::zeros(m, x.len());
        jac.columns_mut(0, 6).copy_from(&extr_cols);
        let extr = perturb(&self.start, &x.as_slice()[..6]);
        let mut row = 0;
        for k in 0..self.frames.len() {
            let p0 = x.rows(6 + 6 * k, 6).into_owned();
            let block = numeric_jacobian(&p0, |p| {
                let mut out = Vec::new();
                self.frame_residuals(&extr, k, p.as_slice(), &mut out);
                Some(DVector::from_vec(out))
            })?;
            jac.view_mut((row, 6 + 6 * k), (block.nrows(), 6))
                .copy_from(&block);
            row += block.nrows();
        }
        (row == m).then_some(jac)
    }
}
