//! Several futures per target from its predicted maps: `K` trajectories of `T` steps, each
//! with a probability, most of the maps' information instead of one point per step.
//!
//! Mode 1 is the single prediction `visionnet predict` makes, unchanged: the last map's
//! highest peak decoded at every step as [`crate::decode::decode_world`] decodes it, or, in
//! [`modes_after`], the target's final single prediction (constant velocity for someone
//! standing still, the `cv_blend` mix, the clearance).
//!
//! The last step's map holds where the agent may end up, and best-of-`K` scores the endpoint
//! nearest the truth; so the `K` endpoints are placed where they leave the agent, on average
//! over that map, nearest one of them: a weighted k-medians of the map's softmax over its
//! cells, mode 1's end held fixed. They start from the map's cells by logit, each kept
//! greedily unless within [`NMS_RADIUS_M`] of one already kept (non-maximum suppression: the
//! peaks, then the flanks of the peaks), and each iteration gives every cell to its nearest
//! endpoint and moves every endpoint but mode 1's one Weiszfeld step towards the geometric
//! median of its cells ([`MEDIAN_STEPS`] at most). A mode's probability is the softmax mass
//! of the last map's cells nearest its endpoint, so the `K` probabilities sum to 1.
//!
//! A mode's path leaves mode 1's in proportion to time and ends at its endpoint,
//! `first(s) + (s + 1) / T * (end - first(T))` in the target frame: a future that drifts
//! steadily from mode 1 (faster, slower, to one side, turning off). On the val splits this
//! did as well as following a peak back through the earlier steps' maps, and better than
//! placing each step's positions by the same medians on that step's map (docs/modes.md,
//! docs/DESIGN.md).
//! The other modes follow mode 1 in order of probability.

use ndarray::{ArrayView2, ArrayView3, ArrayView4, Axis};

use crate::config::Config;
use crate::decode::{argmax_in, decode_map};
use crate::error::{Error, Result};
use crate::frame::{Grid, TargetFrame};
use crate::predictor::Prediction;

/// The endpoints start at least this far apart (metres; 2 cells of `compact`), before the
/// medians move them. Chosen on the val splits for `K = 20` (docs/modes.md).
pub const NMS_RADIUS_M: f64 = 0.5;

/// One predicted future of a target.
#[derive(Debug, Clone, PartialEq)]
pub struct Mode {
    /// World position at each future step.
    pub positions: Vec<[f64; 2]>,
    /// The last map's softmax mass nearest this mode's endpoint.
    pub probability: f64,
}

/// The `k` modes of one target from its logits `[T, H, W]` drawn in `frame` on the grid of
/// `config`: mode 1 the single prediction, the others by probability (module note). An error
/// for `k = 0` or logits of the wrong size.
pub fn decode_modes(
    config: &Config,
    logits: ArrayView3<f32>,
    frame: &TargetFrame,
    k: usize,
) -> Result<Vec<Mode>> {
    modes_from(config, logits, frame, k, None)
}

