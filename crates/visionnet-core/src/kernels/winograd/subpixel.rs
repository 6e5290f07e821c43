//! The four sub-pixel 2x2 convolutions of ConvTranspose(4, 2, 1) as Winograd F(2x2, 2x2): one
//! 5x5 input transform shared by the four output parities, 36 products per 2x2 tile of each
//! parity's output and channel pair.
//!
//! One 2x2 convolution per output parity `(a, b)`, each done as F(2x2, 2x2) (9 multiply-adds
//! per 2x2 tile instead of 16). The tile is 2x2 input positions; the four parities read 3x3
//! patches inside one 4x4 input patch (rows and columns `-1 ..= 2` around the tile), whose
//! transforms share five row and five column combinations: `r0 - r1, r1, r2 - r1, r2,
//! r3 - r2` (parity 0 takes the first three, parity 1 the last three, its first as
//! `r1 - r2`, the sign folded into `U`). So one input transform of 25 components serves 36
//! products. The 4x4 patches are F(2x2, 3x3)'s, in the same layouts: a tile row a register
//! ([`Subpixel`]), or on inputs 16 or 8 wide several tile rows a register
//! ([`SubpixelNarrow`], its output rows stored by tile row).

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::lanes::Lanes;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::{BlockOutputs, Chans, Register, WinogradForm};

use super::shared::*;
use crate::kernels::direct::channel_blocks;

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

/// ConvTranspose(4, 2, 1) in sub-pixel form on inputs [`MIN_WIDTH`](super::MIN_WIDTH) or
/// more wide, a tile row a register.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct Subpixel;

