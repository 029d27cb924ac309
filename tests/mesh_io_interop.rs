//! Mesh files from other tools: VTK legacy files as VTK 9 / ParaView write
//! them (every attribute section, ASCII and BINARY, versions 4.2 and 5.1) and
//! 3D Slicer's SPACE=RAS / SPACE=LPS coordinate tags.
//!
//! The VTK inputs are built here byte by byte with the layout of
//! vtkDataWriter (VTK 9.7.2: the same cube written by vtkPolyDataWriter was
//! compared section by section). The truth is the cube itself: positions,
//! faces and scalar values are known exactly and must come back bit for bit
//! (doubles are stored verbatim or in shortest round-trip text).

use organflow::mesh::io::{write_obj, write_ply, write_vtk};
use organflow::mesh::{read_mesh, write_mesh, PolyMesh};
use organflow::Vec3;
use std::path::Path;

/// An axis-aligned box, 8 corners, 6 outward quads (no symmetry in x or y,
/// so a sign flip of either is visible).
fn cube() -> (Vec<Vec3>, Vec<Vec<u32>>) {
    let p = [
        [0., 0., 0.],
        [1., 0., 0.],
        [1., 1., 0.],
        [0., 1., 0.],
        [0., 0., 1.],
        [1., 0., 1.],
        [1., 1., 1.],
        [0., 1., 1.],
    ]
    .iter()
    .map(|c| Vec3::new(0.25 + 2.5 * c[0], -1.5 + 2.5 * c[1], 3.0 + 2.5 * c[2]))
    .collect();
    let q = vec![
        vec![0, 3, 2, 1],
        vec![4, 5, 6, 7],
        vec![0, 1, 5, 4],
        vec![2, 3, 7, 6],
        vec![1, 2, 6, 5],
        vec![0, 4, 7, 3],
    ];
    (p, q)
}

/// A legacy VTK file under construction, in vtkDataWriter's layout: ASCII
/// values 9 to a line, binary values big-endian, each array ended by "\n".
struct Vtk {
    bin: bool,
    v51: bool,
    out: Vec<u8>,
}

impl Vtk {
    fn new(v51: bool, bin: bool, title: &str) -> Self {
        let version = if v51 { "5.1" } else { "4.2" };
        let mode = if bin { "BINARY" } else { "ASCII" };
        let mut v = Vtk {
            bin,
            v51,
            out: Vec::new(),
        };
        v.line(&format!(
            "# vtk DataFile Version {version}\n{title}\n{mode}\nDATASET POLYDATA"
        ));
        v
    }

    fn line(&mut self, s: &str) {
        self.out.extend_from_slice(s.as_bytes());
        self.out.push(b'\n');
    }

    /// Numbers: `text` is how the ASCII writer prints each, `be` the
    /// big-endian bytes of the binary writer.
    fn values<T: Copy>(&mut self, v: &[T], text: impl Fn(T) -> String, be: impl Fn(T) -> Vec<u8>) {
        for (i, &x) in v.iter().enumerate() {
            if self.bin {
                self.out.extend(be(x));
            } else {
                self.out.extend(format!("{} ", text(x)).as_bytes());
                if (i + 1) % 9 == 0 {
                    self.out.push(b'\n');
                }
            }
        }
        self.out.push(b'\n');
    }

    fn f64s(&mut self, v: &[f64]) {
        self.values(v, |x| format!("{x:?}"), |x| x.to_be_bytes().to_vec());
    }

    fn f32s(&mut self, v: &[f32]) {
        self.values(v, |x| format!("{x:?}"), |x| x.to_be_bytes().to_vec());
    }

    fn i32s(&mut self, v: &[i32]) {
        self.values(v, |x| x.to_string(), |x| x.to_be_bytes().to_vec());
    }

    fn i64s(&mut self, v: &[i64]) {
        self.values(v, |x| x.to_string(), |x| x.to_be_bytes().to_vec());
    }

