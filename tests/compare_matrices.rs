//! `organflow compare` on in-memory subjects with analytic meshes and maps:
//! identity, invariance to rotation and remeshing, outputs.

use organflow::analysis::PerDescriptor;
use organflow::compare::matrices::{mean_distances, write_outputs};
use organflow::compare::{compare_subjects, CompareConfig, CompareError, Subject};
use organflow::mesh::cube_sphere;
use organflow::Vec3;

const AXES: [f64; 3] = [45.0, 32.0, 24.0];

/// An ellipsoid meshed by an n x n cube-sphere grid, rotated by `rot`, with a
/// motion pattern defined in its own body frame (two smooth lobes placed
/// asymmetrically, so that a mirrored or rotated map would not match).
fn subject(label: &str, n: usize, rot: nalgebra::Rotation3<f64>, depth: f64) -> Subject {
    let s = cube_sphere(n, 1.0, Vec3::zeros());
    let dir_a = Vec3::new(0.5, 0.7, 0.5).normalize();
    let dir_b = Vec3::new(-0.8, 0.1, -0.6).normalize();
    let pattern = |u: &Vec3| {
        (-(u - dir_a).norm_squared() / 0.3).exp() + 0.6 * (-(u - dir_b).norm_squared() / 0.15).exp()
    };
    let axes = Vec3::from(AXES);
    let positions = s
        .positions
        .iter()
        .map(|u| rot * u.component_mul(&axes))
        .collect();
    let map: Vec<f64> = s.positions.iter().map(pattern).collect();
    let reference = s.with_positions(positions).unwrap().triangulate();
    Subject {
        label: label.into(),
        source: format!("mem:{label}"),
        depth: PerDescriptor {
            geodesic: Some(depth),
            curvature: Some(0.5 * depth),
            elongation: None,
            distortion: None,
        },
        reference,
        patterns: PerDescriptor {
            geodesic: Some(map.clone()),
            curvature: Some(map.iter().map(|v| v * v).collect()),
            elongation: None,
            distortion: None,
        },
    }
}

#[test]
fn self_is_zero_and_rotated_remeshed_copy_is_close() {
    let a = subject("a", 14, nalgebra::Rotation3::identity(), 0.3);
    let a2 = subject("a2", 14, nalgebra::Rotation3::identity(), 0.3);
    // Scanner-frame rotation of 20 degrees about an oblique axis, coarser grid
    // (728 vertices against 1,178: no vertex in common).
    let rot = nalgebra::Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(Vec3::new(1.0, 2.0, 0.5)),
        20f64.to_radians(),
    );
    let b = subject("b", 11, rot, 0.3);
    let c = compare_subjects(&[a, a2, b], &CompareConfig::default()).unwrap();
    let sphere = &c.sphere["geodesic"];
    println!(
        "sphere geodesic {sphere:?}\ndirected {:?}",
        c.sphere_directed["geodesic"]
    );
    // Identical subject: resampling hits every vertex exactly, Pearson = 1.
    assert!(sphere[0][1].abs() < 1e-12 && sphere[0][0].abs() < 1e-12);
    // Rotated + remeshed: same map up to interpolation and discretisation (issue: <= 0.05).
    assert!(
        sphere[0][2] <= 0.05,
        "rotated remeshed copy: {}",
        sphere[0][2]
    );
    assert!(c.sphere["curvature"][0][2] <= 0.05);
    // Equal depths: the depth matrix is all zero.
    assert!(c.depth["geodesic"].iter().flatten().all(|&v| v == 0.0));
    // Descriptors nobody has are skipped with the reason, not compared.
    assert!(c.skipped["depth_elongation"].contains("no elongation depth"));
    assert!(c.skipped["sphere_distortion"].contains("no distortion motion pattern"));
    for s in &c.subjects {
        assert_eq!(s.sphere.inverted_triangles, 0, "{}", s.label);
    }
}

