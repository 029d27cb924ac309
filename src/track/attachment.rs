//! Data attachment between the moved quad mesh and the next frame's dense
//! surface: kernel distances between *surface measures* (every sample carries
//! its area element), so that two samplings of one surface are at distance ~0
//! (METHOD.md §2, the 1/N-weight bias to avoid).
//!
//! Source: the quad mesh as a continuous surface, 4 Gauss samples per quad on
//! Phong-tessellated bilinear patches (see [`attachment`]). Target: the dense
//! triangles (centres, areas, unit normals). Both measures are normalised to
//! total mass 1 (the scale of Deformetrica's 1/N weights, so `noise_std`
//! keeps its meaning).
//! - PointCloud: d = |S - T|^2 in the RKHS of k(x, y) = exp(-|x - y|^2 / w^2).
//! - Varifold: the same with k(x, y) (u . u')^2 on (position, unit normal).
//!   The target half <S, T> is read from a grid (see `field`), <S, S> is exact.

use super::config::{Attachment, TrackConfig};
use super::field::BlurredField;
use super::kernel::{dot3s, kernel_block, tri, Lanes, L};
use super::TrackError;
use crate::mesh::{QuadTopology, TriMesh};
use crate::Vec3;

/// Largest target grid (nodes); 742k at 1 mm for a 110 mL bladder.
const MAX_NODES: f64 = 4.0e6;

/// One frame's tracking target: the dense surface's measure, pre-blurred.
#[derive(Debug, Clone)]
pub struct Target {
    kind: Attachment,
    inv_w2: f64,
    area: f64,
    field: BlurredField,
    tt: f64,
    centroid: Vec3,
    lo: Vec3,
    hi: Vec3,
    samples: usize,
}

impl Target {
    /// Precomputes the target of one frame from its dense (marching-cubes)
    /// surface, triangles counter-clockwise seen from outside.
    pub fn from_surface(surface: &TriMesh, cfg: &TrackConfig) -> Result<Target, TrackError> {
        cfg.validate()?;
        if surface.triangles.is_empty() {
            return Err(TrackError::EmptyTarget);
        }
        let n = surface.positions.len();
        if let Some(t) = surface
            .triangles
            .iter()
            .position(|t| t.iter().any(|&i| i as usize >= n))
        {
            return Err(TrackError::BadTarget(format!(
                "triangle {t} refers to a vertex beyond the {n} positions"
            )));
        }
        check_finite(&surface.positions)?;
        let mut centres = Vec::with_capacity(surface.triangles.len());
        let mut normals = Vec::with_capacity(surface.triangles.len());
        for t in &surface.triangles {
            let [a, b, c] = t.map(|i| surface.positions[i as usize]);
            let nv = 0.5 * (b - a).cross(&(c - a));
            if nv.norm() > 0.0 {
                centres.push((a + b + c) / 3.0);
                normals.push(nv);
            }
        }
        Target::build(centres, normals, cfg)
    }

    /// A point-cloud target from sample points with the surface area each
    /// represents (mm^2). `None` estimates the areas from the local point
    /// density ([`point_areas`]): equal 1/N weights are the sampling bias
    /// METHOD.md §2 warns about (marching-cubes vertices, whose density
    /// varies 1.7x with the surface's orientation, made a self-registration
    /// move the vertices 4.8 mm). Not available for the varifold (no normals).
    pub fn from_points(
        points: &[Vec3],
        areas: Option<&[f64]>,
        cfg: &TrackConfig,
    ) -> Result<Target, TrackError> {
        cfg.validate()?;
        if cfg.attachment == Attachment::Varifold {
            return Err(TrackError::Config(
                "the varifold attachment needs a target surface (normals), not points".into(),
            ));
        }
        if points.is_empty() {
            return Err(TrackError::BadTarget("no target points".into()));
        }
        check_finite(points)?;
        let weights: Vec<f64> = match areas {
            Some(a) if a.len() != points.len() => {
                return Err(TrackError::BadTarget(format!(
                    "{} points but {} areas",
                    points.len(),
                    a.len()
                )))
            }
            Some(a)
                if a.iter().any(|w| !(w.is_finite() && *w >= 0.0))
                    || a.iter().all(|&w| w == 0.0) =>
            {
                return Err(TrackError::BadTarget(
                    "point areas must be finite and >= 0, not all zero".into(),
                ))
            }
            Some(a) => a.to_vec(),
            None => {
                // Refuse what is no organ before indexing it.
                grid_bounds(points, cfg)?;
                point_areas(points)?
            }
        };
        // A point-cloud target only uses |n| as the weight.
        let normals = weights.iter().map(|&w| Vec3::new(0.0, 0.0, w)).collect();
        Target::build(points.to_vec(), normals, cfg)
    }

