//! The Laplace equation between the two Dirichlet boundaries (METHOD.md §3
//! step 3), solved by conjugate gradients preconditioned with one geometric
//! multigrid V-cycle per iteration (MGCG: plain V-cycles lose much of their
//! speed at the staircase boundaries of an organ; CG recovers it).
//! Multigrid: vertex-centred coarsening (coarse node I = fine node 2I),
//! symmetric red-black Gauss-Seidel over explicit lists of domain nodes (work
//! is restricted to the domain), full-weighting restriction, trilinear
//! prolongation, the 7-point stencil with weights 1/spacing^2 (anisotropic
//! spacing honoured), re-discretised on each level.

/// Node class on the fine grid.
pub const OUTSIDE: u8 = 0;
/// Unknown node (between S_e and the sphere).
pub const DOMAIN: u8 = 1;
/// Inner boundary S_e (h = 1).
pub const INNER: u8 = 2;

/// One level of the hierarchy.
#[derive(Debug, Default)]
struct Level {
    dims: [usize; 3],
    /// Flat-index strides along i, j, k (C order).
    strides: [usize; 3],
    /// Stencil weights 1 / spacing_a^2 on this level.
    w: [f32; 3],
    inv_diag: f32,
    diag: f32,
    /// The preconditioner's correction (f32 halves the memory traffic; a
    /// preconditioner needs no more precision, CG itself runs in f64).
    u: Vec<f32>,
    /// Right-hand side.
    f: Vec<f32>,
    /// Residual (0 outside the domain).
    r: Vec<f32>,
    /// Domain nodes by colour (i + j + k even / odd).
    colour: [Vec<u32>; 2],
    /// Their (i, j, k), for the prolongation.
    coords: [Vec<[u16; 3]>; 2],
}

impl Level {
    fn new(dims: [usize; 3], spacing: [f64; 3]) -> Level {
        let n = dims[0] * dims[1] * dims[2];
        let w = [
            (1.0 / (spacing[0] * spacing[0])) as f32,
            (1.0 / (spacing[1] * spacing[1])) as f32,
            (1.0 / (spacing[2] * spacing[2])) as f32,
        ];
        let diag = 2.0 * (w[0] + w[1] + w[2]);
        Level {
            dims,
            strides: [dims[1] * dims[2], dims[2], 1],
            w,
            inv_diag: 1.0 / diag,
            diag,
            u: vec![0.0; n],
            f: vec![0.0; n],
            r: vec![0.0; n],
            colour: [Vec::new(), Vec::new()],
            coords: [Vec::new(), Vec::new()],
        }
    }

    #[inline(always)]
    fn neighbour_sum(&self, u: &[f32], p: usize) -> f32 {
        let [si, sj, sk] = self.strides;
        self.w[0] * (u[p - si] + u[p + si])
            + self.w[1] * (u[p - sj] + u[p + sj])
            + self.w[2] * (u[p - sk] + u[p + sk])
    }

    /// The same stencil sum on an f64 field (the CG vectors).
    #[inline(always)]
    fn neighbour_sum64(&self, u: &[f64], p: usize) -> f64 {
        let [si, sj, sk] = self.strides;
        self.w[0] as f64 * (u[p - si] + u[p + si])
            + self.w[1] as f64 * (u[p - sj] + u[p + sj])
            + self.w[2] as f64 * (u[p - sk] + u[p + sk])
    }

    /// Red-black Gauss-Seidel sweeps on A u = f; `reverse` visits black
    /// first (the post-smoother, so that the V-cycle is symmetric, as CG needs).
    fn smooth(&mut self, sweeps: usize, reverse: bool) {
        let mut u = std::mem::take(&mut self.u);
        for _ in 0..sweeps {
            for c in 0..2 {
                let c = if reverse { 1 - c } else { c };
                for &p in &self.colour[c] {
                    let p = p as usize;
                    u[p] = (self.f[p] + self.neighbour_sum(&u, p)) * self.inv_diag;
                }
            }
        }
        self.u = u;
    }

    /// r = f - A u on the domain.
    fn residual(&mut self) {
        for c in 0..2 {
            for &p in &self.colour[c] {
                let p = p as usize;
                self.r[p] = self.f[p] + self.neighbour_sum(&self.u, p) - self.diag * self.u[p];
            }
        }
    }
}

