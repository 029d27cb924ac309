//! Mesh file round trips (VTK ASCII/binary, OBJ, PLY) and rejected inputs.

use organflow::mesh::io::{write_obj, write_ply, write_vtk};
use organflow::mesh::{cube_sphere, read_mesh, write_mesh, PolyMesh};
use organflow::Vec3;
use std::path::Path;

/// Awkward values: non-terminating binary fractions, tiny and huge magnitudes.
fn sample() -> (organflow::mesh::QuadMesh, Vec<f64>, Vec<f64>) {
    let m = cube_sphere(3, 25.123456789, Vec3::new(0.1, -1e-7, 3.3e5));
    let n = m.positions.len();
    let a: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin() / 3.0).collect();
    let b: Vec<f64> = (0..n).map(|i| 1e-300 * i as f64 - 7.5e12).collect();
    (m, a, b)
}

fn faces_of(m: &organflow::mesh::QuadMesh) -> Vec<Vec<u32>> {
    m.topology().quads().iter().map(|q| q.to_vec()).collect()
}

#[test]
fn every_format_round_trips_exactly() {
    // Writers use shortest round-trip decimal (ASCII) or raw doubles (binary):
    // both read back bit for bit, so the comparison is exact equality.
    let dir = tempfile::tempdir().expect("tempdir");
    let (m, a, b) = sample();
    let scalars: [(&str, &[f64]); 2] = [("mean_curvature", &a), ("elongation", &b)];
    for (file, binary, with_scalars) in [
        ("a.vtk", false, true),
        ("b.vtk", true, true),
        ("c.ply", true, true),
        ("d.obj", false, false),
    ] {
        let path = dir.path().join(file);
        let s: &[(&str, &[f64])] = if with_scalars { &scalars } else { &[] };
        write_mesh(&path, &m, s, binary).expect("write");
        let back = read_mesh(&path).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(back.positions, m.positions, "{file} positions");
        assert_eq!(back.faces, faces_of(&m), "{file} faces");
        if with_scalars {
            assert_eq!(back.scalar("mean_curvature"), Some(&a[..]), "{file}");
            assert_eq!(back.scalar("elongation"), Some(&b[..]), "{file}");
        }
        let q = back.to_quad_mesh().expect("quad mesh");
        assert_eq!(q.topology().euler(), 2);
    }
}

#[test]
fn vtk_layout_is_what_paraview_expects() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (m, a, _) = sample();
    let path = dir.path().join("m.vtk");
    write_vtk(&path, &m, &[("geodesic feature", &a)], false).expect("write");
    let text = std::fs::read_to_string(&path).expect("read");
    let n = m.positions.len();
    assert!(text.starts_with("# vtk DataFile Version 3.0\n"));
    assert!(text.contains("DATASET POLYDATA\n"));
    assert!(text.contains(&format!("POINTS {n} double\n")));
    let nq = m.topology().quads().len();
    assert!(text.contains(&format!("POLYGONS {nq} {}\n", 5 * nq)));
    assert!(text.contains(&format!(
        "POINT_DATA {n}\nSCALARS geodesic_feature double 1\nLOOKUP_TABLE default\n"
    )));
    // Binary: big-endian doubles right after the POINTS line.
    let path = dir.path().join("b.vtk");
    write_vtk(&path, &m, &[], true).expect("write");
    let bytes = std::fs::read(&path).expect("read");
    let head = format!("POINTS {n} double\n");
    let at = bytes
        .windows(head.len())
        .position(|w| w == head.as_bytes())
        .expect("points header")
        + head.len();
    let x0 = f64::from_be_bytes(bytes[at..at + 8].try_into().unwrap());
    assert_eq!(x0, m.positions[0].x);
}

