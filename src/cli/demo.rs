//! `organflow demo` (issue #7): simulate a bladder-like breathing sequence in
//! memory and stream it through the full pipeline at the acquisition rate.

use super::bench::stream_simulated;
use crate::simulate::SimConfig;
use crate::stream::{LivePolicy, OutputOptions, PipelineConfig, SaveMeshes};
use std::path::PathBuf;

/// Arguments of `organflow demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output directory (default: ./organflow-demo in the working directory).
    #[arg(long, default_value = "organflow-demo")]
    pub out: PathBuf,
    /// Frames to stream (default 160 = 20 s at 8 fps, 5 breaths at 0.25 Hz).
    #[arg(long, default_value_t = 160)]
    pub frames: usize,
    /// Acquisition rate, frames/s.
    #[arg(long, default_value_t = 8.0)]
    pub fps: f64,
    /// Use the paper's settings (1 mm grid, 350 vertices, 15 time points, 100
    /// iterations; the default control-point pruning, as every run) instead
    /// of the live preset (on 2 idle cores they keep up at 8 frames/s with
    /// p99 latency ~190 ms, against ~50 ms for the preset).
    #[arg(long)]
    pub paper: bool,
}

/// The demo's "live" preset: the paper's method with a lighter tracker
/// (4 shooting time points instead of 15, at most 10 iterations instead of
/// 100, the target field on a 2 mm grid instead of 1 mm, control points farther
/// than 1.5 kernel widths from the mesh dropped), 150 vertices instead of 350,
/// on a 2 mm simulated grid (`live_grid_mm`). Every other parameter is the
/// paper's.
pub fn live_preset(fps: f64) -> PipelineConfig {
    let mut cfg = PipelineConfig::default();
    cfg.runtime.fps = fps;
    cfg.mesh.vertices = 150;
    cfg.track.timepoints = 4;
    cfg.track.max_iter = 10;
    cfg.track.field_spacing = Some(2.0);
    cfg.track.prune_factor = Some(1.5);
    cfg
}

/// Voxel spacing of the live preset's simulated sequence, mm.
pub const LIVE_GRID_MM: f64 = 2.0;

/// Runs `organflow demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    crate::stream::check_fps("--fps", args.fps)?;
    let (mut cfg, spacing) = if args.paper {
        (PipelineConfig::default(), 1.0)
    } else {
        (live_preset(args.fps), LIVE_GRID_MM)
    };
    cfg.runtime.fps = args.fps;
    cfg.runtime.policy = LivePolicy::Skip;
    // Built before anything is printed: a rate too slow for the breath is the only output.
    // The simulator checks --frames (1..=100000) in the form simulate gives.
    let sim = super::simulator(
        SimConfig {
            frames: Some(args.frames),
            fps: args.fps,
            spacing: [spacing; 3],
            ..SimConfig::default()
        },
        "the demo's breathing rate",
    )?;
    println!(
        "organflow demo: {} simulated frames at {} fps (bladder-like, {} mm voxels, 0.25 Hz breathing, 5 % jitter) -> {}",
        args.frames,
        args.fps,
        spacing,
        args.out.display()
    );
    let t = &cfg.track;
    println!(
        "settings: {} ({} vertices, tracker {} time points, <= {} iterations{}); frames arriving while the pipeline is busy are skipped",
        if args.paper { "the paper's" } else { "live preset (--paper for the paper's)" },
        cfg.mesh.vertices,
        t.timepoints,
        t.max_iter,
        if args.paper { "" } else { ", 2 mm field grid, pruned control points" },
    );
    let out = OutputOptions {
        out_dir: args.out.clone(),
        save_meshes: SaveMeshes::Every(8),
        plots: true,
    };
    let (summary, wall, true_hz) = stream_simulated(cfg, &sim, out, true)?;
    println!("streamed in {wall:.1} s");
    match summary.resp_hz {
        Some(hz) => println!(
            "respiratory frequency {hz:.3} Hz vs simulated truth {true_hz:.3} Hz ({:+.1} %)",
            100.0 * (hz - true_hz) / true_hz
        ),
        None => println!(
            "respiratory frequency not estimable yet (simulated truth {true_hz:.3} Hz): stream more frames (--frames)"
        ),
    }
    super::replay::print_summary(&summary, &args.out);
    Ok(())
}
