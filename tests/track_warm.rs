//! Warm starts across a change of control grid (issue #4: "the stateful
//! solver warm-starts from the previous frame's momenta").

mod track_common;

use organflow::mesh::cube_sphere;
use organflow::track::{Target, TrackConfig, Tracker};
use organflow::Vec3;
use track_common::*;

/// A ball translating 2.5 mm per frame: by the third frame the source has
/// left its first control grid (more than half a spacing, 4 mm), so a new
/// grid is laid and the previous velocity field (a 2.5 mm translation, the
/// right guess) transported onto it. That start must count as warm, start
/// far closer than zero momenta (cost < 5 % of the cold start's: measured
/// 8.5e3 vs 2.3e5) and land on the surface (mean distance <= 0.1 mm, the
/// issue's bar for a known deformation). The evaluation counts are printed,
/// not compared: the stopping rule (a full step moving the vertices < 0.02 mm)
/// ends the two runs at different accuracies on this coarse 152-vertex ball
/// with 2.5 mm steps (measured 0.091 mm transported, 0.094 mm cold).
#[test]
fn momenta_are_transported_to_a_new_control_grid() {
    let cfg = TrackConfig {
        max_iter: 30,
        ..Default::default()
    };
    let centre = |t: usize| Vec3::new(2.5 * t as f64, 0.0, 0.0);
    let dense = |t: usize| cube_sphere(24, 15.0, centre(t)).triangulate();
    let mut mesh = cube_sphere(5, 15.0, centre(0));
    let mut tr = Tracker::new(cfg.clone()).unwrap();
    let mut grids = Vec::new();
    for t in 1..=3 {
        let target = Target::from_surface(&dense(t), &cfg).unwrap();
        let before = mesh.clone();
        let r = tr.track(&mesh, &target).unwrap();
        grids.push(tr.control_points()[0]);
        if t == 3 {
            assert!(r.warm_started, "transported start counts as warm");
            assert_ne!(grids[1], grids[2], "frame 3 should have a new grid");
            let cold = Tracker::new(cfg.clone())
                .unwrap()
                .track(&before, &target)
                .unwrap();
            let (dw, dc) = (
                mean(&distances(&r.mesh.positions, &dense(t))),
                mean(&distances(&cold.mesh.positions, &dense(t))),
            );
            eprintln!(
                "new grid: transported start cost {:.0}, {} evaluations ({dw:.4} mm); cold {:.0}, {} ({dc:.4} mm)",
                r.cost_start, r.evaluations, cold.cost_start, cold.evaluations
            );
            assert!(r.cost_start < 0.05 * cold.cost_start);
            assert!(dw <= 0.1, "transported start ends {dw} mm off");
        } else if t == 2 {
            assert_eq!(grids[0], grids[1], "frame 2 should keep the grid");
        }
        mesh = r.mesh;
    }
}
