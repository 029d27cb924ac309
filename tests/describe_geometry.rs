//! Descriptors against independently known truth: sphere and ellipsoid
//! curvature in closed form, a cube's right angles, exact scalings and rigid
//! motions.

mod describe_common;

use nalgebra::{Rotation3, Unit};
use organflow::describe::{DescribeConfig, DescriptorSolver, Descriptors};
use organflow::mesh::{cube_sphere, QuadMesh, QuadTopology};
use organflow::Vec3;
use std::sync::Arc;

fn describe(mesh: &QuadMesh, reference: Option<&Descriptors>) -> Descriptors {
    DescriptorSolver::new(DescribeConfig::default())
        .compute(mesh, reference, None)
        .expect("valid mesh")
}

/// Mean and max of |H r - 1| over the vertices of a cube sphere of radius r.
fn sphere_error(n: usize, r: f64) -> (usize, f64, f64) {
    let m = cube_sphere(n, r, Vec3::new(3.0, -2.0, 5.0));
    let h = describe(&m, None).mean_curvature.values;
    let err: Vec<f64> = h.iter().map(|h| (h * r - 1.0).abs()).collect();
    let mean = err.iter().sum::<f64>() / err.len() as f64;
    (
        m.positions.len(),
        mean,
        err.iter().cloned().fold(0.0, f64::max),
    )
}

#[test]
fn ball_mean_curvature_is_one_over_r() {
    // Issue targets: 3 % at 350 vertices, 1.5 % at 1,400. We use the next
    // coarser cube spheres (296 and 1,352 vertices), which is stricter. The
    // vertices lie exactly on the sphere, so the error is the estimator's own.
    let (nv, mean, max) = sphere_error(7, 30.0);
    println!("cube sphere {nv} vertices: mean rel err {mean:.4}, max {max:.4}");
    assert_eq!(nv, 296);
    assert!(
        mean <= 0.03,
        "{nv} vertices: mean rel err {mean} (max {max})"
    );
    let (nv, mean, max) = sphere_error(15, 30.0);
    println!("cube sphere {nv} vertices: mean rel err {mean:.4}, max {max:.4}");
    assert_eq!(nv, 1352);
    assert!(
        mean <= 0.015,
        "{nv} vertices: mean rel err {mean} (max {max})"
    );
}

#[test]
fn curvature_sign_does_not_follow_orientation() {
    // Positive on convex parts of an outward surface; with every quad
    // flipped (inward normals, as other tools may write) it is still
    // positive there: the enclosed volume's sign says which side is out.
    let m = cube_sphere(7, 30.0, Vec3::zeros());
    let flipped: Vec<[u32; 4]> = m
        .topology()
        .quads()
        .iter()
        .map(|&[a, b, c, d]| [a, d, c, b])
        .collect();
    let topo = Arc::new(QuadTopology::new(m.positions.len(), flipped).unwrap());
    let inward = QuadMesh::new(topo, m.positions.clone()).unwrap();
    let h_out = describe(&m, None).mean_curvature.values;
    let h_in = describe(&inward, None).mean_curvature.values;
    for (a, b) in h_out.iter().zip(&h_in) {
        assert!(*a > 0.0, "outward sphere has H = {a}");
        // Same geometry, opposite normals: the same value to rounding.
        assert!((a - b).abs() < 1e-9 * a, "H {a} vs flipped {b}");
    }
}

#[test]
fn curvature_sign_is_decided_per_surface() {
    let (m, nb) = describe_common::two_spheres_small_inward(7);
    let d = describe(&m, None);
    for (v, h) in d.mean_curvature.values.iter().enumerate() {
        let r = if v < nb { 30.0 } else { 10.0 };
        assert!((h * r - 1.0).abs() < 0.02, "vertex {v}: H r = {}", h * r);
    }
    assert_eq!(d.flat_components, 0);
}

