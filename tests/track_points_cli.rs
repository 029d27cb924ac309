//! `organflow track --target-points` end to end: columns read by name,
//! per-point areas estimated from the point density when the file has none,
//! point-to-mesh distances, options refused up front. Truth is analytic
//! (spheres and ellipsoids, a known scaling).

use organflow::mesh::{cube_sphere, read_mesh, write_mesh, QuadMesh};
use organflow::Vec3;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Semi-axes of the test ellipsoid, mm (a bladder-sized organ).
const AXES: [f64; 3] = [30.0, 24.0, 20.0];

fn organflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_organflow"))
}

/// Radial projection of `p` onto the ellipsoid of semi-axes `a` about the origin.
fn on_ellipsoid(p: Vec3, a: [f64; 3]) -> Vec3 {
    let d = p.normalize();
    d / ((d.x / a[0]).powi(2) + (d.y / a[1]).powi(2) + (d.z / a[2]).powi(2)).sqrt()
}

/// Distance of `p` from the ellipsoid `a`, to first order (|F - 1| / |grad F|
/// with F = sum (x_i / a_i)^2): exact to O(d^2 / a) ~ 1e-3 mm at d = 0.2 mm.
fn ellipsoid_distance(p: Vec3, a: [f64; 3]) -> f64 {
    let f = (0..3).map(|i| (p[i] / a[i]).powi(2)).sum::<f64>();
    let g = Vec3::new(
        2.0 * p.x / (a[0] * a[0]),
        2.0 * p.y / (a[1] * a[1]),
        2.0 * p.z / (a[2] * a[2]),
    );
    (f - 1.0).abs() / g.norm()
}

/// Quad mesh of the ellipsoid `a`: cube-sphere(n) projected radially.
fn quad_ellipsoid(n: usize, a: [f64; 3]) -> QuadMesh {
    let m = cube_sphere(n, 1.0, Vec3::zeros());
    let p = m.positions.iter().map(|&p| on_ellipsoid(p, a)).collect();
    m.with_positions(p).unwrap()
}

/// Points on the ellipsoid `a`, sampled unevenly: the vertices of a dense
/// cube-sphere (itself 1.7x denser at the cube's corners than at its face
/// centres), thinned by a deterministic hash to a kept fraction rising from
/// 0.2 at x = -a_x to 1 at x = +a_x: a 5x density ramp on top.
fn uneven_points(a: [f64; 3]) -> Vec<Vec3> {
    cube_sphere(40, 1.0, Vec3::zeros())
        .positions
        .iter()
        .enumerate()
        .filter(|(i, p)| {
            let u = ((*i as f64 * 12.9898).sin() * 43_758.545_3).rem_euclid(1.0);
            u < 0.2 + 0.8 * (0.5 + 0.5 * p.x)
        })
        .map(|(_, &p)| on_ellipsoid(p, a))
        .collect()
}

fn write_points(path: &Path, header: &str, rows: impl Iterator<Item = String>) {
    let mut text = format!("{header}\n");
    for r in rows {
        text.push_str(&r);
        text.push('\n');
    }
    std::fs::write(path, text).unwrap();
}

/// Tracks `src` onto `pts` written as an `x,y,z` file (no areas) in `dir`;
/// asserts success and returns the report and the moved mesh.
fn track_xyz(dir: &Path, src: &QuadMesh, pts: &[Vec3]) -> (serde_json::Value, QuadMesh) {
    let path = dir.join("pts.csv");
    write_points(
        &path,
        "x,y,z",
        pts.iter().map(|p| format!("{},{},{}", p.x, p.y, p.z)),
    );
    let (st, report, moved) = track_points(dir, src, &path, &[]);
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    (report.unwrap(), moved.unwrap())
}

