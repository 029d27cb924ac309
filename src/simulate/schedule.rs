//! Breathing timeline: cycles of an integer number of frames with seeded
//! cycle-to-cycle jitter of period and depth, and the phase of every frame.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// A counter-based random number: a SplitMix64 hash of `parts`, uniform in
/// [0, 1). Hand-written (a close call against `rand`) because a counter-based
/// generator gives each (seed, frame, voxel) its own number independent of
/// evaluation order, and its output can never change with a crate upgrade.
pub fn uniform(parts: &[u64]) -> f64 {
    let mut h = 0x9E37_79B9_7F4A_7C15u64;
    for &p in parts {
        h = splitmix(h ^ p);
    }
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Stream tags keeping the uses of one seed apart.
pub(crate) const TAG_PERIOD: u64 = 1;
pub(crate) const TAG_DEPTH: u64 = 2;
pub(crate) const TAG_NOISE: u64 = 3;

/// One breathing cycle of the timeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cycle {
    /// Index of its first frame (a rest frame, phase 0).
    pub start_frame: usize,
    /// Its number of frames (rest to just before the next rest).
    pub frames: usize,
    /// Its frequency fps / frames, Hz.
    pub hz: f64,
    /// Its depth (multiplies the region log-scalings).
    pub depth: f64,
}

/// Frames per cycle without jitter: fps / breath_hz rounded to an integer so
/// that every cycle starts exactly on a frame.
pub fn base_frames_per_cycle(fps: f64, breath_hz: f64) -> usize {
    (fps / breath_hz).round().max(1.0) as usize
}

/// Cycles covering at least `min_frames` frames (or exactly `n_cycles` when
/// given): lengths round(N (1 + jitter u)) and depths depth (1 + jitter u')
/// with u, u' uniform in [-1, 1] drawn from (seed, cycle).
pub fn cycles(
    fps: f64,
    breath_hz: f64,
    depth: f64,
    jitter: f64,
    seed: u64,
    n_cycles: Option<usize>,
    min_frames: usize,
) -> Vec<Cycle> {
    let base = base_frames_per_cycle(fps, breath_hz) as f64;
    let mut out: Vec<Cycle> = Vec::new();
    let mut start = 0usize;
    loop {
        let done = match n_cycles {
            Some(k) => out.len() >= k,
            None => start >= min_frames,
        };
        if done {
            return out;
        }
        let k = out.len() as u64;
        let u = 2.0 * uniform(&[seed, TAG_PERIOD, k]) - 1.0;
        let v = 2.0 * uniform(&[seed, TAG_DEPTH, k]) - 1.0;
        // At least 4 frames keep rest, mid-inhale, peak and mid-exhale apart.
        let frames = ((base * (1.0 + jitter * u)).round() as usize).max(4);
        out.push(Cycle {
            start_frame: start,
            frames,
            hz: fps / frames as f64,
            depth: depth * (1.0 + jitter * v),
        });
        start += frames;
    }
}

/// Phase in [0, 1] of frame `j` of an `n`-frame cycle: (1 - cos(2 pi j / n)) / 2,
/// rising smoothly from rest (0) to maximal inspiration (1) at mid-cycle and
/// back; exactly 1 at j = n / 2 for even n.
pub fn phase(j: usize, n: usize) -> f64 {
    if 2 * j == n {
        return 1.0;
    }
    0.5 * (1.0 - (2.0 * PI * j as f64 / n as f64).cos())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_is_in_range_and_spread() {
        // 10^4 draws: the mean of U(0,1) is 0.5 +- 3 sigma = 0.0087.
        let n = 10_000u64;
        let mut sum = 0.0;
        for i in 0..n {
            let x = uniform(&[7, i]);
            assert!((0.0..1.0).contains(&x));
            sum += x;
        }
        assert!((sum / n as f64 - 0.5).abs() < 0.0087);
    }

    #[test]
    fn phase_rises_to_one_and_returns() {
        assert_eq!(phase(0, 32), 0.0);
        assert_eq!(phase(16, 32), 1.0);
        assert!((phase(8, 32) - 0.5).abs() < 1e-12);
        assert!((phase(24, 32) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn cycles_without_jitter_have_the_base_length() {
        let c = cycles(8.0, 0.25, 1.0, 0.0, 3, Some(3), 0);
        assert_eq!(c.len(), 3);
        assert!(c
            .iter()
            .all(|c| c.frames == 32 && c.depth == 1.0 && c.hz == 0.25));
        assert_eq!(c[2].start_frame, 64);
        // Frame-count mode covers at least the frames asked for.
        let c = cycles(8.0, 0.3, 1.0, 0.1, 3, None, 100);
        assert!(c.iter().map(|c| c.frames).sum::<usize>() >= 100);
    }
}
