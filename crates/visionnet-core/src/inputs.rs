//! The tensors the two networks take for a batch of `N` targets, each in its own frame
//! (SPEC §3), and the ground truth the losses compare against.
//!
//! Interaction pairs: for every target `i`, each agent `j` in range of `i`'s grid (the target
//! itself included) is one row `p` of `features`, `basic_dis` and `noise_dis`, drawn in the
//! frame of target `i`; `pair_target[p] = i`. `self_pair[i]` is the row of the target itself,
//! whose B-DIS and N-DIS feed the mask of Eq. 19.

use ndarray::{Array2, Array3, Array4};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Network inputs for `N` targets and `P` (target, agent) pairs.
#[derive(Debug, Clone)]
pub struct NetworkInputs {
    /// Observed OGMs `O_i`: `[N, T_obs, H, W]`.
    pub ogm: Array4<f32>,
    /// Motion-state features per pair: `[P, T_obs, 6]` = `(x/E, y/E, v, a, cos θ, sin θ)`.
    pub features: Array3<f32>,
    /// B-DIS per pair: `[P, T_obs, H, W]`.
    pub basic_dis: Array4<f32>,
    /// Normalised N-DIS per pair: `[P, T_obs, H, W]`.
    pub noise_dis: Array4<f32>,
    /// Target index of each pair: `[P]`, non-decreasing.
    pub pair_target: Vec<usize>,
    /// Pair row of each target itself: `[N]`.
    pub self_pair: Vec<usize>,
}

/// Ground truth for the losses of SPEC §6.
#[derive(Debug, Clone)]
pub struct GroundTruth {
    /// Future OGMs `O_gt`: `[N, T, H, W]`, in the frame of the predicted maps (`L_r`, `L_ce`).
    pub ogm: Array4<f32>,
    /// Range indicator of Eq. 22 per target and future step: `[N, T]`, 1 or 0.
    pub valid: Array2<f32>,
    /// The same OGMs in the target frame on the observed grid, for `L_d` (Eq. 23), where the
    /// predicted maps are drawn elsewhere (config `future_frame`, `future_anchor`); `None`:
    /// `ogm` is that already.
    pub ogm_d: Option<Array4<f32>>,
}

impl GroundTruth {
    /// The OGMs `L_d` compares with the GDAS: in the target frame on the observed grid.
    pub fn ogm_for_gdas(&self) -> &Array4<f32> {
        self.ogm_d.as_ref().unwrap_or(&self.ogm)
    }
}

impl NetworkInputs {
    /// Number of targets `N`.
    pub fn num_targets(&self) -> usize {
        self.ogm.shape()[0]
    }

    /// Number of pairs `P`.
    pub fn num_pairs(&self) -> usize {
        self.features.shape()[0]
    }

    /// Checks the shapes against `N = self_pair.len()`, `P = pair_target.len()` and
    /// `(t_obs, grid)`, that indices are in range and values finite, so that a forward pass
    /// never indexes out of bounds.
    pub fn validate(&self, t_obs: usize, grid: usize) -> Result<()> {
        self.validate_except(t_obs, grid, Rasters::default())
    }

    /// [`Self::validate`] without the NaN and infinity scan of the rasters named in `skip`,
    /// for a caller that reads every value of those and checks them as it goes (Eq. 14's
    /// pass), then calls [`Self::rasters_finite`] for the error if it saw one.
    pub(crate) fn validate_except(&self, t_obs: usize, grid: usize, skip: Rasters) -> Result<()> {
        let n = self.self_pair.len();
        let p = self.pair_target.len();
        let check = |name: &str, got: &[usize], expected: &[usize]| {
            if got != expected {
                Err(Error::shape(name, expected, got))
            } else {
                Ok(())
            }
        };
        check("ogm", self.ogm.shape(), &[n, t_obs, grid, grid])?;
        check("features", self.features.shape(), &[p, t_obs, 6])?;
        check("basic_dis", self.basic_dis.shape(), &[p, t_obs, grid, grid])?;
        check("noise_dis", self.noise_dis.shape(), &[p, t_obs, grid, grid])?;
        if self.pair_target.windows(2).any(|w| w[0] > w[1]) {
            return Err(Error::invalid("pair_target", "must be non-decreasing"));
        }
        if let Some(&bad) = self.pair_target.iter().find(|&&t| t >= n) {
            return Err(Error::invalid(
                "pair_target",
                format!("target index {bad} out of range for {n} targets"),
            ));
        }
        for (i, &sp) in self.self_pair.iter().enumerate() {
            if sp >= p || self.pair_target[sp] != i {
                return Err(Error::invalid(
                    "self_pair",
                    format!("entry {i} = {sp} is not a pair of target {i}"),
                ));
            }
        }
        finite("ogm", self.ogm.view())?;
        finite("features", self.features.view())?;
        self.rasters_finite(Rasters {
            basic_dis: !skip.basic_dis,
            noise_dis: !skip.noise_dis,
        })
    }

