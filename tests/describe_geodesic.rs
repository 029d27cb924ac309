//! Descriptors with the geodesic field of the frame's mask: the sampled
//! feature and the implicit curvature 1/2 div(grad h / |grad h|) on a ball.

use organflow::describe::{DescribeConfig, DescribeError, DescriptorSolver, Descriptors};
use organflow::geodesic::{compute_feature, GeodesicConfig, GeodesicField};
use organflow::mesh::cube_sphere;
use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::Vec3;

const R: f64 = 30.0;

/// The field of a ball of radius R (1 mm voxels) and the descriptors of a
/// 386-vertex mesh of its surface.
fn ball() -> (GeodesicField, Descriptors) {
    let centre = Vec3::new(1.0, -2.0, 0.5);
    let mask = shape_mask(&Shape::Ball { radius: R }, centre, [1.0; 3]);
    let field = compute_feature(&mask, &GeodesicConfig::default()).unwrap();
    let d = DescriptorSolver::new(DescribeConfig::default())
        .compute(&cube_sphere(8, R, centre), None, Some(&field))
        .unwrap();
    (field, d)
}

#[test]
fn ball_geodesic_feature_at_the_vertices() {
    let (field, d) = ball();
    // Feature R_s / (L0 + L1) with straight radial paths from S_e (the mask
    // eroded by one voxel, radius ~ R - 1) to the sphere R_s: R_s / (R_s - R + 1).
    // Tolerance 5 %: S_e's radius is known to half a voxel (~3 % of G) and
    // the upwind lengths overestimate oblique paths slightly.
    let big_r = field.radius_mm;
    let expected = big_r / (big_r - (R - 1.0));
    for &f in &d.geodesic_feature.unwrap().values {
        assert!(
            (f / expected - 1.0).abs() <= 0.05,
            "feature {f} vs {expected}"
        );
    }
    assert!(d.implicit_curvature.is_some());
    // A mesh of another organ (outside this field's grid) is a clear error.
    let far = cube_sphere(4, R, Vec3::new(500.0, 0.0, 0.0));
    let err = DescriptorSolver::new(DescribeConfig::default())
        .compute(&far, None, Some(&field))
        .unwrap_err();
    assert!(matches!(err, DescribeError::Geodesic(_)), "{err}");
    assert!(
        err.to_string()
            .starts_with("geodesic feature at the mesh vertices"),
        "{err}"
    );
}

#[test]
fn ball_implicit_curvature_is_one_over_r() {
    let (_, d) = ball();
    let kappa = d.implicit_curvature.unwrap().values;
    let mean_err = kappa.iter().map(|k| (k * R - 1.0).abs()).sum::<f64>() / kappa.len() as f64;
    // Issue: within 5 % of 1/r (the isosurfaces of h near the surface are
    // spheres about the centre; 1 mm voxels on a 30 mm radius).
    assert!(mean_err <= 0.05, "mean rel err {mean_err}");
}
