//! What the localisation stages are configured with besides their own knobs: the robot model
//! and the tube sheet, declared once for the run in the pipeline's `[site]` table (every stage
//! reads the same), and the camera, which the stages that need it name in their `params`.

use crate::config::PipelineConfig;
use serde::Deserialize;
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::tubesheet::{hualong_one, TubeMap};
use sgloc_geometry::{CameraModel, TubeSheet};

/// The robot and the sheet: the pipeline's `[site]` table.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteParams {
    /// `"paper_default"` (the paper's robot as sgloc models it) or a robot TOML file
    /// (`sgloc_geometry::robot::RobotModel`'s fields).
    #[serde(default = "SiteParams::default_robot")]
    pub robot: String,
    /// `"hualong_one"` (the built-in lattice) or a plant's tube-map CSV (`row,col,x_mm,y_mm[,status]`).
    #[serde(default = "SiteParams::default_sheet")]
    pub sheet: String,
    /// Pitch of a tube-map CSV, mm.
    #[serde(default = "SiteParams::default_pitch")]
    pub sheet_pitch_mm: f64,
}

impl SiteParams {
    pub fn default_robot() -> String {
        "paper_default".into()
    }
    pub fn default_sheet() -> String {
        "hualong_one".into()
    }
    pub fn default_pitch() -> f64 {
        25.0
    }
}

impl Default for SiteParams {
    fn default() -> Self {
        Self { robot: Self::default_robot(), sheet: Self::default_sheet(), sheet_pitch_mm: Self::default_pitch() }
    }
}

/// Errors name the field (`robot`, `sheet`, `camera`) and the file.
pub type FieldError = (String, String);

impl SiteParams {
    pub fn robot(&self, config: &PipelineConfig) -> Result<RobotModel, FieldError> {
        let robot = if self.robot == "paper_default" {
            RobotModel::paper_default()
        } else {
            let path = config.resolve(&self.robot);
            let text = std::fs::read_to_string(&path).map_err(|e| ("site.robot".to_owned(), format!("{}: {e}", path.display())))?;
            toml::from_str::<RobotModel>(&text).map_err(|e| ("site.robot".to_owned(), format!("{}: {e}", path.display())))?
        };
        robot.validate().map_err(|e| ("site.robot".to_owned(), format!("{}: {e}", self.robot)))?;
        Ok(robot)
    }

    pub fn sheet(&self, config: &PipelineConfig) -> Result<TubeSheet, FieldError> {
        if self.sheet == "hualong_one" {
            return Ok(TubeSheet::Lattice(hualong_one()));
        }
        if self.sheet_pitch_mm.is_nan() || self.sheet_pitch_mm <= 0.0 {
            return Err(("site.sheet_pitch_mm".into(), "must be > 0".into()));
        }
        let path = config.resolve(&self.sheet);
        TubeMap::load(&path, self.sheet_pitch_mm).map(TubeSheet::Map).map_err(|e| ("site.sheet".to_owned(), e.to_string()))
    }
}

/// The calibrated camera (OpenCV or ROS YAML, as `sgloc calibrate-intrinsics` writes it).
pub fn load_camera(config: &PipelineConfig, field: &str, path: &str) -> Result<CameraModel, FieldError> {
    let resolved = config.resolve(path);
    CameraModel::load(&resolved).map_err(|e| (field.to_owned(), e.to_string()))
}
