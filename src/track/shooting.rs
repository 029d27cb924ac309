//! Geodesic shooting of control points and momenta (Hamiltonian equations)
//! with the explicit midpoint RK2 scheme, the points flowed in the same
//! system, and the exact reverse-mode gradient of the discrete scheme.
//!
//! State y = (q, mu, x): dq/ds = K(q, q) mu, dmu/ds = -1/2 grad_q(mu^T K mu),
//! dx/ds = K(x, q) mu, with K(a, b) = exp(-|a - b|^2 / sigma^2) (METHOD.md §2).
//! One step: y_m = y + h/2 f(y), y' = y + h f(y_m), h = 1 / (timepoints - 1).
//!
//! The kernel sums are the hot loop: structure-of-arrays, blocks of `L` lanes
//! (padded with inert control points far away, zero momentum), a branch-free
//! exp, compiled for AVX-512/AVX2+FMA when the CPU has them. The Gaussian is
//! not truncated: at this size (a few hundred points within ~8 sigma) a
//! cutoff would skip few pairs and make the cost non-smooth.

use super::kernel::{exp_neg, L};
use crate::Vec3;

/// Position of the padding control points (K to any real point underflows to 0).
const FAR: f64 = 1e6;

/// Three coordinate arrays (structure of arrays).
#[derive(Debug, Clone, Default)]
pub(crate) struct Soa {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub z: Vec<f64>,
}

impl Soa {
    fn resize(&mut self, n: usize) {
        for c in [&mut self.x, &mut self.y, &mut self.z] {
            c.resize(n, 0.0);
        }
    }

    fn fill(&mut self, v: f64) {
        for c in [&mut self.x, &mut self.y, &mut self.z] {
            c.iter_mut().for_each(|e| *e = v);
        }
    }

    fn set(&mut self, i: usize, v: Vec3) {
        (self.x[i], self.y[i], self.z[i]) = (v.x, v.y, v.z);
    }

    /// Element i.
    pub fn get(&self, i: usize) -> Vec3 {
        Vec3::new(self.x[i], self.y[i], self.z[i])
    }

    /// self = a + t b
    fn axpy_from(&mut self, a: &Soa, t: f64, b: &Soa) {
        for (o, (u, v)) in [
            (&mut self.x, (&a.x, &b.x)),
            (&mut self.y, (&a.y, &b.y)),
            (&mut self.z, (&a.z, &b.z)),
        ] {
            for (o, (u, v)) in o.iter_mut().zip(u.iter().zip(v)) {
                *o = u + t * v;
            }
        }
    }
}

/// One state of the shooting system (control points padded to a multiple of L).
#[derive(Debug, Clone, Default)]
pub(crate) struct State {
    /// Control points.
    pub q: Soa,
    /// Momenta.
    pub mu: Soa,
    /// Flowed points.
    pub x: Soa,
}

impl State {
    fn resize(&mut self, n: usize, m: usize) {
        self.q.resize(n);
        self.mu.resize(n);
        self.x.resize(m);
    }

    fn fill_zero(&mut self) {
        self.q.fill(0.0);
        self.mu.fill(0.0);
        self.x.fill(0.0);
    }

    fn axpy_from(&mut self, a: &State, t: f64, b: &State) {
        self.q.axpy_from(&a.q, t, &b.q);
        self.mu.axpy_from(&a.mu, t, &b.mu);
        self.x.axpy_from(&a.x, t, &b.x);
    }

    fn add_from(&mut self, b: &State) {
        for (o, v) in [
            (&mut self.q.x, &b.q.x),
            (&mut self.q.y, &b.q.y),
            (&mut self.q.z, &b.q.z),
            (&mut self.mu.x, &b.mu.x),
            (&mut self.mu.y, &b.mu.y),
            (&mut self.mu.z, &b.mu.z),
            (&mut self.x.x, &b.x.x),
            (&mut self.x.y, &b.x.y),
            (&mut self.x.z, &b.x.z),
        ] {
            o.iter_mut().zip(v).for_each(|(o, v)| *o += v);
        }
    }
}

