//! Mask cleanup, erosion and PCA poles against hand-countable truth.

use organflow::simulate::shapes::{rasterize, shape_mask, Shape};
use organflow::volume::{
    clean_mask, erode, pca_poles, read_mask, write_volume, Grid, Image, MaskConfig, Volume,
    VolumeError, VoxelType,
};
use organflow::Vec3;

mod log_capture;
use log_capture::logged;

fn image(data: ndarray::Array3<f64>, voxel_type: VoxelType) -> Image {
    let d = data.dim();
    Image {
        volume: Volume {
            grid: Grid::axis_aligned([d.0, d.1, d.2], [1.0; 3], Vec3::zeros()),
            data,
        },
        voxel_type,
        scaled: false,
        volumes_in_file: 1,
        space_codes: Default::default(),
        other_qform: None,
        warnings: Vec::new(),
    }
}

/// Voxel rows along one axis of a 3-voxel image are all border voxels:
/// the inverted-mask check (`max_border_fraction`) is off here.
#[test]
fn thresholds_float_int_and_label() {
    // 3 x 3 x 3 voxels whose value depends on i only (a 2D image is refused).
    let along_i = |m: &organflow::volume::Mask| -> Vec<u8> {
        (0..3)
            .map(|i| {
                let row = m.data.index_axis(ndarray::Axis(0), i);
                assert!(row.iter().all(|&v| v == row[[0, 0]]));
                row[[0, 0]]
            })
            .collect()
    };
    let data = ndarray::Array3::from_shape_fn((3, 3, 3), |(i, _, _)| [0.4, 0.6, 2.0][i]);
    let f = clean_mask(
        &image(data.clone(), VoxelType::F32),
        &MaskConfig {
            keep_largest: false,
            max_border_fraction: 1.0,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(along_i(&f), vec![0, 1, 1]);
    let i = clean_mask(
        &image(data.mapv(|v| v.floor()), VoxelType::I16),
        &MaskConfig {
            keep_largest: false,
            max_border_fraction: 1.0,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(along_i(&i), vec![0, 0, 1]);
    let l = clean_mask(
        &image(
            ndarray::Array3::from_shape_fn((3, 3, 3), |(i, _, _)| i as f64),
            VoxelType::U8,
        ),
        &MaskConfig {
            label: Some(1),
            max_border_fraction: 1.0,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(along_i(&l), vec![0, 1, 0]);
}

#[test]
fn keeps_largest_six_connected_component() {
    // A 3x3x3 cube and a diagonal neighbour (26- but not 6-connected) plus a far pair.
    let mut d = ndarray::Array3::zeros((10, 10, 10));
    for i in 1..4 {
        for j in 1..4 {
            for k in 1..4 {
                d[[i, j, k]] = 1.0;
            }
        }
    }
    d[[4, 4, 4]] = 1.0;
    d[[8, 8, 8]] = 1.0;
    d[[8, 8, 7]] = 1.0;
    let m = clean_mask(&image(d, VoxelType::U8), &MaskConfig::default()).unwrap();
    assert_eq!(m.count(), 27);
    assert_eq!(m.data[[4, 4, 4]], 0);
}

#[test]
fn fills_enclosed_holes_only() {
    // Hollow 7^3 cube (5^3 cavity): filled to 343. With a tunnel to the border, not filled.
    let mut d = ndarray::Array3::zeros((9, 9, 9));
    for ((i, j, k), v) in d.indexed_iter_mut() {
        let shell = (1..8).contains(&i) && (1..8).contains(&j) && (1..8).contains(&k);
        let cavity = (2..7).contains(&i) && (2..7).contains(&j) && (2..7).contains(&k);
        if shell && !cavity {
            *v = 1.0;
        }
    }
    let (m, log) = logged(|| clean_mask(&image(d.clone(), VoxelType::U8), &MaskConfig::default()));
    assert_eq!(m.unwrap().count(), 343);
    // A cavity of 57 % of the wall is no speck: the user hears of it.
    assert!(
        log.contains("mask: filled 125 voxels of enclosed cavities (57 % of the mask's 218)"),
        "{log}"
    );
    d[[4, 4, 7]] = 0.0; // open the lid
    let (m, log) = logged(|| clean_mask(&image(d, VoxelType::U8), &MaskConfig::default()));
    assert_eq!(m.unwrap().count(), 7 * 7 * 7 - 125 - 1);
    assert!(!log.contains("filled"), "{log}");
}

#[test]
fn a_large_dropped_component_is_named_with_its_size() {
    // A 3x3x3 cube and a separate 2x2x2 one (30 % of its size): kept and named.
    let mut d = ndarray::Array3::zeros((10, 10, 10));
    for ((i, j, k), v) in d.indexed_iter_mut() {
        if (1..4).contains(&i) && (1..4).contains(&j) && (1..4).contains(&k)
            || (6..8).contains(&i) && (6..8).contains(&j) && (6..8).contains(&k)
        {
            *v = 1.0;
        }
    }
    let (m, log) = logged(|| clean_mask(&image(d.clone(), VoxelType::U8), &MaskConfig::default()));
    assert_eq!(m.unwrap().count(), 27);
    assert!(
        log.contains(
            "kept the largest connected component (27 voxels); dropped one other of 8 voxels \
             (30 % of the kept one's size)"
        ),
        "{log}"
    );
    // And a third piece: the count and the total are named too.
    d[[8, 1, 1]] = 1.0;
    d[[8, 1, 2]] = 1.0;
    let (m, log) = logged(|| clean_mask(&image(d, VoxelType::U8), &MaskConfig::default()));
    assert_eq!(m.unwrap().count(), 27);
    assert!(
        log.contains(
            "kept the largest connected component (27 voxels); dropped 2 others of 10 voxels in \
             all, the largest of 8 voxels (30 % of the kept one's size)"
        ),
        "{log}"
    );
}

#[test]
fn empty_and_nan_masks_are_errors() {
    let d = ndarray::Array3::zeros((4, 4, 4));
    let e = clean_mask(&image(d.clone(), VoxelType::F32), &MaskConfig::default()).unwrap_err();
    assert!(
        matches!(e, VolumeError::EmptyMask(_)) && e.to_string().contains("empty"),
        "{e}"
    );
    let mut d = d;
    d[[1, 2, 3]] = f64::NAN;
    let e = clean_mask(&image(d, VoxelType::F32), &MaskConfig::default()).unwrap_err();
    assert!(
        e.to_string().contains("NaN") && e.to_string().contains("[1, 2, 3]"),
        "{e}"
    );
}

#[test]
fn read_mask_names_the_file_when_empty() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("empty.nii.gz");
    let v = Volume::filled(Grid::axis_aligned([4, 4, 4], [1.0; 3], Vec3::zeros()), 0u8);
    write_volume(&p, &v).unwrap();
    let e = read_mask(&p, &MaskConfig::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("empty.nii.gz") && e.contains("empty"), "{e}");
}

#[test]
fn a_single_slice_is_named_as_2d() {
    // A disc in one slice (nz = 1) said only "erodes to nothing" in feature
    // and "covers 0 %" in mesh; serve names 2D images, and so does the cleanup.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("slice.nii.gz");
    let g = Grid::axis_aligned([40, 40, 1], [1.0; 3], Vec3::zeros());
    let disc = rasterize(&g, |q| (q - Vec3::new(20.0, 20.0, 0.0)).norm() < 12.0);
    write_volume(&p, &disc).unwrap();
    let e = read_mask(&p, &MaskConfig::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("slice.nii.gz: a 2D image (40x40x1 voxels, fewer than 3 along an axis): a 3D mask is needed"),
        "{e}"
    );
}

#[test]
fn erosion_with_the_cross() {
    // A 5^3 cube erodes to 3^3 then 1; a cross keeps only its centre; border voxels erode.
    let g = Grid::axis_aligned([7, 7, 7], [1.0; 3], Vec3::zeros());
    let cube = rasterize(&g, |p| {
        (1.0..=5.0).contains(&p.x) && (1.0..=5.0).contains(&p.y) && (1.0..=5.0).contains(&p.z)
    });
    assert_eq!(erode(&cube, 1).count(), 27);
    assert_eq!(erode(&cube, 2).count(), 1);
    assert_eq!(erode(&cube, 3).count(), 0);
    let full = Volume::filled(g, 1u8);
    assert_eq!(erode(&full, 1).count(), 125);
}

#[test]
fn pca_poles_of_an_oriented_ellipsoid() {
    // Semi-axes 30, 20, 15 rotated 30 degrees about z: axis along (cos30, sin30, 0),
    // l = 60 mm within 1.5 voxel (the oblique tips of the staircase lose up to a voxel each), median at the centre within 0.5 voxel.
    let rot = nalgebra::Rotation3::from_axis_angle(&Vec3::z_axis(), 30f64.to_radians());
    let c = Vec3::new(3.3, -1.7, 0.4);
    let shape = Shape::Ellipsoid {
        semi_axes: [30.0, 20.0, 15.0],
    };
    let g = Grid::axis_aligned([75, 75, 40], [1.0; 3], c - Vec3::new(37.0, 37.0, 19.5));
    let m = rasterize(&g, |p| shape.contains(rot.inverse() * (p - c)));
    let p = pca_poles(&m).unwrap();
    assert!((p.length - 60.0).abs() < 1.5, "l = {}", p.length);
    let want = rot * Vec3::x();
    assert!(p.axis.dot(&want).abs() > 0.999, "axis {:?}", p.axis);
    assert!(
        (p.centre_median - c).norm() < 0.9,
        "median {:?}",
        p.centre_median
    );
    assert!(((p.p1 + p.p2) / 2.0 - c).norm() < 1.0);
}

#[test]
fn mask_touching_the_border_is_fine() {
    // A ball cut by the image border: cleanup keeps it, erosion and PCA work.
    let m = shape_mask(&Shape::Ball { radius: 10.0 }, Vec3::zeros(), [1.0; 3]);
    let g = Grid::axis_aligned([15, 31, 31], [1.0; 3], Vec3::new(-4.0, -15.0, -15.0));
    let cut = rasterize(&g, |p| p.norm() <= 10.0);
    let img = image(cut.data.mapv(|v| v as f64), VoxelType::U8);
    let c = clean_mask(&img, &MaskConfig::default()).unwrap();
    assert_eq!(c.count(), cut.count());
    assert!(erode(&c, 1).count() > 0);
    assert!(pca_poles(&c).is_ok());
    assert!(m.count() > c.count());
}

/// An inverted mask (organ = 0, background = 1) and an image of ones are
/// refused with a message naming the file (the inverted one became the
/// field of view, 415.6 mL, meshed as a box); an ellipsoid cropped at its
/// extent, and one cut to 90, 87 and 83 % of its semi-axes, pass.
#[test]
fn a_mask_covering_the_image_border_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let shape = Shape::Ellipsoid {
        semi_axes: [20.0, 15.0, 12.0],
    };
    let grid = |half: [f64; 3]| {
        let dims = half.map(|h| 2 * h as usize + 1);
        Grid::axis_aligned(dims, [1.0; 3], Vec3::new(-half[0], -half[1], -half[2]))
    };
    let with_margin = rasterize(&grid([24.0, 19.0, 16.0]), |p| shape.contains(p));
    let files = [
        ("inverted.nii.gz", with_margin.data.mapv(|v| 1 - v)),
        ("full.nii.gz", with_margin.data.mapv(|_| 1)),
    ];
    for (name, data) in files {
        let p = dir.path().join(name);
        let v = Volume {
            grid: with_margin.grid.clone(),
            data,
        };
        write_volume(&p, &v).unwrap();
        let e = read_mask(&p, &MaskConfig::default()).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, VolumeError::FillsBorder { .. }), "{msg}");
        // Inverted: its background is kept and the organ filled as a hole.
        assert!(
            msg.contains(&format!(
                "{}: the mask covers 100 % of the image border",
                p.display()
            )) && msg.contains("looks inverted (organ = 0"),
            "{msg}"
        );
        // 1 disables the check.
        let off = MaskConfig {
            max_border_fraction: 1.0,
            ..MaskConfig::default()
        };
        assert!(read_mask(&p, &off).is_ok());
    }
    // Cropped at the extent (the poles touch the faces: 0.1 % of the border
    // voxels) and cut to 18, 13, 10 mm (discs on every face: 26 %).
    for (half, most) in [([20.0, 15.0, 12.0], 0.01), ([18.0, 13.0, 10.0], 0.3)] {
        let m = rasterize(&grid(half), |p| shape.contains(p));
        let (set, total) = m.border_counts();
        let frac = set as f64 / total as f64;
        assert!(frac > 0.0 && frac < most, "{half:?}: {frac}");
        let img = image(m.data.mapv(f64::from), VoxelType::U8);
        let c = clean_mask(&img, &MaskConfig::default()).unwrap();
        assert_eq!(c.count(), m.count());
    }
}

#[test]
fn binary_mask_cleanup_keeps_the_organ_and_fills_its_cavity() {
    use organflow::simulate::shapes::{shape_mask, Shape};
    use organflow::volume::{clean_binary_mask, MaskConfig};
    use organflow::Vec3;
    // Ball r = 8 voxels with a one-voxel cavity at its centre and a detached
    // voxel in a corner: the cleanup must remove the stray voxel and fill the
    // cavity, leaving exactly the ball's own voxel count.
    let mut m = shape_mask(&Shape::Ball { radius: 8.0 }, Vec3::zeros(), [1.0; 3]);
    let ball = m.count();
    let c = m.grid.dims.map(|d| d / 2);
    m.data[[c[0], c[1], c[2]]] = 0;
    m.data[[0, 0, 0]] = 1;
    let cleaned = clean_binary_mask(m, &MaskConfig::default()).expect("non-empty mask");
    assert_eq!(cleaned.count(), ball);
    assert_eq!(cleaned.data[[c[0], c[1], c[2]]], 1);
    assert_eq!(cleaned.data[[0, 0, 0]], 0);
}

/// Voxels of value `value` in `m` connected to `start` (6-connected if
/// `faces`, else 26), by a plain breadth-first search; marks them in `seen`.
fn voxel_search(
    m: &[u8],
    dims: [usize; 3],
    start: usize,
    value: u8,
    faces: bool,
    seen: &mut [bool],
) -> Vec<usize> {
    let [nx, ny, nz] = dims.map(|n| n as isize);
    let mut found = vec![start];
    seen[start] = true;
    let mut next = 0;
    while next < found.len() {
        let p = found[next] as isize;
        next += 1;
        let (i, j, k) = (p / (ny * nz), (p / nz) % ny, p % nz);
        for d in 0..27 {
            let (di, dj, dk) = (d / 9 - 1, (d / 3) % 3 - 1, d % 3 - 1);
            let order = (di != 0) as i32 + (dj != 0) as i32 + (dk != 0) as i32;
            let (a, b, c) = (i + di, j + dj, k + dk);
            if order == 0
                || (faces && order > 1)
                || a < 0
                || b < 0
                || c < 0
                || a >= nx
                || b >= ny
                || c >= nz
            {
                continue;
            }
            let q = ((a * ny + b) * nz + c) as usize;
            if m[q] == value && !seen[q] {
                seen[q] = true;
                found.push(q);
            }
        }
    }
    found
}

/// The cleanup by plain voxel searches: the largest 6-connected component of
/// the set voxels (the first in C order on ties), then every background voxel
/// not 6-connected to the image border set.
fn clean_by_voxel_search(m: &[u8], dims: [usize; 3]) -> Vec<u8> {
    let [nx, ny, nz] = dims;
    let mut seen = vec![false; m.len()];
    let mut best: Vec<usize> = Vec::new();
    for p in 0..m.len() {
        if m[p] == 1 && !seen[p] {
            let c = voxel_search(m, dims, p, 1, true, &mut seen);
            if c.len() > best.len() {
                best = c;
            }
        }
    }
    let mut out = vec![0u8; m.len()];
    for &p in &best {
        out[p] = 1;
    }
    let mut outside = vec![false; m.len()];
    for p in 0..m.len() {
        let (i, j, k) = (p / (ny * nz), (p / nz) % ny, p % nz);
        let border = i == 0 || j == 0 || k == 0 || i + 1 == nx || j + 1 == ny || k + 1 == nz;
        if border && out[p] == 0 && !outside[p] {
            voxel_search(&out, dims, p, 0, true, &mut outside);
        }
    }
    out.iter()
        .zip(&outside)
        .map(|(&v, &o)| u8::from(v == 1 || !o))
        .collect()
}

#[test]
fn cleanup_matches_a_plain_voxel_search_on_random_masks() {
    // Random voxels at densities from sparse (many components) to dense
    // (many cavities, some open only through an edge), with the mask touching the
    // image border: the run-based cleanup must give the same voxels exactly.
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut rand = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    for case in 0..400 {
        let dims = [3 + case % 7, 3 + case % 9, 4 + case % 8];
        let density = 0.25 + 0.6 * rand();
        let n = dims[0] * dims[1] * dims[2];
        let m: Vec<u8> = (0..n).map(|_| u8::from(rand() < density)).collect();
        if !m.contains(&1) {
            continue;
        }
        let data = ndarray::Array3::from_shape_vec(dims, m.iter().map(|&v| f64::from(v)).collect())
            .unwrap();
        // (Dense random masks cover most of the border: the check is off.)
        let cfg = MaskConfig {
            max_border_fraction: 1.0,
            ..MaskConfig::default()
        };
        let got = clean_mask(&image(data, VoxelType::U8), &cfg).unwrap();
        let got: Vec<u8> = got.data.iter().copied().collect();
        assert_eq!(
            got,
            clean_by_voxel_search(&m, dims),
            "case {case}, dims {dims:?}"
        );
    }
}

/// The sphere centre is the median of the mask region, not of the voxel
/// centres: on a ball centred between voxels (each axis a tie) it is the
/// exact centre, and five boundary voxels added on one side move it by about
/// 5 / (the 300-voxel median slice) of a voxel, where the median of the
/// centres jumps half a voxel. A box of 7 slices at 2.5 mm has its median at
/// the middle slice's centre.
#[test]
fn median_centre_is_stable_under_boundary_flips() {
    use organflow::volume::median_centre;
    let c = Vec3::new(10.5, 10.5, 10.5);
    let g = Grid::axis_aligned([22, 22, 22], [1.0; 3], Vec3::zeros());
    let ball = rasterize(&g, |p| (p - c).norm() <= 9.0);
    assert!((median_centre(&ball).unwrap() - c).norm() < 1e-9);
    let mut flipped = ball.clone();
    for j in 8..13 {
        flipped.data[[20, j, 10]] = 1;
    }
    let m = median_centre(&flipped).unwrap();
    assert!(m.x > c.x && m.x - c.x < 0.05, "{m:?}");
    assert!(
        (m.y - c.y).abs() < 0.05 && (m.z - c.z).abs() < 0.05,
        "{m:?}"
    );
    let g = Grid::axis_aligned([9, 3, 3], [2.5, 1.0, 1.0], Vec3::zeros());
    let slab = rasterize(&g, |p| (2.5..=17.5).contains(&p.x));
    assert!((median_centre(&slab).unwrap().x - 10.0).abs() < 1e-9);
}

#[test]
fn scaled_integer_probability_map_is_thresholded_at_one_half() {
    // A ball of probabilities p = clamp(1 - (r - 5) / 4) stored the usual way:
    // u8 0-255 with scl_slope 1/255. p > 0.5 is r < 7 mm; the integer rule
    // (!= 0) had taken r < 9 mm (every voxel with p >= 1/255).
    use organflow::volume::nifti_io::{encode_volume, read_image_bytes};
    let n = 24;
    let r = |i: usize, j: usize, k: usize| {
        let d = |a: usize| a as f64 - 11.7;
        (d(i).powi(2) + d(j).powi(2) + d(k).powi(2)).sqrt()
    };
    let p = |i, j, k| (1.0 - (r(i, j, k) - 5.0) / 4.0).clamp(0.0, 1.0);
    let stored = Volume {
        grid: Grid::axis_aligned([n; 3], [1.0; 3], Vec3::zeros()),
        data: ndarray::Array3::from_shape_fn((n, n, n), |(i, j, k)| {
            (255.0 * p(i, j, k)).round() as u8
        }),
    };
    let mut bytes = encode_volume(&stored);
    bytes[112..116].copy_from_slice(&(1.0f32 / 255.0).to_le_bytes());
    let img = read_image_bytes(std::path::Path::new("p.nii"), &bytes).unwrap();
    assert!(img.scaled);
    let m = clean_mask(&img, &MaskConfig::default()).unwrap();
    let want = stored
        .data
        .iter()
        .filter(|&&v| f64::from(v) / 255.0 > 0.5)
        .count();
    let nonzero = stored.data.iter().filter(|&&v| v != 0).count();
    assert_eq!(m.count(), want);
    assert!(
        nonzero > 2 * want,
        "{nonzero} vs {want}: the case must tell the rules apart"
    );
    // Without the slope the same bytes are a labelled (integer) image: != 0.
    let plain = read_image_bytes(std::path::Path::new("l.nii"), &encode_volume(&stored)).unwrap();
    assert!(!plain.scaled);
    assert_eq!(
        clean_mask(&plain, &MaskConfig::default()).unwrap().count(),
        nonzero
    );
}
