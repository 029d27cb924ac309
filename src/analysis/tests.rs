//! Synthetic feature-map sequences with known rhythm, depth and pattern.

use super::*;

/// Small deterministic generator (xorshift64*), uniform in [0, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Approximately standard normal (sum of 12 uniforms).
    fn normal(&mut self) -> f64 {
        (0..12).map(|_| self.next()).sum::<f64>() - 6.0
    }
}

/// Reference r and pattern p, centred, orthogonal and of equal norm, so that
/// Pearson(r, r + a p) = 1 / sqrt(1 + a^2) exactly.
fn orthogonal_pair(n: usize, rng: &mut Rng) -> (Vec<f64>, Vec<f64>) {
    let centre = |v: &mut Vec<f64>| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        v.iter_mut().for_each(|x| *x -= m);
    };
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    let mut r: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
    let mut p: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
    centre(&mut r);
    centre(&mut p);
    let k = dot(&p, &r) / dot(&r, &r);
    p.iter_mut().zip(&r).for_each(|(x, y)| *x -= k * y);
    let s = (dot(&r, &r) / dot(&p, &p)).sqrt();
    p.iter_mut().for_each(|x| *x *= s);
    // Offset r so the maps look like positive feature values.
    r.iter_mut().for_each(|x| *x += 10.0);
    (r, p)
}

/// Breathing amplitude: cycles of jittered period, a(t) = amp sin^2(pi tau / T_k);
/// returns per-frame amplitudes and the true mean frequency (cycles / duration).
fn breathing(
    fps: f64,
    cycles: usize,
    period: f64,
    jitter: f64,
    amp: f64,
    rng: &mut Rng,
) -> (Vec<f64>, f64) {
    let mut a = Vec::new();
    let mut duration = 0.0;
    for _ in 0..cycles {
        let t_k = period * (1.0 + jitter * (2.0 * rng.next() - 1.0));
        let frames = (t_k * fps).round() as usize;
        for i in 0..frames {
            let tau = i as f64 / frames as f64;
            a.push(amp * (std::f64::consts::PI * tau).sin().powi(2));
        }
        duration += frames as f64 / fps;
    }
    a.push(0.0); // ends at rest
    (a, cycles as f64 / duration)
}

fn push_same(ma: &mut MotionAnalysis, t: f64, m: &[f64]) -> AnalysisStep {
    ma.push(
        t,
        PerDescriptor {
            geodesic: m,
            curvature: m,
            elongation: m,
            distortion: m,
        },
    )
    .unwrap()
}

#[test]
fn noise_free_sequence_has_closed_form_depth_error_ratio_and_pattern() {
    let mut rng = Rng(7);
    let (r, p) = orthogonal_pair(342, &mut rng);
    let (a, true_hz) = breathing(8.0, 6, 4.0, 0.0, 0.75, &mut rng);
    let mut ma = MotionAnalysis::new(AnalysisConfig::default());
    let mut sum_a = 0.0;
    for (i, &ai) in a.iter().enumerate() {
        let f: Vec<f64> = r.iter().zip(&p).map(|(x, y)| x + ai * y).collect();
        let step = push_same(&mut ma, i as f64 / 8.0, &f);
        let c = step.corr.geodesic.unwrap();
        // Exact by construction (orthogonal centred r, p of equal norm); rounding only.
        assert!((c - 1.0 / (1.0 + ai * ai).sqrt()).abs() < 1e-12);
        sum_a += ai;
    }
    let depth = ma.depth().geodesic.unwrap();
    assert!((depth - (1.0 - 1.0 / (1.0f64 + 0.75 * 0.75).sqrt())).abs() < 1e-12);
    // Every revisit is exact: error ratio 0 up to rounding.
    assert!(ma.error_ratio().curvature.unwrap() < 1e-12);
    let hz = ma.frequency().unwrap().hz;
    assert!((hz - true_hz).abs() / true_hz < 1e-9, "{hz} vs {true_hz}");
    // Pattern: mean_t |a(t) p_i| = mean(a) |p_i|.
    let mean_a = sum_a / a.len() as f64;
    let pat = ma.motion_pattern().unwrap().elongation;
    for (v, pi) in pat.iter().zip(&p) {
        assert!((v - mean_a * pi.abs()).abs() < 1e-9);
    }
}

