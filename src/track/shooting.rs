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

use super::kernel::{dot3, dot3s, exp_neg, kernel_block, tri, Lanes, L, V3};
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

/// y_j += s x_j.
#[inline(always)]
fn axpy(y: &mut [f64], s: f64, x: &[f64]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += s * x;
    }
}

/// The three coordinate arrays of `s`.
#[inline(always)]
fn xyz(s: &Soa) -> [&[f64]; 3] {
    [&s.x, &s.y, &s.z]
}

/// Block b of the three arrays of `s`.
#[inline(always)]
fn load3<V: Lanes>(s: &Soa, b: usize) -> V3<V> {
    [V::load(&s.x, b), V::load(&s.y, b), V::load(&s.z, b)]
}

/// Adds `v` to block b of the three arrays of `s`.
#[inline(always)]
fn add3<V: Lanes>(s: &mut Soa, b: usize, v: V3<V>) {
    v[0].add_to(&mut s.x, b);
    v[1].add_to(&mut s.y, b);
    v[2].add_to(&mut s.z, b);
}

/// Adds the lane sums of `v`, times `t`, to element i of `s`.
#[inline(always)]
fn add_sums<V: Lanes>(s: &mut Soa, i: usize, t: f64, v: &V3<V>) {
    s.x[i] += t * v[0].sum();
    s.y[i] += t * v[1].sum();
    s.z[i] += t * v[2].sum();
}

/// Right-hand side f(y) of the shooting system, written into `out`.
///
/// Loop structure (also in the reverse pass): each block of L partners is
/// loaded into lane values, its updates computed lane-wise and written back
/// last, so that the stores alias none of the loads and the blocks vectorise.
#[inline(always)]
fn rhs_body<V: Lanes>(y: &State, inv: f64, out: &mut State) {
    let n = y.q.x.len();
    let a = 2.0 * inv;
    out.q.x.copy_from_slice(&y.mu.x); // K_ii = 1
    out.q.y.copy_from_slice(&y.mu.y);
    out.q.z.copy_from_slice(&y.mu.z);
    out.mu.fill(0.0);
    for i in 0..n {
        let qi = [y.q.x[i], y.q.y[i], y.q.z[i]];
        let mi = [y.mu.x[i], y.mu.y[i], y.mu.z[i]];
        let (mut sq, mut sm) = ([V::zero(); 3], [V::zero(); 3]);
        for b in ((i + 1) / L * L..n).step_by(L) {
            let (d, k) = kernel_block::<V>(qi, xyz(&y.q), b, inv);
            let k = k.after(b, i);
            let mj: V3<V> = load3(&y.mu, b);
            let c: V = k * dot3s(&mj, mi) * a;
            for ax in 0..3 {
                sq[ax] = k.mul_add(mj[ax], sq[ax]);
                sm[ax] = c.mul_add(d[ax], sm[ax]);
            }
            add3(&mut out.q, b, tri(|ax| k * mi[ax]));
            add3(&mut out.mu, b, tri(|ax| -(c * d[ax])));
        }
        add_sums(&mut out.q, i, 1.0, &sq);
        add_sums(&mut out.mu, i, 1.0, &sm);
    }
    for kx in 0..y.x.x.len() {
        let p = [y.x.x[kx], y.x.y[kx], y.x.z[kx]];
        let mut s = [V::zero(); 3];
        for b in (0..n).step_by(L) {
            let (_, k) = kernel_block::<V>(p, xyz(&y.q), b, inv);
            let mj: V3<V> = load3(&y.mu, b);
            for ax in 0..3 {
                s[ax] = k.mul_add(mj[ax], s[ax]);
            }
        }
        (out.x.x[kx], out.x.y[kx], out.x.z[kx]) = (s[0].sum(), s[1].sum(), s[2].sum());
    }
}

