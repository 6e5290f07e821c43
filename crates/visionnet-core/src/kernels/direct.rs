//! AVX-512 direct kernels for the two shapes that dominate the decoders: the 3x3, padding-1
//! convolution (stride 1, and stride 2 for the encoders) and the sub-pixel form of
//! ConvTranspose(4, 2, 1) (four 2x2 convolutions, one per output parity). NCHW in and out, so the layers around them keep
//! their layout.
//!
//! Register tile: up to [`MAX_BLOCK`] output channels x 32 pixels of one output row (conv), or
//! x 16 input columns of one row for both column parities (transposed conv, interleaved in
//! registers before one contiguous store). Weights are packed once at load as
//! `[channel block][Cin][taps][block width]` and broadcast from memory. The input rows a
//! band of output rows reads are first copied to a per-thread scratch as `[row][Cin][W + 2]`
//! with a zero column each side, so the loads need no masks and the zero padding costs
//! nothing. Every output is the same sum in the same order whatever the thread count.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Output channels per register tile: 2 x 12 accumulators + inputs + a broadcast fit in the
/// 32 zmm registers.
pub(crate) const MAX_BLOCK: usize = 12;

/// Output-channel blocks `(start, len)`: `ceil(cout / 12)` blocks of near-equal width (the
/// first `cout % n` one wider). An iterator, so that the kernels' per-task loops over the
/// blocks allocate nothing.
pub(crate) fn channel_blocks(cout: usize) -> impl Iterator<Item = (usize, usize)> + Clone {
    let n = cout.div_ceil(MAX_BLOCK).max(1);
    let (base, wider) = (cout / n, cout % n);
    (0..n).map(move |i| (i * base + i.min(wider), base + usize::from(i < wider)))
}

/// Packs a `k x k` conv weight `[Cout, Cin, k, k]` (row-major; `k` 3, or 1 for the 1x1
/// stride-2 shortcut, the 3x3 kernels' centre tap) as `[block][Cin][k * k][len]`; block
/// `(start, len)` begins at `start * Cin * k * k`.
pub(crate) fn pack_conv(weight: &[f32], cout: usize, cin: usize, k: usize) -> Vec<f32> {
    let taps = k * k;
    let mut packed = vec![0.0f32; cout * cin * taps];
    for (start, len) in channel_blocks(cout) {
        let base = start * cin * taps;
        for ci in 0..cin {
            for tap in 0..taps {
                for c in 0..len {
                    packed[base + (ci * taps + tap) * len + c] =
                        weight[((start + c) * cin + ci) * taps + tap];
                }
            }
        }
    }
    packed
}

/// Packs the four sub-pixel 2x2 weights of ConvTranspose(4, 2, 1) (`w(ci, co, ky, kx)`) as
/// `[block][a][Cin][ty][4][len]`, the 4 taps being `(b, tx)` = (0,0), (0,1), (1,0), (1,1), i.e.
/// input column offsets -1, 0 (parity 0) and 0, +1 (parity 1). Block `(start, len)` begins at
/// `start * Cin * 16`.
pub(crate) fn pack_subpixel(
    w: impl Fn(usize, usize, usize, usize) -> f32,
    cin: usize,
    cout: usize,
    taps: &[[(isize, usize); 2]; 2],
) -> Vec<f32> {
    let mut packed = vec![0.0f32; cout * cin * 16];
    for (start, len) in channel_blocks(cout) {
        let base = start * cin * 16;
        for (a, taps_a) in taps.iter().enumerate() {
            for ci in 0..cin {
                for (ty, &(_, ky)) in taps_a.iter().enumerate() {
                    for (t, (b, tx)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
                        let kx = taps[b][tx].1;
                        for c in 0..len {
                            packed[base + ((((a * cin + ci) * 2 + ty) * 4 + t) * len) + c] =
                                w(ci, start + c, ky, kx);
                        }
                    }
                }
            }
        }
    }
    packed
}

/// The lanes of `a` and `b` interleaved: `(a0 b0 a1 b1 … a7 b7, a8 b8 … a15 b15)`.
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn interleave(a: __m512, b: __m512) -> (__m512, __m512) {
    let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    (
        _mm512_permutex2var_ps(a, lo, b),
        _mm512_permutex2var_ps(a, hi, b),
    )
}

/// The even and odd lanes of the 32 values `a ‖ b`: `(x0 x2 … x30, x1 x3 … x31)`.
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn split_parity(a: __m512, b: __m512) -> (__m512, __m512) {
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    (
        _mm512_permutex2var_ps(a, even, b),
        _mm512_permutex2var_ps(a, odd, b),
    )
}

/// Lanes `lo..hi` (clamped to `0..16`) set.
#[inline(always)]
pub(crate) fn lane_mask(lo: isize, hi: isize) -> u16 {
    let lo = lo.clamp(0, 16) as u32;
    let hi = hi.clamp(0, 16) as u32;
    if hi <= lo {
        0
    } else {
        let ones = if hi - lo == 16 {
            u16::MAX
        } else {
            ((1u32 << (hi - lo)) - 1) as u16
        };
        ones << lo
    }
}

/// Geometry of one image for [`conv3x3_rows`] and [`subpixel_rows`]: the input's channels and
/// size, and the stride of the 3x3 convolution (1 for the transposed conv's sub-pixel form).
#[derive(Clone, Copy)]
pub(crate) struct Plane {
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub stride: usize,
}

