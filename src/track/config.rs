//! Tracking parameters (defaults = the paper's Deformetrica settings).

use crate::bounds::{self, BadValue};
use serde::{Deserialize, Serialize};

/// Data attachment between the moved quad mesh and the next frame's surface.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Attachment {
    /// Kernel distance between area-weighted surface measures (quad face
    /// centres weighted by face area; target triangle centres by triangle area).
    PointCloud,
    /// Varifold distance (face centres, unit normals, areas) with the
    /// Gaussian spatial kernel times the normal kernel (u . u')^2.
    Varifold,
}

/// Parameters of frame-to-frame control-point LDDMM tracking (METHOD.md §2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackConfig {
    /// Deformation kernel width sigma in K(x, y) = exp(-|x - y|^2 / sigma^2), mm (paper: 8).
    /// It sets the prior on tangential motion, which the surface attachment
    /// cannot see: on a known (1.08, 0.96, 0.97) scaling the vertices end
    /// 1.05 mm from their true positions at 8 mm and 0.52 mm at 16 mm (both
    /// 0.02 mm from the surface).
    pub kernel_width: f64,
    /// Width of the Gaussian kernel of the data attachment, mm (paper: 8).
    pub attachment_width: f64,
    /// Noise standard deviation of the data term (paper: 1e-4). The cost is
    /// Deformetrica's: 1/2 d / noise^2 + 1/2 mu^T K mu, with d computed between
    /// measures normalised by the target's total area (total mass 1, the same
    /// scale as Deformetrica's 1/N weights).
    pub noise_std: f64,
    /// Time points of the RK2 geodesic shooting, ends included (paper: 15).
    pub timepoints: usize,
    /// Maximum optimiser iterations per frame pair (paper: 100).
    pub max_iter: usize,
    /// Data attachment.
    pub attachment: Attachment,
    /// Control-point grid spacing, mm; `None` = the kernel width (paper).
    pub control_spacing: Option<f64>,
    /// Margin added on each side of the source bounding box before laying the
    /// control-point grid, mm.
    pub control_margin: f64,
    /// Drop control points farther than this many kernel widths from every
    /// source vertex (a documented approximation; `None` or 0 keeps the full
    /// grid, as the paper: 0 is how a TOML file says so, where a missing key
    /// means the default). Default 1.0: on the 386-vertex bladder 504 -> 312
    /// points, evaluations 1.7x cheaper, and every accuracy figure unchanged
    /// within 0.002 mm (README).
    pub prune_factor: Option<f64>,
    /// Stop when an iteration lowers the cost by less than this fraction.
    pub tolerance: f64,
    /// Stop when a full quasi-Newton step moves the mesh vertices by less
    /// than this on average, mm (0 disables). The cost's floor (~35 at noise
    /// 1e-4, set by the discretisation) makes a relative-decrease rule alone
    /// run on for dozens of iterations that change the vertices by microns
    /// (tangential sliding the data term cannot see). Default 0.02 mm
    /// (1/50 voxel). On the simulated bladder at 8 frames/s (350 vertices,
    /// 32 chained frames) 0.005 mm took 5.2 iterations per frame for a mean
    /// vertex distance to the surface of 0.081 mm, 0.02 mm takes 1.7 for
    /// 0.089 mm (2.6x faster for 0.008 mm); self-registration 0.013 mm,
    /// scaling 0.028 mm to the surface, chained 0.026 mm (all bars 0.1-0.15).
    pub step_tolerance_mm: f64,
    /// Spacing of the grid onto which the target measure is blurred, mm
    /// (`None` = attachment_width / 8 = 1 mm: at w/4 the grid kernel's
    /// small shape error made self-registration slide vertices 0.14 mm
    /// instead of 0.05 mm).
    pub field_spacing: Option<f64>,
    /// Warm-start each frame from the previous frame's momenta.
    pub warm_start: bool,
}

/// Largest `timepoints`: the paper's 15 already land within 0.05 mm of 5
/// (README); each costs a kernel evaluation per iteration, and 10^9 asked for 216 GB.
pub const MAX_TIMEPOINTS: usize = 100;

/// Largest `max_iter`: 10x the paper's 100 (a frame pair converges in a few).
pub const MAX_ITER: usize = 1000;

/// Time points of [`TrackConfig::live`].
pub const LIVE_TIMEPOINTS: usize = 5;

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig {
            kernel_width: 8.0,
            attachment_width: 8.0,
            noise_std: 1e-4,
            timepoints: 15,
            max_iter: 100,
            attachment: Attachment::PointCloud,
            control_spacing: None,
            control_margin: 0.0,
            prune_factor: Some(1.0),
            tolerance: 1e-5,
            step_tolerance_mm: 0.02,
            field_spacing: None,
            warm_start: true,
        }
    }
}

