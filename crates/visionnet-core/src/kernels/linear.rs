//! Fully connected layer with PyTorch `Linear` semantics: input `[B, in]`, weight
//! `[out, in]`, optional bias `[out]`, output `[B, out] = x · W^T + b`.
//!
//! The K-nets' layers are short and very wide (`48 -> 4096` or `-> 16384`) on a few dozen
//! rows, where a general GEMM repacks the whole weight per call and the output makes a second
//! pass for the ReLU. So the layer has its own kernel: the weight is packed once as column
//! chunks of 64 outputs, `[chunk][in][64]`; one task per run of chunks computes every row of
//! them, a few rows x 64 outputs in registers (6 rows on 16 lanes at AVX-512, 3 rows on 8
//! lanes at AVX2 + FMA, one row of 32 outputs at a time at the portable level, where the
//! compiler vectorises for the baseline target), the bias and the ReLU applied before the one
//! store. Each output is `b + sum_k x_k w_k` in the order of `k`, whatever the thread count,
//! so the AVX-512 and AVX2 levels give the same bits (both fuse the multiply-add; the
//! portable level rounds the product first).

use ndarray::{Array1, Array2, ArrayView2};
use rayon::prelude::*;

use super::plan::LinearAlgorithm;
use crate::error::{Error, Result};

/// Outputs per packed column chunk (four 16-lane or eight 8-lane vectors).
const CHUNK: usize = 64;

/// Column chunks per task.
const CHUNKS_PER_TASK: usize = 8;

/// A linear layer with its weights packed once.
#[derive(Debug, Clone)]
pub struct Linear {
    name: String,
    bias: Option<Vec<f32>>,
    in_features: usize,
    out_features: usize,
    /// The plan's algorithm ([`super::plan::linear`]).
    algorithm: LinearAlgorithm,
    /// The weight as `[chunk][in][CHUNK]` (the last chunk zero-padded).
    packed: Vec<f32>,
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
        Self::at_level(name, weight, bias, super::isa::level())
    }

    /// [`Self::new`] with the kernel of level `isa` (at most the CPU's).
    fn at_level(
        name: &str,
        weight: Array2<f32>,
        bias: Option<Array1<f32>>,
        isa: super::Isa,
    ) -> Result<Self> {
        let (out_features, in_features) = weight.dim();
        let algorithm = super::plan::linear(isa);
        let chunks = out_features.div_ceil(CHUNK);
        let mut packed = vec![0.0f32; chunks * in_features * CHUNK];
        for ((o, i), &v) in weight.indexed_iter() {
            packed[((o / CHUNK) * in_features + i) * CHUNK + o % CHUNK] = v;
        }
        Ok(Linear {
            name: name.to_string(),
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
        let out = self.forward_packed(x, batch, relu);
        Array2::from_shape_vec((batch, self.out_features), out)
            .map_err(|e| Error::invalid(&self.name, e.to_string()))
    }

    /// The packed kernel (see the module note) of the plan's level on `batch` contiguous
    /// rows `x`.
    fn forward_packed(&self, x: &[f32], batch: usize, relu: bool) -> Vec<f32> {
        let (fin, fout) = (self.in_features, self.out_features);
        let len = batch * fout;
        let mut out: Vec<f32> = Vec::with_capacity(len);
        if len == 0 {
            return out;
        }
        let dst = super::SharedMut(out.as_mut_ptr());
        let packed = &self.packed;
        let chunks = fout.div_ceil(CHUNK);
        // Rows per register tile: 6 x 4 accumulators of 16 lanes, 3 x 4 of 8 (a half chunk
        // at a time), one row at the portable level.
        let tile_rows = match self.algorithm {
            LinearAlgorithm::PackedAvx512 => 6,
            LinearAlgorithm::PackedAvx2 => 3,
            LinearAlgorithm::Packed => 1,
        };
        (0..chunks.div_ceil(CHUNKS_PER_TASK))
            .into_par_iter()
            .for_each(|task| {
                let first = task * CHUNKS_PER_TASK;
                for chunk in first..(first + CHUNKS_PER_TASK).min(chunks) {
                    let j0 = chunk * CHUNK;
                    let valid = CHUNK.min(fout - j0);
                    let mut bias = [0.0f32; CHUNK];
                    if let Some(b) = &self.bias {
                        bias[..valid].copy_from_slice(&b[j0..j0 + valid]);
                    }
                    let wp = &packed[chunk * fin * CHUNK..(chunk + 1) * fin * CHUNK];
                    // The next chunk's weights, fetched into the cache while the first tile
                    // of this one runs (they come from L3 or memory: 0.8 to 3 MiB a layer).
                    let next = packed.get((chunk + 1) * fin * CHUNK..(chunk + 2) * fin * CHUNK);
                    let mut r0 = 0;
                    while r0 < batch {
                        let rows = tile_rows.min(batch - r0);
                        let tile = Tile {
                            x: x[r0 * fin..(r0 + rows) * fin].as_ptr(),
                            fin,
                            w: wp.as_ptr(),
                            ahead: match next {
                                Some(n) if r0 == 0 => n.as_ptr(),
                                _ => std::ptr::null(),
                            },
                            bias: &bias,
                            // SAFETY: row `r0`, column `j0` is inside `out`'s `len` floats.
                            out: unsafe { dst.get().add(r0 * fout + j0) },
                            fout,
                            valid,
                            relu,
                        };
                        // SAFETY: the plan's level is one the CPU has; rows `r0..r0 + rows`
                        // of `x` and the chunk's weights are in bounds; this task alone
                        // writes columns `j0..j0 + valid` of those rows, and the tasks
                        // together write every output.
                        unsafe { tile.run(self.algorithm, rows) };
                        r0 += rows;
                    }
                }
            });
        // SAFETY: every row's every column was written by one task.
        unsafe { out.set_len(len) };
        out
    }
}

/// One register tile of the packed kernel: `rows` rows x [`CHUNK`] outputs (the first `valid`
/// of them stored), `out[r][j] = bias[j] + sum_k x[r][k] w[k][j]` (ReLU'd when `relu`), `x`
/// rows `fin` apart, `w` the chunk's packed `[fin][CHUNK]`, `out` rows `fout` apart. Unless
/// `ahead` is null, the `fin * CHUNK` floats there (the next chunk's weights) are prefetched
/// along the way, a row of them per `k`.
struct Tile<'a> {
    x: *const f32,
    fin: usize,
    w: *const f32,
    ahead: *const f32,
    bias: &'a [f32; CHUNK],
    out: *mut f32,
    fout: usize,
    valid: usize,
    relu: bool,
}

