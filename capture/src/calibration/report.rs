//! The calibration plot (thesis figure 3.7): camera centres in the plane of the turn, the fitted
//! circle, the centroid, the least-squares centre and the grid-search centre.
//!
//! Drawn with `image` directly (lines, discs and a built-in 5 × 7 pixel font for the legend):
//! plotters would need a font file or system fonts for any text, which a headless rig lacks.
//! The left panel shows the whole turn; the right panel zooms onto the centres, which lie
//! millimetres apart on a circle of tens of centimetres.

use super::axis::AxisFit;
use image::{Rgb, RgbImage};
use kreisel_hal::error::Result;
use kreisel_hal::fsutil::write_png_atomic;
use std::path::Path;

const BG: Rgb<u8> = Rgb([255, 255, 255]);
const FG: Rgb<u8> = Rgb([30, 30, 30]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
/// Colour key.
const POINTS: Rgb<u8> = Rgb([31, 119, 180]);
const CIRCLE: Rgb<u8> = Rgb([150, 150, 150]);
const CENTROID: Rgb<u8> = Rgb([255, 127, 14]);
const LEAST_SQUARES: Rgb<u8> = Rgb([44, 160, 44]);
const GRID_SEARCH: Rgb<u8> = Rgb([214, 39, 40]);

const WIDTH: u32 = 1100;
const HEIGHT: u32 = 600;

/// Renders the plot of one camera's axis fit; `title` goes on top (upper-case letters, digits
/// and `-_.:()/%+` are drawn, anything else as a space).
pub fn render_axis_plot(fit: &AxisFit, title: &str) -> RgbImage {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, BG);
    text(&mut img, 20, 12, title, FG, 2);
    let ls = fit.least_squares.centre_plane_m;
    let r = fit.least_squares.radius_m.max(1e-6);

    // Left: the whole turn, ±1.2 r around the least-squares centre.
    let left = Panel {
        x0: 20,
        y0: 50,
        size: 520,
        centre: ls,
        half_m: 1.2 * r,
    };
    left.frame(&mut img);
    circle(&mut img, &left, ls, r, CIRCLE);
    for p in &fit.points_plane_m {
        disc(&mut img, left.to_px(*p), 4, POINTS);
    }
    mark(&mut img, &left, fit.centroid_plane_m, CENTROID);
    mark(&mut img, &left, fit.grid_search.centre_plane_m, GRID_SEARCH);
    mark(&mut img, &left, ls, LEAST_SQUARES);
    let half_mm = (1.2 * r * 1e3).round();
    text(
        &mut img,
        20,
        578,
        &format!("PLANE OF THE TURN +-{half_mm} MM"),
        FG,
        1,
    );

    // Right: zoom onto the three centres.
    let spread = [fit.centroid_plane_m, fit.grid_search.centre_plane_m]
        .iter()
        .map(|c| (c[0] - ls[0]).hypot(c[1] - ls[1]))
        .fold(0.0, f64::max);
    let zoom_half = (3.0 * spread).max(0.002);
    let right = Panel {
        x0: 570,
        y0: 50,
        size: 300,
        centre: ls,
        half_m: zoom_half,
    };
    right.frame(&mut img);
    circle(&mut img, &right, ls, r, CIRCLE);
    for p in &fit.points_plane_m {
        disc(&mut img, right.to_px(*p), 3, POINTS);
    }
    mark(&mut img, &right, fit.centroid_plane_m, CENTROID);
    mark(
        &mut img,
        &right,
        fit.grid_search.centre_plane_m,
        GRID_SEARCH,
    );
    mark(&mut img, &right, ls, LEAST_SQUARES);
    text(
        &mut img,
        570,
        358,
        &format!("ZOOM +-{:.1} MM", zoom_half * 1e3),
        FG,
        1,
    );

    // Legend.
    let d_gs = (fit.grid_search.centre_plane_m[0] - ls[0])
        .hypot(fit.grid_search.centre_plane_m[1] - ls[1])
        * 1e3;
    let d_c = (fit.centroid_plane_m[0] - ls[0]).hypot(fit.centroid_plane_m[1] - ls[1]) * 1e3;
    let entries = [
        (
            POINTS,
            format!("CAMERA CENTRES ({})", fit.points_plane_m.len()),
        ),
        (
            CIRCLE,
            format!("FITTED CIRCLE R {:.1} MM", fit.least_squares.radius_m * 1e3),
        ),
        (CENTROID, format!("CENTROID ({d_c:.2} MM OFF)")),
        (
            LEAST_SQUARES,
            format!(
                "LEAST-SQUARES CENTRE (RMS {:.2} MM)",
                fit.least_squares.residual_rms_mm
            ),
        ),
        (
            GRID_SEARCH,
            format!("GRID-SEARCH CENTRE ({d_gs:.2} MM OFF)"),
        ),
    ];
    for (k, (colour, label)) in entries.iter().enumerate() {
        let y = 390 + 24 * k as i64;
        disc(&mut img, (580.0, y as f64 + 7.0), 6, *colour);
        text(&mut img, 596, y, label, FG, 2);
    }
    text(
        &mut img,
        570,
        520,
        &format!("COVERAGE {:.0} DEG", fit.coverage_rad.to_degrees()),
        FG,
        2,
    );
    img
}

