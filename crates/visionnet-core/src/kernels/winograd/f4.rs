//! Winograd F(4x4, 3x3) for the 3x3, stride-1, padding-1 convolutions at full resolution
//! (the decoders' last layer, Conv 64 -> T, and `C_p` of Eq. 16), on images whose sides are
//! multiples of 4 and at least [`MIN_WIDTH`] wide.
//!
//! Per 4x4 output tile, the 6x6 input patch `d` and the kernel `g` go to the transform
//! domain, `V = Bᵀ d B` and `U = G g Gᵀ` (packed once at load), are multiplied component by
//! component and summed over input channels (36 small GEMMs, the multiply of
//! [`super::accumulate`]), and come back as `Y = Aᵀ M A`: 36 multiply-adds per
//! 16 outputs and channel pair, against 64 for F(2x2, 3x3) and 144 direct.
//!
//! The interpolation points are `0, 1, -1, 2, -1/2` (and infinity) rather than the common
//! `0, ±1, ±2`: the transforms' entries stay small (at most 2.5 in `Bᵀ`, 8 in `Aᵀ`), and the
//! rounding error on the kernel fixtures is 3.0-3.8e-6 against 6.8-7.6e-6 for `±2` (float32
//! simulation against float64 sums; on the trained `conv_out`, 1.9e-6 against 5.4e-6, and
//! 4.5e-7 for F(2x2, 3x3)). `U` is computed in f64 and rounded once.
//!
//! Vectorised over 16 tiles of a tile row (64 output columns): the six input columns
//! `4 tx - 1 ..= 4 tx + 4` of the 16 tiles come from four loads split twice by parity and
//! two lane shifts.

#[cfg(target_arch = "x86_64")]
use super::lanes::Lanes;

use super::shared::stacked;
#[cfg(target_arch = "x86_64")]
use super::shared::{stacked_columns, tile_columns};
#[cfg(target_arch = "x86_64")]
use crate::kernels::direct::lane_mask;

/// Transform components per tile (`6 x 6`).
pub(crate) const COMPONENTS: usize = 36;

/// Component `e` of `U` and `M` takes component `e` of `V`.
pub(crate) const VMAP: [usize; COMPONENTS] = {
    let mut v = [0; COMPONENTS];
    let mut e = 0;
    while e < COMPONENTS {
        v[e] = e;
        e += 1;
    }
    v
};

/// Input channels transformed and multiplied at a time (their `V` is 36 KiB), on images
/// [`MIN_WIDTH`] or more wide.
pub(crate) const CHANNEL_CHUNK: usize = 16;

/// [`CHANNEL_CHUNK`] for the [`stacked`] registers of the narrower images (`paper`'s
/// BasicBlock convs, 64 and 128 channels): `V` 72 KiB, and `M` (of 64 or 128 output
/// channels, 147 or 295 KiB) loaded and stored half as often (docs/DESIGN.md, *The dense
/// layers*, has the measurement).
pub(crate) const STACKED_CHANNEL_CHUNK: usize = 32;

/// The channel chunk on a `w`-wide image.
pub(crate) fn channel_chunk(w: usize) -> usize {
    if stacked(w) > 1 {
        STACKED_CHANNEL_CHUNK
    } else {
        CHANNEL_CHUNK
    }
}

/// Narrowest image (a multiple of 4) the form takes a tile row at a time: 16 tiles of 4
/// columns per register.
pub(crate) const MIN_WIDTH: usize = 64;

/// Fewest input channels for the form on 16-wide images: below, F(2x2, 3x3)'s narrow form
/// is faster (docs/DESIGN.md, *The dense layers*, has the measurement and how to repeat it).
pub(crate) const STACKED_16_MIN_CIN: usize = 64;

