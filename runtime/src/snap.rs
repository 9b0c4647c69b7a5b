//! Label edges snapped to the depth edges.
//!
//! The segmentation net's logits are a quarter of its input (80 × 60 for a 640 × 480 frame
//! through a 320 × 240 net): one of its pixels covers 8 × 8 frame pixels, and its masks swell
//! over thin gaps between objects and past their silhouettes onto the floor (`kreisel eval`'s
//! `iou_losses`: on the zoo's scenes, false positives within 8 pixels of an object's edge were
//! the largest share of every class's lost IoU). The depth image is sharp where the labels are
//! not: an object seen from above stands out of the floor and of what it lies on by a step.
//!
//! Within [`DEFAULT_EDGE_BAND_PX`] of a label edge, an object pixel keeps its label only when
//! the mask's core (its pixels farther from every edge) reaches it through neighbours of the
//! same label whose depths step by at most the instances' depth jump
//! ([`crate::perception::DEFAULT_DEPTH_JUMP_M`]; a pixel without a reading passes on the last
//! depth on the way to it, so the dark, depthless parts of an object do not wall its edges off
//! from its core). A band pixel the core cannot reach lies on
//! the far side of a depth edge: it joins, by the same depth-continuous steps, the region beside
//! it (the floor: background; another object: its class), or the background when none reaches
//! it. Pixels without a depth reading keep their label (no evidence), and so does a mask with
//! no core at all (an object thinner than twice the band everywhere): nothing says where it
//! is.

use crate::instances::DepthRule;

/// Frame pixels from a label edge within which labels are checked against the depth: two and
/// a half output pixels of the net at 640 × 480. Measured (BENCHMARKS.md "Runtime", edges
/// snapped to the depth) on the zoo's nets over 20 bin scenes of its objects, mIoU 0.779
/// without, 0.789 / 0.797 / 0.802 / 0.812 / 0.815 / 0.793 with bands of 8 / 12 / 16 / 20 / 24
/// / 32; on a demo's onboarded nets over its 20 scenes of six objects 0.726 without, 0.759 /
/// **0.764** / 0.754 with 16 / 20 / 24. A wider band reaches the gaps the net fills between
/// objects; a too wide one leaves the masks of small objects without a core.
pub const DEFAULT_EDGE_BAND_PX: u32 = 20;

/// Buffers kept between frames.
#[derive(Debug, Default)]
pub(crate) struct EdgeSnap {
    /// Chessboard distance to the nearest label edge, capped at the band + 1 (so the core's
    /// rim, at exactly the band, is told from its inside).
    dist: Vec<u16>,
    /// Depth in metres (NaN: no reading).
    z: Vec<f32>,
    /// The depth a reached pixel passes on: its own, else the last one on the way to it.
    along: Vec<f32>,
    /// Per pixel: 0 not reached, [`KEPT`], [`TAKEN`].
    state: Vec<u8>,
    /// Per pixel: 0 unknown, [`ANCHORED`] or [`ADRIFT`]: whether its same-label component
    /// (4-neighbourhood) holds a core pixel, found out only for the pixels that need it.
    anchor: Vec<u8>,
    queue: Vec<u32>,
    component: Vec<u32>,
    taken: Vec<u32>,
}

const KEPT: u8 = 1;
const TAKEN: u8 = 2;
const ANCHORED: u8 = 1;
const ADRIFT: u8 = 2;

