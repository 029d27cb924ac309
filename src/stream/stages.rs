//! The stage calls of the pipeline, in one place: everything the runtime
//! needs from the volume, geodesic, mesh, track and describe modules.

use crate::analysis::PerDescriptor;
use crate::describe::{DescriptorSolver, Descriptors};
use crate::geodesic::GeodesicSolver;
use crate::mesh::{marching_cubes, QuadMesh, SurfaceDistance, TriMesh};
use crate::volume::{
    boundary_displacement_mm, clean_binary_mask, clean_mask_named, drift_voxels, resample_nearest,
    shifted, voxel_centroid, Mask,
};
use crossbeam_channel::Receiver;
use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;

pub use crate::describe::DescribeConfig;
pub use crate::geodesic::{GeodesicConfig, GeodesicField};
pub use crate::mesh::RemeshConfig;
pub use crate::track::TrackConfig;
use crate::track::{Target, Tracker, WarmStart};
pub use crate::volume::MaskConfig;

use super::FramePayload;

/// A cleaned frame: its mask, dense surface with its distance structure, the
/// tracking target built from it, and the volume.
pub(crate) struct Prepared {
    pub mask: Arc<Mask>,
    pub surface: TriMesh,
    pub distance: SurfaceDistance,
    pub target: Target,
    pub volume_ml: f64,
}

/// Mask cleanup of one frame (the geodesic stage needs nothing more).
/// Errors name the frame's `source` (its file) when it has one.
pub(crate) fn clean(
    payload: FramePayload,
    source: Option<&str>,
    cfg: &MaskConfig,
) -> Result<Mask, String> {
    Ok(match payload {
        FramePayload::Image(img) => {
            clean_mask_named(&img, cfg, source.unwrap_or("mask")).map_err(|e| e.to_string())?
        }
        FramePayload::Mask(m) => {
            if m.count() == 0 {
                return Err("empty mask (no voxel set)".into());
            }
            // In-memory masks (simulator, demo, bench, MRD) get the same cleanup
            // as files: boundary noise leaves detached voxels that would make
            // the reference frame's surface several components.
            clean_binary_mask(m, cfg).map_err(|e| e.to_string())?
        }
        FramePayload::Failed(reason) => return Err(reason),
    })
}

/// Marching cubes, its distance structure and the tracking target of a
/// cleaned frame (on the prepare thread, so the tracker thread only optimises).
pub(crate) fn surface(mask: Arc<Mask>, track: &TrackConfig) -> Result<Prepared, String> {
    let surface = marching_cubes(&mask);
    if surface.triangles.is_empty() {
        return Err("mask has no surface".into());
    }
    let distance = SurfaceDistance::new(&surface);
    let target =
        Target::from_surface(&surface, track).map_err(|e| format!("tracking target: {e}"))?;
    let volume_ml = mask.volume_ml();
    Ok(Prepared {
        mask,
        surface,
        distance,
        target,
        volume_ml,
    })
}

/// The geodesic PDE of each frame (R fixed at the first solve, warm starts).
/// The join stage sends each field back once it has sampled it, and the
/// solver writes the next frame's output into its arrays.
pub(crate) struct GeodesicStage {
    solver: GeodesicSolver,
    /// Fields coming back from the join stage.
    returned: Receiver<GeodesicField>,
    /// Fields handed out and not back yet.
    out: usize,
    /// The solver holds a returned field's arrays for its next output.
    spare: bool,
    /// Verdicts (record ok?) on the frames whose solve fixed R.
    verdicts: Receiver<bool>,
    /// The last solve fixed R and its frame's verdict has not come yet.
    unconfirmed: bool,
}

/// Longest wait for the previous frame's field to come back when the solver
/// has no arrays to reuse: it is then usually a moment away (the join samples
/// it in ~1 ms once the tracker is done), and waiting beats faulting in
/// 35 MB of fresh arrays (20-30 ms on the second frame of a stream).
const RETURN_WAIT: std::time::Duration = std::time::Duration::from_millis(15);

