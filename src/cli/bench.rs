//! `organflow bench` (issue #6): a simulated bladder-like sequence through the
//! real pipeline at the acquisition rate; prints one JSON object.

use super::replay::load_config;
use crate::simulate::{SimConfig, Simulator};
use crate::stream::{
    Frame, FramePayload, FrameRecord, LatencyHistogram, LivePolicy, OutputOptions, Percentiles,
    Pipeline, PipelineConfig, SaveMeshes, Status, Summary,
};
use crate::volume::{Grid, Mask};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Arguments of `organflow bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Frames to stream.
    #[arg(long, default_value_t = 120)]
    pub frames: usize,
    /// Acquisition rate, frames/s (the source is paced at it) [default: the
    /// config's runtime.fps, 8]
    #[arg(long)]
    pub fps: Option<f64>,
    /// Vertex count of the quad mesh [default: the config's mesh.vertices, 350]
    #[arg(long)]
    pub vertices: Option<usize>,
    /// Output directory (default: a temporary directory, removed afterwards).
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
    /// Pipeline configuration TOML (as for `replay`; default: the paper's values).
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
}

/// Streams the simulated sequence `sim` through a pipeline configured by
/// `cfg`, paced at the simulator's rate (the acquisition rate), writing to
/// `out`; `line` prints a line per record. Returns the summary, the wall time
/// and the true frequency.
pub(crate) fn stream_simulated(
    cfg: PipelineConfig,
    sim: &Simulator,
    out: OutputOptions,
    line: bool,
) -> anyhow::Result<(Summary, f64, f64)> {
    let fps = sim.config().fps;
    let frames = sim.n_frames();
    let true_hz = sim.truth().true_hz;
    // Installed first: SIGINT while rendering still ends with a summary.
    let stop = super::replay::stop_flag();
    let rendered = Rendered::new(sim, &stop)?;
    let pipeline = Pipeline::start(cfg, out)?;
    let printer = super::replay::spawn_printer(&pipeline, Some(frames), line);
    let tx = pipeline.sender();
    let start = Instant::now();
    for i in 0..frames {
        if stop.load(Ordering::SeqCst) || i >= rendered.frames.len() {
            pipeline.mark_interrupted();
            break;
        }
        // Unpacked ahead of the due time, then sent on it: the frame "arrives" on time.
        let mask = rendered.frame(i)?;
        crate::stream::source::pace(start, i, fps, true);
        if tx
            .send(Frame::new(i, i as f64 / fps, FramePayload::Mask(mask)))
            .is_err()
        {
            break;
        }
    }
    drop(tx);
    let summary = pipeline.finish()?;
    let wall = start.elapsed().as_secs_f64();
    let _ = printer.join();
    Ok((summary, wall, true_hz))
}

/// Runs `organflow bench`.
/// The simulated frames, rendered before the clock starts and kept at one
/// bit per voxel (simulated masks are 0/1; 45 kB a frame by default): the
/// simulator's ~7 ms per frame would otherwise compete with the pipeline for
/// the cores, whereas live masks come from the reconstruction host.
struct Rendered {
    grid: Grid,
    frames: Vec<Vec<u64>>,
}

/// Most memory the rendered frames may take (bytes): 1 GB is about 23 000
/// default frames, 48 minutes at 8 frames/s, longer than any benchmark needs.
const MAX_RENDERED_BYTES: usize = 1_000_000_000;

impl Rendered {
    /// Renders every frame, or those before `stop` is set; refuses a sequence
    /// whose bits would take more than [`MAX_RENDERED_BYTES`].
    fn new(sim: &Simulator, stop: &AtomicBool) -> anyhow::Result<Rendered> {
        let n = sim.n_frames();
        let frame_bytes = 8 * sim.grid().len().div_ceil(64);
        let most = MAX_RENDERED_BYTES / frame_bytes;
        anyhow::ensure!(
            n <= most,
            "--frames {n}: the rendered frames would take {:.1} GB ({} kB each), more than \
             bench keeps in memory ({:.1} GB): use at most {most} frames",
            (n * frame_bytes) as f64 / 1e9,
            frame_bytes / 1000,
            MAX_RENDERED_BYTES as f64 / 1e9
        );
        tracing::info!(frames = n, "rendering the simulated frames");
        let frames = (0..n)
            .take_while(|_| !stop.load(Ordering::SeqCst))
            .map(|i| {
                let m = sim.frame(i)?;
                let mut bits = vec![0u64; m.data.len().div_ceil(64)];
                for (x, &v) in m.data.iter().enumerate() {
                    bits[x / 64] |= u64::from(v != 0) << (x % 64);
                }
                Ok(bits)
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(Rendered {
            grid: sim.grid().clone(),
            frames,
        })
    }

    fn frame(&self, i: usize) -> anyhow::Result<Mask> {
        let [a, b, c] = self.grid.dims;
        let data = (0..a * b * c)
            .map(|x| ((self.frames[i][x / 64] >> (x % 64)) & 1) as u8)
            .collect();
        Ok(Mask {
            grid: self.grid.clone(),
            data: ndarray::Array3::from_shape_vec((a, b, c), data)?,
        })
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let tmp;
    let dir = match &args.out {
        Some(d) => d.clone(),
        None => {
            tmp = tempdir()?;
            tmp.0.clone()
        }
    };
    let out = OutputOptions {
        out_dir: dir.clone(),
        save_meshes: SaveMeshes::None,
        plots: false,
    };
    // --fps / --vertices override the config's values (as for replay).
    let mut cfg = load_config(args.config.as_deref(), args.fps, args.vertices)?;
    cfg.runtime.policy = LivePolicy::Skip;
    let fps = cfg.runtime.fps;
    // Built before the pipeline: a rate too slow for the breath is the only output.
    // The simulator checks --frames (1..=100000) in the form simulate gives.
    let sim = super::simulator(
        SimConfig {
            frames: Some(args.frames),
            fps,
            ..SimConfig::default()
        },
        "bench's breathing rate",
    )?;
    let vertices = cfg.mesh.vertices;
    let (s, wall, true_hz) = stream_simulated(cfg, &sim, out, false)?;
    let steady = steady_latency(&dir.join("frames.ndjson"), WARMUP_S)?;
    // No ok frame: no stage times (null below) and no bounding stage.
    let st = s.stage_latency_ms;
    // The pipeline's rate is bounded by its slowest thread: join = describe + analysis.
    let threads = st.map(|st| {
        [
            ("prepare", st.prepare.p50),
            ("geodesic", st.geodesic.p50),
            ("track", st.track.p50),
            ("describe+analysis", st.describe.p50 + st.analysis.p50),
        ]
    });
    let (bound, bound_ms) = threads
        .iter()
        .flatten()
        .copied()
        .fold(("none", 0.0), |a, b| if b.1 > a.1 { b } else { a });
    let c = s.stage_cpu_ms;
    let cpu_per_frame =
        c.map(|c| c.prepare.p50 + c.geodesic.p50 + c.track.p50 + c.describe.p50 + c.analysis.p50);
    let json = serde_json::json!({
        "frames": s.frames,
        "interrupted": s.interrupted,
        "ok": s.ok,
        "errors": s.errors,
        "fps": fps,
        "vertices": vertices,
        "throughput_fps": s.ok as f64 / wall,
        "wall_s": wall,
        "latency_ms": {
            "end_to_end": s.latency_ms,
            "queue": st.map(|st| st.queue),
            "prepare": st.map(|st| st.prepare),
            "geodesic": st.map(|st| st.geodesic),
            "track": st.map(|st| st.track),
            "describe": st.map(|st| st.describe),
            "analysis": st.map(|st| st.analysis),
        },
        // CPU time of each stage's thread (p50, ms): the cost of the stages
        // whatever else runs on the machine; their sum is the CPU one frame
        // needs (2 cores at 8 fps: 250 ms).
        "cpu_ms": {
            "prepare": c.map(|c| c.prepare),
            "geodesic": c.map(|c| c.geodesic),
            "track": c.map(|c| c.track),
            "describe": c.map(|c| c.describe),
            "analysis": c.map(|c| c.analysis),
        },
        "cpu_per_frame_ms_p50": cpu_per_frame,
        // The same after the start-up (the reference frame's remesh and first,
        // cold solves, and the backlog they leave): the sustained regime.
        "latency_ms_after_warmup": {
            "warmup_s": WARMUP_S,
            "end_to_end": steady,
        },
        "dropped": s.skipped,
        "bounding_stage": bound,
        "capacity_fps": if bound_ms > 0.0 { 1000.0 / bound_ms } else { f64::INFINITY },
        "peak_rss_mb": s.peak_rss_mb,
        "resp_hz": s.resp_hz,
        "true_hz": true_hz,
    });
    println!("{}", serde_json::to_string_pretty(&json)?);
    Ok(())
}

/// Start-up excluded from `latency_ms_after_warmup`, s of acquisition.
const WARMUP_S: f64 = 2.0;

/// End-to-end latency percentiles of the ok frames acquired at or after
/// `warmup_s`, read back from frames.ndjson.
fn steady_latency(path: &std::path::Path, warmup_s: f64) -> anyhow::Result<Option<Percentiles>> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let mut h = LatencyHistogram::default();
    for line in text.lines() {
        let r: FrameRecord = serde_json::from_str(line)?;
        if r.status == Status::Ok && r.time_s >= warmup_s {
            h.record(r.latency_ms);
        }
    }
    // No frame after the warm-up (a short run): null, not a 0 ms latency.
    Ok(h.percentiles())
}

/// A temporary directory removed on drop.
struct TempDir(std::path::PathBuf);

fn tempdir() -> anyhow::Result<TempDir> {
    let d = std::env::temp_dir().join(format!("organflow-bench-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(TempDir(d))
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rendered_frames_are_the_simulated_masks() {
        // Boundary noise makes every frame differ; the bit packing must give
        // each one back voxel for voxel, on the simulator's grid.
        let sim = Simulator::new(SimConfig {
            frames: Some(3),
            noise: 0.05,
            spacing: [2.0; 3],
            ..SimConfig::default()
        })
        .unwrap();
        let rendered = Rendered::new(&sim, &AtomicBool::new(false)).unwrap();
        for i in 0..3 {
            let (a, b) = (sim.frame(i).unwrap(), rendered.frame(i).unwrap());
            assert_eq!(a.grid, b.grid);
            assert!(a.data.iter().any(|&v| v != 0));
            assert_eq!(a.data, b.data, "frame {i}");
        }
        assert_ne!(sim.frame(0).unwrap().data, sim.frame(1).unwrap().data);
    }
}
