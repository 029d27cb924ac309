//! The stateful solver: warm start, fixed R, tolerance, and bad inputs.

mod feature_common;
use feature_common::{ellipsoid_points, features, fib_dirs};
use organflow::geodesic::{compute_feature, GeodesicConfig, GeodesicError, GeodesicSolver};
use organflow::simulate::shapes::{rasterize, Shape};
use organflow::volume::{Grid, Mask, Volume};
use organflow::Vec3;

const AX: [f64; 3] = [20.0, 14.0, 11.0];

fn grid() -> Grid {
    Grid::axis_aligned([50, 36, 30], [1.0; 3], Vec3::new(-24.5, -17.5, -14.5))
}

fn ellipsoid(ax: [f64; 3], centre: Vec3) -> Mask {
    let s = Shape::Ellipsoid { semi_axes: ax };
    rasterize(&grid(), |p| s.contains(p - centre))
}

#[test]
fn warm_start_gives_the_same_feature_in_fewer_cycles() {
    // Frame 2 is frame 1 slightly deformed and moved (as at 8 volumes/s).
    let a = ellipsoid(AX, Vec3::zeros());
    let ax_b = [AX[0] * 1.01, AX[1] * 0.995, AX[2] * 0.995];
    let b = ellipsoid(ax_b, Vec3::new(0.6, -0.3, 0.2));
    let mut solver = GeodesicSolver::new(GeodesicConfig::default());
    let fa = solver.solve(&a).unwrap();
    let r = solver.radius().unwrap();
    assert_eq!(fa.radius_mm, r);
    let warm = solver.solve(&b).unwrap();
    assert!(warm.stats.warm_started);
    assert_eq!(warm.radius_mm, r, "R is fixed at the first solve");
    let mut cold_solver = GeodesicSolver::new(GeodesicConfig::default());
    cold_solver.set_radius(r);
    let cold = cold_solver.solve(&b).unwrap();
    assert!(!cold.stats.warm_started);
    // A cold start first solves the problem on the 2x coarser grid (1/8 of
    // the nodes) and starts the fine cycles from it; the warm start skips
    // that solve and needs no more fine cycles. Counting every V-cycle run,
    // coarse or fine, the warm start runs fewer.
    let (w, c) = (&warm.stats, &cold.stats);
    assert!(
        w.coarse_cycles == 0 && c.coarse_cycles > 0,
        "coarse cycles: warm {}, cold {}",
        w.coarse_cycles,
        c.coarse_cycles
    );
    assert!(
        w.cycles <= c.cycles && w.cycles + w.coarse_cycles < c.cycles + c.coarse_cycles,
        "warm {} vs cold {} + {} coarse cycles",
        w.cycles,
        c.cycles,
        c.coarse_cycles
    );
    // Relative to a start from h = 0 (relative residual 1).
    assert!(
        w.initial_residual < 0.1,
        "warm initial residual {}",
        w.initial_residual
    );
    let pts: Vec<Vec3> = ellipsoid_points(ax_b, &fib_dirs(300))
        .iter()
        .map(|p| p + Vec3::new(0.6, -0.3, 0.2))
        .collect();
    let (fw, fc) = (features(&warm, &pts), features(&cold, &pts));
    let worst = fw
        .iter()
        .zip(&fc)
        .map(|(w, c)| ((w - c) / c).abs())
        .fold(0.0, f64::max);
    // Both are converged to the default tolerance: <= 1e-4 relative (issue #2).
    eprintln!(
        "warm {} cycles (initial residual {:.1e}), cold {} + {} coarse cycles (initial {:.1e}); max rel diff {worst:.1e}",
        w.cycles, w.initial_residual, c.cycles, c.coarse_cycles, c.initial_residual
    );
    assert!(worst <= 1e-4, "warm vs cold feature differ by {worst}");
}

#[test]
fn recycled_output_arrays_give_the_same_fields() {
    // A streaming caller hands each field back; the next solve reuses its
    // arrays. Two solvers see the same frames (so the same warm starts), one
    // recycling: the fields must be identical, 0 off the domain included
    // (frame b's domain differs from a's, so stale lengths would show).
    let a = ellipsoid(AX, Vec3::zeros());
    let b = ellipsoid(
        [AX[0] * 1.04, AX[1] * 0.97, AX[2]],
        Vec3::new(1.0, -0.5, 0.3),
    );
    let mut plain = GeodesicSolver::new(GeodesicConfig::default());
    let mut recycling = GeodesicSolver::new(GeodesicConfig::default());
    // The one-shot function hands over the solver's own h instead of a copy.
    let once = compute_feature(&a, &GeodesicConfig::default()).unwrap();
    let first = GeodesicSolver::new(GeodesicConfig::default())
        .solve(&a)
        .unwrap();
    assert!(once.h == first.h && once.l0 == first.l0 && once.l1 == first.l1);
    for m in [&a, &b, &a] {
        let f = plain.solve(m).unwrap();
        let g = recycling.solve(m).unwrap();
        assert_eq!(f.kind, g.kind);
        assert!(
            f.h == g.h && f.l0 == g.l0 && f.l1 == g.l1,
            "recycled arrays changed the fields"
        );
        let off_domain = g.kind.iter().zip(g.l0.iter().zip(g.l1.iter()));
        assert!(off_domain
            .filter(|(&k, _)| k != 1)
            .all(|(_, (&x, &y))| x == 0.0 && y == 0.0));
        recycling.recycle(g);
    }
}

