//! `organflow mesh` (issue #3): the pure quad surface mesh of one mask.

use crate::mesh::{
    marching_cubes, quad_remesh_surface, write_mesh, MeshReport, RemeshConfig, SurfaceDistance,
};
use crate::volume::{read_mask, MaskConfig};
use anyhow::{bail, Context};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `organflow mesh`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Organ mask (NIfTI-1 `.nii` or `.nii.gz`; binary, labelled or
    /// probabilistic: thresholded, largest component kept, holes filled).
    pub mask: PathBuf,
    /// Target vertex count N (the result is within +-10 %).
    #[arg(long, default_value_t = 350, allow_negative_numbers = true)]
    pub vertices: usize,
    /// Output mesh: `.vtk` (legacy POLYDATA), `.obj` or `.ply`; VTK and PLY
    /// are binary (PLY little-endian) unless `--ascii`.
    #[arg(long)]
    pub out: PathBuf,
    /// Write the quality report (JSON) here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Write VTK or PLY as ASCII instead of binary (OBJ is always text).
    #[arg(long)]
    pub ascii: bool,
}

/// Runs `organflow mesh`.
pub fn run(args: Args) -> anyhow::Result<()> {
    // Checked before any input is read, as every command's options are.
    crate::mesh::check_vertices("--vertices", args.vertices)?;
    // Fail on unusable outputs before the work.
    match args
        .out
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .as_deref()
    {
        Some("vtk" | "obj" | "ply") => {}
        _ => bail!(
            "--out {}: unknown mesh format (use .vtk, .obj or .ply)",
            args.out.display()
        ),
    }
    super::check_output_file("--out", &args.out, &[&args.mask])?;
    if let Some(r) = &args.report {
        super::check_output_file("--report", r, &[&args.mask])?;
        super::ensure_distinct_outputs(&[("--out", &args.out), ("--report", r)])?;
    }
    let mask = read_mask(&args.mask, &MaskConfig::default())?;
    let cfg = RemeshConfig {
        vertices: args.vertices,
        ..RemeshConfig::default()
    };
    let t = Instant::now();
    let dense = marching_cubes(&mask);
    let quad = quad_remesh_surface(&mask, &dense, &cfg)
        .with_context(|| format!("{}: cannot quad mesh", args.mask.display()))?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    write_mesh(&args.out, &quad, &[], !args.ascii)?;
    let report = MeshReport::measure(&quad, &dense, &SurfaceDistance::new(&dense), ms);
    let json = serde_json::to_string_pretty(&report)?;
    if let Some(r) = &args.report {
        std::fs::write(r, format!("{json}\n"))
            .with_context(|| format!("cannot write the report {}", r.display()))?;
    }
    eprintln!(
        "{}: {} vertices, {} quads, valence4 {:.3}, edge_cv {:.3}, {:.0} ms -> {}",
        args.mask.display(),
        report.vertices,
        report.faces,
        report.valence4,
        report.edge_cv,
        report.ms,
        args.out.display()
    );
    Ok(())
}
