//! Unit field N and the correspondence-trajectory lengths L0, L1 (Yezzi &
//! Prince 2003; METHOD.md §3 steps 4-5), by an ordered upwind pass.
//!
//! The order is a total order of the domain nodes: by h quantised to 32 bits,
//! ties by node index (`Sorted::fill`). A term of the upwind stencil whose
//! neighbour is not earlier in that order is dropped (flat spots of h only),
//! so one pass in the order solves the discrete system exactly. Everything a
//! pass needs (N, which terms stay) is precomputed per node in that order,
//! so the passes read it sequentially and never compare h again.

use super::buffer;

/// Per-node data of the upwind passes, in pass order.
#[derive(Debug, Clone, Copy, Default)]
struct Node {
    /// Flat grid index.
    p: u32,
    /// N = -grad h / |grad h| (grid-axis components; f32: a direction needs no more).
    n: [f32; 3],
    /// Bit a: the L0 term along axis a is kept; bit 3 + a: the L1 term.
    keep: u8,
}

/// Domain nodes in the pass order with their N and kept terms (the buffers
/// are kept between frames: no per-frame allocation once they have grown).
#[derive(Debug, Default)]
pub struct Sorted {
    nodes: Vec<Node>,
    /// The same data in domain (grid) order.
    grid_order: Vec<Node>,
    /// (key << 32 | domain position), sorted.
    keys: Vec<u64>,
    /// Bucket bounds of the counting sort.
    start: Vec<u32>,
    /// Terms dropped (neighbour not earlier in the order), both passes.
    pub dropped: usize,
}

/// Sort key of h: monotone in h, 32 bits (h in [0, 1]).
#[inline(always)]
fn key(h: f64) -> u64 {
    (h.clamp(0.0, 1.0) * u32::MAX as f64) as u64
}

impl Sorted {
    /// Orders `domain` (flat indices, increasing) by (key(h), index) and
    /// gives each node its N and kept upwind terms. Those are computed in
    /// grid order (sequential reads of h), then gathered into the pass
    /// order. Counting sort on the top bits of the key into about n / 8
    /// buckets, then each bucket (about 8 nodes on average) sorted
    /// on its packed (key, domain position) values.
    pub fn fill(
        &mut self,
        h: &[f64],
        domain: &[u32],
        dims: [usize; 3],
        spacing: [f64; 3],
        centre_index: [f64; 3],
    ) {
        let n = domain.len();
        buffer::reserve(&mut self.nodes, n);
        buffer::reserve(&mut self.grid_order, n);
        self.dropped = 0;
        if n == 0 {
            return;
        }
        let st = [dims[1] * dims[2], dims[2], 1];
        let half_inv_s = spacing.map(|s| 0.5 / s);
        let mut dropped = 0;
        self.grid_order.extend(domain.iter().map(|&p| {
            let p = p as usize;
            // Order of a node: earlier = smaller (key, index).
            let order = |q: usize| key(h[q]) << 32 | q as u64;
            let kp = order(p);
            let mut g = [0.0; 3];
            for a in 0..3 {
                g[a] = (h[p - st[a]] - h[p + st[a]]) * half_inv_s[a];
            }
            let mut m = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            if m.is_nan() || m <= 1e-300 {
                // A flat spot: the radial direction from the sphere centre.
                let ijk = [p / st[0], (p / st[1]) % dims[1], p % dims[2]];
                for a in 0..3 {
                    g[a] = (ijk[a] as f64 - centre_index[a]) * spacing[a];
                }
                m = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt().max(1e-300);
            }
            let inv_m = 1.0 / m;
            let mut node = Node {
                p: p as u32,
                n: g.map(|v| (v * inv_m) as f32),
                keep: 0,
            };
            for a in 0..3 {
                if node.n[a] == 0.0 {
                    continue;
                }
                // L0 looks along sign(N_a) (towards the sphere), L1 against it.
                let (out, inn) = if node.n[a] > 0.0 {
                    (p + st[a], p - st[a])
                } else {
                    (p - st[a], p + st[a])
                };
                if order(out) < kp {
                    node.keep |= 1 << a;
                } else {
                    dropped += 1;
                }
                if order(inn) > kp {
                    node.keep |= 8 << a;
                } else {
                    dropped += 1;
                }
            }
            node
        }));
        self.dropped = dropped;

        // About 8 nodes per bucket: the bucket counters stay in cache.
        let bits = (usize::BITS - n.leading_zeros())
            .saturating_sub(3)
            .clamp(1, 24);
        let buckets = 1usize << bits;
        let shift = 32 - bits;
        buffer::reset(&mut self.start, buckets + 1, 0);
        let start = &mut self.start;
        for &p in domain {
            start[(key(h[p as usize]) >> shift) as usize + 1] += 1;
        }
        for b in 0..buckets {
            start[b + 1] += start[b];
        }
        buffer::reset(&mut self.keys, n, 0);
        // Domain positions are increasing in the flat index: (key, position)
        // orders like (key, index).
        for (d, &p) in domain.iter().enumerate() {
            let k = key(h[p as usize]);
            let b = (k >> shift) as usize;
            self.keys[start[b] as usize] = k << 32 | d as u64;
            start[b] += 1;
        }
        // start[b] is now the end of bucket b.
        let mut begin = 0usize;
        for &end in &start[..buckets] {
            let end = end as usize;
            if end - begin > 1 {
                self.keys[begin..end].sort_unstable();
            }
            begin = end;
        }
        let grid_order = &self.grid_order;
        self.nodes.extend(
            self.keys
                .iter()
                .map(|&kd| grid_order[(kd & 0xffff_ffff) as usize]),
        );
    }
}