    /// Raw bytes (binary) or their floats in [0, 1] (ASCII colour scalars,
    /// lookup tables).
    fn colours(&mut self, v: &[u8]) {
        self.values(v, |x| format!("{}", x as f32 / 255.0), |x| vec![x]);
    }

    /// String arrays: one escaped string per line (ASCII); a length whose
    /// top two bits give its width, then the bytes (binary).
    fn strings(&mut self, v: &[&str]) {
        for s in v {
            if self.bin {
                let n = s.len();
                match n {
                    0..=63 => self.out.push(0xc0 | n as u8),
                    64..=16383 => self.out.extend((0x8000 | n as u16).to_be_bytes()),
                    _ => self.out.extend((0x4000_0000 | n as u32).to_be_bytes()),
                }
                self.out.extend(s.as_bytes());
            } else {
                let enc = s.replace(' ', "%20");
                self.line(&enc);
            }
        }
        self.out.push(b'\n');
    }

    /// METADATA after an array: component names (blank for unnamed ones)
    /// and an INFORMATION key, ended by a blank line.
    fn metadata(&mut self, names: &[&str]) {
        self.line("METADATA\nCOMPONENT_NAMES");
        for n in names {
            self.line(n);
        }
        self.line("INFORMATION 1\nNAME UNITS_LABEL LOCATION vtkDataArray\nDATA mm\n");
    }

    fn mesh(&mut self, p: &[Vec3], faces: &[Vec<u32>]) {
        self.line(&format!("POINTS {} double", p.len()));
        self.f64s(&p.iter().flat_map(|p| [p.x, p.y, p.z]).collect::<Vec<_>>());
        let conn: Vec<i64> = faces.iter().flatten().map(|&v| v as i64).collect();
        if self.v51 {
            self.line(&format!("POLYGONS {} {}", faces.len() + 1, conn.len()));
            let mut offsets = vec![0i64];
            for f in faces {
                offsets.push(offsets[offsets.len() - 1] + f.len() as i64);
            }
            self.line("OFFSETS vtktypeint64");
            self.i64s(&offsets);
            self.line("CONNECTIVITY vtktypeint64");
            self.i64s(&conn);
        } else {
            self.line(&format!(
                "POLYGONS {} {}",
                faces.len(),
                conn.len() + faces.len()
            ));
            let cells: Vec<i32> = faces
                .iter()
                .flat_map(|f| std::iter::once(f.len() as i32).chain(f.iter().map(|&v| v as i32)))
                .collect();
            self.i32s(&cells);
        }
    }
}

/// The 4 flavours VTK 9 writes: (5.1 layout?, binary?).
const FLAVOURS: [(bool, bool); 4] = [(false, false), (false, true), (true, false), (true, true)];

fn read_bytes(dir: &Path, name: &str, bytes: &[u8]) -> Result<PolyMesh, String> {
    let p = dir.join(name);
    std::fs::write(&p, bytes).expect("write test file");
    read_mesh(&p).map_err(|e| e.to_string())
}

/// Per-vertex values that only an exact read reproduces.
fn ramp(n: usize, a: f64, b: f64) -> Vec<f64> {
    (0..n).map(|i| a + b * i as f64 / 7.0).collect()
}

