//! ICP refinement of a pose against the observed depth (issue: "optional refinement by
//! point-to-plane ICP of the object's model points against the observed depth").
//!
//! The pose net's file carries a few hundred model points with normals per class
//! (`kreisel.pose`, [`kreisel_models::pose::ModelPoints`]). For a posed instance:
//!
//! 1. **Observation**: the instance's pixels with a valid depth, on a stride grid (at most
//!    [`RefineOptions::max_points`]), back-projected into the camera frame.
//! 2. **Hypotheses**: the net's pose; the net's rotation with the translation that puts the
//!    centroid of the model's camera-facing half on the observed points' centroid (the net's
//!    depth is the visible surface's, the origin lies behind it); and, when asked for,
//!    [`RefineOptions::hypotheses`] rotations spread evenly over SO(3) (super-Fibonacci),
//!    placed the same way — a global search for when the net's rotation is far off.
//! 3. **Point-to-plane ICP** of the observed points onto the model (nearest model point by a
//!    k-d tree built once per class, its normal as the plane; Huber weights; a correspondence
//!    gate that shrinks from a quarter of the object's diameter to 4 mm; pairs whose model
//!    normal faces away from the camera are dropped, so the back of the object does not pull
//!    the visible surface). The search halves successively: every hypothesis runs five
//!    iterations on 80 points, the best 32 four more on 150, the best 5 to convergence on all.
//! 4. **Score**: the share of observed points within 5 mm of the model surface, minus the share
//!    of the model's camera-facing points that would hide observed surface (they project onto a
//!    pixel whose observed depth is more than 1 cm behind them: free space the model claims).
//!    With colours (both the model's and the frame's), an inlier must also agree in
//!    chromaticity with its model point. The best hypothesis wins.
//! 5. **Twins and polish** (with colours, [`RefineOptions::polish`]): a box or a cylinder fits
//!    its surface as well turned 180° about any of its principal axes, and ICP fits geometry
//!    alone, so the winner's three twins (turned so about the model's centre and settled by
//!    ICP) compete with it. Each is polished: the score is hill-climbed by shifts and turns
//!    of 4, 2, 1 mm and 3°, 1.5°, 0.75° (where one face of a box fills the view, ICP barely
//!    constrains its in-plane position and turn; the print does), then ICP settles it again;
//!    the settled pose stays unless the polished one explains 1 % more. The best of the four
//!    is reported ([`Refined`]).

use crate::kdtree::PointIndex;
use image::{ImageBuffer, Luma};
use kreisel_hal::geometry::{Intrinsics, Pose};
use kreisel_models::pose::ModelPoints;
use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Quaternion, SymmetricEigen, Translation3, UnitQuaternion,
    Vector3, Vector6,
};
use serde::{Deserialize, Serialize};

/// Spread rotations tried by default: the pose net learnt the turntable's views, objects heaped
/// in a bin lie in poses it never saw, and its rotation is no start for ICP there (measured in
/// `BENCHMARKS.md`: 96 halves the median rotation error of 48; 192 gains nothing).
pub const DEFAULT_HYPOTHESES: usize = 96;

/// How the refinement runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RefineOptions {
    /// Extra rotations spread over SO(3) tried besides the net's (0: refine the net's pose
    /// only).
    pub hypotheses: usize,
    /// Observed points used at most.
    pub max_points: usize,
    /// ICP iterations of the final run at most.
    pub iterations: u32,
    /// When colours are at hand, whether the winner and its three 180° twins (module docs,
    /// step 5) are tried and polished by the score.
    #[serde(default = "polish_by_default")]
    pub polish: bool,
    /// Whether instances of one class whose refined poses put the object's centre within
    /// [`crate::perception::SAME_OBJECT_FRACTION`] of its diameter are joined into one (parts
    /// of one object the depth cut parted).
    #[serde(default = "polish_by_default")]
    pub join_same_object: bool,
    /// Whether the masks of well-fitted instances are completed from their posed models
    /// where the observed depth agrees or is missing ([`crate::complete`]).
    #[serde(default = "polish_by_default")]
    pub complete_masks: bool,
}

fn polish_by_default() -> bool {
    true
}

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions {
            hypotheses: DEFAULT_HYPOTHESES,
            max_points: 500,
            iterations: 30,
            polish: true,
            join_same_object: true,
            complete_masks: true,
        }
    }
}

/// Coarse iterations per hypothesis, and how many hypotheses go on to the full run.
/// The search's stages: (ICP iterations, observed points, starts kept after it).
const SEARCH_STAGES: [(u32, usize, usize); 2] = [(5, 80, 32), (4, 150, FINALISTS)];
const FINALISTS: usize = 5;
/// The correspondence gate shrinks by this per iteration.
const GATE_SHRINK: f64 = 0.75;
/// An observed point within this of the model surface is explained by it, metres.
const INLIER_M: f64 = 0.005;
/// A model point this far in front of the observed surface claims free space, metres.
const FREE_SPACE_M: f64 = 0.01;
/// The correspondence gate's floor, metres.
const FINAL_GATE_M: f64 = 0.004;
/// Huber threshold of the point-to-plane residual, metres.
const HUBER_M: f64 = 0.003;

