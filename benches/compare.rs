//! Spherical map speed (issue #9 target: <= 25 ms for a 1,400-vertex mesh;
//! anchor: lapy + SciPy shift-invert ARPACK, 7 eigenpairs, 22 ms).
//! Meshes: cube-sphere grids pushed onto a 45 x 32 x 24 mm ellipsoid
//! (n = 15: 1,352 vertices; n = 16: 1,538 vertices).

use criterion::{criterion_group, criterion_main, Criterion};
use organflow::compare::resample::Resampler;
use organflow::compare::spherical_map;
use organflow::mesh::cube_sphere;
use organflow::Vec3;

fn ellipsoid(n: usize) -> organflow::mesh::QuadMesh {
    let s = cube_sphere(n, 1.0, Vec3::zeros());
    let axes = Vec3::new(45.0, 32.0, 24.0);
    let pos = s.positions.iter().map(|p| p.component_mul(&axes)).collect();
    s.with_positions(pos).expect("same vertex count")
}

fn bench(c: &mut Criterion) {
    for n in [15, 16] {
        let mesh = ellipsoid(n);
        let v = mesh.positions.len();
        c.bench_function(&format!("spherical_map_{v}_vertices"), |b| {
            b.iter(|| spherical_map(&mesh).expect("genus-0 ellipsoid"))
        });
    }
    let a = spherical_map(&ellipsoid(15)).expect("map");
    let b = spherical_map(&ellipsoid(16)).expect("map");
    let values: Vec<f64> = b.points.iter().map(|p| p.x * p.y).collect();
    c.bench_function("resample_1538_to_1352_k4", |bench| {
        bench.iter(|| {
            Resampler::new(&b.points)
                .and_then(|r| r.resample(&values, &a.points, 4))
                .expect("resample")
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
