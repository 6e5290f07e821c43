//! Eq. 14's per-cell pass: `σ(K_b) ⊙ DB + σ(K'_n) ⊙ max(DN, 1e-6)^softplus(C_n)` for the
//! cells of one pair's maps, row by row, in one pass over the rasters (the B-DIS term only
//! where the B-DIS is nonzero, `K_b`'s last layer evaluated at those cells alone; the noise
//! term as `exp(e ln a)` with the engine's own exponential and logarithm). The scalar
//! [`noise_term`] is the formula; the 16-lane (AVX-512) and 8-lane (AVX2 + FMA) passes take
//! the same steps in the same order, so the same bits. The interaction network
//! ([`crate::interaction`]) calls it from inside the depthwise pass of `h`, so that Eq. 14's
//! maps are never stored.

use super::activation::{exp_in_range, fused, ln_tabled, sigmoid1};
use super::deconv::ConvTranspose2d;
use super::has_nonfinite;
use crate::error::{Error, Result};

/// Lower bound of the normalised N-DIS before the learned exponent (SPEC §5).
pub const DN_FLOOR: f32 = 1e-6;

/// Block length of Eq. 14's pass (one AVX-512 register of floats).
const LANES: usize = 16;

/// `K_b` (before its sigmoid) of one pair, evaluated cell by cell: its last layer on the
/// K-net's hidden maps `[C, hh, hw]` of the pair.
pub(crate) struct BasicWeight<'a> {
    pub last: &'a ConvTranspose2d,
    pub hidden: &'a [f32],
    pub hh: usize,
    pub hw: usize,
    pub h: usize,
    pub w: usize,
}

impl BasicWeight<'_> {
    /// `K_b` at flat offset `at` of the pair's `[T_obs, H, W]` maps.
    #[inline(always)]
    fn at(&self, at: usize) -> f32 {
        let (step, cell) = (at / (self.h * self.w), at % (self.h * self.w));
        self.last.output_at(
            self.hidden,
            self.hh,
            self.hw,
            step,
            cell / self.w,
            cell % self.w,
        )
    }
}

/// The maps of Eq. 14 for one pair, flat and row-aligned.
pub(crate) struct DrivingSpaceTerms<'a> {
    /// `K_b` of the pair, cell by cell (absent without the B-DIS).
    pub k_b: Option<BasicWeight<'a>>,
    pub basic_dis: &'a [f32],
    /// `K'_n` and `C_n` of the pair (absent without the N-DIS).
    pub k_n: Option<&'a [f32]>,
    pub c_n: Option<&'a [f32]>,
    pub noise_dis: &'a [f32],
}