/// Narrowest kernel width, mm: below a tenth of a millimetre (far below any
/// MRI voxel) a kernel resolves nothing of the mask.
pub const MIN_WIDTH_MM: f64 = 0.1;

/// Widest kernel width, mm: a metre is far beyond any organ (the bladder spans
/// ~70 mm); wider, the attachment grid cannot hold the surface.
pub const MAX_WIDTH_MM: f64 = 1000.0;

/// The range of a kernel width (`kernel_width`, `attachment_width`, and
/// the `--kernel-width` / `--attachment-width` flags).
pub fn check_width(key: &str, w: f64, what: &str) -> Result<(), BadValue> {
    use std::ops::Bound::Included;
    bounds::number(key, w, Included(MIN_WIDTH_MM), Included(MAX_WIDTH_MM), what)
}

/// Widest control margin in kernel widths: a control point 5 widths from the
/// mesh moves it by exp(-25) of its momentum, i.e. not at all.
pub const MAX_MARGIN_WIDTHS: f64 = 5.0;

impl TrackConfig {
    /// The live preset: the defaults with 5 time points instead of 15. Between
    /// neighbouring frames the geodesics are nearly straight, so RK2 over 4
    /// steps lands within 0.05 mm of 15 time points (measured: see the
    /// `live_preset_matches_the_default` test and README) at ~half the cost.
    pub fn live() -> TrackConfig {
        TrackConfig {
            timepoints: LIVE_TIMEPOINTS,
            ..Default::default()
        }
    }

    /// Checks every parameter (keys without the `track.` prefix).
    pub fn validate(&self) -> Result<(), BadValue> {
        use std::ops::Bound::{Excluded, Included};
        check_width(
            "kernel_width",
            self.kernel_width,
            "deformation kernel width, mm",
        )?;
        check_width(
            "attachment_width",
            self.attachment_width,
            "attachment kernel width, mm",
        )?;
        bounds::positive("noise_std", self.noise_std, "data-term noise")?;
        bounds::count(
            "timepoints",
            self.timepoints,
            2..=MAX_TIMEPOINTS,
            "time points of the shooting, ends included",
        )?;
        bounds::count(
            "max_iter",
            self.max_iter,
            1..=MAX_ITER,
            "optimiser iterations per frame pair",
        )?;
        if let Some(s) = self.control_spacing {
            bounds::positive("control_spacing", s, "control-point spacing, mm")?;
        }
        bounds::number(
            "control_margin",
            self.control_margin,
            Included(0.0),
            Included(MAX_MARGIN_WIDTHS * self.kernel_width),
            "mm, at most 5 kernel widths",
        )?;
        if let Some(f) = self.prune_factor.filter(|&f| f != 0.0) {
            // Every point lies within sqrt(3)/2 control spacings of a grid
            // node: a prune radius at least that keeps a control point near
            // every vertex (1e-300 kept none and "tracked" an unmoved mesh).
            let least = 0.5 * 3f64.sqrt() * self.spacing() / self.kernel_width;
            bounds::number(
                "prune_factor",
                f,
                Included(least),
                std::ops::Bound::Unbounded,
                "kernel widths, or 0 for the full grid; below sqrt(3)/2 control spacings no \
                 control point may be left",
            )?;
        }
        bounds::number(
            "tolerance",
            self.tolerance,
            Included(0.0),
            Excluded(1.0),
            "relative cost decrease at which the optimiser stops",
        )?;
        bounds::non_negative(
            "step_tolerance_mm",
            self.step_tolerance_mm,
            "mm; 0 disables",
        )?;
        if let Some(s) = self.field_spacing {
            // Coarser than w / 2 the grid no longer resolves the attachment kernel.
            bounds::number(
                "field_spacing",
                s,
                Excluded(0.0),
                Included(0.5 * self.attachment_width),
                "mm, at most attachment_width / 2",
            )?;
        }
        Ok(())
    }

    /// Control-point spacing actually used, mm.
    pub fn spacing(&self) -> f64 {
        self.control_spacing.unwrap_or(self.kernel_width)
    }

    /// Target field grid spacing actually used, mm.
    pub fn grid_spacing(&self) -> f64 {
        self.field_spacing.unwrap_or(0.125 * self.attachment_width)
    }
}