/// A class's model points, indexed once.
pub struct ModelIndex {
    points: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
    /// Per point its [`chromaticity`] (empty: the file has no colours).
    chroma: Vec<[f64; 3]>,
    /// The centre of the points' bounding box.
    centre: Point3<f64>,
    /// The points' principal axes (unit, object frame): a box's or a cylinder's shape is the
    /// same turned 180° about each.
    axes: [Vector3<f64>; 3],
    index: PointIndex,
    diameter_m: f64,
    /// Mean distance from a point to its nearest other point, metres.
    spacing_m: f64,
}

impl std::fmt::Debug for ModelIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelIndex")
            .field("points", &self.points.len())
            .field("diameter_m", &self.diameter_m)
            .finish()
    }
}

impl ModelIndex {
    /// Indexes `points` (validated with the net's metadata); `None` when there are none.
    pub fn new(points: &ModelPoints, diameter_m: f64) -> Option<Self> {
        if points.is_empty() || points.validate().is_err() {
            return None;
        }
        let pts: Vec<Point3<f64>> = points.points_m().map(Point3::from).collect();
        let normals = points
            .normals
            .iter()
            .map(|n| Vector3::new(f64::from(n[0]), f64::from(n[1]), f64::from(n[2])).normalize())
            .collect();
        let (lo, hi) = pts.iter().fold(
            ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
            |(lo, hi), p| {
                (
                    std::array::from_fn(|k| lo[k].min(p[k])),
                    std::array::from_fn(|k| hi[k].max(p[k])),
                )
            },
        );
        let mean = pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / pts.len() as f64;
        let cov = pts.iter().fold(Matrix3::zeros(), |a, p| {
            let d = p.coords - mean;
            a + d * d.transpose()
        });
        let eigen = SymmetricEigen::new(cov);
        let axes = std::array::from_fn(|k| {
            eigen
                .eigenvectors
                .column(k)
                .into_owned()
                .try_normalize(1e-12)
                .unwrap_or_else(|| Vector3::ith(k, 1.0))
        });
        let index = PointIndex::new(&pts);
        let spacing_m = pts
            .iter()
            .filter_map(|p| index.nearest_k(p, 2).get(1).map(|&(_, d2)| d2.sqrt()))
            .sum::<f64>()
            / pts.len() as f64;
        Some(ModelIndex {
            centre: Point3::from(std::array::from_fn(|k| (lo[k] + hi[k]) / 2.0)),
            axes,
            index,
            spacing_m,
            points: pts,
            normals,
            chroma: points
                .colours_rgb
                .iter()
                .map(|c| chromaticity(*c))
                .collect(),
            diameter_m,
        })
    }

    /// The model points, object frame, metres.
    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// The model points' normals (unit, object frame), one per point.
    pub fn normals(&self) -> &[Vector3<f64>] {
        &self.normals
    }

    /// Mean distance from a model point to its nearest other one, metres (0 for one point):
    /// how densely the points sample the surface.
    pub fn spacing_m(&self) -> f64 {
        self.spacing_m
    }

    /// The model's diameter, metres.
    pub fn diameter_m(&self) -> f64 {
        self.diameter_m
    }

    /// The centre of the points' bounding box, object frame.
    pub fn centre(&self) -> Point3<f64> {
        self.centre
    }

    /// The centroid of the points whose normals face the camera under `camera_from_object`
    /// (all points when none do), object frame.
    fn facing_centroid(
        &self,
        rotation: &UnitQuaternion<f64>,
        towards: &Vector3<f64>,
    ) -> Vector3<f64> {
        let mut sum = Vector3::zeros();
        let mut n = 0usize;
        for (p, normal) in self.points.iter().zip(&self.normals) {
            // `towards` is the direction from the object to the camera, camera frame.
            if (rotation * normal).dot(towards) > 0.0 {
                sum += p.coords;
                n += 1;
            }
        }
        if n == 0 {
            let all = self
                .points
                .iter()
                .fold(Vector3::zeros(), |a, p| a + p.coords);
            return all / self.points.len().max(1) as f64;
        }
        sum / n as f64
    }
}

/// The observed depth of a frame, for the free-space test.
#[derive(Clone, Copy)]
pub struct DepthView<'a> {
    pub depth: &'a ImageBuffer<Luma<u16>, Vec<u16>>,
    pub scale_m: f64,
    pub intrinsics: &'a Intrinsics,
}

impl DepthView<'_> {
    /// Depth at pixel `(x, y)`, metres (`None`: no reading or outside).
    pub(crate) fn at(&self, x: i64, y: i64) -> Option<f64> {
        let (w, h) = self.depth.dimensions();
        if x < 0 || y < 0 || x >= i64::from(w) || y >= i64::from(h) {
            return None;
        }
        let d = self.depth.get_pixel(x as u32, y as u32).0[0];
        (d != 0 && d != u16::MAX).then(|| f64::from(d) * self.scale_m)
    }
}

/// `rgb / (r + g + b)`: colour without its brightness (lighting differs between the rig and the
/// scene).
pub fn chromaticity(rgb: [u8; 3]) -> [f64; 3] {
    let s = f64::from(rgb[0]) + f64::from(rgb[1]) + f64::from(rgb[2]) + 3.0;
    rgb.map(|v| (f64::from(v) + 1.0) / s)
}

/// Chromaticities further apart than this (L1) disagree.
const CHROMA_TOLERANCE: f64 = 0.12;