impl Plane {
    /// Output rows of a 3x3, padding-1 convolution at this stride.
    #[inline(always)]
    pub(crate) fn out_h(self) -> usize {
        (self.h - 1) / self.stride + 1
    }

    /// Output columns of a 3x3, padding-1 convolution at this stride.
    #[inline(always)]
    pub(crate) fn out_w(self) -> usize {
        (self.w - 1) / self.stride + 1
    }

    /// Row pitch of the packed scratch. Stride 1: one zero column each side, `[0, x, 0]`.
    /// Stride 2: the row split by column parity, `[0, x1, x3, .. | x0, x2, ..]`, so that the
    /// three taps of 16 consecutive outputs are three contiguous loads.
    #[inline(always)]
    pub(crate) fn pitch(self) -> usize {
        if self.stride == 1 {
            self.w + 2
        } else {
            2 * self.out_w() + 1
        }
    }

    /// Offsets in a packed row of the input of output column 0 for the taps `kx` = 0, 1, 2.
    #[inline(always)]
    pub(crate) fn tap_offsets(self) -> [usize; 3] {
        if self.stride == 1 {
            [0, 1, 2]
        } else {
            [0, self.out_w() + 1, 1]
        }
    }
}

thread_local! {
    /// Per-thread packed input rows of the direct kernels, reused across calls.
    pub(crate) static SCRATCH: std::cell::RefCell<Vec<f32>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// Floats read past the last padded row by the unmasked loads of the kernels.
const SLACK: usize = 48;

/// Copies input rows `rows` (clipped to the image) of the image `x` `[Cin, H, W]` into
/// `scratch` as `[row][Cin][pitch]` in the layout of [`Plane::pitch`]: the rows one output row
/// reads become contiguous (input planes are a power of two apart, and reading 3 x Cin of them
/// at once thrashes the caches' sets). Returns the first row copied and the [`ZeroRows`]
/// of the rows copied.
pub(crate) fn pack_rows(
    x: &[f32],
    g: Plane,
    rows: std::ops::Range<isize>,
    scratch: &mut Vec<f32>,
) -> (usize, ZeroRows) {
    let lo = rows.start.max(0) as usize;
    let hi = (rows.end.max(0) as usize).min(g.h).max(lo);
    let pitch = g.pitch();
    let need = (hi - lo) * g.cin * pitch + SLACK;
    if scratch.len() < need {
        scratch.resize(need, 0.0);
    }
    #[cfg(target_arch = "x86_64")]
    if super::has_avx512() {
        // SAFETY: the CPU has AVX-512F; rows `lo..hi` of every channel are inside `x`, and
        // the scratch holds their `(hi - lo) * cin` packed rows.
        return (lo, unsafe { pack_rows_avx512(x, g, lo, hi, scratch) });
    }
    (lo, pack_rows_portable(x, g, lo, hi, scratch))
}

/// Which packed rows are zero in every input channel: bit `k` for the row `row0 + k` (rows
/// 64 or more past `row0` are never marked). A kernel skips the taps that read such a row
/// (their products are `0 * w`, adding nothing to the sum, so the bits are those of the
/// dense sum for finite weights): the encoders' first layer reads the observed OGMs, whose
/// rows are mostly empty.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct ZeroRows(pub(crate) u64);

impl ZeroRows {
    /// Whether packed row `k` (input row `row0 + k`) is zero in every channel.
    #[inline(always)]
    pub(crate) fn has(self, k: usize) -> bool {
        k < 64 && (self.0 >> k) & 1 == 1
    }

    /// Marks packed row `k` when `bits`, the OR of its values' bits without the sign, is 0.
    #[inline(always)]
    fn note(&mut self, k: usize, bits: u32) {
        if k < 64 && bits & 0x7fff_ffff == 0 {
            self.0 |= 1 << k;
        }
    }
}

/// [`pack_rows`]' loop without AVX-512 (and the reference of its AVX-512 form).
fn pack_rows_portable(x: &[f32], g: Plane, lo: usize, hi: usize, scratch: &mut [f32]) -> ZeroRows {
    let (hw, pitch, wo) = (g.h * g.w, g.pitch(), g.out_w());
    let mut zero = ZeroRows::default();
    for iy in lo..hi {
        let mut bits = 0u32;
        for ci in 0..g.cin {
            let dst = &mut scratch[((iy - lo) * g.cin + ci) * pitch..][..pitch];
            let src = &x[ci * hw + iy * g.w..][..g.w];
            bits |= src.iter().fold(0, |a, v| a | v.to_bits());
            if g.stride == 1 {
                dst[0] = 0.0;
                dst[1..=g.w].copy_from_slice(src);
                dst[g.w + 1] = 0.0;
            } else {
                // odd[j] = x[2j - 1] for j in 0..=wo, even[j] = x[2j] for j < wo (0 outside x).
                let (odd, even) = dst.split_at_mut(wo + 1);
                odd.fill(0.0);
                for (o, pair) in odd[1..].iter_mut().zip(src.chunks_exact(2)) {
                    *o = pair[1];
                }
                for (e, pair) in even.iter_mut().zip(src.chunks(2)) {
                    *e = pair[0];
                }
            }
        }
        zero.note(iy - lo, bits);
    }
    zero
}

/// [`pack_rows`]' loop on AVX-512: each row with 16-lane masked loads and stores (no call
/// per row), the same values.
///
/// # Safety
/// AVX-512F must be available; `x` must hold `cin * h * w` floats, `scratch` the packed rows
/// `lo..hi` (`(hi - lo) * cin * pitch` floats).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pack_rows_avx512(
    x: &[f32],
    g: Plane,
    lo: usize,
    hi: usize,
    scratch: &mut [f32],
) -> ZeroRows {
    let (w, pitch, wo) = (g.w, g.pitch(), g.out_w());
    assert!(scratch.len() >= (hi - lo) * g.cin * pitch && x.len() >= g.cin * g.h * g.w);
    assert!(hi <= g.h);
    let (src0, dst0) = (x.as_ptr(), scratch.as_mut_ptr());
    let mut zero = ZeroRows::default();
    for iy in lo..hi {
        let mut bits = _mm512_setzero_si512();
        for ci in 0..g.cin {
            let src = src0.add(ci * g.h * w + iy * w);
            let dst = dst0.add(((iy - lo) * g.cin + ci) * pitch);
            if g.stride == 1 {
                // [0, x, 0]: the row one column on, a zero each side.
                *dst = 0.0;
                let mut i = 0;
                while i < w {
                    let m = lane_mask(0, (w - i) as isize);
                    let v = _mm512_maskz_loadu_ps(m, src.add(i));
                    bits = _mm512_or_si512(bits, _mm512_castps_si512(v));
                    _mm512_mask_storeu_ps(dst.add(1 + i), m, v);
                    i += 16;
                }
                *dst.add(w + 1) = 0.0;
            } else {
                // [0, x1, x3, .. | x0, x2, ..]: odd[j] = x[2j - 1] (j in 0..=wo), even[j] =
                // x[2j] (j < wo), zero outside x.
                let (odd, even) = (dst, dst.add(wo + 1));
                *odd = 0.0;
                let mut i = 0;
                while i < w {
                    // Masked-off lanes are not read: the second half may lie past the row.
                    let a = _mm512_maskz_loadu_ps(lane_mask(0, (w - i) as isize), src.add(i));
                    let b = _mm512_maskz_loadu_ps(
                        lane_mask(0, (w - i) as isize - 16),
                        src.wrapping_add(i + 16),
                    );
                    let ab = _mm512_or_si512(_mm512_castps_si512(a), _mm512_castps_si512(b));
                    bits = _mm512_or_si512(bits, ab);
                    let (e, o) = split_parity(a, b);
                    let m = lane_mask(0, (wo - i / 2) as isize);
                    _mm512_mask_storeu_ps(even.add(i / 2), m, e);
                    _mm512_mask_storeu_ps(odd.add(1 + i / 2), m, o);
                    i += 32;
                }
            }
        }
        zero.note(iy - lo, _mm512_reduce_or_epi32(bits) as u32);
    }
    zero
}