    /// The NaN and infinity scan of the rasters named in `which`: an error naming the first
    /// raster and index with one.
    pub(crate) fn rasters_finite(&self, which: Rasters) -> Result<()> {
        if which.basic_dis {
            finite("basic_dis", self.basic_dis.view())?;
        }
        if which.noise_dis {
            finite("noise_dis", self.noise_dis.view())?;
        }
        Ok(())
    }
}

/// A choice among the two per-pair rasters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Rasters {
    pub(crate) basic_dis: bool,
    pub(crate) noise_dis: bool,
}

/// An error naming `name` and the index of the first NaN or infinite value of `a`, if any.
/// Contiguous arrays are scanned in branch-free chunks (the scan vectorises, 16 lanes in an
/// AVX-512 frame); others element by element.
fn finite<D: ndarray::Dimension>(name: &str, a: ndarray::ArrayView<f32, D>) -> Result<()>
where
    D::Pattern: std::fmt::Debug,
{
    /// Floats per rayon task of the scan (256 KiB).
    const TASK: usize = 1 << 16;
    let scan = |values: &[f32]| {
        crate::kernels::wide(|| values.chunks(256).any(crate::kernels::has_nonfinite))
    };
    let bad = match a.as_slice_memory_order() {
        // The rasters of a large scene are hundreds of MiB: scanned on every thread.
        Some(values) if values.len() > TASK => values.par_chunks(TASK).any(scan),
        Some(values) => scan(values),
        None => a.iter().any(|v| !v.is_finite()),
    };
    if bad {
        let at = a
            .indexed_iter()
            .find(|(_, v)| !v.is_finite())
            .map(|(i, _)| format!(" (at index {i:?})"))
            .unwrap_or_default();
        Err(Error::invalid(
            name,
            format!("contains NaN or infinity{at}"),
        ))
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::finite;
    use ndarray::{Array2, ShapeBuilder};

    #[test]
    fn every_nan_and_infinity_is_found_contiguous_or_not() {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -f32::NAN] {
            for at in [0, 1, 255, 256, 257, 999] {
                let mut v = vec![0.5f32; 1000];
                v[at] = bad;
                let a = Array2::from_shape_vec((10, 100), v.clone()).unwrap();
                let err = finite("basic_dis", a.view()).unwrap_err().to_string();
                let index = format!("(at index ({}, {}))", at / 100, at % 100);
                assert!(
                    err.contains("basic_dis")
                        && err.contains("NaN or infinity")
                        && err.contains(&index),
                    "{err}"
                );
                let f = Array2::from_shape_vec((10, 100).f(), v).unwrap();
                assert!(finite("x", f.view()).is_err());
                assert!(finite("x", f.t()).is_err());
                let strided = a.slice(ndarray::s![.., ..;3]);
                assert_eq!(finite("x", strided).is_err(), (at % 100) % 3 == 0);
            }
        }
        // Long enough to be scanned in parallel tasks: a NaN in the last task is found.
        let mut long = Array2::from_elem((5, 40_000), 0.25f32);
        assert!(finite("ogm", long.view()).is_ok());
        long[[4, 39_999]] = f32::NAN;
        let err = finite("ogm", long.view()).unwrap_err().to_string();
        assert!(err.contains("(at index (4, 39999))"), "{err}");
        let ok = Array2::from_elem((7, 300), f32::MAX);
        assert!(finite("x", ok.view()).is_ok());
        assert!(finite("x", ok.slice(ndarray::s![.., ..;2])).is_ok());
    }
}