/// An instance's observed surface: camera-frame points and, per point, the chromaticity of its
/// pixel (empty when no colour image was given).
#[derive(Debug, Clone, Default)]
pub struct Observed {
    pub points: Vec<Point3<f64>>,
    pub chroma: Vec<[f64; 3]>,
}

impl Observed {
    /// The points' chromaticities, when both they and `model` have colours (else the score
    /// runs on geometry alone).
    fn chroma_for(&self, model: &ModelIndex) -> Option<&[[f64; 3]]> {
        (!model.chroma.is_empty() && self.chroma.len() == self.points.len())
            .then_some(self.chroma.as_slice())
    }
}

/// The instance's observed points: pixels of `instance` in `map` within `bbox`
/// (`[x0, y0, x1, y1]` inclusive) with a valid depth, on a stride grid so that at most about
/// `max_points` remain, back-projected at their pixel centres, with the chromaticity of
/// `colour` there (when its size is the depth's). Cleared first.
#[allow(clippy::too_many_arguments)]
pub fn observed_points(
    view: &DepthView,
    colour: Option<&image::RgbImage>,
    map: &[u32],
    instance: u32,
    bbox: [u32; 4],
    pixels: u64,
    max_points: usize,
    out: &mut Observed,
) {
    out.points.clear();
    out.chroma.clear();
    let colour = colour.filter(|c| c.dimensions() == view.depth.dimensions());
    let (w, h) = view.depth.dimensions();
    let stride = ((pixels as f64 / max_points.max(1) as f64).sqrt().ceil() as u32).max(1);
    let x1 = bbox[2].min(w.saturating_sub(1));
    let y1 = bbox[3].min(h.saturating_sub(1));
    let mut y = bbox[1];
    while y <= y1 {
        let mut x = bbox[0];
        while x <= x1 {
            let i = (y * w + x) as usize;
            if map.get(i) == Some(&instance) {
                if let Some(z) = view.at(i64::from(x), i64::from(y)) {
                    let p = view
                        .intrinsics
                        .backproject(f64::from(x) + 0.5, f64::from(y) + 0.5, z);
                    if p.coords.iter().all(|v| v.is_finite()) {
                        out.points.push(p);
                        if let Some(c) = colour {
                            out.chroma.push(chromaticity(c.get_pixel(x, y).0));
                        }
                    }
                }
            }
            x += stride;
        }
        y += stride;
    }
}

/// The outcome of the refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refined {
    pub camera_from_object: Pose,
    /// RMS point-to-plane distance of the inlier points, millimetres.
    pub rms_mm: f64,
    /// Share of the observed points within 5 mm of the model surface.
    pub inlier_fraction: f64,
    /// Share of the model's camera-facing points claiming free space (see the module docs).
    pub free_space_fraction: f64,
    /// Which hypothesis won (0: the net's pose, 1: the net's rotation re-placed, 2…: spread,
    /// then the winner's three twins, module docs step 5).
    pub hypothesis: usize,
    /// Observed points used.
    pub points: usize,
}

impl Refined {
    /// The result for `pose` with its [`score`] parts `(_, inliers, free, rms)`.
    fn new(
        pose: Pose,
        (_, inliers, free, rms): (f64, f64, f64, f64),
        hypothesis: usize,
        points: usize,
    ) -> Self {
        Refined {
            camera_from_object: pose,
            rms_mm: rms * 1e3,
            inlier_fraction: inliers,
            free_space_fraction: free,
            hypothesis,
            points,
        }
    }
}

/// What a pose is scored against: the model, the observed points (with their chromaticity
/// when colour counts) and the depth image's free space.
#[derive(Clone, Copy)]
struct Scoring<'a> {
    model: &'a ModelIndex,
    observed: &'a [Point3<f64>],
    chroma: Option<&'a [[f64; 3]]>,
    view: &'a DepthView<'a>,
}

impl Scoring<'_> {
    /// [`score`] of `pose`: `(score, inlier fraction, free-space fraction, rms)`.
    fn score(&self, pose: &Pose) -> (f64, f64, f64, f64) {
        score(self.model, self.observed, self.chroma, self.view, pose)
    }
}

/// Fewest observed points ICP refines a pose from.
pub const MIN_REFINE_POINTS: usize = 20;

/// Why [`refine`] gave no pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoFit {
    /// Fewer than [`MIN_REFINE_POINTS`] observed points with depth (the count).
    TooFewPoints(usize),
    /// ICP from every start lost its correspondences (the observed points lie farther from
    /// the model than its gate, whatever the start: often not this object's surface at all).
    NoCorrespondences(usize),
}

impl std::fmt::Display for NoFit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NoFit::TooFewPoints(n) => write!(
                f,
                "{n} observed points with depth (ICP needs {MIN_REFINE_POINTS})"
            ),
            NoFit::NoCorrespondences(n) => write!(
                f,
                "no start kept the model on the {n} observed points (none lies near enough \
                 to the model's surface)"
            ),
        }
    }
}

