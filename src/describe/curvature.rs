//! Mean curvature H on the triangulated quad mesh, after Rusinkiewicz (2004),
//! "Estimating curvatures and their derivatives on triangle meshes":
//! 1. vertex normals from the incident triangles' normals (angle weighted);
//! 2. per triangle, the second fundamental form II in the triangle's own
//!    frame by least squares on the normal differences along its three edges
//!    (II e = dn);
//! 3. each triangle's II is re-expressed in each corner vertex's tangent
//!    frame (rotating the frames so the normals agree) and accumulated with
//!    the corner's Voronoi (mixed) area over the vertex's total area;
//! 4. H = (k1 + k2) / 2 = half the trace of the vertex tensor.
//!
//! With outward normals, II = dN/dx is positive definite on convex parts, so
//! H = 1/r on a sphere of radius r. Which side is out is decided per
//! connected component, from the sign of the volume it encloses.

use crate::mesh::QuadMesh;
use crate::Vec3;
use nalgebra::{Matrix3, Vector3};

/// Buffers of the estimator, kept across frames (no allocation once sized).
#[derive(Debug, Default, Clone)]
pub struct CurvatureEstimator {
    triangles: Vec<[u32; 3]>,
    valid: Vec<bool>,
    corner_areas: Vec<[f64; 3]>,
    point_areas: Vec<f64>,
    normals: Vec<Vec3>,
    frames: Vec<(Vec3, Vec3)>,
    tensors: Vec<[f64; 3]>,
    /// Each vertex's connected component (`u32::MAX`: on no triangle).
    component_of: Vec<u32>,
    /// Per connected component, in the order of their first triangles.
    components: Vec<Component>,
}

/// What the orientation of one connected component is decided from.
#[derive(Debug, Clone, Copy)]
struct Component {
    /// A vertex of the component: volumes are summed relative to it, so a
    /// surface far from the origin does not lose its volume to cancellation.
    origin: Vec3,
    /// 6 x the signed enclosed volume (mm^3): > 0 when the faces turn outwards.
    volume6: f64,
    /// 2 x the area (mm^2).
    area2: f64,
}

/// A component encloses no volume when |V| <= this x A^(3/2): a sphere has
/// 1 / (6 sqrt(pi)) = 0.094, an ellipsoid flattened 1000:1 about 3e-4; below
/// 1e-6 the surface is flat and doubly covered (its sides cannot be told apart).
pub const FLAT_VOLUME_RATIO: f64 = 1e-6;

