//! Unit field N and the correspondence-trajectory lengths L0, L1 (Yezzi &
//! Prince 2003; METHOD.md §3 steps 4-5), by an ordered upwind pass.

/// N = -grad h / |grad h| at each domain node (central differences with
/// spacing, components along the grid axes in world units). Where the
/// gradient vanishes, the radial direction from the sphere centre is used.
pub fn normals(
    h: &[f64],
    dims: [usize; 3],
    spacing: [f64; 3],
    domain: &[u32],
    centre_index: [f64; 3],
) -> Vec<[f64; 3]> {
    let st = [dims[1] * dims[2], dims[2], 1];
    domain
        .iter()
        .map(|&p| {
            let p = p as usize;
            let mut g = [0.0; 3];
            for a in 0..3 {
                g[a] = -(h[p + st[a]] - h[p - st[a]]) / (2.0 * spacing[a]);
            }
            let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            if n > 1e-300 {
                [g[0] / n, g[1] / n, g[2] / n]
            } else {
                let ijk = [p / st[0], (p / st[1]) % dims[1], p % dims[2]];
                let mut r = [0.0; 3];
                for a in 0..3 {
                    r[a] = (ijk[a] as f64 - centre_index[a]) * spacing[a];
                }
                let n = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt().max(1e-300);
                [r[0] / n, r[1] / n, r[2] / n]
            }
        })
        .collect()
}

/// Domain nodes and their N in order of increasing h (contiguous, so that
/// the upwind passes read them sequentially).
pub struct Sorted {
    /// Flat node indices.
    pub nodes: Vec<u32>,
    /// N at each (f32: a direction needs no more).
    pub normals: Vec<[f32; 3]>,
}

impl Sorted {
    /// Sorts `domain` (with its `normals`) by h.
    pub fn new(h: &[f64], domain: &[u32], normals: &[[f64; 3]]) -> Sorted {
        let order = order_by_h(h, domain);
        Sorted {
            nodes: order.iter().map(|&pos| domain[pos as usize]).collect(),
            normals: order
                .iter()
                .map(|&pos| {
                    let n = normals[pos as usize];
                    [n[0] as f32, n[1] as f32, n[2] as f32]
                })
                .collect(),
        }
    }
}

/// Positions in `domain` ordered by increasing h: counting sort on h
/// quantised into as many buckets as nodes (O(n)), then each bucket (about
/// one node on average) sorted exactly.
pub fn order_by_h(h: &[f64], domain: &[u32]) -> Vec<u32> {
    let n = domain.len();
    if n == 0 {
        return Vec::new();
    }
    let key = |p: u32| ((h[p as usize].clamp(0.0, 1.0) * n as f64) as usize).min(n - 1);
    let mut start = vec![0u32; n + 1];
    for &p in domain {
        start[key(p) + 1] += 1;
    }
    for b in 0..n {
        start[b + 1] += start[b];
    }
    let mut order = vec![0u32; n];
    for (pos, &p) in domain.iter().enumerate() {
        let b = key(p);
        order[start[b] as usize] = pos as u32;
        start[b] += 1;
    }
    // start[b] is now the end of bucket b.
    let mut begin = 0usize;
    for &end in &start[..n] {
        let end = end as usize;
        if end - begin > 1 {
            order[begin..end].sort_unstable_by(|&x, &y| {
                h[domain[x as usize] as usize].total_cmp(&h[domain[y as usize] as usize])
            });
        }
        begin = end;
    }
    order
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
/// neighbour's value plus the step). Returns the number of dropped terms.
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
    l.iter_mut().for_each(|v| *v = 0.0);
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
