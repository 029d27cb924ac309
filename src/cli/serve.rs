//! `organflow serve` (issue #8): the MRD streaming-protocol server. Each TCP
//! connection is a session with its own pipeline and `OUTDIR/session_NNNN`.

use crate::protocol::{FrameConsumer, Limits, Server, ServerConfig, SessionConfig};
use anyhow::Context;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Arguments of `organflow serve`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Address to listen on (use 0.0.0.0:PORT to accept other hosts).
    #[arg(long, default_value = "127.0.0.1:9002")]
    pub listen: String,
    /// Output folder; each session writes to OUTDIR/session_NNNN.
    #[arg(long)]
    pub out: PathBuf,
    /// Frame rate for the time of images without an acquisition time stamp.
    #[arg(long, default_value_t = 8.0)]
    pub fps: f64,
    /// Most sessions served at once; further connections get "ERROR server busy".
    #[arg(long, default_value_t = 4)]
    pub max_sessions: usize,
    /// Pipeline configuration (TOML, as for replay).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seconds of client silence after which a session ends.
    #[arg(long, default_value_t = 60.0)]
    pub read_timeout_s: f64,
}

/// Runs `organflow serve` until Ctrl-C (running sessions are finished first).
pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.fps.is_finite() && args.fps > 0.0,
        "--fps must be positive"
    );
    anyhow::ensure!(args.max_sessions >= 1, "--max-sessions must be at least 1");
    anyhow::ensure!(
        args.read_timeout_s.is_finite() && args.read_timeout_s > 0.0,
        "--read-timeout-s must be positive"
    );
    let factory = consumer_factory(args.config.as_deref())?;
    let cfg = ServerConfig {
        out_dir: args.out.clone(),
        max_sessions: args.max_sessions,
        session: SessionConfig {
            fps: args.fps,
            limits: Limits::default(),
            read_timeout: Duration::from_secs_f64(args.read_timeout_s),
        },
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let server = Server::bind(&args.listen, cfg)
        .with_context(|| format!("cannot listen on {}", args.listen))?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Release))
            .context("cannot install the Ctrl-C handler")?;
    }
    // Scripts read the bound address (useful with port 0) from this line.
    println!("organflow serve: listening on {}", server.local_addr()?);
    server.run(factory, &stop)?;
    Ok(())
}

/// The per-session consumer: the streaming pipeline.
fn consumer_factory(
    _config: Option<&Path>,
) -> anyhow::Result<impl Fn(&Path) -> Result<PendingPipeline, String> + Sync> {
    // TODO(integration): build stream::Pipeline here once the stream module lands.
    Ok(|_dir: &Path| Err("the streaming pipeline is not built into this binary yet".to_string()))
}

/// Placeholder consumer type until the pipeline is wired (never constructed).
// TODO(integration): replace with the stream::Pipeline adapter.
enum PendingPipeline {}

impl FrameConsumer for PendingPipeline {
    type Record = ();
    type Summary = ();
    fn records(&self) -> crossbeam_channel::Receiver<()> {
        match *self {}
    }
    fn push(&mut self, _frame: crate::protocol::SessionFrame) -> Result<(), String> {
        match *self {}
    }
    fn finish(self) -> Result<(), String> {
        match self {}
    }
}
