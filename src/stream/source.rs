//! Frame sources: recorded sequences (a directory, a glob or one 4D NIfTI)
//! and a watched directory that the reconstruction host writes into.

use super::{Frame, FramePayload, StreamError};
use crate::volume::nifti_io::{
    checked_dims, nifti2, no_header, read_image_bytes, read_nifti, volume_count, warned, EMPTY_FILE,
};
use crate::volume::{Image, NiftiError};
use crossbeam_channel::Sender;
use flate2::read::MultiGzDecoder;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Whether a file name looks like NIfTI (`.nii` or `.nii.gz`, any case).
pub fn is_nifti(path: &Path) -> bool {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    name.ends_with(".nii") || name.ends_with(".nii.gz")
}

/// The frame number of a file: the last run of digits in its name without
/// the extension (`frame_0012.nii.gz` -> 12).
pub fn frame_number(path: &Path) -> Option<usize> {
    let name = path.file_name()?.to_string_lossy().to_lowercase();
    let stem = name.trim_end_matches(".gz").trim_end_matches(".nii");
    let digits: String = stem
        .chars()
        .rev()
        .skip_while(|c| !c.is_ascii_digit())
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().ok()
}

/// A recorded frame file and its index.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFile {
    /// Frame index (the number in the name).
    pub index: usize,
    /// The file.
    pub path: PathBuf,
}

/// A listed sequence: its frames in order and notes on what was skipped or odd.
#[derive(Debug, Clone, Default)]
pub struct Listing {
    /// Frames, ordered by index.
    pub frames: Vec<FrameFile>,
    /// Human-readable notes (skipped files, numbering gaps) for the summary.
    pub notes: Vec<String>,
}

/// Matches a file name against a pattern with `*` (any run) and `?` (one character).
fn wildcard(pattern: &[char], name: &[char]) -> bool {
    match (pattern.first(), name.first()) {
        (None, None) => true,
        (Some('*'), _) => {
            wildcard(&pattern[1..], name) || (!name.is_empty() && wildcard(pattern, &name[1..]))
        }
        (Some('?'), Some(_)) => wildcard(&pattern[1..], &name[1..]),
        (Some(p), Some(n)) if p == n => wildcard(&pattern[1..], &name[1..]),
        _ => false,
    }
}

