//! AprilTag 36h11 detection through the AprilTag C library (`apriltag` crate 0.4, which
//! compiles the library's bundled source: see `.cargo/config.toml`; Debian's libapriltag 3.3
//! cannot be linked by the crate, some symbols it needs being unexported).
//!
//! Why a wrapper: the library's detector is expensive to create (it builds the family's
//! decoding table), so [`TagDetector`] keeps one for a whole calibration run; detections come
//! back as plain data in the project's pixel convention (origin at the top-left corner of the
//! top-left pixel, pixel centres at `i + 0.5`) with weak decodes filtered out.
//!
//! Corner order: the library's, `corners_px[0..4]` = the tag's bottom-left, bottom-right,
//! top-right, top-left corner (the tag upright as printed), which appears counter-clockwise in
//! the image (y down). These correspond one to one to the board corners of
//! [`super::tag_corners_board`].

use apriltag::{Detector, DetectorBuilder, Family, Image};
use kreisel_hal::error::{HalError, Result};

/// Offset added to the library's pixel coordinates to reach the project's convention.
///
/// AprilTag 3 samples pixel `(x, y)` at `(x + 0.5, y + 0.5)` (`value_for_pixel`, the
/// decimation correction `(p − 0.5)·d + 0.5`), which is already the project's convention; the
/// test `corners_match_the_rendered_tag_to_subpixel` measures it on rendered tags.
pub const LIBRARY_TO_PROJECT_PX: f64 = 0.0;

/// One detected tag.
#[derive(Debug, Clone, PartialEq)]
pub struct TagDetection {
    /// Tag id in the 36h11 family.
    pub id: u32,
    /// Corners in pixels (project convention), in the library's order (see the module docs).
    pub corners_px: [[f64; 2]; 4],
    /// The tag centre (the homography's image of the tag centre) in pixels.
    pub centre_px: [f64; 2],
    /// Number of bits corrected while decoding (0 is a perfect decode).
    pub hamming: u32,
    /// The library's decode confidence: mean difference between the bit intensities and the
    /// decision threshold (grey levels; well-lit tags give 50–200).
    pub decision_margin: f64,
}

/// Settings of the detector.
///
/// The defaults favour precision (calibration runs once): on rendered 640×480 frames with
/// σ = 3 grey-level noise, `quad_sigma` 0.8 gave 0.10 px corner RMS at ~23 ms a frame, against
/// 0.12 px and ~53 ms without the blur (noise makes many quad candidates); `quad_decimate` 2.0
/// with the blur ran in ~8 ms at 0.13 px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectorConfig {
    /// Quad detection on an image decimated by this factor (1.0: full resolution, most
    /// precise; 2.0: about 3× faster, corners are still refined at full resolution).
    pub quad_decimate: f32,
    /// Gaussian blur (pixels) before quad detection; 0 for clean images, ~0.8 for noisy ones.
    pub quad_sigma: f32,
    /// Snap quad edges to strong gradients at full resolution (recommended).
    pub refine_edges: bool,
    /// Threads the library may use.
    pub threads: u8,
    /// Detections with more corrected bits than this are dropped (also the number of bits the
    /// decoder tries to correct).
    pub max_hamming: u32,
    /// Detections with a smaller decision margin are dropped.
    pub min_decision_margin: f64,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        DetectorConfig {
            quad_decimate: 1.0,
            quad_sigma: 0.8,
            refine_edges: true,
            threads: 1,
            max_hamming: 1,
            min_decision_margin: 25.0,
        }
    }
}

/// A reusable AprilTag 36h11 detector (creating one per frame is slow).
#[derive(Debug)]
pub struct TagDetector {
    detector: Detector,
    config: DetectorConfig,
    buffer: Option<Image>,
}

