//! `organflow serve` end to end with the real pipeline: a Rust MRD client
//! streams a simulated sequence to the binary and the replies must equal
//! `organflow replay`'s records for NIfTI files of the same frames.

mod serve_common;

use organflow::protocol::{mrd_from_volume, DataType, ImageHeader, Message};
use organflow::simulate::{SimConfig, Simulator};
use organflow::volume::write_volume;
use organflow::volume::Mask;
use serve_common::{texts, Client};
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_organflow");
const FRAMES: usize = 4;

/// Light stages (as tests/stream_cli.rs) so each run takes seconds: the
/// protocol's agreement with replay is under test, not the stages.
const CONFIG: &str = "[mesh]\nvertices = 100\n[track]\ntimepoints = 5\nmax_iter = 8\n";

fn config_file(dir: &Path) -> String {
    let p = dir.join("light.toml");
    std::fs::write(&p, CONFIG).unwrap();
    p.to_str().unwrap().to_string()
}

/// `organflow serve` on a free loopback port; killed on drop.
struct ServeProcess {
    child: Child,
    addr: SocketAddr,
}

impl ServeProcess {
    fn start(out: &Path, extra: &[&str]) -> ServeProcess {
        let mut child = Command::new(BIN)
            .args(["serve", "--listen", "127.0.0.1:0", "--out"])
            .arg(out)
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let addr = line
            .trim()
            .rsplit(' ')
            .next()
            .and_then(|a| a.parse().ok())
            .unwrap_or_else(|| panic!("no address in {line:?}"));
        ServeProcess { child, addr }
    }
}

impl Drop for ServeProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A short simulated bladder sequence (2 mm voxels keep the pipeline quick).
fn sequence() -> Vec<Mask> {
    sequence_at(2.0)
}

fn sequence_at(spacing_mm: f64) -> Vec<Mask> {
    let sim = Simulator::new(SimConfig {
        frames: Some(FRAMES),
        spacing: [spacing_mm; 3],
        ..SimConfig::default()
    })
    .unwrap();
    (0..FRAMES).map(|i| sim.frame(i).unwrap()).collect()
}

fn lines(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect()
}

/// A record without its timing fields (which differ from run to run).
fn untimed(line: &str) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_str(line).unwrap();
    let o = v.as_object_mut().unwrap();
    o.remove("latency_ms");
    o.remove("stage_ms");
    // Replay's records name their file; MRD frames have none.
    o.remove("source");
    v
}

#[test]
fn replies_equal_replay_records_for_the_same_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let frames_dir = tmp.path().join("frames");
    std::fs::create_dir_all(&frames_dir).unwrap();
    let masks = sequence();
    for (i, m) in masks.iter().enumerate() {
        write_volume(&frames_dir.join(format!("frame_{i:04}.nii")), m).unwrap();
    }
    let cfg = config_file(tmp.path());
    let replay_out = tmp.path().join("replay");
    let st = Command::new(BIN)
        .args(["replay"])
        .arg(&frames_dir)
        .arg("--out")
        .arg(&replay_out)
        .args(["--fps", "8", "--save-meshes", "none", "--config", &cfg])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());

    let serve_out = tmp.path().join("serve");
    let server = ServeProcess::start(
        &serve_out,
        &["--fps", "8", "--save-meshes", "none", "--config", &cfg],
    );
    let mut c = Client::connect(server.addr);
    c.send(&Message::ConfigFile("organflow".into()));
    for m in &masks {
        // No time stamps: times are index / fps, as replay's.
        let img = mrd_from_volume(m, DataType::UShort, ImageHeader::default()).unwrap();
        c.send(&Message::Image(img));
    }
    c.send(&Message::Close);
    let replies = c.replies();
    let (info, other, closed) = texts(&replies);
    assert!(closed, "{replies:?}");
    assert_eq!(info.len(), FRAMES);

    let session = serve_out.join("session_0001");
    // The INFO lines are the session's frames.ndjson lines, byte for byte.
    assert_eq!(info, lines(&session.join("frames.ndjson")));
    // ... and replay's records for the same frames, timings aside.
    let replayed = lines(&replay_out.join("frames.ndjson"));
    assert_eq!(replayed.len(), FRAMES);
    for (s, r) in info.iter().zip(&replayed) {
        assert_eq!(untimed(s), untimed(r));
    }
    // The summary reply is summary.json; its non-timing figures are replay's.
    assert_eq!(other.len(), 1, "{other:?}");
    let summary: serde_json::Value = serde_json::from_str(&other[0]).unwrap();
    let on_disk: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(session.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary, on_disk);
    let replay_summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(replay_out.join("summary.json")).unwrap())
            .unwrap();
    for key in [
        "frames",
        "ok",
        "errors",
        "resp_hz",
        "depth",
        "error_ratio",
        "reference_frame",
    ] {
        assert_eq!(summary[key], replay_summary[key], "{key}");
    }
    for f in ["reference.vtk", "motion_pattern.vtk"] {
        assert!(session.join(f).is_file(), "{f}");
    }
}