/// Lists the frames of a directory or a glob (wildcards in the file-name part
/// only, e.g. `data/frame_*.nii.gz`), ordered by the number in the name
/// (natural order). Non-NIfTI files are skipped with a log line and a note; a
/// gap in the numbering is noted (times come from the index, so a gap keeps
/// the time axis right).
pub fn list_frames(input: &Path) -> Result<Listing, StreamError> {
    let text = input.to_string_lossy();
    let (dir, pattern) = if input.is_dir() {
        (input.to_path_buf(), None)
    } else if text.contains('*') || text.contains('?') {
        let dir = input
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let dir_text = dir.to_string_lossy();
        if dir_text.contains('*') || dir_text.contains('?') {
            return Err(StreamError::Input(format!(
                "{}: wildcards (* and ?) are allowed only in the file-name part, not in the \
                 directory {}",
                input.display(),
                dir.display()
            )));
        }
        let pat: Vec<char> = input
            .file_name()
            .map(|n| n.to_string_lossy().chars().collect())
            .unwrap_or_default();
        // A shell's [...] class would match nothing here, silently.
        if pat.contains(&'[') && !input.exists() {
            return Err(StreamError::Input(format!(
                "{}: only the wildcards * and ? are supported, not [...] classes",
                input.display()
            )));
        }
        (dir, Some(pat))
    } else {
        let why = if input.exists() {
            "not a directory or a glob pattern"
        } else {
            "does not exist"
        };
        return Err(StreamError::Input(format!("{}: {why}", input.display())));
    };
    let entries = std::fs::read_dir(&dir).map_err(|source| StreamError::Io {
        path: dir.clone(),
        error: source,
    })?;
    let mut listing = Listing::default();
    let mut files = Vec::new();
    for e in entries.flatten() {
        let path = e.path();
        let name: Vec<char> = e.file_name().to_string_lossy().chars().collect();
        if pattern.as_ref().is_some_and(|p| !wildcard(p, &name)) {
            continue;
        }
        // Hidden files (editor and copy leftovers, as `watch` ignores them).
        if name.first() == Some(&'.') {
            continue;
        }
        if !path.is_file() {
            // Named like a frame: say why it is not one (its number would
            // otherwise show only as a numbering gap). Other folders are not
            // frames (e.g. an output folder inside the input).
            // The notes are logged where they are added to the summary
            // (`Pipeline::note`), once.
            if is_nifti(&path) {
                listing.notes.push(not_a_file_note(&path));
            }
            continue;
        }
        if !is_nifti(&path) {
            listing.notes.push(not_nifti_note(&path));
            continue;
        }
        files.push(path);
    }
    if files.is_empty() {
        return Err(StreamError::Input(format!(
            "{}: no NIfTI frames (*.nii, *.nii.gz) found",
            input.display()
        )));
    }
    let mut numbered: Vec<(Option<usize>, PathBuf)> =
        files.into_iter().map(|p| (frame_number(&p), p)).collect();
    numbered.sort_by(|a, b| a.0.cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
    let mut nums: Vec<usize> = numbered.iter().filter_map(|f| f.0).collect();
    nums.dedup();
    if nums.len() == numbered.len() {
        listing.frames = numbered
            .into_iter()
            .map(|(n, path)| FrameFile {
                index: n.unwrap_or_default(),
                path,
            })
            .collect();
        if let Some(first) = listing.frames.first() {
            listing
                .notes
                .extend(first_number_note(first.index, &first.path));
        }
        for w in listing.frames.windows(2) {
            if w[1].index > w[0].index + 1 {
                listing.notes.push(format!(
                    "numbering gap: frames {}..{} missing after {}; times from the index",
                    w[0].index + 1,
                    w[1].index - 1,
                    w[0].path.display()
                ));
            }
        }
    } else {
        // Name the first clash: two files of one number, or one without any.
        let clash = numbered
            .windows(2)
            .find(|w| w[0].0.is_some() && w[0].0 == w[1].0)
            .map(|w| {
                format!(
                    " ({} and {} have the same number)",
                    w[0].1.display(),
                    w[1].1.display()
                )
            })
            .or_else(|| {
                numbered
                    .iter()
                    .find(|f| f.0.is_none())
                    .map(|f| format!(" ({} has no number)", f.1.display()))
            })
            .unwrap_or_default();
        listing.notes.push(format!(
            "file names do not carry distinct frame numbers{clash}: frames indexed by name order"
        ));
        listing.frames = numbered
            .into_iter()
            .enumerate()
            .map(|(i, (_, path))| FrameFile { index: i, path })
            .collect();
    }
    Ok(listing)
}

/// The note on a file of a frames folder that is not NIfTI (the caller
/// that reads such a file for itself, a simulate truth.json, leaves it out).
pub fn not_nifti_note(path: &Path) -> String {
    format!(
        "skipped {}: not a NIfTI file (.nii, .nii.gz)",
        path.display()
    )
}

/// The note on a sequence whose first frame number is not 0: times are
/// number / fps, so they do not start at 0 (files numbered from 1 are common).
fn first_number_note(index: usize, path: &Path) -> Option<String> {
    (index > 0).then(|| {
        format!(
            "the first frame, {}, is numbered {index}: times are number / fps, so they start \
             at {index} / fps, not 0",
            path.display()
        )
    })
}

/// The note on an entry named like a frame that is not a regular file.
fn not_a_file_note(path: &Path) -> String {
    format!("skipped {}: {}", path.display(), not_a_file(path))
}

/// Why an entry that is not a regular file cannot be read as a frame
/// (a FIFO is never opened: reading it would wait for a writer).
fn not_a_file(path: &Path) -> &'static str {
    match (std::fs::symlink_metadata(path), std::fs::metadata(path)) {
        // ELOOP (40 on Linux): links pointing at each other.
        (Ok(l), Err(e)) if l.file_type().is_symlink() && e.raw_os_error() == Some(40) => {
            "a loop of symbolic links"
        }
        (Ok(l), Err(_)) if l.file_type().is_symlink() => {
            "a symbolic link to nothing (its target does not exist)"
        }
        (_, Ok(m)) if m.is_dir() => "a directory, not a frame file",
        (_, Ok(_)) => "not a regular file (a FIFO, socket or device)",
        (_, Err(_)) => "cannot be examined",
    }
}

/// Reads one frame file; an unreadable file becomes a `Failed` payload.
pub fn read_frame(path: &Path) -> FramePayload {
    frame_payload(path, read_nifti(path))
}

/// The payload of frame file `path` read as `read`: a 4D file inside a
/// sequence of frames is refused, and its error record is all that is said
/// of it (the 3D reader's "using the first" would contradict it).
fn frame_payload(path: &Path, read: Result<Image, NiftiError>) -> FramePayload {
    match read {
        Ok(img) if img.volumes_in_file > 1 => FramePayload::Failed(format!(
            "{}: a 4D image with {} volumes inside a sequence of 3D frames: refused (each \
             frame is one volume; replay the 4D file on its own to stream its volumes)",
            path.display(),
            img.volumes_in_file
        )),
        Ok(img) => FramePayload::Image(img),
        Err(e) => FramePayload::Failed(e.to_string()),
    }
}

