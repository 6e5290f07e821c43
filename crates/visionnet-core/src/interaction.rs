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
//! the thread that uses them. `K_b` is needed only where
//! the B-DIS is nonzero: its last layer runs cell by cell inside Eq. 14's pass
//! (docs/DESIGN.md, *Skipping the zeros*).

use ndarray::{s, Array4, ArrayView3, ArrayView4};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::inputs::{has_nonfinite, NetworkInputs, Rasters};
use crate::kernels::activation::{exp_in_range, fused, ln_tabled, sigmoid1};
use crate::kernels::conv::Conv2d;
use crate::kernels::deconv::ConvTranspose2d;
use crate::layers::{conv, ConvSpec, Decoder, Encoder, KNet};
use crate::weights::Vars;

/// Lower bound of the normalised N-DIS before the learned exponent (SPEC §5).
pub const DN_FLOOR: f32 = 1e-6;

/// At most this many pairs go through the K-nets at once (whole targets may exceed it): small
/// enough that the per-pair maps of one chunk (K-net outputs, `Dr`, `C_p`) stay in cache
/// between the passes.
const PAIR_CHUNK: usize = 32;

/// Block length of Eq. 14's pass (one AVX-512 register of floats).
const LANES: usize = 16;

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

    /// `C_p` of Eq. 16 (the 3x3 convolution whose ReLU'd outputs are maxed over a target's
    /// pairs).
    pub fn c_p(&self) -> &Conv2d {
        &self.c_p
    }

    /// The rasters Eq. 14's pass reads in full (and checks for NaN and infinity as it goes,
    /// see [`Self::fusion`]): the B-DIS with `K_b`, the N-DIS with `K'_n` and `C_n`.
    pub(crate) fn rasters_read(&self) -> Rasters {
        Rasters {
            basic_dis: self.k_b.is_some(),
            noise_dis: self.k_n.is_some() && self.c_n.is_some(),
        }
    }

    /// Eq. 14 for a block of pairs: `Dr` `[P, T_obs, H, W]`; `nonfinite` is set if a raster
    /// it reads ([`Self::rasters_read`]) holds a NaN or an infinity.
    ///
    /// The K-nets' first layers run on the whole block (one GEMM each); their last layers,
    /// Eq. 14 and `h` run pair by pair, one task each: a pair's `K'_n` and `C_n` maps are
    /// made into the task's buffers and read back while still in cache, and never exist for
    /// the whole block. (The forward pass itself goes on to `C_p` pair by pair too, without
    /// storing `Dr`: [`Self::fusion`].)
    pub fn driving_spaces(
        &self,
        features: ArrayView3<f32>,
        basic_dis: ArrayView4<f32>,
        noise_dis: ArrayView4<f32>,
        nonfinite: &AtomicBool,
    ) -> Result<Array4<f32>> {
        let block = PairBlock::new(self, features, basic_dis, noise_dis)?;
        let (pairs, pair_len) = (block.pairs, block.pair_len);
        let mut dr: Vec<f32> = Vec::with_capacity(pairs * pair_len);
        if pair_len > 0 {
            crate::stage!(
                "interaction.eq14_h",
                dr.spare_capacity_mut()[..pairs * pair_len]
                    .par_chunks_mut(pair_len)
                    .enumerate()
                    .try_for_each_init(PairScratch::default, |scratch, (p, dst)| {
                        block.driving_space(self, p, nonfinite, scratch, dst)
                    })
            )?;
        }
        // SAFETY: every pair's task wrote its `pair_len` outputs (none failed).
        unsafe { dr.set_len(pairs * pair_len) };
        Array4::from_shape_vec(block.shape(), dr)
            .map_err(|e| Error::invalid("driving_spaces", e.to_string()))
    }

    /// The fusion maps `M` `[N, T_obs, H, W]` of Eq. 16.
    ///
    /// The chunks of pairs are independent (each holds whole targets), so they run side by
    /// side on the pool as well as inside their layers: a chunk's short layers no longer wait
    /// for one another across threads.
    ///
    /// Eq. 14's pass reads every value of the rasters of [`Self::rasters_read`] and notes any
    /// NaN or infinity; if it saw one, the result is the error of the inputs' own scan of
    /// those rasters (which [`crate::model::VisionNet::forward`] therefore leaves out of its
    /// upfront validation: one pass over them instead of two).
    pub fn fusion(&self, inputs: &NetworkInputs) -> Result<Array4<f32>> {
        let n = inputs.num_targets();
        let shape = inputs.basic_dis.shape();
        let nonfinite = AtomicBool::new(false);
        let parts: Vec<Result<(usize, Array4<f32>)>> = pair_chunks(&inputs.pair_target)
            .into_par_iter()
            .map(|pairs| self.fuse_chunk(inputs, pairs, &nonfinite))
            .collect();
        if nonfinite.load(Ordering::Relaxed) {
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
    /// (Eq. 14 and `h`, [`Self::driving_spaces`]' per-pair work) into the task's buffer,
    /// then `C_p` with its ReLU and the running max onto the target's map
    /// ([`Conv2d::forward_relu_max_onto`]), while `Dr` is still in cache: the pairs' `Dr`
    /// are never stored together. The same bits as `C_p` with its ReLU on the stored `Dr`,
    /// then [`crate::kernels::max_over_agents`] (the max from zero, in pair order).
    fn fuse_chunk(
        &self,
        inputs: &NetworkInputs,
        pairs: std::ops::Range<usize>,
        nonfinite: &AtomicBool,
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
                                block.driving_space(self, p, nonfinite, scratch, uninit)?;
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

    /// Pair `p`'s `Dr` `[T_obs, H, W]` (Eq. 14, then `h`) into `dst` (every value written):
    /// the pair's `K'_n` and `C_n` maps made into the scratch, then Eq. 14's maps made row by
    /// row inside the depthwise pass of `h`, so that `Dr` before `h` is never stored.
    fn driving_space(
        &self,
        net: &InteractionNetwork,
        p: usize,
        nonfinite: &AtomicBool,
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
            nonfinite,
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

/// `K_b` (before its sigmoid) of one pair, evaluated cell by cell: its last layer on the
/// K-net's hidden maps `[C, hh, hw]` of the pair.
struct BasicWeight<'a> {
    last: &'a ConvTranspose2d,
    hidden: &'a [f32],
    hh: usize,
    hw: usize,
    h: usize,
    w: usize,
}

impl BasicWeight<'_> {
    /// `K_b` at flat offset `at` of the pair's `[T_obs, H, W]` maps.
    #[inline(always)]
    fn at(&self, at: usize) -> f32 {
        let (step, cell) = (at / (self.h * self.w), at % (self.h * self.w));
        self.last.output_at(
            self.hidden,
            self.hh,
            self.hw,
            step,
            cell / self.w,
            cell % self.w,
        )
    }
}

/// The maps of Eq. 14 for one pair, flat and row-aligned.
struct DrivingSpaceTerms<'a> {
    k_b: Option<BasicWeight<'a>>,
    basic_dis: &'a [f32],
    k_n: Option<&'a [f32]>,
    c_n: Option<&'a [f32]>,
    noise_dis: &'a [f32],
    /// Set when a raster value read is NaN or infinite.
    nonfinite: &'a AtomicBool,
}

impl DrivingSpaceTerms<'_> {
    /// `dst[i] = σ(K_b) DB + σ(K'_n) max(DN, 1e-6)^softplus(C_n)` at flat offsets
    /// `start..start + dst.len()`, in one pass (`a^e` as `exp(e ln a)`).
    fn eval(&self, start: usize, dst: &mut [f32]) {
        #[inline(always)]
        fn all_zero(v: &[f32]) -> bool {
            v.iter().fold(0u32, |a, &x| a | x.to_bits()) & 0x7fff_ffff == 0
        }
        /// The `N` cells from flat offset `at`. Where a raster block is all zero the term is
        /// known without reading it: `σ(K_b) · 0 = 0`, and `max(0, 1e-6)^e = exp(e ln 1e-6)`
        /// (the same arithmetic as the general case, with `ln` of the floor computed once).
        /// `N` is a constant, so each loop is one register wide, without a remainder. With
        /// AVX-512, [`wide`] takes the whole blocks instead (the same bits), this the cells
        /// past them.
        #[inline(always)]
        fn block<const N: usize, const F: bool>(
            t: &DrivingSpaceTerms,
            at: usize,
            d: &mut [f32; N],
        ) {
            let cells = at..at + N;
            let take = |a: &'_ [f32]| -> [f32; N] {
                a[cells.clone()].try_into().expect("a block of N cells")
            };
            let note_nonfinite = |v: &[f32; N]| {
                if has_nonfinite(v) {
                    t.nonfinite.store(true, Ordering::Relaxed);
                }
            };
            *d = [0.0; N];
            if let Some(kb) = &t.k_b {
                let b = take(t.basic_dis);
                note_nonfinite(&b);
                if !all_zero(&b) {
                    for i in 0..N {
                        if b[i] != 0.0 {
                            d[i] = sigmoid1::<F>(kb.at(at + i)) * b[i];
                        }
                    }
                }
            }
            if let (Some(kn), Some(cn)) = (t.k_n, t.c_n) {
                let (kn, cn, noise_dis) = (take(kn), take(cn), take(t.noise_dis));
                note_nonfinite(&noise_dis);
                if all_zero(&noise_dis) {
                    let ln_floor = ln_tabled::<F>(DN_FLOOR);
                    for i in 0..N {
                        d[i] += noise_term::<F>(kn[i], cn[i], ln_floor);
                    }
                } else {
                    for i in 0..N {
                        let ln_dn = ln_tabled::<F>(noise_dis[i].max(DN_FLOOR));
                        d[i] += noise_term::<F>(kn[i], cn[i], ln_dn);
                    }
                }
            }
        }
        #[inline(always)]
        fn body<const F: bool>(t: &DrivingSpaceTerms, start: usize, dst: &mut [f32]) {
            // Blocks of 16 lanes, then the cells past the last whole block one by one.
            let (blocks, rest) = dst.as_chunks_mut::<LANES>();
            let tail = start + blocks.len() * LANES;
            for (i, d) in blocks.iter_mut().enumerate() {
                block::<LANES, F>(t, start + i * LANES, d);
            }
            for (j, d) in rest.iter_mut().enumerate() {
                block::<1, F>(t, tail + j, std::array::from_mut(d));
            }
        }
        #[cfg(target_arch = "x86_64")]
        {
            /// Blocks per group in [`wide`]: a group's noise terms are computed side by side
            /// ([`noise_term_lanes_n`]), so that their long dependency chains overlap (0.99 of
            /// the forward pass at both presets against one block at a time).
            const GROUP: usize = 4;
            /// [`wide`]'s work on the `G` blocks at offsets `at` (from `start`) into `out`:
            /// returns their lanes whose B-DIS or N-DIS value is not finite.
            #[target_feature(enable = "avx512f,avx512dq,avx512vl,fma")]
            #[inline]
            unsafe fn group<const G: usize>(
                t: &DrivingSpaceTerms,
                start: usize,
                at: [usize; G],
                out: [&mut [f32; LANES]; G],
            ) -> u16 {
                use std::arch::x86_64::*;
                let magnitude = _mm512_set1_epi32(0x7fff_ffff);
                let exponent = _mm512_set1_epi32(0x7f80_0000);
                // Lanes whose value has an all-ones exponent (NaN or infinity).
                let nonfinite =
                    |v: __m512i| _mm512_cmpeq_epi32_mask(_mm512_and_si512(v, exponent), exponent);
                let mut seen: u16 = 0;
                let mut acc = [_mm512_setzero_ps(); G];
                if let Some(kb) = &t.k_b {
                    for (a, &at) in acc.iter_mut().zip(&at) {
                        let db = &t.basic_dis[start + at..start + at + LANES];
                        let b = _mm512_loadu_si512(db.as_ptr().cast());
                        seen |= nonfinite(b);
                        if _mm512_test_epi32_mask(b, magnitude) != 0 {
                            let mut lanes = [0.0f32; LANES];
                            for (l, v) in lanes.iter_mut().enumerate() {
                                if db[l] != 0.0 {
                                    *v = sigmoid1::<true>(kb.at(start + at + l)) * db[l];
                                }
                            }
                            *a = _mm512_loadu_ps(lanes.as_ptr());
                        }
                    }
                }
                if let (Some(kn), Some(cn)) = (t.k_n, t.c_n) {
                    let dn = at.map(|at| {
                        let dn = t.noise_dis[start + at..start + at + LANES].as_ptr();
                        let raw = _mm512_loadu_si512(dn.cast());
                        seen |= nonfinite(raw);
                        // `None`: the block's N-DIS is all zero (the floor's logarithm).
                        (_mm512_test_epi32_mask(raw, magnitude) != 0).then_some(dn)
                    });
                    let terms = noise_term_lanes_n(
                        at.map(|at| kn[start + at..start + at + LANES].as_ptr()),
                        at.map(|at| cn[start + at..start + at + LANES].as_ptr()),
                        dn,
                    );
                    for (a, term) in acc.iter_mut().zip(terms) {
                        *a = _mm512_add_ps(*a, term);
                    }
                }
                for (o, a) in out.into_iter().zip(acc) {
                    _mm512_storeu_ps(o.as_mut_ptr(), a);
                }
                seen
            }
            /// [`body`] with the whole blocks in registers: each block's values are loaded
            /// from the maps once, with no copies of them on the stack, and its result stored
            /// once; the same operations in the same order (the B-DIS term into lanes, then
            /// the noise term added), so the same bits.
            #[target_feature(enable = "avx512f,avx512dq,avx512vl,fma")]
            unsafe fn wide(t: &DrivingSpaceTerms, start: usize, dst: &mut [f32]) {
                let (blocks, rest) = dst.as_chunks_mut::<LANES>();
                let end = start + blocks.len() * LANES;
                let mut seen: u16 = 0;
                let (groups, left) = blocks.as_chunks_mut::<GROUP>();
                let first = groups.len() * GROUP * LANES;
                for (g, chunk) in groups.iter_mut().enumerate() {
                    let at = std::array::from_fn(|b| (GROUP * g + b) * LANES);
                    seen |= group(t, start, at, chunk.each_mut());
                }
                for (r, b) in left.iter_mut().enumerate() {
                    seen |= group(t, start, [first + r * LANES], [b]);
                }
                if seen != 0 {
                    t.nonfinite.store(true, Ordering::Relaxed);
                }
                for (j, d) in rest.iter_mut().enumerate() {
                    block::<1, true>(t, end + j, std::array::from_mut(d));
                }
            }
            if crate::kernels::has_avx512() {
                // SAFETY: the CPU has the features `wide` was compiled for.
                return unsafe { wide(self, start, dst) };
            }
        }
        #[cfg(target_arch = "x86_64")]
        {
            /// Cells per block at the AVX2 level (one register of 8 floats).
            const LANES8: usize = 8;
            /// [`group`] on 8-lane blocks with AVX2 and FMA: the same steps in the same
            /// order, so the same bits; returns a mask of the blocks' lanes whose B-DIS or
            /// N-DIS value is not finite.
            #[target_feature(enable = "avx2,fma")]
            #[inline]
            unsafe fn group8<const G: usize>(
                t: &DrivingSpaceTerms,
                start: usize,
                at: [usize; G],
                out: [&mut [f32; LANES8]; G],
            ) -> u32 {
                use std::arch::x86_64::*;
                let magnitude = _mm256_set1_epi32(0x7fff_ffff);
                let exponent = _mm256_set1_epi32(0x7f80_0000);
                // Lanes whose value has an all-ones exponent (NaN or infinity).
                let nonfinite = |v: __m256i| {
                    let e = _mm256_cmpeq_epi32(_mm256_and_si256(v, exponent), exponent);
                    _mm256_movemask_ps(_mm256_castsi256_ps(e)) as u32
                };
                let mut seen: u32 = 0;
                let mut acc = [_mm256_setzero_ps(); G];
                if let Some(kb) = &t.k_b {
                    for (a, &at) in acc.iter_mut().zip(&at) {
                        let db = &t.basic_dis[start + at..start + at + LANES8];
                        let b = _mm256_loadu_si256(db.as_ptr().cast());
                        seen |= nonfinite(b);
                        if _mm256_testz_si256(b, magnitude) == 0 {
                            let mut lanes = [0.0f32; LANES8];
                            for (l, v) in lanes.iter_mut().enumerate() {
                                if db[l] != 0.0 {
                                    *v = sigmoid1::<true>(kb.at(start + at + l)) * db[l];
                                }
                            }
                            *a = _mm256_loadu_ps(lanes.as_ptr());
                        }
                    }
                }
                if let (Some(kn), Some(cn)) = (t.k_n, t.c_n) {
                    let dn = at.map(|at| {
                        let dn = t.noise_dis[start + at..start + at + LANES8].as_ptr();
                        let raw = _mm256_loadu_si256(dn.cast());
                        seen |= nonfinite(raw);
                        // `None`: the block's N-DIS is all zero (the floor's logarithm).
                        (_mm256_testz_si256(raw, magnitude) == 0).then_some(dn)
                    });
                    let terms = noise_term_lanes8_n(
                        at.map(|at| kn[start + at..start + at + LANES8].as_ptr()),
                        at.map(|at| cn[start + at..start + at + LANES8].as_ptr()),
                        dn,
                    );
                    for (a, term) in acc.iter_mut().zip(terms) {
                        *a = _mm256_add_ps(*a, term);
                    }
                }
                for (o, a) in out.into_iter().zip(acc) {
                    _mm256_storeu_ps(o.as_mut_ptr(), a);
                }
                seen
            }
            /// [`body`] at the AVX2 level: whole 8-cell blocks in registers, four at a time,
            /// the cells past them one by one (the same bits).
            #[target_feature(enable = "avx2,fma")]
            unsafe fn wide8(t: &DrivingSpaceTerms, start: usize, dst: &mut [f32]) {
                const GROUP8: usize = 4;
                let (blocks, rest) = dst.as_chunks_mut::<LANES8>();
                let end = start + blocks.len() * LANES8;
                let mut seen: u32 = 0;
                let (groups, left) = blocks.as_chunks_mut::<GROUP8>();
                let first = groups.len() * GROUP8 * LANES8;
                for (g, chunk) in groups.iter_mut().enumerate() {
                    let at = std::array::from_fn(|b| (GROUP8 * g + b) * LANES8);
                    seen |= group8(t, start, at, chunk.each_mut());
                }
                for (r, b) in left.iter_mut().enumerate() {
                    seen |= group8(t, start, [first + r * LANES8], [b]);
                }
                if seen != 0 {
                    t.nonfinite.store(true, Ordering::Relaxed);
                }
                for (j, d) in rest.iter_mut().enumerate() {
                    block::<1, true>(t, end + j, std::array::from_mut(d));
                }
            }
            if crate::kernels::isa::level() >= crate::kernels::Isa::Avx2 {
                // SAFETY: the CPU has the features `wide8` was compiled for.
                return unsafe { wide8(self, start, dst) };
            }
        }
        if fused() {
            body::<true>(self, start, dst)
        } else {
            body::<false>(self, start, dst)
        }
    }
}

