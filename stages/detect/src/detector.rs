//! ArUco detection with OpenCV 4.6's contrib module (`opencv::aruco`), no IPC.

use crate::marker_fit::{FitCache, PoorFit, Start};
use crate::tracker::{shortest_side, Region};
use anyhow::{anyhow, Result};
use opencv::aruco;
use opencv::core::{Mat, Point2f, Ptr, Rect, Vector};
use opencv::prelude::*;
use serde::Deserialize;
use sgloc_geometry::CameraModel;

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
            DICT_4X4_1000 | DICT_5X5_1000 | DICT_6X6_1000 | DICT_7X7_1000 | DICT_ARUCO_ORIGINAL => {
                1024
            }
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
    /// sgloc's whole-marker fit (`marker_fit`): from the edges' corners (or OpenCV's where the
    /// edges cannot be measured), the marker's border, cells and quiet zone fitted to its
    /// pixels as one projective model. A marker whose fit is poor (covered, too uncertain, or
    /// not this marker) is dropped, never published with corners that are not its own.
    Marker,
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
    /// The whole-marker fit after the edges (`corner_refinement = "marker"`).
    fit: bool,
    /// The dictionary's markers fitted so far, drawn once each.
    patterns: Vec<MarkerPattern>,
    /// Markers dropped for a poor fit since `take_poor_fits` last ran.
    poor: Vec<(u32, PoorFit)>,
    /// The last fit of each marker, kept while it stands still.
    fits: FitCache,
    /// The camera's calibration: the fit draws markers through its distortion.
    lens: Option<CameraModel>,
    /// Greyscale conversion of a colour frame, reused between frames.
    grey: Mat,
    /// A full scan's reduced image, reused between frames.
    reduced: Mat,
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
            CornerRefinement::Subpix | CornerRefinement::Edges | CornerRefinement::Marker => {
                aruco::CORNER_REFINE_SUBPIX
            }
            CornerRefinement::Contour => aruco::CORNER_REFINE_CONTOUR,
            CornerRefinement::Apriltag => aruco::CORNER_REFINE_APRILTAG,
        };
        parameters.set_corner_refinement_method(method);
        parameters.set_corner_refinement_win_size(settings.corner_refinement_win_size);
        parameters.set_corner_refinement_max_iterations(settings.corner_refinement_max_iterations);
        parameters.set_corner_refinement_min_accuracy(settings.corner_refinement_min_accuracy);
        parameters.set_use_aruco3_detection(settings.aruco3);
        parameters.set_min_side_length_canonical_img(settings.aruco3_min_side_length_canonical_px);
        parameters
            .set_min_marker_length_ratio_original_img(settings.aruco3_min_marker_length_ratio);
        if let Some(v) = settings.adaptive_thresh_win_size_min {
            parameters.set_adaptive_thresh_win_size_min(v);
        }
        if let Some(v) = settings.adaptive_thresh_win_size_max {
            parameters.set_adaptive_thresh_win_size_max(v);
        }
        if let Some(v) = settings.adaptive_thresh_win_size_step {
            parameters.set_adaptive_thresh_win_size_step(v);
        }
        let (min_perimeter_rate, max_perimeter_rate) = (
            parameters.min_marker_perimeter_rate(),
            parameters.max_marker_perimeter_rate(),
        );
        Ok(Self {
            dictionary,
            parameters,
            corners: Vector::new(),
            ids: Vector::new(),
            rejected: Vector::new(),
            edges: matches!(
                settings.corner_refinement,
                CornerRefinement::Edges | CornerRefinement::Marker
            ),
            fit: settings.corner_refinement == CornerRefinement::Marker,
            patterns: Vec::new(),
            poor: Vec::new(),
            fits: FitCache::default(),
            lens: None,
            grey: Mat::default(),
            reduced: Mat::default(),
            min_perimeter_rate,
            max_perimeter_rate,
        })
    }

    /// Markers in a greyscale or BGR image, in OpenCV's output order.
    pub fn detect(&mut self, image: &Mat) -> Result<Vec<Found>> {
        let mut found = Vec::new();
        self.detect_appending(image, &mut found)?;
        Ok(found)
    }

    /// `detect`, its markers appended to `found` (whose buffer is reused between frames).
    pub fn detect_appending(&mut self, image: &Mat, found: &mut Vec<Found>) -> Result<()> {
        let from = found.len();
        self.detect_into(image, (0, 0), found)?;
        self.refine(image, found, from)
    }

    /// `detect` on `image` reduced by `scale` (< 1; an area average) to find the candidates,
    /// each then searched for at full resolution in a box around it: the markers and corners
    /// of a full-resolution search, for the cost of a reduced one. Appends to `found`.
    /// `full_resolution: false` keeps the reduced image's corners, mapped back (to learn where
    /// markers are, for less).
    pub fn detect_reduced(
        &mut self,
        image: &Mat,
        scale: f64,
        full_resolution: bool,
        found: &mut Vec<Found>,
    ) -> Result<()> {
        if scale >= 1.0 {
            return self.detect_appending(image, found);
        }
        let from = found.len();
        let size = opencv::core::Size::new(
            ((f64::from(image.cols()) * scale).round() as i32).max(1),
            ((f64::from(image.rows()) * scale).round() as i32).max(1),
        );
        opencv::imgproc::resize(
            image,
            &mut self.reduced,
            size,
            0.0,
            0.0,
            opencv::imgproc::INTER_AREA,
        )?;
        let reduced = std::mem::take(&mut self.reduced);
        let detected = self.detect_into(&reduced, (0, 0), found);
        self.reduced = reduced;
        detected?;
        // Each candidate found again at full resolution in a box around it, so its corners are
        // the ones a full-resolution search gives (a reduced image rounds a partly covered
        // corner differently). Pixel centres: x_full + 0.5 = (x_reduced + 0.5) · full / reduced.
        let (sx, sy) = (
            f64::from(image.cols()) / f64::from(size.width),
            f64::from(image.rows()) / f64::from(size.height),
        );
        if !full_resolution {
            for f in &mut found[from..] {
                for c in &mut f.corners_px {
                    *c = [(c[0] + 0.5) * sx - 0.5, (c[1] + 0.5) * sy - 0.5];
                }
            }
            return Ok(());
        }
        let mut regions = Vec::with_capacity(found.len() - from);
        for f in found.drain(from..) {
            let xs = f.corners_px.map(|c| (c[0] + 0.5) * sx - 0.5);
            let ys = f.corners_px.map(|c| (c[1] + 0.5) * sy - 0.5);
            let (x0, x1) = (
                xs.iter().cloned().fold(f64::MAX, f64::min),
                xs.iter().cloned().fold(f64::MIN, f64::max),
            );
            let (y0, y1) = (
                ys.iter().cloned().fold(f64::MAX, f64::min),
                ys.iter().cloned().fold(f64::MIN, f64::max),
            );
            let pad = 0.5 * (x1 - x0).max(y1 - y0) + 2.0 * sx.max(sy);
            let (rx0, ry0) = (
                ((x0 - pad).floor() as i32).max(0),
                ((y0 - pad).floor() as i32).max(0),
            );
            let (rx1, ry1) = (
                ((x1 + pad).ceil() as i32).min(image.cols()),
                ((y1 + pad).ceil() as i32).min(image.rows()),
            );
            if rx1 > rx0 && ry1 > ry0 {
                regions.push(Region {
                    x: rx0,
                    y: ry0,
                    width: rx1 - rx0,
                    height: ry1 - ry0,
                });
            }
        }
        crate::tracker::merge_overlapping(&mut regions);
        self.detect_regions_appending(image, &regions, 0, found)
    }

    /// Cells a side of the dictionary's markers, border included.
    pub fn marker_cells(&self) -> u32 {
        (self.dictionary.marker_size() + 2) as u32
    }

    /// Each of `ids` as the dictionary draws it, one cell a pixel, border included.
    pub fn patterns(&self, ids: &[u32]) -> Result<Vec<MarkerPattern>> {
        let cells = self.dictionary.marker_size() + 2;
        ids.iter()
            .map(|&id| {
                let mut image = Mat::default();
                aruco::draw_marker(&self.dictionary, id as i32, cells, &mut image, 1)?;
                let mut white = Vec::with_capacity((cells * cells) as usize);
                for row in 0..cells {
                    for col in 0..cells {
                        white.push(*image.at_2d::<u8>(row, col)? > 127);
                    }
                }
                Ok(MarkerPattern::new(id, cells as usize, white))
            })
            .collect()
    }

    /// Markers inside `regions` of `image` only (tracked mode). Each region is searched as an
    /// image of its own (a header over the frame's pixels, not a copy), with OpenCV's perimeter
    /// limits rescaled to it so a region accepts the marker sizes a full-frame search does;
    /// corners come back in frame pixels and are refined on the whole frame, as `detect`'s are.
    /// A marker found in two regions is kept once. `rejected_count` covers the last region.
    /// `threshold_window_px` (> 0): one adaptive-threshold window for the regions instead of
    /// the configured range.
    pub fn detect_regions(
        &mut self,
        image: &Mat,
        regions: &[Region],
        threshold_window_px: i32,
    ) -> Result<Vec<Found>> {
        let mut found = Vec::new();
        self.detect_regions_appending(image, regions, threshold_window_px, &mut found)?;
        Ok(found)
    }

    /// `detect_regions`, its markers appended to `found` (none twice, counting those there).
    pub fn detect_regions_appending(
        &mut self,
        image: &Mat,
        regions: &[Region],
        threshold_window_px: i32,
        found: &mut Vec<Found>,
    ) -> Result<()> {
        let from = found.len();
        let frame_side = f64::from(image.cols().max(image.rows()));
        let windows = (
            self.parameters.adaptive_thresh_win_size_min(),
            self.parameters.adaptive_thresh_win_size_max(),
        );
        if threshold_window_px > 0 {
            self.parameters
                .set_adaptive_thresh_win_size_min(threshold_window_px);
            self.parameters
                .set_adaptive_thresh_win_size_max(threshold_window_px);
        }
        for r in regions {
            let roi = Mat::roi(image, Rect::new(r.x, r.y, r.width, r.height))?;
            let scale = frame_side / f64::from(r.width.max(r.height).max(1));
            self.parameters
                .set_min_marker_perimeter_rate(self.min_perimeter_rate * scale);
            self.parameters
                .set_max_marker_perimeter_rate(self.max_perimeter_rate * scale);
            let searched = self.detect_into(&roi, (r.x, r.y), found);
            self.parameters
                .set_min_marker_perimeter_rate(self.min_perimeter_rate);
            self.parameters
                .set_max_marker_perimeter_rate(self.max_perimeter_rate);
            if searched.is_err() {
                self.parameters.set_adaptive_thresh_win_size_min(windows.0);
                self.parameters.set_adaptive_thresh_win_size_max(windows.1);
            }
            searched?;
        }
        self.parameters.set_adaptive_thresh_win_size_min(windows.0);
        self.parameters.set_adaptive_thresh_win_size_max(windows.1);
        // A marker in two regions (or already found) is kept once: the first time.
        let mut k = from;
        while k < found.len() {
            if found[..k].iter().any(|f| f.id == found[k].id) {
                found.remove(k);
            } else {
                k += 1;
            }
        }
        self.refine(image, found, from)
    }

    /// `image` as 8-bit grey (converted into a buffer reused between frames if it is colour).
    pub fn grey<'a>(&'a mut self, image: &'a Mat) -> Result<GreyView<'a>> {
        if image.channels() == 1 {
            return GreyView::new(image);
        }
        opencv::imgproc::cvt_color_def(image, &mut self.grey, opencv::imgproc::COLOR_BGR2GRAY)?;
        GreyView::new(&self.grey)
    }

    /// OpenCV's detection on `image`, corners shifted by `offset` into `found`.
    fn detect_into(
        &mut self,
        image: &impl opencv::core::ToInputArray,
        offset: (i32, i32),
        found: &mut Vec<Found>,
    ) -> Result<()> {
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
                return Err(anyhow!(
                    "marker {id} came back with {} corners",
                    corners.len()
                ));
            }
            let mut corners_px = [[0.0; 2]; 4];
            for (k, p) in corners.iter().enumerate() {
                corners_px[k] = [f64::from(p.x) + dx, f64::from(p.y) + dy];
            }
            found.push(Found {
                id: id as u32,
                corners_px,
            });
        }
        Ok(())
    }

    /// sgloc's edge refinement and whole-marker fit (as configured), on the whole frame, of
    /// `found[from..]`; a marker whose fit is poor is removed (and kept in `poor`).
    fn refine(&mut self, image: &Mat, found: &mut Vec<Found>, from: usize) -> Result<()> {
        if !self.edges || found.len() == from {
            return Ok(());
        }
        if self.fit {
            for id in found[from..].iter().map(|f| f.id) {
                if !self.patterns.iter().any(|p| p.id == id) {
                    let pattern = self.patterns(&[id])?.remove(0);
                    self.patterns.push(pattern);
                }
            }
        }
        let grey = if image.channels() == 1 {
            image
        } else {
            opencv::imgproc::cvt_color_def(image, &mut self.grey, opencv::imgproc::COLOR_BGR2GRAY)?;
            &self.grey
        };
        let view = GreyView::new(grey)?;
        let mut k = from;
        while k < found.len() {
            let f = &mut found[k];
            let opencv = f.corners_px;
            let start = match refine_edges(&view, &f.corners_px) {
                Some(refined) => {
                    f.corners_px = refined;
                    Start::Settled(refined)
                }
                None => Start::Rough(opencv),
            };
            if self.fit {
                let pattern = self
                    .patterns
                    .iter()
                    .find(|p| p.id == f.id)
                    .expect("drawn above");
                match self.fits.fitted_corners(
                    f.id,
                    &view,
                    pattern,
                    &start,
                    &opencv,
                    self.lens.as_ref(),
                ) {
                    Ok(corners) => f.corners_px = corners,
                    Err(why) => {
                        // Kept for the caller to log; bounded where nobody takes them.
                        if self.poor.len() >= 64 {
                            self.poor.remove(0);
                        }
                        self.poor.push((f.id, why));
                        found.remove(k);
                        continue;
                    }
                }
            }
            k += 1;
        }
        Ok(())
    }

    /// The markers dropped for a poor fit since the last call, and why.
    pub fn take_poor_fits(&mut self, into: &mut Vec<(u32, PoorFit)>) {
        into.append(&mut self.poor);
    }

    /// The camera's calibration, for the whole-marker fit to draw markers through its lens.
    pub fn set_lens(&mut self, lens: Option<CameraModel>) {
        self.lens = lens;
    }

    pub fn lens(&self) -> Option<&CameraModel> {
        self.lens.as_ref()
    }

    /// The fits kept while markers stood still; the tracked path takes it out to fit the
    /// markers it follows, and puts it back.
    pub fn fit_cache(&mut self) -> &mut FitCache {
        &mut self.fits
    }

    /// Whether corners end on the whole-marker fit (`corner_refinement = "marker"`).
    pub fn fits_markers(&self) -> bool {
        self.fit
    }

    /// Whether corners end on sgloc's edge refinement (`corner_refinement = "edges"`): then a
    /// marker followed by its edges gets the corners a search would.
    pub fn refines_edges(&self) -> bool {
        self.edges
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
        let pixels = unsafe {
            std::slice::from_raw_parts(mat.data(), stride * (height.saturating_sub(1)) + width)
        };
        Ok(Self {
            pixels,
            width,
            height,
            stride,
        })
    }

    pub fn from_slice(pixels: &'a [u8], width: usize, height: usize) -> Self {
        Self {
            pixels,
            width,
            height,
            stride: width,
        }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The grey level of pixel (x, y) (which must be inside).
    #[inline(always)]
    pub fn pixel(&self, x: usize, y: usize) -> f64 {
        f64::from(self.pixels[y * self.stride + x])
    }

    /// Bilinear intensity at (x, y) (pixel centres at integers); `None` outside.
    #[inline]
    fn at(&self, x: f64, y: f64) -> Option<f64> {
        self.contains(x, y).then(|| self.at_inside(x, y))
    }

    #[inline(always)]
    fn contains(&self, x: f64, y: f64) -> bool {
        x >= 0.0 && y >= 0.0 && x <= (self.width - 1) as f64 && y <= (self.height - 1) as f64
    }

    /// `at` for a point known to be inside (`contains`): the edge profiles' inner loop.
    #[inline(always)]
    fn at_inside(&self, x: f64, y: f64) -> f64 {
        // Truncation is the floor here (both are >= 0), and far cheaper: without SSE4.1 in the
        // baseline x86-64 target, `floor` is a libm call, two per sample of every edge profile.
        let (x0, y0) = (x as usize, y as usize);
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let row0 = y0 * self.stride;
        // On the last row or column the weight of the one beyond is 0: read the edge pixel again.
        let dx = usize::from(x0 + 1 < self.width);
        let row1 = if y0 + 1 < self.height {
            row0 + self.stride
        } else {
            row0
        };
        let p = |i: usize| f64::from(self.pixels[i]);
        let top = p(row0 + x0) + (p(row0 + x0 + dx) - p(row0 + x0)) * fx;
        let bottom = p(row1 + x0) + (p(row1 + x0 + dx) - p(row1 + x0)) * fx;
        top + (bottom - top) * fy
    }
}

