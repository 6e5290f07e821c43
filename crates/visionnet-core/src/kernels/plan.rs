//! The kernel plan: which algorithm each convolution and transposed convolution runs.
//!
//! One table per layer kind (the linear layers' choice is by level alone, [`linear`]), rows in
//! order of preference; [`conv`] and [`conv_transpose`]
//! return the first row that applies to (layer shape, input size, instruction-set level).
//! Every threshold lives here, beside the row it gates; the layers pack their weights, at
//! construction, for each row that applies to their shape at the level ([`conv_rows`],
//! [`conv_transpose_rows`]) and dispatch on the algorithm the table gives for each input.
//! The network resolves the plan of every layer at load, since the grid (so every layer's
//! input size) is fixed by the weights file ([`crate::model::VisionNet::kernel_plan`]);
//! `visionnet info` prints it.
//!
//! Adding an instruction-set level is adding its rows; adding an algorithm is adding a row
//! and the function it names.

use std::fmt;

use super::Isa;

/// What the plan needs to know of a convolution: PyTorch's `Conv2d` arguments (square
/// kernels, strides and padding).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ConvShape {
    pub cin: usize,
    pub cout: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    pub groups: usize,
    /// The layer must give the same bits at every input size (no Winograd rows): the
    /// masking network, whose crops and full maps must agree ([`crate::mask`]).
    pub same_bits_at_every_size: bool,
}

impl ConvShape {
    fn is(&self, kernel: usize, stride: usize, padding: usize) -> bool {
        self.kernel == kernel && self.stride == stride && self.padding == padding
    }

    fn dense(&self) -> bool {
        self.groups == 1
    }

    fn depthwise(&self) -> bool {
        self.cin / self.groups == 1 && self.cout / self.groups == 1
    }
}

/// What the plan needs to know of a transposed convolution (groups 1, output padding 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ConvTransposeShape {
    pub cin: usize,
    pub cout: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvTransposeShape {
    /// ConvTranspose(4, 2, 1): the decoders' and the K-net's upsampling, as four 2x2
    /// sub-pixel convolutions.
    fn subpixel(&self) -> bool {
        self.kernel == 4 && self.stride == 2 && self.padding == 1
    }
}

/// A convolution algorithm; each is a plain function of [`super::conv`] or the module named.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ConvAlgorithm {
    /// Winograd F(2x2, 3x3) for Conv(3, 1, 1), AVX2 and AVX-512, NEON on aarch64
    /// ([`super::winograd`]).
    WinogradF2,
    /// Winograd F(4x4, 3x3) for Conv(3, 1, 1), AVX2 and AVX-512, NEON on aarch64
    /// ([`super::winograd::f4`]).
    WinogradF4,
    /// Winograd F(2x2, 3x3) at stride 2 for Conv(3, 2, 1), AVX2 and AVX-512, NEON on aarch64
    /// ([`super::winograd::s2`]).
    WinogradS2,
    /// Direct 16-lane kernel for Conv(3, 1 or 2, 1) and Conv(1, 2, 0), AVX-512
    /// ([`super::direct`]).
    DirectAvx512,
    /// Direct 8-lane kernel for Conv(3, 1, 1), AVX2 + FMA (`direct_avx2`).
    DirectAvx2,
    /// One task per output plane, any kernel (`groups == channels`).
    Depthwise,
    /// 1x1, stride 1: one GEMM straight on the input.
    Pointwise,
    /// im2col of a pixel tile, then one GEMM per group: any shape.
    Im2col,
}

impl ConvAlgorithm {
    /// The name `visionnet info` prints.
    pub fn name(self) -> &'static str {
        match self {
            ConvAlgorithm::WinogradF2 => "winograd F(2x2,3x3)",
            ConvAlgorithm::WinogradF4 => "winograd F(4x4,3x3)",
            ConvAlgorithm::WinogradS2 => "winograd F(2x2,3x3) stride 2",
            ConvAlgorithm::DirectAvx512 => "direct avx512",
            ConvAlgorithm::DirectAvx2 => "direct avx2",
            ConvAlgorithm::Depthwise => "depthwise",
            ConvAlgorithm::Pointwise => "pointwise gemm",
            ConvAlgorithm::Im2col => "im2col gemm",
        }
    }

    /// One of the Winograd forms (which run on [`super::winograd::forward`]).
    pub fn is_winograd(self) -> bool {
        matches!(
            self,
            ConvAlgorithm::WinogradF2 | ConvAlgorithm::WinogradF4 | ConvAlgorithm::WinogradS2
        )
    }
}

