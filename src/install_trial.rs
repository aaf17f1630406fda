//! A scene's install as operators would meet it, tried on the frame the install is entered on
//! through the stages' own cores (marker detection, the sheet's registration, the extrinsics'
//! install check) with the pipeline's settings: the install from the sheet alone, and every
//! wrong entry an operator could make by one tube (the whole pattern one step each way along
//! the rows, the columns and the diagonal, the other leg, each claw alone one tube off). The
//! whole pipeline does the same (the localization tests and the wrong-entry table of
//! `docs/results.md` run it); this is how a campaign tries 25 entries a scene in a second.
//! The truth (the scene's true install) is read here only to score.

use anyhow::{anyhow, Context as _, Result};
use nalgebra::Point2;
use serde::Serialize;
use sgloc_domain::site::site_of;
use sgloc_extrinsics::core::{ExtrinsicsCore, FrameInput};
use sgloc_extrinsics::install::SheetFix;
use sgloc_extrinsics::ExtrinsicsParams;
use sgloc_geometry::{CameraModel, TubeId};
use sgloc_msgs::{InstallVerdict, SheetState};
use sgloc_runtime::{FieldError, PipelineConfig};
use std::path::Path;

/// What the install from the sheet alone gave.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FromSheet {
    /// Installed, every claw in its true tube.
    Right,
    /// Installed with a claw in a wrong tube.
    Wrong,
    /// The registration was only relative: nothing installed, said so.
    RelativeOnly,
    /// No registration, or fewer than three claws' markers seen.
    NoAnswer,
}

/// One wrong entry and its answer.
#[derive(Debug, Clone, Serialize)]
pub struct EntryAnswer {
    /// What was mistyped (`pattern +1 rows +0 cols`, `claw 3 +0 rows -1 cols`, `other leg`).
    pub entry: String,
    pub refused: bool,
    /// The verdict's name, or why `set_install` refused it at once (not a tube, plugged).
    pub answer: String,
}

/// A scene's install trial.
#[derive(Debug, Clone, Serialize)]
pub struct InstallTrial {
    /// The sheet's registration on the install frame (`absolute`, `relative`, `failed`).
    pub sheet_state: String,
    /// What the install frame shows of the field (from the truth): whether any of it is beyond
    /// the tube field (its outline, the divider lane), the lens, and how wide a strip of the
    /// sheet the image's middle row spans, mm.
    pub outline_in_view: bool,
    pub hfov_deg: f64,
    pub view_width_mm: f64,
    /// The sheet's camera centre against the truth's on that frame, mm (absolute only).
    pub sheet_camera_error_mm: Option<f64>,
    /// The install solve's camera centre (the markers') against the truth's, mm.
    pub marker_camera_error_mm: Option<f64>,
    pub install_from_sheet: FromSheet,
    /// The true entry's verdict (`verified`, `unverified`, or a refusal: a defect).
    pub true_entry: String,
    pub wrong_entries_tried: u32,
    pub wrong_entries_refused: u32,
    /// The wrong entries that were not refused.
    pub accepted: Vec<EntryAnswer>,
}

/// The wrong entries of one true install: (what was mistyped, the entry).
pub fn wrong_entries(truth: &[(u32, TubeId)]) -> Vec<(String, Vec<(u32, TubeId)>)> {
    let moved = |rows: i32, cols: i32| {
        truth
            .iter()
            .map(|(c, t)| {
                (
                    *c,
                    TubeId {
                        row: t.row + rows,
                        col: t.col + cols,
                    },
                )
            })
            .collect::<Vec<_>>()
    };
    let mut out = Vec::new();
    for (rows, cols) in [
        (1, 0),
        (-1, 0),
        (0, 2),
        (0, -2),
        (0, 1),
        (0, -1),
        (1, 1),
        (-1, -1),
    ] {
        out.push((
            format!("pattern {rows:+} rows {cols:+} cols"),
            moved(rows, cols),
        ));
    }
    out.push((
        "other leg".to_owned(),
        truth
            .iter()
            .map(|(c, t)| {
                (
                    *c,
                    TubeId {
                        row: -t.row,
                        col: t.col,
                    },
                )
            })
            .collect(),
    ));
    for (claw, _) in truth {
        for (rows, cols) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
            let entry = truth
                .iter()
                .map(|(c, t)| {
                    if c == claw {
                        (
                            *c,
                            TubeId {
                                row: t.row + rows,
                                col: t.col + cols,
                            },
                        )
                    } else {
                        (*c, *t)
                    }
                })
                .collect();
            out.push((format!("claw {claw} {rows:+} rows {cols:+} cols"), entry));
        }
    }
    out
}

