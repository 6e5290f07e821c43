//! The pieces the Winograd forms share: packing 3x3 kernels into a form's domain, loading a
//! row's columns with the zero padding, the running max of Eq. 16, and the input columns of
//! 16 tiles 4 columns apart that F(4x4, 3x3) and the stride-2 form both read (one tile row a
//! register, or [`stacked`] rows of a narrower image).

#[cfg(target_arch = "x86_64")]
use super::lanes::Lanes;

use crate::kernels::direct::channel_blocks;
#[cfg(target_arch = "x86_64")]
use crate::kernels::direct::lane_mask;

/// The width from which the 4-column tiles take a tile row a register: 16 tiles of 4 input
/// columns (F(4x4, 3x3)'s and the stride-2 form's `MIN_WIDTH`).
pub(crate) const WIDE: usize = 64;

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
#[inline(always)]
pub(crate) unsafe fn load_cols<L: Lanes>(row: *const f32, c0: isize, w: usize) -> L::V {
    let mask = lane_mask(-c0, w as isize - c0);
    // Masked-off lanes are not read, so the address may lie before or past the row.
    L::load_zeroed(mask, row.wrapping_offset(c0))
}

/// Tile rows per register on an `w`-wide image the form takes: 1 from [`WIDE`] up;
/// `64 / w` on the narrower ones (2 at 32, 4 at 16), lanes `16 k / R ..` holding the `w / 4`
/// tiles of tile row `ty + k`: the `R` input rows of a patch row side by side, as one
/// 64-column row, the columns where two meet set to the zero padding.
pub(crate) fn stacked(w: usize) -> usize {
    if w >= WIDE {
        1
    } else {
        WIDE / w
    }
}

/// The six input columns `4 tx - 1 ..= 4 tx + 4` of the 16 tiles `tx` from `c / 4` (`c` a
/// multiple of 4) of one input row, zero outside `0..w`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn tile_columns<L: Lanes>(row: *const f32, c: isize, w: usize) -> [L::V; 6] {
    let q = [
        load_cols::<L>(row, c, w),
        load_cols::<L>(row, c + 16, w),
        load_cols::<L>(row, c + 32, w),
        load_cols::<L>(row, c + 48, w),
    ];
    columns_of::<L>(
        q,
        load_cols::<L>(row, c - 16, w),
        load_cols::<L>(row, c + 64, w),
    )
}

/// The six patch columns of 16 tiles from the 64 columns `q` of one row (as four
/// registers), `before` the 16 columns before them and `after` the 16 after.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn columns_of<L: Lanes>(q: [L::V; 4], before: L::V, after: L::V) -> [L::V; 6] {
    let (e01, o01) = L::split_parity(q[0], q[1]);
    let (e23, o23) = L::split_parity(q[2], q[3]);
    // x[4 tx], x[4 tx + 2]; x[4 tx + 1], x[4 tx + 3].
    let (x0, x2) = L::split_parity(e01, e23);
    let (x1, x3) = L::split_parity(o01, o23);
    // x[4 tx - 1]: x3 one lane up, x[c - 1] into lane 0; x[4 tx + 4]: x0 one lane down,
    // x[c + 64] into lane 15.
    let left = L::shift_up(x3, before);
    let right = L::shift_down(x0, after);
    [left, x0, x1, x2, x3, right]
}

/// [`tile_columns`] for the [`stacked`] layout of `R` rows: input row `iy + 4 k` (of tile row
/// `ty + k`; `row` gives `None` for a padding row) in columns `64 k / R ..`; each row's outer
/// columns are the zero padding. `None` when all `R` rows are padding.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn stacked_columns<const R: usize, L: Lanes>(
    row: impl Fn(isize) -> Option<*const f32>,
    iy: isize,
) -> Option<[L::V; 6]> {
    let mut rows = [None; R];
    for (k, r) in rows.iter_mut().enumerate() {
        *r = row(iy + 4 * k as isize);
    }
    if rows.iter().all(Option::is_none) {
        return None;
    }
    let zero = L::zero();
    let per_row = 4 / R;
    let mut q = [zero; 4];
    for (i, qi) in q.iter_mut().enumerate() {
        if let Some(r) = rows[i / per_row] {
            *qi = L::load(r.add(16 * (i % per_row)));
        }
    }
    let mut cols = columns_of::<L>(q, zero, zero);
    // The first tile of each row but the first read the row before's last column, the
    // last tile of each but the last the next row's first: padding.
    let tiles = 16 / R;
    let (mut first, mut last) = (0u16, 0u16);
    for k in 1..R {
        first |= 1 << (k * tiles);
        last |= 1 << (k * tiles - 1);
    }
    cols[0] = L::keep(!first, cols[0]);
    cols[5] = L::keep(!last, cols[5]);
    Some(cols)
}

