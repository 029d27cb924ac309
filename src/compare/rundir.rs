//! Reading run directories (the OUTDIRs of `replay`, `watch`, `serve`, `demo`)
//! into [`Subject`]s: `summary.json` (its `depth` object), `reference.vtk`
//! (the reference quad mesh; other polygon meshes are fan-triangulated) and
//! `motion_pattern.vtk` (the same mesh with one per-vertex array per
//! descriptor, named as in [`ARRAY_NAMES`]).

use crate::analysis::{Descriptor, PerDescriptor};
use crate::mesh::read_mesh;
use std::path::{Path, PathBuf};

use super::matrices::{compare_subjects, CompareConfig, Comparison, Subject};
use super::CompareError;

/// The run summary (deformation depths inside).
pub const SUMMARY: &str = "summary.json";
/// The reference quad mesh.
pub const REFERENCE: &str = "reference.vtk";
/// The reference mesh with the motion-pattern maps.
pub const MOTION_PATTERN: &str = "motion_pattern.vtk";

/// Accepted names of each descriptor's motion-pattern array in
/// motion_pattern.vtk, first match wins: the descriptor name, or the name the
/// streaming pipeline's writer uses.
pub const ARRAY_NAMES: [(Descriptor, &[&str]); 4] = [
    (Descriptor::Geodesic, &["geodesic", "geodesic_feature"]),
    (Descriptor::Curvature, &["curvature", "mean_curvature"]),
    (Descriptor::Elongation, &["elongation"]),
    (Descriptor::Distortion, &["distortion", "distortion_deg"]),
];

/// Reads one run directory; `label` names it in the matrices.
pub fn read_run(dir: &Path, label: &str) -> Result<Subject, CompareError> {
    for file in [SUMMARY, REFERENCE, MOTION_PATTERN] {
        if !dir.join(file).is_file() {
            return Err(CompareError::MissingFile {
                dir: dir.to_path_buf(),
                file: file.into(),
            });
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
    let depth = PerDescriptor::from_fn(|d| depth_obj.get(d.name()).and_then(|v| v.as_f64()));

    let poly = read_mesh(&dir.join(REFERENCE)).map_err(|e| file_err(REFERENCE, e.to_string()))?;
    // Quads split along their shorter diagonal, as everywhere else in organflow.
    let reference = if poly.faces.iter().all(|f| f.len() == 4) {
        poly.to_quad_mesh()
            .map_err(|e| file_err(REFERENCE, e.to_string()))?
            .triangulate()
    } else {
        poly.to_tri_mesh()
    };
    let pattern_mesh = read_mesh(&dir.join(MOTION_PATTERN))
        .map_err(|e| file_err(MOTION_PATTERN, e.to_string()))?;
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
    let patterns: PerDescriptor<Option<Vec<f64>>> = PerDescriptor::from_fn(|d| {
        let names = ARRAY_NAMES
            .iter()
            .find(|(e, _)| *e == d)
            .map_or(&[][..], |(_, n)| *n);
        names
            .iter()
            .find_map(|n| pattern_mesh.scalar(n))
            .map(|v| v.to_vec())
    });
    Ok(Subject {
        label: label.to_string(),
        source: dir.display().to_string(),
        depth,
        reference,
        patterns,
    })
}

/// Labels for `dirs`: the given ones (one per run) or each directory's name.
pub fn run_labels(dirs: &[PathBuf], given: Option<&[String]>) -> Result<Vec<String>, CompareError> {
    match given {
        Some(labels) if labels.len() != dirs.len() => Err(CompareError::LabelCount {
            labels: labels.len(),
            runs: dirs.len(),
        }),
        Some(labels) => Ok(labels.to_vec()),
        None => Ok(dirs
            .iter()
            .map(|d| {
                d.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| d.display().to_string())
            })
            .collect()),
    }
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
