//! Exact point-to-surface distances: a bounding-volume hierarchy over the
//! triangles of a [`TriMesh`] and the closest point on a triangle (Ericson,
//! Real-Time Collision Detection, 5.1.5).

use super::TriMesh;
use crate::Vec3;

/// The closest surface point to a query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Closest {
    /// Closest point on the surface (world mm).
    pub point: Vec3,
    /// Euclidean distance from the query to `point` (mm).
    pub distance: f64,
    /// Index of the triangle holding `point`.
    pub triangle: usize,
    /// Barycentric coordinates of `point` in that triangle.
    pub barycentric: [f64; 3],
}

#[derive(Debug, Clone)]
struct Node {
    lo: Vec3,
    hi: Vec3,
    /// Leaf: triangles `start..start + count` of `order`; inner: children
    /// `start` and `start + 1` (count = 0).
    start: u32,
    count: u32,
}

/// Exact point-to-triangle-surface distance queries over a fixed triangle mesh.
#[derive(Debug, Clone)]
pub struct SurfaceDistance {
    corners: Vec<[Vec3; 3]>,
    order: Vec<u32>,
    nodes: Vec<Node>,
}

const LEAF: usize = 4;

impl SurfaceDistance {
    /// Builds the hierarchy (median split on the longest axis of the centroid box).
    pub fn new(mesh: &TriMesh) -> Self {
        let corners: Vec<[Vec3; 3]> = mesh
            .triangles
            .iter()
            .map(|t| t.map(|i| mesh.positions[i as usize]))
            .collect();
        let centroids: Vec<Vec3> = corners.iter().map(|c| (c[0] + c[1] + c[2]) / 3.0).collect();
        let mut order: Vec<u32> = (0..corners.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * corners.len() / LEAF + 1);
        if !corners.is_empty() {
            nodes.push(Node {
                lo: Vec3::zeros(),
                hi: Vec3::zeros(),
                start: 0,
                count: 0,
            });
            let mut stack = vec![(0usize, 0usize, corners.len())];
            while let Some((node, begin, end)) = stack.pop() {
                let (mut lo, mut hi) =
                    (Vec3::repeat(f64::INFINITY), Vec3::repeat(f64::NEG_INFINITY));
                let (mut clo, mut chi) = (lo, hi);
                for &t in &order[begin..end] {
                    for p in &corners[t as usize] {
                        lo = lo.inf(p);
                        hi = hi.sup(p);
                    }
                    clo = clo.inf(&centroids[t as usize]);
                    chi = chi.sup(&centroids[t as usize]);
                }
                nodes[node].lo = lo;
                nodes[node].hi = hi;
                if end - begin <= LEAF {
                    nodes[node].start = begin as u32;
                    nodes[node].count = (end - begin) as u32;
                    continue;
                }
                let axis = (chi - clo).imax();
                let mid = (begin + end) / 2;
                order[begin..end].select_nth_unstable_by(mid - begin, |&a, &b| {
                    centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis])
                });
                let child = nodes.len();
                for _ in 0..2 {
                    nodes.push(Node {
                        lo: Vec3::zeros(),
                        hi: Vec3::zeros(),
                        start: 0,
                        count: 0,
                    });
                }
                nodes[node].start = child as u32;
                stack.push((child, begin, mid));
                stack.push((child + 1, mid, end));
            }
        }
        SurfaceDistance {
            corners,
            order,
            nodes,
        }
    }

    /// Number of triangles.
    pub fn n_triangles(&self) -> usize {
        self.corners.len()
    }

    /// The closest surface point to `p`; `None` for an empty surface.
    pub fn closest(&self, p: Vec3) -> Option<Closest> {
        self.closest_with_hint(p, None)
    }

    /// As [`closest`](Self::closest), starting from triangle `hint` (e.g. the
    /// previous answer for a point that moved a little): same exact result,
    /// far fewer nodes visited.
    pub fn closest_with_hint(&self, p: Vec3, hint: Option<usize>) -> Option<Closest> {
        if self.nodes.is_empty() {
            return None;
        }
        let mut best = Closest {
            point: p,
            distance: f64::INFINITY,
            triangle: 0,
            barycentric: [1.0, 0.0, 0.0],
        };
        let mut best_d2 = f64::INFINITY;
        if let Some(t) = hint.filter(|&t| t < self.corners.len()) {
            let [a, b, c] = self.corners[t];
            let (q, bary) = closest_on_triangle(p, a, b, c);
            best_d2 = (q - p).norm_squared();
            best.point = q;
            best.triangle = t;
            best.barycentric = bary;
        }
        let mut stack: Vec<(usize, f64)> = vec![(0, box_distance2(&self.nodes[0], p))];
        while let Some((n, d2)) = stack.pop() {
            if d2 >= best_d2 {
                continue;
            }
            let node = &self.nodes[n];
            if node.count > 0 {
                let s = node.start as usize;
                for &t in &self.order[s..s + node.count as usize] {
                    let [a, b, c] = self.corners[t as usize];
                    let (q, bary) = closest_on_triangle(p, a, b, c);
                    let e2 = (q - p).norm_squared();
                    if e2 < best_d2 {
                        best_d2 = e2;
                        best.point = q;
                        best.triangle = t as usize;
                        best.barycentric = bary;
                    }
                }
            } else {
                let (l, r) = (node.start as usize, node.start as usize + 1);
                let (dl, dr) = (
                    box_distance2(&self.nodes[l], p),
                    box_distance2(&self.nodes[r], p),
                );
                // Push the farther child first so the nearer is explored first.
                if dl < dr {
                    stack.push((r, dr));
                    stack.push((l, dl));
                } else {
                    stack.push((l, dl));
                    stack.push((r, dr));
                }
            }
        }
        best.distance = best_d2.sqrt();
        Some(best)
    }

    /// Unit normal of triangle `t` (zero for a degenerate triangle).
    pub fn triangle_normal(&self, t: usize) -> Vec3 {
        let [a, b, c] = self.corners[t];
        (b - a)
            .cross(&(c - a))
            .try_normalize(0.0)
            .unwrap_or_else(Vec3::zeros)
    }

    /// Distance from `p` to the surface (infinite for an empty surface).
    pub fn distance(&self, p: Vec3) -> f64 {
        self.closest(p).map_or(f64::INFINITY, |c| c.distance)
    }
}

