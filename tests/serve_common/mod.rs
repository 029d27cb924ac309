//! Shared pieces of the serve tests: an in-process server on 127.0.0.1:0, a
//! blocking MRD test client with bounded reads, and a recording frame consumer.
#![allow(dead_code)]

use crossbeam_channel::{unbounded, Receiver, Sender};
use nalgebra::{Matrix4, Rotation3, Vector3};
use organflow::protocol::{
    read_message, write_message, FrameConsumer, Limits, Message, Server, ServerConfig,
    SessionConfig, SessionFrame,
};
use organflow::simulate::shapes::{grid_around, rasterize, Shape};
use organflow::volume::{Grid, Mask};
use organflow::Vec3;
use serde::Serialize;
use std::io::{BufReader, Write};
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// The frames one session's consumer saw.
pub type Frames = Arc<Mutex<Vec<SessionFrame>>>;

/// The record the fake consumer makes of a frame: enough to check the decoding.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FakeRecord {
    pub index: usize,
    pub time_s: f64,
    pub voxels_set: Option<usize>,
    pub error: Option<String>,
}

/// Records each frame at once (no processing) and keeps the frames for the test.
pub struct FakeConsumer {
    tx: Sender<FakeRecord>,
    rx: Receiver<FakeRecord>,
    seen: Arc<Mutex<Vec<SessionFrame>>>,
    /// Keep frames for the test (off in the benchmark: no growth per frame).
    keep: bool,
    pushed: usize,
    errors: usize,
    interrupted: bool,
    notes: Vec<String>,
}

impl FrameConsumer for FakeConsumer {
    type Record = FakeRecord;
    type Summary = serde_json::Value;
    fn records(&self) -> Receiver<FakeRecord> {
        self.rx.clone()
    }
    fn push(&mut self, frame: SessionFrame) -> Result<(), String> {
        let rec = FakeRecord {
            index: frame.index,
            time_s: frame.time_s,
            voxels_set: frame
                .payload
                .as_ref()
                .ok()
                .map(|im| im.volume.data.iter().filter(|&&v| v > 0.5).count()),
            error: frame.payload.as_ref().err().cloned(),
        };
        if let Ok(im) = &frame.payload {
            // Test hook: a first voxel of 99 makes this consumer panic.
            assert!(im.volume.data[[0, 0, 0]] != 99.0, "fake consumer panic");
        }
        self.pushed += 1;
        self.errors += frame.payload.is_err() as usize;
        if self.keep {
            self.seen.lock().unwrap().push(frame);
        }
        self.tx.send(rec).map_err(|e| e.to_string())
    }
    fn finish(self) -> Result<serde_json::Value, String> {
        Ok(serde_json::json!({
            "frames": self.pushed,
            "errors": self.errors,
            "interrupted": self.interrupted,
            "notes": self.notes,
        }))
    }
    fn interrupted(&mut self) {
        self.interrupted = true;
    }
    fn note(&mut self, note: String) {
        self.notes.push(note);
    }
}

