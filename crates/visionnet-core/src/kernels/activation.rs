//! Elementwise activations, in place on slices, with PyTorch's semantics: `relu`, `sigmoid`
//! (`1 / (1 + exp(-x))`) and `softplus` (beta 1, threshold 20: `x` above 20, else
//! `ln(1 + exp(x))`). Long slices are split into fixed chunks over rayon.
//!
//! `exp` and `ln` are branch-free Cephes-style polynomials (within 2 ulp of libm over the
//! ranges used here) so that the loops vectorise; on AVX-512 machines they run through a
//! `target_feature` copy of the same code, with the same results (`mul_add` is a fused
//! multiply-add on both paths).

use rayon::prelude::*;

/// Elements per rayon task; shorter slices run on the calling thread.
pub(crate) const CHUNK: usize = 1 << 15;

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// `e^x`: `x = n ln 2 + r`, `|r| <= ln 2 / 2`, degree-6 polynomial in `r`, times `2^n`.
/// 0 below -87 (as the true value rounds to a denormal or 0), clamped at 88 above.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let underflow = x < -87.0;
    let x = x.clamp(-87.0, 88.0);
    let n = x.mul_add(LOG2E, 0.5).floor();
    let r = n.mul_add(-LN2_HI, x);
    let r = n.mul_add(-LN2_LO, r);
    let mut p = 1.987_569_1e-4f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 0.5);
    let y = p.mul_add(r * r, r) + 1.0;
    // 2^n from the bits of 1.5 * 2^23 + n (exact for |n| < 2^22): the same integer as
    // `n as i32`, without the saturating conversion that keeps LLVM from vectorising.
    const SHIFTER: f32 = 12_582_912.0;
    let n_int = (n + SHIFTER).to_bits().wrapping_sub(SHIFTER.to_bits());
    let y = y * f32::from_bits(n_int.wrapping_add(127) << 23);
    if underflow {
        0.0
    } else {
        y
    }
}

/// `ln x` for positive normal `x`: `x = m 2^e`, `m` in `[sqrt(1/2), sqrt(2))`, degree-9
/// polynomial in `m - 1`.
#[inline(always)]
pub(crate) fn ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 126;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f00_0000); // [0.5, 1)
    if m < std::f32::consts::FRAC_1_SQRT_2 {
        e -= 1;
        m += m;
    }
    let x = m - 1.0;
    let z = x * x;
    let mut p = 7.037_683_6e-2f32;
    p = p.mul_add(x, -1.151_461e-1);
    p = p.mul_add(x, 1.167_699_9e-1);
    p = p.mul_add(x, -1.242_014_1e-1);
    p = p.mul_add(x, 1.424_932_3e-1);
    p = p.mul_add(x, -1.666_805_8e-1);
    p = p.mul_add(x, 2.000_071_4e-1);
    p = p.mul_add(x, -2.499_999_4e-1);
    p = p.mul_add(x, 0.333_333_3);
    let e = e as f32;
    let mut y = p * x * z;
    y = e.mul_add(LN2_LO, y);
    y = z.mul_add(-0.5, y);
    e.mul_add(LN2_HI, x + y)
}

/// `ln(1 + y)` for `y` in `[0, 1]`, with the rounding of `1 + y` corrected.
#[inline(always)]
fn ln_1p(y: f32) -> f32 {
    let u = 1.0 + y;
    let c = y - (u - 1.0);
    ln(u) + c / u
}

#[inline(always)]
pub(crate) fn sigmoid1(v: f32) -> f32 {
    1.0 / (1.0 + exp(-v))
}

/// `ln(1 + e^v)` as `max(v, 0) + ln(1 + e^-|v|)`, or `v` above torch's threshold 20.
#[inline(always)]
pub(crate) fn softplus1(v: f32) -> f32 {
    let s = v.max(0.0) + ln_1p(exp(-v.abs()));
    if v > 20.0 {
        v
    } else {
        s
    }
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

/// Expands to a slice loop and, on x86-64 with AVX-512, a `target_feature` copy of it.
macro_rules! vectorised {
    ($name:ident, $scalar:ident) => {
        fn $name(x: &mut [f32]) {
            #[inline(always)]
            fn body(x: &mut [f32]) {
                x.iter_mut().for_each(|v| *v = $scalar(*v));
            }
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512dq,avx512vl,fma")]
                unsafe fn wide(x: &mut [f32]) {
                    body(x)
                }
                if crate::kernels::has_avx512() {
                    // SAFETY: the CPU has the features `wide` was compiled for.
                    return unsafe { wide(x) };
                }
            }
            body(x)
        }
    };
}

