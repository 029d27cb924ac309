//! How far one mask's boundary is from another's, robust to segmentation
//! noise: the loop-closure test of the streaming pipeline (is this frame back
//! at the rest shape?).

use super::Mask;

/// Mean boundary displacement between two masks on one grid, mm: the volume
/// between their boundaries over the surface area `area_mm2`, where the
/// difference A - B (+1, 0, -1 per voxel) is first averaged over a box of
/// (2 `radius` + 1)^3 voxels. A coherent boundary shift (one sign over a
/// region) keeps its volume through the averaging, while independent voxel
/// flips of either sign (segmentation noise) mostly cancel. `None` when the
/// grids differ or the area is not positive; `radius` 0 is the plain
/// symmetric difference.
pub fn boundary_displacement_mm(a: &Mask, b: &Mask, area_mm2: f64, radius: usize) -> Option<f64> {
    if a.grid != b.grid || !(area_mm2 > 0.0) {
        return None;
    }
    let dims = a.grid.dims;
    // The box around every voxel that differs, grown by the averaging reach.
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    for (((i, j, k), &x), &y) in a.data.indexed_iter().zip(b.data.iter()) {
        if (x != 0) != (y != 0) {
            for (c, v) in [i, j, k].into_iter().enumerate() {
                lo[c] = lo[c].min(v);
                hi[c] = hi[c].max(v);
            }
        }
    }
    if lo[0] == usize::MAX {
        return Some(0.0);
    }
    let lo = lo.map(|v| v.saturating_sub(radius));
    let hi: [usize; 3] = std::array::from_fn(|c| (hi[c] + radius).min(dims[c] - 1));
    let n: [usize; 3] = std::array::from_fn(|c| hi[c] - lo[c] + 1);
    let mut d = ndarray::Array3::<f32>::zeros((n[0], n[1], n[2]));
    for ((i, j, k), v) in d.indexed_iter_mut() {
        let p = [lo[0] + i, lo[1] + j, lo[2] + k];
        *v = f32::from(a.data[p] != 0) - f32::from(b.data[p] != 0);
    }
    if radius > 0 {
        let mut buf = Vec::new();
        for axis in 0..3 {
            for lane in d.lanes_mut(ndarray::Axis(axis)) {
                box_average(lane, &mut buf, radius);
            }
        }
    }
    let volume: f64 = d.iter().map(|v| f64::from(v.abs())).sum::<f64>() * a.grid.voxel_volume_mm3();
    Some(volume / area_mm2)
}

/// Mean voxel index of the set voxels of `m`; `None` when it is empty.
pub fn voxel_centroid(m: &Mask) -> Option<[f64; 3]> {
    let (mut sum, mut n) = ([0.0f64; 3], 0usize);
    for ((i, j, k), &v) in m.data.indexed_iter() {
        if v != 0 {
            sum[0] += i as f64;
            sum[1] += j as f64;
            sum[2] += k as f64;
            n += 1;
        }
    }
    (n > 0).then(|| sum.map(|x| x / n as f64))
}

/// Whole-voxel shift s (per grid axis) that best moves a mask of voxel
/// centroid `b` onto one of centroid `a` (see [`voxel_centroid`]): their
/// difference, rounded.
pub fn drift_voxels(a: [f64; 3], b: [f64; 3]) -> [i64; 3] {
    std::array::from_fn(|c| (a[c] - b[c]).round() as i64)
}

/// `mask` moved by `s` voxels along the grid axes (voxel i takes the value of
/// i - s; 0 where that lies outside the grid).
pub fn shifted(mask: &Mask, s: [i64; 3]) -> Mask {
    let d = mask.grid.dims;
    let mut out = Mask::filled(mask.grid.clone(), 0);
    for ((i, j, k), v) in out.data.indexed_iter_mut() {
        let q = [i as i64 - s[0], j as i64 - s[1], k as i64 - s[2]];
        if (0..3).all(|a| q[a] >= 0 && (q[a] as usize) < d[a]) {
            *v = mask.data[[q[0] as usize, q[1] as usize, q[2] as usize]];
        }
    }
    out
}