impl EdgeSnap {
    /// Snaps `labels` (`w` wide, class ids, 0 background) to the edges of `depth` (raw
    /// readings, the same size); returns how many pixels changed label. Only the box around
    /// the object pixels (one pixel wider) is read or written.
    // The loops index several per-pixel buffers by the pixel's index, as the queues do.
    #[allow(clippy::needless_range_loop)]
    pub fn run(
        &mut self,
        labels: &mut [u8],
        w: usize,
        depth: &[u16],
        rule: DepthRule,
        jump_m: f64,
        band: u32,
    ) -> u64 {
        let n = labels.len();
        if band == 0
            || w == 0
            || depth.len() != n
            || !n.is_multiple_of(w)
            || jump_m.is_nan()
            || jump_m < 0.0
        {
            return 0;
        }
        let h = n / w;
        if w > 1 << 16 || h > 1 << 16 {
            return 0;
        }
        let Some(r) = Region::around_objects(labels, w, h) else {
            return 0;
        };
        let band = band.min(u32::from(u16::MAX - 2)) as u16;
        let jump = jump_m as f32;
        for v in [&mut self.z, &mut self.along] {
            if v.len() != n {
                v.clear();
                v.resize(n, f32::NAN);
            }
        }
        for v in [&mut self.state, &mut self.anchor] {
            if v.len() != n {
                v.clear();
                v.resize(n, 0);
            }
        }
        if self.dist.len() != n {
            self.dist.clear();
            self.dist.resize(n, 0);
        }
        for y in r.y0..=r.y1 {
            let row = y * w + r.x0..=y * w + r.x1;
            for (z, &raw) in self.z[row.clone()].iter_mut().zip(&depth[row.clone()]) {
                *z = rule.metres(raw).map_or(f32::NAN, |m| m as f32);
            }
            self.along[row.clone()].copy_from_slice(&self.z[row.clone()]);
            self.state[row.clone()].fill(0);
            self.anchor[row].fill(0);
        }
        self.distances(labels, w, &r, band + 1);
        // The cores reach into the band through depth-continuous steps of their label: only
        // the core's rim (at exactly the band) borders band pixels.
        self.queue.clear();
        for y in r.y0..=r.y1 {
            for k in y * w + r.x0..=y * w + r.x1 {
                if labels[k] != 0 && self.dist[k] >= band {
                    self.state[k] = KEPT;
                    if self.dist[k] == band {
                        self.queue.push(pack(k - y * w, y));
                    }
                }
            }
        }
        let (dist, z, state, queue) = (&self.dist, &self.z, &mut self.state, &mut self.queue);
        let along = &mut self.along;
        let mut head = 0;
        while head < queue.len() {
            let (kx, ky) = unpack(queue[head]);
            let k = ky * w + kx;
            head += 1;
            for (mx, my) in neighbours(kx, ky, w, h) {
                let m = my * w + mx;
                // A pixel without a reading passes on the last depth on the way to it; from
                // no depth at all, any step is no contradiction.
                if state[m] == 0
                    && labels[m] == labels[k]
                    && dist[m] < band
                    && within(z[m], along[k], jump)
                {
                    state[m] = KEPT;
                    if z[m].is_nan() {
                        along[m] = along[k];
                    }
                    queue.push(pack(mx, my));
                }
            }
        }
        // Band pixels left over, with a reading and a core in their mask, are taken off.
        self.taken.clear();
        for y in r.y0..=r.y1 {
            for k in y * w + r.x0..=y * w + r.x1 {
                if labels[k] != 0
                    && self.state[k] == 0
                    && self.dist[k] < band
                    && !self.z[k].is_nan()
                {
                    if self.anchor[k] == 0 {
                        self.find_anchor(labels, w, h, (k - y * w, y), band);
                    }
                    if self.anchor[k] == ANCHORED {
                        self.state[k] = TAKEN;
                        self.taken.push(pack(k - y * w, y));
                    }
                }
            }
        }
        // They join the depth-continuous region beside them, else the background: spread from
        // the pixels beside them, in pixel order.
        let (z, state, queue) = (&self.z, &mut self.state, &mut self.queue);
        queue.clear();
        for &t in &self.taken {
            let (tx, ty) = unpack(t);
            for (mx, my) in neighbours(tx, ty, w, h) {
                let m = my * w + mx;
                if state[m] != TAKEN && !z[m].is_nan() {
                    queue.push(pack(mx, my));
                }
            }
        }
        queue.sort_unstable();
        queue.dedup();
        let mut head = 0;
        while head < queue.len() {
            let (kx, ky) = unpack(queue[head]);
            let k = ky * w + kx;
            head += 1;
            for (mx, my) in neighbours(kx, ky, w, h) {
                let m = my * w + mx;
                if state[m] == TAKEN && (z[m] - z[k]).abs() <= jump {
                    state[m] = KEPT;
                    labels[m] = labels[k];
                    queue.push(pack(mx, my));
                }
            }
        }
        for &t in &self.taken {
            let (tx, ty) = unpack(t);
            let t = ty * w + tx;
            if state[t] == TAKEN {
                labels[t] = 0;
            }
            // No TAKEN is left for the next frame, whose box may not cover this one's.
            state[t] = 0;
        }
        self.taken.len() as u64
    }