#[test]
fn a_different_pattern_is_far_and_outputs_are_written() {
    let a = subject("a", 10, nalgebra::Rotation3::identity(), 0.2);
    let mut b = subject("b, quoted", 12, nalgebra::Rotation3::identity(), 0.6);
    // b's pattern: the mirror image (x -> -x) of a's; only a correct alignment tells them apart.
    let s = cube_sphere(12, 1.0, Vec3::zeros());
    let a_like = subject("tmp", 12, nalgebra::Rotation3::identity(), 0.0);
    let mirrored: Vec<f64> = (0..s.positions.len())
        .map(|v| {
            let p = s.positions[v];
            let w = (0..s.positions.len())
                .min_by(|&i, &j| {
                    let m = Vec3::new(-p.x, p.y, p.z);
                    (s.positions[i] - m)
                        .norm()
                        .total_cmp(&(s.positions[j] - m).norm())
                })
                .unwrap();
            a_like.patterns.geodesic.as_ref().unwrap()[w]
        })
        .collect();
    b.patterns.geodesic = Some(mirrored);
    let c = compare_subjects(&[a, b], &CompareConfig::default()).unwrap();
    let d = c.sphere["geodesic"][0][1];
    assert!(d > 0.3, "mirrored pattern should be far: {d}");
    assert_eq!(mean_distances(&c.depth["geodesic"]), vec![1.0, 1.0]);

    let dir = tempfile::tempdir().unwrap();
    let files = write_outputs(dir.path(), &c).unwrap();
    let names: Vec<String> = files
        .iter()
        .map(|f| f.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for n in [
        "depth_geodesic.csv",
        "depth_geodesic.svg",
        "sphere_geodesic.csv",
        "sphere_curvature.svg",
        "compare.json",
    ] {
        assert!(names.contains(&n.to_string()), "{n} not written: {names:?}");
    }
    let csv = std::fs::read_to_string(dir.path().join("depth_geodesic.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], ",a,\"b, quoted\"");
    assert_eq!(lines[1], "a,0,1");
    assert_eq!(lines[2], "\"b, quoted\",1,0");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("compare.json")).unwrap())
            .unwrap();
    assert_eq!(json["labels"][1], "b, quoted");
    assert_eq!(
        json["subjects"][0]["sphere"]["used"]
            .as_array()
            .unwrap()
            .len(),
        3
    );
    assert!(json["sphere"]["geodesic"][0][1].as_f64().unwrap() > 0.3);
}

#[test]
fn fewer_than_two_subjects_is_refused() {
    let a = subject("a", 6, nalgebra::Rotation3::identity(), 0.2);
    let err = compare_subjects(&[a], &CompareConfig::default()).unwrap_err();
    assert!(matches!(err, CompareError::TooFewRuns(1)));
    assert_eq!(err.to_string(), "need at least two runs to compare, got 1");
}

/// A motion pattern with a NaN, or a constant one, has no correlation to
/// compare: that descriptor's spherical matrix is skipped with the reason
/// (before, it was scored 1, also on the diagonal), the others still compared.
#[test]
fn non_finite_or_constant_patterns_are_skipped_with_the_reason() {
    let a = subject("a", 10, nalgebra::Rotation3::identity(), 0.3);
    let mut b = subject("b", 10, nalgebra::Rotation3::identity(), 0.3);
    if let Some(m) = b.patterns.geodesic.as_mut() {
        m[5] = f64::NAN;
    }
    if let Some(m) = b.patterns.curvature.as_mut() {
        m.fill(0.25);
    }
    let c = compare_subjects(&[a.clone(), b], &CompareConfig::default()).unwrap();
    assert!(
        c.skipped["sphere_geodesic"].contains("non-finite value (vertex 5)"),
        "{:?}",
        c.skipped
    );
    assert!(
        c.skipped["sphere_curvature"].contains("constant"),
        "{:?}",
        c.skipped
    );
    assert!(c.sphere.is_empty() && c.depth["geodesic"][0][1] == 0.0);
}
