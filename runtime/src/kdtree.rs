//! A thin wrapper over kiddo's immutable k-d tree for 3-D points: nearest one and k nearest.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Point3;
use std::num::NonZeroUsize;

/// Nearest-neighbour index over a fixed set of points (indices into the slice it was built from).
pub struct PointIndex {
    tree: Option<ImmutableKdTree<f64, 3>>,
}

impl PointIndex {
    /// Builds the index; an empty slice gives an index that finds nothing.
    pub fn new(points: &[Point3<f64>]) -> Self {
        let coords: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree = if coords.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(&coords).ok()
        };
        PointIndex { tree }
    }

    /// The nearest point: `(index, squared distance)`.
    pub fn nearest(&self, q: &Point3<f64>) -> Option<(usize, f64)> {
        let tree = self.tree.as_ref()?;
        let r = tree
            .query(&[q.x, q.y, q.z])
            .nearest_one::<SquaredEuclidean<f64>>()
            .execute();
        Some((r.item as usize, r.distance))
    }

    /// The `k` nearest points, nearest first: `(index, squared distance)`.
    pub fn nearest_k(&self, q: &Point3<f64>, k: usize) -> Vec<(usize, f64)> {
        let (Some(tree), Some(k)) = (self.tree.as_ref(), NonZeroUsize::new(k)) else {
            return Vec::new();
        };
        tree.query(&[q.x, q.y, q.z])
            .nearest_n::<SquaredEuclidean<f64>>(k)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }

    /// The neighbours of the indexed point `p` (its `k` nearest others, nearest first; `p`
    /// itself, found first at distance 0, left out) and their mean distance to it: the local
    /// point spacing that outlier removal and surfel sizes are judged by. A point with no
    /// neighbour has spacing 0.
    pub fn neighbours_of_member(&self, p: &Point3<f64>, k: usize) -> (Vec<(usize, f64)>, f64) {
        let mut nn = self.nearest_k(p, k + 1);
        if !nn.is_empty() {
            nn.remove(0);
        }
        let spacing = if nn.is_empty() {
            0.0
        } else {
            nn.iter().map(|(_, d2)| d2.sqrt()).sum::<f64>() / nn.len() as f64
        };
        (nn, spacing)
    }
}
