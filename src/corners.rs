//! `sgloc corners`: how close detected corners come to the truth, by marker size, roll in the
//! image and obliquity. Single markers are rendered by the simulator's renderer and detected
//! as the detect stage detects them: OpenCV's corners (`cornerSubPix`), sgloc's edge fit,
//! and the whole-marker fit it publishes. A marker the fit calls poor is counted apart (the
//! stage drops it), never among the good.

use anyhow::{anyhow, Context as _, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sgloc_detect::detector::{Detector, DetectorSettings};
use sgloc_detect::edges::refine_edges;
use sgloc_detect::grey::GreyView;
use sgloc_detect::marker_fit::{fit_marker, Start};
use sgloc_geometry::{CameraModel, Distortion};
use sgloc_sim::marker_views::{render_marker, MarkerView};
use sgloc_sim::render::RayGrid;
use sgloc_sim::rng::Rng;
use sgloc_sim::scenario::RenderSpec;
use std::path::PathBuf;

pub const CORNERS_VERSION: &str = "sgloc/corners/v1";

pub struct CornerOptions {
    pub views: usize,
    pub seed: u64,
    pub sides_px: Vec<f64>,
    pub max_obliquity_deg: f64,
    pub width_px: u32,
    pub height_px: u32,
    pub hfov_deg: f64,
    pub k1: f64,
    pub json: Option<PathBuf>,
    /// The fit draws markers through the camera's distortion (the detect stage's `camera`).
    pub lens: bool,
}

/// Corner errors of one method over a set of views, px.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ErrorStats {
    pub corners: usize,
    pub p50_px: f64,
    pub p99_px: f64,
    pub max_px: f64,
}

impl ErrorStats {
    pub fn of(mut errors: Vec<f64>) -> Self {
        errors.sort_by(f64::total_cmp);
        let at = |q: f64| {
            if errors.is_empty() {
                0.0
            } else {
                errors[((errors.len() - 1) as f64 * q).round() as usize]
            }
        };
        Self {
            corners: errors.len(),
            p50_px: at(0.5),
            p99_px: at(0.99),
            max_px: errors.last().copied().unwrap_or(0.0),
        }
    }
}

/// One row of the report: the views in a bin.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CornerRow {
    /// What the bin holds ("side 24 px", "obliquity 40-60°", ...).
    pub bin: String,
    pub views: usize,
    /// Views OpenCV did not find the marker in.
    pub missed: usize,
    pub opencv: ErrorStats,
    pub edges: ErrorStats,
    /// The whole-marker fit on the views it calls good.
    pub fitted: ErrorStats,
    /// Views whose fit the detector calls poor (and drops).
    pub poor: usize,
    /// The worst corner of those poor fits, px (what publishing them would have cost).
    pub poor_max_px: f64,
    /// One fit's time, p50, ms (the views are fitted two at a time on the machine's cores).
    pub fit_p50_ms: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CornerReport {
    pub version: String,
    pub camera: String,
    pub rows: Vec<CornerRow>,
}

/// One view's outcome.
struct Outcome {
    view: MarkerView,
    dim: bool,
    found: Option<Errors>,
}

struct Errors {
    opencv: [f64; 4],
    edges: [f64; 4],
    fitted: [f64; 4],
    good: bool,
    fit_ms: f64,
}

fn errors(a: &[[f64; 2]; 4], truth: &[[f64; 2]; 4]) -> [f64; 4] {
    std::array::from_fn(|k| (a[k][0] - truth[k][0]).hypot(a[k][1] - truth[k][1]))
}

