//! Fuzzed inputs: every file parser sgloc reads (`pipeline.toml` with every stage's section, the
//! tube-map CSV, the camera YAML, the scenario TOML, the dataset's `truth.jsonl`) fed mutated
//! copies of a valid file: never a panic or a hang, always a result or an error that names the
//! file. Seeded, so a failure repeats; `SGLOC_FUZZ_CASES` (default 300 per parser) sets the
//! number of cases, `SGLOC_FUZZ_SEED` the seed. A failing case is written beside the test's
//! scratch directory and named in the failure.

mod common;
use common::{scratch, Rng, REPO};

use sgloc_runtime::{validate_stage, PipelineConfig};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::time::{Duration, Instant};

/// What a parser meets in a damaged file: numbers out of range or not numbers, structure
/// characters, odd bytes.
const TOKENS: &[&str] = &[
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e309",
    "-1",
    "0",
    "-0",
    "4294967296",
    "18446744073709551616",
    "1.5",
    "0x10",
    "\"",
    "'",
    "[",
    "]",
    "[[",
    "]]",
    "{",
    "}",
    "=",
    ":",
    ",",
    "\n",
    "#",
    "  ",
    "\t",
    "\0",
    "é",
    "true",
    "null",
    "...",
    "- ",
    "\r\n",
    "\u{feff}",
];

/// One to four mutations of `seed`: a byte changed, a token inserted, a range deleted or
/// repeated, a line duplicated, or the file cut short.
fn mutate(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let mut out = seed.to_vec();
    for _ in 0..1 + rng.index(4) {
        let at = rng.index(out.len() + 1);
        match rng.index(6) {
            0 if !out.is_empty() => {
                let i = at.min(out.len() - 1);
                out[i] = rng.next() as u8;
            }
            1 => {
                let token = TOKENS[rng.index(TOKENS.len())].as_bytes();
                out.splice(at..at, token.iter().copied());
            }
            2 => {
                let end = (at + 1 + rng.index(40)).min(out.len());
                out.drain(at.min(end)..end);
            }
            3 => {
                let end = (at + 1 + rng.index(80)).min(out.len());
                let piece = out[at.min(end)..end].to_vec();
                out.splice(at..at, piece);
            }
            4 => {
                // A number where one was, replaced by a token.
                let start = out[..at]
                    .iter()
                    .rposition(|b| !(b.is_ascii_digit() || *b == b'.' || *b == b'-'))
                    .map_or(0, |p| p + 1);
                let end = out[at..]
                    .iter()
                    .position(|b| !(b.is_ascii_digit() || *b == b'.'))
                    .map_or(out.len(), |p| at + p);
                let token = TOKENS[rng.index(10)].as_bytes();
                out.splice(start..end, token.iter().copied());
            }
            _ => out.truncate(at),
        }
    }
    out
}

fn cases() -> u32 {
    std::env::var("SGLOC_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300)
}

fn seed() -> u64 {
    std::env::var("SGLOC_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0x5e10c)
}

/// Runs `parse` on mutated copies of `seed_text`, each written to `file` first (the parser
/// reads it from there). Every case must return within a second; an error must name `file`.
/// Returns (accepted, refused).
fn fuzz(
    name: &str,
    file: &Path,
    seed_text: &[u8],
    parse: impl Fn(&Path) -> Result<(), String>,
) -> (u32, u32) {
    let mut rng = Rng::for_test(seed(), name);
    let (mut accepted, mut refused) = (0, 0);
    // The seed itself is valid.
    std::fs::write(file, seed_text).unwrap();
    if let Err(e) = parse(file) {
        panic!("{name}: the valid seed file is refused: {e}");
    }
    for case in 0..cases() {
        let input = mutate(&mut rng, seed_text);
        std::fs::write(file, &input).unwrap();
        let started = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| parse(file)));
        let keep = |why: String| -> ! {
            let kept = file.with_extension(format!("case{case}"));
            std::fs::write(&kept, &input).unwrap();
            panic!(
                "{name} case {case} (input kept in {}): {why}",
                kept.display()
            );
        };
        match result {
            Err(panic) => {
                let what = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()));
                keep(format!("the parser panicked: {what:?}"))
            }
            Ok(Ok(())) => accepted += 1,
            Ok(Err(e)) => {
                let file_name = file.file_name().unwrap().to_string_lossy().into_owned();
                if !e.contains(&file_name) {
                    keep(format!("the error does not name the file: {e}"));
                }
                refused += 1;
            }
        }
        if started.elapsed() > Duration::from_secs(1) {
            keep(format!("took {:?}", started.elapsed()));
        }
    }
    eprintln!(
        "{name}: {} cases, {accepted} accepted, {refused} refused with an error naming the file",
        cases()
    );
    (accepted, refused)
}

