//! Online detection of the maxima of c(t) (the revisits of the rest shape).

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Thresholds of the peak detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PeakConfig {
    /// Prominence as a fraction of the range of c over the last
    /// `range_window_s`: a maximum is confirmed once c has fallen this far
    /// below it, and a new maximum is only sought once c has risen this far
    /// above the last trough (hysteresis, so segmentation noise on c does not
    /// split one breath into several). A recent range, not the range since the
    /// start: a slow drift of c (tracking drift) must not outgrow the breaths.
    pub prominence: f64,
    /// Absolute floor of the prominence (noise level of c).
    pub min_prominence: f64,
    /// Minimum time between two peaks, s (1 s: faster than 60 breaths/min is not breathing).
    pub min_spacing_s: f64,
    /// Window of the range the prominence is relative to, s (10 s: two to
    /// three breaths at the usual 0.2-0.3 Hz).
    pub range_window_s: f64,
}

impl Default for PeakConfig {
    fn default() -> Self {
        PeakConfig {
            prominence: 0.3,
            min_prominence: 0.005,
            min_spacing_s: 1.0,
            range_window_s: 10.0,
        }
    }
}

impl PeakConfig {
    /// Checks the thresholds (keys without the `analysis.peaks.` prefix).
    /// c(t) is a correlation, in [-1, 1]: it cannot fall by more than 2.
    pub fn validate(&self) -> Result<(), crate::bounds::BadValue> {
        use crate::bounds::{non_negative, number, positive};
        use std::ops::Bound::{Excluded, Included};
        // Above 1, c would have to fall by more than its own range.
        number(
            "prominence",
            self.prominence,
            Excluded(0.0),
            Included(1.0),
            "fraction of the recent range of c",
        )?;
        number(
            "min_prominence",
            self.min_prominence,
            Included(0.0),
            Excluded(2.0),
            "absolute fall of the correlation c",
        )?;
        non_negative("min_spacing_s", self.min_spacing_s, "s")?;
        positive("range_window_s", self.range_window_s, "s")
    }
}

/// A confirmed maximum of the signal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Peak {
    /// Time of the maximum: the centre of the interval where c stays above
    /// (maximum - prominence), its ends interpolated linearly. The crossings lie
    /// on the steep flanks, so a flat top, noise on it or a slow drift of c
    /// barely move it (a parabola through the top samples does move), s.
    /// The highest sample's time when the rising crossing is not known (the
    /// reference frame). Once the trough after it is known, the peak comes
    /// again with this time refined ([`PeakDetector::push`]'s `replaces`
    /// peak: crossings at `prominence` x each side's own depth).
    pub time_s: f64,
    /// Time of the highest sample, s.
    pub sample_time_s: f64,
    /// Value of the highest sample.
    pub value: f64,
    /// This peak takes the place of the last one emitted: its refined time
    /// (same sample), or a higher maximum closer than `min_spacing_s` to it.
    #[serde(default)]
    pub replaces: bool,
}

/// The last emitted peak, until the trough after it is known: its time is
/// then refined from crossings at `prominence` x each side's own depth.
#[derive(Debug, Clone)]
struct Unrefined {
    peak: Peak,
    /// Lowest value of the trough before it.
    trough_before: f64,
    /// Samples from that trough to the maximum.
    rising: VecDeque<Sample>,
    /// Samples from the maximum on (its falling flank and the next trough).
    falling: VecDeque<Sample>,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    t: f64,
    y: f64,
}

/// Cap on the kept samples (window and current cycle): bounded memory even
/// at a high frame rate; beyond it the oldest are forgotten.
const MAX_SAMPLES: usize = 4096;

