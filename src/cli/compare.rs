//! `organflow compare` (issue #9): depth matrices and spherical-map matrices
//! between subjects' run directories.

use crate::analysis::Descriptor;
use crate::compare::matrices::{mean_distances, write_outputs};
use crate::compare::{compare_runs, CompareConfig};
use anyhow::Context;
use std::path::PathBuf;

/// Which descriptors to compare.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DescriptorChoice {
    /// The geodesic feature.
    Geodesic,
    /// Mean curvature.
    Curvature,
    /// Elongation.
    Elongation,
    /// Distortion.
    Distortion,
    /// All four (those every run has).
    All,
}

impl DescriptorChoice {
    fn descriptors(self) -> Vec<Descriptor> {
        match self {
            DescriptorChoice::Geodesic => vec![Descriptor::Geodesic],
            DescriptorChoice::Curvature => vec![Descriptor::Curvature],
            DescriptorChoice::Elongation => vec![Descriptor::Elongation],
            DescriptorChoice::Distortion => vec![Descriptor::Distortion],
            DescriptorChoice::All => Descriptor::ALL.to_vec(),
        }
    }
}

/// Arguments of `organflow compare`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Run directories (each with summary.json, reference.vtk, motion_pattern.vtk); two or more.
    #[arg(required = true, value_name = "RUN_DIR")]
    pub runs: Vec<PathBuf>,
    /// Output directory (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Comma-separated labels, one per run (default: the directory names).
    #[arg(long, value_delimiter = ',')]
    pub labels: Option<Vec<String>>,
    /// Descriptor to compare.
    #[arg(long, value_enum, default_value = "all")]
    pub descriptor: DescriptorChoice,
    /// Neighbours of the k-NN inverse-distance resampling on the sphere.
    #[arg(long, default_value_t = 4)]
    pub k: usize,
}

/// Runs `organflow compare`.
pub fn run(args: Args) -> anyhow::Result<()> {
    super::ensure_output_dir(&args.out)?;
    let runs: Vec<&std::path::Path> = args.runs.iter().map(|p| p.as_path()).collect();
    super::ensure_not_an_input("--out", &args.out, &runs)?;
    // Made before the comparison (`--out /proc/x` failed only after it), and
    // removed again if the comparison fails: nothing is left on an error.
    let existed = args.out.exists();
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    let cfg = CompareConfig {
        k: args.k,
        descriptors: args.descriptor.descriptors(),
    };
    let comparison = compare_runs(&args.runs, args.labels.as_deref(), &cfg).inspect_err(|_| {
        if !existed {
            std::fs::remove_dir(&args.out).ok();
        }
    })?;
    let written = write_outputs(&args.out, &comparison)
        .with_context(|| format!("writing the comparison to {}", args.out.display()))?;
    for (kind, matrices) in [("depth", &comparison.depth), ("sphere", &comparison.sphere)] {
        for (name, m) in matrices {
            let means = mean_distances(m);
            let summary: Vec<String> = comparison
                .labels
                .iter()
                .zip(&means)
                .map(|(l, v)| format!("{l} {v:.3}"))
                .collect();
            println!("{kind} {name}: mean distance {}", summary.join(", "));
        }
    }
    for (what, reason) in &comparison.skipped {
        println!("skipped {what}: {reason}");
    }
    println!("wrote {} files to {}", written.len(), args.out.display());
    Ok(())
}
