//! Every hyper-parameter of the model (SPEC §8), read from the `config` metadata of a weights
//! file. The engine never guesses these: a weights file that lacks a key is rejected.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Version of the weights-file contract this engine writes and reads (`format_version`
/// metadata). Version 2 added `decode_centre`; version 1 files (without it) are read too and
/// decode with the window centred on the argmax cell, as SPEC §7 has it. Version 3 added
/// `future_frame` and `future_anchor`; files without them predict in the target frame on the
/// observed grid, as before. Version 4 added `cv_prior`; files without it add no prior to the
/// logits. Version 5 added `standing_speed`; files without it decode every target from its
/// maps. Version 6 added `cv_blend`; files without it use the decoded positions unmixed.
/// Version 7 added `clearance`; files without it leave the predictions where they are decoded.
/// Version 8 added `clearance_holds_standing`; files without it push every target alike.
/// Version 9 added `cv_blend_crowd` and `cv_blend_radius`; files without them mix every
/// target by `cv_blend`.
pub const FORMAT_VERSION: u32 = 9;

/// The oldest `format_version` this engine reads.
pub const OLDEST_FORMAT_VERSION: u32 = 1;

/// Where the decoder centres its soft-argmax window (SPEC §7; config `decode_centre`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DecodeCentre {
    /// On the argmax cell (SPEC §7 as written; what files without the key get).
    #[default]
    Argmax,
    /// On the window's own expectation: starting at the argmax cell's centre, the window is
    /// moved to the expectation it gives until it stops moving (cells cut by the window's
    /// edge count by the fraction inside). Unbiased for a blob centred anywhere in a cell.
    Mean,
}

/// The frame `Decode_p`'s maps of future step `t` are drawn in (config `future_frame`;
/// docs/DESIGN.md, "Future maps anchored on constant velocity").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FutureFrame {
    /// The target frame itself (SPEC §3; what files without the key get).
    #[default]
    Target,
    /// The target frame moved by `t` times the last observed step `p_T - p_{T-1}`: the origin
    /// of step `t`'s map is where constant velocity puts the target, so a map peaked on its
    /// origin decodes to exactly the constant-velocity prediction and the network learns the
    /// deviation from it. The GDAS `D`, the mask `M_c` and `L_d` stay in the target frame.
    ConstantVelocity,
}