impl CurvatureEstimator {
    /// Writes the mean curvature of each vertex into `out` (length = vertex
    /// count). Triangles with (near) zero area are left out; a vertex with no
    /// remaining triangle gets H = 0. H > 0 where the surface is convex,
    /// whichever way its faces turn, on each connected component separately
    /// (an organ surface and the inward-facing wall of another).
    pub fn mean_curvature(&mut self, mesh: &QuadMesh, tol: f64, out: &mut [f64]) {
        let n = mesh.positions.len();
        triangulate_into(mesh, &mut self.triangles);
        let nt = self.triangles.len();
        self.valid.resize(nt, false);
        self.corner_areas.resize(nt, [0.0; 3]);
        reset(&mut self.point_areas, n, 0.0);
        reset(&mut self.normals, n, Vec3::zeros());
        reset(&mut self.tensors, n, [0.0; 3]);
        let p = &mesh.positions;

        // Pass 1: validity, corner areas, point areas, angle-weighted normals.
        for (f, tri) in self.triangles.iter().enumerate() {
            let [a, b, c] = tri.map(|i| p[i as usize]);
            let e = edges(a, b, c);
            let cross = (b - a).cross(&(c - a));
            let scale = e.iter().map(|x| x.norm_squared()).sum::<f64>();
            let ok = cross.norm() > tol * scale;
            self.valid[f] = ok;
            if !ok {
                self.corner_areas[f] = [0.0; 3];
                continue;
            }
            let ca = corner_areas(&e, 0.5 * cross.norm());
            self.corner_areas[f] = ca;
            let unit = cross.normalize();
            for j in 0..3 {
                let v = tri[j] as usize;
                self.point_areas[v] += ca[j];
                // Angle at corner j between the two edges leaving it.
                let (to_next, to_prev) = (-e[(j + 1) % 3], e[(j + 2) % 3]);
                let angle = to_next.cross(&to_prev).norm().atan2(to_next.dot(&to_prev));
                self.normals[v] += angle * unit;
            }
        }

        // Pass 2: unit normals and an orthonormal tangent frame per vertex.
        self.frames.resize(n, (Vec3::zeros(), Vec3::zeros()));
        for (nv, frame) in self.normals.iter_mut().zip(self.frames.iter_mut()) {
            // A vertex whose faces are all degenerate (or cancel) has no
            // normal; any unit vector keeps the arithmetic finite.
            *nv = nv.try_normalize(0.0).unwrap_or_else(Vec3::z);
            *frame = tangent_frame(nv);
        }

        // Pass 3: per-triangle second fundamental form, pushed to the corners.
        for (f, tri) in self.triangles.iter().enumerate() {
            if !self.valid[f] {
                continue;
            }
            let [a, b, c] = tri.map(|i| p[i as usize]);
            let e = edges(a, b, c);
            let t = e[0].normalize();
            let nf = e[0].cross(&e[1]).normalize();
            let bt = nf.cross(&t);
            let (mut w, mut m) = (Matrix3::<f64>::zeros(), Vector3::<f64>::zeros());
            for j in 0..3 {
                let (u, v) = (e[j].dot(&t), e[j].dot(&bt));
                // e[j] runs from corner j+1 to corner j+2.
                let dn = self.normals[tri[(j + 2) % 3] as usize]
                    - self.normals[tri[(j + 1) % 3] as usize];
                let (dnu, dnv) = (dn.dot(&t), dn.dot(&bt));
                w[(0, 0)] += u * u;
                w[(0, 1)] += u * v;
                w[(2, 2)] += v * v;
                m += Vector3::new(dnu * u, dnu * v + dnv * u, dnv * v);
            }
            // Normal equations of [u v 0; 0 u v] (e, f, g)^T = (dnu, dnv)^T.
            w[(1, 1)] = w[(0, 0)] + w[(2, 2)];
            w[(1, 2)] = w[(0, 1)];
            w[(1, 0)] = w[(0, 1)];
            w[(2, 1)] = w[(1, 2)];
            let Some(chol) = w.cholesky() else {
                continue;
            };
            let ii = chol.solve(&m);
            for j in 0..3 {
                let v = tri[j] as usize;
                if self.point_areas[v] <= 0.0 {
                    continue;
                }
                let wt = self.corner_areas[f][j] / self.point_areas[v];
                let (fu, fv) = self.frames[v];
                let k = project_tensor((t, bt), [ii[0], ii[1], ii[2]], (fu, fv));
                for (acc, x) in self.tensors[v].iter_mut().zip(k) {
                    *acc += wt * x;
                }
            }
        }

        // H > 0 on convex parts for outward faces; faces turned inwards (a
        // negative enclosed volume) flip every sign, so undo that, per
        // component: one surface's orientation says nothing of another's.
        self.orient_components(mesh);
        for (v, ((h, k), &area)) in out
            .iter_mut()
            .zip(&self.tensors)
            .zip(&self.point_areas)
            .enumerate()
        {
            // A vertex on no triangle has no area (H = 0 below): any sign.
            let inward = self
                .components
                .get(self.component_of[v] as usize)
                .is_some_and(|c| c.volume6 < 0.0);
            let sign = if inward { -0.5 } else { 0.5 };
            *h = if area > 0.0 {
                sign * (k[0] + k[2])
            } else {
                0.0
            };
        }
    }

    /// Labels each vertex with its connected component and sums each
    /// component's signed volume and area.
    fn orient_components(&mut self, mesh: &QuadMesh) {
        let p = &mesh.positions;
        let count = crate::mesh::quality::component_labels(
            p.len(),
            &self.triangles,
            &mut self.component_of,
        );
        self.components.clear();
        self.components.resize(
            count,
            Component {
                origin: Vec3::zeros(),
                volume6: 0.0,
                area2: 0.0,
            },
        );
        // Each component's origin: a vertex of its first triangle.
        for t in self.triangles.iter().rev() {
            self.components[self.component_of[t[0] as usize] as usize].origin = p[t[0] as usize];
        }
        for t in &self.triangles {
            let c = &mut self.components[self.component_of[t[0] as usize] as usize];
            let [a, b, d] = t.map(|i| p[i as usize] - c.origin);
            let cross = b.cross(&d);
            c.volume6 += a.dot(&cross);
            c.area2 += (b - a).cross(&(d - a)).norm();
        }
    }