impl DrivingSpaceTerms<'_> {
    /// `dst[i] = σ(K_b) DB + σ(K'_n) max(DN, 1e-6)^softplus(C_n)` at flat offsets
    /// `start..start + dst.len()`, in one pass (`a^e` as `exp(e ln a)`). The pass reads
    /// every B-DIS and N-DIS value of those cells that Eq. 14 uses, so it is also their check
    /// for NaN and infinity: an error if it read one (every value of `dst` written even so).
    pub(crate) fn eval(&self, start: usize, dst: &mut [f32]) -> Result<()> {
        let finite = |seen: bool| {
            if seen {
                Err(Error::invalid("rasters", "contain NaN or infinity"))
            } else {
                Ok(())
            }
        };
        #[inline(always)]
        fn all_zero(v: &[f32]) -> bool {
            v.iter().fold(0u32, |a, &x| a | x.to_bits()) & 0x7fff_ffff == 0
        }
        /// The `N` cells from flat offset `at`. Where a raster block is all zero the term is
        /// known without reading it: `σ(K_b) · 0 = 0`, and `max(0, 1e-6)^e = exp(e ln 1e-6)`
        /// (the same arithmetic as the general case, with `ln` of the floor computed once).
        /// `N` is a constant, so each loop is one register wide, without a remainder. With
        /// AVX-512, [`wide`] takes the whole blocks instead (the same bits), this the cells
        /// past them. Returns whether a raster value read was NaN or infinite.
        #[inline(always)]
        fn block<const N: usize, const F: bool>(
            t: &DrivingSpaceTerms,
            at: usize,
            d: &mut [f32; N],
        ) -> bool {
            let cells = at..at + N;
            let take = |a: &'_ [f32]| -> [f32; N] {
                a[cells.clone()].try_into().expect("a block of N cells")
            };
            let mut seen = false;
            *d = [0.0; N];
            if let Some(kb) = &t.k_b {
                let b = take(t.basic_dis);
                seen |= has_nonfinite(&b);
                if !all_zero(&b) {
                    for i in 0..N {
                        if b[i] != 0.0 {
                            d[i] = sigmoid1::<F>(kb.at(at + i)) * b[i];
                        }
                    }
                }
            }
            if let (Some(kn), Some(cn)) = (t.k_n, t.c_n) {
                let (kn, cn, noise_dis) = (take(kn), take(cn), take(t.noise_dis));
                seen |= has_nonfinite(&noise_dis);
                if all_zero(&noise_dis) {
                    let ln_floor = ln_tabled::<F>(DN_FLOOR);
                    for i in 0..N {
                        d[i] += noise_term::<F>(kn[i], cn[i], ln_floor);
                    }
                } else {
                    for i in 0..N {
                        let ln_dn = ln_tabled::<F>(noise_dis[i].max(DN_FLOOR));
                        d[i] += noise_term::<F>(kn[i], cn[i], ln_dn);
                    }
                }
            }
            seen
        }
        /// The cells of `dst`: blocks of 16 lanes, then the cells past the last whole block
        /// one by one. Returns whether a raster value read was NaN or infinite.
        #[inline(always)]
        fn body<const F: bool>(t: &DrivingSpaceTerms, start: usize, dst: &mut [f32]) -> bool {
            let (blocks, rest) = dst.as_chunks_mut::<LANES>();
            let tail = start + blocks.len() * LANES;
            let mut seen = false;
            for (i, d) in blocks.iter_mut().enumerate() {
                seen |= block::<LANES, F>(t, start + i * LANES, d);
            }
            for (j, d) in rest.iter_mut().enumerate() {
                seen |= block::<1, F>(t, tail + j, std::array::from_mut(d));
            }
            seen
        }
        #[cfg(target_arch = "x86_64")]
        {
            /// Blocks per group in [`wide`]: a group's noise terms are computed side by side
            /// ([`noise_term_lanes_n`]), so that their long dependency chains overlap (0.99 of
            /// the forward pass at both presets against one block at a time).
            const GROUP: usize = 4;
            /// [`wide`]'s work on the `G` blocks at offsets `at` (from `start`) into `out`:
            /// returns their lanes whose B-DIS or N-DIS value is not finite.
            #[target_feature(enable = "avx512f,avx512dq,avx512vl,fma")]
            #[inline]
            unsafe fn group<const G: usize>(
                t: &DrivingSpaceTerms,
                start: usize,
                at: [usize; G],
                out: [&mut [f32; LANES]; G],
            ) -> u16 {
                use std::arch::x86_64::*;
                let magnitude = _mm512_set1_epi32(0x7fff_ffff);
                let exponent = _mm512_set1_epi32(0x7f80_0000);
                // Lanes whose value has an all-ones exponent (NaN or infinity).
                let nonfinite =
                    |v: __m512i| _mm512_cmpeq_epi32_mask(_mm512_and_si512(v, exponent), exponent);
                let mut seen: u16 = 0;
                let mut acc = [_mm512_setzero_ps(); G];
                if let Some(kb) = &t.k_b {
                    for (a, &at) in acc.iter_mut().zip(&at) {
                        let db = &t.basic_dis[start + at..start + at + LANES];
                        let b = _mm512_loadu_si512(db.as_ptr().cast());
                        seen |= nonfinite(b);
                        if _mm512_test_epi32_mask(b, magnitude) != 0 {
                            let mut lanes = [0.0f32; LANES];
                            for (l, v) in lanes.iter_mut().enumerate() {
                                if db[l] != 0.0 {
                                    *v = sigmoid1::<true>(kb.at(start + at + l)) * db[l];
                                }
                            }
                            *a = _mm512_loadu_ps(lanes.as_ptr());
                        }
                    }
                }
                if let (Some(kn), Some(cn)) = (t.k_n, t.c_n) {
                    let dn = at.map(|at| {
                        let dn = t.noise_dis[start + at..start + at + LANES].as_ptr();
                        let raw = _mm512_loadu_si512(dn.cast());
                        seen |= nonfinite(raw);
                        // `None`: the block's N-DIS is all zero (the floor's logarithm).
                        (_mm512_test_epi32_mask(raw, magnitude) != 0).then_some(dn)
                    });
                    let terms = noise_term_lanes_n(
                        at.map(|at| kn[start + at..start + at + LANES].as_ptr()),
                        at.map(|at| cn[start + at..start + at + LANES].as_ptr()),
                        dn,
                    );
                    for (a, term) in acc.iter_mut().zip(terms) {
                        *a = _mm512_add_ps(*a, term);
                    }
                }
                for (o, a) in out.into_iter().zip(acc) {
                    _mm512_storeu_ps(o.as_mut_ptr(), a);
                }
                seen
            }
            /// [`body`] with the whole blocks in registers: each block's values are loaded
            /// from the maps once, with no copies of them on the stack, and its result stored
            /// once; the same operations in the same order (the B-DIS term into lanes, then
            /// the noise term added), so the same bits. Returns whether a raster value read
            /// was NaN or infinite.
            #[target_feature(enable = "avx512f,avx512dq,avx512vl,fma")]
            unsafe fn wide(t: &DrivingSpaceTerms, start: usize, dst: &mut [f32]) -> bool {
                let (blocks, rest) = dst.as_chunks_mut::<LANES>();
                let end = start + blocks.len() * LANES;
                let mut seen: u16 = 0;
                let (groups, left) = blocks.as_chunks_mut::<GROUP>();
                let first = groups.len() * GROUP * LANES;
                for (g, chunk) in groups.iter_mut().enumerate() {
                    let at = std::array::from_fn(|b| (GROUP * g + b) * LANES);
                    seen |= group(t, start, at, chunk.each_mut());
                }
                for (r, b) in left.iter_mut().enumerate() {
                    seen |= group(t, start, [first + r * LANES], [b]);
                }
                let mut seen = seen != 0;
                for (j, d) in rest.iter_mut().enumerate() {
                    seen |= block::<1, true>(t, end + j, std::array::from_mut(d));
                }
                seen
            }
            if crate::kernels::has_avx512() {
                // SAFETY: the CPU has the features `wide` was compiled for.
                return finite(unsafe { wide(self, start, dst) });
            }
        }
        #[cfg(target_arch = "x86_64")]
        {
            /// Cells per block at the AVX2 level (one register of 8 floats).
            const LANES8: usize = 8;
            /// [`group`] on 8-lane blocks with AVX2 and FMA: the same steps in the same
            /// order, so the same bits; returns a mask of the blocks' lanes whose B-DIS or
            /// N-DIS value is not finite.
            #[target_feature(enable = "avx2,fma")]
            #[inline]
            unsafe fn group8<const G: usize>(
                t: &DrivingSpaceTerms,
                start: usize,
                at: [usize; G],
                out: [&mut [f32; LANES8]; G],
            ) -> u32 {
                use std::arch::x86_64::*;
                let magnitude = _mm256_set1_epi32(0x7fff_ffff);
                let exponent = _mm256_set1_epi32(0x7f80_0000);
                // Lanes whose value has an all-ones exponent (NaN or infinity).
                let nonfinite = |v: __m256i| {
                    let e = _mm256_cmpeq_epi32(_mm256_and_si256(v, exponent), exponent);
                    _mm256_movemask_ps(_mm256_castsi256_ps(e)) as u32
                };
                let mut seen: u32 = 0;
                let mut acc = [_mm256_setzero_ps(); G];
                if let Some(kb) = &t.k_b {
                    for (a, &at) in acc.iter_mut().zip(&at) {
                        let db = &t.basic_dis[start + at..start + at + LANES8];
                        let b = _mm256_loadu_si256(db.as_ptr().cast());
                        seen |= nonfinite(b);
                        if _mm256_testz_si256(b, magnitude) == 0 {
                            let mut lanes = [0.0f32; LANES8];
                            for (l, v) in lanes.iter_mut().enumerate() {
                                if db[l] != 0.0 {
                                    *v = sigmoid1::<true>(kb.at(start + at + l)) * db[l];
                                }
                            }
                            *a = _mm256_loadu_ps(lanes.as_ptr());
                        }
                    }
                }
                if let (Some(kn), Some(cn)) = (t.k_n, t.c_n) {
                    let dn = at.map(|at| {
                        let dn = t.noise_dis[start + at..start + at + LANES8].as_ptr();
                        let raw = _mm256_loadu_si256(dn.cast());
                        seen |= nonfinite(raw);
                        // `None`: the block's N-DIS is all zero (the floor's logarithm).
                        (_mm256_testz_si256(raw, magnitude) == 0).then_some(dn)
                    });
                    let terms = noise_term_lanes8_n(
                        at.map(|at| kn[start + at..start + at + LANES8].as_ptr()),
                        at.map(|at| cn[start + at..start + at + LANES8].as_ptr()),
                        dn,
                    );
                    for (a, term) in acc.iter_mut().zip(terms) {
                        *a = _mm256_add_ps(*a, term);
                    }
                }
                for (o, a) in out.into_iter().zip(acc) {
                    _mm256_storeu_ps(o.as_mut_ptr(), a);
                }
                seen
            }
            /// [`body`] at the AVX2 level: whole 8-cell blocks in registers, four at a time,
            /// the cells past them one by one (the same bits). Returns whether a raster value
            /// read was NaN or infinite.
            #[target_feature(enable = "avx2,fma")]
            unsafe fn wide8(t: &DrivingSpaceTerms, start: usize, dst: &mut [f32]) -> bool {
                const GROUP8: usize = 4;
                let (blocks, rest) = dst.as_chunks_mut::<LANES8>();
                let end = start + blocks.len() * LANES8;
                let mut seen: u32 = 0;
                let (groups, left) = blocks.as_chunks_mut::<GROUP8>();
                let first = groups.len() * GROUP8 * LANES8;
                for (g, chunk) in groups.iter_mut().enumerate() {
                    let at = std::array::from_fn(|b| (GROUP8 * g + b) * LANES8);
                    seen |= group8(t, start, at, chunk.each_mut());
                }
                for (r, b) in left.iter_mut().enumerate() {
                    seen |= group8(t, start, [first + r * LANES8], [b]);
                }
                let mut seen = seen != 0;
                for (j, d) in rest.iter_mut().enumerate() {
                    seen |= block::<1, true>(t, end + j, std::array::from_mut(d));
                }
                seen
            }
            if crate::kernels::isa::level() >= crate::kernels::Isa::Avx2 {
                // SAFETY: the CPU has the features `wide8` was compiled for.
                return finite(unsafe { wide8(self, start, dst) });
            }
        }
        finite(if fused() {
            body::<true>(self, start, dst)
        } else {
            body::<false>(self, start, dst)
        })
    }
}

