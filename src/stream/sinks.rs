//! Files written in OUTDIR: frames.ndjson (per record, flushed), meshes, and
//! at the end reference.vtk, motion_pattern.vtk, plots/*.svg, summary.json.
//! The plots are drawn by streaming frames.ndjson back from disk, so nothing
//! in memory grows with the number of frames.

use super::pipeline::Finished;
use super::stages;
use super::{
    FrameRecord, LatencyHistogram, OutputOptions, PipelineConfig, StagePercentiles, Status,
    StreamError, Summary,
};
use crate::analysis::{pending_rest, Descriptor, FrequencyEstimator, PeakDetector};
use crate::mesh::QuadMesh;
use plotters::prelude::*;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> StreamError + '_ {
    move |source| StreamError::Io {
        path: path.to_path_buf(),
        error: source,
    }
}

/// The per-frame writers of one OUTDIR.
pub(crate) struct Outputs {
    ndjson_path: PathBuf,
    ndjson: BufWriter<File>,
    meshes: PathBuf,
}

impl Outputs {
    /// Creates OUTDIR and its folders, removing the outputs of an earlier run
    /// there first (they would mix with this run's: meshes of frames this run
    /// did not write, a summary of another sequence). Other files are kept.
    pub fn create(out: &OutputOptions) -> Result<Outputs, StreamError> {
        let meshes = out.out_dir.join("meshes");
        if out.out_dir.exists() && !out.out_dir.is_dir() {
            return Err(StreamError::Input(format!(
                "{}: the output directory is an existing file",
                out.out_dir.display()
            )));
        }
        for d in [&out.out_dir, &meshes, &out.out_dir.join("plots")] {
            std::fs::create_dir_all(d).map_err(io_err(d))?;
        }
        let mut stale: Vec<PathBuf> = [
            "summary.json",
            "reference.vtk",
            "motion_pattern.vtk",
            "plots/correlation.svg",
            "plots/track_error.svg",
        ]
        .iter()
        .map(|f| out.out_dir.join(f))
        .filter(|p| p.is_file())
        .collect();
        let dir = std::fs::read_dir(&meshes).map_err(io_err(&meshes))?;
        stale.extend(dir.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(is_frame_mesh)
        }));
        for p in &stale {
            std::fs::remove_file(p).map_err(io_err(p))?;
        }
        if !stale.is_empty() {
            tracing::info!(
                "{}: removed {} output file(s) of an earlier run",
                out.out_dir.display(),
                stale.len()
            );
        }
        let ndjson_path = out.out_dir.join("frames.ndjson");
        let f = File::create(&ndjson_path).map_err(io_err(&ndjson_path))?;
        Ok(Outputs {
            ndjson: BufWriter::new(f),
            ndjson_path,
            meshes,
        })
    }

    /// Appends one line and flushes it (a reader sees each frame as it completes).
    pub fn write_record(&mut self, rec: &FrameRecord) -> Result<(), StreamError> {
        let line = serde_json::to_string(rec).map_err(|e| StreamError::Io {
            path: self.ndjson_path.clone(),
            error: e.into(),
        })?;
        writeln!(self.ndjson, "{line}")
            .and_then(|_| self.ndjson.flush())
            .map_err(io_err(&self.ndjson_path))
    }

    pub fn write_frame_mesh(
        &self,
        index: usize,
        mesh: &QuadMesh,
        data: &[(&'static str, Vec<f64>)],
    ) -> Result<(), String> {
        let path = self.meshes.join(format!("frame_{index:04}.vtk"));
        let data: Vec<(&str, &[f64])> = data.iter().map(|(n, v)| (*n, &v[..])).collect();
        stages::write_mesh(&path, mesh, &data)
    }
}

/// A per-frame file's name, `frame_NNNN` + `ext` (the names organflow writes).
pub(crate) fn is_frame_file(name: &str, ext: &str) -> bool {
    name.strip_prefix("frame_")
        .and_then(|n| n.strip_suffix(ext))
        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
}

/// A per-frame mesh's file name, `frame_NNNN.vtk`.
pub(crate) fn is_frame_mesh(name: &str) -> bool {
    is_frame_file(name, ".vtk")
}

/// Reads frames.ndjson back, one record at a time.
fn records(path: &Path) -> Result<impl Iterator<Item = FrameRecord>, StreamError> {
    let f = File::open(path).map_err(io_err(path))?;
    Ok(BufReader::new(f)
        .lines()
        .map_while(Result::ok)
        .filter_map(|l| serde_json::from_str::<FrameRecord>(&l).ok()))
}

/// End-of-run outputs and the summary.
pub(crate) fn finish(
    cfg: &PipelineConfig,
    out: &OutputOptions,
    fin: Finished,
    mut notes: Vec<String>,
    interrupted: bool,
    wall_s: f64,
) -> Result<Summary, StreamError> {
    let dir = &out.out_dir;
    let a = &fin.analysis;
    let freq = a.frequency();
    // Maxima closer than min_spacing_s are one peak: a faster breath reads
    // as every other maximum, at half its rate (1.14 Hz read as 0.57 Hz).
    let spacing = cfg.analysis.peaks.min_spacing_s;
    // (Below 1.9x: a breath at exactly 1 / (2 min_spacing_s) reads 2x,
    // give or take the estimate's noise, and is not ambiguous.)
    if let Some(f) = freq.filter(|f| f.period_s < 1.9 * spacing) {
        notes.push(format!(
            "period {:.2} s is near or under twice analysis.peaks.min_spacing_s ({spacing} s): maxima \
             closer than {spacing} s count as one, so breathing faster than {:.2} Hz would \
             read as half its rate; lower min_spacing_s if it can be that fast",
            f.period_s,
            1.0 / spacing
        ));
    }
    for (d, cv) in a.flat_references() {
        let note = format!(
            "{}: the reference map is nearly constant (coefficient of variation {:.1} %, under \
             {} %): its c(t), depth and error ratio measure noise more than a change of shape \
             (a near-spherical organ?)",
            d.name(),
            100.0 * cv,
            100.0 * crate::analysis::FLAT_MAP_CV
        );
        tracing::warn!("{note}");
        notes.push(note);
    }
    if let (Some((_, mesh, data)), Some(pattern), Some(reference)) =
        (&fin.reference, a.motion_pattern(), a.reference())
    {
        let path = dir.join("reference.vtk");
        let d: Vec<(&str, &[f64])> = data.iter().map(|(n, v)| (*n, &v[..])).collect();
        stages::write_mesh(&path, mesh, &d).map_err(StreamError::Input)?;
        // Elongation's pattern: mean |d - d0| / (2 d0) = mean |E(t)| (E(0) = 0);
        // distortion's: mean |theta - theta0| = mean D(t).
        let elong: Vec<f64> = pattern
            .elongation
            .iter()
            .zip(reference.elongation)
            .map(|(p, d0)| if *d0 > 0.0 { p / (2.0 * d0) } else { 0.0 })
            .collect();
        let d: Vec<(&str, &[f64])> = vec![
            ("geodesic_feature", pattern.geodesic),
            ("mean_curvature", pattern.curvature),
            ("elongation", &elong),
            ("distortion_deg", pattern.distortion),
        ];
        let path = dir.join("motion_pattern.vtk");
        stages::write_mesh(&path, mesh, &d).map_err(StreamError::Input)?;
    }
    let ndjson = dir.join("frames.ndjson");
    if out.plots {
        let title = match &freq {
            Some(f) => format!(
                "c(t) vs frame {}: f_r = {:.3} Hz (T = {:.2} s, {} cycles)",
                fin.reference.as_ref().map_or(0, |r| r.0),
                f.hz,
                f.period_s,
                f.cycles
            ),
            None => "c(t): respiratory frequency not estimable".to_string(),
        };
        if let Err(e) = plot_correlation(
            &ndjson,
            &dir.join("plots/correlation.svg"),
            &title,
            cfg,
            fin.time_range,
        ) {
            tracing::warn!("plots/correlation.svg: {e}");
        }
        if let Err(e) =
            plot_track_error(&ndjson, &dir.join("plots/track_error.svg"), fin.time_range)
        {
            tracing::warn!("plots/track_error.svg: {e}");
        }
    }
    let s = &fin.stages;
    let stage_percentiles = |s: &[LatencyHistogram; 6]| {
        Some(StagePercentiles {
            queue: s[0].percentiles()?,
            prepare: s[1].percentiles()?,
            geodesic: s[2].percentiles()?,
            track: s[3].percentiles()?,
            describe: s[4].percentiles()?,
            analysis: s[5].percentiles()?,
        })
    };
    let summary = Summary {
        frames: fin.frames,
        ok: fin.ok,
        errors: fin.errors,
        skipped: fin.skipped,
        fps: cfg.runtime.fps,
        resp_hz: freq.map(|f| f.hz),
        period_s: freq.map(|f| f.period_s),
        period_spread_s: freq.map(|f| f.period_spread_s),
        cycles: freq.map_or(0, |f| f.cycles),
        depth: a.depth(),
        error_ratio: a.error_ratio(),
        track_mean_dist_mm: fin.track.summary(),
        latency_ms: fin.latency.percentiles(),
        stage_latency_ms: stage_percentiles(s),
        stage_cpu_ms: stage_percentiles(&fin.stage_cpu),
        peak_rss_mb: super::peak_rss_mb(),
        reference_frame: fin.reference.as_ref().map(|r| r.0),
        reanchored: fin.reanchored,
        flipped_frames: fin.flipped_frames,
        interrupted,
        notes,
        wall_s,
        config: cfg.clone(),
    };
    let path = dir.join("summary.json");
    let text = serde_json::to_string_pretty(&summary).map_err(|e| StreamError::Io {
        path: path.clone(),
        error: e.into(),
    })?;
    std::fs::write(&path, text + "\n").map_err(io_err(&path))?;
    Ok(summary)
}

type PlotResult = Result<(), Box<dyn std::error::Error>>;

fn x_range(time_range: Option<(f64, f64)>) -> std::ops::Range<f64> {
    let (a, b) = time_range.unwrap_or((0.0, 1.0));
    a..if b > a { b } else { a + 1.0 }
}

fn plot_correlation(
    ndjson: &Path,
    svg: &Path,
    title: &str,
    cfg: &PipelineConfig,
    time_range: Option<(f64, f64)>,
) -> PlotResult {
    let ok = |r: &FrameRecord| r.status == Status::Ok;
    let lo = records(ndjson)?
        .filter(ok)
        .flat_map(|r| Descriptor::ALL.map(|d| *r.corr.get(d)))
        .flatten()
        .fold(1.0f64, f64::min);
    let root = SVGBackend::new(svg, (960, 540)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x_range(time_range), (lo - 0.02).min(0.98)..1.005)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("Pearson c(t)")
        .draw()?;
    let colours = [BLUE, RED, GREEN, MAGENTA];
    for (d, colour) in Descriptor::ALL.into_iter().zip(colours) {
        let pts = records(ndjson)?
            .filter(ok)
            .filter_map(move |r| r.corr.get(d).map(|c| (r.time_s, c)));
        chart
            .draw_series(LineSeries::new(pts, colour.stroke_width(2)))?
            .label(d.name())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
    }
    // The detector run again over the recorded c(t) gives the peaks it found
    // live. Each is marked at the time the frequency uses (the flank centre,
    // not the highest sample) and at the highest sample's value; the maximum
    // still pending at the end, which the error ratio uses when there is
    // one, is hollow.
    let fd = cfg.analysis.frequency_descriptor;
    let mut det = PeakDetector::new(cfg.analysis.peaks.clone());
    let mut rhythm = FrequencyEstimator::new(cfg.analysis.peak_history, cfg.analysis.min_cycles);
    let mut peaks = Vec::new();
    for (i, (t, c)) in records(ndjson)?
        .filter(ok)
        .filter_map(|r| r.corr.get(fd).map(|c| (r.time_s, c)))
        .enumerate()
    {
        if i == 0 {
            det.push_reference(t, c);
        } else if let Some(p) = det.push(t, c) {
            rhythm.add(&p);
            if p.replaces {
                peaks.pop();
            }
            peaks.push(p);
        }
    }
    chart
        .draw_series(
            peaks
                .iter()
                .map(|p| Circle::new((p.time_s, p.value), 5, BLACK.filled())),
        )?
        .label(format!("peaks ({}), at the times used", fd.name()))
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.filled()));
    if let Some(p) = pending_rest(&det, &rhythm) {
        chart
            .draw_series([Circle::new((p.time_s, p.value), 5, BLACK.stroke_width(2))])?
            .label("pending maximum (error ratio)")
            .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    root.present()?;
    Ok(())
}

fn plot_track_error(ndjson: &Path, svg: &Path, time_range: Option<(f64, f64)>) -> PlotResult {
    let hi = records(ndjson)?
        .filter_map(|r| r.track_mean_dist_mm)
        .fold(0.0f64, f64::max);
    let root = SVGBackend::new(svg, (960, 400)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Tracking: mean vertex distance to the frame's surface",
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x_range(time_range), 0.0..(hi * 1.1).max(0.1))?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("mm")
        .draw()?;
    let pts = records(ndjson)?.filter_map(|r| r.track_mean_dist_mm.map(|d| (r.time_s, d)));
    chart.draw_series(LineSeries::new(pts, BLUE.stroke_width(2)))?;
    root.present()?;
    Ok(())
}
