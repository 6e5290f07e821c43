//! `Decode_k` and `Decode_p` (SPEC §5): ConvT(4, 2, w0), ReLU, ConvT(4, 2, w1), ReLU,
//! ConvT(4, 2, w2), ReLU, Conv(3, 1, T). `[N, Cin, H/8, W/8]` → logits `[N, T, H, W]`, and
//! their sigmoid on request ([`Decoder::forward_logits_and_sigmoid`], [`Decoder::forward_sigmoid`]): the decoder of SPEC §7 and `L_ce`
//! read the logits, `D` and `Ô` are the sigmoid maps.

use ndarray::{s, Array4, ArrayView4};
use rayon::prelude::*;

use std::mem::MaybeUninit;

use crate::error::Result;
use crate::kernels::activation;
use crate::kernels::conv::Conv2d;
use crate::kernels::deconv::ConvTranspose2d;
use crate::kernels::plan::LayerPlan;
use crate::layers::{conv, deconv4x2, ConvSpec};
use crate::weights::Vars;

/// Images per pass through the four layers; each image is computed on its own, so the result
/// does not depend on it. One image a pass keeps its upsampled intermediates in L2 (1 MiB at
/// `compact`) and gives two threads the most passes to share (docs/DESIGN.md, *The dense
/// layers*, has the measurement).
const IMAGES_PER_PASS: usize = 1;

/// An output `Decoder::forward_heads` made if asked.
type Maps = Option<Array4<f32>>;