/// The whole of `pipeline.toml`: the runtime's parse, then each stage's own section as its
/// binary checks it (`--check-config`), in this process.
#[test]
fn pipeline_toml() {
    let dir = scratch("fuzz", "pipeline");
    // The repository's file, its relative paths made absolute so it can live elsewhere.
    let text = std::fs::read_to_string(Path::new(REPO).join("pipeline.toml")).unwrap();
    let text = text
        .replace("\"scenarios/", &format!("\"{REPO}/scenarios/"))
        .replace("\"sim:scenarios/", &format!("\"sim:{REPO}/scenarios/"));
    let (accepted, refused) = fuzz(
        "pipeline.toml",
        &dir.join("pipeline.toml"),
        text.as_bytes(),
        |path| {
            let config = PipelineConfig::load(path).map_err(|e| e.to_string())?;
            let check = |stage: &str| -> Result<(), String> {
                if !config.stages.contains_key(stage) {
                    return Ok(());
                }
                let r = match stage {
                    "capture" => {
                        validate_stage::<sgloc_sim_camera::SimCamera>(&config, stage).map(drop)
                    }
                    "detect" => validate_stage::<sgloc_detect::Detect>(&config, stage).map(drop),
                    "extrinsics" => {
                        validate_stage::<sgloc_extrinsics::ExtrinsicsStage>(&config, stage)
                            .map(drop)
                    }
                    "snap" => validate_stage::<sgloc_snap::SnapStage>(&config, stage).map(drop),
                    "fuse" => validate_stage::<sgloc_fuse::FuseStage>(&config, stage).map(drop),
                    "robot" => {
                        validate_stage::<sgloc_robot_sim::RobotSim>(&config, stage).map(drop)
                    }
                    "score" => validate_stage::<sgloc_score::ScoreStage>(&config, stage).map(drop),
                    _ => Ok(()),
                };
                r.map_err(|e| e.to_string())
            };
            for stage in config.stages.keys() {
                check(stage)?;
            }
            Ok(())
        },
    );
    assert!(refused > 0 && accepted + refused == cases());
}

#[test]
fn tube_map_csv() {
    let dir = scratch("fuzz", "tubes");
    let mut text = String::from("# row,col,x_mm,y_mm[,status]\nrow,col,x_mm,y_mm,status\n");
    for row in 0..6 {
        for col in 0..8 {
            let status = ["ok", "plugged", "unusable"][(row * 8 + col) % 7 % 3];
            text += &format!(
                "{row},{col},{:.3},{:.3},{status}\n",
                col as f64 * 12.5,
                row as f64 * 21.650_635
            );
        }
    }
    fuzz(
        "tube map",
        &dir.join("tubes.csv"),
        text.as_bytes(),
        |path| {
            sgloc_geometry::tubesheet::TubeMap::load(path, 25.0)
                .map(drop)
                .map_err(|e| e.to_string())
        },
    );
}

#[test]
fn camera_yaml() {
    let dir = scratch("fuzz", "camera");
    let text = std::fs::read(Path::new(REPO).join("scenarios/paper.camera.yml")).unwrap();
    fuzz("camera YAML", &dir.join("camera.yml"), &text, |path| {
        let camera = sgloc_geometry::camera::CameraModel::load(path).map_err(|e| e.to_string())?;
        // What it accepts is a camera: finite intrinsics, positive focal lengths and size.
        assert!(
            camera.matrix().iter().all(|v| v.is_finite()) && camera.fx > 0.0 && camera.fy > 0.0,
            "{camera:?}"
        );
        assert!(camera.width_px > 0 && camera.height_px > 0, "{camera:?}");
        Ok(())
    });
}

#[test]
fn scenario_toml() {
    let dir = scratch("fuzz", "scenario");
    let text = std::fs::read(Path::new(REPO).join("scenarios/paper.toml")).unwrap();
    fuzz("scenario", &dir.join("scenario.toml"), &text, |path| {
        sgloc_sim::scenario::Scenario::load(path).map_err(|e| format!("{e:#}"))?;
        // What it accepts, the simulator can plan (rendering is not fuzzed: it is slow).
        let sim = sgloc_sim::Simulator::load(path).map_err(|e| format!("{e:#}"))?;
        for index in [0, sim.frame_count().saturating_sub(1)] {
            sim.truth(index)
                .map_err(|e| format!("{}: frame {index}: {e:#}", path.display()))?;
        }
        Ok(())
    });
}

#[test]
fn dataset_truth_jsonl() {
    let dir = scratch("fuzz", "truth");
    let sim = sgloc_sim::Simulator::load(&Path::new(REPO).join("scenarios/paper.toml")).unwrap();
    let mut text = String::new();
    for index in [0, 5, 9] {
        text += &serde_json::to_string(&sim.truth(index).unwrap()).unwrap();
        text.push('\n');
    }
    fuzz(
        "truth.jsonl",
        &dir.join("truth.jsonl"),
        text.as_bytes(),
        |path| {
            sgloc_sim::dataset::read_truth(path.parent().unwrap())
                .map(drop)
                .map_err(|e| format!("{e:#}"))
        },
    );
}
