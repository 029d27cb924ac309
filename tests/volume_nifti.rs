//! NIfTI reading: round trips of every datatype, header conventions
//! (scl_slope/inter, sform > qform > pixdim, 4D) and every bad input of issue #2.

use nalgebra::Matrix4;
use organflow::volume::nifti_io::{encode_volume, read_image_bytes, NiftiScalar};
use organflow::volume::{read_image, write_volume, Grid, Volume};
use organflow::Vec3;
use proptest::prelude::*;
use std::io::Write;
use std::path::Path;

mod log_capture;

fn oblique_grid(dims: [usize; 3]) -> Grid {
    // 30 degrees about z, anisotropic spacing, non-zero origin.
    let (s, c) = (30f64.to_radians().sin(), 30f64.to_radians().cos());
    let sp = [0.8, 1.1, 2.0];
    let mut a = Matrix4::identity();
    let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
    for i in 0..3 {
        for j in 0..3 {
            a[(i, j)] = r[i][j] * sp[j];
        }
    }
    a[(0, 3)] = -12.5;
    a[(1, 3)] = 3.25;
    a[(2, 3)] = 40.0;
    Grid { dims, affine: a }
}

fn volume_of<T: Clone>(f: impl Fn(usize, usize, usize) -> T) -> Volume<T> {
    let g = oblique_grid([5, 4, 3]);
    let data = ndarray::Array3::from_shape_fn((5, 4, 3), |(i, j, k)| f(i, j, k));
    Volume { grid: g, data }
}

