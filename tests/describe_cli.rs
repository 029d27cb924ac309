//! `organflow describe` end to end: CSV and VTK outputs, reference and mask
//! columns, and the errors a user can cause.

use organflow::mesh::cube_sphere;
use organflow::mesh::io::{read_mesh, write_mesh};
use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::volume::write_volume;
use organflow::Vec3;
use std::path::Path;
use std::process::{Command, Output};

fn organflow(args: &[&Path]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_organflow"))
        .arg("describe")
        .args(args)
        .output()
        .expect("runs the binary")
}

fn p(s: &str) -> &Path {
    Path::new(s)
}

#[test]
fn csv_has_the_geometric_columns_and_sphere_curvature() {
    let dir = tempfile::tempdir().unwrap();
    let (mesh, out) = (dir.path().join("ball.vtk"), dir.path().join("d.csv"));
    let m = cube_sphere(8, 30.0, Vec3::zeros());
    write_mesh(&mesh, &m, &[], false).unwrap();
    let o = organflow(&[&mesh, p("--out"), &out]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "x,y,z,mean_curvature,neighbour_distance,max_dihedral_deg"
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), m.positions.len());
    for (row, q) in rows.iter().zip(&m.positions) {
        // Positions round-trip exactly; H within the 3 % of the library test.
        assert_eq!([row[0], row[1], row[2]], [q.x, q.y, q.z]);
        assert!((row[3] * 30.0 - 1.0).abs() < 0.03, "H {}", row[3]);
    }
}

#[test]
fn vtk_with_reference_and_mask_has_every_column() {
    let dir = tempfile::tempdir().unwrap();
    let f = |n: &str| dir.path().join(n);
    let centre = Vec3::new(0.5, 1.0, -1.5);
    let rest = cube_sphere(8, 30.0, centre);
    let grown = rest
        .with_positions(
            rest.positions
                .iter()
                .map(|q| centre + 1.02 * (q - centre))
                .collect(),
        )
        .unwrap();
    write_mesh(&f("rest.ply"), &rest, &[], false).unwrap();
    write_mesh(&f("grown.obj"), &grown, &[], false).unwrap();
    let mask = shape_mask(&Shape::Ball { radius: 30.6 }, centre, [1.0; 3]);
    write_volume(&f("mask.nii.gz"), &mask).unwrap();
    let o = organflow(&[
        &f("grown.obj"),
        p("--reference"),
        &f("rest.ply"),
        p("--mask"),
        &f("mask.nii.gz"),
        p("--out"),
        &f("d.vtk"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let back = read_mesh(&f("d.vtk")).unwrap();
    assert_eq!(back.positions.len(), rest.positions.len());
    let names: Vec<&str> = back.scalars.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "mean_curvature",
            "neighbour_distance",
            "max_dihedral_deg",
            "elongation",
            "distortion_deg",
            "geodesic_feature",
            "implicit_curvature"
        ]
    );
    // Uniform 2 % growth: E = 0.01 exactly, no distortion.
    assert!(back
        .scalar("elongation")
        .unwrap()
        .iter()
        .all(|e| (e - 0.01).abs() < 1e-12));
    assert!(back
        .scalar("distortion_deg")
        .unwrap()
        .iter()
        .all(|&x| x < 1e-6));
    // Ball: the feature is nearly constant over the surface (radial paths).
    let feat = back.scalar("geodesic_feature").unwrap();
    let (lo, hi) = feat
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
    assert!(lo > 0.0 && hi / lo < 1.1, "feature range {lo}..{hi}");
}

#[test]
fn user_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let f = |n: &str| dir.path().join(n);
    write_mesh(
        &f("a.vtk"),
        &cube_sphere(5, 30.0, Vec3::zeros()),
        &[],
        false,
    )
    .unwrap();
    write_mesh(
        &f("b.vtk"),
        &cube_sphere(6, 30.0, Vec3::zeros()),
        &[],
        false,
    )
    .unwrap();
    let stderr = |o: Output| {
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = stderr(organflow(&[
        &f("b.vtk"),
        p("--reference"),
        &f("a.vtk"),
        p("--out"),
        &f("d.csv"),
    ]));
    assert!(e.contains("reference has a different connectivity"), "{e}");
    assert!(!f("d.csv").exists(), "no output on error");
    let e = stderr(organflow(&[&f("a.vtk"), p("--out"), &f("d.txt")]));
    assert!(e.contains("use a .csv or .vtk"), "{e}");
    let e = stderr(organflow(&[&f("missing.vtk"), p("--out"), &f("d.csv")]));
    assert!(e.contains("missing.vtk"), "{e}");
    let e = stderr(organflow(&[
        &f("a.vtk"),
        p("--radius"),
        p("40"),
        p("--out"),
        &f("d.csv"),
    ]));
    assert!(e.contains("--mask"), "{e}");
}
