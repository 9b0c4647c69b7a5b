//! The pose set of a dataset folder (`DIR/pose/`, a BOP set with Kreisel's `samples.json`,
//! [`crate::synth::bop`]), the feature cache and the loader threads of the pose trainer.
//!
//! # The feature cache (thesis chapter 6)
//!
//! The pose net reads the segmentation net's last feature maps of each crop; the segmentation
//! net is frozen, so they are computed once per sample — the crop (already red-pushed by the
//! synthesiser) scaled to the pose input with the runtime's own resampler, normalised, run
//! through the feature graph in tract ([`crate::nets::pose::features_model`]) — and stored as
//! little-endian f16:
//!
//! ```text
//! NETS_DIR/pose_features/
//!   manifest.json        [`CacheManifest`]: the segmentation weights' sha256, input side,
//!                        feature shape, one entry per scene; written last
//!   train_000001.f16     the features of scene (train, class 1), sample after sample,
//!   val_000001.f16       C × H × W values each, in image-id order
//! ```
//!
//! A manifest for other weights, another input side or another dataset is rebuilt; a manifest
//! that matches but names a missing or short file is refused, naming it (remove the folder to
//! rebuild). Loader threads read samples back with positioned reads and send batches through
//! bounded queues, taken round-robin so the batches do not depend on thread timing.

use crate::align::cloud::{voxel_downsample, PointCloud};
use crate::error::{Result, TrainError};
use crate::synth::bop::{read_camera, read_models_info, scene_dir};
use crate::synth::pose::PoseSampleRecord;
use crate::synth::run::Progress;
use crate::synth::Split;
use half::f16;
use kreisel_hal::fsutil::{read_json, write_atomic, write_json_atomic};
use kreisel_models::classes::ClassList;
use kreisel_models::onnx::{InputSpec, BACKGROUND_NAME};
use kreisel_models::pose::{
    push_towards_red, CropBackground, MaskMoments, ModelPoints, PoseObject, Upright,
    FLAT_BACKGROUND,
};
use kreisel_models::symmetry::Symmetry;
use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;
use std::sync::Arc;

/// Version of `manifest.json`.
pub const CACHE_VERSION: u32 = 2;

/// Model points kept per object for MSSD / MSPD (evenly strided over the PLY's points).
pub const METRIC_POINTS: usize = 256;

/// Model points that travel with the pose net (`kreisel.pose`, for the runtime's ICP) at most.
pub const TRAVELLING_POINTS: usize = 600;

/// The BOP model `cloud` (millimetres, with normals) thinned on a voxel grid to at most
/// [`TRAVELLING_POINTS`], in metres, as the pose net carries them.
pub fn travelling_points(cloud: &PointCloud, ply: &Path) -> Result<ModelPoints> {
    if !cloud.has_normals() {
        return Err(TrainError::bad_file(
            ply,
            "the model points have no normals (nx, ny, nz): the runtime's ICP needs them",
        ));
    }
    let metres = PointCloud {
        points_m: cloud.points_m.iter().map(|p| p / 1000.0).collect(),
        normals: cloud.normals.clone(),
        colours_rgb: cloud.colours_rgb.clone(),
    };
    let (lo, hi) = crate::object_model::cloud_bounds(&metres);
    let extent = (0..3).map(|k| hi[k] - lo[k]).fold(1e-3, f64::max);
    let mut voxel = extent / 40.0;
    let mut thin = voxel_downsample(&metres, voxel);
    while thin.len() > TRAVELLING_POINTS {
        voxel *= 1.2;
        thin = voxel_downsample(&metres, voxel);
    }
    let points: Vec<[f64; 3]> = thin.points_m.iter().map(|p| [p.x, p.y, p.z]).collect();
    let normals: Vec<[f64; 3]> = thin.normals.iter().map(|n| [n.x, n.y, n.z]).collect();
    let out = ModelPoints::from_metres(&points, &normals).with_colours(thin.colours_rgb.clone());
    out.validate().map_err(|e| TrainError::bad_file(ply, e))?;
    Ok(out)
}

/// One scene of the pose set: the samples of one class in one split.
#[derive(Debug, Clone)]
pub struct PoseScene {
    pub split: Split,
    pub class_id: u8,
    pub dir: PathBuf,
    /// `samples.json`, ordered by image id.
    pub records: Vec<PoseSampleRecord>,
    /// Per record, the turn that sets its crop upright ([`PoseSet::find_upright`]); empty
    /// until it is found.
    pub upright: Vec<Upright>,
}

