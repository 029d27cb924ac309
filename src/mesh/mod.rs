//! Surface meshes: the dense triangle surface of a mask (marching cubes) and the
//! quasi-regular pure quad mesh M_t whose connectivity is fixed for a sequence.

pub mod distance;
pub mod io;
pub mod marching_cubes;
pub mod quality;
pub mod remesh;

pub use distance::SurfaceDistance;
pub use io::{read_mesh, write_mesh, PolyMesh};
pub use marching_cubes::{marching_cubes, marching_cubes_field};
pub use quality::MeshReport;
pub use remesh::{check_vertices, quad_remesh, quad_remesh_surface, RemeshConfig, MIN_VERTICES};

use crate::Vec3;

/// Largest |coordinate| (world mm, a kilometre) a surface may have: beyond,
/// a corrupt file or a wrong affine, not an organ; squares of such values
/// overflow in the descriptors and grid indices lose their precision.
pub const MAX_COORDINATE_MM: f64 = 1e6;

/// A point not in world millimetres: a non-finite coordinate or one beyond
/// [`MAX_COORDINATE_MM`].
pub fn beyond_world(p: &Vec3) -> bool {
    !p.iter().all(|c| c.abs() <= MAX_COORDINATE_MM)
}
use std::collections::HashMap;
use std::sync::Arc;

/// Errors of mesh construction, remeshing and mesh I/O.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The connectivity is not usable (index out of range, repeated vertex, ...).
    #[error("invalid mesh connectivity: {0}")]
    Topology(String),
    /// Positions and connectivity disagree.
    #[error("mesh has {got} positions but its connectivity has {expected} vertices")]
    VertexCount {
        /// Vertices the connectivity expects.
        expected: usize,
        /// Positions given.
        got: usize,
    },
    /// A position is NaN or infinite.
    #[error("vertex {0} has a non-finite position")]
    NonFinite(usize),
    /// Remeshing or surface extraction could not proceed.
    #[error("{0}")]
    Surface(String),
    /// Reading or writing a mesh file failed.
    #[error("{path}: {reason}")]
    File {
        /// File concerned.
        path: std::path::PathBuf,
        /// What went wrong.
        reason: String,
    },
}

/// A triangle surface in world mm; triangles are counter-clockwise seen from
/// outside (normals point out of the organ).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub positions: Vec<Vec3>,
    /// Vertex indices of each triangle.
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// Area of each triangle (mm^2).
    pub fn triangle_areas(&self) -> Vec<f64> {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.positions[i as usize]);
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .collect()
    }

    /// Total area (mm^2).
    pub fn area(&self) -> f64 {
        self.triangle_areas().iter().sum()
    }

    /// Signed enclosed volume (mm^3; positive when the triangles face outwards).
    pub fn signed_volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.positions[i as usize]);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    /// Euler characteristic V - E + F (V counts vertices used by a triangle).
    pub fn euler(&self) -> i64 {
        let mut used = vec![false; self.positions.len()];
        let mut edges = std::collections::HashSet::new();
        for t in &self.triangles {
            for c in 0..3 {
                used[t[c] as usize] = true;
                let (a, b) = (t[c], t[(c + 1) % 3]);
                edges.insert((a.min(b), a.max(b)));
            }
        }
        let v = used.iter().filter(|&&u| u).count() as i64;
        v - edges.len() as i64 + self.triangles.len() as i64
    }

    /// Checks that the surface is a closed, consistently oriented 2-manifold:
    /// every directed edge occurs once and its reverse once, and the triangles
    /// around each vertex form a single fan. Returns what is wrong otherwise.
    pub fn check_closed_manifold(&self) -> Result<(), MeshError> {
        polygon_check_closed_manifold(self.positions.len(), self.triangles.iter().map(|t| &t[..]))
    }
}

