//! Invariances of the feature (issue #2): translation, rotation, scale and
//! voxel anisotropy, compared at corresponding analytic surface points.
//! R = 0.8 l from each mask's own PCA, centre = its own median (the full method).

mod feature_common;
use feature_common::{ellipsoid_points, features, fib_dirs, pearson};
use nalgebra::{Rotation3, Unit};
use organflow::geodesic::{compute_feature, GeodesicConfig};
use organflow::simulate::shapes::{grid_around, rasterize, Shape};
use organflow::Vec3;

/// Semi-axes of the small ellipsoid (the x1.5 scaled one is 30, 20, 15 mm);
/// small so the test stays fast, large enough to erode to a solid S_e.
const AX: [f64; 3] = [20.0, 40.0 / 3.0, 10.0];

fn ellipsoid_feature(
    ax: [f64; 3],
    centre: Vec3,
    rot: Rotation3<f64>,
    spacing: [f64; 3],
    pts: &[Vec3],
) -> Vec<f64> {
    let shape = Shape::Ellipsoid { semi_axes: ax };
    let ball = Shape::Ball { radius: ax[0] };
    // The grid does not move with the shape: a moved shape is voxelised anew.
    let grid = grid_around(&ball, Vec3::zeros(), spacing, 5.0);
    let inv = rot.inverse();
    let m = rasterize(&grid, |p| shape.contains(inv * (p - centre)));
    let f = compute_feature(&m, &GeodesicConfig::default()).unwrap();
    let moved: Vec<Vec3> = pts.iter().map(|p| centre + rot * p).collect();
    features(&f, &moved)
}

fn reference(pts: &[Vec3]) -> Vec<f64> {
    ellipsoid_feature(AX, Vec3::zeros(), Rotation3::identity(), [1.0; 3], pts)
}

/// Pearson >= 0.98 is the bound: the voxelisation of a moved shape
/// differs by up to half a voxel everywhere on the surface.
#[test]
fn translation_rotation_and_scale_invariance() {
    let pts = ellipsoid_points(AX, &fib_dirs(400));
    let base = reference(&pts);

    let shifted = ellipsoid_feature(
        AX,
        Vec3::new(0.37, -0.61, 0.23),
        Rotation3::identity(),
        [1.0; 3],
        &pts,
    );
    let r = pearson(&base, &shifted);
    eprintln!("translation: Pearson {r:.4}");
    assert!(r >= 0.98, "translation: Pearson {r}");

    let axis = Unit::new_normalize(Vec3::new(1.0, 1.0, 1.0));
    let rot = Rotation3::from_axis_angle(&axis, 30f64.to_radians());
    let rotated = ellipsoid_feature(AX, Vec3::new(0.2, 0.1, -0.3), rot, [1.0; 3], &pts);
    let r = pearson(&base, &rotated);
    eprintln!("rotation: Pearson {r:.4}");
    assert!(r >= 0.98, "rotation: Pearson {r}");

    // x1.5: the feature R / G is a ratio of lengths, so it is unchanged.
    let big = [AX[0] * 1.5, AX[1] * 1.5, AX[2] * 1.5];
    let scaled_pts: Vec<Vec3> = pts.iter().map(|p| p * 1.5).collect();
    let scaled = ellipsoid_feature(
        big,
        Vec3::zeros(),
        Rotation3::identity(),
        [1.0; 3],
        &scaled_pts,
    );
    let r = pearson(&base, &scaled);
    eprintln!("scale: Pearson {r:.4}");
    assert!(r >= 0.98, "scale: Pearson {r}");
    // Values too (not only the pattern): mean within 3 % (voxelisation at two sizes).
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let rel = (mean(&scaled) - mean(&base)).abs() / mean(&base);
    assert!(rel < 0.03, "scale changes the mean feature by {rel}");
}

/// 1 x 1 x 2 mm voxels vs 1 mm isotropic: Pearson >= 0.97 (the bound;
/// the coarse axis halves the resolution of the z staircase).
#[test]
fn anisotropic_spacing_matches_isotropic() {
    let ax = [24.0, 16.0, 12.0];
    let pts = ellipsoid_points(ax, &fib_dirs(400));
    let iso = ellipsoid_feature(ax, Vec3::zeros(), Rotation3::identity(), [1.0; 3], &pts);
    let aniso = ellipsoid_feature(
        ax,
        Vec3::zeros(),
        Rotation3::identity(),
        [1.0, 1.0, 2.0],
        &pts,
    );
    let r = pearson(&iso, &aniso);
    eprintln!("anisotropy: Pearson {r:.4}");
    assert!(r >= 0.97, "anisotropy: Pearson {r}");
}
