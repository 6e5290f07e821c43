//! `f_c` of Eq. 19: `σ ∘ Conv(3, 1, T) ∘ ReLU ∘ Conv(3, 1, T_pred)`, applied to `1 - DB_i`
//! and `1 - DN_i`.
//!
//! The rasters are mostly zero, so `1 - x` is mostly one, and an output cell whose 5x5
//! receptive field (two 3x3 layers) holds no nonzero input equals the same cell of
//! `f_c(1)`, the map of an all-ones input. That map is computed once at load; per image only
//! the bounding box of the nonzero input cells, grown by the receptive field, goes through
//! the two convolutions, and its result is written over a copy of `f_c(1)`. The arithmetic
//! of every computed cell is the dense one (the same kernels on the same neighbourhood).

use ndarray::{s, Array3, Array4, ArrayView3, ArrayView4, Axis};
use rayon::prelude::*;

use crate::config::Config;
use crate::error::Result;
use crate::kernels::activation::sigmoid;
use crate::kernels::conv::Conv2d;
use crate::layers::region::Rect;
use crate::layers::{conv, in_place, ConvSpec};
use crate::weights::Vars;

/// Rows (and columns) one 3x3 layer reaches on either side.
const REACH: usize = 1;
/// Layers of `f_c`.
const LAYERS: usize = 2;
/// Narrowest box given to the convolutions (the direct kernel's minimum width).
const MIN_BOX_WIDTH: usize = 16;

pub struct MaskNet {
    conv1: Conv2d,
    conv2: Conv2d,
    /// `σ(f_c(1))` `[T, grid, grid]`: the output wherever the input is zero around a cell.
    ones: Array3<f32>,
}

impl MaskNet {
    pub fn load(vars: &Vars, config: &Config) -> Result<Self> {
        let conv1 = conv(
            vars,
            "conv1",
            ConvSpec::new(config.t_obs, config.t_pred, 3, 1, 1),
            true,
        )?;
        let conv2 = conv(
            vars,
            "conv2",
            ConvSpec::new(config.t_pred, config.t_future(), 3, 1, 1),
            true,
        )?;
        Self::from_convs(conv1, conv2, config.grid)
    }

    /// `f_c` from its two layers, for rasters of `grid x grid` cells. The layers run on the
    /// direct kernel at every size, so that a window computes the same bits as the dense map.
    pub fn from_convs(conv1: Conv2d, conv2: Conv2d, grid: usize) -> Result<Self> {
        let (conv1, conv2) = (conv1.without_winograd(), conv2.without_winograd());
        let ones = Array4::<f32>::ones((1, conv1.in_channels(), grid, grid));
        let ones = Self::dense(&conv1, &conv2, ones.view())?.index_axis_move(Axis(0), 0);
        Ok(Self { conv1, conv2, ones })
    }

    /// The kernel plan of the two layers on the whole grid, onto `out` (the windows look the
    /// same table up at their sizes; without Winograd rows, the same bits at every size).
    pub fn plan(&self, out: &mut Vec<crate::kernels::plan::LayerPlan>) {
        let (_, grid, _) = self.ones.dim();
        out.push(self.conv1.plan(grid, grid));
        out.push(self.conv2.plan(grid, grid));
    }

    fn dense(conv1: &Conv2d, conv2: &Conv2d, x: ArrayView4<f32>) -> Result<Array4<f32>> {
        let y = conv1.forward_with(x, true)?;
        let mut y = conv2.forward(y.view())?;
        in_place(&mut y, sigmoid);
        Ok(y)
    }

    /// `f_c(1 - x)` for rasters `x` `[N, T_obs, H, W]`, computed densely (the reference for
    /// [`Self::forward_complement_sum`]).
    pub fn forward_complement_dense(&self, x: ArrayView4<f32>) -> Result<Array4<f32>> {
        let complement = x.mapv(|v| 1.0 - v);
        Self::dense(&self.conv1, &self.conv2, complement.view())
    }

