//! `organflow compare` on run directories: synthetic OUTDIRs (summary.json,
//! reference.vtk, motion_pattern.vtk written with mesh::io) with known
//! depths and maps, through the library and the binary; bad inputs.
//!
//! The pathology test uses synthetic run directories with known depths: the
//! streaming pipeline that writes real ones was not on main when this was
//! written (the end-to-end version belongs with the pipeline's own tests).

use organflow::compare::{compare_runs, CompareConfig, CompareError};
use organflow::mesh::io::write_vtk;
use organflow::mesh::{cube_sphere, QuadMesh, QuadTopology};
use organflow::Vec3;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

/// A bladder-like ellipsoid (semi-axes 40 x 30 x 25 mm) on an n x n cube-sphere grid.
fn ellipsoid(n: usize) -> (QuadMesh, Vec<Vec3>) {
    let s = cube_sphere(n, 1.0, Vec3::zeros());
    let unit = s.positions.clone();
    let pos = unit
        .iter()
        .map(|u| u.component_mul(&Vec3::new(40.0, 30.0, 25.0)))
        .collect();
    (s.with_positions(pos).unwrap(), unit)
}

/// Writes a run directory: `depth` per descriptor and motion patterns
/// peaked around `focus` (a direction in the body frame); `stream_names` picks the array names the streaming
/// pipeline writes (geodesic_feature, mean_curvature) instead of the short ones.
fn write_run(
    dir: &Path,
    mesh: &QuadMesh,
    unit: &[Vec3],
    depth: f64,
    focus: Vec3,
    stream_names: bool,
) {
    std::fs::create_dir_all(dir).unwrap();
    let summary = serde_json::json!({
        "frames": 40,
        "depth": {"geodesic": depth, "curvature": 0.5 * depth, "elongation": 0.3 * depth, "distortion": null},
    });
    std::fs::write(dir.join("summary.json"), summary.to_string()).unwrap();
    write_vtk(&dir.join("reference.vtk"), mesh, &[], true).unwrap();
    let f = focus.normalize();
    let g: Vec<f64> = unit
        .iter()
        .map(|u| (-(u - f).norm_squared() / 0.4).exp())
        .collect();
    let c: Vec<f64> = g.iter().map(|v| v.sqrt()).collect();
    let e: Vec<f64> = unit.iter().zip(&g).map(|(u, v)| v * (1.0 + u.x)).collect();
    write_vtk(
        &dir.join("motion_pattern.vtk"),
        mesh,
        &if stream_names {
            [
                ("geodesic_feature", &g[..]),
                ("mean_curvature", &c[..]),
                ("elongation", &e[..]),
            ]
        } else {
            [
                ("geodesic", &g[..]),
                ("curvature", &c[..]),
                ("elongation", &e[..]),
            ]
        },
        false,
    )
    .unwrap();
}

/// Three normal subjects (top lateral walls move, depths 0.30-0.36) and one
/// with a sagging floor (bottom moves, depth 0.62), on different grids.
fn cohort(root: &Path) -> Vec<PathBuf> {
    let specs = [
        ("normal1", 12, 0.30, Vec3::new(0.6, 0.2, 1.0)),
        ("normal2", 13, 0.36, Vec3::new(-0.5, 0.3, 1.0)),
        ("normal3", 11, 0.33, Vec3::new(0.1, -0.6, 1.0)),
        ("sag", 12, 0.62, Vec3::new(0.0, 0.1, -1.0)),
    ];
    specs
        .iter()
        .map(|&(name, n, depth, focus)| {
            let (mesh, unit) = ellipsoid(n);
            let dir = root.join(name);
            write_run(&dir, &mesh, &unit, depth, focus, name == "normal2");
            dir
        })
        .collect()
}