/// Eq. 14's noise term of one cell, `σ(k) max(DN, 1e-6)^softplus(c)` with `ln_dn = ln
/// max(DN, 1e-6)`, as `e^(ln_dn · sp) / (1 + e^(-k))`: `sp = ln(1 + e^c)` (`c` above torch's
/// threshold 20) from `u = 1 + e^c` as `ln u + (e^c - (u - 1))` (the rounding of `u`
/// corrected; the correction's `/ u` is left out, as it matters only where `u` is near 1),
/// with [`exp_in_range`] and [`ln_tabled`]: three exponentials, one logarithm and one
/// division, where the textbook form (a sigmoid, a stable softplus and the power) takes two
/// divisions and the longer [`crate::kernels::activation::exp`] and `ln`. The arguments are
/// clamped to `exp_in_range`'s range: `e^c` at `c < -87` is `e^-87` instead of a
/// subnormal (1e-38 off), the power at an exponent below -87 is `e^-87` (1.6e-38 off), and
/// `e^-k` is capped at `e^88` (`σ(k)` below 6e-39 off). [`noise_term_lanes_n`] gives the same
/// bits on 16 cells; the test bounds the error against an f64 evaluation.
#[inline(always)]
fn noise_term<const F: bool>(k: f32, c: f32, ln_dn: f32) -> f32 {
    // `x.max(-87)` with NaN passing through, as `_mm512_max_ps(-87, x)`.
    let floor = |x: f32| if x < -87.0 { -87.0 } else { x };
    let a = exp_in_range::<F>(floor(c).min(20.0));
    let u = 1.0 + a;
    let sp = ln_tabled::<F>(u) + (a - (u - 1.0));
    let sp = if c > 20.0 { c } else { sp };
    let power = exp_in_range::<F>(floor(sp * ln_dn));
    let neg_k = -k;
    let e_neg_k = exp_in_range::<F>(if neg_k > 88.0 { 88.0 } else { floor(neg_k) });
    power / (1.0 + e_neg_k)
}

