//! Pure quad remeshing of a genus-0 organ surface (METHOD.md §1, route b).
//!
//! 1. Dense surface: marching cubes of the mask; its Euler characteristic
//!    gives the genus (only genus 0 is meshed).
//! 2. Parameterisation surface: marching cubes of the mask block-averaged by
//!    an integer factor (a few thousand vertices), with the same topology.
//! 3. Bijective map to the unit sphere by conformalized mean-curvature flow
//!    (Kazhdan, Solomon & Ben-Chen 2012): (M_t + dt K_0) X_{t+1} = M_t X_t with
//!    the cotangent stiffness K_0 of the initial surface and the lumped mass
//!    M_t of the current one, re-centred and re-scaled each step, until the
//!    surface is a sphere with no flipped triangle. Unlike radial projection
//!    it does not fold on bent, non-star-shaped organs.
//! 4. An a x b x c box quad grid (2(ab + bc + ca) + 2 vertices, only the 8
//!    corners of valence 3) with proportions from the surface's principal
//!    extents is laid on the sphere (equal-angle cube map, aligned with the
//!    principal axes) and mapped back through the barycentrics of the
//!    spherical triangles.
//! 5. Tangential relaxation on the dense surface: each vertex moves in the
//!    tangent plane towards the area-weighted centroid of its quads, plus an
//!    edge-length equalising term, and is projected back onto the dense
//!    surface (exact closest point), until the edge lengths even out.
//! 6. Curvature diffusion along the normals (`diffuse_curvature`): the dense
//!    surface follows the voxel terraces (~0.1 mm rms at 1 mm voxels), which
//!    one-ring curvature estimators on the quad mesh turn into H scatter
//!    growing as 1 / edge^2 (11 % at 1,400 vertices on a 30 mm ball). The
//!    vertices move off the terraces, at most 0.3 voxel (the voxel's length
//!    along the normal: the slice thickness at the poles of a thick-slice
//!    axis) from the dense surface, which stays the tracking target.

use super::distance::SurfaceDistance;
use super::{box_lattice, marching_cubes, MeshError, QuadMesh, QuadTopology, TriMesh};
use crate::bounds::{self, BadValue};
use crate::volume::{Grid, Mask};
use crate::Vec3;
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Settings of the quad remesher.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RemeshConfig {
    /// Target vertex count N; the result is within +-10 % (a box grid count
    /// 2(ab + bc + ca) + 2 near N). Default 350 (the paper: 342 vertices).
    pub vertices: usize,
    /// Tangential relaxation iterations per level of the coarse-to-fine box
    /// grids on the dense surface (twice that on the coarsest; default 30).
    pub relax_iterations: usize,
    /// Maximum mean-curvature-flow steps for the spherical map (default 40).
    pub flow_steps: usize,
    /// Flow time step, in units where the surface has the area of the unit
    /// sphere (default 0.5: backward Euler, unconditionally stable).
    pub flow_step: f64,
    /// Approximate vertex count of the surface the spherical map is computed
    /// on (default 1,500; it only places the coarsest grid).
    pub param_vertices: usize,
    /// Final curvature-diffusion iterations along the normals, per pass
    /// (see `diffuse_curvature`; a second pass runs where the organ's own
    /// curvature varies): they take the vertices off the voxel terraces
    /// of the dense surface, which would otherwise scatter curvature from
    /// normal differences, without shrinking the organ. Default 100, and
    /// more on fine meshes until the pull to the dense surface has settled
    /// (about 1,000 at 1,400 vertices on a 30 mm ball); 0 keeps the
    /// vertices exactly on the dense surface.
    pub smooth_iterations: usize,
}

impl Default for RemeshConfig {
    fn default() -> Self {
        RemeshConfig {
            vertices: 350,
            relax_iterations: 30,
            flow_steps: 40,
            flow_step: 0.5,
            param_vertices: 1500,
            smooth_iterations: 100,
        }
    }
}

/// Largest vertex count accepted.
pub const MAX_VERTICES: usize = 200_000;

/// Smallest vertex count accepted: below, the coarsest quad layouts (a cube's
/// 8 vertices) collapse on organ shapes, and no tracking could follow them.
pub const MIN_VERTICES: usize = 24;

/// Largest `relax_iterations` (each projects every vertex onto the dense
/// surface; the edge lengths even out within the default 30).
pub const MAX_RELAX_ITERATIONS: usize = 1000;

/// Largest `flow_steps` (the flow rounds a bladder out in fewer than 40).
pub const MAX_FLOW_STEPS: usize = 1000;

/// Largest `flow_step`: the lumped mass (~1e-3 per vertex) must stay above
/// the rounding of dt x stiffness; at 1e15 it no longer did (NonPositivePivot
/// in the flow's Cholesky on the tester's bladder), at 1e12 it still solved.
pub const MAX_FLOW_STEP: f64 = 1e3;

/// Smallest `param_vertices`: the block-averaged surface is never coarser.
pub const MIN_PARAM_VERTICES: usize = 100;

impl RemeshConfig {
    /// Checks every setting (keys without the `mesh.` prefix).
    pub fn validate(&self) -> Result<(), BadValue> {
        check_vertices("vertices", self.vertices)?;
        bounds::count(
            "relax_iterations",
            self.relax_iterations,
            0..=MAX_RELAX_ITERATIONS,
            "tangential relaxation iterations per level",
        )?;
        bounds::count(
            "flow_steps",
            self.flow_steps,
            1..=MAX_FLOW_STEPS,
            "mean-curvature-flow steps of the spherical map",
        )?;
        bounds::number(
            "flow_step",
            self.flow_step,
            std::ops::Bound::Excluded(0.0),
            std::ops::Bound::Included(MAX_FLOW_STEP),
            "flow time step, unit-sphere area units",
        )?;
        bounds::count(
            "param_vertices",
            self.param_vertices,
            MIN_PARAM_VERTICES..=MAX_VERTICES,
            "vertices of the surface the spherical map is computed on",
        )?;
        bounds::count(
            "smooth_iterations",
            self.smooth_iterations,
            0..=MAX_DIFFUSION_ITERATIONS,
            "curvature-diffusion iterations at least",
        )
    }
}

/// The range of the quad mesh's vertex count, for `mesh.vertices` and the
/// `--vertices` flags.
pub fn check_vertices(key: &str, n: usize) -> Result<(), BadValue> {
    bounds::count(
        key,
        n,
        MIN_VERTICES..=MAX_VERTICES,
        "target vertex count of the quad mesh",
    )
}

/// Pure quad mesh of the organ surface of `mask` (see the module doc).
pub fn quad_remesh(mask: &Mask, cfg: &RemeshConfig) -> Result<QuadMesh, MeshError> {
    let dense = marching_cubes(mask);
    quad_remesh_surface(mask, &dense, cfg)
}

