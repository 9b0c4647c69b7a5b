//! Segmentation scenes (thesis 3.1.4; issue 5 point 1): object cut-outs pasted onto annotated
//! background scenes (the simulator's bin scenes with exact labels, operator photos with a label
//! map) and unlabelled photos.
//!
//! Why this module exists: the segmentation network needs thousands of labelled scenes and a
//! person cannot annotate them in the capture window. Pasting the captured views gives scenes
//! whose labels are exact by construction — a pixel is labelled with a class exactly where that
//! class's transformed mask (alpha ≥ 0.5) is the top-most pasted layer — while the variation the
//! network must learn to ignore is put in on purpose: position, in-plane rotation, scale from a
//! new distance, mutual occlusion in depth order, colour and brightness jitter, edge blending
//! (Dwibedi et al., "Cut, Paste and Learn": a mixture of blend modes keeps the network from
//! keying on pasting artefacts) and distractor objects that are not in the class list.
//!
//! One scene:
//! 1. a random window of a background ([`BackgroundBank::random_patch`]) gives the colour, the
//!    class labels of the bin scene's objects (annotated pixels, no instance entry) and, for
//!    bin scenes, depth;
//! 2. 2–6 class instances (a uniformly drawn class, a uniformly drawn view *of the scene's split*)
//!    and 0–3 distractors ([`DistractorBank`]) each get a new distance `d_new` (just in front of
//!    the background's depth at the paste point where it has depth, uniform 0.45–1.2 m
//!    otherwise), the scale that distance implies ([`scale_for_distance`]), a centre, an
//!    in-plane angle, a colour jitter and a blend mode;
//! 3. they are pasted farthest first; each nearer one covers what lies below it. The label and
//!    instance maps take the hard geometric mask (bilinear alpha of the cut-out ≥ 0.5 at the
//!    output pixel centre mapped through [`SegInstanceRecord::to_source`]); blurring changes only
//!    how colour is composited;
//! 4. depth of a pasted pixel is the view's measured depth shifted by `d_new − d_view` (0 where
//!    the view measured nothing).
//!
//! Everything is drawn from `sample_rng(seed, SegTrain | SegVal, index)`, so a scene depends
//! only on the seed, the split and its index. No I/O: [`write_scene`] writes.

use super::background::{BackgroundBank, Patch};
use super::source::{ObjectModel, CUTOUT_MARGIN_PX};
use super::warp::{sample_rgb, Affine2};
use super::{sample_rng, Split, Stream};
use image::{GrayImage, Luma, RgbImage, Rgba, RgbaImage};
use kreisel_hal::frame::DepthImage;
use kreisel_hal::fsutil::{write_json_atomic, write_png_atomic};
use kreisel_hal::geometry::{Intrinsics, Pose};
use kreisel_hal::{HalError, Result};
use kreisel_models::classes::{ClassList, BACKGROUND_ID};
use kreisel_sim::mesh::{Instance, Scene};
use kreisel_sim::objects::{load_object, procedural_names};
use kreisel_sim::raster::render;
use kreisel_sim::sensors::Sr300Model;
use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use rand::Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Distance at which distractors are rendered / assumed, metres (the rig's working distance).
pub const DISTRACTOR_DISTANCE_M: f64 = 0.6;

/// With fewer distinct non-class simulator objects than this, part of the distractor bank is
/// made of textured polygons cut from the photos.
pub const MIN_DISTINCT_DISTRACTORS: usize = 8;

/// What the segmentation scenes look like.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegConfig {
    /// Side of the square output, pixels.
    pub size_px: u32,
    /// Class instances per scene, inclusive range.
    pub objects: (u32, u32),
    /// Distractor instances per scene, inclusive range.
    pub distractors: (u32, u32),
    /// New object distance where the background has no depth, metres (uniform).
    pub distance_m: (f64, f64),
    /// How far in front of the background's depth at the paste point an object is put, metres
    /// (uniform; backgrounds with depth).
    pub in_front_m: (f64, f64),
    /// Limits of the paste scale; a scale outside is clamped and the distance made to agree.
    pub scale: (f64, f64),
    /// Brightness gain (uniform), applied to all three channels.
    pub gain: (f32, f32),
    /// Extra per-channel gain: `1 ± channel_jitter` (uniform per channel).
    pub channel_jitter: f32,
    /// Saturation factor `1 ± saturation_jitter` (uniform; 1 keeps the colour).
    pub saturation_jitter: f32,
    /// Probability that an instance's edges are blended with a gaussian-blurred alpha.
    pub blur_probability: f64,
    /// Sigma of the blurred alpha, pixels (uniform).
    pub blur_sigma_px: (f64, f64),
    /// Fraction of the object's radius by which its centre may lie outside the image.
    pub outside_fraction: f64,
}

impl Default for SegConfig {
    fn default() -> Self {
        Self {
            size_px: 320,
            objects: (2, 6),
            distractors: (0, 3),
            distance_m: (0.45, 1.2),
            in_front_m: (0.01, 0.12),
            scale: (0.12, 3.0),
            gain: (0.7, 1.3),
            channel_jitter: 0.08,
            saturation_jitter: 0.15,
            blur_probability: 0.5,
            blur_sigma_px: (0.5, 2.0),
            outside_fraction: 0.3,
        }
    }
}

impl SegConfig {
    /// Checks the ranges (named by field on failure).
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, reason: &str| Err(HalError::invalid(field, reason.to_string()));
        if self.size_px < 8 || self.size_px > 8192 {
            return bad("seg.size_px", "must be 8–8192 pixels");
        }
        if self.objects.0 > self.objects.1 || self.distractors.0 > self.distractors.1 {
            return bad("seg.objects / seg.distractors", "min > max");
        }
        if self.objects.1 + self.distractors.1 > 255 {
            return bad(
                "seg.objects / seg.distractors",
                "at most 255 instances fit an 8-bit instance map",
            );
        }
        let range = |r: (f64, f64)| r.0.is_finite() && r.1.is_finite() && 0.0 < r.0 && r.0 <= r.1;
        if !range(self.distance_m) || !range(self.scale) || !range(self.blur_sigma_px) {
            return bad(
                "seg.distance_m / seg.scale / seg.blur_sigma_px",
                "need 0 < min <= max",
            );
        }
        if !(self.in_front_m.0 >= 0.0 && self.in_front_m.0 <= self.in_front_m.1) {
            return bad("seg.in_front_m", "need 0 <= min <= max");
        }
        if !(self.gain.0 > 0.0 && self.gain.0 <= self.gain.1) {
            return bad("seg.gain", "need 0 < min <= max");
        }
        if !(0.0..1.0).contains(&self.channel_jitter)
            || !(0.0..1.0).contains(&self.saturation_jitter)
        {
            return bad(
                "seg.channel_jitter / seg.saturation_jitter",
                "must be in [0, 1)",
            );
        }
        if !(0.0..=1.0).contains(&self.blur_probability)
            || !(0.0..=1.0).contains(&self.outside_fraction)
        {
            return bad(
                "seg.blur_probability / seg.outside_fraction",
                "must be in [0, 1]",
            );
        }
        Ok(())
    }
}

