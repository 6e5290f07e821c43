//! 2-D convolution with PyTorch `Conv2d` semantics: NCHW input `[N, Cin, H, W]`, weight
//! `[Cout, Cin/groups, kh, kw]`, optional bias `[Cout]`, square stride and zero padding,
//! output `[N, Cout, (H + 2p - kh)/s + 1, (W + 2p - kw)/s + 1]`.
//!
//! The algorithm for each input size comes from the kernel plan ([`super::plan::conv`]);
//! the layer packs its weights at construction for every algorithm the plan can give its
//! shape at the level the kernels run at, and each algorithm is a plain method here:
//! the Winograd forms ([`super::winograd`]), the direct AVX-512 and AVX2 kernels, the
//! depthwise kernel, the 1x1 GEMM straight on the input, and im2col of a pixel tile with one
//! GEMM per group.
//!
//! Tiles have a fixed width derived from the layer's shape alone, so the result does not
//! depend on the number of threads.

use std::convert::Infallible;
use std::mem::MaybeUninit;

use ndarray::{Array1, Array4, ArrayView4};
use rayon::prelude::*;

use super::gemm::sgemm_raw;
use super::plan::{ConvAlgorithm, ConvShape, ShortcutFusion};
use super::{layer_input, valid_range, Isa, SharedMut};
use crate::error::{Error, Result};

/// Target size, in floats, of one im2col tile (about 512 KiB, inside L2).
const IM2COL_TILE_FLOATS: usize = 1 << 17;

/// A 2-D convolution with its weights packed once.
#[derive(Debug, Clone)]
pub struct Conv2d {
    name: String,
    /// `[groups][Cout/groups][Cin/groups * kh * kw]`, row-major: the GEMM's left operand.
    weight: Vec<f32>,
    bias: Option<Vec<f32>>,
    cin: usize,
    cout: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    padding: usize,
    groups: usize,
    /// The shape the plan is looked up with.
    shape: ConvShape,
    /// The level the kernels run at ([`super::isa::level`]), when the layer was built.
    level: Isa,
    /// The weights packed for each algorithm of [`super::plan::conv_rows`] that needs its
    /// own packing.
    packed: Packings,
}

/// A convolution's weights in the layout of each algorithm that has one (the GEMM paths use
/// `Conv2d::weight` as it is).
#[derive(Debug, Clone, Default)]
struct Packings {
    /// [`ConvAlgorithm::DirectAvx512`]: [`super::direct::pack_conv`].
    direct: Option<Vec<f32>>,
    /// [`ConvAlgorithm::WinogradF2`]: [`super::winograd::f2::pack_winograd`].
    winograd_f2: Option<Vec<f32>>,
    /// [`ConvAlgorithm::WinogradF4`]: [`super::winograd::f4::pack`].
    winograd_f4: Option<Vec<f32>>,
    /// [`ConvAlgorithm::WinogradS2`]: [`super::winograd::s2::pack`].
    winograd_s2: Option<Vec<f32>>,
    /// A 1x1 stride-2 layer's weights for the shortcut of the stride-2 Winograd pass
    /// ([`super::winograd::Shortcut`]), when the level has that pass.
    winograd_s2_shortcut: Option<Vec<f32>>,
    /// [`ConvAlgorithm::DirectAvx2`]: `direct_avx2::pack`.
    direct_avx2: Option<Vec<f32>>,
}

impl Conv2d {
    /// The same layer without the Winograd forms (whose arithmetic differs from the direct
    /// kernels'), for a caller that needs the same bits at every input size: the masking
    /// network's convs, run on crops and on whole maps.
    pub fn without_winograd(mut self) -> Self {
        self.shape.same_bits_at_every_size = true;
        self.packed.winograd_f2 = None;
        self.packed.winograd_f4 = None;
        self.packed.winograd_s2 = None;
        self.packed.winograd_s2_shortcut = None;
        self
    }

    /// Builds the layer; `name` (e.g. the PyTorch `state_dict` prefix) appears in every error.
    pub fn new(
        name: &str,
        weight: Array4<f32>,
        bias: Option<Array1<f32>>,
        stride: usize,
        padding: usize,
        groups: usize,
    ) -> Result<Self> {
        let (cout, cin_g, kh, kw) = weight.dim();
        if groups == 0 {
            return Err(Error::invalid(name, "groups must be at least 1"));
        }
        if stride == 0 {
            return Err(Error::invalid(name, "stride must be at least 1"));
        }
        if cout == 0 || cin_g == 0 || kh == 0 || kw == 0 {
            return Err(Error::invalid(
                format!("{name}.weight"),
                format!("empty weight of shape {:?}", weight.shape()),
            ));
        }
        if cout % groups != 0 {
            return Err(Error::invalid(
                format!("{name}.weight"),
                format!("{cout} output channels are not divisible by groups = {groups}"),
            ));
        }
        if let Some(b) = &bias {
            if b.len() != cout {
                return Err(Error::shape(format!("{name}.bias"), &[cout], b.shape()));
            }
        }
        let cin = cin_g * groups;
        let shape = ConvShape {
            cin,
            cout,
            kernel: if kh == kw { kh } else { 0 },
            stride,
            padding,
            groups,
            same_bits_at_every_size: false,
        };
        let level = super::isa::level();
        let weight: Vec<f32> = weight.as_standard_layout().iter().copied().collect();
        let mut packed = Packings::default();
        for algorithm in super::plan::conv_rows(&shape, level) {
            let w = &weight;
            match algorithm {
                ConvAlgorithm::DirectAvx512 => {
                    packed.direct = Some(super::direct::pack_conv(w, cout, cin, kh));
                }
                ConvAlgorithm::WinogradF2 => {
                    packed.winograd_f2 = Some(super::winograd::f2::pack_winograd(w, cout, cin))
                }
                ConvAlgorithm::WinogradF4 => {
                    packed.winograd_f4 = Some(super::winograd::f4::pack(w, cout, cin))
                }
                ConvAlgorithm::WinogradS2 => {
                    packed.winograd_s2 = Some(super::winograd::s2::pack(w, cout, cin))
                }
                #[cfg(target_arch = "x86_64")]
                ConvAlgorithm::DirectAvx2 => {
                    packed.direct_avx2 = Some(super::direct_avx2::pack(w, cout, cin))
                }
                _ => {}
            }
        }
        if super::plan::packs_winograd_shortcut(&shape, level) {
            packed.winograd_s2_shortcut =
                Some(super::winograd::s2::pack_shortcut(&weight, cout, cin));
        }
        Ok(Conv2d {
            name: name.to_string(),
            weight,
            bias: bias.map(|b| b.to_vec()),
            cin,
            cout,
            kh,
            kw,
            stride,
            padding,
            groups,
            shape,
            level,
            packed,
        })
    }

