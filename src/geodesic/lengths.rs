//! Unit field N and the correspondence-trajectory lengths L0, L1 (Yezzi &
//! Prince 2003; METHOD.md §3 steps 4-5), by an ordered upwind pass.

/// N = -grad h / |grad h| at node `p` (central differences with spacing,
/// components along the grid axes in world units). Where the gradient
/// vanishes, the radial direction from the sphere centre is used.
fn normal(
    h: &[f64],
    p: usize,
    dims: [usize; 3],
    spacing: [f64; 3],
    centre_index: [f64; 3],
) -> [f32; 3] {
    let st = [dims[1] * dims[2], dims[2], 1];
    let mut g = [0.0; 3];
    for a in 0..3 {
        g[a] = -(h[p + st[a]] - h[p - st[a]]) / (2.0 * spacing[a]);
    }
    let mut n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
    if !(n > 1e-300) {
        let ijk = [p / st[0], (p / st[1]) % dims[1], p % dims[2]];
        for a in 0..3 {
            g[a] = (ijk[a] as f64 - centre_index[a]) * spacing[a];
        }
        n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt().max(1e-300);
    }
    [(g[0] / n) as f32, (g[1] / n) as f32, (g[2] / n) as f32]
}

/// Domain nodes and their N in order of increasing h (contiguous, so that
/// the upwind passes read them sequentially). The buffers are kept between
/// frames (no per-frame allocation once they have grown).
#[derive(Debug, Default)]
pub struct Sorted {
    /// Flat node indices.
    pub nodes: Vec<u32>,
    /// N at each (f32: a direction needs no more).
    pub normals: Vec<[f32; 3]>,
    /// Bucket starts of the counting sort.
    start: Vec<u32>,
}

impl Sorted {
    /// Orders `domain` by h and computes N at each node, in that order.
    /// Counting sort on h quantised into as many buckets as nodes (O(n)),
    /// then each bucket (about one node on average) sorted exactly.
    pub fn fill(
        &mut self,
        h: &[f64],
        domain: &[u32],
        dims: [usize; 3],
        spacing: [f64; 3],
        centre_index: [f64; 3],
    ) {
        let n = domain.len();
        self.nodes.clear();
        self.normals.clear();
        if n == 0 {
            return;
        }
        let key = |p: u32| ((h[p as usize].clamp(0.0, 1.0) * n as f64) as usize).min(n - 1);
        self.start.clear();
        self.start.resize(n + 1, 0);
        let start = &mut self.start;
        for &p in domain {
            start[key(p) + 1] += 1;
        }
        for b in 0..n {
            start[b + 1] += start[b];
        }
        self.nodes.resize(n, 0);
        for &p in domain {
            let b = key(p);
            self.nodes[start[b] as usize] = p;
            start[b] += 1;
        }
        // start[b] is now the end of bucket b.
        let mut begin = 0usize;
        for &end in &start[..n] {
            let end = end as usize;
            if end - begin > 1 {
                self.nodes[begin..end]
                    .sort_unstable_by(|&x, &y| h[x as usize].total_cmp(&h[y as usize]));
            }
            begin = end;
        }
        self.normals.extend(
            self.nodes
                .iter()
                .map(|&p| normal(h, p as usize, dims, spacing, centre_index)),
        );
    }
}

/// Upwind solution of one length equation (grad L0 . N = -1 or grad L1 . N = 1):
/// L[x] (sum_a |N_a| / s_a) = 1 + sum_a |N_a| / s_a L[x + side sign(N_a) e_a],
/// with `side` = +1 for L0 (neighbours towards the sphere, L0 = 0 outside) and
/// -1 for L1 (towards S_e, L1 = 0 on S_e); off-domain neighbours hold the
/// boundary value 0. One pass in `order` (increasing h for L0, decreasing for
/// L1) solves the system exactly when every upwind neighbour comes earlier in
/// that order. Where h is not monotone along the stencil (rare: flat spots
/// of h), a term whose neighbour comes later is dropped, which keeps the pass
/// causal and exact (and if all terms drop, the node takes its earliest
/// neighbour's value plus the step). `l` must hold 0 off the domain (a
/// fresh zeroed buffer). Returns the number of dropped terms.
#[allow(clippy::too_many_arguments)]
pub fn upwind_pass(
    l: &mut [f64],
    h: &[f64],
    dims: [usize; 3],
    spacing: [f64; 3],
    sorted: &Sorted,
    side: f64,
) -> usize {
    let st = [dims[1] * dims[2], dims[2], 1];
    let inv_s = [1.0 / spacing[0], 1.0 / spacing[1], 1.0 / spacing[2]];
    // "Earlier" = lower h for L0 (side +1), higher h for L1.
    let earlier = |q: usize, p: usize| side * (h[p] - h[q]) > 0.0;
    let mut dropped = 0;
    let n_nodes = sorted.nodes.len();
    for t in 0..n_nodes {
        // L0 in increasing h, L1 in decreasing h.
        let t = if side > 0.0 { t } else { n_nodes - 1 - t };
        let p = sorted.nodes[t] as usize;
        let n = sorted.normals[t];
        let (mut num, mut den) = (1.0, 0.0);
        for a in 0..3 {
            let c = n[a].abs() as f64 * inv_s[a];
            if c == 0.0 {
                continue;
            }
            let q = if n[a] as f64 * side > 0.0 {
                p + st[a]
            } else {
                p - st[a]
            };
            if earlier(q, p) {
                num += c * l[q];
                den += c;
            } else {
                dropped += 1;
            }
        }
        l[p] = if den > 0.0 {
            num / den
        } else {
            // The neighbour earliest in the order, plus one step along its axis.
            let mut best = (f64::NEG_INFINITY, 0.0);
            for a in 0..3 {
                for q in [p + st[a], p - st[a]] {
                    let key = side * (h[p] - h[q]);
                    if key > best.0 {
                        best = (key, l[q] + spacing[a]);
                    }
                }
            }
            best.1
        };
    }
    dropped
}
