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

/// Finds components with buffers kept between frames.
#[derive(Debug, Clone, Default)]
pub struct Components {
    /// Per pixel: index + 1 of its component in the last result (0: background or too small).
    map: Vec<u32>,
    stack: Vec<u32>,
    pixels_of: Vec<u32>,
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
        let n = w * h;
        if labels.len() != n {
            self.map.clear();
            return Vec::new();
        }
        self.map.clear();
        self.map.resize(n, 0);
        let mut found: Vec<Component> = Vec::new();
        // Component index + 1 of each pixel while searching (u32::MAX: dropped as too small).
        for seed in 0..n {
            let class = labels[seed];
            if class == 0 || self.map[seed] != 0 {
                continue;
            }
            let id = found.len() as u32 + 1;
            self.stack.clear();
            self.pixels_of.clear();
            self.stack.push(seed as u32);
            self.map[seed] = id;
            let mut c = Component {
                class_id: class,
                pixels: 0,
                bbox: [u32::MAX, u32::MAX, 0, 0],
                centroid_px: [0.0, 0.0],
                touches_border: false,
            };
            let (mut sx, mut sy) = (0f64, 0f64);
            while let Some(p) = self.stack.pop() {
                self.pixels_of.push(p);
                let (x, y) = (p as usize % w, p as usize / w);
                c.pixels += 1;
                sx += x as f64 + 0.5;
                sy += y as f64 + 0.5;
                c.bbox[0] = c.bbox[0].min(x as u32);
                c.bbox[1] = c.bbox[1].min(y as u32);
                c.bbox[2] = c.bbox[2].max(x as u32);
                c.bbox[3] = c.bbox[3].max(y as u32);
                if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
                    c.touches_border = true;
                }
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                        if (dx == 0 && dy == 0) || nx < 0 || ny < 0 {
                            continue;
                        }
                        let (nx, ny) = (nx as usize, ny as usize);
                        if nx >= w || ny >= h {
                            continue;
                        }
                        let q = ny * w + nx;
                        if labels[q] == class && self.map[q] == 0 {
                            self.map[q] = id;
                            self.stack.push(q as u32);
                        }
                    }
                }
            }
            if c.pixels >= min_pixels.max(1) {
                c.centroid_px = [sx / c.pixels as f64, sy / c.pixels as f64];
                found.push(c);
            } else {
                for &p in &self.pixels_of {
                    self.map[p as usize] = u32::MAX;
                }
            }
        }
        // Largest first; the map follows the new order.
        let mut order: Vec<usize> = (0..found.len()).collect();
        order.sort_by(|&a, &b| found[b].pixels.cmp(&found[a].pixels).then(a.cmp(&b)));
        let mut rank = vec![0u32; found.len() + 1];
        for (new, &old) in order.iter().enumerate() {
            rank[old + 1] = new as u32 + 1;
        }
        for m in self.map.iter_mut() {
            *m = if *m == u32::MAX { 0 } else { rank[*m as usize] };
        }
        order.into_iter().map(|i| found[i].clone()).collect()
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
        // The lone 1 at (2, 2) touches (1, 1)? No: (1, 1) is 0; it touches (1, 0)? Not adjacent.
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
