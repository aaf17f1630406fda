//! The whole marker fitted to its pixels as one projective model: its four corners (the
//! homography of its square), the blur and the lighting, against every pixel of its border,
//! its cells and its quiet zone at once.
//!
//! Edges fitted one by one use a few profiles each and need a start within their reach; cells
//! a pixel or two wide (a 20 px marker seen at 60 degrees) blur into each other and into the
//! border, so no profile finds a clean edge. The model predicts that blurred appearance and
//! every pixel of the marker constrains the same eight numbers.
//!
//! A pixel's shade is the marker's pattern seen through the homography and blurred: around
//! the nearest grid junction (a cell corner) the four cells that meet there are blended by a
//! smooth step across each grid line, as a function of the pixel's distance to that line in
//! image pixels over the blur. That is the exact image of the pattern under a Gaussian blur
//! along the marker's two axes wherever the cells are wider than the blur, and smooth in the
//! corners, so Gauss-Newton converges on it.

use crate::grey::GreyView;
use crate::pattern::MarkerPattern;
use nalgebra::{Point2, SMatrix, SVector, Vector3};
use sgloc_geometry::CameraModel;

/// A fit of a marker to its pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerFit {
    /// TL, TR, BR, BL (OpenCV order), pixels.
    pub corners_px: [[f64; 2]; 4],
    /// The blur the pixels show (standard deviation, px; the pixel's own area included).
    pub blur_px: f64,
    /// Grey levels between the marker's white and black at its centre.
    pub contrast: f64,
    /// The residuals' robust spread (1.4826 times their median absolute value), grey levels.
    pub residual_sigma: f64,
    /// Share of the pixels the model misses by a third of the contrast and more than the noise
    /// can (something in front of the marker, or a model that does not fit).
    pub outlier_fraction: f64,
    /// The corners' standard deviation the fit's residuals give (the worst corner), px.
    pub corner_sigma_px: f64,
    /// Pixels fitted.
    pub pixels: usize,
    pub iterations: usize,
}

/// Why a fit is not published as good.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoorFit {
    /// Too little contrast between the white and black cells for a marker.
    Contrast(f64),
    /// Too many pixels the model misses: covered, or not this marker here.
    Outliers(f64),
    /// The pixels leave the corners uncertain by more than this, px (noise, JPEG blocks, blur).
    Uncertain(f64),
    /// The fit left the corners it started from by more than it may.
    Moved(f64),
    /// No fit: the marker is too small, or its model degenerates.
    Unfitted,
}

impl std::fmt::Display for PoorFit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PoorFit::Contrast(c) => write!(f, "contrast {c:.0} grey levels"),
            PoorFit::Outliers(o) => write!(f, "{:.0}% of its pixels off the model", o * 100.0),
            PoorFit::Uncertain(s) => write!(f, "corners uncertain by {s:.2} px"),
            PoorFit::Moved(m) => write!(f, "corners moved {m:.1} px"),
            PoorFit::Unfitted => write!(f, "no fit"),
        }
    }
}

/// The least contrast, grey levels, of a marker's fit (as `MarkerPattern::matches` reads cells).
const MIN_CONTRAST: f64 = 20.0;
/// The most pixels the model may miss (`far_off`): a marker a hose crosses is fitted on the
/// rest of it, and its corners are as sure as that rest makes them (`corner_sigma_px`); one
/// read as another code, or a cell off, misses a third of its pixels and more.
const MAX_OUTLIERS: f64 = 0.2;
/// The most a corner may be uncertain (one standard deviation) and still be published.
const MAX_CORNER_SIGMA_PX: f64 = 0.3;

impl MarkerFit {
    /// `verdict` for a marker OpenCV found at `found`: the corners may move by a cell and 3 px
    /// (OpenCV's corners of a small marker seen obliquely are pixels off; docs/results.md).
    pub fn judged(&self, pattern: &MarkerPattern, found: &[[f64; 2]; 4]) -> Result<(), PoorFit> {
        let side_px = (0..4)
            .map(|k| dist(found[k], found[(k + 1) % 4]))
            .fold(f64::MAX, f64::min);
        self.verdict(found, side_px / pattern.cells() as f64 + 3.0)
    }

    /// `Ok` when the fit may be published as the marker's corners.
    pub fn verdict(&self, start: &[[f64; 2]; 4], max_move_px: f64) -> Result<(), PoorFit> {
        let moved = (0..4)
            .map(|k| dist(self.corners_px[k], start[k]))
            .fold(0.0, f64::max);
        if self.contrast < MIN_CONTRAST {
            Err(PoorFit::Contrast(self.contrast))
        } else if self.outlier_fraction > MAX_OUTLIERS {
            Err(PoorFit::Outliers(self.outlier_fraction))
        } else if self.corner_sigma_px > MAX_CORNER_SIGMA_PX {
            Err(PoorFit::Uncertain(self.corner_sigma_px))
        } else if moved > max_move_px {
            Err(PoorFit::Moved(moved))
        } else {
            Ok(())
        }
    }
}

/// The corners the detector publishes for a marker found at `found` (OpenCV's corners) and
/// refined to `start`: the fit's, when it may be published (`MarkerFit::judged`).
pub fn fitted_corners(
    view: &GreyView,
    pattern: &MarkerPattern,
    start: &Start,
    found: &[[f64; 2]; 4],
    lens: Option<&CameraModel>,
) -> Result<[[f64; 2]; 4], PoorFit> {
    let fit = fit_marker(view, pattern, start, lens).ok_or(PoorFit::Unfitted)?;
    fit.judged(pattern, found)?;
    Ok(fit.corners_px)
}

