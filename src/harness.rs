//! What the tools (eval, bench, soak, clocks) share: a variant of one of the repository's
//! pipelines, written as an overlay on it (`base = ...` and only what the variant changes, so
//! a variant is edited as parsed TOML and reads as what it changes); the simulated sessions
//! they play and the camera calibrated on their views; the Python reference of the paper's
//! method; and the quantiles their reports give.

use anyhow::{bail, Context as _, Result};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// A pipeline variant: the base file and the values it sets or removes.
pub struct Variant {
    base: PathBuf,
    overlay: toml::Table,
    remove: Vec<String>,
}

fn absolute(path: &Path) -> Result<String> {
    Ok(std::fs::canonicalize(path)
        .with_context(|| format!("cannot find {}", path.display()))?
        .to_string_lossy()
        .into_owned())
}

impl Variant {
    /// A variant of `base` (a pipeline file, itself possibly an overlay).
    pub fn of(base: &Path) -> Result<Self> {
        Ok(Self {
            base: PathBuf::from(absolute(base)?),
            overlay: toml::Table::new(),
            remove: Vec::new(),
        })
    }

    /// Sets the value at a dotted path (`"stages.capture.params.rate_hz"`).
    pub fn set(&mut self, dotted: &str, value: impl Into<toml::Value>) -> &mut Self {
        let mut keys: Vec<&str> = dotted.split('.').collect();
        let last = keys.pop().expect("a dotted path");
        let mut table = &mut self.overlay;
        for key in keys {
            table = table
                .entry(key.to_owned())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .unwrap_or_else(|| panic!("{dotted}: {key} is set to a value, not a table"));
        }
        table.insert(last.to_owned(), value.into());
        self
    }

    /// Removes the base's entry at a dotted path (it must be there).
    pub fn remove(&mut self, dotted: &str) -> &mut Self {
        self.remove.push(dotted.to_owned());
        self
    }

    /// Plays `scenario` (the simulator's camera, the controller's stand-in, the install the
    /// operator would enter, the scoring) with `camera`'s intrinsics.
    pub fn session(&mut self, scenario: &Path, camera: &Path) -> Result<&mut Self> {
        // A scenario's tube map is the plant's: the pipeline snaps to it.
        let parsed = sgloc_sim::scenario::Scenario::load(scenario)?;
        let site = site_of(scenario)?;
        let described = site
            .as_ref()
            .is_some_and(|s| s.get("sheet").is_some_and(toml::Value::is_table));
        if let Some(site) = site {
            // The scenario's site is the plant's: the pipeline is told the same robot, sheet
            // and numbering (its files found where the scenario's are).
            self.set("site", site);
        }
        if let Some(map) = parsed.map_path(&scenario.display().to_string()) {
            // On a sheet given as its lattice, the map goes with the lattice it is drilled on.
            self.set(
                if described {
                    "site.sheet.map"
                } else {
                    "site.sheet"
                },
                absolute(&map)?,
            );
        }
        let (scenario, camera) = (absolute(scenario)?, absolute(camera)?);
        self.set("stages.capture.params.source", format!("sim:{scenario}"))
            .set("stages.robot.params.scenario", scenario.clone())
            .set(
                "stages.extrinsics.params.install.scenario",
                scenario.clone(),
            )
            .set("stages.extrinsics.params.camera", camera.clone())
            .set("stages.score.params.scenario", scenario);
        // The sheet stage reads the same calibration (where the base has one), and the detect
        // stage where its base gives it one.
        let base = sgloc_runtime::PipelineConfig::load(&self.base).ok();
        if base
            .as_ref()
            .is_some_and(|c| c.stages.contains_key("sheet"))
        {
            self.set("stages.sheet.params.camera", camera.clone());
        }
        if base.as_ref().is_some_and(|c| {
            c.stage_params::<sgloc_detect::DetectParams>("detect")
                .is_ok_and(|p| p.camera.is_some())
        }) {
            self.set("stages.detect.params.camera", camera);
        }
        Ok(self)
    }

    /// Without the scoring sink and the truth it reads (what a plant runs).
    pub fn unscored(&mut self) -> &mut Self {
        self.remove("stages.score")
            .remove("stages.capture.outputs.truth")
    }

