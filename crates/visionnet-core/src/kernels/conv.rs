//! 2-D convolution with PyTorch `Conv2d` semantics: NCHW input `[N, Cin, H, W]`, weight
//! `[Cout, Cin/groups, kh, kw]`, optional bias `[Cout]`, square stride and zero padding,
//! output `[N, Cout, (H + 2p - kh)/s + 1, (W + 2p - kw)/s + 1]`.
//!
//! Three paths, chosen once at construction:
//! - depthwise (`Cin/groups == Cout/groups == 1`): a direct kernel, one task per output plane;
//! - 1x1, stride 1, no padding: one GEMM per (image, pixel tile) straight on the input;
//! - otherwise: per (image, pixel tile) an im2col of the tile, then one GEMM per group.
//!
//! Tiles have a fixed width derived from the layer's shape alone, so the result does not
//! depend on the number of threads.

use std::mem::MaybeUninit;

use ndarray::{Array1, Array4, ArrayView4};
use rayon::prelude::*;

use super::gemm::sgemm_raw;
use super::{layer_input, valid_range, SharedMut};
use crate::error::{Error, Result};

/// Target size, in floats, of one im2col tile (about 512 KiB, inside L2).
const IM2COL_TILE_FLOATS: usize = 1 << 17;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Path {
    Depthwise,
    Pointwise,
    Im2col,
}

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
    path: Path,
    /// For 3x3 / stride 1 or 2 / padding 1, and 1x1 / stride 2 / padding 0 (the BasicBlock's
    /// shortcut), on an AVX-512 CPU: the weights packed for [`super::direct::conv3x3_rows`].
    direct: Option<Vec<f32>>,
    /// For the direct case at stride 1 with at least [`WINOGRAD_MIN_CIN`] input channels:
    /// the weights in the Winograd domain ([`super::winograd::pack_winograd`]).
    winograd: Option<Vec<f32>>,
    /// With `winograd`, the weights for F(4x4, 3x3) ([`super::winograd_f4::pack`]), used
    /// on the images that form takes.
    winograd_f4: Option<Vec<f32>>,
    /// For the direct 3x3 case at stride 2 with at least [`WINOGRAD_MIN_CIN`] input
    /// channels: the weights for [`super::winograd_s2`].
    winograd_s2: Option<Vec<f32>>,
    /// For the direct 1x1 case at stride 2 (the BasicBlock's shortcut): its weights for the
    /// shortcut of [`super::winograd::Shortcut`].
    winograd_s2_shortcut: Option<Vec<f32>>,
    /// For 3x3 / stride 1 / padding 1, one group, at the AVX2 level: the weights packed for
    /// [`super::direct_avx2`] (in place of im2col and the GEMM).
    direct_avx2: Option<Vec<f32>>,
}

/// Narrowest image the direct 3x3 kernel takes (below, half its lanes would idle and the
/// GEMM path is faster).
const DIRECT_MIN_WIDTH: usize = 16;

/// Fewest input channels for the Winograd path: with fewer, its transforms cost more than
/// the multiply-adds they save. At 8 (`C_p` of Eq. 16, 8 -> 8 at full resolution over every
/// pair) it is already faster than the direct kernel: stage profiler, `compact`, 50 agents,
/// one thread, `C_p` 13.5-14.4 ms against 16.8.
const WINOGRAD_MIN_CIN: usize = 8;

/// Fewest input channels for [`super::winograd_s2`]: the stems (8 or 12 channels) stay on
/// the direct kernel, which skips the zero rows of the OGMs and was as fast on the others.
const WINOGRAD_S2_MIN_CIN: usize = 16;

