//! `organflow track` (issue #4): one frame pair, quad mesh -> next mask.

use super::points_csv::{read_points_csv, Header, PointsCsv, AREA_COLUMN};
use crate::bounds::show;
use crate::mesh::{marching_cubes, write_mesh, QuadMesh, SurfaceDistance};
use crate::stream::peak_rss_mb;
use crate::track::{point_areas, Attachment, Target, TrackConfig, Tracker};
use crate::volume::{read_mask, MaskConfig};
use crate::Vec3;
use anyhow::{bail, Context};
use std::path::PathBuf;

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
    /// Target points instead of a mask (world mm): a CSV whose header names
    /// the columns x, y, z and optionally area_mm2 (any order, others
    /// ignored), or headerless lines `x,y,z[,area_mm2]`; without areas each
    /// point's area is estimated from the local point density.
    #[arg(long, conflicts_with = "target")]
    pub target_points: Option<PathBuf>,
    /// Output mesh (same connectivity as the source; format by extension).
    #[arg(long)]
    pub out: PathBuf,
    /// Write a JSON report here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Deformation kernel width sigma, mm.
    #[arg(long, default_value_t = 8.0, allow_negative_numbers = true)]
    pub kernel_width: f64,
    /// Attachment kernel width, mm.
    #[arg(long, default_value_t = 8.0, allow_negative_numbers = true)]
    pub attachment_width: f64,
    /// Noise standard deviation of the data term.
    #[arg(long, default_value_t = 1e-4, allow_negative_numbers = true)]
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
    /// average (point targets: the points from the tracked mesh), mm (the
    /// stream's `runtime.max_track_dist_mm`).
    #[arg(long, default_value_t = 3.0, allow_negative_numbers = true)]
    pub max_dist: f64,
}

/// The tracker configuration of the options, checked before any file is
/// read; a refused value is named as its option (`--max-iter 0`: the
/// library's check names the config field `max_iter`).
fn tracker_config(args: &Args) -> anyhow::Result<TrackConfig> {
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
    cfg.validate().map_err(|e| {
        e.for_option(&[
            ("kernel_width", "--kernel-width"),
            ("attachment_width", "--attachment-width"),
            ("noise_std", "--noise"),
            ("timepoints", "--timepoints"),
            ("max_iter", "--max-iter"),
        ])
    })?;
    crate::bounds::positive(
        "--max-dist",
        args.max_dist,
        "mean tracked-vertex distance to the target, mm",
    )?;
    Ok(cfg)
}

/// What the report measures distances against.
enum Truth {
    /// The target mask's dense surface.
    Surface(SurfaceDistance),
    /// Target points and their areas.
    Points(Vec<Vec3>, Vec<f64>),
}

impl Truth {
    /// Mean and max distance of `mesh` to the target, mm. Mask targets: the
    /// mesh's vertices to the dense surface. Point targets: each point to
    /// the mesh (area-weighted mean), which, unlike the distance to the
    /// nearest point, does not grow with the point spacing.
    fn distances(&self, mesh: &QuadMesh) -> (f64, f64) {
        let (d, w): (Vec<f64>, Option<&[f64]>) = match self {
            Truth::Surface(sd) => (
                mesh.positions.iter().map(|&p| sd.distance(p)).collect(),
                None,
            ),
            Truth::Points(pts, areas) => {
                let sd = SurfaceDistance::new(&mesh.triangulate());
                (pts.iter().map(|&p| sd.distance(p)).collect(), Some(areas))
            }
        };
        let mean = match w {
            Some(a) => d.iter().zip(a).map(|(d, a)| d * a).sum::<f64>() / a.iter().sum::<f64>(),
            None => d.iter().sum::<f64>() / d.len().max(1) as f64,
        };
        (mean, d.iter().cloned().fold(0.0, f64::max))
    }
}

/// Factor between a points file's areas and the areas its point spacing
/// gives beyond which the areas are taken to be in other units.
const AREA_UNITS_RATIO: f64 = 10.0;

/// Edge-length ratio (tracked / source) beyond which the report warns of a
/// strained mesh.
const MAX_EDGE_RATIO: f64 = 1.5;

/// Smallest and largest ratio of an edge's length in `moved` to its length in
/// `source` (same connectivity); source edges of zero length are skipped.
fn edge_ratios(source: &QuadMesh, moved: &QuadMesh) -> (f64, f64) {
    let len =
        |m: &QuadMesh, [a, b]: [u32; 2]| (m.positions[a as usize] - m.positions[b as usize]).norm();
    source
        .topology()
        .edges()
        .into_iter()
        .filter(|&e| len(source, e) > 0.0)
        .map(|e| len(moved, e) / len(source, e))
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), r| {
            (lo.min(r), hi.max(r))
        })
}