impl Tile<'_> {
    /// The tile of `rows` rows at `algorithm`'s level.
    ///
    /// # Safety
    /// The level's features must be available; `x` holds `rows` rows, `w` (and `ahead`, if
    /// not null) `fin * CHUNK` floats, `out` the `valid` columns of every row; `rows` is at
    /// most the level's tile rows (6, 3, 1).
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
    unsafe fn run(&self, algorithm: LinearAlgorithm, rows: usize) {
        macro_rules! rows {
            ($f:ident, $($m:literal),*) => {
                match rows {
                    $($m => $f::<$m>(self),)*
                    _ => unreachable!("at most the level's rows a tile"),
                }
            };
        }
        match algorithm {
            #[cfg(target_arch = "x86_64")]
            LinearAlgorithm::PackedAvx512 => rows!(tile_avx512, 1, 2, 3, 4, 5, 6),
            #[cfg(target_arch = "x86_64")]
            LinearAlgorithm::PackedAvx2 => rows!(tile_avx2, 1, 2, 3),
            #[cfg(not(target_arch = "x86_64"))]
            LinearAlgorithm::PackedAvx512 | LinearAlgorithm::PackedAvx2 => {
                unreachable!("x86-64 levels only on x86-64")
            }
            LinearAlgorithm::Packed => tile_portable(self),
        }
    }

    /// Stores the `CHUNK` sums of row `r` from `sums` (the first `valid`), ReLU'd when `relu`.
    ///
    /// # Safety
    /// `out` must hold the `valid` columns of row `r`.
    #[inline(always)]
    unsafe fn store_row(&self, r: usize, sums: &[f32; CHUNK]) {
        let dst = std::slice::from_raw_parts_mut(self.out.add(r * self.fout), self.valid);
        for (d, &v) in dst.iter_mut().zip(sums) {
            *d = if self.relu { v.max(0.0) } else { v };
        }
    }
}

/// The portable tile: one row, a half chunk of 32 sums at a time (eight 4-lane registers on
/// the x86-64 baseline), plain multiply and add.
///
/// # Safety
/// As [`Tile::run`] with one row.
unsafe fn tile_portable(t: &Tile) {
    const HALF: usize = CHUNK / 2;
    let mut sums = [0.0f32; CHUNK];
    for h in 0..2 {
        let mut acc: [f32; HALF] = t.bias[h * HALF..(h + 1) * HALF]
            .try_into()
            .expect("a half chunk");
        for k in 0..t.fin {
            let xk = *t.x.add(k);
            let wk = std::slice::from_raw_parts(t.w.add(k * CHUNK + h * HALF), HALF);
            for (a, &w) in acc.iter_mut().zip(wk) {
                *a += xk * w;
            }
        }
        sums[h * HALF..(h + 1) * HALF].copy_from_slice(&acc);
    }
    t.store_row(0, &sums);
}

