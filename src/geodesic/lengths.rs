//! Unit field N and the correspondence-trajectory lengths L0, L1 (Yezzi &
//! Prince 2003; METHOD.md §3 steps 4-5), by an ordered upwind pass.
//!
//! Order: the total order of (h, node index). A term of the upwind stencil
//! whose neighbour is not earlier in that order is dropped (where h is not
//! monotone along that axis, next to the staircase of S_e); every node then
//! depends only on earlier nodes, so visiting the nodes in any order in
//! which each node comes after the nodes it depends on solves the discrete
//! system exactly, with the same values as a pass in sorted order. The pass
//! here needs no sort: nodes are grouped in thin slabs of h (a counting
//! sort, grid order kept inside a slab), and inside a slab each node is
//! computed as soon as the nodes it depends on are (grid order, then the few
//! deferred nodes again), which keeps the memory accesses in grid order.

/// Per-node data of the upwind passes (no padding: a zeroed buffer is a memset).
#[derive(Debug, Clone, Copy, Default)]
#[repr(C)]
struct Node {
    /// Flat grid index.
    p: u32,
    /// N = -grad h / |grad h| (grid-axis components; f32: a direction needs no more).
    n: [f32; 3],
    /// Bit a: the L0 term along axis a is kept; bit 3 + a: the L1 term;
    /// bit 6 / 7: no L0 / L1 term is kept (the node takes its earliest
    /// neighbour's value plus the step).
    keep: u32,
}

const NO_L0_TERM: u32 = 1 << 6;
const NO_L1_TERM: u32 = 1 << 7;

/// Domain nodes grouped by slabs of h, with their N and kept terms (the
/// buffers are kept between frames: no per-frame allocation once they have
/// grown).
#[derive(Debug, Default)]
pub struct Sorted {
    /// Nodes, slab by slab, grid order inside a slab (the first
    /// `bounds.last()` are this frame's; the buffer keeps its largest length).
    nodes: Vec<Node>,
    /// Slab b is nodes[bounds[b] .. bounds[b + 1]].
    bounds: Vec<u32>,
    /// Next free position of each slab while filling.
    next: Vec<u32>,
    /// Deferred nodes of a pass (scratch).
    pending: Vec<u32>,
    /// Terms dropped (neighbour not earlier in the order), both passes.
    pub dropped: usize,
}

/// Hints the CPU to bring the cache line of `p` in (no access is made).
#[inline(always)]
fn prefetch<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch never faults and reads nothing the program sees,
    // whatever the address.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p as *const i8);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// True when node q (value hq) comes before node p (value hp) in the order.
#[inline(always)]
fn before(hq: f64, q: usize, hp: f64, p: usize) -> bool {
    hq < hp || (hq == hp && q < p)
}

impl Sorted {
    /// Gives each node of `domain` (flat indices, increasing) its N and kept
    /// upwind terms (in grid order: sequential reads of h), and groups the
    /// nodes by slabs of h, about 512 nodes per slab on average (few write
    /// streams for the counting sort; the pass does not need thinner slabs).
    pub fn fill(
        &mut self,
        h: &[f64],
        domain: &[u32],
        dims: [usize; 3],
        spacing: [f64; 3],
        centre_index: [f64; 3],
    ) {
        let n = domain.len();
        self.dropped = 0;
        self.bounds.clear();
        if n == 0 {
            return;
        }
        let slabs = (n / 512).max(1);
        // Monotone in h, so a node's slab is never after a slab it depends on.
        let slab = |hp: f64| ((hp.clamp(0.0, 1.0) * slabs as f64) as usize).min(slabs - 1);
        // Counting sort by slab (stable: grid order inside a slab); the
        // nodes are written straight to their place.
        self.bounds.resize(slabs + 1, 0);
        for &p in domain {
            self.bounds[slab(h[p as usize]) + 1] += 1;
        }
        for b in 0..slabs {
            self.bounds[b + 1] += self.bounds[b];
        }
        self.next.clear();
        self.next.extend_from_slice(&self.bounds[..slabs]);
        // Slots 0..n are all written below: only growth needs initialising
        // (no 10 MB memset per frame).
        if self.nodes.len() < n {
            self.nodes = vec![Node::default(); n + n / 16];
        }
        let st = [dims[1] * dims[2], dims[2], 1];
        let half_inv_s = spacing.map(|s| 0.5 / s);
        let mut dropped = 0;
        for &p in domain {
            let p = p as usize;
            let hp = h[p];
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
            for (a, &s) in st.iter().enumerate() {
                if node.n[a] == 0.0 {
                    continue;
                }
                // L0 looks along sign(N_a) (towards the sphere), L1 against it.
                let (out, inn) = if node.n[a] > 0.0 {
                    (p + s, p - s)
                } else {
                    (p - s, p + s)
                };
                if before(h[out], out, hp, p) {
                    node.keep |= 1 << a;
                } else {
                    dropped += 1;
                }
                if before(hp, p, h[inn], inn) {
                    node.keep |= 8 << a;
                } else {
                    dropped += 1;
                }
            }
            if node.keep & 7 == 0 {
                node.keep |= NO_L0_TERM;
            }
            if node.keep & (7 << 3) == 0 {
                node.keep |= NO_L1_TERM;
            }
            let t = &mut self.next[slab(hp)];
            self.nodes[*t as usize] = node;
            *t += 1;
            // The slabs fill as ~1000 interleaved write streams: fetch each
            // stream's next line ahead, or every store waits for its line.
            prefetch(self.nodes.as_ptr().wrapping_add(*t as usize + 3));
        }
        self.dropped = dropped;
    }
}

