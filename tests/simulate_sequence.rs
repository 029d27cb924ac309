//! Simulated breathing sequences against independent truth (issue #7).

use organflow::simulate::polyaffine::RegionKind;
use organflow::simulate::shapes::{rasterize, Shape};
use organflow::simulate::{Pathology, RegionSpec, SimConfig, SimError, Simulator};
use organflow::volume::nifti_io::encode_volume;
use organflow::volume::Mask;
use organflow::Vec3;

fn cfg(shape: &str, spacing: f64) -> SimConfig {
    SimConfig {
        shape: shape.into(),
        spacing: [spacing; 3],
        ..SimConfig::default()
    }
}

fn n_diff(a: &Mask, b: &Mask) -> usize {
    a.data
        .iter()
        .zip(b.data.iter())
        .filter(|(x, y)| x != y)
        .count()
}

/// Closed-form bladder volume 2/3 pi a b c_top + 4/5 pi a b c_floor.
fn bladder_ml() -> f64 {
    let [a, b, top, floor] = organflow::simulate::shapes::BLADDER_AXES;
    (2.0 / 3.0 * top + 0.8 * floor) * std::f64::consts::PI * a * b / 1000.0
}

#[test]
fn volume_is_preserved_within_two_percent_across_frames() {
    // The spec's bound, against the closed-form rest volume (not frame 0):
    // at 2 mm spacing the voxel count itself errs by ~0.5 % on this shape.
    for pathology in [None, Some(Pathology::Sag)] {
        let sim = Simulator::new(SimConfig {
            pathology,
            cycles: 1,
            depth: 1.3, // beyond the default depth, with jitter on top
            ..cfg("bladder", 2.0)
        })
        .unwrap();
        let n = sim.truth().cycles[0].frames;
        for f in [0, n / 4, n / 2, 3 * n / 4, n - 1, n] {
            let ml = sim.frame(f).unwrap().volume_ml();
            let rel = ml / bladder_ml() - 1.0;
            assert!(
                rel.abs() < 0.02,
                "{pathology:?} frame {f}: {ml:.2} mL vs {:.2} ({:+.2} %)",
                bladder_ml(),
                100.0 * rel
            );
        }
    }
}

#[test]
fn single_region_at_phase_one_is_the_affine_applied_to_the_shape() {
    // One region: its normalised weight is 1 everywhere, so T(., 1) = A. The
    // reference is the analytically scaled ellipsoid rasterised directly.
    let s = [0.8, 1.25, 1.0];
    let sim = Simulator::new(SimConfig {
        regions: Some(vec![RegionSpec {
            region: RegionKind::Whole,
            scaling: s,
        }]),
        jitter: 0.0,
        cycles: 1,
        ..cfg("ellipsoid", 1.0)
    })
    .unwrap();
    let t = sim.truth();
    let peak = t.peak_frames[0];
    assert_eq!(t.phase[peak], 1.0);
    // Constant weights: divergence-free, so no volume correction at all.
    assert!((t.volume_scale[peak] - 1.0).abs() < 1e-9);
    let c = Vec3::from(t.regions[0].centre_mm);
    assert!(c.norm() < 1e-9, "symmetric shape, centroid {c}");
    let got = sim.frame(peak).unwrap();
    let reference = Shape::Ellipsoid {
        semi_axes: [34.0 * s[0], 24.0 * s[1], 17.0 * s[2]],
    };
    let want = rasterize(sim.grid(), |p| reference.contains(p));
    // Within one voxel: every differing voxel touches (6-neighbourhood) a
    // reference voxel of the other value, i.e. lies on the reference boundary.
    let [ni, nj, nk] = sim.grid().dims;
    let mut n = 0;
    for ((i, j, k), &v) in got.data.indexed_iter() {
        let w = want.data[[i, j, k]];
        if v == w {
            continue;
        }
        n += 1;
        let nb = [
            (i.wrapping_sub(1), j, k),
            (i + 1, j, k),
            (i, j.wrapping_sub(1), k),
            (i, j + 1, k),
            (i, j, k.wrapping_sub(1)),
            (i, j, k + 1),
        ];
        let on_boundary = nb
            .iter()
            .any(|&(a, b, c)| a < ni && b < nj && c < nk && want.data[[a, b, c]] != w);
        assert!(
            on_boundary,
            "voxel ({i},{j},{k}) is off by more than a voxel"
        );
    }
    // Sub-voxel interpolation error (< 0.1 mm) only flips near-tie voxels.
    assert!(
        n * 200 < want.count(),
        "{n} of {} voxels differ",
        want.count()
    );
}