    /// `f_c(1 - x)` for rasters `x` `[N, T_obs, H, W]`: `f_c(1)` outside the nonzero cells'
    /// reach, the two convolutions on a window around them (see the module note). The tests'
    /// one-raster form of [`Self::forward_complement_sum`].
    #[cfg(test)]
    pub fn forward_complement(&self, x: ArrayView4<f32>) -> Result<Array4<f32>> {
        let images: Vec<usize> = (0..x.shape()[0]).collect();
        self.forward_complement_sum(&[x], &images)
    }

    /// `f_c(1 - x_1[j]) + f_c(1 - x_2[j]) + ...` for each image index `j` of `images`, as
    /// `[images.len(), T, H, W]`, from rasters `x_r` `[P, T_obs, H, W]` (`M_c` of Eq. 19 from
    /// the pairs' B-DIS and N-DIS at the targets' own pairs). The terms are added cell by cell
    /// in the order of `rasters`, so the result has the bits of each raster's `f_c(1 - x)`
    /// summed; but no image is copied out of the rasters, no
    /// term is stored as a map of its own, and each image's sum is made in one task.
    pub fn forward_complement_sum(
        &self,
        rasters: &[ArrayView4<f32>],
        images: &[usize],
    ) -> Result<Array4<f32>> {
        let (t, gh, gw) = self.ones.dim();
        let n = images.len();
        for x in rasters {
            if let Some(&j) = images.iter().find(|&&j| j >= x.shape()[0]) {
                return Err(crate::error::Error::invalid(
                    "f_c",
                    format!("image {j} of rasters {:?}", x.shape()),
                ));
            }
        }
        let Some(first) = rasters.first() else {
            return Err(crate::error::Error::Config("f_c needs a raster".into()));
        };
        if let Some(x) = rasters.iter().find(|x| x.dim() != first.dim()) {
            return Err(crate::error::Error::shape(
                "f_c: rasters",
                first.shape(),
                x.shape(),
            ));
        }
        let (_, c, h, w) = first.dim();
        let windowed = c == self.conv1.in_channels() && (h, w) == (gh, gw);
        if !windowed {
            let mut sum: Option<Array4<f32>> = None;
            for x in rasters {
                let m = self.forward_complement_dense(x.select(Axis(0), images).view())?;
                sum = Some(match sum {
                    Some(acc) => acc + &m,
                    None => m,
                });
            }
            return Ok(sum.expect("a raster"));
        }
        let rasters: Vec<_> = rasters.iter().map(|x| x.as_standard_layout()).collect();
        let ones = self.ones.as_slice().expect("built in standard layout");
        let plane = ones.len();
        if n == 0 || plane == 0 {
            return Ok(Array4::zeros((n, t, h, w)));
        }
        // Each image's output in one task: `f_c(1)`, then the first term's window over it,
        // then each further term added (its window's cells or `f_c(1)`'s).
        let mut flat: Vec<f32> = Vec::with_capacity(n * plane);
        let written: Vec<Result<()>> = flat.spare_capacity_mut()[..n * plane]
            .par_chunks_mut(plane)
            .zip(images.par_iter())
            .map(|(dst, &j)| {
                // SAFETY: `dst` holds `plane` floats, as does `ones`; once copied, every
                // element of `dst` is initialised.
                let dst = unsafe {
                    std::ptr::copy_nonoverlapping(ones.as_ptr(), dst.as_mut_ptr().cast(), plane);
                    &mut *(dst as *mut [std::mem::MaybeUninit<f32>] as *mut [f32])
                };
                for (r, x) in rasters.iter().enumerate() {
                    let window = self.window(x.index_axis(Axis(0), j))?;
                    if r == 0 {
                        if let Some((keep, input, y)) = window {
                            let mut o = ndarray::ArrayViewMut3::from_shape((t, h, w), &mut *dst)
                                .map_err(|e| crate::error::Error::invalid("f_c", e.to_string()))?;
                            o.slice_mut(s![.., keep.y0..keep.y1, keep.x0..keep.x1])
                                .assign(&y.slice(s![
                                    ..,
                                    keep.y0 - input.y0..keep.y1 - input.y0,
                                    keep.x0 - input.x0..keep.x1 - input.x0
                                ]));
                        }
                    } else {
                        add_term(dst, ones, (t, h, w), window.as_ref());
                    }
                }
                Ok(())
            })
            .collect();
        written.into_iter().collect::<Result<()>>()?;
        // SAFETY: the tasks initialised all `n * plane` elements (none failed).
        unsafe { flat.set_len(n * plane) };
        let out = Array4::from_shape_vec((n, t, h, w), flat)
            .map_err(|e| crate::error::Error::invalid("f_c", e.to_string()))?;
        Ok(out)
    }