/// Online peak detector with prominence hysteresis and minimum spacing. Each
/// peak is emitted once, when confirmed (after the signal has dropped by the
/// prominence); it is the highest sample between two troughs. Memory is
/// bounded (the samples of the range window and of the current cycle).
#[derive(Debug, Clone)]
pub struct PeakDetector {
    cfg: PeakConfig,
    /// Samples of the last `range_window_s`, oldest first.
    window: VecDeque<Sample>,
    /// Samples since the lowest point of the last trough, oldest first.
    cycle: VecDeque<Sample>,
    /// Highest sample since the last trough (index into `cycle`).
    candidate: Option<usize>,
    /// Lowest value since the last confirmed peak; `None` while seeking a peak.
    trough: Option<f64>,
    /// Lowest value of the last completed trough (for the end-of-stream flush).
    last_trough: Option<f64>,
    /// Sample time and value of the last emitted peak.
    last_peak: Option<(f64, f64)>,
    /// The last peak while its falling side's trough is not yet known.
    unrefined: Option<Unrefined>,
}

impl PeakDetector {
    /// A detector with the given thresholds.
    pub fn new(cfg: PeakConfig) -> Self {
        PeakDetector {
            cfg,
            window: VecDeque::new(),
            cycle: VecDeque::new(),
            candidate: None,
            trough: None,
            last_trough: None,
            last_peak: None,
            unrefined: None,
        }
    }

