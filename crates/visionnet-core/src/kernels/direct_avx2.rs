//! Direct convolutions at the AVX2 level: the 3x3 convolution (stride 1, padding 1, one
//! group) and the four 2x2 sub-pixel convolutions of ConvTranspose(4, 2, 1).
//!
//! On CPUs without AVX-512 these layers would otherwise go through im2col and the GEMM, which
//! copies every input once per tap and, with few output channels (the decoders' last conv has
//! 12), fills the GEMM's 16-row tiles poorly. Here each output row is computed in registers:
//! blocks of [`CB`] output channels times 16 pixels (two 8-lane vectors), summed over input
//! channels and taps as `acc += x[ci][y + dy][x + dx ..] * w[co][ci][tap]` (one broadcast
//! weight, two fused multiply-adds), from a copy of each image padded with one zero row and
//! column on each side, so that the border needs no branch. The sub-pixel kernel computes a
//! whole output row at once instead, both column parities in registers ([`SUBPIXEL_CB`]
//! channels x 2 parities x 8 pixels), interleaved into contiguous stores rather than
//! written pixel by pixel. Outputs are the same sums as the other paths up to their order
//! (the parity tests bound the difference).

use rayon::prelude::*;

/// Output channels a register block holds.
pub(crate) const CB: usize = 6;

/// Pixels a register block holds (two 8-lane vectors).
const PX: usize = 16;

/// The taps of the 3x3 convolution as offsets into the padded image, in weight order.
const TAPS_3X3: [(usize, usize); 9] = [
    (0, 0),
    (0, 1),
    (0, 2),
    (1, 0),
    (1, 1),
    (1, 2),
    (2, 0),
    (2, 1),
    (2, 2),
];

/// Output channels a register block of the sub-pixel kernel holds ([`subpixel`]): its
/// blocks hold both column parities of a row, 4 channels x 2 parities x 8 pixels, so that
/// the K-nets' 4- and 8-channel layers fill whole blocks.
pub(crate) const SUBPIXEL_CB: usize = 4;

/// Weights `get(co, ci, tap)` packed as, per block of `B` output channels, `[cin][tap][B]`
/// (a short last block padded with zeros), so that a tap's weights for the block are
/// contiguous.
pub(crate) fn pack_taps<const B: usize>(
    get: impl Fn(usize, usize, usize) -> f32,
    cout: usize,
    cin: usize,
    taps: usize,
) -> Vec<f32> {
    let blocks = cout.div_ceil(B);
    let mut out = vec![0.0f32; blocks * cin * taps * B];
    for co in 0..cout {
        let (b, c) = (co / B, co % B);
        for ci in 0..cin {
            for t in 0..taps {
                out[((b * cin + ci) * taps + t) * B + c] = get(co, ci, t);
            }
        }
    }
    out
}

/// The 3x3 weights `[cout, cin, 3, 3]` packed for [`conv3x3`].
pub(crate) fn pack(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    pack_taps::<CB>(|co, ci, t| weight[(co * cin + ci) * 9 + t], cout, cin, 9)
}

/// Each of the `n` `[cin, h, w]` images of `x` with one zero row and column on each side and
/// its rows widened to whole 16-pixel blocks: `[cin][h + 2][wp]`, `wp` returned.
fn padded_images(x: &[f32], n: usize, cin: usize, h: usize, w: usize) -> (Vec<Vec<f32>>, usize) {
    let wp = w.div_ceil(PX) * PX + 2;
    let hp = h + 2;
    let images = (0..n)
        .into_par_iter()
        .map(|img| {
            let mut p = vec![0.0f32; cin * hp * wp];
            for ci in 0..cin {
                for y in 0..h {
                    let src = &x[((img * cin + ci) * h + y) * w..][..w];
                    p[(ci * hp + y + 1) * wp + 1..][..w].copy_from_slice(src);
                }
            }
            p
        })
        .collect();
    (images, wp)
}

