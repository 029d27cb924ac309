//! Whole-configuration validation at load time: every class of bad value in
//! every section is refused with the file, `section.key = value` and the
//! accepted range; the erosion stops on an empty mask; `serve` and `replay`
//! refuse a bad configuration or flag before doing anything. No pipeline runs.

use organflow::mesh::{quad_remesh, RemeshConfig};
use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::stream::PipelineConfig;
use organflow::volume::{erode, Mask};
use organflow::Vec3;
use std::process::Command;

/// Loads `text` as a config file `c.toml`; the error message, or None if accepted.
fn load(dir: &std::path::Path, text: &str) -> Option<String> {
    let p = dir.join("c.toml");
    std::fs::write(&p, text).unwrap();
    PipelineConfig::from_toml_file(&p)
        .err()
        .map(|e| e.to_string())
}

/// One row per class of bad value and section: the message must name the
/// file, the key with its section and the value as a reader writes it,
/// followed by the colon (`= 0:` for `0.0`, `= 1e15:`: `{:?}` printed
/// 16 digits; the tester's reports could not tell which key of which file
/// was meant).
#[test]
fn every_class_of_bad_value_is_refused_naming_file_key_and_value() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&str, &str)] = &[
        // Counts that exhausted memory or time (OOM abort, endless loops).
        ("[runtime]\nqueue = 100000000", "runtime.queue = 100000000:"),
        (
            "[analysis]\npeak_history = 1000000000000000",
            "analysis.peak_history = 1000000000000000:",
        ),
        (
            "[track]\ntimepoints = 1000000000",
            "track.timepoints = 1000000000:",
        ),
        ("[track]\nmax_iter = 100000", "track.max_iter = 100000:"),
        (
            "[geodesic]\nerosion_steps = 1000000000",
            "geodesic.erosion_steps = 1000000000:",
        ),
        (
            "[geodesic]\nmax_cycles = 1000000",
            "geodesic.max_cycles = 1000000:",
        ),
        (
            "[geodesic]\nmargin_voxels = 1000000",
            "geodesic.margin_voxels = 1000000:",
        ),
        (
            "[mesh]\nparam_vertices = 1000000000",
            "mesh.param_vertices = 1000000000:",
        ),
        ("[mesh]\nflow_steps = 100000", "mesh.flow_steps = 100000:"),
        (
            "[mesh]\nrelax_iterations = 100000",
            "mesh.relax_iterations = 100000:",
        ),
        (
            "[mesh]\nsmooth_iterations = 100000",
            "mesh.smooth_iterations = 100000:",
        ),
        ("[mesh]\nvertices = 200001", "mesh.vertices = 200001:"),
        // Counts of zero that made every frame fail or meant nothing.
        ("[geodesic]\nmax_cycles = 0", "geodesic.max_cycles = 0:"),
        (
            "[geodesic]\nerosion_steps = 0",
            "geodesic.erosion_steps = 0:",
        ),
        ("[mesh]\nflow_steps = 0", "mesh.flow_steps = 0:"),
        ("[mesh]\nparam_vertices = 10", "mesh.param_vertices = 10:"),
        ("[analysis]\nmin_cycles = 0", "analysis.min_cycles = 0:"),
        ("[track]\ntimepoints = 1", "track.timepoints = 1:"),
        ("[track]\nmax_iter = 0", "track.max_iter = 0:"),
        ("[runtime]\nqueue = 0", "runtime.queue = 0:"),
        // A relation between two keys: K peak times give K - 1 intervals.
        (
            "[analysis]\nmin_cycles = 4\npeak_history = 4",
            "analysis.peak_history = 4: must be in 5..=1000",
        ),
        (
            "[track]\nattachment_width = 4.0\nfield_spacing = 3.0",
            "track.field_spacing = 3: must be in (0, 2]",
        ),
        // Non-finite floats, including in optional values and arrays.
        (
            "[runtime]\nmax_track_dist_mm = inf",
            "runtime.max_track_dist_mm = inf:",
        ),
        ("[geodesic]\nradius_mm = nan", "geodesic.radius_mm = NaN:"),
        ("[geodesic]\nradius_mm = inf", "geodesic.radius_mm = inf:"),
        (
            "[geodesic]\ncentre_mm = [nan, 0.0, 0.0]",
            "geodesic.centre_mm = [NaN, 0, 0]",
        ),
        (
            "[geodesic]\ncentre_mm = [inf, 0.0, 0.0]",
            "geodesic.centre_mm = [inf",
        ),
        ("[mesh]\nflow_step = inf", "mesh.flow_step = inf:"),
        ("[mesh]\nflow_step = 1e15", "mesh.flow_step = 1e15:"),
        (
            "[describe]\ndegenerate_tolerance = nan",
            "describe.degenerate_tolerance = NaN:",
        ),
        ("[track]\nkernel_width = inf", "track.kernel_width = inf:"),
        ("[track]\nfield_spacing = nan", "track.field_spacing = NaN:"),
        (
            "[analysis.peaks]\nmin_spacing_s = inf",
            "analysis.peaks.min_spacing_s = inf:",
        ),
        ("[runtime]\nreanchor_mm = inf", "runtime.reanchor_mm = inf:"),
        // Zero or negative where only positive values mean something.
        ("[geodesic]\nradius_mm = 0.0", "geodesic.radius_mm = 0:"),
        (
            "[geodesic]\nradius_factor = 0.5",
            "geodesic.radius_factor = 0.5:",
        ),
        ("[mesh]\nflow_step = 0.0", "mesh.flow_step = 0:"),
        ("[track]\nkernel_width = 0.0", "track.kernel_width = 0:"),
        ("[track]\nprune_factor = -1.0", "track.prune_factor = -1:"),
        (
            "[track]\ncontrol_spacing = 0.0",
            "track.control_spacing = 0:",
        ),
        ("[track]\nnoise_std = -0.5", "track.noise_std = -0.5:"),
        ("[runtime]\nfps = 0.0", "runtime.fps = 0:"),
        (
            "[analysis.peaks]\nrange_window_s = 0.0",
            "analysis.peaks.range_window_s = 0:",
        ),
        // Negative where 0 is the floor.
        (
            "[describe]\ndegenerate_tolerance = -1.0",
            "describe.degenerate_tolerance = -1:",
        ),
        (
            "[geodesic]\nwarm_start_max_shift_mm = -5.0",
            "geodesic.warm_start_max_shift_mm = -5:",
        ),
        (
            "[track]\ncontrol_margin = -1.0",
            "track.control_margin = -1:",
        ),
        (
            "[track]\nstep_tolerance_mm = -0.02",
            "track.step_tolerance_mm = -0.02:",
        ),
        (
            "[runtime]\nmax_volume_change = -0.1",
            "runtime.max_volume_change = -0.1:",
        ),
        (
            "[analysis.peaks]\nmin_prominence = -0.1",
            "analysis.peaks.min_prominence = -0.1:",
        ),
        // Above a ceiling set by the value's meaning.
        ("[geodesic]\ntolerance = 1.0", "geodesic.tolerance = 1:"),
        (
            "[geodesic]\nradius_factor = 50.0",
            "geodesic.radius_factor = 50:",
        ),
        ("[track]\ntolerance = 1.0", "track.tolerance = 1:"),
        (
            "[analysis.peaks]\nprominence = 2.0",
            "analysis.peaks.prominence = 2:",
        ),
        (
            "[analysis.peaks]\nmin_prominence = 2.0",
            "analysis.peaks.min_prominence = 2:",
        ),
        ("[runtime]\nfps = 1e300", "runtime.fps = 1e300:"),
        // Kernel widths in [0.1, 1000] mm (1e-300 was reported as
        // 18446744073709551615 control points, 1e308 with 309 digits); a
        // control margin of at most 5 kernel widths (1e12 was blamed on the
        // kernel width); a prune radius that keeps a control point near every
        // vertex (1e-300 kept none and left the mesh unmoved, frames "ok").
        (
            "[track]\nkernel_width = 1e-300",
            "track.kernel_width = 1e-300: must be in [0.1, 1000]",
        ),
        (
            "[track]\nattachment_width = 1e308",
            "track.attachment_width = 1e308: must be in [0.1, 1000]",
        ),
        (
            "[track]\ncontrol_margin = 1e12",
            "track.control_margin = 1e12: must be in [0, 40] (mm, at most 5 kernel widths)",
        ),
        (
            "[track]\nprune_factor = 1e-300",
            "track.prune_factor = 1e-300: must be a finite number >= 0.8660254037844386",
        ),
        // Labels are positive (0 is the background of a label image).
        ("[mask]\nlabel = 0", "mask.label = 0:"),
        ("[mask]\nlabel = -1", "mask.label = -1:"),
        // 0 would refuse any organ touching the border; above 1 means nothing.
        (
            "[mask]\nmax_border_fraction = 0.0",
            "mask.max_border_fraction = 0:",
        ),
        (
            "[mask]\nmax_border_fraction = 1.5",
            "mask.max_border_fraction = 1.5:",
        ),
    ];
    for (text, want) in cases {
        let e = load(dir.path(), text).unwrap_or_else(|| panic!("{text:?} was accepted"));
        assert!(
            e.contains("c.toml") && e.contains(want) && e.contains("must be"),
            "{text:?}: {e}"
        );
    }
}

