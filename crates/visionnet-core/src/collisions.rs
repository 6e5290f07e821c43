//! Collision rates of TrajNet++ (Kothari, Kreiss and Alahi, "Human trajectory forecasting in
//! crowds: a deep learning perspective"): how often a predicted path runs into another agent.
//!
//! - **Col-I** (`col_pred`): a target's predicted path overlaps the predicted path of another
//!   agent of the same window;
//! - **Col-II** (`col_gt`): it overlaps another agent's true future path.
//!
//! Two paths overlap, as in TrajNet++'s evaluator (`trajnetplusplustools.metrics.collision`),
//! when between some pair of consecutive predicted steps the two agents come within
//! `2 * PERSON_RADIUS_M` of each other at one of [`INTER_PARTS`]` + 1` equally spaced points
//! of the step (the step's start, its middle and its end: each segment linearly
//! interpolated, both agents at the same fraction of it). Only the predicted steps count, not
//! the step from the last observed position to the first predicted one. A rate is the
//! fraction of targets with at least one collision; a target alone in its window counts as
//! one without.

/// Radius of a person (metres): two people closer than twice this collide.
pub const PERSON_RADIUS_M: f64 = 0.1;

/// Each step between two predicted positions is cut into this many parts; the agents are
/// compared at the `INTER_PARTS + 1` ends of the parts.
pub const INTER_PARTS: usize = 2;

/// Whether paths `a` and `b` (world positions at the same steps) come within
/// `2 * PERSON_RADIUS_M` of each other at some interpolated point (module note). Paths of
/// different lengths are compared over their common steps.
pub fn collide(a: &[[f64; 2]], b: &[[f64; 2]]) -> bool {
    let n = a.len().min(b.len());
    let limit = 2.0 * PERSON_RADIUS_M;
    (1..n).any(|i| {
        (0..=INTER_PARTS).any(|j| {
            let f = j as f64 / INTER_PARTS as f64;
            let at = |p: &[[f64; 2]]| {
                [
                    p[i - 1][0] + f * (p[i][0] - p[i - 1][0]),
                    p[i - 1][1] + f * (p[i][1] - p[i - 1][1]),
                ]
            };
            let (p, q) = (at(a), at(b));
            (p[0] - q[0]).hypot(p[1] - q[1]) <= limit
        })
    })
}

/// For each target `i` of one window: whether its predicted path collides with another
/// agent's predicted path (Col-I) and with another agent's true path (Col-II). `predicted`
/// and `truth` hold every agent of the window in the same order.
pub fn window_collisions(
    predicted: &[Vec<[f64; 2]>],
    truth: &[Vec<[f64; 2]>],
) -> Vec<(bool, bool)> {
    (0..predicted.len())
        .map(|i| {
            let others = |paths: &[Vec<[f64; 2]>]| {
                paths
                    .iter()
                    .enumerate()
                    .any(|(j, p)| j != i && collide(&predicted[i], p))
            };
            (others(predicted), others(truth))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(start: [f64; 2], step: [f64; 2], n: usize) -> Vec<[f64; 2]> {
        (0..n)
            .map(|k| [start[0] + step[0] * k as f64, start[1] + step[1] * k as f64])
            .collect()
    }

    #[test]
    fn parallel_paths_collide_only_within_two_radii() {
        let a = line([0.0, 0.0], [0.4, 0.0], 12);
        assert!(collide(&a, &line([0.0, 0.19], [0.4, 0.0], 12)));
        assert!(collide(&a, &line([0.0, 0.2], [0.4, 0.0], 12)));
        assert!(!collide(&a, &line([0.0, 0.21], [0.4, 0.0], 12)));
        assert!(!collide(&a, &[]));
    }

    /// Two agents crossing head on: at the steps themselves they are 0.4 m apart (0.2 m each
    /// side of the meeting point), but half way through the step they meet, which only the
    /// interpolation sees.
    #[test]
    fn a_meeting_between_two_steps_is_found_by_the_midpoint() {
        let a = line([-2.2, 0.0], [0.4, 0.0], 12);
        let b = line([2.2, 0.0], [-0.4, 0.0], 12);
        assert!(a
            .iter()
            .zip(&b)
            .all(|(p, q)| (p[0] - q[0]).abs() >= 0.4 - 1e-9));
        assert!(collide(&a, &b));
        // Crossing paths at different times: no collision.
        let c = line([0.0, -2.2], [0.0, 0.4], 12);
        let late = line([-4.4, 0.0], [0.4, 0.0], 12);
        assert!(!collide(&late, &c));
    }

    #[test]
    fn col_i_reads_predictions_and_col_ii_the_true_paths() {
        let predicted = vec![
            line([0.0, 0.0], [0.4, 0.0], 12),
            line([0.0, 0.1], [0.4, 0.0], 12),
            line([0.0, 5.0], [0.4, 0.0], 12),
        ];
        let truth = vec![
            line([0.0, 3.0], [0.4, 0.0], 12),
            line([0.0, 3.0], [0.4, 0.0], 12),
            line([0.0, 0.15], [0.4, 0.0], 12),
        ];
        let c = window_collisions(&predicted, &truth);
        // 0 and 1 overlap in prediction; agent 2's true path runs beside both predictions,
        // and 2's own prediction meets no one.
        assert_eq!(c, vec![(true, true), (true, true), (false, false)]);
        assert_eq!(
            window_collisions(&predicted[..1], &truth[..1]),
            vec![(false, false)]
        );
    }
}
