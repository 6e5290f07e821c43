//! Predicted paths kept apart (config `clearance`, format version 7, and
//! `clearance_holds_standing`, 8; docs/DESIGN.md "Keeping the predictions apart").
//!
//! Each target's positions are decoded from its own maps, so nothing stops two targets'
//! predictions from landing on the same spot: two people walking side by side, whose maps
//! both say "straight on", are predicted a few centimetres apart, and about one target in ten
//! of the val windows collides with another's prediction (TrajNet++'s Col-I,
//! [`crate::collisions`]), as often as under constant velocity. People keep their distance,
//! so the decoded positions of the targets of one scene are pushed apart until every two are
//! at least `clearance` metres from each other at each future step and half-way between steps
//! (the points TrajNet++'s collision test compares). Each push moves both targets half the
//! shortfall along the line between them: their mean position, which is what their maps
//! agree on, stays where it was. A decoding setting chosen on val by
//! `visionnet_ref.clearance`, like `cv_blend`, but of the whole scene's final prediction, so
//! applied last, after `cv_blend` and after any test-time view average, by the callers that
//! make the final prediction (`predict`, [`crate::evaluate`] through
//! [`crate::evaluate::EvalOptions::clearance`], the bindings): the maps are unchanged
//! (`--maps`, the NLL), and mode 1 of `--modes` follows the positions.
//!
//! A target standing still (below the file's `standing_speed`, so predicted by constant
//! velocity where it stands) holds its place where the file says `clearance_holds_standing`
//! (format version 8): a moving target that comes too close to it makes the whole room, and
//! two standing targets share it as before. Where a person stands is the surest part of a
//! prediction, and groups of people standing together are closer than the clearance: on
//! the val files of all six shipped models holding them lowered the ADE and Col-II
//! (docs/training.md, Round 12).
//!
//! The cost is `O(N^2)` distance tests per sweep and step for `N` targets, at most
//! [`MAX_SWEEPS`] sweeps per step: microseconds for the scenes of ETH/UCY.

use crate::config::Config;
use crate::data::AgentHistory;
use crate::error::{Error, Result};
use crate::standing::is_standing;

/// How the predictions of one scene are kept apart: a config's `clearance` and
/// `clearance_holds_standing`, or a `--clearance` flag's distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clearance {
    /// Metres between any two targets' predictions.
    pub distance: f64,
    /// Targets whose last observed speed is below this many m/s hold their place (`None`:
    /// every target gives way).
    pub hold_below: Option<f64>,
    /// Seconds between observed steps (for the speed).
    pub dt: f64,
}

impl Clearance {
    /// The config's setting (`None` without a `clearance`).
    pub fn of_config(config: &Config) -> Option<Self> {
        config.clearance.map(|distance| Self {
            distance,
            hold_below: config
                .standing_speed
                .filter(|_| config.clearance_holds_standing),
            dt: config.dt,
        })
    }

    /// The same rule at another distance (a `--clearance` flag).
    pub fn at(self, distance: f64) -> Self {
        Self { distance, ..self }
    }

    /// `distance` with every target giving way (a baseline's `--clearance`).
    pub fn plain(distance: f64, dt: f64) -> Self {
        Self {
            distance,
            hold_below: None,
            dt,
        }
    }

    /// Which of `targets` hold their place.
    pub fn held(&self, targets: &[AgentHistory]) -> Vec<bool> {
        targets
            .iter()
            .map(|a| {
                self.hold_below
                    .is_some_and(|v| is_standing(&a.positions, v, self.dt))
            })
            .collect()
    }

    /// Keeps `positions` (one per target of `targets`, in order) apart ([`keep_apart`]).
    pub fn apply(&self, targets: &[AgentHistory], positions: &mut [Vec<[f64; 2]>]) {
        keep_apart(positions, self.distance, &self.held(targets));
    }
}

