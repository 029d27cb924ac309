//! Online motion characterisation of a feature-map sequence (METHOD.md §4):
//! correlation c(t) of each descriptor with the reference frame, deformation
//! depth, error ratio, respiratory frequency from the maxima of c(t), and the
//! motion pattern maps. Pure, no I/O; memory is a few maps per descriptor and
//! the last K peak times, whatever the number of frames.

mod frequency;
mod peaks;
mod pearson;

pub(crate) use frequency::median;
pub use frequency::{FrequencyEstimate, FrequencyEstimator};
pub use peaks::{Peak, PeakConfig, PeakDetector};
pub use pearson::OnlinePearson;

use serde::{Deserialize, Serialize};

/// Below this coefficient of variation (std / |mean|) a reference map is
/// nearly constant, and Pearson's c of the later maps with it is set by
/// noise: on a simulated ball the curvature and geodesic maps have 1.7 % and
/// 1.3 % (curvature's c fell to -0.25 on a noise-free 2 mm sequence), the
/// ball with a bump's geodesic map 3.8 % (its depth read 0.82); on bladders,
/// domes, beans, discs, pears and tubes every map has 6.5 % or more.
pub const FLAT_MAP_CV: f64 = 0.05;

/// The four descriptors whose maps are correlated with the reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Descriptor {
    /// The geodesic shape feature f = R / (L0 + L1).
    Geodesic,
    /// Mean curvature H.
    Curvature,
    /// Elongation; correlated on the mean neighbour distance d(t).
    Elongation,
    /// Distortion; correlated on the maximal dihedral angle theta(t).
    Distortion,
}

impl Descriptor {
    /// All four, in output order.
    pub const ALL: [Descriptor; 4] = [
        Descriptor::Geodesic,
        Descriptor::Curvature,
        Descriptor::Elongation,
        Descriptor::Distortion,
    ];

    /// Lower-case name used in the JSON outputs.
    pub fn name(self) -> &'static str {
        match self {
            Descriptor::Geodesic => "geodesic",
            Descriptor::Curvature => "curvature",
            Descriptor::Elongation => "elongation",
            Descriptor::Distortion => "distortion",
        }
    }
}

/// One value per descriptor (serialised as an object with the four names).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PerDescriptor<T> {
    /// Geodesic feature.
    pub geodesic: T,
    /// Mean curvature.
    pub curvature: T,
    /// Elongation (neighbour distance).
    pub elongation: T,
    /// Distortion (maximal dihedral angle).
    pub distortion: T,
}

impl<T> PerDescriptor<T> {
    /// Builds from a function of the descriptor.
    pub fn from_fn(mut f: impl FnMut(Descriptor) -> T) -> Self {
        PerDescriptor {
            geodesic: f(Descriptor::Geodesic),
            curvature: f(Descriptor::Curvature),
            elongation: f(Descriptor::Elongation),
            distortion: f(Descriptor::Distortion),
        }
    }

    /// The value of descriptor `d`.
    pub fn get(&self, d: Descriptor) -> &T {
        match d {
            Descriptor::Geodesic => &self.geodesic,
            Descriptor::Curvature => &self.curvature,
            Descriptor::Elongation => &self.elongation,
            Descriptor::Distortion => &self.distortion,
        }
    }

    /// The value of descriptor `d`, mutably.
    pub fn get_mut(&mut self, d: Descriptor) -> &mut T {
        match d {
            Descriptor::Geodesic => &mut self.geodesic,
            Descriptor::Curvature => &mut self.curvature,
            Descriptor::Elongation => &mut self.elongation,
            Descriptor::Distortion => &mut self.distortion,
        }
    }

    /// Applies `f` to each value.
    pub fn map<'a, U>(&'a self, mut f: impl FnMut(Descriptor, &'a T) -> U) -> PerDescriptor<U> {
        PerDescriptor::from_fn(|d| f(d, self.get(d)))
    }
}

