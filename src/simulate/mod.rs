//! Simulated organ masks and breathing sequences with known ground truth
//! (METHOD.md §6): a log-Euclidean polyaffine deformation of an analytic rest
//! shape, driven by a periodic phase with seeded cycle-to-cycle jitter.
//!
//! Frame n shows the rest shape pushed forward by `T(., a_n) = exp(a_n v)`,
//! `v` the fused polyaffine velocity field and `a_n = phase_n * depth_cycle`.
//! A voxel centre x is set when `T(., a_n)^-1 (x) = exp(-a_n v)(x)` lies in the
//! analytic rest shape. The inverse map is integrated exactly (RK4 on the flow
//! of `-v`) on a coarse lattice of at most [`LATTICE_MM`] mm and trilinearly
//! interpolated to the voxels (the field is smooth on the 10 mm scale of the
//! weights; the test `lattice_inverse_matches_exact_inverse` bounds the error
//! far below a voxel).
//!
//! Volume: fusing det-1 scalings with spatially varying weights is volume
//! preserving only to first order (div v = sum_i grad w_i . (v_i - v) != 0);
//! the sagging floor alone would lose 4 % at depth 1. Each frame's transform is
//! therefore composed with the isotropic scaling `rho(a)` about the rest
//! centroid that restores the rest volume exactly: `rho^3` is the inverse of
//! the mean Jacobian determinant of `T(., a)` over the rest shape (integrated
//! along the flow, tabulated at construction). truth.json lists `rho` per frame.

pub mod polyaffine;
pub mod schedule;
pub mod shapes;

use crate::volume::{Grid, Mask, Volume};
use crate::Vec3;
use polyaffine::{PolyAffine, Region, RegionKind};
use rayon::prelude::*;
pub use schedule::Cycle;
use serde::{Deserialize, Serialize};
use shapes::Shape;

/// Spacing (mm) of the lattice on which the inverse map is integrated.
pub const LATTICE_MM: f64 = 4.0;

/// Background margin (mm) around the union of the rest and the deepest
/// inspiration bounding boxes.
pub const MARGIN_MM: f64 = 5.0;

/// Largest grid the simulator accepts (voxels), against absurd spacings.
pub const MAX_VOXELS: usize = 1 << 27;

/// Most frames of a sequence: 3.5 hours at the target host's 8 frames/s, or
/// 100 s at the largest rate (truth.json holds five numbers per frame, the
/// folder one file per frame). Checked before anything is laid out.
pub const MAX_FRAMES: usize = 100_000;

/// Slowest breathing frequency, Hz: a 100 s cycle is longer than any breath
/// hold in the scanner (free breathing is 0.1-0.5 Hz); it bounds the frames of
/// one cycle by 100 s x the frame rate (<= [`crate::stream::MAX_FPS`]).
pub const MIN_BREATH_HZ: f64 = 0.01;

/// Fewest voxels of the rest mask: below this (a ball about 5 voxels in
/// radius) marching cubes gives fewer faces than the tracked quad mesh has
/// vertices, and at absurd spacings the mask is empty.
pub const MIN_REST_VOXELS: usize = 500;

/// A simulated abnormal motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pathology {
    /// The paper's "simulated pathology": the floor of the bladder sags at
    /// maximal inspiration (a prolapse-like bulge downwards): the bottom
    /// region is stretched down and narrowed, growing with the phase.
    Sag,
}

/// One region's scaling as given in a configuration (amplitude 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionSpec {
    /// Where the region is.
    pub region: RegionKind,
    /// Scale factors along x, y, z; their product must be 1.
    pub scaling: [f64; 3],
}

