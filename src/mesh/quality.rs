//! Quality measures of a quad mesh against its dense surface (the fields of
//! `organflow mesh --report`).

use super::{QuadMesh, QuadTopology, SurfaceDistance, TriMesh};
use serde::{Deserialize, Serialize};

/// Quality of a quad mesh (issue #3 report).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeshReport {
    /// Vertex count.
    pub vertices: usize,
    /// Face count.
    pub faces: usize,
    /// Every face is a quad and the mesh is a closed, oriented 2-manifold.
    pub pure_quad: bool,
    /// Fraction of vertices with exactly 4 neighbours.
    pub valence4: f64,
    /// Coefficient of variation (std / mean) of the edge lengths.
    pub edge_cv: f64,
    /// Mean distance of the vertices to the dense surface (point-to-triangle), mm.
    pub mean_dist_mm: f64,
    /// Largest such distance, mm.
    pub max_dist_mm: f64,
    /// Mean distance of the dense surface's vertices to the quad mesh, mm:
    /// the other direction, which sees parts of the organ the mesh cuts off
    /// (a narrow tip between vertices).
    pub surface_to_mesh_mean_mm: f64,
    /// Largest such distance, mm.
    pub surface_to_mesh_max_mm: f64,
    /// Euler characteristic V - E + F.
    pub euler: i64,
    /// Genus (2 - euler) / 2 of the closed surface.
    pub genus: i64,
    /// Time taken to build the mesh, ms.
    pub ms: f64,
}

impl MeshReport {
    /// Measures `mesh` against the dense `surface` (distances to it via `distance`).
    pub fn measure(
        mesh: &QuadMesh,
        surface: &TriMesh,
        distance: &SurfaceDistance,
        ms: f64,
    ) -> Self {
        let topo = mesh.topology();
        let (mean_dist_mm, max_dist_mm) = surface_distances(&mesh.positions, distance);
        let (surface_to_mesh_mean_mm, surface_to_mesh_max_mm) = surface_to_mesh(surface, mesh);
        let euler = topo.euler();
        MeshReport {
            vertices: topo.n_vertices(),
            faces: topo.quads().len(),
            pure_quad: is_closed_quad_manifold(topo),
            valence4: valence4(topo),
            edge_cv: edge_cv(mesh),
            mean_dist_mm,
            max_dist_mm,
            surface_to_mesh_mean_mm,
            surface_to_mesh_max_mm,
            euler,
            genus: (2 - euler) / 2,
            ms,
        }
    }
}

/// Fraction of vertices of valence 4.
pub fn valence4(topo: &QuadTopology) -> f64 {
    let n = topo.n_vertices();
    if n == 0 {
        return 0.0;
    }
    (0..n).filter(|&v| topo.neighbours(v).len() == 4).count() as f64 / n as f64
}

/// Edge lengths of `mesh`, one per undirected edge.
pub fn edge_lengths(mesh: &QuadMesh) -> Vec<f64> {
    mesh.topology()
        .edges()
        .iter()
        .map(|&[a, b]| (mesh.positions[a as usize] - mesh.positions[b as usize]).norm())
        .collect()
}

/// std / mean of the edge lengths (population standard deviation).
pub fn edge_cv(mesh: &QuadMesh) -> f64 {
    cv(&edge_lengths(mesh))
}

pub(crate) fn cv(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    var.sqrt() / mean
}

/// Mean and max point-to-surface distance of `points`.
pub fn surface_distances(points: &[crate::Vec3], distance: &SurfaceDistance) -> (f64, f64) {
    if points.is_empty() {
        return (0.0, 0.0);
    }
    let d: Vec<f64> = points.iter().map(|&p| distance.distance(p)).collect();
    (
        d.iter().sum::<f64>() / d.len() as f64,
        d.iter().copied().fold(0.0, f64::max),
    )
}

/// Mean and max distance of the vertices of `surface` to `mesh` (its quads
/// split into triangles).
pub fn surface_to_mesh(surface: &TriMesh, mesh: &QuadMesh) -> (f64, f64) {
    surface_distances(
        &surface.positions,
        &SurfaceDistance::new(&mesh.triangulate()),
    )
}

/// True when the quads form a closed, consistently oriented 2-manifold.
pub fn is_closed_quad_manifold(topo: &QuadTopology) -> bool {
    super::polygon_check_closed_manifold(topo.n_vertices(), topo.quads().iter().map(|q| &q[..]))
        .is_ok()
}

/// Number of connected components of a triangle surface (by shared vertices).
pub fn components(mesh: &TriMesh) -> usize {
    component_volumes(mesh).len()
}

