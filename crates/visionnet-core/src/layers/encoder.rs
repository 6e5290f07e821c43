//! `Encode_k`, `Encode_p` and `Encode_c` (SPEC §5): stem Conv(3, 2, C)-BN-ReLU, then
//! BasicBlock(C → 2C, stride 2) and BasicBlock(2C → 4C, stride 2), the ResNet-18 block with a
//! 1x1 conv + BN shortcut. `[N, Cin, H, W]` → `[N, 4C, H/8, W/8]`. BatchNorm folded at load.
//!
//! Skipping the zeros: an encoder given its input's size ([`Encoder::with_background`])
//! keeps the maps it makes from an all-zero input, and on an input whose non-zero cells
//! lie in a small rectangle (`Encode_p`'s OGMs: one agent's track) computes each layer only
//! where the input changes it, on crops (`super::region`); elsewhere every map is the
//! background's.

use ndarray::{Array3, Array4, ArrayView4, Axis, Zip};

use crate::error::{Error, Result};
use crate::kernels::conv::Conv2d;
use crate::kernels::plan::LayerPlan;
use crate::layers::region::{cut, keep, Patched, Rect};
use crate::layers::{conv_bn, ConvSpec};
use crate::weights::Vars;

/// `a = ReLU(a + b)`, the BasicBlock's residual sum: one 16-lane loop on contiguous maps.
fn add_relu(a: &mut Array4<f32>, b: &Array4<f32>) -> Result<()> {
    if a.shape() != b.shape() {
        return Err(Error::shape("BasicBlock shortcut", a.shape(), b.shape()));
    }
    let add_relu = |a: &mut f32, &b: &f32| *a = (*a + b).max(0.0);
    match (a.as_slice_mut(), b.as_slice()) {
        (Some(a), Some(b)) => {
            crate::kernels::wide(|| a.iter_mut().zip(b).for_each(|(a, b)| add_relu(a, b)))
        }
        _ => Zip::from(a).and(b).for_each(add_relu),
    }
    Ok(())
}

/// A BasicBlock's maps for the background input: conv1 (after its ReLU), the shortcut,
/// and the block's output, of one image.
struct BlockBackground {
    conv1: Array3<f32>,
    shortcut: Array3<f32>,
    out: Array3<f32>,
}

/// The maps an encoder makes from one all-zero `h x w` input.
struct Background {
    h: usize,
    w: usize,
    stem: Array3<f32>,
    block1: BlockBackground,
    block2: BlockBackground,
}

/// How [`Encoder::forward`] computes an input.
#[derive(Debug, PartialEq)]
enum Route {
    /// Every layer on the whole input.
    Dense,
    /// All zero: the background's output.
    Background,
    /// Non-zero only in the rectangle: the layers on crops around it.
    Sparse(Rect),
}

/// The non-zero cells of an input take the sparse path when their rectangle is at most this
/// share of the image (the crops are larger, and the background copied around them).
const SPARSE_SHARE: f64 = 0.4;

/// The ResNet-18 BasicBlock: `ReLU(BN(conv2(ReLU(BN(conv1 x)))) + BN(shortcut x))`.
pub struct BasicBlock {
    conv1: Conv2d,
    conv2: Conv2d,
    shortcut: Conv2d,
    stride: usize,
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
            stride,
        })
    }

    pub fn forward(&self, x: ArrayView4<f32>) -> Result<Array4<f32>> {
        Ok(self.forward_parts(x)?.2)
    }

    /// The kernel plan of the block's layers on an `h x w` input, onto `out`; the output size.
    pub fn plan(&self, h: usize, w: usize, out: &mut Vec<LayerPlan>) -> Result<(usize, usize)> {
        let fusion = self.conv1.shortcut_fusion(&self.shortcut, h, w);
        out.push(self.conv1.plan(h, w));
        let mut shortcut = self.shortcut.plan(h, w);
        if fusion != crate::kernels::plan::ShortcutFusion::Apart {
            shortcut.algorithm = format!("in {}'s pass", self.conv1.name());
        }
        out.push(shortcut);
        let (ho, wo) = self.conv1.output_size(h, w)?;
        out.push(self.conv2.plan(ho, wo));
        self.conv2.output_size(ho, wo)
    }

    /// conv1 (after its ReLU), the shortcut, and the block's output.
    fn forward_parts(&self, x: ArrayView4<f32>) -> Result<(Array4<f32>, Array4<f32>, Array4<f32>)> {
        // conv1 and the shortcut read the same input at the same stride: one pass over it.
        let (y1, s) = self.conv1.forward_with_shortcut(x, true, &self.shortcut)?;
        let mut y = self.conv2.forward(y1.view())?;
        add_relu(&mut y, &s)?;
        Ok((y1, s, y))
    }

    /// The background maps from the background input `x` (one image).
    fn background(&self, x: ArrayView4<f32>) -> Result<BlockBackground> {
        let (conv1, shortcut, out) = self.forward_parts(x)?;
        let first = |a: Array4<f32>| a.index_axis_move(Axis(0), 0);
        Ok(BlockBackground {
            conv1: first(conv1),
            shortcut: first(shortcut),
            out: first(out),
        })
    }

    /// [`Self::forward`] of a map that differs from the block's background input only in
    /// `x.rect`: conv1 and the shortcut on the crop that makes the cells whose windows meet
    /// it, conv2 on the crop for the cells whose windows meet those.
    fn forward_patched<'a>(&self, x: &Patched, bg: &'a BlockBackground) -> Result<Patched<'a>> {
        let (_, ho, wo) = bg.out.dim();
        let s = self.stride;
        let a1 = x.rect.through_3x3(s, ho, wo);
        let o1 = a1.crop_3x3(s, ho, wo);
        let input = crate::stage!("encoder.window", x.window(o1.input_of(s)));
        let (y1, sc) = self
            .conv1
            .forward_with_shortcut(input.view(), true, &self.shortcut)?;
        let y1 = Patched {
            background: &bg.conv1,
            patch: keep(&y1, o1, a1),
            rect: a1,
        };
        let sc = Patched {
            background: &bg.shortcut,
            patch: keep(&sc, o1, a1),
            rect: a1,
        };
        let a2 = a1.through_3x3(1, ho, wo);
        let o2 = a2.crop_3x3(1, ho, wo);
        let w2 = crate::stage!("encoder.window", y1.window(o2));
        let y2 = self.conv2.forward(w2.view())?;
        let mut out = keep(&y2, o2, a2);
        crate::stage!("encoder.window", add_relu(&mut out, &sc.window(a2)))?;
        Ok(Patched {
            background: &bg.out,
            patch: out,
            rect: a2,
        })
    }
}

