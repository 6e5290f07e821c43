//! The prediction network (paper §III-C, Eq. 19-21).
//!
//! Mask (Eq. 19): `M_c = f_c(1 - DB_i) + f_c(1 - DN_i)`, one shared
//! `f_c = σ ∘ Conv(3, 1, T) ∘ ReLU ∘ Conv(3, 1, T_pred)`, on the target's own B-DIS and N-DIS.
//! Fusion (Eq. 20): `z = concat(Encode_p(O_i), Encode_c(M_c ⊙ D))`, observed first.
//! Synthesis (Eq. 21): logits `= Decode_p(z)`, `Ô = σ(logits)`, `[N, T, H, W]`.
//! Without an interaction network (the paper's Baseline), `z = Encode_p(O_i)`.

use ndarray::{Array4, ArrayView4, Zip};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::layers::{Decoder, Encoder};
pub use crate::mask::MaskNet;
use crate::weights::Vars;

pub struct PredictionNetwork {
    encode_p: Encoder,
    mask_net: Option<MaskNet>,
    encode_c: Option<Encoder>,
    decode_p: Decoder,
    use_basic_dis: bool,
    use_noise_dis: bool,
}

impl PredictionNetwork {
    /// Loads the network under the prefix `prediction`.
    pub fn load(vars: &Vars, config: &Config) -> Result<Self> {
        let c = config.enc_width;
        let interaction = config.has_interaction();
        Ok(Self {
            // Its OGMs are one agent's track: computed only where the track changes the maps.
            encode_p: Encoder::load(&vars.pp("encode_p"), config.t_obs, c)?
                .with_background(config.grid, config.grid)?,
            mask_net: interaction
                .then(|| MaskNet::load(&vars.pp("f_c"), config))
                .transpose()?,
            encode_c: interaction
                .then(|| Encoder::load(&vars.pp("encode_c"), config.t_future(), c))
                .transpose()?,
            decode_p: Decoder::load(
                &vars.pp("decode_p"),
                if interaction { 8 * c } else { 4 * c },
                config.dec_widths,
                config.t_future(),
            )?,
            use_basic_dis: config.use_basic_dis,
            use_noise_dis: config.use_noise_dis,
        })
    }

    /// The kernel plan of the network's layers on `grid x grid` rasters, onto `out`.
    pub fn plan(&self, grid: usize, out: &mut Vec<crate::kernels::plan::LayerPlan>) -> Result<()> {
        let (h, w) = self.encode_p.plan(grid, grid, out)?;
        if let Some(f_c) = &self.mask_net {
            f_c.plan(out);
        }
        if let Some(encode_c) = &self.encode_c {
            encode_c.plan(grid, grid, out)?;
        }
        self.decode_p.plan(h, w, out)?;
        Ok(())
    }

    /// `M_c` of Eq. 19 `[N, T, H, W]` from the targets' own B-DIS and N-DIS: the rows
    /// `own_pairs` of the pairs' rasters `[P, T_obs, H, W]`.
    pub fn mask(
        &self,
        basic_dis: ArrayView4<f32>,
        noise_dis: ArrayView4<f32>,
        own_pairs: &[usize],
    ) -> Result<Array4<f32>> {
        let f_c = self
            .mask_net
            .as_ref()
            .ok_or_else(|| Error::Config("the mask needs an interaction network".into()))?;
        let rasters: Vec<ArrayView4<f32>> = [
            (self.use_basic_dis, basic_dis),
            (self.use_noise_dis, noise_dis),
        ]
        .into_iter()
        .filter_map(|(on, raster)| on.then_some(raster))
        .collect();
        if rasters.is_empty() {
            return Err(Error::Config("the mask needs B-DIS or N-DIS".into()));
        }
        crate::stage!(
            "prediction.f_c",
            f_c.forward_complement_sum(&rasters, own_pairs)
        )
    }

    /// Logits `[N, T, H, W]` (Eq. 20-21); `gdas_and_mask` is `(D, M_c)` when the model has an
    /// interaction network.
    pub fn forward(
        &self,
        ogm: ArrayView4<f32>,
        gdas_and_mask: Option<(ArrayView4<f32>, ArrayView4<f32>)>,
    ) -> Result<Array4<f32>> {
        let z_p = self.encode_observed(ogm)?;
        self.forward_encoded(z_p, gdas_and_mask)
    }

