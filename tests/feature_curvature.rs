//! Implicit curvature 1/2 div(grad h / |grad h|) of the harmonic field at
//! surface points (METHOD.md §3; issue #5): ball, ellipsoid, dent.

mod feature_common;
use feature_common::{ellipsoid_points, fib_dirs, pearson};
use organflow::geodesic::{compute_feature, GeodesicConfig};
use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::Vec3;

/// Closed-form mean curvature of the ellipsoid with semi-axes `ax` at `p` (on it).
fn ellipsoid_mean_curvature(ax: [f64; 3], p: Vec3) -> f64 {
    let [a, b, c] = ax;
    let q = (p.x / (a * a)).powi(2) + (p.y / (b * b)).powi(2) + (p.z / (c * c)).powi(2);
    (a * a + b * b + c * c - p.norm_squared()) / (2.0 * (a * b * c).powi(2) * q.powf(1.5))
}

#[test]
fn ball_curvature_is_one_over_r() {
    for (r, centre) in [
        (30.0, Vec3::new(1.0, -2.0, 0.5)),
        (16.0, Vec3::new(0.3, 0.2, -0.4)),
    ] {
        let m = shape_mask(&Shape::Ball { radius: r }, centre, [1.0; 3]);
        let f = compute_feature(&m, &GeodesicConfig::default()).unwrap();
        let pts: Vec<Vec3> = fib_dirs(500).iter().map(|d| centre + d * r).collect();
        let k = f.implicit_curvature(&pts).unwrap();
        let err: Vec<f64> = k.iter().map(|k| k * r - 1.0).collect();
        let bias = err.iter().sum::<f64>() / err.len() as f64;
        let mean_err = err.iter().map(|e| e.abs()).sum::<f64>() / err.len() as f64;
        eprintln!("ball r {r}: bias {bias:.4}, mean |kappa r - 1| {mean_err:.4}");
        // Issue #5: within 5 % of 1/r on average (measured 3.9 % and 4.0 %:
        // the voxelised S_e has flat facets whose trace survives 3 voxels out).
        // The bias is far smaller: the offset transport is exact for spheres.
        assert!(mean_err <= 0.05, "ball r {r}: mean rel err {mean_err}");
        assert!(bias.abs() <= 0.01, "ball r {r}: bias {bias}");
    }
}

#[test]
fn ellipsoid_curvature_correlates_with_the_closed_form() {
    let ax = [34.0, 24.0, 17.0];
    let c = Vec3::new(0.2, -0.1, 0.3);
    let m = shape_mask(&Shape::Ellipsoid { semi_axes: ax }, c, [1.0; 3]);
    let f = compute_feature(&m, &GeodesicConfig::default()).unwrap();
    let surf = ellipsoid_points(ax, &fib_dirs(1000));
    let truth: Vec<f64> = surf
        .iter()
        .map(|&p| ellipsoid_mean_curvature(ax, p))
        .collect();
    let pts: Vec<Vec3> = surf.iter().map(|p| c + p).collect();
    let k = f.implicit_curvature(&pts).unwrap();
    let r = pearson(&k, &truth);
    eprintln!("ellipsoid: pearson {r:.4}");
    // Measured 0.949: the isosurfaces of h 3 voxels out are slightly rounder
    // than the surface (harmonic smoothing) and carry the staircase noise.
    assert!(r >= 0.9, "pearson {r}");
}

#[test]
fn dent_is_concave_and_bump_convex() {
    let (radius, width) = (16.0, 0.4);
    // At the cap centre the analytic mean curvature is -0.39 / +0.19 mm^-1
    // (dent / bump of 30 %); the sign must survive the offset evaluation.
    for amp in [-0.3, 0.3] {
        let shape = Shape::Bump {
            radius,
            amplitude: amp,
            width_rad: width,
        };
        let m = shape_mask(&shape, Vec3::zeros(), [1.0; 3]);
        let f = compute_feature(&m, &GeodesicConfig::default()).unwrap();
        let pts: Vec<Vec3> = fib_dirs(2000)
            .iter()
            .filter(|d| d.z > 0.1f64.cos())
            .map(|d| {
                let angle = d.z.clamp(-1.0, 1.0).acos();
                d * radius * (1.0 + amp * (-(angle / width).powi(2)).exp())
            })
            .collect();
        assert!(pts.len() >= 4);
        let k = f.implicit_curvature(&pts).unwrap();
        eprintln!("cap {amp}: kappa {k:?}");
        assert!(k.iter().all(|&k| k * amp > 0.0), "cap {amp}: kappa {k:?}");
    }
}
