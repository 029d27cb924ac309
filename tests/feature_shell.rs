//! Spherical shell: a ball of radius r inside a sphere of given radius R has
//! closed-form h, L0 and G (issue #2, "Spherical shell").

mod feature_common;
use feature_common::fib_dirs;
use organflow::geodesic::{compute_feature, GeodesicConfig};
use organflow::simulate::shapes::{grid_around, rasterize, shape_mask, Shape};
use organflow::Vec3;

const R_BALL: f64 = 16.0;
const R_OUT: f64 = 32.0;

/// Mean distance from `c` of the voxels of erode(mask, 1) with a face neighbour outside it.
fn boundary_radius(mask: &organflow::volume::Mask, c: Vec3) -> f64 {
    let e = organflow::volume::erode(mask, 1);
    let (mut sum, mut n) = (0.0, 0);
    for ((i, j, k), &v) in e.data.indexed_iter() {
        let off = [
            (1i64, 0i64, 0i64),
            (-1, 0, 0),
            (0, 1, 0),
            (0, -1, 0),
            (0, 0, 1),
            (0, 0, -1),
        ];
        let at = |(a, b, d): (i64, i64, i64)| {
            e.data[[
                (i as i64 + a) as usize,
                (j as i64 + b) as usize,
                (k as i64 + d) as usize,
            ]]
        };
        if v != 0 && off.iter().any(|&o| at(o) == 0) {
            sum += (e.grid.to_world(Vec3::new(i as f64, j as f64, k as f64)) - c).norm();
            n += 1;
        }
    }
    sum / n as f64
}

/// Mean distance from `c` of the outside-the-sphere nodes next to the domain
/// (the digital outer boundary, in [R, R + 1) voxel).
fn outer_radius(f: &organflow::geodesic::GeodesicField, c: Vec3) -> f64 {
    let d = f.grid.dims;
    let (mut sum, mut n) = (0.0, 0);
    for ((i, j, k), &v) in f.kind.indexed_iter() {
        if v != 0 || i == 0 || j == 0 || k == 0 || i + 1 == d[0] || j + 1 == d[1] || k + 1 == d[2] {
            continue;
        }
        let nb = [
            [i + 1, j, k],
            [i - 1, j, k],
            [i, j + 1, k],
            [i, j - 1, k],
            [i, j, k + 1],
            [i, j, k - 1],
        ];
        if nb.iter().any(|&q| f.kind[q] == 1) {
            sum += (f.grid.to_world(Vec3::new(i as f64, j as f64, k as f64)) - c).norm();
            n += 1;
        }
    }
    sum / n as f64
}

fn ball() -> (organflow::volume::Mask, Vec3) {
    let c = Vec3::new(0.31, -0.22, 0.13);
    (shape_mask(&Shape::Ball { radius: R_BALL }, c, [1.0; 3]), c)
}

fn solve() -> (organflow::geodesic::GeodesicField, Vec3) {
    // A non-integer centre so that no symmetry of the lattice helps.
    let (m, c) = ball();
    let cfg = GeodesicConfig {
        radius_mm: Some(R_OUT),
        centre_mm: Some([c.x, c.y, c.z]),
        ..Default::default()
    };
    (compute_feature(&m, &cfg).unwrap(), c)
}