impl fmt::Display for ConvAlgorithm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A transposed-convolution algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ConvTransposeAlgorithm {
    /// The four sub-pixel kernels as Winograd F(2x2, 2x2), AVX2 and AVX-512, NEON on aarch64
    /// ([`super::winograd`]).
    SubpixelWinograd,
    /// The four sub-pixel kernels, direct 16-lane, AVX-512 ([`super::direct`]).
    SubpixelDirectAvx512,
    /// The four sub-pixel kernels, direct 8-lane, AVX2 + FMA (`direct_avx2`).
    SubpixelDirectAvx2,
    /// The four sub-pixel kernels as GEMMs on shifted inputs: any level.
    SubpixelGemm,
    /// One GEMM `W^T x`, then col2im: any shape.
    Col2im,
}

impl ConvTransposeAlgorithm {
    /// The name `visionnet info` prints.
    pub fn name(self) -> &'static str {
        match self {
            ConvTransposeAlgorithm::SubpixelWinograd => "sub-pixel winograd F(2x2,2x2)",
            ConvTransposeAlgorithm::SubpixelDirectAvx512 => "sub-pixel direct avx512",
            ConvTransposeAlgorithm::SubpixelDirectAvx2 => "sub-pixel direct avx2",
            ConvTransposeAlgorithm::SubpixelGemm => "sub-pixel gemm",
            ConvTransposeAlgorithm::Col2im => "gemm + col2im",
        }
    }
}

impl fmt::Display for ConvTransposeAlgorithm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A linear-layer algorithm: the packed kernel of [`super::linear`] at each level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LinearAlgorithm {
    /// Column chunks of 64 outputs, 6 rows x 4 vectors of 16 lanes (AVX-512).
    PackedAvx512,
    /// Column chunks of 64 outputs, 3 rows x 4 vectors of 8 lanes per half chunk (AVX2 + FMA).
    PackedAvx2,
    /// Column chunks of 64 outputs, one row of 32 sums at a time, vectorised by the compiler
    /// for the baseline target (the portable level).
    Packed,
}

impl LinearAlgorithm {
    /// The name `visionnet info` prints.
    pub fn name(self) -> &'static str {
        match self {
            LinearAlgorithm::PackedAvx512 => "packed avx512",
            LinearAlgorithm::PackedAvx2 => "packed avx2",
            LinearAlgorithm::Packed => "packed",
        }
    }
}

/// The algorithm a linear layer runs at `isa` (the same at every batch size).
pub fn linear(isa: Isa) -> LinearAlgorithm {
    match isa {
        Isa::Avx512 => LinearAlgorithm::PackedAvx512,
        Isa::Avx2 => LinearAlgorithm::PackedAvx2,
        Isa::Portable => LinearAlgorithm::Packed,
    }
}

/// Fewest input channels for F(2x2, 3x3) and F(4x4, 3x3) at stride 1: with fewer, the
/// transforms cost more than the multiply-adds they save (at 8, `C_p` of Eq. 16, the
/// Winograd form is already ahead of the direct kernel; docs/DESIGN.md).
const WINOGRAD_MIN_CIN: usize = 8;

/// Fewest input channels for the stride-2 form at AVX-512: the stems (8 or 12 channels) stay
/// on the direct kernel, which skips the zero rows of the OGMs. (At AVX2, whose alternative
/// is the GEMM, the form takes the stems too: half the stems' time, docs/benchmarks.md; so
/// does aarch64's portable level, whose alternative is the GEMM too.)
const WINOGRAD_S2_MIN_CIN: usize = 16;

/// Narrowest image the direct AVX-512 kernel takes: below, half its lanes would idle and
/// the GEMM is faster.
const DIRECT_AVX512_MIN_WIDTH: usize = 16;