#[test]
fn default_tolerance_is_tight_enough() {
    // Tightening the tolerance 10x changes the feature by < 1e-4 relative.
    let m = ellipsoid(AX, Vec3::new(0.3, 0.2, -0.1));
    let pts: Vec<Vec3> = ellipsoid_points(AX, &fib_dirs(300))
        .iter()
        .map(|p| p + Vec3::new(0.3, 0.2, -0.1))
        .collect();
    let cfg = GeodesicConfig::default();
    let tight = GeodesicConfig {
        tolerance: cfg.tolerance / 10.0,
        ..cfg.clone()
    };
    let f1 = features(&compute_feature(&m, &cfg).unwrap(), &pts);
    let f2 = features(&compute_feature(&m, &tight).unwrap(), &pts);
    let worst = f1
        .iter()
        .zip(&f2)
        .map(|(a, b)| ((a - b) / b).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-4,
        "10x tighter tolerance changes the feature by {worst}"
    );
}

#[test]
fn sphere_may_extend_past_the_image() {
    // A ball cut by the image border: the solver grid is the sphere's box, not the image.
    let g = Grid::axis_aligned([26, 40, 40], [1.0; 3], Vec3::new(-6.0, -19.5, -19.5));
    let m = rasterize(&g, |p| p.norm() <= 15.0);
    let f = compute_feature(&m, &GeodesicConfig::default()).unwrap();
    let lo = f.grid.to_world(Vec3::zeros());
    assert!(
        lo.x < g.to_world(Vec3::zeros()).x - 10.0,
        "grid starts at {lo:?}"
    );
    let s = f
        .sample(&[Vec3::new(15.0, 0.0, 0.0), Vec3::new(0.0, 15.0, 0.0)])
        .unwrap();
    assert!(s.iter().all(|v| v.feature.is_finite() && v.feature > 0.0));
}

