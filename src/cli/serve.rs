//! `organflow serve` (issue #8): the MRD streaming-protocol server. Each TCP
//! connection is a session with its own pipeline and `OUTDIR/session_NNNN`.

use super::replay::{load_config, stop_flag};
use crate::protocol::{FrameConsumer, Limits, Server, ServerConfig, SessionConfig, SessionFrame};
use crate::stream::{
    Frame, FramePayload, FrameRecord, OutputOptions, Pipeline, PipelineConfig, SaveMeshes, Summary,
};
use anyhow::Context;
use crossbeam_channel::{Receiver, Sender};
use std::path::{Path, PathBuf};

/// Arguments of `organflow serve`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Address to listen on (use 0.0.0.0:PORT to accept other hosts).
    #[arg(long, default_value = "127.0.0.1:9002")]
    pub listen: String,
    /// Output folder; each session writes to OUTDIR/session_NNNN.
    #[arg(long)]
    pub out: PathBuf,
    /// Frame rate for the time of images without an acquisition time stamp
    /// [default: the config's runtime.fps, 8].
    #[arg(long)]
    pub fps: Option<f64>,
    /// Most sessions served at once; further connections get "ERROR server busy".
    #[arg(long, default_value_t = 4)]
    pub max_sessions: usize,
    /// Pipeline configuration (TOML, as for replay; missing keys: paper defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seconds of client silence after which a session ends.
    #[arg(long, default_value_t = 60.0)]
    pub read_timeout_s: f64,
    /// Tracked meshes to write per session: all, none or every:K.
    #[arg(long, default_value = "all")]
    pub save_meshes: SaveMeshes,
}

/// One session's pipeline behind the protocol's consumer interface.
pub struct PipelineConsumer {
    pipeline: Pipeline,
    input: Sender<Frame>,
}

impl PipelineConsumer {
    /// Starts a pipeline writing into `dir`.
    pub fn start(cfg: PipelineConfig, out: OutputOptions) -> Result<Self, String> {
        let pipeline = Pipeline::start(cfg, out).map_err(|e| e.to_string())?;
        let input = pipeline.sender();
        Ok(PipelineConsumer { pipeline, input })
    }
}

impl FrameConsumer for PipelineConsumer {
    type Record = FrameRecord;
    type Summary = Summary;
    fn records(&self) -> Receiver<FrameRecord> {
        self.pipeline.records()
    }
    fn push(&mut self, f: SessionFrame) -> Result<(), String> {
        // The same payload replay sends for a NIfTI frame, so the same mask cleanup applies.
        let payload = match f.payload {
            Ok(image) => FramePayload::Image(image),
            Err(e) => FramePayload::Failed(e),
        };
        let frame = Frame {
            index: f.index,
            time_s: f.time_s,
            payload,
            created: f.received,
            source: None,
        };
        self.input
            .send(frame)
            .map_err(|_| "the pipeline stopped taking frames".to_string())
    }
    fn finish(self) -> Result<Summary, String> {
        drop(self.input);
        self.pipeline.finish().map_err(|e| e.to_string())
    }
    fn note(&mut self, note: String) {
        self.pipeline.note(note);
    }
    fn interrupted(&mut self) {
        self.pipeline.mark_interrupted();
    }
}

/// Runs `organflow serve` until SIGINT/SIGTERM (running sessions end first).
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = load_config(args.config.as_deref(), args.fps, None)?;
    anyhow::ensure!(args.max_sessions >= 1, "--max-sessions must be at least 1");
    let read_timeout = super::seconds("--read-timeout-s", args.read_timeout_s)?;
    let server_cfg = ServerConfig {
        out_dir: args.out.clone(),
        max_sessions: args.max_sessions,
        session: SessionConfig {
            fps: cfg.runtime.fps,
            limits: Limits::default(),
            read_timeout,
        },
    };
    super::ensure_output_dir(&args.out)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let server = Server::bind(&args.listen, server_cfg)
        .with_context(|| format!("cannot listen on {}", args.listen))?;
    let stop = stop_flag();
    // Scripts read the bound address (useful with port 0) from this line.
    println!("organflow serve: listening on {}", server.local_addr()?);
    let save_meshes = args.save_meshes;
    let make = |dir: &Path| {
        let out = OutputOptions {
            out_dir: dir.to_path_buf(),
            save_meshes,
            plots: true,
        };
        PipelineConsumer::start(cfg.clone(), out)
    };
    server.run(make, &stop)?;
    Ok(())
}
