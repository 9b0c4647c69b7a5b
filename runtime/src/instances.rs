//! Object instances: the connected components (8-neighbourhood) of each class in the frame's
//! label map, with their size, box and centroid, and the observed depth over each.
//!
//! Objects of one class heaped in a bin touch in the image and their labels form one component.
//! Where the depth image is given ([`DepthCut`]), two neighbouring pixels only join when their
//! depths differ by at most [`DepthCut::jump_m`]: an object lying on another of its class is
//! cut from it along the depth edge of its silhouette. Readings that do not count (holes,
//! saturation) take, row by row, the farther of the valid readings beside them
//! ([`fill_row`]): the SR300's holes sit mostly in the shadow a near surface casts on a far
//! one, so a hole joins the surface behind and does not bridge the edge. Objects side by
//! side at one depth, or touching where their surfaces meet, stay joined.

use kreisel_hal::frame::DepthImage;
use serde::{Deserialize, Serialize};

/// One connected component of one class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Component {
    /// The class id (never 0, the background).
    pub class_id: u8,
    /// Pixels in the component.
    pub pixels: u64,
    /// `[x_min, y_min, x_max, y_max]`, inclusive pixel coordinates.
    pub bbox: [u32; 4],
    /// Mean pixel position `(x, y)`, pixel centres at `+0.5`.
    pub centroid_px: [f64; 2],
    /// Whether it touches the image border (it may be cut off).
    pub touches_border: bool,
}

/// A horizontal run of one class in one row.
#[derive(Debug, Clone, Copy)]
struct Run {
    y: u32,
    x0: u32,
    /// Exclusive.
    x1: u32,
    class: u8,
}

/// Finds components with buffers kept between frames: runs of equal labels per row, joined
/// with the runs they touch in the row above (8-neighbourhood) by union-find, so the cost
/// follows the number of runs, not of pixels.
#[derive(Debug, Clone, Default)]
pub struct Components {
    /// Per pixel: index + 1 of its component in the last result (0: background or too small).
    map: Vec<u32>,
    runs: Vec<Run>,
    parent: Vec<u32>,
    /// Per run: the index of its component among those found (`u32::MAX`: none yet).
    slot: Vec<u32>,
    /// Two rows of filled depth in metres (this one and the one above), for [`DepthCut`].
    rows: Vec<f32>,
    /// Touching runs of one class kept apart by the depth: `(run, run, border pixels)`.
    cuts: Vec<(u32, u32, u32)>,
    /// Pixels per root run.
    size: Vec<u64>,
    /// Pixels to visit in [`Self::adopt`].
    queue: Vec<u32>,
}

/// The depth that cuts components at its edges.
#[derive(Debug, Clone, Copy)]
pub struct DepthCut<'a> {
    /// Raw readings, one per label pixel.
    pub raw: &'a [u16],
    pub rule: DepthRule,
    /// Neighbours whose depths differ by more than this (metres) are not joined.
    pub jump_m: f64,
    /// A part the cut leaves with fewer pixels than this is no instance of its own: it joins
    /// the part it shares the longest cut border with (a handle in front of its body, the
    /// inside of a roll seen through its end, labels spilt onto what lies behind).
    pub fragment_pixels: u64,
}

/// `raw` in metres with the readings that do not count replaced by the farther of the nearest
/// valid readings left and right of their gap (the one there is at a row's end); NaN across a
/// row without any valid reading.
pub fn fill_row(raw: &[u16], rule: DepthRule, out: &mut [f32]) {
    let mut last: Option<f32> = None;
    let mut gap = 0;
    for (x, &r) in raw.iter().enumerate() {
        if let Some(m) = rule.metres(r) {
            let m = m as f32;
            let v = last.map_or(m, |l| l.max(m));
            out[gap..x].fill(v);
            out[x] = m;
            last = Some(m);
            gap = x + 1;
        }
    }
    out[gap..raw.len()].fill(last.unwrap_or(f32::NAN));
}

/// A part with fewer pixels than this many per pixel pair of its cut borders (diagonal pairs
/// included, about 2.5 per pixel of edge) is a band along the edge, not an object: labels the
/// segmentation spills over a silhouette onto what lies behind it (its logits are at a quarter
/// of the frame's resolution). Measured on the zoo (`kreisel eval`, 30 bin scenes, seed 4242):
/// 3 and 4 leave the instances found as they are (182, 181 of 183) and drop false detections
/// from 347 to 264 and 234; 6 drops them to 211 but loses 17 instances.
pub const BAND_PIXELS_PER_BORDER: u64 = 4;

