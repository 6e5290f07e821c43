//! Building blocks with weights, loaded by PyTorch `state_dict` prefix: the K-net, the
//! ResNet-18 BasicBlock encoder and the transposed-conv decoder of SPEC §5. BatchNorm is
//! folded into the convolution before it at load.

pub mod decoder;
pub mod encoder;
pub mod knet;

pub use decoder::Decoder;
pub use encoder::Encoder;
pub use knet::KNet;

use crate::error::Result;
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
