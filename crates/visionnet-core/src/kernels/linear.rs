//! Fully connected layer with PyTorch `Linear` semantics: input `[B, in]`, weight
//! `[out, in]`, optional bias `[out]`, output `[B, out] = x · W^T + b`.
//!
//! The weight is stored transposed (`[in, out]`) once; the batch is split into fixed blocks
//! of rows, one GEMM per block, so the result does not depend on the number of threads.
//!
//! On an AVX-512 CPU the layer has its own kernel instead (the K-nets' layers are short and
//! very wide, `48 -> 4096` or `-> 16384`, on a few dozen rows, where a general GEMM repacks
//! the whole weight per call and the output makes a second pass for the ReLU): the weight is
//! packed once as column chunks of 64 outputs, `[chunk][in][64]`; one task per run of chunks
//! computes every row of them, 6 rows x 64 outputs in registers, the bias and the ReLU
//! applied before the one store. Each output is `b + sum_k x_k w_k` in the order of `k`,
//! whatever the thread count.

use ndarray::{Array1, Array2, ArrayView2};
use rayon::prelude::*;

use super::gemm::sgemm;
use crate::error::{Error, Result};

/// Batch rows per rayon task.
const ROWS_PER_TASK: usize = 16;

/// Outputs per packed column chunk of the AVX-512 kernel (four 16-lane vectors).
const CHUNK: usize = 64;

/// Rows per register tile of the AVX-512 kernel (6 x 4 accumulators).
const ROWS: usize = 6;

/// Column chunks per task of the AVX-512 kernel.
const CHUNKS_PER_TASK: usize = 8;

/// A linear layer with its weights packed once.
#[derive(Debug, Clone)]
pub struct Linear {
    name: String,
    /// `W^T` as `[in, out]`, row-major.
    weight_t: Vec<f32>,
    bias: Option<Vec<f32>>,
    in_features: usize,
    out_features: usize,
    /// On an AVX-512 CPU: the weight as `[chunk][in][CHUNK]` (the last chunk zero-padded).
    /// The plan's algorithm ([`super::plan::linear`]).
    algorithm: super::plan::LinearAlgorithm,
    /// [`super::plan::LinearAlgorithm::PackedAvx512`]'s weights.
    packed: Option<Vec<f32>>,
}

impl Linear {
    /// Builds the layer; `name` appears in every error.
    pub fn new(name: &str, weight: Array2<f32>, bias: Option<Array1<f32>>) -> Result<Self> {
        let (out_features, in_features) = weight.dim();
        if out_features == 0 || in_features == 0 {
            return Err(Error::invalid(
                format!("{name}.weight"),
                format!("empty weight of shape {:?}", weight.shape()),
            ));
        }
        if let Some(b) = &bias {
            if b.len() != out_features {
                return Err(Error::shape(
                    format!("{name}.bias"),
                    &[out_features],
                    b.shape(),
                ));
            }
        }
        let algorithm = super::plan::linear(super::isa::level());
        let packed = (algorithm == super::plan::LinearAlgorithm::PackedAvx512).then(|| {
            let chunks = out_features.div_ceil(CHUNK);
            let mut packed = vec![0.0f32; chunks * in_features * CHUNK];
            for ((o, i), &v) in weight.indexed_iter() {
                packed[((o / CHUNK) * in_features + i) * CHUNK + o % CHUNK] = v;
            }
            packed
        });
        Ok(Linear {
            name: name.to_string(),
            weight_t: weight.t().as_standard_layout().iter().copied().collect(),
            bias: bias.map(|b| b.to_vec()),
            in_features,
            out_features,
            algorithm,
            packed,
        })
    }

    /// Input features.
    /// The layer's line of a network's kernel plan.
    pub fn plan(&self) -> super::plan::LayerPlan {
        super::plan::LayerPlan {
            layer: self.name.clone(),
            shape: format!("Linear {} -> {}", self.in_features, self.out_features),
            input: (1, self.in_features),
            algorithm: self.algorithm.name().to_string(),
        }
    }

    pub fn in_features(&self) -> usize {
        self.in_features
    }

    /// Output features.
    pub fn out_features(&self) -> usize {
        self.out_features
    }

    /// Floating-point operations (multiply-adds x 2) for one row.
    pub fn flops(&self) -> u64 {
        2 * (self.in_features * self.out_features) as u64
    }

    /// Applies the layer to `[B, in]`, giving `[B, out]`.
    pub fn forward(&self, input: ArrayView2<f32>) -> Result<Array2<f32>> {
        self.forward_with(input, false)
    }

    /// [`Self::forward`], then a ReLU when `relu`.
    pub fn forward_with(&self, input: ArrayView2<f32>, relu: bool) -> Result<Array2<f32>> {
        let (batch, features) = input.dim();
        if features != self.in_features {
            return Err(Error::shape(
                format!("{}: input", self.name),
                &[batch, self.in_features],
                input.shape(),
            ));
        }
        let input = input.as_standard_layout();
        let x = input
            .as_slice()
            .ok_or_else(|| Error::invalid(&self.name, "input is not contiguous"))?;
        let (fin, fout) = (self.in_features, self.out_features);
        #[cfg(target_arch = "x86_64")]
        if self.algorithm == super::plan::LinearAlgorithm::PackedAvx512 {
            let packed = self
                .packed
                .as_deref()
                .expect("packed for the plan's algorithm");
            let out = self.forward_packed(packed, x, batch, relu);
            return Array2::from_shape_vec((batch, fout), out)
                .map_err(|e| Error::invalid(&self.name, e.to_string()));
        }
        let mut out = vec![0.0f32; batch * fout];
        out.par_chunks_mut(ROWS_PER_TASK * fout)
            .zip(x.par_chunks(ROWS_PER_TASK * fin))
            .for_each(|(dst, src)| {
                let rows = src.len() / fin;
                if let Some(bias) = &self.bias {
                    for row in dst.chunks_mut(fout) {
                        row.copy_from_slice(bias);
                    }
                }
                sgemm(
                    rows,
                    fout,
                    fin,
                    src,
                    fin,
                    &self.weight_t,
                    fout,
                    dst,
                    fout,
                    self.bias.is_some(),
                );
            });
        if relu {
            super::activation::relu(&mut out);
        }
        Array2::from_shape_vec((batch, fout), out)
            .map_err(|e| Error::invalid(&self.name, e.to_string()))
    }