/// A sample: its scene and its index there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SampleRef {
    pub scene: usize,
    pub index: usize,
}

/// The centre of the bounding box of a BOP model `cloud` (millimetres), metres: the point the
/// pose net locates (`PoseObject::point_m`).
pub fn box_centre_m(cloud: &PointCloud) -> [f64; 3] {
    let (lo, hi) = crate::object_model::cloud_bounds(cloud);
    std::array::from_fn(|k| {
        let c = (lo[k] + hi[k]) / 2000.0;
        if c.is_finite() {
            c
        } else {
            0.0
        }
    })
}

/// The pose part of a dataset folder.
#[derive(Debug, Clone)]
pub struct PoseSet {
    pub root: PathBuf,
    /// Class names, index = id, background at 0.
    pub classes: Vec<String>,
    /// Per class (index = id − 1): crop size, reference distance, symmetry, diameter.
    pub objects: Vec<PoseObject>,
    /// Per class (index = id − 1): model points in metres (object frame).
    pub points: Vec<Vec<Point3<f64>>>,
    pub scenes: Vec<PoseScene>,
}

impl PoseSet {
    /// Reads `DIR/summary.json`, `classes.json` and every scene's `samples.json`; errors name
    /// the file.
    pub fn open(root: &Path) -> Result<Self> {
        let summary = super::data::read_summary(root)?;
        let summary_path = root.join("summary.json");
        let list: ClassList = read_json(&root.join("classes.json"))?;
        let mut classes = vec![BACKGROUND_NAME.to_string()];
        classes.extend(list.classes.iter().map(|c| c.name.clone()));
        let pose_root = root.join("pose");
        let camera = read_camera(&pose_root)?;
        let infos = read_models_info(&pose_root)?;
        let mut objects = Vec::new();
        let mut points = Vec::new();
        for (i, entry) in list.classes.iter().enumerate() {
            let id = i + 1;
            if usize::from(entry.id) != id {
                return Err(TrainError::bad_file(
                    root.join("classes.json"),
                    format!("class {} has id {}, expected {id}", entry.name, entry.id),
                ));
            }
            let c = summary
                .classes
                .iter()
                .find(|c| c.name == entry.name)
                .ok_or_else(|| {
                    TrainError::bad_file(&summary_path, format!("no entry for `{}`", entry.name))
                })?;
            let info = infos.get(&(id as u32)).ok_or_else(|| {
                TrainError::bad_file(
                    pose_root.join("models").join("models_info.json"),
                    format!("no entry for object {id} ({})", entry.name),
                )
            })?;
            let ply = pose_root.join("models").join(format!("obj_{id:06}.ply"));
            let cloud = crate::align::ply::read_ply(&ply)?;
            if cloud.points_m.is_empty() {
                return Err(TrainError::bad_file(&ply, "no model points"));
            }
            objects.push(PoseObject {
                name: entry.name.clone(),
                crop_px: f64::from(c.pose_crop_px),
                reference_distance_m: c.pose_reference_distance_m,
                focal_px: camera.fx,
                symmetry: c.symmetry.clone(),
                diameter_m: info.diameter / 1000.0,
                model_points: travelling_points(&cloud, &ply)?,
                point_m: box_centre_m(&cloud),
            });
            let stride = cloud.points_m.len().div_ceil(METRIC_POINTS).max(1);
            points.push(
                cloud
                    .points_m
                    .iter()
                    .step_by(stride)
                    .map(|p| Point3::from(p.coords / 1000.0))
                    .collect(),
            );
        }
        let mut scenes = Vec::new();
        for split in Split::ALL {
            for id in 1..classes.len() {
                let dir = scene_dir(&pose_root, split, id as u8);
                let samples = dir.join("samples.json");
                if !samples.is_file() {
                    return Err(TrainError::bad_file(
                        &samples,
                        "missing: the pose set needs Kreisel's samples.json beside the BOP files \
                         (made by `kreisel train synth`)",
                    ));
                }
                let records: Vec<PoseSampleRecord> = read_json(&samples)?;
                for (j, r) in records.iter().enumerate() {
                    if r.image_id as usize != j || usize::from(r.class_id) != id || r.split != split
                    {
                        return Err(TrainError::bad_file(
                            &samples,
                            format!(
                                "entry {j}: image {} of class {} ({:?}), expected image {j} of \
                                 class {id} ({split:?})",
                                r.image_id, r.class_id, r.split
                            ),
                        ));
                    }
                }
                scenes.push(PoseScene {
                    split,
                    class_id: id as u8,
                    dir,
                    records,
                    upright: Vec::new(),
                });
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            classes,
            objects,
            points,
            scenes,
        })
    }

