//! Winograd F(2x2, 3x3) at stride 2 for the encoders' 3x3, stride-2, padding-1 convolutions
//! (the stems and the first conv of each BasicBlock) on images whose sides are multiples of
//! 4 and at least [`MIN_WIDTH`] wide.
//!
//! Along one axis, two outputs of the stride-2 correlation read five inputs
//! `c0..c4 = x[4t - 1 ..= 4t + 3]`: `y0 = w0 c0 + w1 c1 + w2 c2`, `y1 = w0 c2 + w1 c3 + w2 c4`.
//! The centre taps read the even inputs alone, and the outer taps are a 2-tap correlation of
//! the odd inputs `c0, c2, c4`, which F(2, 2) does in three products:
//!
//! - `Bᵀ c = (c1, c3, c0 - c2, c2, c4 - c2)`,
//! - `G w = (w1, w1, w0, w0 + w2, w2)`,
//! - `y0 = m0 + m2 + m3`, `y1 = m1 + m3 + m4` (`Aᵀ`),
//!
//! five products per two outputs instead of six. In two dimensions (`V = Bᵀ d B` of the 5x5
//! patch, `U = G g Gᵀ`, `Y = Aᵀ M A`) 25 multiply-adds per 2x2 output tile and channel pair
//! instead of 36. The transforms only subtract and add (no scaling), `U` is computed in f64
//! and rounded once, so results differ from the direct sums by rounding alone.
//!
//! Vectorised over 16 tiles of a tile row (64 input columns, 32 output columns): the five
//! input columns of the 16 tiles are the first five of F(4x4, 3x3)'s six
//! ([`super::shared::tile_columns`]), and the multiply and the driver are those of
//! [`super`].

#[cfg(target_arch = "x86_64")]
use super::lanes::Lanes;

use crate::kernels::direct::channel_blocks;
#[cfg(target_arch = "x86_64")]
use crate::kernels::direct::lane_mask;

/// Transform components per tile (`5 x 5`).
pub(crate) const COMPONENTS: usize = 25;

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

/// Input channels transformed and multiplied at a time (their `V` is 25 KiB).
pub(crate) const CHANNEL_CHUNK: usize = 16;

/// Narrowest input (a multiple of 4) the form takes a tile row at a time: 16 tiles of 4
/// input columns per register.
pub(crate) const MIN_WIDTH: usize = 64;

/// Fewest input channels for the form on 32-wide inputs (two tile rows a register): with
/// fewer it is no faster than the direct kernel, and on 16-wide inputs (four tile rows a
/// register) it is slower (docs/DESIGN.md, *The dense layers*, has the measurements).
pub(crate) const STACKED_MIN_CIN: usize = 64;

/// Whether the form's layouts cover an `h x w` input: sides multiples of 4, at least
/// [`MIN_WIDTH`] wide (a tile row a register), or 32 or 16 wide ([`stacked`]).
pub(crate) fn fits(h: usize, w: usize) -> bool {
    h.is_multiple_of(4) && w.is_multiple_of(4) && (w >= MIN_WIDTH || w == 32 || w == 16)
}

/// Whether the form is the better choice beside the direct AVX-512 kernel for an `h x w`
/// input of `cin` channels: at least [`MIN_WIDTH`] wide, or 32 wide from
/// [`STACKED_MIN_CIN`] channels.
pub(crate) fn takes(h: usize, w: usize, cin: usize) -> bool {
    fits(h, w) && (w >= MIN_WIDTH || (w == 32 && cin >= STACKED_MIN_CIN))
}

/// Tile rows per register on a `w`-wide input the form takes: 1 from [`MIN_WIDTH`] up;
/// `64 / w` on the narrower ones (2 at 32, 4 at 16), lanes `16 k / R ..` holding the `w / 4`
/// tiles of tile row `ty + k`, as in [`super::shared::stacked`] (the same input layout:
/// a tile row reads 4 input rows on from the one before).
pub(crate) fn stacked(w: usize) -> usize {
    super::shared::stacked(w)
}

