//! The feature is largest on convex parts and smallest in concavities (issue #2).

mod feature_common;
use feature_common::{ellipsoid_points, features, fib_dirs};
use organflow::geodesic::{compute_feature, GeodesicConfig};
use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::Vec3;

const RADIUS: f64 = 16.0;
const WIDTH: f64 = 0.4;

/// Feature at points of the analytic bump/dent surface, with their angle from +z.
fn bump_features(amplitude: f64) -> Vec<(f64, f64)> {
    let shape = Shape::Bump {
        radius: RADIUS,
        amplitude,
        width_rad: WIDTH,
    };
    let m = shape_mask(&shape, Vec3::zeros(), [1.0; 3]);
    let f = compute_feature(&m, &GeodesicConfig::default()).unwrap();
    let dirs = fib_dirs(2000);
    let pts: Vec<Vec3> = dirs
        .iter()
        .map(|d| {
            let angle = d.z.clamp(-1.0, 1.0).acos();
            d * RADIUS * (1.0 + amplitude * (-(angle / WIDTH).powi(2)).exp())
        })
        .collect();
    let v = features(&f, &pts);
    dirs.iter()
        .map(|d| d.z.clamp(-1.0, 1.0).acos())
        .zip(v)
        .collect()
}

/// Angles (rad) of the extreme 2 % of the values (`top`: largest).
fn extreme_angles(mut v: Vec<(f64, f64)>, top: bool) -> Vec<f64> {
    v.sort_by(|a, b| a.1.total_cmp(&b.1));
    if top {
        v.reverse();
    }
    let n = (v.len() as f64 * 0.02).ceil() as usize;
    v[..n].iter().map(|x| x.0).collect()
}

#[test]
fn bump_holds_the_top_values_and_dent_the_bottom() {
    // "On the bump": within 1.5 widths of its axis (where the Gaussian cap
    // still raises the radius by > 10 % of its amplitude).
    let on = 1.5 * WIDTH;
    let top = extreme_angles(bump_features(0.3), true);
    assert!(top.iter().all(|&a| a < on), "top 2 % at angles {top:?}");
    let bottom = extreme_angles(bump_features(-0.3), false);
    assert!(
        bottom.iter().all(|&a| a < on),
        "bottom 2 % at angles {bottom:?}"
    );
}

#[test]
fn ellipsoid_tips_score_higher_than_the_equator() {
    let ax = [24.0, 16.0, 12.0];
    let m = shape_mask(
        &Shape::Ellipsoid { semi_axes: ax },
        Vec3::new(0.2, -0.1, 0.3),
        [1.0; 3],
    );
    let f = compute_feature(&m, &GeodesicConfig::default()).unwrap();
    let c = Vec3::new(0.2, -0.1, 0.3);
    let tips: Vec<Vec3> = [Vec3::x(), -Vec3::x()]
        .iter()
        .map(|d| c + d * ax[0])
        .collect();
    // The short-axis equator: the ellipse x = 0 through the two short axes.
    let equator: Vec<Vec3> = (0..36)
        .map(|i| {
            let t = i as f64 * 10f64.to_radians();
            Vec3::new(0.0, t.cos(), t.sin())
        })
        .collect();
    let equator: Vec<Vec3> = ellipsoid_points(ax, &equator)
        .iter()
        .map(|p| c + p)
        .collect();
    let tip = features(&f, &tips);
    let eq = features(&f, &equator);
    let tip_min = tip.iter().copied().fold(f64::INFINITY, f64::min);
    let eq_max = eq.iter().copied().fold(0.0, f64::max);
    assert!(tip_min > eq_max, "tips {tip:?} vs equator max {eq_max}");
}
