//! Reading run directories (the OUTDIRs of `replay`, `watch`, `serve`, `demo`)
//! into [`Subject`]s: `summary.json` (its `depth` object), `reference.vtk`
//! (the reference quad mesh; other polygon meshes are fan-triangulated) and
//! `motion_pattern.vtk` (the same mesh with one per-vertex array per
//! descriptor, named as in [`ARRAY_NAMES`]).

use crate::analysis::{Descriptor, PerDescriptor};
use crate::mesh::{read_mesh, MeshError};
use std::path::{Path, PathBuf};

use super::matrices::{compare_subjects, CompareConfig, Comparison, Subject};
use super::CompareError;

/// The run summary (deformation depths inside).
pub const SUMMARY: &str = "summary.json";
/// The reference quad mesh.
pub const REFERENCE: &str = "reference.vtk";
/// The reference mesh with the motion-pattern maps.
pub const MOTION_PATTERN: &str = "motion_pattern.vtk";

/// Largest distance (mm) between a motion_pattern.vtk vertex and the same
/// reference.vtk vertex (both written from one mesh; rounding of an ASCII
/// rewrite stays far below).
const POSITION_TOLERANCE_MM: f64 = 1e-3;

/// Accepted names of each descriptor's motion-pattern array in
/// motion_pattern.vtk, at most one present: the descriptor name, or the name the
/// streaming pipeline's writer uses.
pub const ARRAY_NAMES: [(Descriptor, &[&str]); 4] = [
    (Descriptor::Geodesic, &["geodesic", "geodesic_feature"]),
    (Descriptor::Curvature, &["curvature", "mean_curvature"]),
    (Descriptor::Elongation, &["elongation"]),
    (Descriptor::Distortion, &["distortion", "distortion_deg"]),
];

/// Reads one run directory; `label` names it in the matrices.
pub fn read_run(dir: &Path, label: &str) -> Result<Subject, CompareError> {
    if !dir.is_dir() {
        return Err(CompareError::NotADirectory {
            path: dir.to_path_buf(),
            reason: if dir.exists() {
                "is not a directory"
            } else {
                "does not exist"
            },
        });
    }
    for file in [SUMMARY, REFERENCE, MOTION_PATTERN] {
        let path = dir.join(file);
        match std::fs::metadata(&path) {
            Ok(m) if m.is_file() => {}
            Ok(_) => {
                return Err(CompareError::File {
                    path,
                    reason: "is not a file".into(),
                })
            }
            Err(_) => {
                return Err(CompareError::MissingFile {
                    dir: dir.to_path_buf(),
                    file: file.into(),
                })
            }
        }
    }
    let file_err = |file: &str, reason: String| CompareError::File {
        path: dir.join(file),
        reason,
    };
    let summary_text =
        std::fs::read_to_string(dir.join(SUMMARY)).map_err(|e| file_err(SUMMARY, e.to_string()))?;
    let summary: serde_json::Value =
        serde_json::from_str(&summary_text).map_err(|e| file_err(SUMMARY, e.to_string()))?;
    let depth_obj = summary
        .get("depth")
        .and_then(|d| d.as_object())
        .ok_or_else(|| file_err(SUMMARY, "no \"depth\" object".into()))?;
    // A depth is 1 - min c(t), c a correlation: anything outside [0, 2] is not one.
    let depth = PerDescriptor::from_fn(|d| {
        let v = depth_obj.get(d.name()).and_then(|v| v.as_f64())?;
        if (0.0..=2.0).contains(&v) {
            Some(v)
        } else {
            tracing::warn!(
                "{}: {} depth {} is not in [0, 2]; ignored",
                dir.join(SUMMARY).display(),
                d.name(),
                crate::bounds::show(v)
            );
            None
        }
    });

    // The mesh readers' errors name the file already: keep only their reason.
    let mesh_err = |file: &str, e: MeshError| match e {
        MeshError::File { reason, .. } => file_err(file, reason),
        other => file_err(file, other.to_string()),
    };
    let poly = read_mesh(&dir.join(REFERENCE)).map_err(|e| mesh_err(REFERENCE, e))?;
    // Quads split along their shorter diagonal, as everywhere else in organflow.
    let reference = if poly.faces.iter().all(|f| f.len() == 4) {
        poly.to_quad_mesh()
            .map_err(|e| file_err(REFERENCE, e.to_string()))?
            .triangulate()
    } else {
        poly.to_tri_mesh()
    };
    let pattern_mesh =
        read_mesh(&dir.join(MOTION_PATTERN)).map_err(|e| mesh_err(MOTION_PATTERN, e))?;
    if pattern_mesh.positions.len() != reference.positions.len() {
        return Err(file_err(
            MOTION_PATTERN,
            format!(
                "{} vertices, but {REFERENCE} has {}",
                pattern_mesh.positions.len(),
                reference.positions.len()
            ),
        ));
    }
    // The maps must sit on the reference's vertices (same mesh, same order).
    let moved = pattern_mesh
        .positions
        .iter()
        .zip(&poly.positions)
        .map(|(a, b)| (a - b).norm())
        .enumerate()
        .find(|(_, d)| !(*d <= POSITION_TOLERANCE_MM));
    if let Some((v, d)) = moved {
        return Err(file_err(
            MOTION_PATTERN,
            format!("vertex {v} is {d:.3e} mm from {REFERENCE}'s: not the reference mesh"),
        ));
    }
    let mut patterns: PerDescriptor<Option<Vec<f64>>> = PerDescriptor::from_fn(|_| None);
    for (d, names) in ARRAY_NAMES {
        let found: Vec<&str> = names
            .iter()
            .copied()
            .filter(|n| pattern_mesh.scalar(n).is_some())
            .collect();
        if found.len() > 1 {
            return Err(file_err(
                MOTION_PATTERN,
                format!(
                    "arrays {} both name the {} map",
                    found.join(" and "),
                    d.name()
                ),
            ));
        }
        *patterns.get_mut(d) = found
            .first()
            .and_then(|n| pattern_mesh.scalar(n))
            .map(|v| v.to_vec());
    }
    Ok(Subject {
        label: label.to_string(),
        source: dir.display().to_string(),
        depth,
        reference,
        patterns,
    })
}

