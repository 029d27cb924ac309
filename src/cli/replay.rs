//! `organflow replay` (issue #6): run the pipeline over a recorded sequence.
//! Also holds the pieces the other streaming commands share (config loading,
//! the SIGINT/SIGTERM flag, the record printer).

use crate::stream::source::{self, list_frames, Nifti4d};
use crate::stream::{
    Frame, FrameRecord, LivePolicy, OutputOptions, Pipeline, PipelineConfig, SaveMeshes, Status,
    Summary,
};
use anyhow::Context;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

/// Arguments of `organflow replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A directory of frames (ordered by the number in the file name), a glob
    /// such as 'data/frame_*.nii.gz', or one 4D NIfTI file.
    pub input: PathBuf,
    /// Pace the source at fps (the live situation) instead of as fast as possible.
    #[arg(long)]
    pub realtime: bool,
    /// Output, rate, mesh size and configuration.
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

/// The pipeline options `replay` and `watch` share.
#[derive(Debug, clap::Args)]
pub struct PipelineArgs {
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Acquisition rate, frames/s (times = frame number / fps) [default: the
    /// rate the input states (a 4D file's time step, the truth.json of a
    /// folder `organflow simulate` wrote), else the config's runtime.fps, 8]
    #[arg(long)]
    pub fps: Option<f64>,
    /// Vertex count of the quad mesh [default: the config's mesh.vertices, 350]
    #[arg(long)]
    pub vertices: Option<usize>,
    /// TOML file with every stage's parameters (missing keys: paper defaults;
    /// runtime.policy = "skip" keeps latency bounded when behind).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Tracked meshes to write: all, none or every:K.
    #[arg(long, default_value = "all")]
    pub save_meshes: SaveMeshes,
}

impl PipelineArgs {
    /// The resolved configuration (`--config` or the defaults, then the overrides).
    pub(crate) fn config(&self) -> anyhow::Result<PipelineConfig> {
        load_config(self.config.as_deref(), self.fps, self.vertices)
    }

    /// Refuses an --out that is the input (the frames' directory) or the
    /// --config file: the results would be mixed into the recording.
    pub(crate) fn ensure_not_an_input(
        &self,
        input: &Path,
        also: Option<&Path>,
    ) -> anyhow::Result<()> {
        let inputs: Vec<&Path> = [Some(input), also, self.config.as_deref()]
            .into_iter()
            .flatten()
            .collect();
        super::ensure_not_an_input("--out", &self.out, &inputs)
    }

    /// Sets `cfg.runtime.fps` from the rate the input states (a 4D header's
    /// time step, a simulate truth.json: `what` and frames/s, or why it
    /// cannot be used) unless --fps is given; returns the note saying which
    /// rate was used and what it overrode.
    pub(crate) fn apply_stated_rate(
        &self,
        cfg: &mut PipelineConfig,
        input: &Path,
        stated: Result<Option<(String, f64)>, String>,
    ) -> Option<String> {
        let differs = |a: f64, b: f64| (a / b - 1.0).abs() > 0.01;
        match (stated, self.fps) {
            (Err(why), _) => Some(format!(
                "{}: {why}; not used (times at {} frames/s)",
                input.display(),
                cfg.runtime.fps
            )),
            (Ok(Some((what, stated_fps))), None) => {
                let unused = if config_sets_fps(self.config.as_deref())
                    && differs(cfg.runtime.fps, stated_fps)
                {
                    format!(
                        " (the config's runtime.fps {} is not used)",
                        cfg.runtime.fps
                    )
                } else {
                    String::new()
                };
                cfg.runtime.fps = stated_fps;
                Some(format!(
                    "{}: {stated_fps:.4} frames/s from {what}{unused}",
                    input.display()
                ))
            }
            (Ok(Some((what, stated_fps))), Some(f)) if differs(f, stated_fps) => Some(format!(
                "{}: --fps {f} used, but {what} gives {stated_fps:.4} frames/s",
                input.display()
            )),
            _ => None,
        }
    }