/// Scratch rows of one pass over the control points (length n each).
#[derive(Debug, Clone, Default)]
pub(crate) struct Rows {
    d: [Vec<f64>; 3],
    k: Vec<f64>,
    c: Vec<f64>,
    e: Vec<f64>,
    g: [Vec<f64>; 3],
}

impl Rows {
    fn resize(&mut self, n: usize) {
        for v in self.d.iter_mut().chain(self.g.iter_mut()) {
            v.resize(n, 0.0);
        }
        for v in [&mut self.k, &mut self.c, &mut self.e] {
            v.resize(n, 0.0);
        }
    }
}

/// sum a_j b_j with 8 independent accumulators (vectorises; fixed order).
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let (ca, cb) = (a.chunks_exact(L), b.chunks_exact(L));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    let mut acc = [0.0; L];
    for (x, y) in ca.zip(cb) {
        for l in 0..L {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f64>() + ra.iter().zip(rb).map(|(x, y)| x * y).sum::<f64>()
}

/// sum a_j.
#[inline(always)]
fn total(a: &[f64]) -> f64 {
    let c = a.chunks_exact(L);
    let r = c.remainder();
    let mut acc = [0.0; L];
    for x in c {
        for l in 0..L {
            acc[l] += x[l];
        }
    }
    acc.iter().sum::<f64>() + r.iter().sum::<f64>()
}

/// y_j += s x_j.
#[inline(always)]
fn axpy(y: &mut [f64], s: f64, x: &[f64]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += s * x;
    }
}

/// Differences d = p - q_j and kernel values k_j over the rows `range` of q.
#[inline(always)]
fn kernel_row(p: [f64; 3], q: &Soa, lo: usize, inv: f64, rows: &mut Rows) -> usize {
    let m = q.x.len() - lo;
    let [dx, dy, dz] = &mut rows.d;
    let (dx, dy, dz, k) = (&mut dx[..m], &mut dy[..m], &mut dz[..m], &mut rows.k[..m]);
    let (qx, qy, qz) = (&q.x[lo..], &q.y[lo..], &q.z[lo..]);
    for j in 0..m {
        dx[j] = p[0] - qx[j];
        dy[j] = p[1] - qy[j];
        dz[j] = p[2] - qz[j];
        k[j] = exp_neg(-(dx[j] * dx[j] + dy[j] * dy[j] + dz[j] * dz[j]) * inv);
    }
    m
}

/// mu_i . mu_j over rows (into `out`).
#[inline(always)]
fn dot_rows(v: [f64; 3], s: &Soa, lo: usize, out: &mut [f64]) {
    let (x, y, z) = (&s.x[lo..], &s.y[lo..], &s.z[lo..]);
    let m = x.len();
    let out = &mut out[..m];
    for j in 0..m {
        out[j] = v[0] * x[j] + v[1] * y[j] + v[2] * z[j];
    }
}

/// Right-hand side f(y) of the shooting system, written into `out`.
#[inline(always)]
fn rhs_body(y: &State, inv: f64, out: &mut State, rows: &mut Rows) {
    let n = y.q.x.len();
    let a = 2.0 * inv;
    out.q.x.copy_from_slice(&y.mu.x); // K_ii = 1
    out.q.y.copy_from_slice(&y.mu.y);
    out.q.z.copy_from_slice(&y.mu.z);
    out.mu.fill(0.0);
    for i in 0..n {
        let lo = i + 1;
        if lo >= n {
            break;
        }
        let qi = [y.q.x[i], y.q.y[i], y.q.z[i]];
        let mi = [y.mu.x[i], y.mu.y[i], y.mu.z[i]];
        let m = kernel_row(qi, &y.q, lo, inv, rows);
        dot_rows(mi, &y.mu, lo, &mut rows.e);
        let (k, c, e) = (&rows.k[..m], &mut rows.c[..m], &rows.e[..m]);
        for j in 0..m {
            c[j] = a * k[j] * e[j];
        }
        let c = &rows.c[..m];
        out.q.x[i] += dot(k, &y.mu.x[lo..]);
        out.q.y[i] += dot(k, &y.mu.y[lo..]);
        out.q.z[i] += dot(k, &y.mu.z[lo..]);
        axpy(&mut out.q.x[lo..], mi[0], k);
        axpy(&mut out.q.y[lo..], mi[1], k);
        axpy(&mut out.q.z[lo..], mi[2], k);
        for (ax, (o, d)) in [&mut out.mu.x, &mut out.mu.y, &mut out.mu.z]
            .into_iter()
            .zip(rows.d.iter())
            .enumerate()
        {
            let d = &d[..m];
            let _ = ax;
            o[i] += dot(c, d);
            for j in 0..m {
                o[lo + j] -= c[j] * d[j];
            }
        }
    }
    for kx in 0..y.x.x.len() {
        let p = [y.x.x[kx], y.x.y[kx], y.x.z[kx]];
        let m = kernel_row(p, &y.q, 0, inv, rows);
        let g = &rows.k[..m];
        out.x.x[kx] = dot(g, &y.mu.x);
        out.x.y[kx] = dot(g, &y.mu.y);
        out.x.z[kx] = dot(g, &y.mu.z);
    }
}

