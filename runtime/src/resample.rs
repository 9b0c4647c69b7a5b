//! Scaling a colour frame to the network's input, normalised, straight into the input tensor.
//!
//! The same separable triangle (bilinear, widened by the scale factor when shrinking) filter as
//! `image::imageops::resize(…, FilterType::Triangle)` — what the trainer's evaluation uses —
//! with the taps computed once per frame size, and the per-channel normalisation of the net's
//! `kreisel.input` applied on the way out: no per-frame allocation.

use image::RgbImage;
use kreisel_models::onnx::InputSpec;

/// The taps of one output coordinate: `weights` over source indices `start..`.
#[derive(Debug, Clone)]
struct Taps {
    start: Vec<u32>,
    len: Vec<u32>,
    /// `max_len` weights per output coordinate, normalised to sum 1.
    weights: Vec<f32>,
    max_len: usize,
}

impl Taps {
    fn new(src: u32, dst: u32) -> Self {
        let ratio = src as f32 / dst as f32;
        let sratio = ratio.max(1.0);
        let support = sratio; // the triangle's support is 1
        let mut spans = Vec::with_capacity(dst as usize);
        for out in 0..dst {
            let centre = (out as f32 + 0.5) * ratio;
            let left = ((centre - support).floor() as i64).clamp(0, i64::from(src) - 1);
            let right = ((centre + support).ceil() as i64).clamp(left + 1, i64::from(src));
            let centre = centre - 0.5;
            let mut w: Vec<f32> = (left..right)
                .map(|i| {
                    let x = ((i as f32 - centre) / sratio).abs();
                    if x < 1.0 {
                        1.0 - x
                    } else {
                        0.0
                    }
                })
                .collect();
            let sum: f32 = w.iter().sum();
            if sum > 0.0 {
                w.iter_mut().for_each(|v| *v /= sum);
            } else {
                w.iter_mut().for_each(|v| *v = 1.0 / (right - left) as f32);
            }
            spans.push((left as u32, w));
        }
        let max_len = spans.iter().map(|(_, w)| w.len()).max().unwrap_or(1);
        let mut taps = Taps {
            start: Vec::with_capacity(dst as usize),
            len: Vec::with_capacity(dst as usize),
            weights: vec![0.0; max_len * dst as usize],
            max_len,
        };
        for (i, (start, w)) in spans.into_iter().enumerate() {
            taps.start.push(start);
            taps.len.push(w.len() as u32);
            taps.weights[i * max_len..i * max_len + w.len()].copy_from_slice(&w);
        }
        taps
    }

    #[inline]
    fn get(&self, i: usize) -> (usize, &[f32]) {
        let n = self.len[i] as usize;
        let w = &self.weights[i * self.max_len..i * self.max_len + n];
        (self.start[i] as usize, w)
    }
}

/// Scales `src_width × src_height` RGB frames to a net's input.
#[derive(Debug, Clone)]
pub struct Resampler {
    src: (u32, u32),
    dst: (u32, u32),
    rows: Taps,
    cols: Taps,
    /// The vertical pass, one source row (`src width × 3`) per band of output rows.
    scratch: Vec<f32>,
}

impl Resampler {
    /// A resampler from `src` (width, height) to `dst`; both must be non-empty.
    pub fn new(src: (u32, u32), dst: (u32, u32)) -> Self {
        let (sw, sh) = (src.0.max(1), src.1.max(1));
        let (dw, dh) = (dst.0.max(1), dst.1.max(1));
        Resampler {
            src: (sw, sh),
            dst: (dw, dh),
            rows: Taps::new(sh, dh),
            cols: Taps::new(sw, dw),
            scratch: vec![0.0; 2 * sw as usize * 3],
        }
    }

    /// The source size it was made for.
    pub fn source_size(&self) -> (u32, u32) {
        self.src
    }

    /// Scales `rgb` (of [`Self::source_size`]) and writes the normalised values into `out`
    /// (`3 × dst height × dst width`, channel-major). Returns false, writing nothing, when the
    /// sizes do not fit.
    pub fn run(&mut self, rgb: &RgbImage, spec: &InputSpec, out: &mut [f32]) -> bool {
        let sw = self.src.0 as usize;
        let (dw, dh) = (self.dst.0 as usize, self.dst.1 as usize);
        if rgb.dimensions() != self.src || out.len() != 3 * dw * dh {
            return false;
        }
        let plane = dw * dh;
        let norm = Normalise {
            scale: std::array::from_fn(|c| spec.pixel_scale / spec.std[c]),
            offset: std::array::from_fn(|c| spec.mean[c] / spec.std[c]),
        };
        let src = Source {
            raw: rgb.as_raw(),
            row_len: sw * 3,
            rows: &self.rows,
            cols: &self.cols,
        };
        let (r, rest) = out.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        if plane < PARALLEL_PIXELS || dh < 2 {
            src.band(0, &mut self.scratch[..src.row_len], [r, g, b], &norm);
            return true;
        }
        // Two bands of output rows, one per thread: each row depends on its taps alone.
        let mid = dh / 2;
        let (s0, s1) = self.scratch.split_at_mut(src.row_len);
        let (r0, r1) = r.split_at_mut(mid * dw);
        let (g0, g1) = g.split_at_mut(mid * dw);
        let (b0, b1) = b.split_at_mut(mid * dw);
        std::thread::scope(|scope| {
            let (src, norm) = (&src, &norm);
            scope.spawn(move || src.band(mid, s1, [r1, g1, b1], norm));
            src.band(0, s0, [r0, g0, b0], norm);
        });
        true
    }
}

