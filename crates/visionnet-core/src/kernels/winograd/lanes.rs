//! The 16 lanes the Winograd forms compute on, at each instruction-set level: one AVX-512
//! register ([`Avx512`]), or two AVX2 registers side by side ([`Avx2`]) on x86-64; four NEON
//! registers (`Neon`) on aarch64, where NEON is in the target's baseline and the forms run
//! at the portable level.
//!
//! A form is written once, over [`Lanes`]: 16 tiles a vector, the lane masks as `u16`, the
//! lane shuffles its input and output layouts need. Each level's operations are the
//! instructions of that level doing the same IEEE arithmetic lane by lane (add, subtract,
//! fused multiply-add, max as `maxps` chooses), so a form gives the same bits at every
//! level; only [`Lanes::accumulate`], the multiply in the transform domain, is blocked
//! differently, for the registers each level has (32 of 16 lanes, 16 of 8, 32 of 4), with
//! the same sums in the same order. NEON has no masked loads or stores: there a quarter of
//! a mask that is full takes a plain load or store, an empty one none, a partial one goes
//! lane by lane, so that masked-off lanes are never touched, as on the x86 levels.
//!
//! Every operation is `#[inline(always)]`: the driver runs each task inside a
//! `target_feature` frame of its level ([`super::forward`]), and the forms, inlined there,
//! compile to that level's instructions.

#[cfg(target_arch = "aarch64")]
use std::arch::aarch64::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// 16 lanes of `f32` and the operations the forms use on them.
///
/// # Safety
/// Every operation needs the CPU features of its level (AVX-512F, AVX2 and FMA, or NEON), and
/// is meant to be inlined into a frame compiled with them. Pointer arguments follow the
/// intrinsics': `load`/`store` touch 16 floats, the masked forms only the lanes of the mask
/// (the others may lie outside any allocation).
pub(crate) trait Lanes: Copy {
    /// One vector of 16 lanes.
    type V: Copy;

    /// Whether this CPU has the level's features.
    #[cfg(test)]
    fn available() -> bool;
    /// A lane permutation prepared for [`Lanes::permute_zeroed`].
    type Index: Copy;