    /// Writes the variant as `out/<name>.toml`, recording its runs under `out`.
    pub fn write(&mut self, out: &Path, name: &str) -> Result<PathBuf> {
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        self.set("run.recordings_dir", absolute(out)?);
        // What the variant sets inside an entry it removes would bring a part of it back
        // (a stage with only its params): removed is removed, whatever the order of the calls.
        for dotted in &self.remove {
            sgloc_runtime::config::remove_entry(&mut self.overlay, dotted);
        }
        let mut file = toml::Table::new();
        file.insert(
            "base".into(),
            self.base.to_string_lossy().into_owned().into(),
        );
        if !self.remove.is_empty() {
            file.insert(
                "remove".into(),
                toml::Value::Array(
                    self.remove
                        .iter()
                        .cloned()
                        .map(toml::Value::String)
                        .collect(),
                ),
            );
        }
        file.extend(self.overlay.clone());
        let path = out.join(format!("{name}.toml"));
        std::fs::write(&path, toml::to_string(&file)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(path)
    }
}

/// A scenario file's `[site]` table with its paths made absolute, `None` where it has none.
pub fn site_of(scenario: &Path) -> Result<Option<toml::Table>> {
    let text = std::fs::read_to_string(scenario)
        .with_context(|| format!("cannot read {}", scenario.display()))?;
    let file: toml::Table =
        toml::from_str(&text).with_context(|| format!("{}", scenario.display()))?;
    let Some(toml::Value::Table(mut site)) = file.get("site").cloned() else {
        return Ok(None);
    };
    let dir = scenario.parent().unwrap_or(Path::new(""));
    let resolve = |v: &mut toml::Value, keep: &str| -> Result<()> {
        if let toml::Value::String(p) = v {
            if p != keep {
                *v = toml::Value::String(absolute(&dir.join(&*p))?);
            }
        }
        Ok(())
    };
    if let Some(robot) = site.get_mut("robot") {
        resolve(robot, "paper_default")?;
    }
    match site.get_mut("sheet") {
        Some(toml::Value::Table(sheet)) => {
            if let Some(map) = sheet.get_mut("map") {
                resolve(map, "")?;
            }
        }
        Some(sheet) => resolve(sheet, "hualong_one")?,
        None => {}
    }
    Ok(Some(site))
}

/// Intrinsics as an operator gets them: Zhang calibration on the session's chessboard views.
pub fn calibrate_camera(scenario: &Path, out: &Path, seed: u64) -> Result<PathBuf> {
    let cached = sgloc_sim::dataset::CachedSession::new(sgloc_sim::Simulator::load(scenario)?);
    let spec = cached.sim.scenario().calibration.clone();
    let path = out.join(format!("camera-seed{seed}.yml"));
    // The calibration of a session's views is kept beside them in the render cache (it is a
    // function of those images and the search recipe, `v4` since the lens model is chosen by held-out views):
    // a repeated eval does not search the boards again.
    let kept = cached.dir.join(format!(
        "calibration-zhang-opencv-v4-views{}.yml",
        sgloc_sim::CALIBRATION_VERSION
    ));
    if let Ok(text) = std::fs::read(&kept) {
        std::fs::write(&path, text)?;
        return Ok(path);
    }
    let (c, board) = calibrate_views(&cached, &out.join(format!("calibration-seed{seed}")))?;
    let yaml = crate::chessboard::calibration_yaml(&c, board, spec.square_mm, false);
    std::fs::write(&path, &yaml)?;
    let _ = sgloc_sim::dataset::write_atomic(&kept, yaml.as_bytes());
    Ok(path)
}

/// `sgloc calibrate-intrinsics`'s calibration of a session's chessboard views, the views
/// written under `dir` for its reading and removed after.
pub fn calibrate_views(
    cached: &sgloc_sim::dataset::CachedSession,
    dir: &Path,
) -> Result<(crate::chessboard::Calibration, crate::chessboard::Board)> {
    let spec = cached.sim.scenario().calibration.clone();
    std::fs::create_dir_all(dir)?;
    let mut images = Vec::new();
    for k in 0..spec.views {
        let path = dir.join(format!("{k:02}.pgm"));
        std::fs::write(&path, cached.calibration_image(k)?)?;
        images.push(path);
    }
    let board = crate::chessboard::Board {
        cols: spec.inner_corners[0] as i32,
        rows: spec.inner_corners[1] as i32,
    };
    let c = crate::chessboard::calibrate(board, spec.square_mm, false, None, &images, None);
    // The views' files were only for the calibration's reading (the cache keeps the views).
    let _ = std::fs::remove_dir_all(dir);
    Ok((c?, board))
}

/// Runs `reference/paper_method.py` on the session of `scenario`, written as a dataset under
/// `out` for the run, with the given intrinsics; its JSON report (also `out/python-reference.json`).
pub fn run_python_reference(
    pipelines: &Path,
    python: &Path,
    scenario: &Path,
    camera: &Path,
    out: &Path,
) -> Result<Value> {
    let cached = sgloc_sim::dataset::CachedSession::new(sgloc_sim::Simulator::load(scenario)?);
    let dataset = out.join("dataset");
    let _ = std::fs::remove_dir_all(&dataset);
    sgloc_sim::dataset::write_dataset(&cached, &dataset, &mut |_, _| {})?;
    let out_json = out.join("python-reference.json");
    let report = run_reference_script(pipelines, python, &dataset, camera, &out_json);
    let _ = std::fs::remove_dir_all(&dataset);
    report
}

fn run_reference_script(
    pipelines: &Path,
    python: &Path,
    dataset: &Path,
    camera: &Path,
    out_json: &Path,
) -> Result<Value> {
    let script = pipelines.join("reference/paper_method.py");
    let out = std::process::Command::new(python)
        .arg(&script)
        .arg(dataset)
        .arg("--camera")
        .arg(camera)
        .arg("--json")
        .arg(out_json)
        .output()
        .with_context(|| format!("cannot run {} {}", python.display(), script.display()))?;
    if !out.status.success() {
        bail!(
            "{} {} failed (pip install -r reference/requirements.txt in its environment): {}",
            python.display(),
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let text = std::fs::read_to_string(out_json)
        .with_context(|| format!("{}: not written", out_json.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}", out_json.display()))
}

/// p50 / p99 (nearest rank) of `values`, scaled by `scale`.
pub fn quantiles(values: &[u64], scale: f64) -> Value {
    if values.is_empty() {
        return json!({"p50": null, "p99": null, "count": 0});
    }
    let mut v = values.to_vec();
    v.sort_unstable();
    let at = |q: f64| sgloc_runtime::stats::nearest_rank(&v, q).map_or(0.0, |x| x as f64 * scale);
    json!({"p50": at(0.50), "p99": at(0.99), "max": *v.last().unwrap() as f64 * scale, "count": v.len()})
}

/// The bench session at one resolution: install, a cycle of 4 columns out and one back (a round
/// trip, so it plays again and again without a jump), rendered at video rate: 126 frames a
/// cycle, so a swinging leg's marker moves about 5 px a frame at 2560x1440 (faster than the
/// robot's legs at 60 frames/s), as tracked detection sees a real camera's stream.
pub fn bench_scenario_text(w: u32, h: u32) -> String {
    format!(
        "# sgloc bench: a round trip at video rate, so the session can be played again and again.\n\
         name = \"bench-{w}x{h}\"\n[camera]\nwidth_px = {w}\nheight_px = {h}\n\
         [gait]\ninstall_frames = 2\nbody_move_frames = 24\nleg_release_frames = 4\nleg_swing_frames = 16\n\
         leg_anchor_frames = 4\nsettled_frames = 6\nframe_interval_ms = 17\n\
         [[path]]\ncols = 4\ncycles = 1\n[[path]]\ncols = -4\ncycles = 1\n"
    )
}

/// The bench session at `w`x`h` under `out`: its scenario file, the camera calibrated on its
/// chessboard views (as an operator would), and its frame count; rendered once, then cached.
pub fn bench_session(out: &Path, w: u32, h: u32) -> Result<(PathBuf, PathBuf, u64)> {
    let key = format!("{w}x{h}");
    let scenario = out.join(format!("bench-{key}.toml"));
    std::fs::write(&scenario, bench_scenario_text(w, h))
        .with_context(|| format!("cannot write {}", scenario.display()))?;
    let sim = sgloc_sim::Simulator::load(&scenario)?;
    let play_length = sim.frame_count() as u64;
    let seed = sim.scenario().seed;
    eprintln!("sgloc: session {key}: rendering {play_length} frames and the calibration views (cached after the first time)");
    let cached = sgloc_sim::dataset::CachedSession::new(sim);
    let mut bar = crate::progress::Bar::new("render");
    for i in 0..play_length as u32 {
        cached.frame_image(i)?;
        bar.update(i + 1, play_length as u32);
    }
    bar.finish();
    let camera_dir = out.join(format!("camera-{key}"));
    std::fs::create_dir_all(&camera_dir)?;
    let camera = calibrate_camera(&scenario, &camera_dir, seed)?;
    Ok((scenario, camera, play_length))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A variant of the repository's pipeline resolves to the base with its changes, nothing else.
    #[test]
    fn a_variant_is_its_base_with_its_changes() {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
        let out = std::env::temp_dir().join(format!("sgloc-variant-{}", std::process::id()));
        let path = Variant::of(&repo.join("pipeline.paper.toml"))
            .unwrap()
            .set("stages.capture.params.rate_hz", 0.0)
            .unscored()
            .write(&out, "v")
            .unwrap();
        let variant = sgloc_runtime::PipelineConfig::load(&path).unwrap();
        let paper = sgloc_runtime::PipelineConfig::load(&repo.join("pipeline.paper.toml")).unwrap();
        assert_eq!(
            variant.dir, paper.dir,
            "relative paths start where the base's do"
        );
        assert_eq!(
            variant.recordings_dir(),
            std::fs::canonicalize(&out).unwrap()
        );
        assert!(!variant.stages.contains_key("score") && paper.stages.contains_key("score"));
        assert!(!variant.stages["capture"].outputs.contains_key("truth"));
        assert_eq!(
            variant.stages["capture"].params["rate_hz"].as_float(),
            Some(0.0)
        );
        assert_eq!(
            variant.stages["detect"].params,
            paper.stages["detect"].params
        );
        assert_eq!(variant.stages["extrinsics"], paper.stages["extrinsics"]);
        // `session` after `unscored` sets the scoring's scenario: the stage stays removed.
        let path = Variant::of(&repo.join("pipeline.paper.toml"))
            .unwrap()
            .unscored()
            .session(
                &repo.join("scenarios/paper.toml"),
                &repo.join("scenarios/paper.camera.yml"),
            )
            .unwrap()
            .write(&out, "w")
            .unwrap();
        let variant = sgloc_runtime::PipelineConfig::load(&path).unwrap();
        assert!(
            !variant.stages.contains_key("score")
                && !variant.stages["capture"].outputs.contains_key("truth")
        );
        let _ = std::fs::remove_dir_all(&out);
    }
}
