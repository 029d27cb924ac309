//! The MRD server with a recording consumer: decoding of a simulated sequence
//! (checked against NIfTI files of the same frames), every sample type, skipped
//! messages, the malformed-stream cases of issue #8 and the session bound.

mod serve_common;

use organflow::protocol::{mrd_from_volume, DataType, ImageHeader, Message, MrdImage};
use organflow::volume::{read_image, write_volume, Grid, Mask, Volume};
use organflow::Vec3;
use serve_common::{frame_mask, texts, Client, FakeRecord, TestServer, FPS};
use std::time::Duration;

fn image_msg<T: Copy + Into<f64>>(v: &Volume<T>, dt: DataType, stamp: u32) -> Message {
    let h = ImageHeader {
        acquisition_time_stamp: stamp,
        ..Default::default()
    };
    Message::Image(mrd_from_volume(v, dt, h).unwrap())
}

fn le16(b: &mut [u8], at: usize, v: u16) {
    b[at..at + 2].copy_from_slice(&v.to_le_bytes());
}

#[test]
fn simulated_sequence_matches_nifti_frames_and_replies_records() {
    let server = TestServer::start(2, Duration::from_secs(5));
    let mut c = Client::connect(server.addr);
    c.send(&Message::ConfigFile("organflow".into()));
    c.send(&Message::MetadataXml("<ismrmrdHeader/>".into()));
    let n = 6;
    let masks: Vec<Mask> = (0..n).map(frame_mask).collect();
    for (i, m) in masks.iter().enumerate() {
        if i == 3 {
            // A raw acquisition (4 samples, 2 channels, 2D trajectory) and a
            // waveform (3 samples x 2 channels) are skipped by their lengths.
            let mut acq = 1008u16.to_le_bytes().to_vec();
            let mut h = vec![0u8; 340];
            le16(&mut h, 34, 4);
            le16(&mut h, 38, 2);
            le16(&mut h, 176, 2);
            acq.extend(h);
            acq.extend(vec![7u8; 4 * 2 * 4 + 4 * 2 * 8]);
            let mut wav = 1026u16.to_le_bytes().to_vec();
            let mut h = vec![0u8; 40];
            le16(&mut h, 28, 3);
            le16(&mut h, 30, 2);
            wav.extend(h);
            wav.extend(vec![9u8; 3 * 2 * 4]);
            c.send_raw(&acq);
            c.send_raw(&wav);
            c.send(&Message::Text("client log line".into()));
        }
        // Stamps 50 ticks (125 ms) apart starting at 40000 ticks: times i / 8 s.
        c.send(&image_msg(m, DataType::UShort, 40_000 + 50 * i as u32));
    }
    c.send(&Message::Close);
    let replies = c.replies();
    let (info, other, closed) = texts(&replies);
    assert!(closed, "no CLOSE in {replies:?}");
    assert_eq!(info.len(), n);
    for (i, line) in info.iter().enumerate() {
        let expect = FakeRecord {
            index: i,
            time_s: i as f64 / FPS,
            voxels_set: Some(masks[i].count()),
            error: None,
        };
        let got: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(got, serde_json::to_value(&expect).unwrap(), "frame {i}");
    }
    assert_eq!(other.len(), 1, "{other:?}");
    let summary: serde_json::Value = serde_json::from_str(&other[0]).unwrap();
    assert_eq!(summary["frames"], n);
    assert_eq!(summary["errors"], 0);
    // The stamps' rate is named (the configured fps only times unstamped frames).
    let notes = summary["notes"].to_string();
    assert!(
        notes.contains("6 stamped frames at 8.000 frames/s"),
        "{notes}"
    );

    // Each decoded frame equals what read_image gives for a NIfTI of the same
    // mask: same samples, and the same affine up to the f32 storage of both
    // formats (coordinates ~30 mm -> ~1e-5 mm rounding).
    let tmp = tempfile::tempdir().unwrap();
    let frames = server.frames_of(0);
    assert_eq!(frames.len(), n);
    for (i, f) in frames.iter().enumerate() {
        let path = tmp.path().join(format!("frame_{i}.nii"));
        write_volume(&path, &masks[i]).unwrap();
        let nifti = read_image(&path).unwrap();
        let got = f.payload.as_ref().unwrap();
        assert_eq!(got.volume.grid.dims, nifti.volume.grid.dims);
        let d = (got.volume.grid.affine - nifti.volume.grid.affine)
            .abs()
            .max();
        assert!(d < 1e-4, "frame {i}: affines differ by {d}");
        assert_eq!(got.volume.data, nifti.volume.data, "frame {i}");
    }
    assert!(server.out_path().join("session_0001").is_dir());
}