/// Closed-form mean curvature of x^2/a^2 + y^2/b^2 + z^2/c^2 = 1 at a point
/// on it (from H = (|g|^2 tr D - g^T D g) / (2 |g|^3), g = (x/a^2, y/b^2,
/// z/c^2), D = diag(1/a^2, 1/b^2, 1/c^2), simplified on the surface).
fn ellipsoid_h([a, b, c]: [f64; 3], p: &Vec3) -> f64 {
    let q = p.x.powi(2) / a.powi(4) + p.y.powi(2) / b.powi(4) + p.z.powi(2) / c.powi(4);
    (p.norm_squared() - a * a - b * b - c * c).abs() / (2.0 * (a * b * c).powi(2) * q.powf(1.5))
}

#[test]
fn closed_form_ellipsoid_curvature_checks_out() {
    // Sphere: 1/r. Pole (0, 0, c): principal curvatures c/a^2 and c/b^2.
    assert!((ellipsoid_h([30.0; 3], &Vec3::new(0.0, 18.0, 24.0)) - 1.0 / 30.0).abs() < 1e-15);
    let (a, b, c) = (34.0, 24.0, 17.0);
    let pole = ellipsoid_h([a, b, c], &Vec3::new(0.0, 0.0, c));
    assert!((pole - 0.5 * (c / (a * a) + c / (b * b))).abs() < 1e-15);
}

fn pearson(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx).powi(2);
        syy += (b - my).powi(2);
    }
    sxy / (sxx * syy).sqrt()
}

/// A cube sphere stretched onto an ellipsoid (vertices exactly on it).
fn ellipsoid(n: usize, axes: [f64; 3]) -> QuadMesh {
    let s = cube_sphere(n, 1.0, Vec3::zeros());
    let pos = s
        .positions
        .iter()
        .map(|p| Vec3::new(axes[0] * p.x, axes[1] * p.y, axes[2] * p.z))
        .collect();
    s.with_positions(pos).unwrap()
}

#[test]
fn ellipsoid_mean_curvature_correlates_with_closed_form() {
    // Issue target: Pearson >= 0.97 (296 vertices, coarser than the 350 used).
    let axes = [34.0, 24.0, 17.0];
    let m = ellipsoid(7, axes);
    let h = describe(&m, None).mean_curvature.values;
    let truth: Vec<f64> = m.positions.iter().map(|p| ellipsoid_h(axes, p)).collect();
    let r = pearson(&h, &truth);
    println!("ellipsoid 296 vertices: Pearson {r:.4}");
    assert!(r >= 0.97, "Pearson {r}");
}

#[test]
fn cube_corners_have_right_dihedral_angles_and_known_edges() {
    // cube_sphere(1, r) is a cube with corners on the sphere: three mutually
    // perpendicular faces at every vertex, edges 2 r / sqrt(3).
    let r = 10.0;
    let d = describe(&cube_sphere(1, r, Vec3::zeros()), None);
    for (&t, &e) in d
        .max_dihedral_deg
        .values
        .iter()
        .zip(&d.neighbour_distance.values)
    {
        assert!((t - 90.0).abs() < 1e-9, "dihedral {t}");
        assert!((e - 2.0 * r / 3f64.sqrt()).abs() < 1e-12, "edge {e}");
    }
    assert_eq!(d.degenerate_faces, 0);
}

fn transformed(m: &QuadMesh, f: impl Fn(&Vec3) -> Vec3) -> QuadMesh {
    m.with_positions(m.positions.iter().map(f).collect())
        .unwrap()
}

#[test]
fn scaled_copy_elongates_by_five_percent_everywhere() {
    // d scales by 1.1 exactly, so E = 0.1 / 2 = 0.05 at every vertex (issue:
    // +- 0.005); dihedral angles are scale-invariant (distortion 0).
    let m = ellipsoid(7, [34.0, 24.0, 17.0]);
    let reference = describe(&m, None);
    let d = describe(&transformed(&m, |p| 1.1 * p), Some(&reference));
    for &e in &d.elongation.unwrap().values {
        assert!((e - 0.05).abs() <= 0.005, "elongation {e}");
        assert!((e - 0.05).abs() <= 1e-12, "exact up to rounding: {e}");
    }
    for &x in &d.distortion_deg.unwrap().values {
        assert!(x <= 1e-6, "distortion {x}");
    }
}

