//! `organflow watch` (issue #6): frames as the reconstruction host writes them.

use super::replay::{
    finish, simulated_fps, simulated_truth, spawn_printer, stop_flag, PipelineArgs,
};
use crate::stream::source::{not_nifti_note, watch, WatchEnd, WatchOptions};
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
    let mut cfg = args.pipeline.config()?;
    args.pipeline.ensure_not_an_input(&args.dir, None)?;
    // A simulated sequence copied into the folder states its rate, as for
    // replay; one written after the start comes too late for the times.
    let truth = simulated_truth(&args.dir);
    let rate_note = truth.as_ref().and_then(|(path, t)| {
        let stated = simulated_fps(path, t).map(Some);
        args.pipeline.apply_stated_rate(&mut cfg, &args.dir, stated)
    });
    let truth_at_start = truth.is_some();
    let skipped_truth = not_nifti_note(&args.dir.join("truth.json"));
    let fps = cfg.runtime.fps;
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
    if let Some(n) = rate_note {
        pipeline.note(n);
    }
    let end = watch(&args.dir, &opts, &tx, &stop, |n| {
        if n != skipped_truth {
            pipeline.note(n);
        } else if !truth_at_start {
            // Not "skipped": a simulate truth.json that came late is named
            // with the rate it would have set (its frames may already be out).
            match simulated_truth(&args.dir) {
                Some((path, t)) if args.pipeline.fps != Some(t.fps) => pipeline.note(format!(
                    "{}: appeared after watch started; its rate ({} frames/s) is not used, \
                     times are at {fps} frames/s (write it before starting, or give --fps)",
                    path.display(),
                    crate::bounds::show(t.fps)
                )),
                Some(_) => {}
                None => pipeline.note(n),
            }
        }
        // (Present at the start, it was read for its rate.)
    })?;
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