/// [`decode_modes`] with mode 1 given (`first`, world positions, one per step) instead of
/// decoded from the maps: the endpoints are placed around its end and the other modes leave
/// its path. `None`: mode 1 as the maps decode it.
fn modes_from(
    config: &Config,
    logits: ArrayView3<f32>,
    frame: &TargetFrame,
    k: usize,
    first: Option<&[[f64; 2]]>,
) -> Result<Vec<Mode>> {
    let (t, h, w) = logits.dim();
    if k == 0 {
        return Err(Error::invalid("modes", "must be at least 1"));
    }
    if t == 0 || h != config.grid || w != config.grid {
        return Err(Error::shape(
            "logits",
            &[config.t_future(), config.grid, config.grid],
            &[t, h, w],
        ));
    }
    if k > h * w {
        return Err(Error::invalid(
            "modes",
            format!("{k}: more than the {} cells of a {h} x {w} map", h * w),
        ));
    }
    if let Some(f) = first.filter(|f| f.len() != t) {
        return Err(Error::invalid(
            "modes",
            format!("mode 1 has {} steps and the maps {t}", f.len()),
        ));
    }
    let grid = Grid::future(config);
    let last = logits.index_axis(ndarray::Axis(0), t - 1);
    let (window, centre) = (config.decode_window, config.decode_centre);
    // Mode 1 in the target frame: the given path, or the single prediction as the maps decode
    // it (step `s`'s map is offset by its origin).
    let first: Vec<[f64; 2]> = match first {
        Some(path) => path.iter().map(|&p| frame.to_local(p)).collect(),
        None => (0..t)
            .map(|s| {
                let q = decode_map(
                    &grid,
                    window,
                    centre,
                    logits.index_axis(ndarray::Axis(0), s),
                );
                let o = frame.future_origin(s);
                [q[0] + o[0], q[1] + o[1]]
            })
            .collect(),
    };
    // The endpoints in the last map's coordinates: mode 1's end, then the others, started
    // from the suppressed cells and moved to the medians of the mass nearest them.
    let o = frame.future_origin(t - 1);
    let end1 = [first[t - 1][0] - o[0], first[t - 1][1] - o[1]];
    let cells = endpoints(last, (NMS_RADIUS_M / grid.cell).max(1.0), k);
    let mut ends: Vec<[f64; 2]> = std::iter::once(end1)
        .chain(cells[1..].iter().map(|&(h, w)| grid.centre(h, w)))
        .collect();
    let support = Support::of(last, &grid);
    support.above(SUPPORT_FLOOR).medians(&mut ends);
    let mass = support.masses(&ends);
    let mut modes: Vec<Mode> = ends
        .iter()
        .zip(&mass)
        .enumerate()
        .map(|(m, (&end, &probability))| {
            // Positions in the target frame: mode 1's, or a path that leaves it in proportion
            // to time and ends at the mode's endpoint.
            let end = [end[0] + o[0], end[1] + o[1]];
            let off = [end[0] - first[t - 1][0], end[1] - first[t - 1][1]];
            let local: Vec<[f64; 2]> = (0..t)
                .map(|s| {
                    if m == 0 {
                        return first[s];
                    }
                    let f = (s + 1) as f64 / t as f64;
                    [first[s][0] + f * off[0], first[s][1] + f * off[1]]
                })
                .collect();
            Mode {
                positions: local.iter().map(|&q| frame.to_world(q)).collect(),
                probability,
            }
        })
        .collect();
    // Mode 1 stays first; the rest by probability (a stable sort keeps ties in their order).
    modes[1..].sort_by(|a, b| b.probability.total_cmp(&a.probability));
    Ok(modes)
}

/// The `k` modes of every target of `prediction`: decoded from its logits where it has them
/// ([`modes_after`]; mode 1 its positions), else its one path with probability 1 (the
/// baselines, the test-time views). An error for `k = 0`.
pub fn prediction_modes(prediction: &Prediction, k: usize) -> Result<Vec<Vec<Mode>>> {
    if k == 0 {
        return Err(Error::invalid("modes", "must be at least 1"));
    }
    match prediction
        .maps
        .as_ref()
        .and_then(|m| Some((m, m.logits.as_ref()?)))
    {
        Some((maps, logits)) if k > 1 => modes_after(
            &maps.config,
            logits.view(),
            &maps.frames,
            &prediction.positions,
            k,
        ),
        _ => Ok(certain(&prediction.positions)),
    }
}

/// The `k` modes of each target `i` of a scene from its logits `logits[i]` (`[N, T, H, W]`)
/// and its frame ([`decode_modes`]), mode 1 being `first[i]`: the target's single prediction,
/// which for a target standing still under the config's `standing_speed` is constant
/// velocity ([`crate::standing`]) rather than its maps' first mode, and under `cv_blend`
/// mixed with constant velocity ([`crate::cv_blend`]).
pub fn modes_after(
    config: &Config,
    logits: ArrayView4<f32>,
    frames: &[TargetFrame],
    first: &[Vec<[f64; 2]>],
    k: usize,
) -> Result<Vec<Vec<Mode>>> {
    if logits.shape()[0] != first.len() || frames.len() != first.len() {
        return Err(Error::invalid(
            "prediction",
            format!(
                "{} tracks, {} maps and {} frames",
                first.len(),
                logits.shape()[0],
                frames.len()
            ),
        ));
    }
    frames
        .iter()
        .zip(first)
        .enumerate()
        .map(|(i, (frame, first))| {
            let mut modes =
                modes_from(config, logits.index_axis(Axis(0), i), frame, k, Some(first))?;
            // To the bit (the frame's round trip may move it by an ulp).
            modes[0].positions.clone_from(first);
            Ok(modes)
        })
        .collect()
}

