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
use super::valid_range;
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
}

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
        Ok(ConvTranspose2d {
            name: name.to_string(),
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

    /// Applies the transposed convolution to `[N, Cin, H, W]`, giving `[N, Cout, Ho, Wo]`.
    pub fn forward(&self, input: ArrayView4<f32>) -> Result<Array4<f32>> {
        let (n, c, h, w) = input.dim();
        if c != self.cin {
            return Err(Error::shape(
                format!("{}: input", self.name),
                &[n, self.cin, h, w],
                input.shape(),
            ));
        }
        let (ho, wo) = self.output_size(h, w)?;
        let input = input.as_standard_layout();
        let x = input
            .as_slice()
            .ok_or_else(|| Error::invalid(&self.name, "input is not contiguous"))?;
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
        }
        Array4::from_shape_vec((n, self.cout, ho, wo), out)
            .map_err(|e| Error::invalid(&self.name, e.to_string()))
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