    /// The AVX-512 kernel (see the module note) on `batch` contiguous rows `x`.
    #[cfg(target_arch = "x86_64")]
    fn forward_packed(&self, packed: &[f32], x: &[f32], batch: usize, relu: bool) -> Vec<f32> {
        let (fin, fout) = (self.in_features, self.out_features);
        let len = batch * fout;
        let mut out: Vec<f32> = Vec::with_capacity(len);
        if len == 0 {
            return out;
        }
        let dst = super::SharedMut(out.as_mut_ptr());
        let zeros = vec![0.0f32; fout];
        let bias = self.bias.as_deref().unwrap_or(&zeros);
        let chunks = fout.div_ceil(CHUNK);
        (0..chunks.div_ceil(CHUNKS_PER_TASK))
            .into_par_iter()
            .for_each(|task| {
                let first = task * CHUNKS_PER_TASK;
                for chunk in first..(first + CHUNKS_PER_TASK).min(chunks) {
                    let j0 = chunk * CHUNK;
                    let wp = &packed[chunk * fin * CHUNK..(chunk + 1) * fin * CHUNK];
                    // The next chunk's weights, fetched into the cache while the first tile
                    // of this one runs (they come from L3 or memory: 0.8 to 3 MiB a layer).
                    let next = packed.get((chunk + 1) * fin * CHUNK..(chunk + 2) * fin * CHUNK);
                    let mut r0 = 0;
                    while r0 < batch {
                        let rows = ROWS.min(batch - r0);
                        // SAFETY: the CPU has AVX-512F (checked when `packed` was built);
                        // rows `r0..r0 + rows` of `x` and the chunk's weights are in bounds;
                        // this task alone writes columns `j0..j0 + CHUNK` (clipped to `fout`)
                        // of those rows, and the tasks together write every output.
                        unsafe {
                            let (xp, o) = (x.as_ptr().add(r0 * fin), dst.get().add(r0 * fout + j0));
                            let b = bias.as_ptr().add(j0);
                            let ahead = match next {
                                Some(n) if r0 == 0 => n.as_ptr(),
                                _ => std::ptr::null(),
                            };
                            macro_rules! tile {
                                ($($m:literal),*) => {
                                    match rows {
                                        $($m => tile::<$m>(xp, fin, wp.as_ptr(), ahead, b, o, fout, fout - j0, relu),)*
                                        _ => unreachable!("at most ROWS rows a tile"),
                                    }
                                };
                            }
                            tile!(1, 2, 3, 4, 5, 6);
                        }
                        r0 += rows;
                    }
                }
            });
        // SAFETY: every row's every column was written by one task.
        unsafe { out.set_len(len) };
        out
    }
}

/// `MR` rows x [`CHUNK`] outputs (the first `valid` of them stored): `out[r][j] =
/// b[j] + sum_k x[r][k] w[k][j]` (ReLU'd when `relu`), `x` rows `fin` apart, `w` the chunk's
/// packed `[fin][CHUNK]`, `out` rows `fout` apart. Unless `ahead` is null, the `fin * CHUNK`
/// floats there (the next chunk's weights) are prefetched along the way, a row of them per `k`.
///
/// # Safety
/// AVX-512F must be available; `x` holds `MR` rows, `w` (and `ahead`, if not null)
/// `fin * CHUNK` floats, `bias` and `out` the `valid` (or `CHUNK`, if fewer) columns of every
/// row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<const MR: usize>(
    x: *const f32,
    fin: usize,
    w: *const f32,
    ahead: *const f32,
    bias: *const f32,
    out: *mut f32,
    fout: usize,
    valid: usize,
    relu: bool,
) {
    use super::direct::lane_mask;
    use std::arch::x86_64::*;
    let masks: [u16; 4] = std::array::from_fn(|v| lane_mask(0, valid as isize - 16 * v as isize));
    // Masked-off lanes are not read or written, so a vector past `valid` may point past the
    // row (hence `wrapping_add`).
    let b: [__m512; 4] =
        std::array::from_fn(|v| _mm512_maskz_loadu_ps(masks[v], bias.wrapping_add(16 * v)));
    let mut acc = [b; MR];
    for k in 0..fin {
        if !ahead.is_null() {
            for v in 0..4 {
                _mm_prefetch::<_MM_HINT_T0>(ahead.add(k * CHUNK + 16 * v).cast());
            }
        }
        let wk: [__m512; 4] = std::array::from_fn(|v| _mm512_loadu_ps(w.add(k * CHUNK + 16 * v)));
        for (r, a) in acc.iter_mut().enumerate() {
            let xr = _mm512_set1_ps(*x.add(r * fin + k));
            for v in 0..4 {
                a[v] = _mm512_fmadd_ps(xr, wk[v], a[v]);
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        for v in 0..4 {
            let val = if relu {
                _mm512_max_ps(a[v], _mm512_setzero_ps())
            } else {
                a[v]
            };
            _mm512_mask_storeu_ps(out.wrapping_add(r * fout + 16 * v), masks[v], val);
        }
    }
}