/// Each path as the one mode of its target, with probability 1.
pub fn certain(paths: &[Vec<[f64; 2]>]) -> Vec<Vec<Mode>> {
    paths
        .iter()
        .map(|p| {
            vec![Mode {
                positions: p.clone(),
                probability: 1.0,
            }]
        })
        .collect()
}

/// `k` endpoint cells of the map (at most its number of cells), at least `radius` cells
/// apart: the cells by logit, each kept unless near one kept before; when fewer than `k` are
/// that far apart, the nearer ones by logit after them. The first is the map's argmax (the
/// cell [`decode_map`] starts from).
fn endpoints(map: ArrayView2<f32>, radius: f64, k: usize) -> Vec<(usize, usize)> {
    let (rows, cols) = map.dim();
    let value = |h: usize, w: usize| {
        let v = map[[h, w]];
        if v.is_nan() {
            f32::NEG_INFINITY
        } else {
            v
        }
    };
    let mut cells: Vec<(f32, usize)> = (0..rows * cols)
        .map(|i| (value(i / cols, i % cols), i))
        .collect();
    // By logit, ties in row-major order (as the argmax's).
    cells.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    // The argmax (first of the highest cells in row-major order) leads, as decode_map's does.
    let (first, _) = argmax_in(map, 0..rows, 0..cols);
    let mut kept = vec![first];
    for &(_, i) in &cells {
        if kept.len() == k {
            break;
        }
        let c = (i / cols, i % cols);
        let far = kept.iter().all(|p| {
            let (dy, dx) = (p.0 as f64 - c.0 as f64, p.1 as f64 - c.1 as f64);
            dy * dy + dx * dx >= radius * radius
        });
        if far {
            kept.push(c);
        }
    }
    // More modes than the grid holds endpoints that far apart: the nearer cells, by logit.
    if kept.len() < k {
        let mut taken = vec![false; rows * cols];
        for p in &kept {
            taken[p.0 * cols + p.1] = true;
        }
        for &(_, i) in &cells {
            if kept.len() == k {
                break;
            }
            if !taken[i] {
                kept.push((i / cols, i % cols));
            }
        }
    }
    kept
}

/// A map's cells below this share of its most probable cell's probability are left out of
/// the endpoints' medians (not of their masses): what keeps the medians' work to the cells
/// that hold the map's mass (chosen with the iteration's length on the val splits,
/// docs/modes.md).
pub const SUPPORT_FLOOR: f64 = 1e-4;

/// Steps of the medians' iteration (each assigns every cell to its nearest endpoint, then
/// moves every endpoint but mode 1's one Weiszfeld step towards the median of its cells); it
/// stops earlier once no endpoint moves by more than [`SETTLED_M`].
pub const MEDIAN_STEPS: usize = 15;

/// An iteration in which no endpoint moves further than this (metres) is the last.
pub const SETTLED_M: f64 = 1e-3;

/// A map as a distribution over its cells' centres (local metres): the softmax probability
/// of every cell relative to the top cell's (unnormalised); NaN cells weigh nothing, and a
/// map with no finite cell has no support.
struct Support {
    points: Vec<[f64; 2]>,
    weights: Vec<f64>,
}

impl Support {
    fn of(map: ArrayView2<f32>, grid: &Grid) -> Self {
        let top = map
            .iter()
            .filter(|v| !v.is_nan())
            .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        let mut support = Support {
            points: Vec::new(),
            weights: Vec::new(),
        };
        if !top.is_finite() {
            return support;
        }
        for ((h, w), &v) in map.indexed_iter() {
            let weight = ((v - top) as f64).exp();
            if weight >= 0.0 {
                support.points.push(grid.centre(h, w));
                support.weights.push(weight);
            }
        }
        support
    }