#[test]
fn cycles_return_to_rest_and_peak_differs() {
    // 16 frames per cycle, no jitter: the last frame of each cycle has phase
    // (1 - cos(2 pi / 16)) / 2 = 0.038 and must match frame 0 within 0.5 % of
    // voxels; the closing rest frames are exactly the rest shape.
    let sim = Simulator::new(SimConfig {
        breath_hz: 0.5,
        jitter: 0.0,
        cycles: 2,
        ..cfg("bladder", 2.0)
    })
    .unwrap();
    let t = sim.truth();
    assert_eq!(t.rest_frames, vec![0, 16, 32]);
    assert_eq!(t.peak_frames, vec![8, 24]);
    let rest = sim.frame(0).unwrap();
    let count = rest.count() as f64;
    for last in [15, 31] {
        let d = n_diff(&sim.frame(last).unwrap(), &rest) as f64 / count;
        assert!(
            d < 0.005,
            "frame {last} differs from rest by {:.3} %",
            100.0 * d
        );
    }
    for r in [16, 32] {
        assert_eq!(n_diff(&sim.frame(r).unwrap(), &rest), 0);
    }
    for p in [8, 24] {
        let d = n_diff(&sim.frame(p).unwrap(), &rest) as f64 / count;
        assert!(d > 0.05, "peak {p} differs by only {:.2} %", 100.0 * d);
    }
}

#[test]
fn true_frequency_matches_frames_per_cycle() {
    let mk = |hz: f64, jitter: f64, cycles: usize| {
        Simulator::new(SimConfig {
            breath_hz: hz,
            jitter,
            cycles,
            seed: 11,
            ..cfg("ball", 4.0)
        })
        .unwrap()
    };
    // fps / breath_hz = 32 frames: exact.
    let t = mk(0.25, 0.0, 3).truth().clone();
    assert_eq!(t.true_hz, 0.25);
    assert_eq!(t.frames_per_cycle, 32.0);
    assert_eq!(t.n_frames, 97, "3 cycles + the closing rest frame");
    // 8 / 0.3 = 26.7 frames: quantised to 27, so true_hz = 8 / 27.
    let t = mk(0.3, 0.0, 2).truth().clone();
    assert!((t.true_hz - 8.0 / 27.0).abs() < 1e-12);
    // With jitter: the frequency implied by the rest frames (independent
    // of the cycle list) equals true_hz.
    let t = mk(0.25, 0.2, 5).truth().clone();
    let lens: Vec<usize> = t.rest_frames.windows(2).map(|w| w[1] - w[0]).collect();
    assert_eq!(lens.len(), 5);
    assert!(
        lens.iter().any(|&l| l != 32),
        "jitter changed no period: {lens:?}"
    );
    let hz = 8.0 * lens.len() as f64 / lens.iter().sum::<usize>() as f64;
    assert!((t.true_hz - hz).abs() < 1e-12, "{} vs {hz}", t.true_hz);
    // Phase peaks at 1 only at mid-cycle of each (even-length) cycle.
    for (c, &p) in t.cycles.iter().zip(&t.peak_frames) {
        assert_eq!(p, c.start_frame + c.frames / 2);
    }
}