#[test]
fn every_real_sample_type_decodes_to_the_same_values() {
    let server = TestServer::start(1, Duration::from_secs(5));
    let grid = Grid::axis_aligned([4, 5, 6], [1.0, 2.0, 3.0], Vec3::new(-1.0, 2.0, 5.0));
    let mut v = Volume::filled(grid, 0f64);
    for ((i, j, k), x) in v.data.indexed_iter_mut() {
        *x = (i + 2 * j + 3 * k) as f64; // 0..=26: exact in every type
    }
    let types = [
        DataType::UShort,
        DataType::Short,
        DataType::UInt,
        DataType::Int,
        DataType::Float,
        DataType::Double,
    ];
    let mut c = Client::connect(server.addr);
    for dt in types {
        c.send(&image_msg(&v, dt, 0));
    }
    c.send(&Message::Close);
    let (info, _, closed) = texts(&c.replies());
    assert!(closed);
    assert_eq!(info.len(), types.len());
    let frames = server.frames_of(0);
    for (f, dt) in frames.iter().zip(types) {
        let im = f.payload.as_ref().unwrap();
        assert_eq!(im.volume.data, v.data, "{dt:?}");
        let d = (im.volume.grid.affine - v.grid.affine).abs().max();
        assert!(d < 1e-5, "{dt:?}: affine off by {d}");
    }
    // No time stamps: index / fps.
    assert!((frames[5].time_s - 5.0 / FPS).abs() < 1e-12);
}

/// A small valid u16 image message.
fn small_image(dt: DataType, matrix: [u16; 3]) -> MrdImage {
    let grid = Grid::axis_aligned(matrix.map(|n| n as usize), [1.0; 3], Vec3::zeros());
    let mut img = mrd_from_volume(
        &Volume::filled(grid, 1u8),
        DataType::UShort,
        ImageHeader::default(),
    )
    .unwrap();
    img.header.data_type = dt.code();
    img.data = vec![0u8; img.header.sample_count() as usize * dt.sample_bytes()];
    img
}

fn encoded(msg: &Message) -> Vec<u8> {
    let mut b = Vec::new();
    organflow::protocol::write_message(&mut b, msg).unwrap();
    b
}