/// Fewest input and output channels for the sub-pixel Winograd form (with fewer outputs its
/// input transform is a large share of the work).
const SUBPIXEL_WINOGRAD_MIN_CIN: usize = 16;
const SUBPIXEL_WINOGRAD_MIN_COUT: usize = 16;

/// The images F(2x2, 3x3) and the sub-pixel F(2x2, 2x2) take: even sides, at least
/// [`super::winograd::MIN_WIDTH`] wide, or 8 or 16 wide (several tile rows a register).
fn f2_takes(h: usize, w: usize) -> bool {
    h.is_multiple_of(2)
        && w.is_multiple_of(2)
        && (w >= super::winograd::MIN_WIDTH || super::winograd::shared::is_narrow(w))
}

/// One row of a table: the algorithm, where it runs, and the shapes and sizes it takes.
struct Row<S, A> {
    algorithm: A,
    /// The levels the row applies at (the portable rows apply at every level).
    levels: &'static [Isa],
    shape: fn(&S) -> bool,
    size: fn(&S, usize, usize) -> bool,
}

const AVX512: &[Isa] = &[Isa::Avx512];
const AVX2: &[Isa] = &[Isa::Avx2];
/// The levels the Winograd forms run at ([`super::winograd::lanes`]): AVX2 and AVX-512 on
/// x86-64; on aarch64 the portable level, whose baseline has NEON.
#[cfg(target_arch = "x86_64")]
const WINOGRAD: &[Isa] = &[Isa::Avx2, Isa::Avx512];
#[cfg(target_arch = "aarch64")]
const WINOGRAD: &[Isa] = &[Isa::Portable];
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
const WINOGRAD: &[Isa] = &[];
/// The levels with the Winograd forms whose alternative for a stride-2 3x3 conv is the
/// GEMM (no direct kernel): AVX2, and aarch64's portable level.
#[cfg(target_arch = "x86_64")]
const WINOGRAD_OVER_GEMM: &[Isa] = AVX2;
#[cfg(not(target_arch = "x86_64"))]
const WINOGRAD_OVER_GEMM: &[Isa] = WINOGRAD;
const EVERY: &[Isa] = &Isa::ALL;

/// The convolution table, in order of preference.
type ConvRow = Row<ConvShape, ConvAlgorithm>;
type ConvTransposeRow = Row<ConvTransposeShape, ConvTransposeAlgorithm>;

const CONV: &[ConvRow] = &[
    Row {
        algorithm: ConvAlgorithm::WinogradS2,
        levels: AVX512,
        shape: |s| s.dense() && s.is(3, 2, 1) && s.cin >= WINOGRAD_S2_MIN_CIN,
        size: |s, h, w| super::winograd::s2::takes(h, w, s.cin),
    },
    Row {
        // At AVX2 (and on aarch64) every stride-2 3x3 conv the layouts fit, the stems and
        // the narrow images too: the alternative there is the GEMM, not a direct kernel.
        algorithm: ConvAlgorithm::WinogradS2,
        levels: WINOGRAD_OVER_GEMM,
        shape: |s| s.dense() && s.is(3, 2, 1),
        size: |_, h, w| super::winograd::s2::fits(h, w),
    },
    Row {
        algorithm: ConvAlgorithm::WinogradF4,
        levels: WINOGRAD,
        shape: |s| s.dense() && s.is(3, 1, 1) && s.cin >= WINOGRAD_MIN_CIN,
        size: |s, h, w| super::winograd::f4::takes(h, w, s.cin),
    },
    Row {
        algorithm: ConvAlgorithm::WinogradF2,
        levels: WINOGRAD,
        shape: |s| s.dense() && s.is(3, 1, 1) && s.cin >= WINOGRAD_MIN_CIN,
        size: |_, h, w| f2_takes(h, w),
    },
    Row {
        algorithm: ConvAlgorithm::DirectAvx512,
        levels: AVX512,
        shape: |s| s.dense() && (s.is(3, 1, 1) || s.is(3, 2, 1) || s.is(1, 2, 0)),
        size: |_, _, w| w >= DIRECT_AVX512_MIN_WIDTH,
    },
    Row {
        algorithm: ConvAlgorithm::DirectAvx2,
        levels: AVX2,
        shape: |s| s.dense() && s.is(3, 1, 1),
        size: |_, _, _| true,
    },
    Row {
        algorithm: ConvAlgorithm::Depthwise,
        levels: EVERY,
        shape: ConvShape::depthwise,
        size: |_, _, _| true,
    },
    Row {
        algorithm: ConvAlgorithm::Pointwise,
        levels: EVERY,
        shape: |s| s.is(1, 1, 0),
        size: |_, _, _| true,
    },
    Row {
        algorithm: ConvAlgorithm::Im2col,
        levels: EVERY,
        shape: |_| true,
        size: |_, _, _| true,
    },
];

