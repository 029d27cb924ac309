//! Marching cubes with a topologically consistent, crack-free case table.
//!
//! Instead of a hand-typed 256-case table, the table is *generated*: for each
//! corner configuration and each choice on the ambiguous faces, the iso-curve
//! segments on the six cube faces are chained into closed loops, and each loop
//! is capped by a disc (no interior tunnels). Ambiguous faces are resolved by
//! the asymptotic decider on the face's own four values (ties separate the
//! inside corners, i.e. the inside is 6-connected as after mask cleanup), so
//! the two cubes sharing a face always agree: the surface is closed, oriented
//! and a 2-manifold (each crossing vertex has one disc of patches around it).
//! This gives the same crack-free guarantee as Lewiner's MC33 on faces; the
//! interior ambiguity is always resolved as "no tunnel".

use super::TriMesh;
use crate::volume::{Grid, Mask};
use crate::Vec3;
use std::sync::OnceLock;

/// Offset of cube corner `c` (bit 0 = i, bit 1 = j, bit 2 = k).
fn corner_offset(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// The 12 cube edges as (corner a, corner b) with b = a + 2^axis.
const EDGES: [(u8, u8); 12] = [
    (0, 1),
    (2, 3),
    (4, 5),
    (6, 7),
    (0, 2),
    (1, 3),
    (4, 6),
    (5, 7),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
];

fn edge_of(a: usize, b: usize) -> usize {
    let (a, b) = (a.min(b) as u8, a.max(b) as u8);
    EDGES
        .iter()
        .position(|&e| e == (a, b))
        .expect("corners are adjacent")
}

/// Corners of face `f` (axis f / 2, side f % 2) in cyclic order. The order
/// depends only on the two in-face bits, so both cubes sharing the face list
/// its physical corners alike (needed for identical ambiguity decisions).
fn face_corners(f: usize) -> [usize; 4] {
    let (axis, side) = (f / 2, f % 2);
    let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
    let base = side << axis;
    [
        base,
        base | (1 << u),
        base | (1 << u) | (1 << v),
        base | (1 << v),
    ]
}

fn unit_point(c: usize) -> Vec3 {
    let o = corner_offset(c);
    Vec3::new(o[0] as f64, o[1] as f64, o[2] as f64)
}

fn edge_midpoint(e: usize) -> Vec3 {
    let (a, b) = EDGES[e];
    0.5 * (unit_point(a as usize) + unit_point(b as usize))
}

/// Loops (lists of edge ids) for `config` (bit c = corner c inside) with
/// `join` bit f = "inside corners joined across ambiguous face f".
/// Each loop is ordered so its triangles are counter-clockwise seen from the
/// outside (index space, right-handed).
fn build_loops(config: usize, join: usize) -> Vec<Vec<u8>> {
    let inside = |c: usize| config >> c & 1 == 1;
    let mut next = [u8::MAX; 12];
    for f in 0..6 {
        let q = face_corners(f);
        let normal = {
            let mut n = Vec3::zeros();
            n[f / 2] = if f % 2 == 1 { 1.0 } else { -1.0 };
            n
        };
        let crossings: Vec<usize> = (0..4)
            .filter(|&i| inside(q[i]) != inside(q[(i + 1) % 4]))
            .collect();
        // Segments as pairs of face-edge positions i (edge q[i]-q[i+1]).
        let mut segments: Vec<(usize, usize)> = Vec::new();
        match crossings.len() {
            2 => segments.push((crossings[0], crossings[1])),
            4 => {
                // Segment (i-1, i) cuts off corner q[i]. Joined: cut off the
                // outside corners; separated: cut off the inside corners.
                let joined = join >> f & 1 == 1;
                for (i, &c) in q.iter().enumerate() {
                    if inside(c) != joined {
                        segments.push(((i + 3) % 4, i));
                    }
                }
            }
            _ => {}
        }
        for (s0, s1) in segments {
            let e0 = edge_of(q[s0], q[(s0 + 1) % 4]);
            let e1 = edge_of(q[s1], q[(s1 + 1) % 4]);
            let (p0, p1) = (edge_midpoint(e0), edge_midpoint(e1));
            // Side test against a reference corner: the cut-off corner when the
            // two face edges share one, else any inside corner of the face.
            let shared = if (s0 + 1) % 4 == s1 {
                Some(q[s1])
            } else if (s1 + 1) % 4 == s0 {
                Some(q[s0])
            } else {
                None
            };
            let (reference, reference_inside) = match shared {
                Some(c) => (c, inside(c)),
                None => (
                    *q.iter().find(|&&c| inside(c)).expect("face has inside"),
                    true,
                ),
            };
            let left = normal.cross(&(p1 - p0)).dot(&(unit_point(reference) - p0)) > 0.0;
            // Direction with the outside on the left (seen from outside the
            // cube) makes the capping triangles face outwards.
            let (a, b) = if left != reference_inside {
                (e0, e1)
            } else {
                (e1, e0)
            };
            next[a] = b as u8;
        }
    }
    let mut seen = [false; 12];
    let mut loops = Vec::new();
    for start in 0..12 {
        if next[start] == u8::MAX || seen[start] {
            continue;
        }
        let mut lp = Vec::new();
        let mut e = start;
        while !seen[e] {
            seen[e] = true;
            lp.push(e as u8);
            e = next[e] as usize;
        }
        loops.push(lp);
    }
    loops
}

/// Bit f set when face f is ambiguous (alternating corners) under `config`.
fn ambiguous_faces(config: usize) -> usize {
    (0..6)
        .filter(|&f| {
            let q = face_corners(f);
            let s = q.map(|c| config >> c & 1);
            s[0] == s[2] && s[1] == s[3] && s[0] != s[1]
        })
        .fold(0, |m, f| m | 1 << f)
}

type Table = Vec<Vec<Vec<u8>>>;

fn table() -> &'static Table {
    static TABLE: OnceLock<Table> = OnceLock::new();
    TABLE.get_or_init(|| {
        (0..256 * 64)
            .map(|key| {
                let (config, join) = (key / 64, key % 64);
                if join & !ambiguous_faces(config) != 0 {
                    Vec::new() // never looked up
                } else {
                    build_loops(config, join)
                }
            })
            .collect()
    })
}