/// Labels for `dirs`: the given ones (one per run, distinct and non-empty),
/// or each directory's name (of its canonical path, so `.` gets a name),
/// falling back to the paths as given where names collide.
pub fn run_labels(dirs: &[PathBuf], given: Option<&[String]>) -> Result<Vec<String>, CompareError> {
    let labels: Vec<String> = match given {
        // `--labels ''` is one empty label, not a count to argue about.
        Some([only]) if only.trim().is_empty() && dirs.len() > 1 => {
            return Err(CompareError::Labels("--labels is empty".into()))
        }
        Some(labels) if labels.len() != dirs.len() => {
            return Err(CompareError::LabelCount {
                labels: labels.len(),
                runs: dirs.len(),
            })
        }
        // Spaces around a label are not part of it (`a, b` is a and b; they
        // would not show in the heatmap, so `c` and `c ` would look alike).
        Some(labels) => labels.iter().map(|l| l.trim().to_string()).collect(),
        None => {
            // One directory given twice (by any path): no label can tell them apart.
            let canonical: Vec<Option<PathBuf>> =
                dirs.iter().map(|d| std::fs::canonicalize(d).ok()).collect();
            for (i, c) in canonical.iter().enumerate() {
                if let Some(j) = c
                    .as_ref()
                    .and_then(|c| canonical[..i].iter().position(|o| o.as_ref() == Some(c)))
                {
                    return Err(two_runs(
                        dirs,
                        j,
                        i,
                        "are one directory: pass --labels to name them",
                    ));
                }
            }
            let names: Vec<String> = dirs
                .iter()
                .zip(&canonical)
                .map(|(d, c)| {
                    c.as_ref()
                        .and_then(|c| c.file_name().map(|n| n.to_string_lossy().into_owned()))
                        .unwrap_or_else(|| d.display().to_string())
                })
                .collect();
            let paths = dirs.iter().map(|d| d.display().to_string());
            names
                .iter()
                .zip(paths)
                .map(|(n, p)| {
                    if names.iter().filter(|m| *m == n).count() > 1 {
                        p
                    } else {
                        n.clone()
                    }
                })
                .collect()
        }
    };
    // The matrices' rows and columns are known only by their labels.
    if let Some(i) = labels.iter().position(|l| l.is_empty()) {
        return Err(CompareError::Labels(format!(
            "label {} (of run {}) is empty",
            i + 1,
            dirs[i].display()
        )));
    }
    for (i, l) in labels.iter().enumerate() {
        if let Some(j) = labels[..i].iter().position(|m| m == l) {
            let hint = if given.is_some() {
                "labels must differ"
            } else {
                "pass --labels to name them"
            };
            return Err(two_runs(
                dirs,
                j,
                i,
                &format!("have the same label \"{l}\": {hint}"),
            ));
        }
    }
    Ok(labels)
}

/// "runs J and I (path and path) <what>", runs counted from 1.
fn two_runs(dirs: &[PathBuf], j: usize, i: usize, what: &str) -> CompareError {
    CompareError::Labels(format!(
        "runs {} and {} ({} and {}) {what}",
        j + 1,
        i + 1,
        dirs[j].display(),
        dirs[i].display()
    ))
}

/// Reads and compares run directories (at least two).
pub fn compare_runs(
    dirs: &[PathBuf],
    labels: Option<&[String]>,
    cfg: &CompareConfig,
) -> Result<Comparison, CompareError> {
    if dirs.len() < 2 {
        return Err(CompareError::TooFewRuns(dirs.len()));
    }
    let labels = run_labels(dirs, labels)?;
    let subjects = dirs
        .iter()
        .zip(&labels)
        .map(|(d, l)| read_run(d, l))
        .collect::<Result<Vec<_>, _>>()?;
    compare_subjects(&subjects, cfg)
}