/// `out` `[n, cout, h, w]` = the 3x3 convolution (stride 1, padding 1) of `x`
/// `[n, cin, h, w]` with the weights of [`pack`] and `bias`.
///
/// # Safety
/// The CPU must have AVX2 and FMA; `packed` must come from [`pack`] for `cout` and `cin`;
/// `x` must hold `n * cin * h * w` values and `out` `n * cout * h * w`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn conv3x3(
    packed: &[f32],
    bias: Option<&[f32]>,
    x: &[f32],
    n: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    debug_assert_eq!(x.len(), n * cin * h * w);
    debug_assert_eq!(out.len(), n * cout * h * w);
    let dst = super::SharedMut(out.as_mut_ptr());
    let (padded, wp) = padded_images(x, n, cin, h, w);
    let blocks = cout.div_ceil(CB);
    let per_image = blocks * h;
    // One task per (image, channel block, row), so the result does not depend on the
    // number of threads.
    (0..n * per_image).into_par_iter().for_each(|task| {
        let (img, rest) = (task / per_image, task % per_image);
        let (block, y) = (rest / h, rest % h);
        let row = Row {
            packed,
            bias,
            padded: &padded[img],
            cin,
            cout,
            hp: h + 2,
            wp,
            block,
            y,
            w,
        };
        // SAFETY: the CPU has AVX2 and FMA (the caller's contract); `y + 2 < hp`; output
        // row `y` of channel `co` of image `img` is `[((img * cout + co) * h + y) * w ..]`
        // inside `out`, written by this task alone.
        unsafe {
            row.run(|co, x0, values| {
                let at = dst.get().add(((img * cout + co) * h + y) * w + x0);
                std::ptr::copy_nonoverlapping(values.as_ptr(), at, values.len());
            })
        }
    });
}

/// `out` `[n, cout, 2h, 2w]` = ConvTranspose(4, 2, 1) of `x` `[n, cin, h, w]` as its four
/// 2x2 sub-pixel convolutions: `packed[parity]` from [`pack_taps`] with 4 taps and blocks of
/// [`SUBPIXEL_CB`], output pixel `(2m + a, 2j + b)` of parity `2a + b` reading the padded
/// input at `(m, j) + taps[parity]` ([`padded_offset`] of each tap's shift -1, 0 or 1). One
/// task per (image, row parity `a`, channel block, input row `m`) computes output row
/// `2m + a` whole: both column parities side by side in registers, interleaved into
/// contiguous stores ([`SubpixelRow`]).
///
/// # Safety
/// As [`conv3x3`]; `out` must hold `n * cout * 4 * h * w` values.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn subpixel(
    packed: &[Vec<f32>; 4],
    taps: &[[(usize, usize); 4]; 4],
    bias: Option<&[f32]>,
    x: &[f32],
    n: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    out: &mut [f32],
) {
    debug_assert_eq!(x.len(), n * cin * h * w);
    debug_assert_eq!(out.len(), n * cout * 4 * h * w);
    let (padded, wp) = padded_images(x, n, cin, h, w);
    let dst = super::SharedMut(out.as_mut_ptr());
    let blocks = cout.div_ceil(SUBPIXEL_CB);
    let per_image = 2 * blocks * h;
    let task = |task: usize| {
        let (img, rest) = (task / per_image, task % per_image);
        let (a, rest) = (rest / (blocks * h), rest % (blocks * h));
        let (block, m) = (rest / h, rest % h);
        let row = SubpixelRow {
            packed: [&packed[2 * a], &packed[2 * a + 1]],
            taps: [&taps[2 * a], &taps[2 * a + 1]],
            bias,
            padded: &padded[img],
            cin,
            cout,
            hp: h + 2,
            wp,
            block,
            m,
            w,
        };
        // SAFETY: the CPU has AVX2 and FMA (the caller's contract); `m + 2 < hp`; output row
        // `2m + a` of channel `co` of image `img`, `[((img * cout + co) * 2h + 2m + a) * 2w
        // ..][..2w]`, lies inside `out` and is written by this task alone.
        unsafe {
            row.run(|co| {
                dst.get()
                    .add(((img * cout + co) * 2 * h + 2 * m + a) * 2 * w)
            })
        }
    };
    if n == 1 {
        // One image (a pair's K-net inside the interaction network's per-target tasks):
        // its rows in turn, without splitting work that is already parallel.
        (0..per_image).for_each(task);
    } else {
        (0..n * per_image).into_par_iter().for_each(task);
    }
}

