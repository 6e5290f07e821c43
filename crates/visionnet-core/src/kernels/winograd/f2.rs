//! Winograd F(2x2, 3x3) for Conv(3, 1, 1): 4x4 input patches, 16 multiply-adds per 2x2 tile
//! and channel pair instead of 36 (the driver's [`super::accumulate`]), on images at least
//! [`MIN_WIDTH`] wide a tile row a register ([`F2`]), or on 8- and 16-wide images several tile
//! rows a register ([`F2Narrow`]).
//!
//! On the narrow images (the encoders' BasicBlock convs at H/4 and H/8) a row holds too few
//! tiles for a register, so the 16 tiles of one register span `32 / W` tile rows (2 rows of 8
//! tiles at `W` = 16, 4 of 4 at `W` = 8), lane `l = lr * W / 2 + lc` holding tile
//! `(ty0 + lr, lc)`. The `32 / W` input rows a patch row reads for those tile rows fill two
//! registers, and each patch column is one lane permutation of them
//! ([`NarrowPatches`]); the transforms and the multiply are the wide form's.

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::lanes::Lanes;
use super::MIN_WIDTH;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::{BlockOutputs, Chans, Register, WinogradForm};

use super::shared::*;

/// Transform components per tile (`4 x 4`).
pub(crate) const COMPONENTS: usize = 16;

/// Input channels transformed and multiplied at a time (their `V` is 16 KiB).
pub(crate) const CHANNEL_CHUNK: usize = 16;

/// Packs `U = G g Gᵀ` of a weight `[Cout, Cin, 3, 3]` as `[block][component][Cin][len]`;
/// block `(start, len)` of [`channel_blocks`](crate::kernels::direct::channel_blocks) begins at
/// `start * Cin * 16`.
pub(crate) fn pack_winograd(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    const G: [[f64; 3]; 4] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ];
    pack_3x3(weight, cout, cin, &G)
}

/// The identity component map of F(2x2, 3x3) for [`super::accumulate`].
pub(crate) const CONV_COMPONENTS: [usize; COMPONENTS] = identity_vmap();

/// F(2x2, 3x3) on images [`MIN_WIDTH`] or more wide, a tile row a register.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct F2;

/// F(2x2, 3x3) on images `W` = 16 or 8 wide, `32 / W` tile rows a register.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct F2Narrow<const W: usize>;

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl Bt<4, 4> for F2 {
    /// `d Bᵀ`-side combination of one row `d` of a 4x4 patch:
    /// `(d0 - d2, d1 + d2, d2 - d1, d1 - d3)`.
    #[inline(always)]
    unsafe fn times_bt<L: Lanes>([d0, d1, d2, d3]: [L::V; 4]) -> [L::V; 4] {
        [
            L::sub(d0, d2),
            L::add(d1, d2),
            L::sub(d2, d1),
            L::sub(d1, d3),
        ]
    }
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl At<4, 2> for F2 {
    /// `Aᵀ m` of one row (or column) `m` of the 4x4 `M`: `(m0 + m1 + m2, m1 - m2 - m3)`.
    #[inline(always)]
    unsafe fn times_at<L: Lanes>([m0, m1, m2, m3]: [L::V; 4]) -> [L::V; 2] {
        [L::add(L::add(m0, m1), m2), L::sub(L::sub(m1, m2), m3)]
    }
}

/// `V = Bᵀ d B` of the 16 tiles `tx0..tx0 + 16` of tile row `ty` ([`Patches2`]); `Y = Aᵀ M A`
/// stored as output rows `2 ty`, `2 ty + 1`, columns `2 tx0 ..` ([`output_2x2`]).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl WinogradForm for F2 {
    const INPUTS: usize = COMPONENTS;
    const VMAP: &'static [usize] = &CONV_COMPONENTS;
    const TILE: usize = 2;
    const RUNNING_MAX: bool = true;

    fn fits(h: usize, w: usize, _cin: usize) -> bool {
        h.is_multiple_of(2) && w.is_multiple_of(2) && w >= MIN_WIDTH
    }

    fn chunk(_w: usize) -> usize {
        CHANNEL_CHUNK
    }

    fn out_plane(h: usize, w: usize) -> usize {
        h * w
    }

    #[inline(always)]
    unsafe fn input_transform<L: Lanes>(x: *const f32, at: Register, channels: Chans, v: *mut f32) {
        input_channels::<Self, L, 4, 4>(&Patches2 { x, at }, channels, v)
    }

    #[inline(always)]
    unsafe fn output_transform<const CB: usize, L: Lanes>(
        m: *const f32,
        to: BlockOutputs,
        at: Register,
    ) {
        output_2x2::<Self, L, CB, 4>(m, to, at, (at.h, at.w))
    }
}

/// [`F2`]'s transforms on the tile rows from `ty` of a register ([`NarrowPatches`]); the
/// output rows past `h` not written.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl<const W: usize> WinogradForm for F2Narrow<W> {
    const INPUTS: usize = COMPONENTS;
    const VMAP: &'static [usize] = &CONV_COMPONENTS;
    const TILE: usize = 2;

    fn fits(h: usize, w: usize, _cin: usize) -> bool {
        h.is_multiple_of(2) && w == W
    }

    fn stacked(_w: usize) -> usize {
        narrow_tile_rows(W)
    }

    fn chunk(_w: usize) -> usize {
        CHANNEL_CHUNK
    }

    fn out_plane(h: usize, _w: usize) -> usize {
        h * W
    }

    #[inline(always)]
    unsafe fn input_transform<L: Lanes>(x: *const f32, at: Register, channels: Chans, v: *mut f32) {
        let patches = NarrowPatches::<W, L>::new(x, at.h, at.ty);
        input_channels::<F2, L, 4, 4>(&patches, channels, v)
    }

    #[inline(always)]
    unsafe fn output_transform<const CB: usize, L: Lanes>(
        m: *const f32,
        to: BlockOutputs,
        at: Register,
    ) {
        output_2x2::<F2, L, CB, 4>(m, BlockOutputs { max: false, ..to }, at, (at.h, W))
    }
}