/// Where a fit starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Start {
    /// The edge fit's settled corners: within a few hundredths of a pixel of the edges, so the
    /// fit starts with a blur of a pixel.
    Settled([[f64; 2]; 4]),
    /// OpenCV's corners, up to a few pixels off: the fit starts with a blur of a third of a
    /// cell, wide enough to pull in a corner a cell off.
    Rough([[f64; 2]; 4]),
}

impl Start {
    pub fn corners(&self) -> &[[f64; 2]; 4] {
        match self {
            Start::Settled(c) | Start::Rough(c) => c,
        }
    }
}

/// The fits of the markers last fitted, by id: a marker whose start has not moved since keeps
/// its fit (most markers stand still on anchored claws, and a fit costs milliseconds).
#[derive(Debug, Default)]
pub struct FitCache {
    fits: Vec<KeptFit>,
    /// Fits kept since `take_kept` last ran.
    kept: usize,
}

/// A marker's last fit: where it started, and its corners.
#[derive(Debug, Clone, Copy)]
struct KeptFit {
    id: u32,
    start: [[f64; 2]; 4],
    corners: [[f64; 2]; 4],
}

/// How far a marker's start may be from the start of its last fit for that fit to stand, px,
/// moved with it: the settled edges of a marker standing still move by a few hundredths from
/// frame to frame, and what the fit corrects in the edges' corners (their bias where cells
/// blur into the border) does not change over a tenth of a pixel.
const STILL_PX: f64 = 0.1;

impl FitCache {
    /// `fitted_corners`, or the last fit of marker `id` moved as its start moved, if that start
    /// is within `STILL_PX` of this one.
    #[allow(clippy::too_many_arguments)]
    pub fn fitted_corners(
        &mut self,
        id: u32,
        view: &GreyView,
        pattern: &MarkerPattern,
        start: &Start,
        found: &[[f64; 2]; 4],
        lens: Option<&CameraModel>,
    ) -> Result<[[f64; 2]; 4], PoorFit> {
        let from = *start.corners();
        let still = |s: &[[f64; 2]; 4]| (0..4).all(|c| dist(s[c], from[c]) <= STILL_PX);
        if let Some(k) = self.fits.iter().find(|k| k.id == id && still(&k.start)) {
            self.kept += 1;
            let (s, c) = (&k.start, &k.corners);
            return Ok(std::array::from_fn(|i| {
                [
                    c[i][0] + from[i][0] - s[i][0],
                    c[i][1] + from[i][1] - s[i][1],
                ]
            }));
        }
        self.fits.retain(|k| k.id != id);
        let corners = fitted_corners(view, pattern, start, found, lens)?;
        self.fits.push(KeptFit {
            id,
            start: from,
            corners,
        });
        Ok(corners)
    }

    pub fn take_kept(&mut self) -> usize {
        std::mem::take(&mut self.kept)
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Marker from image: the inverse of the homography taking the marker's square, in cells
/// ((0, 0) its TL corner, (n, n) its BR), to pixels.
#[derive(Debug, Clone, Copy)]
struct Homography {
    marker_from_image: [f64; 9],
}

impl Homography {
    /// The square of `cells` cells a side onto `corners` (TL, TR, BR, BL); Heckbert's closed form.
    fn new(q: &[[f64; 2]; 4], cells: f64) -> Option<Self> {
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
        let s = 1.0 / cells;
        // The unit square's map, its first two columns scaled from cells to the unit square.
        let m = [
            (q[1][0] - q[0][0] + g * q[1][0]) * s,
            (q[3][0] - q[0][0] + h * q[3][0]) * s,
            q[0][0],
            (q[1][1] - q[0][1] + g * q[1][1]) * s,
            (q[3][1] - q[0][1] + h * q[3][1]) * s,
            q[0][1],
            g * s,
            h * s,
            1.0,
        ];
        let inv = invert3(&m)?;
        // Scaled so its last entry is 1 (the fit works in coordinates about the marker's
        // centre, where it is far from 0): the derivatives are taken in the other eight.
        if inv[8].abs() < 1e-12 {
            return None;
        }
        Some(Self {
            marker_from_image: inv.map(|e| e / inv[8]),
        })
    }
}

fn invert3(m: &[f64; 9]) -> Option<[f64; 9]> {
    let c00 = m[4] * m[8] - m[5] * m[7];
    let c01 = m[5] * m[6] - m[3] * m[8];
    let c02 = m[3] * m[7] - m[4] * m[6];
    let det = m[0] * c00 + m[1] * c01 + m[2] * c02;
    if det.abs() < 1e-12 {
        return None;
    }
    let d = 1.0 / det;
    Some([
        c00 * d,
        (m[2] * m[7] - m[1] * m[8]) * d,
        (m[1] * m[5] - m[2] * m[4]) * d,
        c01 * d,
        (m[0] * m[8] - m[2] * m[6]) * d,
        (m[2] * m[3] - m[0] * m[5]) * d,
        c02 * d,
        (m[1] * m[6] - m[0] * m[7]) * d,
        (m[0] * m[4] - m[1] * m[3]) * d,
    ])
}

/// A smooth step: the normal distribution's CDF to within 1% (the logistic of 1.702 x).
#[inline(always)]
fn step(x: f64) -> f64 {
    1.0 / (1.0 + (-1.702 * x).exp())
}

/// The marker's pattern as the fit reads it: cells `0..n` its own (border included), `-1` and
/// `n` its white quiet zone.
struct Cells<'a> {
    pattern: &'a MarkerPattern,
    n: i32,
}

impl Cells<'_> {
    #[inline(always)]
    fn white(&self, row: i32, col: i32) -> f64 {
        let quiet_zone = row < 0 || col < 0 || row >= self.n || col >= self.n;
        if quiet_zone || self.pattern.is_white(row as usize, col as usize) {
            1.0
        } else {
            0.0
        }
    }

