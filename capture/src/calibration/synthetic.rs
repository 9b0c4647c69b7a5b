//! Synthetic tag images and ideal detections with known geometry.
//!
//! Why: the detector, the pose solver and the axis fit are only trustworthy if they are checked
//! against images whose true corners are known to far below a pixel. [`render_board_view`]
//! ray-casts every (super-sampled) pixel onto the board plane, so lens distortion and
//! perspective are exact and edges are area-averaged like a real sensor's; the
//! [`ideal_detections`] are the exact projections of the same corners.
//!
//! The tag patterns are the simulator's ([`kreisel_hal::board`], transcribed from the
//! AprilTag library's `tag36h11.c`); the detector test decodes them back to their ids.

use super::detect::TagDetection;
use super::Board;
use kreisel_hal::error::{HalError, Result};
use kreisel_hal::geometry::{Intrinsics, Pose};
use nalgebra::{Point3, Vector3};

/// Modules across a tag36h11 including the one-module white quiet zone (`total_width`).
pub const TAG36H11_TOTAL_MODULES: u32 = kreisel_hal::board::TOTAL_WIDTH_CELLS;
/// Modules across the black square whose corners are the tag corners (`width_at_border`).
pub const TAG36H11_BORDER_MODULES: u32 = kreisel_hal::board::WIDTH_AT_BORDER_CELLS;

/// Whether module `(col, row)` of tag `id` is white, counted in the 10 × 10 grid of the upright
/// tag (col right, row down, the quiet zone included); `None` for an id outside the code table
/// of [`kreisel_hal::board`] or a module outside the grid.
pub fn tag36h11_module(id: u32, col: u32, row: u32) -> Option<bool> {
    let cells = kreisel_hal::board::tag_cells(id)?;
    cells.get(row as usize)?.get(col as usize).copied()
}

/// Grey level of the board paper, the tag's white and black modules, and rays that miss the
/// board (looking away from it).
const PAPER: f64 = 225.0;
const WHITE: f64 = 240.0;
const BLACK: f64 = 25.0;
const SKY: f64 = 90.0;

/// Maps a board point to module coordinates of a tag (continuous, `[0, 10)` inside the tag
/// with the quiet zone), from the tag's corners (an affine map: the tags are parallelograms).
struct TagMap {
    id: u32,
    origin: [f64; 2],
    inv: [[f64; 2]; 2],
    /// Bounding circle (centre, squared radius) for a cheap rejection test.
    centre: [f64; 2],
    radius2: f64,
}

impl TagMap {
    fn new(id: u32, c: &[[f64; 3]; 4]) -> Option<Self> {
        // corner 3 = top-left = module (1, 1); corner 2 = top-right = (9, 1);
        // corner 0 = bottom-left = (1, 9).
        let b = TAG36H11_BORDER_MODULES as f64;
        let ex = [(c[2][0] - c[3][0]) / b, (c[2][1] - c[3][1]) / b];
        let ey = [(c[0][0] - c[3][0]) / b, (c[0][1] - c[3][1]) / b];
        let det = ex[0] * ey[1] - ex[1] * ey[0];
        if det.abs() < 1e-18 {
            return None;
        }
        let origin = [c[3][0] - ex[0] - ey[0], c[3][1] - ex[1] - ey[1]];
        let n = TAG36H11_TOTAL_MODULES as f64;
        let centre = [
            origin[0] + (ex[0] + ey[0]) * n / 2.0,
            origin[1] + (ex[1] + ey[1]) * n / 2.0,
        ];
        let radius2 = [[0.0, 0.0], [n, 0.0], [0.0, n], [n, n]]
            .iter()
            .map(|[a, b]| {
                let x = origin[0] + ex[0] * a + ey[0] * b - centre[0];
                let y = origin[1] + ex[1] * a + ey[1] * b - centre[1];
                x * x + y * y
            })
            .fold(0.0, f64::max);
        Some(TagMap {
            id,
            origin,
            inv: [[ey[1] / det, -ey[0] / det], [-ex[1] / det, ex[0] / det]],
            centre,
            radius2,
        })
    }