    fn build(
        centres: Vec<Vec3>,
        normals: Vec<Vec3>,
        cfg: &TrackConfig,
    ) -> Result<Target, TrackError> {
        let area: f64 = normals.iter().map(|n| n.norm()).sum();
        if area <= 0.0 {
            return Err(TrackError::EmptyTarget);
        }
        let centroid = centres
            .iter()
            .zip(&normals)
            .map(|(c, n)| n.norm() * c)
            .sum::<Vec3>()
            / area;
        let (ch, weights): (usize, Vec<f64>) = match cfg.attachment {
            Attachment::PointCloud => (1, normals.iter().map(|nv| nv.norm() / area).collect()),
            Attachment::Varifold => (
                6,
                normals
                    .iter()
                    .flat_map(|nv| {
                        let s = 1.0 / (nv.norm() * area);
                        sym6(nv, nv).map(|v| v * s)
                    })
                    .collect(),
            ),
        };
        let w = cfg.attachment_width;
        let (lo, hi, h) = grid_bounds(&centres, cfg)?;
        let field = BlurredField::build(&centres, &weights, ch, w, h, 2.0 * w);
        let mut target = Target {
            kind: cfg.attachment,
            inv_w2: 1.0 / (w * w),
            area,
            field,
            tt: 0.0,
            centroid,
            lo,
            hi,
            samples: centres.len(),
        };
        // <T, T> through the same grid field (a constant of the frame).
        let mut val = [0.0; 6];
        let mut tt = 0.0;
        for (c, nv) in centres.iter().zip(&normals) {
            let a = nv.norm();
            if a <= 0.0 {
                continue;
            }
            target.field.value(*c, &mut val[..ch]);
            tt += a / area * target.density(&val[..ch], &(nv / a)).1;
        }
        target.tt = tt;
        Ok(target)
    }

    /// Total area of the target surface, mm^2.
    pub fn area_mm2(&self) -> f64 {
        self.area
    }

    /// Area-weighted centroid of the target surface.
    pub fn centroid(&self) -> Vec3 {
        self.centroid
    }

    /// Bounding box (min, max) of the target surface.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        (self.lo, self.hi)
    }

    /// Target samples (non-degenerate triangles, or points).
    pub fn samples(&self) -> usize {
        self.samples
    }

    /// Nodes of the blurred target grid.
    pub fn grid_nodes(&self) -> usize {
        self.field.nodes()
    }

    /// Attachment kind this target was built for.
    pub fn attachment(&self) -> Attachment {
        self.kind
    }

    /// The self-inner product <T, T> (normalised measure).
    pub fn self_term(&self) -> f64 {
        self.tt
    }

    /// Contribution of one normalised source sample (position p, unit
    /// normal u, area a) to <S, T>, with its gradients (p, u, a).
    fn cross_term(
        &self,
        p: Vec3,
        u: &Vec3,
        a: f64,
        val: &mut [f64],
        grad: &mut [Vec3],
    ) -> (f64, Vec3, Vec3, f64) {
        self.field.sample(p, val, grad);
        let (mu, q) = self.density(val, u);
        match self.kind {
            Attachment::PointCloud => (a * q, a * grad[0], Vec3::zeros(), q),
            Attachment::Varifold => {
                let gp = Vec3::new(
                    sym6_quad(grad, 0, u),
                    sym6_quad(grad, 1, u),
                    sym6_quad(grad, 2, u),
                );
                (a * q, a * gp, 2.0 * a * mu, q)
            }
        }
    }

    /// The target's field value `val` seen by a sample of unit normal u:
    /// the scalar itself (point cloud), or u^T M u with M stored as (xx,
    /// yy, zz, xy, xz, yz) (varifold), with M u (zero for the point cloud).
    fn density(&self, val: &[f64], u: &Vec3) -> (Vec3, f64) {
        match self.kind {
            Attachment::PointCloud => (Vec3::zeros(), val[0]),
            Attachment::Varifold => {
                let mm = nalgebra::Matrix3::new(
                    val[0], val[3], val[4], val[3], val[1], val[5], val[4], val[5], val[2],
                );
                let mu = mm * u;
                (mu, u.dot(&mu))
            }
        }
    }
}

/// Neighbour whose distance sets each point's density kernel width.
const DENSITY_K: usize = 8;

/// Density kernel width in [`DENSITY_K`]-th neighbour distances (about 2.4
/// point spacings).
const DENSITY_WIDTH: f64 = 1.5;