/// Input rows per task of the direct kernels.
const BAND_ROWS: usize = 16;

/// The task plan both direct kernels share: `len` outputs written in parallel, one task per
/// (image, band of [`BAND_ROWS`] rows `rows` of [`Plane::out_h`]: output rows of the conv,
/// input rows of the sub-pixel form). Each task gets the input rows its band reads (a halo
/// row each side), packed by [`pack_rows`] into the thread's scratch, and calls
/// `task(img, rows, packed, row0, zero_rows, bias, out)` (`zero_rows` the [`ZeroRows`] of the
/// packed rows); `bias` is the layer's (zeros if it has none),
/// `out` the output buffer's start.
///
/// # Safety
/// `task` must write only its own band's outputs of image `img`, and the tasks together
/// must write every one of the `len` outputs (the buffer is returned as initialised).
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn run_bands<F>(
    x: &[f32],
    n: usize,
    g: Plane,
    bias: Option<&[f32]>,
    cout: usize,
    len: usize,
    task: F,
) -> Vec<f32>
where
    F: Fn(usize, std::ops::Range<usize>, *const f32, usize, ZeroRows, *const f32, *mut f32) + Sync,
{
    use rayon::prelude::*;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let zeros = vec![0.0f32; cout];
    let bias = bias.unwrap_or(&zeros);
    let dst = super::SharedMut(out.as_mut_ptr());
    let image_len = g.cin * g.h * g.w;
    let ho = g.out_h();
    let bands = ho.div_ceil(BAND_ROWS);
    (0..n * bands).into_par_iter().for_each(|t| {
        let (img, band) = (t / bands, t % bands);
        let rows = band * BAND_ROWS..((band + 1) * BAND_ROWS).min(ho);
        let image = &x[img * image_len..(img + 1) * image_len];
        run_rows(image, g, img, rows, bias.as_ptr(), dst.get(), &task);
    });
    // SAFETY: the caller's tasks wrote every element of the `len` outputs.
    unsafe { out.set_len(len) };
    out
}

/// [`run_bands`] for one image on the calling thread: all its rows in one call of
/// `task(0, rows, packed, row0, zero_rows, bias, out)`, `out` the caller's buffer (`bias` as in
/// [`run_bands`], `cout` values). For a caller that is itself one task of a parallel loop.
///
/// # Safety
/// `task` must write only inside `out`, which must hold the image's outputs.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn run_image<F>(image: &[f32], g: Plane, bias: &[f32], out: *mut f32, task: F)
where
    F: Fn(usize, std::ops::Range<usize>, *const f32, usize, ZeroRows, *const f32, *mut f32),
{
    run_rows(image, g, 0, 0..g.out_h(), bias.as_ptr(), out, &task);
}

