//! Elementwise activations, in place on slices, with PyTorch's semantics: `relu`, `sigmoid`
//! (`1 / (1 + exp(-x))`) and `softplus` (beta 1, threshold 20: `x` above 20, else
//! `ln(1 + exp(x))`). Long slices are split into fixed chunks over rayon.
//!
//! `exp` and `ln` are branch-free Cephes-style polynomials (within 2 ulp of libm over the
//! ranges used here) so that the loops vectorise; they run inside the `target_feature` frame
//! of the kernels' level ([`crate::kernels::wide`]: AVX-512 or AVX2 with FMA). Each takes a
//! `const F: bool`: with `F` its multiply-adds are fused (`mul_add`, one instruction inside
//! such a frame, and in the baseline of targets with FMA such as aarch64), without it they
//! are a multiply and an add, for the portable level on x86-64, where `mul_add` would be a
//! call to `fmaf` per operation. [`fused`] says which the running level takes; the AVX2 and
//! AVX-512 levels give the same bits, the portable level on x86-64 rounds the multiply-adds
//! twice (within the parity tests' tolerances).

use rayon::prelude::*;

/// Elements per rayon task; shorter slices run on the calling thread.
pub(crate) const CHUNK: usize = 1 << 15;

/// Whether the math functions run fused at the kernels' level ([`isa::level`]): at AVX2 and
/// AVX-512, and at the portable level where the build's target has FMA in its baseline.
///
/// [`isa::level`]: crate::kernels::isa::level
#[inline]
pub(crate) fn fused() -> bool {
    cfg!(any(target_arch = "aarch64", target_feature = "fma"))
        || crate::kernels::isa::level() >= crate::kernels::Isa::Avx2
}

/// 1.5 * 2^23: `(x + SHIFTER) - SHIFTER` is `x` rounded to the nearest integer (ties to
/// even) for `|x| < 2^22`.
const SHIFTER: f32 = 12_582_912.0;

/// `x.round_ties_even()` for `|x| < 2^22`; without `F` (the portable level on x86-64, whose
/// baseline has no rounding instruction) by [`SHIFTER`] rather than a call to `rintf`, the
/// same value.
#[inline(always)]
fn round_ties_even<const F: bool>(x: f32) -> f32 {
    if F {
        x.round_ties_even()
    } else {
        (x + SHIFTER) - SHIFTER
    }
}

/// `x.floor()` for `|x| < 2^22`, as [`round_ties_even`] (the same value).
#[inline(always)]
fn floor<const F: bool>(x: f32) -> f32 {
    if F {
        x.floor()
    } else {
        let r = round_ties_even::<F>(x);
        if r > x {
            r - 1.0
        } else {
            r
        }
    }
}