    /// Connected components of the last mesh that enclose (next to) no
    /// volume, |V| <= [`FLAT_VOLUME_RATIO`] x A^(3/2) with A > 0: a flat,
    /// doubly covered surface (a sphere squashed to a disc), whose curvature
    /// is 0, dihedral angles 180 degrees and orientation undefined.
    pub fn flat_components(&self) -> usize {
        self.components
            .iter()
            .filter(|c| {
                let (volume, area) = (c.volume6.abs() / 6.0, c.area2 / 2.0);
                area > 0.0 && volume <= FLAT_VOLUME_RATIO * area.powf(1.5)
            })
            .count()
    }
}

impl CurvatureEstimator {
    /// Whether both triangles of quad `q` had non-zero area in the last call.
    pub fn triangles_valid(&self, q: usize) -> bool {
        self.valid[2 * q] && self.valid[2 * q + 1]
    }
}

/// Splits each quad along its shorter diagonal, exactly as
/// [`QuadMesh::triangulate`] does, into a reused buffer (quad q gives
/// triangles 2q and 2q + 1).
pub fn triangulate_into(mesh: &QuadMesh, out: &mut Vec<[u32; 3]>) {
    let p = &mesh.positions;
    out.clear();
    for &[a, b, c, d] in mesh.topology().quads() {
        let d02 = (p[a as usize] - p[c as usize]).norm_squared();
        let d13 = (p[b as usize] - p[d as usize]).norm_squared();
        if d02 <= d13 {
            out.extend([[a, b, c], [a, c, d]]);
        } else {
            out.extend([[a, b, d], [b, c, d]]);
        }
    }
}

fn reset<T: Clone>(v: &mut Vec<T>, n: usize, value: T) {
    v.clear();
    v.resize(n, value);
}

/// Edge j of a triangle is opposite corner j: e0 = c - b, e1 = a - c, e2 = b - a.
fn edges(a: Vec3, b: Vec3, c: Vec3) -> [Vec3; 3] {
    [c - b, a - c, b - a]
}

/// Voronoi (mixed) area of each corner, as in Rusinkiewicz's trimesh2: the
/// circumcentric Voronoi cells for a non-obtuse triangle (from the barycentric
/// weights of the circumcentre); for an obtuse one the two acute corners keep
/// their Voronoi cells clipped to the triangle (the right triangles cut off by
/// the perpendicular bisectors of their edges to the obtuse corner) and the
/// obtuse corner takes the rest.
fn corner_areas(e: &[Vec3; 3], area: f64) -> [f64; 3] {
    let l2 = e.map(|x| x.norm_squared());
    let bcw = [
        l2[0] * (l2[1] + l2[2] - l2[0]),
        l2[1] * (l2[2] + l2[0] - l2[1]),
        l2[2] * (l2[0] + l2[1] - l2[2]),
    ];
    for j in 0..3 {
        if bcw[j] <= 0.0 {
            // Corner j is obtuse (or right): the other two corners take the
            // small triangles cut by the perpendicular bisectors of their edges.
            let (j1, j2) = ((j + 1) % 3, (j + 2) % 3);
            let mut ca = [0.0; 3];
            ca[j1] = -0.25 * l2[j2] * area / e[j].dot(&e[j2]);
            ca[j2] = -0.25 * l2[j1] * area / e[j].dot(&e[j1]);
            ca[j] = area - ca[j1] - ca[j2];
            return ca;
        }
    }
    let scale = 0.5 * area / (bcw[0] + bcw[1] + bcw[2]);
    [
        scale * (bcw[1] + bcw[2]),
        scale * (bcw[2] + bcw[0]),
        scale * (bcw[0] + bcw[1]),
    ]
}

/// An orthonormal tangent basis (u, v) with u x v = n.
fn tangent_frame(n: &Vec3) -> (Vec3, Vec3) {
    let axis = if n.x.abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    let u = n.cross(&axis).normalize();
    (u, n.cross(&u))
}

