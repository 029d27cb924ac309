//! Resampling a per-vertex map from one subject's sphere onto another's
//! vertices: k-nearest-neighbour inverse-distance interpolation over a k-d tree
//! (kiddo), the Spherical Demons "Kdtree interpolation" the paper cites.

use crate::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::num::NonZero;

use super::CompareError;

/// A k-d tree over the sphere points of the subject whose values are resampled.
pub struct Resampler {
    tree: ImmutableKdTree<f64, 3>,
    n: usize,
}

impl Resampler {
    /// Indexes `sphere` (unit vectors of the source subject).
    pub fn new(sphere: &[Vec3]) -> Result<Self, CompareError> {
        let points: Vec<[f64; 3]> = sphere.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree = ImmutableKdTree::new_from_slice(&points).map_err(|e| CompareError::Data {
            what: "k-d tree".into(),
            reason: format!("{e:?}"),
        })?;
        Ok(Resampler {
            tree,
            n: sphere.len(),
        })
    }

    /// Values of `values` (one per source vertex) at each of `targets`: the
    /// `k` nearest source points weighted by 1 / chordal distance (a target
    /// that coincides with a source point takes its value).
    pub fn resample(
        &self,
        values: &[f64],
        targets: &[Vec3],
        k: usize,
    ) -> Result<Vec<f64>, CompareError> {
        if values.len() != self.n {
            return Err(CompareError::Data {
                what: "resampling".into(),
                reason: format!("{} values for {} sphere points", values.len(), self.n),
            });
        }
        let k = NonZero::new(k.clamp(1, self.n.max(1))).ok_or_else(|| CompareError::Data {
            what: "resampling".into(),
            reason: "empty source sphere".into(),
        })?;
        Ok(targets
            .iter()
            .map(|t| {
                let hits = self
                    .tree
                    .query(&[t.x, t.y, t.z])
                    .nearest_n::<SquaredEuclidean<f64>>(k)
                    .execute();
                let (mut num, mut den) = (0.0, 0.0);
                for h in &hits {
                    let d = h.distance.sqrt();
                    if d < 1e-12 {
                        return values[h.item as usize];
                    }
                    num += values[h.item as usize] / d;
                    den += 1.0 / d;
                }
                num / den
            })
            .collect())
    }
}
