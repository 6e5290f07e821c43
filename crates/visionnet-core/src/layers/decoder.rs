//! `Decode_k` and `Decode_p` (SPEC §5): ConvT(4, 2, w0), ReLU, ConvT(4, 2, w1), ReLU,
//! ConvT(4, 2, w2), ReLU, Conv(3, 1, T). `[N, Cin, H/8, W/8]` → logits `[N, T, H, W]`; the
//! sigmoid is the caller's, since the decoder of SPEC §7 and `L_ce` read the logits.

use ndarray::{s, Array4, ArrayView4};
use rayon::prelude::*;

use crate::error::Result;
use crate::kernels::conv::Conv2d;
use crate::kernels::deconv::ConvTranspose2d;
use crate::layers::{conv, deconv4x2, ConvSpec};
use crate::weights::Vars;

/// Images per pass through the four layers; each image is computed on its own, so the result
/// does not depend on it. One image a pass keeps its upsampled intermediates in L2 (1 MiB at
/// `compact`) and gives two threads the most passes to share: against two and four images,
/// the same time at one thread and 3-10% less at two (docs/DESIGN.md, *The dense layers*).
const IMAGES_PER_PASS: usize = 1;

pub struct Decoder {
    deconvs: [ConvTranspose2d; 3],
    conv_out: Conv2d,
}

impl Decoder {
    pub fn load(vars: &Vars, cin: usize, widths: [usize; 3], cout: usize) -> Result<Self> {
        let [w0, w1, w2] = widths;
        Ok(Self {
            deconvs: [
                deconv4x2(vars, "deconv1", cin, w0)?,
                deconv4x2(vars, "deconv2", w0, w1)?,
                deconv4x2(vars, "deconv3", w1, w2)?,
            ],
            conv_out: conv(vars, "conv_out", ConvSpec::new(w2, cout, 3, 1, 1), true)?,
        })
    }

    pub fn forward(&self, z: ArrayView4<f32>) -> Result<Array4<f32>> {
        let n = z.shape()[0];
        if n <= IMAGES_PER_PASS {
            return self.forward_block(z);
        }
        // A few images at a time: the 8x upsampled intermediates of a block stay in cache
        // instead of going through memory (and fresh pages) for the whole batch. The blocks
        // run side by side as well as inside their layers (a block's small first layers no
        // longer leave a thread idle), and their logits are stacked in order (one copy, no
        // zero fill first).
        let blocks = (0..n)
            .into_par_iter()
            .step_by(IMAGES_PER_PASS)
            .map(|start| {
                let end = (start + IMAGES_PER_PASS).min(n);
                self.forward_block(z.slice(s![start..end, .., .., ..]))
            })
            .collect::<Result<Vec<_>>>()?;
        let views: Vec<_> = blocks.iter().map(|b| b.view()).collect();
        crate::layers::concat4("decoder", 0, &views)
    }

    fn forward_block(&self, z: ArrayView4<f32>) -> Result<Array4<f32>> {
        let mut x = self.deconvs[0].forward_with(z, true)?;
        for deconv in &self.deconvs[1..] {
            x = deconv.forward_with(x.view(), true)?;
        }
        self.conv_out.forward(x.view())
    }
}