    /// Every sample of `split`.
    pub fn samples(&self, split: Split) -> Vec<SampleRef> {
        self.scenes
            .iter()
            .enumerate()
            .filter(|(_, s)| s.split == split)
            .flat_map(|(scene, s)| {
                (0..s.records.len()).map(move |index| SampleRef { scene, index })
            })
            .collect()
    }

    pub fn record(&self, s: SampleRef) -> &PoseSampleRecord {
        &self.scenes[s.scene].records[s.index]
    }

    /// Finds every sample's upright turn ([`Upright`], `kreisel_models::pose`) from its visible
    /// mask (`mask_visib/`, on all cores); a sample whose mask is empty is not turned. Errors
    /// name the mask file.
    pub fn find_upright(&mut self, progress: &dyn Progress) -> Result<()> {
        let total: usize = self.scenes.iter().map(|s| s.records.len()).sum();
        progress.stage("upright turns of the pose crops", total as u64);
        for scene in &mut self.scenes {
            let dir = &scene.dir;
            let turns: Vec<Result<Upright>> = scene
                .records
                .par_iter()
                .map(|r| {
                    let path = crate::synth::bop::mask_path(dir, r.image_id, true);
                    if !path.is_file() {
                        return Err(TrainError::bad_file(
                            &path,
                            "missing: the crop's upright turn is found from its visible mask",
                        ));
                    }
                    let mask = image::open(&path)
                        .map_err(|e| TrainError::bad_file(&path, format!("not an image: {e}")))?
                        .to_luma8();
                    progress.advance(1);
                    Ok(mask_upright(&mask))
                })
                .collect();
            scene.upright = turns.into_iter().collect::<Result<_>>()?;
        }
        Ok(())
    }

    /// The upright turn of sample `s`, once [`PoseSet::find_upright`] found it.
    pub fn upright(&self, s: SampleRef) -> Option<Upright> {
        self.scenes[s.scene].upright.get(s.index).copied()
    }

    /// The symmetry of class `class_id`.
    pub fn symmetry(&self, class_id: u8) -> &Symmetry {
        &self.objects[usize::from(class_id) - 1].symmetry
    }
}

/// One scene's cache file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheScene {
    pub split: Split,
    pub class_id: u8,
    pub samples: usize,
    pub file: String,
}

/// `pose_features/manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheManifest {
    pub version: u32,
    /// The dataset folder (canonical path).
    pub dataset: PathBuf,
    /// sha256 of the segmentation net's `seg.safetensors`.
    pub seg_weights_sha256: String,
    /// Side of the net's input crop.
    pub input_px: u32,
    /// The refine block the features come from (1: the last, at 1/4).
    #[serde(default = "first_level")]
    pub level: u8,
    /// The crops were turned upright ([`PoseSet::find_upright`]) before the features.
    #[serde(default)]
    pub upright: bool,
    /// What the crops showed outside the object's mask (files before it: `pushed`).
    #[serde(default)]
    pub background: CropBackground,
    /// `[channels, height, width]` of each sample's features.
    pub dims: [usize; 3],
    pub scenes: Vec<CacheScene>,
    /// Per-channel mean and standard deviation over the training split's features (what the
    /// pose head standardises with).
    pub channel_mean: Vec<f32>,
    pub channel_std: Vec<f32>,
    /// Seconds it took to compute.
    pub seconds: f64,
}

fn first_level() -> u8 {
    1
}

impl CacheManifest {
    pub fn sample_len(&self) -> usize {
        self.dims.iter().product()
    }
}

/// The sha256 of `bytes` as hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The open cache: its manifest and one file per scene.
pub struct FeatureCache {
    pub dir: PathBuf,
    pub manifest: CacheManifest,
    files: Vec<Arc<File>>,
    /// Whether this run computed it.
    pub built: bool,
}