/// `mask` sampled on `grid` by nearest voxel in world coordinates (0 outside
/// it): exact when `grid` holds the same voxel centres in another storage
/// order (permuted or flipped axes). `None` when an affine is singular.
pub fn resample_nearest(mask: &Mask, grid: &super::Grid) -> Option<Mask> {
    // World -> source index, composed once: source_inv * grid affine.
    let to_src = mask.grid.affine.try_inverse()? * grid.affine;
    let d = mask.grid.dims;
    let mut out = Mask::filled(grid.clone(), 0);
    for ((i, j, k), v) in out.data.indexed_iter_mut() {
        let h = to_src * nalgebra::Vector4::new(i as f64, j as f64, k as f64, 1.0);
        let idx = [h.x.round(), h.y.round(), h.z.round()];
        if (0..3).all(|a| idx[a] >= 0.0 && idx[a] < d[a] as f64) {
            *v = mask.data[[idx[0] as usize, idx[1] as usize, idx[2] as usize]];
        }
    }
    Some(out)
}

/// Whether every set voxel of `mask` lies on `grid` (its centre within half a
/// voxel of the grid's index box): a grid that cuts the organ (a frame
/// cropped by the field of view) holds only part of it. `false` when an
/// affine is singular.
pub fn holds(grid: &super::Grid, mask: &Mask) -> bool {
    let Some(to_grid) = grid.affine.try_inverse().map(|inv| inv * mask.grid.affine) else {
        return false;
    };
    let d = grid.dims;
    mask.data.indexed_iter().all(|((i, j, k), &v)| {
        v == 0 || {
            let h = to_grid * nalgebra::Vector4::new(i as f64, j as f64, k as f64, 1.0);
            (0..3).all(|a| h[a] > -0.5 && h[a] < d[a] as f64 - 0.5)
        }
    })
}

