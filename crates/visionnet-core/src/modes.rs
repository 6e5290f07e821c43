//! Several futures per target from its predicted maps: `K` trajectories of `T` steps, each
//! with a probability, most of the maps' information instead of one point per step.
//!
//! The last step's map holds where the agent may end up. Its cells, highest logit first, are
//! the candidate endpoints, each kept greedily unless within [`NMS_RADIUS_M`] of one already
//! kept (non-maximum suppression), until `K` are kept: the first is the map's highest peak,
//! then come the other peaks and the flanks of the peaks, in the order of their logits. A
//! mode's probability is the softmax mass of the last map's cells nearest its endpoint (every
//! cell goes to its nearest kept endpoint), so the probabilities of the `K` modes sum to 1.
//!
//! An endpoint that is a peak of its own (a local maximum of the logits: no higher neighbour
//! among the eight) is a distinct future, and it is followed back through the earlier steps'
//! maps, so that the mode is a path and not `K` independent points: at step `t` the search
//! starts from the straight line between the agent's last observed position and the mode's
//! position at step `t + 1` (the point `(t + 1) / (t + 2)` of the way along it), takes the
//! nearest local maximum within [`SEARCH_RADIUS_M`] of it, and decodes there with the
//! soft-argmax window of the model's `decode_window` centred on that cell. (Not moved to its
//! own mean as `decode_centre = "mean"` would: on a map with two peaks the moving window
//! slides from the weaker to the stronger, so every mode would end on mode 1.)
//!
//! An endpoint on the flank of a peak is a variation of that future (faster, slower, more to
//! one side): it ends at its cell's centre (a window there would slide back up the flank), and
//! its path leaves mode 1's in proportion to time, `first(s) + (s + 1) / T * (end -
//! first(T))` in the target frame, as a path that drifts steadily from mode 1 would.
//!
//! Mode 1 is the last map's highest peak, decoded at every step exactly as
//! [`crate::decode::decode_world`] decodes it: the single prediction `visionnet predict` makes,
//! unchanged. The other modes follow in order of probability.

use ndarray::{ArrayView2, ArrayView3, ArrayView4, Axis};

use crate::config::{Config, DecodeCentre};
use crate::decode::{argmax_in, decode_map, soft_argmax_at};
use crate::error::{Error, Result};
use crate::frame::{Grid, TargetFrame};
use crate::predictor::Prediction;

/// Two kept endpoints are at least this far apart (metres; 3 cells of `compact`). Chosen on
/// the val splits for `K = 20` (docs/modes.md).
pub const NMS_RADIUS_M: f64 = 0.75;

/// How far from the straight-line guess a mode's earlier positions are searched (metres).
pub const SEARCH_RADIUS_M: f64 = 1.0;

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
    let grid = Grid::future(config);
    let last = logits.index_axis(ndarray::Axis(0), t - 1);
    let peaks = endpoints(last, (NMS_RADIUS_M / grid.cell).max(1.0), k);
    let mass = masses(last, &peaks);
    let (window, centre) = (config.decode_window, config.decode_centre);
    let search = (SEARCH_RADIUS_M / grid.cell).ceil() as usize;
    // Mode 1: the single prediction, in the target frame (step `s`'s map is offset by its
    // origin).
    let first: Vec<[f64; 2]> = (0..t)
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
        .collect();
    let mut modes: Vec<Mode> = peaks
        .iter()
        .zip(&mass)
        .enumerate()
        .map(|(m, (&peak, &probability))| {
            // Positions in the target frame (future step `s`'s map is offset by its origin).
            let mut local = vec![[0.0f64; 2]; t];
            if m == 0 {
                local.clone_from(&first);
            } else if !is_local_max(last, peak.0, peak.1) {
                // An endpoint on the flank of a peak: its cell's centre, reached by a path
                // that leaves mode 1's in proportion to time.
                let o = frame.future_origin(t - 1);
                let c = grid.centre(peak.0, peak.1);
                let end = [c[0] + o[0], c[1] + o[1]];
                let off = [end[0] - first[t - 1][0], end[1] - first[t - 1][1]];
                for (s, q) in local.iter_mut().enumerate() {
                    let f = (s + 1) as f64 / t as f64;
                    *q = [first[s][0] + f * off[0], first[s][1] + f * off[1]];
                }
            }
            let followed = m > 0 && is_local_max(last, peak.0, peak.1);
            for s in (0..t).rev().filter(|_| followed) {
                let map = logits.index_axis(ndarray::Axis(0), s);
                let o = frame.future_origin(s);
                let q = if s == t - 1 {
                    soft_argmax_at(&grid, window, DecodeCentre::Argmax, map, peak, map[peak])
                } else {
                    let next = local[s + 1];
                    let f = (s + 1) as f64 / (s + 2) as f64;
                    let guess = [f * next[0] - o[0], f * next[1] - o[1]];
                    let (rows, cols) = around(&grid, guess, search);
                    let best = nearest_peak(map, &grid, guess, rows.clone(), cols.clone())
                        .unwrap_or_else(|| argmax_in(map, rows, cols).0);
                    soft_argmax_at(&grid, window, DecodeCentre::Argmax, map, best, map[best])
                };
                local[s] = [q[0] + o[0], q[1] + o[1]];
            }
            Mode {
                positions: local.iter().map(|&q| frame.to_world(q)).collect(),
                probability,
            }
        })
        .collect();
    // Mode 1 stays first; the rest by probability (a stable sort keeps ties in peak order).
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
            let mut modes = decode_modes(config, logits.index_axis(Axis(0), i), frame, k)?;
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