/// Everything a scene is made from (built once per dataset).
#[derive(Debug, Clone, Copy)]
pub struct SegContext<'a> {
    /// The dataset's seed (scene `i` of a split draws from `sample_rng(seed, SegTrain | SegVal, i)`).
    pub seed: u64,
    /// What the scenes look like.
    pub config: &'a SegConfig,
    /// The class list (label values).
    pub classes: &'a ClassList,
    /// One object model per class, with its views and their splits.
    pub models: &'a [ObjectModel],
    /// The backgrounds scenes are laid on.
    pub backgrounds: &'a BackgroundBank,
    /// The distractor cut-outs.
    pub distractors: &'a DistractorBank,
}

/// How a distractor cut-out was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum DistractorSource {
    /// A simulator object that is not a class, rendered at a random rotation.
    Rendered {
        /// The simulator object's name.
        object: String,
    },
    /// A textured polygon cut from a background photo (a flat card facing the camera).
    Polygon {
        /// The photo's background name.
        background: String,
    },
}

/// One distractor cut-out, in the form of a captured view: SR300 camera, alpha 255 on the mask.
#[derive(Debug, Clone)]
pub struct Distractor {
    /// Unique within the bank (`NN_object` or `NN_polygon`).
    pub name: String,
    /// How it was made.
    pub source: DistractorSource,
    /// Colour, alpha 255 on the mask and 0 elsewhere.
    pub rgba: RgbaImage,
    /// Depth in metres per cut-out pixel (0: none).
    pub depth_m: Vec<f32>,
    /// Distance of the object from the camera it was "seen" with, metres.
    pub distance_m: f64,
    /// That camera (the SR300 colour intrinsics).
    pub intrinsics: Intrinsics,
}

/// The distractor cut-outs of one dataset.
#[derive(Debug, Clone, Default)]
pub struct DistractorBank {
    /// The cut-outs, in build order (records name them by index).
    pub items: Vec<Distractor>,
}

impl DistractorBank {
    /// `count` distractors: renders of the procedural simulator objects whose names are not in
    /// `classes` (each at a random rotation, [`DISTRACTOR_DISTANCE_M`] in front of the SR300),
    /// and, when fewer than [`MIN_DISTINCT_DISTRACTORS`] such objects exist, textured polygons
    /// cut from the photos of `backgrounds` (from the bin scenes' colour when there are no
    /// photos) for the missing share: item `i` is a render when `i mod 8` is below the number of
    /// non-class objects. Item `i` draws from `sample_rng(seed, Distractors, i)`.
    pub fn build(
        classes: &ClassList,
        backgrounds: &BackgroundBank,
        seed: u64,
        count: usize,
    ) -> Result<Self> {
        let objects = procedural_names()
            .iter()
            .filter(|n| classes.id_of(n).is_none())
            .map(|n| load_object(n))
            .collect::<Result<Vec<_>>>()?;
        let photos: Vec<usize> = {
            let p: Vec<usize> = (0..backgrounds.items.len())
                .filter(|&i| backgrounds.items[i].labels.is_none())
                .collect();
            if p.is_empty() {
                (0..backgrounds.items.len()).collect()
            } else {
                p
            }
        };
        let intrinsics = Sr300Model::default().intrinsics;
        let items: Vec<Option<Distractor>> = (0..count)
            .into_par_iter()
            .map(|i| {
                let mut rng = sample_rng(seed, Stream::Distractors, i as u64);
                let rendered = !objects.is_empty() && i % MIN_DISTINCT_DISTRACTORS < objects.len();
                if rendered {
                    let obj = &objects[rng.random_range(0..objects.len())];
                    render_distractor(obj, &intrinsics, i, &mut rng)
                } else if photos.is_empty() {
                    None
                } else {
                    let bg = &backgrounds.items[photos[rng.random_range(0..photos.len())]];
                    Some(polygon_distractor(
                        &bg.rgb,
                        &bg.name(),
                        &intrinsics,
                        i,
                        &mut rng,
                    ))
                }
            })
            .collect();
        Ok(Self {
            items: items.into_iter().flatten().collect(),
        })
    }

    /// Number of distractor cut-outs.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether the bank has no cut-outs (scenes then get no distractors).
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

/// A uniformly random rotation (normalised 4-D gaussian).
fn random_rotation(rng: &mut impl Rng) -> UnitQuaternion<f64> {
    loop {
        let q = Quaternion::new(
            rng.sample::<f64, _>(StandardNormal),
            rng.sample::<f64, _>(StandardNormal),
            rng.sample::<f64, _>(StandardNormal),
            rng.sample::<f64, _>(StandardNormal),
        );
        if q.norm() > 1e-6 {
            return UnitQuaternion::from_quaternion(q);
        }
    }
}

fn render_distractor(
    obj: &kreisel_sim::objects::SimObject,
    intrinsics: &Intrinsics,
    i: usize,
    rng: &mut impl Rng,
) -> Option<Distractor> {
    let world_from_object = Pose::from_parts(
        Translation3::new(0.0, 0.0, DISTRACTOR_DISTANCE_M),
        random_rotation(rng),
    );
    let scene = Scene {
        instances: vec![Instance {
            mesh: obj.mesh.clone(),
            world_from_object,
            instance_id: 1,
            label: 1,
        }],
        light_position_world: [
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.4..-0.1),
            rng.random_range(-0.2..0.2),
        ],
        light_intensity: rng.random_range(0.5..0.9),
        ambient: 0.25,
        background: [0, 0, 0],
    };
    // The world is the camera frame.
    let out = render(&scene, &Pose::identity(), intrinsics);
    let mask = out.instance_mask(1);
    let [bx, by, bw, bh] = crate::model::mask_box(&mask);
    if bw == 0 || bh == 0 {
        return None;
    }
    let x0 = bx.saturating_sub(CUTOUT_MARGIN_PX);
    let y0 = by.saturating_sub(CUTOUT_MARGIN_PX);
    let x1 = (bx + bw + CUTOUT_MARGIN_PX).min(out.width);
    let y1 = (by + bh + CUTOUT_MARGIN_PX).min(out.height);
    let rgba = RgbaImage::from_fn(x1 - x0, y1 - y0, |x, y| {
        let c = out.colour.get_pixel(x + x0, y + y0);
        let a = mask.get_pixel(x + x0, y + y0)[0];
        Rgba([c[0], c[1], c[2], a])
    });
    let mut depth_m = Vec::with_capacity(((x1 - x0) * (y1 - y0)) as usize);
    for y in y0..y1 {
        for x in x0..x1 {
            let k = (y * out.width + x) as usize;
            depth_m.push(if out.instance[k] == 1 {
                out.depth_m[k]
            } else {
                0.0
            });
        }
    }
    Some(Distractor {
        name: format!("{i:02}_{}", obj.name),
        source: DistractorSource::Rendered {
            object: obj.name.clone(),
        },
        rgba,
        depth_m,
        distance_m: DISTRACTOR_DISTANCE_M,
        intrinsics: *intrinsics,
    })
}

