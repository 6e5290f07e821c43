//! Winograd fast convolution for the dense layers (the decoders' and `C_p` at full
//! resolution, the encoders' stride-1 convs at `H/4` and `H/8`).
//!
//! - F(2x2, 3x3) for the 3x3, stride-1, padding-1 convolutions with 8 or more input channels
//!   (the decoders' last layer, Conv 64 -> T, `C_p` of Eq. 16, Conv 8 -> 8 on every pair,
//!   and the encoders' BasicBlock convs, on images 8 or 16 wide too). Per 2x2 output tile,
//!   the 4x4
//!   input patch `d` and the kernel `g` go to the transform domain, `V = Bᵀ d B` and
//!   `U = G g Gᵀ` (packed once at load), are multiplied there component by component and
//!   summed over input channels (16 small GEMMs, `[Cout x Cin] · [Cin x tiles]`), and come
//!   back as `Y = Aᵀ M A`: 16 multiply-adds per tile and channel pair instead of 36.
//! - F(2x2, 2x2) for each of the four sub-pixel convolutions of ConvTranspose(4, 2, 1) (the
//!   decoders' ConvT 32 -> 64, and their first ConvT on inputs 16 or 8 wide): 36
//!   multiply-adds per 2x2 input tile and channel pair instead of 64, the four parities
//!   sharing one input transform (see the section below).
//! - F(2x2, 3x3) at stride 2 ([`super::winograd_s2`]) for the encoders' BasicBlock conv1,
//!   its 1x1 shortcut from the same transform ([`Shortcut`]); this module's driver and
//!   multiply run it.
//! - F(4x4, 3x3) ([`super::winograd_f4`]) in place of F(2x2, 3x3) on images whose sides are
//!   multiples of 4 and at least 64 wide; this module's driver and multiply run it.
//!
//! (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks", 2016.) The
//! transforms only add and subtract; `U` is computed in f64 and rounded once. Results differ
//! from the direct sums by rounding alone, checked against PyTorch in the kernel and network
//! parity tests.
//!
//! Vectorised over 16 tiles of a tile row: the four input columns of 16 consecutive tiles are
//! deinterleaved from the input rows in registers. Input channels go in chunks, so that their
//! `V` stays close while it is multiplied; two registers of tiles are multiplied together, so
//! that each weight loaded (a broadcast of `U`) serves 32 tiles; and each component goes
//! through all the output-channel blocks of one width before the next, so that its `V` is
//! read from L1 by all but the first block.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::direct::channel_blocks;
#[cfg(target_arch = "x86_64")]
use super::direct::{interleave, lane_mask, split_parity};

/// Transform components per tile (`4 x 4`).
pub(crate) const COMPONENTS: usize = 16;

/// Input channels transformed and multiplied at a time (their `V` is 16 KiB).
pub(crate) const CHANNEL_CHUNK: usize = 16;

/// Packs `U = G g Gᵀ` of a weight `[Cout, Cin, 3, 3]` as `[block][component][Cin][len]`;
/// block `(start, len)` of [`channel_blocks`] begins at `start * Cin * 16`.
pub(crate) fn pack_winograd(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    const G: [[f64; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    pack_3x3(weight, cout, cin, &G)
}

/// Packs `U = G g Gᵀ` (each entry summed in f64, rounded once) of a 3x3 weight
/// `[Cout, Cin, 3, 3]` as `[block][component][Cin][len]`, component `i n + j` for the `n`
/// rows of `g`; block `(start, len)` of [`channel_blocks`] begins at `start * Cin * n²`. The
/// packing of F(2x2, 3x3), F(4x4, 3x3) and the stride-2 form, which differ in `G` alone.
pub(crate) fn pack_3x3(weight: &[f32], cout: usize, cin: usize, g: &[[f64; 3]]) -> Vec<f32> {
    let n = g.len();
    let components = n * n;
    let mut packed = vec![0.0f32; cout * cin * components];
    for (start, len) in channel_blocks(cout) {
        let base = start * cin * components;
        for c in 0..len {
            for ci in 0..cin {
                let k = &weight[((start + c) * cin + ci) * 9..][..9];
                for i in 0..n {
                    for j in 0..n {
                        let mut u = 0.0f64;
                        for a in 0..3 {
                            for b in 0..3 {
                                u += g[i][a] * f64::from(k[a * 3 + b]) * g[j][b];
                            }
                        }
                        packed[base + ((i * n + j) * cin + ci) * len + c] = u as f32;
                    }
                }
            }
        }
    }
    packed
}

/// 16 lanes of `row` from column `c0` (which may be negative), zero outside `0..w`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn load_cols(row: *const f32, c0: isize, w: usize) -> __m512 {
    let mask = lane_mask(-c0, w as isize - c0);
    // Masked-off lanes are not read, so the address may lie before or past the row.
    _mm512_maskz_loadu_ps(mask, row.wrapping_offset(c0))
}

/// The four input columns `2 tx - 1 ..= 2 tx + 2` of the 16 tiles `tx` from `c / 2` (`c`
/// even) of one input row, zero outside `0..w`: three 32-column loads split by parity.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile_columns(row: *const f32, c: isize, w: usize) -> [__m512; 4] {
    let (left, _) = split_parity(load_cols(row, c - 1, w), load_cols(row, c + 15, w));
    let (mid_even, mid_odd) = split_parity(load_cols(row, c, w), load_cols(row, c + 16, w));
    let (right, _) = split_parity(load_cols(row, c + 2, w), load_cols(row, c + 18, w));
    // x[2 tx - 1], x[2 tx], x[2 tx + 1], x[2 tx + 2]
    [left, mid_even, mid_odd, right]
}

/// `V = Bᵀ d B` of the 16 tiles `tx0..tx0 + 16` of tile row `ty`, input channels
/// `channels`, into `v` as `[component][k][16]` (`k = channels.len()`); `x` is one image
/// `[Cin, h, w]`.
///
/// # Safety
/// AVX-512F must be available; `x` must hold `cin * h * w` floats and `v` `16 * k * 16`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
pub(crate) unsafe fn input_transform(
    x: *const f32,
    h: usize,
    w: usize,
    ty: usize,
    tx0: usize,
    channels: std::ops::Range<usize>,
    v: *mut f32,
) {
    let zero = _mm512_setzero_ps();
    let k = channels.len();
    let c = 2 * tx0 as isize;
    for (kc, ci) in channels.enumerate() {
        // Rows: t[r] = d[r] B, d[r] = input row 2 ty - 1 + r at columns 2 tx - 1 ..= 2 tx + 2.
        let mut t = [[zero; 4]; 4];
        for (r, tr) in t.iter_mut().enumerate() {
            let iy = (2 * ty + r) as isize - 1;
            if iy < 0 || iy >= h as isize {
                continue;
            }
            *tr = times_b(tile_columns(x.add((ci * h + iy as usize) * w), c, w));
        }
        store_bt_times(&t, v, k, kc);
    }
}

