//! `organflow track` end to end: a quad mesh and a voxelised ball on disk.

use organflow::mesh::{cube_sphere, write_mesh};
use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::volume::{write_volume, Volume};
use organflow::Vec3;
use std::process::Command;

fn organflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_organflow"))
}

/// Writes a ball mask of `radius` at `centre` and a cube-sphere source mesh
/// (`n` x `n` per face, radius `source_r`) in `dir`, then runs
/// `organflow track` on them with `--max-iter iters` into out.vtk and
/// report.json; returns the run and those two paths.
fn track_ball(
    dir: &std::path::Path,
    radius: f64,
    centre: Vec3,
    n: usize,
    source_r: f64,
    iters: &str,
) -> (std::process::Output, std::path::PathBuf, std::path::PathBuf) {
    let mask_path = dir.join("ball.nii.gz");
    write_volume(
        &mask_path,
        &shape_mask(&Shape::Ball { radius }, centre, [1.0; 3]),
    )
    .unwrap();
    let src_path = dir.join("src.vtk");
    write_mesh(
        &src_path,
        &cube_sphere(n, source_r, Vec3::zeros()),
        &[],
        true,
    )
    .unwrap();
    let (out, report) = (dir.join("out.vtk"), dir.join("report.json"));
    let st = organflow()
        .args([
            "track",
            src_path.to_str().unwrap(),
            mask_path.to_str().unwrap(),
        ])
        .args([
            "--out",
            out.to_str().unwrap(),
            "--report",
            report.to_str().unwrap(),
        ])
        .args(["--max-iter", iters])
        .output()
        .unwrap();
    (st, out, report)
}

/// A 152-vertex sphere of radius 14 tracked onto a voxelised 15 mm ball (1 mm
/// voxels): the report's exact point-to-triangle mean distance to the
/// marching-cubes surface is <= 0.1 mm (1 mm to go at the start).
#[test]
fn track_command_writes_mesh_and_report() {
    let dir = tempfile::tempdir().unwrap();
    let (st, out, report) = track_ball(dir.path(), 15.0, Vec3::zeros(), 5, 14.0, "40");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for key in [
        "iterations",
        "cost",
        "mean_dist_mm",
        "max_dist_mm",
        "control_points",
        "ms",
    ] {
        assert!(r.get(key).is_some(), "report lacks {key}: {r}");
    }
    let mean = r["mean_dist_mm"].as_f64().unwrap();
    assert!(mean <= 0.1, "mean distance {mean}");
    let moved = organflow::mesh::read_mesh(&out)
        .unwrap()
        .to_quad_mesh()
        .unwrap();
    assert_eq!(moved.positions.len(), 152);
}

/// An empty target mask: exit code 1 and a message naming the problem.
#[test]
fn empty_target_mask_fails_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let mask = shape_mask(&Shape::Ball { radius: 15.0 }, Vec3::zeros(), [1.0; 3]);
    let empty = Volume::filled(mask.grid.clone(), 0u8);
    let mask_path = dir.path().join("empty.nii");
    write_volume(&mask_path, &empty).unwrap();
    let src_path = dir.path().join("src.vtk");
    write_mesh(&src_path, &cube_sphere(4, 14.0, Vec3::zeros()), &[], true).unwrap();
    let out = dir.path().join("out.vtk");
    let st = organflow()
        .args([
            "track",
            src_path.to_str().unwrap(),
            mask_path.to_str().unwrap(),
        ])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("empty"), "{err}");
    assert!(!out.exists(), "no mesh written on failure");
}

/// Source and target too far apart to converge, though close enough to pass
/// the tracker's overlap check (a 20 mm sphere and a 20 mm ball 40 mm away,
/// beyond the reach of the 8 mm kernels): a clear failure, exit 1, no mesh
/// written, and the report says why.
#[test]
fn shapes_too_far_apart_fail_with_a_report() {
    let dir = tempfile::tempdir().unwrap();
    let (st, out, report) = track_ball(dir.path(), 20.0, Vec3::new(40.0, 0.0, 0.0), 5, 20.0, "30");
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && !err.contains("panicked"), "{err}");
    assert!(
        err.contains("tracking failed") && err.contains("too far apart"),
        "{err}"
    );
    assert!(!out.exists(), "no mesh written on failure");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["ok"], false, "{r}");
    assert!(r["mean_dist_mm"].as_f64().unwrap() > 3.0, "{r}");
    assert!(r["failure"].as_str().unwrap().contains("--max-dist"), "{r}");
}