#[test]
fn readers_accept_other_polygon_meshes() {
    let dir = tempfile::tempdir().expect("tempdir");
    // OBJ with texture/normal indices, negative indices, a triangle and a pentagon.
    let obj = "# test\no thing\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 2 0\nvt 0 0\nvn 0 0 1\n\
               f 1/1/1 2/1/1 3/1/1\nf -5 -3 -2 -1 4\ns off\n";
    let p = dir.path().join("x.obj");
    std::fs::write(&p, obj).unwrap();
    let m = read_mesh(&p).expect("obj");
    assert_eq!(m.faces, vec![vec![0, 1, 2], vec![0, 2, 3, 4, 3]]);
    // VTK 5.1 OFFSETS/CONNECTIVITY layout (what recent ParaView writes).
    let vtk = "# vtk DataFile Version 5.1\nx\nASCII\nDATASET POLYDATA\nPOINTS 4 float\n\
               0 0 0 1 0 0 1 1 0 0 1 0\nPOLYGONS 3 6\nOFFSETS vtktypeint64\n0 3 6\n\
               CONNECTIVITY vtktypeint64\n0 1 2 0 2 3\nPOINT_DATA 4\nFIELD FieldData 1\n\
               h 1 4 double\n1 2 3 4\n";
    let p = dir.path().join("x.vtk");
    std::fs::write(&p, vtk).unwrap();
    let m = read_mesh(&p).expect("vtk 5.1");
    assert_eq!(m.faces, vec![vec![0, 1, 2], vec![0, 2, 3]]);
    assert_eq!(m.scalar("h"), Some(&[1.0, 2.0, 3.0, 4.0][..]));
    // ASCII PLY with float coordinates and an extra per-vertex property.
    let ply = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
               property float z\nproperty uchar quality\nelement face 1\n\
               property list uchar uint vertex_indices\nend_header\n0 0 0 7\n1 0 0 8\n0 1 0 9\n3 0 1 2\n";
    let p = dir.path().join("x.ply");
    std::fs::write(&p, ply).unwrap();
    let m = read_mesh(&p).expect("ply");
    assert_eq!(m.scalar("quality"), Some(&[7.0, 8.0, 9.0][..]));
    assert!(m.to_quad_mesh().is_err(), "a triangle is not a quad mesh");
}

fn expect_err(path: &Path, bytes: &[u8], needle: &str) {
    std::fs::write(path, bytes).unwrap();
    let e = read_mesh(path).expect_err("must be rejected").to_string();
    assert!(
        e.contains(needle),
        "{}: {e:?} lacks {needle:?}",
        path.display()
    );
    assert!(
        e.contains(&path.display().to_string()),
        "message names the file: {e}"
    );
}