/// The local maximum of the map (no higher neighbour among the eight) among rows `rows` and
/// columns `cols` nearest the local position `q`; `None` if there is none. A maximum, not the
/// region's highest cell: near a stronger mode the region's highest cell is on that mode's
/// flank, at the region's edge.
fn nearest_peak(
    map: ArrayView2<f32>,
    grid: &Grid,
    q: [f64; 2],
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
) -> Option<(usize, usize)> {
    let mut best: Option<((usize, usize), f64)> = None;
    for h in rows {
        for w in cols.clone() {
            if !is_local_max(map, h, w) {
                continue;
            }
            let c = grid.centre(h, w);
            let d = (c[0] - q[0]).powi(2) + (c[1] - q[1]).powi(2);
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some(((h, w), d));
            }
        }
    }
    best.map(|(cell, _)| cell)
}

/// Whether cell `(h, w)` is finite and no lower than any of its eight neighbours (NaN
/// neighbours count as lower).
fn is_local_max(map: ArrayView2<f32>, h: usize, w: usize) -> bool {
    let (rows, cols) = map.dim();
    let v = map[[h, w]];
    if !v.is_finite() {
        return false;
    }
    (h.saturating_sub(1)..(h + 2).min(rows)).all(|y| {
        (w.saturating_sub(1)..(w + 2).min(cols)).all(|x| map[[y, x]] <= v || map[[y, x]].is_nan())
    })
}

/// Rows and columns within `radius` cells of the cell holding the local position `q`
/// (clamped into the grid when `q` lies outside it).
fn around(
    grid: &Grid,
    q: [f64; 2],
    radius: usize,
) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
    let clamp = |f: f64| (f.floor().max(0.0) as usize).min(grid.size - 1);
    let (h, w) = (clamp(grid.row_f(q[0])), clamp(grid.col_f(q[1])));
    let span = |c: usize| c.saturating_sub(radius)..(c + radius + 1).min(grid.size);
    (span(h), span(w))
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

