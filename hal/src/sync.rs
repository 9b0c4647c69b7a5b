//! Timestamp matching between the RGB-D stream and the DSLR stills (thesis 3.1.1).
//!
//! The SR300 and the D3400 run at their own rates with no hardware synchronisation. For every
//! still the closest RGB-D frame is found, greedily: all candidate pairs closer than the
//! maximum time difference are taken in order of increasing difference, each frame and each
//! still at most once. Stills left without a partner are discarded and counted.

use crate::clock::TimeNs;

/// One matched still and RGB-D frame, by index into the slices given to [`match_greedy`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MatchedPair {
    pub still: usize,
    pub rgbd: usize,
    /// `rgbd time − still time`, nanoseconds.
    pub dt_ns: TimeNs,
}

/// The outcome of [`match_greedy`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct MatchResult {
    /// Pairs, sorted by still index.
    pub pairs: Vec<MatchedPair>,
    /// Stills with no RGB-D frame within the maximum difference (or whose candidates were all
    /// taken by closer stills).
    pub discarded_stills: Vec<usize>,
}

impl MatchResult {
    /// The largest |dt| of a kept pair, nanoseconds (0 when there is none).
    pub fn max_abs_dt_ns(&self) -> TimeNs {
        self.pairs.iter().map(|p| p.dt_ns.abs()).max().unwrap_or(0)
    }
}

/// Matches stills to RGB-D frames greedily by host timestamp. `rgbd_ns` need not be sorted.
/// Pairs further apart than `max_dt_ns` are never made.
pub fn match_greedy(stills_ns: &[TimeNs], rgbd_ns: &[TimeNs], max_dt_ns: TimeNs) -> MatchResult {
    let mut order: Vec<usize> = (0..rgbd_ns.len()).collect();
    order.sort_by_key(|&i| rgbd_ns[i]);
    let sorted: Vec<TimeNs> = order.iter().map(|&i| rgbd_ns[i]).collect();

    // Every candidate pair within the window: (|dt|, still, rgbd index).
    let mut candidates: Vec<(TimeNs, usize, usize)> = Vec::new();
    for (s, &t) in stills_ns.iter().enumerate() {
        let lo = sorted.partition_point(|&x| x < t.saturating_sub(max_dt_ns));
        let hi = sorted.partition_point(|&x| x <= t.saturating_add(max_dt_ns));
        for k in lo..hi {
            candidates.push(((sorted[k] - t).abs(), s, order[k]));
        }
    }
    // Ties broken by still then frame index, so the result is deterministic.
    candidates.sort_unstable();

    let mut still_used = vec![false; stills_ns.len()];
    let mut rgbd_used = vec![false; rgbd_ns.len()];
    let mut pairs = Vec::new();
    for (_, s, r) in candidates {
        if !still_used[s] && !rgbd_used[r] {
            still_used[s] = true;
            rgbd_used[r] = true;
            pairs.push(MatchedPair {
                still: s,
                rgbd: r,
                dt_ns: rgbd_ns[r] - stills_ns[s],
            });
        }
    }
    pairs.sort_by_key(|p| p.still);
    let discarded_stills = (0..stills_ns.len()).filter(|&s| !still_used[s]).collect();
    MatchResult {
        pairs,
        discarded_stills,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const MS: TimeNs = 1_000_000;

    #[test]
    fn nearest_frame_is_taken() {
        let rgbd = [0, 33 * MS, 66 * MS, 100 * MS];
        let r = match_greedy(&[40 * MS], &rgbd, 20 * MS);
        assert_eq!(
            r.pairs,
            vec![MatchedPair {
                still: 0,
                rgbd: 1,
                dt_ns: -7 * MS
            }]
        );
        assert!(r.discarded_stills.is_empty());
        assert_eq!(r.max_abs_dt_ns(), 7 * MS);
    }

    #[test]
    fn too_far_is_discarded() {
        let r = match_greedy(&[500 * MS], &[0, 33 * MS], 20 * MS);
        assert!(r.pairs.is_empty());
        assert_eq!(r.discarded_stills, vec![0]);
    }

    #[test]
    fn closer_still_wins_a_shared_frame() {
        // Both stills want frame 0; still 1 is closer, still 0 falls back to frame 1... which is
        // too far, so it is discarded.
        let r = match_greedy(&[10 * MS, 2 * MS], &[0, 40 * MS], 15 * MS);
        assert_eq!(r.pairs.len(), 1);
        assert_eq!(r.pairs[0].still, 1);
        assert_eq!(r.discarded_stills, vec![0]);
    }

    #[test]
    fn unsorted_frames_are_fine() {
        let r = match_greedy(&[65 * MS], &[100 * MS, 0, 66 * MS, 33 * MS], 20 * MS);
        assert_eq!(r.pairs[0].rgbd, 2);
    }

    proptest! {
        #[test]
        fn greedy_invariants(stills in proptest::collection::vec(0i64..2_000, 0..20),
                             frames in proptest::collection::vec(0i64..2_000, 0..60),
                             max_dt in 0i64..100) {
            let r = match_greedy(&stills, &frames, max_dt);
            let mut used_s = std::collections::HashSet::new();
            let mut used_r = std::collections::HashSet::new();
            for p in &r.pairs {
                prop_assert!(p.dt_ns.abs() <= max_dt);
                prop_assert_eq!(p.dt_ns, frames[p.rgbd] - stills[p.still]);
                prop_assert!(used_s.insert(p.still));
                prop_assert!(used_r.insert(p.rgbd));
            }
            prop_assert_eq!(r.pairs.len() + r.discarded_stills.len(), stills.len());
            // A discarded still has every frame within the window taken by a pair at least as close.
            for &s in &r.discarded_stills {
                for (i, &f) in frames.iter().enumerate() {
                    let d = (f - stills[s]).abs();
                    if d <= max_dt {
                        let taken = r.pairs.iter().find(|p| p.rgbd == i);
                        prop_assert!(taken.is_some_and(|p| p.dt_ns.abs() <= d));
                    }
                }
            }
        }
    }
}
