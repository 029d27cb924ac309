//! organflow: streaming characterisation of soft-organ surface motion from
//! dynamic MRI masks (tracked quad mesh, four per-vertex descriptors, online
//! correlation, deformation depth and respiratory frequency).
//!
//! Data flow: source -> frame (volume + time) -> surface (dense mesh, target
//! points) -> tracker (quad mesh M_t) -> descriptors (feature maps) ->
//! analysis (online correlation, depth, frequency) -> sinks.

pub mod analysis;
pub mod bounds;
pub mod cli;
pub mod compare;
pub mod describe;
pub mod geodesic;
pub mod mesh;
pub mod protocol;
pub mod simulate;
pub mod stream;
pub mod track;
pub mod volume;

/// A point or vector in world millimetres.
pub type Vec3 = nalgebra::Vector3<f64>;