/// As [`quad_remesh`] with the dense surface `dense = marching_cubes(mask)`
/// already computed (it is also the tracking target, so callers keep it).
pub fn quad_remesh_surface(
    mask: &Mask,
    dense: &TriMesh,
    cfg: &RemeshConfig,
) -> Result<QuadMesh, MeshError> {
    let n = cfg.vertices;
    if n < MIN_VERTICES {
        return Err(MeshError::Surface(format!(
            "--vertices {n}: at least {MIN_VERTICES} vertices are needed to follow an organ's shape"
        )));
    }
    if n > MAX_VERTICES {
        return Err(MeshError::Surface(format!(
            "--vertices {n} is absurdly large (at most {MAX_VERTICES})"
        )));
    }
    // The rest of the settings (the vertex count has its own messages above).
    cfg.validate()
        .map_err(|e| MeshError::Surface(e.to_string()))?;
    if dense.triangles.is_empty() {
        return Err(MeshError::Surface(
            "the mask is empty: no surface to mesh".into(),
        ));
    }
    // The readers refuse such meshes; do not write one they would refuse.
    if let Some(p) = dense.positions.iter().find(|p| super::beyond_world(p)) {
        return Err(MeshError::Surface(format!(
            "the surface reaches a coordinate of {:.3e} mm, beyond {:.0e} mm: not an organ in \
             world millimetres (check the voxel spacing and the affine)",
            p.amax(),
            super::MAX_COORDINATE_MM
        )));
    }
    let used = dense.positions.len();
    if n > used / 2 {
        return Err(MeshError::Surface(format!(
            "--vertices {n} is more than half the {used} vertices of the dense surface \
             (mask of {} voxels): too small an organ for that many vertices",
            mask.count()
        )));
    }
    let t0 = std::time::Instant::now();
    let lap = |what: &str| tracing::debug!("{what}: {:.1} ms", t0.elapsed().as_secs_f64() * 1e3);
    let topo = surface_topology(dense)?;
    lap("topology");
    if topo.components != 1 {
        return Err(MeshError::Surface(separate_surfaces(dense)));
    }
    if topo.genus != 0 {
        return Err(MeshError::Surface(format!(
            "the surface has genus {} (Euler characteristic {}); only genus-0 organs \
             (a sphere-like surface) can be quad meshed with one fixed chart",
            topo.genus, topo.euler
        )));
    }
    let param = parameterisation_surface(mask, dense, cfg)?;
    lap("param");
    let mut sphere = spherical_map(&param, cfg)?;
    mobius_centre(
        &mut sphere,
        &vertex_areas(&param.positions, &param.triangles),
    );
    lap("sphere");
    let frame = principal_frame(dense);
    let axis_map = AxisMap::new(&param, &sphere, frame.axes.column(0).into_owned());
    // Coarse-to-fine box grids: each level halves the cell counts, down to
    // about COARSEST vertices; the sphere map places only the coarsest grid.
    // No level gets one cell across an axis that has more: a one-cell-thick
    // box folds on a thin organ (a 60 x 60 x 14 mm disc at N = 1,400: its
    // 3 x 3 x 1 grid relaxed to a point).
    let mut chain = vec![box_dims(n, frame.extents)];
    loop {
        let last = chain[chain.len() - 1];
        let next = last.map(|d| d.div_ceil(2));
        if box_count(last) <= COARSEST || (0..3).any(|a| next[a] == 1 && last[a] > 1) {
            break;
        }
        chain.push(next);
    }
    let dense_distance = SurfaceDistance::new(dense);
    let mut dims = chain[chain.len() - 1];
    let (mut lattice, mut quads) = box_lattice(dims);
    let sphere_mesh = TriMesh {
        positions: sphere.clone(),
        triangles: param.triangles.clone(),
    };
    let locate = SurfaceDistance::new(&sphere_mesh);
    let mut positions = Vec::with_capacity(lattice.len());
    for p in &lattice {
        let d = axis_map.apply(frame.axes * box_direction(*p, dims));
        let hit = locate
            .closest(d)
            .ok_or_else(|| MeshError::Surface("empty parameterisation".into()))?;
        let t = param.triangles[hit.triangle];
        let w = hit.barycentric;
        let q = w[0] * param.positions[t[0] as usize]
            + w[1] * param.positions[t[1] as usize]
            + w[2] * param.positions[t[2] as usize];
        positions.push(project(&dense_distance, q).0);
    }
    lap("locate");
    let mut topology = Arc::new(QuadTopology::new(positions.len(), quads.clone())?);
    let sweeps = relax_sweeps(cfg.relax_iterations, n);
    relax(
        &topology,
        &mut positions,
        &dense_distance,
        sweeps.max(2 * cfg.relax_iterations),
    );
    for &fine in chain.iter().rev().skip(1) {
        let (fine_lattice, fine_quads) = box_lattice(fine);
        positions = upsample(&lattice, &positions, dims, &fine_lattice, fine)
            .into_iter()
            .map(|p| project(&dense_distance, p).0)
            .collect();
        (lattice, quads, dims) = (fine_lattice, fine_quads, fine);
        topology = Arc::new(QuadTopology::new(positions.len(), quads.clone())?);
        relax(&topology, &mut positions, &dense_distance, sweeps);
    }
    lap("relax");
    if cfg.smooth_iterations > 0 {
        diffuse_curvature(
            &topology,
            &mut positions,
            cfg.smooth_iterations,
            &mask.grid.affine.fixed_view::<3, 3>(0, 0).into_owned(),
        );
        lap("curvature diffusion");
    }
    let mesh = QuadMesh::new(topology, positions)?;
    // A map that squeezed part of the organ into a few cells leaves a mesh
    // that lies on the surface but covers only part of it (a 2-voxel-thick
    // disc: 1 % of a 50 mm disc), which no distance check sees. Which counts
    // fail is not monotonic (that disc is meshed at N = 1,400), hence the
    // message's hint.
    let coverage = mesh.triangulate().area() / dense.area();
    if coverage < MIN_COVERAGE {
        // Fine in-plane voxels under thick slices (0.5 x 0.5 x 10 mm: 3 %)
        // fail the same way on an organ that 1 x 1 x 10 mm meshes well.
        let s = mask.grid.spacing();
        let (lo, hi) = s
            .iter()
            .fold((f64::MAX, 0.0f64), |(a, b), &x| (a.min(x), b.max(x)));
        let voxels = if hi > ANISOTROPY_HINT * lo {
            format!(
                "; or its voxels are too anisotropic ({:.3} x {:.3} x {:.3} mm, {:.0}:1): \
                 resampling the mask in-plane to at least {:.2} mm may help",
                s[0],
                s[1],
                s[2],
                hi / lo,
                hi / ANISOTROPY_HINT
            )
        } else {
            String::new()
        };
        return Err(MeshError::Surface(format!(
            "the quad mesh covers only {:.0} % of the surface's area: the organ is too thin, \
             elongated or bent for one box chart at N = {n} (see the mesh README); another \
             vertex count (--vertices, mesh.vertices) may cover it{voxels}",
            100.0 * coverage
        )));
    }
    // The other direction: a narrow end the chart squeezed between a few
    // vertices (a pear's tip: 8 mm off at 350 vertices) lies off the mesh.
    let voxel = mask.grid.spacing().into_iter().fold(0.0, f64::max);
    let (_, off) = super::quality::surface_to_mesh(dense, &mesh);
    if off > 3.0 * voxel {
        tracing::warn!(
            "the organ's surface reaches {off:.1} mm from the quad mesh at N = {n}: a narrow \
             part is cut off between vertices; more vertices (--vertices, mesh.vertices) follow it"
        );
    }
    if let Some(w) = edge_cv_warning(super::quality::edge_cv(&mesh), n, dims, frame.extents) {
        tracing::warn!("{w}");
    }
    Ok(mesh)
}