/// One task of the direct kernels' plan: the input rows of output rows `rows` (a halo row
/// each side) packed into the thread's scratch, then `task`.
#[cfg(target_arch = "x86_64")]
fn run_rows<F>(
    image: &[f32],
    g: Plane,
    img: usize,
    rows: std::ops::Range<usize>,
    bias: *const f32,
    out: *mut f32,
    task: &F,
) where
    F: Fn(usize, std::ops::Range<usize>, *const f32, usize, ZeroRows, *const f32, *mut f32),
{
    SCRATCH.with_borrow_mut(|scratch| {
        let s = g.stride as isize;
        let halo = rows.start as isize * s - 1..(rows.end as isize - 1) * s + 2;
        let (row0, zero_rows) = pack_rows(image, g, halo, scratch);
        task(img, rows, scratch.as_ptr(), row0, zero_rows, bias, out);
    });
}

/// First tap (row and column) of a `K x K` kernel inside the 3x3 window: 0 for the 3x3
/// kernel, 1 for the 1x1 (its one tap the window's centre: a 1x1 / padding 0 convolution
/// reads input `(s oy, s ox)`, the 3x3 / padding 1 one's centre tap).
#[inline(always)]
const fn first_tap<const K: usize>() -> usize {
    (3 - K) / 2
}

/// Output rows `rows` of one 3x3 / padding 1 convolution at stride `g.stride` (1 or 2)
/// (`K` = 3), or of a 1x1 / padding 0 one (`K` = 1, weights from [`pack_conv`] with `k` = 1), for
/// the channel block of width `CB`: `x` the packed rows of [`pack_rows`] starting at input
/// row `row0`, `wp` the block's packed weights, `bias` the block's `CB` biases, `out` the
/// block's first output plane (planes `out_h * out_w` apart).
///
/// # Safety
/// AVX-512F must be available; `x` must hold every input row `rows` reads (plus the slack),
/// `wp`, `bias` and `out` must cover the extents above, and no other thread may write the
/// block's output rows `rows`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn conv3x3_rows<const CB: usize, const NV: usize, const K: usize>(
    x: *const f32,
    row0: usize,
    zero_rows: ZeroRows,
    g: Plane,
    wp: *const f32,
    bias: *const f32,
    out: *mut f32,
    rows: std::ops::Range<usize>,
    relu: bool,
) {
    let Plane { cin, h, .. } = g;
    let (ho, wo) = (g.out_h(), g.out_w());
    let hw = ho * wo;
    let pitch = g.pitch();
    let taps = g.tap_offsets();
    let span = 16 * NV;
    let zero = _mm512_setzero_ps();
    for oy in rows {
        let mut ox0 = 0;
        while ox0 < wo {
            let mut acc = [[zero; NV]; CB];
            for (c, a) in acc.iter_mut().enumerate() {
                let b = _mm512_set1_ps(*bias.add(c));
                for v in a.iter_mut() {
                    *v = b;
                }
            }
            for ky in first_tap::<K>()..first_tap::<K>() + K {
                let iy = (oy * g.stride + ky) as isize - 1;
                if iy < 0 || iy >= h as isize || zero_rows.has(iy as usize - row0) {
                    continue;
                }
                // Packed column ox0 + 16v + taps[kx] holds input column
                // stride * (ox0 + 16v) + kx - 1.
                let base = x.add((iy as usize - row0) * cin * pitch + ox0);
                let wk0 = wp.add((ky - first_tap::<K>()) * K * CB);
                for ci in 0..cin {
                    let row = base.add(ci * pitch);
                    let wk = wk0.add(ci * K * K * CB);
                    for (kx, &tap) in taps.iter().enumerate().skip(first_tap::<K>()).take(K) {
                        let mut inp = [zero; NV];
                        for (v, iv) in inp.iter_mut().enumerate() {
                            *iv = _mm512_loadu_ps(row.add(16 * v + tap));
                        }
                        let wt = wk.add((kx - first_tap::<K>()) * CB);
                        for (c, a) in acc.iter_mut().enumerate() {
                            let b = _mm512_set1_ps(*wt.add(c));
                            for v in 0..NV {
                                a[v] = _mm512_fmadd_ps(inp[v], b, a[v]);
                            }
                        }
                    }
                }
            }
            for (c, a) in acc.iter().enumerate() {
                let dst = out.add(c * hw + oy * wo + ox0);
                for (v, &val) in a.iter().enumerate() {
                    let m = lane_mask(0, wo as isize - (ox0 + 16 * v) as isize);
                    let val = if relu { _mm512_max_ps(val, zero) } else { val };
                    _mm512_mask_storeu_ps(dst.wrapping_add(16 * v), m, val);
                }
            }
            ox0 += span;
        }
    }
}

