//! ADE, FDE and MSE (SPEC §7).
//!
//! ADE is the mean over targets and steps of the Euclidean error, FDE the same at the last
//! step, MSE the mean of `(O_hat - O_gt)^2` over all cells. [`ErrorSums`] accumulates them
//! over windows and files so that the totals are pooled over targets, not averaged per file.

use ndarray::ArrayView4;
use serde::Serialize;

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

    /// Adds another accumulator.
    pub fn merge(&mut self, other: &ErrorSums) {
        self.displacement += other.displacement;
        self.steps += other.steps;
        self.final_displacement += other.final_displacement;
        self.targets += other.targets;
        self.squared += other.squared;
        self.cells += other.cells;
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
}
