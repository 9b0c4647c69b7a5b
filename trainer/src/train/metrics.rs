//! Segmentation metrics: per-pixel argmax over the logits — uninformed (all classes) or
//! informed (only the classes known to be present, thesis 7.2) — and intersection over union
//! per class accumulated over a whole split.

use kreisel_models::classes::IGNORE_ID;
use serde::{Deserialize, Serialize};

/// Class per pixel of `logits` (`classes × pixels`, channel-major as the net writes them);
/// with `allowed`, only the classes marked there compete: the runtime's own argmax
/// (`kreisel_runtime::labels::argmax`), so validation scores what the robot will compute.
pub fn argmax(logits: &[f32], classes: usize, allowed: Option<&[bool]>, out: &mut Vec<u8>) {
    let pixels = logits.len() / classes.max(1);
    out.clear();
    out.resize(pixels, 0);
    let mut best = vec![f32::NEG_INFINITY; pixels];
    kreisel_runtime::labels::argmax(logits, classes, allowed, out, &mut best);
}

/// True positives, false positives and false negatives per class, and which class the
/// pixels of each class were taken for.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Confusion {
    pub tp: Vec<u64>,
    pub fp: Vec<u64>,
    pub fn_: Vec<u64>,
    /// Pixels by true class (row) and predicted class (column), `classes × classes`.
    #[serde(default)]
    pub counts: Vec<u64>,
}

impl Confusion {
    pub fn new(classes: usize) -> Self {
        Self {
            tp: vec![0; classes],
            fp: vec![0; classes],
            fn_: vec![0; classes],
            counts: vec![0; classes * classes],
        }
    }

    /// Adds one image (`IGNORE_ID` truth pixels are skipped).
    pub fn add(&mut self, predicted: &[u8], truth: &[u8]) {
        for (&p, &t) in predicted.iter().zip(truth) {
            if t == IGNORE_ID {
                continue;
            }
            let (p, t) = (usize::from(p), usize::from(t));
            let n = self.tp.len();
            if p < n && t < n {
                self.counts[t * n + p] += 1;
            }
            if p == t {
                self.tp[t] += 1;
            } else {
                if let Some(f) = self.fp.get_mut(p) {
                    *f += 1;
                }
                if let Some(f) = self.fn_.get_mut(t) {
                    *f += 1;
                }
            }
        }
    }

    /// IoU of class `c`; `None` if it was neither in the truth nor predicted.
    pub fn iou(&self, c: usize) -> Option<f64> {
        let union = self.tp[c] + self.fp[c] + self.fn_[c];
        (union > 0).then(|| self.tp[c] as f64 / union as f64)
    }

    /// Of the pixels of true class `t`, the share predicted as each class (`None`: no pixel of
    /// class `t` was seen).
    pub fn taken_for(&self, t: usize) -> Option<Vec<f64>> {
        let n = self.tp.len();
        let row = self.counts.get(t * n..(t + 1) * n)?;
        let all: u64 = row.iter().sum();
        (all > 0).then(|| row.iter().map(|&k| k as f64 / all as f64).collect())
    }

    /// Mean IoU over the classes that occur (background included).
    pub fn miou(&self) -> f64 {
        let ious: Vec<f64> = (0..self.tp.len()).filter_map(|c| self.iou(c)).collect();
        if ious.is_empty() {
            0.0
        } else {
            ious.iter().sum::<f64>() / ious.len() as f64
        }
    }

    /// Share of labelled pixels classified right.
    pub fn pixel_accuracy(&self) -> f64 {
        let right: u64 = self.tp.iter().sum();
        let all: u64 = right + self.fn_.iter().sum::<u64>();
        if all == 0 {
            0.0
        } else {
            right as f64 / all as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn informed_argmax_only_lets_present_classes_win() {
        // 3 classes × 2 pixels: class 2 wins both uninformed.
        let logits = [0.0, 1.0, 0.5, 0.0, 2.0, 3.0];
        let mut out = Vec::new();
        argmax(&logits, 3, None, &mut out);
        assert_eq!(out, vec![2, 2]);
        argmax(&logits, 3, Some(&[true, true, false]), &mut out);
        assert_eq!(out, vec![1, 0]);
    }

    #[test]
    fn iou_counts_both_kinds_of_error_and_skips_ignored_pixels() {
        let mut c = Confusion::new(3);
        c.add(&[0, 1, 1, 2, 0], &[0, 1, 0, IGNORE_ID, 1]);
        assert_eq!(c.iou(0), Some(1.0 / 3.0));
        assert_eq!(c.iou(1), Some(1.0 / 3.0));
        assert_eq!(c.iou(2), None);
        assert!((c.miou() - 1.0 / 3.0).abs() < 1e-12);
        assert!((c.pixel_accuracy() - 0.5).abs() < 1e-12);
        // Truth 0 → predicted 0 once, 1 once; truth 1 → 1 once, 0 once.
        assert_eq!(c.taken_for(0), Some(vec![0.5, 0.5, 0.0]));
        assert_eq!(c.taken_for(1), Some(vec![0.5, 0.5, 0.0]));
        assert_eq!(c.taken_for(2), None);
    }
}