    /// The cells holding at least `floor` of the top cell's probability.
    fn above(&self, floor: f64) -> Support {
        let (points, weights) = self
            .points
            .iter()
            .zip(&self.weights)
            .filter(|(_, &w)| w >= floor)
            .unzip();
        Support { points, weights }
    }

    /// The endpoint nearest `q` (ties to the earlier) and its squared distance.
    fn nearest(ends: &[[f64; 2]], q: [f64; 2]) -> (usize, f64) {
        let mut best = (0, f64::INFINITY);
        for (j, e) in ends.iter().enumerate() {
            let d = (e[0] - q[0]).powi(2) + (e[1] - q[1]).powi(2);
            if d < best.1 {
                best = (j, d);
            }
        }
        best
    }

    /// Moves every endpoint but the first (mode 1's, which stays) to the weighted median of
    /// the cells nearest it: the geometric median minimises the mean distance from the
    /// endpoint to where the map puts the agent, so the set of endpoints is the one that
    /// leaves the agent, on average over the map, nearest one of them (a weighted k-medians
    /// with one centre fixed, each iteration one Weiszfeld step). An endpoint with no cell
    /// stays.
    fn medians(&self, ends: &mut [[f64; 2]]) {
        let k = ends.len();
        let mut sums = vec![[0.0f64; 3]; k];
        for _ in 0..MEDIAN_STEPS {
            sums.iter_mut().for_each(|s| *s = [0.0; 3]);
            for (q, &w) in self.points.iter().zip(&self.weights) {
                let (j, d2) = Self::nearest(ends, *q);
                // Weiszfeld's weight `w / distance`, the distance floored at a millimetre so
                // that an endpoint on a cell's centre does not divide by zero.
                let f = w / d2.sqrt().max(1e-3);
                sums[j][0] += f * q[0];
                sums[j][1] += f * q[1];
                sums[j][2] += f;
            }
            let mut moved = 0.0f64;
            for (e, s) in ends.iter_mut().zip(&sums).skip(1) {
                if s[2] > 0.0 {
                    let next = [s[0] / s[2], s[1] / s[2]];
                    moved = moved.max((next[0] - e[0]).hypot(next[1] - e[1]));
                    *e = next;
                }
            }
            if moved <= SETTLED_M {
                break;
            }
        }
    }

