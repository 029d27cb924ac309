//! Cross-check with the reference Python implementation (`ismrmrd` on PyPI):
//! its ProtocolSerializer streams to our server, and its ProtocolDeserializer
//! reads our encoding. Skipped (with a note on stderr) when `python3 -c
//! "import ismrmrd"` fails; `.ci/run` installs the package when it can.

mod serve_common;

use organflow::protocol::{write_message, DataType, ImageHeader, Message, MrdImage};
use organflow::Vec3;
use serve_common::{texts, TestServer};
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

fn python_ismrmrd() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import ismrmrd"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        eprintln!("skipped: python3 with the ismrmrd package is not available");
    }
    ok
}

fn script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/serve_ismrmrd.py")
}

fn run_script(args: &[&str]) -> serde_json::Value {
    let out = Command::new("python3")
        .arg(script())
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn python_ismrmrd_client_is_served() {
    if !python_ismrmrd() {
        return;
    }
    let server = TestServer::start(1, Duration::from_secs(5));
    let port = server.addr.port().to_string();
    let out = run_script(&["client", "127.0.0.1", &port]);
    let replies: Vec<Message> = out["replies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| Message::Text(t.as_str().unwrap().to_string()))
        .chain([Message::Close])
        .collect();
    let (info, other, _) = texts(&replies);
    assert_eq!(info.len(), 3, "{info:?}");
    assert_eq!(other.len(), 1, "{other:?}");
    let frames = server.frames_of(0);
    assert_eq!(frames.len(), 3);
    // Constants of tests/serve_ismrmrd.py: 20x18x16 ball at (9, 8, 7) radius 6,
    // fov (30, 27, 32) -> spacing (1.5, 1.5, 2); stamps 50 ticks apart.
    for (n, f) in frames.iter().enumerate() {
        assert!((f.time_s - n as f64 * 0.125).abs() < 1e-9, "{}", f.time_s);
        let im = f.payload.as_ref().unwrap();
        assert_eq!(im.volume.grid.dims, [20, 18, 16]);
        for ((i, j, k), &v) in im.volume.data.indexed_iter() {
            let d2 = (i as i64 - 9).pow(2) + (j as i64 - 8).pow(2) + (k as i64 - 7).pow(2);
            assert_eq!(v, if d2 <= 36 { 1.0 } else { 0.0 }, "voxel {i} {j} {k}");
        }
        let g = &im.volume.grid;
        // RAS = (-L, -P, S): read (0,1,0) LPS -> (0,-1,0) RAS; phase (-1,0,0) -> (1,0,0).
        let cols = [
            Vec3::new(0.0, -1.5, 0.0),
            Vec3::new(1.5, 0.0, 0.0),
            Vec3::new(0.0, 0.0, 2.0),
        ];
        for (a, c) in cols.iter().enumerate() {
            let got = Vec3::new(g.affine[(0, a)], g.affine[(1, a)], g.affine[(2, a)]);
            assert!((got - c).norm() < 1e-6, "axis {a}: {got}");
        }
        let centre = g.to_world(Vec3::new(9.5, 8.5, 7.5));
        assert!(
            (centre - Vec3::new(-12.5, 7.25, 40.0)).norm() < 1e-5,
            "{centre}"
        );
    }
    let count = frames[0].payload.as_ref().unwrap().volume.data.sum();
    assert_eq!(count as u64, out["voxels_set"].as_u64().unwrap());
}

#[test]
fn python_ismrmrd_reads_our_messages() {
    if !python_ismrmrd() {
        return;
    }
    let header = ImageHeader {
        version: 1,
        data_type: DataType::Float.code(),
        flags: 1 << 40 | 3,
        measurement_uid: 4242,
        matrix_size: [3, 2, 4],
        field_of_view: [3.5, 2.25, 8.0],
        channels: 1,
        position: [-1.5, 2.75, 100.125],
        read_dir: [0.0, 0.0, 1.0],
        phase_dir: [1.0, 0.0, 0.0],
        slice_dir: [0.0, 1.0, 0.0],
        patient_table_position: [0.5, -0.5, -1200.0],
        average: 1,
        slice: 2,
        contrast: 3,
        phase: 4,
        repetition: 5,
        set: 6,
        acquisition_time_stamp: 987_654_321,
        physiology_time_stamp: [11, 22, 33],
        image_type: 1,
        image_index: 17,
        image_series_index: 3,
        user_int: [-1, 2, -3, 4, -5, 6, -7, 8],
        user_float: [0.25, -0.5, 1.5, 2.0, -4.0, 8.5, 0.125, 3.0],
        attribute_string_len: 0,
    };
    let attributes =
        "<ismrmrdMeta><meta><name>Organ</name><value>bladder</value></meta></ismrmrdMeta>";
    let values: Vec<f32> = (0..24).map(|v| v as f32 * 0.5 - 3.0).collect();
    let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let img = MrdImage {
        header: ImageHeader {
            attribute_string_len: attributes.len() as u32,
            ..header
        },
        attributes: attributes.into(),
        data,
    };
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("stream.mrd");
    let mut bytes = Vec::new();
    for m in [
        Message::ConfigFile("organflow".into()),
        Message::Text("INFO {\"index\":0}".into()),
        Message::Image(img.clone()),
        Message::Close,
    ] {
        write_message(&mut bytes, &m).unwrap();
    }
    std::fs::write(&path, bytes).unwrap();
    let out = run_script(&["decode", path.to_str().unwrap()]);
    let msgs = out.as_array().unwrap();
    assert_eq!(msgs.len(), 3, "{out}");
    assert_eq!(msgs[0]["config_file"], "organflow");
    assert_eq!(msgs[1]["text"], "INFO {\"index\":0}");
    let h = &msgs[2]["image"];
    let h0 = img.header;
    let expect = serde_json::json!({
        "version": h0.version, "data_type": h0.data_type, "flags": h0.flags,
        "measurement_uid": h0.measurement_uid, "matrix_size": h0.matrix_size,
        "field_of_view": h0.field_of_view, "channels": h0.channels,
        "position": h0.position, "read_dir": h0.read_dir, "phase_dir": h0.phase_dir,
        "slice_dir": h0.slice_dir, "patient_table_position": h0.patient_table_position,
        "average": h0.average, "slice": h0.slice, "contrast": h0.contrast,
        "phase": h0.phase, "repetition": h0.repetition, "set": h0.set,
        "acquisition_time_stamp": h0.acquisition_time_stamp,
        "physiology_time_stamp": h0.physiology_time_stamp, "image_type": h0.image_type,
        "image_index": h0.image_index, "image_series_index": h0.image_series_index,
        "user_int": h0.user_int, "user_float": h0.user_float,
        "attribute_string_len": h0.attribute_string_len,
    });
    assert_eq!(h, &expect);
    assert_eq!(msgs[2]["meta"]["Organ"], "bladder");
    let got: Vec<f64> = msgs[2]["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let want: Vec<f64> = values.iter().map(|&v| v as f64).collect();
    assert_eq!(got, want);
}
