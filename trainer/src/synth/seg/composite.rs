//! Compositing: pasting placed instances farthest first into the scene's colour, label,
//! instance and depth buffers, with colour jitter and edge blending.

use super::placement::{Cutout, Placement};
use super::{Blend, SegInstanceRecord};
use crate::synth::warp::Affine2;
use image::{GrayImage, RgbImage, RgbaImage};

/// The colour jitter: saturation about the luma (Rec. 601), then a gain per channel, clamped
/// to 0–255.
#[inline]
pub fn jitter_colour(c: [f32; 3], gain: [f32; 3], saturation: f32) -> [f32; 3] {
    let l = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
    let mut out = [0.0; 3];
    for k in 0..3 {
        out[k] = ((l + saturation * (c[k] - l)) * gain[k]).clamp(0.0, 255.0);
    }
    out
}

/// Rounds a colour value to 8 bits (clamped; `+ 0.5` and truncation: no libm call).
#[inline]
pub(crate) fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 255.0) + 0.5) as u8
}

/// `v.floor()` without the libm call (exact for |v| < 2⁵³).
#[inline]
pub(crate) fn floor_f64(v: f64) -> f64 {
    let t = v as i64 as f64;
    if t > v {
        t - 1.0
    } else {
        t
    }
}

/// [`crate::synth::warp::sample_rgba`]'s alpha and, where it is at least 0.5, its colour: the same
/// taps and weights as [`crate::synth::warp::bilinear_taps`] and the same arithmetic in the same order
/// (so the same bits), reading the buffer directly.
#[inline(always)]
pub(crate) fn sample_masked(img: &RgbaImage, x: f64, y: f64) -> Option<[f32; 3]> {
    let (fx, fy) = (x - 0.5, y - 0.5);
    let (x0, y0) = (floor_f64(fx), floor_f64(fy));
    let (tx, ty) = ((fx - x0) as f32, (fy - y0) as f32);
    let (w, h) = (img.width() as f64, img.height() as f64);
    let raw = img.as_raw();
    let stride = img.width() as usize;
    let weights = [
        (1.0 - tx) * (1.0 - ty),
        tx * (1.0 - ty),
        (1.0 - tx) * ty,
        tx * ty,
    ];
    let mut idx = [usize::MAX; 4];
    for (k, (dx, dy)) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)]
        .into_iter()
        .enumerate()
    {
        let (px, py) = (x0 + dx, y0 + dy);
        if px >= 0.0 && py >= 0.0 && px < w && py < h && weights[k] != 0.0 {
            idx[k] = 4 * (py as usize * stride + px as usize);
        }
    }
    // Integer test first: no tap on the mask, no alpha (most rejected pixels).
    let on_mask = |k: usize| idx[k] != usize::MAX && raw[idx[k] + 3] != 0;
    if !(on_mask(0) || on_mask(1) || on_mask(2) || on_mask(3)) {
        return None;
    }
    let mut alpha = 0.0f32;
    for k in 0..4 {
        if idx[k] != usize::MAX {
            alpha += weights[k] * raw[idx[k] + 3] as f32 / 255.0;
        }
    }
    if alpha < 0.5 {
        return None;
    }
    let mut acc = [0.0f32; 3];
    for k in 0..4 {
        if idx[k] != usize::MAX {
            let p = &raw[idx[k]..idx[k] + 4];
            let a = weights[k] * p[3] as f32 / 255.0;
            acc[0] += a * p[0] as f32;
            acc[1] += a * p[1] as f32;
            acc[2] += a * p[2] as f32;
        }
    }
    Some([acc[0] / alpha, acc[1] / alpha, acc[2] / alpha])
}

/// The output layers a paste writes.
pub(crate) struct Layers<'a> {
    pub(crate) rgb: &'a mut RgbImage,
    pub(crate) labels: &'a mut GrayImage,
    pub(crate) instances: &'a mut GrayImage,
    pub(crate) depth_m: Option<&'a mut [f32]>,
}

/// Per-instance buffers over its destination box, reused between instances.
#[derive(Default)]
pub(crate) struct Scratch {
    pub(crate) mask: Vec<u8>,
    pub(crate) colour: Vec<[f32; 3]>,
    pub(crate) alpha: Vec<f32>,
    pub(crate) premul: [Vec<f32>; 3],
    pub(crate) tmp: Vec<f32>,
    /// Depth of the mask's pixels.
    pub(crate) depth: Vec<f32>,
}

