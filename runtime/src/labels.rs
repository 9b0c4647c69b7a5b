//! From logits to a class per pixel of the whole frame.
//!
//! The argmax runs at the net's resolution, over every class (uninformed) or only over the
//! classes the caller says are present plus the background (informed, thesis 7.2). The frame's
//! labels then come from the net's by nearest neighbour wherever the four net pixels around a
//! frame pixel agree, and, on class boundaries only, from the argmax of the bilinearly
//! interpolated logits (half-pixel centres, as the trainer's `Resize`) of the classes those
//! four pixels hold: the full-resolution argmax at a fraction of its cost.
//!
//! With the frame's colour ([`Upsampler::run_guided`]; the pipeline's masks take these edges
//! unless `RunOptions::bilinear_labels` says otherwise, while its instances are parted on
//! [`Upsampler::run`]'s labels, see `Components::adopt`) the boundaries follow the image instead: a joint bilateral upsampling (Kopf et al. 2007) of the logits,
//! each frame pixel's logits the mean of the [`GUIDE_TAPS`]² net pixels around it weighted by
//! their distance ([`GUIDE_SIGMA_NET_PX`]) and by how far the frame pixel's colour lies from
//! each net pixel's mean colour ([`GUIDE_SIGMA_RGB`]). A net pixel covers 8 × 8 frame pixels of
//! a 640 × 480 frame through a 320 × 240 net; where an object's edge crosses it, the colour says
//! on which side a frame pixel lies. Only pixels whose bilinear taps hold more than one class
//! are computed (the others keep that class), over the [`GUIDE_TAPS`]² net pixels around them.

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

/// Net pixels per axis that [`Upsampler::run_guided`] mixes for a frame pixel: the four around
/// it (one beyond the bilinear resize's support on each side). Measured (BENCHMARKS.md
/// "Runtime", "Class boundaries guided by the frame's colour"; a demo's onboarded nets, 20 bin
/// scenes of six objects) on the net's labels, a Python probe: mIoU 0.806 bilinear, 0.836 with
/// 2 × 2 taps, 0.846 with 4 × 4 everywhere, 0.851 with 6 × 6; 4 × 4 only at the pixels whose
/// 2 × 2 bilinear taps disagree (as the runtime computes it) 0.844. Everywhere, 4 × 4 cost about
/// 15 ms per 640 × 480 frame in the runtime; only there, about a millisecond (session 35).
pub const GUIDE_TAPS: usize = 4;

/// Spatial spread of [`Upsampler::run_guided`]'s weights, in net pixels (the probe: 0.5 and
/// 1.0 alike with two taps; with four, 1.5 0.8437 against 1.0 0.8424).
pub const GUIDE_SIGMA_NET_PX: f32 = 1.5;

/// Colour spread of [`Upsampler::run_guided`]'s weights: the Euclidean distance in 8-bit RGB
/// at which a tap's weight falls to `e^-1/2` (the probe, two taps: 8 → 0.830, 12 → 0.834,
/// 20 → 0.836; spatial weights alone, no colour, lose instead of gain).
pub const GUIDE_SIGMA_RGB: f32 = 15.0;

/// Squared colour distances per step of [`Upsampler`]'s range-weight table, which ends where
/// the weight is below `e^-12`.
const RANGE_STEP: f32 = 4.0;

/// One axis of the upsampling: for each frame coordinate the two net coordinates around it
/// and the weight of the second; and the [`GUIDE_TAPS`] net coordinates of the guided
/// upsampling (clamped to the net) with their spatial weights.
#[derive(Debug, Clone)]
struct Axis {
    lo: Vec<u32>,
    hi: Vec<u32>,
    t: Vec<f32>,
    taps: Vec<[u32; GUIDE_TAPS]>,
    spatial: Vec<[f32; GUIDE_TAPS]>,
}

