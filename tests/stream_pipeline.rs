//! The streaming pipeline through its library API, on sequences generated in
//! the test (small grids at 2 mm spacing so each run takes a few seconds).

use organflow::simulate::shapes::{grid_around, rasterize, Shape};
use organflow::stream::{
    Frame, FramePayload, LivePolicy, OutputOptions, Pipeline, PipelineConfig, SaveMeshes, Status,
    Summary,
};
use organflow::volume::Mask;
use organflow::Vec3;

/// Ellipsoid breathing by a volume-preserving stretch along x:
/// s(t) = depth sin^2(pi t / T) (rest at t = k T), scaling (1+s, 1/sqrt(1+s), 1/sqrt(1+s)).
fn breathing_mask(phase: f64, depth: f64, spacing: f64) -> Mask {
    let shape = Shape::Ellipsoid {
        semi_axes: [30.0, 24.0, 20.0],
    };
    let s = 1.0 + depth * (std::f64::consts::PI * phase).sin().powi(2);
    let q = 1.0 / s.sqrt();
    let grid = grid_around(&shape, Vec3::zeros(), [spacing; 3], 12.0);
    rasterize(&grid, |p| {
        shape.contains(Vec3::new(p.x / s, p.y / q, p.z / q))
    })
}

fn config(fps: f64) -> PipelineConfig {
    let mut cfg = PipelineConfig::default();
    cfg.runtime.fps = fps;
    cfg.mesh.vertices = 200;
    // A lighter LDDMM (fewer time points and iterations) keeps the test fast;
    // the runtime, not the tracker's accuracy, is under test here.
    cfg.track.timepoints = 6;
    cfg.track.max_iter = 15;
    cfg
}

fn options(dir: &std::path::Path) -> OutputOptions {
    OutputOptions {
        out_dir: dir.to_path_buf(),
        save_meshes: SaveMeshes::Every(10),
        plots: true,
    }
}

/// Streams `frames` through a pipeline; returns the records and the summary.
fn run(
    cfg: PipelineConfig,
    dir: &std::path::Path,
    frames: impl IntoIterator<Item = Frame>,
) -> (Vec<organflow::stream::FrameRecord>, Summary) {
    let p = Pipeline::start(cfg, options(dir)).unwrap();
    let rx = p.records();
    let tx = p.sender();
    for f in frames {
        tx.send(f).unwrap();
    }
    drop(tx);
    let summary = p.finish().unwrap();
    (rx.iter().collect(), summary)
}