/// Whether two filled depths may join (NaN, no depth in the row, joins anything).
#[inline]
fn near(a: f32, b: f32, jump: f32) -> bool {
    a.is_nan() || b.is_nan() || (a - b).abs() <= jump
}

/// Whether some pixel of `run` and an 8-neighbour of it in `up` (the touching run of the row
/// above) have depths that may join.
fn touch_near(run: &Run, up: &Run, cur: &[f32], above: &[f32], jump: f32) -> bool {
    let from = run.x0.max(up.x0.saturating_sub(1));
    let to = run.x1.min(up.x1 + 1);
    (from..to).any(|x| {
        let lo = x.saturating_sub(1).max(up.x0);
        let hi = (x + 1).min(up.x1 - 1);
        (lo..=hi).any(|xu| near(cur[x as usize], above[xu as usize], jump))
    })
}

fn root(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let p = parent[i as usize];
        parent[i as usize] = parent[p as usize];
        i = p;
    }
    i
}

impl Components {
    /// The components of `labels` (`width × height`) with at least `min_pixels` pixels,
    /// largest first, cut at depth edges where `depth` is given (and has one reading per
    /// label). Afterwards [`Self::map`] tells each pixel's component.
    pub fn find(
        &mut self,
        labels: &[u8],
        width: u32,
        height: u32,
        min_pixels: u64,
        depth: Option<DepthCut<'_>>,
    ) -> Vec<Component> {
        let (w, h) = (width as usize, height as usize);
        self.map.clear();
        if labels.len() != w * h {
            return Vec::new();
        }
        let depth = depth.filter(|d| d.raw.len() == w * h && d.jump_m >= 0.0);
        self.rows.clear();
        if depth.is_some() {
            self.rows.resize(2 * w, f32::NAN);
        }
        self.map.resize(w * h, 0);
        self.runs.clear();
        self.parent.clear();
        self.cuts.clear();
        let jump = depth.map_or(f32::INFINITY, |d| d.jump_m as f32);
        let mut prev = 0..0;
        for y in 0..h {
            let row = &labels[y * w..(y + 1) * w];
            // A row without object pixels has no runs, and its depth is never read: not even
            // by the row below, which finds no runs above to join.
            if row.iter().fold(0, |a, &l| a | l) == 0 {
                prev = self.runs.len()..self.runs.len();
                continue;
            }
            // This row's filled depth in one half of `rows`, the row above's in the other.
            let (cur, above): (&[f32], &[f32]) = match depth {
                Some(d) => {
                    let (a, b) = self.rows.split_at_mut(w);
                    let (cur, above) = if y % 2 == 0 { (a, b) } else { (b, a) };
                    fill_row(&d.raw[y * w..(y + 1) * w], d.rule, cur);
                    (cur, above)
                }
                None => (&[], &[]),
            };
            let start = self.runs.len();
            let mut x = 0;
            let mut cut_left = false;
            while x < w {
                let c = row[x];
                let x0 = x;
                x += 1;
                while x < w
                    && row[x] == c
                    && (c == 0 || cur.is_empty() || near(cur[x - 1], cur[x], jump))
                {
                    x += 1;
                }
                if c != 0 {
                    let i = self.runs.len() as u32;
                    self.runs.push(Run {
                        y: y as u32,
                        x0: x0 as u32,
                        x1: x as u32,
                        class: c,
                    });
                    self.parent.push(i);
                    if cut_left {
                        self.cuts.push((i - 1, i, 1));
                    }
                }
                cut_left = c != 0 && x < w && row[x] == c;
            }
            // Join with the touching runs of the row above (diagonals included).
            let mut j = prev.start;
            for r in start..self.runs.len() {
                let run = self.runs[r];
                while j < prev.end && self.runs[j].x1 < run.x0 {
                    j += 1;
                }
                let mut k = j;
                while k < prev.end && self.runs[k].x0 <= run.x1 {
                    let other = self.runs[k];
                    if other.class != run.class {
                    } else if cur.is_empty() || touch_near(&run, &other, cur, above, jump) {
                        let (a, b) = (
                            root(&mut self.parent, r as u32),
                            root(&mut self.parent, k as u32),
                        );
                        // The older root stays: components keep raster order of discovery.
                        let (lo, hi) = if a < b { (a, b) } else { (b, a) };
                        self.parent[hi as usize] = lo;
                    } else {
                        let border = run
                            .x1
                            .min(other.x1 + 1)
                            .saturating_sub(run.x0.max(other.x0.saturating_sub(1)));
                        self.cuts.push((r as u32, k as u32, border));
                    }
                    k += 1;
                }
            }
            prev = start..self.runs.len();
        }
        if let Some(d) = depth {
            self.join_fragments(d.fragment_pixels);
        }
        // Statistics per component, in order of each one's first run.
        let mut found: Vec<(Component, f64, f64)> = Vec::new();
        self.slot.clear();
        self.slot.resize(self.runs.len(), u32::MAX);
        for r in 0..self.runs.len() {
            let root = root(&mut self.parent, r as u32) as usize;
            if self.slot[root] == u32::MAX {
                self.slot[root] = found.len() as u32;
                found.push((
                    Component {
                        class_id: self.runs[r].class,
                        pixels: 0,
                        bbox: [u32::MAX, u32::MAX, 0, 0],
                        centroid_px: [0.0, 0.0],
                        touches_border: false,
                    },
                    0.0,
                    0.0,
                ));
            }
            let Run { y, x0, x1, .. } = self.runs[r];
            let (c, sx, sy) = &mut found[self.slot[root] as usize];
            let len = u64::from(x1 - x0);
            c.pixels += len;
            *sx += len as f64 * (f64::from(x0) + f64::from(x1)) / 2.0;
            *sy += len as f64 * (f64::from(y) + 0.5);
            c.bbox[0] = c.bbox[0].min(x0);
            c.bbox[1] = c.bbox[1].min(y);
            c.bbox[2] = c.bbox[2].max(x1 - 1);
            c.bbox[3] = c.bbox[3].max(y);
            if x0 == 0 || x1 as usize == w || y == 0 || y as usize + 1 == h {
                c.touches_border = true;
            }
        }
        // Largest first among those large enough; ties keep the order of discovery.
        let mut order: Vec<usize> = (0..found.len())
            .filter(|&i| found[i].0.pixels >= min_pixels.max(1))
            .collect();
        order.sort_by(|&a, &b| found[b].0.pixels.cmp(&found[a].0.pixels).then(a.cmp(&b)));
        let mut rank = vec![0u32; found.len()];
        for (new, &old) in order.iter().enumerate() {
            rank[old] = new as u32 + 1;
        }
        for r in 0..self.runs.len() {
            let root = root(&mut self.parent, r as u32) as usize;
            let k = rank[self.slot[root] as usize];
            if k > 0 {
                let Run { y, x0, x1, .. } = self.runs[r];
                let base = y as usize * w;
                self.map[base + x0 as usize..base + x1 as usize].fill(k);
            }
        }
        order
            .into_iter()
            .map(|i| {
                let (mut c, sx, sy) = found[i].clone();
                c.centroid_px = [sx / c.pixels as f64, sy / c.pixels as f64];
                c
            })
            .collect()
    }