/// The paper's defaults and the ends of each range are accepted (a bound
/// off by one would refuse documented values).
#[test]
fn defaults_and_range_ends_are_accepted() {
    assert_eq!(PipelineConfig::default().validate(), Ok(()));
    let dir = tempfile::tempdir().unwrap();
    let text = "[mask]\nlabel = 1\nmax_border_fraction = 1.0\n\
        [geodesic]\nerosion_steps = 50\nmax_cycles = 1000\nmargin_voxels = 0\n\
        radius_factor = 2.0\nradius_mm = 40.0\ncentre_mm = [1.0, -2.0, 3.0]\n\
        warm_start_max_shift_mm = 0.0\ntolerance = 1e-14\n\
        [mesh]\nvertices = 24\nflow_steps = 1\nparam_vertices = 100\n\
        relax_iterations = 0\nsmooth_iterations = 0\nflow_step = 1000.0\n\
        [track]\ntimepoints = 100\nmax_iter = 1\ntolerance = 0.0\n\
        step_tolerance_mm = 0.0\nfield_spacing = 4.0\n\
        [describe]\ndegenerate_tolerance = 0.0\n\
        [analysis]\nmin_cycles = 1\npeak_history = 2\n\
        [analysis.peaks]\nprominence = 1.0\nmin_prominence = 0.0\nmin_spacing_s = 0.0\n\
        [runtime]\nqueue = 1024\nfps = 1000.0\nreanchor_mm = 0.0\nmax_volume_change = 0.0\n";
    assert_eq!(load(dir.path(), text), None);
}

