//! The geodesic shape feature (the paper's contribution, METHOD.md §3 steps
//! 1-6): h harmonic between the eroded mask S_e (h = 1) and the outside of a
//! sphere of radius R about the median centre (h = 0); N = -grad h / |grad h|;
//! L0, L1 the lengths of the correspondence trajectories out to the sphere and
//! in to S_e; feature = R / (L0 + L1).

mod lengths;
mod multigrid;

use crate::bounds::{self, BadValue};
use crate::volume::{crop_to_content, erode, median_centre, pca_poles, Grid, Mask, VolumeError};
use crate::Vec3;
use multigrid::{CoarseStart, Multigrid, DOMAIN, INNER, OUTSIDE};
use nalgebra::{Matrix3, Matrix4};
use ndarray::Array3;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Settings of the geodesic feature; defaults are the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeodesicConfig {
    /// R = radius_factor x l, l the pole-to-pole length (paper: 0.8).
    pub radius_factor: f64,
    /// Fixed outer radius R in mm (overrides radius_factor; a sequence holds
    /// R fixed at its first frame that solves, which the solver does by itself
    /// when this is None).
    pub radius_mm: Option<f64>,
    /// Fixed sphere centre in world mm (default: median of the mask voxels, per frame).
    pub centre_mm: Option<[f64; 3]>,
    /// Erosion steps with the 6-connected cross giving S_e (paper: 1).
    pub erosion_steps: usize,
    /// Relative residual |b - A h| / |b| at which the Laplace solve stops.
    /// 5e-5: the feature at surface points moves by at most 0.65x the
    /// residual reached (measured against a 1e-8 solve: bladder 1.2e-5 at a
    /// residual of 1.9e-5, ellipsoid 3.3e-6 at 1e-5), so tightening it 10x
    /// changes the feature by < 3.3e-5 relative (issue #2 asks < 1e-4). A
    /// warm-started frame then takes 3 CG cycles instead of 4.
    pub tolerance: f64,
    /// Background voxels added around the sphere's bounding box.
    pub margin_voxels: usize,
    /// Upper bound on CG iterations (a solve that needs more is an error, not a silent result).
    pub max_cycles: usize,
    /// Start from the previous solve's h when the grid allows it.
    pub warm_start: bool,
    /// Largest centre shift (mm) between frames for which h is reused.
    pub warm_start_max_shift_mm: f64,
}

/// Smallest Laplace tolerance accepted: the f64 residual stops falling at
/// ~2e-15 of |b| (bladder, 113³), and a tolerance below it ran all
/// `max_cycles` on ever smaller corrections (15 s at 1e-300).
pub const MIN_TOLERANCE: f64 = 1e-14;

/// Largest `erosion_steps`: 50 voxel layers (5 cm at 1 mm) erode any organ to
/// nothing; the paper erodes once.
pub const MAX_EROSION_STEPS: usize = 50;

/// Largest `margin_voxels`: the stencil needs none; more only grows the grid.
pub const MAX_MARGIN_VOXELS: usize = 32;

/// Largest `max_cycles`: a cold solve takes ~10 V-cycles and a warm one 3.
pub const MAX_CYCLES: usize = 1000;

/// Range of `radius_factor`: at 0.5 or less the sphere (radius f x the
/// pole-to-pole length, about the median centre) cannot hold the farther
/// pole; beyond 2 the solver grid only grows (8x the nodes per doubling).
pub const RADIUS_FACTOR_RANGE: (f64, f64) = (0.5, 2.0);

impl GeodesicConfig {
    /// Checks every setting (keys without the `geodesic.` prefix); the solver
    /// also runs this before each solve.
    pub fn validate(&self) -> Result<(), BadValue> {
        use std::ops::Bound::{Excluded, Included};
        let (f_lo, f_hi) = RADIUS_FACTOR_RANGE;
        bounds::number(
            "radius_factor",
            self.radius_factor,
            Excluded(f_lo),
            Included(f_hi),
            "R / pole-to-pole length",
        )?;
        let max_mm = crate::mesh::MAX_COORDINATE_MM;
        if let Some(r) = self.radius_mm {
            bounds::number("radius_mm", r, Excluded(0.0), Included(max_mm), "mm")?;
        }
        if let Some(c) = self.centre_mm {
            if !c.iter().all(|x| x.abs() <= max_mm) {
                return Err(BadValue::new(
                    "centre_mm",
                    bounds::show_list(&c),
                    format!("three finite world coordinates within +-{max_mm:e} mm"),
                ));
            }
        }
        bounds::count(
            "erosion_steps",
            self.erosion_steps,
            1..=MAX_EROSION_STEPS,
            "erosions of the mask giving S_e; at least 1, so the surface lies outside S_e",
        )?;
        bounds::number(
            "tolerance",
            self.tolerance,
            Included(MIN_TOLERANCE),
            Excluded(1.0),
            "relative Laplace residual; the f64 residual stops falling at ~2e-15",
        )?;
        bounds::count(
            "margin_voxels",
            self.margin_voxels,
            0..=MAX_MARGIN_VOXELS,
            "background voxels around the sphere",
        )?;
        bounds::count(
            "max_cycles",
            self.max_cycles,
            1..=MAX_CYCLES,
            "V-cycles per solve",
        )?;
        bounds::non_negative(
            "warm_start_max_shift_mm",
            self.warm_start_max_shift_mm,
            "mm; 0 reuses h only when the centre stays put",
        )
    }
}

