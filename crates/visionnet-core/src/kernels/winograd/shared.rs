//! The pieces the Winograd forms share: packing 3x3 kernels into a form's domain, the
//! skeletons of the transforms, and the layouts of the 16 tiles of a register.
//!
//! - Input side: [`input_channels`] is every form's input transform, `V = Bᵀ d B` channel by
//!   channel, from the form's one-dimensional [`Bt`] and a [`PatchRows`] layout: [`Patches2`]
//!   (2-column tiles along a tile row: F(2x2, 3x3) and the sub-pixel form), [`NarrowPatches`]
//!   (the same patches on 8- and 16-wide images, several tile rows a register) and
//!   [`Patches4`] (4-column tiles, a tile row or [`stacked`] rows: F(4x4, 3x3) and the
//!   stride-2 form).
//! - Output side: [`output_tile`] is `Y = Aᵀ M A + bias` of one channel from the form's
//!   one-dimensional [`At`]; [`store_row_2`] and [`store_row_4`] store a row of the register's
//!   outputs, 32 or 64 values, along the image or in the stacked layout, with the running max
//!   of Eq. 16 where asked; [`output_2x2`] is the whole output transform of the forms with
//!   2x2 output tiles (F(2x2, 3x3), the stride-2 form and its shortcut).

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::lanes::Lanes;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::{BlockOutputs, Chans, Register};

use crate::kernels::direct::channel_blocks;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use crate::kernels::direct::lane_mask;

/// The width from which the 4-column tiles take a tile row a register: 16 tiles of 4 input
/// columns (F(4x4, 3x3)'s and the stride-2 form's `MIN_WIDTH`).
pub(crate) const WIDE: usize = 64;

/// The component map of a form whose component `e` of `U` and `M` takes component `e` of `V`.
pub(crate) const fn identity_vmap<const N: usize>() -> [usize; N] {
    let mut v = [0; N];
    let mut e = 0;
    while e < N {
        v[e] = e;
        e += 1;
    }
    v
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
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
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
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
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
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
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
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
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
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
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
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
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
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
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
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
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

/// A form's one-dimensional input transform `Bᵀ`: `P` values of a patch row (or column) to
/// `C` combinations. [`input_channels`] applies it to each row of the patches and then to
/// each column of the rows' combinations.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) trait Bt<const P: usize, const C: usize> {
    /// `Bᵀ d` of the 16 tiles' values `d`.
    ///
    /// # Safety
    /// The features of `L`'s level must be available.
    unsafe fn times_bt<L: Lanes>(d: [L::V; P]) -> [L::V; C];
}

/// A form's one-dimensional output transform `Aᵀ`: `N` components to `O` outputs.
/// [`output_tile`] applies it to each row of `M` and then to each column of the results.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) trait At<const N: usize, const O: usize> {
    /// `Aᵀ m` of the 16 tiles' values `m`.
    ///
    /// # Safety
    /// The features of `L`'s level must be available.
    unsafe fn times_at<L: Lanes>(m: [L::V; N]) -> [L::V; O];
}

/// Where a form's input transform reads its `P x P` patches for the 16 tiles of a register:
/// one layout of the tiles over the image.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) trait PatchRows<L: Lanes, const P: usize> {
    /// Patch row `r` of input channel `ci`, its `P` columns for each tile; `None` where the
    /// whole row is the zero padding.
    ///
    /// # Safety
    /// The features of `L`'s level must be available; the layout's image must hold channel
    /// `ci`.
    unsafe fn row(&self, ci: usize, r: usize) -> Option<[L::V; P]>;
}