/// Whether the form takes an `h x w` image of `cin` channels: sides multiples of 4, at
/// least [`MIN_WIDTH`] wide, or 32 wide (the encoders' BasicBlock convs at H/4 of the
/// `paper` preset, where it beats F(2x2, 3x3): docs/DESIGN.md), or 16 wide from
/// [`STACKED_16_MIN_CIN`] channels ([`stacked`]).
pub(crate) fn takes(h: usize, w: usize, cin: usize) -> bool {
    h.is_multiple_of(4)
        && w.is_multiple_of(4)
        && (w >= MIN_WIDTH || w == 32 || (w == 16 && cin >= STACKED_16_MIN_CIN))
}

/// `G` for the points `0, 1, -1, 2, -1/2, ∞`: row `j < 5` is `p_j^k / Π_{l≠j} (p_j - p_l)`.
const G: [[f64; 3]; 6] = [
    [1.0, 0.0, 0.0],
    [-1.0 / 3.0, -1.0 / 3.0, -1.0 / 3.0],
    [1.0 / 3.0, -1.0 / 3.0, 1.0 / 3.0],
    [1.0 / 15.0, 2.0 / 15.0, 4.0 / 15.0],
    [-16.0 / 15.0, 8.0 / 15.0, -4.0 / 15.0],
    [0.0, 0.0, 1.0],
];

/// `Bᵀ` of the same points (`Aᵀ (G g ⊙ Bᵀ d) = g ⋆ d` for 6 inputs, 3 taps, 4 outputs);
/// [`times_bt`] writes it out.
#[cfg_attr(not(test), allow(dead_code))]
const BT: [[f32; 6]; 6] = [
    [1.0, 1.5, -2.0, -1.5, 1.0, 0.0],
    [0.0, -1.0, -2.5, -0.5, 1.0, 0.0],
    [0.0, 1.0, 0.5, -2.5, 1.0, 0.0],
    [0.0, -0.5, -1.0, 0.5, 1.0, 0.0],
    [0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
    [0.0, 1.0, 1.5, -2.0, -1.5, 1.0],
];

/// `Aᵀ`: row `i` is `p_j^i` (and 1 at infinity for the last row); [`times_at`] writes it
/// out.
#[cfg_attr(not(test), allow(dead_code))]
const AT: [[f32; 6]; 4] = [
    [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    [0.0, 1.0, -1.0, 2.0, -0.5, 0.0],
    [0.0, 1.0, 1.0, 4.0, 0.25, 0.0],
    [0.0, 1.0, -1.0, 8.0, -0.125, 1.0],
];

/// Packs `U = G g Gᵀ` of a weight `[Cout, Cin, 3, 3]` as `[block][component][Cin][len]`;
/// block `(start, len)` of [`channel_blocks`] begins at `start * Cin * 36`.
pub(crate) fn pack(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    super::shared::pack_3x3(weight, cout, cin, &G)
}

/// `Bᵀ d` of one 6-vector, written out (18 operations; the rows of [`BT`]).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn times_bt<L: Lanes>([d0, d1, d2, d3, d4, d5]: [L::V; 6]) -> [L::V; 6] {
    let set = L::splat;
    let a = L::sub(d1, d3);
    let e = L::sub(d4, d2);
    [
        // d0 + 1.5 d1 - 2 d2 - 1.5 d3 + d4
        L::mul_add(set(1.5), a, L::mul_add(set(-2.0), d2, L::add(d0, d4))),
        // -d1 - 2.5 d2 - 0.5 d3 + d4
        L::mul_add(set(-2.5), d2, L::mul_add(set(-0.5), d3, L::sub(d4, d1))),
        // d1 + 0.5 d2 - 2.5 d3 + d4
        L::mul_add(set(0.5), d2, L::mul_add(set(-2.5), d3, L::add(d4, d1))),
        // -0.5 d1 - d2 + 0.5 d3 + d4
        L::neg_mul_add(set(0.5), a, e),
        // 2 d1 - d2 - 2 d3 + d4
        L::mul_add(set(2.0), a, e),
        // d1 + 1.5 d2 - 2 d3 - 1.5 d4 + d5
        L::neg_mul_add(set(1.5), e, L::mul_add(set(-2.0), d3, L::add(d1, d5))),
    ]
}

/// `Aᵀ m` of one 6-vector, written out (12 operations; the rows of [`AT`]).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn times_at<L: Lanes>([m0, m1, m2, m3, m4, m5]: [L::V; 6]) -> [L::V; 4] {
    let set = L::splat;
    let s = L::add(m1, m2);
    let d = L::sub(m1, m2);
    [
        // m0 + m1 + m2 + m3 + m4
        L::add(L::add(m0, s), L::add(m3, m4)),
        // m1 - m2 + 2 m3 - 0.5 m4
        L::mul_add(set(2.0), m3, L::mul_add(set(-0.5), m4, d)),
        // m1 + m2 + 4 m3 + 0.25 m4
        L::mul_add(set(4.0), m3, L::mul_add(set(0.25), m4, s)),
        // m1 - m2 + 8 m3 - 0.125 m4 + m5
        L::mul_add(set(8.0), m3, L::mul_add(set(-0.125), m4, L::add(d, m5))),
    ]
}

