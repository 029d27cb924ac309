//! Shared kernel-sum machinery: lane width, a vectorisable exp, and run-time
//! dispatch to AVX-512 / AVX2+FMA builds of the hot loops, and the lane types
//! the kernel loops are written in.

use std::ops::{Add, AddAssign, Mul, Neg, Sub};

/// Lanes of the blocked inner loops (arrays are padded to a multiple).
pub(crate) const L: usize = 8;

const LOG2E: f64 = std::f64::consts::LOG2_E;
/// ln 2 split in a high and a low part (Cody-Waite range reduction).
#[allow(clippy::excessive_precision)] // the exact split value, as published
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

/// L lanes of f64: the vocabulary of the blocked kernel loops, written once
/// and compiled for three implementations — explicit AVX-512 registers
/// ([`Avx512`]), explicit AVX2+FMA registers ([`Avx2`]) and plain lane
/// arrays ([`Portable`], other CPUs). Measured per cost evaluation on the
/// benchmark: 19 ms (AVX-512), 27 ms (AVX2), 44 ms (portable lanes
/// auto-vectorised for AVX2); the previous auto-vectorised loops: 55 ms.
pub(crate) trait Lanes:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Mul<f64, Output = Self>
    + Neg<Output = Self>
    + AddAssign
{
    /// All lanes `v`.
    fn splat(v: f64) -> Self;
    /// A copy of the block `s[b..b + L]`.
    fn load(s: &[f64], b: usize) -> Self;
    /// `s[b..b + L] = self`.
    fn store(self, s: &mut [f64], b: usize);
    /// `s[b..b + L] += self`.
    fn add_to(self, s: &mut [f64], b: usize);
    /// self * m + a, fused.
    fn mul_add(self, m: Self, a: Self) -> Self;
    /// Sum of the lanes.
    fn sum(self) -> f64;
    /// exp of each lane (lanes <= 0), as [`exp_neg`].
    fn exp_neg(self) -> Self;
    /// Lanes l with `b + l > i` kept, the others zeroed (pairs j > i only).
    fn after(self, b: usize, i: usize) -> Self;
    /// All lanes zero.
    #[inline(always)]
    fn zero() -> Self {
        Self::splat(0.0)
    }
}

/// Three coordinates of a block.
pub(crate) type V3<V> = [V; 3];

/// [f(0), f(1), f(2)] (not `array::map`: that is not always inlined, and
/// outside the dispatched function its lane loops lose the vector ISA).
#[inline(always)]
pub(crate) fn tri<V: Lanes>(f: impl Fn(usize) -> V) -> V3<V> {
    [f(0), f(1), f(2)]
}

/// Dot product of two lane triples.
#[inline(always)]
pub(crate) fn dot3<V: Lanes>(a: &V3<V>, b: &V3<V>) -> V {
    a[0].mul_add(b[0], a[1].mul_add(b[1], a[2] * b[2]))
}

/// Dot product of lane triples with a fixed vector.
#[inline(always)]
pub(crate) fn dot3s<V: Lanes>(a: &V3<V>, v: [f64; 3]) -> V {
    a[0].mul_add(V::splat(v[0]), a[1].mul_add(V::splat(v[1]), a[2] * v[2]))
}

/// Differences p - q_j of one block.
#[inline(always)]
fn diff_block<V: Lanes>(p: [f64; 3], q: [&[f64]; 3], b: usize) -> V3<V> {
    tri(|a| V::splat(p[a]) - V::load(q[a], b))
}

/// Differences p - q_j of one block and the kernel values exp(-|p - q_j|^2 inv).
#[inline(always)]
pub(crate) fn kernel_block<V: Lanes>(
    p: [f64; 3],
    q: [&[f64]; 3],
    b: usize,
    inv: f64,
) -> (V3<V>, V) {
    let d = diff_block::<V>(p, q, b);
    (d, (dot3(&d, &d) * -inv).exp_neg())
}