impl GeodesicStage {
    pub fn new(
        cfg: &GeodesicConfig,
        returned: Receiver<GeodesicField>,
        verdicts: Receiver<bool>,
    ) -> Self {
        GeodesicStage {
            solver: GeodesicSolver::new(cfg.clone()),
            returned,
            out: 0,
            spare: false,
            verdicts,
            unconfirmed: false,
        }
    }

    /// Solves one frame; the flag says whether this solve fixed R (the join
    /// stage then sends its frame's verdict: R of a frame that failed later,
    /// in the tracker say, must not stay the sequence's).
    pub fn solve(&mut self, mask: &Mask) -> Result<(GeodesicField, bool), String> {
        // No verdict (Err): the join stage is gone, the stream is ending.
        if std::mem::take(&mut self.unconfirmed) && self.verdicts.recv() == Ok(false) {
            self.solver.forget_radius();
            self.solver.reset_warm_start();
        }
        while let Ok(f) = self.returned.try_recv() {
            self.take_back(f);
        }
        if !self.spare && self.out > 0 {
            if let Ok(f) = self.returned.recv_timeout(RETURN_WAIT) {
                self.take_back(f);
            }
        }
        let fixes_radius = self.solver.radius().is_none();
        let field = self.solver.solve(mask).map_err(|e| e.to_string())?;
        // A failed solve leaves the solver its spare arrays; this one used them.
        self.spare = false;
        self.out += 1;
        self.unconfirmed = fixes_radius;
        Ok((field, fixes_radius))
    }

    fn take_back(&mut self, field: GeodesicField) {
        self.out = self.out.saturating_sub(1);
        self.solver.recycle(field);
        self.spare = true;
    }
}

/// A tracked frame.
pub(crate) struct Tracked {
    pub mesh: QuadMesh,
    pub mean_dist_mm: f64,
    /// Tracked from the reference mesh (a revisited rest shape), not chained.
    pub reanchored: bool,
    /// Faces turned over against the reference mesh M_0 (0 for the
    /// reference frame itself).
    pub flipped_faces: usize,
}

/// The reference frame's mesh and cleaned mask, for re-anchoring.
struct Reference {
    mesh: QuadMesh,
    /// Area vectors of the mesh's faces (for counting faces turned over).
    faces: Vec<crate::Vec3>,
    mask: Arc<Mask>,
    area_mm2: f64,
    /// The mask resampled onto the grid of the latest frame on another grid
    /// (a grid change mid-sequence), for the loop-closure test.
    /// `None` on a grid that does not hold all of it (cached too: the check
    /// reads the whole mask).
    on_other_grid: Option<(crate::volume::Grid, Option<Mask>)>,
    /// The mask's voxel centroid on the latest frame's grid (for the drift).
    centroid: Option<(crate::volume::Grid, [f64; 3])>,
}

impl Reference {
    /// The reference mask on `grid`: itself, or resampled (nearest voxel;
    /// exact for the same voxels stored in another order), once per grid;
    /// `None` when `grid` does not hold all of it.
    fn mask_on(&mut self, grid: &crate::volume::Grid) -> Option<&Mask> {
        if self.mask.grid == *grid {
            return Some(&self.mask);
        }
        if self.on_other_grid.as_ref().is_none_or(|(g, _)| g != grid) {
            // A grid that cuts the organ cannot show a revisit of the rest: a
            // frame cropped by the field of view matched the rest cropped the
            // same way, was re-anchored, and the next 13 frames were tracked
            // 0.02-0.03 lower in geodesic c (an outside check).
            let on = crate::volume::holds(grid, &self.mask)
                .then(|| resample_nearest(&self.mask, grid))
                .flatten();
            self.on_other_grid = Some((grid.clone(), on));
        }
        self.on_other_grid.as_ref()?.1.as_ref()
    }

    /// The reference mask on `grid` and its voxel centroid there (computed
    /// once per grid, not per frame); `None` also for an empty mask.
    fn rest_on(&mut self, grid: &crate::volume::Grid) -> Option<(&Mask, [f64; 3])> {
        if self.centroid.as_ref().is_none_or(|(g, _)| g != grid) {
            let c = voxel_centroid(self.mask_on(grid)?)?;
            self.centroid = Some((grid.clone(), c));
        }
        let c = self.centroid.as_ref()?.1;
        Some((self.mask_on(grid)?, c))
    }
}