/// [`conv3x3_rows`] for outputs 8 or 16 wide (`16 / out_w` = `S` rows a vector): the
/// register tile is `CB` channels x 2 vectors, each holding `S` consecutive output rows, so
/// that a narrow output fills every lane and each broadcast weight feeds two vectors (at
/// width 16 [`conv3x3_rows`] gives one vector a broadcast, at width 8 half a vector). A
/// vector's rows are put together by masked loads; rows past `rows` or reading a padding
/// row are masked out. Each output is the same sum in the same order as in
/// [`conv3x3_rows`] (a masked-out row adds `0 * w`), so the same bits for finite weights.
///
/// # Safety
/// As for [`conv3x3_rows`], and `g.out_w() * S == 16`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn conv3x3_stacked<const CB: usize, const S: usize, const K: usize>(
    x: *const f32,
    row0: usize,
    zero_rows: ZeroRows,
    g: Plane,
    wp: *const f32,
    bias: *const f32,
    out: *mut f32,
    rows: std::ops::Range<usize>,
    relu: bool,
) {
    let Plane { cin, h, .. } = g;
    let (ho, wo) = (g.out_h(), g.out_w());
    debug_assert_eq!(wo * S, 16);
    let hw = ho * wo;
    let pitch = g.pitch();
    let taps = g.tap_offsets();
    let zero = _mm512_setzero_ps();
    let mut oy0 = rows.start;
    while oy0 < rows.end {
        let mut acc = [[zero; 2]; CB];
        for (c, a) in acc.iter_mut().enumerate() {
            let b = _mm512_set1_ps(*bias.add(c));
            *a = [b, b];
        }
        for ky in first_tap::<K>()..first_tap::<K>() + K {
            // Vector v, part p: output row oy0 + S v + p in lanes p wo .. (p + 1) wo, read
            // from offset `at[v][p]` (the row's packed input row, less p wo) of `x`.
            let mut mask = [[0u16; S]; 2];
            let mut at = [[0isize; S]; 2];
            for v in 0..2 {
                for p in 0..S {
                    let oy = oy0 + S * v + p;
                    let iy = (oy * g.stride + ky) as isize - 1;
                    if oy < rows.end
                        && iy >= 0
                        && iy < h as isize
                        && !zero_rows.has(iy as usize - row0)
                    {
                        mask[v][p] = lane_mask((p * wo) as isize, ((p + 1) * wo) as isize);
                        at[v][p] =
                            ((iy as usize - row0) * cin * pitch) as isize - (p * wo) as isize;
                    }
                }
            }
            if mask.iter().flatten().all(|&m| m == 0) {
                continue;
            }
            let wk0 = wp.add((ky - first_tap::<K>()) * K * CB);
            for ci in 0..cin {
                let row = x.add(ci * pitch);
                let wk = wk0.add(ci * K * K * CB);
                for (kx, &tap) in taps.iter().enumerate().skip(first_tap::<K>()).take(K) {
                    let mut inp = [zero; 2];
                    for (v, iv) in inp.iter_mut().enumerate() {
                        for p in 0..S {
                            let src = row.wrapping_offset(at[v][p] + tap as isize);
                            *iv = _mm512_mask_loadu_ps(*iv, mask[v][p], src);
                        }
                    }
                    let wt = wk.add((kx - first_tap::<K>()) * CB);
                    for (c, a) in acc.iter_mut().enumerate() {
                        let b = _mm512_set1_ps(*wt.add(c));
                        for v in 0..2 {
                            a[v] = _mm512_fmadd_ps(inp[v], b, a[v]);
                        }
                    }
                }
            }
        }
        for (c, a) in acc.iter().enumerate() {
            for (v, &val) in a.iter().enumerate() {
                let val = if relu { _mm512_max_ps(val, zero) } else { val };
                for p in 0..S {
                    let oy = oy0 + S * v + p;
                    if oy < rows.end {
                        let m = lane_mask((p * wo) as isize, ((p + 1) * wo) as isize);
                        let dst = out.add(c * hw + oy * wo).wrapping_sub(p * wo);
                        _mm512_mask_storeu_ps(dst, m, val);
                    }
                }
            }
        }
        oy0 += 2 * S;
    }
}

/// Input rows `rows` of ConvTranspose(4, 2, 1) in sub-pixel form, output row parity `a`, for
/// the channel block of width `CB`: writes output rows `2m + a` for `m` in `rows`, both
/// column parities. `x` the packed rows of [`pack_rows`] starting at input row `row0`, `wp`
/// the block's packed weights for parity `a`, `bias` the block's `CB` biases, `out` the
/// block's first output plane (`2H x 2W`). `offsets` are the two input row offsets of
/// output row parity `a`.
///
/// # Safety
/// As for [`conv3x3_rows`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn subpixel_rows<const CB: usize>(
    x: *const f32,
    row0: usize,
    g: Plane,
    wp: *const f32,
    bias: *const f32,
    out: *mut f32,
    rows: std::ops::Range<usize>,
    a: usize,
    offsets: [isize; 2],
    relu: bool,
) {
    let Plane { cin, h, w, .. } = g;
    let hw = h * w;
    let pitch = g.pitch();
    let wo = 2 * w;
    let out_plane = 4 * hw;
    let zero = _mm512_setzero_ps();
    for m in rows {
        let mut j0 = 0;
        while j0 < w {
            let mut even = [zero; CB];
            let mut odd = [zero; CB];
            for c in 0..CB {
                let b = _mm512_set1_ps(*bias.add(c));
                even[c] = b;
                odd[c] = b;
            }
            for (ty, &dy) in offsets.iter().enumerate() {
                let iy = m as isize + dy;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                // Padded columns j0 + l + 0, 1, 2 are input columns j0 + l - 1, + 0, + 1.
                let base = x.add((iy as usize - row0) * cin * pitch + j0);
                let wk0 = wp.add(ty * 4 * CB);
                for ci in 0..cin {
                    let row = base.add(ci * pitch);
                    let left = _mm512_loadu_ps(row);
                    let mid = _mm512_loadu_ps(row.add(1));
                    let right = _mm512_loadu_ps(row.add(2));
                    let wk = wk0.add(ci * 8 * CB);
                    for c in 0..CB {
                        even[c] = _mm512_fmadd_ps(left, _mm512_set1_ps(*wk.add(c)), even[c]);
                        even[c] = _mm512_fmadd_ps(mid, _mm512_set1_ps(*wk.add(CB + c)), even[c]);
                        odd[c] = _mm512_fmadd_ps(mid, _mm512_set1_ps(*wk.add(2 * CB + c)), odd[c]);
                        odd[c] =
                            _mm512_fmadd_ps(right, _mm512_set1_ps(*wk.add(3 * CB + c)), odd[c]);
                    }
                }
            }
            let valid = 2 * (w - j0).min(16) as isize;
            let m_lo = lane_mask(0, valid);
            let m_hi = lane_mask(0, valid - 16);
            for c in 0..CB {
                let (mut lo, mut hi) = interleave(even[c], odd[c]);
                if relu {
                    lo = _mm512_max_ps(lo, zero);
                    hi = _mm512_max_ps(hi, zero);
                }
                let dst = out.add(c * out_plane + (2 * m + a) * wo + 2 * j0);
                _mm512_mask_storeu_ps(dst, m_lo, lo);
                _mm512_mask_storeu_ps(dst.wrapping_add(16), m_hi, hi);
            }
            j0 += 16;
        }
    }
}