    /// For one image `[T_obs, H, W]` with nonzero cells: the output cells its window computes
    /// correctly (`keep`), the window (`input`), and the two convolutions on the window
    /// `[T, input rows, input cols]`. `None` for an all-zero image.
    fn window(&self, image: ArrayView3<f32>) -> Result<Option<(Rect, Rect, Array3<f32>)>> {
        let (_, h, w) = image.dim();
        // The cells nonzero in any channel.
        let Some(nonzero) = Rect::nonzero(image.insert_axis(Axis(0))) else {
            return Ok(None);
        };
        let reach = REACH * LAYERS;
        // Input window: the nonzero box grown by the two layers' reach twice over (once for
        // the output cells it changes, once for the inputs those need).
        let input = nonzero.grown(2 * reach, (h, w), (1, MIN_BOX_WIDTH));
        let band = image
            .slice(s![.., input.y0..input.y1, input.x0..input.x1])
            .mapv(|v| 1.0 - v)
            .insert_axis(Axis(0));
        let y = Self::dense(&self.conv1, &self.conv2, band.view())?.index_axis_move(Axis(0), 0);
        // Output cells within `reach` of a window edge that is not an image edge saw zero
        // padding instead of their neighbours: keep the inner part only.
        let inner = |(lo, hi): (usize, usize), len: usize| {
            (
                if lo > 0 { lo + reach } else { 0 },
                if hi < len { hi - reach } else { len },
            )
        };
        let ((y0, y1), (x0, x1)) = (
            inner((input.y0, input.y1), h),
            inner((input.x0, input.x1), w),
        );
        let keep = Rect { y0, y1, x0, x1 };
        Ok(Some((keep, input, y)))
    }
}