/// `G`: the rows combine the taps `w0, w1, w2` as `(w1, w1, w0, w0 + w2, w2)`.
const G: [[f64; 3]; 5] = [
    [0.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
    [1.0, 0.0, 1.0],
    [0.0, 0.0, 1.0],
];

/// `Bᵀ` (`Aᵀ (G g ⊙ Bᵀ d) = ` the stride-2 correlation of 5 inputs with 3 taps, 2 outputs);
/// [`times_bt`] writes it out.
#[cfg_attr(not(test), allow(dead_code))]
const BT: [[f32; 5]; 5] = [
    [0.0, 1.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 1.0, 0.0],
    [1.0, 0.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, -1.0, 0.0, 1.0],
];

/// `Aᵀ`; [`times_at`] writes it out.
#[cfg_attr(not(test), allow(dead_code))]
const AT: [[f32; 5]; 2] = [[1.0, 0.0, 1.0, 1.0, 0.0], [0.0, 1.0, 0.0, 1.0, 1.0]];

/// Packs `U = G g Gᵀ` of a weight `[Cout, Cin, 3, 3]` as `[block][component][Cin][len]`;
/// block `(start, len)` of [`channel_blocks`] begins at `start * Cin * 25`.
pub(crate) fn pack(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    super::shared::pack_3x3(weight, cout, cin, &G)
}

/// The components of `V` the 1x1, stride-2 shortcut reads: `(0, 0)`, `(0, 1)`, `(1, 0)`,
/// `(1, 1)`, the raw inputs `x[4 ty + 2 p][4 tx + 2 q]` of the tile's outputs `(p, q)`.
pub(crate) const SHORTCUT_VMAP: [usize; 4] = [0, 1, 5, 6];

/// Packs a 1x1 weight `[Cout, Cin, 1, 1]` for [`SHORTCUT_VMAP`] as
/// `[block][component][Cin][len]` (the weight repeated for the four components); block
/// `(start, len)` of [`channel_blocks`] begins at `start * Cin * 4`.
pub(crate) fn pack_shortcut(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    let products = SHORTCUT_VMAP.len();
    let mut packed = vec![0.0f32; cout * cin * products];
    for (start, len) in channel_blocks(cout) {
        let base = start * cin * products;
        for c in 0..len {
            for ci in 0..cin {
                for e in 0..products {
                    packed[base + (e * cin + ci) * len + c] = weight[(start + c) * cin + ci];
                }
            }
        }
    }
    packed
}

/// `Bᵀ d` of one 5-vector (three subtractions; the rows of [`BT`]).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn times_bt<L: Lanes>([d0, d1, d2, d3, d4]: [L::V; 5]) -> [L::V; 5] {
    [d1, d3, L::sub(d0, d2), d2, L::sub(d4, d2)]
}

/// `Aᵀ m` of one 5-vector (four additions; the rows of [`AT`]).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn times_at<L: Lanes>([m0, m1, m2, m3, m4]: [L::V; 5]) -> [L::V; 2] {
    [L::add(L::add(m0, m2), m3), L::add(L::add(m1, m4), m3)]
}

