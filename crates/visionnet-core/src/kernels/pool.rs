//! Max over agents, the fusion of Eq. 16: for each target `i`,
//! `out[i] = max(0, max over rows p with pair_target[p] == i of maps[p])` elementwise.
//! Input `maps` `[P, C, H, W]` (one row per (target, agent in range) pair), output
//! `[n_targets, C, H, W]`; a target with no rows gives zeros. The `max(0, ·)` is the ReLU of
//! Eq. 16, applied once after the max (the two commute).

use ndarray::{Array4, ArrayView4};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Eq. 16 fusion; one rayon task per target.
pub fn max_over_agents(
    maps: ArrayView4<f32>,
    pair_target: &[usize],
    n_targets: usize,
) -> Result<Array4<f32>> {
    let (p, c, h, w) = maps.dim();
    if pair_target.len() != p {
        return Err(Error::shape(
            "max_over_agents: pair_target",
            &[p],
            &[pair_target.len()],
        ));
    }
    if let Some((row, &t)) = pair_target
        .iter()
        .enumerate()
        .find(|(_, &t)| t >= n_targets)
    {
        return Err(Error::invalid(
            "max_over_agents: pair_target",
            format!("row {row} names target {t}, but there are {n_targets} targets"),
        ));
    }
    let maps = maps.as_standard_layout();
    let src = maps
        .as_slice()
        .ok_or_else(|| Error::invalid("max_over_agents", "maps are not contiguous"))?;
    let plane = c * h * w;
    let mut rows_of: Vec<Vec<usize>> = vec![Vec::new(); n_targets];
    for (row, &t) in pair_target.iter().enumerate() {
        rows_of[t].push(row);
    }
    let mut out = vec![0.0f32; n_targets * plane];
    if plane > 0 {
        out.par_chunks_mut(plane)
            .zip(rows_of.par_iter())
            .for_each(|(dst, rows)| {
                for &row in rows {
                    for (d, &v) in dst.iter_mut().zip(&src[row * plane..(row + 1) * plane]) {
                        // NaN propagates, as in torch.
                        if v > *d || v.is_nan() {
                            *d = v;
                        }
                    }
                }
            });
    }
    Array4::from_shape_vec((n_targets, c, h, w), out)
        .map_err(|e| Error::invalid("max_over_agents", e.to_string()))
}