/// The surface area each of `points` (samples of one surface) represents,
/// mm^2: the inverse of a Gaussian kernel estimate of the local density,
/// area_i = pi h_i^2 / sum_j exp(-|x_i - x_j|^2 / h_i^2) (x_i included),
/// with h_i = 1.5 x the distance to the 8th nearest neighbour (cut at 3 h_i).
/// A Gaussian because on a regular lattice of spacing a its sum equals
/// rho pi h^2 to within exp(-(pi h / a)^2), so grid-like samplings (voxel
/// marching cubes) are measured without the ±25 % lattice ripple of a
/// k-th-neighbour count; the areas then total the sampled surface's area
/// (to within h^2 / 6 R^2 on a curvature radius R), not the source's: the
/// measures are normalised anyway, and the 3x size check stays meaningful.
pub fn point_areas(points: &[Vec3]) -> Result<Vec<f64>, TrackError> {
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    if points.len() <= DENSITY_K {
        return Err(TrackError::BadTarget(format!(
            "{} points without areas: too few to estimate the area each represents (at least \
             {}; give an area column)",
            points.len(),
            DENSITY_K + 1
        )));
    }
    let xyz: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
    let tree = ImmutableKdTree::new_from_slice(&xyz)
        .map_err(|e| TrackError::BadTarget(format!("indexing the target points: {e:?}")))?;
    let k = std::num::NonZero::<usize>::MIN.saturating_add(DENSITY_K);
    xyz.iter()
        .map(|q| {
            // The query point itself is its own nearest neighbour.
            let near = tree
                .query(q)
                .nearest_n::<SquaredEuclidean<f64>>(k)
                .execute();
            let r2 = near.last().map_or(0.0, |n| n.distance);
            let h2 = DENSITY_WIDTH * DENSITY_WIDTH * r2;
            if !(h2 > 0.0) {
                return Err(TrackError::BadTarget(format!(
                    "more than {DENSITY_K} target points coincide at ({:.3}, {:.3}, {:.3}): \
                     cannot estimate their areas (give an area column)",
                    q[0], q[1], q[2]
                )));
            }
            let sum: f64 = tree
                .query(q)
                .within::<SquaredEuclidean<f64>>(9.0 * h2)
                .unsorted()
                .execute()
                .iter()
                .map(|n| (-n.distance / h2).exp())
                .sum();
            Ok(std::f64::consts::PI * h2 / sum)
        })
        .collect()
}

/// Bounds (min, max) of the target samples and the spacing of their
/// blurred grid, refusing what is not an organ in world millimetres.
fn grid_bounds(centres: &[Vec3], cfg: &TrackConfig) -> Result<(Vec3, Vec3, f64), TrackError> {
    let w = cfg.attachment_width;
    if let Some(p) = centres.iter().find(|p| crate::mesh::beyond_world(p)) {
        return Err(TrackError::BadTarget(format!(
            "a surface point lies {:.3e} mm from the origin, beyond {:.0e} mm: \
             not world millimetres (check the image position)",
            p.norm(),
            crate::mesh::MAX_COORDINATE_MM
        )));
    }
    // Bound the grid (an organ 10x too large, or cm read as mm, would
    // otherwise ask for gigabytes): coarsen it to at most MAX_NODES.
    let mut lo_c = Vec3::repeat(f64::INFINITY);
    let mut hi_c = Vec3::repeat(f64::NEG_INFINITY);
    for c in centres {
        lo_c = lo_c.inf(c);
        hi_c = hi_c.sup(c);
    }
    // The grid's box at width w (samples plus 2 w on every side), mm^3.
    let box_at = |w: f64| {
        (hi_c - lo_c + Vec3::repeat(4.0 * w))
            .iter()
            .product::<f64>()
    };
    let box_mm3 = box_at(w);
    let h = cfg
        .grid_spacing()
        .max((box_mm3 / MAX_NODES).cbrt())
        .min(0.5 * w);
    // Coarser than w / 2 the field would be wrong: past that, refuse (an
    // extent of metres is a spacing or unit error, not an organ). The test
    // at h is this one: h is w / 2 unless a finer grid already fits.
    let fits = |w: f64| box_at(w) / (0.5 * w).powi(3) <= 1.01 * MAX_NODES;
    if !fits(w) {
        let e = hi_c - lo_c;
        // The smallest width whose grid fits, to 5 % (an organ's extent over
        // ~150 nodes of w / 2: 0.9 mm for a 70 mm bladder).
        let mut least = w;
        while !fits(least) && least < 1e9 {
            least *= 1.05;
        }
        return Err(TrackError::BadTarget(format!(
            "the surface spans {:.0} x {:.0} x {:.0} mm, more than the attachment grid \
             holds at width {} mm ({MAX_NODES:.0} nodes of {} mm): not an organ in world \
             millimetres (check the voxel spacing), or a width too small for it: at least \
             {:.1} mm fits (--attachment-width, track.attachment_width)",
            e.x,
            e.y,
            e.z,
            crate::bounds::show(w),
            crate::bounds::show(h),
            (least * 10.0).ceil() / 10.0
        )));
    }
    Ok((lo_c, hi_c, h))
}

