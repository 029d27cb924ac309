//! Log-Euclidean polyaffine transformations (Arsigny et al. 2009), restricted
//! to the paper's simulation: one volume-preserving component-wise scaling per
//! region, fused in the log domain with normalised sigmoid weights.
//!
//! Region i with scaling `S_i = diag(exp(l_i))` about its centre `c_i` has the
//! velocity `v_i(x) = diag(l_i) (x - c_i)` (its matrix logarithm); the fused
//! stationary velocity field is `v(x) = sum_i w_i(x) v_i(x) / sum_i w_i(x)` with
//! `w_i = 2 / (1 + exp(0.1 d_i(x)))`, and `T(., s) = exp(s v)` is its flow at
//! time `s`. The inverse `T(., s)^-1 = exp(-s v)` is the flow of `-v`: both are
//! integrated with classical Runge-Kutta (METHOD.md §6).

use crate::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Slope of the sigmoid weights per mm of distance to a region (paper's 0.1).
pub const WEIGHT_RATE_PER_MM: f64 = 0.1;

/// RK4 steps per unit of flow time. The weights' kink on the wedge planes
/// lowers the order, but 2 steps per unit still keep the trajectory error
/// below 2e-3 mm at amplitude 1.25 with the sagging floor (measured against
/// 200 steps): far below any voxel, and the flow is the bulk of a frame's cost.
const RK4_STEPS_PER_UNIT: f64 = 2.0;

/// Where a region lies, relative to the rest shape's centre. The four wedges
/// are the 90-degree sectors about the y axis cut by the planes z = x and
/// z = -x; they partition space (and so the organ) without overlap.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RegionKind {
    /// z >= |x| (the dome).
    Top,
    /// -z >= |x| (the floor).
    Bottom,
    /// -x >= |z|.
    Left,
    /// x >= |z|.
    Right,
    /// All of space (distance 0 everywhere): a single global affine.
    Whole,
}

impl RegionKind {
    /// Name used in truth.json and messages.
    pub fn name(self) -> &'static str {
        match self {
            RegionKind::Top => "top",
            RegionKind::Bottom => "bottom",
            RegionKind::Left => "left",
            RegionKind::Right => "right",
            RegionKind::Whole => "whole",
        }
    }

    /// True when `p` (mm, relative to the shape centre) lies in the region
    /// (closed: points on a dividing plane belong to both neighbours).
    pub fn contains(self, p: Vec3) -> bool {
        self.distance(p) == 0.0
    }

    /// Euclidean distance (mm) from `p` (relative to the shape centre) to the
    /// region, 0 inside: a wedge is a quadrant in the rotated orthonormal
    /// coordinates ((z - x), (z + x)) / sqrt 2 of the xz-plane.
    pub fn distance(self, p: Vec3) -> f64 {
        self.distance_and_gradient(p).0
    }

    /// The distance and its gradient (zero inside the region).
    pub fn distance_and_gradient(self, p: Vec3) -> (f64, Vec3) {
        // (u, w) = sqrt 2 x the orthonormal wedge coordinates, with gradients.
        let (gu, gw) = match self {
            RegionKind::Top => (Vec3::new(-1.0, 0.0, 1.0), Vec3::new(1.0, 0.0, 1.0)),
            RegionKind::Bottom => (Vec3::new(-1.0, 0.0, -1.0), Vec3::new(1.0, 0.0, -1.0)),
            RegionKind::Right => (Vec3::new(1.0, 0.0, -1.0), Vec3::new(1.0, 0.0, 1.0)),
            RegionKind::Left => (Vec3::new(-1.0, 0.0, -1.0), Vec3::new(-1.0, 0.0, 1.0)),
            RegionKind::Whole => return (0.0, Vec3::zeros()),
        };
        let (a, b) = (gu.dot(&p).min(0.0), gw.dot(&p).min(0.0));
        let d2 = 0.5 * (a * a + b * b);
        if d2 == 0.0 {
            return (0.0, Vec3::zeros());
        }
        let d = d2.sqrt();
        // d^2 = (a^2 + b^2) / 2, so grad d = (a grad u + b grad w) / (2 d).
        (d, (a * gu + b * gw) / (2.0 * d))
    }
}

/// One region with its component-wise scaling (at amplitude 1).
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    /// Where the region is.
    pub kind: RegionKind,
    /// Centre of the scaling (mm, shape frame): the centroid of the region's
    /// part of the rest shape.
    pub centre: Vec3,
    /// Natural logarithms of the scale factors along x, y, z (sum 0: det 1).
    pub log_scale: Vec3,
}

impl Region {
    /// The affine exp(a log A) as a homogeneous 4x4 matrix (row major):
    /// `x -> c + diag(exp(a l)) (x - c)`.
    pub fn affine(&self, amplitude: f64) -> [[f64; 4]; 4] {
        let mut m = [[0.0; 4]; 4];
        for (a, row) in m.iter_mut().take(3).enumerate() {
            let s = (amplitude * self.log_scale[a]).exp();
            row[a] = s;
            row[3] = (1.0 - s) * self.centre[a];
        }
        m[3][3] = 1.0;
        m
    }
}

