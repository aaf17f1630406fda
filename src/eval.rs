//! `sgloc eval`: the paper's experiment (Li et al. 2026, Table 2 and Fig. 7) through the real
//! multi-process pipeline. For each run (the scenario, then the same with other seeds) it
//! calibrates the camera on the session's rendered chessboard views, runs the paper's method
//! (`pipeline.paper.toml`) and sgloc's default (`pipeline.toml`) without and with the dynamic
//! update, and sets their claw errors beside the paper's own figures.

use crate::launcher;
use anyhow::{bail, Context as _, Result};
use serde_json::{json, Value};
use sgloc_runtime::stats::StageStats;
use sgloc_score::Summary;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The paper's Table 2 (docs/paper/table2_errors.csv).
const PAPER_TABLE2: &str = include_str!("../docs/paper/table2_errors.csv");
const FONT: &[u8] = include_bytes!("../docs/fonts/DejaVuSans.ttf");

pub struct EvalOptions {
    pub scenario: PathBuf,
    pub runs: u32,
    pub json: Option<PathBuf>,
    /// Where the runs, camera files and figure go.
    pub out: PathBuf,
    /// Directory holding `pipeline.toml` and `pipeline.paper.toml` (and `reference/`).
    pub pipelines: PathBuf,
    /// A Python with `reference/requirements.txt` installed: also run the Python reference of
    /// the paper's method on the first run's frames and compare it with sgloc's.
    pub python: Option<PathBuf>,
}

/// The two methods compared: the name in the JSON and the pipeline file that runs it.
const METHODS: [(&str, &str); 2] = [("paper", "pipeline.paper.toml"), ("plane", "pipeline.toml")];
const UPDATES: [(&str, bool); 2] = [("no_update", false), ("update", true)];

/// The paper's Table 2 as JSON: `{no_update: {mean_mm, max_mm}, update: {...}, reduction_percent: {mean, max}}`.
pub fn paper_table2() -> Result<Value> {
    let mut rows = std::collections::BTreeMap::new();
    for line in PAPER_TABLE2
        .lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("metric"))
    {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 4 {
            bail!("docs/paper/table2_errors.csv: bad row `{line}`");
        }
        let num = |s: &str| {
            s.trim()
                .parse::<f64>()
                .with_context(|| format!("docs/paper/table2_errors.csv: `{s}`"))
        };
        rows.insert(f[0].to_owned(), (num(f[1])?, num(f[2])?, num(f[3])?));
    }
    let get = |k: &str| {
        rows.get(k)
            .copied()
            .with_context(|| format!("docs/paper/table2_errors.csv: no `{k}` row"))
    };
    let (mean, max) = (get("mean_error")?, get("max_error")?);
    Ok(json!({
        "no_update": {"mean_mm": mean.0, "max_mm": max.0},
        "update": {"mean_mm": mean.1, "max_mm": max.1},
        "reduction_percent": {"mean": mean.2, "max": max.2},
    }))
}

/// One pipeline run's claw errors, from its summary.
#[derive(Debug, Clone, Default)]
pub struct RunErrors {
    pub errors_mm: Vec<f64>,
    /// The errors of the placements not flagged for review (what sgloc vouches for unread).
    pub unflagged_errors_mm: Vec<f64>,
    /// Per scored position: the mean error of its seen claws (Fig. 7).
    pub per_position_mm: Vec<(u64, f64)>,
    pub in_true_tube: u64,
    pub wrong_unflagged: u64,
    pub estimates: u64,
}

