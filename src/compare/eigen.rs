//! The smallest eigenpairs of `L phi = lambda M phi` (cotangent stiffness L,
//! lumped mass M) by shift-invert block Krylov iteration with full
//! M-reorthogonalisation and Rayleigh-Ritz (a block Lanczos process), on a
//! sparse Cholesky factorisation of `L + s M` (faer, AMD ordering).
//!
//! Shift-invert maps the wanted smallest `lambda` to the largest
//! `theta = 1 / (lambda + s)`, where Krylov methods converge in a few dozen
//! steps; the block (6 vectors) makes exactly repeated eigenvalues (the
//! sphere's l = 1 and l = 2 families, multiplicity 3 and 5) come out with
//! their full multiplicity, which a single-vector Lanczos cannot guarantee.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Conj, Mat, Par, Side};

use super::laplacian::LaplaceBeltrami;
use super::CompareError;

/// Block size of the Krylov iteration (covers multiplicities up to 6).
const BLOCK: usize = 6;
/// Relative residual `|A x - theta x|_M / theta` at which a Ritz pair is accepted.
const TOLERANCE: f64 = 1e-9;
/// Krylov basis size at which the iteration thick-restarts.
const MAX_BASIS: usize = 120;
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

fn dot_m(m: &[f64], a: &[f64], b: &[f64]) -> f64 {
    m.iter().zip(a).zip(b).map(|((m, a), b)| m * a * b).sum()
}

fn axpy(y: &mut [f64], a: f64, x: &[f64]) {
    y.iter_mut().zip(x).for_each(|(y, x)| *y += a * x);
}

/// Deterministic pseudo-random start vectors (xorshift64*): reproducible results.
fn start_block(n: usize, count: usize) -> Vec<Vec<f64>> {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    // The constant vector is the known kernel of L: starting with it converges lambda_0 at once.
    let mut block = vec![vec![1.0; n]];
    block.extend((1..count).map(|_| (0..n).map(|_| next()).collect()));
    block
}

/// The Krylov basis Q (M-orthonormal), its images W = A Q with A = (L + sM)^-1 M,
/// and the projected matrix T = Q^T M W.
struct Krylov<'a> {
    mass: &'a [f64],
    q: Vec<Vec<f64>>,
    w: Vec<Vec<f64>>,
    t: Vec<Vec<f64>>,
}

