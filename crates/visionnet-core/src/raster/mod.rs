//! Rasters of SPEC §4: OGM, B-DIS and normalised N-DIS, all float32 in [0, 1].
//!
//! Every function draws one step of one agent, in the target frame (local metres), into a
//! zeroed `grid x grid` row-major slice (`index = h * grid + w`). Only the cells near the
//! shape are visited: the rasters are mostly zero and are drawn for every (target, agent)
//! pair.

pub mod basic_dis;
pub mod noise_dis;
pub mod ogm;

pub use basic_dis::draw_basic_dis;
pub use noise_dis::draw_noise_dis;
pub use ogm::draw_ogm;

/// Values below this are written as 0 (SPEC §4).
pub const FLOOR: f32 = 1e-3;

/// Distance, in units of the Gaussian's standard deviation, beyond which
/// `exp(-d^2 / 2) < FLOOR`: `sqrt(2 ln 1000)`.
pub(crate) fn gaussian_radius() -> f64 {
    (2.0 * (1.0 / FLOOR as f64).ln()).sqrt()
}

/// Draws `exp(-d^2 / (2 s^2))` around `centre` (local metres), `s` in metres, flooring small
/// values; keeps the larger of the old and new value per cell.
pub(crate) fn draw_gaussian(
    grid: &crate::frame::Grid,
    out: &mut [f32],
    centre: [f64; 2],
    sigma_m: f64,
) {
    let r = gaussian_radius() * sigma_m;
    let rows = grid.index_range(centre[0] - r, centre[0] + r, grid.x_min);
    let cols = grid.index_range(centre[1] - r, centre[1] + r, grid.y_min);
    let inv = 1.0 / (2.0 * sigma_m * sigma_m);
    for h in rows {
        let dx = grid.row_centre(h) - centre[0];
        let row = &mut out[h * grid.size..(h + 1) * grid.size];
        for w in cols.clone() {
            let dy = grid.col_centre(w) - centre[1];
            let v = (-(dx * dx + dy * dy) * inv).exp() as f32;
            if v >= FLOOR && v > row[w] {
                row[w] = v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::frame::Grid;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn rasters_stay_in_unit_interval(x in -10.0..20.0f64, y in -12.0..12.0f64,
                                         th in -4.0..4.0f64, mu in 0.0..6.0f64, width in 0.1..3.0f64) {
            let g = Grid::new(&Config::compact());
            let n = g.size * g.size;
            let (mut o, mut b, mut d) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
            draw_ogm(&g, &mut o, [x, y]);
            draw_basic_dis(&g, &mut b, [x, y], th, mu, width);
            draw_noise_dis(&g, &mut d, [x, y], th, mu);
            for v in o.iter().chain(&b).chain(&d) {
                prop_assert!((0.0..=1.0).contains(v));
                prop_assert!(*v == 0.0 || *v >= FLOOR);
            }
            if g.contains([x, y]) {
                prop_assert!(o.iter().any(|&v| v > 0.5));
                let (h, w) = g.cell_of([x, y]).unwrap();
                prop_assert_eq!(b[h * g.size + w], 1.0);
            }
        }
    }
}