/// Edge-length CV above which a quad mesh gets a warning (README, Limitations).
const WARN_EDGE_CV: f64 = 0.2;

/// Cell elongation of the box grid (longest cell side / shortest, from the
/// organ's principal extents) from which a high edge CV is put down to the
/// vertex count first. Few counts 2(ab + bc + ca) + 2 lie near a small N, so
/// the closest box may not have the organ's proportions: a round ball of
/// radius 12 voxels gets 5 x 2 x 2 cells at N = 50 (edge CV 0.27), 10 x 3 x 1
/// at N = 87 (0.56), but 5 x 5 x 5 at N = 150 (0.09). On organs too elongated
/// or bent for one chart the box fits their proportions and the CV stays
/// high as N grows (a dumbbell: 0.20-0.29 at most N from 100 to 420, 0.21
/// at 1,400).
const SKEWED_CELLS: f64 = 1.5;

/// The warning for a quad mesh of edge-length CV `cv` at N = `n` on a box
/// grid of `dims` cells laid over the organ's principal `extents`, if the CV
/// is high. Both causes are named, the likelier first (the old text blamed
/// the shape alone, also for a round ball meshed at N = 50).
fn edge_cv_warning(cv: f64, n: usize, dims: [usize; 3], extents: [f64; 3]) -> Option<String> {
    if cv <= WARN_EDGE_CV {
        return None;
    }
    let cells: Vec<f64> = (0..3)
        .map(|i| extents[i].max(1e-9) / dims[i] as f64)
        .collect();
    let skew =
        cells.iter().copied().fold(0.0, f64::max) / cells.iter().copied().fold(f64::MAX, f64::min);
    let mut sides = dims;
    sides.sort_unstable();
    let [a, b, c] = dims;
    let head = format!(
        "quad mesh edge-length CV {cv:.2} at N = {n}, on a box grid of {a} x {b} x {c} cells"
    );
    let shape = "the organ is too elongated or bent for one box chart (see the mesh README)";
    Some(if skew >= SKEWED_CELLS {
        format!(
            "{head}: likely the vertex count: no box grid with about N vertices has the organ's \
             proportions, so its cells are {skew:.1} times longer one way than another (the \
             smallest box faces have {} quads); another count (--vertices, mesh.vertices: more, \
             or a nearby one) may even the edges out. Less likely, {shape}",
            sides[0] * sides[1]
        )
    } else {
        format!(
            "{head}: likely {shape}: the box's cells fit the organ's proportions. Less likely, \
             N is too low for the shape: more vertices (--vertices, mesh.vertices) may even the \
             edges out"
        )
    })
}

/// Largest distance of a smoothed vertex from the dense surface, in voxel
/// lengths along its normal (the terraces are ~0.1 voxel rms; issue #3
/// allows 0.5 mm at 1 mm voxels and a mean of 0.15 mm: 0.4 would lower the
/// curvature scatter at 1,412 vertices on the simulator's ball from 1.34 to
/// 1.12 %). Measured along the normal, not as the smallest spacing: on
/// thick slices the terraces at the poles are as tall as the slice, and a
/// 0.24 mm cap at 0.8 x 0.8 x 2.5 mm left them in (ellipsoid at 1,400
/// vertices: mean |H / H_true - 1| 37 %, 75 vertices with H < 0; now 13 %,
/// none, and 0.16 instead of 0.20 mm from the true surface).
const MAX_SMOOTH_SHIFT: f64 = 0.3;

/// Smallest quad-mesh area, as a fraction of the dense surface's, accepted
/// (inscribed quads lose ~1-2 % on the test shapes; a cigar with semi-axes
/// 40, 7, 7 mm got 63 %, a 7-voxel-thick disc 3 %).
const MIN_COVERAGE: f64 = 0.8;

/// Spacing ratio above which a failed coverage suggests resampling: an
/// outside check meshed a 4-slice ellipsoid at 0.7-2 x 10 mm and failed at
/// 0.5-0.6 x 10 mm (ratios 17-20).
const ANISOTROPY_HINT: f64 = 12.0;

/// Vertex count of the coarsest grid of the coarse-to-fine relaxation.
const COARSEST: usize = 120;

fn box_count(d: [usize; 3]) -> usize {
    2 * (d[0] * d[1] + d[1] * d[2] + d[2] * d[0]) + 2
}

/// Positions of the `fine` box lattice by bilinear interpolation of the
/// `coarse` lattice's positions over the same box faces.
fn upsample(
    coarse: &[[i64; 3]],
    positions: &[Vec3],
    coarse_dims: [usize; 3],
    fine: &[[i64; 3]],
    fine_dims: [usize; 3],
) -> Vec<Vec3> {
    let index: std::collections::HashMap<[i64; 3], usize> =
        coarse.iter().enumerate().map(|(i, &p)| (p, i)).collect();
    let dc = coarse_dims.map(|d| d as i64);
    fine.iter()
        .map(|p| {
            let q: [f64; 3] =
                [0, 1, 2].map(|a| p[a] as f64 * coarse_dims[a] as f64 / fine_dims[a] as f64);
            let axis = (0..3)
                .find(|&a| p[a] == 0 || p[a] == fine_dims[a] as i64)
                .expect("lattice points lie on the box surface");
            let fixed = if p[axis] == 0 { 0 } else { dc[axis] };
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let cell = |a: usize| (q[a].floor() as i64).clamp(0, (dc[a] - 1).max(0));
            let (iu, iv) = (cell(u), cell(v));
            let (fu, fv) = (q[u] - iu as f64, q[v] - iv as f64);
            let at = |du: i64, dv: i64| {
                let mut c = [0i64; 3];
                c[axis] = fixed;
                c[u] = (iu + du).min(dc[u]);
                c[v] = (iv + dv).min(dc[v]);
                positions[index[&c]]
            };
            (1.0 - fu) * (1.0 - fv) * at(0, 0)
                + fu * (1.0 - fv) * at(1, 0)
                + fu * fv * at(1, 1)
                + (1.0 - fu) * fv * at(0, 1)
        })
        .collect()
}

/// What to change when the dense surface has several components: inward-
/// facing ones are the walls of cavities inside the organ (mask.fill_holes
/// false), outward-facing ones separate pieces (mask.keep_largest false).
fn separate_surfaces(dense: &TriMesh) -> String {
    let volumes = super::quality::component_volumes(dense);
    let cavities = volumes.iter().filter(|&&v| v < 0.0).count();
    let pieces = volumes.len() - cavities;
    let surfaces = volumes.len();
    match (pieces, cavities) {
        (_, 0) => format!(
            "the mask has {surfaces} separate surfaces ({pieces} pieces); keep the largest \
             component first (mask.keep_largest = true, the default)"
        ),
        (1, c) => format!(
            "the mask has {surfaces} separate surfaces: the organ encloses {c} cavit{}; fill \
             enclosed holes first (mask.fill_holes = true, the default)",
            if c == 1 { "y" } else { "ies" }
        ),
        (p, c) => format!(
            "the mask has {surfaces} separate surfaces ({p} pieces, {c} enclosed cavities); \
             keep the largest component and fill enclosed holes first \
             (mask.keep_largest = true, mask.fill_holes = true, the defaults)"
        ),
    }
}

