//! `organflow replay` / `watch` end to end through the built binary: bad
//! inputs, 4D files, numbering gaps, grid changes, SIGINT.

use organflow::simulate::shapes::{grid_around, rasterize, Shape};
use organflow::stream::{FrameRecord, Status, Summary};
use organflow::volume::{nifti_io::encode_volume, write_volume, Mask};
use organflow::Vec3;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod log_capture;

const BIN: &str = env!("CARGO_BIN_EXE_organflow");

/// Light stages so that each run takes seconds: the CLI behaviour is under test.
const CONFIG: &str = "[mesh]\nvertices = 100\n[track]\ntimepoints = 5\nmax_iter = 8\n";

fn mask(phase: f64, spacing: f64) -> Mask {
    let shape = Shape::Ellipsoid {
        semi_axes: [26.0, 20.0, 17.0],
    };
    let s = 1.0 + 0.15 * (std::f64::consts::PI * phase).sin().powi(2);
    let q = 1.0 / s.sqrt();
    let grid = grid_around(&shape, Vec3::zeros(), [spacing; 3], 10.0);
    rasterize(&grid, |p| {
        shape.contains(Vec3::new(p.x / s, p.y / q, p.z / q))
    })
}

fn config_file(dir: &Path) -> PathBuf {
    let p = dir.join("light.toml");
    std::fs::write(&p, CONFIG).unwrap();
    p
}

/// `organflow replay INPUT --out OUT --config CFG ARGS...`
fn replay_command(input: &Path, out: &Path, cfg: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.arg("replay")
        .arg(input)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(cfg)
        .args(args);
    c
}

fn replay(input: &Path, out: &Path, cfg: &Path, extra: &[&str]) -> std::process::Output {
    replay_command(input, out, cfg, &["--fps", "4", "--save-meshes", "none"])
        .args(extra)
        .output()
        .unwrap()
}

/// `n` breathing frames (8 per cycle, 2.5 mm) as f0.nii.. in a new folder `dir`.
fn write_frames(dir: &Path, n: usize) {
    std::fs::create_dir(dir).unwrap();
    for i in 0..n {
        write_volume(&dir.join(format!("f{i}.nii")), &mask(i as f64 / 8.0, 2.5)).unwrap();
    }
}