    /// Input channels `Cin`.
    pub fn in_channels(&self) -> usize {
        self.cin
    }

    /// Output channels `Cout`.
    pub fn out_channels(&self) -> usize {
        self.cout
    }

    /// The layer's name (its `state_dict` prefix).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The shape the kernel plan is looked up with.
    pub fn shape(&self) -> &ConvShape {
        &self.shape
    }

    /// The algorithm the layer runs on an `h x w` input ([`super::plan::conv`]).
    pub fn algorithm(&self, h: usize, w: usize) -> ConvAlgorithm {
        super::plan::conv(&self.shape, h, w, self.level)
    }

    /// The layer's line of a network's kernel plan, for an `h x w` input.
    pub fn plan(&self, h: usize, w: usize) -> super::plan::LayerPlan {
        super::plan::LayerPlan {
            layer: self.name.clone(),
            shape: format!(
                "Conv({}x{}, {}, {}) {} -> {}{}",
                self.kh,
                self.kw,
                self.stride,
                self.padding,
                self.cin,
                self.cout,
                if self.groups > 1 {
                    format!(", groups {}", self.groups)
                } else {
                    String::new()
                }
            ),
            input: (h, w),
            algorithm: self.algorithm(h, w).name().to_string(),
        }
    }

    /// Output spatial size for an `h x w` input, or an error when the input is too small.
    pub fn output_size(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let (p, s) = (self.padding, self.stride);
        if h + 2 * p < self.kh || w + 2 * p < self.kw {
            return Err(Error::invalid(
                &self.name,
                format!(
                    "input {h}x{w} (padding {p}) is smaller than the {}x{} kernel",
                    self.kh, self.kw
                ),
            ));
        }
        Ok(((h + 2 * p - self.kh) / s + 1, (w + 2 * p - self.kw) / s + 1))
    }

    /// Floating-point operations (multiply-adds x 2) for one image of size `h x w`.
    pub fn flops(&self, h: usize, w: usize) -> u64 {
        let (ho, wo) = self.output_size(h, w).unwrap_or((0, 0));
        let per_output = (self.cin / self.groups * self.kh * self.kw) as u64;
        2 * per_output * (self.cout * ho * wo) as u64
    }

    /// Applies the convolution to `[N, Cin, H, W]`, giving `[N, Cout, Ho, Wo]`.
    pub fn forward(&self, input: ArrayView4<f32>) -> Result<Array4<f32>> {
        self.forward_with(input, false)
    }

    /// [`Self::forward`], followed by a ReLU when `relu` (fused into the store where the
    /// algorithm can).
    pub fn forward_with(&self, input: ArrayView4<f32>, relu: bool) -> Result<Array4<f32>> {
        crate::stage!(
            format!("conv {}", self.name),
            self.forward_layer(input, relu)
        )
    }

    /// [`Self::forward_with`] into `dst` (`N * Cout * Ho * Wo` floats, every one written):
    /// for a caller assembling a batch's array from passes. The Winograd forms write there
    /// directly; the others through their own array.
    pub fn forward_to(
        &self,
        input: ArrayView4<f32>,
        relu: bool,
        dst: &mut [MaybeUninit<f32>],
    ) -> Result<()> {
        // The body as a closure, so that its early returns pass through the stage's timing.
        let mut run = || -> Result<()> {
            let (n, _, h, w) = input.dim();
            let input = layer_input(&self.name, self.cin, &input)?;
            let (ho, wo) = self.output_size(h, w)?;
            if dst.len() != n * self.cout * ho * wo {
                return Err(Error::invalid(
                    &self.name,
                    format!(
                        "forward_to needs {} outputs, got {}",
                        n * self.cout * ho * wo,
                        dst.len()
                    ),
                ));
            }
            let x = self.contiguous(&input)?;
            let algorithm = self.algorithm(h, w);
            if algorithm.is_winograd() {
                let (ptr, len) = (dst.as_mut_ptr().cast::<f32>(), dst.len());
                let outputs = super::winograd::Destination::EachInto { dst: ptr, len };
                self.winograd(algorithm, x, n, h, w, relu, outputs, None);
                return Ok(());
            }
            let out = self.run(algorithm, x, n, h, w, relu);
            for (d, &v) in dst.iter_mut().zip(&out) {
                d.write(v);
            }
            Ok(())
        };
        crate::stage!(format!("conv {}", self.name), run())
    }