impl Default for GeodesicConfig {
    fn default() -> Self {
        GeodesicConfig {
            radius_factor: 0.8,
            radius_mm: None,
            centre_mm: None,
            erosion_steps: 1,
            tolerance: 5e-5,
            margin_voxels: 2,
            max_cycles: 100,
            warm_start: true,
            warm_start_max_shift_mm: 5.0,
        }
    }
}

/// Largest |cosine| between the image axes the solver accepts (0.06 degrees
/// of shear): the solver treats the axes as orthogonal.
pub const MAX_SHEAR: f64 = 1e-3;

/// Errors of the geodesic feature.
#[derive(Debug, thiserror::Error)]
pub enum GeodesicError {
    /// Mask problems (empty, erodes to nothing, ...).
    #[error(transparent)]
    Volume(#[from] VolumeError),
    /// A setting is unusable.
    #[error("invalid geodesic settings: {0}")]
    Config(String),
    /// The image axes are not orthogonal in world space (an sform with shear):
    /// the solver's stencil and upwind scheme assume orthogonal axes.
    #[error("the image axes are not orthogonal (sform with shear: |cos| of the angle between two axes is {cosine:.2e}, over {MAX_SHEAR:.0e}); resample the mask to an orthogonal grid")]
    Sheared {
        /// Largest |cosine| between two index axes.
        cosine: f64,
    },
    /// Part of S_e lies outside the outer sphere.
    #[error("the eroded mask reaches {reach_mm:.2} mm from the centre, beyond the sphere radius R = {radius_mm:.2} mm; use a larger radius")]
    SphereTooSmall {
        /// R (mm).
        radius_mm: f64,
        /// Farthest S_e voxel centre from the sphere centre (mm).
        reach_mm: f64,
    },
    /// R, fixed by an earlier frame, is far larger than this organ: that
    /// frame had another scale (a wrong spacing), and the solver grid around
    /// R would be huge (20-70 s a frame at 10x).
    #[error("the sphere radius R = {radius_mm:.1} mm, fixed by an earlier frame, is {ratio:.1} times this organ's half-extent of {extent_mm:.1} mm (at most {MAX_RADIUS_RATIO}): that frame had another scale; not solved")]
    RadiusOffScale {
        /// R (mm).
        radius_mm: f64,
        /// Half the diagonal of the organ's bounding box (mm).
        extent_mm: f64,
        /// R / extent.
        ratio: f64,
    },
    /// The sphere reaches beyond [`crate::mesh::MAX_COORDINATE_MM`] from the
    /// world origin: not an organ in world millimetres (a wrong voxel spacing
    /// or affine), which the Laplace solve only reported as not converging.
    #[error(
        "the sphere about the organ (centre ({}, {}, {}) mm, R = {} mm) reaches a \
         coordinate of {reach_mm:.3e} mm, beyond {:.0e} mm: not an organ in world millimetres \
         (check the voxel spacing and the affine)",
        bounds::decimals(centre[0], 3), bounds::decimals(centre[1], 3), bounds::decimals(centre[2], 3),
        bounds::decimals(*radius_mm, 1),
        crate::mesh::MAX_COORDINATE_MM
    )]
    BeyondWorld {
        /// Sphere centre (world mm).
        centre: [f64; 3],
        /// R (mm).
        radius_mm: f64,
        /// Largest |coordinate| of the sphere: max |centre| + R (mm).
        reach_mm: f64,
    },
    /// The Laplace solve did not reach its tolerance.
    #[error("the Laplace solve stopped at relative residual {residual:.3e} after {cycles} V-cycles (tolerance {tolerance:.1e})")]
    NotConverged {
        /// Cycles run.
        cycles: usize,
        /// Final relative residual.
        residual: f64,
        /// Requested tolerance.
        tolerance: f64,
    },
    /// The solver grid would need more memory than [`MAX_SOLVER_NODES`] nodes
    /// take (a 409^3 grid for R = 200 mm at 1 mm aborted on a 4 GB allocation).
    #[error(
        "the solver grid {dims:?} for R = {radius_mm:.1} mm has {nodes} nodes, about {:.1} GB \
         ({BYTES_PER_NODE} bytes a node; at most {MAX_SOLVER_NODES} nodes, {:.1} GB): use a \
         smaller radius (--radius or geodesic.radius_factor) or a coarser mask",
        *nodes as f64 * BYTES_PER_NODE as f64 / 1e9,
        MAX_SOLVER_NODES as f64 * BYTES_PER_NODE as f64 / 1e9
    )]
    GridTooLarge {
        /// Nodes along each axis.
        dims: [usize; 3],
        /// Their product.
        nodes: u64,
        /// R (mm).
        radius_mm: f64,
    },
    /// A sample point has no domain voxel to interpolate from.
    #[error(
        "point {index} ({}, {}, {}) mm is outside the feature domain: {reason}",
        bounds::decimals(*x, 3), bounds::decimals(*y, 3), bounds::decimals(*z, 3)
    )]
    PointOutside {
        /// Position of the point in the input list (0-based).
        index: usize,
        /// World x (mm).
        x: f64,
        /// World y (mm).
        y: f64,
        /// World z (mm).
        z: f64,
        /// Why.
        reason: String,
    },
}

/// Milliseconds spent in each step of one solve.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StepTimes {
    /// Erosion of the mask (S_e).
    pub erosion: f64,
    /// PCA poles (first solve) or the median centre.
    pub pca: f64,
    /// Solver grid, node classes, multigrid lists, warm-start copy.
    pub setup: f64,
    /// Laplace: the coarse start (cold) and the V-cycles.
    pub laplace: f64,
    /// N = -grad h / |grad h|, the kept upwind terms and the grouping of the
    /// domain into slabs of h.
    pub normals: f64,
    /// L0 and L1 upwind passes.
    pub lengths: f64,
    /// Copying the fields out.
    pub output: f64,
    /// Whole solve.
    pub total: f64,
}