/// Steps along an edge profile, px.
const PROFILE_STEP: f64 = 0.25;
/// The longest profile: a reach of 4 px each side.
const MAX_PROFILE: usize = 33;
/// Profiles across one edge at most: plenty for a line fit, in a fixed buffer (the tracked
/// path allocates nothing per frame).
const MAX_EDGE_SAMPLES: usize = 96;

/// Where the intensity crosses halfway between the dark inside and the light outside, along
/// the outward normal `n` through `q`: the edge's position to a fraction of a pixel. `reach`
/// bounds the profile so it stays within the marker's border cell and its quiet zone.
fn edge_crossing(view: &GreyView, q: [f64; 2], n: [f64; 2], reach: f64) -> Option<[f64; 2]> {
    let steps = ((2.0 * reach / PROFILE_STEP).round() as usize).min(MAX_PROFILE - 1);
    let mut profile = [(0.0, 0.0); MAX_PROFILE];
    // A straight profile is inside the image when both its ends are: one check for all of it.
    let last = -reach + steps as f64 * PROFILE_STEP;
    if !(view.contains(q[0] - n[0] * reach, q[1] - n[1] * reach)
        && view.contains(q[0] + n[0] * last, q[1] + n[1] * last))
    {
        return None;
    }
    for (k, slot) in profile.iter_mut().enumerate().take(steps + 1) {
        let s = -reach + k as f64 * PROFILE_STEP;
        *slot = (s, view.at_inside(q[0] + n[0] * s, q[1] + n[1] * s));
    }
    let profile = &profile[..=steps];
    let end = (0.75 / PROFILE_STEP) as usize + 1;
    let dark = profile[..end].iter().map(|p| p.1).sum::<f64>() / end as f64;
    let light = profile[profile.len() - end..]
        .iter()
        .map(|p| p.1)
        .sum::<f64>()
        / end as f64;
    if light - dark < 12.0 {
        return None; // no edge here: covered, or too little contrast
    }
    let mid = (dark + light) / 2.0;
    let k = profile
        .windows(2)
        .position(|w| w[0].1 < mid && w[1].1 >= mid)?;
    // One crossing only: a second edge in the profile means it is not a clean marker edge.
    if profile[k + 1..]
        .windows(2)
        .any(|w| w[0].1 >= mid && w[1].1 < mid)
    {
        return None;
    }
    let (a, b) = (profile[k], profile[k + 1]);
    let s = a.0 + (mid - a.1) / (b.1 - a.1) * (b.0 - a.0);
    Some([q[0] + n[0] * s, q[1] + n[1] * s])
}

