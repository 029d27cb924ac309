//! Mean edge-neighbour distance d(t) and the elongation E (METHOD.md §3).

use crate::mesh::QuadMesh;

/// Writes into `out[v]` the mean Euclidean distance from vertex `v` to its
/// quad-mesh edge neighbours (the paper's four nearest neighbours x_{i±1}^j,
/// x_i^{j±1}; 3 or 5 at irregular vertices). A vertex with no neighbour gets 0.
pub fn neighbour_distances(mesh: &QuadMesh, out: &mut [f64]) {
    let topo = mesh.topology();
    let p = &mesh.positions;
    for (v, d) in out.iter_mut().enumerate() {
        let nbrs = topo.neighbours(v);
        *d = if nbrs.is_empty() {
            0.0
        } else {
            nbrs.iter()
                .map(|&w| (p[w as usize] - p[v]).norm())
                .sum::<f64>()
                / nbrs.len() as f64
        };
    }
}

/// Elongation E = (d(t) - d(0)) / (2 d(0)) (the paper's Green-Lagrange-like
/// measure). A reference neighbourhood collapsed to a point (d(0) = 0) has no
/// defined ratio; it gets 0 rather than an infinity.
pub fn elongation(d: f64, d0: f64) -> f64 {
    if d0 > 0.0 {
        (d - d0) / (2.0 * d0)
    } else {
        0.0
    }
}