/// `V = Bᵀ d B` of the register's 16 patches `d` (read from `patches`), input channels
/// `channels`, into `v` as `[component][k][16]` (component `C i + j`,
/// `k = channels.len()`): `T`'s combinations of each patch row (a padding row zero), then of
/// each column of those.
///
/// # Safety
/// The features of `L`'s level must be available; `patches` must read inside its image for
/// every channel of `channels`, and `v` hold `C * C * k * 16` floats.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
pub(crate) unsafe fn input_channels<T: Bt<P, C>, L: Lanes, const P: usize, const C: usize>(
    patches: &impl PatchRows<L, P>,
    channels: Chans,
    v: *mut f32,
) {
    let zero = L::zero();
    let k = channels.len();
    for (kc, ci) in channels.enumerate() {
        // t[r] = d[r] B for patch row r. (Loops, not closures, around the vector code: a
        // closure is not compiled for the level's frame unless it is inlined there. Each
        // row written once into uninitialised memory: a zeroed array first was a `memset`
        // call a channel on the larger patches.)
        let mut t = std::mem::MaybeUninit::<[[L::V; C]; P]>::uninit();
        let rows = t.as_mut_ptr().cast::<[L::V; C]>();
        for r in 0..P {
            rows.add(r).write(match patches.row(ci, r) {
                Some(d) => T::times_bt::<L>(d),
                None => [zero; C],
            });
        }
        let t = t.assume_init();
        for j in 0..C {
            let mut column = [zero; P];
            for (r, d) in column.iter_mut().enumerate() {
                *d = t[r][j];
            }
            for (i, &val) in T::times_bt::<L>(column).iter().enumerate() {
                L::store(v.add(((i * C + j) * k + kc) * 16), val);
            }
        }
    }
}

/// The 4x4 patches of 16 tiles of 2 columns along one tile row (F(2x2, 3x3) and the sub-pixel
/// form on images [`MIN_WIDTH`](super::MIN_WIDTH) or more wide): register `at`'s tiles
/// `tx0 ..` of tile row `ty`, patch row `r` input row `2 ty - 1 + r` at columns
/// `2 tx - 1 ..= 2 tx + 2` ([`tile_columns_2`]) of one image `x` `[Cin, h, w]`.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct Patches2 {
    pub x: *const f32,
    pub at: Register,
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl<L: Lanes> PatchRows<L, 4> for Patches2 {
    #[inline(always)]
    unsafe fn row(&self, ci: usize, r: usize) -> Option<[L::V; 4]> {
        let Register { h, w, ty, tx0, .. } = self.at;
        let iy = (2 * ty + r) as isize - 1;
        if iy < 0 || iy >= h as isize {
            return None;
        }
        let row = self.x.add((ci * h + iy as usize) * w);
        Some(tile_columns_2::<L>(row, 2 * tx0 as isize, w))
    }
}