/// `d Bᵀ`-side combination of one row `d` of a 4x4 patch: `(d0 - d2, d1 + d2, d2 - d1, d1 - d3)`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn times_b([d0, d1, d2, d3]: [__m512; 4]) -> [__m512; 4] {
    [
        _mm512_sub_ps(d0, d2),
        _mm512_add_ps(d1, d2),
        _mm512_sub_ps(d2, d1),
        _mm512_sub_ps(d1, d3),
    ]
}

/// `V = Bᵀ t` of the rows `t` ([`times_b`]), stored as channel `kc` of `v`
/// (`[component][k][16]`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::needless_range_loop)]
unsafe fn store_bt_times(t: &[[__m512; 4]; 4], v: *mut f32, k: usize, kc: usize) {
    for j in 0..4 {
        let col = times_b([t[0][j], t[1][j], t[2][j], t[3][j]]);
        for (i, &val) in col.iter().enumerate() {
            _mm512_storeu_ps(v.add(((i * 4 + j) * k + kc) * 16), val);
        }
    }
}

/// For `blocks` consecutive channel blocks of width `CB` and `R` registers of 16 tiles:
/// `M += U ⊙ V` per component over the `k` input channels `ci0..ci0 + k` of `v[r]` (as
/// written by an input transform), component `e` of `U` and `M` taking component `vmap[e]`
/// of `V`; `m[r]` is register `r`'s `M` of the first block, `[component][CB][16]`,
/// overwritten instead when `first`. Each weight is broadcast once for the `R` registers (the
/// driver runs two: half the weight loads per product), and each component goes through all
/// the blocks before the next (its `V` read from L1 by all but the first); each register's
/// and block's sums are the same, in the same order, whatever `R` and `blocks`.
///
/// # Safety
/// AVX-512F must be available; `u` the first block's packed weights (`vmap.len()` components
/// for `cin` channels; the next block's `CB * cin * vmap.len()` floats on), each `v[r]` as
/// many components as `vmap` names for `k` channels, each `m[r]` must hold
/// `blocks * vmap.len() * CB * 16` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
pub(crate) unsafe fn accumulate<const CB: usize, const R: usize>(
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
                let x: [__m512; R] = std::array::from_fn(|r| _mm512_loadu_ps(ve[r].add(kc * 16)));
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

/// [`accumulate`] for every channel block `(start, len)` of a layer ([`channel_blocks`]):
/// `u` the layer's packing for `vmap` (`vmap.len()` components), `chans` = `(cin, ci0, k)`
/// the chunk of input channels, `v` the chunk's transforms of `registers` (1 or 2) registers
/// `v_len` apart, `m` the blocks' `M` of each register, `m_len` apart. Consecutive blocks of
/// one width go through [`accumulate`] together, so that each component of `V` is
/// fetched once for them all (0.98 of the `paper` and `compact` forward passes at one
/// thread against one block after another, docs/DESIGN.md).
///
/// # Safety
/// As for [`accumulate`], for every block.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[inline]
unsafe fn accumulate_blocks(
    blocks: impl Iterator<Item = (usize, usize)>,
    u: *const f32,
    vmap: &[usize],
    (cin, ci0, k): (usize, usize, usize),
    v: *const f32,
    v_len: usize,
    m: *mut f32,
    m_len: usize,
    registers: usize,
) {
    use super::direct::dispatch_block;
    let products = vmap.len();
    let first = ci0 == 0;
    // The blocks of a run of one width through [`accumulate`] together (`channel_blocks`
    // gives at most two runs, the wider blocks first).
    let run = |(start, cb, count): (usize, usize, usize)| {
        let u = u.add(start * cin * products);
        let mb = m.add(start * products * 16);
        if registers == 2 {
            let (v1, m1) = (v.add(v_len), mb.add(m_len));
            dispatch_block!(
                cb,
                accumulate::<_, 2>(count, [v, v1], u, cin, ci0, k, [mb, m1], first, vmap)
            );
        } else {
            dispatch_block!(
                cb,
                accumulate::<_, 1>(count, [v], u, cin, ci0, k, [mb], first, vmap)
            );
        }
    };
    let mut current: Option<(usize, usize, usize)> = None;
    for (start, cb) in blocks {
        current = match current {
            Some((first_start, width, count))
                if width == cb && first_start + width * count == start =>
            {
                Some((first_start, width, count + 1))
            }
            Some(done) => {
                run(done);
                Some((start, cb, 1))
            }
            None => Some((start, cb, 1)),
        };
    }
    if let Some(last) = current {
        run(last);
    }
}

/// The identity component map of F(2x2, 3x3) for [`accumulate`].
pub(crate) const CONV_COMPONENTS: [usize; COMPONENTS] =
    [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15];

/// `Y = Aᵀ M A + bias` (and a ReLU when `relu`) for the channel block of width `CB`, from
/// its `m` ([`accumulate`]), stored as output rows `2 ty`, `2 ty + 1`, columns `2 tx0 ..` of
/// the block's planes (`out`, planes `h * w` apart); `tiles` of the 16 are inside the image.
/// With `max`, each output becomes the [`running_max`] of its present value and `Y`.
///
/// # Safety
/// AVX-512F must be available; `bias` holds the block's `CB` biases; the output rows must be
/// inside the planes (initialised, with `max`) and written by no other thread.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
pub(crate) unsafe fn output_transform<const CB: usize>(
    m: *const f32,
    bias: *const f32,
    out: *mut f32,
    h: usize,
    w: usize,
    ty: usize,
    tx0: usize,
    tiles: usize,
    relu: bool,
    max: bool,
) {
    let valid = 2 * tiles as isize;
    let (m_lo, m_hi) = (lane_mask(0, valid), lane_mask(0, valid - 16));
    for c in 0..CB {
        let y = output_tile::<CB>(m, bias, c, relu);
        for (p, yp) in y.iter().enumerate() {
            // Columns 2 tx and 2 tx + 1 interleaved: one contiguous row of 2 x 16 outputs.
            let (lo, hi) = interleave(yp[0], yp[1]);
            let dst = out.add(c * h * w + (2 * ty + p) * w + 2 * tx0);
            for (at, mask, val) in [(dst, m_lo, lo), (dst.wrapping_add(16), m_hi, hi)] {
                let val = if max {
                    running_max(_mm512_maskz_loadu_ps(mask, at), val)
                } else {
                    val
                };
                _mm512_mask_storeu_ps(at, mask, val);
            }
        }
    }
}

/// `v` where `v > d` or `v` is NaN, else `d`: the running max of
/// [`super::pool::max_over_agents`], lane by lane.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn running_max(d: __m512, v: __m512) -> __m512 {
    let take = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, d) | _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v);
    _mm512_mask_blend_ps(take, d, v)
}

