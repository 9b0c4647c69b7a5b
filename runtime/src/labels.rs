//! From logits to a class per pixel of the whole frame.
//!
//! The argmax runs at the net's resolution, over every class (uninformed) or only over the
//! classes the caller says are present plus the background (informed, thesis 7.2). The frame's
//! labels then come from the net's by nearest neighbour wherever the four net pixels around a
//! frame pixel agree, and, on class boundaries only, from the argmax of the bilinearly
//! interpolated logits (half-pixel centres, as the trainer's `Resize`) of the classes those
//! four pixels hold: the full-resolution argmax at a fraction of its cost.

/// Class per pixel of `logits` (`classes × pixels`, channel-major as the net writes them);
/// with `allowed`, only the classes marked there compete (class 0 always does). `best` is
/// scratch of `pixels` values.
pub fn argmax(
    logits: &[f32],
    classes: usize,
    allowed: Option<&[bool]>,
    out: &mut [u8],
    best: &mut [f32],
) {
    let pixels = out.len().min(best.len());
    out.iter_mut().for_each(|v| *v = 0);
    best.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
    for c in 0..classes.min(256) {
        if c > 0 && allowed.is_some_and(|a| !a.get(c).copied().unwrap_or(false)) {
            continue;
        }
        let Some(row) = logits.get(c * pixels..(c + 1) * pixels) else {
            break;
        };
        for ((b, o), &v) in best.iter_mut().zip(out.iter_mut()).zip(row) {
            // NaN never wins: a broken logit leaves the pixel to the classes before it.
            if v > *b {
                *b = v;
                *o = c as u8;
            }
        }
    }
}

/// The softmax probability of each class at each net pixel into `probs` (`classes × pixels`,
/// channel-major like `logits`); with `allowed`, over the classes marked there (class 0
/// always) and 0 for the others, as the informed argmax sees them. A pixel with no finite
/// logit gets 0 everywhere.
pub fn softmax(
    logits: &[f32],
    classes: usize,
    allowed: Option<&[bool]>,
    probs: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    let pixels = probs.len() / classes.max(1);
    probs.iter_mut().for_each(|p| *p = 0.0);
    let counts = |c: usize| c == 0 || allowed.is_none_or(|a| a.get(c).copied().unwrap_or(false));
    let rows = |c: usize| logits.get(c * pixels..(c + 1) * pixels);
    // Row by row (class by class) so that each loop runs over contiguous pixels.
    scratch.clear();
    scratch.resize(2 * pixels, 0.0);
    let (max, sum) = scratch.split_at_mut(pixels);
    max.iter_mut().for_each(|m| *m = f32::NEG_INFINITY);
    for row in (0..classes).filter(|&c| counts(c)).filter_map(rows) {
        for (m, &v) in max.iter_mut().zip(row) {
            if v.is_finite() && v > *m {
                *m = v;
            }
        }
    }
    for c in (0..classes).filter(|&c| counts(c)) {
        let Some(row) = rows(c) else {
            continue;
        };
        let out = &mut probs[c * pixels..(c + 1) * pixels];
        for (((p, s), &v), &m) in out.iter_mut().zip(sum.iter_mut()).zip(row).zip(max.iter()) {
            // No finite logit at the pixel (m = −∞) or this one not finite: no share.
            if v.is_finite() && m.is_finite() {
                *p = (v - m).exp();
                *s += *p;
            }
        }
    }
    for c in 0..classes {
        for (p, &s) in probs[c * pixels..(c + 1) * pixels]
            .iter_mut()
            .zip(sum.iter())
        {
            if s > 0.0 {
                *p /= s;
            }
        }
    }
}

/// One axis of the upsampling: for each frame coordinate the two net coordinates around it
/// and the weight of the second.
#[derive(Debug, Clone)]
struct Axis {
    lo: Vec<u32>,
    hi: Vec<u32>,
    t: Vec<f32>,
}

impl Axis {
    fn new(net: u32, frame: u32) -> Self {
        let scale = net as f32 / frame as f32;
        let last = net.saturating_sub(1) as f32;
        let mut axis = Axis {
            lo: Vec::with_capacity(frame as usize),
            hi: Vec::with_capacity(frame as usize),
            t: Vec::with_capacity(frame as usize),
        };
        for i in 0..frame {
            let u = ((i as f32 + 0.5) * scale - 0.5).clamp(0.0, last);
            let lo = u.floor();
            axis.lo.push(lo as u32);
            axis.hi.push((lo as u32 + 1).min(net.saturating_sub(1)));
            axis.t.push(u - lo);
        }
        axis
    }