/// Refines `initial` (`camera_from_object`) against `observed` (camera frame); [`NoFit`] when
/// too few points or no hypothesis keeps enough correspondences.
pub fn refine(
    model: &ModelIndex,
    observed: &Observed,
    view: &DepthView,
    initial: &Pose,
    options: &RefineOptions,
) -> Result<Refined, NoFit> {
    let chroma = observed.chroma_for(model);
    let observed = observed.points.as_slice();
    if observed.len() < MIN_REFINE_POINTS {
        return Err(NoFit::TooFewPoints(observed.len()));
    }
    let centroid =
        observed.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / observed.len() as f64;
    let towards = -centroid.normalize();
    let place = |q: UnitQuaternion<f64>| {
        let t = centroid - q * model.facing_centroid(&q, &towards);
        Isometry3::from_parts(Translation3::from(t), q)
    };
    let mut starts = vec![*initial, place(initial.rotation)];
    for s in spread_rotations(options.hypotheses) {
        starts.push(place(initial.rotation * s));
    }
    let start_gate = (model.diameter_m * 0.25).max(0.02);
    // Successive halving: every start a few iterations on few points, the better ones more on
    // more points, the best few to convergence on all.
    let mut pool: Vec<(f64, usize, Pose)> = starts
        .iter()
        .enumerate()
        .map(|(h, s)| (0.0, h, *s))
        .collect();
    let mut gate = start_gate;
    if starts.len() > FINALISTS {
        for &(iterations, points, keep) in &SEARCH_STAGES {
            let stride = observed.len().div_ceil(points).max(1);
            let sub: Vec<Point3<f64>> = observed.iter().step_by(stride).copied().collect();
            let sub_chroma: Option<Vec<[f64; 3]>> =
                chroma.map(|c| c.iter().step_by(stride).copied().collect());
            pool = pool
                .iter()
                .filter_map(|&(_, h, s)| {
                    let pose = icp(model, &sub, &s, iterations, gate)?;
                    let (score, ..) = score(model, &sub, sub_chroma.as_deref(), view, &pose);
                    Some((score, h, pose))
                })
                .collect();
            pool.sort_by(|a, b| b.0.total_cmp(&a.0));
            pool.truncate(keep);
            gate = (gate * GATE_SHRINK.powi(iterations as i32)).max(FINAL_GATE_M);
        }
    }
    let all = Scoring {
        model,
        observed,
        chroma,
        view,
    };
    let scored = pool;
    let mut best: Option<Refined> = None;
    for &(_, h, ref pose) in scored.iter().take(FINALISTS) {
        let Some(pose) = icp(model, observed, pose, options.iterations, gate) else {
            continue;
        };
        let parts = all.score(&pose);
        if best
            .as_ref()
            .is_none_or(|b| parts.0 > b.inlier_fraction - b.free_space_fraction)
        {
            best = Some(Refined::new(pose, parts, h, observed.len()));
        }
    }
    let best = best.ok_or(NoFit::NoCorrespondences(observed.len()))?;
    Ok(match chroma {
        Some(_) if options.polish => polish_and_twins(
            &all,
            &centroid,
            best,
            (options.iterations, gate),
            starts.len(),
        ),
        _ => best,
    })
}

/// Step 5 (module docs): the winner and its three twins — turned 180° about each principal
/// axis through the model's centre and settled by ICP (`icp`: iterations and gate) — each
/// polished by the score ([`polish`], on all points: on a subsample of 250 the carton's print
/// no longer told front from back, BENCHMARKS.md); the best of the four. A twin that wins
/// reports hypothesis `first_twin + axis`.
fn polish_and_twins(
    all: &Scoring,
    centroid: &Vector3<f64>,
    winner: Refined,
    (iterations, gate): (u32, f64),
    first_twin: usize,
) -> Refined {
    let (model, observed) = (all.model, all.observed);
    let c = Translation3::from(model.centre.coords);
    let mut candidates = vec![(winner.hypothesis, winner.camera_from_object)];
    for (k, axis) in model.axes.iter().enumerate() {
        let turn = c * UnitQuaternion::from_scaled_axis(axis * std::f64::consts::PI) * c.inverse();
        let start = winner.camera_from_object * turn;
        if let Some(pose) = icp(model, observed, &start, iterations, gate.max(TWIN_GATE_M)) {
            candidates.push((first_twin + k, pose));
        }
    }
    let mut best = winner;
    let mut best_score = f64::NEG_INFINITY;
    for (h, pose) in candidates {
        let polished = polish(all, centroid, pose);
        // Polishing moves in whole steps; ICP from there settles the geometry again. The
        // settled pose stays unless the polished one explains clearly more (`POLISH_MARGIN`).
        let settled = icp(model, observed, &polished, iterations, FINAL_GATE_M);
        for (pose, margin) in settled
            .map(|p| (p, 0.0))
            .into_iter()
            .chain([(polished, POLISH_MARGIN)])
        {
            let parts = all.score(&pose);
            let s = parts.0 - margin;
            if s <= best_score {
                continue;
            }
            best_score = s;
            best = Refined::new(pose, parts, h, observed.len());
        }
    }
    best
}

/// The correspondence gate a twin's ICP starts from, metres (its surface lies close already).
const TWIN_GATE_M: f64 = 0.01;