/// What the cache is built from.
pub struct CacheSource<'a> {
    pub set: &'a PoseSet,
    pub seg_weights_sha256: String,
    /// Side of the crop the net reads.
    pub input_px: u32,
    /// The refine block the features come from.
    pub level: u8,
    /// Turn the crops upright first (the set's turns must have been found).
    pub upright: bool,
    /// What the crops show outside the object's mask.
    pub background: CropBackground,
    /// The segmentation net's normalisation (its `kreisel.input`), at `input_px`.
    pub input: InputSpec,
    /// The feature graph's bytes (`image` `[1, 3, S, S]` → `features`).
    pub features_onnx: Vec<u8>,
}

fn scene_file(split: Split, class_id: u8) -> String {
    format!("{}_{class_id:06}.f16", split.name())
}

impl FeatureCache {
    /// Opens the cache in `dir` if it was made from `source`, else builds it (progress per
    /// sample).
    pub fn open_or_build(
        dir: &Path,
        source: &CacheSource,
        progress: &dyn Progress,
    ) -> Result<Self> {
        let dataset = std::fs::canonicalize(&source.set.root)
            .map_err(|e| TrainError::file("resolve", &source.set.root, e))?;
        let manifest_path = dir.join("manifest.json");
        if manifest_path.is_file() {
            let m: CacheManifest = read_json(&manifest_path)?;
            if m.version == CACHE_VERSION
                && m.dataset == dataset
                && m.seg_weights_sha256 == source.seg_weights_sha256
                && m.input_px == source.input_px
                && m.level == source.level
                && m.upright == source.upright
                && m.background == source.background
            {
                let cache = Self::open(dir, m)?;
                cache.check_against(source.set)?;
                return Ok(cache);
            }
            progress.note(&format!(
                "{} is for other segmentation weights, input size, feature level, turning, crop background or dataset: rebuilding",
                manifest_path.display()
            ));
            std::fs::remove_file(&manifest_path)
                .map_err(|e| TrainError::file("remove", &manifest_path, e))?;
        }
        std::fs::create_dir_all(dir).map_err(|e| TrainError::file("create", dir, e))?;
        let started = std::time::Instant::now();
        let plan = FeaturePlan::new(&source.features_onnx, source.input_px)?;
        let total: usize = source.set.scenes.iter().map(|s| s.records.len()).sum();
        progress.stage("caching pose features", total as u64);
        let mut dims = None;
        let mut scenes = Vec::new();
        // Per-channel sums over the training split (f64: millions of values).
        let mut sums: Vec<(f64, f64, u64)> = Vec::new();
        if source.upright
            && source
                .set
                .scenes
                .iter()
                .any(|s| s.upright.len() != s.records.len())
        {
            return Err(TrainError::invalid(
                "feature cache",
                "upright crops asked for, but the pose set's turns were not found",
            ));
        }
        for scene in &source.set.scenes {
            let results: Vec<Result<(Vec<u8>, [usize; 3])>> = scene
                .records
                .par_iter()
                .enumerate()
                .map(|(j, r)| {
                    let path = crate::synth::bop::rgb_path(&scene.dir, r.image_id);
                    let turn = source.upright.then(|| scene.upright[j]);
                    let x = read_sample_crop(
                        &scene.dir,
                        r.image_id,
                        &source.input,
                        turn,
                        source.background,
                    )?;
                    let (values, d) = plan.run(&x).map_err(|e| TrainError::within(&path, e))?;
                    progress.advance(1);
                    let bytes: Vec<u8> = values
                        .iter()
                        .flat_map(|&v| f16::from_f32(v).to_le_bytes())
                        .collect();
                    Ok((bytes, d))
                })
                .collect();
            let mut blob = Vec::new();
            for r in results {
                let (bytes, d) = r?;
                if *dims.get_or_insert(d) != d {
                    return Err(TrainError::invalid(
                        "feature cache",
                        "feature shapes differ",
                    ));
                }
                if scene.split == Split::Train {
                    let plane = d[1] * d[2];
                    sums.resize(d[0], (0.0, 0.0, 0));
                    for (i, c) in bytes.chunks_exact(2).enumerate() {
                        let v = f64::from(f16::from_le_bytes([c[0], c[1]]).to_f32());
                        let s = &mut sums[i / plane];
                        s.0 += v;
                        s.1 += v * v;
                        s.2 += 1;
                    }
                }
                blob.extend_from_slice(&bytes);
            }
            let file = scene_file(scene.split, scene.class_id);
            write_atomic(&dir.join(&file), &blob)?;
            scenes.push(CacheScene {
                split: scene.split,
                class_id: scene.class_id,
                samples: scene.records.len(),
                file,
            });
        }
        let manifest = CacheManifest {
            version: CACHE_VERSION,
            dataset,
            seg_weights_sha256: source.seg_weights_sha256.clone(),
            input_px: source.input_px,
            level: source.level,
            upright: source.upright,
            background: source.background,
            dims: dims.unwrap_or([0, 0, 0]),
            scenes,
            channel_mean: sums
                .iter()
                .map(|s| (s.0 / s.2.max(1) as f64) as f32)
                .collect(),
            channel_std: sums
                .iter()
                .map(|s| {
                    let n = s.2.max(1) as f64;
                    let m = s.0 / n;
                    ((s.1 / n - m * m).max(0.0).sqrt() as f32).max(1e-3)
                })
                .collect(),
            seconds: started.elapsed().as_secs_f64(),
        };
        write_json_atomic(&manifest_path, &manifest)?;
        let mut cache = Self::open(dir, manifest)?;
        cache.built = true;
        Ok(cache)
    }