    /// Where and what the pipeline writes.
    pub(crate) fn output(&self) -> OutputOptions {
        OutputOptions {
            out_dir: self.out.clone(),
            save_meshes: self.save_meshes,
            plots: true,
        }
    }
}

/// Loads `--config` (or the defaults) and applies the command-line overrides.
pub(crate) fn load_config(
    file: Option<&Path>,
    fps: Option<f64>,
    vertices: Option<usize>,
) -> anyhow::Result<PipelineConfig> {
    let mut cfg = match file {
        Some(p) => PipelineConfig::from_toml_file(p)?,
        None => PipelineConfig::default(),
    };
    // The flags share their config key's range and message style.
    if let Some(f) = fps {
        crate::stream::check_fps("--fps", f)?;
        cfg.runtime.fps = f;
    }
    if let Some(v) = vertices {
        crate::mesh::check_vertices("--vertices", v)?;
        cfg.mesh.vertices = v;
    }
    // Without a file nothing has been checked yet.
    cfg.validate().map_err(anyhow::Error::msg)?;
    Ok(cfg)
}

/// A flag raised by SIGINT/SIGTERM (the handler is installed once per process).
pub(crate) fn stop_flag() -> Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        if let Err(e) = ctrlc::set_handler(move || f.store(true, Ordering::SeqCst)) {
            tracing::warn!("cannot install the SIGINT/SIGTERM handler: {e}");
        }
        flag
    })
    .clone()
}

/// Consumes the records on a thread: a progress bar on a terminal (when the
/// total is known), else nothing; `line` prints a line per record instead.
pub(crate) fn spawn_printer(
    pipeline: &Pipeline,
    total: Option<usize>,
    line: bool,
) -> std::thread::JoinHandle<()> {
    let rx = pipeline.records();
    std::thread::spawn(move || {
        let bar = (!line && std::io::stderr().is_terminal())
            .then(|| total.map(|n| indicatif::ProgressBar::new(n as u64)))
            .flatten();
        if let Some(b) = &bar {
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} frames {per_sec} eta {eta} {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
        }
        for r in rx {
            if line {
                println!("{}", record_line(&r));
            }
            if let Some(b) = &bar {
                b.inc(1);
                if let Some(hz) = r.resp_hz {
                    b.set_message(format!("f_r {hz:.3} Hz"));
                }
            }
        }
        if let Some(b) = bar {
            b.finish_and_clear();
        }
    })
}

/// One human-readable line per frame.
pub(crate) fn record_line(r: &FrameRecord) -> String {
    let c = |v: Option<f64>| v.map_or("  -  ".to_string(), |v| format!("{v:.3}"));
    match r.status {
        Status::Ok => format!(
            "frame {:4}  t {:6.2} s  c: geodesic {} curvature {} elongation {} distortion {}  f_r {}  ({:.0} ms)",
            r.frame,
            r.time_s,
            c(r.corr.geodesic),
            c(r.corr.curvature),
            c(r.corr.elongation),
            c(r.corr.distortion),
            r.resp_hz.map_or("  -  ".into(), |h| format!("{h:.3} Hz")),
            r.latency_ms
        ),
        // (A skipped frame's reason starts with "skipped: ".)
        Status::Skipped => format!(
            "frame {:4}  t {:6.2} s  {}",
            r.frame,
            r.time_s,
            r.error.as_deref().unwrap_or("skipped")
        ),
        Status::Error => format!(
            "frame {:4}  t {:6.2} s  error: {}",
            r.frame,
            r.time_s,
            r.error.as_deref().unwrap_or("")
        ),
    }
}