/// `Y[p][q] = (Aᵀ M A)[p][q] + bias` (and a ReLU when `relu`) of output channel `c` of the
/// block of width `CB`, from its `m` ([`accumulate`]), for the 16 tiles of a register.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::needless_range_loop)]
unsafe fn output_tile<const CB: usize>(
    m: *const f32,
    bias: *const f32,
    c: usize,
    relu: bool,
) -> [[__m512; 2]; 2] {
    let zero = _mm512_setzero_ps();
    let at = |i: usize, j: usize| _mm512_loadu_ps(m.add(((i * 4 + j) * CB + c) * 16));
    // s[q][i] = Σ_j M[i][j] A[j][q]; Y[p][q] = Σ_i Aᵀ[p][i] s[q][i].
    let mut s = [[zero; 4]; 2];
    for i in 0..4 {
        s[0][i] = _mm512_add_ps(_mm512_add_ps(at(i, 0), at(i, 1)), at(i, 2));
        s[1][i] = _mm512_sub_ps(_mm512_sub_ps(at(i, 1), at(i, 2)), at(i, 3));
    }
    let b = _mm512_set1_ps(*bias.add(c));
    let mut y = [[zero; 2]; 2];
    for (p, yp) in y.iter_mut().enumerate() {
        for (q, yq) in yp.iter_mut().enumerate() {
            let sq = s[q];
            let sum = if p == 0 {
                _mm512_add_ps(_mm512_add_ps(sq[0], sq[1]), sq[2])
            } else {
                _mm512_sub_ps(_mm512_sub_ps(sq[1], sq[2]), sq[3])
            };
            let val = _mm512_add_ps(sum, b);
            *yq = if relu { _mm512_max_ps(val, zero) } else { val };
        }
    }
    y
}

// ---------------------------------------------------------------------------------------
// F(2x2, 3x3) on narrow images, `W` = 16 or 8 columns (the encoders' BasicBlock convs at
// H/4 and H/8): a row holds too few tiles for a register, so the 16 tiles of one register
// span `32 / W` tile rows (2 rows of 8 tiles at W = 16, 4 of 4 at W = 8), lane
// `l = lr * W / 2 + lc` holding tile `(ty0 + lr, lc)`. The `32 / W` input rows a patch row
// reads for those tile rows fill two registers, and each patch column is one lane
// permutation of them; the transforms and the multiply are the wide form's. The sub-pixel
// form reads the same 4x4 patches, and takes the same layout on narrow inputs
// ([`narrow_subpixel_input_transform`]; its output rows stored by tile row).
// ---------------------------------------------------------------------------------------

/// Narrow image widths the Winograd path takes.
pub(crate) fn is_narrow(w: usize) -> bool {
    w == 8 || w == 16
}

/// Tile rows per register at width `W`.
const fn narrow_tile_rows(w: usize) -> usize {
    32 / w
}

/// Patch row `r` of the tile rows `ty0 ..` of one `[h, W]` plane: input rows
/// `2 (ty0 + k) - 1 + r` for `k < 32 / W`, row `k` at lanes `k W ..` of the pair, zero
/// outside `0..h`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn narrow_rows<const W: usize>(plane: *const f32, h: usize, y0: isize) -> [__m512; 2] {
    let mut pair = [_mm512_setzero_ps(); 2];
    for k in 0..narrow_tile_rows(W) {
        let y = y0 + 2 * k as isize;
        if y < 0 || y >= h as isize {
            continue;
        }
        let (half, off) = (k * W / 16, k * W % 16);
        let mask = lane_mask(off as isize, (off + W) as isize);
        // Masked-off lanes are not read: the address may lie before the row.
        let src = plane.add(y as usize * W).wrapping_sub(off);
        pair[half] = _mm512_mask_loadu_ps(pair[half], mask, src);
    }
    pair
}

/// For each patch column `c`: the lane of [`narrow_rows`]' pair that tile lane `l` reads
/// (input column `2 lc - 1 + c` of its row), and the lanes whose column is inside `0..w`.
/// A `const fn`, so that each width's table is built at compile time.
const fn narrow_columns(w: usize) -> [([i32; 16], u16); 4] {
    let tiles_w = w / 2;
    let mut table = [([0i32; 16], 0u16); 4];
    let mut c = 0;
    while c < 4 {
        let mut l = 0;
        while l < 16 {
            let (lr, lc) = (l / tiles_w, l % tiles_w);
            let col = (2 * lc + c) as isize - 1;
            if col >= 0 && col < w as isize {
                table[c].0[l] = (lr * w) as i32 + col as i32;
                table[c].1 |= 1 << l;
            }
            l += 1;
        }
        c += 1;
    }
    table
}

/// `V = Bᵀ d B` of the 16 tiles of tile rows `ty0 ..` of images `W` wide, input channels
/// `channels`, into `v` as `[component][k][16]`; `x` is one image `[Cin, h, W]`.
///
/// # Safety
/// AVX-512F must be available; `x` must hold `cin * h * W` floats and `v` `16 * k * 16`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn narrow_input_transform<const W: usize>(
    x: *const f32,
    h: usize,
    ty0: usize,
    channels: std::ops::Range<usize>,
    v: *mut f32,
) {
    let zero = _mm512_setzero_ps();
    let k = channels.len();
    let index = narrow_index::<W>();
    for (kc, ci) in channels.enumerate() {
        let plane = x.add(ci * h * W);
        let mut t = [[zero; 4]; 4];
        for (r, tr) in t.iter_mut().enumerate() {
            *tr = times_b(narrow_patch_row::<W>(plane, h, ty0, r, &index));
        }
        store_bt_times(&t, v, k, kc);
    }
}

/// [`narrow_columns`]' lane permutations in registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn narrow_index<const W: usize>() -> [__m512i; 4] {
    let columns = const { narrow_columns(W) };
    std::array::from_fn(|c| _mm512_loadu_si512(columns[c].0.as_ptr().cast()))
}

