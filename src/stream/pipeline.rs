//! The threads of the pipeline and their wiring.

use super::record::{thread_cpu_ms, LatencyHistogram, RunningStats};
use super::sinks::{self, Outputs};
use super::stages::{self, DescribeStage, GeodesicStage, Maps, Prepared, TrackStage, Tracked};
use super::{
    Frame, FramePayload, FrameRecord, LivePolicy, OutputOptions, PipelineConfig, StageMs, Status,
    StreamError, Summary,
};
use crate::analysis::{MotionAnalysis, PerDescriptor};
use crate::mesh::QuadMesh;
use crossbeam_channel::{bounded, select, unbounded, Receiver, Sender};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

/// At most this many notes are kept for the summary (bounded memory).
const MAX_NOTES: usize = 100;

/// A running pipeline. Send frames with [`Pipeline::sender`] (bounded: the
/// send blocks when the input queue is full), read records in frame order
/// from [`Pipeline::records`], and call [`Pipeline::finish`] at the end.
/// No global state: several pipelines (one per MRD connection) can run at once,
/// each with its own OUTDIR.
pub struct Pipeline {
    input: Sender<Frame>,
    stop: Option<Sender<()>>,
    records: Receiver<FrameRecord>,
    threads: Vec<(&'static str, JoinHandle<()>)>,
    join: Option<JoinHandle<Result<Finished, StreamError>>>,
    notes: Arc<Mutex<Vec<String>>>,
    interrupted: Arc<AtomicBool>,
    cfg: PipelineConfig,
    out: OutputOptions,
    started: Instant,
}

/// A frame between stages.
struct Item {
    index: usize,
    time_s: f64,
    source: Option<String>,
    created: Instant,
    ms: StageMs,
    /// CPU time of the stage threads, ms (the wall times in `ms` include
    /// waiting for a core when the machine is busy).
    cpu: StageMs,
    kind: Kind,
}

enum Kind {
    Skipped,
    Failed(String),
    /// Cleaned, with its surface and tracking target (prepare -> track).
    Ready(Arc<Prepared>),
    /// Tracked; only the volume (mL) goes on to the join: the surface, its
    /// BVH and the target field are dropped as soon as the tracker is done.
    Tracked(f64),
}

/// A frame for the geodesic stage: its cleaned mask, or nothing to solve.
struct GeoItem {
    index: usize,
    mask: Option<Arc<crate::volume::Mask>>,
}

struct GeoOut {
    index: usize,
    ms: f64,
    cpu: f64,
    field: Option<Result<stages::GeodesicField, String>>,
    /// This solve fixed the sequence's R (its frame's verdict is awaited).
    fixed_radius: bool,
}

struct TrackOut {
    item: Item,
    tracked: Option<Result<Tracked, String>>,
}

/// What the join thread hands to `finish`.
pub(crate) struct Finished {
    pub analysis: MotionAnalysis,
    pub frames: usize,
    pub ok: usize,
    pub errors: usize,
    pub skipped: usize,
    pub latency: LatencyHistogram,
    pub stages: [LatencyHistogram; 6],
    pub stage_cpu: [LatencyHistogram; 6],
    pub track: RunningStats,
    pub reanchored: usize,
    pub flipped_frames: usize,
    pub reference: Option<(usize, QuadMesh, Vec<(&'static str, Vec<f64>)>)>,
    pub time_range: Option<(f64, f64)>,
}

fn spawn<T: Send + 'static>(
    name: &'static str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<JoinHandle<T>, StreamError> {
    std::thread::Builder::new()
        .name(format!("organflow-{name}"))
        .spawn(f)
        .map_err(|e| StreamError::Thread(format!("cannot start {name}: {e}")))
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Wall and calling-thread CPU time of one stage call.
struct Stopwatch {
    wall: Instant,
    cpu: f64,
}

impl Stopwatch {
    fn start() -> Stopwatch {
        Stopwatch {
            wall: Instant::now(),
            cpu: thread_cpu_ms(),
        }
    }

    /// (wall ms, CPU ms) since the start.
    fn stop(&self) -> (f64, f64) {
        (ms_since(self.wall), thread_cpu_ms() - self.cpu)
    }
}

impl Pipeline {
    /// Creates OUTDIR (and meshes/, plots/), opens frames.ndjson and starts the threads.
    pub fn start(cfg: PipelineConfig, out: OutputOptions) -> Result<Pipeline, StreamError> {
        cfg.validate().map_err(StreamError::Setup)?;
        // The join stage's verdicts: on each frame the tracker tracked, and on
        // the frame whose geodesic solve fixed R.
        let (verdict_tx, verdict_rx) = unbounded::<bool>();
        let (radius_verdict_tx, radius_verdict_rx) = unbounded::<bool>();
        let track_stage = TrackStage::new(
            &cfg.mesh,
            &cfg.track,
            cfg.runtime.max_track_dist_mm,
            cfg.runtime.reanchor_mm,
            cfg.runtime.max_volume_change,
            verdict_rx,
        )
        .map_err(StreamError::Setup)?;
        let outputs = Outputs::create(&out)?;
        let (input_tx, input_rx) = bounded::<Frame>(cfg.runtime.queue.max(1));
        let (stop_tx, stop_rx) = bounded::<()>(1);
        // Capacity 1 between stages: backpressure reaches the input queue quickly,
        // where the live policy can act on it.
        let (geo_in_tx, geo_in_rx) = bounded::<GeoItem>(1);
        let (trk_in_tx, trk_in_rx) = bounded::<Item>(1);
        let (geo_out_tx, geo_out_rx) = bounded::<GeoOut>(2);
        let (trk_out_tx, trk_out_rx) = bounded::<TrackOut>(2);
        // Every field the join receives goes back to the geodesic stage for
        // reuse of its arrays (at most the few in flight: unbounded is bounded).
        let (recycle_tx, recycle_rx) = unbounded::<stages::GeodesicField>();
        let (rec_tx, rec_rx) = unbounded::<FrameRecord>();
        let notes = Arc::new(Mutex::new(Vec::new()));

        let mut threads = Vec::new();
        {
            let cfg = cfg.clone();
            let notes = notes.clone();
            threads.push((
                "prepare",
                spawn("prepare", move || {
                    prepare_loop(&cfg, input_rx, stop_rx, geo_in_tx, trk_in_tx, &notes)
                })?,
            ));
        }
        {
            let mut stage = GeodesicStage::new(&cfg.geodesic, recycle_rx, radius_verdict_rx);
            threads.push((
                "geodesic",
                spawn("geodesic", move || {
                    for item in geo_in_rx {
                        let sw = Stopwatch::start();
                        let solved = item.mask.as_ref().map(|mask| {
                            let _s = tracing::debug_span!("geodesic", frame = item.index).entered();
                            stage.solve(mask)
                        });
                        let (ms, cpu) = sw.stop();
                        let stats = match &solved {
                            Some(Ok((f, _))) => Some(f.stats),
                            _ => None,
                        };
                        tracing::debug!(
                            frame = item.index,
                            ms,
                            cpu,
                            cycles = stats.map(|s| s.cycles),
                            warm = stats.map(|s| s.warm_started),
                            initial_residual = stats.map(|s| s.initial_residual),
                            "geodesic"
                        );
                        let fixed_radius = matches!(solved, Some(Ok((_, true))));
                        let out = GeoOut {
                            index: item.index,
                            ms,
                            cpu,
                            field: solved.map(|r| r.map(|(field, _)| field)),
                            fixed_radius,
                        };
                        if geo_out_tx.send(out).is_err() {
                            break;
                        }
                    }
                })?,
            ));
        }
        {
            let mut stage = track_stage;
            threads.push((
                "track",
                spawn("track", move || {
                    for mut item in trk_in_rx {
                        let sw = Stopwatch::start();
                        let tracked = match &item.kind {
                            Kind::Ready(p) => {
                                let _s =
                                    tracing::debug_span!("track", frame = item.index).entered();
                                let t = stage.track(p);
                                item.kind = Kind::Tracked(p.volume_ml);
                                Some(t)
                            }
                            _ => None,
                        };
                        (item.ms.track, item.cpu.track) = sw.stop();
                        tracing::debug!(
                            frame = item.index,
                            ms = item.ms.track,
                            cpu = item.cpu.track,
                            "track"
                        );
                        if trk_out_tx.send(TrackOut { item, tracked }).is_err() {
                            break;
                        }
                    }
                })?,
            ));
        }
        let join = {
            let cfg = cfg.clone();
            let save = out.save_meshes;
            spawn("join", move || {
                let back = Feedback {
                    recycle: recycle_tx,
                    verdicts: verdict_tx,
                    radius_verdicts: radius_verdict_tx,
                };
                join_loop(&cfg, save, outputs, trk_out_rx, geo_out_rx, back, rec_tx)
            })?
        };
        Ok(Pipeline {
            input: input_tx,
            stop: Some(stop_tx),
            records: rec_rx,
            threads,
            join: Some(join),
            notes,
            interrupted: Arc::new(AtomicBool::new(false)),
            cfg,
            out,
            started: Instant::now(),
        })
    }

    /// The input (bounded, capacity `runtime.queue`). Frames must come in
    /// increasing index order. Frames sent after [`Pipeline::finish`] started
    /// are refused (the send returns an error).
    pub fn sender(&self) -> Sender<Frame> {
        self.input.clone()
    }

    /// Records in frame order, as each completes (unbounded: read them, or
    /// ignore this and use frames.ndjson).
    pub fn records(&self) -> Receiver<FrameRecord> {
        self.records.clone()
    }

    /// Adds a note on the input to the summary (numbering gap, skipped file, ...).
    pub fn note(&self, note: impl Into<String>) {
        push_note(&self.notes, note.into());
    }

    /// Marks the run as stopped early (SIGINT/SIGTERM); recorded in the summary.
    pub fn mark_interrupted(&self) {
        self.interrupted.store(true, Ordering::SeqCst);
    }

    /// The configuration in use.
    pub fn config(&self) -> &PipelineConfig {
        &self.cfg
    }

    /// Stops taking frames, processes the frames already sent, then writes
    /// reference.vtk, motion_pattern.vtk, the plots and summary.json.
    pub fn finish(mut self) -> Result<Summary, StreamError> {
        // The prepare thread drains what is queued, then ends; the others follow.
        drop(self.stop.take());
        for (name, t) in self.threads.drain(..) {
            t.join()
                .map_err(|_| StreamError::Thread(format!("{name} thread panicked")))?;
        }
        let fin = self
            .join
            .take()
            .ok_or_else(|| StreamError::Thread("finished twice".into()))?
            .join()
            .map_err(|_| StreamError::Thread("join thread panicked".into()))??;
        let notes = self.notes.lock().map(|n| n.clone()).unwrap_or_default();
        sinks::finish(
            &self.cfg,
            &self.out,
            fin,
            notes,
            self.interrupted.load(Ordering::SeqCst),
            self.started.elapsed().as_secs_f64(),
        )
    }
}

/// "N face(s) of the tracked mesh turned over against the reference mesh".
fn turned_over(n: usize) -> String {
    let faces = if n == 1 { "face" } else { "faces" };
    format!("{n} {faces} of the tracked mesh turned over against the reference mesh")
}

fn push_note(notes: &Mutex<Vec<String>>, note: String) {
    tracing::info!("{note}");
    keep_note(notes, note);
}

/// Adds `note` to the summary's notes without logging it (for what the
/// reader has logged as a warning already).
fn keep_note(notes: &Mutex<Vec<String>>, note: String) {
    if let Ok(mut n) = notes.lock() {
        if n.len() + 1 < MAX_NOTES {
            n.push(note);
        } else if n.len() + 1 == MAX_NOTES {
            // The last slot says that the list is cut (an affine moving every
            // frame once filled it with grid notes and cut it silently).
            n.push(format!(
                "further notes are in the log only (the summary keeps {MAX_NOTES})"
            ));
        }
    }
}

/// Reads frames, applies the live policy, cleans masks and extracts surfaces.
fn prepare_loop(
    cfg: &PipelineConfig,
    input: Receiver<Frame>,
    stop: Receiver<()>,
    geo: Sender<GeoItem>,
    trk: Sender<Item>,
    notes: &Mutex<Vec<String>>,
) {
    let mut last_grid: Option<crate::volume::Grid> = None;
    let mut last_touching = false;
    let mut handle = |f: Frame, skipped: bool| -> bool {
        let mut ms = StageMs {
            queue: ms_since(f.created),
            ..StageMs::default()
        };
        let mut cpu = StageMs::default();
        let sw = Stopwatch::start();
        let _s = tracing::debug_span!("prepare", frame = f.index).entered();
        // The reader's warnings about the input (extra bytes after its data)
        // reach a user who reads only the outputs, skipped frame or not.
        if let FramePayload::Image(img) = &f.payload {
            for w in &img.warnings {
                // Once: a 4D file's header warnings come with each volume.
                if !notes.lock().is_ok_and(|n| n.contains(w)) {
                    keep_note(notes, w.clone());
                }
            }
        }
        let cleaned = if skipped {
            None
        } else {
            Some(stages::clean(f.payload, f.source.as_deref(), &cfg.mask).map(Arc::new))
        };
        // The geodesic stage needs only the cleaned mask: it starts now,
        // while this thread extracts the surface for the tracker.
        let mask = cleaned.as_ref().and_then(|c| c.as_ref().ok().cloned());
        if geo
            .send(GeoItem {
                index: f.index,
                mask,
            })
            .is_err()
        {
            return false;
        }
        let kind = match cleaned {
            None => Kind::Skipped,
            Some(Err(e)) => Kind::Failed(e),
            Some(Ok(mask)) => {
                if let Some(g) = last_grid.as_ref().filter(|g| **g != mask.grid) {
                    // Every part that changed (a dims-and-spacing change
                    // once read as a dims change alone).
                    let mut parts = Vec::new();
                    if g.dims != mask.grid.dims {
                        parts.push(format!("{:?} -> {:?} voxels", g.dims, mask.grid.dims));
                    }
                    if g.spacing() != mask.grid.spacing() {
                        parts.push(format!(
                            "spacing {:?} -> {:?} mm",
                            g.spacing(),
                            mask.grid.spacing()
                        ));
                    }
                    if parts.is_empty() {
                        parts.push("orientation or position".to_string());
                    }
                    let change = parts.join(", ");
                    push_note(
                        notes,
                        format!(
                            "frame {}: grid changed ({change}); tracking continues in world \
                             coordinates",
                            f.index
                        ),
                    );
                }
                last_grid = Some(mask.grid.clone());
                // Noted at the first of a run of such frames (the volume check
                // refuses only losses beyond runtime.max_volume_change).
                let touching = mask.touches_border();
                if touching && !last_touching {
                    push_note(
                        notes,
                        format!(
                            "frame {}: the organ touches the image border: it may be cut by \
                             the field of view",
                            f.index
                        ),
                    );
                }
                last_touching = touching;
                match stages::surface(mask, &cfg.track) {
                    Ok(p) => Kind::Ready(Arc::new(p)),
                    Err(e) => Kind::Failed(e),
                }
            }
        };
        (ms.prepare, cpu.prepare) = sw.stop();
        tracing::debug!(
            frame = f.index,
            ms = ms.prepare,
            cpu = cpu.prepare,
            "prepare"
        );
        let item = Item {
            index: f.index,
            time_s: f.time_s,
            source: f.source,
            created: f.created,
            ms,
            cpu,
            kind,
        };
        trk.send(item).is_ok()
    };
    loop {
        let f = select! {
            recv(input) -> f => match f {
                Ok(f) => f,
                Err(_) => return,
            },
            recv(stop) -> _ => {
                // Finish what was sent before the stop (same policy), refuse the rest.
                let pending: Vec<Frame> = input.try_iter().collect();
                drop(input);
                let last = pending.len().saturating_sub(1);
                for (i, f) in pending.into_iter().enumerate() {
                    let skip = cfg.runtime.policy == LivePolicy::Skip && i < last;
                    if !handle(f, skip) {
                        return;
                    }
                }
                return;
            }
        };
        let mut newest = f;
        if cfg.runtime.policy == LivePolicy::Skip {
            // Everything waiting but the newest is skipped (still recorded).
            for next in input.try_iter() {
                let old = std::mem::replace(&mut newest, next);
                if !handle(old, true) {
                    return;
                }
            }
        }
        if !handle(newest, false) {
            return;
        }
    }
}

/// What the join stage sends back upstream.
struct Feedback {
    /// Every geodesic field, once sampled (its arrays are reused).
    recycle: Sender<stages::GeodesicField>,
    /// Whether each frame the tracker tracked came out ok.
    verdicts: Sender<bool>,
    /// Whether the frame whose geodesic solve fixed R came out ok.
    radius_verdicts: Sender<bool>,
}

/// Pairs the tracker and geodesic results of each frame, describes, analyses,
/// writes the per-frame outputs and emits the record.
fn join_loop(
    cfg: &PipelineConfig,
    save: super::SaveMeshes,
    mut outputs: Outputs,
    trk: Receiver<TrackOut>,
    geo: Receiver<GeoOut>,
    back: Feedback,
    records: Sender<FrameRecord>,
) -> Result<Finished, StreamError> {
    let mut describe = DescribeStage::new(&cfg.describe);
    let mut fin = Finished {
        analysis: MotionAnalysis::new(cfg.analysis.clone()),
        frames: 0,
        ok: 0,
        errors: 0,
        skipped: 0,
        latency: LatencyHistogram::default(),
        stages: Default::default(),
        stage_cpu: Default::default(),
        track: RunningStats::default(),
        reanchored: 0,
        flipped_frames: 0,
        reference: None,
        time_range: None,
    };
    for TrackOut { item, tracked } in trk {
        let g = geo
            .recv()
            .map_err(|_| StreamError::Thread("geodesic stage ended early".into()))?;
        debug_assert_eq!(g.index, item.index);
        let mut ms = item.ms;
        ms.geodesic = g.ms;
        let mut cpu = item.cpu;
        cpu.geodesic = g.cpu;
        let mut rec = FrameRecord {
            frame: item.index,
            time_s: item.time_s,
            source: item.source,
            status: Status::Ok,
            error: None,
            latency_ms: 0.0,
            volume_ml: None,
            track_mean_dist_mm: None,
            corr: PerDescriptor::default(),
            resp_hz: None,
            reanchored: false,
            flipped_faces: 0,
            stage_ms: ms,
        };
        let geo = match &g.field {
            Some(Ok(f)) => Some(Ok(f)),
            Some(Err(e)) => Some(Err(format!("geodesic feature: {e}"))),
            None => None,
        };
        let verdict_due = matches!(&tracked, Some(Ok(_)));
        let result: Result<(), String> = match (item.kind, tracked, geo) {
            (Kind::Skipped, ..) => {
                rec.status = Status::Skipped;
                rec.error = Some("skipped: a newer frame was waiting (live policy skip)".into());
                Ok(())
            }
            (Kind::Failed(e), ..) => Err(e),
            (Kind::Tracked(volume_ml), Some(tracked), Some(field)) => {
                rec.volume_ml = Some(volume_ml);
                let sw = Stopwatch::start();
                let r = (|| {
                    let tracked = tracked?;
                    rec.track_mean_dist_mm = Some(tracked.mean_dist_mm);
                    // Also on a frame that fails later (a folded mesh often
                    // puts vertices where the feature is not defined).
                    rec.flipped_faces = tracked.flipped_faces;
                    let field = field?;
                    let maps = {
                        let _s = tracing::debug_span!("describe", frame = item.index).entered();
                        describe.describe(&tracked.mesh, field)?
                    };
                    (rec.stage_ms.describe, cpu.describe) = sw.stop();
                    let sw = Stopwatch::start();
                    let is_reference = maps.is_reference;
                    if let Err(e) = analyse(&mut fin, &mut rec, &tracked, maps, save, &mut outputs)
                    {
                        // A frame that fails is not the reference.
                        if is_reference {
                            describe.forget_reference();
                        }
                        return Err(e);
                    }
                    (rec.stage_ms.analysis, cpu.analysis) = sw.stop();
                    Ok(())
                })();
                r
            }
            (Kind::Ready(_) | Kind::Tracked(_), ..) => Err("internal: stage result missing".into()),
        };
        // Back to the geodesic stage (gone only when the stream is ending).
        if let Some(Ok(field)) = g.field {
            let _ = back.recycle.send(field);
        }
        if let Err(e) = result {
            rec.status = Status::Error;
            rec.error = Some(match rec.flipped_faces {
                0 => e,
                n => format!("{e} ({}: a fold)", turned_over(n)),
            });
        }
        // A frame that failed here is not the tracker's next source.
        if verdict_due {
            let _ = back.verdicts.send(rec.status == Status::Ok);
        }
        if g.fixed_radius {
            let _ = back.radius_verdicts.send(rec.status == Status::Ok);
        }
        rec.latency_ms = ms_since(item.created);
        fin.frames += 1;
        match rec.status {
            Status::Ok => {
                fin.ok += 1;
                fin.latency.record(rec.latency_ms);
                let s = &rec.stage_ms;
                for (h, v) in fin.stages.iter_mut().zip([
                    s.queue, s.prepare, s.geodesic, s.track, s.describe, s.analysis,
                ]) {
                    h.record(v);
                }
                for (h, v) in fin.stage_cpu.iter_mut().zip([
                    0.0,
                    cpu.prepare,
                    cpu.geodesic,
                    cpu.track,
                    cpu.describe,
                    cpu.analysis,
                ]) {
                    h.record(v);
                }
            }
            Status::Error => {
                fin.errors += 1;
                tracing::warn!(
                    frame = rec.frame,
                    "frame error: {}",
                    rec.error.as_deref().unwrap_or("")
                );
            }
            Status::Skipped => fin.skipped += 1,
        }
        fin.time_range = Some(match fin.time_range {
            None => (rec.time_s, rec.time_s),
            Some((a, _)) => (a, rec.time_s),
        });
        outputs.write_record(&rec)?;
        let _ = records.send(rec);
    }
    Ok(fin)
}

/// The analysis step of an ok frame and its mesh output.
fn analyse(
    fin: &mut Finished,
    rec: &mut FrameRecord,
    tracked: &Tracked,
    maps: Maps,
    save: super::SaveMeshes,
    outputs: &mut Outputs,
) -> Result<(), String> {
    // Records before the reference are frames that failed (or were
    // skipped), whatever the files' numbering starts from (1 for many
    // converters: a sequence numbered so lost its first breath interval).
    if fin.reference.is_none() && fin.frames > 0 {
        fin.analysis.reference_not_at_rest();
    }
    let step = fin
        .analysis
        .push(
            rec.time_s,
            PerDescriptor {
                geodesic: &maps.corr.geodesic[..],
                curvature: &maps.corr.curvature[..],
                elongation: &maps.corr.elongation[..],
                distortion: &maps.corr.distortion[..],
            },
        )
        .map_err(|e| format!("analysis: {e}"))?;
    rec.corr = step.corr;
    rec.resp_hz = step.frequency.map(|f| f.hz);
    fin.track.push(tracked.mean_dist_mm);
    rec.reanchored = tracked.reanchored;
    fin.reanchored += usize::from(tracked.reanchored);
    if tracked.flipped_faces > 0 {
        fin.flipped_frames += 1;
        tracing::warn!(
            frame = rec.frame,
            "{} (a fold: the descriptors there are not a correspondence)",
            turned_over(tracked.flipped_faces)
        );
    }
    if fin.reference.is_none() {
        fin.reference = Some((rec.frame, tracked.mesh.clone(), maps.point_data.clone()));
    }
    if save.wants(rec.frame) {
        outputs.write_frame_mesh(rec.frame, &tracked.mesh, &maps.point_data)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The summary keeps at most MAX_NOTES notes, the last saying that the
    /// list is cut (beyond it notes were dropped with no sign).
    #[test]
    fn a_full_notes_list_says_it_is_cut() {
        let notes = Mutex::new(Vec::new());
        for i in 0..MAX_NOTES + 50 {
            keep_note(&notes, format!("note {i}"));
        }
        let n = notes.into_inner().unwrap();
        assert_eq!(n.len(), MAX_NOTES);
        assert_eq!(n[MAX_NOTES - 2], format!("note {}", MAX_NOTES - 2));
        assert_eq!(
            n[MAX_NOTES - 1],
            "further notes are in the log only (the summary keeps 100)"
        );
    }
}