/// The AVX2 + FMA tile: `MR` rows x 64 outputs as two halves of 4 x 8 lanes (12
/// accumulators, one weight vector and `MR` broadcasts in the 16 registers); plain stores
/// of whole chunks, the partial last chunk through the scalar [`Tile::store_row`].
///
/// # Safety
/// As [`Tile::run`]; AVX2 and FMA must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const MR: usize>(t: &Tile) {
    use std::arch::x86_64::*;
    for h in 0..2 {
        let col = h * CHUNK / 2;
        let b: [__m256; 4] =
            std::array::from_fn(|v| _mm256_loadu_ps(t.bias.as_ptr().add(col + 8 * v)));
        let mut acc = [b; MR];
        for k in 0..t.fin {
            if h == 0 && !t.ahead.is_null() {
                for v in 0..4 {
                    _mm_prefetch::<_MM_HINT_T0>(t.ahead.add(k * CHUNK + 16 * v).cast());
                }
            }
            let xr: [__m256; MR] = std::array::from_fn(|r| _mm256_set1_ps(*t.x.add(r * t.fin + k)));
            for v in 0..4 {
                let wv = _mm256_loadu_ps(t.w.add(k * CHUNK + col + 8 * v));
                for (a, &x) in acc.iter_mut().zip(&xr) {
                    a[v] = _mm256_fmadd_ps(x, wv, a[v]);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            for (v, &a) in a.iter().enumerate() {
                let val = if t.relu {
                    _mm256_max_ps(a, _mm256_setzero_ps())
                } else {
                    a
                };
                if t.valid == CHUNK {
                    _mm256_storeu_ps(t.out.add(r * t.fout + col + 8 * v), val);
                } else {
                    // The partial last chunk: the lanes that are columns, one by one.
                    let mut lanes = [0.0f32; 8];
                    _mm256_storeu_ps(lanes.as_mut_ptr(), val);
                    for (l, &x) in lanes.iter().enumerate() {
                        if col + 8 * v + l < t.valid {
                            *t.out.add(r * t.fout + col + 8 * v + l) = x;
                        }
                    }
                }
            }
        }
    }
}

/// The AVX-512 tile: `MR` rows x 64 outputs as 4 x 16 lanes, masked stores past `valid`.
///
/// # Safety
/// As [`Tile::run`]; AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512<const MR: usize>(t: &Tile) {
    let Tile {
        x,
        fin,
        w,
        ahead,
        fout,
        valid,
        relu,
        ..
    } = *t;
    let (bias, out) = (t.bias.as_ptr(), t.out);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::isa::{detected, Isa};

    /// Every level the CPU has, in one process, against an f64 evaluation, on shapes with a
    /// partial last chunk and a partial last tile, bias or none, ReLU or none: within 1e-5
    /// relative to the sum of `|x_k w_k|`; the AVX2 and AVX-512 tiles (the same fused
    /// multiply-adds in the same order) to the bit.
    #[test]
    fn every_level_matches_the_formula() {
        let lcg = |seed: u32, n: usize| -> Vec<f32> {
            let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
            (0..n)
                .map(|_| {
                    s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
                })
                .collect()
        };
        for (batch, fin, fout, bias, relu) in [
            (1, 48, 96, true, false),
            (7, 12, 10, false, true),
            (38, 48, 4096, true, true),
            (13, 5, 130, true, false),
        ] {
            let w = Array2::from_shape_vec((fout, fin), lcg(1, fout * fin)).unwrap();
            let b = bias.then(|| Array1::from(lcg(2, fout)));
            let x = Array2::from_shape_vec((batch, fin), lcg(3, batch * fin)).unwrap();
            let mut fused_levels: Vec<Vec<f32>> = Vec::new();
            for isa in Isa::ALL.into_iter().filter(|&isa| isa <= detected()) {
                let layer = Linear::at_level("fc", w.clone(), b.clone(), isa).unwrap();
                let got = layer.forward_with(x.view(), relu).unwrap();
                for r in 0..batch {
                    for o in 0..fout {
                        let mut sum = b.as_ref().map_or(0.0, |b| b[o] as f64);
                        let mut scale = sum.abs();
                        for k in 0..fin {
                            let p = x[[r, k]] as f64 * w[[o, k]] as f64;
                            sum += p;
                            scale += p.abs();
                        }
                        let want = if relu { sum.max(0.0) } else { sum };
                        let err = (got[[r, o]] as f64 - want).abs();
                        assert!(
                            err <= 1e-5 * scale.max(1e-3),
                            "{isa} {batch}x{fin}->{fout} [{r}, {o}]: {} against {want}",
                            got[[r, o]]
                        );
                    }
                }
                if isa != Isa::Portable {
                    fused_levels.push(got.into_raw_vec_and_offset().0);
                }
            }
            if let [a, b] = &fused_levels[..] {
                assert!(
                    a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "avx2 and avx512 differ at {batch}x{fin}->{fout}"
                );
            }
        }
    }
}
