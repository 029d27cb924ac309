//! Online detection of the maxima of c(t) (the revisits of the rest shape).

use serde::{Deserialize, Serialize};

/// Thresholds of the peak detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PeakConfig {
    /// Prominence as a fraction of the range of c seen so far: a maximum is
    /// confirmed once c has fallen this far below it, and a new maximum is only
    /// sought once c has risen this far above the last trough (hysteresis, so
    /// segmentation noise on c does not split one breath into several).
    pub prominence: f64,
    /// Absolute floor of the prominence (noise level of c).
    pub min_prominence: f64,
    /// Minimum time between two peaks, s (1 s: faster than 60 breaths/min is not breathing).
    pub min_spacing_s: f64,
}

impl Default for PeakConfig {
    fn default() -> Self {
        PeakConfig {
            prominence: 0.25,
            min_prominence: 0.005,
            min_spacing_s: 1.0,
        }
    }
}

/// A confirmed maximum of the signal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Peak {
    /// Time of the maximum refined by a least-squares parabola through the
    /// samples around it (up to two on each side: sub-frame precision that a
    /// flat or noisy top does not throw off), s.
    pub time_s: f64,
    /// Time of the highest sample, s.
    pub sample_time_s: f64,
    /// Value of the highest sample.
    pub value: f64,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    t: f64,
    y: f64,
}

/// Samples kept on each side of a maximum for the refinement.
const SIDE: usize = 2;

#[derive(Debug, Clone, Copy)]
struct Candidate {
    max: Sample,
    /// Up to SIDE samples before the maximum, oldest first.
    left: [Option<Sample>; SIDE],
    /// Up to SIDE samples after it, in order.
    right: [Option<Sample>; SIDE],
}

impl Candidate {
    fn new(max: Sample, before: [Option<Sample>; SIDE]) -> Self {
        Candidate {
            max,
            left: before,
            right: [None; SIDE],
        }
    }

    fn add_right(&mut self, s: Sample) {
        if let Some(slot) = self.right.iter_mut().find(|r| r.is_none()) {
            *slot = Some(s);
        }
    }
}

/// Online peak detector with prominence hysteresis and minimum spacing. Each
/// peak is emitted once, when confirmed (after the signal has dropped by the
/// prominence). Memory is constant.
#[derive(Debug, Clone)]
pub struct PeakDetector {
    cfg: PeakConfig,
    /// The last SIDE samples, oldest first.
    recent: [Option<Sample>; SIDE],
    candidate: Option<Candidate>,
    /// Lowest value since the last confirmed peak; `None` while seeking a peak.
    trough: Option<f64>,
    /// Lowest value of the last completed trough (for the end-of-stream flush).
    last_trough: Option<f64>,
    lo: f64,
    hi: f64,
    last_peak_t: Option<f64>,
}

impl PeakDetector {
    /// A detector with the given thresholds.
    pub fn new(cfg: PeakConfig) -> Self {
        PeakDetector {
            cfg,
            recent: [None; SIDE],
            candidate: None,
            trough: None,
            last_trough: None,
            lo: f64::INFINITY,
            hi: f64::NEG_INFINITY,
            last_peak_t: None,
        }
    }

    fn prominence(&self) -> f64 {
        let range = if self.hi > self.lo {
            self.hi - self.lo
        } else {
            0.0
        };
        (self.cfg.prominence * range).max(self.cfg.min_prominence)
    }

    /// Feeds the sample (t, y) (t increasing); returns a peak when one is confirmed.
    /// Non-finite samples are ignored.
    pub fn push(&mut self, t: f64, y: f64) -> Option<Peak> {
        if !t.is_finite() || !y.is_finite() {
            return None;
        }
        let s = Sample { t, y };
        self.lo = self.lo.min(y);
        self.hi = self.hi.max(y);
        let prom = self.prominence();
        let mut out = None;
        match self.trough {
            None => match &mut self.candidate {
                Some(c) if y <= c.max.y => {
                    c.add_right(s);
                    if y < c.max.y - prom {
                        let c = *c;
                        self.trough = Some(y);
                        self.candidate = None;
                        let peak = refine(&c);
                        // Spacing on sample times: a coarse gate, independent of the fit.
                        let spaced = self
                            .last_peak_t
                            .is_none_or(|lp| peak.sample_time_s - lp >= self.cfg.min_spacing_s);
                        if spaced {
                            self.last_peak_t = Some(peak.sample_time_s);
                            out = Some(peak);
                        }
                    }
                }
                _ => self.candidate = Some(Candidate::new(s, self.recent)),
            },
            Some(lowest) => {
                let lowest = lowest.min(y);
                if y > lowest + prom {
                    self.last_trough = Some(lowest);
                    self.trough = None;
                    self.candidate = Some(Candidate::new(s, self.recent));
                } else {
                    self.trough = Some(lowest);
                }
            }
        }
        self.recent.rotate_left(1);
        self.recent[SIDE - 1] = Some(s);
        out
    }

