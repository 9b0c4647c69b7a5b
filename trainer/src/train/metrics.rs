//! Segmentation metrics: per-pixel argmax over the logits — uninformed (all classes) or
//! informed (only the classes known to be present, thesis 7.2) — and intersection over union
//! per class accumulated over a whole split.

use crate::mask::morph::dilate_square;
use image::GrayImage;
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

    /// IoU of class `c`; `None` if it was not in the truth. A class only predicted has no
    /// IoU of its own: its false positives are counted where they fall, as false negatives of
    /// the true classes they cover (a net that knows six objects, scored on scenes of four,
    /// is not charged twice for calling a pixel of one of them a fifth).
    pub fn iou(&self, c: usize) -> Option<f64> {
        let truth = self.tp[c] + self.fn_[c];
        (truth > 0).then(|| self.tp[c] as f64 / (truth + self.fp[c]) as f64)
    }

    /// Of the pixels of true class `t`, the share predicted as each class (`None`: no pixel of
    /// class `t` was seen).
    pub fn taken_for(&self, t: usize) -> Option<Vec<f64>> {
        let n = self.tp.len();
        let row = self.counts.get(t * n..(t + 1) * n)?;
        let all: u64 = row.iter().sum();
        (all > 0).then(|| row.iter().map(|&k| k as f64 / all as f64).collect())
    }

    /// Mean IoU over the classes in the truth (background included).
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

/// Where each class's IoU is lost: its false positives and false negatives split by whether
/// they lie within [`BOUNDARY_BAND_PX`] pixels (chessboard distance) of the other mask — for
/// a false positive, of the class's true pixels (a mask reaching past the object's edge); for
/// a false negative, of the class's predicted pixels (an edge falling short) — or farther
/// (specks and whole parts or objects missed). Over a class's union of truth and prediction,
/// `IoU + fp_near + fp_far + fn_near + fn_far = 1`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct IouLosses {
    /// Per class: true positives, false positives near / far, false negatives near / far.
    counts: Vec<[u64; 5]>,
    band: usize,
}

/// The band around a mask, in frame pixels, inside which an error counts as the mask's edge
/// ([`IouLosses`]): one output pixel of the segmentation net at 640 × 480 (its logits are
/// 1/4 of a 320 × 240 input).
pub const BOUNDARY_BAND_PX: usize = 8;

/// A class's IoU and where the rest of its union went ([`IouLosses`]), as shares of the union.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IouLoss {
    pub iou: f64,
    /// Predicted pixels of the class within the band of its true pixels.
    pub fp_near: f64,
    /// Predicted pixels of the class farther from every true pixel of it.
    pub fp_far: f64,
    /// True pixels of the class within the band of its predicted pixels.
    pub fn_near: f64,
    /// True pixels of the class farther from every predicted pixel of it.
    pub fn_far: f64,
}

impl IouLosses {
    pub fn new(classes: usize, band: usize) -> Self {
        Self {
            counts: vec![[0; 5]; classes],
            band,
        }
    }

    /// Adds one `width`-wide image (`IGNORE_ID` truth pixels are skipped).
    pub fn add(&mut self, predicted: &[u8], truth: &[u8], width: usize) {
        if width == 0 || predicted.len() != truth.len() {
            return;
        }
        for c in 0..self.counts.len() {
            let c8 = c as u8;
            if !truth.contains(&c8) && !predicted.contains(&c8) {
                continue;
            }
            let near = near_class(truth, c8, width, self.band);
            let mut k = self.counts[c];
            for ((&p, &t), &near_truth) in predicted.iter().zip(truth).zip(near.as_raw()) {
                if t == IGNORE_ID {
                    continue;
                }
                match (p == c8, t == c8) {
                    (true, true) => k[0] += 1,
                    (true, false) => k[if near_truth != 0 { 1 } else { 2 }] += 1,
                    _ => {}
                }
            }
            let near = near_class(predicted, c8, width, self.band);
            for ((&p, &t), &near_pred) in predicted.iter().zip(truth).zip(near.as_raw()) {
                if t == c8 && p != c8 {
                    k[if near_pred != 0 { 3 } else { 4 }] += 1;
                }
            }
            self.counts[c] = k;
        }
    }

    /// Class `c`'s shares (`None`: the class was in no truth, as for [`Confusion::iou`]).
    pub fn loss(&self, c: usize) -> Option<IouLoss> {
        let k = self.counts.get(c)?;
        let union: u64 = k.iter().sum();
        let share = |i: usize| k[i] as f64 / union as f64;
        (k[0] + k[3] + k[4] > 0).then(|| IouLoss {
            iou: share(0),
            fp_near: share(1),
            fp_far: share(2),
            fn_near: share(3),
            fn_far: share(4),
        })
    }
}

/// Whether each pixel of `labels` (`width` wide) lies within `band` pixels (chessboard
/// distance) of a pixel of `class`: the mask's square dilation ([`dilate_square`]).
fn near_class(labels: &[u8], class: u8, width: usize, band: usize) -> GrayImage {
    let height = labels.len() / width;
    let mask: Vec<u8> = labels.iter().map(|&l| u8::from(l == class)).collect();
    GrayImage::from_raw(width as u32, height as u32, mask)
        .map(|m| dilate_square(&m, band as u32))
        .unwrap_or_else(|| GrayImage::new(0, 0))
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
        // Class 2 predicted where class 1 lies: class 1's false negative, no IoU of class 2.
        c.add(&[2], &[1]);
        assert_eq!(c.iou(1), Some(1.0 / 4.0));
        assert_eq!(c.iou(2), None);
        assert!((c.miou() - (1.0 / 3.0 + 1.0 / 4.0) / 2.0).abs() < 1e-12);
    }

    #[test]
    fn iou_losses_split_edges_from_specks() {
        // 40 × 20: truth a 10 × 10 square at (10, 5); the prediction the same square shifted
        // right by 2 (2 columns past the edge, 2 short) and a 2 × 2 speck at (36, 16).
        let (w, h) = (40, 20);
        let mut truth = vec![0u8; w * h];
        let mut pred = vec![0u8; w * h];
        for y in 5..15 {
            for x in 10..20 {
                truth[y * w + x] = 1;
                pred[y * w + x + 2] = 1;
            }
        }
        for y in 16..18 {
            for x in 36..38 {
                pred[y * w + x] = 1;
            }
        }
        let mut losses = IouLosses::new(2, 3);
        losses.add(&pred, &truth, w);
        let l = losses.loss(1).unwrap();
        let union = 80.0 + 20.0 + 4.0 + 20.0;
        assert!((l.iou - 80.0 / union).abs() < 1e-12);
        assert!((l.fp_near - 20.0 / union).abs() < 1e-12);
        assert!((l.fp_far - 4.0 / union).abs() < 1e-12);
        assert!((l.fn_near - 20.0 / union).abs() < 1e-12);
        assert_eq!(l.fn_far, 0.0);
        let mut c = Confusion::new(2);
        c.add(&pred, &truth);
        assert!((c.iou(1).unwrap() - l.iou).abs() < 1e-12);
        let sum = l.iou + l.fp_near + l.fp_far + l.fn_near + l.fn_far;
        assert!((sum - 1.0).abs() < 1e-12);
        // A class nowhere has no figures; a missed object is all far.
        assert_eq!(losses.loss(2), None);
        let mut missed = IouLosses::new(2, 3);
        missed.add(&vec![0u8; w * h], &truth, w);
        assert_eq!(missed.loss(1).unwrap().fn_far, 1.0);
    }
}
