//! Mesh files: VTK legacy POLYDATA (ASCII and binary), Wavefront OBJ and PLY,
//! with named per-vertex scalar arrays (the descriptor maps).
//!
//! Coordinates are RAS+ world millimetres (NIfTI's frame). Writers say so
//! with 3D Slicer's tag `SPACE=RAS` (VTK title line, OBJ comment, PLY
//! comment); readers convert files tagged `SPACE=LPS` (any letter case) and
//! take untagged ones as RAS. The VTK reader takes what vtkPolyDataWriter (VTK 9, ParaView,
//! Slicer) writes in file versions up to 5.1: dataset-level FIELD data, every
//! point/cell attribute section, all array types (strings, bits, variants and
//! vtkIdType included) and METADATA blocks; it keeps points, polygons
//! (triangle strips split) and the one-component point arrays.
//!
//! Writers print doubles with Rust's shortest round-trip formatting, so even
//! the ASCII formats read back bit-exactly. Readers accept any polygon mesh
//! and reject, with a message naming the file: truncated or garbage content,
//! unknown sections, faces with fewer than 3 vertices, indices out of range,
//! non-finite coordinates and counts the file is too short to hold (checked
//! before anything is allocated from them).

use super::{MeshError, QuadMesh, QuadTopology, TriMesh};
use crate::Vec3;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;

/// Anything with vertex positions and polygon faces that can be written.
pub trait Polygons {
    /// Vertex positions (world mm).
    fn vertices(&self) -> &[Vec3];
    /// Number of faces.
    fn n_faces(&self) -> usize;
    /// Vertex indices of face `f` (counter-clockwise seen from outside).
    fn face(&self, f: usize) -> &[u32];
}

impl Polygons for TriMesh {
    fn vertices(&self) -> &[Vec3] {
        &self.positions
    }
    fn n_faces(&self) -> usize {
        self.triangles.len()
    }
    fn face(&self, f: usize) -> &[u32] {
        &self.triangles[f]
    }
}

impl Polygons for QuadMesh {
    fn vertices(&self) -> &[Vec3] {
        &self.positions
    }
    fn n_faces(&self) -> usize {
        self.topology().quads().len()
    }
    fn face(&self, f: usize) -> &[u32] {
        &self.topology().quads()[f]
    }
}

impl Polygons for PolyMesh {
    fn vertices(&self) -> &[Vec3] {
        &self.positions
    }
    fn n_faces(&self) -> usize {
        self.faces.len()
    }
    fn face(&self, f: usize) -> &[u32] {
        &self.faces[f]
    }
}

/// A polygon mesh as read from a file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PolyMesh {
    /// Vertex positions.
    pub positions: Vec<Vec3>,
    /// Vertex indices of each polygon (at least 3, all in range).
    pub faces: Vec<Vec<u32>>,
    /// Named per-vertex scalar arrays (each of length `positions.len()`).
    pub scalars: Vec<(String, Vec<f64>)>,
}