/// Configuration of a simulated sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Rest shape name: ball, ellipsoid, bladder, torus or bump.
    pub shape: String,
    /// Number of breathing cycles (the sequence ends on a closing rest
    /// frame, so it has sum of cycle lengths + 1 frames), unless `frames` is set.
    pub cycles: usize,
    /// Exact number of frames (overrides `cycles`).
    pub frames: Option<usize>,
    /// Acquisition rate, frames per second.
    pub fps: f64,
    /// Breathing frequency, Hz (quantised to fps / round(fps / breath_hz)).
    pub breath_hz: f64,
    /// Multiplies the region log-scalings (1 = the default motion).
    pub depth: f64,
    /// Relative cycle-to-cycle jitter of period and depth (uniform +-jitter).
    pub jitter: f64,
    /// Optional abnormal motion.
    pub pathology: Option<Pathology>,
    /// Probability of flipping each boundary voxel (segmentation noise).
    pub noise: f64,
    /// Voxel spacing, mm.
    pub spacing: [f64; 3],
    /// Seed of the jitter and the noise.
    pub seed: u64,
    /// Region scalings replacing the default layout (see [`default_regions`]).
    pub regions: Option<Vec<RegionSpec>>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            shape: "bladder".into(),
            cycles: 8,
            frames: None,
            fps: 8.0,
            breath_hz: 0.25,
            depth: 1.0,
            jitter: 0.05,
            pathology: None,
            noise: 0.0,
            spacing: [1.0; 3],
            seed: 0,
            regions: None,
        }
    }
}

/// Errors of the simulator (all caused by impossible parameters or indices).
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The shape name is not one of the analytic shapes.
    #[error("unknown shape '{0}' (expected one of ball, ellipsoid, bladder, torus, bump)")]
    UnknownShape(String),
    /// A scalar parameter outside its range (the key is the field's name).
    #[error(transparent)]
    Range(#[from] crate::bounds::BadValue),
    /// A parameter that fails a check other than a range.
    #[error("invalid {name}: {reason}")]
    Parameter {
        /// The parameter (as spelled on the command line).
        name: &'static str,
        /// Why it is impossible.
        reason: String,
    },
    /// The frame rate samples a breath with fewer than 4 frames (the error
    /// names the rate, whichever option or config key set it).
    #[error("{}", too_few_frames_per_breath(*fps, *breath_hz, "breath_hz"))]
    TooFewFramesPerBreath {
        /// Frame rate, frames/s.
        fps: f64,
        /// Breathing frequency, Hz.
        breath_hz: f64,
    },
    /// The grid would be too large to allocate.
    #[error(
        "the grid would have {} voxels (more than {MAX_VOXELS}): spacing too fine",
        crate::bounds::show(*voxels)
    )]
    GridTooLarge {
        /// Requested voxel count (a float: an absurd spacing gives more than usize holds).
        voxels: f64,
    },
    /// A frame index past the end of the sequence.
    #[error("frame {index} is out of range: the sequence has {n_frames} frames")]
    FrameOutOfRange {
        /// Requested index.
        index: usize,
        /// Sequence length.
        n_frames: usize,
    },
}

/// The message of [`SimError::TooFewFramesPerBreath`], the breathing
/// frequency named `breath`: `simulate` names its option, `demo` and `bench`,
/// which have none, their sequence's fixed rate.
pub fn too_few_frames_per_breath(fps: f64, breath_hz: f64, breath: &str) -> String {
    use crate::bounds::show;
    format!(
        "frame rate {} frames/s: {breath} {} Hz is above fps/4 = {} Hz: a breathing cycle \
         needs at least 4 frames, so at least {} frames/s",
        show(fps),
        show(breath_hz),
        show(fps / 4.0),
        show(4.0 * breath_hz)
    )
}

fn bad(name: &'static str, reason: String) -> SimError {
    SimError::Parameter { name, reason }
}

/// Finite and > 0 (rejects NaN and infinities).
fn positive(x: f64) -> bool {
    x.is_finite() && x > 0.0
}

/// Default region scalings (natural logs, each summing to 0), at depth 1.
/// Breathing: abdominal pressure at inspiration flattens the dome and pushes
/// the top lateral parts outwards (the paper's healthy finding); the floor
/// flattens slightly. With [`Pathology::Sag`] the floor instead stretches
/// downwards and narrows.
pub fn default_regions(pathology: Option<Pathology>) -> Vec<(RegionKind, [f64; 3])> {
    let bottom = match pathology {
        None => [0.05, 0.05, -0.10],
        Some(Pathology::Sag) => [-0.35, -0.35, 0.70],
    };
    vec![
        (RegionKind::Top, [0.10, 0.05, -0.15]),
        (RegionKind::Bottom, bottom),
        (RegionKind::Left, [0.12, 0.0, -0.12]),
        (RegionKind::Right, [0.12, 0.0, -0.12]),
    ]
}