/// The four input columns `2 tx - 1 ..= 2 tx + 2` of the 16 tiles `tx` from `c / 2` (`c`
/// even) of one input row, zero outside `0..w`: three 32-column loads split by parity.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn tile_columns_2<L: Lanes>(row: *const f32, c: isize, w: usize) -> [L::V; 4] {
    let (left, _) = L::split_parity(
        load_cols::<L>(row, c - 1, w),
        load_cols::<L>(row, c + 15, w),
    );
    let (mid_even, mid_odd) =
        L::split_parity(load_cols::<L>(row, c, w), load_cols::<L>(row, c + 16, w));
    let (right, _) = L::split_parity(
        load_cols::<L>(row, c + 2, w),
        load_cols::<L>(row, c + 18, w),
    );
    // x[2 tx - 1], x[2 tx], x[2 tx + 1], x[2 tx + 2]
    [left, mid_even, mid_odd, right]
}

/// Narrow image widths the Winograd path takes.
pub(crate) fn is_narrow(w: usize) -> bool {
    w == 8 || w == 16
}

/// Tile rows per register at width `W`.
pub(crate) const fn narrow_tile_rows(w: usize) -> usize {
    32 / w
}

/// Patch row `r` of the tile rows `ty0 ..` of one `[h, W]` plane: input rows
/// `2 (ty0 + k) - 1 + r` for `k < 32 / W`, row `k` at lanes `k W ..` of the pair, zero
/// outside `0..h`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn narrow_rows<const W: usize, L: Lanes>(
    plane: *const f32,
    h: usize,
    y0: isize,
) -> [L::V; 2] {
    let mut pair = [L::zero(); 2];
    for k in 0..narrow_tile_rows(W) {
        let y = y0 + 2 * k as isize;
        if y < 0 || y >= h as isize {
            continue;
        }
        let (half, off) = (k * W / 16, k * W % 16);
        let mask = lane_mask(off as isize, (off + W) as isize);
        // Masked-off lanes are not read: the address may lie before the row.
        let src = plane.add(y as usize * W).wrapping_sub(off);
        pair[half] = L::load_onto(pair[half], mask, src);
    }
    pair
}

/// For each patch column `c`: the lane of [`narrow_rows`]' pair that tile lane `l` reads
/// (input column `2 lc - 1 + c` of its row), and the lanes whose column is inside `0..w`.
/// A `const fn`, so that each width's table is built at compile time.
pub(crate) const fn narrow_columns(w: usize) -> [([i32; 16], u16); 4] {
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

/// [`narrow_columns`]' lane permutations in registers.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn narrow_index<const W: usize, L: Lanes>() -> [L::Index; 4] {
    let columns = const { narrow_columns(W) };
    [
        L::index(&columns[0].0),
        L::index(&columns[1].0),
        L::index(&columns[2].0),
        L::index(&columns[3].0),
    ]
}

/// The four columns of patch row `r` of the 16 tiles of tile rows `ty0 ..` of one `[h, W]`
/// plane (`index` from [`narrow_index`]), zero outside the image.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn narrow_patch_row<const W: usize, L: Lanes>(
    plane: *const f32,
    h: usize,
    ty0: usize,
    r: usize,
    index: &[L::Index; 4],
) -> [L::V; 4] {
    let columns = const { narrow_columns(W) };
    let [lo, hi] = narrow_rows::<W, L>(plane, h, 2 * ty0 as isize - 1 + r as isize);
    let mut cols = [lo; 4];
    for (c, col) in cols.iter_mut().enumerate() {
        *col = L::permute_zeroed(columns[c].1, lo, index[c], hi);
    }
    cols
}