/// `[[runtime]]` (an array of tables) is explained instead of serde's
/// "invalid type: map, expected f64".
#[test]
fn arrays_of_tables_are_explained() {
    let dir = tempfile::tempdir().unwrap();
    let e = load(dir.path(), "[[runtime]]\nfps = 8.0\n").unwrap();
    assert!(
        e.contains("c.toml") && e.contains("[[runtime]]") && e.contains("[runtime]"),
        "{e}"
    );
    let e = load(dir.path(), "[[analysis.peaks]]\nprominence = 0.3\n").unwrap();
    assert!(e.contains("[[analysis.peaks]]"), "{e}");
}

/// An erosion asked for more steps than the mask survives stops once the
/// mask is empty: with usize::MAX steps the old loop never returned (the
/// tester's 10^9 ran on after SIGTERM), so this test can only fail by hanging.
#[test]
fn erosion_stops_on_an_empty_mask() {
    let ball = shape_mask(&Shape::Ball { radius: 6.0 }, Vec3::zeros(), [1.0; 3]);
    assert!(ball.count() > 0);
    assert_eq!(erode(&ball, usize::MAX).count(), 0);
    // The early exit must not change a count the mask survives: one step
    // keeps the voxels whose 6 neighbours are all set (a ball of radius 6
    // keeps its radius-5 core, never none).
    assert!(erode(&ball, 1).count() > 0);
}

/// Voxel-centre world positions of a mask, to carve test shapes.
fn carve(mask: &mut Mask, off: impl Fn(Vec3) -> bool) {
    let grid = mask.grid.clone();
    for ((i, j, k), v) in mask.data.indexed_iter_mut() {
        if off(grid.to_world(Vec3::new(i as f64, j as f64, k as f64))) {
            *v = 0;
        }
    }
}

/// A cavity inside the organ (mask.fill_holes = false) and an organ in two
/// pieces (mask.keep_largest = false) each get the advice that fixes them:
/// the remesher used to advise "keep the largest component" for a cavity.
#[test]
fn separate_surfaces_are_told_apart_cavity_or_piece() {
    let ball = shape_mask(&Shape::Ball { radius: 10.0 }, Vec3::zeros(), [1.0; 3]);
    let cfg = RemeshConfig::default();
    let mut hollow = ball.clone();
    carve(&mut hollow, |p| p.norm() < 4.0);
    let e = quad_remesh(&hollow, &cfg).unwrap_err().to_string();
    assert!(
        e.contains("1 cavity") && e.contains("mask.fill_holes") && !e.contains("keep_largest"),
        "{e}"
    );
    let mut split = ball;
    carve(&mut split, |p| p.x.abs() < 1.5);
    let e = quad_remesh(&split, &cfg).unwrap_err().to_string();
    assert!(
        e.contains("(2 pieces)") && e.contains("mask.keep_largest"),
        "{e}"
    );
}

fn organflow(args: &[&str]) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_organflow"))
        .args(args)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    (o.status.success(), text)
}

