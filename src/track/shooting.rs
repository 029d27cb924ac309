//! Geodesic shooting of control points and momenta (Hamiltonian equations)
//! with the explicit midpoint RK2 scheme, the points flowed in the same
//! system, and the exact reverse-mode gradient of the discrete scheme.
//!
//! State y = (q, mu, x): dq/ds = K(q, q) mu, dmu/ds = -1/2 grad_q(mu^T K mu),
//! dx/ds = K(x, q) mu, with K(a, b) = exp(-|a - b|^2 / sigma^2) (METHOD.md §2).
//! One step: y_m = y + h/2 f(y), y' = y + h f(y_m), h = 1 / (timepoints - 1).

use crate::Vec3;

/// exp(-r2 * inv) for the Gaussian kernel (r2 >= 0).
#[inline(always)]
fn gauss(r2: f64, inv: f64) -> f64 {
    (-r2 * inv).exp()
}

/// One state of the shooting system.
#[derive(Debug, Clone, Default)]
pub(crate) struct State {
    /// Control points.
    pub q: Vec<Vec3>,
    /// Momenta.
    pub mu: Vec<Vec3>,
    /// Flowed points.
    pub x: Vec<Vec3>,
}

impl State {
    fn resize(&mut self, n: usize, m: usize) {
        self.q.resize(n, Vec3::zeros());
        self.mu.resize(n, Vec3::zeros());
        self.x.resize(m, Vec3::zeros());
    }

    fn fill_zero(&mut self) {
        self.q.iter_mut().for_each(|v| *v = Vec3::zeros());
        self.mu.iter_mut().for_each(|v| *v = Vec3::zeros());
        self.x.iter_mut().for_each(|v| *v = Vec3::zeros());
    }

    /// self = a + t * b
    fn axpy_from(&mut self, a: &State, t: f64, b: &State) {
        for (o, (u, v)) in self.q.iter_mut().zip(a.q.iter().zip(&b.q)) {
            *o = u + t * v;
        }
        for (o, (u, v)) in self.mu.iter_mut().zip(a.mu.iter().zip(&b.mu)) {
            *o = u + t * v;
        }
        for (o, (u, v)) in self.x.iter_mut().zip(a.x.iter().zip(&b.x)) {
            *o = u + t * v;
        }
    }

    /// self += t * b
    fn add_scaled(&mut self, t: f64, b: &State) {
        for (o, v) in self.q.iter_mut().zip(&b.q) {
            *o += t * v;
        }
        for (o, v) in self.mu.iter_mut().zip(&b.mu) {
            *o += t * v;
        }
        for (o, v) in self.x.iter_mut().zip(&b.x) {
            *o += t * v;
        }
    }
}

/// Right-hand side f(y) of the shooting system, written into `out`.
fn rhs(y: &State, inv: f64, out: &mut State) {
    let n = y.q.len();
    let a = 2.0 * inv;
    for i in 0..n {
        out.q[i] = y.mu[i]; // K_ii = 1
        out.mu[i] = Vec3::zeros();
    }
    for i in 0..n {
        let (qi, mi) = (y.q[i], y.mu[i]);
        let (mut dqi, mut dmi) = (Vec3::zeros(), Vec3::zeros());
        for j in i + 1..n {
            let d = qi - y.q[j];
            let k = gauss(d.norm_squared(), inv);
            let mj = y.mu[j];
            dqi += k * mj;
            out.q[j] += k * mi;
            let c = a * k * mi.dot(&mj);
            dmi += c * d;
            out.mu[j] -= c * d;
        }
        out.q[i] += dqi;
        out.mu[i] += dmi;
    }
    for (xk, o) in y.x.iter().zip(out.x.iter_mut()) {
        let mut v = Vec3::zeros();
        for (qj, mj) in y.q.iter().zip(&y.mu) {
            v += gauss((xk - qj).norm_squared(), inv) * mj;
        }
        *o = v;
    }
}

