//! Dense surface (marching cubes) and point-to-surface distance tests.

use organflow::mesh::{marching_cubes, marching_cubes_field, SurfaceDistance};
use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::volume::{Grid, Mask, Volume};
use organflow::Vec3;

fn ball(radius: f64) -> Mask {
    shape_mask(
        &Shape::Ball { radius },
        Vec3::new(0.31, -0.17, 0.23),
        [1.0; 3],
    )
}

#[test]
fn ball_is_closed_manifold_with_sphere_area_and_voxel_volume() {
    // r = 20 voxels: the voxelised ball's volume is within 0.3 % of 4/3 pi r^3
    // (centre sampling), and the 0.5 level of the lightly smoothed mask lies
    // within ~0.1 voxel of the sphere, i.e. an area error of ~1 % at most.
    // Plain midpoint marching cubes would be ~6.6 % over (terraces).
    let r = 20.0;
    let m = ball(r);
    let s = marching_cubes(&m);
    s.check_closed_manifold().expect("closed manifold");
    assert_eq!(s.euler(), 2);
    let exact_area = 4.0 * std::f64::consts::PI * r * r;
    let area = s.area();
    assert!(
        (area / exact_area - 1.0).abs() < 0.02,
        "area {area} vs {exact_area}"
    );
    let voxel_volume = m.count() as f64;
    let vol = s.signed_volume();
    assert!(
        (vol / voxel_volume - 1.0).abs() < 0.01,
        "volume {vol} vs {voxel_volume}"
    );
    // Every vertex on the sphere to within the smoothing bias plus voxelisation.
    let c = Vec3::new(0.31, -0.17, 0.23);
    let worst = s
        .positions
        .iter()
        .map(|p| ((p - c).norm() - r).abs())
        .fold(0.0, f64::max);
    assert!(worst < 0.6, "vertex off the sphere by {worst} mm");
}

#[test]
fn random_masks_give_closed_oriented_manifolds() {
    // Noise masks exercise every ambiguous face and cube configuration; the
    // surface must be closed and manifold whatever the components, and its
    // enclosed volume close to the voxel count (outward orientation).
    let mut s = 987654321u64;
    for trial in 0..6 {
        let grid = Grid::axis_aligned([14, 13, 12], [1.0; 3], Vec3::zeros());
        let mut m = Volume::filled(grid, 0u8);
        let density = 0.2 + 0.1 * trial as f64;
        for v in m.data.iter_mut() {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            if ((s >> 33) as f64 / (1u64 << 31) as f64) < density {
                *v = 1;
            }
        }
        let surf = marching_cubes(&m);
        surf.check_closed_manifold()
            .unwrap_or_else(|e| panic!("trial {trial}: {e}"));
        assert!(surf.signed_volume() > 0.0);
        // Raw (unsmoothed) binary field too: ties on every ambiguous face.
        let field = Volume {
            grid: m.grid.clone(),
            data: m.data.mapv(f64::from),
        };
        let raw = marching_cubes_field(&field, 0.5);
        raw.check_closed_manifold()
            .unwrap_or_else(|e| panic!("raw trial {trial}: {e}"));
        // Isolated voxels enclose only 1/6 voxel (an octahedron): just the sign.
        assert!(raw.signed_volume() > 0.0);
    }
}

#[test]
fn border_touching_mask_is_closed_and_negative_determinant_keeps_outward() {
    // Mask filling the whole image: padding closes it into a box.
    let mut affine = nalgebra::Matrix4::identity();
    affine[(0, 0)] = -0.8; // LPS-like flip: determinant < 0
    affine[(2, 2)] = 2.0;
    affine[(0, 3)] = 10.0;
    let grid = Grid {
        dims: [12, 10, 8],
        affine,
    };
    let m = Volume::filled(grid, 1u8);
    let s = marching_cubes(&m);
    s.check_closed_manifold().expect("closed at the border");
    assert_eq!(s.euler(), 2);
    let vol = s.signed_volume();
    let voxel_vol = m.count() as f64 * 0.8 * 2.0;
    assert!(vol > 0.0, "orientation flipped by the affine");
    // Faces sit exactly at the voxel boundary (0.75 vs 0.25 after the blur);
    // the blur rounds the 12 right-angled box edges, ~0.5 voxel^2 per voxel of
    // edge length: 120 voxels of edges -> ~60 of 960 voxels, so ~6-7 % less.
    assert!(
        vol < voxel_vol && vol > 0.9 * voxel_vol,
        "{vol} vs {voxel_vol}"
    );
}

#[test]
fn torus_surface_has_euler_zero_and_single_voxel_is_a_small_sphere() {
    let m = shape_mask(
        &Shape::Torus {
            major: 12.0,
            minor: 5.0,
        },
        Vec3::zeros(),
        [1.0; 3],
    );
    let s = marching_cubes(&m);
    s.check_closed_manifold().expect("closed");
    assert_eq!(s.euler(), 0);
    let mut one = Volume::filled(Grid::axis_aligned([3, 3, 3], [1.0; 3], Vec3::zeros()), 0u8);
    one.data[[1, 1, 1]] = 1;
    let s = marching_cubes(&one);
    s.check_closed_manifold().expect("closed");
    assert_eq!(s.euler(), 2);
    let empty = Volume::filled(Grid::axis_aligned([3, 3, 3], [1.0; 3], Vec3::zeros()), 0u8);
    assert!(marching_cubes(&empty).triangles.is_empty());
}

#[test]
fn surface_distance_of_offset_points_to_a_ball() {
    let r = 15.0;
    let c = Vec3::new(0.31, -0.17, 0.23);
    let s = marching_cubes(&ball(r));
    let sd = SurfaceDistance::new(&s);
    // Vertices are on the surface.
    for p in s.positions.iter().step_by(97) {
        assert!(sd.distance(*p) < 1e-12);
    }
    // Points 3 mm outside / inside along random directions: distance 3 mm up
    // to the surface's deviation from the sphere (< 0.6 mm, see above).
    for i in 0..50 {
        let t = i as f64 * 0.7;
        let d = Vec3::new(t.sin() * (2.0 * t).cos(), t.cos(), (3.0 * t).sin()).normalize();
        for off in [-3.0, 3.0] {
            let p = c + (r + off) * d;
            let got = sd.closest(p).expect("non-empty");
            assert!((got.distance - 3.0).abs() < 0.6, "{}", got.distance);
            assert!(((got.point - c).norm() - r).abs() < 0.6);
        }
    }
    let empty = SurfaceDistance::new(&Default::default());
    assert!(empty.closest(Vec3::zeros()).is_none());
}
