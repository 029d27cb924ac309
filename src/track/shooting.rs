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

use super::kernel::{blk, blk_mut, block_kernel, exp_neg};
use crate::Vec3;

use super::kernel::L;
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

/// Right-hand side f(y) of the shooting system, written into `out`.
#[inline(always)]
fn rhs_body(y: &State, inv: f64, out: &mut State) {
    let n = y.q.x.len();
    let a = 2.0 * inv;
    let (qx, qy, qz) = (&y.q.x[..], &y.q.y[..], &y.q.z[..]);
    let (mx, my, mz) = (&y.mu.x[..], &y.mu.y[..], &y.mu.z[..]);
    out.q.x.copy_from_slice(mx); // K_ii = 1
    out.q.y.copy_from_slice(my);
    out.q.z.copy_from_slice(mz);
    out.mu.fill(0.0);
    let State {
        q: oq,
        mu: om,
        x: ox,
    } = out;
    for i in 0..n {
        let (qxi, qyi, qzi, mxi, myi, mzi) = (qx[i], qy[i], qz[i], mx[i], my[i], mz[i]);
        let mut acc = [[0.0; L]; 6];
        let jb = (i + 1) / L * L;
        for b in (jb..n).step_by(L) {
            let (qxj, qyj, qzj) = (blk(qx, b), blk(qy, b), blk(qz, b));
            let (mxj, myj, mzj) = (blk(mx, b), blk(my, b), blk(mz, b));
            let (oqx, oqy, oqz) = (
                blk_mut(&mut oq.x, b),
                blk_mut(&mut oq.y, b),
                blk_mut(&mut oq.z, b),
            );
            let (omx, omy, omz) = (
                blk_mut(&mut om.x, b),
                blk_mut(&mut om.y, b),
                blk_mut(&mut om.z, b),
            );
            let (dxs, dys, dzs, mut ks) = block_kernel([qxi, qyi, qzi], qxj, qyj, qzj, inv);
            for (l, k) in ks.iter_mut().enumerate() {
                if b + l <= i {
                    *k = 0.0;
                }
            }
            for l in 0..L {
                let (dx, dy, dz, k) = (dxs[l], dys[l], dzs[l], ks[l]);
                acc[0][l] += k * mxj[l];
                acc[1][l] += k * myj[l];
                acc[2][l] += k * mzj[l];
                oqx[l] += k * mxi;
                oqy[l] += k * myi;
                oqz[l] += k * mzi;
                let c = a * k * (mxi * mxj[l] + myi * myj[l] + mzi * mzj[l]);
                acc[3][l] += c * dx;
                acc[4][l] += c * dy;
                acc[5][l] += c * dz;
                omx[l] -= c * dx;
                omy[l] -= c * dy;
                omz[l] -= c * dz;
            }
        }
        let s = acc.map(|v| v.iter().sum::<f64>());
        oq.x[i] += s[0];
        oq.y[i] += s[1];
        oq.z[i] += s[2];
        om.x[i] += s[3];
        om.y[i] += s[4];
        om.z[i] += s[5];
    }
    for k in 0..y.x.x.len() {
        let (xk, yk, zk) = (y.x.x[k], y.x.y[k], y.x.z[k]);
        let mut acc = [[0.0; L]; 3];
        for b in (0..n).step_by(L) {
            let (qxj, qyj, qzj) = (blk(qx, b), blk(qy, b), blk(qz, b));
            let (mxj, myj, mzj) = (blk(mx, b), blk(my, b), blk(mz, b));
            let (_, _, _, gs) = block_kernel([xk, yk, zk], qxj, qyj, qzj, inv);
            for l in 0..L {
                let g = gs[l];
                acc[0][l] += g * mxj[l];
                acc[1][l] += g * myj[l];
                acc[2][l] += g * mzj[l];
            }
        }
        let s = acc.map(|v| v.iter().sum::<f64>());
        (ox.x[k], ox.y[k], ox.z[k]) = (s[0], s[1], s[2]);
    }
}