/// A star-shaped polygon of 5–9 vertices, up to 50–160 px across in the SR300 image, textured with a
/// window of `photo`; a flat card at [`DISTRACTOR_DISTANCE_M`].
fn polygon_distractor(
    photo: &RgbImage,
    photo_name: &str,
    intrinsics: &Intrinsics,
    i: usize,
    rng: &mut impl Rng,
) -> Distractor {
    let radius = rng.random_range(25.0..80.0f64);
    let n = rng.random_range(5..=9usize);
    // Evenly spread directions with jitter (no slivers), at a random start.
    let step = std::f64::consts::TAU / n as f64;
    let start = rng.random_range(0.0..std::f64::consts::TAU);
    let angles: Vec<f64> = (0..n)
        .map(|k| start + step * (k as f64 + rng.random_range(-0.35..0.35)))
        .collect();
    let side = (2.0 * radius).ceil() as u32 + 2 * CUTOUT_MARGIN_PX;
    let c = side as f64 / 2.0;
    let vertices: Vec<(f64, f64)> = angles
        .iter()
        .map(|a| {
            let r = radius * rng.random_range(0.55..1.0);
            (c + r * a.cos(), c + r * a.sin())
        })
        .collect();
    let zoom = rng.random_range(0.5..1.5f64);
    let (pw, ph) = (photo.width() as f64, photo.height() as f64);
    let ox = rng.random_range(0.0..=(pw - side as f64 * zoom).max(0.0));
    let oy = rng.random_range(0.0..=(ph - side as f64 * zoom).max(0.0));
    let rgba = RgbaImage::from_fn(side, side, |x, y| {
        let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
        if !inside_polygon(&vertices, px, py) {
            return Rgba([0, 0, 0, 0]);
        }
        let col = sample_rgb(photo, ox + px * zoom, oy + py * zoom);
        Rgba([
            col[0].round() as u8,
            col[1].round() as u8,
            col[2].round() as u8,
            255,
        ])
    });
    let depth_m = rgba
        .pixels()
        .map(|p| {
            if p[3] != 0 {
                DISTRACTOR_DISTANCE_M as f32
            } else {
                0.0
            }
        })
        .collect();
    Distractor {
        name: format!("{i:02}_polygon"),
        source: DistractorSource::Polygon {
            background: photo_name.to_string(),
        },
        rgba,
        depth_m,
        distance_m: DISTRACTOR_DISTANCE_M,
        intrinsics: *intrinsics,
    }
}

/// Even-odd point-in-polygon test.
fn inside_polygon(v: &[(f64, f64)], x: f64, y: f64) -> bool {
    let mut inside = false;
    let mut j = v.len() - 1;
    for i in 0..v.len() {
        let (xi, yi) = v[i];
        let (xj, yj) = v[j];
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// How an instance's edges are composited.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Blend {
    /// Hard mask: the pasted colour replaces the pixel exactly where the label is.
    None,
    /// The hard mask blurred with a gaussian of `sigma_px`, used as alpha for the colour only.
    Gaussian {
        /// Standard deviation of the blur, output pixels.
        sigma_px: f64,
    },
}

/// One scene's ground truth and provenance (`scenes/NNNNNN.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegSceneRecord {
    /// Scene number within its split (the file name).
    pub index: u32,
    /// The split whose views it pastes.
    pub split: Split,
    /// Side of the square scene, pixels.
    pub size_px: u32,
    /// [`super::background::Background::name`].
    pub background: String,
    /// Index into the dataset's background bank.
    pub background_index: u32,
    /// Whether the background carries class labels (a bin scene).
    pub background_annotated: bool,
    /// The background window: output px → background px ([`Patch::to_background`]).
    pub background_to_source: [[f64; 3]; 2],
    /// Background pixels per output pixel.
    pub background_zoom: f64,
    /// Whether the window is mirrored left–right.
    pub background_flipped: bool,
    /// Focal length of the output image, pixels, where the background's camera is known.
    pub focal_px: Option<f64>,
    /// Metres per unit of `depth/NNNNNN.png`; `None`: the scene has no depth.
    pub depth_scale_m: Option<f64>,
    /// Pasted instances in paste order (farthest first); `instances.png` value `k` is entry
    /// `k − 1`.
    pub instances: Vec<SegInstanceRecord>,
    /// `(class id, pixels)` of every label value present in `labels.png`, ascending.
    pub class_pixels: Vec<(u8, u32)>,
}

/// One pasted instance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegInstanceRecord {
    /// Its value in `instances.png`.
    pub instance: u8,
    /// Its value in `labels.png` (0 for distractors).
    pub class_id: u8,
    /// Class name, or the distractor's bank name.
    pub object: String,
    /// Not a class: label 0, `class_id` 0.
    pub distractor: bool,
    /// Index into the distractor bank (distractors).
    pub distractor_index: Option<u32>,
    /// The captured view (`seq_SS_stop_MMM`) of a class instance.
    pub view: Option<String>,
    /// Index into the model's views.
    pub view_index: Option<u32>,
    /// The distance it was pasted at, metres (`d_new`).
    pub distance_m: f64,
    /// Its distance in the source view, metres (`d_view`).
    pub source_distance_m: f64,
    /// Output pixels per cut-out pixel.
    pub scale: f64,
    /// In-plane rotation about the cut-out's centre (clockwise on screen), degrees.
    pub in_plane_deg: f64,
    /// Where the cut-out's centre landed, output pixels.
    pub centre_px: [f64; 2],
    /// Size of the cut-out, pixels.
    pub source_size_px: [u32; 2],
    /// Output px → cut-out px (rows of an [`Affine2`]): the label is where the cut-out's
    /// bilinear alpha at `to_source(x + 0.5, y + 0.5)` is ≥ 0.5 and no nearer instance is.
    pub to_source: [[f64; 3]; 2],
    /// Colour gain per channel (brightness × channel jitter), applied after the saturation.
    pub gain: [f32; 3],
    /// Saturation factor about the luma (1: unchanged).
    pub saturation: f32,
    /// How its colour was composited.
    pub blend: Blend,
    /// Pixels of its mask inside the image.
    pub pasted_px: u32,
    /// Of those, the ones not covered by a nearer instance.
    pub visible_px: u32,
    /// Box of the visible pixels `[x, y, width, height]` (all 0 when none).
    pub box_px: [u32; 4],
}

/// A generated scene.
#[derive(Debug, Clone)]
pub struct SegScene {
    /// The scene, 8-bit RGB.
    pub rgb: RgbImage,
    /// Class id per pixel (0: background, distractors, clutter).
    pub labels: GrayImage,
    /// Instance per pixel (0: none; `k`: `record.instances[k − 1]`).
    pub instances: GrayImage,
    /// 16-bit depth, × `depth_scale_m` = metres (0: none); bin-scene backgrounds only.
    pub depth: Option<DepthImage>,
    /// Metres per depth unit (the SR300's).
    pub depth_scale_m: f64,
    /// The ground truth and provenance.
    pub record: SegSceneRecord,
}

/// The colour jitter: saturation about the luma (Rec. 601), then a gain per channel, clamped
/// to 0–255.
#[inline]
pub fn jitter_colour(c: [f32; 3], gain: [f32; 3], saturation: f32) -> [f32; 3] {
    let l = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
    let mut out = [0.0; 3];
    for k in 0..3 {
        out[k] = ((l + saturation * (c[k] - l)) * gain[k]).clamp(0.0, 255.0);
    }
    out
}