/// Dense surface of a binary mask: marching cubes at level 0.5 in world mm.
///
/// The 0/1 mask is first smoothed with the 3-tap binomial kernel
/// [1, 2, 1] / 4 along each index axis (Gaussian sigma ~0.7 voxel), so the
/// vertices interpolate a smooth 0.5 level instead of sitting on edge
/// midpoints: on binary data plain marching cubes gives a terraced surface
/// whose area is ~6-7 % too large for a ball, with the smoothing it is within
/// ~1 %, while the enclosed volume stays within ~0.5 % of the voxel volume.
/// Smoothed values are clamped to stay on their voxel's side of the level,
/// so the surface's topology is exactly that of the mask (face ambiguities
/// resolved as for a 6-connected inside).
/// Closed even where the mask touches the image border (padded with
/// background); triangles counter-clockwise seen from outside for any affine
/// (flipped when its determinant is negative). An empty mask gives an empty mesh.
pub fn marching_cubes(mask: &Mask) -> TriMesh {
    let Some((lo, hi)) = mask_bbox(mask) else {
        return TriMesh::default();
    };
    // Crop to the bounding box plus 2 voxels (the blur's reach plus one).
    let pad = 2usize;
    let dims = [0, 1, 2].map(|a| hi[a] - lo[a] + 1 + 2 * pad);
    let mut field = ndarray::Array3::<f64>::zeros((dims[0], dims[1], dims[2]));
    // Copy the mask into the interior of the padded crop.
    let crop = mask
        .data
        .slice(ndarray::s![lo[0]..=hi[0], lo[1]..=hi[1], lo[2]..=hi[2]]);
    field
        .slice_mut(ndarray::s![
            pad..dims[0] - pad,
            pad..dims[1] - pad,
            pad..dims[2] - pad
        ])
        .zip_mut_with(&crop, |f, &m| *f = f64::from(m != 0));
    let inside = field.mapv(|v| v > 0.5);
    for axis in 0..3 {
        binomial_blur(&mut field, axis);
    }
    // Keep every voxel on its side of the level so the surface has exactly
    // the mask's topology (thin parts and single voxels survive the blur);
    // the blur only moves vertices along the edges.
    ndarray::Zip::from(&mut field)
        .and(&inside)
        .for_each(|v, &ins| {
            *v = if ins {
                v.max(0.5 + KEEP)
            } else {
                v.min(0.5 - KEEP)
            };
        });
    let shift = nalgebra::Vector4::new(
        lo[0] as f64 - pad as f64,
        lo[1] as f64 - pad as f64,
        lo[2] as f64 - pad as f64,
        1.0,
    );
    let mut affine = mask.grid.affine;
    affine.set_column(3, &(mask.grid.affine * shift));
    let grid = Grid { dims, affine };
    let bbox = Some(([0; 3], [dims[0] - 1, dims[1] - 1, dims[2] - 1]));
    let value = |i, j, k| field.get([i, j, k]).copied();
    marching_cubes_with(&grid, 0.5, 0.0, value, bbox)
}

