//! ArUco detection with OpenCV 4.6's contrib module (`opencv::aruco`), no IPC.

use crate::edges::refine_edges;
use crate::grey::GreyView;
use crate::marker_fit::{FitCache, PoorFit, Start};
use crate::pattern::MarkerPattern;
use crate::tracker::Region;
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
