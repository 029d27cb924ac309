//! `organflow watch` (issue #6): frames as the reconstruction host writes them.

use super::replay::{load_config, print_summary, spawn_printer, stop_flag};
use crate::stream::source::{watch, WatchEnd, WatchOptions};
use crate::stream::{OutputOptions, Pipeline, SaveMeshes};
use anyhow::Context;
use std::path::PathBuf;
use std::time::Duration;

/// Arguments of `organflow watch`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Directory the frames appear in (rename into place, or written in place:
    /// a file is taken once its size is stable).
    pub dir: PathBuf,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Acquisition rate, frames/s (times = index / fps).
    #[arg(long)]
    pub fps: Option<f64>,
    /// End after this many seconds without a new frame (default: wait for an END file).
    #[arg(long)]
    pub idle_timeout: Option<f64>,
    /// Vertex count of the quad mesh.
    #[arg(long)]
    pub vertices: Option<usize>,
    /// TOML configuration (runtime.policy = "skip" keeps latency bounded when behind).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Tracked meshes to write: all, none or every:K.
    #[arg(long, default_value = "all")]
    pub save_meshes: SaveMeshes,
}

/// Runs `organflow watch`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = load_config(args.config.as_deref(), args.fps, args.vertices)?;
    if let Some(t) = args.idle_timeout {
        anyhow::ensure!(t.is_finite() && t > 0.0, "--idle-timeout must be positive");
    }
    let opts = WatchOptions {
        fps: cfg.runtime.fps,
        idle_timeout: args.idle_timeout.map(Duration::from_secs_f64),
        ..WatchOptions::default()
    };
    anyhow::ensure!(args.dir.is_dir(), "{}: not a directory", args.dir.display());
    let out = OutputOptions {
        out_dir: args.out.clone(),
        save_meshes: args.save_meshes,
        plots: true,
    };
    let pipeline = Pipeline::start(cfg, out).context("starting the pipeline")?;
    let printer = spawn_printer(&pipeline, None, true);
    let stop = stop_flag();
    let tx = pipeline.sender();
    let end = watch(&args.dir, &opts, &tx, &stop, |n| pipeline.note(n))?;
    tracing::info!("watch ended: {end:?}");
    if end == WatchEnd::Stopped {
        pipeline.mark_interrupted();
    }
    drop(tx);
    let summary = pipeline.finish()?;
    let _ = printer.join();
    print_summary(&summary, &args.out);
    Ok(())
}