/// How the pipeline answered an entry on the frame.
enum Answer {
    /// Refused as it was entered (not a tube of the site, a plugged one).
    RefusedAsEntered(String),
    Verdict(InstallVerdict),
    /// No answer yet: the entry waits (fewer than three of its claws' markers seen).
    Waiting(String),
}

impl Answer {
    fn refused(&self) -> bool {
        match self {
            Answer::RefusedAsEntered(_)
            | Answer::Verdict(
                InstallVerdict::RefusedBySheet
                | InstallVerdict::RefusedResidual
                | InstallVerdict::RefusedByPattern,
            ) => true,
            Answer::Verdict(
                InstallVerdict::Verified
                | InstallVerdict::Unverified
                | InstallVerdict::Proposed
                | InstallVerdict::SheetCannotSay,
            )
            | Answer::Waiting(_) => false,
        }
    }

    fn describe(&self) -> String {
        match self {
            Answer::RefusedAsEntered(why) => format!("refused as entered: {why}"),
            Answer::Verdict(v) => v.name().to_owned(),
            Answer::Waiting(why) => format!("waiting: {why}"),
        }
    }
}

/// The camera centre of a `camera_from_world`, mm.
fn centre(pose: &sgloc_geometry::Pose) -> nalgebra::Vector3<f64> {
    pose.inverse().translation
}

