//! ArUco detection with OpenCV 4.6's contrib module (`opencv::aruco`), no IPC.

use anyhow::{anyhow, Result};
use opencv::aruco;
use crate::tracker::Region;
use opencv::core::{Mat, Point2f, Ptr, Rect, Vector};
use opencv::prelude::*;
use serde::Deserialize;

/// OpenCV's predefined ArUco dictionaries, by their OpenCV names.
#[allow(non_camel_case_types)]
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
pub enum DictionaryName {
    DICT_4X4_50,
    DICT_4X4_100,
    DICT_4X4_250,
    DICT_4X4_1000,
    DICT_5X5_50,
    DICT_5X5_100,
    DICT_5X5_250,
    DICT_5X5_1000,
    DICT_6X6_50,
    DICT_6X6_100,
    DICT_6X6_250,
    DICT_6X6_1000,
    DICT_7X7_50,
    DICT_7X7_100,
    DICT_7X7_250,
    DICT_7X7_1000,
    DICT_ARUCO_ORIGINAL,
    DICT_APRILTAG_16h5,
    DICT_APRILTAG_25h9,
    DICT_APRILTAG_36h10,
    DICT_APRILTAG_36h11,
}

impl DictionaryName {
    /// OpenCV's enum value (`cv::aruco::PREDEFINED_DICTIONARY_NAME`): declaration order.
    pub fn opencv_id(self) -> i32 {
        self as i32
    }

