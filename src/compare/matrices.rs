//! Distance matrices between subjects (METHOD.md §5).
//! - Depth: `|depth_i - depth_j| / max_ij |depth_i - depth_j|` per descriptor.
//! - Sphere: subject j's motion-pattern map resampled onto subject i's sphere
//!   vertices, `D_ij = 1 - Pearson(F_i, F_j -> S_i)`. Resampling makes this
//!   directed; the reported matrix is its symmetrisation `(D_ij + D_ji) / 2`
//!   (both parameterisations count equally; the directed one is kept in
//!   compare.json as `sphere_directed`).

use crate::analysis::{Descriptor, PerDescriptor};
use crate::mesh::TriMesh;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Instant;

use super::resample::Resampler;
use super::spherical::{pearson, spherical_map_of_triangles, SphericalMap};
use super::CompareError;

/// What the comparison needs of one subject (one run directory).
#[derive(Debug, Clone)]
pub struct Subject {
    /// Label used in the matrices.
    pub label: String,
    /// Where it came from (run directory), for messages.
    pub source: String,
    /// Deformation depth per descriptor (`None` when the run has none).
    pub depth: PerDescriptor<Option<f64>>,
    /// The reference (rest-shape) surface, triangulated (a quad mesh through
    /// `QuadMesh::triangulate`).
    pub reference: TriMesh,
    /// Motion-pattern map per descriptor, one value per reference vertex.
    pub patterns: PerDescriptor<Option<Vec<f64>>>,
}

/// Options of the comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CompareConfig {
    /// Neighbours of the inverse-distance resampling (default 4).
    pub k: usize,
    /// Descriptors to compare (default: all four).
    pub descriptors: Vec<Descriptor>,
}

impl Default for CompareConfig {
    fn default() -> Self {
        CompareConfig {
            k: 4,
            descriptors: Descriptor::ALL.to_vec(),
        }
    }
}

/// Per-subject facts reported in compare.json.
#[derive(Debug, Clone, Serialize)]
pub struct SubjectReport {
    /// Label.
    pub label: String,
    /// Run directory.
    pub source: String,
    /// Reference mesh vertices.
    pub vertices: usize,
    /// Deformation depths read from the run.
    pub depth: PerDescriptor<Option<f64>>,
    /// The spherical map: eigenfunctions used, signs, eigenvalues, nodal domains.
    pub sphere: SphericalMap,
    /// Time to compute the spherical map (ms).
    pub sphere_ms: f64,
}

/// All matrices of a comparison (rows and columns in `labels` order).
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// Subject labels.
    pub labels: Vec<String>,
    /// k of the resampling.
    pub k: usize,
    /// Depth matrix per descriptor name.
    pub depth: BTreeMap<String, Vec<Vec<f64>>>,
    /// Symmetrised spherical matrix per descriptor name.
    pub sphere: BTreeMap<String, Vec<Vec<f64>>>,
    /// Directed spherical matrix: row i = on subject i's sphere.
    pub sphere_directed: BTreeMap<String, Vec<Vec<f64>>>,
    /// Descriptors requested but not compared, with the reason.
    pub skipped: BTreeMap<String, String>,
    /// One report per subject.
    pub subjects: Vec<SubjectReport>,
}

/// Normalised absolute-difference matrix of `values` (all zero when equal).
pub fn depth_matrix(values: &[f64]) -> Vec<Vec<f64>> {
    let raw: Vec<Vec<f64>> = values
        .iter()
        .map(|a| values.iter().map(|b| (a - b).abs()).collect())
        .collect();
    let max = raw.iter().flatten().fold(0.0f64, |m, &v| m.max(v));
    raw.into_iter()
        .map(|row| {
            row.into_iter()
                .map(|v| if max > 0.0 { v / max } else { 0.0 })
                .collect()
        })
        .collect()
}

/// Directed spherical distance matrix: `D[i][j] = 1 - Pearson(F_i, F_j
/// resampled onto sphere i)` by `k`-NN inverse-distance interpolation.
pub fn sphere_matrix(
    spheres: &[&SphericalMap],
    maps: &[&[f64]],
    k: usize,
) -> Result<Vec<Vec<f64>>, CompareError> {
    let resamplers = spheres
        .iter()
        .map(|s| Resampler::new(&s.points))
        .collect::<Result<Vec<_>, _>>()?;
    let mut d = vec![vec![0.0; spheres.len()]; spheres.len()];
    for (i, si) in spheres.iter().enumerate() {
        for (j, rj) in resamplers.iter().enumerate() {
            let on_i = rj.resample(maps[j], &si.points, k)?;
            d[i][j] = 1.0 - pearson(maps[i], &on_i);
        }
    }
    Ok(d)
}