impl TagDetector {
    /// A detector with the given settings; errors name the bad setting.
    pub fn new(config: DetectorConfig) -> Result<Self> {
        if !(config.quad_decimate.is_finite() && config.quad_decimate >= 1.0) {
            return Err(HalError::invalid(
                "detector.quad_decimate",
                format!("{} must be ≥ 1", config.quad_decimate),
            ));
        }
        if !(config.quad_sigma.is_finite() && config.quad_sigma >= 0.0) {
            return Err(HalError::invalid(
                "detector.quad_sigma",
                format!("{} must be ≥ 0", config.quad_sigma),
            ));
        }
        if config.max_hamming > 3 {
            return Err(HalError::invalid(
                "detector.max_hamming",
                format!(
                    "{} > 3 (the decoder's table for more bits needs gigabytes)",
                    config.max_hamming
                ),
            ));
        }
        if !config.min_decision_margin.is_finite() {
            return Err(HalError::invalid(
                "detector.min_decision_margin",
                "not finite",
            ));
        }
        let mut detector = DetectorBuilder::new()
            .add_family_bits(Family::tag_36h11(), config.max_hamming as usize)
            .build()
            .map_err(|e| HalError::invalid("detector", e.to_string()))?;
        detector.set_decimation(config.quad_decimate);
        detector.set_sigma(config.quad_sigma);
        detector.set_refine_edges(config.refine_edges);
        detector.set_thread_number(config.threads.max(1));
        Ok(TagDetector {
            detector,
            config,
            buffer: None,
        })
    }

    /// The settings this detector runs with.
    pub fn config(&self) -> &DetectorConfig {
        &self.config
    }

    /// Detects tags in a grey image; returns them sorted by id (duplicates of one id, e.g. a
    /// reflection, are all returned: the caller decides).
    pub fn detect(&mut self, image: &image::GrayImage) -> Result<Vec<TagDetection>> {
        let (w, h) = (image.width() as usize, image.height() as usize);
        if w < 16 || h < 16 {
            return Err(HalError::invalid(
                "detect_tags.image",
                format!("{w}×{h} is too small for tag detection"),
            ));
        }
        let reuse = matches!(&self.buffer, Some(b) if b.width() == w && b.height() == h);
        if !reuse {
            self.buffer = Some(
                Image::zeros_with_alignment(w, h, apriltag::image_buf::DEFAULT_ALIGNMENT_U8)
                    .map_err(|e| HalError::invalid("detect_tags.image", e.to_string()))?,
            );
        }
        let Some(buffer) = self.buffer.as_mut() else {
            return Err(HalError::invalid("detect_tags.image", "no buffer"));
        };
        let stride = buffer.stride();
        let dst = buffer.as_slice_mut();
        for (y, row) in image.as_raw().chunks_exact(w).enumerate() {
            dst[y * stride..y * stride + w].copy_from_slice(row);
        }
        let mut out: Vec<TagDetection> = self
            .detector
            .detect(buffer)
            .into_iter()
            .filter(|d| {
                d.hamming() as u32 <= self.config.max_hamming
                    && f64::from(d.decision_margin()) >= self.config.min_decision_margin
            })
            .map(|d| {
                let o = LIBRARY_TO_PROJECT_PX;
                let c = d.center();
                TagDetection {
                    id: d.id() as u32,
                    corners_px: d.corners().map(|[x, y]| [x + o, y + o]),
                    centre_px: [c[0] + o, c[1] + o],
                    hamming: d.hamming() as u32,
                    decision_margin: f64::from(d.decision_margin()),
                }
            })
            .filter(|d| d.corners_px.iter().flatten().all(|v| v.is_finite()))
            .collect();
        out.sort_by_key(|d| d.id);
        Ok(out)
    }
}