/// Euler characteristic, component count and genus of a closed surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceTopology {
    /// V - E + F.
    pub euler: i64,
    /// Connected components.
    pub components: usize,
    /// Total genus sum(2 - chi_i) / 2 = components - euler / 2.
    pub genus: i64,
}

/// Topology of a closed triangle surface such as [`marching_cubes()`] gives
/// (closed, so E = 3F / 2: no edge table needed; [`TriMesh::check_closed_manifold`]
/// verifies the precondition in full).
pub fn surface_topology(mesh: &TriMesh) -> Result<SurfaceTopology, MeshError> {
    let f = mesh.triangles.len();
    if !f.is_multiple_of(2) {
        return Err(MeshError::Topology(format!(
            "{f} triangles: an odd count cannot close a surface"
        )));
    }
    let mut used = vec![false; mesh.positions.len()];
    for t in &mesh.triangles {
        for &i in t {
            *used.get_mut(i as usize).ok_or_else(|| {
                MeshError::Topology(format!("triangle uses vertex {i} out of range"))
            })? = true;
        }
    }
    let v = used.iter().filter(|&&u| u).count() as i64;
    let euler = v - f as i64 / 2;
    let components = super::quality::components(mesh);
    Ok(SurfaceTopology {
        euler,
        components,
        genus: components as i64 - euler / 2,
    })
}

/// The surface the spherical map is computed on: marching cubes of the mask
/// block-averaged by the largest factor that keeps about `param_vertices`
/// vertices and the same topology; else `dense` itself.
fn parameterisation_surface(
    mask: &Mask,
    dense: &TriMesh,
    cfg: &RemeshConfig,
) -> Result<TriMesh, MeshError> {
    let want = cfg.param_vertices.max(MIN_PARAM_VERTICES) as f64;
    let mut factor = (dense.positions.len() as f64 / want).sqrt().floor() as usize;
    while factor >= 2 {
        let coarse = marching_cubes(&downsample(mask, factor));
        if matches!(surface_topology(&coarse), Ok(t) if t.euler == 2 && t.components == 1) {
            return Ok(coarse);
        }
        factor -= 1;
    }
    Ok(dense.clone())
}

/// Majority vote over `f^3` blocks (a block is inside when at least half its
/// voxels are); the grid keeps world geometry (block centres). The blocks are
/// laid out in world coordinates, along each index axis counted from the
/// world origin in the direction whose largest component is positive, so the
/// same voxels stored in another order (axes flipped or permuted) give the
/// same blocks: blocks counted from index 0 gave another parameterisation
/// surface, and a quad mesh 0.28 mm mean (2.2 mm max) apart.
fn downsample(mask: &Mask, f: usize) -> Mask {
    let d = mask.grid.dims;
    let sp = mask.grid.spacing();
    let ff = f as f64;
    let origin = mask.grid.to_world(Vec3::zeros());
    // Per axis: the sign s making the axis direction u canonical, the
    // origin's coordinate g along u in voxels, and each index's block.
    let axes: [(f64, f64); 3] = std::array::from_fn(|a| {
        let u = mask.grid.affine.fixed_view::<3, 1>(0, a) / sp[a];
        let big = u
            .iter()
            .copied()
            .fold(0.0f64, |m, x| if x.abs() > m.abs() { x } else { m });
        let s = if big < 0.0 { -1.0 } else { 1.0 };
        (s, origin.dot(&u) / sp[a])
    });
    // Voxel i sits at tau = s (g + i) voxels along s u; block b holds tau in
    // [b f, (b + 1) f). (EPS: a voxel on a block boundary, whose tau the two
    // storage orders round apart by ~1e-13, goes to the same block in both.)
    const EPS: f64 = 1e-9;
    let block = |a: usize, i: usize| -> i64 {
        let (s, g) = axes[a];
        ((s * (g + i as f64) + EPS) / ff).floor() as i64
    };
    let first: [i64; 3] = std::array::from_fn(|a| block(a, 0).min(block(a, d[a] - 1)));
    let dims: [usize; 3] =
        std::array::from_fn(|a| (block(a, 0).max(block(a, d[a] - 1)) - first[a] + 1) as usize);
    let index: [Vec<usize>; 3] = std::array::from_fn(|a| {
        (0..d[a])
            .map(|i| (block(a, i) - first[a]) as usize)
            .collect()
    });
    let mut count = ndarray::Array3::<u32>::zeros((dims[0], dims[1], dims[2]));
    for ((i, j, k), &v) in mask.data.indexed_iter() {
        if v != 0 {
            count[[index[0][i], index[1][j], index[2][k]]] += 1;
        }
    }
    let half = (f * f * f).div_ceil(2) as u32;
    let data = count.mapv(|c| u8::from(c >= half));
    // Coarse index c along axis a is at fine index i0 + s f c, where i0 is the
    // centre of the first block: the voxel centres in a block are at tau =
    // b f + delta + m (m = 0 .. f - 1, delta = frac(s g)).
    let mut lin = nalgebra::Matrix4::<f64>::identity();
    for a in 0..3 {
        let (s, g) = axes[a];
        let delta = (s * g + EPS).rem_euclid(1.0) - EPS;
        let centre_tau = first[a] as f64 * ff + delta + 0.5 * (ff - 1.0);
        lin[(a, a)] = s * ff;
        lin[(a, 3)] = s * centre_tau - g;
    }
    crate::volume::Volume {
        grid: Grid {
            dims,
            affine: mask.grid.affine * lin,
        },
        data,
    }
}

/// Cotangent stiffness matrix K (positive semi-definite) as (row, col, value)
/// entries, diagonal included; negative cotangents of obtuse marching-cubes
/// slivers are clamped at 0 so M + dt K stays an M-matrix (no folding).
fn cotan_stiffness(mesh: &TriMesh) -> Vec<(usize, usize, f64)> {
    let n = mesh.positions.len();
    let mut entries: Vec<(usize, usize, f64)> = Vec::with_capacity(mesh.triangles.len() * 6 + n);
    let mut diag = vec![0.0; n];
    for t in &mesh.triangles {
        for c in 0..3 {
            let (i, j, k) = (
                t[c] as usize,
                t[(c + 1) % 3] as usize,
                t[(c + 2) % 3] as usize,
            );
            let (u, v) = (
                mesh.positions[i] - mesh.positions[k],
                mesh.positions[j] - mesh.positions[k],
            );
            let cross = u.cross(&v).norm();
            let cot = if cross > 1e-12 {
                u.dot(&v) / cross
            } else {
                0.0
            };
            let w = 0.5 * cot.clamp(0.0, 50.0);
            entries.push((i, j, -w));
            entries.push((j, i, -w));
            diag[i] += w;
            diag[j] += w;
        }
    }
    entries.extend(diag.iter().enumerate().map(|(i, &d)| (i, i, d)));
    entries
}

/// Lumped (barycentric) vertex areas.
fn vertex_areas(positions: &[Vec3], triangles: &[[u32; 3]]) -> Vec<f64> {
    let mut m = vec![0.0; positions.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| positions[i as usize]);
        let area = 0.5 * (b - a).cross(&(c - a)).norm();
        for &i in t {
            m[i as usize] += area / 3.0;
        }
    }
    m
}