#[test]
fn a_reference_after_failed_frames_is_not_a_rest_peak() {
    // The first 5 frames failed: the reference is frame 5, 0.625 s into the
    // first breath. Its own maximum (c = 1) counted as a rest peak made the
    // first interval 3.375 s instead of 4 s; with 3 breaths (two intervals)
    // the median was 8 % off. Without it the rests at 4 and 8 s give one
    // interval: not estimable at min_cycles 2 rather than biased; with 4
    // breaths, two exact intervals.
    let mut rng = Rng(11);
    let (r, p) = orthogonal_pair(300, &mut rng);
    for (cycles, expect) in [(3, None), (4, Some(0.25))] {
        let (a, _) = breathing(8.0, cycles, 4.0, 0.0, 0.75, &mut rng);
        let mut ma = MotionAnalysis::new(AnalysisConfig::default());
        ma.reference_not_at_rest();
        for (i, &ai) in a.iter().enumerate().skip(5) {
            let f: Vec<f64> = r.iter().zip(&p).map(|(x, y)| x + ai * y).collect();
            push_same(&mut ma, i as f64 / 8.0, &f);
        }
        let hz = ma.frequency().map(|f| f.hz);
        match expect {
            None => assert!(hz.is_none(), "{cycles} breaths: {hz:?}"),
            Some(truth) => {
                let hz = hz.expect("estimable");
                assert!((hz - truth).abs() < 1e-9, "{cycles} breaths: {hz}");
            }
        }
    }
}

#[test]
fn error_ratio_needs_a_revisited_rest() {
    // One 4 s breath at 8 fps on a slow drift: a(i) = 0.75 sin^2(pi i / 32)
    // + 0.2 i / 32, so c = 1 / sqrt(1 + a^2) exactly (orthogonal pair). The
    // revisit is frame 32 (a = 0.2, the lowest a after the trough).
    let mut rng = Rng(5);
    let (r, p) = orthogonal_pair(300, &mut rng);
    let a = |i: usize| {
        let t = i as f64 / 32.0;
        0.75 * (std::f64::consts::PI * t).sin().powi(2) + 0.2 * t
    };
    let run = |frames: usize| {
        let mut ma = MotionAnalysis::new(AnalysisConfig::default());
        for i in 0..frames {
            let f: Vec<f64> = r.iter().zip(&p).map(|(x, y)| x + a(i) * y).collect();
            push_same(&mut ma, i as f64 / 8.0, &f);
        }
        ma
    };
    // 25 frames end mid-exhale (c still rising at the last frame): no revisit.
    // (1 - c at the last frame, 0.04, was reported.)
    let ma = run(25);
    assert_eq!(ma.error_ratio(), PerDescriptor::default());
    assert!(ma.depth().geodesic.is_some());
    // Two frames past the rest: c has turned down there (by less than the
    // prominence, so the maximum is pending, not confirmed).
    let ma = run(35);
    let truth = 1.0 - 1.0 / (1.0f64 + 0.2 * 0.2).sqrt();
    for d in Descriptor::ALL {
        let er = ma.error_ratio().get(d).expect("a revisit");
        // Exact by construction; rounding only.
        assert!((er - truth).abs() < 1e-12, "{d:?}: {er} vs {truth}");
    }
}