/// Reads a 4D NIfTI volume by volume (bounded memory: one volume at a time).
pub struct Nifti4d {
    path: PathBuf,
    reader: Box<dyn Read + Send>,
    header: Vec<u8>,
    volume_bytes: usize,
    volumes: usize,
    next: usize,
    time_step_s: Result<Option<f64>, String>,
}

/// Seconds per volume from pixdim[4] and the time units of `xyzt_units`:
/// Ok(None) when the header gives no step (pixdim[4] = 0, or the
/// placeholder 1 without units); Err(why) when it gives one that cannot be
/// used (negative or NaN, no time units, or outside 1 ms .. 60 s per volume).
fn time_step_s(pixdim4: f32, xyzt_units: u8) -> Result<Option<f64>, String> {
    // Divisors, exact powers of ten: 200000 us / 1e6 is 0.2 s, not 0.19999...
    let per_second = match xyzt_units & 0o70 {
        0o10 => Some(1.0),
        0o20 => Some(1e3),
        0o30 => Some(1e6),
        _ => None,
    };
    if pixdim4 == 0.0 || (per_second.is_none() && pixdim4 == 1.0) {
        return Ok(None);
    }
    if !(pixdim4 > 0.0) {
        return Err(format!(
            "the header gives {pixdim4} per volume: not a time step"
        ));
    }
    let Some(per_second) = per_second else {
        return Err(format!(
            "the header gives {pixdim4} per volume without time units"
        ));
    };
    // Through the f32's shortest decimal form: 0.2 s stays 0.2, not 0.2000000030.
    let dt = pixdim4
        .to_string()
        .parse::<f64>()
        .map_err(|e| e.to_string())?
        / per_second;
    if (1e-3..=60.0).contains(&dt) {
        Ok(Some(dt))
    } else {
        Err(format!(
            "the header's {dt} s per volume is not a dynamic sequence's (1 ms .. 60 s)"
        ))
    }
}

impl Nifti4d {
    /// Opens the file and reads its header; `Ok(None)` when it holds one volume only.
    pub fn open(path: &Path) -> Result<Option<Nifti4d>, StreamError> {
        let bad = |reason: String| StreamError::Input(format!("{}: {reason}", path.display()));
        let mut f = std::fs::File::open(path).map_err(|source| StreamError::Io {
            path: path.to_path_buf(),
            error: source,
        })?;
        if f.metadata().is_ok_and(|m| m.len() == 0) {
            return Err(bad(EMPTY_FILE.into()));
        }
        let mut magic = [0u8; 2];
        f.read_exact(&mut magic)
            .map_err(|e| bad(no_header(path, format!("cannot read: {e}"))))?;
        let f = std::fs::File::open(path).map_err(|source| StreamError::Io {
            path: path.to_path_buf(),
            error: source,
        })?;
        let mut reader: Box<dyn Read + Send> = if magic == [0x1f, 0x8b] {
            Box::new(MultiGzDecoder::new(std::io::BufReader::new(f)))
        } else {
            Box::new(std::io::BufReader::new(f))
        };
        let mut header = vec![0u8; 348];
        reader
            .read_exact(&mut header)
            .map_err(|e| bad(no_header(path, format!("truncated header: {e}"))))?;
        if let Some(why) = nifti2(&header) {
            return Err(bad(why.to_string()));
        }
        let dim = checked_dims(path, &header).map_err(bad)?;
        let h = nifti::NiftiHeader::from_reader(&header[..])
            .map_err(|e| bad(format!("not a NIfTI-1 header: {e}")))?;
        // Each volume is read and checked as it comes; a count beyond the
        // data ends at the first missing volume (one record, see `next`).
        let volumes = volume_count(&dim).map_err(bad)?;
        if volumes <= 1 {
            return Ok(None);
        }
        let offset = if h.vox_offset.is_finite() && h.vox_offset >= 352.0 {
            h.vox_offset as usize
        } else {
            352
        };
        match append_up_to(&mut reader, (offset - 348) as u64, &mut header) {
            Ok(true) => {}
            Ok(false) => {
                return Err(bad(format!(
                    "the file ends before its data offset (vox_offset {offset}): data size \
                     does not match the header"
                )))
            }
            Err(e) => return Err(bad(format!("cannot read up to vox_offset {offset}: {e}"))),
        }
        // This volume's header: dim[0] = 3, dim[4] = 1 in the file's byte order.
        let little = i32::from_le_bytes([header[0], header[1], header[2], header[3]]) == 348;
        let put = |v: i16| {
            if little {
                v.to_le_bytes()
            } else {
                v.to_be_bytes()
            }
        };
        header[40..42].copy_from_slice(&put(3));
        header[48..50].copy_from_slice(&put(1));
        let n3: usize = dim[1..4].iter().product();
        let volume_bytes = n3 * (h.bitpix.max(8) as usize / 8);
        Ok(Some(Nifti4d {
            path: path.to_path_buf(),
            reader,
            header,
            volume_bytes,
            volumes,
            next: 0,
            time_step_s: time_step_s(h.pixdim[4], h.xyzt_units),
        }))
    }