/// `V = Bᵀ d B` of the 16 tiles `tx0..tx0 + 16` of tile row `ty`, input channels
/// `channels`, into `v` as `[component][k][16]` (`k = channels.len()`); `x` is one image
/// `[Cin, h, w]`.
///
/// # Safety
/// The features of `L`'s level must be available; `x` must hold `cin * h * w` floats and `v` `36 * k * 16`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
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
    let c = 4 * tx0 as isize;
    let row = |ci: usize, iy: isize| {
        (iy >= 0 && iy < h as isize).then(|| x.add((ci * h + iy as usize) * w))
    };
    for (kc, ci) in channels.enumerate() {
        // t[r][j] = (d[r] B)[j], d[r] = input row 4 ty - 1 + r at the six columns (and,
        // stacked, rows 4 (ty + k) - 1 + r of tile rows ty + k in the upper lanes).
        // A padding row is zero. (Loops, not closures, around the vector code: a closure
        // is not compiled for the level's frame unless it is inlined there.)
        let mut t = [[zero; 6]; 6];
        for (r, tr) in t.iter_mut().enumerate() {
            let iy = (4 * ty + r) as isize - 1;
            let cols = match (stacked(w), row(ci, iy)) {
                (1, Some(a)) => Some(tile_columns::<L>(a, c, w)),
                (1, None) => None,
                (2, _) => stacked_columns::<2, L>(|y| row(ci, y), iy),
                _ => stacked_columns::<4, L>(|y| row(ci, y), iy),
            };
            if let Some(cols) = cols {
                *tr = times_bt::<L>(cols);
            }
        }
        for j in 0..6 {
            let col = times_bt::<L>([t[0][j], t[1][j], t[2][j], t[3][j], t[4][j], t[5][j]]);
            for (i, &val) in col.iter().enumerate() {
                L::store(v.add(((i * 6 + j) * k + kc) * 16), val);
            }
        }
    }
}

