//! The stage calls of the pipeline, in one place: everything the runtime
//! needs from the volume, geodesic, mesh, track and describe modules.
//!
//! TODO(integration): until those modules are on main, `standin` below gives
//! small, clearly simplified versions with the API.md signatures (threshold
//! only, voxel-face surface, nearest-point "tracking", radial "geodesic
//! feature"); each is replaced by the real call when merged.

use crate::analysis::PerDescriptor;
use crate::mesh::{QuadMesh, TriMesh};
use crate::volume::Mask;
use crate::Vec3;
use std::path::Path;

use standin::Descriptors;
pub(crate) use standin::GeodesicField;
pub use standin::{DescribeConfig, GeodesicConfig, MaskConfig, RemeshConfig, TrackConfig};

use super::FramePayload;

/// A cleaned frame: its mask, dense surface (tracking target) and volume.
pub(crate) struct Prepared {
    pub mask: Mask,
    pub surface: TriMesh,
    pub volume_ml: f64,
}

/// Mask cleanup and marching cubes of one frame.
pub(crate) fn prepare(payload: FramePayload, cfg: &MaskConfig) -> Result<Prepared, String> {
    let mask = match payload {
        FramePayload::Image(img) => standin::clean_mask(&img, cfg)?,
        FramePayload::Mask(m) => {
            if m.count() == 0 {
                return Err("empty mask (no voxel set)".into());
            }
            m
        }
        FramePayload::Failed(reason) => return Err(reason),
    };
    let surface = standin::marching_cubes(&mask);
    if surface.triangles.is_empty() {
        return Err("mask has no surface".into());
    }
    let volume_ml = mask.volume_ml();
    Ok(Prepared {
        mask,
        surface,
        volume_ml,
    })
}

/// The geodesic PDE of each frame (R fixed at the first solve, warm starts).
pub(crate) struct GeodesicStage(standin::GeodesicSolver);

impl GeodesicStage {
    pub fn new(cfg: &GeodesicConfig) -> Self {
        GeodesicStage(standin::GeodesicSolver::new(cfg.clone()))
    }

    pub fn solve(&mut self, mask: &Mask) -> Result<GeodesicField, String> {
        self.0.solve(mask)
    }
}

/// A tracked frame.
pub(crate) struct Tracked {
    pub mesh: QuadMesh,
    pub mean_dist_mm: f64,
}

/// Frame 0 (the first good frame) builds the quad mesh; later frames are
/// tracked from the last good mesh. A failure (error or mean distance above
/// `max_dist_mm`) leaves the last good mesh in place and forgets the
/// warm-start momenta, so the next frame is tracked from the last good mesh.
pub(crate) struct TrackStage {
    remesh: RemeshConfig,
    tracker: standin::Tracker,
    track_cfg: TrackConfig,
    last_good: Option<QuadMesh>,
    max_dist_mm: f64,
}

impl TrackStage {
    pub fn new(remesh: &RemeshConfig, track: &TrackConfig, max_dist_mm: f64) -> Self {
        TrackStage {
            remesh: remesh.clone(),
            tracker: standin::Tracker::new(track.clone()),
            track_cfg: track.clone(),
            last_good: None,
            max_dist_mm,
        }
    }

    pub fn track(&mut self, p: &Prepared) -> Result<Tracked, String> {
        let mesh = match &self.last_good {
            None => standin::quad_remesh(&p.surface, &self.remesh)?,
            Some(prev) => {
                let target = standin::Target::from_surface(&p.surface, &self.track_cfg)?;
                match self.tracker.track(prev, &target) {
                    Ok(r) => r.mesh,
                    Err(e) => {
                        self.tracker.reset();
                        return Err(format!("tracking failed: {e}"));
                    }
                }
            }
        };
        let mean_dist_mm = mean_distance(&mesh.positions, &p.surface);
        if self.last_good.is_some() && !(mean_dist_mm <= self.max_dist_mm) {
            self.tracker.reset();
            return Err(format!(
                "tracking lost: mean vertex distance {mean_dist_mm:.2} mm to the surface \
                 exceeds {:.2} mm; resuming from the last good mesh",
                self.max_dist_mm
            ));
        }
        self.last_good = Some(mesh.clone());
        Ok(Tracked { mesh, mean_dist_mm })
    }
}