    /// Warns about anything after the last declared volume (as the 3D
    /// reader does: a file longer than its header, trailing bytes after the
    /// gzip stream, two files joined) and returns the warning; the volumes
    /// read stay good.
    fn check_end(&mut self) -> Option<String> {
        // Counted by hand: a gzip stream can hold extra data and then end
        // in bytes that are not another member; io::copy lost the count.
        let mut extra = 0u64;
        let mut buf = vec![0u8; 64 * 1024];
        let failed = loop {
            match self.reader.read(&mut buf) {
                Ok(0) => break None,
                Ok(k) => extra += k as u64,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => break Some(e),
            }
        };
        let mut parts = Vec::new();
        if extra > 0 {
            parts.push(format!(
                "{extra} byte(s) after the {} volumes the header declares are ignored",
                self.volumes
            ));
        }
        if let Some(e) = failed {
            parts.push(format!(
                "after the gzip stream: {e} (bytes that are not another gzip member: zero \
                 padding or other data, ignored)"
            ));
        }
        (!parts.is_empty())
            .then(|| warned(format!("{}: {}", self.path.display(), parts.join("; "))))
    }

    /// Number of volumes.
    pub fn volumes(&self) -> usize {
        self.volumes
    }

    /// Time between volumes from the header (`pixdim[4]` in its stated time
    /// units): None when it gives none, Err(why) when it gives one that
    /// cannot be used.
    pub fn time_step_s(&self) -> Result<Option<f64>, String> {
        self.time_step_s.clone()
    }
}

impl Iterator for Nifti4d {
    type Item = FramePayload;
    fn next(&mut self) -> Option<FramePayload> {
        if self.next >= self.volumes {
            return None;
        }
        let index = self.next;
        self.next += 1;
        let mut bytes = self.header.clone();
        let read = append_up_to(&mut self.reader, self.volume_bytes as u64, &mut bytes);
        if !matches!(read, Ok(true)) {
            // The rest of the file is unreadable: one record for all the
            // volumes it lacks (a header declaring 2^30 volumes gave one
            // record each, gigabytes of them), and the sequence ends.
            let after = self.volumes - self.next;
            self.next = self.volumes;
            let why = match read {
                Ok(_) => format!(
                    "the file ends before this volume's {} bytes (truncated: the header \
                     declares {} volumes; {})",
                    self.volume_bytes,
                    self.volumes,
                    missing(after, "missing")
                ),
                Err(e) => format!("{e} ({})", missing(after, "not read")),
            };
            return Some(FramePayload::Failed(format!(
                "{} volume {index}: {why}",
                self.path.display()
            )));
        }
        // The warning about the file's end goes with its last volume (into
        // the run's notes; in its error if that volume cannot be decoded).
        let end = if self.next == self.volumes {
            self.check_end()
        } else {
            None
        };
        let name = self.path.with_extension("nii");
        Some(match (read_image_bytes(&name, &bytes), end) {
            (Ok(mut img), end) => {
                img.warnings.extend(end);
                FramePayload::Image(img)
            }
            (Err(e), None) => FramePayload::Failed(format!("volume {index}: {e}")),
            (Err(e), Some(w)) => FramePayload::Failed(format!("volume {index}: {e}; also {w}")),
        })
    }
}

/// Appends the next `want` bytes of `r` to `buf`; false when the data end
/// first. `buf` grows with the data actually present: a lying header (its
/// vox_offset, its volume size) cannot make this allocate what it claims.
fn append_up_to(r: &mut impl Read, want: u64, buf: &mut Vec<u8>) -> std::io::Result<bool> {
    Ok(r.take(want).read_to_end(buf)? as u64 == want)
}

