//! The target's half of the data attachment, blurred onto a regular grid once
//! per frame and read back (value and exact gradient) by cubic B-splines.
//!
//! Each target sample (position c, channel weights w) is splatted with
//! quadratic B-spline weights (exact mean, constant variance h^2/4 per axis),
//! the grid is convolved with a separable sampled Gaussian of variance
//! s^2 = w^2/2 - h^2/4 - h^2/3, and read with the cubic B-spline (variance
//! h^2/3): the three variances add up to the kernel's w^2/2, so the read field
//! approximates sum_t w_t exp(-|x - c_t|^2 / w^2) with errors from the fourth
//! moments only (measured in the tests: ~1e-4 relative at h = w/4).

use crate::Vec3;

/// Multi-channel scalar field on an axis-aligned grid (node-major, channel-minor).
#[derive(Debug, Clone)]
pub(crate) struct BlurredField {
    origin: Vec3,
    h: f64,
    dims: [usize; 3],
    ch: usize,
    /// f32: the blurred measure needs no more (~1e-7 relative against the
    /// grid's ~1e-4 shape error), and half the bytes halve the convolution.
    data: Vec<f32>,
}

/// Quadratic B-spline weights of the 3 nodes around u (returns the first node).
#[inline]
fn quad_weights(u: f64) -> (i64, [f64; 3]) {
    let n = u.round();
    let t = u - n;
    (
        n as i64 - 1,
        [
            0.5 * (0.5 - t).powi(2),
            0.75 - t * t,
            0.5 * (0.5 + t).powi(2),
        ],
    )
}