/// Renders the plot and writes it as PNG atomically.
pub fn write_axis_plot(path: &Path, fit: &AxisFit, title: &str) -> Result<()> {
    write_png_atomic(path, &render_axis_plot(fit, title))
}

struct Panel {
    x0: i64,
    y0: i64,
    size: i64,
    centre: [f64; 2],
    half_m: f64,
}

impl Panel {
    /// Plane coordinates → pixel (u right = plane u, v up = plane v).
    fn to_px(&self, p: [f64; 2]) -> (f64, f64) {
        let s = self.size as f64 / (2.0 * self.half_m);
        (
            self.x0 as f64 + self.size as f64 / 2.0 + (p[0] - self.centre[0]) * s,
            self.y0 as f64 + self.size as f64 / 2.0 - (p[1] - self.centre[1]) * s,
        )
    }

    fn contains(&self, x: i64, y: i64) -> bool {
        x >= self.x0 && y >= self.y0 && x < self.x0 + self.size && y < self.y0 + self.size
    }

    fn frame(&self, img: &mut RgbImage) {
        let (a, b, s) = (self.x0, self.y0, self.size);
        for t in 0..=s {
            for (x, y, c) in [
                (a + t, b + s / 2, GRID),
                (a + s / 2, b + t, GRID),
                (a + t, b, FG),
                (a + t, b + s, FG),
                (a, b + t, FG),
                (a + s, b + t, FG),
            ] {
                put(img, x, y, c);
            }
        }
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn disc(img: &mut RgbImage, (cx, cy): (f64, f64), r: i64, c: Rgb<u8>) {
    let (x0, y0) = (cx.round() as i64, cy.round() as i64);
    for dy in -r..=r {
        for dx in -r..=r {
            if dx * dx + dy * dy <= r * r {
                put(img, x0 + dx, y0 + dy, c);
            }
        }
    }
}

/// A centre marker: a disc with a cross, clipped to the panel.
fn mark(img: &mut RgbImage, panel: &Panel, p: [f64; 2], c: Rgb<u8>) {
    let (x, y) = panel.to_px(p);
    if !panel.contains(x as i64, y as i64) {
        return;
    }
    disc(img, (x, y), 5, c);
    for t in -10..=10 {
        put(img, x as i64 + t, y as i64, c);
        put(img, x as i64, y as i64 + t, c);
    }
}

fn circle(img: &mut RgbImage, panel: &Panel, c: [f64; 2], r: f64, colour: Rgb<u8>) {
    let steps = 4000;
    for k in 0..steps {
        let a = k as f64 * std::f64::consts::TAU / steps as f64;
        let (x, y) = panel.to_px([c[0] + r * a.cos(), c[1] + r * a.sin()]);
        let (xi, yi) = (x.round() as i64, y.round() as i64);
        if panel.contains(xi, yi) {
            put(img, xi, yi, colour);
            put(img, xi + 1, yi, colour);
        }
    }
}

/// Draws `s` with the 5 × 7 font at `scale` pixels per font pixel.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, c: Rgb<u8>, scale: i64) {
    for (k, ch) in s.chars().enumerate() {
        let rows = glyph(ch.to_ascii_uppercase());
        let gx = x + k as i64 * 6 * scale;
        for (row, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) != 0 {
                    for sy in 0..scale {
                        for sx in 0..scale {
                            put(img, gx + col * scale + sx, y + row as i64 * scale + sy, c);
                        }
                    }
                }
            }
        }
    }
}

/// 5 × 7 glyphs, one byte per row, bit 4 = leftmost column.
fn glyph(c: char) -> [u8; 7] {
    match c {
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1E],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        _ => [0; 7],
    }
}
