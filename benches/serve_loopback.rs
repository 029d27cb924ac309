//! Per-frame round trip over loopback with a consumer that does no work: the
//! latency `organflow serve` adds to the pipeline's (issue #8: <= 5 ms).
//! Client sends one u16 volume, waits for its `INFO` reply; compared with
//! decoding the same frame from NIfTI bytes (replay's equivalent step).
//! Run: `cargo bench --bench serve_loopback -- --warm-up-time 1 --measurement-time 3`.

#[path = "../tests/serve_common/mod.rs"]
mod serve_common;

use criterion::{criterion_group, criterion_main, Criterion};
use organflow::protocol::{
    mrd_from_volume, read_message, write_message, DataType, ImageHeader, Limits, Message,
};
use organflow::volume::{Grid, Volume};
use organflow::Vec3;
use serve_common::{Client, TestServer};
use std::io::BufReader;
use std::time::Duration;

fn round_trip(c: &mut Criterion) {
    let server = TestServer::start_with(1, Duration::from_secs(30), false);
    let mut client = Client::connect(server.addr);
    let reader_stream = client.stream.try_clone().unwrap();
    let mut reader = BufReader::new(reader_stream);
    let limits = Limits::default();
    let mut group = c.benchmark_group("serve_loopback");
    // 64^3 ~ a bladder at 1.5 mm; 96^3 ~ at 1 mm with margin.
    for n in [64usize, 96] {
        let grid = Grid::axis_aligned([n; 3], [1.0; 3], Vec3::zeros());
        let mut v = Volume::filled(grid, 0u8);
        v.data.indexed_iter_mut().for_each(|((i, j, k), x)| {
            let d = |a: usize| a as f64 - n as f64 / 2.0;
            *x = (d(i).powi(2) + d(j).powi(2) + d(k).powi(2) < (n as f64 / 3.0).powi(2)) as u8;
        });
        let msg =
            Message::Image(mrd_from_volume(&v, DataType::UShort, ImageHeader::default()).unwrap());
        let mut bytes = Vec::new();
        write_message(&mut bytes, &msg).unwrap();
        // Baseline: what replay spends turning the same frame's NIfTI bytes
        // into the same `Image` (the part serve replaces, not adds).
        let nifti = organflow::volume::nifti_io::encode_volume(&v);
        let path = std::path::Path::new("frame.nii");
        group.bench_function(format!("nifti_decode_{n}^3"), |b| {
            b.iter(|| organflow::volume::nifti_io::read_image_bytes(path, &nifti).unwrap())
        });
        group.bench_function(format!("mrd_round_trip_u16_{n}^3"), |b| {
            b.iter(|| {
                client.send_raw(&bytes);
                match read_message(&mut reader, &limits).unwrap() {
                    Some(Message::Text(t)) if t.starts_with("INFO ") => {}
                    other => panic!("unexpected reply {other:?}"),
                }
            })
        });
    }
    group.finish();
    client.send(&Message::Close);
}

criterion_group!(benches, round_trip);
criterion_main!(benches);