/// Mean distance of points to a surface, mm.
fn mean_distance(points: &[Vec3], surface: &TriMesh) -> f64 {
    let d: f64 = points
        .iter()
        .map(|p| standin::distance_to_surface(p, surface))
        .sum();
    d / points.len().max(1) as f64
}

/// The maps of one frame: those correlated (per descriptor) and every
/// descriptor map for the VTK point data.
pub(crate) struct Maps {
    pub corr: PerDescriptor<Vec<f64>>,
    pub point_data: Vec<(&'static str, Vec<f64>)>,
}

/// Descriptors of each tracked mesh; the first frame described is the reference.
pub(crate) struct DescribeStage {
    solver: standin::DescriptorSolver,
    reference: Option<Descriptors>,
}

impl DescribeStage {
    pub fn new(cfg: &DescribeConfig) -> Self {
        DescribeStage {
            solver: standin::DescriptorSolver::new(cfg.clone()),
            reference: None,
        }
    }

    pub fn describe(&mut self, mesh: &QuadMesh, geo: &GeodesicField) -> Result<Maps, String> {
        let d = self
            .solver
            .compute(mesh, self.reference.as_ref(), Some(geo))?;
        let mut point_data = vec![
            ("geodesic_feature", d.geodesic_feature.clone()),
            ("mean_curvature", d.mean_curvature.clone()),
            ("neighbour_distance", d.neighbour_distance.clone()),
            ("max_dihedral_deg", d.max_dihedral_deg.clone()),
        ];
        if let Some(e) = &d.elongation {
            point_data.push(("elongation", e.clone()));
        }
        if let Some(e) = &d.distortion_deg {
            point_data.push(("distortion_deg", e.clone()));
        }
        let corr = PerDescriptor {
            geodesic: d.geodesic_feature.clone(),
            curvature: d.mean_curvature.clone(),
            elongation: d.neighbour_distance.clone(),
            distortion: d.max_dihedral_deg.clone(),
        };
        if self.reference.is_none() {
            self.reference = Some(d);
        }
        Ok(Maps { corr, point_data })
    }
}

/// Writes a quad mesh with point data as legacy VTK.
pub(crate) fn write_mesh(
    path: &Path,
    mesh: &QuadMesh,
    point_data: &[(&str, &[f64])],
) -> Result<(), String> {
    standin::write_vtk(path, mesh, point_data).map_err(|e| format!("{}: {e}", path.display()))
}

/// TODO(integration): replaced by crate::{volume, geodesic, mesh, track, describe}.
mod standin {
    use crate::mesh::{cube_sphere, QuadMesh, TriMesh};
    use crate::volume::{Image, Mask, Volume};
    use crate::Vec3;
    use serde::{Deserialize, Serialize};
    use std::collections::HashMap;
    use std::io::Write;

    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct MaskConfig {
        pub label: Option<i64>,
    }
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct GeodesicConfig {
        pub radius_factor: f64,
    }
    impl Default for GeodesicConfig {
        fn default() -> Self {
            GeodesicConfig { radius_factor: 0.8 }
        }
    }
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct RemeshConfig {
        pub vertices: usize,
    }
    impl Default for RemeshConfig {
        fn default() -> Self {
            RemeshConfig { vertices: 350 }
        }
    }
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct TrackConfig {
        pub kernel_width: f64,
    }
    impl Default for TrackConfig {
        fn default() -> Self {
            TrackConfig { kernel_width: 8.0 }
        }
    }
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct DescribeConfig {}

    pub fn clean_mask(img: &Image, cfg: &MaskConfig) -> Result<Mask, String> {
        let data = img.volume.data.mapv(|v| match cfg.label {
            Some(l) => (v.round() as i64 == l) as u8,
            None => (v > 0.5) as u8,
        });
        let m = Volume {
            grid: img.volume.grid.clone(),
            data,
        };
        if m.count() == 0 {
            return Err("empty mask (no voxel set)".into());
        }
        Ok(m)
    }

