//! The Laplace equation between the two Dirichlet boundaries (METHOD.md §3
//! step 3), solved by conjugate gradients preconditioned with one geometric
//! multigrid V-cycle per iteration (MGCG: plain V-cycles lose much of their
//! speed at the staircase boundaries of an organ; CG recovers it).
//! Multigrid: vertex-centred coarsening (coarse node I = fine node 2I),
//! symmetric red-black over-relaxed Gauss-Seidel (SOR), full-weighting
//! restriction, trilinear prolongation, the 7-point stencil with weights
//! 1/spacing^2 (anisotropic spacing honoured), re-discretised on each level.
//!
//! Layout: the unknowns of a level are runs of consecutive domain nodes along
//! k (flat indexing, neighbours at fixed offsets, no per-node branching);
//! CG vectors that need no stencil are compact, in the same order. The
//! passes of one half V-cycle (smoothing sweeps, residual, restriction; or
//! prolongation, sweeps, dot product) run as one pipeline over the i-planes,
//! each stage one plane behind the previous one: it computes exactly what
//! the passes one after the other compute (a stage reads only planes its
//! predecessor has finished and its successor has not touched), but streams
//! the grid through the cache once instead of once per pass.

/// Node class on the fine grid.
pub const OUTSIDE: u8 = 0;
/// Unknown node (between S_e and the sphere).
pub const DOMAIN: u8 = 1;
/// Inner boundary S_e (h = 1).
pub const INNER: u8 = 2;

/// Consecutive unknowns along k: nodes p .. p + len of row (i, j), from k.
#[derive(Debug, Clone, Copy)]
struct Run {
    /// Flat index of the first node.
    p: u32,
    /// Number of nodes.
    len: u32,
    /// Compact index of the first node.
    t: u32,
    i: u16,
    j: u16,
    k: u16,
}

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
    /// Right-hand side, compact (in run order: only read at unknowns).
    f: Vec<f32>,
    /// Residual (0 off the domain: the restriction reads it there).
    r: Vec<f32>,
    /// Unknowns, in flat-index order.
    runs: Vec<Run>,
    /// Runs of plane i: plane[i] .. plane[i + 1].
    plane: Vec<u32>,
    /// Number of unknowns.
    nodes: usize,
    /// One row of scratch values.
    tmp: Vec<f32>,
}

/// The seven stencil slices of the run of `n` nodes from `p` in `u`:
/// centre, -i, +i, -j, +j, -k, +k (equal lengths, so that the loops over
/// them need no bounds checks and vectorise).
#[inline(always)]
fn stencil<T>(u: &[T], p: usize, n: usize, si: usize, sj: usize) -> [&[T]; 7] {
    [
        &u[p..p + n],
        &u[p - si..p - si + n],
        &u[p + si..p + si + n],
        &u[p - sj..p - sj + n],
        &u[p + sj..p + sj + n],
        &u[p - 1..p - 1 + n],
        &u[p + 1..p + 1 + n],
    ]
}