impl PolyMesh {
    /// The mesh as a pure quad mesh; an error if a face is not a quad.
    pub fn to_quad_mesh(&self) -> Result<QuadMesh, MeshError> {
        let quads = self
            .faces
            .iter()
            .enumerate()
            .map(|(i, f)| {
                <[u32; 4]>::try_from(f.as_slice()).map_err(|_| {
                    MeshError::Topology(format!(
                        "face {i} has {} vertices; a quad mesh needs 4",
                        f.len()
                    ))
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let topo = QuadTopology::new(self.positions.len(), quads)?;
        QuadMesh::new(Arc::new(topo), self.positions.clone())
    }

    /// The mesh as triangles (each polygon fanned from its first vertex).
    pub fn to_tri_mesh(&self) -> TriMesh {
        let triangles = self
            .faces
            .iter()
            .flat_map(|f| (1..f.len().saturating_sub(1)).map(move |i| [f[0], f[i], f[i + 1]]))
            .collect();
        TriMesh {
            positions: self.positions.clone(),
            triangles,
        }
    }

    /// The scalar array called `name`, if present.
    pub fn scalar(&self, name: &str) -> Option<&[f64]> {
        self.scalars
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }
}

fn file_err(path: &Path, reason: impl Into<String>) -> MeshError {
    MeshError::File {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Named per-vertex arrays as the writers take them.
pub type Scalars<'a> = [(&'a str, &'a [f64])];

/// Writes `mesh` with its scalars in the format given by the extension:
/// `.vtk` and `.ply` binary when `binary`, else ASCII (PLY binary is
/// little-endian; its scalars are double vertex properties), `.obj` always
/// text (no scalar arrays: the format has none, they are dropped with a
/// warning).
pub fn write_mesh<M: Polygons + ?Sized>(
    path: &Path,
    mesh: &M,
    scalars: &Scalars,
    binary: bool,
) -> Result<(), MeshError> {
    match extension(path).as_deref() {
        Some("vtk") => write_vtk(path, mesh, scalars, binary),
        Some("obj") => {
            if !scalars.is_empty() {
                tracing::warn!(
                    "{}: OBJ has no per-vertex scalars; {} array(s) not written",
                    path.display(),
                    scalars.len()
                );
            }
            write_obj(path, mesh)
        }
        Some("ply") => write_ply_as(path, mesh, scalars, binary),
        _ => Err(file_err(
            path,
            "unknown mesh format (use .vtk, .obj or .ply)",
        )),
    }
}

/// Reads a `.vtk`, `.obj` or `.ply` polygon mesh (by extension), in RAS+
/// world millimetres: a file declaring `SPACE=LPS` (3D Slicer's tag, in any
/// letter case, in the VTK title line, an OBJ `#` comment or a PLY `comment`)
/// has x and y negated; `SPACE=RAS` or no tag is read as is (RAS is our
/// convention and the default). A file declaring both is refused.
pub fn read_mesh(path: &Path) -> Result<PolyMesh, MeshError> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e.to_string()))?;
    let (mut mesh, space) = match extension(path).as_deref() {
        Some("vtk") => parse_vtk(&bytes),
        Some("obj") => parse_obj(&bytes),
        Some("ply") => parse_ply(&bytes),
        _ => Err("unknown mesh format (use .vtk, .obj or .ply)".into()),
    }
    .map_err(|r| file_err(path, r))?;
    if space == Some(Space::Lps) {
        // LPS -> RAS (our NIfTI world frame): x and y change sign.
        for p in &mut mesh.positions {
            p.x = -p.x;
            p.y = -p.y;
        }
        tracing::info!(
            "{}: SPACE=LPS coordinates converted to RAS (x and y negated)",
            path.display()
        );
    }
    validate(&mesh).map_err(|r| file_err(path, r))?;
    Ok(mesh)
}

fn extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}

fn validate(m: &PolyMesh) -> Result<(), String> {
    if let Some(i) = m
        .positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(format!("vertex {i} has a non-finite coordinate"));
    }
    if let Some(i) = m.positions.iter().position(super::beyond_world) {
        return Err(format!(
            "vertex {i} is {:.3e} mm from the origin, beyond {MAX_COORDINATE_MM:.0e} mm: \
             not a mesh in millimetres",
            m.positions[i].norm(),
            MAX_COORDINATE_MM = super::MAX_COORDINATE_MM
        ));
    }
    let n = m.positions.len();
    for (f, face) in m.faces.iter().enumerate() {
        if face.len() < 3 {
            return Err(format!("face {f} has {} vertices (< 3)", face.len()));
        }
        if let Some(&v) = face.iter().find(|&&v| v as usize >= n) {
            return Err(format!("face {f} uses vertex {v}, the mesh has {n}"));
        }
    }
    for (name, v) in &m.scalars {
        if v.len() != n {
            return Err(format!(
                "scalar array {name} has {} values for {n} vertices",
                v.len()
            ));
        }
    }
    Ok(())
}

fn check_scalars(path: &Path, n: usize, scalars: &Scalars) -> Result<(), MeshError> {
    for (name, v) in scalars {
        if v.len() != n {
            return Err(file_err(
                path,
                format!(
                    "scalar array {name} has {} values for {n} vertices",
                    v.len()
                ),
            ));
        }
        if name.is_empty() {
            return Err(file_err(path, "scalar array with an empty name"));
        }
    }
    Ok(())
}

/// A name usable as one token in VTK / PLY headers (whitespace -> '_').
fn token_name(name: &str) -> String {
    name.chars()
        .map(|c| if c.is_whitespace() { '_' } else { c })
        .collect()
}

fn create(path: &Path) -> Result<std::io::BufWriter<std::fs::File>, MeshError> {
    std::fs::File::create(path)
        .map(std::io::BufWriter::new)
        .map_err(|e| file_err(path, format!("cannot create: {e}")))
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> MeshError + '_ {
    move |e| file_err(path, e.to_string())
}

/// Writes VTK legacy POLYDATA (version 3.0, read by ParaView and 3D Slicer;
/// the title line `organflow mesh SPACE=RAS` tells Slicer the frame):
/// POINTS double, POLYGONS, and each scalar as
/// `POINT_DATA n / SCALARS name double 1 / LOOKUP_TABLE default`.
/// Binary data are big-endian, as the format requires.
pub fn write_vtk<M: Polygons + ?Sized>(
    path: &Path,
    mesh: &M,
    scalars: &Scalars,
    binary: bool,
) -> Result<(), MeshError> {
    let pts = mesh.vertices();
    check_scalars(path, pts.len(), scalars)?;
    let mut w = create(path)?;
    let e = io_err(path);
    let nf = mesh.n_faces();
    let size: usize = (0..nf).map(|f| 1 + mesh.face(f).len()).sum();
    let mode = if binary { "BINARY" } else { "ASCII" };
    write!(
        w,
        "# vtk DataFile Version 3.0\norganflow mesh SPACE=RAS\n{mode}\nDATASET POLYDATA\nPOINTS {} double\n",
        pts.len()
    )
    .map_err(&e)?;
    let doubles = |w: &mut std::io::BufWriter<std::fs::File>,
                   vals: &mut dyn Iterator<Item = f64>| {
        if binary {
            for v in vals {
                w.write_all(&v.to_be_bytes())?;
            }
        } else {
            for v in vals {
                writeln!(w, "{v}")?;
            }
        }
        if binary {
            w.write_all(b"\n")?;
        }
        Ok::<(), std::io::Error>(())
    };
    doubles(&mut w, &mut pts.iter().flat_map(|p| [p.x, p.y, p.z])).map_err(&e)?;
    writeln!(w, "POLYGONS {nf} {size}").map_err(&e)?;
    for f in 0..nf {
        let face = mesh.face(f);
        if binary {
            w.write_all(&(face.len() as i32).to_be_bytes())
                .map_err(&e)?;
            for &v in face {
                w.write_all(&(v as i32).to_be_bytes()).map_err(&e)?;
            }
        } else {
            writeln!(w, "{}", face_line(face)).map_err(&e)?;
        }
    }
    if binary {
        w.write_all(b"\n").map_err(&e)?;
    }
    if !scalars.is_empty() {
        writeln!(w, "POINT_DATA {}", pts.len()).map_err(&e)?;
        for (name, vals) in scalars {
            write!(
                w,
                "SCALARS {} double 1\nLOOKUP_TABLE default\n",
                token_name(name)
            )
            .map_err(&e)?;
            doubles(&mut w, &mut vals.iter().copied()).map_err(&e)?;
        }
    }
    w.flush().map_err(&e)
}

/// A face as VTK and PLY ASCII write it: `k i0 i1 ... ik-1` (0-based).
fn face_line(face: &[u32]) -> String {
    let mut line = face.len().to_string();
    for &v in face {
        line.push(' ');
        line.push_str(&v.to_string());
    }
    line
}

/// Writes Wavefront OBJ (`v x y z`, `f a b c ...`, 1-based) after the
/// comment `# organflow mesh SPACE=RAS`.
pub fn write_obj<M: Polygons + ?Sized>(path: &Path, mesh: &M) -> Result<(), MeshError> {
    let mut w = create(path)?;
    let e = io_err(path);
    writeln!(w, "# organflow mesh SPACE=RAS").map_err(&e)?;
    for p in mesh.vertices() {
        writeln!(w, "v {} {} {}", p.x, p.y, p.z).map_err(&e)?;
    }
    for f in 0..mesh.n_faces() {
        let mut line = String::from("f");
        for &v in mesh.face(f) {
            line.push(' ');
            line.push_str(&(v as u64 + 1).to_string());
        }
        writeln!(w, "{line}").map_err(&e)?;
    }
    w.flush().map_err(&e)
}

/// Writes PLY binary little-endian (see [`write_ply_as`]).
pub fn write_ply<M: Polygons + ?Sized>(
    path: &Path,
    mesh: &M,
    scalars: &Scalars,
) -> Result<(), MeshError> {
    write_ply_as(path, mesh, scalars, true)
}

/// Writes PLY, binary little-endian when `binary`, else ASCII (`format ascii
/// 1.0`, shortest round-trip decimals): vertex x, y, z and each scalar as
/// double properties, faces as `list uchar int vertex_indices`, after the
/// comment `organflow mesh SPACE=RAS`.
pub fn write_ply_as<M: Polygons + ?Sized>(
    path: &Path,
    mesh: &M,
    scalars: &Scalars,
    binary: bool,
) -> Result<(), MeshError> {
    let pts = mesh.vertices();
    check_scalars(path, pts.len(), scalars)?;
    if let Some(f) = (0..mesh.n_faces()).find(|&f| mesh.face(f).len() > 255) {
        return Err(file_err(
            path,
            format!("face {f} has more than 255 vertices"),
        ));
    }
    let mut w = create(path)?;
    let e = io_err(path);
    let format = if binary {
        "binary_little_endian"
    } else {
        "ascii"
    };
    let mut header = format!(
        "ply\nformat {format} 1.0\ncomment organflow mesh SPACE=RAS\nelement vertex {}\n\
         property double x\nproperty double y\nproperty double z\n",
        pts.len()
    );
    for (name, _) in scalars {
        header.push_str(&format!("property double {}\n", token_name(name)));
    }
    header.push_str(&format!(
        "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.n_faces()
    ));
    w.write_all(header.as_bytes()).map_err(&e)?;
    for (i, p) in pts.iter().enumerate() {
        let row = [p.x, p.y, p.z]
            .into_iter()
            .chain(scalars.iter().map(|(_, vals)| vals[i]));
        if binary {
            for v in row {
                w.write_all(&v.to_le_bytes()).map_err(&e)?;
            }
        } else {
            let line: Vec<String> = row.map(|v| v.to_string()).collect();
            writeln!(w, "{}", line.join(" ")).map_err(&e)?;
        }
    }
    for f in 0..mesh.n_faces() {
        let face = mesh.face(f);
        if binary {
            w.write_all(&[face.len() as u8]).map_err(&e)?;
            for &v in face {
                w.write_all(&(v as i32).to_le_bytes()).map_err(&e)?;
            }
        } else {
            writeln!(w, "{}", face_line(face)).map_err(&e)?;
        }
    }
    w.flush().map_err(&e)
}

// ---------------------------------------------------------------- reading

/// Byte cursor shared by the parsers.
struct Cursor<'a> {
    b: &'a [u8],
    pos: usize,
    line_no: usize,
}

