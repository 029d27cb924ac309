//! The stateful frame-to-frame tracker: control-point grid, L-BFGS on the
//! initial momenta, warm start from the previous frame's momenta.

use super::attachment::{attachment, DataTerms, SourceBuffers, Target};
use super::config::TrackConfig;
use super::lbfgs::{minimize, History, Objective, Stop};
use super::shooting::{hamiltonian, Shooter};
use super::TrackError;
use crate::mesh::{QuadMesh, QuadTopology};
use crate::Vec3;
use std::time::Instant;

/// Result of tracking one frame pair.
#[derive(Debug, Clone)]
pub struct TrackResult {
    /// The moved mesh Phi(M_t) (same connectivity as the source).
    pub mesh: QuadMesh,
    /// L-BFGS iterations.
    pub iterations: usize,
    /// Cost evaluations (forward shooting + attachment each).
    pub evaluations: usize,
    /// Gradient evaluations (reverse shooting pass each), at most
    /// `evaluations`: rejected line-search trials and the final step skip it.
    pub gradients: usize,
    /// Cost (data + regularity) at the starting momenta (zero, or the
    /// previous frame's).
    pub cost_start: f64,
    /// Data term 1/2 d / noise^2 at the optimum.
    pub cost_data: f64,
    /// Regularity 1/2 mu^T K mu at the optimum.
    pub cost_reg: f64,
    /// Normalised attachment distance d (total target mass 1).
    pub distance: f64,
    /// Number of control points.
    pub control_points: usize,
    /// True when this frame started from the previous frame's momenta (on
    /// the same control grid, or transported onto a new one).
    pub warm_started: bool,
    /// Why the optimiser stopped ("converged", "max_iter", ...).
    pub stop: String,
    /// Faces whose orientation flipped (area vector reversed) during the move.
    pub flipped_faces: usize,
    /// Wall time of `track`, ms.
    pub ms: f64,
}

/// Control points and momenta kept between frames.
#[derive(Debug, Clone)]
struct Carry {
    q: Vec<Vec3>,
    mu: Vec<Vec3>,
    /// Bounds of the source the grid was laid over (kept while later sources
    /// stay within half a spacing of them, so the grid cannot drift off).
    lo: Vec3,
    hi: Vec3,
    /// The last frame's L-BFGS curvature pairs.
    hist: History,
}

/// A tracker's warm-start state, kept to restart from it later (opaque).
#[derive(Debug, Clone)]
pub struct WarmStart(Carry);

/// Frame-to-frame tracker (one per sequence): keeps its buffers, its control
/// points and the previous frame's momenta for the warm start.
#[derive(Debug)]
pub struct Tracker {
    cfg: TrackConfig,
    carry: Option<Carry>,
    shooter: Shooter,
    buf: SourceBuffers,
}

/// Most control points a source may need (an organ at the paper's 8 mm
/// spacing needs a few hundred): beyond, tracking is refused, not attempted.
pub const MAX_CONTROL_POINTS: usize = 20_000;

/// Most source vertices tracked. The exact <S,S> over the quads' Gauss
/// points costs the square of the vertex count per evaluation: an outside
/// check measured 0.23 s at 386 vertices, 4.5 s at 5,402, 30.5 s at 20,186
/// and over 5 minutes, with nothing printed, at 60,002. Beyond, tracking is
/// refused up front.
pub const MAX_SOURCE_VERTICES: usize = 20_000;

/// Largest grid whose momenta are transported to a new grid by a dense
/// solve (128 MB); larger grids start from zero momenta.
const MAX_TRANSPORTED: usize = 4_000;