    fn open(dir: &Path, manifest: CacheManifest) -> Result<Self> {
        let expected = (manifest.sample_len() * 2) as u64;
        let mut files = Vec::new();
        for s in &manifest.scenes {
            let path = dir.join(&s.file);
            let f = File::open(&path).map_err(|e| {
                TrainError::bad_file(
                    &path,
                    format!(
                        "a feature cache entry of {} is missing ({e}); remove {} to rebuild the cache",
                        dir.join("manifest.json").display(),
                        dir.display()
                    ),
                )
            })?;
            let len = f
                .metadata()
                .map_err(|e| TrainError::file("inspect", &path, e))?
                .len();
            if len != expected * s.samples as u64 {
                return Err(TrainError::bad_file(
                    &path,
                    format!(
                        "{len} bytes, the manifest says {} samples of {expected}: remove {} to rebuild",
                        s.samples,
                        dir.display()
                    ),
                ));
            }
            files.push(Arc::new(f));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
            files,
            built: false,
        })
    }

    /// The manifest's scenes are the set's, in its order.
    fn check_against(&self, set: &PoseSet) -> Result<()> {
        let same = self.manifest.scenes.len() == set.scenes.len()
            && self.manifest.scenes.iter().zip(&set.scenes).all(|(c, s)| {
                c.split == s.split && c.class_id == s.class_id && c.samples == s.records.len()
            });
        if !same {
            return Err(TrainError::bad_file(
                self.dir.join("manifest.json"),
                format!(
                    "its scenes differ from the dataset's at {}: remove {} to rebuild",
                    set.root.display(),
                    self.dir.display()
                ),
            ));
        }
        Ok(())
    }

    /// Reads sample `s`'s features into `out` (f32).
    pub fn read(&self, s: SampleRef, out: &mut [f32]) -> Result<()> {
        read_sample(&self.files, &self.manifest, &self.dir, s, out)
    }

    /// A loader over `batches` (lists of samples), `threads` threads, `depth` batches ahead
    /// each.
    pub fn loader(
        &self,
        batches: Vec<Vec<SampleRef>>,
        threads: usize,
        depth: usize,
    ) -> FeatureLoader {
        let threads = threads.max(1);
        let batches = Arc::new(batches);
        let mut receivers = Vec::with_capacity(threads);
        for t in 0..threads {
            let (tx, rx) = sync_channel(depth.max(1));
            receivers.push(rx);
            let files = self.files.clone();
            let manifest = self.manifest.clone();
            let dir = self.dir.clone();
            let batches = batches.clone();
            std::thread::Builder::new()
                .name(format!("pose-loader-{t}"))
                .spawn(move || {
                    let n = manifest.sample_len();
                    let mut b = t;
                    while b < batches.len() {
                        let mut x = vec![0f32; n * batches[b].len()];
                        let mut result = Ok(());
                        for (k, &s) in batches[b].iter().enumerate() {
                            result =
                                read_sample(&files, &manifest, &dir, s, &mut x[k * n..(k + 1) * n]);
                            if result.is_err() {
                                break;
                            }
                        }
                        if tx.send(result.map(|_| x)).is_err() {
                            return;
                        }
                        b += threads;
                    }
                })
                .expect("spawning a loader thread");
        }
        FeatureLoader::new(receivers, batches.len())
    }
}

