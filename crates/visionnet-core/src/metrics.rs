//! ADE, FDE and MSE (SPEC §7), and the metrics of several futures and of the maps: min-ADE /
//! min-FDE over `K` modes, the negative log-likelihood of the true positions under the
//! predicted maps, and TrajNet++'s collision rates ([`crate::collisions`]).
//!
//! ADE is the mean over targets and steps of the Euclidean error, FDE the same at the last
//! step, MSE the mean of `(O_hat - O_gt)^2` over all cells. min-ADE and min-FDE take, per
//! target, the lowest ADE and the lowest FDE among its modes (each minimum on its own, as the
//! best-of-`K` protocol of Social GAN does). [`ErrorSums`] accumulates them over windows and
//! files so that the totals are pooled over targets, not averaged per file.
//!
//! NLL: the map of step `t` read as a probability per cell (the softmax of its logits, as the
//! decoder reads it), spread evenly over the cell, is a density per square metre; the NLL of
//! a true position is `-ln` of that density there, and [`ErrorSums::nll`] the mean over
//! targets and steps. The density is floored at [`NLL_FLOOR`] of the mass in a cell, and a
//! true position outside the step's grid, where the map puts no mass, is scored at that floor
//! (and counted, [`ErrorSums::nll_outside`]), so one far-off step cannot make the mean
//! infinite.

use ndarray::{ArrayView2, ArrayView4};
use serde::Serialize;

use crate::frame::Grid;

/// The least probability a cell is taken to hold in the NLL (and the mass a position outside
/// the grid is scored with).
pub const NLL_FLOOR: f64 = 1e-6;