    /// Voxel-face surface (stand-in for marching cubes).
    pub fn marching_cubes(mask: &Mask) -> TriMesh {
        let [ni, nj, nk] = mask.grid.dims;
        let at = |i: i64, j: i64, k: i64| {
            i >= 0
                && j >= 0
                && k >= 0
                && (i as usize) < ni
                && (j as usize) < nj
                && (k as usize) < nk
                && mask.data[[i as usize, j as usize, k as usize]] != 0
        };
        let mut index: HashMap<[i64; 3], u32> = HashMap::new();
        let mut out = TriMesh::default();
        let mut corner = |c: [i64; 3], out: &mut TriMesh| {
            *index.entry(c).or_insert_with(|| {
                let p = Vec3::new(c[0] as f64 - 0.5, c[1] as f64 - 0.5, c[2] as f64 - 0.5);
                out.positions.push(mask.grid.to_world(p));
                (out.positions.len() - 1) as u32
            })
        };
        for ((i, j, k), &v) in mask.data.indexed_iter() {
            if v == 0 {
                continue;
            }
            let (i, j, k) = (i as i64, j as i64, k as i64);
            for axis in 0..3 {
                for s in [-1i64, 1] {
                    let mut n = [i, j, k];
                    n[axis] += s;
                    if at(n[0], n[1], n[2]) {
                        continue;
                    }
                    let (u, w) = ((axis + 1) % 3, (axis + 2) % 3);
                    let mut base = [i, j, k];
                    if s > 0 {
                        base[axis] += 1;
                    }
                    let mut c = |du: i64, dw: i64| {
                        let mut p = base;
                        p[u] += du;
                        p[w] += dw;
                        corner(p, &mut out)
                    };
                    let q = [c(0, 0), c(1, 0), c(1, 1), c(0, 1)];
                    let q = if s > 0 { q } else { [q[0], q[3], q[2], q[1]] };
                    out.triangles.push([q[0], q[1], q[2]]);
                    out.triangles.push([q[0], q[2], q[3]]);
                }
            }
        }
        out
    }

    fn centroid(points: &[Vec3]) -> Vec3 {
        points.iter().sum::<Vec3>() / points.len().max(1) as f64
    }

    fn nearest(p: &Vec3, points: &[Vec3]) -> Vec3 {
        *points
            .iter()
            .min_by(|a, b| (*a - p).norm_squared().total_cmp(&(*b - p).norm_squared()))
            .unwrap_or(p)
    }

    pub fn distance_to_surface(p: &Vec3, s: &TriMesh) -> f64 {
        (nearest(p, &s.positions) - p).norm()
    }

    pub fn quad_remesh(s: &TriMesh, cfg: &RemeshConfig) -> Result<QuadMesh, String> {
        let n = (((cfg.vertices.max(8) - 2) as f64 / 6.0).sqrt().round() as usize).max(2);
        let c = centroid(&s.positions);
        let sphere = cube_sphere(n, 1.0, c);
        let pos = sphere
            .positions
            .iter()
            .map(|p| {
                let d = (p - c).normalize();
                // Farthest surface vertex along the ray (radial projection).
                let r = s
                    .positions
                    .iter()
                    .filter(|q| (*q - c).normalize().dot(&d) > 0.995)
                    .map(|q| (q - c).norm())
                    .fold(0.0, f64::max);
                c + r * d
            })
            .collect();
        sphere.with_positions(pos).map_err(|e| e.to_string())
    }

    pub struct Target(Vec<Vec3>);
    impl Target {
        pub fn from_surface(s: &TriMesh, _cfg: &TrackConfig) -> Result<Target, String> {
            Ok(Target(s.positions.clone()))
        }
    }
    pub struct TrackResult {
        pub mesh: QuadMesh,
    }
    pub struct Tracker;
    impl Tracker {
        pub fn new(_cfg: TrackConfig) -> Self {
            Tracker
        }
        pub fn reset(&mut self) {}
        pub fn track(&mut self, m: &QuadMesh, t: &Target) -> Result<TrackResult, String> {
            let pos = m.positions.iter().map(|p| nearest(p, &t.0)).collect();
            Ok(TrackResult {
                mesh: m.with_positions(pos).map_err(|e| e.to_string())?,
            })
        }
    }