pub struct Encoder {
    stem: Conv2d,
    block1: BasicBlock,
    block2: BasicBlock,
    cin: usize,
    background: Option<Background>,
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
            cin,
            background: None,
        })
    }

    /// The encoder with its maps for an all-zero `h x w` input, so that [`Self::forward`]
    /// computes an input of that size whose non-zero cells lie in a small rectangle only
    /// where they change the maps (`h` and `w` multiples of 8). Its outputs differ from the
    /// dense pass's by rounding.
    pub fn with_background(mut self, h: usize, w: usize) -> Result<Self> {
        if !h.is_multiple_of(8) || !w.is_multiple_of(8) {
            return Err(Error::Config(format!(
                "the sparse encoder needs sides that are multiples of 8, not {h} x {w}"
            )));
        }
        let zeros = Array4::zeros((1, self.cin, h, w));
        let stem = self.stem.forward_with(zeros.view(), true)?;
        let block1 = self.block1.background(stem.view())?;
        let block2 = self
            .block2
            .background(block1.out.view().insert_axis(Axis(0)))?;
        self.background = Some(Background {
            h,
            w,
            stem: stem.index_axis_move(Axis(0), 0),
            block1,
            block2,
        });
        Ok(self)
    }

    /// The kernel plan of the encoder's layers on a dense `h x w` input, onto `out`; the
    /// output size. (The sparse path's crops look the same table up at their own sizes.)
    pub fn plan(&self, h: usize, w: usize, out: &mut Vec<LayerPlan>) -> Result<(usize, usize)> {
        out.push(self.stem.plan(h, w));
        let (h, w) = self.stem.output_size(h, w)?;
        let (h, w) = self.block1.plan(h, w, out)?;
        self.block2.plan(h, w, out)
    }

    /// `[N, Cin, H, W]` → `[N, 4C, H/8, W/8]`. With [`Self::with_background`], an input of
    /// that size whose non-zero cells lie in a rectangle of at most 40% of the
    /// image is computed on crops around it (an all-zero one is the background's output).
    pub fn forward(&self, x: ArrayView4<f32>) -> Result<Array4<f32>> {
        match (self.route(x), &self.background) {
            (Route::Background, Some(bg)) => Ok(self.background_output(x.dim().0, bg)),
            (Route::Sparse(r), Some(bg)) => self.forward_sparse(x, r, bg),
            _ => {
                let y = self.stem.forward_with(x, true)?;
                let y = self.block1.forward(y.view())?;
                self.block2.forward(y.view())
            }
        }
    }

    /// How [`Self::forward`] computes `x`.
    fn route(&self, x: ArrayView4<f32>) -> Route {
        let Some(bg) = &self.background else {
            return Route::Dense;
        };
        let (n, cin, h, w) = x.dim();
        if n == 0 || cin != self.cin || (h, w) != (bg.h, bg.w) {
            return Route::Dense;
        }
        match crate::stage!("encoder.nonzero", Rect::nonzero(x)) {
            None => Route::Background,
            Some(r) if r.area() as f64 <= SPARSE_SHARE * (h * w) as f64 => Route::Sparse(r),
            Some(_) => Route::Dense,
        }
    }

    /// The output of `n` all-zero inputs.
    fn background_output(&self, n: usize, bg: &Background) -> Array4<f32> {
        let out = &bg.block2.out;
        let (c, h, w) = out.dim();
        let mut all = Array4::zeros((n, c, h, w));
        for mut image in all.outer_iter_mut() {
            image.assign(out);
        }
        all
    }

    /// [`Self::forward`] of an input whose non-zero cells lie in `r`.
    fn forward_sparse(&self, x: ArrayView4<f32>, r: Rect, bg: &Background) -> Result<Array4<f32>> {
        let (_, h, w) = bg.stem.dim();
        let a = r.through_3x3(2, h, w);
        let crop = a.crop_3x3(2, h, w);
        let stem = self
            .stem
            .forward_with(cut(x, crop.input_of(2)).view(), true)?;
        let stem = Patched {
            background: &bg.stem,
            patch: keep(&stem, crop, a),
            rect: a,
        };
        let y = self.block1.forward_patched(&stem, &bg.block1)?;
        let y = self.block2.forward_patched(&y, &bg.block2)?;
        let (_, ho, wo) = bg.block2.out.dim();
        Ok(crate::stage!(
            "encoder.window",
            y.window(Rect::full(ho, wo))
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::WeightStore;

    /// An OGM-like input: a Gaussian track of `len` cells down the rows from `(y, x)` in
    /// every channel, a little shifted per channel, zero below 1e-3 (SPEC §4).
    fn track(n: usize, c: usize, g: usize, at: &[(isize, isize, usize)]) -> Array4<f32> {
        Array4::from_shape_fn((n, c, g, g), |(i, ch, y, x)| {
            let (y0, x0, len) = at[i % at.len()];
            let cy = y0 as f32 + (ch * len) as f32 / c as f32;
            let d2 = (y as f32 - cy).powi(2) + (x as f32 - x0 as f32 - 0.3 * ch as f32).powi(2);
            let v = (-d2 / 2.0).exp();
            if v < 1e-3 {
                0.0
            } else {
                v
            }
        })
    }

    /// The sparse pass (crops around the input's non-zero rectangle, the background maps
    /// elsewhere) gives the dense pass's output to rounding, for tracks in the middle, at the
    /// borders and corners, of several lengths in one batch, an all-zero input, and an input
    /// too wide for the sparse pass; at both presets' sizes.
    #[test]
    fn the_sparse_pass_equals_the_dense_pass() {
        for preset in ["compact", "paper"] {
            let path = format!(
                "{}/../../tests/fixtures/network_{preset}.weights.safetensors",
                env!("CARGO_MANIFEST_DIR")
            );
            let weights = WeightStore::from_file(std::path::Path::new(&path)).unwrap();
            let cfg = weights.config().clone();
            let (g, t) = (cfg.grid, cfg.t_obs);
            let vars = weights.root().pp("prediction").pp("encode_p");
            let dense = Encoder::load(&vars, t, cfg.enc_width).unwrap();
            let sparse = Encoder::load(&vars, t, cfg.enc_width)
                .unwrap()
                .with_background(g, g)
                .unwrap();
            let gi = g as isize;
            let cases: Vec<(&str, Array4<f32>, bool)> = vec![
                (
                    "middle",
                    track(2, t, g, &[(gi / 4, gi / 2, g / 4), (gi / 3, gi / 2 + 3, 6)]),
                    true,
                ),
                ("top left", track(1, t, g, &[(0, 0, 5)]), true),
                ("bottom right", track(1, t, g, &[(gi - 6, gi - 1, 5)]), true),
                (
                    "right edge",
                    track(2, t, g, &[(gi / 2, gi - 2, g / 3), (gi / 3, gi - 4, 4)]),
                    true,
                ),
                ("all zero", Array4::zeros((2, t, g, g)), true),
                (
                    "too wide",
                    track(2, t, g, &[(2, 2, 2), (gi - 3, gi - 3, 2)]),
                    false,
                ),
            ];
            for (name, x, skips) in cases {
                assert_eq!(
                    sparse.route(x.view()) != Route::Dense,
                    skips,
                    "{preset} {name}"
                );
                assert_eq!(dense.route(x.view()), Route::Dense);
                let want = dense.forward(x.view()).unwrap();
                let got = sparse.forward(x.view()).unwrap();
                assert_eq!(got.dim(), want.dim(), "{preset} {name}");
                let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                let err = got
                    .iter()
                    .zip(&want)
                    .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                eprintln!("{preset} {name}: max error {err:e} (outputs up to {scale})");
                assert!(err <= 1e-6 * scale, "{preset} {name}: {err:e}");
            }
        }
    }
}
