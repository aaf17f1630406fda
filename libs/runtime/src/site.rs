//! What the localisation stages are configured with besides their own knobs: the robot model,
//! the tube sheet and the plant's numbering, declared once for the run in the pipeline's
//! `[site]` table (every stage reads the same; `sgloc_geometry::site` reads it, for the
//! simulator's scenarios too), and the camera, which the stages that need it name in their
//! `params`.

use crate::config::{FieldError, PipelineConfig};
use serde::Deserialize;
use sgloc_geometry::numbering::TubeNames;
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::site::{SiteError, SiteSpec};
use sgloc_geometry::{CameraModel, TubeSheet};

/// The pipeline's `[site]` table, its paths relative to the pipeline file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(transparent)]
pub struct SiteParams(pub SiteSpec);

impl std::ops::Deref for SiteParams {
    type Target = SiteSpec;
    fn deref(&self) -> &SiteSpec {
        &self.0
    }
}

// Errors name the field (`site.robot`, `site.sheet`, `camera`) and the file.
fn field_error(e: SiteError) -> FieldError {
    FieldError::new(e.field, e.message)
}

impl SiteParams {
    pub fn robot(&self, config: &PipelineConfig) -> Result<RobotModel, FieldError> {
        self.0
            .robot_from(&|p: &str| config.resolve(p))
            .map_err(field_error)
    }

    pub fn sheet(&self, config: &PipelineConfig) -> Result<TubeSheet, FieldError> {
        self.0
            .sheet_from(&|p: &str| config.resolve(p))
            .map_err(field_error)
    }

    /// The plant's names of the sheet's tubes.
    pub fn names(&self, sheet: &TubeSheet) -> Result<TubeNames, FieldError> {
        self.0.names_for(sheet).map_err(field_error)
    }
}

/// The calibrated camera (OpenCV or ROS YAML, as `sgloc calibrate-intrinsics` writes it).
pub fn load_camera(
    config: &PipelineConfig,
    field: &str,
    path: &str,
) -> Result<CameraModel, FieldError> {
    let resolved = config.resolve(path);
    CameraModel::load(&resolved).map_err(|e| FieldError::new(field, e.to_string()))
}