/// [`subpixel_rows`] for inputs 8 wide: each vector holds two input rows (lanes 0-7 row
/// `m`, 8-15 row `m + 1`, put together by masked loads), so that every lane works; after the
/// interleave of the column parities the two halves are output rows `2m + a` and
/// `2m + 2 + a`, each one full store. A row past `rows` or reading a padding row is masked out;
/// each output is the same sum in the same order as in [`subpixel_rows`].
///
/// # Safety
/// As for [`subpixel_rows`], and `g.w == 8`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn subpixel_stacked<const CB: usize>(
    x: *const f32,
    row0: usize,
    g: Plane,
    wp: *const f32,
    bias: *const f32,
    out: *mut f32,
    rows: std::ops::Range<usize>,
    a: usize,
    offsets: [isize; 2],
    relu: bool,
) {
    let Plane { cin, h, w, .. } = g;
    debug_assert_eq!(w, 8);
    let pitch = g.pitch();
    let (wo, out_plane) = (2 * w, 4 * h * w);
    let zero = _mm512_setzero_ps();
    let mut m0 = rows.start;
    while m0 < rows.end {
        let mut even = [zero; CB];
        let mut odd = [zero; CB];
        for c in 0..CB {
            let b = _mm512_set1_ps(*bias.add(c));
            even[c] = b;
            odd[c] = b;
        }
        for (ty, &dy) in offsets.iter().enumerate() {
            // Part p: input row m0 + p + dy in lanes 8p .. 8p + 8, from offset at[p] of `x`.
            let mut mask = [0u16; 2];
            let mut at = [0isize; 2];
            for p in 0..2 {
                let iy = (m0 + p) as isize + dy;
                if m0 + p < rows.end && iy >= 0 && iy < h as isize {
                    mask[p] = lane_mask(8 * p as isize, 8 * p as isize + 8);
                    at[p] = ((iy as usize - row0) * cin * pitch) as isize - 8 * p as isize;
                }
            }
            if mask == [0, 0] {
                continue;
            }
            let wk0 = wp.add(ty * 4 * CB);
            for ci in 0..cin {
                let row = x.add(ci * pitch);
                let load = |t: isize| {
                    let lo = _mm512_maskz_loadu_ps(mask[0], row.wrapping_offset(at[0] + t));
                    _mm512_mask_loadu_ps(lo, mask[1], row.wrapping_offset(at[1] + t))
                };
                let (left, mid, right) = (load(0), load(1), load(2));
                let wk = wk0.add(ci * 8 * CB);
                for c in 0..CB {
                    even[c] = _mm512_fmadd_ps(left, _mm512_set1_ps(*wk.add(c)), even[c]);
                    even[c] = _mm512_fmadd_ps(mid, _mm512_set1_ps(*wk.add(CB + c)), even[c]);
                    odd[c] = _mm512_fmadd_ps(mid, _mm512_set1_ps(*wk.add(2 * CB + c)), odd[c]);
                    odd[c] = _mm512_fmadd_ps(right, _mm512_set1_ps(*wk.add(3 * CB + c)), odd[c]);
                }
            }
        }
        for c in 0..CB {
            let (mut lo, mut hi) = interleave(even[c], odd[c]);
            if relu {
                lo = _mm512_max_ps(lo, zero);
                hi = _mm512_max_ps(hi, zero);
            }
            for (p, val) in [lo, hi].into_iter().enumerate() {
                if m0 + p < rows.end {
                    let dst = out.add(c * out_plane + (2 * (m0 + p) + a) * wo);
                    _mm512_storeu_ps(dst, val);
                }
            }
        }
        m0 += 2;
    }
}