/// One region in truth.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionTruth {
    /// top, bottom, left, right or whole.
    pub name: String,
    /// Centre of its scaling (centroid of its part of the rest shape), mm.
    pub centre_mm: [f64; 3],
    /// Scale factors at amplitude 1 (product 1).
    pub scaling: [f64; 3],
    /// Their natural logs (the velocity's diagonal).
    pub log_scale: [f64; 3],
    /// Homogeneous affine A_i = exp(depth log A_i) of nominal maximal
    /// inspiration (phase 1, no jitter), row major, world mm.
    pub affine: [[f64; 4]; 4],
}

/// Ground truth of a sequence (written as truth.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// Shape name.
    pub shape: String,
    /// The analytic rest shape (centred at the world origin).
    pub shape_params: Shape,
    /// Frames per second.
    pub fps: f64,
    /// Requested breathing frequency, Hz.
    pub breath_hz: f64,
    /// Frequency of the simulated cycles: fps / mean frames per cycle.
    pub true_hz: f64,
    /// Mean number of frames per cycle.
    pub frames_per_cycle: f64,
    /// Number of frames.
    pub n_frames: usize,
    /// Frames at rest (phase 0: identical to the rest shape without noise).
    pub rest_frames: Vec<usize>,
    /// Frames of maximal inspiration (mid-cycle).
    pub peak_frames: Vec<usize>,
    /// Acquisition time of each frame, s (index / fps).
    pub time_s: Vec<f64>,
    /// Phase of each frame in [0, 1].
    pub phase: Vec<f64>,
    /// Flow time of each frame: phase x the cycle's depth.
    pub amplitude: Vec<f64>,
    /// Cycle of each frame (the closing rest frame belongs to the last cycle).
    pub cycle_of_frame: Vec<usize>,
    /// The cycles (start, length, frequency, depth).
    pub cycles: Vec<Cycle>,
    /// The regions and their affines.
    pub regions: Vec<RegionTruth>,
    /// Sigmoid slope of the weights, per mm.
    pub weight_rate_per_mm: f64,
    /// Nominal depth.
    pub depth: f64,
    /// Cycle-to-cycle jitter.
    pub jitter: f64,
    /// Boundary-flip probability.
    pub noise: f64,
    /// Abnormal motion, if any.
    pub pathology: Option<Pathology>,
    /// Seed.
    pub seed: u64,
    /// Voxel spacing, mm.
    pub spacing: [f64; 3],
    /// Grid shape.
    pub grid_dims: [usize; 3],
    /// Grid voxel -> world affine (row major).
    pub grid_affine: [[f64; 4]; 4],
    /// Volume of the rest mask, mL.
    pub rest_volume_ml: f64,
    /// Centroid of the rest shape (centre of the volume-restoring scaling), mm.
    pub rest_centroid_mm: [f64; 3],
    /// Volume-restoring isotropic scale factor rho of each frame.
    pub volume_scale: Vec<f64>,
}

/// A breathing-sequence generator; frames are computed on demand, in any
/// order, deterministically from the configuration and seed.
#[derive(Debug, Clone)]
pub struct Simulator {
    cfg: SimConfig,
    shape: Shape,
    field: PolyAffine,
    grid: Grid,
    truth: Truth,
    /// Rest centroid (shape frame), centre of the volume-restoring scaling.
    centroid: Vec3,
    /// Mean Jacobian of `T(., k * volume_step)` over the rest shape, k = 0, 1, ...
    volume_ratio: Vec<f64>,
    volume_step: f64,
}

