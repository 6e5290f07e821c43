//! Target frame and grid (SPEC §3, Eq. 1-2).
//!
//! Each target is predicted in its own frame: origin at its last observed position, x axis
//! along its last heading `theta_{T_obs}`. The grid is `grid x grid` cells of side
//! `c = E / grid` covering `x in [-anchor E, (1 - anchor) E)`, `y in [-E/2, E/2)`; row `h`
//! follows x and column `w` follows y: `h = floor((x - x_min) / c)` (Eq. 1) and a cell's
//! centre is `x_min + (h + 0.5) c` (Eq. 2).
//!
//! The predicted maps of future step `t` may be drawn in a frame moved from the target frame
//! by `t` times a fixed local step ([`TargetFrame::advance`], config `future_frame`), on a grid
//! placed by `future_anchor` ([`Grid::future`]).

use crate::config::Config;

/// A rigid frame: rotation by `heading` and translation to `origin`; and the local step by
/// which the frame of each future step's map moves on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetFrame {
    /// World position of the origin.
    pub origin: [f64; 2],
    /// World heading of the local x axis, radians.
    pub heading: f64,
    /// Local displacement per future step of the predicted maps' origin: the map of future
    /// step `s` (0-based) has its origin at `(s + 1) * advance`. Zero for maps in the target
    /// frame; the last observed step for maps anchored on constant velocity.
    pub advance: [f64; 2],
    cos: f64,
    sin: f64,
}

impl TargetFrame {
    pub fn new(origin: [f64; 2], heading: f64) -> Self {
        Self {
            origin,
            heading,
            advance: [0.0, 0.0],
            cos: heading.cos(),
            sin: heading.sin(),
        }
    }

    /// The same frame, its future maps moving on by `advance` (local metres) a step.
    pub fn with_advance(self, advance: [f64; 2]) -> Self {
        Self { advance, ..self }
    }

    /// Origin of future step `s`'s map (0-based), local metres.
    pub fn future_origin(&self, s: usize) -> [f64; 2] {
        let k = (s + 1) as f64;
        [k * self.advance[0], k * self.advance[1]]
    }

    /// World position to the coordinates of future step `s`'s map.
    pub fn future_to_local(&self, s: usize, p: [f64; 2]) -> [f64; 2] {
        let q = self.to_local(p);
        let o = self.future_origin(s);
        [q[0] - o[0], q[1] - o[1]]
    }

    /// Coordinates of future step `s`'s map to the world.
    pub fn future_to_world(&self, s: usize, q: [f64; 2]) -> [f64; 2] {
        let o = self.future_origin(s);
        self.to_world([q[0] + o[0], q[1] + o[1]])
    }

    /// World position to local.
    pub fn to_local(&self, p: [f64; 2]) -> [f64; 2] {
        let dx = p[0] - self.origin[0];
        let dy = p[1] - self.origin[1];
        [
            self.cos * dx + self.sin * dy,
            -self.sin * dx + self.cos * dy,
        ]
    }

    /// Local position to world.
    pub fn to_world(&self, q: [f64; 2]) -> [f64; 2] {
        [
            self.origin[0] + self.cos * q[0] - self.sin * q[1],
            self.origin[1] + self.sin * q[0] + self.cos * q[1],
        ]
    }

    /// World heading to local.
    pub fn angle_to_local(&self, theta: f64) -> f64 {
        theta - self.heading
    }
}

/// The grid of one target frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// Cells per side (`H = W`).
    pub size: usize,
    /// Cell side in metres.
    pub cell: f64,
    /// Lower x bound (rows).
    pub x_min: f64,
    /// Lower y bound (columns).
    pub y_min: f64,
}

impl Grid {
    /// The grid of the observed rasters (and of the GDAS and the mask).
    pub fn new(config: &Config) -> Self {
        Self::anchored(config, config.anchor)
    }

    /// The grid of the predicted maps and their ground truth: the same cells, placed by
    /// `future_anchor` (equal to [`Grid::new`] where the config leaves it out).
    pub fn future(config: &Config) -> Self {
        Self::anchored(config, config.future_anchor())
    }

    fn anchored(config: &Config, anchor: f64) -> Self {
        Self {
            size: config.grid,
            cell: config.cell_m(),
            x_min: -anchor * config.extent_m,
            y_min: -0.5 * config.extent_m,
        }
    }

    /// Continuous row coordinate (Eq. 1, before the floor).
    pub fn row_f(&self, x: f64) -> f64 {
        (x - self.x_min) / self.cell
    }

    /// Continuous column coordinate.
    pub fn col_f(&self, y: f64) -> f64 {
        (y - self.y_min) / self.cell
    }