#[test]
fn one_record_per_frame_in_order_despite_bad_frames() {
    let dir = tempfile::tempdir().unwrap();
    let rest = breathing_mask(0.0, 0.2, 2.0);
    let mut empty = rest.clone();
    empty.data.fill(0);
    let frames = (0..10).map(|i| {
        let payload = match i {
            3 => FramePayload::Failed("frame_0003.nii: not a NIfTI-1 header".into()),
            6 => FramePayload::Mask(empty.clone()),
            _ => FramePayload::Mask(breathing_mask(i as f64 / 16.0, 0.2, 2.0)),
        };
        Frame::new(i, i as f64 / 8.0, payload)
    });
    let (recs, s) = run(config(8.0), dir.path(), frames);
    let idx: Vec<usize> = recs.iter().map(|r| r.frame).collect();
    assert_eq!(idx, (0..10).collect::<Vec<_>>());
    assert_eq!(recs[3].status, Status::Error);
    assert!(recs[3]
        .error
        .as_deref()
        .unwrap()
        .contains("not a NIfTI-1 header"));
    assert_eq!(recs[6].status, Status::Error);
    assert!(
        recs[6].error.as_deref().unwrap().contains("empty"),
        "{:?}",
        recs[6].error
    );
    // The stream goes on after each bad frame, tracking from the last good mesh.
    assert!(recs[4].status == Status::Ok && recs[7].status == Status::Ok);
    assert!(recs[9].corr.geodesic.is_some());
    assert_eq!((s.frames, s.ok, s.errors, s.skipped), (10, 8, 2, 0));
    // frames.ndjson holds the same records, one line each, in order.
    let text = std::fs::read_to_string(dir.path().join("frames.ndjson")).unwrap();
    let lines: Vec<organflow::stream::FrameRecord> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // (serde_json parses floats to within an ulp or so, hence the tolerance.)
    assert_eq!(lines.len(), recs.len());
    for (a, b) in lines.iter().zip(&recs) {
        assert_eq!((a.frame, a.status, &a.error), (b.frame, b.status, &b.error));
        let (x, y) = (
            a.corr.geodesic.unwrap_or(0.0),
            b.corr.geodesic.unwrap_or(0.0),
        );
        assert!((x - y).abs() < 1e-12);
    }
    // summary.json parses back to the returned summary; outputs exist.
    let back: Summary =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(
        (back.frames, back.ok, back.errors),
        (s.frames, s.ok, s.errors)
    );
    assert_eq!(back.config, s.config);
    for f in [
        "reference.vtk",
        "motion_pattern.vtk",
        "meshes/frame_0000.vtk",
        "plots/correlation.svg",
        "plots/track_error.svg",
    ] {
        assert!(dir.path().join(f).is_file(), "{f} missing");
    }
    let m = organflow::mesh::read_mesh(&dir.path().join("motion_pattern.vtk")).unwrap();
    assert!(m.scalar("geodesic_feature").is_some() && m.scalar("elongation").is_some());
    // The reference frame's mesh holds the same arrays as later frames' (a
    // file series in a viewer); its maps relative to itself are 0.
    let f0 = organflow::mesh::read_mesh(&dir.path().join("meshes/frame_0000.vtk")).unwrap();
    let names: Vec<&str> = f0.scalars.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names.len(), 7, "{names:?}");
    for name in ["elongation", "distortion_deg"] {
        let v = f0.scalar(name).unwrap();
        assert!(v.iter().all(|x| x.abs() < 1e-12), "{name} at frame 0");
    }
}

/// A frame whose geodesic feature fails (an 80 mm cube in its image, one
/// voxel from each face: R = 0.8 x 80 mm does not reach its corners; a cube
/// filling the image is refused by the cleanup) must not become the reference
/// or the tracking source: frame 0 is such a frame (its remeshing succeeds),
/// so frame 1 becomes the reference and the others are ok; frame 5 is one
/// too (its tracking fails as well). Before, the cube stayed the reference
/// and every later frame failed its tracking (5x the area).
#[test]
fn a_frame_failing_after_tracking_is_not_tracked_from() {
    let dir = tempfile::tempdir().unwrap();
    let full = rasterize(
        &organflow::volume::Grid::axis_aligned([42; 3], [2.0; 3], Vec3::repeat(-41.0)),
        |p| p.abs().max() < 40.0,
    );
    let frames = (0..9).map(|i| {
        let mask = match i {
            0 | 5 => full.clone(),
            _ => breathing_mask(i as f64 / 16.0, 0.2, 2.0),
        };
        Frame::new(i, i as f64 / 8.0, FramePayload::Mask(mask))
    });
    // Without the volume check, which would refuse frame 5 before tracking
    // it (the case here is a frame the tracker did track).
    let mut cfg = config(8.0);
    cfg.runtime.max_volume_change = 0.0;
    let (recs, s) = run(cfg, dir.path(), frames);
    for r in &recs {
        let bad = r.frame == 0 || r.frame == 5;
        if bad {
            assert_eq!(r.status, Status::Error, "frame {}", r.frame);
            let e = r.error.as_deref().unwrap();
            let cause = if r.frame == 0 { "geodesic" } else { "tracking" };
            assert!(e.contains(cause), "frame {}: {e}", r.frame);
        } else {
            assert_eq!(r.status, Status::Ok, "frame {}: {:?}", r.frame, r.error);
            // Tracked from an ellipsoid frame (0.2 mm is well within the bar).
            assert!(r.track_mean_dist_mm.unwrap() < 0.5, "frame {}", r.frame);
        }
    }
    assert_eq!((s.ok, s.errors, s.reference_frame), (7, 2, Some(1)));
}