/// Multigrid hierarchy for one solver grid; buffers are reused while the
/// grid shape and spacing stay the same.
#[derive(Debug, Default)]
pub struct Multigrid {
    /// Level 0 holds the fine correction equation; 1.. the coarse ones.
    levels: Vec<Level>,
    spacing: [f64; 3],
    /// Norm of the residual of h = 0 (the boundary term), for relative residuals.
    b_norm: f64,
    /// The solution h on the fine grid, boundary values included.
    h: Vec<f64>,
    /// CG search direction on the grid (0 off the domain).
    dir: Vec<f64>,
    /// CG residual and A dir, compact: entry t is the t-th fine domain node
    /// (red list, then black list), so these passes stream sequentially.
    res: Vec<f64>,
    adir: Vec<f64>,
}

/// Outcome of a solve.
#[derive(Debug, Clone, Copy)]
pub struct SolveReport {
    /// CG iterations run (one V-cycle each).
    pub cycles: usize,
    /// Final relative residual |b - A h| / |b|.
    pub residual: f64,
    /// Relative residual before the first cycle (1 for a cold start).
    pub initial_residual: f64,
}

/// Pre- and post-smoothing sweeps per level.
const SWEEPS: usize = 2;
/// Sweeps on the coarsest level (a few hundred unknowns at most).
const COARSE_SWEEPS: usize = 40;

/// Number of coarse levels that fit `dims` (each dim - 1 divisible by 2^levels,
/// coarsest dims >= 3), capped at `max`.
pub fn levels_for(dims: [usize; 3], max: usize) -> usize {
    let mut l = 0;
    while l < max
        && dims
            .iter()
            .all(|&n| (n - 1) % (1 << (l + 1)) == 0 && (n - 1) >> (l + 1) >= 2)
    {
        l += 1;
    }
    l
}

impl Multigrid {
    /// Prepares levels for `kind` (fine node classes) on a grid of `dims`;
    /// keeps the fine `u` values (warm start) when the shape is unchanged.
    pub fn setup(
        &mut self,
        dims: [usize; 3],
        spacing: [f64; 3],
        kind: &[u8],
        coarse_levels: usize,
    ) {
        let same = self.levels.first().is_some_and(|l| l.dims == dims)
            && self.spacing == spacing
            && self.levels.len() == coarse_levels + 1;
        if !same {
            self.levels.clear();
            let mut d = dims;
            let mut s = spacing;
            for _ in 0..=coarse_levels {
                self.levels.push(Level::new(d, s));
                d = [(d[0] - 1) / 2 + 1, (d[1] - 1) / 2 + 1, (d[2] - 1) / 2 + 1];
                s = [2.0 * s[0], 2.0 * s[1], 2.0 * s[2]];
            }
            self.spacing = spacing;
            let n = dims[0] * dims[1] * dims[2];
            self.dir.clear();
            self.dir.resize(n, 0.0);
            self.h.resize(n, 0.0);
        } else {
            // Work arrays are written only at domain nodes, so zeroing the
            // previous domain restores "0 off the domain" without a full memset.
            for (l, lev) in self.levels.iter_mut().enumerate() {
                for c in 0..2 {
                    for &p in &lev.colour[c] {
                        let p = p as usize;
                        lev.u[p] = 0.0;
                        lev.f[p] = 0.0;
                        lev.r[p] = 0.0;
                        if l == 0 {
                            self.dir[p] = 0.0;
                        }
                    }
                }
            }
        }
        // Fine lists.
        let fine = &mut self.levels[0];
        for c in 0..2 {
            fine.colour[c].clear();
            fine.coords[c].clear();
        }
        let [nx, ny, nz] = dims;
        for i in 0..nx {
            for j in 0..ny {
                let base = (i * ny + j) * nz;
                for (k, &kd) in kind[base..base + nz].iter().enumerate() {
                    if kd == DOMAIN {
                        let c = (i + j + k) & 1;
                        fine.colour[c].push((base + k) as u32);
                        fine.coords[c].push([i as u16, j as u16, k as u16]);
                    }
                }
            }
        }
        // Coarse lists: node I of level l is unknown iff fine node 2I of level
        // l-1 is, i.e. iff fine node 2^l I of level 0 is.
        let fs = self.levels[0].strides;
        for l in 1..self.levels.len() {
            let c = &mut self.levels[l];
            for col in 0..2 {
                c.colour[col].clear();
                c.coords[col].clear();
            }
            let [cx, cy, cz] = c.dims;
            for i in 1..cx - 1 {
                for j in 1..cy - 1 {
                    for k in 1..cz - 1 {
                        let fp = (i * fs[0] + j * fs[1] + k) << l;
                        if kind[fp] == DOMAIN {
                            let col = (i + j + k) & 1;
                            c.colour[col].push((i * c.strides[0] + j * c.strides[1] + k) as u32);
                            c.coords[col].push([i as u16, j as u16, k as u16]);
                        }
                    }
                }
            }
        }
        let fine = &mut self.levels[0];
        // Boundary values; b = the residual of h = 0 on the domain.
        let mut b2 = 0.0;
        for (p, &k) in kind.iter().enumerate() {
            match k {
                INNER => self.h[p] = 1.0,
                OUTSIDE => self.h[p] = 0.0,
                _ => {}
            }
        }
        let [si, sj, sk] = fine.strides;
        for c in 0..2 {
            for &p in &fine.colour[c] {
                let p = p as usize;
                let mut b = 0.0;
                for (a, s) in [si, sj, sk].into_iter().enumerate() {
                    if kind[p - s] == INNER {
                        b += fine.w[a] as f64;
                    }
                    if kind[p + s] == INNER {
                        b += fine.w[a] as f64;
                    }
                }
                b2 += b * b;
            }
        }
        self.b_norm = b2.sqrt();
    }