/// Runs `organflow track SRC --target-points PTS --out out.vtk --report
/// report.json` plus `extra` in `dir`; returns the run, the report (if
/// written) and the output mesh (if written).
fn track_points(
    dir: &Path,
    src: &QuadMesh,
    pts: &Path,
    extra: &[&str],
) -> (Output, Option<serde_json::Value>, Option<QuadMesh>) {
    let src_path = dir.join("src.vtk");
    write_mesh(&src_path, src, &[], true).unwrap();
    let (out, report): (PathBuf, PathBuf) = (dir.join("out.vtk"), dir.join("report.json"));
    let _ = std::fs::remove_file(&out);
    let _ = std::fs::remove_file(&report);
    let st = organflow()
        .arg("track")
        .arg(&src_path)
        .arg("--target-points")
        .arg(pts)
        .arg("--out")
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .args(extra)
        .output()
        .unwrap();
    let report = std::fs::read_to_string(&report)
        .ok()
        .map(|t| serde_json::from_str(&t).unwrap());
    let mesh = out
        .exists()
        .then(|| read_mesh(&out).unwrap().to_quad_mesh().unwrap());
    (st, report, mesh)
}

fn mean_move(a: &QuadMesh, b: &QuadMesh) -> f64 {
    let d: f64 = a
        .positions
        .iter()
        .zip(&b.positions)
        .map(|(p, q)| (p - q).norm())
        .sum();
    d / a.positions.len() as f64
}

/// A 15 mm sphere at the origin tracked onto points of a 16 mm sphere
/// centred at (3, -2, 1), written `z,y,x` after a pandas index column, and
/// again with R's quoted header: the moved vertices lie <= 0.2 mm from that
/// sphere on average both times (measured 0.08; read positionally, the
/// target would be the sphere about (1, -2, 3), 2.8 mm away, leaving them
/// ~1.4 mm off). A header naming no x, y, z is refused.
#[test]
fn target_point_columns_are_read_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let centre = Vec3::new(3.0, -2.0, 1.0);
    let pts: Vec<Vec3> = cube_sphere(12, 16.0, centre).positions;
    let src = cube_sphere(5, 15.0, Vec3::zeros());
    let path = dir.path().join("pts.csv");
    for (header, row) in [
        (
            ",z,y,x",
            (|i: usize, p: &Vec3| format!("{i},{},{},{}", p.z, p.y, p.x)) as fn(_, &_) -> _,
        ),
        ("\"\",\"x\",\"y\",\"z\"", |i, p| {
            format!("\"{}\",{},{},{}", i + 1, p.x, p.y, p.z)
        }),
    ] {
        write_points(
            &path,
            header,
            pts.iter().enumerate().map(|(i, p)| row(i, p)),
        );
        let (st, report, moved) = track_points(dir.path(), &src, &path, &[]);
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        let moved = moved.unwrap();
        let d = moved
            .positions
            .iter()
            .map(|p| ((p - centre).norm() - 16.0).abs())
            .sum::<f64>()
            / moved.positions.len() as f64;
        assert!(
            d <= 0.2,
            "{header}: mean distance {d} mm to the sphere: {report:?}"
        );
    }
    write_points(
        &path,
        "a,b,c",
        pts.iter().map(|p| format!("{},{},{}", p.x, p.y, p.z)),
    );
    let (st, report, moved) = track_points(dir.path(), &src, &path, &[]);
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        !st.status.success() && err.contains("no column x, y, z"),
        "{err}"
    );
    assert!(moved.is_none() && report.is_none());
}

/// Self-registration onto unevenly sampled points without areas: a 296-vertex
/// quad mesh of the ellipsoid and ~5,800 points on the same ellipsoid whose
/// density varies 5x and more. With areas estimated from the density the
/// vertices move <= 0.1 mm on average (the self-registration bar;
/// measured 0.04). The same points with equal areas (the 1/N measure) fold
/// the mesh (68 faces flipped), so the sampling is uneven enough for the
/// test to mean something; a folded result is a failure: exit 1, no mesh,
/// `ok: false` and the reason in `failure`.
#[test]
fn uneven_points_without_areas_leave_a_self_registration_still() {
    let dir = tempfile::tempdir().unwrap();
    let src = quad_ellipsoid(7, AXES);
    let pts = uneven_points(AXES);
    let (report, moved) = track_xyz(dir.path(), &src, &pts);
    let path = dir.path().join("pts.csv");
    let m = mean_move(&src, &moved);
    assert!(m <= 0.1, "mean vertex move {m} mm: {report}");
    assert_eq!(report["flipped_faces"], 0, "{report}");
    write_points(
        &path,
        "x,y,z,area_mm2",
        pts.iter().map(|p| format!("{},{},{},1", p.x, p.y, p.z)),
    );
    let (st, report, moved) = track_points(dir.path(), &src, &path, &[]);
    let report = report.unwrap();
    assert_eq!(st.status.code(), Some(1), "{report}");
    assert!(moved.is_none(), "no mesh written for a folded result");
    assert!(report["flipped_faces"].as_u64().unwrap() > 0, "{report}");
    assert_eq!(report["ok"], false, "{report}");
    assert!(
        report["failure"]
            .as_str()
            .unwrap()
            .contains("flipped orientation"),
        "{report}"
    );
}