    unsafe fn zero() -> Self::V;
    unsafe fn splat(x: f32) -> Self::V;
    unsafe fn load(p: *const f32) -> Self::V;
    unsafe fn store(p: *mut f32, v: Self::V);
    /// The lanes of `mask` from `p`, zero elsewhere (the others not read).
    unsafe fn load_zeroed(mask: u16, p: *const f32) -> Self::V;
    /// The lanes of `mask` from `p`, `v`'s elsewhere (the others not read).
    unsafe fn load_onto(v: Self::V, mask: u16, p: *const f32) -> Self::V;
    /// Stores the lanes of `mask` only.
    unsafe fn store_lanes(p: *mut f32, mask: u16, v: Self::V);
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
    /// `max(a, b)` as the `maxps` instruction: `b` where either is NaN.
    unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
    /// `a * b + c`, rounded once.
    unsafe fn mul_add(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// `c - a * b`, rounded once.
    unsafe fn neg_mul_add(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// `v` in the lanes of `mask`, zero elsewhere.
    unsafe fn keep(mask: u16, v: Self::V) -> Self::V;
    /// `v` where `v > d` or `v` is NaN, else `d`: the running max of Eq. 16
    /// ([`crate::kernels::pool::max_over_agents`]), lane by lane.
    unsafe fn running_max(d: Self::V, v: Self::V) -> Self::V;
    /// The even and odd lanes of the 32 values `a ‖ b`: `(x0 x2 … x30, x1 x3 … x31)`.
    unsafe fn split_parity(a: Self::V, b: Self::V) -> (Self::V, Self::V);
    /// `a` and `b` lane by lane: `(a0 b0 a1 b1 … a7 b7, a8 b8 … a15 b15)`.
    unsafe fn interleave(a: Self::V, b: Self::V) -> (Self::V, Self::V);
    /// `a` and `b` by pairs of lanes: `(a01 b01 a23 b23 … a67 b67, a89 b89 … a1415 b1415)`.
    unsafe fn interleave_pairs(a: Self::V, b: Self::V) -> (Self::V, Self::V);
    /// `(before15, x0, x1, …, x14)`: `x` one lane up, the last lane of `before` into lane 0.
    unsafe fn shift_up(x: Self::V, before: Self::V) -> Self::V;
    /// `(x1, …, x15, after0)`: `x` one lane down, the first lane of `after` into lane 15.
    unsafe fn shift_down(x: Self::V, after: Self::V) -> Self::V;
    /// A permutation of 32 lanes: lane `l` of the result takes lane `index[l]` of `lo ‖ hi`.
    unsafe fn index(index: &[i32; 16]) -> Self::Index;
    /// Lane `l` is lane `index[l]` of `lo ‖ hi` where `mask` has it, zero elsewhere.
    unsafe fn permute_zeroed(mask: u16, lo: Self::V, index: Self::Index, hi: Self::V) -> Self::V;

    /// For `blocks` consecutive channel blocks of width `CB` and `R` registers of 16 tiles:
    /// `M += U ⊙ V` per component over the `k` input channels `ci0..ci0 + k` of `v[r]` (as
    /// written by an input transform), component `e` of `U` and `M` taking component
    /// `vmap[e]` of `V`; `m[r]` is register `r`'s `M` of the first block,
    /// `[component][CB][16]`, overwritten instead when `first`. Each register's and block's
    /// sums are the same, in the same order (over `kc`, one fused multiply-add each),
    /// whatever `R`, `blocks` and the level.
    ///
    /// # Safety
    /// The level's features; `u` the first block's packed weights (`vmap.len()` components
    /// for `cin` channels; the next block's `CB * cin * vmap.len()` floats on), each `v[r]`
    /// as many components as `vmap` names for `k` channels, each `m[r]` must hold
    /// `blocks * vmap.len() * CB * 16` floats.
    #[allow(clippy::too_many_arguments)]
    unsafe fn accumulate<const CB: usize, const R: usize>(
        blocks: usize,
        v: [*const f32; R],
        u: *const f32,
        cin: usize,
        ci0: usize,
        k: usize,
        m: [*mut f32; R],
        first: bool,
        vmap: &[usize],
    );

    /// The 16 lanes as an array (for tests).
    #[cfg(test)]
    unsafe fn to_array(v: Self::V) -> [f32; 16] {
        let mut out = [0.0f32; 16];
        Self::store(out.as_mut_ptr(), v);
        out
    }
}

/// Runs the generic test function `$check::<L>()` at every level of [`Lanes`] this CPU
/// has: AVX-512 and AVX2 where present on x86-64, NEON on aarch64.
#[cfg(test)]
macro_rules! at_every_level {
    ($check:ident) => {{
        #[cfg(target_arch = "x86_64")]
        {
            use $crate::kernels::winograd::lanes::{Avx2, Avx512, Lanes};
            if <Avx512 as Lanes>::available() {
                $check::<Avx512>();
            }
            if <Avx2 as Lanes>::available() {
                $check::<Avx2>();
            }
        }
        #[cfg(target_arch = "aarch64")]
        $check::<$crate::kernels::winograd::lanes::Neon>();
    }};
}
#[cfg(test)]
pub(crate) use at_every_level;

/// The AVX-512 level: one `zmm` register a vector.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx512;

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx512 {
    type V = __m512;
    type Index = __m512i;

    #[cfg(test)]
    fn available() -> bool {
        is_x86_feature_detected!("avx512f")
    }

    #[inline(always)]
    unsafe fn zero() -> __m512 {
        _mm512_setzero_ps()
    }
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
    unsafe fn load_zeroed(mask: u16, p: *const f32) -> __m512 {
        _mm512_maskz_loadu_ps(mask, p)
    }
    #[inline(always)]
    unsafe fn load_onto(v: __m512, mask: u16, p: *const f32) -> __m512 {
        _mm512_mask_loadu_ps(v, mask, p)
    }
    #[inline(always)]
    unsafe fn store_lanes(p: *mut f32, mask: u16, v: __m512) {
        _mm512_mask_storeu_ps(p, mask, v)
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
    unsafe fn max(a: __m512, b: __m512) -> __m512 {
        _mm512_max_ps(a, b)
    }
    #[inline(always)]
    unsafe fn mul_add(a: __m512, b: __m512, c: __m512) -> __m512 {
        _mm512_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn neg_mul_add(a: __m512, b: __m512, c: __m512) -> __m512 {
        _mm512_fnmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn keep(mask: u16, v: __m512) -> __m512 {
        _mm512_maskz_mov_ps(mask, v)
    }
    #[inline(always)]
    unsafe fn running_max(d: __m512, v: __m512) -> __m512 {
        let take =
            _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, d) | _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v);
        _mm512_mask_blend_ps(take, d, v)
    }
    #[inline(always)]
    unsafe fn split_parity(a: __m512, b: __m512) -> (__m512, __m512) {
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
        (
            _mm512_permutex2var_ps(a, even, b),
            _mm512_permutex2var_ps(a, odd, b),
        )
    }
    #[inline(always)]
    unsafe fn interleave(a: __m512, b: __m512) -> (__m512, __m512) {
        let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
        let hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
        (
            _mm512_permutex2var_ps(a, lo, b),
            _mm512_permutex2var_ps(a, hi, b),
        )
    }
    #[inline(always)]
    unsafe fn interleave_pairs(a: __m512, b: __m512) -> (__m512, __m512) {
        let lo = _mm512_setr_epi64(0, 8, 1, 9, 2, 10, 3, 11);
        let hi = _mm512_setr_epi64(4, 12, 5, 13, 6, 14, 7, 15);
        let pd = |i: __m512i| {
            _mm512_castpd_ps(_mm512_permutex2var_pd(
                _mm512_castps_pd(a),
                i,
                _mm512_castps_pd(b),
            ))
        };
        (pd(lo), pd(hi))
    }
    #[inline(always)]
    unsafe fn shift_up(x: __m512, before: __m512) -> __m512 {
        _mm512_castsi512_ps(_mm512_alignr_epi32::<15>(
            _mm512_castps_si512(x),
            _mm512_castps_si512(before),
        ))
    }
    #[inline(always)]
    unsafe fn shift_down(x: __m512, after: __m512) -> __m512 {
        _mm512_castsi512_ps(_mm512_alignr_epi32::<1>(
            _mm512_castps_si512(after),
            _mm512_castps_si512(x),
        ))
    }
    #[inline(always)]
    unsafe fn index(index: &[i32; 16]) -> __m512i {
        _mm512_loadu_si512(index.as_ptr().cast())
    }
    #[inline(always)]
    unsafe fn permute_zeroed(mask: u16, lo: __m512, index: __m512i, hi: __m512) -> __m512 {
        _mm512_maskz_permutex2var_ps(mask, lo, index, hi)
    }

    #[inline(always)]
    #[allow(clippy::needless_range_loop)]
    unsafe fn accumulate<const CB: usize, const R: usize>(
        blocks: usize,
        v: [*const f32; R],
        u: *const f32,
        cin: usize,
        ci0: usize,
        k: usize,
        m: [*mut f32; R],
        first: bool,
        vmap: &[usize],
    ) {
        // Each weight is broadcast once for the `R` registers (the driver runs two: half the
        // weight loads per product), and each component goes through all the blocks before
        // the next (its `V` read from L1 by all but the first).
        let zero = _mm512_setzero_ps();
        let products = vmap.len();
        for (e, &ve_index) in vmap.iter().enumerate() {
            let ve = v.map(|v| v.add(ve_index * k * 16));
            for b in 0..blocks {
                let ue = u.add(b * CB * cin * products + (e * cin + ci0) * CB);
                let me = m.map(|m| m.add(b * CB * products * 16 + e * CB * 16));
                // Accumulators in registers, loaded and stored once per chunk.
                let mut acc = [[zero; CB]; R];
                if !first {
                    for (r, acc) in acc.iter_mut().enumerate() {
                        for (c, a) in acc.iter_mut().enumerate() {
                            *a = _mm512_loadu_ps(me[r].add(c * 16));
                        }
                    }
                }
                for kc in 0..k {
                    let mut x = [zero; R];
                    for r in 0..R {
                        x[r] = _mm512_loadu_ps(ve[r].add(kc * 16));
                    }
                    let uc = ue.add(kc * CB);
                    for c in 0..CB {
                        let wc = _mm512_set1_ps(*uc.add(c));
                        for r in 0..R {
                            acc[r][c] = _mm512_fmadd_ps(x[r], wc, acc[r][c]);
                        }
                    }
                }
                for (r, acc) in acc.iter().enumerate() {
                    for (c, a) in acc.iter().enumerate() {
                        _mm512_storeu_ps(me[r].add(c * 16), *a);
                    }
                }
            }
        }
    }
}

/// `[f(0), f(1)]` for the two halves of an AVX2 vector, written out: a closure (as
/// `std::array::from_fn` takes) would not be compiled for the level's frame unless inlined.
#[cfg(target_arch = "x86_64")]
macro_rules! halves {
    (|$i:ident| $e:expr) => {
        [
            {
                let $i = 0;
                $e
            },
            {
                let $i = 1;
                $e
            },
        ]
    };
}

/// The AVX2 level: two `ymm` registers a vector, lanes 0..8 and 8..16.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx2;

/// The lane masks of the two halves of a `u16` mask, as AVX2's masked loads and stores take
/// them (all bits of a lane set where it is in the mask).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn half_masks(mask: u16) -> [__m256i; 2] {
    [half_mask(mask & 0xff), half_mask(mask >> 8)]
}

/// The lane mask of the 8 bits `bits` (all bits of a lane set where its bit is).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn half_mask(bits: u16) -> __m256i {
    let lanes = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    let m = _mm256_set1_epi32(i32::from(bits & 0xff));
    _mm256_cmpeq_epi32(_mm256_and_si256(m, lanes), lanes)
}

/// The 8 floats at `p` where `bits` has their lane, zero elsewhere: a plain load where all
/// 8 are wanted, none where none is (`p` then need not point anywhere).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn load_half(bits: u16, p: *const f32) -> __m256 {
    match bits {
        0xff => _mm256_loadu_ps(p),
        0 => _mm256_setzero_ps(),
        _ => _mm256_maskload_ps(p, half_mask(bits)),
    }
}

