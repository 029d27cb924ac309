//! The discrete Laplace-Beltrami operator of a triangle surface: cotangent
//! stiffness matrix and lumped (barycentric) mass matrix, so that
//! `L phi = lambda M phi` approximates `-Delta phi = lambda phi`.

use crate::mesh::TriMesh;
use faer::sparse::{SparseColMat, Triplet};

use super::CompareError;

/// Cotangent stiffness (symmetric positive semi-definite, rows sum to zero)
/// and lumped mass of a triangle mesh.
#[derive(Debug, Clone)]
pub struct LaplaceBeltrami {
    /// `L_ij = -(cot a_ij + cot b_ij) / 2` off the diagonal, `L_ii = -sum_j L_ij`.
    pub stiffness: SparseColMat<usize, f64>,
    /// Diagonal of the lumped mass matrix: a third of the area of each
    /// incident triangle (mm^2).
    pub mass: Vec<f64>,
    /// Total surface area (mm^2).
    pub area: f64,
}

impl LaplaceBeltrami {
    /// Assembles the operator of `mesh`. A lumped (diagonal) mass keeps the
    /// generalised problem a symmetric one in a diagonal M-inner product; on a
    /// sphere it gives the analytic eigenvalues within the tested 2 %.
    pub fn new(mesh: &TriMesh) -> Result<Self, CompareError> {
        let n = mesh.positions.len();
        let mut triplets = Vec::with_capacity(12 * mesh.triangles.len());
        let mut mass = vec![0.0; n];
        let mut area = 0.0;
        for (f, t) in mesh.triangles.iter().enumerate() {
            if t.iter().any(|&i| i as usize >= n) {
                return Err(CompareError::Data {
                    what: "mesh".into(),
                    reason: format!("triangle {f} uses a vertex beyond {n}"),
                });
            }
            let p = t.map(|i| mesh.positions[i as usize]);
            let double_area = (p[1] - p[0]).cross(&(p[2] - p[0])).norm();
            // A degenerate triangle contributes nothing rather than infinite cotangents.
            if double_area <= f64::EPSILON * (p[1] - p[0]).norm_squared().max(1e-300) {
                continue;
            }
            area += 0.5 * double_area;
            for c in 0..3 {
                let (i, j, o) = (t[c] as usize, t[(c + 1) % 3] as usize, (c + 2) % 3);
                mass[i] += double_area / 6.0;
                // Edge (i, j) is opposite corner o: cot = (u . v) / |u x v|.
                let (u, v) = (p[c] - p[o], p[(c + 1) % 3] - p[o]);
                let w = 0.5 * u.dot(&v) / double_area;
                triplets.push(Triplet::new(i, j, -w));
                triplets.push(Triplet::new(j, i, -w));
                triplets.push(Triplet::new(i, i, w));
                triplets.push(Triplet::new(j, j, w));
            }
        }
        if let Some(v) = mass.iter().position(|&m| m <= 0.0) {
            return Err(CompareError::Data {
                what: "mesh".into(),
                reason: format!("vertex {v} belongs to no non-degenerate triangle"),
            });
        }
        let stiffness = SparseColMat::try_new_from_triplets(n, n, &triplets)
            .map_err(|e| CompareError::Eigen(format!("assembling the stiffness matrix: {e:?}")))?;
        Ok(LaplaceBeltrami {
            stiffness,
            mass,
            area,
        })
    }

    /// Number of vertices.
    pub fn n(&self) -> usize {
        self.mass.len()
    }

    /// `y = L x` (used to check residuals of eigenpairs).
    pub fn apply_stiffness(&self, x: &[f64]) -> Vec<f64> {
        let l = self.stiffness.as_ref();
        let mut y = vec![0.0; self.n()];
        for (j, &xj) in x.iter().enumerate() {
            let range = l.col_ptr()[j]..l.col_ptr()[j + 1];
            for (&i, &v) in l.row_idx()[range.clone()].iter().zip(&l.val()[range]) {
                y[i] += v * xj;
            }
        }
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{mesh::cube_sphere, Vec3};

    #[test]
    fn rows_sum_to_zero_and_mass_is_the_area() {
        let t = cube_sphere(6, 20.0, Vec3::zeros()).triangulate();
        let lb = LaplaceBeltrami::new(&t).unwrap();
        let ones = vec![1.0; lb.n()];
        // Constants are in the kernel of the cotangent Laplacian (exact up to rounding).
        let r = lb.apply_stiffness(&ones);
        assert!(r.iter().all(|v| v.abs() < 1e-10), "L 1 != 0");
        // Lumped masses partition the triangle areas exactly.
        let total: f64 = lb.mass.iter().sum();
        let exact: f64 = t.triangle_areas().iter().sum();
        assert!((total - exact).abs() < 1e-9 * exact);
        // Linear functions have zero Laplacian on a flat patch; on the sphere x is
        // an l=1 harmonic: x^T L x ~ 2/r^2 x^T M x (within discretisation, 3 %).
        let x: Vec<f64> = t.positions.iter().map(|p| p.x).collect();
        let lx = lb.apply_stiffness(&x);
        let num: f64 = x.iter().zip(&lx).map(|(a, b)| a * b).sum();
        let den: f64 = x.iter().zip(&lb.mass).map(|(a, m)| a * a * m).sum();
        let rq = num / den * 400.0;
        assert!((rq - 2.0).abs() < 0.06, "Rayleigh quotient r^2 {rq}");
    }
}