/// The four columns of patch row `r` of the 16 tiles of tile rows `ty0 ..` of one `[h, W]`
/// plane (`index` from [`narrow_index`]), zero outside the image.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn narrow_patch_row<const W: usize>(
    plane: *const f32,
    h: usize,
    ty0: usize,
    r: usize,
    index: &[__m512i; 4],
) -> [__m512; 4] {
    let columns = const { narrow_columns(W) };
    let [lo, hi] = narrow_rows::<W>(plane, h, 2 * ty0 as isize - 1 + r as isize);
    std::array::from_fn(|c| _mm512_maskz_permutex2var_ps(columns[c].1, lo, index[c], hi))
}

/// `Y = Aᵀ M A + bias` (and a ReLU when `relu`) for the channel block of width `CB` of the
/// tile rows `ty0 ..` of images `W` wide, stored in the block's planes (`out`, `h x W`);
/// output rows past `h` are not written.
///
/// # Safety
/// AVX-512F must be available; `bias` holds the block's `CB` biases; the output rows must be
/// written by no other thread.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn narrow_output_transform<const CB: usize, const W: usize>(
    m: *const f32,
    bias: *const f32,
    out: *mut f32,
    h: usize,
    ty0: usize,
    relu: bool,
) {
    for c in 0..CB {
        let y = output_tile::<CB>(m, bias, c, relu);
        for (p, yp) in y.iter().enumerate() {
            // Interleaved, tile row `lr`'s output row `2 (ty0 + lr) + p` is lanes
            // `lr W .. (lr + 1) W` of the pair.
            let (lo, hi) = interleave(yp[0], yp[1]);
            for lr in 0..narrow_tile_rows(W) {
                let row = 2 * (ty0 + lr) + p;
                if row >= h {
                    break;
                }
                let (half, off) = (lr * W / 16, lr * W % 16);
                let val = if half == 0 { lo } else { hi };
                let mask = lane_mask(off as isize, (off + W) as isize);
                let dst = out.add(c * h * W + row * W).wrapping_sub(off);
                _mm512_mask_storeu_ps(dst, mask, val);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// ConvTranspose(4, 2, 1) in sub-pixel form: four 2x2 convolutions, one per output parity
// `(a, b)`, each done as F(2x2, 2x2) (9 multiply-adds per 2x2 tile instead of 16). The tile is
// 2x2 input positions; the four parities read 3x3 patches inside one 4x4 input patch (rows
// and columns `-1 ..= 2` around the tile), whose transforms share five row and five column
// combinations: `r0 - r1, r1, r2 - r1, r2, r3 - r2` (parity 0 takes the first three, parity 1
// the last three, its first as `r1 - r2`, the sign folded into `U`). So one input transform
// of 25 components serves 36 products.
// ---------------------------------------------------------------------------------------

/// Products per tile of the sub-pixel form: 4 parities x 3 x 3.
pub(crate) const SUBPIXEL_COMPONENTS: usize = 36;

/// Distinct transformed input components (5 x 5).
pub(crate) const SUBPIXEL_INPUTS: usize = 25;

/// Input channels per chunk of the sub-pixel form (`V` 50 KiB at 32: measured faster than 8 or
/// 16, which reload each block's `M` once per chunk).
pub(crate) const SUBPIXEL_CHANNEL_CHUNK: usize = 32;

/// Row (or column) combination of parity `a`'s F(2, 2) component `i`, and its sign.
const SUBPIXEL_COMBO: [[(usize, f64); 3]; 2] = [
    [(0, 1.0), (1, 1.0), (2, 1.0)],
    [(2, -1.0), (3, 1.0), (4, 1.0)],
];

/// Component `e = ((a * 2 + b) * 3 + i) * 3 + j` of the sub-pixel form reads input component
/// `row combo * 5 + column combo`.
pub(crate) const SUBPIXEL_VMAP: [usize; SUBPIXEL_COMPONENTS] = {
    let mut map = [0; SUBPIXEL_COMPONENTS];
    let mut e = 0;
    while e < SUBPIXEL_COMPONENTS {
        let (ab, ij) = (e / 9, e % 9);
        let (a, b, i, j) = (ab / 2, ab % 2, ij / 3, ij % 3);
        map[e] = SUBPIXEL_COMBO[a][i].0 * 5 + SUBPIXEL_COMBO[b][j].0;
        e += 1;
    }
    map
};

/// Packs `U_ab = ± G k_ab Gᵀ` (`G = [[1, 0], [1, 1], [0, 1]]`) of the four parities'
/// 2x2 kernels, `k_ab[p][q] = w(ci, co, ky(a, p), kx(b, q))` for the taps `taps`, as
/// `[block][component][Cin][len]`; block `(start, len)` begins at `start * Cin * 36`.
pub(crate) fn pack_subpixel_winograd(
    w: impl Fn(usize, usize, usize, usize) -> f32,
    cin: usize,
    cout: usize,
    taps: &[[(isize, usize); 2]; 2],
) -> Vec<f32> {
    const G: [[f64; 2]; 3] = [[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
    let mut packed = vec![0.0f32; cout * cin * SUBPIXEL_COMPONENTS];
    for (start, len) in channel_blocks(cout) {
        let base = start * cin * SUBPIXEL_COMPONENTS;
        for c in 0..len {
            for ci in 0..cin {
                for a in 0..2 {
                    for b in 0..2 {
                        for i in 0..3 {
                            for j in 0..3 {
                                let mut u = 0.0f64;
                                for (p, gp) in G[i].iter().enumerate() {
                                    for (q, gq) in G[j].iter().enumerate() {
                                        let k = w(ci, start + c, taps[a][p].1, taps[b][q].1);
                                        u += gp * f64::from(k) * gq;
                                    }
                                }
                                u *= SUBPIXEL_COMBO[a][i].1 * SUBPIXEL_COMBO[b][j].1;
                                let e = ((a * 2 + b) * 3 + i) * 3 + j;
                                packed[base + (e * cin + ci) * len + c] = u as f32;
                            }
                        }
                    }
                }
            }
        }
    }
    packed
}

/// The 25 input components of the sub-pixel form for the 16 tiles `tx0..tx0 + 16` of tile
/// row `ty` (input rows `2 ty - 1 ..= 2 ty + 2`, columns `2 tx - 1 ..= 2 tx + 2`), input
/// channels `channels`, into `v` as `[component][k][16]`; `x` is one image `[Cin, h, w]`.
///
/// # Safety
/// AVX-512F must be available; `x` must hold `cin * h * w` floats and `v` `25 * k * 16`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::needless_range_loop)]
pub(crate) unsafe fn subpixel_input_transform(
    x: *const f32,
    h: usize,
    w: usize,
    ty: usize,
    tx0: usize,
    channels: std::ops::Range<usize>,
    v: *mut f32,
) {
    let zero = _mm512_setzero_ps();
    let k = channels.len();
    let c = 2 * tx0 as isize;
    for (kc, ci) in channels.enumerate() {
        let mut t = [[zero; 5]; 4];
        for (r, tr) in t.iter_mut().enumerate() {
            let iy = (2 * ty + r) as isize - 1;
            if iy < 0 || iy >= h as isize {
                continue;
            }
            *tr = subpixel_combos(tile_columns(x.add((ci * h + iy as usize) * w), c, w));
        }
        store_subpixel_columns(&t, v, k, kc);
    }
}

/// The five combinations `r0 - r1, r1, r2 - r1, r2, r3 - r2` of the sub-pixel form's 4-vector.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn subpixel_combos(d: [__m512; 4]) -> [__m512; 5] {
    [
        _mm512_sub_ps(d[0], d[1]),
        d[1],
        _mm512_sub_ps(d[2], d[1]),
        d[2],
        _mm512_sub_ps(d[3], d[2]),
    ]
}

/// The column combinations of the rows' combinations `t`, stored as channel `kc` of `v`
/// (`[component][k][16]`, component `5 i + j`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::needless_range_loop)]
unsafe fn store_subpixel_columns(t: &[[__m512; 5]; 4], v: *mut f32, k: usize, kc: usize) {
    for j in 0..5 {
        let col = subpixel_combos([t[0][j], t[1][j], t[2][j], t[3][j]]);
        for (i, &val) in col.iter().enumerate() {
            _mm512_storeu_ps(v.add(((i * 5 + j) * k + kc) * 16), val);
        }
    }
}

/// [`subpixel_input_transform`] on inputs `W` = 16 or 8 wide, the 16 tiles spanning the tile
/// rows `ty0 ..` as in [`narrow_input_transform`] (the same 4x4 patches).
///
/// # Safety
/// AVX-512F must be available; `x` must hold `cin * h * W` floats and `v` `25 * k * 16`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn narrow_subpixel_input_transform<const W: usize>(
    x: *const f32,
    h: usize,
    ty0: usize,
    channels: std::ops::Range<usize>,
    v: *mut f32,
) {
    let zero = _mm512_setzero_ps();
    let k = channels.len();
    let index = narrow_index::<W>();
    for (kc, ci) in channels.enumerate() {
        let plane = x.add(ci * h * W);
        let mut t = [[zero; 5]; 4];
        for (r, tr) in t.iter_mut().enumerate() {
            *tr = subpixel_combos(narrow_patch_row::<W>(plane, h, ty0, r, &index));
        }
        store_subpixel_columns(&t, v, k, kc);
    }
}

/// `Y_ab = Aᵀ M_ab A + bias` (`Aᵀ = [[1, 1, 0], [0, 1, 1]]`, a ReLU when `relu`) for the four
/// parities of the channel block of width `CB`, from its `m` ([`accumulate`] with
/// [`SUBPIXEL_VMAP`]), stored as output rows `4 ty ..= 4 ty + 3` of the block's planes
/// (`out`, `2h x 2w`, planes `4 h w` apart), 4 x `tiles` columns from `4 tx0`.
///
/// # Safety
/// AVX-512F must be available; `bias` holds the block's `CB` biases; the rows must be inside
/// the planes and written by no other thread.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
pub(crate) unsafe fn subpixel_output_transform<const CB: usize, const NARROW: bool>(
    m: *const f32,
    bias: *const f32,
    out: *mut f32,
    h: usize,
    w: usize,
    ty: usize,
    tx0: usize,
    tiles: usize,
    relu: bool,
) {
    let zero = _mm512_setzero_ps();
    let pairs_lo = _mm512_setr_epi64(0, 8, 1, 9, 2, 10, 3, 11);
    let pairs_hi = _mm512_setr_epi64(4, 12, 5, 13, 6, 14, 7, 15);
    let wo = 2 * w;
    let valid = 4 * tiles as isize;
    let masks: [u16; 4] = std::array::from_fn(|q| lane_mask(0, valid - 16 * q as isize));
    for c in 0..CB {
        let b = _mm512_set1_ps(*bias.add(c));
        // y[a][b][p][q]: parity (a, b) at tile position (p, q).
        let mut y = [[[[zero; 2]; 2]; 2]; 2];
        for a in 0..2 {
            for bb in 0..2 {
                let base = (a * 2 + bb) * 9;
                let at =
                    |i: usize, j: usize| _mm512_loadu_ps(m.add(((base + i * 3 + j) * CB + c) * 16));
                let mut s = [[zero; 3]; 2];
                for i in 0..3 {
                    s[0][i] = _mm512_add_ps(at(i, 0), at(i, 1));
                    s[1][i] = _mm512_add_ps(at(i, 1), at(i, 2));
                }
                for p in 0..2 {
                    for q in 0..2 {
                        let sum = _mm512_add_ps(s[q][p], s[q][p + 1]);
                        let val = _mm512_add_ps(sum, b);
                        y[a][bb][p][q] = if relu { _mm512_max_ps(val, zero) } else { val };
                    }
                }
            }
        }
        for p in 0..2 {
            for a in 0..2 {
                // Output row 4 ty + 2 p + a, columns 4 t + 2 q + b: interleave the four
                // (q, b) vectors lane by lane.
                let (f0, f1, f2, f3) = (y[a][0][p][0], y[a][1][p][0], y[a][0][p][1], y[a][1][p][1]);
                let (a_lo, a_hi) = interleave(f0, f1);
                let (b_lo, b_hi) = interleave(f2, f3);
                let pd = |x: __m512, i: __m512i, z: __m512| {
                    _mm512_castpd_ps(_mm512_permutex2var_pd(
                        _mm512_castps_pd(x),
                        i,
                        _mm512_castps_pd(z),
                    ))
                };
                let rows = [
                    pd(a_lo, pairs_lo, b_lo),
                    pd(a_lo, pairs_hi, b_lo),
                    pd(a_hi, pairs_lo, b_hi),
                    pd(a_hi, pairs_hi, b_hi),
                ];
                if NARROW {
                    // Tile row `ty + lr`'s `2 w` outputs are vectors `lr 2w / 16 ..` of the
                    // four (`w` 16 or 8: whole vectors).
                    let per_row = 2 * w / 16;
                    for lr in 0..narrow_tile_rows(w) {
                        let row = 4 * (ty + lr) + 2 * p + a;
                        if row >= 2 * h {
                            break;
                        }
                        let dst = out.add(c * 4 * h * w + row * wo);
                        for q in 0..per_row {
                            _mm512_storeu_ps(dst.add(16 * q), rows[lr * per_row + q]);
                        }
                    }
                    continue;
                }
                let dst = out.add(c * 4 * h * w + (4 * ty + 2 * p + a) * wo + 4 * tx0);
                for (q, &val) in rows.iter().enumerate() {
                    _mm512_mask_storeu_ps(dst.wrapping_add(16 * q), masks[q], val);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// The driver both forms share.
// ---------------------------------------------------------------------------------------

/// Which Winograd form [`forward`] runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Form {
    /// F(2x2, 3x3) for Conv(3, 1, 1): output `[Cout, h, w]`.
    Conv3x3,
    /// F(4x4, 3x3) for Conv(3, 1, 1) ([`super::winograd_f4`]), on the images it
    /// [`takes`](super::winograd_f4::takes): output `[Cout, h, w]`.
    Conv3x3F4,
    /// F(2x2, 2x2) for the four sub-pixel convolutions of ConvTranspose(4, 2, 1): output
    /// `[Cout, 2h, 2w]`.
    Subpixel,
    /// F(2x2, 3x3) at stride 2 for Conv(3, 2, 1) ([`super::winograd_s2`]), on the images it
    /// [`takes`](super::winograd_s2::takes): output `[Cout, h / 2, w / 2]`.
    Conv3x3S2,
}

impl Form {
    fn components(self) -> &'static [usize] {
        match self {
            Form::Conv3x3 => &CONV_COMPONENTS,
            Form::Conv3x3F4 => &super::winograd_f4::VMAP,
            Form::Subpixel => &SUBPIXEL_VMAP,
            Form::Conv3x3S2 => &super::winograd_s2::VMAP,
        }
    }

    fn inputs(self) -> usize {
        match self {
            Form::Conv3x3 => COMPONENTS,
            Form::Conv3x3F4 => super::winograd_f4::COMPONENTS,
            Form::Subpixel => SUBPIXEL_INPUTS,
            Form::Conv3x3S2 => super::winograd_s2::COMPONENTS,
        }
    }

    /// Input channels per chunk on a `w`-wide image.
    fn chunk(self, w: usize) -> usize {
        match self {
            Form::Conv3x3 => CHANNEL_CHUNK,
            Form::Conv3x3F4 => super::winograd_f4::channel_chunk(w),
            Form::Subpixel => SUBPIXEL_CHANNEL_CHUNK,
            Form::Conv3x3S2 => super::winograd_s2::CHANNEL_CHUNK,
        }
    }

    /// Output values of a plane of an `h x w` input.
    fn out_plane(self, h: usize, w: usize) -> usize {
        match self {
            Form::Conv3x3 | Form::Conv3x3F4 => h * w,
            Form::Subpixel => 4 * h * w,
            Form::Conv3x3S2 => (h / 2) * (w / 2),
        }
    }

    /// Input rows (and columns) per tile.
    fn tile(self) -> usize {
        match self {
            Form::Conv3x3F4 | Form::Conv3x3S2 => 4,
            Form::Conv3x3 | Form::Subpixel => 2,
        }
    }
}

/// Where [`forward`] puts each image's output.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Destination {
    /// Image `i`'s output is output `i`.
    Each,
    /// As [`Destination::Each`], written into the caller's `len` floats at `dst` (every one
    /// written; the returned vector is then empty); `len` must be the outputs' size.
    EachInto { dst: *mut f32, len: usize },
    /// Eq. 16's fusion, one output: the running max, in image order, of the caller's `len`
    /// floats at `dst` (initialised) and the ReLU'd outputs of every image, left at `dst`
    /// (the returned vector is then empty), without the per-image maps; `len` must be one
    /// output's size, and the form one the plan lets take it
    /// ([`super::plan::takes_running_max`]).
    MaxOnto { dst: *mut f32, len: usize },
}

/// The BasicBlock's 1x1, stride-2 shortcut, computed by [`forward`] of
/// [`Form::Conv3x3S2`] beside the block's first conv from the same input transform: its
/// inputs `x[2 oy][2 ox]` are components `(0, 0)`, `(0, 1)`, `(1, 0)`, `(1, 1)` of the 2x2
/// tile's `V`, so it costs four multiply-adds per tile and channel pair and no pass of its
/// own over the input.
#[derive(Clone, Copy)]
pub(crate) struct Shortcut<'a> {
    /// Weights from [`super::winograd_s2::pack_shortcut`].
    pub packed: &'a [f32],
    /// `cout` biases.
    pub bias: &'a [f32],
    pub cout: usize,
    /// The shortcut's `n * cout * (h / 2) * (w / 2)` outputs, every one written.
    pub dst: super::SharedMut,
}

/// Input rows per task (8 tile rows).
const BAND_ROWS: usize = 16;

/// Narrowest (even) image [`forward`] takes: 16 tiles of 2 columns per register.
pub(crate) const MIN_WIDTH: usize = 32;

/// Runs `form` on `n` images `x` `[n, cin, h, w]` with the weights `packed` by
/// [`pack_winograd`] or [`pack_subpixel_winograd`]: one task per (image, band of
/// [`BAND_ROWS`] input rows); per register of 16 tiles (of a tile row, or of `32 / w` tile
/// rows of a narrow image, or F(4x4, 3x3)'s [`super::winograd_f4::stacked`] rows) and chunk
/// of input channels, one input transform shared by every channel block, and the registers
/// of a band multiplied two at a time ([`accumulate`]; where a band is one register,
/// [`Destination::Each`] runs two images a task for it). [`Destination::MaxOnto`] runs one task per
/// band, every image in turn onto the caller's map.
///
/// The kernel plan ([`super::plan`]) chooses the form for the image, so the image is one
/// the form takes: even sides and `w >= MIN_WIDTH`, or 8 or 16 wide for F(2x2, 3x3) and the
/// sub-pixel form, what [`super::winograd_f4::takes`] or [`super::winograd_s2::takes`] for
/// theirs; the shortcut only beside the stride-2 form into [`Destination::Each`]. A call outside
/// them panics (the tiles would read and write outside the images).
///
/// # Safety
/// AVX-512F must be available; `x` must hold `n * cin * h * w` floats, `packed` the packing
/// of `form` for `cin` and `cout`, `bias` (if any) `cout` values.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn forward(
    form: Form,
    packed: &[f32],
    bias: Option<&[f32]>,
    x: &[f32],
    n: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    relu: bool,
    outputs: Destination,
    shortcut: Option<Shortcut>,
) -> Vec<f32> {
    let narrow = matches!(form, Form::Conv3x3 | Form::Subpixel) && is_narrow(w);
    let f4 = form == Form::Conv3x3F4;
    let s2 = form == Form::Conv3x3S2;
    let takes = match form {
        Form::Conv3x3 | Form::Subpixel => {
            h.is_multiple_of(2) && w.is_multiple_of(2) && (w >= MIN_WIDTH || narrow)
        }
        Form::Conv3x3F4 => super::winograd_f4::takes(h, w, cin),
        Form::Conv3x3S2 => super::winograd_s2::takes(h, w, cin),
    };
    assert!(
        takes,
        "{form:?} does not take a {h}x{w} image of {cin} channels"
    );
    assert!(
        shortcut.is_none() || (s2 && matches!(outputs, Destination::Each)),
        "the shortcut runs beside the stride-2 form into its own outputs only"
    );
    // Tile rows per register: `32 / w` on the narrow F(2x2, 3x3) images; F(4x4, 3x3) on 32 or
    // 16 columns, 2 or 4 (a band's 16 input rows are 4 tile rows, so only the last band's
    // last register may lack rows, which then lie outside the image); else 1.
    let stacked = if narrow {
        narrow_tile_rows(w)
    } else if f4 {
        super::winograd_f4::stacked(w)
    } else if s2 {
        super::winograd_s2::stacked(w)
    } else {
        1
    };
    // The images of each output, in order.
    let (max, sources): (bool, Vec<std::ops::Range<usize>>) = match outputs {
        Destination::Each | Destination::EachInto { .. } => {
            (false, (0..n).map(|i| i..i + 1).collect())
        }
        Destination::MaxOnto { .. } => {
            let conv = matches!(form, Form::Conv3x3 | Form::Conv3x3F4);
            assert!(
                conv && stacked == 1,
                "the running max is taken by the stride-1 forms at one tile row a register"
            );
            (true, std::iter::once(0..n).collect())
        }
    };
    use super::direct::dispatch_block;
    use super::winograd_f4::output_transform as output_transform_f4;
    use super::winograd_s2::output_transform as output_transform_s2;
    use super::winograd_s2::shortcut_output as shortcut_output_s2;
    use super::winograd_s2::SHORTCUT_VMAP;
    use super::SharedMut;
    use rayon::prelude::*;
    thread_local! {
        /// `V` of one channel chunk, `M` of every channel block, and the shortcut's `M`.
        static TRANSFORMED: std::cell::RefCell<(Vec<f32>, Vec<f32>, Vec<f32>)> =
            const { std::cell::RefCell::new((Vec::new(), Vec::new(), Vec::new())) };
    }
    let blocks: Vec<_> = channel_blocks(cout).collect();
    let vmap = form.components();
    let (products, chunk) = (vmap.len(), form.chunk(w));
    let tile = form.tile();
    let tiles_w = w / tile;
    let image_len = cin * h * w;
    let plane = form.out_plane(h, w);
    let zeros = vec![0.0f32; cout];
    let bias = bias.unwrap_or(&zeros);
    let bands = h.div_ceil(BAND_ROWS);
    let len = sources.len() * cout * plane;
    let into = match outputs {
        Destination::EachInto { dst, len: given } | Destination::MaxOnto { dst, len: given } => {
            assert_eq!(given, len, "the caller's outputs are not the outputs' size");
            Some(dst)
        }
        Destination::Each => None,
    };
    // The running max starts from zero (or from the caller's values); otherwise every
    // output is written once.
    let mut out: Vec<f32> = if into.is_some() {
        Vec::new()
    } else if max {
        vec![0.0; len]
    } else {
        Vec::with_capacity(len)
    };
    let dst = SharedMut(into.unwrap_or(out.as_mut_ptr()));
    // Registers of 16 tiles of a band: `(tile row, first tile, tiles)` along each tile row,
    // or each over `stacked` tile rows from the first.
    let registers_of = |band: usize| -> Vec<(usize, usize, usize)> {
        let tile_rows = band * BAND_ROWS / tile..((band + 1) * BAND_ROWS).min(h) / tile;
        if stacked > 1 {
            let rows = tile_rows.clone().step_by(stacked);
            rows.map(|ty| (ty, 0, 16)).collect()
        } else {
            let along = |ty| {
                (0..tiles_w)
                    .step_by(16)
                    .map(move |tx0| (ty, tx0, (tiles_w - tx0).min(16)))
            };
            tile_rows.clone().flat_map(along).collect()
        }
    };
    // Where a band is one register (small images), each task takes two images, so that the
    // multiply still runs on pairs of registers.
    let sources = if !max && registers_of(0).len() == 1 {
        (0..n).step_by(2).map(|i| i..(i + 2).min(n)).collect()
    } else {
        sources
    };
    // Output of image `img` of source `target`: its own, or the group's running max.
    let output_of = |target: usize, img: usize| if max { target } else { img };
    (0..sources.len() * bands).into_par_iter().for_each(|t| {
        let (target, band) = (t / bands, t % bands);
        let registers = registers_of(band);
        TRANSFORMED.with_borrow_mut(|(v, m, m_sc)| {
            // Two registers at a time (their `V` and `M` side by side), so that each weight
            // loaded serves 32 tiles ([`accumulate`]); a last odd one alone.
            let (v_len, m_len) = (form.inputs() * chunk * 16, products * cout * 16);
            v.resize(2 * v_len, 0.0);
            m.resize(2 * m_len, 0.0);
            let sc_products = SHORTCUT_VMAP.len();
            let sc_m_len = shortcut.map_or(0, |sc| sc_products * sc.cout * 16);
            m_sc.resize(2 * sc_m_len, 0.0);
            // The task's registers, image by image (so a running max takes the images in
            // order at every output).
            let items: Vec<(usize, (usize, usize, usize))> = sources[target]
                .clone()
                .flat_map(|img| registers.iter().map(move |&r| (img, r)))
                .collect();
            for pair in items.chunks(2) {
                // SAFETY: as the caller promised; `v` and `m` have the sizes set above;
                // each task writes the output rows of tile row `ty` (h is even) of its own
                // outputs (its images', or its group's) and band only, so the tasks
                // together write all `len` outputs (once each, or in turn for the images of a
                // group, inside one task).
                unsafe {
                    for ci0 in (0..cin).step_by(chunk) {
                        let k = (cin - ci0).min(chunk);
                        for (r, &(img, (ty, tx0, _))) in pair.iter().enumerate() {
                            let xs = x.as_ptr().add(img * image_len);
                            let vs = v.as_mut_ptr().add(r * v_len);
                            let chans = ci0..ci0 + k;
                            match form {
                                Form::Conv3x3 if narrow => match w {
                                    8 => narrow_input_transform::<8>(xs, h, ty, chans, vs),
                                    _ => narrow_input_transform::<16>(xs, h, ty, chans, vs),
                                },
                                Form::Conv3x3 => input_transform(xs, h, w, ty, tx0, chans, vs),
                                Form::Conv3x3F4 => super::winograd_f4::input_transform(
                                    xs, h, w, ty, tx0, chans, vs,
                                ),
                                Form::Subpixel if narrow => match w {
                                    8 => narrow_subpixel_input_transform::<8>(xs, h, ty, chans, vs),
                                    _ => {
                                        narrow_subpixel_input_transform::<16>(xs, h, ty, chans, vs)
                                    }
                                },
                                Form::Subpixel => {
                                    subpixel_input_transform(xs, h, w, ty, tx0, chans, vs)
                                }
                                Form::Conv3x3S2 => super::winograd_s2::input_transform(
                                    xs, h, w, ty, tx0, chans, vs,
                                ),
                            }
                        }
                        let (vp, regs) = (v.as_ptr(), pair.len());
                        let chans = (cin, ci0, k);
                        let (u, mp) = (packed.as_ptr(), m.as_mut_ptr());
                        accumulate_blocks(
                            blocks.iter().copied(),
                            u,
                            vmap,
                            chans,
                            vp,
                            v_len,
                            mp,
                            m_len,
                            regs,
                        );
                        if let Some(sc) = shortcut {
                            let (u, mp) = (sc.packed.as_ptr(), m_sc.as_mut_ptr());
                            let blocks = channel_blocks(sc.cout);
                            let vm = SHORTCUT_VMAP.as_slice();
                            accumulate_blocks(blocks, u, vm, chans, vp, v_len, mp, sc_m_len, regs);
                        }
                    }
                    for (r, &(img, (ty, tx0, tiles))) in pair.iter().enumerate() {
                        if let Some(sc) = shortcut {
                            for (start, cb) in channel_blocks(sc.cout) {
                                let mb = m_sc.as_ptr().add(r * sc_m_len + start * sc_products * 16);
                                let b = sc.bias.as_ptr().add(start);
                                let o = sc.dst.get().add((img * sc.cout + start) * plane);
                                dispatch_block!(
                                    cb,
                                    shortcut_output_s2::<_>(mb, b, o, h, w, ty, tx0, tiles)
                                );
                            }
                        }
                        let output = output_of(target, img);
                        for &(start, cb) in &blocks {
                            let mb = m.as_ptr().add(r * m_len + start * products * 16);
                            let b = bias.as_ptr().add(start);
                            let o = dst.get().add((output * cout + start) * plane);
                            match form {
                                Form::Conv3x3 if narrow && w == 8 => dispatch_block!(
                                    cb,
                                    narrow_output_transform::<_, 8>(mb, b, o, h, ty, relu)
                                ),
                                Form::Conv3x3 if narrow => dispatch_block!(
                                    cb,
                                    narrow_output_transform::<_, 16>(mb, b, o, h, ty, relu)
                                ),
                                Form::Conv3x3 => dispatch_block!(
                                    cb,
                                    output_transform::<_>(
                                        mb, b, o, h, w, ty, tx0, tiles, relu, max
                                    )
                                ),
                                Form::Conv3x3F4 => dispatch_block!(
                                    cb,
                                    output_transform_f4::<_>(
                                        mb, b, o, h, w, ty, tx0, tiles, relu, max
                                    )
                                ),
                                Form::Subpixel if narrow => dispatch_block!(
                                    cb,
                                    subpixel_output_transform::<_, true>(
                                        mb, b, o, h, w, ty, tx0, tiles, relu
                                    )
                                ),
                                Form::Subpixel => dispatch_block!(
                                    cb,
                                    subpixel_output_transform::<_, false>(
                                        mb, b, o, h, w, ty, tx0, tiles, relu
                                    )
                                ),
                                Form::Conv3x3S2 => dispatch_block!(
                                    cb,
                                    output_transform_s2::<_>(mb, b, o, h, w, ty, tx0, tiles, relu)
                                ),
                            }
                        }
                    }
                }
            }
        });
    });
    if into.is_none() {
        // SAFETY: the tasks wrote every element of the `len` outputs (or `out` was zeroed).
        unsafe { out.set_len(len) };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::direct::dispatch_block;

    /// [`accumulate`] on two registers and three blocks at once gives each register and block
    /// the bits it gets alone (one register, one block): overwriting (`first`) and adding
    /// onto earlier sums, a channel range starting inside `Cin`, every block width, and a
    /// component map that reuses components.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn accumulate_on_two_registers_equals_each_alone() {
        if !crate::kernels::has_avx512() {
            eprintln!("skipped: no AVX-512 on this CPU");
            return;
        }
        let (cin, ci0, k, blocks) = (21usize, 5usize, 13usize, 3usize);
        let vmap = SUBPIXEL_VMAP;
        let values = |seed: u32, len: usize| -> Vec<f32> {
            (0..len as u32)
                .map(|i| ((i.wrapping_mul(2_654_435_761) ^ seed) % 2001) as f32 / 1000.0 - 1.0)
                .collect()
        };
        for cb in 1..=12 {
            let (u_block, m_block) = (vmap.len() * cin * cb, vmap.len() * cb * 16);
            let u = values(1, blocks * u_block);
            let v: Vec<Vec<f32>> = (0..2)
                .map(|r| values(2 + r, SUBPIXEL_INPUTS * k * 16))
                .collect();
            let start: Vec<Vec<f32>> = (0..2).map(|r| values(4 + r, blocks * m_block)).collect();
            for first in [true, false] {
                let mut alone = start.clone();
                let mut pair = start.clone();
                // SAFETY: the CPU has AVX-512F (checked above); the buffers have the sizes
                // `accumulate` needs for `blocks` blocks of `cb`, `cin`, `k` and `vmap`.
                unsafe {
                    for (r, m) in alone.iter_mut().enumerate() {
                        for b in 0..blocks {
                            dispatch_block!(
                                cb,
                                accumulate::<_, 1>(
                                    1,
                                    [v[r].as_ptr()],
                                    u.as_ptr().add(b * u_block),
                                    cin,
                                    ci0,
                                    k,
                                    [m.as_mut_ptr().add(b * m_block)],
                                    first,
                                    &vmap
                                )
                            );
                        }
                    }
                    let (m0, m1) = pair.split_at_mut(1);
                    dispatch_block!(
                        cb,
                        accumulate::<_, 2>(
                            blocks,
                            [v[0].as_ptr(), v[1].as_ptr()],
                            u.as_ptr(),
                            cin,
                            ci0,
                            k,
                            [m0[0].as_mut_ptr(), m1[0].as_mut_ptr()],
                            first,
                            &vmap
                        )
                    );
                }
                for r in 0..2 {
                    let same = alone[r]
                        .iter()
                        .zip(&pair[r])
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "block {cb}, first {first}, register {r}");
                }
            }
        }
    }
}