/// The paste scale of a cut-out seen at `view_distance_m` with focal `view_focal_px`, put at
/// `distance_m` in an output of focal `output_focal_px`: `(f_out / f_view) · (d_view / d_new)`.
pub fn scale_for_distance(
    output_focal_px: f64,
    view_focal_px: f64,
    view_distance_m: f64,
    distance_m: f64,
) -> f64 {
    (output_focal_px / view_focal_px) * (view_distance_m / distance_m)
}

/// The output image's focal length for a source camera of `view_intrinsics`: the background's
/// focal over the patch's zoom where the background's camera is known (bin scenes); for photos
/// (camera unknown) the photo is taken to have the source camera's horizontal field of view,
/// i.e. a focal of `fx · photo_width / camera_width`, again over the zoom.
pub fn output_focal_px(
    backgrounds: &BackgroundBank,
    patch: &Patch,
    view_intrinsics: &Intrinsics,
) -> f64 {
    let bg = &backgrounds.items[patch.index];
    match bg.focal_px {
        Some(f) => f / patch.zoom,
        None => {
            view_intrinsics.fx * bg.rgb.width() as f64
                / view_intrinsics.width.max(1) as f64
                / patch.zoom
        }
    }
}

/// A cut-out to paste: a class view or a distractor.
struct Cutout<'a> {
    rgba: &'a RgbaImage,
    depth_m: Option<&'a [f32]>,
    intrinsics: &'a Intrinsics,
    distance_m: f64,
}

/// One instance before pasting.
struct Placement<'a> {
    cutout: Cutout<'a>,
    record: SegInstanceRecord,
    to_source: Affine2,
}

/// Generates scene `index` of `split` (see the module docs). Deterministic, no I/O.
///
/// Classes without views in `split` are skipped; with no usable class (or an empty distractor
/// bank) the scene simply has no such instances. `backgrounds` must not be empty
/// ([`BackgroundBank::build`] never makes an empty bank). A config that fails
/// [`SegConfig::validate`] does not panic here, but empty ranges collapse to their lower end.
pub fn generate_scene(ctx: &SegContext, split: Split, index: u32) -> SegScene {
    let cfg = ctx.config;
    let size = cfg.size_px.max(1);
    let stream = match split {
        Split::Train => Stream::SegTrain,
        Split::Val => Stream::SegVal,
    };
    let mut rng = sample_rng(ctx.seed, stream, index as u64);
    let bank = ctx.backgrounds;
    let patch = bank.random_patch(&mut rng, size, size);
    let bg = &bank.items[patch.index];
    let mut rgb = bank.patch_rgb(&patch, size, size);
    let (mut labels, mut depth_m) = bank.patch_labels_depth(&patch, size, size);
    let mut instances = GrayImage::new(size, size);
    // The patch's median depth, for paste points on a depth hole (computed when first needed).
    let mut median_depth: Option<Option<f32>> = None;

    // Classes that have views in this split (others are skipped in it).
    let usable: Vec<(&ObjectModel, Vec<usize>)> = ctx
        .models
        .iter()
        .filter_map(|m| {
            let v: Vec<usize> = m.views_of(split).map(|(i, _)| i).collect();
            (!v.is_empty()).then_some((m, v))
        })
        .collect();
    let n_objects = rng.random_range(cfg.objects.0..=cfg.objects.1.max(cfg.objects.0));
    let n_distractors =
        rng.random_range(cfg.distractors.0..=cfg.distractors.1.max(cfg.distractors.0));
    let mut placements: Vec<Placement> = Vec::new();
    if !usable.is_empty() {
        for _ in 0..n_objects {
            let (model, views) = &usable[rng.random_range(0..usable.len())];
            let vi = views[rng.random_range(0..views.len())];
            let view = &model.views[vi];
            let cutout = Cutout {
                rgba: &view.rgba,
                depth_m: view.depth_m.as_deref(),
                intrinsics: &model.intrinsics,
                distance_m: view.distance_m(),
            };
            let record = blank_record(model.class_id, &model.name, false);
            let record = SegInstanceRecord {
                view: Some(view.name.clone()),
                view_index: Some(vi as u32),
                ..record
            };
            placements.push(place(
                ctx,
                &patch,
                depth_m.as_deref(),
                &mut median_depth,
                cutout,
                record,
                &mut rng,
            ));
        }
    }
    if !ctx.distractors.is_empty() {
        for _ in 0..n_distractors {
            let di = rng.random_range(0..ctx.distractors.len());
            let d = &ctx.distractors.items[di];
            let cutout = Cutout {
                rgba: &d.rgba,
                depth_m: Some(&d.depth_m),
                intrinsics: &d.intrinsics,
                distance_m: d.distance_m,
            };
            let record = SegInstanceRecord {
                distractor_index: Some(di as u32),
                ..blank_record(BACKGROUND_ID, &d.name, true)
            };
            placements.push(place(
                ctx,
                &patch,
                depth_m.as_deref(),
                &mut median_depth,
                cutout,
                record,
                &mut rng,
            ));
        }
    }
    placements.truncate(255);
    // Farthest first; the sort is stable, so equal distances keep their draw order.
    placements.sort_by(|a, b| b.record.distance_m.total_cmp(&a.record.distance_m));

    let mut scratch = Scratch::default();
    let mut records = Vec::with_capacity(placements.len());
    for p in placements {
        let id = records.len() as u8 + 1;
        let mut layers = Layers {
            rgb: &mut rgb,
            labels: &mut labels,
            instances: &mut instances,
            depth_m: depth_m.as_deref_mut(),
        };
        if let Some(rec) = paste(&p, id, size, &mut layers, &mut scratch) {
            records.push(rec);
        }
    }

    // Visible pixels and boxes of the instances; pixels per class.
    let mut boxes = vec![(u32::MAX, u32::MAX, 0u32, 0u32, 0u32); records.len()];
    let mut class_counts = [0u32; 256];
    for (x, y, p) in instances.enumerate_pixels() {
        let k = p[0] as usize;
        if k > 0 {
            let b = &mut boxes[k - 1];
            b.0 = b.0.min(x);
            b.1 = b.1.min(y);
            b.2 = b.2.max(x);
            b.3 = b.3.max(y);
            b.4 += 1;
        }
    }
    for p in labels.pixels() {
        class_counts[p[0] as usize] += 1;
    }
    for (rec, b) in records.iter_mut().zip(&boxes) {
        rec.visible_px = b.4;
        rec.box_px = if b.4 == 0 {
            [0; 4]
        } else {
            [b.0, b.1, b.2 - b.0 + 1, b.3 - b.1 + 1]
        };
    }
    let depth_scale_m = Sr300Model::default().depth_scale_m;
    let depth = depth_m.map(|d| {
        DepthImage::from_fn(size, size, |x, y| {
            let v = d[(y * size + x) as usize] as f64 / depth_scale_m;
            Luma([(v.clamp(0.0, u16::MAX as f64) + 0.5).min(u16::MAX as f64) as u16])
        })
    });
    let record = SegSceneRecord {
        index,
        split,
        size_px: size,
        background: bg.name(),
        background_index: patch.index as u32,
        background_annotated: bg.labels.is_some(),
        background_to_source: patch.to_background.m,
        background_zoom: patch.zoom,
        background_flipped: patch.flipped,
        focal_px: bg.focal_px.map(|f| f / patch.zoom),
        depth_scale_m: depth.as_ref().map(|_| depth_scale_m),
        instances: records,
        class_pixels: (0..256)
            .filter(|&c| class_counts[c] > 0)
            .map(|c| (c as u8, class_counts[c]))
            .collect(),
    };
    SegScene {
        rgb,
        labels,
        instances,
        depth,
        depth_scale_m,
        record,
    }
}