    /// `Encode_p(O_i)`, the observed half of `z` (Eq. 20); it needs nothing from the
    /// interaction network, so the model computes it alongside.
    pub fn encode_observed(&self, ogm: ArrayView4<f32>) -> Result<Array4<f32>> {
        crate::stage!("prediction.encode_p", self.encode_p.forward(ogm))
    }

    /// [`Self::forward`] from `z_p = Self::encode_observed(O_i)`.
    pub fn forward_encoded(
        &self,
        z_p: Array4<f32>,
        gdas_and_mask: Option<(ArrayView4<f32>, ArrayView4<f32>)>,
    ) -> Result<Array4<f32>> {
        let z = self.code(z_p, gdas_and_mask)?;
        crate::stage!("prediction.decode_p", self.decode_p.forward(z.view()))
    }

    /// [`Self::forward_encoded`] and the predicted OGMs `Ô` (the logits' sigmoid), made by the
    /// decoder's last pass as it writes the logits: `(logits, Ô)`.
    pub fn forward_encoded_with_maps(
        &self,
        z_p: Array4<f32>,
        gdas_and_mask: Option<(ArrayView4<f32>, ArrayView4<f32>)>,
    ) -> Result<(Array4<f32>, Array4<f32>)> {
        let z = self.code(z_p, gdas_and_mask)?;
        crate::stage!(
            "prediction.decode_p",
            self.decode_p.forward_logits_and_sigmoid(z.view())
        )
    }

    /// The code `z = [z_p, Encode_c(M_c ⊙ D)]` of Eq. 20 (`z_p` alone without an interaction
    /// network).
    fn code(
        &self,
        z_p: Array4<f32>,
        gdas_and_mask: Option<(ArrayView4<f32>, ArrayView4<f32>)>,
    ) -> Result<Array4<f32>> {
        Ok(match (&self.encode_c, gdas_and_mask) {
            (Some(encode_c), Some((gdas, mask))) => {
                // `M_c ⊙ D`: on contiguous maps one 16-lane loop, where ndarray's
                // `map_collect` goes element by element.
                if mask.shape() != gdas.shape() {
                    return Err(Error::shape("M_c * D: D", mask.shape(), gdas.shape()));
                }
                let times = |&m: &f32, &d: &f32| m * d;
                let filtered = match (mask.as_slice(), gdas.as_slice()) {
                    (Some(m), Some(d)) => {
                        let v: Vec<f32> = crate::kernels::wide(|| {
                            m.iter().zip(d).map(|(m, d)| times(m, d)).collect()
                        });
                        Array4::from_shape_vec(mask.raw_dim(), v)
                            .map_err(|e| Error::invalid("M_c * D", e.to_string()))?
                    }
                    _ => Zip::from(&mask).and(&gdas).map_collect(times),
                };
                let z_c = crate::stage!("prediction.encode_c", encode_c.forward(filtered.view()))?;
                crate::layers::concat4("z", 1, &[z_p.view(), z_c.view()])?
            }
            (None, None) => z_p,
            _ => {
                return Err(Error::Config(
                    "GDAS given to a model without interaction network, or missing".into(),
                ))
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::WeightStore;

    /// `M_c` and `D` of different shapes are an error naming the product, not a panic.
    #[test]
    fn mask_and_gdas_of_different_shapes_are_an_error() -> Result<()> {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/fixtures/network_compact.weights.safetensors");
        let store = WeightStore::from_file(&path)?;
        let config = store.config().clone();
        let net = PredictionNetwork::load(&store.root().pp("prediction"), &config)?;
        let (g, t) = (config.grid, config.t_future());
        let ogm = Array4::<f32>::zeros((2, config.t_obs, g, g));
        let gdas = Array4::<f32>::zeros((2, t, g, g));
        let mask = Array4::<f32>::zeros((1, t, g, g));
        let err = net
            .forward(ogm.view(), Some((gdas.view(), mask.view())))
            .unwrap_err();
        assert!(err.to_string().contains("M_c * D"), "{err}");
        Ok(())
    }
}