/// Upwind solution of one length equation (grad L0 . N = -1 or grad L1 . N = 1):
/// L[x] (sum_a |N_a| / s_a) = 1 + sum_a |N_a| / s_a L[x + side sign(N_a) e_a],
/// with `side` = +1 for L0 (neighbours towards the sphere, L0 = 0 outside) and
/// -1 for L1 (towards S_e, L1 = 0 on S_e); off-domain neighbours hold the
/// boundary value 0. One pass in the order (increasing for L0, decreasing for
/// L1) over the terms `Sorted::fill` kept solves the system exactly; if every
/// term of a node dropped, the node takes its earliest neighbour's value plus
/// the step. `l` must hold 0 off the domain (a fresh zeroed buffer).
pub fn upwind_pass(
    l: &mut [f64],
    h: &[f64],
    dims: [usize; 3],
    spacing: [f64; 3],
    sorted: &Sorted,
    side: f64,
) {
    if side > 0.0 {
        pass::<false>(l, h, dims, spacing, sorted.nodes.iter());
    } else {
        pass::<true>(l, h, dims, spacing, sorted.nodes.iter().rev());
    }
}

/// `upwind_pass` for one direction: L1 (`REV`, decreasing order, neighbours
/// against N) or L0.
fn pass<'a, const REV: bool>(
    l: &mut [f64],
    h: &[f64],
    dims: [usize; 3],
    spacing: [f64; 3],
    order: impl Iterator<Item = &'a Node>,
) {
    let st = [dims[1] * dims[2], dims[2], 1];
    let inv_s = [1.0 / spacing[0], 1.0 / spacing[1], 1.0 / spacing[2]];
    let shift = if REV { 3 } else { 0 };
    let side = if REV { -1.0 } else { 1.0 };
    for node in order {
        let p = node.p as usize;
        let (mut num, mut den) = (1.0, 0.0);
        for a in 0..3 {
            let keep = (node.keep >> (shift + a)) & 1;
            let c = f64::from(keep) * node.n[a].abs() as f64 * inv_s[a];
            let up = (node.n[a] > 0.0) != REV;
            let q = if up { p + st[a] } else { p - st[a] };
            num += c * l[q];
            den += c;
        }
        l[p] = if den > 0.0 {
            num / den
        } else {
            // The neighbour earliest in the order, plus one step along its axis.
            let mut best = (f64::NEG_INFINITY, 0.0);
            for a in 0..3 {
                for q in [p + st[a], p - st[a]] {
                    let k = side * (h[p] - h[q]);
                    if k > best.0 {
                        best = (k, l[q] + spacing[a]);
                    }
                }
            }
            best.1
        };
    }
}
