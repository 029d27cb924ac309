//! Geodesic feature speed (issue #2): a bladder-like mask of about 110 mL at
//! 1 mm, cold (a fresh solver; and a cold start on a solver's recycled
//! arrays, without the page faults) and warm-started from a neighbouring
//! frame (targets <= 80 ms and <= 25 ms single-threaded), warm solves along a
//! simulated breathing sequence, and the per-step times of
//! /work/shared/data/sphere_example.nii.gz when that file exists.
//!
//! `cargo bench --bench geodesic -- --warm-up-time 1 --measurement-time 3`
//! (`GEODESIC_QUICK=1` for the CPU-time figures and the example only;
//! `GEODESIC_PROFILE=cold|warm` repeats one kind of solve for a profiler).

use criterion::{criterion_group, Criterion};
use organflow::geodesic::{compute_feature, GeodesicConfig, GeodesicSolver, SolveStats, StepTimes};
use organflow::simulate::shapes::{grid_around, rasterize, Shape};
use organflow::simulate::{SimConfig, Simulator};
use organflow::stream::thread_cpu_ms;
use organflow::volume::{clean_mask, read_image, Mask, MaskConfig};
use organflow::Vec3;
use std::path::Path;
use std::time::Instant;

/// Two neighbouring frames on one image grid: the rest bladder and the same
/// shape stretched by 1 % / squeezed by 0.5 % and moved 0.4 mm (about one
/// frame of breathing at 8 volumes/s).
fn frames() -> (Mask, Mask) {
    let grid = grid_around(&Shape::Bladder, Vec3::zeros(), [1.0; 3], 5.0);
    let a = rasterize(&grid, |p| Shape::Bladder.contains(p));
    let b = rasterize(&grid, |p| {
        Shape::Bladder.contains(Vec3::new(p.x / 1.01, p.y / 0.995, (p.z - 0.4) / 0.995))
    });
    (a, b)
}

fn bench_bladder(c: &mut Criterion) {
    let (a, b) = frames();
    eprintln!(
        "bladder mask: {:?} voxels, {:.1} mL",
        a.grid.dims,
        a.volume_ml()
    );
    let cfg = GeodesicConfig::default();
    let mut g = c.benchmark_group("geodesic");
    g.sample_size(10);
    g.bench_function("bladder_cold", |bch| {
        bch.iter(|| compute_feature(&a, &cfg).expect("solve"))
    });
    let mut solver = GeodesicSolver::new(cfg.clone());
    solver.solve(&a).expect("solve");
    let mut flip = false;
    g.bench_function("bladder_warm", |bch| {
        bch.iter(|| {
            flip = !flip;
            let f = solver.solve(if flip { &b } else { &a }).expect("solve");
            assert!(f.stats.warm_started);
            solver.recycle(f);
        })
    });
    g.finish();
}