/// At most this many sweeps over the pairs of one step: a push can bring a third target too
/// close, so the pairs are swept again until nothing moves, or this many times.
pub const MAX_SWEEPS: usize = 10;

/// Pushes apart the predictions of one scene (`positions[i][t]`: target `i` at future step
/// `t`, world metres) until, at every step `t`, every two targets are at least `clearance`
/// metres apart both at `t` and half-way between `t - 1` and `t` (module note), or
/// [`MAX_SWEEPS`] sweeps have been made: in a crowd packed tighter than the clearance allows,
/// a pair can stay a little short. Step by step from the first: a step's positions move, the
/// earlier steps stay. Two predictions at exactly the same point have no line between them
/// and are left as they are. A target with `held[i]` true holds its place against one that is
/// not, which moves the whole shortfall (module note); two held targets, or two that are not,
/// move half each. Targets past the end of `held` are not held. Nothing happens for fewer
/// than two targets or a `clearance` that is not a positive finite distance
/// ([`check_clearance`] says why to a caller).
pub fn keep_apart(positions: &mut [Vec<[f64; 2]>], clearance: f64, held: &[bool]) {
    if positions.len() < 2 || check_clearance(clearance, "clearance").is_err() {
        return;
    }
    let steps = positions.iter().map(Vec::len).min().unwrap_or(0);
    for t in 0..steps {
        for _ in 0..MAX_SWEEPS {
            if !sweep(positions, t, clearance, held) {
                break;
            }
        }
    }
}

/// A shortfall below this many metres is no shortfall: a pair pushed to the clearance in one
/// sweep reads a rounding error short of it in the next, and pushing it again would only use
/// up the sweeps (and make the result hang on the last bit of its input).
const TOLERANCE_M: f64 = 1e-9;

/// One sweep over every pair at step `t`; whether anything moved.
fn sweep(positions: &mut [Vec<[f64; 2]>], t: usize, clearance: f64, held: &[bool]) -> bool {
    let is_held = |i: usize| held.get(i).copied().unwrap_or(false);
    let mut moved = false;
    for i in 0..positions.len() {
        for j in i + 1..positions.len() {
            let (a, b) = (positions[i][t], positions[j][t]);
            let gap = [b[0] - a[0], b[1] - a[1]];
            // The gap at step t, else the gap half-way from step t - 1, which moves by half
            // as much as the step's positions do: each moves by the whole shortfall.
            let push = match shortfall(gap, clearance) {
                Some(s) => Some((gap, 0.5 * s)),
                None if t > 0 => {
                    let (pa, pb) = (positions[i][t - 1], positions[j][t - 1]);
                    let half = [
                        0.5 * (gap[0] + pb[0] - pa[0]),
                        0.5 * (gap[1] + pb[1] - pa[1]),
                    ];
                    shortfall(half, clearance).map(|s| (half, s))
                }
                None => None,
            };
            if let Some((along, by)) = push {
                // Each target's share of the push: a held target leaves all of it to the other.
                let (si, sj) = match (is_held(i), is_held(j)) {
                    (true, false) => (0.0, 2.0),
                    (false, true) => (2.0, 0.0),
                    _ => (1.0, 1.0),
                };
                let d = along[0].hypot(along[1]);
                let (ux, uy) = (by * along[0] / d, by * along[1] / d);
                positions[i][t] = [a[0] - si * ux, a[1] - si * uy];
                positions[j][t] = [b[0] + sj * ux, b[1] + sj * uy];
                moved = true;
            }
        }
    }
    moved
}

/// How much longer than `gap` the clearance is, where it is by more than [`TOLERANCE_M`]; `None`
/// also for a gap of zero (no line to push along) or one that is not finite.
fn shortfall(gap: [f64; 2], clearance: f64) -> Option<f64> {
    let d = gap[0].hypot(gap[1]);
    (d > 0.0 && d.is_finite() && clearance - d > TOLERANCE_M).then_some(clearance - d)
}