/// The transposed-convolution table, in order of preference.
const CONV_TRANSPOSE: &[ConvTransposeRow] = &[
    Row {
        algorithm: ConvTransposeAlgorithm::SubpixelWinograd,
        levels: WINOGRAD,
        shape: |s| {
            s.subpixel()
                && s.cin >= SUBPIXEL_WINOGRAD_MIN_CIN
                && s.cout >= SUBPIXEL_WINOGRAD_MIN_COUT
        },
        size: |_, h, w| f2_takes(h, w),
    },
    Row {
        algorithm: ConvTransposeAlgorithm::SubpixelDirectAvx512,
        levels: AVX512,
        shape: ConvTransposeShape::subpixel,
        size: |_, _, _| true,
    },
    Row {
        algorithm: ConvTransposeAlgorithm::SubpixelDirectAvx2,
        levels: AVX2,
        shape: ConvTransposeShape::subpixel,
        size: |_, _, _| true,
    },
    Row {
        algorithm: ConvTransposeAlgorithm::SubpixelGemm,
        levels: EVERY,
        shape: ConvTransposeShape::subpixel,
        size: |_, _, _| true,
    },
    Row {
        algorithm: ConvTransposeAlgorithm::Col2im,
        levels: EVERY,
        shape: |_| true,
        size: |_, _, _| true,
    },
];

/// The algorithms of the convolution table that apply to `shape` at `isa`, for some input
/// size, in order of preference: what the layer packs its weights for.
pub fn conv_rows(shape: &ConvShape, isa: Isa) -> impl Iterator<Item = ConvAlgorithm> + '_ {
    conv_table(shape, isa).map(|r| r.algorithm)
}

/// The rows of the convolution table that apply to `shape` at `isa`, in order.
fn conv_table(shape: &ConvShape, isa: Isa) -> impl Iterator<Item = &'static ConvRow> + '_ {
    CONV.iter()
        .filter(move |r| r.levels.contains(&isa) && (r.shape)(shape))
        .filter(|r| !(shape.same_bits_at_every_size && r.algorithm.is_winograd()))
}

/// The algorithm a convolution of `shape` runs on an `h x w` input at `isa`.
pub fn conv(shape: &ConvShape, h: usize, w: usize, isa: Isa) -> ConvAlgorithm {
    conv_table(shape, isa)
        .find(|r| (r.size)(shape, h, w))
        .map(|r| r.algorithm)
        .expect("the last row, im2col, takes every shape and size")
}

/// The algorithms of the transposed-convolution table that apply to `shape` at `isa`.
pub fn conv_transpose_rows(
    shape: &ConvTransposeShape,
    isa: Isa,
) -> impl Iterator<Item = ConvTransposeAlgorithm> + '_ {
    conv_transpose_table(shape, isa).map(|r| r.algorithm)
}

/// The rows of the transposed-convolution table that apply to `shape` at `isa`, in order.
fn conv_transpose_table(
    shape: &ConvTransposeShape,
    isa: Isa,
) -> impl Iterator<Item = &'static ConvTransposeRow> + '_ {
    CONV_TRANSPOSE
        .iter()
        .filter(move |r| r.levels.contains(&isa) && (r.shape)(shape))
}

/// The algorithm a transposed convolution of `shape` runs on an `h x w` input at `isa`.
pub fn conv_transpose(
    shape: &ConvTransposeShape,
    h: usize,
    w: usize,
    isa: Isa,
) -> ConvTransposeAlgorithm {
    conv_transpose_table(shape, isa)
        .find(|r| (r.size)(shape, h, w))
        .map(|r| r.algorithm)
        .expect("the last row, col2im, takes every shape and size")
}