#[test]
fn a_silent_client_gets_an_error_record_and_the_summary() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config_file(tmp.path());
    let out = tmp.path().join("out");
    let server = ServeProcess::start(
        &out,
        &[
            "--read-timeout-s",
            "0.3",
            "--save-meshes",
            "none",
            "--config",
            &cfg,
        ],
    );
    let mut c = Client::connect(server.addr);
    let masks = sequence();
    let img = mrd_from_volume(&masks[0], DataType::UShort, ImageHeader::default()).unwrap();
    c.send(&Message::Image(img));
    let (info, other, closed) = texts(&c.replies());
    assert!(closed);
    assert_eq!(info.len(), 2);
    let last: serde_json::Value = serde_json::from_str(&info[1]).unwrap();
    assert_eq!(last["status"], "error");
    assert!(
        last["error"].as_str().unwrap().contains("read timeout"),
        "{last}"
    );
    assert!(other[0].starts_with("ERROR read timeout"));
    let summary: serde_json::Value = serde_json::from_str(&other[1]).unwrap();
    assert_eq!(summary["frames"], 2);
    assert_eq!(summary["errors"], 1);
    // Still serving: a second, well-behaved session.
    let mut c = Client::connect(server.addr);
    let img = mrd_from_volume(&masks[1], DataType::UShort, ImageHeader::default()).unwrap();
    c.send(&Message::Image(img));
    c.send(&Message::Close);
    let (info, _, closed) = texts(&c.replies());
    assert!(closed && info.len() == 1);
    assert!(out.join("session_0002/frames.ndjson").is_file());
}

/// Measurement, not a check (timings are load-dependent): per frame, the
/// client's send-to-INFO round trip minus the pipeline's own latency_ms, i.e.
/// what the protocol adds (transfer, decode before arrival stamp, reply).
/// Run: `cargo test --release --test serve_pipeline -- --ignored --nocapture`.
#[test]
#[ignore]
fn loopback_overhead_over_the_pipeline() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config_file(tmp.path());
    let out = tmp.path().join("out");
    let server = ServeProcess::start(&out, &["--save-meshes", "none", "--config", &cfg]);
    let masks: Vec<Mask> = [2.0, 1.0].into_iter().flat_map(sequence_at).collect();
    let mut c = Client::connect(server.addr);
    let mut reader = BufReader::new(c.stream.try_clone().unwrap());
    let limits = organflow::protocol::Limits::default();
    let mut added = Vec::new();
    for m in &masks {
        let img = mrd_from_volume(m, DataType::UShort, ImageHeader::default()).unwrap();
        let t = std::time::Instant::now();
        c.send(&Message::Image(img));
        let Some(Message::Text(reply)) =
            organflow::protocol::read_message(&mut reader, &limits).unwrap()
        else {
            panic!("no INFO reply");
        };
        let round_ms = t.elapsed().as_secs_f64() * 1e3;
        let rec: serde_json::Value =
            serde_json::from_str(reply.strip_prefix("INFO ").unwrap()).unwrap();
        let pipeline_ms = rec["latency_ms"].as_f64().unwrap();
        eprintln!(
            "grid {:?}: round trip {round_ms:.2} ms, pipeline {pipeline_ms:.2} ms, added {:.2} ms",
            m.grid.dims,
            round_ms - pipeline_ms
        );
        added.push(round_ms - pipeline_ms);
    }
    added.sort_by(f64::total_cmp);
    eprintln!(
        "added latency median {:.2} ms, max {:.2} ms",
        added[added.len() / 2],
        added[added.len() - 1]
    );
    c.send(&Message::Close);
}