    /// Number of markers in the dictionary.
    pub fn size(self) -> u32 {
        use DictionaryName::*;
        match self {
            DICT_4X4_50 | DICT_5X5_50 | DICT_6X6_50 | DICT_7X7_50 => 50,
            DICT_4X4_100 | DICT_5X5_100 | DICT_6X6_100 | DICT_7X7_100 => 100,
            DICT_4X4_250 | DICT_5X5_250 | DICT_6X6_250 | DICT_7X7_250 => 250,
            DICT_4X4_1000 | DICT_5X5_1000 | DICT_6X6_1000 | DICT_7X7_1000 | DICT_ARUCO_ORIGINAL => 1024,
            DICT_APRILTAG_16h5 => 30,
            DICT_APRILTAG_25h9 => 35,
            DICT_APRILTAG_36h10 => 2320,
            DICT_APRILTAG_36h11 => 587,
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum CornerRefinement {
    None,
    /// OpenCV's `cornerSubPix` on each corner (the paper's sub-pixel corners).
    #[default]
    Subpix,
    Contour,
    Apriltag,
    /// sgloc's own: OpenCV's `cornerSubPix` start, then each outer edge located to a fraction
    /// of a pixel along many profiles across it, a line fitted to each edge, and the corners
    /// taken where adjacent lines meet. Unbiased where `cornerSubPix` on a small marker is not
    /// (its window reaches the marker's bits), and it averages the noise over the whole edge.
    Edges,
}

fn default_win() -> i32 {
    5
}
fn default_iterations() -> i32 {
    30
}
fn default_accuracy() -> f64 {
    0.1
}
fn default_min_side() -> i32 {
    32
}
fn default_min_ratio() -> f32 {
    0.02
}

/// Detector settings (`pipeline.toml`), a subset of `cv::aruco::DetectorParameters`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DetectorSettings {
    pub dictionary: DictionaryName,
    #[serde(default)]
    pub corner_refinement: CornerRefinement,
    #[serde(default = "default_win")]
    pub corner_refinement_win_size: i32,
    #[serde(default = "default_iterations")]
    pub corner_refinement_max_iterations: i32,
    #[serde(default = "default_accuracy")]
    pub corner_refinement_min_accuracy: f64,
    /// OpenCV's ArUco3 fast mode (detects on a downscaled image, refines at full size).
    #[serde(default)]
    pub aruco3: bool,
    #[serde(default = "default_min_side")]
    pub aruco3_min_side_length_canonical_px: i32,
    #[serde(default = "default_min_ratio")]
    pub aruco3_min_marker_length_ratio: f32,
    /// Adaptive threshold window range; `None` keeps OpenCV's defaults (3..23 step 10).
    #[serde(default)]
    pub adaptive_thresh_win_size_min: Option<i32>,
    #[serde(default)]
    pub adaptive_thresh_win_size_max: Option<i32>,
    #[serde(default)]
    pub adaptive_thresh_win_size_step: Option<i32>,
}

/// One marker found in an image.
#[derive(Debug, Clone, PartialEq)]
pub struct Found {
    pub id: u32,
    /// TL, TR, BR, BL (OpenCV order), pixels.
    pub corners_px: [[f64; 2]; 4],
}

pub struct Detector {
    dictionary: Ptr<aruco::Dictionary>,
    parameters: Ptr<aruco::DetectorParameters>,
    corners: Vector<Vector<Point2f>>,
    ids: Vector<i32>,
    rejected: Vector<Vector<Point2f>>,
    edges: bool,
    /// Greyscale conversion of a colour frame, reused between frames.
    grey: Mat,
    /// The full-frame perimeter limits (OpenCV's, relative to the image's larger side).
    min_perimeter_rate: f64,
    max_perimeter_rate: f64,
}

impl Detector {
    pub fn new(settings: &DetectorSettings) -> Result<Self> {
        let dictionary = aruco::get_predefined_dictionary_i32(settings.dictionary.opencv_id())?;
        let mut parameters = aruco::DetectorParameters::create()?;
        let method = match settings.corner_refinement {
            CornerRefinement::None => aruco::CORNER_REFINE_NONE,
            CornerRefinement::Subpix | CornerRefinement::Edges => aruco::CORNER_REFINE_SUBPIX,
            CornerRefinement::Contour => aruco::CORNER_REFINE_CONTOUR,
            CornerRefinement::Apriltag => aruco::CORNER_REFINE_APRILTAG,
        };
        parameters.set_corner_refinement_method(method);
        parameters.set_corner_refinement_win_size(settings.corner_refinement_win_size);
        parameters.set_corner_refinement_max_iterations(settings.corner_refinement_max_iterations);
        parameters.set_corner_refinement_min_accuracy(settings.corner_refinement_min_accuracy);
        parameters.set_use_aruco3_detection(settings.aruco3);
        parameters.set_min_side_length_canonical_img(settings.aruco3_min_side_length_canonical_px);
        parameters.set_min_marker_length_ratio_original_img(settings.aruco3_min_marker_length_ratio);
        if let Some(v) = settings.adaptive_thresh_win_size_min {
            parameters.set_adaptive_thresh_win_size_min(v);
        }
        if let Some(v) = settings.adaptive_thresh_win_size_max {
            parameters.set_adaptive_thresh_win_size_max(v);
        }
        if let Some(v) = settings.adaptive_thresh_win_size_step {
            parameters.set_adaptive_thresh_win_size_step(v);
        }
        let (min_perimeter_rate, max_perimeter_rate) =
            (parameters.min_marker_perimeter_rate(), parameters.max_marker_perimeter_rate());
        Ok(Self {
            dictionary,
            parameters,
            corners: Vector::new(),
            ids: Vector::new(),
            rejected: Vector::new(),
            edges: settings.corner_refinement == CornerRefinement::Edges,
            grey: Mat::default(),
            min_perimeter_rate,
            max_perimeter_rate,
        })
    }

    /// Markers in a greyscale or BGR image, in OpenCV's output order.
    pub fn detect(&mut self, image: &Mat) -> Result<Vec<Found>> {
        let mut found = Vec::new();
        self.detect_into(image, (0, 0), &mut found)?;
        self.refine(image, &mut found)?;
        Ok(found)
    }

    /// Markers inside `regions` of `image` only (tracked mode). Each region is searched as an
    /// image of its own (a header over the frame's pixels, not a copy), with OpenCV's perimeter
    /// limits rescaled to it so a region accepts the marker sizes a full-frame search does;
    /// corners come back in frame pixels and are refined on the whole frame, as `detect`'s are.
    /// A marker found in two regions is kept once. `rejected_count` covers the last region.
    /// `threshold_window_px` (> 0): one adaptive-threshold window for the regions instead of
    /// the configured range.
    pub fn detect_regions(&mut self, image: &Mat, regions: &[Region], threshold_window_px: i32) -> Result<Vec<Found>> {
        let frame_side = f64::from(image.cols().max(image.rows()));
        let windows = (
            self.parameters.adaptive_thresh_win_size_min(),
            self.parameters.adaptive_thresh_win_size_max(),
        );
        if threshold_window_px > 0 {
            self.parameters.set_adaptive_thresh_win_size_min(threshold_window_px);
            self.parameters.set_adaptive_thresh_win_size_max(threshold_window_px);
        }
        let mut found = Vec::new();
        for r in regions {
            let roi = Mat::roi(image, Rect::new(r.x, r.y, r.width, r.height))?;
            let scale = frame_side / f64::from(r.width.max(r.height).max(1));
            self.parameters.set_min_marker_perimeter_rate(self.min_perimeter_rate * scale);
            self.parameters.set_max_marker_perimeter_rate(self.max_perimeter_rate * scale);
            let searched = self.detect_into(&roi, (r.x, r.y), &mut found);
            self.parameters.set_min_marker_perimeter_rate(self.min_perimeter_rate);
            self.parameters.set_max_marker_perimeter_rate(self.max_perimeter_rate);
            if searched.is_err() {
                self.parameters.set_adaptive_thresh_win_size_min(windows.0);
                self.parameters.set_adaptive_thresh_win_size_max(windows.1);
            }
            searched?;
        }
        self.parameters.set_adaptive_thresh_win_size_min(windows.0);
        self.parameters.set_adaptive_thresh_win_size_max(windows.1);
        let mut seen = Vec::with_capacity(found.len());
        found.retain(|f| {
            let first = !seen.contains(&f.id);
            seen.push(f.id);
            first
        });
        self.refine(image, &mut found)?;
        Ok(found)
    }

    /// OpenCV's detection on `image`, corners shifted by `offset` into `found`.
    fn detect_into(&mut self, image: &impl opencv::core::ToInputArray, offset: (i32, i32), found: &mut Vec<Found>) -> Result<()> {
        aruco::detect_markers(
            image,
            &self.dictionary,
            &mut self.corners,
            &mut self.ids,
            &self.parameters,
            &mut self.rejected,
        )?;
        let (dx, dy) = (f64::from(offset.0), f64::from(offset.1));
        for (id, corners) in self.ids.iter().zip(self.corners.iter()) {
            if corners.len() != 4 {
                return Err(anyhow!("marker {id} came back with {} corners", corners.len()));
            }
            let mut corners_px = [[0.0; 2]; 4];
            for (k, p) in corners.iter().enumerate() {
                corners_px[k] = [f64::from(p.x) + dx, f64::from(p.y) + dy];
            }
            found.push(Found { id: id as u32, corners_px });
        }
        Ok(())
    }

    /// sgloc's edge refinement (when configured), on the whole frame.
    fn refine(&mut self, image: &Mat, found: &mut [Found]) -> Result<()> {
        if self.edges && !found.is_empty() {
            let grey = if image.channels() == 1 {
                image
            } else {
                opencv::imgproc::cvt_color_def(image, &mut self.grey, opencv::imgproc::COLOR_BGR2GRAY)?;
                &self.grey
            };
            let view = GreyView::new(grey)?;
            for f in found.iter_mut() {
                if let Some(refined) = refine_edges(&view, &f.corners_px) {
                    f.corners_px = refined;
                }
            }
        }
        Ok(())
    }

    /// Candidates that looked like markers but did not decode (from the last `detect`).
    pub fn rejected_count(&self) -> usize {
        self.rejected.len()
    }
}

/// A borrowed 8-bit grey image with bilinear sampling.
pub struct GreyView<'a> {
    pixels: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
}

impl<'a> GreyView<'a> {
    pub fn new(mat: &'a Mat) -> Result<Self> {
        if mat.typ() != opencv::core::CV_8UC1 {
            return Err(anyhow!("edge refinement needs an 8-bit grey image"));
        }
        let stride = mat.step1(0)?;
        let height = mat.rows() as usize;
        let width = mat.cols() as usize;
        // Safety: a continuous or strided 8-bit Mat of `rows` rows of `step` bytes.
        let pixels = unsafe { std::slice::from_raw_parts(mat.data(), stride * (height.saturating_sub(1)) + width) };
        Ok(Self { pixels, width, height, stride })
    }

