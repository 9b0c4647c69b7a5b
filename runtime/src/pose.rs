//! The pose stage (thesis chapter 5, figure 6.1, and its future work: 5D → 6D): the pose net
//! loaded and checked, the crop of each instance, and the full `camera_from_object`.
//!
//! For an instance of class `c` seen at median depth `z` the crop is the square centred on its
//! mask box, of side `crop_px(c) · reference_distance_m(c) / z · fx / focal_px(c)` camera
//! pixels (`kreisel.pose`, [`PoseObject`]): the object appears at the scale it was trained at.
//! Pixels of the crop outside the instance's mask are pushed towards red
//! ([`kreisel_models::pose::push_towards_red`]), or all one colour where `kreisel.pose` says `background: flat`
//! ([`CropBackground`]); crop pixels beyond the frame are mid grey pushed
//! ([`FLAT_BACKGROUND`]).
//! The crop is sampled (nearest pixel) at most [`CROP_SAMPLE_PX`] wide and scaled to the net's
//! input with the same triangle filter the trainer used. A net whose `kreisel.pose` says
//! `upright` reads the crop turned upright (`kreisel_models::pose::Upright`): by `−φ` about
//! its centre, `φ` the orientation of the instance's pixels in the window
//! ([`instance_upright`]); its output is turned back.
//!
//! The net gives the pixel in the crop of its class's point (`PoseObject::point_m`: the
//! model's centre; the origin for nets written before it) and the rotation. That pixel in the
//! frame, the median valid depth of the instance's pixels in a 7 × 7 window around it (the
//! instance's median depth when there are none) and the intrinsics give the point's position
//! `p`, the quaternion the rotation `R`, and the translation is `p − R·point_m`. That depth is
//! the visible surface's: the point lies behind it by up to the object's radius, which ICP
//! against the model points removes. Symmetric objects' rotations are canonical over their symmetry
//! (`kreisel_models::symmetry`), so any symmetric equivalent is as right.

use crate::error::{Result, RuntimeError};
use crate::net::{check_tensor_names, parse_kind};
use crate::resample::Resampler;
use image::RgbImage;
use kreisel_hal::geometry::Intrinsics;
use kreisel_models::onnx::{NetKind, NetMetadata, INPUT_NAME, POSE_OUTPUT_NAME};
use kreisel_models::pose::{
    CropBackground, MaskMoments, PoseObject, PoseSpec, Upright, FLAT_BACKGROUND,
};
use nalgebra::{Quaternion, UnitQuaternion};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tract_onnx::prelude::*;

/// Crops are sampled at most this many pixels wide before the triangle filter scales them to
/// the net's input: the size of the trainer's crops (`kreisel train synth`'s default 320), so
/// the runtime's crop goes through the same last scaling the training crops did.
pub const CROP_SAMPLE_PX: f64 = 320.0;

/// Crops smaller than this many camera pixels carry too little to pose.
pub const MIN_CROP_PX: f64 = 8.0;

/// Crops larger than this many times the frame's longer side are refused (a depth far too
/// small for the object).
pub const MAX_CROP_FRAMES: f64 = 4.0;

/// A pose network, optimised and ready to run.
#[derive(Debug, Clone)]
pub struct PoseNet {
    path: PathBuf,
    meta: NetMetadata,
    spec: PoseSpec,
    plan: Arc<TypedRunnableModel>,
}

