//! Folding of an eval-mode `BatchNorm2d` into the convolution before it:
//! `W'[o] = W[o] * g[o] / sqrt(var[o] + eps)` per output channel (dim 0 of a conv weight
//! `[Cout, Cin/groups, kh, kw]`), `b'[o] = (b[o] - mean[o]) * g[o] / sqrt(var[o] + eps) + beta[o]`
//! with `b = 0` when the conv has no bias.

use ndarray::{Array1, Array4, ArrayView1, Axis};

use crate::error::{Error, Result};

/// Folds BatchNorm `(gamma, beta, mean, var, eps)` into a conv `weight` / `bias`;
/// `name` (the BatchNorm's prefix) appears in every error.
#[allow(clippy::too_many_arguments)]
pub fn fold_batchnorm(
    name: &str,
    mut weight: Array4<f32>,
    bias: Option<Array1<f32>>,
    gamma: ArrayView1<f32>,
    beta: ArrayView1<f32>,
    mean: ArrayView1<f32>,
    var: ArrayView1<f32>,
    eps: f32,
) -> Result<(Array4<f32>, Array1<f32>)> {
    let cout = weight.dim().0;
    for (what, v) in [
        ("weight", gamma),
        ("bias", beta),
        ("running_mean", mean),
        ("running_var", var),
    ] {
        if v.len() != cout {
            return Err(Error::shape(format!("{name}.{what}"), &[cout], v.shape()));
        }
    }
    if let Some(b) = &bias {
        if b.len() != cout {
            return Err(Error::shape(
                format!("{name}: conv bias"),
                &[cout],
                b.shape(),
            ));
        }
    }
    if !eps.is_finite() || eps < 0.0 {
        return Err(Error::invalid(
            format!("{name}.eps"),
            format!("{eps} is not a finite non-negative number"),
        ));
    }
    if let Some(o) = var.iter().position(|&v| !v.is_finite() || v + eps <= 0.0) {
        return Err(Error::invalid(
            format!("{name}.running_var"),
            format!("channel {o}: var + eps = {} is not positive", var[o] + eps),
        ));
    }
    let mut folded_bias = Array1::<f32>::zeros(cout);
    for (o, mut w) in weight.axis_iter_mut(Axis(0)).enumerate() {
        let scale = gamma[o] / (var[o] + eps).sqrt();
        w.mapv_inplace(|v| v * scale);
        let b = bias.as_ref().map_or(0.0, |b| b[o]);
        folded_bias[o] = (b - mean[o]) * scale + beta[o];
    }
    Ok((weight, folded_bias))
}