/// An error unless `clearance` is a positive distance in metres (`what` names the setting).
pub fn check_clearance(clearance: f64, what: &str) -> Result<()> {
    if clearance.is_finite() && clearance > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            what,
            format!("clearance = {clearance} must be a positive distance in metres"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collisions::{collide, PERSON_RADIUS_M};

    fn line(start: [f64; 2], step: [f64; 2], n: usize) -> Vec<[f64; 2]> {
        (1..=n)
            .map(|k| [start[0] + k as f64 * step[0], start[1] + k as f64 * step[1]])
            .collect()
    }

    fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
        (a[0] - b[0]).hypot(a[1] - b[1])
    }

    /// Two walkers `gap` metres apart, side by side along x at 0.5 m a step, 12 steps.
    fn side_by_side(gap: f64) -> Vec<Vec<[f64; 2]>> {
        vec![
            line([0.0, 0.0], [0.5, 0.0], 12),
            line([0.0, gap], [0.5, 0.0], 12),
        ]
    }

    #[test]
    fn side_by_side_walkers_end_a_clearance_apart_about_their_mean() {
        // Two walkers 0.1 m apart, side by side along x: pushed to 0.4 m at every step, each
        // by 0.15 m, their mean path where it was.
        let mut p = side_by_side(0.1);
        let before = p.clone();
        assert!(collide(&p[0], &p[1]));
        keep_apart(&mut p, 0.4, &[]);
        for t in 0..12 {
            assert!((dist(p[0][t], p[1][t]) - 0.4).abs() < 1e-12, "step {t}");
            for k in 0..2 {
                let mean = |q: &[Vec<[f64; 2]>]| 0.5 * (q[0][t][k] + q[1][t][k]);
                assert!((mean(&p) - mean(&before)).abs() < 1e-12);
            }
            assert!((p[0][t][1] - -0.15).abs() < 1e-12 && (p[1][t][1] - 0.25).abs() < 1e-12);
        }
        assert!(!collide(&p[0], &p[1]));
    }

    #[test]
    fn paths_far_enough_apart_are_left_as_they_are() {
        let mut p = vec![
            line([0.0, 0.0], [0.5, 0.0], 12),
            line([0.0, 0.41], [0.5, 0.0], 12),
            line([5.0, 5.0], [0.0, -0.3], 12),
        ];
        let before = p.clone();
        keep_apart(&mut p, 0.4, &[]);
        assert_eq!(p, before);
        // A lone target, no clearance, a non-positive one: nothing either.
        keep_apart(&mut p[..1], 0.4, &[]);
        keep_apart(&mut p, 0.0, &[]);
        keep_apart(&mut p, f64::NAN, &[]);
        keep_apart(&mut p, f64::INFINITY, &[]);
        assert_eq!(p, before);
    }

    #[test]
    fn a_crossing_between_two_steps_is_pushed_apart_at_the_midpoint() {
        // Head-on, 0.1 m off each other's line: 1.1 m apart at one step, 0.9 m past each
        // other at the next; only the middle of that step is too close.
        let a = vec![[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]];
        let b = vec![[1.1, 0.1], [0.1, 0.1], [-0.9, 0.1]];
        let mut p = vec![a, b];
        assert!(collide(&p[0], &p[1]));
        keep_apart(&mut p, 2.0 * PERSON_RADIUS_M + 0.05, &[]);
        assert!(!collide(&p[0], &p[1]), "{p:?}");
        assert_eq!(p[0][0], [0.0, 0.0], "the first step had no conflict");
    }

    #[test]
    fn a_crowd_is_swept_until_every_pair_has_its_clearance() {
        // Five targets within 0.3 m of each other at one step.
        let mut p: Vec<Vec<[f64; 2]>> = (0..5)
            .map(|k| vec![[0.05 * k as f64, 0.03 * (k * k) as f64 % 0.2]])
            .collect();
        keep_apart(&mut p, 0.3, &[]);
        let worst = (0..5)
            .flat_map(|i| (i + 1..5).map(move |j| (i, j)))
            .map(|(i, j)| dist(p[i][0], p[j][0]))
            .fold(f64::INFINITY, f64::min);
        assert!(worst > 0.29, "closest pair {worst} m");
    }

    #[test]
    fn a_held_target_stays_and_the_other_makes_the_whole_room() {
        // Side by side 0.1 m apart; target 0 held: target 1 alone moves, by 0.3 m.
        let mut p = side_by_side(0.1);
        let before = p.clone();
        keep_apart(&mut p, 0.4, &[true, false]);
        assert_eq!(p[0], before[0]);
        for (t, q) in p[1].iter().enumerate() {
            assert!((q[1] - 0.4).abs() < 1e-12, "step {t}: {q:?}");
        }
        // Held the other way round, the mirror image; both held, half each as with neither.
        let mut q = before.clone();
        keep_apart(&mut q, 0.4, &[false, true]);
        assert_eq!(q[1], before[1]);
        assert!(q[0].iter().all(|x| (x[1] + 0.3).abs() < 1e-12));
        let (mut both, mut neither) = (before.clone(), before.clone());
        keep_apart(&mut both, 0.4, &[true, true]);
        keep_apart(&mut neither, 0.4, &[]);
        assert_eq!(both, neither);
    }

    #[test]
    fn a_crossing_past_a_held_target_is_pushed_by_the_mover_alone() {
        // A walker passing 0.1 m beside a held target between two steps: only the walker's
        // step moves, and the midpoint ends clear.
        let stand = vec![[0.0, 0.0], [0.0, 0.0]];
        let walk = vec![[-0.5, 0.1], [0.5, 0.1]];
        let mut p = vec![stand.clone(), walk];
        keep_apart(&mut p, 0.4, &[true, false]);
        assert_eq!(p[0], stand);
        let mid = [
            0.5 * (p[1][0][0] + p[1][1][0]),
            0.5 * (p[1][0][1] + p[1][1][1]),
        ];
        assert!(dist(mid, [0.0, 0.0]) > 0.4 - 1e-9, "{p:?}");
    }

    #[test]
    fn the_config_says_who_holds_and_a_flag_keeps_the_rule() {
        let standing = AgentHistory {
            id: crate::data::AgentId::from(1),
            positions: vec![[0.0, 0.0], [0.01, 0.0]],
            width: 0.5,
        };
        let walking = AgentHistory {
            positions: vec![[0.0, 1.0], [0.5, 1.0]],
            ..standing.clone()
        };
        let mut config = Config {
            clearance: Some(0.4),
            standing_speed: Some(0.1),
            ..Config::compact()
        };
        let plain = Clearance::of_config(&config).unwrap();
        assert_eq!(
            plain.held(&[standing.clone(), walking.clone()]),
            [false, false]
        );
        config.clearance_holds_standing = true;
        let holds = Clearance::of_config(&config).unwrap();
        assert_eq!(
            holds.held(&[standing.clone(), walking.clone()]),
            [true, false]
        );
        assert_eq!(holds.at(0.6).distance, 0.6);
        assert_eq!(holds.at(0.6).hold_below, Some(0.1));
        assert_eq!(Clearance::plain(0.6, 0.4).held(&[standing]), [false]);
        config.clearance = None;
        assert_eq!(Clearance::of_config(&config), None);
    }

    #[test]
    fn a_bad_clearance_is_refused_by_name() {
        assert!(check_clearance(0.4, "clearance").is_ok());
        for bad in [0.0, -0.1, f64::NAN, f64::INFINITY] {
            let err = check_clearance(bad, "clearance").unwrap_err().to_string();
            assert!(err.contains("clearance = "), "{err}");
        }
    }
}