    /// `dist` over `r`: chessboard distance from each pixel to the nearest pixel with an
    /// 8-neighbour of another label, capped at `cap` (edges marked pair by pair, then two
    /// passes). Pixels outside `r` are background, as is `r`'s rim.
    fn distances(&mut self, labels: &[u8], w: usize, r: &Region, cap: u16) {
        let d = &mut self.dist;
        for y in r.y0..=r.y1 {
            d[y * w + r.x0..=y * w + r.x1].fill(cap);
        }
        for y in r.y0..=r.y1 {
            for x in r.x0..=r.x1 {
                let k = y * w + x;
                let l = labels[k];
                if x < r.x1 && labels[k + 1] != l {
                    d[k] = 0;
                    d[k + 1] = 0;
                }
                if y < r.y1 {
                    let below = k + w;
                    if labels[below] != l {
                        d[k] = 0;
                        d[below] = 0;
                    }
                    if x < r.x1 && labels[below + 1] != l {
                        d[k] = 0;
                        d[below + 1] = 0;
                    }
                    if x > r.x0 && labels[below - 1] != l {
                        d[k] = 0;
                        d[below - 1] = 0;
                    }
                }
            }
        }
        chamfer_pass(d, w, r, false);
        chamfer_pass(d, w, r, true);
    }

    /// Walks `start`'s same-label component (4-neighbourhood) until it meets a core pixel:
    /// marks what it walked [`ANCHORED`] then, or [`ADRIFT`] when the component has none.
    fn find_anchor(
        &mut self,
        labels: &[u8],
        w: usize,
        h: usize,
        (sx, sy): (usize, usize),
        band: u16,
    ) {
        let l = labels[sy * w + sx];
        self.component.clear();
        self.component.push(pack(sx, sy));
        // Pixels being walked are marked ADRIFT until a core or an anchored pixel is met.
        self.anchor[sy * w + sx] = ADRIFT;
        let mut head = 0;
        let mut found = false;
        'walk: while head < self.component.len() {
            let (kx, ky) = unpack(self.component[head]);
            head += 1;
            for (mx, my) in neighbours(kx, ky, w, h) {
                let m = my * w + mx;
                if labels[m] != l {
                    continue;
                }
                if self.dist[m] >= band || self.anchor[m] == ANCHORED {
                    found = true;
                    break 'walk;
                }
                if self.anchor[m] == 0 {
                    self.anchor[m] = ADRIFT;
                    self.component.push(pack(mx, my));
                }
            }
        }
        if found {
            for &p in &self.component {
                let (x, y) = unpack(p);
                self.anchor[y * w + x] = ANCHORED;
            }
        }
    }
}

/// The box of the object pixels grown by one pixel (within the frame), inclusive.
struct Region {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
}

