//! `organflow track` (issue #4): one frame pair, quad mesh -> next mask.

use crate::mesh::{marching_cubes, read_mesh, write_mesh, SurfaceDistance};
use crate::stream::peak_rss_mb;
use crate::track::{Attachment, Target, TrackConfig, Tracker};
use crate::volume::{read_mask, MaskConfig};
use crate::Vec3;
use anyhow::{bail, Context};
use std::path::{Path, PathBuf};

/// Data attachment choice on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum AttachmentArg {
    /// Area-weighted point-cloud kernel distance (default).
    Pointcloud,
    /// Varifold (positions, normals, areas).
    Varifold,
}

/// Arguments of `organflow track`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Source quad mesh M_t (.vtk, .obj or .ply).
    pub source: PathBuf,
    /// Target mask of the next frame (.nii or .nii.gz); its marching-cubes
    /// surface is the target.
    #[arg(required_unless_present = "target_points")]
    pub target: Option<PathBuf>,
    /// Target points instead of a mask: CSV lines `x,y,z[,area_mm2]` (world
    /// mm); without areas every point weighs the same (biased, see README).
    #[arg(long, conflicts_with = "target")]
    pub target_points: Option<PathBuf>,
    /// Output mesh (same connectivity as the source; format by extension).
    #[arg(long)]
    pub out: PathBuf,
    /// Write a JSON report here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Deformation kernel width sigma, mm.
    #[arg(long, default_value_t = 8.0)]
    pub kernel_width: f64,
    /// Attachment kernel width, mm.
    #[arg(long, default_value_t = 8.0)]
    pub attachment_width: f64,
    /// Noise standard deviation of the data term.
    #[arg(long, default_value_t = 1e-4)]
    pub noise: f64,
    /// Time points of the RK2 shooting.
    #[arg(long, default_value_t = 15)]
    pub timepoints: usize,
    /// Maximum L-BFGS iterations.
    #[arg(long, default_value_t = 100)]
    pub max_iter: usize,
    /// Data attachment.
    #[arg(long, value_enum, default_value = "pointcloud")]
    pub attachment: AttachmentArg,
    /// Tracking fails (no output mesh, non-zero exit, the report says why)
    /// when the tracked vertices end farther than this from the target on
    /// average, mm (the stream's `runtime.max_track_dist_mm`).
    #[arg(long, default_value_t = 3.0)]
    pub max_dist: f64,
}

/// Reads `x,y,z[,area]` lines (a non-numeric first line is a header).
fn read_points(path: &Path) -> anyhow::Result<(Vec<Vec3>, Option<Vec<f64>>)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let (mut pts, mut areas) = (Vec::new(), Vec::new());
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let vals: Result<Vec<f64>, _> = line
            .split([',', ' ', '\t', ';'])
            .filter(|s| !s.is_empty())
            .map(str::parse::<f64>)
            .collect();
        let vals = match vals {
            Ok(v) => v,
            Err(_) if pts.is_empty() && i == 0 => continue, // header
            Err(e) => bail!("{}:{}: {e}", path.display(), i + 1),
        };
        match vals.len() {
            3 | 4 => {
                pts.push(Vec3::new(vals[0], vals[1], vals[2]));
                if vals.len() == 4 {
                    areas.push(vals[3]);
                }
            }
            n => bail!(
                "{}:{}: expected 3 or 4 numbers, got {n}",
                path.display(),
                i + 1
            ),
        }
    }
    if !areas.is_empty() && areas.len() != pts.len() {
        bail!(
            "{}: some lines have an area column and some do not",
            path.display()
        );
    }
    Ok((pts, (!areas.is_empty()).then_some(areas)))
}

