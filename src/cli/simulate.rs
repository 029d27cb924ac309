//! `organflow simulate` (issue #7): writes a simulated breathing sequence
//! (`frame_NNNN.nii.gz` ...) and its ground truth (`truth.json`).

use crate::simulate::{Pathology, SimConfig};
use crate::volume::write_volume;
use anyhow::Context;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

/// Shapes accepted by `--shape`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ShapeArg {
    /// Bladder-like: ellipsoid dome with a flattened floor, about 110 mL.
    Bladder,
    /// Ball of radius 30 mm.
    Ball,
    /// Ellipsoid with semi-axes 34, 24, 17 mm.
    Ellipsoid,
    /// Torus (major 25 mm, minor 10 mm).
    Torus,
    /// Ball of radius 30 mm with a Gaussian bump on top.
    Bump,
}

/// Abnormal motions accepted by `--pathology`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum PathologyArg {
    /// The floor sags at maximal inspiration (prolapse-like bulge).
    Sag,
}

/// Output formats accepted by `--format`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FormatArg {
    /// Uncompressed NIfTI-1.
    Nii,
    /// Gzip-compressed NIfTI-1.
    #[value(name = "nii.gz")]
    NiiGz,
}

/// Arguments of `organflow simulate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Rest shape.
    #[arg(long, value_enum, default_value = "bladder")]
    pub shape: ShapeArg,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Exact number of frames (instead of --cycles).
    #[arg(long, conflicts_with = "cycles")]
    pub frames: Option<usize>,
    /// Number of breathing cycles; the sequence ends on a closing rest frame.
    #[arg(long, default_value_t = 8)]
    pub cycles: usize,
    /// Frames per second.
    #[arg(long, default_value_t = 8.0, allow_negative_numbers = true)]
    pub fps: f64,
    /// Breathing frequency in Hz (frames per cycle = round(fps / breath-hz)).
    #[arg(long, default_value_t = 0.25, allow_negative_numbers = true)]
    pub breath_hz: f64,
    /// Multiplies the deformation's log-amplitudes.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub depth: f64,
    /// Relative cycle-to-cycle jitter of period and depth.
    #[arg(long, default_value_t = 0.05, allow_negative_numbers = true)]
    pub jitter: f64,
    /// Simulated abnormal motion.
    #[arg(long, value_enum)]
    pub pathology: Option<PathologyArg>,
    /// Probability of flipping each boundary voxel (segmentation noise).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub noise: f64,
    /// Voxel spacing in mm: X,Y,Z or one value for all axes.
    #[arg(long, default_value = "1,1,1", value_parser = parse_spacing, allow_negative_numbers = true)]
    pub spacing: [f64; 3],
    /// Seed of the jitter and the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frame file format.
    #[arg(long, value_enum, default_value = "nii.gz")]
    pub format: FormatArg,
}

/// Parses `X,Y,Z` or a single `S` (mm).
fn parse_spacing(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("spacing '{s}': {e} (expected X,Y,Z in mm)"))?;
    match v[..] {
        [a] => Ok([a; 3]),
        [a, b, c] => Ok([a, b, c]),
        _ => Err(format!(
            "spacing '{s}': expected 1 or 3 numbers, got {}",
            v.len()
        )),
    }
}

impl Args {
    /// The library configuration of these arguments.
    pub fn config(&self) -> SimConfig {
        let shape = match self.shape {
            ShapeArg::Bladder => "bladder",
            ShapeArg::Ball => "ball",
            ShapeArg::Ellipsoid => "ellipsoid",
            ShapeArg::Torus => "torus",
            ShapeArg::Bump => "bump",
        };
        SimConfig {
            shape: shape.into(),
            cycles: self.cycles,
            frames: self.frames,
            fps: self.fps,
            breath_hz: self.breath_hz,
            depth: self.depth,
            jitter: self.jitter,
            pathology: self.pathology.map(|PathologyArg::Sag| Pathology::Sag),
            noise: self.noise,
            spacing: self.spacing,
            seed: self.seed,
            regions: None,
        }
    }
}

/// Removes the frames (`frame_NNNN.nii[.gz]`) and truth.json of an earlier
/// simulated sequence in `dir` (a replay of the folder would stream both
/// sequences). Frame files without a truth.json beside them are not the
/// simulator's (recorded frames, say): refused, nothing removed.
fn remove_earlier_sequence(dir: &std::path::Path) -> anyhow::Result<()> {
    let is_frame = |name: &str| {
        crate::stream::is_frame_file(name, ".nii.gz") || crate::stream::is_frame_file(name, ".nii")
    };
    let entries = std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
    let frames: Vec<std::path::PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(is_frame))
        .collect();
    let truth = dir.join("truth.json");
    anyhow::ensure!(
        frames.is_empty() || truth.is_file(),
        "{} holds {} frame file(s) but no truth.json: not a simulated sequence; \
         simulate into another --out (nothing was removed)",
        dir.display(),
        frames.len()
    );
    let mut removed = 0;
    for p in frames.iter().chain(truth.is_file().then_some(&truth)) {
        std::fs::remove_file(p).with_context(|| format!("removing {}", p.display()))?;
        removed += 1;
    }
    if removed > 0 {
        tracing::info!(
            "{}: removed {removed} file(s) of an earlier sequence",
            dir.display()
        );
    }
    Ok(())
}

/// Runs `organflow simulate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let sim = super::simulator(args.config(), "--breath-hz")?;
    super::ensure_output_dir(&args.out)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output directory {}", args.out.display()))?;
    let ext = match args.format {
        FormatArg::Nii => "nii",
        FormatArg::NiiGz => "nii.gz",
    };
    remove_earlier_sequence(&args.out)?;
    let n = sim.n_frames();
    let bar = if std::io::stderr().is_terminal() {
        indicatif::ProgressBar::new(n as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {elapsed}<{eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut compute_s = 0.0;
    for i in 0..n {
        let t = Instant::now();
        let mask = sim.frame(i)?;
        compute_s += t.elapsed().as_secs_f64();
        let path = args.out.join(format!("frame_{i:04}.{ext}"));
        write_volume(&path, &mask).with_context(|| format!("writing {}", path.display()))?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let truth_path = args.out.join("truth.json");
    let json = serde_json::to_string_pretty(sim.truth())?;
    std::fs::write(&truth_path, json + "\n")
        .with_context(|| format!("writing {}", truth_path.display()))?;
    let t = sim.truth();
    tracing::info!(
        frames = n,
        grid = ?t.grid_dims,
        true_hz = t.true_hz,
        rest_volume_ml = t.rest_volume_ml,
        ms_per_frame = 1e3 * compute_s / n as f64,
        "wrote {} frames and truth.json to {}",
        n,
        args.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spacing_parses_one_or_three_values() {
        assert_eq!(parse_spacing("2").unwrap(), [2.0; 3]);
        assert_eq!(parse_spacing("1, 1.5,2").unwrap(), [1.0, 1.5, 2.0]);
        assert!(parse_spacing("1,2")
            .unwrap_err()
            .contains("expected 1 or 3"));
        assert!(parse_spacing("a,b,c")
            .unwrap_err()
            .contains("expected X,Y,Z"));
    }
}