/// [`TriMesh::check_closed_manifold`] for any polygons (faces as index slices).
pub fn polygon_check_closed_manifold<'a>(
    n_vertices: usize,
    faces: impl Iterator<Item = &'a [u32]> + Clone,
) -> Result<(), MeshError> {
    let bad = |m: String| Err(MeshError::Topology(m));
    // Directed edge (a, b) -> the vertex before a in its face.
    let mut prev_of: HashMap<(u32, u32), u32> = HashMap::new();
    let mut n_out = vec![0usize; n_vertices];
    for f in faces {
        let n = f.len();
        for c in 0..n {
            let (a, b, p) = (f[c], f[(c + 1) % n], f[(c + n - 1) % n]);
            if a as usize >= n_vertices || b as usize >= n_vertices {
                return bad(format!("vertex index out of range ({n_vertices} vertices)"));
            }
            if prev_of.insert((a, b), p).is_some() {
                return bad(format!("edge {a}-{b} used twice in one direction"));
            }
            n_out[a as usize] += 1;
        }
    }
    let mut first_out: Vec<Option<u32>> = vec![None; n_vertices];
    for &(a, b) in prev_of.keys() {
        if !prev_of.contains_key(&(b, a)) {
            return bad(format!("edge {a}-{b} is a boundary edge"));
        }
        first_out[a as usize].get_or_insert(b);
    }
    // Fan around v: the face holding spoke v->w has p->v before it, so v->p
    // (in the neighbouring face) is the next spoke; one cycle must visit all.
    for (v, start) in first_out.iter().enumerate() {
        let Some(start) = *start else { continue };
        let v = v as u32;
        let (mut w, mut steps) = (start, 0);
        loop {
            w = prev_of[&(v, w)];
            steps += 1;
            if w == start || steps > n_out[v as usize] {
                break;
            }
        }
        if steps != n_out[v as usize] {
            return bad(format!("vertex {v} is non-manifold (several fans)"));
        }
    }
    Ok(())
}

/// Fixed connectivity of a pure quad mesh (the cubical complex K of the paper):
/// computed once, shared by every frame's mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct QuadTopology {
    n_vertices: usize,
    quads: Vec<[u32; 4]>,
    neighbour_offsets: Vec<usize>,
    neighbours: Vec<u32>,
    face_offsets: Vec<usize>,
    vertex_faces: Vec<u32>,
}

impl QuadTopology {
    /// Builds the adjacency of `quads` (each counter-clockwise seen from outside)
    /// over `n_vertices` vertices.
    pub fn new(n_vertices: usize, quads: Vec<[u32; 4]>) -> Result<Self, MeshError> {
        let mut nbr: Vec<Vec<u32>> = vec![Vec::new(); n_vertices];
        let mut faces: Vec<Vec<u32>> = vec![Vec::new(); n_vertices];
        for (f, q) in quads.iter().enumerate() {
            for c in 0..4 {
                let (a, b) = (q[c], q[(c + 1) % 4]);
                if a as usize >= n_vertices {
                    return Err(MeshError::Topology(format!(
                        "face {f} uses vertex {a}, mesh has {n_vertices}"
                    )));
                }
                if q.iter().filter(|&&v| v == a).count() > 1 {
                    return Err(MeshError::Topology(format!("face {f} repeats vertex {a}")));
                }
                faces[a as usize].push(f as u32);
                for (x, y) in [(a, b), (b, a)] {
                    if !nbr[x as usize].contains(&y) {
                        nbr[x as usize].push(y);
                    }
                }
            }
        }
        let csr = |lists: Vec<Vec<u32>>| {
            let mut offsets = Vec::with_capacity(lists.len() + 1);
            offsets.push(0);
            let mut flat = Vec::new();
            for l in lists {
                flat.extend(l);
                offsets.push(flat.len());
            }
            (offsets, flat)
        };
        let (neighbour_offsets, neighbours) = csr(nbr);
        let (face_offsets, vertex_faces) = csr(faces);
        Ok(QuadTopology {
            n_vertices,
            quads,
            neighbour_offsets,
            neighbours,
            face_offsets,
            vertex_faces,
        })
    }

    /// Number of vertices.
    pub fn n_vertices(&self) -> usize {
        self.n_vertices
    }