/// Polishing's steps, coarse to fine: (shift in metres, turn in degrees), each tried along and
/// about the camera's three axes, up to [`POLISH_ROUNDS`] moves per step.
const POLISH_STEPS: [(f64, f64); 3] = [(0.004, 3.0), (0.002, 1.5), (0.001, 0.75)];
const POLISH_ROUNDS: usize = 3;
/// How much more of the observation a polished pose must explain than ICP settled from it.
const POLISH_MARGIN: f64 = 0.01;

/// Hill-climbs the score from `pose` by small shifts and turns about the observed centroid
/// (camera frame). ICP fits geometry alone: where one face of a box fills the view its
/// in-plane position and turn are barely constrained, and the print (colour) decides them.
fn polish(scoring: &Scoring, centroid: &Vector3<f64>, mut pose: Pose) -> Pose {
    let mut best = scoring.score(&pose).0;
    let c = Translation3::from(*centroid);
    for (shift, turn) in POLISH_STEPS {
        for _ in 0..POLISH_ROUNDS {
            let mut improved = None;
            for axis in 0..3 {
                for sign in [-1.0, 1.0] {
                    let v = Vector3::ith(axis, sign);
                    let shifted = Translation3::from(v * shift) * pose;
                    let turned = c
                        * UnitQuaternion::from_scaled_axis(v * turn.to_radians())
                        * c.inverse()
                        * pose;
                    for candidate in [shifted, turned] {
                        let s = scoring.score(&candidate).0;
                        if s > best + 1e-9 {
                            best = s;
                            improved = Some(candidate);
                        }
                    }
                }
            }
            match improved {
                Some(p) => pose = p,
                None => break,
            }
        }
    }
    pose
}

/// How well `camera_from_object` explains `observed` by the score [`refine`] ranks its
/// hypotheses with (module docs, step 4): `(score, inlier fraction, free-space fraction)`,
/// with colour when both the model and `observed` have it. For judging a pose from elsewhere
/// (the truth, in `kreisel eval`) as the search would have.
pub fn fit(
    model: &ModelIndex,
    observed: &Observed,
    view: &DepthView,
    camera_from_object: &Pose,
) -> (f64, f64, f64) {
    let chroma = observed.chroma_for(model);
    let (s, inliers, free, _) = score(model, &observed.points, chroma, view, camera_from_object);
    (s, inliers, free)
}

/// Point-to-plane ICP of `observed` onto the model from `camera_from_object`; `None` when
/// fewer than 12 pairs survive an iteration's gate.
fn icp(
    model: &ModelIndex,
    observed: &[Point3<f64>],
    camera_from_object: &Pose,
    iterations: u32,
    start_gate: f64,
) -> Option<Pose> {
    // Solved as `object_from_camera`: the observed points move onto the fixed, indexed model.
    let mut m = camera_from_object.inverse();
    let mut gate = start_gate;
    for _ in 0..iterations {
        let mut a = Matrix6::<f64>::zeros();
        let mut b = Vector6::<f64>::zeros();
        let mut pairs = 0usize;
        // The camera's position in the object frame: a model normal must face it.
        let eye = m.translation.vector;
        for q in observed {
            let p = m * q;
            let Some((j, d2)) = model.index.nearest(&p) else {
                continue;
            };
            if d2 > gate * gate {
                continue;
            }
            let n = model.normals[j];
            if n.dot(&(eye - p.coords)) <= 0.0 {
                continue;
            }
            let r = n.dot(&(p - model.points[j]));
            let w = if r.abs() <= HUBER_M {
                1.0
            } else {
                HUBER_M / r.abs()
            };
            let c = p.coords.cross(&n);
            let jr = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
            a += w * jr * jr.transpose();
            b -= w * r * jr;
            pairs += 1;
        }
        if pairs < 12 {
            return None;
        }
        let a = a + Matrix6::identity() * (1e-9 * a.trace().max(1e-12));
        let x = a.cholesky()?.solve(&b);
        let omega = Vector3::new(x[0], x[1], x[2]);
        let v = Vector3::new(x[3], x[4], x[5]);
        m = Isometry3::from_parts(
            Translation3::from(v),
            UnitQuaternion::from_scaled_axis(omega),
        ) * m;
        gate = (gate * GATE_SHRINK).max(FINAL_GATE_M);
        if omega.norm() < 1e-5 && v.norm() < 1e-5 && gate <= FINAL_GATE_M {
            break;
        }
    }
    let out = m.inverse();
    out.translation
        .vector
        .iter()
        .chain(out.rotation.coords.iter())
        .all(|v| v.is_finite())
        .then_some(out)
}