    /// The blurred pattern (0 black .. 1 white) at pixel (x, y) through `h`, blur `sigma_px`.
    #[inline(always)]
    fn shade(&self, h: &Homography, x: f64, y: f64, inv_sigma: f64) -> f64 {
        let m = &h.marker_from_image;
        let (q1, q2, q3) = (
            m[0] * x + m[1] * y + m[2],
            m[3] * x + m[4] * y + m[5],
            m[6] * x + m[7] * y + m[8],
        );
        let (u, v) = (q1 / q3, q2 / q3);
        // The gradients of u and v in the image: a grid line's distance in pixels is the
        // coordinate's distance over its gradient's length.
        let (gux, guy) = ((m[0] - u * m[6]) / q3, (m[1] - u * m[7]) / q3);
        let (gvx, gvy) = ((m[3] - v * m[6]) / q3, (m[4] - v * m[7]) / q3);
        let (i, j) = (u.round(), v.round());
        let su = step((u - i) / gux.hypot(guy) * inv_sigma);
        let sv = step((v - j) / gvx.hypot(gvy) * inv_sigma);
        let (c, r) = (i as i32, j as i32);
        let top = self.white(r - 1, c - 1) * (1.0 - su) + self.white(r - 1, c) * su;
        let bottom = self.white(r, c - 1) * (1.0 - su) + self.white(r, c) * su;
        top * (1.0 - sv) + bottom * sv
    }
}

impl Cells<'_> {
    /// `shade` and its derivatives in the first eight entries of `h.marker_from_image` (the
    /// ninth held at 1) and in the log of the blur.
    #[inline(always)]
    fn shade_gradient(
        &self,
        h: &Homography,
        x: f64,
        y: f64,
        inv_sigma: f64,
    ) -> (f64, [f64; PARAMS]) {
        let m = &h.marker_from_image;
        let (q1, q2, q3) = (
            m[0] * x + m[1] * y + m[2],
            m[3] * x + m[4] * y + m[5],
            m[6] * x + m[7] * y + m[8],
        );
        let iq = 1.0 / q3;
        let (u, v) = (q1 * iq, q2 * iq);
        let (gux, guy) = ((m[0] - u * m[6]) * iq, (m[1] - u * m[7]) * iq);
        let (gvx, gvy) = ((m[3] - v * m[6]) * iq, (m[4] - v * m[7]) * iq);
        let (nu, nv) = (gux.hypot(guy), gvx.hypot(gvy));
        let (i, j) = (u.round(), v.round());
        let (lu, lv) = (inv_sigma / nu, inv_sigma / nv);
        let (au, av) = ((u - i) * lu, (v - j) * lv);
        let (su, sv) = (step(au), step(av));
        let (c, r) = (i as i32, j as i32);
        let (w00, w01, w10, w11) = (
            self.white(r - 1, c - 1),
            self.white(r - 1, c),
            self.white(r, c - 1),
            self.white(r, c),
        );
        let top = w00 + (w01 - w00) * su;
        let bottom = w10 + (w11 - w10) * su;
        let shade = top + (bottom - top) * sv;
        // The logistic's slope: 1.702 s (1 - s).
        let (ku, kv) = (1.702 * su * (1.0 - su), 1.702 * sv * (1.0 - sv));
        let d_su = ((w01 - w00) * (1.0 - sv) + (w11 - w10) * sv) * ku;
        let d_sv = (bottom - top) * kv;
        let mut grad = [0.0; PARAMS];
        if d_su == 0.0 && d_sv == 0.0 {
            return (shade, grad);
        }
        // au = (u - i) / |grad u| / sigma: through u and through the gradient's length.
        let (xs, ys) = (x * iq, y * iq);
        for (k, g) in grad.iter_mut().enumerate().take(8) {
            let (du, dv, dq3) = match k {
                0 => (xs, 0.0, 0.0),
                1 => (ys, 0.0, 0.0),
                2 => (iq, 0.0, 0.0),
                3 => (0.0, xs, 0.0),
                4 => (0.0, ys, 0.0),
                5 => (0.0, iq, 0.0),
                6 => (-u * xs, -v * xs, x),
                _ => (-u * ys, -v * ys, y),
            };
            let delta = |a: usize| if k == a { 1.0 } else { 0.0 };
            let dgux = (delta(0) - m[6] * du - u * delta(6)) * iq - gux * dq3 * iq;
            let dguy = (delta(1) - m[7] * du - u * delta(7)) * iq - guy * dq3 * iq;
            let dgvx = (delta(3) - m[6] * dv - v * delta(6)) * iq - gvx * dq3 * iq;
            let dgvy = (delta(4) - m[7] * dv - v * delta(7)) * iq - gvy * dq3 * iq;
            let dnu = (gux * dgux + guy * dguy) / nu;
            let dnv = (gvx * dgvx + gvy * dgvy) / nv;
            let dau = du * lu - au * dnu / nu;
            let dav = dv * lv - av * dnv / nv;
            *g = d_su * dau + d_sv * dav;
        }
        grad[8] = -(d_su * au + d_sv * av);
        (shade, grad)
    }
}