/// The 4x4 patches of [`Patches2`] on images `W` = 16 or 8 wide, the 16 tiles of a register
/// spanning `32 / W` tile rows from `ty0` (lane `l = lr * W / 2 + lc` tile `(ty0 + lr, lc)`):
/// each patch row one lane permutation of the input rows it reads ([`narrow_patch_row`]);
/// `x` is one image `[Cin, h, W]`.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct NarrowPatches<const W: usize, L: Lanes> {
    x: *const f32,
    h: usize,
    ty0: usize,
    index: [L::Index; 4],
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl<const W: usize, L: Lanes> NarrowPatches<W, L> {
    /// The patches of tile rows `ty0 ..` of `x`, with the lane permutations of width `W`.
    ///
    /// # Safety
    /// The features of `L`'s level must be available.
    #[inline(always)]
    pub(crate) unsafe fn new(x: *const f32, h: usize, ty0: usize) -> Self {
        let index = narrow_index::<W, L>();
        NarrowPatches { x, h, ty0, index }
    }
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl<const W: usize, L: Lanes> PatchRows<L, 4> for NarrowPatches<W, L> {
    #[inline(always)]
    unsafe fn row(&self, ci: usize, r: usize) -> Option<[L::V; 4]> {
        let plane = self.x.add(ci * self.h * W);
        Some(narrow_patch_row::<W, L>(
            plane,
            self.h,
            self.ty0,
            r,
            &self.index,
        ))
    }
}

/// The patches of 16 tiles of 4 columns (F(4x4, 3x3)'s 6x6 and the stride-2 form's 5x5) of
/// register `at`: tiles `tx0 ..` of tile row `ty` from [`WIDE`] columns up, patch row `r`
/// input row `4 ty - 1 + r` at columns `4 tx - 1 ..` ([`tile_columns`]); on the narrower
/// images the [`stacked`] rows from `ty` ([`stacked_columns`]). `x` is one image
/// `[Cin, h, w]`.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct Patches4 {
    pub x: *const f32,
    pub at: Register,
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl<L: Lanes> PatchRows<L, 6> for Patches4 {
    #[inline(always)]
    unsafe fn row(&self, ci: usize, r: usize) -> Option<[L::V; 6]> {
        let (x, Register { h, w, ty, tx0, .. }) = (self.x, self.at);
        let row =
            |iy: isize| (iy >= 0 && iy < h as isize).then(|| x.add((ci * h + iy as usize) * w));
        // (Stacked, rows 4 (ty + k) - 1 + r of tile rows ty + k in the upper lanes.)
        let iy = (4 * ty + r) as isize - 1;
        match (stacked(w), row(iy)) {
            (1, Some(a)) => Some(tile_columns::<L>(a, 4 * tx0 as isize, w)),
            (1, None) => None,
            (2, _) => stacked_columns::<2, L>(row, iy),
            _ => stacked_columns::<4, L>(row, iy),
        }
    }
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl<L: Lanes> PatchRows<L, 5> for Patches4 {
    /// The first five of the six columns.
    #[inline(always)]
    unsafe fn row(&self, ci: usize, r: usize) -> Option<[L::V; 5]> {
        let [c0, c1, c2, c3, c4, _] = <Self as PatchRows<L, 6>>::row(self, ci, r)?;
        Some([c0, c1, c2, c3, c4])
    }
}

/// `Y[p][q] = (Aᵀ M A)[p][q] + b` (and a ReLU when `relu`) of output channel `c` of the
/// channel block of width `CB`, `M` the `N x N` components from `e0` of its `m`
/// (`[component][CB][16]`, component `e0 + N i + j`), for the 16 tiles of a register; `T`
/// is the form's `Aᵀ`.
///
/// # Safety
/// The features of `L`'s level must be available; `m` must hold the components.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
pub(crate) unsafe fn output_tile<
    T: At<N, O>,
    L: Lanes,
    const CB: usize,
    const N: usize,
    const O: usize,
>(
    m: *const f32,
    e0: usize,
    c: usize,
    b: L::V,
    relu: bool,
) -> [[L::V; O]; O] {
    let zero = L::zero();
    // s[q][i] = Σ_j M[i][j] A[j][q]; Y[p][q] = Σ_i Aᵀ[p][i] s[q][i]. Every element of `s`,
    // `row` and `y` is written once into uninitialised memory (zeroed arrays were `memset`
    // calls on every tile).
    let mut s = std::mem::MaybeUninit::<[[L::V; N]; O]>::uninit();
    let sp = s.as_mut_ptr().cast::<L::V>();
    for i in 0..N {
        let mut row = std::mem::MaybeUninit::<[L::V; N]>::uninit();
        let rp = row.as_mut_ptr().cast::<L::V>();
        for j in 0..N {
            rp.add(j)
                .write(L::load(m.add(((e0 + i * N + j) * CB + c) * 16)));
        }
        let row = T::times_at::<L>(row.assume_init());
        for q in 0..O {
            sp.add(q * N + i).write(row[q]);
        }
    }
    let s = s.assume_init();
    let mut y = std::mem::MaybeUninit::<[[L::V; O]; O]>::uninit();
    let yp = y.as_mut_ptr().cast::<L::V>();
    for q in 0..O {
        let col = T::times_at::<L>(s[q]);
        for p in 0..O {
            let val = L::add(col[p], b);
            yp.add(p * O + q)
                .write(if relu { L::max(val, zero) } else { val });
        }
    }
    y.assume_init()
}

/// Stores the `Q` vectors `rows` at `dst ..`, the first `valid` values, each with `max` the
/// running max of its present value and the stored one.
///
/// # Safety
/// The features of `L`'s level must be available; the `valid` floats at `dst` must be
/// outputs (initialised, with `max`) written by no other thread.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
unsafe fn store_valid<L: Lanes, const Q: usize>(
    rows: [L::V; Q],
    dst: *mut f32,
    valid: isize,
    max: bool,
) {
    for (q, val) in rows.into_iter().enumerate() {
        let (at, mask) = (
            dst.wrapping_add(16 * q),
            lane_mask(0, valid - 16 * q as isize),
        );
        let val = if max {
            L::running_max(L::load_zeroed(mask, at), val)
        } else {
            val
        };
        L::store_lanes(at, mask, val);
    }
}

/// Stores output row `oy` of register `at`'s tiles of 2 output columns from their columns
/// `y = (Y[p][0], Y[p][1])`, interleaved into 32 outputs in tile order, in a plane of `ho`
/// rows of `wo`: where a row holds them (`wo >= 32`), at columns `2 tx0 ..`, the `tiles` of
/// the 16 inside the image, each output with `max` the running max of its present value and
/// `Y`; on the 16- and 8-wide planes (the tiles over `32 / wo` tile rows), tile row `k`'s `wo`
/// outputs, values `k wo ..` of the 32, as row `oy + 2 k`, those inside the `ho` rows.
///
/// # Safety
/// The features of `L`'s level must be available; `plane` must hold the channel's `ho * wo`
/// outputs (initialised, with `max`), written by no other thread.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
pub(crate) unsafe fn store_row_2<L: Lanes>(
    y: [L::V; 2],
    plane: *mut f32,
    (ho, wo): (usize, usize),
    oy: usize,
    at: Register,
    max: bool,
) {
    // Columns 2 tx and 2 tx + 1 interleaved: 2 x 16 outputs in tile order.
    let (lo, hi) = L::interleave(y[0], y[1]);
    if wo >= 32 {
        let dst = plane.add(oy * wo + 2 * at.tx0);
        store_valid::<L, 2>([lo, hi], dst, 2 * at.tiles as isize, max);
        return;
    }
    for k in 0..32 / wo {
        let row = oy + 2 * k;
        if row >= ho {
            break;
        }
        let (val, off) = if k * wo < 16 {
            (lo, k * wo)
        } else {
            (hi, k * wo - 16)
        };
        // Lanes `off .. off + wo` to the row's columns 0 .. wo (masked-off lanes are not
        // written, so the address may lie before the row).
        let mask = lane_mask(off as isize, (off + wo) as isize);
        L::store_lanes(plane.add(row * wo).wrapping_sub(off), mask, val);
    }
}

/// Stores output row `oy` of register `at`'s tiles of 4 output columns, the 64 outputs
/// `rows` in tile order, in a plane of `ho` rows of `wo`: where a row holds them
/// (`wo >= 64`), at columns `4 tx0 ..`, the `tiles` of the 16 inside the image, each output
/// with `max` the running max of its present value and `Y`; on the 32- and 16-wide planes
/// (the tiles over `64 / wo` tile rows), tile row `k`'s `wo` outputs, vectors `k wo / 16 ..`
/// of the four, as row `oy + 4 k`, those inside the `ho` rows (without `max`).
///
/// # Safety
/// The features of `L`'s level must be available; `plane` must hold the channel's `ho * wo`
/// outputs (initialised, with `max`), written by no other thread.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
pub(crate) unsafe fn store_row_4<L: Lanes>(
    rows: [L::V; 4],
    plane: *mut f32,
    (ho, wo): (usize, usize),
    oy: usize,
    at: Register,
    max: bool,
) {
    if wo >= 64 {
        let dst = plane.add(oy * wo + 4 * at.tx0);
        store_valid::<L, 4>(rows, dst, 4 * at.tiles as isize, max);
        return;
    }
    for (q, val) in rows.into_iter().enumerate() {
        let (k, col) = (q * 16 / wo, q * 16 % wo);
        let row = oy + 4 * k;
        if row < ho {
            L::store(plane.add(row * wo + col), val);
        }
    }
}

/// `Y = Aᵀ M A + bias` of register `at`'s 2x2 output tiles for the channel block of width
/// `CB`, from its `m` (`[component][CB][16]`, `N x N` components; `T` the form's `Aᵀ`), into
/// `to` by [`store_row_2`], as output rows `2 ty`, `2 ty + 1` of planes `ho x wo`.
///
/// # Safety
/// The features of `L`'s level must be available; `to` as [`BlockOutputs`] says.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
pub(crate) unsafe fn output_2x2<T: At<N, 2>, L: Lanes, const CB: usize, const N: usize>(
    m: *const f32,
    to: BlockOutputs,
    at: Register,
    (ho, wo): (usize, usize),
) {
    for c in 0..CB {
        let b = L::splat(*to.bias.add(c));
        let y = output_tile::<T, L, CB, N, 2>(m, 0, c, b, to.relu);
        let plane = to.out.add(c * ho * wo);
        for (p, &yp) in y.iter().enumerate() {
            store_row_2::<L>(yp, plane, (ho, wo), 2 * at.ty + p, at, to.max);
        }
    }
}