/// A frame that tracking could still follow but that is not the organ at
/// its volume (half of it cut away, a smaller ball: a failed segmentation)
/// is an error record and is not tracked from; the frames after it are
/// tracked as without it. The check compares with the median volume of the
/// last frames, so slow filling passes and a wrong first frame costs one.
#[test]
fn a_frame_off_the_reference_volume_is_refused_and_not_tracked_from() {
    let frame = |i: usize| breathing_mask(i as f64 / 16.0, 0.2, 2.0);
    let mut half = frame(4);
    let nx = half.grid.dims[0];
    half.data.slice_mut(ndarray::s![nx / 2.., .., ..]).fill(0);
    let ball = organflow::simulate::shapes::rasterize(&half.grid, |p| p.norm() <= 18.0);
    let clean = tempfile::tempdir().unwrap();
    let (base, _) = run(
        config(8.0),
        clean.path(),
        (0..8).map(|i| Frame::new(i, i as f64 / 8.0, FramePayload::Mask(frame(i)))),
    );
    let dir = tempfile::tempdir().unwrap();
    let frames = (0..8).map(|i| {
        let mask = match i {
            4 => half.clone(),
            6 => ball.clone(),
            _ => frame(i),
        };
        Frame::new(i, i as f64 / 8.0, FramePayload::Mask(mask))
    });
    let (recs, s) = run(config(8.0), dir.path(), frames);
    for i in [4, 6] {
        let e = recs[i].error.as_deref().unwrap_or_default();
        assert!(
            recs[i].status == Status::Error
                && e.contains("% below the")
                && e.contains("mL of the last accepted frames (median")
                && e.contains("max_volume_change"),
            "frame {i}: {e}"
        );
    }
    assert_eq!((s.ok, s.errors), (6, 2));
    // Frame 5 is tracked from frame 3's mesh, frame 7 from 5's: not the same
    // as the clean run (chained from 4, 6), but as close to the surface.
    for i in [5, 7] {
        let (a, b) = (
            recs[i].track_mean_dist_mm.unwrap(),
            base[i].track_mean_dist_mm.unwrap(),
        );
        assert!(
            a < 0.5 && (a - b).abs() < 0.1,
            "frame {i}: {a} vs clean {b} mm"
        );
    }
    // A slowly filling organ (+1 % a frame, +27 % in all) is followed; a run
    // of 6 half-cut frames is refused whole and the good frames after it are
    // not (refused frames stay out of the median); a wrong first frame (60 %
    // larger) costs the 7 frames before 8 agreeing ones are taken as the
    // organ's volume, not the stream.
    let grown = |i: usize, g: f64| {
        let shape = Shape::Ellipsoid {
            semi_axes: [30.0, 24.0, 20.0].map(|a| a * g.cbrt()),
        };
        let grid = grid_around(
            &Shape::Ellipsoid {
                semi_axes: [36.0, 29.0, 24.0],
            },
            Vec3::zeros(),
            [2.0; 3],
            8.0,
        );
        let s = 1.0 + 0.2 * (std::f64::consts::PI * i as f64 / 16.0).sin().powi(2);
        let q = 1.0 / s.sqrt();
        rasterize(&grid, |p| {
            shape.contains(Vec3::new(p.x / s, p.y / q, p.z / q))
        })
    };
    let errors = |frames: Vec<Frame>| -> Vec<usize> {
        let (recs, _) = run(config(8.0), tempfile::tempdir().unwrap().path(), frames);
        recs.iter()
            .filter(|r| r.status != Status::Ok)
            .map(|r| r.frame)
            .collect()
    };
    let mask = |i: usize, m: Mask| Frame::new(i, i as f64 / 8.0, FramePayload::Mask(m));
    let filling = (0..25).map(|i| mask(i, grown(i, 1.01f64.powi(i as i32))));
    assert_eq!(errors(filling.collect()), Vec::<usize>::new());
    let cut = (0..16).map(|i| {
        mask(
            i,
            if (4..10).contains(&i) {
                half.clone()
            } else {
                frame(i)
            },
        )
    });
    assert_eq!(errors(cut.collect()), (4..10).collect::<Vec<_>>());
    let wrong_first = (0..14).map(|i| mask(i, grown(i, if i == 0 { 1.6 } else { 1.0 })));
    assert_eq!(errors(wrong_first.collect()), (1..8).collect::<Vec<_>>());
    // 0 disables the check: the half organ is tracked (and reported ok).
    let mut off = config(8.0);
    off.runtime.max_volume_change = 0.0;
    let frames = (0..5).map(|i| {
        let mask = if i == 4 { half.clone() } else { frame(i) };
        Frame::new(i, i as f64 / 8.0, FramePayload::Mask(mask))
    });
    let (recs, _) = run(off, tempfile::tempdir().unwrap().path(), frames);
    assert_eq!(recs[4].status, Status::Ok, "{:?}", recs[4].error);
}

