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

/// Buffers kept between frames. The snap works on a grid of its own: the box around the
/// frame's object pixels (one pixel wider, within the frame) with a pad of one background cell
/// on every side, whose depth is unknown, so that a cell's 4-neighbours always lie at ± 1 and
/// ± the grid's width and no step checks the frame's bounds.
#[derive(Debug, Default)]
pub struct EdgeSnap {
    /// Class ids in the grid (the pad: background).
    labels: Vec<u8>,
    /// Depth in metres (NaN: no reading, and the pad).
    z: Vec<f32>,
    /// The depth a reached pixel passes on: its own, else the last one on the way to it
    /// (written when the pixel is reached, read only after).
    along: Vec<f32>,
    /// Per cell: [`OTHER`] (background, the pad), [`CORE`], [`BAND`] (an object pixel within
    /// the band of an edge, not reached yet), [`KEPT`] or [`TAKEN`].
    state: Vec<u8>,
    /// Per cell: 0 unknown, [`ANCHORED`] or [`ADRIFT`]: whether its same-label component
    /// (4-neighbourhood) holds a core pixel, found out only for the pixels that need it.
    anchor: Vec<u8>,
    /// Summed-area table of the label-edge pixels over the box, (box width + 1) × (box
    /// height + 1): a pixel is in its mask's core when the square of the band around it holds
    /// no edge pixel.
    sat: Vec<u32>,
    /// One row's edge pixels (1) while the table is summed.
    edge: Vec<u8>,
    /// One row's edge pixels per column within the band above and below.
    columns: Vec<u32>,
    queue: Vec<u32>,
    component: Vec<u32>,
    taken: Vec<u32>,
    /// What the last [`EdgeSnap::run`] changed: frame pixel index and its new label.
    changed: Vec<(u32, u8)>,
}

const OTHER: u8 = 0;
const CORE: u8 = 1;
const BAND: u8 = 2;
const KEPT: u8 = 3;
const TAKEN: u8 = 4;
const ANCHORED: u8 = 1;
const ADRIFT: u8 = 2;