/// Vector-Jacobian product: adds `t * J_f(y)^T w` to `acc`.
///
/// With d_ij = q_i - q_j, a = 2 / sigma^2, cotangents (alpha, beta, gamma) of
/// (dq, dmu, dx): term A = sum K_ij alpha_i.mu_j, term B = a sum K_ij
/// (mu_i.mu_j) beta_i.d_ij, term C = sum G_kj gamma_k.mu_j (G = K(x, q)).
#[inline(always)]
fn vjp_body(y: &State, w: &State, inv: f64, t: f64, acc: &mut State) {
    let n = y.q.x.len();
    let a = 2.0 * inv;
    let (qx, qy, qz) = (&y.q.x[..], &y.q.y[..], &y.q.z[..]);
    let (mx, my, mz) = (&y.mu.x[..], &y.mu.y[..], &y.mu.z[..]);
    let (ax, ay, az) = (&w.q.x[..], &w.q.y[..], &w.q.z[..]);
    let (bx, by, bz) = (&w.mu.x[..], &w.mu.y[..], &w.mu.z[..]);
    let State {
        q: gq,
        mu: gm,
        x: gx,
    } = acc;
    for i in 0..n {
        // Diagonal of term A (K_ii = 1).
        gm.x[i] += t * ax[i];
        gm.y[i] += t * ay[i];
        gm.z[i] += t * az[i];
    }
    for i in 0..n {
        let (qxi, qyi, qzi) = (qx[i], qy[i], qz[i]);
        let (mxi, myi, mzi) = (mx[i], my[i], mz[i]);
        let (axi, ayi, azi) = (ax[i], ay[i], az[i]);
        let (bxi, byi, bzi) = (bx[i], by[i], bz[i]);
        let mut s = [[0.0; L]; 6];
        let jb = (i + 1) / L * L;
        for b in (jb..n).step_by(L) {
            let (qxj, qyj, qzj) = (blk(qx, b), blk(qy, b), blk(qz, b));
            let (mxj, myj, mzj) = (blk(mx, b), blk(my, b), blk(mz, b));
            let (axj, ayj, azj) = (blk(ax, b), blk(ay, b), blk(az, b));
            let (bxj, byj, bzj) = (blk(bx, b), blk(by, b), blk(bz, b));
            let (gqxj, gqyj, gqzj) = (
                blk_mut(&mut gq.x, b),
                blk_mut(&mut gq.y, b),
                blk_mut(&mut gq.z, b),
            );
            let (gmxj, gmyj, gmzj) = (
                blk_mut(&mut gm.x, b),
                blk_mut(&mut gm.y, b),
                blk_mut(&mut gm.z, b),
            );
            let (dxs, dys, dzs, mut ks) = block_kernel([qxi, qyi, qzi], qxj, qyj, qzj, inv);
            for (l, k) in ks.iter_mut().enumerate() {
                if b + l <= i {
                    *k = 0.0;
                }
            }
            for l in 0..L {
                let (dx, dy, dz, k) = (dxs[l], dys[l], dzs[l], ks[l]);
                // Term A.
                let s_a = axi * mxj[l]
                    + ayi * myj[l]
                    + azi * mzj[l]
                    + axj[l] * mxi
                    + ayj[l] * myi
                    + azj[l] * mzi;
                // Term B.
                let (ex, ey, ez) = (bxi - bxj[l], byi - byj[l], bzi - bzj[l]);
                let dbd = ex * dx + ey * dy + ez * dz;
                let m = mxi * mxj[l] + myi * myj[l] + mzi * mzj[l];
                let amk = a * m * k;
                let cd = -a * k * s_a - amk * a * dbd;
                let gqx = cd * dx + amk * ex;
                let gqy = cd * dy + amk * ey;
                let gqz = cd * dz + amk * ez;
                let c = a * k * dbd;
                s[0][l] += gqx;
                s[1][l] += gqy;
                s[2][l] += gqz;
                s[3][l] += k * axj[l] + c * mxj[l];
                s[4][l] += k * ayj[l] + c * myj[l];
                s[5][l] += k * azj[l] + c * mzj[l];
                gqxj[l] -= t * gqx;
                gqyj[l] -= t * gqy;
                gqzj[l] -= t * gqz;
                gmxj[l] += t * (k * axi + c * mxi);
                gmyj[l] += t * (k * ayi + c * myi);
                gmzj[l] += t * (k * azi + c * mzi);
            }
        }
        let s = s.map(|v| v.iter().sum::<f64>());
        gq.x[i] += t * s[0];
        gq.y[i] += t * s[1];
        gq.z[i] += t * s[2];
        gm.x[i] += t * s[3];
        gm.y[i] += t * s[4];
        gm.z[i] += t * s[5];
    }
    // Term C.
    for k in 0..y.x.x.len() {
        let (xk, yk, zk) = (y.x.x[k], y.x.y[k], y.x.z[k]);
        let (cx, cy, cz) = (w.x.x[k], w.x.y[k], w.x.z[k]);
        let mut s = [[0.0; L]; 3];
        for b in (0..n).step_by(L) {
            let (qxj, qyj, qzj) = (blk(qx, b), blk(qy, b), blk(qz, b));
            let (mxj, myj, mzj) = (blk(mx, b), blk(my, b), blk(mz, b));
            let (gqxj, gqyj, gqzj) = (
                blk_mut(&mut gq.x, b),
                blk_mut(&mut gq.y, b),
                blk_mut(&mut gq.z, b),
            );
            let (gmxj, gmyj, gmzj) = (
                blk_mut(&mut gm.x, b),
                blk_mut(&mut gm.y, b),
                blk_mut(&mut gm.z, b),
            );
            let (exs, eys, ezs, gs) = block_kernel([xk, yk, zk], qxj, qyj, qzj, inv);
            for l in 0..L {
                let (ex, ey, ez, g) = (exs[l], eys[l], ezs[l], gs[l]);
                let c = a * g * (cx * mxj[l] + cy * myj[l] + cz * mzj[l]);
                gmxj[l] += t * g * cx;
                gmyj[l] += t * g * cy;
                gmzj[l] += t * g * cz;
                s[0][l] += c * ex;
                s[1][l] += c * ey;
                s[2][l] += c * ez;
                gqxj[l] += t * c * ex;
                gqyj[l] += t * c * ey;
                gqzj[l] += t * c * ez;
            }
        }
        let s = s.map(|v| v.iter().sum::<f64>());
        gx.x[k] -= t * s[0];
        gx.y[k] -= t * s[1];
        gx.z[k] -= t * s[2];
    }
}

dispatch!(rhs, rhs_body, (y: &State, inv: f64, out: &mut State) -> ());
dispatch!(rhs_vjp, vjp_body, (y: &State, w: &State, inv: f64, t: f64, acc: &mut State) -> ());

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
            rhs(&self.states[k], self.inv, &mut self.f);
            self.mids[k].axpy_from(&self.states[k], 0.5 * h, &self.f);
            rhs(&self.mids[k], self.inv, &mut self.f);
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
            rhs_vjp(&self.mids[k], &self.adj, self.inv, h, &mut self.adj_m);
            self.adj.add_from(&self.adj_m);
            rhs_vjp(
                &self.states[k],
                &self.adj_m,
                self.inv,
                0.5 * h,
                &mut self.adj,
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