/// Checks every scalar parameter; returns the resolved rest shape. Range
/// errors name the field (`fps = 0: must be ...`), in the form every
/// configuration check uses, so a command can name its option instead.
fn validate(cfg: &SimConfig) -> Result<Shape, SimError> {
    use crate::bounds::{count, number, show_list, BadValue};
    use std::ops::Bound::{Included, Unbounded};
    let shape =
        Shape::by_name(&cfg.shape).ok_or_else(|| SimError::UnknownShape(cfg.shape.clone()))?;
    crate::stream::check_fps("fps", cfg.fps)?;
    number(
        "breath_hz",
        cfg.breath_hz,
        Included(MIN_BREATH_HZ),
        Unbounded,
        "Hz; a breath of at most 100 s",
    )?;
    if cfg.breath_hz > cfg.fps / 4.0 {
        return Err(SimError::TooFewFramesPerBreath {
            fps: cfg.fps,
            breath_hz: cfg.breath_hz,
        });
    }
    number(
        "depth",
        cfg.depth,
        Included(0.0),
        Included(4.0),
        "multiple of the default motion",
    )?;
    number(
        "jitter",
        cfg.jitter,
        Included(0.0),
        Included(0.5),
        "relative cycle-to-cycle jitter",
    )?;
    number(
        "noise",
        cfg.noise,
        Included(0.0),
        Included(1.0),
        "probability of flipping a boundary voxel",
    )?;
    if !cfg.spacing.iter().all(|&s| positive(s)) {
        return Err(BadValue::new(
            "spacing",
            show_list(&cfg.spacing),
            "three finite voxel sizes > 0 (mm)",
        )
        .into());
    }
    match cfg.frames {
        Some(n) => count("frames", n, 1..=MAX_FRAMES, "frames of the sequence")?,
        None => {
            // The longest cycle schedule::cycles can draw, so the bound holds
            // before the timeline is laid out (the sequence ends on one more frame).
            let base = schedule::base_frames_per_cycle(cfg.fps, cfg.breath_hz);
            let longest = (base as f64 * (1.0 + cfg.jitter)).round().max(4.0) as usize;
            let rate = format!(
                "{longest} frames at {} frames/s and {} Hz",
                crate::bounds::show(cfg.fps),
                crate::bounds::show(cfg.breath_hz)
            );
            let most = (MAX_FRAMES - 1) / longest;
            // No count fits: the rates, not the count, are the problem.
            if most == 0 {
                return Err(bad(
                    "cycles",
                    format!(
                        "one breathing cycle can have {rate}, more than the {MAX_FRAMES}-frame \
                         limit: use --frames, or a faster breathing rate"
                    ),
                ));
            }
            count(
                "cycles",
                cfg.cycles,
                1..=most,
                &format!("breathing cycles of up to {rate}: at most {MAX_FRAMES} frames"),
            )?;
        }
    }
    Ok(shape)
}

/// The region list (kind, log-scales) of a configuration, checked.
fn region_logs(cfg: &SimConfig) -> Result<Vec<(RegionKind, Vec3)>, SimError> {
    let Some(specs) = &cfg.regions else {
        return Ok(default_regions(cfg.pathology)
            .into_iter()
            .map(|(k, l)| (k, Vec3::from(l)))
            .collect());
    };
    if specs.is_empty() {
        return Err(bad("regions", "the list is empty".into()));
    }
    let mut out = Vec::new();
    for s in specs {
        let name = s.region.name();
        if s.scaling.iter().any(|x| !positive(*x)) {
            return Err(bad(
                "regions",
                format!(
                    "{name}: scale factors must be positive, got {}",
                    crate::bounds::show_list(&s.scaling)
                ),
            ));
        }
        let det: f64 = s.scaling.iter().product();
        if (det - 1.0).abs() > 1e-6 {
            return Err(bad(
                "regions",
                format!(
                    "{name}: scaling {} has determinant {}, not 1 (volume preserving)",
                    crate::bounds::show_list(&s.scaling),
                    crate::bounds::show(det)
                ),
            ));
        }
        if out.iter().any(|(k, _)| *k == s.region)
            || (specs.len() > 1 && s.region == RegionKind::Whole)
        {
            return Err(bad("regions", format!("{name} overlaps another region")));
        }
        out.push((s.region, Vec3::from(s.scaling.map(f64::ln))));
    }
    if let Some(Pathology::Sag) = cfg.pathology {
        let sag = Vec3::from(default_regions(cfg.pathology)[1].1);
        match out.iter_mut().find(|(k, _)| *k == RegionKind::Bottom) {
            Some(b) => b.1 = sag,
            None => {
                return Err(bad(
                    "pathology",
                    "sag needs a bottom region in the region list".into(),
                ))
            }
        }
    }
    Ok(out)
}

/// Points of the rest shape on a lattice of `step` mm (shape frame).
fn lattice_points(shape: &Shape, step: f64) -> Vec<Vec3> {
    let h = shape.half_extent();
    let n = h.map(|x| (x / step).ceil() as i64);
    let mut pts = Vec::new();
    for i in -n[0]..=n[0] {
        for j in -n[1]..=n[1] {
            for k in -n[2]..=n[2] {
                let p = Vec3::new(i as f64, j as f64, k as f64) * step;
                if shape.contains(p) {
                    pts.push(p);
                }
            }
        }
    }
    pts
}