/// Tries scene `scenario`'s install on its first frame under `config` (the pipeline the scene
/// plays with: its site, its stages' settings, the scene's calibrated camera).
pub fn trial(config_path: &Path, scenario: &Path) -> Result<InstallTrial> {
    let config = PipelineConfig::load(config_path).map_err(|e| anyhow!("{e}"))?;
    let field = |e: FieldError| anyhow!("{}: {e}", config_path.display());
    let site = site_of(&config).map_err(field)?;
    let sheet = site.sheet(&config).map_err(field)?;
    let robot = site.robot(&config).map_err(field)?;
    let ext_params: ExtrinsicsParams = config
        .stage_params("extrinsics")
        .map_err(|e| anyhow!("{e}"))?;
    let mut detect_params: sgloc_detect::DetectParams =
        config.stage_params("detect").map_err(|e| anyhow!("{e}"))?;
    // One frame on its own: searched whole.
    detect_params.mode = sgloc_detect::DetectMode::Full;
    let camera = CameraModel::load(&config.resolve(&ext_params.camera))
        .map_err(|e| anyhow!("{}: {e}", ext_params.camera))?;

    let cached = sgloc_sim::dataset::CachedSession::new(sgloc_sim::Simulator::load(scenario)?);
    let (pgm, truth, _) = cached.frame_image(0)?;
    let image = opencv::imgcodecs::imdecode(
        &opencv::core::Vector::<u8>::from_slice(&pgm),
        opencv::imgcodecs::IMREAD_GRAYSCALE,
    )
    .context("the install frame does not decode")?;
    let truth_pose = sgloc_geometry::Pose::from_rvec_tvec(
        truth.camera_from_world.rvec.into(),
        truth.camera_from_world.tvec.into(),
    );
    let true_centre = centre(&truth_pose);
    let true_install: Vec<(u32, TubeId)> = cached
        .sim
        .scenario()
        .install
        .tubes
        .iter()
        .enumerate()
        .map(|(i, t)| {
            (
                i as u32 + 1,
                TubeId {
                    row: t[0],
                    col: t[1],
                },
            )
        })
        .collect();

    let (outline_in_view, view_width_mm) = view_of_field(&cached.sim, &truth_pose);
    let hfov_deg = cached.sim.scenario().camera.hfov_deg;
    let core = sgloc_sheet::core_from_config(&config, camera.clone())?;
    let outcome = core.frame(&image)?;
    let fix = outcome.camera_from_world.map(|camera_from_world| SheetFix {
        camera_from_world,
        state: outcome.state,
        fits: outcome.fits,
        sequence: 0,
        capture_time_ns: 0,
    });
    let sheet_camera_error_mm = fix
        .filter(|f| f.state == SheetState::Absolute)
        .map(|f| (centre(&f.camera_from_world) - true_centre).norm());

    let lens = detect_params.camera.is_some().then(|| camera.clone());
    let mut detection = sgloc_detect::Detection::new(&detect_params, lens)?;
    let mut found = sgloc_detect::FrameDetection::default();
    detection.detect(&image, &mut found)?;
    let markers: Vec<(u32, [Point2<f64>; 4])> = found
        .found
        .iter()
        .map(|f| (f.id, f.corners_px.map(|c| Point2::new(c[0], c[1]))))
        .collect();
    let input = FrameInput {
        sequence: 0,
        capture_time_ns: 0,
        markers,
        anchored_mask: Some((1 << robot.claws.len()) - 1),
        gait: Vec::new(),
    };

    let fresh = || {
        let mut ext = ExtrinsicsCore::new(
            camera.clone(),
            robot.clone(),
            sheet.clone(),
            sgloc_extrinsics::settings(&ext_params, true),
        );
        if let Some(fix) = fix {
            ext.set_sheet(fix);
        }
        ext
    };
    let answer = |entry: &[(u32, TubeId)]| -> (Answer, Option<sgloc_geometry::Pose>) {
        let mut ext = fresh();
        if let Err(why) = ext.set_install(entry.to_vec()) {
            return (Answer::RefusedAsEntered(why.to_string()), None);
        }
        let out = ext.frame(&input);
        let answer = match out
            .install_check
            .and_then(|c| InstallVerdict::from_u32(c.verdict))
        {
            Some(verdict) => Answer::Verdict(verdict),
            None => Answer::Waiting(
                out.changes
                    .first()
                    .map_or_else(String::new, |c| c.message.clone()),
            ),
        };
        (answer, ext.current().map(|c| c.camera_from_world))
    };

    let (true_answer, installed) = answer(&true_install);
    let marker_camera_error_mm = installed.map(|p| (centre(&p) - true_centre).norm());

    let mut from_sheet = fresh();
    from_sheet.set_install_from_sheet(false);
    let out = from_sheet.frame(&input);
    let install_from_sheet = match out
        .install_check
        .and_then(|c| InstallVerdict::from_u32(c.verdict))
    {
        Some(InstallVerdict::Verified | InstallVerdict::Unverified) => {
            let known = from_sheet.known_install();
            if !known.is_empty() && known.iter().all(|k| true_install.contains(k)) {
                FromSheet::Right
            } else {
                FromSheet::Wrong
            }
        }
        Some(InstallVerdict::SheetCannotSay) => FromSheet::RelativeOnly,
        Some(
            InstallVerdict::Proposed
            | InstallVerdict::RefusedBySheet
            | InstallVerdict::RefusedResidual
            | InstallVerdict::RefusedByPattern,
        )
        | None => FromSheet::NoAnswer,
    };

    let entries = wrong_entries(&true_install);
    let mut accepted = Vec::new();
    let mut refused = 0;
    for (what, entry) in &entries {
        let (answer, _) = answer(entry);
        if answer.refused() {
            refused += 1;
        } else {
            accepted.push(EntryAnswer {
                entry: what.clone(),
                refused: false,
                answer: answer.describe(),
            });
        }
    }
    Ok(InstallTrial {
        sheet_state: match outcome.registration {
            Some(_) => outcome.state.name().to_owned(),
            None => "failed".to_owned(),
        },
        outline_in_view,
        hfov_deg,
        view_width_mm,
        sheet_camera_error_mm,
        marker_camera_error_mm,
        install_from_sheet,
        true_entry: true_answer.describe(),
        wrong_entries_tried: entries.len() as u32,
        wrong_entries_refused: refused,
        accepted,
    })
}