/// Runs `organflow track`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = TrackConfig {
        kernel_width: args.kernel_width,
        attachment_width: args.attachment_width,
        noise_std: args.noise,
        timepoints: args.timepoints,
        max_iter: args.max_iter,
        attachment: match args.attachment {
            AttachmentArg::Pointcloud => Attachment::PointCloud,
            AttachmentArg::Varifold => Attachment::Varifold,
        },
        ..Default::default()
    };
    let source = read_mesh(&args.source)
        .and_then(|m| m.to_quad_mesh())
        .with_context(|| format!("source mesh {}", args.source.display()))?;
    // The target and what the report measures distances against.
    enum Truth {
        Surface(SurfaceDistance),
        Points(Vec<Vec3>),
    }
    let (target, truth) = match (&args.target, &args.target_points) {
        (Some(path), _) => {
            let mask = read_mask(path, &MaskConfig::default())
                .with_context(|| format!("target mask {}", path.display()))?;
            let surface = marching_cubes(&mask);
            let target = Target::from_surface(&surface, &cfg)
                .with_context(|| format!("target surface of {}", path.display()))?;
            (target, Truth::Surface(SurfaceDistance::new(&surface)))
        }
        (None, Some(path)) => {
            let (pts, areas) = read_points(path)?;
            // Without areas every point weighs the same: the source's area
            // over the point count, so that both measures have the same mass.
            let areas = areas.unwrap_or_else(|| {
                tracing::warn!(
                    "{}: no area column; every point weighs the same (the 1/N measure, biased \
                     when the sampling density varies)",
                    path.display()
                );
                let each = source.triangulate().area() / pts.len().max(1) as f64;
                vec![each; pts.len()]
            });
            let target = Target::from_points(&pts, Some(&areas), &cfg)
                .with_context(|| format!("target points {}", path.display()))?;
            (target, Truth::Points(pts))
        }
        (None, None) => bail!("give a target mask or --target-points"),
    };
    let mut tracker = Tracker::new(cfg)?;
    let r = match tracker.track(&source, &target) {
        Ok(r) => r,
        Err(e) => {
            if let Some(path) = &args.report {
                let report = serde_json::json!({ "ok": false, "failure": e.to_string() });
                std::fs::write(path, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            return Err(e.into());
        }
    };
    let dist: Vec<f64> = r
        .mesh
        .positions
        .iter()
        .map(|&p| match &truth {
            Truth::Surface(sd) => sd.distance(p),
            Truth::Points(pts) => pts
                .iter()
                .map(|q| (q - p).norm_squared())
                .fold(f64::INFINITY, f64::min)
                .sqrt(),
        })
        .collect();
    let mean = dist.iter().sum::<f64>() / dist.len().max(1) as f64;
    let max = dist.iter().cloned().fold(0.0, f64::max);
    // Far from the target after the optimiser stopped: the prior cannot reach
    // it (shapes too far apart); a tangled mesh must not pass for a result.
    let failure = (!(mean <= args.max_dist)).then(|| {
        format!(
            "tracking failed: the tracked vertices end {mean:.2} mm from the target on average \
             (limit --max-dist {} mm) after {} iterations (stop: {}), {} flipped faces; source \
             and target are too far apart for the deformation (kernel width {} mm): align \
             them first or widen --kernel-width",
            args.max_dist, r.iterations, r.stop, r.flipped_faces, args.kernel_width
        )
    });
    if failure.is_none() {
        write_mesh(&args.out, &r.mesh, &[], true)
            .with_context(|| format!("writing {}", args.out.display()))?;
    }
    if r.flipped_faces > 0 {
        tracing::warn!(
            "{} faces of the tracked mesh flipped orientation",
            r.flipped_faces
        );
    }
    tracing::info!(
        "tracked {} vertices: {} iterations, {:.1} ms, mean distance {mean:.3} mm (max {max:.3})",
        r.mesh.positions.len(),
        r.iterations,
        r.ms
    );
    if let Some(path) = &args.report {
        let report = serde_json::json!({
            "iterations": r.iterations,
            "evaluations": r.evaluations,
            "cost": { "data": r.cost_data, "regularity": r.cost_reg },
            "mean_dist_mm": mean,
            "max_dist_mm": max,
            "distance_to": match truth { Truth::Surface(_) => "surface", Truth::Points(_) => "points" },
            "control_points": r.control_points,
            "ms": r.ms,
            "peak_mem_mb": peak_rss_mb(),
            "stop": r.stop,
            "flipped_faces": r.flipped_faces,
            "ok": failure.is_none(),
            "failure": failure,
        });
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    match failure {
        Some(f) => bail!("{f}"),
        None => Ok(()),
    }
}
