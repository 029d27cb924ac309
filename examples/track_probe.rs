#[path = "../tests/track_common/mod.rs"]
mod track_common;
use organflow::simulate::shapes::Shape;
use organflow::track::{Attachment, Target, TrackConfig, Tracker};
use organflow::Vec3;
use track_common::*;

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .init();
    let env = |k: &str, d: f64| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    let shape = Shape::Bladder;
    let src = quad_on(&shape, 8);
    let sx = env("SX", 1.0);
    let dense = dense_on(&shape, 48, |p| Vec3::new(sx * p.x, p.y, p.z));
    let cfg = TrackConfig {
        attachment: if env("VF", 0.0) > 0.0 {
            Attachment::Varifold
        } else {
            Attachment::PointCloud
        },
        max_iter: env("IT", 30.0) as usize,
        field_spacing: Some(env("H", 2.0)),
        prune_factor: if env("PRUNE", 0.0) > 0.0 {
            Some(env("PRUNE", 0.0))
        } else {
            None
        },
        tolerance: env("TOL", 1e-5),
        ..Default::default()
    };
    let target = Target::from_surface(&dense, &cfg).unwrap();
    let mut tr = Tracker::new(cfg).unwrap();
    let cpu = || -> f64 {
        std::fs::read_to_string("/proc/thread-self/schedstat")
            .unwrap()
            .split_whitespace()
            .next()
            .unwrap()
            .parse::<f64>()
            .unwrap()
            / 1e6
    };
    let c0 = cpu();
    let r = tr.track(&src, &target).unwrap();
    let c1 = cpu();
    println!("cpu ms {:.0}", c1 - c0);
    let moved: Vec<f64> = r
        .mesh
        .positions
        .iter()
        .zip(&src.positions)
        .map(|(a, b)| (a - b).norm())
        .collect();
    let d = distances(&r.mesh.positions, &dense);
    let err: Vec<f64> = r.mesh.positions.iter().zip(&src.positions).map(|(a, b)| (a - Vec3::new(sx * b.x, b.y, b.z)).norm()).collect();
    println!("error vs truth {:.4}", mean(&err));
    println!(
        "moved {:.4} dist {:.4} it {} ev {} cp {} ms {:.0} data {:.4e} reg {:.4e} stop {}",
        mean(&moved),
        mean(&d),
        r.iterations,
        r.evaluations,
        r.control_points,
        r.ms,
        r.cost_data,
        r.cost_reg,
        r.stop
    );
}
