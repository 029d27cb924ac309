//! The streaming runtime: frames in, one record per frame out, in order.
//!
//! Threads joined by bounded crossbeam channels:
//! `source -> prepare (mask cleanup, marching cubes) -> { geodesic PDE | tracker }
//! -> join (descriptors, online analysis, per-frame outputs) -> records`.
//! The geodesic PDE of frame t needs only frame t's mask, so it runs beside
//! the tracker. Every frame received gets exactly one [`FrameRecord`], in
//! frame order, whether ok, error or skipped; [`Pipeline::finish`] writes the
//! end-of-run outputs and returns the [`Summary`].

mod config;
mod pipeline;
mod record;
mod sinks;
pub(crate) use sinks::{is_frame_file, is_frame_mesh};
pub mod source;
mod stages;

pub use config::{
    check_fps, LivePolicy, OutputOptions, PipelineConfig, RuntimeConfig, SaveMeshes, MAX_FPS,
    MAX_QUEUE,
};
pub use pipeline::Pipeline;
pub use record::{
    peak_rss_mb, thread_cpu_ms, FrameRecord, LatencyHistogram, Percentiles, StageMs,
    StagePercentiles, Status, Summary, TrackDistance,
};
pub use stages::{DescribeConfig, GeodesicConfig, MaskConfig, RemeshConfig, TrackConfig};

use crate::volume::{Image, Mask};
use std::path::PathBuf;
use std::time::Instant;

/// Errors of the streaming runtime (a bad *frame* is never one: it becomes an
/// error record).
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// An output could not be written.
    #[error("{path}: {error}")]
    Io {
        /// File or directory concerned.
        path: PathBuf,
        /// Underlying error (in the message, not a separate source: the
        /// CLI prints error chains, which would repeat it).
        error: std::io::Error,
    },
    /// The configuration file could not be read or parsed.
    #[error("config {path}: {reason}")]
    Config {
        /// The TOML file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The input cannot be streamed at all (empty directory, no frame found ...).
    #[error("{0}")]
    Input(String),
    /// A stage cannot be set up with the configuration given.
    #[error("invalid configuration: {0}")]
    Setup(String),
    /// A pipeline thread panicked.
    #[error("pipeline thread failed: {0}")]
    Thread(String),
}

/// What a frame carries.
#[derive(Debug, Clone)]
pub enum FramePayload {
    /// An image as read (cleaned by the mask stage).
    Image(Image),
    /// An already binary mask (simulator, MRD server).
    Mask(Mask),
    /// The source could not read this frame; it still gets an error record.
    Failed(String),
}

/// One input frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Frame index (defines the output order; increasing).
    pub index: usize,
    /// Acquisition time, s.
    pub time_s: f64,
    /// The data.
    pub payload: FramePayload,
    /// When the frame was produced; latency is measured from here.
    pub created: Instant,
    /// Where it came from (the file; `FILE volume N` in a 4D file), for the record.
    pub source: Option<String>,
}

impl Frame {
    /// A frame created now.
    pub fn new(index: usize, time_s: f64, payload: FramePayload) -> Self {
        Frame {
            index,
            time_s,
            payload,
            created: Instant::now(),
            source: None,
        }
    }

    /// The frame with its origin named (its record carries it).
    pub fn with_source(mut self, source: impl Into<String>) -> Self {
        self.source = Some(source.into());
        self
    }
}