/// Rotates the basis (u, v) about u x v' so that its normal becomes `normal`
/// (Rusinkiewicz's rot_coord_sys: the smallest rotation between the planes).
fn rotate_frame((u, v): (Vec3, Vec3), normal: &Vec3) -> (Vec3, Vec3) {
    let old_normal = u.cross(&v);
    let ndot = old_normal.dot(normal);
    if ndot <= -1.0 {
        return (-u, -v);
    }
    let perp = normal - ndot * old_normal;
    let dperp = (old_normal + normal) / (1.0 + ndot);
    (u - dperp * perp.dot(&u), v - dperp * perp.dot(&v))
}

/// Re-expresses the tensor (ku, kuv, kv) given in the face basis `face` in the
/// vertex basis `vertex`, after rotating the vertex basis into the face plane.
fn project_tensor(face: (Vec3, Vec3), [ku, kuv, kv]: [f64; 3], vertex: (Vec3, Vec3)) -> [f64; 3] {
    let (fu, fv) = face;
    let (ru, rv) = rotate_frame(vertex, &fu.cross(&fv));
    let (u1, v1) = (ru.dot(&fu), ru.dot(&fv));
    let (u2, v2) = (rv.dot(&fu), rv.dot(&fv));
    [
        ku * u1 * u1 + 2.0 * kuv * u1 * v1 + kv * v1 * v1,
        ku * u1 * u2 + kuv * (u1 * v2 + u2 * v1) + kv * v1 * v2,
        ku * u2 * u2 + 2.0 * kuv * u2 * v2 + kv * v2 * v2,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::cube_sphere;

    #[test]
    fn triangulation_matches_quad_mesh_triangulate() {
        // Perturb a cube sphere so both diagonal choices occur.
        let m = cube_sphere(5, 10.0, Vec3::zeros());
        let pos = m
            .positions
            .iter()
            .enumerate()
            .map(|(i, p)| p * (1.0 + 0.05 * ((i * 7919) % 13) as f64 / 13.0))
            .collect();
        let m = m.with_positions(pos).unwrap();
        let mut tris = Vec::new();
        triangulate_into(&m, &mut tris);
        assert_eq!(tris, m.triangulate().triangles);
    }

    #[test]
    fn corner_areas_sum_to_triangle_area_and_match_voronoi_cells() {
        // Equilateral: each corner gets a third. Right isosceles at a: the
        // circumcentre is the hypotenuse midpoint, so a gets half the area.
        let s = 3f64.sqrt();
        let eq = edges(Vec3::zeros(), Vec3::x(), Vec3::new(0.5, s / 2.0, 0.0));
        let a = s / 4.0;
        for c in corner_areas(&eq, a) {
            assert!((c - a / 3.0).abs() < 1e-12);
        }
        let rt = edges(Vec3::zeros(), Vec3::x(), Vec3::y());
        let ca = corner_areas(&rt, 0.5);
        assert!((ca[0] - 0.25).abs() < 1e-12 && (ca[1] - 0.125).abs() < 1e-12);
        // Obtuse at a (area 0.4, tan B = tan C = 0.1): b's cell is the right
        // triangle b, mid(ab), bisector-meets-bc of area |ab|^2 tan(B) / 8.
        let ob = edges(
            Vec3::zeros(),
            Vec3::new(2.0, -0.2, 0.0),
            Vec3::new(-2.0, -0.2, 0.0),
        );
        let ca = corner_areas(&ob, 0.4);
        let cell = 4.04 * 0.1 / 8.0;
        assert!((ca[1] - cell).abs() < 1e-12 && (ca[2] - cell).abs() < 1e-12);
        assert!((ca[0] - (0.4 - 2.0 * cell)).abs() < 1e-12);
    }

    #[test]
    fn projection_between_coplanar_frames_is_a_rotation_of_the_tensor() {
        // diag(1, 3) in (x, y) seen from a frame rotated by 90 degrees is diag(3, 1).
        let k = project_tensor(
            (Vec3::x(), Vec3::y()),
            [1.0, 0.0, 3.0],
            (Vec3::y(), -Vec3::x()),
        );
        assert!((k[0] - 3.0).abs() < 1e-12 && k[1].abs() < 1e-12 && (k[2] - 1.0).abs() < 1e-12);
        // A tilted vertex frame is rotated into the face plane first: the trace survives.
        let n = Vec3::new(0.3, 0.0, 1.0).normalize();
        let k = project_tensor((Vec3::x(), Vec3::y()), [1.0, 0.5, 3.0], tangent_frame(&n));
        assert!((k[0] + k[2] - 4.0).abs() < 1e-12);
    }
}