#[test]
fn rigid_motion_leaves_no_elongation_or_distortion() {
    // Irregular jitter (0..0.3 mm) so no quad has two equal diagonals: the
    // shorter-diagonal split is then the same after the motion and H too.
    let m = ellipsoid(7, [34.0, 24.0, 17.0]);
    let m = transformed(&m, |p| {
        let s = (p.x * 12.9898 + p.y * 78.233 + p.z * 37.719).sin() * 43758.5453;
        p + 0.3 * s.fract().abs() * p.normalize()
    });
    let reference = describe(&m, None);
    let axis = Unit::new_normalize(Vec3::new(1.0, -2.0, 0.5));
    let rot = Rotation3::from_axis_angle(&axis, 1.234);
    let shift = Vec3::new(40.0, -7.0, 12.0);
    let moved = transformed(&m, |p| rot * p + shift);
    let d = describe(&moved, Some(&reference));
    // Issue: distortion <= 1e-6 degrees; distances keep ~1e-15 relative.
    for &x in &d.distortion_deg.unwrap().values {
        assert!(x <= 1e-6, "distortion {x}");
    }
    for &e in &d.elongation.unwrap().values {
        assert!(e.abs() <= 1e-12, "elongation {e}");
    }
    // Curvature is intrinsic to the shape too.
    for (a, b) in d
        .mean_curvature
        .values
        .iter()
        .zip(&reference.mean_curvature.values)
    {
        assert!((a - b).abs() <= 1e-9 * b.abs(), "H {a} vs {b}");
    }
}

#[test]
fn torus_curvature_has_the_closed_form_sign_and_shape() {
    // Saddle-shaped inner side: H = (R + 2 r cos v) / (2 r (R + r cos v)) is
    // negative where cos v < -R / (2 r). A regular (valence 4) quad grid.
    let (big, small, nu, nv) = (20.0, 12.0, 48usize, 24usize);
    let idx = |i: usize, j: usize| ((i % nu) * nv + j % nv) as u32;
    let mut pos = Vec::new();
    let mut truth = Vec::new();
    for i in 0..nu {
        for j in 0..nv {
            let (u, v) = (
                std::f64::consts::TAU * i as f64 / nu as f64,
                std::f64::consts::TAU * j as f64 / nv as f64,
            );
            let rho = big + small * v.cos();
            pos.push(Vec3::new(rho * u.cos(), rho * u.sin(), small * v.sin()));
            truth.push((big + 2.0 * small * v.cos()) / (2.0 * small * rho));
        }
    }
    let quads = (0..nu)
        .flat_map(|i| {
            (0..nv).map(move |j| [idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)])
        })
        .collect();
    let topo = Arc::new(QuadTopology::new(pos.len(), quads).unwrap());
    let h = describe(&QuadMesh::new(topo, pos).unwrap(), None)
        .mean_curvature
        .values;
    let r = pearson(&h, &truth);
    let scale = truth.iter().cloned().fold(0.0, |a: f64, b| a.max(b.abs()));
    let mean_err = h
        .iter()
        .zip(&truth)
        .map(|(a, b)| (a - b).abs())
        .sum::<f64>()
        / h.len() as f64;
    println!("torus: Pearson {r:.4}, mean abs err {mean_err:.5} (max |H| {scale:.4})");
    // ~3 mm edges on radii of 12-32 mm: a few percent of the range.
    assert!(r >= 0.99, "Pearson {r}");
    assert!(
        mean_err <= 0.03 * scale,
        "mean abs error {mean_err} vs max |H| {scale}"
    );
    for (a, b) in h.iter().zip(&truth) {
        if b.abs() > 0.3 * scale {
            assert_eq!(a.signum(), b.signum(), "H {a} vs {b}");
        }
    }
}