/// Tracking errors raised before any optimisation (surfaces barely
/// overlapping: a 15 mm ball 40 mm away) also write the report, ok = false.
#[test]
fn early_refusals_write_the_report_too() {
    let dir = tempfile::tempdir().unwrap();
    let (st, out, report) = track_ball(dir.path(), 15.0, Vec3::new(40.0, 0.0, 0.0), 4, 14.0, "30");
    let err = String::from_utf8_lossy(&st.stderr);
    // The message names both files (the tracker's own error names none).
    let files = format!(
        "tracking {} onto {}: ",
        dir.path().join("src.vtk").display(),
        dir.path().join("ball.nii.gz").display()
    );
    assert!(
        !st.status.success()
            && err.contains(&format!("{files}source and target are too far apart")),
        "{err}"
    );
    assert!(!out.exists());
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["ok"], false, "{r}");
    assert!(
        r["failure"].as_str().unwrap().contains("too far apart"),
        "{r}"
    );
}

/// Target points without an area column, sampled 4x more sparsely than the
/// surface (1/N weights: each point would count 1 mm^2 and the target look
/// 3x too small): each point's area is estimated from the point density, so
/// the size check passes and the sphere tracks onto the 16 mm sphere the
/// points lie on.
#[test]
fn target_points_without_areas_get_areas_from_the_density() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.vtk");
    write_mesh(&src, &cube_sphere(5, 15.0, Vec3::zeros()), &[], true).unwrap();
    let pts = cube_sphere(10, 16.0, Vec3::zeros());
    let mut csv = String::from("x,y,z\n");
    for p in &pts.positions {
        csv.push_str(&format!("{},{},{}\n", p.x, p.y, p.z));
    }
    let csv_path = dir.path().join("pts.csv");
    std::fs::write(&csv_path, csv).unwrap();
    let report = dir.path().join("r.json");
    let out = dir.path().join("out.vtk");
    let st = organflow()
        .args([
            "track",
            src.to_str().unwrap(),
            "--target-points",
            csv_path.to_str().unwrap(),
        ])
        .args([
            "--out",
            out.to_str().unwrap(),
            "--report",
            report.to_str().unwrap(),
        ])
        .args(["--max-iter", "40"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(st.status.success(), "{err}");
    assert!(pts.positions.len() < 1000, "{} points", pts.positions.len());
    let moved = organflow::mesh::read_mesh(&out)
        .unwrap()
        .to_quad_mesh()
        .unwrap();
    let mean_r =
        moved.positions.iter().map(|p| p.norm()).sum::<f64>() / moved.positions.len() as f64;
    assert!((mean_r - 16.0).abs() < 0.3, "mean radius {mean_r}");
}

/// A temporary directory holding ball.nii.gz, a 15 mm ball at 1 mm.
fn ball_mask() -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let mask = dir.path().join("ball.nii.gz");
    write_volume(
        &mask,
        &shape_mask(&Shape::Ball { radius: 15.0 }, Vec3::zeros(), [1.0; 3]),
    )
    .unwrap();
    (dir, mask)
}

/// Outputs are checked before tracking: an --out or --report that is an
/// input is refused (the input unchanged), and a --report in a missing
/// directory fails before the mesh is written (it exited 1 after writing it).
#[test]
fn unusable_outputs_are_refused_before_tracking() {
    let (dir, mask) = ball_mask();
    let src = dir.path().join("src.vtk");
    write_mesh(&src, &cube_sphere(4, 14.0, Vec3::zeros()), &[], true).unwrap();
    let (src_bytes, mask_bytes) = (std::fs::read(&src).unwrap(), std::fs::read(&mask).unwrap());
    let out = dir.path().join("out.vtk");
    let missing = dir.path().join("nodir").join("r.json");
    for (extra, want) in [
        (
            vec!["--out", src.to_str().unwrap()],
            format!(
                "--out {0} is the input {0}: it would be overwritten",
                src.display()
            ),
        ),
        (
            vec![
                "--out",
                out.to_str().unwrap(),
                "--report",
                mask.to_str().unwrap(),
            ],
            format!("--report {0} is the input {0}", mask.display()),
        ),
        (
            vec![
                "--out",
                out.to_str().unwrap(),
                "--report",
                missing.to_str().unwrap(),
            ],
            format!("cannot write {}", missing.display()),
        ),
        // The same file for both: only the report was left.
        (
            vec![
                "--out",
                out.to_str().unwrap(),
                "--report",
                out.to_str().unwrap(),
            ],
            format!(
                "--out and --report are the same path {}: one would overwrite the other",
                out.display()
            ),
        ),
    ] {
        let st = organflow()
            .args(["track", src.to_str().unwrap(), mask.to_str().unwrap()])
            .args(&extra)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&st.stderr);
        assert!(
            !st.status.success() && err.contains(&want),
            "{extra:?}: {err}"
        );
        assert!(!out.exists(), "{extra:?}: a mesh was written");
    }
    assert_eq!(std::fs::read(&src).unwrap(), src_bytes);
    assert_eq!(std::fs::read(&mask).unwrap(), mask_bytes);
}

