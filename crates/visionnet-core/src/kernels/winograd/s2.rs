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

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::lanes::Lanes;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::shared::{input_channels, output_2x2, At, Bt, Patches4};
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::{BlockOutputs, Chans, Register, WinogradForm};

use super::shared::identity_vmap;
use crate::kernels::direct::channel_blocks;

/// Transform components per tile (`5 x 5`).
pub(crate) const COMPONENTS: usize = 25;

/// Component `e` of `U` and `M` takes component `e` of `V`.
pub(crate) const VMAP: [usize; COMPONENTS] = identity_vmap();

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
/// [`S2`]'s [`Bt`] writes it out.
#[cfg_attr(not(test), allow(dead_code))]
const BT: [[f32; 5]; 5] = [
    [0.0, 1.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 1.0, 0.0],
    [1.0, 0.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, -1.0, 0.0, 1.0],
];

/// `Aᵀ`; [`S2`]'s [`At`] writes it out.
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

/// F(2x2, 3x3) at stride 2 on the inputs it [`fits`].
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct S2;

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl Bt<5, 5> for S2 {
    /// `Bᵀ d` of one 5-vector (three subtractions; the rows of [`BT`]).
    #[inline(always)]
    unsafe fn times_bt<L: Lanes>([d0, d1, d2, d3, d4]: [L::V; 5]) -> [L::V; 5] {
        [d1, d3, L::sub(d0, d2), d2, L::sub(d4, d2)]
    }
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl At<5, 2> for S2 {
    /// `Aᵀ m` of one 5-vector (four additions; the rows of [`AT`]).
    #[inline(always)]
    unsafe fn times_at<L: Lanes>([m0, m1, m2, m3, m4]: [L::V; 5]) -> [L::V; 2] {
        [L::add(L::add(m0, m2), m3), L::add(L::add(m1, m4), m3)]
    }
}

/// `V = Bᵀ d B` of the 5x5 patches (input rows `4 ty - 1 ..= 4 ty + 3`) of the 16 tiles
/// `tx0..tx0 + 16` of tile row `ty`, or of the [`stacked`] tile rows from `ty`: the first five
/// of F(4x4, 3x3)'s six columns ([`Patches4`]). `Y = Aᵀ M A + bias` stored as output rows
/// `2 ty`, `2 ty + 1`, columns `2 tx0 ..` of planes `(h / 2) * (w / 2)` (`h x w` the input's
/// size), or in the stacked rows ([`output_2x2`]).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl WinogradForm for S2 {
    const INPUTS: usize = COMPONENTS;
    const VMAP: &'static [usize] = &VMAP;
    const TILE: usize = 4;
    const SHORTCUT: bool = true;

    fn fits(h: usize, w: usize, _cin: usize) -> bool {
        fits(h, w)
    }

    fn stacked(w: usize) -> usize {
        stacked(w)
    }

    fn chunk(_w: usize) -> usize {
        CHANNEL_CHUNK
    }

    fn out_plane(h: usize, w: usize) -> usize {
        (h / 2) * (w / 2)
    }

    #[inline(always)]
    unsafe fn input_transform<L: Lanes>(x: *const f32, at: Register, channels: Chans, v: *mut f32) {
        input_channels::<Self, L, 5, 5>(&Patches4 { x, at }, channels, v)
    }

    #[inline(always)]
    unsafe fn output_transform<const CB: usize, L: Lanes>(
        m: *const f32,
        to: BlockOutputs,
        at: Register,
    ) {
        let to = BlockOutputs { max: false, ..to };
        output_2x2::<Self, L, CB, 5>(m, to, at, (at.h / 2, at.w / 2))
    }
}

/// The shortcut's `Aᵀ`: the identity on its 2x2 components (its outputs are `M` itself).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
struct ShortcutTile;

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl At<2, 2> for ShortcutTile {
    #[inline(always)]
    unsafe fn times_at<L: Lanes>(m: [L::V; 2]) -> [L::V; 2] {
        m
    }
}

/// The shortcut's outputs `Y[p][q] = M[2p + q] + bias` for the channel block of width `CB`,
/// from its `m` (`[component][CB][16]` over [`SHORTCUT_VMAP`]), stored as by [`S2`]'s output
/// transform.
///
/// # Safety
/// As for [`S2`]'s output transform ([`WinogradForm::output_transform`]).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
pub(crate) unsafe fn shortcut_output<const CB: usize, L: Lanes>(
    m: *const f32,
    bias: *const f32,
    out: *mut f32,
    at: Register,
) {
    let to = BlockOutputs {
        bias,
        out,
        relu: false,
        max: false,
    };
    output_2x2::<ShortcutTile, L, CB, 2>(m, to, at, (at.h / 2, at.w / 2))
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

    /// [`S2`]'s [`Bt`] and [`At`] are [`BT`] and [`AT`].
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn written_out_transforms_equal_the_matrices() {
        use super::super::lanes::{at_every_level, Lanes};
        fn check<L: Lanes>() {
            let d: [f32; 5] = [0.5, -1.25, 2.0, 3.5, -0.75];
            // SAFETY: the CPU has `L`'s level (checked by the caller).
            unsafe {
                let bt = S2::times_bt::<L>(d.map(|v| L::splat(v)));
                let at = S2::times_at::<L>(d.map(|v| L::splat(v)));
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
        at_every_level!(check);
    }
}