pub fn run_errors(summary: &Summary) -> RunErrors {
    let mut out = RunErrors {
        in_true_tube: summary.claws.in_true_tube,
        wrong_unflagged: summary.claws.wrong_unflagged,
        estimates: summary.claws.estimates,
        ..Default::default()
    };
    for c in &summary.cycles {
        let e: Vec<f64> = c.claws.iter().filter_map(|k| k.error_mm).collect();
        out.unflagged_errors_mm.extend(
            c.claws
                .iter()
                .filter(|k| k.flags.is_empty())
                .filter_map(|k| k.error_mm),
        );
        if !e.is_empty() {
            out.per_position_mm
                .push((u64::from(c.cycle), e.iter().sum::<f64>() / e.len() as f64));
        }
        out.errors_mm.extend(e);
    }
    out
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn max(v: &[f64]) -> Option<f64> {
    v.iter().copied().reduce(f64::max)
}

fn sd(v: &[f64]) -> Option<f64> {
    let m = mean(v)?;
    (v.len() > 1)
        .then(|| (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt())
}

/// One configuration over all runs.
pub fn aggregate(runs: &[RunErrors]) -> Value {
    let pooled: Vec<f64> = runs
        .iter()
        .flat_map(|r| r.errors_mm.iter().copied())
        .collect();
    let means: Vec<f64> = runs.iter().filter_map(|r| mean(&r.errors_mm)).collect();
    let maxes: Vec<f64> = runs.iter().filter_map(|r| max(&r.errors_mm)).collect();
    json!({
        "mean_mm": mean(&pooled),
        "max_mm": max(&pooled),
        "estimates": runs.iter().map(|r| r.estimates).sum::<u64>(),
        "in_true_tube": runs.iter().map(|r| r.in_true_tube).sum::<u64>(),
        "wrong_unflagged": runs.iter().map(|r| r.wrong_unflagged).sum::<u64>(),
        "wrong_unflagged_per_run": runs.iter().map(|r| r.wrong_unflagged).collect::<Vec<_>>(),
        "per_run": {"mean_mm": means, "max_mm": maxes},
        "spread": {"mean_mm_sd": sd(&means), "max_mm_sd": sd(&maxes)},
    })
}

fn reduction(no: &Value, with: &Value, key: &str) -> Option<f64> {
    let (a, b) = (no[key].as_f64()?, with[key].as_f64()?);
    (a > 0.0).then(|| 100.0 * (a - b) / a)
}

/// The scenario of run `r`: the given one, or a copy with another seed.
fn scenario_for_run(base: &Path, r: u32, out: &Path) -> Result<(PathBuf, u64)> {
    let scenario = sgloc_sim::scenario::Scenario::load(base)?;
    if r == 0 {
        return Ok((base.to_path_buf(), scenario.seed));
    }
    let text =
        std::fs::read_to_string(base).with_context(|| format!("cannot read {}", base.display()))?;
    let mut table: toml::Table =
        toml::from_str(&text).with_context(|| format!("{}", base.display()))?;
    let seed = scenario.seed + r as u64;
    table.insert("seed".into(), toml::Value::Integer(seed as i64));
    table.insert(
        "name".into(),
        toml::Value::String(format!("{}-seed{seed}", scenario.name)),
    );
    let path = out.join(format!("scenario-seed{seed}.toml"));
    std::fs::write(&path, toml::to_string(&table)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok((path, seed))
}

/// `pipelines/<file>` pointed at this run's scenario and camera, with the update on or off.
/// The pipeline `file` of `pipelines` on a scenario and its calibrated camera, the update on
/// or off.
fn pipeline_for(
    pipelines: &Path,
    file: &str,
    scenario: &Path,
    camera: &Path,
    dynamic: bool,
) -> Result<crate::harness::Variant> {
    let mut variant = crate::harness::Variant::of(&pipelines.join(file))?;
    variant
        .session(scenario, camera)?
        .set("stages.extrinsics.params.dynamic_update", dynamic);
    Ok(variant)
}

pub fn run(options: &EvalOptions) -> Result<Value> {
    if options.runs == 0 {
        bail!("--runs must be at least 1");
    }
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("cannot create {}", options.out.display()))?;
    let stage_log = options.out.join("stages.log");
    let total = options.runs * (METHODS.len() * UPDATES.len()) as u32;
    let mut bar = crate::progress::Bar::new("eval pipelines");
    let mut results: Vec<Vec<Vec<RunErrors>>> =
        vec![vec![Vec::new(); UPDATES.len()]; METHODS.len()];
    let mut seeds = Vec::new();
    let mut timing = Timing::default();
    let mut done = 0;
    // sgloc's paper method with the update on the first run: (summary, its end-to-end p50 in
    // ms, scenario, camera).
    let mut first_paper_run = None;
    for r in 0..options.runs {
        let (scenario, seed) = scenario_for_run(&options.scenario, r, &options.out)?;
        seeds.push(seed);
        let camera = crate::harness::calibrate_camera(&scenario, &options.out, seed)?;
        for (m, (method, file)) in METHODS.iter().enumerate() {
            for (u, (update, dynamic)) in UPDATES.iter().enumerate() {
                let name = format!("{method}-{update}-seed{seed}");
                let config = pipeline_for(&options.pipelines, file, &scenario, &camera, *dynamic)?
                    .write(&options.out, &name)?;
                let run_id = format!("eval-{name}-{}", std::process::id());
                launcher::run_to_end(config, &run_id, &stage_log)?;
                let summary = Summary::read_run(&options.out.join(&run_id))?;
                if r == 0 && *method == "paper" && *dynamic {
                    first_paper_run = Some((
                        summary.clone(),
                        end_to_end_p50_ms(&options.out.join(&run_id))?,
                        scenario.clone(),
                        camera.clone(),
                    ));
                }
                results[m][u].push(run_errors(&summary));
                timing.add(method, &options.out.join(&run_id))?;
                done += 1;
                bar.update(done, total);
            }
        }
    }
    bar.finish();
    let mut methods = serde_json::Map::new();
    for (m, (method, _)) in METHODS.iter().enumerate() {
        let no = aggregate(&results[m][0]);
        let with = aggregate(&results[m][1]);
        let red = json!({"mean": reduction(&no, &with, "mean_mm"), "max": reduction(&no, &with, "max_mm")});
        methods.insert(
            (*method).into(),
            json!({"no_update": no, "update": with, "reduction_percent": red}),
        );
    }
    let figure = options.out.join("fig7_claw_error_by_position.png");
    draw_fig7(&figure, &results)?;
    let python_reference = match (&options.python, &first_paper_run) {
        (Some(python), Some((summary, sgloc_ms, scenario, camera))) => Some(python_reference(
            options, python, summary, *sgloc_ms, scenario, camera,
        )?),
        _ => None,
    };
    let report = json!({
        "python_reference": python_reference,
        "scenario": options.scenario.to_string_lossy(),
        "runs": options.runs,
        "seeds": seeds,
        "claws": results[0][1].iter().map(|r| r.estimates).sum::<u64>(),
        "methods": methods,
        "paper_table2": paper_table2()?,
        "timing_ms": timing.report(),
        "figure": figure.to_string_lossy(),
        "stage_logs": stage_log.to_string_lossy(),
    });
    if let Some(path) = &options.json {
        std::fs::write(path, serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(report)
}

/// `sgloc eval --family FILE --scenes N`: the real pipeline on `N` scenes drawn from a family.
pub struct CampaignOptions {
    pub family: PathBuf,
    pub scenes: u32,
    /// The first scene's index (a campaign can be split or resumed).
    pub first: u32,
    /// The paper's method too (`pipeline.paper.toml`), beside the default.
    pub paper: bool,
    /// Keep each scene's renders in the cache once it has played.
    pub keep_renders: bool,
    pub json: Option<PathBuf>,
    pub out: PathBuf,
    pub pipelines: PathBuf,
    /// The campaign stops, before it renders or plays another scene, once a disk it writes
    /// (its recordings', the render cache's) has less than this free, GB.
    pub min_free_gb: f64,
}

/// Free space on the disk holding `path` (its nearest existing ancestor), bytes.
fn free_bytes(path: &Path) -> Result<u64> {
    let existing = path
        .ancestors()
        .find(|p| p.exists())
        .unwrap_or(Path::new("/"));
    let c_path = std::ffi::CString::new(existing.as_os_str().as_encoded_bytes())?;
    let mut stat: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(c_path.as_ptr(), &mut stat) } != 0 {
        bail!(
            "cannot read the free space of {}: {}",
            existing.display(),
            std::io::Error::last_os_error()
        );
    }
    Ok(stat.f_bavail as u64 * stat.f_frsize as u64)
}

/// Why the campaign cannot go on to scene `k`: the disk holding `what` (at `path`) has less
/// than `min_free_gb` free. A campaign that went on would play scenes whose recordings cannot
/// be written.
fn short_of_disk(what: &str, path: &Path, min_free_gb: f64, k: u32) -> Option<String> {
    let free_gb = match free_bytes(path) {
        Ok(bytes) => bytes as f64 / 1e9,
        Err(e) => return Some(format!("{e:#}")),
    };
    (free_gb < min_free_gb).then(|| {
        format!(
            "only {free_gb:.1} GB free on the disk holding {what} ({}), less than --min-free-gb {min_free_gb}: \
             stopped before scene {k}; free some space and go on with --first-scene {k}",
            path.display()
        )
    })
}

/// One scene's result under one method (or why it has none).
fn scene_result(
    scene: &crate::family::Scene,
    method: &str,
    summary: Option<&Summary>,
    error: Option<String>,
    seconds: f64,
    prepared: PrepareSeconds,
) -> Value {
    let errors = summary.map(run_errors).unwrap_or_default();
    let mut sorted = errors.errors_mm.clone();
    sorted.sort_by(f64::total_cmp);
    let q = |p: f64| sgloc_runtime::stats::nearest_rank(&sorted, p);
    json!({
        "scene": scene.index,
        "layout": scene.layout,
        "scenario": scene.path.to_string_lossy(),
        "drawn": scene.summary,
        "smallest_marker_px": scene.smallest_marker_px,
        "method": method,
        "error": error,
        "placements": errors.estimates,
        "in_true_tube": errors.in_true_tube,
        "wrong_unflagged": errors.wrong_unflagged,
        "flagged": summary.map_or(0, |s| s.claws.needs_review),
        "missing": summary.map_or(0, |s| s.claws.missing),
        "claw_error_mm": {"p50": q(0.5), "p95": q(0.95), "p99": q(0.99), "max": sorted.last()},
        "errors_mm": errors.errors_mm,
        "unflagged_errors_mm": errors.unflagged_errors_mm,
        // The session's own figures of the two witnesses (the sheet's, the markers' extrinsics).
        "session": summary.map(|s| json!({"sheet": s.sheet, "extrinsics": s.extrinsics})),
        "seconds": seconds,
        "prepare_seconds": {"draw": prepared.draw, "render": prepared.render, "calibrate": prepared.calibrate},
    })
}

/// The errors of `scenes` under `key` (a per-scene array, mm), pooled and sorted.
fn sorted_errors(scenes: &[&Value], key: &str) -> Vec<f64> {
    let mut v: Vec<f64> = scenes
        .iter()
        .flat_map(|s| {
            s[key]
                .as_array()
                .into_iter()
                .flatten()
                .filter_map(Value::as_f64)
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v
}

/// Every scene of `method` pooled: placements, tubes, flags and the error's quantiles.
fn pooled(scenes: &[Value], method: &str) -> Value {
    let of: Vec<&Value> = scenes.iter().filter(|s| s["method"] == method).collect();
    let sum = |key: &str| of.iter().filter_map(|s| s[key].as_u64()).sum::<u64>();
    let errors = sorted_errors(&of, "errors_mm");
    let q = |p: f64| sgloc_runtime::stats::nearest_rank(&errors, p);
    // The default method's target holds on scenes whose markers are at least 24 px.
    let large: Vec<&Value> = of
        .iter()
        .copied()
        .filter(|s| {
            s["smallest_marker_px"]
                .as_f64()
                .is_some_and(|px| px >= 24.0)
                && s["error"].is_null()
        })
        .collect();
    let worst_large_p99 = large
        .iter()
        .filter_map(|s| s["claw_error_mm"]["p99"].as_f64())
        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))));
    // The target's own population: every placement of those scenes pooled, and those of them
    // not flagged for review.
    let large_quantiles = |key: &str| {
        let v = sorted_errors(&large, key);
        let q = |p: f64| sgloc_runtime::stats::nearest_rank(&v, p);
        json!({"n": v.len(), "p50": q(0.5), "p99": q(0.99), "max": v.last()})
    };
    let install = pooled_install(&of);
    json!({
        "install": install,
        "scenes": of.len(),
        "failed_scenes": of.iter().filter(|s| !s["error"].is_null()).count(),
        "placements": sum("placements"),
        "in_true_tube": sum("in_true_tube"),
        "wrong_unflagged": sum("wrong_unflagged"),
        "flagged": sum("flagged"),
        "missing": sum("missing"),
        "claw_error_mm": {"p50": q(0.5), "p95": q(0.95), "p99": q(0.99), "max": errors.last()},
        "scenes_with_markers_24px_or_more": large.len(),
        "worst_p99_mm_with_markers_24px_or_more": worst_large_p99,
        "claw_error_mm_markers_24px_or_more": large_quantiles("errors_mm"),
        "unflagged_claw_error_mm_markers_24px_or_more": large_quantiles("unflagged_errors_mm"),
    })
}

/// The install trials of `scenes` pooled: the install from the sheet alone (right, wrong,
/// relative only, no answer), the wrong entries refused of those tried (on scenes whose
/// registration was absolute, and on the others), the camera's centre from the sheet and from
/// the markers against the truth, and the sheet witness's claw error beside the markers'.
fn pooled_install(scenes: &[&Value]) -> Value {
    let trials: Vec<&Value> = scenes
        .iter()
        .map(|s| &s["install"])
        .filter(|t| t.is_object() && t["error"].is_null())
        .collect();
    if trials.is_empty() {
        return Value::Null;
    }
    let count = |key: &str, value: &str| trials.iter().filter(|t| t[key] == value).count();
    let sum = |of: &[&&Value], key: &str| of.iter().filter_map(|t| t[key].as_u64()).sum::<u64>();
    let absolute: Vec<&&Value> = trials
        .iter()
        .filter(|t| t["sheet_state"] == "absolute")
        .collect();
    let other: Vec<&&Value> = trials
        .iter()
        .filter(|t| t["sheet_state"] != "absolute")
        .collect();
    let quantiles = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let q = |p: f64| sgloc_runtime::stats::nearest_rank(&v, p);
        json!({"p50": q(0.5), "p99": q(0.99), "max": v.last(), "n": v.len()})
    };
    let of_trials = |key: &str| quantiles(trials.iter().filter_map(|t| t[key].as_f64()).collect());
    let of_sessions = |path: [&str; 3]| {
        quantiles(
            scenes
                .iter()
                .filter_map(|s| s["session"][path[0]][path[1]][path[2]].as_f64())
                .collect(),
        )
    };
    json!({
        "scenes": trials.len(),
        "trial_errors": scenes.iter().filter(|s| s["install"]["error"].is_string()).count(),
        "sheet_state": {"absolute": absolute.len(), "relative": count("sheet_state", "relative"), "failed": count("sheet_state", "failed")},
        "install_from_sheet": {
            "right": count("install_from_sheet", "right"),
            "wrong": count("install_from_sheet", "wrong"),
            "relative_only": count("install_from_sheet", "relative_only"),
            "no_answer": count("install_from_sheet", "no_answer"),
        },
        "true_entry_refused": trials.iter().filter(|t| t["true_entry"].as_str().is_some_and(|a| a.starts_with("refused"))).count(),
        "wrong_entries_tried": sum(&trials.iter().collect::<Vec<_>>(), "wrong_entries_tried"),
        "wrong_entries_refused": sum(&trials.iter().collect::<Vec<_>>(), "wrong_entries_refused"),
        "absolute": {"wrong_entries_tried": sum(&absolute, "wrong_entries_tried"), "wrong_entries_refused": sum(&absolute, "wrong_entries_refused")},
        "not_absolute": {"wrong_entries_tried": sum(&other, "wrong_entries_tried"), "wrong_entries_refused": sum(&other, "wrong_entries_refused")},
        "install_camera_error_mm": {"sheet": of_trials("sheet_camera_error_mm"), "markers": of_trials("marker_camera_error_mm")},
        "session_camera_error_mm_mean": {
            "sheet": of_sessions(["sheet", "camera_position_error_mm", "mean"]),
            "markers": of_sessions(["extrinsics", "camera_position_error_mm", "mean"]),
        },
        "session_claw_error_mm_p99": {
            "sheet": of_sessions(["sheet", "claw_error_mm", "p99"]),
            "markers": of_sessions(["sheet", "marker_claw_error_mm", "p99"]),
        },
    })
}

