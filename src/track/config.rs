//! Tracking parameters (defaults = the paper's Deformetrica settings).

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
    /// source vertex (a documented approximation; `None` keeps the full grid,
    /// as the paper). Default 1.0: on the 386-vertex bladder 504 -> 312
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

    /// Checks that every parameter is usable.
    pub fn validate(&self) -> Result<(), super::TrackError> {
        let bad = |m: &str| Err(super::TrackError::Config(m.to_string()));
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if !pos(self.kernel_width) {
            return bad("kernel_width must be a positive number of mm");
        }
        if !pos(self.attachment_width) {
            return bad("attachment_width must be a positive number of mm");
        }
        if !pos(self.noise_std) {
            return bad("noise_std must be positive");
        }
        if self.timepoints < 2 {
            return bad("timepoints must be at least 2");
        }
        if self.prune_factor.is_some_and(|f| !pos(f)) {
            return bad("prune_factor must be a positive number of kernel widths");
        }
        if self.control_spacing.is_some_and(|s| !pos(s)) {
            return bad("control_spacing must be positive");
        }
        if self
            .field_spacing
            .is_some_and(|s| !pos(s) || s > 0.5 * self.attachment_width)
        {
            return bad("field_spacing must be positive and at most attachment_width / 2");
        }
        if !(self.control_margin.is_finite() && self.control_margin >= 0.0) {
            return bad("control_margin must be >= 0");
        }
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return bad("tolerance must be >= 0");
        }
        if !(self.step_tolerance_mm.is_finite() && self.step_tolerance_mm >= 0.0) {
            return bad("step_tolerance_mm must be >= 0");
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
