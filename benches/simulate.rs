//! Frame generation time of the simulator at the default size (bladder,
//! 1 mm voxels, 80 x 69 x 65 grid): rest, mid-inhale and peak frames, and
//! with boundary noise. Run: cargo bench --bench simulate -- --warm-up-time 1 --measurement-time 3

use criterion::{criterion_group, criterion_main, Criterion};
use organflow::simulate::{Pathology, SimConfig, Simulator};

fn frames(c: &mut Criterion) {
    let sim = Simulator::new(SimConfig {
        jitter: 0.0,
        cycles: 1,
        ..SimConfig::default()
    })
    .expect("default configuration");
    let peak = sim.truth().peak_frames[0];
    c.bench_function("simulate_new_default", |b| {
        b.iter(|| Simulator::new(SimConfig::default()).expect("default"))
    });
    c.bench_function("simulate_frame_rest", |b| b.iter(|| sim.frame(0)));
    c.bench_function("simulate_frame_mid", |b| b.iter(|| sim.frame(peak / 2)));
    c.bench_function("simulate_frame_peak", |b| b.iter(|| sim.frame(peak)));
    let sag = Simulator::new(SimConfig {
        pathology: Some(Pathology::Sag),
        noise: 0.05,
        ..SimConfig::default()
    })
    .expect("sag configuration");
    c.bench_function("simulate_frame_peak_sag_noise", |b| {
        b.iter(|| sag.frame(16))
    });
}

criterion_group!(benches, frames);
criterion_main!(benches);
