//! ArUco detection with OpenCV 4.6's contrib module (`opencv::aruco`), no IPC.

use anyhow::{anyhow, Result};
use opencv::aruco;
use opencv::core::{Mat, Point2f, Ptr, Vector};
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
}

impl Detector {
    pub fn new(settings: &DetectorSettings) -> Result<Self> {
        let dictionary = aruco::get_predefined_dictionary_i32(settings.dictionary.opencv_id())?;
        let mut parameters = aruco::DetectorParameters::create()?;
        let method = match settings.corner_refinement {
            CornerRefinement::None => aruco::CORNER_REFINE_NONE,
            CornerRefinement::Subpix => aruco::CORNER_REFINE_SUBPIX,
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
        Ok(Self {
            dictionary,
            parameters,
            corners: Vector::new(),
            ids: Vector::new(),
            rejected: Vector::new(),
        })
    }

    /// Markers in a greyscale or BGR image, in OpenCV's output order.
    pub fn detect(&mut self, image: &Mat) -> Result<Vec<Found>> {
        aruco::detect_markers(
            image,
            &self.dictionary,
            &mut self.corners,
            &mut self.ids,
            &self.parameters,
            &mut self.rejected,
        )?;
        let mut found = Vec::with_capacity(self.ids.len());
        for (id, corners) in self.ids.iter().zip(self.corners.iter()) {
            if corners.len() != 4 {
                return Err(anyhow!("marker {id} came back with {} corners", corners.len()));
            }
            let mut corners_px = [[0.0; 2]; 4];
            for (k, p) in corners.iter().enumerate() {
                corners_px[k] = [f64::from(p.x), f64::from(p.y)];
            }
            found.push(Found { id: id as u32, corners_px });
        }
        Ok(found)
    }

    /// Candidates that looked like markers but did not decode (from the last `detect`).
    pub fn rejected_count(&self) -> usize {
        self.rejected.len()
    }
}