/// ConvTranspose(4, 2, 1) in sub-pixel form on inputs `W` = 16 or 8 wide, `32 / W` tile rows
/// a register.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct SubpixelNarrow<const W: usize>;

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl Bt<4, 5> for Subpixel {
    /// The five combinations `r0 - r1, r1, r2 - r1, r2, r3 - r2` of a row (or column) of the
    /// 4x4 patch.
    #[inline(always)]
    unsafe fn times_bt<L: Lanes>(d: [L::V; 4]) -> [L::V; 5] {
        [
            L::sub(d[0], d[1]),
            d[1],
            L::sub(d[2], d[1]),
            d[2],
            L::sub(d[3], d[2]),
        ]
    }
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl At<3, 2> for Subpixel {
    /// `Aᵀ m` of a row (or column) of one parity's 3x3 `M` (`Aᵀ = [[1, 1, 0], [0, 1, 1]]`).
    #[inline(always)]
    unsafe fn times_at<L: Lanes>([m0, m1, m2]: [L::V; 3]) -> [L::V; 2] {
        [L::add(m0, m1), L::add(m1, m2)]
    }
}

/// `Y_ab = Aᵀ M_ab A + bias` for the four parities of the channel block of width `CB`, from
/// its `m` ([`super::accumulate`] with [`SUBPIXEL_VMAP`]), into `to` (without the running
/// max): output rows `4 ty ..= 4 ty + 3` of the block's planes (`2h x 2w`, `h x w` the
/// input's size), 4 x `tiles` columns from `4 tx0` ([`store_row_4`]); on inputs 16 or 8
/// wide, the rows of the tile rows from `ty`, those inside the plane.
///
/// # Safety
/// The features of `L`'s level must be available; `to` as [`BlockOutputs`] says.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
unsafe fn output_transform<const CB: usize, L: Lanes>(
    m: *const f32,
    to: BlockOutputs,
    at: Register,
    w: usize,
) {
    let h = at.h;
    for c in 0..CB {
        let b = L::splat(*to.bias.add(c));
        // y[a][b][p][q]: parity (a, b) at tile position (p, q), its component `9 (2a + b)`
        // on (an array literal: a zeroed array overwritten was a `memset` call a channel).
        let tile = output_tile::<Subpixel, L, CB, 3, 2>;
        let y = [
            [tile(m, 0, c, b, to.relu), tile(m, 9, c, b, to.relu)],
            [tile(m, 18, c, b, to.relu), tile(m, 27, c, b, to.relu)],
        ];
        let plane = to.out.add(c * 4 * h * w);
        for p in 0..2 {
            for (a, ya) in y.iter().enumerate() {
                // Output row 4 ty + 2 p + a, columns 4 t + 2 q + b: interleave the four
                // (q, b) vectors lane by lane.
                let (f0, f1, f2, f3) = (ya[0][p][0], ya[1][p][0], ya[0][p][1], ya[1][p][1]);
                let (a_lo, a_hi) = L::interleave(f0, f1);
                let (b_lo, b_hi) = L::interleave(f2, f3);
                let (r0, r1) = L::interleave_pairs(a_lo, b_lo);
                let (r2, r3) = L::interleave_pairs(a_hi, b_hi);
                let (row, oy) = ([r0, r1, r2, r3], 4 * at.ty + 2 * p + a);
                store_row_4::<L>(row, plane, (2 * h, 2 * w), oy, at, false);
            }
        }
    }
}

/// The 25 input components of the 16 tiles `tx0..tx0 + 16` of tile row `ty` (input rows
/// `2 ty - 1 ..= 2 ty + 2`, columns `2 tx - 1 ..= 2 tx + 2`, [`Patches2`]); the four parities'
/// outputs as output rows `4 ty ..= 4 ty + 3`.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl WinogradForm for Subpixel {
    const INPUTS: usize = SUBPIXEL_INPUTS;
    const VMAP: &'static [usize] = &SUBPIXEL_VMAP;
    const TILE: usize = 2;

    fn fits(h: usize, w: usize, _cin: usize) -> bool {
        h.is_multiple_of(2) && w.is_multiple_of(2) && w >= super::MIN_WIDTH
    }

    fn chunk(_w: usize) -> usize {
        SUBPIXEL_CHANNEL_CHUNK
    }

    fn out_plane(h: usize, w: usize) -> usize {
        4 * h * w
    }

    #[inline(always)]
    unsafe fn input_transform<L: Lanes>(x: *const f32, at: Register, channels: Chans, v: *mut f32) {
        input_channels::<Self, L, 4, 5>(&Patches2 { x, at }, channels, v)
    }

    #[inline(always)]
    unsafe fn output_transform<const CB: usize, L: Lanes>(
        m: *const f32,
        to: BlockOutputs,
        at: Register,
    ) {
        output_transform::<CB, L>(m, to, at, at.w)
    }
}

/// [`Subpixel`]'s transforms on the tile rows from `ty` of a register ([`NarrowPatches`]).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl<const W: usize> WinogradForm for SubpixelNarrow<W> {
    const INPUTS: usize = SUBPIXEL_INPUTS;
    const VMAP: &'static [usize] = &SUBPIXEL_VMAP;
    const TILE: usize = 2;

    fn fits(h: usize, w: usize, _cin: usize) -> bool {
        h.is_multiple_of(2) && w == W
    }

    fn stacked(_w: usize) -> usize {
        narrow_tile_rows(W)
    }

    fn chunk(_w: usize) -> usize {
        SUBPIXEL_CHANNEL_CHUNK
    }

    fn out_plane(h: usize, _w: usize) -> usize {
        4 * h * W
    }

    #[inline(always)]
    unsafe fn input_transform<L: Lanes>(x: *const f32, at: Register, channels: Chans, v: *mut f32) {
        let patches = NarrowPatches::<W, L>::new(x, at.h, at.ty);
        input_channels::<Subpixel, L, 4, 5>(&patches, channels, v)
    }

    #[inline(always)]
    unsafe fn output_transform<const CB: usize, L: Lanes>(
        m: *const f32,
        to: BlockOutputs,
        at: Register,
    ) {
        output_transform::<CB, L>(m, to, at, W)
    }
}