    /// The quads, each counter-clockwise seen from outside.
    pub fn quads(&self) -> &[[u32; 4]] {
        &self.quads
    }

    /// Edge neighbours of vertex `v` (4 for a regular vertex).
    pub fn neighbours(&self, v: usize) -> &[u32] {
        &self.neighbours[self.neighbour_offsets[v]..self.neighbour_offsets[v + 1]]
    }

    /// Faces incident to vertex `v`.
    pub fn faces_of(&self, v: usize) -> &[u32] {
        &self.vertex_faces[self.face_offsets[v]..self.face_offsets[v + 1]]
    }

    /// Each undirected edge once, as (low, high) vertex indices.
    pub fn edges(&self) -> Vec<[u32; 2]> {
        (0..self.n_vertices)
            .flat_map(|v| {
                self.neighbours(v)
                    .iter()
                    .filter(move |&&w| w as usize > v)
                    .map(move |&w| [v as u32, w])
            })
            .collect()
    }

    /// Euler characteristic V - E + F.
    pub fn euler(&self) -> i64 {
        self.n_vertices as i64 - self.edges().len() as i64 + self.quads.len() as i64
    }
}

/// A pure quad mesh: shared fixed connectivity plus this frame's positions.
#[derive(Debug, Clone, PartialEq)]
pub struct QuadMesh {
    topology: Arc<QuadTopology>,
    /// Vertex positions in world mm (length = topology vertex count).
    pub positions: Vec<Vec3>,
}

impl QuadMesh {
    /// A mesh on `topology`; checks the vertex count and that positions are finite.
    pub fn new(topology: Arc<QuadTopology>, positions: Vec<Vec3>) -> Result<Self, MeshError> {
        if positions.len() != topology.n_vertices() {
            return Err(MeshError::VertexCount {
                expected: topology.n_vertices(),
                got: positions.len(),
            });
        }
        if let Some(i) = positions
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(MeshError::NonFinite(i));
        }
        Ok(QuadMesh {
            topology,
            positions,
        })
    }

    /// The shared connectivity.
    pub fn topology(&self) -> &Arc<QuadTopology> {
        &self.topology
    }

    /// Same connectivity, new positions (the next frame's M_t).
    pub fn with_positions(&self, positions: Vec<Vec3>) -> Result<Self, MeshError> {
        QuadMesh::new(self.topology.clone(), positions)
    }

    /// Splits each quad along its shorter diagonal (orientation kept).
    pub fn triangulate(&self) -> TriMesh {
        let p = &self.positions;
        let mut triangles = Vec::with_capacity(2 * self.topology.quads.len());
        for &[a, b, c, d] in &self.topology.quads {
            let d02 = (p[a as usize] - p[c as usize]).norm_squared();
            let d13 = (p[b as usize] - p[d as usize]).norm_squared();
            if d02 <= d13 {
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            } else {
                triangles.push([a, b, d]);
                triangles.push([b, c, d]);
            }
        }
        TriMesh {
            positions: p.clone(),
            triangles,
        }
    }
}

/// Per-vertex data tied to a quad topology (a "feature map" when T = f64).
#[derive(Debug, Clone, PartialEq)]
pub struct VertexMap<T> {
    topology: Arc<QuadTopology>,
    /// One value per vertex, in vertex order.
    pub values: Vec<T>,
}

impl<T> VertexMap<T> {
    /// Ties `values` to `topology`; the length must equal its vertex count.
    pub fn new(topology: Arc<QuadTopology>, values: Vec<T>) -> Result<Self, MeshError> {
        if values.len() != topology.n_vertices() {
            return Err(MeshError::VertexCount {
                expected: topology.n_vertices(),
                got: values.len(),
            });
        }
        Ok(VertexMap { topology, values })
    }

    /// The connectivity these values belong to.
    pub fn topology(&self) -> &Arc<QuadTopology> {
        &self.topology
    }
}

impl<T: Clone> VertexMap<T> {
    /// A map with every vertex set to `value`.
    pub fn filled(topology: Arc<QuadTopology>, value: T) -> Self {
        let values = vec![value; topology.n_vertices()];
        VertexMap { topology, values }
    }
}

