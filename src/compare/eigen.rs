//! The smallest eigenpairs of `L phi = lambda M phi` (cotangent stiffness L,
//! lumped mass M) by shift-invert block Krylov iteration with full
//! M-reorthogonalisation and Rayleigh-Ritz (a block Lanczos process), on a
//! sparse Cholesky factorisation of `L + s M` (faer, AMD ordering).
//!
//! Shift-invert maps the wanted smallest `lambda` to the largest
//! `theta = 1 / (lambda + s)`, where Krylov methods converge in a few dozen
//! steps; the block (4 vectors) makes exactly repeated eigenvalues (up to
//! multiplicity 4: the sphere's l = 1 triple, three of the l = 2 family) come
//! out with their full multiplicity, which a single-vector Lanczos cannot
//! guarantee. Measured: 43 solves for 7 eigenpairs of a 1,352-vertex
//! ellipsoid (block 6 needs 61 for no gain on such meshes).

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::matmul::matmul;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Accum, Conj, Mat, MatRef, Par, Side};

use super::laplacian::LaplaceBeltrami;
use super::CompareError;

/// Block size of the Krylov iteration (covers multiplicities up to 4).
const BLOCK: usize = 4;
/// Relative residual `|A x - theta x|_M / theta` at which a Ritz pair is accepted.
const TOLERANCE: f64 = 1e-8;
/// Krylov basis size at which the iteration thick-restarts.
const MAX_BASIS: usize = 72;
/// Restarts before giving up.
const MAX_RESTARTS: usize = 20;

/// Eigenpairs in increasing order of eigenvalue; vectors are M-orthonormal.
#[derive(Debug, Clone)]
pub struct EigenPairs {
    /// Eigenvalues `lambda_0 <= lambda_1 <= ...` (mm^-2); `lambda_0 ~ 0` on a closed surface.
    pub values: Vec<f64>,
    /// Eigenvectors, one per eigenvalue, `x^T M x = 1`.
    pub vectors: Vec<Vec<f64>>,
    /// Operator applications (sparse triangular solve pairs) used.
    pub solves: usize,
}

/// A sparse Cholesky factor of `L + s M` with its solve workspace.
struct ShiftedFactor {
    symbolic: SymbolicCholesky<usize>,
    values: Vec<f64>,
    scratch: MemBuffer,
}

impl ShiftedFactor {
    fn new(lb: &LaplaceBeltrami, shift: f64) -> Result<Self, CompareError> {
        let n = lb.n();
        let l = lb.stiffness.as_ref();
        let mut triplets = Vec::with_capacity(l.val().len() + n);
        for j in 0..n {
            let range = l.col_ptr()[j]..l.col_ptr()[j + 1];
            for (&i, &v) in l.row_idx()[range.clone()].iter().zip(&l.val()[range]) {
                // Lower triangle only: that is the side the factorisation reads.
                if i >= j {
                    triplets.push(Triplet::new(i, j, v));
                }
            }
            triplets.push(Triplet::new(j, j, shift * lb.mass[j]));
        }
        let k = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets)
            .map_err(|e| CompareError::Eigen(format!("assembling L + sM: {e:?}")))?;
        let fail =
            |e: &dyn std::fmt::Debug| CompareError::Eigen(format!("Cholesky of L + sM: {e:?}"));
        let symbolic = factorize_symbolic_cholesky(
            k.symbolic(),
            Side::Lower,
            SymmetricOrdering::Amd,
            Default::default(),
        )
        .map_err(|e| fail(&e))?;
        let mut values = vec![0.0; symbolic.len_val()];
        let mut buffer = MemBuffer::new(
            symbolic
                .factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default())
                .or(symbolic.solve_in_place_scratch::<f64>(BLOCK, Par::Seq)),
        );
        symbolic
            .factorize_numeric_llt(
                &mut values,
                k.as_ref(),
                Side::Lower,
                Default::default(),
                Par::Seq,
                MemStack::new(&mut buffer),
                Default::default(),
            )
            .map_err(|e| fail(&e))?;
        Ok(ShiftedFactor {
            symbolic,
            values,
            scratch: buffer,
        })
    }

    /// Overwrites each column `x` of `rhs` (at most BLOCK) with `(L + sM)^-1 x`.
    fn solve(&mut self, rhs: &mut Mat<f64>) {
        LltRef::new(&self.symbolic, &self.values).solve_in_place_with_conj(
            Conj::No,
            rhs.as_mut(),
            Par::Seq,
            MemStack::new(&mut self.scratch),
        );
    }
}

