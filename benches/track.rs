//! Frame-pair tracking benchmark (issue #4): a 386-vertex quad mesh of the
//! bladder-like shape, a dense target of ~17,500 vertices (35k triangles; an
//! analytic stand-in for the marching-cubes surface of a 98^3 frame), the
//! paper's parameters. Prints target build time, cold and warm-started frame
//! pairs (ms, iterations), the warm pairs' mean, and peak memory (VmHWM).
//! Single-threaded; TRACK_FRAMES=n frames (default 9).
//!
//! `cargo bench --bench track` (TRACK_PRUNE=f sets the pruning, 0 = the full
//! grid; TRACK_TIMEPOINTS=n compares n time points against the default;
//! TRACK_PRESET=live|demo starts from `TrackConfig::live()` or the demo's settings).

use organflow::mesh::{QuadMesh, TriMesh};
use organflow::simulate::shapes::Shape;
use organflow::stream::{peak_rss_mb, thread_cpu_ms};
use organflow::track::{Target, TrackConfig, Tracker};
use std::time::Instant;

#[path = "../tests/track_common/mod.rs"]
mod track_common;
use track_common::{breathe, dense_on, quad_on};

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let shape = Shape::Bladder;
    let mut mesh: QuadMesh = quad_on(&shape, 8);
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    // TRACK_PRESET=live: TrackConfig::live(); =demo: the demo's live tracker
    // settings (src/cli/demo.rs: 4 time points, 10 iterations, 2 mm field, prune 1.5).
    let mut cfg = match std::env::var("TRACK_PRESET").as_deref() {
        Ok("live") => TrackConfig::live(),
        Ok("demo") => TrackConfig {
            timepoints: 4,
            max_iter: 10,
            field_spacing: Some(2.0),
            prune_factor: Some(1.5),
            ..Default::default()
        },
        _ => TrackConfig::default(),
    };
    if let Some(f) = env("TRACK_PRUNE") {
        cfg.prune_factor = (f > 0.0).then_some(f);
    }
    // With TRACK_TIMEPOINTS, a reference tracker at the default timepoints
    // tracks the same sources: the printed difference is the preset's error.
    let reference = env("TRACK_TIMEPOINTS").map(|t| {
        cfg.timepoints = t as usize;
        Tracker::new(TrackConfig::default()).expect("valid config")
    });
    let mut reference = reference;
    let frames = env("TRACK_FRAMES").map_or(9, |f| (f as usize).max(2));
    let surfaces: Vec<TriMesh> = (0..frames)
        .map(|t| dense_on(&shape, 54, |p| breathe(p, 0.04 * t as f64)))
        .collect();
    println!(
        "source {} vertices, target {} vertices / {} triangles",
        mesh.positions.len(),
        surfaces[0].positions.len(),
        surfaces[0].triangles.len()
    );
    let mut tracker = Tracker::new(cfg.clone()).expect("valid config");
    // (CPU ms, evaluations, gradients) of the warm-started pairs.
    let mut warm = Vec::new();
    for (t, surface) in surfaces.iter().enumerate().skip(1) {
        let (t0, c0) = (Instant::now(), thread_cpu_ms());
        let target = Target::from_surface(surface, &cfg).expect("target");
        let (build, c1) = (t0.elapsed().as_secs_f64() * 1e3, thread_cpu_ms());
        let r = tracker.track(&mesh, &target).expect("tracked");
        let (build_cpu, track_cpu) = (c1 - c0, thread_cpu_ms() - c1);
        if let Some(rt) = reference.as_mut() {
            let full = rt.track(&mesh, &target).expect("tracked");
            let diff: f64 = full
                .mesh
                .positions
                .iter()
                .zip(&r.mesh.positions)
                .map(|(a, b)| (a - b).norm())
                .sum::<f64>()
                / mesh.positions.len() as f64;
            println!(
                "frame {t}: {} timepoints vs {}: mean vertex difference {diff:.4} mm",
                cfg.timepoints,
                TrackConfig::default().timepoints
            );
        }
        println!(
            "frame {t}: {} target {build_cpu:.1} ms CPU ({build:.1} wall) + track {track_cpu:.1} ms CPU ({:.1} wall), {} iterations ({} cost evaluations, {} with gradient), {} control points, stop {}",
            if r.warm_started { "warm" } else { "cold" },
            r.ms,
            r.iterations,
            r.evaluations,
            r.gradients,
            r.control_points,
            r.stop
        );
        if r.warm_started {
            warm.push((track_cpu, r.evaluations, r.gradients));
        }
        mesh = r.mesh;
    }
    if !warm.is_empty() {
        let n = warm.len() as f64;
        let ms: f64 = warm.iter().map(|w| w.0).sum::<f64>() / n;
        let ev = warm.iter().map(|w| w.1).sum::<usize>() as f64 / n;
        let gr = warm.iter().map(|w| w.2).sum::<usize>() as f64 / n;
        println!("warm mean over {n} pairs: {ms:.1} ms CPU, {ev:.1} cost evaluations, {gr:.1} with gradient");
    }
    if let Some(mb) = peak_rss_mb() {
        println!("peak memory (VmHWM) {mb:.1} MB");
    }
}
