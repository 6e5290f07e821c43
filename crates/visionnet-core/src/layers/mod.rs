//! Building blocks with weights, loaded by PyTorch `state_dict` prefix: the K-net, the
//! ResNet-18 BasicBlock encoder and the transposed-conv decoder of SPEC §5. BatchNorm is
//! folded into the convolution before it at load.

pub mod decoder;
pub mod encoder;
pub mod knet;
pub(crate) mod region;

pub use decoder::Decoder;
pub use encoder::Encoder;
pub use knet::KNet;

use ndarray::{Array4, ArrayView4, Axis};

use crate::error::{Error, Result};
use crate::kernels::batchnorm::fold_batchnorm;
use crate::kernels::conv::Conv2d;
use crate::kernels::deconv::ConvTranspose2d;
use crate::weights::Vars;

/// PyTorch's BatchNorm2d default epsilon.
pub const BN_EPS: f32 = 1e-5;

/// Geometry of a square convolution.
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec {
    pub cin: usize,
    pub cout: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    pub groups: usize,
}

impl ConvSpec {
    /// A `k x k` convolution with `groups = 1`.
    pub fn new(cin: usize, cout: usize, kernel: usize, stride: usize, padding: usize) -> Self {
        Self {
            cin,
            cout,
            kernel,
            stride,
            padding,
            groups: 1,
        }
    }
}

/// `name.weight` (and `name.bias` when `bias`) as a [`Conv2d`].
pub fn conv(vars: &Vars, name: &str, spec: ConvSpec, bias: bool) -> Result<Conv2d> {
    let v = vars.pp(name);
    let k = spec.kernel;
    let weight = v.tensor4("weight", [spec.cout, spec.cin / spec.groups, k, k])?;
    let bias = if bias {
        Some(v.tensor1("bias", spec.cout)?)
    } else {
        None
    };
    Conv2d::new(
        v.prefix(),
        weight,
        bias,
        spec.stride,
        spec.padding,
        spec.groups,
    )
}

/// A bias-free convolution `conv_name` followed by the eval-mode BatchNorm `bn_name`,
/// folded into one [`Conv2d`].
pub fn conv_bn(vars: &Vars, conv_name: &str, bn_name: &str, spec: ConvSpec) -> Result<Conv2d> {
    let v = vars.pp(conv_name);
    let k = spec.kernel;
    let weight = v.tensor4("weight", [spec.cout, spec.cin / spec.groups, k, k])?;
    let bn = vars.pp(bn_name);
    let c = spec.cout;
    let (weight, bias) = fold_batchnorm(
        v.prefix(),
        weight,
        None,
        bn.tensor1("weight", c)?.view(),
        bn.tensor1("bias", c)?.view(),
        bn.tensor1("running_mean", c)?.view(),
        bn.tensor1("running_var", c)?.view(),
        BN_EPS,
    )?;
    Conv2d::new(
        v.prefix(),
        weight,
        Some(bias),
        spec.stride,
        spec.padding,
        spec.groups,
    )
}

/// `name.weight` `[cin, cout, 4, 4]` and `name.bias` as a ConvTranspose2d(4, stride 2, padding 1).
pub fn deconv4x2(vars: &Vars, name: &str, cin: usize, cout: usize) -> Result<ConvTranspose2d> {
    let v = vars.pp(name);
    let weight = v.tensor4("weight", [cin, cout, 4, 4])?;
    let bias = v.tensor1("bias", cout)?;
    ConvTranspose2d::new(v.prefix(), weight, Some(bias), 2, 1)
}

/// Applies a slice kernel (`relu`, `sigmoid`, `softplus`) to a whole array in place.
pub fn in_place<D: ndarray::Dimension>(a: &mut ndarray::Array<f32, D>, f: fn(&mut [f32])) {
    if a.as_slice_memory_order().is_none() {
        *a = a.as_standard_layout().into_owned();
    }
    if let Some(s) = a.as_slice_memory_order_mut() {
        f(s);
    }
}

/// `parts` (`[n_i, C_i, H, W]`) joined along `axis`: 0 (images; the same `C, H, W`) or 1
/// (channels; the same `n, H, W`). Contiguous parts are copied in whole slabs, one per part
/// (axis 0) or per image and part (axis 1), where ndarray's `concatenate` goes element by
/// element; the result is the same. `name` appears in errors.
pub(crate) fn concat4(name: &str, axis: usize, parts: &[ArrayView4<f32>]) -> Result<Array4<f32>> {
    let fallback =
        || ndarray::concatenate(Axis(axis), parts).map_err(|e| Error::invalid(name, e.to_string()));
    let Some(first) = parts.first() else {
        return fallback();
    };
    let slices: Option<Vec<&[f32]>> = parts.iter().map(|p| p.as_slice()).collect();
    let (Some(slices), 0 | 1) = (slices, axis) else {
        return fallback();
    };
    let (n, c, h, w) = first.dim();
    let agree = |p: &ArrayView4<f32>| {
        let (pn, pc, ph, pw) = p.dim();
        (ph, pw) == (h, w) && if axis == 0 { pc == c } else { pn == n }
    };
    if !parts.iter().all(agree) {
        return fallback();
    }
    let total: usize = slices.iter().map(|s| s.len()).sum();
    let mut out = Vec::with_capacity(total);
    let shape = if axis == 0 {
        for s in &slices {
            out.extend_from_slice(s);
        }
        (parts.iter().map(|p| p.dim().0).sum(), c, h, w)
    } else {
        for img in 0..n {
            for (p, s) in parts.iter().zip(&slices) {
                let slab = p.dim().1 * h * w;
                out.extend_from_slice(&s[img * slab..(img + 1) * slab]);
            }
        }
        (n, parts.iter().map(|p| p.dim().1).sum(), h, w)
    };
    Array4::from_shape_vec(shape, out).map_err(|e| Error::invalid(name, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `concat4` equals ndarray's `concatenate` along both axes, contiguous or not.
    #[test]
    fn concat4_equals_ndarray_concatenate() {
        let a = Array4::from_shape_fn((2, 3, 4, 5), |(i, j, k, l)| {
            (i * 60 + j * 20 + k * 5 + l) as f32
        });
        let b = a.mapv(|v| -v);
        let c = Array4::from_shape_fn((2, 1, 4, 5), |(i, _, k, l)| {
            1000.0 + (i * 20 + k * 5 + l) as f32
        });
        for (axis, parts) in [
            (0, vec![a.view(), b.view()]),
            (1, vec![a.view(), c.view(), b.view()]),
            (
                0,
                vec![
                    a.view(),
                    a.slice(ndarray::s![.., .., .., ..;2]).to_owned().view(),
                ],
            ),
        ] {
            let want = ndarray::concatenate(Axis(axis), &parts);
            let got = concat4("t", axis, &parts);
            match (want, got) {
                (Ok(want), Ok(got)) => assert_eq!(got, want),
                (Err(_), Err(e)) => assert!(e.to_string().contains('t')),
                (w, g) => panic!("axis {axis}: {w:?} against {g:?}"),
            }
        }
        let strided = a.slice(ndarray::s![.., .., .., ..;2]);
        let want = ndarray::concatenate(Axis(0), &[strided, strided]).unwrap();
        assert_eq!(concat4("t", 0, &[strided, strided]).unwrap(), want);
    }
}