    pub struct GeodesicField {
        centre: Vec3,
        radius: f64,
    }
    pub struct GeodesicSolver {
        cfg: GeodesicConfig,
        radius: Option<f64>,
    }
    impl GeodesicSolver {
        pub fn new(cfg: GeodesicConfig) -> Self {
            GeodesicSolver { cfg, radius: None }
        }
        pub fn solve(&mut self, mask: &Mask) -> Result<GeodesicField, String> {
            let pts: Vec<Vec3> = mask
                .data
                .indexed_iter()
                .filter(|(_, &v)| v != 0)
                .map(|((i, j, k), _)| mask.grid.to_world(Vec3::new(i as f64, j as f64, k as f64)))
                .collect();
            let centre = centroid(&pts);
            let l = pts.iter().map(|p| (p - centre).norm()).fold(0.0, f64::max) * 2.0;
            let radius = *self.radius.get_or_insert(self.cfg.radius_factor * l);
            Ok(GeodesicField { centre, radius })
        }
    }

    pub struct Descriptors {
        pub mean_curvature: Vec<f64>,
        pub neighbour_distance: Vec<f64>,
        pub max_dihedral_deg: Vec<f64>,
        pub elongation: Option<Vec<f64>>,
        pub distortion_deg: Option<Vec<f64>>,
        pub geodesic_feature: Vec<f64>,
    }
    pub struct DescriptorSolver;
    impl DescriptorSolver {
        pub fn new(_cfg: DescribeConfig) -> Self {
            DescriptorSolver
        }
        pub fn compute(
            &mut self,
            m: &QuadMesh,
            reference: Option<&Descriptors>,
            geo: Option<&GeodesicField>,
        ) -> Result<Descriptors, String> {
            let topo = m.topology();
            let p = &m.positions;
            let nd: Vec<f64> = (0..p.len())
                .map(|v| {
                    let nb = topo.neighbours(v);
                    nb.iter()
                        .map(|&w| (p[w as usize] - p[v]).norm())
                        .sum::<f64>()
                        / nb.len() as f64
                })
                .collect();
            let normals: Vec<Vec3> = topo
                .quads()
                .iter()
                .map(|q| {
                    let [a, b, c, d] = q.map(|i| p[i as usize]);
                    (c - a).cross(&(d - b)).normalize()
                })
                .collect();
            let dih: Vec<f64> = (0..p.len())
                .map(|v| {
                    let f = topo.faces_of(v);
                    let mut best: f64 = 0.0;
                    for a in f {
                        for b in f {
                            let c = normals[*a as usize].dot(&normals[*b as usize]);
                            best = best.max(c.clamp(-1.0, 1.0).acos().to_degrees());
                        }
                    }
                    best
                })
                .collect();
            let g = geo.ok_or("no geodesic field")?;
            let curv: Vec<f64> = p.iter().map(|x| 1.0 / (x - g.centre).norm()).collect();
            let geof: Vec<f64> = p
                .iter()
                .map(|x| g.radius / (2.0 * g.radius - (x - g.centre).norm()))
                .collect();
            let elongation = reference.map(|r| {
                nd.iter()
                    .zip(&r.neighbour_distance)
                    .map(|(d, d0)| (d - d0) / (2.0 * d0))
                    .collect()
            });
            let distortion_deg = reference.map(|r| {
                dih.iter()
                    .zip(&r.max_dihedral_deg)
                    .map(|(t, t0)| (t - t0).abs())
                    .collect()
            });
            Ok(Descriptors {
                mean_curvature: curv,
                neighbour_distance: nd,
                max_dihedral_deg: dih,
                elongation,
                distortion_deg,
                geodesic_feature: geof,
            })
        }
    }

    pub fn write_vtk(
        path: &std::path::Path,
        m: &QuadMesh,
        data: &[(&str, &[f64])],
    ) -> std::io::Result<()> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(
            f,
            "# vtk DataFile Version 3.0\norganflow\nASCII\nDATASET POLYDATA"
        )?;
        writeln!(f, "POINTS {} double", m.positions.len())?;
        for p in &m.positions {
            writeln!(f, "{} {} {}", p.x, p.y, p.z)?;
        }
        let q = m.topology().quads();
        writeln!(f, "POLYGONS {} {}", q.len(), 5 * q.len())?;
        for q in q {
            writeln!(f, "4 {} {} {} {}", q[0], q[1], q[2], q[3])?;
        }
        writeln!(f, "POINT_DATA {}", m.positions.len())?;
        for (name, v) in data {
            writeln!(f, "SCALARS {name} double 1\nLOOKUP_TABLE default")?;
            for x in *v {
                writeln!(f, "{x}")?;
            }
        }
        f.flush()
    }
}