pub fn run(options: &CornerOptions) -> Result<CornerReport> {
    let f = f64::from(options.width_px) / 2.0 / (options.hfov_deg.to_radians() / 2.0).tan();
    let distortion = Distortion::Polynomial(sgloc_geometry::Polynomial {
        k1: options.k1,
        ..Default::default()
    });
    let camera = CameraModel::new(
        f,
        f,
        f64::from(options.width_px) / 2.0 - 0.5,
        f64::from(options.height_px) / 2.0 - 0.5,
        distortion,
        options.width_px,
        options.height_px,
    );
    let grid = RayGrid::new(&camera).context("the report's camera")?;
    let dictionary = opencv::aruco::get_predefined_dictionary(
        opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_4X4_50,
    )?;
    let mut rng = Rng::new(options.seed, "corners");
    let views: Vec<(MarkerView, bool, u32)> = (0..options.views)
        .map(|k| {
            let side_px = options.sides_px[k % options.sides_px.len()];
            let margin = 2.5 * side_px;
            let (w, h) = (f64::from(options.width_px), f64::from(options.height_px));
            let view = MarkerView {
                side_px,
                roll_deg: 360.0 * rng.uniform(),
                obliquity_deg: options.max_obliquity_deg * rng.uniform(),
                tilt_axis_deg: 360.0 * rng.uniform(),
                white_level: 0.8,
                centre_px: [
                    margin + (w - 2.0 * margin) * rng.uniform(),
                    margin + (h - 2.0 * margin) * rng.uniform(),
                ],
            };
            (
                view,
                k / options.sides_px.len() % 2 == 1,
                (rng.next_u64() % 50) as u32,
            )
        })
        .collect();
    let textures: Vec<_> = (0..50)
        .map(|id| sgloc_sim::marker_cells(&dictionary, id))
        .collect::<Result<_>>()?;
    let outcomes: Vec<Outcome> = views
        .par_iter()
        .enumerate()
        .map(|(k, &(view, dim, id))| -> Result<Outcome> {
            let (spec, view) = if dim {
                (RenderSpec { read_noise_dn: 4.0, defocus_sigma_px: 0.8, ..RenderSpec::default() }, MarkerView { white_level: 0.35, ..view })
            } else {
                (RenderSpec::default(), view)
            };
            let rendered = render_marker(&camera, &grid, &spec, &textures[id as usize], 45.0, &view, options.seed ^ k as u64)
                .with_context(|| format!("view {k}"))?;
            let settings: DetectorSettings = toml::from_str(
                "dictionary = \"DICT_4X4_50\"\ncorner_refinement = \"subpix\"\ncorner_refinement_win_size = 3\ncorner_refinement_min_accuracy = 0.01",
            )?;
            let mut detector = Detector::new(&settings)?;
            let frame = &rendered.frame;
            let mat = opencv::core::Mat::new_rows_cols_with_data(frame.height as i32, frame.width as i32, &frame.pixels)?.clone_pointee();
            let found = detector.detect(&mat)?;
            let Some(hit) = found.iter().find(|m| m.id == id) else { return Ok(Outcome { view, dim, found: None }) };
            let grey = GreyView::from_slice(&frame.pixels, frame.width, frame.height);
            let settled = refine_edges(&grey, &hit.corners_px);
            let edges = settled.unwrap_or(hit.corners_px);
            let start = settled.map_or(Start::Rough(hit.corners_px), Start::Settled);
            let pattern = detector.patterns(&[id])?.remove(0);
            let started = std::time::Instant::now();
            let fit = fit_marker(&grey, &pattern, &start, options.lens.then_some(&camera));
            let fit_ms = started.elapsed().as_secs_f64() * 1e3;
            let (fitted, good) = match fit {
                Some(fit) => (fit.corners_px, fit.judged(&pattern, &hit.corners_px).is_ok()),
                None => (edges, false),
            };
            Ok(Outcome {
                view,
                dim,
                found: Some(Errors {
                    opencv: errors(&hit.corners_px, &rendered.corners_px),
                    edges: errors(&edges, &rendered.corners_px),
                    fitted: errors(&fitted, &rendered.corners_px),
                    good,
                    fit_ms,
                }),
            })
        })
        .collect::<Result<_>>()?;
    let row = |bin: String, keep: &dyn Fn(&Outcome) -> bool| -> CornerRow {
        let chosen: Vec<&Outcome> = outcomes.iter().filter(|o| keep(o)).collect();
        let found: Vec<&Errors> = chosen.iter().filter_map(|o| o.found.as_ref()).collect();
        let all = |pick: &dyn Fn(&Errors) -> [f64; 4], good_only: bool| {
            ErrorStats::of(
                found
                    .iter()
                    .filter(|e| !good_only || e.good)
                    .flat_map(|e| pick(e))
                    .collect(),
            )
        };
        let poor: Vec<&&Errors> = found.iter().filter(|e| !e.good).collect();
        CornerRow {
            bin,
            views: chosen.len(),
            missed: chosen.len() - found.len(),
            opencv: all(&|e| e.opencv, false),
            edges: all(&|e| e.edges, false),
            fitted: all(&|e| e.fitted, true),
            poor: poor.len(),
            poor_max_px: poor.iter().flat_map(|e| e.fitted).fold(0.0, f64::max),
            fit_p50_ms: {
                let mut t: Vec<f64> = found.iter().map(|e| e.fit_ms).collect();
                t.sort_by(f64::total_cmp);
                t.get(t.len() / 2).copied().unwrap_or(0.0)
            },
        }
    };
    let mut rows = vec![row("all".into(), &|_| true)];
    for &side in &options.sides_px {
        rows.push(row(format!("side {side:.0} px"), &|o| {
            o.view.side_px == side
        }));
    }
    for lo in [0.0, 20.0, 40.0] {
        rows.push(row(format!("obliquity {lo:.0}-{:.0}°", lo + 20.0), &|o| {
            o.view.obliquity_deg >= lo && o.view.obliquity_deg < lo + 20.0
        }));
    }
    for lo in [0.0, 15.0, 30.0] {
        // Roll folded onto 0-45°: a square looks the same turned by 90°.
        let folded = |r: f64| {
            let m = r.rem_euclid(90.0);
            m.min(90.0 - m)
        };
        rows.push(row(format!("roll {lo:.0}-{:.0}°", lo + 15.0), &|o| {
            folded(o.view.roll_deg) >= lo && folded(o.view.roll_deg) < lo + 15.0
        }));
    }
    rows.push(row("dim and blurred".into(), &|o| o.dim));
    let report = CornerReport {
        version: CORNERS_VERSION.into(),
        camera: format!(
            "{}x{}, {:.0}° across, k1 {}",
            options.width_px, options.height_px, options.hfov_deg, options.k1
        ),
        rows,
    };
    if let Some(path) = &options.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(report)
}