/// CPU time per solve (the machine is shared: wall times are inflated by the
/// load), cold and warm from the neighbouring frame: median and minimum over
/// the runs, with the per-step wall times of the median run.
fn cpu_figures() {
    let (a, b) = frames();
    let cfg = GeodesicConfig::default();
    let reps = 11;
    let (cold, cold_sys) = timed(reps, |_| compute_feature(&a, &cfg).expect("solve").stats);
    // A cold start on a solver that has solved before (no warm start, R and
    // poles computed again, its arrays recycled): the algorithm's cost
    // without the page faults of a fresh process's arrays.
    let mut solver = GeodesicSolver::new(cfg.clone());
    solver.solve(&b).expect("solve");
    let (recycled, recycled_sys) = timed(reps, |_| {
        solver.reset_warm_start();
        solver.forget_radius();
        let f = solver.solve(&a).expect("solve");
        let s = f.stats;
        assert!(!s.warm_started);
        solver.recycle(f);
        s
    });
    let mut solver = GeodesicSolver::new(cfg.clone());
    solver.solve(&a).expect("solve");
    let (warm, warm_sys) = timed(reps, |i| {
        let f = solver
            .solve(if i % 2 == 0 { &b } else { &a })
            .expect("solve");
        let s = f.stats;
        assert!(s.warm_started);
        // As the pipeline does once it has sampled a field.
        solver.recycle(f);
        s
    });
    for (name, mut runs, sys) in [
        ("cold", cold, cold_sys),
        ("cold, recycled arrays", recycled, recycled_sys),
        ("warm", warm, warm_sys),
    ] {
        runs.sort_by(|x, y| x.0.total_cmp(&y.0));
        let (cpu, s) = runs[runs.len() / 2];
        let m = s.ms;
        let (sys, faults) = sys;
        eprintln!(
            "bladder {name}: CPU {cpu:.1} ms (median of {reps}; min {:.1}; mean system part {sys:.1}, {faults:.0} page faults); {} (+{} coarse) cycles, residual {:.2e} \
             (initial {:.2e}), {} domain voxels; wall ms: erosion {:.1}, pca {:.1}, setup {:.1}, \
             laplace {:.1}, normals {:.1}, L0/L1 {:.1}, output {:.1}, total {:.1}",
            runs[0].0,
            s.cycles,
            s.coarse_cycles,
            s.residual,
            s.initial_residual,
            s.domain_voxels,
            m.erosion,
            m.pca,
            m.setup,
            m.laplace,
            m.normals,
            m.lengths,
            m.output,
            m.total,
        );
    }
}

/// Warm solves along the simulator's default sequence (bladder, 8 frames/s,
/// one breath of 32 frames; each frame warm-started from the one before, as
/// in the stream): the neighbours of a real sequence, next to the bench's
/// fixed pair above (a harder neighbour: its initial residual is 3.6e-2
/// against 0.6-2.4e-2 here). The second pass over the frames is timed.
fn sequence_figures() {
    let sim = Simulator::new(SimConfig {
        frames: Some(32),
        ..SimConfig::default()
    })
    .expect("simulator");
    let masks: Vec<Mask> = (0..sim.n_frames())
        .map(|i| sim.frame(i).expect("frame"))
        .collect();
    let mut solver = GeodesicSolver::new(GeodesicConfig::default());
    for m in &masks {
        let f = solver.solve(m).expect("solve");
        solver.recycle(f);
    }
    let (runs, _) = timed(masks.len(), |i| {
        let f = solver.solve(&masks[i]).expect("solve");
        let s = f.stats;
        assert!(s.warm_started);
        solver.recycle(f);
        s
    });
    let n = runs.len() as f64;
    let mean = |v: &dyn Fn(&(f64, SolveStats)) -> f64| runs.iter().map(v).sum::<f64>() / n;
    let cycles = mean(&|r| r.1.cycles as f64);
    let cpu = mean(&|r| r.0);
    let m = |step: fn(&StepTimes) -> f64| mean(&|r| step(&r.1.ms));
    let mut cpus: Vec<f64> = runs.iter().map(|r| r.0).collect();
    cpus.sort_by(f64::total_cmp);
    eprintln!(
        "bladder sequence ({} frames, warm from the previous frame): CPU {:.1} ms median, {cpu:.1} mean; \
         {cycles:.2} cycles on average; mean wall ms: erosion {:.1}, pca {:.1}, setup {:.1}, laplace {:.1}, \
         normals {:.1}, L0/L1 {:.1}, output {:.1}",
        masks.len(),
        cpus[cpus.len() / 2],
        m(|t| t.erosion),
        m(|t| t.pca),
        m(|t| t.setup),
        m(|t| t.laplace),
        m(|t| t.normals),
        m(|t| t.lengths),
        m(|t| t.output),
    );
}