/// A server running in a background thread, stopped and joined on drop.
pub struct TestServer {
    pub addr: SocketAddr,
    pub out: tempfile::TempDir,
    /// Frames of every session, in session-creation order.
    pub sessions: Arc<Mutex<Vec<Frames>>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl TestServer {
    pub fn start(max_sessions: usize, read_timeout: Duration) -> TestServer {
        Self::start_with(max_sessions, read_timeout, true)
    }

    /// As `start`; `keep_frames = false` makes the consumer forget frames.
    pub fn start_with(max_sessions: usize, read_timeout: Duration, keep: bool) -> TestServer {
        let out = tempfile::tempdir().unwrap();
        let cfg = ServerConfig {
            out_dir: out.path().to_path_buf(),
            max_sessions,
            session: SessionConfig {
                fps: 8.0,
                limits: Limits::default(),
                read_timeout,
            },
        };
        let server = Server::bind("127.0.0.1:0", cfg).unwrap();
        let addr = server.local_addr().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let sessions: Arc<Mutex<Vec<Frames>>> = Default::default();
        let thread = {
            let (stop, sessions) = (stop.clone(), sessions.clone());
            std::thread::spawn(move || {
                let make = |_dir: &Path| {
                    let (tx, rx) = unbounded();
                    let seen = Arc::new(Mutex::new(Vec::new()));
                    sessions.lock().unwrap().push(seen.clone());
                    Ok(FakeConsumer {
                        tx,
                        rx,
                        seen,
                        keep,
                        pushed: 0,
                        errors: 0,
                        interrupted: false,
                        notes: Vec::new(),
                    })
                };
                server.run(make, &stop).unwrap();
            })
        };
        TestServer {
            addr,
            out,
            sessions,
            stop,
            thread: Some(thread),
        }
    }

    /// Frames the consumer of session `n` (0-based) saw, waiting up to 5 s for it to exist.
    pub fn frames_of(&self, n: usize) -> Vec<SessionFrame> {
        for _ in 0..500 {
            if let Some(s) = self.sessions.lock().unwrap().get(n) {
                return s.lock().unwrap().clone();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        panic!("session {n} never started");
    }

    /// Asks the server to stop (running sessions are ended); `drop` joins it.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Release);
    }

    pub fn session_count(&self) -> usize {
        self.sessions.lock().unwrap().len()
    }

    pub fn out_path(&self) -> PathBuf {
        self.out.path().to_path_buf()
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A blocking MRD client; every read gives up after 60 s so a test cannot hang
/// (the real pipeline on a loaded 2-core machine can take seconds per frame).
pub struct Client {
    pub stream: TcpStream,
}

impl Client {
    pub fn connect(addr: SocketAddr) -> Client {
        let stream = TcpStream::connect(addr).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(60)))
            .unwrap();
        stream.set_nodelay(true).unwrap();
        Client { stream }
    }

    pub fn send(&mut self, msg: &Message) {
        write_message(&mut self.stream, msg).unwrap();
    }

    pub fn send_raw(&mut self, bytes: &[u8]) {
        // The server may already have hung up on a malformed stream.
        let _ = self.stream.write_all(bytes);
    }

    /// Half-closes: the server sees end of stream but can still reply.
    pub fn finish_sending(&mut self) {
        let _ = self.stream.shutdown(Shutdown::Write);
    }

    /// Reads exactly `n` replies (whatever they are).
    pub fn read_n(&mut self, n: usize) -> Vec<Message> {
        let limits = Limits::default();
        let mut r = BufReader::with_capacity(1, &self.stream);
        (0..n)
            .map_while(|_| read_message(&mut r, &limits).unwrap())
            .collect()
    }

    /// Reads replies up to and including CLOSE (or the end of the stream).
    pub fn replies(&mut self) -> Vec<Message> {
        let limits = Limits::default();
        let mut r = BufReader::new(&self.stream);
        let mut out = Vec::new();
        for _ in 0..100_000 {
            match read_message(&mut r, &limits).unwrap() {
                Some(Message::Close) => {
                    out.push(Message::Close);
                    break;
                }
                Some(m) => out.push(m),
                None => break,
            }
        }
        out
    }
}

/// Texts of the replies, split into (INFO payloads, other texts), and whether CLOSE came last.
pub fn texts(replies: &[Message]) -> (Vec<String>, Vec<String>, bool) {
    let mut info = Vec::new();
    let mut other = Vec::new();
    for m in replies {
        if let Message::Text(t) = m {
            match t.strip_prefix("INFO ") {
                Some(rest) => info.push(rest.to_string()),
                None => other.push(t.clone()),
            }
        }
    }
    (info, other, replies.last() == Some(&Message::Close))
}

/// Frame rate of the simulated sequences.
pub const FPS: f64 = 8.0;

/// An oblique grid (rotated 30 deg about z, 20 deg about x, about its centre)
/// around a 12 mm ball, with anisotropic spacing.
pub fn oblique_grid(centre: Vec3) -> Grid {
    let shape = Shape::Ball { radius: 12.0 };
    let g = grid_around(&shape, centre, [1.5, 1.25, 2.0], 4.0);
    let rot = Rotation3::from_axis_angle(&Vector3::x_axis(), 20f64.to_radians())
        * Rotation3::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians());
    let mid = Vec3::new(
        (g.dims[0] - 1) as f64 / 2.0,
        (g.dims[1] - 1) as f64 / 2.0,
        (g.dims[2] - 1) as f64 / 2.0,
    );
    let c = g.to_world(mid);
    let lin = rot.matrix() * g.affine.fixed_view::<3, 3>(0, 0);
    let mut affine = Matrix4::identity();
    affine.fixed_view_mut::<3, 3>(0, 0).copy_from(&lin);
    affine
        .fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&(c - lin * mid));
    Grid {
        dims: g.dims,
        affine,
    }
}

/// Frame `i` of a breathing ball: the centre moves 3 mm along z at 0.25 Hz.
pub fn frame_mask(i: usize) -> Mask {
    let t = i as f64 / FPS;
    let centre = Vec3::new(
        0.5,
        -0.3,
        3.0 * (2.0 * std::f64::consts::PI * 0.25 * t).sin(),
    );
    let grid = oblique_grid(Vec3::new(0.5, -0.3, 0.0));
    rasterize(&grid, |p| (p - centre).norm() <= 12.0)
}