/// Margin by which smoothed values stay on their voxel's side of 0.5.
const KEEP: f64 = 0.05;

/// In-place [1, 2, 1] / 4 smoothing along `axis` (zero outside).
fn binomial_blur(field: &mut ndarray::Array3<f64>, axis: usize) {
    for mut lane in field.lanes_mut(ndarray::Axis(axis)) {
        let mut prev = 0.0;
        let n = lane.len();
        for i in 0..n {
            let cur = lane[i];
            let next = if i + 1 < n { lane[i + 1] } else { 0.0 };
            lane[i] = 0.25 * prev + 0.5 * cur + 0.25 * next;
            prev = cur;
        }
    }
}

/// Marching cubes of a scalar volume at `level` (inside = value > level),
/// padded with `-inf` (outside) so the surface is closed.
pub fn marching_cubes_field(volume: &crate::volume::Volume<f64>, level: f64) -> TriMesh {
    let d = volume.grid.dims;
    let bbox = if d.contains(&0) {
        None
    } else {
        Some(([0; 3], [d[0] - 1, d[1] - 1, d[2] - 1]))
    };
    let value = |i, j, k| volume.data.get([i, j, k]).copied();
    marching_cubes_with(&volume.grid, level, f64::NEG_INFINITY, value, bbox)
}

/// Index bounding box (inclusive) of the set voxels.
fn mask_bbox(mask: &Mask) -> Option<([usize; 3], [usize; 3])> {
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    let mut any = false;
    for ((i, j, k), &v) in mask.data.indexed_iter() {
        if v != 0 {
            any = true;
            for (a, x) in [i, j, k].into_iter().enumerate() {
                lo[a] = lo[a].min(x);
                hi[a] = hi[a].max(x);
            }
        }
    }
    any.then_some((lo, hi))
}