/// Translates to the area centroid and scales to the area of the unit sphere.
fn normalise(positions: &mut [Vec3], triangles: &[[u32; 3]]) {
    let m = vertex_areas(positions, triangles);
    let total: f64 = m.iter().sum();
    let c = positions.iter().zip(&m).map(|(p, w)| *w * p).sum::<Vec3>() / total;
    let s = (4.0 * std::f64::consts::PI / total).sqrt();
    for p in positions.iter_mut() {
        *p = s * (*p - c);
    }
}

/// Unit-sphere positions of the vertices of `mesh` (a closed genus-0 surface)
/// by conformalized mean-curvature flow; an error if no fold-free sphere is
/// reached.
fn spherical_map(mesh: &TriMesh, cfg: &RemeshConfig) -> Result<Vec<Vec3>, MeshError> {
    let mut x = mesh.positions.clone();
    normalise(&mut x, &mesh.triangles);
    let n = x.len();
    let k = cotan_stiffness(&TriMesh {
        positions: x.clone(),
        triangles: mesh.triangles.clone(),
    });
    let solver_err = |e: String| MeshError::Surface(format!("spherical flow solve: {e}"));
    // System M_t + dt K: K's entries plus the mass on the diagonal (the last n).
    let system = |m: &[f64]| {
        let dt = cfg.flow_step;
        let diag0 = k.len() - n;
        let triplets: Vec<Triplet<usize, usize, f64>> = k
            .iter()
            .enumerate()
            .map(|(e, &(r, c, v))| {
                let mass = if e >= diag0 { m[r] } else { 0.0 };
                Triplet::new(r, c, mass + dt * v)
            })
            .collect();
        SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets)
            .map_err(|e| solver_err(format!("{e:?}")))
    };
    let a0 = system(&vertex_areas(&x, &mesh.triangles))?;
    let symbolic = SymbolicLlt::try_new(a0.symbolic(), Side::Lower)
        .map_err(|e| solver_err(format!("{e:?}")))?;
    let (mut last_flips, mut last_spread) = (usize::MAX, f64::INFINITY);
    for step in 0..cfg.flow_steps.max(1) {
        let m = vertex_areas(&x, &mesh.triangles);
        let a = system(&m)?;
        let llt = Llt::try_new_with_symbolic(symbolic.clone(), a.as_ref(), Side::Lower)
            .map_err(|e| solver_err(format!("{e:?}")))?;
        let mut rhs = Mat::<f64>::from_fn(n, 3, |r, c| m[r] * x[r][c]);
        llt.solve_in_place(rhs.as_mut());
        for (r, p) in x.iter_mut().enumerate() {
            *p = Vec3::new(rhs[(r, 0)], rhs[(r, 1)], rhs[(r, 2)]);
        }
        if !x.iter().all(|p| p.iter().all(|c| c.is_finite())) {
            return Err(solver_err("non-finite positions".into()));
        }
        normalise(&mut x, &mesh.triangles);
        let s: Vec<Vec3> = x.iter().map(|p| p.normalize()).collect();
        let flips = mesh
            .triangles
            .iter()
            .filter(|t| {
                let [a, b, c] = t.map(|i| s[i as usize]);
                a.dot(&b.cross(&c)) <= 0.0
            })
            .count();
        let radii: Vec<f64> = x.iter().map(|p| p.norm()).collect();
        let spread = super::quality::cv(&radii);
        tracing::debug!(step, flips, spread, "spherical flow");
        // Fold-free radial projection of a closed genus-0 surface is a
        // bijection; keep flowing while it still rounds the surface out.
        let stalled = spread > 0.98 * last_spread;
        if flips == 0 && (spread < 0.02 || stalled || step + 1 == cfg.flow_steps) {
            return Ok(s);
        }
        last_flips = flips;
        last_spread = spread;
    }
    Err(MeshError::Surface(format!(
        "the spherical parameterisation did not converge ({last_flips} folded triangles \
         after {} flow steps)",
        cfg.flow_steps
    )))
}

/// Principal axes (columns, decreasing extent) and extents of a surface.
struct Frame {
    axes: nalgebra::Matrix3<f64>,
    extents: [f64; 3],
}

/// Area-weighted principal axes of the surface; for an ellipsoid shell the
/// standard deviations are proportional to the semi-axes.
fn principal_frame(mesh: &TriMesh) -> Frame {
    let areas = mesh.triangle_areas();
    let total: f64 = areas.iter().sum();
    let centroids: Vec<Vec3> = mesh
        .triangles
        .iter()
        .map(|t| t.iter().map(|&i| mesh.positions[i as usize]).sum::<Vec3>() / 3.0)
        .collect();
    let c = centroids
        .iter()
        .zip(&areas)
        .map(|(p, a)| *a * p)
        .sum::<Vec3>()
        / total;
    let mut cov = nalgebra::Matrix3::zeros();
    for (p, a) in centroids.iter().zip(&areas) {
        let d = p - c;
        cov += *a * d * d.transpose();
    }
    cov /= total;
    let eig = cov.symmetric_eigen();
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes = nalgebra::Matrix3::zeros();
    for (col, &i) in idx.iter().enumerate() {
        axes.set_column(col, &eig.eigenvectors.column(i));
    }
    if axes.determinant() < 0.0 {
        let c2 = -axes.column(2);
        axes.set_column(2, &c2);
    }
    let extents = idx.map(|i| eig.eigenvalues[i].max(0.0).sqrt());
    Frame { axes, extents }
}

/// Area equalisation along the organ's long (first principal) axis on the
/// sphere: a monotone remapping of the height z = d.e (azimuth kept) sends
/// the fraction G = (z + 1) / 2 of the sphere below a box direction to the
/// same fraction of *surface area*. Conformal maps squeeze the ends of
/// elongated or bent organs into small caps (a banana-shaped mask gives
/// edge_cv 0.93 without it, 0.09 with it); this undoes it and, being a
/// homeomorphism of the sphere, keeps the map a bijection.
struct AxisMap {
    axis: Vec3,
    /// Sorted heights and the surface-area fraction at or below each.
    heights: Vec<f64>,
    fractions: Vec<f64>,
}

impl AxisMap {
    fn new(mesh: &TriMesh, sphere: &[Vec3], axis: Vec3) -> AxisMap {
        let m = vertex_areas(&mesh.positions, &mesh.triangles);
        let mut order: Vec<(f64, f64)> = sphere
            .iter()
            .zip(&m)
            .map(|(s, &w)| (s.dot(&axis), w))
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        let total: f64 = m.iter().sum();
        let mut acc = 0.0;
        let mut heights = Vec::with_capacity(order.len() + 2);
        let mut fractions = Vec::with_capacity(order.len() + 2);
        heights.push(-1.0);
        fractions.push(0.0);
        for (z, w) in order {
            acc += w;
            heights.push(z);
            fractions.push(acc / total);
        }
        heights.push(1.0);
        fractions.push(1.0);
        AxisMap {
            axis,
            heights,
            fractions,
        }
    }

    /// The direction whose surface-area fraction below equals the sphere-area
    /// fraction below `d`.
    fn apply(&self, d: Vec3) -> Vec3 {
        let z = d.dot(&self.axis).clamp(-1.0, 1.0);
        let g = 0.5 * (z + 1.0);
        let i = self
            .fractions
            .partition_point(|&f| f < g)
            .clamp(1, self.fractions.len() - 1);
        let (f0, f1) = (self.fractions[i - 1], self.fractions[i]);
        let (z0, z1) = (self.heights[i - 1], self.heights[i]);
        let t = if f1 > f0 { (g - f0) / (f1 - f0) } else { 0.5 };
        let zn = (z0 + t * (z1 - z0)).clamp(-1.0, 1.0);
        let side = d - z * self.axis;
        match side.try_normalize(1e-12) {
            Some(u) => zn * self.axis + (1.0 - zn * zn).max(0.0).sqrt() * u,
            None => d,
        }
    }
}