/// The softmax mass of the map's cells nearest each peak (ties to the earlier peak); NaN
/// cells weigh nothing. Sums to 1 (all cells `-inf` or NaN: the first peak takes it all).
fn masses(map: ArrayView2<f32>, peaks: &[(usize, usize)]) -> Vec<f64> {
    let (rows, cols) = map.dim();
    let top = map
        .iter()
        .filter(|v| !v.is_nan())
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let mut mass = vec![0.0f64; peaks.len()];
    if !top.is_finite() {
        mass[0] = 1.0;
        return mass;
    }
    for h in 0..rows {
        for w in 0..cols {
            let v = map[[h, w]];
            if v.is_nan() {
                continue;
            }
            let nearest = (0..peaks.len())
                .min_by_key(|&j| {
                    let (dy, dx) = (peaks[j].0.abs_diff(h), peaks[j].1.abs_diff(w));
                    dy * dy + dx * dx
                })
                .expect("at least one peak");
            mass[nearest] += ((v - top) as f64).exp();
        }
    }
    let total: f64 = mass.iter().sum();
    mass.iter().map(|m| m / total).collect()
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

    /// Two futures, going on (weight 0.7) and turning left (0.3, 0.2 rad a step), both walking at 1 m/s in
    /// the target frame: the two modes are the two paths at every step, in that order, with
    /// probabilities near their weights; mode 1 is the single prediction to the bit.
    #[test]
    fn two_futures_give_two_paths_with_their_weights() {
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
            // From the fourth step the blobs are 1.25 m apart or more (4 sigma), from the sixth
            // 2.7 m, more than the decoder's window (1.75 m); until then the window around
            // each takes in the flank of the other, which biases it by up to 0.21 m.
            for (s, &p) in path.iter().enumerate().skip(3) {
                let tol = if s < 5 { 0.25 } else { 0.05 };
                assert!(
                    close(frame.to_local(mode.positions[s]), p, tol),
                    "step {s}: {:?} against {p:?}",
                    frame.to_local(mode.positions[s])
                );
            }
        }
        assert!((modes[0].probability - 0.7).abs() < 0.05, "{:?}", modes[0]);
        assert!((modes[1].probability - 0.3).abs() < 0.05, "{:?}", modes[1]);
        let single = decode_world(
            &config,
            logits.view().insert_axis(ndarray::Axis(0)),
            &[frame],
        );
        assert_eq!(modes[0].positions, single.unwrap()[0]);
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
    /// the same way the single prediction does.
    #[test]
    fn anchored_maps_are_followed_in_their_own_frames() {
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
        // From the fourth step the two blobs are 1.6 m apart or more.
        for (s, &q) in right.iter().enumerate().skip(3) {
            let want = frame.future_to_world(s, q);
            assert!(close(modes[1].positions[s], want, 0.05), "step {s}");
        }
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

    /// On a map of one future, the modes after the first are its flanks: each ends on its
    /// endpoint cell's centre, at least the suppression radius from the others, and leaves
    /// mode 1's path in proportion to time.
    #[test]
    fn flank_modes_fan_out_from_mode_1() {
        let config = Config::compact();
        let t = config.t_future();
        let path: Vec<[f64; 2]> = (1..=t).map(|s| [0.4 * s as f64, 0.05 * s as f64]).collect();
        let logits = mixture(&config, &[(1.0, path)]);
        let frame = TargetFrame::new([3.0, 4.0], 1.1);
        let modes = decode_modes(&config, logits.view(), &frame, 5).unwrap();
        let grid = Grid::future(&config);
        let first: Vec<[f64; 2]> = modes[0]
            .positions
            .iter()
            .map(|&p| frame.to_local(p))
            .collect();
        let ends: Vec<[f64; 2]> = modes
            .iter()
            .map(|m| frame.to_local(m.positions[t - 1]))
            .collect();
        for (i, a) in ends.iter().enumerate() {
            for b in &ends[..i] {
                assert!(
                    (a[0] - b[0]).hypot(a[1] - b[1]) >= NMS_RADIUS_M - 0.2,
                    "{a:?} {b:?}"
                );
            }
        }
        for mode in &modes[1..] {
            let local: Vec<[f64; 2]> = mode.positions.iter().map(|&p| frame.to_local(p)).collect();
            let end = local[t - 1];
            let (h, w) = grid.cell_of(end).unwrap();
            assert!(close(grid.centre(h, w), end, 1e-9), "{end:?}");
            for s in 0..t {
                let f = (s + 1) as f64 / t as f64;
                let want = [
                    first[s][0] + f * (end[0] - first[t - 1][0]),
                    first[s][1] + f * (end[1] - first[t - 1][1]),
                ];
                assert!(close(local[s], want, 1e-9), "step {s}");
            }
        }
    }
}