    /// The fine-level field (h), C order.
    pub fn solution(&self) -> &[f64] {
        &self.h
    }

    /// Mutable fine-level field, for warm starts (boundary values are reset by `setup`).
    pub fn solution_mut(&mut self) -> &mut Vec<f64> {
        &mut self.h
    }

    /// Sets every fine domain node of h to `value` (cold start).
    pub fn reset_domain(&mut self, value: f64) {
        let fine = &self.levels[0];
        for c in 0..2 {
            for &p in &fine.colour[c] {
                self.h[p as usize] = value;
            }
        }
    }

    /// The fine domain nodes in compact order: (t, flat index).
    fn fine_nodes(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        let f = &self.levels[0];
        f.colour[0]
            .iter()
            .chain(&f.colour[1])
            .map(|&p| p as usize)
            .enumerate()
    }

    /// res . z (z = levels[0].u, the preconditioned residual).
    fn res_dot_z(&self) -> f64 {
        let u = &self.levels[0].u;
        self.fine_nodes()
            .map(|(t, p)| self.res[t] * u[p] as f64)
            .sum()
    }

    /// res = b - A h (b enters through the boundary values held in h); returns |res|^2.
    fn residual_of_h(&mut self) -> f64 {
        let fine = &self.levels[0];
        let n = fine.colour[0].len() + fine.colour[1].len();
        self.res.resize(n, 0.0);
        let mut ss = 0.0;
        for (t, &p) in fine.colour[0].iter().chain(&fine.colour[1]).enumerate() {
            let p = p as usize;
            let r = fine.neighbour_sum64(&self.h, p) - fine.diag as f64 * self.h[p];
            self.res[t] = r;
            ss += r * r;
        }
        ss
    }

    /// Preconditioner z = M res: one V-cycle on A z = res from z = 0; z is levels[0].u.
    fn precondition(&mut self) {
        let fine = &mut self.levels[0];
        for (t, &p) in fine.colour[0].iter().chain(&fine.colour[1]).enumerate() {
            let p = p as usize;
            fine.f[p] = self.res[t] as f32;
            fine.u[p] = 0.0;
        }
        self.v_cycle(0);
    }

