//! Binary mask clean-up: morphology, the largest connected component, holes and convex hulls.

use super::settings::MaskShape;
use image::{GrayImage, Luma};
use imageproc::point::Point;
use imageproc::region_labelling::{connected_components, Connectivity};

/// Object value of a mask.
pub const OBJECT: u8 = 255;

/// One step of binary dilation (`grow`) or erosion by the 4-neighbour cross; neighbours
/// outside the image are ignored (a mask touching the border is not eaten from outside).
fn cross_step(src: &GrayImage, grow: bool) -> GrayImage {
    let (w, h) = (src.width() as usize, src.height() as usize);
    let s: Vec<u8> = src
        .as_raw()
        .iter()
        .map(|&v| if v != 0 { OBJECT } else { 0 })
        .collect();
    let mut out = s.clone();
    let op = |a: u8, b: u8| if grow { a | b } else { a & b };
    for y in 0..h {
        let row = y * w;
        let o = &mut out[row..row + w];
        let cur = &s[row..row + w];
        for x in 1..w {
            o[x] = op(o[x], cur[x - 1]);
            o[x - 1] = op(o[x - 1], cur[x]);
        }
        if y > 0 {
            let up = &s[row - w..row];
            for x in 0..w {
                o[x] = op(o[x], up[x]);
            }
        }
        if y + 1 < h {
            let down = &s[row + w..row + 2 * w];
            for x in 0..w {
                o[x] = op(o[x], down[x]);
            }
        }
    }
    GrayImage::from_raw(w as u32, h as u32, out).unwrap_or_else(|| GrayImage::new(0, 0))
}

/// Binary dilation by the diamond (L1 ball) of `radius_px`, which for radius ≤ 2 is the
/// Euclidean disk: `radius_px` steps of the 4-neighbour cross.
pub fn dilate_diamond(mask: &GrayImage, radius_px: u8) -> GrayImage {
    let mut m = mask.clone();
    for _ in 0..radius_px {
        m = cross_step(&m, true);
    }
    m
}

/// Binary erosion by the diamond of `radius_px` (the dual of [`dilate_diamond`]).
pub fn erode_diamond(mask: &GrayImage, radius_px: u8) -> GrayImage {
    let mut m = mask.clone();
    for _ in 0..radius_px {
        m = cross_step(&m, false);
    }
    m
}

/// Binary dilation by the square of side `2·radius_px + 1`, in time independent of the
/// radius (running counts along rows, then columns).
pub fn dilate_square(mask: &GrayImage, radius_px: u32) -> GrayImage {
    let (w, h) = (mask.width() as usize, mask.height() as usize);
    let r = radius_px as usize;
    let s = mask.as_raw();
    // Rows: is any object pixel within r along the row?
    let mut rows = vec![0u8; w * h];
    let mut prefix = vec![0u32; w + 1];
    for y in 0..h {
        for x in 0..w {
            prefix[x + 1] = prefix[x] + (s[y * w + x] != 0) as u32;
        }
        for x in 0..w {
            let (lo, hi) = (x.saturating_sub(r), (x + r + 1).min(w));
            rows[y * w + x] = (prefix[hi] > prefix[lo]) as u8;
        }
    }
    let mut out = vec![0u8; w * h];
    let mut prefix = vec![0u32; h + 1];
    for x in 0..w {
        for y in 0..h {
            prefix[y + 1] = prefix[y] + rows[y * w + x] as u32;
        }
        for y in 0..h {
            let (lo, hi) = (y.saturating_sub(r), (y + r + 1).min(h));
            if prefix[hi] > prefix[lo] {
                out[y * w + x] = OBJECT;
            }
        }
    }
    GrayImage::from_raw(w as u32, h as u32, out).unwrap_or_else(|| GrayImage::new(0, 0))
}

/// Morphological closing then opening with the disk of `radius_px` (a diamond; identical for
/// radius ≤ 2; 0 = unchanged): closes cracks, then removes specks and one-pixel lines.
pub fn close_open(mask: &GrayImage, radius_px: u8) -> GrayImage {
    if radius_px == 0 {
        return mask.clone();
    }
    let closed = erode_diamond(&dilate_diamond(mask, radius_px), radius_px);
    dilate_diamond(&erode_diamond(&closed, radius_px), radius_px)
}