/// Eq. 14's noise term of one cell, `σ(k) max(DN, 1e-6)^softplus(c)` with `ln_dn = ln
/// max(DN, 1e-6)`, as `e^(ln_dn · sp) / (1 + e^(-k))`: `sp = ln(1 + e^c)` (`c` above torch's
/// threshold 20) from `u = 1 + e^c` as `ln u + (e^c - (u - 1))` (the rounding of `u`
/// corrected; the correction's `/ u` is left out, as it matters only where `u` is near 1),
/// with [`exp_in_range`] and [`ln_tabled`]: three exponentials, one logarithm and one
/// division, where the textbook form (a sigmoid, a stable softplus and the power) takes two
/// divisions and the longer [`crate::kernels::activation::exp`] and `ln`. The arguments are
/// clamped to `exp_in_range`'s range: `e^c` at `c < -87` is `e^-87` instead of a
/// subnormal (1e-38 off), the power at an exponent below -87 is `e^-87` (1.6e-38 off), and
/// `e^-k` is capped at `e^88` (`σ(k)` below 6e-39 off). [`noise_term_lanes_n`] gives the same
/// bits on 16 cells; the test bounds the error against an f64 evaluation.
#[inline(always)]
fn noise_term<const F: bool>(k: f32, c: f32, ln_dn: f32) -> f32 {
    // `x.max(-87)` with NaN passing through, as `_mm512_max_ps(-87, x)`.
    let floor = |x: f32| if x < -87.0 { -87.0 } else { x };
    let a = exp_in_range::<F>(floor(c).min(20.0));
    let u = 1.0 + a;
    let sp = ln_tabled::<F>(u) + (a - (u - 1.0));
    let sp = if c > 20.0 { c } else { sp };
    let power = exp_in_range::<F>(floor(sp * ln_dn));
    let neg_k = -k;
    let e_neg_k = exp_in_range::<F>(if neg_k > 88.0 { 88.0 } else { floor(neg_k) });
    power / (1.0 + e_neg_k)
}