/// Parameters of the online analysis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnalysisConfig {
    /// Descriptor whose c(t) maxima give the respiratory frequency (the paper: geodesic).
    pub frequency_descriptor: Descriptor,
    /// Peak detector thresholds (applied to the frequency descriptor's c(t)).
    pub peaks: PeakConfig,
    /// K: number of most recent peak times kept for the frequency.
    pub peak_history: usize,
    /// Intervals needed before a frequency is reported.
    pub min_cycles: usize,
}

impl Default for AnalysisConfig {
    fn default() -> Self {
        AnalysisConfig {
            frequency_descriptor: Descriptor::Geodesic,
            peaks: PeakConfig::default(),
            peak_history: 16,
            min_cycles: 2,
        }
    }
}

/// Largest `peak_history`: 1000 breaths are over an hour at 0.25 Hz (the
/// frequency follows the last K; 10^15 asked for 8 PB).
pub const MAX_PEAK_HISTORY: usize = 1000;

impl AnalysisConfig {
    /// Checks every setting (keys without the `analysis.` prefix).
    pub fn validate(&self) -> Result<(), crate::bounds::BadValue> {
        use crate::bounds::count;
        count(
            "min_cycles",
            self.min_cycles,
            1..=MAX_PEAK_HISTORY - 1,
            "intervals needed for a frequency",
        )?;
        // K peak times give K - 1 intervals: fewer than min_cycles + 1 never
        // give a frequency.
        count(
            "peak_history",
            self.peak_history,
            self.min_cycles + 1..=MAX_PEAK_HISTORY,
            &format!(
                "peak times kept; K of them give K - 1 intervals and analysis.min_cycles = {} \
                 are needed",
                self.min_cycles
            ),
        )?;
        self.peaks.validate().map_err(|e| e.in_section("peaks"))
    }
}

/// Errors of the analysis.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AnalysisError {
    /// A map has a different vertex count than the reference.
    #[error("{descriptor} map has {got} values, reference has {expected}")]
    Length {
        /// Descriptor name.
        descriptor: &'static str,
        /// Reference vertex count.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A map contains NaN or infinite values.
    #[error("{0} map has non-finite values")]
    NonFinite(&'static str),
}

/// What one frame added.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnalysisStep {
    /// c(t) per descriptor (`None` when undefined: constant map).
    pub corr: PerDescriptor<Option<f64>>,
    /// Peak of the frequency descriptor confirmed by this frame, or the
    /// last one again with its refined time ([`Peak::replaces`]).
    pub peak: Option<Peak>,
    /// Current frequency estimate.
    pub frequency: Option<FrequencyEstimate>,
}

/// State of one descriptor.
#[derive(Debug, Clone)]
struct Channel {
    reference: Vec<f64>,
    pearson: Option<OnlinePearson>,
    min_c: Option<f64>,
    /// Running mean of |F(t) - F(0)| per vertex.
    pattern: Vec<f64>,
}

/// Online analysis of a sequence of feature maps; the first frame pushed is
/// the reference (rest) shape F(0).
#[derive(Debug)]
pub struct MotionAnalysis {
    cfg: AnalysisConfig,
    channels: Option<PerDescriptor<Channel>>,
    frequency: FrequencyEstimator,
    /// Maxima of the frequency descriptor's c(t): the rests, for the
    /// frequency and every descriptor's error ratio.
    rests: PeakDetector,
    frames: usize,
    reference_time: f64,
    /// The reference's c = 1 maximum is a rest peak of the frequency (the
    /// sequence starts at rest); not when earlier frames failed.
    reference_at_rest: bool,
    /// Every descriptor's c at the frequency descriptor's current maximum
    /// candidate (its time first): the rest revisit it may confirm.
    rest_candidate: Option<(f64, PerDescriptor<Option<f64>>)>,
    /// Every descriptor's c at the last confirmed rest revisit after the reference.
    last_rest: Option<PerDescriptor<Option<f64>>>,
}

