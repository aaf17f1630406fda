//! What the localisation stages are configured with besides their own knobs: the robot model,
//! the tube sheet and the plant's numbering, declared once for the run in the pipeline's
//! `[site]` table (every stage reads the same; `sgloc_geometry::site` reads it, for the
//! simulator's scenarios too), and the camera, which the stages that need it name in their
//! `params`.

use serde::Deserialize;
use sgloc_geometry::numbering::TubeNames;
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::site::{SiteError, SiteSpec};
use sgloc_geometry::{CameraModel, TubeSheet};
use sgloc_runtime::config::{FieldError, PipelineConfig};

/// The pipeline's `[site]` table, its paths relative to the pipeline file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(transparent)]
pub struct SiteParams(pub SiteSpec);

/// The run's site, read from the pipeline's `[site]` table: refused naming the field
/// (`site.sheet.lattice.pitch_mm`) when the table is not a site.
pub fn site_of(config: &PipelineConfig) -> Result<SiteParams, FieldError> {
    serde_path_to_error::deserialize(toml::Value::Table(config.site.clone())).map_err(|e| {
        let path = e.path().to_string();
        let field = if path == "." {
            "site".to_owned()
        } else {
            format!("site.{path}")
        };
        FieldError::new(field, e.into_inner().message().to_owned())
    })
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn config(site: &str) -> PipelineConfig {
        let text = format!(
            "{site}\n[stages.capture]\nexe = \"sgloc-capture\"\noutputs = {{ frames = \"cam0/frames\" }}\n"
        );
        PipelineConfig::parse(Path::new("conf/pipeline.toml"), &text).unwrap()
    }

    #[test]
    fn the_runs_site_is_read_from_its_table() {
        let site = site_of(&config(
            "[site]\nsheet = \"map.csv\"\nsheet_pitch_mm = 25.0\n",
        ))
        .unwrap();
        assert_eq!(
            site.sheet,
            sgloc_geometry::site::SheetSource::Named("map.csv".into())
        );
        // No [site]: the paper's robot on Hualong One.
        let default = site_of(&config("")).unwrap();
        assert!(default
            .sheet(&config(""))
            .unwrap()
            .lattice()
            .is_some_and(|l| (l.pitch_mm - 25.0).abs() < 1e-9));
    }

    #[test]
    fn a_site_that_is_not_one_is_refused_naming_the_field() {
        let e = site_of(&config("[site]\nsheeet = \"map.csv\"\n")).unwrap_err();
        assert!(
            e.field.starts_with("site") && e.message.contains("sheeet"),
            "{e}"
        );
        let e = site_of(&config("[site]\nsheet_pitch_mm = \"wide\"\n")).unwrap_err();
        assert_eq!(e.field, "site.sheet_pitch_mm", "{e}");
    }
}
