//! CPU kernels on ndarray, parallel with rayon: convolution (stride, padding, groups),
//! transposed convolution, linear, max over agents, activations, BatchNorm folding, and the
//! GEMM they share. Layouts follow PyTorch (NCHW; conv weight `[Cout, Cin/groups, kh, kw]`,
//! transposed-conv weight `[Cin, Cout/groups, kh, kw]`, linear weight `[out, in]`).
//!
//! Every kernel splits its work by image, tile or channel (never by the number of threads),
//! so outputs are bit-identical whatever the size of the rayon pool.
//!
//! Off x86-64 only the portable level exists: the x86 kernels' modules still compile there
//! (their packing and geometry helpers are plain code), but nothing calls them. On aarch64
//! the portable level also runs the Winograd forms, on NEON ([`winograd`]), and Eq. 14's
//! pass ([`driving_space`]).
#![cfg_attr(
    not(target_arch = "x86_64"),
    allow(dead_code, unused_imports, unused_macros)
)]

pub mod activation;
pub mod batchnorm;
pub mod conv;
pub mod deconv;
pub(crate) mod direct;
#[cfg(target_arch = "x86_64")]
pub(crate) mod direct_avx2;
pub(crate) mod driving_space;
pub mod gemm;
pub mod isa;
pub mod linear;
pub mod plan;
pub mod pool;
#[cfg(test)]
pub(crate) mod reference;
pub(crate) mod winograd;

pub use activation::{relu, sigmoid, sigmoid_into};
pub use batchnorm::fold_batchnorm;
pub use conv::Conv2d;
pub use deconv::ConvTranspose2d;
pub use gemm::sgemm;
pub use isa::Isa;
pub use linear::Linear;
pub use pool::max_over_agents;

/// A raw pointer that rayon tasks may share; each task writes a disjoint region.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(pub(crate) *mut f32);

// SAFETY: used only to hand disjoint output regions to parallel tasks.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl SharedMut {
    /// The pointer; a method so that closures capture the whole (`Sync`) wrapper.
    #[inline]
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// Output positions `o in lo..hi` (of `out_len`) whose input index `o * stride + offset`
/// falls inside `0..in_len`.
#[inline]
pub(crate) fn valid_range(
    out_len: usize,
    in_len: usize,
    stride: usize,
    offset: isize,
) -> (usize, usize) {
    let s = stride as isize;
    let lo = if offset >= 0 {
        0
    } else {
        (-offset + s - 1) / s
    };
    let room = in_len as isize - offset;
    let hi = if room <= 0 {
        0
    } else {
        ((room + s - 1) / s).min(out_len as isize)
    };
    let lo = (lo as usize).min(out_len);
    (lo, (hi as usize).max(lo))
}

/// Whether the kernels run at the AVX-512 level ([`isa::level`]): the hand-written 16-lane
/// kernels and the AVX-512 copies of the elementwise loops (always `false` off x86-64).
pub(crate) fn has_avx512() -> bool {
    isa::level() == Isa::Avx512
}

/// Runs `f` inside a `target_feature` frame of the level the kernels run at, so that the
/// (inlined) loops of `f` vectorise with 16 lanes (AVX-512) or 8 (AVX2), and `mul_add` is one
/// fused instruction rather than a call; the arithmetic is the same at every level.
#[inline(always)]
pub(crate) fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512dq,avx512vl,fma")]
        unsafe fn frame512<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn frame256<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        match isa::level() {
            // SAFETY: the CPU has the features each frame was compiled for (`isa::level`
            // never exceeds what the CPU supports).
            Isa::Avx512 => return unsafe { frame512(f) },
            Isa::Avx2 => return unsafe { frame256(f) },
            Isa::Portable => {}
        }
    }
    f()
}

/// The input check every layer makes: `[N, cin, H, W]` with the layer's `cin`, returned in
/// standard (C-contiguous) layout; the error names the layer.
pub(crate) fn layer_input<'a>(
    name: &str,
    cin: usize,
    input: &'a ndarray::ArrayView4<'_, f32>,
) -> crate::error::Result<ndarray::CowArray<'a, f32, ndarray::Ix4>> {
    let (n, c, h, w) = input.dim();
    if c != cin {
        return Err(crate::error::Error::shape(
            format!("{name}: input"),
            &[n, cin, h, w],
            input.shape(),
        ));
    }
    Ok(input.as_standard_layout())
}

/// Whether `values` hold a NaN or an infinity (all exponent bits set), branch-free so that
/// the fold vectorises; Eq. 14's pass uses it on its blocks of the rasters.
#[inline(always)]
pub(crate) fn has_nonfinite(values: &[f32]) -> bool {
    const EXP: u32 = 0x7f80_0000;
    values
        .iter()
        .fold(false, |acc, v| acc | (v.to_bits() & EXP == EXP))
}