/// A line through `points` by total least squares: (centroid, unit direction, rms distance).
fn fit_line(points: &[[f64; 2]]) -> Option<([f64; 2], [f64; 2], f64)> {
    if points.len() < 5 {
        return None;
    }
    let n = points.len() as f64;
    let c = [
        points.iter().map(|p| p[0]).sum::<f64>() / n,
        points.iter().map(|p| p[1]).sum::<f64>() / n,
    ];
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let d = [angle.cos(), angle.sin()];
    let rms = (points
        .iter()
        .map(|p| ((p[0] - c[0]) * -d[1] + (p[1] - c[1]) * d[0]).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    Some((c, d, rms))
}

/// One pass over a marker's outer edges from its `current` corners: each edge located along
/// profiles across it (at least `min_found` of them must find it) and a line fitted, the
/// corners taken where adjacent lines meet.
fn edge_pass(view: &GreyView, current: &[[f64; 2]; 4], min_found: f64) -> Option<[[f64; 2]; 4]> {
    let centre = [
        current.iter().map(|c| c[0]).sum::<f64>() / 4.0,
        current.iter().map(|c| c[1]).sum::<f64>() / 4.0,
    ];
    let mut lines = [([0.0; 2], [0.0; 2]); 4];
    let mut points = [[0.0; 2]; MAX_EDGE_SAMPLES];
    for (k, line) in lines.iter_mut().enumerate() {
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
        let samples = ((len * 0.7).round().max(8.0) as usize).min(MAX_EDGE_SAMPLES);
        let mut found = 0;
        for i in 0..samples {
            let f = 0.15 + 0.7 * (i as f64 + 0.5) / samples as f64;
            if let Some(p) = edge_crossing(
                view,
                [p0[0] + t[0] * len * f, p0[1] + t[1] * len * f],
                n,
                reach,
            ) {
                points[found] = p;
                found += 1;
            }
        }
        if (found as f64) < min_found * samples as f64 {
            return None;
        }
        let (c, d, rms) = fit_line(&points[..found])?;
        if rms > 0.5 {
            return None;
        }
        *line = (c, d);
    }
    let mut corners = [[0.0; 2]; 4];
    for (k, corner) in corners.iter_mut().enumerate() {
        // Corner k joins the edge ending at it (k − 1) and the one starting at it (k).
        let (a, b) = (lines[(k + 3) % 4], lines[k]);
        let det = a.1[0] * -b.1[1] + b.1[0] * a.1[1];
        if det.abs() < 1e-6 {
            return None;
        }
        let (rx, ry) = (b.0[0] - a.0[0], b.0[1] - a.0[1]);
        let s = (rx * -b.1[1] + b.1[0] * ry) / det;
        *corner = [a.0[0] + a.1[0] * s, a.0[1] + a.1[1] * s];
    }
    Some(corners)
}

fn corner_distance(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
    (0..4)
        .map(|k| (a[k][0] - b[k][0]).hypot(a[k][1] - b[k][1]))
        .fold(0.0, f64::max)
}

/// Edge passes from `start` until the corners settle (the lines' fixed point, whatever the
/// start: full-frame and tracked detection end on the same corners); `None` if a pass fails,
/// they do not settle, or a corner ends more than `max_move_px` from `start`.
fn settle_edges(
    view: &GreyView,
    start: &[[f64; 2]; 4],
    min_found: f64,
    max_move_px: f64,
) -> Option<[[f64; 2]; 4]> {
    const SETTLED_PX: f64 = 5e-3;
    const MAX_PASSES: usize = 8;
    let mut current = *start;
    for _ in 0..MAX_PASSES {
        let next = edge_pass(view, &current, min_found)?;
        let change = corner_distance(&next, &current);
        current = next;
        if corner_distance(&current, start) > max_move_px {
            return None;
        }
        if change < SETTLED_PX {
            return Some(current);
        }
    }
    // Still moving after the last pass: only a hundredth of a pixel is close enough.
    (corner_distance(&edge_pass(view, &current, min_found)?, &current) < 1e-2).then_some(current)
}

/// Refines a marker's four corners (OpenCV order, clockwise in the image) from its outer
/// edges; `None` when an edge cannot be measured (the caller keeps the corners it had).
/// A refinement that moves a corner by more than 2.5 px is not one: OpenCV's sub-pixel step
/// sometimes leaves a corner where the contour put it, on the pixel grid (1.3 px off on a
/// 40 px marker at 45 degrees in the default session's first frame), which 1.5 px did not
/// leave room to correct; the next edge, a cell in, is more than 4 px away at 24 px markers.
pub fn refine_edges(view: &GreyView, corners: &[[f64; 2]; 4]) -> Option<[[f64; 2]; 4]> {
    settle_edges(view, corners, 0.5, 2.5)
}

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

/// Follows a marker from `predicted` corners by its edges alone, without a search: edge passes
/// until the corners settle (at most `max_move_px` from the prediction), then its cells must
/// read as `pattern`. Nearly every profile must find its edge (a cable over an edge fails the
/// marker, which is then searched for as OpenCV finds markers).
pub fn track_edges(
    view: &GreyView,
    predicted: &[[f64; 2]; 4],
    pattern: &MarkerPattern,
    max_move_px: f64,
) -> Option<[[f64; 2]; 4]> {
    let corners = settle_edges(view, predicted, 0.9, max_move_px)?;
    pattern.matches(view, &corners).then_some(corners)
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