    /// Preconditioned CG until the relative residual is below `tol` or
    /// `max_iter` iterations ran, starting from the current h.
    pub fn solve(&mut self, tol: f64, max_iter: usize) -> SolveReport {
        let rel = |ss: f64, b: f64| if b > 0.0 { ss.sqrt() / b } else { 0.0 };
        let b = self.b_norm;
        let mut rr = self.residual_of_h();
        let initial = rel(rr, b);
        let mut it = 0;
        if initial <= tol {
            return SolveReport {
                cycles: 0,
                residual: initial,
                initial_residual: initial,
            };
        }
        self.precondition();
        let mut rz = self.res_dot_z();
        self.adir.resize(self.res.len(), 0.0);
        {
            let z = &self.levels[0].u;
            for c in 0..2 {
                for &p in &self.levels[0].colour[c] {
                    self.dir[p as usize] = z[p as usize] as f64;
                }
            }
        }
        while it < max_iter {
            it += 1;
            // adir = A dir (dir is 0 off the domain: homogeneous boundaries).
            let fine = &self.levels[0];
            let mut pq = 0.0;
            for (t, &p) in fine.colour[0].iter().chain(&fine.colour[1]).enumerate() {
                let p = p as usize;
                let q = fine.diag as f64 * self.dir[p] - fine.neighbour_sum64(&self.dir, p);
                self.adir[t] = q;
                pq += self.dir[p] * q;
            }
            // A non-positive (or NaN) curvature p.Ap: nothing left to reduce.
            if pq.is_nan() || pq <= 0.0 {
                break;
            }
            let alpha = rz / pq;
            rr = 0.0;
            for (t, &p) in fine.colour[0].iter().chain(&fine.colour[1]).enumerate() {
                let p = p as usize;
                self.h[p] += alpha * self.dir[p];
                self.res[t] -= alpha * self.adir[t];
                rr += self.res[t] * self.res[t];
            }
            if rel(rr, b) <= tol {
                break;
            }
            self.precondition();
            let rz_new = self.res_dot_z();
            let beta = rz_new / rz;
            rz = rz_new;
            let fine = &self.levels[0];
            for c in 0..2 {
                for &p in &fine.colour[c] {
                    let p = p as usize;
                    self.dir[p] = fine.u[p] as f64 + beta * self.dir[p];
                }
            }
        }
        // The recursively updated residual drifts from the true one by
        // rounding only; report the true one.
        let rr = self.residual_of_h();
        SolveReport {
            cycles: it,
            residual: rel(rr, b),
            initial_residual: initial,
        }
    }

    fn v_cycle(&mut self, l: usize) {
        if l + 1 == self.levels.len() {
            for s in 0..COARSE_SWEEPS / 2 {
                self.levels[l].smooth(1, s % 2 == 1);
                self.levels[l].smooth(1, s % 2 == 0);
            }
            return;
        }
        self.levels[l].smooth(SWEEPS, false);
        self.levels[l].residual();
        self.restrict(l);
        self.v_cycle(l + 1);
        self.prolong_add(l);
        self.levels[l].smooth(SWEEPS, true);
    }

    /// f_{l+1} = full weighting of r_l at the coarse unknowns; u_{l+1} = 0.
    fn restrict(&mut self, l: usize) {
        let (lower, upper) = self.levels.split_at_mut(l + 1);
        let f = &lower[l];
        let c = &mut upper[0];
        let [si, sj, sk] = f.strides;
        for col in 0..2 {
            for (&cp, &[i, j, k]) in c.colour[col].iter().zip(&c.coords[col]) {
                let cp = cp as usize;
                let (i, j, k) = (i as usize, j as usize, k as usize);
                let fp = 2 * i * si + 2 * j * sj + 2 * k * sk;
                let r = &f.r;
                let line = |q: usize| 0.5 * r[q] + 0.25 * (r[q - sk] + r[q + sk]);
                let plane = |q: usize| 0.5 * line(q) + 0.25 * (line(q - sj) + line(q + sj));
                c.f[cp] = 0.5 * plane(fp) + 0.25 * (plane(fp - si) + plane(fp + si));
                c.u[cp] = 0.0;
            }
        }
    }

    /// u_l += trilinear interpolation of u_{l+1} at the fine unknowns.
    fn prolong_add(&mut self, l: usize) {
        let (lower, upper) = self.levels.split_at_mut(l + 1);
        let f = &mut lower[l];
        let c = &upper[0];
        let [ci, cj, _] = c.strides;
        for col in 0..2 {
            for (&p, &[i, j, k]) in f.colour[col].iter().zip(&f.coords[col]) {
                let p = p as usize;
                let (i, j, k) = (i as usize, j as usize, k as usize);
                let axis = |x: usize| -> ([usize; 2], [f32; 2], usize) {
                    if x.is_multiple_of(2) {
                        ([x / 2, x / 2], [1.0, 0.0], 1)
                    } else {
                        ([x / 2, x / 2 + 1], [0.5, 0.5], 2)
                    }
                };
                let (ia, iw, ni) = axis(i);
                let (ja, jw, nj) = axis(j);
                let (ka, kw, nk) = axis(k);
                let mut e = 0.0;
                for a in 0..ni {
                    for b in 0..nj {
                        let base = ia[a] * ci + ja[b] * cj;
                        let wab = iw[a] * jw[b];
                        for d in 0..nk {
                            e += wab * kw[d] * c.u[base + ka[d]];
                        }
                    }
                }
                f.u[p] += e;
            }
        }
    }
}
