//! Thresholds: Otsu's method on a colour-difference histogram, and the automatic choice that
//! checks it against the pixels whose depth already says object or background.

use super::settings::{ThresholdChoice, ThresholdSource};

/// A 256-bin histogram of colour differences (0–255).
pub type Histogram = [u64; 256];

/// Otsu's threshold of a histogram: the `t` maximising the between-class variance of
/// `{v ≤ t}` and `{v > t}`, returned as `t + 0.5` (so "value > threshold" splits there).
/// `None` when the histogram has fewer than two occupied bins.
pub fn otsu_threshold(hist: &Histogram) -> Option<f32> {
    let total: u64 = hist.iter().sum();
    if hist.iter().filter(|&&c| c > 0).count() < 2 {
        return None;
    }
    let total_f = total as f64;
    let sum_all: f64 = hist
        .iter()
        .enumerate()
        .map(|(i, &c)| i as f64 * c as f64)
        .sum();
    let (mut w0, mut sum0) = (0.0f64, 0.0f64);
    let mut best = (f64::MIN, 0usize);
    for (t, &c) in hist.iter().enumerate().take(255) {
        w0 += c as f64;
        sum0 += t as f64 * c as f64;
        let w1 = total_f - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let m0 = sum0 / w0;
        let m1 = (sum_all - sum0) / w1;
        let between = w0 * w1 * (m0 - m1) * (m0 - m1);
        if between > best.0 {
            best = (between, t);
        }
    }
    Some(best.1 as f32 + 0.5)
}

/// Share of a histogram's count strictly above `threshold`.
pub fn share_above(hist: &Histogram, threshold: f32) -> f64 {
    let total: u64 = hist.iter().sum();
    if total == 0 {
        return 0.0;
    }
    let above: u64 = hist
        .iter()
        .enumerate()
        .filter(|(i, _)| *i as f32 > threshold)
        .map(|(_, c)| c)
        .sum();
    above as f64 / total as f64
}

/// Pixels each depth class needs before the check is trusted.
pub const MIN_CHECKED_PIXELS: u64 = 500;

/// The check accepts Otsu's threshold when it misclassifies at most this many times the
/// pixels the best separating threshold does.
pub const COST_RATIO: f64 = 1.25;

/// The automatic threshold: Otsu on `all`, checked against the colour differences of the
/// depth-certain background (`background`) and object (`object`) pixels. The best separating
/// threshold misclassifies the fewest of those pixels (false positives + misses, as counts)
/// among those calling at most `max_false_positive_rate` of the background object. Otsu's
/// threshold is kept when it is within that limit and misclassifies at most [`COST_RATIO`]
/// times as many; otherwise the best separating threshold is taken. Too
/// few depth-certain pixels: Otsu unchecked.
pub fn automatic_threshold(
    all: &Histogram,
    background: &Histogram,
    object: &Histogram,
    max_false_positive_rate: f64,
) -> ThresholdChoice {
    let otsu = otsu_threshold(all);
    let n_bg: u64 = background.iter().sum();
    let n_obj: u64 = object.iter().sum();
    let checked = n_bg >= MIN_CHECKED_PIXELS && n_obj >= MIN_CHECKED_PIXELS;
    let mut best: Option<(f64, f32)> = None;
    if checked {
        for t in 0..255 {
            let t = t as f32 + 0.5;
            let fpr = share_above(background, t);
            if fpr > max_false_positive_rate {
                continue;
            }
            // Misclassified pixels, as counts: what the masks' overlap pays for.
            let cost = fpr * n_bg as f64 + (1.0 - share_above(object, t)) * n_obj as f64;
            if best.is_none_or(|(c, _)| cost < c) {
                best = Some((cost, t));
            }
        }
    }
    let depth_best = best.map(|(_, t)| t);
    let (value, source) = match (otsu, depth_best) {
        (Some(o), Some(d)) => {
            let cost = |t: f32| {
                share_above(background, t) * n_bg as f64
                    + (1.0 - share_above(object, t)) * n_obj as f64
            };
            let ok = share_above(background, o) <= max_false_positive_rate
                && cost(o) <= COST_RATIO * cost(d) + 1.0;
            if ok {
                (o, ThresholdSource::Otsu)
            } else {
                (d, ThresholdSource::DepthChecked)
            }
        }
        (Some(o), None) => (o, ThresholdSource::Otsu),
        (None, Some(d)) => (d, ThresholdSource::DepthChecked),
        // Nothing to go on (an empty capture): a conservative fixed value, recorded as Otsu's
        // absence.
        (None, None) => (DEFAULT_THRESHOLD, ThresholdSource::Otsu),
    };
    ThresholdChoice {
        value,
        source,
        otsu,
        depth_best,
        false_positive_rate: (n_bg > 0).then(|| share_above(background, value)),
        object_recall: (n_obj > 0).then(|| share_above(object, value)),
        checked_pixels: [n_bg, n_obj],
    }
}

