//! `organflow feature` (issue #2): the geodesic shape feature of one mask,
//! sampled at surface points and written as CSV.

use super::points_csv::{read_points_csv, Header};
use crate::geodesic::{compute_feature, GeodesicConfig, GeodesicError, GeodesicField};
use crate::volume::{clean_mask, read_image, write_volume_coded, MaskConfig, SpaceCodes, Volume};
use crate::Vec3;
use anyhow::{bail, Context};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `organflow feature`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Organ mask (NIfTI-1 `.nii` or `.nii.gz`; binary, labelled or probabilistic).
    pub mask: PathBuf,
    /// Output CSV, header `x,y,z,h,L0,L1,G,feature`, one row per point (x, y, z,
    /// L0, L1, G in world mm; h and the feature R / G have no unit).
    #[arg(long)]
    pub out: PathBuf,
    /// Outer sphere radius R in mm (default 0.8 x the pole-to-pole length).
    #[arg(long, allow_negative_numbers = true)]
    pub radius: Option<f64>,
    /// Sphere centre X,Y,Z in world mm (default: the coordinate-wise median of the mask region).
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        value_name = "X,Y,Z"
    )]
    pub center: Option<Vec<f64>>,
    /// Sample at these world points (CSV whose header names the columns x,
    /// y, z, in any order, other columns ignored) instead of the
    /// vertices of the mask's marching-cubes surface (level 0.5).
    #[arg(long)]
    pub points: Option<PathBuf>,
    /// Relative residual tolerance of the Laplace solve (default 5e-5).
    #[arg(long)]
    pub tol: Option<f64>,
    /// Write h, L0, L1 and G as NIfTI (f32) on the solver grid into this
    /// directory; sform and qform both give the grid, with the mask's codes.
    #[arg(long)]
    pub save_fields: Option<PathBuf>,
    /// Print a one-line JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Runs `organflow feature`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let t_all = Instant::now();
    let inputs: Vec<&Path> = std::iter::once(args.mask.as_path())
        .chain(args.points.as_deref())
        .collect();
    super::check_output_file("--out", &args.out, &inputs)?;
    // All outputs before any work: a field file that is an input (a mask
    // named h.nii.gz in DIR was overwritten), DIR the --out path, or a DIR
    // that cannot be made (it failed after the solve and the CSV).
    if let Some(dir) = &args.save_fields {
        super::ensure_output_dir(dir)?;
        super::ensure_not_an_input("--save-fields", dir, &inputs)?;
        let files = field_files(dir);
        let mut outputs = vec![
            ("--out", args.out.as_path()),
            ("--save-fields", dir.as_path()),
        ];
        for f in &files {
            super::ensure_not_an_input("--save-fields", f, &inputs)?;
            outputs.push(("--save-fields", f.as_path()));
        }
        super::ensure_distinct_outputs(&outputs)?;
        std::fs::create_dir_all(dir).with_context(|| format!("--save-fields {}", dir.display()))?;
    }
    let mut cfg = GeodesicConfig {
        radius_mm: args.radius,
        ..GeodesicConfig::default()
    };
    if let Some(c) = &args.center {
        if c.len() != 3 || c.iter().any(|v| !v.is_finite()) {
            bail!("--center needs three finite numbers X,Y,Z");
        }
        cfg.centre_mm = Some([c[0], c[1], c[2]]);
    }
    if let Some(t) = args.tol {
        cfg.tolerance = t;
    }
    // Before any work, in the options' names (the solver's own check came
    // after the read and named `radius_mm`, `centre_mm`, `tolerance`).
    cfg.validate().map_err(|e| {
        e.for_option(&[
            ("radius_mm", "--radius"),
            ("centre_mm", "--center"),
            ("tolerance", "--tol"),
        ])
    })?;
    // Read the points first: a bad points file should fail before the solve.
    let points = match &args.points {
        Some(p) => Some(read_points_csv(p, Header::Required)?),
        None => None,
    };

    let t = Instant::now();
    let image = read_image(&args.mask)?;
    let read_ms = ms(t);
    let t = Instant::now();
    let mask = clean_mask(&image, &MaskConfig::default())
        .map_err(|e| anyhow::anyhow!("{}: {}", args.mask.display(), strip_name(&e.to_string())))?;
    let cleanup_ms = ms(t);

    // One solve: the one-shot function hands over the solver's own arrays
    // (h, and L0 in the CG direction's buffer) instead of fresh copies.
    let field = compute_feature(&mask, &cfg)
        .map_err(|e| anyhow::anyhow!("{}: {}", args.mask.display(), strip_name(&e.to_string())))?;

    let t = Instant::now();
    let (points, lines) = match points {
        Some(p) => (p.points, Some(p.lines)),
        None => (crate::mesh::marching_cubes(&mask).positions, None),
    };
    let default_points = lines.is_none();
    let samples = field.sample(&points).map_err(|e| {
        match (&args.points, &lines, &e) {
            // The error counts points from 0; the file's line is what a user finds.
            (Some(p), Some(lines), GeodesicError::PointOutside { index, .. }) => {
                let line = lines.get(*index).copied().unwrap_or_default();
                anyhow::anyhow!("{} line {line}: {e}", p.display())
            }
            (Some(p), ..) => anyhow::anyhow!("{}: {e}", p.display()),
            // The default points are the mask's own surface.
            (None, ..) => anyhow::anyhow!("{}: {e}", args.mask.display()),
        }
    })?;
    let sampling_ms = ms(t);

    let t = Instant::now();
    write_csv(&args.out, &points, &samples)?;
    if let Some(dir) = &args.save_fields {
        save_fields(
            dir,
            &field,
            image.space_codes.derived(),
            image.qform_of(&field.grid),
        )?;
    }
    let write_ms = ms(t);

    let s = &field.stats;
    tracing::info!(
        "R = {:.2} mm, grid {:?}, {} domain voxels, {} CG/V-cycles (+{} on the coarse grid), residual {:.2e}, {} points",
        field.radius_mm,
        field.grid.dims,
        s.domain_voxels,
        s.cycles,
        s.coarse_cycles,
        s.residual,
        points.len()
    );
    if args.json {
        let summary = serde_json::json!({
            "radius_mm": field.radius_mm,
            "center_mm": [field.centre.x, field.centre.y, field.centre.z],
            "grid": field.grid.dims,
            "domain_voxels": s.domain_voxels,
            "cycles": s.cycles,
            "coarse_cycles": s.coarse_cycles,
            "residual": s.residual,
            "upwind_dropped": s.upwind_dropped,
            "points": points.len(),
            "points_source": if default_points { "marching_cubes" } else { "file" },
            "ms": {
                "read": read_ms,
                "cleanup": cleanup_ms,
                "erosion": s.ms.erosion,
                "pca": s.ms.pca,
                "setup": s.ms.setup,
                "laplace": s.ms.laplace,
                "normals": s.ms.normals,
                "lengths": s.ms.lengths,
                "output": s.ms.output,
                "sampling": sampling_ms,
                "write": write_ms,
            },
            "total_ms": ms(t_all),
        });
        println!("{summary}");
    }
    Ok(())
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Library errors about an unnamed mask start with "mask: "; the CLI names the file instead.
fn strip_name(msg: &str) -> &str {
    msg.strip_prefix("mask: ").unwrap_or(msg)
}