/// Core extraction: cubes whose lower corner is in [lo - 1, hi] (padded
/// index p = index + 1 so -1 is representable), `value(i, j, k)` for real
/// indices (None outside the grid), `pad` outside the grid and for NaN.
fn marching_cubes_with(
    grid: &Grid,
    level: f64,
    pad: f64,
    value: impl Fn(usize, usize, usize) -> Option<f64>,
    bbox: Option<([usize; 3], [usize; 3])>,
) -> TriMesh {
    let Some((lo, hi)) = bbox else {
        return TriMesh::default();
    };
    // Padded coordinates: p = index + 1; p = 0 and p = dims + 1 are background.
    let sample = |p: [usize; 3]| -> f64 {
        if p.contains(&0) {
            return pad;
        }
        match value(p[0] - 1, p[1] - 1, p[2] - 1) {
            Some(v) if !v.is_nan() => v,
            _ => pad,
        }
    };
    let table = table();
    // Vertex id of each crossed grid edge: 3 edges (x, y, z) per padded corner
    // in the box [lo, hi + 2] (dense array: faster than hashing, 12 bytes/voxel).
    let span = [0, 1, 2].map(|a| hi[a] - lo[a] + 3);
    let mut vertex_of_edge: Vec<u32> = vec![u32::MAX; 3 * span[0] * span[1] * span[2]];
    let mut positions: Vec<Vec3> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let flip = grid.affine.fixed_view::<3, 3>(0, 0).determinant() < 0.0;
    let push_tri = |t: [u32; 3], triangles: &mut Vec<[u32; 3]>| {
        triangles.push(if flip { [t[0], t[2], t[1]] } else { t });
    };
    // Every corner sampled once, in the traversal's order (i fastest), rather
    // than 8 strided closure calls per cube.
    let at = |p: [usize; 3]| ((p[2] - lo[2]) * span[1] + (p[1] - lo[1])) * span[0] + (p[0] - lo[0]);
    let mut vals = vec![0.0f64; span[0] * span[1] * span[2]];
    for pk in lo[2]..lo[2] + span[2] {
        for pj in lo[1]..lo[1] + span[1] {
            let row = at([lo[0], pj, pk]);
            for (x, v) in vals[row..row + span[0]].iter_mut().enumerate() {
                *v = sample([lo[0] + x, pj, pk]);
            }
        }
    }
    let corner_at: [usize; 8] = std::array::from_fn(|c| {
        let o = corner_offset(c);
        (o[2] * span[1] + o[1]) * span[0] + o[0]
    });
    let mut v = [0.0f64; 8];
    for pk in lo[2]..=hi[2] + 1 {
        for pj in lo[1]..=hi[1] + 1 {
            for pi in lo[0]..=hi[0] + 1 {
                let base = [pi, pj, pk];
                let b = at(base);
                let mut config = 0usize;
                for (c, vc) in v.iter_mut().enumerate() {
                    *vc = vals[b + corner_at[c]];
                    if *vc > level {
                        config |= 1 << c;
                    }
                }
                if config == 0 || config == 255 {
                    continue;
                }
                let amb = ambiguous_faces(config);
                let mut join = 0usize;
                for f in (0..6).filter(|f| amb >> f & 1 == 1) {
                    let q = face_corners(f).map(|c| v[c] - level);
                    // Asymptotic decider: the bilinear saddle value (relative to
                    // the level) has the sign of the inside pair's product excess.
                    let (a, c, b, d) = if q[0] > 0.0 {
                        (q[0], q[2], q[1], q[3])
                    } else {
                        (q[1], q[3], q[0], q[2])
                    };
                    // saddle = (ac - bd) / (a + c - b - d), denominator > 0.
                    if a.is_finite()
                        && b.is_finite()
                        && c.is_finite()
                        && d.is_finite()
                        && a * c - b * d > 0.0
                    {
                        join |= 1 << f;
                    }
                }
                let loops = &table[config * 64 + join];
                let mut ids: [u32; 12] = [u32::MAX; 12];
                for lp in loops {
                    for &e in lp {
                        let (ca, cb) = EDGES[e as usize];
                        let oa = corner_offset(ca as usize);
                        let axis = (cb - ca).trailing_zeros() as usize;
                        let r = [0, 1, 2].map(|a| base[a] + oa[a] - lo[a]);
                        let key = 3 * ((r[2] * span[1] + r[1]) * span[0] + r[0]) + axis;
                        let slot = &mut vertex_of_edge[key];
                        if *slot == u32::MAX {
                            let (va, vb) = (v[ca as usize], v[cb as usize]);
                            let t = edge_fraction(va, vb, level);
                            let pa = corner_world(base, oa);
                            let ob = corner_offset(cb as usize);
                            let pb = corner_world(base, ob);
                            let idx = pa + t * (pb - pa);
                            positions.push(grid.to_world(idx));
                            *slot = (positions.len() - 1) as u32;
                        }
                        ids[e as usize] = *slot;
                    }
                }
                for lp in loops {
                    let mut buf = [0u32; 12];
                    for (b, &e) in buf.iter_mut().zip(lp) {
                        *b = ids[e as usize];
                    }
                    let l = &buf[..lp.len()];
                    match l.len() {
                        3 => push_tri([l[0], l[1], l[2]], &mut triangles),
                        4 => {
                            let p = |i: usize| positions[l[i] as usize];
                            if (p(0) - p(2)).norm_squared() <= (p(1) - p(3)).norm_squared() {
                                push_tri([l[0], l[1], l[2]], &mut triangles);
                                push_tri([l[0], l[2], l[3]], &mut triangles);
                            } else {
                                push_tri([l[0], l[1], l[3]], &mut triangles);
                                push_tri([l[1], l[2], l[3]], &mut triangles);
                            }
                        }
                        n => {
                            // Larger loops: fan from the loop centroid (one extra
                            // vertex) so no sliver or fold-over triangle appears.
                            let centroid =
                                l.iter().map(|&i| positions[i as usize]).sum::<Vec3>() / n as f64;
                            positions.push(centroid);
                            let c = (positions.len() - 1) as u32;
                            for i in 0..n {
                                push_tri([l[i], l[(i + 1) % n], c], &mut triangles);
                            }
                        }
                    }
                }
            }
        }
    }
    TriMesh {
        positions,
        triangles,
    }
}

/// Continuous padded index of a cube corner, converted to a real voxel index.
fn corner_world(base: [usize; 3], o: [usize; 3]) -> Vec3 {
    Vec3::new(
        (base[0] + o[0]) as f64 - 1.0,
        (base[1] + o[1]) as f64 - 1.0,
        (base[2] + o[2]) as f64 - 1.0,
    )
}

/// Where the level is crossed between values `a` and `b` (fraction from a,
/// linear interpolation); an edge to infinite padding is cut at its midpoint.
fn edge_fraction(a: f64, b: f64, level: f64) -> f64 {
    if a.is_finite() && b.is_finite() {
        ((level - a) / (b - a)).clamp(0.0, 1.0)
    } else {
        0.5
    }
}