fn read_sample(
    files: &[Arc<File>],
    manifest: &CacheManifest,
    dir: &Path,
    s: SampleRef,
    out: &mut [f32],
) -> Result<()> {
    let n = manifest.sample_len();
    let entry = manifest.scenes.get(s.scene).ok_or_else(|| {
        TrainError::invalid(
            "feature cache",
            format!("no scene {} in the manifest", s.scene),
        )
    })?;
    if s.index >= entry.samples || out.len() != n {
        return Err(TrainError::bad_file(
            dir.join(&entry.file),
            format!("no sample {} of {}", s.index, entry.samples),
        ));
    }
    let mut bytes = vec![0u8; n * 2];
    files[s.scene]
        .read_exact_at(&mut bytes, (s.index * n * 2) as u64)
        .map_err(|e| TrainError::file("read", dir.join(&entry.file), e))?;
    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(2)) {
        *o = f16::from_le_bytes([c[0], c[1]]).to_f32();
    }
    Ok(())
}

/// Batches of features in the order they were asked for.
pub type FeatureLoader = super::data::RoundRobin<Vec<f32>>;

/// The turn that sets a crop upright: the orientation of its mask's non-zero pixels (moments
/// about the crop's centre); no turn for an empty mask.
pub fn mask_upright(mask: &image::GrayImage) -> Upright {
    let (w, h) = mask.dimensions();
    let (cx, cy) = (f64::from(w) / 2.0, f64::from(h) / 2.0);
    let mut m = MaskMoments::default();
    for (x, y, p) in mask.enumerate_pixels() {
        if p[0] != 0 {
            m.add(f64::from(x) + 0.5 - cx, f64::from(y) + 0.5 - cy);
        }
    }
    Upright {
        angle: m.orientation().unwrap_or(0.0),
    }
}

/// The crop `rgb` turned upright by `turn` (the definition at [`Upright`]): each pixel the
/// nearest crop pixel of its source, mid grey pushed towards red where that falls outside.
pub fn turn_crop(rgb: &image::RgbImage, turn: Upright) -> image::RgbImage {
    let (w, h) = rgb.dimensions();
    let (cx, cy) = (f64::from(w) / 2.0, f64::from(h) / 2.0);
    let outside = image::Rgb(push_towards_red([128, 128, 128]));
    let sampler = turn.sampler();
    image::RgbImage::from_fn(w, h, |x, y| {
        let (sx, sy) = sampler.source_of(f64::from(x) + 0.5 - cx, f64::from(y) + 0.5 - cy);
        let (sx, sy) = ((sx + cx).floor(), (sy + cy).floor());
        if sx >= 0.0 && sy >= 0.0 && sx < f64::from(w) && sy < f64::from(h) {
            *rgb.get_pixel(sx as u32, sy as u32)
        } else {
            outside
        }
    })
}

/// The crop of sample `image_id` in `scene_dir` as the net's input tensor
/// ([`read_crop_input`]), with what `background` says outside its visible mask: the pushed
/// pixels the synthesiser wrote, or [`CropBackground::Flat`]'s one colour wherever
/// `mask_visib` is zero.
pub fn read_sample_crop(
    scene_dir: &Path,
    image_id: u32,
    input: &InputSpec,
    turn: Option<Upright>,
    background: CropBackground,
) -> Result<Vec<f32>> {
    let path = crate::synth::bop::rgb_path(scene_dir, image_id);
    let mask = match background {
        CropBackground::Pushed => None,
        CropBackground::Flat => Some(crate::synth::bop::mask_path(scene_dir, image_id, true)),
    };
    read_crop_input(&path, mask.as_deref(), input, turn)
}

/// Sets every pixel of `rgb` where `mask` (the same size) is zero to
/// [`CropBackground::Flat`]'s colour: a crop the synthesiser wrote, as the runtime's flat crops
/// show it.
pub fn flatten_outside(rgb: &mut image::RgbImage, mask: &image::GrayImage) {
    let flat = image::Rgb(FLAT_BACKGROUND);
    for (p, m) in rgb.pixels_mut().zip(mask.pixels()) {
        if m[0] == 0 {
            *p = flat;
        }
    }
}