/// Whether `algorithm` on a `w`-wide input can take Eq. 16's running max over images as it
/// makes its outputs ([`super::conv::Conv2d::forward_relu_max_onto`]): the stride-1 Winograd
/// forms at one tile row a register. Elsewhere the maps are made, then maxed.
pub fn takes_running_max(algorithm: ConvAlgorithm, w: usize) -> bool {
    match algorithm {
        ConvAlgorithm::WinogradF2 => !super::winograd::shared::is_narrow(w),
        ConvAlgorithm::WinogradF4 => super::winograd::shared::stacked(w) == 1,
        _ => false,
    }
}

/// How a BasicBlock's first conv and its 1x1 shortcut (same input, same stride) run
/// together ([`super::conv::Conv2d::forward_with_shortcut`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShortcutFusion {
    /// In the stride-2 Winograd pass: the shortcut's inputs are components of the 2x2
    /// tiles' input transform.
    Winograd,
    /// In the direct AVX-512 kernel's tasks, from the same packed input rows.
    Direct,
    /// Each on its own.
    Apart,
}

/// Whether a layer of `shape` packs its weights, at `isa`, for the stride-2 Winograd form to
/// compute it as a BasicBlock's shortcut ([`ShortcutFusion::Winograd`]): a dense 1x1,
/// stride-2 conv at a level with the form.
pub fn packs_winograd_shortcut(shape: &ConvShape, isa: Isa) -> bool {
    shape.dense() && shape.is(1, 2, 0) && WINOGRAD.contains(&isa)
}

/// [`ShortcutFusion`] for a conv of `conv` and a shortcut of `shortcut` on `h x w` at `isa`.
pub fn shortcut_fusion(
    conv: &ConvShape,
    shortcut: &ConvShape,
    h: usize,
    w: usize,
    isa: Isa,
) -> ShortcutFusion {
    let paired = shortcut.cin == conv.cin
        && shortcut.stride == conv.stride
        && shortcut.is(1, 2, 0)
        && shortcut.dense()
        && conv.kernel == 3;
    let (a, b) = (self::conv(conv, h, w, isa), self::conv(shortcut, h, w, isa));
    match (paired, a, b) {
        (true, ConvAlgorithm::WinogradS2, _) if packs_winograd_shortcut(shortcut, isa) => {
            ShortcutFusion::Winograd
        }
        (true, ConvAlgorithm::DirectAvx512, ConvAlgorithm::DirectAvx512) => ShortcutFusion::Direct,
        _ => ShortcutFusion::Apart,
    }
}

/// The packing a layer built at construction for the plan's `algorithm` (it packs for every
/// row its shape reaches, so the packing is there whenever the plan gives the algorithm).
pub(crate) fn packing<'a, T, A: fmt::Display>(
    packing: &'a Option<T>,
    layer: &str,
    algorithm: A,
) -> &'a T {
    packing
        .as_ref()
        .unwrap_or_else(|| panic!("{layer}: no packing for {algorithm}, which the plan gave"))
}

