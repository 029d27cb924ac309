//! Command-line interface: one file per subcommand, each with its clap `Args`
//! and a `run` that wires library calls together (errors via `anyhow`).

pub mod bench;
pub mod compare;
pub mod demo;
pub mod describe;
pub mod feature;
pub mod mesh;
pub mod points_csv;
pub mod replay;
pub mod serve;
pub mod simulate;
pub mod track;
pub mod watch;

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// organflow: surface motion of a soft organ from dynamic MRI masks.
#[derive(Debug, Parser)]
#[command(name = "organflow", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Geodesic shape feature of one mask (Laplace + correspondence lengths).
    Feature(feature::Args),
    /// Pure quad surface mesh of a mask.
    Mesh(mesh::Args),
    /// Track a quad mesh onto the next frame by control-point LDDMM.
    Track(track::Args),
    /// Per-vertex shape descriptors of a quad mesh.
    Describe(describe::Args),
    /// Write a simulated breathing sequence with its ground truth.
    Simulate(simulate::Args),
    /// Simulate a sequence in memory and stream it through the full pipeline.
    Demo(demo::Args),
    /// Run the pipeline over recorded frames.
    Replay(replay::Args),
    /// Run the pipeline on frames as they appear in a directory.
    Watch(watch::Args),
    /// Measure pipeline throughput and latency on a simulated sequence.
    Bench(bench::Args),
    /// Serve the MRD (ISMRMRD) streaming protocol.
    Serve(serve::Args),
    /// Compare subjects' runs (depth matrices, spherical maps).
    Compare(compare::Args),
}

/// Runs one parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Feature(a) => feature::run(a),
        Command::Mesh(a) => mesh::run(a),
        Command::Track(a) => track::run(a),
        Command::Describe(a) => describe::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Replay(a) => replay::run(a),
        Command::Watch(a) => watch::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Compare(a) => compare::run(a),
    }
}

