//! The interaction network (paper §III-B, Eq. 14-18).
//!
//! For every (target, agent) pair `p`, drawn in the target's frame:
//! `Dr_p = h(σ(K_b(X_p)) ⊙ DB_p + σ(K'_n(X_p)) ⊙ max(DN_p, 1e-6)^softplus(C_n(X_p)))` (Eq. 14),
//! then per target `M = max_p ReLU(C_p(Dr_p))` over its pairs (Eq. 16), and the global drivable
//! spaces `D = σ(Decode_k(Encode_k(M)))` (Eq. 17-18), `[N, T, H, W]`.
//!
//! Pairs are processed in chunks of whole targets, and inside a chunk the K-nets' last
//! layers, Eq. 14, `h` and `C_p` run pair by pair (one task per target, its pairs in turn):
//! the per-pair maps (the K-net outputs, `Dr`) exist for one pair at a time, in the cache of
//! the thread that uses them. Eq. 14 itself, cell by cell inside the depthwise pass of `h`,
//! is [`crate::kernels::driving_space`]; `K_b` is needed only where the B-DIS is nonzero, so
//! its last layer runs there cell by cell (docs/DESIGN.md, *Skipping the zeros*). The tests
//! hold Eq. 14-16 as written on whole arrays, the oracle of the fused pass.

use ndarray::{s, Array4, ArrayView3, ArrayView4};
use rayon::prelude::*;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::inputs::{NetworkInputs, Rasters};
use crate::kernels::conv::Conv2d;
use crate::kernels::driving_space::{BasicWeight, DrivingSpaceTerms};
use crate::layers::{conv, ConvSpec, Decoder, Encoder, KNet};
use crate::weights::Vars;

pub use crate::kernels::driving_space::DN_FLOOR;

/// At most this many pairs go through the K-nets at once (whole targets may exceed it): small
/// enough that the per-pair maps of one chunk (K-net outputs, `Dr`, `C_p`) stay in cache
/// between the passes.
const PAIR_CHUNK: usize = 32;

pub struct InteractionNetwork {
    k_b: Option<KNet>,
    k_n: Option<KNet>,
    c_n: Option<KNet>,
    h: Conv2d,
    c_p: Conv2d,
    encode_k: Encoder,
    decode_k: Decoder,
}

impl InteractionNetwork {
    /// Loads the network under the prefix `interaction`.
    pub fn load(vars: &Vars, config: &Config) -> Result<Self> {
        let t = config.t_obs;
        let (k_b, k_n, c_n) = (
            config
                .use_basic_dis
                .then(|| KNet::load(&vars.pp("k_b"), config))
                .transpose()?,
            config
                .use_noise_dis
                .then(|| KNet::load(&vars.pp("k_n"), config))
                .transpose()?,
            config
                .use_noise_dis
                .then(|| KNet::load(&vars.pp("c_n"), config))
                .transpose()?,
        );
        Ok(Self {
            k_b,
            k_n,
            c_n,
            h: conv(
                vars,
                "h",
                ConvSpec {
                    groups: t,
                    ..ConvSpec::new(t, t, 3, 1, 1)
                },
                true,
            )?,
            c_p: conv(vars, "c_p", ConvSpec::new(t, t, 3, 1, 1), true)?,
            encode_k: Encoder::load(&vars.pp("encode_k"), t, config.enc_width)?,
            decode_k: Decoder::load(
                &vars.pp("decode_k"),
                4 * config.enc_width,
                config.dec_widths,
                config.t_future(),
            )?,
        })
    }

    /// The kernel plan of the network's layers on `grid x grid` rasters, onto `out`.
    pub fn plan(&self, grid: usize, out: &mut Vec<crate::kernels::plan::LayerPlan>) -> Result<()> {
        for knet in [&self.k_b, &self.k_n, &self.c_n].into_iter().flatten() {
            knet.plan(out)?;
        }
        out.push(self.h.plan(grid, grid));
        out.push(self.c_p.plan(grid, grid));
        let (h, w) = self.encode_k.plan(grid, grid, out)?;
        self.decode_k.plan(h, w, out)?;
        Ok(())
    }

