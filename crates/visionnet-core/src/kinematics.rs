//! Motion states (SPEC §2, Eq. 5-7).
//!
//! For observed positions `p_1..p_T` (oldest first) with step `dt`:
//! `v_t = |p_t - p_{t-1}| / dt`, `a_t = (v_t - v_{t-1}) / dt` (signed scalar),
//! `theta_t = atan2(p_t - p_{t-1})`. Steps without enough history copy the first defined
//! value: `v_1 = v_2`, `a_1 = a_2 = a_3`. A step shorter than [`STILL_STEP_M`] leaves `theta`
//! at its previous value; leading steps before the first real move take the first defined
//! heading (`theta_1 = theta_2`), and an agent that never moves has `theta = 0`.

/// Steps shorter than this (metres) carry no heading.
pub const STILL_STEP_M: f64 = 1e-3;

/// Speed, signed acceleration and heading at one observed step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionState {
    /// Speed in m/s.
    pub v: f64,
    /// Signed scalar acceleration in m/s².
    pub a: f64,
    /// Heading in radians, world frame.
    pub theta: f64,
}

/// Motion states of every observed step.
pub fn motion_states(positions: &[[f64; 2]], dt: f64) -> Vec<MotionState> {
    let n = positions.len();
    let mut v = vec![0.0; n];
    let mut theta: Vec<Option<f64>> = vec![None; n];
    for t in 1..n {
        let dx = positions[t][0] - positions[t - 1][0];
        let dy = positions[t][1] - positions[t - 1][1];
        let step = dx.hypot(dy);
        v[t] = step / dt;
        theta[t] = if step >= STILL_STEP_M {
            Some(dy.atan2(dx))
        } else {
            theta[t - 1]
        };
    }
    if n >= 2 {
        v[0] = v[1];
    }
    let mut a = vec![0.0; n];
    for t in 2..n {
        a[t] = (v[t] - v[t - 1]) / dt;
    }
    if n >= 3 {
        a[0] = a[2];
        a[1] = a[2];
    }
    let first = theta.iter().flatten().next().copied().unwrap_or(0.0);
    (0..n)
        .map(|t| MotionState {
            v: v[t],
            a: a[t],
            theta: theta[t].unwrap_or(first),
        })
        .collect()
}

/// Predicted travel over one step (Eq. 12): `mu = max(0, v dt + a dt² / 2)`.
pub fn travel(state: &MotionState, dt: f64) -> f64 {
    (state.v * dt + 0.5 * state.a * dt * dt).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accelerating_straight_line() {
        // x = t^2 / 2 metres at dt = 1: steps 0.5, 1.5, 2.5 -> v = 0.5(copied), 0.5, 1.5, 2.5
        let p: Vec<[f64; 2]> = (0..4).map(|t| [0.5 * (t * t) as f64, 0.0]).collect();
        let s = motion_states(&p, 1.0);
        let v: Vec<f64> = s.iter().map(|s| s.v).collect();
        let a: Vec<f64> = s.iter().map(|s| s.a).collect();
        assert_eq!(v, vec![0.5, 0.5, 1.5, 2.5]);
        assert_eq!(a, vec![1.0, 1.0, 1.0, 1.0]);
        assert!(s.iter().all(|s| s.theta == 0.0));
    }

    #[test]
    fn heading_holds_while_still_and_copies_backward() {
        let p = [[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 1.0], [-1.0, 1.0]];
        let s = motion_states(&p, 0.4);
        let th: Vec<f64> = s.iter().map(|s| s.theta).collect();
        let half_pi = std::f64::consts::FRAC_PI_2;
        assert_eq!(
            th,
            vec![half_pi, half_pi, half_pi, half_pi, std::f64::consts::PI]
        );
        let still = motion_states(&[[3.0, 3.0]; 8], 0.4);
        assert!(still
            .iter()
            .all(|s| s.theta == 0.0 && s.v == 0.0 && s.a == 0.0));
        assert_eq!(travel(&still[0], 0.4), 0.0);
    }
}
