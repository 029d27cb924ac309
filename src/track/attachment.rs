//! Data attachment between the moved quad mesh and the next frame's dense
//! surface: kernel distances between *surface measures* (every sample carries
//! its area element), so that two samplings of one surface are at distance ~0
//! (METHOD.md §2, the 1/N-weight bias to avoid).
//!
//! Source: the quad mesh's vertices (area A_v = 1/4 of its quads' areas, unit
//! normal of the summed quad area vectors). Target: the dense triangles
//! (centres, areas, unit normals).
//! All weights are divided by the target's total area (total mass 1, the scale
//! of Deformetrica's 1/N weights, so `noise_std` keeps its meaning).
//! - PointCloud: d = |S - T|^2 in the RKHS of k(x, y) = exp(-|x - y|^2 / w^2).
//! - Varifold: the same with k(x, y) (u . u')^2 on (position, unit normal).
//!   The target half <S, T> is read from a grid (see `field`), <S, S> is exact.

use super::config::{Attachment, TrackConfig};
use super::field::BlurredField;
use super::TrackError;
use crate::mesh::{QuadTopology, TriMesh};
use crate::Vec3;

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
    triangles: usize,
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
        if surface
            .positions
            .iter()
            .any(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(TrackError::BadTarget(
                "target surface has non-finite vertex positions".into(),
            ));
        }
        let mut centres = Vec::with_capacity(surface.triangles.len());
        let mut normals = Vec::with_capacity(surface.triangles.len());
        let mut area = 0.0;
        let mut centroid = Vec3::zeros();
        for t in &surface.triangles {
            let [a, b, c] = t.map(|i| surface.positions[i as usize]);
            let nv = 0.5 * (b - a).cross(&(c - a));
            let ar = nv.norm();
            if ar > 0.0 {
                centres.push((a + b + c) / 3.0);
                normals.push(nv);
                area += ar;
                centroid += ar * (a + b + c) / 3.0;
            }
        }
        if area <= 0.0 {
            return Err(TrackError::EmptyTarget);
        }
        centroid /= area;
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
        let field = BlurredField::build(&centres, &weights, ch, w, cfg.grid_spacing(), 2.0 * w);
        let mut lo = Vec3::repeat(f64::INFINITY);
        let mut hi = Vec3::repeat(f64::NEG_INFINITY);
        for p in &surface.positions {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let mut target = Target {
            kind: cfg.attachment,
            inv_w2: 1.0 / (w * w),
            area,
            field,
            tt: 0.0,
            centroid,
            lo,
            hi,
            triangles: surface.triangles.len(),
        };
        // <T, T> through the same grid field (a constant of the frame).
        let mut val = [0.0; 6];
        let mut grad = [Vec3::zeros(); 6];
        let mut tt = 0.0;
        for (c, nv) in centres.iter().zip(&normals) {
            let a = nv.norm();
            let (v, ..) =
                target.cross_term(*c, &(nv / a), a / area, &mut val[..ch], &mut grad[..ch]);
            tt += v;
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

    /// Triangles of the dense surface.
    pub fn triangles(&self) -> usize {
        self.triangles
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
        match self.kind {
            Attachment::PointCloud => (a * val[0], a * grad[0], Vec3::zeros(), val[0]),
            Attachment::Varifold => {
                // a u^T M u with M stored as (xx, yy, zz, xy, xz, yz).
                let mm = nalgebra::Matrix3::new(
                    val[0], val[3], val[4], val[3], val[1], val[5], val[4], val[5], val[2],
                );
                let mu = mm * u;
                let q = u.dot(&mu);
                let gp = Vec3::new(
                    sym6_quad(grad, 0, u),
                    sym6_quad(grad, 1, u),
                    sym6_quad(grad, 2, u),
                );
                (a * q, a * gp, 2.0 * a * mu, q)
            }
        }
    }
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

/// Per-vertex samples of the moved quad mesh and their cotangents.
#[derive(Debug, Default)]
pub(crate) struct SourceBuffers {
    face_n: Vec<Vec3>,
    face_a: Vec<f64>,
    m: Vec<Vec3>,
    u: Vec<Vec3>,
    area: Vec<f64>,
    gp: Vec<Vec3>,
    gu: Vec<Vec3>,
    ga: Vec<f64>,
    gface_n: Vec<Vec3>,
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

/// d(S(x), T) and, when `grad` is given, its gradient with respect to the
/// vertex positions `x`, times `scale`, added to `grad`.
///
/// The source measure sits on the vertices (which lie on the organ surface;
/// face centres lie inside it by the quads' sagitta, ~0.2 mm at 350
/// vertices): vertex v carries its area A_v = 1/4 sum of its quads' areas and
/// the unit normal of m_v = sum of its quads' area vectors.
pub(crate) fn attachment(
    target: &Target,
    topo: &QuadTopology,
    x: &[Vec3],
    buf: &mut SourceBuffers,
    grad: Option<(&mut [Vec3], f64)>,
) -> DataTerms {
    let quads = topo.quads();
    let nv = x.len();
    let inv_area = 1.0 / target.area;
    buf.face_n.clear();
    buf.face_a.clear();
    for q in quads {
        let [p0, p1, p2, p3] = q.map(|i| x[i as usize]);
        let n = (0.5 * inv_area) * (p2 - p0).cross(&(p3 - p1));
        buf.face_n.push(n);
        buf.face_a.push(n.norm());
    }
    buf.m.clear();
    buf.m.resize(nv, Vec3::zeros());
    buf.area.clear();
    buf.area.resize(nv, 0.0);
    for (q, (n, a)) in quads.iter().zip(buf.face_n.iter().zip(&buf.face_a)) {
        for &v in q {
            buf.m[v as usize] += n;
            buf.area[v as usize] += 0.25 * a;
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
    for g in [&mut buf.gp, &mut buf.gu] {
        g.clear();
        g.resize(nv, Vec3::zeros());
    }
    buf.ga.clear();
    buf.ga.resize(nv, 0.0);
    let a2 = 2.0 * target.inv_w2;
    let varifold = target.kind == Attachment::Varifold;
    // <S, S>, exact over vertex pairs.
    let mut ss = 0.0;
    for i in 0..nv {
        let (pi, ui, ai) = (x[i], buf.u[i], buf.area[i]);
        ss += ai * ai;
        let (mut gpi, mut gui, mut gai) = (Vec3::zeros(), Vec3::zeros(), 2.0 * ai);
        for j in i + 1..nv {
            let d = pi - x[j];
            let k = (-d.norm_squared() * target.inv_w2).exp();
            let aj = buf.area[j];
            // Pair term 2 k a_i a_j c with c = 1 or (u_i . u_j)^2.
            let (c, dc) = if varifold {
                let dot = ui.dot(&buf.u[j]);
                (dot * dot, 2.0 * dot)
            } else {
                (1.0, 0.0)
            };
            let kc = 2.0 * k * c;
            ss += kc * ai * aj;
            let gpair = (-a2 * kc * ai * aj) * d;
            gpi += gpair;
            buf.gp[j] -= gpair;
            gai += kc * aj;
            buf.ga[j] += kc * ai;
            if varifold {
                let kd = 2.0 * k * ai * aj * dc;
                gui += kd * buf.u[j];
                buf.gu[j] += kd * ui;
            }
        }
        buf.gp[i] += gpi;
        buf.gu[i] += gui;
        buf.ga[i] += gai;
    }
    // <S, T> from the target grid.
    let ch = target.field.channels();
    let mut val = [0.0; 6];
    let mut gv = [Vec3::zeros(); 6];
    let mut st = 0.0;
    for i in 0..nv {
        let (v, gp, gu, ga) =
            target.cross_term(x[i], &buf.u[i], buf.area[i], &mut val[..ch], &mut gv[..ch]);
        st += v;
        buf.gp[i] -= 2.0 * gp;
        buf.gu[i] -= 2.0 * gu;
        buf.ga[i] -= 2.0 * ga;
    }
    let terms = DataTerms {
        ss,
        st,
        tt: target.tt,
    };
    if let Some((g, scale)) = grad {
        // Back through u_v = m_v / |m_v|, A_v, then the quads' area vectors.
        buf.gface_n.clear();
        buf.gface_n.resize(quads.len(), Vec3::zeros());
        for (f, q) in quads.iter().enumerate() {
            let (n, a) = (buf.face_n[f], buf.face_a[f]);
            let mut gn = Vec3::zeros();
            for &v in q {
                let v = v as usize;
                let l = buf.m[v].norm();
                if varifold && l > 0.0 {
                    let (u, gu) = (buf.u[v], buf.gu[v]);
                    gn += (gu - gu.dot(&u) * u) / l;
                }
                if a > 0.0 {
                    gn += (0.25 * buf.ga[v] / a) * n;
                }
            }
            buf.gface_n[f] = gn;
        }
        for (gi, gpi) in g.iter_mut().zip(&buf.gp) {
            *gi += scale * gpi;
        }
        for (f, q) in quads.iter().enumerate() {
            let [i0, i1, i2, i3] = q.map(|i| i as usize);
            let gn = (0.5 * inv_area * scale) * buf.gface_n[f];
            let (e02, e13) = (x[i2] - x[i0], x[i3] - x[i1]);
            // n = 1/2 e02 x e13: dL/de02 = e13 x gn, dL/de13 = gn x e02.
            let ga = e13.cross(&gn);
            let gb = gn.cross(&e02);
            g[i0] -= ga;
            g[i1] -= gb;
            g[i2] += ga;
            g[i3] += gb;
        }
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
}