/// Rounds a colour value to 8 bits (clamped; `+ 0.5` and truncation: no libm call).
#[inline]
fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 255.0) + 0.5) as u8
}

/// `v.floor()` without the libm call (exact for |v| < 2⁵³).
#[inline]
fn floor_f64(v: f64) -> f64 {
    let t = v as i64 as f64;
    if t > v {
        t - 1.0
    } else {
        t
    }
}

/// [`super::warp::sample_rgba`]'s alpha and, where it is at least 0.5, its colour: the same
/// taps and weights as [`super::warp::bilinear_taps`] and the same arithmetic in the same order
/// (so the same bits), reading the buffer directly.
#[inline(always)]
fn sample_masked(img: &RgbaImage, x: f64, y: f64) -> Option<[f32; 3]> {
    let (fx, fy) = (x - 0.5, y - 0.5);
    let (x0, y0) = (floor_f64(fx), floor_f64(fy));
    let (tx, ty) = ((fx - x0) as f32, (fy - y0) as f32);
    let (w, h) = (img.width() as f64, img.height() as f64);
    let raw = img.as_raw();
    let stride = img.width() as usize;
    let weights = [
        (1.0 - tx) * (1.0 - ty),
        tx * (1.0 - ty),
        (1.0 - tx) * ty,
        tx * ty,
    ];
    let mut idx = [usize::MAX; 4];
    for (k, (dx, dy)) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)]
        .into_iter()
        .enumerate()
    {
        let (px, py) = (x0 + dx, y0 + dy);
        if px >= 0.0 && py >= 0.0 && px < w && py < h && weights[k] != 0.0 {
            idx[k] = 4 * (py as usize * stride + px as usize);
        }
    }
    // Integer test first: no tap on the mask, no alpha (most rejected pixels).
    let on_mask = |k: usize| idx[k] != usize::MAX && raw[idx[k] + 3] != 0;
    if !(on_mask(0) || on_mask(1) || on_mask(2) || on_mask(3)) {
        return None;
    }
    let mut alpha = 0.0f32;
    for k in 0..4 {
        if idx[k] != usize::MAX {
            alpha += weights[k] * raw[idx[k] + 3] as f32 / 255.0;
        }
    }
    if alpha < 0.5 {
        return None;
    }
    let mut acc = [0.0f32; 3];
    for k in 0..4 {
        if idx[k] != usize::MAX {
            let p = &raw[idx[k]..idx[k] + 4];
            let a = weights[k] * p[3] as f32 / 255.0;
            acc[0] += a * p[0] as f32;
            acc[1] += a * p[1] as f32;
            acc[2] += a * p[2] as f32;
        }
    }
    Some([acc[0] / alpha, acc[1] / alpha, acc[2] / alpha])
}

fn blank_record(class_id: u8, object: &str, distractor: bool) -> SegInstanceRecord {
    SegInstanceRecord {
        instance: 0,
        class_id,
        object: object.to_string(),
        distractor,
        distractor_index: None,
        view: None,
        view_index: None,
        distance_m: 0.0,
        source_distance_m: 0.0,
        scale: 1.0,
        in_plane_deg: 0.0,
        centre_px: [0.0; 2],
        source_size_px: [0; 2],
        to_source: Affine2::IDENTITY.m,
        gain: [1.0; 3],
        saturation: 1.0,
        blend: Blend::None,
        pasted_px: 0,
        visible_px: 0,
        box_px: [0; 4],
    }
}

/// Median of the positive values (`None` if there are none).
fn median_positive(d: &[f32]) -> Option<f32> {
    let mut v: Vec<f32> = d.iter().copied().filter(|&x| x > 0.0).collect();
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    Some(*m)
}

/// Uniform in `[lo, hi]`; `lo` when the range is empty or not finite (a config that did not
/// pass [`SegConfig::validate`] must not panic here).
fn uniform(rng: &mut impl Rng, (lo, hi): (f64, f64)) -> f64 {
    if lo < hi && lo.is_finite() && hi.is_finite() {
        rng.random_range(lo..=hi)
    } else {
        lo
    }
}

/// Draws an instance's distance, scale, position, rotation, jitter and blend.
fn place<'a>(
    ctx: &SegContext,
    patch: &Patch,
    depth_m: Option<&[f32]>,
    median_depth: &mut Option<Option<f32>>,
    cutout: Cutout<'a>,
    mut record: SegInstanceRecord,
    rng: &mut impl Rng,
) -> Placement<'a> {
    let cfg = ctx.config;
    let size = cfg.size_px.max(1);
    let (w, h) = (cutout.rgba.width() as f64, cutout.rgba.height() as f64);
    // Where it goes (in [0, 1]²); the background depth is read there.
    let u: (f64, f64) = (rng.random(), rng.random());
    let distance = match depth_m {
        Some(d) => {
            let px = ((u.0 * size as f64) as u32).min(size - 1);
            let py = ((u.1 * size as f64) as u32).min(size - 1);
            let here = d[(py * size + px) as usize];
            let behind = if here > 0.0 {
                Some(here)
            } else {
                *median_depth.get_or_insert_with(|| median_positive(d))
            };
            match behind {
                Some(b) => (b as f64 - uniform(rng, cfg.in_front_m)).max(0.05),
                None => uniform(rng, cfg.distance_m),
            }
        }
        None => uniform(rng, cfg.distance_m),
    };
    let f_out = output_focal_px(ctx.backgrounds, patch, cutout.intrinsics);
    let raw = scale_for_distance(f_out, cutout.intrinsics.fx, cutout.distance_m, distance);
    let scale = raw.min(cfg.scale.1).max(cfg.scale.0);
    // A clamped scale moves the object to the distance that gives it.
    let distance = if scale != raw {
        scale_for_distance(f_out, cutout.intrinsics.fx, cutout.distance_m, 1.0) / scale
    } else {
        distance
    };
    let radius = 0.5 * w.max(h) * scale;
    let out = cfg.outside_fraction * radius;
    let centre = [
        u.0 * (size as f64 + 2.0 * out) - out,
        u.1 * (size as f64 + 2.0 * out) - out,
    ];
    let angle = rng.random_range(0.0..std::f64::consts::TAU);
    let brightness = uniform(rng, (cfg.gain.0 as f64, cfg.gain.1 as f64)) as f32;
    let cj = cfg.channel_jitter.abs() as f64;
    let mut gain = [0.0f32; 3];
    for g in &mut gain {
        *g = brightness * (1.0 + uniform(rng, (-cj, cj)) as f32);
    }
    let sj = cfg.saturation_jitter.abs() as f64;
    let saturation = 1.0 + uniform(rng, (-sj, sj)) as f32;
    let blend = if rng.random::<f64>() < cfg.blur_probability {
        Blend::Gaussian {
            sigma_px: uniform(rng, cfg.blur_sigma_px),
        }
    } else {
        Blend::None
    };
    // Output = centre + scale · R(angle) · (source − source centre).
    let from_source = Affine2::translation(centre[0], centre[1])
        .then_after(&Affine2::rotation_about(angle, 0.0, 0.0))
        .then_after(&Affine2::scale(scale))
        .then_after(&Affine2::translation(-w / 2.0, -h / 2.0));
    let to_source = from_source.inverse().unwrap_or(Affine2::IDENTITY);
    record.distance_m = distance;
    record.source_distance_m = cutout.distance_m;
    record.scale = scale;
    record.in_plane_deg = angle.to_degrees();
    record.centre_px = centre;
    record.source_size_px = [cutout.rgba.width(), cutout.rgba.height()];
    record.to_source = to_source.m;
    record.gain = gain;
    record.saturation = saturation;
    record.blend = blend;
    Placement {
        cutout,
        record,
        to_source,
    }
}

