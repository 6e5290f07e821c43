//! 2-D transposed convolution with PyTorch `ConvTranspose2d` semantics (groups 1, output
//! padding 0, dilation 1): input `[N, Cin, H, W]`, weight `[Cin, Cout, kh, kw]`, optional
//! bias `[Cout]`, output `[N, Cout, (H-1)s - 2p + kh, (W-1)s - 2p + kw]`.
//!
//! Per image, one GEMM `cols[(co, ky, kx), (iy, ix)] = W^T · x` followed by col2im
//! (`out[co, iy*s - p + ky, ix*s - p + kx] += cols[...]`). Both are split into fixed blocks of
//! output channels, one rayon task per (image, block), so the result does not depend on the
//! number of threads.

use ndarray::{Array1, Array4, ArrayView4};
use rayon::prelude::*;

use super::gemm::sgemm_raw;
use super::plan::{ConvTransposeAlgorithm, ConvTransposeShape};
use super::{layer_input, valid_range, Isa, SharedMut};
use crate::error::{Error, Result};

/// GEMM rows per task (output channels x kh x kw), rounded to whole output channels.
const ROWS_PER_TASK: usize = 64;

/// A transposed convolution with its weights packed once.
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    name: String,
    /// `W^T` as `[Cout * kh * kw, Cin]`, row-major: the GEMM's left operand.
    weight_t: Vec<f32>,
    bias: Option<Vec<f32>>,
    cin: usize,
    cout: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    padding: usize,
    /// The shape the plan is looked up with.
    shape: ConvTransposeShape,
    /// The level the kernels run at ([`super::isa::level`]), when the layer was built.
    level: Isa,
    /// [`ConvTransposeAlgorithm::SubpixelGemm`]: per output parity `(a, b)`, the 2x2
    /// sub-pixel convolution `[Cout, Cin * 4]` (columns `(ci, ty, tx)`), the GEMM's left
    /// operand.
    subpixel: Option<[Vec<f32>; 4]>,
    /// [`ConvTransposeAlgorithm::SubpixelDirectAvx512`]: the four 2x2 convolutions packed
    /// for [`super::direct::subpixel_rows`].
    subpixel_direct: Option<Vec<f32>>,
    /// [`ConvTransposeAlgorithm::SubpixelWinograd`]: the four sub-pixel kernels in the
    /// Winograd domain ([`super::winograd::subpixel::pack_subpixel_winograd`]).
    subpixel_winograd: Option<Vec<f32>>,
    /// [`ConvTransposeAlgorithm::SubpixelDirectAvx2`]: the four sub-pixel kernels packed for
    /// `direct_avx2::subpixel`, with each tap's input offset `(dy, dx)`.
    subpixel_avx2: Option<SubpixelAvx2>,
}

/// The four sub-pixel kernels packed for [`super::direct_avx2::subpixel`] and each tap's
/// offset into the padded input, per output parity.
type SubpixelAvx2 = ([Vec<f32>; 4], [[(usize, usize); 4]; 4]);

/// Input taps of ConvTranspose(4, 2, 1) for output parity `a`: `(input offset, kernel index)`.
/// `out[2m + a] += w[k] * x[m + offset]`, from `2 * iy - 1 + k = 2m + a`.
const SUBPIXEL_TAPS: [[(isize, usize); 2]; 2] = [[(-1, 3), (0, 1)], [(0, 2), (1, 0)]];

/// Target number of input pixels (columns) per sub-pixel GEMM: small images are batched.
const SUBPIXEL_COLUMNS: usize = 1024;