    /// The net coordinate nearest frame coordinate `i` (the one whose pixel holds its centre).
    fn nearest(&self, i: usize) -> usize {
        (if self.t[i] >= 0.5 {
            self.hi[i]
        } else {
            self.lo[i]
        }) as usize
    }
}

/// Frames with at least this many pixels are labelled on two threads.
const PARALLEL_PIXELS: usize = 65_536;

/// Scales a net-resolution label map to the frame, refining class boundaries.
#[derive(Debug, Clone)]
pub struct Upsampler {
    net: (u32, u32),
    frame: (u32, u32),
    x: Axis,
    y: Axis,
}

impl Upsampler {
    /// For nets of `net` (width, height) and frames of `frame`.
    pub fn new(net: (u32, u32), frame: (u32, u32)) -> Self {
        let net = (net.0.max(1), net.1.max(1));
        let frame = (frame.0.max(1), frame.1.max(1));
        Upsampler {
            net,
            frame,
            x: Axis::new(net.0, frame.0),
            y: Axis::new(net.1, frame.1),
        }
    }

    /// The frame size it was made for.
    pub fn frame_size(&self) -> (u32, u32) {
        self.frame
    }

    /// Writes the frame's labels into `out` (`frame width × height`); returns how many pixels
    /// were on a boundary (decided from the interpolated logits).
    pub fn run(&self, logits: &[f32], net_labels: &[u8], out: &mut [u8]) -> usize {
        let (nw, nh) = (self.net.0 as usize, self.net.1 as usize);
        let (fw, fh) = (self.frame.0 as usize, self.frame.1 as usize);
        let plane = nw * nh;
        if net_labels.len() != plane || out.len() != fw * fh || logits.len() < plane {
            return 0;
        }
        let classes = logits.len() / plane;
        if fw * fh < PARALLEL_PIXELS || fh < 2 {
            return self.band(logits, net_labels, classes, 0, out);
        }
        // Two bands of frame rows, one per thread.
        let (top, bottom) = out.split_at_mut(fh / 2 * fw);
        std::thread::scope(|scope| {
            let lower = scope.spawn(|| self.band(logits, net_labels, classes, fh / 2, bottom));
            let upper = self.band(logits, net_labels, classes, 0, top);
            // A band's indices come from the axes' own tables: a panic there is a bug, and
            // it stays one, as on one thread.
            upper
                + lower
                    .join()
                    .unwrap_or_else(|e| std::panic::resume_unwind(e))
        })
    }

    /// `class`'s probability (`probs` of [`softmax`] at the net's size) at the net pixel
    /// nearest frame pixel `(fx, fy)`; 0 outside.
    pub fn probability(&self, probs: &[f32], class: u8, fx: usize, fy: usize) -> f32 {
        let nw = self.net.0 as usize;
        let plane = nw * self.net.1 as usize;
        if fx >= self.frame.0 as usize || fy >= self.frame.1 as usize {
            return 0.0;
        }
        probs
            .get(usize::from(class) * plane + self.y.nearest(fy) * nw + self.x.nearest(fx))
            .copied()
            .unwrap_or(0.0)
    }

    /// Per instance of `map` (index + 1 per frame pixel, 0 none) of class `class_of[index]`:
    /// the mean over its pixels of that class's probability at the net pixel nearest each one
    /// (`probs` of [`softmax`] at the net's size). `sums` is scratch. A map of another size
    /// scores every instance 0.
    pub fn instance_scores(
        &self,
        map: &[u32],
        probs: &[f32],
        class_of: &[u8],
        sums: &mut Vec<(f64, u64)>,
    ) -> Vec<f64> {
        let (fw, fh) = (self.frame.0 as usize, self.frame.1 as usize);
        let nw = self.net.0 as usize;
        let plane = nw * self.net.1 as usize;
        sums.clear();
        sums.resize(class_of.len(), (0.0, 0));
        if map.len() != fw * fh {
            return vec![0.0; class_of.len()];
        }
        for (fy, row) in map.chunks_exact(fw).enumerate() {
            let net_row = self.y.nearest(fy) * nw;
            for (fx, &id) in row.iter().enumerate() {
                let Some(k) = (id as usize).checked_sub(1) else {
                    continue;
                };
                let (Some(&c), Some(s)) = (class_of.get(k), sums.get_mut(k)) else {
                    continue;
                };
                let p = probs.get(usize::from(c) * plane + net_row + self.x.nearest(fx));
                s.0 += f64::from(p.copied().unwrap_or(0.0));
                s.1 += 1;
            }
        }
        sums.iter()
            .map(|&(sum, n)| if n == 0 { 0.0 } else { sum / n as f64 })
            .collect()
    }

