//! Limited-memory BFGS with an Armijo backtracking line search (cubic/quadratic
//! step interpolation), stopping on the relative decrease of the cost.

/// Why the optimiser stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Stop {
    /// The relative decrease fell below the tolerance.
    Converged,
    /// The objective reported that its output stopped moving ([`Objective::settled`]).
    Settled,
    /// The gradient vanished.
    Stationary,
    /// The iteration limit was reached.
    MaxIter,
    /// The line search found no decrease (at the precision of the cost).
    LineSearch,
    /// The cost or gradient became non-finite.
    NonFinite,
}

/// Outcome of a minimisation.
#[derive(Debug, Clone)]
pub(crate) struct Outcome {
    /// Cost at the start.
    pub f0: f64,
    pub f: f64,
    pub iterations: usize,
    pub evaluations: usize,
    /// Gradient (reverse-pass) evaluations.
    pub gradients: usize,
    pub stop: Stop,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The L-BFGS curvature pairs (s, y, 1 / s.y), oldest first. Kept between
/// neighbouring frames, whose Hessians are alike, so that a warm start's first
/// step is already a quasi-Newton step.
#[derive(Debug, Clone, Default)]
pub(crate) struct History {
    s: Vec<Vec<f64>>,
    y: Vec<Vec<f64>>,
    rho: Vec<f64>,
    /// Initial inverse-Hessian scale s.y / y.y of the newest pair, kept when
    /// the pairs cannot be (a new control grid of the same spacing has a
    /// Hessian of the same scale): the first step is then scaled by it.
    gamma: Option<f64>,
}

impl History {
    fn clear(&mut self) {
        self.s.clear();
        self.y.clear();
        self.rho.clear();
    }

    /// A history without pairs that keeps this one's scale.
    pub fn scale_only(&self) -> History {
        History {
            gamma: self.gamma,
            ..Default::default()
        }
    }
}

/// A cost with its gradient, and a stopping test in the problem's own units.
pub(crate) trait Objective {
    /// Cost at `x`.
    fn value(&mut self, x: &[f64]) -> f64;
    /// Gradient at the point of the latest `value` call, into `g`. Asked
    /// for only where the optimiser goes on from that point: rejected
    /// line-search trials and the final step never pay for it.
    fn gradient(&mut self, g: &mut [f64]);
    /// Called after each evaluation the optimiser keeps (the start, then each
    /// accepted step, which is always the latest evaluation): true stops the
    /// run if that step was a full quasi-Newton step.
    fn settled(&mut self) -> bool {
        false
    }
}

/// An objective from a closure computing the cost and its gradient together.
#[cfg(test)]
pub(crate) struct Smooth<F> {
    f: F,
    g: Vec<f64>,
}

#[cfg(test)]
impl<F: FnMut(&[f64], &mut [f64]) -> f64> Smooth<F> {
    /// Wraps `f(x, g) -> cost`.
    pub fn new(f: F) -> Self {
        Smooth { f, g: Vec::new() }
    }
}

#[cfg(test)]
impl<F: FnMut(&[f64], &mut [f64]) -> f64> Objective for Smooth<F> {
    fn value(&mut self, x: &[f64]) -> f64 {
        self.g.resize(x.len(), 0.0);
        (self.f)(x, &mut self.g)
    }