/// The end-of-run lines: the summary's key figures and the files written.
pub(crate) fn print_summary(s: &Summary, out: &Path) {
    let d = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    println!(
        "{} frames: {} ok, {} errors, {} skipped{}",
        s.frames,
        s.ok,
        s.errors,
        s.skipped,
        if s.interrupted { " (interrupted)" } else { "" }
    );
    match (s.resp_hz, s.period_s) {
        (Some(hz), Some(t)) => println!(
            "respiratory frequency {hz:.3} Hz (period {t:.2} s over {} cycles)",
            s.cycles
        ),
        _ => println!("respiratory frequency: not estimable (fewer than 2 cycles)"),
    }
    for (label, v) in [("depth", &s.depth), ("error ratio", &s.error_ratio)] {
        println!(
            "{label}: geodesic {} curvature {} elongation {} distortion {}",
            d(v.geodesic),
            d(v.curvature),
            d(v.elongation),
            d(v.distortion)
        );
    }
    let latency = match s.latency_ms {
        _ if s.frames == 0 => "no frame received".to_string(),
        None => "no frame processed (no latency)".to_string(),
        Some(l) => format!("latency p50 {:.0} ms, p99 {:.0} ms", l.p50, l.p99),
    };
    println!(
        "{latency}; tracking distance last {} mm; \
         {} frames tracked from the reference mesh (masks back within reanchor_mm of the rest)",
        d(s.track_mean_dist_mm.last),
        s.reanchored
    );
    // Only what this run wrote (no reference.vtk without a good frame; the
    // outputs of an earlier run in OUTDIR were removed at the start).
    for f in [
        "summary.json",
        "frames.ndjson",
        "reference.vtk",
        "motion_pattern.vtk",
        "plots/correlation.svg",
        "plots/track_error.svg",
    ] {
        if out.join(f).is_file() {
            println!("wrote {}", out.join(f).display());
        }
    }
    let meshes = out.join("meshes");
    let n = std::fs::read_dir(&meshes).map_or(0, |d| {
        d.filter_map(|e| e.ok())
            .filter(|e| {
                e.file_name()
                    .to_str()
                    .is_some_and(crate::stream::is_frame_mesh)
            })
            .count()
    });
    if n > 0 {
        println!("wrote {} ({n} meshes)", meshes.display());
    }
}

/// The truth.json that `organflow simulate` writes beside its frames (None
/// without one, or for any other truth.json).
pub(crate) fn simulated_truth(dir: &Path) -> Option<(PathBuf, crate::simulate::Truth)> {
    let path = dir.join("truth.json");
    let truth = std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())?;
    Some((path, truth))
}

/// The frame rate a simulate truth.json states, or why it cannot be one
/// (as for a 4D header's step).
pub(crate) fn simulated_fps(
    path: &Path,
    truth: &crate::simulate::Truth,
) -> Result<(String, f64), String> {
    if truth.fps > 0.0 && truth.fps <= crate::stream::MAX_FPS {
        Ok((
            format!("{} (organflow simulate)", path.display()),
            truth.fps,
        ))
    } else {
        Err(format!(
            "{}: fps {} is not a frame rate (0 < fps <= {})",
            path.display(),
            crate::bounds::show(truth.fps),
            crate::stream::MAX_FPS
        ))
    }
}

/// Whether the `--config` file sets `runtime.fps` itself (a stated rate
/// overrides it, and the note then says so).
fn config_sets_fps(config: Option<&Path>) -> bool {
    config
        .and_then(|p| std::fs::read_to_string(p).ok())
        .and_then(|t| t.parse::<toml::Table>().ok())
        .is_some_and(|t| t.get("runtime").and_then(|r| r.get("fps")).is_some())
}