    /// At the end of a stream: the pending maximum, if the signal has risen
    /// from a trough by the prominence to it but has not fallen again (a
    /// sequence that ends at rest). Not a confirmed peak: its time may be cut by
    /// the end of the data.
    pub fn pending(&self) -> Option<Peak> {
        let c = self.candidate?;
        let trough = self.last_trough?;
        (self.trough.is_none() && c.max.y > trough + self.prominence()).then_some(Peak {
            time_s: c.max.t,
            sample_time_s: c.max.t,
            value: c.max.y,
        })
    }
}

/// Vertex of the least-squares parabola through the maximum and its kept
/// neighbours (any spacing), clamped to their time span; the sample time when
/// fewer than one neighbour on each side is known or the fit is not concave.
fn refine(c: &Candidate) -> Peak {
    let m = c.max;
    let sample = Peak {
        time_s: m.t,
        sample_time_s: m.t,
        value: m.y,
    };
    let left: Vec<Sample> = c.left.iter().flatten().copied().collect();
    let right: Vec<Sample> = c.right.iter().flatten().copied().collect();
    if left.is_empty() || right.is_empty() {
        return sample;
    }
    let pts: Vec<Sample> = left.iter().chain([&m]).chain(&right).copied().collect();
    // Normal equations of y = a + b u + c u^2, u = t - t_max (well conditioned).
    let mut n = nalgebra::Matrix3::<f64>::zeros();
    let mut r = nalgebra::Vector3::<f64>::zeros();
    for p in &pts {
        let u = p.t - m.t;
        let phi = nalgebra::Vector3::new(1.0, u, u * u);
        n += phi * phi.transpose();
        r += phi * p.y;
    }
    match n.lu().solve(&r) {
        Some(k) if k[2] < 0.0 => {
            let (lo, hi) = (pts[0].t, pts[pts.len() - 1].t);
            Peak {
                time_s: (m.t - k[1] / (2.0 * k[2])).clamp(lo, hi),
                ..sample
            }
        }
        _ => sample,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(ts: &[f64], ys: &[f64]) -> Vec<Peak> {
        let mut d = PeakDetector::new(PeakConfig::default());
        ts.iter()
            .zip(ys)
            .filter_map(|(&t, &y)| d.push(t, y))
            .collect()
    }

    #[test]
    fn parabola_recovers_off_grid_maximum() {
        // y = 1 - (t - 2.3)^2 sampled at integers: the exact vertex is 2.3.
        let ts: Vec<f64> = (0..8).map(f64::from).collect();
        let ys: Vec<f64> = ts.iter().map(|t| 1.0 - (t - 2.3) * (t - 2.3)).collect();
        let p = run(&ts, &ys);
        assert_eq!(p.len(), 1);
        assert!((p[0].time_s - 2.3).abs() < 1e-9, "{:?}", p[0]);
        assert_eq!(p[0].sample_time_s, 2.0);
    }

    #[test]
    fn hysteresis_ignores_noise_wiggles() {
        // Cosine of period 4 s at 8 fps with a +-0.01 zig-zag on top: exactly one
        // peak per period (the zig-zag is far below 25 % of the 0.4 range).
        let ts: Vec<f64> = (0..160).map(|i| i as f64 / 8.0).collect();
        let ys: Vec<f64> = ts
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let wiggle = if i % 2 == 0 { 0.01 } else { -0.01 };
                0.8 + 0.2 * (2.0 * std::f64::consts::PI * t / 4.0).cos() + wiggle
            })
            .collect();
        let p = run(&ts, &ys);
        // Peaks near 0, 4, 8, 12, 16 s; the last one (t = 20 s) is not in the data.
        assert_eq!(p.len(), 5, "{p:?}");
        for (k, pk) in p.iter().enumerate() {
            assert!((pk.time_s - 4.0 * k as f64).abs() < 0.2, "{pk:?}");
        }
    }

    #[test]
    fn min_spacing_drops_close_second_maximum() {
        let cfg = PeakConfig {
            prominence: 0.25,
            min_prominence: 0.0,
            min_spacing_s: 1.0,
        };
        let mut d = PeakDetector::new(cfg);
        let ys = [1.0, 0.5, 0.0, 0.5, 1.0, 0.0, 1.0, 0.0];
        let ts = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 1.5, 1.6];
        let p: Vec<Peak> = ts
            .iter()
            .zip(&ys)
            .filter_map(|(&t, &y)| d.push(t, y))
            .collect();
        // t = 0.4 is 0.4 s after the peak at 0: dropped; t = 1.5 kept.
        let times: Vec<f64> = p.iter().map(|p| p.sample_time_s).collect();
        assert_eq!(times, vec![0.0, 1.5]);
    }

    #[test]
    fn pending_peak_at_end_of_stream() {
        let mut d = PeakDetector::new(PeakConfig::default());
        for (t, y) in [(0.0, 1.0), (1.0, 0.5), (2.0, 0.0), (3.0, 0.5), (4.0, 0.98)] {
            d.push(t, y);
        }
        let p = d.pending().unwrap();
        assert_eq!((p.time_s, p.value), (4.0, 0.98));
        // Still falling: nothing pending.
        let mut d = PeakDetector::new(PeakConfig::default());
        for (t, y) in [(0.0, 1.0), (1.0, 0.5), (2.0, 0.2)] {
            d.push(t, y);
        }
        assert!(d.pending().is_none());
    }
}