/// The largest 8-connected component of `mask` (255 = object), or an empty mask when there is
/// none or it has fewer than `min_px` pixels.
pub fn largest_component(mask: &GrayImage, min_px: u32) -> GrayImage {
    let labels = connected_components(mask, Connectivity::Eight, Luma([0u8]));
    let mut counts: Vec<u32> = Vec::new();
    for p in labels.pixels() {
        let l = p[0] as usize;
        if l > 0 {
            if counts.len() <= l {
                counts.resize(l + 1, 0);
            }
            counts[l] += 1;
        }
    }
    let best = counts
        .iter()
        .enumerate()
        .max_by_key(|(_, &c)| c)
        .filter(|(_, &c)| c > 0 && c >= min_px)
        .map(|(l, _)| l as u32);
    let mut out = GrayImage::new(mask.width(), mask.height());
    if let Some(best) = best {
        for (o, l) in out.pixels_mut().zip(labels.pixels()) {
            if l[0] == best {
                o[0] = OBJECT;
            }
        }
    }
    out
}

/// Fills the holes of `mask` (background regions not 4-connected to the image border) that
/// have fewer than `max_hole_px` pixels; `u32::MAX` fills every hole.
pub fn fill_holes(mask: &GrayImage, max_hole_px: u32) -> GrayImage {
    let (w, h) = mask.dimensions();
    let mut inverse = GrayImage::new(w, h);
    for (i, m) in inverse.pixels_mut().zip(mask.pixels()) {
        i[0] = if m[0] == 0 { OBJECT } else { 0 };
    }
    let labels = connected_components(&inverse, Connectivity::Four, Luma([0u8]));
    let mut counts: Vec<u32> = Vec::new();
    let mut touches_border: Vec<bool> = Vec::new();
    for (x, y, p) in labels.enumerate_pixels() {
        let l = p[0] as usize;
        if l == 0 {
            continue;
        }
        if counts.len() <= l {
            counts.resize(l + 1, 0);
            touches_border.resize(l + 1, false);
        }
        counts[l] += 1;
        if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
            touches_border[l] = true;
        }
    }
    let mut out = mask.clone();
    for (o, l) in out.pixels_mut().zip(labels.pixels()) {
        let l = l[0] as usize;
        if l > 0 && !touches_border[l] && counts[l] < max_hole_px {
            o[0] = OBJECT;
        }
    }
    out
}

/// The filled convex hull of the object pixels: every pixel whose centre lies in (or on) the
/// convex hull of the object pixels' centres, in exact integer arithmetic, so the hull of a
/// convex mask is the mask itself.
pub fn convex_hull_mask(mask: &GrayImage) -> GrayImage {
    let (w, h) = mask.dimensions();
    let mut points = Vec::new();
    for (x, y, p) in mask.enumerate_pixels() {
        if p[0] != 0 {
            // Only boundary pixels can be hull vertices.
            let interior = x > 0
                && y > 0
                && x + 1 < w
                && y + 1 < h
                && mask.get_pixel(x - 1, y)[0] != 0
                && mask.get_pixel(x + 1, y)[0] != 0
                && mask.get_pixel(x, y - 1)[0] != 0
                && mask.get_pixel(x, y + 1)[0] != 0;
            if !interior {
                points.push(Point::new(x as i64, y as i64));
            }
        }
    }
    let mut out = GrayImage::new(w, h);
    if points.is_empty() {
        return out;
    }
    let hull = imageproc::geometry::convex_hull(points);
    let (min_x, max_x) = hull
        .iter()
        .fold((i64::MAX, i64::MIN), |(a, b), p| (a.min(p.x), b.max(p.x)));
    let (min_y, max_y) = hull
        .iter()
        .fold((i64::MAX, i64::MIN), |(a, b), p| (a.min(p.y), b.max(p.y)));
    let n = hull.len();
    let cross = |a: Point<i64>, b: Point<i64>, x: i64, y: i64| {
        (b.x - a.x) * (y - a.y) - (b.y - a.y) * (x - a.x)
    };
    // Orientation of the hull, so "inside" is the same side of every edge.
    let area2: i64 = (0..n)
        .map(|i| {
            let (a, b) = (hull[i], hull[(i + 1) % n]);
            a.x * b.y - b.x * a.y
        })
        .sum();
    let sign = if area2 < 0 { -1 } else { 1 };
    for y in min_y.max(0)..=max_y.min(h as i64 - 1) {
        for x in min_x.max(0)..=max_x.min(w as i64 - 1) {
            let inside = if n < 3 || area2 == 0 {
                // A point or a segment: the pixels on it.
                cross(hull[0], hull[n - 1], x, y) == 0
            } else {
                (0..n).all(|i| sign * cross(hull[i], hull[(i + 1) % n], x, y) >= 0)
            };
            if inside {
                out.put_pixel(x as u32, y as u32, Luma([OBJECT]));
            }
        }
    }
    out
}

