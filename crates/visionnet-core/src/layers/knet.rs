//! The K-net of SPEC §5, used three times in Eq. 14 (`K_b`, `K'_n`, `C_n`).
//!
//! features `[P, T_obs, 6]` → Linear(6 T_obs → 2 T_obs (H/4)(W/4)) → ReLU → reshape
//! `[P, 2 T_obs, H/4, W/4]` → ConvT(4, 2, T_obs/2) → ReLU → ConvT(4, 2, T_obs) →
//! `[P, T_obs, H, W]`, before the output activation (the caller's: sigmoid or softplus).

use ndarray::{Array4, ArrayView3};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::kernels::deconv::ConvTranspose2d;
use crate::kernels::linear::Linear;
use crate::kernels::plan::LayerPlan;
use crate::layers::deconv4x2;
use crate::weights::Vars;

pub struct KNet {
    fc: Linear,
    deconv1: ConvTranspose2d,
    deconv2: ConvTranspose2d,
    t_obs: usize,
    quarter: usize,
}

impl KNet {
    pub fn load(vars: &Vars, config: &Config) -> Result<Self> {
        let t = config.t_obs;
        let quarter = config.grid / 4;
        let fc_vars = vars.pp("fc");
        let fc_out = 2 * t * quarter * quarter;
        let fc = Linear::new(
            fc_vars.prefix(),
            fc_vars.tensor2("weight", [fc_out, 6 * t])?,
            Some(fc_vars.tensor1("bias", fc_out)?),
        )?;
        Ok(Self {
            fc,
            deconv1: deconv4x2(vars, "deconv1", 2 * t, t / 2)?,
            deconv2: deconv4x2(vars, "deconv2", t / 2, t)?,
            t_obs: t,
            quarter,
        })
    }

    /// Pre-activation output `[P, T_obs, H, W]` for the features `[P, T_obs, 6]`.
    pub fn forward(&self, features: ArrayView3<f32>) -> Result<Array4<f32>> {
        let x = self.hidden(features)?;
        self.deconv2.forward(x.view())
    }

    /// The input of the last layer, `ReLU(ConvT(ReLU(Linear(X))))`, `[P, T_obs/2, H/2, W/2]`:
    /// with [`Self::last_layer`]'s [`ConvTranspose2d::output_at`], the K-net at a few cells
    /// only (Eq. 14's `K_b`, needed where the B-DIS is nonzero).
    pub fn hidden(&self, features: ArrayView3<f32>) -> Result<Array4<f32>> {
        let p = features.shape()[0];
        let flat = features
            .as_standard_layout()
            .into_owned()
            .into_shape_with_order((p, 6 * self.t_obs))
            .map_err(|e| Error::invalid("features", e.to_string()))?;
        let hidden = self.fc.forward_with(flat.view(), true)?;
        let hidden = hidden
            .into_shape_with_order((p, 2 * self.t_obs, self.quarter, self.quarter))
            .map_err(|e| Error::invalid("k-net hidden", e.to_string()))?;
        self.deconv1.forward_with(hidden.view(), true)
    }

    /// The kernel plan of the K-net's layers, onto `out`.
    pub fn plan(&self, out: &mut Vec<LayerPlan>) -> Result<()> {
        out.push(self.fc.plan());
        let q = self.quarter;
        out.push(self.deconv1.plan(q, q));
        let (h, w) = self.deconv1.output_size(q, q)?;
        out.push(self.deconv2.plan(h, w));
        Ok(())
    }

    /// The last layer, ConvT(4, 2, `T_obs`).
    pub fn last_layer(&self) -> &ConvTranspose2d {
        &self.deconv2
    }
}