#[test]
fn malformed_streams_end_the_session_with_a_reason_and_the_server_keeps_serving() {
    let server = TestServer::start(2, Duration::from_millis(300));
    let good = encoded(&Message::Image(small_image(DataType::UShort, [4, 4, 4])));
    let header_only = |h: ImageHeader| {
        let mut b = 1022u16.to_le_bytes().to_vec();
        b.extend(h.to_bytes());
        b
    };
    let valid_header = small_image(DataType::UShort, [4, 4, 4]).header;
    let mut cases: Vec<(&str, Vec<u8>, &str)> = Vec::new();
    cases.push((
        "unknown id",
        999u16.to_le_bytes().to_vec(),
        "unknown MRD message id 999",
    ));
    cases.push((
        "truncated header",
        good[..100].to_vec(),
        "truncated stream: image header",
    ));
    let mut b = header_only(valid_header);
    b.extend(1000u64.to_le_bytes());
    b.extend([b'x'; 10]);
    cases.push((
        "attribute beyond stream",
        b,
        "image attributes: 10 of 1000 bytes",
    ));
    let mut b = header_only(valid_header);
    b.extend((17u64 << 20).to_le_bytes());
    cases.push((
        "attribute over 16 MiB",
        b,
        "image attributes length 17825792 exceeds the limit 16777216",
    ));
    let mut b = 5u16.to_le_bytes().to_vec();
    b.extend((20u32 << 20).to_le_bytes());
    cases.push(("text over bound", b, "TEXT length 20971520 exceeds"));
    let mut big = valid_header;
    big.matrix_size = [1024, 1024, 512];
    let mut b = header_only(big);
    b.extend(0u64.to_le_bytes());
    cases.push((
        "over 2^28 voxels",
        b,
        "image voxels x channels length 536870912 exceeds the limit 268435456",
    ));
    let cx = encoded(&Message::Image(small_image(DataType::CxFloat, [4, 4, 4])));
    cases.push(("complex", cx, "complex data"));
    let flat = encoded(&Message::Image(small_image(DataType::UShort, [4, 4, 1])));
    cases.push(("2D", flat, "2D image"));
    let mut odd = valid_header;
    odd.data_type = 9;
    let mut b = header_only(odd);
    b.extend(0u64.to_le_bytes());
    cases.push(("unknown data type", b, "unknown MRD image data_type 9"));
    cases.push(("silent client", Vec::new(), "read timeout"));

    for (n, (name, bytes, expect)) in cases.iter().enumerate() {
        let mut c = Client::connect(server.addr);
        c.send_raw(&good);
        c.send_raw(bytes);
        if *name != "silent client" {
            c.finish_sending();
        }
        let replies = c.replies();
        let (info, other, closed) = texts(&replies);
        assert!(closed, "{name}: {replies:?}");
        assert_eq!(info.len(), 2, "{name}: {info:?}");
        let last: serde_json::Value = serde_json::from_str(&info[1]).unwrap();
        let err = last["error"].as_str().unwrap_or_default();
        assert!(err.contains(expect), "{name}: error record {err:?}");
        assert_eq!(other.len(), 2, "{name}: {other:?}");
        assert!(
            other[0].starts_with("ERROR ") && other[0].contains(expect),
            "{name}: {other:?}"
        );
        let summary: serde_json::Value = serde_json::from_str(&other[1]).unwrap();
        assert_eq!(summary["frames"], 2, "{name}");
        assert_eq!(summary["errors"], 1, "{name}");
        assert_eq!(server.frames_of(n).len(), 2, "{name}");
    }

    // A client that vanishes mid-image: nobody to reply to, but the session
    // records the error and ends.
    let n = cases.len();
    {
        let mut c = Client::connect(server.addr);
        c.send_raw(&good);
        c.send_raw(&good[..good.len() - 40]);
    }
    let mut frames = Vec::new();
    for _ in 0..500 {
        frames = server.frames_of(n);
        if frames.len() == 2 {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(frames.len(), 2);
    let err = frames[1].payload.as_ref().unwrap_err();
    assert!(err.contains("image data: 88 of 128 bytes"), "{err}");

    // Still serving.
    let mut c = Client::connect(server.addr);
    c.send_raw(&good);
    c.send(&Message::Close);
    let (info, other, closed) = texts(&c.replies());
    assert!(
        closed && info.len() == 1 && other.len() == 1,
        "{info:?} {other:?}"
    );
}

#[test]
fn sessions_beyond_the_bound_are_refused_and_later_ones_served() {
    let server = TestServer::start(1, Duration::from_secs(5));
    let good = encoded(&Message::Image(small_image(DataType::UShort, [4, 4, 4])));
    let mut a = Client::connect(server.addr);
    a.send_raw(&good);
    server.frames_of(0); // waits until A's session exists
    let mut b = Client::connect(server.addr);
    b.send(&Message::Close);
    let replies = b.replies();
    let (_, other, closed) = texts(&replies);
    assert!(closed);
    assert_eq!(
        other,
        ["ERROR server busy: 1 session running (--max-sessions 1)"]
    );
    // A client that streams its images before reading anything, as
    // python-ismrmrd-server's client does, sends them all after the refusal
    // (the server reads them to the client's CLOSE, and only then closes:
    // a CLOSE before makes that client's reader shut the socket under its
    // sender, a broken pipe).
    let mut b2 = Client::connect(server.addr);
    std::thread::sleep(Duration::from_millis(300));
    for _ in 0..20 {
        b2.send_raw(&good);
    }
    b2.send(&Message::Close);
    let (_, other, closed) = texts(&b2.replies());
    assert!(closed && other[0].contains("server busy"), "{other:?}");
    a.send(&Message::Close);
    let (info, _, closed) = texts(&a.replies());
    assert!(closed && info.len() == 1);
    // A's slot frees right after its CLOSE reply; retry briefly until it has.
    for attempt in 0..100 {
        let mut c = Client::connect(server.addr);
        c.send_raw(&good);
        c.send_raw(&encoded(&Message::Close));
        let (info, other, _) = texts(&c.replies());
        if info.len() == 1 {
            assert!(!other[0].starts_with("ERROR"));
            break;
        }
        assert!(attempt < 99, "never served again: {other:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(server.out_path().join("session_0002").is_dir());
}

#[test]
fn a_refused_client_gets_close_after_its_own_close_or_its_silence() {
    // max_sessions 0: every connection is refused.
    let server = TestServer::start(0, Duration::from_millis(300));
    let mut a = Client::connect(server.addr);
    a.send(&Message::Close);
    let (_, other, closed) = texts(&a.replies());
    assert!(
        closed && other.len() == 1 && other[0].contains("server busy"),
        "{other:?}"
    );
    // A client that sends nothing gets its CLOSE after the read timeout.
    let t = std::time::Instant::now();
    let mut silent = Client::connect(server.addr);
    let (_, other, closed) = texts(&silent.replies());
    assert!(closed && other[0].contains("server busy"), "{other:?}");
    let waited = t.elapsed();
    assert!(
        waited >= Duration::from_millis(250) && waited < Duration::from_secs(30),
        "{waited:?}"
    );
    assert_eq!(server.session_count(), 0);
}

#[test]
fn a_refused_image_ends_the_session_and_the_stream_is_read_to_its_close() {
    // As python-ismrmrd-server's client streams a file of 2D slices: every
    // image is sent before CLOSE, whatever the server replies meanwhile.
    let server = TestServer::start(2, Duration::from_secs(5));
    let good = encoded(&Message::Image(small_image(DataType::UShort, [4, 4, 4])));
    let flat = encoded(&Message::Image(small_image(DataType::UShort, [4, 4, 1])));
    let mut c = Client::connect(server.addr);
    c.send_raw(&good);
    c.send_raw(&flat);
    // The replies come at once, before the client's CLOSE: both records,
    // the ERROR and the summary.
    let (info, other, closed) = texts(&c.read_n(4));
    assert!(!closed);
    assert_eq!(info.len(), 2, "{info:?}");
    let last: serde_json::Value = serde_json::from_str(&info[1]).unwrap();
    assert!(
        last["error"]
            .as_str()
            .unwrap_or_default()
            .contains("image 1: 2D image"),
        "{last}"
    );
    assert_eq!(other.len(), 2, "{other:?}");
    assert!(other[0].starts_with("ERROR image 1: 2D image"), "{other:?}");
    let summary: serde_json::Value = serde_json::from_str(&other[1]).unwrap();
    assert_eq!(summary["frames"], 2);
    assert_eq!(summary["errors"], 1);
    let notes = summary["notes"].to_string();
    assert!(
        notes.contains("after the refused image was read to its CLOSE, not processed"),
        "{notes}"
    );
    // The rest of the stream is read (no reset under the sender), and CLOSE
    // answers the client's.
    for _ in 0..3 {
        c.send(&Message::Image(small_image(DataType::UShort, [4, 4, 1])));
    }
    c.send(&Message::Text("still here".into()));
    c.send(&Message::Close);
    assert_eq!(c.replies(), [Message::Close]);
    assert_eq!(server.frames_of(0).len(), 2);

    // A client that waits after its last image gets CLOSE after a short
    // silence (2 s), not the session's read timeout (5 s here).
    let mut quiet = Client::connect(server.addr);
    quiet.send_raw(&flat);
    let t = std::time::Instant::now();
    let (_, other, closed) = texts(&quiet.replies());
    let waited = t.elapsed();
    assert!(closed && other.len() == 2, "{other:?}");
    assert!(
        waited >= Duration::from_millis(1500) && waited < Duration::from_millis(4500),
        "{waited:?}"
    );
}

#[test]
fn a_panicking_consumer_ends_only_its_session() {
    let server = TestServer::start(1, Duration::from_secs(5));
    let mut img = small_image(DataType::UShort, [4, 4, 4]);
    img.data[..2].copy_from_slice(&99u16.to_le_bytes());
    let mut c = Client::connect(server.addr);
    c.send_raw(&encoded(&Message::Image(img)));
    let replies = c.replies();
    assert!(!replies.contains(&Message::Close), "{replies:?}");
    // The slot is released after the unwind; retry briefly.
    let good = encoded(&Message::Image(small_image(DataType::UShort, [4, 4, 4])));
    for attempt in 0..100 {
        let mut c = Client::connect(server.addr);
        c.send_raw(&good);
        c.send_raw(&encoded(&Message::Close));
        let (info, _, closed) = texts(&c.replies());
        if closed && info.len() == 1 {
            return;
        }
        assert!(attempt < 99, "server stopped serving");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn stopping_the_server_ends_running_sessions_with_their_summary() {
    // A 30 s read timeout: only the shutdown can end this session quickly.
    let server = TestServer::start(2, Duration::from_secs(30));
    let good = encoded(&Message::Image(small_image(DataType::UShort, [4, 4, 4])));
    let mut c = Client::connect(server.addr);
    c.send_raw(&good);
    for _ in 0..500 {
        if server.frames_of(0).len() == 1 {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    server.request_stop();
    let (info, other, closed) = texts(&c.replies());
    assert!(closed);
    assert_eq!(info.len(), 2, "{info:?}");
    assert_eq!(other[0], "ERROR server shutting down");
    let summary: serde_json::Value = serde_json::from_str(&other[1]).unwrap();
    assert_eq!(summary["frames"], 2);
    assert_eq!(summary["interrupted"], true, "{summary}");
}

#[test]
fn an_image_with_invalid_geometry_is_an_error_record_and_the_session_goes_on() {
    let server = TestServer::start(1, Duration::from_secs(5));
    let mut bad = small_image(DataType::UShort, [4, 4, 4]);
    bad.header.field_of_view = [0.0, 4.0, 4.0];
    let mut c = Client::connect(server.addr);
    c.send(&Message::Image(bad));
    c.send(&Message::Image(small_image(DataType::UShort, [4, 4, 4])));
    c.send(&Message::Close);
    let (info, other, closed) = texts(&c.replies());
    assert!(closed);
    assert_eq!(info.len(), 2);
    let first: serde_json::Value = serde_json::from_str(&info[0]).unwrap();
    assert!(
        first["error"].as_str().unwrap().contains("field_of_view"),
        "{first}"
    );
    let second: serde_json::Value = serde_json::from_str(&info[1]).unwrap();
    assert!(second["error"].is_null(), "{second}");
    assert_eq!(other.len(), 1, "no ERROR reply: {other:?}");
    let summary: serde_json::Value = serde_json::from_str(&other[0]).unwrap();
    assert_eq!(summary["errors"], 1);
}