/// Vector-Jacobian product: adds `t * J_f(y)^T w` to `acc`.
///
/// With d_ij = q_i - q_j, a = 2 / sigma^2, cotangents (alpha, beta, gamma) of
/// (dq, dmu, dx): term A = sum K_ij alpha_i.mu_j, term B = a sum K_ij
/// (mu_i.mu_j) beta_i.d_ij, term C = sum G_kj gamma_k.mu_j (G = K(x, q)).
#[inline(always)]
fn vjp_body(y: &State, w: &State, inv: f64, t: f64, acc: &mut State, rows: &mut Rows) {
    let n = y.q.x.len();
    let a = 2.0 * inv;
    // Diagonal of term A (K_ii = 1).
    axpy(&mut acc.mu.x, t, &w.q.x);
    axpy(&mut acc.mu.y, t, &w.q.y);
    axpy(&mut acc.mu.z, t, &w.q.z);
    for i in 0..n {
        let lo = i + 1;
        if lo >= n {
            break;
        }
        let qi = [y.q.x[i], y.q.y[i], y.q.z[i]];
        let mi = [y.mu.x[i], y.mu.y[i], y.mu.z[i]];
        let al = [w.q.x[i], w.q.y[i], w.q.z[i]];
        let be = [w.mu.x[i], w.mu.y[i], w.mu.z[i]];
        let m = kernel_row(qi, &y.q, lo, inv, rows);
        // e_j = mu_i . mu_j; c_j = alpha_i . mu_j + alpha_j . mu_i (term A).
        dot_rows(mi, &y.mu, lo, &mut rows.e);
        dot_rows(al, &y.mu, lo, &mut rows.c);
        {
            let c = &mut rows.c[..m];
            let (ax, ay, az) = (&w.q.x[lo..], &w.q.y[lo..], &w.q.z[lo..]);
            for j in 0..m {
                c[j] += ax[j] * mi[0] + ay[j] * mi[1] + az[j] * mi[2];
            }
        }
        // g = -a k s_a d - a^2 m k dbd d + a m k (beta_i - beta_j);
        // c <- a k dbd (term B's mu coefficient).
        {
            let [dx, dy, dz] = &rows.d;
            let (dx, dy, dz) = (&dx[..m], &dy[..m], &dz[..m]);
            let (k, e, c) = (&rows.k[..m], &rows.e[..m], &mut rows.c[..m]);
            let [gx, gy, gz] = &mut rows.g;
            let (gx, gy, gz) = (&mut gx[..m], &mut gy[..m], &mut gz[..m]);
            let (bx, by, bz) = (&w.mu.x[lo..], &w.mu.y[lo..], &w.mu.z[lo..]);
            for j in 0..m {
                let (ex, ey, ez) = (be[0] - bx[j], be[1] - by[j], be[2] - bz[j]);
                let dbd = ex * dx[j] + ey * dy[j] + ez * dz[j];
                let amk = a * e[j] * k[j];
                let cd = -a * k[j] * c[j] - amk * a * dbd;
                gx[j] = cd * dx[j] + amk * ex;
                gy[j] = cd * dy[j] + amk * ey;
                gz[j] = cd * dz[j] + amk * ez;
                c[j] = a * k[j] * dbd;
            }
        }
        let (k, c) = (&rows.k[..m], &rows.c[..m]);
        let [gx, gy, gz] = &rows.g;
        acc.q.x[i] += t * total(&gx[..m]);
        acc.q.y[i] += t * total(&gy[..m]);
        acc.q.z[i] += t * total(&gz[..m]);
        axpy(&mut acc.q.x[lo..], -t, &gx[..m]);
        axpy(&mut acc.q.y[lo..], -t, &gy[..m]);
        axpy(&mut acc.q.z[lo..], -t, &gz[..m]);
        acc.mu.x[i] += t * (dot(k, &w.q.x[lo..]) + dot(c, &y.mu.x[lo..]));
        acc.mu.y[i] += t * (dot(k, &w.q.y[lo..]) + dot(c, &y.mu.y[lo..]));
        acc.mu.z[i] += t * (dot(k, &w.q.z[lo..]) + dot(c, &y.mu.z[lo..]));
        for (o, (ai, mi)) in [&mut acc.mu.x, &mut acc.mu.y, &mut acc.mu.z]
            .into_iter()
            .zip(al.iter().zip(&mi))
        {
            let o = &mut o[lo..lo + m];
            for j in 0..m {
                o[j] += t * (k[j] * ai + c[j] * mi);
            }
        }
    }
    // Term C.
    for kx in 0..y.x.x.len() {
        let p = [y.x.x[kx], y.x.y[kx], y.x.z[kx]];
        let gam = [w.x.x[kx], w.x.y[kx], w.x.z[kx]];
        let m = kernel_row(p, &y.q, 0, inv, rows);
        dot_rows(gam, &y.mu, 0, &mut rows.c);
        let g = &rows.k[..m];
        {
            let c = &mut rows.c[..m];
            for j in 0..m {
                c[j] *= a * g[j];
            }
        }
        let c = &rows.c[..m];
        axpy(&mut acc.mu.x, t * gam[0], g);
        axpy(&mut acc.mu.y, t * gam[1], g);
        axpy(&mut acc.mu.z, t * gam[2], g);
        let [ex, ey, ez] = &rows.d;
        let (ex, ey, ez) = (&ex[..m], &ey[..m], &ez[..m]);
        acc.x.x[kx] -= t * dot(c, ex);
        acc.x.y[kx] -= t * dot(c, ey);
        acc.x.z[kx] -= t * dot(c, ez);
        for (o, e) in [&mut acc.q.x, &mut acc.q.y, &mut acc.q.z]
            .into_iter()
            .zip([ex, ey, ez])
        {
            for j in 0..m {
                o[j] += t * c[j] * e[j];
            }
        }
    }
}

