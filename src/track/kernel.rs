//! Shared kernel-sum machinery: lane width, a vectorisable exp, and run-time
//! dispatch to AVX-512 / AVX2+FMA builds of the hot loops.

/// Lanes of the blocked inner loops (arrays are padded to a multiple).
pub(crate) const L: usize = 8;

const LOG2E: f64 = std::f64::consts::LOG2_E;
/// ln 2 split in a high and a low part (Cody-Waite range reduction).
const LN2_HI: f64 = 6.931_471_803_691_238_164_9e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
/// 1.5 * 2^52: adding it rounds to an integer in the low mantissa bits.
const MAGIC: f64 = 6_755_399_441_055_744.0;
/// Taylor coefficients 1/k! of exp, k = 0..=12.
const EXP_TAYLOR: [f64; 13] = [
    1.0,
    1.0,
    0.5,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5_040.0,
    1.0 / 40_320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
];

/// The degree-12 Taylor polynomial of exp at r (|r| <= ln2 / 2) by Estrin's
/// scheme: a dependency chain of 5 fused multiply-adds instead of Horner's
/// 12 multiplies and 12 adds (the kernel loops were bound by that chain's
/// latency: 40 -> 30 ms per cost evaluation). `mul_add` is one instruction
/// in the dispatched AVX2/AVX-512 builds and on aarch64.
#[inline(always)]
fn exp_poly(r: f64) -> f64 {
    let c = &EXP_TAYLOR;
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let a = |k: usize| c[k + 1].mul_add(r, c[k]);
    let b0 = a(2).mul_add(r2, a(0));
    let b1 = a(6).mul_add(r2, a(4));
    let b2 = a(10).mul_add(r2, a(8));
    let e0 = b1.mul_add(r4, b0);
    let e1 = c[12].mul_add(r4, b2);
    e1.mul_add(r8, e0)
}

/// exp(x) for x <= 0 (clamped at -700), branch-free so that it vectorises;
/// relative error ~2e-16 (degree-12 Taylor on |r| <= ln2 / 2).
#[inline(always)]
pub(crate) fn exp_neg(x: f64) -> f64 {
    let x = x.max(-700.0);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    exp_poly(r) * f64::from_bits(t.to_bits().wrapping_add(1023) << 52)
}

/// The L-lane block of `s` starting at `b` (arrays are padded to a multiple of L).
#[inline(always)]
pub(crate) fn blk(s: &[f64], b: usize) -> &[f64; L] {
    s[b..b + L].try_into().expect("padded to a multiple of L")
}

/// Mutable L-lane block of `s` starting at `b`.
#[inline(always)]
pub(crate) fn blk_mut(s: &mut [f64], b: usize) -> &mut [f64; L] {
    (&mut s[b..b + L])
        .try_into()
        .expect("padded to a multiple of L")
}

/// exp(x[l]) for x <= 0 in place, lane by lane (in place behind a
/// reference, the lane loop is vectorised; on a by-value local copy LLVM
/// left parts of it scalar).
#[inline(always)]
pub(crate) fn exp_lanes(x: &mut [f64; L]) {
    for v in x.iter_mut() {
        *v = exp_neg(*v);
    }
}

/// Kernel values exp(-|p - q_j|^2 inv) of one block, with the differences.
#[inline(always)]
pub(crate) fn block_kernel(
    p: [f64; 3],
    qx: &[f64; L],
    qy: &[f64; L],
    qz: &[f64; L],
    inv: f64,
) -> ([f64; L], [f64; L], [f64; L], [f64; L]) {
    let (mut dx, mut dy, mut dz, mut k) = ([0.0; L], [0.0; L], [0.0; L], [0.0; L]);
    for l in 0..L {
        dx[l] = p[0] - qx[l];
        dy[l] = p[1] - qy[l];
        dz[l] = p[2] - qz[l];
        k[l] = -(dx[l] * dx[l] + dy[l] * dy[l] + dz[l] * dz[l]) * inv;
    }
    exp_lanes(&mut k);
    (dx, dy, dz, k)
}