impl PoseNet {
    /// Loads and checks the pose net `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| RuntimeError::file("read", path, e))?;
        Self::from_bytes(path, &bytes)
    }

    /// Loads and checks a pose net from its bytes; `path` names it in errors.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let (model, meta) = parse_kind(path, bytes, NetKind::Pose)?;
        let file = path.display().to_string();
        let spec = meta
            .pose
            .clone()
            .ok_or_else(|| kreisel_models::onnx::MetadataError {
                file: file.clone(),
                key: kreisel_models::onnx::KEY_POSE.into(),
                reason: "missing".into(),
            })?;
        let bad = |reason: String| RuntimeError::bad_file(path, reason);
        check_tensor_names(&model, path, "a pose net", POSE_OUTPUT_NAME, "")?;
        let s = meta.input.width as usize;
        let fact = InferenceFact::dt_shape(f32::datum_type(), tvec!(1, 3, s, s));
        let typed = model
            .with_input_fact(0, fact)
            .and_then(|m| m.into_optimized())
            .map_err(|e| {
                bad(format!(
                    "tract cannot run it with input `{INPUT_NAME}` 1×3×{s}×{s}: {e:#}"
                ))
            })?;
        let blocks = spec.block_count();
        let shape = typed
            .output_fact(0)
            .ok()
            .and_then(|f| f.shape.as_concrete().map(<[usize]>::to_vec));
        if shape.as_deref() != Some(&[1, blocks, 6]) {
            return Err(bad(format!(
                "tensor `{POSE_OUTPUT_NAME}` has shape {shape:?}, expected [1, {blocks}, 6] \
                 (`kreisel.pose`: {:?} blocks for {} classes)",
                spec.blocks,
                spec.objects.len()
            )));
        }
        let plan = typed.into_runnable().map_err(|e| bad(format!("{e:#}")))?;
        Ok(PoseNet {
            path: path.to_path_buf(),
            meta,
            spec,
            plan,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn metadata(&self) -> &NetMetadata {
        &self.meta
    }

    pub fn spec(&self) -> &PoseSpec {
        &self.spec
    }

    /// Side of the crop the net reads.
    pub fn side(&self) -> u32 {
        self.meta.input.width
    }

    /// A running state: tract's buffers, the input tensor and the crop images, reused.
    pub fn session(&self) -> Result<PoseSession> {
        let err = |e: TractError| RuntimeError::Inference {
            path: self.path.clone(),
            reason: format!("{e:#}"),
        };
        let s = self.side() as usize;
        Ok(PoseSession {
            net: self.clone(),
            state: self.plan.spawn().map_err(err)?,
            input: Arc::new(Tensor::zero::<f32>(&[1, 3, s, s]).map_err(err)?),
            crop: CropBuilder::with_background(self.spec.background),
            resamplers: HashMap::new(),
        })
    }
}

/// The window of a crop in frame pixels: top-left corner and side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CropWindow {
    pub x0: f64,
    pub y0: f64,
    pub side: f64,
}

/// Why a crop could not be made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CropRefusal {
    TooSmall,
    TooLarge,
}

/// The crop of an instance with box `bbox` (inclusive pixels) at depth `depth_m` (see the
/// module docs).
pub fn crop_window(
    bbox: [u32; 4],
    depth_m: f64,
    object: &PoseObject,
    fx: f64,
    frame: (u32, u32),
) -> std::result::Result<CropWindow, CropRefusal> {
    let side = object.crop_px * object.reference_distance_m / depth_m * fx / object.focal_px;
    if !side.is_finite() || side < MIN_CROP_PX {
        return Err(CropRefusal::TooSmall);
    }
    if side > MAX_CROP_FRAMES * f64::from(frame.0.max(frame.1)) {
        return Err(CropRefusal::TooLarge);
    }
    let cx = (f64::from(bbox[0]) + f64::from(bbox[2]) + 1.0) / 2.0;
    let cy = (f64::from(bbox[1]) + f64::from(bbox[3]) + 1.0) / 2.0;
    Ok(CropWindow {
        x0: cx - side / 2.0,
        y0: cy - side / 2.0,
        side,
    })
}