    /// Current prominence threshold.
    fn prominence(&self) -> f64 {
        // The range of the medians of 3 successive samples: one frame far
        // off (an organ cut by the field of view: c 0.6 among breaths of
        // 0.04) is not a breath, and made the prominence 3x every breath's
        // depth for the next 10 s.
        let w = &self.window;
        let (lo, hi) = if w.len() < 3 {
            w.iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
                    (lo.min(s.y), hi.max(s.y))
                })
        } else {
            (1..w.len() - 1).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), i| {
                let m = median3(w[i - 1].y, w[i].y, w[i + 1].y);
                (lo.min(m), hi.max(m))
            })
        };
        let range = if hi > lo { hi - lo } else { 0.0 };
        (self.cfg.prominence * range).max(self.cfg.min_prominence)
    }

    /// Starts the stream at a known maximum (t, y): the reference frame, whose
    /// c = 1 is exact rather than measured, so it is a candidate peak but is
    /// kept out of the range (it would inflate the prominence with the
    /// noise-induced gap between 1 and every later c).
    pub fn push_reference(&mut self, t: f64, y: f64) {
        if !t.is_finite() || !y.is_finite() {
            return;
        }
        self.cycle.clear();
        self.cycle.push_back(Sample { t, y });
        self.candidate = Some(0);
        self.trough = None;
    }

    /// Feeds the sample (t, y) (t increasing); returns a peak when one is
    /// confirmed, or when the last one's time is refined or a higher maximum
    /// close to it takes its place (both with [`Peak::replaces`]).
    /// Non-finite samples are ignored.
    pub fn push(&mut self, t: f64, y: f64) -> Option<Peak> {
        if !t.is_finite() || !y.is_finite() {
            return None;
        }
        let s = Sample { t, y };
        while self
            .window
            .front()
            .is_some_and(|f| t - f.t > self.cfg.range_window_s)
            || self.window.len() >= MAX_SAMPLES
        {
            self.window.pop_front();
        }
        self.window.push_back(s);
        let prom = self.prominence();
        match self.trough {
            None => {
                self.keep(s);
                let last = self.cycle.len() - 1;
                let cand = match self.candidate {
                    Some(k) if self.cycle[k].y >= y => k,
                    _ => {
                        self.candidate = Some(last);
                        return None;
                    }
                };
                let max = self.cycle[cand];
                if y >= max.y - prom {
                    return None;
                }
                let time_s = self.crossing_centre(cand, max.y - prom).unwrap_or(max.t);
                // Kept for the refinement (none without a trough before it).
                let flanks = self.last_trough.map(|lo| {
                    let rising: VecDeque<Sample> = self.cycle.range(..=cand).copied().collect();
                    (lo, rising, self.cycle.range(cand..).copied().collect())
                });
                self.trough = Some(y);
                self.candidate = None;
                self.cycle.clear();
                self.cycle.push_back(s);
                // Spacing on sample times: a coarse gate, independent of the
                // refinement. Of two maxima closer than that, the higher is the
                // rest (a cough's small maximum just before it was kept, and
                // the rest dropped).
                let replaces = match self.last_peak {
                    Some((lt, lv)) if max.t - lt < self.cfg.min_spacing_s => {
                        if max.y <= lv {
                            return None;
                        }
                        true
                    }
                    _ => false,
                };
                let peak = Peak {
                    time_s,
                    sample_time_s: max.t,
                    value: max.y,
                    replaces,
                };
                self.last_peak = Some((max.t, max.y));
                self.unrefined = flanks.map(|(trough_before, rising, falling)| Unrefined {
                    peak,
                    trough_before,
                    rising,
                    falling,
                });
                Some(peak)
            }
            Some(lowest) => {
                if let Some(u) = &mut self.unrefined {
                    if u.falling.len() < MAX_SAMPLES {
                        u.falling.push_back(s);
                    }
                }
                if y < lowest {
                    // The cycle starts at the lowest point of the trough.
                    self.cycle.clear();
                    self.trough = Some(y);
                }
                self.keep(s);
                if y > lowest + prom {
                    self.last_trough = Some(lowest);
                    self.trough = None;
                    self.candidate = Some(self.cycle.len() - 1);
                    return self.refine(lowest);
                }
                None
            }
        }
    }

    /// The last peak with its time refined, now that the trough after it
    /// (`lowest`) is known: the centre of the crossings of max - `prominence`
    /// x each side's own depth, which sit at the same phase of a deep and a
    /// shallow breath. One level for both sides (a fraction of the recent
    /// range) put the centre off the rest between them, by +-0.27 s on
    /// alternating amplitudes (intervals 1.95 and 3.05 s for 2.5 s breaths:
    /// the frequency -16 %).
    fn refine(&mut self, lowest: f64) -> Option<Peak> {
        let u = self.unrefined.take()?;
        let v = u.peak.value;
        let f = self.cfg.prominence;
        let rising = cross(
            u.rising.iter().rev().copied(),
            v - f * (v - u.trough_before),
        )?;
        let falling = cross(u.falling.iter().copied(), v - f * (v - lowest))?;
        Some(Peak {
            time_s: 0.5 * (rising + falling),
            replaces: true,
            ..u.peak
        })
    }

    fn keep(&mut self, s: Sample) {
        if self.cycle.len() >= MAX_SAMPLES {
            self.cycle.pop_front();
            self.candidate = self.candidate.and_then(|k| k.checked_sub(1));
        }
        self.cycle.push_back(s);
    }

    /// Centre of the crossings of `level` around the maximum `cycle[k]`: the
    /// last upward crossing before it and the first downward one after it.
    fn crossing_centre(&self, k: usize, level: f64) -> Option<f64> {
        let c = &self.cycle;
        let up = cross(c.range(..=k).rev().copied(), level)?;
        Some(0.5 * (up + cross(c.range(k..).copied(), level)?))
    }

    /// Time of the highest sample since the last trough while a maximum is
    /// sought (the candidate a confirmed peak or [`Self::pending`] reports).
    pub fn candidate_time(&self) -> Option<f64> {
        self.candidate.map(|k| self.cycle[k].t)
    }

    /// At the end of a stream: the pending maximum, if the signal has risen
    /// from a trough by the prominence to it and has turned down after it,
    /// but by less than the prominence (a sequence that ends at rest). Not a
    /// confirmed peak: its time may be cut by the end of the data. The last
    /// sample of a still-rising signal is not a maximum: the data end
    /// mid-exhale, before any revisit of the rest.
    pub fn pending(&self) -> Option<Peak> {
        let k = self.candidate?;
        if k + 1 >= self.cycle.len() {
            return None;
        }
        let m = self.cycle[k];
        let trough = self.last_trough?;
        (self.trough.is_none() && m.y > trough + self.prominence()).then_some(Peak {
            time_s: m.t,
            sample_time_s: m.t,
            value: m.y,
            replaces: false,
        })
    }
}