/// "this one and the N after it are WHAT", or "this last one is WHAT".
fn missing(after: usize, what: &str) -> String {
    match after {
        0 => format!("this last one is {what}"),
        n => format!("this one and the {n} after it are {what}"),
    }
}

/// Paces frames at `fps` from `start` (the live situation) when `realtime`.
pub fn pace(start: Instant, i: usize, fps: f64, realtime: bool) {
    // (A time beyond Duration's range: no wait.)
    let at = Duration::try_from_secs_f64(i as f64 / fps)
        .ok()
        .filter(|_| realtime);
    if let Some(due) = at.and_then(|d| start.checked_add(d)) {
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
}

/// Options of [`watch`].
#[derive(Debug, Clone)]
pub struct WatchOptions {
    /// Frames/s (times = index / fps).
    pub fps: f64,
    /// End after this long without a new frame (`None`: wait for END).
    pub idle_timeout: Option<Duration>,
    /// A file is complete once its size is unchanged for this long.
    pub settle: Duration,
    /// A file that fails to read is retried while it changes, and its error
    /// is recorded once it has been unchanged for this long (a writer that
    /// paused mid-file for longer than `settle`).
    pub retry: Duration,
    /// Directory polling period.
    pub poll: Duration,
}

impl Default for WatchOptions {
    fn default() -> Self {
        WatchOptions {
            fps: 8.0,
            idle_timeout: None,
            settle: Duration::from_millis(150),
            retry: Duration::from_secs(1),
            poll: Duration::from_millis(25),
        }
    }
}

/// Why a watch ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchEnd {
    /// An `END` file appeared.
    EndFile,
    /// No new frame for the idle timeout.
    Idle,
    /// The stop flag was raised (SIGINT/SIGTERM).
    Stopped,
    /// The pipeline refused frames.
    Closed,
    /// The watched directory disappeared or could no longer be listed; the
    /// frames received are finished like at END (a note says which).
    FolderLost,
}