/// Labels each of `n` vertices with its connected component of `triangles`
/// (by shared vertices), components numbered in the order of their first
/// triangles; a vertex on no triangle gets `u32::MAX`. `labels` is the
/// output and the union-find's buffer (kept between calls: no allocation
/// once grown). Returns the number of components.
pub fn component_labels(n: usize, triangles: &[[u32; 3]], labels: &mut Vec<u32>) -> usize {
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            p[x as usize] = p[p[x as usize] as usize];
            x = p[x as usize];
        }
        x
    }
    let parent = labels;
    parent.clear();
    parent.extend(0..n as u32);
    for t in triangles {
        for c in 0..3 {
            let (a, b) = (find(parent, t[c]), find(parent, t[(c + 1) % 3]));
            if a != b {
                parent[a as usize] = b;
            }
        }
    }
    for v in 0..n as u32 {
        parent[v as usize] = find(parent, v);
    }
    // Every vertex now points at its root. Each root, in the order of the
    // first triangles, is marked with its component's number (a bit above
    // any vertex index), then every vertex takes its root's mark.
    const MARK: u32 = 1 << 31;
    let mut count = 0u32;
    for t in triangles {
        // (t[0] may be a root marked already: its entry is then a mark.)
        let r = parent[t[0] as usize] as usize;
        if r < MARK as usize && parent[r] < MARK {
            parent[r] = MARK | count;
            count += 1;
        }
    }
    for v in 0..n {
        if parent[v] < MARK {
            parent[v] = parent[parent[v] as usize];
        }
    }
    for x in parent.iter_mut() {
        *x = if *x >= MARK { *x & !MARK } else { u32::MAX };
    }
    count as usize
}

/// Signed enclosed volume (mm^3) of each connected component of a triangle
/// surface (by shared vertices), in the order of their first triangles:
/// positive for a surface facing outwards, negative for one facing inwards
/// (the wall of a cavity inside an organ, as marching cubes orients it).
pub fn component_volumes(mesh: &TriMesh) -> Vec<f64> {
    let mut labels = Vec::new();
    let count = component_labels(mesh.positions.len(), &mesh.triangles, &mut labels);
    let mut volumes = vec![0.0; count];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
        volumes[labels[t[0] as usize] as usize] += a.dot(&b.cross(&c)) / 6.0;
    }
    volumes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::cube_sphere;
    use crate::Vec3;

    /// Two spheres, the second facing inwards, and a vertex on no triangle:
    /// components numbered by first triangle, the stray vertex unlabelled,
    /// and each volume 4/3 pi r^3 with its orientation's sign (within the
    /// 3 % an inscribed 6 x 8^2-quad cube-sphere loses: 1.6 %).
    #[test]
    fn components_are_labelled_with_their_volumes() {
        let a = cube_sphere(8, 10.0, Vec3::zeros()).triangulate();
        let b = cube_sphere(8, 5.0, Vec3::new(30.0, 0.0, 0.0)).triangulate();
        let na = a.positions.len() as u32;
        let mut positions = [&a.positions[..], &b.positions[..]].concat();
        positions.push(Vec3::new(100.0, 0.0, 0.0));
        let mut triangles = a.triangles.clone();
        triangles.extend(
            b.triangles
                .iter()
                .map(|t| [t[2] + na, t[1] + na, t[0] + na]),
        );
        let mesh = TriMesh {
            positions,
            triangles,
        };
        let mut labels = Vec::new();
        let n = mesh.positions.len();
        assert_eq!(component_labels(n, &mesh.triangles, &mut labels), 2);
        assert!(labels[..na as usize].iter().all(|&l| l == 0));
        assert!(labels[na as usize..n - 1].iter().all(|&l| l == 1));
        assert_eq!(labels[n - 1], u32::MAX);
        let v = component_volumes(&mesh);
        let ball = |r: f64| 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
        assert!(
            v.len() == 2 && (v[0] / ball(10.0) - 1.0).abs() < 0.03,
            "{v:?}"
        );
        assert!((v[1] / ball(5.0) + 1.0).abs() < 0.03, "{v:?}");
    }

    #[test]
    fn report_of_a_cube_sphere_on_its_own_surface() {
        // 6 n^2 + 2 vertices, 8 of valence 3; vertices lie on their own
        // triangulation, so the distances are zero.
        let m = cube_sphere(6, 20.0, Vec3::new(1.0, 2.0, 3.0));
        let tri = m.triangulate();
        let sd = SurfaceDistance::new(&tri);
        let r = MeshReport::measure(&m, &tri, &sd, 1.5);
        assert_eq!(r.vertices, 218);
        assert_eq!(r.faces, 216);
        assert!(r.pure_quad);
        assert!((r.valence4 - (1.0 - 8.0 / 218.0)).abs() < 1e-12);
        assert_eq!((r.euler, r.genus), (2, 0));
        assert!(r.max_dist_mm < 1e-12 && r.mean_dist_mm < 1e-12);
        assert!(r.surface_to_mesh_max_mm < 1e-12);
        // A surface reaching 5 mm beyond one vertex (a tip the mesh cuts
        // off): the vertex-to-surface distances stay 0 wherever the mesh
        // lies on it, the other direction sees the tip.
        let mut tipped = tri.clone();
        let top = (0..tipped.positions.len())
            .max_by(|&a, &b| tipped.positions[a].z.total_cmp(&tipped.positions[b].z))
            .unwrap();
        tipped.positions[top].z += 5.0;
        let (_, max) = surface_to_mesh(&tipped, &m);
        assert!((max - 5.0).abs() < 0.5, "{max}");
        // Equal-angle cube sphere: edges vary by cos of the angle from the
        // face centre line, a few percent, not zero.
        assert!(r.edge_cv > 0.01 && r.edge_cv < 0.15, "{}", r.edge_cv);
        assert_eq!(r.ms, 1.5);
        // Scaling the mesh scales the edges but not their coefficient of variation.
        let big = m
            .with_positions(m.positions.iter().map(|p| 3.0 * p).collect())
            .unwrap();
        assert!((edge_cv(&big) - r.edge_cv).abs() < 1e-12);
    }
}