/// What preparing a scene cost, s: drawing it, rendering its frames and views, calibrating.
#[derive(Debug, Clone, Copy, Default)]
struct PrepareSeconds {
    draw: f64,
    render: f64,
    calibrate: f64,
}

/// A scene made ready to play.
struct Prepared {
    /// The scene, or why there is none.
    scene: Result<crate::family::Scene, String>,
    /// Its calibrated camera file, or why there is none.
    camera: Result<PathBuf, String>,
    took: PrepareSeconds,
    /// Its directory in the render cache, once it had one.
    renders: Option<PathBuf>,
    /// Not prepared: a disk was short (the campaign stops there).
    short_of_disk: Option<String>,
}

/// Scene `k` drawn, its frames rendered into the cache and its camera calibrated on its
/// chessboard views (as an operator would), on a thread at a background share.
fn prepare_scene(family: &crate::family::Family, k: u32, out: &Path) -> Prepared {
    sgloc_runtime::background::lower_this_thread();
    let mut took = PrepareSeconds::default();
    let mut renders = None;
    let mut clock = std::time::Instant::now();
    let mut lap = || {
        let seconds = clock.elapsed().as_secs_f64();
        clock = std::time::Instant::now();
        seconds
    };
    let scene = family
        .draw(k, &out.join("scenes"))
        .map_err(|e| format!("{e:#}"));
    took.draw = lap();
    let camera = match &scene {
        Ok(scene) => (|| -> Result<PathBuf> {
            let cached =
                sgloc_sim::dataset::CachedSession::new(sgloc_sim::Simulator::load(&scene.path)?);
            renders = Some(cached.dir.clone());
            cached.render_missing(&mut |_| {})?;
            for view in 0..cached.sim.scenario().calibration.views {
                cached.calibration_image(view)?;
            }
            took.render = lap();
            let camera = crate::harness::calibrate_camera(&scene.path, out, u64::from(k));
            took.calibrate = lap();
            camera
        })()
        .map_err(|e| format!("calibration: {e:#}")),
        Err(e) => Err(e.clone()),
    };
    Prepared {
        scene,
        camera,
        took,
        renders,
        short_of_disk: None,
    }
}