/// Centroid of each region's part of the rest shape (1 mm lattice; regions
/// take lattice points in list order when a point lies on a dividing plane).
fn region_centres(shape: &Shape, kinds: &[RegionKind]) -> Vec<Vec3> {
    let mut sums = vec![(Vec3::zeros(), 0usize); kinds.len()];
    for p in lattice_points(shape, 1.0) {
        if let Some(i) = kinds.iter().position(|k| k.contains(p)) {
            sums[i].0 += p;
            sums[i].1 += 1;
        }
    }
    sums.into_iter()
        .map(|(s, n)| if n > 0 { s / n as f64 } else { Vec3::zeros() })
        .collect()
}

/// The grid holding the rest shape and its deepest deformation (the union of
/// their bounding boxes, pushed forward from boundary points of a 2 mm
/// lattice), plus [`MARGIN_MM`].
fn sequence_grid(
    shape: &Shape,
    deepest: impl Fn(Vec3) -> Vec3,
    spacing: [f64; 3],
) -> Result<Grid, SimError> {
    let h = Vec3::from(shape.half_extent());
    let (mut lo, mut hi) = (-h, h);
    {
        let step = 2.0;
        let pts = lattice_points(shape, step);
        let boundary = pts.iter().filter(|p| {
            (0..3).any(|a| {
                let mut e = Vec3::zeros();
                e[a] = step;
                !shape.contains(**p + e) || !shape.contains(**p - e)
            })
        });
        for p in boundary {
            let q = deepest(*p);
            lo = lo.inf(&q);
            hi = hi.sup(&q);
        }
    }
    let mut dims = [0usize; 3];
    let mut origin = Vec3::zeros();
    // Counted in f64 before any dimension is converted (no overflow).
    let mut voxels = 1.0;
    for a in 0..3 {
        let (l, u) = (lo[a] - MARGIN_MM, hi[a] + MARGIN_MM);
        let n = ((u - l) / spacing[a]).ceil() + 1.0;
        voxels *= n;
        dims[a] = n as usize;
        origin[a] = 0.5 * (l + u) - 0.5 * (n - 1.0) * spacing[a];
    }
    if !(voxels <= MAX_VOXELS as f64) {
        return Err(SimError::GridTooLarge { voxels });
    }
    Ok(Grid::axis_aligned(dims, spacing, origin))
}