type R<T> = Result<T, String>;

impl<'a> Cursor<'a> {
    fn new(b: &'a [u8]) -> Self {
        Cursor {
            b,
            pos: 0,
            line_no: 0,
        }
    }

    fn remaining(&self) -> usize {
        self.b.len() - self.pos
    }

    /// Next line (without the terminator), `None` at the end.
    fn line(&mut self) -> Option<&'a str> {
        if self.pos >= self.b.len() {
            return None;
        }
        let rest = &self.b[self.pos..];
        let end = rest.iter().position(|&c| c == b'\n').unwrap_or(rest.len());
        self.pos += (end + 1).min(rest.len());
        self.line_no += 1;
        let l = &rest[..end];
        let l = l.strip_suffix(b"\r").unwrap_or(l);
        Some(std::str::from_utf8(l).unwrap_or("\u{fffd}"))
    }

    /// Next non-blank line, trimmed; an error naming `what` at the end.
    fn content_line(&mut self, what: &str) -> R<&'a str> {
        loop {
            match self.line() {
                None => return Err(format!("truncated: end of file while expecting {what}")),
                Some(l) if l.trim().is_empty() => continue,
                Some(l) => return Ok(l.trim()),
            }
        }
    }

    /// Next whitespace-separated ASCII token.
    fn token(&mut self, what: &str) -> R<&'a str> {
        while self.pos < self.b.len() && self.b[self.pos].is_ascii_whitespace() {
            if self.b[self.pos] == b'\n' {
                self.line_no += 1;
            }
            self.pos += 1;
        }
        let start = self.pos;
        while self.pos < self.b.len() && !self.b[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        if start == self.pos {
            return Err(format!("truncated: end of file while reading {what}"));
        }
        std::str::from_utf8(&self.b[start..self.pos])
            .map_err(|_| format!("garbage (non-text bytes) while reading {what}"))
    }

    fn ascii<T: std::str::FromStr>(&mut self, what: &str) -> R<T> {
        let t = self.token(what)?;
        t.parse()
            .map_err(|_| format!("cannot parse {t:?} as {what}"))
    }

    fn bytes(&mut self, n: usize, what: &str) -> R<&'a [u8]> {
        if self.remaining() < n {
            return Err(format!("truncated: file ends inside {what}"));
        }
        let s = &self.b[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    /// Errors unless `count` items of at least `min_bytes` each can still fit
    /// (checked before allocating from a count read in the file).
    fn fits(&self, count: usize, min_bytes: usize, what: &str) -> R<()> {
        let need = count.saturating_mul(min_bytes);
        if need > self.remaining() {
            Err(format!(
                "{what}: {count} values need at least {need} bytes, which does not fit in the \
                 {} bytes left (a truncated file, or a wrong count or type)",
                self.remaining()
            ))
        } else {
            Ok(())
        }
    }
}