/// `a * b + c`: fused (one rounding) with `F`, else a multiply and an add.
#[inline(always)]
pub(crate) fn madd<const F: bool>(a: f32, b: f32, c: f32) -> f32 {
    if F {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// `e^x`: `x = n ln 2 + r`, `|r| <= ln 2 / 2`, degree-6 polynomial in `r`, times `2^n`.
/// 0 below -87 (as the true value rounds to a denormal or 0), clamped at 88 above.
#[inline(always)]
pub(crate) fn exp<const F: bool>(x: f32) -> f32 {
    let underflow = x < -87.0;
    let x = x.clamp(-87.0, 88.0);
    let n = floor::<F>(madd::<F>(x, LOG2E, 0.5));
    let r = madd::<F>(n, -LN2_HI, x);
    let r = madd::<F>(n, -LN2_LO, r);
    let mut p = 1.987_569_1e-4f32;
    p = madd::<F>(p, r, 1.398_199_9e-3);
    p = madd::<F>(p, r, 8.333_452e-3);
    p = madd::<F>(p, r, 4.166_579_6e-2);
    p = madd::<F>(p, r, 1.666_666_5e-1);
    p = madd::<F>(p, r, 0.5);
    let y = madd::<F>(p, r * r, r) + 1.0;
    // 2^n from the bits of 1.5 * 2^23 + n (exact for |n| < 2^22): the same integer as
    // `n as i32`, without the saturating conversion that keeps LLVM from vectorising.
    let n_int = (n + SHIFTER).to_bits().wrapping_sub(SHIFTER.to_bits());
    let y = y * f32::from_bits(n_int.wrapping_add(127) << 23);
    if underflow {
        0.0
    } else {
        y
    }
}

/// Mantissa intervals of [`ln_tabled`]: `[1 + j/32, 1 + (j+1)/32)`.
const LN_TABLE: usize = 32;

/// `1 / c_j` rounded to f32, `c_j = 1 + (j + 1/2) / 32` the centre of interval `j`.
const LN_INV: [f32; LN_TABLE] = {
    let mut t = [0.0f32; LN_TABLE];
    let mut j = 0;
    while j < LN_TABLE {
        t[j] = (1.0 / (1.0 + (j as f64 + 0.5) / 32.0)) as f32;
        j += 1;
    }
    t
};

/// `c_j = 1 + (j + 1/2) / 32`, exact in f32.
const LN_CENTRE: [f32; LN_TABLE] = {
    let mut t = [0.0f32; LN_TABLE];
    let mut j = 0;
    while j < LN_TABLE {
        t[j] = (1.0 + (j as f64 + 0.5) / 32.0) as f32;
        j += 1;
    }
    t
};

/// `c_j LN_INV[j] - 1` (exact in f64, then rounded): how far the rounded reciprocal is from
/// `1 / c_j`, for [`ln_tabled`] without FMA.
const LN_DELTA: [f32; LN_TABLE] = {
    let mut t = [0.0f32; LN_TABLE];
    let mut j = 0;
    while j < LN_TABLE {
        t[j] = (LN_CENTRE[j] as f64 * LN_INV[j] as f64 - 1.0) as f32;
        j += 1;
    }
    t
};

/// `-ln(LN_INV[j])` (of the rounded reciprocal, so that `ln m = ln(m LN_INV[j]) + LN_C[j]`
/// holds exactly), rounded to f32.
const LN_C: [f32; LN_TABLE] = [
    0.015504186,
    0.04580956,
    0.0752234,
    0.10379681,
    0.13157636,
    0.15860501,
    0.18492234,
    0.21056475,
    0.23556606,
    0.25995755,
    0.28376815,
    0.30702505,
    0.32975328,
    0.3519764,
    0.3737164,
    0.39499375,
    0.41582793,
    0.43623677,
    0.45623744,
    0.4758459,
    0.49507722,
    0.51394576,
    0.53246486,
    0.5506471,
    0.56850475,
    0.5860491,
    0.6032908,
    0.62024033,
    0.6369075,
    0.6533013,
    0.6694306,
    0.685304,
];

/// `e^x` for `x` in `[-87, 88]` (the caller clamps; the result is then normal): `x = n ln 2
/// + r` with `n` the nearest integer to `x log2 e`, `|r| <= ln 2 / 2`, a degree-6
/// polynomial in `r` (relative error 1.7e-8 before rounding), times `2^n`. Fewer operations
/// than [`exp`] (no clamp, no underflow test, a shorter polynomial); within 2 ulp of libm
/// (test). Its 16-lane copy [`lanes::exp_in_range_n`] gives the same bits.
#[inline(always)]
pub(crate) fn exp_in_range<const F: bool>(x: f32) -> f32 {
    let n = round_ties_even::<F>(x * LOG2E);
    let r = madd::<F>(n, -LN2_HI, x);
    let r = madd::<F>(n, -LN2_LO, r);
    let mut p = EXP6[0];
    for &c in &EXP6[1..] {
        p = madd::<F>(p, r, c);
    }
    // 2^n from its bits: n is in [-126, 127] for x in [-87, 88].
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// The coefficients of [`exp_in_range`]'s polynomial, highest degree first.
const EXP6: [f32; 7] = [
    1.385_929_1e-3,
    8.374_764e-3,
    4.166_772_6e-2,
    1.666_642_1e-1,
    0.499_999_94,
    1.0,
    1.0,
];

/// `ln x` for positive normal `x`: `x = m 2^e` with `m` in `[1, 2)`; `m` in the interval
/// `j` of [`LN_INV`] (the mantissa's top five bits), `r = m / c_j - 1` (`|r| < 1/64`, one
/// fused multiply-add), `ln m = ln(1 + r) + ln c_j`, `ln(1 + r)` to degree 4 (truncation
/// error below 2e-10). Fewer operations than a general `ln` (two table lookups in place of a
/// degree-9 polynomial and the mantissa's fold at `sqrt 2`); within 4e-8 absolute where
/// `|ln x| <= 1/2`, 2 ulp elsewhere (test). Its 16-lane copy [`lanes::ln_tabled_n`] gives the same bits.
#[inline(always)]
pub(crate) fn ln_tabled<const F: bool>(x: f32) -> f32 {
    let bits = x.to_bits();
    let e = (((bits >> 23) & 0xff) as i32 - 127) as f32;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let j = ((bits >> 18) & 31) as usize;
    let r = if F {
        madd::<F>(m, LN_INV[j], -1.0)
    } else {
        // Without FMA, `m LN_INV[j]` rounded would cost up to 6e-8 in `r`: the same `r`
        // from the exact `m - c_j`, a product of relative rounding error, and the constant
        // `c_j LN_INV[j] - 1`.
        madd::<F>(m - LN_CENTRE[j], LN_INV[j], LN_DELTA[j])
    };
    let mut q = -0.25f32;
    q = madd::<F>(q, r, 1.0 / 3.0);
    q = madd::<F>(q, r, -0.5);
    q = madd::<F>(q, r, 1.0);
    let poly = madd::<F>(e, LN2_LO, q * r);
    madd::<F>(e, LN2_HI, LN_C[j]) + poly
}

#[inline(always)]
pub(crate) fn sigmoid1<const F: bool>(v: f32) -> f32 {
    1.0 / (1.0 + exp::<F>(-v))
}

#[inline(always)]
fn relu1(v: f32) -> f32 {
    if v < 0.0 {
        0.0
    } else {
        v
    }
}

/// Runs `f` on fixed chunks of `x` (over rayon when long).
fn apply(x: &mut [f32], f: fn(&mut [f32])) {
    if x.len() <= CHUNK {
        f(x);
    } else {
        x.par_chunks_mut(CHUNK).for_each(f);
    }
}

fn relu_slice(x: &mut [f32]) {
    crate::kernels::wide(|| x.iter_mut().for_each(|v| *v = relu1(*v)));
}

/// `sigmoid1` over a slice: 16 lanes at a time through [`lanes::sigmoid`] on AVX-512 (the
/// same bits), the rest one by one.
fn sigmoid_slice(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::kernels::has_avx512() {
        #[target_feature(enable = "avx512f")]
        unsafe fn wide(x: &mut [f32]) {
            use std::arch::x86_64::*;
            let (blocks, rest) = x.as_chunks_mut::<16>();
            for b in blocks {
                let v = _mm512_loadu_ps(b.as_ptr());
                _mm512_storeu_ps(b.as_mut_ptr(), lanes::sigmoid(v));
            }
            rest.iter_mut().for_each(|v| *v = sigmoid1::<true>(*v));
        }
        // SAFETY: the CPU has AVX-512F.
        return unsafe { wide(x) };
    }
    if fused() {
        crate::kernels::wide(|| x.iter_mut().for_each(|v| *v = sigmoid1::<true>(*v)));
    } else {
        x.iter_mut().for_each(|v| *v = sigmoid1::<false>(*v));
    }
}

/// `dst[i] = sigmoid(src[i])` (the bits of [`sigmoid`]), every element of `dst` written;
/// on the calling thread, for a caller that is one task of a parallel loop.
///
/// # Panics
/// If the lengths differ.
pub fn sigmoid_into(src: &[f32], dst: &mut [std::mem::MaybeUninit<f32>]) {
    assert_eq!(
        src.len(),
        dst.len(),
        "sigmoid_into: source and destination lengths"
    );
    #[cfg(target_arch = "x86_64")]
    if crate::kernels::has_avx512() {
        #[target_feature(enable = "avx512f")]
        unsafe fn wide(src: &[f32], dst: &mut [std::mem::MaybeUninit<f32>]) {
            use std::arch::x86_64::*;
            let whole = src.len() / 16 * 16;
            for i in (0..whole).step_by(16) {
                let v = _mm512_loadu_ps(src.as_ptr().add(i));
                _mm512_storeu_ps(dst.as_mut_ptr().add(i).cast(), lanes::sigmoid(v));
            }
            for (d, &v) in dst[whole..].iter_mut().zip(&src[whole..]) {
                d.write(sigmoid1::<true>(v));
            }
        }
        // SAFETY: the CPU has AVX-512F; the lengths are equal.
        return unsafe { wide(src, dst) };
    }
    if fused() {
        crate::kernels::wide(|| {
            for (d, &v) in dst.iter_mut().zip(src) {
                d.write(sigmoid1::<true>(v));
            }
        });
    } else {
        for (d, &v) in dst.iter_mut().zip(src) {
            d.write(sigmoid1::<false>(v));
        }
    }
}

/// `max(x, 0)`; NaN stays NaN, as in torch.
pub fn relu(x: &mut [f32]) {
    apply(x, relu_slice);
}

/// `1 / (1 + exp(-x))`.
pub fn sigmoid(x: &mut [f32]) {
    apply(x, sigmoid_slice);
}

/// AVX-512 copies of [`exp`], [`sigmoid1`], [`exp_in_range`] and [`ln_tabled`] on 16 lanes,
/// for loops the compiler does not vectorise as well (the sigmoid over maps, Eq. 14's pass):
/// the same operations in the same order, so the same bits. Only the exponent moves differ,
/// and they are exact: `2^n` is applied by `scalef` instead of built from bits, and
/// `ln_tabled`'s exponent and mantissa come from `getexp` / `getmant` instead of masks and
/// shifts (for the positive normal inputs it takes). Checked against the scalar functions bit
/// for bit.
#[cfg(target_arch = "x86_64")]
pub(crate) mod lanes {
    use std::arch::x86_64::*;

    use super::{LN2_HI, LN2_LO, LOG2E};

    /// [`super::exp`] of 16 lanes.
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) unsafe fn exp(x: __m512) -> __m512 {
        let k = _mm512_set1_ps;
        let kept = _mm512_cmp_ps_mask::<_CMP_NLT_UQ>(x, k(-87.0));
        // The clamp with NaN passing through (the second operand of max / min wins on NaN).
        let x = _mm512_min_ps(k(88.0), _mm512_max_ps(k(-87.0), x));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(
            _mm512_fmadd_ps(x, k(LOG2E), k(0.5)),
        );
        let r = _mm512_fmadd_ps(n, k(-LN2_HI), x);
        let r = _mm512_fmadd_ps(n, k(-LN2_LO), r);
        let mut p = k(1.987_569_1e-4);
        p = _mm512_fmadd_ps(p, r, k(1.398_199_9e-3));
        p = _mm512_fmadd_ps(p, r, k(8.333_452e-3));
        p = _mm512_fmadd_ps(p, r, k(4.166_579_6e-2));
        p = _mm512_fmadd_ps(p, r, k(1.666_666_5e-1));
        p = _mm512_fmadd_ps(p, r, k(0.5));
        let y = _mm512_add_ps(_mm512_fmadd_ps(p, _mm512_mul_ps(r, r), r), k(1.0));
        _mm512_maskz_scalef_ps(kept, y, n)
    }

    /// [`super::exp_in_range`] of `N` registers of 16 lanes (`x` in `[-87, 88]`), each step
    /// taken on all of them before the next, so that their dependency chains run side by
    /// side (the same operations on each lane).
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) unsafe fn exp_in_range_n<const N: usize>(x: [__m512; N]) -> [__m512; N] {
        use super::EXP6;
        use std::array::from_fn;
        let k = _mm512_set1_ps;
        let n: [__m512; N] = from_fn(|i| {
            _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                _mm512_mul_ps(x[i], k(LOG2E)),
            )
        });
        let r: [__m512; N] = from_fn(|i| _mm512_fmadd_ps(n[i], k(-LN2_HI), x[i]));
        let r: [__m512; N] = from_fn(|i| _mm512_fmadd_ps(n[i], k(-LN2_LO), r[i]));
        let mut p = [k(EXP6[0]); N];
        for &c in &EXP6[1..] {
            p = from_fn(|i| _mm512_fmadd_ps(p[i], r[i], k(c)));
        }
        from_fn(|i| _mm512_scalef_ps(p[i], n[i]))
    }

    /// [`super::ln_tabled`] of `N` registers of 16 positive normal lanes, step by step as
    /// [`exp_in_range_n`].
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) unsafe fn ln_tabled_n<const N: usize>(x: [__m512; N]) -> [__m512; N] {
        use super::{LN_C, LN_INV};
        use std::array::from_fn;
        let k = _mm512_set1_ps;
        let e: [__m512; N] = from_fn(|i| _mm512_getexp_ps(x[i]));
        let m: [__m512; N] =
            from_fn(|i| _mm512_getmant_ps::<_MM_MANT_NORM_1_2, _MM_MANT_SIGN_SRC>(x[i]));
        // The mantissa's top five bits; the lookups read the low five bits of each lane.
        let j: [__m512i; N] = from_fn(|i| _mm512_srli_epi32::<18>(_mm512_castps_si512(x[i])));
        let table = |t: &[f32; 32], j: __m512i| {
            let (lo, hi) = (
                _mm512_loadu_ps(t.as_ptr()),
                _mm512_loadu_ps(t.as_ptr().add(16)),
            );
            _mm512_permutex2var_ps(lo, j, hi)
        };
        let r: [__m512; N] = from_fn(|i| _mm512_fmadd_ps(m[i], table(&LN_INV, j[i]), k(-1.0)));
        let mut q = [k(-0.25); N];
        for c in [1.0 / 3.0, -0.5, 1.0] {
            q = from_fn(|i| _mm512_fmadd_ps(q[i], r[i], k(c)));
        }
        let poly: [__m512; N] =
            from_fn(|i| _mm512_fmadd_ps(e[i], k(LN2_LO), _mm512_mul_ps(q[i], r[i])));
        from_fn(|i| {
            _mm512_add_ps(
                _mm512_fmadd_ps(e[i], k(LN2_HI), table(&LN_C, j[i])),
                poly[i],
            )
        })
    }

    /// [`super::sigmoid1`] of 16 lanes.
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) unsafe fn sigmoid(v: __m512) -> __m512 {
        let one = _mm512_set1_ps(1.0);
        let minus_v = _mm512_castsi512_ps(_mm512_xor_si512(
            _mm512_castps_si512(v),
            _mm512_set1_epi32(i32::MIN),
        ));
        _mm512_div_ps(one, _mm512_add_ps(one, exp(minus_v)))
    }
}