    fn intensity(&self, x: f64, y: f64) -> Option<f64> {
        let (cx, cy) = (x - self.centre[0], y - self.centre[1]);
        if cx * cx + cy * cy > self.radius2 {
            return None;
        }
        let (dx, dy) = (x - self.origin[0], y - self.origin[1]);
        let mx = self.inv[0][0] * dx + self.inv[0][1] * dy;
        let my = self.inv[1][0] * dx + self.inv[1][1] * dy;
        let n = TAG36H11_TOTAL_MODULES as f64;
        if !(0.0..n).contains(&mx) || !(0.0..n).contains(&my) {
            return None;
        }
        let white = tag36h11_module(self.id, mx as u32, my as u32)?;
        Some(if white { WHITE } else { BLACK })
    }
}

/// Renders what a camera at `camera_from_board` sees of the board: the tags on white paper
/// filling the whole plane `z = 0`, `supersample²` rays per pixel averaged (box filter),
/// distortion applied exactly. Errors for a tag id that is not carried here (ids 0..=8) or a
/// `supersample` of 0 or above 8.
pub fn render_board_view(
    intrinsics: &Intrinsics,
    camera_from_board: &Pose,
    board: &Board,
    supersample: u32,
) -> Result<image::GrayImage> {
    intrinsics.validate()?;
    if !(1..=8).contains(&supersample) {
        return Err(HalError::invalid(
            "render_board_view.supersample",
            format!("{supersample} is not in 1..=8"),
        ));
    }
    let mut maps = Vec::new();
    for (&id, corners) in board.tags() {
        if kreisel_hal::board::TAG36H11_CODES
            .get(id as usize)
            .is_none()
        {
            return Err(HalError::invalid(
                format!("render_board_view.board.tags[{id}]"),
                "only tag36h11 ids 0..=8 can be rendered",
            ));
        }
        maps.push(TagMap::new(id, corners).ok_or_else(|| {
            HalError::invalid(
                format!("render_board_view.board.tags[{id}]"),
                "degenerate tag",
            )
        })?);
    }
    let board_from_camera = camera_from_board.inverse();
    let eye = board_from_camera * Point3::origin();
    let s = supersample as f64;
    let (w, h) = (intrinsics.width, intrinsics.height);
    let mut out = image::GrayImage::new(w, h);
    for j in 0..h {
        for i in 0..w {
            let mut sum = 0.0;
            for b in 0..supersample {
                for a in 0..supersample {
                    let u = i as f64 + (a as f64 + 0.5) / s;
                    let v = j as f64 + (b as f64 + 0.5) / s;
                    let dir: Vector3<f64> = board_from_camera
                        .rotation
                        .transform_vector(&intrinsics.backproject(u, v, 1.0).coords);
                    sum += if dir.z.abs() < 1e-12 || -eye.z / dir.z <= 0.0 {
                        SKY
                    } else {
                        let t = -eye.z / dir.z;
                        let (x, y) = (eye.x + t * dir.x, eye.y + t * dir.y);
                        maps.iter().find_map(|m| m.intensity(x, y)).unwrap_or(PAPER)
                    };
                }
            }
            let value = (sum / (s * s)).round().clamp(0.0, 255.0) as u8;
            out.put_pixel(i, j, image::Luma([value]));
        }
    }
    Ok(out)
}

/// The detections a perfect detector would return: every tag whose four corners project in
/// front of the camera and inside the image, corners exactly projected, sorted by id.
pub fn ideal_detections(
    intrinsics: &Intrinsics,
    camera_from_board: &Pose,
    board: &Board,
) -> Vec<TagDetection> {
    let mut out = Vec::new();
    'tags: for (&id, corners) in board.tags() {
        let mut px = [[0.0; 2]; 4];
        for (k, c) in corners.iter().enumerate() {
            let p = camera_from_board * Point3::new(c[0], c[1], c[2]);
            match intrinsics.project(&p) {
                Some((u, v)) if intrinsics.contains(u, v) => px[k] = [u, v],
                _ => continue 'tags,
            }
        }
        let centre = [
            px.iter().map(|p| p[0]).sum::<f64>() / 4.0,
            px.iter().map(|p| p[1]).sum::<f64>() / 4.0,
        ];
        out.push(TagDetection {
            id,
            corners_px: px,
            centre_px: centre,
            hamming: 0,
            decision_margin: 100.0,
        });
    }
    out
}