/// The columns `[lo, hi)` within `[x0, x1)` of the row with pixel centres at `yc` whose centres
/// map into the cut-out `[0, cw] × [0, ch]` widened by a pixel (outside it the bilinear alpha is
/// 0); one more pixel on each side for rounding.
pub(crate) fn row_span(t: &Affine2, yc: f64, x0: i64, x1: i64, cw: f64, ch: f64) -> (i64, i64) {
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    for (r, limit) in [(0, cw), (1, ch)] {
        let a = t.m[r][0];
        let c = t.m[r][1] * yc + t.m[r][2];
        if a.abs() < 1e-12 {
            if c < -1.0 || c > limit + 1.0 {
                return (x0, x0);
            }
            continue;
        }
        let (u, v) = ((-1.0 - c) / a, (limit + 1.0 - c) / a);
        lo = lo.max(u.min(v));
        hi = hi.min(u.max(v));
    }
    if lo.is_nan() || hi.is_nan() || lo > hi {
        return (x0, x0);
    }
    let first = ((lo - 0.5).ceil() as i64 - 1).max(x0);
    let last = ((hi - 0.5).floor() as i64 + 2).min(x1);
    (first, last.max(first))
}

/// Pastes one instance as `id` into the layers (of the scene's size); `None` when none of its
/// mask falls inside the image.
pub(crate) fn paste(
    p: &Placement,
    id: u8,
    out: &mut Layers,
    s: &mut Scratch,
) -> Option<SegInstanceRecord> {
    let (width, height) = (
        i64::from(out.labels.width()),
        i64::from(out.labels.height()),
    );
    let rec = &p.record;
    let (cw, ch) = (p.cutout.rgba.width() as f64, p.cutout.rgba.height() as f64);
    let from_source = p.to_source.inverse()?;
    let (bx0, by0, bx1, by1) = from_source.bounds_of(0.0, 0.0, cw, ch);
    let (kernel, radius) = match rec.blend {
        Blend::None => (None, 0i64),
        Blend::Gaussian { sigma_px } => {
            let (k, r) = gaussian_kernel(sigma_px);
            (Some(k), r)
        }
    };
    // The box (padded by the blur radius) clipped to the image widened by the radius, so the
    // blur near the border sees the mask beyond it.
    let lo = -radius;
    let x0 = ((bx0.floor() as i64) - radius - 1).max(lo);
    let y0 = ((by0.floor() as i64) - radius - 1).max(lo);
    let x1 = ((bx1.ceil() as i64) + radius + 1).min(width + radius);
    let y1 = ((by1.ceil() as i64) + radius + 1).min(height + radius);
    if x1 <= x0 || y1 <= y0 {
        return None;
    }
    let (w, h) = ((x1 - x0) as usize, (y1 - y0) as usize);
    let t = &p.to_source;
    let shift = (rec.distance_m - p.cutout.distance_m) as f32;
    let class = rec.class_id;
    let sz = width as usize;
    let inside = |x: i64, y: i64| x >= 0 && y >= 0 && x < width && y < height;
    let depth_of = |sx: f64, sy: f64| {
        source_depth(&p.cutout, sx, sy)
            .map(|v| (v + shift).max(0.0))
            .unwrap_or(0.0)
    };
    let mut pasted = 0u32;
    let Some(kernel) = kernel else {
        // Hard paste: one pass over the rows' spans, writing where the mask is.
        let rgb: &mut [u8] = out.rgb.as_mut();
        let labels: &mut [u8] = out.labels.as_mut();
        let instances: &mut [u8] = out.instances.as_mut();
        let mut depth = out.depth_m.as_deref_mut();
        for y in y0.max(0)..y1.min(height) {
            let (lo, hi) = row_span(t, y as f64 + 0.5, x0.max(0), x1.min(width), cw, ch);
            for x in lo..hi {
                let (sx, sy) = t.apply(x as f64 + 0.5, y as f64 + 0.5);
                let Some(c) = sample_masked(p.cutout.rgba, sx, sy) else {
                    continue;
                };
                let c = jitter_colour(c, rec.gain, rec.saturation);
                let k = y as usize * sz + x as usize;
                rgb[3 * k] = to_u8(c[0]);
                rgb[3 * k + 1] = to_u8(c[1]);
                rgb[3 * k + 2] = to_u8(c[2]);
                labels[k] = class;
                instances[k] = id;
                if let Some(d) = depth.as_deref_mut() {
                    d[k] = depth_of(sx, sy);
                }
                pasted += 1;
            }
        }
        return (pasted > 0).then(|| {
            let mut rec = rec.clone();
            rec.instance = id;
            rec.pasted_px = pasted;
            rec
        });
    };
    // Blurred edges: the hard mask and its colour over the (padded) box first.
    let n = w * h;
    s.mask.clear();
    s.mask.resize(n, 0);
    s.colour.clear();
    s.colour.resize(n, [0.0; 3]);
    s.depth.clear();
    s.depth.resize(n, 0.0);
    let with_depth = out.depth_m.is_some();
    for j in 0..h {
        let y = y0 + j as i64;
        let (lo, hi) = row_span(t, y as f64 + 0.5, x0, x1, cw, ch);
        for x in lo..hi {
            let (sx, sy) = t.apply(x as f64 + 0.5, y as f64 + 0.5);
            if let Some(c) = sample_masked(p.cutout.rgba, sx, sy) {
                let k = j * w + (x - x0) as usize;
                s.mask[k] = 1;
                s.colour[k] = jitter_colour(c, rec.gain, rec.saturation);
                if inside(x, y) {
                    pasted += 1;
                    if with_depth {
                        s.depth[k] = depth_of(sx, sy);
                    }
                }
            }
        }
    }
    if pasted == 0 {
        return None;
    }
    s.alpha.clear();
    s.alpha.extend(s.mask.iter().map(|&m| m as f32));
    for c in 0..3 {
        let premul = &mut s.premul[c];
        premul.clear();
        premul.extend(
            s.mask
                .iter()
                .zip(&s.colour)
                .map(|(&m, col)| m as f32 * col[c]),
        );
    }
    blur(&mut s.alpha, w, h, &kernel, &mut s.tmp);
    for c in 0..3 {
        blur(&mut s.premul[c], w, h, &kernel, &mut s.tmp);
    }
    let rgb: &mut [u8] = out.rgb.as_mut();
    let labels: &mut [u8] = out.labels.as_mut();
    let instances: &mut [u8] = out.instances.as_mut();
    let mut depth = out.depth_m.as_deref_mut();
    // Only the part inside the image.
    for y in y0.max(0)..y1.min(height) {
        let j = (y - y0) as usize;
        for x in x0.max(0)..x1.min(width) {
            let kb = j * w + (x - x0) as usize;
            let a = s.alpha[kb].min(1.0);
            let m = s.mask[kb] != 0;
            let k = y as usize * sz + x as usize;
            if a > 1e-4 {
                // Inside the mask the object's own colour; outside, the blurred colour of the
                // mask's edge (never the rig background the cut-out came with).
                let src = if m {
                    s.colour[kb]
                } else {
                    let a = s.alpha[kb];
                    [
                        s.premul[0][kb] / a,
                        s.premul[1][kb] / a,
                        s.premul[2][kb] / a,
                    ]
                };
                for q in 0..3 {
                    let bg = rgb[3 * k + q] as f32;
                    rgb[3 * k + q] = to_u8(a * src[q] + (1.0 - a) * bg);
                }
            }
            if m {
                labels[k] = class;
                instances[k] = id;
                if let Some(d) = depth.as_deref_mut() {
                    d[k] = s.depth[kb];
                }
            }
        }
    }
    let mut rec = rec.clone();
    rec.instance = id;
    rec.pasted_px = pasted;
    Some(rec)
}

