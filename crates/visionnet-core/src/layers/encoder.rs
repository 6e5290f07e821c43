//! `Encode_k`, `Encode_p` and `Encode_c` (SPEC §5): stem Conv(3, 2, C)-BN-ReLU, then
//! BasicBlock(C → 2C, stride 2) and BasicBlock(2C → 4C, stride 2), the ResNet-18 block with a
//! 1x1 conv + BN shortcut. `[N, Cin, H, W]` → `[N, 4C, H/8, W/8]`. BatchNorm folded at load.

use ndarray::{Array4, ArrayView4, Zip};

use crate::error::{Error, Result};
use crate::kernels::conv::Conv2d;
use crate::layers::{conv_bn, ConvSpec};
use crate::weights::Vars;

/// The ResNet-18 BasicBlock: `ReLU(BN(conv2(ReLU(BN(conv1 x)))) + BN(shortcut x))`.
pub struct BasicBlock {
    conv1: Conv2d,
    conv2: Conv2d,
    shortcut: Conv2d,
}

impl BasicBlock {
    pub fn load(vars: &Vars, cin: usize, cout: usize, stride: usize) -> Result<Self> {
        Ok(Self {
            conv1: conv_bn(vars, "conv1", "bn1", ConvSpec::new(cin, cout, 3, stride, 1))?,
            conv2: conv_bn(vars, "conv2", "bn2", ConvSpec::new(cout, cout, 3, 1, 1))?,
            shortcut: conv_bn(
                vars,
                "shortcut_conv",
                "shortcut_bn",
                ConvSpec::new(cin, cout, 1, stride, 0),
            )?,
        })
    }

    pub fn forward(&self, x: ArrayView4<f32>) -> Result<Array4<f32>> {
        // conv1 and the shortcut read the same input at the same stride: one pass over it.
        let (y, s) = self.conv1.forward_with_shortcut(x, true, &self.shortcut)?;
        let mut y = self.conv2.forward(y.view())?;
        if y.shape() != s.shape() {
            return Err(Error::shape("BasicBlock shortcut", y.shape(), s.shape()));
        }
        // The residual sum and its ReLU: one 16-lane loop on the contiguous maps.
        let add_relu = |a: &mut f32, &b: &f32| *a = (*a + b).max(0.0);
        match (y.as_slice_mut(), s.as_slice()) {
            (Some(a), Some(b)) => {
                crate::kernels::wide(|| a.iter_mut().zip(b).for_each(|(a, b)| add_relu(a, b)))
            }
            _ => Zip::from(&mut y).and(&s).for_each(add_relu),
        }
        Ok(y)
    }
}

pub struct Encoder {
    stem: Conv2d,
    block1: BasicBlock,
    block2: BasicBlock,
}

impl Encoder {
    /// Loads an encoder of `cin` input channels and width `width` (= C).
    pub fn load(vars: &Vars, cin: usize, width: usize) -> Result<Self> {
        Ok(Self {
            stem: conv_bn(
                vars,
                "stem_conv",
                "stem_bn",
                ConvSpec::new(cin, width, 3, 2, 1),
            )?,
            block1: BasicBlock::load(&vars.pp("block1"), width, 2 * width, 2)?,
            block2: BasicBlock::load(&vars.pp("block2"), 2 * width, 4 * width, 2)?,
        })
    }

    pub fn forward(&self, x: ArrayView4<f32>) -> Result<Array4<f32>> {
        let y = self.stem.forward_with(x, true)?;
        let y = self.block1.forward(y.view())?;
        self.block2.forward(y.view())
    }
}