#[test]
fn same_seed_gives_byte_identical_frames_in_any_order() {
    let c = SimConfig {
        frames: Some(6),
        noise: 0.1,
        jitter: 0.1,
        seed: 7,
        ..cfg("bladder", 3.0)
    };
    let a = Simulator::new(c.clone()).unwrap();
    let b = Simulator::new(c.clone()).unwrap();
    let fwd: Vec<Vec<u8>> = (0..6)
        .map(|i| encode_volume(&a.frame(i).unwrap()))
        .collect();
    for i in (0..6).rev() {
        assert!(fwd[i] == encode_volume(&b.frame(i).unwrap()), "frame {i}");
    }
    let other = Simulator::new(SimConfig { seed: 8, ..c }).unwrap();
    assert!(
        fwd[0] != encode_volume(&other.frame(0).unwrap()),
        "seed ignored"
    );
}

#[test]
fn noise_flips_boundary_voxels_at_the_requested_rate() {
    let p = 0.2;
    let clean = Simulator::new(SimConfig {
        frames: Some(2),
        ..cfg("ball", 2.0)
    })
    .unwrap();
    let noisy = Simulator::new(SimConfig {
        frames: Some(2),
        noise: p,
        ..cfg("ball", 2.0)
    })
    .unwrap();
    let (c, n) = (clean.frame(1).unwrap(), noisy.frame(1).unwrap());
    let [ni, nj, nk] = c.grid.dims;
    let (mut boundary, mut flipped) = (0usize, 0usize);
    for ((i, j, k), &v) in c.data.indexed_iter() {
        let on = [(1, 0, 0), (0, 1, 0), (0, 0, 1)].iter().any(|&(a, b, d)| {
            (i + a < ni && j + b < nj && k + d < nk && c.data[[i + a, j + b, k + d]] != v)
                || (i >= a && j >= b && k >= d && c.data[[i - a, j - b, k - d]] != v)
        });
        let f = n.data[[i, j, k]] != v;
        assert!(on || !f, "interior voxel ({i},{j},{k}) flipped");
        boundary += on as usize;
        flipped += f as usize;
    }
    // Binomial: rate p +- 4 sigma, sigma = sqrt(p (1 - p) / boundary).
    let rate = flipped as f64 / boundary as f64;
    let sigma = (p * (1.0 - p) / boundary as f64).sqrt();
    assert!(
        (rate - p).abs() < 4.0 * sigma,
        "rate {rate} over {boundary}"
    );
}

#[test]
fn sagging_floor_descends_at_peak() {
    // The pathology stretches the bottom region down: the lowest voxel of the
    // peak frame is several mm below the healthy one.
    let extent = |pathology| {
        let sim = Simulator::new(SimConfig {
            pathology,
            jitter: 0.0,
            cycles: 1,
            ..cfg("bladder", 1.0)
        })
        .unwrap();
        let m = sim.frame(sim.truth().peak_frames[0]).unwrap();
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for ((i, j, k), &v) in m.data.indexed_iter() {
            if v != 0 {
                let z = m.grid.to_world(Vec3::new(i as f64, j as f64, k as f64)).z;
                lo = lo.min(z);
                hi = hi.max(z);
            }
        }
        (lo, hi)
    };
    let (lo_h, hi_h) = extent(None);
    let (lo_s, hi_s) = extent(Some(Pathology::Sag));
    // Floor ~7 mm lower; the top rises ~3 mm (the wide sigmoid weights leak
    // some of the floor's vertical stretch upwards, plus the volume restoring
    // scale), so the organ grows mainly downwards.
    let (drop, rise) = (lo_h - lo_s, hi_s - hi_h);
    assert!(drop > 5.0, "floor {lo_h} vs sag {lo_s}");
    assert!(drop > 2.0 * rise, "floor drop {drop} vs top rise {rise}");
}