/// One output row `2m + a` of one channel block of the sub-pixel kernel: the two kernels
/// of its column parities (`b` = 0, 1), each packed by [`pack_taps`] in blocks of
/// [`SUBPIXEL_CB`] with its 4 taps' offsets into the padded image.
struct SubpixelRow<'a> {
    packed: [&'a [f32]; 2],
    taps: [&'a [(usize, usize); 4]; 2],
    bias: Option<&'a [f32]>,
    padded: &'a [f32],
    cin: usize,
    cout: usize,
    hp: usize,
    wp: usize,
    block: usize,
    m: usize,
    w: usize,
}

impl SubpixelRow<'_> {
    /// Computes the row, 16 input columns (32 output pixels) at a time while they last, then
    /// 8 ([`Self::columns`]), into the row's pixels at `out_row(co)` (channel `co`'s output
    /// row, `2w` floats).
    ///
    /// # Safety
    /// AVX2 and FMA; the padded image as [`padded_images`] makes it, `m + 2 < hp`; each
    /// `out_row(co)` must point to `2w` floats this call alone writes.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run(&self, out_row: impl Fn(usize) -> *mut f32) {
        let mut x0 = 0;
        while x0 + 16 <= self.w {
            self.columns::<2>(x0, &out_row);
            x0 += 16;
        }
        while x0 < self.w {
            self.columns::<1>(x0, &out_row);
            x0 += 8;
        }
    }

    /// `NB` blocks of 8 input columns from `x0` (those inside the row stored): per channel
    /// and column parity, an 8-lane accumulator per block, from the bias, one fused
    /// multiply-add per input channel and tap (channels outer, taps in packed order; each
    /// weight broadcast feeds the `NB` blocks), one parity after the other; then the two
    /// parities interleaved into pixels `2 x0 ..`. Each accumulator's order is the same
    /// whatever `NB`, so the same bits.
    ///
    /// # Safety
    /// As [`Self::run`]; `x0 < w`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn columns<const NB: usize>(&self, x0: usize, out_row: &impl Fn(usize) -> *mut f32) {
        use std::arch::x86_64::*;
        const B: usize = SUBPIXEL_CB;
        let c0 = self.block * B;
        let valid = (self.cout - c0).min(B);
        let start = block_bias::<B>(self.bias, c0, valid);
        // sums[b][block][c]: parity b's pixels 2 (x0 + 8 block + l) + b of channel c0 + c.
        let sums: [[[__m256; B]; NB]; 2] = std::array::from_fn(|b| {
            let offsets: [usize; 4] =
                std::array::from_fn(|t| self.taps[b][t].0 * self.wp + self.taps[b][t].1);
            let weights = self.packed[b].as_ptr().add(self.block * self.cin * 4 * B);
            let mut acc: [[__m256; B]; NB] =
                std::array::from_fn(|_| std::array::from_fn(|c| _mm256_set1_ps(start[c])));
            for ci in 0..self.cin {
                let base = self
                    .padded
                    .as_ptr()
                    .add(ci * self.hp * self.wp + self.m * self.wp + x0);
                let wt = weights.add(ci * 4 * B);
                for (t, &offset) in offsets.iter().enumerate() {
                    let i: [__m256; NB] =
                        std::array::from_fn(|n| _mm256_loadu_ps(base.add(offset + 8 * n)));
                    let tap = wt.add(t * B);
                    for c in 0..B {
                        let k = _mm256_broadcast_ss(&*tap.add(c));
                        for (a, &i) in acc.iter_mut().zip(&i) {
                            a[c] = _mm256_fmadd_ps(i, k, a[c]);
                        }
                    }
                }
            }
            acc
        });
        for (n, (evens, odds)) in sums[0].iter().zip(&sums[1]).enumerate() {
            let x = x0 + 8 * n;
            let len = 2 * (self.w - x).min(8);
            for (c, (&even, &odd)) in evens.iter().zip(odds).enumerate().take(valid) {
                // Lanes l of the two parities as pixels 2l, 2l + 1.
                let (lo, hi) = (_mm256_unpacklo_ps(even, odd), _mm256_unpackhi_ps(even, odd));
                let pixels = [
                    _mm256_permute2f128_ps::<0x20>(lo, hi),
                    _mm256_permute2f128_ps::<0x31>(lo, hi),
                ];
                let at = out_row(c0 + c).add(2 * x);
                if len == 16 {
                    _mm256_storeu_ps(at, pixels[0]);
                    _mm256_storeu_ps(at.add(8), pixels[1]);
                } else {
                    let mut values = [0.0f32; 16];
                    _mm256_storeu_ps(values.as_mut_ptr(), pixels[0]);
                    _mm256_storeu_ps(values.as_mut_ptr().add(8), pixels[1]);
                    std::ptr::copy_nonoverlapping(values.as_ptr(), at, len);
                }
            }
        }
    }
}

/// The starting values of a register block's `B` accumulators: the bias of its `valid`
/// channels from `c0`, zero for the rest (and without a bias).
fn block_bias<const B: usize>(bias: Option<&[f32]>, c0: usize, valid: usize) -> [f32; B] {
    std::array::from_fn(|c| match bias {
        Some(b) if c < valid => b[c0 + c],
        _ => 0.0,
    })
}