/// AVX2 + FMA copies of [`exp_in_range`] and [`ln_tabled`] on 8 lanes, for Eq. 14's pass at
/// the AVX2 level: the same operations in the same order as the scalar functions, so the same
/// bits (checked bit for bit). The table lookups are permutes of the table held in four
/// registers (`lookup32` below), not gathers; `2^n` is built from bits as in the scalar code.
#[cfg(target_arch = "x86_64")]
pub(crate) mod lanes8 {
    use std::arch::x86_64::*;
    use std::array::from_fn;

    use super::{EXP6, LN2_HI, LN2_LO, LN_C, LN_INV, LOG2E};

    /// [`super::exp_in_range`] of `N` registers of 8 lanes (`x` in `[-87, 88]`), each step
    /// taken on all of them before the next, so that their dependency chains overlap.
    ///
    /// # Safety
    /// AVX2 and FMA must be available.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) unsafe fn exp_in_range_n<const N: usize>(x: [__m256; N]) -> [__m256; N] {
        let k = _mm256_set1_ps;
        let n: [__m256; N] = from_fn(|i| {
            _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
                x[i],
                k(LOG2E),
            ))
        });
        let r: [__m256; N] = from_fn(|i| _mm256_fmadd_ps(n[i], k(-LN2_HI), x[i]));
        let r: [__m256; N] = from_fn(|i| _mm256_fmadd_ps(n[i], k(-LN2_LO), r[i]));
        let mut p = [k(EXP6[0]); N];
        for &c in &EXP6[1..] {
            p = from_fn(|i| _mm256_fmadd_ps(p[i], r[i], k(c)));
        }
        from_fn(|i| {
            let bits = _mm256_slli_epi32::<23>(_mm256_add_epi32(
                _mm256_cvtps_epi32(n[i]),
                _mm256_set1_epi32(127),
            ));
            _mm256_mul_ps(p[i], _mm256_castsi256_ps(bits))
        })
    }

    /// [`super::ln_tabled`] of `N` registers of 8 positive normal lanes, step by step as
    /// [`exp_in_range_n`].
    ///
    /// # Safety
    /// AVX2 and FMA must be available.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) unsafe fn ln_tabled_n<const N: usize>(x: [__m256; N]) -> [__m256; N] {
        let k = _mm256_set1_ps;
        let bits: [__m256i; N] = from_fn(|i| _mm256_castps_si256(x[i]));
        let e: [__m256; N] = from_fn(|i| {
            let biased =
                _mm256_and_si256(_mm256_srli_epi32::<23>(bits[i]), _mm256_set1_epi32(0xff));
            _mm256_cvtepi32_ps(_mm256_sub_epi32(biased, _mm256_set1_epi32(127)))
        });
        let m: [__m256; N] = from_fn(|i| {
            _mm256_castsi256_ps(_mm256_or_si256(
                _mm256_and_si256(bits[i], _mm256_set1_epi32(0x007f_ffff)),
                _mm256_set1_epi32(0x3f80_0000),
            ))
        });
        // The mantissa's top five bits index the tables.
        let j: [__m256i; N] =
            from_fn(|i| _mm256_and_si256(_mm256_srli_epi32::<18>(bits[i]), _mm256_set1_epi32(31)));
        let r: [__m256; N] = from_fn(|i| _mm256_fmadd_ps(m[i], lookup32(&LN_INV, j[i]), k(-1.0)));
        let mut q = [k(-0.25); N];
        for c in [1.0 / 3.0, -0.5, 1.0] {
            q = from_fn(|i| _mm256_fmadd_ps(q[i], r[i], k(c)));
        }
        let poly: [__m256; N] =
            from_fn(|i| _mm256_fmadd_ps(e[i], k(LN2_LO), _mm256_mul_ps(q[i], r[i])));
        from_fn(|i| {
            let c = lookup32(&LN_C, j[i]);
            _mm256_add_ps(_mm256_fmadd_ps(e[i], k(LN2_HI), c), poly[i])
        })
    }

    /// `t[j]` in each lane (`j` in `0..32`): the table as four registers of 8, each permuted by
    /// `j`'s low three bits (`vpermps`), then blended by bit 3 and bit 4 (moved to the sign
    /// bit). Exact, like a gather, in a handful of single-cycle instructions, where AMD's
    /// cores run an 8-lane gather as a long microcoded sequence.
    ///
    /// # Safety
    /// AVX2 must be available.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn lookup32(t: &[f32; 32], j: __m256i) -> __m256 {
        let part = |o: usize| _mm256_permutevar8x32_ps(_mm256_loadu_ps(t.as_ptr().add(o)), j);
        let bit3 = _mm256_castsi256_ps(_mm256_slli_epi32::<28>(j));
        let bit4 = _mm256_castsi256_ps(_mm256_slli_epi32::<27>(j));
        let low = _mm256_blendv_ps(part(0), part(8), bit3);
        let high = _mm256_blendv_ps(part(16), part(24), bit3);
        _mm256_blendv_ps(low, high, bit4)
    }
}

