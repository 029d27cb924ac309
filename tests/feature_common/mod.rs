//! Helpers shared by the geodesic-feature tests.
#![allow(dead_code)]

use organflow::geodesic::GeodesicField;
use organflow::Vec3;

/// `n` near-uniform unit directions (Fibonacci sphere).
pub fn fib_dirs(n: usize) -> Vec<Vec3> {
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let phi = i as f64 * 2.399_963_229_728_653;
            let s = (1.0 - z * z).sqrt();
            Vec3::new(s * phi.cos(), s * phi.sin(), z)
        })
        .collect()
}

/// Points of the ellipsoid surface with semi-axes `ax` (centred at 0) along `dirs`.
pub fn ellipsoid_points(ax: [f64; 3], dirs: &[Vec3]) -> Vec<Vec3> {
    dirs.iter()
        .map(|d| d / ((d.x / ax[0]).powi(2) + (d.y / ax[1]).powi(2) + (d.z / ax[2]).powi(2)).sqrt())
        .collect()
}

/// Feature values at points.
pub fn features(f: &GeodesicField, pts: &[Vec3]) -> Vec<f64> {
    f.sample(pts)
        .expect("points in the domain")
        .iter()
        .map(|s| s.feature)
        .collect()
}

/// Pearson correlation.
pub fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    sab / (saa * sbb).sqrt()
}