/// How many scenes the campaign's preparer may have ready (or in hand) ahead of the one playing.
const PREPARED_AHEAD: usize = 6;

/// Runs the campaign: for each scene, draw it, calibrate its camera on its chessboard views,
/// run the pipeline(s) on it, score it. A scene that fails is reported and the campaign goes on.
pub fn campaign(options: &CampaignOptions) -> Result<Value> {
    if options.scenes == 0 {
        bail!("--scenes must be at least 1");
    }
    let family = crate::family::Family::load(&options.family)?;
    let started = std::time::Instant::now();
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("cannot create {}", options.out.display()))?;
    let stage_log = options.out.join("stages.log");
    let methods: Vec<(&str, &str)> = if options.paper {
        vec![
            ("default", "pipeline.toml"),
            ("paper", "pipeline.paper.toml"),
        ]
    } else {
        vec![("default", "pipeline.toml")]
    };
    let mut bar = crate::progress::Bar::new("eval scenes");
    let mut scenes: Vec<Value> = Vec::new();
    let mut placements = 0u64;
    // Scenes are drawn, rendered and calibrated one after another on a thread at a background
    // share, up to PREPARED_AHEAD ahead of the one the pipeline plays in real time (which leaves
    // most of the machine idle): the machine is never left waiting for either. A 1080p scene
    // prepares in half its play and a 2160p one takes twice it, so the preparer banks scenes
    // through a run of small ones instead of idling (each one ahead holds its renders on disk,
    // about 1 GB at 2160p).
    let last = options.first + options.scenes;
    let (prepared, to_play) = std::sync::mpsc::sync_channel::<Prepared>(PREPARED_AHEAD - 1);
    // Set when the campaign stops early: the preparer takes no more scenes.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let preparer = {
        let (family, out, first, min_free_gb) = (
            family.clone(),
            options.out.clone(),
            options.first,
            options.min_free_gb,
        );
        let stop = stop.clone();
        std::thread::spawn(move || {
            let cache = sgloc_sim::dataset::cache_root();
            for k in first..last {
                if stop.load(std::sync::atomic::Ordering::Relaxed) {
                    break;
                }
                if let Some(why) = short_of_disk("the render cache", &cache, min_free_gb, k) {
                    let (scene, camera) = (Err(why.clone()), Err(why.clone()));
                    let _ = prepared.send(Prepared {
                        scene,
                        camera,
                        took: PrepareSeconds::default(),
                        renders: None,
                        short_of_disk: Some(why),
                    });
                    break;
                }
                // A campaign that stopped takes no more scenes.
                if prepared.send(prepare_scene(&family, k, &out)).is_err() {
                    break;
                }
            }
        })
    };
    // Ctrl-C or SIGTERM stops the campaign, not only the scene's run (whose launcher stops
    // its stages): the scene it cut short is not scored, and the report says where to go on.
    let interrupted = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for signal in [libc::SIGINT, libc::SIGTERM] {
        signal_hook::flag::register(signal, interrupted.clone())
            .context("cannot watch for Ctrl-C and SIGTERM")?;
    }
    let interrupted_at = |k: u32| {
        interrupted.load(std::sync::atomic::Ordering::Relaxed).then(|| {
            format!("interrupted (Ctrl-C or SIGTERM) during scene {k}, which is not scored; go on with --first-scene {k}")
        })
    };
    let mut stopped = None;
    'scenes: for k in options.first..last {
        if let Some(why) = short_of_disk("the recordings", &options.out, options.min_free_gb, k) {
            stopped = Some(why);
            break;
        }
        let Prepared {
            scene,
            camera,
            took: prepared,
            renders,
            short_of_disk,
        } = to_play
            .recv()
            .map_err(|_| anyhow::anyhow!("preparing scene {k} panicked"))?;
        if let Some(why) = short_of_disk {
            stopped = Some(why);
            break;
        }
        if let Some(why) = interrupted_at(k) {
            stopped = Some(why);
            break;
        }
        let scene = match scene {
            Ok(scene) => scene,
            Err(e) => {
                let failed = crate::family::Scene {
                    index: k,
                    path: PathBuf::new(),
                    smallest_marker_px: 0.0,
                    summary: String::new(),
                    layout: String::new(),
                };
                scenes.push(scene_result(
                    &failed,
                    "default",
                    None,
                    Some(e),
                    0.0,
                    prepared,
                ));
                continue;
            }
        };
        for (method, file) in &methods {
            let scene_started = std::time::Instant::now();
            let run = |camera: &PathBuf| -> Result<(Summary, PathBuf)> {
                let name = format!("{method}-{}-{k:04}", family.name);
                // Each scene plays on its own clock (the family's frame interval), not at the
                // pipeline's default rate.
                let config = pipeline_for(&options.pipelines, file, &scene.path, camera, true)?
                    .set("stages.capture.params.rate_hz", 0.0)
                    .write(&options.out, &name)?;
                let run_id = format!("{name}-{}", std::process::id());
                launcher::run_to_end(config.clone(), &run_id, &stage_log)?;
                let summary = Summary::read_run(&options.out.join(&run_id))?;
                Ok((summary, config))
            };
            let outcome = match &camera {
                Ok(camera) => run(camera).map_err(|e| format!("{e:#}")),
                Err(e) => Err(e.clone()),
            };
            if let Some(why) = interrupted_at(k) {
                stopped = Some(why);
                break 'scenes;
            }
            let seconds = scene_started.elapsed().as_secs_f64();
            let mut result = match &outcome {
                Ok((summary, _)) => {
                    scene_result(&scene, method, Some(summary), None, seconds, prepared)
                }
                Err(e) => scene_result(&scene, method, None, Some(e.clone()), seconds, prepared),
            };
            // The install as operators would meet it: from the sheet alone, and every wrong
            // entry by one tube, on the scene's install frame (a pipeline with a sheet stage).
            if let Ok((_, config)) = &outcome {
                if sgloc_runtime::PipelineConfig::load(config)
                    .is_ok_and(|c| c.stages.contains_key("sheet"))
                {
                    result["install"] = match crate::install_trial::trial(config, &scene.path) {
                        Ok(trial) => serde_json::to_value(trial)?,
                        Err(e) => json!({"error": format!("{e:#}")}),
                    };
                    if let Some(why) = interrupted_at(k) {
                        stopped = Some(why);
                        break 'scenes;
                    }
                }
            }
            if *method == "default" {
                placements += result["placements"].as_u64().unwrap_or(0);
            }
            scenes.push(result);
        }
        // A played scene's frames and views leave the render cache (its scenario file renders
        // them again).
        if let Some(dir) = renders.filter(|_| !options.keep_renders) {
            if let Err(e) = std::fs::remove_dir_all(&dir) {
                eprintln!(
                    "sgloc eval: could not remove the renders in {}: {e}",
                    dir.display()
                );
            }
        }
        bar.update(k - options.first + 1, options.scenes);
        eprintln!(
            "  scene {k}: {} placements so far, {:.0} s",
            placements,
            started.elapsed().as_secs_f64()
        );
        if k + 1 < last {
            write_campaign_report(
                options,
                &methods,
                &scenes,
                started.elapsed().as_secs_f64(),
                k - options.first + 1,
                &stage_log,
                None,
            )?;
        }
    }
    bar.finish();
    // Scenes prepared and not played (a campaign stopped short of disk) leave the render cache
    // too: a short disk most of all needs their space.
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for unplayed in to_play.iter() {
        if let Some(dir) = unplayed.renders.filter(|_| !options.keep_renders) {
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
    preparer
        .join()
        .map_err(|_| anyhow::anyhow!("the scene preparer panicked"))?;
    let played = scenes.iter().filter(|s| s["method"] == "default").count() as u32;
    write_campaign_report(
        options,
        &methods,
        &scenes,
        started.elapsed().as_secs_f64(),
        played,
        &stage_log,
        stopped.as_deref(),
    )
}

/// The campaign's report over the scenes played so far (`done` of them), written to its JSON
/// file: after every scene, so a campaign stopped part way keeps what it measured.
/// `stopped`: why the campaign ended before its last scene.
fn write_campaign_report(
    options: &CampaignOptions,
    methods: &[(&str, &str)],
    scenes: &[Value],
    wall_seconds: f64,
    done: u32,
    stage_log: &Path,
    stopped: Option<&str>,
) -> Result<Value> {
    // The worst scenes first: a wrong tube nobody was told about, then the largest p99.
    let mut worst: Vec<&Value> = scenes.iter().filter(|s| s["method"] == "default").collect();
    worst.sort_by(|a, b| {
        let key = |s: &Value| {
            (
                s["wrong_unflagged"].as_u64().unwrap_or(0),
                s["error"].is_null(),
                s["claw_error_mm"]["p99"].as_f64().unwrap_or(f64::INFINITY),
            )
        };
        let (ka, kb) = (key(a), key(b));
        kb.0.cmp(&ka.0)
            .then(ka.1.cmp(&kb.1))
            .then(kb.2.total_cmp(&ka.2))
    });
    let worst: Vec<Value> = worst.iter().take(5).map(|s| {
        json!({"scene": s["scene"], "scenario": s["scenario"], "drawn": s["drawn"], "error": s["error"],
               "wrong_unflagged": s["wrong_unflagged"], "claw_error_mm": s["claw_error_mm"]})
    }).collect();
    let mut per_method = serde_json::Map::new();
    for (method, _) in methods {
        per_method.insert((*method).into(), pooled(scenes, method));
    }
    // Each steam generator apart, where the family draws more than one.
    let mut layouts: Vec<&str> = scenes
        .iter()
        .filter_map(|s| s["layout"].as_str())
        .filter(|l| !l.is_empty())
        .collect();
    layouts.sort_unstable();
    layouts.dedup();
    let mut per_layout = serde_json::Map::new();
    if layouts.len() > 1 {
        for layout in layouts {
            let of: Vec<Value> = scenes
                .iter()
                .filter(|s| s["layout"] == layout)
                .cloned()
                .collect();
            let mut by_method = serde_json::Map::new();
            for (method, _) in methods {
                by_method.insert((*method).into(), pooled(&of, method));
            }
            per_layout.insert(layout.into(), Value::Object(by_method));
        }
    }
    let report = json!({
        "family": options.family.to_string_lossy(),
        "scenes": options.scenes,
        "scenes_played": done,
        "stopped": stopped,
        "first_scene": options.first,
        "wall_seconds": wall_seconds,
        "pooled": per_method,
        "per_layout": per_layout,
        "worst_scenes": worst,
        // With each scene's errors, so the parts of a campaign split by `--first-scene` pool.
        "per_scene": scenes,
        "stage_logs": stage_log.to_string_lossy(),
    });
    // Always beside the scenes; also where `--json` says.
    let bytes = serde_json::to_vec_pretty(&report)?;
    for path in std::iter::once(options.out.join("campaign.json")).chain(options.json.clone()) {
        sgloc_sim::dataset::write_atomic(&path, &bytes)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(report)
}

/// The campaign's report as text.
pub fn campaign_table(report: &Value) -> String {
    let mut out = format!(
        "campaign: {} of {} scenes of {} in {:.0} s\n",
        report["scenes_played"],
        report["scenes"],
        report["family"].as_str().unwrap_or(""),
        report["wall_seconds"].as_f64().unwrap_or(0.0)
    );
    if let Some(why) = report["stopped"].as_str() {
        out += &format!("  STOPPED: {why}\n");
    }
    let mm = |v: &Value| v.as_f64().map_or("-".into(), |v| format!("{v:.3}"));
    for (method, p) in report["pooled"].as_object().into_iter().flatten() {
        out += &format!(
            "  {method}: {} placements, {} in their true tube, {} wrong and unflagged, {} flagged, {} missing; {} scenes failed\n    claw error p50 {} p95 {} p99 {} max {} mm; worst p99 on scenes with markers >= 24 px: {} mm ({} scenes)\n",
            p["placements"], p["in_true_tube"], p["wrong_unflagged"], p["flagged"], p["missing"], p["failed_scenes"],
            mm(&p["claw_error_mm"]["p50"]), mm(&p["claw_error_mm"]["p95"]), mm(&p["claw_error_mm"]["p99"]), mm(&p["claw_error_mm"]["max"]),
            mm(&p["worst_p99_mm_with_markers_24px_or_more"]), p["scenes_with_markers_24px_or_more"]
        );
    }
    for (layout, methods) in report["per_layout"].as_object().into_iter().flatten() {
        for (method, p) in methods.as_object().into_iter().flatten() {
            out += &format!(
                "  {layout}, {method}: {} scenes, {} placements, {} in their true tube, {} wrong and unflagged, {} flagged; claw error p50 {} p99 {} max {} mm; on the {} scenes with markers >= 24 px: p99 {} mm ({} not flagged: p99 {} mm), worst scene's p99 {} mm\n",
                p["scenes"], p["placements"], p["in_true_tube"], p["wrong_unflagged"], p["flagged"],
                mm(&p["claw_error_mm"]["p50"]), mm(&p["claw_error_mm"]["p99"]), mm(&p["claw_error_mm"]["max"]),
                p["scenes_with_markers_24px_or_more"],
                mm(&p["claw_error_mm_markers_24px_or_more"]["p99"]),
                p["unflagged_claw_error_mm_markers_24px_or_more"]["n"],
                mm(&p["unflagged_claw_error_mm_markers_24px_or_more"]["p99"]),
                mm(&p["worst_p99_mm_with_markers_24px_or_more"])
            );
        }
    }
    for (method, p) in report["pooled"].as_object().into_iter().flatten() {
        let i = &p["install"];
        if i.is_null() {
            continue;
        }
        let f = &i["install_from_sheet"];
        out += &format!(
            "  {method}, the install on its frame ({} scenes; the sheet absolute on {}, relative on {}, failed on {}):\n    from the sheet alone: {} right, {} wrong, {} relative only, {} no answer; the true entry refused on {} scenes\n    wrong entries refused: {} of {} ({} of {} where the sheet was absolute)\n    the camera's centre at install, p50 / max: the sheet {} / {} mm, the markers {} / {} mm\n",
            i["scenes"], i["sheet_state"]["absolute"], i["sheet_state"]["relative"], i["sheet_state"]["failed"],
            f["right"], f["wrong"], f["relative_only"], f["no_answer"], i["true_entry_refused"],
            i["wrong_entries_refused"], i["wrong_entries_tried"], i["absolute"]["wrong_entries_refused"], i["absolute"]["wrong_entries_tried"],
            mm(&i["install_camera_error_mm"]["sheet"]["p50"]), mm(&i["install_camera_error_mm"]["sheet"]["max"]),
            mm(&i["install_camera_error_mm"]["markers"]["p50"]), mm(&i["install_camera_error_mm"]["markers"]["max"]),
        );
    }
    out += "  worst scenes:\n";
    for s in report["worst_scenes"].as_array().into_iter().flatten() {
        out += &format!(
            "    scene {}: wrong unflagged {}, p99 {} mm, {}{}\n      {}\n",
            s["scene"],
            s["wrong_unflagged"],
            mm(&s["claw_error_mm"]["p99"]),
            s["drawn"].as_str().unwrap_or(""),
            s["error"]
                .as_str()
                .map(|e| format!(", failed: {e}"))
                .unwrap_or_default(),
            s["scenario"].as_str().unwrap_or("")
        );
    }
    out
}

/// The Python reference (`reference/paper_method.py`, OpenCV's Python stack) on the same frames
/// as sgloc's paper method with the update: its errors, its time per frame, and how far its
/// claw estimates are from sgloc's.
fn python_reference(
    options: &EvalOptions,
    python: &Path,
    sgloc: &Summary,
    sgloc_ms: Option<f64>,
    scenario: &Path,
    camera: &Path,
) -> Result<Value> {
    let reference = crate::harness::run_python_reference(
        &options.pipelines,
        python,
        scenario,
        camera,
        &options.out,
    )?;
    // Claw by claw at every scored position.
    let mut diffs = Vec::new();
    for e in reference["estimates"].as_array().into_iter().flatten() {
        let cycle = sgloc
            .cycles
            .iter()
            .find(|c| Some(u64::from(c.cycle)) == e["cycle"].as_u64());
        let ours = cycle.and_then(|c| {
            c.claws
                .iter()
                .find(|k| Some(u64::from(k.claw)) == e["claw"].as_u64())
        });
        match ours.and_then(|k| k.estimate_mm) {
            Some([x, y]) => diffs.push(
                ((x - e["x_mm"].as_f64().unwrap_or(f64::NAN)).powi(2)
                    + (y - e["y_mm"].as_f64().unwrap_or(f64::NAN)).powi(2))
                .sqrt(),
            ),
            None => bail!(
                "the reference estimated claw {} at cycle {} where sgloc has no estimate",
                e["claw"],
                e["cycle"]
            ),
        }
    }
    let ours: Vec<f64> = run_errors(sgloc).errors_mm;
    let ms = reference["ms_per_frame"].as_f64();
    Ok(json!({
        "mean_mm": reference["mean_mm"],
        "max_mm": reference["max_mm"],
        "in_true_tube": reference["in_true_tube"],
        "estimates": diffs.len(),
        "max_abs_diff_mm": max(&diffs),
        "ms_per_frame": ms,
        "sgloc_paper_method": {"mean_mm": mean(&ours), "max_mm": max(&ours), "ms_per_frame": sgloc_ms},
        "opencv": reference["method"],
    }))
}

/// Capture to `RobotPose`, p50 over a run's frames, ms (the fuse stage's measurements).
fn end_to_end_p50_ms(run_dir: &Path) -> Result<Option<f64>> {
    let stats = StageStats::read_run(run_dir)?;
    let e2e: Vec<u64> = stats
        .get("fuse")
        .into_iter()
        .flatten()
        .flat_map(|s| {
            s.since_capture
                .values()
                .flat_map(|x| x.records.iter().map(|r| r.1))
        })
        .collect();
    Ok(crate::harness::quantiles(&e2e, 1e-6)["p50"].as_f64())
}

/// Durations the stages measured of their own work over the runs (`<run>/stats/`), ns.
#[derive(Default)]
struct Timing {
    /// The install solve of each run: one extrinsic calibration.
    install_solve: Vec<u64>,
    /// The re-solves after it (dynamic update, camera moves).
    update_solve: Vec<u64>,
    methods: BTreeMap<String, MethodTiming>,
}

#[derive(Default)]
struct MethodTiming {
    claw_estimate: Vec<u64>,
    /// Each frame's detection (the detect stage's handler).
    detection: Vec<u64>,
}

impl Timing {
    fn add(&mut self, method: &str, run_dir: &Path) -> Result<()> {
        let stats = StageStats::read_run(run_dir)?;
        let m = self.methods.entry(method.to_owned()).or_default();
        for s in stats.get("extrinsics").into_iter().flatten() {
            if let Some(solves) = s.custom.get("extrinsics_solve") {
                let mut ns = solves.records.iter().map(|r| r.1);
                if s.attempt == 0 {
                    self.install_solve.extend(ns.next());
                }
                self.update_solve.extend(ns);
            }
            if let Some(e) = s.custom.get("claw_estimate") {
                m.claw_estimate.extend(e.records.iter().map(|r| r.1));
            }
        }
        // Per frame: the frame's handler call (a side input's message carries its own frame).
        let mut per_frame: BTreeMap<u64, u64> = BTreeMap::new();
        for r in stats
            .get("detect")
            .into_iter()
            .flatten()
            .flat_map(|s| &s.process.records)
        {
            *per_frame.entry(r.0).or_default() += r.1;
        }
        m.detection.extend(per_frame.into_values());
        Ok(())
    }

    fn report(&self) -> Value {
        let q = |v: &[u64]| crate::harness::quantiles(v, 1e-6);
        let by_method: BTreeMap<&String, Value> = self
            .methods
            .iter()
            .map(|(name, m)| {
                let detection = q(&m.detection);
                // Detection is per frame; the paper gives its time per claw.
                let claws_per_frame = m.claw_estimate.len() as f64 / m.detection.len().max(1) as f64;
                let per_claw = detection["p50"].as_f64().filter(|_| claws_per_frame > 0.0).map(|d| d / claws_per_frame);
                (name, json!({"claw_estimate": q(&m.claw_estimate), "detection_per_frame": detection, "detection_per_claw": per_claw}))
            })
            .collect();
        let plane = self
            .methods
            .get("plane")
            .map_or(&[][..], |m| m.claw_estimate.as_slice());
        json!({
            "extrinsic_calibration": q(&self.install_solve)["p50"],
            "claw_estimate": q(plane)["p50"],
            "extrinsic_calibration_all": q(&self.install_solve),
            "extrinsic_update": q(&self.update_solve),
            "by_method": by_method,
            "paper": {"extrinsic_calibration": 50.0, "claw_estimate": 20.0},
            "note": "p50 over every run, ms; claw_estimate is sgloc's default (plane) method; the paper's figures are Python on an i7-10700K, its claw estimate including detection",
        })
    }
}

/// The counterpart of the paper's Table 2, as printed by `sgloc eval`.
pub fn table(report: &Value) -> String {
    let n = |v: &Value| v.as_f64().map_or("-".to_owned(), |x| format!("{x:.2}"));
    let n3 = |v: &Value| v.as_f64().map_or("-".to_owned(), |x| format!("{x:.3}"));
    let pct = |v: &Value| v.as_f64().map_or("-".to_owned(), |x| format!("{x:.1} %"));
    let row = |name: &str, t: &Value| {
        format!(
            "{name:<28} {:>8} {:>8}   {:>8} {:>8}   {:>8} {:>8}\n",
            n(&t["no_update"]["mean_mm"]),
            n(&t["no_update"]["max_mm"]),
            n(&t["update"]["mean_mm"]),
            n(&t["update"]["max_mm"]),
            pct(&t["reduction_percent"]["mean"]),
            pct(&t["reduction_percent"]["max"]),
        )
    };
    let mut out = format!(
        "claw error over {} estimates, mm   {:>17}   {:>17}   {:>17}\n{:<28} {:>8} {:>8}   {:>8} {:>8}   {:>8} {:>8}\n",
        report["claws"], "without update", "with update", "reduction", "", "mean", "max", "mean", "max", "mean", "max"
    );
    out.push_str(&row("Li et al. 2026 (Table 2)", &report["paper_table2"]));
    out.push_str(&row(
        "sgloc, the paper's method",
        &report["methods"]["paper"],
    ));
    out.push_str(&row("sgloc, plane (default)", &report["methods"]["plane"]));
    let p = &report["python_reference"];
    if p.is_object() {
        out.push_str(&format!(
            "paper's method with the update, same frames: Python reference (OpenCV, the paper's stack) mean {} max {} mm, {} ms/frame; sgloc mean {} max {} mm, {} ms/frame (capture to RobotPose, p50); claws at most {} mm apart\n",
            n(&p["mean_mm"]),
            n(&p["max_mm"]),
            n(&p["ms_per_frame"]),
            n(&p["sgloc_paper_method"]["mean_mm"]),
            n(&p["sgloc_paper_method"]["max_mm"]),
            n(&p["sgloc_paper_method"]["ms_per_frame"]),
            p["max_abs_diff_mm"].as_f64().map_or("-".into(), |x| format!("{x:.4}")),
        ));
    }
    let t = &report["timing_ms"];
    let (p, d) = (&t["by_method"]["paper"], &t["by_method"]["plane"]);
    out.push_str(&format!(
        "time (p50): extrinsic calibration {} ms (paper 50); claw estimate {} ms, the paper's method {} ms; detection per claw {} ms full-frame (the paper's method), {} ms tracked (plane); the paper 20 ms per claw\n",
        n3(&t["extrinsic_calibration"]),
        n3(&t["claw_estimate"]),
        n3(&p["claw_estimate"]["p50"]),
        n(&p["detection_per_claw"]),
        n(&d["detection_per_claw"]),
    ));
    for (key, name) in [("paper", "the paper's method"), ("plane", "plane")] {
        let m = &report["methods"][key];
        out.push_str(&format!(
            "{name}: in the true tube {}/{} without and {}/{} with the update; wrong and unflagged {} / {}\n",
            m["no_update"]["in_true_tube"],
            m["no_update"]["estimates"],
            m["update"]["in_true_tube"],
            m["update"]["estimates"],
            m["no_update"]["wrong_unflagged"],
            m["update"]["wrong_unflagged"],
        ));
        if report["runs"].as_u64().unwrap_or(1) > 1 {
            out.push_str(&format!(
                "  spread over runs (sd): mean {} / {} mm, max {} / {} mm\n",
                n(&m["no_update"]["spread"]["mean_mm_sd"]),
                n(&m["update"]["spread"]["mean_mm_sd"]),
                n(&m["no_update"]["spread"]["max_mm_sd"]),
                n(&m["update"]["spread"]["max_mm_sd"]),
            ));
        }
    }
    out
}

/// Fig. 7's counterpart: the four claws' mean error against position, without and with the
/// update, for both methods (averaged over runs).
fn draw_fig7(path: &Path, results: &[Vec<Vec<RunErrors>>]) -> Result<()> {
    use plotters::prelude::*;
    // The font is in the binary: the figure does not depend on the machine's fonts.
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow::anyhow!("cannot load the bundled font"))?;
    /// A line of the plot: its label, (position, mean error) points and colour.
    struct Line {
        label: String,
        points: Vec<(f64, f64)>,
        colour: RGBColor,
    }
    let mut series: Vec<Line> = Vec::new();
    let colours = [
        [RGBColor(200, 60, 40), RGBColor(40, 90, 200)],
        [RGBColor(240, 150, 130), RGBColor(120, 170, 240)],
    ];
    for (m, (method, _)) in METHODS.iter().enumerate() {
        for (u, (update, _)) in UPDATES.iter().enumerate() {
            let mut by_position: std::collections::BTreeMap<u64, Vec<f64>> = Default::default();
            for r in &results[m][u] {
                for (p, e) in &r.per_position_mm {
                    by_position.entry(*p).or_default().push(*e);
                }
            }
            let points = by_position
                .iter()
                .map(|(p, e)| (*p as f64, e.iter().sum::<f64>() / e.len() as f64))
                .collect();
            let label = format!(
                "{} method, {}",
                if *method == "paper" {
                    "paper's"
                } else {
                    "plane"
                },
                update.replace('_', " ")
            );
            series.push(Line {
                label,
                points,
                colour: colours[u][m],
            });
        }
    }
    let x_max = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    // Headroom above the data for the legend.
    let y_max = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .fold(1.0, f64::max)
        * 1.5;
    let root = BitMapBackend::new(path, (1200, 700)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                "Mean error of the four claws by position (cf. Li et al. 2026, Fig. 7)",
                ("sans-serif", 26),
            )
            .margin(20)
            .x_label_area_size(50)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..x_max + 1.0, 0.0..y_max)?;
        chart
            .configure_mesh()
            .x_desc("position (crawl cycle)")
            .y_desc("claw error, mm")
            .label_style(("sans-serif", 18))
            .draw()?;
        for line in &series {
            let c = line.colour;
            chart
                .draw_series(LineSeries::new(
                    line.points.iter().copied(),
                    c.stroke_width(2),
                ))?
                .label(line.label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
                });
            chart.draw_series(line.points.iter().map(|p| Circle::new(*p, 3, c.filled())))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .label_font(("sans-serif", 18))
            .draw()?;
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow::anyhow!("cannot draw {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_papers_table2_is_read_and_reductions_follow_it() {
        let t = paper_table2().unwrap();
        assert_eq!(t["no_update"]["mean_mm"], 4.57);
        assert_eq!(t["update"]["max_mm"], 6.75);
        let r = reduction(&t["no_update"], &t["update"], "mean_mm").unwrap();
        assert!(
            (r - t["reduction_percent"]["mean"].as_f64().unwrap()).abs() < 0.05,
            "{r}"
        );
    }

    #[test]
    fn later_runs_use_the_next_seeds() {
        let dir = std::env::temp_dir().join(format!("sgloc-eval-seed-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let base = dir.join("s.toml");
        std::fs::write(&base, "name = \"t\"\nseed = 7\n[[path]]\ncols = 4\n").unwrap();
        assert_eq!(scenario_for_run(&base, 0, &dir).unwrap(), (base.clone(), 7));
        let (path, seed) = scenario_for_run(&base, 2, &dir).unwrap();
        assert_eq!(seed, 9);
        let s = sgloc_sim::scenario::Scenario::load(&path).unwrap();
        assert_eq!((s.seed, s.name.as_str(), s.cycles()), (9, "t-seed9", 1));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn runs_aggregate_pooled_and_per_run() {
        let a = RunErrors {
            errors_mm: vec![1.0, 3.0],
            in_true_tube: 2,
            estimates: 2,
            ..Default::default()
        };
        let b = RunErrors {
            errors_mm: vec![2.0, 6.0],
            in_true_tube: 1,
            wrong_unflagged: 1,
            estimates: 2,
            ..Default::default()
        };
        let v = aggregate(&[a, b]);
        assert_eq!(v["mean_mm"], 3.0);
        assert_eq!(v["max_mm"], 6.0);
        assert_eq!(v["in_true_tube"], 3);
        assert_eq!(v["wrong_unflagged_per_run"], json!([0, 1]));
        assert_eq!(v["per_run"]["mean_mm"], json!([2.0, 4.0]));
        assert!((v["spread"]["mean_mm_sd"].as_f64().unwrap() - 2f64.sqrt()).abs() < 1e-12);
    }
}
