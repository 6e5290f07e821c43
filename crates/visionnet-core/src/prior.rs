//! The constant-velocity prior on the predicted maps (config `cv_prior`, format_version 4;
//! docs/DESIGN.md, "A constant-velocity prior on the logits").
//!
//! For target `i` and future step `t` (1-based), with `s_i` its last observed step
//! `p_T - p_{T-1}` in its own frame, the logits of `Decode_p` gain
//!
//! ```text
//! log N(cell; t s_i, σ_t²) + const = -|cell - t s_i|² / (2 σ_t²),   σ_t² = (g t)² + c²/4
//! ```
//!
//! with `g` the config's `cv_prior` (metres per step) and `c` the cell side: a Gaussian
//! log-density centred where constant velocity puts the target. The softmax of the sum is the
//! network's map times that Gaussian, so an all-zero network output decodes to constant
//! velocity, and the network learns how the future departs from it (slowing down, turning,
//! making room) in the target frame, where its input and output maps stay aligned cell for cell.
//! The `c²/4` keeps the first steps' Gaussian at least half a cell wide, so the decoder's
//! expectation over cells is not biased by the lattice.
//!
//! `s_i` comes from the network inputs themselves: the motion-state features of the target's
//! own pair hold its position at `T - 1` in its frame, `(x / E, y / E)`, and its position at
//! `T` is the origin. So the prior is a function of what the network reads, and the reference
//! computes the same from the same `f32` features.

use ndarray::{Array4, ArrayView3};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::frame::Grid;

/// Each target's last observed step in its own frame, from the features of its own pair
/// (`features[self_pair[i], T_obs - 2, 0..2]` times the extent, negated).
pub fn last_steps(
    config: &Config,
    features: ArrayView3<f32>,
    self_pair: &[usize],
) -> Result<Vec<[f64; 2]>> {
    let t_obs = config.t_obs;
    if t_obs < 2 {
        return Err(Error::Config(format!(
            "cv_prior needs two observed steps, t_obs = {t_obs}"
        )));
    }
    let e = config.extent_m;
    self_pair
        .iter()
        .enumerate()
        .map(|(i, &row)| {
            if row >= features.shape()[0] {
                return Err(Error::invalid(
                    "self_pair",
                    format!(
                        "target {i} points at pair {row}, there are {}",
                        features.shape()[0]
                    ),
                ));
            }
            let x = features[[row, t_obs - 2, 0]] as f64 * e;
            let y = features[[row, t_obs - 2, 1]] as f64 * e;
            Ok([-x, -y])
        })
        .collect()
}

/// Adds the prior to `logits` `[N, T, H, W]` in place (`steps[i]`: target `i`'s last
/// observed step, local metres). Separable: the squared distance is a row term plus a column
/// term, each computed once per target and step.
pub fn add_cv_prior(
    config: &Config,
    g: f64,
    logits: &mut Array4<f32>,
    steps: &[[f64; 2]],
) -> Result<()> {
    let (n, t, h, w) = logits.dim();
    if n != steps.len() {
        return Err(Error::shape("cv_prior: targets", &[steps.len()], &[n]));
    }
    let grid = Grid::future(config);
    if (h, w) != (grid.size, grid.size) {
        return Err(Error::shape(
            "cv_prior: logits",
            &[n, t, grid.size, grid.size],
            logits.shape(),
        ));
    }
    let c = grid.cell;
    let mut rows = vec![0.0f64; h];
    let mut cols = vec![0.0f64; w];
    for (i, s) in steps.iter().enumerate() {
        for k in 0..t {
            let tf = (k + 1) as f64;
            let inv = 1.0 / (2.0 * ((g * tf).powi(2) + 0.25 * c * c));
            let (cx, cy) = (tf * s[0], tf * s[1]);
            for (r, v) in rows.iter_mut().enumerate() {
                *v = (grid.row_centre(r) - cx).powi(2) * inv;
            }
            for (q, v) in cols.iter_mut().enumerate() {
                *v = (grid.col_centre(q) - cy).powi(2) * inv;
            }
            let mut map = logits.slice_mut(ndarray::s![i, k, .., ..]);
            for (r, mut line) in map.rows_mut().into_iter().enumerate() {
                for (q, v) in line.iter_mut().enumerate() {
                    *v -= (rows[r] + cols[q]) as f32;
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::decode_positions;

    /// With zero network logits the prior alone decodes to constant velocity, step by step, to
    /// a small fraction of a cell wherever the path stays a window inside the grid.
    #[test]
    fn the_prior_alone_decodes_to_constant_velocity() -> Result<()> {
        let config = Config {
            cv_prior: Some(0.1),
            ..Config::compact()
        };
        let steps = [[0.5, 0.0], [0.31, -0.12], [0.0, 0.0], [-0.2, 0.4]];
        let (t, g) = (config.t_future(), config.grid);
        let mut logits = Array4::<f32>::zeros((steps.len(), t, g, g));
        add_cv_prior(&config, 0.1, &mut logits, &steps)?;
        let got = decode_positions(&config, logits.view());
        let grid = Grid::future(&config);
        for (i, s) in steps.iter().enumerate() {
            for k in 0..t {
                let want = [(k + 1) as f64 * s[0], (k + 1) as f64 * s[1]];
                if !(grid.contains([want[0] - 1.0, want[1] - 1.0])
                    && grid.contains([want[0] + 1.0, want[1] + 1.0]))
                {
                    continue;
                }
                for d in 0..2 {
                    let e = (got[[i, k, d]] - want[d]).abs();
                    assert!(
                        e < 0.02 * grid.cell,
                        "target {i} step {k}: {:?} vs {want:?}",
                        got.slice(ndarray::s![i, k, ..])
                    );
                }
            }
        }
        Ok(())
    }

    /// The step is read from the target's own pair at `T - 1`, negated and scaled by `E`.
    #[test]
    fn the_last_step_comes_from_the_targets_own_features() -> Result<()> {
        let config = Config::compact();
        let mut f = ndarray::Array3::<f32>::zeros((3, config.t_obs, 6));
        f[[2, config.t_obs - 2, 0]] = -0.5 / 16.0;
        f[[2, config.t_obs - 2, 1]] = 0.25 / 16.0;
        let s = last_steps(&config, f.view(), &[2])?;
        assert!(
            (s[0][0] - 0.5).abs() < 1e-7 && (s[0][1] + 0.25).abs() < 1e-7,
            "{s:?}"
        );
        assert!(last_steps(&config, f.view(), &[3]).is_err());
        Ok(())
    }
}