    /// Joins each part under `fragment_pixels`, or thinner than a band along its cut border
    /// ([`BAND_PIXELS_PER_BORDER`]), smallest first, to the part it shares the longest cut
    /// border with (counted over its own borders, not those of smaller parts joined to it
    /// before).
    fn join_fragments(&mut self, fragment_pixels: u64) {
        if self.cuts.is_empty() || fragment_pixels == 0 {
            return;
        }
        self.size.clear();
        self.size.resize(self.runs.len(), 0);
        for r in 0..self.runs.len() {
            let root = root(&mut self.parent, r as u32) as usize;
            self.size[root] += u64::from(self.runs[r].x1 - self.runs[r].x0);
        }
        // Borders between parts, each pair once per direction, grouped by the first part:
        // only those of a part small enough to join another are kept.
        let mut edges = std::mem::take(&mut self.cuts);
        let n = edges.len();
        for i in 0..n {
            let (a, b, len) = edges[i];
            let (ra, rb) = (root(&mut self.parent, a), root(&mut self.parent, b));
            edges[i] = (ra, rb, len);
            edges.push((rb, ra, len));
        }
        edges.retain(|&(a, b, _)| a != b);
        edges.sort_unstable();
        edges.dedup_by(|next, kept| {
            let same = (next.0, next.1) == (kept.0, kept.1);
            if same {
                kept.2 += next.2;
            }
            same
        });
        // The parts to join, smallest first: (size, first edge).
        let mut order: Vec<(u64, u32, usize)> = Vec::new();
        for (i, e) in edges.iter().enumerate() {
            if i == 0 || edges[i - 1].0 != e.0 {
                let border: u64 = edges[i..]
                    .iter()
                    .take_while(|f| f.0 == e.0)
                    .map(|f| u64::from(f.2))
                    .sum();
                let n = self.size[e.0 as usize];
                if n < fragment_pixels || n < BAND_PIXELS_PER_BORDER * border {
                    order.push((n, e.0, i));
                }
            }
        }
        order.sort_unstable();
        let mut best: Vec<(u32, u32)> = Vec::new();
        for &(_, part, first) in &order {
            let own = root(&mut self.parent, part);
            if own != part && self.size[own as usize] >= fragment_pixels {
                continue;
            }
            best.clear();
            for &(a, b, len) in edges[first..].iter().take_while(|e| e.0 == part) {
                debug_assert_eq!(a, part);
                let other = root(&mut self.parent, b);
                if other == own {
                    continue;
                }
                match best.iter_mut().find(|(o, _)| *o == other) {
                    Some((_, l)) => *l += len,
                    None => best.push((other, len)),
                }
            }
            let Some(&(into, _)) = best.iter().max_by_key(|&&(o, l)| (l, std::cmp::Reverse(o)))
            else {
                continue;
            };
            let (lo, hi) = if own < into { (own, into) } else { (into, own) };
            self.parent[hi as usize] = lo;
            self.size[lo as usize] += self.size[hi as usize];
        }
        edges.clear();
        self.cuts = edges;
    }