/// `(score, inlier fraction, free-space fraction, inlier RMS)` of `camera_from_object`; with
/// `chroma` (per observed point) an inlier must also agree in colour with its model point.
fn score(
    model: &ModelIndex,
    observed: &[Point3<f64>],
    chroma: Option<&[[f64; 3]]>,
    view: &DepthView,
    camera_from_object: &Pose,
) -> (f64, f64, f64, f64) {
    let m = camera_from_object.inverse();
    let (mut inliers, mut sq) = (0usize, 0.0);
    for (i, q) in observed.iter().enumerate() {
        let p = m * q;
        if let Some((j, d2)) = model.index.nearest(&p) {
            let r = model.normals[j].dot(&(p - model.points[j]));
            let colour_agrees = chroma.is_none_or(|c| {
                let (a, b) = (c[i], model.chroma[j]);
                (a[0] - b[0]).abs() + (a[1] - b[1]).abs() + (a[2] - b[2]).abs() < CHROMA_TOLERANCE
            });
            if d2 <= (2.0 * INLIER_M) * (2.0 * INLIER_M) && r.abs() <= INLIER_M && colour_agrees {
                inliers += 1;
                sq += r * r;
            }
        }
    }
    let (mut facing, mut claims) = (0usize, 0usize);
    for (p, n) in model.points.iter().zip(&model.normals) {
        let c = camera_from_object * p;
        if (camera_from_object.rotation * n).dot(&c.coords) >= 0.0 {
            continue;
        }
        let Some((u, v)) = view.intrinsics.project(&c) else {
            continue;
        };
        let Some(z) = view.at(u.floor() as i64, v.floor() as i64) else {
            continue;
        };
        facing += 1;
        if z > c.z + FREE_SPACE_M {
            claims += 1;
        }
    }
    let inlier_fraction = inliers as f64 / observed.len().max(1) as f64;
    let free = claims as f64 / facing.max(1) as f64;
    let rms = if inliers > 0 {
        (sq / inliers as f64).sqrt()
    } else {
        f64::INFINITY
    };
    (inlier_fraction - free, inlier_fraction, free, rms)
}

