//! Losses of SPEC §6 over a batch of `N` targets (sums in f64):
//!
//! - `L_r = Σ valid (Ô - O_gt)² / (N H W T)` (Eq. 22)
//! - `L_d = Σ valid |O_gt ⊙ M_c ⊙ D| / (N H W T)` (Eq. 23)
//! - `L = α L_r + β L_d` (Eq. 24)
//! - `L_ce`: mean over valid steps of the cross-entropy between the spatial softmax of the
//!   logits and `O_gt` normalised to sum 1 over the grid.
//!
//! `total = L + λ_ce L_ce` is the default training objective.

use ndarray::{ArrayView2, ArrayView4, Axis};
use rayon::prelude::*;
use serde::Serialize;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::inputs::GroundTruth;
use crate::model::Outputs;

/// The four losses and the training objective.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Losses {
    pub l_r: f64,
    pub l_d: f64,
    pub l: f64,
    pub l_ce: f64,
    pub total: f64,
}

fn check(name: &str, got: &[usize], expected: &[usize]) -> Result<()> {
    if got == expected {
        Ok(())
    } else {
        Err(Error::shape(name, expected, got))
    }
}

/// Per-(target, step) sums of `f` over the grid, in a fixed order.
fn per_step_sums(n: usize, t: usize, f: impl Fn(usize, usize) -> f64 + Sync) -> Vec<f64> {
    (0..n * t)
        .into_par_iter()
        .map(|k| f(k / t, k % t))
        .collect()
}

/// `L_r` of Eq. 22.
pub fn reconstruction_loss(
    ogm_hat: ArrayView4<f32>,
    ogm_gt: ArrayView4<f32>,
    valid: ArrayView2<f32>,
) -> Result<f64> {
    let sh = ogm_gt.shape();
    check("ogm_hat", ogm_hat.shape(), sh)?;
    check("valid", valid.shape(), &sh[..2])?;
    let sums = per_step_sums(sh[0], sh[1], |i, s| {
        if valid[[i, s]] == 0.0 {
            return 0.0;
        }
        let a = ogm_hat.index_axis(Axis(0), i);
        let b = ogm_gt.index_axis(Axis(0), i);
        let w = f64::from(valid[[i, s]]);
        a.index_axis(Axis(0), s)
            .iter()
            .zip(b.index_axis(Axis(0), s).iter())
            .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
            .sum::<f64>()
            * w
    });
    Ok(sums.iter().sum::<f64>() / sh.iter().product::<usize>() as f64)
}

/// `L_d` of Eq. 23.
pub fn interactive_loss(
    ogm_gt: ArrayView4<f32>,
    mask: ArrayView4<f32>,
    gdas: ArrayView4<f32>,
    valid: ArrayView2<f32>,
) -> Result<f64> {
    let sh = ogm_gt.shape();
    check("mask", mask.shape(), sh)?;
    check("gdas", gdas.shape(), sh)?;
    check("valid", valid.shape(), &sh[..2])?;
    let sums = per_step_sums(sh[0], sh[1], |i, s| {
        if valid[[i, s]] == 0.0 {
            return 0.0;
        }
        let g = ogm_gt.index_axis(Axis(0), i);
        let m = mask.index_axis(Axis(0), i);
        let d = gdas.index_axis(Axis(0), i);
        let w = f64::from(valid[[i, s]]);
        ndarray::Zip::from(&g.index_axis(Axis(0), s))
            .and(&m.index_axis(Axis(0), s))
            .and(&d.index_axis(Axis(0), s))
            .fold(0.0f64, |acc, &g, &m, &d| acc + f64::from(g * m * d).abs())
            * w
    });
    Ok(sums.iter().sum::<f64>() / sh.iter().product::<usize>() as f64)
}