/// Figures of one solve.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SolveStats {
    /// V-cycles run (CG iterations on the solver grid).
    pub cycles: usize,
    /// CG iterations of a cold start's first guess, the problem solved on
    /// the 2x coarser grid (each about 1/8 of a fine cycle's work; 0 when
    /// warm-started or on a grid too small to coarsen).
    pub coarse_cycles: usize,
    /// Final relative residual of the Laplace system.
    pub residual: f64,
    /// Relative residual of the starting h (the coarse start's when cold,
    /// the previous frame's h when warm-started; 1 for h = 0).
    pub initial_residual: f64,
    /// True when the previous solve's h was the starting point.
    pub warm_started: bool,
    /// Unknown voxels (between S_e and the sphere).
    pub domain_voxels: usize,
    /// Upwind terms dropped because their neighbour was not earlier in the
    /// pass order (h not monotone along that axis, near S_e; see `lengths`).
    pub upwind_dropped: usize,
    /// Time per step.
    pub ms: StepTimes,
}

/// Feature values at one point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FeatureSample {
    /// Harmonic function (1 on S_e, 0 outside the sphere).
    pub h: f64,
    /// Length (mm) of the trajectory from the point out to the sphere.
    pub l0: f64,
    /// Length (mm) of the trajectory from the point in to S_e.
    pub l1: f64,
    /// G = L0 + L1 (mm).
    pub g: f64,
    /// R / G (mm^-1 with R in mm held fixed; dimensionless ratio otherwise).
    pub feature: f64,
}

/// The solved fields on the solver grid (the sphere's bounding box plus a
/// margin, with the mask's orientation and spacing).
#[derive(Debug, Clone)]
pub struct GeodesicField {
    /// Solver grid (voxel -> world mm).
    pub grid: Grid,
    /// h (1 on S_e, 0 outside the sphere).
    pub h: Array3<f64>,
    /// L0 in mm (0 off the domain).
    pub l0: Array3<f64>,
    /// L1 in mm (0 off the domain).
    pub l1: Array3<f64>,
    /// Node class: 0 outside the sphere, 1 domain, 2 S_e.
    pub kind: Array3<u8>,
    /// Outer radius R (mm).
    pub radius_mm: f64,
    /// Sphere centre (world mm).
    pub centre: Vec3,
    /// Solve figures.
    pub stats: SolveStats,
}

/// The stateful solver: keeps its multigrid buffers across frames, fixes R at
/// its first solve (unless configured), and warm-starts from its previous h.
#[derive(Debug)]
pub struct GeodesicSolver {
    cfg: GeodesicConfig,
    radius: Option<f64>,
    mg: Multigrid,
    /// The coarse problem of cold starts (kept for its buffers).
    coarse: CoarseStart,
    /// Affine and shape of the previous solve's grid (for warm starts).
    prev: Option<(Matrix4<f64>, [usize; 3])>,
    kind: Vec<u8>,
    domain: Vec<u32>,
    /// Domain nodes by slabs of h with their N and kept terms (kept between frames).
    sorted: lengths::Sorted,
    /// Output arrays handed back by [`GeodesicSolver::recycle`], reused by
    /// the next solve (fresh 10 MB grid arrays each frame cost page faults).
    spare: Spare,
}

/// Recycled output arrays of a previous field (the lengths with the node
/// classes they were computed on).
#[derive(Debug, Default)]
struct Spare {
    h: Option<Vec<f64>>,
    lengths: Option<(Vec<f64>, Vec<f64>, Vec<u8>)>,
}

impl Spare {
    /// A copy of `h` in the recycled h array when it has its length.
    fn h(&mut self, h: &[f64]) -> Vec<f64> {
        match self.h.take() {
            Some(mut v) if v.len() == h.len() => {
                v.copy_from_slice(h);
                v
            }
            _ => h.to_vec(),
        }
    }

    /// L0 and L1 buffers holding 0 off the domain of `kind`, and the array
    /// for the copy of `kind`: the recycled ones when they have its length.
    /// Recycled lengths are non-zero only on their own domain, so only the
    /// nodes that left the domain are cleared (not the whole 10 MB arrays).
    fn lengths(&mut self, kind: &[u8]) -> (Vec<f64>, Vec<f64>, Vec<u8>) {
        let n = kind.len();
        match self.lengths.take() {
            Some((mut l0, mut l1, mut old)) if old.len() == n => {
                // Classes change only at a few nodes per frame: compare 64
                // at a time and look closer only where a block differs.
                const BLOCK: usize = 64;
                for (b, (new, o)) in kind.chunks(BLOCK).zip(old.chunks_mut(BLOCK)).enumerate() {
                    if new == o {
                        continue;
                    }
                    for (x, (&k, o)) in new.iter().zip(o.iter_mut()).enumerate() {
                        if *o == DOMAIN && k != DOMAIN {
                            l0[b * BLOCK + x] = 0.0;
                            l1[b * BLOCK + x] = 0.0;
                        }
                        *o = k;
                    }
                }
                (l0, l1, old)
            }
            _ => (vec![0.0; n], vec![0.0; n], kind.to_vec()),
        }
    }
}

/// Largest R / (half the organ's bounding-box diagonal) for an R fixed by an
/// earlier frame (1.6 at most for the organ that fixed it; breathing changes
/// it little, a frame at another scale by its scale factor).
pub const MAX_RADIUS_RATIO: f64 = 4.0;

