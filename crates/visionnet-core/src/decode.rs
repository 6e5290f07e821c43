//! Decoding predicted OGM logits into positions (SPEC §7).
//!
//! Per target and future step: the argmax cell of the logits (pre-sigmoid, `[N, T, H, W]`),
//! then the expectation of the softmax of the logits over the `decode_window x decode_window`
//! cells centred there (cells cut by the border are left out), with cell centres from Eq. 2.
//! The result is in each target's frame; [`decode_world`] maps it back to the world.

use ndarray::{Array3, ArrayView2, ArrayView4};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::frame::{Grid, TargetFrame};

/// Soft-argmax of one `H x W` logit map around its argmax; local metres.
pub fn decode_map(grid: &Grid, window: usize, logits: ArrayView2<f32>) -> [f64; 2] {
    let (rows, cols) = logits.dim();
    let mut best = (0, 0);
    let mut best_v = f32::NEG_INFINITY;
    for ((h, w), &v) in logits.indexed_iter() {
        // NaN never wins; ties go to the first cell in row-major order.
        if v > best_v {
            best_v = v;
            best = (h, w);
        }
    }
    if !best_v.is_finite() {
        // All -inf or NaN: no information, answer the argmax cell's centre.
        return grid.centre(best.0, best.1);
    }
    let r = window / 2;
    let h_range = best.0.saturating_sub(r)..(best.0 + r + 1).min(rows);
    let w_range = best.1.saturating_sub(r)..(best.1 + r + 1).min(cols);
    let (mut sum, mut sx, mut sy) = (0.0f64, 0.0f64, 0.0f64);
    for h in h_range {
        for w in w_range.clone() {
            let v = logits[[h, w]];
            if v.is_nan() {
                continue;
            }
            let e = ((v - best_v) as f64).exp();
            sum += e;
            sx += e * grid.row_centre(h);
            sy += e * grid.col_centre(w);
        }
    }
    [sx / sum, sy / sum]
}

/// Decodes logits `[N, T, H, W]` into target-frame positions `[N, T, 2]`.
pub fn decode_positions(config: &Config, logits: ArrayView4<f32>) -> Array3<f64> {
    let grid = Grid::new(config);
    let (n, t, _, _) = logits.dim();
    let mut out = Array3::<f64>::zeros((n, t, 2));
    for i in 0..n {
        for s in 0..t {
            let q = decode_map(
                &grid,
                config.decode_window,
                logits.slice(ndarray::s![i, s, .., ..]),
            );
            out[[i, s, 0]] = q[0];
            out[[i, s, 1]] = q[1];
        }
    }
    out
}

/// Decodes logits `[N, T, H, W]` and maps each target's positions to the world.
pub fn decode_world(
    config: &Config,
    logits: ArrayView4<f32>,
    frames: &[TargetFrame],
) -> Result<Vec<Vec<[f64; 2]>>> {
    let (n, t, h, w) = logits.dim();
    if n != frames.len() || h != config.grid || w != config.grid {
        return Err(Error::shape(
            "logits",
            &[frames.len(), t, config.grid, config.grid],
            &[n, t, h, w],
        ));
    }
    let local = decode_positions(config, logits);
    Ok(frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            (0..t)
                .map(|s| f.to_world([local[[i, s, 0]], local[[i, s, 1]]]))
                .collect()
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::draw_ogm;
    use ndarray::Array4;
    use proptest::prelude::*;

    fn render(config: &Config, points: &[[f64; 2]]) -> Array4<f32> {
        let grid = Grid::new(config);
        let mut maps = Array4::<f32>::zeros((1, points.len(), grid.size, grid.size));
        for (s, &q) in points.iter().enumerate() {
            let mut slice = maps.slice_mut(ndarray::s![0, s, .., ..]);
            draw_ogm(&grid, slice.as_slice_mut().unwrap(), q);
        }
        maps
    }

    proptest! {
        #[test]
        fn decoding_a_rendered_ogm_returns_the_track(x0 in -3.0..3.0f64, y0 in -3.0..3.0f64,
                                                     vx in -0.6..0.6f64, vy in -0.6..0.6f64) {
            let config = Config::compact();
            let points: Vec<[f64; 2]> =
                (1..=12).map(|t| [x0 + vx * t as f64, y0 + vy * t as f64]).collect();
            let logits = render(&config, &points).mapv(|v| v.max(1e-6).ln());
            let local = decode_positions(&config, logits.view());
            let tenth = 0.1 * config.cell_m();
            let grid = Grid::new(&config);
            // Blobs cut by the border are biased; keep steps at least a window inside.
            let inside = |q: &[f64; 2]| {
                grid.contains([q[0] - 1.0, q[1] - 1.0]) && grid.contains([q[0] + 1.0, q[1] + 1.0])
            };
            for (s, q) in points.iter().enumerate().filter(|(_, q)| inside(q)) {
                prop_assert!((local[[0, s, 0]] - q[0]).abs() < tenth, "{:?} {:?}", q, local);
                prop_assert!((local[[0, s, 1]] - q[1]).abs() < tenth);
            }
            let frames = [TargetFrame::new([5.0, -2.0], 0.7)];
            let world = decode_world(&config, logits.view(), &frames).unwrap();
            let back = frames[0].to_local(world[0][3]);
            prop_assert!((back[0] - local[[0, 3, 0]]).abs() < 1e-9);
        }
    }

    #[test]
    fn border_cells_are_left_out() {
        let config = Config::compact();
        let grid = Grid::new(&config);
        let mut logits = Array4::<f32>::from_elem((1, 1, 64, 64), -10.0);
        logits[[0, 0, 0, 0]] = 0.0;
        let q = decode_positions(&config, logits.view());
        // The window holds 4 x 4 cells; the corner dominates the soft-argmax.
        assert!((q[[0, 0, 0]] - grid.row_centre(0)).abs() < 0.01);
        assert!((q[[0, 0, 1]] - grid.col_centre(0)).abs() < 0.01);
        assert!(decode_world(&config, logits.view(), &[]).is_err());
    }
}