/// A pixel the fit uses: where (in the fit's plane), its grey level, and its lighting basis.
#[derive(Debug, Clone, Copy)]
struct Sample {
    x: f64,
    y: f64,
    grey: f64,
    /// Position relative to the marker's centre over its half size (the lighting's slope).
    dx: f64,
    dy: f64,
}

/// Linear part: grey = a + ax dx + ay dy + (b + bx dx + by dy) shade (lighting that varies
/// across the marker, as a lamp's falloff and vignetting make it).
const LIGHT: usize = 6;

#[inline(always)]
fn basis(s: &Sample, shade: f64) -> [f64; LIGHT] {
    [1.0, s.dx, s.dy, shade, shade * s.dx, shade * s.dy]
}

/// Parameters: the four corners (8) and the log of the blur.
const PARAMS: usize = 9;

/// How far beyond the marker's black square the fit reads, in cells: within its quiet zone
/// (one cell), far enough from what lies beyond it for the blur not to reach in.
const MARGIN_CELLS: f64 = 0.55;
/// The most pixels one fit evaluates (a large marker is read on a sparser grid: its edges
/// still give tens of thousands of pixels).
const MAX_SAMPLES: usize = 8000;

/// Where the fit draws the marker: the image's pixels, or (with the camera's calibration) the
/// pixels the lens would give without its distortion, where a planar marker is a homography
/// exactly (a 90-degree lens with k1 -0.1 bends a 96 px marker's edges by half a pixel).
#[derive(Clone, Copy)]
enum Plane<'a> {
    Image,
    Undistorted(&'a CameraModel),
}

impl Plane<'_> {
    fn image_to_plane(&self, p: [f64; 2]) -> Option<[f64; 2]> {
        match self {
            Plane::Image => Some(p),
            Plane::Undistorted(c) => {
                let n = c.normalize(&Point2::new(p[0], p[1])).ok()?;
                Some([c.fx * n.x + c.skew * n.y + c.cx, c.fy * n.y + c.cy])
            }
        }
    }

    fn plane_to_image(&self, q: [f64; 2]) -> Option<[f64; 2]> {
        match self {
            Plane::Image => Some(q),
            Plane::Undistorted(c) => {
                let y = (q[1] - c.cy) / c.fy;
                let x = (q[0] - c.cx - c.skew * y) / c.fx;
                let p = c.project(&Vector3::new(x, y, 1.0)).ok()?;
                Some([p.x, p.y])
            }
        }
    }
}

/// The fit's coordinates: `plane`'s, less `origin`.
struct Local<'a> {
    plane: Plane<'a>,
    origin: [f64; 2],
}

impl Local<'_> {
    fn image_to_plane(&self, p: [f64; 2]) -> Option<[f64; 2]> {
        let q = self.plane.image_to_plane(p)?;
        Some([q[0] - self.origin[0], q[1] - self.origin[1]])
    }

    fn plane_to_image(&self, q: [f64; 2]) -> Option<[f64; 2]> {
        self.plane
            .plane_to_image([q[0] + self.origin[0], q[1] + self.origin[1]])
    }
}

/// Fits `pattern` to the pixels of `view` from `start` (TL, TR, BR, BL), through `lens`'s
/// distortion when it is given; `None` when too little of the marker is in the image or the
/// fit degenerates.
pub fn fit_marker(
    view: &GreyView,
    pattern: &MarkerPattern,
    from: &Start,
    lens: Option<&CameraModel>,
) -> Option<MarkerFit> {
    let start = from.corners();
    let plane = lens.map_or(Plane::Image, Plane::Undistorted);
    let n = pattern.cells() as f64;
    let cells = Cells {
        pattern,
        n: pattern.cells() as i32,
    };
    let side_px = (0..4)
        .map(|k| dist(start[k], start[(k + 1) % 4]))
        .fold(f64::MAX, f64::min);
    if side_px < 6.0 {
        return None;
    }
    let cell_px = side_px / n;
    // The fit's coordinates: the plane's, about the marker's centre there.
    let centre = [
        start.iter().map(|c| c[0]).sum::<f64>() / 4.0,
        start.iter().map(|c| c[1]).sum::<f64>() / 4.0,
    ];
    let origin = plane.image_to_plane(centre)?;
    let local = Local { plane, origin };
    let candidates = candidates(view, start, cell_px, &local)?;
    let mut corners = [[0.0; 2]; 4];
    for k in 0..4 {
        corners[k] = local.image_to_plane(start[k])?;
    }
    // Start wide (a blur of a third of a cell reaches a corner a cell off), then free.
    let mut log_sigma = match from {
        Start::Settled(_) => 1.0f64.min(0.33 * cell_px).max(0.5).ln(),
        Start::Rough(_) => (0.33 * cell_px).clamp(0.7, 3.0).ln(),
    };
    let mut samples = Vec::new();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut shades = Vec::new();
    let mut perturbed = Vec::new();
    let mut residuals = Vec::new();
    let mut noise = (0.02 * 255.0f64).max(1.5);
    // Nothing rejected until the first iteration has measured the noise and the contrast.
    let mut reject = f64::INFINITY;
    'fit: for outer in 0..24 {
        iterations = outer + 1;
        let h = Homography::new(&corners, n)?;
        gather(&candidates, &h, n, &mut samples)?;
        let columns = jacobian(&cells, &corners, log_sigma, n, &samples, &mut shades)?;
        let loss = Loss {
            huber: 2.0 * noise,
            reject,
        };
        let (light, cost) = solve_light(&samples, &shades, loss, &mut residuals)?;
        let columns = scaled(columns, &samples, &light);
        let (jtj, jtr) = normal_equations(&columns, &residuals, loss);
        // Levenberg-Marquardt: a step that does not lower the cost is taken again damped more.
        let mut accepted = false;
        for _ in 0..8 {
            let mut a = jtj;
            for d in 0..PARAMS {
                a[(d, d)] += lambda * (jtj[(d, d)] + 1e-9);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&jtr)) else {
                lambda *= 10.0;
                continue;
            };
            let mut next = corners;
            for p in 0..8 {
                next[p / 2][p % 2] += step[p];
            }
            let next_log_sigma =
                (log_sigma + step[8]).clamp(0.25f64.ln(), (0.6 * cell_px).max(0.5).ln());
            let Some(hn) = Homography::new(&next, n) else {
                lambda *= 10.0;
                continue;
            };
            let inv_sigma_n = (-next_log_sigma).exp();
            perturbed.clear();
            perturbed.extend(
                samples
                    .iter()
                    .map(|s| cells.shade(&hn, s.x, s.y, inv_sigma_n)),
            );
            let mut scratch = Vec::new();
            let (_, next_cost) = solve_light(&samples, &perturbed, loss, &mut scratch)?;
            if next_cost < cost {
                let moved = (0..4)
                    .map(|k| dist(next[k], corners[k]))
                    .fold(0.0, f64::max);
                corners = next;
                log_sigma = next_log_sigma;
                lambda = (lambda * 0.3).max(1e-7);
                accepted = true;
                if moved < 5e-3 && step[8].abs() < 5e-3 {
                    break 'fit; // converged
                }
                break;
            }
            lambda *= 10.0;
        }
        // The noise the weights are scaled to, from this iteration's residuals.
        noise = robust_sigma(&mut residuals).max(1.0);
        reject = far_off(noise, light[3]);
        if !accepted {
            break; // no step lowers the cost: at the minimum to within the damping
        }
    }
    finish(
        &candidates,
        &cells,
        &corners,
        log_sigma,
        n,
        iterations,
        &mut samples,
        &local,
    )
}