/// `(D + D^T) / 2`.
pub fn symmetrise(d: &[Vec<f64>]) -> Vec<Vec<f64>> {
    (0..d.len())
        .map(|i| (0..d.len()).map(|j| 0.5 * (d[i][j] + d[j][i])).collect())
        .collect()
}

/// Mean of each row without its diagonal entry (a subject's mean distance to the others).
pub fn mean_distances(d: &[Vec<f64>]) -> Vec<f64> {
    let n = d.len();
    (0..n)
        .map(|i| (0..n).filter(|&j| j != i).map(|j| d[i][j]).sum::<f64>() / (n - 1).max(1) as f64)
        .collect()
}

/// Compares `subjects`: depth and spherical matrices for each requested
/// descriptor that every subject has (others are listed in `skipped`).
pub fn compare_subjects(
    subjects: &[Subject],
    cfg: &CompareConfig,
) -> Result<Comparison, CompareError> {
    if subjects.len() < 2 {
        return Err(CompareError::TooFewRuns(subjects.len()));
    }
    if cfg.k == 0 {
        return Err(CompareError::Data {
            what: "--k".into(),
            reason: "the resampling needs at least 1 neighbour".into(),
        });
    }
    // More neighbours than a run has vertices is not a k-NN resampling any
    // more but a global average (the distance grew 0.139 -> 0.212 at k = 1000).
    if let Some(s) = subjects
        .iter()
        .find(|s| s.reference.positions.len() < cfg.k)
    {
        return Err(CompareError::Data {
            what: "--k".into(),
            reason: format!(
                "{} neighbours exceed the {} vertices of {}",
                cfg.k,
                s.reference.positions.len(),
                s.source
            ),
        });
    }
    let mut reports = Vec::with_capacity(subjects.len());
    for s in subjects {
        let t = Instant::now();
        let sphere = spherical_map_of_triangles(&s.reference).map_err(|e| match e {
            CompareError::NotGenusZero { reason, .. } => CompareError::NotGenusZero {
                what: format!("reference mesh of {}", s.source),
                reason,
            },
            // Name the subject whose map failed (eigensolver, nodal domains, data).
            other => CompareError::Data {
                what: format!("spherical map of {}", s.source),
                reason: other.to_string(),
            },
        })?;
        tracing::info!(
            subject = %s.label,
            used = ?sphere.used,
            inverted = sphere.inverted_triangles,
            "spherical map"
        );
        reports.push(SubjectReport {
            label: s.label.clone(),
            source: s.source.clone(),
            vertices: s.reference.positions.len(),
            depth: s.depth,
            sphere,
            sphere_ms: t.elapsed().as_secs_f64() * 1e3,
        });
    }
    let mut out = Comparison {
        labels: subjects.iter().map(|s| s.label.clone()).collect(),
        k: cfg.k,
        depth: BTreeMap::new(),
        sphere: BTreeMap::new(),
        sphere_directed: BTreeMap::new(),
        skipped: BTreeMap::new(),
        subjects: Vec::new(),
    };
    for &d in &cfg.descriptors {
        let name = d.name().to_string();
        match subjects
            .iter()
            .map(|s| *s.depth.get(d))
            .collect::<Option<Vec<f64>>>()
        {
            Some(depths) => {
                out.depth.insert(name.clone(), depth_matrix(&depths));
            }
            None => {
                let who = subjects.iter().find(|s| s.depth.get(d).is_none());
                let reason = format!(
                    "no {name} depth (a number in [0, 2]) in {}",
                    who.map_or("?", |s| &s.source)
                );
                tracing::warn!("depth matrix of {name} skipped: {reason}");
                out.skipped.insert(format!("depth_{name}"), reason);
            }
        }
        let mut maps = Vec::with_capacity(subjects.len());
        let mut unusable = None;
        for s in subjects {
            match s.patterns.get(d) {
                Some(m) if m.len() == s.reference.positions.len() => {
                    // A correlation needs finite values that vary.
                    if let Some(i) = m.iter().position(|v| !v.is_finite()) {
                        unusable = Some(format!(
                            "{name} motion pattern of {} has a non-finite value (vertex {i})",
                            s.source
                        ));
                        break;
                    }
                    let (lo, hi) = m
                        .iter()
                        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                            (a.min(v), b.max(v))
                        });
                    if !(hi > lo) {
                        unusable = Some(format!(
                            "{name} motion pattern of {} is constant: nothing to correlate",
                            s.source
                        ));
                        break;
                    }
                    maps.push(m.as_slice())
                }
                Some(m) => {
                    return Err(CompareError::Data {
                        what: s.source.clone(),
                        reason: format!(
                            "{name} motion pattern has {} values for {} reference vertices",
                            m.len(),
                            s.reference.positions.len()
                        ),
                    })
                }
                None => break,
            }
        }
        if maps.len() < subjects.len() {
            let who = &subjects[maps.len()].source;
            let reason = unusable.unwrap_or_else(|| format!("no {name} motion pattern in {who}"));
            tracing::warn!("spherical matrix of {name} skipped: {reason}");
            out.skipped.insert(format!("sphere_{name}"), reason);
            continue;
        }
        let spheres: Vec<&SphericalMap> = reports.iter().map(|r| &r.sphere).collect();
        let directed = sphere_matrix(&spheres, &maps, cfg.k)?;
        out.sphere.insert(name.clone(), symmetrise(&directed));
        out.sphere_directed.insert(name, directed);
    }
    if out.depth.is_empty() && out.sphere.is_empty() {
        let reasons: Vec<&str> = out.skipped.values().map(String::as_str).collect();
        return Err(CompareError::Data {
            what: "comparison".into(),
            reason: format!("nothing to compare: {}", reasons.join("; ")),
        });
    }
    out.subjects = reports;
    Ok(out)
}

