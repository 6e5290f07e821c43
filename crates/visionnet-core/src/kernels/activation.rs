//! Elementwise activations, in place on slices, with PyTorch's semantics: `relu`, `sigmoid`
//! (`1 / (1 + exp(-x))`) and `softplus` (beta 1, threshold 20: `x` above 20, else
//! `ln(1 + exp(x))`). Long slices are split into fixed chunks over rayon.

use rayon::prelude::*;

/// Elements per rayon task; shorter slices run on the calling thread.
const CHUNK: usize = 1 << 15;

fn apply(x: &mut [f32], f: impl Fn(f32) -> f32 + Sync) {
    if x.len() <= CHUNK {
        x.iter_mut().for_each(|v| *v = f(*v));
    } else {
        x.par_chunks_mut(CHUNK)
            .for_each(|c| c.iter_mut().for_each(|v| *v = f(*v)));
    }
}

/// `max(x, 0)`; NaN stays NaN, as in torch.
pub fn relu(x: &mut [f32]) {
    apply(x, |v| if v < 0.0 { 0.0 } else { v });
}

/// `1 / (1 + exp(-x))`: exactly 0 or 1 only where f32 rounds it so.
pub fn sigmoid(x: &mut [f32]) {
    apply(x, |v| 1.0 / (1.0 + (-v).exp()));
}

/// `ln(1 + exp(x))`, or `x` where `x > 20` (torch's default threshold).
pub fn softplus(x: &mut [f32]) {
    apply(x, |v| if v > 20.0 { v } else { v.exp().ln_1p() });
}