impl Region {
    fn around_objects(labels: &[u8], w: usize, h: usize) -> Option<Region> {
        let mut r: Option<Region> = None;
        for (y, line) in labels.chunks_exact(w).enumerate() {
            let Some(first) = line.iter().position(|&l| l != 0) else {
                continue;
            };
            let last = line.iter().rposition(|&l| l != 0).unwrap_or(first);
            r = Some(match r {
                None => Region {
                    x0: first,
                    y0: y,
                    x1: last,
                    y1: y,
                },
                Some(b) => Region {
                    x0: b.x0.min(first),
                    y0: b.y0,
                    x1: b.x1.max(last),
                    y1: y,
                },
            });
        }
        r.map(|b| Region {
            x0: b.x0.saturating_sub(1),
            y0: b.y0.saturating_sub(1),
            x1: (b.x1 + 1).min(w - 1),
            y1: (b.y1 + 1).min(h - 1),
        })
    }
}

/// One pass of the chessboard distance transform over `r`: forward (top-left to bottom-right,
/// from the left and upper neighbours) or backward (the mirror).
fn chamfer_pass(d: &mut [u16], w: usize, r: &Region, backward: bool) {
    let rows: Box<dyn Iterator<Item = usize>> = if backward {
        Box::new((r.y0..=r.y1).rev())
    } else {
        Box::new(r.y0..=r.y1)
    };
    for y in rows {
        // The row already passed over (above going forward, below going backward).
        let before = if backward {
            (y < r.y1).then(|| y + 1)
        } else {
            (y > r.y0).then(|| y - 1)
        };
        for i in 0..=r.x1 - r.x0 {
            let x = if backward { r.x1 - i } else { r.x0 + i };
            let k = y * w + x;
            let mut v = d[k];
            let prev = if backward { x + 1 } else { x.wrapping_sub(1) };
            if (r.x0..=r.x1).contains(&prev) {
                v = v.min(d[y * w + prev] + 1);
            }
            if let Some(yb) = before {
                for xx in x.saturating_sub(1).max(r.x0)..=(x + 1).min(r.x1) {
                    v = v.min(d[yb * w + xx] + 1);
                }
            }
            d[k] = v;
        }
    }
}

/// Whether depths `a` and `b` lie within `jump` of each other, or either is unknown (NaN):
/// no contradiction.
#[inline]
fn within(a: f32, b: f32, jump: f32) -> bool {
    let d = (a - b).abs();
    d.is_nan() || d <= jump
}

/// A pixel `(x, y)` in a queue (frames under 65 536 pixels a side: the runtime's are 640 ×
/// 480), so that no step divides by the width.
#[inline]
fn pack(x: usize, y: usize) -> u32 {
    x as u32 | (y as u32) << 16
}

#[inline]
fn unpack(p: u32) -> (usize, usize) {
    ((p & 0xFFFF) as usize, (p >> 16) as usize)
}

/// The 4-neighbours of pixel `(x, y)` in a `w` × `h` image.
#[inline]
fn neighbours(x: usize, y: usize, w: usize, h: usize) -> impl Iterator<Item = (usize, usize)> {
    [
        (x > 0).then(|| (x - 1, y)),
        (x + 1 < w).then(|| (x + 1, y)),
        (y > 0).then(|| (x, y - 1)),
        (y + 1 < h).then(|| (x, y + 1)),
    ]
    .into_iter()
    .flatten()
}

#[cfg(test)]
mod tests {
    use super::*;

    const SCALE: f64 = 0.001;

    fn rule() -> DepthRule {
        DepthRule::new(SCALE).unwrap()
    }

    /// 60 × 40: the floor at 800 mm, a box 50 mm tall (750 mm) over x 10..30, y 10..30.
    fn scene() -> (usize, Vec<u16>, Vec<bool>) {
        let (w, h) = (60, 40);
        let mut depth = vec![800u16; w * h];
        let mut truth = vec![false; w * h];
        for y in 10..30 {
            for x in 10..30 {
                depth[y * w + x] = 750;
                truth[y * w + x] = true;
            }
        }
        (w, depth, truth)
    }