/// Every attribute section a ParaView / VTK 9 polydata file can hold, with
/// the scalars we keep placed between and after the ones we skip.
fn paraview_file(v51: bool, bin: bool) -> Vec<u8> {
    let (p, q) = cube();
    let n = p.len();
    let mut v = Vtk::new(v51, bin, "vtk output");
    // Dataset-level field data before the points (ParaView's TimeValue).
    v.line("FIELD FieldData 2\nTimeValue 1 1 float");
    v.f32s(&[0.125]);
    v.line("note 1 1 string");
    v.strings(&["hello world"]);
    v.mesh(&p, &q);
    // A line and a vertex cell: not polygons, skipped.
    if v51 {
        v.line("LINES 2 3\nOFFSETS vtktypeint64");
        v.i64s(&[0, 3]);
        v.line("CONNECTIVITY vtktypeint64");
        v.i64s(&[0, 1, 2]);
    } else {
        v.line("LINES 1 4");
        v.i32s(&[3, 0, 1, 2]);
    }
    v.line("CELL_DATA 6\nSCALARS cellscal double\nLOOKUP_TABLE default");
    v.f64s(&ramp(6, 0.0, 1.0));
    v.line("TENSORS6 T6 double");
    v.f64s(&[0.5; 36]);
    v.line("FIELD FieldData 1\nvtkOriginalCellIds 1 6 vtkIdType");
    v.i32s(&[0, 1, 2, 3, 4, 5]);
    v.line(&format!(
        "POINT_DATA {n}\nSCALARS curv double\nLOOKUP_TABLE lookup_table"
    ));
    v.f64s(&ramp(n, -1.0, 0.3));
    v.line("LOOKUP_TABLE lookup_table 2");
    v.colours(&[255, 0, 0, 255, 0, 0, 255, 255]);
    v.line("COLOR_SCALARS Colors 3");
    v.colours(&(0..3 * n as u8).map(|i| i * 9).collect::<Vec<_>>());
    v.line("VECTORS disp double");
    v.f64s(&[2.0; 24]);
    v.metadata(&["dx", "", "dz"]);
    v.line("NORMALS Normals float");
    v.f32s(&[0.5; 24]);
    v.line("TEXTURE_COORDINATES tc 2 double");
    v.f64s(&[0.25; 16]);
    v.line("TENSORS T double");
    v.f64s(&[1.0; 72]);
    v.line("GLOBAL_IDS gid vtkIdType");
    v.i32s(&(0..n as i32).collect::<Vec<_>>());
    v.line("PEDIGREE_IDS ped string");
    v.strings(&["p0", "p1", "p2", "", "p4", "p5", "p6", "p7"]);
    v.line("SCALARS my%20scalar float 1\nLOOKUP_TABLE default");
    v.f32s(&(0..n).map(|i| i as f32 + 0.5).collect::<Vec<_>>());
    v.line(&format!(
        "FIELD FieldData 6\nvtkOriginalPointIds 1 {n} vtkIdType"
    ));
    v.i32s(&(0..n as i32).map(|i| 3 * i + 1).collect::<Vec<_>>());
    v.metadata(&["only"]);
    v.line(&format!("labels 1 {n} string"));
    let long = "x".repeat(70);
    v.strings(&[long.as_str(), "v 1", "", "v3", "v4", "v5", "v6", "v7"]);
    // 3 components x 8 tuples = 24 bits; VTK 9.7's writer packs only
    // ceil(8 / 8) = 1 byte of them.
    v.line(&format!("bits 3 {n} bit"));
    if bin {
        v.out.extend([0x92, b'\n']);
    } else {
        v.line(&"1 0 0 ".repeat(n));
    }
    v.line(&format!("var 1 {n} variant"));
    for i in 0..n {
        v.line(&format!("13 s{i}"));
    }
    v.line("NULL_ARRAY");
    v.line(&format!("after 1 {n} double"));
    v.f64s(&ramp(n, 5.0, 1.0 / 3.0));
    v.out
}

