//! The per-frame record (one line of frames.ndjson) and the run summary
//! (summary.json), plus the bounded accumulators behind the summary.

use super::PipelineConfig;
use crate::analysis::PerDescriptor;
use serde::{Deserialize, Serialize};

/// Outcome of one input frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// Processed.
    Ok,
    /// Could not be processed (see `error`); the stream went on.
    Error,
    /// Not processed because a newer frame was waiting (live policy `skip`).
    Skipped,
}

/// Milliseconds spent in each stage for one frame (0 for stages not run).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageMs {
    /// Time in the input queue before the first stage.
    pub queue: f64,
    /// Mask read/cleanup + marching cubes.
    pub prepare: f64,
    /// Geodesic feature PDE.
    pub geodesic: f64,
    /// Quad remesh (reference frame) or LDDMM tracking.
    pub track: f64,
    /// Descriptors of the tracked mesh.
    pub describe: f64,
    /// Online analysis and per-frame outputs.
    pub analysis: f64,
}

/// One line of frames.ndjson (also sent on [`super::Pipeline::records`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Frame index (from the source: file number, volume index, repetition).
    pub frame: usize,
    /// Acquisition time, s.
    pub time_s: f64,
    /// The input it came from (the file; `FILE volume N` in a 4D file);
    /// absent for in-memory and MRD frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// ok | error | skipped.
    pub status: Status,
    /// Why the frame is not ok.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// From the frame's arrival at the pipeline to its record, ms.
    pub latency_ms: f64,
    /// Organ volume of the cleaned mask, mL.
    pub volume_ml: Option<f64>,
    /// Mean distance of the tracked vertices to this frame's surface, mm.
    pub track_mean_dist_mm: Option<f64>,
    /// c(t) per descriptor (elongation/distortion on neighbour distance and
    /// maximal dihedral angle).
    pub corr: PerDescriptor<Option<f64>>,
    /// Current respiratory frequency estimate (null until estimable).
    pub resp_hz: Option<f64>,
    /// Tracked from the reference mesh (loop closure at a revisited rest
    /// shape, `runtime.reanchor_mm`) instead of the previous frame's mesh.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub reanchored: bool,
    /// Faces of the tracked mesh whose area vector is reversed against the
    /// reference mesh M_0's (a fold, where the descriptors are not a
    /// correspondence); written only when not 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub flipped_faces: usize,
    /// Per-stage timings.
    pub stage_ms: StageMs,
}

/// Latency percentiles, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
}

/// Mean, standard deviation and last value of the tracking distance, mm.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TrackDistance {
    /// Mean over ok frames.
    pub mean: Option<f64>,
    /// Standard deviation over ok frames.
    pub std: Option<f64>,
    /// Last ok frame (the paper's tracking error E at the end of the sequence).
    pub last: Option<f64>,
}

/// Percentiles of each stage, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StagePercentiles {
    /// Input queue wait.
    pub queue: Percentiles,
    /// Mask + marching cubes.
    pub prepare: Percentiles,
    /// Geodesic PDE.
    pub geodesic: Percentiles,
    /// Remesh / tracking.
    pub track: Percentiles,
    /// Descriptors.
    pub describe: Percentiles,
    /// Analysis + outputs.
    pub analysis: Percentiles,
}

/// summary.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Records written (= frames received).
    pub frames: usize,
    /// Frames processed.
    pub ok: usize,
    /// Error records.
    pub errors: usize,
    /// Skipped records (live policy `skip`).
    pub skipped: usize,
    /// Acquisition rate used for times, frames/s.
    pub fps: f64,
    /// Respiratory frequency f_r = 1 / T, Hz.
    pub resp_hz: Option<f64>,
    /// T: mean of the peak intervals within 25 % of their median, s.
    pub period_s: Option<f64>,
    /// Robust spread (1.4826 MAD) of the peak intervals, s.
    pub period_spread_s: Option<f64>,
    /// Peak intervals used for the frequency (the inliers).
    pub cycles: usize,
    /// Deformation depth 1 - min c(t) per descriptor.
    pub depth: PerDescriptor<Option<f64>>,
    /// Error ratio 1 - c(last maximum) per descriptor.
    pub error_ratio: PerDescriptor<Option<f64>>,
    /// Tracking distance statistics, mm.
    pub track_mean_dist_mm: TrackDistance,
    /// End-to-end latency of the ok frames, ms (`None`: no frame is ok).
    pub latency_ms: Option<Percentiles>,
    /// Per-stage latency of the ok frames, ms (`None`: no frame is ok).
    pub stage_latency_ms: Option<StagePercentiles>,
    /// Per-stage CPU time of the stage's thread, ms (queue: 0): what each
    /// stage costs, whatever else the machine is running (`None`: no frame
    /// is ok).
    #[serde(default)]
    pub stage_cpu_ms: Option<StagePercentiles>,
    /// Peak resident memory of the process (VmHWM), MB.
    pub peak_rss_mb: Option<f64>,
    /// Frame whose mesh and maps are the reference (the first ok frame).
    pub reference_frame: Option<usize>,
    /// Frames tracked from the reference mesh (loop closure at a revisited
    /// rest shape) instead of the previous frame's mesh.
    #[serde(default)]
    pub reanchored: usize,
    /// Ok frames with faces turned over (`flipped_faces` in their records).
    #[serde(default)]
    pub flipped_frames: usize,
    /// The run was stopped early (SIGINT/SIGTERM or the caller).
    pub interrupted: bool,
    /// Notes on the input (numbering gaps, grid changes, skipped files), at most 100.
    pub notes: Vec<String>,
    /// Wall time from start to finish, s.
    pub wall_s: f64,
    /// The resolved configuration.
    pub config: PipelineConfig,
}