/// Records in OUT/frames.ndjson so far.
fn records_written(out: &Path) -> usize {
    std::fs::read_to_string(out.join("frames.ndjson"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

fn records(out: &Path) -> Vec<FrameRecord> {
    std::fs::read_to_string(out.join("frames.ndjson"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn summary(out: &Path) -> Summary {
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn replay_survives_bad_files_gaps_and_grid_changes() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("frames");
    std::fs::create_dir(&input).unwrap();
    // 0, 1, 2 fine; 3 corrupt; 4 empty; 5 missing (gap); 6, 7 at another spacing.
    for i in [0usize, 1, 2] {
        write_volume(
            &input.join(format!("frame_{i:04}.nii.gz")),
            &mask(i as f64 / 8.0, 2.0),
        )
        .unwrap();
    }
    std::fs::write(input.join("frame_0003.nii.gz"), b"definitely not gzip").unwrap();
    let mut empty = mask(0.0, 2.0);
    empty.data.fill(0);
    write_volume(&input.join("frame_0004.nii"), &empty).unwrap();
    for i in [6usize, 7] {
        write_volume(
            &input.join(format!("frame_{i:04}.nii")),
            &mask(i as f64 / 8.0, 2.5),
        )
        .unwrap();
    }
    std::fs::write(input.join("notes.txt"), "scanner log").unwrap();
    // A hidden leftover copy of a frame is not a frame (nor a duplicate number).
    std::fs::copy(input.join("frame_0004.nii"), input.join(".frame_0004.nii")).unwrap();
    let out = tmp.path().join("out");
    let o = replay(&input, &out, &config_file(tmp.path()), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recs = records(&out);
    // One record per NIfTI file, in natural order; times from the index.
    assert_eq!(
        recs.iter().map(|r| r.frame).collect::<Vec<_>>(),
        vec![0, 1, 2, 3, 4, 6, 7]
    );
    assert_eq!(recs[5].time_s, 1.5);
    assert_eq!(recs[3].status, Status::Error);
    assert!(
        recs[3]
            .error
            .as_deref()
            .unwrap()
            .contains("frame_0003.nii.gz"),
        "{:?}",
        recs[3].error
    );
    assert_eq!(recs[4].status, Status::Error);
    // The cleanup's error names the file, not "mask".
    let e = recs[4].error.as_deref().unwrap();
    assert!(e.contains("frame_0004.nii: the mask is empty"), "{e}");
    // The grid change is followed in world coordinates.
    assert_eq!(recs[5].status, Status::Ok, "{:?}", recs[5].error);
    assert_eq!(recs[6].status, Status::Ok, "{:?}", recs[6].error);
    let s = summary(&out);
    assert_eq!((s.frames, s.ok, s.errors), (7, 5, 2));
    let notes = s.notes.join("\n");
    assert!(
        notes.contains("notes.txt") && notes.contains("not a NIfTI"),
        "{notes}"
    );
    assert!(notes.contains("numbering gap: frames 5..5"), "{notes}");
    // Every part of the change is named (the dims too, if they changed).
    assert!(
        notes.contains("frame 6: grid changed (")
            && notes.contains("spacing [2.0, 2.0, 2.0] -> [2.5, 2.5, 2.5] mm)"),
        "{notes}"
    );
    assert_eq!(s.config.mesh.vertices, 100);
}

/// A second run into the same OUTDIR removes the first run's outputs (they
/// mixed: meshes of frames the second run failed, a summary of another
/// sequence), keeps other files, and says "wrote" only of what it wrote.
#[test]
fn a_rerun_into_an_outdir_removes_the_earlier_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let (good, bad, out) = (
        tmp.path().join("good"),
        tmp.path().join("bad"),
        tmp.path().join("out"),
    );
    write_frames(&good, 3);
    std::fs::create_dir(&bad).unwrap();
    std::fs::write(bad.join("f0.nii"), b"not a NIfTI").unwrap();
    let cfg = config_file(tmp.path());
    let o = replay_command(&good, &out, &cfg, &["--fps", "4", "--save-meshes", "all"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("meshes/frame_0002.vtk").is_file() && out.join("reference.vtk").is_file());
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let o = replay(&bad, &out, &cfg, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    for f in [
        "reference.vtk",
        "motion_pattern.vtk",
        "meshes/frame_0000.vtk",
        "meshes/frame_0002.vtk",
    ] {
        assert!(!out.join(f).exists(), "{f} left from the first run");
    }
    assert!(
        !text.contains("reference.vtk") && !text.contains("meshes"),
        "{text}"
    );
    assert!(text.contains("summary.json") && out.join("notes.txt").is_file());
    assert_eq!((summary(&out).frames, records_written(&out)), (1, 1));
    // Each record names its input file.
    let src = records(&out)[0].source.clone().unwrap_or_default();
    assert!(src.ends_with("f0.nii"), "{src}");
}

#[test]
fn replay_empty_directory_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("readme.txt"), "no frames here").unwrap();
    let out = tmp.path().join("out");
    let o = replay(tmp.path(), &out, &config_file(tmp.path()), &[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no NIfTI frames"), "{err}");
}

/// A 4D file of `vols` (u8, one grid): the 3D header with dim[0] = 4 and
/// dim[4] = the count, then the volumes in turn.
fn four_d(vols: &[Mask]) -> Vec<u8> {
    let first = encode_volume(&vols[0]);
    let n3 = vols[0].data.len();
    let mut bytes = first[..first.len() - n3].to_vec();
    bytes[40..42].copy_from_slice(&4i16.to_le_bytes());
    bytes[48..50].copy_from_slice(&(vols.len() as i16).to_le_bytes());
    for v in vols {
        let e = encode_volume(v);
        bytes.extend_from_slice(&e[e.len() - n3..]);
    }
    bytes
}

#[test]
fn replay_reads_a_4d_nifti_volume_by_volume() {
    let tmp = tempfile::tempdir().unwrap();
    let vols: Vec<Mask> = (0..4).map(|i| mask(i as f64 / 8.0, 2.0)).collect();
    let mut bytes = four_d(&vols);
    let file = tmp.path().join("seq.nii");
    std::fs::write(&file, &bytes).unwrap();
    let out = tmp.path().join("out");
    let o = replay(&file, &out, &config_file(tmp.path()), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recs = records(&out);
    assert_eq!(recs.len(), 4);
    assert!(recs.iter().all(|r| r.status == Status::Ok), "{recs:?}");
    // Volumes differ (breathing): the volume column follows them.
    let v: Vec<f64> = recs.iter().map(|r| r.volume_ml.unwrap()).collect();
    let want: Vec<f64> = vols.iter().map(|m| m.volume_ml()).collect();
    for (a, b) in v.iter().zip(&want) {
        assert!((a - b).abs() < 1e-9);
    }
    let src = recs[3].source.clone().unwrap_or_default();
    assert!(src.ends_with(".nii volume 3"), "{src}");
    // The header states 0.5 s per volume (pixdim[4], time units seconds):
    // without --fps that sets the frame times, with another --fps a note.
    bytes[92..96].copy_from_slice(&0.5f32.to_le_bytes());
    bytes[123] = 2 | 8; // mm, s
    std::fs::write(&file, &bytes).unwrap();
    let cfg = config_file(tmp.path());
    let summary_notes = |out: &Path| -> Vec<String> {
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        serde_json::from_value(s["notes"].clone()).unwrap()
    };
    let out = tmp.path().join("timed");
    let o = replay_command(&file, &out, &cfg, &["--save-meshes", "none"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t: Vec<f64> = records(&out).iter().map(|r| r.time_s).collect();
    assert_eq!(t, [0.0, 0.5, 1.0, 1.5]);
    let notes = summary_notes(&out);
    assert!(
        notes
            .iter()
            .any(|n| n.contains("2.0000 frames/s from the header's 0.5 s")),
        "{notes:?}"
    );
    let out = tmp.path().join("forced");
    let o = replay(&file, &out, &cfg, &[]);
    assert!(o.status.success());
    assert_eq!(records(&out)[1].time_s, 0.25);
    let notes = summary_notes(&out);
    assert!(
        notes
            .iter()
            .any(|n| n
                .contains("--fps 4 used, but the header's 0.5 s per volume gives 2.0000 frames/s")),
        "{notes:?}"
    );
    // Cut inside the last volume: three good records, then one saying so.
    std::fs::write(&file, &bytes[..bytes.len() - 10]).unwrap();
    let out = tmp.path().join("cut");
    let o = replay(&file, &out, &cfg, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recs = records(&out);
    assert_eq!(recs.len(), 4);
    assert!(recs[..3].iter().all(|r| r.status == Status::Ok));
    let e = recs[3].error.clone().unwrap_or_default();
    assert!(e.contains("volume 3") && e.contains("truncated"), "{e}");
    // A header declaring 32767 volumes over the four: the four, then one
    // record for all the missing ones (one each filled the disk), and the
    // replay ends. (dim[5] counts values per voxel, not volumes: refused,
    // see `replay_refuses_a_5d_file`.)
    bytes[48..50].copy_from_slice(&32767i16.to_le_bytes());
    std::fs::write(&file, &bytes).unwrap();
    let out = tmp.path().join("huge");
    let o = replay(&file, &out, &cfg, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recs = records(&out);
    assert_eq!(recs.len(), 5);
    assert!(recs[..4].iter().all(|r| r.status == Status::Ok));
    let e = recs[4].error.clone().unwrap_or_default();
    assert!(
        e.contains("volume 4")
            && e.contains("declares 32767 volumes; this one and the 32762 after it are missing"),
        "{e}"
    );
    // A used dim of -1 (read as 65535 volumes before) is refused.
    bytes[48..50].copy_from_slice(&(-1i16).to_le_bytes());
    std::fs::write(&file, &bytes).unwrap();
    let o = replay(&file, &tmp.path().join("neg"), &cfg, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("dim[4] is -1"), "{err}");
    // Five declared, four present: the last one alone is missing.
    bytes[40..42].copy_from_slice(&4i16.to_le_bytes());
    bytes[48..50].copy_from_slice(&5i16.to_le_bytes());
    std::fs::write(&file, &bytes).unwrap();
    let out = tmp.path().join("five");
    assert!(replay(&file, &out, &cfg, &[]).status.success());
    let e = records(&out)[4].error.clone().unwrap_or_default();
    assert!(
        e.ends_with("declares 5 volumes; this last one is missing)"),
        "{e}"
    );
    // A vox_offset past the file's end: said as such (it was "truncated
    // header: failed to fill whole buffer").
    bytes[108..112].copy_from_slice(&1e7f32.to_le_bytes());
    std::fs::write(&file, &bytes).unwrap();
    let o = replay(&file, &tmp.path().join("vo"), &cfg, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("ends before its data offset (vox_offset 10000000)"),
        "{err}"
    );
}

#[test]
fn sigint_mid_replay_leaves_a_valid_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("frames");
    write_frames(&input, 40);
    let out = tmp.path().join("out");
    let cfg = config_file(tmp.path());
    let mut child = replay_command(
        &input,
        &out,
        &cfg,
        &["--fps", "4", "--realtime", "--save-meshes", "none"],
    )
    .stdout(Stdio::null())
    .stderr(Stdio::null())
    .spawn()
    .unwrap();
    // Wait for the first records, then interrupt (40 frames at 4 fps = 10 s).
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) {
        if records_written(&out) >= 2 {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let status = child.wait().unwrap();
    assert!(status.success(), "exit {status:?}");
    let s = summary(&out);
    assert!(s.interrupted);
    assert!(s.frames >= 2 && s.frames < 40, "{} frames", s.frames);
    assert_eq!(records(&out).len(), s.frames);
}

/// Runs `organflow watch DIR --out OUT --config CFG --save-meshes none ARGS`
/// on a folder that already holds its END file.
fn watch_to_end(dir: &Path, out: &Path, cfg: &Path, args: &[&str]) -> std::process::Output {
    Command::new(BIN)
        .arg("watch")
        .arg(dir)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(cfg)
        .args(["--save-meshes", "none"])
        .args(args)
        .output()
        .unwrap()
}

/// Starts `organflow watch` on `tmp`/incoming (created) into `tmp`/out with
/// the light config, a 20 s idle timeout, no meshes, and `extra` arguments.
fn spawn_watch(tmp: &Path, extra: &[&str]) -> (PathBuf, PathBuf, std::process::Child) {
    let dir = tmp.join("incoming");
    std::fs::create_dir(&dir).unwrap();
    let out = tmp.join("out");
    let child = Command::new(BIN)
        .arg("watch")
        .arg(&dir)
        .arg("--out")
        .arg(&out)
        .arg("--config")
        .arg(config_file(tmp))
        .args(["--idle-timeout", "20", "--save-meshes", "none"])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    (dir, out, child)
}

#[test]
fn watch_takes_complete_files_in_order_until_end() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, out, mut child) = spawn_watch(tmp.path(), &["--fps", "4"]);
    // The host writes each frame under a temporary name and renames it into
    // place; frame 4 comes late, after frame 5.
    for i in [0usize, 1, 2, 5, 4, 6] {
        let tmpname = dir.join(format!(".frame_{i:04}.part"));
        write_volume(&tmpname.with_extension("nii"), &mask(i as f64 / 8.0, 2.5)).unwrap();
        std::fs::rename(
            tmpname.with_extension("nii"),
            dir.join(format!("frame_{i:04}.nii")),
        )
        .unwrap();
        std::thread::sleep(Duration::from_millis(if i == 5 { 600 } else { 100 }));
    }
    std::fs::write(dir.join("END"), "").unwrap();
    let status = child.wait().unwrap();
    assert!(status.success());
    let recs = records(&out);
    // The late frame cannot be placed in order: noted, and the frames after
    // it keep their numbers (and times).
    assert_eq!(
        recs.iter().map(|r| r.frame).collect::<Vec<_>>(),
        vec![0, 1, 2, 5, 6]
    );
    assert_eq!(recs[4].time_s, 1.5);
    assert!(recs.iter().all(|r| r.status == Status::Ok));
    let s = summary(&out);
    assert!(!s.interrupted);
    let notes = s.notes.join("\n");
    assert!(
        notes.contains("frame_0004.nii: arrived after frame 5; out of order"),
        "{notes}"
    );
}

/// Peak RSS of a 600-frame replay within 10 % of the same replay's peak once
/// its first 60 records are out (small grid): nothing in memory grows with the
/// number of frames. The setup takes out three sources of noise:
/// - one process, not a 60- and a 600-frame run: separate runs differ by up
///   to 20 % (32-42 MB for 60 frames, as glibc's per-thread arenas happen to
///   form);
/// - glibc's mmap threshold fixed for the child (`MALLOC_MMAP_THRESHOLD_`):
///   with its default dynamic threshold the heap settles 3-6 MB higher after
///   a while, then stays flat (allocator caching, not the program's data);
/// - paced at 20 frames/s, so the input queue does not fill with images.
///
/// Measured: 17.3-17.6 MB after 60 frames, 17.4-17.8 MB after 600, in 8 of
/// 8 runs. Before the tracker stage dropped each frame's surface, BVH and
/// target field, 3 of 6 runs stepped up 4-5 MB once, when frames in flight
/// piled up. Ignored: ~30 s on 2 cores
/// (`cargo test --release --test stream_cli -- --ignored`).
#[test]
#[ignore]
fn peak_rss_does_not_grow_with_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config_file(tmp.path());
    let n = 600;
    let input = tmp.path().join("in");
    write_frames(&input, n);
    let out = tmp.path().join("out");
    let mut child = replay_command(
        &input,
        &out,
        &cfg,
        &["--fps", "20", "--realtime", "--save-meshes", "none"],
    )
    .env("MALLOC_MMAP_THRESHOLD_", "131072")
    .stdout(Stdio::null())
    .stderr(Stdio::null())
    .spawn()
    .unwrap();
    let at_60 = loop {
        if records_written(&out) >= 60 {
            break peak_rss_mb_of(child.id()).expect("VmHWM of the replay");
        }
        assert!(child.try_wait().unwrap().is_none(), "replay ended early");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(child.wait().unwrap().success());
    let s = summary(&out);
    assert_eq!(s.ok, n);
    let at_end = s.peak_rss_mb.unwrap();
    eprintln!("peak RSS: {at_60} MB after 60 frames, {at_end} MB after {n}");
    assert!(
        at_end <= 1.1 * at_60,
        "peak RSS {at_end} MB after {n} frames vs {at_60} MB after 60"
    );
}

/// VmHWM of process `pid`, MB.
fn peak_rss_mb_of(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<f64>().ok()? / 1024.0)
}

#[test]
fn demo_prints_a_line_per_frame_and_the_paths_written() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    // 16 frames = 2 s of acquisition at 8 fps (the live preset, skip policy).
    let o = Command::new(BIN)
        .args(["demo", "--frames", "16", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(text.contains("live preset"), "{text}");
    let lines = text.lines().filter(|l| l.starts_with("frame ")).count();
    assert_eq!(lines, 16, "{text}");
    // Two seconds are less than one 4 s breath: not estimable, and it says so.
    assert!(text.contains("not estimable"), "{text}");
    assert!(text.contains("summary.json") && out.join("summary.json").is_file());
    let s = summary(&out);
    assert_eq!(s.frames, 16);
    assert_eq!(s.ok + s.skipped, 16);
    assert!(out.join("plots/correlation.svg").is_file());
}

/// bench takes the mesh size and rate from its --config unless the flags say
/// otherwise (it used its own defaults, 350 and 8, over the file's); a rate
/// the simulated breath cannot be sampled at is refused before any output.
#[test]
fn bench_honours_its_config_and_refuses_a_too_slow_rate() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("b.toml");
    std::fs::write(&cfg, "[mesh]\nvertices = 100\n[runtime]\nfps = 6.0\n").unwrap();
    let bench = |extra: &[&str]| {
        let o = Command::new(BIN)
            .args(["bench", "--frames", "3", "--config"])
            .arg(&cfg)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        (v["vertices"].as_u64().unwrap(), v["fps"].as_f64().unwrap())
    };
    assert_eq!(bench(&[]), (100, 6.0));
    assert_eq!(bench(&["--vertices", "120", "--fps", "8"]), (120, 8.0));
    for cmd in ["bench", "demo"] {
        let o = Command::new(BIN)
            .args([cmd, "--fps", "0.9", "--out"])
            .arg(dir.path().join(cmd))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success());
        assert!(
            o.stdout.is_empty(),
            "{cmd}: {}",
            String::from_utf8_lossy(&o.stdout)
        );
        assert!(
            err.contains("frame rate 0.9 frames/s") && err.contains("at least 1 frames/s"),
            "{cmd}: {err}"
        );
    }
}

/// replay and watch refuse an --out that is the frames' directory (also a
/// glob's directory) or the --config file: nothing is written there.
#[test]
fn an_output_that_is_an_input_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = tmp.path().join("seq");
    write_frames(&seq, 2);
    let cfg = config_file(tmp.path());
    let glob = seq.join("f*.nii");
    for (cmd, input, out, named) in [
        ("replay", &seq, &seq, &seq),
        ("replay", &glob, &seq, &seq),
        ("watch", &seq, &seq, &seq),
        ("replay", &seq, &cfg, &cfg),
    ] {
        let o = Command::new(BIN)
            .arg(cmd)
            .arg(input)
            .arg("--out")
            .arg(out)
            .arg("--config")
            .arg(&cfg)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        let want = format!("--out {} is the input {}", out.display(), named.display());
        // An existing file as --out is refused as not a directory first.
        let want_file = format!(
            "{}: the output directory is an existing file",
            out.display()
        );
        assert!(
            !o.status.success()
                && (err.contains(&want) || (out == &cfg && err.contains(&want_file))),
            "{cmd} {}: {err}",
            input.display()
        );
    }
    assert_eq!(
        std::fs::read_dir(&seq).unwrap().count(),
        2,
        "files were written among the frames"
    );
}

/// Frame counts are bounded before anything is allocated or printed (demo
/// grew without bound at 10^14 frames, bench aborted on memory); bench also
/// refuses a sequence whose pre-rendered frames exceed its 1 GB budget.
#[test]
fn demo_and_bench_refuse_unbounded_frame_counts() {
    let dir = tempfile::tempdir().unwrap();
    for (cmd, frames, want) in [
        (
            "demo",
            "99999999999999",
            "--frames 99999999999999: must be in 1..=100000 (frames of the sequence)",
        ),
        (
            "bench",
            "99999999999999",
            "--frames 99999999999999: must be in 1..=100000 (frames of the sequence)",
        ),
        // 1 mm voxels at 46 kB a frame: 100000 frames would be 4.6 GB.
        (
            "bench",
            "100000",
            "--frames 100000: the rendered frames would take",
        ),
    ] {
        let out = dir.path().join(cmd);
        let o = Command::new(BIN)
            .args([cmd, "--frames", frames, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{cmd} {frames}: {err}");
        assert!(
            o.stdout.is_empty() && err.contains(want),
            "{cmd} {frames}: {err}"
        );
        assert!(!out.exists(), "{cmd} {frames} wrote {}", out.display());
    }
}

/// One option, one message: `--fps` and `--frames` read the same in
/// simulate, demo and bench (simulate said `invalid --fps: must be at most
/// 1000 frames/s, got 2000.0`, bench `--fps 2000.0: must be in (0, 1000]`),
/// and a rate too slow for the fixed 0.25 Hz breath of demo and bench names
/// that rate, not a `--breath-hz` those commands do not have.
#[test]
fn simulate_demo_and_bench_refuse_a_rate_alike() {
    let dir = tempfile::tempdir().unwrap();
    let refused = |cmd: &str, args: &[&str]| {
        let out = dir.path().join(cmd);
        let o = Command::new(BIN)
            .arg(cmd)
            .args(args)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert_eq!(o.status.code(), Some(1), "{cmd} {args:?}: {err}");
        assert!(
            o.stdout.is_empty(),
            "{cmd} {args:?} printed before refusing"
        );
        assert!(!out.exists(), "{cmd} {args:?} wrote {}", out.display());
        err
    };
    for cmd in ["simulate", "demo", "bench"] {
        let err = refused(cmd, &["--fps", "2000"]);
        assert!(
            err.contains("error: --fps 2000: must be in (0, 1000] (frames/s)"),
            "{cmd}: {err}"
        );
        let err = refused(cmd, &["--frames", "0"]);
        assert!(
            err.contains("error: --frames 0: must be in 1..=100000 (frames of the sequence)"),
            "{cmd}: {err}"
        );
    }
    for (cmd, breath) in [
        ("demo", "the demo's breathing rate"),
        ("bench", "bench's breathing rate"),
    ] {
        let err = refused(cmd, &["--fps", "0.5"]);
        assert!(
            err.contains(&format!(
                "frame rate 0.5 frames/s: {breath} 0.25 Hz is above fps/4 = 0.125 Hz: a \
                 breathing cycle needs at least 4 frames, so at least 1 frames/s"
            )) && !err.contains("breath-hz"),
            "{cmd}: {err}"
        );
    }
}

/// Timeouts beyond what a duration holds are refused with a message, not a
/// panic (serve's read timeout, watch's idle timeout).
#[test]
fn out_of_range_timeouts_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let cases: [&[&str]; 4] = [
        &[
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--read-timeout-s",
            "1e20",
        ],
        &[
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--read-timeout-s",
            "nan",
        ],
        &["watch", ".", "--idle-timeout", "1e30"],
        &["watch", ".", "--idle-timeout", "1e308"],
    ];
    for args in cases {
        let o = Command::new(env!("CARGO_BIN_EXE_organflow"))
            .args(args)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && !err.contains("panicked"),
            "{args:?}: {err}"
        );
        // At most a day, the value printed as given (1e308 had 309 digits).
        let (flag, value) = (args[args.len() - 2], args[args.len() - 1]);
        let value = if value == "nan" { "NaN" } else { value };
        assert!(
            err.contains(&format!(
                "{flag} {value}: must be in (0, 86400] (s, at most a day)"
            )),
            "{args:?}: {err}"
        );
    }
}

/// A writer that pauses mid-file for longer than the 150 ms settle time: the
/// partial file fails to read, is retried once it changes, and its frame is
/// ok; a file that is corrupt for good gets its error record (after the 1 s
/// retry) before END ends the watch.
#[test]
fn watch_retries_a_file_whose_writer_paused() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, out, mut child) = spawn_watch(tmp.path(), &[]);
    let bytes = encode_volume(&mask(0.0, 2.5));
    let half = bytes.len() / 2;
    let mut f = std::fs::File::create(dir.join("frame_0000.nii")).unwrap();
    std::io::Write::write_all(&mut f, &bytes[..half]).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    std::io::Write::write_all(&mut f, &bytes[half..]).unwrap();
    drop(f);
    std::thread::sleep(Duration::from_millis(400));
    std::fs::write(dir.join("frame_0001.nii"), b"not a NIfTI file at all").unwrap();
    std::thread::sleep(Duration::from_millis(300));
    std::fs::write(dir.join("END"), "").unwrap();
    assert!(child.wait().unwrap().success());
    let recs = records(&out);
    assert_eq!(recs.len(), 2, "{recs:?}");
    assert_eq!(recs[0].status, Status::Ok, "{:?}", recs[0].error);
    assert_eq!(recs[1].status, Status::Error);
}

/// A 4D file dropped into the watched folder (the watch source, in process):
/// its error record goes at once (it is complete, not retried as if
/// partial) and says what is done with it: refused, and why. Nothing else
/// is logged of it; a warning said "using the first" while the frame was
/// refused.
#[test]
fn watch_refuses_a_4d_file_at_once_saying_so() {
    use organflow::stream::source::{watch, WatchEnd, WatchOptions};
    use organflow::stream::FramePayload;
    let tmp = tempfile::tempdir().unwrap();
    let v = mask(0.0, 2.5);
    let file = tmp.path().join("frame_0000.nii");
    std::fs::write(&file, four_d(&[v.clone(), v])).unwrap();
    std::fs::write(tmp.path().join("END"), "").unwrap();
    let opts = WatchOptions {
        settle: Duration::from_millis(20),
        retry: Duration::from_secs(3),
        poll: Duration::from_millis(5),
        ..WatchOptions::default()
    };
    let (tx, rx) = crossbeam_channel::unbounded();
    let stop = std::sync::atomic::AtomicBool::new(false);
    let start = Instant::now();
    let (end, log) = log_capture::logged(|| watch(tmp.path(), &opts, &tx, &stop, |_| ()));
    // Retried as a partial file, it would have waited the 3 s retry time.
    assert!(
        start.elapsed() < Duration::from_secs(2),
        "{:?}",
        start.elapsed()
    );
    assert_eq!(end.unwrap(), WatchEnd::EndFile);
    let frames: Vec<_> = rx.try_iter().collect();
    assert_eq!(frames.len(), 1);
    let want = format!(
        "{}: a 4D image with 2 volumes inside a sequence of 3D frames: refused (each frame \
         is one volume; replay the 4D file on its own to stream its volumes)",
        file.display()
    );
    match &frames[0].payload {
        FramePayload::Failed(e) => assert_eq!(e, &want),
        _ => panic!("a 4D frame file must fail"),
    }
    assert!(!log.contains("4D image"), "{log}");
}

/// Entries named like frames that are not regular files (a directory, a
/// dangling symbolic link, a FIFO, a loop of links) are treated by `watch`
/// as by `replay`'s listing: not frames (no record; the frames sent keep
/// their numbers, the gap is noted as one), each noted once by name and
/// cause, in the same words. Before, `watch` passed over them silently:
/// they showed only as a numbering gap.
#[cfg(unix)]
#[test]
fn watch_notes_entries_that_are_not_files_as_replay_does() {
    use organflow::stream::source::{list_frames, watch, WatchEnd, WatchOptions};
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    for i in [0, 6] {
        write_volume(&d.join(format!("frame_{i:04}.nii")), &mask(0.0, 2.5)).unwrap();
    }
    std::fs::create_dir(d.join("frame_0001.nii")).unwrap();
    std::os::unix::fs::symlink(d.join("gone.nii"), d.join("frame_0002.nii")).unwrap();
    let made = Command::new("mkfifo")
        .arg(d.join("frame_0003.nii"))
        .status();
    assert!(made.is_ok_and(|s| s.success()), "mkfifo");
    std::os::unix::fs::symlink(d.join("frame_0005.nii"), d.join("frame_0004.nii")).unwrap();
    std::os::unix::fs::symlink(d.join("frame_0004.nii"), d.join("frame_0005.nii")).unwrap();
    let listing = list_frames(d).unwrap();
    std::fs::write(d.join("END"), "").unwrap();
    let opts = WatchOptions {
        settle: Duration::from_millis(20),
        retry: Duration::from_millis(300),
        poll: Duration::from_millis(5),
        ..WatchOptions::default()
    };
    let (tx, rx) = crossbeam_channel::unbounded();
    let stop = std::sync::atomic::AtomicBool::new(false);
    let mut notes = Vec::new();
    let end = watch(d, &opts, &tx, &stop, |n| notes.push(n)).unwrap();
    assert_eq!(end, WatchEnd::EndFile);
    let sent: Vec<usize> = rx.try_iter().map(|f| f.index).collect();
    assert_eq!(sent, vec![0, 6]);
    let listed: Vec<usize> = listing.frames.iter().map(|f| f.index).collect();
    assert_eq!(sent, listed);
    let skipped = |notes: &[String]| {
        let mut s: Vec<String> = notes
            .iter()
            .filter(|n| n.starts_with("skipped "))
            .cloned()
            .collect();
        s.sort();
        s
    };
    let watched = skipped(&notes);
    // Each once, though the folder was listed many times.
    assert_eq!(watched.len(), 5, "{notes:?}");
    assert_eq!(watched, skipped(&listing.notes));
    assert!(
        watched[0].ends_with("frame_0001.nii: a directory, not a frame file"),
        "{watched:?}"
    );
    assert!(
        notes
            .iter()
            .any(|n| n.starts_with("numbering gap: frames 1..5 missing")),
        "{notes:?}"
    );
}

/// A 4D file among the 3D frames of a replay: its frame is refused, and
/// stderr says so once, in the record's words ("frame error: ... refused
/// ..."); it also said "4D image with 2 volumes; using the first", which
/// was not what happened.
#[test]
fn replay_says_once_that_a_4d_frame_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("frames");
    write_frames(&input, 3);
    let v = mask(0.0, 2.5);
    std::fs::write(input.join("f1.nii"), four_d(&[v.clone(), v])).unwrap();
    let out = tmp.path().join("out");
    let o = replay(&input, &out, &config_file(tmp.path()), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let recs = records(&out);
    assert_eq!(
        recs.iter().map(|r| r.status).collect::<Vec<_>>(),
        vec![Status::Ok, Status::Error, Status::Ok]
    );
    let why = recs[1].error.clone().unwrap_or_default();
    assert!(
        why.ends_with("f1.nii: a 4D image with 2 volumes inside a sequence of 3D frames: refused (each frame is one volume; replay the 4D file on its own to stream its volumes)"),
        "{why}"
    );
    assert_eq!(err.matches("4D image").count(), 1, "{err}");
    assert!(!err.contains("using the first"), "{err}");
}

/// The watched folder removed after one frame: the stream ends like at END
/// (frame 0 finished, summary, reference and pattern meshes and plots
/// written, a note), and the exit status is non-zero (the run did not end as
/// asked). Before, the listing error ended the process with no outputs.
#[test]
fn a_vanished_watched_folder_ends_the_stream_with_its_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, out, mut child) = spawn_watch(tmp.path(), &[]);
    write_volume(&dir.join("frame_0000.nii"), &mask(0.0, 2.5)).unwrap();
    let start = Instant::now();
    while records_written(&out) < 1 && start.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::fs::remove_dir_all(&dir).unwrap();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(1), "{status:?}");
    let s = summary(&out);
    assert_eq!((s.frames, s.ok), (1, 1));
    assert!(!s.interrupted);
    let notes = s.notes.join("\n");
    assert!(
        notes.contains(&format!(
            "the watched folder {} disappeared after frame 0",
            dir.display()
        )),
        "{notes}"
    );
    for f in [
        "reference.vtk",
        "motion_pattern.vtk",
        "plots/correlation.svg",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
}

/// A file recorded as an error (a writer paused past the 1 s retry) that is
/// completed later is not processed again (its frame has its record), and
/// the summary says so; before, nothing did.
#[test]
fn a_file_completed_after_its_error_record_is_noted() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, out, mut child) = spawn_watch(tmp.path(), &[]);
    let bytes = encode_volume(&mask(0.0, 2.5));
    let path = dir.join("frame_0000.nii");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let start = Instant::now();
    while records_written(&out) < 1 && start.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::fs::write(&path, &bytes).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    std::fs::write(dir.join("END"), "").unwrap();
    assert!(child.wait().unwrap().success());
    let recs = records(&out);
    assert_eq!(recs.len(), 1, "{recs:?}");
    assert_eq!(recs[0].status, Status::Error);
    let notes = summary(&out).notes.join("\n");
    assert!(
        notes.contains(&format!(
            "{}: changed after frame 0 was recorded as an error",
            path.display()
        )) && notes.contains("not processed again"),
        "{notes}"
    );
}

/// No ok frame, no latency: a watch that receives no frame and a replay whose
/// only frame fails report null percentiles (not p50 0.0 ms).
#[test]
fn runs_without_an_ok_frame_report_no_latency() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, out, mut child) = spawn_watch(tmp.path(), &[]);
    std::fs::write(dir.join("END"), "").unwrap();
    assert!(child.wait().unwrap().success());
    let input = tmp.path().join("bad");
    std::fs::create_dir(&input).unwrap();
    std::fs::write(input.join("f0.nii"), b"not a NIfTI file").unwrap();
    let replayed = tmp.path().join("replayed");
    let o = replay(&input, &replayed, &config_file(tmp.path()), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (dir, frames) in [(&out, 0), (&replayed, 1)] {
        let text = std::fs::read_to_string(dir.join("summary.json")).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(
            (v["frames"].as_u64(), v["ok"].as_u64()),
            (Some(frames), Some(0))
        );
        for key in ["latency_ms", "stage_latency_ms", "stage_cpu_ms"] {
            assert!(v[key].is_null(), "{key}: {}", v[key]);
        }
    }
}

/// An empty placeholder file (a frame that never comes) holds the frames
/// after it up for at most a second, not for ever; it gets its error record
/// as they go past it.
#[test]
fn an_empty_placeholder_does_not_stall_watch() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, out, mut child) = spawn_watch(tmp.path(), &[]);
    std::fs::write(dir.join("frame_0000.nii"), b"").unwrap();
    write_volume(&dir.join("frame_0001.nii"), &mask(0.0, 2.5)).unwrap();
    let start = Instant::now();
    while records_written(&out) < 1 && start.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::fs::write(dir.join("END"), "").unwrap();
    assert!(child.wait().unwrap().success());
    let recs = records(&out);
    assert_eq!(recs.iter().map(|r| r.frame).collect::<Vec<_>>(), vec![0, 1]);
    let e = recs[0].error.clone().unwrap_or_default();
    assert!(e.ends_with("frame_0000.nii: empty file (0 bytes)"), "{e}");
}