impl ConvTranspose2d {
    /// Builds the layer; `name` appears in every error.
    pub fn new(
        name: &str,
        weight: Array4<f32>,
        bias: Option<Array1<f32>>,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let (cin, cout, kh, kw) = weight.dim();
        if stride == 0 {
            return Err(Error::invalid(name, "stride must be at least 1"));
        }
        if cin == 0 || cout == 0 || kh == 0 || kw == 0 {
            return Err(Error::invalid(
                format!("{name}.weight"),
                format!("empty weight of shape {:?}", weight.shape()),
            ));
        }
        if let Some(b) = &bias {
            if b.len() != cout {
                return Err(Error::shape(format!("{name}.bias"), &[cout], b.shape()));
            }
        }
        let mut weight_t = vec![0.0f32; cout * kh * kw * cin];
        for ((ci, co, ky, kx), &v) in weight.indexed_iter() {
            weight_t[((co * kh + ky) * kw + kx) * cin + ci] = v;
        }
        let shape = ConvTransposeShape {
            cin,
            cout,
            kernel: if kh == kw { kh } else { 0 },
            stride,
            padding,
        };
        let level = super::isa::level();
        let (mut subpixel, mut subpixel_direct, mut subpixel_winograd) = (None, None, None);
        #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
        let mut subpixel_avx2 = None;
        let at = |ci, co, ky, kx| weight[[ci, co, ky, kx]];
        for algorithm in super::plan::conv_transpose_rows(&shape, level) {
            match algorithm {
                ConvTransposeAlgorithm::SubpixelGemm => {
                    subpixel = Some(std::array::from_fn(|parity| {
                        let (a, b) = (parity / 2, parity % 2);
                        let mut wp = vec![0.0f32; cout * cin * 4];
                        for co in 0..cout {
                            for ci in 0..cin {
                                for (ty, &(_, ky)) in SUBPIXEL_TAPS[a].iter().enumerate() {
                                    for (tx, &(_, kx)) in SUBPIXEL_TAPS[b].iter().enumerate() {
                                        wp[co * cin * 4 + ci * 4 + ty * 2 + tx] =
                                            at(ci, co, ky, kx);
                                    }
                                }
                            }
                        }
                        wp
                    }))
                }
                ConvTransposeAlgorithm::SubpixelDirectAvx512 => {
                    subpixel_direct =
                        Some(super::direct::pack_subpixel(at, cin, cout, &SUBPIXEL_TAPS))
                }
                ConvTransposeAlgorithm::SubpixelWinograd => {
                    subpixel_winograd = Some(super::winograd::subpixel::pack_subpixel_winograd(
                        at,
                        cin,
                        cout,
                        &SUBPIXEL_TAPS,
                    ))
                }
                #[cfg(target_arch = "x86_64")]
                ConvTransposeAlgorithm::SubpixelDirectAvx2 => {
                    let tap = |parity: usize, t: usize| {
                        let (a, b) = (parity / 2, parity % 2);
                        (SUBPIXEL_TAPS[a][t / 2], SUBPIXEL_TAPS[b][t % 2])
                    };
                    let packed = std::array::from_fn(|parity| {
                        super::direct_avx2::pack_taps::<{ super::direct_avx2::SUBPIXEL_CB }>(
                            |co, ci, t| {
                                let ((_, ky), (_, kx)) = tap(parity, t);
                                at(ci, co, ky, kx)
                            },
                            cout,
                            cin,
                            4,
                        )
                    });
                    let taps = std::array::from_fn(|parity| {
                        std::array::from_fn(|t| {
                            let ((dy, _), (dx, _)) = tap(parity, t);
                            use super::direct_avx2::padded_offset;
                            (padded_offset(dy), padded_offset(dx))
                        })
                    });
                    subpixel_avx2 = Some((packed, taps));
                }
                _ => {}
            }
        }
        Ok(ConvTranspose2d {
            name: name.to_string(),
            shape,
            level,
            subpixel_avx2,
            subpixel,
            subpixel_direct,
            subpixel_winograd,
            weight_t,
            bias: bias.map(|b| b.to_vec()),
            cin,
            cout,
            kh,
            kw,
            stride,
            padding,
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

    /// Output spatial size for an `h x w` input, or an error when it would be empty.
    pub fn output_size(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let full = |n: usize, k: usize| (n.max(1) - 1) * self.stride + k;
        let (fh, fw) = (full(h, self.kh), full(w, self.kw));
        if h == 0 || w == 0 || fh <= 2 * self.padding || fw <= 2 * self.padding {
            return Err(Error::invalid(
                &self.name,
                format!(
                    "input {h}x{w} gives an empty output (padding {})",
                    self.padding
                ),
            ));
        }
        Ok((fh - 2 * self.padding, fw - 2 * self.padding))
    }

    /// Floating-point operations (multiply-adds x 2) for one image of size `h x w`.
    pub fn flops(&self, h: usize, w: usize) -> u64 {
        2 * (self.cin * self.cout * self.kh * self.kw * h * w) as u64
    }

    /// One output value, channel `co` at `(y, x)`, of the transposed convolution of one image
    /// `image` (`[Cin, h, w]`, contiguous): for a caller that needs a few outputs, not the
    /// map. The bias plus every tap that lands on `(y, x)`, in the order (ky, kx, ci); the same
    /// products as [`Self::forward`], summed in another order (so equal to it to rounding).
    ///
    /// # Panics
    /// When `image` is shorter than `Cin * h * w` or `co` is not an output channel (a
    /// programming error: callers pass the layer's own input).
    #[inline]
    pub fn output_at(
        &self,
        image: &[f32],
        h: usize,
        w: usize,
        co: usize,
        y: usize,
        x: usize,
    ) -> f32 {
        assert!(image.len() >= self.cin * h * w && co < self.cout);
        let (s, p) = (self.stride as isize, self.padding as isize);
        // Input index along one axis feeding output `o` through kernel index `k`, if any.
        let source = |o: usize, k: usize, n: usize| {
            let t = o as isize + p - k as isize;
            (t >= 0 && t % s == 0 && ((t / s) as usize) < n).then(|| (t / s) as usize)
        };
        let mut acc = self.bias.as_ref().map_or(0.0, |b| b[co]);
        for ky in 0..self.kh {
            let Some(iy) = source(y, ky, h) else { continue };
            for kx in 0..self.kw {
                let Some(ix) = source(x, kx, w) else { continue };
                let taps =
                    &self.weight_t[((co * self.kh + ky) * self.kw + kx) * self.cin..][..self.cin];
                for (ci, &wt) in taps.iter().enumerate() {
                    acc += wt * image[(ci * h + iy) * w + ix];
                }
            }
        }
        acc
    }

    /// Applies the transposed convolution to `[N, Cin, H, W]`, giving `[N, Cout, Ho, Wo]`.
    pub fn forward(&self, input: ArrayView4<f32>) -> Result<Array4<f32>> {
        self.forward_with(input, false)
    }

    /// [`Self::forward`], followed by a ReLU when `relu` (fused into the output pass).
    pub fn forward_with(&self, input: ArrayView4<f32>, relu: bool) -> Result<Array4<f32>> {
        crate::stage!(
            format!("deconv {}", self.name),
            self.forward_layer(input, relu)
        )
    }

    fn forward_layer(&self, input: ArrayView4<f32>, relu: bool) -> Result<Array4<f32>> {
        let (n, _, h, w) = input.dim();
        let input = layer_input(&self.name, self.cin, &input)?;
        let (ho, wo) = self.output_size(h, w)?;
        let x = input
            .as_slice()
            .ok_or_else(|| Error::invalid(&self.name, "input is not contiguous"))?;
        let out = self.run(self.algorithm(h, w), x, n, h, w, relu);
        Array4::from_shape_vec((n, self.cout, ho, wo), out)
            .map_err(|e| Error::invalid(&self.name, e.to_string()))
    }

    /// The algorithm the layer runs on an `h x w` input ([`super::plan::conv_transpose`]).
    pub fn algorithm(&self, h: usize, w: usize) -> ConvTransposeAlgorithm {
        super::plan::conv_transpose(&self.shape, h, w, self.level)
    }

    /// The layer's line of a network's kernel plan, for an `h x w` input.
    pub fn plan(&self, h: usize, w: usize) -> super::plan::LayerPlan {
        super::plan::LayerPlan {
            layer: self.name.clone(),
            shape: format!(
                "ConvT({}x{}, {}, {}) {} -> {}",
                self.kh, self.kw, self.stride, self.padding, self.cin, self.cout
            ),
            input: (h, w),
            algorithm: self.algorithm(h, w).name().to_string(),
        }
    }

    /// A packing the plan's algorithm needs: built at construction for every algorithm of
    /// [`super::plan::conv_transpose_rows`], so present whenever the plan gives it.
    fn packing<'a, T>(&self, packing: &'a Option<T>, algorithm: ConvTransposeAlgorithm) -> &'a T {
        super::plan::packing(packing, &self.name, algorithm)
    }

    /// `algorithm` on the `n` contiguous `[cin, h, w]` images `x`: `[n, cout, ho, wo]`, with
    /// a ReLU when `relu`.
    fn run(
        &self,
        algorithm: ConvTransposeAlgorithm,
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
            #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
            ConvTransposeAlgorithm::SubpixelWinograd => {
                let packed = self.packing(&self.subpixel_winograd, algorithm);
                // SAFETY: the plan gives the sub-pixel Winograd form only at the AVX2 and
                // AVX-512 levels on x86-64 and at the portable (NEON) level on aarch64 (the
                // CPU has the one the kernels run at) and on images it takes; `packed` is its packing for this layer's
                // `cin` and `cout`; `x` is `n` contiguous `[cin, h, w]` images.
                unsafe {
                    super::winograd::forward(
                        super::isa::level(),
                        super::winograd::Form::Subpixel,
                        packed,
                        self.bias.as_deref(),
                        x,
                        n,
                        self.cin,
                        self.cout,
                        h,
                        w,
                        relu,
                        super::winograd::Destination::Each,
                        None,
                    )
                }
            }
            #[cfg(target_arch = "x86_64")]
            ConvTransposeAlgorithm::SubpixelDirectAvx512 => {
                let packed = self.packing(&self.subpixel_direct, algorithm);
                self.forward_subpixel_direct(packed, x, n, h, w, relu)
            }
            #[cfg(target_arch = "x86_64")]
            ConvTransposeAlgorithm::SubpixelDirectAvx2 => {
                let mut out = vec![0.0f32; n * self.cout * ho * wo];
                self.forward_subpixel_avx2(x, n, h, w, relu, &mut out);
                out
            }
            ConvTransposeAlgorithm::SubpixelGemm => {
                let subpixel = self.packing(&self.subpixel, algorithm);
                let mut out = vec![0.0f32; n * self.cout * ho * wo];
                self.forward_subpixel(subpixel, x, n, h, w, &mut out, relu);
                out
            }
            ConvTransposeAlgorithm::Col2im => self.forward_col2im(x, n, h, w, relu),
            #[allow(unreachable_patterns)]
            _ => unreachable!("{algorithm}: an x86 row of the plan off x86"),
        }
    }

