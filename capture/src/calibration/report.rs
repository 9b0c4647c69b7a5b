//! The calibration plot (thesis figure 3.7): camera centres in the plane of the turn, the fitted
//! circle, the centroid, the least-squares centre and the grid-search centre.
//!
//! Drawn with [`kreisel_hal::draw`] (lines, discs and its 5 × 7 pixel font for the legend):
//! plotters would need a font file or system fonts for any text, which a headless rig lacks.
//! The left panel shows the whole turn; the right panel zooms onto the centres, which lie
//! millimetres apart on a circle of tens of centimetres.

use super::axis::AxisFit;
use image::{Rgb, RgbImage};
use kreisel_hal::draw;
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
    draw::text(&mut img, 20, 12, title, FG.0, 2);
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
        draw::disc(&mut img, left.to_px(*p), 4, POINTS.0);
    }
    mark(&mut img, &left, fit.centroid_plane_m, CENTROID);
    mark(&mut img, &left, fit.grid_search.centre_plane_m, GRID_SEARCH);
    mark(&mut img, &left, ls, LEAST_SQUARES);
    let half_mm = (1.2 * r * 1e3).round();
    draw::text(
        &mut img,
        20,
        578,
        &format!("PLANE OF THE TURN +-{half_mm} MM"),
        FG.0,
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
        draw::disc(&mut img, right.to_px(*p), 3, POINTS.0);
    }
    mark(&mut img, &right, fit.centroid_plane_m, CENTROID);
    mark(
        &mut img,
        &right,
        fit.grid_search.centre_plane_m,
        GRID_SEARCH,
    );
    mark(&mut img, &right, ls, LEAST_SQUARES);
    draw::text(
        &mut img,
        570,
        358,
        &format!("ZOOM +-{:.1} MM", zoom_half * 1e3),
        FG.0,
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
        draw::disc(&mut img, (580.0, y as f64 + 7.0), 6, colour.0);
        draw::text(&mut img, 596, y, label, FG.0, 2);
    }
    draw::text(
        &mut img,
        570,
        520,
        &format!("COVERAGE {:.0} DEG", fit.coverage_rad.to_degrees()),
        FG.0,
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
                draw::put(img, x, y, c.0);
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
    draw::disc(img, (x, y), 5, c.0);
    for t in -10..=10 {
        draw::put(img, x as i64 + t, y as i64, c.0);
        draw::put(img, x as i64, y as i64 + t, c.0);
    }
}

fn circle(img: &mut RgbImage, panel: &Panel, c: [f64; 2], r: f64, colour: Rgb<u8>) {
    let steps = 4000;
    for k in 0..steps {
        let a = k as f64 * std::f64::consts::TAU / steps as f64;
        let (x, y) = panel.to_px([c[0] + r * a.cos(), c[1] + r * a.sin()]);
        let (xi, yi) = (x.round() as i64, y.round() as i64);
        if panel.contains(xi, yi) {
            draw::put(img, xi, yi, colour.0);
            draw::put(img, xi + 1, yi, colour.0);
        }
    }
}
