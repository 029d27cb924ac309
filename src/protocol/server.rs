//! The TCP server: one session per connection, at most `max_sessions` at once
//! (further connections get `ERROR server busy`, and CLOSE after theirs),
//! each with its own output folder `OUTDIR/session_NNNN`.

use super::message::{write_message, Message};
use super::session::{drain_until_close, run_session, FrameConsumer, SessionConfig};
use std::collections::HashMap;
use std::io::{BufReader, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// Settings of the server.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Parent of the per-session output folders.
    pub out_dir: PathBuf,
    /// Most sessions served at the same time.
    pub max_sessions: usize,
    /// Settings of each session.
    pub session: SessionConfig,
}

/// A bound MRD server (call [`Server::run`] to serve).
pub struct Server {
    listener: TcpListener,
    cfg: ServerConfig,
}

/// How often the accept loop looks at the stop flag.
const POLL: Duration = Duration::from_millis(10);

/// Creates the first free `dir/session_NNNN` (create_dir is atomic, so two
/// servers on one OUTDIR never share a folder).
fn new_session_dir(dir: &Path) -> std::io::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    for n in 1..=1_000_000u32 {
        let p = dir.join(format!("session_{n:04}"));
        match std::fs::create_dir(&p) {
            Ok(()) => return Ok(p),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
    Err(std::io::Error::other("no free session folder"))
}

/// Tells a client we will not serve it: `ERROR <reason>`, then, once the
/// client has sent its CLOSE (its stream read and dropped on a thread, as a
/// session would read it), CLOSE. A client that streams its whole file
/// before it reads, as python-ismrmrd-server's does, then ends cleanly: a
/// CLOSE sent first makes its reader shut the socket under its sender.
/// Waits end after a short silence (see `drain_until_close`); beyond
/// `MAX_REFUSALS` at once, CLOSE follows the error at once.
fn refuse(mut stream: TcpStream, reason: &str, cfg: &SessionConfig) {
    tracing::warn!("refusing a connection: {reason}");
    let _ = stream.set_write_timeout(Some(Duration::from_secs(1)));
    if write_message(&mut stream, &Message::Text(format!("ERROR {reason}")))
        .and_then(|_| stream.flush())
        .is_err()
    {
        return;
    }
    let close = |mut stream: TcpStream| {
        let _ = write_message(&mut stream, &Message::Close).and_then(|_| stream.flush());
        let _ = stream.shutdown(Shutdown::Write);
        stream
    };
    static REFUSING: AtomicUsize = AtomicUsize::new(0);
    if REFUSING.fetch_add(1, Ordering::AcqRel) >= MAX_REFUSALS {
        REFUSING.fetch_sub(1, Ordering::AcqRel);
        // Drop what the client already sent before closing: closing with
        // unread bytes resets the connection, and the reset can discard the
        // reply before the client reads it.
        let mut stream = close(stream);
        let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
        let _ = std::io::copy(
            &mut std::io::Read::take(&mut stream, 1 << 20),
            &mut std::io::sink(),
        );
        return;
    }
    let cfg = cfg.clone();
    let spawned = std::thread::Builder::new()
        .name("organflow-refuse".into())
        .spawn(move || {
            let images = drain_until_close(&stream, &mut BufReader::new(&stream), &cfg);
            tracing::debug!("refused connection: {images} images dropped");
            close(stream);
            REFUSING.fetch_sub(1, Ordering::AcqRel);
        });
    if spawned.is_err() {
        REFUSING.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Refused connections read to their CLOSE at the same time, at most.
const MAX_REFUSALS: usize = 16;

/// "N session(s) running" for the busy reply.
fn busy_reason(max_sessions: usize) -> String {
    let s = if max_sessions == 1 { "" } else { "s" };
    format!("server busy: {max_sessions} session{s} running (--max-sessions {max_sessions})")
}

impl Server {
    /// Binds the listening socket.
    pub fn bind(addr: impl ToSocketAddrs, cfg: ServerConfig) -> std::io::Result<Server> {
        let listener = TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        Ok(Server { listener, cfg })
    }

    /// The address actually bound (port 0 picks a free one).
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// Serves connections until `stop` is set, then ends the running sessions
    /// (their reads are shut down: each records "server shutting down", replies
    /// its summary and CLOSE) and waits for them. `make` builds the consumer of
    /// one session from its output folder.
    pub fn run<C, F>(self, make: F, stop: &AtomicBool) -> std::io::Result<()>
    where
        C: FrameConsumer,
        F: Fn(&Path) -> Result<C, String> + Sync,
    {
        let active = AtomicUsize::new(0);
        // Read halves of the running sessions' sockets, to end them on stop.
        let open: Mutex<HashMap<u64, TcpStream>> = Mutex::new(HashMap::new());
        let mut next_id = 0u64;
        std::thread::scope(|scope| {
            while !stop.load(Ordering::Acquire) {
                let (stream, peer) = match self.listener.accept() {
                    Ok(c) => c,
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(POLL);
                        continue;
                    }
                    Err(e) => {
                        tracing::warn!("accept failed: {e}");
                        std::thread::sleep(POLL);
                        continue;
                    }
                };
                if stream.set_nonblocking(false).is_err() {
                    continue;
                }
                if active.load(Ordering::Acquire) >= self.cfg.max_sessions {
                    refuse(
                        stream,
                        &busy_reason(self.cfg.max_sessions),
                        &self.cfg.session,
                    );
                    continue;
                }
                let consumer = new_session_dir(&self.cfg.out_dir)
                    .map_err(|e| format!("cannot create a session folder: {e}"))
                    .and_then(|dir| {
                        make(&dir).map(|c| (dir.clone(), c)).inspect_err(|_| {
                            let _ = std::fs::remove_dir(&dir); // leave no empty session folder
                        })
                    });
                let (dir, consumer) = match consumer {
                    Ok(c) => c,
                    Err(e) => {
                        refuse(stream, &e, &self.cfg.session);
                        continue;
                    }
                };
                active.fetch_add(1, Ordering::AcqRel);
                let id = next_id;
                next_id += 1;
                if let (Ok(clone), Ok(mut open)) = (stream.try_clone(), open.lock()) {
                    open.insert(id, clone);
                }
                let (active, cfg, open) = (&active, &self.cfg.session, &open);
                scope.spawn(move || {
                    tracing::info!("session {} from {peer}", dir.display());
                    // A panic in a consumer must not take the server down.
                    let report = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        run_session(stream, consumer, cfg, stop)
                    }));
                    match report {
                        Ok(r) => match &r.error {
                            Some(e) => tracing::warn!(
                                "session {} ended after {} frames: {e}",
                                dir.display(),
                                r.frames
                            ),
                            None => {
                                tracing::info!(
                                    "session {} done: {} frames",
                                    dir.display(),
                                    r.frames
                                )
                            }
                        },
                        Err(_) => tracing::error!("session {} panicked", dir.display()),
                    }
                    if let Ok(mut open) = open.lock() {
                        open.remove(&id);
                    }
                    active.fetch_sub(1, Ordering::AcqRel);
                });
            }
            if let Ok(open) = open.lock() {
                for s in open.values() {
                    let _ = s.shutdown(Shutdown::Read);
                }
            }
        });
        Ok(())
    }
}