vectorised!(relu_slice, relu1);
vectorised!(softplus_slice, softplus1);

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
            rest.iter_mut().for_each(|v| *v = sigmoid1(*v));
        }
        // SAFETY: the CPU has AVX-512F.
        return unsafe { wide(x) };
    }
    x.iter_mut().for_each(|v| *v = sigmoid1(*v));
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
                d.write(sigmoid1(v));
            }
        }
        // SAFETY: the CPU has AVX-512F; the lengths are equal.
        return unsafe { wide(src, dst) };
    }
    for (d, &v) in dst.iter_mut().zip(src) {
        d.write(sigmoid1(v));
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

/// `ln(1 + exp(x))`, or `x` where `x > 20` (torch's default threshold).
pub fn softplus(x: &mut [f32]) {
    apply(x, softplus_slice);
}

/// AVX-512 copies of [`exp`], [`ln`], [`sigmoid1`] and [`softplus1`] on 16 lanes, for loops
/// the compiler does not vectorise as well (Eq. 14's pass): the same operations in the same
/// order, so the same bits. Only the exponent moves differ, and they are exact: `2^n` is
/// applied by `scalef` instead of built from bits, and `ln`'s exponent and mantissa come
/// from `getexp` / `getmant` instead of masks and shifts (for the positive normal inputs
/// `ln` takes). Checked against the scalar functions bit for bit.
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

    /// [`super::ln`] of 16 positive normal lanes.
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) unsafe fn ln(x: __m512) -> __m512 {
        let k = _mm512_set1_ps;
        // x = m 2^e, m in [0.5, 1): getexp gives e - 1.
        let mut e = _mm512_add_ps(_mm512_getexp_ps(x), k(1.0));
        let mut m = _mm512_getmant_ps::<_MM_MANT_NORM_P5_1, _MM_MANT_SIGN_SRC>(x);
        let small = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(m, k(std::f32::consts::FRAC_1_SQRT_2));
        e = _mm512_mask_sub_ps(e, small, e, k(1.0));
        m = _mm512_mask_add_ps(m, small, m, m);
        let x = _mm512_sub_ps(m, k(1.0));
        let z = _mm512_mul_ps(x, x);
        let mut p = k(7.037_683_6e-2);
        p = _mm512_fmadd_ps(p, x, k(-1.151_461e-1));
        p = _mm512_fmadd_ps(p, x, k(1.167_699_9e-1));
        p = _mm512_fmadd_ps(p, x, k(-1.242_014_1e-1));
        p = _mm512_fmadd_ps(p, x, k(1.424_932_3e-1));
        p = _mm512_fmadd_ps(p, x, k(-1.666_805_8e-1));
        p = _mm512_fmadd_ps(p, x, k(2.000_071_4e-1));
        p = _mm512_fmadd_ps(p, x, k(-2.499_999_4e-1));
        p = _mm512_fmadd_ps(p, x, k(0.333_333_3));
        let mut y = _mm512_mul_ps(_mm512_mul_ps(p, x), z);
        y = _mm512_fmadd_ps(e, k(LN2_LO), y);
        y = _mm512_fmadd_ps(z, k(-0.5), y);
        _mm512_fmadd_ps(e, k(LN2_HI), _mm512_add_ps(x, y))
    }

    /// `-|v|` (the sign bit set).
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn minus_abs(v: __m512) -> __m512 {
        let sign = _mm512_set1_epi32(i32::MIN);
        _mm512_castsi512_ps(_mm512_or_si512(_mm512_castps_si512(v), sign))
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

    /// [`super::softplus1`] of 16 lanes.
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) unsafe fn softplus(v: __m512) -> __m512 {
        let one = _mm512_set1_ps(1.0);
        // ln_1p(y) = ln(u) + (y - (u - 1)) / u, u = 1 + y.
        let y = exp(minus_abs(v));
        let u = _mm512_add_ps(one, y);
        let c = _mm512_sub_ps(y, _mm512_sub_ps(u, one));
        let ln_1p = _mm512_add_ps(ln(u), _mm512_div_ps(c, u));
        let s = _mm512_add_ps(_mm512_max_ps(v, _mm512_setzero_ps()), ln_1p);
        let above = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, _mm512_set1_ps(20.0));
        _mm512_mask_blend_ps(above, s, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 16-lane copies give the scalar functions' bits on every input class they see:
    /// exp over its whole clamped range and past it, ln over positive normals, sigmoid and
    /// softplus across torch's threshold.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn lanes_match_the_scalar_functions_bit_for_bit() {
        use std::arch::x86_64::*;
        if !crate::kernels::has_avx512() {
            return;
        }
        let check =
            |name: &str, xs: &[f32], scalar: fn(f32) -> f32, wide: unsafe fn(__m512) -> __m512| {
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
            };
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
        check("exp", &wide_range, exp, lanes::exp);
        check("sigmoid", &wide_range, sigmoid1, lanes::sigmoid);
        check("softplus", &wide_range, softplus1, lanes::softplus);
        let positive: Vec<f32> = (0..64_000)
            .map(|i| (-125.9 + i as f32 * 253.8 / 64_000.0).exp2())
            .chain([1e-6, 1.0, 2.0, 1.5])
            .collect();
        // The mantissa split at sqrt(1/2) and its neighbours.
        let split = std::f32::consts::FRAC_1_SQRT_2;
        let positive: Vec<f32> = positive
            .into_iter()
            .chain([
                split,
                f32::from_bits(split.to_bits() - 1),
                f32::from_bits(split.to_bits() + 1),
            ])
            .chain(std::iter::repeat_n(1.5, 9))
            .collect();
        check("ln", &positive[..positive.len() / 16 * 16], ln, lanes::ln);
    }

    #[test]
    fn exp_and_ln_match_libm() {
        let mut worst = (0.0f32, 0.0f32);
        for i in 0..200_000 {
            let x = -80.0 + i as f32 * 8e-4;
            let rel = ((exp(x) - x.exp()) / x.exp()).abs();
            worst.0 = worst.0.max(rel);
            let y = 1e-30f32 * (1.0 + i as f32 * 1e-3).powi(40);
            let err = (ln(y) - y.ln()).abs() / y.ln().abs().max(1.0);
            worst.1 = worst.1.max(err);
        }
        assert!(worst.0 < 3e-7 && worst.1 < 3e-7, "{worst:?}");
        for v in [-30.0f32, -5.0, -1e-3, 0.0, 1e-8, 0.5, 3.0, 19.9, 25.0] {
            let want = if v > 20.0 { v } else { v.exp().ln_1p() };
            assert!(
                (softplus1(v) - want).abs() <= 2e-7 * want.max(1e-30) + 1e-37,
                "{v}"
            );
            let want = 1.0 / (1.0 + (-v).exp());
            assert!((sigmoid1(v) - want).abs() <= 2e-7, "{v}");
        }
    }
}