/// Which outputs a decoder pass makes: the logits, their sigmoid, or both (the sigmoid
/// taken in each pass's task while its logits are in cache).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Heads {
    Logits,
    Sigmoid,
    Both,
}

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

    /// The kernel plan of the decoder's layers on an `h x w` input, onto `out`; the output
    /// size.
    pub fn plan(&self, h: usize, w: usize, out: &mut Vec<LayerPlan>) -> Result<(usize, usize)> {
        let mut hw = (h, w);
        for deconv in &self.deconvs {
            out.push(deconv.plan(hw.0, hw.1));
            hw = deconv.output_size(hw.0, hw.1)?;
        }
        out.push(self.conv_out.plan(hw.0, hw.1));
        self.conv_out.output_size(hw.0, hw.1)
    }

    /// Logits `[N, T, H, W]`.
    pub fn forward(&self, z: ArrayView4<f32>) -> Result<Array4<f32>> {
        match self.forward_heads(z, Heads::Logits)? {
            (Some(logits), _) => Ok(logits),
            _ => unreachable!("the logits head was asked for"),
        }
    }

    /// The sigmoid of the logits `[N, T, H, W]` (the logits themselves not kept).
    pub fn forward_sigmoid(&self, z: ArrayView4<f32>) -> Result<Array4<f32>> {
        match self.forward_heads(z, Heads::Sigmoid)? {
            (_, Some(maps)) => Ok(maps),
            _ => unreachable!("the sigmoid head was asked for"),
        }
    }

    /// The logits and their sigmoid, `[N, T, H, W]` each.
    pub fn forward_logits_and_sigmoid(
        &self,
        z: ArrayView4<f32>,
    ) -> Result<(Array4<f32>, Array4<f32>)> {
        match self.forward_heads(z, Heads::Both)? {
            (Some(logits), Some(maps)) => Ok((logits, maps)),
            _ => unreachable!("both heads were asked for"),
        }
    }

    /// The logits and/or their sigmoid `[N, T, H, W]`, as `heads` asks. The passes of
    /// [`IMAGES_PER_PASS`] images run side by side on the pool (as well as inside their
    /// layers, so a pass's small first layers do not leave a thread idle); each writes its
    /// logits into the batch's array (its last conv there directly) and takes their sigmoid
    /// in its own task, while they are in cache, rather than over the whole batch afterwards
    /// (a copy and a pass over arrays that have left L2). The same values.
    fn forward_heads(&self, z: ArrayView4<f32>, heads: Heads) -> Result<(Maps, Maps)> {
        let (logits, sigmoid) = match heads {
            Heads::Logits => (true, false),
            Heads::Sigmoid => (false, true),
            Heads::Both => (true, true),
        };
        let n = z.shape()[0];
        let (t, (h, w)) = (self.conv_out.out_channels(), self.output_size(z.dim())?);
        let image = t * h * w;
        let mut heads =
            [logits, sigmoid].map(|on| on.then(|| Vec::<f32>::with_capacity(n * image)));
        {
            // One task per pass: its images and its parts of the two outputs.
            let pass = IMAGES_PER_PASS * image;
            let mut dsts = heads.each_mut().map(|v| {
                v.as_mut()
                    .map(|v| v.spare_capacity_mut()[..n * image].chunks_mut(pass))
            });
            let tasks: Vec<_> = (0..n)
                .step_by(IMAGES_PER_PASS)
                .map(|start| {
                    let [l, g] = dsts.each_mut().map(|d| d.as_mut().and_then(|d| d.next()));
                    (start, l, g)
                })
                .collect();
            tasks.into_par_iter().with_max_len(1).try_for_each(
                |(start, logits_dst, sigmoid_dst)| -> Result<()> {
                    let end = (start + IMAGES_PER_PASS).min(n);
                    let z = z.slice(s![start..end, .., .., ..]);
                    match (logits_dst, sigmoid_dst) {
                        (Some(logits), sigmoid) => {
                            self.forward_block_into(z, logits)?;
                            // SAFETY: `forward_block_into` initialised every element, and
                            // `[MaybeUninit<f32>]` has the layout of `[f32]`.
                            let logits =
                                unsafe { &*(logits as *const [MaybeUninit<f32>] as *const [f32]) };
                            if let Some(maps) = sigmoid {
                                activation::sigmoid_into(logits, maps);
                            }
                        }
                        (None, Some(maps)) => {
                            self.forward_block_into(z, maps)?;
                            // SAFETY: as above.
                            let maps =
                                unsafe { &mut *(maps as *mut [MaybeUninit<f32>] as *mut [f32]) };
                            activation::sigmoid(maps);
                        }
                        (None, None) => {}
                    }
                    Ok(())
                },
            )?;
        }
        let [a, b] = heads.map(|v| {
            v.map(|mut v| {
                // SAFETY: every image's task initialised its `image` elements (none failed).
                unsafe { v.set_len(n * image) };
                Array4::from_shape_vec((n, t, h, w), v).expect("n * image elements")
            })
        });
        Ok((a, b))
    }

    /// The output size `(H, W)` for an input `[N, Cin, h, w]`, or an error naming the layer
    /// that rejects it (the channels are checked by the layers' passes).
    fn output_size(&self, (_, _, h, w): (usize, usize, usize, usize)) -> Result<(usize, usize)> {
        let mut hw = (h, w);
        for deconv in &self.deconvs {
            hw = deconv.output_size(hw.0, hw.1)?;
        }
        self.conv_out.output_size(hw.0, hw.1)
    }

    /// The logits of images `z` through the layers one after another (the reference of the
    /// tests).
    #[cfg(test)]
    fn forward_block(&self, z: ArrayView4<f32>) -> Result<Array4<f32>> {
        self.conv_out.forward(self.upsample(z)?.view())
    }

    /// The logits of images `z` through the layers one after another, written into `dst`,
    /// every element.
    fn forward_block_into(&self, z: ArrayView4<f32>, dst: &mut [MaybeUninit<f32>]) -> Result<()> {
        self.conv_out
            .forward_to(self.upsample(z)?.view(), false, dst)
    }

    /// The three ConvT(4, 2) layers with their ReLUs.
    fn upsample(&self, z: ArrayView4<f32>) -> Result<Array4<f32>> {
        let mut x = self.deconvs[0].forward_with(z, true)?;
        for deconv in &self.deconvs[1..] {
            x = deconv.forward_with(x.view(), true)?;
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::WeightStore;

    /// The heads written by the passes equal the logits of the layers one after another and
    /// their sigmoid, for several images and for none.
    #[test]
    fn forward_heads_equal_the_layers_and_their_sigmoid() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../tests/fixtures/network_compact.weights.safetensors"
        );
        let weights = WeightStore::from_file(std::path::Path::new(path)).unwrap();
        let c = weights.config().clone();
        let vars = weights.root().pp("interaction").pp("decode_k");
        let decoder = Decoder::load(&vars, 4 * c.enc_width, c.dec_widths, c.t_future()).unwrap();
        let g = c.grid / 8;
        for n in [0, 3] {
            let z = Array4::from_shape_fn((n, 4 * c.enc_width, g, g), |(i, j, k, l)| {
                ((i * 7 + j * 3 + k * 5 + l) % 11) as f32 / 11.0 - 0.3
            });
            let mut want = decoder.forward_block(z.view()).unwrap();
            assert_eq!(decoder.forward(z.view()).unwrap(), want);
            let (logits, maps) = decoder.forward_logits_and_sigmoid(z.view()).unwrap();
            assert_eq!(logits, want);
            crate::layers::in_place(&mut want, crate::kernels::activation::sigmoid);
            assert_eq!(maps, want);
            assert_eq!(decoder.forward_sigmoid(z.view()).unwrap(), want);
        }
    }
}
