//! The committed fixtures are what fixtures/README.md's command lines produce.

use organflow::simulate::{Pathology, SimConfig, Simulator, Truth};
use organflow::volume::read_image;
use std::path::Path;

fn fixture(p: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(p)
}

/// Compares every committed frame (decoded, so the gzip level does not
/// matter) and the truth with a fresh simulation of the same configuration.
fn check(dir: &str, cfg: SimConfig) {
    let sim = Simulator::new(cfg).unwrap();
    let truth: Truth =
        serde_json::from_str(&std::fs::read_to_string(fixture(dir).join("truth.json")).unwrap())
            .unwrap();
    assert_eq!(truth.n_frames, sim.n_frames());
    assert_eq!(truth.rest_frames, sim.truth().rest_frames);
    assert_eq!(truth.grid_dims, sim.grid().dims);
    for i in 0..sim.n_frames() {
        let img = read_image(&fixture(dir).join(format!("frame_{i:04}.nii.gz"))).unwrap();
        let want = sim.frame(i).unwrap();
        assert_eq!(img.volume.grid.dims, want.grid.dims);
        let same = img
            .volume
            .data
            .iter()
            .zip(want.data.iter())
            .all(|(a, &b)| *a == b as f64);
        assert!(same, "{dir} frame {i} differs from the simulator");
    }
}

#[test]
fn breath_small_matches_its_command() {
    check(
        "breath_small",
        SimConfig {
            spacing: [2.0; 3],
            breath_hz: 0.5,
            cycles: 2,
            jitter: 0.0,
            ..SimConfig::default()
        },
    );
}

#[test]
fn breath_sag_small_matches_its_command() {
    check(
        "breath_sag_small",
        SimConfig {
            spacing: [2.0; 3],
            breath_hz: 0.5,
            cycles: 2,
            pathology: Some(Pathology::Sag),
            noise: 0.02,
            seed: 1,
            ..SimConfig::default()
        },
    );
}

#[test]
fn corrupt_fixtures_are_what_they_claim() {
    let e = read_image(&fixture("corrupt/truncated.nii.gz"));
    assert!(e.is_err(), "a truncated gzip stream must not read");
    let img = read_image(&fixture("corrupt/empty_mask.nii.gz")).unwrap();
    assert_eq!(img.volume.grid.dims, [41, 35, 33]);
    assert!(img.volume.data.iter().all(|&v| v == 0.0));
}