fn gz(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

fn round_trip<T: NiftiScalar + Clone>(
    f: impl Fn(usize, usize, usize) -> T,
    to_f64: impl Fn(T) -> f64,
) {
    let v = volume_of(&f);
    let dir = tempfile::tempdir().unwrap();
    for name in ["a.nii", "a.nii.gz"] {
        let p = dir.path().join(name);
        write_volume(&p, &v).unwrap();
        let img = read_image(&p).unwrap();
        assert_eq!(img.voxel_type, T::TYPE);
        assert_eq!(img.volume.grid.dims, [5, 4, 3]);
        // Affine stored as f32: 1e-5 mm.
        assert!((img.volume.grid.affine - v.grid.affine).abs().max() < 1e-5);
        for ((i, j, k), &x) in img.volume.data.indexed_iter() {
            assert_eq!(x, to_f64(f(i, j, k)), "{name} voxel {i},{j},{k}");
        }
    }
}

#[test]
fn every_datatype_round_trips_nii_and_gz() {
    round_trip(|i, j, k| (i + 5 * j + 20 * k) as u8, |x| x as f64);
    round_trip(|i, j, k| (i as i8) - (j as i8) * 30 - k as i8, |x| x as f64);
    round_trip(|i, j, k| (i * 1000 + j * 7 + k) as u16, |x| x as f64);
    round_trip(|i, j, k| (i as i16) * -3000 + (j * k) as i16, |x| x as f64);
    round_trip(
        |i, j, k| (i as u32) * 4_000_000 + (j + k) as u32,
        |x| x as f64,
    );
    round_trip(
        |i, j, k| (i as i32) * -400_000_000 + (j + k) as i32,
        |x| x as f64,
    );
    round_trip(
        |i, j, k| i as f32 * 0.25 - j as f32 + k as f32 * 1e-3,
        |x| x as f64,
    );
    round_trip(|i, j, k| i as f64 * 0.1 - j as f64 * 1e10 + k as f64, |x| x);
}

fn put_f32(b: &mut [u8], at: usize, v: f32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}
fn put_i16(b: &mut [u8], at: usize, v: i16) {
    b[at..at + 2].copy_from_slice(&v.to_le_bytes());
}

fn small_u8() -> Vec<u8> {
    encode_volume(&volume_of(|i, j, k| ((i + j + k) % 3) as u8))
}

fn read(name: &str, bytes: &[u8]) -> Result<organflow::volume::Image, String> {
    read_image_bytes(Path::new(name), bytes).map_err(|e| e.to_string())
}

#[test]
fn scl_slope_and_inter_are_applied() {
    let mut b = small_u8();
    put_f32(&mut b, 112, 2.5);
    put_f32(&mut b, 116, -1.0);
    let img = read("s.nii", &b).unwrap();
    for ((i, j, k), &x) in img.volume.data.indexed_iter() {
        assert_eq!(x, ((i + j + k) % 3) as f64 * 2.5 - 1.0);
    }
}

#[test]
fn qform_used_when_no_sform_then_pixdim() {
    let mut b = small_u8();
    put_i16(&mut b, 254, 0); // sform_code
    put_i16(&mut b, 252, 1); // qform_code
                             // 90 degrees about z: (a, b, c, d) = (cos 45, 0, 0, sin 45).
    put_f32(&mut b, 256, 0.0);
    put_f32(&mut b, 260, 0.0);
    put_f32(&mut b, 264, std::f32::consts::FRAC_1_SQRT_2);
    put_f32(&mut b, 268, 7.0);
    put_f32(&mut b, 272, 8.0);
    put_f32(&mut b, 276, 9.0);
    put_f32(&mut b, 80, 2.0);
    put_f32(&mut b, 84, 3.0);
    put_f32(&mut b, 88, 4.0);
    let a = read("q.nii", &b).unwrap().volume.grid.affine;
    let want = Matrix4::new(
        0.0, -3.0, 0.0, 7.0, 2.0, 0.0, 0.0, 8.0, 0.0, 0.0, 4.0, 9.0, 0.0, 0.0, 0.0, 1.0,
    );
    assert!((a - want).abs().max() < 1e-5, "{a}");
    put_i16(&mut b, 252, 0);
    let a = read("p.nii", &b).unwrap().volume.grid.affine;
    let want = Matrix4::new_nonuniform_scaling(&Vec3::new(2.0, 3.0, 4.0));
    assert!((a - want).abs().max() < 1e-6, "{a}");
}

/// Written codes: what `SpaceCodes::derived` gives for a grid derived from an
/// input, read back as written; a qform exactly when the axes are orthogonal.
#[test]
fn space_codes_and_qform_are_written_as_documented() {
    use organflow::volume::nifti_io::encode_volume_coded;
    use organflow::volume::SpaceCodes;
    let c = |sform, qform| SpaceCodes { sform, qform };
    // (input, fields): the input's codes where it had them, else the other
    // form's code, "aligned" (2) when it had none.
    for (input, want) in [
        (c(0, 0), c(2, 2)),
        (c(1, 0), c(1, 1)),
        (c(0, 1), c(1, 1)),
        (c(1, 2), c(1, 2)),
        (c(4, 0), c(4, 4)),
    ] {
        assert_eq!(input.derived(), want, "{input:?}");
    }
    let header = |b: &[u8]| nifti::NiftiHeader::from_reader(&b[..348]).unwrap();
    let v = volume_of(|i, j, k| ((i + j + k) % 3) as u8);
    let b = encode_volume_coded(&v, c(1, 3), None);
    assert_eq!(read("c.nii", &b).unwrap().space_codes, c(1, 3));
    let h = header(&b);
    assert_eq!((h.sform_code, h.qform_code), (1, 3));
    // The oblique grid's qform (by the `nifti` crate) is its sform, to the
    // f32 rounding of the header (1e-5 mm at a 40 mm offset).
    let gap = (h.qform_affine::<f64>() - h.sform_affine::<f64>())
        .abs()
        .max();
    assert!(gap < 1e-5, "qform differs from sform by {gap}");
    // Half turns (trace -1 rotations: LAS / MNI-style diag(-1, 1, -1) got a
    // qform with x and z flipped, 209 mm off) and reflections (qfac -1).
    for d in [
        [-1.2, 1.0, -2.0],
        [-1.0, -1.0, 1.0],
        [1.0, -1.0, -1.0],
        [-2.0, 2.0, 2.0],
        [-1.0, -1.0, -1.0],
    ] {
        let mut w = v.clone();
        w.grid = Grid::axis_aligned([5, 4, 3], [1.0; 3], Vec3::new(-12.5, 3.25, 40.0));
        for (a, x) in d.iter().enumerate() {
            w.grid.affine[(a, a)] = *x;
        }
        let h = header(&encode_volume_coded(&w, c(1, 1), None));
        let gap = (h.qform_affine::<f64>() - h.sform_affine::<f64>())
            .abs()
            .max();
        assert!(gap < 1e-5, "diag {d:?}: qform differs from sform by {gap}");
    }
    // With shear there is no qform to write: code 0, the sform keeps its own.
    let mut sheared = v.clone();
    sheared.grid.affine[(0, 1)] += 0.3;
    let h = header(&encode_volume_coded(&sheared, c(1, 1), None));
    assert_eq!((h.sform_code, h.qform_code), (1, 0));
}

#[test]
fn four_d_gives_first_volume() {
    let mut b = small_u8();
    put_i16(&mut b, 40, 4);
    put_i16(&mut b, 48, 2);
    let first = b[352..].to_vec();
    b.extend(first.iter().map(|&x| x + 10));
    let img = read("4d.nii", &b).unwrap();
    assert_eq!(img.volumes_in_file, 2);
    for ((i, j, k), &x) in img.volume.data.indexed_iter() {
        assert_eq!(x, ((i + j + k) % 3) as f64);
    }
    // The declared second volume missing is a size mismatch.
    let err = read("4d.nii", &b[..b.len() - 5]).unwrap_err();
    assert!(
        err.contains("4d.nii") && err.contains("data size does not match"),
        "{err}"
    );
}

#[test]
fn missing_file_is_named() {
    let err = read_image(Path::new("/nonexistent/dir/m.nii.gz"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("/nonexistent/dir/m.nii.gz"), "{err}");
}

#[test]
fn gzip_problems_are_reported() {
    let z = gz(&small_u8());
    let err = read("t.nii.gz", &z[..z.len() / 2]).unwrap_err();
    assert!(err.contains("t.nii.gz") && err.contains("gzip"), "{err}");
    // Cut only the 8-byte trailer: the data are complete but the stream is not.
    let err = read("t.nii.gz", &z[..z.len() - 4]).unwrap_err();
    assert!(err.contains("gzip"), "{err}");
    let mut bad = z.clone();
    let n = bad.len();
    for b in &mut bad[20..n - 8] {
        *b ^= 0x5a;
    }
    let err = read("c.nii.gz", &bad).unwrap_err();
    assert!(err.contains("c.nii.gz"), "{err}");
    let err = read("plain.nii.gz", &small_u8()).unwrap_err();
    assert!(
        err.contains("plain.nii.gz") && err.contains("not gzip"),
        "{err}"
    );
}

/// Bytes after the gzip stream: zero padding (as some transfer tools append;
/// `gzip -d` accepts it) reads with a warning, other bytes are refused with
/// a message naming the file; a second gzip member is read on (as gzip does).
#[test]
fn bytes_after_the_gzip_stream() {
    let plain = small_u8();
    let want = read("t.nii", &plain).unwrap().volume.data;
    let z = gz(&plain);
    for pad in [1, 4, 512] {
        let mut padded = z.clone();
        padded.resize(z.len() + pad, 0);
        let (img, log) = log_capture::logged(|| read("pad.nii.gz", &padded));
        let img = img.unwrap_or_else(|e| panic!("{pad} zero bytes: {e}"));
        assert_eq!(img.volume.data, want);
        // Logged, and kept with the image in the same words (for a stream's notes).
        let warning =
            format!("pad.nii.gz: {pad} zero byte(s) of padding after the gzip stream ignored");
        assert!(log.contains(&warning), "{log}");
        assert_eq!(img.warnings, vec![warning]);
    }
    for junk in [&b"\x00\x00garbage"[..], b"\n", &[0, 0, 0, 1]] {
        let err = read("junk.nii.gz", &[&z[..], junk].concat()).unwrap_err();
        assert!(
            err.contains("junk.nii.gz")
                && err.contains(&format!(
                    "{} trailing byte(s) after the gzip stream",
                    junk.len()
                )),
            "{err}"
        );
    }
    // Two members (header, then the voxels), padded: read as one stream.
    let two = [gz(&plain[..352]), gz(&plain[352..]), vec![0; 3]].concat();
    assert_eq!(read("two.nii.gz", &two).unwrap().volume.data, want);
    let (img, log) = log_capture::logged(|| read("clean.nii.gz", &z));
    assert!(
        !log.contains("padding") && !log.contains("ignored"),
        "{log}"
    );
    assert!(img.unwrap().warnings.is_empty());
    // Two whole files joined (`cat a.nii.gz b.nii.gz`): both members are
    // valid gzip, so the first image is read and the second one's bytes
    // are warned about (they were dropped silently).
    let joined = [z.clone(), z.clone()].concat();
    let (img, log) = log_capture::logged(|| read("joined.nii.gz", &joined));
    let img = img.unwrap();
    assert_eq!(img.volume.data, want);
    let warning = format!(
        "joined.nii.gz: {} byte(s) after the data the header declares are ignored (two files \
         joined?)",
        plain.len()
    );
    assert!(log.contains(&warning), "{log}");
    assert_eq!(img.warnings, vec![warning]);
}

#[test]
fn header_sizes_are_checked_before_allocating() {
    let mut b = small_u8();
    put_i16(&mut b, 44, 0);
    let err = read("z.nii", &b).unwrap_err();
    assert!(
        err.contains("z.nii") && err.contains("dim[2] is 0"),
        "{err}"
    );
    // The stored i16, not the nifti crate's u16 reading (which said 65531).
    let mut b = small_u8();
    put_i16(&mut b, 42, -5);
    let err = read("neg.nii", &b).unwrap_err();
    assert!(
        err.contains("dim[1] is -5: a used dimension must be at least 1"),
        "{err}"
    );
    // dim[0] out of range in the byte order sizeof_hdr gives (the crate took
    // it for a byte-swapped header: "sizeof_hdr is 1543569408").
    let mut b = small_u8();
    put_i16(&mut b, 40, 8);
    let err = read("d8.nii", &b).unwrap_err();
    assert!(err.contains("dim[0] = 8 is not in 1..7"), "{err}");
    // A used 4th dimension of 0 (the data of several volumes behind it).
    let mut b = small_u8();
    put_i16(&mut b, 40, 4);
    put_i16(&mut b, 48, 0);
    let err = read("t0.nii", &b).unwrap_err();
    assert!(err.contains("dim[4] is 0"), "{err}");
    let mut b = small_u8();
    for a in 0..3 {
        put_i16(&mut b, 42 + 2 * a, 2000);
    }
    let err = read("big.nii", &b).unwrap_err();
    assert!(err.contains("over the limit of 2^31"), "{err}");
    // 1290^3 < 2^31 voxels but the file holds 60: size mismatch, no allocation.
    let mut b = small_u8();
    for a in 0..3 {
        put_i16(&mut b, 42 + 2 * a, 1290);
    }
    let err = read("short.nii", &b).unwrap_err();
    assert!(err.contains("data size does not match the header"), "{err}");
    let err = read("short.nii.gz", &gz(&b)).unwrap_err();
    assert!(err.contains("data size does not match the header"), "{err}");
    let b = small_u8();
    let err = read("cut.nii", &b[..300]).unwrap_err();
    assert!(err.contains("truncated header"), "{err}");
}

#[test]
fn unsupported_datatypes_are_named() {
    for (code, name) in [
        (32i16, "complex64"),
        (128, "RGB24"),
        (1792, "complex128"),
        (1024, "int64"),
    ] {
        let mut b = small_u8();
        put_i16(&mut b, 70, code);
        let err = read("c.nii", &b).unwrap_err();
        assert!(
            err.contains(name) && err.contains("unsupported datatype"),
            "{err}"
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
    /// Any byte mutation of a valid file (raw or gzip) gives Ok or Err, never a panic.
    #[test]
    fn mutated_files_never_panic(
        muts in proptest::collection::vec((0usize..412, any::<u8>()), 1..6),
        cut in 0usize..420,
        use_gz in any::<bool>(),
    ) {
        let mut b = small_u8();
        // Bias half the mutations into the header, where the sizes live.
        for (at, v) in &muts {
            let at = if at % 2 == 0 { at % 348 } else { at % b.len() };
            b[at] = *v;
        }
        if cut < b.len() && cut % 3 == 0 {
            b.truncate(cut);
        }
        if use_gz {
            let mut z = gz(&small_u8());
            for (at, v) in &muts {
                let n = z.len();
                z[at % n] = *v;
            }
            let _ = read_image_bytes(Path::new("m.nii.gz"), &z);
        } else {
            let _ = read_image_bytes(Path::new("m.nii"), &b);
        }
    }
}

/// Without an sform, a pixdim that is no voxel size (0, negative, NaN) is
/// read as 1 mm with a warning naming it (it was read so silently); with an
/// sform, pixdim is not used and nothing is said.
#[test]
fn a_pixdim_that_is_no_voxel_size_is_warned_about() {
    let mut b = small_u8();
    put_i16(&mut b, 254, 0); // sform_code
    put_i16(&mut b, 252, 0); // qform_code
    put_f32(&mut b, 80, 2.0);
    put_f32(&mut b, 84, 0.0);
    put_f32(&mut b, 88, f32::NAN);
    let img = read("p.nii", &b).unwrap();
    let a = img.volume.grid.affine;
    let want = Matrix4::new_nonuniform_scaling(&Vec3::new(2.0, 1.0, 1.0));
    assert!((a - want).abs().max() < 1e-6, "{a}");
    assert_eq!(img.warnings.len(), 2, "{:?}", img.warnings);
    assert!(
        img.warnings[0].contains("p.nii: pixdim[2] = 0 is not a voxel size")
            && img.warnings[0].contains("read as 1 mm"),
        "{:?}",
        img.warnings
    );
    assert!(
        img.warnings[1].contains("pixdim[3] = NaN"),
        "{:?}",
        img.warnings
    );
    // With the sform of small_u8, pixdim is not used: no warning.
    let mut b = small_u8();
    put_f32(&mut b, 84, 0.0);
    assert!(read("s.nii", &b).unwrap().warnings.is_empty());
}

/// An sform with 1e-4 mm voxels is refused for what it is, spacing too
/// small, with the value (it was called "singular"); a zero axis or parallel
/// axes are singular; NaN entries are "not finite".
#[test]
fn tiny_zero_and_nan_voxel_axes_are_named() {
    let sform = |diag: [f32; 3], first_row_y: f32| {
        let mut b = small_u8();
        for r in 0..3 {
            for c in 0..4 {
                put_f32(
                    &mut b,
                    280 + 16 * r + 4 * c,
                    if r == c { diag[r] } else { 0.0 },
                );
            }
        }
        put_f32(&mut b, 280 + 4, first_row_y);
        b
    };
    let e = read("t.nii", &sform([1e-4; 3], 0.0)).unwrap_err();
    assert!(
        e.contains("t.nii")
            && e.contains("the voxel spacing 1.000e-4 x 1.000e-4 x 1.000e-4 mm is too small")
            && e.contains("at least 1e-12 mm^3"),
        "{e}"
    );
    // 1e-3 mm voxels (1e-9 mm^3) are still read.
    assert!(read("ok.nii", &sform([1e-3; 3], 0.0)).is_ok());
    let e = read("z.nii", &sform([1.0, 0.0, 1.0], 0.0)).unwrap_err();
    assert!(e.contains("singular") && e.contains("0.000e0"), "{e}");
    // Axis y along x: parallel axes.
    let e = read("p.nii", &sform([1.0, 0.0, 1.0], 1.0)).unwrap_err();
    assert!(
        e.contains("singular") && e.contains("zero or parallel"),
        "{e}"
    );
    let e = read("n.nii", &sform([f32::NAN, 1.0, 1.0], 0.0)).unwrap_err();
    assert!(e.contains("not finite"), "{e}");
}

/// A dim beyond the 4th above 1 holds values per voxel, not volumes: refused
/// (a 5D file was read as "4D image with 2 volumes; using the first").
#[test]
fn a_5d_file_is_refused() {
    for a in 5..8 {
        let mut b = small_u8();
        put_i16(&mut b, 40, a as i16);
        put_i16(&mut b, 40 + 2 * a, 2);
        let second = b[352..].to_vec();
        b.extend(second);
        let err = read("vectors.nii", &b).unwrap_err();
        let want = format!(
            "vectors.nii: dim[{a}] = 2: several values per voxel (NIfTI's dim[5..7]: vectors, \
             tensors), not a mask"
        );
        assert_eq!(err, want);
    }
    // dim[5] = 1 (a 5D header with one component) is a 3D image.
    let mut b = small_u8();
    put_i16(&mut b, 40, 5);
    assert_eq!(read("one.nii", &b).unwrap().volumes_in_file, 1);
}

/// The data half of a .hdr/.img pair is named as such (it said "sizeof_hdr
/// is 0, not 348"), compressed or not and however short; the .hdr keeps its
/// own refusal.
#[test]
fn the_img_half_of_a_pair_is_named() {
    let data = vec![0u8; 60];
    let want = "the data half of an Analyze/NIfTI .hdr/.img pair, which is not read (its \
                header is in the .hdr): convert the pair to a single-file .nii";
    for (name, bytes) in [
        ("pair.img", data.repeat(10)),
        ("PAIR.IMG", data.clone()),
        ("pair.img.gz", gz(&data.repeat(10))),
        ("pair.img.gz", gz(&data)),
    ] {
        let err = read(name, &bytes).unwrap_err();
        assert_eq!(err, format!("{name}: {want}"));
    }
    // Another name keeps the header's own words.
    let err = read("x.nii", &data.repeat(10)).unwrap_err();
    assert!(err.contains("sizeof_hdr is 0, not 348"), "{err}");
    let mut hdr = small_u8()[..348].to_vec();
    hdr[344..348].copy_from_slice(b"ni1\0");
    let err = read("pair.hdr", &hdr).unwrap_err();
    assert!(err.contains("magic \"ni1\""), "{err}");
}

/// A vox_offset that is not a number is said to be so (it was "before the
/// end of the header"), and the warning reaches Image::warnings (a stream's
/// notes) as the reader's other warnings do.
#[test]
fn a_vox_offset_that_is_no_number_is_warned_about() {
    for (v, shown, what) in [
        (f32::NAN, "NaN", "is not a byte offset"),
        (f32::INFINITY, "inf", "is not a byte offset"),
        (f32::NEG_INFINITY, "-inf", "is not a byte offset"),
        (0.0, "0", "is before the end of the header"),
    ] {
        let mut b = small_u8();
        put_f32(&mut b, 108, v);
        let img = read("v.nii", &b).unwrap();
        let want = format!("v.nii: vox_offset {shown} {what}; reading the data from byte 352");
        assert_eq!(img.warnings, vec![want]);
    }
}

/// An empty file says so, named .gz or not (a .nii.gz said "named .gz but
/// not gzip-compressed").
#[test]
fn an_empty_file_says_so() {
    for name in ["e.nii", "e.nii.gz"] {
        let err = read(name, &[]).unwrap_err();
        assert_eq!(err, format!("{name}: empty file (0 bytes)"));
    }
}

/// What the README says of scl_slope/scl_inter: applied when the slope is
/// finite and non-zero; a slope of 0, NaN or infinity is no scaling (the
/// intercept then unused too); a NaN or infinite intercept with a usable
/// slope is read as 0, without a warning.
#[test]
fn scaling_by_a_slope_or_intercept_that_is_no_number() {
    let scaled = |slope: f32, inter: f32| {
        let mut b = small_u8();
        put_f32(&mut b, 112, slope);
        put_f32(&mut b, 116, inter);
        let img = read("s.nii", &b).unwrap();
        assert!(img.warnings.is_empty(), "{:?}", img.warnings);
        let one = img.volume.data.iter().position(|&x| x != 0.0).unwrap();
        (
            img.volume.data.iter().nth(one).copied().unwrap(),
            img.scaled,
        )
    };
    // Voxel values are 0, 1, 2: the first non-zero stored one is 1.
    for slope in [0.0, f32::NAN, f32::INFINITY] {
        assert_eq!(scaled(slope, 5.0), (1.0, false), "slope {slope}");
    }
    for inter in [f32::NAN, f32::INFINITY] {
        assert_eq!(scaled(2.0, inter), (2.0, true), "intercept {inter}");
        assert_eq!(scaled(1.0, inter), (1.0, false), "intercept {inter}");
    }
}