    /// The probability nearest each endpoint (ties to the earlier), summing to 1; with no
    /// support, all of it on the first.
    fn masses(&self, ends: &[[f64; 2]]) -> Vec<f64> {
        let mut mass = vec![0.0f64; ends.len()];
        for (q, &w) in self.points.iter().zip(&self.weights) {
            mass[Self::nearest(ends, *q).0] += w;
        }
        let total: f64 = mass.iter().sum();
        if total > 0.0 {
            mass.iter_mut().for_each(|m| *m /= total);
        } else {
            mass[0] = 1.0;
        }
        mass
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::decode_world;
    use ndarray::Array3;

    /// Logits of a mixture of isotropic Gaussian blobs (`(weight, centre per step)`, σ = 0.3
    /// m) on every step's map: the log of the mixture density.
    fn mixture(config: &Config, blobs: &[(f64, Vec<[f64; 2]>)]) -> Array3<f32> {
        let grid = Grid::future(config);
        let t = blobs[0].1.len();
        let sigma2 = 0.3f64 * 0.3;
        Array3::from_shape_fn((t, grid.size, grid.size), |(s, h, w)| {
            let q = grid.centre(h, w);
            let density: f64 = blobs
                .iter()
                .map(|(weight, path)| {
                    let (dx, dy) = (q[0] - path[s][0], q[1] - path[s][1]);
                    weight * (-(dx * dx + dy * dy) / (2.0 * sigma2)).exp()
                })
                .sum();
            density.max(1e-30).ln() as f32
        })
    }

    fn close(a: [f64; 2], b: [f64; 2], tol: f64) -> bool {
        (a[0] - b[0]).abs() <= tol && (a[1] - b[1]).abs() <= tol
    }

    /// `path`'s positions leave `first`'s in proportion to time, ending at `path`'s end (in
    /// `frame`'s local coordinates).
    fn fans_from(frame: &TargetFrame, first: &[[f64; 2]], path: &[[f64; 2]]) -> bool {
        let t = first.len();
        let local = |p: [f64; 2]| frame.to_local(p);
        let (f_end, end) = (local(first[t - 1]), local(path[t - 1]));
        (0..t).all(|s| {
            let f = (s + 1) as f64 / t as f64;
            let q = local(first[s]);
            let want = [
                q[0] + f * (end[0] - f_end[0]),
                q[1] + f * (end[1] - f_end[1]),
            ];
            close(local(path[s]), want, 1e-9)
        })
    }

    /// Two futures, going on (weight 0.7) and turning left (0.3, 0.2 rad a step), both walking
    /// at 1 m/s in the target frame: the two modes end on the two futures' ends, in that
    /// order, with probabilities near their weights; mode 2's path leaves mode 1's in
    /// proportion to time; mode 1 is the single prediction to the bit.
    #[test]
    fn two_futures_give_two_modes_with_their_weights() {
        let config = Config::compact();
        let t = config.t_future();
        let straight: Vec<[f64; 2]> = (1..=t).map(|s| [0.4 * s as f64, 0.0]).collect();
        let turn: Vec<[f64; 2]> = (1..=t)
            .map(|s| {
                let a = 0.2 * s as f64;
                [0.4 * s as f64 * a.cos(), 0.4 * s as f64 * a.sin()]
            })
            .collect();
        let logits = mixture(&config, &[(0.7, straight.clone()), (0.3, turn.clone())]);
        let frame = TargetFrame::new([10.0, -3.0], 0.4);
        let modes = decode_modes(&config, logits.view(), &frame, 2).unwrap();
        assert_eq!(modes.len(), 2);
        for (mode, path) in modes.iter().zip([&straight, &turn]) {
            // The blobs' ends are 3.7 m apart, so each endpoint's cells are one blob's: the
            // geometric median of a blob sampled at the cells' centres lies on a centre or
            // between two, within half a cell (0.125 m) of the blob's centre.
            let end = frame.to_local(mode.positions[t - 1]);
            assert!(
                close(end, path[t - 1], 0.13),
                "{end:?} against {:?}",
                path[t - 1]
            );
        }
        assert!(fans_from(&frame, &modes[0].positions, &modes[1].positions));
        assert!((modes[0].probability - 0.7).abs() < 0.05, "{:?}", modes[0]);
        assert!((modes[1].probability - 0.3).abs() < 0.05, "{:?}", modes[1]);
        let single = decode_world(
            &config,
            logits.view().insert_axis(ndarray::Axis(0)),
            &[frame],
        );
        assert_eq!(modes[0].positions, single.unwrap()[0]);
    }

    /// Mode 1 given (as `modes_after` gives it, here the single prediction moved 0.3 m to
    /// one side): it is mode 1 to the bit, the other modes leave it in proportion to time, and
    /// the second future's mode still ends on it.
    #[test]
    fn a_given_mode_1_is_kept_and_the_others_leave_it() {
        let config = Config::compact();
        let t = config.t_future();
        let straight: Vec<[f64; 2]> = (1..=t).map(|s| [0.4 * s as f64, 0.0]).collect();
        let right: Vec<[f64; 2]> = (1..=t).map(|s| [0.4 * s as f64, -0.3 * s as f64]).collect();
        let logits = mixture(&config, &[(0.6, straight.clone()), (0.4, right.clone())]);
        let frame = TargetFrame::new([1.0, 2.0], -0.7);
        let first: Vec<[f64; 2]> = straight
            .iter()
            .map(|q| frame.to_world([q[0], q[1] + 0.3]))
            .collect();
        let logits4 = logits.view().insert_axis(ndarray::Axis(0));
        let modes = modes_after(&config, logits4, &[frame], std::slice::from_ref(&first), 3)
            .unwrap()
            .remove(0);
        assert_eq!(modes.len(), 3);
        assert_eq!(modes[0].positions, first);
        for mode in &modes[1..] {
            assert!(fans_from(&frame, &first, &mode.positions));
        }
        let ends: Vec<[f64; 2]> = modes
            .iter()
            .map(|m| frame.to_local(m.positions[t - 1]))
            .collect();
        assert!(
            ends.iter().any(|&e| close(e, right[t - 1], 0.13)),
            "{ends:?} against {:?}",
            right[t - 1]
        );
        let total: f64 = modes.iter().map(|m| m.probability).sum();
        assert!((total - 1.0).abs() < 1e-9, "{total}");
        let short = vec![first[0]; t - 1];
        assert!(modes_after(&config, logits4, &[frame], &[short], 3).is_err());
    }

    /// With one mode, the single prediction and all the mass; with more modes than peaks,
    /// still `k` distinct endpoints at least the suppression radius apart, probabilities
    /// summing to 1 and the modes after the first in order of probability.
    #[test]
    fn k_modes_are_distinct_and_their_probabilities_sum_to_one() {
        let config = Config::compact();
        let t = config.t_future();
        let path: Vec<[f64; 2]> = (1..=t).map(|s| [0.3 * s as f64, 0.1 * s as f64]).collect();
        let logits = mixture(&config, &[(1.0, path)]);
        let frame = TargetFrame::new([0.0, 0.0], 0.0);
        let one = decode_modes(&config, logits.view(), &frame, 1).unwrap();
        assert_eq!(one.len(), 1);
        assert_eq!(one[0].probability, 1.0);
        let modes = decode_modes(&config, logits.view(), &frame, 6).unwrap();
        assert_eq!(modes.len(), 6);
        assert_eq!(modes[0].positions, one[0].positions);
        let total: f64 = modes.iter().map(|m| m.probability).sum();
        assert!((total - 1.0).abs() < 1e-9, "{total}");
        assert!(modes[1..]
            .windows(2)
            .all(|w| w[0].probability >= w[1].probability));
        let peaks = endpoints(logits.index_axis(ndarray::Axis(0), t - 1), 4.0, 6);
        for (i, a) in peaks.iter().enumerate() {
            for b in &peaks[..i] {
                let d2 = a.0.abs_diff(b.0).pow(2) + a.1.abs_diff(b.1).pow(2);
                assert!(d2 >= 16, "{a:?} {b:?}");
            }
        }
    }

    /// Maps in the frame anchored on constant velocity: the modes come back in the world
    /// the same way the single prediction does, mode 2 ending on the second future's end in
    /// its map's own frame.
    #[test]
    fn anchored_maps_are_decoded_in_their_own_frames() {
        let config = Config {
            future_frame: crate::config::FutureFrame::ConstantVelocity,
            ..Config::compact()
        };
        let t = config.t_future();
        let frame = TargetFrame::new([2.0, 1.0], -0.3).with_advance([0.4, 0.0]);
        // Deviations from constant velocity, in each step's map: on, and drifting right.
        let on: Vec<[f64; 2]> = vec![[0.0, 0.0]; t];
        let right: Vec<[f64; 2]> = (1..=t).map(|s| [0.0, -0.4 * s as f64]).collect();
        let logits = mixture(&config, &[(0.6, on), (0.4, right.clone())]);
        let modes = decode_modes(&config, logits.view(), &frame, 2).unwrap();
        // Within half a cell of the blob's centre (as in the test of two futures).
        let end = frame.future_to_local(t - 1, modes[1].positions[t - 1]);
        assert!(close(end, right[t - 1], 0.13), "{end:?}");
        assert!(fans_from(&frame, &modes[0].positions, &modes[1].positions));
        let single = decode_world(
            &config,
            logits.view().insert_axis(ndarray::Axis(0)),
            &[frame],
        );
        assert_eq!(modes[0].positions, single.unwrap()[0]);
    }

    /// Bad arguments are errors; NaN and `-inf` maps decode without panicking.
    #[test]
    fn bad_arguments_are_errors_and_empty_maps_decode() {
        let config = Config::compact();
        let frame = TargetFrame::new([0.0, 0.0], 0.0);
        let g = config.grid;
        let logits = Array3::<f32>::from_elem((config.t_future(), g, g), f32::NAN);
        assert!(decode_modes(&config, logits.view(), &frame, 0).is_err());
        let small = Array3::<f32>::zeros((config.t_future(), g, g - 1));
        assert!(decode_modes(&config, small.view(), &frame, 2).is_err());
        let modes = decode_modes(&config, logits.view(), &frame, 3).unwrap();
        assert_eq!(modes.len(), 3);
        let total: f64 = modes.iter().map(|m| m.probability).sum();
        assert!((total - 1.0).abs() < 1e-9);
        let flat = Array3::<f32>::from_elem((config.t_future(), g, g), f32::NEG_INFINITY);
        assert_eq!(
            decode_modes(&config, flat.view(), &frame, 2).unwrap().len(),
            2
        );
        // As many modes as cells, past what the suppression radius allows; one more is an
        // error.
        let zeros = Array3::<f32>::zeros((config.t_future(), g, g));
        let all = decode_modes(&config, zeros.view(), &frame, g * g).unwrap();
        assert_eq!(all.len(), g * g);
        let total: f64 = all.iter().map(|m| m.probability).sum();
        assert!((total - 1.0).abs() < 1e-9);
        let err = decode_modes(&config, zeros.view(), &frame, g * g + 1).unwrap_err();
        assert!(err.to_string().contains("modes"), "{err}");
    }

    /// On a map of one future, the modes after the first share its mass around mode 1: the
    /// medians leave the agent nearer its nearest endpoint, on average over the map, than the
    /// suppressed cells they start from; every endpoint is the geometric median of the cells
    /// nearest it to within the iteration's tolerance; and every path leaves mode 1's in
    /// proportion to time.
    #[test]
    fn the_medians_cover_a_future_better_than_the_suppressed_cells() {
        let config = Config::compact();
        let t = config.t_future();
        let path: Vec<[f64; 2]> = (1..=t).map(|s| [0.4 * s as f64, 0.05 * s as f64]).collect();
        let logits = mixture(&config, &[(1.0, path)]);
        let frame = TargetFrame::new([3.0, 4.0], 1.1);
        let k = 5;
        let modes = decode_modes(&config, logits.view(), &frame, k).unwrap();
        for mode in &modes[1..] {
            assert!(fans_from(&frame, &modes[0].positions, &mode.positions));
        }
        let grid = Grid::future(&config);
        let last = logits.index_axis(ndarray::Axis(0), t - 1);
        let support = Support::of(last, &grid);
        let cost = |ends: &[[f64; 2]]| -> f64 {
            let total: f64 = support.weights.iter().sum();
            support
                .points
                .iter()
                .zip(&support.weights)
                .map(|(&q, &w)| w * Support::nearest(ends, q).1.sqrt())
                .sum::<f64>()
                / total
        };
        let ends: Vec<[f64; 2]> = modes
            .iter()
            .map(|m| frame.to_local(m.positions[t - 1]))
            .collect();
        let cells: Vec<[f64; 2]> = endpoints(last, NMS_RADIUS_M / grid.cell, k)
            .iter()
            .map(|&(h, w)| grid.centre(h, w))
            .collect();
        assert!(
            cost(&ends) < 0.9 * cost(&cells),
            "{} against {}",
            cost(&ends),
            cost(&cells)
        );
        // Near the median of each endpoint's cells: the gradient of their mean distance from
        // it is a small part of their mass (what 15 Weiszfeld steps leave, on cells below the
        // floor too).
        for (j, e) in ends.iter().enumerate().skip(1) {
            let mut g = [0.0f64; 2];
            for (&q, &w) in support.points.iter().zip(&support.weights) {
                let (nearest, d2) = Support::nearest(&ends, q);
                if nearest == j && d2 > 1e-12 {
                    let d = d2.sqrt();
                    g[0] += w * (e[0] - q[0]) / d;
                    g[1] += w * (e[1] - q[1]) / d;
                }
            }
            let mass: f64 = modes[j].probability * support.weights.iter().sum::<f64>();
            assert!(
                g[0].hypot(g[1]) < 0.15 * mass,
                "endpoint {j}: {g:?}, mass {mass}"
            );
        }
    }
}
