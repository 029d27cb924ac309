//! Spherical map of a closed genus-0 surface by Laplace-Beltrami
//! eigenfunctions (METHOD.md §5; Lefevre & Auzias 2015 with the nodal-domain
//! selection of Bohi et al. 2019): of the first six non-trivial
//! eigenfunctions keep those with exactly two nodal domains, match three of
//! them to x, y, z by the largest |correlation| with the coordinates, fix
//! their signs by the coordinate ordering of their extremes, and normalise
//! each vertex's 3-vector to unit length.

use crate::mesh::{QuadMesh, TriMesh};
use crate::Vec3;
use serde::Serialize;
use std::collections::HashMap;

use super::eigen::smallest_eigenpairs;
use super::laplacian::LaplaceBeltrami;
use super::CompareError;

/// Non-trivial eigenfunctions examined (the paper's "six first").
pub const EIGENFUNCTIONS: usize = 6;

/// A mesh mapped onto the unit sphere.
#[derive(Debug, Clone, Serialize)]
pub struct SphericalMap {
    /// Unit vector of each vertex.
    #[serde(skip)]
    pub points: Vec<Vec3>,
    /// Which non-trivial eigenfunctions (1 = first) give the x, y and z coordinates.
    pub used: [usize; 3],
    /// Whether the sign rule negated each of them.
    pub negated: [bool; 3],
    /// |Pearson correlation| of each final coordinate function with its coordinate.
    pub correlation: [f64; 3],
    /// Whether used eigenfunctions shared an eigenvalue (within 1 %) and were
    /// rotated within their eigenspace to match the coordinates.
    pub degenerate: bool,
    /// The first six non-trivial eigenvalues (mm^-2).
    pub eigenvalues: Vec<f64>,
    /// Nodal domains of each of those six eigenfunctions.
    pub nodal_domains: Vec<usize>,
    /// Triangles whose image on the sphere is inverted (0 for a bijective map).
    pub inverted_triangles: usize,
}

/// Spherical map of a quad mesh (through its shorter-diagonal triangulation).
pub fn spherical_map(mesh: &QuadMesh) -> Result<SphericalMap, CompareError> {
    spherical_map_of_triangles(&mesh.triangulate())
}

/// Spherical map of a triangle mesh; refuses anything but a closed, connected
/// genus-0 surface.
pub fn spherical_map_of_triangles(mesh: &TriMesh) -> Result<SphericalMap, CompareError> {
    check_genus_zero(mesh)?;
    let lb = LaplaceBeltrami::new(mesh)?;
    let pairs = smallest_eigenpairs(&lb, EIGENFUNCTIONS + 1)?;
    let functions = &pairs.vectors[1..];
    let edges = undirected_edges(mesh);
    let nodal_domains: Vec<usize> = functions
        .iter()
        .map(|f| nodal_domain_count(mesh.positions.len(), &edges, f))
        .collect();
    let candidates: Vec<usize> = (0..functions.len())
        .filter(|&i| nodal_domains[i] == 2)
        .collect();
    if candidates.len() < 3 {
        return Err(CompareError::NodalDomains {
            found: candidates.len(),
            searched: functions.len(),
        });
    }
    // |corr(phi_i, coordinate a)| for every candidate and axis.
    let coords: [Vec<f64>; 3] =
        std::array::from_fn(|a| mesh.positions.iter().map(|p| p[a]).collect());
    let corr: Vec<[f64; 3]> = candidates
        .iter()
        .map(|&i| std::array::from_fn(|a| pearson(&functions[i], &coords[a]).abs()))
        .collect();
    // Best assignment of distinct candidates to x, y, z (at most 6*5*4 triples).
    let mut best = ([0usize; 3], f64::NEG_INFINITY);
    for x in 0..candidates.len() {
        for y in (0..candidates.len()).filter(|&y| y != x) {
            for z in (0..candidates.len()).filter(|&z| z != x && z != y) {
                let score = corr[x][0] + corr[y][1] + corr[z][2];
                if score > best.1 + 1e-12 {
                    best = ([x, y, z], score);
                }
            }
        }
    }
    let selected: [usize; 3] = best.0.map(|c| candidates[c]);
    let mut columns: [Vec<f64>; 3] = std::array::from_fn(|a| functions[selected[a]].clone());
    let lambdas = selected.map(|i| pairs.values[i + 1]);
    let degenerate = align_degenerate(&mut columns, lambdas, &lb.mass, &coords);
    let mut negated = [false; 3];
    for (a, column) in columns.iter_mut().enumerate() {
        // Sign rule: the maximum of the function lies at a larger coordinate than its minimum.
        let (imax, imin) = extremes(column);
        negated[a] = mesh.positions[imax][a] < mesh.positions[imin][a];
        if negated[a] {
            column.iter_mut().for_each(|v| *v = -*v);
        }
    }
    let mut points = Vec::with_capacity(mesh.positions.len());
    let xyz = columns[0].iter().zip(&columns[1]).zip(&columns[2]);
    for (v, ((&x, &y), &z)) in xyz.enumerate() {
        let p = Vec3::new(x, y, z);
        let norm = p.norm();
        if norm <= 0.0 || !norm.is_finite() {
            return Err(CompareError::Data {
                what: "spherical map".into(),
                reason: format!("the three eigenfunctions all vanish at vertex {v}"),
            });
        }
        points.push(p / norm);
    }
    let inverted_triangles = inverted_triangles(mesh, &points);
    Ok(SphericalMap {
        used: selected.map(|i| i + 1),
        negated,
        correlation: std::array::from_fn(|a| pearson(&columns[a], &coords[a]).abs()),
        degenerate,
        eigenvalues: pairs.values[1..].to_vec(),
        nodal_domains,
        inverted_triangles,
        points,
    })
}

