//! A marker's cells as its dictionary draws it: read on a quadrilateral to check a marker
//! followed by its edges, and searched for when it moved too far to be followed.

use crate::grey::GreyView;
use crate::tracker::shortest_side;

/// A marker's cells as its dictionary draws it, border included: what tracking checks a
/// marker it followed by its edges against.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerPattern {
    pub id: u32,
    /// Cells per side, border included.
    cells: usize,
    /// Row-major, true for white.
    white: Vec<bool>,
}

impl MarkerPattern {
    pub fn new(id: u32, cells: usize, white: Vec<bool>) -> Self {
        assert_eq!(white.len(), cells * cells);
        Self { id, cells, white }
    }

    /// Cells a side, border included.
    pub fn cells(&self) -> usize {
        self.cells
    }

    /// Whether the cell at `row`, `col` (from the top-left, border included) is white.
    #[inline(always)]
    pub fn is_white(&self, row: usize, col: usize) -> bool {
        self.white[row * self.cells + col]
    }

    /// Whether the marker with `corners` (its own TL, TR, BR, BL) reads as this pattern: every
    /// white cell clearly lighter than every dark one. Each cell is read at 3x3 points of its
    /// middle half, through the square-to-quad homography (the marker is planar).
    pub fn matches(&self, view: &GreyView, corners: &[[f64; 2]; 4]) -> bool {
        let Some(h) = SquareToQuad::new(corners) else {
            return false;
        };
        let n = self.cells as f64;
        let (mut min_white, mut max_dark) = (f64::MAX, f64::MIN);
        let (mut sum_white, mut sum_dark, mut whites) = (0.0, 0.0, 0usize);
        for row in 0..self.cells {
            for col in 0..self.cells {
                let mut sum = 0.0;
                for dv in [-0.25, 0.0, 0.25] {
                    for du in [-0.25, 0.0, 0.25] {
                        let (x, y) =
                            h.map((col as f64 + 0.5 + du) / n, (row as f64 + 0.5 + dv) / n);
                        let Some(v) = view.at(x, y) else { return false };
                        sum += v;
                    }
                }
                let mean = sum / 9.0;
                if self.white[row * self.cells + col] {
                    min_white = min_white.min(mean);
                    sum_white += mean;
                    whites += 1;
                } else {
                    max_dark = max_dark.max(mean);
                    sum_dark += mean;
                }
            }
        }
        let darks = self.cells * self.cells - whites;
        if whites == 0 || darks == 0 {
            return false;
        }
        let contrast = sum_white / whites as f64 - sum_dark / darks as f64;
        contrast >= MIN_CELL_CONTRAST && min_white - max_dark > 0.25 * contrast
    }
}

/// The least difference, grey levels, between a marker's white and dark cells' means: below it
/// the cells are not read as a marker (`matches`, `best_shift`).
const MIN_CELL_CONTRAST: f64 = 20.0;

/// The most cells a side of any ArUco dictionary's marker, border included (7x7 data cells).
const MAX_CELLS: usize = 9;

