//! Maximal dihedral angle theta(t) at each vertex (METHOD.md §3).
//!
//! Pairs: the paper takes, for a regular vertex with faces F1..F4, "the
//! maximal dihedral angles among the six possible couple combinations of
//! adjacent faces", i.e. all C(k, 2) pairs of the k faces incident to the
//! vertex (not only the k edge-sharing pairs). We do the same at irregular
//! vertices (3 pairs at valence 3, 10 at valence 5).

use crate::mesh::QuadMesh;
use crate::Vec3;

/// Unit normal of each quad from the cross product of its diagonals (the
/// direction of its vector area, defined for non-planar quads too); `None`
/// for a degenerate quad (|d02 x d13| <= tol (|d02|^2 + |d13|^2)).
pub fn quad_normals(mesh: &QuadMesh, tol: f64, out: &mut [Option<Vec3>]) {
    let p = &mesh.positions;
    for (n, q) in out.iter_mut().zip(mesh.topology().quads()) {
        let d02 = p[q[2] as usize] - p[q[0] as usize];
        let d13 = p[q[3] as usize] - p[q[1] as usize];
        let c = d02.cross(&d13);
        let scale = d02.norm_squared() + d13.norm_squared();
        let len = c.norm();
        *n = (len > tol * scale).then(|| c / len);
    }
}

/// Angle between two non-zero normals in degrees: the paper's
/// arccos(N1.N2 / |N1||N2|), as atan2 to keep full precision near 0 and 180
/// degrees where arccos of the cosine does not.
pub fn angle_deg(a: &Vec3, b: &Vec3) -> f64 {
    a.cross(b).norm().atan2(a.dot(b)).to_degrees()
}

/// Writes into `out[v]` the largest angle between the unit normals of any two
/// non-degenerate faces incident to `v`; 0 when fewer than two remain.
pub fn max_dihedral_deg(mesh: &QuadMesh, normals: &[Option<Vec3>], out: &mut [f64]) {
    let topo = mesh.topology();
    for (v, theta) in out.iter_mut().enumerate() {
        let faces = topo.faces_of(v);
        // The widest pair is the one with the smallest cosine; only its angle
        // needs the (precise, slower) atan2.
        let mut widest: Option<(f64, Vec3, Vec3)> = None;
        for (i, &fa) in faces.iter().enumerate() {
            let Some(na) = normals[fa as usize] else {
                continue;
            };
            for &fb in &faces[i + 1..] {
                if let Some(nb) = normals[fb as usize] {
                    let cos = na.dot(&nb);
                    if widest.is_none_or(|(c, _, _)| cos < c) {
                        widest = Some((cos, na, nb));
                    }
                }
            }
        }
        *theta = widest.map_or(0.0, |(_, a, b)| angle_deg(&a, &b));
    }
}