/// Möbius centring (as in Kazhdan et al. 2012): conformal maps are defined
/// up to Möbius transformations, and the flow can leave a lobe of the organ
/// squeezed into a small cap. Ball isometries T_a(x) = ((1 - |a|^2)(x - a) -
/// |x - a|^2 a) / |x - a|^2 move the surface-area-weighted centroid of the
/// sphere points to the origin, so area is spread evenly over the sphere;
/// they are conformal and orientation-preserving, so the map stays bijective.
fn mobius_centre(sphere: &mut [Vec3], area: &[f64]) {
    let total: f64 = area.iter().sum();
    for _ in 0..50 {
        let c = sphere.iter().zip(area).map(|(s, w)| *w * s).sum::<Vec3>() / total;
        if c.norm() < 1e-4 {
            break;
        }
        // Damped step towards the centroid (|a| < 1 keeps T_a well defined).
        let a = 0.5 * c / (1.0 + c.norm());
        let a2 = a.norm_squared();
        for x in sphere.iter_mut() {
            let d = *x - a;
            let d2 = d.norm_squared();
            *x = (((1.0 - a2) * d - d2 * a) / d2).normalize();
        }
    }
}

/// Box cell counts (a, b, c) whose vertex count 2(ab + bc + ca) + 2 is
/// nearest N (within 3 % when possible) with proportions closest to the
/// extents.
fn box_dims(n: usize, extents: [f64; 3]) -> [usize; 3] {
    let e = extents.map(|x| x.max(1e-9));
    let count = |a: usize, b: usize, c: usize| 2 * (a * b + b * c + c * a) + 2;
    let mut best = ([1, 1, 1], f64::INFINITY);
    let amax = ((n as f64 / 2.0).sqrt() as usize * 3).max(2);
    for a in 1..=amax {
        for b in 1..=a {
            // c from the count equation, and its neighbours.
            let c0 = (n as f64 - 2.0 - 2.0 * (a * b) as f64) / (2.0 * (a + b) as f64);
            if c0 < 0.5 {
                break;
            }
            for c in [c0.floor() as usize, c0.ceil() as usize] {
                if c == 0 || c > b {
                    continue;
                }
                let rel = (count(a, b, c) as f64 / n as f64 - 1.0).abs();
                // Cell aspect: log-ratios of cell sizes e_i / d_i along the axes.
                let h = [e[0] / a as f64, e[1] / b as f64, e[2] / c as f64].map(f64::ln);
                let mean = (h[0] + h[1] + h[2]) / 3.0;
                let aspect = h.iter().map(|x| (x - mean).powi(2)).sum::<f64>();
                let score = aspect + if rel > 0.03 { 10.0 + rel } else { rel };
                if score < best.1 {
                    best = ([a, b, c], score);
                }
            }
        }
    }
    best.0
}

/// Direction on the unit sphere of box lattice point `p` (equal-angle cube map
/// of the box scaled to a cube, in the principal frame).
fn box_direction(p: [i64; 3], dims: [usize; 3]) -> Vec3 {
    let t = |a: usize| {
        let u = 2.0 * p[a] as f64 / dims[a] as f64 - 1.0;
        (std::f64::consts::FRAC_PI_4 * u).tan()
    };
    Vec3::new(t(0), t(1), t(2)).normalize()
}

/// Closest point of the surface and the unit normal of its triangle.
fn project(surface: &SurfaceDistance, p: Vec3) -> (Vec3, Vec3) {
    match surface.closest(p) {
        Some(c) => (c.point, surface.triangle_normal(c.triangle)),
        None => (p, Vec3::zeros()),
    }
}

/// Relaxation sweeps of every grid for a mesh of N = `vertices`: `base` up
/// to N = 350, then in proportion to N, at most 4 base (the relaxation evens
/// the spacing out by diffusion, ~L^2 ∝ N sweeps across a grid of L cells;
/// the 80 x 40 x 24 mm ellipsoid at N = 1,400 kept edge_cv 0.145 with 30 per
/// grid, 0.119 with 120). The coarsest grid gets at least 2 base. Up to
/// N = 350 the counts are those of before session 13: more sweeps there
/// doubled the curvature and distortion error ratios of a 2 mm stream.
fn relax_sweeps(base: usize, vertices: usize) -> usize {
    (base * vertices / 350).clamp(base, 4 * base)
}

/// Fraction of the way to the relaxation target a sweep moves a vertex.
const STEP: f64 = 0.5;

/// Tangential relaxation on the surface: each vertex moves towards the
/// area-weighted mean of the offsets to its quads' centroids, each offset
/// turned into the tangent plane with its length kept, then is projected
/// back onto the surface. Kept lengths, not tangential components: on a
/// curved surface the neighbours towards a more curved part are
/// foreshortened in the tangent plane, so plain tangential smoothing drifts
/// vertices off tips (an 80 x 40 x 24 mm ellipsoid at N = 1,400: tips 4 mm
/// outside the mesh, edge_cv 0.29).
fn relax(topo: &QuadTopology, pos: &mut [Vec3], surface: &SurfaceDistance, iterations: usize) {
    let n = pos.len();
    let mut hints: Vec<Option<usize>> = vec![None; n];
    let mut normals = vec![Vec3::zeros(); n];
    for v in 0..n {
        if let Some(c) = surface.closest(pos[v]) {
            hints[v] = Some(c.triangle);
            normals[v] = surface.triangle_normal(c.triangle);
        }
    }
    let mut next = pos.to_vec();
    for _ in 0..iterations {
        for v in 0..n {
            let (p, nv) = (pos[v], normals[v]);
            let mut target = Vec3::zeros();
            let mut wsum = 0.0;
            for &f in topo.faces_of(v) {
                let q = topo.quads()[f as usize].map(|i| pos[i as usize]);
                let area = 0.5 * (q[2] - q[0]).cross(&(q[3] - q[1])).norm();
                let d = (q[0] + q[1] + q[2] + q[3]) / 4.0 - p;
                let t = d - d.dot(&nv) * nv;
                target += area * t.try_normalize(1e-12).map_or(t, |u| d.norm() * u);
                wsum += area;
            }
            next[v] = if wsum > 0.0 {
                p + STEP * target / wsum
            } else {
                p
            };
        }
        for v in 0..n {
            if let Some(c) = surface.closest_with_hint(next[v], hints[v]) {
                pos[v] = c.point;
                hints[v] = Some(c.triangle);
                normals[v] = surface.triangle_normal(c.triangle);
            }
        }
    }
}

