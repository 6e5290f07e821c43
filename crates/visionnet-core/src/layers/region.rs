//! Rectangles of cells that an input changes, followed through an encoder's convolutions
//! ([`super::encoder::Encoder::forward`] on sparse inputs).
//!
//! A map that differs from a known *background* map (the layer's output for an all-zero
//! input) only inside a rectangle is kept as the background and that rectangle's values; a
//! convolution then changes its output only inside the rectangle's image through the
//! kernel's window, and that part is computed on a crop of the input just large enough to
//! hold its windows.

use ndarray::{Array3, Array4, ArrayView4};

/// The cells `y0..y1` x `x0..x1` of a map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Rect {
    pub y0: usize,
    pub y1: usize,
    pub x0: usize,
    pub x1: usize,
}

impl Rect {
    /// The whole `h x w` map.
    pub fn full(h: usize, w: usize) -> Self {
        Self {
            y0: 0,
            y1: h,
            x0: 0,
            x1: w,
        }
    }

    pub fn height(&self) -> usize {
        self.y1 - self.y0
    }

    pub fn width(&self) -> usize {
        self.x1 - self.x0
    }

    pub fn area(&self) -> usize {
        self.height() * self.width()
    }

    /// The smallest rectangle holding every cell of `x` `[N, C, H, W]` that is not zero, in
    /// any image and channel (NaN counts as not zero); `None` if there is none.
    pub fn nonzero(x: ArrayView4<f32>) -> Option<Self> {
        let (_, _, h, w) = x.dim();
        let mut r = Self {
            y0: h,
            y1: 0,
            x0: w,
            x1: 0,
        };
        let mut take = |y: usize, row: &[f32]| {
            // Most rows are all zero: a branch-free test first (16 lanes in `wide`).
            // (`|v|`'s bits: zero for ±0, not for NaN.)
            if row
                .iter()
                .fold(0u32, |any, v| any | (v.to_bits() & 0x7fff_ffff))
                != 0
            {
                let first = row.iter().position(|&v| v != 0.0).unwrap_or(0);
                let last = row.iter().rposition(|&v| v != 0.0).unwrap_or(0);
                r.y0 = r.y0.min(y);
                r.y1 = r.y1.max(y + 1);
                r.x0 = r.x0.min(first);
                r.x1 = r.x1.max(last + 1);
            }
        };
        let x = x.as_standard_layout();
        let cells = x.as_slice().expect("a standard-layout array");
        if w > 0 {
            crate::kernels::wide(|| {
                for (i, row) in cells.chunks_exact(w).enumerate() {
                    take(i % h, row);
                }
            });
        }
        (r.y0 < r.y1).then_some(r)
    }

    /// The output cells of a 3x3 convolution of stride `stride` and padding 1 (output
    /// `ho x wo`) whose window meets `self`.
    pub fn through_3x3(&self, stride: usize, ho: usize, wo: usize) -> Self {
        // Output `y` reads inputs `s y - 1 ..= s y + 1`: it meets `a..b` where
        // `s y >= a - 1` and `s y <= b`.
        let axis = |a: usize, b: usize, n: usize| {
            (
                a.saturating_sub(1).div_ceil(stride),
                (b / stride + 1).min(n),
            )
        };
        let (y0, y1) = axis(self.y0, self.y1, ho);
        let (x0, x1) = axis(self.x0, self.x1, wo);
        Self { y0, y1, x0, x1 }
    }

    /// The output crop (of an `ho x wo` output) on which a 3x3 convolution of stride
    /// `stride` and padding 1 computes the cells of `self` from its input's crop
    /// [`Self::input_of`]: one cell of margin wherever the crop's zero padding is not the
    /// image's (the first row and column, and for stride 1 the last), heights a multiple of
    /// 4 and widths a power of two (inputs at least 16 wide: the kernels' fast paths), the
    /// whole output where that would be as large.
    pub fn crop_3x3(&self, stride: usize, ho: usize, wo: usize) -> Self {
        let axis = |a: usize, b: usize, n: usize, size: &dyn Fn(usize) -> usize| {
            let start = a.saturating_sub(1);
            let end = (b + usize::from(stride == 1)).min(n);
            let len = size(end - start);
            if len >= n {
                (0, n)
            } else {
                let start = start.min(n - len);
                (start, start + len)
            }
        };
        let (y0, y1) = axis(self.y0, self.y1, ho, &|len| len.next_multiple_of(4));
        let min_width = 16 / stride;
        let (x0, x1) = axis(self.x0, self.x1, wo, &|len| {
            len.next_power_of_two().max(min_width)
        });
        Self { y0, y1, x0, x1 }
    }