#[test]
fn bad_inputs_are_errors_with_messages() {
    let g = grid();
    let empty = Volume::filled(g.clone(), 0u8);
    let e = compute_feature(&empty, &GeodesicConfig::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("empty"), "{e}");
    // A slab two voxels thick erodes to nothing.
    let slab = rasterize(&g, |p| {
        p.z.abs() < 1.0 && p.x.abs() < 10.0 && p.y.abs() < 10.0
    });
    let e = compute_feature(&slab, &GeodesicConfig::default()).unwrap_err();
    assert!(
        matches!(e, GeodesicError::Volume(_)) && e.to_string().contains("erodes to nothing"),
        "{e}"
    );
    let m = ellipsoid(AX, Vec3::zeros());
    let small = GeodesicConfig {
        radius_mm: Some(8.0),
        ..Default::default()
    };
    let e = compute_feature(&m, &small).unwrap_err().to_string();
    assert!(e.contains("beyond the sphere radius R = 8.00 mm"), "{e}");
    // R = 200 mm at 1 mm voxels: a 409^3 grid (~4.5 GB) aborted on memory;
    // it is refused before anything is allocated, with what to do.
    let huge = GeodesicConfig {
        radius_mm: Some(200.0),
        ..Default::default()
    };
    let e = compute_feature(&m, &huge).unwrap_err().to_string();
    assert!(
        e.contains(
            "the solver grid [409, 409, 409] for R = 200.0 mm has 68417929 nodes, about 4.5 GB"
        ) && e.contains("at most 67108864 nodes")
            && e.contains("use a smaller radius (--radius or geodesic.radius_factor)"),
        "{e}"
    );
    // 0, and a tolerance under the residual's rounding floor (which ran
    // all 100 cycles, 15 s at 1e-300), are refused before solving.
    for tolerance in [0.0, 1e-300, f64::NAN] {
        let bad_tol = GeodesicConfig {
            tolerance,
            ..Default::default()
        };
        let e = compute_feature(&m, &bad_tol).unwrap_err().to_string();
        assert!(e.contains("tolerance") && e.contains("[1e-14, 1)"), "{e}");
    }

    let f = compute_feature(&m, &GeodesicConfig::default()).unwrap();
    let pts = [
        Vec3::new(20.0, 0.0, 0.0),
        Vec3::new(500.0, 0.0, 0.0),
        Vec3::zeros(),
    ];
    let e = f.sample(&pts).unwrap_err().to_string();
    assert!(
        e.contains("point 1 (500.000, 0.000, 0.000)")
            && e.contains("outside the solver grid")
            && e.contains("outside the sphere of radius R"),
        "{e}"
    );
    let e = f
        .sample(&[Vec3::new(20.0, 0.0, 0.0), Vec3::zeros()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("point 1") && e.contains("inside S_e"), "{e}");
    // In the grid's corner, beyond the sphere: the message says so, with R
    // (it had said "inside S_e or outside the sphere" for both).
    let corner = f.centre + Vec3::new(0.9, 0.9, 0.0) * f.radius_mm;
    let e = f.sample(&[corner]).unwrap_err().to_string();
    let r = format!("outside the sphere of radius R = {:.3} mm", f.radius_mm);
    assert!(e.contains("point 0") && e.contains(&r), "{e}");
    let e = f
        .sample(&[Vec3::new(f64::NAN, 0.0, 0.0)])
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a finite position"), "{e}");
    assert!(f.implicit_curvature(&[Vec3::new(500.0, 0.0, 0.0)]).is_err());
}

#[test]
fn oblique_anisotropic_affine_is_honoured() {
    // A ball on a grid rotated 30 degrees about (1, 2, 3) with 0.9 x 1.1 x 1.6 mm
    // voxels: the solver works on that lattice, and L0 = R - |x - c| still holds
    // within one coarse voxel (1.6 mm: the staircase along the coarse axis).
    let rot = nalgebra::Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(Vec3::new(1.0, 2.0, 3.0)),
        30f64.to_radians(),
    );
    let sp = [0.9, 1.1, 1.6];
    let mut affine = nalgebra::Matrix4::identity();
    for i in 0..3 {
        for j in 0..3 {
            affine[(i, j)] = rot[(i, j)] * sp[j];
        }
    }
    let dims = [44, 36, 26];
    let centre_index = Vec3::new(21.5, 17.5, 12.5);
    let origin = -(rot
        * Vec3::new(
            centre_index.x * sp[0],
            centre_index.y * sp[1],
            centre_index.z * sp[2],
        ));
    for a in 0..3 {
        affine[(a, 3)] = origin[a] + 0.3;
    }
    let g = Grid { dims, affine };
    let c = Vec3::new(0.3, 0.3, 0.3);
    let m = rasterize(&g, |p| (p - c).norm() <= 15.0);
    let cfg = GeodesicConfig {
        radius_mm: Some(30.0),
        centre_mm: Some([c.x, c.y, c.z]),
        ..Default::default()
    };
    let f = compute_feature(&m, &cfg).unwrap();
    assert!(
        (f.grid.affine.fixed_view::<3, 3>(0, 0) - g.affine.fixed_view::<3, 3>(0, 0))
            .abs()
            .max()
            < 1e-12
    );
    let pts: Vec<Vec3> = fib_dirs(200).iter().map(|d| c + d * 15.0).collect();
    for (p, s) in pts.iter().zip(f.sample(&pts).unwrap()) {
        assert!((s.l0 - 15.0).abs() < 1.6, "L0 {} at {p:?}", s.l0);
    }
}

#[test]
fn an_organ_far_smaller_than_the_one_that_fixed_r_is_refused() {
    // The same ellipsoid in voxels a tenth the size (a frame at a wrong
    // spacing): R from the first frame is ~16 times its half-extent, and the
    // grid around that R would be 1000 times the organ's. Refused before
    // solving; a configured R is the user's choice and is not checked (here
    // the grid-size limit refuses it).
    let a = ellipsoid(AX, Vec3::zeros());
    let mut small = a.clone();
    small.grid = Grid::axis_aligned([50, 36, 30], [0.1; 3], Vec3::new(-2.45, -1.75, -1.45));
    let mut solver = GeodesicSolver::new(GeodesicConfig::default());
    let r = solver.solve(&a).unwrap().radius_mm;
    let err = solver.solve(&small).unwrap_err();
    assert!(matches!(err, GeodesicError::RadiusOffScale { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("fixed by an earlier frame") && msg.contains("another scale"),
        "{msg}"
    );
    // The solver goes on: the organ at its own scale still solves with that R.
    assert_eq!(solver.solve(&a).unwrap().radius_mm, r);
    let cfg = GeodesicConfig {
        radius_mm: Some(r),
        ..GeodesicConfig::default()
    };
    let mut fixed = GeodesicSolver::new(cfg);
    let other = fixed.solve(&small).map(|_| ()).unwrap_err();
    assert!(
        !matches!(other, GeodesicError::RadiusOffScale { .. }),
        "{other}"
    );
    println!("configured R on the small organ: {other}");
}