fn check_finite(p: &[Vec3]) -> Result<(), TrackError> {
    if p.iter().any(|p| !p.iter().all(|c| c.is_finite())) {
        return Err(TrackError::BadTarget(
            "target surface has non-finite vertex positions".into(),
        ));
    }
    Ok(())
}

/// Upper-triangle products (xx, yy, zz, xy, xz, yz) of a b^T.
fn sym6(a: &Vec3, b: &Vec3) -> [f64; 6] {
    [
        a.x * b.x,
        a.y * b.y,
        a.z * b.z,
        a.x * b.y,
        a.x * b.z,
        a.y * b.z,
    ]
}

/// n^T (dM/dx_axis) n from the channel gradients of the 6 tensor components.
fn sym6_quad(grad: &[Vec3], axis: usize, n: &Vec3) -> f64 {
    let g = |c: usize| grad[c][axis];
    g(0) * n.x * n.x
        + g(1) * n.y * n.y
        + g(2) * n.z * n.z
        + 2.0 * (g(3) * n.x * n.y + g(4) * n.x * n.z + g(5) * n.y * n.z)
}

/// Phong shape factor: 1/2 puts a bilinear point back on a sphere through
/// the vertices to second order (alpha = 1 overshoots by the sag).
const PHONG: f64 = 0.5;

/// Gauss-Legendre 2-point abscissae on [0, 1].
const GAUSS: [f64; 2] = [0.211_324_865_405_187_1, 0.788_675_134_594_812_9];

/// Source samples of the moved quad mesh and their cotangents (SoA, padded).
#[derive(Debug, Clone, Default)]
pub(crate) struct SourceBuffers {
    m: Vec<Vec3>,
    u: Vec<Vec3>,
    gu: Vec<Vec3>,
    /// Per sample: Phong position, patch normal (unit), raw area, |a|.
    p: [Vec<f64>; 3],
    nu: [Vec<f64>; 3],
    area: Vec<f64>,
    gp: [Vec<f64>; 3],
    gnu: [Vec<f64>; 3],
    ga: Vec<f64>,
}

/// The terms of the attachment at one evaluation.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct DataTerms {
    /// <S, S>
    pub ss: f64,
    /// <S, T>
    pub st: f64,
    /// <T, T>
    pub tt: f64,
}

impl DataTerms {
    /// d = |S - T|^2.
    pub fn distance(&self) -> f64 {
        self.ss - 2.0 * self.st + self.tt
    }

    /// Normalised overlap <S, T> / sqrt(<S, S> <T, T>) (1 = identical measures).
    pub fn overlap(&self) -> f64 {
        self.st / (self.ss * self.tt).sqrt().max(f64::MIN_POSITIVE)
    }
}

/// Bilinear weights of corners (0,0), (1,0), (1,1), (0,1) at (s, t).
#[inline]
fn bilinear(s: f64, t: f64) -> [f64; 4] {
    [(1.0 - s) * (1.0 - t), s * (1.0 - t), s * t, (1.0 - s) * t]
}