/// System (kernel: page faults) part of the calling thread's CPU time (ms)
/// and its page faults so far.
fn thread_sys() -> (f64, f64) {
    // SAFETY: getrusage writes one rusage into the valid zeroed `ru`.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut ru) } != 0 {
        return (f64::NAN, f64::NAN);
    }
    (
        ru.ru_stime.tv_sec as f64 * 1e3 + ru.ru_stime.tv_usec as f64 * 1e-3,
        ru.ru_minflt as f64,
    )
}

/// `solve(i)` for i in 0..reps: the thread CPU ms and stats of each, and the
/// mean system ms and page faults per solve.
fn timed(
    reps: usize,
    mut solve: impl FnMut(usize) -> SolveStats,
) -> (Vec<(f64, SolveStats)>, (f64, f64)) {
    let start = thread_sys();
    let runs = (0..reps)
        .map(|i| {
            let t = thread_cpu_ms();
            let s = solve(i);
            (thread_cpu_ms() - t, s)
        })
        .collect();
    let end = thread_sys();
    let per = |a: f64, b: f64| (b - a) / reps as f64;
    (runs, (per(start.0, end.0), per(start.1, end.1)))
}

/// Per-step times of the large example (median of 3 runs), printed.
fn sphere_example() {
    let path = Path::new("/work/shared/data/sphere_example.nii.gz");
    if !path.exists() {
        eprintln!("{} absent: skipped", path.display());
        return;
    }
    let mut rows = Vec::new();
    for _ in 0..3 {
        let t = Instant::now();
        let image = read_image(path).expect("read");
        let read = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let mask = clean_mask(&image, &MaskConfig::default()).expect("clean");
        let cleanup = t.elapsed().as_secs_f64() * 1e3;
        let f = compute_feature(&mask, &GeodesicConfig::default()).expect("solve");
        let pts: Vec<Vec3> = organflow::mesh::marching_cubes(&mask).positions;
        let t = Instant::now();
        f.sample(&pts).expect("sample");
        let sampling = t.elapsed().as_secs_f64() * 1e3;
        let s = f.stats;
        rows.push([
            read,
            cleanup,
            s.ms.erosion,
            s.ms.pca,
            s.ms.setup,
            s.ms.laplace,
            s.ms.normals,
            s.ms.lengths,
            s.ms.output,
            sampling,
            read + cleanup + s.ms.total + sampling,
        ]);
        eprintln!(
            "sphere_example: image {:?}, grid {:?}, {} domain voxels, {} cycles, residual {:.2e}, {} points",
            image.volume.grid.dims,
            f.grid.dims,
            s.domain_voxels,
            s.cycles,
            s.residual,
            pts.len()
        );
    }
    let names = [
        "read", "cleanup", "erosion", "pca", "setup", "laplace", "normals", "L0/L1", "output",
        "sampling", "total",
    ];
    for (i, n) in names.iter().enumerate() {
        let mut v: Vec<f64> = rows.iter().map(|r| r[i]).collect();
        v.sort_by(f64::total_cmp);
        eprintln!("sphere_example {n:>9}: {:8.1} ms (median of 3)", v[1]);
    }
}

criterion_group!(benches, bench_bladder);

/// `GEODESIC_QUICK=1` skips the criterion runs (CPU figures and the example only).
/// `GEODESIC_PROFILE=cold|warm` only repeats that solve (for a profiler).
fn main() {
    if let Ok(which) = std::env::var("GEODESIC_PROFILE") {
        let (a, b) = frames();
        let mut solver = GeodesicSolver::new(GeodesicConfig::default());
        for i in 0..40 {
            if which == "cold" {
                solver.reset_warm_start();
            }
            let f = solver
                .solve(if i % 2 == 0 { &a } else { &b })
                .expect("solve");
            // As the stream and the CPU figures do (fresh output arrays would
            // profile as page faults).
            solver.recycle(f);
        }
        return;
    }
    if std::env::var_os("GEODESIC_QUICK").is_none() {
        benches();
    }
    cpu_figures();
    sequence_figures();
    sphere_example();
    Criterion::default().configure_from_args().final_summary();
}