/// Threshold used when a capture offers nothing to estimate one from.
pub const DEFAULT_THRESHOLD: f32 = 20.5;

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // histogram bins by index read clearest
mod tests {
    use super::*;

    #[test]
    fn otsu_splits_a_bimodal_histogram_between_its_modes() {
        let mut h = [0u64; 256];
        // Two Gaussian-ish modes at 20 and 120, the first five times heavier.
        for i in 0..256usize {
            let a = (-((i as f64 - 20.0) / 6.0).powi(2) / 2.0).exp() * 5000.0;
            let b = (-((i as f64 - 120.0) / 10.0).powi(2) / 2.0).exp() * 1000.0;
            h[i] = (a + b).round() as u64;
        }
        let t = otsu_threshold(&h).unwrap();
        assert!(t > 40.0 && t < 90.0, "{t}");
        // Two single bins: the threshold lies between them.
        let mut h = [0u64; 256];
        h[10] = 50;
        h[200] = 7;
        let t = otsu_threshold(&h).unwrap();
        assert!((10.0..200.0).contains(&t), "{t}");
        assert_eq!(otsu_threshold(&[0; 256]), None);
        let mut one = [0u64; 256];
        one[3] = 9;
        assert_eq!(otsu_threshold(&one), None);
    }

    #[test]
    fn the_depth_check_overrules_a_bad_otsu() {
        // All pixels: a heavy noise mode at 0–30 with a long tail and a weak object mode at 60:
        // Otsu lands in the tail; depth says background stays below 12 and the object above.
        let mut all = [0u64; 256];
        let mut bg = [0u64; 256];
        let mut obj = [0u64; 256];
        for i in 0..12 {
            all[i] = 10_000;
            bg[i] = 5_000;
        }
        for i in 12..40 {
            all[i] = 3_000; // colour noise where depth has no say
        }
        for i in 45..80 {
            all[i] = 200;
            obj[i] = 100;
        }
        let c = automatic_threshold(&all, &bg, &obj, 0.01);
        assert!(c.value > 11.0 && c.value < 46.0, "{c:?}");
        assert_eq!(c.false_positive_rate, Some(0.0));
        // Otsu far too high: a bright half of the object pulls it above the dim half, which
        // depth says is object too.
        let mut all = [0u64; 256];
        let mut bg = [0u64; 256];
        let mut obj = [0u64; 256];
        for i in 0..10 {
            bg[i] = 20_000;
        }
        for i in 20..40 {
            obj[i] = 500;
        }
        for i in 200..220 {
            obj[i] = 500;
        }
        for i in 0..256 {
            all[i] = bg[i] + obj[i];
        }
        let otsu = otsu_threshold(&all).unwrap();
        assert!(otsu > 30.0, "{otsu}");
        let c = automatic_threshold(&all, &bg, &obj, 0.01);
        assert_eq!(c.source, ThresholdSource::DepthChecked, "{c:?}");
        assert!(c.value > 9.0 && c.value < 20.0, "{c:?}");
        assert_eq!(c.otsu, Some(otsu));
        assert_eq!(c.object_recall, Some(1.0));
        assert_eq!(c.checked_pixels, [200_000, 20_000]);
        // Too few checked pixels: Otsu as is.
        let c = automatic_threshold(&all, &[0; 256], &obj, 0.01);
        assert_eq!(c.source, ThresholdSource::Otsu);
        assert_eq!(Some(c.value), otsu_threshold(&all));
    }
}