/// `serve` validates the whole configuration before listening (it used to
/// listen and then refuse every connection on a bad [track] section), and
/// the replay flags share their key's range and message style.
#[test]
fn serve_and_replay_refuse_bad_settings_at_startup() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("kw0.toml");
    std::fs::write(&cfg, "[track]\nkernel_width = 0\n").unwrap();
    let out = dir.path().join("out");
    let (o, cfg_s) = (out.to_str().unwrap(), cfg.to_str().unwrap());
    let (ok, text) = organflow(&[
        "serve",
        "--listen",
        "127.0.0.1:0",
        "--out",
        o,
        "--config",
        cfg_s,
    ]);
    assert!(!ok && !text.contains("listening"), "{text}");
    assert!(
        text.contains("kw0.toml") && text.contains("track.kernel_width = 0:"),
        "{text}"
    );
    let input = dir.path().to_str().unwrap();
    for (v, want) in [
        ("23", "--vertices 23: must be in 24..=200000"),
        ("200001", "--vertices 200001: must be in 24..=200000"),
    ] {
        let (ok, text) = organflow(&["replay", input, "--out", o, "--vertices", v]);
        assert!(!ok && text.contains(want), "{text}");
    }
    let (ok, text) = organflow(&["replay", input, "--out", o, "--fps", "0"]);
    assert!(
        !ok && text.contains("--fps 0: must be in (0, 1000]"),
        "{text}"
    );
    assert!(
        !out.exists(),
        "nothing written before the settings are checked"
    );
}

/// A value given as a command-line option is refused in the option's name
/// (`--radius 2e6: ...`, the number as given, not `2000000.0`), one given
/// in a config file in its key's
/// (`geodesic.radius_mm = ...`), before any input is read (the inputs here
/// do not exist). `describe --radius` was reported as `radius_mm`, after
/// the mesh and mask were read; `feature --tol` as `tolerance`, `track
/// --max-iter` as `max_iter`, `simulate --fps` and `demo --frames` as
/// `fps` and `frames`.
#[test]
fn options_are_named_as_given_and_config_keys_as_written() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let (mesh, mask, csv, out) = (d("m.vtk"), d("m.nii"), d("f.csv"), d("out"));
    let cases: Vec<(Vec<&str>, &str, &str)> = vec![
        (
            vec![
                "describe", &mesh, "--mask", &mask, "--radius", "2e6", "--out", &csv,
            ],
            "--radius 2e6: must be in (0, 1e6] (mm)",
            "radius_mm",
        ),
        (
            vec!["feature", &mask, "--out", &csv, "--radius", "0"],
            "--radius 0: must be in (0, 1e6] (mm)",
            "radius_mm",
        ),
        (
            vec!["feature", &mask, "--out", &csv, "--tol", "0"],
            "--tol 0: must be in [1e-14, 1)",
            "tolerance",
        ),
        (
            vec!["feature", &mask, "--out", &csv, "--center", "1e7,0,0"],
            "--center [1e7, 0, 0]: must be three finite world coordinates",
            "centre_mm",
        ),
        (
            vec!["track", &mesh, &mask, "--out", &out, "--max-iter", "0"],
            "--max-iter 0: must be in 1..=1000",
            "max_iter",
        ),
        (
            vec!["track", &mesh, &mask, "--out", &out, "--timepoints", "1000"],
            "--timepoints 1000: must be in 2..=100",
            "timepoints =",
        ),
        (
            vec!["track", &mesh, &mask, "--out", &out, "--noise", "0"],
            "--noise 0: must be a finite number > 0",
            "noise_std",
        ),
        (
            vec!["track", &mesh, &mask, "--out", &out, "--max-dist", "-1"],
            "--max-dist -1: must be a finite number > 0",
            "-1.0",
        ),
        (
            vec!["simulate", "--out", &out, "--fps", "0"],
            "--fps 0: must be in (0, 1000] (frames/s)",
            "fps =",
        ),
        (
            vec!["demo", "--out", &out, "--frames", "99999999999999"],
            "--frames 99999999999999: must be in 1..=100000",
            "frames =",
        ),
    ];
    for (args, want, not) in cases {
        let (ok, text) = organflow(&args);
        assert!(!ok && text.contains(want), "{args:?}: {text}");
        assert!(!text.contains(not), "{args:?}: {text}");
        assert!(!text.contains("No such file"), "{args:?}: {text}");
    }
    // The same value from a config file: its key, with the section.
    let cfg = d("r.toml");
    std::fs::write(&cfg, "[geodesic]\nradius_mm = 2e6\n").unwrap();
    let (ok, text) = organflow(&["replay", &mask, "--out", &out, "--config", &cfg]);
    assert!(
        !ok && text.contains("geodesic.radius_mm = 2e6: must be in (0, 1e6] (mm)"),
        "{text}"
    );
    assert!(!dir.path().join("out").exists());
}