/// Coarse multigrid levels at most (coarsest spacing 8 voxels: little
/// padding of the grid, and a coarsest level of a few thousand nodes).
const MAX_LEVELS: usize = 3;

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl GeodesicSolver {
    /// A solver with these settings (R from `cfg.radius_mm` or the first mask).
    pub fn new(cfg: GeodesicConfig) -> Self {
        GeodesicSolver {
            radius: cfg.radius_mm,
            cfg,
            mg: Multigrid::default(),
            coarse: CoarseStart::default(),
            prev: None,
            kind: Vec::new(),
            domain: Vec::new(),
            sorted: lengths::Sorted::default(),
            spare: Spare::default(),
        }
    }

    /// Hands a field this solver returned back for reuse of its arrays by
    /// the next solve (a streaming caller does this once it has sampled the
    /// field; without it every solve allocates its output afresh).
    pub fn recycle(&mut self, field: GeodesicField) {
        self.spare.h = flat(field.h);
        self.spare.lengths = match (flat(field.l0), flat(field.l1), flat(field.kind)) {
            (Some(l0), Some(l1), Some(kind)) => Some((l0, l1, kind)),
            _ => None,
        };
    }

    /// The outer radius R in use (None before the first solve unless configured).
    pub fn radius(&self) -> Option<f64> {
        self.radius
    }

    /// Fixes R (mm) for the following solves.
    pub fn set_radius(&mut self, radius_mm: f64) {
        self.radius = Some(radius_mm);
    }

    /// Forgets R unless the configuration fixes it (the next solve computes
    /// it again, e.g. when the frame that fixed it turned out bad).
    pub fn forget_radius(&mut self) {
        self.radius = self.cfg.radius_mm;
    }

    /// Forgets the previous h (the next solve starts cold).
    pub fn reset_warm_start(&mut self) {
        self.prev = None;
    }

    /// Solves one mask (already cleaned, e.g. by `volume::clean_mask`).
    pub fn solve(&mut self, mask: &Mask) -> Result<GeodesicField, GeodesicError> {
        self.solve_keeping(mask, true)
    }

    /// `solve`; `keep_arrays` false (a one-shot solve: no next frame to
    /// warm-start) hands the solver's own arrays to the field instead of
    /// copies: h, the node classes, and the CG direction's buffer as L0
    /// (fresh 10 MB arrays cost their page faults).
    fn solve_keeping(
        &mut self,
        mask: &Mask,
        keep_arrays: bool,
    ) -> Result<GeodesicField, GeodesicError> {
        let t_all = Instant::now();
        let cfg = self.cfg.clone();
        cfg.validate()
            .map_err(|e| GeodesicError::Config(e.to_string()))?;
        // A shear of |cos| <= MAX_SHEAR changes the solver's lengths by < 0.1 %.
        let cosine = mask.grid.shear();
        if cosine > MAX_SHEAR {
            return Err(GeodesicError::Sheared { cosine });
        }
        let mut st = SolveStats::default();
        let t = Instant::now();
        // Only the organ's box matters (the solver grid is built around the sphere).
        let cropped = crop_to_content(mask);
        let mask = &cropped;
        let eroded = erode(mask, cfg.erosion_steps);
        let eroded_count = eroded.count();
        if mask.count() == 0 {
            return Err(VolumeError::EmptyMask("mask".into()).into());
        }
        if eroded_count == 0 {
            return Err(VolumeError::ErodesToNothing {
                source_name: "mask".into(),
                steps: cfg.erosion_steps,
            }
            .into());
        }
        st.ms.erosion = ms(t);

        let t = Instant::now();
        let radius = match self.radius {
            Some(r) => r,
            None => {
                let poles = pca_poles(mask)?;
                cfg.radius_factor * poles.length
            }
        };
        if !(radius.is_finite() && radius > 0.0) {
            return Err(GeodesicError::Config(format!(
                "sphere radius {radius} mm is not a positive number"
            )));
        }
        // R = 0.8 l <= 1.6 x the half-extent for the organ that fixed it.
        if self.cfg.radius_mm.is_none() && self.radius.is_some() {
            let d = mask.grid.dims;
            let s = mask.grid.spacing();
            let extent_mm = 0.5
                * (0..3)
                    .map(|a| (d[a] as f64 * s[a]).powi(2))
                    .sum::<f64>()
                    .sqrt();
            let ratio = radius / extent_mm;
            if !(ratio <= MAX_RADIUS_RATIO) {
                return Err(GeodesicError::RadiusOffScale {
                    radius_mm: radius,
                    extent_mm,
                    ratio,
                });
            }
        }
        let centre = match cfg.centre_mm {
            Some(c) => Vec3::from(c),
            None => median_centre(mask)?,
        };
        // As the mesh refuses such a surface: beyond it the grid's world
        // positions lose their precision and the solve fails without a reason.
        let reach_mm = centre.amax() + radius;
        if !(reach_mm <= crate::mesh::MAX_COORDINATE_MM) {
            return Err(GeodesicError::BeyondWorld {
                centre: centre.into(),
                radius_mm: radius,
                reach_mm,
            });
        }
        st.ms.pca = ms(t);

        let t = Instant::now();
        let (grid, lo) = solver_grid(&mask.grid, centre, radius, cfg.margin_voxels)?;
        let dims = grid.dims;
        let spacing = grid.spacing();
        let n = grid.len();
        // Node classes: S_e wins; else inside the sphere = domain; else outside.
        self.kind.clear();
        self.kind.resize(n, OUTSIDE);
        self.domain.clear();
        let r2 = radius * radius;
        let lin: Matrix3<f64> = grid.affine.fixed_view::<3, 3>(0, 0).into_owned();
        let origin = grid.to_world(Vec3::zeros()) - centre;
        let md = mask.grid.dims;
        let er = eroded
            .data
            .as_slice()
            .ok_or_else(|| GeodesicError::Config("eroded mask is not contiguous".into()))?;
        let mut reach2 = 0.0f64;
        let mut inner_in_grid = 0usize;
        let c2 = lin.column(2).into_owned();
        let cc = c2.norm_squared();
        for i in 0..dims[0] {
            for j in 0..dims[1] {
                let row = origin + lin.column(0) * i as f64 + lin.column(1) * j as f64;
                let base = (i * dims[1] + j) * dims[2];
                let (mi, mj) = (i as i64 + lo[0], j as i64 + lo[1]);
                let in_ij = mi >= 0 && mj >= 0 && (mi as usize) < md[0] && (mj as usize) < md[1];
                // |row + k c2|^2 < R^2 only for k in (k0, k1): skip the rest.
                let (b, c) = (row.dot(&c2), row.norm_squared() - r2);
                let disc = b * b - cc * c;
                if disc <= 0.0 {
                    continue;
                }
                let k0 = ((-b - disc.sqrt()) / cc).floor().max(0.0) as usize;
                let k1 = (((-b + disc.sqrt()) / cc).ceil() as usize + 1).min(dims[2]);
                let mrow = if in_ij {
                    Some((mi as usize * md[1] + mj as usize) * md[2])
                } else {
                    None
                };
                for k in k0..k1 {
                    let x = row + c2 * k as f64;
                    let d2 = x.norm_squared();
                    let mk = k as i64 + lo[2];
                    let inner = match mrow {
                        Some(mr) => mk >= 0 && (mk as usize) < md[2] && er[mr + mk as usize] != 0,
                        None => false,
                    };
                    let p = base + k;
                    if inner {
                        self.kind[p] = INNER;
                        reach2 = reach2.max(d2);
                        inner_in_grid += 1;
                    } else if d2 < r2 {
                        self.kind[p] = DOMAIN;
                        self.domain.push(p as u32);
                    }
                }
            }
        }
        if reach2 >= r2 || inner_in_grid < eroded_count {
            let reach = if inner_in_grid < eroded_count {
                farthest(&eroded, centre)
            } else {
                reach2.sqrt()
            };
            return Err(GeodesicError::SphereTooSmall {
                radius_mm: radius,
                reach_mm: reach,
            });
        }
        // Warm start: the previous h, shifted by the whole-voxel grid offset.
        let warm = cfg.warm_start && self.shift_previous(&grid);
        self.mg.setup(
            dims,
            spacing,
            &self.kind,
            multigrid::levels_for(dims, MAX_LEVELS),
        );
        st.warm_started = warm;
        st.domain_voxels = self.domain.len();
        st.ms.setup = ms(t);

        let t = Instant::now();
        if !warm {
            st.coarse_cycles = self.mg.start_from_coarse(&self.kind, &mut self.coarse);
        }
        let rep = self.mg.solve(cfg.tolerance, cfg.max_cycles);
        st.cycles = rep.cycles;
        st.residual = rep.residual;
        st.initial_residual = rep.initial_residual;
        st.ms.laplace = ms(t);
        self.prev = Some((grid.affine, dims));
        if rep.residual > cfg.tolerance {
            return Err(GeodesicError::NotConverged {
                cycles: rep.cycles,
                residual: rep.residual,
                tolerance: cfg.tolerance,
            });
        }

        // The CG direction's buffer is 0 off the domain, and the pass writes
        // every domain node: 11.5 MB of fresh pages fewer on the bladder.
        let one_shot_l0 = (!keep_arrays).then(|| self.mg.take_direction());
        let t = Instant::now();
        let h = self.mg.solution();
        let c_idx = grid.to_index(centre).unwrap_or_default();
        self.sorted
            .fill(h, &self.domain, dims, spacing, [c_idx.x, c_idx.y, c_idx.z]);
        let sorted = &mut self.sorted;
        st.ms.normals = ms(t);

        let t = Instant::now();
        let (mut l0, mut l1, kind_out) = match one_shot_l0 {
            Some(l0) => (
                l0,
                vec![0.0; self.kind.len()],
                std::mem::take(&mut self.kind),
            ),
            None => self.spare.lengths(&self.kind),
        };
        // L0 from the sphere inwards (increasing h), L1 from S_e outwards.
        lengths::upwind_pass(&mut l0, h, dims, spacing, sorted, 1.0);
        lengths::upwind_pass(&mut l1, h, dims, spacing, sorted, -1.0);
        st.upwind_dropped = sorted.dropped;
        st.ms.lengths = ms(t);

        let t = Instant::now();
        let shape = (dims[0], dims[1], dims[2]);
        let arr = |v: Vec<f64>| {
            Array3::from_shape_vec(shape, v).map_err(|e| GeodesicError::Config(e.to_string()))
        };
        let field_h = if keep_arrays {
            arr(self.spare.h(h))?
        } else {
            self.prev = None;
            arr(std::mem::take(self.mg.solution_mut()))?
        };
        let field_l0 = arr(l0)?;
        let field_l1 = arr(l1)?;
        let kind = Array3::from_shape_vec(shape, kind_out)
            .map_err(|e| GeodesicError::Config(e.to_string()))?;
        st.ms.output = ms(t);
        st.ms.total = ms(t_all);
        // R is fixed by the first frame that solves: a failed frame (a bad
        // mask) must not impose its radius on the sequence.
        self.radius = Some(radius);
        Ok(GeodesicField {
            grid,
            h: field_h,
            l0: field_l0,
            l1: field_l1,
            kind,
            radius_mm: radius,
            centre,
            stats: st,
        })
    }

    /// Moves the previous h onto `grid` when it has the same shape and
    /// orientation and its origin differs by whole voxels within the allowed
    /// shift; returns whether it did.
    fn shift_previous(&mut self, grid: &Grid) -> bool {
        let Some((prev_affine, prev_dims)) = self.prev else {
            return false;
        };
        if prev_dims != grid.dims
            || (prev_affine.fixed_view::<3, 3>(0, 0) - grid.affine.fixed_view::<3, 3>(0, 0))
                .abs()
                .max()
                > 1e-9
        {
            return false;
        }
        let Some(inv) = prev_affine.try_inverse() else {
            return false;
        };
        let o = grid.to_world(Vec3::zeros());
        let q = inv * nalgebra::Vector4::new(o.x, o.y, o.z, 1.0);
        let d = [q.x.round(), q.y.round(), q.z.round()];
        if (q.x - d[0]).abs() > 1e-6 || (q.y - d[1]).abs() > 1e-6 || (q.z - d[2]).abs() > 1e-6 {
            return false;
        }
        let o_prev = Vec3::new(
            prev_affine[(0, 3)],
            prev_affine[(1, 3)],
            prev_affine[(2, 3)],
        );
        if (o - o_prev).norm() > self.cfg.warm_start_max_shift_mm {
            return false;
        }
        let d = [d[0] as i64, d[1] as i64, d[2] as i64];
        if d == [0, 0, 0] {
            return true;
        }
        // new[i] = old[i + d] as one flat move: the nodes whose source lies
        // past a grid face get a value from a neighbouring row instead of 0,
        // which only matters as a starting guess (a few nodes near the six
        // points where the sphere meets its box; the boundaries are reset by
        // setup).
        let dims = grid.dims;
        let off = (d[0] * dims[1] as i64 + d[1]) * dims[2] as i64 + d[2];
        let h = self.mg.solution_mut();
        let n = h.len() as i64;
        if off.abs() < n {
            if off > 0 {
                h.copy_within(off as usize.., 0);
            } else {
                h.copy_within(..(n + off) as usize, (-off) as usize);
            }
        }
        true
    }
}