/// Upwind solution of one length equation (grad L0 . N = -1 or grad L1 . N = 1):
/// L[x] (sum_a |N_a| / s_a) = 1 + sum_a |N_a| / s_a L[x + side sign(N_a) e_a]
/// (with the step 1 / sum at most the voxel diagonal),
/// with `side` = +1 for L0 (neighbours towards the sphere, L0 = 0 outside) and
/// -1 for L1 (towards S_e, L1 = 0 on S_e); off-domain neighbours hold the
/// boundary value 0. Over the terms `Sorted::fill` kept, each node after the
/// nodes it depends on (slabs in increasing h for L0, decreasing for L1), so
/// the system is solved exactly; if every term of a node dropped, the node
/// takes its earliest neighbour's value plus the step. `l` must hold 0 off
/// the domain (a fresh zeroed buffer).
pub fn upwind_pass(
    l: &mut [f64],
    h: &[f64],
    dims: [usize; 3],
    spacing: [f64; 3],
    sorted: &mut Sorted,
    side: f64,
) {
    if side > 0.0 {
        pass::<false>(l, h, dims, spacing, sorted);
    } else {
        pass::<true>(l, h, dims, spacing, sorted);
    }
}

/// `upwind_pass` for one direction: L1 (`REV`: decreasing order, neighbours
/// against N) or L0. Domain nodes hold -1 until computed (lengths are >= 0).
fn pass<const REV: bool>(
    l: &mut [f64],
    h: &[f64],
    dims: [usize; 3],
    spacing: [f64; 3],
    sorted: &mut Sorted,
) {
    let st = [dims[1] * dims[2], dims[2], 1];
    let inv_s = [1.0 / spacing[0], 1.0 / spacing[1], 1.0 / spacing[2]];
    let diagonal = spacing.iter().map(|s| s * s).sum::<f64>().sqrt();
    let shift = if REV { 3 } else { 0 };
    let no_term = if REV { NO_L1_TERM } else { NO_L0_TERM };
    let slabs = sorted.bounds.len().saturating_sub(1);
    let nodes = &sorted.nodes;
    let pending = &mut sorted.pending;
    // Computes node t if the nodes it depends on are; returns whether it did.
    let visit = |l: &mut [f64], t: usize, force: bool| -> bool {
        let node = &nodes[t];
        let p = node.p as usize;
        if node.keep & no_term != 0 {
            // The neighbour earliest in the order, plus one step along its axis.
            let earlier = |q: usize, r: usize| {
                if REV {
                    before(h[r], r, h[q], q)
                } else {
                    before(h[q], q, h[r], r)
                }
            };
            let mut best = (p + st[0], 0usize);
            for (a, &s) in st.iter().enumerate() {
                for q in [p + s, p - s] {
                    if earlier(q, best.0) {
                        best = (q, a);
                    }
                }
            }
            let (q, a) = best;
            // A neighbour after p has not been computed in a sorted pass: it reads 0.
            let v = if earlier(q, p) { l[q] } else { 0.0 };
            if v < 0.0 && !force {
                return false;
            }
            l[p] = v.max(0.0) + spacing[a];
            return true;
        }
        let (mut num, mut den, mut ready) = (0.0, 0.0, true);
        for a in 0..3 {
            let keep = (node.keep >> (shift + a)) & 1;
            let c = f64::from(keep) * node.n[a].abs() as f64 * inv_s[a];
            let up = (node.n[a] > 0.0) != REV;
            let q = if up { p + st[a] } else { p - st[a] };
            let v = l[q];
            ready &= keep == 0 || v >= 0.0;
            num += c * v.max(0.0);
            den += c;
        }
        if !ready && !force {
            return false;
        }
        // The step 1 / den (METHOD.md's 1 in the numerator) is at most the
        // voxel diagonal: it only exceeds it where terms dropped, and where
        // the one kept term has a tiny weight (at a saddle of h, N's other
        // components pointing at a tie) 1 / den was 3e7 mm (a torus's hole).
        l[p] = ((1.0f64).min(diagonal * den) + num) / den;
        true
    };
    for s in 0..slabs {
        let b = if REV { slabs - 1 - s } else { s };
        let range = sorted.bounds[b] as usize..sorted.bounds[b + 1] as usize;
        for t in range.clone() {
            l[nodes[t].p as usize] = -1.0;
        }
        pending.clear();
        for t in range {
            if !visit(l, t, false) {
                pending.push(t as u32);
            }
        }
        // Deferred nodes: sweep them again, alternating directions, until
        // done (the earliest of them is always ready, so each sweep makes
        // progress; `force` only guards against inconsistent input).
        let mut backward = true;
        while !pending.is_empty() {
            let before_len = pending.len();
            if backward {
                pending.reverse();
            }
            pending.retain(|&t| !visit(l, t as usize, false));
            if backward {
                pending.reverse();
            }
            backward = !backward;
            if pending.len() == before_len {
                for &t in pending.iter() {
                    visit(l, t as usize, true);
                }
                pending.clear();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The plain definition: one pass in sorted (h, index) order, terms kept
    /// when their neighbour comes earlier in that order.
    fn sorted_reference(
        h: &[f64],
        domain: &[u32],
        dims: [usize; 3],
        sp: [f64; 3],
        side: f64,
    ) -> Vec<f64> {
        let st = [dims[1] * dims[2], dims[2], 1];
        let mut order: Vec<usize> = domain.iter().map(|&p| p as usize).collect();
        order.sort_by(|&a, &b| h[a].total_cmp(&h[b]).then(a.cmp(&b)));
        if side < 0.0 {
            order.reverse();
        }
        let rank_earlier = |q: usize, p: usize| {
            if side > 0.0 {
                before(h[q], q, h[p], p)
            } else {
                before(h[p], p, h[q], q)
            }
        };
        let diagonal = sp.iter().map(|s| s * s).sum::<f64>().sqrt();
        let mut l = vec![0.0; h.len()];
        for &p in &order {
            let mut g = [0.0; 3];
            for a in 0..3 {
                g[a] = (h[p - st[a]] - h[p + st[a]]) * 0.5 / sp[a];
            }
            let m = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            let (mut num, mut den) = (0.0, 0.0);
            for a in 0..3 {
                let na = (g[a] / m) as f32;
                if na == 0.0 {
                    continue;
                }
                let q = if (na > 0.0) == (side > 0.0) {
                    p + st[a]
                } else {
                    p - st[a]
                };
                if rank_earlier(q, p) {
                    let c = na.abs() as f64 / sp[a];
                    num += c * l[q];
                    den += c;
                }
            }
            assert!(den > 0.0, "test field has no flat spots");
            l[p] = ((1.0f64).min(diagonal * den) + num) / den;
        }
        l
    }

    #[test]
    fn slab_pass_equals_the_sorted_pass() {
        // A harmonic-like field between a ball (h = 1) and an outer sphere
        // (h = 0), with a smooth angular ripple so that the trajectories
        // curve and slabs hold dependencies in every direction.
        let dims = [33, 29, 31];
        let sp = [1.0, 1.3, 0.8];
        let c = [16.0, 14.0, 15.0];
        let n = dims[0] * dims[1] * dims[2];
        let (mut h, mut domain) = (vec![0.0; n], Vec::new());
        for i in 0..dims[0] {
            for j in 0..dims[1] {
                for k in 0..dims[2] {
                    let x = [
                        (i as f64 - c[0]) * sp[0],
                        (j as f64 - c[1]) * sp[1],
                        (k as f64 - c[2]) * sp[2],
                    ];
                    let rho = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
                    let p = (i * dims[1] + j) * dims[2] + k;
                    if rho <= 4.0 {
                        h[p] = 1.0;
                    } else if rho < 12.0 {
                        let ripple = 1.0 + 0.15 * (x[0] * 0.4).sin() * (x[1] * 0.3).cos();
                        h[p] = ((1.0 / rho - 1.0 / 12.0) / (1.0 / 4.0 - 1.0 / 12.0) * ripple)
                            .min(0.999);
                        domain.push(p as u32);
                    }
                }
            }
        }
        let mut sorted = Sorted::default();
        sorted.fill(&h, &domain, dims, sp, c);
        for side in [1.0, -1.0] {
            let mut l = vec![0.0; n];
            upwind_pass(&mut l, &h, dims, sp, &mut sorted, side);
            let reference = sorted_reference(&h, &domain, dims, sp, side);
            for &p in &domain {
                let p = p as usize;
                // Same operations in the same order per node: equal to rounding.
                assert!(
                    (l[p] - reference[p]).abs() <= 1e-12 * reference[p].max(1.0),
                    "side {side}, node {p}: {} vs {}",
                    l[p],
                    reference[p]
                );
            }
        }
    }
}