/// Dispatches a const-generic kernel on the block width `cb` (1..=12).
macro_rules! dispatch_block {
    ($cb:expr, $f:ident :: <_ $(, $rest:tt)*> ($($arg:expr),* $(,)?)) => {
        match $cb {
            1 => $f::<1 $(, $rest)*>($($arg),*),
            2 => $f::<2 $(, $rest)*>($($arg),*),
            3 => $f::<3 $(, $rest)*>($($arg),*),
            4 => $f::<4 $(, $rest)*>($($arg),*),
            5 => $f::<5 $(, $rest)*>($($arg),*),
            6 => $f::<6 $(, $rest)*>($($arg),*),
            7 => $f::<7 $(, $rest)*>($($arg),*),
            8 => $f::<8 $(, $rest)*>($($arg),*),
            9 => $f::<9 $(, $rest)*>($($arg),*),
            10 => $f::<10 $(, $rest)*>($($arg),*),
            11 => $f::<11 $(, $rest)*>($($arg),*),
            12 => $f::<12 $(, $rest)*>($($arg),*),
            _ => unreachable!("channel blocks are at most MAX_BLOCK wide"),
        }
    };
}
pub(crate) use dispatch_block;

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    fn values(seed: u32, len: usize) -> Vec<f32> {
        let mut s = seed;
        (0..len)
            .map(|_| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect()
    }

    /// The channel blocks tile `0..cout` in order, `ceil(cout / 12)` of them, at most 12
    /// wide, widths within one of each other and the wider first.
    #[test]
    fn channel_blocks_tile_the_channels() {
        for cout in 1..=150 {
            let blocks: Vec<_> = channel_blocks(cout).collect();
            assert_eq!(blocks.len(), cout.div_ceil(MAX_BLOCK), "cout {cout}");
            let mut next = 0;
            for &(start, len) in &blocks {
                assert_eq!(start, next, "cout {cout}");
                assert!((1..=MAX_BLOCK).contains(&len), "cout {cout}");
                next += len;
            }
            assert_eq!(next, cout);
            assert!(blocks
                .windows(2)
                .all(|b| b[0].1 == b[1].1 || b[0].1 == b[1].1 + 1));
        }
    }

    /// Runs `kernel(stacked, packed rows, row0, bias, out, rows)` on the band `rows` of `x`
    /// with the row kernel (`stacked` false) and the stacked one into two outputs of `len`
    /// NaNs (so an output left unwritten shows), and asserts they hold the same bits.
    fn assert_stacked_equals_rows(
        x: &[f32],
        g: Plane,
        bias: &[f32],
        rows: std::ops::Range<usize>,
        len: usize,
        case: &str,
        kernel: impl Fn(bool, *const f32, usize, ZeroRows, *const f32, *mut f32, std::ops::Range<usize>),
    ) {
        let mut want = vec![f32::NAN; len];
        let mut got = want.clone();
        for (out, stacked) in [(&mut want, false), (&mut got, true)] {
            let task = |_, r, xs, row0, z, b, o| kernel(stacked, xs, row0, z, b, o, r);
            run_rows(
                x,
                g,
                0,
                rows.clone(),
                bias.as_ptr(),
                out.as_mut_ptr(),
                &task,
            );
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want), "{case}, rows {rows:?}");
    }

    /// The stacked kernel gives [`conv3x3_rows`]' bits at output widths 8 and 16, strides 1
    /// and 2, on whole images and on bands whose row count is not a multiple of its step
    /// (and which start and end inside the image, away from the padding rows).
    #[test]
    fn stacked_rows_equal_the_row_kernel_to_the_bit() {
        if !crate::kernels::has_avx512() {
            return;
        }
        const CB: usize = 5;
        for (stride, w, h) in [(2, 16, 16), (2, 16, 15), (2, 32, 13), (1, 8, 9), (1, 16, 7)] {
            let cin = 3;
            let g = Plane { cin, h, w, stride };
            let (ho, wo) = (g.out_h(), g.out_w());
            let x = values(7 + w as u32, cin * h * w);
            let weights = pack_conv(&values(11, CB * cin * 9), CB, cin, 3);
            let wp = weights.as_ptr();
            let bias = values(13, CB);
            for rows in [0..ho, 1..ho - 1, 2..3] {
                let case = format!("stride {stride}, {h}x{w}");
                assert_stacked_equals_rows(
                    &x,
                    g,
                    &bias,
                    rows,
                    CB * ho * wo,
                    &case,
                    |stacked, xs, row0, z, b, o, r| {
                        // SAFETY: AVX-512F is available; the scratch holds the band's rows, the
                        // weights, biases and planes cover CB channels.
                        unsafe {
                            match (stacked, wo) {
                                (false, _) => {
                                    conv3x3_rows::<CB, 1, 3>(xs, row0, z, g, wp, b, o, r, true)
                                }
                                (true, 16) => {
                                    conv3x3_stacked::<CB, 1, 3>(xs, row0, z, g, wp, b, o, r, true)
                                }
                                (true, _) => {
                                    conv3x3_stacked::<CB, 2, 3>(xs, row0, z, g, wp, b, o, r, true)
                                }
                            }
                        }
                    },
                );
            }
        }
    }

    /// The taps that read rows zero in every channel are skipped ([`ZeroRows`]), and the
    /// outputs keep the bits of the sum with every tap, for the row and the stacked kernels,
    /// at both strides: an input whose rows are mostly zero (as the observed OGMs are), run
    /// with the packing's zero rows and with none marked.
    #[test]
    fn skipping_zero_rows_keeps_the_bits() {
        if !crate::kernels::has_avx512() {
            return;
        }
        const CB: usize = 5;
        for (stride, w, h) in [
            (2, 64, 20),
            (2, 32, 17),
            (2, 16, 16),
            (1, 8, 9),
            (1, 16, 12),
        ] {
            let cin = 3;
            let g = Plane { cin, h, w, stride };
            let (ho, wo) = (g.out_h(), g.out_w());
            let mut x = vec![0.0f32; cin * h * w];
            let v = values(31 + w as u32, cin * h * w);
            // Nonzero rows 3, 4 and h - 2 (row 4 in one channel only), the rest zero.
            for (ci, y) in [(0, 3), (1, 3), (2, 3), (1, 4), (0, h - 2), (2, h - 2)] {
                let at = (ci * h + y) * w;
                x[at..at + w].copy_from_slice(&v[at..at + w]);
            }
            let weights = pack_conv(&values(37, CB * cin * 9), CB, cin, 3);
            let wp = weights.as_ptr();
            let bias = values(41, CB);
            let run = |skip: bool| {
                let mut out = vec![f32::NAN; CB * ho * wo];
                let marked = std::cell::Cell::new(ZeroRows::default());
                let task = |_, r: std::ops::Range<usize>, xs, row0, z: ZeroRows, b, o| {
                    let z = if skip { z } else { ZeroRows::default() };
                    marked.set(ZeroRows(marked.get().0 | z.0));
                    // SAFETY: AVX-512F is available; the scratch holds the band's rows, the
                    // weights, biases and planes cover CB channels.
                    unsafe {
                        match wo {
                            8 => conv3x3_stacked::<CB, 2, 3>(xs, row0, z, g, wp, b, o, r, true),
                            16 => conv3x3_stacked::<CB, 1, 3>(xs, row0, z, g, wp, b, o, r, true),
                            _ => conv3x3_rows::<CB, 2, 3>(xs, row0, z, g, wp, b, o, r, true),
                        }
                    }
                };
                run_rows(&x, g, 0, 0..ho, bias.as_ptr(), out.as_mut_ptr(), &task);
                (out, marked.get())
            };
            let ((want, none), (got, marked)) = (run(false), run(true));
            assert_eq!(none, ZeroRows::default());
            assert_ne!(
                marked,
                ZeroRows::default(),
                "stride {stride}, {h}x{w}: rows marked"
            );
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "stride {stride}, {h}x{w}");
        }
    }

    /// The stacked sub-pixel kernel gives [`subpixel_rows`]' bits on 8-wide inputs, both
    /// output row parities, on whole images and on bands of odd length inside the image.
    #[test]
    fn stacked_subpixel_rows_equal_the_row_kernel_to_the_bit() {
        if !crate::kernels::has_avx512() {
            return;
        }
        const CB: usize = 3;
        let taps = [[(-1, 3), (0, 1)], [(0, 2), (1, 0)]];
        let cin = 4;
        let wt = values(17, cin * CB * 16);
        let w = |ci: usize, co: usize, ky: usize, kx: usize| wt[((ci * CB + co) * 4 + ky) * 4 + kx];
        let packed = pack_subpixel(w, cin, CB, &taps);
        let bias = values(19, CB);
        for h in [8, 7, 5] {
            let g = Plane {
                cin,
                h,
                w: 8,
                stride: 1,
            };
            let x = values(23 + h as u32, cin * h * 8);
            for rows in [0..h, 1..h - 1, 2..3] {
                for (a, taps_a) in taps.iter().enumerate() {
                    let offsets = [taps_a[0].0, taps_a[1].0];
                    // SAFETY (below): inside `packed`, parity `a`'s weights.
                    let wp = unsafe { packed.as_ptr().add(a * cin * 8 * CB) };
                    let case = format!("{h} rows, parity {a}");
                    assert_stacked_equals_rows(
                        &x,
                        g,
                        &bias,
                        rows.clone(),
                        CB * 4 * h * 8,
                        &case,
                        |stacked, xs, row0, _, b, o, r| {
                            // SAFETY: AVX-512F is available; the scratch holds the band's rows,
                            // the weights, biases and planes cover CB channels.
                            unsafe {
                                if stacked {
                                    subpixel_stacked::<CB>(
                                        xs, row0, g, wp, b, o, r, a, offsets, true,
                                    )
                                } else {
                                    subpixel_rows::<CB>(xs, row0, g, wp, b, o, r, a, offsets, true)
                                }
                            }
                        },
                    );
                }
            }
        }
    }

    /// The AVX-512 packing of input rows gives the portable loop's values at both strides,
    /// on even and odd widths, whole 16- and 32-lane steps and tails, every position of the
    /// pitch written.
    #[test]
    fn avx512_row_packing_equals_the_portable_loop() {
        if !crate::kernels::has_avx512() {
            return;
        }
        for stride in [1, 2] {
            for w in [5, 16, 17, 31, 32, 37, 64, 80] {
                let (cin, h) = (3, 7);
                let g = Plane { cin, h, w, stride };
                let mut x = values(29 + w as u32, cin * h * w);
                // Rows 2 and 5 zero in every channel (row 5 as -0.0), row 3 in one only.
                for ci in 0..cin {
                    x[(ci * h + 2) * w..][..w].fill(0.0);
                    x[(ci * h + 5) * w..][..w].fill(-0.0);
                }
                x[3 * w..4 * w].fill(0.0);
                let len = (h - 1) * cin * g.pitch();
                let mut want = vec![f32::NAN; len];
                let want_zero = pack_rows_portable(&x, g, 1, h, &mut want);
                let mut got = vec![f32::NAN; len];
                // SAFETY: AVX-512F is available; `got` holds rows 1..h of every channel.
                let got_zero = unsafe { pack_rows_avx512(&x, g, 1, h, &mut got) };
                assert_eq!(got_zero, want_zero, "stride {stride}, width {w}");
                // Packed rows from input row 1: rows 2 and 5 are bits 1 and 4.
                assert_eq!(want_zero, ZeroRows(0b1_0010), "stride {stride}, width {w}");
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "stride {stride}, width {w}");
            }
        }
    }
}