/// NEON copies of [`exp_in_range`] and [`ln_tabled`] on 4 lanes, for Eq. 14's pass on
/// aarch64 (where NEON and FMA are in the baseline, so [`fused`] holds): the same operations
/// in the same order as the scalar functions, so the same bits (checked bit for bit). The
/// table lookups read each lane's entry (NEON has no gather); `2^n` is built from bits as in
/// the scalar code.
#[cfg(target_arch = "aarch64")]
pub(crate) mod lanes4 {
    use std::arch::aarch64::*;
    use std::array::from_fn;

    use super::{EXP6, LN2_HI, LN2_LO, LN_C, LN_INV, LOG2E};

    /// [`super::exp_in_range`] of `N` registers of 4 lanes (`x` in `[-87, 88]`), each step
    /// taken on all of them before the next, so that their dependency chains overlap.
    ///
    /// # Safety
    /// NEON must be available (it is in aarch64's baseline).
    #[inline(always)]
    pub(crate) unsafe fn exp_in_range_n<const N: usize>(x: [float32x4_t; N]) -> [float32x4_t; N] {
        let k = vdupq_n_f32;
        // `vrndnq`: to nearest, ties to even, as `round_ties_even`.
        let n: [float32x4_t; N] = from_fn(|i| vrndnq_f32(vmulq_f32(x[i], k(LOG2E))));
        // `vfmaq_f32(c, a, b)` is `a * b + c` with one rounding, as `mul_add`.
        let r: [float32x4_t; N] = from_fn(|i| vfmaq_f32(x[i], n[i], k(-LN2_HI)));
        let r: [float32x4_t; N] = from_fn(|i| vfmaq_f32(r[i], n[i], k(-LN2_LO)));
        let mut p = [k(EXP6[0]); N];
        for &c in &EXP6[1..] {
            p = from_fn(|i| vfmaq_f32(k(c), p[i], r[i]));
        }
        from_fn(|i| {
            let bits = vshlq_n_s32::<23>(vaddq_s32(vcvtq_s32_f32(n[i]), vdupq_n_s32(127)));
            vmulq_f32(p[i], vreinterpretq_f32_s32(bits))
        })
    }

