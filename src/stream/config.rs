//! The whole pipeline configuration (the `--config` TOML) and output options.

use super::stages::{DescribeConfig, GeodesicConfig, MaskConfig, RemeshConfig, TrackConfig};
use crate::analysis::AnalysisConfig;
use crate::bounds::{self, BadValue};
use serde::{Deserialize, Serialize};
use std::ops::Bound;
use std::path::PathBuf;

/// Every stage's parameters; each section defaults to the paper's values, so
/// an empty TOML file is the paper's method. The resolved value is written
/// into `summary.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// Mask cleanup (threshold / label, largest component, hole filling).
    pub mask: MaskConfig,
    /// Geodesic shape feature (Laplace + correspondence lengths).
    pub geodesic: GeodesicConfig,
    /// Quad remeshing of the reference frame (`vertices`, ...).
    pub mesh: RemeshConfig,
    /// Control-point LDDMM tracking.
    pub track: TrackConfig,
    /// Per-vertex descriptors.
    pub describe: DescribeConfig,
    /// Online correlation, peaks and frequency.
    pub analysis: AnalysisConfig,
    /// Threads, queues, live policy.
    pub runtime: RuntimeConfig,
}

impl PipelineConfig {
    /// Reads a TOML file (missing sections and keys take their defaults) and
    /// validates it; every error names the file.
    pub fn from_toml_file(path: &std::path::Path) -> Result<Self, super::StreamError> {
        let bad = |reason: String| super::StreamError::Config {
            path: path.to_path_buf(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        // Syntax first, then sections written as arrays of tables (`[[runtime]]`),
        // which serde would report as "invalid type: map, expected f64".
        let table: toml::Table = toml::from_str(&text).map_err(|e| bad(e.to_string()))?;
        no_table_arrays(&table, "").map_err(bad)?;
        let cfg: PipelineConfig = toml::from_str(&text).map_err(|e| bad(e.to_string()))?;
        cfg.validate().map_err(bad)?;
        Ok(cfg)
    }

    /// Checks every value of every section against its documented range
    /// (README, config table): values no stream can run with, that would make
    /// every frame fail, or counts that would exhaust memory or time. The
    /// message names `section.key = value` and the accepted range.
    pub fn validate(&self) -> Result<(), String> {
        let checks = [
            ("mask", self.mask.validate()),
            ("geodesic", self.geodesic.validate()),
            ("mesh", self.mesh.validate()),
            ("track", self.track.validate()),
            ("describe", self.describe.validate()),
            ("analysis", self.analysis.validate()),
            ("runtime", self.runtime.validate()),
        ];
        for (section, check) in checks {
            check.map_err(|e| e.in_section(section).to_string())?;
        }
        // The stream tracks this mesh every frame, and the tracker refuses
        // sources above its bound: refused here, not at the first frame.
        if self.mesh.vertices > MAX_STREAM_VERTICES {
            return Err(BadValue::new(
                "mesh.vertices",
                self.mesh.vertices.to_string(),
                format!(
                    "at most {MAX_STREAM_VERTICES} in the stream (the mesh is tracked every \
                     frame: about 30 s a frame at 20,000 vertices, and the tracker refuses \
                     more than {} source vertices)",
                    crate::track::MAX_SOURCE_VERTICES
                ),
            )
            .to_string());
        }
        Ok(())
    }
}

/// Largest `mesh.vertices` in the stream: the tracker's
/// [`crate::track::MAX_SOURCE_VERTICES`] less the remesher's +-3 % on the
/// vertex count, so the frame-0 mesh is always trackable.
pub const MAX_STREAM_VERTICES: usize = 19_400;

/// Refuses arrays of tables (`[[section]]`) anywhere: every section of the
/// configuration is a single table.
fn no_table_arrays(table: &toml::Table, prefix: &str) -> Result<(), String> {
    for (key, value) in table {
        let path = format!("{prefix}{key}");
        match value {
            toml::Value::Array(items) if items.iter().any(|v| v.is_table()) => {
                return Err(format!(
                    "[[{path}]] is an array of tables; write the section once as [{path}]"
                ));
            }
            toml::Value::Table(t) => no_table_arrays(t, &format!("{path}."))?,
            _ => {}
        }
    }
    Ok(())
}

/// Largest `runtime.queue`: each waiting frame holds a whole volume (about
/// 300 KB at 1 mm, 28.8 GB were asked for at 10^8); 1024 frames are two
/// minutes of acquisition at 8 frames/s.
pub const MAX_QUEUE: usize = 1024;

/// Largest `runtime.fps` (and `--fps`): no MRI acquisition gives more than
/// 1000 volumes/s (the target host gives 8).
pub const MAX_FPS: f64 = 1000.0;

impl RuntimeConfig {
    /// Checks every runtime value (keys without the `runtime.` prefix).
    pub fn validate(&self) -> Result<(), BadValue> {
        check_fps("fps", self.fps)?;
        bounds::count("queue", self.queue, 1..=MAX_QUEUE, "frames waiting")?;
        bounds::positive(
            "max_track_dist_mm",
            self.max_track_dist_mm,
            "mean vertex distance to the surface, mm",
        )?;
        bounds::non_negative("reanchor_mm", self.reanchor_mm, "mm; 0 disables")?;
        bounds::non_negative(
            "max_volume_change",
            self.max_volume_change,
            "fraction of the reference volume; 0 disables",
        )?;
        Ok(())
    }
}

/// The range of a frame rate, for `runtime.fps` and the `--fps` flags.
pub fn check_fps(key: &str, fps: f64) -> Result<(), BadValue> {
    bounds::number(
        key,
        fps,
        Bound::Excluded(0.0),
        Bound::Included(MAX_FPS),
        "frames/s",
    )
}

/// What to do when frames arrive faster than the pipeline processes them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LivePolicy {
    /// Backpressure: the source waits (no frame is lost; latency grows).
    #[default]
    Block,
    /// Process the newest waiting frame; older waiting frames get a
    /// "skipped" record (latency stays bounded).
    Skip,
}

/// Runtime parameters of the streaming pipeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RuntimeConfig {
    /// Acquisition rate, frames/s (times of frames without timestamps = index / fps).
    pub fps: f64,
    /// Capacity of the input queue (frames waiting before the first stage).
    pub queue: usize,
    /// Policy when falling behind (`block` or `skip`); `replay` without
    /// `--realtime` always blocks.
    pub policy: LivePolicy,
    /// A tracked mesh farther than this (mean vertex distance to the frame's
    /// surface, mm) is a tracking failure: error record, tracking resumes from
    /// the last good mesh.
    pub max_track_dist_mm: f64,
    /// Loop closure: a frame whose cleaned mask differs from the reference
    /// frame's by a mean boundary displacement of at most this (symmetric
    /// difference volume / reference surface area, mm; same grid only) is
    /// tracked from the reference mesh instead of the previous one, so chaining
    /// drift is reset at each revisited rest shape (0 disables; README).
    /// Default 0.5 mm: realistic segmentation noise puts rest frames 0.28-0.33
    /// mm apart, where 0.25 mm never closed the loop.
    pub reanchor_mm: f64,
    /// A frame whose organ volume differs from the reference frame's by
    /// more than this fraction is an error record and is not tracked from:
    /// the bladder keeps its volume through a breath (METHOD.md §3 fixes R
    /// on that ground), so such a frame is a failed segmentation or a cut
    /// field of view, which tracking would still follow (0 disables).
    pub max_volume_change: f64,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig {
            fps: 8.0,
            queue: 16,
            policy: LivePolicy::Block,
            max_track_dist_mm: 3.0,
            reanchor_mm: 0.5,
            max_volume_change: 0.3,
        }
    }
}