impl EdgeSnap {
    /// Snaps `labels` (`w` wide, class ids, 0 background) to the edges of `depth` (raw
    /// readings, the same size, read by `rule`) within `band` pixels (chessboard distance) of
    /// a label edge, with depth steps of at most `jump_m`; returns how many pixels it took
    /// off their mask. Only the box around the object pixels (one pixel wider) is read or
    /// written. A box of 2³² cells or more, a depth of another size, band 0 or a
    /// jump that is not a distance leave the labels as they are.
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
        self.changed.clear();
        let Some(r) = Region::around_objects(labels, w, h) else {
            return 0;
        };
        let (bw, bh) = (r.x1 - r.x0 + 1, r.y1 - r.y0 + 1);
        let gw = bw + 2;
        let cells = gw * (bh + 2);
        // The queues hold grid indices, the table edge counts, both as u32.
        if u32::try_from(cells).is_err() {
            return 0;
        }
        let jump = jump_m as f32;
        self.labels.clear();
        self.labels.resize(cells, 0);
        self.z.clear();
        self.z.resize(cells, f32::NAN);
        self.state.clear();
        self.state.resize(cells, OTHER);
        self.anchor.clear();
        self.anchor.resize(cells, 0);
        if self.along.len() < cells {
            self.along.resize(cells, f32::NAN);
        }
        for y in 0..bh {
            let src = (r.y0 + y) * w + r.x0;
            let dst = (y + 1) * gw + 1;
            self.labels[dst..dst + bw].copy_from_slice(&labels[src..src + bw]);
            for (z, &raw) in self.z[dst..dst + bw].iter_mut().zip(&depth[src..src + bw]) {
                *z = rule.metres(raw).map_or(f32::NAN, |m| m as f32);
            }
        }
        self.classify(bw, bh, band as usize);
        // The cores reach into the band through depth-continuous steps of their label: only
        // the core pixels beside band pixels start, in pixel order.
        let (grid, z, state, along) = (&self.labels, &self.z, &mut self.state, &mut self.along);
        let queue = &mut self.queue;
        queue.clear();
        for y in 1..=bh {
            for k in y * gw + 1..=y * gw + bw {
                if state[k] == CORE
                    && [k - 1, k + 1, k - gw, k + gw]
                        .iter()
                        .any(|&m| state[m] == BAND)
                {
                    along[k] = z[k];
                    queue.push(k as u32);
                }
            }
        }
        let mut head = 0;
        while head < queue.len() {
            let k = queue[head] as usize;
            head += 1;
            let (l, last) = (grid[k], along[k]);
            for m in [k - 1, k + 1, k - gw, k + gw] {
                // A pixel without a reading passes on the last depth on the way to it; from
                // no depth at all, any step is no contradiction.
                if state[m] == BAND && grid[m] == l && within(z[m], last, jump) {
                    state[m] = KEPT;
                    along[m] = if z[m].is_nan() { last } else { z[m] };
                    queue.push(m as u32);
                }
            }
        }
        // Band pixels left over, with a reading and a core in their mask, are taken off.
        self.taken.clear();
        for y in 1..=bh {
            for k in y * gw + 1..=y * gw + bw {
                if self.state[k] == BAND && !self.z[k].is_nan() {
                    if self.anchor[k] == 0 {
                        self.find_anchor(gw, k);
                    }
                    if self.anchor[k] == ANCHORED {
                        self.state[k] = TAKEN;
                        self.taken.push(k as u32);
                    }
                }
            }
        }
        // They join the depth-continuous region beside them, else the background: spread from
        // the pixels beside them, in pixel order.
        let (grid, z, state, queue) = (&mut self.labels, &self.z, &mut self.state, &mut self.queue);
        queue.clear();
        for &t in &self.taken {
            let t = t as usize;
            for m in [t - 1, t + 1, t - gw, t + gw] {
                if state[m] != TAKEN && !z[m].is_nan() {
                    queue.push(m as u32);
                }
            }
        }
        queue.sort_unstable();
        queue.dedup();
        let mut head = 0;
        while head < queue.len() {
            let k = queue[head] as usize;
            head += 1;
            for m in [k - 1, k + 1, k - gw, k + gw] {
                if state[m] == TAKEN && (z[m] - z[k]).abs() <= jump {
                    state[m] = KEPT;
                    grid[m] = grid[k];
                    queue.push(m as u32);
                }
            }
        }
        for &t in &self.taken {
            let t = t as usize;
            let (x, y) = (t % gw - 1, t / gw - 1);
            let p = (r.y0 + y) * w + r.x0 + x;
            labels[p] = if state[t] == TAKEN { 0 } else { grid[t] };
            self.changed.push((p as u32, labels[p]));
        }
        self.taken.len() as u64
    }

    /// Gives the pixels the last [`EdgeSnap::run`] changed the same new labels in `other`,
    /// another labelling of the same frame (the colour-guided one): the depth edge that took
    /// a pixel off one mask takes it off the other's. Pixels past `other`'s end are skipped.
    pub fn repeat_on(&self, other: &mut [u8]) {
        for &(p, l) in &self.changed {
            if let Some(o) = other.get_mut(p as usize) {
                *o = l;
            }
        }
    }

    /// Marks every object pixel of the `bw` × `bh` box [`CORE`] when no label-edge pixel (one
    /// with an 8-neighbour of another label in the box) lies within `band - 1` of it
    /// (chessboard distance: its distance to the edges is at least `band`), else [`BAND`].
    fn classify(&mut self, bw: usize, bh: usize, band: usize) {
        let (gw, sw) = (bw + 2, bw + 1);
        let (grid, sat) = (&self.labels, &mut self.sat);
        sat.clear();
        sat.resize(sw * (bh + 1), 0);
        // Rows and columns beyond the box repeat its last ones: a pixel is compared with its
        // neighbours in the box only.
        let row = |y: usize| &grid[(y + 1) * gw + 1..(y + 1) * gw + 1 + bw];
        let edge = &mut self.edge;
        edge.clear();
        edge.resize(bw, 0);
        for y in 0..bh {
            let (up, mid, down) = (row(y.saturating_sub(1)), row(y), row((y + 1).min(bh - 1)));
            let differs = |x: usize| {
                let (xl, xr) = (x.saturating_sub(1), (x + 1).min(bw - 1));
                let l = mid[x];
                [
                    up[xl], up[x], up[xr], mid[xl], mid[xr], down[xl], down[x], down[xr],
                ]
                .iter()
                .any(|&o| o != l)
            };
            edge[0] = u8::from(differs(0));
            edge[bw - 1] = u8::from(differs(bw - 1));
            if bw > 2 {
                // The inside of the row, in slices of one length (the compiler vectorises it).
                let m = bw - 2;
                let l = &mid[1..=m];
                let around = [
                    &up[..m],
                    &up[1..=m],
                    &up[2..],
                    &mid[..m],
                    &mid[2..],
                    &down[..m],
                    &down[1..=m],
                    &down[2..],
                ];
                let e = &mut edge[1..=m];
                e.fill(0);
                for o in around {
                    for ((e, &a), &c) in e.iter_mut().zip(o).zip(l) {
                        *e |= u8::from(a != c);
                    }
                }
            }
            let (above, this) = sat[y * sw..(y + 2) * sw].split_at_mut(sw);
            let mut run = 0u32;
            for ((s, &a), &e) in this[1..].iter_mut().zip(&above[1..]).zip(edge.iter()) {
                run += u32::from(e);
                *s = a.wrapping_add(run);
            }
        }
        // Per row, the edge pixels of each column within the band above and below, then of
        // the columns within the band beside.
        let reach = band - 1;
        let state = &mut self.state;
        let columns = &mut self.columns;
        columns.clear();
        columns.resize(sw, 0);
        for y in 0..bh {
            let (y0, y1) = (y.saturating_sub(reach) * sw, (y + band).min(bh) * sw);
            for ((c, &lo), &hi) in columns
                .iter_mut()
                .zip(&sat[y0..y0 + sw])
                .zip(&sat[y1..y1 + sw])
            {
                *c = hi.wrapping_sub(lo);
            }
            let cells = &grid[(y + 1) * gw + 1..(y + 1) * gw + 1 + bw];
            let marks = &mut state[(y + 1) * gw + 1..(y + 1) * gw + 1 + bw];
            for (x, (m, &l)) in marks.iter_mut().zip(cells).enumerate() {
                if l != 0 {
                    let (x0, x1) = (x.saturating_sub(reach), (x + band).min(bw));
                    *m = if columns[x1] == columns[x0] {
                        CORE
                    } else {
                        BAND
                    };
                }
            }
        }
    }

    /// Walks the same-label component (4-neighbourhood) of grid cell `start` until it meets
    /// a core pixel or one the cores reached: marks what it walked [`ANCHORED`] then, or
    /// [`ADRIFT`] when the component has none.
    fn find_anchor(&mut self, gw: usize, start: usize) {
        let l = self.labels[start];
        self.component.clear();
        self.component.push(start as u32);
        // Pixels being walked are marked ADRIFT until a core or an anchored pixel is met.
        self.anchor[start] = ADRIFT;
        let mut head = 0;
        let mut found = false;
        'walk: while head < self.component.len() {
            let k = self.component[head] as usize;
            head += 1;
            for m in [k - 1, k + 1, k - gw, k + gw] {
                if self.labels[m] != l {
                    continue;
                }
                if matches!(self.state[m], CORE | KEPT) || self.anchor[m] == ANCHORED {
                    found = true;
                    break 'walk;
                }
                if self.anchor[m] == 0 {
                    self.anchor[m] = ADRIFT;
                    self.component.push(m as u32);
                }
            }
        }
        if found {
            for &k in &self.component {
                self.anchor[k as usize] = ANCHORED;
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
            // Most rows of a frame hold no object: told by one pass the compiler vectorises.
            if line.iter().fold(0, |a, &l| a | l) == 0 {
                continue;
            }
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

/// Whether depths `a` and `b` lie within `jump` of each other, or either is unknown (NaN):
/// no contradiction.
#[inline]
fn within(a: f32, b: f32, jump: f32) -> bool {
    let d = (a - b).abs();
    d.is_nan() || d <= jump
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
    fn the_changes_repeat_on_another_labelling() {
        let (w, depth, _) = scene();
        let swollen = |grow: i64| -> Vec<u8> {
            (0..depth.len())
                .map(|k| {
                    let (x, y) = ((k % w) as i64, (k / w) as i64);
                    u8::from(
                        (10 - grow..30 + grow).contains(&x) && (10 - grow..30 + grow).contains(&y),
                    )
                })
                .collect()
        };
        let (mut labels, before) = (swollen(3), swollen(3));
        let mut snap = EdgeSnap::default();
        let changed = snap.run(&mut labels, w, &depth, rule(), 0.02, 8);
        assert!(changed > 0);
        // A labelling one pixel narrower on the left: the pixels the snap took off the first
        // go the same way, the others stay as they were.
        let mut other = before.clone();
        for y in 0..depth.len() / w {
            other[y * w + 7] = 0;
        }
        let kept = other.clone();
        snap.repeat_on(&mut other);
        for k in 0..other.len() {
            let expected = if labels[k] != before[k] {
                labels[k]
            } else {
                kept[k]
            };
            assert_eq!(other[k], expected, "pixel {k}");
        }
        // A shorter labelling takes what fits.
        snap.repeat_on(&mut other[..10]);
    }

    #[test]
    fn the_frame_border_is_no_edge() {
        // Boxes cut by the frame's corners (top left, bottom right), each swollen by 3 pixels
        // where the frame goes on: the border is no label edge (the first mask, 14 pixels
        // tall, would have no core if it were), the swollen rim goes back to the floor.
        let (w, h) = (60, 40);
        let mut depth = vec![800u16; w * h];
        let mut truth = vec![0u8; w * h];
        let mut labels = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let k = y * w + x;
                if x < 20 && y < 11 {
                    (depth[k], truth[k]) = (750, 1);
                } else if x >= 42 && y >= 22 {
                    (depth[k], truth[k]) = (760, 2);
                }
                if x < 23 && y < 14 {
                    labels[k] = 1;
                } else if x >= 39 && y >= 19 {
                    labels[k] = 2;
                }
            }
        }
        let changed = EdgeSnap::default().run(&mut labels, w, &depth, rule(), 0.02, 8);
        assert_eq!(labels, truth);
        assert_eq!(changed, (23 * 14 - 20 * 11) + (21 * 21 - 18 * 18));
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