/// Hyper-parameters of one VisionNet model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Preset name (`paper` or `compact`), informational.
    pub preset: String,
    /// Observed steps `T_obs`.
    pub t_obs: usize,
    /// Total steps `T_pred`; the network predicts `T = t_pred - t_obs`.
    pub t_pred: usize,
    /// Seconds between steps.
    pub dt: f64,
    /// Cells per side of the square grid (`H = W = grid`).
    pub grid: usize,
    /// Side of the grid in metres (`E`).
    pub extent_m: f64,
    /// Fraction of the grid behind the target along its heading.
    pub anchor: f64,
    /// Default agent width in metres, used by B-DIS when a track gives none.
    pub width: f64,
    /// Encoder width `C`.
    pub enc_width: usize,
    /// Channel widths of the three transposed convolutions of the decoders.
    pub dec_widths: [usize; 3],
    /// Keep the B-DIS term of Eq. 14 and 19.
    pub use_basic_dis: bool,
    /// Keep the N-DIS term of Eq. 14 and 19.
    pub use_noise_dis: bool,
    /// Weight of `L_r` (Eq. 24).
    pub alpha: f64,
    /// Weight of `L_d` (Eq. 24); 0 disables the interactive loss.
    pub beta: f64,
    /// Weight of the spatial cross-entropy `L_ce` (SPEC §6).
    pub lambda_ce: f64,
    /// Side of the window the decoder takes the soft-argmax over (SPEC §7).
    pub decode_window: usize,
    /// Where that window is centred (absent in version 1 files: `argmax`).
    #[serde(default)]
    pub decode_centre: DecodeCentre,
    /// The frame of the predicted maps (absent before version 3: `target`).
    #[serde(default)]
    pub future_frame: FutureFrame,
    /// Fraction of the predicted maps' grid behind their origin along the heading (absent
    /// before version 3, or `null`: the same as `anchor`). Their cells are those of the observed
    /// grid; only the placement along x may differ (a centred 0.5 suits deviations).
    #[serde(default)]
    pub future_anchor: Option<f64>,
    /// The constant-velocity prior added to `Decode_p`'s logits (absent before version 4, or
    /// `null`: none): the growth `g` in metres per future step of the spread of a Gaussian
    /// log-density centred where constant velocity puts the target at each step,
    /// `σ_t² = (g t)² + c²/4` ([`crate::prior`]). An all-zero network output then decodes
    /// to constant velocity and the network learns the deviation from it, in the target
    /// frame, where its input and output maps stay aligned.
    #[serde(default)]
    pub cv_prior: Option<f64>,
    /// Targets whose last observed speed `|p_T - p_{T-1}| / dt` is below this many m/s are
    /// predicted by constant velocity, not decoded from their maps (absent before version 5,
    /// or `null`: every target from its maps; [`crate::standing`]). A decoding setting chosen
    /// on val, like `decode_window`: the maps are unchanged.
    #[serde(default)]
    pub standing_speed: Option<f64>,
    /// The decoded positions' share at each future step, constant velocity taking the rest:
    /// step `t` is `w_t p_t + (1 - w_t) c_t` (absent before version 6, or `null`: the decoded
    /// positions as they are; [`crate::cv_blend`]). `T_pred - T_obs` weights in `[0, 1]`. A
    /// decoding setting chosen on val, like `standing_speed`: the maps are unchanged.
    #[serde(default)]
    pub cv_blend: Option<Vec<f64>>,
    /// `cv_blend`'s weights for targets in a crowd: row `k - 1` for a target with `k` other
    /// targets of its scene within `cv_blend_radius` metres at the last observed frame (the
    /// last row for `k` or more), `cv_blend` itself for one with none (absent before version
    /// 9, or `null`: every target by `cv_blend`; [`crate::cv_blend`]). Each row
    /// `T_pred - T_obs` weights in `[0, 1]`; needs `cv_blend` and `cv_blend_radius`. A
    /// decoding setting chosen on val, like `cv_blend`.
    #[serde(default)]
    pub cv_blend_crowd: Option<Vec<Vec<f64>>>,
    /// The radius in metres within which `cv_blend_crowd` counts a target's neighbours
    /// (absent before version 9, or `null`; only with `cv_blend_crowd`).
    #[serde(default)]
    pub cv_blend_radius: Option<f64>,
    /// The distance in metres the predictions of two targets of one scene are pushed apart to,
    /// at every future step and half-way between steps (absent before version 7, or `null`:
    /// left as decoded; [`crate::separation`]). A decoding setting chosen on val, like
    /// `cv_blend`, applied after it: the maps are unchanged.
    #[serde(default)]
    pub clearance: Option<f64>,
    /// Under `clearance`, a target standing still under `standing_speed` holds its place and
    /// a moving one that comes too close makes the whole room (absent before version 8, or
    /// `false`: every target gives way alike; [`crate::separation`]). Needs both settings.
    #[serde(default)]
    pub clearance_holds_standing: bool,
}

impl Config {
    /// The `paper` preset: 128 cells over 20 m, encoder width 32.
    pub fn paper() -> Self {
        Self {
            preset: "paper".into(),
            grid: 128,
            extent_m: 20.0,
            enc_width: 32,
            ..Self::compact()
        }
    }