/// `Y = Aᵀ M A + bias` (and a ReLU when `relu`) for the channel block of width `CB`, from
/// its `m` ([`super::accumulate`], `[component][CB][16]`), stored as output rows
/// `4 ty ..= 4 ty + 3`, columns `4 tx0 ..` of the block's planes (`out`, planes `h * w`
/// apart); `tiles` of the 16 are inside the image. With `max`, each output becomes the
/// running max of its present value and `Y`. [`stacked`]: tile rows `ty ..` of the register (the
/// rows inside the image), without `max`.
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
    let zero = L::zero();
    let valid = 4 * tiles as isize;
    let masks: [u16; 4] = std::array::from_fn(|q| lane_mask(0, valid - 16 * q as isize));
    for c in 0..CB {
        let at = |i: usize, j: usize| L::load(m.add(((i * 6 + j) * CB + c) * 16));
        // s[q][i] = Σ_j M[i][j] A[j][q]; Y[p][q] = Σ_i Aᵀ[p][i] s[q][i].
        let mut s = [[zero; 6]; 4];
        for i in 0..6 {
            let row = times_at::<L>([at(i, 0), at(i, 1), at(i, 2), at(i, 3), at(i, 4), at(i, 5)]);
            for q in 0..4 {
                s[q][i] = row[q];
            }
        }
        let b = L::splat(*bias.add(c));
        let mut cols = [[zero; 4]; 4];
        for q in 0..4 {
            cols[q] = times_at::<L>(s[q]);
        }
        for p in 0..4 {
            let mut y = [zero; 4];
            for q in 0..4 {
                let val = L::add(cols[q][p], b);
                y[q] = if relu { L::max(val, zero) } else { val };
            }
            // Columns 4 tx + q: the even ones (q = 0, 2) and the odd ones (1, 3)
            // interleaved, then the two interleaved: one row of 4 x 16 outputs.
            let (even_lo, even_hi) = L::interleave(y[0], y[2]);
            let (odd_lo, odd_hi) = L::interleave(y[1], y[3]);
            let (r0, r1) = L::interleave(even_lo, odd_lo);
            let (r2, r3) = L::interleave(even_hi, odd_hi);
            let rows = stacked(w);
            if rows > 1 {
                // Output columns 64 k / R .. are tile row ty + k's `w` outputs.
                for (q, val) in [r0, r1, r2, r3].into_iter().enumerate() {
                    let (k, col) = (q * 16 / w, q * 16 % w);
                    let y = 4 * (ty + k) + p;
                    if y < h {
                        L::store(out.add(c * h * w + y * w + col), val);
                    }
                }
                continue;
            }
            let dst = out.add(c * h * w + (4 * ty + p) * w + 4 * tx0);
            for (q, val) in [r0, r1, r2, r3].into_iter().enumerate() {
                let (at, mask) = (dst.wrapping_add(16 * q), masks[q]);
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

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;

    /// `Aᵀ ((G g) ⊙ (Bᵀ d)) = g ⋆ d` for every basis `d` and `g`: the three matrices are one
    /// algorithm (checked in f64).
    #[test]
    fn the_transforms_compute_the_correlation() {
        for s in 0..6 {
            for k in 0..3 {
                for o in 0..4 {
                    let got: f64 = (0..6)
                        .map(|i| f64::from(AT[o][i]) * G[i][k] * f64::from(BT[i][s]))
                        .sum();
                    let want = if s == o + k { 1.0 } else { 0.0 };
                    assert!((got - want).abs() < 1e-12, "s {s} k {k} o {o}: {got}");
                }
            }
        }
    }

    /// The written-out transforms are the matrices: column `j` of [`BT`] and [`AT`] is the
    /// transform of the unit vector `e_j`.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_written_out_transforms_are_the_matrices() {
        use super::super::lanes::{Avx2, Avx512, Lanes};
        fn check<L: Lanes>() {
            let lanes = |v: L::V| {
                let mut out = [0.0f32; 16];
                // SAFETY: `out` holds 16 floats.
                unsafe { L::store(out.as_mut_ptr(), v) };
                out[0]
            };
            for j in 0..6 {
                // SAFETY: the CPU has `L`'s level (checked by the caller).
                let unit: [L::V; 6] =
                    std::array::from_fn(|i| unsafe { L::splat(if i == j { 1.0 } else { 0.0 }) });
                let (bt, at) = unsafe { (times_bt::<L>(unit), times_at::<L>(unit)) };
                for i in 0..6 {
                    assert_eq!(lanes(bt[i]), BT[i][j], "Bᵀ[{i}][{j}]");
                }
                for i in 0..4 {
                    assert_eq!(lanes(at[i]), AT[i][j], "Aᵀ[{i}][{j}]");
                }
            }
        }
        if Avx512::available() {
            check::<Avx512>();
        }
        if Avx2::available() {
            check::<Avx2>();
        }
    }
}