/// Sends the NIfTI files appearing in `dir` to `tx` in frame-number order.
/// A file is taken once complete: its size is non-zero and unchanged for
/// `settle` (a rename into place is complete at once and passes the same
/// check). Ends on a file named `END`, the idle timeout, `stop`, or when
/// `dir` can no longer be listed (removed mid-run: noted, and ended like END,
/// so the frames received still get their summary).
/// Files present before the start are part of the sequence. An entry named
/// like a frame that is not a regular file is skipped with a note, as
/// [`list_frames`] does: not a frame, so its number is a numbering gap.
/// A file that never became complete (one left empty) gets an error record,
/// as in replay: when a later frame goes past it (it could no longer be
/// placed), else when the watch ends.
pub fn watch(
    dir: &Path,
    opts: &WatchOptions,
    tx: &Sender<Frame>,
    stop: &AtomicBool,
    mut note: impl FnMut(String),
) -> Result<WatchEnd, StreamError> {
    use std::collections::{BTreeMap, HashMap, HashSet};
    if !dir.is_dir() {
        return Err(StreamError::Input(format!(
            "{}: not a directory",
            dir.display()
        )));
    }
    let mut taken = Taken {
        seen: HashMap::new(),
        done: HashSet::new(),
        errored: HashMap::new(),
        last_index: None,
        next_auto: 0,
        last_new: Instant::now(),
    };
    let mut skipped_note: HashSet<PathBuf> = HashSet::new();
    // Files whose read failed: (size then, time of the first failure at it).
    let mut failed: HashMap<PathBuf, (u64, Instant)> = HashMap::new();
    let mut end_seen: Option<Instant> = None;
    let ended = loop {
        if stop.load(Ordering::SeqCst) {
            break WatchEnd::Stopped;
        }
        let end = dir.join("END").exists();
        let entries = match std::fs::read_dir(dir) {
            Ok(entries) => entries,
            Err(e) => {
                let why = if dir.exists() {
                    format!("could no longer be listed ({e})")
                } else {
                    "disappeared".to_string()
                };
                let after = taken
                    .last_index
                    .map_or("before any frame".into(), |l| format!("after frame {l}"));
                note(format!(
                    "the watched folder {} {why} {after}: the stream ended there, with the \
                     frames received",
                    dir.display()
                ));
                break WatchEnd::FolderLost;
            }
        };
        let now = Instant::now();
        let mut ready: BTreeMap<(usize, PathBuf), ()> = BTreeMap::new();
        // Lowest frame number still being written: later files wait for it.
        let mut writing = usize::MAX;
        let mut listed: HashSet<PathBuf> = HashSet::new();
        for e in entries.flatten() {
            let path = e.path();
            if let Some(&(size, index)) = taken.errored.get(&path) {
                if e.metadata().is_ok_and(|m| m.len() != size) {
                    // Not re-read: records leave in frame order, and frame
                    // `index` has its record (later frames may have gone).
                    note(format!(
                        "{}: changed after frame {index} was recorded as an error (it stood \
                         unreadable and unchanged for {} s); not processed again: frames \
                         leave in order",
                        path.display(),
                        opts.retry.as_secs_f64()
                    ));
                    taken.errored.remove(&path);
                }
            }
            if taken.done.contains(&path) {
                continue;
            }
            let name = e.file_name().to_string_lossy().to_string();
            if name == "END" || name.starts_with('.') {
                continue;
            }
            if !path.is_file() {
                // As in replay: an entry named like a frame that is not a
                // file is not a frame (no record, no index), and is noted by
                // name and cause, once; it showed only as a numbering gap.
                if is_nifti(&path) {
                    note(not_a_file_note(&path));
                    taken.done.insert(path);
                }
                continue;
            }
            if !is_nifti(&path) {
                if skipped_note.insert(path.clone()) {
                    note(not_nifti_note(&path));
                }
                continue;
            }
            listed.insert(path.clone());
            let size = e.metadata().map(|m| m.len()).unwrap_or(0);
            let entry = taken.seen.entry(path.clone()).or_insert((size, now));
            if entry.0 != size {
                *entry = (size, now);
            }
            let n = frame_number(&path).unwrap_or(usize::MAX);
            if size > 0 && now.duration_since(entry.1) >= opts.settle {
                ready.insert((n, path), ());
            } else if now.duration_since(entry.1) < opts.retry {
                // (A file that stopped changing, e.g. an empty placeholder,
                // holds nothing up for longer than `retry`.)
                writing = writing.min(n);
            }
        }
        // A file renamed away (a writer's temporary name) is not waited for.
        taken.seen.retain(|p, _| listed.contains(p));
        for ((n, path), ()) in ready {
            if n != usize::MAX && n > writing {
                break;
            }
            if taken.out_of_order(&path, n, &mut note) {
                continue;
            }
            // A file that failed before: unchanged since, wait (no re-read)
            // until `retry` has passed; changed, read it again.
            let size = taken.seen.get(&path).map_or(0, |e| e.0);
            let first = failed.get(&path).filter(|f| f.0 == size).map(|f| f.1);
            let expired = first.is_some_and(|t| now.duration_since(t) >= opts.retry);
            if first.is_some() && !expired {
                break;
            }
            let read = read_nifti(&path);
            // A file that does not read may be partial (its writer paused
            // mid-file). One that reads whole, such as a 4D file, is
            // complete: its record goes at once (a re-read would only log
            // its warnings a second time).
            if read.is_err() && !expired {
                failed.insert(path, (size, now));
                break;
            }
            let payload = frame_payload(&path, read);
            failed.remove(&path);
            // Empty files numbered below this frame (placeholders left
            // empty for over `retry`) could not be placed after it: their
            // records go first, instead of a numbering gap.
            if n != usize::MAX {
                let passed: Vec<(usize, PathBuf)> = taken
                    .left_over()
                    .into_iter()
                    .filter(|(m, p)| *m < n && taken.seen.get(p).is_some_and(|s| s.0 == 0))
                    .collect();
                for (m, p) in passed {
                    if taken.out_of_order(&p, m, &mut note) {
                        continue;
                    }
                    if !taken.send(p.clone(), m, read_frame(&p), opts, tx, &mut note) {
                        return Ok(WatchEnd::Closed);
                    }
                }
            }
            if !taken.send(path, n, payload, opts, tx, &mut note) {
                return Ok(WatchEnd::Closed);
            }
        }
        // After END, files still being written get two settle intervals to complete.
        // (A failed file still being retried gets its record first.)
        if end && failed.is_empty() {
            let since = *end_seen.get_or_insert(now);
            if now.duration_since(since) >= 2 * opts.settle {
                break WatchEnd::EndFile;
            }
        }
        if failed.is_empty()
            && opts
                .idle_timeout
                .is_some_and(|t| taken.last_new.elapsed() >= t)
        {
            break WatchEnd::Idle;
        }
        std::thread::sleep(opts.poll);
    };
    // Nothing received is dropped without a word: the files never taken (left
    // empty, still being written, or waiting behind one that was) are read
    // as replay reads them, and get their records.
    for (n, path) in taken.left_over() {
        // (Gone with the folder: its note says that the stream ended there.)
        if !path.is_file() {
            continue;
        }
        if taken.out_of_order(&path, n, &mut note) {
            continue;
        }
        if !taken.send(path.clone(), n, read_frame(&path), opts, tx, &mut note) {
            return Ok(WatchEnd::Closed);
        }
    }
    Ok(ended)
}