/// [`noise_term`] on `N` blocks of 16 cells, block `b` with `DN` all zero when `dn[b]` is
/// `None` (the same bits); each step is taken on all the blocks before the next
/// ([`crate::kernels::activation::lanes::exp_in_range_n`]), so that their long dependency
/// chains overlap.
///
/// # Safety
/// AVX-512F must be available; the pointers must each hold 16 floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn noise_term_lanes_n<const N: usize>(
    kn: [*const f32; N],
    cn: [*const f32; N],
    dn: [Option<*const f32>; N],
) -> [std::arch::x86_64::__m512; N] {
    use crate::kernels::activation::lanes::{exp_in_range_n, ln_tabled_n};
    use std::arch::x86_64::*;
    use std::array::from_fn;
    let k = _mm512_set1_ps;
    let one = k(1.0);
    let ln_dn: [__m512; N] = if dn.iter().all(Option::is_none) {
        [k(ln_tabled::<true>(DN_FLOOR)); N]
    } else {
        // A block with `DN` all zero takes the floor's logarithm by the same function.
        ln_tabled_n(from_fn(|i| match dn[i] {
            None => k(DN_FLOOR),
            Some(dn) => _mm512_max_ps(_mm512_loadu_ps(dn), k(DN_FLOOR)),
        }))
    };
    // max / min return their second operand where either is NaN: NaN passes through.
    let floor = |x: __m512| _mm512_max_ps(k(-87.0), x);
    let c: [__m512; N] = from_fn(|i| _mm512_loadu_ps(cn[i]));
    let a: [__m512; N] = exp_in_range_n(from_fn(|i| _mm512_min_ps(k(20.0), floor(c[i]))));
    let u: [__m512; N] = from_fn(|i| _mm512_add_ps(one, a[i]));
    let ln_u: [__m512; N] = ln_tabled_n(u);
    let sp: [__m512; N] = from_fn(|i| {
        let sp = _mm512_add_ps(ln_u[i], _mm512_sub_ps(a[i], _mm512_sub_ps(u[i], one)));
        let above = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(c[i], k(20.0));
        _mm512_mask_blend_ps(above, sp, c[i])
    });
    let power: [__m512; N] = exp_in_range_n(from_fn(|i| floor(_mm512_mul_ps(sp[i], ln_dn[i]))));
    let e_neg_k: [__m512; N] = exp_in_range_n(from_fn(|i| {
        let neg_k = _mm512_castsi512_ps(_mm512_xor_si512(
            _mm512_castps_si512(_mm512_loadu_ps(kn[i])),
            _mm512_set1_epi32(i32::MIN),
        ));
        _mm512_min_ps(k(88.0), floor(neg_k))
    }));
    from_fn(|i| _mm512_div_ps(power[i], _mm512_add_ps(one, e_neg_k[i])))
}

