//! End to end: simulated subjects streamed through the full pipeline
//! (stream::Pipeline) into run directories, then compared. Ignored by default
//! (each subject streams dozens of frames through geodesic + tracking, tens of
//! seconds on a loaded 2-core machine); run with
//! `cargo test --release --test compare_pipeline -- --ignored`.

use organflow::compare::matrices::mean_distances;
use organflow::compare::{compare_runs, CompareConfig};
use organflow::simulate::{Pathology, SimConfig, Simulator};
use organflow::stream::{Frame, FramePayload, OutputOptions, Pipeline, PipelineConfig, SaveMeshes};
use std::path::{Path, PathBuf};

/// Streams one simulated subject (two breaths at 0.5 Hz, 8 fps) into `dir`.
fn run_subject(dir: &Path, seed: u64, depth: f64, pathology: Option<Pathology>) {
    let sim = Simulator::new(SimConfig {
        cycles: 2,
        breath_hz: 0.5,
        depth,
        seed,
        pathology,
        ..SimConfig::default()
    })
    .unwrap();
    let out = OutputOptions {
        out_dir: dir.to_path_buf(),
        save_meshes: SaveMeshes::None,
        plots: false,
    };
    let pipeline = Pipeline::start(PipelineConfig::default(), out).unwrap();
    let tx = pipeline.sender();
    for i in 0..sim.n_frames() {
        let mask = sim.frame(i).unwrap();
        tx.send(Frame::new(
            i,
            i as f64 / sim.config().fps,
            FramePayload::Mask(mask),
        ))
        .unwrap();
    }
    drop(tx);
    pipeline.finish().unwrap();
}

#[test]
#[ignore = "streams 4 simulated subjects through the full pipeline (slow)"]
fn sagging_subject_stands_out_end_to_end() {
    let root = tempfile::tempdir().unwrap();
    let subjects: [(&str, u64, f64, Option<Pathology>); 4] = [
        ("normal1", 1, 1.0, None),
        ("normal2", 2, 0.9, None),
        ("normal3", 3, 1.1, None),
        ("sag", 4, 1.0, Some(Pathology::Sag)),
    ];
    let dirs: Vec<PathBuf> = subjects
        .iter()
        .map(|&(name, seed, depth, pathology)| {
            let dir = root.path().join(name);
            run_subject(&dir, seed, depth, pathology);
            dir
        })
        .collect();
    let c = compare_runs(&dirs, None, &CompareConfig::default()).unwrap();
    let depth = mean_distances(&c.depth["geodesic"]);
    println!("geodesic depth mean distances {depth:?}");
    if let Some(s) = c.sphere.get("geodesic") {
        println!("geodesic sphere mean distances {:?}", mean_distances(s));
    }
    for s in &c.subjects {
        println!(
            "{}: depth {:?} sphere used {:?}",
            s.label, s.depth, s.sphere.used
        );
    }
    assert!(depth[..3].iter().all(|&m| m < depth[3]), "{depth:?}");
}
