//! Bad inputs of the tracker (issue #4) and a fast small tracking case; each
//! error names its cause and the tracker stays usable afterwards.

mod track_common;

use organflow::mesh::{cube_sphere, QuadMesh, QuadTopology, TriMesh};
use organflow::track::{Target, TrackConfig, TrackError, Tracker};
use organflow::Vec3;
use std::sync::Arc;
use track_common::*;

fn sphere_target(r: f64, centre: Vec3, cfg: &TrackConfig) -> Target {
    let t = cube_sphere(24, r, centre).triangulate();
    Target::from_surface(&t, cfg).unwrap()
}

fn small_cfg() -> TrackConfig {
    TrackConfig {
        max_iter: 30,
        ..Default::default()
    }
}

/// A 152-vertex ball of radius 15 tracked onto a 16 mm ball: the vertices end
/// on the target surface (mean |r - 16| <= 0.05 mm; 1 mm to go at the start).
#[test]
fn small_ball_is_tracked_onto_a_larger_ball() {
    let cfg = small_cfg();
    let src = cube_sphere(5, 15.0, Vec3::zeros());
    let dense = cube_sphere(24, 16.0, Vec3::zeros()).triangulate();
    let target = Target::from_surface(&dense, &cfg).unwrap();
    let mut tr = Tracker::new(cfg).unwrap();
    let r = tr.track(&src, &target).unwrap();
    let d = distances(&r.mesh.positions, &dense);
    assert!(mean(&d) <= 0.05, "mean distance {}", mean(&d));
    assert_eq!(r.flipped_faces, 0);
    assert!(r
        .mesh
        .positions
        .iter()
        .all(|p| p.iter().all(|c| c.is_finite())));
    // The tracker keeps working after a bad frame (next test cases) and here
    // warm-starts the next call from these momenta.
    let r2 = tr.track(&r.mesh, &target).unwrap();
    assert!(r2.warm_started);
}

#[test]
fn empty_target_is_reported() {
    let err = Target::from_surface(&TriMesh::default(), &TrackConfig::default()).unwrap_err();
    assert!(matches!(err, TrackError::EmptyTarget));
    assert!(err.to_string().contains("empty"), "{err}");
}

#[test]
fn non_finite_target_is_reported() {
    let mut t = cube_sphere(4, 10.0, Vec3::zeros()).triangulate();
    t.positions[3].x = f64::NAN;
    let err = Target::from_surface(&t, &TrackConfig::default()).unwrap_err();
    assert!(err.to_string().contains("non-finite"), "{err}");
}

#[test]
fn empty_and_non_finite_sources_are_reported() {
    let cfg = small_cfg();
    let target = sphere_target(15.0, Vec3::zeros(), &cfg);
    let mut tr = Tracker::new(cfg).unwrap();
    let empty = QuadMesh::new(Arc::new(QuadTopology::new(0, vec![]).unwrap()), vec![]).unwrap();
    let err = tr.track(&empty, &target).unwrap_err();
    assert!(matches!(err, TrackError::EmptySource), "{err}");
    let mut bad = cube_sphere(4, 15.0, Vec3::zeros());
    bad.positions[5].y = f64::INFINITY;
    let err = tr.track(&bad, &target).unwrap_err();
    assert!(err.to_string().contains("vertex 5"), "{err}");
    // Still usable.
    assert!(tr
        .track(&cube_sphere(4, 15.0, Vec3::zeros()), &target)
        .is_ok());
}

/// Source and target 200 mm apart: a clear failure, no optimisation, no NaN.
#[test]
fn far_apart_surfaces_fail_clearly() {
    let cfg = small_cfg();
    let target = sphere_target(15.0, Vec3::new(200.0, 0.0, 0.0), &cfg);
    let mut tr = Tracker::new(cfg).unwrap();
    let err = tr
        .track(&cube_sphere(4, 15.0, Vec3::zeros()), &target)
        .unwrap_err();
    assert!(matches!(err, TrackError::TooFar { .. }), "{err}");
    assert!(err.to_string().contains("too far apart"), "{err}");
}

/// A target 10x the size (e.g. cm read as mm): explained, not attempted.
#[test]
fn ten_times_larger_target_is_explained() {
    let cfg = small_cfg();
    let target = sphere_target(150.0, Vec3::zeros(), &cfg);
    let mut tr = Tracker::new(cfg).unwrap();
    let err = tr
        .track(&cube_sphere(4, 15.0, Vec3::zeros()), &target)
        .unwrap_err();
    assert!(matches!(err, TrackError::ScaleMismatch { .. }), "{err}");
    assert!(err.to_string().contains("units"), "{err}");
}