/// Regular grid of control points with `spacing` over the box [lo, hi]
/// (centred; floor(extent / spacing) + 1 points per axis, as Deformetrica).
pub fn control_grid(lo: Vec3, hi: Vec3, spacing: f64) -> Vec<Vec3> {
    let mut axes: [Vec<f64>; 3] = Default::default();
    for a in 0..3 {
        let ext = (hi[a] - lo[a]).max(0.0);
        let n = (ext / spacing).floor() as usize + 1;
        let start = 0.5 * (lo[a] + hi[a]) - 0.5 * (n - 1) as f64 * spacing;
        axes[a] = (0..n).map(|i| start + i as f64 * spacing).collect();
    }
    let mut q = Vec::with_capacity(axes[0].len() * axes[1].len() * axes[2].len());
    for &x in &axes[0] {
        for &y in &axes[1] {
            for &z in &axes[2] {
                q.push(Vec3::new(x, y, z));
            }
        }
    }
    q
}

/// Carries the previous frame's velocity field onto a new control grid:
/// momenta solving K(q', q') mu' = v(q') with v(q') = K(q', q) mu the old
/// field at the new points, so that the new grid starts from (nearly) the
/// same deformation; the L-BFGS scale carries over too. Returns false
/// (zero momenta kept) if K(q', q') is not numerically positive definite or
/// the transported field's energy is over 4x the old one's.
fn transport_momenta(old: &Carry, new: &mut Carry, inv: f64) -> bool {
    let k = |a: &Vec3, b: &Vec3| (-(a - b).norm_squared() * inv).exp();
    let n = new.q.len();
    // The dense n x n solve is for organ-sized grids (hundreds of points).
    if n > MAX_TRANSPORTED {
        return false;
    }
    let kn = nalgebra::DMatrix::from_fn(n, n, |i, j| k(&new.q[i], &new.q[j]));
    let Some(chol) = kn.cholesky() else {
        return false;
    };
    let v = nalgebra::DMatrix::from_fn(n, 3, |i, c| {
        old.q
            .iter()
            .zip(&old.mu)
            .map(|(q, m)| k(&new.q[i], q) * m[c])
            .sum::<f64>()
    });
    let mu = chol.solve(&v);
    // The field's energy mu'^T K' mu' = mu' . v should match the old one's;
    // an ill-conditioned solve that inflates it would be a bad start.
    let energy = |mu: &nalgebra::DMatrix<f64>, v: &nalgebra::DMatrix<f64>| mu.dot(v);
    let kq = nalgebra::DMatrix::from_fn(old.q.len(), old.q.len(), |i, j| k(&old.q[i], &old.q[j]));
    let mu_old = nalgebra::DMatrix::from_fn(old.q.len(), 3, |i, c| old.mu[i][c]);
    let e_old = energy(&mu_old, &(&kq * &mu_old));
    let e_new = energy(&mu, &v);
    if mu.iter().any(|m| !m.is_finite()) || !(e_new <= 4.0 * e_old + 1e-12) {
        return false;
    }
    for (i, m) in new.mu.iter_mut().enumerate() {
        *m = Vec3::new(mu[(i, 0)], mu[(i, 1)], mu[(i, 2)]);
    }
    new.hist = old.hist.scale_only();
    true
}

fn bounds(p: &[Vec3]) -> (Vec3, Vec3) {
    p.iter().fold(
        (Vec3::repeat(f64::INFINITY), Vec3::repeat(f64::NEG_INFINITY)),
        |(lo, hi), v| (lo.inf(v), hi.sup(v)),
    )
}

/// Mean distance between corresponding points of `a` and `b` (mm): how far
/// a mesh's vertices moved.
pub fn mean_motion_mm(a: &[Vec3], b: &[Vec3]) -> f64 {
    a.iter().zip(b).map(|(p, q)| (p - q).norm()).sum::<f64>() / a.len().max(1) as f64
}

/// Faces of `mesh` whose area vector is reversed against `before` (the
/// [`area_vectors`] of a mesh with the same connectivity): turned over, a fold.
/// A face of zero area in `before` has no orientation to lose and is not
/// counted (a collapsed source quad stays zero under the flow and was
/// reported as a fold).
pub fn faces_turned_over(before: &[Vec3], mesh: &QuadMesh) -> usize {
    area_vectors(mesh)
        .iter()
        .zip(before)
        .filter(|(a, b)| **b != Vec3::zeros() && a.dot(b) <= 0.0)
        .count()
}

