//! Shared helpers of the tracking tests: analytic surfaces and exact
//! point-to-triangle distances.
#![allow(dead_code)]

use organflow::mesh::{cube_sphere, QuadMesh, TriMesh};
use organflow::simulate::shapes::Shape;
use organflow::Vec3;

/// Radius of the star-shaped `shape`'s surface along the unit direction `d`.
pub fn surface_radius(shape: &Shape, d: Vec3) -> f64 {
    let (mut lo, mut hi) = (0.0, 200.0);
    for _ in 0..60 {
        let m = 0.5 * (lo + hi);
        if shape.contains(m * d) {
            lo = m;
        } else {
            hi = m;
        }
    }
    0.5 * (lo + hi)
}

/// Radial projection of the unit sphere onto `shape` about the origin.
pub fn on_shape(shape: &Shape, p: Vec3) -> Vec3 {
    let d = p.normalize();
    surface_radius(shape, d) * d
}

/// Quad mesh: cube-sphere(n) projected onto `shape` (6 n^2 + 2 vertices).
pub fn quad_on(shape: &Shape, n: usize) -> QuadMesh {
    let m = cube_sphere(n, 1.0, Vec3::zeros());
    let p = m.positions.iter().map(|&p| on_shape(shape, p)).collect();
    m.with_positions(p).unwrap()
}

/// Dense triangle surface of `shape` (cube-sphere n triangulated), mapped by `f`.
pub fn dense_on(shape: &Shape, n: usize, f: impl Fn(Vec3) -> Vec3) -> TriMesh {
    let mut t = cube_sphere(n, 1.0, Vec3::zeros()).triangulate();
    t.positions
        .iter_mut()
        .for_each(|p| *p = f(on_shape(shape, *p)));
    t
}

/// Smooth analytic breathing deformation at phase s in [0, 1]: anisotropic
/// scaling plus a bend of the dome (a diffeomorphism for these amplitudes).
pub fn breathe(p: Vec3, s: f64) -> Vec3 {
    let bend = 0.08 * s * (p.x / 33.0).powi(2) * p.z.max(0.0);
    Vec3::new(
        p.x * (1.0 + 0.06 * s),
        p.y * (1.0 - 0.03 * s),
        p.z * (1.0 - 0.04 * s) - bend,
    )
}

/// Closest point of triangle (a, b, c) to p (Ericson, Real-Time Collision Detection 5.1.5).
pub fn closest_on_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> Vec3 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(&ap), ac.dot(&ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(&bp), ac.dot(&bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + d1 / (d1 - d3) * ab;
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(&cp), ac.dot(&cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + d2 / (d2 - d6) * ac;
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && d4 - d3 >= 0.0 && d5 - d6 >= 0.0 {
        return b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b);
    }
    let denom = 1.0 / (va + vb + vc);
    a + ab * (vb * denom) + ac * (vc * denom)
}

/// Exact distance of each point to the triangle surface (brute force).
pub fn distances(points: &[Vec3], surface: &TriMesh) -> Vec<f64> {
    let tris: Vec<[Vec3; 3]> = surface
        .triangles
        .iter()
        .map(|t| t.map(|i| surface.positions[i as usize]))
        .collect();
    points
        .iter()
        .map(|&p| {
            tris.iter()
                .map(|[a, b, c]| (closest_on_triangle(p, *a, *b, *c) - p).norm_squared())
                .fold(f64::INFINITY, f64::min)
                .sqrt()
        })
        .collect()
}

/// Mean of a slice.
pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Number of quads whose area vector reversed between `a` and `b`.
pub fn flips(a: &QuadMesh, b: &QuadMesh) -> usize {
    let n = |m: &QuadMesh, q: &[u32; 4]| {
        let p = |i: usize| m.positions[q[i] as usize];
        (p(2) - p(0)).cross(&(p(3) - p(1)))
    };
    a.topology()
        .quads()
        .iter()
        .filter(|q| n(a, q).dot(&n(b, q)) <= 0.0)
        .count()
}