#[test]
fn every_error_ratio_is_taken_at_the_rests_of_the_frequency_descriptor() {
    // Breaths of 32 frames at 8 fps, rests at frames 0, 32, 64, 96. Geodesic
    // (the frequency descriptor) a(i) = 0.75 sin^2(pi i / 32): c = 1 at each
    // rest. Curvature b(i) = 0.3 - 0.2 sin^2(pi i / 32) after the reference
    // (b(0) = 0): its own c peaks mid-breath (b = 0.1) and is lowest at the
    // rests (b = 0.3), as curvature's c on 2 mm voxels was. Its maxima are
    // not revisits of the rest: the error ratio is 1 - c at the rest frame.
    let mut rng = Rng(11);
    let (r, p) = orthogonal_pair(300, &mut rng);
    let s2 = |i: usize| (std::f64::consts::PI * i as f64 / 32.0).sin().powi(2);
    let run = |frames: usize| {
        let mut ma = MotionAnalysis::new(AnalysisConfig::default());
        for i in 0..frames {
            let b = if i == 0 { 0.0 } else { 0.3 - 0.2 * s2(i) };
            let g: Vec<f64> = r
                .iter()
                .zip(&p)
                .map(|(x, y)| x + 0.75 * s2(i) * y)
                .collect();
            let c: Vec<f64> = r.iter().zip(&p).map(|(x, y)| x + b * y).collect();
            let maps = PerDescriptor {
                geodesic: &g[..],
                curvature: &c[..],
                elongation: &g[..],
                distortion: &c[..],
            };
            ma.push(i as f64 / 8.0, maps).unwrap();
        }
        ma
    };
    let at_rest = 1.0 - 1.0 / (1.0f64 + 0.3 * 0.3).sqrt();
    // 110 frames: the rest at frame 96 confirmed; 98: still pending there.
    for frames in [110, 98] {
        let er = run(frames).error_ratio();
        // Exact by construction; rounding only. (Each descriptor's own last
        // maximum gave curvature 1 - 1/sqrt(1.01) = 0.005, mid-breath.)
        assert!(er.geodesic.unwrap().abs() < 1e-12, "{frames}: {er:?}");
        assert!(er.elongation.unwrap().abs() < 1e-12, "{frames}: {er:?}");
        for c in [er.curvature.unwrap(), er.distortion.unwrap()] {
            assert!((c - at_rest).abs() < 1e-12, "{frames}: {c} vs {at_rest}");
        }
    }
    // Before the first revisit (mid-exhale): none, curvature's own
    // mid-breath maximum included.
    assert_eq!(run(25).error_ratio(), PerDescriptor::default());
}

#[test]
fn jittered_noisy_rhythm_within_two_percent() {
    // 5 % period jitter, per-vertex noise of 10 % of the pattern amplitude at
    // every frame (segmentation noise on the maps); 12 cycles at 8 fps.
    // 2 % is the tolerance; the median of 11 jittered intervals is within
    // about 1 % of the mean frequency for this jitter.
    let mut rng = Rng(2024);
    let (r, p) = orthogonal_pair(350, &mut rng);
    let (a, true_hz) = breathing(8.0, 12, 4.0, 0.05, 0.75, &mut rng);
    let mut ma = MotionAnalysis::new(AnalysisConfig::default());
    let mut peaks = 0;
    for (i, &ai) in a.iter().enumerate() {
        let f: Vec<f64> = r
            .iter()
            .zip(&p)
            .map(|(x, y)| x + ai * y + 0.1 * rng.normal())
            .collect();
        // A refined time of the last peak is not another peak.
        let step = push_same(&mut ma, i as f64 / 8.0, &f);
        peaks += step.peak.is_some_and(|p| !p.replaces) as usize;
    }
    // One peak per cycle boundary: the reference and the 11 confirmed revisits.
    assert_eq!(peaks, 12);
    let est = ma.frequency().unwrap();
    let rel = (est.hz - true_hz).abs() / true_hz;
    assert!(rel < 0.02, "estimate {est:?} truth {true_hz} rel {rel}");
    assert_eq!(est.cycles, 11);
    assert!(est.period_spread_s < 0.5);
    assert!(ma.depth().geodesic.unwrap() > 0.15);
    // Noise keeps c(rest) slightly below 1: error ratio small but positive.
    let er = ma.error_ratio().geodesic.unwrap();
    assert!(er > 0.0 && er < 0.05, "{er}");
}

