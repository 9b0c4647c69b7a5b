//! Object instances: the connected components (8-neighbourhood) of each class in the frame's
//! label map, with their size, box and centroid, and the observed depth over each.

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
    /// largest first. Afterwards [`Self::map`] tells each pixel's component.
    pub fn find(
        &mut self,
        labels: &[u8],
        width: u32,
        height: u32,
        min_pixels: u64,
    ) -> Vec<Component> {
        let (w, h) = (width as usize, height as usize);
        self.map.clear();
        if labels.len() != w * h {
            return Vec::new();
        }
        self.map.resize(w * h, 0);
        self.runs.clear();
        self.parent.clear();
        let mut prev = 0..0;
        for y in 0..h {
            let row = &labels[y * w..(y + 1) * w];
            let start = self.runs.len();
            let mut x = 0;
            while x < w {
                let c = row[x];
                let x0 = x;
                while x < w && row[x] == c {
                    x += 1;
                }
                if c != 0 {
                    self.runs.push(Run {
                        y: y as u32,
                        x0: x0 as u32,
                        x1: x as u32,
                        class: c,
                    });
                    self.parent.push((self.runs.len() - 1) as u32);
                }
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
                    if self.runs[k].class == run.class {
                        let (a, b) = (
                            root(&mut self.parent, r as u32),
                            root(&mut self.parent, k as u32),
                        );
                        // The older root stays: components keep raster order of discovery.
                        let (lo, hi) = if a < b { (a, b) } else { (b, a) };
                        self.parent[hi as usize] = lo;
                    }
                    k += 1;
                }
            }
            prev = start..self.runs.len();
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

    /// Per pixel: index + 1 of its component in the last [`Self::find`] (0: none).
    pub fn map(&self) -> &[u32] {
        &self.map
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
        let found = cc.find(&labels, 5, 4, 1);
        // The lone 1 at (2, 2) has no class-1 neighbour: (1, 1) is background.
        assert_eq!(found.len(), 4, "{found:?}");
        assert_eq!((found[0].class_id, found[0].pixels), (1, 3));
        assert_eq!((found[1].class_id, found[1].pixels), (2, 3));
        assert_eq!(found[0].bbox, [0, 0, 1, 1]);
        assert!(found[0].touches_border);
        let map = cc.map();
        assert_eq!(map[0], 1);
        assert_eq!(map[3], 2);
        let found = cc.find(&labels, 5, 4, 2);
        assert_eq!(found.len(), 2);
        assert_eq!(cc.map()[12], 0, "specks are unmapped");
        assert_eq!(cc.map()[19], 0);
        // Diagonal neighbours join.
        let diag = [1, 0, 0, 1];
        assert_eq!(cc.find(&diag, 2, 2, 1).len(), 1);
        assert!(cc.find(&diag, 3, 2, 1).is_empty(), "wrong size: nothing");
    }

    /// The run-based search against a plain flood fill on random label maps.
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
            let mut cc = Components::default();
            let found = cc.find(&labels, w as u32, h as u32, 1);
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
                            if labels[q] == labels[p] && seen[q] == 0 {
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