/// The clean-up every mask goes through: closing and opening, the largest component (none if
/// smaller than `min_object_px`), then the shape option.
pub fn clean_mask(
    raw: &GrayImage,
    radius_px: u8,
    min_object_px: u32,
    shape: MaskShape,
    min_hole_px: u32,
) -> GrayImage {
    let m = close_open(raw, radius_px);
    // Components, holes and hulls only need the object's bounding box (plus a margin, so holes
    // touching the box are still told from the outside).
    let (w, h) = m.dimensions();
    let mut bbox: Option<(u32, u32, u32, u32)> = None;
    for (x, y, p) in m.enumerate_pixels() {
        if p[0] != 0 {
            bbox = Some(match bbox {
                None => (x, y, x, y),
                Some((a, b, c, d)) => (a.min(x), b.min(y), c.max(x), d.max(y)),
            });
        }
    }
    let mut out = GrayImage::new(w, h);
    let Some((x0, y0, x1, y1)) = bbox else {
        return out;
    };
    let (x0, y0) = (x0.saturating_sub(1), y0.saturating_sub(1));
    let (x1, y1) = ((x1 + 1).min(w - 1), (y1 + 1).min(h - 1));
    let crop = image::imageops::crop_imm(&m, x0, y0, x1 - x0 + 1, y1 - y0 + 1).to_image();
    let largest = largest_component(&crop, min_object_px);
    let shaped = match shape {
        MaskShape::Holes => fill_holes(&largest, min_hole_px),
        MaskShape::Fill => fill_holes(&largest, u32::MAX),
        MaskShape::Convex => convex_hull_mask(&largest),
    };
    image::imageops::replace(&mut out, &shaped, x0 as i64, y0 as i64);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(m: &GrayImage) -> usize {
        m.pixels().filter(|p| p[0] == OBJECT).count()
    }

    fn rect(m: &mut GrayImage, x0: u32, y0: u32, x1: u32, y1: u32, v: u8) {
        for y in y0..y1 {
            for x in x0..x1 {
                m.put_pixel(x, y, Luma([v]));
            }
        }
    }

    #[test]
    fn largest_component_keeps_only_the_biggest() {
        let mut m = GrayImage::new(40, 30);
        rect(&mut m, 2, 2, 12, 12, OBJECT); // 100 px
        rect(&mut m, 20, 5, 35, 25, OBJECT); // 300 px
        m.put_pixel(38, 28, Luma([OBJECT]));
        let l = largest_component(&m, 1);
        assert_eq!(count(&l), 300);
        assert_eq!(l.get_pixel(25, 10)[0], OBJECT);
        assert_eq!(l.get_pixel(5, 5)[0], 0);
        // Too small: nothing.
        assert_eq!(count(&largest_component(&m, 301)), 0);
        assert_eq!(count(&largest_component(&GrayImage::new(5, 5), 0)), 0);
    }

    #[test]
    fn shape_options_treat_holes_as_asked() {
        // A ring (outer 20×20, hole 8×8) with a 2×2 noise hole elsewhere in the ring.
        let mut m = GrayImage::new(30, 30);
        rect(&mut m, 5, 5, 25, 25, OBJECT);
        rect(&mut m, 11, 11, 19, 19, 0);
        rect(&mut m, 6, 6, 8, 8, 0);
        let holes = clean_mask(&m, 0, 1, MaskShape::Holes, 10);
        assert_eq!(
            count(&holes),
            400 - 64,
            "the big hole stays, the noise hole goes"
        );
        let filled = clean_mask(&m, 0, 1, MaskShape::Fill, 10);
        assert_eq!(count(&filled), 400);
        // An L shape: its hull is the triangle-cut square.
        let mut l = GrayImage::new(30, 30);
        rect(&mut l, 0, 0, 10, 20, OBJECT);
        rect(&mut l, 0, 10, 20, 20, OBJECT);
        let hull = clean_mask(&l, 0, 1, MaskShape::Convex, 10);
        let n = count(&hull);
        // Square 20×20 minus the triangle above the diagonal from (9,0) to (19,10) (centres).
        assert!((340..=360).contains(&n), "{n}");
        // The hull of a hull is itself; a single pixel and a line stay as they are.
        assert_eq!(count(&convex_hull_mask(&hull)), n);
        let mut dot = GrayImage::new(9, 9);
        dot.put_pixel(4, 5, Luma([OBJECT]));
        assert_eq!(count(&convex_hull_mask(&dot)), 1);
        rect(&mut dot, 1, 2, 8, 3, OBJECT);
        dot.put_pixel(4, 5, Luma([0]));
        assert_eq!(count(&convex_hull_mask(&dot)), 7);
        assert_eq!(hull.get_pixel(14, 6)[0], OBJECT);
        assert_eq!(hull.get_pixel(14, 4)[0], 0);
        assert_eq!(hull.get_pixel(18, 2)[0], 0);
        assert_eq!(hull.get_pixel(25, 25)[0], 0);
    }

    #[test]
    fn fast_morphology_matches_imageproc() {
        use imageproc::distance_transform::Norm;
        let mut m = GrayImage::new(37, 29);
        let mut state = 12345u32;
        for p in m.pixels_mut() {
            state = state.wrapping_mul(1_103_515_245).wrapping_add(12345);
            if (state >> 16) % 5 < 2 {
                p[0] = OBJECT;
            }
        }
        for r in 1..=2u8 {
            assert_eq!(
                dilate_diamond(&m, r),
                imageproc::morphology::dilate(&m, Norm::L2, r),
                "dilate {r}"
            );
            assert_eq!(
                dilate_square(&m, r as u32),
                imageproc::morphology::dilate(&m, Norm::LInf, r),
                "square {r}"
            );
        }
        assert_eq!(
            dilate_square(&m, 7),
            imageproc::morphology::dilate(&m, Norm::LInf, 7)
        );
        // Erosion: the dual, except that the border is not eaten from outside.
        let mut block = GrayImage::new(20, 20);
        rect(&mut block, 0, 5, 12, 15, OBJECT);
        let e = erode_diamond(&block, 1);
        assert_eq!(e.get_pixel(0, 10)[0], OBJECT);
        assert_eq!(e.get_pixel(11, 10)[0], 0);
        assert_eq!(e.get_pixel(10, 10)[0], OBJECT);
        assert_eq!(e.get_pixel(5, 5)[0], 0);
    }

    #[test]
    fn close_open_removes_specks_and_keeps_blocks() {
        let mut m = GrayImage::new(40, 40);
        rect(&mut m, 10, 10, 30, 30, OBJECT);
        m.put_pixel(2, 2, Luma([OBJECT]));
        rect(&mut m, 19, 19, 20, 20, 0); // a crack pixel inside
        let c = close_open(&m, 1);
        assert_eq!(c.get_pixel(2, 2)[0], 0);
        assert_eq!(c.get_pixel(19, 19)[0], OBJECT);
        assert_eq!(c.get_pixel(15, 15)[0], OBJECT);
    }
}