impl Conv2d {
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
        let cout_g = cout / groups;
        let path = if cin_g == 1 && cout_g == 1 {
            Path::Depthwise
        } else if kh == 1 && kw == 1 && stride == 1 && padding == 0 {
            Path::Pointwise
        } else {
            Path::Im2col
        };
        let weight: Vec<f32> = weight.as_standard_layout().iter().copied().collect();
        let direct = (groups == 1
            && ((kh == 3 && kw == 3 && (stride == 1 || stride == 2) && padding == 1)
                || (kh == 1 && kw == 1 && stride == 2 && padding == 0))
            && super::has_avx512_direct())
        .then(|| super::direct::pack_conv(&weight, cout, cin, kh));
        let winograd = (direct.is_some() && stride == 1 && cin >= WINOGRAD_MIN_CIN)
            .then(|| super::winograd::pack_winograd(&weight, cout, cin));
        let winograd_f4 = winograd
            .is_some()
            .then(|| super::winograd_f4::pack(&weight, cout, cin));
        let winograd_s2 =
            (direct.is_some() && stride == 2 && kh == 3 && cin >= WINOGRAD_S2_MIN_CIN)
                .then(|| super::winograd_s2::pack(&weight, cout, cin));
        let winograd_s2_shortcut = (direct.is_some() && stride == 2 && kh == 1)
            .then(|| super::winograd_s2::pack_shortcut(&weight, cout, cin));
        #[cfg(target_arch = "x86_64")]
        let direct_avx2 = (groups == 1
            && kh == 3
            && kw == 3
            && stride == 1
            && padding == 1
            && super::isa::level() == super::Isa::Avx2)
            .then(|| super::direct_avx2::pack(&weight, cout, cin));
        #[cfg(not(target_arch = "x86_64"))]
        let direct_avx2 = None;
        Ok(Conv2d {
            name: name.to_string(),
            weight,
            direct,
            winograd,
            winograd_f4,
            winograd_s2,
            winograd_s2_shortcut,
            direct_avx2,
            bias: bias.map(|b| b.to_vec()),
            cin,
            cout,
            kh,
            kw,
            stride,
            padding,
            groups,
            path,
        })
    }

    /// The same layer without its Winograd path, for callers that need the same arithmetic
    /// at every image size (the Winograd path takes only images 32 or more wide, or 8 or 16).
    pub fn without_winograd(mut self) -> Self {
        self.winograd = None;
        self.winograd_f4 = None;
        self.winograd_s2 = None;
        self.winograd_s2_shortcut = None;
        self
    }

    /// Input channels `Cin`.
    pub fn in_channels(&self) -> usize {
        self.cin
    }

    /// Output channels `Cout`.
    pub fn out_channels(&self) -> usize {
        self.cout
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

    /// [`Self::forward`], followed by a ReLU when `relu` (fused into the store on the direct
    /// path).
    pub fn forward_with(&self, input: ArrayView4<f32>, relu: bool) -> Result<Array4<f32>> {
        crate::stage!(
            format!("conv {}", self.name),
            self.forward_layer(input, relu)
        )
    }
    /// [`Self::forward_with`] into `dst` (`N * Cout * Ho * Wo` floats, every one written):
    /// for a caller assembling a batch's array from passes. The Winograd path writes there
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
            #[cfg(target_arch = "x86_64")]
            {
                let x = input
                    .as_slice()
                    .ok_or_else(|| Error::invalid(&self.name, "input is not contiguous"))?;
                let (ptr, len) = (dst.as_mut_ptr().cast::<f32>(), dst.len());
                let outputs = super::winograd::Outputs::EachInto { dst: ptr, len };
                if self.winograd(x, n, h, w, relu, outputs).is_some() {
                    return Ok(());
                }
            }
            let out = self.forward_layer(input.view(), relu)?;
            let out = out.as_slice().expect("a fresh array is contiguous");
            for (d, &v) in dst.iter_mut().zip(out) {
                d.write(v);
            }
            Ok(())
        };
        crate::stage!(format!("conv {}", self.name), run())
    }

    /// Eq. 16's `max_g ReLU(conv(x_i))` over the images `i` of each group `g`
    /// (`groups[i]`, `count` groups; a group without images gives zeros): the result of
    /// [`super::pool::max_over_agents`] on [`Self::forward_with`]`(input, true)`, to the
    /// bit. On the Winograd path with `groups` in order, the running max is taken as the
    /// outputs are made, without the per-image maps.
    pub fn forward_relu_max(
        &self,
        input: ArrayView4<f32>,
        groups: &[usize],
        count: usize,
    ) -> Result<Array4<f32>> {
        // The body as a closure, so that its early returns pass through the stage's timing.
        let run = || -> Result<Array4<f32>> {
            let input = layer_input(&self.name, self.cin, &input)?;
            #[cfg(target_arch = "x86_64")]
            {
                let (n, _, h, w) = input.dim();
                let x = input
                    .as_slice()
                    .ok_or_else(|| Error::invalid(&self.name, "input is not contiguous"))?;
                let outputs = super::winograd::Outputs::MaxInto { groups, count };
                if let Some(out) = self.winograd(x, n, h, w, true, outputs) {
                    let (ho, wo) = self.output_size(h, w)?;
                    return Array4::from_shape_vec((count, self.cout, ho, wo), out)
                        .map_err(|e| Error::invalid(&self.name, e.to_string()));
                }
            }
            let maps = self.forward_layer(input.view(), true)?;
            super::pool::max_over_agents(maps.view(), groups, count)
        };
        crate::stage!(format!("conv {}", self.name), run())
    }

    /// `dst = max(dst, ReLU(conv(x_i)))` elementwise for the images `x_i` of `x` (`[n, Cin,
    /// h, w]`, contiguous) in turn, onto the caller's `dst` (`Cout * ho * wo` floats): one
    /// group of [`Self::forward_relu_max`] continued from the values in `dst` (zeros at first),
    /// so that Eq. 16's max can take a target's pairs as each is made. The same bits as
    /// `forward_relu_max` over all the images at once (the Winograd path's running max, or
    /// [`super::pool::max_over_agents`]' select, NaN propagating).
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
            #[cfg(target_arch = "x86_64")]
            {
                let outputs = super::winograd::Outputs::MaxOnto {
                    dst: dst.as_mut_ptr(),
                    len: dst.len(),
                };
                if self.winograd(x, n, h, w, true, outputs).is_some() {
                    return Ok(());
                }
            }
            let input = ArrayView4::from_shape((n, self.cin, h, w), x)
                .map_err(|e| Error::invalid(&self.name, e.to_string()))?;
            let maps = self.forward_layer(input, true)?;
            let maps = maps.as_slice().expect("built in standard layout");
            for map in maps.chunks_exact(dst.len()) {
                super::pool::running_max_into(dst, map);
            }
            Ok(())
        };
        crate::stage!(format!("conv {}", self.name), run())
    }

    /// The Winograd path on the `n` contiguous `[cin, h, w]` images `x`, when the layer has
    /// it: `None` without it, or for a shape (or grouping) the path does not take.
    #[cfg(target_arch = "x86_64")]
    fn winograd(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        relu: bool,
        outputs: super::winograd::Outputs,
    ) -> Option<Vec<f32>> {
        self.winograd_with(x, n, h, w, relu, outputs, None)
    }

    /// [`Self::winograd`], with the BasicBlock's shortcut computed beside it where given
    /// (stride 2 only).
    #[cfg(target_arch = "x86_64")]
    #[allow(clippy::too_many_arguments)]
    fn winograd_with(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        relu: bool,
        outputs: super::winograd::Outputs,
        shortcut: Option<super::winograd::Shortcut>,
    ) -> Option<Vec<f32>> {
        use super::winograd::Form;
        let (form, packed) = if self.stride == 2 {
            (Form::Conv3x3S2, self.winograd_s2.as_ref()?)
        } else {
            match &self.winograd_f4 {
                Some(f4) if super::winograd_f4::takes(h, w, self.cin) => (Form::Conv3x3F4, f4),
                _ => (Form::Conv3x3, self.winograd.as_ref()?),
            }
        };
        // SAFETY: AVX-512F was checked when `packed` was built, for this layer's `cin` and
        // `cout`, in the packing of `form`; `x` is `n` contiguous `[cin, h, w]` images.
        unsafe {
            super::winograd::forward(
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
    }

    fn forward_layer(&self, input: ArrayView4<f32>, relu: bool) -> Result<Array4<f32>> {
        let (n, _, h, w) = input.dim();
        let input = layer_input(&self.name, self.cin, &input)?;
        let (ho, wo) = self.output_size(h, w)?;
        let x = input
            .as_slice()
            .ok_or_else(|| Error::invalid(&self.name, "input is not contiguous"))?;
        #[cfg(target_arch = "x86_64")]
        if let Some(out) = self.winograd(x, n, h, w, relu, super::winograd::Outputs::Each) {
            return Array4::from_shape_vec((n, self.cout, ho, wo), out)
                .map_err(|e| Error::invalid(&self.name, e.to_string()));
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(packed) = &self.direct {
            if w >= DIRECT_MIN_WIDTH {
                let out = self.forward_direct(packed, x, n, h, w, relu);
                return Array4::from_shape_vec((n, self.cout, ho, wo), out)
                    .map_err(|e| Error::invalid(&self.name, e.to_string()));
            }
        }
        let mut out = vec![0.0f32; n * self.cout * ho * wo];
        self.forward_into(x, n, h, w, &mut out, ho, wo);
        if relu {
            super::activation::relu(&mut out);
        }
        Array4::from_shape_vec((n, self.cout, ho, wo), out)
            .map_err(|e| Error::invalid(&self.name, e.to_string()))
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

    /// `(self(x)` (with a ReLU when `relu`)`, shortcut(x))` for the BasicBlock's conv1 and
    /// its 1x1 shortcut of the same stride on the same input: on the direct path both are
    /// computed in the same tasks from the same packed input rows (the shortcut, a centre
    /// tap of the 3x3 window, costs only its multiply-adds), else each on its own. The same
    /// bits as the two forwards.
    pub fn forward_with_shortcut(
        &self,
        input: ArrayView4<f32>,
        relu: bool,
        shortcut: &Conv2d,
    ) -> Result<(Array4<f32>, Array4<f32>)> {
        #[cfg(target_arch = "x86_64")]
        if let Some(out) = self.winograd_with_shortcut(input, relu, shortcut)? {
            return Ok(out);
        }
        #[cfg(target_arch = "x86_64")]
        if let (Some(packed), Some(sc_packed)) = (&self.direct, &shortcut.direct) {
            let (n, _, h, w) = input.dim();
            // Both direct (so groups 1, the 1x1 at stride 2 and padding 0), the same stride
            // and input channels: the same packed rows and output size.
            let fused = self.kh == 3
                && shortcut.kh == 1
                && shortcut.cin == self.cin
                && shortcut.stride == self.stride
                && w >= DIRECT_MIN_WIDTH;
            if fused {
                return crate::stage!(
                    format!("conv {} + {}", self.name, shortcut.name),
                    self.forward_fused(input, relu, shortcut, packed, sc_packed, n, h, w)
                );
            }
        }
        Ok((self.forward_with(input, relu)?, shortcut.forward(input)?))
    }

    /// [`Self::forward_with_shortcut`] on [`super::winograd_s2`] with the shortcut beside it,
    /// where both layers have that path and it takes the input; `None` otherwise.
    #[cfg(target_arch = "x86_64")]
    fn winograd_with_shortcut(
        &self,
        input: ArrayView4<f32>,
        relu: bool,
        shortcut: &Conv2d,
    ) -> Result<Option<(Array4<f32>, Array4<f32>)>> {
        let (n, _, h, w) = input.dim();
        let (Some(_), Some(sc_packed)) = (&self.winograd_s2, &shortcut.winograd_s2_shortcut) else {
            return Ok(None);
        };
        if shortcut.cin != self.cin || !super::winograd_s2::takes(h, w, self.cin) {
            return Ok(None);
        }
        let run = || -> Result<Option<(Array4<f32>, Array4<f32>)>> {
            let input = layer_input(&self.name, self.cin, &input)?;
            let x = input
                .as_slice()
                .ok_or_else(|| Error::invalid(&self.name, "input is not contiguous"))?;
            let (ho, wo) = self.output_size(h, w)?;
            let sc_len = n * shortcut.cout * ho * wo;
            let mut sc_out: Vec<f32> = Vec::with_capacity(sc_len);
            let sc_zeros = vec![0.0f32; shortcut.cout];
            let sc = super::winograd::Shortcut {
                packed: sc_packed,
                bias: shortcut.bias.as_deref().unwrap_or(&sc_zeros),
                cout: shortcut.cout,
                dst: super::SharedMut(sc_out.as_mut_ptr()),
            };
            let outputs = super::winograd::Outputs::Each;
            let Some(out) = self.winograd_with(x, n, h, w, relu, outputs, Some(sc)) else {
                return Ok(None);
            };
            // SAFETY: the Winograd pass wrote every one of the shortcut's outputs.
            unsafe { sc_out.set_len(sc_len) };
            let shape = (n, self.cout, ho, wo);
            let sc_shape = (n, shortcut.cout, ho, wo);
            Ok(Some((
                Array4::from_shape_vec(shape, out)
                    .map_err(|e| Error::invalid(&self.name, e.to_string()))?,
                Array4::from_shape_vec(sc_shape, sc_out)
                    .map_err(|e| Error::invalid(&shortcut.name, e.to_string()))?,
            )))
        };
        crate::stage!(format!("conv {} + {}", self.name, shortcut.name), run())
    }

    #[cfg(target_arch = "x86_64")]
    #[allow(clippy::too_many_arguments)]
    fn forward_fused(
        &self,
        input: ArrayView4<f32>,
        relu: bool,
        shortcut: &Conv2d,
        packed: &[f32],
        sc_packed: &[f32],
        n: usize,
        h: usize,
        w: usize,
    ) -> Result<(Array4<f32>, Array4<f32>)> {
        let input = layer_input(&self.name, self.cin, &input)?;
        let x = input
            .as_slice()
            .ok_or_else(|| Error::invalid(&self.name, "input is not contiguous"))?;
        let (ho, wo) = self.output_size(h, w)?;
        let g = self.plane(h, w);
        let sc_len = n * shortcut.cout * ho * wo;
        let mut sc_out: Vec<f32> = Vec::with_capacity(sc_len);
        let sc_dst = super::SharedMut(sc_out.as_mut_ptr());
        let sc_zeros = vec![0.0f32; shortcut.cout];
        let sc_bias = shortcut.bias.as_deref().unwrap_or(&sc_zeros);
        // SAFETY: each task writes rows `rows` of image `img` of both layers for every
        // channel block, so the tasks together write all outputs of both, each once; the CPU
        // has AVX-512F (checked when the packings were built); both layers read the same
        // packed rows (same input, stride and geometry, checked by the caller).
        let out = unsafe {
            let out = super::direct::run_bands(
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
            );
            sc_out.set_len(sc_len);
            out
        };
        let shape = |c| (n, c, ho, wo);
        Ok((
            Array4::from_shape_vec(shape(self.cout), out)
                .map_err(|e| Error::invalid(&self.name, e.to_string()))?,
            Array4::from_shape_vec(shape(shortcut.cout), sc_out)
                .map_err(|e| Error::invalid(&shortcut.name, e.to_string()))?,
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn forward_into(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        ho: usize,
        wo: usize,
    ) {
        #[cfg(target_arch = "x86_64")]
        if let Some(packed) = &self.direct_avx2 {
            debug_assert_eq!((ho, wo), (h, w));
            // SAFETY: `direct_avx2` is built only at the AVX2 level (AVX2 and FMA present),
            // packed for this layer's `cout` and `cin`; `x` holds `n` `[cin, h, w]` images and
            // `out` their `[cout, h, w]` outputs (3x3, stride 1, padding 1 keeps the size).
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
                    out,
                )
            };
            return;
        }
        if !out.is_empty() {
            match self.path {
                Path::Depthwise => self.forward_depthwise(x, h, w, out, ho, wo),
                Path::Pointwise | Path::Im2col => self.forward_gemm(x, n, h, w, out, ho, wo),
            }
        }
    }

    /// Whether this is a depthwise convolution that keeps the image size (stride 1,
    /// `2 * padding + 1 == k`), the case [`Self::forward_depthwise_planes`] takes.
    pub fn is_same_size_depthwise(&self) -> bool {
        self.path == Path::Depthwise
            && self.stride == 1
            && self.kh == self.kw
            && 2 * self.padding + 1 == self.kh
    }

    /// A same-size depthwise convolution of `n` images `[n, Cin, h, w]` whose rows are not
    /// stored anywhere: `fill(plane, y, row)` writes row `y` of input plane `plane`
    /// (`plane = image * Cin + channel`) into `row` (`w` floats) just before the plane is
    /// convolved, so a producer (Eq. 14's maps) and the convolution share one pass over
    /// memory. One task per plane; the result is the same as [`Self::forward`] on the
    /// stored input.
    pub fn forward_depthwise_planes(
        &self,
        n: usize,
        h: usize,
        w: usize,
        fill: impl Fn(usize, usize, &mut [f32]) + Sync,
    ) -> Result<Array4<f32>> {
        if !self.is_same_size_depthwise() {
            return Err(Error::invalid(
                &self.name,
                "forward_depthwise_planes needs a same-size depthwise convolution",
            ));
        }
        let len = n * self.cout * h * w;
        let mut out: Vec<f32> = Vec::with_capacity(len);
        self.same_size_depthwise_into(h, w, &mut out.spare_capacity_mut()[..len], fill);
        // SAFETY: the pass wrote every one of the `len` outputs (one task per plane, each
        // plane written in full by `convolve_plane`).
        unsafe { out.set_len(len) };
        Array4::from_shape_vec((n, self.cout, h, w), out)
            .map_err(|e| Error::invalid(&self.name, e.to_string()))
    }

    /// The same-size depthwise pass both entry points share: one task per output plane of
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
        out.par_chunks_mut(h * w)
            .enumerate()
            .for_each_init(Vec::new, |pad, (plane, dst)| {
                self.depthwise_plane(plane, h, w, pad, &fill, dst)
            });
    }

    /// [`Self::forward_depthwise_planes`] for the `Cin` planes of one image on the calling
    /// thread, into `out` (`Cin * h * w` floats, every one written), with `pad` as the
    /// padded-rows scratch: for a caller that is one task of a parallel loop. `fill(channel,
    /// y, row)` as there.
    pub fn depthwise_planes_into(
        &self,
        h: usize,
        w: usize,
        out: &mut [MaybeUninit<f32>],
        pad: &mut Vec<f32>,
        fill: impl Fn(usize, usize, &mut [f32]),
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
            self.depthwise_plane(plane, h, w, pad, &fill, dst);
        }
        Ok(())
    }

    /// One plane of the same-size depthwise pass: its zero-padded input rows written by
    /// `fill` into `pad` (sized and its border zeroed here, whatever it held), then
    /// convolved into `dst`.
    fn depthwise_plane(
        &self,
        plane: usize,
        h: usize,
        w: usize,
        pad: &mut Vec<f32>,
        fill: &impl Fn(usize, usize, &mut [f32]),
        dst: &mut [MaybeUninit<f32>],
    ) {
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
            fill(plane, y, &mut pad[(y + p) * wp + p..][..w]);
        }
        let ch = plane % self.cout;
        let bias = self.bias.as_ref().map_or(0.0, |b| b[ch]);
        let wts = &self.weight[ch * k * k..(ch + 1) * k * k];
        convolve_plane(pad, wp, k, wts, bias, h, w, dst);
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

    /// One task per (image, pixel tile): im2col (skipped on the 1x1 path), then a GEMM per
    /// group into the tile's columns of the output.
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
            || {
                vec![
                    0.0f32;
                    if self.path == Path::Im2col {
                        k * tile
                    } else {
                        0
                    }
                ]
            },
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
                            let (b_ptr, b_rs) = if self.path == Path::Pointwise {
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