    /// `dst = max(dst, ReLU(conv(x_i)))` elementwise for the images `x_i` of `x` (`[n, Cin,
    /// h, w]`, contiguous) in turn, onto the caller's `dst` (`Cout * ho * wo` floats): Eq.
    /// 16's max over a target's pairs taken as each is made, continued from the values in
    /// `dst` (zeros at first). Where the plan's algorithm can ([`super::plan::takes_running_max`])
    /// the max is taken as the outputs are made, without the per-image maps; elsewhere the
    /// maps are made, then maxed ([`super::pool::running_max_into`]). The same bits either
    /// way, NaN propagating.
    pub fn forward_relu_max_onto(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        dst: &mut [f32],
    ) -> Result<()> {
        let mut run = || -> Result<()> {
            let image = self.cin * h * w;
            let (ho, wo) = self.output_size(h, w)?;
            if image == 0 || !x.len().is_multiple_of(image) || dst.len() != self.cout * ho * wo {
                return Err(Error::invalid(
                    &self.name,
                    format!(
                        "forward_relu_max_onto: {} inputs for images of {}x{}x{}, {} outputs for {}",
                        x.len(),
                        self.cin,
                        h,
                        w,
                        dst.len(),
                        self.cout * ho * wo
                    ),
                ));
            }
            let n = x.len() / image;
            let algorithm = self.algorithm(h, w);
            if super::plan::takes_running_max(algorithm, w) {
                let outputs = super::winograd::Destination::MaxOnto {
                    dst: dst.as_mut_ptr(),
                    len: dst.len(),
                };
                self.winograd(algorithm, x, n, h, w, true, outputs, None);
                return Ok(());
            }
            let maps = self.run(algorithm, x, n, h, w, true);
            for map in maps.chunks_exact(dst.len()) {
                super::pool::running_max_into(dst, map);
            }
            Ok(())
        };
        crate::stage!(format!("conv {}", self.name), run())
    }

