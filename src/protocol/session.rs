//! One MRD session: read messages from a TCP connection, turn each 3D image into
//! a frame for a [`FrameConsumer`], reply each frame record as an MRD TEXT
//! (`"INFO " + JSON`), and after the client's CLOSE (or an error) reply the
//! summary JSON and CLOSE.

use super::image::{image_from_mrd, unsupported_reason, TICK_S};
use super::message::{read_message, write_message, Limits, Message};
use super::ProtocolError;
use crate::volume::Image;
use crossbeam_channel::{Receiver, RecvTimeoutError};
use serde::Serialize;
use std::io::{BufReader, Write};
use std::net::{Shutdown, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One decoded frame handed to the consumer (`payload` is `Err` for a frame
/// that could not be decoded; the consumer records it as an error record).
#[derive(Debug, Clone)]
pub struct SessionFrame {
    /// 0-based position in the session.
    pub index: usize,
    /// Frame time, seconds (see [`SessionConfig::fps`]).
    pub time_s: f64,
    /// The image, or why there is none.
    pub payload: Result<Image, String>,
    /// When the whole message had arrived (latency is measured from here).
    pub received: Instant,
}

/// What processes a session's frames: the streaming pipeline in `organflow
/// serve`. Records come back on [`FrameConsumer::records`] in frame order.
pub trait FrameConsumer: Send {
    /// One frame's result (a frames.ndjson line).
    type Record: Serialize + Send + 'static;
    /// The end-of-session summary (summary.json).
    type Summary: Serialize;
    /// The stream of records, one per pushed frame, in frame order.
    fn records(&self) -> Receiver<Self::Record>;
    /// Hands a frame over (may block while the consumer is busy).
    fn push(&mut self, frame: SessionFrame) -> Result<(), String>;
    /// Processes what is pending and returns the summary.
    fn finish(self) -> Result<Self::Summary, String>;
    /// Records a remark on the input for the summary (default: ignored).
    fn note(&mut self, _note: String) {}
    /// The session was cut short by the server's shutdown (default: ignored).
    fn interrupted(&mut self) {}
}

/// Settings of a session.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    /// Frame rate used for the time of frames without an acquisition time stamp.
    pub fps: f64,
    /// Bounds on lengths read from the stream.
    pub limits: Limits,
    /// Longest silence of the client before the session ends.
    pub read_timeout: Duration,
}

impl Default for SessionConfig {
    /// 8 fps, default limits, 60 s read timeout.
    fn default() -> Self {
        SessionConfig {
            fps: 8.0,
            limits: Limits::default(),
            read_timeout: Duration::from_secs(60),
        }
    }
}

/// How a session went (for logs and tests).
#[derive(Debug, Clone, PartialEq)]
pub struct SessionReport {
    /// Frames pushed to the consumer, including the error frame if any.
    pub frames: usize,
    /// Why the session ended early, if it did.
    pub error: Option<String>,
    /// The summary JSON sent to the client (None if the consumer failed).
    pub summary_json: Option<String>,
}

/// Frame times: `acquisition_time_stamp * 2.5 ms` when non-zero, shifted so the
/// first stamped frame keeps its `index / fps`; otherwise `index / fps`.
/// Stamps are read as a wrapping u32 counter (a scan may cross its wrap, or
/// a time-of-day counter midnight). A stamp that goes backwards gives the
/// previous time plus one frame interval; later stamps keep counting from
/// the last stamp that went forward, and times never decrease.
struct FrameClock {
    fps: f64,
    /// The last stamp that went forward, and its time.
    last: Option<(u32, f64)>,
    /// The previous frame's time.
    prev: f64,
    /// Stamped frames so far.
    stamped: usize,
    /// (index, time) of the first and of the last stamped frame.
    stamped_span: Option<((usize, f64), (usize, f64))>,
}

impl FrameClock {
    fn new(fps: f64) -> FrameClock {
        FrameClock {
            fps,
            last: None,
            prev: f64::NEG_INFINITY,
            stamped: 0,
            stamped_span: None,
        }
    }

    /// The rate the stamps gave, for the summary (the configured fps only
    /// times unstamped frames, so it alone would misreport a stamped session).
    fn stamped_note(&self) -> Option<String> {
        let ((i0, t0), (i1, t1)) = self.stamped_span?;
        let n = self.stamped;
        (t1 > t0).then(|| {
            format!(
                "frame times from acquisition_time_stamp: {n} stamped frames at {:.3} frames/s \
                 (first to last; fps {} only times frames without a stamp)",
                (i1 - i0) as f64 / (t1 - t0),
                crate::bounds::show(self.fps)
            )
        })
    }

    fn time(&mut self, index: usize, stamp: u32) -> f64 {
        let nominal = index as f64 / self.fps;
        let t = if stamp == 0 {
            nominal
        } else {
            match self.last {
                None => {
                    self.last = Some((stamp, nominal));
                    nominal
                }
                Some((s, t)) => match stamp.wrapping_sub(s) {
                    d if d < 1 << 31 => {
                        let t = t + d as f64 * TICK_S;
                        self.last = Some((stamp, t));
                        t.max(self.prev)
                    }
                    _ => self.prev + 1.0 / self.fps,
                },
            }
        };
        self.prev = t;
        if stamp != 0 {
            let now = (index, t);
            self.stamped += 1;
            self.stamped_span = Some((self.stamped_span.map_or(now, |(first, _)| first), now));
        }
        t
    }
}

fn send_text(w: &mut impl Write, text: String) -> std::io::Result<()> {
    write_message(w, &Message::Text(text))?;
    w.flush()
}

/// Forwards records to the client until the consumer has finished (`done`) and
/// no record is pending; keeps draining after a write failure so the consumer
/// never blocks on a gone client. Returns the stream and the number of
/// records that could not be sent (0: the client is still there).
fn forward_records<R: Serialize>(
    records: Receiver<R>,
    mut out: TcpStream,
    done: Arc<AtomicBool>,
) -> (TcpStream, usize) {
    let mut undelivered = 0;
    let mut forward = |r: R, undelivered: &mut usize| {
        if *undelivered == 0 {
            let line =
                serde_json::to_string(&r).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"));
            if send_text(&mut out, format!("INFO {line}")).is_ok() {
                return;
            }
        }
        *undelivered += 1;
    };
    loop {
        match records.recv_timeout(Duration::from_millis(20)) {
            Ok(r) => forward(r, &mut undelivered),
            Err(RecvTimeoutError::Timeout) if done.load(Ordering::Acquire) => {
                while let Ok(r) = records.try_recv() {
                    forward(r, &mut undelivered);
                }
                break;
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
    }
    (out, undelivered)
}

/// Longest silence of a client whose stream was refused before the server's
/// CLOSE goes out anyway (a client that waits for it after its last message).
const REST_SILENCE: Duration = Duration::from_secs(2);

/// Reads and drops the messages of `stream` (through `reader`) until the
/// client's CLOSE, the end of its stream, a read error, or `REST_SILENCE`
/// (the read timeout if shorter) without a byte; returns the images
/// dropped. A client that is told its stream is refused may still be
/// sending (python-ismrmrd-server's client sends its whole file before it
/// reads): replying CLOSE before its own CLOSE makes its reader shut the
/// socket under its sender (a broken pipe). Every allocation stays within
/// the limits, as in a session.
pub(crate) fn drain_until_close(
    stream: &TcpStream,
    reader: &mut impl std::io::Read,
    cfg: &SessionConfig,
) -> usize {
    let silence = REST_SILENCE.min(cfg.read_timeout);
    let _ = stream.set_read_timeout(Some(silence.max(Duration::from_millis(1))));
    let mut images = 0;
    loop {
        match read_message(reader, &cfg.limits) {
            Ok(Some(Message::Close)) | Ok(None) | Err(_) => return images,
            Ok(Some(Message::Image(_))) => images += 1,
            Ok(Some(_)) => {}
        }
    }
}

/// Reads messages until CLOSE or an error; returns (frames pushed, error,
/// and the reader when the rest of the stream is to be read to the
/// client's CLOSE: after a refused image, whose framing is intact).
fn read_frames<'s, C: FrameConsumer>(
    stream: &'s TcpStream,
    consumer: &mut C,
    cfg: &SessionConfig,
    shutdown: &AtomicBool,
) -> (usize, Option<String>, Option<BufReader<&'s TcpStream>>) {
    let mut reader = BufReader::with_capacity(1 << 16, stream);
    let mut clock = FrameClock::new(cfg.fps);
    let mut index = 0;
    // Set after a refused image: the rest of the stream is read to CLOSE.
    let mut read_rest = false;
    let error = loop {
        let msg = read_message(&mut reader, &cfg.limits);
        let received = Instant::now();
        if msg.is_err() || matches!(msg, Ok(None)) {
            // The server shut this socket's reads down: say so rather than "truncated".
            if shutdown.load(Ordering::Acquire) {
                break Some("server shutting down".to_string());
            }
        }
        let msg = match msg {
            Ok(Some(m)) => m,
            Ok(None) => break Some("client disconnected without CLOSE".to_string()),
            Err(ProtocolError::Timeout { what }) => {
                break Some(format!(
                    "read timeout: nothing received for {:.1} s while waiting for {what}",
                    cfg.read_timeout.as_secs_f64()
                ))
            }
            Err(e) => break Some(e.to_string()),
        };
        match msg {
            Message::Close => break None,
            Message::Image(img) => {
                // A stream of complex, multi-channel or 2D images will not turn
                // into masks later: refuse it with the reason and end the session.
                if let Some(reason) = unsupported_reason(&img.header) {
                    // The framing is intact: the replies go out now and the
                    // rest of the stream is read to the client's CLOSE
                    // (`run_session`, `drain_until_close`).
                    consumer.note(
                        "what the client sent after the refused image was read to its CLOSE, \
                         not processed"
                            .into(),
                    );
                    read_rest = true;
                    break Some(format!("image {index}: {reason}"));
                }
                let time_s = clock.time(index, img.header.acquisition_time_stamp);
                let payload = image_from_mrd(&img).map_err(|e| format!("image {index}: {e}"));
                if let Err(e) = consumer.push(SessionFrame {
                    index,
                    time_s,
                    payload,
                    received,
                }) {
                    return (index, Some(format!("frame consumer failed: {e}")), None);
                }
                index += 1;
            }
            // The pipeline's configuration is the server's (--config).
            Message::ConfigFile(name) => {
                consumer.note(format!("client CONFIG_FILE {name:?} ignored"))
            }
            Message::ConfigText(t) => {
                consumer.note(format!("client CONFIG_TEXT ({} bytes) ignored", t.len()))
            }
            Message::MetadataXml(t) => tracing::debug!("XML header of {} bytes", t.len()),
            Message::Text(t) => tracing::info!("client says: {t}"),
            Message::Acquisition { bytes } | Message::Waveform { bytes } => {
                tracing::debug!("skipped a {bytes}-byte raw message")
            }
        }
    };
    if let Some(reason) = &error {
        let time_s = clock.time(index, 0);
        let frame = SessionFrame {
            index,
            time_s,
            payload: Err(reason.clone()),
            received: Instant::now(),
        };
        if consumer.push(frame).is_ok() {
            index += 1;
        }
    }
    if let Some(note) = clock.stamped_note() {
        consumer.note(note);
    }
    (index, error, read_rest.then_some(reader))
}

/// Runs one session on an accepted connection until CLOSE, an error or the
/// read timeout; never panics on input. The reply sequence is: `INFO <record>`
/// per frame, `ERROR <reason>` if the session ended early, the summary JSON,
/// CLOSE. When `shutdown` is set and the socket's reads are shut down, the
/// session ends with the reason "server shutting down".
pub fn run_session<C: FrameConsumer>(
    stream: TcpStream,
    mut consumer: C,
    cfg: &SessionConfig,
    shutdown: &AtomicBool,
) -> SessionReport {
    // Small replies must not wait for Nagle's algorithm (per-frame latency).
    let _ = stream.set_nodelay(true);
    let setup = stream
        .set_read_timeout(Some(cfg.read_timeout.max(Duration::from_millis(1))))
        .and_then(|_| stream.try_clone());
    let out = match setup {
        Ok(out) => out,
        Err(e) => {
            let error = Some(format!("connection error: {e}"));
            let summary_json = consumer
                .finish()
                .ok()
                .and_then(|s| serde_json::to_string(&s).ok());
            return SessionReport {
                frames: 0,
                error,
                summary_json,
            };
        }
    };
    let done = Arc::new(AtomicBool::new(false));
    let records = consumer.records();
    let writer = {
        let done = done.clone();
        std::thread::spawn(move || forward_records(records, out, done))
    };
    let (frames, error, rest) = read_frames(&stream, &mut consumer, cfg, shutdown);
    if shutdown.load(Ordering::Acquire) && error.is_some() {
        consumer.interrupted();
    }
    let summary = consumer.finish();
    done.store(true, Ordering::Release);
    let (mut out, undelivered) = match writer.join() {
        Ok(r) => r,
        Err(_) => {
            return SessionReport {
                frames,
                error: Some("reply writer panicked".into()),
                summary_json: None,
            }
        }
    };
    let summary_json = match summary {
        Ok(s) => serde_json::to_string(&s).map_err(|e| e.to_string()),
        Err(e) => Err(e),
    };
    if undelivered > 0 {
        tracing::warn!(
            "the client stopped reading: {undelivered} frame replies, the summary and CLOSE \
             not delivered (the session's files are complete)"
        );
    } else {
        let mut replies = Vec::new();
        if let Some(reason) = &error {
            replies.push(format!("ERROR {reason}"));
        }
        match &summary_json {
            Ok(s) => replies.push(s.clone()),
            Err(e) => replies.push(format!("ERROR summary: {e}")),
        }
        let sent = replies
            .into_iter()
            .try_for_each(|t| send_text(&mut out, t))
            .and_then(|_| {
                if let Some(mut rest) = rest {
                    let dropped = drain_until_close(&stream, &mut rest, cfg);
                    if dropped > 0 {
                        tracing::warn!("{dropped} images after the refused one not processed");
                    }
                }
                write_message(&mut out, &Message::Close)
            })
            .and_then(|_| out.flush());
        if let Err(e) = sent {
            tracing::warn!("could not send the summary: {e}");
        }
    }
    let _ = stream.shutdown(Shutdown::Write);
    SessionReport {
        frames,
        error,
        summary_json: summary_json.ok(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_uses_stamps_relative_to_the_first_stamped_frame() {
        let mut c = FrameClock::new(8.0);
        assert_eq!(c.time(0, 0), 0.0);
        // First stamp at index 1 keeps 1/8 s; 50 ticks later = +0.125 s.
        assert!((c.time(1, 1000) - 0.125).abs() < 1e-12);
        assert!((c.time(2, 1050) - 0.25).abs() < 1e-12);
        assert!((c.time(3, 1100) - 0.375).abs() < 1e-12);
    }

    /// The note names the stamps' rate, counted over frame indices (an
    /// unstamped frame between stamped ones is one interval too), and the
    /// configured fps.
    #[test]
    fn stamped_rate_note_counts_frames_between_the_first_and_last_stamp() {
        let mut c = FrameClock::new(8.0);
        assert_eq!(c.stamped_note(), None);
        // 40 ticks = 100 ms: 10 frames/s; frame 2 carries no stamp.
        for (i, stamp) in [(0, 1000), (1, 1040), (2, 0), (3, 1120), (4, 1160)] {
            c.time(i, stamp);
        }
        let note = c.stamped_note().unwrap();
        assert!(
            note.contains("4 stamped frames at 10.000 frames/s") && note.contains("fps 8 only"),
            "{note}"
        );
    }

    /// Stamps 2.5 ms apart: the first stamped frame keeps its nominal time and
    /// the others follow the stamps, across the u32 wrap too; a stamp going
    /// backwards advances by one frame interval, and the next stamps count
    /// from the last forward one; unstamped frames are nominal.
    #[test]
    fn frame_times_follow_stamps_across_the_wrap_and_never_go_back() {
        let mut c = FrameClock::new(8.0);
        let near_wrap = u32::MAX - 24;
        assert_eq!(c.time(2, near_wrap), 0.25);
        // 50 ticks later, past the wrap: 0.125 s.
        let s3 = near_wrap.wrapping_add(50);
        assert!((c.time(3, s3) - 0.375).abs() < 1e-12);
        // Backwards by 20 ticks: one frame interval on.
        assert!((c.time(4, s3 - 20) - 0.5).abs() < 1e-12);
        // 10 ticks after frame 3's stamp would be before frame 4: not earlier.
        assert!((c.time(5, s3 + 10) - 0.5).abs() < 1e-12);
        // 100 ticks after frame 3's stamp: 0.25 s after frame 3.
        assert!((c.time(6, s3 + 100) - 0.625).abs() < 1e-12);
        assert_eq!(c.time(7, 0), 7.0 / 8.0);
    }
}