/// A known affine map: the quad mesh of the ellipsoid tracked onto uneven
/// points (no areas) of the ellipsoid scaled by (1.08, 0.96, 0.97): the moved
/// vertices lie <= 0.1 mm on average from the scaled ellipsoid (the issue's
/// to-surface bar); the report's point-to-mesh mean is <= 0.3 mm (it also
/// holds the sag of the mesh's flat triangles between the vertices, ~0.2 mm
/// at this resolution).
#[test]
fn uneven_points_without_areas_track_a_known_scaling() {
    let dir = tempfile::tempdir().unwrap();
    let s = [1.08, 0.96, 0.97];
    let scaled = [AXES[0] * s[0], AXES[1] * s[1], AXES[2] * s[2]];
    let src = quad_ellipsoid(7, AXES);
    let pts = uneven_points(scaled);
    let (report, moved) = track_xyz(dir.path(), &src, &pts);
    let d: f64 = moved
        .positions
        .iter()
        .map(|&p| ellipsoid_distance(p, scaled))
        .sum::<f64>()
        / moved.positions.len() as f64;
    assert!(
        d <= 0.1,
        "mean distance to the scaled ellipsoid {d} mm: {report}"
    );
    let reported = report["mean_dist_mm"].as_f64().unwrap();
    assert!(reported <= 0.3, "{report}");
    assert_eq!(report["distance_to"], "points_to_mesh", "{report}");
}

/// Sparse points with areas: a 386-vertex sphere of radius 30 registered onto
/// its own face centres (~6 mm apart, quad areas given). The vertices barely
/// move (<= 0.5 mm: the flat quads' centres lie inside the curved patches
/// the tracker fits), and the reported distance, target points to the moved
/// mesh, stays under 0.5 mm, within the default --max-dist 3; the nearest
/// target point is ~4 mm from a vertex, which failed it before.
#[test]
fn sparse_points_are_measured_from_the_points_to_the_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let src = cube_sphere(8, 30.0, Vec3::zeros());
    let path = dir.path().join("faces.csv");
    let rows = src.topology().quads().iter().map(|q| {
        let [a, b, c, d] = q.map(|i| src.positions[i as usize]);
        let centre = (a + b + c + d) / 4.0;
        let area = 0.5 * (c - a).cross(&(d - b)).norm();
        format!("{},{},{},{area}", centre.x, centre.y, centre.z)
    });
    write_points(&path, "x,y,z,area_mm2", rows);
    let (st, report, moved) = track_points(dir.path(), &src, &path, &[]);
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let report = report.unwrap();
    let m = mean_move(&src, &moved.unwrap());
    assert!(m <= 0.5, "mean vertex move {m} mm");
    let reported = report["mean_dist_mm"].as_f64().unwrap();
    assert!(reported <= 0.5, "{report}");
}