/// The pose crop PNG at `path` as the net's input tensor: every pixel where the mask PNG
/// `flat_outside` (if given, the crop's size) is zero set to [`CropBackground::Flat`]'s
/// colour, then turned upright when `turn` says ([`turn_crop`]), scaled to `input`'s (square)
/// side with the runtime's resampler and normalised as `input` says (`3 × S × S`).
pub fn read_crop_input(
    path: &Path,
    flat_outside: Option<&Path>,
    input: &InputSpec,
    turn: Option<Upright>,
) -> Result<Vec<f32>> {
    let mut rgb = image::open(path)
        .map_err(|e| TrainError::bad_file(path, format!("not an image: {e}")))?
        .to_rgb8();
    if let Some(mask_path) = flat_outside {
        let mask = image::open(mask_path)
            .map_err(|e| TrainError::bad_file(mask_path, format!("not an image: {e}")))?
            .to_luma8();
        if mask.dimensions() != rgb.dimensions() {
            return Err(TrainError::bad_file(
                mask_path,
                format!(
                    "{:?} pixels, its crop {} has {:?}",
                    mask.dimensions(),
                    path.display(),
                    rgb.dimensions()
                ),
            ));
        }
        flatten_outside(&mut rgb, &mask);
    }
    let rgb = match turn {
        Some(t) => turn_crop(&rgb, t),
        None => rgb,
    };
    let s = input.width;
    let mut x = vec![0f32; 3 * (s as usize) * (s as usize)];
    let mut resampler = kreisel_runtime::resample::Resampler::new(rgb.dimensions(), (s, s));
    if !resampler.run(&rgb, input, &mut x) {
        return Err(TrainError::bad_file(path, "cannot be resampled"));
    }
    Ok(x)
}

/// The crops of a list of samples as the net's input tensors ([`read_sample_crop`]), decoded
/// once (on all cores) and held in memory as f16 (`3 × S × S` values each): what the pose
/// net's end-to-end fine-tuning reads every epoch.
pub struct CropStore {
    len: usize,
    index: std::collections::HashMap<SampleRef, usize>,
    data: Vec<f16>,
}

impl CropStore {
    /// Decodes every crop of `samples` (duplicates once); errors name the crop's file.
    pub fn load(
        set: &PoseSet,
        samples: &[SampleRef],
        input: &InputSpec,
        background: CropBackground,
        progress: &dyn Progress,
    ) -> Result<Self> {
        let mut unique: Vec<SampleRef> = samples.to_vec();
        unique.sort();
        unique.dedup();
        let len = 3 * (input.width as usize) * (input.height as usize);
        progress.stage("pose crops", unique.len() as u64);
        let chunks: Vec<Result<Vec<f16>>> = unique
            .par_chunks(64)
            .map(|chunk| {
                let mut out = Vec::with_capacity(chunk.len() * len);
                for s in chunk {
                    let r = set.record(*s);
                    let dir = &set.scenes[s.scene].dir;
                    out.extend(
                        read_sample_crop(dir, r.image_id, input, set.upright(*s), background)?
                            .into_iter()
                            .map(f16::from_f32),
                    );
                }
                progress.advance(chunk.len() as u64);
                Ok(out)
            })
            .collect();
        let mut data = Vec::with_capacity(unique.len() * len);
        for c in chunks {
            data.extend(c?);
        }
        let index = unique.iter().enumerate().map(|(i, s)| (*s, i)).collect();
        Ok(Self { len, index, data })
    }

    /// Values per crop.
    pub fn crop_len(&self) -> usize {
        self.len
    }

    /// The crops of `batch`, one after the other (f32); a sample not loaded is an error.
    pub fn batch(&self, batch: &[SampleRef]) -> Result<Vec<f32>> {
        let mut x = Vec::with_capacity(batch.len() * self.len);
        for s in batch {
            let i = *self.index.get(s).ok_or_else(|| {
                TrainError::invalid(
                    "pose crops",
                    format!("sample {} of scene {} was not loaded", s.index, s.scene),
                )
            })?;
            x.extend(
                self.data[i * self.len..(i + 1) * self.len]
                    .iter()
                    .map(|v| v.to_f32()),
            );
        }
        Ok(x)
    }
}

/// The feature graph in tract.
pub struct FeaturePlan {
    plan: std::sync::Arc<tract_onnx::prelude::TypedSimplePlan>,
    side: u32,
}

impl FeaturePlan {
    pub fn new(bytes: &[u8], side: u32) -> Result<Self> {
        let plan = crate::nets::parity::tract_plan(bytes)
            .map_err(|e| TrainError::within(std::path::Path::new("<feature graph>"), e))?;
        Ok(Self { plan, side })
    }

