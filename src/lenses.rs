//! `sgloc lenses`: how the lenses of a family calibrate. Each scene's lens (drawn as the family
//! draws its scenes) is calibrated on its rendered chessboard views exactly as a campaign
//! calibrates it: the lens model chosen by held-out views. Only the scoring here reads the true
//! camera: how far the calibrated camera images the true camera's rays, over the whole image
//! (the views' boards do not reach its corners, where a model can still be wrong).

use crate::corners::ErrorStats;
use anyhow::{Context as _, Result};
use serde::{Deserialize, Serialize};
use sgloc_geometry::CameraModel;
use std::path::{Path, PathBuf};

pub const LENSES_VERSION: &str = "sgloc/lenses/v1";

pub struct LensOptions {
    pub family: PathBuf,
    pub first: u32,
    pub lenses: u32,
    pub json: Option<PathBuf>,
}

/// One lens model's figures on a lens's views.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrialRow {
    pub model: String,
    pub held_out_px: Option<f64>,
    pub fit_px: Option<f64>,
    /// Why the model could not be solved or held out (empty when it was).
    pub failed: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum LensOutcome {
    Calibrated {
        model: String,
        /// OpenCV's figure: RMS reprojection error over all views' corners.
        rms_px: f64,
        trials: Vec<TrialRow>,
        /// |calibrated − true| image of the true camera's rays, on a grid over the whole image.
        image_error: ErrorStats,
        /// The same after the camera rotation that best explains it (a principal point off by a
        /// pixel is such a rotation): what the extrinsics, solved on the markers, cannot take up.
        unabsorbed_error: ErrorStats,
    },
    /// The calibration refused the views: its message.
    Refused { reason: String },
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LensRow {
    pub scene: u32,
    pub width_px: u32,
    pub height_px: u32,
    /// The true lens's projection: `standard` or `fisheye`.
    pub lens: String,
    pub hfov_deg: f64,
    /// The true lens's OpenCV coefficients (its model's).
    pub distortion: Vec<f64>,
    /// The views' JPEG quality (0: lossless).
    pub jpeg_quality: u32,
    pub views: u32,
    pub views_found: u32,
    pub result: LensOutcome,
    pub seconds: f64,
}

/// The lenses of a bin of the family's range.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LensBin {
    pub bin: String,
    pub lenses: usize,
    pub calibrated: usize,
    pub rms_p50_px: f64,
    pub rms_max_px: f64,
    /// The worst image error's p99 over the bin's calibrated lenses, px: as calibrated, and
    /// what the extrinsics cannot take up.
    pub image_p99_max_px: f64,
    pub unabsorbed_p99_max_px: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LensReport {
    pub version: String,
    pub family: String,
    pub rows: Vec<LensRow>,
    pub bins: Vec<LensBin>,
}

/// How far `calibrated` images the true camera's rays over the whole image: as it stands, and
/// after the rotation that best explains the difference.
pub fn image_errors(truth: &CameraModel, calibrated: &CameraModel) -> (ErrorStats, ErrorStats) {
    let (raw, unabsorbed) = sgloc_geometry::camera::imaging_errors(truth, calibrated);
    (ErrorStats::of(raw), ErrorStats::of(unabsorbed))
}

fn row(family: &crate::family::Family, index: u32, dir: &Path) -> Result<LensRow> {
    let started = std::time::Instant::now();
    let scene = family.draw(index, dir)?;
    let sim = sgloc_sim::Simulator::load(&scene.path)?;
    let c = &sim.scenario().camera;
    let lens = match c.lens {
        sgloc_sim::scenario::Lens::Standard => "standard",
        sgloc_sim::scenario::Lens::Fisheye => "fisheye",
    };
    let (width_px, height_px, hfov_deg, distortion) =
        (c.width_px, c.height_px, c.hfov_deg, c.distortion.clone());
    let (jpeg_quality, views) = (
        sim.scenario().render.jpeg_quality,
        sim.scenario().calibration.views,
    );
    let truth = sim.session.world.camera.model.clone();
    let cached = sgloc_sim::dataset::CachedSession::new(sim);
    let (result, views_found) =
        match crate::harness::calibrate_views(&cached, &dir.join(format!("views-{index}"))) {
            Ok((calibration, _)) => {
                let trials = calibration
                    .trials
                    .iter()
                    .map(|t| match t {
                        Ok(t) => TrialRow {
                            model: t.model.name().into(),
                            held_out_px: t.held_out_px,
                            fit_px: Some(t.fit_px),
                            failed: String::new(),
                        },
                        Err((model, why)) => TrialRow {
                            model: model.name().into(),
                            held_out_px: None,
                            fit_px: None,
                            failed: why.clone(),
                        },
                    })
                    .collect();
                let found = calibration.per_view_px.len() as u32;
                let (image_error, unabsorbed_error) = image_errors(&truth, &calibration.camera);
                (
                    LensOutcome::Calibrated {
                        model: calibration.camera.distortion.model().name().into(),
                        rms_px: calibration.avg_reprojection_error_px,
                        trials,
                        image_error,
                        unabsorbed_error,
                    },
                    found,
                )
            }
            Err(e) => (
                LensOutcome::Refused {
                    reason: format!("{e:#}"),
                },
                0,
            ),
        };
    Ok(LensRow {
        scene: index,
        width_px,
        height_px,
        lens: lens.into(),
        hfov_deg,
        distortion,
        jpeg_quality,
        views,
        views_found,
        result,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// A bin's name and which lenses it holds.
type Bin = (String, Box<dyn Fn(&LensRow) -> bool>);

fn bins(rows: &[LensRow]) -> Vec<LensBin> {
    let k1 = |r: &LensRow| r.distortion.first().copied().unwrap_or(0.0);
    let groups: Vec<Bin> = vec![
        (
            "standard, hfov < 80".into(),
            Box::new(|r: &LensRow| r.lens == "standard" && r.hfov_deg < 80.0),
        ),
        (
            "standard, hfov 80-95".into(),
            Box::new(|r: &LensRow| r.lens == "standard" && (80.0..95.0).contains(&r.hfov_deg)),
        ),
        (
            "standard, hfov >= 95".into(),
            Box::new(|r: &LensRow| r.lens == "standard" && r.hfov_deg >= 95.0),
        ),
        (
            "standard, k1 < -0.25".into(),
            Box::new(move |r: &LensRow| r.lens == "standard" && k1(r) < -0.25),
        ),
        (
            "standard, k1 -0.25..-0.1".into(),
            Box::new(move |r: &LensRow| r.lens == "standard" && (-0.25..-0.1).contains(&k1(r))),
        ),
        (
            "standard, k1 >= -0.1".into(),
            Box::new(move |r: &LensRow| r.lens == "standard" && k1(r) >= -0.1),
        ),
        (
            "fisheye".into(),
            Box::new(|r: &LensRow| r.lens == "fisheye"),
        ),
        (
            "JPEG views".into(),
            Box::new(|r: &LensRow| r.jpeg_quality > 0),
        ),
        ("all".into(), Box::new(|_: &LensRow| true)),
    ];
    groups
        .into_iter()
        .map(|(bin, member)| {
            let members: Vec<&LensRow> = rows.iter().filter(|r| member(r)).collect();
            let mut rms = Vec::new();
            let (mut p99, mut unabsorbed) = (0.0f64, 0.0f64);
            for r in &members {
                match &r.result {
                    LensOutcome::Calibrated {
                        rms_px,
                        image_error,
                        unabsorbed_error,
                        ..
                    } => {
                        rms.push(*rms_px);
                        p99 = p99.max(image_error.p99_px);
                        unabsorbed = unabsorbed.max(unabsorbed_error.p99_px);
                    }
                    LensOutcome::Refused { .. } => {}
                }
            }
            let stats = ErrorStats::of(rms.clone());
            LensBin {
                bin,
                lenses: members.len(),
                calibrated: rms.len(),
                rms_p50_px: stats.p50_px,
                rms_max_px: stats.max_px,
                image_p99_max_px: p99,
                unabsorbed_p99_max_px: unabsorbed,
            }
        })
        .collect()
}

pub fn run(options: &LensOptions) -> Result<LensReport> {
    let family = crate::family::Family::load(&options.family)?;
    let dir = std::env::temp_dir().join(format!("sgloc-lenses-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut rows = Vec::new();
    for index in options.first..options.first + options.lenses {
        let r = row(&family, index, &dir);
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&dir);
                return Err(e.context(format!("{}: scene {index}", options.family.display())));
            }
        };
        eprintln!("sgloc lenses: scene {index}: {}", summary(&r));
        rows.push(r);
    }
    let _ = std::fs::remove_dir_all(&dir);
    let report = LensReport {
        version: LENSES_VERSION.into(),
        family: options.family.display().to_string(),
        bins: bins(&rows),
        rows,
    };
    if let Some(path) = &options.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(report)
}

fn summary(r: &LensRow) -> String {
    let lens = format!(
        "{}x{} {} {:.0} deg k1 {:.3}{}",
        r.width_px,
        r.height_px,
        r.lens,
        r.hfov_deg,
        r.distortion.first().copied().unwrap_or(0.0),
        if r.jpeg_quality > 0 {
            format!(" jpeg {}", r.jpeg_quality)
        } else {
            String::new()
        }
    );
    match &r.result {
        LensOutcome::Calibrated { model, rms_px, image_error, unabsorbed_error, .. } => format!(
            "{lens}: {model}, {}/{} views, {rms_px:.3} px RMS; over the image p99 {:.2} px, max {:.2} px; not a rotation: p99 {:.2} px, max {:.2} px ({:.0} s)",
            r.views_found, r.views, image_error.p99_px, image_error.max_px, unabsorbed_error.p99_px, unabsorbed_error.max_px, r.seconds
        ),
        LensOutcome::Refused { reason } => format!("{lens}: refused: {reason}"),
    }
}

pub fn print(report: &LensReport) {
    println!(
        "lens calibration over {} ({} lenses)",
        report.family,
        report.rows.len()
    );
    for r in &report.rows {
        println!("  scene {:>3}: {}", r.scene, summary(r));
    }
    println!(
        "{:<26} {:>6} {:>10} {:>9} {:>9} {:>14} {:>16}",
        "", "lenses", "calibrated", "RMS p50", "RMS max", "image p99 max", "not rotation p99"
    );
    for b in &report.bins {
        println!(
            "{:<26} {:>6} {:>10} {:>9.3} {:>9.3} {:>14.3} {:>16.3}",
            b.bin,
            b.lenses,
            b.calibrated,
            b.rms_p50_px,
            b.rms_max_px,
            b.image_p99_max_px,
            b.unabsorbed_p99_max_px
        );
    }
}