/// `dst += f_c(1 - x)` for one image `[T, H, W]`: the window's cells (`keep` of the window
/// computed on `input`, see [`MaskNet::window`]) where it has them, `f_c(1)` (`ones`)
/// elsewhere; `None` for an all-zero image.
fn add_term(
    dst: &mut [f32],
    ones: &[f32],
    (t, h, w): (usize, usize, usize),
    window: Option<&(Rect, Rect, Array3<f32>)>,
) {
    let add = |d: &mut [f32], s: &[f32]| d.iter_mut().zip(s).for_each(|(d, s)| *d += s);
    for tt in 0..t {
        for y in 0..h {
            let at = (tt * h + y) * w;
            let (d, o) = (&mut dst[at..at + w], &ones[at..at + w]);
            match window {
                Some((keep, input, win)) if (keep.y0..keep.y1).contains(&y) => {
                    let (c0, c1) = (keep.x0, keep.x1);
                    let row = win.slice(s![tt, y - input.y0, c0 - input.x0..c1 - input.x0]);
                    let row = row.as_slice().expect("a row of a standard-layout array");
                    add(&mut d[..c0], &o[..c0]);
                    add(&mut d[c0..c1], row);
                    add(&mut d[c1..], &o[c1..]);
                }
                _ => add(d, o),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layer(name: &str, cout: usize, cin: usize, seed: u32) -> Conv2d {
        let mut state = seed;
        let mut next = move || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let w = Array4::from_shape_simple_fn((cout, cin, 3, 3), &mut next);
        let b = ndarray::Array1::from_shape_simple_fn(cout, &mut next);
        Conv2d::new(name, w, Some(b), 1, 1, 1).unwrap()
    }

    /// The windowed form against the dense one on rasters that are empty, touch a corner,
    /// sit in the middle, span the image, or are dense: equal to the last bit (the same
    /// kernels on the same neighbourhoods), so the bound is 0.
    #[test]
    fn windowed_mask_equals_the_dense_one() {
        let (t_obs, t_pred, t, g) = (8, 12, 12, 64);
        let f_c = MaskNet::from_convs(
            layer("conv1", t_pred, t_obs, 1),
            layer("conv2", t, t_pred, 2),
            g,
        )
        .unwrap();
        let mut x = Array4::<f32>::zeros((5, t_obs, g, g));
        x[[1, 0, 0, 0]] = 0.7;
        x[[1, 7, 63, 63]] = 0.2;
        for c in 0..t_obs {
            for y in 20..35 {
                for xx in 25 + c..40 {
                    x[[2, c, y, xx]] = ((y * xx) % 7) as f32 / 7.0;
                }
            }
            x[[3, c, 2 * c + 3, 60 - c]] = 1.0;
        }
        x.index_axis_mut(Axis(0), 4)
            .indexed_iter_mut()
            .for_each(|((c, y, xx), v)| *v = ((c + y + xx) % 5) as f32 / 4.0);
        let dense = f_c.forward_complement_dense(x.view()).unwrap();
        let windowed = f_c.forward_complement(x.view()).unwrap();
        let worst = dense
            .iter()
            .zip(&windowed)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert_eq!(worst, 0.0);
        // Another grid size goes the dense way.
        let small = Array4::<f32>::zeros((1, t_obs, 16, 16));
        assert_eq!(
            f_c.forward_complement(small.view()).unwrap(),
            f_c.forward_complement_dense(small.view()).unwrap()
        );
    }

    /// The sum over rasters at chosen images has the bits of the per-raster maps of those
    /// images added (a window in one raster only, windows in both, none); an image index
    /// past the rasters, or rasters of different shapes, are errors.
    #[test]
    fn summed_terms_equal_the_maps_added() {
        let (t_obs, t_pred, t, g) = (8, 12, 12, 64);
        let f_c = MaskNet::from_convs(
            layer("conv1", t_pred, t_obs, 3),
            layer("conv2", t, t_pred, 4),
            g,
        )
        .unwrap();
        let mut a = Array4::<f32>::zeros((4, t_obs, g, g));
        let mut b = Array4::<f32>::zeros((4, t_obs, g, g));
        for c in 0..t_obs {
            a[[1, c, 10 + c, 12]] = 0.5;
            b[[1, c, 40, 30 + c]] = 0.25;
            b[[2, c, 5, 60 - c]] = 1.0;
            a[[3, c, 30, 30]] = 0.75;
            b[[3, c, 33, 28 + c]] = 0.5;
        }
        let images = [3, 1, 0, 2, 1];
        let got = f_c
            .forward_complement_sum(&[a.view(), b.view()], &images)
            .unwrap();
        let want = f_c
            .forward_complement(a.select(Axis(0), &images).view())
            .unwrap()
            + &f_c
                .forward_complement(b.select(Axis(0), &images).view())
                .unwrap();
        let bits = |v: &Array4<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want));
        let err = f_c
            .forward_complement_sum(&[a.view(), b.view()], &[0, 4])
            .unwrap_err()
            .to_string();
        assert!(err.contains("image 4"), "{err}");
        let small = Array4::<f32>::zeros((4, t_obs, 16, 16));
        let err = f_c
            .forward_complement_sum(&[a.view(), small.view()], &[0])
            .unwrap_err()
            .to_string();
        assert!(err.contains("f_c"), "{err}");
    }
}