/// Relative eigenvalue difference below which two used eigenfunctions count
/// as one (degenerate) eigenspace.
const DEGENERATE: f64 = 0.01;

/// Within each group of the selected functions whose eigenvalues coincide
/// (within [`DEGENERATE`]), any rotation of the group is an equally valid
/// eigenbasis (a round sphere's x, y, z; a body of revolution's two
/// transverse modes): replace the group by the rotation that best matches
/// its assigned coordinates (orthogonal Procrustes on the mass-weighted
/// cross-covariance). Non-degenerate functions are left untouched, keeping the
/// map intrinsic (pose-invariant). Returns whether a group was rotated.
fn align_degenerate(
    columns: &mut [Vec<f64>; 3],
    lambdas: [f64; 3],
    mass: &[f64],
    coords: &[Vec<f64>; 3],
) -> bool {
    let close = |a: usize, b: usize| {
        (lambdas[a] - lambdas[b]).abs() <= DEGENERATE * lambdas[a].abs().max(lambdas[b].abs())
    };
    let mut group = [0usize, 1, 2];
    for a in 0..3 {
        for b in 0..a {
            if close(a, b) {
                let (ga, gb) = (group[a], group[b]);
                group.iter_mut().filter(|g| **g == ga).for_each(|g| *g = gb);
            }
        }
    }
    let mut rotated = false;
    for g in 0..3 {
        let axes: Vec<usize> = (0..3).filter(|&a| group[a] == g).collect();
        if axes.len() < 2 {
            continue;
        }
        let k = axes.len();
        let total: f64 = mass.iter().sum();
        let means: Vec<f64> = axes
            .iter()
            .map(|&a| coords[a].iter().zip(mass).map(|(x, m)| x * m).sum::<f64>() / total)
            .collect();
        let c = nalgebra::DMatrix::from_fn(k, k, |i, j| {
            let (f, x) = (&columns[axes[i]], &coords[axes[j]]);
            (0..mass.len())
                .map(|v| mass[v] * f[v] * (x[v] - means[j]))
                .sum::<f64>()
        });
        let svd = c.svd(true, true);
        let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
            continue;
        };
        let r = u * vt;
        let old: Vec<Vec<f64>> = axes.iter().map(|&a| columns[a].clone()).collect();
        for (j, &a) in axes.iter().enumerate() {
            for v in 0..mass.len() {
                columns[a][v] = (0..k).map(|i| old[i][v] * r[(i, j)]).sum();
            }
        }
        rotated = true;
    }
    rotated
}

/// Triangles whose image on the unit sphere is oriented against the mesh
/// (signed volume with the centre of the opposite sign to the mesh's own
/// enclosed volume, or 0): a bijective orientation-preserving map has none,
/// whichever way the mesh's faces turn.
pub fn inverted_triangles(mesh: &TriMesh, sphere: &[Vec3]) -> usize {
    let signed = |p: &[Vec3], t: &[u32; 3]| {
        let [a, b, c] = t.map(|i| p[i as usize]);
        a.dot(&b.cross(&c))
    };
    let centre = mesh.positions.iter().sum::<Vec3>() / mesh.positions.len().max(1) as f64;
    let centred: Vec<Vec3> = mesh.positions.iter().map(|p| p - centre).collect();
    let volume: f64 = mesh.triangles.iter().map(|t| signed(&centred, t)).sum();
    let side = if volume < 0.0 { -1.0 } else { 1.0 };
    mesh.triangles
        .iter()
        .filter(|t| side * signed(sphere, t) <= 0.0)
        .count()
}