/// The shades of `samples` (into `shades`) and their derivatives in the parameters (the eight
/// corner coordinates and the log of the blur): analytic in the homography's entries, and
/// those in the corners' by differences of the homography (eight 3x3 inversions).
fn jacobian(
    cells: &Cells,
    corners: &[[f64; 2]; 4],
    log_sigma: f64,
    n: f64,
    samples: &[Sample],
    shades: &mut Vec<f64>,
) -> Option<Vec<[f64; PARAMS]>> {
    const EPS: f64 = 1e-4;
    let h = Homography::new(corners, n)?;
    // d(entry q of the homography) / d(corner coordinate p).
    let mut dm = [[0.0; 8]; 8];
    for p in 0..8 {
        let mut c = *corners;
        c[p / 2][p % 2] += EPS;
        let hp = Homography::new(&c, n)?;
        for (q, row) in dm.iter_mut().enumerate() {
            row[p] = (hp.marker_from_image[q] - h.marker_from_image[q]) / EPS;
        }
    }
    let inv_sigma = (-log_sigma).exp();
    shades.clear();
    let mut columns = Vec::with_capacity(samples.len());
    for s in samples {
        let (shade, g) = cells.shade_gradient(&h, s.x, s.y, inv_sigma);
        shades.push(shade);
        let mut col = [0.0; PARAMS];
        for (p, slot) in col.iter_mut().enumerate().take(8) {
            *slot = (0..8).map(|q| g[q] * dm[q][p]).sum();
        }
        col[8] = g[8];
        columns.push(col);
    }
    Some(columns)
}

/// JᵀWJ and JᵀWr of the residuals' Jacobian `columns` under `loss`'s weights.
fn normal_equations(
    columns: &[[f64; PARAMS]],
    residuals: &[f64],
    loss: Loss,
) -> (SMatrix<f64, PARAMS, PARAMS>, SVector<f64, PARAMS>) {
    let mut upper = [[0.0; PARAMS]; PARAMS];
    let mut jtr = [0.0; PARAMS];
    for (col, &r) in columns.iter().zip(residuals) {
        let w = loss.weight(r);
        for a in 0..PARAMS {
            let wa = w * col[a];
            jtr[a] += wa * r;
            for b in a..PARAMS {
                upper[a][b] += wa * col[b];
            }
        }
    }
    let jtj =
        SMatrix::<f64, PARAMS, PARAMS>::from_fn(
            |a, b| if a <= b { upper[a][b] } else { upper[b][a] },
        );
    (jtj, SVector::<f64, PARAMS>::from_column_slice(&jtr))
}

/// The shade's derivatives times the lighting's contrast at each pixel: the residuals'
/// Jacobian, but for its sign.
fn scaled(
    mut columns: Vec<[f64; PARAMS]>,
    samples: &[Sample],
    light: &[f64; LIGHT],
) -> Vec<[f64; PARAMS]> {
    for (col, s) in columns.iter_mut().zip(samples) {
        let contrast = light[3] + light[4] * s.dx + light[5] * s.dy;
        for c in col.iter_mut() {
            *c *= contrast;
        }
    }
    columns
}