/// `v` with the lanes that `bits` has replaced by the floats at `p`, as [`load_half`] reads
/// them.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn load_half_onto(v: __m256, bits: u16, p: *const f32) -> __m256 {
    match bits {
        0xff => _mm256_loadu_ps(p),
        0 => v,
        _ => {
            let m = half_mask(bits);
            _mm256_blendv_ps(v, _mm256_maskload_ps(p, m), _mm256_castsi256_ps(m))
        }
    }
}

/// Stores the lanes of `v` that `bits` has at `p`, as [`load_half`] reads them.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn store_half(bits: u16, p: *mut f32, v: __m256) {
    match bits {
        0xff => _mm256_storeu_ps(p, v),
        0 => {}
        _ => _mm256_maskstore_ps(p, half_mask(bits), v),
    }
}

/// Rotates the 8 lanes of `x` one up (`x7, x0, …, x6`).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn rotate_up(x: __m256) -> __m256 {
    _mm256_permutevar8x32_ps(x, _mm256_setr_epi32(7, 0, 1, 2, 3, 4, 5, 6))
}

/// Rotates the 8 lanes of `x` one down (`x1, …, x7, x0`).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn rotate_down(x: __m256) -> __m256 {
    _mm256_permutevar8x32_ps(x, _mm256_setr_epi32(1, 2, 3, 4, 5, 6, 7, 0))
}

/// The even and odd lanes of the 16 values `a ‖ b` (8 lanes each).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn split_parity_8(a: __m256, b: __m256) -> (__m256, __m256) {
    // Per 128-bit half: (a0 a2 b0 b2 | a4 a6 b4 b6); the 64-bit quarters reordered 0, 2, 1, 3.
    let even = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
    let odd = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
    let order =
        |x: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(x)));
    (order(even), order(odd))
}

/// `a` and `b` (8 lanes each) lane by lane: `(a0 b0 … a3 b3, a4 b4 … a7 b7)`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn interleave_8(a: __m256, b: __m256) -> (__m256, __m256) {
    let (lo, hi) = (_mm256_unpacklo_ps(a, b), _mm256_unpackhi_ps(a, b));
    (
        _mm256_permute2f128_ps::<0x20>(lo, hi),
        _mm256_permute2f128_ps::<0x31>(lo, hi),
    )
}