/// The output layers a paste writes.
struct Layers<'a> {
    rgb: &'a mut RgbImage,
    labels: &'a mut GrayImage,
    instances: &'a mut GrayImage,
    depth_m: Option<&'a mut [f32]>,
}

/// Per-instance buffers over its destination box, reused between instances.
#[derive(Default)]
struct Scratch {
    mask: Vec<u8>,
    colour: Vec<[f32; 3]>,
    alpha: Vec<f32>,
    premul: [Vec<f32>; 3],
    tmp: Vec<f32>,
    /// Depth of the mask's pixels.
    depth: Vec<f32>,
}

/// The columns `[lo, hi)` within `[x0, x1)` of the row with pixel centres at `yc` whose centres
/// map into the cut-out `[0, cw] × [0, ch]` widened by a pixel (outside it the bilinear alpha is
/// 0); one more pixel on each side for rounding.
fn row_span(t: &Affine2, yc: f64, x0: i64, x1: i64, cw: f64, ch: f64) -> (i64, i64) {
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    for (r, limit) in [(0, cw), (1, ch)] {
        let a = t.m[r][0];
        let c = t.m[r][1] * yc + t.m[r][2];
        if a.abs() < 1e-12 {
            if c < -1.0 || c > limit + 1.0 {
                return (x0, x0);
            }
            continue;
        }
        let (u, v) = ((-1.0 - c) / a, (limit + 1.0 - c) / a);
        lo = lo.max(u.min(v));
        hi = hi.min(u.max(v));
    }
    if lo.is_nan() || hi.is_nan() || lo > hi {
        return (x0, x0);
    }
    let first = ((lo - 0.5).ceil() as i64 - 1).max(x0);
    let last = ((hi - 0.5).floor() as i64 + 2).min(x1);
    (first, last.max(first))
}

/// Pastes one instance as `id`; `None` when none of its mask falls inside the image.
fn paste(
    p: &Placement,
    id: u8,
    size: u32,
    out: &mut Layers,
    s: &mut Scratch,
) -> Option<SegInstanceRecord> {
    let rec = &p.record;
    let (cw, ch) = (p.cutout.rgba.width() as f64, p.cutout.rgba.height() as f64);
    let from_source = p.to_source.inverse()?;
    let (bx0, by0, bx1, by1) = from_source.bounds_of(0.0, 0.0, cw, ch);
    let (kernel, radius) = match rec.blend {
        Blend::None => (None, 0i64),
        Blend::Gaussian { sigma_px } => {
            let (k, r) = gaussian_kernel(sigma_px);
            (Some(k), r)
        }
    };
    // The box (padded by the blur radius) clipped to the image widened by the radius, so the
    // blur near the border sees the mask beyond it.
    let lo = -radius;
    let hi = size as i64 + radius;
    let x0 = ((bx0.floor() as i64) - radius - 1).max(lo);
    let y0 = ((by0.floor() as i64) - radius - 1).max(lo);
    let x1 = ((bx1.ceil() as i64) + radius + 1).min(hi);
    let y1 = ((by1.ceil() as i64) + radius + 1).min(hi);
    if x1 <= x0 || y1 <= y0 {
        return None;
    }
    let (w, h) = ((x1 - x0) as usize, (y1 - y0) as usize);
    let t = &p.to_source;
    let shift = (rec.distance_m - p.cutout.distance_m) as f32;
    let class = rec.class_id;
    let sz = size as usize;
    let inside = |x: i64, y: i64| x >= 0 && y >= 0 && x < size as i64 && y < size as i64;
    let depth_of = |sx: f64, sy: f64| {
        source_depth(&p.cutout, sx, sy)
            .map(|v| (v + shift).max(0.0))
            .unwrap_or(0.0)
    };
    let mut pasted = 0u32;
    let Some(kernel) = kernel else {
        // Hard paste: one pass over the rows' spans, writing where the mask is.
        let rgb: &mut [u8] = out.rgb.as_mut();
        let labels: &mut [u8] = out.labels.as_mut();
        let instances: &mut [u8] = out.instances.as_mut();
        let mut depth = out.depth_m.as_deref_mut();
        for y in y0.max(0)..y1.min(size as i64) {
            let (lo, hi) = row_span(t, y as f64 + 0.5, x0.max(0), x1.min(size as i64), cw, ch);
            for x in lo..hi {
                let (sx, sy) = t.apply(x as f64 + 0.5, y as f64 + 0.5);
                let Some(c) = sample_masked(p.cutout.rgba, sx, sy) else {
                    continue;
                };
                let c = jitter_colour(c, rec.gain, rec.saturation);
                let k = y as usize * sz + x as usize;
                rgb[3 * k] = to_u8(c[0]);
                rgb[3 * k + 1] = to_u8(c[1]);
                rgb[3 * k + 2] = to_u8(c[2]);
                labels[k] = class;
                instances[k] = id;
                if let Some(d) = depth.as_deref_mut() {
                    d[k] = depth_of(sx, sy);
                }
                pasted += 1;
            }
        }
        return (pasted > 0).then(|| {
            let mut rec = rec.clone();
            rec.instance = id;
            rec.pasted_px = pasted;
            rec
        });
    };
    // Blurred edges: the hard mask and its colour over the (padded) box first.
    let n = w * h;
    s.mask.clear();
    s.mask.resize(n, 0);
    s.colour.clear();
    s.colour.resize(n, [0.0; 3]);
    s.depth.clear();
    s.depth.resize(n, 0.0);
    let with_depth = out.depth_m.is_some();
    for j in 0..h {
        let y = y0 + j as i64;
        let (lo, hi) = row_span(t, y as f64 + 0.5, x0, x1, cw, ch);
        for x in lo..hi {
            let (sx, sy) = t.apply(x as f64 + 0.5, y as f64 + 0.5);
            if let Some(c) = sample_masked(p.cutout.rgba, sx, sy) {
                let k = j * w + (x - x0) as usize;
                s.mask[k] = 1;
                s.colour[k] = jitter_colour(c, rec.gain, rec.saturation);
                if inside(x, y) {
                    pasted += 1;
                    if with_depth {
                        s.depth[k] = depth_of(sx, sy);
                    }
                }
            }
        }
    }
    if pasted == 0 {
        return None;
    }
    s.alpha.clear();
    s.alpha.extend(s.mask.iter().map(|&m| m as f32));
    for c in 0..3 {
        let premul = &mut s.premul[c];
        premul.clear();
        premul.extend(
            s.mask
                .iter()
                .zip(&s.colour)
                .map(|(&m, col)| m as f32 * col[c]),
        );
    }
    blur(&mut s.alpha, w, h, &kernel, &mut s.tmp);
    for c in 0..3 {
        blur(&mut s.premul[c], w, h, &kernel, &mut s.tmp);
    }
    let rgb: &mut [u8] = out.rgb.as_mut();
    let labels: &mut [u8] = out.labels.as_mut();
    let instances: &mut [u8] = out.instances.as_mut();
    let mut depth = out.depth_m.as_deref_mut();
    // Only the part inside the image.
    for y in y0.max(0)..y1.min(size as i64) {
        let j = (y - y0) as usize;
        for x in x0.max(0)..x1.min(size as i64) {
            let kb = j * w + (x - x0) as usize;
            let a = s.alpha[kb].min(1.0);
            let m = s.mask[kb] != 0;
            let k = y as usize * sz + x as usize;
            if a > 1e-4 {
                // Inside the mask the object's own colour; outside, the blurred colour of the
                // mask's edge (never the rig background the cut-out came with).
                let src = if m {
                    s.colour[kb]
                } else {
                    let a = s.alpha[kb];
                    [
                        s.premul[0][kb] / a,
                        s.premul[1][kb] / a,
                        s.premul[2][kb] / a,
                    ]
                };
                for q in 0..3 {
                    let bg = rgb[3 * k + q] as f32;
                    rgb[3 * k + q] = to_u8(a * src[q] + (1.0 - a) * bg);
                }
            }
            if m {
                labels[k] = class;
                instances[k] = id;
                if let Some(d) = depth.as_deref_mut() {
                    d[k] = s.depth[kb];
                }
            }
        }
    }
    let mut rec = rec.clone();
    rec.instance = id;
    rec.pasted_px = pasted;
    Some(rec)
}

