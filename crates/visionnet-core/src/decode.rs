//! Decoding predicted OGM logits into positions (SPEC §7).
//!
//! Per target and future step: the argmax cell of the logits (pre-sigmoid, `[N, T, H, W]`),
//! then the expectation of the softmax of the logits over the `decode_window x decode_window`
//! cells centred there (cells cut by the border are left out), with cell centres from Eq. 2.
//! With `decode_centre = "mean"` the window is then moved to the expectation it gives, until it
//! stops moving ([`DecodeCentre::Mean`]). The result is in each target's frame; [`decode_world`]
//! maps it back to the world.

use ndarray::{Array3, Array4, ArrayView2, ArrayView4, Axis};

use crate::config::{Config, DecodeCentre};
use crate::error::{Error, Result};
use crate::frame::{Grid, TargetFrame};

/// Most moves of the window in [`DecodeCentre::Mean`] (a numpy copy of this loop on the zara2
/// model's maps of 20 synthetic walkers, `conftest.straight_scene(20, seed=1)`, settled after 8
/// moves at the median, 18 at the 90th percentile, 30 at most).
pub const MEAN_ITERATIONS: usize = 32;

/// A move of the window below this many cells ends [`DecodeCentre::Mean`]'s iteration.
pub const MEAN_TOLERANCE_CELLS: f64 = 1e-4;

/// Soft-argmax of one `H x W` logit map around its argmax; local metres.
pub fn decode_map(
    grid: &Grid,
    window: usize,
    centre: DecodeCentre,
    logits: ArrayView2<f32>,
) -> [f64; 2] {
    let (rows, cols) = logits.dim();
    let (best, best_v) = argmax_in(logits, 0..rows, 0..cols);
    soft_argmax_at(grid, window, centre, logits, best, best_v)
}

/// The largest logit among rows `rows` and columns `cols` of the map and its cell: NaN never
/// wins, ties go to the first cell in row-major order; `-inf` (at the first cell) where every
/// cell there is NaN or `-inf`.
pub(crate) fn argmax_in(
    logits: ArrayView2<f32>,
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
) -> ((usize, usize), f32) {
    let mut best = (rows.start, cols.start);
    let mut best_v = f32::NEG_INFINITY;
    for h in rows {
        for w in cols.clone() {
            let v = logits[[h, w]];
            if v > best_v {
                best_v = v;
                best = (h, w);
            }
        }
    }
    (best, best_v)
}

/// The soft-argmax of the map around the cell `best` (logit `best_v`, the largest of the
/// cells it was chosen among): the expectation of the softmax over the window centred there,
/// then moved to its own expectation with [`DecodeCentre::Mean`]; local metres.
pub(crate) fn soft_argmax_at(
    grid: &Grid,
    window: usize,
    centre: DecodeCentre,
    logits: ArrayView2<f32>,
    best: (usize, usize),
    best_v: f32,
) -> [f64; 2] {
    let (rows, cols) = logits.dim();
    if !best_v.is_finite() {
        // All -inf or NaN: no information, answer the argmax cell's centre.
        return grid.centre(best.0, best.1);
    }
    let r = window / 2;
    let h_range = best.0.saturating_sub(r)..(best.0 + r + 1).min(rows);
    let w_range = best.1.saturating_sub(r)..(best.1 + r + 1).min(cols);
    let (mut sum, mut sx, mut sy) = (0.0f64, 0.0f64, 0.0f64);
    for h in h_range {
        for w in w_range.clone() {
            let v = logits[[h, w]];
            if v.is_nan() {
                continue;
            }
            let e = ((v - best_v) as f64).exp();
            sum += e;
            sx += e * grid.row_centre(h);
            sy += e * grid.col_centre(w);
        }
    }
    match centre {
        DecodeCentre::Argmax => [sx / sum, sy / sum],
        DecodeCentre::Mean => {
            // In cell units (row h spans [h, h + 1)); the window above is the one centred on
            // the argmax cell's centre, so its expectation is the first move.
            let start = [grid.row_f(sx / sum), grid.col_f(sy / sum)];
            let m = recentre(logits, best, best_v, window, start);
            [grid.x_min + m[0] * grid.cell, grid.y_min + m[1] * grid.cell]
        }
    }
}

