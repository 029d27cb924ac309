//! `organflow mesh` end to end: outputs, report fields and failures.

use organflow::mesh::read_mesh;
use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::volume::write_volume;
use organflow::Vec3;
use std::process::Command;

/// Writes a ball of radius 12 mm at 1 mm to `path`.
fn write_ball(path: &std::path::Path) {
    write_volume(
        path,
        &shape_mask(&Shape::Ball { radius: 12.0 }, Vec3::zeros(), [1.0; 3]),
    )
    .unwrap();
}

fn organflow(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_organflow"))
        .args(args)
        .output()
        .expect("run organflow");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn mesh_command_writes_mesh_and_report() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mask_path = dir.path().join("bladder.nii.gz");
    write_volume(
        &mask_path,
        &shape_mask(&Shape::Bladder, Vec3::zeros(), [1.0; 3]),
    )
    .unwrap();
    let out = dir.path().join("m.vtk");
    let report = dir.path().join("r.json");
    let (ok, err) = organflow(&[
        "mesh",
        mask_path.to_str().unwrap(),
        "--vertices",
        "350",
        "--out",
        out.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for key in [
        "vertices",
        "faces",
        "pure_quad",
        "valence4",
        "edge_cv",
        "mean_dist_mm",
        "max_dist_mm",
        "euler",
        "genus",
        "ms",
    ] {
        assert!(r.get(key).is_some(), "report lacks {key}: {r}");
    }
    let mesh = read_mesh(&out).expect("read back");
    let q = mesh.to_quad_mesh().expect("pure quad file");
    assert_eq!(r["vertices"].as_u64(), Some(q.positions.len() as u64));
    assert_eq!(r["faces"].as_u64(), Some(q.topology().quads().len() as u64));
    assert_eq!(r["euler"].as_i64(), Some(2));
    assert_eq!(r["genus"].as_i64(), Some(0));
    assert_eq!(r["pure_quad"].as_bool(), Some(true));
    // OBJ and PLY by extension.
    for ext in ["obj", "ply"] {
        let o = dir.path().join(format!("m.{ext}"));
        let (ok, err) = organflow(&[
            "mesh",
            mask_path.to_str().unwrap(),
            "--out",
            o.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        assert_eq!(read_mesh(&o).unwrap().positions.len(), q.positions.len());
    }
}

#[test]
fn mesh_command_fails_clearly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ball = dir.path().join("ball.nii");
    write_ball(&ball);
    let torus = dir.path().join("torus.nii");
    let t = Shape::Torus {
        major: 14.0,
        minor: 6.0,
    };
    write_volume(&torus, &shape_mask(&t, Vec3::zeros(), [1.0; 3])).unwrap();
    let out = dir.path().join("m.vtk");
    let o = out.to_str().unwrap();
    let (ok, err) = organflow(&[
        "mesh",
        ball.to_str().unwrap(),
        "--out",
        "/nonexistent-dir/x/m.vtk",
    ]);
    assert!(
        !ok && err.contains("cannot write /nonexistent-dir/x/m.vtk"),
        "{err}"
    );
    let (ok, err) = organflow(&[
        "mesh",
        ball.to_str().unwrap(),
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("unknown mesh format"), "{err}");
    let (ok, err) = organflow(&["mesh", torus.to_str().unwrap(), "--out", o]);
    assert!(!ok && err.contains("genus 1"), "{err}");
    let (ok, err) = organflow(&[
        "mesh",
        ball.to_str().unwrap(),
        "--vertices",
        "3",
        "--out",
        o,
    ]);
    assert!(
        !ok && err.contains("--vertices 3: must be in 24..=200000"),
        "{err}"
    );
    // A negative count is a value of --vertices, not an unknown flag "-5".
    let (ok, err) = organflow(&[
        "mesh",
        ball.to_str().unwrap(),
        "--vertices",
        "-5",
        "--out",
        o,
    ]);
    assert!(
        !ok && err.contains("invalid value '-5' for '--vertices"),
        "{err}"
    );
    // Before any input is read, named as the option (a missing mask had
    // been reported first).
    let (ok, err) = organflow(&[
        "mesh",
        "/nonexistent.nii.gz",
        "--vertices",
        "10",
        "--out",
        o,
    ]);
    assert!(
        !ok && err.contains("--vertices 10: must be in 24..=200000")
            && !err.contains("nonexistent"),
        "{err}"
    );
    let (ok, err) = organflow(&["mesh", "/nonexistent.nii.gz", "--out", o]);
    assert!(!ok && err.contains("/nonexistent.nii.gz"), "{err}");
    // The same file as mesh and report left only the report.
    let (ok, err) = organflow(&["mesh", ball.to_str().unwrap(), "--out", o, "--report", o]);
    assert!(
        !ok && err.contains("--out and --report are the same path"),
        "{err}"
    );
    assert!(!out.exists(), "no output left behind on failure");
}

/// The tester's case: a round ball of radius 12 voxels meshed at N = 50
/// (a 5 x 2 x 2 box grid, edge CV 0.27) was told the organ is too
/// elongated or bent; the warning now blames the vertex count first and
/// still names the shape as the other cause. The mesh is written.
#[test]
fn a_round_ball_at_few_vertices_is_warned_about_the_count() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ball = dir.path().join("ball.nii.gz");
    write_ball(&ball);
    let out = dir.path().join("m.vtk");
    let (ok, err) = organflow(&[
        "mesh",
        ball.to_str().unwrap(),
        "--vertices",
        "50",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok && out.is_file(), "{err}");
    assert!(
        err.contains("at N = 50, on a box grid of 5 x 2 x 2 cells: likely the vertex count")
            && err.contains("--vertices, mesh.vertices")
            && err.contains("Less likely, the organ is too elongated or bent for one box chart"),
        "{err}"
    );
}
