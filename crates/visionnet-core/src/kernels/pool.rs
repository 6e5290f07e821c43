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
                // In an AVX-512 frame the select below is 16 lanes of compare and blend.
                for &row in rows {
                    running_max_into(dst, &src[row * plane..(row + 1) * plane]);
                }
            });
    }
    Array4::from_shape_vec((n_targets, c, h, w), out)
        .map_err(|e| Error::invalid("max_over_agents", e.to_string()))
}

/// The rows of each of `count` groups, from the groups of the rows in order (non-decreasing,
/// each below `count`): group `g`'s rows are `ranges[g]`, empty for a group without rows.
pub(crate) fn group_ranges(
    groups: impl IntoIterator<Item = usize>,
    count: usize,
) -> Vec<std::ops::Range<usize>> {
    let mut ranges = vec![0..0; count];
    for (i, g) in groups.into_iter().enumerate() {
        ranges[g] = if ranges[g].is_empty() {
            i..i + 1
        } else {
            ranges[g].start..i + 1
        };
    }
    ranges
}

/// `dst = max(dst, src)` elementwise, the running max of Eq. 16: `v` where `v > d` or `v` is
/// NaN (NaN propagates, as in torch), else `d`; in an AVX-512 frame, where the select is 16
/// lanes of compare and blend.
pub(crate) fn running_max_into(dst: &mut [f32], src: &[f32]) {
    super::wide(|| {
        for (d, &v) in dst.iter_mut().zip(src) {
            *d = if v > *d || v.is_nan() { v } else { *d };
        }
    })
}

#[cfg(test)]
mod tests {
    use super::max_over_agents;
    use ndarray::Array4;

    #[test]
    fn max_is_over_each_targets_rows_from_zero_and_propagates_nan() {
        // 3 pairs of 1 x 2 x 17 maps (17 = one full 16-lane block and a tail), 3 targets:
        // target 0 has rows 0 and 2, target 1 none, target 2 row 1.
        let mut maps = Array4::<f32>::from_shape_fn((3, 1, 2, 17), |(p, _, y, x)| {
            (p as f32 - 0.5) * (1.0 + (y * 17 + x) as f32) * if x % 2 == 0 { 1.0 } else { -1.0 }
        });
        maps[[2, 0, 1, 16]] = f32::NAN;
        maps[[0, 0, 0, 3]] = f32::NAN;
        let out = max_over_agents(maps.view(), &[0, 2, 0], 3).unwrap();
        for y in 0..2 {
            for x in 0..17 {
                let nan = (y, x) == (1, 16) || (y, x) == (0, 3);
                let want = maps[[0, 0, y, x]].max(maps[[2, 0, y, x]]).max(0.0);
                let got = out[[0, 0, y, x]];
                assert!(
                    if nan { got.is_nan() } else { got == want },
                    "target 0 at ({y}, {x}): {got}"
                );
                assert_eq!(out[[1, 0, y, x]], 0.0);
                assert_eq!(out[[2, 0, y, x]], maps[[1, 0, y, x]].max(0.0));
            }
        }
        assert!(max_over_agents(maps.view(), &[0, 3, 0], 3).is_err());
        assert!(max_over_agents(maps.view(), &[0, 0], 3).is_err());
    }
}