    /// The input as one contiguous slice (`layer_input` gives standard layout).
    fn contiguous<'a>(
        &self,
        input: &'a ndarray::CowArray<'_, f32, ndarray::Ix4>,
    ) -> Result<&'a [f32]> {
        input
            .as_slice()
            .ok_or_else(|| Error::invalid(&self.name, "input is not contiguous"))
    }

    /// A packing the plan's algorithm needs: built at construction for every algorithm of
    /// [`super::plan::conv_rows`], so present whenever the plan gives that algorithm.
    fn packing<'a>(&self, packing: &'a Option<Vec<f32>>, algorithm: ConvAlgorithm) -> &'a [f32] {
        super::plan::packing(packing, &self.name, algorithm).as_slice()
    }

    /// The Winograd form `algorithm` on the `n` contiguous `[cin, h, w]` images `x`, with
    /// the BasicBlock's shortcut computed beside it where given (stride 2 only).
    #[allow(clippy::too_many_arguments)]
    fn winograd(
        &self,
        algorithm: ConvAlgorithm,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        relu: bool,
        outputs: super::winograd::Destination,
        shortcut: Option<super::winograd::Shortcut>,
    ) -> Vec<f32> {
        use super::winograd::Form;
        let (form, packed) = match algorithm {
            ConvAlgorithm::WinogradF2 => (Form::Conv3x3, &self.packed.winograd_f2),
            ConvAlgorithm::WinogradF4 => (Form::Conv3x3F4, &self.packed.winograd_f4),
            ConvAlgorithm::WinogradS2 => (Form::Conv3x3S2, &self.packed.winograd_s2),
            _ => unreachable!("{algorithm} is not a Winograd form"),
        };
        let packed = self.packing(packed, algorithm);
        // SAFETY: the Winograd rows of the plan are AVX2 and AVX-512 rows on x86-64 and
        // portable (NEON) rows on aarch64, run at the kernels' level (which the CPU has: it
        // never exceeds the CPU's); `packed` is the packing of `form` for this layer's `cin`
        // and `cout`, and the plan gave `form` for this `h x w`, a size it takes; `x` is `n`
        // contiguous `[cin, h, w]` images.
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        unsafe {
            super::winograd::forward(
                super::isa::level(),
                form,
                packed,
                self.bias.as_deref(),
                x,
                n,
                self.cin,
                self.cout,
                h,
                w,
                relu,
                outputs,
                shortcut,
            )
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        {
            let _ = (form, packed, x, n, h, w, relu, outputs, shortcut);
            unreachable!("the Winograd forms are x86-64 and aarch64 rows of the plan")
        }
    }

    fn forward_layer(&self, input: ArrayView4<f32>, relu: bool) -> Result<Array4<f32>> {
        let (n, _, h, w) = input.dim();
        let input = layer_input(&self.name, self.cin, &input)?;
        let (ho, wo) = self.output_size(h, w)?;
        let x = self.contiguous(&input)?;
        let out = self.run(self.algorithm(h, w), x, n, h, w, relu);
        Array4::from_shape_vec((n, self.cout, ho, wo), out)
            .map_err(|e| Error::invalid(&self.name, e.to_string()))
    }

    /// `algorithm` on the `n` contiguous `[cin, h, w]` images `x`: `[n, cout, ho, wo]`, with a
    /// ReLU when `relu`.
    fn run(
        &self,
        algorithm: ConvAlgorithm,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        relu: bool,
    ) -> Vec<f32> {
        let (ho, wo) = self
            .output_size(h, w)
            .expect("the caller checked the input size");
        match algorithm {
            a if a.is_winograd() => self.winograd(
                a,
                x,
                n,
                h,
                w,
                relu,
                super::winograd::Destination::Each,
                None,
            ),
            #[cfg(target_arch = "x86_64")]
            ConvAlgorithm::DirectAvx512 => {
                let packed = self.packing(&self.packed.direct, algorithm);
                self.forward_direct(packed, x, n, h, w, relu)
            }
            #[cfg(target_arch = "x86_64")]
            ConvAlgorithm::DirectAvx2 => {
                let packed = self.packing(&self.packed.direct_avx2, algorithm);
                let mut out = vec![0.0f32; n * self.cout * ho * wo];
                // SAFETY: the plan gives `DirectAvx2` only at the AVX2 level (AVX2 and FMA
                // present), for 3x3, stride 1, padding 1, one group (the size kept), and
                // `packed` is its packing for this layer's `cout` and `cin`; `x` holds `n`
                // `[cin, h, w]` images and `out` their `[cout, h, w]` outputs.
                unsafe {
                    super::direct_avx2::conv3x3(
                        packed,
                        self.bias.as_deref(),
                        x,
                        n,
                        self.cin,
                        self.cout,
                        h,
                        w,
                        &mut out,
                    )
                };
                if relu {
                    super::activation::relu(&mut out);
                }
                out
            }
            ConvAlgorithm::Depthwise | ConvAlgorithm::Pointwise | ConvAlgorithm::Im2col => {
                let mut out = vec![0.0f32; n * self.cout * ho * wo];
                if !out.is_empty() {
                    if algorithm == ConvAlgorithm::Depthwise {
                        self.forward_depthwise(x, h, w, &mut out, ho, wo);
                    } else {
                        let pointwise = algorithm == ConvAlgorithm::Pointwise;
                        self.forward_gemm(x, n, h, w, &mut out, ho, wo, pointwise);
                    }
                }
                if relu {
                    super::activation::relu(&mut out);
                }
                out
            }
            #[allow(unreachable_patterns)]
            _ => unreachable!("{algorithm}: an x86 row of the plan off x86"),
        }
    }

    /// The direct AVX-512 kernel (3x3, or 1x1 at stride 2): one task per (image, band of
    /// rows), every channel block.
    #[cfg(target_arch = "x86_64")]
    fn forward_direct(
        &self,
        packed: &[f32],
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        relu: bool,
    ) -> Vec<f32> {
        let g = self.plane(h, w);
        let len = n * self.cout * g.out_h() * g.out_w();
        // SAFETY: each task writes rows `rows` of image `img` for every channel block, so the
        // tasks together write all `n * cout * ho * wo` outputs, each exactly once; the CPU has
        // AVX-512F (checked when `packed` was built).
        unsafe {
            super::direct::run_bands(
                x,
                n,
                g,
                self.bias.as_deref(),
                self.cout,
                len,
                |img, rows, xs, row0, zero_rows, bias, dst| {
                    self.direct_rows(packed, g, img, rows, xs, row0, zero_rows, bias, dst, relu)
                },
            )
        }
    }

    /// The packed-rows geometry of the direct kernel on `h x w` inputs.
    #[cfg(target_arch = "x86_64")]
    fn plane(&self, h: usize, w: usize) -> super::direct::Plane {
        super::direct::Plane {
            cin: self.cin,
            h,
            w,
            stride: self.stride,
        }
    }

    /// Output rows `rows` of image `img`, every channel block, from the packed input rows
    /// `xs` (from input row `row0`; the taps reading the rows of `z` skipped) into the
    /// output buffer `dst` (`n` images).
    ///
    /// # Safety
    /// As for [`super::direct::conv3x3_rows`]: `packed` is this layer's direct packing,
    /// `bias` holds `cout` values, `dst` holds image `img`'s outputs.
    #[cfg(target_arch = "x86_64")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn direct_rows(
        &self,
        packed: &[f32],
        g: super::direct::Plane,
        img: usize,
        rows: std::ops::Range<usize>,
        xs: *const f32,
        row0: usize,
        z: super::direct::ZeroRows,
        bias: *const f32,
        dst: *mut f32,
        relu: bool,
    ) {
        use super::direct::{channel_blocks, conv3x3_rows, conv3x3_stacked, dispatch_block};
        let (cin, cout, k) = (self.cin, self.cout, self.kh);
        let (ho, wo) = (g.out_h(), g.out_w());
        for (start, cb) in channel_blocks(cout) {
            let wp = packed.as_ptr().add(start * cin * k * k);
            let b = bias.add(start);
            let o = dst.add((img * cout + start) * ho * wo);
            let r = rows.clone();
            // The kernel for the output width (two registers a row, stacked rows, one
            // register a row), for the kernel size `K` (3, or the 1x1 shortcut).
            macro_rules! by_width {
                ($k:tt) => {
                    match wo {
                        32.. => dispatch_block!(
                            cb,
                            conv3x3_rows::<_, 2, $k>(xs, row0, z, g, wp, b, o, r, relu)
                        ),
                        16 => dispatch_block!(
                            cb,
                            conv3x3_stacked::<_, 1, $k>(xs, row0, z, g, wp, b, o, r, relu)
                        ),
                        8 => dispatch_block!(
                            cb,
                            conv3x3_stacked::<_, 2, $k>(xs, row0, z, g, wp, b, o, r, relu)
                        ),
                        _ => dispatch_block!(
                            cb,
                            conv3x3_rows::<_, 1, $k>(xs, row0, z, g, wp, b, o, r, relu)
                        ),
                    }
                };
            }
            if k == 3 {
                by_width!(3)
            } else {
                by_width!(1)
            }
        }
    }

    /// How [`Self::forward_with_shortcut`] runs this conv and `shortcut` on an `h x w` input
    /// ([`super::plan::shortcut_fusion`]).
    pub fn shortcut_fusion(&self, shortcut: &Conv2d, h: usize, w: usize) -> ShortcutFusion {
        super::plan::shortcut_fusion(&self.shape, &shortcut.shape, h, w, self.level)
    }

    /// `(self(x)` (with a ReLU when `relu`)`, shortcut(x))` for the BasicBlock's conv1 and
    /// its 1x1 shortcut of the same stride on the same input, fused as the plan says
    /// ([`super::plan::shortcut_fusion`]): in the stride-2 Winograd pass (the shortcut's
    /// inputs are components of the tiles' input transform), in the direct kernel's tasks
    /// from the same packed input rows (the shortcut, a centre tap of the 3x3 window, costs
    /// only its multiply-adds), or each on its own. The same bits as the two forwards.
    pub fn forward_with_shortcut(
        &self,
        input: ArrayView4<f32>,
        relu: bool,
        shortcut: &Conv2d,
    ) -> Result<(Array4<f32>, Array4<f32>)> {
        let (n, _, h, w) = input.dim();
        let fusion = self.shortcut_fusion(shortcut, h, w);
        if fusion == ShortcutFusion::Apart {
            return Ok((self.forward_with(input, relu)?, shortcut.forward(input)?));
        }
        let run = || -> Result<(Array4<f32>, Array4<f32>)> {
            let input = layer_input(&self.name, self.cin, &input)?;
            let x = self.contiguous(&input)?;
            let (ho, wo) = self.output_size(h, w)?;
            let sc_len = n * shortcut.cout * ho * wo;
            let mut sc_out: Vec<f32> = Vec::with_capacity(sc_len);
            let sc_zeros = vec![0.0f32; shortcut.cout];
            let sc_bias = shortcut.bias.as_deref().unwrap_or(&sc_zeros);
            let out = match fusion {
                ShortcutFusion::Winograd => {
                    let algorithm = ConvAlgorithm::WinogradS2;
                    let sc = super::winograd::Shortcut {
                        packed: shortcut.packing(&shortcut.packed.winograd_s2_shortcut, algorithm),
                        bias: sc_bias,
                        cout: shortcut.cout,
                        dst: SharedMut(sc_out.as_mut_ptr()),
                    };
                    let outputs = super::winograd::Destination::Each;
                    self.winograd(algorithm, x, n, h, w, relu, outputs, Some(sc))
                }
                ShortcutFusion::Direct => {
                    self.forward_fused(x, relu, shortcut, &mut sc_out, sc_bias, n, h, w)
                }
                ShortcutFusion::Apart => unreachable!("handled above"),
            };
            // SAFETY: both fused passes write every one of the shortcut's outputs.
            unsafe { sc_out.set_len(sc_len) };
            Ok((
                Array4::from_shape_vec((n, self.cout, ho, wo), out)
                    .map_err(|e| Error::invalid(&self.name, e.to_string()))?,
                Array4::from_shape_vec((n, shortcut.cout, ho, wo), sc_out)
                    .map_err(|e| Error::invalid(&shortcut.name, e.to_string()))?,
            ))
        };
        crate::stage!(format!("conv {} + {}", self.name, shortcut.name), run())
    }

    /// [`ShortcutFusion::Direct`]: both layers on the direct AVX-512 kernel in the same
    /// tasks, the shortcut's outputs into `sc_out`'s capacity (every one written).
    #[allow(clippy::too_many_arguments)]
    fn forward_fused(
        &self,
        x: &[f32],
        relu: bool,
        shortcut: &Conv2d,
        sc_out: &mut Vec<f32>,
        sc_bias: &[f32],
        n: usize,
        h: usize,
        w: usize,
    ) -> Vec<f32> {
        #[cfg(target_arch = "x86_64")]
        {
            let algorithm = ConvAlgorithm::DirectAvx512;
            let packed = self.packing(&self.packed.direct, algorithm);
            let sc_packed = shortcut.packing(&shortcut.packed.direct, algorithm);
            let g = self.plane(h, w);
            let (ho, wo) = (g.out_h(), g.out_w());
            let sc_dst = SharedMut(sc_out.as_mut_ptr());
            // SAFETY: each task writes rows `rows` of image `img` of both layers for every
            // channel block, so the tasks together write all outputs of both, each once; the
            // plan gives the direct AVX-512 kernel only at that level; both layers read the
            // same packed rows (same input, stride and geometry: `shortcut_fusion` checked).
            unsafe {
                super::direct::run_bands(
                    x,
                    n,
                    g,
                    self.bias.as_deref(),
                    self.cout,
                    n * self.cout * ho * wo,
                    |img, rows, xs, row0, zero_rows, bias, dst| {
                        let r = rows.clone();
                        self.direct_rows(packed, g, img, r, xs, row0, zero_rows, bias, dst, relu);
                        shortcut.direct_rows(
                            sc_packed,
                            g,
                            img,
                            rows,
                            xs,
                            row0,
                            zero_rows,
                            sc_bias.as_ptr(),
                            sc_dst.get(),
                            false,
                        );
                    },
                )
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (x, relu, shortcut, sc_out, sc_bias, n, h, w);
            unreachable!("the direct AVX-512 kernel is an x86 row of the plan")
        }
    }

    /// Whether this is a depthwise convolution that keeps the image size (stride 1,
    /// `2 * padding + 1 == k`), the case [`Self::depthwise_planes_into`] takes.
    pub fn is_same_size_depthwise(&self) -> bool {
        self.cin / self.groups == 1
            && self.cout / self.groups == 1
            && self.stride == 1
            && self.kh == self.kw
            && 2 * self.padding + 1 == self.kh
    }

    /// The same-size depthwise pass of [`Self::forward`]: one task per output plane of
    /// `out`, its zero-padded input rows written by `fill` into a per-task scratch.
    fn same_size_depthwise_into(
        &self,
        h: usize,
        w: usize,
        out: &mut [MaybeUninit<f32>],
        fill: impl Fn(usize, usize, &mut [f32]) + Sync,
    ) {
        if out.is_empty() {
            return;
        }
        let fill = |plane, y, row: &mut [f32]| -> Result<(), Infallible> {
            fill(plane, y, row);
            Ok(())
        };
        out.par_chunks_mut(h * w)
            .enumerate()
            .for_each_init(Vec::new, |pad, (plane, dst)| {
                let Ok(()) = self.depthwise_plane(plane, h, w, pad, &fill, dst);
            });
    }

    /// A same-size depthwise convolution of the `Cin` planes of one image whose rows are not
    /// stored anywhere: `fill(channel, y, row)` writes row `y` of input plane `channel` into
    /// `row` (`w` floats) just before the plane is convolved, so a producer (Eq. 14's maps)
    /// and the convolution share one pass over memory. On the calling thread (for a caller
    /// that is one task of a parallel loop), into `out` (`Cin * h * w` floats, every one
    /// written), with `pad` as the padded-rows scratch; the bits of [`Self::forward`] on the
    /// stored input. The first error `fill` returns ends the pass and is returned.
    pub fn depthwise_planes_into(
        &self,
        h: usize,
        w: usize,
        out: &mut [MaybeUninit<f32>],
        pad: &mut Vec<f32>,
        fill: impl Fn(usize, usize, &mut [f32]) -> Result<()>,
    ) -> Result<()> {
        if !self.is_same_size_depthwise() || out.len() != self.cout * h * w {
            return Err(Error::invalid(
                &self.name,
                format!(
                    "depthwise_planes_into needs a same-size depthwise convolution and {} outputs, got {}",
                    self.cout * h * w,
                    out.len()
                ),
            ));
        }
        for (plane, dst) in out.chunks_mut(h * w).enumerate() {
            self.depthwise_plane(plane, h, w, pad, &fill, dst)?;
        }
        Ok(())
    }

    /// One plane of the same-size depthwise pass: its zero-padded input rows written by
    /// `fill` into `pad` (sized and its border zeroed here, whatever it held), then
    /// convolved into `dst`; `fill`'s first error ends it.
    fn depthwise_plane<E>(
        &self,
        plane: usize,
        h: usize,
        w: usize,
        pad: &mut Vec<f32>,
        fill: &impl Fn(usize, usize, &mut [f32]) -> Result<(), E>,
        dst: &mut [MaybeUninit<f32>],
    ) -> Result<(), E> {
        let (k, p) = (self.kh, self.padding);
        let (hp, wp) = (h + 2 * p, w + 2 * p);
        pad.resize(hp * wp, 0.0);
        // The border: `p` rows above and below, `p` columns either side (`fill` writes the
        // inner cells only).
        pad[..p * wp].fill(0.0);
        pad[(h + p) * wp..].fill(0.0);
        for y in p..h + p {
            let row = &mut pad[y * wp..(y + 1) * wp];
            if p == 1 {
                // Two stores, where `fill` would call memset twice a row.
                row[0] = 0.0;
                row[wp - 1] = 0.0;
            } else {
                row[..p].fill(0.0);
                row[p + w..].fill(0.0);
            }
        }
        for y in 0..h {
            fill(plane, y, &mut pad[(y + p) * wp + p..][..w])?;
        }
        let ch = plane % self.cout;
        let bias = self.bias.as_ref().map_or(0.0, |b| b[ch]);
        let wts = &self.weight[ch * k * k..(ch + 1) * k * k];
        convolve_plane(pad, wp, k, wts, bias, h, w, dst);
        Ok(())
    }

    /// One task per output plane: `out[n, c] = bias[c] + sum w[c, ky, kx] * x[n, c, shifted]`.
    fn forward_depthwise(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
        ho: usize,
        wo: usize,
    ) {
        if self.is_same_size_depthwise() {
            // SAFETY: `[f32]` and `[MaybeUninit<f32>]` have the same layout, and the pass
            // writes only initialised values.
            let out = unsafe { &mut *(out as *mut [f32] as *mut [MaybeUninit<f32>]) };
            self.same_size_depthwise_into(h, w, out, |plane, y, row| {
                row.copy_from_slice(&x[(plane * h + y) * w..][..w]);
            });
            return;
        }
        let (kh, kw, s) = (self.kh, self.kw, self.stride);
        let pad = self.padding as isize;
        out.par_chunks_mut(ho * wo)
            .enumerate()
            .for_each(|(plane, dst)| {
                super::wide(
                    #[inline(always)]
                    || {
                        let ch = plane % self.cout;
                        let src = &x[plane * h * w..(plane + 1) * h * w];
                        let wts = &self.weight[ch * kh * kw..(ch + 1) * kh * kw];
                        dst.fill(self.bias.as_ref().map_or(0.0, |b| b[ch]));
                        for ky in 0..kh {
                            let (oy_lo, oy_hi) = valid_range(ho, h, s, ky as isize - pad);
                            for kx in 0..kw {
                                let wt = wts[ky * kw + kx];
                                let off = kx as isize - pad;
                                let (ox_lo, ox_hi) = valid_range(wo, w, s, off);
                                for oy in oy_lo..oy_hi {
                                    let iy = (oy * s + ky) - self.padding;
                                    let row = &src[iy * w..(iy + 1) * w];
                                    let drow = &mut dst[oy * wo..(oy + 1) * wo];
                                    if s == 1 {
                                        let ix0 = (ox_lo as isize + off) as usize;
                                        let srow = &row[ix0..ix0 + (ox_hi - ox_lo)];
                                        for (d, v) in drow[ox_lo..ox_hi].iter_mut().zip(srow) {
                                            *d += wt * v;
                                        }
                                    } else {
                                        for (ox, d) in
                                            drow.iter_mut().enumerate().take(ox_hi).skip(ox_lo)
                                        {
                                            *d += wt * row[((ox * s) as isize + off) as usize];
                                        }
                                    }
                                }
                            }
                        }
                    },
                )
            });
    }

    /// One task per (image, pixel tile): im2col (skipped when `pointwise`, a 1x1 at stride 1),
    /// then a GEMM per group into the tile's columns of the output.
    #[allow(clippy::too_many_arguments)]
    fn forward_gemm(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        ho: usize,
        wo: usize,
        pointwise: bool,
    ) {
        let cin_g = self.cin / self.groups;
        let cout_g = self.cout / self.groups;
        let k = cin_g * self.kh * self.kw;
        let pixels = ho * wo;
        let tile = (IM2COL_TILE_FLOATS / k).clamp(128, 4096) / 32 * 32;
        let tile = tile.min(pixels);
        let tiles = pixels.div_ceil(tile);
        let dst = SharedMut(out.as_mut_ptr());
        (0..n * tiles).into_par_iter().for_each_init(
            || vec![0.0f32; if !pointwise { k * tile } else { 0 }],
            |cols, task| {
                super::wide(
                    #[inline(always)]
                    || {
                        let (img, t) = (task / tiles, task % tiles);
                        let p0 = t * tile;
                        let len = tile.min(pixels - p0);
                        let image = &x[img * self.cin * h * w..(img + 1) * self.cin * h * w];
                        for g in 0..self.groups {
                            let group_in = &image[g * cin_g * h * w..(g + 1) * cin_g * h * w];
                            let (b_ptr, b_rs) = if pointwise {
                                (group_in[p0..].as_ptr(), (h * w) as isize)
                            } else {
                                self.im2col(group_in, h, w, wo, p0, len, &mut cols[..k * len]);
                                (cols.as_ptr(), len as isize)
                            };
                            let c_off = (img * self.cout + g * cout_g) * pixels + p0;
                            // SAFETY: the tile `[img, g*cout_g.., p0..p0+len]` belongs to this task
                            // alone; `b` and the weights are read-only and inside their buffers.
                            unsafe {
                                let c_ptr = dst.get().add(c_off);
                                if let Some(bias) = &self.bias {
                                    for co in 0..cout_g {
                                        let row = std::slice::from_raw_parts_mut(
                                            c_ptr.add(co * pixels),
                                            len,
                                        );
                                        row.fill(bias[g * cout_g + co]);
                                    }
                                }
                                sgemm_raw(
                                    cout_g,
                                    len,
                                    k,
                                    self.weight[g * cout_g * k..].as_ptr(),
                                    k as isize,
                                    1,
                                    b_ptr,
                                    b_rs,
                                    1,
                                    c_ptr,
                                    pixels as isize,
                                    1,
                                    self.bias.is_some(),
                                );
                            }
                        }
                    },
                )
            },
        );
    }

    /// Columns `p0..p0+len` of the im2col matrix of one group, `cols[(ci, ky, kx), p]`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn im2col(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        wo: usize,
        p0: usize,
        len: usize,
        cols: &mut [f32],
    ) {
        let (kh, kw, s, pad) = (self.kh, self.kw, self.stride, self.padding);
        let cin_g = self.cin / self.groups;
        let oy_first = p0 / wo;
        let oy_last = (p0 + len - 1) / wo;
        for ci in 0..cin_g {
            let plane = &x[ci * h * w..(ci + 1) * h * w];
            for ky in 0..kh {
                for kx in 0..kw {
                    let row = &mut cols[((ci * kh + ky) * kw + kx) * len..][..len];
                    let off = kx as isize - pad as isize;
                    let (ox_lo, ox_hi) = valid_range(wo, w, s, off);
                    for oy in oy_first..=oy_last {
                        let seg_lo = if oy == oy_first { p0 % wo } else { 0 };
                        let seg_hi = if oy == oy_last {
                            (p0 + len - 1) % wo + 1
                        } else {
                            wo
                        };
                        let seg = &mut row[oy * wo + seg_lo - p0..oy * wo + seg_hi - p0];
                        let iy = (oy * s + ky) as isize - pad as isize;
                        if iy < 0 || iy >= h as isize {
                            seg.fill(0.0);
                            continue;
                        }
                        let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                        let lo = ox_lo.clamp(seg_lo, seg_hi);
                        let hi = ox_hi.clamp(lo, seg_hi);
                        seg[..lo - seg_lo].fill(0.0);
                        seg[hi - seg_lo..].fill(0.0);
                        let mid = &mut seg[lo - seg_lo..hi - seg_lo];
                        if s == 1 {
                            let ix0 = (lo as isize + off) as usize;
                            mid.copy_from_slice(&src[ix0..ix0 + (hi - lo)]);
                        } else {
                            for (i, d) in mid.iter_mut().enumerate() {
                                *d = src[(((lo + i) * s) as isize + off) as usize];
                            }
                        }
                    }
                }
            }
        }
    }
}