/// The maximum of c still pending at the end of the data ([`PeakDetector::pending`])
/// when it can be a rest: once the rhythm is known, only within 25 %
/// of a period after the last peak. A sequence that ends mid-exhale with
/// c levelling off for a frame (2 mm voxels, 3 % boundary noise: a dip of
/// 1e-5 half a period after the last rest) gave its flat top as the rest,
/// and 1 - c there as every error ratio (geodesic 0.019 instead of 0.004).
pub fn pending_rest(rests: &PeakDetector, frequency: &FrequencyEstimator) -> Option<Peak> {
    let p = rests.pending()?;
    let in_rhythm = match (frequency.estimate(), frequency.peak_times().last()) {
        (Some(e), Some(&last)) => {
            ((p.time_s - last) - e.period_s).abs() <= frequency::INLIER * e.period_s
        }
        _ => true,
    };
    in_rhythm.then_some(p)
}

impl MotionAnalysis {
    /// An analysis waiting for its reference frame.
    pub fn new(cfg: AnalysisConfig) -> Self {
        let frequency = FrequencyEstimator::new(cfg.peak_history, cfg.min_cycles);
        let rests = PeakDetector::new(cfg.peaks.clone());
        MotionAnalysis {
            cfg,
            channels: None,
            frequency,
            rests,
            frames: 0,
            reference_time: 0.0,
            reference_at_rest: true,
            rest_candidate: None,
            last_rest: None,
        }
    }

    /// Says, before the first frame is pushed, that the reference will not be
    /// the sequence's first frame (those before it failed): its phase is then
    /// unknown, and the maximum of c at its own time (c = 1 by definition)
    /// is left out of the respiratory intervals. Counted as a peak, a
    /// mid-breath reference shortened the first interval (5 failed frames of
    /// a 3.9 s breath: 3.25 s, +9 % on the frequency).
    pub fn reference_not_at_rest(&mut self) {
        if self.frames == 0 {
            self.reference_at_rest = false;
        }
    }

    /// The configuration.
    pub fn config(&self) -> &AnalysisConfig {
        &self.cfg
    }

    /// Frames pushed (the reference included).
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Adds the maps of the frame at `time_s`. The maps of one frame are
    /// checked before any state changes, so a rejected frame leaves no trace.
    pub fn push(
        &mut self,
        time_s: f64,
        maps: PerDescriptor<&[f64]>,
    ) -> Result<AnalysisStep, AnalysisError> {
        for d in Descriptor::ALL {
            let m = maps.get(d);
            if !m.iter().all(|v| v.is_finite()) {
                return Err(AnalysisError::NonFinite(d.name()));
            }
            if let Some(ch) = &self.channels {
                let expected = ch.get(d).reference.len();
                if m.len() != expected {
                    return Err(AnalysisError::Length {
                        descriptor: d.name(),
                        expected,
                        got: m.len(),
                    });
                }
            }
        }
        self.frames += 1;
        let n = self.frames as f64;
        let channels = self.channels.get_or_insert_with(|| {
            self.reference_time = time_s;
            maps.map(|_, m| Channel {
                reference: m.to_vec(),
                pearson: OnlinePearson::new(m),
                min_c: None,
                pattern: vec![0.0; m.len()],
            })
        });
        let mut peak = None;
        let mut rest_confirmed = None;
        let mut corr = PerDescriptor::default();
        for d in Descriptor::ALL {
            let ch = channels.get_mut(d);
            let m = maps.get(d);
            for ((p, v), r) in ch.pattern.iter_mut().zip(m.iter()).zip(&ch.reference) {
                *p += ((v - r).abs() - *p) / n;
            }
            let c = ch.pearson.as_ref().and_then(|p| p.correlate(m));
            if let Some(c) = c {
                ch.min_c = Some(ch.min_c.map_or(c, |m: f64| m.min(c)));
                if d == self.cfg.frequency_descriptor {
                    if self.frames == 1 {
                        self.rests.push_reference(time_s, c);
                    } else if let Some(pk) = self.rests.push(time_s, c) {
                        let at_reference = pk.sample_time_s <= self.reference_time;
                        if !at_reference {
                            rest_confirmed = Some(pk.sample_time_s);
                        }
                        if self.reference_at_rest || !at_reference {
                            self.frequency.add(&pk);
                            peak = Some(pk);
                        }
                    }
                }
            }
            *corr.get_mut(d) = c;
        }
        // The rests are the frequency descriptor's maxima for every
        // descriptor: curvature's and distortion's own maxima can sit
        // mid-breath (2 mm voxels: 9 frames before each rest).
        if let Some(t) = rest_confirmed {
            if let Some((_, c)) = self.rest_candidate.as_ref().filter(|(tc, _)| *tc == t) {
                self.last_rest = Some(*c);
            }
        }
        if self.rests.candidate_time() == Some(time_s) {
            self.rest_candidate = Some((time_s, corr));
        }
        Ok(AnalysisStep {
            corr,
            peak,
            frequency: self.frequency.estimate(),
        })
    }