/// The C-order data of `a` when it starts at its buffer's start (always, for
/// the arrays a solve builds).
fn flat<T>(a: Array3<T>) -> Option<Vec<T>> {
    match a.into_raw_vec_and_offset() {
        (v, None | Some(0)) => Some(v),
        _ => None,
    }
}

/// Farthest voxel centre of `mask` from `centre` (mm).
fn farthest(mask: &Mask, centre: Vec3) -> f64 {
    mask.data
        .indexed_iter()
        .filter(|(_, &v)| v != 0)
        .map(|((i, j, k), _)| {
            (mask.grid.to_world(Vec3::new(i as f64, j as f64, k as f64)) - centre).norm()
        })
        .fold(0.0, f64::max)
}

/// Memory of one solve per solver-grid node, bytes: the f64 h, search
/// direction, L0 and L1 and the f32 multigrid u and r of every node (48), the
/// node classes and their copy (2), the coarse levels (~1), and for each
/// domain node its f32 right-hand side, f64 residual and A-direction, its
/// upwind record and index (~45, the domain being about a third of the grid).
/// Measured: 615 MB peak RSS for `feature --radius 100` (209^3 nodes), 66 B a node.
pub const BYTES_PER_NODE: u64 = 66;

/// Most solver-grid nodes (2^26, about 4.4 GB at [`BYTES_PER_NODE`]): the
/// default R = 0.8 x the pole-to-pole length needs ~10^6 for a bladder at 1 mm.
pub const MAX_SOLVER_NODES: u64 = 1 << 26;