/// `V = Bᵀ d B` of the 16 tiles `tx0..tx0 + 16` of tile row `ty` (output rows `2 ty`,
/// `2 ty + 1`; input rows `4 ty - 1 ..= 4 ty + 3`), input channels `channels`, into `v` as
/// `[component][k][16]` (`k = channels.len()`); `x` is one image `[Cin, h, w]`.
///
/// # Safety
/// The features of `L`'s level must be available; `x` must hold `cin * h * w` floats and `v` `25 * k * 16`.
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
        // t[r] = (d[r] B): d[r] = input row 4 ty - 1 + r at the five columns of each tile.
        // A padding row is zero. (Loops, not closures, around the vector code: a closure
        // is not compiled for the level's frame unless it is inlined there.)
        let mut t = [[zero; 5]; 5];
        for (r, tr) in t.iter_mut().enumerate() {
            let iy = (4 * ty + r) as isize - 1;
            let cols = match (stacked(w), row(ci, iy)) {
                (1, Some(a)) => Some(super::shared::tile_columns::<L>(a, c, w)),
                (1, None) => None,
                (2, _) => super::shared::stacked_columns::<2, L>(|y| row(ci, y), iy),
                _ => super::shared::stacked_columns::<4, L>(|y| row(ci, y), iy),
            };
            if let Some([c0, c1, c2, c3, c4, _]) = cols {
                *tr = times_bt::<L>([c0, c1, c2, c3, c4]);
            }
        }
        for j in 0..5 {
            let col = times_bt::<L>([t[0][j], t[1][j], t[2][j], t[3][j], t[4][j]]);
            for (i, &val) in col.iter().enumerate() {
                L::store(v.add(((i * 5 + j) * k + kc) * 16), val);
            }
        }
    }
}

/// `Y = Aᵀ M A + bias` (and a ReLU when `relu`) for the channel block of width `CB`, from
/// its `m` ([`super::accumulate`], `[component][CB][16]`), stored as output rows
/// `2 ty`, `2 ty + 1`, columns `2 tx0 ..` of the block's planes (`out`, planes
/// `(h / 2) * (w / 2)` apart; `h x w` the input's size); `tiles` of the 16 are inside the
/// image.
///
/// # Safety
/// The features of `L`'s level must be available; `bias` holds the block's `CB` biases; the output rows must be
/// inside the planes and written by no other thread.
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
) {
    let zero = L::zero();
    let (ho, wo) = (h / 2, w / 2);
    for c in 0..CB {
        let at = |i: usize, j: usize| L::load(m.add(((i * 5 + j) * CB + c) * 16));
        // s[q][i] = Σ_j M[i][j] A[j][q]; Y[p][q] = Σ_i Aᵀ[p][i] s[q][i].
        let mut s = [[zero; 5]; 2];
        for i in 0..5 {
            let row = times_at::<L>([at(i, 0), at(i, 1), at(i, 2), at(i, 3), at(i, 4)]);
            s[0][i] = row[0];
            s[1][i] = row[1];
        }
        let b = L::splat(*bias.add(c));
        let cols = [times_at::<L>(s[0]), times_at::<L>(s[1])];
        for p in 0..2 {
            let mut y = [zero; 2];
            for q in 0..2 {
                let val = L::add(cols[q][p], b);
                y[q] = if relu { L::max(val, zero) } else { val };
            }
            store_row::<L>(y, out.add(c * ho * wo), ho, wo, 2 * ty + p, tx0, tiles);
        }
    }
}

/// Stores output row `oy` of the register's tiles from their columns `y = (Y[p][0],
/// Y[p][1])` (tiles from `tx0`, `tiles` of the 16 inside the image); on the [`stacked`]
/// registers (`wo` 16 or 8), rows `oy + 2 k` of tile rows `ty + k`, those inside the `ho`
/// rows.
///
/// # Safety
/// The features of `L`'s level must be available; `plane` must hold the channel's `ho * wo` outputs.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn store_row<L: Lanes>(
    y: [L::V; 2],
    plane: *mut f32,
    ho: usize,
    wo: usize,
    oy: usize,
    tx0: usize,
    tiles: usize,
) {
    // Columns 2 tx and 2 tx + 1 interleaved: 2 x 16 outputs in tile order.
    let (lo, hi) = L::interleave(y[0], y[1]);
    if wo >= 32 {
        let valid = 2 * tiles as isize;
        let (m_lo, m_hi) = (lane_mask(0, valid), lane_mask(0, valid - 16));
        let dst = plane.add(oy * wo + 2 * tx0);
        L::store_lanes(dst, m_lo, lo);
        L::store_lanes(dst.wrapping_add(16), m_hi, hi);
        return;
    }
    // Tile row `ty + k`'s `wo` outputs are values `k wo ..` of the 32.
    let rows = 32 / wo;
    for k in 0..rows {
        let row = oy + 2 * k;
        if row >= ho {
            break;
        }
        let (val, at) = if k * wo < 16 {
            (lo, k * wo)
        } else {
            (hi, k * wo - 16)
        };
        // Lanes `at .. at + wo` to the row's columns 0 .. wo (masked-off lanes are not
        // written, so the address may lie before the row).
        let mask = lane_mask(at as isize, (at + wo) as isize);
        L::store_lanes(plane.add(row * wo).wrapping_sub(at), mask, val);
    }
}