/// The turn that sets the crop of instance `instance` (its value in `instance_map`, frame
/// `width` pixels wide) in `window` upright: the orientation of its pixels whose centres lie
/// in the window (moments about the window's centre); no turn with fewer than three.
pub fn instance_upright(
    instance_map: &[u32],
    width: u32,
    instance: u32,
    window: CropWindow,
) -> Upright {
    let mut m = MaskMoments::default();
    let height = instance_map.len() / (width as usize).max(1);
    let (cx, cy) = (window.x0 + window.side / 2.0, window.y0 + window.side / 2.0);
    let span = |lo: f64, n: usize| {
        let a = (lo - 0.5).ceil().clamp(0.0, n as f64) as usize;
        let b = (lo + window.side - 0.5).ceil().clamp(0.0, n as f64) as usize;
        a..b
    };
    for y in span(window.y0, height) {
        let row = &instance_map[y * width as usize..(y + 1) * width as usize];
        for x in span(window.x0, width as usize) {
            if row[x] == instance {
                m.add(x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
            }
        }
    }
    Upright {
        angle: m.orientation().unwrap_or(0.0),
    }
}

/// A posed instance: the pixel of its class's point in the frame, the rotation, and that
/// point (object frame, metres; `PoseObject::point_m`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawPose {
    pub origin_px: [f64; 2],
    pub rotation: UnitQuaternion<f64>,
    pub point_m: [f64; 3],
}

/// Builds an instance's crop, sampled from the frame (nearest pixel), with the pixels of other
/// instances and the background pushed towards red or replaced by one colour
/// ([`CropBackground`]); its buffers are reused crop after crop.
#[derive(Debug, Clone)]
pub struct CropBuilder {
    /// The last crop built.
    pub image: RgbImage,
    /// Per crop column, its frame column (`None`: beyond the frame).
    columns: Vec<Option<usize>>,
    /// Per crop column of an upright crop, `UprightSampler::scaled` of its offset.
    turned: Vec<(f64, f64)>,
    /// A non-object pixel per channel and value ([`CropBackground::table`]).
    others: [[u8; 256]; 3],
}

impl Default for CropBuilder {
    fn default() -> Self {
        Self::new()
    }
}

impl CropBuilder {
    /// A builder of the thesis's crops ([`CropBackground::Pushed`]).
    pub fn new() -> Self {
        Self::with_background(CropBackground::Pushed)
    }

    /// A builder whose crops show `background` outside the instance.
    pub fn with_background(background: CropBackground) -> Self {
        CropBuilder {
            image: RgbImage::new(1, 1),
            columns: Vec::new(),
            turned: Vec::new(),
            others: background.table(),
        }
    }

    /// Samples `window` of `colour` into [`CropBuilder::image`] at its side, at most
    /// [`CROP_SAMPLE_PX`]: the pixels of instance `instance` (its value in `instance_map`) as
    /// they are, the others pushed towards red (or flat, [`CropBuilder::with_background`]),
    /// those beyond the frame [`FLAT_BACKGROUND`]. Returns the side.
    pub fn build(
        &mut self,
        colour: &RgbImage,
        instance_map: &[u32],
        instance: u32,
        window: CropWindow,
    ) -> u32 {
        let (fw, fh) = colour.dimensions();
        let (side_px, step) = self.size_for(window);
        let column = |i: u32| {
            let sx = (window.x0 + (f64::from(i) + 0.5) * step).floor();
            (sx >= 0.0 && sx < f64::from(fw)).then_some(sx as usize)
        };
        self.columns.clear();
        self.columns.extend((0..side_px).map(column));
        let others = &self.others;
        let outside = FLAT_BACKGROUND;
        let (fw, src) = (fw as usize, colour.as_raw());
        let rows = self.image.chunks_exact_mut(side_px as usize * 3);
        for (j, out) in (0..side_px).zip(rows) {
            let sy = (window.y0 + (f64::from(j) + 0.5) * step).floor();
            let row = (sy >= 0.0 && sy < f64::from(fh)).then_some(sy as usize);
            for (px, col) in out.chunks_exact_mut(3).zip(&self.columns) {
                let p = match (row, *col) {
                    (Some(y), Some(x)) => {
                        frame_pixel(others, src, instance_map, instance, y * fw + x)
                    }
                    _ => outside,
                };
                px.copy_from_slice(&p);
            }
        }
        side_px
    }