/// The fixed point of "centre the window on its expectation", from `m` (cell units).
fn recentre(
    logits: ArrayView2<f32>,
    best: (usize, usize),
    best_v: f32,
    window: usize,
    mut m: [f64; 2],
) -> [f64; 2] {
    let (rows, cols) = logits.dim();
    // The softmax weights of the cells around the argmax, computed once each (the window
    // moves over them many times); cells beyond this box are computed where reached.
    let reach = window / 2 + 4;
    let side = 2 * reach + 1;
    let mut cached = vec![f64::NAN; side * side];
    let compute = |h: usize, w: usize| -> f64 {
        let v = logits[[h, w]];
        // NaN cells weigh nothing (as in the argmax-centred window).
        if v.is_nan() {
            0.0
        } else {
            ((v - best_v) as f64).exp()
        }
    };
    let mut weight = |h: usize, w: usize| -> f64 {
        // Offsets into the box, which starts `reach` cells before the argmax.
        let (dh, dw) = (
            (h + reach).wrapping_sub(best.0),
            (w + reach).wrapping_sub(best.1),
        );
        if dh >= side || dw >= side {
            return compute(h, w);
        }
        let slot = &mut cached[dh * side + dw];
        if slot.is_nan() {
            *slot = compute(h, w);
        }
        *slot
    };
    let window = window as f64;
    // Fraction of cell `i` inside `[lo, hi)`.
    let overlap =
        |i: usize, lo: f64, hi: f64| ((i as f64 + 1.0).min(hi) - (i as f64).max(lo)).max(0.0);
    let span = |c: f64, n: usize| {
        let (lo, hi) = (c - window / 2.0, c + window / 2.0);
        let first = lo.floor().max(0.0) as usize;
        let last = (hi.ceil().max(0.0) as usize).min(n);
        (lo, hi, first..last)
    };
    for _ in 0..MEAN_ITERATIONS {
        let (h_lo, h_hi, h_range) = span(m[0], rows);
        let (w_lo, w_hi, w_range) = span(m[1], cols);
        let (mut sum, mut su, mut sv) = (0.0f64, 0.0f64, 0.0f64);
        for h in h_range {
            let fh = overlap(h, h_lo, h_hi);
            if fh == 0.0 {
                continue;
            }
            for w in w_range.clone() {
                let e = fh * overlap(w, w_lo, w_hi) * weight(h, w);
                sum += e;
                su += e * (h as f64 + 0.5);
                sv += e * (w as f64 + 0.5);
            }
        }
        // Never NaN (NaN cells weigh nothing, the rest are at most the finite maximum).
        if sum <= 0.0 {
            break;
        }
        let next = [su / sum, sv / sum];
        let moved = (next[0] - m[0]).abs().max((next[1] - m[1]).abs());
        m = next;
        if moved < MEAN_TOLERANCE_CELLS {
            break;
        }
    }
    m
}

/// Decodes logits `[N, T, H, W]` into positions `[N, T, 2]` in each step's map coordinates
/// (the target frame unless the config's `future_frame` moves them).
/// The maps as the decoder reads them: the softmax of each `[H, W]` map of `logits`
/// `[N, T, H, W]`, a probability per cell summing to 1 over each map (NaN cells hold 0; a map
/// with no finite logit is all 0).
pub fn probability_maps(logits: ArrayView4<f32>) -> Array4<f32> {
    let mut out = logits.to_owned();
    for mut target in out.axis_iter_mut(Axis(0)) {
        for mut map in target.axis_iter_mut(Axis(0)) {
            let top = map
                .iter()
                .filter(|v| !v.is_nan())
                .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            if !top.is_finite() {
                map.fill(0.0);
                continue;
            }
            let mut sum = 0.0f64;
            for v in map.iter_mut() {
                let e = if v.is_nan() {
                    0.0
                } else {
                    ((*v - top) as f64).exp()
                };
                sum += e;
                *v = e as f32;
            }
            map.mapv_inplace(|e| (e as f64 / sum) as f32);
        }
    }
    out
}

