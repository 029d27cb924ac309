//! Frame-to-frame vertex tracking by control-point LDDMM (METHOD.md §2).
//!
//! The quad mesh M_t is moved onto the next frame's dense surface by the
//! geodesic flow of a Gaussian-kernel velocity field carried by control
//! points (RK2 Hamiltonian shooting), its initial momenta fitted by L-BFGS
//! with the exact reverse-mode gradient of the discrete scheme, against an
//! area-weighted kernel (point-cloud) or varifold attachment whose target half
//! is blurred onto a grid once per frame.

/// Defines `fn $name(args) -> ret` that runs `$body` compiled for AVX-512 or
/// AVX2+FMA when the CPU has them (the kernel loops vectorise), else plainly.
macro_rules! dispatch {
    ($name:ident, $body:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) -> $ret { $body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) -> $ret { $body($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the enabled features (checked above).
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

/// Like `dispatch!` for a body generic over the lane type
/// ([`kernel::Lanes`]): explicit AVX-512 or AVX2+FMA registers when the CPU
/// has them, else the portable lane arrays.
macro_rules! dispatch_lanes {
    ($name:ident, $body:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        fn $name($($arg: $ty),*) -> $ret {
            use $crate::track::kernel::Portable;
            #[cfg(target_arch = "x86_64")]
            {
                use $crate::track::kernel::{Avx2, Avx512};
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) -> $ret { $body::<Avx512>($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) -> $ret { $body::<Avx2>($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the enabled features (checked above).
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body::<Portable>($($arg),*)
        }
    };
}

mod attachment;
mod config;
mod field;
mod kernel;
mod lbfgs;
mod shooting;
mod solver;

pub use attachment::{point_areas, Target};
pub use config::{check_width, Attachment, TrackConfig, MAX_WIDTH_MM, MIN_WIDTH_MM};
pub use solver::{
    area_vectors, control_grid, faces_turned_over, mean_motion_mm, TrackResult, Tracker, WarmStart,
};

use crate::bounds::{decimals, show, significant};
use crate::mesh::MeshError;
use solver::MAX_CONTROL_POINTS;
pub use solver::MAX_SOURCE_VERTICES;

/// Errors of tracking.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    /// A configuration value is unusable.
    #[error("invalid tracking configuration: {0}")]
    Config(String),
    /// A configuration value is outside its range (`TrackConfig::validate`).
    #[error("invalid tracking configuration: {0}")]
    Range(#[from] crate::bounds::BadValue),
    /// The source mesh has no vertices or no (non-degenerate) faces.
    #[error("source mesh is empty (no vertices or zero area)")]
    EmptySource,
    /// The source has more vertices than tracking can handle in reasonable
    /// time (the cost grows with their square).
    #[error(
        "the source mesh has {0} vertices: tracking is refused above {MAX_SOURCE_VERTICES} (its \
         cost grows with the square of the vertex count: 30 s at 20,186 vertices, over 5 minutes \
         at 60,002); track a mesh with fewer vertices (organflow mesh --vertices N, e.g. the \
         default 350)"
    )]
    TooManyVertices(usize),
    /// A source vertex is NaN or infinite.
    #[error("source mesh vertex {0} has a non-finite position, or one beyond 1e6 mm")]
    NonFiniteSource(usize),
    /// The target surface is empty (empty mask?).
    #[error("target surface is empty (empty mask?)")]
    EmptyTarget,
    /// The target surface is malformed.
    #[error("bad target surface: {0}")]
    BadTarget(String),
    /// Source and target areas differ by more than 3x.
    #[error(
        "target surface area {} mm^2 is {}x the source's {} mm^2: \
         a different organ size or different units (world mm expected); LDDMM tracking is for \
         neighbouring frames of one organ — remesh the target frame instead",
        significant(*target_area, 3), significant(target_area / source_area, 3),
        significant(*source_area, 3)
    )]
    ScaleMismatch {
        /// Source mesh area, mm^2.
        source_area: f64,
        /// Target surface area, mm^2.
        target_area: f64,
    },
    /// The source needs more control points than the tracker holds.
    #[error(
        "the source mesh spans {} x {} x {} mm: {} control points at {} mm spacing (at most \
         {MAX_CONTROL_POINTS}): not an organ in world millimetres, or a control spacing \
         (track.control_spacing, by default the kernel width) far too small for it",
        decimals(extent_mm[0], 0), decimals(extent_mm[1], 0), decimals(extent_mm[2], 0),
        show(*count), show(*spacing_mm)
    )]
    TooManyControlPoints {
        /// Control points the grid would have (before pruning when that is
        /// already too many; a float: an absurd spacing gives more than usize holds).
        count: f64,
        /// Control-point spacing, mm.
        spacing_mm: f64,
        /// Extent of the source's bounding box, mm.
        extent_mm: [f64; 3],
    },
    /// The surfaces do not overlap at the attachment kernel width.
    #[error(
        "source and target are too far apart to track (centroids {offset_mm:.1} mm apart, \
         measure overlap {overlap:.3} at the attachment width): check the frames' geometry"
    )]
    TooFar {
        /// Distance between the centroids, mm.
        offset_mm: f64,
        /// Normalised overlap <S, T> / (|S| |T|).
        overlap: f64,
    },
    /// The optimisation ended far from the target.
    #[error(
        "tracking did not converge: overlap with the target only {overlap:.3} after {iterations} iterations"
    )]
    NotConverged {
        /// Normalised overlap at the end.
        overlap: f64,
        /// Iterations run.
        iterations: usize,
    },
    /// The cost became NaN or infinite.
    #[error("tracking cost became non-finite at iteration {iteration}; no mesh written")]
    NonFinite {
        /// Iteration reached.
        iteration: usize,
    },
    /// Building the output mesh failed.
    #[error(transparent)]
    Mesh(#[from] MeshError),
}