/// The fit's figures at its corners (in the plane of the fit), with the corners in the image.
#[allow(clippy::too_many_arguments)]
fn finish(
    candidates: &[Sample],
    cells: &Cells,
    corners: &[[f64; 2]; 4],
    log_sigma: f64,
    n: f64,
    iterations: usize,
    samples: &mut Vec<Sample>,
    local: &Local,
) -> Option<MarkerFit> {
    let h = Homography::new(corners, n)?;
    gather(candidates, &h, n, samples)?;
    let inv_sigma = (-log_sigma).exp();
    let shades: Vec<f64> = samples
        .iter()
        .map(|s| cells.shade(&h, s.x, s.y, inv_sigma))
        .collect();
    let mut residuals = Vec::new();
    let (first, _) = solve_light(samples, &shades, Loss::SQUARES, &mut residuals)?;
    let mut spread = residuals.clone();
    let far = far_off(robust_sigma(&mut spread), first[3]);
    let (light, _) = solve_light(
        samples,
        &shades,
        Loss {
            huber: f64::INFINITY,
            reject: far,
        },
        &mut residuals,
    )?;
    let contrast = light[3];
    let mut spread = residuals.clone();
    let residual_sigma = robust_sigma(&mut spread).max(0.5);
    let far = far_off(residual_sigma, contrast);
    let outliers =
        residuals.iter().filter(|r| r.abs() > far).count() as f64 / residuals.len() as f64;
    // The corners' standard deviation from the fit's information at the residuals' spread.
    let mut again = Vec::new();
    let columns = scaled(
        jacobian(cells, corners, log_sigma, n, samples, &mut again)?,
        samples,
        &light,
    );
    // From the pixels the model explains: what lies in front of the marker tells nothing.
    let (jtj, _) = normal_equations(
        &columns,
        &residuals,
        Loss {
            huber: f64::INFINITY,
            reject: far,
        },
    );
    let covariance = jtj.try_inverse()?;
    let corner_sigma_px = (0..4)
        .map(|k| {
            (covariance[(2 * k, 2 * k)] + covariance[(2 * k + 1, 2 * k + 1)])
                .max(0.0)
                .sqrt()
                * residual_sigma
        })
        .fold(0.0, f64::max);
    let mut corners_px = [[0.0; 2]; 4];
    for k in 0..4 {
        corners_px[k] = local.plane_to_image(corners[k])?;
    }
    Some(MarkerFit {
        corners_px,
        blur_px: log_sigma.exp(),
        contrast,
        residual_sigma,
        outlier_fraction: outliers,
        corner_sigma_px,
        pixels: residuals.len(),
        iterations,
    })
}

/// The image's pixels the fit may read, once per fit: a box around the marker found at
/// `start` wide enough for the corners' moves a fit may make, in the fit's plane. A large
/// marker is read on a sparser grid (its edges still give thousands of pixels).
fn candidates(
    view: &GreyView,
    start: &[[f64; 2]; 4],
    cell_px: f64,
    local: &Local,
) -> Option<Vec<Sample>> {
    let pad = (MARGIN_CELLS + 1.0) * cell_px + 3.0;
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for p in start {
        x0 = x0.min(p[0] - pad);
        y0 = y0.min(p[1] - pad);
        x1 = x1.max(p[0] + pad);
        y1 = y1.max(p[1] + pad);
    }
    // A marker cut by the frame's edge is fitted on what the frame holds of it.
    let (x0, y0) = (x0.max(0.0).ceil(), y0.max(0.0).ceil());
    let (x1, y1) = (
        x1.min((view.width() - 1) as f64).floor(),
        y1.min((view.height() - 1) as f64).floor(),
    );
    if x1 <= x0 || y1 <= y0 {
        return None;
    }
    let half = 0.5 * (x1 - x0).max(y1 - y0);
    // The marker's own pixels are about half the box's.
    let area = (x1 - x0 + 1.0) * (y1 - y0 + 1.0) * 0.5;
    let stride = ((area / MAX_SAMPLES as f64).sqrt().ceil() as usize).max(1);
    let mut out = Vec::new();
    for y in (y0 as usize..=y1 as usize).step_by(stride) {
        for x in (x0 as usize..=x1 as usize).step_by(stride) {
            let Some(q) = local.image_to_plane([x as f64, y as f64]) else {
                continue;
            };
            out.push(Sample {
                x: q[0],
                y: q[1],
                grey: view.pixel(x, y),
                dx: q[0] / half,
                dy: q[1] / half,
            });
        }
    }
    Some(out)
}

/// The candidates on the marker and its quiet zone's inner part, through `h`; `None` when
/// too few.
fn gather(candidates: &[Sample], h: &Homography, n: f64, samples: &mut Vec<Sample>) -> Option<()> {
    samples.clear();
    let (lo, hi) = (-MARGIN_CELLS, n + MARGIN_CELLS);
    let m = &h.marker_from_image;
    samples.extend(candidates.iter().filter(|s| {
        let w = m[6] * s.x + m[7] * s.y + m[8];
        let (u, v) = (
            (m[0] * s.x + m[1] * s.y + m[2]) / w,
            (m[3] * s.x + m[4] * s.y + m[5]) / w,
        );
        w > 0.0 && u >= lo && u <= hi && v >= lo && v <= hi
    }));
    (samples.len() >= 50).then_some(())
}

/// The fit's loss on a residual: quadratic to `huber` grey levels, linear beyond it to
/// `reject`, and flat past that: a pixel the model misses by more than the noise and a third of
/// the contrast (under a hose, or a cell of another colour) pulls on nothing.
#[derive(Debug, Clone, Copy)]
struct Loss {
    huber: f64,
    reject: f64,
}

impl Loss {
    const SQUARES: Loss = Loss {
        huber: f64::INFINITY,
        reject: f64::INFINITY,
    };

    #[inline(always)]
    fn weight(&self, r: f64) -> f64 {
        let a = r.abs();
        if a <= self.huber {
            1.0
        } else if a <= self.reject {
            self.huber / a
        } else {
            0.0
        }
    }