/// u on one run as the first (colour 0) half-sweep from u = 0 leaves it:
/// OMEGA f / diag at the colour-0 nodes, 0 at the others. Every level starts its
/// smoothing from u = 0, so this saves that sweep's stencil pass.
fn start_run(u: &mut [f32], f: &[f32], inv_diag: f32, run: &Run) {
    let (p, n, t) = (run.p as usize, run.len as usize, run.t as usize);
    let first = (run.i as usize + run.j as usize + run.k as usize) & 1;
    let (u, f) = (&mut u[p..p + n], &f[t..t + n]);
    u.fill(0.0);
    for x in (first..n).step_by(2) {
        u[x] = OMEGA * f[x] * inv_diag;
    }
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
            f: Vec::new(),
            r: vec![0.0; n],
            runs: Vec::new(),
            plane: vec![0; dims[0] + 1],
            nodes: 0,
            tmp: vec![0.0; dims[2]],
        }
    }

    /// Rebuilds the runs from `unknown(i, j, k)`, scanning rows k = 1 .. nz - 1.
    fn build_runs(&mut self, unknown: impl Fn(usize, usize, usize) -> bool) {
        self.runs.clear();
        let [nx, ny, nz] = self.dims;
        let mut t = 0u32;
        for i in 0..nx {
            self.plane[i] = self.runs.len() as u32;
            if i == 0 || i + 1 == nx {
                continue;
            }
            for j in 1..ny - 1 {
                let mut k = 1;
                while k < nz - 1 {
                    if !unknown(i, j, k) {
                        k += 1;
                        continue;
                    }
                    let k0 = k;
                    while k < nz - 1 && unknown(i, j, k) {
                        k += 1;
                    }
                    let len = (k - k0) as u32;
                    self.runs.push(Run {
                        p: (i * self.strides[0] + j * self.strides[1] + k0) as u32,
                        len,
                        t,
                        i: i as u16,
                        j: j as u16,
                        k: k0 as u16,
                    });
                    t += len;
                }
            }
        }
        self.plane[nx] = self.runs.len() as u32;
        self.nodes = t as usize;
        if self.f.capacity() < self.nodes {
            self.f = Vec::with_capacity(self.nodes);
        }
        self.f.resize(self.nodes, 0.0);
    }

    fn plane_runs(&self, i: usize) -> std::ops::Range<usize> {
        self.plane[i] as usize..self.plane[i + 1] as usize
    }

    /// Sets u and r to 0 at the unknowns (before the runs change, so that
    /// "0 off the domain" holds for the new ones without a full memset; f is
    /// only ever read at unknowns, after it is written).
    fn clear_unknowns(&mut self) {
        for run in &self.runs {
            let s = run.p as usize..(run.p + run.len) as usize;
            self.u[s.clone()].fill(0.0);
            self.r[s].fill(0.0);
        }
    }

    /// One red-black Gauss-Seidel half-sweep on plane i: the nodes of
    /// `colour` ((i + j + k) mod 2) from their neighbours of the other colour.
    /// The update is computed for the whole run (vectorised; it reads only
    /// the other colour at the nodes that keep it) and stored at every other node.
    fn gs_plane(&mut self, i: usize, colour: usize) {
        let [si, sj, _] = self.strides;
        let [w0, w1, w2] = self.w;
        let inv = self.inv_diag;
        for run in &self.runs[self.plane_runs(i)] {
            let (p, n, t) = (run.p as usize, run.len as usize, run.t as usize);
            let tmp = &mut self.tmp[..n];
            let [_, a, b, c, d, e, g] = stencil(&self.u, p, n, si, sj);
            let f = &self.f[t..t + n];
            for x in 0..n {
                tmp[x] =
                    (f[x] + (w0 * (a[x] + b[x]) + w1 * (c[x] + d[x]) + w2 * (e[x] + g[x]))) * inv;
            }
            let first = (colour ^ (run.i as usize + run.j as usize + run.k as usize)) & 1;
            let u = &mut self.u[p..p + n];
            for x in (first..n).step_by(2) {
                u[x] += OMEGA * (tmp[x] - u[x]);
            }
        }
    }

    /// r = f - A u on plane i.
    fn residual_plane(&mut self, i: usize) {
        let [si, sj, _] = self.strides;
        let [w0, w1, w2] = self.w;
        let diag = self.diag;
        for run in &self.runs[self.plane_runs(i)] {
            let (p, n, t) = (run.p as usize, run.len as usize, run.t as usize);
            let [c, a, b, d, e, g, h] = stencil(&self.u, p, n, si, sj);
            let f = &self.f[t..t + n];
            let r = &mut self.r[p..p + n];
            for x in 0..n {
                r[x] = f[x] + (w0 * (a[x] + b[x]) + w1 * (d[x] + e[x]) + w2 * (g[x] + h[x]))
                    - diag * c[x];
            }
        }
    }

    /// Symmetric whole-level sweeps for the coarsest level.
    fn smooth_all(&mut self, colours: [usize; 2]) {
        for c in colours {
            for i in 1..self.dims[0] - 1 {
                self.gs_plane(i, c);
            }
        }
    }
}