    /// The rasters Eq. 14's pass reads in full (and checks for NaN and infinity as it goes,
    /// see [`Self::fusion`]): the B-DIS with `K_b`, the N-DIS with `K'_n` and `C_n`.
    pub(crate) fn rasters_read(&self) -> Rasters {
        Rasters {
            basic_dis: self.k_b.is_some(),
            noise_dis: self.k_n.is_some() && self.c_n.is_some(),
        }
    }

    /// The fusion maps `M` `[N, T_obs, H, W]` of Eq. 16.
    ///
    /// The chunks of pairs are independent (each holds whole targets), so they run side by
    /// side on the pool as well as inside their layers, so that threads do not wait for each
    /// other at the end of a chunk's short layers.
    ///
    /// Eq. 14's pass reads every value of the rasters of [`Self::rasters_read`] and is an
    /// error if one is NaN or infinite ([`crate::kernels::driving_space`]); a chunk's error is
    /// then replaced by that of the inputs' own scan of those rasters, which names the first
    /// such value ([`crate::model::VisionNet::forward`] leaves them out of its upfront
    /// validation: one pass over them instead of two).
    pub fn fusion(&self, inputs: &NetworkInputs) -> Result<Array4<f32>> {
        let n = inputs.num_targets();
        let shape = inputs.basic_dis.shape();
        let parts: Vec<Result<(usize, Array4<f32>)>> = pair_chunks(&inputs.pair_target)
            .into_par_iter()
            .map(|pairs| self.fuse_chunk(inputs, pairs))
            .collect();
        if parts.iter().any(Result::is_err) {
            inputs.rasters_finite(self.rasters_read())?;
        }
        // The chunks hold every target (each has its own pair), in order: their maps stacked
        // are the scene's.
        let mut maps = Vec::with_capacity(parts.len());
        let mut next_target = 0;
        for part in parts {
            let (first_target, m) = part?;
            if first_target != next_target {
                return Err(Error::invalid(
                    "pair_target",
                    format!("target {next_target} has no pair"),
                ));
            }
            next_target = first_target + m.shape()[0];
            maps.push(m);
        }
        if next_target != n {
            return Err(Error::invalid(
                "pair_target",
                format!("the pairs name {next_target} targets, the inputs have {n}"),
            ));
        }
        match maps.len() {
            0 => return Ok(Array4::zeros((0, shape[1], shape[2], shape[3]))),
            // One chunk (a scene of up to about 2 PAIR_CHUNK pairs): its maps are the scene's.
            1 => return Ok(maps.pop().expect("one chunk")),
            _ => {}
        }
        let views: Vec<_> = maps.iter().map(|m| m.view()).collect();
        crate::layers::concat4("fusion", 0, &views)
    }

    /// Eq. 14-16 for the pairs `pairs` (whole targets): the first target's index and the
    /// fusion maps of its targets. One task per target: for each of its pairs in turn, `Dr`
    /// (Eq. 14 and `h`) into the task's buffer,
    /// then `C_p` with its ReLU and the running max onto the target's map
    /// ([`Conv2d::forward_relu_max_onto`]), while `Dr` is still in cache: the pairs' `Dr`
    /// are never stored together. The same bits as `C_p` with its ReLU on the stored `Dr`,
    /// then [`crate::kernels::max_over_agents`] (the max from zero, in pair order).
    fn fuse_chunk(
        &self,
        inputs: &NetworkInputs,
        pairs: std::ops::Range<usize>,
    ) -> Result<(usize, Array4<f32>)> {
        let (start, end) = (pairs.start, pairs.end);
        let first_target = inputs.pair_target[start];
        let last_target = inputs.pair_target[end - 1];
        let block = PairBlock::new(
            self,
            inputs.features.slice(s![start..end, .., ..]),
            inputs.basic_dis.slice(s![start..end, .., .., ..]),
            inputs.noise_dis.slice(s![start..end, .., .., ..]),
        )?;
        let targets = last_target - first_target + 1;
        let (_, _, h, w) = block.shape();
        let out_len = self.c_p.out_channels() * h * w;
        // The chunk's pairs of each target, in order (`pair_target` is non-decreasing).
        let pairs_of = crate::kernels::pool::group_ranges(
            inputs.pair_target[start..end]
                .iter()
                .map(|t| t - first_target),
            targets,
        );
        // The running max starts from zero (a target without pairs keeps zeros).
        let mut m = vec![0.0f32; targets * out_len];
        if out_len > 0 && block.pair_len > 0 {
            crate::stage!(
                "interaction.eq14_h_c_p",
                m.par_chunks_mut(out_len)
                    .zip(pairs_of.par_iter())
                    .try_for_each_init(
                        || (PairScratch::default(), Vec::new()),
                        |(scratch, dr), (dst, pairs)| -> Result<()> {
                            dr.resize(block.pair_len, 0.0);
                            for p in pairs.clone() {
                                // SAFETY: `[f32]` and `[MaybeUninit<f32>]` have the same
                                // layout; the pass writes only initialised values.
                                let uninit = unsafe {
                                    &mut *(dr.as_mut_slice() as *mut [f32]
                                        as *mut [std::mem::MaybeUninit<f32>])
                                };
                                block.driving_space(self, p, scratch, uninit)?;
                                self.c_p.forward_relu_max_onto(dr, h, w, dst)?;
                            }
                            Ok(())
                        },
                    )
            )?;
        }
        let m = Array4::from_shape_vec((targets, self.c_p.out_channels(), h, w), m)
            .map_err(|e| Error::invalid("fusion", e.to_string()))?;
        Ok((first_target, m))
    }