/// Vector-Jacobian product: adds `t * J_f(y)^T w` to `acc`. The kernel
/// values are recomputed, not kept from the forward pass: with the AVX-512
/// exp, streaming a 39 MB f64 cache (312 control points, 386 vertices, 28
/// right-hand sides) from memory was no faster (measured 23 vs 20 ms per
/// evaluation), and f32 storage broke the 1e-5 gradient bar.
///
/// With d_ij = q_i - q_j, a = 2 / sigma^2, cotangents (alpha, beta, gamma) of
/// (dq, dmu, dx): term A = sum K_ij alpha_i.mu_j, term B = a sum K_ij
/// (mu_i.mu_j) beta_i.d_ij, term C = sum G_kj gamma_k.mu_j (G = K(x, q)).
#[inline(always)]
fn vjp_body<V: Lanes>(y: &State, w: &State, inv: f64, t: f64, acc: &mut State) {
    let n = y.q.x.len();
    let a = 2.0 * inv;
    // Diagonal of term A (K_ii = 1).
    axpy(&mut acc.mu.x, t, &w.q.x);
    axpy(&mut acc.mu.y, t, &w.q.y);
    axpy(&mut acc.mu.z, t, &w.q.z);
    for i in 0..n {
        let qi = [y.q.x[i], y.q.y[i], y.q.z[i]];
        let mi = [y.mu.x[i], y.mu.y[i], y.mu.z[i]];
        let al = [w.q.x[i], w.q.y[i], w.q.z[i]];
        let be = [w.mu.x[i], w.mu.y[i], w.mu.z[i]];
        let (mut sq, mut sm) = ([V::zero(); 3], [V::zero(); 3]);
        for b in ((i + 1) / L * L..n).step_by(L) {
            let (d, k) = kernel_block::<V>(qi, xyz(&y.q), b, inv);
            let k = k.after(b, i);
            let (mj, aj, bj): (V3<V>, V3<V>, V3<V>) =
                (load3(&y.mu, b), load3(&w.q, b), load3(&w.mu, b));
            let eb = tri(|ax| V::splat(be[ax]) - bj[ax]);
            // e = mu_i . mu_j; c = alpha_i . mu_j + alpha_j . mu_i (term A);
            // dbd = (beta_i - beta_j) . d_ij (term B).
            let e = dot3s(&mj, mi);
            let c = dot3s(&mj, al) + dot3s(&aj, mi);
            let dbd = dot3(&eb, &d);
            let ak: V = k * a;
            let amk: V = ak * e;
            let t1: V = ak * c;
            let t2: V = amk * dbd;
            let cd: V = -(t1 + t2 * a);
            let cc: V = ak * dbd;
            let mut gq = [V::zero(); 3];
            let mut gm = [V::zero(); 3];
            for ax in 0..3 {
                let g: V = cd.mul_add(d[ax], amk * eb[ax]);
                sq[ax] += g;
                sm[ax] = k.mul_add(aj[ax], cc.mul_add(mj[ax], sm[ax]));
                gq[ax] = g * -t;
                gm[ax] = (k * al[ax] + cc * mi[ax]) * t;
            }
            add3(&mut acc.q, b, gq);
            add3(&mut acc.mu, b, gm);
        }
        add_sums(&mut acc.q, i, t, &sq);
        add_sums(&mut acc.mu, i, t, &sm);
    }
    // Term C.
    for kx in 0..y.x.x.len() {
        let p = [y.x.x[kx], y.x.y[kx], y.x.z[kx]];
        let gam = [w.x.x[kx], w.x.y[kx], w.x.z[kx]];
        let mut s = [V::zero(); 3];
        for b in (0..n).step_by(L) {
            let (d, k) = kernel_block::<V>(p, xyz(&y.q), b, inv);
            let mj: V3<V> = load3(&y.mu, b);
            let c: V = k * dot3s(&mj, gam) * a;
            for ax in 0..3 {
                s[ax] = c.mul_add(d[ax], s[ax]);
            }
            add3(&mut acc.mu, b, tri(|ax| k * (t * gam[ax])));
            add3(&mut acc.q, b, tri(|ax| c * d[ax] * t));
        }
        add_sums(&mut acc.x, kx, -t, &s);
    }
}