    pub fn from_slice(pixels: &'a [u8], width: usize, height: usize) -> Self {
        Self { pixels, width, height, stride: width }
    }

    /// Bilinear intensity at (x, y) (pixel centres at integers); `None` outside.
    fn at(&self, x: f64, y: f64) -> Option<f64> {
        if !(x >= 0.0 && y >= 0.0 && x <= (self.width - 1) as f64 && y <= (self.height - 1) as f64) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let p = |xx: usize, yy: usize| self.pixels[yy * self.stride + xx] as f64;
        Some((p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx) * (1.0 - fy) + (p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx) * fy)
    }
}

/// Where the intensity crosses halfway between the dark inside and the light outside, along
/// the outward normal `n` through `q`: the edge's position to a fraction of a pixel. `reach`
/// bounds the profile so it stays within the marker's border cell and its quiet zone.
fn edge_crossing(view: &GreyView, q: [f64; 2], n: [f64; 2], reach: f64) -> Option<[f64; 2]> {
    const STEP: f64 = 0.25;
    let steps = (2.0 * reach / STEP).round() as usize;
    let mut profile = Vec::with_capacity(steps + 1);
    for k in 0..=steps {
        let s = -reach + k as f64 * STEP;
        profile.push((s, view.at(q[0] + n[0] * s, q[1] + n[1] * s)?));
    }
    let end = (0.75 / STEP) as usize + 1;
    let dark = profile[..end].iter().map(|p| p.1).sum::<f64>() / end as f64;
    let light = profile[profile.len() - end..].iter().map(|p| p.1).sum::<f64>() / end as f64;
    if light - dark < 12.0 {
        return None; // no edge here: covered, or too little contrast
    }
    let mid = (dark + light) / 2.0;
    let k = profile.windows(2).position(|w| w[0].1 < mid && w[1].1 >= mid)?;
    // One crossing only: a second edge in the profile means it is not a clean marker edge.
    if profile[k + 1..].windows(2).any(|w| w[0].1 >= mid && w[1].1 < mid) {
        return None;
    }
    let (a, b) = (profile[k], profile[k + 1]);
    let s = a.0 + (mid - a.1) / (b.1 - a.1) * (b.0 - a.0);
    Some([q[0] + n[0] * s, q[1] + n[1] * s])
}

/// A line through `points` by total least squares: (centroid, unit direction).
fn fit_line(points: &[[f64; 2]]) -> Option<([f64; 2], [f64; 2], f64)> {
    if points.len() < 5 {
        return None;
    }
    let n = points.len() as f64;
    let c = [points.iter().map(|p| p[0]).sum::<f64>() / n, points.iter().map(|p| p[1]).sum::<f64>() / n];
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let d = [angle.cos(), angle.sin()];
    let rms = (points.iter().map(|p| ((p[0] - c[0]) * -d[1] + (p[1] - c[1]) * d[0]).powi(2)).sum::<f64>() / n).sqrt();
    Some((c, d, rms))
}

/// Refines a marker's four corners (OpenCV order, clockwise in the image) from its outer
/// edges; `None` when an edge cannot be measured (the caller keeps the corners it had).
pub fn refine_edges(view: &GreyView, corners: &[[f64; 2]; 4]) -> Option<[[f64; 2]; 4]> {
    let mut current = *corners;
    for _ in 0..2 {
        let centre = [current.iter().map(|c| c[0]).sum::<f64>() / 4.0, current.iter().map(|c| c[1]).sum::<f64>() / 4.0];
        let mut lines = Vec::with_capacity(4);
        for k in 0..4 {
            let (p0, p1) = (current[k], current[(k + 1) % 4]);
            let len = (p1[0] - p0[0]).hypot(p1[1] - p0[1]);
            if len < 8.0 {
                return None;
            }
            let t = [(p1[0] - p0[0]) / len, (p1[1] - p0[1]) / len];
            let mut n = [t[1], -t[0]];
            let mid = [(p0[0] + p1[0]) / 2.0, (p0[1] + p1[1]) / 2.0];
            if (mid[0] - centre[0]) * n[0] + (mid[1] - centre[1]) * n[1] < 0.0 {
                n = [-n[0], -n[1]];
            }
            // The border and the quiet zone are each one cell (a 4x4..7x7 marker: len/6..len/9).
            let reach = (len / 9.0 * 0.55).clamp(1.0, 4.0);
            let samples = (len * 0.7).round().max(8.0) as usize;
            let points: Vec<[f64; 2]> = (0..samples)
                .filter_map(|i| {
                    let f = 0.15 + 0.7 * (i as f64 + 0.5) / samples as f64;
                    edge_crossing(view, [p0[0] + t[0] * len * f, p0[1] + t[1] * len * f], n, reach)
                })
                .collect();
            if points.len() * 2 < samples {
                return None;
            }
            let (c, d, rms) = fit_line(&points)?;
            if rms > 0.5 {
                return None;
            }
            lines.push((c, d));
        }
        let mut refined = [[0.0; 2]; 4];
        for k in 0..4 {
            // Corner k joins the edge ending at it (k − 1) and the one starting at it (k).
            let (a, b) = (lines[(k + 3) % 4], lines[k]);
            let det = a.1[0] * -b.1[1] + b.1[0] * a.1[1];
            if det.abs() < 1e-6 {
                return None;
            }
            let (rx, ry) = (b.0[0] - a.0[0], b.0[1] - a.0[1]);
            let s = (rx * -b.1[1] + b.1[0] * ry) / det;
            refined[k] = [a.0[0] + a.1[0] * s, a.0[1] + a.1[1] * s];
            // A refinement that moves a corner by more than a pixel and a half is not one.
            if (refined[k][0] - corners[k][0]).hypot(refined[k][1] - corners[k][1]) > 1.5 {
                return None;
            }
        }
        current = refined;
    }
    Some(current)
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let mut pixels = vec![0u8; w * h];
        for j in 0..h {
            for i in 0..w {
                let mut dark = 0;
                for sj in 0..16 {
                    for si in 0..16 {
                        let (x, y) = (i as f64 - 0.5 + (si as f64 + 0.5) / 16.0, j as f64 - 0.5 + (sj as f64 + 0.5) / 16.0);
                        dark += usize::from(inside(x, y));
                    }
                }
                pixels[j * w + i] = (200.0 - 180.0 * dark as f64 / 256.0).round() as u8;
            }
        }
        let view = GreyView::from_slice(&pixels, w, h);
        let start = corners.map(|c| [c[0].round(), c[1].round()]);
        let refined = refine_edges(&view, &start).unwrap();
        for (r, c) in refined.iter().zip(&corners) {
            assert!((r[0] - c[0]).hypot(r[1] - c[1]) < 0.1, "{r:?} vs {c:?}");
        }
    }
}