/// Stopping at --max-iter is a warning on stderr and in the report, not a
/// failure (the mesh is written, ok stays true).
#[test]
fn stopping_at_max_iter_is_reported_as_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let src = cube_sphere(5, 15.0, Vec3::zeros());
    let path = dir.path().join("pts.csv");
    let pts = cube_sphere(12, 16.0, Vec3::zeros()).positions;
    write_points(
        &path,
        "x,y,z",
        pts.iter().map(|p| format!("{},{},{}", p.x, p.y, p.z)),
    );
    let (st, report, moved) = track_points(dir.path(), &src, &path, &["--max-iter", "1"]);
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(st.status.success() && moved.is_some(), "{err}");
    let report = report.unwrap();
    assert_eq!(report["stop"], "max_iter", "{report}");
    assert_eq!(report["ok"], true, "{report}");
    let w = report["warnings"][0].as_str().unwrap_or_default();
    assert!(
        w.contains("--max-iter 1") && err.contains(w),
        "{report} / {err}"
    );
}

/// Unusable options are refused before any file is read (the source path
/// does not exist), each message naming its option; a points file without
/// points says so.
#[test]
fn bad_options_and_empty_points_are_refused_up_front() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.vtk");
    for (opt, val) in [
        ("--kernel-width", "0"),
        ("--kernel-width", "1e-300"),
        ("--attachment-width", "1e308"),
        ("--attachment-width", "nan"),
        ("--noise", "-1"),
        ("--max-dist", "0"),
        ("--max-dist", "-1"),
        ("--max-dist", "NaN"),
        ("--timepoints", "1"),
    ] {
        let st = organflow()
            .arg("track")
            .arg(&missing)
            .args(["--target-points", "none.csv", "--out", "o.vtk", opt, val])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&st.stderr);
        assert_eq!(st.status.code(), Some(1), "{opt} {val}: {err}");
        assert!(
            err.contains(opt) && !err.contains("missing.vtk") && !err.contains("panicked"),
            "{opt} {val}: {err}"
        );
        // Values are printed as given, never with hundreds of digits nor
        // as `0.0` or `-1.0` for `0` and `-1` (NaN in one spelling).
        assert!(!err.contains("0000000000"), "{opt} {val}: {err}");
        let shown = if val.eq_ignore_ascii_case("nan") {
            "NaN"
        } else {
            val
        };
        assert!(
            err.contains(&format!("{opt} {shown}: must be ")),
            "{opt} {val}: {err}"
        );
        if opt.ends_with("-width") && val.starts_with('1') {
            assert!(
                err.contains(&format!("{opt} {val}: must be in [0.1, 1000] (")),
                "{err}"
            );
        }
    }
    let src = cube_sphere(4, 15.0, Vec3::zeros());
    let path = dir.path().join("empty.csv");
    std::fs::write(&path, "x,y,z\n").unwrap();
    let (st, _, moved) = track_points(dir.path(), &src, &path, &[]);
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        !st.status.success() && err.contains("empty.csv: no points"),
        "{err}"
    );
    assert!(moved.is_none());
}

/// Point areas given as relative weights (summing to 1) are in the wrong
/// units: refused, naming the column and the area the spacing gives (they
/// once read as an organ 1000x too small).
#[test]
fn relative_point_weights_are_refused_naming_the_units() {
    let dir = tempfile::tempdir().unwrap();
    let pts: Vec<Vec3> = cube_sphere(12, 16.0, Vec3::zeros()).positions;
    let path = dir.path().join("pts.csv");
    let w = 1.0 / pts.len() as f64;
    write_points(
        &path,
        "x,y,z,area_mm2",
        pts.iter().map(|p| format!("{},{},{},{w}", p.x, p.y, p.z)),
    );
    let (st, report, moved) =
        track_points(dir.path(), &cube_sphere(5, 15.0, Vec3::zeros()), &path, &[]);
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && !err.contains("panicked"), "{err}");
    assert!(
        err.contains("the area_mm2 column sums to 1.000e0 mm^2")
            && err.contains("not relative weights"),
        "{err}"
    );
    assert!(moved.is_none() && report.is_none());
    // Negative areas are not a question of units: they keep their own message.
    write_points(
        &path,
        "x,y,z,area_mm2",
        pts.iter().map(|p| format!("{},{},{},-1", p.x, p.y, p.z)),
    );
    let (st, _, _) = track_points(dir.path(), &cube_sphere(5, 15.0, Vec3::zeros()), &path, &[]);
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        !st.status.success() && err.contains("point areas must be finite and >= 0"),
        "{err}"
    );
}