/// `a` and `b` (4 pairs of lanes each) by pairs: `(a01 b01 a23 b23, a45 b45 a67 b67)`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn interleave_pairs_8(a: __m256, b: __m256) -> (__m256, __m256) {
    let (a, b) = (_mm256_castps_pd(a), _mm256_castps_pd(b));
    let (lo, hi) = (_mm256_unpacklo_pd(a, b), _mm256_unpackhi_pd(a, b));
    (
        _mm256_castpd_ps(_mm256_permute2f128_pd::<0x20>(lo, hi)),
        _mm256_castpd_ps(_mm256_permute2f128_pd::<0x31>(lo, hi)),
    )
}

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx2 {
    type V = [__m256; 2];
    /// The index of each half, shifted so that bit 3 (which half of `lo` or `hi`) and bit 4
    /// (`lo` or `hi`) are the sign bits `blendv` reads: `(index, index << 28, index << 27)`.
    type Index = [[__m256i; 3]; 2];

    #[cfg(test)]
    fn available() -> bool {
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }

    #[inline(always)]
    unsafe fn zero() -> [__m256; 2] {
        [_mm256_setzero_ps(); 2]
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> [__m256; 2] {
        [_mm256_set1_ps(x); 2]
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> [__m256; 2] {
        [_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))]
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: [__m256; 2]) {
        _mm256_storeu_ps(p, v[0]);
        _mm256_storeu_ps(p.add(8), v[1]);
    }
    #[inline(always)]
    unsafe fn load_zeroed(mask: u16, p: *const f32) -> [__m256; 2] {
        // Masked-off lanes are not read (nor fault), so the addresses may lie outside. A
        // half whose mask is full or empty takes a plain load or none: `vmaskmovps` costs
        // several times a plain move on AMD's cores, and most tiles are interior.
        [
            load_half(mask & 0xff, p),
            load_half(mask >> 8, p.wrapping_add(8)),
        ]
    }
    #[inline(always)]
    unsafe fn load_onto(v: [__m256; 2], mask: u16, p: *const f32) -> [__m256; 2] {
        [
            load_half_onto(v[0], mask & 0xff, p),
            load_half_onto(v[1], mask >> 8, p.wrapping_add(8)),
        ]
    }
    #[inline(always)]
    unsafe fn store_lanes(p: *mut f32, mask: u16, v: [__m256; 2]) {
        // As `load_zeroed`: a full half is a plain store, an empty one none.
        store_half(mask & 0xff, p, v[0]);
        store_half(mask >> 8, p.wrapping_add(8), v[1]);
    }
    #[inline(always)]
    unsafe fn add(a: [__m256; 2], b: [__m256; 2]) -> [__m256; 2] {
        [_mm256_add_ps(a[0], b[0]), _mm256_add_ps(a[1], b[1])]
    }
    #[inline(always)]
    unsafe fn sub(a: [__m256; 2], b: [__m256; 2]) -> [__m256; 2] {
        [_mm256_sub_ps(a[0], b[0]), _mm256_sub_ps(a[1], b[1])]
    }
    #[inline(always)]
    unsafe fn max(a: [__m256; 2], b: [__m256; 2]) -> [__m256; 2] {
        [_mm256_max_ps(a[0], b[0]), _mm256_max_ps(a[1], b[1])]
    }
    #[inline(always)]
    unsafe fn mul_add(a: [__m256; 2], b: [__m256; 2], c: [__m256; 2]) -> [__m256; 2] {
        [
            _mm256_fmadd_ps(a[0], b[0], c[0]),
            _mm256_fmadd_ps(a[1], b[1], c[1]),
        ]
    }
    #[inline(always)]
    unsafe fn neg_mul_add(a: [__m256; 2], b: [__m256; 2], c: [__m256; 2]) -> [__m256; 2] {
        [
            _mm256_fnmadd_ps(a[0], b[0], c[0]),
            _mm256_fnmadd_ps(a[1], b[1], c[1]),
        ]
    }
    #[inline(always)]
    unsafe fn keep(mask: u16, v: [__m256; 2]) -> [__m256; 2] {
        let m = half_masks(mask);
        halves!(|i| _mm256_and_ps(v[i], _mm256_castsi256_ps(m[i])))
    }
    #[inline(always)]
    unsafe fn running_max(d: [__m256; 2], v: [__m256; 2]) -> [__m256; 2] {
        halves!(|i| {
            let take = _mm256_or_ps(
                _mm256_cmp_ps::<_CMP_GT_OQ>(v[i], d[i]),
                _mm256_cmp_ps::<_CMP_UNORD_Q>(v[i], v[i]),
            );
            _mm256_blendv_ps(d[i], v[i], take)
        })
    }
    #[inline(always)]
    unsafe fn split_parity(a: [__m256; 2], b: [__m256; 2]) -> ([__m256; 2], [__m256; 2]) {
        let (ae, ao) = split_parity_8(a[0], a[1]);
        let (be, bo) = split_parity_8(b[0], b[1]);
        ([ae, be], [ao, bo])
    }
    #[inline(always)]
    unsafe fn interleave(a: [__m256; 2], b: [__m256; 2]) -> ([__m256; 2], [__m256; 2]) {
        let (l0, l1) = interleave_8(a[0], b[0]);
        let (h0, h1) = interleave_8(a[1], b[1]);
        ([l0, l1], [h0, h1])
    }
    #[inline(always)]
    unsafe fn interleave_pairs(a: [__m256; 2], b: [__m256; 2]) -> ([__m256; 2], [__m256; 2]) {
        let (l0, l1) = interleave_pairs_8(a[0], b[0]);
        let (h0, h1) = interleave_pairs_8(a[1], b[1]);
        ([l0, l1], [h0, h1])
    }
    #[inline(always)]
    unsafe fn shift_up(x: [__m256; 2], before: [__m256; 2]) -> [__m256; 2] {
        let (x0, x1) = (rotate_up(x[0]), rotate_up(x[1]));
        [
            _mm256_blend_ps::<1>(x0, rotate_up(before[1])),
            _mm256_blend_ps::<1>(x1, x0),
        ]
    }
    #[inline(always)]
    unsafe fn shift_down(x: [__m256; 2], after: [__m256; 2]) -> [__m256; 2] {
        let (x0, x1) = (rotate_down(x[0]), rotate_down(x[1]));
        [
            _mm256_blend_ps::<0x80>(x0, x1),
            _mm256_blend_ps::<0x80>(x1, rotate_down(after[0])),
        ]
    }
    #[inline(always)]
    unsafe fn index(index: &[i32; 16]) -> [[__m256i; 3]; 2] {
        halves!(|i| {
            let idx = _mm256_loadu_si256(index.as_ptr().add(8 * i).cast());
            [
                idx,
                _mm256_slli_epi32::<28>(idx),
                _mm256_slli_epi32::<27>(idx),
            ]
        })
    }
    #[inline(always)]
    unsafe fn permute_zeroed(
        mask: u16,
        lo: [__m256; 2],
        index: [[__m256i; 3]; 2],
        hi: [__m256; 2],
    ) -> [__m256; 2] {
        let picked: [__m256; 2] = halves!(|i| {
            let [idx, bit3, bit4] = index[i];
            // `permutevar8x32` reads the index's low 3 bits; bit 3 picks the half, bit 4 the
            // source.
            let from = |v: [__m256; 2]| {
                _mm256_blendv_ps(
                    _mm256_permutevar8x32_ps(v[0], idx),
                    _mm256_permutevar8x32_ps(v[1], idx),
                    _mm256_castsi256_ps(bit3),
                )
            };
            _mm256_blendv_ps(from(lo), from(hi), _mm256_castsi256_ps(bit4))
        });
        Self::keep(mask, picked)
    }

    #[inline(always)]
    unsafe fn accumulate<const CB: usize, const R: usize>(
        blocks: usize,
        v: [*const f32; R],
        u: *const f32,
        cin: usize,
        ci0: usize,
        k: usize,
        m: [*mut f32; R],
        first: bool,
        vmap: &[usize],
    ) {
        // Sixteen registers: one register of tiles (two `ymm`) at a time, and the block's
        // channels in runs of at most `RUN`, their accumulators (two `ymm` each), the tiles
        // and the broadcast weight fitting together.
        const RUN: usize = 6;
        let products = vmap.len();
        for (e, &ve_index) in vmap.iter().enumerate() {
            for b in 0..blocks {
                let ue = u.add(b * CB * cin * products + (e * cin + ci0) * CB);
                for r in 0..R {
                    let ve = v[r].add(ve_index * k * 16);
                    let me = m[r].add(b * CB * products * 16 + e * CB * 16);
                    for c0 in (0..CB).step_by(RUN) {
                        accumulate_run::<RUN, CB>(c0, CB.min(c0 + RUN) - c0, ve, ue, k, me, first);
                    }
                }
            }
        }
    }
}

