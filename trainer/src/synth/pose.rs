//! Pose samples (thesis 3.1.4 fig. 3.5, ch. 5, 7.1.2–7.1.7).

use super::Split;
use image::{GrayImage, RgbImage};
use kreisel_hal::geometry::PoseRecord;
use serde::{Deserialize, Serialize};

/// One pose sample's ground truth (an entry of `samples.json`; also the source of the BOP
/// files).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseSampleRecord {
    /// Image id within its BOP scene (the class's samples of one split, numbered from 0).
    pub image_id: u32,
    pub class_id: u8,
    pub object: String,
    pub split: Split,
    /// The captured view it was made from (`seq_SS_stop_MMM`).
    pub view: String,
    /// Which of the view's K in-plane rotations.
    pub rotation_index: u32,
    /// The in-plane rotation about the camera's optical axis (right-handed about +z), degrees.
    pub in_plane_deg: f64,
    /// The square window of the rotated camera image the crop covers: top-left corner and side
    /// in camera pixels.
    pub window_px: [f64; 3],
    /// Side of the written image, pixels.
    pub size_px: u32,
    /// The object origin in the written image, pixels (pixel-corner origin).
    pub origin_px: [f64; 2],
    /// The same in `[-1, 1]` (kreisel_models::pose::xy_to_unit).
    pub origin_unit: [f64; 2],
    /// The rotation target: `camera_from_object`'s rotation canonicalised over the object's
    /// symmetry, `(w, x, y, z)`, `w ≥ 0`.
    pub quaternion_wxyz: [f64; 4],
    /// The true pose of the object in the crop's camera (before canonicalisation), metres.
    pub camera_from_object: PoseRecord,
    /// Intrinsics of the written image (the camera's, rotated, shifted and scaled), row-major.
    pub cam_k: [f64; 9],
    /// Fraction of the object's pixels hidden by the synthetic occluder (0 without one).
    pub occlusion: f64,
    /// The occluder rectangle `[x, y, w, h]` in the written image, pixels.
    pub occluder_px: Option<[u32; 4]>,
    /// Object pixels in the written image without / with the occlusion.
    pub px_count_all: u32,
    pub px_count_visib: u32,
    /// Boxes `[x, y, w, h]` of the object's mask without / with the occlusion (BOP's bbox_obj,
    /// bbox_visib; `[-1, -1, -1, -1]` when empty).
    pub bbox_obj: [i32; 4],
    pub bbox_visib: [i32; 4],
    /// The background the crop was laid on.
    pub background: String,
}

/// A pose sample: the image, the masks, the ground truth.
#[derive(Debug, Clone)]
pub struct PoseSample {
    /// The crop, non-object pixels pushed towards red.
    pub rgb: RgbImage,
    /// The object's mask without the occlusion (255 on the object).
    pub mask: GrayImage,
    /// The visible part.
    pub mask_visib: GrayImage,
    pub record: PoseSampleRecord,
}