    #[inline(always)]
    fn cost(&self, r: f64) -> f64 {
        let a = r.abs().min(self.reject);
        if a <= self.huber {
            0.5 * a * a
        } else {
            self.huber * (a - 0.5 * self.huber)
        }
    }
}

/// The lighting that best explains the pixels given their shades (least squares, then twice
/// reweighted by `loss` on the residuals); returns it, the robust cost, and the residuals in
/// `residuals`.
fn solve_light(
    samples: &[Sample],
    shades: &[f64],
    loss: Loss,
    residuals: &mut Vec<f64>,
) -> Option<([f64; LIGHT], f64)> {
    let solve = |weight: &dyn Fn(usize) -> f64| -> Option<[f64; LIGHT]> {
        let mut upper = [[0.0; LIGHT]; LIGHT];
        let mut rhs = [0.0; LIGHT];
        for (k, s) in samples.iter().enumerate() {
            let w = weight(k);
            let f = basis(s, shades[k]);
            for a in 0..LIGHT {
                let wa = w * f[a];
                rhs[a] += wa * s.grey;
                for b in a..LIGHT {
                    upper[a][b] += wa * f[b];
                }
            }
        }
        let a = SMatrix::<f64, LIGHT, LIGHT>::from_fn(|a, b| {
            if a == b {
                upper[a][a] + 1e-9
            } else if a < b {
                upper[a][b]
            } else {
                upper[b][a]
            }
        });
        let x = a
            .cholesky()?
            .solve(&SVector::<f64, LIGHT>::from_column_slice(&rhs));
        Some(std::array::from_fn(|d| x[d]))
    };
    let fill = |light: &[f64; LIGHT], residuals: &mut Vec<f64>| {
        residuals.clear();
        residuals.extend(samples.iter().enumerate().map(|(k, s)| {
            let f = basis(s, shades[k]);
            s.grey - (0..LIGHT).map(|d| f[d] * light[d]).sum::<f64>()
        }));
    };
    let mut light = solve(&|_| 1.0)?;
    if loss.huber.is_finite() || loss.reject.is_finite() {
        for _ in 0..2 {
            fill(&light, residuals);
            let weights: Vec<f64> = residuals.iter().map(|r| loss.weight(*r)).collect();
            light = solve(&|k| weights[k])?;
        }
    }
    fill(&light, residuals);
    let cost = residuals.iter().map(|r| loss.cost(*r)).sum();
    Some((light, cost))
}

/// How far off the model a pixel is an outlier: by a third of the contrast (what something in
/// front of the marker, or a cell of another colour, gives) and beyond what the noise can (5
/// sigma).
fn far_off(noise: f64, contrast: f64) -> f64 {
    (5.0 * noise).max(contrast.abs() / 3.0)
}