/// Deterministic pseudo-random start block (xorshift64*), first column the
/// constant function (the known kernel of L, so lambda_0 converges at once).
fn start_block(n: usize, scale: &[f64]) -> Mat<f64> {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let mut block = Mat::<f64>::zeros(n, BLOCK);
    for j in 0..BLOCK {
        for i in 0..n {
            block[(i, j)] = if j == 0 { scale[i] } else { next() };
        }
    }
    block
}

fn column_norm(m: MatRef<'_, f64>, j: usize) -> f64 {
    m.col(j).iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// The Krylov basis Q (orthonormal columns, in the symmetrised variables
/// y = M^1/2 x), its images W = B Q with B = M^1/2 (L + sM)^-1 M^1/2, and the
/// projected matrix T = Q^T W; dense products by faer's matmul.
struct Krylov {
    q: Mat<f64>,
    w: Mat<f64>,
    t: Mat<f64>,
    m: usize,
}

impl Krylov {
    fn new(n: usize, capacity: usize) -> Self {
        Krylov {
            q: Mat::zeros(n, capacity),
            w: Mat::zeros(n, capacity),
            t: Mat::zeros(capacity, capacity),
            m: 0,
        }
    }

    /// Orthonormalises the columns of `block` against the basis (classical
    /// Gram-Schmidt, twice) and each other; returns those not (numerically)
    /// already in the span.
    fn orthonormalise(&self, mut block: Mat<f64>) -> Mat<f64> {
        let b = block.ncols();
        let before: Vec<f64> = (0..b).map(|j| column_norm(block.as_ref(), j)).collect();
        if self.m > 0 {
            let q = self.q.get(.., ..self.m);
            let mut c = Mat::<f64>::zeros(self.m, b);
            for _ in 0..2 {
                matmul(
                    c.as_mut(),
                    Accum::Replace,
                    q.transpose(),
                    block.as_ref(),
                    1.0,
                    Par::Seq,
                );
                matmul(block.as_mut(), Accum::Add, q, c.as_ref(), -1.0, Par::Seq);
            }
        }
        let mut kept: Vec<usize> = Vec::new();
        for j in 0..b {
            for _ in 0..2 {
                for &k in &kept {
                    let c: f64 = block
                        .col(k)
                        .iter()
                        .zip(block.col(j).iter())
                        .map(|(a, b)| a * b)
                        .sum();
                    for i in 0..block.nrows() {
                        let v = block[(i, k)];
                        block[(i, j)] -= c * v;
                    }
                }
            }
            let norm = column_norm(block.as_ref(), j);
            if norm > 1e-10 * before[j] && norm > 0.0 {
                block.col_mut(j).iter_mut().for_each(|v| *v /= norm);
                kept.push(j);
            }
        }
        Mat::from_fn(block.nrows(), kept.len(), |i, j| block[(i, kept[j])])
    }

    /// Appends orthonormal columns `q` with their images `w`, extending T.
    fn push(&mut self, q: MatRef<'_, f64>, w: MatRef<'_, f64>) {
        let (m, k) = (self.m, q.ncols());
        self.q.get_mut(.., m..m + k).copy_from(q);
        self.w.get_mut(.., m..m + k).copy_from(w);
        // T is symmetric (B is): the new columns against the whole basis suffice.
        let mut c = Mat::<f64>::zeros(m + k, k);
        matmul(
            c.as_mut(),
            Accum::Replace,
            self.q.get(.., ..m + k).transpose(),
            w,
            1.0,
            Par::Seq,
        );
        for i in 0..m + k {
            for j in 0..k {
                self.t[(i, m + j)] = c[(i, j)];
                self.t[(m + j, i)] = c[(i, j)];
            }
        }
        self.m += k;
    }

    /// The `count` largest Ritz values (descending) and their coefficient vectors.
    fn ritz(&self, count: usize) -> (Vec<f64>, Mat<f64>) {
        let m = self.m;
        let t = nalgebra::DMatrix::from_fn(m, m, |i, j| 0.5 * (self.t[(i, j)] + self.t[(j, i)]));
        let eig = nalgebra::SymmetricEigen::new(t);
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        order.truncate(count.min(m));
        let theta = order.iter().map(|&c| eig.eigenvalues[c]).collect();
        let y = Mat::from_fn(m, order.len(), |i, j| eig.eigenvectors[(i, order[j])]);
        (theta, y)
    }
}

/// The `count` smallest eigenpairs of `lb` (including the trivial constant one).
pub fn smallest_eigenpairs(lb: &LaplaceBeltrami, count: usize) -> Result<EigenPairs, CompareError> {
    let n = lb.n();
    let count = count.min(n);
    if count == 0 {
        return Ok(EigenPairs {
            values: vec![],
            vectors: vec![],
            solves: 0,
        });
    }
    // s well below lambda_1 (~ 8 pi / area for a sphere, less when elongated) keeps
    // the wanted thetas well separated; s > 0 makes L + sM positive definite.
    let shift = 0.1 / lb.area;
    let mut factor = ShiftedFactor::new(lb, shift)?;
    let scale: Vec<f64> = lb.mass.iter().map(|m| m.sqrt()).collect();
    let keep = (count + BLOCK).min(n);
    // At least twice the wanted pairs (as ARPACK's default ncv = 2k + 1).
    let capacity = MAX_BASIS.max(2 * keep).min(n) + BLOCK;
    let mut krylov = Krylov::new(n, capacity);
    let mut block = start_block(n, &scale);
    let mut solves = 0;
    let mut restarts = 0;
    loop {
        let accepted = krylov.orthonormalise(block);
        let exhausted = accepted.ncols() == 0;
        if !exhausted {
            // W = M^1/2 (L + sM)^-1 M^1/2 Q.
            let mut images = Mat::from_fn(n, accepted.ncols(), |i, j| scale[i] * accepted[(i, j)]);
            factor.solve(&mut images);
            for j in 0..images.ncols() {
                for i in 0..n {
                    images[(i, j)] *= scale[i];
                }
            }
            solves += accepted.ncols();
            krylov.push(accepted.as_ref(), images.as_ref());
            block = images;
        } else {
            block = Mat::zeros(n, 0);
        }
        if krylov.m < (count + 3 * BLOCK).min(n) && !exhausted {
            continue;
        }
        // Rayleigh-Ritz and explicit residuals |B x - theta x| of the wanted pairs.
        let (theta, y) = krylov.ritz(count.max(keep.min(krylov.m)));
        let m = krylov.m;
        let mut x = Mat::<f64>::zeros(n, y.ncols());
        let mut r = Mat::<f64>::zeros(n, y.ncols());
        matmul(
            x.as_mut(),
            Accum::Replace,
            krylov.q.get(.., ..m),
            y.as_ref(),
            1.0,
            Par::Seq,
        );
        matmul(
            r.as_mut(),
            Accum::Replace,
            krylov.w.get(.., ..m),
            y.as_ref(),
            1.0,
            Par::Seq,
        );
        for j in 0..y.ncols() {
            for i in 0..n {
                r[(i, j)] -= theta[j] * x[(i, j)];
            }
        }
        let converged = (0..count.min(y.ncols()))
            .all(|j| column_norm(r.as_ref(), j) <= TOLERANCE * theta[j].abs());
        if converged || exhausted {
            if y.ncols() < count {
                return Err(CompareError::Eigen(format!(
                    "Krylov space exhausted at dimension {m} before {count} eigenpairs"
                )));
            }
            // Back to x = M^-1/2 y: M-orthonormal eigenvectors, increasing eigenvalues.
            let values = (0..count).map(|j| 1.0 / theta[j] - shift).collect();
            let vectors = (0..count)
                .map(|j| (0..n).map(|i| x[(i, j)] / scale[i]).collect())
                .collect();
            return Ok(EigenPairs {
                values,
                vectors,
                solves,
            });
        }
        if krylov.m + BLOCK > capacity {
            restarts += 1;
            if restarts > MAX_RESTARTS {
                return Err(CompareError::Eigen(format!(
                    "no convergence after {MAX_RESTARTS} restarts of a {capacity}-vector Krylov basis"
                )));
            }
            // Thick restart: keep the best Ritz vectors with their images (T becomes
            // diagonal); continue the Krylov sequence from the wanted residuals.
            let k = y.ncols();
            krylov.m = 0;
            krylov.t.fill(0.0);
            krylov.push(
                x.as_ref(),
                Mat::from_fn(n, k, |i, j| r[(i, j)] + theta[j] * x[(i, j)]).as_ref(),
            );
            // The residuals of all Ritz pairs span the next block (exactly, in exact
            // arithmetic); the largest ones carry it with the least rounding.
            let mut by_norm: Vec<(f64, usize)> = (0..count)
                .map(|j| (column_norm(r.as_ref(), j), j))
                .collect();
            by_norm.sort_by(|a, b| b.0.total_cmp(&a.0));
            block = Mat::from_fn(n, BLOCK.min(count), |i, j| r[(i, by_norm[j].1)]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{mesh::cube_sphere, Vec3};

    /// Against a dense eigendecomposition of M^-1/2 L M^-1/2 (independent
    /// algorithm) on a small anisotropic ellipsoid, with many more pairs than
    /// the map needs so that the thick restart runs too.
    #[test]
    fn matches_dense_eigendecomposition() {
        let s = cube_sphere(7, 1.0, Vec3::zeros());
        let pos = s
            .positions
            .iter()
            .map(|p| p.component_mul(&Vec3::new(40.0, 27.0, 19.0)))
            .collect();
        let lb = LaplaceBeltrami::new(&s.with_positions(pos).unwrap().triangulate()).unwrap();
        let n = lb.n();
        let mut dense = nalgebra::DMatrix::<f64>::zeros(n, n);
        for (j, col) in (0..n).map(|j| {
            let mut e = vec![0.0; n];
            e[j] = 1.0;
            (j, lb.apply_stiffness(&e))
        }) {
            for i in 0..n {
                dense[(i, j)] = col[i] / (lb.mass[i] * lb.mass[j]).sqrt();
            }
        }
        let mut exact: Vec<f64> = nalgebra::SymmetricEigen::new(dense)
            .eigenvalues
            .iter()
            .copied()
            .collect();
        exact.sort_by(f64::total_cmp);
        // 40 pairs: a 92-vector basis (2 x (40 + 4) + 4), so the iteration has to
        // thick-restart (it takes more solves than the basis holds).
        let count = 40;
        let pairs = smallest_eigenpairs(&lb, count).unwrap();
        assert!(
            pairs.solves > 92,
            "no restart exercised ({} solves)",
            pairs.solves
        );
        // Both solve the same discrete problem: agreement to ~1e-8 relative
        // (the Ritz residual tolerance), far below the gaps between eigenvalues.
        for (k, &ex) in exact.iter().enumerate().take(count).skip(1) {
            let rel = (pairs.values[k] - ex).abs() / ex;
            assert!(
                rel < 1e-7,
                "lambda_{k}: {} vs dense {}",
                pairs.values[k],
                ex
            );
        }
        assert!(pairs.values[0].abs() < 1e-9 * exact[1]);
    }
}