/// Area vector of each quad, 0.5 (c - a) x (d - b): its normal times its area.
pub fn area_vectors(mesh: &QuadMesh) -> Vec<Vec3> {
    let p = &mesh.positions;
    mesh.topology()
        .quads()
        .iter()
        .map(|q| {
            let [a, b, c, d] = q.map(|i| p[i as usize]);
            0.5 * (c - a).cross(&(d - b))
        })
        .collect()
}

/// Buffers of one cost evaluation.
#[derive(Debug, Default)]
pub(crate) struct Scratch {
    mu: Vec<Vec3>,
    gmu: Vec<Vec3>,
    kmu: Vec<Vec3>,
    gx: Vec<Vec3>,
    /// Moved vertices and attachment terms of the latest evaluation.
    x1: Vec<Vec3>,
    terms: DataTerms,
}

/// One frame pair's cost f(mu0) = 1/2 d(Phi(M_t), T) / noise^2 + 1/2 mu0^T K mu0.
pub(crate) struct Problem<'a> {
    pub target: &'a Target,
    pub topo: &'a QuadTopology,
    pub x0: &'a [Vec3],
    pub q0: &'a [Vec3],
    pub data_scale: f64,
}

impl Problem<'_> {
    /// Cost at the flat momenta `v`; writes the exact gradient of the discrete
    /// cost (reverse mode through the RK2 steps) into `g`.
    #[cfg(test)]
    pub fn eval(
        &self,
        shooter: &mut Shooter,
        buf: &mut SourceBuffers,
        s: &mut Scratch,
        v: &[f64],
        g: &mut [f64],
    ) -> f64 {
        let f = self.value(shooter, buf, s, v);
        self.gradient(shooter, s, g);
        f
    }

    /// Cost at the flat momenta `v` (the forward shooting and the attachment
    /// with its vertex gradient; the reverse pass is left to [`Self::gradient`]).
    pub fn value(
        &self,
        shooter: &mut Shooter,
        buf: &mut SourceBuffers,
        s: &mut Scratch,
        v: &[f64],
    ) -> f64 {
        let nq = self.q0.len();
        for b in [&mut s.mu, &mut s.gmu, &mut s.kmu] {
            b.resize(nq, Vec3::zeros());
        }
        for (m, c) in s.mu.iter_mut().zip(v.chunks_exact(3)) {
            *m = Vec3::new(c[0], c[1], c[2]);
        }
        let x1 = shooter.forward(self.q0, &s.mu, self.x0);
        s.x1.clear();
        s.x1.extend_from_slice(x1);
        s.gx.clear();
        s.gx.resize(self.x0.len(), Vec3::zeros());
        let terms = attachment(
            self.target,
            self.topo,
            x1,
            buf,
            Some((&mut s.gx, self.data_scale)),
        );
        s.terms = terms;
        s.kmu.copy_from_slice(shooter.kernel_momenta());
        let reg: f64 = 0.5 * s.mu.iter().zip(&s.kmu).map(|(a, b)| a.dot(b)).sum::<f64>();
        self.data_scale * terms.distance() + reg
    }

    /// The exact gradient of the discrete cost at the latest [`Self::value`]
    /// point (reverse mode through the RK2 steps, plus K mu), into `g`.
    pub fn gradient(&self, shooter: &mut Shooter, s: &mut Scratch, g: &mut [f64]) {
        shooter.backward(&s.gx, &mut s.gmu);
        for (gc, (a, b)) in g.chunks_exact_mut(3).zip(s.gmu.iter().zip(&s.kmu)) {
            let t = a + b;
            gc.copy_from_slice(&[t.x, t.y, t.z]);
        }
    }
}