#[test]
fn vtk9_files_with_every_attribute_section_read_exactly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (p, q) = cube();
    let n = p.len();
    for (v51, bin) in FLAVOURS {
        let tag = format!("v51={v51} binary={bin}");
        let m = read_bytes(dir.path(), "pv.vtk", &paraview_file(v51, bin))
            .unwrap_or_else(|e| panic!("{tag}: {e}"));
        assert_eq!(m.positions, p, "{tag}");
        assert_eq!(m.faces, q, "{tag}");
        // The per-vertex one-component numeric arrays, in file order; names
        // decoded (%20 -> space); vectors, tensors, colours, ids, strings,
        // bits, variants and cell data skipped.
        let names: Vec<&str> = m.scalars.iter().map(|(s, _)| s.as_str()).collect();
        assert_eq!(
            names,
            ["curv", "my scalar", "vtkOriginalPointIds", "after"],
            "{tag}"
        );
        assert_eq!(m.scalar("curv"), Some(&ramp(n, -1.0, 0.3)[..]), "{tag}");
        let half: Vec<f64> = (0..n).map(|i| i as f64 + 0.5).collect();
        assert_eq!(m.scalar("my scalar"), Some(&half[..]), "{tag}");
        // vtkIdType is 4 bytes: an 8-byte read would give other values (or
        // overrun, as the files did).
        let ids: Vec<f64> = (0..n).map(|i| (3 * i + 1) as f64).collect();
        assert_eq!(m.scalar("vtkOriginalPointIds"), Some(&ids[..]), "{tag}");
        assert_eq!(
            m.scalar("after"),
            Some(&ramp(n, 5.0, 1.0 / 3.0)[..]),
            "{tag}"
        );
    }
}

#[test]
fn long_binary_strings_use_wider_length_headers() {
    // 2-byte (64..16384) and 4-byte (>= 16384) length headers.
    let dir = tempfile::tempdir().expect("tempdir");
    let (p, q) = cube();
    let mut v = Vtk::new(false, true, "vtk output");
    v.mesh(&p, &q);
    let (mid, big) = ("m".repeat(300), "b".repeat(20_000));
    v.line("POINT_DATA 8\nFIELD FieldData 2\nnames 1 8 string");
    v.strings(&[&mid, &big, "", "a", &mid, "b", &big, "c"]);
    v.line("after 1 8 double");
    v.f64s(&ramp(8, 1.0, 2.0));
    let m = read_bytes(dir.path(), "s.vtk", &v.out).expect("long strings");
    assert_eq!(m.scalar("after"), Some(&ramp(8, 1.0, 2.0)[..]));
    assert_eq!(m.scalars.len(), 1);
}

#[test]
fn truncated_vtk9_files_fail_or_read_the_true_mesh() {
    // Cut anywhere: an error, never a panic, and never a wrong mesh (a cut
    // in the trailing attribute data may still read the full geometry).
    // Every 17th / 41st byte: spread over all sections, ~400 files in all.
    let dir = tempfile::tempdir().expect("tempdir");
    let (p, q) = cube();
    for (v51, bin) in FLAVOURS {
        let full = paraview_file(v51, bin);
        let step = if bin { 17 } else { 41 };
        for cut in (30..full.len()).step_by(step) {
            if let Ok(m) = read_bytes(dir.path(), "t.vtk", &full[..cut]) {
                assert_eq!(
                    (&m.positions, &m.faces),
                    (&p, &q),
                    "v51={v51} bin={bin} cut {cut}"
                );
            }
        }
    }
}

#[test]
fn vtk_errors_say_what_is_wrong() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let (p, q) = cube();
    // More points claimed than the binary file holds: the message gives the
    // bytes needed and left, and names the possible causes.
    let mut v = Vtk::new(false, true, "x");
    v.line("POINTS 800 double");
    let left_from = v.out.len();
    v.f64s(&[0.5; 24]);
    v.line("POLYGONS 1 4");
    v.i32s(&[3, 0, 1, 2]);
    let left = v.out.len() - left_from;
    let e = read_bytes(d, "big.vtk", &v.out).expect_err("too many points");
    assert!(
        e.contains(&format!(
            "POINTS: 2400 values need at least 19200 bytes, which does not fit in the {left} \
             bytes left (a truncated file, or a wrong count or type)"
        )),
        "{e}"
    );
    // A FIELD array header with too few tokens.
    let mut v = Vtk::new(false, false, "x");
    v.mesh(&p, &q);
    v.line("POINT_DATA 8\nFIELD FieldData 1\nonly_a_name 1");
    let e = read_bytes(d, "field.vtk", &v.out).expect_err("bad header");
    assert!(
        e.contains("bad FIELD array header \"only_a_name 1\""),
        "{e}"
    );
    // Attribute data with no POINT_DATA/CELL_DATA before it.
    let mut v = Vtk::new(false, false, "x");
    v.mesh(&p, &q);
    v.line("SCALARS s double\nLOOKUP_TABLE default");
    let e = read_bytes(d, "nosec.vtk", &v.out).expect_err("no section");
    assert!(e.contains("SCALARS outside POINT_DATA/CELL_DATA"), "{e}");
    // An array type VTK does not have.
    let mut v = Vtk::new(false, false, "x");
    v.mesh(&p, &q);
    v.line("POINT_DATA 8\nSCALARS s quaternion\nLOOKUP_TABLE default");
    let e = read_bytes(d, "type.vtk", &v.out).expect_err("bad type");
    assert!(
        e.contains("unsupported VTK data type \"quaternion\""),
        "{e}"
    );
}