impl Axis {
    fn new(net: u32, frame: u32) -> Self {
        let scale = net as f32 / frame as f32;
        let last = net.saturating_sub(1) as f32;
        let mut axis = Axis {
            lo: Vec::with_capacity(frame as usize),
            hi: Vec::with_capacity(frame as usize),
            t: Vec::with_capacity(frame as usize),
            taps: Vec::with_capacity(frame as usize),
            spatial: Vec::with_capacity(frame as usize),
        };
        let spread = 2.0 * GUIDE_SIGMA_NET_PX * GUIDE_SIGMA_NET_PX;
        for i in 0..frame {
            let free = (i as f32 + 0.5) * scale - 0.5;
            let u = free.clamp(0.0, last);
            let lo = u.floor();
            axis.lo.push(lo as u32);
            axis.hi.push((lo as u32 + 1).min(net.saturating_sub(1)));
            axis.t.push(u - lo);
            // Taps floor(free) − 1 … floor(free) + 2, weighed by their distance from the
            // pixel's centre and clamped into the net (a border tap repeats).
            let base = free.floor();
            let mut taps = [0u32; GUIDE_TAPS];
            let mut spatial = [0f32; GUIDE_TAPS];
            for (k, (t, w)) in taps.iter_mut().zip(&mut spatial).enumerate() {
                let j = base + k as f32 - (GUIDE_TAPS / 2 - 1) as f32;
                *t = j.clamp(0.0, last) as u32;
                *w = (-(free - j) * (free - j) / spread).exp();
            }
            axis.taps.push(taps);
            axis.spatial.push(spatial);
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
    /// The colour weight `exp(−d² / 2σ²)` per [`RANGE_STEP`] of squared distance `d²`.
    range: Vec<f32>,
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
            range: range_table(),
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

    /// [`Upsampler::run`] with the class boundaries guided by `colour`, the frame's RGB bytes
    /// (`frame width × height × 3`): the joint bilateral upsampling of the module docs. A
    /// colour of another size labels as [`Upsampler::run`] does. Returns how many pixels were
    /// decided from the logits (their taps holding more than one class).
    pub fn run_guided(
        &self,
        logits: &[f32],
        net_labels: &[u8],
        colour: &[u8],
        out: &mut [u8],
    ) -> usize {
        let (nw, nh) = (self.net.0 as usize, self.net.1 as usize);
        let (fw, fh) = (self.frame.0 as usize, self.frame.1 as usize);
        let plane = nw * nh;
        if colour.len() != fw * fh * 3 {
            return self.run(logits, net_labels, out);
        }
        if net_labels.len() != plane || out.len() != fw * fh || logits.len() < plane {
            return 0;
        }
        let classes = logits.len() / plane;
        let guide = Guide::new(self, colour);
        let job = GuidedJob {
            logits,
            net_labels,
            classes,
            guide: &guide,
            colour,
        };
        if fw * fh < PARALLEL_PIXELS || fh < 2 {
            return self.guided_band(&job, 0, out);
        }
        // Two bands of frame rows, one per thread.
        let (top, bottom) = out.split_at_mut(fh / 2 * fw);
        std::thread::scope(|scope| {
            let lower = scope.spawn(|| self.guided_band(&job, fh / 2, bottom));
            let upper = self.guided_band(&job, 0, top);
            upper
                + lower
                    .join()
                    .unwrap_or_else(|e| std::panic::resume_unwind(e))
        })
    }

    /// [`Upsampler::run`] into `plain` and [`Upsampler::run_guided`] into `guided` in one pass
    /// (the pipeline parts instances on the first and takes the masks' edges from the
    /// second); returns the boundary pixels of `plain`. A colour of another size gives
    /// `guided` the plain labels.
    pub fn run_both(
        &self,
        logits: &[f32],
        net_labels: &[u8],
        colour: &[u8],
        plain: &mut [u8],
        guided: &mut [u8],
    ) -> usize {
        let (nw, nh) = (self.net.0 as usize, self.net.1 as usize);
        let (fw, fh) = (self.frame.0 as usize, self.frame.1 as usize);
        let plane = nw * nh;
        if colour.len() != fw * fh * 3 || guided.len() != plain.len() {
            let boundary = self.run(logits, net_labels, plain);
            if guided.len() == plain.len() {
                guided.copy_from_slice(plain);
            }
            return boundary;
        }
        if net_labels.len() != plane || plain.len() != fw * fh || logits.len() < plane {
            return 0;
        }
        let guide = Guide::new(self, colour);
        let job = GuidedJob {
            logits,
            net_labels,
            classes: logits.len() / plane,
            guide: &guide,
            colour,
        };
        if fw * fh < PARALLEL_PIXELS || fh < 2 {
            return self.both_band(&job, 0, plain, guided);
        }
        // Two bands of frame rows, one per thread.
        let (p_top, p_bottom) = plain.split_at_mut(fh / 2 * fw);
        let (g_top, g_bottom) = guided.split_at_mut(fh / 2 * fw);
        std::thread::scope(|scope| {
            let lower = scope.spawn(|| self.both_band(&job, fh / 2, p_bottom, g_bottom));
            let upper = self.both_band(&job, 0, p_top, g_top);
            upper
                + lower
                    .join()
                    .unwrap_or_else(|e| std::panic::resume_unwind(e))
        })
    }

    /// Frame rows `first..` (as many as `out` holds) of [`Upsampler::run_guided`]; returns
    /// the pixels decided from the logits among them.
    fn guided_band(&self, job: &GuidedJob, first: usize, out: &mut [u8]) -> usize {
        let fw = self.frame.0 as usize;
        let mut scratch = GuidedScratch::default();
        let mut decided = 0;
        for (i, row) in out.chunks_exact_mut(fw).enumerate() {
            let fy = first + i;
            let r = self.bilinear_row(fy);
            for (fx, o) in row.iter_mut().enumerate() {
                *o = if self.taps_agree(job.net_labels, fx, r) {
                    job.net_labels[r.r0 + self.x.lo[fx] as usize]
                } else {
                    decided += 1;
                    self.guided_pixel(job, fx, fy, &mut scratch)
                };
            }
        }
        decided
    }

    /// Whether the four net pixels of frame pixel `(fx, row)`'s bilinear taps hold one class.
    #[inline(always)]
    fn taps_agree(&self, net_labels: &[u8], fx: usize, row: BilinearRow) -> bool {
        let (x0, x1) = (self.x.lo[fx] as usize, self.x.hi[fx] as usize);
        let l = net_labels[row.r0 + x0];
        net_labels[row.r0 + x1] == l && net_labels[row.r1 + x0] == l && net_labels[row.r1 + x1] == l
    }

    /// Frame rows `first..` of both [`Upsampler::run`] (into `plain`) and
    /// [`Upsampler::run_guided`] (into `guided`, as many rows): where the bilinear taps agree,
    /// so do the guided ones (they are the same net pixels or, at the net's top and left
    /// edges, fewer of them), and one test serves both. Returns the boundary pixels of the
    /// bilinear labels.
    fn both_band(
        &self,
        job: &GuidedJob,
        first: usize,
        plain: &mut [u8],
        guided: &mut [u8],
    ) -> usize {
        let fw = self.frame.0 as usize;
        let mut scratch = GuidedScratch::default();
        let mut boundary = 0;
        for (i, (p_row, g_row)) in plain
            .chunks_exact_mut(fw)
            .zip(guided.chunks_exact_mut(fw))
            .enumerate()
        {
            let fy = first + i;
            let r = self.bilinear_row(fy);
            for (fx, (p, g)) in p_row.iter_mut().zip(g_row.iter_mut()).enumerate() {
                let (l, on_boundary) =
                    self.bilinear_pixel(job.logits, job.net_labels, job.classes, fx, r);
                *p = l;
                *g = if on_boundary {
                    boundary += 1;
                    self.guided_pixel(job, fx, fy, &mut scratch)
                } else {
                    l
                };
            }
        }
        boundary
    }

    /// Frame pixel `(fx, fy)`'s guided label: the argmax of the [`GUIDE_TAPS`]² net pixels'
    /// logits weighted by distance and colour, over the classes those pixels hold. Asked for
    /// only where the bilinear taps disagree: elsewhere the pixel keeps their one class.
    #[inline]
    fn guided_pixel(&self, job: &GuidedJob, fx: usize, fy: usize, s: &mut GuidedScratch) -> u8 {
        let nw = self.net.0 as usize;
        let fw = self.frame.0 as usize;
        let plane = nw * self.net.1 as usize;
        let (ty, wy) = (&self.y.taps[fy], &self.y.spatial[fy]);
        let (tx, wx) = (&self.x.taps[fx], &self.x.spatial[fx]);
        let k = 3 * (fy * fw + fx);
        let p = [job.colour[k], job.colour[k + 1], job.colour[k + 2]].map(f32::from);
        let mut total = 0.0;
        s.held.clear();
        for (a, (&r, &sy)) in ty.iter().zip(wy).enumerate() {
            for (b, (&c, &sx)) in tx.iter().zip(wx).enumerate() {
                let q = r as usize * nw + c as usize;
                let m = job.guide.mean[q];
                let d2 = (p[0] - m[0]).powi(2) + (p[1] - m[1]).powi(2) + (p[2] - m[2]).powi(2);
                let wr = self
                    .range
                    .get((d2 / RANGE_STEP) as usize)
                    .copied()
                    .unwrap_or(0.0);
                let t = a * GUIDE_TAPS + b;
                s.cells[t] = q;
                s.weights[t] = sy * sx * wr;
                total += s.weights[t];
                let l = job.net_labels[q];
                if usize::from(l) < job.classes && !s.held.contains(&l) {
                    s.held.push(l);
                }
            }
        }
        // A colour unlike every tap's: the distances alone decide.
        if total < 1e-6 {
            for (a, &sy) in wy.iter().enumerate() {
                for (b, &sx) in wx.iter().enumerate() {
                    s.weights[a * GUIDE_TAPS + b] = sy * sx;
                }
            }
        }
        let (mut best_c, mut best_v) = (s.held.first().copied().unwrap_or(0), f32::NEG_INFINITY);
        for &c in &s.held {
            let base = usize::from(c) * plane;
            let v: f32 = s
                .cells
                .iter()
                .zip(&s.weights)
                .map(|(&q, &w)| w * job.logits[base + q])
                .sum();
            if v > best_v {
                best_v = v;
                best_c = c;
            }
        }
        best_c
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
        let fw = self.frame.0 as usize;
        let mut boundary = 0;
        for (i, row) in out.chunks_exact_mut(fw).enumerate() {
            let r = self.bilinear_row(first + i);
            for (fx, o) in row.iter_mut().enumerate() {
                let (l, on_boundary) = self.bilinear_pixel(logits, net_labels, classes, fx, r);
                *o = l;
                boundary += usize::from(on_boundary);
            }
        }
        boundary
    }

    /// Frame row `fy`'s two net rows (their first pixels) and the weight of the second.
    fn bilinear_row(&self, fy: usize) -> BilinearRow {
        let nw = self.net.0 as usize;
        BilinearRow {
            r0: self.y.lo[fy] as usize * nw,
            r1: self.y.hi[fy] as usize * nw,
            t: self.y.t[fy],
        }
    }

    /// Frame pixel `(fx, row)`'s label from the net's, and whether it lies on a boundary (its
    /// four net pixels disagree; the label is then the argmax of the bilinearly
    /// interpolated logits of their classes).
    #[inline(always)]
    fn bilinear_pixel(
        &self,
        logits: &[f32],
        net_labels: &[u8],
        classes: usize,
        fx: usize,
        row: BilinearRow,
    ) -> (u8, bool) {
        let plane = self.net.0 as usize * self.net.1 as usize;
        let BilinearRow { r0, r1, t: ty } = row;
        let (x0, x1, tx) = (self.x.lo[fx] as usize, self.x.hi[fx] as usize, self.x.t[fx]);
        let idx = [r0 + x0, r0 + x1, r1 + x0, r1 + x1];
        let l = idx.map(|i| net_labels[i]);
        if l[0] == l[1] && l[0] == l[2] && l[0] == l[3] {
            return (l[0], false);
        }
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
        (best_c, true)
    }
}

/// [`Upsampler::bilinear_row`].
#[derive(Debug, Clone, Copy)]
struct BilinearRow {
    r0: usize,
    r1: usize,
    t: f32,
}

/// One band's scratch for [`Upsampler::guided_pixel`].
#[derive(Default)]
struct GuidedScratch {
    held: Vec<u8>,
    cells: [usize; GUIDE_TAPS * GUIDE_TAPS],
    weights: [f32; GUIDE_TAPS * GUIDE_TAPS],
}

/// [`Upsampler::run_guided`]'s inputs, shared by its two bands.
struct GuidedJob<'a> {
    logits: &'a [f32],
    net_labels: &'a [u8],
    classes: usize,
    guide: &'a Guide,
    colour: &'a [u8],
}

/// What [`Upsampler::run_guided`] reads per net pixel of one frame.
struct Guide {
    /// The mean colour of the frame pixels whose nearest net pixel it is, over every other
    /// row and column (8-bit RGB).
    mean: Vec<[f32; 3]>,
}

impl Guide {
    fn new(up: &Upsampler, colour: &[u8]) -> Self {
        let (nw, nh) = (up.net.0 as usize, up.net.1 as usize);
        let fw = up.frame.0 as usize;
        // Every other frame pixel in each direction (16 of an 8 × 8 block) gives the mean.
        let columns: Vec<usize> = (0..fw).step_by(2).map(|fx| up.x.nearest(fx)).collect();
        let mut sums = vec![([0f32; 3], 0u32); nw * nh];
        for (fy, row) in colour.chunks_exact(3 * fw).enumerate().step_by(2) {
            let net_row = up.y.nearest(fy) * nw;
            for (&nx, px) in columns.iter().zip(row.chunks_exact(6)) {
                let s = &mut sums[net_row + nx];
                for (a, &v) in s.0.iter_mut().zip(px) {
                    *a += f32::from(v);
                }
                s.1 += 1;
            }
        }
        let mean = sums
            .iter()
            .map(|(s, n)| s.map(|v| v / (*n).max(1) as f32))
            .collect();
        Guide { mean }
    }
}

/// [`Upsampler`]'s colour weights: `exp(−d² / 2σ²)` at `d² = i ·` [`RANGE_STEP`], σ
/// [`GUIDE_SIGMA_RGB`], up to where they fall below `e^-12`.
fn range_table() -> Vec<f32> {
    let spread = 2.0 * GUIDE_SIGMA_RGB * GUIDE_SIGMA_RGB;
    let len = (12.0 * spread / RANGE_STEP).ceil() as usize;
    (0..len)
        .map(|i| (-(i as f32 * RANGE_STEP) / spread).exp())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three classes' logits as waves of different phase over a `nw × nh` net: many
    /// boundaries.
    fn waves(nw: usize, nh: usize) -> Vec<f32> {
        (0..3 * nw * nh)
            .map(|i| {
                let (c, p) = (i / (nw * nh), i % (nw * nh));
                let (x, y) = ((p % nw) as f32, (p / nw) as f32);
                (x * 0.4 + c as f32 * 2.1).sin() + (y * 0.3 - c as f32).cos()
            })
            .collect()
    }

    /// Two classes' logits over a `nw × nh` net, `at(x, y)` giving both at a net pixel.
    fn two_classes(nw: usize, nh: usize, at: impl Fn(usize, usize) -> (f32, f32)) -> Vec<f32> {
        let mut logits = vec![0f32; 2 * nw * nh];
        for y in 0..nh {
            for x in 0..nw {
                (logits[y * nw + x], logits[nw * nh + y * nw + x]) = at(x, y);
            }
        }
        logits
    }

    /// The uninformed argmax of `logits` over `pixels` net pixels.
    fn net_labels(logits: &[f32], classes: usize, pixels: usize) -> Vec<u8> {
        let (mut net, mut best) = (vec![0u8; pixels], vec![0f32; pixels]);
        argmax(logits, classes, None, &mut net, &mut best);
        net
    }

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
        let logits = waves(nw, nh);
        let net = net_labels(&logits, 3, nw * nh);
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
        let logits = two_classes(nw, nh, |x, y| (3.3 - x as f32 + 0.3 * y as f32, 0.0));
        let net = net_labels(&logits, 2, nw * nh);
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
    fn guided_boundaries_follow_the_colour_edge_within_a_net_pixel() {
        // Net 8 × 6, frame 64 × 48 (8 frame pixels per net pixel). Class 1 (an object) on the
        // left three net columns, the background on the rest: the logits alone cross at
        // x = 24, between net columns 2 and 3. The frame is dark up to x = 21 and bright
        // from x = 22, inside net column 2 (frame x 16 … 23).
        let (nw, nh, fw, fh) = (8usize, 6usize, 64usize, 48usize);
        let logits = two_classes(nw, nh, |x, _| (0.0, if x <= 2 { 1.0 } else { -1.0 }));
        let net = net_labels(&logits, 2, nw * nh);
        let colour: Vec<u8> = (0..fw * fh)
            .flat_map(|i| {
                if i % fw < 22 {
                    [20, 15, 10]
                } else {
                    [120, 110, 100]
                }
            })
            .collect();
        let up = Upsampler::new((nw as u32, nh as u32), (fw as u32, fh as u32));
        let mut guided = vec![9u8; fw * fh];
        let decided = up.run_guided(&logits, &net, &colour, &mut guided);
        assert!(decided > 0, "no pixel decided from the logits");
        for (i, &l) in guided.iter().enumerate() {
            assert_eq!(l, u8::from(i % fw < 22), "pixel ({}, {})", i % fw, i / fw);
        }
        // The logits alone put the edge elsewhere.
        let mut plain = vec![0u8; fw * fh];
        up.run(&logits, &net, &mut plain);
        assert_ne!(plain, guided);
        // A colour of another size: the plain labels.
        let mut fallback = vec![0u8; fw * fh];
        up.run_guided(&logits, &net, &colour[3..], &mut fallback);
        assert_eq!(fallback, plain);
    }

    #[test]
    fn guided_labels_are_the_same_on_two_bands_and_keep_agreeing_pixels() {
        let (nw, nh, fw, fh) = (40usize, 30usize, 320usize, 240usize);
        let logits = waves(nw, nh);
        let net = net_labels(&logits, 3, nw * nh);
        let colour: Vec<u8> = (0..fw * fh * 3).map(|i| (i * 7 % 251) as u8).collect();
        let up = Upsampler::new((nw as u32, nh as u32), (fw as u32, fh as u32));
        let mut two = vec![0u8; fw * fh];
        let d2 = up.run_guided(&logits, &net, &colour, &mut two);
        let guide = Guide::new(&up, &colour);
        let job = GuidedJob {
            logits: &logits,
            net_labels: &net,
            classes: 3,
            guide: &guide,
            colour: &colour,
        };
        let mut one = vec![0u8; fw * fh];
        let d1 = up.guided_band(&job, 0, &mut one);
        assert_eq!((d1, &one), (d2, &two));
        assert!(d2 > 1000, "{d2} pixels decided");
        // Where the four net pixels of the bilinear taps agree, a frame pixel keeps their
        // class; elsewhere it takes one of the classes of its guided taps.
        for fy in 0..fh {
            for fx in 0..fw {
                let cells = [up.y.lo[fy], up.y.hi[fy]]
                    .map(|y| [up.x.lo[fx], up.x.hi[fx]].map(|x| net[y as usize * nw + x as usize]));
                let bilinear: Vec<u8> = cells.iter().flatten().copied().collect();
                let taps: Vec<u8> = up.y.taps[fy]
                    .iter()
                    .flat_map(|&y| up.x.taps[fx].map(|x| net[y as usize * nw + x as usize]))
                    .collect();
                let got = two[fy * fw + fx];
                assert!(taps.contains(&got), "({fx}, {fy}): {got} not in {taps:?}");
                if bilinear.iter().all(|&l| l == bilinear[0]) {
                    assert_eq!(got, bilinear[0]);
                }
            }
        }
    }

    #[test]
    fn both_labellings_in_one_pass_equal_each_alone() {
        let (nw, nh, fw, fh) = (40usize, 30usize, 320usize, 240usize);
        let logits = waves(nw, nh);
        let net = net_labels(&logits, 3, nw * nh);
        let colour: Vec<u8> = (0..fw * fh * 3).map(|i| (i * 7 % 251) as u8).collect();
        let up = Upsampler::new((nw as u32, nh as u32), (fw as u32, fh as u32));
        let (mut plain, mut guided) = (vec![0u8; fw * fh], vec![0u8; fw * fh]);
        let boundary = up.run(&logits, &net, &mut plain);
        up.run_guided(&logits, &net, &colour, &mut guided);
        let (mut p, mut g) = (vec![9u8; fw * fh], vec![9u8; fw * fh]);
        assert_eq!(
            up.run_both(&logits, &net, &colour, &mut p, &mut g),
            boundary
        );
        assert_eq!(p, plain);
        assert_eq!(g, guided);
        assert_ne!(plain, guided, "the colour moves some boundaries");
        // Without a usable colour both are the plain labels.
        g.fill(9);
        up.run_both(&logits, &net, &colour[3..], &mut p, &mut g);
        assert_eq!((&p, &g), (&plain, &plain));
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
