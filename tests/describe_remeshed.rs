//! Mean curvature on quad meshes remeshed from a voxelised ball (the kind of
//! mesh the pipeline describes), against 1/r. Unlike the analytic cube
//! sphere (tests/describe_geometry.rs), these vertices come from the
//! marching-cubes surface of a 1 mm mask, which follows the voxel terraces
//! (about 0.1 mm rms radially); a one-ring estimator turns that into
//! per-vertex scatter that grows as the edges shrink (3.1 % at 354 vertices,
//! 11.5 % at 1,412 with the vertices on the dense surface). The remesher's
//! final curvature diffusion takes them off the terraces (measured: 1.3 % at
//! 354 and 1.08 % at 1,412 vertices).

use organflow::describe::{DescribeConfig, DescriptorSolver};
use organflow::mesh::{quad_remesh, RemeshConfig};
use organflow::simulate::shapes::{shape_mask, Shape};
use organflow::simulate::{SimConfig, Simulator};
use organflow::volume::{clean_binary_mask, Mask, MaskConfig};
use organflow::Vec3;

const R: f64 = 30.0;

/// (vertex count, mean |H r - 1|, mean of H r) on the remeshed ball.
fn remeshed_ball(vertices: usize, spacing: f64) -> (usize, f64, f64) {
    let centre = Vec3::new(0.3, -0.2, 0.1);
    let mask = shape_mask(&Shape::Ball { radius: R }, centre, [spacing; 3]);
    remeshed_ball_of(&mask, vertices)
}

/// The simulator's rest ball (r = 30 mm, 1 mm): its grid puts the centre
/// between voxels along x and on voxel centres along y and z, so the mask
/// has wide flat facets at four of its six axis poles.
fn simulator_ball() -> Mask {
    let sim = Simulator::new(SimConfig {
        shape: "ball".into(),
        frames: Some(1),
        ..SimConfig::default()
    })
    .unwrap();
    clean_binary_mask(sim.frame(0).unwrap(), &MaskConfig::default()).unwrap()
}

fn remeshed_ball_of(mask: &Mask, vertices: usize) -> (usize, f64, f64) {
    let cfg = RemeshConfig {
        vertices,
        ..RemeshConfig::default()
    };
    let mesh = quad_remesh(mask, &cfg).unwrap();
    let h = DescriptorSolver::new(DescribeConfig::default())
        .compute(&mesh, None, None)
        .unwrap()
        .mean_curvature
        .values;
    let n = h.len() as f64;
    let err = h.iter().map(|h| (h * R - 1.0).abs()).sum::<f64>() / n;
    let mean = h.iter().sum::<f64>() / n * R;
    println!(
        "{} vertices, {:?} mm voxels: mean |H r - 1| {err:.4}, mean H r {mean:.4}",
        h.len(),
        mask.grid.spacing()
    );
    (h.len(), err, mean)
}

#[test]
fn remeshed_ball_curvature_is_unbiased() {
    // The mean of H is 1/r within 1 % (measured 0.25 % and 0.17 %) at both
    // resolutions: the remesher's smoothing does not shrink the ball. (The
    // looser 3.5 % per-vertex bound predates it; the issue's bounds are
    // asserted below.)
    let (n, err, mean) = remeshed_ball(350, 1.0);
    assert!((n as f64 / 350.0 - 1.0).abs() <= 0.1, "{n} vertices");
    assert!((mean - 1.0).abs() <= 0.01, "mean H r {mean}");
    assert!(err <= 0.035, "mean |H r - 1| {err}");
    let (_, _, mean) = remeshed_ball(1400, 1.0);
    assert!((mean - 1.0).abs() <= 0.01, "mean H r {mean}");
}

#[test]
fn remeshed_ball_curvature_meets_issue_targets() {
    // Issue #5: <= 3 % at 350 and <= 1.5 % at 1,400 vertices (measured
    // 1.30 % and 1.08 %; the simulator's ball 1.17 % and 1.34 %, which was
    // 1.72 % before the diffusion ran until settled on fine meshes).
    let (_, err, _) = remeshed_ball(350, 1.0);
    assert!(err <= 0.03, "350: mean |H r - 1| {err}");
    let (_, err, _) = remeshed_ball(1400, 1.0);
    assert!(err <= 0.015, "1400: mean |H r - 1| {err}");
    let sim = simulator_ball();
    let (_, err, _) = remeshed_ball_of(&sim, 350);
    assert!(err <= 0.03, "simulator ball, 350: mean |H r - 1| {err}");
    let (_, err, _) = remeshed_ball_of(&sim, 1400);
    assert!(err <= 0.015, "simulator ball, 1400: mean |H r - 1| {err}");
}