/// Moving average over 2 r + 1 samples (zero beyond the ends), in place.
fn box_average(mut lane: ndarray::ArrayViewMut1<f32>, buf: &mut Vec<f32>, r: usize) {
    buf.clear();
    buf.extend(lane.iter().copied());
    let w = 1.0 / (2 * r + 1) as f32;
    let n = buf.len();
    // Running sum of buf[i - r ..= i + r].
    let mut sum: f32 = buf[..r.min(n)].iter().sum();
    for (i, out) in lane.iter_mut().enumerate() {
        if i + r < n {
            sum += buf[i + r];
        }
        if i > r {
            sum -= buf[i - r - 1];
        }
        *out = sum * w;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simulate::shapes::{grid_around, rasterize, Shape};
    use crate::Vec3;

    fn ball(grid: &crate::volume::Grid, r: f64) -> Mask {
        rasterize(grid, |p| p.norm() <= r)
    }

    /// A mask moved by whole voxels is found moved by them, and moving it
    /// back restores it (the loop closure's drift compensation).
    #[test]
    fn a_whole_voxel_drift_is_found_and_undone() {
        let grid = grid_around(&Shape::Ball { radius: 12.0 }, Vec3::zeros(), [1.0; 3], 6.0);
        let a = ball(&grid, 12.0);
        let s = [2, 0, -3];
        let b = shifted(&a, s);
        assert_eq!(b.count(), a.count(), "the ball stays inside the grid");
        let centroid = |m: &Mask| voxel_centroid(m).expect("not empty");
        assert_eq!(drift_voxels(centroid(&b), centroid(&a)), s);
        assert_eq!(shifted(&b, s.map(|x| -x)).data, a.data);
        assert_eq!(voxel_centroid(&Mask::filled(grid.clone(), 0)), None);
    }

    /// A grid cropped through the organ does not hold it; the same voxels
    /// stored with the axes flipped, or a larger grid, do.
    #[test]
    fn a_grid_that_cuts_the_organ_does_not_hold_it() {
        let grid = grid_around(&Shape::Ball { radius: 12.0 }, Vec3::zeros(), [1.0; 3], 3.0);
        let a = ball(&grid, 12.0);
        assert!(holds(&grid, &a));
        let mut cut = grid.clone();
        cut.dims[0] -= 10;
        assert!(!holds(&cut, &a), "10 of {} slices cut off", grid.dims[0]);
        let mut flipped = grid.clone();
        let far = grid.to_world(Vec3::new(grid.dims[0] as f64 - 1.0, 0.0, 0.0));
        flipped.affine[(0, 0)] = -flipped.affine[(0, 0)];
        flipped.affine[(0, 3)] = far.x;
        assert!(holds(&flipped, &a));
        let big = grid_around(&Shape::Ball { radius: 20.0 }, Vec3::zeros(), [1.5; 3], 3.0);
        assert!(holds(&big, &a));
    }

    #[test]
    fn concentric_balls_are_their_radius_gap_apart() {
        let grid = grid_around(&Shape::Ball { radius: 22.0 }, Vec3::zeros(), [1.0; 3], 3.0);
        let (a, b) = (ball(&grid, 20.0), ball(&grid, 21.0));
        let area = 4.0 * std::f64::consts::PI * 20.0f64.powi(2);
        // Shell volume / inner area = 1 mm (1 + 1/r + 1/(3 r^2)) = 1.05 mm; the
        // voxelised shell holds its volume to a few per cent at r = 20 voxels,
        // and averaging a difference of one sign keeps its volume.
        for radius in [0, 2] {
            let d = boundary_displacement_mm(&a, &b, area, radius).unwrap();
            assert!((d - 1.05).abs() < 0.05, "radius {radius}: {d}");
        }
        assert_eq!(boundary_displacement_mm(&a, &a, area, 2), Some(0.0));
        // Another grid: not comparable.
        let other_grid = grid_around(&Shape::Ball { radius: 22.0 }, Vec3::zeros(), [2.0; 3], 3.0);
        assert_eq!(
            boundary_displacement_mm(&a, &ball(&other_grid, 20.0), area, 2),
            None
        );
    }

    /// The same voxels stored with k flipped and i, j swapped: resampled onto
    /// the first grid they are the first mask exactly.
    #[test]
    fn nearest_resampling_undoes_a_storage_permutation() {
        let grid = grid_around(
            &Shape::Ball { radius: 22.0 },
            Vec3::new(3.3, -1.2, 0.4),
            [1.0, 1.2, 2.0],
            3.0,
        );
        let a = rasterize(&grid, |p| (p - Vec3::new(6.0, 0.0, 0.0)).norm() <= 18.0);
        // New index (j, i, nk - 1 - k) holds old voxel (i, j, k).
        let b = a.restored([1, 0, 2], [false, false, true]).unwrap();
        assert_eq!(b.grid.dims, [grid.dims[1], grid.dims[0], grid.dims[2]]);
        let back = resample_nearest(&b, &grid).unwrap();
        assert_eq!(back.data, a.data);
        // Not a permutation of the axes.
        assert!(a.restored([0, 0, 2], [false; 3]).is_none());
    }

    #[test]
    fn averaging_cancels_most_of_independent_boundary_flips() {
        let grid = grid_around(&Shape::Ball { radius: 22.0 }, Vec3::zeros(), [1.0; 3], 3.0);
        let a = ball(&grid, 20.0);
        // Flip every 10th voxel within half a voxel of the sphere, both sides.
        let mut b = a.clone();
        let mut n = 0usize;
        for ((i, j, k), v) in b.data.indexed_iter_mut() {
            let r = grid
                .to_world(Vec3::new(i as f64, j as f64, k as f64))
                .norm();
            if (r - 20.0).abs() < 0.87 {
                n += 1;
                if n % 10 == 0 {
                    *v = 1 - *v;
                }
            }
        }
        let area = 4.0 * std::f64::consts::PI * 20.0f64.powi(2);
        let raw = boundary_displacement_mm(&a, &b, area, 0).unwrap();
        let averaged = boundary_displacement_mm(&a, &b, area, 2).unwrap();
        // Raw: ~1/10 of a ~1.7-voxel shell = ~0.17 mm; inside and outside
        // flips cancel within each 5^3 box, so well under half remains.
        assert!(raw > 0.1, "{raw}");
        assert!(averaged < 0.5 * raw, "{averaged} vs {raw}");
    }
}