/// Quotes a CSV field when it needs it.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// A matrix as CSV: a header row of labels (empty corner cell), then one row
/// per subject starting with its label.
pub fn matrix_csv(labels: &[String], m: &[Vec<f64>]) -> String {
    let mut s = String::new();
    for l in labels {
        s.push(',');
        s.push_str(&csv_field(l));
    }
    s.push('\n');
    for (l, row) in labels.iter().zip(m) {
        s.push_str(&csv_field(l));
        for v in row {
            s.push_str(&format!(",{v}"));
        }
        s.push('\n');
    }
    s
}

/// Removes a previous output file (absent is fine).
fn remove_stale(path: &std::path::Path) -> Result<(), CompareError> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(CompareError::Output {
            path: path.to_path_buf(),
            reason: format!("removing the previous comparison's file: {e}"),
        }),
        _ => Ok(()),
    }
}

/// Writes `depth_<d>.csv`/`.svg`, `sphere_<d>.csv`/`.svg` for every matrix and
/// `compare.json` into `out` (created if needed); returns the files written.
pub fn write_outputs(
    out: &std::path::Path,
    c: &Comparison,
) -> Result<Vec<std::path::PathBuf>, CompareError> {
    let fail = |path: &std::path::Path, e: &dyn std::fmt::Display| CompareError::Output {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    std::fs::create_dir_all(out).map_err(|e| fail(out, &e))?;
    // An earlier comparison's files would otherwise stand beside this one's
    // as if computed now (e.g. a matrix this run skips); compare.json, last,
    // marks a complete set.
    for name in Descriptor::ALL.iter().map(|d| d.name()) {
        for kind in ["depth", "sphere"] {
            for ext in ["csv", "svg"] {
                remove_stale(&out.join(format!("{kind}_{name}.{ext}")))?;
            }
        }
    }
    remove_stale(&out.join("compare.json"))?;
    let mut written = Vec::new();
    for (kind, matrices, what) in [
        ("depth", &c.depth, "|depth_i - depth_j| / max"),
        (
            "sphere",
            &c.sphere,
            "1 - Pearson on the sphere (symmetrised)",
        ),
    ] {
        for (name, m) in matrices {
            let csv = out.join(format!("{kind}_{name}.csv"));
            std::fs::write(&csv, matrix_csv(&c.labels, m)).map_err(|e| fail(&csv, &e))?;
            let svg = out.join(format!("{kind}_{name}.svg"));
            super::heatmap::write_heatmap(&svg, &format!("{name}: {what}"), &c.labels, m)?;
            written.extend([csv, svg]);
        }
    }
    let json = out.join("compare.json");
    let text = serde_json::to_string_pretty(c).map_err(|e| fail(&json, &e))?;
    std::fs::write(&json, text).map_err(|e| fail(&json, &e))?;
    written.push(json);
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_matrix_is_normalised_absolute_difference() {
        let d = depth_matrix(&[0.1, 0.3, 0.5]);
        // |0.1 - 0.5| = 0.4 is the maximum.
        assert!((d[0][1] - 0.5).abs() < 1e-12 && (d[0][2] - 1.0).abs() < 1e-12);
        assert!((d[2][1] - 0.5).abs() < 1e-12 && d[1][1] == 0.0);
        assert_eq!(depth_matrix(&[0.2, 0.2]), vec![vec![0.0; 2]; 2]);
        assert_eq!(mean_distances(&d), vec![0.75, 0.5, 0.75]);
    }
}