/// The cut-out's measured depth at the pixel containing `(x, y)` (`None`: none there).
fn source_depth(c: &Cutout, x: f64, y: f64) -> Option<f32> {
    let d = c.depth_m?;
    let (px, py) = super::warp::nearest(x, y, c.rgba.width(), c.rgba.height())?;
    let v = *d.get((py * c.rgba.width() + px) as usize)?;
    (v > 0.0).then_some(v)
}

/// Normalised gaussian taps for `sigma_px` and their radius (`ceil(3σ)`).
fn gaussian_kernel(sigma_px: f64) -> (Vec<f32>, i64) {
    let sigma = sigma_px.max(0.1);
    let r = (3.0 * sigma).ceil() as i64;
    let mut k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let sum: f32 = k.iter().sum();
    for v in &mut k {
        *v /= sum;
    }
    (k, r)
}

/// Separable blur of a `w × h` buffer with `kernel` (zero outside the buffer). Written as
/// whole-row multiply-adds so the compiler vectorises it.
fn blur(data: &mut [f32], w: usize, h: usize, kernel: &[f32], tmp: &mut Vec<f32>) {
    let r = kernel.len() / 2;
    // Horizontal: each row into a zero-padded line, then taps as shifted slices.
    let mut line = vec![0.0f32; w + 2 * r];
    tmp.clear();
    tmp.resize(w * h, 0.0);
    for y in 0..h {
        line[r..r + w].copy_from_slice(&data[y * w..(y + 1) * w]);
        let out = &mut tmp[y * w..(y + 1) * w];
        for (t, &kv) in kernel.iter().enumerate() {
            for (o, &v) in out.iter_mut().zip(&line[t..t + w]) {
                *o += kv * v;
            }
        }
    }
    // Vertical: each output row is a weighted sum of the rows around it.
    data.fill(0.0);
    for y in 0..h {
        let out = &mut data[y * w..(y + 1) * w];
        for (t, &kv) in kernel.iter().enumerate() {
            let yy = y as i64 + t as i64 - r as i64;
            if yy < 0 || yy >= h as i64 {
                continue;
            }
            let src = &tmp[yy as usize * w..(yy as usize + 1) * w];
            for (o, &v) in out.iter_mut().zip(src) {
                *o += kv * v;
            }
        }
    }
}