    /// Sizes [`CropBuilder::image`] for `window`: its side and the frame pixels per crop pixel.
    fn size_for(&mut self, window: CropWindow) -> (u32, f64) {
        let side_px = window.side.min(CROP_SAMPLE_PX).round().max(1.0) as u32;
        if self.image.dimensions() != (side_px, side_px) {
            self.image = RgbImage::new(side_px, side_px);
        }
        (side_px, window.side / f64::from(side_px))
    }

    /// [`CropBuilder::build`] turned upright by `turn` (`kreisel_models::pose::Upright`): crop
    /// pixel `q` shows the frame pixel nearest to `c + R(φ)·(q − c)`, `c` the window's centre,
    /// mid grey pushed towards red where that point lies outside the window or the frame.
    pub fn build_upright(
        &mut self,
        colour: &RgbImage,
        instance_map: &[u32],
        instance: u32,
        window: CropWindow,
        turn: Upright,
    ) -> u32 {
        let (fw, fh) = colour.dimensions();
        let (side_px, step) = self.size_for(window);
        let half = window.side / 2.0;
        let (cx, cy) = (window.x0 + half, window.y0 + half);
        let sampler = turn.sampler();
        let others = &self.others;
        let outside = FLAT_BACKGROUND;
        let (fwu, src) = (fw as usize, colour.as_raw());
        // Each column's products once; a pixel is then two sums (the same values as
        // `source_of`), and the frame pixel the truncation of a point checked to be inside.
        self.turned.clear();
        self.turned
            .extend((0..side_px).map(|i| sampler.scaled((f64::from(i) + 0.5) * step - half)));
        let (w, h) = (f64::from(fw), f64::from(fh));
        let rows = self.image.chunks_exact_mut(side_px as usize * 3);
        for (j, out) in (0..side_px).zip(rows) {
            let (cqy, sqy) = sampler.scaled((f64::from(j) + 0.5) * step - half);
            for (&(cqx, sqx), px) in self.turned.iter().zip(out.chunks_exact_mut(3)) {
                let (dx, dy) = (cqx - sqy, sqx + cqy);
                let (sx, sy) = (cx + dx, cy + dy);
                let inside = (-half..half).contains(&dx)
                    && (-half..half).contains(&dy)
                    && (0.0..w).contains(&sx)
                    && (0.0..h).contains(&sy);
                let p = if inside {
                    let k = sy as usize * fwu + sx as usize;
                    frame_pixel(others, src, instance_map, instance, k)
                } else {
                    outside
                };
                px.copy_from_slice(&p);
            }
        }
        side_px
    }
}

/// Frame pixel `k` of `src` (RGB bytes) as a crop shows it: as it is on instance `instance`,
/// through `others` ([`CropBackground::table`]) elsewhere.
#[inline]
fn frame_pixel(
    others: &[[u8; 256]; 3],
    src: &[u8],
    instance_map: &[u32],
    instance: u32,
    k: usize,
) -> [u8; 3] {
    let p = [src[3 * k], src[3 * k + 1], src[3 * k + 2]];
    if instance_map.get(k) == Some(&instance) {
        p
    } else {
        [
            others[0][usize::from(p[0])],
            others[1][usize::from(p[1])],
            others[2][usize::from(p[2])],
        ]
    }
}

/// One thread's way of running a [`PoseNet`].
#[derive(Debug)]
pub struct PoseSession {
    net: PoseNet,
    state: TypedSimpleState,
    input: Arc<Tensor>,
    crop: CropBuilder,
    /// One per crop side seen (crops of one object at one depth recur frame after frame).
    resamplers: HashMap<u32, Resampler>,
}

impl PoseSession {
    pub fn net(&self) -> &PoseNet {
        &self.net
    }