impl Simulator {
    /// Validates the configuration and lays out the timeline, the regions and
    /// the grid (every frame shares one grid).
    pub fn new(cfg: SimConfig) -> Result<Simulator, SimError> {
        let shape = validate(&cfg)?;
        let logs = region_logs(&cfg)?;
        let kinds: Vec<RegionKind> = logs.iter().map(|(k, _)| *k).collect();
        let centres = region_centres(&shape, &kinds);
        let field = PolyAffine {
            regions: logs
                .iter()
                .zip(&centres)
                .map(|((kind, l), c)| Region {
                    kind: *kind,
                    centre: *c,
                    log_scale: *l,
                })
                .collect(),
        };

        let cycles = schedule::cycles(
            cfg.fps,
            cfg.breath_hz,
            cfg.depth,
            cfg.jitter,
            cfg.seed,
            cfg.frames.map_or(Some(cfg.cycles), |_| None),
            cfg.frames.unwrap_or(0),
        );
        let total: usize = cycles.iter().map(|c| c.frames).sum();
        let n_frames = cfg.frames.unwrap_or(total + 1);
        let max_amplitude = cycles.iter().map(|c| c.depth).fold(0.0, f64::max);
        // Volume table on a 3 mm lattice of the rest shape (J varies on the
        // 10 mm scale of the weights), 8 steps (r(a) is nearly linear).
        let inside = lattice_points(&shape, 3.0);
        let centroid = inside.iter().sum::<Vec3>() / inside.len().max(1) as f64;
        let n_table = polyaffine::steps_for(max_amplitude).max(8);
        let volume_ratio = if max_amplitude > 0.0 {
            field.volume_ratios(&inside, max_amplitude, n_table)
        } else {
            vec![1.0]
        };
        let volume_step = max_amplitude / n_table as f64;
        let rho_max = volume_ratio.last().map_or(1.0, |r| r.powf(-1.0 / 3.0));
        let grid = sequence_grid(
            &shape,
            |p| centroid + rho_max * (field.flow(p, max_amplitude) - centroid),
            cfg.spacing,
        )?;

        let mut truth = Truth {
            shape: cfg.shape.clone(),
            shape_params: shape.clone(),
            fps: cfg.fps,
            breath_hz: cfg.breath_hz,
            true_hz: cfg.fps * cycles.len() as f64 / total as f64,
            frames_per_cycle: total as f64 / cycles.len() as f64,
            n_frames,
            rest_frames: Vec::new(),
            peak_frames: Vec::new(),
            time_s: Vec::with_capacity(n_frames),
            phase: Vec::with_capacity(n_frames),
            amplitude: Vec::with_capacity(n_frames),
            cycle_of_frame: Vec::with_capacity(n_frames),
            cycles: cycles.clone(),
            regions: field
                .regions
                .iter()
                .map(|r| RegionTruth {
                    name: r.kind.name().into(),
                    centre_mm: r.centre.into(),
                    scaling: r.log_scale.map(f64::exp).into(),
                    log_scale: r.log_scale.into(),
                    affine: r.affine(cfg.depth),
                })
                .collect(),
            weight_rate_per_mm: polyaffine::WEIGHT_RATE_PER_MM,
            depth: cfg.depth,
            jitter: cfg.jitter,
            noise: cfg.noise,
            pathology: cfg.pathology,
            seed: cfg.seed,
            spacing: cfg.spacing,
            grid_dims: grid.dims,
            grid_affine: std::array::from_fn(|r| std::array::from_fn(|c| grid.affine[(r, c)])),
            rest_volume_ml: 0.0,
            rest_centroid_mm: centroid.into(),
            volume_scale: Vec::with_capacity(n_frames),
        };
        let mut k = 0;
        for n in 0..n_frames {
            while k + 1 < cycles.len() && n >= cycles[k].start_frame + cycles[k].frames {
                k += 1;
            }
            let c = &cycles[k];
            let j = n - c.start_frame;
            let s = if j < c.frames {
                schedule::phase(j, c.frames)
            } else {
                0.0 // the closing rest frame
            };
            if s == 0.0 {
                truth.rest_frames.push(n);
            }
            if j == c.frames / 2 {
                truth.peak_frames.push(n);
            }
            truth.time_s.push(n as f64 / cfg.fps);
            truth.phase.push(s);
            truth.amplitude.push(s * c.depth);
            truth.cycle_of_frame.push(k);
        }
        let mut sim = Simulator {
            cfg,
            shape,
            field,
            grid,
            truth,
            centroid,
            volume_ratio,
            volume_step,
        };
        sim.truth.volume_scale = sim
            .truth
            .amplitude
            .iter()
            .map(|&a| sim.volume_scale(a))
            .collect();
        let rest = sim.mask_at(0.0);
        let rest_voxels = rest.count();
        if rest_voxels < MIN_REST_VOXELS {
            return Err(bad(
                "spacing",
                format!(
                    "at {:?} mm the rest {} covers {rest_voxels} voxels, fewer than \
                     {MIN_REST_VOXELS}: use a finer spacing",
                    sim.cfg.spacing, sim.cfg.shape
                ),
            ));
        }
        sim.truth.rest_volume_ml = rest.volume_ml();
        Ok(sim)
    }

    /// The configuration.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Number of frames of the sequence.
    pub fn n_frames(&self) -> usize {
        self.truth.n_frames
    }

    /// The ground truth.
    pub fn truth(&self) -> &Truth {
        &self.truth
    }

    /// The grid shared by every frame.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The analytic rest shape (centred at the world origin).
    pub fn shape(&self) -> &Shape {
        &self.shape
    }

    /// The polyaffine velocity field.
    pub fn field(&self) -> &PolyAffine {
        &self.field
    }

    /// Frame `index`: the rest shape pushed forward to the frame's amplitude,
    /// then boundary noise drawn from (seed, index).
    pub fn frame(&self, index: usize) -> Result<Mask, SimError> {
        if index >= self.n_frames() {
            return Err(SimError::FrameOutOfRange {
                index,
                n_frames: self.n_frames(),
            });
        }
        let mut mask = self.mask_at(self.truth.amplitude[index]);
        if self.cfg.noise > 0.0 {
            self.add_noise(&mut mask, index);
        }
        Ok(mask)
    }

