//! The descriptor solver: keeps every per-frame buffer so that a stream of
//! frames on one connectivity allocates nothing after the first.

use super::curvature::CurvatureEstimator;
use super::dihedral::{max_dihedral_deg, quad_normals};
use super::neighbour::{elongation, neighbour_distances};
use super::{DescribeConfig, DescribeError, Descriptors};
use crate::geodesic::GeodesicField;
use crate::mesh::{QuadMesh, QuadTopology, VertexMap};
use crate::Vec3;
use std::collections::HashMap;
use std::sync::Arc;

/// Computes [`Descriptors`] frame after frame.
#[derive(Debug, Clone)]
pub struct DescriptorSolver {
    cfg: DescribeConfig,
    curvature: CurvatureEstimator,
    face_normals: Vec<Option<Vec3>>,
}

impl DescriptorSolver {
    /// A solver with `cfg` (checked at the first compute).
    pub fn new(cfg: DescribeConfig) -> Self {
        DescriptorSolver {
            cfg,
            curvature: CurvatureEstimator::default(),
            face_normals: Vec::new(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &DescribeConfig {
        &self.cfg
    }

    /// Descriptors of `mesh`; with `reference` (the rest frame's descriptors,
    /// same connectivity) also elongation and distortion; with `geodesic` (the
    /// feature solve of this frame's mask) also the geodesic feature and the
    /// implicit curvature sampled at the vertices.
    pub fn compute(
        &mut self,
        mesh: &QuadMesh,
        reference: Option<&Descriptors>,
        geodesic: Option<&GeodesicField>,
    ) -> Result<Descriptors, DescribeError> {
        let mut out = Descriptors::new(mesh.topology().clone());
        self.compute_into(mesh, reference, geodesic, &mut out)?;
        Ok(out)
    }

    /// As [`compute`](Self::compute), writing into `out`; no allocation when
    /// `out` already holds maps on this connectivity (e.g. the last frame's),
    /// apart from the sample vectors the geodesic field returns.
    pub fn compute_into(
        &mut self,
        mesh: &QuadMesh,
        reference: Option<&Descriptors>,
        geodesic: Option<&GeodesicField>,
        out: &mut Descriptors,
    ) -> Result<(), DescribeError> {
        self.cfg
            .validate()
            .map_err(|e| DescribeError::Config(e.to_string()))?;
        let tol = self.cfg.degenerate_tolerance;
        let topo = mesh.topology();
        if let Some(i) = mesh
            .positions
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(DescribeError::NonFinite(i));
        }
        if let Some(r) = reference {
            if !same_topology(r.topology(), topo) {
                if let Some(detail) = topology_difference(topo, r.topology()) {
                    return Err(DescribeError::ConnectivityMismatch { detail });
                }
            }
        }

        neighbour_distances(mesh, on(&mut out.neighbour_distance, topo));
        self.face_normals.resize(topo.quads().len(), None);
        quad_normals(mesh, tol, &mut self.face_normals);
        max_dihedral_deg(
            mesh,
            &self.face_normals,
            on(&mut out.max_dihedral_deg, topo),
        );
        self.curvature
            .mean_curvature(mesh, tol, on(&mut out.mean_curvature, topo));
        out.degenerate_faces = (0..topo.quads().len())
            .filter(|&q| self.face_normals[q].is_none() || !self.curvature.triangles_valid(q))
            .count();
        out.flat_components = self.curvature.flat_components();

        match reference {
            Some(r) => {
                let e = on_optional(&mut out.elongation, topo);
                let d = &out.neighbour_distance.values;
                for ((e, &d), &d0) in e.iter_mut().zip(d).zip(&r.neighbour_distance.values) {
                    *e = elongation(d, d0);
                }
                let dist = on_optional(&mut out.distortion_deg, topo);
                let theta = &out.max_dihedral_deg.values;
                for ((x, &t), &t0) in dist.iter_mut().zip(theta).zip(&r.max_dihedral_deg.values) {
                    *x = (t - t0).abs();
                }
            }
            None => {
                out.elongation = None;
                out.distortion_deg = None;
            }
        }

        match geodesic {
            Some(field) => {
                let samples = field.sample(&mesh.positions)?;
                let f = on_optional(&mut out.geodesic_feature, topo);
                for (f, s) in f.iter_mut().zip(&samples) {
                    *f = s.feature;
                }
                let kappa = field.implicit_curvature(&mesh.positions)?;
                on_optional(&mut out.implicit_curvature, topo).copy_from_slice(&kappa);
            }
            None => {
                out.geodesic_feature = None;
                out.implicit_curvature = None;
            }
        }
        Ok(())
    }
}

/// Where the reference's connectivity `r` differs from the mesh's `m`, or
/// None when they agree; a quad listed from another corner (the same cycle)
/// is the same face.
fn topology_difference(m: &QuadTopology, r: &QuadTopology) -> Option<String> {
    let (nm, nr) = (m.n_vertices(), r.n_vertices());
    let (qm, qr) = (m.quads(), r.quads());
    if nm != nr || qm.len() != qr.len() {
        return Some(format!(
            "{nr} vertices and {} quads in the reference, {nm} and {} in the mesh",
            qr.len(),
            qm.len()
        ));
    }
    // The descriptors compared are per vertex, so the quads may be listed in
    // any order (tools re-sort faces) and from any corner, but not reversed.
    // Multisets, so a duplicated quad cannot stand in for a missing one.
    let mut in_reference: HashMap<[u32; 4], usize> = HashMap::with_capacity(qr.len());
    for quad in qr {
        *in_reference.entry(from_least_corner(quad)).or_default() += 1;
    }
    let q = (0..qm.len()).find(
        |&q| match in_reference.get_mut(&from_least_corner(&qm[q])) {
            Some(n) if *n > 0 => {
                *n -= 1;
                false
            }
            _ => true,
        },
    )?;
    Some(format!(
        "quad {q} of the mesh, {:?}, is in no order or rotation a quad of the reference",
        qm[q]
    ))
}

/// The quad's cycle started at its least vertex index (same cycle, same
/// orientation: equal for two listings of one quad).
fn from_least_corner(q: &[u32; 4]) -> [u32; 4] {
    let s = (0..4).min_by_key(|&c| q[c]).unwrap_or(0);
    [q[s], q[(s + 1) % 4], q[(s + 2) % 4], q[(s + 3) % 4]]
}

fn same_topology(a: &Arc<QuadTopology>, b: &Arc<QuadTopology>) -> bool {
    Arc::ptr_eq(a, b) || **a == **b
}

/// The values of `map`, re-created on `topo` if it belongs to another mesh.
fn on<'a>(map: &'a mut VertexMap<f64>, topo: &Arc<QuadTopology>) -> &'a mut [f64] {
    if !same_topology(map.topology(), topo) {
        *map = VertexMap::filled(topo.clone(), 0.0);
    }
    &mut map.values
}

/// As [`on`], creating the map if absent.
fn on_optional<'a>(map: &'a mut Option<VertexMap<f64>>, topo: &Arc<QuadTopology>) -> &'a mut [f64] {
    on(
        map.get_or_insert_with(|| VertexMap::filled(topo.clone(), 0.0)),
        topo,
    )
}
