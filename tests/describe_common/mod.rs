//! Shared meshes of the describe tests.
#![allow(dead_code)]

use organflow::mesh::{cube_sphere, QuadMesh, QuadTopology};
use organflow::Vec3;
use std::sync::Arc;

/// Two disjoint cube-spheres of subdivision `n`, r = 30 at the origin with
/// outward faces and r = 10 at (80, 0, 0) with inward faces (an outside
/// tester's file), and the big one's vertex count (its vertices come
/// first). Each surface's outward side is its own, so H r is about +1 on
/// both (the whole mesh's volume sign gave the small sphere -1.0004).
pub fn two_spheres_small_inward(n: usize) -> (QuadMesh, usize) {
    let big = cube_sphere(n, 30.0, Vec3::zeros());
    let small = cube_sphere(n, 10.0, Vec3::new(80.0, 0.0, 0.0));
    let nb = big.positions.len();
    let quads = big
        .topology()
        .quads()
        .iter()
        .copied()
        .chain(
            small
                .topology()
                .quads()
                .iter()
                .map(|&[a, b, c, d]| [d, c, b, a].map(|i| i + nb as u32)),
        )
        .collect();
    let positions = [&big.positions[..], &small.positions[..]].concat();
    let topo = Arc::new(QuadTopology::new(positions.len(), quads).unwrap());
    (QuadMesh::new(topo, positions).unwrap(), nb)
}