#[test]
fn readers_reject_bad_files_with_messages() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let (m, a, _) = sample();
    for (name, binary) in [("t.vtk", true), ("t.ply", true), ("ta.vtk", false)] {
        let p = d.join(name);
        write_mesh(&p, &m, &[("s", &a)], binary).unwrap();
        let full = std::fs::read(&p).unwrap();
        // Truncated anywhere past the header: an error, never a panic. (ASCII
        // cut inside its very last number reads as a shorter number: the one
        // truncation no text format can detect, so ASCII drops a whole line.)
        let last = if binary {
            full.len() - 9
        } else {
            full[..full.len() - 1]
                .iter()
                .rposition(|&c| c == b'\n')
                .unwrap()
        };
        for cut in [full.len() / 3, full.len() / 2, last] {
            std::fs::write(&p, &full[..cut]).unwrap();
            let e = read_mesh(&p).expect_err("truncated").to_string();
            assert!(
                e.contains("truncat")
                    || e.contains("does not fit")
                    || e.contains("cannot parse")
                    || e.contains("values for"),
                "{name} cut {cut}: {e}"
            );
        }
    }
    expect_err(
        &d.join("g.vtk"),
        b"\x00\x01garbage\xff\xfe",
        "not a VTK legacy file",
    );
    expect_err(&d.join("g.ply"), b"\x89PNG\r\n\x1a\n", "not a PLY file");
    expect_err(&d.join("g.obj"), b"\x00\xff\xfe\x01", "not a text file");
    expect_err(&d.join("h.obj"), b"hello world\n", "not an OBJ statement");
    expect_err(
        &d.join("r.obj"),
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",
        "out of range",
    );
    expect_err(
        &d.join("n.obj"),
        b"v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        "non-finite",
    );
    // Finite but absurd (squares overflow downstream): not millimetres.
    expect_err(
        &d.join("far.obj"),
        b"v 1e200 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        "not a mesh in millimetres",
    );
    expect_err(&d.join("e.obj"), b"", "no vertices");
    let vtk_range = "# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 double\n\
                     0 0 0 1 0 0 0 1 0\nPOLYGONS 1 4\n3 0 1 3\n";
    expect_err(&d.join("r.vtk"), vtk_range.as_bytes(), "uses vertex 3");
    // A count far beyond the file size is refused before allocating.
    let huge =
        "# vtk DataFile Version 3.0\nx\nBINARY\nDATASET POLYDATA\nPOINTS 4000000000000 double\n";
    expect_err(&d.join("huge.vtk"), huge.as_bytes(), "does not fit");
    let huge_ply = "ply\nformat binary_little_endian 1.0\nelement vertex 99999999999\n\
                    property double x\nproperty double y\nproperty double z\nend_header\n";
    expect_err(&d.join("huge.ply"), huge_ply.as_bytes(), "does not fit");
    // A face list claiming 4 billion indices in a tiny file.
    let mut list = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n\
                     property float y\nproperty float z\nelement face 1\n\
                     property list uint int vertex_indices\nend_header\n"
        .to_vec();
    list.extend(std::iter::repeat_n(0u8, 36));
    list.extend(u32::MAX.to_le_bytes());
    expect_err(&d.join("list.ply"), &list, "does not fit");
    let inf = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
               property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
               0 0 inf\n1 0 0\n0 1 0\n3 0 1 2\n";
    expect_err(&d.join("inf.ply"), inf.as_bytes(), "non-finite");
    let unstructured = "# vtk DataFile Version 3.0\nx\nASCII\nDATASET UNSTRUCTURED_GRID\n";
    expect_err(
        &d.join("u.vtk"),
        unstructured.as_bytes(),
        "only DATASET POLYDATA",
    );
    expect_err(&d.join("x.stl"), b"solid", "unknown mesh format");
    expect_err(&d.join("e.vtk"), b"", "not a VTK legacy file");
    let no_pts = "# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\n";
    expect_err(&d.join("p.vtk"), no_pts.as_bytes(), "no POINTS");
}

#[test]
fn writers_report_unwritable_paths_and_bad_scalars() {
    let (m, a, _) = sample();
    let p = Path::new("/nonexistent-dir/organflow/m.vtk");
    let e = write_vtk(p, &m, &[], false)
        .expect_err("unwritable")
        .to_string();
    assert!(
        e.contains("cannot create") && e.contains("/nonexistent-dir"),
        "{e}"
    );
    let dir = tempfile::tempdir().expect("tempdir");
    let short = &a[..3];
    let e = write_ply(&dir.path().join("s.ply"), &m, &[("s", short)])
        .expect_err("length mismatch")
        .to_string();
    assert!(e.contains("has 3 values"), "{e}");
    assert!(write_obj(&dir.path().join("ok.obj"), &m).is_ok());
    let e = write_mesh(&dir.path().join("m.stl"), &m, &[], false).expect_err("format");
    assert!(e.to_string().contains("unknown mesh format"));
    // A PolyMesh with a triangle converts to triangles but not to quads.
    let pm = PolyMesh {
        positions: vec![Vec3::zeros(), Vec3::x(), Vec3::y()],
        faces: vec![vec![0, 1, 2]],
        scalars: vec![],
    };
    assert_eq!(pm.to_tri_mesh().triangles, vec![[0, 1, 2]]);
    assert!(pm
        .to_quad_mesh()
        .unwrap_err()
        .to_string()
        .contains("needs 4"));
}