/// [`noise_term`] on `N` blocks of 16 cells, block `b` with `DN` all zero when `dn[b]` is
/// `None` (the same bits); each step is taken on all the blocks before the next
/// ([`crate::kernels::activation::lanes::exp_in_range_n`]), so that their long dependency
/// chains overlap.
///
/// # Safety
/// AVX-512F must be available; the pointers must each hold 16 floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn noise_term_lanes_n<const N: usize>(
    kn: [*const f32; N],
    cn: [*const f32; N],
    dn: [Option<*const f32>; N],
) -> [std::arch::x86_64::__m512; N] {
    use crate::kernels::activation::lanes::{exp_in_range_n, ln_tabled_n};
    use std::arch::x86_64::*;
    use std::array::from_fn;
    let k = _mm512_set1_ps;
    let one = k(1.0);
    let ln_dn: [__m512; N] = if dn.iter().all(Option::is_none) {
        [k(ln_tabled::<true>(DN_FLOOR)); N]
    } else {
        // A block with `DN` all zero takes the floor's logarithm by the same function.
        ln_tabled_n(from_fn(|i| match dn[i] {
            None => k(DN_FLOOR),
            Some(dn) => _mm512_max_ps(_mm512_loadu_ps(dn), k(DN_FLOOR)),
        }))
    };
    // max / min return their second operand where either is NaN: NaN passes through.
    let floor = |x: __m512| _mm512_max_ps(k(-87.0), x);
    let c: [__m512; N] = from_fn(|i| _mm512_loadu_ps(cn[i]));
    let a: [__m512; N] = exp_in_range_n(from_fn(|i| _mm512_min_ps(k(20.0), floor(c[i]))));
    let u: [__m512; N] = from_fn(|i| _mm512_add_ps(one, a[i]));
    let ln_u: [__m512; N] = ln_tabled_n(u);
    let sp: [__m512; N] = from_fn(|i| {
        let sp = _mm512_add_ps(ln_u[i], _mm512_sub_ps(a[i], _mm512_sub_ps(u[i], one)));
        let above = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(c[i], k(20.0));
        _mm512_mask_blend_ps(above, sp, c[i])
    });
    let power: [__m512; N] = exp_in_range_n(from_fn(|i| floor(_mm512_mul_ps(sp[i], ln_dn[i]))));
    let e_neg_k: [__m512; N] = exp_in_range_n(from_fn(|i| {
        let neg_k = _mm512_castsi512_ps(_mm512_xor_si512(
            _mm512_castps_si512(_mm512_loadu_ps(kn[i])),
            _mm512_set1_epi32(i32::MIN),
        ));
        _mm512_min_ps(k(88.0), floor(neg_k))
    }));
    from_fn(|i| _mm512_div_ps(power[i], _mm512_add_ps(one, e_neg_k[i])))
}

