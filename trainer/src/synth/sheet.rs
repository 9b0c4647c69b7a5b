//! Contact sheets of a dataset, for a person to look at: segmentation scenes beside their
//! colour-coded labels, and pose samples with their ground truth drawn on them (the origin as a
//! white ring, the object axes x red, y green, z blue, the occluder in yellow).

use super::bop;
use super::pose::PoseSampleRecord;
use super::source::ObjectModel;
use super::Split;
use crate::error::{Result, TrainError};
use image::imageops::{resize, FilterType};
use image::{Rgb, RgbImage};
use kreisel_hal::draw;
use kreisel_hal::fsutil::write_png_atomic;
use nalgebra::{Matrix3, Point3};
use std::path::Path;

/// Side of one cell, pixels.
const CELL_PX: u32 = 160;

/// A distinct colour per class id (id 0 black).
pub fn class_colour(id: u8) -> [u8; 3] {
    if id == 0 {
        return [0, 0, 0];
    }
    kreisel_sim::preview::id_colour(id as u64)
}

fn open_rgb(path: &Path) -> Result<RgbImage> {
    Ok(image::open(path)
        .map_err(|e| TrainError::image(path, e))?
        .into_rgb8())
}

fn open_grey(path: &Path) -> Result<image::GrayImage> {
    Ok(image::open(path)
        .map_err(|e| TrainError::image(path, e))?
        .into_luma8())
}

/// `img` scaled to fit a cell with its aspect kept (a 4:3 scene fills the cell's width).
fn fit_cell(img: &RgbImage, filter: FilterType) -> RgbImage {
    let (w, h) = (img.width().max(1), img.height().max(1));
    let scale = (CELL_PX as f64 / w as f64).min(CELL_PX as f64 / h as f64);
    let (cw, ch) = (
        ((w as f64 * scale).round() as u32).clamp(1, CELL_PX),
        ((h as f64 * scale).round() as u32).clamp(1, CELL_PX),
    );
    resize(img, cw, ch, filter)
}

fn paste(sheet: &mut RgbImage, cell: &RgbImage, col: u32, row: u32) {
    image::imageops::replace(sheet, cell, (col * CELL_PX) as i64, (row * CELL_PX) as i64);
}

/// `seg_contact_sheet.png`: up to 8 scenes (train first, then validation), each as the RGB
/// image above its labels blended over it.
pub fn seg_contact_sheet(out: &Path, scenes: &[(Split, u32)], path: &Path) -> Result<()> {
    let picked: Vec<&(Split, u32)> = scenes.iter().take(8).collect();
    if picked.is_empty() {
        return Ok(());
    }
    let cols = (picked.len() as u32).min(4);
    let rows = 2 * (picked.len() as u32).div_ceil(4);
    let mut sheet = RgbImage::from_pixel(cols * CELL_PX, rows * CELL_PX, Rgb([40, 40, 40]));
    for (i, (split, index)) in picked.iter().enumerate() {
        let dir = out.join("seg").join(split.name());
        let name = format!("{index:06}.png");
        let rgb = open_rgb(&dir.join("rgb").join(&name))?;
        let labels = open_grey(&dir.join("labels").join(&name))?;
        let overlay = RgbImage::from_fn(rgb.width(), rgb.height(), |x, y| {
            let c = rgb.get_pixel(x, y).0;
            let l = labels.get_pixel(x, y)[0];
            if l == 0 {
                return Rgb([c[0] / 3, c[1] / 3, c[2] / 3]);
            }
            let k = class_colour(l);
            Rgb([
                ((c[0] as u16 + 2 * k[0] as u16) / 3) as u8,
                ((c[1] as u16 + 2 * k[1] as u16) / 3) as u8,
                ((c[2] as u16 + 2 * k[2] as u16) / 3) as u8,
            ])
        });
        let (col, row) = (i as u32 % 4, 2 * (i as u32 / 4));
        paste(&mut sheet, &fit_cell(&rgb, FilterType::Triangle), col, row);
        paste(
            &mut sheet,
            &fit_cell(&overlay, FilterType::Nearest),
            col,
            row + 1,
        );
    }
    Ok(write_png_atomic(path, &sheet)?)
}