pub fn decode_positions(config: &Config, logits: ArrayView4<f32>) -> Array3<f64> {
    let grid = Grid::future(config);
    let (n, t, _, _) = logits.dim();
    let mut out = Array3::<f64>::zeros((n, t, 2));
    for i in 0..n {
        for s in 0..t {
            let q = decode_map(
                &grid,
                config.decode_window,
                config.decode_centre,
                logits.slice(ndarray::s![i, s, .., ..]),
            );
            out[[i, s, 0]] = q[0];
            out[[i, s, 1]] = q[1];
        }
    }
    out
}

/// Decodes logits `[N, T, H, W]` and maps each target's positions to the world (through each
/// step's map frame, [`TargetFrame::future_to_world`]).
pub fn decode_world(
    config: &Config,
    logits: ArrayView4<f32>,
    frames: &[TargetFrame],
) -> Result<Vec<Vec<[f64; 2]>>> {
    let (n, t, h, w) = logits.dim();
    if n != frames.len() || h != config.grid || w != config.grid {
        return Err(Error::shape(
            "logits",
            &[frames.len(), t, config.grid, config.grid],
            &[n, t, h, w],
        ));
    }
    let local = decode_positions(config, logits);
    Ok(frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            (0..t)
                .map(|s| f.future_to_world(s, [local[[i, s, 0]], local[[i, s, 1]]]))
                .collect()
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::raster::draw_ogm;
    use ndarray::Array4;
    use proptest::prelude::*;

    fn render(config: &Config, points: &[[f64; 2]]) -> Array4<f32> {
        let grid = Grid::new(config);
        let mut maps = Array4::<f32>::zeros((1, points.len(), grid.size, grid.size));
        for (s, &q) in points.iter().enumerate() {
            let mut slice = maps.slice_mut(ndarray::s![0, s, .., ..]);
            draw_ogm(&grid, slice.as_slice_mut().unwrap(), q);
        }
        maps
    }

    proptest! {
        #[test]
        fn decoding_a_rendered_ogm_returns_the_track(x0 in -3.0..3.0f64, y0 in -3.0..3.0f64,
                                                     vx in -0.6..0.6f64, vy in -0.6..0.6f64,
                                                     mean in proptest::bool::ANY) {
            let config = Config {
                decode_centre: if mean { DecodeCentre::Mean } else { DecodeCentre::Argmax },
                ..Config::compact()
            };
            let points: Vec<[f64; 2]> =
                (1..=12).map(|t| [x0 + vx * t as f64, y0 + vy * t as f64]).collect();
            let logits = render(&config, &points).mapv(|v| v.max(1e-6).ln());
            let local = decode_positions(&config, logits.view());
            let tenth = 0.1 * config.cell_m();
            let grid = Grid::new(&config);
            // Blobs cut by the border are biased; keep steps at least a window inside.
            let inside = |q: &[f64; 2]| {
                grid.contains([q[0] - 1.0, q[1] - 1.0]) && grid.contains([q[0] + 1.0, q[1] + 1.0])
            };
            for (s, q) in points.iter().enumerate().filter(|(_, q)| inside(q)) {
                prop_assert!((local[[0, s, 0]] - q[0]).abs() < tenth, "{:?} {:?}", q, local);
                prop_assert!((local[[0, s, 1]] - q[1]).abs() < tenth);
            }
            let frames = [TargetFrame::new([5.0, -2.0], 0.7)];
            let world = decode_world(&config, logits.view(), &frames).unwrap();
            let back = frames[0].to_local(world[0][3]);
            prop_assert!((back[0] - local[[0, 3, 0]]).abs() < 1e-9);
        }
    }

    /// Largest error (cells) of each centring over blobs rendered on a 0.05-cell lattice, the
    /// logits tempered (`0.3 ln`, a blob of about 1.8 cells: as broad as a trained model's
    /// later steps) so that the window cuts its tails.
    fn worst_error(centre: DecodeCentre) -> f64 {
        let config = Config {
            decode_centre: centre,
            ..Config::compact()
        };
        let c = config.cell_m();
        let mut worst = 0.0f64;
        for i in 0..=20 {
            for j in 0..=20 {
                let q = [c * (i as f64 * 0.05), c * (j as f64 * 0.05)];
                let logits = render(&config, &[q]).mapv(|v| 0.3 * v.max(1e-6).ln());
                let got = decode_positions(&config, logits.view());
                worst = worst
                    .max((got[[0, 0, 0]] - q[0]).abs() / c)
                    .max((got[[0, 0, 1]] - q[1]).abs() / c);
            }
        }
        worst
    }

    #[test]
    fn the_mean_centred_window_is_unbiased_within_a_cell() {
        // The argmax-centred window holds 3 cells on one side of an off-centre blob and 3 and
        // a fraction on the other; centred on its own mean it is symmetric about the blob (what
        // is left comes from sampling the blob at cell centres and its cut-off at 1e-3).
        // Measured: 0.096 cells argmax-centred, 0.038 mean-centred.
        let argmax = worst_error(DecodeCentre::Argmax);
        let mean = worst_error(DecodeCentre::Mean);
        eprintln!("worst error: argmax-centred {argmax:.4} cells, mean-centred {mean:.4}");
        assert!(argmax > 0.05, "argmax-centred worst error {argmax} cells");
        assert!(
            mean < 0.5 * argmax,
            "mean-centred worst error {mean} cells (argmax-centred {argmax})"
        );
    }

    #[test]
    fn the_mean_centred_window_stays_finite_on_hard_maps() {
        let config = Config::compact();
        let grid = Grid::new(&config);
        // Two equal peaks far apart, a NaN, a flat map: finite answers inside the grid.
        let mut logits = Array4::<f32>::from_elem((1, 3, 64, 64), -10.0);
        logits[[0, 0, 10, 10]] = 5.0;
        logits[[0, 0, 50, 50]] = 5.0;
        logits[[0, 1, 20, 20]] = 3.0;
        logits[[0, 1, 21, 20]] = f32::NAN;
        logits.slice_mut(ndarray::s![0, 2, .., ..]).fill(0.0);
        let q = decode_positions(&config, logits.view());
        for s in 0..3 {
            let p = [q[[0, s, 0]], q[[0, s, 1]]];
            assert!(
                p[0].is_finite() && p[1].is_finite() && grid.contains(p),
                "{s}: {p:?}"
            );
        }
        // The first peak wins the argmax (row-major ties) and keeps the window.
        assert!((q[[0, 0, 0]] - grid.row_centre(10)).abs() < 0.01);
        assert!((q[[0, 1, 0]] - grid.row_centre(20)).abs() < 0.01);
    }

    #[test]
    fn border_cells_are_left_out() {
        let config = Config::compact();
        let grid = Grid::new(&config);
        let mut logits = Array4::<f32>::from_elem((1, 1, 64, 64), -10.0);
        logits[[0, 0, 0, 0]] = 0.0;
        let q = decode_positions(&config, logits.view());
        // The window holds 4 x 4 cells; the corner dominates the soft-argmax.
        assert!((q[[0, 0, 0]] - grid.row_centre(0)).abs() < 0.01);
        assert!((q[[0, 0, 1]] - grid.col_centre(0)).abs() < 0.01);
        assert!(decode_world(&config, logits.view(), &[]).is_err());
    }

    #[test]
    fn probability_maps_sum_to_one_per_map() {
        let mut logits = Array4::<f32>::zeros((2, 3, 4, 4));
        logits[[0, 1, 2, 2]] = 3.0;
        logits[[1, 0, 0, 0]] = f32::NAN;
        logits
            .slice_mut(ndarray::s![1, 2, .., ..])
            .fill(f32::NEG_INFINITY);
        let p = probability_maps(logits.view());
        for i in 0..2 {
            for t in 0..3 {
                let sum: f32 = p.slice(ndarray::s![i, t, .., ..]).sum();
                let want = if (i, t) == (1, 2) { 0.0 } else { 1.0 };
                assert!((sum - want).abs() < 1e-5, "{i} {t} {sum}");
            }
        }
        let e3 = 3f32.exp();
        assert!((p[[0, 1, 2, 2]] - e3 / (e3 + 15.0)).abs() < 1e-6);
        assert_eq!(p[[1, 0, 0, 0]], 0.0);
    }
}