    /// The pose of instance `instance` (its value in `instance_map`, 1-based) of class
    /// `class_id` in `window` of `colour`; `None` when the net's output is not finite.
    pub fn run(
        &mut self,
        colour: &RgbImage,
        instance_map: &[u32],
        instance: u32,
        class_id: u8,
        window: CropWindow,
    ) -> Result<Option<RawPose>> {
        let turn = self
            .net
            .spec
            .upright
            .then(|| instance_upright(instance_map, colour.width(), instance, window));
        let side_px = match turn {
            Some(t) => self
                .crop
                .build_upright(colour, instance_map, instance, window, t),
            None => self.crop.build(colour, instance_map, instance, window),
        };
        let s = self.net.side();
        let resampler = self
            .resamplers
            .entry(side_px)
            .or_insert_with(|| Resampler::new((side_px, side_px), (s, s)));
        let err = |reason: String| RuntimeError::Inference {
            path: self.net.path.clone(),
            reason,
        };
        let t = Arc::make_mut(&mut self.input);
        let mut view = t
            .try_as_plain_ram_mut()
            .map_err(|e| err(format!("{e:#}")))?;
        let values = view
            .as_slice_mut::<f32>()
            .map_err(|e| err(format!("{e:#}")))?;
        if !resampler.run(&self.crop.image, &self.net.meta.input, values) {
            return Err(err("the crop does not fit the resampler".into()));
        }
        let out = self
            .state
            .run(tvec!(TValue::from_const(self.input.clone())))
            .map_err(|e| err(format!("{e:#}")))?;
        let y = out
            .first()
            .ok_or_else(|| err("no output".into()))?
            .try_as_plain_ram()
            .map_err(|e| err(format!("{e:#}")))?
            .as_slice::<f32>()
            .map_err(|e| err(format!("{e:#}")))?;
        let b = self.net.spec.block_of(usize::from(class_id));
        let Some(v) = y.get(b * 6..b * 6 + 6) else {
            return Err(err(format!("{} values, no block {b}", y.len())));
        };
        let v: Vec<f64> = v.iter().map(|&x| f64::from(x)).collect();
        if !v.iter().all(|x| x.is_finite()) {
            return Ok(None);
        }
        let mut unit = [
            self.net.spec.xy.to_unit(v[0], s),
            self.net.spec.xy.to_unit(v[1], s),
        ];
        let mut wxyz = [v[2], v[3], v[4], v[5]];
        if let Some(t) = turn {
            unit = t.origin_unit(unit);
            wxyz = t.rotation(wxyz);
        }
        let [xu, yu] = unit;
        let q = Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]);
        if q.norm() < 1e-6 {
            return Ok(None);
        }
        Ok(Some(RawPose {
            origin_px: [
                window.x0 + (xu + 1.0) / 2.0 * window.side,
                window.y0 + (yu + 1.0) / 2.0 * window.side,
            ],
            rotation: UnitQuaternion::from_quaternion(q),
            point_m: self
                .net
                .spec
                .objects
                .get(usize::from(class_id).saturating_sub(1))
                .map_or([0.0; 3], |o| o.point_m),
        }))
    }
}

/// The median depth (metres) of the instance's valid pixels within `radius` of `px`.
pub fn depth_near(
    depth: &image::ImageBuffer<image::Luma<u16>, Vec<u16>>,
    scale_m: f64,
    instance_map: &[u32],
    instance: u32,
    px: [f64; 2],
    radius: i64,
    scratch: &mut Vec<f64>,
) -> Option<f64> {
    let (w, h) = depth.dimensions();
    scratch.clear();
    let (cx, cy) = (px[0].floor() as i64, px[1].floor() as i64);
    for y in (cy - radius).max(0)..=(cy + radius).min(i64::from(h) - 1) {
        for x in (cx - radius).max(0)..=(cx + radius).min(i64::from(w) - 1) {
            let i = (y as u32 * w + x as u32) as usize;
            if instance_map.get(i) != Some(&instance) {
                continue;
            }
            let d = depth.get_pixel(x as u32, y as u32).0[0];
            if d != 0 && d != u16::MAX {
                scratch.push(f64::from(d) * scale_m);
            }
        }
    }
    if scratch.is_empty() {
        return None;
    }
    scratch.sort_by(|a, b| a.total_cmp(b));
    Some(scratch[scratch.len() / 2])
}