/// `pose_contact_sheet.png`: 4 training samples of each class (up to 6 classes), one row per
/// class, with their ground truth drawn.
pub fn pose_contact_sheet(out: &Path, models: &[ObjectModel], path: &Path) -> Result<()> {
    let pose_root = out.join("pose");
    let mut rows: Vec<Vec<RgbImage>> = Vec::new();
    for m in models.iter().take(6) {
        let dir = bop::scene_dir(&pose_root, Split::Train, m.class_id);
        if !dir.join("samples.json").is_file() {
            continue;
        }
        let samples: Vec<PoseSampleRecord> =
            kreisel_hal::fsutil::read_json(&dir.join("samples.json"))?;
        if samples.is_empty() {
            continue;
        }
        let axis_m = m.record.size_m.iter().cloned().fold(0.0, f64::max) * 0.5;
        let step = (samples.len() / 4).max(1);
        let mut row = Vec::new();
        for s in samples.iter().step_by(step).take(4) {
            let mut img = open_rgb(&bop::rgb_path(&dir, s.image_id))?;
            draw_ground_truth(&mut img, s, axis_m);
            row.push(resize(&img, CELL_PX, CELL_PX, FilterType::Triangle));
        }
        rows.push(row);
    }
    if rows.is_empty() {
        return Ok(());
    }
    let mut sheet =
        RgbImage::from_pixel(4 * CELL_PX, rows.len() as u32 * CELL_PX, Rgb([40, 40, 40]));
    for (r, row) in rows.iter().enumerate() {
        for (c, cell) in row.iter().enumerate() {
            paste(&mut sheet, cell, c as u32, r as u32);
        }
    }
    Ok(write_png_atomic(path, &sheet)?)
}

/// Draws a sample's ground truth on its image: axes of `axis_m` metres, the origin, the
/// occluder.
pub fn draw_ground_truth(img: &mut RgbImage, s: &PoseSampleRecord, axis_m: f64) {
    let Ok(pose) = s.camera_from_object.to_pose("sample") else {
        return;
    };
    let k = Matrix3::from_row_slice(&s.cam_k);
    let project = |p: Point3<f64>| {
        let h = k * (pose * p).coords;
        (h.z > 1e-6).then(|| (h.x / h.z, h.y / h.z))
    };
    let width = (img.width() / 160).max(1) as i64;
    if let Some(o) = project(Point3::origin()) {
        for (axis, colour) in [
            (Point3::new(axis_m, 0.0, 0.0), [255, 40, 40]),
            (Point3::new(0.0, axis_m, 0.0), [40, 255, 40]),
            (Point3::new(0.0, 0.0, axis_m), [60, 120, 255]),
        ] {
            if let Some(e) = project(axis) {
                draw::line(img, o, e, colour, width);
            }
        }
        for a in 0..48 {
            let t = a as f64 / 48.0 * std::f64::consts::TAU;
            let r = 3.0 * width as f64;
            let (x, y) = (o.0 + r * t.cos(), o.1 + r * t.sin());
            draw::fill_rect(
                img,
                x.floor() as i64,
                y.floor() as i64,
                x.floor() as i64 + width,
                y.floor() as i64 + width,
                [255, 255, 255],
            );
        }
    }
    if let Some([x, y, w, h]) = s.occluder_px {
        let (x0, y0, x1, y1) = (x as f64, y as f64, (x + w) as f64, (y + h) as f64);
        for (a, b) in [
            ((x0, y0), (x1, y0)),
            ((x1, y0), (x1, y1)),
            ((x1, y1), (x0, y1)),
            ((x0, y1), (x0, y0)),
        ] {
            draw::line(img, a, b, [255, 230, 0], width);
        }
    }
}