/// A frame 0 that solves its geodesic PDE but fails later (a 7 mm ball: too
/// small a surface for the 200-vertex quad mesh) must not fix the sequence's
/// R: frame 1 fixes it, and every later frame is ok (before, R = 0.8 x 14 mm
/// stayed, and every ellipsoid frame reached beyond the sphere).
#[test]
fn a_failed_frame_does_not_fix_the_radius() {
    let dir = tempfile::tempdir().unwrap();
    let rest = breathing_mask(0.0, 0.2, 2.0);
    let tiny = organflow::simulate::shapes::rasterize(&rest.grid, |p| p.norm() <= 7.0);
    let frames = (0..6).map(|i| {
        let mask = if i == 0 {
            tiny.clone()
        } else {
            breathing_mask(i as f64 / 16.0, 0.2, 2.0)
        };
        Frame::new(i, i as f64 / 8.0, FramePayload::Mask(mask))
    });
    let (recs, s) = run(config(8.0), dir.path(), frames);
    assert_eq!(recs[0].status, Status::Error);
    for r in &recs[1..] {
        assert_eq!(r.status, Status::Ok, "frame {}: {:?}", r.frame, r.error);
    }
    assert_eq!(s.reference_frame, Some(1));
}

#[test]
fn in_memory_masks_are_cleaned_like_files() {
    // A detached voxel (segmentation noise) in every frame: without the mask
    // cleanup the reference surface has 2 components and quad remeshing fails.
    let dir = tempfile::tempdir().unwrap();
    let frames = (0..3).map(|i| {
        let mut m = breathing_mask(i as f64 / 16.0, 0.2, 2.0);
        m.data[[1, 1, 1]] = 1;
        Frame::new(i, i as f64 / 8.0, FramePayload::Mask(m))
    });
    let (recs, s) = run(config(8.0), dir.path(), frames);
    assert_eq!(
        s.ok,
        3,
        "{:?}",
        recs.iter().map(|r| &r.error).collect::<Vec<_>>()
    );
    assert_eq!(s.reference_frame, Some(0));
}

/// Inverted frames (organ = 0, background = 1) are error records, not the
/// field of view tracked as an organ (16 of 16 ok at 415.6 mL before); the
/// good frames after them are ok, the first becoming the reference.
#[test]
fn inverted_masks_are_error_records() {
    let dir = tempfile::tempdir().unwrap();
    let frames = (0..4).map(|i| {
        let mut m = breathing_mask(i as f64 / 16.0, 0.2, 2.0);
        if i < 2 {
            m.data.mapv_inplace(|v| 1 - v);
        }
        Frame::new(i, i as f64 / 8.0, FramePayload::Mask(m))
    });
    let (recs, s) = run(config(8.0), dir.path(), frames);
    for r in &recs[..2] {
        assert_eq!(r.status, Status::Error);
        let e = r.error.as_deref().unwrap_or_default();
        assert!(
            e.contains("covers 100 % of the image border") && e.contains("looks inverted"),
            "{e}"
        );
    }
    assert_eq!((s.ok, s.reference_frame), (2, Some(2)));
}

#[test]
fn skip_policy_still_records_every_frame() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(8.0);
    cfg.runtime.policy = LivePolicy::Skip;
    cfg.runtime.queue = 64;
    let m = breathing_mask(0.0, 0.2, 2.0);
    // 30 frames at once: far faster than the pipeline, so most wait and are skipped.
    let frames: Vec<Frame> = (0..30)
        .map(|i| Frame::new(i, i as f64 / 8.0, FramePayload::Mask(m.clone())))
        .collect();
    let (recs, s) = run(cfg, dir.path(), frames);
    assert_eq!(
        recs.iter().map(|r| r.frame).collect::<Vec<_>>(),
        (0..30).collect::<Vec<_>>()
    );
    let skipped = recs.iter().filter(|r| r.status == Status::Skipped).count();
    assert!(skipped > 0, "nothing skipped");
    assert_eq!(s.skipped, skipped);
    assert_eq!(s.ok + s.skipped, 30);
    assert!(recs
        .iter()
        .filter(|r| r.status == Status::Skipped)
        .all(|r| r.error.as_deref().unwrap().starts_with("skipped")));
}

