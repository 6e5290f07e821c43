//! Occupancy grid map (SPEC §4): a Gaussian blob `exp(-d^2 / (2 s^2))` per step, `d` the
//! distance from a cell centre to the position, `s` = one cell; values below 1e-3 are 0.

use crate::frame::Grid;

/// Draws the OGM blob of one position (local metres) into a zeroed `grid x grid` slice.
pub fn draw_ogm(grid: &Grid, out: &mut [f32], position: [f64; 2]) {
    super::draw_gaussian(grid, out, position, grid.cell);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn blob_peaks_at_the_cell_and_is_cut_at_the_floor() {
        let g = Grid::new(&Config::compact());
        let mut out = vec![0f32; 64 * 64];
        let c = g.centre(20, 30);
        draw_ogm(&g, &mut out, c);
        assert_eq!(out[20 * 64 + 30], 1.0);
        let e = (-0.5f64).exp() as f32;
        assert!((out[21 * 64 + 30] - e).abs() < 1e-6);
        // 3 cells away: exp(-4.5) = 0.011; 4 cells: exp(-8) = 3.4e-4 -> 0
        assert!(out[23 * 64 + 30] > 0.01);
        assert_eq!(out[24 * 64 + 30], 0.0);
        assert_eq!(out.iter().filter(|&&v| v > 0.0).count(), 45);
    }
}
