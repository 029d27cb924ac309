//! Issue #5 speed goal: all descriptors except the geodesic PDE for a
//! 350-vertex mesh in <= 2 ms. Measured on a 386-vertex cube sphere (the
//! nearest above 350) stretched onto the (34, 24, 17) mm ellipsoid, against a
//! reference, with the allocation-free `compute_into`.

use criterion::{criterion_group, criterion_main, Criterion};
use organflow::describe::{DescribeConfig, DescriptorSolver, Descriptors};
use organflow::mesh::cube_sphere;
use organflow::Vec3;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let s = cube_sphere(8, 1.0, Vec3::zeros());
    let mesh = s
        .with_positions(
            s.positions
                .iter()
                .map(|p| Vec3::new(34.0 * p.x, 24.0 * p.y, 17.0 * p.z))
                .collect(),
        )
        .expect("finite positions");
    let frame = mesh
        .with_positions(mesh.positions.iter().map(|p| 1.05 * p).collect())
        .expect("finite positions");
    let mut solver = DescriptorSolver::new(DescribeConfig::default());
    let reference = solver.compute(&mesh, None, None).expect("valid mesh");
    let mut out = Descriptors::new(mesh.topology().clone());
    c.bench_function("describe_386_vertices_with_reference", |b| {
        b.iter(|| {
            solver
                .compute_into(black_box(&frame), Some(&reference), None, &mut out)
                .expect("valid mesh");
            black_box(&out);
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