/// [`noise_term`] on `N` blocks of 8 cells with AVX2 and FMA, step by step as
/// [`noise_term_lanes_n`] (the same bits).
///
/// # Safety
/// AVX2 and FMA must be available; the pointers must each hold 8 floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn noise_term_lanes8_n<const N: usize>(
    kn: [*const f32; N],
    cn: [*const f32; N],
    dn: [Option<*const f32>; N],
) -> [std::arch::x86_64::__m256; N] {
    use crate::kernels::activation::lanes8::{exp_in_range_n, ln_tabled_n};
    use std::arch::x86_64::*;
    use std::array::from_fn;
    let k = _mm256_set1_ps;
    let one = k(1.0);
    let ln_dn: [__m256; N] = if dn.iter().all(Option::is_none) {
        [k(ln_tabled::<true>(DN_FLOOR)); N]
    } else {
        ln_tabled_n(from_fn(|i| match dn[i] {
            None => k(DN_FLOOR),
            Some(dn) => _mm256_max_ps(_mm256_loadu_ps(dn), k(DN_FLOOR)),
        }))
    };
    // max / min return their second operand where either is NaN: NaN passes through.
    let floor = |x: __m256| _mm256_max_ps(k(-87.0), x);
    let c: [__m256; N] = from_fn(|i| _mm256_loadu_ps(cn[i]));
    let a: [__m256; N] = exp_in_range_n(from_fn(|i| _mm256_min_ps(k(20.0), floor(c[i]))));
    let u: [__m256; N] = from_fn(|i| _mm256_add_ps(one, a[i]));
    let ln_u: [__m256; N] = ln_tabled_n(u);
    let sp: [__m256; N] = from_fn(|i| {
        let sp = _mm256_add_ps(ln_u[i], _mm256_sub_ps(a[i], _mm256_sub_ps(u[i], one)));
        let above = _mm256_cmp_ps::<_CMP_GT_OQ>(c[i], k(20.0));
        _mm256_blendv_ps(sp, c[i], above)
    });
    let power: [__m256; N] = exp_in_range_n(from_fn(|i| floor(_mm256_mul_ps(sp[i], ln_dn[i]))));
    let e_neg_k: [__m256; N] = exp_in_range_n(from_fn(|i| {
        let neg_k = _mm256_xor_ps(_mm256_loadu_ps(kn[i]), k(-0.0));
        _mm256_min_ps(k(88.0), floor(neg_k))
    }));
    from_fn(|i| _mm256_div_ps(power[i], _mm256_add_ps(one, e_neg_k[i])))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`noise_term`] against `σ(k) max(DN, 1e-6)^softplus(c)` in f64 over the K-nets' range
    /// and past torch's softplus threshold, `DN` from the floor to 1: within `2e-7 (4 +
    /// |ln_dn sp|)` relative (the float rounding of the exponent `ln_dn sp` alone is worth
    /// `6e-8 |ln_dn sp|`) or 1e-37 absolute (the clamped tails).
    #[test]
    fn noise_term_is_accurate() {
        let mut worst = 0.0f64;
        for i in 0..400 {
            let k = -30.0 + i as f32 * 0.15;
            for j in 0..400 {
                let c = -40.0 + j as f32 * 0.17;
                for dn in [0.0f32, 1e-9, 1e-6, 3e-4, 0.02, 0.3, 0.77, 1.0] {
                    let ln_dn = ln_tabled::<true>(dn.max(DN_FLOOR));
                    let got = noise_term::<true>(k, c, ln_dn) as f64;
                    let ln_dn = ln_tabled::<false>(dn.max(DN_FLOOR));
                    let plain = noise_term::<false>(k, c, ln_dn) as f64;
                    let (k, c, dnf) = (k as f64, c as f64, (dn as f64).max(DN_FLOOR as f64));
                    let sp = if c > 20.0 { c } else { c.exp().ln_1p() };
                    let want = dnf.powf(sp) / (1.0 + (-k).exp());
                    let scale = 2e-7 * (4.0 + (dnf.ln() * sp).abs());
                    let err = (got - want).abs().max((plain - want).abs());
                    if err > 1e-37 {
                        worst = worst.max(err / (want * scale));
                    }
                }
            }
        }
        assert!(worst <= 1.0, "worst error {worst} of the bound");
    }

    /// Eq. 14's pass on rows whose width is not a multiple of the block (the cells past the
    /// last whole block take the one-cell path) or of the group of four blocks (the blocks
    /// past the last group go one by one), against the formula cell by cell
    /// ([`noise_term`]): the same arithmetic, so the same bits.
    #[test]
    fn eq14_rows_of_any_width_match_the_formula() {
        for w in [1, 15, 16, 17, 37, 64, 100, 128] {
            let cells = 3 * w;
            let kn: Vec<f32> = (0..cells).map(|i| (i as f32 * 0.37).sin() * 6.0).collect();
            let cn: Vec<f32> = (0..cells).map(|i| (i as f32 * 0.11).cos() * 4.0).collect();
            // Zero blocks, mixed blocks and a value below the floor.
            let dn: Vec<f32> = (0..cells)
                .map(|i| match i % 40 {
                    0..=19 => 0.0,
                    20 => 1e-9,
                    k => k as f32 / 40.0,
                })
                .collect();
            let basic = vec![0.0f32; cells];
            let terms = DrivingSpaceTerms {
                k_b: None,
                basic_dis: &basic,
                k_n: Some(&kn),
                c_n: Some(&cn),
                noise_dis: &dn,
                nonfinite: &AtomicBool::new(false),
            };
            for row in 0..3 {
                let mut dst = vec![f32::NAN; w];
                terms.eval(row * w, &mut dst);
                for (x, &got) in dst.iter().enumerate() {
                    let i = row * w + x;
                    let want = if fused() {
                        noise_term::<true>(kn[i], cn[i], ln_tabled::<true>(dn[i].max(DN_FLOOR)))
                    } else {
                        noise_term::<false>(kn[i], cn[i], ln_tabled::<false>(dn[i].max(DN_FLOOR)))
                    };
                    assert_eq!(got.to_bits(), want.to_bits(), "w {w} row {row} cell {x}");
                }
            }
        }
    }
}