/// `camera_from_object` as a 4 × 4 row-major matrix from the pixel of the object's point
/// `point_m` (object frame, metres), the point's depth and the rotation: the point's position
/// `p` from pixel and depth, the translation `p − R·point_m`; `None` when not finite.
pub fn pose_matrix(
    k: &Intrinsics,
    point_px: [f64; 2],
    depth_m: f64,
    rotation: &UnitQuaternion<f64>,
    point_m: [f64; 3],
) -> Option<[[f64; 4]; 4]> {
    let t = k.backproject(point_px[0], point_px[1], depth_m).coords
        - rotation * nalgebra::Vector3::from(point_m);
    let r = rotation.to_rotation_matrix();
    let m = r.matrix();
    let rows = [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)], t.x],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)], t.y],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)], t.z],
        [0.0, 0.0, 0.0, 1.0],
    ];
    rows.iter().flatten().all(|v| v.is_finite()).then_some(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kreisel_models::pose::push_towards_red;

    #[test]
    fn flat_crops_keep_the_instance_and_nothing_around_it() {
        let (fw, fh) = (60u32, 50u32);
        let colour =
            RgbImage::from_fn(fw, fh, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 7]));
        let map: Vec<u32> = (0..fw * fh).map(|k| 2 - u32::from((k % fw) < 30)).collect();
        let w = CropWindow {
            x0: -5.0,
            y0: 10.0,
            side: 40.0,
        };
        let mut flat = CropBuilder::with_background(CropBackground::Flat);
        let mut pushed = CropBuilder::new();
        flat.build(&colour, &map, 1, w);
        pushed.build(&colour, &map, 1, w);
        let mut kept = 0;
        for (i, j, p) in flat.image.enumerate_pixels() {
            let q = pushed.image.get_pixel(i, j);
            let (x, y) = (i as i64 - 5, j as i64 + 10);
            if (0..30).contains(&x) {
                assert_eq!(p, q, "the instance's pixel {x} {y}");
                assert_eq!(p.0, colour.get_pixel(x as u32, y as u32).0);
                kept += 1;
            } else {
                assert_eq!(p.0, FLAT_BACKGROUND, "{x} {y}");
            }
        }
        assert_eq!(kept, 30 * 40);
        // The pushed crop shows the other instance's pixels.
        assert_eq!(
            pushed.image.get_pixel(39, 0).0,
            push_towards_red(colour.get_pixel(34, 10).0)
        );
    }

    /// The crop pixel by pixel, as the pose trainer's crops are defined: nearest frame pixel,
    /// non-instance pixels pushed towards red, beyond the frame mid grey pushed.
    fn reference_crop(colour: &RgbImage, map: &[u32], instance: u32, w: CropWindow) -> RgbImage {
        let (fw, fh) = colour.dimensions();
        let side = w.side.min(CROP_SAMPLE_PX).round().max(1.0) as u32;
        let step = w.side / f64::from(side);
        RgbImage::from_fn(side, side, |i, j| {
            let sx = (w.x0 + (f64::from(i) + 0.5) * step).floor();
            let sy = (w.y0 + (f64::from(j) + 0.5) * step).floor();
            if sx < 0.0 || sy < 0.0 || sx >= f64::from(fw) || sy >= f64::from(fh) {
                return image::Rgb(push_towards_red([128, 128, 128]));
            }
            let (x, y) = (sx as u32, sy as u32);
            let p = colour.get_pixel(x, y).0;
            if map[(y * fw + x) as usize] == instance {
                image::Rgb(p)
            } else {
                image::Rgb(push_towards_red(p))
            }
        })
    }

    #[test]
    fn upright_crops_turn_the_plain_crop() {
        let (fw, fh) = (80u32, 60u32);
        let colour = RgbImage::from_fn(fw, fh, |x, y| {
            image::Rgb([(x * 3) as u8, (y * 4) as u8, ((x * y) % 256) as u8])
        });
        let map: Vec<u32> = (0..fw * fh)
            .map(|k| u32::from((k % fw) < 45 && (k / fw) > 12))
            .collect();
        let mut plain = CropBuilder::new();
        let mut turned = CropBuilder::new();
        // No turn: the plain crop.
        for (x0, y0, side) in [(10.0, 5.0, 30.0), (-7.3, -4.9, 25.5), (50.2, 40.7, 21.0)] {
            let w = CropWindow { x0, y0, side };
            plain.build(&colour, &map, 1, w);
            turned.build_upright(&colour, &map, 1, w, Upright { angle: 0.0 });
            assert_eq!(plain.image, turned.image, "{w:?}");
        }
        // A quarter turn of a crop sampled pixel for pixel: turned (i, j) = plain (side−1−j, i).
        let w = CropWindow {
            x0: 12.0,
            y0: 8.0,
            side: 40.0,
        };
        plain.build(&colour, &map, 1, w);
        turned.build_upright(
            &colour,
            &map,
            1,
            w,
            Upright {
                angle: std::f64::consts::FRAC_PI_2,
            },
        );
        for j in 0..40 {
            for i in 0..40 {
                assert_eq!(
                    turned.image.get_pixel(i, j),
                    plain.image.get_pixel(39 - j, i),
                    "{i} {j}"
                );
            }
        }
        // An eighth turn leaves the corners outside the window: mid grey pushed.
        turned.build_upright(
            &colour,
            &map,
            1,
            w,
            Upright {
                angle: std::f64::consts::FRAC_PI_4,
            },
        );
        assert_eq!(
            turned.image.get_pixel(0, 0).0,
            push_towards_red([128, 128, 128])
        );
    }

    #[test]
    fn the_upright_turn_follows_the_instance() {
        let (fw, fh) = (120u32, 100u32);
        // A bar through (60, 50) along `a`, thicker at one end.
        for a in [0.0f64, 0.7, 2.0, -2.6] {
            let (s, c) = a.sin_cos();
            let map: Vec<u32> = (0..fw * fh)
                .map(|k| {
                    let (x, y) = (
                        f64::from(k % fw) + 0.5 - 60.0,
                        f64::from(k / fw) + 0.5 - 50.0,
                    );
                    let (u, v) = (c * x + s * y, -s * x + c * y);
                    let half_width = if u > 0.0 { 3.0 } else { 7.0 };
                    u32::from(u.abs() < 30.0 && v.abs() < half_width) * 3
                })
                .collect();
            let w = CropWindow {
                x0: 10.0,
                y0: 0.0,
                side: 100.0,
            };
            let t = instance_upright(&map, fw, 3, w);
            // The thin end is the tail: the turn points at it.
            let d = (t.angle - a).rem_euclid(std::f64::consts::TAU);
            assert!(d.min(std::f64::consts::TAU - d) < 0.05, "{a}: {}", t.angle);
            assert_eq!(instance_upright(&map, fw, 9, w).angle, 0.0);
        }
    }

    #[test]
    fn crops_match_the_pixelwise_definition() {
        let (fw, fh) = (64u32, 48u32);
        let colour = RgbImage::from_fn(fw, fh, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, ((x * y) % 256) as u8])
        });
        // Instance 2 is a disc, instance 1 the rest of the left half.
        let map: Vec<u32> = (0..fw * fh)
            .map(|k| {
                let (x, y) = ((k % fw) as f64, (k / fw) as f64);
                if (x - 30.0).hypot(y - 20.0) < 9.0 {
                    2
                } else {
                    u32::from(x < 32.0)
                }
            })
            .collect();
        let mut b = CropBuilder::new();
        for (x0, y0, side) in [
            (10.0, 5.0, 30.0),     // inside, upscaled
            (-7.3, -4.9, 25.5),    // over the top-left corner
            (50.2, 40.7, 21.0),    // over the bottom-right corner
            (-40.0, -30.0, 400.0), // larger than the frame and than CROP_SAMPLE_PX
            (100.0, 100.0, 12.0),  // wholly outside
        ] {
            let w = CropWindow { x0, y0, side };
            for instance in [1, 2, 7] {
                let side_px = b.build(&colour, &map, instance, w);
                let want = reference_crop(&colour, &map, instance, w);
                assert_eq!(side_px, want.width());
                assert_eq!(b.image, want, "window {w:?}, instance {instance}");
            }
        }
        // The pushed and the unpushed pixels are both there: the test can tell them apart.
        let w = CropWindow {
            x0: 20.0,
            y0: 10.0,
            side: 20.0,
        };
        b.build(&colour, &map, 2, w);
        let kept = b
            .image
            .pixels()
            .filter(|p| p.0 == colour.get_pixel(20 + 10, 10 + 10).0)
            .count();
        assert!(kept >= 1);
        assert!(b
            .image
            .pixels()
            .any(|p| p.0 == push_towards_red(colour.get_pixel(20, 10).0)));
    }

    fn object() -> PoseObject {
        PoseObject {
            name: "o".into(),
            crop_px: 200.0,
            reference_distance_m: 0.6,
            focal_px: 600.0,
            symmetry: Default::default(),
            diameter_m: 0.2,
            model_points: Default::default(),
            point_m: [0.0; 3],
        }
    }

    #[test]
    fn crops_scale_with_depth_and_focal_length() {
        let w = crop_window([100, 100, 199, 149], 0.6, &object(), 600.0, (640, 480)).unwrap();
        assert_eq!(
            (w.side, w.x0 + w.side / 2.0, w.y0 + w.side / 2.0),
            (200.0, 150.0, 125.0)
        );
        let far = crop_window([100, 100, 199, 149], 1.2, &object(), 600.0, (640, 480)).unwrap();
        assert_eq!(far.side, 100.0);
        let long = crop_window([100, 100, 199, 149], 1.2, &object(), 1200.0, (640, 480)).unwrap();
        assert_eq!(long.side, 200.0);
        assert_eq!(
            crop_window([0, 0, 1, 1], 100.0, &object(), 600.0, (640, 480)),
            Err(CropRefusal::TooSmall)
        );
        assert_eq!(
            crop_window([0, 0, 1, 1], 0.01, &object(), 600.0, (640, 480)),
            Err(CropRefusal::TooLarge)
        );
        assert!(crop_window([0, 0, 1, 1], f64::NAN, &object(), 600.0, (640, 480)).is_err());
    }

    #[test]
    fn the_pose_matrix_is_the_ray_at_the_depth_and_the_rotation() {
        let k = Intrinsics {
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 600.0,
            cx: 320.0,
            cy: 240.0,
            distortion: Default::default(),
        };
        let r = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        let m = pose_matrix(&k, [380.0, 240.0], 0.6, &r, [0.0; 3]).unwrap();
        assert!((m[0][3] - 0.06).abs() < 1e-12 && m[1][3].abs() < 1e-12 && m[2][3] == 0.6);
        let back = r.to_rotation_matrix();
        assert!((m[1][2] - back[(1, 2)]).abs() < 1e-12);
        assert!(pose_matrix(&k, [f64::NAN, 0.0], 0.6, &r, [0.0; 3]).is_none());
        // A point off the origin: it lands at the ray's point, the origin behind it by R·point.
        let point = [0.01, -0.02, 0.05];
        let m = pose_matrix(&k, [380.0, 240.0], 0.6, &r, point).unwrap();
        let at =
            r * nalgebra::Vector3::from(point) + nalgebra::Vector3::new(m[0][3], m[1][3], m[2][3]);
        assert!(
            (at - nalgebra::Vector3::new(0.06, 0.0, 0.6)).norm() < 1e-12,
            "{at:?}"
        );
    }
}