/// The sigmoid weight of a region at distance `d` mm, 2 / (1 + exp(0.1 d)),
/// written with exp(-0.1 d) so it cannot overflow.
fn weight(d: f64) -> f64 {
    let e = (-WEIGHT_RATE_PER_MM * d).exp();
    2.0 * e / (1.0 + e)
}

/// d weight / d distance = -0.1 w (1 - w / 2).
fn weight_slope(w: f64) -> f64 {
    -WEIGHT_RATE_PER_MM * w * (1.0 - 0.5 * w)
}

/// The fused log-Euclidean polyaffine velocity field of a set of regions.
#[derive(Debug, Clone, PartialEq)]
pub struct PolyAffine {
    /// The regions (non-overlapping).
    pub regions: Vec<Region>,
}

impl PolyAffine {
    /// Normalised weights w_i(x) / sum_j w_j(x) at `p` (shape frame).
    pub fn weights(&self, p: Vec3) -> Vec<f64> {
        let w: Vec<f64> = self
            .regions
            .iter()
            .map(|r| weight(r.kind.distance(p)))
            .collect();
        let sum: f64 = w.iter().sum();
        w.iter().map(|x| x / sum.max(f64::MIN_POSITIVE)).collect()
    }

    /// Fused velocity sum_i w_i(x) log A_i (x) at `p` (mm per unit flow time).
    pub fn velocity(&self, p: Vec3) -> Vec3 {
        let mut num = Vec3::zeros();
        let mut den = 0.0;
        for r in &self.regions {
            let w = weight(r.kind.distance(p));
            num += w * r.log_scale.component_mul(&(p - r.centre));
            den += w;
        }
        // den == 0 only 7 m away from every region: no motion there.
        num / den.max(f64::MIN_POSITIVE)
    }

    /// Fused velocity and its divergence at `p`. With W = sum_j w_j and
    /// vbar = v(p): div v = sum_i (w_i tr L_i + grad w_i . (v_i - vbar)) / W,
    /// non-zero where the weights vary although every tr L_i = 0.
    pub fn velocity_and_divergence(&self, p: Vec3) -> (Vec3, f64) {
        let mut num = Vec3::zeros();
        let mut den = 0.0;
        let mut trace = 0.0;
        for r in &self.regions {
            let w = weight(r.kind.distance(p));
            num += w * r.log_scale.component_mul(&(p - r.centre));
            den += w;
            trace += w * r.log_scale.sum();
        }
        let den = den.max(f64::MIN_POSITIVE);
        let v = num / den;
        let mut div = trace;
        for r in &self.regions {
            let (d, gd) = r.kind.distance_and_gradient(p);
            if d > 0.0 {
                let vi = r.log_scale.component_mul(&(p - r.centre));
                div += weight_slope(weight(d)) * gd.dot(&(vi - v));
            }
        }
        (v, div / den)
    }

    /// Flow of the velocity field for time `t` from `p`: `T(p, t)` for t > 0,
    /// the inverse `T(., -t)^-1 (p)` for t < 0 (RK4, fixed steps).
    pub fn flow(&self, p: Vec3, t: f64) -> Vec3 {
        self.flow_steps(p, t, steps_for(t))
    }

    /// [`PolyAffine::flow`] with an explicit number of RK4 steps.
    pub fn flow_steps(&self, mut p: Vec3, t: f64, steps: usize) -> Vec3 {
        if t == 0.0 {
            return p;
        }
        let h = t / steps as f64;
        for _ in 0..steps {
            let k1 = self.velocity(p);
            let k2 = self.velocity(p + 0.5 * h * k1);
            let k3 = self.velocity(p + 0.5 * h * k2);
            let k4 = self.velocity(p + h * k3);
            p += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
        }
        p
    }

    /// Relative volume change V(T(S, a)) / V(S) of a solid sampled by the
    /// points `inside` (a uniform lattice of it), for each amplitude
    /// `a = k * a_max / n`, k = 0..=n: the mean Jacobian determinant, from
    /// d log J / dt = div v along each trajectory (RK4 on (x, log J)).
    pub fn volume_ratios(&self, inside: &[Vec3], a_max: f64, n: usize) -> Vec<f64> {
        let h = a_max / n as f64;
        let sums = inside
            .par_iter()
            .map(|&x0| {
                let mut x = x0;
                let mut log_j = 0.0;
                let mut js = Vec::with_capacity(n + 1);
                js.push(1.0);
                for _ in 0..n {
                    let (k1, d1) = self.velocity_and_divergence(x);
                    let (k2, d2) = self.velocity_and_divergence(x + 0.5 * h * k1);
                    let (k3, d3) = self.velocity_and_divergence(x + 0.5 * h * k2);
                    let (k4, d4) = self.velocity_and_divergence(x + h * k3);
                    x += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
                    log_j += h / 6.0 * (d1 + 2.0 * d2 + 2.0 * d3 + d4);
                    js.push(log_j.exp());
                }
                js
            })
            .reduce(
                || vec![0.0; n + 1],
                |a, b| a.iter().zip(&b).map(|(x, y)| x + y).collect(),
            );
        let count = inside.len().max(1) as f64;
        sums.into_iter().map(|s| s / count).collect()
    }
}