/// Frames with at least this many output pixels are scaled on two threads (the net's input:
/// 320 × 240 is 76 800; a pose crop, 96 × 96, stays on its own thread).
const PARALLEL_PIXELS: usize = 32_768;

/// The per-channel normalisation on the way out.
struct Normalise {
    scale: [f32; 3],
    offset: [f32; 3],
}

/// The source image and the taps of both passes.
struct Source<'a> {
    raw: &'a [u8],
    row_len: usize,
    rows: &'a Taps,
    cols: &'a Taps,
}

impl Source<'_> {
    /// Output rows `first..first + planes[0].len() / width` into the three planes, through
    /// `scratch` (one source-width row, reused row after row).
    fn band(&self, first: usize, scratch: &mut [f32], planes: [&mut [f32]; 3], norm: &Normalise) {
        let row_len = self.row_len;
        let dw = self.cols.start.len();
        let [pr, pg, pb] = planes;
        let acc = &mut scratch[..row_len];
        for i in 0..pr.len() / dw.max(1) {
            let (start, w) = self.rows.get(first + i);
            acc.iter_mut().for_each(|v| *v = 0.0);
            for (k, &wk) in w.iter().enumerate() {
                let src_row = &self.raw[(start + k) * row_len..(start + k + 1) * row_len];
                for (a, &s) in acc.iter_mut().zip(src_row) {
                    *a += wk * f32::from(s);
                }
            }
            let base = i * dw;
            for ox in 0..dw {
                let (start, w) = self.cols.get(ox);
                let mut v = [0f32; 3];
                for (k, &wk) in w.iter().enumerate() {
                    let p = &acc[(start + k) * 3..(start + k) * 3 + 3];
                    v[0] += wk * p[0];
                    v[1] += wk * p[1];
                    v[2] += wk * p[2];
                }
                pr[base + ox] = v[0] * norm.scale[0] - norm.offset[0];
                pg[base + ox] = v[1] * norm.scale[1] - norm.offset[1];
                pb[base + ox] = v[2] * norm.scale[2] - norm.offset[2];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::imageops::{resize, FilterType};

    #[test]
    fn matches_image_crates_triangle_resize_within_rounding() {
        let src = RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, ((x * y) % 251) as u8])
        });
        let spec = InputSpec {
            width: 32,
            height: 24,
            mean: [0.0; 3],
            std: [1.0; 3],
            pixel_scale: 1.0,
            ..InputSpec::default()
        };
        let mut out = vec![0.0; 3 * 32 * 24];
        let mut r = Resampler::new((64, 48), (32, 24));
        assert!(r.run(&src, &spec, &mut out));
        let reference = resize(&src, 32, 24, FilterType::Triangle);
        for (i, p) in reference.pixels().enumerate() {
            for c in 0..3 {
                let d = (out[c * 32 * 24 + i] - f32::from(p[c])).abs();
                assert!(
                    d <= 0.51,
                    "pixel {i} channel {c}: {} vs {}",
                    out[c * 768 + i],
                    p[c]
                );
            }
        }
    }

    #[test]
    fn two_bands_give_the_values_of_one() {
        let src = RgbImage::from_fn(640, 480, |x, y| {
            image::Rgb([
                (x % 256) as u8,
                (y % 256) as u8,
                ((x * 7 + y * 3) % 256) as u8,
            ])
        });
        let spec = InputSpec::default();
        let (dw, dh) = (320, 240);
        assert!(dw * dh >= PARALLEL_PIXELS);
        let mut r = Resampler::new((640, 480), (dw as u32, dh as u32));
        let mut two = vec![0.0; 3 * dw * dh];
        assert!(r.run(&src, &spec, &mut two));
        let mut one = vec![0.0; 3 * dw * dh];
        let norm = Normalise {
            scale: std::array::from_fn(|c| spec.pixel_scale / spec.std[c]),
            offset: std::array::from_fn(|c| spec.mean[c] / spec.std[c]),
        };
        let source = Source {
            raw: src.as_raw(),
            row_len: 640 * 3,
            rows: &r.rows,
            cols: &r.cols,
        };
        let (pr, rest) = one.split_at_mut(dw * dh);
        let (pg, pb) = rest.split_at_mut(dw * dh);
        source.band(0, &mut vec![0.0; 640 * 3], [pr, pg, pb], &norm);
        assert_eq!(one, two);
        assert!(two.iter().any(|&v| v != two[0]));
    }

    #[test]
    fn normalises_per_channel_and_refuses_other_sizes() {
        let src = RgbImage::from_pixel(10, 10, image::Rgb([255, 0, 51]));
        let spec = InputSpec {
            width: 8,
            height: 8,
            ..InputSpec::default()
        };
        let mut out = vec![0.0; 3 * 64];
        let mut r = Resampler::new((10, 10), (8, 8));
        assert!(r.run(&src, &spec, &mut out));
        let want = spec.normalise([255, 0, 51]);
        for c in 0..3 {
            assert!((out[c * 64 + 9] - want[c]).abs() < 1e-4);
        }
        assert!(!r.run(&RgbImage::new(11, 10), &spec, &mut out));
        assert!(!r.run(&src, &spec, &mut out[..10]));
    }
}