/// Frame 0 (the first good frame) builds the quad mesh; later frames are
/// tracked from the last good mesh (chaining, METHOD.md §2). A failure (error
/// or mean distance above `max_dist_mm`) leaves the last good mesh in place
/// and forgets the warm-start momenta, so the next frame is tracked from the
/// last good mesh. Loop closure: a frame whose mask is back at the reference
/// shape (mean boundary displacement <= `reanchor_mm`) is tracked from the
/// reference mesh instead, so chaining drift does not outlive a breath.
pub(crate) struct TrackStage {
    remesh: RemeshConfig,
    /// The tracker (its warm start: the previous frame's momenta, or at a
    /// switch between chained and re-anchored tracking a fixed state).
    tracker: Tracker,
    /// The last frame tracked was re-anchored.
    last_reanchored: bool,
    /// A frame has been tracked from the previous one (chained).
    chained: bool,
    /// Warm starts of the switches between chained and re-anchored tracking,
    /// each fixed once taken: [into a run of re-anchored frames, out of one].
    switch_starts: [Option<WarmStart>; 2],
    last_good: Option<QuadMesh>,
    reference: Option<Reference>,
    max_dist_mm: f64,
    reanchor_mm: f64,
    max_volume_change: f64,
    /// Organ volumes of the last accepted frames (mL), for the volume check.
    recent_volumes: VecDeque<f64>,
    /// Volumes of the frames refused in a row since the last accepted one
    /// (the last ADOPT_AFTER).
    refused_volumes: VecDeque<f64>,
    /// Verdicts (record ok?) on the frames this stage tracked, in order.
    verdicts: Receiver<bool>,
    /// The last tracked mesh (and the reference it builds), awaiting its verdict.
    pending: Option<(QuadMesh, Option<Reference>)>,
}

/// Accepted frames whose median volume the volume check compares with.
const RECENT_VOLUMES: usize = 5;
/// Refused frames in a row, agreeing among themselves, after which their
/// volume is taken as the organ's (1 s at 8 frames/s; must be >= RECENT_VOLUMES).
const ADOPT_AFTER: usize = 8;

/// Most passes of the reference mesh's registration onto its own frame
/// (each about 50 ms of CPU, once per stream; at 1 mm a third pass moved
/// the vertices 0.013 mm and raised c at the rests by 0.0002 only).
const SELF_REGISTRATION_PASSES: usize = 2;
/// A pass that moves the vertices less than this (mean, in voxels of the
/// smallest spacing) has settled.
const SETTLED_VOXELS: f64 = 0.02;

/// Reach of the averaging in the loop-closure test, voxels: a 5^3 box
/// brings 5 % boundary-voxel flips at 2 mm down from 0.31 to 0.14 mm.
const REANCHOR_BLUR_VOXELS: usize = 2;

impl TrackStage {
    pub fn new(
        remesh: &RemeshConfig,
        track: &TrackConfig,
        max_dist_mm: f64,
        reanchor_mm: f64,
        max_volume_change: f64,
        verdicts: Receiver<bool>,
    ) -> Result<Self, String> {
        Ok(TrackStage {
            remesh: remesh.clone(),
            tracker: Tracker::new(track.clone()).map_err(|e| e.to_string())?,
            last_reanchored: false,
            chained: false,
            switch_starts: [None, None],
            last_good: None,
            reference: None,
            max_dist_mm,
            reanchor_mm,
            max_volume_change,
            recent_volumes: VecDeque::with_capacity(RECENT_VOLUMES),
            refused_volumes: VecDeque::with_capacity(ADOPT_AFTER),
            verdicts,
            pending: None,
        })
    }