impl Krylov<'_> {
    /// M-orthonormalises `block` against the basis (two Gram-Schmidt passes);
    /// returns the vectors that are not (numerically) already in its span.
    fn orthonormalise(&self, block: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
        let mut accepted: Vec<Vec<f64>> = Vec::new();
        for mut v in block {
            let before = dot_m(self.mass, &v, &v).sqrt();
            for _ in 0..2 {
                for q in self.q.iter().chain(&accepted) {
                    let c = dot_m(self.mass, q, &v);
                    axpy(&mut v, -c, q);
                }
            }
            let norm = dot_m(self.mass, &v, &v).sqrt();
            if norm > 1e-10 * before && norm > 0.0 {
                v.iter_mut().for_each(|x| *x /= norm);
                accepted.push(v);
            }
        }
        accepted
    }

    fn push(&mut self, q: Vec<f64>, w: Vec<f64>) {
        let k = self.q.len();
        self.q.push(q);
        self.w.push(w);
        for row in &mut self.t {
            row.push(0.0);
        }
        self.t.push(vec![0.0; k + 1]);
        // T is symmetric (A is M-self-adjoint): entries against the newest image suffice.
        for i in 0..=k {
            let v = dot_m(self.mass, &self.q[i], &self.w[k]);
            self.t[i][k] = v;
            self.t[k][i] = v;
        }
    }

    /// Ritz pairs (theta descending): theta, coefficient vector y.
    fn ritz(&self) -> Vec<(f64, Vec<f64>)> {
        let m = self.q.len();
        let t = nalgebra::DMatrix::from_fn(m, m, |i, j| 0.5 * (self.t[i][j] + self.t[j][i]));
        let eig = nalgebra::SymmetricEigen::new(t);
        let mut pairs: Vec<(f64, Vec<f64>)> = (0..m)
            .map(|c| {
                (
                    eig.eigenvalues[c],
                    eig.eigenvectors.column(c).iter().copied().collect(),
                )
            })
            .collect();
        pairs.sort_by(|a, b| b.0.total_cmp(&a.0));
        pairs
    }

    /// `sum_i y_i basis_i`.
    fn combine(basis: &[Vec<f64>], y: &[f64]) -> Vec<f64> {
        let mut x = vec![0.0; basis[0].len()];
        for (b, &c) in basis.iter().zip(y) {
            axpy(&mut x, c, b);
        }
        x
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
    let mut krylov = Krylov {
        mass: &lb.mass,
        q: Vec::new(),
        w: Vec::new(),
        t: Vec::new(),
    };
    let mut block = start_block(n, BLOCK);
    let mut solves = 0;
    let mut restarts = 0;
    loop {
        let accepted = krylov.orthonormalise(block);
        let exhausted = accepted.is_empty();
        if !exhausted {
            let mut rhs =
                Mat::<f64>::from_fn(n, accepted.len(), |i, j| lb.mass[i] * accepted[j][i]);
            factor.solve(&mut rhs);
            solves += accepted.len();
            let images: Vec<Vec<f64>> = (0..accepted.len())
                .map(|j| rhs.col(j).iter().copied().collect())
                .collect();
            block = images.clone();
            for (q, w) in accepted.into_iter().zip(images) {
                krylov.push(q, w);
            }
        } else {
            block = Vec::new();
        }
        if krylov.q.len() < count && !exhausted {
            continue;
        }
        // Rayleigh-Ritz and explicit residuals of the wanted pairs.
        let ritz = krylov.ritz();
        let mut converged = true;
        let mut wanted = Vec::with_capacity(count);
        for (theta, y) in ritz.iter().take(count) {
            let x = Krylov::combine(&krylov.q, y);
            let mut r = Krylov::combine(&krylov.w, y);
            axpy(&mut r, -theta, &x);
            let res = dot_m(&lb.mass, &r, &r).sqrt();
            converged &= res <= TOLERANCE * theta.abs();
            wanted.push((*theta, x, r));
        }
        if converged || exhausted {
            if wanted.len() < count {
                return Err(CompareError::Eigen(format!(
                    "Krylov space exhausted at dimension {} before {count} eigenpairs",
                    krylov.q.len()
                )));
            }
            let mut pairs: Vec<(f64, Vec<f64>)> = wanted
                .into_iter()
                .map(|(theta, x, _)| (1.0 / theta - shift, x))
                .collect();
            pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
            let (values, vectors) = pairs.into_iter().unzip();
            return Ok(EigenPairs {
                values,
                vectors,
                solves,
            });
        }
        if krylov.q.len() + BLOCK > MAX_BASIS.max(count + 2 * BLOCK) {
            restarts += 1;
            if restarts > MAX_RESTARTS {
                return Err(CompareError::Eigen(format!(
                    "no convergence after {MAX_RESTARTS} restarts of a {MAX_BASIS}-vector Krylov basis"
                )));
            }
            // Thick restart: keep the best Ritz vectors (and their images); continue
            // the Krylov sequence from the residuals of the wanted pairs.
            let keep = (count + BLOCK).min(ritz.len());
            let q: Vec<Vec<f64>> = ritz[..keep]
                .iter()
                .map(|(_, y)| Krylov::combine(&krylov.q, y))
                .collect();
            let w: Vec<Vec<f64>> = ritz[..keep]
                .iter()
                .map(|(_, y)| Krylov::combine(&krylov.w, y))
                .collect();
            krylov.q.clear();
            krylov.w.clear();
            krylov.t.clear();
            for (q, w) in q.into_iter().zip(w) {
                krylov.push(q, w);
            }
            block = wanted
                .into_iter()
                .rev()
                .take(BLOCK)
                .map(|(_, _, r)| r)
                .collect();
        }
    }
}
