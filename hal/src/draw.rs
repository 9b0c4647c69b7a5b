//! Drawing for pictures a person looks at: calibration plots, contact sheets, object textures,
//! later the runtime's overlays. One 5 × 7 pixel font and a few clipped primitives.
//!
//! Why not a font file and plotters or imageproc's text: those need a TrueType font, which a
//! headless rig or robot lacks, and this crate must stay light (the robot links it). Everything
//! clips at the image border, so callers may draw partly outside.

use image::{Rgb, RgbImage};

/// Width of one glyph cell in font pixels (5 columns and 1 of spacing).
pub const GLYPH_ADVANCE: u32 = 6;
/// Height of a glyph in font pixels.
pub const GLYPH_HEIGHT: u32 = 7;

/// Sets one pixel if it lies inside the image.
pub fn put(img: &mut RgbImage, x: i64, y: i64, colour: [u8; 3]) {
    if x >= 0
        && y >= 0
        && (x as u64) < u64::from(img.width())
        && (y as u64) < u64::from(img.height())
    {
        img.put_pixel(x as u32, y as u32, Rgb(colour));
    }
}

/// Fills the rectangle `[x0, x1) × [y0, y1)` (clipped).
pub fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, x1: i64, y1: i64, colour: [u8; 3]) {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            img.put_pixel(x as u32, y as u32, Rgb(colour));
        }
    }
}

/// A filled disc of radius `r` pixels centred on `(cx, cy)`.
pub fn disc(img: &mut RgbImage, (cx, cy): (f64, f64), r: i64, colour: [u8; 3]) {
    let (x0, y0) = (cx.round() as i64, cy.round() as i64);
    for dy in -r..=r {
        for dx in -r..=r {
            if dx * dx + dy * dy <= r * r {
                put(img, x0 + dx, y0 + dy, colour);
            }
        }
    }
}

/// A line from `a` to `b`, `width` pixels thick (a square brush).
pub fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), colour: [u8; 3], width: i64) {
    if !(a.0.is_finite() && a.1.is_finite() && b.0.is_finite() && b.1.is_finite()) {
        return;
    }
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 1 << 14);
    let half = (width.max(1) - 1) / 2;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
        let (x, y) = (x.floor() as i64 - half, y.floor() as i64 - half);
        for dy in 0..width.max(1) {
            for dx in 0..width.max(1) {
                put(img, x + dx, y + dy, colour);
            }
        }
    }
}

/// The width in pixels of `text` drawn at `scale` pixels per font pixel.
pub fn text_width(text: &str, scale: u32) -> u32 {
    (text.chars().count() as u32)
        .saturating_mul(GLYPH_ADVANCE)
        .saturating_mul(scale)
}

/// Draws `text` with its top-left corner at `(x, y)`, `scale` pixels per font pixel. Letters
/// are drawn upper case; characters the font lacks are left blank.
pub fn text(img: &mut RgbImage, x: i64, y: i64, text: &str, colour: [u8; 3], scale: u32) {
    let scale = i64::from(scale.max(1));
    for (k, ch) in text.chars().enumerate() {
        let rows = glyph(ch.to_ascii_uppercase());
        let gx = x + k as i64 * i64::from(GLYPH_ADVANCE) * scale;
        for (row, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) != 0 {
                    for sy in 0..scale {
                        for sx in 0..scale {
                            put(
                                img,
                                gx + col * scale + sx,
                                y + row as i64 * scale + sy,
                                colour,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Draws `text` on a filled box (`padding` pixels around it), for labels over busy pictures.
pub fn label(
    img: &mut RgbImage,
    x: i64,
    y: i64,
    s: &str,
    colour: [u8; 3],
    background: [u8; 3],
    scale: u32,
) {
    let pad = i64::from(scale.max(1));
    let w = i64::from(text_width(s, scale));
    let h = i64::from(GLYPH_HEIGHT * scale.max(1));
    fill_rect(img, x, y, x + w + pad, y + h + 2 * pad, background);
    text(img, x + pad, y + pad, s, colour, scale);
}

/// 5 × 7 glyphs, one byte per row from the top, bit 4 = leftmost column.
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
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        _ => [0; 7],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_sets_the_glyph_pixels_and_clips_at_the_border() {
        let mut img = RgbImage::new(20, 10);
        text(&mut img, 1, 1, "L", [255, 0, 0], 1);
        // `L`: the left column is set on all seven rows, the bottom row on all five columns.
        for row in 0..7 {
            assert_eq!(img.get_pixel(1, 1 + row).0, [255, 0, 0]);
        }
        for col in 0..5 {
            assert_eq!(img.get_pixel(1 + col, 7).0, [255, 0, 0]);
        }
        assert_eq!(img.get_pixel(3, 3).0, [0, 0, 0]);
        // Partly and wholly outside: no panic.
        text(&mut img, 17, 8, "WW", [1, 2, 3], 3);
        text(&mut img, -100, -100, "X", [1, 2, 3], 2);
        line(&mut img, (-5.0, -5.0), (50.0, 50.0), [9, 9, 9], 3);
        line(&mut img, (f64::NAN, 0.0), (1.0, 1.0), [9, 9, 9], 1);
        assert_eq!(text_width("abc", 2), 36);
    }

    #[test]
    fn label_fills_its_box() {
        let mut img = RgbImage::new(40, 20);
        label(&mut img, 0, 0, "1", [255, 255, 255], [10, 20, 30], 1);
        assert_eq!(img.get_pixel(0, 0).0, [10, 20, 30]);
        assert_eq!(img.get_pixel(6, 8).0, [10, 20, 30]);
        assert_eq!(img.get_pixel(7, 9).0, [0, 0, 0]);
    }
}