/// Number of RK4 steps for flow time `t`.
pub fn steps_for(t: f64) -> usize {
    (t.abs() * RK4_STEPS_PER_UNIT).ceil().max(1.0) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    fn four() -> PolyAffine {
        let mk = |kind, c: [f64; 3], l: [f64; 3]| Region {
            kind,
            centre: Vec3::from(c),
            log_scale: Vec3::from(l),
        };
        PolyAffine {
            regions: vec![
                mk(RegionKind::Top, [0.0, 0.0, 12.0], [0.1, 0.05, -0.15]),
                mk(RegionKind::Bottom, [0.0, 0.0, -11.0], [-0.2, -0.2, 0.4]),
                mk(RegionKind::Left, [-14.0, 0.0, 0.0], [0.12, 0.0, -0.12]),
                mk(RegionKind::Right, [14.0, 0.0, 0.0], [0.12, 0.0, -0.12]),
            ],
        }
    }

    #[test]
    fn wedge_distances_are_euclidean() {
        // (3, 0, 1) is in the right wedge; its distance to the top wedge is the
        // distance to the plane z = x, |1 - 3| / sqrt 2; to the left wedge it is
        // the distance to the apex line (the y axis), sqrt(10).
        let p = Vec3::new(3.0, 5.0, 1.0);
        assert_eq!(RegionKind::Right.distance(p), 0.0);
        assert!((RegionKind::Top.distance(p) - 2.0 / 2f64.sqrt()).abs() < 1e-12);
        assert!((RegionKind::Left.distance(p) - 10f64.sqrt()).abs() < 1e-12);
        assert!((RegionKind::Bottom.distance(p) - 4.0 / 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn weights_match_the_sigmoid_and_sum_to_one() {
        let pa = four();
        let p = Vec3::new(3.0, 5.0, 1.0);
        let w = pa.weights(p);
        let raw: Vec<f64> = pa
            .regions
            .iter()
            .map(|r| 2.0 / (1.0 + (0.1 * r.kind.distance(p)).exp()))
            .collect();
        let s: f64 = raw.iter().sum();
        for (a, b) in w.iter().zip(&raw) {
            assert!((a - b / s).abs() < 1e-12);
        }
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn inverse_flow_undoes_forward_flow() {
        // exp(-v) o exp(v) = id; RK4 at 2 steps per unit errs by ~1e-3 mm
        // (the weights' kink on the wedge planes), so 0.01 mm is the bound.
        let pa = four();
        for p in [
            Vec3::new(20.0, 3.0, -20.0),
            Vec3::new(-30.0, 10.0, 5.0),
            Vec3::new(1.0, -25.0, 26.0),
        ] {
            let q = pa.flow(pa.flow(p, 1.0), -1.0);
            assert!((q - p).norm() < 0.01, "{p} -> {q}");
            // And the fixed-step result agrees with a 60x finer integration.
            let fine = pa.flow_steps(p, 1.0, 120);
            assert!((pa.flow(p, 1.0) - fine).norm() < 0.01);
        }
    }

    #[test]
    fn divergence_matches_finite_differences() {
        // Central differences with step 1e-4 mm err by O(1e-8) on this smooth
        // field (away from the wedge planes, where the weights have a kink).
        let pa = four();
        for p in [
            Vec3::new(20.0, 3.0, -7.0),
            Vec3::new(-30.0, 10.0, 5.0),
            Vec3::new(4.0, -25.0, 26.0),
            Vec3::new(-3.0, 1.0, -20.0),
        ] {
            let (v, div) = pa.velocity_and_divergence(p);
            assert!((v - pa.velocity(p)).norm() < 1e-12);
            let e = 1e-4;
            let mut fd = 0.0;
            for a in 0..3 {
                let mut d = Vec3::zeros();
                d[a] = e;
                fd += (pa.velocity(p + d)[a] - pa.velocity(p - d)[a]) / (2.0 * e);
            }
            assert!((div - fd).abs() < 1e-6, "div {div} vs fd {fd} at {p}");
        }
    }

    #[test]
    fn single_region_flow_is_the_affine() {
        // One region: normalised weight 1 everywhere, so exp(v) is exactly A.
        let r = Region {
            kind: RegionKind::Top,
            centre: Vec3::new(1.0, 2.0, 3.0),
            log_scale: Vec3::new(0.2, -0.05, -0.15),
        };
        let a = r.affine(1.0);
        let pa = PolyAffine { regions: vec![r] };
        let p = Vec3::new(-20.0, 15.0, -30.0);
        let q = pa.flow(p, 1.0);
        for i in 0..3 {
            let expect = a[i][0] * p.x + a[i][1] * p.y + a[i][2] * p.z + a[i][3];
            assert!((q[i] - expect).abs() < 1e-5, "{q} vs affine");
        }
    }
}