/// `n <= RUN` channels `c0..c0 + n` of a block of width `CB` of [`Avx2::accumulate`]: the
/// sums over the `k` channels of one component and one register of tiles `ve`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn accumulate_run<const RUN: usize, const CB: usize>(
    c0: usize,
    n: usize,
    ve: *const f32,
    ue: *const f32,
    k: usize,
    me: *mut f32,
    first: bool,
) {
    let zero = _mm256_setzero_ps();
    let mut acc = [[zero; 2]; RUN];
    if !first {
        for (c, a) in acc.iter_mut().enumerate().take(n) {
            let at = me.add((c0 + c) * 16);
            *a = [_mm256_loadu_ps(at), _mm256_loadu_ps(at.add(8))];
        }
    }
    for kc in 0..k {
        let x = [
            _mm256_loadu_ps(ve.add(kc * 16)),
            _mm256_loadu_ps(ve.add(kc * 16 + 8)),
        ];
        let uc = ue.add(kc * CB + c0);
        for (c, a) in acc.iter_mut().enumerate().take(n) {
            let wc = _mm256_broadcast_ss(&*uc.add(c));
            a[0] = _mm256_fmadd_ps(x[0], wc, a[0]);
            a[1] = _mm256_fmadd_ps(x[1], wc, a[1]);
        }
    }
    for (c, a) in acc.iter().enumerate().take(n) {
        let at = me.add((c0 + c) * 16);
        _mm256_storeu_ps(at, a[0]);
        _mm256_storeu_ps(at.add(8), a[1]);
    }
}

/// `[f(0), f(1), f(2), f(3)]` for the four quarters of a NEON vector, written out.
#[cfg(target_arch = "aarch64")]
macro_rules! quarters {
    (|$i:ident| $e:expr) => {
        [
            {
                let $i = 0;
                $e
            },
            {
                let $i = 1;
                $e
            },
            {
                let $i = 2;
                $e
            },
            {
                let $i = 3;
                $e
            },
        ]
    };
}

/// The NEON level (aarch64, in its baseline, so the portable level there): four `q`
/// registers a vector, lanes 0..4, 4..8, 8..12 and 12..16.
///
/// NEON has no masked loads or stores: a quarter whose mask is full takes a plain load or
/// store, an empty one none, and a partial one goes lane by lane, so that the masked-off
/// lanes are never read or written. `max` is a compare and a select (`b` where `a > b` is
/// false, so where either is NaN, as `maxps`), not `fmax`, which returns the number.
#[cfg(target_arch = "aarch64")]
#[derive(Clone, Copy)]
pub(crate) struct Neon;

/// The 4 bits of quarter `q` of a `u16` lane mask.
#[cfg(target_arch = "aarch64")]
#[inline(always)]
fn quarter_bits(mask: u16, q: usize) -> u16 {
    (mask >> (4 * q)) & 0xf
}

/// The lane mask of the 4 bits `bits` (all bits of a lane set where its bit is).
#[cfg(target_arch = "aarch64")]
#[inline(always)]
unsafe fn quarter_mask(bits: u16) -> uint32x4_t {
    const LANES: [u32; 4] = [1, 2, 4, 8];
    vtstq_u32(vdupq_n_u32(u32::from(bits)), vld1q_u32(LANES.as_ptr()))
}

/// `v` with the lanes that `bits` has replaced by the floats at `p`: a plain load where all 4
/// are wanted, none where none is, else lane by lane (the other lanes' addresses not read,
/// so `p` may point anywhere they are).
#[cfg(target_arch = "aarch64")]
#[inline(always)]
unsafe fn load_quarter_onto(v: float32x4_t, bits: u16, p: *const f32) -> float32x4_t {
    match bits {
        0xf => vld1q_f32(p),
        0 => v,
        _ => {
            let mut lanes = [0.0f32; 4];
            vst1q_f32(lanes.as_mut_ptr(), v);
            for (l, x) in lanes.iter_mut().enumerate() {
                if bits & (1 << l) != 0 {
                    *x = *p.wrapping_add(l);
                }
            }
            vld1q_f32(lanes.as_ptr())
        }
    }
}

/// Stores the lanes of `v` that `bits` has at `p`, as [`load_quarter_onto`] reads them.
#[cfg(target_arch = "aarch64")]
#[inline(always)]
unsafe fn store_quarter(bits: u16, p: *mut f32, v: float32x4_t) {
    match bits {
        0xf => vst1q_f32(p, v),
        0 => {}
        _ => {
            let mut lanes = [0.0f32; 4];
            vst1q_f32(lanes.as_mut_ptr(), v);
            for (l, &x) in lanes.iter().enumerate() {
                if bits & (1 << l) != 0 {
                    *p.wrapping_add(l) = x;
                }
            }
        }
    }
}

#[cfg(target_arch = "aarch64")]
impl Lanes for Neon {
    type V = [float32x4_t; 4];
    /// The byte indices of each quarter into the 128 bytes of `lo ‖ hi`, for `tbl`: lanes of
    /// `lo` in bytes 0..64, of `hi` in 64..128.
    type Index = [uint8x16_t; 4];

    #[cfg(test)]
    fn available() -> bool {
        true
    }