pub fn print(report: &CornerReport) {
    println!(
        "corner error against the truth, px (camera {})",
        report.camera
    );
    println!(
        "{:<18} {:>5} {:>6} | {:>13} | {:>13} | {:>13} {:>5} {:>8} {:>7}",
        "",
        "views",
        "missed",
        "opencv p50/99",
        "edges p50/99",
        "fitted p50/99",
        "poor",
        "poor max",
        "fit ms"
    );
    for r in &report.rows {
        println!(
            "{:<18} {:>5} {:>6} | {:>6.3} {:>6.3} | {:>6.3} {:>6.3} | {:>6.3} {:>6.3} {:>5} {:>8.2} {:>7.2}",
            r.bin,
            r.views,
            r.missed,
            r.opencv.p50_px,
            r.opencv.p99_px,
            r.edges.p50_px,
            r.edges.p99_px,
            r.fitted.p50_px,
            r.fitted.p99_px,
            r.poor,
            r.poor_max_px,
            r.fit_p50_ms
        );
    }
}

pub fn parse_sides(text: &str) -> Result<Vec<f64>> {
    text.split(',')
        .map(|s| {
            s.trim()
                .parse::<f64>()
                .map_err(|e| anyhow!("--sides: {s:?}: {e}"))
        })
        .collect::<Result<Vec<_>>>()
        .and_then(|v| {
            if v.iter().all(|s| *s >= 8.0) {
                Ok(v)
            } else {
                Err(anyhow!("--sides: every side at least 8 px"))
            }
        })
}