dispatch!(rhs, rhs_body, (y: &State, inv: f64, out: &mut State, rows: &mut Rows) -> ());
dispatch!(rhs_vjp, vjp_body, (y: &State, w: &State, inv: f64, t: f64, acc: &mut State, rows: &mut Rows) -> ());

/// Hamiltonian 1/2 mu^T K(q, q) mu (= the regularity at s = 0).
pub(crate) fn hamiltonian(q: &[Vec3], mu: &[Vec3], inv: f64) -> f64 {
    let mut h = 0.0;
    for i in 0..q.len() {
        h += 0.5 * mu[i].norm_squared();
        for j in i + 1..q.len() {
            h += exp_neg(-(q[i] - q[j]).norm_squared() * inv) * mu[i].dot(&mu[j]);
        }
    }
    h
}

/// K(q, q) mu (the gradient of the Hamiltonian with respect to mu).
pub(crate) fn kernel_times(q: &[Vec3], mu: &[Vec3], inv: f64, out: &mut [Vec3]) {
    out.copy_from_slice(mu);
    for i in 0..q.len() {
        let mut s = Vec3::zeros();
        for j in i + 1..q.len() {
            let k = exp_neg(-(q[i] - q[j]).norm_squared() * inv);
            s += k * mu[j];
            out[j] += k * mu[i];
        }
        out[i] += s;
    }
}

