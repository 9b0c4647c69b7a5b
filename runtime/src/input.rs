//! Frames from files: a colour PNG, a 16-bit depth PNG and a camera file, or a stop of a
//! capture folder (`kreisel_hal::capture`).
//!
//! The camera file (`CAMERA.json`) describes the colour camera the depth is registered to:
//!
//! ```json
//! { "fx": 615.0, "fy": 615.0, "cx": 320.0, "cy": 240.0,
//!   "width": 640, "height": 480, "depth_scale_m": 0.000125 }
//! ```
//!
//! `fx fy`: focal lengths in pixels; `cx cy`: principal point in pixels (origin at the top
//! left pixel's corner); `width height`: the image size they belong to; `depth_scale_m`:
//! metres per unit of `depth.png` (SR300: 1/8000). Unknown fields are refused (a typo would
//! otherwise pass unnoticed).

use crate::error::{Result, RuntimeError};
use image::{DynamicImage, ImageReader};
use kreisel_hal::capture::{CaptureFolder, StoredFrame};
use kreisel_hal::frame::{DepthImage, RgbdFrame};
use kreisel_hal::geometry::{Distortion, Intrinsics};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `CAMERA.json`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraFile {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
    pub depth_scale_m: f64,
}

impl CameraFile {
    /// Reads and checks `path`; errors name the file and the field.
    pub fn read(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).map_err(|e| RuntimeError::file("read", path, e))?;
        let camera: CameraFile = serde_json::from_str(&text)
            .map_err(|e| RuntimeError::bad_file(path, format!("not a camera file: {e}")))?;
        camera
            .intrinsics()
            .validate()
            .map_err(|e| RuntimeError::bad_file(path, e.to_string()))?;
        if !(camera.depth_scale_m.is_finite() && camera.depth_scale_m > 0.0) {
            return Err(RuntimeError::bad_file(
                path,
                format!(
                    "depth_scale_m {} must be a positive scale",
                    camera.depth_scale_m
                ),
            ));
        }
        Ok(camera)
    }

    /// As pinhole intrinsics (no distortion: the SR300's colour stream is rectified).
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            distortion: Distortion::default(),
        }
    }
}

fn open_image(path: &Path) -> Result<DynamicImage> {
    ImageReader::open(path)
        .map_err(|e| RuntimeError::file("open", path, e))?
        .with_guessed_format()
        .map_err(|e| RuntimeError::file("read", path, e))?
        .decode()
        .map_err(|e| RuntimeError::bad_file(path, format!("not a readable image: {e}")))
}

/// Reads a colour image (any 8-bit colour type is converted to RGB).
pub fn read_colour(path: &Path) -> Result<image::RgbImage> {
    match open_image(path)? {
        DynamicImage::ImageRgb8(i) => Ok(i),
        other @ (DynamicImage::ImageRgba8(_)
        | DynamicImage::ImageLuma8(_)
        | DynamicImage::ImageLumaA8(_)) => Ok(other.to_rgb8()),
        other => Err(RuntimeError::bad_file(
            path,
            format!(
                "colour must be 8-bit RGB, RGBA or grey, not {:?}",
                other.color()
            ),
        )),
    }
}

/// Reads a 16-bit depth PNG (an 8-bit one is refused: it cannot hold depth).
pub fn read_depth(path: &Path) -> Result<DepthImage> {
    match open_image(path)? {
        DynamicImage::ImageLuma16(i) => Ok(i),
        other => Err(RuntimeError::bad_file(
            path,
            format!(
                "depth must be a 16-bit single-channel image, not {:?}",
                other.color()
            ),
        )),
    }
}

/// A frame from a colour file, a depth file and a camera file; the three must agree on the
/// image size.
pub fn read_frame(rgb: &Path, depth: &Path, camera: &CameraFile) -> Result<RgbdFrame> {
    let colour = read_colour(rgb)?;
    let depth_img = read_depth(depth)?;
    if depth_img.dimensions() != colour.dimensions() {
        return Err(RuntimeError::bad_file(
            depth,
            format!(
                "{}×{}, but the colour image `{}` is {}×{} (depth must be registered to colour)",
                depth_img.width(),
                depth_img.height(),
                rgb.display(),
                colour.width(),
                colour.height()
            ),
        ));
    }
    if (camera.width, camera.height) != colour.dimensions() {
        return Err(RuntimeError::bad_file(
            rgb,
            format!(
                "{}×{}, but the camera file says {}×{}",
                colour.width(),
                colour.height(),
                camera.width,
                camera.height
            ),
        ));
    }
    Ok(RgbdFrame {
        frame_number: 0,
        colour,
        depth: depth_img,
        depth_scale_m: camera.depth_scale_m,
        intrinsics: camera.intrinsics(),
        device_time_ns: 0,
        host_time_ns: 0,
        truth: None,
    })
}

/// The RGB-D frame of one stop of a capture folder (its `rgb.png`, `depth.png`, the session's
/// SR300 intrinsics and depth scale).
pub fn capture_frame(folder: &CaptureFolder, stop: &StoredFrame) -> Result<RgbdFrame> {
    let colour = read_colour(&stop.dir.join("rgb.png"))?;
    let depth = read_depth(&stop.dir.join("depth.png"))?;
    Ok(RgbdFrame {
        frame_number: stop.record.rgbd.frame_number,
        colour,
        depth,
        depth_scale_m: folder.session.depth_scale_m,
        intrinsics: folder.session.rgbd.intrinsics,
        device_time_ns: stop.record.rgbd.device_time_ns,
        host_time_ns: stop.record.rgbd.host_time_ns,
        truth: None,
    })
}

/// A deterministic 640 × 480 frame for timing when no files are given (`kreisel-perceive
/// bench`, the latency bench): textured colour, a slanted depth plane with holes. The nets'
/// cost does not depend on the pixels; the instance stage does, so real frames measure it.
pub fn pattern_frame() -> RgbdFrame {
    let (w, h) = (640, 480);
    let colour = image::RgbImage::from_fn(w, h, |x, y| {
        let v = (x * 7 + y * 13) ^ (x * y / 5);
        image::Rgb([
            (v % 256) as u8,
            ((v / 3) % 256) as u8,
            ((x + y) % 256) as u8,
        ])
    });
    let depth = kreisel_hal::frame::DepthImage::from_fn(w, h, |x, y| {
        image::Luma([if (x * 31 + y * 17) % 97 == 0 {
            0
        } else {
            6400 + y as u16 * 4
        }])
    });
    RgbdFrame {
        frame_number: 0,
        colour,
        depth,
        depth_scale_m: 1.0 / 8000.0,
        intrinsics: kreisel_hal::geometry::Intrinsics::from_hfov(w, h, 68f64.to_radians()),
        device_time_ns: 0,
        host_time_ns: 0,
        truth: None,
    }
}