/// [`depthwise_plane`], on AVX-512 intrinsics for 3x3 kernels where the CPU has them (the
/// same products and sums in the same order, so the same bits).
#[allow(clippy::too_many_arguments)]
fn convolve_plane(
    pad: &[f32],
    wp: usize,
    k: usize,
    wts: &[f32],
    bias: f32,
    h: usize,
    w: usize,
    dst: &mut [MaybeUninit<f32>],
) {
    #[cfg(target_arch = "x86_64")]
    if k == 3 && super::has_avx512() && pad.len() >= (h + 2) * wp && wp == w + 2 {
        // SAFETY: the CPU has AVX-512F; `pad` holds the h + 2 padded rows read.
        unsafe { depthwise3_plane_avx512(pad, wp, wts, bias, h, w, dst) };
        return;
    }
    super::wide(
        #[inline(always)]
        || depthwise_plane(pad, wp, k, wts, bias, h, w, dst),
    );
}

/// [`depthwise_plane`] for `k = 3` on 16-lane registers, masked at the row's end; products
/// and sums unfused, as in the portable loop.
///
/// # Safety
/// AVX-512F must be available; `pad` must hold `h + 2` rows of `wp = w + 2` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn depthwise3_plane_avx512(
    pad: &[f32],
    wp: usize,
    wts: &[f32],
    bias: f32,
    h: usize,
    w: usize,
    dst: &mut [MaybeUninit<f32>],
) {
    use std::arch::x86_64::*;
    let taps: [__m512; 9] = std::array::from_fn(|i| _mm512_set1_ps(wts[i]));
    let b = _mm512_set1_ps(bias);
    for (y, drow) in dst.chunks_exact_mut(w).enumerate().take(h) {
        let rows = [0, 1, 2].map(|ky| pad.as_ptr().add((y + ky) * wp));
        let mut x0 = 0;
        while x0 < w {
            let mask = super::direct::lane_mask(0, (w - x0) as isize);
            let mut acc = b;
            for (ky, row) in rows.iter().enumerate() {
                for kx in 0..3 {
                    let x = _mm512_maskz_loadu_ps(mask, row.add(x0 + kx));
                    acc = _mm512_add_ps(acc, _mm512_mul_ps(taps[ky * 3 + kx], x));
                }
            }
            _mm512_mask_storeu_ps(drow.as_mut_ptr().add(x0).cast::<f32>(), mask, acc);
            x0 += DW_LANES;
        }
    }
}