#[test]
fn memory_is_bounded_by_history() {
    let mut ma = MotionAnalysis::new(AnalysisConfig {
        peak_history: 8,
        ..AnalysisConfig::default()
    });
    let mut rng = Rng(3);
    let (r, p) = orthogonal_pair(20, &mut rng);
    let (a, _) = breathing(8.0, 100, 2.0, 0.0, 0.5, &mut rng);
    for (i, &ai) in a.iter().enumerate() {
        let f: Vec<f64> = r.iter().zip(&p).map(|(x, y)| x + ai * y).collect();
        push_same(&mut ma, i as f64 / 8.0, &f);
    }
    assert_eq!(ma.peak_times().len(), 8);
    assert_eq!(ma.frequency().unwrap().cycles, 7);
    assert!((ma.frequency().unwrap().hz - 0.5).abs() < 1e-9);
}

#[test]
fn rejects_wrong_length_and_non_finite_without_changing_state() {
    let mut ma = MotionAnalysis::new(AnalysisConfig::default());
    push_same(&mut ma, 0.0, &[1.0, 2.0, 3.0]);
    let bad = ma.push(
        0.1,
        PerDescriptor {
            geodesic: &[1.0, 2.0][..],
            curvature: &[1.0, 2.0, 3.0],
            elongation: &[1.0, 2.0, 3.0],
            distortion: &[1.0, 2.0, 3.0],
        },
    );
    assert_eq!(
        bad.unwrap_err().to_string(),
        "geodesic map has 2 values, reference has 3"
    );
    let nan = ma.push(
        0.1,
        PerDescriptor {
            geodesic: &[1.0, 2.0, 3.0][..],
            curvature: &[1.0, f64::NAN, 3.0],
            elongation: &[1.0, 2.0, 3.0],
            distortion: &[1.0, 2.0, 3.0],
        },
    );
    assert!(matches!(nan, Err(AnalysisError::NonFinite("curvature"))));
    assert_eq!(ma.frames(), 1);
}

/// Geodesic c(t) recorded from the pipeline (light tracker: 200 vertices, 6
/// time points, 15 iterations) on `organflow simulate --shape bladder
/// --spacing 2 --breath-hz 0.5 --cycles 4 --noise 0.05 --seed 11` (5 % jitter):
/// rests at frames 0, 15, 31, 47, 63 (8 fps), true 0.508 Hz. c has 0.04-0.05
/// breaths on a 0.012-per-cycle downward drift, flat tops and 0.01 noise.
const PIPELINE_GEODESIC_C: [f64; 64] = [
    1.0000, 0.9775, 0.9689, 0.9527, 0.9493, 0.9388, 0.9249, 0.9344, 0.9255, 0.9303, 0.9380, 0.9455,
    0.9545, 0.9645, 0.9634, 0.9643, 0.9607, 0.9559, 0.9487, 0.9406, 0.9289, 0.9110, 0.9093, 0.9064,
    0.9062, 0.9059, 0.9071, 0.9367, 0.9365, 0.9455, 0.9532, 0.9521, 0.9517, 0.9452, 0.9395, 0.9269,
    0.9020, 0.8833, 0.8808, 0.8837, 0.8787, 0.8847, 0.8904, 0.9150, 0.9145, 0.9217, 0.9308, 0.9262,
    0.9218, 0.9227, 0.9072, 0.8918, 0.8803, 0.8630, 0.8716, 0.8696, 0.8651, 0.8657, 0.8795, 0.8946,
    0.9037, 0.9124, 0.9154, 0.9136,
];