/// A source in metres (a 0.03 "mm" ball): the message prints its area with
/// three significant digits (it read "the source's 0 mm^2" beside the ratio).
#[test]
fn scale_mismatch_prints_small_areas_with_their_digits() {
    let cfg = small_cfg();
    let target = sphere_target(30.0, Vec3::zeros(), &cfg);
    let source = cube_sphere(4, 0.03, Vec3::zeros());
    let area: f64 = source.triangulate().area();
    let msg = Tracker::new(cfg)
        .unwrap()
        .track(&source, &target)
        .unwrap_err()
        .to_string();
    let shown = msg
        .split("the source's ")
        .nth(1)
        .and_then(|t| t.split(" mm^2").next())
        .unwrap_or_else(|| panic!("{msg}"));
    let shown: f64 = shown.parse().unwrap_or_else(|_| panic!("{msg}"));
    assert!(
        (shown / area - 1.0).abs() < 0.02,
        "{shown} vs {area}: {msg}"
    );
    assert!(
        shown.to_string().len() >= 5,
        "three significant digits: {msg}"
    );
}

/// A source past the vertex bound is refused up front (a 60k-vertex source
/// ran over 5 minutes with nothing printed), naming the count, the bound and
/// the remedy (the error comes from the check before any optimisation; no
/// timing is asserted).
#[test]
fn too_many_source_vertices_are_refused_up_front() {
    let cfg = small_cfg();
    let target = sphere_target(30.0, Vec3::zeros(), &cfg);
    let source = cube_sphere(58, 30.0, Vec3::zeros());
    let n = source.positions.len();
    assert!(n > organflow::track::MAX_SOURCE_VERTICES);
    let err = Tracker::new(cfg)
        .unwrap()
        .track(&source, &target)
        .unwrap_err();
    assert!(
        matches!(err, TrackError::TooManyVertices(m) if m == n),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains(&format!("{n} vertices: tracking is refused above 20000"))
            && msg.contains("organflow mesh --vertices"),
        "{msg}"
    );
}

#[test]
fn bad_config_is_rejected() {
    let cfg = TrackConfig {
        kernel_width: 0.0,
        ..Default::default()
    };
    assert!(Tracker::new(cfg)
        .unwrap_err()
        .to_string()
        .contains("kernel_width"));
    let cfg = TrackConfig {
        noise_std: f64::NAN,
        ..Default::default()
    };
    assert!(Tracker::new(cfg).is_err());
}

/// The config reads from TOML with the paper's defaults filled in.
#[test]
fn config_defaults_are_the_papers() {
    let cfg: TrackConfig = toml::from_str("attachment = \"varifold\"").unwrap();
    assert_eq!(cfg.kernel_width, 8.0);
    assert_eq!(cfg.attachment_width, 8.0);
    assert_eq!(cfg.noise_std, 1e-4);
    assert_eq!(cfg.timepoints, 15);
    assert_eq!(cfg.max_iter, 100);
}

/// Sizes that come from a wrong voxel spacing (metres of "organ") are refused
/// before anything is allocated from them, and the tracker stays usable: a
/// target spanning 10 m, and a source needing more control points than the
/// tracker holds (a 100 mm ball at a 1.5 mm kernel width).
#[test]
fn implausible_sizes_are_refused_before_allocating() {
    let cfg = small_cfg();
    let far = [
        Vec3::zeros(),
        Vec3::new(1e4, 0.0, 0.0),
        Vec3::new(0.0, 1e4, 1e4),
    ];
    let e = Target::from_points(&far, None, &cfg).unwrap_err();
    assert!(
        matches!(e, TrackError::BadTarget(_)) && e.to_string().contains("not an organ"),
        "{e}"
    );
    // An organ-sized surface 1e20 mm from the origin (a wrong image position):
    // grid indices would lose their precision (a panic before).
    let offset = Vec3::new(1e20, 0.0, 0.0);
    let shifted: Vec<Vec3> = cube_sphere(6, 15.0, Vec3::zeros())
        .positions
        .iter()
        .map(|p| p + offset)
        .collect();
    let e = Target::from_points(&shifted, None, &cfg).unwrap_err();
    assert!(e.to_string().contains("not world millimetres"), "{e}");
    let fine = TrackConfig {
        kernel_width: 1.5,
        ..small_cfg()
    };
    let target = sphere_target(100.0, Vec3::zeros(), &fine);
    let mut tracker = Tracker::new(fine).unwrap();
    let e = tracker
        .track(&cube_sphere(12, 100.0, Vec3::zeros()), &target)
        .unwrap_err();
    assert!(
        matches!(e, TrackError::TooManyControlPoints { .. })
            && e.to_string().contains("control points"),
        "{e}"
    );
    // The same tracker then tracks an organ-sized pair.
    let small = sphere_target(15.5, Vec3::zeros(), tracker.config());
    let ok = tracker.track(&cube_sphere(5, 15.0, Vec3::zeros()), &small);
    assert!(ok.is_ok(), "{:?}", ok.err());
}
