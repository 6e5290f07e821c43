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

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::lanes::Lanes;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::shared::{input_channels, output_tile, store_row_4, At, Bt, Patches4};
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use super::{BlockOutputs, Chans, Register, WinogradForm};

use super::shared::{identity_vmap, stacked};

/// Transform components per tile (`6 x 6`).
pub(crate) const COMPONENTS: usize = 36;

/// Component `e` of `U` and `M` takes component `e` of `V`.
pub(crate) const VMAP: [usize; COMPONENTS] = identity_vmap();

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
/// [`F4`]'s [`Bt`] writes it out.
#[cfg_attr(not(test), allow(dead_code))]
const BT: [[f32; 6]; 6] = [
    [1.0, 1.5, -2.0, -1.5, 1.0, 0.0],
    [0.0, -1.0, -2.5, -0.5, 1.0, 0.0],
    [0.0, 1.0, 0.5, -2.5, 1.0, 0.0],
    [0.0, -0.5, -1.0, 0.5, 1.0, 0.0],
    [0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
    [0.0, 1.0, 1.5, -2.0, -1.5, 1.0],
];

/// `Aᵀ`: row `i` is `p_j^i` (and 1 at infinity for the last row); [`F4`]'s [`At`] writes
/// it out.
#[cfg_attr(not(test), allow(dead_code))]
const AT: [[f32; 6]; 4] = [
    [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    [0.0, 1.0, -1.0, 2.0, -0.5, 0.0],
    [0.0, 1.0, 1.0, 4.0, 0.25, 0.0],
    [0.0, 1.0, -1.0, 8.0, -0.125, 1.0],
];

/// Packs `U = G g Gᵀ` of a weight `[Cout, Cin, 3, 3]` as `[block][component][Cin][len]`;
/// block `(start, len)` of [`channel_blocks`](crate::kernels::direct::channel_blocks) begins at
/// `start * Cin * 36`.
pub(crate) fn pack(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    super::shared::pack_3x3(weight, cout, cin, &G)
}

/// F(4x4, 3x3) on the images it [`takes`].
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct F4;

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl Bt<6, 6> for F4 {
    /// `Bᵀ d` of one 6-vector, written out (18 operations; the rows of [`BT`]).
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
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl At<6, 4> for F4 {
    /// `Aᵀ m` of one 6-vector, written out (12 operations; the rows of [`AT`]).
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
}

/// `V = Bᵀ d B` of the 6x6 patches of the 16 tiles `tx0..tx0 + 16` of tile row `ty`, or of
/// the [`stacked`] tile rows from `ty` ([`Patches4`]); `Y = Aᵀ M A + bias` stored as output
/// rows `4 ty ..= 4 ty + 3`, columns `4 tx0 ..` ([`store_row_4`]), or in the stacked rows
/// (without `max`).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl WinogradForm for F4 {
    const INPUTS: usize = COMPONENTS;
    const VMAP: &'static [usize] = &VMAP;
    const TILE: usize = 4;
    const RUNNING_MAX: bool = true;

    fn fits(h: usize, w: usize, cin: usize) -> bool {
        takes(h, w, cin)
    }

    fn stacked(w: usize) -> usize {
        stacked(w)
    }

    fn chunk(w: usize) -> usize {
        channel_chunk(w)
    }

    fn out_plane(h: usize, w: usize) -> usize {
        h * w
    }

    #[inline(always)]
    unsafe fn input_transform<L: Lanes>(x: *const f32, at: Register, channels: Chans, v: *mut f32) {
        input_channels::<Self, L, 6, 6>(&Patches4 { x, at }, channels, v)
    }

    #[inline(always)]
    unsafe fn output_transform<const CB: usize, L: Lanes>(
        m: *const f32,
        to: BlockOutputs,
        at: Register,
    ) {
        let (h, w) = (at.h, at.w);
        for c in 0..CB {
            let b = L::splat(*to.bias.add(c));
            let y = output_tile::<Self, L, CB, 6, 4>(m, 0, c, b, to.relu);
            let plane = to.out.add(c * h * w);
            for (p, yp) in y.iter().enumerate() {
                // Columns 4 tx + q: the even ones (q = 0, 2) and the odd ones (1, 3)
                // interleaved, then the two interleaved: one row of 4 x 16 outputs.
                let (even_lo, even_hi) = L::interleave(yp[0], yp[2]);
                let (odd_lo, odd_hi) = L::interleave(yp[1], yp[3]);
                let (r0, r1) = L::interleave(even_lo, odd_lo);
                let (r2, r3) = L::interleave(even_hi, odd_hi);
                store_row_4::<L>([r0, r1, r2, r3], plane, (h, w), 4 * at.ty + p, at, to.max);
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
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn the_written_out_transforms_are_the_matrices() {
        use super::super::lanes::{at_every_level, Lanes};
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
                let (bt, at) = unsafe { (F4::times_bt::<L>(unit), F4::times_at::<L>(unit)) };
                for i in 0..6 {
                    assert_eq!(lanes(bt[i]), BT[i][j], "Bᵀ[{i}][{j}]");
                }
                for i in 0..4 {
                    assert_eq!(lanes(at[i]), AT[i][j], "Aᵀ[{i}][{j}]");
                }
            }
        }
        at_every_level!(check);
    }
}
