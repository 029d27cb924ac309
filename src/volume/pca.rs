//! Principal axis of a mask and its poles (METHOD.md §3 step 2).

use super::{Mask, VolumeError};
use crate::Vec3;
use nalgebra::{Matrix3, SymmetricEigen};

/// The principal axis of a mask's voxels and where it meets the surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Poles {
    /// First pole (world mm), on the negative side of the axis.
    pub p1: Vec3,
    /// Second pole (world mm), on the positive side of the axis.
    pub p2: Vec3,
    /// l = |p1 - p2| (mm); the outer sphere radius is 0.8 l.
    pub length: f64,
    /// Coordinate-wise median of the mask region (world mm): the sphere centre.
    pub centre_median: Vec3,
    /// Mean of the mask voxel centres (world mm), where the axis passes.
    pub centroid: Vec3,
    /// Unit principal axis (largest-variance eigenvector of the voxel covariance).
    pub axis: Vec3,
}

/// Coordinate-wise median of the mask region (world mm): the sphere centre of
/// the geodesic feature (see `region_median`). Errors on an empty mask.
pub fn median_centre(mask: &Mask) -> Result<Vec3, VolumeError> {
    let g = &mask.grid;
    let pts: Vec<Vec3> = mask
        .data
        .indexed_iter()
        .filter(|(_, &v)| v != 0)
        .map(|((i, j, k), _)| g.to_world(Vec3::new(i as f64, j as f64, k as f64)))
        .collect();
    if pts.is_empty() {
        return Err(VolumeError::EmptyMask("mask".into()));
    }
    Ok(region_median(&pts, voxel_widths(mask)))
}

/// Extent of one voxel along each world axis (mm): the spacing on an
/// axis-aligned grid.
fn voxel_widths(mask: &Mask) -> [f64; 3] {
    let a = &mask.grid.affine;
    [0, 1, 2].map(|r| (0..3).map(|c| a[(r, c)].abs()).sum())
}

/// Coordinate-wise median of the region covered by the voxels centred at
/// `pts`, each voxel spread uniformly over its width `w[a]` along world axis
/// a: the x where the region's marginal distribution reaches half. On an
/// axis-aligned grid it is the median of the slice counts interpolated
/// inside the median slice. Why not the median of the voxel centres: on a
/// symmetric organ that one sits on a tie and jumps a whole voxel when a few
/// boundary voxels flip (segmentation noise), moving the sphere and the
/// feature with it (c(t) of a rest frame 0.997 <-> 0.947); this one moves by
/// the flipped fraction of a slice.
fn region_median(pts: &[Vec3], w: [f64; 3]) -> Vec3 {
    let mut median = Vec3::zeros();
    let mut c: Vec<f64> = Vec::with_capacity(pts.len());
    let half = 0.5 * pts.len() as f64;
    for a in 0..3 {
        c.clear();
        c.extend(pts.iter().map(|p| p[a]));
        let m = c.len() / 2;
        let (_, &mut mid, _) = c.select_nth_unstable_by(m, |x, y| x.total_cmp(y));
        let wa = w[a];
        if !(wa > 0.0) {
            median[a] = mid;
            continue;
        }
        // The region's median lies within w/2 of the centres' (mid): voxels
        // below mid - w count whole there, those from mid + w not at all.
        let below = c.iter().filter(|&&v| v < mid - wa).count() as f64;
        let window: Vec<f64> = c
            .iter()
            .copied()
            .filter(|&v| v >= mid - wa && v < mid + wa)
            .collect();
        let mass = |x: f64| {
            below
                + window
                    .iter()
                    .map(|&v| ((x - v) / wa + 0.5).clamp(0.0, 1.0))
                    .sum::<f64>()
        };
        // Bisection on the monotone mass (60 halvings of one voxel: exact).
        let (mut lo, mut hi) = (mid - 0.5 * wa, mid + 0.5 * wa);
        for _ in 0..60 {
            let x = 0.5 * (lo + hi);
            if mass(x) < half {
                lo = x;
            } else {
                hi = x;
            }
        }
        median[a] = 0.5 * (lo + hi);
    }
    median
}

/// PCA of the mask voxel centres in world coordinates; the principal axis
/// through the centroid is walked in steps of a tenth of the smallest spacing,
/// and each pole is the farthest point on it (either side) still inside the
/// mask, moved half a step out (the surface lies between inside and outside).
/// Errors on an empty mask.
pub fn pca_poles(mask: &Mask) -> Result<Poles, VolumeError> {
    let g = &mask.grid;
    let mut pts: Vec<Vec3> = Vec::new();
    for ((i, j, k), &v) in mask.data.indexed_iter() {
        if v != 0 {
            pts.push(g.to_world(Vec3::new(i as f64, j as f64, k as f64)));
        }
    }
    if pts.is_empty() {
        return Err(VolumeError::EmptyMask("mask".into()));
    }
    let n = pts.len() as f64;
    let centroid = pts.iter().sum::<Vec3>() / n;
    let mut cov = Matrix3::zeros();
    for p in &pts {
        let d = p - centroid;
        cov += d * d.transpose();
    }
    cov /= n;
    let eig = SymmetricEigen::new(cov);
    let imax = eig.eigenvalues.imax();
    let mut axis: Vec3 = eig.eigenvectors.column(imax).into_owned();
    // A deterministic sign: largest component positive.
    if axis[axis.iamax()] < 0.0 {
        axis = -axis;
    }
    let median = region_median(&pts, voxel_widths(mask));
    let sp = g.spacing();
    let diag: f64 = (0..3)
        .map(|a| (g.dims[a] as f64 * sp[a]).powi(2))
        .sum::<f64>()
        .sqrt();
    // A tenth of a voxel, but at most 1e5 steps over the image diagonal
    // (extreme spacing ratios must not make this walk endless).
    let step = (0.1 * sp[0].min(sp[1]).min(sp[2])).max(diag * 1e-5);
    let inv = g
        .affine
        .try_inverse()
        .ok_or_else(|| VolumeError::EmptyMask("mask with a singular affine".into()))?;
    let inside = |p: Vec3| {
        let q = inv * nalgebra::Vector4::new(p.x, p.y, p.z, 1.0);
        let idx = [q.x.round(), q.y.round(), q.z.round()];
        if (0..3).any(|a| idx[a] < 0.0 || idx[a] >= g.dims[a] as f64) {
            return false;
        }
        mask.data[[idx[0] as usize, idx[1] as usize, idx[2] as usize]] != 0
    };
    let extreme = |dir: f64| {
        let steps = (diag / step).ceil() as usize;
        let mut last = 0.0;
        for s in 1..=steps {
            let t = s as f64 * step;
            if inside(centroid + axis * (dir * t)) {
                last = t;
            }
        }
        centroid + axis * (dir * (last + 0.5 * step))
    };
    let p1 = extreme(-1.0);
    let p2 = extreme(1.0);
    Ok(Poles {
        p1,
        p2,
        length: (p1 - p2).norm(),
        centre_median: median,
        centroid,
        axis,
    })
}
