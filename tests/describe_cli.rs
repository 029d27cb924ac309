//! `organflow describe` end to end: CSV and VTK outputs, reference and mask
//! columns, and the errors a user can cause.

mod describe_common;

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
    assert!(
        e.contains(&format!("against {}", f("a.vtk").display()))
            && e.contains("the reference has another connectivity (152 vertices and 150 quads"),
        "{e}"
    );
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
    // A negative radius is refused as a value, not as an unknown flag "-5".
    let e = stderr(organflow(&[
        &f("a.vtk"),
        p("--mask"),
        &f("missing.nii"),
        p("--radius"),
        p("-5"),
        p("--out"),
        &f("d.csv"),
    ]));
    assert!(e.contains("--radius -5: must be in (0, 1e6] (mm)"), "{e}");
}

/// Writes `quads` over the positions of a cube-sphere as an OBJ file.
fn write_obj(path: &Path, positions: &[Vec3], quads: &[[u32; 4]]) {
    let mut text = String::new();
    for q in positions {
        text.push_str(&format!("v {} {} {}\n", q.x, q.y, q.z));
    }
    for f in quads {
        text.push_str(&format!(
            "f {} {} {} {}\n",
            f[0] + 1,
            f[1] + 1,
            f[2] + 1,
            f[3] + 1
        ));
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn surfaces_that_are_not_closed_oriented_manifolds_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let f = |n: &str| dir.path().join(n);
    let m = cube_sphere(5, 30.0, Vec3::zeros());
    let (pos, quads) = (m.positions.clone(), m.topology().quads().to_vec());
    let refused = |name: &str, pos: &[Vec3], quads: &[[u32; 4]], what: &str| {
        write_obj(&f(name), pos, quads);
        let o = organflow(&[&f(name), p("--out"), &f("d.csv")]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{name}: {e}");
        assert!(e.contains(name) && e.contains(what), "{name}: {e}");
        assert!(!f("d.csv").exists(), "{name}: no output on error");
    };
    let not_closed = "not a closed, consistently oriented quad surface";
    // One quad missing: a hole.
    refused("open.obj", &pos, &quads[1..], "boundary edge");
    // One quad turned over (its dihedral angles near 180 degrees otherwise).
    let mut flipped = quads.clone();
    flipped[4].reverse();
    refused("flipped.obj", &pos, &flipped, not_closed);
    // Two balls sharing one vertex (a pinched, non-manifold vertex).
    let n = pos.len() as u32;
    let mut pinched_pos = pos.clone();
    pinched_pos.extend(pos.iter().map(|q| q + Vec3::new(60.0, 0.0, 0.0)));
    let shared = quads[0][0];
    let mut pinched = quads.clone();
    pinched.extend(
        quads
            .iter()
            .map(|q| q.map(|v| if v == shared { v } else { v + n })),
    );
    refused("pinched.obj", &pinched_pos, &pinched, not_closed);
    // A vertex no face uses.
    let mut extra = pos.clone();
    extra.push(Vec3::new(100.0, 0.0, 0.0));
    refused(
        "unused.obj",
        &extra,
        &quads,
        &format!("vertex {} belongs to no face", pos.len()),
    );
    // Inward faces are accepted: the curvature stays > 0 on the convex ball.
    let inward: Vec<[u32; 4]> = quads.iter().map(|q| [q[3], q[2], q[1], q[0]]).collect();
    write_obj(&f("inward.obj"), &pos, &inward);
    let o = organflow(&[&f("inward.obj"), p("--out"), &f("d.csv")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("the faces turn inwards"));
    let text = std::fs::read_to_string(f("d.csv")).unwrap();
    for line in text.lines().skip(1) {
        let h: f64 = line.split(',').nth(3).unwrap().parse().unwrap();
        // Within the 3 % of the outward cube-sphere above.
        assert!((h * 30.0 - 1.0).abs() < 0.03, "H {h}");
    }
}

/// An --out that is the mesh being described (or its reference) is refused
/// before anything is written; the mesh is unchanged.
#[test]
fn an_output_that_is_an_input_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.vtk");
    let b = dir.path().join("b.vtk");
    for m in [&a, &b] {
        write_mesh(m, &cube_sphere(5, 30.0, Vec3::zeros()), &[], false).unwrap();
    }
    let before = std::fs::read(&a).unwrap();
    for args in [
        vec![a.as_path(), p("--out"), a.as_path()],
        vec![
            b.as_path(),
            p("--reference"),
            a.as_path(),
            p("--out"),
            a.as_path(),
        ],
    ] {
        let o = organflow(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success()
                && err.contains(&format!(
                    "--out {0} is the input {0}: it would be overwritten",
                    a.display()
                )),
            "{err}"
        );
    }
    assert_eq!(std::fs::read(&a).unwrap(), before, "the mesh was changed");
}

/// Degenerate faces are warned about in the reference as in the described
/// mesh, naming the file (the reference's went unmentioned).
#[test]
fn a_reference_with_degenerate_faces_is_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let m = cube_sphere(6, 20.0, Vec3::zeros());
    let q = m.topology().quads()[40];
    let centroid = q.iter().map(|&i| m.positions[i as usize]).sum::<Vec3>() / 4.0;
    let mut collapsed = m.positions.clone();
    for &i in &q {
        collapsed[i as usize] = centroid;
    }
    let (mesh, reference) = (dir.path().join("m.obj"), dir.path().join("ref.obj"));
    write_obj(&mesh, &m.positions, m.topology().quads());
    write_obj(&reference, &collapsed, m.topology().quads());
    let out = dir.path().join("d.csv");
    let o = organflow(&[&mesh, p("--reference"), &reference, p("--out"), &out]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let want = format!("{}: 5 degenerate (zero-area) face(s)", reference.display());
    assert!(err.contains(&want), "{err}");
    assert!(
        !err.contains(&format!("{}: 5 degenerate", mesh.display())),
        "{err}"
    );
}

/// A mesh in metres (a 30 mm ball written as 0.03) passed every check with
/// exit 0 and no word: it is described, with a warning about the units.
#[test]
fn a_mesh_under_a_millimetre_is_warned_about_as_metres() {
    let dir = tempfile::tempdir().unwrap();
    let (mesh, out) = (dir.path().join("m.obj"), dir.path().join("d.csv"));
    let m = cube_sphere(5, 0.03, Vec3::zeros());
    write_obj(&mesh, &m.positions, m.topology().quads());
    let o = organflow(&[&mesh, p("--out"), &out]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(
        e.contains("an organ of 0.10")
            && e.contains("mm (bounding-box diagonal): is the mesh in metres?"),
        "{e}"
    );
    // A 30 mm ball is not warned about.
    let m = cube_sphere(5, 30.0, Vec3::zeros());
    write_obj(&mesh, &m.positions, m.topology().quads());
    let o = organflow(&[&mesh, p("--out"), &out]);
    assert!(!String::from_utf8_lossy(&o.stderr).contains("metres"));
}

/// Each quad owning its 4 vertices (an unwelded export) reads as boundary
/// edges everywhere; the refusal says the vertices coincide.
#[test]
fn unwelded_quads_are_refused_with_a_weld_hint() {
    let dir = tempfile::tempdir().unwrap();
    let (mesh, out) = (dir.path().join("u.obj"), dir.path().join("d.csv"));
    let m = cube_sphere(3, 30.0, Vec3::zeros());
    let mut pos = Vec::new();
    let mut quads = Vec::new();
    for q in m.topology().quads() {
        let base = pos.len() as u32;
        pos.extend(q.iter().map(|&i| m.positions[i as usize]));
        quads.push([base, base + 1, base + 2, base + 3]);
    }
    write_obj(&mesh, &pos, &quads);
    let o = organflow(&[&mesh, p("--out"), &out]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("is a boundary edge")
            && e.contains(&format!(
                "({} vertices share a position with another: weld duplicate vertices)",
                pos.len()
            )),
        "{e}"
    );
}

/// A flat, doubly covered surface (a sphere squashed to a disc) is warned
/// about, naming the file; so is a mesh of two surfaces one of which turns
/// inwards (its curvature is still > 0 on both).
#[test]
fn flat_and_partly_inward_meshes_are_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let m = cube_sphere(6, 30.0, Vec3::zeros());
    let flat: Vec<Vec3> = m
        .positions
        .iter()
        .map(|p| Vec3::new(p.x, p.y, 0.0))
        .collect();
    let disc = dir.path().join("disc.obj");
    write_obj(&disc, &flat, m.topology().quads());
    let out = dir.path().join("d.csv");
    let o = organflow(&[&disc, p("--out"), &out]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let want = format!("{}: 1 surface(s) enclose no volume (flat", disc.display());
    assert!(err.contains(&want), "{err}");

    let (two_spheres, _) = describe_common::two_spheres_small_inward(6);
    let two = dir.path().join("two.obj");
    write_obj(&two, &two_spheres.positions, two_spheres.topology().quads());
    let o = organflow(&[&two, p("--out"), &out]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let want = format!(
        "{}: the faces of 1 of its 2 surfaces turn inwards",
        two.display()
    );
    assert!(err.contains(&want), "{err}");
    assert!(!err.contains("enclose no volume"), "{err}");
}
