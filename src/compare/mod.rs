//! Comparing subjects (METHOD.md §5): global distance matrices of deformation
//! depths and local ones of motion-pattern maps brought onto a common sphere by
//! Laplace-Beltrami eigenfunctions (Lefevre & Auzias 2015, Bohi et al. 2019).
//!
//! Pipeline per subject: [`laplacian::LaplaceBeltrami`] (cotangent stiffness,
//! lumped mass) -> [`eigen::smallest_eigenpairs`] (shift-invert block Krylov on
//! a sparse Cholesky factor) -> [`spherical::spherical_map`] (nodal domains,
//! selection, signs, normalisation). Between subjects:
//! [`resample::Resampler`] (k-NN inverse-distance on the sphere, kiddo k-d tree)
//! and [`matrices`] (depth and sphere matrices, CSV/JSON/SVG outputs);
//! [`rundir`] reads run directories.

pub mod eigen;
pub mod heatmap;
pub mod laplacian;
pub mod matrices;
pub mod resample;
pub mod rundir;
pub mod spherical;

pub use matrices::{compare_subjects, CompareConfig, Comparison, Subject, SubjectReport};
pub use rundir::{compare_runs, read_run};
pub use spherical::{spherical_map, SphericalMap};

use std::path::PathBuf;

/// Errors of the comparison of subjects.
#[derive(Debug, thiserror::Error)]
pub enum CompareError {
    /// A run directory lacks a file the comparison needs.
    #[error("run directory {dir} is missing {file}")]
    MissingFile {
        /// The run directory.
        dir: PathBuf,
        /// The missing file name.
        file: String,
    },
    /// A run directory path that does not exist or is not a directory.
    #[error("run directory {path} {reason}")]
    NotADirectory {
        /// The path given.
        path: PathBuf,
        /// "does not exist" or "is not a directory".
        reason: &'static str,
    },
    /// Labels that cannot name the matrices' rows (empty or repeated).
    #[error("{0}")]
    Labels(String),
    /// A file of a run directory could not be read or parsed.
    #[error("{path}: {reason}")]
    File {
        /// The file concerned.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// Fewer than two runs to compare.
    #[error("need at least two runs to compare, got {0}")]
    TooFewRuns(usize),
    /// `--labels` does not give one label per run.
    #[error("{labels} labels given for {runs} runs (need one label per run)")]
    LabelCount {
        /// Number of labels.
        labels: usize,
        /// Number of runs.
        runs: usize,
    },
    /// The surface is not a closed connected genus-0 surface, so it has no
    /// spherical map.
    #[error("{what}: not a closed genus-0 surface ({reason}); the spherical map needs a sphere-like mesh")]
    NotGenusZero {
        /// Which mesh (run directory or "mesh").
        what: String,
        /// Why (Euler characteristic, genus, boundary edges, components).
        reason: String,
    },
    /// A per-vertex array is missing or has the wrong length.
    #[error("{what}: {reason}")]
    Data {
        /// Where.
        what: String,
        /// What is wrong.
        reason: String,
    },
    /// The sparse eigensolver failed (factorisation or convergence).
    #[error("Laplace-Beltrami eigensolver: {0}")]
    Eigen(String),
    /// Fewer than three of the computed eigenfunctions have two nodal domains.
    #[error("only {found} of the first {searched} non-trivial eigenfunctions {} exactly two nodal domains (need 3)", if *found == 1 { "has" } else { "have" })]
    NodalDomains {
        /// Eigenfunctions with two nodal domains.
        found: usize,
        /// Eigenfunctions examined.
        searched: usize,
    },
    /// Writing an output failed.
    #[error("writing {path}: {reason}")]
    Output {
        /// The output file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
}