/// A source mesh with a hole (one quad removed) is refused as describe
/// refuses it (track accepted it); a prune_factor leaving no control point is
/// refused when the tracker is built, naming the key.
#[test]
fn an_open_source_mesh_and_an_empty_control_grid_are_refused() {
    let (dir, mask) = ball_mask();
    let sphere = cube_sphere(4, 14.0, Vec3::zeros());
    let mut obj = String::new();
    for p in &sphere.positions {
        obj += &format!("v {} {} {}\n", p.x, p.y, p.z);
    }
    let quads = sphere.topology().quads();
    for q in &quads[..quads.len() - 1] {
        obj += &format!("f {} {} {} {}\n", q[0] + 1, q[1] + 1, q[2] + 1, q[3] + 1);
    }
    let src = dir.path().join("holed.obj");
    std::fs::write(&src, obj).unwrap();
    let out = dir.path().join("out.vtk");
    let st = organflow()
        .args(["track", src.to_str().unwrap(), mask.to_str().unwrap()])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        !st.status.success()
            && err.contains(&format!(
                "source mesh: {}: not a closed, consistently oriented quad surface",
                src.display()
            )),
        "{err}"
    );
    assert!(!out.exists());
    let cfg = organflow::track::TrackConfig {
        prune_factor: Some(1e-300),
        ..Default::default()
    };
    let e = organflow::track::Tracker::new(cfg).unwrap_err().to_string();
    assert!(
        e.contains("prune_factor = 1e-300: must be a finite number >= 0.866"),
        "{e}"
    );
}

/// A rigid shift the surface distance cannot follow tangentially: a 20 mm
/// sphere tracked onto the same ball 12 mm away ends on the target's
/// surface, but its edges are strained (a shift keeps every edge), and the
/// report warns of it.
#[test]
fn a_strained_mesh_is_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let (st, _, report) = track_ball(dir.path(), 20.0, Vec3::new(12.0, 0.0, 0.0), 5, 20.0, "100");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    println!("{r}");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let warnings = r["warnings"].to_string();
    assert!(
        warnings.contains("strained by a slide along the surface"),
        "{r}"
    );
}

/// An attachment width too small for the grid to hold names the option and
/// the smallest width whose grid fits.
#[test]
fn a_too_small_attachment_width_names_the_least_that_fits() {
    let dir = tempfile::tempdir().unwrap();
    let (_, _, _) = track_ball(dir.path(), 20.0, Vec3::zeros(), 5, 19.0, "1");
    let run = |width: &str| {
        organflow()
            .arg("track")
            .arg(dir.path().join("src.vtk"))
            .arg(dir.path().join("ball.nii.gz"))
            .arg("--out")
            .arg(dir.path().join("w.vtk"))
            .args(["--attachment-width", width, "--max-iter", "2"])
            .output()
            .unwrap()
    };
    let o = run("0.2");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && !err.contains("panicked"), "{err}");
    let least = err
        .split("a width too small for it: at least ")
        .nth(1)
        .and_then(|s| s.split(" mm fits (--attachment-width").next())
        .unwrap_or_else(|| panic!("{err}"));
    assert!(least.parse::<f64>().unwrap() > 0.2, "{err}");
    // That width's grid fits (the run may still fail on its own merits: at
    // so small a width the measures barely overlap).
    let err = String::from_utf8_lossy(&run(least).stderr).into_owned();
    assert!(
        !err.contains("attachment grid") && !err.contains("panicked"),
        "{err}"
    );
}
