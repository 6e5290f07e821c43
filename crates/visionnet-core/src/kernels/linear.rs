//! Fully connected layer with PyTorch `Linear` semantics: input `[B, in]`, weight
//! `[out, in]`, optional bias `[out]`, output `[B, out] = x · W^T + b`.
//!
//! The weight is stored transposed (`[in, out]`) once; the batch is split into fixed blocks
//! of rows, one GEMM per block, so the result does not depend on the number of threads.

use ndarray::{Array1, Array2, ArrayView2};
use rayon::prelude::*;

use super::gemm::sgemm;
use crate::error::{Error, Result};

/// Batch rows per rayon task.
const ROWS_PER_TASK: usize = 16;

/// A linear layer with its weights packed once.
#[derive(Debug, Clone)]
pub struct Linear {
    name: String,
    /// `W^T` as `[in, out]`, row-major.
    weight_t: Vec<f32>,
    bias: Option<Vec<f32>>,
    in_features: usize,
    out_features: usize,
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
        Ok(Linear {
            name: name.to_string(),
            weight_t: weight.t().as_standard_layout().iter().copied().collect(),
            bias: bias.map(|b| b.to_vec()),
            in_features,
            out_features,
        })
    }

    /// Input features.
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
        Array2::from_shape_vec((batch, fout), out)
            .map_err(|e| Error::invalid(&self.name, e.to_string()))
    }
}
