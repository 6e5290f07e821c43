//! Winograd F(2x2, 3x3) for Conv(3, 1, 1): 4x4 input patches, 16 multiply-adds per 2x2 tile
//! and channel pair instead of 36 (the driver's [`super::accumulate`]), on images at least
//! 32 wide a tile row a register, or on 8- and 16-wide images several tile rows a register
//! (the narrow layout of [`super::shared`]).

#[cfg(target_arch = "x86_64")]
use super::lanes::Lanes;

use super::shared::*;
#[cfg(target_arch = "x86_64")]
use crate::kernels::direct::lane_mask;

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

/// `V = Bᵀ d B` of the 16 tiles `tx0..tx0 + 16` of tile row `ty`, input channels
/// `channels`, into `v` as `[component][k][16]` (`k = channels.len()`); `x` is one image
/// `[Cin, h, w]`.
///
/// # Safety
/// The features of `L`'s level must be available; `x` must hold `cin * h * w` floats and `v` `16 * k * 16`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
pub(crate) unsafe fn input_transform<L: Lanes>(
    x: *const f32,
    h: usize,
    w: usize,
    ty: usize,
    tx0: usize,
    channels: std::ops::Range<usize>,
    v: *mut f32,
) {
    let zero = L::zero();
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
            *tr = times_b::<L>(tile_columns_2::<L>(x.add((ci * h + iy as usize) * w), c, w));
        }
        store_bt_times::<L>(&t, v, k, kc);
    }
}

/// `d Bᵀ`-side combination of one row `d` of a 4x4 patch: `(d0 - d2, d1 + d2, d2 - d1, d1 - d3)`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn times_b<L: Lanes>([d0, d1, d2, d3]: [L::V; 4]) -> [L::V; 4] {
    [
        L::sub(d0, d2),
        L::add(d1, d2),
        L::sub(d2, d1),
        L::sub(d1, d3),
    ]
}

/// `V = Bᵀ t` of the rows `t` ([`times_b`]), stored as channel `kc` of `v`
/// (`[component][k][16]`).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
pub(crate) unsafe fn store_bt_times<L: Lanes>(
    t: &[[L::V; 4]; 4],
    v: *mut f32,
    k: usize,
    kc: usize,
) {
    for j in 0..4 {
        let col = times_b::<L>([t[0][j], t[1][j], t[2][j], t[3][j]]);
        for (i, &val) in col.iter().enumerate() {
            L::store(v.add(((i * 4 + j) * k + kc) * 16), val);
        }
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
/// The features of `L`'s level must be available; `bias` holds the block's `CB` biases; the output rows must be
/// inside the planes (initialised, with `max`) and written by no other thread.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
pub(crate) unsafe fn output_transform<const CB: usize, L: Lanes>(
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
        let y = output_tile::<CB, L>(m, bias, c, relu);
        for (p, yp) in y.iter().enumerate() {
            // Columns 2 tx and 2 tx + 1 interleaved: one contiguous row of 2 x 16 outputs.
            let (lo, hi) = L::interleave(yp[0], yp[1]);
            let dst = out.add(c * h * w + (2 * ty + p) * w + 2 * tx0);
            for (at, mask, val) in [(dst, m_lo, lo), (dst.wrapping_add(16), m_hi, hi)] {
                let val = if max {
                    L::running_max(L::load_zeroed(mask, at), val)
                } else {
                    val
                };
                L::store_lanes(at, mask, val);
            }
        }
    }
}

/// `Y[p][q] = (Aᵀ M A)[p][q] + bias` (and a ReLU when `relu`) of output channel `c` of the
/// block of width `CB`, from its `m` ([`accumulate`]), for the 16 tiles of a register.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
pub(crate) unsafe fn output_tile<const CB: usize, L: Lanes>(
    m: *const f32,
    bias: *const f32,
    c: usize,
    relu: bool,
) -> [[L::V; 2]; 2] {
    let zero = L::zero();
    let at = |i: usize, j: usize| L::load(m.add(((i * 4 + j) * CB + c) * 16));
    // s[q][i] = Σ_j M[i][j] A[j][q]; Y[p][q] = Σ_i Aᵀ[p][i] s[q][i].
    let mut s = [[zero; 4]; 2];
    for i in 0..4 {
        s[0][i] = L::add(L::add(at(i, 0), at(i, 1)), at(i, 2));
        s[1][i] = L::sub(L::sub(at(i, 1), at(i, 2)), at(i, 3));
    }
    let b = L::splat(*bias.add(c));
    let mut y = [[zero; 2]; 2];
    for (p, yp) in y.iter_mut().enumerate() {
        for (q, yq) in yp.iter_mut().enumerate() {
            let sq = s[q];
            let sum = if p == 0 {
                L::add(L::add(sq[0], sq[1]), sq[2])
            } else {
                L::sub(L::sub(sq[1], sq[2]), sq[3])
            };
            let val = L::add(sum, b);
            *yq = if relu { L::max(val, zero) } else { val };
        }
    }
    y
}

/// `V = Bᵀ d B` of the 16 tiles of tile rows `ty0 ..` of images `W` wide, input channels
/// `channels`, into `v` as `[component][k][16]`; `x` is one image `[Cin, h, W]`.
///
/// # Safety
/// The features of `L`'s level must be available; `x` must hold `cin * h * W` floats and `v` `16 * k * 16`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn narrow_input_transform<const W: usize, L: Lanes>(
    x: *const f32,
    h: usize,
    ty0: usize,
    channels: std::ops::Range<usize>,
    v: *mut f32,
) {
    let zero = L::zero();
    let k = channels.len();
    let index = narrow_index::<W, L>();
    for (kc, ci) in channels.enumerate() {
        let plane = x.add(ci * h * W);
        let mut t = [[zero; 4]; 4];
        for (r, tr) in t.iter_mut().enumerate() {
            *tr = times_b::<L>(narrow_patch_row::<W, L>(plane, h, ty0, r, &index));
        }
        store_bt_times::<L>(&t, v, k, kc);
    }
}

/// `Y = Aᵀ M A + bias` (and a ReLU when `relu`) for the channel block of width `CB` of the
/// tile rows `ty0 ..` of images `W` wide, stored in the block's planes (`out`, `h x W`);
/// output rows past `h` are not written.
///
/// # Safety
/// The features of `L`'s level must be available; `bias` holds the block's `CB` biases; the output rows must be
/// written by no other thread.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn narrow_output_transform<const CB: usize, const W: usize, L: Lanes>(
    m: *const f32,
    bias: *const f32,
    out: *mut f32,
    h: usize,
    ty0: usize,
    relu: bool,
) {
    for c in 0..CB {
        let y = output_tile::<CB, L>(m, bias, c, relu);
        for (p, yp) in y.iter().enumerate() {
            // Interleaved, tile row `lr`'s output row `2 (ty0 + lr) + p` is lanes
            // `lr W .. (lr + 1) W` of the pair.
            let (lo, hi) = L::interleave(yp[0], yp[1]);
            for lr in 0..narrow_tile_rows(W) {
                let row = 2 * (ty0 + lr) + p;
                if row >= h {
                    break;
                }
                let (half, off) = (lr * W / 16, lr * W % 16);
                let val = if half == 0 { lo } else { hi };
                let mask = lane_mask(off as isize, (off + W) as isize);
                let dst = out.add(c * h * W + row * W).wrapping_sub(off);
                L::store_lanes(dst, mask, val);
            }
        }
    }
}