/// Runs `organflow track`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = tracker_config(&args)?;
    // The outputs are checked before the work (a --report in a missing
    // directory failed after the mesh was written).
    let inputs: Vec<&std::path::Path> = std::iter::once(args.source.as_path())
        .chain(args.target.as_deref())
        .chain(args.target_points.as_deref())
        .collect();
    super::check_output_file("--out", &args.out, &inputs)?;
    if let Some(r) = &args.report {
        super::check_output_file("--report", r, &inputs)?;
        super::ensure_distinct_outputs(&[("--out", &args.out), ("--report", r)])?;
    }
    // As describe reads it: a mesh with a hole or a flipped face is refused.
    let source = super::read_closed_quad_mesh(&args.source).context("source mesh")?;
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
            let PointsCsv { points, areas, .. } = read_points_csv(path, Header::Optional)?;
            let areas = match areas {
                // Negative or non-finite areas get the tracker's own message.
                Some(a) if a.iter().all(|&x| x.is_finite() && x >= 0.0) => {
                    // Relative weights (summing to 1) or cm^2 passed the
                    // reader but read as an organ 1000x too small.
                    let given: f64 = a.iter().sum();
                    let spacing: f64 = point_areas(&points)
                        .with_context(|| format!("target points {}", path.display()))?
                        .iter()
                        .sum();
                    let ratio = given / spacing;
                    if !(ratio > 1.0 / AREA_UNITS_RATIO && ratio < AREA_UNITS_RATIO) {
                        bail!(
                            "{}: the {AREA_COLUMN} column sums to {given:.3e} mm^2, but the \
                             points' spacing gives about {spacing:.0} mm^2: point areas in \
                             mm^2 expected (not relative weights or cm^2); without the \
                             column the areas are estimated from the spacing",
                            path.display()
                        );
                    }
                    a
                }
                Some(a) => a,
                None => {
                    // Equal 1/N weights are biased by the sampling density (METHOD.md §2).
                    let a = point_areas(&points)
                        .with_context(|| format!("target points {}", path.display()))?;
                    tracing::info!(
                        "{}: no {AREA_COLUMN} column; areas estimated from the local point \
                         density: {:.0} mm^2 in all (source mesh {:.0} mm^2)",
                        path.display(),
                        a.iter().sum::<f64>(),
                        source.triangulate().area()
                    );
                    a
                }
            };
            let target = Target::from_points(&points, Some(&areas), &cfg)
                .with_context(|| format!("target points {}", path.display()))?;
            (target, Truth::Points(points, areas))
        }
        (None, None) => bail!("give a target mask or --target-points"),
    };
    let mut tracker = Tracker::new(cfg)?;
    let r = match tracker.track(&source, &target) {
        Ok(r) => r,
        Err(e) => {
            // The tracker's errors ("too far apart", "3x the source's area",
            // "source mesh is empty") know no file names.
            let target_file = args.target.as_ref().or(args.target_points.as_ref());
            let e = anyhow::Error::new(e).context(format!(
                "tracking {} onto {}",
                args.source.display(),
                target_file.map_or(String::new(), |p| p.display().to_string())
            ));
            if let Some(path) = &args.report {
                let report = serde_json::json!({ "ok": false, "failure": format!("{e:#}") });
                std::fs::write(path, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            return Err(e);
        }
    };
    let (mean, max) = truth.distances(&r.mesh);
    let what = match truth {
        Truth::Surface(_) => "tracked vertices end",
        Truth::Points(..) => "target points lie",
    };
    let mut problems = Vec::new();
    // Far from the target after the optimiser stopped: the prior cannot reach
    // it (shapes too far apart).
    if !(mean <= args.max_dist) {
        problems.push(format!(
            "the {what} {mean:.2} mm from the {} on average (limit --max-dist {} mm): source \
             and target are too far apart for the deformation (kernel width {} mm): align them \
             first or widen --kernel-width",
            if what.starts_with("target") {
                "tracked mesh"
            } else {
                "target"
            },
            show(args.max_dist),
            show(args.kernel_width)
        ));
    }
    // A folded mesh is no correspondence, however close it lies to the target.
    if r.flipped_faces > 0 {
        problems.push(format!(
            "{} faces of the tracked mesh flipped orientation (the mesh folded: check the \
             target's point areas; a sparse target is over-fitted at the paper's --noise 1e-4, \
             a larger --noise (1e-3) or a wider --kernel-width regularises it; or track \
             smaller steps)",
            r.flipped_faces
        ));
    }
    let failure = (!problems.is_empty()).then(|| {
        format!(
            "tracking failed after {} iterations (stop: {}): {}",
            r.iterations,
            r.stop,
            problems.join("; ")
        )
    });
    let mut warnings = Vec::new();
    if r.stop == "max_iter" {
        warnings.push(format!(
            "the optimiser stopped at --max-iter {} before converging",
            args.max_iter
        ));
    }
    // The distance cannot see a slide along the surface; a strained mesh
    // shows it (rigid shifts of 10-20 mm came out as "ok" meshes with edge
    // ratios 0.35-1.94 where a shift keeps 1, and so did a varifold fit
    // that moved a mesh 3.2 mm on its own mask; breathing frames stay
    // within a few tens of percent).
    let (shrunk, stretched) = edge_ratios(&source, &r.mesh);
    if stretched > MAX_EDGE_RATIO || shrunk < 1.0 / MAX_EDGE_RATIO {
        warnings.push(format!(
            "edges of the tracked mesh changed length by x{shrunk:.2} to x{stretched:.2}: \
             strained by a slide along the surface (which a surface distance cannot see: a \
             rigid motion of several mm is best removed before tracking, or a wider \
             --kernel-width used) or by a large change of size"
        ));
    }
    for w in &warnings {
        tracing::warn!("{w}");
    }
    if failure.is_none() {
        write_mesh(&args.out, &r.mesh, &[], true)
            .with_context(|| format!("writing {}", args.out.display()))?;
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
            "distance_to": match truth {
                Truth::Surface(_) => "surface",
                Truth::Points(..) => "points_to_mesh",
            },
            "control_points": r.control_points,
            "ms": r.ms,
            "peak_mem_mb": peak_rss_mb(),
            "stop": r.stop,
            "flipped_faces": r.flipped_faces,
            "ok": failure.is_none(),
            "failure": failure,
            "warnings": warnings,
        });
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    match failure {
        Some(f) => bail!("{f}"),
        None => Ok(()),
    }
}