/// Runs `organflow replay`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut cfg = args.pipeline.config()?;
    // A glob's directory holds the frames as the input directory would.
    let glob_dir = args.input.parent().filter(|_| !args.input.exists());
    args.pipeline
        .ensure_not_an_input(args.input.as_path(), glob_dir)?;
    if !args.realtime {
        // Not live: as fast as the pipeline goes, nothing skipped.
        cfg.runtime.policy = LivePolicy::Block;
    }
    // 4D file, or a directory / glob of frames.
    let four_d = if args.input.is_file() {
        Nifti4d::open(&args.input)?
    } else {
        None
    };
    // A 4D file states its rate, and so does the truth.json beside frames
    // `organflow simulate` wrote (forgetting --fps for a 5 fps file read its
    // breathing 1.6x too fast).
    let truth = match &four_d {
        Some(_) => None,
        None => args
            .input
            .is_dir()
            .then_some(args.input.as_path())
            .or(glob_dir)
            .and_then(simulated_truth),
    };
    let stated = match (&four_d, &truth) {
        (Some(v), _) => v
            .time_step_s()
            .map(|s| s.map(|dt| (format!("the header's {dt} s per volume"), rate_of(dt)))),
        (None, Some((path, t))) => simulated_fps(path, t).map(Some),
        (None, None) => Ok(None),
    };
    let rate_note = args
        .pipeline
        .apply_stated_rate(&mut cfg, &args.input, stated);
    let fps = cfg.runtime.fps;
    // (index, payload, the input it came from: named in its record)
    type Input = (usize, crate::stream::FramePayload, String);
    let name = args.input.display().to_string();
    let (frames, notes): (Box<dyn Iterator<Item = Input>>, _) = match four_d {
        Some(v) => (
            Box::new(
                v.enumerate()
                    .map(move |(i, p)| (i, p, format!("{name} volume {i}"))),
            ),
            Vec::new(),
        ),
        None if args.input.is_file() => (
            Box::new(std::iter::once((0, source::read_frame(&args.input), name))),
            Vec::new(),
        ),
        None => {
            let mut l = list_frames(&args.input)?;
            if let Some((path, t)) = &truth {
                // Read for its rate: not "skipped".
                let skipped = source::not_nifti_note(path);
                l.notes.retain(|n| *n != skipped);
                // A partly copied or mixed folder: its truth.json no longer describes it.
                if t.n_frames != l.frames.len() {
                    l.notes.push(format!(
                        "{}: n_frames {} but {} frames are listed",
                        path.display(),
                        t.n_frames,
                        l.frames.len()
                    ));
                }
            }
            let it = l.frames.into_iter().map(|f| {
                let p = source::read_frame(&f.path);
                (f.index, p, f.path.display().to_string())
            });
            (Box::new(it), l.notes)
        }
    };
    let total = frames.size_hint().1;
    let pipeline = Pipeline::start(cfg, args.pipeline.output()).context("starting the pipeline")?;
    for n in notes.into_iter().chain(rate_note) {
        pipeline.note(n);
    }
    let printer = spawn_printer(&pipeline, total, false);
    let stop = stop_flag();
    let tx = pipeline.sender();
    let start = Instant::now();
    for (i, (index, payload, from)) in frames.enumerate() {
        if stop.load(Ordering::SeqCst) {
            pipeline.mark_interrupted();
            break;
        }
        source::pace(start, i, fps, args.realtime);
        if tx
            .send(Frame::new(index, index as f64 / fps, payload).with_source(from))
            .is_err()
        {
            break;
        }
    }
    if stop.load(Ordering::SeqCst) {
        pipeline.mark_interrupted();
    }
    drop(tx);
    finish(pipeline, printer, &args.pipeline.out)
}

/// Drains the pipeline (its senders dropped), waits for the record printer and
/// prints the end-of-run lines.
pub(crate) fn finish(
    pipeline: Pipeline,
    printer: std::thread::JoinHandle<()>,
    out: &Path,
) -> anyhow::Result<()> {
    let summary = pipeline.finish()?;
    let _ = printer.join();
    print_summary(&summary, out);
    Ok(())
}

/// Frames per second of a header's time step, to the f32 precision the step
/// has, in its shortest decimal form (1/12 s gives 12, not 11.999999616).
fn rate_of(dt: f64) -> f64 {
    let rate = (1.0 / dt) as f32;
    rate.to_string().parse().unwrap_or(f64::from(rate))
}

#[cfg(test)]
mod tests {
    use super::rate_of;

    /// A step read from an f32 header gives the rate it was written from.
    #[test]
    fn header_rates_are_given_to_the_steps_precision() {
        for fps in [12.0, 5.0, 7.3, 8.0, 0.5] {
            let dt = f64::from((1.0 / fps) as f32);
            assert_eq!(rate_of(dt), fps, "step {dt}");
        }
    }
}