/// The solver grid: the mask's orientation and spacing, its voxel lattice
/// (so mask voxels map to grid nodes exactly), covering the sphere's bounding
/// box plus `margin` voxels, with every dim - 1 a multiple of 2^MAX_LEVELS
/// (the multigrid coarsens by 2). Returns the grid and the mask index of its
/// voxel (0, 0, 0).
fn solver_grid(
    mask: &Grid,
    centre: Vec3,
    radius: f64,
    margin: usize,
) -> Result<(Grid, [i64; 3]), GeodesicError> {
    let lin: Matrix3<f64> = mask.affine.fixed_view::<3, 3>(0, 0).into_owned();
    let inv = lin
        .try_inverse()
        .ok_or_else(|| GeodesicError::Config("the mask affine is singular".into()))?;
    let t = Vec3::new(
        mask.affine[(0, 3)],
        mask.affine[(1, 3)],
        mask.affine[(2, 3)],
    );
    let qc = inv * (centre - t);
    let mut lo = [0i64; 3];
    let mut dims = [0usize; 3];
    let step = 1usize << MAX_LEVELS;
    for a in 0..3 {
        // Half extent along index axis a of the sphere's image: R |row_a(L^-1)|.
        let ext = radius * inv.row(a).norm();
        let l = (qc[a] - ext).floor() as i64 - margin as i64;
        let h = (qc[a] + ext).ceil() as i64 + margin as i64;
        let n = (h - l) as usize; // = dims - 1
        let padded = n.div_ceil(step) * step;
        let extra = padded - n;
        lo[a] = l - (extra / 2) as i64;
        dims[a] = padded + 1;
    }
    // Saturating: a radius of 1e6 mm at 1e-3 mm voxels overflows the product.
    let nodes = dims.iter().fold(1u64, |p, &d| p.saturating_mul(d as u64));
    // The multigrid stores run positions as u16 per axis.
    if nodes > MAX_SOLVER_NODES || dims.iter().any(|&d| d > u16::MAX as usize) {
        return Err(GeodesicError::GridTooLarge {
            dims,
            nodes,
            radius_mm: radius,
        });
    }
    let mut affine = mask.affine;
    let o = mask.to_world(Vec3::new(lo[0] as f64, lo[1] as f64, lo[2] as f64));
    for a in 0..3 {
        affine[(a, 3)] = o[a];
    }
    Ok((Grid { dims, affine }, lo))
}