    /// Frame rows `first..` (as many as `out` holds) of [`Upsampler::run`]; returns the
    /// boundary pixels among them.
    fn band(
        &self,
        logits: &[f32],
        net_labels: &[u8],
        classes: usize,
        first: usize,
        out: &mut [u8],
    ) -> usize {
        let nw = self.net.0 as usize;
        let fw = self.frame.0 as usize;
        let plane = nw * self.net.1 as usize;
        let mut boundary = 0;
        for (i, row) in out.chunks_exact_mut(fw).enumerate() {
            let fy = first + i;
            let (y0, y1, ty) = (self.y.lo[fy] as usize, self.y.hi[fy] as usize, self.y.t[fy]);
            for (fx, o) in row.iter_mut().enumerate() {
                let (x0, x1, tx) = (self.x.lo[fx] as usize, self.x.hi[fx] as usize, self.x.t[fx]);
                let idx = [y0 * nw + x0, y0 * nw + x1, y1 * nw + x0, y1 * nw + x1];
                let l = idx.map(|i| net_labels[i]);
                if l[0] == l[1] && l[0] == l[2] && l[0] == l[3] {
                    *o = l[0];
                    continue;
                }
                boundary += 1;
                let w = [
                    (1.0 - tx) * (1.0 - ty),
                    tx * (1.0 - ty),
                    (1.0 - tx) * ty,
                    tx * ty,
                ];
                // The nearest net pixel's class unless an interpolated logit beats it.
                let nearest = l[usize::from(tx >= 0.5) + 2 * usize::from(ty >= 0.5)];
                let (mut best_c, mut best_v) = (nearest, f32::NEG_INFINITY);
                for (k, &c) in l.iter().enumerate() {
                    if l[..k].contains(&c) || usize::from(c) >= classes {
                        continue;
                    }
                    let base = usize::from(c) * plane;
                    let v: f32 = idx
                        .iter()
                        .zip(&w)
                        .map(|(&i, &wi)| wi * logits[base + i])
                        .sum();
                    if v > best_v {
                        best_v = v;
                        best_c = c;
                    }
                }
                *o = best_c;
            }
        }
        boundary
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_sums_to_one_over_the_classes_that_compete() {
        // 3 classes × 2 pixels; the second pixel has a NaN for class 1.
        let logits = [0.0, 1.0, 1.0, f32::NAN, 2.0, 1.0];
        let mut p = [0.0f32; 6];
        let mut scratch = Vec::new();
        softmax(&logits, 3, None, &mut p, &mut scratch);
        let e = [1.0f32, 1f32.exp(), 2f32.exp()];
        let s = e.iter().sum::<f32>();
        for c in 0..3 {
            assert!((p[c * 2] - e[c] / s).abs() < 1e-6, "{p:?}");
        }
        // Pixel 1: classes 0 and 2 only (logits 1, 1).
        assert!((p[1] - 0.5).abs() < 1e-6 && p[3] == 0.0 && (p[5] - 0.5).abs() < 1e-6);
        // Informed: class 2 left out.
        softmax(&logits, 3, Some(&[true, true, false]), &mut p, &mut scratch);
        assert!((p[0] + p[2] - 1.0).abs() < 1e-6 && p[4] == 0.0, "{p:?}");
        // No finite logit at all: zeros, no NaN.
        softmax(&[f32::NAN; 6], 3, None, &mut p, &mut scratch);
        assert!(p.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn an_instance_scores_its_classes_mean_probability() {
        // Net 2 × 1, frame 4 × 2: the left half of the frame sees net pixel 0, the right 1.
        // Class 1's probability: 0.9 at pixel 0, 0.3 at pixel 1.
        let probs = [0.1, 0.7, 0.9, 0.3];
        // Instance 1: the left half (4 px); instance 2: one pixel on the right.
        let map = [1, 1, 0, 2, 1, 1, 0, 0];
        let mut sums = Vec::new();
        let up = Upsampler::new((2, 1), (4, 2));
        let s = up.instance_scores(&map, &probs, &[1, 1], &mut sums);
        assert!(
            (s[0] - 0.9).abs() < 1e-6 && (s[1] - 0.3).abs() < 1e-6,
            "{s:?}"
        );
        // A map of the wrong size, or an instance with no pixel, scores 0 without panicking.
        let s = up.instance_scores(&map[..3], &probs, &[1, 1], &mut sums);
        assert_eq!(s, vec![0.0, 0.0]);
        let s = up.instance_scores(&map, &probs, &[1, 1, 1], &mut sums);
        assert_eq!(s[2], 0.0);
    }

    #[test]
    fn informed_argmax_only_lets_present_classes_compete() {
        // 3 classes × 2 pixels: class 2 wins both uninformed.
        let logits = [0.0, 0.0, 1.0, 5.0, 9.0, 9.0];
        let (mut out, mut best) = ([0u8; 2], [0f32; 2]);
        argmax(&logits, 3, None, &mut out, &mut best);
        assert_eq!(out, [2, 2]);
        argmax(&logits, 3, Some(&[false, true, false]), &mut out, &mut best);
        assert_eq!(out, [1, 1]);
        // A NaN logit never wins.
        let logits = [0.0, 0.0, f32::NAN, 1.0];
        argmax(&logits, 2, None, &mut out, &mut best);
        assert_eq!(out, [0, 1]);
    }

    #[test]
    fn two_bands_label_as_one() {
        let (nw, nh, fw, fh) = (40usize, 30usize, 320usize, 240usize);
        assert!(fw * fh >= PARALLEL_PIXELS);
        // Three classes whose logits are waves of different phase: many boundaries.
        let logits: Vec<f32> = (0..3 * nw * nh)
            .map(|i| {
                let (c, p) = (i / (nw * nh), i % (nw * nh));
                let (x, y) = ((p % nw) as f32, (p / nw) as f32);
                (x * 0.4 + c as f32 * 2.1).sin() + (y * 0.3 - c as f32).cos()
            })
            .collect();
        let (mut net, mut best) = (vec![0u8; nw * nh], vec![0f32; nw * nh]);
        argmax(&logits, 3, None, &mut net, &mut best);
        let up = Upsampler::new((nw as u32, nh as u32), (fw as u32, fh as u32));
        let mut two = vec![0u8; fw * fh];
        let b2 = up.run(&logits, &net, &mut two);
        let mut one = vec![0u8; fw * fh];
        let b1 = up.band(&logits, &net, 3, 0, &mut one);
        assert_eq!((b1, &one), (b2, &two));
        assert!(b2 > 1000, "{b2} boundary pixels");
    }

    #[test]
    fn upsampling_matches_full_resolution_argmax_of_interpolated_logits() {
        // Two classes whose logits are smooth ramps: the boundary lies between net pixels.
        let (nw, nh, fw, fh) = (8usize, 6usize, 16usize, 12usize);
        let mut logits = vec![0f32; 2 * nw * nh];
        for y in 0..nh {
            for x in 0..nw {
                logits[y * nw + x] = 3.3 - x as f32 + 0.3 * y as f32;
                logits[nw * nh + y * nw + x] = 0.0;
            }
        }
        let (mut net, mut best) = (vec![0u8; nw * nh], vec![0f32; nw * nh]);
        argmax(&logits, 2, None, &mut net, &mut best);
        let up = Upsampler::new((nw as u32, nh as u32), (fw as u32, fh as u32));
        let mut out = vec![0u8; fw * fh];
        let boundary = up.run(&logits, &net, &mut out);
        assert!(boundary > 0 && boundary < fw * fh / 2, "{boundary}");
        // Reference: interpolate every class everywhere, then argmax.
        for fy in 0..fh {
            for fx in 0..fw {
                let u = ((fx as f32 + 0.5) * 0.5 - 0.5).clamp(0.0, (nw - 1) as f32);
                let v = ((fy as f32 + 0.5) * 0.5 - 0.5).clamp(0.0, (nh - 1) as f32);
                let ramp = 3.3 - u + 0.3 * v;
                let want = u8::from(ramp < 0.0);
                assert_eq!(out[fy * fw + fx], want, "pixel ({fx}, {fy}) ramp {ramp}");
            }
        }
    }

    #[test]
    fn refuses_mismatched_buffers_without_panicking() {
        let up = Upsampler::new((4, 4), (8, 8));
        let mut out = vec![7u8; 64];
        assert_eq!(up.run(&[0.0; 16], &[0; 15], &mut out), 0);
        assert_eq!(up.run(&[0.0; 3], &[0; 16], &mut out), 0);
        // A one-pixel net and a one-pixel frame work.
        let up = Upsampler::new((1, 1), (1, 1));
        let mut one = [9u8];
        up.run(&[0.5, 1.0], &[1], &mut one);
        assert_eq!(one, [1]);
    }
}
