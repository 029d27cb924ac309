//! Bad inputs of the descriptor stage: degenerate faces, mismatched reference
//! connectivity, non-finite positions, bad configuration; and buffer reuse.

use organflow::describe::{DescribeConfig, DescribeError, DescriptorSolver, Descriptors};
use organflow::mesh::cube_sphere;
use organflow::Vec3;

fn all_finite(d: &Descriptors) -> bool {
    d.columns()
        .iter()
        .all(|(_, v)| v.iter().all(|x| x.is_finite()))
}

#[test]
fn collapsed_quad_is_counted_and_values_stay_finite() {
    let m = cube_sphere(6, 30.0, Vec3::zeros());
    let reference = DescriptorSolver::new(DescribeConfig::default())
        .compute(&m, None, None)
        .unwrap();
    // Collapse quad 40 onto its centroid: it and its triangles have zero area.
    let q = m.topology().quads()[40];
    let centroid = q.iter().map(|&i| m.positions[i as usize]).sum::<Vec3>() / 4.0;
    let mut pos = m.positions.clone();
    for &i in &q {
        pos[i as usize] = centroid;
    }
    let bad = m.with_positions(pos).unwrap();
    let mut solver = DescriptorSolver::new(DescribeConfig::default());
    let d = solver.compute(&bad, Some(&reference), None).unwrap();
    assert!(all_finite(&d));
    // Quad 40 itself, plus the 4 quads sharing an edge with it: that edge is
    // now a point, so one triangle of their split has zero area (the quads
    // keep an area and a normal, but are counted).
    assert_eq!(d.degenerate_faces, 5);
    // The collapsed vertices still have curvature from their other faces: a
    // convex sphere stays convex there.
    for &i in &q {
        assert!(d.mean_curvature.values[i as usize] > 0.0);
    }
}

#[test]
fn fully_collapsed_mesh_gives_zeros_not_nan() {
    let m = cube_sphere(4, 30.0, Vec3::zeros());
    let point = m
        .with_positions(vec![Vec3::new(1.0, 2.0, 3.0); m.positions.len()])
        .unwrap();
    let reference = DescriptorSolver::new(DescribeConfig::default())
        .compute(&point, None, None)
        .unwrap();
    let d = DescriptorSolver::new(DescribeConfig::default())
        .compute(&point, Some(&reference), None)
        .unwrap();
    assert_eq!(d.degenerate_faces, m.topology().quads().len());
    assert!(all_finite(&d));
    // d(0) = 0: elongation defined as 0, not 0/0.
    assert!(d.elongation.unwrap().values.iter().all(|&e| e == 0.0));
    assert!(d.mean_curvature.values.iter().all(|&h| h == 0.0));
}

