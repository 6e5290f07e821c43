//! The four sub-pixel 2x2 convolutions of ConvTranspose(4, 2, 1) as Winograd F(2x2, 2x2): one
//! 5x5 input transform shared by the four output parities, 36 products per 2x2 tile of each
//! parity's output and channel pair.

#[cfg(target_arch = "x86_64")]
use super::lanes::Lanes;

use super::shared::*;
use crate::kernels::direct::channel_blocks;
#[cfg(target_arch = "x86_64")]
use crate::kernels::direct::lane_mask;

/// Products per tile of the sub-pixel form: 4 parities x 3 x 3.
pub(crate) const SUBPIXEL_COMPONENTS: usize = 36;

/// Distinct transformed input components (5 x 5).
pub(crate) const SUBPIXEL_INPUTS: usize = 25;

/// Input channels per chunk of the sub-pixel form (`V` 50 KiB at 32; smaller chunks reload
/// each block's `M` once per chunk more often).
pub(crate) const SUBPIXEL_CHANNEL_CHUNK: usize = 32;

/// Row (or column) combination of parity `a`'s F(2, 2) component `i`, and its sign.
pub(crate) const SUBPIXEL_COMBO: [[(usize, f64); 3]; 2] = [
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
/// The features of `L`'s level must be available; `x` must hold `cin * h * w` floats and `v` `25 * k * 16`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
pub(crate) unsafe fn subpixel_input_transform<L: Lanes>(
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
        let mut t = [[zero; 5]; 4];
        for (r, tr) in t.iter_mut().enumerate() {
            let iy = (2 * ty + r) as isize - 1;
            if iy < 0 || iy >= h as isize {
                continue;
            }
            *tr =
                subpixel_combos::<L>(tile_columns_2::<L>(x.add((ci * h + iy as usize) * w), c, w));
        }
        store_subpixel_columns::<L>(&t, v, k, kc);
    }
}

/// The five combinations `r0 - r1, r1, r2 - r1, r2, r3 - r2` of the sub-pixel form's 4-vector.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn subpixel_combos<L: Lanes>(d: [L::V; 4]) -> [L::V; 5] {
    [
        L::sub(d[0], d[1]),
        d[1],
        L::sub(d[2], d[1]),
        d[2],
        L::sub(d[3], d[2]),
    ]
}

/// The column combinations of the rows' combinations `t`, stored as channel `kc` of `v`
/// (`[component][k][16]`, component `5 i + j`).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
pub(crate) unsafe fn store_subpixel_columns<L: Lanes>(
    t: &[[L::V; 5]; 4],
    v: *mut f32,
    k: usize,
    kc: usize,
) {
    for j in 0..5 {
        let col = subpixel_combos::<L>([t[0][j], t[1][j], t[2][j], t[3][j]]);
        for (i, &val) in col.iter().enumerate() {
            L::store(v.add(((i * 5 + j) * k + kc) * 16), val);
        }
    }
}

/// [`subpixel_input_transform`] on inputs `W` = 16 or 8 wide, the 16 tiles spanning the tile
/// rows `ty0 ..` as in [`narrow_input_transform`] (the same 4x4 patches).
///
/// # Safety
/// The features of `L`'s level must be available; `x` must hold `cin * h * W` floats and `v` `25 * k * 16`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn narrow_subpixel_input_transform<const W: usize, L: Lanes>(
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
        let mut t = [[zero; 5]; 4];
        for (r, tr) in t.iter_mut().enumerate() {
            *tr = subpixel_combos::<L>(narrow_patch_row::<W, L>(plane, h, ty0, r, &index));
        }
        store_subpixel_columns::<L>(&t, v, k, kc);
    }
}

/// `Y_ab = Aᵀ M_ab A + bias` (`Aᵀ = [[1, 1, 0], [0, 1, 1]]`, a ReLU when `relu`) for the four
/// parities of the channel block of width `CB`, from its `m` ([`accumulate`] with
/// [`SUBPIXEL_VMAP`]), stored as output rows `4 ty ..= 4 ty + 3` of the block's planes
/// (`out`, `2h x 2w`, planes `4 h w` apart), 4 x `tiles` columns from `4 tx0`.
///
/// # Safety
/// The features of `L`'s level must be available; `bias` holds the block's `CB` biases; the rows must be inside
/// the planes and written by no other thread.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
pub(crate) unsafe fn subpixel_output_transform<const CB: usize, const NARROW: bool, L: Lanes>(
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
    let wo = 2 * w;
    let valid = 4 * tiles as isize;
    let masks: [u16; 4] = std::array::from_fn(|q| lane_mask(0, valid - 16 * q as isize));
    for c in 0..CB {
        let b = L::splat(*bias.add(c));
        // y[a][b][p][q]: parity (a, b) at tile position (p, q).
        let mut y = [[[[zero; 2]; 2]; 2]; 2];
        for a in 0..2 {
            for bb in 0..2 {
                let base = (a * 2 + bb) * 9;
                let at = |i: usize, j: usize| L::load(m.add(((base + i * 3 + j) * CB + c) * 16));
                let mut s = [[zero; 3]; 2];
                for i in 0..3 {
                    s[0][i] = L::add(at(i, 0), at(i, 1));
                    s[1][i] = L::add(at(i, 1), at(i, 2));
                }
                for p in 0..2 {
                    for q in 0..2 {
                        let sum = L::add(s[q][p], s[q][p + 1]);
                        let val = L::add(sum, b);
                        y[a][bb][p][q] = if relu { L::max(val, zero) } else { val };
                    }
                }
            }
        }
        for p in 0..2 {
            for a in 0..2 {
                // Output row 4 ty + 2 p + a, columns 4 t + 2 q + b: interleave the four
                // (q, b) vectors lane by lane.
                let (f0, f1, f2, f3) = (y[a][0][p][0], y[a][1][p][0], y[a][0][p][1], y[a][1][p][1]);
                let (a_lo, a_hi) = L::interleave(f0, f1);
                let (b_lo, b_hi) = L::interleave(f2, f3);
                let (r0, r1) = L::interleave_pairs(a_lo, b_lo);
                let (r2, r3) = L::interleave_pairs(a_hi, b_hi);
                let rows = [r0, r1, r2, r3];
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
                            L::store(dst.add(16 * q), rows[lr * per_row + q]);
                        }
                    }
                    continue;
                }
                let dst = out.add(c * 4 * h * w + (4 * ty + 2 * p + a) * wo + 4 * tx0);
                for (q, &val) in rows.iter().enumerate() {
                    L::store_lanes(dst.wrapping_add(16 * q), masks[q], val);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// The driver both forms share.
// ---------------------------------------------------------------------------------------