/// `L_ce` of SPEC §6.
pub fn cross_entropy_loss(
    logits: ArrayView4<f32>,
    ogm_gt: ArrayView4<f32>,
    valid: ArrayView2<f32>,
) -> Result<f64> {
    let sh = ogm_gt.shape();
    check("logits", logits.shape(), sh)?;
    check("valid", valid.shape(), &sh[..2])?;
    let sums = per_step_sums(sh[0], sh[1], |i, s| {
        let w = f64::from(valid[[i, s]]);
        if w == 0.0 {
            return 0.0;
        }
        let z = logits.index_axis(Axis(0), i);
        let z = z.index_axis(Axis(0), s);
        let q = ogm_gt.index_axis(Axis(0), i);
        let q = q.index_axis(Axis(0), s);
        let max = z.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)) as f64;
        let log_sum = z
            .iter()
            .map(|&v| (f64::from(v) - max).exp())
            .sum::<f64>()
            .ln()
            + max;
        let q_sum = q.iter().map(|&v| f64::from(v)).sum::<f64>().max(1e-12);
        let ce: f64 = z
            .iter()
            .zip(q.iter())
            .map(|(&zv, &qv)| -(f64::from(qv) / q_sum) * (f64::from(zv) - log_sum))
            .sum();
        w * ce
    });
    let valid_sum: f64 = valid.iter().map(|&v| f64::from(v)).sum();
    Ok(sums.iter().sum::<f64>() / valid_sum.max(1.0))
}

/// All losses of a forward pass against its ground truth.
pub fn losses(config: &Config, outputs: &Outputs, truth: &GroundTruth) -> Result<Losses> {
    let valid = truth.valid.view();
    let l_r = reconstruction_loss(outputs.ogm.view(), truth.ogm.view(), valid)?;
    let l_d = match (&outputs.mask, &outputs.gdas) {
        (Some(m), Some(d)) => {
            interactive_loss(truth.ogm_for_gdas().view(), m.view(), d.view(), valid)?
        }
        _ => 0.0,
    };
    let l = config.alpha * l_r + config.beta * l_d;
    let l_ce = cross_entropy_loss(outputs.logits.view(), truth.ogm.view(), valid)?;
    Ok(Losses {
        l_r,
        l_d,
        l,
        l_ce,
        total: l + config.lambda_ce * l_ce,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, Array4};

    /// Where the predicted maps are moved (`future_frame`), `L_r` and `L_ce` read `ogm` and
    /// `L_d` reads the target-frame copy `ogm_d`.
    #[test]
    fn l_d_reads_the_target_frame_copy() {
        let shape = (2, 3, 8, 8);
        let ramp = |k: f32| {
            Array4::from_shape_fn(shape, |(i, t, h, w)| {
                k * ((i + 2 * t + 3 * h + 5 * w) % 7) as f32 / 7.0
            })
        };
        let outputs = Outputs {
            logits: ramp(1.0),
            ogm: ramp(1.0).mapv(|v| 1.0 / (1.0 + (-v).exp())),
            gdas: Some(ramp(-1.0)),
            mask: Some(ramp(0.5)),
        };
        let valid = Array2::from_elem((2, 3), 1.0f32);
        let mut config = Config::compact();
        config.grid = 8;
        let (moved, target) = (ramp(0.3), ramp(0.9));
        let plain = GroundTruth {
            ogm: moved.clone(),
            valid: valid.clone(),
            ogm_d: None,
        };
        let split = GroundTruth {
            ogm: moved,
            valid: valid.clone(),
            ogm_d: Some(target.clone()),
        };
        let only_target = GroundTruth {
            ogm: target,
            valid,
            ogm_d: None,
        };
        let (a, b, c) = (
            losses(&config, &outputs, &plain).unwrap(),
            losses(&config, &outputs, &split).unwrap(),
            losses(&config, &outputs, &only_target).unwrap(),
        );
        assert_eq!(a.l_r, b.l_r);
        assert_eq!(a.l_ce, b.l_ce);
        assert_eq!(b.l_d, c.l_d);
        assert_ne!(a.l_d, b.l_d);
    }
}