/// Reusable buffers for shooting and its reverse pass.
#[derive(Debug, Default)]
pub(crate) struct Shooter {
    inv: f64,
    steps: usize,
    /// y_k at each time point (steps + 1) and the midpoints (steps).
    states: Vec<State>,
    mids: Vec<State>,
    f: State,
    adj: State,
    adj_m: State,
    rows: Rows,
    out: Vec<Vec3>,
}

impl Shooter {
    /// A shooter for kernel width `sigma` over `timepoints` time points.
    pub fn new(sigma: f64, timepoints: usize) -> Shooter {
        Shooter {
            inv: 1.0 / (sigma * sigma),
            steps: timepoints.max(2) - 1,
            ..Default::default()
        }
    }

    /// Shoots (q0, mu0) and flows `x0`; returns the final points.
    pub fn forward(&mut self, q0: &[Vec3], mu0: &[Vec3], x0: &[Vec3]) -> &[Vec3] {
        let (n, m) = (q0.len().div_ceil(L) * L, x0.len());
        let h = 1.0 / self.steps as f64;
        self.states.resize_with(self.steps + 1, State::default);
        self.mids.resize_with(self.steps, State::default);
        for s in self.states.iter_mut().chain(self.mids.iter_mut()) {
            s.resize(n, m);
        }
        self.f.resize(n, m);
        self.rows.resize(n);
        let s0 = &mut self.states[0];
        for i in 0..n {
            if i < q0.len() {
                s0.q.set(i, q0[i]);
                s0.mu.set(i, mu0[i]);
            } else {
                s0.q.set(i, Vec3::repeat(FAR));
                s0.mu.set(i, Vec3::zeros());
            }
        }
        for (k, p) in x0.iter().enumerate() {
            s0.x.set(k, *p);
        }
        for k in 0..self.steps {
            rhs(&self.states[k], self.inv, &mut self.f, &mut self.rows);
            self.mids[k].axpy_from(&self.states[k], 0.5 * h, &self.f);
            rhs(&self.mids[k], self.inv, &mut self.f, &mut self.rows);
            let (done, rest) = self.states.split_at_mut(k + 1);
            rest[0].axpy_from(&done[k], h, &self.f);
        }
        let last = &self.states[self.steps].x;
        self.out.clear();
        self.out.extend((0..m).map(|k| last.get(k)));
        &self.out
    }

    /// The states at the time points of the last `forward` (padded).
    #[cfg(test)]
    pub fn states(&self) -> &[State] {
        &self.states
    }