/// `n` rotations spread evenly over SO(3) (Alexa's super-Fibonacci spiral, CVPR 2022):
/// deterministic, no clusters.
pub fn spread_rotations(n: usize) -> Vec<UnitQuaternion<f64>> {
    let phi = std::f64::consts::SQRT_2;
    let psi = 1.533_751_168_755_204_3;
    (0..n)
        .map(|i| {
            let s = i as f64 + 0.5;
            let r = (s / n as f64).sqrt();
            let big_r = (1.0 - s / n as f64).sqrt();
            let alpha = std::f64::consts::TAU * s / phi;
            let beta = std::f64::consts::TAU * s / psi;
            UnitQuaternion::from_quaternion(Quaternion::new(
                big_r * beta.cos(),
                r * alpha.sin(),
                r * alpha.cos(),
                big_r * beta.sin(),
            ))
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A closed box's surface points with outward normals, 5 mm apart.
    pub(crate) fn box_points(size: [f64; 3]) -> ModelPoints {
        let (mut pts, mut normals) = (Vec::new(), Vec::new());
        let step = 0.005;
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
                let na = (size[a] / step).round() as i32;
                let nb = (size[b] / step).round() as i32;
                for i in 0..=na {
                    for j in 0..=nb {
                        let mut p = [0.0; 3];
                        p[axis] = sign * size[axis] / 2.0;
                        p[a] = -size[a] / 2.0 + f64::from(i) * size[a] / f64::from(na);
                        p[b] = -size[b] / 2.0 + f64::from(j) * size[b] / f64::from(nb);
                        let mut n = [0.0; 3];
                        n[axis] = sign;
                        pts.push(p);
                        normals.push(n);
                    }
                }
            }
        }
        ModelPoints::from_metres(&pts, &normals)
    }

    /// Depth image of the box under `pose` seen by `k` (ray casting against its 6 faces).
    pub(crate) fn render_box(
        k: &Intrinsics,
        size: [f64; 3],
        pose: &Pose,
    ) -> (ImageBuffer<Luma<u16>, Vec<u16>>, Vec<u32>) {
        let (depth, map, _) = render_box_coloured(k, size, pose);
        (depth, map)
    }

    /// The two-coloured box's colour at a point of its frame: red where x > 0, blue elsewhere.
    fn box_colour(p: &[f64; 3]) -> [u8; 3] {
        if p[0] > 0.0 {
            [200, 40, 40]
        } else {
            [40, 40, 200]
        }
    }

    /// [`render_box`] with the colour image of the two-coloured box ([`box_colour`]).
    fn render_box_coloured(
        k: &Intrinsics,
        size: [f64; 3],
        pose: &Pose,
    ) -> (ImageBuffer<Luma<u16>, Vec<u16>>, Vec<u32>, image::RgbImage) {
        let inv = pose.inverse();
        let mut colour = image::RgbImage::new(k.width, k.height);
        let mut depth = ImageBuffer::new(k.width, k.height);
        let mut map = vec![0u32; (k.width * k.height) as usize];
        for y in 0..k.height {
            for x in 0..k.width {
                let dir = k
                    .backproject(f64::from(x) + 0.5, f64::from(y) + 0.5, 1.0)
                    .coords;
                // Slab intersection in the box frame.
                let o = inv * Point3::origin();
                let d = inv.rotation * dir;
                let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
                for a in 0..3 {
                    let h = size[a] / 2.0;
                    if d[a].abs() < 1e-12 {
                        if o[a].abs() > h {
                            t0 = f64::INFINITY;
                        }
                        continue;
                    }
                    let (mut ta, mut tb) = ((-h - o[a]) / d[a], (h - o[a]) / d[a]);
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                    }
                    t0 = t0.max(ta);
                    t1 = t1.min(tb);
                }
                if t0 <= t1 && t0.is_finite() {
                    let z = t0 * dir.z;
                    depth.put_pixel(x, y, Luma([(z / 0.000125).round() as u16]));
                    map[(y * k.width + x) as usize] = 1;
                    let hit = o + d * t0;
                    colour.put_pixel(x, y, image::Rgb(box_colour(&[hit.x, hit.y, hit.z])));
                }
            }
        }
        (depth, map, colour)
    }

    pub(crate) fn camera() -> Intrinsics {
        Intrinsics {
            width: 320,
            height: 240,
            fx: 300.0,
            fy: 300.0,
            cx: 160.0,
            cy: 120.0,
            distortion: Default::default(),
        }
    }

    fn setup(truth: &Pose) -> (ModelIndex, ImageBuffer<Luma<u16>, Vec<u16>>, Vec<u32>) {
        let size = [0.12, 0.08, 0.05];
        let model = ModelIndex::new(&box_points(size), 0.15).unwrap();
        let (depth, map) = render_box(&camera(), size, truth);
        (model, depth, map)
    }

    /// Instance 1's observed points in a whole 320 × 240 frame (no colour).
    fn observe(view: &DepthView, map: &[u32]) -> Observed {
        let mut pts = Observed::default();
        let pixels = map.iter().filter(|&&m| m == 1).count() as u64;
        observed_points(view, None, map, 1, [0, 0, 319, 239], pixels, 500, &mut pts);
        pts
    }

    fn run(truth: &Pose, start: &Pose, hypotheses: usize) -> Refined {
        let (model, depth, map) = setup(truth);
        let k = camera();
        let view = DepthView {
            depth: &depth,
            scale_m: 0.000125,
            intrinsics: &k,
        };
        let pts = observe(&view, &map);
        assert!(
            pts.points.len() > 100,
            "{} observed points",
            pts.points.len()
        );
        let options = RefineOptions {
            hypotheses,
            ..RefineOptions::default()
        };
        refine(&model, &pts, &view, start, &options).expect("refined")
    }

    fn truth() -> Pose {
        Isometry3::from_parts(
            Translation3::new(0.02, -0.01, 0.6),
            UnitQuaternion::from_euler_angles(0.5, 0.3, 0.9),
        )
    }

    fn errors(a: &Pose, b: &Pose) -> (f64, f64) {
        (
            (a.translation.vector - b.translation.vector).norm() * 1e3,
            a.rotation.angle_to(&b.rotation).to_degrees(),
        )
    }

    #[test]
    fn fit_scores_the_truth_as_the_search_scores_its_winner() {
        let t = truth();
        let (model, depth, map) = setup(&t);
        let k = camera();
        let view = DepthView {
            depth: &depth,
            scale_m: 0.000125,
            intrinsics: &k,
        };
        let pts = observe(&view, &map);
        let (score, inliers, free) = fit(&model, &pts, &view, &t);
        assert!(inliers > 0.9 && free < 0.05, "{inliers} {free}");
        assert!((score - (inliers - free)).abs() < 1e-12);
        let r = refine(&model, &pts, &view, &t, &RefineOptions::default()).unwrap();
        let winner = fit(&model, &pts, &view, &r.camera_from_object);
        assert!(
            (winner.1 - r.inlier_fraction).abs() < 1e-12,
            "{winner:?} {r:?}"
        );
        // 3 cm off is no fit.
        let off = Isometry3::from_parts(Translation3::new(0.05, -0.01, 0.6), t.rotation);
        assert!(fit(&model, &pts, &view, &off).0 < score - 0.3);
    }

    #[test]
    fn a_nearby_pose_converges_to_the_truth() {
        let t = truth();
        // 2 cm off (the net's depth is the surface's) and 10° off.
        let start = Isometry3::from_parts(
            Translation3::new(0.035, 0.0, 0.585),
            t.rotation * UnitQuaternion::from_euler_angles(0.1, -0.12, 0.08),
        );
        let before = errors(&start, &t);
        let r = run(&t, &start, 0);
        let (mm, deg) = errors(&r.camera_from_object, &t);
        assert!(
            mm < 2.0 && deg < 1.5,
            "{before:?} → {mm:.2} mm, {deg:.2}° ({r:?})"
        );
        assert!(r.inlier_fraction > 0.9, "{r:?}");
    }

    #[test]
    fn spread_hypotheses_recover_a_rotation_the_net_got_wrong() {
        let t = truth();
        // 100° off: beyond what ICP alone recovers.
        let start = Isometry3::from_parts(
            t.translation,
            t.rotation * UnitQuaternion::from_euler_angles(0.0, 1.75, 0.0),
        );
        let alone = run(&t, &start, 0);
        let searched = run(&t, &start, 48);
        let (mm, deg) = errors(&searched.camera_from_object, &t);
        // A box is symmetric under 180° turns about its axes: the angle to the nearest one.
        let sym = [
            UnitQuaternion::identity(),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, std::f64::consts::PI, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::PI),
        ];
        let deg_sym = sym
            .iter()
            .map(|s| {
                searched
                    .camera_from_object
                    .rotation
                    .angle_to(&(t.rotation * s))
                    .to_degrees()
            })
            .fold(f64::INFINITY, f64::min);
        assert!(
            mm < 3.0 && deg_sym < 2.0,
            "{mm:.2} mm {deg:.1}° ({deg_sym:.1}° up to the box's symmetry)"
        );
        assert!(
            searched.inlier_fraction - searched.free_space_fraction
                >= alone.inlier_fraction - alone.free_space_fraction,
            "{alone:?} vs {searched:?}"
        );
    }

    /// The two-coloured box ([`box_colour`], 0.12 × 0.08 × 0.05 m) at [`truth`]: its plain and
    /// coloured model points, the frame's observation of it, and the pose turned 180° about its
    /// z axis (the same surface, the colours swapped).
    struct ColouredBox {
        plain: ModelPoints,
        coloured: ModelPoints,
        k: Intrinsics,
        depth: ImageBuffer<Luma<u16>, Vec<u16>>,
        observed: Observed,
        flipped: Pose,
    }

    impl ColouredBox {
        fn new() -> Self {
            let size = [0.12, 0.08, 0.05];
            let t = truth();
            let plain = box_points(size);
            let colours = plain.points_m().map(|p| box_colour(&p)).collect::<Vec<_>>();
            let coloured = plain.clone().with_colours(colours);
            let k = camera();
            let (depth, map, rgb) = render_box_coloured(&k, size, &t);
            let pixels = map.iter().filter(|&&m| m == 1).count() as u64;
            let mut observed = Observed::default();
            let view = DepthView {
                depth: &depth,
                scale_m: 0.000125,
                intrinsics: &k,
            };
            let whole = [0, 0, 319, 239];
            observed_points(
                &view,
                Some(&rgb),
                &map,
                1,
                whole,
                pixels,
                500,
                &mut observed,
            );
            let flipped = Isometry3::from_parts(
                t.translation,
                t.rotation * UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::PI),
            );
            ColouredBox {
                plain,
                coloured,
                k,
                depth,
                observed,
                flipped,
            }
        }

        /// Refines from the flipped pose: the angle to the truth up to the box's remaining
        /// symmetry (180° about x: the colours split at x = 0), the translation error (mm), and
        /// the outcome.
        fn refine_flipped(&self, m: &ModelPoints, options: &RefineOptions) -> (f64, f64, Refined) {
            let t = truth();
            let view = DepthView {
                depth: &self.depth,
                scale_m: 0.000125,
                intrinsics: &self.k,
            };
            let model = ModelIndex::new(m, 0.15).unwrap();
            let r = refine(&model, &self.observed, &view, &self.flipped, options).unwrap();
            let about_x = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
            let q = r.camera_from_object.rotation;
            let deg = q
                .angle_to(&t.rotation)
                .min(q.angle_to(&(t.rotation * about_x)))
                .to_degrees();
            let mm = (r.camera_from_object.translation.vector - t.translation.vector).norm() * 1e3;
            (deg, mm, r)
        }
    }

    #[test]
    fn the_winners_twins_undo_a_flip_that_icp_alone_keeps() {
        // No spread starts: ICP from the flipped pose fits the surface and keeps the flip; the
        // twins step turns it back.
        let scene = ColouredBox::new();
        let run = |polish: bool| {
            let options = RefineOptions {
                hypotheses: 0,
                polish,
                ..RefineOptions::default()
            };
            scene.refine_flipped(&scene.coloured, &options)
        };
        let (deg, mm, r) = run(false);
        assert!(deg > 170.0, "without the twins: {deg:.1}° ({r:?})");
        assert!(
            mm < 10.0,
            "the flipped fit sits on the surface too: {mm:.1} mm"
        );
        let (deg, mm, r) = run(true);
        // Measured: 0.1° and 4.2 mm.
        assert!(
            deg < 2.0 && mm < 6.0,
            "with the twins: {deg:.1}° {mm:.1} mm ({r:?})"
        );
        assert!(r.hypothesis >= 2, "a twin won: {r:?}");
    }

    #[test]
    fn colour_tells_apart_the_poses_geometry_cannot() {
        let scene = ColouredBox::new();
        // The search alone, without the twins step.
        let options = RefineOptions {
            hypotheses: 24,
            polish: false,
            ..RefineOptions::default()
        };
        let (with, _, r) = scene.refine_flipped(&scene.coloured, &options);
        assert!(with < 2.0, "with colours: {with:.1}° off ({r:?})");
        assert!(r.inlier_fraction > 0.8, "{r:?}");
        // Without colours the flipped start fits as well as the truth and stays.
        let (without, _, r) = scene.refine_flipped(&scene.plain, &options);
        assert!(r.inlier_fraction > 0.8, "{r:?}");
        assert!(without > 170.0, "without colours: {without:.1}°");
    }

    #[test]
    fn too_few_points_give_no_refinement() {
        let (model, depth, _) = setup(&truth());
        let k = camera();
        let view = DepthView {
            depth: &depth,
            scale_m: 0.000125,
            intrinsics: &k,
        };
        let pts = Observed {
            points: vec![Point3::new(0.0, 0.0, 0.6); 5],
            chroma: Vec::new(),
        };
        assert_eq!(
            refine(&model, &pts, &view, &truth(), &RefineOptions::default()).err(),
            Some(NoFit::TooFewPoints(5))
        );
    }

    #[test]
    fn spread_rotations_are_unit_and_distinct() {
        let r = spread_rotations(24);
        assert_eq!(r.len(), 24);
        for (i, a) in r.iter().enumerate() {
            assert!((a.norm() - 1.0).abs() < 1e-9);
            for b in &r[i + 1..] {
                assert!(a.angle_to(b) > 0.2);
            }
        }
    }
}