    /// The features of a crop's input tensor ([`read_sample_crop`]): values and `[C, H, W]`.
    pub fn run(&self, x: &[f32]) -> Result<(Vec<f32>, [usize; 3])> {
        use tract_onnx::prelude::*;
        let tract_err = |e: TractError| TrainError::invalid("feature graph", format!("{e:#}"));
        let s = self.side as usize;
        let t = tract_onnx::prelude::Tensor::from_shape(&[1, 3, s, s], x).map_err(tract_err)?;
        let out = self.plan.run(tvec!(TValue::from(t))).map_err(tract_err)?;
        let t = out[0].clone().into_tensor();
        let shape = t.shape().to_vec();
        if shape.len() != 4 {
            return Err(TrainError::invalid(
                "feature graph",
                format!("output shape {shape:?}"),
            ));
        }
        let values = t
            .try_as_plain_ram()
            .map_err(tract_err)?
            .as_slice::<f32>()
            .map_err(tract_err)?
            .to_vec();
        Ok((values, [shape[1], shape[2], shape[3]]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{GrayImage, Luma, Rgb, RgbImage};
    use kreisel_runtime::pose::{instance_upright, CropBuilder, CropWindow};

    /// The trainer turns its stored crops, the runtime turns while it samples the frame: with a
    /// crop sampled pixel for pixel the two are the same image, and the turn found from the
    /// crop's mask is the one found from the frame's instance.
    #[test]
    fn trainer_and_runtime_turn_crops_alike() {
        let (fw, fh) = (400u32, 360u32);
        let colour = RgbImage::from_fn(fw, fh, |x, y| {
            Rgb([
                (x % 251) as u8,
                (y % 241) as u8,
                ((x * 7 + y * 3) % 256) as u8,
            ])
        });
        // An L-shaped instance 1 near the middle, instance 2 beside it.
        let map: Vec<u32> = (0..fw * fh)
            .map(|k| {
                let (x, y) = (k % fw, k / fw);
                if (150..260).contains(&x) && (150..175).contains(&y)
                    || (150..175).contains(&x) && (175..230).contains(&y)
                {
                    1
                } else {
                    u32::from(x > 300) * 2
                }
            })
            .collect();
        let w = CropWindow {
            x0: 40.0,
            y0: 20.0,
            side: 320.0,
        };
        let mut b = CropBuilder::new();
        assert_eq!(b.build(&colour, &map, 1, w), 320);
        let crop = b.image.clone();
        let mask = GrayImage::from_fn(320, 320, |x, y| {
            Luma([u8::from(map[((y + 20) * fw + x + 40) as usize] == 1) * 255])
        });
        let turn = mask_upright(&mask);
        let frame_turn = instance_upright(&map, fw, 1, w);
        assert!((turn.angle - frame_turn.angle).abs() < 1e-9);
        assert!(
            turn.angle.abs() > 0.1,
            "the L is not upright: {}",
            turn.angle
        );
        b.build_upright(&colour, &map, 1, w, turn);
        assert_eq!(turn_crop(&crop, turn), b.image);
        // Flat crops: the pushed crop flattened outside the mask is the runtime's flat crop,
        // upright or not.
        let mut flat = CropBuilder::with_background(CropBackground::Flat);
        flat.build(&colour, &map, 1, w);
        let mut flattened = crop.clone();
        flatten_outside(&mut flattened, &mask);
        assert_eq!(flattened, flat.image);
        assert!(flat.image.pixels().any(|p| p.0 == FLAT_BACKGROUND));
        flat.build_upright(&colour, &map, 1, w, turn);
        assert_eq!(turn_crop(&flattened, turn), flat.image);
        // Turned upright, the mask's own orientation is about zero.
        let turned_mask = GrayImage::from_fn(320, 320, |x, y| {
            let (sx, sy) = turn.source_of(f64::from(x) + 0.5 - 160.0, f64::from(y) + 0.5 - 160.0);
            let (sx, sy) = ((sx + 160.0).floor(), (sy + 160.0).floor());
            let inside = (0.0..320.0).contains(&sx) && (0.0..320.0).contains(&sy);
            Luma([if inside {
                mask.get_pixel(sx as u32, sy as u32)[0]
            } else {
                0
            }])
        });
        assert!(mask_upright(&turned_mask).angle.abs() < 0.02);
    }
}