    /// Reverse pass of the last `forward`: given dL/dx(1), returns dL/dmu0
    /// (control points are fixed, so their cotangent is dropped).
    pub fn backward(&mut self, grad_x1: &[Vec3], grad_mu0: &mut [Vec3]) {
        let h = 1.0 / self.steps as f64;
        let (n, m) = (self.states[0].q.x.len(), grad_x1.len());
        self.adj.resize(n, m);
        self.adj_m.resize(n, m);
        self.adj.fill_zero();
        for (k, g) in grad_x1.iter().enumerate() {
            self.adj.x.set(k, *g);
        }
        for k in (0..self.steps).rev() {
            // y' = y + h f(y_m): adj_m = h J(y_m)^T adj; adj += adj_m + h/2 J(y)^T adj_m.
            self.adj_m.fill_zero();
            let rows = &mut self.rows;
            rhs_vjp(&self.mids[k], &self.adj, self.inv, h, &mut self.adj_m, rows);
            self.adj.add_from(&self.adj_m);
            rhs_vjp(
                &self.states[k],
                &self.adj_m,
                self.inv,
                0.5 * h,
                &mut self.adj,
                rows,
            );
        }
        for (i, g) in grad_mu0.iter_mut().enumerate() {
            *g = self.adj.mu.get(i);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> (Vec<Vec3>, Vec<Vec3>, Vec<Vec3>) {
        let q = super::super::control_grid(Vec3::repeat(-12.0), Vec3::repeat(12.0), 8.0);
        let mu: Vec<Vec3> = (0..q.len())
            .map(|i| {
                let t = i as f64;
                Vec3::new((1.3 * t).sin(), (0.7 * t).cos(), (2.1 * t).sin()) * 3.0
            })
            .collect();
        let x: Vec<Vec3> = (0..40)
            .map(|i| {
                let t = i as f64 * 0.5;
                Vec3::new(10.0 * t.cos(), 10.0 * t.sin(), 0.4 * t - 4.0)
            })
            .collect();
        (q, mu, x)
    }

    /// Reverse mode against central finite differences of L = sum_k c_k . x_k(1)
    /// along random directions: the discrete scheme is differentiated exactly,
    /// so only FD truncation/rounding (~1e-8 here) remains; bar 1e-6.
    #[test]
    fn shooting_gradient_matches_finite_differences() {
        let (q, mu, x) = setup();
        let c: Vec<Vec3> = (0..x.len())
            .map(|i| Vec3::new((i as f64).cos(), 0.5, (0.3 * i as f64).sin()))
            .collect();
        let mut sh = Shooter::new(8.0, 15);
        let loss = |sh: &mut Shooter, mu: &[Vec3]| -> f64 {
            sh.forward(&q, mu, &x)
                .iter()
                .zip(&c)
                .map(|(a, b)| a.dot(b))
                .sum()
        };
        loss(&mut sh, &mu);
        let mut g = vec![Vec3::zeros(); mu.len()];
        sh.backward(&c, &mut g);
        for dir in 0..3 {
            let d: Vec<Vec3> = (0..mu.len())
                .map(|i| {
                    let t = (i * 7 + dir * 13) as f64;
                    Vec3::new(t.sin(), (1.7 * t).cos(), (0.3 * t).sin())
                })
                .collect();
            let eps = 1e-5;
            let shifted =
                |s: f64| -> Vec<Vec3> { mu.iter().zip(&d).map(|(m, v)| m + s * v).collect() };
            let fd = (loss(&mut sh, &shifted(eps)) - loss(&mut sh, &shifted(-eps))) / (2.0 * eps);
            let an: f64 = g.iter().zip(&d).map(|(a, b)| a.dot(b)).sum();
            let rel = (fd - an).abs() / an.abs();
            assert!(
                rel < 1e-6,
                "direction {dir}: fd {fd} analytic {an} rel {rel}"
            );
        }
    }

    /// The Hamiltonian is a first integral of the exact flow; midpoint RK2 with
    /// 14 steps keeps it to O(h^2) (bar 1e-3 relative, the issue's) for
    /// momenta moving points by several mm.
    /// The branch-free exp against the standard library on the kernel's range.
    #[test]
    fn fast_exp_is_accurate() {
        for i in 0..20000 {
            let x = -0.035 * i as f64;
            let (a, b) = (exp_neg(x), x.exp());
            assert!((a - b).abs() <= 1e-15 * b, "exp({x}) = {a} vs {b}");
        }
    }

    #[test]
    fn hamiltonian_is_conserved_along_the_geodesic() {
        let (q, mu, x) = setup();
        let inv = 1.0 / 64.0;
        let mut sh = Shooter::new(8.0, 15);
        let x1 = sh.forward(&q, &mu, &x).to_vec();
        let moved = x1
            .iter()
            .zip(&x)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(
            moved > 3.0,
            "test momenta should move points (max {moved} mm)"
        );
        let h0 = hamiltonian(&q, &mu, inv);
        for (k, s) in sh.states().iter().enumerate() {
            let qs: Vec<Vec3> = (0..q.len()).map(|i| s.q.get(i)).collect();
            let ms: Vec<Vec3> = (0..q.len()).map(|i| s.mu.get(i)).collect();
            let h = hamiltonian(&qs, &ms, inv);
            assert!(((h - h0) / h0).abs() < 1e-3, "step {k}: H {h} vs {h0}");
        }
    }
}