#[test]
fn shell_lengths_and_harmonic_function() {
    let (f, c) = solve();
    let (m, _) = ball();
    assert_eq!(f.radius_mm, R_OUT);
    let pts: Vec<Vec3> = fib_dirs(300).iter().map(|d| c + d * R_BALL).collect();
    let s = f.sample(&pts).unwrap();
    let mut worst_l0: f64 = 0.0;
    // L0 = R - |x - c| (radial trajectories): within 0.5 voxel, the bound
    // (the outer boundary is a voxel staircase).
    for (p, v) in pts.iter().zip(&s) {
        let want = R_OUT - (p - c).norm();
        worst_l0 = worst_l0.max((v.l0 - want).abs());
        assert!((v.l0 - want).abs() < 0.5, "L0 {} vs {want} at {p:?}", v.l0);
        // L0 >> L1 at the surface, as the paper states.
        assert!(v.l0 > 5.0 * v.l1, "L0 {} L1 {}", v.l0, v.l1);
    }
    eprintln!("max |L0 - (R - |x - c|)| = {worst_l0:.3} mm");
    // G constant over the surface: coefficient of variation < 2 %.
    let g: Vec<f64> = s.iter().map(|v| v.g).collect();
    let mean = g.iter().sum::<f64>() / g.len() as f64;
    let sd = (g.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / g.len() as f64).sqrt();
    eprintln!("G mean {mean:.3} cv {:.4}", sd / mean);
    assert!(sd / mean < 0.02, "G cv {}", sd / mean);
    // G = R - r_e in the continuum (r_e = r - 1 after one erosion step); the
    // staircase boundaries allow one voxel.
    assert!(
        (mean - (R_OUT - (R_BALL - 1.0))).abs() < 1.0,
        "G mean {mean}"
    );

    // h = (1/rho - 1/R) / (1/r_e - 1/R). The radii are those of the digital
    // boundaries (the staircases the solver actually sees): r_e = mean
    // distance from c of the boundary voxels of S_e = erode(mask, 1), computed
    // here with volume::erode (they spread over 14.0..15.2 for r = 16, so the
    // continuum r - 1 is 0.4 voxel off); R = mean radius of the outside nodes
    // next to the domain (in [R, R + 1)).
    // Bound 1e-2 (the issue's) from 6 voxels outside S_e outwards; nearer,
    // each staircase step of S_e perturbs h locally (measured +-0.026 one
    // voxel from the surface, +-0.016 at three), so 3e-2 there.
    let re = boundary_radius(&m, c);
    let ro = outer_radius(&f, c);
    for (rho, tol) in [
        (R_BALL + 1.0, 3e-2),
        (R_BALL + 3.0, 3e-2),
        (22.0, 1e-2),
        (26.0, 1e-2),
        (29.0, 1e-2),
    ] {
        let pts: Vec<Vec3> = fib_dirs(100).iter().map(|d| c + d * rho).collect();
        let mut worst: f64 = 0.0;
        for v in f.sample(&pts).unwrap() {
            let want = (1.0 / rho - 1.0 / ro) / (1.0 / re - 1.0 / ro);
            worst = worst.max((v.h - want).abs());
        }
        assert!(
            worst < tol,
            "rho {rho}: max |h - analytic| = {worst} (r_e {re}, R {ro})"
        );
    }
}

#[test]
fn implicit_curvature_of_the_shell_is_one_over_rho() {
    // Isosurfaces of h are spheres: kappa = 1/rho; 5 % allows the staircase.
    let (f, c) = solve();
    for rho in [20.0, 25.0] {
        let pts: Vec<Vec3> = fib_dirs(100).iter().map(|d| c + d * rho).collect();
        let k = f.implicit_curvature(&pts).unwrap();
        let mean = k.iter().sum::<f64>() / k.len() as f64;
        assert!((mean * rho - 1.0).abs() < 0.05, "kappa {mean} at rho {rho}");
    }
}

#[test]
fn solver_reports_convergence() {
    let (f, _) = solve();
    let cfg = GeodesicConfig::default();
    assert!(f.stats.residual <= cfg.tolerance && f.stats.cycles > 0 && f.stats.cycles < 20);
    assert!(f.stats.domain_voxels > 100_000);
}

#[test]
fn trajectories_through_a_saddle_of_h_have_their_length() {
    // A torus (major radius 25, minor 10 mm) at 1 mm: h has a saddle at the
    // centre of the hole. From the inner equator the trajectory runs in the
    // mid-plane to the centre, then along the axis to the sphere: G = 16 + R
    // (S_e, eroded by one voxel, starts 16 mm from the axis). Where N points
    // at the saddle, the upwind terms towards its tie are dropped and only
    // tiny weights are left: an uncapped step 1 / weight gave L0 = 3e7 mm.
    let shape = Shape::Torus {
        major: 25.0,
        minor: 10.0,
    };
    // Half a voxel off the lattice along y, as the simulator places it: the
    // two nodes nearest the saddle then tie in h.
    let c = Vec3::new(0.0, 0.5, 0.0);
    let grid = grid_around(&shape, Vec3::zeros(), [1.0; 3], 5.0);
    let mask = rasterize(&grid, |p| shape.contains(p - c));
    let f = compute_feature(&mask, &GeodesicConfig::default()).unwrap();
    let expected = 16.0 + f.radius_mm;
    let pts: Vec<Vec3> = (0..24)
        .map(|i| {
            let a = (i as f64 + 0.3) * std::f64::consts::PI / 12.0;
            c + Vec3::new(15.0 * a.cos(), 15.0 * a.sin(), 0.0)
        })
        .collect();
    for (p, s) in pts.iter().zip(f.sample(&pts).unwrap()) {
        // 2.5 mm: the scheme's error of up to 0.9 voxel on each of the two
        // legs (a ball's L0 is off by up to 0.87 voxel), plus the staircase
        // of the turn at the saddle.
        assert!(
            (s.g - expected).abs() < 2.5,
            "at {p:?}: G {} (L0 {}, L1 {}) against 16 + R = {expected}",
            s.g,
            s.l0,
            s.l1
        );
    }
}
