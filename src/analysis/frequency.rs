//! Respiratory frequency from the times of the last K maxima of c(t).

use ringbuf::traits::{Consumer, RingBuffer};
use ringbuf::HeapRb;
use serde::{Deserialize, Serialize};

/// Relative distance to the median interval within which an interval is a
/// regular breath (breath-to-breath variability is 5-15 %; a split or missed
/// peak changes an interval by 50 % or more).
pub(crate) const INLIER: f64 = 0.25;

/// The current frequency estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrequencyEstimate {
    /// f_r = 1 / T, Hz.
    pub hz: f64,
    /// T = mean of the intervals between successive peaks that lie within
    /// 25 % of their median (robust to a spurious or missed peak), s.
    pub period_s: f64,
    /// Spread of the intervals: 1.4826 x their median absolute deviation
    /// (a robust standard deviation), s.
    pub period_spread_s: f64,
    /// Number of intervals (cycles) the estimate uses (the inliers).
    pub cycles: usize,
}

/// Keeps the last K peak times in a ring buffer (bounded memory) and gives
/// f_r = 1 / T, T the median-gated mean successive interval (METHOD.md §4).
pub struct FrequencyEstimator {
    times: HeapRb<f64>,
    min_cycles: usize,
}

impl std::fmt::Debug for FrequencyEstimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrequencyEstimator")
            .field("times", &self.peak_times())
            .field("min_cycles", &self.min_cycles)
            .finish()
    }
}

impl FrequencyEstimator {
    /// Remembers the last `history` (>= 2) peak times; estimates once
    /// `min_cycles` (>= 1) intervals are known.
    pub fn new(history: usize, min_cycles: usize) -> Self {
        FrequencyEstimator {
            times: HeapRb::new(history.max(2)),
            min_cycles: min_cycles.max(1),
        }
    }

    /// Records a peak time (s, increasing); the oldest is forgotten when full.
    pub fn push(&mut self, time_s: f64) {
        self.times.push_overwrite(time_s);
    }

    /// Adds a peak's time, or puts it in place of the last one when the peak
    /// [`replaces`](crate::analysis::Peak::replaces) it (a refined time, or a
    /// higher maximum too close to it).
    pub fn add(&mut self, peak: &crate::analysis::Peak) {
        match self.times.iter_mut().last() {
            Some(last) if peak.replaces => *last = peak.time_s,
            _ => self.push(peak.time_s),
        }
    }

    /// Peak times remembered, oldest first.
    pub fn peak_times(&self) -> Vec<f64> {
        self.times.iter().copied().collect()
    }

    /// The estimate, or `None` with fewer than `min_cycles` intervals.
    pub fn estimate(&self) -> Option<FrequencyEstimate> {
        let t: Vec<f64> = self.times.iter().copied().collect();
        let mut iv: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
        if iv.len() < self.min_cycles {
            return None;
        }
        let med = median(&mut iv);
        if med <= 0.0 {
            return None;
        }
        let mut dev: Vec<f64> = iv.iter().map(|x| (x - med).abs()).collect();
        let spread = 1.4826 * median(&mut dev);
        // T: mean of the intervals within INLIER of the median. The median
        // rejects a spurious or missed peak (METHOD.md §4); averaging the
        // consistent intervals then gives the mean rate, which the median of a
        // few jittered intervals misses by up to the jitter.
        let inliers: Vec<f64> = iv
            .iter()
            .copied()
            .filter(|x| (x - med).abs() <= INLIER * med)
            .collect();
        // Scattered intervals can leave fewer than min_cycles near their
        // median (none for 1 and 3 s: the median 2 is 50 % off both), which
        // once gave a NaN frequency: no consistent rhythm yet.
        if inliers.len() < self.min_cycles {
            return None;
        }
        let period_s = inliers.iter().sum::<f64>() / inliers.len() as f64;
        Some(FrequencyEstimate {
            hz: 1.0 / period_s,
            period_s,
            period_spread_s: spread,
            cycles: inliers.len(),
        })
    }
}

/// Median (mean of the two middle values for an even count); sorts `x`.
pub(crate) fn median(x: &mut [f64]) -> f64 {
    x.sort_by(f64::total_cmp);
    let n = x.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        x[n / 2]
    } else {
        0.5 * (x[n / 2 - 1] + x[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_interval_resists_one_outlier_and_forgets_old_peaks() {
        let mut f = FrequencyEstimator::new(5, 2);
        f.push(0.0);
        f.push(4.0);
        assert!(f.estimate().is_none(), "one interval < min_cycles");
        // Intervals 4, 4, 1 (a spurious early peak), 3: median 3.5; the
        // inliers (within 25 %) 4, 4, 3 average 11 / 3.
        for t in [8.0, 9.0, 12.0] {
            f.push(t);
        }
        let e = f.estimate().unwrap();
        assert_eq!(e.cycles, 3);
        assert!((e.period_s - 11.0 / 3.0).abs() < 1e-12, "{e:?}");
        // Capacity 5: pushing two more drops 0 and 4; intervals 1, 3, 4, 4,
        // then 3, 4, 4, 4 -> mean 15 / 4.
        f.push(16.0);
        f.push(20.0);
        assert_eq!(f.peak_times(), vec![8.0, 9.0, 12.0, 16.0, 20.0]);
        f.push(24.0);
        let e = f.estimate().unwrap();
        assert!((e.period_s - 3.75).abs() < 1e-12, "{e:?}");
        assert_eq!(e.cycles, 4);
    }

    #[test]
    fn scattered_intervals_are_not_a_rhythm() {
        // Intervals 1 and 3 s: their median (2) has neither within 25 %.
        let mut f = FrequencyEstimator::new(16, 2);
        for t in [0.0, 1.0, 4.0] {
            f.push(t);
        }
        assert_eq!(f.estimate(), None);
    }
}