/// The files [`watch`] has seen and the records it has sent.
struct Taken {
    /// path -> (size, time the size was first seen), for files not yet taken.
    seen: std::collections::HashMap<PathBuf, (u64, Instant)>,
    /// Files taken (sent, or passed over with a note).
    done: std::collections::HashSet<PathBuf>,
    /// Files sent as error records: (size then, frame index), to note a
    /// later change (a writer that resumed after the retry time).
    errored: std::collections::HashMap<PathBuf, (u64, usize)>,
    /// Index of the last record sent.
    last_index: Option<usize>,
    /// Index of the next file without a number before any record.
    next_auto: usize,
    /// When the last record was sent.
    last_new: Instant,
}

impl Taken {
    /// The files seen and not taken, by frame number (`usize::MAX`: none) and name.
    fn left_over(&self) -> Vec<(usize, PathBuf)> {
        let mut files: Vec<(usize, PathBuf)> = self
            .seen
            .keys()
            .filter(|p| !self.done.contains(*p))
            .map(|p| (frame_number(p).unwrap_or(usize::MAX), p.clone()))
            .collect();
        files.sort();
        files
    }

    /// Whether file `path`, frame number `n`, comes after a later frame has
    /// gone: then it is noted and taken, not sent.
    fn out_of_order(&mut self, path: &Path, n: usize, note: &mut impl FnMut(String)) -> bool {
        let Some(last) = self.last_index.filter(|&l| n != usize::MAX && n <= l) else {
            return false;
        };
        // Frames leave in order: a file arriving after a later frame
        // cannot be placed, and giving it the next index would shift
        // every frame after it. Noted, not silently dropped.
        note(format!(
            "{}: arrived after frame {last}; out of order, not processed",
            path.display()
        ));
        self.done.insert(path.to_path_buf());
        self.seen.remove(path);
        true
    }

    /// Sends `payload`, read from `path` (frame number `n`, `usize::MAX`
    /// without one), as the next record, with the notes on its index; false
    /// when the pipeline takes no more frames.
    fn send(
        &mut self,
        path: PathBuf,
        n: usize,
        payload: FramePayload,
        opts: &WatchOptions,
        tx: &Sender<Frame>,
        note: &mut impl FnMut(String),
    ) -> bool {
        let index = if n == usize::MAX {
            let i = self.last_index.map_or(self.next_auto, |l| l + 1);
            note(format!(
                "{}: no frame number in the name; indexed {i}",
                path.display()
            ));
            i
        } else {
            if let Some(first) = first_number_note(n, &path).filter(|_| self.last_index.is_none()) {
                note(first);
            }
            if let Some(l) = self.last_index {
                if n > l + 1 {
                    note(format!(
                        "numbering gap: frames {}..{} missing; times from the index",
                        l + 1,
                        n - 1
                    ));
                }
            }
            n
        };
        if matches!(payload, FramePayload::Failed(_)) {
            let size = self.seen.get(&path).map_or(0, |e| e.0);
            self.errored.insert(path.clone(), (size, index));
        }
        self.last_index = Some(index);
        self.next_auto = index + 1;
        self.seen.remove(&path);
        self.last_new = Instant::now();
        let frame = Frame::new(index, index as f64 / opts.fps, payload)
            .with_source(path.display().to_string());
        self.done.insert(path);
        tx.send(frame).is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_time_steps() {
        // xyzt_units: mm (2) plus s (8), ms (16) or us (24).
        assert_eq!(time_step_s(0.2, 2 | 8), Ok(Some(0.2)));
        assert_eq!(time_step_s(200.0, 2 | 16), Ok(Some(0.2)));
        assert_eq!(time_step_s(125_000.0, 2 | 24), Ok(Some(0.125)));
        assert_eq!(time_step_s(200_000.0, 2 | 24), Ok(Some(0.2)));
        // No step: zero, or the unitless placeholder 1.
        for (p, u) in [(0.0, 10), (1.0, 2)] {
            assert_eq!(time_step_s(p, u), Ok(None), "{p} {u}");
        }
        for p in [-0.2, f32::NAN] {
            let e = time_step_s(p, 10).unwrap_err();
            assert!(e.contains("not a time step"), "{e}");
        }
        // A step that cannot be used says why.
        let e = time_step_s(0.2, 2).unwrap_err();
        assert!(e.contains("without time units"), "{e}");
        for p in [1e9, 1e-5] {
            let e = time_step_s(p, 10).unwrap_err();
            assert!(e.contains("not a dynamic sequence's"), "{e}");
        }
    }

    /// A bracket class in a glob is refused as such (it matched nothing and
    /// the message said that no frames were found).
    #[test]
    fn a_bracket_glob_is_refused_as_unsupported() {
        let dir = tempfile::tempdir().unwrap();
        let glob = dir.path().join("frame_00[0-2]?.nii.gz");
        let Err(StreamError::Input(e)) = list_frames(&glob) else {
            panic!("a [...] glob was accepted");
        };
        assert!(
            e.contains("only the wildcards * and ? are supported, not [...]"),
            "{e}"
        );
    }

    /// Two files of one number switch the folder to name order, and the
    /// note names them (it named neither, and the frames after shifted).
    #[test]
    fn a_duplicate_frame_number_is_named() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["frame_6.nii", "frame_07.nii", "frame_7.nii", "frame_8.nii"] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        let l = list_frames(dir.path()).unwrap();
        let want = format!(
            "file names do not carry distinct frame numbers ({} and {} have the same \
             number): frames indexed by name order",
            dir.path().join("frame_07.nii").display(),
            dir.path().join("frame_7.nii").display()
        );
        assert_eq!(l.notes, vec![want]);
        let idx: Vec<usize> = l.frames.iter().map(|f| f.index).collect();
        assert_eq!(idx, vec![0, 1, 2, 3]);
    }