/// <S, S> over sample pairs with its gradients (positions, unit normals, masses).
/// `VARIFOLD` is a constant so that the point-cloud loop has no branch.
/// Blocks of L partners are lane values ([`V`]) and their updates written
/// back last, so that the stores alias none of the loads and the loop
/// vectorises (written as one scalar-indexed loop it stayed scalar).
#[inline(always)]
fn self_term_body<V: Lanes, const VARIFOLD: bool>(buf: &mut SourceBuffers, inv: f64) -> f64 {
    let n = buf.area.len();
    let a2 = 2.0 * inv;
    let SourceBuffers {
        p,
        nu,
        area,
        gp,
        gnu,
        ga,
        ..
    } = buf;
    let pp = [&p[0][..], &p[1][..], &p[2][..]];
    let mut ss = 0.0;
    for i in 0..n {
        let pi = [p[0][i], p[1][i], p[2][i]];
        let ui = [nu[0][i], nu[1][i], nu[2][i]];
        let ai = area[i];
        ss += ai * ai;
        let (mut se, mut sa) = (V::zero(), V::zero());
        let (mut sp, mut sn) = ([V::zero(); 3], [V::zero(); 3]);
        for b in ((i + 1) / L * L..n).step_by(L) {
            let (d, k) = kernel_block::<V>(pi, pp, b, inv);
            // Each pair once, counted twice.
            let k = k.after(b, i) * 2.0;
            let aj = V::load(area, b);
            let nj = tri(|c| V::load(&nu[c], b));
            let dot = dot3s(&nj, ui);
            let kc: V = if VARIFOLD { k * dot * dot } else { k };
            let e: V = kc * aj * ai;
            se += e;
            let g: V = e * -a2;
            for c in 0..3 {
                let gd: V = g * d[c];
                sp[c] += gd;
                (-gd).add_to(&mut gp[c], b);
            }
            sa = kc.mul_add(aj, sa);
            (kc * ai).add_to(ga, b);
            if VARIFOLD {
                let kd: V = k * aj * dot * (2.0 * ai);
                for c in 0..3 {
                    sn[c] = kd.mul_add(nj[c], sn[c]);
                    (kd * ui[c]).add_to(&mut gnu[c], b);
                }
            }
        }
        ss += se.sum();
        for c in 0..3 {
            gp[c][i] += sp[c].sum();
            gnu[c][i] += sn[c].sum();
        }
        ga[i] += sa.sum() + 2.0 * ai;
    }
    ss
}

#[inline(always)]
fn self_term_pointcloud<V: Lanes>(buf: &mut SourceBuffers, inv: f64) -> f64 {
    self_term_body::<V, false>(buf, inv)
}

#[inline(always)]
fn self_term_varifold<V: Lanes>(buf: &mut SourceBuffers, inv: f64) -> f64 {
    self_term_body::<V, true>(buf, inv)
}

/// Runs [`self_term_body`] with the best instruction set.
fn self_term(buf: &mut SourceBuffers, inv: f64, varifold: bool) -> f64 {
    dispatch_lanes!(run_pc, self_term_pointcloud, (buf: &mut SourceBuffers, inv: f64) -> f64);
    dispatch_lanes!(run_vf, self_term_varifold, (buf: &mut SourceBuffers, inv: f64) -> f64);
    if varifold {
        run_vf(buf, inv)
    } else {
        run_pc(buf, inv)
    }
}