    /// The volume check: against the median volume of the last accepted
    /// frames, not the reference's, so a slowly filling bladder is followed
    /// and one bad frame cannot move the median. Refused frames stay out of
    /// it (a run of half-cut frames once made the good ones after it look
    /// wrong), until [`ADOPT_AFTER`] refused frames in a row agree among
    /// themselves: a lasting change (or a wrong first frame) is then taken.
    /// Until a frame has become the reference the history starts afresh.
    fn check_volume(&mut self, volume_ml: f64) -> Result<(), String> {
        if self.reference.is_none() {
            self.recent_volumes.clear();
            self.refused_volumes.clear();
        }
        let median = |v: &VecDeque<f64>| {
            let mut v: Vec<f64> = v.iter().copied().collect();
            crate::analysis::median(&mut v)
        };
        let within = |v: f64, typical: f64| (v / typical - 1.0).abs() <= self.max_volume_change;
        let accept = |s: &mut Self| {
            if s.recent_volumes.len() == RECENT_VOLUMES {
                s.recent_volumes.pop_front();
            }
            s.recent_volumes.push_back(volume_ml);
            s.refused_volumes.clear();
        };
        if self.recent_volumes.is_empty() || self.max_volume_change <= 0.0 {
            accept(self);
            return Ok(());
        }
        let typical = median(&self.recent_volumes);
        if within(volume_ml, typical) {
            accept(self);
            return Ok(());
        }
        // The last ADOPT_AFTER refusals only (bounded memory).
        if self.refused_volumes.len() == ADOPT_AFTER {
            self.refused_volumes.pop_front();
        }
        self.refused_volumes.push_back(volume_ml);
        if self.refused_volumes.len() == ADOPT_AFTER {
            let level = median(&self.refused_volumes);
            if self.refused_volumes.iter().all(|&v| within(v, level)) {
                self.recent_volumes = self
                    .refused_volumes
                    .drain(ADOPT_AFTER - RECENT_VOLUMES..)
                    .collect();
                self.refused_volumes.clear();
                return Ok(());
            }
        }
        let change = volume_ml / typical - 1.0;
        Err(format!(
            "volume {volume_ml:.1} mL is {:.1} % {} the {typical:.1} mL of the last accepted \
             frames (median; more than runtime.max_volume_change = {}): a failed segmentation or \
             a cut field of view, not tracked from",
            100.0 * change.abs(),
            if change < 0.0 { "below" } else { "above" },
            self.max_volume_change
        ))
    }

    /// M_0: the quad remesh of the reference frame, tracked onto that
    /// frame's own surface until a pass settles, so that it samples the
    /// surface as every tracked M_t does and a rest tracked from it barely
    /// moves. The remesh is smoothed (up to 0.3 voxel off the voxel terraces
    /// the tracker then pulls every M_t onto): against it, at 2 mm,
    /// curvature's c was 0.93 and distortion's 0.85 at every revisited rest
    /// of a noise-free sequence. One pass is not a fixed point (at 1 mm the
    /// next moved the vertices 0.063 mm on average; then 0.013, 0.006).
    fn reference_mesh(&mut self, p: &Prepared) -> Result<QuadMesh, String> {
        let mut mesh = crate::mesh::quad_remesh_surface(&p.mask, &p.surface, &self.remesh)
            .map_err(|e| format!("quad remeshing of the reference frame: {e}"))?;
        let voxel_mm = p
            .mask
            .grid
            .spacing()
            .into_iter()
            .fold(f64::INFINITY, f64::min);
        for _ in 0..SELF_REGISTRATION_PASSES {
            let r = self.tracker.track(&mesh, &p.target);
            // Each pass, and frame 1 after them, starts from zero momenta.
            self.tracker.reset();
            let moved = r
                .map_err(|e| format!("tracking the reference mesh onto its own frame: {e}"))?
                .mesh;
            let mean_move_mm = crate::track::mean_motion_mm(&moved.positions, &mesh.positions);
            mesh = moved;
            if mean_move_mm < SETTLED_VOXELS * voxel_mm {
                break;
            }
        }
        Ok(mesh)
    }

