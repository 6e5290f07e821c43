//! Eq. 14's per-cell pass: `σ(K_b) ⊙ DB + σ(K'_n) ⊙ max(DN, 1e-6)^softplus(C_n)` for the
//! cells of one pair's maps, row by row, in one pass over the rasters (the B-DIS term only
//! where the B-DIS is nonzero, `K_b`'s last layer evaluated at those cells alone; the noise
//! term as `exp(e ln a)` with the engine's own exponential and logarithm). The scalar
//! [`noise_term`] is the formula; the vector pass ([`lanes`], written once and compiled on
//! 16 lanes for AVX-512 and 8 for AVX2 + FMA) takes the same steps in the same order, so the
//! same bits. The interaction network
//! ([`crate::interaction`]) calls it from inside the depthwise pass of `h`, so that Eq. 14's
//! maps are never stored.

use super::activation::{exp_in_range, fused, ln_tabled, sigmoid1};
use super::deconv::ConvTranspose2d;
use super::has_nonfinite;
use crate::error::{Error, Result};

/// Lower bound of the normalised N-DIS before the learned exponent (SPEC §5).
pub const DN_FLOOR: f32 = 1e-6;

/// Block length of the pass without a vector level ([`portable`]).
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
        let seen = match lanes::pass(self, start, dst) {
            Some(seen) => seen,
            None if fused() => portable::<true>(self, start, dst),
            None => portable::<false>(self, start, dst),
        };
        if seen {
            Err(Error::invalid("rasters", "contain NaN or infinity"))
        } else {
            Ok(())
        }
    }
}

/// Whether every value of `v` is zero (of either sign).
#[inline(always)]
fn all_zero(v: &[f32]) -> bool {
    v.iter().fold(0u32, |a, &x| a | x.to_bits()) & 0x7fff_ffff == 0
}