#[test]
fn reference_with_other_connectivity_is_a_clear_error_and_solver_survives() {
    let mut solver = DescriptorSolver::new(DescribeConfig::default());
    let coarse = cube_sphere(5, 30.0, Vec3::zeros());
    let fine = cube_sphere(6, 30.0, Vec3::zeros());
    let reference = solver.compute(&coarse, None, None).unwrap();
    let err = solver.compute(&fine, Some(&reference), None).unwrap_err();
    assert!(matches!(err, DescribeError::ConnectivityMismatch { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("another connectivity")
            && msg.contains("152 vertices and 150 quads in the reference, 218 and 216 in the mesh"),
        "{msg}"
    );
    // The same faces, one listed from another corner: the same connectivity.
    let with_quads = |quads: Vec<[u32; 4]>| {
        let topo = std::sync::Arc::new(
            organflow::mesh::QuadTopology::new(coarse.positions.len(), quads).unwrap(),
        );
        organflow::mesh::QuadMesh::new(topo, coarse.positions.clone()).unwrap()
    };
    let mut quads = coarse.topology().quads().to_vec();
    quads[3].rotate_left(1);
    let rotated = solver
        .compute(&with_quads(quads.clone()), Some(&reference), None)
        .unwrap();
    assert!(rotated
        .elongation
        .unwrap()
        .values
        .iter()
        .all(|e| e.abs() < 1e-12));
    // The same quads listed in another order (a MeshLab or Blender round
    // trip re-sorts faces): per-vertex descriptors do not depend on it.
    let mut reordered = quads.clone();
    reordered.reverse();
    let d = solver
        .compute(&with_quads(reordered), Some(&reference), None)
        .expect("the same quads in another order");
    assert!(d.elongation.unwrap().values.iter().all(|e| e.abs() < 1e-12));
    // A face turned over is another connectivity: named.
    quads[3].reverse();
    let msg = solver
        .compute(&with_quads(quads.clone()), Some(&reference), None)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains(&format!(
            "quad 3 of the mesh, {:?}, is in no order or rotation a quad of the reference",
            quads[3]
        )),
        "{msg}"
    );
    // The stream goes on: the next good frame works.
    assert!(solver.compute(&coarse, Some(&reference), None).is_ok());
}

#[test]
fn non_finite_position_and_bad_config_are_errors() {
    let mut m = cube_sphere(3, 30.0, Vec3::zeros());
    m.positions[7].y = f64::NAN;
    let err = DescriptorSolver::new(DescribeConfig::default())
        .compute(&m, None, None)
        .unwrap_err();
    assert_eq!(err.to_string(), "vertex 7 has a non-finite position");
    let cfg = DescribeConfig {
        degenerate_tolerance: f64::NAN,
    };
    let ok = cube_sphere(3, 30.0, Vec3::zeros());
    let err = DescriptorSolver::new(cfg)
        .compute(&ok, None, None)
        .unwrap_err();
    assert!(err.to_string().contains("degenerate_tolerance"), "{err}");
    let parsed: DescribeConfig = toml::from_str("degenerate_tolerance = 1e-8").unwrap();
    assert_eq!(parsed.degenerate_tolerance, 1e-8);
    assert!(toml::from_str::<DescribeConfig>("tolerance = 1").is_err());
}

#[test]
fn compute_into_reuses_the_output_buffers() {
    let m = cube_sphere(7, 30.0, Vec3::zeros());
    let mut solver = DescriptorSolver::new(DescribeConfig::default());
    let reference = solver.compute(&m, None, None).unwrap();
    let mut out = Descriptors::new(m.topology().clone());
    solver
        .compute_into(&m, Some(&reference), None, &mut out)
        .unwrap();
    let ptrs = |d: &Descriptors| -> Vec<*const f64> {
        d.columns().iter().map(|(_, v)| v.as_ptr()).collect()
    };
    let before = ptrs(&out);
    let moved = m
        .with_positions(m.positions.iter().map(|p| 1.02 * p).collect())
        .unwrap();
    solver
        .compute_into(&moved, Some(&reference), None, &mut out)
        .unwrap();
    assert_eq!(ptrs(&out), before, "a new frame must reuse the maps");
    assert!(out
        .elongation
        .as_ref()
        .unwrap()
        .values
        .iter()
        .all(|e| (e - 0.01).abs() < 1e-12));
}

/// A sphere squashed to a disc (z = 0: every dihedral 180 degrees, H = 0)
/// encloses no volume and is counted as flat; the sphere and a thin but real
/// ellipsoid (100:1) are not.
#[test]
fn a_flat_doubly_covered_surface_is_counted() {
    let m = cube_sphere(6, 30.0, Vec3::new(200.0, -50.0, 10.0));
    let describe = |m: &organflow::mesh::QuadMesh| {
        DescriptorSolver::new(DescribeConfig::default())
            .compute(m, None, None)
            .unwrap()
    };
    assert_eq!(describe(&m).flat_components, 0);
    let squash = |z: f64| {
        m.with_positions(
            m.positions
                .iter()
                .map(|p| Vec3::new(p.x, p.y, 10.0 + z * (p.z - 10.0)))
                .collect(),
        )
        .unwrap()
    };
    assert_eq!(describe(&squash(0.01)).flat_components, 0);
    let disc = describe(&squash(0.0));
    assert_eq!(disc.flat_components, 1);
    assert!(all_finite(&disc));
}