/// The NLL (nats, density per square metre) of the local position `q` under one step's
/// logits `map` `[H, W]` on `grid`, and whether `q` lies outside the grid (module note).
pub fn nll_at(grid: &Grid, map: ArrayView2<f32>, q: [f64; 2]) -> (f64, bool) {
    let area = grid.cell * grid.cell;
    let floor = -(NLL_FLOOR / area).ln();
    let Some(cell) = grid.cell_of(q) else {
        return (floor, true);
    };
    let top = map
        .iter()
        .filter(|v| !v.is_nan())
        .fold(f32::NEG_INFINITY, |m, &v| m.max(v)) as f64;
    let v = map[cell] as f64;
    if !top.is_finite() || !v.is_finite() {
        return (floor, false);
    }
    let sum: f64 = map
        .iter()
        .filter(|v| !v.is_nan())
        .map(|&v| (v as f64 - top).exp())
        .sum();
    let log_p = v - top - sum.ln();
    let log_p = log_p.max(NLL_FLOOR.ln());
    (-(log_p - area.ln()), false)
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Mean Euclidean error over the steps of one track (0 for an empty track).
pub fn ade(predicted: &[[f64; 2]], truth: &[[f64; 2]]) -> f64 {
    let n = predicted.len().min(truth.len());
    if n == 0 {
        return 0.0;
    }
    predicted
        .iter()
        .zip(truth)
        .map(|(&p, &t)| distance(p, t))
        .sum::<f64>()
        / n as f64
}

/// Euclidean error at the last step (0 for an empty track).
pub fn fde(predicted: &[[f64; 2]], truth: &[[f64; 2]]) -> f64 {
    match (predicted.last(), truth.last()) {
        (Some(&p), Some(&t)) => distance(p, t),
        _ => 0.0,
    }
}

/// Sum of squared differences and the number of cells, for MSE.
pub fn squared_error(predicted: ArrayView4<f32>, truth: ArrayView4<f32>) -> (f64, usize) {
    let sum = predicted
        .iter()
        .zip(truth.iter())
        .map(|(&p, &t)| {
            let d = (p - t) as f64;
            d * d
        })
        .sum();
    (sum, predicted.len().min(truth.len()))
}

/// Mean of `(O_hat - O_gt)^2` over all cells.
pub fn mse(predicted: ArrayView4<f32>, truth: ArrayView4<f32>) -> f64 {
    let (sum, n) = squared_error(predicted, truth);
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

/// Running sums of the three metrics.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ErrorSums {
    /// Sum over targets and steps of the Euclidean error.
    pub displacement: f64,
    /// Number of (target, step) terms.
    pub steps: usize,
    /// Sum over targets of the last-step error.
    pub final_displacement: f64,
    /// Number of targets.
    pub targets: usize,
    /// Sum of squared map differences.
    pub squared: f64,
    /// Number of map cells compared (0 when the predictor gives no maps).
    pub cells: usize,
    /// Sum over targets of the lowest ADE among the target's modes.
    pub min_displacement: f64,
    /// Sum over targets of the lowest FDE among the target's modes.
    pub min_final_displacement: f64,
    /// Sum of the NLL over (target, step) terms.
    pub nll_sum: f64,
    /// Number of NLL terms (0 when the predictor gives no logits).
    pub nll_terms: usize,
    /// NLL terms whose true position lay outside the step's grid.
    pub nll_outside_terms: usize,
    /// Targets whose predicted path collides with another agent's prediction (Col-I).
    pub collisions_pred: usize,
    /// Targets whose predicted path collides with another agent's true path (Col-II).
    pub collisions_gt: usize,
}

impl ErrorSums {
    /// Adds one target's track.
    pub fn add_track(&mut self, predicted: &[[f64; 2]], truth: &[[f64; 2]]) {
        for (&p, &t) in predicted.iter().zip(truth) {
            self.displacement += distance(p, t);
            self.steps += 1;
        }
        self.final_displacement += fde(predicted, truth);
        self.targets += 1;
    }

    /// Adds maps compared cell by cell.
    pub fn add_maps(&mut self, predicted: ArrayView4<f32>, truth: ArrayView4<f32>) {
        let (sum, n) = squared_error(predicted, truth);
        self.squared += sum;
        self.cells += n;
    }

    /// Adds one target's modes: its lowest ADE and its lowest FDE against `truth`. With no
    /// modes, nothing is added.
    pub fn add_modes<'a>(
        &mut self,
        modes: impl IntoIterator<Item = &'a [[f64; 2]]>,
        truth: &[[f64; 2]],
    ) {
        let (mut best_ade, mut best_fde) = (f64::INFINITY, f64::INFINITY);
        for m in modes {
            best_ade = best_ade.min(ade(m, truth));
            best_fde = best_fde.min(fde(m, truth));
        }
        if best_ade.is_finite() || best_fde.is_finite() {
            self.min_displacement += best_ade;
            self.min_final_displacement += best_fde;
        }
    }

    /// Adds one NLL term ([`nll_at`]).
    pub fn add_nll(&mut self, (nll, outside): (f64, bool)) {
        self.nll_sum += nll;
        self.nll_terms += 1;
        self.nll_outside_terms += usize::from(outside);
    }

    /// Adds one target's collisions (Col-I, Col-II).
    pub fn add_collisions(&mut self, (pred, gt): (bool, bool)) {
        self.collisions_pred += usize::from(pred);
        self.collisions_gt += usize::from(gt);
    }

    /// Adds another accumulator.
    pub fn merge(&mut self, other: &ErrorSums) {
        self.displacement += other.displacement;
        self.steps += other.steps;
        self.final_displacement += other.final_displacement;
        self.targets += other.targets;
        self.squared += other.squared;
        self.cells += other.cells;
        self.min_displacement += other.min_displacement;
        self.min_final_displacement += other.min_final_displacement;
        self.nll_sum += other.nll_sum;
        self.nll_terms += other.nll_terms;
        self.nll_outside_terms += other.nll_outside_terms;
        self.collisions_pred += other.collisions_pred;
        self.collisions_gt += other.collisions_gt;
    }

    pub fn ade(&self) -> f64 {
        self.displacement / self.steps.max(1) as f64
    }

    pub fn fde(&self) -> f64 {
        self.final_displacement / self.targets.max(1) as f64
    }

    /// MSE, or `None` when no maps were compared.
    pub fn mse(&self) -> Option<f64> {
        (self.cells > 0).then(|| self.squared / self.cells as f64)
    }

    /// Mean over targets of the lowest ADE among each target's modes.
    pub fn min_ade(&self) -> f64 {
        self.min_displacement / self.targets.max(1) as f64
    }

    /// Mean over targets of the lowest FDE among each target's modes.
    pub fn min_fde(&self) -> f64 {
        self.min_final_displacement / self.targets.max(1) as f64
    }

    /// Mean NLL, or `None` when the predictor gives no logits.
    pub fn nll(&self) -> Option<f64> {
        (self.nll_terms > 0).then(|| self.nll_sum / self.nll_terms as f64)
    }

    /// Fraction of the NLL terms whose true position lay outside the grid.
    pub fn nll_outside(&self) -> Option<f64> {
        (self.nll_terms > 0).then(|| self.nll_outside_terms as f64 / self.nll_terms as f64)
    }

    /// Col-I: the fraction of targets whose prediction collides with another's prediction.
    pub fn col_pred(&self) -> f64 {
        self.collisions_pred as f64 / self.targets.max(1) as f64
    }

    /// Col-II: the fraction of targets whose prediction collides with another's true path.
    pub fn col_gt(&self) -> f64 {
        self.collisions_gt as f64 / self.targets.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array4;

    #[test]
    fn known_errors() {
        let p = [[0.0, 0.0], [1.0, 0.0]];
        let t = [[0.0, 3.0], [5.0, 3.0]];
        assert_eq!(ade(&p, &t), 4.0);
        assert_eq!(fde(&p, &t), 5.0);
        let mut sums = ErrorSums::default();
        sums.add_track(&p, &t);
        sums.add_track(&t, &t);
        assert_eq!((sums.ade(), sums.fde(), sums.mse()), (2.0, 2.5, None));
        let a = Array4::<f32>::zeros((1, 1, 2, 2));
        let b = Array4::<f32>::from_elem((1, 1, 2, 2), 0.5);
        assert_eq!(mse(a.view(), b.view()), 0.25);
        sums.add_maps(a.view(), b.view());
        assert_eq!(sums.mse(), Some(0.25));
    }

    /// Each minimum is taken on its own: the best ADE and the best FDE may be different modes.
    #[test]
    fn min_of_k_takes_each_minimum_over_the_modes() {
        let truth = [[0.0, 0.0], [1.0, 0.0]];
        let near_start = [[0.0, 0.0], [1.0, 2.0]]; // ADE 1, FDE 2
        let near_end = [[3.0, 0.0], [1.0, 0.5]]; // ADE 1.75, FDE 0.5
        let mut sums = ErrorSums::default();
        sums.add_track(&near_start, &truth);
        sums.add_modes([&near_start[..], &near_end[..]], &truth);
        assert_eq!((sums.min_ade(), sums.min_fde()), (1.0, 0.5));
        assert_eq!((sums.ade(), sums.fde()), (1.0, 2.0));
    }

    /// A hand-made map: logits `ln 3` on one cell, 0 on three others, `-inf` elsewhere, so
    /// the cell holds 1/2 of the mass; cells of 0.25 m make its density 0.5 / 0.0625 = 8 per
    /// square metre. Positions outside the grid score the floor.
    #[test]
    fn nll_is_the_density_per_square_metre_of_the_true_cell() {
        let grid = Grid {
            size: 4,
            cell: 0.25,
            x_min: 0.0,
            y_min: 0.0,
        };
        let mut map = ndarray::Array2::<f32>::from_elem((4, 4), f32::NEG_INFINITY);
        map[[1, 2]] = 3f32.ln();
        map[[0, 0]] = 0.0;
        map[[3, 3]] = 0.0;
        map[[2, 1]] = 0.0;
        // Cell (1, 2): x in [0.25, 0.5), y in [0.5, 0.75). Cell (0, 0) holds 1/6.
        let (nll, outside) = nll_at(&grid, map.view(), [0.3, 0.6]);
        assert!(!outside);
        assert!((nll - (-(8.0f64).ln())).abs() < 1e-6, "{nll}");
        let (other, _) = nll_at(&grid, map.view(), [0.1, 0.1]);
        assert!(
            (other + (1.0f64 / 6.0 / 0.0625).ln()).abs() < 1e-6,
            "{other}"
        );
        let floor = -(NLL_FLOOR / 0.0625).ln();
        assert_eq!(nll_at(&grid, map.view(), [-0.1, 0.1]), (floor, true));
        // A cell with no mass scores the floor too, inside the grid.
        assert_eq!(nll_at(&grid, map.view(), [0.6, 0.6]), (floor, false));
        let mut sums = ErrorSums::default();
        assert_eq!(sums.nll(), None);
        sums.add_nll(nll_at(&grid, map.view(), [0.3, 0.6]));
        sums.add_nll(nll_at(&grid, map.view(), [2.0, 0.1]));
        assert_eq!(sums.nll_outside(), Some(0.5));
        assert!((sums.nll().unwrap() - 0.5 * (floor - 8f64.ln())).abs() < 1e-6);
    }
}