/// sum over x in 0..n of `term(x)` (which may also store per-node results),
/// accumulated in 4 interleaved partial sums: a single running sum is one
/// long chain of dependent additions (latency-bound, and it cannot vectorise).
#[inline(always)]
fn sum_of(n: usize, mut term: impl FnMut(usize) -> f64) -> f64 {
    let mut acc = [0.0f64; 4];
    let whole = n / 4 * 4;
    for x in (0..whole).step_by(4) {
        for (l, a) in acc.iter_mut().enumerate() {
            *a += term(x + l);
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for x in whole..n {
        s += term(x);
    }
    s
}

/// Runs `stage(s, plane)` for stages 0 .. n_stages over planes 0 .. n_planes,
/// stage s one plane behind stage s - 1.
fn pipeline(n_planes: usize, n_stages: usize, mut stage: impl FnMut(usize, usize)) {
    for step in 0..n_planes + n_stages - 1 {
        for s in 0..n_stages {
            if step >= s && step - s < n_planes {
                stage(s, step - s);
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
    /// CG residual and A dir, compact (in run order).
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

/// The coarse problem of a cold start, kept for the next one's buffers.
#[derive(Debug, Default)]
pub struct CoarseStart {
    mg: Multigrid,
    /// Node classes on the coarse grid.
    kind: Vec<u8>,
}

/// Relative residual to which a cold start solves the coarse problem.
/// Measured on the bladder bench (113³, 1 mm): 2 coarse CG cycles (1e-2),
/// then 3 fine cycles from a fine initial residual of 3.6e-2, where a start
/// from h = 0 takes 5; tighter coarse solves leave the fine cycles at 3 (what
/// remains is the coarse grid's cruder staircase of S_e), 1 coarse cycle
/// leaves 4.
const COARSE_START_TOLERANCE: f64 = 2e-2;
/// A coarse start is only a first guess: it stops here whatever its residual.
const COARSE_START_MAX_CYCLES: usize = 10;

/// Pre- and post-smoothing sweeps per level.
const SWEEPS: usize = 2;
/// Over-relaxation of the red-black sweeps (symmetric: the post-smoothing
/// runs the colours in reverse, so the V-cycle stays a CG preconditioner).
/// Measured, CG iterations to 5e-5 at 1.0 / 1.4: bladder cold 5 / 5 (final
/// residual 2.4e-5 / 7.5e-6), warm 4 / 3; ellipsoid 5 / 4; ellipsoid at
/// 1 x 1 x 2 mm 7 / 5, at 0.9 x 0.9 x 3 mm 11 / 9; ball 5 / 4. 1.6 was
/// worse again (warm 4).
const OMEGA: f32 = 1.4;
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
    /// keeps the fine h values (warm start) when the shape is unchanged.
    pub fn setup(
        &mut self,
        dims: [usize; 3],
        spacing: [f64; 3],
        kind: &[u8],
        coarse_levels: usize,
    ) {
        let same = self.levels.first().is_some_and(|l| l.dims == dims)
            && self.spacing == spacing
            && self.levels.len() == coarse_levels + 1
            && self.h.len() == kind.len()
            && self.dir.len() == kind.len();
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
            self.dir = vec![0.0; n];
            self.h = vec![0.0; n];
        } else {
            for run in &self.levels[0].runs {
                self.dir[run.p as usize..(run.p + run.len) as usize].fill(0.0);
            }
            for lev in &mut self.levels {
                lev.clear_unknowns();
            }
        }
        // Node I of level l is unknown iff fine node 2^l I is.
        let fs = self.levels[0].strides;
        for (l, lev) in self.levels.iter_mut().enumerate() {
            lev.build_runs(|i, j, k| kind[(i * fs[0] + j * fs[1] + k) << l] == DOMAIN);
        }
        // Boundary values (the domain keeps its warm-start values); branch-free.
        for (h, &k) in self.h.iter_mut().zip(kind) {
            let (inner, unknown) = (f64::from(k == INNER), f64::from(k == DOMAIN));
            *h = *h * unknown + inner;
        }
        // b = the residual of h = 0 on the domain: weights of S_e neighbours.
        let fine = &self.levels[0];
        let [si, sj, _] = fine.strides;
        let w = fine.w.map(|w| w as f64);
        let mut b2 = 0.0;
        for run in &fine.runs {
            let (p, n) = (run.p as usize, run.len as usize);
            let [_, a, b, c, d, e, g] = stencil(kind, p, n, si, sj);
            let inner = |s: &[u8], x: usize| f64::from(s[x] == INNER);
            b2 += sum_of(n, |x| {
                let bx = w[0] * (inner(a, x) + inner(b, x))
                    + w[1] * (inner(c, x) + inner(d, x))
                    + w[2] * (inner(e, x) + inner(g, x));
                bx * bx
            });
        }
        self.b_norm = b2.sqrt();
        // Fully written before they are read.
        for v in [&mut self.res, &mut self.adir] {
            if v.capacity() < fine.nodes {
                *v = Vec::with_capacity(fine.nodes);
            }
            v.resize(fine.nodes, 0.0);
        }
    }

    /// The fine-level field (h), C order.
    pub fn solution(&self) -> &[f64] {
        &self.h
    }

    /// Mutable fine-level field, for warm starts (boundary values are reset by
    /// `setup`; a field taken out entirely makes `setup` allocate a new one).
    pub fn solution_mut(&mut self) -> &mut Vec<f64> {
        &mut self.h
    }

    /// Takes the CG direction buffer out (grid-sized, 0 off the domain after
    /// a solve): a one-shot solve's L0 needs such an array and this one's
    /// pages are already faulted in. `setup` allocates a new one.
    pub fn take_direction(&mut self) -> Vec<f64> {
        std::mem::take(&mut self.dir)
    }

    /// Sets every fine domain node of h to `value` (cold start).
    pub fn reset_domain(&mut self, value: f64) {
        for run in &self.levels[0].runs {
            self.h[run.p as usize..(run.p + run.len) as usize].fill(value);
        }
    }

    /// Cold start: h at the unknowns from the same problem solved on the
    /// grid of every other node (coarse node I = fine node 2I, node classes by
    /// injection) to [`COARSE_START_TOLERANCE`], interpolated trilinearly.
    /// The smooth part of the error, which costs a cold start from h = 0 its
    /// extra cycles, is then gone. Returns the coarse CG iterations (0, and
    /// h = 0, on a grid too small to coarsen). `setup` must have run.
    pub fn start_from_coarse(&mut self, kind: &[u8], start: &mut CoarseStart) -> usize {
        if self.levels.len() < 2 {
            self.reset_domain(0.0);
            return 0;
        }
        let fine = &self.levels[0];
        let cd = self.levels[1].dims;
        let fs = fine.strides;
        start.kind.clear();
        start.kind.reserve(cd[0] * cd[1] * cd[2]);
        for i in 0..cd[0] {
            for j in 0..cd[1] {
                let row = 2 * (i * fs[0] + j * fs[1]);
                start.kind.extend((0..cd[2]).map(|k| kind[row + 2 * k]));
            }
        }
        let coarse = &mut start.mg;
        let spacing = self.spacing.map(|s| 2.0 * s);
        coarse.setup(cd, spacing, &start.kind, self.levels.len() - 2);
        coarse.reset_domain(0.0);
        let cycles = coarse
            .solve(COARSE_START_TOLERANCE, COARSE_START_MAX_CYCLES)
            .cycles;
        // Trilinear weights: an even fine index sits on a coarse node, an odd
        // one halfway between two (the boundary values 1 and 0 included).
        let ch = &coarse.h;
        let (ci, cj) = (cd[1] * cd[2], cd[2]);
        let pair = |x: usize| (x / 2, x / 2 + (x & 1));
        for run in &fine.runs {
            let ((ia, ib), (ja, jb)) = (pair(run.i as usize), pair(run.j as usize));
            let rows = [
                ia * ci + ja * cj,
                ia * ci + jb * cj,
                ib * ci + ja * cj,
                ib * ci + jb * cj,
            ];
            let (p, k0) = (run.p as usize, run.k as usize);
            for (x, h) in self.h[p..p + run.len as usize].iter_mut().enumerate() {
                let (ka, kb) = pair(k0 + x);
                *h = 0.125 * rows.iter().map(|&r| ch[r + ka] + ch[r + kb]).sum::<f64>();
            }
        }
        cycles
    }

    /// res = b - A h (b enters through the boundary values held in h); returns |res|^2.
    fn residual_of_h(&mut self) -> f64 {
        let fine = &self.levels[0];
        let [si, sj, _] = fine.strides;
        let w = fine.w.map(|w| w as f64);
        let diag = fine.diag as f64;
        let mut ss = 0.0;
        for run in &fine.runs {
            let (p, n, t) = (run.p as usize, run.len as usize, run.t as usize);
            let [c, a, b, d, e, g, h] = stencil(&self.h, p, n, si, sj);
            let res = &mut self.res[t..t + n];
            ss += sum_of(n, |x| {
                let r = w[0] * (a[x] + b[x]) + w[1] * (d[x] + e[x]) + w[2] * (g[x] + h[x])
                    - diag * c[x];
                res[x] = r;
                r * r
            });
        }
        ss
    }

    /// Preconditioner z = M res: one V-cycle on A z = res from z = 0; z is
    /// levels[0].u. Returns res . z.
    fn precondition(&mut self) -> f64 {
        self.descend(0);
        self.ascend(0)
    }

    /// Down-leg of the V-cycle at level l (and below): for level 0 first
    /// f = res, u = 0; then the pre-smoothing sweeps, the residual and its
    /// restriction to level l + 1 as one plane pipeline; then level l + 1.
    fn descend(&mut self, l: usize) {
        if l + 1 == self.levels.len() {
            let lev = &mut self.levels[l];
            for s in 0..COARSE_SWEEPS / 2 {
                let order = if s % 2 == 0 { [0, 1] } else { [1, 0] };
                lev.smooth_all(order);
                lev.smooth_all([order[1], order[0]]);
            }
            return;
        }
        let init = usize::from(l == 0);
        // The first half-sweep is done by `start_run` (here, or in the
        // restriction that wrote this level's f).
        let n_sweeps = 2 * SWEEPS - 1;
        let (lower, upper) = self.levels.split_at_mut(l + 1);
        let (lev, coarse) = (&mut lower[l], &mut upper[0]);
        let res = &self.res;
        pipeline(lev.dims[0], init + n_sweeps + 1, |s, i| {
            if s < init {
                for run in &lev.runs[lev.plane_runs(i)] {
                    let (n, t) = (run.len as usize, run.t as usize);
                    for (f, &r) in lev.f[t..t + n].iter_mut().zip(&res[t..t + n]) {
                        *f = r as f32;
                    }
                    start_run(&mut lev.u, &lev.f, lev.inv_diag, run);
                }
            } else if s < init + n_sweeps {
                lev.gs_plane(i, (s - init + 1) % 2);
            } else {
                lev.residual_plane(i);
                if i % 2 == 1 {
                    restrict_plane(lev, coarse, (i - 1) / 2);
                }
            }
        });
        self.descend(l + 1);
    }

    /// Up-leg of the V-cycle at level l (and above): prolongation of level
    /// l + 1's correction, the post-smoothing sweeps (colours in the reverse
    /// order, so that the V-cycle is symmetric, as CG needs) and, on level 0,
    /// res . z, as one plane pipeline. Returns res . z (0 above level 0).
    fn ascend(&mut self, l: usize) -> f64 {
        if l + 1 == self.levels.len() {
            return 0.0;
        }
        self.ascend(l + 1);
        let dot = usize::from(l == 0);
        let n_sweeps = 2 * SWEEPS;
        let (lower, upper) = self.levels.split_at_mut(l + 1);
        let (lev, coarse) = (&mut lower[l], &upper[0]);
        let res = &self.res;
        let mut rz = 0.0;
        pipeline(lev.dims[0], 1 + n_sweeps + dot, |s, i| {
            if s == 0 {
                prolong_plane(coarse, lev, i);
            } else if s <= n_sweeps {
                lev.gs_plane(i, s % 2);
            } else {
                for run in &lev.runs[lev.plane_runs(i)] {
                    let (p, n, t) = (run.p as usize, run.len as usize, run.t as usize);
                    let (z, r) = (&lev.u[p..p + n], &res[t..t + n]);
                    rz += sum_of(n, |x| z[x] as f64 * r[x]);
                }
            }
        });
        rz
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
        let mut rz = self.precondition();
        let mut beta = 0.0;
        // The step h += alpha dir of the previous iteration, applied when dir
        // is next read (one pass over dir instead of two).
        let mut pending = 0.0;
        while it < max_iter {
            it += 1;
            // h += pending dir and dir = z + beta dir, then adir = A dir one
            // plane behind (dir is 0 off the domain: homogeneous boundaries).
            let fine = &self.levels[0];
            let [si, sj, _] = fine.strides;
            let w = fine.w.map(|w| w as f64);
            let diag = fine.diag as f64;
            let (h, dir, adir) = (&mut self.h, &mut self.dir, &mut self.adir);
            let mut pq = 0.0;
            pipeline(fine.dims[0], 2, |s, i| {
                for run in &fine.runs[fine.plane_runs(i)] {
                    let (p, n, t) = (run.p as usize, run.len as usize, run.t as usize);
                    if s == 0 {
                        let (h, dir, z) = (&mut h[p..p + n], &mut dir[p..p + n], &fine.u[p..p + n]);
                        for x in 0..n {
                            h[x] += pending * dir[x];
                            dir[x] = z[x] as f64 + beta * dir[x];
                        }
                    } else {
                        let [c, a, b, d, e, g, h] = stencil(dir, p, n, si, sj);
                        let ad = &mut adir[t..t + n];
                        pq += sum_of(n, |x| {
                            let q = diag * c[x]
                                - (w[0] * (a[x] + b[x])
                                    + w[1] * (d[x] + e[x])
                                    + w[2] * (g[x] + h[x]));
                            ad[x] = q;
                            c[x] * q
                        });
                    }
                }
            });
            pending = 0.0;
            // A non-positive (or NaN) curvature p.Ap: nothing left to reduce.
            if pq.is_nan() || pq <= 0.0 {
                break;
            }
            let alpha = rz / pq;
            pending = alpha;
            let n = fine.nodes;
            let (res, ad) = (&mut self.res[..n], &self.adir[..n]);
            rr = sum_of(n, |x| {
                res[x] -= alpha * ad[x];
                res[x] * res[x]
            });
            if rel(rr, b) <= tol {
                break;
            }
            let rz_new = self.precondition();
            beta = rz_new / rz;
            rz = rz_new;
        }
        if pending != 0.0 {
            for run in &self.levels[0].runs {
                let (p, n) = (run.p as usize, run.len as usize);
                for (h, &d) in self.h[p..p + n].iter_mut().zip(&self.dir[p..p + n]) {
                    *h += pending * d;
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
}

/// Coarse plane I: f = full weighting of the fine residual at the unknowns,
/// u = its first half-sweep from 0 (needs the fine residual of planes 2I - 1 .. 2I + 1).
fn restrict_plane(f: &Level, c: &mut Level, ci: usize) {
    let [si, sj, sk] = f.strides;
    let r = &f.r;
    let line = |q: usize| 0.5 * r[q] + 0.25 * (r[q - sk] + r[q + sk]);
    let plane = |q: usize| 0.5 * line(q) + 0.25 * (line(q - sj) + line(q + sj));
    for run in &c.runs[c.plane_runs(ci)] {
        let (n, ct) = (run.len as usize, run.t as usize);
        let fp0 = 2 * (run.i as usize * si + run.j as usize * sj + run.k as usize * sk);
        for (x, f) in c.f[ct..ct + n].iter_mut().enumerate() {
            let fp = fp0 + 2 * x;
            *f = 0.5 * plane(fp) + 0.25 * (plane(fp - si) + plane(fp + si));
        }
        start_run(&mut c.u, &c.f, c.inv_diag, run);
    }
}

/// Fine plane i: u += trilinear interpolation of the coarse correction at
/// the unknowns (per run: the weighted coarse rows summed into one coarse
/// line, then interpolated along k).
fn prolong_plane(c: &Level, f: &mut Level, i: usize) {
    let [ci, cj, _] = c.strides;
    // Coarse indices and weights of a fine index along one axis.
    let axis = |x: usize| -> ([usize; 2], [f32; 2]) {
        if x.is_multiple_of(2) {
            ([x / 2, x / 2], [1.0, 0.0])
        } else {
            ([x / 2, x / 2 + 1], [0.5, 0.5])
        }
    };
    let (ia, iw) = axis(i);
    for run in &f.runs[f.plane_runs(i)] {
        let (ja, jw) = axis(run.j as usize);
        let (p, n, k0) = (run.p as usize, run.len as usize, run.k as usize);
        // Coarse k from k0 / 2 to (k0 + n) / 2 inclusive.
        let (kc0, m) = (k0 / 2, (k0 + n) / 2 - k0 / 2 + 1);
        let line = &mut f.tmp[..m];
        line.fill(0.0);
        for (a, &wa) in ia.iter().zip(&iw) {
            for (b, &wb) in ja.iter().zip(&jw) {
                let w = wa * wb;
                if w == 0.0 {
                    continue;
                }
                let row = &c.u[a * ci + b * cj + kc0..a * ci + b * cj + kc0 + m];
                for (l, &v) in line.iter_mut().zip(row) {
                    *l += w * v;
                }
            }
        }
        let u = &mut f.u[p..p + n];
        for (x, u) in u.iter_mut().enumerate() {
            let k = k0 + x;
            let y = k / 2 - kc0;
            *u += if k.is_multiple_of(2) {
                line[y]
            } else {
                0.5 * (line[y] + line[y + 1])
            };
        }
    }
}
