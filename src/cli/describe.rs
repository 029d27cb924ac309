//! `organflow describe` (issue #5): per-vertex descriptors of one quad mesh,
//! optionally against a reference mesh and with the geodesic feature of the
//! frame's mask, written as CSV or as VTK point data.

use crate::describe::{DescribeConfig, DescriptorSolver, Descriptors};
use crate::geodesic::{compute_feature, GeodesicConfig};
use crate::mesh::io::write_vtk;
use crate::mesh::QuadMesh;
use crate::volume::{read_mask, MaskConfig};
use anyhow::{bail, Context};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Arguments of `organflow describe`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Pure quad mesh to describe (.vtk, .obj or .ply).
    pub mesh: PathBuf,
    /// Rest-shape mesh with the same connectivity (e.g. frame 0 of the same
    /// tracked sequence): adds the columns elongation and distortion_deg.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// The frame's organ mask (.nii or .nii.gz): adds geodesic_feature and
    /// implicit_curvature from its harmonic field.
    #[arg(long)]
    pub mask: Option<PathBuf>,
    /// Outer sphere radius R of the geodesic feature in mm (default 0.8 x the
    /// mask's pole-to-pole length). Needs --mask.
    #[arg(long, requires = "mask", allow_negative_numbers = true)]
    pub radius: Option<f64>,
    /// Output: .csv (header `x,y,z,<descriptors>`, one row per vertex) or .vtk
    /// (the mesh with every descriptor as point data).
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `organflow describe`.
pub fn run(args: Args) -> anyhow::Result<()> {
    // Check everything cheap before reading and solving.
    let vtk = match args.out.extension().and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("csv") => false,
        Some(e) if e.eq_ignore_ascii_case("vtk") => true,
        _ => bail!("--out {}: use a .csv or .vtk file name", args.out.display()),
    };
    // Checked now, as `--radius` (the solver's check, after the mesh and
    // mask were read, named the field `radius_mm`).
    let geodesic = GeodesicConfig {
        radius_mm: args.radius,
        ..GeodesicConfig::default()
    };
    geodesic
        .validate()
        .map_err(|e| e.for_option(&[("radius_mm", "--radius")]))?;
    let inputs: Vec<&Path> = std::iter::once(args.mesh.as_path())
        .chain(args.reference.as_deref())
        .chain(args.mask.as_deref())
        .collect();
    super::check_output_file("--out", &args.out, &inputs)?;
    let mesh = super::read_closed_quad_mesh(&args.mesh)?;
    let mut solver = DescriptorSolver::new(DescribeConfig::default());
    let reference = match &args.reference {
        Some(path) => {
            let r = super::read_closed_quad_mesh(path)?;
            let d = solver
                .compute(&r, None, None)
                .with_context(|| format!("reference {}", path.display()))?;
            warn_about(path, &d);
            Some(d)
        }
        None => None,
    };
    let field = match &args.mask {
        Some(path) => {
            // Its errors name the file.
            let mask = read_mask(path, &MaskConfig::default())?;
            let field = compute_feature(&mask, &geodesic)
                .with_context(|| format!("geodesic feature of {}", path.display()))?;
            Some(field)
        }
        None => None,
    };
    let d = solver
        .compute(&mesh, reference.as_ref(), field.as_ref())
        .with_context(|| match &args.reference {
            Some(r) => format!("describing {} against {}", args.mesh.display(), r.display()),
            None => format!("describing {}", args.mesh.display()),
        })?;
    warn_about(&args.mesh, &d);
    if let Some(k) = &d.implicit_curvature {
        let undefined = k.values.iter().filter(|v| v.is_nan()).count();
        if undefined > 0 {
            tracing::warn!(
                "{}: {undefined} vertex(es) have no implicit curvature (no clean stencil beyond \
                 them, e.g. where the organ is cut by the image border): written as NaN",
                args.mesh.display()
            );
        }
    }
    if vtk {
        write_vtk(&args.out, &mesh, &d.columns(), true)?;
    } else {
        write_csv(&args.out, &mesh, &d)?;
    }
    tracing::info!(
        "{}: {} vertices, {} columns -> {}",
        args.mesh.display(),
        mesh.positions.len(),
        d.columns().len() + 3,
        args.out.display()
    );
    Ok(())
}

/// One row per vertex: x,y,z then the descriptor columns (shortest
/// round-trip formatting, so values read back exactly).
fn write_csv(path: &Path, mesh: &QuadMesh, d: &Descriptors) -> anyhow::Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    let cols = d.columns();
    let write = |w: &mut std::io::BufWriter<std::fs::File>| -> std::io::Result<()> {
        write!(w, "x,y,z")?;
        for (name, _) in &cols {
            write!(w, ",{name}")?;
        }
        writeln!(w)?;
        for (v, p) in mesh.positions.iter().enumerate() {
            write!(w, "{},{},{}", p.x, p.y, p.z)?;
            for (_, values) in &cols {
                write!(w, ",{}", values[v])?;
            }
            writeln!(w)?;
        }
        w.flush()
    };
    write(&mut w).with_context(|| format!("writing {}", path.display()))
}

/// Warns of what makes some descriptors of a mesh (the described one or its
/// reference: the reference's once went unmentioned) meaningless: degenerate
/// faces, and flat surfaces (a sphere squashed to a disc was described with
/// exit 0 and no word).
fn warn_about(path: &std::path::Path, d: &Descriptors) {
    let faces = d.degenerate_faces;
    if faces > 0 {
        tracing::warn!(
            "{}: {faces} degenerate (zero-area) face(s) left out of the dihedral angles and \
             curvature",
            path.display()
        );
    }
    let flat = d.flat_components;
    if flat > 0 {
        tracing::warn!(
            "{}: {flat} surface(s) enclose no volume (flat and doubly covered, as a sphere \
             squashed to a disc): their curvature, dihedral angles and outward side mean nothing",
            path.display()
        );
    }
}
