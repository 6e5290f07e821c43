//! Basic drivable space B-DIS (SPEC §4, Eq. 12): 1 on the cells whose centre lies in the
//! rectangle that starts at `p_t`, runs along `theta_t` for `mu_t = max(0, v dt + a dt^2 / 2)`
//! and is one agent width wide, centred on the heading line; the cell holding `p_t` is 1.

use crate::frame::Grid;

/// Draws the B-DIS of one step (local metres and heading) into a zeroed `grid x grid` slice.
pub fn draw_basic_dis(
    grid: &Grid,
    out: &mut [f32],
    position: [f64; 2],
    theta: f64,
    length: f64,
    width: f64,
) {
    // Centres exactly on the edge count as inside, so that round-off does not decide.
    const EDGE: f64 = 1e-9;
    let (s, c) = theta.sin_cos();
    let half = 0.5 * width;
    let corners = [
        [position[0] - s * half, position[1] + c * half],
        [position[0] + s * half, position[1] - c * half],
        [
            position[0] + c * length - s * half,
            position[1] + s * length + c * half,
        ],
        [
            position[0] + c * length + s * half,
            position[1] + s * length - c * half,
        ],
    ];
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for q in corners {
        x0 = x0.min(q[0]);
        x1 = x1.max(q[0]);
        y0 = y0.min(q[1]);
        y1 = y1.max(q[1]);
    }
    let rows = grid.index_range(x0 - EDGE, x1 + EDGE, grid.x_min);
    let cols = grid.index_range(y0 - EDGE, y1 + EDGE, grid.y_min);
    for h in rows {
        let dx = grid.row_centre(h) - position[0];
        for w in cols.clone() {
            let dy = grid.col_centre(w) - position[1];
            let along = c * dx + s * dy;
            let across = -s * dx + c * dy;
            if along >= -EDGE && along <= length + EDGE && across.abs() <= half + EDGE {
                out[h * grid.size + w] = 1.0;
            }
        }
    }
    if let Some((h, w)) = grid.cell_of(position) {
        out[h * grid.size + w] = 1.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn cells(out: &[f32], n: usize) -> Vec<(usize, usize)> {
        (0..n * n)
            .filter(|&i| out[i] == 1.0)
            .map(|i| (i / n, i % n))
            .collect()
    }

    #[test]
    fn straight_motion_covers_a_strip() {
        let g = Grid::new(&Config::compact()); // 0.25 m cells, origin at cell (16, 32) corner
        let mut out = vec![0f32; 64 * 64];
        // From the centre of cell (16, 32) along +x, 1 m long, 0.5 m wide: centres at
        // along = 0, 0.25, .., 1.0 (rows 16..=20) and across = 0, +-0.25 (cols 31..=33).
        let p = g.centre(16, 32);
        draw_basic_dis(&g, &mut out, p, 0.0, 1.0, 0.5);
        let expected: Vec<_> = (16..=20)
            .flat_map(|h| (31..=33).map(move |w| (h, w)))
            .collect();
        assert_eq!(cells(&out, 64), expected);
        assert!(out.iter().all(|&v| v == 0.0 || v == 1.0));
    }

    #[test]
    fn sideways_motion_and_standing_agent() {
        let g = Grid::new(&Config::compact());
        let mut out = vec![0f32; 64 * 64];
        let p = g.centre(10, 10);
        draw_basic_dis(&g, &mut out, p, std::f64::consts::FRAC_PI_2, 0.5, 0.3);
        // along +y: cols 10..=12, across within 0.15 m: row 10 only
        assert_eq!(cells(&out, 64), vec![(10, 10), (10, 11), (10, 12)]);
        let mut out = vec![0f32; 64 * 64];
        draw_basic_dis(&g, &mut out, [0.1, 0.1], 0.3, 0.0, 0.1);
        assert_eq!(cells(&out, 64), vec![(16, 32)]);
    }
}