/// Fixed-size log histogram of durations (1 % wide bins from 1 us to ~6 h):
/// percentiles within 1 % with constant memory, whatever the stream length.
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    bins: Vec<u64>,
    count: u64,
    max: f64,
}

const HIST_MIN_MS: f64 = 1e-3;
const HIST_RATIO: f64 = 1.01;
const HIST_BINS: usize = 2400;

impl Default for LatencyHistogram {
    fn default() -> Self {
        LatencyHistogram {
            bins: vec![0; HIST_BINS],
            count: 0,
            max: 0.0,
        }
    }
}

impl LatencyHistogram {
    /// Adds one duration, ms.
    pub fn record(&mut self, ms: f64) {
        if !ms.is_finite() {
            return;
        }
        let ms = ms.max(0.0);
        let b = if ms <= HIST_MIN_MS {
            0
        } else {
            (((ms / HIST_MIN_MS).ln() / HIST_RATIO.ln()) as usize + 1).min(HIST_BINS - 1)
        };
        self.bins[b] += 1;
        self.count += 1;
        self.max = self.max.max(ms);
    }

    /// Durations recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The q-quantile (0..=1), ms: the geometric centre of its bin, capped by the maximum.
    pub fn quantile(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (b, &n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                if b == 0 {
                    return HIST_MIN_MS.min(self.max);
                }
                let centre = HIST_MIN_MS * HIST_RATIO.powf(b as f64 - 0.5);
                return centre.min(self.max);
            }
        }
        self.max
    }

    /// p50, p95, p99 and max; `None` before any duration (no frame is a
    /// 0 ms latency).
    pub fn percentiles(&self) -> Option<Percentiles> {
        (self.count > 0).then(|| Percentiles {
            p50: self.quantile(0.50),
            p95: self.quantile(0.95),
            p99: self.quantile(0.99),
            max: self.max,
        })
    }
}

/// Running mean and variance (Welford) plus the last value.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct RunningStats {
    n: u64,
    mean: f64,
    m2: f64,
    last: Option<f64>,
}

impl RunningStats {
    pub(crate) fn push(&mut self, x: f64) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x - self.mean);
        self.last = Some(x);
    }

    pub(crate) fn summary(&self) -> TrackDistance {
        TrackDistance {
            mean: (self.n > 0).then_some(self.mean),
            std: (self.n > 0).then(|| (self.m2 / self.n as f64).sqrt()),
            last: self.last,
        }
    }
}

/// serde's `skip_serializing_if` for counts written only when not 0.
fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// CPU time consumed by the calling thread, ms (NaN where unavailable): what a
/// stage costs whatever else the machine runs, where wall time does not.
pub fn thread_cpu_ms() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes the timespec it is given.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc == 0 {
        ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6
    } else {
        f64::NAN
    }
}

/// Peak resident set size of this process (VmHWM of /proc/self/status), MB;
/// `None` where /proc is not available.
pub fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_percentiles_within_one_percent() {
        let mut h = LatencyHistogram::default();
        // 1..=1000 ms: p50 = 500, p95 = 950, p99 = 990 exactly (nearest rank).
        for i in 1..=1000 {
            h.record(i as f64);
        }
        let p = h.percentiles().unwrap();
        for (got, want) in [(p.p50, 500.0), (p.p95, 950.0), (p.p99, 990.0)] {
            assert!((got - want).abs() / want < 0.01, "{got} vs {want}");
        }
        assert_eq!(p.max, 1000.0);
        assert_eq!(h.count(), 1000);
        assert_eq!(LatencyHistogram::default().percentiles(), None);
    }

    #[test]
    fn running_stats_match_two_pass() {
        let xs = [0.5, 0.7, 0.4, 0.9, 0.6];
        let mut s = RunningStats::default();
        xs.iter().for_each(|&x| s.push(x));
        let mean = xs.iter().sum::<f64>() / 5.0;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 5.0;
        let t = s.summary();
        assert!((t.mean.unwrap() - mean).abs() < 1e-15);
        assert!((t.std.unwrap() - var.sqrt()).abs() < 1e-15);
        assert_eq!(t.last, Some(0.6));
    }
}