    /// Entries named like frames that are not regular files are skipped
    /// with a note naming each and why (they showed as a numbering gap only).
    #[cfg(unix)]
    #[test]
    fn entries_that_are_not_files_are_noted() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        for i in [0, 7] {
            std::fs::write(d.join(format!("frame_{i:04}.nii")), b"x").unwrap();
        }
        // Two links pointing at each other.
        std::os::unix::fs::symlink(d.join("frame_0005.nii"), d.join("frame_0004.nii")).unwrap();
        std::os::unix::fs::symlink(d.join("frame_0004.nii"), d.join("frame_0005.nii")).unwrap();
        std::fs::create_dir(d.join("frame_0001.nii")).unwrap();
        std::os::unix::fs::symlink(d.join("gone.nii"), d.join("frame_0002.nii")).unwrap();
        let fifo = d.join("frame_0003.nii");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        assert!(made.is_ok_and(|s| s.success()), "mkfifo");
        std::fs::create_dir(d.join("out")).unwrap();
        let l = list_frames(d).unwrap();
        let idx: Vec<usize> = l.frames.iter().map(|f| f.index).collect();
        assert_eq!(idx, vec![0, 7]);
        let notes = l.notes.join("\n");
        for (i, why) in [
            (1, "a directory, not a frame file"),
            (2, "a symbolic link to nothing"),
            (3, "not a regular file (a FIFO"),
            (4, "a loop of symbolic links"),
            (5, "a loop of symbolic links"),
        ] {
            let name = d.join(format!("frame_{i:04}.nii"));
            let want = format!("skipped {}: {why}", name.display());
            assert!(notes.contains(&want), "{want}\n{notes}");
        }
        // The non-frame folder is not a skipped frame.
        assert!(!notes.contains("out:"), "{notes}");
    }

    #[test]
    fn numbers_and_wildcards() {
        assert_eq!(frame_number(Path::new("a/frame_0012.nii.gz")), Some(12));
        assert_eq!(frame_number(Path::new("s3_t7.nii")), Some(7));
        assert_eq!(frame_number(Path::new("mask.nii")), None);
        let w = |p: &str, n: &str| {
            wildcard(
                &p.chars().collect::<Vec<_>>(),
                &n.chars().collect::<Vec<_>>(),
            )
        };
        assert!(w("frame_*.nii.gz", "frame_0001.nii.gz"));
        assert!(!w("frame_*.nii.gz", "frame_0001.nii"));
        assert!(w("f?.nii", "f1.nii"));
        assert!(!w("f?.nii", "f12.nii"));
    }

    /// A wildcard in the directory part is refused as such (it said
    /// "seq/*: No such file or directory").
    #[test]
    fn wildcards_in_the_directory_part_are_refused() {
        for input in ["seq/*/f.nii", "s?q/f*.nii"] {
            let e = list_frames(Path::new(input)).unwrap_err().to_string();
            assert!(
                e.starts_with(input)
                    && e.contains("wildcards (* and ?) are allowed only in the file-name part"),
                "{e}"
            );
        }
    }
}