/// One line of a network's plan: a layer, its input, and the algorithm it runs there.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LayerPlan {
    /// The layer's `state_dict` prefix.
    pub layer: String,
    /// `Conv(k, s, p) cin -> cout`, `ConvT(...)` or `Linear in -> out`.
    pub shape: String,
    /// The input's height and width (a linear layer's: 1 and its input features).
    pub input: (usize, usize),
    pub algorithm: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape(cin: usize, cout: usize, kernel: usize, stride: usize, padding: usize) -> ConvShape {
        ConvShape {
            cin,
            cout,
            kernel,
            stride,
            padding,
            groups: 1,
            same_bits_at_every_size: false,
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_portable_level_has_only_the_portable_rows() {
        use ConvAlgorithm::*;
        let p = Isa::Portable;
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 64, 64, p), Im2col);
        assert_eq!(conv(&shape(16, 16, 1, 1, 0), 64, 64, p), Pointwise);
        let mut dw = shape(8, 8, 3, 1, 1);
        dw.groups = 8;
        assert_eq!(conv(&dw, 64, 64, p), Depthwise);
        let t = ConvTransposeShape {
            cin: 16,
            cout: 16,
            kernel: 4,
            stride: 2,
            padding: 1,
        };
        assert_eq!(
            conv_transpose(&t, 8, 8, p),
            ConvTransposeAlgorithm::SubpixelGemm
        );
        let t3 = ConvTransposeShape { kernel: 3, ..t };
        assert_eq!(conv_transpose(&t3, 8, 8, p), ConvTransposeAlgorithm::Col2im);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_rows_follow_the_sizes_each_form_takes() {
        use ConvAlgorithm::*;
        let a = Isa::Avx512;
        // F(4x4, 3x3) from 64 wide, F(2x2, 3x3) on 32 (16 channels) and on the narrow 16 and
        // 8, the direct kernel on odd sizes, the GEMM below 16 columns.
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 64, 64, a), WinogradF4);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 32, 32, a), WinogradF4);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 16, 16, a), WinogradF2);
        assert_eq!(conv(&shape(64, 64, 3, 1, 1), 16, 16, a), WinogradF4);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 8, 8, a), WinogradF2);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 33, 33, a), DirectAvx512);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 4, 4, a), Im2col);
        assert_eq!(conv(&shape(4, 16, 3, 1, 1), 64, 64, a), DirectAvx512);
        assert_eq!(conv(&shape(16, 32, 3, 2, 1), 64, 64, a), WinogradS2);
        assert_eq!(conv(&shape(8, 16, 3, 2, 1), 64, 64, a), DirectAvx512);
        assert_eq!(conv(&shape(16, 32, 1, 2, 0), 64, 64, a), DirectAvx512);
        let mut fixed = shape(16, 16, 3, 1, 1);
        fixed.same_bits_at_every_size = true;
        assert_eq!(conv(&fixed, 64, 64, a), DirectAvx512);
        assert!(conv_rows(&fixed, a).all(|r| !r.is_winograd()));
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_rows_take_the_3x3_and_sub_pixel_layers() {
        use ConvAlgorithm::*;
        let a = Isa::Avx2;
        // The Winograd forms where they take the image (the same rows as at AVX-512, and the
        // stride-2 form on every image its layouts fit), the direct kernel on the other 3x3
        // stride-1 convs, the GEMM for the other stride-2 ones.
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 64, 64, a), WinogradF4);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 16, 16, a), WinogradF2);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 5, 3, a), DirectAvx2);
        assert_eq!(conv(&shape(4, 16, 3, 1, 1), 64, 64, a), DirectAvx2);
        assert_eq!(conv(&shape(16, 32, 3, 2, 1), 64, 64, a), WinogradS2);
        assert_eq!(conv(&shape(8, 16, 3, 2, 1), 64, 64, a), WinogradS2);
        assert_eq!(conv(&shape(8, 16, 3, 2, 1), 16, 16, a), WinogradS2);
        assert_eq!(conv(&shape(8, 16, 3, 2, 1), 8, 8, a), Im2col);
        let mut fixed = shape(16, 16, 3, 1, 1);
        fixed.same_bits_at_every_size = true;
        assert_eq!(conv(&fixed, 64, 64, a), DirectAvx2);
        let t = |cin| ConvTransposeShape {
            cin,
            cout: 16,
            kernel: 4,
            stride: 2,
            padding: 1,
        };
        assert_eq!(
            conv_transpose(&t(16), 8, 8, a),
            ConvTransposeAlgorithm::SubpixelWinograd
        );
        assert_eq!(
            conv_transpose(&t(8), 8, 8, a),
            ConvTransposeAlgorithm::SubpixelDirectAvx2
        );
    }

    #[test]
    fn every_planned_algorithm_is_one_the_layer_packs_for() {
        for isa in Isa::ALL {
            for &(k, s, p) in &[(3, 1, 1), (3, 2, 1), (1, 2, 0), (1, 1, 0), (5, 1, 2)] {
                for cin in [1, 8, 16, 64] {
                    let sh = shape(cin, 16, k, s, p);
                    let rows: Vec<_> = conv_rows(&sh, isa).collect();
                    for (h, w) in [(4, 4), (8, 8), (16, 16), (32, 32), (33, 31), (64, 64)] {
                        assert!(rows.contains(&conv(&sh, h, w, isa)), "{sh:?} {h}x{w} {isa}");
                    }
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_shortcut_fuses_where_both_layers_run_the_same_pass() {
        let a = Isa::Avx512;
        let (c, sc) = (shape(16, 32, 3, 2, 1), shape(16, 32, 1, 2, 0));
        assert_eq!(
            shortcut_fusion(&c, &sc, 64, 64, a),
            ShortcutFusion::Winograd
        );
        let (c8, sc8) = (shape(8, 16, 3, 2, 1), shape(8, 16, 1, 2, 0));
        assert_eq!(
            shortcut_fusion(&c8, &sc8, 64, 64, a),
            ShortcutFusion::Direct
        );
        // At AVX2 the stride-2 form computes the shortcut too, on every image it fits; the
        // portable level runs each on its own.
        for size in [64, 32, 16] {
            assert_eq!(
                shortcut_fusion(&c, &sc, size, size, Isa::Avx2),
                ShortcutFusion::Winograd
            );
        }
        assert_eq!(
            shortcut_fusion(&c, &sc, 8, 8, Isa::Avx2),
            ShortcutFusion::Apart
        );
        assert_eq!(
            shortcut_fusion(&c, &sc, 64, 64, Isa::Portable),
            ShortcutFusion::Apart
        );
        assert_eq!(shortcut_fusion(&c, &sc, 8, 8, a), ShortcutFusion::Apart);
    }

    /// On aarch64 the portable level (NEON in its baseline) has the Winograd rows, as AVX2
    /// has them (the stride-2 form on every image its layouts fit, the shortcut with it),
    /// and the GEMM rows where no form takes the layer.
    #[cfg(target_arch = "aarch64")]
    #[test]
    fn the_aarch64_portable_level_has_the_winograd_rows() {
        use ConvAlgorithm::*;
        let p = Isa::Portable;
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 64, 64, p), WinogradF4);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 32, 32, p), WinogradF4);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 16, 16, p), WinogradF2);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 8, 8, p), WinogradF2);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 33, 33, p), Im2col);
        assert_eq!(conv(&shape(16, 16, 3, 1, 1), 4, 4, p), Im2col);
        assert_eq!(conv(&shape(4, 16, 3, 1, 1), 64, 64, p), Im2col);
        assert_eq!(conv(&shape(16, 32, 3, 2, 1), 64, 64, p), WinogradS2);
        assert_eq!(conv(&shape(8, 16, 3, 2, 1), 16, 16, p), WinogradS2);
        assert_eq!(conv(&shape(8, 16, 3, 2, 1), 8, 8, p), Im2col);
        assert_eq!(conv(&shape(16, 16, 1, 1, 0), 64, 64, p), Pointwise);
        let mut fixed = shape(16, 16, 3, 1, 1);
        fixed.same_bits_at_every_size = true;
        assert_eq!(conv(&fixed, 64, 64, p), Im2col);
        assert!(conv_rows(&fixed, p).all(|r| !r.is_winograd()));
        let t = |cin| ConvTransposeShape {
            cin,
            cout: 16,
            kernel: 4,
            stride: 2,
            padding: 1,
        };
        assert_eq!(
            conv_transpose(&t(16), 8, 8, p),
            ConvTransposeAlgorithm::SubpixelWinograd
        );
        assert_eq!(
            conv_transpose(&t(8), 8, 8, p),
            ConvTransposeAlgorithm::SubpixelGemm
        );
        let (c, sc) = (shape(16, 32, 3, 2, 1), shape(16, 32, 1, 2, 0));
        assert_eq!(
            shortcut_fusion(&c, &sc, 64, 64, p),
            ShortcutFusion::Winograd
        );
        assert_eq!(shortcut_fusion(&c, &sc, 8, 8, p), ShortcutFusion::Apart);
        assert!(takes_running_max(WinogradF2, 64) && !takes_running_max(WinogradF2, 16));
    }
}