    /// The input cells of the output crop `self` at `stride`.
    pub fn input_of(&self, stride: usize) -> Self {
        Self {
            y0: stride * self.y0,
            y1: stride * self.y1,
            x0: stride * self.x0,
            x1: stride * self.x1,
        }
    }

    /// The rectangle grown by `by` cells on every side inside an `h x w` map, then to at least
    /// `min_h` rows and `min_w` columns where the map has them (growing upwards and leftwards
    /// first).
    pub fn grown(&self, by: usize, (h, w): (usize, usize), (min_h, min_w): (usize, usize)) -> Self {
        let (y0, y1) = grow((self.y0, self.y1), by, h, min_h);
        let (x0, x1) = grow((self.x0, self.x1), by, w, min_w);
        Self { y0, y1, x0, x1 }
    }

    /// The cells in both `self` and `other`; `None` if there are none.
    fn intersect(&self, other: &Rect) -> Option<Self> {
        let r = Self {
            y0: self.y0.max(other.y0),
            y1: self.y1.min(other.y1),
            x0: self.x0.max(other.x0),
            x1: self.x1.min(other.x1),
        };
        (r.y0 < r.y1 && r.x0 < r.x1).then_some(r)
    }

    /// `self` in the coordinates of `within` (which holds it).
    fn relative_to(&self, within: &Rect) -> Self {
        Self {
            y0: self.y0 - within.y0,
            y1: self.y1 - within.y0,
            x0: self.x0 - within.x0,
            x1: self.x1 - within.x0,
        }
    }
}

/// `x[.., .., r]` as an owned array in standard layout, row by row.
pub(crate) fn cut(x: ArrayView4<f32>, r: Rect) -> Array4<f32> {
    let (n, c, h, w) = x.dim();
    let shape = (n, c, r.height(), r.width());
    if h * w == 0 {
        return Array4::zeros(shape);
    }
    let x = x.as_standard_layout();
    let cells = x.as_slice().expect("a standard-layout array");
    let mut out = Vec::with_capacity(n * c * r.area());
    for plane in cells.chunks_exact(h * w) {
        for y in r.y0..r.y1 {
            out.extend_from_slice(&plane[y * w + r.x0..y * w + r.x1]);
        }
    }
    Array4::from_shape_vec(shape, out).expect("the cut's cells")
}

/// The cells `rect` of a crop `computed` over `crop` (which holds `rect`).
pub(crate) fn keep(computed: &Array4<f32>, crop: Rect, rect: Rect) -> Array4<f32> {
    cut(computed.view(), rect.relative_to(&crop))
}

/// A batch's map that equals `background` (one image's `[C, H, W]`, the same for every
/// image) outside `rect` and `patch` `[N, C, rect]` inside it.
pub(crate) struct Patched<'a> {
    pub background: &'a Array3<f32>,
    pub patch: Array4<f32>,
    pub rect: Rect,
}