/// Writes a scene into `split_dir` (`DIR/seg/<split>`): `rgb/`, `labels/`, `instances/`,
/// `depth/` (when the scene has depth) `NNNNNN.png` and `scenes/NNNNNN.json`, each atomically.
pub fn write_scene(split_dir: &Path, scene: &SegScene) -> Result<()> {
    let name = format!("{:06}", scene.record.index);
    write_png_atomic(
        &split_dir.join("rgb").join(format!("{name}.png")),
        &scene.rgb,
    )?;
    write_png_atomic(
        &split_dir.join("labels").join(format!("{name}.png")),
        &scene.labels,
    )?;
    write_png_atomic(
        &split_dir.join("instances").join(format!("{name}.png")),
        &scene.instances,
    )?;
    if let Some(depth) = &scene.depth {
        write_png_atomic(&split_dir.join("depth").join(format!("{name}.png")), depth)?;
    }
    write_json_atomic(
        &split_dir.join("scenes").join(format!("{name}.json")),
        &scene.record,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::background::BackgroundConfig;
    use crate::synth::warp::sample_rgba;
    use proptest::prelude::*;

    fn photo_bank() -> BackgroundBank {
        BackgroundBank::build(
            &BackgroundConfig {
                bin_scenes: 1,
                built_in_photos: true,
                photo_dirs: vec![],
            },
            &ClassList::from_names(&["drill_1"]).unwrap(),
            2,
        )
        .unwrap()
    }

    /// A 9 × 7 cut-out with a ragged mask and colour everywhere (the colour outside the mask
    /// must never show).
    fn ragged() -> RgbaImage {
        RgbaImage::from_fn(9, 7, |x, y| {
            let on = (x * 7 + y * 3) % 5 != 0 && x > 0 && y > 0;
            Rgba([
                (x * 25) as u8,
                (y * 30) as u8,
                200,
                if on { 255 } else { 0 },
            ])
        })
    }

    proptest! {
        #[test]
        fn fast_sampling_is_the_shared_sampling_bit_for_bit(
            x in -3.0f64..12.0, y in -3.0f64..10.0
        ) {
            let img = ragged();
            let (c, a) = sample_rgba(&img, x, y);
            match sample_masked(&img, x, y) {
                Some(got) => {
                    prop_assert!(a >= 0.5);
                    prop_assert_eq!(got, c);
                }
                None => prop_assert!(a < 0.5),
            }
        }

        #[test]
        fn row_spans_hold_every_pixel_on_the_mask(
            angle in 0.0f64..6.3, scale in 0.2f64..4.0, cx in -20.0f64..60.0, cy in -20.0f64..60.0
        ) {
            let img = ragged();
            let from = Affine2::translation(cx, cy)
                .then_after(&Affine2::rotation_about(angle, 0.0, 0.0))
                .then_after(&Affine2::scale(scale))
                .then_after(&Affine2::translation(-4.5, -3.5));
            let t = from.inverse().unwrap();
            for y in -5..70i64 {
                let (lo, hi) = row_span(&t, y as f64 + 0.5, -5, 70, 9.0, 7.0);
                for x in -5..70i64 {
                    let (sx, sy) = t.apply(x as f64 + 0.5, y as f64 + 0.5);
                    if sample_rgba(&img, sx, sy).1 > 0.0 {
                        prop_assert!(x >= lo && x < hi, "({x}, {y}) outside [{lo}, {hi})");
                    }
                }
            }
        }
    }

    #[test]
    fn blur_keeps_mass_and_spreads_an_edge() {
        let (k, r) = gaussian_kernel(1.5);
        assert_eq!(k.len(), 2 * r as usize + 1);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        // A dot in the middle: the total is kept, the centre is the kernel's peak squared.
        let (w, h) = (21, 17);
        let mut d = vec![0.0f32; w * h];
        d[8 * w + 10] = 1.0;
        let mut tmp = Vec::new();
        blur(&mut d, w, h, &k, &mut tmp);
        assert!((d.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        let peak = k[r as usize] * k[r as usize];
        assert!((d[8 * w + 10] - peak).abs() < 1e-6);
        assert!((d[8 * w + 11] - k[r as usize] * k[r as usize + 1]).abs() < 1e-6);
        // A step: half way at the edge.
        let w = 31;
        let mut step: Vec<f32> = (0..w * h)
            .map(|i| if i % w >= 10 { 1.0 } else { 0.0 })
            .collect();
        blur(&mut step, w, h, &k, &mut tmp);
        let row = &step[8 * w..9 * w];
        assert!(row[10] > 0.5 && row[9] < 0.5 && row[9] > 0.2, "{row:?}");
        assert!(row[2] < 1e-4 && (row[20] - 1.0).abs() < 1e-4, "{row:?}");
        // Zero outside the buffer: the far edge fades.
        assert!(row[30] < 0.7, "{row:?}");
    }

    #[test]
    fn jitter_scales_channels_and_keeps_grey_under_saturation() {
        let c = jitter_colour([100.0, 50.0, 200.0], [1.0, 1.0, 1.0], 1.0);
        assert!((c[0] - 100.0).abs() < 1e-3 && (c[2] - 200.0).abs() < 1e-3);
        let g = jitter_colour([80.0, 80.0, 80.0], [1.0, 1.0, 1.0], 0.5);
        assert!(g.iter().all(|&v| (v - 80.0).abs() < 1e-3));
        let d = jitter_colour([100.0, 100.0, 250.0], [1.2, 0.5, 1.2], 1.0);
        assert!((d[0] - 120.0).abs() < 1e-3 && (d[1] - 50.0).abs() < 1e-3 && d[2] == 255.0);
    }

    #[test]
    fn scale_follows_focal_and_distance() {
        assert!((scale_for_distance(617.0, 617.0, 0.6, 1.2) - 0.5).abs() < 1e-12);
        assert!((scale_for_distance(1234.0, 617.0, 0.6, 0.6) - 2.0).abs() < 1e-12);
        let bank = photo_bank();
        let intr = Sr300Model::default().intrinsics;
        // Bin scene (index 0): the background's focal over the zoom.
        let p = Patch {
            index: 0,
            to_background: Affine2::scale(2.0),
            zoom: 2.0,
            flipped: false,
        };
        let f = bank.items[0].focal_px.unwrap();
        assert!((output_focal_px(&bank, &p, &intr) - f / 2.0).abs() < 1e-9);
        // A photo: the source camera's field of view over the photo's width.
        let p = Patch { index: 1, ..p };
        let w = bank.items[1].rgb.width() as f64;
        let want = intr.fx * w / intr.width as f64 / 2.0;
        assert!((output_focal_px(&bank, &p, &intr) - want).abs() < 1e-9);
    }

    #[test]
    fn distractors_exclude_classes_and_fall_back_to_photo_polygons() {
        let bank = photo_bank();
        // Seven classes leave three simulator objects: 3 of every 8 items are renders.
        let seven = ClassList::from_names(&procedural_names()[..7]).unwrap();
        let d = DistractorBank::build(&seven, &bank, 6, 16).unwrap();
        assert_eq!(d.len(), 16);
        let rendered: Vec<&Distractor> = d
            .items
            .iter()
            .filter(|x| matches!(x.source, DistractorSource::Rendered { .. }))
            .collect();
        assert_eq!(rendered.len(), 6);
        for x in &rendered {
            let DistractorSource::Rendered { object } = &x.source else {
                unreachable!()
            };
            assert!(seven.id_of(object).is_none(), "{object} is a class");
            let on: Vec<usize> = (0..x.depth_m.len())
                .filter(|&i| x.rgba.as_raw()[4 * i + 3] == 255)
                .collect();
            assert!(on.len() > 200, "{}: {} mask pixels", x.name, on.len());
            // Depth on the mask, about the render distance, none off it.
            assert!(on
                .iter()
                .all(|&i| (x.depth_m[i] as f64 - DISTRACTOR_DISTANCE_M).abs() < 0.2));
            assert!(x
                .rgba
                .pixels()
                .zip(&x.depth_m)
                .all(|(p, &dm)| p[3] == 255 || dm == 0.0));
        }
        // Every simulator object a class: all polygons, textured (not one flat colour).
        let all = ClassList::from_names(procedural_names()).unwrap();
        let d = DistractorBank::build(&all, &bank, 6, 8).unwrap();
        assert_eq!(d.len(), 8);
        for x in &d.items {
            assert!(
                matches!(x.source, DistractorSource::Polygon { .. }),
                "{}",
                x.name
            );
            let on: Vec<&Rgba<u8>> = x.rgba.pixels().filter(|p| p[3] == 255).collect();
            assert!(on.len() > 400, "{}: {} pixels", x.name, on.len());
            assert!(on.iter().any(|p| p.0[..3] != on[0].0[..3]));
        }
        // Same seed, same bank.
        let again = DistractorBank::build(&all, &bank, 6, 8).unwrap();
        assert!(d
            .items
            .iter()
            .zip(&again.items)
            .all(|(a, b)| a.rgba == b.rgba));
    }

    #[test]
    fn config_checks_its_ranges() {
        assert!(SegConfig::default().validate().is_ok());
        let bad = SegConfig {
            objects: (5, 2),
            ..SegConfig::default()
        };
        assert!(bad.validate().is_err());
        let bad = SegConfig {
            distance_m: (0.0, 1.0),
            ..SegConfig::default()
        };
        assert!(bad.validate().is_err());
        let bad = SegConfig {
            objects: (0, 250),
            distractors: (0, 10),
            ..SegConfig::default()
        };
        assert!(bad.validate().is_err());
    }
}