/// Detects AprilTag 36h11 tags with the default settings. Creates a detector per call: for
/// many frames keep a [`TagDetector`] instead.
pub fn detect_tags(image: &image::GrayImage) -> Result<Vec<TagDetection>> {
    TagDetector::new(DetectorConfig::default())?.detect(image)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::synthetic::{render_board_view, tag36h11_module};
    use crate::calibration::{tag_corners_board, Board};
    use kreisel_hal::geometry::{look_at, Intrinsics};
    use nalgebra::{Point3, Vector3};
    use std::collections::BTreeMap;

    #[test]
    fn rendered_codes_match_the_library_family() {
        // Decoding our rendering of every board id back to the same id proves the codes and
        // the bit layout were transcribed right (a wrong bit would give another id or none).
        let intr = Intrinsics::from_hfov(400, 400, 50f64.to_radians());
        let mut det = TagDetector::new(DetectorConfig::default()).unwrap();
        for id in 0..9u32 {
            let tags = BTreeMap::from([(id, tag_corners_board(0.1, [0.0, 0.0], 0.3))]);
            let board = Board::new(tags).unwrap();
            let cam = look_at(
                &Point3::new(0.02, -0.05, 0.3),
                &Point3::origin(),
                &Vector3::y(),
            );
            let img = render_board_view(&intr, &cam, &board, 3).unwrap();
            let found = det.detect(&img).unwrap();
            assert_eq!(found.len(), 1, "id {id}: {found:?}");
            assert_eq!(found[0].id, id);
            assert_eq!(found[0].hamming, 0);
        }
        // The white quiet zone surrounds the black border.
        assert_eq!(tag36h11_module(0, 0, 0), Some(true));
        assert_eq!(tag36h11_module(0, 1, 1), Some(false));
        assert_eq!(tag36h11_module(99, 1, 1), None);
    }

    #[test]
    fn corners_match_the_rendered_tag_to_subpixel() {
        let intr = Intrinsics::from_hfov(640, 480, 60f64.to_radians());
        let mut det = TagDetector::new(DetectorConfig::default()).unwrap();
        let mut worst: f64 = 0.0;
        let mut mean = [0.0; 2];
        let mut n = 0.0;
        for (k, eye) in [
            Point3::new(0.03, -0.25, 0.35),
            Point3::new(-0.2, 0.1, 0.4),
            Point3::new(0.15, 0.2, 0.3),
        ]
        .iter()
        .enumerate()
        {
            let tags = BTreeMap::from([
                (3u32, tag_corners_board(0.08, [-0.06, 0.0], 0.4 * k as f64)),
                (7u32, tag_corners_board(0.06, [0.07, 0.03], -0.9)),
            ]);
            let board = Board::new(tags).unwrap();
            let cam = look_at(eye, &Point3::new(0.0, 0.01, 0.0), &Vector3::z());
            let img = render_board_view(&intr, &cam, &board, 4).unwrap();
            let found = det.detect(&img).unwrap();
            assert_eq!(
                found.iter().map(|d| d.id).collect::<Vec<_>>(),
                vec![3, 7],
                "view {k}"
            );
            for d in &found {
                let corners = board.corners(d.id).unwrap();
                for (c, px) in corners.iter().zip(&d.corners_px) {
                    let (u, v) = intr
                        .project(&(cam * Point3::new(c[0], c[1], c[2])))
                        .unwrap();
                    let (du, dv) = (px[0] - u, px[1] - v);
                    mean[0] += du;
                    mean[1] += dv;
                    n += 1.0;
                    worst = worst.max(du.hypot(dv));
                }
            }
        }
        let bias = [mean[0] / n, mean[1] / n];
        eprintln!(
            "corner error: worst {worst:.3} px, mean offset ({:.3}, {:.3}) px",
            bias[0], bias[1]
        );
        assert!(worst < 0.2, "worst corner error {worst} px");
        // A half-pixel convention mismatch would show up as a ±0.5 px mean offset.
        assert!(
            bias[0].abs() < 0.08 && bias[1].abs() < 0.08,
            "bias {bias:?}"
        );
    }

    #[test]
    fn bad_settings_and_images_are_errors() {
        let bad = DetectorConfig {
            quad_decimate: 0.5,
            ..DetectorConfig::default()
        };
        assert!(TagDetector::new(bad)
            .unwrap_err()
            .to_string()
            .contains("quad_decimate"));
        let tiny = image::GrayImage::new(4, 4);
        assert!(detect_tags(&tiny).is_err());
        // An empty image has no tags.
        let blank = image::GrayImage::from_pixel(64, 48, image::Luma([128]));
        assert!(detect_tags(&blank).unwrap().is_empty());
    }
}