impl Patched<'_> {
    /// The map's cells `r`, `[N, C, r]`.
    pub fn window(&self, r: Rect) -> Array4<f32> {
        let (n, c, ph, pw) = self.patch.dim();
        let (_, h, w) = self.background.dim();
        let both = r.intersect(&self.rect);
        let (bg, patch) = (
            self.background.as_standard_layout(),
            self.patch.as_standard_layout(),
        );
        let (bg, patch) = (
            bg.as_slice().expect("a standard-layout array"),
            patch.as_slice().expect("a standard-layout array"),
        );
        // Row by row: the background's row, then the patch's part of it over it.
        let mut out = Vec::with_capacity(n * c * r.area());
        for image in 0..n {
            for ch in 0..c {
                let plane = &bg[ch * h * w..(ch + 1) * h * w];
                let pplane = &patch[(image * c + ch) * ph * pw..(image * c + ch + 1) * ph * pw];
                let at = out.len();
                if r.width() == w {
                    // Whole rows: one copy for the plane's part.
                    out.extend_from_slice(&plane[r.y0 * w..r.y1 * w]);
                } else {
                    for y in r.y0..r.y1 {
                        out.extend_from_slice(&plane[y * w + r.x0..y * w + r.x1]);
                    }
                }
                if let Some(both) = both {
                    let rw = r.width();
                    for y in both.y0..both.y1 {
                        let py = y - self.rect.y0;
                        let from = &pplane[py * pw + both.x0 - self.rect.x0..][..both.width()];
                        let to = at + (y - r.y0) * rw + both.x0 - r.x0;
                        out[to..to + both.width()].copy_from_slice(from);
                    }
                }
            }
        }
        Array4::from_shape_vec((n, c, r.height(), r.width()), out).expect("the window's cells")
    }
}