/// Entry point of the binary: logging (`RUST_LOG`, default `info`) to stderr,
/// then the command; errors are printed with their causes, exit code 1.
pub fn main() -> ExitCode {
    keep_freed_memory();
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The simulator of `cfg`; a refused parameter is named as the option that
/// gives it (`--frames 0: ...`: the library names the field, `frames`), and
/// the breathing frequency as `breath` (`demo` has no `--breath-hz`).
pub(crate) fn simulator(
    cfg: crate::simulate::SimConfig,
    breath: &str,
) -> anyhow::Result<crate::simulate::Simulator> {
    use crate::simulate::{too_few_frames_per_breath, SimError, Simulator};
    Simulator::new(cfg).map_err(|e| match e {
        SimError::Range(e) => e
            .for_option(&[
                ("fps", "--fps"),
                ("breath_hz", "--breath-hz"),
                ("depth", "--depth"),
                ("jitter", "--jitter"),
                ("noise", "--noise"),
                ("spacing", "--spacing"),
                ("frames", "--frames"),
                ("cycles", "--cycles"),
            ])
            .into(),
        SimError::TooFewFramesPerBreath { fps, breath_hz } => {
            anyhow::anyhow!(too_few_frames_per_breath(fps, breath_hz, breath))
        }
        // Every field is an option of the same name but `regions`.
        SimError::Parameter { name, reason } if name != "regions" => {
            anyhow::anyhow!("invalid --{name}: {reason}")
        }
        e => e.into(),
    })
}

/// Longest timeout, s: a day; no scan session waits longer for a frame.
pub const MAX_TIMEOUT_S: f64 = 86_400.0;

/// A timeout given as `option`: a positive number of seconds, at most
/// [`MAX_TIMEOUT_S`] (1e308 was reported with 309 digits).
pub(crate) fn seconds(option: &str, s: f64) -> anyhow::Result<std::time::Duration> {
    use std::ops::Bound::{Excluded, Included};
    crate::bounds::number(
        option,
        s,
        Excluded(0.0),
        Included(MAX_TIMEOUT_S),
        "s, at most a day",
    )?;
    Ok(std::time::Duration::from_secs_f64(s))
}

/// Refuses an output directory path that is an existing file (before any
/// work: the OS would only say "File exists" once the results are ready).
pub(crate) fn ensure_output_dir(dir: &std::path::Path) -> anyhow::Result<()> {
    anyhow::ensure!(
        !dir.exists() || dir.is_dir(),
        "{}: the output directory is an existing file",
        dir.display()
    );
    // exists() follows links: a link to nothing would fail later as "File exists".
    anyhow::ensure!(
        dir.exists() || std::fs::symlink_metadata(dir).is_err(),
        "{}: the output directory is a symbolic link to a missing target",
        dir.display()
    );
    Ok(())
}

/// Whether `a` and `b` name one existing file or directory (through any
/// spelling, symbolic or hard link): same device and inode on Unix, the same
/// canonical path elsewhere.
fn same_file(a: &std::path::Path, b: &std::path::Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        match (std::fs::metadata(a), std::fs::metadata(b)) {
            (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
            _ => false,
        }
    }
    #[cfg(not(unix))]
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// Refuses two outputs that name one file (`--out X --report X` left only
/// the report): the same existing file, or the same absolute path.
pub(crate) fn ensure_distinct_outputs(outputs: &[(&str, &std::path::Path)]) -> anyhow::Result<()> {
    for (i, (a, pa)) in outputs.iter().enumerate() {
        for (b, pb) in &outputs[i + 1..] {
            let lexical = matches!(
                (std::path::absolute(pa), std::path::absolute(pb)),
                (Ok(x), Ok(y)) if x == y
            );
            anyhow::ensure!(
                !(lexical || same_file(pa, pb)),
                "{a} and {b} are the same path {}: one would overwrite the other",
                pa.display()
            );
        }
    }
    Ok(())
}

/// Refuses an output (`option`, a file or a directory) that is one of the
/// `inputs` (`feature m.nii.gz --out m.nii.gz` replaced the mask by CSV). An
/// output that does not exist yet cannot be an input.
pub(crate) fn ensure_not_an_input(
    option: &str,
    output: &std::path::Path,
    inputs: &[&std::path::Path],
) -> anyhow::Result<()> {
    if let Some(input) = inputs.iter().find(|i| same_file(output, i)) {
        let harm = if output.is_dir() {
            "the outputs would be mixed with the inputs"
        } else {
            "it would be overwritten"
        };
        anyhow::bail!(
            "{option} {} is the input {}: {harm}; write the output elsewhere",
            output.display(),
            input.display()
        );
    }
    Ok(())
}

/// Checks an output file before any work: not a directory, not one of the
/// `inputs`, and creatable (its directory exists and is writable; the OS
/// would otherwise say so only once the results are ready).
pub(crate) fn check_output_file(
    option: &str,
    path: &std::path::Path,
    inputs: &[&std::path::Path],
) -> anyhow::Result<()> {
    anyhow::ensure!(
        !path.is_dir(),
        "{option} {} is a directory, not a file",
        path.display()
    );
    ensure_not_an_input(option, path, inputs)?;
    let existed = path.exists();
    // Append mode leaves an existing file as it is.
    std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    if !existed {
        std::fs::remove_file(path).ok();
    }
    Ok(())
}

/// Reads a pure quad mesh: a closed, consistently oriented 2-manifold (the
/// dihedral angles and the curvature are meaningless across a boundary, a
/// flipped face or a pinched vertex, and a tracked surface with a hole is no
/// organ). Faces turned inwards, on some or all of its surfaces, are accepted
/// (the curvature's sign does not depend on it) with a note. Used by
/// `describe` and `track`.
pub(crate) fn read_closed_quad_mesh(
    path: &std::path::Path,
) -> anyhow::Result<crate::mesh::QuadMesh> {
    let poly = crate::mesh::read_mesh(path)?;
    let mesh = poly
        .to_quad_mesh()
        .with_context(|| format!("{}: not a pure quad mesh", path.display()))?;
    let topo = mesh.topology();
    if let Err(e) = crate::mesh::polygon_check_closed_manifold(
        topo.n_vertices(),
        topo.quads().iter().map(|q| &q[..]),
    ) {
        // Unwelded exports (each quad owning its 4 vertices) read as all
        // boundary edges; the coincident vertices say why.
        let shared = coincident_vertices(&mesh.positions);
        let hint = if shared > 0 {
            format!(" ({shared} vertices share a position with another: weld duplicate vertices)")
        } else {
            String::new()
        };
        anyhow::bail!(
            "{}: not a closed, consistently oriented quad surface: {e}{hint}",
            path.display()
        );
    }
    if let Some(v) = (0..topo.n_vertices()).find(|&v| topo.faces_of(v).is_empty()) {
        anyhow::bail!("{}: vertex {v} belongs to no face", path.display());
    }
    // Coordinates in metres pass every other check; an organ is not this small.
    let (lo, hi) = mesh.positions.iter().fold(
        (
            crate::Vec3::repeat(f64::INFINITY),
            crate::Vec3::repeat(f64::NEG_INFINITY),
        ),
        |(lo, hi), p| (lo.inf(p), hi.sup(p)),
    );
    let diagonal = (hi - lo).norm();
    if diagonal < MIN_ORGAN_DIAGONAL_MM {
        tracing::warn!(
            "{}: an organ of {} mm (bounding-box diagonal): is the mesh in metres? \
             Coordinates are read as world millimetres",
            path.display(),
            crate::bounds::significant(diagonal, 3)
        );
    }
    // Each surface's outward side is its own (the curvature decides it per
    // component), so a note names how many turn inwards.
    let volumes = crate::mesh::quality::component_volumes(&mesh.triangulate());
    let inward = volumes.iter().filter(|&&v| v < 0.0).count();
    if inward > 0 && inward == volumes.len() {
        tracing::warn!(
            "{}: the faces turn inwards (negative enclosed volume); curvature is still > 0 on convex parts",
            path.display()
        );
    } else if inward > 0 {
        tracing::warn!(
            "{}: the faces of {inward} of its {} surfaces turn inwards (negative enclosed \
             volume); curvature is still > 0 on convex parts of each",
            path.display(),
            volumes.len()
        );
    }
    Ok(mesh)
}

/// Bounding-box diagonal (mm) below which a mesh is warned about as being in
/// other units (metres): the smallest organ imaged is several mm across.
pub const MIN_ORGAN_DIAGONAL_MM: f64 = 1.0;

/// How many vertices share their exact position with another vertex.
fn coincident_vertices(positions: &[crate::Vec3]) -> usize {
    let mut count: std::collections::HashMap<[u64; 3], usize> =
        std::collections::HashMap::with_capacity(positions.len());
    for p in positions {
        // + 0.0 makes -0.0 and 0.0 one key.
        *count
            .entry([p.x, p.y, p.z].map(|c| (c + 0.0).to_bits()))
            .or_default() += 1;
    }
    count.values().filter(|&&n| n > 1).sum()
}

/// Keeps up to 256 MB of freed heap memory in the process (glibc's
/// M_TOP_PAD; by default freed memory at the top of a heap goes back to the
/// kernel): the stages free and re-allocate tens of MB per frame, and memory
/// handed back is faulted in again by the next frame, with TLB shootdowns
/// between the stage threads. Measured on `organflow bench --frames 24`
/// (6 interleaved runs each): the worst latency of the first 8 frames
/// 138-178 ms instead of 147-265 ms. Resident memory does not grow (pages
/// kept but untouched are not resident).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter; it is called before
    // any other thread exists.
    unsafe {
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}