    /// [`ConvTransposeAlgorithm::Col2im`]: per image, one GEMM `W^T x` in blocks of output
    /// channels, then col2im into the output planes.
    fn forward_col2im(&self, x: &[f32], n: usize, h: usize, w: usize, relu: bool) -> Vec<f32> {
        let (ho, wo) = self
            .output_size(h, w)
            .expect("the caller checked the input size");
        let taps = self.kh * self.kw;
        let block = (ROWS_PER_TASK / taps).max(1);
        let mut out = vec![0.0f32; n * self.cout * ho * wo];
        if !out.is_empty() {
            out.par_chunks_mut(self.cout * ho * wo)
                .zip(x.par_chunks(self.cin * h * w))
                .for_each(|(image_out, image_in)| {
                    image_out
                        .par_chunks_mut(block * ho * wo)
                        .enumerate()
                        .for_each_init(
                            || vec![0.0f32; block * taps * h * w],
                            |cols, (b, dst)| {
                                let co0 = b * block;
                                let channels = dst.len() / (ho * wo);
                                let rows = channels * taps;
                                // SAFETY: `cols` holds `rows x (h*w)`; the weight rows
                                // `co0*taps..` and `image_in` (`Cin x (h*w)`) are in bounds.
                                unsafe {
                                    sgemm_raw(
                                        rows,
                                        h * w,
                                        self.cin,
                                        self.weight_t[co0 * taps * self.cin..].as_ptr(),
                                        self.cin as isize,
                                        1,
                                        image_in.as_ptr(),
                                        (h * w) as isize,
                                        1,
                                        cols.as_mut_ptr(),
                                        (h * w) as isize,
                                        1,
                                        false,
                                    );
                                }
                                for (i, plane) in dst.chunks_mut(ho * wo).enumerate() {
                                    plane
                                        .fill(self.bias.as_ref().map_or(0.0, |bias| bias[co0 + i]));
                                    self.col2im(
                                        &cols[i * taps * h * w..(i + 1) * taps * h * w],
                                        h,
                                        w,
                                        plane,
                                        ho,
                                        wo,
                                    );
                                }
                            },
                        );
                });
            if relu {
                super::activation::relu(&mut out);
            }
        }
        out
    }

