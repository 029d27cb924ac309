//! Mesh benchmarks: dense surface and quad remeshing of the 98^3 bladder-like
//! mask (issue #3 target: <= 100 ms for N = 350, dense surface included).
//! Run: `cargo bench --bench mesh -- --warm-up-time 1 --measurement-time 3`.

use criterion::{criterion_group, criterion_main, Criterion};
use organflow::mesh::{marching_cubes, quad_remesh, RemeshConfig, SurfaceDistance};
use organflow::simulate::shapes::{rasterize, Shape};
use organflow::volume::{Grid, Mask};
use organflow::Vec3;

fn bladder_98() -> Mask {
    let grid = Grid::axis_aligned([98; 3], [1.0; 3], Vec3::repeat(-48.5));
    rasterize(&grid, |p| Shape::Bladder.contains(p))
}

/// CPU time of the whole process in ms (Linux /proc, user + system, all
/// threads; 10 ms ticks), to report figures that do not depend on how busy
/// the shared machine is; None elsewhere.
fn thread_cpu_ms() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    let after = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks * 10.0)
}

fn cpu_time_of(what: &str, runs: usize, mut f: impl FnMut()) {
    let (Some(t0), w0) = (thread_cpu_ms(), std::time::Instant::now()) else {
        return;
    };
    for _ in 0..runs {
        f();
    }
    let cpu = (thread_cpu_ms().unwrap_or(t0) - t0) / runs as f64;
    let wall = w0.elapsed().as_secs_f64() * 1e3 / runs as f64;
    println!("{what}: {cpu:.1} ms CPU per call ({wall:.1} ms wall)");
}

fn bench(c: &mut Criterion) {
    let mask = bladder_98();
    cpu_time_of("marching_cubes bladder 98^3", 40, || {
        marching_cubes(&mask);
    });
    for n in [350, 1400] {
        let cfg = RemeshConfig {
            vertices: n,
            ..Default::default()
        };
        cpu_time_of(&format!("quad_remesh bladder 98^3 N={n}"), 20, || {
            quad_remesh(&mask, &cfg).expect("remesh");
        });
    }
    let dense = marching_cubes(&mask);
    c.bench_function("marching_cubes bladder 98^3", |b| {
        b.iter(|| marching_cubes(&mask))
    });
    c.bench_function("SurfaceDistance::new bladder", |b| {
        b.iter(|| SurfaceDistance::new(&dense))
    });
    for n in [350, 1400] {
        let cfg = RemeshConfig {
            vertices: n,
            ..Default::default()
        };
        c.bench_function(&format!("quad_remesh bladder 98^3 N={n}"), |b| {
            b.iter(|| quad_remesh(&mask, &cfg).expect("remesh"))
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = bench
}
criterion_main!(benches);