    #[inline(always)]
    unsafe fn zero() -> [float32x4_t; 4] {
        [vdupq_n_f32(0.0); 4]
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> [float32x4_t; 4] {
        [vdupq_n_f32(x); 4]
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> [float32x4_t; 4] {
        quarters!(|q| vld1q_f32(p.add(4 * q)))
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: [float32x4_t; 4]) {
        vst1q_f32(p, v[0]);
        vst1q_f32(p.add(4), v[1]);
        vst1q_f32(p.add(8), v[2]);
        vst1q_f32(p.add(12), v[3]);
    }
    #[inline(always)]
    unsafe fn load_zeroed(mask: u16, p: *const f32) -> [float32x4_t; 4] {
        // Masked-off lanes are not read, so their addresses may lie outside.
        let zero = vdupq_n_f32(0.0);
        quarters!(|q| load_quarter_onto(zero, quarter_bits(mask, q), p.wrapping_add(4 * q)))
    }
    #[inline(always)]
    unsafe fn load_onto(v: [float32x4_t; 4], mask: u16, p: *const f32) -> [float32x4_t; 4] {
        quarters!(|q| load_quarter_onto(v[q], quarter_bits(mask, q), p.wrapping_add(4 * q)))
    }
    #[inline(always)]
    unsafe fn store_lanes(p: *mut f32, mask: u16, v: [float32x4_t; 4]) {
        for (q, &vq) in v.iter().enumerate() {
            store_quarter(quarter_bits(mask, q), p.wrapping_add(4 * q), vq);
        }
    }
    #[inline(always)]
    unsafe fn add(a: [float32x4_t; 4], b: [float32x4_t; 4]) -> [float32x4_t; 4] {
        quarters!(|q| vaddq_f32(a[q], b[q]))
    }
    #[inline(always)]
    unsafe fn sub(a: [float32x4_t; 4], b: [float32x4_t; 4]) -> [float32x4_t; 4] {
        quarters!(|q| vsubq_f32(a[q], b[q]))
    }
    #[inline(always)]
    unsafe fn max(a: [float32x4_t; 4], b: [float32x4_t; 4]) -> [float32x4_t; 4] {
        // `a` where `a > b`, else `b` (so `b` where either is NaN), as `maxps`.
        quarters!(|q| vbslq_f32(vcgtq_f32(a[q], b[q]), a[q], b[q]))
    }
    #[inline(always)]
    unsafe fn mul_add(
        a: [float32x4_t; 4],
        b: [float32x4_t; 4],
        c: [float32x4_t; 4],
    ) -> [float32x4_t; 4] {
        quarters!(|q| vfmaq_f32(c[q], a[q], b[q]))
    }
    #[inline(always)]
    unsafe fn neg_mul_add(
        a: [float32x4_t; 4],
        b: [float32x4_t; 4],
        c: [float32x4_t; 4],
    ) -> [float32x4_t; 4] {
        quarters!(|q| vfmsq_f32(c[q], a[q], b[q]))
    }
    #[inline(always)]
    unsafe fn keep(mask: u16, v: [float32x4_t; 4]) -> [float32x4_t; 4] {
        quarters!(|q| {
            let m = quarter_mask(quarter_bits(mask, q));
            vreinterpretq_f32_u32(vandq_u32(vreinterpretq_u32_f32(v[q]), m))
        })
    }
    #[inline(always)]
    unsafe fn running_max(d: [float32x4_t; 4], v: [float32x4_t; 4]) -> [float32x4_t; 4] {
        quarters!(|q| {
            let nan = vmvnq_u32(vceqq_f32(v[q], v[q]));
            let take = vorrq_u32(vcgtq_f32(v[q], d[q]), nan);
            vbslq_f32(take, v[q], d[q])
        })
    }
    #[inline(always)]
    unsafe fn split_parity(
        a: [float32x4_t; 4],
        b: [float32x4_t; 4],
    ) -> ([float32x4_t; 4], [float32x4_t; 4]) {
        let src = [a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]];
        (
            quarters!(|q| vuzp1q_f32(src[2 * q], src[2 * q + 1])),
            quarters!(|q| vuzp2q_f32(src[2 * q], src[2 * q + 1])),
        )
    }
    #[inline(always)]
    unsafe fn interleave(
        a: [float32x4_t; 4],
        b: [float32x4_t; 4],
    ) -> ([float32x4_t; 4], [float32x4_t; 4]) {
        let lanes = |i: usize| {
            [
                vzip1q_f32(a[i], b[i]),
                vzip2q_f32(a[i], b[i]),
                vzip1q_f32(a[i + 1], b[i + 1]),
                vzip2q_f32(a[i + 1], b[i + 1]),
            ]
        };
        (lanes(0), lanes(2))
    }
    #[inline(always)]
    unsafe fn interleave_pairs(
        a: [float32x4_t; 4],
        b: [float32x4_t; 4],
    ) -> ([float32x4_t; 4], [float32x4_t; 4]) {
        let (a, b) = (
            a.map(|x| vreinterpretq_f64_f32(x)),
            b.map(|x| vreinterpretq_f64_f32(x)),
        );
        let pairs = |i: usize| {
            [
                vreinterpretq_f32_f64(vzip1q_f64(a[i], b[i])),
                vreinterpretq_f32_f64(vzip2q_f64(a[i], b[i])),
                vreinterpretq_f32_f64(vzip1q_f64(a[i + 1], b[i + 1])),
                vreinterpretq_f32_f64(vzip2q_f64(a[i + 1], b[i + 1])),
            ]
        };
        (pairs(0), pairs(2))
    }
    #[inline(always)]
    unsafe fn shift_up(x: [float32x4_t; 4], before: [float32x4_t; 4]) -> [float32x4_t; 4] {
        [
            vextq_f32::<3>(before[3], x[0]),
            vextq_f32::<3>(x[0], x[1]),
            vextq_f32::<3>(x[1], x[2]),
            vextq_f32::<3>(x[2], x[3]),
        ]
    }
    #[inline(always)]
    unsafe fn shift_down(x: [float32x4_t; 4], after: [float32x4_t; 4]) -> [float32x4_t; 4] {
        [
            vextq_f32::<1>(x[0], x[1]),
            vextq_f32::<1>(x[1], x[2]),
            vextq_f32::<1>(x[2], x[3]),
            vextq_f32::<1>(x[3], after[0]),
        ]
    }
    #[inline(always)]
    unsafe fn index(index: &[i32; 16]) -> [uint8x16_t; 4] {
        // Lane `l` takes float `index[l] % 32` of `lo ‖ hi`: its four bytes.
        let mut bytes = [0u8; 64];
        for (l, &i) in index.iter().enumerate() {
            let first = 4 * (i as u8 & 31);
            for (k, b) in bytes[4 * l..4 * l + 4].iter_mut().enumerate() {
                *b = first + k as u8;
            }
        }
        quarters!(|q| vld1q_u8(bytes.as_ptr().add(16 * q)))
    }
    #[inline(always)]
    unsafe fn permute_zeroed(
        mask: u16,
        lo: [float32x4_t; 4],
        index: [uint8x16_t; 4],
        hi: [float32x4_t; 4],
    ) -> [float32x4_t; 4] {
        let table = |v: [float32x4_t; 4]| {
            uint8x16x4_t(
                vreinterpretq_u8_f32(v[0]),
                vreinterpretq_u8_f32(v[1]),
                vreinterpretq_u8_f32(v[2]),
                vreinterpretq_u8_f32(v[3]),
            )
        };
        let (lo, hi) = (table(lo), table(hi));
        // `tbl` gives zero for an index past its 64 bytes: the bytes of `lo` from the first
        // lookup, those of `hi` (64 less, wrapping) from the second.
        let past_lo = vdupq_n_u8(64);
        let picked = quarters!(|q| {
            let from_lo = vqtbl4q_u8(lo, index[q]);
            let from_hi = vqtbl4q_u8(hi, vsubq_u8(index[q], past_lo));
            vreinterpretq_f32_u8(vorrq_u8(from_lo, from_hi))
        });
        Self::keep(mask, picked)
    }

    #[inline(always)]
    unsafe fn accumulate<const CB: usize, const R: usize>(
        blocks: usize,
        v: [*const f32; R],
        u: *const f32,
        cin: usize,
        ci0: usize,
        k: usize,
        m: [*mut f32; R],
        first: bool,
        vmap: &[usize],
    ) {
        // Thirty-two registers: half a register of tiles (lanes 0..8 or 8..16, two `q`) at a
        // time, the block's up to 12 channels' accumulators (two `q` each, 24) in registers,
        // and the weights four to a `q`, each multiplied from its lane.
        let products = vmap.len();
        for (e, &ve_index) in vmap.iter().enumerate() {
            for b in 0..blocks {
                let ue = u.add(b * CB * cin * products + (e * cin + ci0) * CB);
                for r in 0..R {
                    let ve = v[r].add(ve_index * k * 16);
                    let me = m[r].add(b * CB * products * 16 + e * CB * 16);
                    accumulate_half::<CB>(ve, ue, k, me, first);
                    accumulate_half::<CB>(ve.add(8), ue, k, me.add(8), first);
                }
            }
        }
    }
}

/// `acc[c + L] += x * w[L]` (each of the two `q` of `x`, one fused multiply-add) for each
/// lane `L` of `w` with `c + L < n`.
#[cfg(target_arch = "aarch64")]
macro_rules! fma_lanes {
    ($acc:ident, $c:expr, $n:expr, $x:ident, $w:ident; $($l:literal)*) => {
        $(
            if $c + $l < $n {
                let a = &mut $acc[$c + $l];
                a[0] = vfmaq_laneq_f32::<$l>(a[0], $x[0], $w);
                a[1] = vfmaq_laneq_f32::<$l>(a[1], $x[1], $w);
            }
        )*
    };
}

/// The `CB` channels of a block of [`Neon::accumulate`] on 8 lanes of one register of tiles
/// (`ve`, `me` at the first of them; rows of 16 lanes): the sums over the `k` channels of one
/// component, in order.
#[cfg(target_arch = "aarch64")]
#[inline(always)]
unsafe fn accumulate_half<const CB: usize>(
    ve: *const f32,
    ue: *const f32,
    k: usize,
    me: *mut f32,
    first: bool,
) {
    let zero = vdupq_n_f32(0.0);
    let mut acc = [[zero; 2]; CB];
    if !first {
        for (c, a) in acc.iter_mut().enumerate() {
            let at = me.add(c * 16);
            *a = [vld1q_f32(at), vld1q_f32(at.add(4))];
        }
    }
    for kc in 0..k {
        let x = [vld1q_f32(ve.add(kc * 16)), vld1q_f32(ve.add(kc * 16 + 4))];
        let uc = ue.add(kc * CB);
        for g in 0..CB.div_ceil(4) {
            let c = 4 * g;
            // Four weights a `q`; the block's last, partial four copied (the floats past the
            // block's weights are not read).
            let w = if c + 4 <= CB {
                vld1q_f32(uc.add(c))
            } else {
                let mut part = [0.0f32; 4];
                for (j, p) in part.iter_mut().enumerate().take(CB - c) {
                    *p = *uc.add(c + j);
                }
                vld1q_f32(part.as_ptr())
            };
            fma_lanes!(acc, c, CB, x, w; 0 1 2 3);
        }
    }
    for (c, a) in acc.iter().enumerate() {
        let at = me.add(c * 16);
        vst1q_f32(at, a[0]);
        vst1q_f32(at.add(4), a[1]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(seed: u32) -> [f32; 16] {
        std::array::from_fn(|i| {
            ((i as u32).wrapping_mul(2_654_435_761) ^ seed.wrapping_mul(40_503)) as f32 / 1e9 - 2.0
        })
    }

    /// Each operation of level `L` against its definition written out lane by lane (and so
    /// against [`Avx512`]'s instructions, whose definitions they are), on lanes that include
    /// NaNs in either operand and zeros of both signs, with the lane mask `mask`.
    fn lanes_do_what_each_operation_says<L: Lanes>(mask: u16) {
        let (mut a, mut b, c) = (values(1), values(2), values(3));
        a[3] = f32::NAN;
        a[5] = -0.0;
        b[5] = 0.0;
        a[6] = 0.0;
        b[6] = -0.0;
        b[9] = f32::NAN;
        let on = |l: usize| mask & (1 << l) != 0;
        let index: [i32; 16] = std::array::from_fn(|l| ((l * 7 + 3) % 32) as i32);
        let cat: Vec<f32> = a.iter().chain(&b).copied().collect();
        // SAFETY: the CPU has `L`'s level (checked by the caller); every pointer covers 16
        // floats, the masked ones where their masks have lanes.
        unsafe {
            let (va, vb, vc) = (
                L::load(a.as_ptr()),
                L::load(b.as_ptr()),
                L::load(c.as_ptr()),
            );
            let got = |v| L::to_array(v);
            let same = |x: [f32; 16], want: [f32; 16], what: &str| {
                for l in 0..16 {
                    // NaN payloads and signs are not the operations' business.
                    if x[l].is_nan() && want[l].is_nan() {
                        continue;
                    }
                    assert_eq!(
                        x[l].to_bits(),
                        want[l].to_bits(),
                        "{what}, lane {l}, mask {mask:#06x}"
                    );
                }
            };
            let each = |f: &dyn Fn(usize) -> f32| -> [f32; 16] { std::array::from_fn(f) };
            same(got(L::add(va, vb)), each(&|l| a[l] + b[l]), "add");
            same(got(L::sub(va, vb)), each(&|l| a[l] - b[l]), "sub");
            let maxps = |x: f32, y: f32| if x > y { x } else { y };
            same(got(L::max(va, vb)), each(&|l| maxps(a[l], b[l])), "max");
            same(
                got(L::mul_add(va, vb, vc)),
                each(&|l| a[l].mul_add(b[l], c[l])),
                "mul_add",
            );
            let nma = each(&|l| (-a[l]).mul_add(b[l], c[l]));
            same(got(L::neg_mul_add(va, vb, vc)), nma, "neg_mul_add");
            same(
                got(L::keep(mask, va)),
                each(&|l| if on(l) { a[l] } else { 0.0 }),
                "keep",
            );
            let zeroed = L::load_zeroed(mask, a.as_ptr());
            same(
                got(zeroed),
                each(&|l| if on(l) { a[l] } else { 0.0 }),
                "load_zeroed",
            );
            let onto = L::load_onto(vb, mask, a.as_ptr());
            same(
                got(onto),
                each(&|l| if on(l) { a[l] } else { b[l] }),
                "load_onto",
            );
            let mut stored = c;
            L::store_lanes(stored.as_mut_ptr(), mask, va);
            same(
                stored,
                each(&|l| if on(l) { a[l] } else { c[l] }),
                "store_lanes",
            );
            let rmax = |d: f32, v: f32| if v > d || v.is_nan() { v } else { d };
            same(
                got(L::running_max(vb, va)),
                each(&|l| rmax(b[l], a[l])),
                "running_max",
            );
            let (even, odd) = L::split_parity(va, vb);
            same(got(even), each(&|l| cat[2 * l]), "split_parity even");
            same(got(odd), each(&|l| cat[2 * l + 1]), "split_parity odd");
            let (lo, hi) = L::interleave(va, vb);
            let inter = |l: usize| {
                if l.is_multiple_of(2) {
                    a[l / 2]
                } else {
                    b[l / 2]
                }
            };
            same(got(lo), each(&|l| inter(l)), "interleave lo");
            same(got(hi), each(&|l| inter(l + 16)), "interleave hi");
            let (lo, hi) = L::interleave_pairs(va, vb);
            let pairs = |l: usize| {
                let (pair, within) = (l / 2, l % 2);
                let src = if pair % 2 == 0 { &a } else { &b };
                src[(pair / 2) * 2 + within]
            };
            same(got(lo), each(&|l| pairs(l)), "interleave_pairs lo");
            same(got(hi), each(&|l| pairs(l + 16)), "interleave_pairs hi");
            let up = each(&|l| if l == 0 { b[15] } else { a[l - 1] });
            same(got(L::shift_up(va, vb)), up, "shift_up");
            let down = each(&|l| if l == 15 { b[0] } else { a[l + 1] });
            same(got(L::shift_down(va, vb)), down, "shift_down");
            let perm = L::permute_zeroed(mask, va, L::index(&index), vb);
            let want = each(&|l| if on(l) { cat[index[l] as usize] } else { 0.0 });
            same(got(perm), want, "permute_zeroed");
        }
    }

    /// Lane masks with quarters and halves full, empty and partial.
    const MASKS: [u16; 6] = [
        0b1010_0110_1100_0011,
        0xffff,
        0,
        0x0ff0,
        0xf00f,
        0b0111_1000_0001_1110,
    ];

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_lanes_do_what_each_operation_says() {
        if !Avx2::available() {
            eprintln!("skipped: no AVX2 and FMA on this CPU");
            return;
        }
        for mask in MASKS {
            lanes_do_what_each_operation_says::<Avx2>(mask);
        }
    }

    #[cfg(target_arch = "aarch64")]
    #[test]
    fn neon_lanes_do_what_each_operation_says() {
        for mask in MASKS {
            lanes_do_what_each_operation_says::<Neon>(mask);
        }
    }

    /// [`Neon`]'s masked loads and stores touch no masked-off lane: a page readable and
    /// writable between two pages that are neither, and masks of lanes `lo..16` from `lo`
    /// floats before the page's start, and of lanes `0..hi` up to its end (the other lanes'
    /// addresses in the guard pages, where a read or write would fault).
    #[cfg(all(target_arch = "aarch64", target_os = "linux"))]
    #[test]
    fn neon_masked_lanes_are_neither_read_nor_written() {
        use std::ffi::c_void;
        extern "C" {
            fn mmap(
                a: *mut c_void,
                len: usize,
                prot: i32,
                flags: i32,
                fd: i32,
                o: i64,
            ) -> *mut c_void;
            fn mprotect(a: *mut c_void, len: usize, prot: i32) -> i32;
            fn munmap(a: *mut c_void, len: usize) -> i32;
            fn sysconf(name: i32) -> i64;
        }
        const PROT_NONE: i32 = 0;
        const PROT_READ_WRITE: i32 = 3;
        const MAP_PRIVATE_ANONYMOUS: i32 = 0x02 | 0x20;
        const SC_PAGESIZE: i32 = 30;
        type L = Neon;
        // SAFETY: the mapping is the test's own; the masked operations touch only the lanes
        // of their masks, which lie inside the middle page (what the test checks).
        unsafe {
            let page = sysconf(SC_PAGESIZE) as usize;
            let base = mmap(
                std::ptr::null_mut(),
                3 * page,
                PROT_READ_WRITE,
                MAP_PRIVATE_ANONYMOUS,
                -1,
                0,
            );
            assert_ne!(base as isize, -1, "mmap");
            let base = base.cast::<u8>();
            assert_eq!(mprotect(base.cast(), page, PROT_NONE), 0);
            assert_eq!(mprotect(base.add(2 * page).cast(), page, PROT_NONE), 0);
            let start = base.add(page).cast::<f32>();
            let floats = page / 4;
            for i in 0..floats {
                *start.add(i) = i as f32 + 1.0;
            }
            let end = start.add(floats);
            let fill = L::splat(-7.0);
            let from_start = |lo: usize| ((0xffffu32 << lo) as u16, start.wrapping_sub(lo));
            let to_end = |hi: usize| (((1u32 << hi) - 1) as u16, end.wrapping_sub(hi));
            for lo in 0..=16usize {
                let (mask, p) = from_start(lo);
                let want: [f32; 16] =
                    std::array::from_fn(|l| if l >= lo { (l - lo) as f32 + 1.0 } else { 0.0 });
                assert_eq!(L::to_array(L::load_zeroed(mask, p)), want, "lanes {lo}..16");
                let onto = want.map(|x| if x == 0.0 { -7.0 } else { x });
                assert_eq!(
                    L::to_array(L::load_onto(fill, mask, p)),
                    onto,
                    "lanes {lo}..16"
                );
            }
            for hi in 0..=16usize {
                let (mask, p) = to_end(hi);
                let want: [f32; 16] = std::array::from_fn(|l| {
                    if l < hi {
                        (floats - hi + l) as f32 + 1.0
                    } else {
                        0.0
                    }
                });
                assert_eq!(L::to_array(L::load_zeroed(mask, p)), want, "lanes 0..{hi}");
                let onto = want.map(|x| if x == 0.0 { -7.0 } else { x });
                assert_eq!(
                    L::to_array(L::load_onto(fill, mask, p)),
                    onto,
                    "lanes 0..{hi}"
                );
            }
            // Stores: float `i` of the first 16 is last written by the store from `15 - i`
            // floats before the start, float `floats - 1 - j` by the store of `j + 1` lanes
            // up to the end.
            for lo in 0..=16usize {
                let (mask, p) = from_start(lo);
                L::store_lanes(p, mask, L::splat(100.0 + lo as f32));
            }
            for hi in (0..=16usize).rev() {
                let (mask, p) = to_end(hi);
                L::store_lanes(p, mask, L::splat(200.0 + hi as f32));
            }
            for i in 0..16 {
                assert_eq!(*start.add(i), 100.0 + (15 - i) as f32, "float {i}");
                let j = floats - 1 - i;
                assert_eq!(*start.add(j), 200.0 + (i + 1) as f32, "float {j}");
            }
            assert_eq!(munmap(base.cast(), 3 * page), 0);
        }
    }
}
