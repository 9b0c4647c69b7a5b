//! Synthetic training data from object models (thesis 3.1.4, 7.1.2–7.1.7): segmentation scenes
//! and pose samples, deterministic from a seed, with exact labels.
//!
//! # The dataset folder
//!
//! ```text
//! DIR/
//!   summary.json            counts per class and per split, the options ([`Summary`]);
//!                           written last: a folder without it is incomplete
//!   classes.json            the class list (kreisel_models::classes::ClassList), id 0 background
//!   timings.json            wall time and throughput of each stage (not part of the data:
//!                           everything else is the same bytes for the same seed)
//!   splits.json             which captured view of which class is train / val ([`SplitRecord`])
//!   seg_contact_sheet.png   segmentation scenes with their labels, for a person to look at
//!   pose_contact_sheet.png  pose samples with their ground truth drawn on them
//!   seg/{train,val}/
//!     rgb/NNNNNN.png        the scene, width × height (default 320 × 240: a whole SR300 frame
//!                           at the segmentation net's input, objects at the size it sees
//!                           them on the robot), 8-bit RGB
//!     labels/NNNNNN.png     class id per pixel (8-bit; 0 background, distractors and clutter)
//!     instances/NNNNNN.png  pasted instance per pixel (8-bit; 0 none, k = instances[k-1] in
//!                           the scene JSON)
//!     depth/NNNNNN.png      16-bit depth, × depth_scale_m = metres (only where the background
//!                           has depth: the simulator's bin scenes)
//!     scenes/NNNNNN.json    background, every pasted instance with its transform, jitter,
//!                           blending, visible pixels ([`seg::SegSceneRecord`])
//!   pose/                   a BOP dataset (bop.felk.cvut.cz format) of the pose samples:
//!     camera.json           the source camera
//!     models/models_info.json, models/obj_NNNNNN.ply   per class (mm, the model's cloud)
//!     {train,val}/NNNNNN/   one BOP scene per class (scene id = class id)
//!       rgb/NNNNNN.png      the crop, pose_size × pose_size, non-object pixels pushed to red
//!       mask/NNNNNN_000000.png, mask_visib/NNNNNN_000000.png   object mask without / with the
//!                           synthetic occlusion
//!       scene_gt.json, scene_camera.json (cam_K of the crop), scene_gt_info.json
//!       samples.json        the thesis's ground truth per image: origin pixel in the crop (px
//!                           and [-1, 1]), unit quaternion (canonicalised over the symmetry),
//!                           in-plane angle, source view, occlusion fraction ([`pose::PoseSampleRecord`])
//! ```
//!
//! With `pose.rendered_views` > 0 ([`rendered`]), each class's training scene also holds samples
//! of views rendered from its object model's cloud (source view `render_NNNN` in `samples.json`,
//! ids after the captured views'); with `pose.bin_views` > 0 ([`bin_views`]) also samples of
//! views cut from simulated heaps of the object models (source view `bin_NNNN`, after the
//! rendered ones); the validation scenes stay captured views only.
//!
//! The split is by captured view, never by sample: every sample made from a view lands in that
//! view's split, so validation views are unseen in training (segmentation scenes of the
//! validation split paste only validation views).
//!
//! Every random choice comes from a generator seeded by `(seed, stream, index)` ([`sample_rng`]),
//! so output does not depend on thread scheduling: the same seed gives the same bytes.

pub mod background;
pub mod bin_views;
pub mod bop;
pub mod pose;
pub mod rendered;
pub mod run;
pub mod seg;
pub mod sheet;
pub mod source;
pub mod surfels;
pub mod warp;

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

/// Version of the dataset folder format (2: segmentation scenes are `width × height`, scene
/// records have `width_px` / `height_px` instead of `size_px`).
pub const SYNTH_FORMAT_VERSION: u32 = 2;

/// Train or validation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Val,
}

impl Split {
    pub const ALL: [Split; 2] = [Split::Train, Split::Val];

    /// The folder name (`train`, `val`).
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
        }
    }
}

/// Whether a pose sample's view (`PoseSampleRecord::view`) is a captured one (`seq_SS_stop_MMM`,
/// the object model's views) rather than one rendered from the model
/// ([`rendered::rendered_view_name`]) or cut from a heap ([`bin_views::bin_view_name`]).
pub fn is_captured_view(view: &str) -> bool {
    view.starts_with("seq_")
}

/// Random streams: each kind of sample draws from its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    Split = 1,
    Backgrounds = 2,
    Distractors = 3,
    SegTrain = 4,
    SegVal = 5,
    Pose = 6,
    Rendered = 7,
    BinViews = 8,
}

/// The generator of sample `index` of `stream` under `seed`.
pub fn sample_rng(seed: u64, stream: Stream, index: u64) -> Pcg64Mcg {
    // SplitMix64 finaliser over the three words: nearby seeds and indices give unrelated streams.
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((stream as u64).wrapping_mul(0xD1B5_4A32_D192_ED03))
        .wrapping_add(index.wrapping_mul(0xC2B2_AE3D_27D4_EB4F));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    Pcg64Mcg::seed_from_u64(z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn sample_generators_are_reproducible_and_distinct() {
        let a: u64 = sample_rng(7, Stream::Pose, 3).random();
        let b: u64 = sample_rng(7, Stream::Pose, 3).random();
        let c: u64 = sample_rng(7, Stream::Pose, 4).random();
        let d: u64 = sample_rng(8, Stream::Pose, 3).random();
        let e: u64 = sample_rng(7, Stream::SegTrain, 3).random();
        assert_eq!(a, b);
        assert!(a != c && a != d && a != e);
    }
}