    /// Moves the instance map onto `labels`, another labelling of the same frame whose class
    /// edges lie elsewhere (the colour-guided boundaries,
    /// [`crate::labels::Upsampler::run_guided`]): the instances stay the ones parted on the
    /// labels [`Self::find`] saw (`class_of[i]` the class of instance `i + 1`), their masks take
    /// the new labels' edges. A pixel leaves its instance where `labels` gives it another
    /// class; a pixel of class `c` in `labels` that no instance holds joins the instance of
    /// class `c` it reaches through pixels of `c` (8-neighbourhood, breadth first: the nearest
    /// one), and stays without an instance where none is reached. So a thin part that the new
    /// labels cut off its body does not become an instance of its own. Returns each
    /// instance's statistics over its moved mask, in the map's order (`pixels` 0 where it
    /// kept none). `labels` of another size than the map leaves it as it was and returns
    /// nothing.
    pub fn adopt(
        &mut self,
        labels: &[u8],
        width: u32,
        height: u32,
        class_of: &[u8],
    ) -> Vec<Component> {
        let (w, h) = (width as usize, height as usize);
        if labels.len() != w * h || self.map.len() != w * h {
            return Vec::new();
        }
        let class = |m: u32| {
            class_of
                .get((m as usize).wrapping_sub(1))
                .copied()
                .unwrap_or(0)
        };
        for (m, &l) in self.map.iter_mut().zip(labels) {
            if *m > 0 && class(*m) != l {
                *m = 0;
            }
        }
        let neighbours = |p: usize, f: &mut dyn FnMut(usize)| {
            let (x, y) = (p % w, p / w);
            for ny in y.saturating_sub(1)..(y + 2).min(h) {
                for nx in x.saturating_sub(1)..(x + 2).min(w) {
                    if (nx, ny) != (x, y) {
                        f(ny * w + nx);
                    }
                }
            }
        };
        // Seeds: instance pixels beside a pixel of their class that no instance holds.
        let mut queue = std::mem::take(&mut self.queue);
        queue.clear();
        for p in 0..w * h {
            let m = self.map[p];
            if m == 0 {
                continue;
            }
            let c = class(m);
            let mut seed = false;
            neighbours(p, &mut |q| seed |= self.map[q] == 0 && labels[q] == c);
            if seed {
                queue.push(p as u32);
            }
        }
        let mut head = 0;
        while head < queue.len() {
            let p = queue[head] as usize;
            head += 1;
            let m = self.map[p];
            let c = class(m);
            let map = &mut self.map;
            neighbours(p, &mut |q| {
                if map[q] == 0 && labels[q] == c {
                    map[q] = m;
                    queue.push(q as u32);
                }
            });
        }
        self.queue = queue;
        let mut moved: Vec<(Component, f64, f64)> = class_of
            .iter()
            .map(|&class_id| {
                let c = Component {
                    class_id,
                    pixels: 0,
                    bbox: [u32::MAX, u32::MAX, 0, 0],
                    centroid_px: [0.0, 0.0],
                    touches_border: false,
                };
                (c, 0.0, 0.0)
            })
            .collect();
        for (p, &m) in self.map.iter().enumerate() {
            let Some((c, sx, sy)) = (m as usize).checked_sub(1).and_then(|i| moved.get_mut(i))
            else {
                continue;
            };
            let (x, y) = ((p % w) as u32, (p / w) as u32);
            c.pixels += 1;
            c.bbox = [
                c.bbox[0].min(x),
                c.bbox[1].min(y),
                c.bbox[2].max(x),
                c.bbox[3].max(y),
            ];
            *sx += f64::from(x) + 0.5;
            *sy += f64::from(y) + 0.5;
            c.touches_border |= x == 0 || y == 0 || x as usize + 1 == w || y as usize + 1 == h;
        }
        moved
            .into_iter()
            .map(|(mut c, sx, sy)| {
                if c.pixels > 0 {
                    c.centroid_px = [sx / c.pixels as f64, sy / c.pixels as f64];
                }
                c
            })
            .collect()
    }