/// Curvature diffusion along the vertex normals. At each vertex the discrete
/// mean curvature H_v = 2 mean_i(n . (p - q_i)) / mean_i |q_i - p|^2 over its
/// edge neighbours q_i is exactly 1/r for any sampling of a sphere of radius
/// r (a chord's sagitta is |e|^2 / 2r), so moving p along n towards the
/// neighbours' mean H is a fourth-order smoothing that removes vertex-scale
/// bumps (the voxel terraces) but leaves constant-curvature parts in place:
/// no shrinkage, unlike Laplacian or Taubin smoothing. On its own it would
/// converge to constant H (a sphere), so a pull back to the dense surface
/// (weight `beta`, see [`CUTOFF`]) keeps the organ's shape at wavelengths
/// above the cut-off, and every vertex stays within [`MAX_SMOOTH_SHIFT`]
/// voxel lengths (along its normal; `axes` = the grid's voxel axes in world
/// mm) of its start `pos` on the dense surface.
///
/// Where the organ's own curvature varies within the cut-off (the rim of a
/// flattened organ, the tips of an elongated one) that smoothing rounds the
/// shape: it settles at an offset of about CUTOFF^4 times the surface
/// Laplacian of H. So a second pass shortens the smoothing length there (see
/// [`SHAPE_VARIATION`]), with the H of the first pass telling shape from
/// terraces: on a ball it is constant and nothing changes.
fn diffuse_curvature(
    topo: &QuadTopology,
    pos: &mut [Vec3],
    iterations: usize,
    axes: &Matrix3<f64>,
) {
    let n = pos.len();
    // The terraces are as tall as the voxel is long along the normal (the
    // slice thickness at the poles of a thick-slice axis): the cap follows.
    // `axes` (the affine's columns) gives that length on oblique grids too.
    let cap = |n: &Vec3| MAX_SMOOTH_SHIFT * (axes.transpose() * n).norm();
    let voxel = axes.determinant().abs().cbrt();
    let edges = topo.edges();
    let mean_edge = edges
        .iter()
        .map(|&[a, b]| (pos[a as usize] - pos[b as usize]).norm())
        .sum::<f64>()
        / edges.len().max(1) as f64;
    let beta = (mean_edge / (CUTOFF * voxel)).powi(4).min(1.0);
    // The pull settles as (1 - step beta)^k: on fine meshes (small beta)
    // the default count stops long before (1,412 vertices on the
    // simulator's 30 mm ball: mean |H r - 1| 1.72 % after 100 iterations,
    // 1.34 % after the 1,064 that settle it).
    let settle = (SETTLE / (DIFFUSION_STEP * beta)).ceil() as usize;
    let iterations = iterations.max(settle.min(MAX_DIFFUSION_ITERATIONS));
    let start = pos.to_vec();
    let mut betas = vec![beta; n];
    let mean_h = diffuse(topo, pos, &start, &betas, iterations, &cap);
    // Bounded: a mesh the relaxation collapsed (mean edge ~0, refused by
    // the coverage check afterwards) would ask for ~1e15 rings.
    let rings = ((CUTOFF * voxel / mean_edge).round() as usize).min(MAX_RANGE_RINGS);
    let variation = curvature_range(topo, &mean_h, rings);
    let largest_side = (0..3).map(|i| axes.column(i).norm()).fold(0.0, f64::max);
    let shortest = MIN_SMOOTHING_SIDES * largest_side;
    let mut shortened = false;
    for (b, dh) in betas.iter_mut().zip(&variation) {
        let length = (SHAPE_VARIATION / dh.max(f64::MIN_POSITIVE)).max(shortest);
        let local = (mean_edge / length).powi(4).min(1.0);
        if local > *b {
            *b = local;
            shortened = true;
        }
    }
    if shortened {
        diffuse(topo, pos, &start, &betas, iterations, &cap);
    }
}

/// `iterations` Jacobi steps of the curvature diffusion with per-vertex pull
/// weights `betas` towards `start`, each move clamped to `cap(normal)` from
/// it; returns the one-ring means of the vertex mean curvatures H_v of the
/// last step (the diffusion's targets).
fn diffuse(
    topo: &QuadTopology,
    pos: &mut [Vec3],
    start: &[Vec3],
    betas: &[f64],
    iterations: usize,
    cap: &dyn Fn(&Vec3) -> f64,
) -> Vec<f64> {
    let n = pos.len();
    let mut normals = vec![Vec3::zeros(); n];
    let mut h = vec![0.0; n];
    let mut scale = vec![0.0; n];
    let mut targets = vec![0.0; n];
    for _ in 0..iterations {
        normals.iter_mut().for_each(|x| *x = Vec3::zeros());
        for q in topo.quads() {
            let p = q.map(|i| pos[i as usize]);
            let a = (p[2] - p[0]).cross(&(p[3] - p[1]));
            for &i in q {
                normals[i as usize] += a;
            }
        }
        for v in 0..n {
            let nv = normals[v].try_normalize(1e-300).unwrap_or_else(Vec3::zeros);
            normals[v] = nv;
            let nb = topo.neighbours(v);
            let (mut sag, mut e2) = (0.0, 0.0);
            for &w in nb {
                let d = pos[v] - pos[w as usize];
                sag += nv.dot(&d);
                e2 += d.norm_squared();
            }
            scale[v] = e2 / nb.len().max(1) as f64;
            h[v] = if e2 > 0.0 { 2.0 * sag / e2 } else { 0.0 };
        }
        for v in 0..n {
            let nb = topo.neighbours(v);
            if nb.is_empty() {
                targets[v] = h[v];
                continue;
            }
            let target = nb.iter().map(|&w| h[w as usize]).sum::<f64>() / nb.len() as f64;
            targets[v] = target;
            // Pull towards and clamp around the start on the dense surface:
            // |p - start| bounds the distance to it without a query.
            let pull = betas[v] * (start[v] - pos[v]).dot(&normals[v]);
            let p =
                pos[v] + DIFFUSION_STEP * (0.5 * (target - h[v]) * scale[v] + pull) * normals[v];
            let d = p - start[v];
            let l = d.norm();
            let cap = cap(&normals[v]);
            pos[v] = if l > cap { start[v] + cap / l * d } else { p };
        }
    }
    targets
}

/// Per vertex, the range (max - min) of `values` over the vertices within
/// `rings` edges of it.
fn curvature_range(topo: &QuadTopology, values: &[f64], rings: usize) -> Vec<f64> {
    let spread = |x: &[f64], pick: fn(f64, f64) -> f64| -> Vec<f64> {
        (0..x.len())
            .map(|v| {
                topo.neighbours(v)
                    .iter()
                    .fold(x[v], |a, &w| pick(a, x[w as usize]))
            })
            .collect()
    };
    let (mut hi, mut lo) = (values.to_vec(), values.to_vec());
    for _ in 0..rings {
        hi = spread(&hi, f64::max);
        lo = spread(&lo, f64::min);
    }
    hi.iter().zip(&lo).map(|(a, b)| a - b).collect()
}

/// Where H varies by dH (1/mm) within the cut-off around a vertex, the
/// second diffusion pass smooths it over SHAPE_VARIATION / dH mm at most:
/// 2 mm on the rim of a 50 x 50 x 20 mm oblate ellipsoid (dH ~ 0.1 /mm),
/// unchanged on a ball. Tuned over balls (r = 12-45 mm), ellipsoids from
/// 34 x 24 x 17 to 30 x 30 x 7 mm, bladders and a bean at 350 and 1,400
/// vertices against the closed forms: the rounding of flat rims was
/// 0.16-0.21 mm of mean distance to the dense surface at 9 voxels, 0.05-0.10
/// with this (README, mesh figures).
const SHAPE_VARIATION: f64 = 0.2;

