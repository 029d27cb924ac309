//! `organflow simulate` end to end: files, truth.json, and bad arguments.

use organflow::simulate::shapes::Shape;
use organflow::volume::read_image;
use std::process::Command;

fn organflow(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_organflow"))
        .args(args)
        .output()
        .expect("the binary runs")
}

#[test]
fn writes_frames_and_truth() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let o = organflow(&[
        "simulate",
        "--shape",
        "ball",
        "--out",
        out.to_str().unwrap(),
        "--cycles",
        "1",
        "--breath-hz",
        "1",
        "--jitter",
        "0",
        "--spacing",
        "3,3,3",
        "--seed",
        "5",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // 8 fps / 1 Hz = 8 frames per cycle + the closing rest frame.
    for i in 0..9 {
        let img = read_image(&out.join(format!("frame_{i:04}.nii.gz"))).unwrap();
        assert_eq!(img.volume.grid.spacing(), [3.0; 3]);
        // Every frame holds the ball's 113 mL within 3 % (3 mm voxels).
        let ml = img.volume.data.iter().filter(|&&v| v > 0.5).count() as f64 * 27.0 / 1000.0;
        let want = 4.0 / 3.0 * std::f64::consts::PI * 30f64.powi(3) / 1000.0;
        assert!((ml / want - 1.0).abs() < 0.03, "frame {i}: {ml} mL");
    }
    assert!(!out.join("frame_0009.nii.gz").exists());
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth["true_hz"], 1.0);
    assert_eq!(truth["fps"], 8.0);
    assert_eq!(truth["seed"], 5);
    assert_eq!(truth["rest_frames"], serde_json::json!([0, 8]));
    assert_eq!(truth["phase"].as_array().unwrap().len(), 9);
    assert_eq!(truth["phase"][4], 1.0);
    assert_eq!(truth["regions"].as_array().unwrap().len(), 4);
    let shape: Shape = serde_json::from_value(truth["shape_params"].clone()).unwrap();
    assert_eq!(shape, Shape::Ball { radius: 30.0 });
}

#[test]
fn uncompressed_format_and_frame_count() {
    let dir = tempfile::tempdir().unwrap();
    let o = organflow(&[
        "simulate",
        "--shape",
        "torus",
        "--out",
        dir.path().to_str().unwrap(),
        "--frames",
        "3",
        "--spacing",
        "4",
        "--format",
        "nii",
        "--noise",
        "0.1",
        "--pathology",
        "sag",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for i in 0..3 {
        assert!(dir.path().join(format!("frame_{i:04}.nii")).exists());
    }
    assert!(!dir.path().join("frame_0003.nii").exists());
    // A shorter sequence into the same folder replaces the frames of the
    // first (a replay would have streamed both); other files stay.
    std::fs::write(dir.path().join("frame_notes.txt"), "mine").unwrap();
    let two_frames = || {
        organflow(&[
            "simulate",
            "--shape",
            "torus",
            "--out",
            dir.path().to_str().unwrap(),
            "--frames",
            "2",
            "--spacing",
            "4",
        ])
    };
    let o = two_frames();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "frame_0000.nii.gz",
            "frame_0001.nii.gz",
            "frame_notes.txt",
            "truth.json"
        ]
    );
    // Frames without a truth.json are not the simulator's (recorded ones):
    // refused, nothing removed.
    std::fs::remove_file(dir.path().join("truth.json")).unwrap();
    let o = two_frames();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("no truth.json"),
        "{err}"
    );
    assert!(dir.path().join("frame_0001.nii.gz").is_file());
}

#[test]
fn impossible_arguments_fail_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    for (args, want) in [
        (
            vec!["--breath-hz", "-0.25"],
            "--breath-hz -0.25: must be a finite number >= 0.01 (Hz",
        ),
        (
            vec!["--fps", "0"],
            "--fps 0: must be in (0, 1000] (frames/s)",
        ),
        (
            vec!["--breath-hz", "5"],
            "frame rate 8 frames/s: --breath-hz 5 Hz is above fps/4 = 2 Hz",
        ),
        (
            vec!["--spacing", "1,0,1"],
            "--spacing [1, 0, 1]: must be three",
        ),
        (vec!["--spacing", "1,1"], "expected 1 or 3 numbers"),
        (vec!["--frames", "0"], "--frames 0: must be in 1..=100000"),
        // Unbounded frame counts (a panic at 1e308 frames/s, 259 GB at 1e9,
        // many GB at 1e-7 Hz or 10^11 frames) are refused up front.
        (
            vec!["--fps", "1e308"],
            "--fps 1e308: must be in (0, 1000] (frames/s)",
        ),
        (
            vec!["--fps", "1e9"],
            "--fps 1e9: must be in (0, 1000] (frames/s)",
        ),
        (
            vec!["--breath-hz", "1e-7"],
            "--breath-hz 1e-7: must be a finite number >= 0.01 (Hz; a breath of at most 100 s)",
        ),
        (
            vec!["--frames", "99999999999"],
            "--frames 99999999999: must be in 1..=100000 (frames of the sequence)",
        ),
        (
            vec!["--cycles", "100000"],
            "--cycles 100000: must be in 1..=2941 (breathing cycles of up to 34 frames at 8 \
             frames/s and 0.25 Hz: at most 100000 frames)",
        ),
        (
            vec!["--fps", "1000", "--breath-hz", "0.01"],
            "invalid --cycles: one breathing cycle can have 105000 frames at 1000 frames/s",
        ),
        // A grid too fine for usize is counted in floats (it said 18446744073709551615).
        (
            vec!["--spacing", "1e-300"],
            "the grid would have inf voxels (more than 134217728)",
        ),
        // 100 mm voxels left the bladder's rest mask empty (259 empty masks written).
        (
            vec!["--spacing", "100"],
            "the rest bladder covers 0 voxels, fewer than 500: use a finer spacing",
        ),
        (vec!["--shape", "cube"], "invalid value 'cube'"),
        (
            vec!["--frames", "3", "--cycles", "2"],
            "cannot be used with",
        ),
    ] {
        let mut a = vec!["simulate", "--out", d];
        a.extend(&args);
        let o = organflow(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(err.contains(want), "{args:?}: {err}");
    }
    // Nothing was written by the failed runs.
    assert_eq!(std::fs::read_dir(d).unwrap().count(), 0);
}