/// "t:c" of the geodesic c(t), for failure messages.
fn geodesic_series(recs: &[organflow::stream::FrameRecord]) -> String {
    recs.iter()
        .map(|r| match &r.error {
            Some(e) => format!("{:.2}:[{e}]", r.time_s),
            None => format!(
                "{:.2}:{:.4}{}",
                r.time_s,
                r.corr.geodesic.unwrap_or(f64::NAN),
                if r.reanchored { "(re-anchored)" } else { "" }
            ),
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// 4 fps, period 2 s (8 frames per cycle), `cycles` cycles, ends at rest.
fn periodic(cfg: PipelineConfig, cycles: usize) -> (Vec<organflow::stream::FrameRecord>, Summary) {
    let dir = tempfile::tempdir().unwrap();
    // One frame past the last rest: the error ratio needs c to turn down
    // after a maximum (the last frame of a rising c is not one).
    let n = cycles * 8 + 2;
    let frames = (0..n).map(|i| {
        let m = breathing_mask(i as f64 / 8.0, 0.2, 2.0);
        Frame::new(i, i as f64 / 4.0, FramePayload::Mask(m))
    });
    let (recs, s) = run(cfg, dir.path(), frames);
    assert_eq!(s.ok, n);
    (recs, s)
}

/// The same voxels stored in another order (i and j swapped, k flipped), as
/// another writer may store them: the same world, another grid.
fn restored(m: &Mask) -> Mask {
    m.restored([1, 0, 2], [false, false, true]).unwrap()
}

/// A grid change mid-sequence (frames 8 on stored in another voxel order)
/// keeps the loop closure: the rests after it are re-anchored (the reference
/// mask is resampled onto the new grid). Before, none was, and geodesic c at
/// the rests fell to 0.99 / 0.97.
#[test]
fn loop_closure_survives_a_grid_change() {
    let dir = tempfile::tempdir().unwrap();
    let frames = (0..17).map(|i| {
        let m = breathing_mask(i as f64 / 8.0, 0.2, 2.0);
        let m = if i >= 8 { restored(&m) } else { m };
        Frame::new(i, i as f64 / 4.0, FramePayload::Mask(m))
    });
    let (recs, s) = run(config(4.0), dir.path(), frames);
    assert_eq!(s.ok, 17);
    assert!(s.notes.iter().any(|n| n.contains("grid")), "{:?}", s.notes);
    for f in [8, 16] {
        assert!(recs[f].reanchored, "frame {f} not re-anchored");
        let c = recs[f].corr.geodesic.unwrap();
        assert!(c >= 0.999, "frame {f}: geodesic c = {c}");
    }
}

/// A rest frame cropped by the field of view (its grid ends 12 mm short of
/// the organ's tip, 22 % of it cut off: inside the volume check) is not a
/// revisit of the rest: it was re-anchored before, since the reference
/// resampled onto that grid was cut the same way, and the frames after it
/// were tracked from a mesh fitted to the cut. The next full rest is.
#[test]
fn a_rest_frame_cut_by_the_field_of_view_is_not_re_anchored() {
    let dir = tempfile::tempdir().unwrap();
    let frames = (0..17).map(|i| {
        let mut m = breathing_mask(i as f64 / 8.0, 0.2, 2.0);
        if i == 8 {
            // Keep the i-planes at x <= 12 mm (the organ reaches 30 mm).
            let keep = (0..m.grid.dims[0])
                .take_while(|&i| m.grid.to_world(Vec3::new(i as f64, 0.0, 0.0)).x <= 12.0)
                .count();
            assert!(
                keep < m.grid.dims[0]
                    && m.data
                        .slice(ndarray::s![keep.., .., ..])
                        .iter()
                        .any(|&v| v != 0)
            );
            m.data = m.data.slice(ndarray::s![..keep, .., ..]).to_owned();
            m.grid.dims[0] = keep;
        }
        Frame::new(i, i as f64 / 4.0, FramePayload::Mask(m))
    });
    let (recs, s) = run(config(4.0), dir.path(), frames);
    assert_eq!(s.ok, 17, "{:?}", s.notes);
    assert!(!recs[8].reanchored, "the cut rest frame was re-anchored");
    assert!(
        recs[16].reanchored,
        "the full rest frame was not re-anchored"
    );
    let c = recs[16].corr.geodesic.unwrap();
    assert!(c >= 0.999, "frame 16: geodesic c = {c}");
}

/// An organ drifting rigidly through a fixed field of view (a patient
/// shifting: 2 mm, one voxel, per breath) still closes the loop at its
/// rests: the rest mask and mesh are moved by the whole voxels of the drift
/// first. Before, the closure compared the masks in place and stopped at the
/// first rest (0 of 3 re-anchored), and c at the rests fell with the chain's
/// drift.
#[test]
fn a_drifting_organ_keeps_its_loop_closure() {
    let dir = tempfile::tempdir().unwrap();
    let shape = Shape::Ellipsoid {
        semi_axes: [30.0, 24.0, 20.0],
    };
    let grid = grid_around(&shape, Vec3::zeros(), [2.0; 3], 14.0);
    let frames = (0..26).map(|i| {
        let phase = i as f64 / 8.0;
        let (s, dx) = (
            1.0 + 0.2 * (std::f64::consts::PI * phase).sin().powi(2),
            2.0 * phase,
        );
        let q = 1.0 / s.sqrt();
        let m = rasterize(&grid, |p| {
            shape.contains(Vec3::new((p.x - dx) / s, p.y / q, p.z / q))
        });
        Frame::new(i, i as f64 / 4.0, FramePayload::Mask(m))
    });
    let (recs, s) = run(config(4.0), dir.path(), frames);
    assert_eq!(s.ok, 26);
    eprintln!("geodesic c(t): {}", geodesic_series(&recs));
    for f in [8, 16, 24] {
        assert!(recs[f].reanchored, "frame {f} not re-anchored");
        let c = recs[f].corr.geodesic.unwrap();
        assert!(c >= 0.999, "frame {f}: geodesic c = {c}");
    }
}

/// A frame whose organ reaches the image border (cut by the field of view,
/// but within the volume check) is processed and noted once.
#[test]
fn an_organ_touching_the_image_border_is_noted() {
    let dir = tempfile::tempdir().unwrap();
    let shape = Shape::Ellipsoid {
        semi_axes: [30.0, 24.0, 20.0],
    };
    // x from -27 mm: the tip (to -30 mm) is cut off, a few per cent of the volume.
    let cut_grid = organflow::volume::Grid::axis_aligned(
        [35, 30, 26],
        [2.0; 3],
        Vec3::new(-27.0, -29.0, -25.0),
    );
    let cut = rasterize(&cut_grid, |p| shape.contains(p));
    let frames = (0..4).map(|i| {
        let m = if i == 2 {
            cut.clone()
        } else {
            breathing_mask(0.0, 0.2, 2.0)
        };
        Frame::new(i, i as f64 / 8.0, FramePayload::Mask(m))
    });
    let (recs, s) = run(config(8.0), dir.path(), frames);
    assert!(recs.iter().all(|r| r.status == Status::Ok), "{recs:?}");
    let touching: Vec<&String> = s
        .notes
        .iter()
        .filter(|n| n.contains("image border"))
        .collect();
    assert_eq!(touching.len(), 1, "{:?}", s.notes);
    assert!(touching[0].starts_with("frame 2:"), "{touching:?}");
}

/// Frequency (within 2 %) and depth through the whole pipeline with a light
/// tracker, 4 exact cycles (~7 s on 2 cores).
#[test]
fn periodic_sequence_frequency_and_depth() {
    let (recs, s) = periodic(config(4.0), 4);
    let c = geodesic_series(&recs);
    // Exactly periodic at 0.5 Hz: within 2 % (the tolerance).
    let hz = s.resp_hz.unwrap_or(f64::NAN);
    assert!(
        (hz - 0.5).abs() / 0.5 < 0.02,
        "resp_hz {hz}; geodesic c(t) {c}"
    );
    assert!(s.cycles >= 2);
    for d in organflow::analysis::Descriptor::ALL {
        assert!(s.depth.get(d).unwrap() > 0.0, "{d:?}");
    }
}

/// A period under twice the peak detector's minimum spacing gets a note:
/// there, a breath twice as fast would have read as this one.
#[test]
fn a_period_near_the_minimum_peak_spacing_is_noted() {
    let note = "near or under twice analysis.peaks.min_spacing_s";
    let (_, s) = periodic(config(4.0), 3);
    assert!(!s.notes.iter().any(|n| n.contains(note)), "{:?}", s.notes);
    let mut cfg = config(4.0);
    cfg.analysis.peaks.min_spacing_s = 1.5;
    let (_, s) = periodic(cfg, 3);
    let hz = s.resp_hz.unwrap_or(f64::NAN);
    assert!((hz - 0.5).abs() < 0.01, "resp_hz {hz}");
    assert!(
        s.notes
            .iter()
            .any(|n| n.contains(note) && n.contains("0.67 Hz")),
        "{:?}",
        s.notes
    );
}

/// The criterion: geodesic c >= 0.99 at every revisited rest frame,
/// error ratio <= 0.01. Chaining alone drifts (with the paper's tracker, c at
/// the first revisited rest was 0.989, the vertices 1.2-2 mm from where they
/// started); the loop closure at revisited rest masks (`runtime.reanchor_mm`)
/// holds it. The light tracker keeps it fast; the closure does not depend on it.
#[test]
fn noise_free_periodic_sequence_revisits_rest() {
    let (recs, s) = periodic(config(4.0), 4);
    eprintln!("geodesic c(t): {}", geodesic_series(&recs));
    for r in recs.iter().filter(|r| r.frame % 8 == 0) {
        let c = r.corr.geodesic.unwrap();
        assert!(c >= 0.99, "frame {}: geodesic c = {c}", r.frame);
    }
    // M_0 is tracked onto its own frame (until a pass settles) as every M_t
    // is, so at the rests (re-anchored onto identical masks) every
    // descriptor's c is near 1 (0.999: a rest tracked from M_0 moves its
    // vertices by about 0.01 mm). Against the
    // smoothed remesh, on a 2 mm sequence, curvature's c was 0.93 and
    // distortion's 0.85 at every rest; 0.97 here.
    for r in recs.iter().filter(|r| r.frame % 8 == 0 && r.frame > 0) {
        for d in organflow::analysis::Descriptor::ALL {
            let c = r.corr.get(d).unwrap();
            assert!(c >= 0.999, "frame {}: {d:?} c = {c}", r.frame);
        }
    }
    // The rests (identical masks) closed the loop; the breaths were chained.
    assert!(recs
        .iter()
        .filter(|r| r.frame % 8 == 0 && r.frame > 0)
        .all(|r| r.reanchored));
    assert!(recs
        .iter()
        .filter(|r| r.frame % 8 == 4)
        .all(|r| !r.reanchored));
    assert_eq!(s.reanchored, recs.iter().filter(|r| r.reanchored).count());
    // The switches into and out of re-anchored tracking start from states
    // fixed once taken, so every breath after the second revisited rest is
    // tracked from the same state: cycles 3 and 4 repeat exactly (their warm
    // starts once carried history: drift grew by cycle).
    for j in 0..8 {
        let (a, b) = (&recs[16 + j].corr, &recs[24 + j].corr);
        for d in organflow::analysis::Descriptor::ALL {
            let (x, y) = (a.get(d).unwrap(), b.get(d).unwrap());
            assert!((x - y).abs() <= 1e-9, "phase {j}, {d:?}: {x} vs {y}");
        }
    }
    // reanchor_mm = 0 disables the closure, also for identical masks.
    let mut off = config(4.0);
    off.runtime.reanchor_mm = 0.0;
    let (recs, s) = periodic(off, 1);
    assert!(recs.iter().all(|r| !r.reanchored) && s.reanchored == 0);
    let er = s.error_ratio.geodesic.unwrap();
    assert!(er <= 0.01, "error ratio {er}");
    assert!(s.depth.geodesic.unwrap() > 0.0);
}

/// The frequency criterion on the simulator: 5 % period/depth jitter
/// and boundary noise, 4 cycles -> within 2 % of the simulated truth.
/// Faster breathing than the paper's (0.5 Hz at 8 fps, 16 frames per cycle)
/// keeps it to 64 frames; passes (12:13 UTC, with the in-memory mask cleanup
/// and the flank-centred peaks) but takes ~45 s on 2 shared cores, hence ignored
/// (`cargo test --release --test stream_pipeline -- --ignored`).
#[test]
#[ignore]
fn simulated_frequency_with_jitter_and_noise_within_two_percent() {
    use organflow::simulate::{SimConfig, Simulator};
    let sim = Simulator::new(SimConfig {
        shape: "bladder".into(),
        cycles: 4,
        fps: 8.0,
        breath_hz: 0.5,
        jitter: 0.05,
        noise: 0.05,
        spacing: [2.0; 3],
        seed: 11,
        ..SimConfig::default()
    })
    .unwrap();
    let truth = sim.truth().true_hz;
    let cfg = config(8.0);
    let dir = tempfile::tempdir().unwrap();
    let frames = (0..sim.n_frames())
        .map(|i| Frame::new(i, i as f64 / 8.0, FramePayload::Mask(sim.frame(i).unwrap())));
    let (recs, s) = run(cfg, dir.path(), frames);
    let hz = s.resp_hz.unwrap_or(f64::NAN);
    assert!(
        (hz - truth).abs() / truth < 0.02,
        "resp_hz {hz} truth {truth}; geodesic c(t) {}",
        geodesic_series(&recs)
    );
    assert!(s.depth.geodesic.unwrap() > 0.0);
}

#[test]
fn faces_the_tracking_turns_over_are_counted() {
    // A ball, then the ball with a deep narrow dent (a failed segmentation
    // between two frames): the paper's smooth deformation cannot follow the
    // dent's walls and folds the mesh there (the `track` command measured
    // 129 faces turned over at 1,400 vertices). The record says how many,
    // also when the frame then fails (here at the feature sampling: folded
    // vertices end up inside S_e); the frames either side have none.
    let dir = tempfile::tempdir().unwrap();
    let ball = Shape::Ellipsoid {
        semi_axes: [20.0; 3],
    };
    let grid = grid_around(&ball, Vec3::zeros(), [1.0; 3], 6.0);
    let round = rasterize(&grid, |p| ball.contains(p));
    let dented = rasterize(&grid, |p| {
        ball.contains(p) && !(p.x.hypot(p.y) < 5.0 && p.z > 4.0)
    });
    let frames = (0..4).map(|i| {
        let m = if i == 2 {
            dented.clone()
        } else {
            round.clone()
        };
        Frame::new(i, i as f64 / 8.0, FramePayload::Mask(m))
    });
    // The paper's tracker (the light test one folds only a face or two).
    let mut cfg = config(8.0);
    cfg.track = Default::default();
    cfg.runtime.max_volume_change = 0.0;
    let (recs, s) = run(cfg, dir.path(), frames);
    assert!(recs[2].flipped_faces > 10, "{:?}", recs[2]);
    if let Some(e) = &recs[2].error {
        let n = recs[2].flipped_faces;
        assert!(
            e.ends_with(&format!(
                "({n} faces of the tracked mesh turned over against the reference mesh: a fold)"
            )),
            "{e}"
        );
    }
    for i in [0, 1, 3] {
        assert_eq!(
            (recs[i].status, recs[i].flipped_faces),
            (Status::Ok, 0),
            "frame {i}"
        );
    }
    let json = serde_json::to_string(&recs[1]).unwrap();
    assert!(
        !json.contains("flipped_faces"),
        "written only when not 0: {json}"
    );
    let json = serde_json::to_string(&recs[2]).unwrap();
    assert!(json.contains(&format!("\"flipped_faces\":{}", recs[2].flipped_faces)));
    assert_eq!(s.flipped_frames, usize::from(recs[2].status == Status::Ok));
}