    /// The `compact` preset: 64 cells over 16 m, encoder width 16.
    pub fn compact() -> Self {
        Self {
            preset: "compact".into(),
            t_obs: 8,
            t_pred: 20,
            dt: 0.4,
            grid: 64,
            extent_m: 16.0,
            anchor: 0.25,
            width: 0.5,
            enc_width: 16,
            dec_widths: [16, 32, 64],
            use_basic_dis: true,
            use_noise_dis: true,
            alpha: 1.0,
            beta: 0.1,
            lambda_ce: 1.0,
            decode_window: 7,
            decode_centre: DecodeCentre::Mean,
            future_frame: FutureFrame::Target,
            future_anchor: None,
            cv_prior: None,
            standing_speed: None,
            cv_blend: None,
            cv_blend_crowd: None,
            cv_blend_radius: None,
            clearance: None,
            clearance_holds_standing: false,
        }
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "compact" => Ok(Self::compact()),
            other => Err(Error::Config(format!(
                "unknown preset `{other}` (expected `paper` or `compact`)"
            ))),
        }
    }

    /// Future steps `T`.
    pub fn t_future(&self) -> usize {
        self.t_pred - self.t_obs
    }

    /// Cell side in metres.
    pub fn cell_m(&self) -> f64 {
        self.extent_m / self.grid as f64
    }

    /// The anchor of the predicted maps' grid (`future_anchor`, else `anchor`).
    pub fn future_anchor(&self) -> f64 {
        self.future_anchor.unwrap_or(self.anchor)
    }

    /// Whether the interaction network exists (either DIS term is on).
    pub fn has_interaction(&self) -> bool {
        self.use_basic_dis || self.use_noise_dis
    }

    /// Parses and checks a config from its JSON text.
    pub fn from_json(text: &str) -> Result<Self> {
        let config: Config =
            serde_json::from_str(text).map_err(|e| Error::Config(format!("invalid JSON: {e}")))?;
        config.validate()?;
        Ok(config)
    }

    /// The config as JSON text.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a Config always serialises")
    }

    /// Rejects configurations the networks cannot be built for.
    pub fn validate(&self) -> Result<()> {
        let fail = |m: String| Err(Error::Config(m));
        if self.t_obs < 2 || !self.t_obs.is_multiple_of(2) {
            return fail(format!(
                "t_obs = {} must be even and at least 2",
                self.t_obs
            ));
        }
        if self.t_pred <= self.t_obs {
            return fail(format!(
                "t_pred = {} must exceed t_obs = {}",
                self.t_pred, self.t_obs
            ));
        }
        if self.grid < 8 || !self.grid.is_multiple_of(8) {
            return fail(format!(
                "grid = {} must be a positive multiple of 8",
                self.grid
            ));
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return fail(format!("dt = {} must be positive", self.dt));
        }
        if !(self.extent_m.is_finite() && self.extent_m > 0.0) {
            return fail(format!("extent_m = {} must be positive", self.extent_m));
        }
        if !(0.0..1.0).contains(&self.anchor) {
            return fail(format!("anchor = {} must lie in [0, 1)", self.anchor));
        }
        if let Some(a) = self.future_anchor {
            if !(0.0..1.0).contains(&a) {
                return fail(format!("future_anchor = {a} must lie in [0, 1)"));
            }
        }
        if let Some(g) = self.cv_prior {
            if !(g.is_finite() && g > 0.0) {
                return fail(format!(
                    "cv_prior = {g} must be a positive number of metres"
                ));
            }
            if self.future_frame != FutureFrame::Target {
                return fail(
                    "cv_prior: only with future_frame = target (the maps anchored on constant \
                     velocity have it at their origin already)"
                        .into(),
                );
            }
        }
        if let Some(v) = self.standing_speed {
            if !(v.is_finite() && v > 0.0) {
                return fail(format!(
                    "standing_speed = {v} must be a positive speed in m/s"
                ));
            }
        }
        let rows = self.cv_blend.iter().map(|w| ("cv_blend".to_string(), w));
        let crowd = self.cv_blend_crowd.iter().flatten().enumerate();
        for (name, w) in rows.chain(crowd.map(|(k, w)| (format!("cv_blend_crowd[{k}]"), w))) {
            if w.len() != self.t_future() {
                return fail(format!(
                    "{name} has {} weights, the model predicts {} steps",
                    w.len(),
                    self.t_future()
                ));
            }
            if let Some((t, v)) = w
                .iter()
                .enumerate()
                .find(|(_, v)| !(0.0..=1.0).contains(*v))
            {
                return fail(format!(
                    "{name}[{t}] = {v} must lie in [0, 1] (the decoded positions' share)"
                ));
            }
        }
        match (&self.cv_blend_crowd, self.cv_blend_radius) {
            (None, None) => {}
            (Some(rows), Some(r)) => {
                if rows.is_empty() {
                    return fail("cv_blend_crowd: at least one row of weights".into());
                }
                if self.cv_blend.is_none() {
                    return fail(
                        "cv_blend_crowd: only with cv_blend (the weights of a target with no \
                         one near)"
                            .into(),
                    );
                }
                if !(r.is_finite() && r > 0.0) {
                    return fail(format!(
                        "cv_blend_radius = {r} must be a positive distance in metres"
                    ));
                }
            }
            (Some(_), None) => {
                return fail("cv_blend_crowd: needs cv_blend_radius".into());
            }
            (None, Some(_)) => {
                return fail("cv_blend_radius: only with cv_blend_crowd".into());
            }
        }
        if let Some(c) = self.clearance {
            if !(c.is_finite() && c > 0.0) {
                return fail(format!(
                    "clearance = {c} must be a positive distance in metres"
                ));
            }
        }
        if self.clearance_holds_standing
            && (self.clearance.is_none() || self.standing_speed.is_none())
        {
            return fail(
                "clearance_holds_standing: only with a clearance and a standing_speed (the \
                 targets it holds)"
                    .into(),
            );
        }
        if !(self.width.is_finite() && self.width > 0.0) {
            return fail(format!("width = {} must be positive", self.width));
        }
        if self.enc_width == 0 || self.dec_widths.contains(&0) {
            return fail("enc_width and dec_widths must be positive".into());
        }
        if self.decode_window == 0 || self.decode_window.is_multiple_of(2) {
            return fail(format!(
                "decode_window = {} must be odd",
                self.decode_window
            ));
        }
        for (name, v) in [
            ("alpha", self.alpha),
            ("beta", self.beta),
            ("lambda_ce", self.lambda_ce),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return fail(format!("{name} = {v} must be finite and non-negative"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for c in [Config::paper(), Config::compact()] {
            c.validate().unwrap();
            assert_eq!(Config::from_json(&c.to_json()).unwrap(), c);
        }
    }

    #[test]
    fn a_config_without_decode_centre_decodes_at_the_argmax() {
        let mut v: serde_json::Value = serde_json::from_str(&Config::compact().to_json()).unwrap();
        assert_eq!(v["decode_centre"], "mean");
        v.as_object_mut().unwrap().remove("decode_centre");
        let c = Config::from_json(&v.to_string()).unwrap();
        assert_eq!(c.decode_centre, DecodeCentre::Argmax);
        v["decode_centre"] = "middle".into();
        let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(err.contains("middle"), "{err}");
    }

    #[test]
    fn a_config_without_cv_prior_adds_none_and_a_bad_one_is_refused() {
        let mut v: serde_json::Value = serde_json::from_str(&Config::compact().to_json()).unwrap();
        v.as_object_mut().unwrap().remove("cv_prior");
        assert_eq!(Config::from_json(&v.to_string()).unwrap().cv_prior, None);
        v["cv_prior"] = 0.1.into();
        assert_eq!(
            Config::from_json(&v.to_string()).unwrap().cv_prior,
            Some(0.1)
        );
        for bad in [serde_json::json!(0.0), serde_json::json!(-1.0)] {
            v["cv_prior"] = bad;
            let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
            assert!(err.contains("cv_prior"), "{err}");
        }
        v["cv_prior"] = 0.1.into();
        v["future_frame"] = "constant_velocity".into();
        let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(
            err.contains("cv_prior") && err.contains("future_frame"),
            "{err}"
        );
    }

    #[test]
    fn a_config_without_standing_speed_decodes_every_target_and_a_bad_one_is_refused() {
        let mut v: serde_json::Value = serde_json::from_str(&Config::compact().to_json()).unwrap();
        v.as_object_mut().unwrap().remove("standing_speed");
        assert_eq!(
            Config::from_json(&v.to_string()).unwrap().standing_speed,
            None
        );
        v["standing_speed"] = 0.1.into();
        assert_eq!(
            Config::from_json(&v.to_string()).unwrap().standing_speed,
            Some(0.1)
        );
        for bad in [serde_json::json!(0.0), serde_json::json!(-0.1)] {
            v["standing_speed"] = bad;
            let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
            assert!(err.contains("standing_speed"), "{err}");
        }
    }

    #[test]
    fn holding_standing_targets_is_off_without_the_key_and_needs_both_settings() {
        let mut v: serde_json::Value = serde_json::from_str(&Config::compact().to_json()).unwrap();
        v.as_object_mut()
            .unwrap()
            .remove("clearance_holds_standing");
        assert!(
            !Config::from_json(&v.to_string())
                .unwrap()
                .clearance_holds_standing
        );
        v["clearance_holds_standing"] = true.into();
        let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(err.contains("clearance_holds_standing"), "{err}");
        v["clearance"] = 0.4.into();
        assert!(
            Config::from_json(&v.to_string()).is_err(),
            "no standing_speed"
        );
        v["standing_speed"] = 0.1.into();
        assert!(
            Config::from_json(&v.to_string())
                .unwrap()
                .clearance_holds_standing
        );
    }

    #[test]
    fn a_config_without_clearance_moves_nothing_and_a_bad_one_is_refused() {
        let mut v: serde_json::Value = serde_json::from_str(&Config::compact().to_json()).unwrap();
        v.as_object_mut().unwrap().remove("clearance");
        assert_eq!(Config::from_json(&v.to_string()).unwrap().clearance, None);
        v["clearance"] = 0.4.into();
        assert_eq!(
            Config::from_json(&v.to_string()).unwrap().clearance,
            Some(0.4)
        );
        for bad in [serde_json::json!(0.0), serde_json::json!(-0.4)] {
            v["clearance"] = bad;
            let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
            assert!(err.contains("clearance = "), "{err}");
        }
    }

    #[test]
    fn a_config_without_cv_blend_mixes_nothing_and_a_bad_one_is_refused() {
        let mut v: serde_json::Value = serde_json::from_str(&Config::compact().to_json()).unwrap();
        v.as_object_mut().unwrap().remove("cv_blend");
        assert_eq!(Config::from_json(&v.to_string()).unwrap().cv_blend, None);
        let weights: Vec<f64> = (0..12).map(|t| t as f64 / 16.0).collect();
        v["cv_blend"] = serde_json::json!(weights);
        assert_eq!(
            Config::from_json(&v.to_string()).unwrap().cv_blend,
            Some(weights)
        );
        for (bad, says) in [
            (serde_json::json!(vec![0.5; 11]), "11 weights"),
            (serde_json::json!(vec![0.5; 13]), "13 weights"),
            (
                serde_json::json!([0.5, 1.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]),
                "cv_blend[1] = 1.5",
            ),
            (
                serde_json::json!([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, -0.1]),
                "cv_blend[11] = -0.1",
            ),
        ] {
            v["cv_blend"] = bad;
            let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
            assert!(err.contains(says), "{err}");
        }
    }

    #[test]
    fn crowd_rows_need_cv_blend_and_a_radius_and_weights_of_every_step() {
        let mut v: serde_json::Value = serde_json::from_str(&Config::compact().to_json()).unwrap();
        let o = v.as_object_mut().unwrap();
        o.remove("cv_blend_crowd");
        o.remove("cv_blend_radius");
        let c = Config::from_json(&v.to_string()).unwrap();
        assert_eq!((c.cv_blend_crowd, c.cv_blend_radius), (None, None));
        v["cv_blend"] = serde_json::json!(vec![0.5; 12]);
        v["cv_blend_crowd"] = serde_json::json!([vec![0.25; 12], vec![0.0; 12]]);
        v["cv_blend_radius"] = serde_json::json!(1.5);
        let c = Config::from_json(&v.to_string()).unwrap();
        assert_eq!(c.cv_blend_crowd, Some(vec![vec![0.25; 12], vec![0.0; 12]]));
        assert_eq!(c.cv_blend_radius, Some(1.5));
        let refused = |edit: &dyn Fn(&mut serde_json::Value), says: &str| {
            let mut bad = v.clone();
            edit(&mut bad);
            let err = Config::from_json(&bad.to_string()).unwrap_err().to_string();
            assert!(err.contains(says), "{err}");
        };
        refused(
            &|b| b["cv_blend_radius"] = serde_json::Value::Null,
            "needs cv_blend_radius",
        );
        refused(
            &|b| b["cv_blend_crowd"] = serde_json::Value::Null,
            "cv_blend_radius: only",
        );
        refused(
            &|b| b["cv_blend"] = serde_json::Value::Null,
            "only with cv_blend",
        );
        refused(
            &|b| b["cv_blend_crowd"] = serde_json::json!([]),
            "at least one row",
        );
        refused(
            &|b| b["cv_blend_radius"] = serde_json::json!(0.0),
            "cv_blend_radius = 0",
        );
        refused(
            &|b| b["cv_blend_crowd"] = serde_json::json!([vec![0.5; 12], vec![0.5; 11]]),
            "cv_blend_crowd[1] has 11 weights",
        );
        refused(
            &|b| b["cv_blend_crowd"][0][3] = serde_json::json!(1.2),
            "cv_blend_crowd[0][3] = 1.2",
        );
    }

    #[test]
    fn a_config_without_the_future_keys_predicts_in_the_target_frame() {
        let mut v: serde_json::Value = serde_json::from_str(&Config::compact().to_json()).unwrap();
        let o = v.as_object_mut().unwrap();
        o.remove("future_frame");
        o.remove("future_anchor");
        let c = Config::from_json(&v.to_string()).unwrap();
        assert_eq!(c.future_frame, FutureFrame::Target);
        assert_eq!(c.future_anchor(), c.anchor);
        v["future_frame"] = "constant_velocity".into();
        v["future_anchor"] = 0.5.into();
        let c = Config::from_json(&v.to_string()).unwrap();
        assert_eq!(c.future_frame, FutureFrame::ConstantVelocity);
        assert_eq!(c.future_anchor(), 0.5);
        v["future_anchor"] = 1.0.into();
        let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(err.contains("future_anchor"), "{err}");
        v["future_anchor"] = 0.5.into();
        v["future_frame"] = "cv".into();
        let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(err.contains("cv"), "{err}");
    }

    #[test]
    fn unknown_key_is_rejected() {
        let mut v: serde_json::Value = serde_json::from_str(&Config::compact().to_json()).unwrap();
        v["bogus"] = 1.into();
        let err = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(err.contains("bogus"), "{err}");
    }
}