/// Cubic B-spline weights and their derivatives (per unit of u) of the 4 nodes
/// around u (returns the first node).
#[inline]
fn cubic_weights(u: f64) -> (i64, [f64; 4], [f64; 4]) {
    let f = u.floor();
    let t = u - f;
    let s = 1.0 - t;
    let t2 = t * t;
    let w = [
        s * s * s / 6.0,
        (3.0 * t2 * t - 6.0 * t2 + 4.0) / 6.0,
        (-3.0 * t2 * t + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
        t2 * t / 6.0,
    ];
    let d = [
        -0.5 * s * s,
        1.5 * t2 - 2.0 * t,
        -1.5 * t2 + t + 0.5,
        0.5 * t2,
    ];
    (f as i64 - 1, w, d)
}

impl BlurredField {
    /// Blurs the samples `points` with `ch` weights each (`weights[p * ch + c]`)
    /// by the kernel exp(-|x|^2 / width^2) on a grid of spacing `h` covering
    /// the points plus `margin` mm.
    pub fn build(
        points: &[Vec3],
        weights: &[f64],
        ch: usize,
        width: f64,
        h: f64,
        margin: f64,
    ) -> BlurredField {
        let mut lo = Vec3::repeat(f64::INFINITY);
        let mut hi = Vec3::repeat(f64::NEG_INFINITY);
        for p in points {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let origin = lo - Vec3::repeat(margin);
        let mut dims = [0usize; 3];
        for a in 0..3 {
            dims[a] = ((hi[a] - lo[a] + 2.0 * margin) / h).ceil() as usize + 1;
        }
        let mut field = BlurredField {
            origin,
            h,
            dims,
            ch,
            data: vec![0.0; dims[0] * dims[1] * dims[2] * ch],
        };
        field.splat(points, weights);
        let s2 = 0.5 * width * width - h * h * (0.25 + 1.0 / 3.0);
        let radius = (4.0 * s2.sqrt() / h).ceil() as i64;
        let amp = (0.5 * width * width / s2).sqrt();
        let kernel: Vec<f32> = (-radius..=radius)
            .map(|m| (amp * (-(m as f64 * h).powi(2) / (2.0 * s2)).exp()) as f32)
            .collect();
        for axis in 0..3 {
            field.convolve_axis(axis, &kernel);
        }
        field
    }

    #[inline]
    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        ((i * self.dims[1] + j) * self.dims[2] + k) * self.ch
    }

    fn splat(&mut self, points: &[Vec3], weights: &[f64]) {
        let ch = self.ch;
        for (p, w) in points.iter().zip(weights.chunks_exact(ch)) {
            let u = (p - self.origin) / self.h;
            let (bx, wx) = quad_weights(u.x);
            let (by, wy) = quad_weights(u.y);
            let (bz, wz) = quad_weights(u.z);
            for (a, wa) in wx.iter().enumerate() {
                for (b, wb) in wy.iter().enumerate() {
                    for (c, wc) in wz.iter().enumerate() {
                        let (i, j, k) = (bx + a as i64, by + b as i64, bz + c as i64);
                        // The margin keeps every tap inside the grid.
                        let idx = self.index(i as usize, j as usize, k as usize);
                        let ww = wa * wb * wc;
                        for (d, &wv) in self.data[idx..idx + ch].iter_mut().zip(w) {
                            *d += (ww * wv) as f32;
                        }
                    }
                }
            }
        }
    }

    /// Convolves along `axis` (see [`convolve_body`]).
    fn convolve_axis(&mut self, axis: usize, kernel: &[f32]) {
        let n = self.dims[axis];
        let inner = self.dims[axis + 1..].iter().product::<usize>() * self.ch;
        convolve(&mut self.data, n, inner, kernel);
    }

    /// Number of channels.
    pub fn channels(&self) -> usize {
        self.ch
    }

    /// Grid nodes (for memory reports).
    pub fn nodes(&self) -> usize {
        self.dims.iter().product()
    }

    /// Field values (`val[c]`) and gradients (`grad[c]`) at `x`; zero outside the grid.
    pub fn sample(&self, x: Vec3, val: &mut [f64], grad: &mut [Vec3]) {
        self.read::<true>(x, val, grad);
    }

    /// Field values (`val[c]`) at `x` only (the gradient's three extra sums
    /// per node skipped); zero outside the grid.
    pub fn value(&self, x: Vec3, val: &mut [f64]) {
        self.read::<false>(x, val, &mut []);
    }

    /// The cubic B-spline read, with the gradient when `GRAD`.
    #[inline(always)]
    fn read<const GRAD: bool>(&self, x: Vec3, val: &mut [f64], grad: &mut [Vec3]) {
        val.iter_mut().for_each(|v| *v = 0.0);
        grad.iter_mut().for_each(|g| *g = Vec3::zeros());
        let u = (x - self.origin) / self.h;
        let (bx, wx, dx) = cubic_weights(u.x);
        let (by, wy, dy) = cubic_weights(u.y);
        let (bz, wz, dz) = cubic_weights(u.z);
        let inside = |b: i64, n: usize| b >= 0 && b + 3 < n as i64;
        if !(inside(bx, self.dims[0]) && inside(by, self.dims[1]) && inside(bz, self.dims[2])) {
            return;
        }
        let inv_h = 1.0 / self.h;
        for a in 0..4 {
            for b in 0..4 {
                let (wab, dab_x, dab_y) = (wx[a] * wy[b], dx[a] * wy[b], wx[a] * dy[b]);
                let base = self.index(bx as usize + a, by as usize + b, bz as usize);
                for c in 0..4 {
                    let w = wab * wz[c];
                    let node = &self.data[base + c * self.ch..base + (c + 1) * self.ch];
                    if GRAD {
                        let gw = Vec3::new(dab_x * wz[c], dab_y * wz[c], wab * dz[c]) * inv_h;
                        for ((v, g), &f) in val.iter_mut().zip(grad.iter_mut()).zip(node) {
                            let f = f64::from(f);
                            *v += w * f;
                            *g += f * gw;
                        }
                    } else {
                        for (v, &f) in val.iter_mut().zip(node) {
                            *v += w * f64::from(f);
                        }
                    }
                }
            }
        }
    }
}

/// Columns of the grid processed together by [`convolve_body`]: n rows of
/// this many values (~100 x 4 KB) stay in the L2 cache while scattered.
const COLUMNS: usize = 512;

/// Convolves `data`, viewed as [outer][n][inner] with `inner` contiguous
/// (the later axes and the channels), along its middle axis: each input row
/// is scattered onto the 2r + 1 output rows around it, COLUMNS values at a
/// time, so that every axis is contiguous vector work on cache-resident
/// rows (strided lines along the first axes, or whole 65 KB rows, were
/// memory-bound), and the all-zero rows of the thin splatted shell are skipped.
/// Contiguous lines (`inner` = 1: the last axis of a one-channel field) are
/// convolved in gather form instead, LANES outputs at a time (the scatter
/// form's one-value rows left it at a third of the whole build).
#[inline(always)]
fn convolve_body(data: &mut [f32], n: usize, inner: usize, kernel: &[f32]) {
    if inner == 1 {
        return convolve_lines(data, n, kernel);
    }
    let r = (kernel.len() / 2) as i64;
    let width = inner.min(COLUMNS);
    let mut out = vec![0.0; n * width];
    for slab in data.chunks_exact_mut(n * inner) {
        for c0 in (0..inner).step_by(width) {
            let w = width.min(inner - c0);
            out[..n * w].iter_mut().for_each(|v| *v = 0.0);
            for m in 0..n as i64 {
                let start = m as usize * inner + c0;
                let row = &slab[start..start + w];
                if row.iter().all(|&v| v == 0.0) {
                    continue;
                }
                let lo = (m - r).max(0);
                let hi = (m + r).min(n as i64 - 1);
                if w == 1 {
                    let taps = &kernel[(lo - m + r) as usize..=(hi - m + r) as usize];
                    for (ov, kv) in out[lo as usize..=hi as usize].iter_mut().zip(taps) {
                        *ov += kv * row[0];
                    }
                    continue;
                }
                for p in lo..=hi {
                    let kv = kernel[(p - m + r) as usize];
                    let dst = &mut out[p as usize * w..(p as usize + 1) * w];
                    for (d, v) in dst.iter_mut().zip(row) {
                        *d += kv * v;
                    }
                }
            }
            for m in 0..n {
                let start = m * inner + c0;
                slab[start..start + w].copy_from_slice(&out[m * w..(m + 1) * w]);
            }
        }
    }
}

/// Outputs computed together by [`convolve_lines`] (one AVX-512 register).
const LANES: usize = 16;

/// `convolve_body` for contiguous lines of length `n`: each line is copied
/// into a zero-padded buffer and every output is the dot product of the
/// kernel with its window, LANES outputs per pass over the taps.
#[inline(always)]
fn convolve_lines(data: &mut [f32], n: usize, kernel: &[f32]) {
    let r = kernel.len() / 2;
    let blocks = n.div_ceil(LANES);
    let mut line = vec![0.0f32; blocks * LANES + 2 * r];
    for slab in data.chunks_exact_mut(n) {
        if slab.iter().all(|&v| v == 0.0) {
            continue;
        }
        line[r..r + n].copy_from_slice(slab);
        for b in 0..blocks {
            let k0 = b * LANES;
            let mut acc = [0.0f32; LANES];
            for (t, &kv) in kernel.iter().enumerate() {
                let window = &line[k0 + t..k0 + t + LANES];
                for (a, &v) in acc.iter_mut().zip(window) {
                    *a += kv * v;
                }
            }
            let m = LANES.min(n - k0);
            slab[k0..k0 + m].copy_from_slice(&acc[..m]);
        }
    }
}

dispatch!(convolve, convolve_body, (data: &mut [f32], n: usize, inner: usize, kernel: &[f32]) -> ());

#[cfg(test)]
mod tests {
    use super::*;

    /// The grid field against the exact Gaussian sum: the construction matches
    /// the kernel's second moments exactly, so only fourth-moment errors
    /// (~h^4 / w^4) remain; 2e-3 relative to the field's maximum at h = w/4.
    #[test]
    fn blurred_field_matches_exact_kernel_sum() {
        let w = 8.0;
        let pts: Vec<Vec3> = (0..200)
            .map(|i| {
                let t = i as f64 * 0.7;
                Vec3::new(
                    20.0 * t.cos(),
                    15.0 * (1.3 * t).sin(),
                    0.1 * i as f64 - 10.0,
                )
            })
            .collect();
        let wts: Vec<f64> = (0..200).map(|i| 1.0 + 0.01 * i as f64).collect();
        let f = BlurredField::build(&pts, &wts, 1, w, 2.0, 2.0 * w);
        let exact = |x: Vec3| -> (f64, Vec3) {
            let mut v = 0.0;
            let mut g = Vec3::zeros();
            for (p, &a) in pts.iter().zip(&wts) {
                let k = a * (-(x - p).norm_squared() / (w * w)).exp();
                v += k;
                g += -2.0 / (w * w) * k * (x - p);
            }
            (v, g)
        };
        let (mut vmax, mut gmax, mut ev, mut eg) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for i in 0..300 {
            let t = i as f64 * 0.37;
            let x = Vec3::new(
                22.0 * t.cos(),
                14.0 * (1.1 * t).sin(),
                8.0 * (0.3 * t).cos(),
            );
            let (v, g) = exact(x);
            let mut val = [0.0];
            let mut grad = [Vec3::zeros()];
            f.sample(x, &mut val, &mut grad);
            vmax = vmax.max(v.abs());
            gmax = gmax.max(g.norm());
            ev = ev.max((val[0] - v).abs());
            eg = eg.max((grad[0] - g).norm());
        }
        assert!(ev / vmax < 2e-3, "value error {}", ev / vmax);
        assert!(eg / gmax < 2e-3, "gradient error {}", eg / gmax);
    }

    /// Both convolution forms against the direct sum with zeros outside:
    /// contiguous lines (gather form, lengths around the block size) and
    /// strided rows (scatter form), on data with all-zero lines.
    #[test]
    fn convolution_forms_match_the_direct_sum() {
        let kernel: Vec<f32> = (0..9)
            .map(|t| 1.0 / (1.0 + (t as f32 - 4.0).powi(2)))
            .collect();
        for (n, inner) in [(5, 1), (16, 1), (37, 1), (23, 3), (12, 7)] {
            let outer = 4;
            let mut data: Vec<f32> = (0..outer * n * inner)
                .map(|i| {
                    if (i / (n * inner)) == 2 {
                        0.0
                    } else {
                        ((i * 7919) % 23) as f32 - 11.0
                    }
                })
                .collect();
            let input = data.clone();
            convolve(&mut data, n, inner, &kernel);
            for o in 0..outer {
                for k in 0..n {
                    for c in 0..inner {
                        let at = |m: usize| input[(o * n + m) * inner + c];
                        let want: f32 = (0..kernel.len())
                            .filter_map(|t| {
                                (k + t)
                                    .checked_sub(4)
                                    .filter(|&m| m < n)
                                    .map(|m| kernel[t] * at(m))
                            })
                            .sum();
                        let got = data[(o * n + k) * inner + c];
                        assert!(
                            (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                            "n {n} inner {inner}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