/// The `N` cells from flat offset `at`. Where a raster block is all zero the term is
/// known without reading it: `σ(K_b) · 0 = 0`, and `max(0, 1e-6)^e = exp(e ln 1e-6)`
/// (the same arithmetic as the general case, with `ln` of the floor computed once).
/// `N` is a constant, so each loop is one register wide, without a remainder. At the AVX2
/// and AVX-512 levels [`lanes`] takes the whole blocks instead (the same bits), this the
/// cells past them. Returns whether a raster value read was NaN or infinite.
#[inline(always)]
fn block<const N: usize, const F: bool>(
    t: &DrivingSpaceTerms,
    at: usize,
    d: &mut [f32; N],
) -> bool {
    let cells = at..at + N;
    let take =
        |a: &'_ [f32]| -> [f32; N] { a[cells.clone()].try_into().expect("a block of N cells") };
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

/// The cells of `dst` (flat offsets from `start`) without a vector level: blocks of 16
/// cells, then the cells past the last whole block one by one. Returns whether a raster
/// value read was NaN or infinite.
#[inline(always)]
fn portable<const F: bool>(t: &DrivingSpaceTerms, start: usize, dst: &mut [f32]) -> bool {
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

/// Eq. 14's noise term of one cell, `σ(k) max(DN, 1e-6)^softplus(c)` with `ln_dn = ln
/// max(DN, 1e-6)`, as `e^(ln_dn · sp) / (1 + e^(-k))`: `sp = ln(1 + e^c)` (`c` above torch's
/// threshold 20) from `u = 1 + e^c` as `ln u + (e^c - (u - 1))` (the rounding of `u`
/// corrected; the correction's `/ u` is left out, as it matters only where `u` is near 1),
/// with [`exp_in_range`] and [`ln_tabled`]: three exponentials, one logarithm and one
/// division, where the textbook form (a sigmoid, a stable softplus and the power) takes two
/// divisions and the longer [`crate::kernels::activation::exp`] and `ln`. The arguments are
/// clamped to `exp_in_range`'s range: `e^c` at `c < -87` is `e^-87` instead of a
/// subnormal (1e-38 off), the power at an exponent below -87 is `e^-87` (1.6e-38 off), and
/// `e^-k` is capped at `e^88` (`σ(k)` below 6e-39 off). [`lanes`] gives the same bits on a
/// register of cells; the test bounds the error against an f64 evaluation.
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

/// Eq. 14's pass on whole blocks of one vector register, written once over [`Level`] and
/// compiled for each vector level: AVX-512 (blocks of 16 cells) and AVX2 + FMA (blocks of 8)
/// on x86-64, NEON (blocks of 4) on aarch64. Each level's exponential and logarithm are those
/// of `kernels::activation`'s `lanes`, `lanes8` and `lanes4`; every other step does the scalar
/// [`noise_term`]'s IEEE operation lane by lane, in the scalar order, so the same bits at
/// every level.
/// Other targets have no vector pass.
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
mod lanes {
    pub(super) fn pass(_: &super::DrivingSpaceTerms, _: usize, _: &mut [f32]) -> Option<bool> {
        None
    }
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
mod lanes {
    #[cfg(target_arch = "aarch64")]
    use std::arch::aarch64::*;
    #[cfg(target_arch = "x86_64")]
    use std::arch::x86_64::*;
    use std::array::from_fn;

    use super::{ln_tabled, sigmoid1, DrivingSpaceTerms, DN_FLOOR};
    #[cfg(target_arch = "aarch64")]
    use crate::kernels::activation::lanes4;
    #[cfg(target_arch = "x86_64")]
    use crate::kernels::activation::{lanes as lanes16, lanes8};

    /// Blocks per group: a group's noise terms are computed side by side
    /// (`noise_term_lanes`), so that their long dependency chains overlap.
    const GROUP: usize = 4;

    /// One register of `LANES` floats at one instruction-set level.
    ///
    /// # Safety
    /// Every operation needs the level's CPU features and is meant to be inlined into a frame
    /// compiled with them (each level's `wide`); pointers must hold `LANES` floats.
    trait Level {
        type V: Copy;
        const LANES: usize;
        unsafe fn splat(x: f32) -> Self::V;
        unsafe fn load(p: *const f32) -> Self::V;
        unsafe fn store(p: *mut f32, v: Self::V);
        unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
        unsafe fn div(a: Self::V, b: Self::V) -> Self::V;
        /// `maxps(a, b)`: `b` where either is NaN.
        unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
        /// `minps(a, b)`: `b` where either is NaN.
        unsafe fn min(a: Self::V, b: Self::V) -> Self::V;
        /// `-v` (the sign bit flipped).
        unsafe fn neg(v: Self::V) -> Self::V;
        /// `c` in the lanes where `c > limit` (ordered), else `v`.
        unsafe fn where_above(c: Self::V, limit: f32, v: Self::V) -> Self::V;
        /// Whether any of the floats at `p` is NaN or infinite, and whether any is not zero.
        unsafe fn scan(p: *const f32) -> (bool, bool);
        unsafe fn exp_in_range_n<const N: usize>(x: [Self::V; N]) -> [Self::V; N];
        unsafe fn ln_tabled_n<const N: usize>(x: [Self::V; N]) -> [Self::V; N];
    }

    /// The AVX-512 level: blocks of 16 cells.
    #[cfg(target_arch = "x86_64")]
    struct Avx512;

    #[cfg(target_arch = "x86_64")]
    impl Level for Avx512 {
        type V = __m512;
        const LANES: usize = 16;
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m512 {
            _mm512_set1_ps(x)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m512 {
            _mm512_loadu_ps(p)
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m512) {
            _mm512_storeu_ps(p, v)
        }
        #[inline(always)]
        unsafe fn add(a: __m512, b: __m512) -> __m512 {
            _mm512_add_ps(a, b)
        }
        #[inline(always)]
        unsafe fn sub(a: __m512, b: __m512) -> __m512 {
            _mm512_sub_ps(a, b)
        }
        #[inline(always)]
        unsafe fn mul(a: __m512, b: __m512) -> __m512 {
            _mm512_mul_ps(a, b)
        }
        #[inline(always)]
        unsafe fn div(a: __m512, b: __m512) -> __m512 {
            _mm512_div_ps(a, b)
        }
        #[inline(always)]
        unsafe fn max(a: __m512, b: __m512) -> __m512 {
            _mm512_max_ps(a, b)
        }
        #[inline(always)]
        unsafe fn min(a: __m512, b: __m512) -> __m512 {
            _mm512_min_ps(a, b)
        }
        #[inline(always)]
        unsafe fn neg(v: __m512) -> __m512 {
            _mm512_castsi512_ps(_mm512_xor_si512(
                _mm512_castps_si512(v),
                _mm512_set1_epi32(i32::MIN),
            ))
        }
        #[inline(always)]
        unsafe fn where_above(c: __m512, limit: f32, v: __m512) -> __m512 {
            let above = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(c, _mm512_set1_ps(limit));
            _mm512_mask_blend_ps(above, v, c)
        }
        #[inline(always)]
        unsafe fn scan(p: *const f32) -> (bool, bool) {
            let v = _mm512_loadu_si512(p.cast());
            let exponent = _mm512_set1_epi32(0x7f80_0000);
            // Lanes whose value has an all-ones exponent (NaN or infinity).
            let nonfinite = _mm512_cmpeq_epi32_mask(_mm512_and_si512(v, exponent), exponent);
            let nonzero = _mm512_test_epi32_mask(v, _mm512_set1_epi32(0x7fff_ffff));
            (nonfinite != 0, nonzero != 0)
        }
        #[inline(always)]
        unsafe fn exp_in_range_n<const N: usize>(x: [__m512; N]) -> [__m512; N] {
            lanes16::exp_in_range_n(x)
        }
        #[inline(always)]
        unsafe fn ln_tabled_n<const N: usize>(x: [__m512; N]) -> [__m512; N] {
            lanes16::ln_tabled_n(x)
        }
    }

    /// The AVX2 + FMA level: blocks of 8 cells.
    #[cfg(target_arch = "x86_64")]
    struct Avx2;

    #[cfg(target_arch = "x86_64")]
    impl Level for Avx2 {
        type V = __m256;
        const LANES: usize = 8;
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m256 {
            _mm256_set1_ps(x)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m256 {
            _mm256_loadu_ps(p)
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m256) {
            _mm256_storeu_ps(p, v)
        }
        #[inline(always)]
        unsafe fn add(a: __m256, b: __m256) -> __m256 {
            _mm256_add_ps(a, b)
        }
        #[inline(always)]
        unsafe fn sub(a: __m256, b: __m256) -> __m256 {
            _mm256_sub_ps(a, b)
        }
        #[inline(always)]
        unsafe fn mul(a: __m256, b: __m256) -> __m256 {
            _mm256_mul_ps(a, b)
        }
        #[inline(always)]
        unsafe fn div(a: __m256, b: __m256) -> __m256 {
            _mm256_div_ps(a, b)
        }
        #[inline(always)]
        unsafe fn max(a: __m256, b: __m256) -> __m256 {
            _mm256_max_ps(a, b)
        }
        #[inline(always)]
        unsafe fn min(a: __m256, b: __m256) -> __m256 {
            _mm256_min_ps(a, b)
        }
        #[inline(always)]
        unsafe fn neg(v: __m256) -> __m256 {
            _mm256_xor_ps(v, _mm256_set1_ps(-0.0))
        }
        #[inline(always)]
        unsafe fn where_above(c: __m256, limit: f32, v: __m256) -> __m256 {
            let above = _mm256_cmp_ps::<_CMP_GT_OQ>(c, _mm256_set1_ps(limit));
            _mm256_blendv_ps(v, c, above)
        }
        #[inline(always)]
        unsafe fn scan(p: *const f32) -> (bool, bool) {
            let v = _mm256_loadu_si256(p.cast());
            let exponent = _mm256_set1_epi32(0x7f80_0000);
            // Lanes whose value has an all-ones exponent (NaN or infinity).
            let nonfinite = _mm256_cmpeq_epi32(_mm256_and_si256(v, exponent), exponent);
            let nonzero = _mm256_testz_si256(v, _mm256_set1_epi32(0x7fff_ffff)) == 0;
            (
                _mm256_movemask_ps(_mm256_castsi256_ps(nonfinite)) != 0,
                nonzero,
            )
        }
        #[inline(always)]
        unsafe fn exp_in_range_n<const N: usize>(x: [__m256; N]) -> [__m256; N] {
            lanes8::exp_in_range_n(x)
        }
        #[inline(always)]
        unsafe fn ln_tabled_n<const N: usize>(x: [__m256; N]) -> [__m256; N] {
            lanes8::ln_tabled_n(x)
        }
    }

    /// aarch64's NEON (in its baseline): blocks of 4 cells. `max`, `min` and the blend are
    /// a compare and a select, to keep `maxps`' and `minps`' choice where an operand is NaN.
    #[cfg(target_arch = "aarch64")]
    struct Neon;

    #[cfg(target_arch = "aarch64")]
    impl Level for Neon {
        type V = float32x4_t;
        const LANES: usize = 4;
        #[inline(always)]
        unsafe fn splat(x: f32) -> float32x4_t {
            vdupq_n_f32(x)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> float32x4_t {
            vld1q_f32(p)
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: float32x4_t) {
            vst1q_f32(p, v)
        }
        #[inline(always)]
        unsafe fn add(a: float32x4_t, b: float32x4_t) -> float32x4_t {
            vaddq_f32(a, b)
        }
        #[inline(always)]
        unsafe fn sub(a: float32x4_t, b: float32x4_t) -> float32x4_t {
            vsubq_f32(a, b)
        }
        #[inline(always)]
        unsafe fn mul(a: float32x4_t, b: float32x4_t) -> float32x4_t {
            vmulq_f32(a, b)
        }
        #[inline(always)]
        unsafe fn div(a: float32x4_t, b: float32x4_t) -> float32x4_t {
            vdivq_f32(a, b)
        }
        #[inline(always)]
        unsafe fn max(a: float32x4_t, b: float32x4_t) -> float32x4_t {
            vbslq_f32(vcgtq_f32(a, b), a, b)
        }
        #[inline(always)]
        unsafe fn min(a: float32x4_t, b: float32x4_t) -> float32x4_t {
            vbslq_f32(vcltq_f32(a, b), a, b)
        }
        #[inline(always)]
        unsafe fn neg(v: float32x4_t) -> float32x4_t {
            vnegq_f32(v)
        }
        #[inline(always)]
        unsafe fn where_above(c: float32x4_t, limit: f32, v: float32x4_t) -> float32x4_t {
            vbslq_f32(vcgtq_f32(c, vdupq_n_f32(limit)), c, v)
        }
        #[inline(always)]
        unsafe fn scan(p: *const f32) -> (bool, bool) {
            let v = vld1q_u32(p.cast());
            let exponent = vdupq_n_u32(0x7f80_0000);
            // Lanes whose value has an all-ones exponent (NaN or infinity).
            let nonfinite = vceqq_u32(vandq_u32(v, exponent), exponent);
            let nonzero = vandq_u32(v, vdupq_n_u32(0x7fff_ffff));
            (vmaxvq_u32(nonfinite) != 0, vmaxvq_u32(nonzero) != 0)
        }
        #[inline(always)]
        unsafe fn exp_in_range_n<const N: usize>(x: [float32x4_t; N]) -> [float32x4_t; N] {
            lanes4::exp_in_range_n(x)
        }
        #[inline(always)]
        unsafe fn ln_tabled_n<const N: usize>(x: [float32x4_t; N]) -> [float32x4_t; N] {
            lanes4::ln_tabled_n(x)
        }
    }

    /// Eq. 14's pass at one level: `$module::wide` on the blocks of `$L`'s registers, every
    /// function compiled with `$features` (closures included), so that the level's
    /// operations are inlined into it.
    macro_rules! pass {
        ($module:ident, $L:ty, $features:literal) => {
            pub(super) mod $module {
                use super::*;
                type L = $L;
                type V = <$L as Level>::V;

                /// [`noise_term`](super::super::noise_term) on `N` blocks, block `b` with `DN` all zero when `dn[b]` is
                /// `None` (the same bits); each step is taken on all the blocks before the next, so that
                /// their long dependency chains overlap.
                ///
                /// # Safety
                /// The level's features must be available (as [`Level`]); the pointers must each hold `L::LANES` floats.
                #[target_feature(enable = $features)]
                #[inline]
                unsafe fn noise_term_lanes<const N: usize>(
                    kn: [*const f32; N],
                    cn: [*const f32; N],
                    dn: [Option<*const f32>; N],
                ) -> [V; N] {
                    let k = |x: f32| L::splat(x);
                    let one = k(1.0);
                    let ln_dn: [V; N] = if dn.iter().all(Option::is_none) {
                        [k(ln_tabled::<true>(DN_FLOOR)); N]
                    } else {
                        // A block with `DN` all zero takes the floor's logarithm by the same function.
                        L::ln_tabled_n(from_fn(|i| match dn[i] {
                            None => k(DN_FLOOR),
                            Some(dn) => L::max(L::load(dn), k(DN_FLOOR)),
                        }))
                    };
                    // max / min return their second operand where either is NaN: NaN passes through.
                    let floor = |x: V| L::max(k(-87.0), x);
                    let c: [V; N] = from_fn(|i| L::load(cn[i]));
                    let a: [V; N] = L::exp_in_range_n(from_fn(|i| L::min(k(20.0), floor(c[i]))));
                    let u: [V; N] = from_fn(|i| L::add(one, a[i]));
                    let ln_u: [V; N] = L::ln_tabled_n(u);
                    let sp: [V; N] = from_fn(|i| {
                        let sp = L::add(ln_u[i], L::sub(a[i], L::sub(u[i], one)));
                        L::where_above(c[i], 20.0, sp)
                    });
                    let power: [V; N] =
                        L::exp_in_range_n(from_fn(|i| floor(L::mul(sp[i], ln_dn[i]))));
                    let e_neg_k: [V; N] = L::exp_in_range_n(from_fn(|i| {
                        L::min(k(88.0), floor(L::neg(L::load(kn[i]))))
                    }));
                    from_fn(|i| L::div(power[i], L::add(one, e_neg_k[i])))
                }

                /// Eq. 14 on the `G` blocks at offsets `at` (from `start`) into `out` (each `L::LANES`
                /// floats): the B-DIS term into lanes (`K_b` cell by cell where the B-DIS is not zero),
                /// then the noise term added; returns whether a B-DIS or N-DIS value read was NaN or
                /// infinite.
                ///
                /// # Safety
                /// The level's features must be available (as [`Level`]); every block must lie inside the pair's maps and `out`.
                #[target_feature(enable = $features)]
                #[inline]
                unsafe fn group<const G: usize>(
                    t: &DrivingSpaceTerms,
                    start: usize,
                    at: [usize; G],
                    out: [*mut f32; G],
                ) -> bool {
                    let lanes = L::LANES;
                    let mut seen = false;
                    let mut acc = [L::splat(0.0); G];
                    if let Some(kb) = &t.k_b {
                        for (a, &at) in acc.iter_mut().zip(&at) {
                            let db = &t.basic_dis[start + at..start + at + lanes];
                            let (nonfinite, nonzero) = L::scan(db.as_ptr());
                            seen |= nonfinite;
                            if nonzero {
                                let mut terms = [0.0f32; 16];
                                for (l, v) in terms[..lanes].iter_mut().enumerate() {
                                    if db[l] != 0.0 {
                                        *v = sigmoid1::<true>(kb.at(start + at + l)) * db[l];
                                    }
                                }
                                *a = L::load(terms.as_ptr());
                            }
                        }
                    }
                    if let (Some(kn), Some(cn)) = (t.k_n, t.c_n) {
                        let dn = at.map(|at| {
                            let dn = t.noise_dis[start + at..start + at + lanes].as_ptr();
                            let (nonfinite, nonzero) = L::scan(dn);
                            seen |= nonfinite;
                            // `None`: the block's N-DIS is all zero (the floor's logarithm).
                            nonzero.then_some(dn)
                        });
                        let terms = noise_term_lanes::<G>(
                            at.map(|at| kn[start + at..start + at + lanes].as_ptr()),
                            at.map(|at| cn[start + at..start + at + lanes].as_ptr()),
                            dn,
                        );
                        for (a, term) in acc.iter_mut().zip(terms) {
                            *a = L::add(*a, term);
                        }
                    }
                    for (o, a) in out.into_iter().zip(acc) {
                        L::store(o, a);
                    }
                    seen
                }

                /// The cells of `dst` (flat offsets from `start`): whole blocks in registers, [`GROUP`]
                /// at a time, each block's values loaded from the maps once and its result stored once;
                /// then the cells past the last whole block one by one (`block::<1>`, the same bits).
                /// Returns whether a raster value read was NaN or infinite.
                ///
                /// # Safety
                /// The level's features must be available (as [`Level`]); `start + dst.len()` must lie inside the pair's maps.
                #[target_feature(enable = $features)]
                pub(crate) unsafe fn wide(
                    t: &DrivingSpaceTerms,
                    start: usize,
                    dst: &mut [f32],
                ) -> bool {
                    let lanes = L::LANES;
                    let blocks = dst.len() / lanes;
                    let groups = blocks / GROUP;
                    let out = dst.as_mut_ptr();
                    let mut seen = false;
                    for g in 0..groups {
                        let at: [usize; GROUP] = from_fn(|b| (GROUP * g + b) * lanes);
                        seen |= group::<GROUP>(t, start, at, at.map(|at| out.add(at)));
                    }
                    for b in groups * GROUP..blocks {
                        seen |= group::<1>(t, start, [b * lanes], [out.add(b * lanes)]);
                    }
                    let end = blocks * lanes;
                    for (j, d) in dst[end..].iter_mut().enumerate() {
                        seen |= super::super::block::<1, true>(
                            t,
                            start + end + j,
                            std::array::from_mut(d),
                        );
                    }
                    seen
                }
            }
        };
    }

    #[cfg(target_arch = "x86_64")]
    pass!(avx512, Avx512, "avx512f,avx512dq,avx512vl,fma");
    #[cfg(target_arch = "x86_64")]
    pass!(avx2, Avx2, "avx2,fma");
    #[cfg(target_arch = "aarch64")]
    pass!(neon, Neon, "neon");

    /// Eq. 14's vector pass at the level the kernels run at ([`wide`](avx2::wide) of that
    /// level): whether a raster value read was NaN or infinite, or `None` at x86-64's
    /// portable level (no vector level; aarch64's portable level has NEON in its baseline).
    #[inline]
    pub(super) fn pass(t: &DrivingSpaceTerms, start: usize, dst: &mut [f32]) -> Option<bool> {
        #[cfg(target_arch = "aarch64")]
        {
            // SAFETY: NEON is in aarch64's baseline.
            Some(unsafe { neon::wide(t, start, dst) })
        }
        #[cfg(target_arch = "x86_64")]
        {
            use crate::kernels::Isa;
            match crate::kernels::isa::level() {
                // SAFETY: the CPU has the features of the level's pass.
                Isa::Avx512 => Some(unsafe { avx512::wide(t, start, dst) }),
                Isa::Avx2 => Some(unsafe { avx2::wide(t, start, dst) }),
                Isa::Portable => None,
            }
        }
    }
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