dispatch_lanes!(rhs, rhs_body, (y: &State, inv: f64, out: &mut State) -> ());
dispatch_lanes!(rhs_vjp, vjp_body, (y: &State, w: &State, inv: f64, t: f64, acc: &mut State) -> ());

/// Hamiltonian 1/2 mu^T K(q, q) mu (= the regularity at s = 0).
#[inline(always)]
fn hamiltonian_body(q: &[Vec3], mu: &[Vec3], inv: f64) -> f64 {
    let mut h = 0.0;
    for i in 0..q.len() {
        h += 0.5 * mu[i].norm_squared();
        for j in i + 1..q.len() {
            h += exp_neg(-(q[i] - q[j]).norm_squared() * inv) * mu[i].dot(&mu[j]);
        }
    }
    h
}

dispatch!(hamiltonian_run, hamiltonian_body, (q: &[Vec3], mu: &[Vec3], inv: f64) -> f64);

/// Hamiltonian 1/2 mu^T K(q, q) mu (= the regularity at s = 0).
pub(crate) fn hamiltonian(q: &[Vec3], mu: &[Vec3], inv: f64) -> f64 {
    hamiltonian_run(q, mu, inv)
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
    /// K(q0, q0) mu0 (the first right-hand side's dq/ds).
    kmu0: Vec<Vec3>,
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
            if k == 0 {
                self.kmu0.clear();
                self.kmu0.extend((0..q0.len()).map(|i| self.f.q.get(i)));
            }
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

    /// K(q0, q0) mu0 of the last `forward`: the gradient of the regularity
    /// 1/2 mu0^T K mu0 with respect to mu0.
    pub fn kernel_momenta(&self) -> &[Vec3] {
        &self.kmu0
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

    /// The explicit AVX-512 and AVX2 lanes and the portable lane arrays
    /// compute the same right-hand side and vector-Jacobian product, to
    /// rounding (FMA placement differs): 1e-12 relative. (Each runs only if
    /// this CPU has its instructions.)
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn lane_implementations_agree() {
        use super::super::kernel::{Avx2, Avx512, Portable};
        let (q, mu, x) = setup();
        let mut sh = Shooter::new(8.0, 3);
        sh.forward(&q, &mu, &x);
        let y = sh.states()[1].clone();
        let mut w = y.clone();
        w.x.x.iter_mut().for_each(|v| *v = v.sin());
        let all = |s: &State| {
            [
                &s.q.x, &s.q.y, &s.q.z, &s.mu.x, &s.mu.y, &s.mu.z, &s.x.x, &s.x.y, &s.x.z,
            ]
            .into_iter()
            .flatten()
            .copied()
            .collect::<Vec<f64>>()
        };
        let run = |rhs: fn(&State, f64, &mut State),
                   vjp: fn(&State, &State, f64, f64, &mut State)| {
            let (mut f, mut g) = (y.clone(), y.clone());
            rhs(&y, 1.0 / 64.0, &mut f);
            vjp(&y, &w, 1.0 / 64.0, 0.3, &mut g);
            [all(&f), all(&g)].concat()
        };
        let reference = run(rhs_body::<Portable>, vjp_body::<Portable>);
        let mut others = Vec::new();
        if std::arch::is_x86_feature_detected!("avx512f") {
            others.push(("avx512", run(rhs_body::<Avx512>, vjp_body::<Avx512>)));
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            others.push(("avx2", run(rhs_body::<Avx2>, vjp_body::<Avx2>)));
        }
        let scale = reference.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (name, o) in others {
            let err = reference
                .iter()
                .zip(&o)
                .fold(0.0f64, |m, (u, v)| m.max((u - v).abs()));
            assert!(
                err <= 1e-12 * scale,
                "{name}: max difference {err} (scale {scale})"
            );
        }
    }
}