/// MeshLab writes wedge texture coordinates as a float list on faces
/// (`property list uchar float texcoord`); it was read as vertex indices
/// ("invalid vertex index 0.5"). The indices come from `vertex_indices`
/// whichever side of it the other list is, in ASCII and binary.
#[test]
fn ply_face_float_lists_are_skipped() {
    let dir = tempfile::tempdir().expect("tempdir");
    let quads = [[0u32, 1, 2, 3], [3, 2, 1, 0]];
    let tex = [0.5f32, 0.25, 0.75, 0.125, 1.5, 2.5, 0.5, 0.0];
    for tex_first in [false, true] {
        let list = "property list uchar int vertex_indices\n";
        let texp = "property list uchar float texcoord\n";
        let face_props = if tex_first {
            format!("{texp}{list}")
        } else {
            format!("{list}{texp}")
        };
        let header = |format: &str| {
            format!(
                "ply\nformat {format} 1.0\nelement vertex 4\nproperty double x\n\
                 property double y\nproperty double z\nelement face 2\n{face_props}end_header\n"
            )
        };
        let corners = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ];
        // ASCII.
        let mut text = header("ascii");
        for c in &corners {
            text += &format!("{} {} {}\n", c[0], c[1], c[2]);
        }
        for q in &quads {
            let idx = format!("4 {} {} {} {}", q[0], q[1], q[2], q[3]);
            let t = format!("8 {}", tex.map(|t| t.to_string()).join(" "));
            text += &if tex_first {
                format!("{t} {idx}\n")
            } else {
                format!("{idx} {t}\n")
            };
        }
        // Binary little-endian.
        let mut bin = header("binary_little_endian").into_bytes();
        for c in &corners {
            for v in c {
                bin.extend_from_slice(&f64::to_le_bytes(*v));
            }
        }
        for q in &quads {
            let mut idx = vec![4u8];
            q.iter()
                .for_each(|i| idx.extend_from_slice(&(*i as i32).to_le_bytes()));
            let mut t = vec![8u8];
            tex.iter()
                .for_each(|v| t.extend_from_slice(&v.to_le_bytes()));
            let (a, b) = if tex_first { (t, idx) } else { (idx, t) };
            bin.extend_from_slice(&a);
            bin.extend_from_slice(&b);
        }
        for (name, bytes) in [("a.ply", text.into_bytes()), ("b.ply", bin)] {
            let p = dir.path().join(name);
            std::fs::write(&p, bytes).unwrap();
            let m = read_mesh(&p).unwrap_or_else(|e| panic!("{name} (tex first {tex_first}): {e}"));
            assert_eq!(m.faces, quads.map(|q| q.to_vec()).to_vec(), "{name}");
            assert_eq!(m.positions.len(), 4);
        }
    }
}

/// A UTF-8 byte order mark (some Windows exporters) and backslash line
/// continuations (OBJ spec) are read; they were "not an OBJ statement" and
/// "bad face index".
#[test]
fn obj_with_bom_and_line_continuations_reads() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("x.obj");
    let text = "\u{feff}# made on Windows\nv 0 0 0\nv 1 0 \\\n 0\nv 1 1 0\nv 0 1 0\nf 1 2 \\\n3 \\\n 4\nf 4 3 2 1\n";
    std::fs::write(&p, text).unwrap();
    let m = read_mesh(&p).expect("bom and continuations");
    assert_eq!(m.positions.len(), 4);
    assert_eq!(m.positions[1], Vec3::new(1.0, 0.0, 0.0));
    assert_eq!(m.faces, vec![vec![0, 1, 2, 3], vec![3, 2, 1, 0]]);
    // Line numbers in messages stay those of the file.
    let bad = "v 0 0 0\nv 1 0 0\nf 1 \\\n 2\nf 1 x\n";
    expect_err(&p, bad.as_bytes(), "line 5: bad face index \"x\"");
}