    /// The volume-restoring isotropic scale rho(a) = (V(T(S, a)) / V(S))^(-1/3)
    /// (linear interpolation in the table; amplitudes beyond it extrapolate).
    pub fn volume_scale(&self, amplitude: f64) -> f64 {
        let n = self.volume_ratio.len();
        if amplitude <= 0.0 || n < 2 {
            return 1.0;
        }
        let t = amplitude / self.volume_step;
        let k = (t.floor() as usize).min(n - 2);
        let f = t - k as f64;
        let r = self.volume_ratio[k] + f * (self.volume_ratio[k + 1] - self.volume_ratio[k]);
        r.powf(-1.0 / 3.0)
    }

    /// The noise-free mask of the rest shape pushed forward by
    /// `c + rho(a) (T(., a) - c)` (see the module documentation).
    pub fn mask_at(&self, amplitude: f64) -> Mask {
        let rho = self.volume_scale(amplitude);
        let c = self.centroid;
        let g = &self.grid;
        let [_, nj, nk] = g.dims;
        let sp = g.spacing();
        // Lattice strides (voxels) and node counts per axis, with one node
        // past the last voxel so every voxel lies in a full cell.
        let m: [usize; 3] = std::array::from_fn(|a| ((LATTICE_MM / sp[a]).floor() as usize).max(1));
        let nq: [usize; 3] = std::array::from_fn(|a| (g.dims[a] - 1) / m[a] + 2);
        let at = |qi: usize, qj: usize, qk: usize| (qi * nq[1] + qj) * nq[2] + qk;
        // Pre-image T_c^-1 of each node (exact flow of -v).
        let pre: Vec<Vec3> = (0..nq[0] * nq[1] * nq[2])
            .into_par_iter()
            .map(|q| {
                let (qi, qj, qk) = (q / (nq[1] * nq[2]), (q / nq[2]) % nq[1], q % nq[2]);
                let x = g.to_world(Vec3::new(
                    (qi * m[0]) as f64,
                    (qj * m[1]) as f64,
                    (qk * m[2]) as f64,
                ));
                self.field.flow(c + (x - c) / rho, -amplitude)
            })
            .collect();
        // Voxel index is affine in the cell, so the interpolated pre-image of
        // any voxel is a convex combination of its cell's 8 corner pre-images:
        // a cell whose corners' box misses the rest shape's box is empty.
        let h = Vec3::from(self.shape.half_extent());
        let cell_empty: Vec<bool> = (0..nq[0] * nq[1] * nq[2])
            .map(|q| {
                let (qi, qj, qk) = (q / (nq[1] * nq[2]), (q / nq[2]) % nq[1], q % nq[2]);
                if qi + 1 >= nq[0] || qj + 1 >= nq[1] || qk + 1 >= nq[2] {
                    return true;
                }
                let (mut lo, mut hi) = (pre[q], pre[q]);
                for d in 1..8 {
                    let p = pre[at(qi + (d & 1), qj + ((d >> 1) & 1), qk + (d >> 2))];
                    lo = lo.inf(&p);
                    hi = hi.sup(&p);
                }
                (0..3).any(|a| lo[a] > h[a] || hi[a] < -h[a])
            })
            .collect();

        let mut mask = Volume::filled(g.clone(), 0u8);
        let data = mask
            .data
            .as_slice_mut()
            .expect("a freshly allocated Array3 is in standard layout");
        let lerp = |a: Vec3, b: Vec3, t: f64| a + (b - a) * t;
        data.par_chunks_mut(nj * nk)
            .enumerate()
            .for_each(|(i, slab)| {
                let (qi, fi) = (i / m[0], (i % m[0]) as f64 / m[0] as f64);
                let mut row = vec![Vec3::zeros(); nq[2]];
                for j in 0..nj {
                    let (qj, fj) = (j / m[1], (j % m[1]) as f64 / m[1] as f64);
                    if (0..nq[2] - 1).all(|qk| cell_empty[at(qi, qj, qk)]) {
                        continue;
                    }
                    // Bilinear in (i, j) at every node column, then linear in k.
                    for (qk, r) in row.iter_mut().enumerate() {
                        let a = lerp(pre[at(qi, qj, qk)], pre[at(qi + 1, qj, qk)], fi);
                        let b = lerp(pre[at(qi, qj + 1, qk)], pre[at(qi + 1, qj + 1, qk)], fi);
                        *r = lerp(a, b, fj);
                    }
                    for k in 0..nk {
                        let qk = k / m[2];
                        if cell_empty[at(qi, qj, qk)] {
                            continue;
                        }
                        let y = lerp(row[qk], row[qk + 1], (k % m[2]) as f64 / m[2] as f64);
                        if self.shape.contains(y) {
                            slab[j * nk + k] = 1;
                        }
                    }
                }
            });
        mask
    }