impl MarkerPattern {
    /// Where the marker of `corners` lies now, when it moved too far for its edges to be
    /// followed (it started or stopped within the frame): the translation, within `reach_px`
    /// of any point between no move and `moved`, at which its cells read with the most
    /// contrast between this pattern's white and dark cells. The edges then take it from there
    /// to full accuracy, and its cells are read again as `track_edges` reads them: a wrong
    /// shift fails there, never here. `None` when no shift gives the contrast of a marker.
    ///
    /// A cell centre per cell on a grid of a third of a cell, then 3x3 points per cell on a
    /// grid of a sixth around the best: about 10^4 samples, against 10^5-10^6 for a search of
    /// the marker's region.
    pub fn best_shift(
        &self,
        view: &GreyView,
        corners: &[[f64; 2]; 4],
        moved: [f64; 2],
        reach_px: f64,
    ) -> Option<[f64; 2]> {
        let h = SquareToQuad::new(corners)?;
        let n = self.cells;
        if n > MAX_CELLS {
            return None;
        }
        // Each cell read at its centre (`ONE`), or at 3x3 points spread over 0.7 of it
        // (`SPREAD`): read at its centre alone, a cell reads the same however it is shifted
        // within half a cell, too wide a plateau for the edges to start from.
        const ONE: [f64; 1] = [0.0];
        const SPREAD: [f64; 3] = [-0.35, 0.0, 0.35];
        let mut points = [[0.0; 2]; MAX_CELLS * MAX_CELLS * 9];
        let place = |offsets: &[f64], points: &mut [[f64; 2]]| -> usize {
            let mut k = 0;
            for row in 0..n {
                for col in 0..n {
                    for dv in offsets {
                        for du in offsets {
                            let (x, y) = h.map(
                                (col as f64 + 0.5 + du) / n as f64,
                                (row as f64 + 0.5 + dv) / n as f64,
                            );
                            points[k] = [x, y];
                            k += 1;
                        }
                    }
                }
            }
            k
        };
        // Mean of the white cells' points minus the dark ones', the marker shifted by (dx, dy).
        let contrast = |points: &[[f64; 2]], per_cell: usize, dx: f64, dy: f64| -> Option<f64> {
            let (mut white, mut dark, mut whites) = (0.0, 0.0, 0usize);
            for (k, p) in points.iter().enumerate() {
                let v = view.at(p[0] + dx, p[1] + dy)?;
                if self.white[k / per_cell] {
                    white += v;
                    whites += 1;
                } else {
                    dark += v;
                }
            }
            let darks = points.len() - whites;
            (whites > 0 && darks > 0).then(|| white / whites as f64 - dark / darks as f64)
        };
        let cell = shortest_side(corners) / n as f64;
        let best_on =
            |points: &[[f64; 2]], per_cell: usize, grid: &mut dyn Iterator<Item = [f64; 2]>| {
                grid.filter_map(|d| Some((contrast(points, per_cell, d[0], d[1])?, d)))
                    .fold(None, |best: Option<(f64, [f64; 2])>, c| {
                        if best.is_none_or(|b| c.0 > b.0) {
                            Some(c)
                        } else {
                            best
                        }
                    })
            };
        // Coarse: cell centres on a grid of a third of a cell over the whole reach.
        let used = place(&ONE, &mut points);
        let step = (cell / 3.0).max(0.5);
        let (x0, y0) = (moved[0].min(0.0) - reach_px, moved[1].min(0.0) - reach_px);
        let (nx, ny) = (
            ((moved[0].abs() + 2.0 * reach_px) / step) as i32,
            ((moved[1].abs() + 2.0 * reach_px) / step) as i32,
        );
        let mut coarse_grid = (0..=ny).flat_map(|j| {
            (0..=nx).map(move |i| [x0 + f64::from(i) * step, y0 + f64::from(j) * step])
        });
        let (_, coarse) = best_on(&points[..used], 1, &mut coarse_grid)?;
        // Fine: the spread points, a sixth of a cell apart, over a cell around the coarse best.
        let used = place(&SPREAD, &mut points);
        let fine = cell / 6.0;
        let mut fine_grid = (-3..=3).flat_map(|j| {
            (-3..=3).map(move |i| {
                [
                    coarse[0] + f64::from(i) * fine,
                    coarse[1] + f64::from(j) * fine,
                ]
            })
        });
        let best = best_on(&points[..used], 9, &mut fine_grid);
        best.filter(|b| b.0 >= MIN_CELL_CONTRAST).map(|b| b.1)
    }
}

/// The projective map of the unit square onto a quadrilateral (Heckbert's closed form).
struct SquareToQuad {
    a: f64,
    b: f64,
    c: f64,
    d: f64,
    e: f64,
    f: f64,
    g: f64,
    h: f64,
}

impl SquareToQuad {
    /// (0,0), (1,0), (1,1), (0,1) onto `q[0..4]`.
    fn new(q: &[[f64; 2]; 4]) -> Option<Self> {
        let (dx1, dx2, dx3) = (
            q[1][0] - q[2][0],
            q[3][0] - q[2][0],
            q[0][0] - q[1][0] + q[2][0] - q[3][0],
        );
        let (dy1, dy2, dy3) = (
            q[1][1] - q[2][1],
            q[3][1] - q[2][1],
            q[0][1] - q[1][1] + q[2][1] - q[3][1],
        );
        let det = dx1 * dy2 - dx2 * dy1;
        if det.abs() < 1e-9 {
            return None;
        }
        let g = (dx3 * dy2 - dx2 * dy3) / det;
        let h = (dx1 * dy3 - dx3 * dy1) / det;
        Some(Self {
            a: q[1][0] - q[0][0] + g * q[1][0],
            b: q[3][0] - q[0][0] + h * q[3][0],
            c: q[0][0],
            d: q[1][1] - q[0][1] + g * q[1][1],
            e: q[3][1] - q[0][1] + h * q[3][1],
            f: q[0][1],
            g,
            h,
        })
    }