    #[test]
    fn a_swollen_mask_shrinks_to_the_depth_edge() {
        let (w, depth, truth) = scene();
        // The net's mask: the box grown by 3 pixels onto the floor.
        let mut labels: Vec<u8> = (0..truth.len())
            .map(|k| {
                let (x, y) = ((k % w) as i64, (k / w) as i64);
                u8::from((7..33).contains(&x) && (7..33).contains(&y))
            })
            .collect();
        let changed = EdgeSnap::default().run(&mut labels, w, &depth, rule(), 0.02, 8);
        let wrong = labels
            .iter()
            .zip(&truth)
            .filter(|(&l, &t)| (l == 1) != t)
            .count();
        assert_eq!(wrong, 0);
        assert_eq!(changed, 26 * 26 - 20 * 20);
    }

    #[test]
    fn a_gap_filled_between_two_objects_goes_back_to_the_floor_and_the_neighbour() {
        // Box A (class 1) as in `scene`; box B (class 2, 775 mm) over x 34..56; the net calls
        // the floor gap x 30..34 and B's first two columns class 1.
        let (w, mut depth, _) = scene();
        let h = depth.len() / w;
        for y in 10..30 {
            for x in 34..56 {
                depth[y * w + x] = 775;
            }
        }
        let mut labels = vec![0u8; w * h];
        for y in 10..30 {
            for x in 10..36 {
                labels[y * w + x] = 1;
            }
            for x in 36..56 {
                labels[y * w + x] = 2;
            }
        }
        EdgeSnap::default().run(&mut labels, w, &depth, rule(), 0.02, 8);
        for y in 10..30 {
            for x in 10..30 {
                assert_eq!(labels[y * w + x], 1, "({x}, {y})");
            }
            for x in 30..34 {
                assert_eq!(labels[y * w + x], 0, "gap ({x}, {y})");
            }
            for x in 34..56 {
                assert_eq!(labels[y * w + x], 2, "B ({x}, {y})");
            }
        }
    }

    #[test]
    fn missing_depth_thin_masks_and_smooth_surfaces_keep_their_labels() {
        let (w, mut depth, _) = scene();
        let h = depth.len() / w;
        // A ramp: 1.5 mm per pixel inside the box (a steep but continuous surface), its high
        // end still 22 mm above the floor.
        for y in 10..30 {
            for x in 10..30 {
                depth[y * w + x] = 750 + 3 * (x as u16 - 10) / 2;
            }
        }
        // The swollen rim's top rows have no reading.
        let mut labels = vec![0u8; w * h];
        for y in 7..33 {
            for x in 7..33 {
                labels[y * w + x] = 1;
                if y < 10 {
                    depth[y * w + x] = 0;
                }
            }
        }
        // A thin strip of class 2 (4 px wide) lying on the floor, far from the box.
        for y in 5..35 {
            for x in 45..49 {
                labels[y * w + x] = 2;
            }
        }
        let before = labels.clone();
        EdgeSnap::default().run(&mut labels, w, &depth, rule(), 0.02, 8);
        for y in 0..h {
            for x in 0..w {
                let k = y * w + x;
                let box_px = (10..30).contains(&x) && (10..30).contains(&y);
                if box_px || before[k] == 2 || (before[k] == 1 && y < 10) {
                    assert_eq!(labels[k], before[k], "({x}, {y}) changed");
                } else if before[k] == 1 {
                    assert_eq!(labels[k], 0, "({x}, {y}) on the floor kept");
                }
            }
        }
        // Band 0 and a depth of another size change nothing.
        let mut l = before.clone();
        assert_eq!(
            EdgeSnap::default().run(&mut l, w, &depth, rule(), 0.02, 0),
            0
        );
        assert_eq!(
            EdgeSnap::default().run(&mut l, w, &depth[1..], rule(), 0.02, 8),
            0
        );
        assert_eq!(l, before);
    }
}