    /// Segmentation noise: each boundary voxel (one whose 6-neighbourhood
    /// holds the other value) flips with probability `noise`, drawn from
    /// (seed, frame, voxel) so the result does not depend on evaluation order.
    fn add_noise(&self, mask: &mut Mask, index: usize) {
        let [ni, nj, nk] = self.grid.dims;
        let (si, sj) = (nj * nk, nk);
        const LAYOUT: &str = "simulator masks are allocated in standard layout";
        let src = mask.data.as_slice().expect(LAYOUT).to_vec();
        let dst = mask.data.as_slice_mut().expect(LAYOUT);
        dst.par_chunks_mut(si).enumerate().for_each(|(i, slab)| {
            for j in 0..nj {
                for k in 0..nk {
                    let at = i * si + j * sj + k;
                    let here = src[at];
                    let boundary = (i > 0 && src[at - si] != here)
                        || (i + 1 < ni && src[at + si] != here)
                        || (j > 0 && src[at - sj] != here)
                        || (j + 1 < nj && src[at + sj] != here)
                        || (k > 0 && src[at - 1] != here)
                        || (k + 1 < nk && src[at + 1] != here);
                    if boundary {
                        let u = schedule::uniform(&[
                            self.cfg.seed,
                            schedule::TAG_NOISE,
                            index as u64,
                            at as u64,
                        ]);
                        if u < self.cfg.noise {
                            slab[j * sj + k] = 1 - here;
                        }
                    }
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lattice_inverse_matches_exact_inverse() {
        // The strongest motion (sagging floor, depth 1.25): per-voxel exact
        // pre-images vs the interpolated lattice. The interpolation error is
        // < 0.1 mm (measured 0.07 mm max at 4 mm), so only voxels whose centre
        // lies within 0.1 mm of the surface may differ: < 0.3 % of a 2 mm mask.
        let sim = Simulator::new(SimConfig {
            pathology: Some(Pathology::Sag),
            depth: 1.25,
            jitter: 0.0,
            cycles: 1,
            spacing: [2.0; 3],
            ..SimConfig::default()
        })
        .unwrap();
        let a = 1.25;
        let rho = sim.volume_scale(a);
        let c = sim.centroid;
        let lattice = sim.mask_at(a);
        let exact = rasterize_exact(&sim, a, rho, c);
        let diff = lattice
            .data
            .iter()
            .zip(exact.data.iter())
            .filter(|(x, y)| x != y)
            .count();
        assert!(
            diff * 333 < exact.count(),
            "{diff} of {} differ",
            exact.count()
        );
        assert!(exact.count() > 10_000);
    }

    fn rasterize_exact(sim: &Simulator, a: f64, rho: f64, c: Vec3) -> Mask {
        shapes::rasterize(&sim.grid, |x| {
            sim.shape
                .contains(sim.field.flow_steps(c + (x - c) / rho, -a, 40))
        })
    }

    #[test]
    fn volume_table_matches_voxel_counts() {
        // Without the correction, the volume ratio of T(S, a) measured by voxel
        // counts at 1 mm (error ~0.2 %) must equal the tabulated mean Jacobian.
        let sim = Simulator::new(SimConfig {
            pathology: Some(Pathology::Sag),
            jitter: 0.0,
            cycles: 1,
            ..SimConfig::default()
        })
        .unwrap();
        let rest = shapes::rasterize(&sim.grid, |x| sim.shape.contains(x)).count() as f64;
        let a = 1.0;
        let raw = shapes::rasterize(&sim.grid, |x| sim.shape.contains(sim.field.flow(x, -a)));
        let measured = raw.count() as f64 / rest;
        let tabulated = sim.volume_scale(a).powi(-3);
        assert!(
            measured < 0.97,
            "the sag loses volume uncorrected: {measured}"
        );
        assert!(
            (measured - tabulated).abs() < 0.004,
            "{measured} vs {tabulated}"
        );
    }
}