    /// The cell `(h, w)` holding a local position, or `None` outside the grid.
    pub fn cell_of(&self, q: [f64; 2]) -> Option<(usize, usize)> {
        let h = self.row_f(q[0]).floor();
        let w = self.col_f(q[1]).floor();
        let n = self.size as f64;
        if (0.0..n).contains(&h) && (0.0..n).contains(&w) {
            Some((h as usize, w as usize))
        } else {
            None
        }
    }

    /// Whether a local position lies inside the grid.
    pub fn contains(&self, q: [f64; 2]) -> bool {
        self.cell_of(q).is_some()
    }

    /// Centre of row `h` (Eq. 2), local x.
    pub fn row_centre(&self, h: usize) -> f64 {
        self.x_min + (h as f64 + 0.5) * self.cell
    }

    /// Centre of column `w`, local y.
    pub fn col_centre(&self, w: usize) -> f64 {
        self.y_min + (w as f64 + 0.5) * self.cell
    }

    /// Centre of a cell, local metres.
    pub fn centre(&self, h: usize, w: usize) -> [f64; 2] {
        [self.row_centre(h), self.col_centre(w)]
    }

    /// Rows (or columns) whose centre lies within `[lo, hi]` metres along that axis, given the
    /// axis lower bound; clipped to the grid. Empty when the interval misses the grid.
    pub(crate) fn index_range(&self, lo: f64, hi: f64, axis_min: f64) -> std::ops::Range<usize> {
        // centre k: axis_min + (k + 0.5) c >= lo  <=>  k >= (lo - axis_min) / c - 0.5
        let first = ((lo - axis_min) / self.cell - 0.5).ceil().max(0.0);
        let last = ((hi - axis_min) / self.cell - 0.5).floor();
        if !(first.is_finite() && last.is_finite()) || last < first {
            return 0..0;
        }
        let first = first as usize;
        let end = ((last as usize).saturating_add(1)).min(self.size);
        if first >= end {
            0..0
        } else {
            first..end
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn frame_inverse_restores_world(ox in -50.0..50.0f64, oy in -50.0..50.0f64,
                                        th in -4.0..4.0f64, x in -30.0..30.0f64, y in -30.0..30.0f64) {
            let f = TargetFrame::new([ox, oy], th);
            let back = f.to_world(f.to_local([x, y]));
            prop_assert!((back[0] - x).abs() < 1e-9 && (back[1] - y).abs() < 1e-9);
        }

        #[test]
        fn position_round_trips_through_eq_1_2(x in -4.0..11.99f64, y in -7.99..7.99f64) {
            let g = Grid::new(&Config::compact());
            let (h, w) = g.cell_of([x, y]).unwrap();
            let c = g.centre(h, w);
            prop_assert!((c[0] - x).abs() <= 0.5 * g.cell + 1e-12);
            prop_assert!((c[1] - y).abs() <= 0.5 * g.cell + 1e-12);
        }
    }

    #[test]
    fn grid_bounds_follow_the_anchor() {
        let g = Grid::new(&Config::compact());
        assert_eq!((g.x_min, g.y_min, g.cell), (-4.0, -8.0, 0.25));
        assert_eq!(g.cell_of([0.0, 0.0]), Some((16, 32)));
        assert_eq!(g.cell_of([-4.0, -8.0]), Some((0, 0)));
        assert!(!g.contains([12.0, 0.0]));
        assert!(!g.contains([0.0, 8.0]));
        assert!(g.contains([11.999, 7.999]));
        assert_eq!(g.index_range(-0.1, 0.1, 0.0), 0..0);
        assert_eq!(g.index_range(0.0, 0.25, 0.0), 0..1);
        assert_eq!(g.index_range(-100.0, 100.0, 0.0), 0..64);
    }

    #[test]
    fn future_maps_move_on_by_the_advance() {
        let f = TargetFrame::new([1.0, 1.0], std::f64::consts::FRAC_PI_2).with_advance([0.5, 0.1]);
        // Step s = 2 (the third) has its origin at 3 * advance, local.
        let p = f.to_world([1.5, 0.3]);
        let q = f.future_to_local(2, p);
        assert!(q[0].abs() < 1e-12 && q[1].abs() < 1e-12, "{q:?}");
        let back = f.future_to_world(2, [0.25, -0.5]);
        let want = f.to_world([1.75, -0.2]);
        assert!((back[0] - want[0]).abs() < 1e-12 && (back[1] - want[1]).abs() < 1e-12);
        let mut c = Config::compact();
        assert_eq!(Grid::future(&c), Grid::new(&c));
        c.future_anchor = Some(0.5);
        assert_eq!(Grid::future(&c).x_min, -8.0);
    }

    #[test]
    fn heading_aligns_local_x() {
        let f = TargetFrame::new([1.0, 1.0], std::f64::consts::FRAC_PI_2);
        let q = f.to_local([1.0, 3.0]);
        assert!((q[0] - 2.0).abs() < 1e-12 && q[1].abs() < 1e-12);
    }
}