    /// Renumbers the map: component `i + 1` becomes `new_id[i]` (0: none); ids past the table
    /// become 0.
    pub fn renumber(&mut self, new_id: &[u32]) {
        for m in self.map.iter_mut().filter(|m| **m > 0) {
            *m = new_id.get(*m as usize - 1).copied().unwrap_or(0);
        }
    }

    /// Per pixel: index + 1 of its component in the last [`Self::find`] (0: none).
    pub fn map(&self) -> &[u32] {
        &self.map
    }

    /// The map, for a later stage that adds pixels to its instances ([`crate::complete`]).
    pub(crate) fn map_mut(&mut self) -> &mut [u32] {
        &mut self.map
    }
}

/// Depth readings that count: not 0 (no depth), not the sensor's saturated 65535, and in
/// metres within `range_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthRule {
    pub scale_m: f64,
    pub range_m: (f64, f64),
}

impl DepthRule {
    /// `None` when the scale itself is unusable (zero, negative, NaN, infinite).
    pub fn new(scale_m: f64) -> Option<Self> {
        (scale_m.is_finite() && scale_m > 0.0).then_some(DepthRule {
            scale_m,
            range_m: (0.05, 20.0),
        })
    }

    /// The reading in metres if it counts.
    #[inline]
    pub fn metres(&self, raw: u16) -> Option<f64> {
        if raw == 0 || raw == u16::MAX {
            return None;
        }
        let m = f64::from(raw) * self.scale_m;
        (m >= self.range_m.0 && m <= self.range_m.1).then_some(m)
    }
}