    pub fn track(&mut self, p: &Prepared) -> Result<Tracked, String> {
        if let Some((mesh, reference)) = self.pending.take() {
            // No verdict (Err): the join stage is gone, the stream is ending.
            if self.verdicts.recv() == Ok(false) {
                // The warm start came from that frame's target.
                self.tracker.reset();
            } else {
                self.last_good = Some(mesh);
                if reference.is_some() {
                    self.reference = reference;
                }
            }
        }
        self.check_volume(p.volume_ml)?;
        let mut reanchored = false;
        // The switch this frame makes (0: into a run of re-anchored frames, 1: out of one).
        let mut switch = None;
        let mesh = match (&self.last_good, &mut self.reference) {
            (Some(prev), Some(reference)) => {
                // Disabled (0): no displacement to compute (~4 ms per frame).
                // The rest mask is first moved by the whole voxels the organ
                // has drifted (a patient shifting 4 mm over a scan once
                // switched the closure off for good: 58 -> 15 re-anchored
                // frames, frequency +2.2 %, geodesic c at rests 0.87), and
                // the reference mesh with it.
                let area_mm2 = reference.area_mm2;
                let mut drift = [0i64; 3];
                if self.reanchor_mm > 0.0 {
                    if let (Some((rest, rest_centroid)), Some(centroid)) =
                        (reference.rest_on(&p.mask.grid), voxel_centroid(&p.mask))
                    {
                        drift = drift_voxels(centroid, rest_centroid);
                        let moved;
                        let rest = if drift == [0; 3] {
                            rest
                        } else {
                            moved = shifted(rest, drift);
                            &moved
                        };
                        reanchored =
                            boundary_displacement_mm(&p.mask, rest, area_mm2, REANCHOR_BLUR_VOXELS)
                                .is_some_and(|d| d <= self.reanchor_mm);
                    }
                }
                // A switch between chained and re-anchored tracking starts
                // from a fixed state: the state the first such switch of a
                // breath left (zero momenta into the first run), so that a
                // run of re-anchored frames, and the warm start it leaves the
                // next breath, depend on the reference and these frames
                // alone: from the third breath on, every breath from a
                // revisited rest is tracked as the one before. A warm start
                // from the breath before carried history: a mesh 1.7 mm off
                // after an identical mask and source, the drift growing over
                // 25 cycles. (Zero momenta at each run start cost 6-7 L-BFGS
                // iterations instead of 2; the run's last state at its end 4-6.)
                switch = (reanchored != self.last_reanchored).then_some(usize::from(!reanchored));
                if let Some(k) = switch {
                    match &self.switch_starts[k] {
                        Some(w) => self.tracker.set_warm_start(w.clone()),
                        None if reanchored => self.tracker.reset(),
                        None => {}
                    }
                }
                self.last_reanchored = reanchored;
                let moved_reference;
                let source = match reanchored {
                    false => prev,
                    true if drift == [0; 3] => &reference.mesh,
                    true => {
                        moved_reference = translated(&reference.mesh, &p.mask.grid, drift)?;
                        &moved_reference
                    }
                };
                match self.tracker.track(source, &p.target) {
                    Ok(r) => {
                        tracing::debug!(
                            reanchored,
                            warm = r.warm_started,
                            iterations = r.iterations,
                            evaluations = r.evaluations,
                            ms = r.ms,
                            flipped = r.flipped_faces,
                            "tracked"
                        );
                        r.mesh
                    }
                    Err(e) => {
                        self.tracker.reset();
                        return Err(format!("tracking failed: {e}"));
                    }
                }
            }
            _ => self.reference_mesh(p)?,
        };
        // Against M_0, not this frame's source: a fold made over several
        // frames, or kept from an earlier one, counts on every frame it is
        // in (an outside check: 10 folded frames, 6 counted per step).
        let flipped_faces = self
            .reference
            .as_ref()
            .map_or(0, |r| crate::track::faces_turned_over(&r.faces, &mesh));
        let mean_dist_mm = mesh
            .positions
            .iter()
            .map(|&x| p.distance.distance(x))
            .sum::<f64>()
            / mesh.positions.len().max(1) as f64;
        if self.last_good.is_some() && !(mean_dist_mm <= self.max_dist_mm) {
            self.tracker.reset();
            return Err(format!(
                "tracking lost: mean vertex distance {mean_dist_mm:.2} mm to the surface \
                 exceeds {:.2} mm; resuming from the last good mesh",
                self.max_dist_mm
            ));
        }
        // The stream's first run follows the reference frame, not a breath:
        // its start is not taken.
        if let Some(k) = switch.filter(|&k| k == 1 || self.chained) {
            if self.switch_starts[k].is_none() {
                self.switch_starts[k] = self.tracker.warm_start();
            }
        }
        self.chained |= !reanchored && self.last_good.is_some();
        let new_reference = self.reference.is_none();
        let reference = new_reference.then(|| Reference {
            mesh: mesh.clone(),
            faces: crate::track::area_vectors(&mesh),
            mask: p.mask.clone(),
            area_mm2: p.target.area_mm2(),
            on_other_grid: None,
            centroid: None,
        });
        self.pending = Some((mesh.clone(), reference));
        Ok(Tracked {
            mesh,
            mean_dist_mm,
            reanchored,
            flipped_faces,
        })
    }
}