fn box_distance2(n: &Node, p: Vec3) -> f64 {
    let mut d2 = 0.0;
    for a in 0..3 {
        let d = (n.lo[a] - p[a]).max(p[a] - n.hi[a]).max(0.0);
        d2 += d * d;
    }
    d2
}

/// Closest point to `p` on triangle (a, b, c) and its barycentric coordinates
/// (Ericson's Voronoi-region walk; exact, handles degenerate triangles).
pub fn closest_on_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> (Vec3, [f64; 3]) {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, [1.0, 0.0, 0.0]);
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return (b, [0.0, 1.0, 0.0]);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (a + v * ab, [1.0 - v, v, 0.0]);
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return (c, [0.0, 0.0, 1.0]);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (a + w * ac, [1.0 - w, 0.0, w]);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (b + w * (c - b), [0.0, 1.0 - w, w]);
    }
    let denom = va + vb + vc;
    if denom <= 0.0 || !denom.is_finite() {
        // Degenerate (zero-area) triangle reaching here: nearest of its edges.
        let cands = [
            closest_on_segment(p, a, b),
            closest_on_segment(p, b, c),
            closest_on_segment(p, a, c),
        ];
        let (i, t) = cands
            .iter()
            .enumerate()
            .map(|(i, &t)| (i, t))
            .min_by(|x, y| {
                let px = seg_point(x.0, x.1, a, b, c);
                let py = seg_point(y.0, y.1, a, b, c);
                (px - p).norm_squared().total_cmp(&(py - p).norm_squared())
            })
            .expect("three candidates");
        let bary = match i {
            0 => [1.0 - t, t, 0.0],
            1 => [0.0, 1.0 - t, t],
            _ => [1.0 - t, 0.0, t],
        };
        return (seg_point(i, t, a, b, c), bary);
    }
    let v = vb / denom;
    let w = vc / denom;
    (a + v * ab + w * ac, [1.0 - v - w, v, w])
}

fn closest_on_segment(p: Vec3, a: Vec3, b: Vec3) -> f64 {
    let d = b - a;
    let l2 = d.norm_squared();
    if l2 == 0.0 {
        0.0
    } else {
        ((p - a).dot(&d) / l2).clamp(0.0, 1.0)
    }
}

fn seg_point(i: usize, t: f64, a: Vec3, b: Vec3, c: Vec3) -> Vec3 {
    let (s, e) = match i {
        0 => (a, b),
        1 => (b, c),
        _ => (a, c),
    };
    s + t * (e - s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_point_matches_brute_force_on_random_queries() {
        // A small irregular surface; brute force over every triangle is the truth.
        let m = crate::mesh::cube_sphere(5, 10.0, Vec3::new(1.0, 0.0, -2.0)).triangulate();
        let sd = SurfaceDistance::new(&m);
        let mut s = 12345u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 30.0 - 15.0
        };
        for _ in 0..300 {
            let p = Vec3::new(rnd(), rnd(), rnd());
            let brute = m
                .triangles
                .iter()
                .map(|t| {
                    let [a, b, c] = t.map(|i| m.positions[i as usize]);
                    (closest_on_triangle(p, a, b, c).0 - p).norm()
                })
                .fold(f64::INFINITY, f64::min);
            let got = sd.closest(p).expect("non-empty");
            assert!(
                (got.distance - brute).abs() < 1e-12,
                "{} vs {brute}",
                got.distance
            );
            let [a, b, c] = m.triangles[got.triangle].map(|i| m.positions[i as usize]);
            let w = got.barycentric;
            assert!((w[0] * a + w[1] * b + w[2] * c - got.point).norm() < 1e-9);
        }
    }

    #[test]
    fn point_in_triangle_plane_region_projects_orthogonally() {
        let (a, b, c) = (Vec3::zeros(), Vec3::x(), Vec3::y());
        let (q, w) = closest_on_triangle(Vec3::new(0.2, 0.3, 5.0), a, b, c);
        assert!((q - Vec3::new(0.2, 0.3, 0.0)).norm() < 1e-15);
        assert!((w[0] - 0.5).abs() < 1e-15);
        // Degenerate triangle: nearest point of the segment.
        let (q, _) = closest_on_triangle(Vec3::new(0.5, 1.0, 0.0), a, b, b);
        assert!((q - Vec3::new(0.5, 0.0, 0.0)).norm() < 1e-15);
    }
}