// ------------------------------------------------------------ SPACE tags

fn lps(p: &[Vec3]) -> Vec<Vec3> {
    p.iter().map(|v| Vec3::new(-v.x, -v.y, v.z)).collect()
}

fn obj_text(p: &[Vec3], q: &[Vec<u32>], comment: &str) -> String {
    let mut s = format!("# {comment}\n");
    for v in p {
        s.push_str(&format!("v {:?} {:?} {:?}\n", v.x, v.y, v.z));
    }
    for f in q {
        let idx: Vec<String> = f.iter().map(|i| (i + 1).to_string()).collect();
        s.push_str(&format!("f {}\n", idx.join(" ")));
    }
    s
}

fn ply_text(p: &[Vec3], q: &[Vec<u32>], comment: &str) -> String {
    let mut s = format!(
        "ply\nformat ascii 1.0\ncomment {comment}\nelement vertex {}\nproperty double x\n\
         property double y\nproperty double z\nelement face {}\n\
         property list uchar int vertex_indices\nend_header\n",
        p.len(),
        q.len()
    );
    for v in p {
        s.push_str(&format!("{:?} {:?} {:?}\n", v.x, v.y, v.z));
    }
    for f in q {
        let idx: Vec<String> = f.iter().map(|i| i.to_string()).collect();
        s.push_str(&format!("{} {}\n", f.len(), idx.join(" ")));
    }
    s
}

#[test]
fn space_lps_files_read_back_in_ras() {
    // The file stores LPS coordinates (x, y negated relative to RAS); read
    // back they must be the RAS truth exactly (negation is exact).
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let (p, q) = cube();
    let stored = lps(&p);
    for bin in [false, true] {
        let mut v = Vtk::new(false, bin, "3D Slicer output. SPACE=LPS");
        v.mesh(&stored, &q);
        let m = read_bytes(d, "lps.vtk", &v.out).expect("vtk");
        assert_eq!(m.positions, p, "VTK binary={bin}");
    }
    let m = read_bytes(d, "lps.obj", obj_text(&stored, &q, "SPACE=LPS").as_bytes()).expect("obj");
    assert_eq!(m.positions, p, "OBJ");
    let m = read_bytes(d, "lps.ply", ply_text(&stored, &q, "SPACE=LPS").as_bytes()).expect("ply");
    assert_eq!(m.positions, p, "PLY");
    // SPACE=RAS and untagged files are taken as they are.
    for comment in ["SPACE=RAS", "written by hand"] {
        let mut v = Vtk::new(true, true, comment);
        v.mesh(&p, &q);
        assert_eq!(read_bytes(d, "ras.vtk", &v.out).expect("vtk").positions, p);
        let obj = obj_text(&p, &q, comment);
        assert_eq!(
            read_bytes(d, "ras.obj", obj.as_bytes())
                .expect("obj")
                .positions,
            p
        );
        let ply = ply_text(&p, &q, comment);
        assert_eq!(
            read_bytes(d, "ras.ply", ply.as_bytes())
                .expect("ply")
                .positions,
            p
        );
    }
    // A tag in the data, not the title, is no tag.
    let mut v = Vtk::new(false, false, "vtk output");
    v.mesh(&p, &q);
    v.line("POINT_DATA 8\nFIELD FieldData 1\nnote 1 8 string");
    v.strings(&["SPACE=LPS"; 8]);
    assert_eq!(read_bytes(d, "data.vtk", &v.out).expect("vtk").positions, p);
    // Contradictory tags are refused.
    let obj = obj_text(&p, &q, "SPACE=RAS") + "# SPACE=LPS\n";
    let e = read_bytes(d, "both.obj", obj.as_bytes()).expect_err("both");
    assert!(e.contains("both SPACE=RAS and SPACE=LPS"), "{e}");
}