/// Median valid depth (metres) over each component of `map` (index + 1 per pixel), and the
/// share of its pixels with a valid reading; `None` where none is valid. `scratch` holds the
/// readings between calls.
pub fn median_depths(
    map: &[u32],
    count: usize,
    depth: &DepthImage,
    rule: Option<DepthRule>,
    scratch: &mut Vec<Vec<f64>>,
) -> Vec<(Option<f64>, f64)> {
    scratch.resize_with(count.max(scratch.len()), Vec::new);
    for s in scratch.iter_mut() {
        s.clear();
    }
    let mut totals = vec![0u64; count];
    if let Some(rule) = rule {
        if depth.as_raw().len() == map.len() {
            for (&m, &d) in map.iter().zip(depth.as_raw()) {
                if m == 0 || m as usize > count {
                    continue;
                }
                totals[m as usize - 1] += 1;
                if let Some(v) = rule.metres(d) {
                    scratch[m as usize - 1].push(v);
                }
            }
        }
    }
    (0..count)
        .map(|i| {
            let v = &mut scratch[i];
            if v.is_empty() {
                return (None, 0.0);
            }
            let mid = v.len() / 2;
            let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
            (Some(*m), v.len() as f64 / totals[i].max(1) as f64)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_split_by_class_and_connectivity_and_drop_specks() {
        #[rustfmt::skip]
        let labels = [
            1, 1, 0, 2, 2,
            1, 0, 0, 2, 0,
            0, 0, 1, 0, 0,
            0, 0, 0, 0, 3,
        ];
        let mut cc = Components::default();
        let found = cc.find(&labels, 5, 4, 1, None);
        // The lone 1 at (2, 2) has no class-1 neighbour: (1, 1) is background.
        assert_eq!(found.len(), 4, "{found:?}");
        assert_eq!((found[0].class_id, found[0].pixels), (1, 3));
        assert_eq!((found[1].class_id, found[1].pixels), (2, 3));
        assert_eq!(found[0].bbox, [0, 0, 1, 1]);
        assert!(found[0].touches_border);
        let map = cc.map();
        assert_eq!(map[0], 1);
        assert_eq!(map[3], 2);
        let found = cc.find(&labels, 5, 4, 2, None);
        assert_eq!(found.len(), 2);
        assert_eq!(cc.map()[12], 0, "specks are unmapped");
        assert_eq!(cc.map()[19], 0);
        // Diagonal neighbours join.
        let diag = [1, 0, 0, 1];
        assert_eq!(cc.find(&diag, 2, 2, 1, None).len(), 1);
        assert!(
            cc.find(&diag, 3, 2, 1, None).is_empty(),
            "wrong size: nothing"
        );
    }

    /// The run-based search against a plain flood fill on random label maps, with and without
    /// random depth (holes and three depths, two of them close enough to join).
    #[test]
    fn adopted_labels_move_the_masks_and_keep_the_instances() {
        // Parted on these: a class-1 body with a thin arm (x = 6), a small class-2 object.
        #[rustfmt::skip]
        let plain = [
            0, 1, 1, 1, 1, 1, 1, 0, 0, 0,
            0, 1, 1, 1, 1, 0, 1, 0, 0, 0,
            0, 1, 1, 1, 1, 0, 0, 0, 0, 0,
            0, 0, 0, 0, 0, 0, 0, 2, 2, 0,
            0, 0, 0, 0, 0, 0, 0, 2, 2, 0,
        ];
        // The other labelling: the arm's root (5, 0) is floor, so the arm stands apart; the
        // body is one column wider on the left; a class-1 speck far off; the class-2 object
        // mostly floor.
        #[rustfmt::skip]
        let moved = [
            1, 1, 1, 1, 1, 0, 1, 0, 0, 0,
            1, 1, 1, 1, 1, 0, 1, 0, 0, 0,
            1, 1, 1, 1, 1, 0, 0, 0, 0, 1,
            0, 0, 0, 0, 0, 0, 0, 2, 0, 0,
            0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
        ];
        let mut cc = Components::default();
        let found = cc.find(&plain, 10, 5, 1, None);
        assert_eq!(found.len(), 2);
        // Parted on the moved labels, the arm would be an instance of its own.
        assert_eq!(Components::default().find(&moved, 10, 5, 1, None).len(), 4);
        let classes: Vec<u8> = found.iter().map(|c| c.class_id).collect();
        let after = cc.adopt(&moved, 10, 5, &classes);
        assert_eq!(after.len(), 2);
        let body = &after[0];
        assert_eq!((body.class_id, body.pixels), (1, 17));
        assert_eq!(body.bbox, [0, 0, 6, 2]);
        assert!(body.touches_border);
        let mean_x = (3 * (1 + 2 + 3 + 4) + 2 * 6) as f64 / 17.0 + 0.5;
        assert!((body.centroid_px[0] - mean_x).abs() < 1e-9, "{body:?}");
        assert_eq!((after[1].class_id, after[1].pixels), (2, 1));
        assert_eq!(after[1].bbox, [7, 3, 7, 3]);
        let map = cc.map();
        for (p, &m) in map.iter().enumerate() {
            let expected = match moved[p] {
                1 if p != 29 => 1,
                2 => 2,
                _ => 0,
            };
            assert_eq!(m, expected, "pixel ({}, {})", p % 10, p / 10);
        }
        // Labels of another size change nothing.
        let before = cc.map().to_vec();
        assert!(cc.adopt(&moved[..40], 10, 4, &classes).is_empty());
        assert_eq!(cc.map(), &before[..]);
    }

    #[test]
    fn runs_and_union_find_agree_with_a_flood_fill() {
        let (w, h) = (37usize, 23usize);
        let mut s = 0x9E37_79B9_7F4A_7C15u64;
        for round in 0..50u32 {
            let labels: Vec<u8> = (0..w * h)
                .map(|_| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    // Few classes and much background make larger, winding components.
                    [0, 0, 1, 2][(s % 4) as usize]
                        * u8::from(round.is_multiple_of(2) || !s.is_multiple_of(3))
                })
                .collect();
            let raw: Vec<u16> = (0..w * h)
                .map(|_| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    [0, 800, 810, 850, 850, 800][(s % 6) as usize]
                })
                .collect();
            let rule = DepthRule::new(0.001).unwrap();
            let cut = (round % 4 >= 2).then_some(DepthCut {
                raw: &raw,
                rule,
                jump_m: 0.02,
                fragment_pixels: 0,
            });
            let mut filled = vec![0f32; w * h];
            for y in 0..h {
                fill_row(
                    &raw[y * w..(y + 1) * w],
                    rule,
                    &mut filled[y * w..(y + 1) * w],
                );
            }
            let joins = |p: usize, q: usize| {
                labels[q] == labels[p] && (cut.is_none() || near(filled[p], filled[q], 0.02))
            };
            let mut cc = Components::default();
            let found = cc.find(&labels, w as u32, h as u32, 1, cut);
            // Flood fill reference.
            let mut seen = vec![0u32; w * h];
            let mut sizes = Vec::new();
            for seed in 0..w * h {
                if labels[seed] == 0 || seen[seed] != 0 {
                    continue;
                }
                sizes.push(0u64);
                let id = sizes.len() as u32;
                let mut stack = vec![seed];
                seen[seed] = id;
                while let Some(p) = stack.pop() {
                    *sizes.last_mut().unwrap() += 1;
                    let (x, y) = ((p % w) as i64, (p / w) as i64);
                    for dy in -1..=1 {
                        for dx in -1..=1 {
                            let (nx, ny) = (x + dx, y + dy);
                            if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                                continue;
                            }
                            let q = ny as usize * w + nx as usize;
                            if joins(p, q) && seen[q] == 0 {
                                seen[q] = id;
                                stack.push(q);
                            }
                        }
                    }
                }
            }
            let mut want = sizes.clone();
            want.sort_unstable_by(|a, b| b.cmp(a));
            let got: Vec<u64> = found.iter().map(|c| c.pixels).collect();
            assert_eq!(got, want, "round {round}");
            // Same partition: pixels share a component exactly when the reference says so.
            for p in 0..w * h {
                for q in [p + 1, p + w] {
                    if q < w * h {
                        assert_eq!(
                            cc.map()[p] == cc.map()[q],
                            seen[p] == seen[q],
                            "round {round}, pixels {p} {q}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn holes_take_the_farther_reading_beside_them() {
        let rule = DepthRule::new(0.001).unwrap();
        let mut out = [0f32; 8];
        fill_row(&[0, 500, 0, 0, 900, u16::MAX, 700, 0], rule, &mut out);
        assert_eq!(out, [0.5, 0.5, 0.9, 0.9, 0.9, 0.9, 0.7, 0.7]);
        fill_row(&[0, 0, 0, 0, 0, 0, 0, 0], rule, &mut out);
        assert!(out.iter().all(|v| v.is_nan()));
    }

    /// `cells` (`w` wide) with every cell grown to `k × k` pixels.
    fn scaled<T: Copy>(cells: &[T], w: usize, k: usize) -> Vec<T> {
        let h = cells.len() / w;
        (0..h * k * w * k)
            .map(|i| cells[(i / (w * k)) / k * w + (i % (w * k)) / k])
            .collect()
    }

    /// Two objects of one class, one lying on the other: one component without depth, two
    /// with it; the hole in the shadow joins the far one, a hole inside an object cuts nothing.
    #[test]
    fn a_depth_edge_cuts_one_class_into_two_instances() {
        // 8 × 6 cells of 12 × 12 pixels. The far object at 0.80 m, the near one (the right
        // three columns, rows 1–4) at 0.74 m; its shadow (a hole) on the far one left of it; a
        // hole inside the far one.
        let (cw, ch, k) = (8usize, 6usize, 12usize);
        let (w, h) = (cw * k, ch * k);
        let mut cells = vec![800u16; cw * ch];
        for y in 1..5 {
            cells[y * cw + 4] = 0;
            for x in 5..8 {
                cells[y * cw + x] = 740;
            }
        }
        cells[cw + 1] = 0;
        let raw = scaled(&cells, cw, k);
        let labels = vec![1u8; w * h];
        let rule = DepthRule::new(0.001).unwrap();
        let mut cc = Components::default();
        assert_eq!(cc.find(&labels, w as u32, h as u32, 1, None).len(), 1);
        let cut = DepthCut {
            raw: &raw,
            rule,
            jump_m: 0.02,
            fragment_pixels: 0,
        };
        let found = cc.find(&labels, w as u32, h as u32, 1, Some(cut));
        assert_eq!(found.len(), 2, "{found:?}");
        assert_eq!((found[0].pixels, found[1].pixels), (36 * 144, 12 * 144));
        assert_eq!(found[1].bbox, [60, 12, 95, 59]);
        assert_eq!(
            cc.map()[k * w + 4 * k],
            1,
            "the shadow joins the far object"
        );
        let loose = DepthCut { jump_m: 0.1, ..cut };
        assert_eq!(
            cc.find(&labels, w as u32, h as u32, 1, Some(loose)).len(),
            1
        );
        // A part under `fragment_pixels` joins the one beside it; at the bound it stays.
        let joined = DepthCut {
            fragment_pixels: 12 * 144 + 1,
            ..cut
        };
        let found = cc.find(&labels, w as u32, h as u32, 1, Some(joined));
        assert_eq!(
            found.iter().map(|c| c.pixels).collect::<Vec<_>>(),
            [48 * 144]
        );
        let kept = DepthCut {
            fragment_pixels: 12 * 144,
            ..cut
        };
        assert_eq!(cc.find(&labels, w as u32, h as u32, 1, Some(kept)).len(), 2);
    }

    /// A thin band along a depth edge joins the part it borders; a compact part of the same
    /// size beside the same edge stays an instance.
    #[test]
    fn a_band_along_an_edge_joins_and_a_compact_part_stays() {
        let (w, h) = (60usize, 40usize);
        let labels = vec![1u8; w * h];
        let rule = DepthRule::new(0.001).unwrap();
        let mut cc = Components::default();
        let parts = |raw: &[u16], cc: &mut Components| -> Vec<u64> {
            let cut = DepthCut {
                raw,
                rule,
                jump_m: 0.02,
                fragment_pixels: 10,
            };
            let found = cc.find(&labels, w as u32, h as u32, 1, Some(cut));
            found.iter().map(|c| c.pixels).collect()
        };
        // The near object fills rows 15–39; rows 0–14 (900 pixels) lie 10 cm behind it.
        let band: Vec<u16> = (0..w * h)
            .map(|i| if i < 15 * w { 900 } else { 800 })
            .collect();
        assert_eq!(parts(&band, &mut cc), [1500, 900], "15 rows are no band");
        // Two rows (120 pixels) behind it are.
        let band: Vec<u16> = (0..w * h)
            .map(|i| if i < 2 * w { 900 } else { 800 })
            .collect();
        assert_eq!(parts(&band, &mut cc), [2400]);
        // 900 pixels behind it as a 30 × 30 square in the corner: an object of its own.
        let square: Vec<u16> = (0..w * h)
            .map(|i| if i % w < 30 && i / w < 30 { 900 } else { 800 })
            .collect();
        assert_eq!(parts(&square, &mut cc), [1500, 900]);
    }

    /// A fragment between two parts joins the one it shares the longer border with.
    #[test]
    fn a_fragment_joins_the_part_with_the_longer_border() {
        // 9 × 4 cells of 12 × 12 pixels: columns 0–3 at 0.70 m, 4 at 0.75 m (the fragment,
        // 576 pixels), 5–8 at 0.80 m.
        let (cw, ch, k) = (9usize, 4usize, 12usize);
        let (w, h) = (cw * k, ch * k);
        let cells: Vec<u16> = (0..cw * ch)
            .map(|i| match i % cw {
                0..=3 => 700,
                4 => 750,
                _ => 800,
            })
            .collect();
        let raw = scaled(&cells, cw, k);
        let rule = DepthRule::new(0.001).unwrap();
        let cut = DepthCut {
            raw: &raw,
            rule,
            jump_m: 0.02,
            fragment_pixels: 600,
        };
        let mut cc = Components::default();
        let labels = vec![1u8; w * h];
        let found = cc.find(&labels, w as u32, h as u32, 1, Some(cut));
        let sizes: Vec<u64> = found.iter().map(|c| c.pixels).collect();
        // Both borders are equally long here: the tie goes to the older part (left).
        assert_eq!(sizes, [20 * 144, 16 * 144]);
        assert_eq!(cc.map()[4 * k], cc.map()[0]);
        // Make the near part's border shorter: its lower two rows of cells become background.
        let mut labels = labels.clone();
        for y in 2 * k..h {
            labels[y * w..y * w + 4 * k].fill(0);
        }
        let found = cc.find(&labels, w as u32, h as u32, 1, Some(cut));
        let sizes: Vec<u64> = found.iter().map(|c| c.pixels).collect();
        assert_eq!(sizes, [20 * 144, 8 * 144], "{found:?}");
        assert_eq!(
            cc.map()[4 * k],
            cc.map()[8 * k],
            "the fragment joined the far part"
        );
    }

    #[test]
    fn median_depth_skips_holes_saturation_and_bad_scales() {
        let map = [1, 1, 1, 1, 2, 0];
        let depth = DepthImage::from_raw(6, 1, vec![0, 8000, 8800, u16::MAX, 0, 5]).unwrap();
        let mut scratch = Vec::new();
        let rule = DepthRule::new(1.0 / 8000.0);
        let d = median_depths(&map, 2, &depth, rule, &mut scratch);
        assert_eq!(d[0].0, Some(1.1));
        assert!((d[0].1 - 0.5).abs() < 1e-12);
        assert_eq!(d[1], (None, 0.0));
        assert!(DepthRule::new(f64::NAN).is_none() && DepthRule::new(0.0).is_none());
        let d = median_depths(&map, 2, &depth, None, &mut scratch);
        assert_eq!(d[0], (None, 0.0));
    }
}