    /// [`super::ln_tabled`] of `N` registers of 4 positive normal lanes, step by step as
    /// [`exp_in_range_n`].
    ///
    /// # Safety
    /// NEON must be available (it is in aarch64's baseline).
    #[inline(always)]
    pub(crate) unsafe fn ln_tabled_n<const N: usize>(x: [float32x4_t; N]) -> [float32x4_t; N] {
        let k = vdupq_n_f32;
        let bits: [uint32x4_t; N] = from_fn(|i| vreinterpretq_u32_f32(x[i]));
        let e: [float32x4_t; N] = from_fn(|i| {
            let biased = vandq_u32(vshrq_n_u32::<23>(bits[i]), vdupq_n_u32(0xff));
            vcvtq_f32_s32(vsubq_s32(vreinterpretq_s32_u32(biased), vdupq_n_s32(127)))
        });
        let m: [float32x4_t; N] = from_fn(|i| {
            vreinterpretq_f32_u32(vorrq_u32(
                vandq_u32(bits[i], vdupq_n_u32(0x007f_ffff)),
                vdupq_n_u32(0x3f80_0000),
            ))
        });
        // The mantissa's top five bits index the tables, lane by lane.
        let j: [[u32; 4]; N] = from_fn(|i| {
            let mut j = [0u32; 4];
            vst1q_u32(
                j.as_mut_ptr(),
                vandq_u32(vshrq_n_u32::<18>(bits[i]), vdupq_n_u32(31)),
            );
            j
        });
        let lookup = |table: &[f32; 32], j: &[u32; 4]| {
            let v = j.map(|j| table[j as usize]);
            vld1q_f32(v.as_ptr())
        };
        let r: [float32x4_t; N] = from_fn(|i| vfmaq_f32(k(-1.0), m[i], lookup(&LN_INV, &j[i])));
        let mut q = [k(-0.25); N];
        for c in [1.0 / 3.0, -0.5, 1.0] {
            q = from_fn(|i| vfmaq_f32(k(c), q[i], r[i]));
        }
        let poly: [float32x4_t; N] = from_fn(|i| vfmaq_f32(vmulq_f32(q[i], r[i]), e[i], k(LN2_LO)));
        from_fn(|i| {
            let c = lookup(&LN_C, &j[i]);
            vaddq_f32(vfmaq_f32(c, e[i], k(LN2_HI)), poly[i])
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `wide` (a 16-lane copy) gives `scalar`'s bits on every value of `xs`, the last
    /// register filled up with ones.
    ///
    /// AVX-512F must be available.
    #[cfg(target_arch = "x86_64")]
    fn assert_lanes_match(
        name: &str,
        xs: &[f32],
        scalar: fn(f32) -> f32,
        wide: unsafe fn(std::arch::x86_64::__m512) -> std::arch::x86_64::__m512,
    ) {
        use std::arch::x86_64::*;
        assert!(crate::kernels::has_avx512(), "{name}: needs AVX-512F");
        let mut xs = xs.to_vec();
        xs.resize(xs.len().div_ceil(16) * 16, 1.0);
        for chunk in xs.chunks_exact(16) {
            let mut got = [0.0f32; 16];
            // SAFETY: AVX-512F is available (checked above).
            unsafe {
                _mm512_storeu_ps(got.as_mut_ptr(), wide(_mm512_loadu_ps(chunk.as_ptr())));
            }
            for (&x, &g) in chunk.iter().zip(&got) {
                assert_eq!(g.to_bits(), scalar(x).to_bits(), "{name}({x:e})");
            }
        }
    }

    /// The 16-lane copies of `exp` and `sigmoid` give the scalar functions' bits over exp's
    /// whole clamped range and past it (the tabled pair is checked in the next test).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn lanes_match_the_scalar_functions_bit_for_bit() {
        if !crate::kernels::has_avx512() {
            return;
        }
        let check = assert_lanes_match;
        let span = |lo: f32, hi: f32, n: usize| -> Vec<f32> {
            (0..n)
                .map(|i| lo + (hi - lo) * i as f32 / (n - 1) as f32)
                .collect()
        };
        let mut wide_range = span(-120.0, 120.0, 96_000);
        wide_range.extend([
            -87.0, -86.999_99, -87.000_01, 88.0, 20.0, 20.000_002, 19.999_998, 0.0, -0.0,
        ]);
        wide_range.resize(wide_range.len().div_ceil(16) * 16, 1.0);
        check("exp", &wide_range, exp::<true>, lanes::exp);
        check("sigmoid", &wide_range, sigmoid1::<true>, lanes::sigmoid);
    }

    /// The shorter `exp` and the tabled `ln` against f64, and their 16-lane copies against
    /// them bit for bit: `exp_in_range` over its whole range, `ln_tabled` over positive
    /// normals (every table interval, both ends of each, and exact powers of two).
    #[test]
    fn exp_in_range_and_ln_tabled_are_accurate_and_match_their_lanes() {
        let ulp = |x: f32| f32::from_bits(x.abs().to_bits() + 1) - x.abs();
        let mut xs: Vec<f32> = (0..175_000).map(|i| -87.0 + i as f32 * 1e-3).collect();
        xs.extend([-87.0, 88.0, 0.0, -0.0, 20.0, -13.815_511]);
        for (fused, exp_in_range) in [
            (true, exp_in_range::<true> as fn(f32) -> f32),
            (false, exp_in_range::<false>),
        ] {
            let mut worst_exp = 0.0f64;
            for &x in &xs {
                let (got, want) = (exp_in_range(x) as f64, (x as f64).exp());
                worst_exp = worst_exp.max((got - want).abs() / ulp(want as f32) as f64);
            }
            assert!(
                worst_exp <= 2.0,
                "exp_in_range (fused {fused}): {worst_exp} ulp"
            );
        }
        let mut ys: Vec<f32> = (0..200_000)
            .map(|i| (-125.9 + i as f32 * 253.0 / 200_000.0).exp2())
            .collect();
        for j in 0..32u32 {
            let lo = f32::from_bits(0x3f80_0000 | (j << 18));
            ys.extend([
                lo,
                f32::from_bits(lo.to_bits() + (1 << 18) - 1),
                lo * 1e-6,
                lo * 1e6,
            ]);
        }
        ys.extend([1.0, 2.0, 0.5, 1e-6, f32::MIN_POSITIVE, f32::MAX]);
        for (fused, ln_tabled) in [
            (true, ln_tabled::<true> as fn(f32) -> f32),
            (false, ln_tabled::<false>),
        ] {
            let (mut worst_abs, mut worst_ulp) = (0.0f64, 0.0f64);
            for &y in &ys {
                let (got, want) = (ln_tabled(y) as f64, (y as f64).ln());
                if want.abs() > 0.5 {
                    worst_ulp = worst_ulp.max((got - want).abs() / ulp(want as f32) as f64);
                } else {
                    worst_abs = worst_abs.max((got - want).abs());
                }
            }
            assert!(
                worst_abs <= 4e-8 && worst_ulp <= 2.0,
                "ln_tabled (fused {fused}): {worst_abs:e}, {worst_ulp} ulp"
            );
        }
        #[cfg(target_arch = "x86_64")]
        if crate::kernels::has_avx512() {
            // One register, and the last of three taken together.
            // SAFETY (the four closures): `assert_lanes_match` checked AVX-512F.
            let exp1 = |v| unsafe { lanes::exp_in_range_n([v])[0] };
            let exp3 = |v| unsafe { lanes::exp_in_range_n([v, v, v])[2] };
            let ln1 = |v| unsafe { lanes::ln_tabled_n([v])[0] };
            let ln3 = |v| unsafe { lanes::ln_tabled_n([v, v, v])[2] };
            assert_lanes_match("exp_in_range", &xs, exp_in_range::<true>, exp1);
            assert_lanes_match("exp_in_range, 3 at once", &xs, exp_in_range::<true>, exp3);
            assert_lanes_match("ln_tabled", &ys, ln_tabled::<true>, ln1);
            assert_lanes_match("ln_tabled, 3 at once", &ys, ln_tabled::<true>, ln3);
        }
        #[cfg(target_arch = "x86_64")]
        if crate::kernels::isa::level() >= crate::kernels::Isa::Avx2 {
            // SAFETY (the four closures): the level guarantees AVX2 and FMA.
            let exp1 = |v| unsafe { lanes8::exp_in_range_n([v])[0] };
            let exp3 = |v| unsafe { lanes8::exp_in_range_n([v, v, v])[2] };
            let ln1 = |v| unsafe { lanes8::ln_tabled_n([v])[0] };
            let ln3 = |v| unsafe { lanes8::ln_tabled_n([v, v, v])[2] };
            assert_lanes8_match("exp_in_range (8 lanes)", &xs, exp_in_range::<true>, exp1);
            assert_lanes8_match(
                "exp_in_range (8 lanes), 3 at once",
                &xs,
                exp_in_range::<true>,
                exp3,
            );
            assert_lanes8_match("ln_tabled (8 lanes)", &ys, ln_tabled::<true>, ln1);
            assert_lanes8_match(
                "ln_tabled (8 lanes), 3 at once",
                &ys,
                ln_tabled::<true>,
                ln3,
            );
        }
        #[cfg(target_arch = "aarch64")]
        {
            // SAFETY (the four closures): NEON is in aarch64's baseline.
            let exp1 = |v| unsafe { lanes4::exp_in_range_n([v])[0] };
            let exp3 = |v| unsafe { lanes4::exp_in_range_n([v, v, v])[2] };
            let ln1 = |v| unsafe { lanes4::ln_tabled_n([v])[0] };
            let ln3 = |v| unsafe { lanes4::ln_tabled_n([v, v, v])[2] };
            assert_lanes4_match("exp_in_range (NEON)", &xs, exp_in_range::<true>, exp1);
            assert_lanes4_match(
                "exp_in_range (NEON), 3 at once",
                &xs,
                exp_in_range::<true>,
                exp3,
            );
            assert_lanes4_match("ln_tabled (NEON)", &ys, ln_tabled::<true>, ln1);
            assert_lanes4_match("ln_tabled (NEON), 3 at once", &ys, ln_tabled::<true>, ln3);
        }
    }

    /// `wide` (a 4-lane NEON copy) gives `scalar`'s bits on every value of `xs`, the last
    /// register filled up with ones.
    #[cfg(target_arch = "aarch64")]
    fn assert_lanes4_match(
        name: &str,
        xs: &[f32],
        scalar: fn(f32) -> f32,
        wide: impl Fn(std::arch::aarch64::float32x4_t) -> std::arch::aarch64::float32x4_t,
    ) {
        use std::arch::aarch64::*;
        let mut xs = xs.to_vec();
        xs.resize(xs.len().div_ceil(4) * 4, 1.0);
        for chunk in xs.chunks_exact(4) {
            let mut got = [0.0f32; 4];
            // SAFETY: NEON is in aarch64's baseline; the buffers hold 4 floats.
            unsafe {
                vst1q_f32(got.as_mut_ptr(), wide(vld1q_f32(chunk.as_ptr())));
            }
            for (&x, &g) in chunk.iter().zip(&got) {
                assert_eq!(g.to_bits(), scalar(x).to_bits(), "{name}({x:e})");
            }
        }
    }

    /// `wide` (an 8-lane AVX2 copy) gives `scalar`'s bits on every value of `xs`, the last
    /// register filled up with ones. AVX2 and FMA must be available.
    #[cfg(target_arch = "x86_64")]
    fn assert_lanes8_match(
        name: &str,
        xs: &[f32],
        scalar: fn(f32) -> f32,
        wide: impl Fn(std::arch::x86_64::__m256) -> std::arch::x86_64::__m256,
    ) {
        use std::arch::x86_64::*;
        let mut xs = xs.to_vec();
        xs.resize(xs.len().div_ceil(8) * 8, 1.0);
        for chunk in xs.chunks_exact(8) {
            let mut got = [0.0f32; 8];
            // SAFETY: the caller checked AVX2; the buffers hold 8 floats.
            unsafe {
                _mm256_storeu_ps(got.as_mut_ptr(), wide(_mm256_loadu_ps(chunk.as_ptr())));
            }
            for (&x, &g) in chunk.iter().zip(&got) {
                assert_eq!(g.to_bits(), scalar(x).to_bits(), "{name}({x:e})");
            }
        }
    }

    #[test]
    fn exp_and_sigmoid_match_libm() {
        exp_and_sigmoid_match_libm_with::<true>();
        exp_and_sigmoid_match_libm_with::<false>();
    }

    /// Without `F` the rounding helpers give the library's values on their whole range.
    #[test]
    fn the_unfused_roundings_equal_the_librarys() {
        for i in -2_000_000..2_000_000 {
            let x = i as f32 * 1.37e-4;
            assert_eq!(floor::<false>(x), x.floor(), "floor({x})");
            assert_eq!(
                round_ties_even::<false>(x),
                x.round_ties_even(),
                "round({x})"
            );
        }
        for x in [0.5f32, 1.5, 2.5, -0.5, -1.5, -2.5, 127.5, -126.5, 0.0, -0.0] {
            assert_eq!(floor::<false>(x), x.floor(), "floor({x})");
            assert_eq!(
                round_ties_even::<false>(x),
                x.round_ties_even(),
                "round({x})"
            );
        }
    }

    fn exp_and_sigmoid_match_libm_with<const F: bool>() {
        let (exp, sigmoid1) = (exp::<F>, sigmoid1::<F>);
        let mut worst = 0.0f32;
        for i in 0..200_000 {
            let x = -80.0 + i as f32 * 8e-4;
            worst = worst.max(((exp(x) - x.exp()) / x.exp()).abs());
        }
        assert!(worst < 3e-7, "{worst:?}");
        for v in [-30.0f32, -5.0, -1e-3, 0.0, 1e-8, 0.5, 3.0, 19.9, 25.0] {
            let want = 1.0 / (1.0 + (-v).exp());
            assert!((sigmoid1(v) - want).abs() <= 2e-7, "{v}");
        }
    }
}
