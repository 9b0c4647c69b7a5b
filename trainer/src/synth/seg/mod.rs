//! Segmentation scenes (thesis 3.1.4): object cut-outs pasted onto annotated
//! background scenes (the simulator's bin scenes with exact labels, their heaps holding the
//! captured clouds of [`super::background::BackgroundConfig::bin_models`] as surfels; operator
//! photos with a label map) and unlabelled photos.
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
//!    otherwise), the scale that distance implies ([`placement::scale_for_distance`]), a centre, an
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
//!
//! The parts: [`distractors`] (the bank of non-class cut-outs), [`placement`] (where, how large
//! and how each instance is drawn), [`composite`] (pasting in depth order, blending, depth).

pub mod composite;
pub mod distractors;
pub mod placement;

use super::background::BackgroundBank;
use super::source::ObjectModel;
use super::warp::Affine2;
use super::{sample_rng, Split, Stream};
use crate::error::{Result, TrainError};
use composite::{paste, Layers, Scratch};
use distractors::DistractorBank;
use image::{GrayImage, Luma, RgbImage};
use kreisel_hal::frame::DepthImage;
use kreisel_hal::fsutil::{write_json_atomic, write_png_atomic};
use kreisel_models::classes::{ClassList, BACKGROUND_ID};
use kreisel_sim::sensors::Sr300Model;
use placement::{place, Cutout, Placement};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What the segmentation scenes look like.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegConfig {
    /// Scene width, pixels: the segmentation network's input width.
    pub width_px: u32,
    /// Scene height, pixels: the network's input height (the camera frame's aspect kept, so
    /// 240 for the SR300's 640 × 480 at 320 wide).
    pub height_px: u32,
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
            width_px: 320,
            height_px: 240,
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
        let bad = |field: &str, reason: &str| Err(TrainError::invalid(field, reason.to_string()));
        if !(8..=8192).contains(&self.width_px) || !(8..=8192).contains(&self.height_px) {
            return bad("seg.width_px / seg.height_px", "must be 8–8192 pixels");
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
    /// Scene width, pixels.
    pub width_px: u32,
    /// Scene height, pixels.
    pub height_px: u32,
    /// [`super::background::Background::name`].
    pub background: String,
    /// Index into the dataset's background bank.
    pub background_index: u32,
    /// Whether the background carries class labels (a bin scene).
    pub background_annotated: bool,
    /// The background window: output px → background px ([`crate::synth::background::Patch::to_background`]).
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

/// Generates scene `index` of `split` (see the module docs). Deterministic, no I/O.
///
/// Classes without views in `split` are skipped; with no usable class (or an empty distractor
/// bank) the scene simply has no such instances. `backgrounds` must not be empty
/// ([`BackgroundBank::build`] never makes an empty bank). A config that fails
/// [`SegConfig::validate`] does not panic here, but empty ranges collapse to their lower end.
pub fn generate_scene(ctx: &SegContext, split: Split, index: u32) -> SegScene {
    let cfg = ctx.config;
    let (width, height) = (cfg.width_px.max(1), cfg.height_px.max(1));
    let stream = match split {
        Split::Train => Stream::SegTrain,
        Split::Val => Stream::SegVal,
    };
    let mut rng = sample_rng(ctx.seed, stream, index as u64);
    let bank = ctx.backgrounds;
    let patch = bank.random_patch(&mut rng, width, height);
    let bg = &bank.items[patch.index];
    let mut rgb = bank.patch_rgb(&patch, width, height);
    let (mut labels, mut depth_m) = bank.patch_labels_depth(&patch, width, height);
    let mut instances = GrayImage::new(width, height);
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
        if let Some(rec) = paste(&p, id, &mut layers, &mut scratch) {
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
        DepthImage::from_fn(width, height, |x, y| {
            let v = d[(y * width + x) as usize] as f64 / depth_scale_m;
            Luma([(v.clamp(0.0, u16::MAX as f64) + 0.5).min(u16::MAX as f64) as u16])
        })
    });
    let record = SegSceneRecord {
        index,
        split,
        width_px: width,
        height_px: height,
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
    Ok(write_json_atomic(
        &split_dir.join("scenes").join(format!("{name}.json")),
        &scene.record,
    )?)
}

#[cfg(test)]
mod tests {
    use super::composite::*;
    use super::distractors::*;
    use super::placement::*;
    use super::*;
    use crate::synth::background::BackgroundConfig;
    use crate::synth::background::Patch;
    use crate::synth::warp::sample_rgba;
    use image::{Rgba, RgbaImage};
    use kreisel_sim::objects::procedural_names;
    use proptest::prelude::*;

    fn photo_bank() -> BackgroundBank {
        BackgroundBank::build(
            &BackgroundConfig {
                bin_scenes: 1,
                built_in_photos: true,
                photo_dirs: vec![],
                bin_exclude: vec![],
                bin_clutter: true,
                bin_models: vec![],
                bin_model_share: 0.5,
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
        assert!((output_focal_px(&bank, &p, &intr, 320) - f / 2.0).abs() < 1e-9);
        // A photo, whatever its window: the focal of a whole camera frame at the output width,
        // the size the network sees objects at on the robot.
        let p = Patch { index: 1, ..p };
        let want = intr.fx * 320.0 / intr.width as f64;
        assert!((output_focal_px(&bank, &p, &intr, 320) - want).abs() < 1e-9);
        let zoomed = Patch { zoom: 0.4, ..p };
        assert!((output_focal_px(&bank, &zoomed, &intr, 320) - want).abs() < 1e-9);
    }

    #[test]
    fn distractors_exclude_classes_and_fall_back_to_photo_polygons() {
        let bank = photo_bank();
        // Seven classes leave three simulator objects: 3 of every 8 items are renders.
        let seven = ClassList::from_names(&procedural_names()[..7]).unwrap();
        let d = DistractorBank::build(&seven, &bank, 6, 16, &[]).unwrap();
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
        let d = DistractorBank::build(&all, &bank, 6, 8, &[]).unwrap();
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
        let again = DistractorBank::build(&all, &bank, 6, 8, &[]).unwrap();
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
