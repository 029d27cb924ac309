//! Per-vertex shape descriptors ("feature maps") of the tracked quad mesh M_t
//! (METHOD.md §3): mean neighbour distance and elongation, maximal dihedral
//! angle and distortion, mean curvature (Rusinkiewicz 2004), and the sampled
//! geodesic feature with the implicit curvature of the harmonic field.

mod config;
pub mod curvature;
pub mod dihedral;
pub mod neighbour;
mod solver;

pub use config::DescribeConfig;
pub use solver::DescriptorSolver;

use crate::mesh::{QuadTopology, VertexMap};
use std::sync::Arc;

/// Errors of the descriptor stage.
#[derive(Debug, thiserror::Error)]
pub enum DescribeError {
    /// Elongation and distortion compare homologous vertices, so the reference
    /// must be the same quad mesh (same connectivity) at another time.
    #[error(
        "the reference has another connectivity ({detail}); elongation and distortion need \
         the same tracked quad mesh at two times"
    )]
    ConnectivityMismatch {
        /// The first difference found (counts, or a quad's vertices).
        detail: String,
    },
    /// A vertex position is NaN or infinite.
    #[error("vertex {0} has a non-finite position")]
    NonFinite(usize),
    /// Sampling the geodesic field at the vertices failed (e.g. a vertex
    /// outside the field's domain: the mesh does not belong to that mask).
    #[error("geodesic feature at the mesh vertices: {0}")]
    Geodesic(crate::geodesic::GeodesicError),
    /// The configuration is unusable.
    #[error("invalid describe configuration: {0}")]
    Config(String),
}

// By hand, not `#[from]` (which would also make it the error's source): the
// message already holds it, and the CLI's error chain would print it twice.
impl From<crate::geodesic::GeodesicError> for DescribeError {
    fn from(e: crate::geodesic::GeodesicError) -> Self {
        DescribeError::Geodesic(e)
    }
}

/// The descriptors of one frame, one value per vertex of its quad mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct Descriptors {
    /// Mean curvature H (mm^-1), positive where the outward surface is convex
    /// (outward decided per connected component).
    pub mean_curvature: VertexMap<f64>,
    /// Mean distance d(t) to the vertex's edge neighbours (mm).
    pub neighbour_distance: VertexMap<f64>,
    /// Largest angle (degrees) between the normals of two faces at the vertex.
    pub max_dihedral_deg: VertexMap<f64>,
    /// E = (d(t) - d(0)) / (2 d(0)) against the reference (dimensionless).
    pub elongation: Option<VertexMap<f64>>,
    /// D = |theta(t) - theta(0)| against the reference (degrees).
    pub distortion_deg: Option<VertexMap<f64>>,
    /// Geodesic feature R / (L0 + L1) sampled at the vertices (mm^-1).
    pub geodesic_feature: Option<VertexMap<f64>>,
    /// 1/2 div(grad h / |grad h|) of the harmonic field at the vertices (mm^-1).
    pub implicit_curvature: Option<VertexMap<f64>>,
    /// Quads with (near) zero area or a zero-area triangle in their split; they
    /// are left out of the dihedral angles and the curvature.
    pub degenerate_faces: usize,
    /// Connected components enclosing (next to) no volume: flat, doubly
    /// covered surfaces, whose curvature and outward side mean nothing
    /// ([`curvature::FLAT_VOLUME_RATIO`]).
    pub flat_components: usize,
}

impl Descriptors {
    /// All-zero descriptors on `topology` with no optional maps: a buffer for
    /// [`DescriptorSolver::compute_into`].
    pub fn new(topology: Arc<QuadTopology>) -> Self {
        let zeros = VertexMap::filled(topology, 0.0);
        Descriptors {
            mean_curvature: zeros.clone(),
            neighbour_distance: zeros.clone(),
            max_dihedral_deg: zeros,
            elongation: None,
            distortion_deg: None,
            geodesic_feature: None,
            implicit_curvature: None,
            degenerate_faces: 0,
            flat_components: 0,
        }
    }

    /// The connectivity the maps belong to.
    pub fn topology(&self) -> &Arc<QuadTopology> {
        self.mean_curvature.topology()
    }

    /// The maps present, by output column name, in the CSV column order:
    /// mean_curvature, neighbour_distance, max_dihedral_deg, then elongation,
    /// distortion_deg, geodesic_feature, implicit_curvature when present.
    pub fn columns(&self) -> Vec<(&'static str, &[f64])> {
        let mut cols = vec![
            ("mean_curvature", &self.mean_curvature.values[..]),
            ("neighbour_distance", &self.neighbour_distance.values[..]),
            ("max_dihedral_deg", &self.max_dihedral_deg.values[..]),
        ];
        let optional = [
            ("elongation", &self.elongation),
            ("distortion_deg", &self.distortion_deg),
            ("geodesic_feature", &self.geodesic_feature),
            ("implicit_curvature", &self.implicit_curvature),
        ];
        for (name, map) in optional {
            if let Some(m) = map {
                cols.push((name, &m.values[..]));
            }
        }
        cols
    }
}
