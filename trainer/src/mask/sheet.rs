//! The contact sheet of one frame under several thresholds (thesis figure 3.2): the frame, the
//! colour difference, the masks at a range of thresholds, and the chosen result, each labelled
//! with its threshold, so an operator can see whether the automatic choice is sane.

use super::morph::OBJECT;
use crate::error::Result;
use image::{imageops, GrayImage, Rgb, RgbImage};
use kreisel_hal::draw;
use kreisel_hal::fsutil::write_png_atomic;
use std::path::Path;

/// Multiples of the chosen threshold shown on a sheet.
pub const SHEET_FACTORS: [f32; 5] = [0.25, 0.5, 1.0, 2.0, 4.0];

/// Composes a sheet: tiles of `frame`, `difference` (×4 brightness), then one per
/// `(threshold, mask)` with the mask tinted over the frame and its threshold written in the
/// corner, the one at `chosen` framed green; the last tile is the chosen mask alone.
/// Tiles are the frame scaled to `tile_width` pixels wide, four per row.
pub fn contact_sheet(
    frame: &RgbImage,
    difference: &GrayImage,
    masks: &[(f32, GrayImage)],
    chosen: usize,
    tile_width: u32,
) -> RgbImage {
    let tw = tile_width.max(16);
    let th = ((frame.height() as u64 * tw as u64) / frame.width().max(1) as u64).max(1) as u32;
    let mut tiles: Vec<RgbImage> = Vec::new();
    tiles.push(frame.clone());
    let mut diff = RgbImage::new(difference.width(), difference.height());
    for (o, d) in diff.pixels_mut().zip(difference.pixels()) {
        let v = (d[0] as u32 * 4).min(255) as u8;
        *o = Rgb([v, v, v]);
    }
    tiles.push(diff);
    for (t, m) in masks {
        let mut tile = frame.clone();
        for (p, q) in tile.pixels_mut().zip(m.pixels()) {
            if q[0] == OBJECT {
                p[0] = ((p[0] as u16 + 255) / 2) as u8;
                p[1] /= 2;
                p[2] /= 2;
            } else {
                for c in &mut p.0 {
                    *c /= 3;
                }
            }
        }
        tiles.push(tile);
        let _ = t;
    }
    if let Some((_, m)) = masks.get(chosen) {
        let mut tile = RgbImage::new(m.width(), m.height());
        for (p, q) in tile.pixels_mut().zip(m.pixels()) {
            *p = Rgb([q[0], q[0], q[0]]);
        }
        tiles.push(tile);
    }
    let cols = 4u32;
    let rows = (tiles.len() as u32).div_ceil(cols);
    let gap = 4u32;
    let mut sheet = RgbImage::from_pixel(
        cols * (tw + gap) + gap,
        rows * (th + gap) + gap,
        Rgb([32, 32, 32]),
    );
    for (i, tile) in tiles.iter().enumerate() {
        let small = imageops::resize(tile, tw, th, imageops::FilterType::Triangle);
        let (x, y) = (
            gap + (i as u32 % cols) * (tw + gap),
            gap + (i as u32 / cols) * (th + gap),
        );
        imageops::overlay(&mut sheet, &small, x as i64, y as i64);
        let mask_index = i.checked_sub(2);
        if let Some((t, _)) = mask_index.and_then(|j| masks.get(j)) {
            draw::label(
                &mut sheet,
                i64::from(x) + 4,
                i64::from(y) + 4,
                &format!("{t:.1}"),
                [255, 230, 0],
                [0, 0, 0],
                2,
            );
            if mask_index == Some(chosen) {
                frame_rect(&mut sheet, x, y, tw, th, Rgb([0, 220, 0]));
            }
        }
    }
    sheet
}

/// Writes a sheet atomically as PNG.
pub fn write_contact_sheet(path: &Path, sheet: &RgbImage) -> Result<()> {
    Ok(write_png_atomic(path, sheet)?)
}

fn frame_rect(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, c: Rgb<u8>) {
    for k in 0..3u32 {
        for i in 0..w {
            for yy in [y + k, (y + h).saturating_sub(1 + k)] {
                if x + i < img.width() && yy < img.height() {
                    img.put_pixel(x + i, yy, c);
                }
            }
        }
        for j in 0..h {
            for xx in [x + k, (x + w).saturating_sub(1 + k)] {
                if xx < img.width() && y + j < img.height() {
                    img.put_pixel(xx, y + j, c);
                }
            }
        }
    }
}