/// The middle one of three values.
fn median3(a: f64, b: f64, c: f64) -> f64 {
    a.max(b).min(a.min(b).max(c))
}

/// Time at which the segment a -> b crosses `level`.
fn interpolate(a: Sample, b: Sample, level: f64) -> f64 {
    a.t + (level - a.y) / (b.y - a.y) * (b.t - a.t)
}

/// Where `samples`, walked away from a maximum (forwards down its falling
/// flank, or backwards down its rising one), first fall below `level`,
/// interpolated linearly.
fn cross(samples: impl Iterator<Item = Sample>, level: f64) -> Option<f64> {
    let mut prev: Option<Sample> = None;
    for s in samples {
        if let Some(p) = prev {
            if p.y >= level && s.y < level {
                return Some(interpolate(p, s, level));
            }
        }
        prev = Some(s);
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The peaks of (ts, ys) as a consumer keeps them (a peak that replaces
    /// the last takes its place).
    fn run_with(cfg: PeakConfig, ts: &[f64], ys: &[f64]) -> Vec<Peak> {
        let mut d = PeakDetector::new(cfg);
        let mut peaks: Vec<Peak> = Vec::new();
        for (&t, &y) in ts.iter().zip(ys) {
            if let Some(p) = d.push(t, y) {
                if p.replaces {
                    peaks.pop();
                }
                peaks.push(p);
            }
        }
        peaks
    }

    fn run(ts: &[f64], ys: &[f64]) -> Vec<Peak> {
        run_with(PeakConfig::default(), ts, ys)
    }

    #[test]
    fn flank_centre_finds_flat_topped_rest_under_drift() {
        // c(t) = 0.95 - 0.004 t - 0.045 sin^4(pi (t - 0.3) / 2): rest (flat
        // maxima) at 0.3 + 2k s, off the 8 fps grid, on a downward drift that
        // outgrows the breaths (0.16 over 40 s vs 0.045 per breath): the range
        // since the start would raise the prominence above the breaths.
        let ts: Vec<f64> = (0..320).map(|i| i as f64 / 8.0).collect();
        let ys: Vec<f64> = ts
            .iter()
            .map(|t| {
                let s = (std::f64::consts::PI * (t - 0.3) / 2.0).sin();
                0.95 - 0.004 * t - 0.045 * s.powi(4)
            })
            .collect();
        let p = run(&ts, &ys);
        // Rests 0.3, 2.3, ..., 38.3 s; the first has no rising flank in the
        // data (its time is the sample's); the last may lack a falling one.
        assert!(p.len() >= 19, "{p:?}");
        assert!((p[0].time_s - 0.3).abs() < 0.2, "{:?}", p[0]);
        for pk in &p[1..] {
            let k = ((pk.time_s - 0.3) / 2.0).round();
            // The drift moves the highest sample 0.1-0.2 s early on this flat
            // top; the flank centre stays within 0.04 s (the drift tilts the
            // flanks by 0.004 / 0.09 of their slope).
            assert!((pk.time_s - (0.3 + 2.0 * k)).abs() < 0.04, "{pk:?}");
        }
    }

    #[test]
    fn hysteresis_ignores_noise_wiggles() {
        // Cosine of period 4 s at 8 fps with a +-0.01 zig-zag on top: exactly one
        // peak per period (the zig-zag is far below 30 % of the 0.4 range).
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
            ..PeakConfig::default()
        };
        let ys = [1.0, 0.5, 0.0, 0.5, 1.0, 0.0, 1.0, 0.0];
        let ts = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 1.5, 1.6];
        let p = run_with(cfg, &ts, &ys);
        // t = 0.4 is 0.4 s after the peak at 0 and no higher: dropped; t = 1.5 kept.
        let times: Vec<f64> = p.iter().map(|p| p.sample_time_s).collect();
        assert_eq!(times, vec![0.0, 1.5]);
    }

    /// Rests every 2 s (c = 1) between breaths whose depth alternates 0.04 /
    /// 0.014 (amplitudes 1 and 0.5 at 4 frames/s, as an outside check's):
    /// each refined peak lies within 0.06 s of its rest. With one level for
    /// both sides (30 % of the recent range) the centres sat +-0.17 s off
    /// here, alternately (+-0.27 s on the outside check's sequence, whose
    /// frequency came out 16 % low).
    #[test]
    fn alternating_breath_depths_keep_the_peaks_at_the_rests() {
        let depth = |k: i64| if k % 2 == 0 { 0.04 } else { 0.014 };
        let ts: Vec<f64> = (0..60).map(|i| i as f64 / 4.0).collect();
        let ys: Vec<f64> = ts
            .iter()
            .map(|t| {
                // Breath k spans [2k, 2k + 2] s; c = 1 - depth sin^4 (flat tops).
                let k = (t / 2.0).floor() as i64;
                let s = (std::f64::consts::PI * (t / 2.0 - k as f64)).sin();
                1.0 - depth(k) * s.powi(4)
            })
            .collect();
        let p = run(&ts, &ys);
        assert!(p.len() >= 6, "{p:?}");
        for pk in &p[..p.len() - 1] {
            let rest = 2.0 * (pk.time_s / 2.0).round();
            assert!((pk.time_s - rest).abs() < 0.06, "{pk:?} (rest {rest} s)");
        }
    }

    /// One frame far off (c 0.6: an organ cut by the field of view) among
    /// breaths of depth 0.04 (rests every 2 s): the rests after it are still
    /// found. The range of the raw samples made the prominence 0.12, three
    /// times every breath's depth, for the next 10 s: no peak at all.
    #[test]
    fn one_frame_far_off_does_not_hide_the_breaths() {
        let ts: Vec<f64> = (0..72).map(|i| i as f64 / 8.0).collect();
        let ys: Vec<f64> = ts
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let s = (std::f64::consts::PI * t / 2.0).sin();
                if i == 20 {
                    0.6
                } else {
                    1.0 - 0.04 * s.powi(4)
                }
            })
            .collect();
        let p = run(&ts, &ys);
        let times: Vec<f64> = p.iter().map(|p| p.time_s).collect();
        assert_eq!(times.len(), 5, "{p:?}");
        for (got, rest) in times.iter().zip([0.0, 2.0, 4.0, 6.0, 8.0]) {
            assert!((got - rest).abs() < 0.1, "{times:?}");
        }
    }

    /// A cough's small maximum (c 0.976) 0.6 s before the rest (c = 1): the
    /// higher of two maxima closer than `min_spacing_s` is the peak (the
    /// small one was kept and the rest dropped, and with it the frequency).
    #[test]
    fn of_two_close_maxima_the_higher_is_the_peak() {
        let ys = [
            1.0, 0.99, 0.97, 0.96, 0.97, 0.976, 0.959, 0.99, 1.0, 0.99, 0.97, 0.96, 0.97, 0.99,
            1.0, 0.99, 0.97,
        ];
        let ts: Vec<f64> = (0..ys.len()).map(|i| i as f64 * 0.3).collect();
        let p = run(&ts, &ys);
        let times: Vec<f64> = p.iter().map(|p| p.sample_time_s).collect();
        assert_eq!(times.len(), 3, "{p:?}");
        for (got, want) in times.iter().zip([0.0, 2.4, 4.2]) {
            assert!((got - want).abs() < 1e-9, "{times:?}");
        }
    }

    #[test]
    fn pending_peak_at_end_of_stream() {
        let mut d = PeakDetector::new(PeakConfig::default());
        for (t, y) in [(0.0, 1.0), (1.0, 0.5), (2.0, 0.0), (3.0, 0.5), (4.0, 0.98)] {
            d.push(t, y);
        }
        // Still rising at the last sample: no maximum yet.
        assert!(d.pending().is_none());
        // Turned down, by less than the prominence: pending.
        d.push(5.0, 0.97);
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