#[test]
fn sagging_subject_has_the_largest_mean_distance() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let c = compare_runs(&dirs, None, &CompareConfig::default()).unwrap();
    assert_eq!(c.labels, ["normal1", "normal2", "normal3", "sag"]);
    let means = organflow::compare::matrices::mean_distances(&c.depth["geodesic"]);
    // Depths 0.30, 0.36, 0.33, 0.62: max difference 0.32, sag's mean
    // (0.32 + 0.26 + 0.29) / 3 / 0.32 = 0.906 against <= 0.281 for the others.
    assert!((means[3] - 0.87 / 0.96).abs() < 1e-9, "{means:?}");
    assert!(means[..3].iter().all(|&m| m < means[3]));
    // Its motion happens elsewhere on the sphere: also the farthest there.
    let sphere = organflow::compare::matrices::mean_distances(&c.sphere["geodesic"]);
    assert!(sphere[..3].iter().all(|&m| m < sphere[3]), "{sphere:?}");
    // normal2's arrays carry the pipeline's names (geodesic_feature, mean_curvature).
    assert!(c.sphere.contains_key("curvature") && c.sphere.contains_key("elongation"));
    // Distortion: no depth (null) and no map in these runs: skipped, with the reason.
    assert!(
        c.skipped.contains_key("depth_distortion") && c.skipped.contains_key("sphere_distortion")
    );
}

