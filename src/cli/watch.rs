//! `organflow watch` (issue #6): frames as the reconstruction host writes them.

use super::replay::{finish, spawn_printer, stop_flag, PipelineArgs};
use crate::stream::source::{watch, WatchEnd, WatchOptions};
use crate::stream::Pipeline;
use anyhow::Context;
use std::path::PathBuf;

/// Arguments of `organflow watch`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Directory the frames appear in (rename into place, or written in place:
    /// a file is taken once its size is stable).
    pub dir: PathBuf,
    /// End after this many seconds without a new frame (default: wait for an END file).
    #[arg(long)]
    pub idle_timeout: Option<f64>,
    /// Output, rate, mesh size and configuration.
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

/// Runs `organflow watch`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = args.pipeline.config()?;
    args.pipeline.ensure_not_an_input(&args.dir, None)?;
    let idle_timeout = match args.idle_timeout {
        Some(t) => Some(super::seconds("--idle-timeout", t)?),
        None => None,
    };
    let opts = WatchOptions {
        fps: cfg.runtime.fps,
        idle_timeout,
        ..WatchOptions::default()
    };
    anyhow::ensure!(args.dir.is_dir(), "{}: not a directory", args.dir.display());
    let pipeline = Pipeline::start(cfg, args.pipeline.output()).context("starting the pipeline")?;
    let printer = spawn_printer(&pipeline, None, true);
    let stop = stop_flag();
    let tx = pipeline.sender();
    let end = watch(&args.dir, &opts, &tx, &stop, |n| pipeline.note(n))?;
    tracing::info!("watch ended: {end:?}");
    if end == WatchEnd::Stopped {
        pipeline.mark_interrupted();
    }
    drop(tx);
    finish(pipeline, printer, &args.pipeline.out)?;
    // The outputs are written, but the stream did not end as asked (END,
    // idle timeout, SIGINT): a script must hear it.
    anyhow::ensure!(
        end != WatchEnd::FolderLost,
        "{}: the watched folder disappeared or became unreadable mid-run; the frames \
         received were finished and written to {} (see the note in summary.json)",
        args.dir.display(),
        args.pipeline.out.display()
    );
    Ok(())
}