#[test]
fn recorded_pipeline_series_gives_frequency_within_two_percent() {
    let mut det = PeakDetector::new(PeakConfig::default());
    let mut freq = FrequencyEstimator::new(16, 2);
    det.push_reference(0.0, PIPELINE_GEODESIC_C[0]);
    let mut peaks = vec![];
    for (i, &c) in PIPELINE_GEODESIC_C.iter().enumerate().skip(1) {
        if let Some(p) = det.push(i as f64 / 8.0, c) {
            freq.add(&p);
            if p.replaces {
                peaks.pop();
            }
            peaks.push(p.time_s);
        }
    }
    // The reference and the rests at 1.875, 3.875, 5.875 s (the last rest is
    // the last frame: pending); each within a frame (0.125 s).
    assert_eq!(peaks.len(), 4, "{peaks:?}");
    for (p, rest) in peaks.iter().zip([0.0, 1.875, 3.875, 5.875]) {
        assert!((p - rest).abs() < 0.125, "{peaks:?}");
    }
    let truth = 4.0 / (63.0 / 8.0);
    let hz = freq.estimate().unwrap().hz;
    assert!((hz - truth).abs() / truth < 0.02, "{hz} vs {truth}");
    assert!(det.pending().is_some_and(|p| p.sample_time_s > 7.5));
}

/// A nearly constant reference map (a ball's curvature: CV 1.7 %) is named
/// with its coefficient of variation; a map with a shape (CV 20 %) and the
/// other descriptors are not.
#[test]
fn nearly_constant_reference_maps_are_named() {
    let n = 200;
    let shaped: Vec<f64> = (0..n)
        .map(|i| 1.0 + 0.2 * ((i as f64) * 0.7).sin() * 2f64.sqrt())
        .collect();
    let flat: Vec<f64> = (0..n)
        .map(|i| 0.1 * (1.0 + 0.017 * ((i as f64) * 0.7).sin() * 2f64.sqrt()))
        .collect();
    let zeros = vec![0.0; n];
    let mut ma = MotionAnalysis::new(AnalysisConfig::default());
    assert!(
        ma.flat_references().is_empty(),
        "nothing before the reference"
    );
    ma.push(
        0.0,
        PerDescriptor {
            geodesic: &shaped,
            curvature: &flat,
            elongation: &shaped,
            distortion: &zeros,
        },
    )
    .unwrap();
    let f = ma.flat_references();
    assert_eq!(f.len(), 2, "{f:?}");
    assert_eq!(f[0].0, Descriptor::Curvature);
    // sin over many periods has rms 1/sqrt(2): the CV is 1.7 % to 1 %.
    assert!((f[0].1 - 0.017).abs() < 0.0005, "{f:?}");
    assert_eq!(f[1], (Descriptor::Distortion, 0.0));
}

#[test]
fn a_flat_top_half_a_breath_after_the_last_rest_is_not_a_rest() {
    // Breaths of 32 frames at 8 fps, a(i) = 0.75 sin^2(pi i / 32): rests
    // (c = 1) at frames 0, 32, 64, 96. The data end at frame 119 while c
    // still rises, after a one-frame dip (a up by 0.01 at the last frame):
    // frame 118 is a pending maximum, 2.75 s after the rest at 12 s, where
    // the rhythm (4 s) puts none; its 1 - c = 0.11 was every error ratio.
    let mut rng = Rng(17);
    let (r, p) = orthogonal_pair(300, &mut rng);
    let s2 = |i: usize| (std::f64::consts::PI * i as f64 / 32.0).sin().powi(2);
    let mut ma = MotionAnalysis::new(AnalysisConfig::default());
    for i in 0..120 {
        let a = if i == 119 {
            0.75 * s2(118) + 0.01
        } else {
            0.75 * s2(i)
        };
        let f: Vec<f64> = r.iter().zip(&p).map(|(x, y)| x + a * y).collect();
        push_same(&mut ma, i as f64 / 8.0, &f);
    }
    assert!(ma.rests.pending().is_some(), "the flat top is pending");
    let period = ma.frequency().expect("three breaths").period_s;
    assert!((period - 4.0).abs() < 1e-9, "period {period}");
    let er = ma.error_ratio();
    for d in Descriptor::ALL {
        // The rest at frame 96: c = 1 exactly, up to rounding.
        let e = er.get(d).expect("a revisit");
        assert!(e.abs() < 1e-12, "{d:?}: {e}");
    }
}