/// Lanes of one accumulator block of [`depthwise_plane`] (one AVX-512 register).
const DW_LANES: usize = 16;

/// `dst[y, x] = bias + sum_{ky, kx} wts[ky, kx] * pad[y + ky, x + kx]` for one zero-padded
/// plane (`pad` rows of `wp` floats); taps added in `ky, kx` order, as the strided path does.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn depthwise_plane(
    pad: &[f32],
    wp: usize,
    k: usize,
    wts: &[f32],
    bias: f32,
    h: usize,
    w: usize,
    dst: &mut [MaybeUninit<f32>],
) {
    for (y, drow) in dst.chunks_exact_mut(w).enumerate().take(h) {
        let mut x0 = 0;
        while x0 + DW_LANES <= w {
            let mut acc = [bias; DW_LANES];
            for ky in 0..k {
                let src = &pad[(y + ky) * wp + x0..];
                for kx in 0..k {
                    let wt = wts[ky * k + kx];
                    let s = &src[kx..kx + DW_LANES];
                    for l in 0..DW_LANES {
                        acc[l] += wt * s[l];
                    }
                }
            }
            for (d, a) in drow[x0..x0 + DW_LANES].iter_mut().zip(acc) {
                d.write(a);
            }
            x0 += DW_LANES;
        }
        for (x, d) in drow.iter_mut().enumerate().skip(x0) {
            let mut acc = bias;
            for ky in 0..k {
                for kx in 0..k {
                    acc += wts[ky * k + kx] * pad[(y + ky) * wp + x + kx];
                }
            }
            d.write(acc);
        }
    }
}