/// One frame pair's optimisation: the problem, its buffers, and the moved
/// vertices at the last kept point (the stopping rule and the result).
struct Run<'p, 'a> {
    problem: &'p Problem<'a>,
    shooter: &'p mut Shooter,
    buf: &'p mut SourceBuffers,
    s: Scratch,
    kept: Vec<Vec3>,
    kept_terms: DataTerms,
    tol_mm: f64,
}

impl Objective for Run<'_, '_> {
    fn value(&mut self, v: &[f64]) -> f64 {
        self.problem.value(self.shooter, self.buf, &mut self.s, v)
    }

    fn gradient(&mut self, g: &mut [f64]) {
        self.problem.gradient(self.shooter, &mut self.s, g);
    }

    /// Mean vertex motion since the previous kept point below `tol_mm`.
    fn settled(&mut self) -> bool {
        let moved = if self.kept.len() == self.s.x1.len() {
            mean_motion_mm(&self.kept, &self.s.x1)
        } else {
            f64::INFINITY
        };
        self.kept.clone_from(&self.s.x1);
        self.kept_terms = self.s.terms;
        tracing::trace!(moved_mm = moved, "kept point");
        moved < self.tol_mm
    }
}

impl Tracker {
    /// A tracker with `cfg` (checked).
    pub fn new(cfg: TrackConfig) -> Result<Tracker, TrackError> {
        cfg.validate()?;
        let shooter = Shooter::new(cfg.kernel_width, cfg.timepoints);
        Ok(Tracker {
            cfg,
            carry: None,
            shooter,
            buf: SourceBuffers::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TrackConfig {
        &self.cfg
    }

    /// Forgets the control points and momenta (next frame starts cold).
    pub fn reset(&mut self) {
        self.carry = None;
    }

    /// The warm-start state (control points, momenta, L-BFGS pairs) the next
    /// frame would start from; `None` after a reset.
    pub fn warm_start(&self) -> Option<WarmStart> {
        self.carry.clone().map(WarmStart)
    }

    /// Makes the next frame start from `w` (a state taken by [`Tracker::warm_start`]).
    pub fn set_warm_start(&mut self, w: WarmStart) {
        self.carry = Some(w.0);
    }

    /// Control points in use (empty before the first frame).
    pub fn control_points(&self) -> &[Vec3] {
        self.carry.as_ref().map(|c| c.q.as_slice()).unwrap_or(&[])
    }

    /// Momenta of the last tracked frame pair.
    pub fn momenta(&self) -> &[Vec3] {
        self.carry.as_ref().map(|c| c.mu.as_slice()).unwrap_or(&[])
    }

    fn control_points_for(&self, x: &[Vec3]) -> Result<Carry, TrackError> {
        let (lo, hi) = bounds(x);
        let m = Vec3::repeat(self.cfg.control_margin);
        let s = self.cfg.spacing();
        let too_many = |count: f64| TrackError::TooManyControlPoints {
            count,
            spacing_mm: s,
            extent_mm: (hi - lo).into(),
        };
        // The unpruned grid's size before it is allocated (f64: no overflow).
        let grid: f64 = (0..3)
            .map(|a| ((hi[a] - lo[a] + 2.0 * m[a]).max(0.0) / s).floor() + 1.0)
            .product();
        if !(grid <= 100.0 * MAX_CONTROL_POINTS as f64) {
            return Err(too_many(grid));
        }
        let mut q = control_grid(lo - m, hi + m, s);
        // 0: the full grid (see `TrackConfig::prune_factor`).
        if let Some(f) = self.cfg.prune_factor.filter(|&f| f > 0.0) {
            let r2 = (f * self.cfg.kernel_width).powi(2);
            q.retain(|c| x.iter().any(|p| (p - c).norm_squared() <= r2));
        }
        let n = q.len();
        if n > MAX_CONTROL_POINTS {
            return Err(too_many(n as f64));
        }
        Ok(Carry {
            q,
            mu: vec![Vec3::zeros(); n],
            lo,
            hi,
            hist: History::default(),
        })
    }

    /// Tracks `source` (M_t) onto `target` (the next frame's surface):
    /// returns Phi(M_t) with the costs and counters. Warm-starts from the
    /// previous call's momenta when the source still fits its control grid.
    pub fn track(&mut self, source: &QuadMesh, target: &Target) -> Result<TrackResult, TrackError> {
        let t0 = Instant::now();
        let cfg = self.cfg.clone();
        if target.attachment() != cfg.attachment {
            return Err(TrackError::Config(
                "target was built for a different attachment than the tracker's".into(),
            ));
        }
        let x0 = &source.positions;
        let topo = source.topology().as_ref();
        if x0.is_empty() || topo.quads().is_empty() {
            return Err(TrackError::EmptySource);
        }
        if x0.len() > MAX_SOURCE_VERTICES {
            return Err(TrackError::TooManyVertices(x0.len()));
        }
        if let Some(i) = x0.iter().position(crate::mesh::beyond_world) {
            return Err(TrackError::NonFiniteSource(i));
        }
        let n0 = area_vectors(source);
        let source_area: f64 = n0.iter().map(|n| n.norm()).sum();
        if source_area <= 0.0 {
            return Err(TrackError::EmptySource);
        }
        let ratio = target.area_mm2() / source_area;
        if !(1.0 / 3.0..=3.0).contains(&ratio) {
            return Err(TrackError::ScaleMismatch {
                source_area,
                target_area: target.area_mm2(),
            });
        }
        let initial = attachment(target, source.topology(), x0, &mut self.buf, None);
        if initial.overlap() < 0.05 {
            let centroid = x0.iter().sum::<Vec3>() / x0.len() as f64;
            return Err(TrackError::TooFar {
                offset_mm: (centroid - target.centroid()).norm(),
                overlap: initial.overlap(),
            });
        }
        let inv = 1.0 / (cfg.kernel_width * cfg.kernel_width);
        // Control points: reuse the previous grid (and momenta) while the
        // source fits it; else a new grid, the momenta transported onto it.
        let (lo, hi) = bounds(x0);
        let slack = 0.5 * cfg.spacing();
        let reuse = cfg.warm_start
            && self.carry.as_ref().is_some_and(|c| {
                (0..3).all(|a| (lo[a] - c.lo[a]).abs() <= slack && (hi[a] - c.hi[a]).abs() <= slack)
            });
        let mut transported = false;
        if !reuse {
            let mut fresh = self.control_points_for(x0)?;
            if let Some(old) = self.carry.as_ref().filter(|_| cfg.warm_start) {
                transported = transport_momenta(old, &mut fresh, inv);
            }
            self.carry = Some(fresh);
        }
        let Some(carry) = self.carry.as_mut() else {
            return Err(TrackError::EmptySource);
        };
        let q0 = carry.q.clone();
        let nq = q0.len();
        let data_scale = 0.5 / (cfg.noise_std * cfg.noise_std);
        let mut flat: Vec<f64> = carry.mu.iter().flat_map(|m| [m.x, m.y, m.z]).collect();
        let shooter = &mut self.shooter;
        let buf = &mut self.buf;
        let problem = Problem {
            target,
            topo,
            x0,
            q0: &q0,
            data_scale,
        };
        let mut run = Run {
            problem: &problem,
            shooter,
            buf,
            s: Scratch::default(),
            kept: Vec::new(),
            kept_terms: DataTerms::default(),
            tol_mm: cfg.step_tolerance_mm,
        };
        let outcome = minimize(
            &mut flat,
            &mut run,
            &mut carry.hist,
            cfg.max_iter,
            cfg.tolerance,
            0.2,
        );
        let (x1, terms) = (std::mem::take(&mut run.kept), run.kept_terms);
        if outcome.stop == Stop::NonFinite || !outcome.f.is_finite() {
            self.carry = None;
            return Err(TrackError::NonFinite {
                iteration: outcome.iterations,
            });
        }
        for (m, c) in carry.mu.iter_mut().zip(flat.chunks_exact(3)) {
            *m = Vec3::new(c[0], c[1], c[2]);
        }
        if x1.iter().any(|p| !p.iter().all(|c| c.is_finite())) {
            self.carry = None;
            return Err(TrackError::NonFinite {
                iteration: outcome.iterations,
            });
        }
        let cost_reg = hamiltonian(&q0, &carry.mu, inv);
        let mesh = source.with_positions(x1)?;
        let flipped_faces = faces_turned_over(&n0, &mesh);
        if terms.overlap() < 0.5 {
            self.carry = None;
            return Err(TrackError::NotConverged {
                overlap: terms.overlap(),
                iterations: outcome.iterations,
            });
        }
        let stop = match outcome.stop {
            Stop::Converged => "converged",
            Stop::Settled => "settled",
            Stop::Stationary => "stationary",
            Stop::MaxIter => "max_iter",
            Stop::LineSearch => "line_search",
            Stop::NonFinite => "non_finite",
        };
        Ok(TrackResult {
            mesh,
            iterations: outcome.iterations,
            evaluations: outcome.evaluations,
            gradients: outcome.gradients,
            cost_start: outcome.f0,
            cost_data: data_scale * terms.distance(),
            cost_reg,
            distance: terms.distance(),
            control_points: nq,
            warm_started: reuse || transported,
            stop: stop.to_string(),
            flipped_faces,
            ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::attachment::tests::dense_surface;
    use super::super::lbfgs::{minimize, History, Smooth};
    use super::*;
    use crate::mesh::cube_sphere;

    /// A source quad collapsed to a point (zero area vector) is not a
    /// flipped face; a quad really turned over still is.
    #[test]
    fn zero_area_source_faces_are_not_counted_as_flipped() {
        let m = cube_sphere(4, 30.0, Vec3::zeros());
        let q = m.topology().quads()[10];
        let centre = q.iter().map(|&i| m.positions[i as usize]).sum::<Vec3>() / 4.0;
        let mut p = m.positions.clone();
        q.iter().for_each(|&i| p[i as usize] = centre);
        let collapsed = m.with_positions(p).expect("same topology");
        let before = area_vectors(&collapsed);
        assert_eq!(before[10], Vec3::zeros());
        assert_eq!(faces_turned_over(&before, &collapsed), 0);
        // Against reversed area vectors every other face is turned over.
        let reversed: Vec<Vec3> = before.iter().map(|b| -b).collect();
        assert_eq!(faces_turned_over(&reversed, &collapsed), before.len() - 1);
    }

    /// `prune_factor` 0 (how a TOML file asks for it) keeps the paper's full
    /// control grid, as `None` does; the default 1.0 drops the far corners of
    /// the grid laid over a ball's bounding box (the grid: 6^3 nodes at the
    /// 8 mm spacing over a 40 mm box; the corners are 17 mm from the ball).
    #[test]
    fn prune_factor_zero_keeps_the_full_grid() {
        let ball = cube_sphere(6, 20.0, Vec3::zeros());
        let points = |f: Option<f64>| {
            let cfg = TrackConfig {
                prune_factor: f,
                ..Default::default()
            };
            cfg.validate().unwrap();
            let t = Tracker::new(cfg).unwrap();
            t.control_points_for(&ball.positions).unwrap().q.len()
        };
        assert_eq!(points(None), 216);
        assert_eq!(points(Some(0.0)), 216);
        assert!(points(Some(1.0)) < 216, "{}", points(Some(1.0)));
    }

    /// The whole frame-pair cost (RK2 shooting + attachment + regularity)
    /// against central finite differences along random directions of mu0:
    /// relative error <= 1e-5 (the bar).
    #[test]
    fn cost_gradient_matches_finite_differences() {
        for kind in [
            super::super::Attachment::PointCloud,
            super::super::Attachment::Varifold,
        ] {
            let cfg = TrackConfig {
                attachment: kind,
                ..Default::default()
            };
            let target = Target::from_surface(
                &dense_surface(24, 20.0, |p| Vec3::new(1.08 * p.x, 0.96 * p.y, 0.97 * p.z)),
                &cfg,
            )
            .unwrap();
            let src = cube_sphere(4, 20.0, Vec3::zeros());
            let q0 = control_grid(Vec3::repeat(-20.0), Vec3::repeat(20.0), 8.0);
            let problem = Problem {
                target: &target,
                topo: src.topology(),
                x0: &src.positions,
                q0: &q0,
                data_scale: 0.5e8,
            };
            let mut sh = Shooter::new(8.0, 15);
            let mut buf = SourceBuffers::default();
            let mut s = Scratch::default();
            let v: Vec<f64> = (0..3 * q0.len())
                .map(|i| 0.3 * (i as f64 * 0.37).sin())
                .collect();
            let mut g = vec![0.0; v.len()];
            let mut g2 = vec![0.0; v.len()];
            problem.eval(&mut sh, &mut buf, &mut s, &v, &mut g);
            for dir in 0..3 {
                let d: Vec<f64> = (0..v.len())
                    .map(|i| ((i * 3 + dir * 17) as f64).sin())
                    .collect();
                // Large enough that rounding in the ~1e6-sized attachment sums
                // (~1e-9 absolute) stays below the bar; O(eps^2) truncation ~1e-7.
                let eps = 1e-3;
                let mut at = |t: f64| {
                    let w: Vec<f64> = v.iter().zip(&d).map(|(a, b)| a + t * b).collect();
                    problem.eval(&mut sh, &mut buf, &mut s, &w, &mut g2)
                };
                let fd = (at(eps) - at(-eps)) / (2.0 * eps);
                let an: f64 = g.iter().zip(&d).map(|(a, b)| a * b).sum();
                let rel = (fd - an).abs() / an.abs();
                assert!(
                    rel < 1e-5,
                    "{kind:?} dir {dir}: fd {fd} analytic {an} rel {rel}"
                );
            }
        }
    }

    /// Why the known scaling is recovered to ~1.05 mm, not the 0.6,
    /// at the paper's kernel width (8 mm): the true scaling is not the
    /// minimiser of the paper's cost. Momenta fitted to the *true* scaled
    /// vertex positions (landmarks, err < 0.05 mm) cost more under the
    /// surface cost (measured: 140 = data 51 + regularity 89) than the
    /// surface optimum (85 = 46 + 39), and L-BFGS started from the truth
    /// slides away from it to ~1.05 mm: the data term cannot see tangential
    /// motion and the 8 mm kernel's minimum-norm field is not the affine one.
    /// (At kernel width 16 mm the tracker lands 0.52 mm from the truth.)
    /// `#[ignore]`: ~10 s (a 300-iteration landmark fit).
    #[test]
    #[ignore = "full-size problem, ~10 s"]
    fn true_scaling_is_not_the_paper_costs_minimum() {
        use crate::simulate::shapes::Shape;
        let shape = Shape::Bladder;
        let on_shape = |p: Vec3| {
            let d = p.normalize();
            let (mut lo, mut hi) = (0.0, 200.0);
            for _ in 0..60 {
                let m = 0.5 * (lo + hi);
                if shape.contains(m * d) {
                    lo = m
                } else {
                    hi = m
                }
            }
            0.5 * (lo + hi) * d
        };
        let scaled = |p: Vec3| Vec3::new(1.08 * p.x, 0.96 * p.y, 0.97 * p.z);
        let unit = cube_sphere(8, 1.0, Vec3::zeros());
        let src = unit
            .with_positions(unit.positions.iter().map(|&p| on_shape(p)).collect())
            .unwrap();
        let mut dense = cube_sphere(48, 1.0, Vec3::zeros()).triangulate();
        dense
            .positions
            .iter_mut()
            .for_each(|p| *p = scaled(on_shape(*p)));
        let cfg = TrackConfig::default();
        let target = Target::from_surface(&dense, &cfg).unwrap();
        let q0 = Tracker::new(cfg.clone())
            .unwrap()
            .control_points_for(&src.positions)
            .unwrap()
            .q;
        let problem = Problem {
            target: &target,
            topo: src.topology(),
            x0: &src.positions,
            q0: &q0,
            data_scale: 0.5 / (cfg.noise_std * cfg.noise_std),
        };
        let truth: Vec<Vec3> = src.positions.iter().map(|&p| scaled(p)).collect();
        let err = |x: &[Vec3]| {
            x.iter()
                .zip(&truth)
                .map(|(a, b)| (a - b).norm())
                .sum::<f64>()
                / truth.len() as f64
        };
        let mut sh = Shooter::new(cfg.kernel_width, cfg.timepoints);
        // Landmark fit: 1e4 / N sum |x1 - truth|^2 + 1/2 mu^T K mu.
        let mut v = vec![0.0; 3 * q0.len()];
        let mut mu = vec![Vec3::zeros(); q0.len()];
        let mut gm = vec![Vec3::zeros(); q0.len()];
        let w = 1e4 / truth.len() as f64;
        let mut landmarks = |v: &[f64], g: &mut [f64]| -> f64 {
            for (m, c) in mu.iter_mut().zip(v.chunks_exact(3)) {
                *m = Vec3::new(c[0], c[1], c[2]);
            }
            let x1 = sh.forward(&q0, &mu, &src.positions).to_vec();
            let gx: Vec<Vec3> = x1
                .iter()
                .zip(&truth)
                .map(|(a, b)| 2.0 * w * (a - b))
                .collect();
            sh.backward(&gx, &mut gm);
            let kmu = sh.kernel_momenta();
            let mut f: f64 = x1
                .iter()
                .zip(&truth)
                .map(|(a, b)| w * (a - b).norm_squared())
                .sum();
            for (i, gc) in g.chunks_exact_mut(3).enumerate() {
                f += 0.5 * mu[i].dot(&kmu[i]);
                let t = gm[i] + kmu[i];
                gc.copy_from_slice(&[t.x, t.y, t.z]);
            }
            f
        };
        minimize(
            &mut v,
            &mut Smooth::new(&mut landmarks),
            &mut History::default(),
            300,
            0.0,
            0.2,
        );
        let mut buf = SourceBuffers::default();
        let mut s = Scratch::default();
        let mut g = vec![0.0; v.len()];
        let at_truth = problem.eval(&mut sh, &mut buf, &mut s, &v, &mut g);
        let err_truth = err(&s.x1);
        assert!(
            err_truth < 0.05,
            "landmark fit is {err_truth} mm off the truth"
        );
        let mut surface = |x: &[f64], g: &mut [f64]| problem.eval(&mut sh, &mut buf, &mut s, x, g);
        let o = minimize(
            &mut v,
            &mut Smooth::new(&mut surface),
            &mut History::default(),
            150,
            0.0,
            0.2,
        );
        problem.eval(&mut sh, &mut buf, &mut s, &v, &mut g);
        let err_min = err(&s.x1);
        eprintln!(
            "cost at the truth {at_truth:.1} ({err_truth:.4} mm), after L-BFGS {:.1} ({err_min:.4} mm)",
            o.f
        );
        assert!(o.f < 0.8 * at_truth, "the truth should cost clearly more");
        assert!(
            err_min > 0.6,
            "the cost's minimum is {err_min} mm from the truth"
        );
    }
}