/// An output path that is a file: the OS error is said once (the error chain
/// repeated it).
#[test]
fn an_unusable_output_path_is_reported_once() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("taken");
    std::fs::write(&file, "").unwrap();
    let o = Command::new(BIN)
        .args(["replay", "fixtures/breath_small", "--out"])
        .arg(&file)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    // Said once, in words (it was the bare "File exists (os error 17)").
    assert_eq!(err.matches("is an existing file").count(), 1, "{err}");
    // The other commands writing a folder say it up front too.
    let f = file.to_str().unwrap();
    let others: [&[&str]; 3] = [
        &["compare", "a", "b", "--out", f],
        &["serve", "--listen", "127.0.0.1:0", "--out", f],
        &["simulate", "--frames", "2", "--out", f],
    ];
    for args in others {
        let o = Command::new(BIN).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("is an existing file"),
            "{args:?}: {err}"
        );
    }
    // A missing input is said to be missing.
    let o = Command::new(BIN)
        .args(["replay", "no_such_dir", "--out"])
        .arg(tmp.path().join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("no_such_dir: does not exist"),
        "{err}"
    );
}

/// Bytes after the volumes a 4D file's header declares (a longer file, or
/// garbage after the gzip stream) are warned about, as the 3D reader does;
/// the declared volumes are all used. Before, nothing was said.
#[test]
fn bytes_after_a_4d_files_volumes_are_warned_about() {
    let tmp = tempfile::tempdir().unwrap();
    let v = mask(0.0, 2.5);
    let mut bytes = four_d(&[v.clone(), v]);
    bytes.extend_from_slice(b"garbage!");
    let file = tmp.path().join("seq.nii");
    std::fs::write(&file, &bytes).unwrap();
    let out = tmp.path().join("out");
    let o = replay(&file, &out, &config_file(tmp.path()), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert_eq!(records(&out).len(), 2);
    let want = format!(
        "{}: 8 byte(s) after the 2 volumes the header declares are ignored",
        file.display()
    );
    assert!(err.contains(&want), "{err}");
    // In the summary too (it was in the log only).
    let notes = summary(&out).notes;
    assert_eq!(notes.iter().filter(|n| **n == want).count(), 1, "{notes:?}");
    // Compressed, with zero padding after the gzip stream as well: both
    // said (the count was lost, only "invalid gzip header" said).
    let mut packed = gz(&bytes);
    packed.extend_from_slice(&[0u8; 300]);
    let file_gz = tmp.path().join("seq.nii.gz");
    std::fs::write(&file_gz, &packed).unwrap();
    let out_gz = tmp.path().join("out_gz");
    let o = replay(&file_gz, &out_gz, &config_file(tmp.path()), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(records(&out_gz).len(), 2);
    let notes = summary(&out_gz).notes;
    assert!(
        notes
            .iter()
            .any(|n| n.contains("8 byte(s) after the 2 volumes")
                && n.contains("after the gzip stream")
                && n.contains("zero padding or other data")),
        "{notes:?}"
    );
    // Volumes that cannot be decoded (a singular sform: srow_x, srow_y and
    // srow_z start with 0, so the first voxel axis is zero): the warning
    // ends the last one's error instead.
    let v = mask(0.0, 2.5);
    let mut bytes = four_d(&[v.clone(), v]);
    for at in [280, 296, 312] {
        bytes[at..at + 4].copy_from_slice(&0f32.to_le_bytes());
    }
    bytes.extend_from_slice(b"garbage!");
    std::fs::write(&file, &bytes).unwrap();
    let o = replay(&file, &out, &config_file(tmp.path()), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recs = records(&out);
    assert!(recs.iter().all(|r| r.status == Status::Error), "{recs:?}");
    let last = recs[1].error.clone().unwrap_or_default();
    assert!(
        last.contains("affine is singular") && last.ends_with(&format!("; also {want}")),
        "{last}"
    );
}

/// `frame` as `.nii.gz` bytes.
fn gz(frame: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(frame).unwrap();
    e.finish().unwrap()
}

/// The reader's warnings about bytes it ignores (zero padding after the gzip
/// stream, two .nii.gz files joined, a .nii longer than its header says)
/// go into summary.json's notes as well as the log, once each, and the
/// frames are used: a user who reads only the outputs learns of them.
/// Before, they were in the log only.
#[test]
fn replay_notes_ignored_bytes_in_the_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("frames");
    std::fs::create_dir(&input).unwrap();
    let frame = |i: usize| encode_volume(&mask(i as f64 / 8.0, 2.5));
    let mut padded = gz(&frame(0));
    padded.extend_from_slice(&[0; 16]);
    std::fs::write(input.join("f0.nii.gz"), padded).unwrap();
    let joined = [gz(&frame(1)), gz(&frame(2))].concat();
    std::fs::write(input.join("f1.nii.gz"), joined).unwrap();
    let mut longer = frame(2);
    longer.extend_from_slice(b"extra");
    std::fs::write(input.join("f2.nii"), longer).unwrap();
    let out = tmp.path().join("out");
    let o = replay(&input, &out, &config_file(tmp.path()), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(records(&out).iter().all(|r| r.status == Status::Ok));
    let notes = summary(&out).notes;
    for want in [
        format!(
            "{}: 16 zero byte(s) of padding after the gzip stream ignored",
            input.join("f0.nii.gz").display()
        ),
        format!(
            "{}: {} byte(s) after the data the header declares are ignored (two files joined?)",
            input.join("f1.nii.gz").display(),
            frame(2).len()
        ),
        format!(
            "{}: 5 byte(s) after the data the header declares are ignored (two files joined?)",
            input.join("f2.nii").display()
        ),
    ] {
        assert_eq!(
            notes.iter().filter(|n| **n == want).count(),
            1,
            "{want}\n{notes:?}"
        );
        assert!(err.contains(&want), "{err}");
    }
}

/// `watch` notes the reader's warning about a frame in the summary too.
#[test]
fn watch_notes_ignored_bytes_in_the_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, out, mut child) = spawn_watch(tmp.path(), &[]);
    let mut padded = gz(&encode_volume(&mask(0.0, 2.5)));
    padded.extend_from_slice(&[0; 3]);
    let path = dir.join("frame_0000.nii.gz");
    std::fs::write(&path, padded).unwrap();
    let start = Instant::now();
    while records_written(&out) < 1 && start.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::fs::write(dir.join("END"), "").unwrap();
    assert!(child.wait().unwrap().success());
    assert_eq!(records(&out)[0].status, Status::Ok);
    let notes = summary(&out).notes;
    let want = format!(
        "{}: 3 zero byte(s) of padding after the gzip stream ignored",
        path.display()
    );
    assert!(notes.contains(&want), "{want}\n{notes:?}");
}

/// `organflow simulate --frames 3 --spacing 2.5 ARGS --out dir/name`.
fn simulate_small(dir: &Path, name: &str, args: &[&str]) -> PathBuf {
    let seq = dir.join(name);
    let o = Command::new(BIN)
        .args(["simulate", "--frames", "3", "--spacing", "2.5"])
        .args(args)
        .arg("--out")
        .arg(&seq)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    seq
}

/// A folder `organflow simulate` wrote states its frame rate in truth.json:
/// replay uses it unless --fps is given (a 4 fps sequence replayed at the
/// default 8 reported 0.500 Hz for 0.250), and notes either way.
#[test]
fn replay_takes_a_simulated_folders_frame_rate_from_its_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = simulate_small(tmp.path(), "seq", &["--fps", "4"]);
    let cfg = config_file(tmp.path());
    let notes = |out: &Path| summary(out).notes;
    let out = tmp.path().join("stated");
    let o = replay_command(&seq, &out, &cfg, &["--save-meshes", "none"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t: Vec<f64> = records(&out).iter().map(|r| r.time_s).collect();
    assert_eq!(t, [0.0, 0.25, 0.5]);
    let n = notes(&out);
    assert!(
        n.iter()
            .any(|n| n.contains("4.0000 frames/s from")
                && n.contains("truth.json (organflow simulate)")),
        "{n:?}"
    );
    // Read for its rate, the truth.json is not noted as skipped.
    assert!(
        !n.iter()
            .any(|n| n.contains("skipped") && n.contains("truth.json")),
        "{n:?}"
    );
    // watch reads it too (a simulated sequence copied into the folder).
    let watched = tmp.path().join("watched");
    std::fs::create_dir(&watched).unwrap();
    for e in std::fs::read_dir(&seq).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), watched.join(e.file_name())).unwrap();
    }
    std::fs::write(watched.join("END"), "").unwrap();
    let out = tmp.path().join("watch_out");
    let o = watch_to_end(&watched, &out, &cfg, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t: Vec<f64> = records(&out).iter().map(|r| r.time_s).collect();
    assert_eq!(t, [0.0, 0.25, 0.5]);
    let n = notes(&out);
    assert!(
        n.iter().any(|n| n.contains("4.0000 frames/s from")),
        "{n:?}"
    );
    assert!(!n.iter().any(|n| n.contains("skipped")), "{n:?}");
    // The rate it states also beats a config's runtime.fps, and says so.
    let fps_cfg = tmp.path().join("fps6.toml");
    std::fs::write(&fps_cfg, format!("{CONFIG}[runtime]\nfps = 6\n")).unwrap();
    let out = tmp.path().join("config_rate");
    let o = replay_command(&seq, &out, &fps_cfg, &["--save-meshes", "none"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(records(&out)[1].time_s, 0.25);
    let n = notes(&out);
    assert!(
        n.iter().any(|n| n.contains("4.0000 frames/s from")
            && n.contains("(the config's runtime.fps 6 is not used)")),
        "{n:?}"
    );
    // The light config sets no rate: nothing to say about it.
    assert!(!notes(&tmp.path().join("stated"))
        .iter()
        .any(|n| n.contains("runtime.fps")));
    // --fps wins, with a note; a truth.json that is not simulate's is ignored.
    let out = tmp.path().join("forced");
    let o = replay_command(&seq, &out, &cfg, &["--fps", "8", "--save-meshes", "none"])
        .output()
        .unwrap();
    assert!(o.status.success());
    assert_eq!(records(&out)[1].time_s, 0.125);
    let n = notes(&out);
    assert!(
        n.iter()
            .any(|n| n.contains("--fps 8 used, but") && n.contains("gives 4.0000 frames/s")),
        "{n:?}"
    );
    // simulate's truth.json with a rate that cannot be one: not used, noted.
    let truth = seq.join("truth.json");
    let mut t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&truth).unwrap()).unwrap();
    t["fps"] = serde_json::json!(0.0);
    std::fs::write(&truth, t.to_string()).unwrap();
    let out = tmp.path().join("bad_rate");
    let o = replay_command(&seq, &out, &cfg, &["--save-meshes", "none"])
        .output()
        .unwrap();
    assert!(o.status.success());
    assert_eq!(records(&out)[1].time_s, 0.125);
    let n = notes(&out);
    assert!(
        n.iter()
            .any(|n| n.contains("fps 0 is not a frame rate") && n.contains("not used")),
        "{n:?}"
    );
    // A frame missing from the folder: its truth.json no longer counts it.
    std::fs::remove_file(seq.join("frame_0002.nii.gz")).unwrap();
    let out = tmp.path().join("partial");
    let o = replay_command(&seq, &out, &cfg, &["--save-meshes", "none"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let n = notes(&out);
    assert!(
        n.iter()
            .any(|n| n.contains("truth.json: n_frames 3 but 2 frames are listed")),
        "{n:?}"
    );
    std::fs::write(&truth, r#"{"fps": 4}"#).unwrap();
    let out = tmp.path().join("other");
    let o = replay_command(&seq, &out, &cfg, &["--save-meshes", "none"])
        .output()
        .unwrap();
    assert!(o.status.success());
    assert_eq!(records(&out)[1].time_s, 0.125);
}

/// Files numbered from 1 (as many converters write them) keep time = number
/// / fps, so the first frame is at 1 / fps, not 0: replay and watch say so.
#[test]
fn a_sequence_numbered_from_one_is_noted() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir(&input).unwrap();
    for i in 1..=3usize {
        write_volume(
            &input.join(format!("img_{i}.nii")),
            &mask(i as f64 / 8.0, 2.5),
        )
        .unwrap();
    }
    let cfg = config_file(tmp.path());
    let out = tmp.path().join("replayed");
    assert!(replay(&input, &out, &cfg, &[]).status.success());
    let want = format!(
        "the first frame, {}, is numbered 1: times are number / fps, so they start at 1 / \
         fps, not 0",
        input.join("img_1.nii").display()
    );
    assert_eq!(records(&out)[0].time_s, 0.25);
    assert!(
        summary(&out).notes.contains(&want),
        "{:?}",
        summary(&out).notes
    );
    std::fs::write(input.join("END"), "").unwrap();
    let out = tmp.path().join("watched");
    let o = watch_to_end(&input, &out, &cfg, &["--fps", "4"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        summary(&out).notes.contains(&want),
        "{:?}",
        summary(&out).notes
    );
}

/// The numbering of the files does not decide whether the reference is at
/// rest: only earlier frames that failed do (a sequence numbered from 1 lost
/// its first breath interval: "not estimable" where the same frames
/// numbered from 0 gave 2 cycles).
#[test]
fn a_sequence_numbered_from_one_keeps_its_first_breath() {
    let tmp = tempfile::tempdir().unwrap();
    let args = ["--breath-hz", "1", "--cycles", "3"];
    let from0 = tmp.path().join("from0");
    let o = Command::new(BIN)
        .args(["simulate", "--spacing", "2.5", "--format", "nii"])
        .args(args)
        .arg("--out")
        .arg(&from0)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let from1 = tmp.path().join("from1");
    std::fs::create_dir(&from1).unwrap();
    let mut n = 0;
    while from0.join(format!("frame_{n:04}.nii")).exists() {
        std::fs::copy(
            from0.join(format!("frame_{n:04}.nii")),
            from1.join(format!("img_{}.nii", n + 1)),
        )
        .unwrap();
        n += 1;
    }
    assert!(n >= 24, "3 breaths of 8 frames: {n}");
    let cfg = config_file(tmp.path());
    let mut figures = Vec::new();
    for input in [&from0, &from1] {
        let out = input.with_extension("out");
        let o = replay(input, &out, &cfg, &[]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let s = summary(&out);
        assert_eq!(s.errors, 0);
        figures.push((s.cycles, s.resp_hz));
    }
    // The closing rest is the last frame (never a confirmed maximum): 2 intervals.
    assert_eq!(figures[0].0, 2, "{figures:?}");
    assert_eq!(figures[0], figures[1], "numbered from 0 / from 1");
}

/// A ball's curvature map is nearly constant, so its c(t) correlates noise:
/// the summary says so (an outside check read a curvature depth of 1.245 on
/// a noise-free ball sequence, with no warning).
#[test]
fn a_nearly_constant_reference_map_is_noted() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = simulate_small(tmp.path(), "ball", &["--shape", "ball"]);
    let out = tmp.path().join("out");
    assert!(replay(&seq, &out, &config_file(tmp.path()), &[])
        .status
        .success());
    let notes = summary(&out).notes;
    assert!(
        notes.iter().any(|n| n.starts_with(
            "curvature: the reference map is nearly constant \
                                            (coefficient of variation"
        ) && n.contains("measure noise more than a change of shape")),
        "{notes:?}"
    );
}

/// A simulate truth.json that appears after `watch` started comes too late
/// to set the frame times: the summary says its rate is not used (it had
/// said "skipped ...: not a NIfTI file", and the times were silently at 8
/// frames/s for a 4 fps sequence).
#[test]
fn watch_names_a_truth_json_that_came_too_late() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = simulate_small(tmp.path(), "seq", &["--fps", "4"]);
    let (dir, out, mut child) = spawn_watch(tmp.path(), &[]);
    std::thread::sleep(Duration::from_millis(300));
    std::fs::copy(seq.join("truth.json"), dir.join("truth.json")).unwrap();
    for i in 0..3 {
        let name = format!("frame_{i:04}.nii.gz");
        std::fs::copy(seq.join(&name), dir.join(format!(".{name}"))).unwrap();
        std::fs::rename(dir.join(format!(".{name}")), dir.join(&name)).unwrap();
    }
    std::fs::write(dir.join("END"), "").unwrap();
    assert!(child.wait().unwrap().success());
    assert_eq!(records(&out)[1].time_s, 0.125);
    let notes = summary(&out).notes;
    let want = format!(
        "{}: appeared after watch started; its rate (4 frames/s) is not used, times are at 8 \
         frames/s (write it before starting, or give --fps)",
        dir.join("truth.json").display()
    );
    assert!(notes.contains(&want), "{notes:?}");
    assert!(!notes.iter().any(|n| n.contains("skipped")), "{notes:?}");
}

/// A 5D file (dim[5] = 2: two values per voxel) is refused, replayed on its
/// own (a clear failure, as for other refused 4D headers) or as a frame of
/// a folder (its error record); before, its dim[5] entries streamed as time
/// frames.
#[test]
fn replay_refuses_a_5d_file() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config_file(tmp.path());
    let m = mask(0.0, 2.5);
    let mut bytes = four_d(&[m.clone(), m]);
    bytes[40..42].copy_from_slice(&5i16.to_le_bytes());
    bytes[48..50].copy_from_slice(&1i16.to_le_bytes());
    bytes[50..52].copy_from_slice(&2i16.to_le_bytes());
    let want = "vec.nii: dim[5] = 2: several values per voxel (NIfTI's dim[5..7]: vectors, \
                tensors), not a mask";
    let file = tmp.path().join("vec.nii");
    std::fs::write(&file, &bytes).unwrap();
    let o = replay(&file, &tmp.path().join("alone"), &cfg, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains(want), "{err}");
    let dir = tmp.path().join("frames");
    write_frames(&dir, 2);
    std::fs::write(dir.join("vec.nii"), &bytes).unwrap();
    let out = tmp.path().join("out");
    assert!(replay(&dir, &out, &cfg, &[]).status.success());
    let e = records(&out)
        .iter()
        .find_map(|r| r.error.clone())
        .unwrap_or_default();
    assert!(e.ends_with(want), "{e}");
}

/// A 4D file's header warning (a vox_offset that is no number) reaches the
/// summary's notes, once for all its volumes.
#[test]
fn a_4d_files_header_warning_is_noted_once() {
    let tmp = tempfile::tempdir().unwrap();
    let vols: Vec<Mask> = (0..3).map(|i| mask(i as f64 / 8.0, 2.5)).collect();
    let mut bytes = four_d(&vols);
    bytes[108..112].copy_from_slice(&f32::NAN.to_le_bytes());
    let file = tmp.path().join("nan.nii");
    std::fs::write(&file, &bytes).unwrap();
    let out = tmp.path().join("out");
    let o = replay(&file, &out, &config_file(tmp.path()), &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(records(&out).len(), 3);
    let want = "nan.nii: vox_offset NaN is not a byte offset; reading the data from byte 352";
    let notes = summary(&out).notes;
    assert_eq!(
        notes.iter().filter(|n| n.ends_with(want)).count(),
        1,
        "{notes:?}"
    );
}

/// An empty frame file gets an error record saying so: in replay (".gz but
/// not gzip-compressed" before), and in watch, whether a later frame goes
/// past it or the watch ends with it still empty (no record at all before,
/// only a numbering gap note).
#[test]
fn empty_frame_files_get_their_records() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config_file(tmp.path());
    let dir = tmp.path().join("frames");
    std::fs::create_dir(&dir).unwrap();
    for i in [0usize, 2] {
        write_volume(
            &dir.join(format!("frame_{i:04}.nii.gz")),
            &mask(i as f64 / 8.0, 2.5),
        )
        .unwrap();
    }
    std::fs::write(dir.join("frame_0001.nii.gz"), b"").unwrap();
    std::fs::write(dir.join("frame_0003.nii"), b"").unwrap();
    let check = |out: &Path| {
        let recs = records(out);
        let got: Vec<(usize, Option<String>)> =
            recs.iter().map(|r| (r.frame, r.error.clone())).collect();
        let empty = |name: &str| {
            Some(format!(
                "{}: empty file (0 bytes)",
                dir.join(name).display()
            ))
        };
        assert_eq!(
            got,
            vec![
                (0, None),
                (1, empty("frame_0001.nii.gz")),
                (2, None),
                (3, empty("frame_0003.nii")),
            ]
        );
        let notes = summary(out).notes.join("\n");
        assert!(!notes.contains("numbering gap"), "{notes}");
    };
    let out = tmp.path().join("replayed");
    assert!(replay(&dir, &out, &cfg, &[]).status.success());
    check(&out);
    let out = tmp.path().join("watched");
    let o = watch_to_end(&dir, &out, &cfg, &["--fps", "4", "--idle-timeout", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check(&out);
}