    fn gradient(&mut self, g: &mut [f64]) {
        g.copy_from_slice(&self.g);
    }
}

/// Minimises `obj` from `x`, in place, starting from (and updating) the
/// curvature pairs `hist`. `first_step` bounds the largest
/// coordinate change of the first iteration.
pub(crate) fn minimize(
    x: &mut [f64],
    obj: &mut impl Objective,
    hist: &mut History,
    max_iter: usize,
    tol: f64,
    first_step: f64,
) -> Outcome {
    const M: usize = 8;
    let n = x.len();
    let mut g = vec![0.0; n];
    let mut f = obj.value(x);
    obj.gradient(&mut g);
    obj.settled();
    let mut evaluations = 1;
    let mut gradients = 1;
    let f0 = f;
    let out = |f: f64, it: usize, (ev, gr): (usize, usize), stop: Stop| Outcome {
        f0,
        f,
        iterations: it,
        evaluations: ev,
        gradients: gr,
        stop,
    };
    if !f.is_finite() || g.iter().any(|v| !v.is_finite()) {
        return out(f, 0, (evaluations, gradients), Stop::NonFinite);
    }
    if hist.s.first().is_some_and(|v| v.len() != n) {
        hist.clear();
    }
    let History {
        s: s_hist,
        y: y_hist,
        rho,
        gamma: kept_gamma,
    } = hist;
    let mut d = vec![0.0; n];
    let mut x_new = vec![0.0; n];
    let mut g_new = vec![0.0; n];
    let mut alpha = [0.0; M];
    for it in 0..max_iter {
        let gmax = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if gmax == 0.0 {
            return out(f, it, (evaluations, gradients), Stop::Stationary);
        }
        // Two-loop recursion: d = -H g.
        d.copy_from_slice(&g);
        for k in (0..s_hist.len()).rev() {
            alpha[k] = rho[k] * dot(&s_hist[k], &d);
            for (di, yi) in d.iter_mut().zip(&y_hist[k]) {
                *di -= alpha[k] * yi;
            }
        }
        let gamma = match s_hist.last() {
            Some(s) => {
                let y = y_hist.last().map(|y| y.as_slice()).unwrap_or(&[]);
                dot(s, y) / dot(y, y)
            }
            None => kept_gamma.unwrap_or(first_step / gmax),
        };
        d.iter_mut().for_each(|v| *v *= -gamma);
        for k in 0..s_hist.len() {
            let b = rho[k] * dot(&y_hist[k], &d);
            for (di, si) in d.iter_mut().zip(&s_hist[k]) {
                *di -= (alpha[k] + b) * si;
            }
        }
        // A quasi-Newton step (curvature pairs known) taken in full is the
        // model's estimate of the way to the minimum: only then may a small
        // move stop the run (a short steepest-descent or backtracked step may not).
        let mut quasi_newton = !s_hist.is_empty();
        let mut slope = dot(&g, &d);
        if slope >= 0.0 {
            quasi_newton = false;
            // Not a descent direction: restart from steepest descent.
            s_hist.clear();
            y_hist.clear();
            rho.clear();
            for (di, gi) in d.iter_mut().zip(&g) {
                *di = -gi * first_step / gmax;
            }
            slope = dot(&g, &d);
        }
        // Armijo backtracking with interpolation.
        let mut t = 1.0;
        let mut accepted = None;
        for _ in 0..30 {
            for ((xn, xi), di) in x_new.iter_mut().zip(x.iter()).zip(&d) {
                *xn = xi + t * di;
            }
            let fnew = obj.value(&x_new);
            evaluations += 1;
            tracing::trace!(step = t, cost = fnew, "line search trial");
            if fnew.is_finite() && fnew <= f + 1e-4 * t * slope {
                accepted = Some(fnew);
                break;
            }
            // Quadratic model through f(0), f'(0), f(t); non-finite -> halve.
            let tq = if fnew.is_finite() {
                -slope * t * t / (2.0 * (fnew - f - slope * t))
            } else {
                0.5 * t
            };
            t = tq.clamp(0.1 * t, 0.5 * t);
        }
        let Some(fnew) = accepted else {
            return out(f, it, (evaluations, gradients), Stop::LineSearch);
        };
        x.copy_from_slice(&x_new);
        let decrease = f - fnew;
        tracing::trace!(iteration = it, cost = fnew, step = t, "lbfgs");
        let f_old = f;
        f = fnew;
        // The stopping tests come before the gradient, which a stop does not need.
        if obj.settled() && quasi_newton && t == 1.0 {
            return out(f, it + 1, (evaluations, gradients), Stop::Settled);
        }
        if decrease <= tol * f_old.abs() {
            return out(f, it + 1, (evaluations, gradients), Stop::Converged);
        }
        obj.gradient(&mut g_new);
        gradients += 1;
        if g_new.iter().any(|v| !v.is_finite()) {
            return out(f, it + 1, (evaluations, gradients), Stop::NonFinite);
        }
        let s: Vec<f64> = d.iter().map(|v| t * v).collect();
        let y: Vec<f64> = g_new.iter().zip(&g).map(|(a, b)| a - b).collect();
        let sy = dot(&s, &y);
        g.copy_from_slice(&g_new);
        if sy > 1e-12 * dot(&y, &y).sqrt() * dot(&s, &s).sqrt() {
            if s_hist.len() == M {
                s_hist.remove(0);
                y_hist.remove(0);
                rho.remove(0);
            }
            *kept_gamma = Some(sy / dot(&y, &y));
            s_hist.push(s);
            y_hist.push(y);
            rho.push(1.0 / sy);
        }
    }
    out(f, max_iter, (evaluations, gradients), Stop::MaxIter)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rosenbrock's valley: the minimum (1, 1) is known exactly.
    #[test]
    fn lbfgs_finds_rosenbrock_minimum() {
        let mut x = vec![-1.2, 1.0];
        let o = minimize(
            &mut x,
            &mut Smooth::new(|x: &[f64], g: &mut [f64]| {
                let (a, b) = (1.0 - x[0], x[1] - x[0] * x[0]);
                g[0] = -2.0 * a - 400.0 * x[0] * b;
                g[1] = 200.0 * b;
                a * a + 100.0 * b * b
            }),
            &mut History::default(),
            200,
            0.0,
            0.5,
        );
        assert!(
            (x[0] - 1.0).abs() < 1e-5 && (x[1] - 1.0).abs() < 1e-5,
            "{x:?} {o:?}"
        );
    }
}