/// [`exp_poly`] lane-wise (Estrin's scheme with fused multiply-adds).
#[inline(always)]
fn exp_poly_lanes<V: Lanes>(r: V) -> V {
    let c = &EXP_TAYLOR;
    let s = V::splat;
    let r2 = r * r;
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let a0 = s(c[1]).mul_add(r, s(c[0]));
    let a2 = s(c[3]).mul_add(r, s(c[2]));
    let a4 = s(c[5]).mul_add(r, s(c[4]));
    let a6 = s(c[7]).mul_add(r, s(c[6]));
    let a8 = s(c[9]).mul_add(r, s(c[8]));
    let a10 = s(c[11]).mul_add(r, s(c[10]));
    let b0 = a2.mul_add(r2, a0);
    let b1 = a6.mul_add(r2, a4);
    let b2 = a10.mul_add(r2, a8);
    let e0 = b1.mul_add(r4, b0);
    let e1 = s(c[12]).mul_add(r4, b2);
    e1.mul_add(r8, e0)
}

/// Plain lane arrays (operations are lane loops).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Portable([f64; L]);

macro_rules! lanewise {
    ($tr:ident, $f:ident, $op:tt) => {
        impl $tr for Portable {
            type Output = Portable;
            #[inline(always)]
            fn $f(mut self, o: Portable) -> Portable {
                for (a, b) in self.0.iter_mut().zip(o.0) {
                    *a $op b;
                }
                self
            }
        }
    };
}
lanewise!(Add, add, +=);
lanewise!(Sub, sub, -=);
lanewise!(Mul, mul, *=);

impl Mul<f64> for Portable {
    type Output = Portable;
    #[inline(always)]
    fn mul(mut self, o: f64) -> Portable {
        for v in self.0.iter_mut() {
            *v *= o;
        }
        self
    }
}

impl Neg for Portable {
    type Output = Portable;
    #[inline(always)]
    fn neg(mut self) -> Portable {
        for v in self.0.iter_mut() {
            *v = -*v;
        }
        self
    }
}

impl AddAssign for Portable {
    #[inline(always)]
    fn add_assign(&mut self, o: Portable) {
        *self = *self + o;
    }
}