/// Most rings [`curvature_range`] spans (a 1 mm cut-off of 9 voxels at
/// 0.3 mm edges is 30).
const MAX_RANGE_RINGS: usize = 32;

/// Shortest smoothing length of the second pass, in largest voxel sides:
/// the terraces of a thick slice are not shape (0.8 x 0.8 x 3 mm ellipsoid
/// at 1,400 vertices: H correlation 0.90 with this floor, 0.69 without).
const MIN_SMOOTHING_SIDES: f64 = 2.5;

/// Decay (in e-folds) of the pull's slowest transient the diffusion runs
/// for at least (e^-4: 2 %).
const SETTLE: f64 = 4.0;
/// Bound on the settled count (a 200,000-vertex mesh would ask for ~10^6)
/// and on `smooth_iterations`.
pub const MAX_DIFFUSION_ITERATIONS: usize = 5000;

/// Jacobi step of the diffusion (a checkerboard bump is amplified by
/// 1 - 4 step per iteration: stable below 0.5).
const DIFFUSION_STEP: f64 = 0.4;
/// Smoothing scale of the diffusion, in voxels: the pull back to the dense
/// surface has weight (mean edge / (CUTOFF voxel))^4, so the filter's
/// cut-off wavelength is a fixed physical length whatever the mesh
/// resolution (the bi-Laplacian scales as edge^-4). 9 was tuned on the
/// 30 mm ball (H scatter) against the (34, 24, 17) ellipsoid at 350
/// vertices (closed-form H correlation, distance to the dense surface).
const CUTOFF: f64 = 9.0;

#[cfg(test)]
mod tests {
    use super::*;

    /// World centres of the set voxels, sorted (to 1e-6 mm).
    fn set_centres(m: &Mask) -> Vec<[i64; 3]> {
        let mut v: Vec<[i64; 3]> = m
            .data
            .indexed_iter()
            .filter(|(_, &x)| x != 0)
            .map(|((i, j, k), _)| {
                let p = m.grid.to_world(Vec3::new(i as f64, j as f64, k as f64));
                [0, 1, 2].map(|a| (p[a] * 1e6).round() as i64)
            })
            .collect();
        v.sort_unstable();
        v
    }

    /// The same voxels stored with i and j swapped and k flipped give the
    /// same coarse voxels in world space, for every block factor.
    #[test]
    fn downsampling_does_not_depend_on_the_storage_order() {
        let grid = Grid::axis_aligned([23, 19, 17], [1.0, 1.2, 2.0], Vec3::new(-10.3, -9.1, -15.7));
        let c = Vec3::new(1.0, 0.5, -1.0);
        let a = crate::simulate::shapes::rasterize(&grid, |p| {
            ((p - c).component_div(&Vec3::new(9.0, 8.0, 12.0))).norm() <= 1.0
        });
        let b = a.restored([1, 0, 2], [false, false, true]).unwrap();
        for f in 2..=4 {
            let (da, db) = (downsample(&a, f), downsample(&b, f));
            assert!(da.count() > 0);
            assert_eq!(set_centres(&da), set_centres(&db), "factor {f}");
        }
    }

    /// rms of |p| - r over the vertices.
    fn radial_rms(pos: &[Vec3], r: f64) -> f64 {
        (pos.iter().map(|p| (p.norm() - r).powi(2)).sum::<f64>() / pos.len() as f64).sqrt()
    }

    #[test]
    fn curvature_diffusion_of_a_collapsed_mesh_ends() {
        // All vertices at one point (a relaxation that collapsed, refused by
        // the coverage check after the diffusion): a mean edge of 0 asked
        // for ~1e15 rings of the curvature range, an endless loop.
        let sphere = super::super::cube_sphere(3, 10.0, Vec3::zeros());
        let mut pos = vec![Vec3::new(1.0, 2.0, 3.0); sphere.positions.len()];
        diffuse_curvature(sphere.topology(), &mut pos, 100, &Matrix3::identity());
        assert!(pos.iter().all(|p| *p == Vec3::new(1.0, 2.0, 3.0)));
    }

    #[test]
    fn curvature_diffusion_keeps_a_sphere_and_removes_vertex_scale_bumps() {
        let r = 30.0;
        let sphere = super::super::cube_sphere(15, r, Vec3::zeros()); // 1,352 vertices
        let topo = sphere.topology().clone();
        // An exact sphere is (nearly) a fixed point: no shrinkage.
        let mut pos = sphere.positions.clone();
        diffuse_curvature(&topo, &mut pos, 100, &Matrix3::identity());
        let mean = pos.iter().map(|p| p.norm()).sum::<f64>() / pos.len() as f64;
        assert!((mean - r).abs() < 0.01, "mean radius {mean}");
        assert!(radial_rms(&pos, r) < 0.01, "rms {}", radial_rms(&pos, r));
        // Radial bumps of +-0.1 mm (a deterministic pseudo-random pattern,
        // like terraces at vertex scale) are mostly removed, and no vertex
        // moves more than 0.3 voxel.
        let mut noisy = sphere.positions.clone();
        for (i, p) in noisy.iter_mut().enumerate() {
            let s = ((i as f64 * 12.9898).sin() * 43_758.545).fract().abs();
            *p *= 1.0 + 0.1 * (2.0 * s - 1.0) / r;
        }
        let before = radial_rms(&noisy, r);
        let mut pos = noisy.clone();
        diffuse_curvature(&topo, &mut pos, 100, &Matrix3::identity());
        let after = radial_rms(&pos, r);
        assert!(after < 0.4 * before, "rms {before} -> {after}");
        for (a, b) in pos.iter().zip(&noisy) {
            assert!((a - b).norm() <= MAX_SMOOTH_SHIFT + 1e-12);
        }
    }

    /// The edge-CV warning names both causes, the likelier first: a box
    /// grid whose cells cannot have the organ's proportions at this N (a
    /// round organ on 5 x 2 x 2 cells) blames the count, one that fits (a
    /// cigar's 15 x 5 x 5) the shape; a low CV gets no warning.
    #[test]
    fn edge_cv_warning_blames_the_likelier_cause() {
        let round = [10.0; 3];
        let low = edge_cv_warning(0.27, 50, [5, 2, 2], round).unwrap();
        assert!(
            low.starts_with(
                "quad mesh edge-length CV 0.27 at N = 50, on a box grid of 5 x 2 x 2 cells: \
                 likely the vertex count: no box grid with about N vertices has the organ's \
                 proportions, so its cells are 2.5 times longer one way than another (the \
                 smallest box faces have 4 quads); another count (--vertices, mesh.vertices"
            ) && low.ends_with("Less likely, the organ is too elongated or bent for one box chart (see the mesh README)"),
            "{low}"
        );
        let cigar = edge_cv_warning(0.30, 350, [15, 5, 5], [30.0, 10.0, 10.0]).unwrap();
        assert!(
            cigar.starts_with(
                "quad mesh edge-length CV 0.30 at N = 350, on a box grid of 15 x 5 x 5 cells: \
                 likely the organ is too elongated or bent for one box chart (see the mesh \
                 README): the box's cells fit the organ's proportions. Less likely, N is too \
                 low for the shape: more vertices"
            ),
            "{cigar}"
        );
        assert_eq!(edge_cv_warning(WARN_EDGE_CV, 50, [5, 2, 2], round), None);
    }
}