fn parse_count(s: &str, what: &str) -> R<usize> {
    s.parse::<usize>()
        .map_err(|_| format!("invalid {what} {s:?}"))
}

/// Numeric scalar types of VTK and PLY.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Num {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Num {
    fn vtk(name: &str) -> R<Num> {
        Ok(match name.to_ascii_lowercase().as_str() {
            "char" | "signed_char" => Num::I8,
            "unsigned_char" => Num::U8,
            "short" => Num::I16,
            "unsigned_short" => Num::U16,
            // vtkDataWriter stores vtkIdType arrays as 4-byte ints, in file
            // versions 4.2 and 5.1 alike (checked with VTK 9.7).
            "int" | "vtktypeint32" | "vtkidtype" => Num::I32,
            "unsigned_int" | "vtktypeuint32" => Num::U32,
            // `long` is the writer's sizeof(long): 8 bytes on Linux and macOS.
            "long" | "vtktypeint64" => Num::I64,
            "unsigned_long" | "vtktypeuint64" => Num::U64,
            "float" => Num::F32,
            "double" => Num::F64,
            other => return Err(format!("unsupported VTK data type {other:?}")),
        })
    }

    fn ply(name: &str) -> R<Num> {
        Ok(match name {
            "char" | "int8" => Num::I8,
            "uchar" | "uint8" => Num::U8,
            "short" | "int16" => Num::I16,
            "ushort" | "uint16" => Num::U16,
            "int" | "int32" => Num::I32,
            "uint" | "uint32" => Num::U32,
            "float" | "float32" => Num::F32,
            "double" | "float64" => Num::F64,
            other => return Err(format!("unsupported PLY property type {other:?}")),
        })
    }

    fn size(self) -> usize {
        match self {
            Num::I8 | Num::U8 => 1,
            Num::I16 | Num::U16 => 2,
            Num::I32 | Num::U32 | Num::F32 => 4,
            Num::I64 | Num::U64 | Num::F64 => 8,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Encoding {
    Ascii,
    BigEndian,
    LittleEndian,
}

fn read_num(c: &mut Cursor, t: Num, enc: Encoding, what: &str) -> R<f64> {
    if enc == Encoding::Ascii {
        return c.ascii::<f64>(what);
    }
    let b = c.bytes(t.size(), what)?;
    macro_rules! get {
        ($ty:ty) => {{
            let arr = b.try_into().expect("sized slice");
            (if enc == Encoding::BigEndian {
                <$ty>::from_be_bytes(arr)
            } else {
                <$ty>::from_le_bytes(arr)
            }) as f64
        }};
    }
    Ok(match t {
        Num::I8 => get!(i8),
        Num::U8 => get!(u8),
        Num::I16 => get!(i16),
        Num::U16 => get!(u16),
        Num::I32 => get!(i32),
        Num::U32 => get!(u32),
        Num::I64 => get!(i64),
        Num::U64 => get!(u64),
        Num::F32 => get!(f32),
        Num::F64 => get!(f64),
    })
}

/// An integer index read as f64, checked to be a whole non-negative u32.
fn as_index(v: f64, what: &str) -> R<u32> {
    if v.fract() == 0.0 && v >= 0.0 && v <= u32::MAX as f64 {
        Ok(v as u32)
    } else {
        Err(format!("invalid {what} {v}"))
    }
}

fn read_nums(c: &mut Cursor, n: usize, t: Num, enc: Encoding, what: &str) -> R<Vec<f64>> {
    let min = if enc == Encoding::Ascii { 2 } else { t.size() };
    c.fits(n, min, what)?;
    (0..n).map(|_| read_num(c, t, enc, what)).collect()
}

/// The coordinate system a file declares, 3D Slicer's convention (>= 4.11):
/// the text `SPACE=RAS` or `SPACE=LPS` (any case) in the VTK title line, an
/// OBJ `#` comment or a PLY `comment` line. Untagged files are RAS, our convention.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Space {
    Ras,
    Lps,
}

/// The tag in `text`, in any letter case (`space=lps` and `Space=LPS` are
/// written by hand and by scripts), if any; an error when both are present.
fn space_tag(text: &str) -> R<Option<Space>> {
    let text = text.to_ascii_uppercase();
    match (text.contains("SPACE=RAS"), text.contains("SPACE=LPS")) {
        (true, true) => Err("declares both SPACE=RAS and SPACE=LPS".into()),
        (true, false) => Ok(Some(Space::Ras)),
        (false, true) => Ok(Some(Space::Lps)),
        (false, false) => Ok(None),
    }
}

/// Merges the tags of several header lines or comments (they must agree).
fn merge_space(a: Option<Space>, b: Option<Space>) -> R<Option<Space>> {
    match (a, b) {
        (Some(x), Some(y)) if x != y => Err("declares both SPACE=RAS and SPACE=LPS".into()),
        _ => Ok(a.or(b)),
    }
}

/// VTK writes names with `%XX` escapes for blanks and other special bytes.
fn vtk_decode(name: &str) -> String {
    let b = name.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = b
            .get(i + 1..i + 3)
            .and_then(|h| std::str::from_utf8(h).ok())
            .and_then(|h| u8::from_str_radix(h, 16).ok());
        match (b[i], hex) {
            (b'%', Some(v)) => {
                out.push(v);
                i += 3;
            }
            (c, _) => {
                out.push(c);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// Reads one VTK data array of `tuples` x `comps` values of type `ty` (the
/// data start on the line after its header), then any METADATA block after
/// it. Numeric arrays come back as values; string, variant and bit arrays
/// are skipped (`None`): nothing of a polygon mesh is stored in them.
fn read_vtk_array(
    c: &mut Cursor,
    ty: &str,
    tuples: usize,
    comps: usize,
    enc: Encoding,
    what: &str,
) -> R<Option<Vec<f64>>> {
    let n = tuples.saturating_mul(comps);
    let values = match ty.to_ascii_lowercase().as_str() {
        "string" | "utf8_string" => {
            skip_vtk_strings(c, n, enc, what)?;
            None
        }
        "variant" => {
            // Written as text in both encodings: `type value` per entry.
            c.fits(n, 4, what)?;
            for _ in 0..n {
                c.token(what)?;
                c.token(what)?;
            }
            None
        }
        "bit" => {
            skip_vtk_bits(c, tuples, comps, enc, what)?;
            None
        }
        t => Some(read_nums(c, n, Num::vtk(t)?, enc, what)?),
    };
    if enc != Encoding::Ascii {
        skip_newline(c);
    }
    skip_vtk_metadata(c, comps)?;
    Ok(values)
}

/// String arrays: one `%XX`-escaped string per line (ASCII, possibly empty),
/// or per value a big-endian length whose top two bits give its width
/// (11: 6-bit length in 1 byte, 10: 14 bits in 2, 01: 30 bits in 4, 00: 8
/// bytes) and then the bytes (binary), as vtkDataWriter writes them.
fn skip_vtk_strings(c: &mut Cursor, n: usize, enc: Encoding, what: &str) -> R<()> {
    c.fits(n, 1, what)?;
    for _ in 0..n {
        if enc == Encoding::Ascii {
            c.line()
                .ok_or(format!("truncated: file ends inside {what}"))?;
            continue;
        }
        let first = *c.bytes(1, what)?.first().unwrap_or(&0);
        let len = match first >> 6 {
            3 => u64::from(first & 0x3f),
            2 => u64::from(u16::from_be_bytes([first, c.bytes(1, what)?[0]]) & 0x3fff),
            1 => {
                let r = c.bytes(3, what)?;
                u64::from(u32::from_be_bytes([first, r[0], r[1], r[2]]) & 0x3fff_ffff)
            }
            _ => {
                let r = c.bytes(7, what)?;
                u64::from_be_bytes([first, r[0], r[1], r[2], r[3], r[4], r[5], r[6]])
            }
        };
        let len = usize::try_from(len).map_err(|_| format!("{what}: string length {len}"))?;
        c.bytes(len, what)?;
    }
    Ok(())
}

/// Bit arrays: 0/1 per value (ASCII) or packed bits (binary). VTK's reader
/// expects ceil(values / 8) bytes but its writer packs ceil(tuples / 8) for a
/// multi-component array (checked with VTK 9.7): take the length that ends
/// where the writer's line end is.
fn skip_vtk_bits(c: &mut Cursor, tuples: usize, comps: usize, enc: Encoding, what: &str) -> R<()> {
    let n = tuples.saturating_mul(comps);
    if enc == Encoding::Ascii {
        read_nums(c, n, Num::U8, enc, what)?;
        return Ok(());
    }
    for len in [n.div_ceil(8), tuples.saturating_sub(1) / 8 + 1] {
        if len <= c.remaining() && matches!(c.b.get(c.pos + len), None | Some(b'\n')) {
            c.pos += len;
            return Ok(());
        }
    }
    Err(format!(
        "{what}: bit array of {n} values does not end in a line end (truncated or garbage)"
    ))
}

/// An optional METADATA block after an array (COMPONENT_NAMES: one line per
/// component, possibly blank; INFORMATION: key lines), ended by a blank
/// line, as vtkDataReader reads it. Blank lines before it are skipped too.
fn skip_vtk_metadata(c: &mut Cursor, comps: usize) -> R<()> {
    let start = (c.pos, c.line_no);
    let mut at = start;
    let header = loop {
        match c.line() {
            Some(l) if l.trim().is_empty() => at = (c.pos, c.line_no),
            other => break other,
        }
    };
    if !header.is_some_and(|h| h.trim().eq_ignore_ascii_case("METADATA")) {
        (c.pos, c.line_no) = at;
        return Ok(());
    }
    while let Some(l) = c.line() {
        let l = l.trim();
        if l.is_empty() {
            return Ok(());
        }
        if l.eq_ignore_ascii_case("COMPONENT_NAMES") {
            for _ in 0..comps {
                c.line()
                    .ok_or("truncated: file ends inside COMPONENT_NAMES")?;
            }
        }
        // INFORMATION keys are one NAME line and one or more DATA lines:
        // consumed here until the blank line.
    }
    Ok(())
}

fn parse_vtk(b: &[u8]) -> R<(PolyMesh, Option<Space>)> {
    let mut c = Cursor::new(b);
    let magic = c.line().unwrap_or_default();
    if !magic.starts_with("# vtk DataFile Version") {
        return Err("not a VTK legacy file (no '# vtk DataFile Version' line)".into());
    }
    let space = space_tag(c.line().ok_or("truncated: no title line")?)
        .map_err(|e| format!("title line {e}"))?;
    let enc = match c
        .content_line("ASCII or BINARY")?
        .to_ascii_uppercase()
        .as_str()
    {
        "ASCII" => Encoding::Ascii,
        "BINARY" => Encoding::BigEndian,
        other => return Err(format!("expected ASCII or BINARY, found {other:?}")),
    };
    let ds = c.content_line("DATASET")?;
    if !ds
        .split_whitespace()
        .map(str::to_ascii_uppercase)
        .eq(["DATASET", "POLYDATA"])
    {
        return Err(format!("only DATASET POLYDATA is supported, found {ds:?}"));
    }
    let mut mesh = PolyMesh::default();
    let mut have_points = false;
    // The attribute section we are in: (point data?, its tuple count); None
    // before the first POINT_DATA/CELL_DATA (a FIELD there is dataset-level).
    let mut section: Option<(bool, usize)> = None;
    let in_section = |section: Option<(bool, usize)>, kw: &str| {
        section.ok_or(format!("{kw} outside POINT_DATA/CELL_DATA"))
    };
    while let Some(line) = c.line() {
        let l = line.trim();
        if l.is_empty() {
            continue;
        }
        let w: Vec<&str> = l.split_whitespace().collect();
        let kw = w[0].to_ascii_uppercase();
        match kw.as_str() {
            "POINTS" if w.len() >= 3 => {
                let n = parse_count(w[1], "point count")?;
                let v = read_vtk_array(&mut c, w[2], n, 3, enc, "POINTS")?
                    .ok_or(format!("POINTS of type {:?}", w[2]))?;
                mesh.positions = v.chunks(3).map(|p| Vec3::new(p[0], p[1], p[2])).collect();
                have_points = true;
            }
            "POLYGONS" | "VERTICES" | "LINES" | "TRIANGLE_STRIPS" if w.len() >= 3 => {
                let cells = read_vtk_cells(&mut c, &w, enc)?;
                match kw.as_str() {
                    "POLYGONS" => mesh.faces.extend(cells),
                    "TRIANGLE_STRIPS" => {
                        for s in cells {
                            for i in 0..s.len().saturating_sub(2) {
                                // Every second strip triangle flips to keep the orientation.
                                let t = if i % 2 == 0 {
                                    vec![s[i], s[i + 1], s[i + 2]]
                                } else {
                                    vec![s[i + 1], s[i], s[i + 2]]
                                };
                                mesh.faces.push(t);
                            }
                        }
                    }
                    _ => {} // points and polylines are not surface polygons
                }
            }
            "POINT_DATA" | "CELL_DATA" if w.len() >= 2 => {
                section = Some((kw == "POINT_DATA", parse_count(w[1], "attribute count")?));
            }
            "SCALARS" if w.len() >= 3 => {
                let (is_point, n) = in_section(section, "SCALARS")?;
                // `SCALARS name type [components]`, then `LOOKUP_TABLE name`
                // (on the next line as VTK writes it; VTK parses tokens).
                let mut rest = w[3..].iter().peekable();
                let comps = match rest.peek() {
                    Some(t) if !t.eq_ignore_ascii_case("LOOKUP_TABLE") => {
                        let k = parse_count(t, "component count")?;
                        rest.next();
                        k
                    }
                    _ => 1,
                };
                if comps == 0 {
                    return Err(format!("SCALARS {}: 0 components", w[1]));
                }
                if rest.next().is_none() {
                    let save = (c.pos, c.line_no);
                    match c.line() {
                        Some(l)
                            if l.trim_start()
                                .to_ascii_uppercase()
                                .starts_with("LOOKUP_TABLE") => {}
                        _ => (c.pos, c.line_no) = save,
                    }
                }
                let v = read_vtk_array(&mut c, w[2], n, comps, enc, w[1])?;
                if let (true, 1, Some(v)) = (is_point, comps, v) {
                    mesh.scalars.push((vtk_decode(w[1]), v));
                }
            }
            "COLOR_SCALARS" if w.len() >= 3 => {
                let (_, n) = in_section(section, "COLOR_SCALARS")?;
                let comps = parse_count(w[2], "colour component count")?;
                // Bytes in binary files, floats in [0, 1] in ASCII ones.
                let ty = if enc == Encoding::Ascii {
                    "float"
                } else {
                    "unsigned_char"
                };
                read_vtk_array(&mut c, ty, n, comps, enc, w[1])?;
            }
            "LOOKUP_TABLE" if w.len() >= 3 => {
                in_section(section, "LOOKUP_TABLE")?;
                // RGBA per entry: bytes (binary) or floats (ASCII); no metadata.
                let size = parse_count(w[2], "lookup table size")?;
                if enc == Encoding::Ascii {
                    read_nums(&mut c, size.saturating_mul(4), Num::F32, enc, w[1])?;
                } else {
                    c.fits(size, 4, "LOOKUP_TABLE")?;
                    c.bytes(size * 4, "LOOKUP_TABLE")?;
                    skip_newline(&mut c);
                }
            }
            "VECTORS" | "NORMALS" | "TENSORS" | "TENSORS6" | "GLOBAL_IDS" | "PEDIGREE_IDS"
            | "EDGE_FLAGS"
                if w.len() >= 3 =>
            {
                let (_, n) = in_section(section, &kw)?;
                let comps = match kw.as_str() {
                    "VECTORS" | "NORMALS" => 3,
                    "TENSORS" => 9,
                    "TENSORS6" => 6,
                    _ => 1,
                };
                read_vtk_array(&mut c, w[2], n, comps, enc, w[1])?;
            }
            "TEXTURE_COORDINATES" if w.len() >= 4 => {
                let (_, n) = in_section(section, "TEXTURE_COORDINATES")?;
                let d = parse_count(w[2], "dimension")?;
                read_vtk_array(&mut c, w[3], n, d, enc, w[1])?;
            }
            "FIELD" if w.len() >= 3 => {
                let arrays = parse_count(w[2], "FIELD array count")?;
                c.fits(arrays, 8, "FIELD arrays")?;
                for _ in 0..arrays {
                    let h = c.content_line("FIELD array header")?;
                    if h == "NULL_ARRAY" {
                        continue;
                    }
                    let a: Vec<&str> = h.split_whitespace().collect();
                    if a.len() < 4 {
                        return Err(format!("line {}: bad FIELD array header {h:?}", c.line_no));
                    }
                    let comps = parse_count(a[1], "component count")?;
                    let tuples = parse_count(a[2], "tuple count")?;
                    let v = read_vtk_array(&mut c, a[3], tuples, comps, enc, a[0])?;
                    // Point arrays of one component are per-vertex scalars;
                    // dataset-level FIELD data (before POINT_DATA) is not.
                    if let (Some((true, n)), 1, Some(v)) = (section, comps, v) {
                        if tuples == n {
                            mesh.scalars.push((vtk_decode(a[0]), v));
                        }
                    }
                }
            }
            _ => {
                return Err(format!(
                    "line {}: unexpected or unsupported content {:?}",
                    c.line_no,
                    l.chars().take(40).collect::<String>()
                ))
            }
        }
    }
    if !have_points {
        return Err("no POINTS section".into());
    }
    if mesh.faces.is_empty() {
        return Err("no POLYGONS".into());
    }
    Ok((mesh, space))
}

fn skip_newline(c: &mut Cursor) {
    if c.b.get(c.pos) == Some(&b'\n') {
        c.pos += 1;
    }
}

/// A cell section, either legacy (`n size` then `k i0 .. ik-1` per cell, as
/// 4-byte ints in binary) or VTK 5.1 (`n_offsets n_conn` then OFFSETS and
/// CONNECTIVITY arrays of the type their headers name).
fn read_vtk_cells(c: &mut Cursor, w: &[&str], enc: Encoding) -> R<Vec<Vec<u32>>> {
    let a = parse_count(w[1], "cell count")?;
    let b = parse_count(w[2], "cell size")?;
    let save = (c.pos, c.line_no);
    let next = c.line().unwrap_or_default().trim().to_string();
    if next.to_ascii_uppercase().starts_with("OFFSETS") {
        let array = |c: &mut Cursor, header: &str, n: usize, what: &str| {
            let t = header.split_whitespace().nth(1).unwrap_or("vtktypeint64");
            read_vtk_array(c, t, n, 1, enc, what)?.ok_or(format!("{what} of type {t:?}"))
        };
        let offsets = array(c, &next, a, "OFFSETS")?;
        let h = c.content_line("CONNECTIVITY")?.to_string();
        if !h.to_ascii_uppercase().starts_with("CONNECTIVITY") {
            return Err(format!("expected CONNECTIVITY, found {h:?}"));
        }
        let conn = array(c, &h, b, "CONNECTIVITY")?;
        let offs: Vec<usize> = offsets
            .iter()
            .map(|&o| as_index(o, "offset").map(|o| o as usize))
            .collect::<R<_>>()?;
        let mut cells = Vec::with_capacity(a.saturating_sub(1));
        for win in offs.windows(2) {
            if win[0] > win[1] || win[1] > conn.len() {
                return Err("OFFSETS not increasing or beyond CONNECTIVITY".into());
            }
            cells.push(
                conn[win[0]..win[1]]
                    .iter()
                    .map(|&v| as_index(v, "vertex index"))
                    .collect::<R<_>>()?,
            );
        }
        return Ok(cells);
    }
    (c.pos, c.line_no) = save;
    let min = if enc == Encoding::Ascii { 2 } else { 4 };
    c.fits(b, min, "cells")?;
    let mut cells = Vec::with_capacity(a.min(b));
    let mut used = 0usize;
    for _ in 0..a {
        let k = as_index(read_num(c, Num::I32, enc, "cell size")?, "cell size")? as usize;
        c.fits(k, min, "cell")?;
        used += 1 + k;
        if used > b {
            return Err("cells hold more indices than the section size says".into());
        }
        let cell = (0..k)
            .map(|_| as_index(read_num(c, Num::I32, enc, "vertex index")?, "vertex index"))
            .collect::<R<Vec<u32>>>()?;
        cells.push(cell);
    }
    if used != b {
        return Err(format!(
            "cell section size {b} but cells hold {used} values"
        ));
    }
    if enc != Encoding::Ascii {
        skip_newline(c);
    }
    Ok(cells)
}

/// OBJ statements that are valid but carry nothing a polygon mesh needs.
const OBJ_IGNORED: &[&str] = &[
    "vt",
    "vn",
    "vp",
    "l",
    "p",
    "g",
    "o",
    "s",
    "mg",
    "usemtl",
    "mtllib",
    "cstype",
    "deg",
    "bmat",
    "step",
    "curv",
    "curv2",
    "surf",
    "parm",
    "trim",
    "hole",
    "scrv",
    "sp",
    "end",
    "con",
    "bevel",
    "c_interp",
    "d_interp",
    "lod",
    "shadow_obj",
    "trace_obj",
    "ctech",
    "stech",
    "usemap",
    "maplib",
];

/// The OBJ file's lines with backslash continuations joined (part of the OBJ
/// spec: a long `f` line may be split), each with the 0-based number of the
/// line it starts on, for the messages.
fn obj_logical_lines(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut pending: Option<(usize, String)> = None;
    for (no, line) in text.lines().enumerate() {
        let (start, mut joined) = pending.take().unwrap_or((no, String::new()));
        match line.trim_end().strip_suffix('\\') {
            Some(head) => {
                joined.push_str(head);
                joined.push(' ');
                pending = Some((start, joined));
            }
            None => {
                joined.push_str(line);
                out.push((start, joined));
            }
        }
    }
    out.extend(pending);
    out
}

fn parse_obj(b: &[u8]) -> R<(PolyMesh, Option<Space>)> {
    let text = std::str::from_utf8(b).map_err(|_| "garbage: not a text file")?;
    // Some Windows exporters start the file with a UTF-8 byte order mark.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut mesh = PolyMesh::default();
    let mut space = None;
    for (no, line) in obj_logical_lines(text) {
        let line = line.as_str();
        let (l, comment) = line.split_once('#').unwrap_or((line, ""));
        space = merge_space(space, space_tag(comment)?)?;
        let l = l.trim();
        if l.is_empty() {
            continue;
        }
        let mut it = l.split_whitespace();
        let kw = it.next().unwrap_or("");
        match kw {
            "v" => {
                let c: Vec<f64> = it
                    .take(3)
                    .map(|t| t.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| format!("line {}: bad vertex {l:?}", no + 1))?;
                if c.len() != 3 {
                    return Err(format!("line {}: vertex needs 3 coordinates", no + 1));
                }
                mesh.positions.push(Vec3::new(c[0], c[1], c[2]));
            }
            "f" => {
                let n = mesh.positions.len() as i64;
                let face = it
                    .map(|t| {
                        let i: i64 = t
                            .split('/')
                            .next()
                            .unwrap_or("")
                            .parse()
                            .map_err(|_| format!("line {}: bad face index {t:?}", no + 1))?;
                        // 1-based; negative counts back from the last vertex.
                        let i = if i < 0 { n + i } else { i - 1 };
                        if i < 0 || i >= n {
                            Err(format!(
                                "line {}: face index {t} out of range ({n} vertices so far)",
                                no + 1
                            ))
                        } else {
                            Ok(i as u32)
                        }
                    })
                    .collect::<R<Vec<u32>>>()?;
                mesh.faces.push(face);
            }
            k if OBJ_IGNORED.contains(&k) => {}
            _ => {
                return Err(format!(
                    "line {}: not an OBJ statement {:?}",
                    no + 1,
                    l.chars().take(40).collect::<String>()
                ))
            }
        }
    }
    if mesh.positions.is_empty() || mesh.faces.is_empty() {
        return Err("no vertices or no faces".into());
    }
    Ok((mesh, space))
}

#[derive(Debug)]
enum PlyProp {
    Scalar(String, Num),
    List(String, Num, Num),
}

fn parse_ply(b: &[u8]) -> R<(PolyMesh, Option<Space>)> {
    let mut c = Cursor::new(b);
    if c.line() != Some("ply") {
        return Err("not a PLY file (no 'ply' line)".into());
    }
    let mut enc = None;
    let mut space = None;
    let mut elements: Vec<(String, usize, Vec<PlyProp>)> = Vec::new();
    loop {
        let l = c.content_line("end_header")?;
        let w: Vec<&str> = l.split_whitespace().collect();
        match w[0] {
            "format" if w.len() >= 2 => {
                enc = Some(match w[1] {
                    "ascii" => Encoding::Ascii,
                    "binary_little_endian" => Encoding::LittleEndian,
                    "binary_big_endian" => Encoding::BigEndian,
                    f => return Err(format!("unknown PLY format {f:?}")),
                })
            }
            "comment" => space = merge_space(space, space_tag(l)?)?,
            "obj_info" => {}
            "element" if w.len() >= 3 => elements.push((
                w[1].to_string(),
                parse_count(w[2], "element count")?,
                vec![],
            )),
            "property" if w.len() >= 3 => {
                let el = elements.last_mut().ok_or("property before any element")?;
                if w[1] == "list" {
                    if w.len() < 5 {
                        return Err(format!("bad list property {l:?}"));
                    }
                    el.2.push(PlyProp::List(
                        w[4].to_string(),
                        Num::ply(w[2])?,
                        Num::ply(w[3])?,
                    ));
                } else {
                    el.2.push(PlyProp::Scalar(w[2].to_string(), Num::ply(w[1])?));
                }
            }
            "end_header" => break,
            _ => return Err(format!("bad PLY header line {l:?}")),
        }
    }
    let enc = enc.ok_or("PLY header has no format line")?;
    let mut mesh = PolyMesh::default();
    let mut have_vertices = false;
    for (name, count, props) in &elements {
        let min: usize = props
            .iter()
            .map(|p| match (p, enc) {
                (_, Encoding::Ascii) => 2,
                (PlyProp::Scalar(_, t), _) => t.size(),
                (PlyProp::List(_, t, _), _) => t.size(),
            })
            .sum();
        c.fits(*count, min.max(1), name)?;
        if name == "vertex" {
            let mut cols: Vec<Vec<f64>> =
                props.iter().map(|_| Vec::with_capacity(*count)).collect();
            for _ in 0..*count {
                for (p, col) in props.iter().zip(cols.iter_mut()) {
                    match p {
                        PlyProp::Scalar(n, t) => col.push(read_num(&mut c, *t, enc, n)?),
                        PlyProp::List(n, ..) => {
                            return Err(format!("list property {n} on vertices"))
                        }
                    }
                }
            }
            let col = |want: &str| {
                props
                    .iter()
                    .position(|p| matches!(p, PlyProp::Scalar(n, _) if n == want))
                    .ok_or(format!("vertex element has no {want} property"))
            };
            let (x, y, z) = (col("x")?, col("y")?, col("z")?);
            mesh.positions = (0..*count)
                .map(|i| Vec3::new(cols[x][i], cols[y][i], cols[z][i]))
                .collect();
            for (i, p) in props.iter().enumerate() {
                if let PlyProp::Scalar(n, _) = p {
                    if i != x && i != y && i != z {
                        mesh.scalars.push((n.clone(), std::mem::take(&mut cols[i])));
                    }
                }
            }
            have_vertices = true;
        } else {
            let is_face = name == "face";
            for _ in 0..*count {
                for p in props {
                    match p {
                        PlyProp::Scalar(n, t) => {
                            read_num(&mut c, *t, enc, n)?;
                        }
                        PlyProp::List(n, tc, ti) => {
                            let k = as_index(read_num(&mut c, *tc, enc, n)?, "list length")?;
                            let min = if enc == Encoding::Ascii { 2 } else { ti.size() };
                            c.fits(k as usize, min, n)?;
                            // Only the connectivity list holds indices; other
                            // lists (MeshLab's float `texcoord`) are skipped.
                            if is_face && (n == "vertex_indices" || n == "vertex_index") {
                                let idx = (0..k)
                                    .map(|_| {
                                        as_index(read_num(&mut c, *ti, enc, n)?, "vertex index")
                                    })
                                    .collect::<R<Vec<u32>>>()?;
                                mesh.faces.push(idx);
                            } else {
                                for _ in 0..k {
                                    read_num(&mut c, *ti, enc, n)?;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    if !have_vertices {
        return Err("no vertex element".into());
    }
    if mesh.faces.is_empty() {
        return Err("no faces".into());
    }
    Ok((mesh, space))
}