    fn map(&self, u: f64, v: f64) -> (f64, f64) {
        let w = self.g * u + self.h * v + 1.0;
        (
            (self.a * u + self.b * v + self.c) / w,
            (self.d * u + self.e * v + self.f) / w,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::edges::{refine_edges, track_edges};

    /// A dark square on light grey, box-filtered exactly (a perfectly sharp lens, the hardest
    /// case for interpolating between pixels): the edge fit puts its corners where they are to
    /// a tenth of a pixel.
    #[test]
    fn edge_refinement_finds_an_exact_square() {
        let (w, h) = (80usize, 80usize);
        let corners = [[20.3, 18.7], [61.1, 22.9], [57.0, 63.6], [16.2, 59.4]];
        // Coverage by 16x16 supersampling of a convex quadrilateral.
        let inside = |x: f64, y: f64| {
            (0..4).all(|k| {
                let (a, b) = (corners[k], corners[(k + 1) % 4]);
                (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0.0
            })
        };
        let pixels = supersampled(w, h, |x, y| if inside(x, y) { 20.0 } else { 200.0 });
        let view = GreyView::from_slice(&pixels, w, h);
        let start = corners.map(|c| [c[0].round(), c[1].round()]);
        let refined = refine_edges(&view, &start).unwrap();
        for (r, c) in refined.iter().zip(&corners) {
            assert!((r[0] - c[0]).hypot(r[1] - c[1]) < 0.1, "{r:?} vs {c:?}");
        }
    }

    /// A 6x6-cell marker (a 4x4 code in its dark border), `side` px, its top-left corner at
    /// `origin`, on light grey.
    fn marker_image(
        pattern: &MarkerPattern,
        origin: [f64; 2],
        side: f64,
        w: usize,
        h: usize,
    ) -> Vec<u8> {
        let n = pattern.cells as f64;
        let shade = |x: f64, y: f64| -> f64 {
            let (u, v) = ((x - origin[0]) / side, (y - origin[1]) / side);
            if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
                return 190.0;
            }
            let (col, row) = ((u * n) as usize, (v * n) as usize);
            if pattern.white[row * pattern.cells + col] {
                200.0
            } else {
                25.0
            }
        };
        supersampled(w, h, shade)
    }

    /// A `w` x `h` image of `shade` (intensity at a point, pixel centres at integers), each
    /// pixel the mean of 16x16 points over its square.
    fn supersampled(w: usize, h: usize, shade: impl Fn(f64, f64) -> f64) -> Vec<u8> {
        let mut pixels = vec![0u8; w * h];
        for j in 0..h {
            for i in 0..w {
                let mut sum = 0.0;
                for sj in 0..16 {
                    for si in 0..16 {
                        sum += shade(
                            i as f64 - 0.5 + (si as f64 + 0.5) / 16.0,
                            j as f64 - 0.5 + (sj as f64 + 0.5) / 16.0,
                        );
                    }
                }
                pixels[j * w + i] = (sum / 256.0).round() as u8;
            }
        }
        pixels
    }

    /// A marker that started moving within the frame (it was still before, so its prediction
    /// is where it was) is 6 px away: too far for its edges to be followed, found by its cells.
    #[test]
    fn a_marker_that_started_moving_is_found_by_its_cells_then_followed_to_its_edges() {
        // Border dark; the 4x4 code inside, row-major.
        let code = [1, 0, 0, 1, 0, 1, 1, 0, 1, 1, 0, 0, 0, 0, 1, 1];
        let mut white = vec![false; 36];
        for (k, &bit) in code.iter().enumerate() {
            white[(1 + k / 4) * 6 + 1 + k % 4] = bit == 1;
        }
        let pattern = MarkerPattern::new(7, 6, white);
        let (side, w, h) = (42.0, 120, 120);
        let was = [30.4, 33.7];
        let now = [was[0] + 5.2, was[1] - 3.1];
        let pixels = marker_image(&pattern, now, side, w, h);
        let view = GreyView::from_slice(&pixels, w, h);
        let square = |o: [f64; 2]| {
            [
                [o[0], o[1]],
                [o[0] + side, o[1]],
                [o[0] + side, o[1] + side],
                [o[0], o[1] + side],
            ]
        };
        let (truth, last) = (square(now), square(was));
        assert!(
            track_edges(&view, &last, &pattern, 8.0).is_none(),
            "too far for the edges alone"
        );
        let shift = pattern
            .best_shift(&view, &last, [0.0, 0.0], 8.0)
            .expect("a shift");
        assert!((shift[0] - 5.2).hypot(shift[1] + 3.1) < 1.5, "{shift:?}");
        let shifted = last.map(|c| [c[0] + shift[0], c[1] + shift[1]]);
        let followed =
            track_edges(&view, &shifted, &pattern, 8.0).expect("followed from the shift");
        for (f, t) in followed.iter().zip(&truth) {
            assert!(
                (f[0] - t[0]).hypot(f[1] - t[1]) < 0.1,
                "{f:?} vs {t:?}: {}",
                (f[0] - t[0]).hypot(f[1] - t[1])
            );
        }
        // Another marker's code does not read there: no shift passes its cells' check.
        let other = MarkerPattern::new(8, 6, pattern.white.iter().map(|w| !w).collect());
        let wrong = other.best_shift(&view, &last, [0.0, 0.0], 8.0);
        assert!(wrong.is_none_or(|s| track_edges(
            &view,
            &last.map(|c| [c[0] + s[0], c[1] + s[1]]),
            &other,
            8.0
        )
        .is_none()));
    }
}