/// The cut-out's measured depth at the pixel containing `(x, y)` (`None`: none there).
pub(crate) fn source_depth(c: &Cutout, x: f64, y: f64) -> Option<f32> {
    let d = c.depth_m?;
    let (px, py) = crate::synth::warp::nearest(x, y, c.rgba.width(), c.rgba.height())?;
    let v = *d.get((py * c.rgba.width() + px) as usize)?;
    (v > 0.0).then_some(v)
}

/// Normalised gaussian taps for `sigma_px` and their radius (`ceil(3σ)`).
pub(crate) fn gaussian_kernel(sigma_px: f64) -> (Vec<f32>, i64) {
    let sigma = sigma_px.max(0.1);
    let r = (3.0 * sigma).ceil() as i64;
    let mut k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let sum: f32 = k.iter().sum();
    for v in &mut k {
        *v /= sum;
    }
    (k, r)
}

/// Separable blur of a `w × h` buffer with `kernel` (zero outside the buffer). Written as
/// whole-row multiply-adds so the compiler vectorises it.
pub(crate) fn blur(data: &mut [f32], w: usize, h: usize, kernel: &[f32], tmp: &mut Vec<f32>) {
    let r = kernel.len() / 2;
    // Horizontal: each row into a zero-padded line, then taps as shifted slices.
    let mut line = vec![0.0f32; w + 2 * r];
    tmp.clear();
    tmp.resize(w * h, 0.0);
    for y in 0..h {
        line[r..r + w].copy_from_slice(&data[y * w..(y + 1) * w]);
        let out = &mut tmp[y * w..(y + 1) * w];
        for (t, &kv) in kernel.iter().enumerate() {
            for (o, &v) in out.iter_mut().zip(&line[t..t + w]) {
                *o += kv * v;
            }
        }
    }
    // Vertical: each output row is a weighted sum of the rows around it.
    data.fill(0.0);
    for y in 0..h {
        let out = &mut data[y * w..(y + 1) * w];
        for (t, &kv) in kernel.iter().enumerate() {
            let yy = y as i64 + t as i64 - r as i64;
            if yy < 0 || yy >= h as i64 {
                continue;
            }
            let src = &tmp[yy as usize * w..(yy as usize + 1) * w];
            for (o, &v) in out.iter_mut().zip(src) {
                *o += kv * v;
            }
        }
    }
}