/// The offset into a padded image ([`padded_images`]) of an input shift of -1, 0 or 1.
pub(crate) fn padded_offset(shift: isize) -> usize {
    debug_assert!((-1..=1).contains(&shift));
    (shift + 1) as usize
}

/// One output row of one channel block of [`conv3x3`].
struct Row<'a> {
    packed: &'a [f32],
    bias: Option<&'a [f32]>,
    padded: &'a [f32],
    cin: usize,
    cout: usize,
    hp: usize,
    wp: usize,
    block: usize,
    y: usize,
    w: usize,
}

impl Row<'_> {
    /// Computes the row, 16 pixels at a time, handing each channel's values to
    /// `store(co, x0, values)` (`values` the pixels `x0..` that exist).
    ///
    /// # Safety
    /// AVX2 and FMA; the padded image as [`padded_images`] makes it, `y + 2 < hp`.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run(&self, mut store: impl FnMut(usize, usize, &[f32])) {
        use std::arch::x86_64::*;
        let ntaps = TAPS_3X3.len();
        // The taps' offsets from a row's start, made once a row.
        let offsets: [usize; 9] = std::array::from_fn(|t| TAPS_3X3[t].0 * self.wp + TAPS_3X3[t].1);
        let weights = self.packed.as_ptr().add(self.block * self.cin * ntaps * CB);
        let c0 = self.block * CB;
        let valid = (self.cout - c0).min(CB);
        let start = block_bias::<CB>(self.bias, c0, valid);
        let mut x0 = 0;
        while x0 < self.w {
            let mut acc: [[__m256; 2]; CB] = std::array::from_fn(|c| [_mm256_set1_ps(start[c]); 2]);
            for ci in 0..self.cin {
                let base = self
                    .padded
                    .as_ptr()
                    .add(ci * self.hp * self.wp + self.y * self.wp + x0);
                let wt = weights.add(ci * ntaps * CB);
                for (t, &offset) in offsets.iter().enumerate() {
                    let r = base.add(offset);
                    let i0 = _mm256_loadu_ps(r);
                    let i1 = _mm256_loadu_ps(r.add(8));
                    let tap = wt.add(t * CB);
                    for (c, a) in acc.iter_mut().enumerate() {
                        let wv = _mm256_broadcast_ss(&*tap.add(c));
                        a[0] = _mm256_fmadd_ps(i0, wv, a[0]);
                        a[1] = _mm256_fmadd_ps(i1, wv, a[1]);
                    }
                }
            }
            let len = (self.w - x0).min(PX);
            let mut values = [0.0f32; PX];
            for (c, a) in acc.iter().enumerate().take(valid) {
                _mm256_storeu_ps(values.as_mut_ptr(), a[0]);
                _mm256_storeu_ps(values.as_mut_ptr().add(8), a[1]);
                store(c0 + c, x0, &values[..len]);
            }
            x0 += PX;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_textbook_convolution_on_awkward_shapes() {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            eprintln!("skipped: the CPU has no AVX2 and FMA");
            return;
        }
        // (n, cin, cout, h, w): widths below, at and past one 16-pixel block, a short last
        // channel block, one row.
        for (n, cin, cout, h, w) in [
            (2, 3, 7, 5, 9),
            (1, 4, 12, 16, 16),
            (1, 2, 13, 3, 37),
            (3, 1, 1, 1, 1),
        ] {
            let value = |k: usize| ((k * 7919 % 1013) as f32 / 1013.0) - 0.5;
            let weight: Vec<f32> = (0..cout * cin * 9).map(value).collect();
            let bias: Vec<f32> = (0..cout).map(|k| value(k + 5)).collect();
            let x: Vec<f32> = (0..n * cin * h * w).map(|k| value(k + 11)).collect();
            let mut out = vec![f32::NAN; n * cout * h * w];
            // SAFETY: AVX2 and FMA checked above; the lengths are the function's.
            unsafe {
                conv3x3(
                    &pack(&weight, cout, cin),
                    Some(&bias),
                    &x,
                    n,
                    cin,
                    cout,
                    h,
                    w,
                    &mut out,
                )
            };
            let want =
                crate::kernels::reference::conv3x3(&x, &weight, &bias, (n, cin, cout, h, w), 1);
            for (k, (&g, &e)) in out.iter().zip(&want).enumerate() {
                assert!(
                    (g as f64 - e).abs() < 1e-5,
                    "{n} {cin} {cout} {h} {w}: [{k}] {g} vs {e}"
                );
            }
        }
    }
}