/// Closed-form mean curvature of the ellipsoid with semi-axes `ax` at the
/// point where the ray from the centre through `p` meets it (the remeshed
/// vertices lie within a voxel of the surface). Formula checked in
/// tests/describe_geometry.rs.
fn ellipsoid_h(ax: [f64; 3], p: &Vec3) -> f64 {
    let s = ((p.x / ax[0]).powi(2) + (p.y / ax[1]).powi(2) + (p.z / ax[2]).powi(2)).sqrt();
    let q = p / s;
    let [a, b, c] = ax;
    let w = q.x.powi(2) / a.powi(4) + q.y.powi(2) / b.powi(4) + q.z.powi(2) / c.powi(4);
    (q.norm_squared() - a * a - b * b - c * c).abs() / (2.0 * (a * b * c).powi(2) * w.powf(1.5))
}

/// (Pearson of H with the closed form, vertices with H < 0) on the
/// (34, 24, 17) mm ellipsoid's mask at `spacing`, remeshed at `vertices`.
fn remeshed_ellipsoid(spacing: [f64; 3], vertices: usize) -> (f64, usize) {
    remeshed_ellipsoid_of([34.0, 24.0, 17.0], spacing, vertices)
}

/// As [`remeshed_ellipsoid`] for the semi-axes `ax` (mm).
fn remeshed_ellipsoid_of(ax: [f64; 3], spacing: [f64; 3], vertices: usize) -> (f64, usize) {
    let mask = shape_mask(&Shape::Ellipsoid { semi_axes: ax }, Vec3::zeros(), spacing);
    let cfg = RemeshConfig {
        vertices,
        ..RemeshConfig::default()
    };
    let mesh = quad_remesh(&mask, &cfg).unwrap();
    let h = DescriptorSolver::new(DescribeConfig::default())
        .compute(&mesh, None, None)
        .unwrap()
        .mean_curvature
        .values;
    let truth: Vec<f64> = mesh.positions.iter().map(|p| ellipsoid_h(ax, p)).collect();
    let n = h.len() as f64;
    let (mh, mt) = (h.iter().sum::<f64>() / n, truth.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in h.iter().zip(&truth) {
        sxy += (x - mh) * (y - mt);
        sxx += (x - mh).powi(2);
        syy += (y - mt).powi(2);
    }
    let r = sxy / (sxx * syy).sqrt();
    let negative = h.iter().filter(|&&x| x < 0.0).count();
    println!(
        "remeshed ellipsoid {ax:?}, {spacing:?} mm, {} vertices: Pearson {r:.4}, {negative} with H < 0",
        h.len()
    );
    (r, negative)
}

#[test]
fn remeshed_ellipsoid_curvature_correlates_with_closed_form() {
    // Issue: Pearson >= 0.97 on the (34, 24, 17) mm ellipsoid, met on the
    // analytic mesh (0.998, describe_geometry). From its 1 mm mask remeshed
    // at the default 350 vertices we measure 0.977 (0.993 at 1,388
    // vertices; 0.970 / 0.895 with the vertices on the terraced dense
    // surface).
    let (r, _) = remeshed_ellipsoid([1.0; 3], 350);
    assert!(r >= 0.97, "Pearson {r}");
    let (r, _) = remeshed_ellipsoid([1.0; 3], 1400);
    assert!(r >= 0.97, "1,400 vertices: Pearson {r}");
}

#[test]
fn a_flattened_organ_keeps_the_curvature_of_its_rim() {
    // A 50 x 50 x 20 mm oblate ellipsoid (rim radius of curvature 4 mm): the
    // curvature diffusion's 9-voxel smoothing rounded its rim, Pearson 0.958
    // at 1,408 vertices; shortened where H varies, 0.982 (obliquely rotated
    // 0.964 -> 0.980; at 350 vertices 0.939 -> 0.959, where 4.5 mm edges
    // span the rim). The issue's 0.97, at 1,400 vertices.
    let (r, negative) = remeshed_ellipsoid_of([25.0, 25.0, 10.0], [1.0; 3], 1400);
    assert!(
        r >= 0.97 && negative == 0,
        "Pearson {r}, {negative} with H < 0"
    );
}

#[test]
fn thick_slices_keep_the_curvature_of_a_convex_organ_positive() {
    // 2.5 mm slices (dynamic MRI is often thicker across than in plane):
    // the terraces at the poles are 2.5 mm tall. With the smoothing capped
    // at 0.3 of the smallest spacing they stayed in: Pearson 0.62 and 75
    // vertices with H < 0 at 1,400 vertices (0.93 at 350). Capped along the
    // normal, measured 0.919 / 0 and 0.965 at 350 (0.973 / 0.970 after
    // session 13's relaxation fix, 0.977 / 0.971 with the diffusion's second
    // pass); the bound leaves ~0.05 for other centre placements.
    let (r, negative) = remeshed_ellipsoid([0.8, 0.8, 2.5], 1400);
    assert!(
        r >= 0.87 && negative == 0,
        "Pearson {r}, {negative} with H < 0"
    );
    let (r, negative) = remeshed_ellipsoid([0.8, 0.8, 2.5], 350);
    assert!(
        r >= 0.93 && negative == 0,
        "Pearson {r}, {negative} with H < 0"
    );
}