/// [`noise_term`] on `N` blocks of 8 cells with AVX2 and FMA, step by step as
/// [`noise_term_lanes_n`] (the same bits).
///
/// # Safety
/// AVX2 and FMA must be available; the pointers must each hold 8 floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn noise_term_lanes8_n<const N: usize>(
    kn: [*const f32; N],
    cn: [*const f32; N],
    dn: [Option<*const f32>; N],
) -> [std::arch::x86_64::__m256; N] {
    use crate::kernels::activation::lanes8::{exp_in_range_n, ln_tabled_n};
    use std::arch::x86_64::*;
    use std::array::from_fn;
    let k = _mm256_set1_ps;
    let one = k(1.0);
    let ln_dn: [__m256; N] = if dn.iter().all(Option::is_none) {
        [k(ln_tabled::<true>(DN_FLOOR)); N]
    } else {
        ln_tabled_n(from_fn(|i| match dn[i] {
            None => k(DN_FLOOR),
            Some(dn) => _mm256_max_ps(_mm256_loadu_ps(dn), k(DN_FLOOR)),
        }))
    };
    // max / min return their second operand where either is NaN: NaN passes through.
    let floor = |x: __m256| _mm256_max_ps(k(-87.0), x);
    let c: [__m256; N] = from_fn(|i| _mm256_loadu_ps(cn[i]));
    let a: [__m256; N] = exp_in_range_n(from_fn(|i| _mm256_min_ps(k(20.0), floor(c[i]))));
    let u: [__m256; N] = from_fn(|i| _mm256_add_ps(one, a[i]));
    let ln_u: [__m256; N] = ln_tabled_n(u);
    let sp: [__m256; N] = from_fn(|i| {
        let sp = _mm256_add_ps(ln_u[i], _mm256_sub_ps(a[i], _mm256_sub_ps(u[i], one)));
        let above = _mm256_cmp_ps::<_CMP_GT_OQ>(c[i], k(20.0));
        _mm256_blendv_ps(sp, c[i], above)
    });
    let power: [__m256; N] = exp_in_range_n(from_fn(|i| floor(_mm256_mul_ps(sp[i], ln_dn[i]))));
    let e_neg_k: [__m256; N] = exp_in_range_n(from_fn(|i| {
        let neg_k = _mm256_xor_ps(_mm256_loadu_ps(kn[i]), k(-0.0));
        _mm256_min_ps(k(88.0), floor(neg_k))
    }));
    from_fn(|i| _mm256_div_ps(power[i], _mm256_add_ps(one, e_neg_k[i])))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`noise_term`] against `σ(k) max(DN, 1e-6)^softplus(c)` in f64 over the K-nets' range
    /// and past torch's softplus threshold, `DN` from the floor to 1: within `2e-7 (4 +
    /// |ln_dn sp|)` relative (the float rounding of the exponent `ln_dn sp` alone is worth
    /// `6e-8 |ln_dn sp|`) or 1e-37 absolute (the clamped tails).
    #[test]
    fn noise_term_is_accurate() {
        let mut worst = 0.0f64;
        for i in 0..400 {
            let k = -30.0 + i as f32 * 0.15;
            for j in 0..400 {
                let c = -40.0 + j as f32 * 0.17;
                for dn in [0.0f32, 1e-9, 1e-6, 3e-4, 0.02, 0.3, 0.77, 1.0] {
                    let ln_dn = ln_tabled::<true>(dn.max(DN_FLOOR));
                    let got = noise_term::<true>(k, c, ln_dn) as f64;
                    let ln_dn = ln_tabled::<false>(dn.max(DN_FLOOR));
                    let plain = noise_term::<false>(k, c, ln_dn) as f64;
                    let (k, c, dnf) = (k as f64, c as f64, (dn as f64).max(DN_FLOOR as f64));
                    let sp = if c > 20.0 { c } else { c.exp().ln_1p() };
                    let want = dnf.powf(sp) / (1.0 + (-k).exp());
                    let scale = 2e-7 * (4.0 + (dnf.ln() * sp).abs());
                    let err = (got - want).abs().max((plain - want).abs());
                    if err > 1e-37 {
                        worst = worst.max(err / (want * scale));
                    }
                }
            }
        }
        assert!(worst <= 1.0, "worst error {worst} of the bound");
    }

    /// Eq. 14's pass on rows whose width is not a multiple of the block (the cells past the
    /// last whole block take the one-cell path) or of the group of four blocks (the blocks
    /// past the last group go one by one), against the formula cell by cell
    /// ([`noise_term`]): the same arithmetic, so the same bits.
    #[test]
    fn eq14_rows_of_any_width_match_the_formula() {
        for w in [1, 15, 16, 17, 37, 64, 100, 128] {
            let cells = 3 * w;
            let kn: Vec<f32> = (0..cells).map(|i| (i as f32 * 0.37).sin() * 6.0).collect();
            let cn: Vec<f32> = (0..cells).map(|i| (i as f32 * 0.11).cos() * 4.0).collect();
            // Zero blocks, mixed blocks and a value below the floor.
            let dn: Vec<f32> = (0..cells)
                .map(|i| match i % 40 {
                    0..=19 => 0.0,
                    20 => 1e-9,
                    k => k as f32 / 40.0,
                })
                .collect();
            let basic = vec![0.0f32; cells];
            let terms = DrivingSpaceTerms {
                k_b: None,
                basic_dis: &basic,
                k_n: Some(&kn),
                c_n: Some(&cn),
                noise_dis: &dn,
            };
            for row in 0..3 {
                let mut dst = vec![f32::NAN; w];
                terms.eval(row * w, &mut dst).expect("finite rasters");
                for (x, &got) in dst.iter().enumerate() {
                    let i = row * w + x;
                    let want = if fused() {
                        noise_term::<true>(kn[i], cn[i], ln_tabled::<true>(dn[i].max(DN_FLOOR)))
                    } else {
                        noise_term::<false>(kn[i], cn[i], ln_tabled::<false>(dn[i].max(DN_FLOOR)))
                    };
                    assert_eq!(got.to_bits(), want.to_bits(), "w {w} row {row} cell {x}");
                }
            }
        }
    }

    /// A NaN or an infinity in either raster, in a whole block or in the cells past the
    /// blocks, makes the pass an error; finite rasters do not.
    #[test]
    fn eq14_pass_reports_nonfinite_rasters() {
        let w = 37;
        let kn = vec![0.5f32; w];
        let cn = vec![-0.5f32; w];
        let kb_last = ConvTranspose2d::new(
            "k_b.last",
            ndarray::Array4::from_elem((1, 1, 1, 1), 0.5),
            None,
            1,
            0,
        )
        .expect("a 1x1 transposed convolution");
        let hidden = vec![0.0f32; w];
        let eval = |basic: &[f32], noise: &[f32]| {
            let terms = DrivingSpaceTerms {
                k_b: Some(BasicWeight {
                    last: &kb_last,
                    hidden: &hidden,
                    hh: 1,
                    hw: w,
                    h: 1,
                    w,
                }),
                basic_dis: basic,
                k_n: Some(&kn),
                c_n: Some(&cn),
                noise_dis: noise,
            };
            terms.eval(0, &mut vec![0.0f32; w])
        };
        let (basic, noise) = (vec![1.0f32; w], vec![0.25f32; w]);
        eval(&basic, &noise).expect("finite rasters");
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for at in [0, 20, 36] {
                let (mut b, mut n) = (basic.clone(), noise.clone());
                b[at] = bad;
                n[at] = bad;
                for (b, n) in [(&b, &noise), (&basic, &n)] {
                    let err = eval(b, n).expect_err("a value that is not finite");
                    assert!(err.to_string().contains("NaN or infinity"), "{err}");
                }
            }
        }
    }
}