/// d(S(x), T) and, when `grad` is given, its gradient with respect to the
/// vertex positions `x`, times `scale`, added to `grad`.
///
/// The source measure is the quad mesh as a continuous surface: each quad is
/// a Phong-tessellated bilinear patch (vertex tangent planes blended
/// bilinearly, shape factor 1/2, which restores the surface's bulge between the vertices to
/// second order — flat quads sit ~0.1 mm inside a curved organ), integrated
/// with 2 x 2 Gauss points; each sample carries its patch area and unit
/// normal. Masses are normalised to 1 like the target's. Vertex-only samples
/// (one per vertex, quarter-quad areas) are too coarse for an 8 mm kernel at
/// 350 vertices: their quadrature error made self-registration slide
/// vertices by 0.7 mm.
pub(crate) fn attachment(
    target: &Target,
    topo: &QuadTopology,
    x: &[Vec3],
    buf: &mut SourceBuffers,
    grad: Option<(&mut [Vec3], f64)>,
) -> DataTerms {
    let quads = topo.quads();
    let nv = x.len();
    let varifold = target.kind == Attachment::Varifold;
    // Vertex normals (unit sum of the adjacent quads' area vectors).
    buf.m.clear();
    buf.m.resize(nv, Vec3::zeros());
    for q in quads {
        let [p0, p1, p2, p3] = q.map(|i| x[i as usize]);
        let n = (p2 - p0).cross(&(p3 - p1));
        for &v in q {
            buf.m[v as usize] += n;
        }
    }
    buf.u.clear();
    buf.u.extend(buf.m.iter().map(|m| {
        let l = m.norm();
        if l > 0.0 {
            m / l
        } else {
            Vec3::zeros()
        }
    }));
    // Samples.
    let ns = (4 * quads.len()).div_ceil(L) * L;
    for c in 0..3 {
        buf.p[c].clear();
        buf.nu[c].clear();
    }
    buf.area.clear();
    for q in quads {
        let xs = q.map(|i| x[i as usize]);
        let us = q.map(|i| buf.u[i as usize]);
        for &t in &GAUSS {
            for &s in &GAUSS {
                let w = bilinear(s, t);
                let p: Vec3 = (0..4).map(|v| w[v] * xs[v]).sum();
                let ps = p - PHONG
                    * (0..4)
                        .map(|v| w[v] * (p - xs[v]).dot(&us[v]) * us[v])
                        .sum::<Vec3>();
                let ds = (1.0 - t) * (xs[1] - xs[0]) + t * (xs[2] - xs[3]);
                let dt = (1.0 - s) * (xs[3] - xs[0]) + s * (xs[2] - xs[1]);
                let a = ds.cross(&dt);
                let an = a.norm();
                let nu = if an > 0.0 { a / an } else { Vec3::zeros() };
                for c in 0..3 {
                    buf.p[c].push(ps[c]);
                    buf.nu[c].push(nu[c]);
                }
                buf.area.push(0.25 * an);
            }
        }
    }
    let total: f64 = buf.area.iter().sum();
    let norm = if total > 0.0 { 1.0 / total } else { 0.0 };
    buf.area.iter_mut().for_each(|a| *a *= norm);
    for c in 0..3 {
        buf.p[c].resize(ns, 1e6);
        buf.nu[c].resize(ns, 0.0);
        for g in [&mut buf.gp[c], &mut buf.gnu[c]] {
            g.clear();
            g.resize(ns, 0.0);
        }
    }
    buf.area.resize(ns, 0.0);
    buf.ga.clear();
    buf.ga.resize(ns, 0.0);
    let ss = self_term(buf, target.inv_w2, varifold);
    // <S, T> from the target grid.
    let ch = target.field.channels();
    let mut val = [0.0; 6];
    let mut gv = [Vec3::zeros(); 6];
    let mut st = 0.0;
    for i in 0..4 * quads.len() {
        let p = Vec3::new(buf.p[0][i], buf.p[1][i], buf.p[2][i]);
        let u = Vec3::new(buf.nu[0][i], buf.nu[1][i], buf.nu[2][i]);
        let (v, gp, gu, ga) = target.cross_term(p, &u, buf.area[i], &mut val[..ch], &mut gv[..ch]);
        st += v;
        for c in 0..3 {
            buf.gp[c][i] -= 2.0 * gp[c];
            buf.gnu[c][i] -= 2.0 * gu[c];
        }
        buf.ga[i] -= 2.0 * ga;
    }
    let terms = DataTerms {
        ss,
        st,
        tt: target.tt,
    };
    let Some((g, scale)) = grad else {
        return terms;
    };
    // Back through the normalisation A = A_raw / sum A_raw.
    let n_s = 4 * quads.len();
    let mean_ga: f64 = (0..n_s).map(|i| buf.area[i] * buf.ga[i]).sum();
    buf.gu.clear();
    buf.gu.resize(nv, Vec3::zeros());
    let mut i = 0;
    for q in quads {
        let idx = q.map(|v| v as usize);
        let xs = idx.map(|v| x[v]);
        for &t in &GAUSS {
            for &s in &GAUSS {
                let w = bilinear(s, t);
                let ga_raw = scale * norm * (buf.ga[i] - mean_ga);
                let gps = scale * Vec3::new(buf.gp[0][i], buf.gp[1][i], buf.gp[2][i]);
                let gnu = scale * Vec3::new(buf.gnu[0][i], buf.gnu[1][i], buf.gnu[2][i]);
                // Area vector a = ds x dt: mass 1/4 |a|, normal a / |a|.
                let ds = (1.0 - t) * (xs[1] - xs[0]) + t * (xs[2] - xs[3]);
                let dt = (1.0 - s) * (xs[3] - xs[0]) + s * (xs[2] - xs[1]);
                let a = ds.cross(&dt);
                let an = a.norm();
                if an > 0.0 {
                    let nu = a / an;
                    let g_a = (0.25 * ga_raw) * nu + (gnu - gnu.dot(&nu) * nu) / an;
                    let (g_ds, g_dt) = (dt.cross(&g_a), g_a.cross(&ds));
                    g[idx[1]] += (1.0 - t) * g_ds - s * g_dt;
                    g[idx[0]] -= (1.0 - t) * g_ds + (1.0 - s) * g_dt;
                    g[idx[2]] += t * g_ds + s * g_dt;
                    g[idx[3]] += (1.0 - s) * g_dt - t * g_ds;
                }
                // Phong: p* = p - alpha sum_v w_v ((p - x_v) . u_v) u_v, p = sum_v w_v x_v.
                let p: Vec3 = (0..4).map(|v| w[v] * xs[v]).sum();
                let mut gp_lin = gps;
                for v in 0..4 {
                    let u = buf.u[idx[v]];
                    let r = p - xs[v];
                    let (delta, gu_dot) = (r.dot(&u), gps.dot(&u));
                    let wv = PHONG * w[v];
                    gp_lin -= (wv * gu_dot) * u;
                    g[idx[v]] += (wv * gu_dot) * u;
                    buf.gu[idx[v]] -= wv * (delta * gps + gu_dot * r);
                }
                for v in 0..4 {
                    g[idx[v]] += w[v] * gp_lin;
                }
                i += 1;
            }
        }
    }
    // Back through u_v = m_v / |m_v| and m_v = sum of the quads' e02 x e13.
    for q in quads {
        let idx = q.map(|v| v as usize);
        let mut gn = Vec3::zeros();
        for &v in &idx {
            let l = buf.m[v].norm();
            if l > 0.0 {
                let (u, gu) = (buf.u[v], buf.gu[v]);
                gn += (gu - gu.dot(&u) * u) / l;
            }
        }
        let (e02, e13) = (x[idx[2]] - x[idx[0]], x[idx[3]] - x[idx[1]]);
        let (ga, gb) = (e13.cross(&gn), gn.cross(&e02));
        g[idx[0]] -= ga;
        g[idx[1]] -= gb;
        g[idx[2]] += ga;
        g[idx[3]] += gb;
    }
    terms
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::mesh::{cube_sphere, QuadMesh};

    /// A dense triangle sphere (cube-sphere n x n per face, triangulated), mapped by `f`.
    pub(crate) fn dense_surface(n: usize, r: f64, f: impl Fn(Vec3) -> Vec3) -> TriMesh {
        let mut t = cube_sphere(n, r, Vec3::zeros()).triangulate();
        t.positions.iter_mut().for_each(|p| *p = f(*p));
        t
    }

    fn check_gradient(kind: Attachment) {
        let cfg = TrackConfig {
            attachment: kind,
            ..Default::default()
        };
        let target = Target::from_surface(&dense_surface(24, 20.0, |p| p), &cfg).unwrap();
        let src: QuadMesh = cube_sphere(4, 19.0, Vec3::new(0.5, -0.3, 0.2));
        let x: Vec<Vec3> = src
            .positions
            .iter()
            .map(|p| p + 0.3 * Vec3::new((p.y * 0.3).sin(), 0.0, (p.x * 0.2).cos()))
            .collect();
        let topo = src.topology().clone();
        let mut buf = SourceBuffers::default();
        let mut g = vec![Vec3::zeros(); x.len()];
        attachment(&target, &topo, &x, &mut buf, Some((&mut g, 1.0)));
        let mut worst = 0.0f64;
        for dir in 0..3 {
            let d: Vec<Vec3> = (0..x.len())
                .map(|i| {
                    let t = (i * 5 + dir * 11) as f64;
                    Vec3::new(t.sin(), (1.3 * t).cos(), (0.7 * t).sin())
                })
                .collect();
            let eps = 1e-5;
            let mut eval = |s: f64| {
                let y: Vec<Vec3> = x.iter().zip(&d).map(|(a, b)| a + s * b).collect();
                attachment(&target, &topo, &y, &mut buf, None).distance()
            };
            let fd = (eval(eps) - eval(-eps)) / (2.0 * eps);
            let an: f64 = g.iter().zip(&d).map(|(a, b)| a.dot(b)).sum();
            worst = worst.max((fd - an).abs() / an.abs());
        }
        assert!(worst < 1e-6, "{kind:?}: relative gradient error {worst}");
    }

    /// The attachment's vertex gradient (through areas and normals) against
    /// central finite differences; exact up to FD error (~1e-9), bar 1e-6.
    #[test]
    fn pointcloud_gradient_matches_finite_differences() {
        check_gradient(Attachment::PointCloud);
    }

    /// Same for the varifold (normal tensor field, vertex normals).
    #[test]
    fn varifold_gradient_matches_finite_differences() {
        check_gradient(Attachment::Varifold);
    }

    /// Two samplings of one sphere (386-vertex quad mesh vs 55,296 triangles):
    /// the radius minimising the area-weighted distance is the true one
    /// within 0.05 mm (the flat quads' ~1 % area deficit shifts it by about
    /// deficit * w^2 / 2r = 0.01 mm); equal 1/N weights would not matter here
    /// (uniform sphere) but area weights are what makes it hold on any shape.
    #[test]
    fn two_samplings_of_one_surface_agree_on_position() {
        for kind in [Attachment::PointCloud, Attachment::Varifold] {
            let cfg = TrackConfig {
                attachment: kind,
                ..Default::default()
            };
            let target = Target::from_surface(&dense_surface(48, 30.0, |p| p), &cfg).unwrap();
            let mut buf = SourceBuffers::default();
            let (mut best, mut r_best) = (f64::INFINITY, 0.0);
            for i in -20..=20 {
                let r = 30.0 + 0.01 * i as f64;
                let m = cube_sphere(8, r, Vec3::zeros());
                let d = attachment(&target, m.topology(), &m.positions, &mut buf, None).distance();
                if d < best {
                    (best, r_best) = (d, r);
                }
            }
            assert!(
                (r_best - 30.0).abs() < 0.05,
                "{kind:?}: best radius {r_best}"
            );
        }
    }

    /// Areas estimated from the density of a cube-sphere's vertices (whose
    /// cell areas vary 1.7x between the cube's corners and face centres),
    /// against each vertex's quarter share of its quads' areas: the total is
    /// the sphere's area 4 pi r^2 within 0.5 % (measured 0.08 %), each point
    /// within 5 % of its share (measured 3.1 %), but for the 8 cube corners,
    /// whose 3 quads make the share no local density (they are 35 % off).
    #[test]
    fn point_areas_follow_the_sampling_density() {
        let r = 20.0;
        let m = cube_sphere(24, r, Vec3::zeros());
        let mut share = vec![0.0; m.positions.len()];
        let mut valence = vec![0; m.positions.len()];
        for q in m.topology().quads() {
            let [a, b, c, d] = q.map(|i| m.positions[i as usize]);
            let area = 0.5 * (c - a).cross(&(d - b)).norm();
            for &i in q {
                share[i as usize] += area / 4.0;
                valence[i as usize] += 1;
            }
        }
        let est = point_areas(&m.positions).unwrap();
        let total: f64 = est.iter().sum();
        let sphere = 4.0 * std::f64::consts::PI * r * r;
        assert!(
            (total / sphere - 1.0).abs() < 0.005,
            "total {total} vs {sphere}"
        );
        let worst = (0..est.len())
            .filter(|&i| valence[i] == 4)
            .map(|i| (est[i] / share[i] - 1.0).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.05, "worst relative error {worst}");
        let spread = share.iter().cloned().fold(0.0, f64::max)
            / share.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(spread > 1.5, "vertex areas vary only {spread}x");
    }

    /// Too few points, or more than 8 at one place: an error, no NaN areas.
    #[test]
    fn point_areas_refuse_degenerate_clouds() {
        let few = vec![Vec3::zeros(); 5];
        assert!(point_areas(&few)
            .unwrap_err()
            .to_string()
            .contains("too few"));
        let mut stacked = vec![Vec3::new(1.0, 2.0, 3.0); 12];
        stacked.push(Vec3::zeros());
        assert!(point_areas(&stacked)
            .unwrap_err()
            .to_string()
            .contains("coincide"));
    }

    /// <S, S> and its gradients agree between the explicit AVX-512 and AVX2
    /// lanes and the portable lane arrays: 1e-12 relative (each runs only if
    /// this CPU has its instructions).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn self_term_lane_implementations_agree() {
        use super::super::kernel::{Avx2, Avx512, Portable};
        let cfg = TrackConfig::default();
        let target = Target::from_surface(&dense_surface(12, 20.0, |p| p), &cfg).unwrap();
        let m = cube_sphere(4, 19.0, Vec3::zeros());
        let mut buf = SourceBuffers::default();
        attachment(&target, m.topology(), &m.positions, &mut buf, None);
        let run = |f: fn(&mut SourceBuffers, f64) -> f64| {
            let mut b = buf.clone();
            for g in b.gp.iter_mut().chain(b.gnu.iter_mut()) {
                g.iter_mut().for_each(|v| *v = 0.0);
            }
            b.ga.iter_mut().for_each(|v| *v = 0.0);
            let ss = f(&mut b, 1.0 / 64.0);
            let mut all = vec![ss];
            for g in b.gp.iter().chain(b.gnu.iter()).chain([&b.ga]) {
                all.extend_from_slice(g);
            }
            all
        };
        let has512 = std::arch::is_x86_feature_detected!("avx512f");
        let has2 = std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma");
        let variants: [[fn(&mut SourceBuffers, f64) -> f64; 3]; 2] = [
            [
                self_term_body::<Portable, false>,
                self_term_body::<Avx512, false>,
                self_term_body::<Avx2, false>,
            ],
            [
                self_term_body::<Portable, true>,
                self_term_body::<Avx512, true>,
                self_term_body::<Avx2, true>,
            ],
        ];
        for [portable, avx512, avx2] in variants {
            let a = run(portable);
            let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (ok, f) in [(has512, avx512), (has2, avx2)] {
                if !ok {
                    continue;
                }
                let b = run(f);
                let err = a
                    .iter()
                    .zip(&b)
                    .fold(0.0f64, |m, (u, v)| m.max((u - v).abs()));
                assert!(err <= 1e-12 * scale, "max difference {err} (scale {scale})");
            }
        }
    }
}