    /// The global drivable spaces `D` `[N, T, H, W]` (Eq. 17-18).
    pub fn forward(&self, inputs: &NetworkInputs) -> Result<Array4<f32>> {
        let m = self.fusion(inputs)?;
        let z = crate::stage!("interaction.encode_k", self.encode_k.forward(m.view()))?;
        crate::stage!(
            "interaction.decode_k",
            self.decode_k.forward_sigmoid(z.view())
        )
    }
}

/// A block of pairs ready for Eq. 14: the K-nets' hidden maps (their first layers, run on
/// the whole block) and the block's rasters, contiguous.
struct PairBlock<'a> {
    /// `K_b` and its hidden maps.
    basic: Option<(&'a KNet, Array4<f32>)>,
    /// `K'_n` and `C_n` with theirs.
    noise: Option<[(&'a KNet, Array4<f32>); 2]>,
    basic_dis: std::borrow::Cow<'a, [f32]>,
    noise_dis: std::borrow::Cow<'a, [f32]>,
    pairs: usize,
    t_obs: usize,
    h: usize,
    w: usize,
    /// Floats of one pair's maps, `T_obs * H * W`.
    pair_len: usize,
}

/// A task's buffers for [`PairBlock::driving_space`]: the pair's `K'_n` and `C_n` maps and
/// the depthwise pass's padded rows.
#[derive(Default)]
struct PairScratch {
    kn: Vec<f32>,
    cn: Vec<f32>,
    pad: Vec<f32>,
}

impl<'a> PairBlock<'a> {
    fn new(
        net: &'a InteractionNetwork,
        features: ArrayView3<f32>,
        basic_dis: ArrayView4<'a, f32>,
        noise_dis: ArrayView4<'a, f32>,
    ) -> Result<Self> {
        if features.shape()[0] != basic_dis.shape()[0] || noise_dis.dim() != basic_dis.dim() {
            return Err(Error::invalid(
                "driving_spaces",
                format!(
                    "features {:?}, basic_dis {:?} and noise_dis {:?} must hold the same pairs",
                    features.shape(),
                    basic_dis.shape(),
                    noise_dis.shape()
                ),
            ));
        }
        // K_b is needed only where the B-DIS is nonzero (`σ(K_b) · 0 = 0`): its last layer
        // runs per such cell inside Eq. 14's pass, on the K-net's hidden maps.
        let basic = match &net.k_b {
            Some(k_b) => Some((k_b, crate::stage!("interaction.k_b", k_b.hidden(features))?)),
            None => None,
        };
        let noise = match (&net.k_n, &net.c_n) {
            (Some(k_n), Some(c_n)) => Some([
                (k_n, crate::stage!("interaction.k_n", k_n.hidden(features))?),
                (c_n, crate::stage!("interaction.c_n", c_n.hidden(features))?),
            ]),
            _ => None,
        };
        let (pairs, t_obs, h, w) = basic_dis.dim();
        let flat = |a: ArrayView4<'a, f32>| -> std::borrow::Cow<'a, [f32]> {
            match a.to_slice() {
                Some(s) => std::borrow::Cow::Borrowed(s),
                None => std::borrow::Cow::Owned(a.iter().copied().collect()),
            }
        };
        Ok(Self {
            basic,
            noise,
            basic_dis: flat(basic_dis),
            noise_dis: flat(noise_dis),
            pairs,
            t_obs,
            h,
            w,
            pair_len: t_obs * h * w,
        })
    }

    /// `Dr` `[P, T_obs, H, W]`.
    fn shape(&self) -> (usize, usize, usize, usize) {
        (self.pairs, self.t_obs, self.h, self.w)
    }

    /// Pair `p`'s `Dr` `[T_obs, H, W]` (Eq. 14, then `h`) into `dst`: the pair's `K'_n` and
    /// `C_n` maps made into the scratch, then Eq. 14's maps made row by row inside the
    /// depthwise pass of `h`, so that `Dr` before `h` is never stored. Every value is written,
    /// unless a raster value read is NaN or infinite: then an error
    /// ([`InteractionNetwork::fusion`]).
    fn driving_space(
        &self,
        net: &InteractionNetwork,
        p: usize,
        scratch: &mut PairScratch,
        dst: &mut [std::mem::MaybeUninit<f32>],
    ) -> Result<()> {
        let (h, w, pair_len) = (self.h, self.w, self.pair_len);
        let noise = match &self.noise {
            Some(nets) => {
                for ((net, hidden), buf) in nets.iter().zip([&mut scratch.kn, &mut scratch.cn]) {
                    let hidden = Hidden::of(hidden)?;
                    buf.resize(pair_len, 0.0);
                    net.last_layer().forward_image_into(
                        hidden.pair(p),
                        hidden.hh,
                        hidden.hw,
                        false,
                        buf,
                    )?;
                }
                Some((scratch.kn.as_slice(), scratch.cn.as_slice()))
            }
            None => None,
        };
        let k_b = match &self.basic {
            Some((k_b, hidden)) => {
                let hidden = Hidden::of(hidden)?;
                Some(BasicWeight {
                    last: k_b.last_layer(),
                    hidden: hidden.pair(p),
                    hh: hidden.hh,
                    hw: hidden.hw,
                    h,
                    w,
                })
            }
            None => None,
        };
        let cells = p * pair_len..(p + 1) * pair_len;
        let terms = DrivingSpaceTerms {
            k_b,
            basic_dis: self.basic_dis.get(cells.clone()).unwrap_or(&[]),
            k_n: noise.map(|m| m.0),
            c_n: noise.map(|m| m.1),
            noise_dis: self.noise_dis.get(cells).unwrap_or(&[]),
        };
        net.h
            .depthwise_planes_into(h, w, dst, &mut scratch.pad, |plane, y, row| {
                terms.eval((plane * h + y) * w, row)
            })
    }
}

/// The pairs cut into chunks of at least [`PAIR_CHUNK`] pairs (the last may be shorter),
/// each of whole targets (`pair_target` is non-decreasing).
fn pair_chunks(pair_target: &[usize]) -> Vec<std::ops::Range<usize>> {
    let mut chunks = Vec::new();
    let mut start = 0;
    while start < pair_target.len() {
        let mut end = start;
        while end < pair_target.len()
            && (end - start < PAIR_CHUNK || pair_target[end] == pair_target[end - 1])
        {
            end += 1;
        }
        chunks.push(start..end);
        start = end;
    }
    chunks
}

/// A K-net's hidden maps `[P, C, hh, hw]` (`KNet::hidden`), contiguous, by pair.
struct Hidden<'a> {
    maps: &'a [f32],
    /// Floats per pair.
    image: usize,
    hh: usize,
    hw: usize,
}

impl<'a> Hidden<'a> {
    fn of(a: &'a Array4<f32>) -> Result<Self> {
        let (_, c, hh, hw) = a.dim();
        Ok(Self {
            maps: a
                .as_slice()
                .ok_or_else(|| Error::invalid("driving_spaces", "map is not contiguous"))?,
            image: c * hh * hw,
            hh,
            hw,
        })
    }

    /// Pair `p`'s maps `[C, hh, hw]`.
    fn pair(&self, p: usize) -> &'a [f32] {
        &self.maps[p * self.image..(p + 1) * self.image]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::AgentHistory;
    use crate::weights::WeightStore;

    /// Eq. 14 as written, on whole arrays: `σ(K_b(X)) ⊙ DB + σ(K'_n(X)) ⊙ max(DN, 1e-6)^
    /// softplus(C_n(X))` in f64 from the K-nets' full outputs, then `h`, then Eq. 16's
    /// `max_p ReLU(C_p(Dr_p))` over each target's pairs: the oracle of the fused pass.
    fn fusion_as_written(net: &InteractionNetwork, inputs: &NetworkInputs) -> Array4<f32> {
        let knet = |k: &Option<KNet>| {
            k.as_ref()
                .map(|k| k.forward(inputs.features.view()).unwrap())
        };
        let (k_b, k_n, c_n) = (knet(&net.k_b), knet(&net.k_n), knet(&net.c_n));
        let sigmoid = |v: f32| 1.0 / (1.0 + (-(v as f64)).exp());
        let softplus = |v: f32| {
            let v = v as f64;
            if v > 20.0 {
                v
            } else {
                v.exp().ln_1p()
            }
        };
        let dr = Array4::from_shape_fn(inputs.basic_dis.raw_dim(), |i| {
            let basic = k_b
                .as_ref()
                .map_or(0.0, |k| sigmoid(k[i]) * inputs.basic_dis[i] as f64);
            let noise = match (&k_n, &c_n) {
                (Some(kn), Some(cn)) => {
                    let dn = (inputs.noise_dis[i] as f64).max(DN_FLOOR as f64);
                    sigmoid(kn[i]) * dn.powf(softplus(cn[i]))
                }
                _ => 0.0,
            };
            (basic + noise) as f32
        });
        let dr = net.h.forward(dr.view()).unwrap();
        let maps = net.c_p.forward_with(dr.view(), true).unwrap();
        crate::kernels::max_over_agents(maps.view(), &inputs.pair_target, inputs.num_targets())
            .unwrap()
    }

    /// The fused pass (Eq. 14 cell by cell inside `h`'s depthwise pass, `C_p` and the max
    /// pair by pair, in chunks of targets) against Eq. 14-16 as written, on the `compact`
    /// fixture's weights and a scene of walkers whose pairs span more than one chunk: within
    /// 2e-6 of the largest map value (the engine's exponential and logarithm and the f32 sums
    /// against f64 for Eq. 14; measured 3.5e-7 on 114 pairs).
    #[test]
    fn the_fused_pass_computes_eq_14_to_16_as_written() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/fixtures/network_compact.weights.safetensors");
        let store = WeightStore::from_file(&path).unwrap();
        let config = store.config().clone();
        let net = InteractionNetwork::load(&store.root().pp("interaction"), &config).unwrap();
        // Twelve walkers a metre apart, most in each other's grids: pairs over several chunks.
        let agents: Vec<AgentHistory> = (0..12)
            .map(|i| {
                let (x0, y0) = ((i % 4) as f64, (i / 4) as f64);
                let (vx, vy) = (0.3 + 0.1 * i as f64, 0.2 - 0.05 * i as f64);
                AgentHistory {
                    id: crate::data::AgentId::from(i as i64),
                    positions: (0..config.t_obs)
                        .map(|t| [x0 + vx * t as f64 * 0.4, y0 + vy * t as f64 * 0.4])
                        .collect(),
                    width: 0.5,
                }
            })
            .collect();
        let inputs = crate::scene::build_inputs(&config, &agents).unwrap().inputs;
        assert!(
            inputs.pair_target.len() > 2 * PAIR_CHUNK,
            "{} pairs",
            inputs.pair_target.len()
        );
        let fused = net.fusion(&inputs).unwrap();
        let want = fusion_as_written(&net, &inputs);
        assert_eq!(fused.shape(), want.shape());
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0);
        let worst = fused
            .iter()
            .zip(&want)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(worst <= 2e-6 * scale, "worst {worst} of {scale}");
    }
}