/// 1.4826 times the median absolute value (reorders `values`).
fn robust_sigma(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    for v in values.iter_mut() {
        *v = v.abs();
    }
    let mid = values.len() / 2;
    let (_, median, _) = values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    1.4826 * *median
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4x4 code in its dark border, 6x6 cells.
    fn pattern(invert: bool) -> MarkerPattern {
        let code = [1, 0, 0, 1, 0, 1, 1, 0, 1, 1, 0, 0, 0, 0, 1, 1];
        let mut white = vec![false; 36];
        for (k, &bit) in code.iter().enumerate() {
            white[(1 + k / 4) * 6 + 1 + k % 4] = (bit == 1) != invert;
        }
        MarkerPattern::new(7, 6, white)
    }

    /// The marker with `corners` drawn exactly (16x16 points a pixel, no blur: the sharpest
    /// lens), its white quiet zone and a mid-grey beyond, noise of `noise` grey levels;
    /// `cover` paints what lies in front of it.
    fn image(
        p: &MarkerPattern,
        corners: &[[f64; 2]; 4],
        w: usize,
        h: usize,
        noise: f64,
        cover: impl Fn(f64, f64) -> bool,
    ) -> Vec<u8> {
        let hm = Homography::new(corners, 6.0).unwrap();
        let m = hm.marker_from_image;
        let shade = |x: f64, y: f64| -> f64 {
            if cover(x, y) {
                return 40.0;
            }
            let q3 = m[6] * x + m[7] * y + m[8];
            let (u, v) = (
                (m[0] * x + m[1] * y + m[2]) / q3,
                (m[3] * x + m[4] * y + m[5]) / q3,
            );
            let (c, r) = (u.floor() as i32, v.floor() as i32);
            if !(-1..=6).contains(&c) || !(-1..=6).contains(&r) {
                120.0
            } else if (0..6).contains(&c)
                && (0..6).contains(&r)
                && !p.is_white(r as usize, c as usize)
            {
                30.0
            } else {
                210.0
            }
        };
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut gauss = || {
            // Sum of 12 uniforms less 6: near enough normal for a noise floor.
            (0..12)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    (state >> 11) as f64 / (1u64 << 53) as f64
                })
                .sum::<f64>()
                - 6.0
        };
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
                pixels[j * w + i] = (sum / 256.0 + noise * gauss()).round().clamp(0.0, 255.0) as u8;
            }
        }
        pixels
    }

    /// A 20 px marker turned 30 degrees in the image and foreshortened to half along one side
    /// (60 degrees oblique), its start 2 px off on every corner.
    fn oblique() -> ([[f64; 2]; 4], [[f64; 2]; 4]) {
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let local = [[-10.0, -5.5], [10.0, -4.5], [10.0, 4.5], [-10.0, 5.5]];
        let truth = local.map(|p| [32.3 + c * p[0] - s * p[1], 31.7 + s * p[0] + c * p[1]]);
        let start = [[2.0, 0.0], [0.0, 2.0], [-2.0, 0.0], [0.0, -2.0]];
        (
            truth,
            std::array::from_fn(|k| [truth[k][0] + start[k][0], truth[k][1] + start[k][1]]),
        )
    }

    #[test]
    fn a_small_oblique_marker_is_fitted_to_a_few_hundredths_of_a_pixel() {
        let p = pattern(false);
        let (truth, start) = oblique();
        let pixels = image(&p, &truth, 64, 64, 4.0, |_, _| false);
        let view = GreyView::from_slice(&pixels, 64, 64);
        let fit = fit_marker(&view, &p, &Start::Rough(start), None).expect("a fit");
        for (k, (c, t)) in fit.corners_px.iter().zip(&truth).enumerate() {
            let e = dist(*c, *t);
            assert!(e < 0.1, "corner {k}: {e:.3} px off ({fit:?})");
        }
        assert_eq!(fit.judged(&p, &start), Ok(()), "{fit:?}");
        assert!(fit.corner_sigma_px < 0.1, "{fit:?}");
    }

    /// A hose across a marker: the fit on the rest of it puts the corners where they are (the
    /// marker is planar: the edges it leaves give the corners it covers), or calls it poor;
    /// never published off. Hoses from 3 to 14 px wide, at three angles; one wide enough to
    /// leave little of the marker is poor. Another code where this one's cells are is poor.
    #[test]
    fn a_marker_a_hose_crosses_is_fitted_on_the_rest_or_poor_and_another_code_is_poor() {
        let p = pattern(false);
        let (truth, start) = oblique();
        let (mut published, mut poor) = (0, 0);
        for width in [3.0, 6.0, 10.0, 14.0] {
            for (a, b) in [(1.0, -1.0), (1.0, 0.3), (0.2, 1.0)] {
                let norm = f64::hypot(a, b);
                let cover =
                    |x: f64, y: f64| ((x - 32.3) * a + (y - 31.7) * b).abs() / norm < width / 2.0;
                let pixels = image(&p, &truth, 64, 64, 2.0, cover);
                let view = GreyView::from_slice(&pixels, 64, 64);
                match fitted_corners(&view, &p, &Start::Rough(start), &start, None) {
                    Ok(corners) => {
                        published += 1;
                        for (c, t) in corners.iter().zip(&truth) {
                            assert!(
                                dist(*c, *t) < 0.3,
                                "hose {width} px at ({a}, {b}): {c:?} vs {t:?}"
                            );
                        }
                    }
                    Err(_) => poor += 1,
                }
            }
        }
        assert!(
            published >= 3 && poor >= 1,
            "{published} published, {poor} poor"
        );
        // Another marker's cells where this one's are.
        let pixels = image(&pattern(true), &truth, 64, 64, 2.0, |_, _| false);
        let view = GreyView::from_slice(&pixels, 64, 64);
        assert!(fitted_corners(&view, &p, &Start::Rough(start), &start, None).is_err());
    }

    /// The analytic derivatives are the shade's: against central differences in each entry of
    /// the homography and in the blur, over pixels across an oblique marker's edges.
    #[test]
    fn the_shade_derivatives_are_the_shades() {
        let p = pattern(false);
        let cells = Cells { pattern: &p, n: 6 };
        let (truth, _) = oblique();
        let local = truth.map(|c| [c[0] - 32.0, c[1] - 32.0]);
        let h = Homography::new(&local, 6.0).unwrap();
        let log_sigma = 0.8f64.ln();
        let mut checked = 0;
        for y in -14..14 {
            for x in -14..14 {
                let (x, y) = (f64::from(x) + 0.3, f64::from(y) - 0.2);
                let (_, g) = cells.shade_gradient(&h, x, y, (-log_sigma).exp());
                for (k, &analytic) in g.iter().enumerate() {
                    let eps = 1e-6
                        * if k < 8 {
                            h.marker_from_image[k].abs().max(1e-3)
                        } else {
                            1.0
                        };
                    let at = |d: f64| {
                        let (mut hk, mut ls) = (h, log_sigma);
                        if k < 8 {
                            hk.marker_from_image[k] += d;
                        } else {
                            ls += d;
                        }
                        cells.shade(&hk, x, y, (-ls).exp())
                    };
                    let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
                    assert!(
                        (numeric - analytic).abs() <= 1e-4 * (1.0 + numeric.abs()),
                        "({x}, {y}) entry {k}: {analytic} vs {numeric}"
                    );
                    checked += usize::from(numeric.abs() > 1e-3);
                }
            }
        }
        assert!(checked > 500, "{checked} derivatives away from zero");
    }

    #[test]
    fn a_lens_makes_the_fit_draw_the_marker_undistorted_and_return_image_corners() {
        let camera = CameraModel::new(
            500.0,
            500.0,
            31.5,
            31.5,
            sgloc_geometry::Distortion::Polynomial(sgloc_geometry::Polynomial {
                k1: -0.2,
                ..Default::default()
            }),
            64,
            64,
        );
        let plane = Plane::Undistorted(&camera);
        for p in [[3.0, 60.0], [31.5, 31.5], [50.2, 7.7]] {
            let back = plane
                .plane_to_image(plane.image_to_plane(p).unwrap())
                .unwrap();
            assert!(dist(back, p) < 1e-6, "{p:?} -> {back:?}");
        }
    }
}