/// A quad-meshed sphere of radius `radius` about `centre`: an `n x n` grid on
/// each face of a cube, mapped onto the sphere by the equal-angle map.
/// 6 n^2 + 2 vertices; only the 8 cube corners have valence 3. A test and
/// initialisation helper with known geometry.
pub fn cube_sphere(n: usize, radius: f64, centre: Vec3) -> QuadMesh {
    let n = n.max(1);
    let (lattice, quads) = box_lattice([n; 3]);
    let t = |c: i64| (std::f64::consts::FRAC_PI_4 * (2.0 * c as f64 / n as f64 - 1.0)).tan();
    let positions = lattice
        .iter()
        .map(|p| centre + radius * Vec3::new(t(p[0]), t(p[1]), t(p[2])).normalize())
        .collect::<Vec<_>>();
    let topology = Arc::new(
        QuadTopology::new(positions.len(), quads).expect("box lattice connectivity is valid"),
    );
    QuadMesh {
        topology,
        positions,
    }
}

/// The quad grid on the surface of an `a x b x c` box of unit cells: its
/// integer lattice points (2(ab + bc + ca) + 2 of them) and quads,
/// counter-clockwise seen from outside. Only the 8 box corners have valence 3.
pub fn box_lattice(dims: [usize; 3]) -> (Vec<[i64; 3]>, Vec<[u32; 4]>) {
    let mut index = HashMap::new();
    let mut lattice = Vec::new();
    let mut quads = Vec::new();
    // Each box face: normal axis, side; (u, v) axes chosen so u x v = outward normal.
    let faces: [(usize, bool, usize, usize); 6] = [
        (0, true, 1, 2),
        (0, false, 2, 1),
        (1, true, 2, 0),
        (1, false, 0, 2),
        (2, true, 0, 1),
        (2, false, 1, 0),
    ];
    let d = dims.map(|x| x.max(1) as i64);
    for &(axis, top, u, v) in &faces {
        let fixed = if top { d[axis] } else { 0 };
        for a in 0..d[u] {
            for b in 0..d[v] {
                let mut q = [0u32; 4];
                for (slot, (da, db)) in [(0, 0), (1, 0), (1, 1), (0, 1)].into_iter().enumerate() {
                    let mut p = [0i64; 3];
                    p[axis] = fixed;
                    p[u] = a + da;
                    p[v] = b + db;
                    q[slot] = *index.entry(p).or_insert_with(|| {
                        lattice.push(p);
                        (lattice.len() - 1) as u32
                    });
                }
                quads.push(q);
            }
        }
    }
    (lattice, quads)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cube_sphere_is_closed_outward_and_genus_zero() {
        let m = cube_sphere(7, 30.0, Vec3::new(1.0, 2.0, 3.0));
        assert_eq!(m.positions.len(), 6 * 49 + 2);
        assert_eq!(m.topology().euler(), 2);
        // Each edge in exactly two faces with opposite directions: closed, oriented.
        let mut directed = std::collections::HashSet::new();
        for q in m.topology().quads() {
            for c in 0..4 {
                assert!(
                    directed.insert((q[c], q[(c + 1) % 4])),
                    "edge used twice in one direction"
                );
            }
        }
        for &(a, b) in &directed {
            assert!(directed.contains(&(b, a)), "boundary edge");
        }
        // Outward: signed volume of the triangulated surface is positive, close to 4/3 pi r^3.
        let t = m.triangulate();
        let vol: f64 = t
            .triangles
            .iter()
            .map(|tr| {
                let [a, b, c] = tr.map(|i| t.positions[i as usize] - Vec3::new(1.0, 2.0, 3.0));
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum();
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 27000.0;
        assert!(vol > 0.97 * exact && vol < exact, "volume {vol} vs {exact}");
        let valence3 = (0..m.positions.len())
            .filter(|&v| m.topology().neighbours(v).len() == 3)
            .count();
        assert_eq!(valence3, 8);
    }
}