    /// ConvTranspose(4, 2, 1) with the direct AVX-512 sub-pixel kernel: one task per (image,
    /// channel block, output row parity, band of input rows).
    #[cfg(target_arch = "x86_64")]
    fn forward_subpixel_direct(
        &self,
        packed: &[f32],
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        relu: bool,
    ) -> Vec<f32> {
        let g = self.subpixel_plane(h, w);
        // SAFETY: each task writes output rows `2m + a`, `m` in `rows`, both parities `a`, of
        // image `img` for every channel block, so the tasks together write all
        // `n * cout * 4 * h * w` outputs, each once; the CPU has AVX-512F (checked when
        // `packed` was built).
        unsafe {
            super::direct::run_bands(
                x,
                n,
                g,
                self.bias.as_deref(),
                self.cout,
                n * self.cout * 4 * h * w,
                |img, rows, xs, row0, _, bias, dst| {
                    self.subpixel_direct_rows(packed, g, img, rows, xs, row0, bias, dst, relu)
                },
            )
        }
    }

    /// The packed-rows geometry of the direct sub-pixel kernel on `h x w` inputs.
    #[cfg(target_arch = "x86_64")]
    fn subpixel_plane(&self, h: usize, w: usize) -> super::direct::Plane {
        super::direct::Plane {
            cin: self.cin,
            h,
            w,
            stride: 1,
        }
    }