fn write_csv(
    path: &Path,
    points: &[Vec3],
    samples: &[crate::geodesic::FeatureSample],
) -> anyhow::Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("{}", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    let io = |e| anyhow::anyhow!("{}: {e}", path.display());
    writeln!(w, "x,y,z,h,L0,L1,G,feature").map_err(io)?;
    for (p, s) in points.iter().zip(samples) {
        writeln!(
            w,
            "{},{},{},{},{},{},{},{}",
            p.x, p.y, p.z, s.h, s.l0, s.l1, s.g, s.feature
        )
        .map_err(io)?;
    }
    w.flush().map_err(io)?;
    Ok(())
}

/// h, L0, L1, G as f32 NIfTI on the solver grid (its affine overlays the
/// mask), sform and qform declaring the mask's frame (`codes`); `qform` is
/// where the mask's own qform places the solver grid, when it differs from
/// the sform (so that the fields overlay the mask in either reading).
/// The files `--save-fields DIR` writes: h, L0, L1 and G (in this order).
fn field_files(dir: &Path) -> [std::path::PathBuf; 4] {
    ["h", "L0", "L1", "G"].map(|name| dir.join(format!("{name}.nii.gz")))
}

fn save_fields(
    dir: &Path,
    field: &GeodesicField,
    codes: SpaceCodes,
    qform: Option<nalgebra::Matrix4<f64>>,
) -> anyhow::Result<()> {
    let g = &field.l0 + &field.l1;
    for (path, data) in field_files(dir)
        .iter()
        .zip([&field.h, &field.l0, &field.l1, &g])
    {
        let v = Volume {
            grid: field.grid.clone(),
            data: data.mapv(|x| x as f32),
        };
        write_volume_coded(path, &v, codes, qform.as_ref())?;
    }
    Ok(())
}