/// The tag is read in any letter case: `space=lps` and `Space=LPS` (by hand,
/// by scripts) are LPS, not untagged RAS, in VTK (ASCII and binary), OBJ and PLY.
#[test]
fn space_tags_are_read_in_any_case() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let (p, q) = cube();
    let stored = lps(&p);
    for tag in ["space=lps", "Space=LPS", "SPACE=lps"] {
        for bin in [false, true] {
            let mut v = Vtk::new(false, bin, &format!("exported {tag}"));
            v.mesh(&stored, &q);
            let m = read_bytes(d, "lps.vtk", &v.out).expect("vtk");
            assert_eq!(m.positions, p, "VTK binary={bin} {tag}");
        }
        let obj = obj_text(&stored, &q, tag);
        let m = read_bytes(d, "lps.obj", obj.as_bytes()).expect("obj");
        assert_eq!(m.positions, p, "OBJ {tag}");
        let ply = ply_text(&stored, &q, tag);
        let m = read_bytes(d, "lps.ply", ply.as_bytes()).expect("ply");
        assert_eq!(m.positions, p, "PLY {tag}");
    }
    // A lowercase RAS tag is RAS, and it contradicts an LPS one in another case.
    let obj = obj_text(&p, &q, "space=ras");
    assert_eq!(
        read_bytes(d, "ras.obj", obj.as_bytes())
            .expect("obj")
            .positions,
        p
    );
    let ply = ply_text(&p, &q, "space=ras").replace("comment", "comment Space=LPS\ncomment");
    let e = read_bytes(d, "both.ply", ply.as_bytes()).expect_err("both");
    assert!(e.contains("both SPACE=RAS and SPACE=LPS"), "{e}");
}

#[test]
fn written_files_declare_space_ras_and_round_trip_unchanged() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let (p, q) = cube();
    let mesh = PolyMesh {
        positions: p.clone(),
        faces: q.clone(),
        scalars: vec![],
    };
    let s = ramp(p.len(), 0.1, 0.7);
    for bin in [false, true] {
        let path = d.join("w.vtk");
        write_vtk(&path, &mesh, &[("s", &s)], bin).expect("write vtk");
        let bytes = std::fs::read(&path).expect("read");
        let title = bytes.split(|&c| c == b'\n').nth(1).expect("title line");
        assert_eq!(title, b"organflow mesh SPACE=RAS", "VTK title (line 2)");
        let back = read_mesh(&path).expect("read vtk");
        assert_eq!((&back.positions, &back.faces), (&p, &q));
        assert_eq!(back.scalar("s"), Some(&s[..]));
    }
    let path = d.join("w.obj");
    write_obj(&path, &mesh).expect("write obj");
    let text = std::fs::read_to_string(&path).expect("read");
    assert!(text.starts_with("# organflow mesh SPACE=RAS\n"), "{text}");
    let back = read_mesh(&path).expect("read obj");
    assert_eq!((&back.positions, &back.faces), (&p, &q));
    let path = d.join("w.ply");
    write_ply(&path, &mesh, &[("s", &s)]).expect("write ply");
    let bytes = std::fs::read(&path).expect("read");
    let header = String::from_utf8_lossy(&bytes[..bytes.len().min(300)]).into_owned();
    assert!(
        header.contains("\ncomment organflow mesh SPACE=RAS\n"),
        "{header}"
    );
    let back = read_mesh(&path).expect("read ply");
    assert_eq!((&back.positions, &back.faces), (&p, &q));
    assert_eq!(back.scalar("s"), Some(&s[..]));
}