impl Lanes for Portable {
    #[inline(always)]
    fn splat(v: f64) -> Self {
        Portable([v; L])
    }
    #[inline(always)]
    fn load(s: &[f64], b: usize) -> Self {
        Portable(*blk(s, b))
    }
    #[inline(always)]
    fn store(self, s: &mut [f64], b: usize) {
        *blk_mut(s, b) = self.0;
    }
    #[inline(always)]
    fn add_to(self, s: &mut [f64], b: usize) {
        for (o, v) in blk_mut(s, b).iter_mut().zip(self.0) {
            *o += v;
        }
    }
    #[inline(always)]
    fn mul_add(mut self, m: Self, a: Self) -> Self {
        for l in 0..L {
            self.0[l] = self.0[l].mul_add(m.0[l], a.0[l]);
        }
        self
    }
    #[inline(always)]
    fn sum(self) -> f64 {
        self.0.iter().sum()
    }
    #[inline(always)]
    fn exp_neg(mut self) -> Self {
        for v in self.0.iter_mut() {
            *v = exp_neg(*v);
        }
        self
    }
    #[inline(always)]
    fn after(mut self, b: usize, i: usize) -> Self {
        for (l, v) in self.0.iter_mut().enumerate() {
            *v = if b + l > i { *v } else { 0.0 };
        }
        self
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use avx512::Avx512;

/// Multiplication by a scalar, negation and `+=` of a register type from its
/// lane-wise `+`, `-`, `*` and `splat`.
#[cfg(target_arch = "x86_64")]
macro_rules! splat_ops {
    ($t:ident) => {
        impl Mul<f64> for $t {
            type Output = $t;
            #[inline(always)]
            fn mul(self, o: f64) -> $t {
                self * $t::splat(o)
            }
        }

        impl Neg for $t {
            type Output = $t;
            #[inline(always)]
            fn neg(self) -> $t {
                $t::splat(0.0) - self
            }
        }

        impl AddAssign for $t {
            #[inline(always)]
            fn add_assign(&mut self, o: $t) {
                *self = *self + o;
            }
        }
    };
}

/// Explicit AVX-512 registers (only constructed inside functions compiled
/// with `avx512f`, after the run-time check of the `dispatch` macros).
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    use std::arch::x86_64::*;

    /// Eight f64 lanes in one AVX-512 register.
    #[derive(Debug, Clone, Copy)]
    pub(crate) struct Avx512(__m512d);

    macro_rules! binop {
        ($tr:ident, $f:ident, $intr:ident) => {
            impl $tr for Avx512 {
                type Output = Avx512;
                #[inline(always)]
                fn $f(self, o: Avx512) -> Avx512 {
                    // SAFETY: only used under the avx512f dispatch (module docs).
                    Avx512(unsafe { $intr(self.0, o.0) })
                }
            }
        };
    }
    binop!(Add, add, _mm512_add_pd);
    binop!(Sub, sub, _mm512_sub_pd);
    binop!(Mul, mul, _mm512_mul_pd);

    splat_ops!(Avx512);

    impl Lanes for Avx512 {
        #[inline(always)]
        fn splat(v: f64) -> Self {
            // SAFETY: as above.
            Avx512(unsafe { _mm512_set1_pd(v) })
        }
        #[inline(always)]
        fn load(s: &[f64], b: usize) -> Self {
            let p = blk(s, b).as_ptr();
            // SAFETY: `blk` checked the L elements; unaligned load.
            Avx512(unsafe { _mm512_loadu_pd(p) })
        }
        #[inline(always)]
        fn store(self, s: &mut [f64], b: usize) {
            let p = blk_mut(s, b).as_mut_ptr();
            // SAFETY: as in `load`.
            unsafe { _mm512_storeu_pd(p, self.0) }
        }
        #[inline(always)]
        fn add_to(self, s: &mut [f64], b: usize) {
            (Self::load(s, b) + self).store(s, b);
        }
        #[inline(always)]
        fn mul_add(self, m: Self, a: Self) -> Self {
            // SAFETY: as above.
            Avx512(unsafe { _mm512_fmadd_pd(self.0, m.0, a.0) })
        }
        #[inline(always)]
        fn sum(self) -> f64 {
            // SAFETY: as above.
            unsafe { _mm512_reduce_add_pd(self.0) }
        }
        #[inline(always)]
        fn exp_neg(self) -> Self {
            // SAFETY: as above.
            unsafe {
                let x = _mm512_max_pd(self.0, _mm512_set1_pd(-700.0));
                let t = _mm512_fmadd_pd(x, _mm512_set1_pd(LOG2E), _mm512_set1_pd(MAGIC));
                let n = _mm512_sub_pd(t, _mm512_set1_pd(MAGIC));
                let r = _mm512_fnmadd_pd(n, _mm512_set1_pd(LN2_HI), x);
                let r = Avx512(_mm512_fnmadd_pd(n, _mm512_set1_pd(LN2_LO), r));
                let p = exp_poly_lanes(r);
                let bits = _mm512_slli_epi64::<52>(_mm512_add_epi64(
                    _mm512_castpd_si512(t),
                    _mm512_set1_epi64(1023),
                ));
                p * Avx512(_mm512_castsi512_pd(bits))
            }
        }
        #[inline(always)]
        fn after(self, b: usize, i: usize) -> Self {
            if b > i {
                return self;
            }
            // Keep lanes l > i - b.
            let mask = (0xFFu32 << (i - b + 1)) as u8;
            // SAFETY: as above.
            Avx512(unsafe { _mm512_maskz_mov_pd(mask, self.0) })
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use avx2::Avx2;

/// Explicit AVX2+FMA registers, two per L = 8 lanes (only constructed inside
/// functions compiled with `avx2,fma`, after the run-time check of the
/// `dispatch` macros).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// Eight f64 lanes in two AVX registers.
    #[derive(Debug, Clone, Copy)]
    pub(crate) struct Avx2([__m256d; 2]);

    macro_rules! binop {
        ($tr:ident, $f:ident, $intr:ident) => {
            impl $tr for Avx2 {
                type Output = Avx2;
                #[inline(always)]
                fn $f(self, o: Avx2) -> Avx2 {
                    // SAFETY: only used under the avx2 dispatch (module docs).
                    unsafe { Avx2([$intr(self.0[0], o.0[0]), $intr(self.0[1], o.0[1])]) }
                }
            }
        };
    }
    binop!(Add, add, _mm256_add_pd);
    binop!(Sub, sub, _mm256_sub_pd);
    binop!(Mul, mul, _mm256_mul_pd);

    splat_ops!(Avx2);

    /// Range reduction of exp on 4 lanes: (r, 2^n) with x = n ln2 + r.
    /// (A function, not a closure: closures are not always inlined, and
    /// outside the dispatched function the intrinsics would be calls.)
    #[inline(always)]
    unsafe fn reduce(v: __m256d) -> (__m256d, __m256d) {
        let x = _mm256_max_pd(v, _mm256_set1_pd(-700.0));
        let t = _mm256_fmadd_pd(x, _mm256_set1_pd(LOG2E), _mm256_set1_pd(MAGIC));
        let n = _mm256_sub_pd(t, _mm256_set1_pd(MAGIC));
        let r = _mm256_fnmadd_pd(n, _mm256_set1_pd(LN2_HI), x);
        let r = _mm256_fnmadd_pd(n, _mm256_set1_pd(LN2_LO), r);
        let bits = _mm256_slli_epi64::<52>(_mm256_add_epi64(
            _mm256_castpd_si256(t),
            _mm256_set1_epi64x(1023),
        ));
        (r, _mm256_castsi256_pd(bits))
    }

    impl Lanes for Avx2 {
        #[inline(always)]
        fn splat(v: f64) -> Self {
            // SAFETY: as above.
            unsafe { Avx2([_mm256_set1_pd(v); 2]) }
        }
        #[inline(always)]
        fn load(s: &[f64], b: usize) -> Self {
            let p = blk(s, b).as_ptr();
            // SAFETY: `blk` checked the L elements; unaligned loads.
            unsafe { Avx2([_mm256_loadu_pd(p), _mm256_loadu_pd(p.add(4))]) }
        }
        #[inline(always)]
        fn store(self, s: &mut [f64], b: usize) {
            let p = blk_mut(s, b).as_mut_ptr();
            // SAFETY: as in `load`.
            unsafe {
                _mm256_storeu_pd(p, self.0[0]);
                _mm256_storeu_pd(p.add(4), self.0[1]);
            }
        }
        #[inline(always)]
        fn add_to(self, s: &mut [f64], b: usize) {
            (Self::load(s, b) + self).store(s, b);
        }
        #[inline(always)]
        fn mul_add(self, m: Self, a: Self) -> Self {
            // SAFETY: as above.
            unsafe {
                Avx2([
                    _mm256_fmadd_pd(self.0[0], m.0[0], a.0[0]),
                    _mm256_fmadd_pd(self.0[1], m.0[1], a.0[1]),
                ])
            }
        }
        #[inline(always)]
        fn sum(self) -> f64 {
            // SAFETY: as above.
            unsafe {
                let v = _mm256_add_pd(self.0[0], self.0[1]);
                let h = _mm_add_pd(_mm256_castpd256_pd128(v), _mm256_extractf128_pd::<1>(v));
                _mm_cvtsd_f64(_mm_add_sd(h, _mm_unpackhi_pd(h, h)))
            }
        }
        #[inline(always)]
        fn exp_neg(self) -> Self {
            // SAFETY: as above.
            unsafe {
                let ((r0, s0), (r1, s1)) = (reduce(self.0[0]), reduce(self.0[1]));
                exp_poly_lanes(Avx2([r0, r1])) * Avx2([s0, s1])
            }
        }
        #[inline(always)]
        fn after(self, b: usize, i: usize) -> Self {
            if b > i {
                return self;
            }
            // Keep lanes l > i - b.
            // SAFETY: as above.
            unsafe {
                let k = _mm256_set1_pd((i - b) as f64);
                let lo = _mm256_cmp_pd::<_CMP_GT_OQ>(_mm256_set_pd(3.0, 2.0, 1.0, 0.0), k);
                let hi = _mm256_cmp_pd::<_CMP_GT_OQ>(_mm256_set_pd(7.0, 6.0, 5.0, 4.0), k);
                Avx2([_mm256_and_pd(self.0[0], lo), _mm256_and_pd(self.0[1], hi)])
            }
        }
    }
}