/// Refuses meshes that are not one closed (every edge in two triangles),
/// connected surface of Euler characteristic 2.
pub fn check_genus_zero(mesh: &TriMesh) -> Result<(), CompareError> {
    let refuse = |reason: String| {
        Err(CompareError::NotGenusZero {
            what: "mesh".into(),
            reason,
        })
    };
    let n = mesh.positions.len();
    if mesh.triangles.is_empty() || n < 4 {
        return refuse(format!("{n} vertices, {} triangles", mesh.triangles.len()));
    }
    let mut uses: HashMap<(u32, u32), usize> = HashMap::new();
    for t in &mesh.triangles {
        if t.iter().any(|&i| i as usize >= n) {
            return refuse("a triangle uses a vertex index beyond the vertex count".into());
        }
        for c in 0..3 {
            let (a, b) = (t[c], t[(c + 1) % 3]);
            *uses.entry((a.min(b), a.max(b))).or_default() += 1;
        }
    }
    let open = uses.values().filter(|&&u| u != 2).count();
    if open > 0 {
        return refuse(format!(
            "{open} edges not shared by exactly two triangles (open or non-manifold)"
        ));
    }
    let edges: Vec<(u32, u32)> = uses.into_keys().collect();
    let components = components(n, edges.iter().copied());
    let euler = n as i64 - edges.len() as i64 + mesh.triangles.len() as i64;
    if components != 1 {
        return refuse(format!("{components} connected components"));
    }
    if euler != 2 {
        return refuse(format!(
            "Euler characteristic {euler}, genus {}",
            (2 - euler) as f64 / 2.0
        ));
    }
    Ok(())
}

/// Number of nodal domains of `f`: connected regions (over mesh edges) of
/// constant sign, zeros counted as positive.
pub fn nodal_domain_count(n: usize, edges: &[(u32, u32)], f: &[f64]) -> usize {
    let positive = |v: u32| f[v as usize] >= 0.0;
    components(
        n,
        edges
            .iter()
            .copied()
            .filter(|&(a, b)| positive(a) == positive(b)),
    )
}

fn undirected_edges(mesh: &TriMesh) -> Vec<(u32, u32)> {
    let mut edges: Vec<(u32, u32)> = mesh
        .triangles
        .iter()
        .flat_map(|t| (0..3).map(move |c| (t[c].min(t[(c + 1) % 3]), t[c].max(t[(c + 1) % 3]))))
        .collect();
    edges.sort_unstable();
    edges.dedup();
    edges
}

/// Connected components of `n` vertices joined by `edges` (union-find).
fn components(n: usize, edges: impl Iterator<Item = (u32, u32)>) -> usize {
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut v: usize) -> usize {
        while parent[v] != v {
            parent[v] = parent[parent[v]];
            v = parent[v];
        }
        v
    }
    let mut count = n;
    for (a, b) in edges {
        let (ra, rb) = (root(&mut parent, a as usize), root(&mut parent, b as usize));
        if ra != rb {
            parent[ra] = rb;
            count -= 1;
        }
    }
    count
}

fn extremes(f: &[f64]) -> (usize, usize) {
    let (mut imax, mut imin) = (0, 0);
    for (i, &v) in f.iter().enumerate() {
        if v > f[imax] {
            imax = i;
        }
        if v < f[imin] {
            imin = i;
        }
    }
    (imax, imin)
}

/// Pearson correlation of two equally long samples (0 when either is constant).
pub fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (dx, dy) = (x - ma, y - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    if saa > 0.0 && sbb > 0.0 {
        sab / (saa * sbb).sqrt()
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::cube_sphere;

    #[test]
    fn open_and_disconnected_meshes_are_refused() {
        let closed = cube_sphere(4, 10.0, Vec3::zeros()).triangulate();
        assert!(check_genus_zero(&closed).is_ok());
        let mut open = closed.clone();
        open.triangles.truncate(open.triangles.len() - 2);
        let msg = check_genus_zero(&open).unwrap_err().to_string();
        assert!(
            msg.contains("4 edges not shared by exactly two triangles"),
            "{msg}"
        );
        // Two spheres: Euler characteristic 4, two components.
        let mut two = closed.clone();
        let n = closed.positions.len() as u32;
        two.positions.extend(
            closed
                .positions
                .iter()
                .map(|p| p + Vec3::new(50.0, 0.0, 0.0)),
        );
        two.triangles
            .extend(closed.triangles.iter().map(|t| t.map(|i| i + n)));
        let msg = check_genus_zero(&two).unwrap_err().to_string();
        assert!(msg.contains("2 connected components"), "{msg}");
    }

    #[test]
    fn nodal_domains_count_sign_regions() {
        let m = cube_sphere(6, 10.0, Vec3::zeros()).triangulate();
        let edges = undirected_edges(&m);
        let n = m.positions.len();
        let f = |g: &dyn Fn(&Vec3) -> f64| m.positions.iter().map(g).collect::<Vec<f64>>();
        // x: two hemispheres; a cubic in z: four bands; x^2 - 0.3 r^2: two caps + a belt.
        // (Crossing nodal lines are avoided: there, vertex signs cannot tell whether
        // two same-sign regions touch through a triangle diagonal.)
        assert_eq!(nodal_domain_count(n, &edges, &f(&|p| p.x + 0.1)), 2);
        let cubic = |p: &Vec3| (p.z - 5.1) * (p.z - 0.1) * (p.z + 5.1);
        assert_eq!(nodal_domain_count(n, &edges, &f(&cubic)), 4);
        assert_eq!(nodal_domain_count(n, &edges, &f(&|p| p.x * p.x - 30.0)), 3);
    }
}