// ------------------------------------------------------------ ASCII PLY

#[test]
fn ascii_ply_has_the_binary_properties_and_round_trips_exactly() {
    // Shortest round-trip decimals: the values come back bit for bit.
    let dir = tempfile::tempdir().expect("tempdir");
    let (p, q) = cube();
    let mesh = PolyMesh {
        positions: p.iter().map(|v| v * (1.0 / 3.0)).collect(),
        faces: q.clone(),
        scalars: vec![],
    };
    let s = ramp(p.len(), -1e-7, 1.0 / 7.0);
    let headers: Vec<String> = [true, false]
        .iter()
        .map(|&binary| {
            let path = dir.path().join(format!("m{binary}.ply"));
            write_mesh(&path, &mesh, &[("mean curvature", &s)], binary).expect("write");
            let back = read_mesh(&path).expect("read back");
            assert_eq!(back.positions, mesh.positions, "binary={binary}");
            assert_eq!(back.faces, q, "binary={binary}");
            assert_eq!(
                back.scalar("mean_curvature"),
                Some(&s[..]),
                "binary={binary}"
            );
            let bytes = std::fs::read(&path).expect("read");
            let end = bytes
                .windows(11)
                .position(|w| w == b"end_header\n")
                .expect("end_header");
            String::from_utf8(bytes[..end].to_vec()).expect("text header")
        })
        .collect();
    assert!(headers[0].contains("\nformat binary_little_endian 1.0\n"));
    assert!(
        headers[1].contains("\nformat ascii 1.0\n"),
        "{}",
        headers[1]
    );
    // Same elements and properties in both.
    assert_eq!(
        headers[0].replace("binary_little_endian", "ascii"),
        headers[1]
    );
}

#[test]
fn mesh_command_ascii_flag_writes_ascii_ply() {
    use organflow::simulate::shapes::{shape_mask, Shape};
    let dir = tempfile::tempdir().expect("tempdir");
    let mask = dir.path().join("b.nii.gz");
    organflow::volume::write_volume(&mask, &shape_mask(&Shape::Bladder, Vec3::zeros(), [1.0; 3]))
        .expect("mask");
    for (ascii, format) in [
        (true, "format ascii 1.0\n"),
        (false, "format binary_little_endian 1.0\n"),
    ] {
        let out = dir.path().join(format!("m{ascii}.ply"));
        let mut args = vec![
            "mesh",
            mask.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        if ascii {
            args.push("--ascii");
        }
        let run = std::process::Command::new(env!("CARGO_BIN_EXE_organflow"))
            .args(&args)
            .output()
            .expect("run organflow");
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let bytes = std::fs::read(&out).expect("output");
        assert!(
            bytes.starts_with(format!("ply\n{format}").as_bytes()),
            "--ascii={ascii}"
        );
        let m = read_mesh(&out).expect("reads back");
        let quads = m.to_quad_mesh().expect("pure quad mesh");
        // The default target is 350 vertices, within +-10 %.
        assert!(
            (315..=385).contains(&quads.positions.len()),
            "{}",
            quads.positions.len()
        );
    }
    let help = std::process::Command::new(env!("CARGO_BIN_EXE_organflow"))
        .args(["mesh", "--help"])
        .output()
        .expect("help");
    let help = String::from_utf8_lossy(&help.stdout);
    assert!(
        help.contains("Write VTK or PLY as ASCII instead of binary (OBJ is always text)"),
        "{help}"
    );
}
