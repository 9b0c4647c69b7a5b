//! The learning-curve PNG: training loss and validation mean IoU against training time, drawn
//! with the one drawing helper of `kreisel_hal::draw`.

use image::{Rgb, RgbImage};
use kreisel_hal::draw;

/// One series: its name, colour and `(x, y)` points.
pub struct Series<'a> {
    pub name: &'a str,
    pub colour: [u8; 3],
    pub points: &'a [(f64, f64)],
}

/// One panel: a title, an x label, a y range (`None`: from the data) and series.
pub struct Panel<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series<'a>>,
}

const W: u32 = 520;
const H: u32 = 300;

fn fmt(v: f64) -> String {
    if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

fn draw_panel(img: &mut RgbImage, y0: u32, panel: &Panel) {
    let (left, right, top, bottom) = (56i64, W as i64 - 12, y0 as i64 + 24, (y0 + H) as i64 - 34);
    let grey = [150, 150, 150];
    draw::text(img, left, y0 as i64 + 6, panel.title, [0, 0, 0], 2);
    let all: Vec<(f64, f64)> = panel
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    let (mut x_min, mut x_max) = all
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.0), b.max(p.0))
        });
    let (mut y_min, mut y_max) = panel.y_range.unwrap_or_else(|| {
        all.iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p.1), b.max(p.1))
            })
    });
    if !x_min.is_finite() {
        (x_min, x_max) = (0.0, 1.0);
    }
    if !y_min.is_finite() {
        (y_min, y_max) = (0.0, 1.0);
    }
    if x_max <= x_min {
        x_max = x_min + 1.0;
    }
    if y_max <= y_min {
        y_max = y_min + 1.0;
    }
    let px = |x: f64| left as f64 + (x - x_min) / (x_max - x_min) * (right - left) as f64;
    let py = |y: f64| bottom as f64 - (y - y_min) / (y_max - y_min) * (bottom - top) as f64;
    for i in 0..=4 {
        let f = i as f64 / 4.0;
        let yv = y_min + f * (y_max - y_min);
        let yy = py(yv);
        draw::line(
            img,
            (left as f64, yy),
            (right as f64, yy),
            [225, 225, 225],
            1,
        );
        draw::text(img, 4, yy as i64 - 3, &fmt(yv), grey, 1);
        let xv = x_min + f * (x_max - x_min);
        let xx = px(xv);
        draw::text(img, xx as i64 - 8, bottom + 6, &fmt(xv), grey, 1);
    }
    draw::line(
        img,
        (left as f64, top as f64),
        (left as f64, bottom as f64),
        [0, 0, 0],
        1,
    );
    draw::line(
        img,
        (left as f64, bottom as f64),
        (right as f64, bottom as f64),
        [0, 0, 0],
        1,
    );
    draw::text(
        img,
        right - draw::text_width(panel.x_label, 1) as i64,
        bottom + 18,
        panel.x_label,
        [0, 0, 0],
        1,
    );
    let mut legend_x = left + 8;
    for s in &panel.series {
        for w in s.points.windows(2) {
            draw::line(
                img,
                (px(w[0].0), py(w[0].1)),
                (px(w[1].0), py(w[1].1)),
                s.colour,
                2,
            );
        }
        for p in s.points {
            draw::disc(
                img,
                (px(p.0), py(p.1)),
                if s.points.len() < 40 { 2 } else { 0 },
                s.colour,
            );
        }
        draw::text(img, legend_x, top + 4, s.name, s.colour, 1);
        legend_x += draw::text_width(s.name, 1) as i64 + 16;
    }
}

/// The panels stacked vertically.
pub fn render(panels: &[Panel]) -> RgbImage {
    let mut img = RgbImage::from_pixel(W, H * panels.len().max(1) as u32, Rgb([255, 255, 255]));
    for (i, p) in panels.iter().enumerate() {
        draw_panel(&mut img, i as u32 * H, p);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_the_series_in_their_colours() {
        let pts = [(0.0, 1.0), (10.0, 0.5), (20.0, 0.2)];
        let img = render(&[Panel {
            title: "loss",
            x_label: "s",
            y_range: None,
            series: vec![Series {
                name: "train",
                colour: [200, 0, 0],
                points: &pts,
            }],
        }]);
        assert_eq!(img.dimensions(), (W, H));
        assert!(img.pixels().filter(|p| p.0 == [200, 0, 0]).count() > 100);
        // An empty panel is still drawn, without panicking.
        let empty = render(&[Panel {
            title: "x",
            x_label: "s",
            y_range: Some((0.0, 1.0)),
            series: vec![],
        }]);
        assert_eq!(empty.dimensions(), (W, H));
    }
}