/// One-shot feature of one mask (a fresh solver, cold start).
pub fn compute_feature(mask: &Mask, cfg: &GeodesicConfig) -> Result<GeodesicField, GeodesicError> {
    GeodesicSolver::new(cfg.clone()).solve_keeping(mask, false)
}

impl GeodesicField {
    /// Trilinear stencil of world point `p`: flat node indices and weights, or why not.
    fn stencil(&self, p: Vec3) -> Result<([usize; 8], [f64; 8]), &'static str> {
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Err("not a finite position");
        }
        let q = self.grid.to_index(p).ok_or("singular grid")?;
        self.stencil_index(q)
    }

    /// Trilinear stencil of the continuous voxel index `q`.
    fn stencil_index(&self, q: Vec3) -> Result<([usize; 8], [f64; 8]), &'static str> {
        let d = self.grid.dims;
        let mut base = [0usize; 3];
        let mut frac = [0.0; 3];
        for a in 0..3 {
            let f = q[a].floor();
            if !(f >= 0.0 && f + 1.0 <= (d[a] - 1) as f64) {
                return Err("outside the solver grid");
            }
            base[a] = f as usize;
            frac[a] = q[a] - f;
        }
        let mut idx = [0usize; 8];
        let mut w = [0.0; 8];
        for c in 0..8 {
            let (di, dj, dk) = (c >> 2 & 1, c >> 1 & 1, c & 1);
            idx[c] = ((base[0] + di) * d[1] + base[1] + dj) * d[2] + base[2] + dk;
            let f = |b: usize, t: f64| if b == 1 { t } else { 1.0 - t };
            w[c] = f(di, frac[0]) * f(dj, frac[1]) * f(dk, frac[2]);
        }
        Ok((idx, w))
    }

    /// Interpolates `value(node)` over the domain nodes of the stencil only
    /// (L0, L1 are undefined in S_e: a plain stencil would drag them to 0).
    fn domain_interp(
        &self,
        idx: &[usize; 8],
        w: &[f64; 8],
        value: impl Fn(usize) -> f64,
    ) -> Option<f64> {
        let kind = self.kind.as_slice()?;
        let (mut s, mut ws) = (0.0, 0.0);
        for c in 0..8 {
            if kind[idx[c]] == DOMAIN {
                s += w[c] * value(idx[c]);
                ws += w[c];
            }
        }
        (ws > 1e-9).then(|| s / ws)
    }

    fn outside(index: usize, p: Vec3, reason: impl Into<String>) -> GeodesicError {
        GeodesicError::PointOutside {
            index,
            x: p.x,
            y: p.y,
            z: p.z,
            reason: reason.into(),
        }
    }

    /// Where `p` lies beyond the sphere, if it does: "it is D mm from the
    /// centre, outside the sphere of radius R" (a sphere that cuts the
    /// organ's surface is a radius too small, not a bad point).
    fn beyond_sphere(&self, p: Vec3) -> Option<String> {
        let d = (p - self.centre).norm();
        (d >= self.radius_mm).then(|| {
            format!(
                "it is {} mm from the centre, outside the sphere of radius R = {} mm (a radius \
                 too small for the organ?)",
                bounds::decimals(d, 3),
                bounds::decimals(self.radius_mm, 3)
            )
        })
    }

    /// The error for a point whose stencil failed (`reason`), or that has
    /// no domain node around it (`reason` None), naming the boundary it lies beyond.
    fn not_sampled(&self, index: usize, p: Vec3, reason: Option<&str>) -> GeodesicError {
        let beyond = self.beyond_sphere(p);
        let reason = match (reason, beyond) {
            (Some(r), Some(b)) => format!("{r}: {b}"),
            (Some(r), None) => r.to_string(),
            (None, Some(b)) => format!("no domain voxel around it: {b}"),
            (None, None) => "no domain voxel around it: inside S_e (the eroded mask)".to_string(),
        };
        Self::outside(index, p, reason)
    }

    /// h, L0, L1, G and the feature R / G at world points (trilinear; L0 and L1
    /// from the domain nodes of each stencil). A point with no domain node
    /// around it is an error naming it.
    pub fn sample(&self, points: &[Vec3]) -> Result<Vec<FeatureSample>, GeodesicError> {
        let (h, l0, l1) = match (self.h.as_slice(), self.l0.as_slice(), self.l1.as_slice()) {
            (Some(h), Some(a), Some(b)) => (h, a, b),
            _ => return Err(GeodesicError::Config("fields are not contiguous".into())),
        };
        points
            .iter()
            .enumerate()
            .map(|(i, &p)| {
                let (idx, w) = self
                    .stencil(p)
                    .map_err(|r| self.not_sampled(i, p, Some(r)))?;
                let hv: f64 = (0..8).map(|c| w[c] * h[idx[c]]).sum();
                let a = self
                    .domain_interp(&idx, &w, |q| l0[q])
                    .ok_or_else(|| self.not_sampled(i, p, None))?;
                let b = self
                    .domain_interp(&idx, &w, |q| l1[q])
                    .ok_or_else(|| self.not_sampled(i, p, None))?;
                let g = a + b;
                Ok(FeatureSample {
                    h: hv,
                    l0: a,
                    l1: b,
                    g,
                    feature: self.radius_mm / g,
                })
            })
            .collect()
    }

    /// Implicit mean curvature kappa = 1/2 div N, N = -grad h / |grad h|, of the
    /// isosurfaces of h at world points (the paper's 1/2 div(grad h/|grad h|)
    /// with the sign chosen so that a convex surface is positive: 1/r on a
    /// sphere of radius r).
    ///
    /// A surface point lies about one voxel from the staircase S_e, where the
    /// nested central differences would reach into S_e (h = 1, grad h = 0)
    /// and the isosurfaces still follow the staircase. So kappa is evaluated
    /// at q = x + delta N(x), `CURVATURE_OFFSET_VOXELS` (3) voxels further out,
    /// from nodes whose whole stencil is in the domain, and moved back to x
    /// as if the isosurfaces were parallel surfaces: kappa(x) = kappa(q) /
    /// (1 - delta kappa(q)) (exact for concentric spheres; first order in
    /// delta otherwise, where it smooths the curvature slightly). Where no
    /// node beyond x has a clean stencil at 3 voxels, 2 and then 1 are
    /// tried; a point with none at all gets NaN (an outside check: on an
    /// organ cut by the image border this failed 67 of 200 frames).
    pub fn implicit_curvature(&self, points: &[Vec3]) -> Result<Vec<f64>, GeodesicError> {
        let (h, kind) = match (self.h.as_slice(), self.kind.as_slice()) {
            (Some(h), Some(k)) => (h, k),
            _ => return Err(GeodesicError::Config("fields are not contiguous".into())),
        };
        let d = self.grid.dims;
        let sp = self.grid.spacing();
        let st = [d[1] * d[2], d[2], 1];
        // -grad h at node q (central differences; h is defined on the boundaries too).
        let grad = |q: usize| -> [f64; 3] {
            let mut g = [0.0; 3];
            for b in 0..3 {
                g[b] = -(h[q + st[b]] - h[q - st[b]]) / (2.0 * sp[b]);
            }
            g
        };
        let unit = |q: usize, a: usize| -> f64 {
            let g = grad(q);
            let m = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            if m > 1e-300 {
                g[a] / m
            } else {
                0.0
            }
        };
        // Nodes with N defined at all six neighbours (all in the domain).
        let clean = |p: usize| {
            kind[p] == DOMAIN
                && (0..3).all(|a| kind[p - st[a]] == DOMAIN && kind[p + st[a]] == DOMAIN)
        };
        let kappa = |p: usize| -> f64 {
            (0..3)
                .map(|a| (unit(p + st[a], a) - unit(p - st[a], a)) / (2.0 * sp[a]))
                .sum::<f64>()
                * 0.5
        };
        let voxel_mm = sp.iter().copied().fold(0.0, f64::max);
        points
            .iter()
            .enumerate()
            .map(|(i, &p)| {
                let (idx, w) = self.stencil(p).map_err(|r| Self::outside(i, p, r))?;
                // N(x) from the domain nodes of the stencil.
                let mut n = [0.0; 3];
                for (a, na) in n.iter_mut().enumerate() {
                    *na = self
                        .domain_interp(&idx, &w, |q| grad(q)[a])
                        .ok_or_else(|| self.not_sampled(i, p, None))?;
                }
                let m = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if m.is_nan() || m <= 0.0 {
                    return Err(Self::outside(i, p, "the gradient of h vanishes there"));
                }
                let q0 = self
                    .grid
                    .to_index(p)
                    .ok_or_else(|| Self::outside(i, p, "singular grid"))?;
                // Nearer offsets where the full one finds no clean stencil
                // (a flat cap where the organ is cut by the image border),
                // NaN where none does: an optional column must not fail a frame.
                for voxels in [CURVATURE_OFFSET_VOXELS, 2.0, 1.0] {
                    let delta_mm = voxels * voxel_mm;
                    let q =
                        q0 + Vec3::new(n[0] / sp[0], n[1] / sp[1], n[2] / sp[2]) * (delta_mm / m);
                    let Ok((idx, w)) = self.stencil_index(q) else {
                        continue;
                    };
                    let (mut s, mut ws) = (0.0, 0.0);
                    for c in 0..8 {
                        if clean(idx[c]) {
                            s += w[c] * kappa(idx[c]);
                            ws += w[c];
                        }
                    }
                    if ws > 1e-9 {
                        let kq = s / ws;
                        // Parallel-surface transport back to x; the guard only matters
                        // for radii of curvature below ~delta (below the voxel scale).
                        return Ok(kq / (1.0 - delta_mm * kq).max(0.1));
                    }
                }
                Ok(f64::NAN)
            })
            .collect()
    }
}

/// Offset (voxels, along N) at which [`GeodesicField::implicit_curvature`]
/// evaluates the curvature of the isosurfaces, clear of the staircase S_e.
/// Measured (1 mm voxels): 2 gives a mean error of 7 % on a 30 mm ball, 3
/// gives 3.9 % (16 mm ball: 4.0 %) with a Pearson correlation of 0.949 with
/// the closed form on a (34, 24, 17) mm ellipsoid; 5 gives 2.4 % on the ball,
/// but concave detail is smoothed away (a 0.3 r dent reads convex from 4 on).
const CURVATURE_OFFSET_VOXELS: f64 = 3.0;