    /// Current frequency estimate.
    pub fn frequency(&self) -> Option<FrequencyEstimate> {
        self.frequency.estimate()
    }

    /// Times of the remembered peaks of the frequency descriptor (last K).
    pub fn peak_times(&self) -> Vec<f64> {
        self.frequency.peak_times()
    }

    /// Deformation depth 1 - min_t c(t) per descriptor.
    pub fn depth(&self) -> PerDescriptor<Option<f64>> {
        self.per_channel(|ch| ch.min_c.map(|m| 1.0 - m))
    }

    /// Error ratio 1 - c(t_max) per descriptor, t_max the last revisit of the
    /// rest after the reference: the last detected maximum of the frequency
    /// descriptor's c (a confirmed peak, or a maximum still pending at the end
    /// of the data: c rose to it and has turned down since, a sequence that
    /// ends at rest), the same frame for all four. `None` before any revisit,
    /// so also when the data end while c is still rising (1 - c there is not
    /// a revisit).
    pub fn error_ratio(&self) -> PerDescriptor<Option<f64>> {
        let pending = pending_rest(&self.rests, &self.frequency).and_then(|p| {
            let (t, c) = self.rest_candidate.as_ref()?;
            (p.sample_time_s > self.reference_time && *t == p.sample_time_s).then_some(c)
        });
        let rest = pending.or(self.last_rest.as_ref());
        PerDescriptor::from_fn(|d| rest.and_then(|c| *c.get(d)).map(|c| 1.0 - c))
    }

    /// Descriptors whose reference map F(0) is nearly constant, with its
    /// coefficient of variation std / |mean| (below [`FLAT_MAP_CV`]): their
    /// c(t) correlates noise more than shape (curvature and the geodesic
    /// feature on a ball).
    pub fn flat_references(&self) -> Vec<(Descriptor, f64)> {
        let Some(ch) = &self.channels else {
            return Vec::new();
        };
        Descriptor::ALL
            .into_iter()
            .filter_map(|d| {
                let m = &ch.get(d).reference;
                let n = m.len().max(1) as f64;
                let mean = m.iter().sum::<f64>() / n;
                let sd = (m.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
                // A map of zeros is as flat as a map can be.
                let cv = if sd == 0.0 { 0.0 } else { sd / mean.abs() };
                (cv < FLAT_MAP_CV).then_some((d, cv))
            })
            .collect()
    }

    /// Reference maps F(0) (`None` before the first frame).
    pub fn reference(&self) -> Option<PerDescriptor<&[f64]>> {
        let ch = self.channels.as_ref()?;
        Some(ch.map(|_, c| c.reference.as_slice()))
    }

    /// Motion pattern maps: per-vertex mean over the frames pushed (reference
    /// included) of |F(t) - F(0)|.
    pub fn motion_pattern(&self) -> Option<PerDescriptor<&[f64]>> {
        let ch = self.channels.as_ref()?;
        Some(ch.map(|_, c| c.pattern.as_slice()))
    }

    fn per_channel<U: Default>(&self, f: impl Fn(&Channel) -> U) -> PerDescriptor<U> {
        match &self.channels {
            Some(ch) => ch.map(|_, c| f(c)),
            None => PerDescriptor::default(),
        }
    }
}

#[cfg(test)]
mod tests;
