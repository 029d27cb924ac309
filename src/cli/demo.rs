//! `organflow demo` (issue #7): simulate a bladder-like breathing sequence in
//! memory and stream it through the full pipeline at the acquisition rate.

use super::bench::stream_simulated;
use crate::stream::{LivePolicy, OutputOptions, SaveMeshes};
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
}

/// Runs `organflow demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.frames > 0, "--frames must be at least 1");
    println!(
        "organflow demo: {} simulated frames at {} fps (bladder-like, 0.25 Hz breathing) -> {}",
        args.frames,
        args.fps,
        args.out.display()
    );
    let out = OutputOptions {
        out_dir: args.out.clone(),
        save_meshes: SaveMeshes::Every(8),
        plots: true,
    };
    let (summary, wall, true_hz) =
        stream_simulated(args.frames, args.fps, 350, out, LivePolicy::Skip, true)?;
    println!("streamed in {wall:.1} s (simulated truth: {true_hz:.3} Hz)");
    super::replay::print_summary(&summary, &args.out);
    Ok(())
}