/// `[lo, hi)` grown by `by` on both sides inside `[0, len)`, then to at least `min` long.
fn grow((lo, hi): (usize, usize), by: usize, len: usize, min: usize) -> (usize, usize) {
    let (mut lo, mut hi) = (lo.saturating_sub(by), (hi + by).min(len));
    while hi - lo < min.min(len) {
        lo = lo.saturating_sub(1);
        if hi - lo < min.min(len) && hi < len {
            hi += 1;
        }
    }
    (lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::s;

    #[test]
    fn grow_stays_inside_and_reaches_the_minimum() {
        assert_eq!(grow((10, 12), 4, 64, 16), (3, 19));
        assert_eq!(grow((0, 3), 4, 64, 16), (0, 16));
        assert_eq!(grow((60, 64), 4, 64, 16), (48, 64));
        assert_eq!(grow((2, 5), 4, 8, 16), (0, 8));
        assert_eq!(grow((20, 40), 4, 64, 1), (16, 44));
        let r = Rect {
            y0: 10,
            y1: 12,
            x0: 20,
            x1: 40,
        };
        assert_eq!(
            r.grown(4, (64, 64), (1, 16)),
            Rect {
                y0: 6,
                y1: 16,
                x0: 16,
                x1: 44
            }
        );
    }

    /// Through a 3x3 conv, every output cell whose window meets the rectangle is in its
    /// image, and no other: checked cell by cell on small maps at both strides.
    #[test]
    fn through_3x3_is_the_cells_whose_window_meets_the_rect() {
        for stride in [1usize, 2] {
            let (h, w) = (12usize, 10usize);
            let (ho, wo) = (h / stride, w / stride);
            for y0 in 0..h {
                for y1 in y0 + 1..=h {
                    let r = Rect {
                        y0,
                        y1,
                        x0: 3,
                        x1: 5,
                    };
                    let got = r.through_3x3(stride, ho, wo);
                    for y in 0..ho {
                        let lo = (stride * y) as isize - 1;
                        let hi = (stride * y + 1) as isize;
                        let meets = lo < y1 as isize && hi >= y0 as isize;
                        assert_eq!(meets, (got.y0..got.y1).contains(&y), "{stride} {r:?} {y}");
                    }
                }
            }
        }
    }

    /// The crop holds the rectangle with the margins its windows need, fits the output, and
    /// has the promised sizes.
    #[test]
    fn crop_3x3_holds_the_rect_and_its_margins() {
        for stride in [1usize, 2] {
            for n in [16usize, 32, 64] {
                for a in 0..n {
                    for b in a + 1..=n {
                        let r = Rect {
                            y0: a,
                            y1: b,
                            x0: a,
                            x1: b,
                        };
                        let c = r.crop_3x3(stride, n, n);
                        assert!(c.y1 <= n && c.x1 <= n);
                        assert!(c.y0 == 0 || c.y0 < a, "{stride} {n} {r:?} {c:?}");
                        let margin = usize::from(stride == 1);
                        assert!(c.y1 == n || c.y1 >= b + margin, "{stride} {n} {r:?} {c:?}");
                        assert!(c.height() == n || c.height().is_multiple_of(4));
                        let wide = c.width().is_power_of_two() && c.width() >= 16 / stride;
                        assert!(c.width() == n || wide, "{stride} {n} {r:?} {c:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn nonzero_bounds_every_nonzero_cell() {
        let mut x = Array4::<f32>::zeros((2, 3, 9, 11));
        assert_eq!(Rect::nonzero(x.view()), None);
        x[[0, 2, 4, 7]] = 1.0;
        x[[1, 0, 2, 3]] = f32::NAN;
        x[[1, 1, 6, 3]] = -0.5;
        let want = Rect {
            y0: 2,
            y1: 7,
            x0: 3,
            x1: 8,
        };
        assert_eq!(Rect::nonzero(x.view()), Some(want));
    }

    /// Maps in other layouts (column-major, a strided view) give the same cuts, windows
    /// and rectangles as their standard-layout copies.
    #[test]
    fn other_layouts_give_the_same_results() {
        use ndarray::ShapeBuilder;
        let values = |n: usize| {
            (0..n)
                .map(|i| ((i * 37) % 11) as f32 - 5.0)
                .collect::<Vec<_>>()
        };
        let x = Array4::from_shape_vec((2, 3, 8, 10).f(), values(480)).unwrap();
        let standard = x.as_standard_layout().into_owned();
        let r = Rect {
            y0: 1,
            y1: 6,
            x0: 2,
            x1: 9,
        };
        assert_eq!(cut(x.view(), r), cut(standard.view(), r));
        let strided = standard.slice(s![.., .., .., ..;2]);
        assert_eq!(cut(strided, Rect::full(8, 5)), strided.to_owned());
        let mut sparse = Array4::<f32>::zeros((2, 3, 8, 10).f());
        sparse[[1, 2, 3, 4]] = 1.0;
        let want = Some(Rect {
            y0: 3,
            y1: 4,
            x0: 4,
            x1: 5,
        });
        assert_eq!(Rect::nonzero(sparse.view()), want);
        let background = Array3::from_shape_vec((3, 8, 10).f(), values(240)).unwrap();
        let bg_standard = background.as_standard_layout().into_owned();
        let patch = Array4::from_shape_vec((2, 3, 5, 7).f(), values(210)).unwrap();
        let a = Patched {
            background: &background,
            patch: patch.clone(),
            rect: r,
        };
        let b = Patched {
            background: &bg_standard,
            patch: patch.as_standard_layout().into_owned(),
            rect: r,
        };
        let w = Rect {
            y0: 0,
            y1: 7,
            x0: 1,
            x1: 10,
        };
        assert_eq!(a.window(w), b.window(w));
    }

    #[test]
    fn window_takes_the_patch_inside_and_the_background_outside() {
        let background =
            Array3::from_shape_fn((2, 6, 7), |(c, y, x)| (100 * c + 10 * y + x) as f32);
        let rect = Rect {
            y0: 1,
            y1: 4,
            x0: 2,
            x1: 5,
        };
        let patch = Array4::from_shape_fn((3, 2, 3, 3), |(n, c, y, x)| {
            -((n * 1000 + c * 100 + y * 10 + x) as f32) - 1.0
        });
        let map = Patched {
            background: &background,
            patch,
            rect,
        };
        let r = Rect {
            y0: 0,
            y1: 6,
            x0: 3,
            x1: 7,
        };
        let got = map.window(r);
        for ((n, c, y, x), &v) in got.indexed_iter() {
            let (gy, gx) = (y + r.y0, x + r.x0);
            let inside = (rect.y0..rect.y1).contains(&gy) && (rect.x0..rect.x1).contains(&gx);
            let want = if inside {
                map.patch[[n, c, gy - rect.y0, gx - rect.x0]]
            } else {
                background[[c, gy, gx]]
            };
            assert_eq!(v, want);
        }
    }
}