    /// Output rows `2m + a` (`m` in `rows`, both parities `a`) of image `img`, every channel
    /// block, from the packed input rows `xs` (from row `row0`) into the output buffer `dst`.
    ///
    /// # Safety
    /// As for [`super::direct::subpixel_rows`]: `packed` is this layer's direct packing,
    /// `bias` holds `cout` values, `dst` image `img`'s outputs.
    #[cfg(target_arch = "x86_64")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn subpixel_direct_rows(
        &self,
        packed: &[f32],
        g: super::direct::Plane,
        img: usize,
        rows: std::ops::Range<usize>,
        xs: *const f32,
        row0: usize,
        bias: *const f32,
        dst: *mut f32,
        relu: bool,
    ) {
        use super::direct::{channel_blocks, dispatch_block, subpixel_rows, subpixel_stacked};
        let (cin, cout, hw) = (self.cin, self.cout, g.h * g.w);
        let offsets = [
            [SUBPIXEL_TAPS[0][0].0, SUBPIXEL_TAPS[0][1].0],
            [SUBPIXEL_TAPS[1][0].0, SUBPIXEL_TAPS[1][1].0],
        ];
        for (start, cb) in channel_blocks(cout) {
            for (a, &offs) in offsets.iter().enumerate() {
                let wp = packed.as_ptr().add(start * cin * 16 + a * cin * 8 * cb);
                let b = bias.add(start);
                let o = dst.add((img * cout + start) * 4 * hw);
                let r = rows.clone();
                if g.w == 8 {
                    dispatch_block!(
                        cb,
                        subpixel_stacked::<_>(xs, row0, g, wp, b, o, r, a, offs, relu)
                    );
                } else {
                    dispatch_block!(
                        cb,
                        subpixel_rows::<_>(xs, row0, g, wp, b, o, r, a, offs, relu)
                    );
                }
            }
        }
    }

    /// The layer on one image `[Cin, h, w]` (`image`, contiguous) into `out`
    /// (`Cout * Ho * Wo` floats), on the calling thread: for a caller that is one task of a
    /// parallel loop and keeps the result in its own (cache-resident) buffer. The same bits
    /// as [`Self::forward_with`] on that image.
    pub fn forward_image_into(
        &self,
        image: &[f32],
        h: usize,
        w: usize,
        relu: bool,
        out: &mut [f32],
    ) -> Result<()> {
        let (ho, wo) = self.output_size(h, w)?;
        if image.len() != self.cin * h * w {
            return Err(Error::shape(&self.name, &[self.cin, h, w], &[image.len()]));
        }
        if out.len() != self.cout * ho * wo {
            return Err(Error::shape(
                format!("{} output", self.name),
                &[self.cout, ho, wo],
                &[out.len()],
            ));
        }
        let algorithm = self.algorithm(h, w);
        #[cfg(target_arch = "x86_64")]
        if algorithm == ConvTransposeAlgorithm::SubpixelDirectAvx512 {
            let packed = self.packing(&self.subpixel_direct, algorithm);
            let g = self.subpixel_plane(h, w);
            let zeros;
            let bias = match &self.bias {
                Some(b) => b.as_slice(),
                None => {
                    zeros = vec![0.0f32; self.cout];
                    &zeros
                }
            };
            let dst = out.as_mut_ptr();
            // SAFETY: as in `forward_subpixel_direct`, for the one image (`img` 0) of `out`,
            // every row at once.
            unsafe {
                super::direct::run_image(image, g, bias, dst, |img, rows, xs, row0, _, b, o| {
                    self.subpixel_direct_rows(packed, g, img, rows, xs, row0, b, o, relu)
                })
            };
            return Ok(());
        }
        #[cfg(target_arch = "x86_64")]
        if algorithm == ConvTransposeAlgorithm::SubpixelDirectAvx2 {
            // Every output is written, so `out` needs no clearing and no copy.
            self.forward_subpixel_avx2(image, 1, h, w, relu, out);
            return Ok(());
        }
        out.copy_from_slice(&self.run(algorithm, image, 1, h, w, relu));
        Ok(())
    }

    /// [`ConvTransposeAlgorithm::SubpixelDirectAvx2`] of the `n` images `x` into `out` (their
    /// `[cout, 2h, 2w]` outputs, every value written), with the ReLU where asked.
    #[cfg(target_arch = "x86_64")]
    fn forward_subpixel_avx2(
        &self,
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        relu: bool,
        out: &mut [f32],
    ) {
        let algorithm = ConvTransposeAlgorithm::SubpixelDirectAvx2;
        let (packed, taps) = self.packing(&self.subpixel_avx2, algorithm);
        assert_eq!(x.len(), n * self.cin * h * w, "{}: input size", self.name);
        assert_eq!(
            out.len(),
            n * self.cout * 4 * h * w,
            "{}: output size",
            self.name
        );
        // SAFETY: the plan gives this kernel only at the AVX2 level (AVX2 and FMA present),
        // for ConvTranspose(4, 2, 1), packed for this layer's `cout` and `cin` (`packing`
        // checked it is this algorithm's); the sizes of `x` and `out` are checked above.
        unsafe {
            super::direct_avx2::subpixel(
                packed,
                taps,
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
        if relu {
            super::activation::relu(out);
        }
    }

    /// ConvTranspose(4, 2, 1) as four 2x2 convolutions, one per output parity: per task
    /// (block of images, parity) an im2col of `K = 4 Cin` rows over the block's input pixels,
    /// one GEMM, then a strided write (bias and ReLU fused) into the output. Blocks are sized
    /// from the image size alone.
    #[allow(clippy::too_many_arguments)]
    fn forward_subpixel(
        &self,
        weights: &[Vec<f32>; 4],
        x: &[f32],
        n: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        relu: bool,
    ) {
        let (cin, cout) = (self.cin, self.cout);
        let (ho, wo) = (2 * h, 2 * w);
        let hw = h * w;
        let k = 4 * cin;
        let images = (SUBPIXEL_COLUMNS / hw).clamp(1, n.max(1));
        let blocks = n.div_ceil(images);
        let dst = SharedMut(out.as_mut_ptr());
        (0..blocks * 4).into_par_iter().for_each_init(
            || {
                (
                    vec![0.0f32; k * images * hw],
                    vec![0.0f32; cout * images * hw],
                )
            },
            |(cols, tmp), task| {
                super::wide(
                    #[inline(always)]
                    || {
                        let (blk, parity) = (task / 4, task % 4);
                        let (a, b) = (parity / 2, parity % 2);
                        let img0 = blk * images;
                        let count = images.min(n - img0);
                        let cols_n = count * hw;
                        for i in 0..count {
                            let image = &x[(img0 + i) * cin * hw..(img0 + i + 1) * cin * hw];
                            for ci in 0..cin {
                                let plane = &image[ci * hw..(ci + 1) * hw];
                                for (ty, &(dy, _)) in SUBPIXEL_TAPS[a].iter().enumerate() {
                                    for (tx, &(dx, _)) in SUBPIXEL_TAPS[b].iter().enumerate() {
                                        let row = &mut cols
                                            [(ci * 4 + ty * 2 + tx) * cols_n + i * hw..][..hw];
                                        shifted_copy(plane, h, w, dy, dx, row);
                                    }
                                }
                            }
                        }
                        // SAFETY: `cols` is `k x cols_n`, `tmp` is `cout x cols_n`, the weights are
                        // `cout x k`; all three are private to this task or read-only.
                        unsafe {
                            sgemm_raw(
                                cout,
                                cols_n,
                                k,
                                weights[parity].as_ptr(),
                                k as isize,
                                1,
                                cols.as_ptr(),
                                cols_n as isize,
                                1,
                                tmp.as_mut_ptr(),
                                cols_n as isize,
                                1,
                                false,
                            );
                        }
                        for i in 0..count {
                            for co in 0..cout {
                                let bias = self.bias.as_ref().map_or(0.0, |bias| bias[co]);
                                let src = &tmp[co * cols_n + i * hw..][..hw];
                                let plane = ((img0 + i) * cout + co) * ho * wo;
                                for m in 0..h {
                                    // SAFETY: the output pixels of parity (a, b) of this block's
                                    // images are written by this task alone.
                                    let drow = unsafe {
                                        std::slice::from_raw_parts_mut(
                                            dst.get().add(plane + (2 * m + a) * wo),
                                            wo,
                                        )
                                    };
                                    for (j, &v) in src[m * w..(m + 1) * w].iter().enumerate() {
                                        let v = v + bias;
                                        drow[2 * j + b] = if relu && v < 0.0 { 0.0 } else { v };
                                    }
                                }
                            }
                        }
                    },
                )
            },
        );
    }

    /// Scatters the `taps x (h*w)` columns of one output channel into its `ho x wo` plane.
    fn col2im(&self, cols: &[f32], h: usize, w: usize, plane: &mut [f32], ho: usize, wo: usize) {
        let (s, pad) = (self.stride, self.padding as isize);
        for ky in 0..self.kh {
            // Input rows iy with 0 <= iy*s + ky - p < ho.
            let (iy_lo, iy_hi) = valid_range(h, ho, s, ky as isize - pad);
            for kx in 0..self.kw {
                let col = &cols[(ky * self.kw + kx) * h * w..][..h * w];
                let off = kx as isize - pad;
                let (ix_lo, ix_hi) = valid_range(w, wo, s, off);
                for iy in iy_lo..iy_hi {
                    let oy = ((iy * s + ky) as isize - pad) as usize;
                    let src = &col[iy * w..(iy + 1) * w];
                    let drow = &mut plane[oy * wo..(oy + 1) * wo];
                    for ix in ix_lo..ix_hi {
                        drow[((ix * s) as isize + off) as usize] += src[ix];
                    }
                }
            }
        }
    }
}

/// `row[m * w + n] = plane[(m + dy) * w + n + dx]`, zero outside the plane.
#[inline(always)]
fn shifted_copy(plane: &[f32], h: usize, w: usize, dy: isize, dx: isize, row: &mut [f32]) {
    for m in 0..h {
        let dst = &mut row[m * w..(m + 1) * w];
        let iy = m as isize + dy;
        if iy < 0 || iy >= h as isize {
            dst.fill(0.0);
            continue;
        }
        let src = &plane[iy as usize * w..(iy as usize + 1) * w];
        match dx {
            0 => dst.copy_from_slice(src),
            1 => {
                dst[..w - 1].copy_from_slice(&src[1..]);
                dst[w - 1] = 0.0;
            }
            -1 => {
                dst[1..].copy_from_slice(&src[..w - 1]);
                dst[0] = 0.0;
            }
            _ => unreachable!("sub-pixel taps are one pixel apart"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The direct AVX2 sub-pixel kernel against GEMM + col2im (which takes every shape) on
    /// widths below, at and past its blocks of 16 and 8 input columns, with a short last
    /// channel block, to 1e-5. Runs where the kernels are at the AVX2 level (the test script
    /// runs the unit tests at every level; elsewhere the layer holds no AVX2 packing).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_subpixel_kernel_matches_col2im() {
        if super::super::isa::level() != Isa::Avx2 {
            eprintln!(
                "skipped: the kernels run at {}, not avx2",
                super::super::isa::level()
            );
            return;
        }
        let value = |k: usize| ((k * 7919 % 1013) as f32 / 1013.0) - 0.5;
        for (n, cin, cout, h, w) in [
            (1, 16, 4, 16, 16),
            (2, 3, 6, 5, 24),
            (1, 4, 8, 3, 40),
            (1, 2, 5, 4, 8),
            (1, 1, 1, 1, 5),
        ] {
            let weight = Array4::from_shape_fn((cin, cout, 4, 4), |(a, b, c, d)| {
                value(((a * cout + b) * 4 + c) * 4 + d)
            });
            let bias = Array1::from_shape_fn(cout, |k| value(k + 5));
            let deconv = ConvTranspose2d::new("t", weight, Some(bias), 2, 1).unwrap();
            let x: Vec<f32> = (0..n * cin * h * w).map(|k| value(k + 11)).collect();
            let got = deconv.run(
                ConvTransposeAlgorithm::SubpixelDirectAvx2,
                &x,
                n,
                h,
                w,
                false,
            );
            let want = deconv.run(ConvTransposeAlgorithm::Col2im, &x, n, h, w, false);
            assert_eq!(got.len(), n * cout * 4 * h * w);
            for (k, (&g, &e)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (g - e).abs() < 1e-5,
                    "{n} {cin} {cout} {h} {w}: [{k}] {g} vs {e}"
                );
            }
        }
    }
}