/// Vector-Jacobian product: adds `t * J_f(y)^T w` to `acc`.
fn rhs_vjp(y: &State, w: &State, inv: f64, t: f64, acc: &mut State) {
    let n = y.q.len();
    let a = 2.0 * inv;
    // Diagonal of term A (K_ii = 1, no q dependence).
    for i in 0..n {
        acc.mu[i] += t * w.q[i];
    }
    for i in 0..n {
        let (qi, mi, al_i, be_i) = (y.q[i], y.mu[i], w.q[i], w.mu[i]);
        let (mut gq_i, mut gm_i) = (Vec3::zeros(), Vec3::zeros());
        for j in i + 1..n {
            let d = qi - y.q[j];
            let k = gauss(d.norm_squared(), inv);
            let (mj, al_j) = (y.mu[j], w.q[j]);
            // Term A: sum_ij K_ij alpha_i . mu_j
            let s_a = al_i.dot(&mj) + al_j.dot(&mi);
            let mut gq = (-a * k * s_a) * d;
            gm_i += k * al_j;
            acc.mu[j] += (t * k) * al_i;
            // Term B: a sum_ij K_ij (mu_i . mu_j) beta_i . d_ij
            let db = be_i - w.mu[j];
            let dbd = db.dot(&d);
            let m = mi.dot(&mj);
            gq += (a * m * k) * (db - (a * dbd) * d);
            let c = a * k * dbd;
            gm_i += c * mj;
            acc.mu[j] += (t * c) * mi;
            gq_i += gq;
            acc.q[j] -= t * gq;
        }
        acc.q[i] += t * gq_i;
        acc.mu[i] += t * gm_i;
    }
    // Term C: sum_kj G_kj gamma_k . mu_j
    for (k, xk) in y.x.iter().enumerate() {
        let g = w.x[k];
        let mut gx = Vec3::zeros();
        for j in 0..n {
            let e = xk - y.q[j];
            let kk = gauss(e.norm_squared(), inv);
            let mj = y.mu[j];
            acc.mu[j] += (t * kk) * g;
            let c = a * kk * g.dot(&mj);
            gx -= c * e;
            acc.q[j] += (t * c) * e;
        }
        acc.x[k] += t * gx;
    }
}

/// Hamiltonian 1/2 mu^T K(q, q) mu (= the regularity at s = 0).
pub(crate) fn hamiltonian(q: &[Vec3], mu: &[Vec3], inv: f64) -> f64 {
    let mut h = 0.0;
    for i in 0..q.len() {
        h += 0.5 * mu[i].norm_squared();
        for j in i + 1..q.len() {
            h += gauss((q[i] - q[j]).norm_squared(), inv) * mu[i].dot(&mu[j]);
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
            let k = gauss((q[i] - q[j]).norm_squared(), inv);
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
        let (n, m) = (q0.len(), x0.len());
        let h = 1.0 / self.steps as f64;
        self.states.resize_with(self.steps + 1, State::default);
        self.mids.resize_with(self.steps, State::default);
        for s in self.states.iter_mut().chain(self.mids.iter_mut()) {
            s.resize(n, m);
        }
        self.f.resize(n, m);
        let s0 = &mut self.states[0];
        s0.q.copy_from_slice(q0);
        s0.mu.copy_from_slice(mu0);
        s0.x.copy_from_slice(x0);
        for k in 0..self.steps {
            rhs(&self.states[k], self.inv, &mut self.f);
            self.mids[k].axpy_from(&self.states[k], 0.5 * h, &self.f);
            rhs(&self.mids[k], self.inv, &mut self.f);
            let (done, rest) = self.states.split_at_mut(k + 1);
            rest[0].axpy_from(&done[k], h, &self.f);
        }
        &self.states[self.steps].x
    }

    /// The states at the time points of the last `forward`.
    pub fn states(&self) -> &[State] {
        &self.states
    }

    /// Reverse pass of the last `forward`: given dL/dx(1), returns dL/dmu0
    /// (control points are fixed, so their cotangent is dropped).
    pub fn backward(&mut self, grad_x1: &[Vec3], grad_mu0: &mut [Vec3]) {
        let h = 1.0 / self.steps as f64;
        let (n, m) = (self.states[0].q.len(), grad_x1.len());
        self.adj.resize(n, m);
        self.adj_m.resize(n, m);
        self.adj.fill_zero();
        self.adj.x.copy_from_slice(grad_x1);
        for k in (0..self.steps).rev() {
            // y' = y + h f(y_m): adj_m = h J(y_m)^T adj; adj += adj_m + h/2 J(y)^T adj_m.
            self.adj_m.fill_zero();
            rhs_vjp(&self.mids[k], &self.adj, self.inv, h, &mut self.adj_m);
            let adj_m = std::mem::take(&mut self.adj_m);
            self.adj.add_scaled(1.0, &adj_m);
            rhs_vjp(&self.states[k], &adj_m, self.inv, 0.5 * h, &mut self.adj);
            self.adj_m = adj_m;
        }
        grad_mu0.copy_from_slice(&self.adj.mu);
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
            let h = hamiltonian(&s.q, &s.mu, inv);
            assert!(((h - h0) / h0).abs() < 1e-3, "step {k}: H {h} vs {h0}");
        }
    }
}