#[test]
fn impossible_parameters_are_clear_errors() {
    let err = |c: SimConfig| match Simulator::new(c) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("accepted an impossible configuration"),
    };
    let d = SimConfig::default;
    let cases: Vec<(SimConfig, &str)> =
        vec![
        (
            SimConfig {
                breath_hz: -0.25,
                ..d()
            },
            "breath_hz = -0.25: must be a finite number >= 0.01 (Hz; a breath of at most 100 s)",
        ),
        (
            SimConfig {
                breath_hz: 0.0,
                ..d()
            },
            "breath_hz = 0:",
        ),
        (
            SimConfig { fps: 0.0, ..d() },
            "fps = 0: must be in (0, 1000] (frames/s)",
        ),
        (
            SimConfig {
                fps: f64::NAN,
                ..d()
            },
            "fps = NaN:",
        ),
        (
            SimConfig {
                breath_hz: 3.0,
                ..d()
            },
            "3 Hz is above fps/4 = 2 Hz",
        ),
        // A tiny rate in exponent form (it printed 300 digits).
        (
            SimConfig { fps: 1e-300, ..d() },
            "frame rate 1e-300 frames/s: breath_hz 0.25 Hz is above fps/4 = 2.5e-301 Hz",
        ),
        (
            SimConfig {
                spacing: [1.0, 0.0, 1.0],
                ..d()
            },
            "spacing = [1, 0, 1]: must be three finite voxel sizes > 0 (mm)",
        ),
        (
            SimConfig {
                spacing: [1.0, 1.0, -2.0],
                ..d()
            },
            "spacing = [1, 1, -2]:",
        ),
        (
            SimConfig {
                spacing: [0.01; 3],
                ..d()
            },
            "spacing too fine",
        ),
        (
            SimConfig {
                frames: Some(0),
                ..d()
            },
            "frames = 0: must be in 1..=100000 (frames of the sequence)",
        ),
        (
            SimConfig { cycles: 0, ..d() },
            "cycles = 0: must be in 1..=2941 (breathing cycles of up to 34 frames",
        ),
        (
            SimConfig {
                shape: "cube".into(),
                ..d()
            },
            "unknown shape 'cube'",
        ),
        (SimConfig { depth: -1.0, ..d() }, "depth = -1: must be in [0, 4]"),
        (SimConfig { jitter: 0.9, ..d() }, "jitter = 0.9: must be in [0, 0.5]"),
        (
            SimConfig { noise: 1.5, ..d() },
            "noise = 1.5: must be in [0, 1] (probability",
        ),
        (
            SimConfig {
                regions: Some(vec![RegionSpec {
                    region: RegionKind::Top,
                    scaling: [1.2, 1.0, 1.0],
                }]),
                ..d()
            },
            "top: scaling [1.2, 1, 1] has determinant 1.2, not 1",
        ),
        (
            SimConfig {
                pathology: Some(Pathology::Sag),
                regions: Some(vec![RegionSpec {
                    region: RegionKind::Top,
                    scaling: [1.0; 3],
                }]),
                ..d()
            },
            "sag needs a bottom region",
        ),
    ];
    for (c, want) in cases {
        let got = err(c);
        assert!(got.contains(want), "message {got:?} lacks {want:?}");
    }
    // A valid simulator refuses frames past the end, and keeps working.
    let sim = Simulator::new(SimConfig {
        frames: Some(2),
        ..cfg("ball", 4.0)
    })
    .unwrap();
    let e = sim.frame(2).unwrap_err();
    assert!(matches!(
        e,
        SimError::FrameOutOfRange {
            index: 2,
            n_frames: 2
        }
    ));
    assert!(e.to_string().contains("the sequence has 2 frames"));
    assert!(sim.frame(1).is_ok());
}

#[test]
fn truth_round_trips_through_json() {
    let sim = Simulator::new(SimConfig {
        frames: Some(5),
        ..cfg("torus", 4.0)
    })
    .unwrap();
    let json = serde_json::to_string(sim.truth()).unwrap();
    let back: organflow::simulate::Truth = serde_json::from_str(&json).unwrap();
    // serde_json's default float parsing may differ in the last bit.
    let t = sim.truth();
    assert_eq!(back.rest_frames, t.rest_frames);
    assert_eq!(back.grid_dims, t.grid_dims);
    assert_eq!(back.phase.len(), 5);
    for (a, b) in back.phase.iter().zip(&t.phase) {
        assert!((a - b).abs() < 1e-12);
    }
    assert_eq!(back.regions.len(), 4);
    assert!((back.true_hz - t.true_hz).abs() < 1e-12);
}