/// `mesh` moved by `s` voxels of `grid` (in world mm).
fn translated(
    mesh: &QuadMesh,
    grid: &crate::volume::Grid,
    s: [i64; 3],
) -> Result<QuadMesh, String> {
    let o = grid.to_world(crate::Vec3::zeros());
    let t = grid.to_world(crate::Vec3::new(s[0] as f64, s[1] as f64, s[2] as f64)) - o;
    let positions = mesh.positions.iter().map(|p| p + t).collect();
    QuadMesh::new(mesh.topology().clone(), positions).map_err(|e| e.to_string())
}

/// The maps of one frame: those correlated (per descriptor) and every
/// descriptor map for the VTK point data.
pub(crate) struct Maps {
    pub corr: PerDescriptor<Vec<f64>>,
    pub point_data: Vec<(&'static str, Vec<f64>)>,
    /// These descriptors became the reference (the first frame described).
    pub is_reference: bool,
}

/// Descriptors of each tracked mesh plus the geodesic feature sampled at its
/// vertices; the first frame described is the reference.
pub(crate) struct DescribeStage {
    solver: DescriptorSolver,
    reference: Option<Descriptors>,
}

impl DescribeStage {
    pub fn new(cfg: &DescribeConfig) -> Self {
        DescribeStage {
            solver: DescriptorSolver::new(cfg.clone()),
            reference: None,
        }
    }

    pub fn describe(&mut self, mesh: &QuadMesh, geo: &GeodesicField) -> Result<Maps, String> {
        let mut d = self
            .solver
            .compute(mesh, self.reference.as_ref(), Some(geo))
            .map_err(|e| e.to_string())?;
        if self.reference.is_none() {
            // The reference frame's maps relative to itself, so that every
            // frame's VTK has the same arrays (elongation and distortion are
            // defined against a reference).
            d = self
                .solver
                .compute(mesh, Some(&d), Some(geo))
                .map_err(|e| e.to_string())?;
        }
        let feature = d
            .geodesic_feature
            .as_ref()
            .map(|m| m.values.clone())
            .ok_or("geodesic feature missing from the descriptors")?;
        let point_data = d
            .columns()
            .into_iter()
            .map(|(n, v)| (n, v.to_vec()))
            .collect();
        let corr = PerDescriptor {
            geodesic: feature,
            curvature: d.mean_curvature.values.clone(),
            elongation: d.neighbour_distance.values.clone(),
            distortion: d.max_dihedral_deg.values.clone(),
        };
        let is_reference = self.reference.is_none();
        if is_reference {
            self.reference = Some(d);
        }
        Ok(Maps {
            corr,
            point_data,
            is_reference,
        })
    }

    /// Forgets the reference descriptors (their frame did not come out ok).
    pub fn forget_reference(&mut self) {
        self.reference = None;
    }
}

/// Writes a quad mesh with point data as binary legacy VTK.
pub(crate) fn write_mesh(
    path: &Path,
    mesh: &QuadMesh,
    point_data: &[(&str, &[f64])],
) -> Result<(), String> {
    crate::mesh::io::write_vtk(path, mesh, point_data, true).map_err(|e| e.to_string())
}
