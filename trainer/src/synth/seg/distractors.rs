//! The distractors of the segmentation scenes: objects that are not classes, pasted like the
//! class cut-outs so the network learns to label them background.

use crate::error::{Result, TrainError};
use crate::synth::background::BackgroundBank;
use crate::synth::source::CUTOUT_MARGIN_PX;
use crate::synth::warp::sample_rgb;
use crate::synth::{sample_rng, Stream};
use image::{RgbImage, Rgba, RgbaImage};
use kreisel_hal::geometry::{Intrinsics, Pose};
use kreisel_models::classes::ClassList;
use kreisel_sim::mesh::{Instance, Scene};
use kreisel_sim::objects::{load_object, procedural_names};
use kreisel_sim::raster::render;
use kreisel_sim::sensors::Sr300Model;
use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use rand::Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Distance at which distractors are rendered / assumed, metres (the rig's working distance).
pub const DISTRACTOR_DISTANCE_M: f64 = 0.6;

/// With fewer distinct non-class simulator objects than this, part of the distractor bank is
/// made of textured polygons cut from the photos.
pub const MIN_DISTINCT_DISTRACTORS: usize = 8;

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
    /// `classes` nor in `exclude` (each at a random rotation, [`DISTRACTOR_DISTANCE_M`] in front
    /// of the SR300),
    /// and, when fewer than [`MIN_DISTINCT_DISTRACTORS`] such objects exist, textured polygons
    /// cut from the photos of `backgrounds` (from the bin scenes' colour when there are no
    /// photos) for the missing share: item `i` is a render when `i mod 8` is below the number of
    /// non-class objects. Item `i` draws from `sample_rng(seed, Distractors, i)`.
    pub fn build(
        classes: &ClassList,
        backgrounds: &BackgroundBank,
        seed: u64,
        count: usize,
        exclude: &[String],
    ) -> Result<Self> {
        let objects = procedural_names()
            .iter()
            .filter(|n| classes.id_of(n).is_none() && !exclude.iter().any(|e| e == *n))
            .map(|n| load_object(n).map_err(TrainError::from))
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
pub(crate) fn random_rotation(rng: &mut impl Rng) -> UnitQuaternion<f64> {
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

pub(crate) fn render_distractor(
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
    let [bx, by, bw, bh] = crate::object_model::mask_box(&mask);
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
pub(crate) fn polygon_distractor(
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
pub(crate) fn inside_polygon(v: &[(f64, f64)], x: f64, y: f64) -> bool {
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
