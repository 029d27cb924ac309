//! Spectral part of `organflow compare` on analytic meshes: Laplace-Beltrami
//! eigenvalues of a sphere, spherical maps of a sphere and ellipsoids.

use organflow::compare::eigen::smallest_eigenpairs;
use organflow::compare::laplacian::LaplaceBeltrami;
use organflow::compare::spherical::{spherical_map, spherical_map_of_triangles};
use organflow::mesh::{cube_sphere, QuadMesh};
use organflow::Vec3;

#[test]
fn sphere_eigenvalues_are_l_l_plus_1_over_r2() {
    let r = 25.0;
    let mesh = cube_sphere(12, r, Vec3::new(3.0, -2.0, 1.0));
    let lb = LaplaceBeltrami::new(&mesh.triangulate()).unwrap();
    let pairs = smallest_eigenpairs(&lb, 9).unwrap();
    let scaled: Vec<f64> = pairs.values.iter().map(|l| l * r * r).collect();
    println!("lambda r^2 = {scaled:?}, solves {}", pairs.solves);
    // Closed surface: the constant function, eigenvalue 0 (rounding only).
    assert!(scaled[0].abs() < 1e-8, "lambda_0 r^2 = {}", scaled[0]);
    // Analytic spectrum l(l+1)/r^2 with multiplicity 2l+1; 2 % covers the O(h^2)
    // discretisation error of the cotangent/lumped-mass operator at 866 vertices.
    for (i, &v) in scaled[1..4].iter().enumerate() {
        assert!((v - 2.0).abs() < 0.04, "lambda_{} r^2 = {v}, want 2", i + 1);
    }
    for (i, &v) in scaled[4..9].iter().enumerate() {
        assert!((v - 6.0).abs() < 0.12, "lambda_{} r^2 = {v}, want 6", i + 4);
    }
    // Independent check of the eigenpairs themselves: L x = lambda M x, x^T M x = 1.
    for (lambda, x) in pairs.values.iter().zip(&pairs.vectors) {
        let lx = lb.apply_stiffness(x);
        let res: f64 = lx
            .iter()
            .zip(x)
            .zip(&lb.mass)
            .map(|((a, b), m)| (a - lambda * m * b).powi(2) / m)
            .sum::<f64>()
            .sqrt();
        let mnorm: f64 = x.iter().zip(&lb.mass).map(|(a, m)| a * a * m).sum();
        assert!((mnorm - 1.0).abs() < 1e-9);
        assert!(
            res < 1e-6 * (lambda.abs() + 1.0 / lb.area),
            "residual {res} at {lambda}"
        );
    }
}

#[test]
fn sphere_map_is_the_radial_projection() {
    let c = Vec3::new(10.0, 0.0, -5.0);
    let mesh = cube_sphere(12, 30.0, c);
    let map = spherical_map(&mesh).unwrap();
    let radial: Vec<Vec3> = mesh.positions.iter().map(|p| (p - c).normalize()).collect();
    // The l = 1 eigenspace of a round sphere is 3-fold degenerate: the map rotates
    // it onto x, y, z, so it must match the radial projection itself (no fitting).
    assert!(map.degenerate);
    let mean_deg = map
        .points
        .iter()
        .zip(&radial)
        .map(|(p, q)| p.dot(q).clamp(-1.0, 1.0).acos().to_degrees())
        .sum::<f64>()
        / radial.len() as f64;
    println!(
        "mean angle to radial projection {mean_deg:.3} deg, used {:?}",
        map.used
    );
    assert!(mean_deg < 5.0, "mean angle {mean_deg} deg");
    assert_eq!(map.inverted_triangles, 0);
}

#[test]
fn body_of_revolution_gets_its_transverse_modes_aligned_with_x_and_y() {
    // Semi-axes 30, 30, 45: the two transverse modes share an eigenvalue, so
    // without the in-eigenspace alignment they would come out at an arbitrary angle.
    let rot = nalgebra::Rotation3::identity();
    let mesh = ellipsoid(12, Vec3::new(30.0, 30.0, 45.0), rot);
    let map = spherical_map(&mesh).unwrap();
    assert!(map.degenerate);
    assert_eq!(map.inverted_triangles, 0);
    // Each final coordinate follows its own axis (a linear function's correlation
    // with the eigenfunction of an ellipsoid is ~0.99; a 45-degree mix gives 0.71).
    assert!(
        map.correlation.iter().all(|&c| c > 0.98),
        "{:?}",
        map.correlation
    );
}

/// The cube-sphere's vertices pushed onto an ellipsoid with these semi-axes, rotated.
pub fn ellipsoid(n: usize, axes: Vec3, rot: nalgebra::Rotation3<f64>) -> QuadMesh {
    let s = cube_sphere(n, 1.0, Vec3::zeros());
    let pos = s
        .positions
        .iter()
        .map(|p| rot * p.component_mul(&axes))
        .collect();
    s.with_positions(pos).unwrap()
}

#[test]
fn ellipsoid_map_has_no_flipped_triangles_and_follows_the_axes() {
    let axes = Vec3::new(45.0, 32.0, 24.0);
    let mesh = ellipsoid(14, axes, nalgebra::Rotation3::identity());
    let map = spherical_map(&mesh).unwrap();
    println!(
        "used {:?} eigenvalues {:?} nodal {:?}",
        map.used, map.eigenvalues, map.nodal_domains
    );
    assert_eq!(map.inverted_triangles, 0, "flipped triangles");
    // The same surface with every face reversed: the same map (eigenfunctions
    // do not see orientation) and still no inverted triangle (counted
    // against the mesh's own orientation, not a fixed outward one).
    let mut reversed = mesh.triangulate();
    reversed.triangles.iter_mut().for_each(|t| t.swap(1, 2));
    let rmap = spherical_map_of_triangles(&reversed).unwrap();
    assert_eq!(rmap.inverted_triangles, 0);
    let moved = rmap
        .points
        .iter()
        .zip(&map.points)
        .map(|(a, b)| (a - b).norm());
    assert!(moved.fold(0.0, f64::max) < 1e-9);
    // Distinct axes: the first three eigenfunctions (two nodal domains each) are
    // along x, y, z in the order of decreasing axis length.
    assert_eq!(map.used, [1, 2, 3]);
    // Orientation: each axis tip maps to the same pole.
    for a in 0..3 {
        let tip = (0..mesh.positions.len())
            .max_by(|&i, &j| mesh.positions[i][a].total_cmp(&mesh.positions[j][a]))
            .unwrap();
        assert!(
            map.points[tip][a] > 0.95,
            "axis {a} tip maps to {:?}",
            map.points[tip]
        );
    }
}
