//! Normalised noise drivable space N-DIS (SPEC §4, Eq. 13): `exp(-d^2 / 2)`, `d` in metres
//! from the predicted centre `p_t + mu_t (cos theta_t, sin theta_t)` (unit variance);
//! values below 1e-3 are 0. The exponent `1 / P` of Eq. 13 is learnt by the network (`C_n`).

use crate::frame::Grid;

/// Draws the N-DIS of one step (local metres and heading) into a zeroed `grid x grid` slice.
pub fn draw_noise_dis(grid: &Grid, out: &mut [f32], position: [f64; 2], theta: f64, length: f64) {
    let (s, c) = theta.sin_cos();
    let centre = [position[0] + length * c, position[1] + length * s];
    super::draw_gaussian(grid, out, centre, 1.0);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn peak_sits_ahead_by_the_travel() {
        let g = Grid::new(&Config::compact());
        let mut out = vec![0f32; 64 * 64];
        let p = g.centre(16, 32);
        draw_noise_dis(&g, &mut out, p, 0.0, 1.0); // 4 cells ahead
        let (i, &m) = out
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        assert_eq!((i / 64, i % 64, m), (20, 32, 1.0));
        assert!((out[24 * 64 + 32] - (-0.5f32).exp()).abs() < 1e-6);
    }
}