/// The shortcut's outputs `Y[p][q] = M[2p + q] + bias` for the channel block of width `CB`,
/// from its `m` (`[component][CB][16]` over [`SHORTCUT_VMAP`]), stored as in
/// [`output_transform`].
///
/// # Safety
/// As for [`output_transform`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn shortcut_output<const CB: usize, L: Lanes>(
    m: *const f32,
    bias: *const f32,
    out: *mut f32,
    h: usize,
    w: usize,
    ty: usize,
    tx0: usize,
    tiles: usize,
) {
    let (ho, wo) = (h / 2, w / 2);
    for c in 0..CB {
        let b = L::splat(*bias.add(c));
        for p in 0..2 {
            let at = |q: usize| m.add(((2 * p + q) * CB + c) * 16);
            let y = [L::add(L::load(at(0)), b), L::add(L::load(at(1)), b)];
            store_row::<L>(y, out.add(c * ho * wo), ho, wo, 2 * ty + p, tx0, tiles);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Aᵀ (G g ⊙ Bᵀ d)` is the stride-2 correlation: outputs `d[2o..2o + 3] · g` for
    /// `o = 0, 1`, for every basis input and kernel.
    #[test]
    fn transforms_compute_the_stride_2_correlation() {
        for gi in 0..3 {
            for di in 0..5 {
                let g: [f64; 3] = std::array::from_fn(|k| f64::from(u8::from(k == gi)));
                let d: [f64; 5] = std::array::from_fn(|k| f64::from(u8::from(k == di)) * 1.5);
                let u: Vec<f64> = G
                    .iter()
                    .map(|r| r.iter().zip(&g).map(|(a, b)| a * b).sum())
                    .collect();
                let v: Vec<f64> = BT
                    .iter()
                    .map(|r| r.iter().zip(&d).map(|(&a, b)| f64::from(a) * b).sum())
                    .collect();
                for (o, at) in AT.iter().enumerate() {
                    let y: f64 = (0..5).map(|e| f64::from(at[e]) * u[e] * v[e]).sum();
                    let want: f64 = (0..3).map(|k| d[2 * o + k] * g[k]).sum();
                    assert_eq!(y, want, "g {gi} d {di} output {o}");
                }
            }
        }
    }

    /// [`times_bt`] and [`times_at`] are [`BT`] and [`AT`].
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn written_out_transforms_equal_the_matrices() {
        use super::super::lanes::{Avx2, Avx512, Lanes};
        fn check<L: Lanes>() {
            let d: [f32; 5] = [0.5, -1.25, 2.0, 3.5, -0.75];
            // SAFETY: the CPU has `L`'s level (checked by the caller).
            unsafe {
                let bt = times_bt::<L>(d.map(|v| L::splat(v)));
                let at = times_at::<L>(d.map(|v| L::splat(v)));
                let lane = |v: L::V| L::to_array(v)[0];
                for (i, row) in BT.iter().enumerate() {
                    let want: f32 = row.iter().zip(&d).map(|(a, b)| a * b).sum();
                    assert_eq!(lane(bt[i]), want, "Bᵀ row {i}");
                }
                for (i, row) in AT.iter().enumerate() {
                    let want: f32 = row.iter().zip(&d).map(|(a, b)| a * b).sum();
                    assert_eq!(lane(at[i]), want, "Aᵀ row {i}");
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