#[test]
fn binary_writes_csv_svg_json_with_labels() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let out = root.path().join("cmp");
    let res = Command::new(env!("CARGO_BIN_EXE_organflow"))
        .arg("compare")
        .args(&dirs)
        .args([
            "--labels",
            "A,B,C,S",
            "--descriptor",
            "geodesic",
            "--k",
            "3",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    assert!(stdout.contains("depth geodesic: mean distance"), "{stdout}");
    for f in [
        "depth_geodesic.csv",
        "depth_geodesic.svg",
        "sphere_geodesic.csv",
        "sphere_geodesic.svg",
        "compare.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert!(
        !out.join("depth_curvature.csv").exists(),
        "only the requested descriptor"
    );
    let csv = std::fs::read_to_string(out.join("sphere_geodesic.csv")).unwrap();
    assert!(csv.starts_with(",A,B,C,S\nA,0,"), "{csv}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("compare.json")).unwrap()).unwrap();
    assert_eq!(json["k"], 3);
    // More neighbours than a run has vertices (or none): refused, naming the run.
    for (k, want) in [
        ("100000", "neighbours exceed the"),
        ("0", "at least 1 neighbour"),
    ] {
        let res = Command::new(env!("CARGO_BIN_EXE_organflow"))
            .arg("compare")
            .args(&dirs)
            .args(["--k", k, "--out"])
            .arg(root.path().join("cmp_k"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&res.stderr);
        assert!(
            !res.status.success() && err.contains(want),
            "--k {k}: {err}"
        );
    }
    assert_eq!(json["subjects"][3]["label"], "S");
    assert!(json["subjects"][3]["sphere"]["used"][0].as_u64().unwrap() >= 1);
}

#[test]
fn same_run_twice_is_zero() {
    let root = tempfile::tempdir().unwrap();
    let (mesh, unit) = ellipsoid(10);
    let dir = root.path().join("one");
    write_run(&dir, &mesh, &unit, 0.4, Vec3::new(0.3, 0.3, 1.0), false);
    let c = compare_runs(
        &[dir.clone(), dir],
        Some(&["x".into(), "y".into()]),
        &CompareConfig::default(),
    )
    .unwrap();
    for m in c.depth.values().chain(c.sphere.values()) {
        assert!(m.iter().flatten().all(|v| v.abs() < 1e-12), "{m:?}");
    }
}

/// Runs the binary expecting failure; returns stderr.
fn fails(args: &[&std::ffi::OsStr]) -> String {
    let res = Command::new(env!("CARGO_BIN_EXE_organflow"))
        .arg("compare")
        .args(args)
        .output()
        .unwrap();
    assert_eq!(res.status.code(), Some(1), "expected a clean error exit");
    String::from_utf8_lossy(&res.stderr).into_owned()
}

#[test]
fn missing_file_is_named() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    std::fs::remove_file(dirs[2].join("motion_pattern.vtk")).unwrap();
    let err = compare_runs(&dirs, None, &CompareConfig::default()).unwrap_err();
    assert!(matches!(err, CompareError::MissingFile { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("normal3") && msg.contains("is missing motion_pattern.vtk"),
        "{msg}"
    );
    let out = root.path().join("o");
    let stderr = fails(&[
        dirs[0].as_os_str(),
        dirs[2].as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(stderr.contains("is missing motion_pattern.vtk"), "{stderr}");
    // An empty directory: the first missing file is named.
    let empty = root.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let msg = compare_runs(&[dirs[0].clone(), empty], None, &CompareConfig::default())
        .unwrap_err()
        .to_string();
    assert!(msg.ends_with("empty is missing summary.json"), "{msg}");
    // A directory where a file should be is not "missing".
    std::fs::remove_file(dirs[1].join("reference.vtk")).unwrap();
    std::fs::create_dir(dirs[1].join("reference.vtk")).unwrap();
    let msg = compare_runs(&dirs[..2], None, &CompareConfig::default())
        .unwrap_err()
        .to_string();
    assert!(msg.ends_with("reference.vtk: is not a file"), "{msg}");
}

#[cfg(unix)]
#[test]
fn an_output_that_is_a_dangling_link_is_named_as_such() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let out = root.path().join("dangling");
    std::os::unix::fs::symlink(root.path().join("nowhere"), &out).unwrap();
    let stderr = fails(&[
        dirs[0].as_os_str(),
        dirs[1].as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(
        stderr.contains("dangling: the output directory is a symbolic link to a missing target"),
        "{stderr}"
    );
}

#[test]
fn fewer_than_two_runs_is_refused() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let out = root.path().join("o");
    let stderr = fails(&[dirs[0].as_os_str(), "--out".as_ref(), out.as_os_str()]);
    assert!(
        stderr.contains("need at least two runs to compare, got 1"),
        "{stderr}"
    );
    assert!(!out.exists(), "nothing written on error");
    // An --out that cannot be made fails before the comparison.
    let stderr = fails(&[
        dirs[0].as_os_str(),
        dirs[1].as_os_str(),
        "--out".as_ref(),
        "/proc/organflow-x".as_ref(),
    ]);
    assert!(stderr.contains("--out /proc/organflow-x"), "{stderr}");
}

#[test]
fn label_count_mismatch_is_refused() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let err = compare_runs(
        &dirs,
        Some(&["a".into(), "b".into()]),
        &CompareConfig::default(),
    )
    .unwrap_err();
    assert_eq!(
        err.to_string(),
        "2 labels given for 4 runs (need one label per run)"
    );
    let out = root.path().join("o");
    let stderr = fails(&[
        dirs[0].as_os_str(),
        dirs[1].as_os_str(),
        "--labels".as_ref(),
        "a,b,c".as_ref(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(stderr.contains("3 labels given for 2 runs"), "{stderr}");
}

#[test]
fn genus_one_reference_is_refused_with_the_reason() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    // Replace normal2's reference and maps by a quad torus (Euler characteristic 0).
    let (nu, nv) = (16usize, 8usize);
    let mut pos = Vec::new();
    let mut quads = Vec::new();
    for i in 0..nu {
        for j in 0..nv {
            let (u, v) = (
                i as f64 / nu as f64 * std::f64::consts::TAU,
                j as f64 / nv as f64 * std::f64::consts::TAU,
            );
            pos.push(Vec3::new(
                (30.0 + 10.0 * v.cos()) * u.cos(),
                (30.0 + 10.0 * v.cos()) * u.sin(),
                10.0 * v.sin(),
            ));
            let id = |a: usize, b: usize| ((a % nu) * nv + b % nv) as u32;
            quads.push([id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    let torus = QuadMesh::new(Arc::new(QuadTopology::new(nu * nv, quads).unwrap()), pos).unwrap();
    let g: Vec<f64> = (0..nu * nv).map(|i| i as f64).collect();
    write_vtk(&dirs[1].join("reference.vtk"), &torus, &[], false).unwrap();
    write_vtk(
        &dirs[1].join("motion_pattern.vtk"),
        &torus,
        &[("geodesic", &g)],
        false,
    )
    .unwrap();
    let err = compare_runs(&dirs, None, &CompareConfig::default()).unwrap_err();
    assert!(matches!(err, CompareError::NotGenusZero { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("normal2") && msg.contains("Euler characteristic 0, genus 1"),
        "{msg}"
    );
    assert!(msg.contains("not a closed genus-0 surface"), "{msg}");
}

#[test]
fn labels_must_name_distinct_rows() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let cfg = CompareConfig::default();
    let two = [dirs[0].clone(), dirs[1].clone()];
    let msg = compare_runs(&two, Some(&["a".into(), "a".into()]), &cfg)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("have the same label \"a\": labels must differ"),
        "{msg}"
    );
    let msg = compare_runs(&two, Some(&["a".into(), " ".into()]), &cfg)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("label 2") && msg.contains("is empty"), "{msg}");
    // Spaces around a label are not part of it: "a" and "a " name one row.
    let msg = compare_runs(&two, Some(&["a".into(), "a ".into()]), &cfg)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("have the same label \"a\""), "{msg}");
    // `--labels ''`: one empty label, said as such (not a count mismatch).
    let msg = compare_runs(&two, Some(&["".into()]), &cfg)
        .unwrap_err()
        .to_string();
    assert_eq!(msg, "--labels is empty");
    // One directory twice, unlabelled, however spelt: no way to tell the
    // rows apart.
    let spellings = [
        dirs[0].clone(),
        dirs[0].join(""),
        dirs[0].join("..").join("normal1"),
    ];
    for other in &spellings {
        let msg = compare_runs(&[dirs[0].clone(), other.clone()], None, &cfg)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("are one directory: pass --labels"),
            "{other:?}: {msg}"
        );
    }
    // Equal directory names elsewhere: the paths as given tell them apart.
    let other = root.path().join("elsewhere").join("normal1");
    let (mesh, unit) = ellipsoid(10);
    write_run(&other, &mesh, &unit, 0.4, Vec3::new(0.3, 0.3, 1.0), false);
    let c = compare_runs(&[dirs[0].clone(), other.clone()], None, &cfg).unwrap();
    assert_eq!(
        c.labels,
        [dirs[0].display().to_string(), other.display().to_string()]
    );
    // "." is named after the directory it is.
    let here = Command::new(env!("CARGO_BIN_EXE_organflow"))
        .current_dir(&dirs[1])
        .args([
            "compare",
            ".",
            "../normal3",
            "--descriptor",
            "geodesic",
            "--out",
        ])
        .arg(root.path().join("dot"))
        .output()
        .unwrap();
    assert!(
        here.status.success(),
        "{}",
        String::from_utf8_lossy(&here.stderr)
    );
    let csv = std::fs::read_to_string(root.path().join("dot/depth_geodesic.csv")).unwrap();
    assert!(csv.starts_with(",normal2,normal3\n"), "{csv}");
}

#[test]
fn a_path_that_is_not_a_run_directory_is_named_as_such() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let cfg = CompareConfig::default();
    let nope = root.path().join("nope");
    let msg = compare_runs(&[dirs[0].clone(), nope], None, &cfg)
        .unwrap_err()
        .to_string();
    assert!(msg.ends_with("nope does not exist"), "{msg}");
    let file = dirs[0].join("summary.json");
    let msg = compare_runs(&[dirs[1].clone(), file], None, &cfg)
        .unwrap_err()
        .to_string();
    assert!(msg.ends_with("summary.json is not a directory"), "{msg}");
}

#[test]
fn a_depth_outside_0_2_is_skipped_with_the_reason() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let summary =
        serde_json::json!({"depth": {"geodesic": 1.7e308, "curvature": -0.1, "elongation": 0.2}});
    std::fs::write(dirs[1].join("summary.json"), summary.to_string()).unwrap();
    let c = compare_runs(&dirs, None, &CompareConfig::default()).unwrap();
    for d in ["geodesic", "curvature"] {
        assert!(!c.depth.contains_key(d), "{d}");
        let why = &c.skipped[&format!("depth_{d}")];
        assert!(
            why.contains("a number in [0, 2]") && why.contains("normal2"),
            "{why}"
        );
    }
    assert!(c.depth["elongation"]
        .iter()
        .flatten()
        .all(|v| v.is_finite()));
}

#[test]
fn motion_patterns_must_sit_on_the_reference_mesh_under_one_name() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let cfg = CompareConfig::default();
    let (mesh, unit) = ellipsoid(12);
    let g: Vec<f64> = unit.iter().map(|u| u.z).collect();
    let pattern = dirs[0].join("motion_pattern.vtk");
    // Twice the size: the same connectivity, other vertices.
    let doubled = mesh
        .with_positions(mesh.positions.iter().map(|p| 2.0 * p).collect())
        .unwrap();
    write_vtk(&pattern, &doubled, &[("geodesic", &g)], false).unwrap();
    let msg = compare_runs(&dirs, None, &cfg).unwrap_err().to_string();
    assert!(
        msg.contains("motion_pattern.vtk") && msg.contains("not the reference mesh"),
        "{msg}"
    );
    // Both accepted names of one map: which one is meant is unknown.
    write_vtk(
        &pattern,
        &mesh,
        &[("geodesic", &g), ("geodesic_feature", &g)],
        false,
    )
    .unwrap();
    let msg = compare_runs(&dirs, None, &cfg).unwrap_err().to_string();
    assert!(
        msg.contains("arrays geodesic and geodesic_feature both name the geodesic map"),
        "{msg}"
    );
}

#[test]
fn a_later_comparison_leaves_no_stale_matrix() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let out = root.path().join("cmp");
    let run = |descriptor: &str| {
        let res = Command::new(env!("CARGO_BIN_EXE_organflow"))
            .arg("compare")
            .args(&dirs)
            .args(["--descriptor", descriptor, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            res.status.success(),
            "{}",
            String::from_utf8_lossy(&res.stderr)
        );
    };
    run("all");
    assert!(out.join("depth_curvature.csv").is_file());
    run("geodesic");
    assert!(out.join("depth_geodesic.csv").is_file() && out.join("compare.json").is_file());
    for f in [
        "depth_curvature.csv",
        "depth_curvature.svg",
        "sphere_elongation.csv",
    ] {
        assert!(!out.join(f).exists(), "{f} left from the first comparison");
    }
}

/// An --out that is one of the run directories is refused (the comparison
/// would be mixed into that run's outputs); nothing is written.
#[test]
fn an_output_that_is_a_run_directory_is_refused() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let before = std::fs::read_dir(&dirs[1]).unwrap().count();
    let stderr = fails(&[
        dirs[0].as_os_str(),
        dirs[1].as_os_str(),
        "--out".as_ref(),
        dirs[1].as_os_str(),
    ]);
    let want = format!("--out {0} is the input {0}", dirs[1].display());
    assert!(stderr.contains(&want), "{stderr}");
    assert_eq!(std::fs::read_dir(&dirs[1]).unwrap().count(), before);
}

/// A mesh file that does not parse is named once (the reader's error names
/// it already; it read ".../reference.vtk: .../reference.vtk: cells ...").
#[test]
fn a_broken_mesh_is_named_once() {
    let root = tempfile::tempdir().unwrap();
    let dirs = cohort(root.path());
    let broken = dirs[1].join("reference.vtk");
    let text = std::fs::read(&broken).unwrap();
    std::fs::write(&broken, &text[..text.len() / 2]).unwrap();
    let msg = compare_runs(&dirs, None, &CompareConfig::default())
        .unwrap_err()
        .to_string();
    let name = broken.display().to_string();
    assert!(
        msg.starts_with(&format!("{name}: ")) && msg.matches(&name).count() == 1,
        "{msg}"
    );
}

#[test]
fn the_nodal_domain_refusal_reads_in_the_singular_too() {
    let one = CompareError::NodalDomains {
        found: 1,
        searched: 6,
    }
    .to_string();
    assert!(
        one.starts_with("only 1 of the first 6 non-trivial eigenfunctions has exactly"),
        "{one}"
    );
    let two = CompareError::NodalDomains {
        found: 2,
        searched: 6,
    }
    .to_string();
    assert!(two.contains("eigenfunctions have exactly"), "{two}");
}