/// Which tracked meshes to write to `meshes/frame_NNNN.vtk`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SaveMeshes {
    /// Every ok frame.
    All,
    /// None (reference.vtk and motion_pattern.vtk are still written).
    None,
    /// Every K-th frame index (0, K, 2K, ...).
    Every(usize),
}

impl std::str::FromStr for SaveMeshes {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "all" => Ok(SaveMeshes::All),
            "none" => Ok(SaveMeshes::None),
            _ => {
                let k = s
                    .strip_prefix("every:")
                    .and_then(|k| k.parse::<usize>().ok())
                    .filter(|&k| k > 0);
                k.map(SaveMeshes::Every)
                    .ok_or_else(|| format!("expected all, none or every:K (K >= 1), got {s:?}"))
            }
        }
    }
}

impl SaveMeshes {
    /// Whether frame `index` is written.
    pub fn wants(self, index: usize) -> bool {
        match self {
            SaveMeshes::All => true,
            SaveMeshes::None => false,
            SaveMeshes::Every(k) => index % k == 0,
        }
    }
}

/// Where and what a pipeline writes.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputOptions {
    /// OUTDIR (created if missing): frames.ndjson, summary.json, reference.vtk,
    /// motion_pattern.vtk, meshes/, plots/.
    pub out_dir: PathBuf,
    /// Tracked meshes to write.
    pub save_meshes: SaveMeshes,
    /// Write plots/correlation.svg and plots/track_error.svg at the end.
    pub plots: bool,
}

impl OutputOptions {
    /// All outputs into `out_dir`, every mesh saved.
    pub fn new(out_dir: impl Into<PathBuf>) -> Self {
        OutputOptions {
            out_dir: out_dir.into(),
            save_meshes: SaveMeshes::All,
            plots: true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A config file with a misspelt key in any section, or a value no stream
    /// can run with, is refused with the file and the key in the message.
    #[test]
    fn config_files_with_unknown_keys_or_bad_values_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            ("[track]\nmax_iters = 15\n", "max_iters"),
            ("[mask]\nkeep_largst = false\n", "keep_largst"),
            ("[geodesic]\nradius = 3\n", "radius"),
            ("[mesh]\nvertice = 100\n", "vertice"),
            ("[runtime]\nfps = -3\n", "runtime.fps"),
            ("[runtime]\nqueue = 0\n", "runtime.queue"),
            ("[mesh]\nvertices = 8\n", "mesh.vertices"),
            // Allowed by `mesh`, but minutes a frame to track.
            (
                "[mesh]\nvertices = 60000\n",
                "mesh.vertices = 60000: must be at most 19400",
            ),
            ("[geodesic]\nradius_factor = 0\n", "geodesic.radius_factor"),
            ("[geodesic]\ntolerance = 0\n", "geodesic.tolerance"),
            ("[analysis]\npeak_history = 1\n", "analysis.peak_history"),
            (
                "[analysis.peaks]\nprominence = 0\n",
                "analysis.peaks.prominence",
            ),
            (
                "[analysis.peaks]\nrange_window_s = 0\n",
                "analysis.peaks.range_window_s",
            ),
        ];
        for (text, word) in cases {
            let p = dir.path().join("c.toml");
            std::fs::write(&p, text).unwrap();
            let e = PipelineConfig::from_toml_file(&p).unwrap_err().to_string();
            assert!(e.contains("c.toml") && e.contains(word), "{text}: {e}");
        }
        let p = dir.path().join("ok.toml");
        std::fs::write(&p, "[track]\nmax_iter = 15\n[runtime]\nfps = 4\n").unwrap();
        let cfg = PipelineConfig::from_toml_file(&p).unwrap();
        assert_eq!((cfg.track.max_iter, cfg.runtime.fps), (15, 4.0));
    }
}
