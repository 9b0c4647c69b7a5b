//! What the cameras deliver.

use crate::clock::TimeNs;
use crate::geometry::{Intrinsics, Pose};
use image::{GrayImage, ImageBuffer, Luma, RgbImage};
use std::sync::Arc;

/// A 16-bit depth image; multiply by the frame's `depth_scale_m` for metres. 0 means no depth.
pub type DepthImage = ImageBuffer<Luma<u16>, Vec<u16>>;

/// One frame of an RGB-D camera, depth registered to colour (same intrinsics, same pixels).
#[derive(Debug, Clone)]
pub struct RgbdFrame {
    /// The device's frame counter (gaps mean dropped frames).
    pub frame_number: u64,
    pub colour: RgbImage,
    pub depth: DepthImage,
    /// Metres per depth unit (SR300: 1/8000 m at its default depth units).
    pub depth_scale_m: f64,
    pub intrinsics: Intrinsics,
    /// Exposure time on the device's own clock.
    pub device_time_ns: TimeNs,
    /// Exposure time on the host clock (the camera driver's mapping of the device clock,
    /// librealsense's "global time"); what timestamp matching uses.
    pub host_time_ns: TimeNs,
    /// Ground truth, filled only by simulated devices. A real rig has none; the capture session
    /// writes it apart from what a real rig records.
    pub truth: Option<Arc<FrameTruth>>,
}

/// One still from the DSLR, as downloaded.
#[derive(Debug, Clone)]
pub struct StillFrame {
    /// The file as the camera wrote it (JPEG).
    pub jpeg: Vec<u8>,
    /// The camera's file name (`DSC_0001.JPG`).
    pub file_name: String,
    pub width: u32,
    pub height: u32,
    /// Nominal intrinsics at the delivered resolution (the calibration refines them).
    pub intrinsics: Intrinsics,
    /// Exposure time on the camera's own clock (from the capture event / EXIF), if known.
    pub device_time_ns: Option<TimeNs>,
    /// Host time when the trigger was sent.
    pub host_trigger_ns: TimeNs,
    /// Host time when the download finished.
    pub host_downloaded_ns: TimeNs,
    /// Estimated exposure time on the host clock: trigger time plus the camera's nominal
    /// shutter lag. What timestamp matching uses.
    pub host_time_ns: TimeNs,
    /// Ground truth, filled only by simulated devices.
    pub truth: Option<Arc<FrameTruth>>,
}

/// Exact ground truth for a simulated frame.
#[derive(Debug, Clone)]
pub struct FrameTruth {
    /// The pose of the object in this camera's frame, if an object is on the turntable.
    pub camera_from_object: Option<Pose>,
    /// The pose of the turntable base (fixed frame at the turntable centre) in this camera.
    pub camera_from_base: Pose,
    /// The angle the turntable had at exposure (radians), as the firmware really reached it.
    pub turntable_angle_rad: f64,
    /// 255 where the object is visible, 0 elsewhere.
    pub mask: GrayImage,
    /// Per-pixel label: 0 background, 1 object, 2 turntable, 3 tag board, 4 backdrop.
    pub labels: GrayImage,
}
