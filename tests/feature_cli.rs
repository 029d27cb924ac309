//! `organflow feature` end to end: outputs, options and every bad input of
//! issue #2 (message naming the file and the problem, non-zero exit, no panic).

use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::volume::nifti_io::encode_volume;
use organflow::volume::{read_image, write_volume, Grid, Volume};
use organflow::Vec3;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

fn run(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_organflow"))
        .arg("feature")
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked"), "{stderr}");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).to_string(),
        stderr,
    )
}

fn ball_file(dir: &Path) -> PathBuf {
    let p = dir.join("ball.nii.gz");
    write_volume(
        &p,
        &shape_mask(
            &Shape::Ball { radius: 12.0 },
            Vec3::new(1.0, 2.0, 3.0),
            [1.0; 3],
        ),
    )
    .unwrap();
    p
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn writes_csv_json_and_fields() {
    let dir = tempfile::tempdir().unwrap();
    let mask = ball_file(dir.path());
    let csv = dir.path().join("f.csv");
    let fields = dir.path().join("fields");
    let (ok, stdout, stderr) = run(&[
        s(&mask),
        "--out",
        s(&csv),
        "--json",
        "--save-fields",
        s(&fields),
    ]);
    assert!(ok, "{stderr}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("x,y,z,h,L0,L1,G,feature"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert!(rows.len() > 500, "{} rows", rows.len());
    for r in &rows {
        assert_eq!(r.len(), 8);
        assert!((r[6] - (r[4] + r[5])).abs() < 1e-9, "G = L0 + L1");
        assert!(r[7] > 0.0 && r[3] > 0.0 && r[3] < 1.0);
    }
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    for key in [
        "radius_mm",
        "center_mm",
        "grid",
        "domain_voxels",
        "cycles",
        "residual",
        "upwind_dropped",
        "ms",
        "total_ms",
    ] {
        assert!(j.get(key).is_some(), "missing {key} in {j}");
    }
    for step in [
        "read", "cleanup", "erosion", "pca", "laplace", "normals", "lengths", "sampling",
    ] {
        assert!(j["ms"][step].is_number(), "missing ms.{step}");
    }
    // Median centre of a ball centred at (1, 2, 3) on a lattice through it.
    let c: Vec<f64> = j["center_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(
        (c[0] - 1.0).abs() < 0.51 && (c[1] - 2.0).abs() < 0.51 && (c[2] - 3.0).abs() < 0.51,
        "{c:?}"
    );
    let grid: Vec<usize> = j["grid"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    for name in ["h", "L0", "L1", "G"] {
        let img = read_image(&fields.join(format!("{name}.nii.gz"))).unwrap();
        assert_eq!(img.volume.grid.dims.to_vec(), grid);
    }
}

#[test]
fn given_points_radius_and_centre() {
    let dir = tempfile::tempdir().unwrap();
    let mask = ball_file(dir.path());
    let pts = dir.path().join("p.csv");
    std::fs::write(&pts, "x,y,z\n13.0,2.0,3.0\n1.0,2.0,-9.0\n").unwrap();
    let csv = dir.path().join("f.csv");
    let (ok, _, stderr) = run(&[
        s(&mask),
        "--out",
        s(&csv),
        "--points",
        s(&pts),
        "--radius",
        "30",
        "--center",
        "1,2,3",
        "--tol",
        "1e-6",
    ]);
    assert!(ok, "{stderr}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 2);
    for r in rows {
        // L0 = R - |x - c| = 18 on a shell (0.5 voxel, as in the shell test).
        assert!((r[4] - 18.0).abs() < 0.5, "L0 {}", r[4]);
        assert!((r[7] - 30.0 / r[6]).abs() < 1e-9);
    }
    // A point outside the domain is an error naming it, the file and its
    // line (a comment line in between: the line is not the index + 2).
    std::fs::write(&pts, "x,y,z\n13.0,2.0,3.0\n# far\n400,0,0\n").unwrap();
    let (ok, _, stderr) = run(&[s(&mask), "--out", s(&csv), "--points", s(&pts)]);
    assert!(
        !ok && stderr.contains("p.csv line 4: point 1 (400.000"),
        "{stderr}"
    );
    std::fs::write(&pts, "a,b\n1,2\n").unwrap();
    let (ok, _, stderr) = run(&[s(&mask), "--out", s(&csv), "--points", s(&pts)]);
    assert!(!ok && stderr.contains("header x,y,z"), "{stderr}");
    std::fs::write(&pts, "x,y,z\n1,2\n").unwrap();
    let (ok, _, stderr) = run(&[s(&mask), "--out", s(&csv), "--points", s(&pts)]);
    assert!(!ok && stderr.contains("line 2"), "{stderr}");
}

fn expect_error(file: &Path, words: &[&str]) {
    let out = file.with_extension("csv");
    let (ok, _, stderr) = run(&[s(file), "--out", s(&out)]);
    assert!(!ok, "should fail: {}", file.display());
    let name = file.file_name().unwrap().to_str().unwrap();
    assert!(
        stderr.contains(name),
        "message should name {name}: {stderr}"
    );
    for w in words {
        assert!(stderr.contains(w), "message should say {w:?}: {stderr}");
    }
}

fn gz(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

#[test]
fn bad_inputs_fail_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    expect_error(&d.join("missing.nii.gz"), &["No such file"]);

    let ball = shape_mask(&Shape::Ball { radius: 8.0 }, Vec3::zeros(), [1.0; 3]);
    let raw = encode_volume(&ball);
    let z = gz(&raw);
    std::fs::write(d.join("trunc.nii.gz"), &z[..z.len() / 2]).unwrap();
    expect_error(&d.join("trunc.nii.gz"), &["gzip"]);
    let mut corrupt = z.clone();
    let n = corrupt.len();
    corrupt[n / 2..n - 8].iter_mut().for_each(|b| *b ^= 0x33);
    std::fs::write(d.join("corrupt.nii.gz"), &corrupt).unwrap();
    expect_error(&d.join("corrupt.nii.gz"), &[]);
    std::fs::write(d.join("plain.nii.gz"), &raw).unwrap();
    expect_error(&d.join("plain.nii.gz"), &["not gzip"]);

    let mut zero = raw.clone();
    zero[42..44].copy_from_slice(&0i16.to_le_bytes());
    std::fs::write(d.join("dim0.nii"), &zero).unwrap();
    expect_error(&d.join("dim0.nii"), &["dim[1] is 0"]);
    let mut huge = raw.clone();
    for a in 0..3 {
        huge[42 + 2 * a..44 + 2 * a].copy_from_slice(&2000i16.to_le_bytes());
    }
    std::fs::write(d.join("huge.nii"), &huge).unwrap();
    expect_error(&d.join("huge.nii"), &["2^31"]);
    std::fs::write(d.join("short.nii"), &raw[..raw.len() - 100]).unwrap();
    expect_error(&d.join("short.nii"), &["data size does not match"]);
    let mut nifti2_size = raw.clone();
    nifti2_size[0..4].copy_from_slice(&540i32.to_le_bytes());
    std::fs::write(d.join("size540.nii"), &nifti2_size).unwrap();
    expect_error(&d.join("size540.nii"), &["a NIfTI-2 file (sizeof_hdr 540)"]);
    let mut cplx = raw.clone();
    cplx[70..72].copy_from_slice(&32i16.to_le_bytes());
    std::fs::write(d.join("complex.nii"), &cplx).unwrap();
    expect_error(
        &d.join("complex.nii"),
        &["unsupported datatype", "complex64"],
    );
    let mut rgb = raw.clone();
    rgb[70..72].copy_from_slice(&128i16.to_le_bytes());
    std::fs::write(d.join("rgb.nii"), &rgb).unwrap();
    expect_error(&d.join("rgb.nii"), &["RGB24"]);

    let g = Grid::axis_aligned([20, 20, 20], [1.0; 3], Vec3::zeros());
    write_volume(&d.join("empty.nii.gz"), &Volume::filled(g.clone(), 0u8)).unwrap();
    expect_error(&d.join("empty.nii.gz"), &["empty"]);
    let mut thin = Volume::filled(g.clone(), 0u8);
    for i in 5..15 {
        for j in 5..15 {
            thin.data[[i, j, 10]] = 1;
            thin.data[[i, j, 11]] = 1;
        }
    }
    write_volume(&d.join("thin.nii.gz"), &thin).unwrap();
    expect_error(&d.join("thin.nii.gz"), &["erodes to nothing"]);
    let mut nan = ball.data.mapv(|v| v as f32);
    nan[[3, 4, 5]] = f32::NAN;
    write_volume(
        &d.join("nan.nii.gz"),
        &Volume {
            grid: ball.grid.clone(),
            data: nan,
        },
    )
    .unwrap();
    expect_error(&d.join("nan.nii.gz"), &["NaN"]);
    // An sform with shear (the solver assumes orthogonal axes): refused.
    let mut sheared = ball.clone();
    sheared.grid.affine[(0, 1)] = 0.4;
    write_volume(&d.join("shear.nii.gz"), &sheared).unwrap();
    expect_error(&d.join("shear.nii.gz"), &["not orthogonal", "shear"]);
}

#[test]
fn four_d_uses_the_first_volume_with_a_warning_and_border_masks_work() {
    let dir = tempfile::tempdir().unwrap();
    let ball = shape_mask(&Shape::Ball { radius: 10.0 }, Vec3::zeros(), [1.0; 3]);
    let mut raw = encode_volume(&ball);
    raw[40..42].copy_from_slice(&4i16.to_le_bytes());
    raw[48..50].copy_from_slice(&3i16.to_le_bytes());
    let vol = raw[352..].to_vec();
    raw.extend_from_slice(&vol);
    raw.extend_from_slice(&vol);
    let p = dir.path().join("four.nii");
    std::fs::write(&p, &raw).unwrap();
    let (ok, _, stderr) = run(&[s(&p), "--out", s(&dir.path().join("o.csv"))]);
    assert!(ok, "{stderr}");
    assert!(
        stderr.contains("4D image with 3 volumes; using the first"),
        "{stderr}"
    );

    // A mask cut by the image border.
    let g = Grid::axis_aligned([18, 30, 30], [1.0; 3], Vec3::new(-5.0, -14.5, -14.5));
    let cut = organflow::simulate::shapes::rasterize(&g, |q| q.norm() <= 12.0);
    let p = dir.path().join("cut.nii.gz");
    write_volume(&p, &cut).unwrap();
    let (ok, _, stderr) = run(&[s(&p), "--out", s(&dir.path().join("c.csv"))]);
    assert!(ok, "{stderr}");
}

/// The saved fields declare the mask's frame: a mask in scanner space (sform
/// code 1, no qform) on a rotated, flipped, anisotropic lattice gives fields
/// whose sform and qform (read by the `nifti` crate, an independent reader)
/// are both the solver grid's affine, with codes 1 and 1 (they were 2 and 0).
#[test]
fn saved_fields_carry_the_masks_frame_in_sform_and_qform() {
    use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
    use organflow::geodesic::{GeodesicConfig, GeodesicSolver};
    use organflow::volume::{clean_mask, write_volume_coded, MaskConfig, SpaceCodes};
    let dir = tempfile::tempdir().unwrap();
    // Rotation by 0.7 rad about an oblique axis, x flipped (det < 0: qfac -1).
    let rot = Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(1.0, 2.0, 3.0)), 0.7);
    let lin = rot.matrix() * Matrix3::from_diagonal(&Vector3::new(-0.9, 1.1, 1.3));
    let dims = [31usize, 27, 23];
    let centre = Vec3::new(-40.0, 25.0, 60.0);
    let half = Vector3::new(15.0, 13.0, 11.0);
    let mut affine = nalgebra::Matrix4::identity();
    affine.fixed_view_mut::<3, 3>(0, 0).copy_from(&lin);
    affine
        .fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&(centre - lin * half));
    let grid = Grid { dims, affine };
    let ball = organflow::simulate::shapes::rasterize(&grid, |p| (p - centre).norm() <= 11.0);
    let mask = dir.path().join("scanner.nii.gz");
    let scanner = SpaceCodes { sform: 1, qform: 0 };
    write_volume_coded(&mask, &ball, scanner, None).unwrap();
    let fields = dir.path().join("fields");
    let csv = dir.path().join("f.csv");
    let (ok, _, stderr) = run(&[s(&mask), "--out", s(&csv), "--save-fields", s(&fields)]);
    assert!(ok, "{stderr}");
    // The solver grid, from the library on the same file.
    let cleaned = clean_mask(&read_image(&mask).unwrap(), &MaskConfig::default()).unwrap();
    let solved = GeodesicSolver::new(GeodesicConfig::default())
        .solve(&cleaned)
        .unwrap()
        .grid;
    for name in ["h", "L0", "L1", "G"] {
        let h = nifti::NiftiHeader::from_file(fields.join(format!("{name}.nii.gz"))).unwrap();
        assert_eq!((h.sform_code, h.qform_code), (1, 1), "{name}");
        assert_eq!(h.pixdim[0], -1.0, "{name}: qfac");
        // 1e-4 mm: the header holds f32s (about 1e-5 mm at these 60 mm offsets).
        for (form, m) in [
            ("sform", h.sform_affine::<f64>()),
            ("qform", h.qform_affine::<f64>()),
        ] {
            let gap = corner_gap(rows(&m), &solved, Vec3::zeros());
            assert!(
                gap < 1e-4,
                "{name} {form}: corners {gap} mm off the solver grid"
            );
        }
    }
}

/// Largest distance (mm) between where an affine's rows `a` put the corners
/// of `grid` and where `grid` moved by `shift` puts them.
fn corner_gap(a: [[f64; 4]; 3], grid: &Grid, shift: Vec3) -> f64 {
    let mut worst = 0.0f64;
    for c in 0..8 {
        let ijk = [0, 1, 2].map(|b| ((c >> b) & 1) as f64 * (grid.dims[b] - 1) as f64);
        let want = grid.to_world(Vec3::new(ijk[0], ijk[1], ijk[2])) + shift;
        for r in 0..3 {
            let got = a[r][3] + (0..3).map(|k| a[r][k] * ijk[k]).sum::<f64>();
            worst = worst.max((got - want[r]).abs());
        }
    }
    worst
}

/// A mask whose qform places it 50 mm away from its sform (both code 1): the
/// solver uses the sform (the standard's preference), and the saved fields
/// carry the sform's placement of the solver grid as their sform and the
/// qform's as their qform, so that they overlay the mask in a reader
/// preferring either (their qform was the sform's: 64 mm off the mask in a
/// qform reader).
#[test]
fn saved_fields_follow_a_qform_that_disagrees_with_the_sform() {
    use organflow::geodesic::{GeodesicConfig, GeodesicSolver};
    use organflow::volume::{clean_mask, write_volume_coded, MaskConfig, SpaceCodes};
    let dir = tempfile::tempdir().unwrap();
    let centre = Vec3::new(12.3, -7.6, 20.4);
    let grid = Grid::axis_aligned(
        [40, 36, 32],
        [1.0, 1.2, 1.1],
        centre - Vec3::new(20.0, 21.0, 17.0),
    );
    let ball = organflow::simulate::shapes::rasterize(&grid, |p| (p - centre).norm() <= 12.0);
    let shift = Vec3::new(50.0, -40.0, 30.0);
    let mut qform = grid.affine;
    for r in 0..3 {
        qform[(r, 3)] += shift[r];
    }
    let mask = dir.path().join("two_forms.nii");
    let codes = SpaceCodes { sform: 1, qform: 1 };
    write_volume_coded(&mask, &ball, codes, Some(&qform)).unwrap();
    let image = read_image(&mask).unwrap();
    assert!(
        image.other_qform.is_some(),
        "the qform is read as another placement"
    );
    let fields = dir.path().join("fields");
    let csv = dir.path().join("f.csv");
    let (ok, _, stderr) = run(&[s(&mask), "--out", s(&csv), "--save-fields", s(&fields)]);
    assert!(ok, "{stderr}");
    let cleaned = clean_mask(&image, &MaskConfig::default()).unwrap();
    let solved = GeodesicSolver::new(GeodesicConfig::default())
        .solve(&cleaned)
        .unwrap()
        .grid;
    let h = nifti::NiftiHeader::from_file(fields.join("h.nii.gz")).unwrap();
    assert_eq!((h.sform_code, h.qform_code), (1, 1));
    // 1e-4 mm: the header holds f32s.
    let sform_gap = corner_gap(rows(&h.sform_affine::<f64>()), &solved, Vec3::zeros());
    let qform_gap = corner_gap(rows(&h.qform_affine::<f64>()), &solved, shift);
    assert!(
        sform_gap < 1e-4,
        "sform corners {sform_gap} mm off the solver grid"
    );
    assert!(
        qform_gap < 1e-4,
        "qform corners {qform_gap} mm off the qform's placement"
    );
}

/// The top three rows of a 4x4 matrix (the `nifti` crate's nalgebra is not ours).
fn rows(m: &impl std::ops::Index<(usize, usize), Output = f64>) -> [[f64; 4]; 3] {
    [0, 1, 2].map(|r| [0, 1, 2, 3].map(|c| m[(r, c)]))
}

/// An --out that is the input mask (by any spelling) or the points file is
/// refused before anything is written (`feature m.nii.gz --out m.nii.gz`
/// exited 0 and replaced the mask by CSV); the input is unchanged.
#[test]
fn an_output_that_is_an_input_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let ball = ball_file(dir.path());
    let before = std::fs::read(&ball).unwrap();
    let points = dir.path().join("pts.csv");
    std::fs::write(&points, "x,y,z\n1,2,15\n").unwrap();
    let respelt = dir.path().join(".").join("ball.nii.gz");
    for (out, input) in [(&ball, &ball), (&respelt, &ball), (&points, &points)] {
        let (ok, _, err) = run(&[s(&ball), "--points", s(&points), "--out", s(out)]);
        assert!(
            !ok && err.contains(&format!(
                "--out {} is the input {}: it would be overwritten",
                out.display(),
                input.display()
            )),
            "{err}"
        );
    }
    assert_eq!(
        std::fs::read(&ball).unwrap(),
        before,
        "the mask was changed"
    );
    assert_eq!(std::fs::read_to_string(&points).unwrap(), "x,y,z\n1,2,15\n");
    // --save-fields: a mask named like a field file inside DIR (it was
    // overwritten by the h field), DIR equal to --out, and a DIR that is a
    // file are all refused before the solve (no CSV written).
    let fields = dir.path().join("fields");
    std::fs::create_dir(&fields).unwrap();
    let h = fields.join("h.nii.gz");
    std::fs::copy(&ball, &h).unwrap();
    let csv = dir.path().join("f.csv");
    let (ok, _, err) = run(&[s(&h), "--out", s(&csv), "--save-fields", s(&fields)]);
    assert!(
        !ok && err.contains("is the input") && err.contains("h.nii.gz"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(&h).unwrap(),
        before,
        "the mask in DIR was changed"
    );
    let (ok, _, err) = run(&[s(&ball), "--out", s(&csv), "--save-fields", s(&csv)]);
    assert!(
        !ok && err.contains("--out and --save-fields are the same path"),
        "{err}"
    );
    let (ok, _, err) = run(&[s(&ball), "--out", s(&csv), "--save-fields", s(&points)]);
    assert!(!ok && err.contains("is an existing file"), "{err}");
    assert!(!csv.exists(), "the CSV was written before the refusal");
}

/// A points file with a coordinate of 1e308 is named with the point in
/// exponent form (it printed 309 digits).
#[test]
fn a_huge_point_is_printed_in_exponent_form() {
    let dir = tempfile::tempdir().unwrap();
    let ball = ball_file(dir.path());
    let points = dir.path().join("huge.csv");
    std::fs::write(&points, "x,y,z\n1e308,2,3\n").unwrap();
    let out = dir.path().join("f.csv");
    let (ok, _, err) = run(&[s(&ball), "--points", s(&points), "--out", s(&out)]);
    assert!(
        !ok && err.contains("huge.csv line 2: point 0 (1.000e308, 2.000, 3.000) mm is outside"),
        "{err}"
    );
}

/// A mask whose voxels are 1e20 mm, or whose origin is 1e7 mm away, is
/// refused as the mesh refuses it (the first said only that the Laplace
/// solve stopped at a residual of 6e-1; the second was solved).
#[test]
fn a_mask_beyond_world_millimetres_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let ball = shape_mask(&Shape::Ball { radius: 8.0 }, Vec3::zeros(), [1.0; 3]);
    let mut huge = ball.clone();
    for a in 0..3 {
        huge.grid.affine[(a, a)] = 1e20;
    }
    let mut far = ball;
    for a in 0..3 {
        far.grid.affine[(a, 3)] += 1e7;
    }
    for (name, mask, centre) in [("huge.nii", huge, "e21, "), ("far.nii", far, "1.000e7")] {
        let file = dir.path().join(name);
        write_volume(&file, &mask).unwrap();
        expect_error(
            &file,
            &[
                "the sphere about the organ (centre (",
                centre,
                "reaches a coordinate of",
                "beyond 1e6 mm: not an organ in world millimetres (check the voxel spacing and \
                 the affine)",
            ],
        );
    }
}