/// Where the true camera's pixel meets the sheet, mm.
fn on_sheet(
    camera: &CameraModel,
    camera_from_world: &sgloc_geometry::Pose,
    px: &Point2<f64>,
) -> Option<Point2<f64>> {
    sgloc_geometry::pose::pixel_on_plane(camera, camera_from_world, px, 0.0)
        .ok()
        .map(|p| p.xy())
}

/// Whether the true view holds any of the sheet beyond the tube field (a pixel of a 32x18 grid
/// that meets the sheet more than a pitch from every tube: the outline's rim, the lane), and
/// the width of the sheet the image's middle row spans, mm.
fn view_of_field(
    sim: &sgloc_sim::Simulator,
    camera_from_world: &sgloc_geometry::Pose,
) -> (bool, f64) {
    let camera = &sim.session.world.camera.model;
    let field = sim.session.world.sheet.lattice.without_exclusions();
    let (w, h) = (camera.width_px as f64, camera.height_px as f64);
    let mut outside = false;
    for i in 0..32 {
        for j in 0..18 {
            let px = Point2::new((i as f64 + 0.5) * w / 32.0, (j as f64 + 0.5) * h / 18.0);
            if let Some(p) = on_sheet(camera, camera_from_world, &px) {
                outside |= field
                    .snap(&p)
                    .is_none_or(|s| s.distance_mm > field.pitch_mm);
            }
        }
    }
    let ends = [Point2::new(0.0, h / 2.0), Point2::new(w, h / 2.0)]
        .map(|px| on_sheet(camera, camera_from_world, &px));
    let width = match ends {
        [Some(a), Some(b)] => (a - b).norm(),
        _ => f64::NAN,
    };
    (outside, width)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every wrong entry differs from the truth, each once: the pattern one step each way along
    /// the rows, the columns (one and two columns on a triangular pitch) and the diagonal, the
    /// other leg, and each claw alone one tube off each way.
    #[test]
    fn the_wrong_entries_are_every_one_tube_mistake_once() {
        let truth: Vec<(u32, TubeId)> = [(1, 41, 43), (2, 41, 25), (3, 36, 25), (4, 36, 43)]
            .iter()
            .map(|&(c, row, col)| (c, TubeId { row, col }))
            .collect();
        let entries = wrong_entries(&truth);
        assert_eq!(entries.len(), 8 + 1 + 16);
        for (what, entry) in &entries {
            assert_ne!(entry, &truth, "{what}");
            assert_eq!(entry.len(), 4, "{what}");
        }
        let distinct: std::collections::HashSet<Vec<(u32, i32, i32)>> = entries
            .iter()
            .map(|(_, e)| e.iter().map(|(c, t)| (*c, t.row, t.col)).collect())
            .collect();
        assert_eq!(distinct.len(), entries.len());
        let (_, one) = entries
            .iter()
            .find(|(w, _)| w == "claw 3 +0 rows -1 cols")
            .unwrap();
        assert_eq!(
            one.iter()
                .filter(|(c, t)| truth.contains(&(*c, *t)))
                .count(),
            3
        );
    }
}
