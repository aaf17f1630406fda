//! `sgloc clocks`: what a controller clock that is off does to the localisation. The default
//! pipeline is run with the simulated controller's clock off the host's by each given offset,
//! while the stages are told the clocks agree (`controller.clock_offset_ms = 0`, a plant whose
//! PTP or chrony is broken), and once more with the offset estimated from the messages'
//! arrival at the largest one. The simulated world runs in real time. Each run's claws in their true tube, wrong and unflagged,
//! flagged for review, and claw and body errors come from its `summary.json`.

use crate::launcher;
use anyhow::{bail, Context as _, Result};
use serde_json::{json, Value};
use sgloc_score::Summary;
use std::path::{Path, PathBuf};

pub struct ClocksOptions {
    pub config: PathBuf,
    pub offsets_ms: Vec<f64>,
    pub out: PathBuf,
}

/// `config` with the controller's clock `offset_ms` off, and the stages' map `configured`
/// (`Some(0)`: told the clocks agree; `None`: estimating it).
fn pipeline_for(
    config: &Path,
    offset_ms: f64,
    configured: Option<f64>,
    out: &Path,
    name: &str,
) -> Result<PathBuf> {
    let mut variant = crate::harness::Variant::of(config)?;
    variant
        .set("stages.robot.params.clock_offset_ms", offset_ms)
        // The simulated world in real time, so an offset of the clock means what it would on
        // the plant (sped up, it would stand for that much more of the robot's motion).
        .set("stages.capture.params.rate_hz", 0.0);
    // Unset, the stages estimate the offset from the messages' arrival.
    if let Some(ms) = configured {
        for stage in ["extrinsics", "fuse"] {
            variant.set(
                &format!("stages.{stage}.params.controller.clock_offset_ms"),
                ms,
            );
        }
    }
    variant.write(out, name)
}

fn figures(summary: &Summary) -> Value {
    let c = &summary.claws;
    json!({
        "estimates": c.estimates,
        "in_true_tube": c.in_true_tube,
        "wrong_unflagged": c.wrong_unflagged,
        "needs_review": c.needs_review,
        "corrected": c.corrected,
        "claw_error_mean_mm": summary.claw_error_mm.mean,
        "claw_error_max_mm": summary.claw_error_mm.max,
        "body_error_mean_mm": summary.body_error_mm.mean,
        "guides_right": summary.probe_guides.right_tubes,
        "cycles": summary.probe_guides.cycles,
    })
}

pub fn run(options: &ClocksOptions) -> Result<Value> {
    if options.offsets_ms.is_empty() {
        bail!("--offsets-ms: give at least one offset");
    }
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("cannot create {}", options.out.display()))?;
    let out = std::fs::canonicalize(&options.out)?;
    let stage_log = out.join("stages.log");
    let largest = options
        .offsets_ms
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    let mut trials: Vec<(f64, Option<f64>)> =
        options.offsets_ms.iter().map(|o| (*o, Some(0.0))).collect();
    trials.push((largest, None));
    let mut rows = Vec::new();
    for (offset, configured) in trials {
        let mode = if configured.is_some() {
            "configured 0"
        } else {
            "estimated"
        };
        let name = format!(
            "clock{}ms-{}",
            offset,
            if configured.is_some() {
                "configured"
            } else {
                "estimated"
            }
        )
        .replace('.', "_");
        let config = pipeline_for(&options.config, offset, configured, &out, &name)?;
        let run_id = format!("{name}-{}", std::process::id());
        eprintln!("sgloc clocks: controller clock {offset:+} ms off, the stages' offset {mode}");
        launcher::run_to_end(config, &run_id, &stage_log)?;
        let summary = Summary::read_run(&out.join(&run_id))?;
        let mut row = figures(&summary);
        row["controller_clock_off_ms"] = json!(offset);
        row["stages_offset"] = json!(mode);
        row["run"] = json!(run_id);
        rows.push(row);
    }
    Ok(json!({ "config": options.config, "runs": rows }))
}

pub fn table(report: &Value) -> String {
    let mut s = String::from("| controller clock off | stages' offset | claws in true tube | wrong, unflagged | flagged | claw error mean / max, mm | body error mean, mm | guides right |\n|---|---|---|---|---|---|---|---|\n");
    for r in report["runs"].as_array().into_iter().flatten() {
        let f = |v: &Value| v.as_f64().map_or("-".into(), |x| format!("{x:.2}"));
        s += &format!(
            "| {} ms | {} | {} / {} | {} | {} | {} / {} | {} | {} / {} |\n",
            r["controller_clock_off_ms"],
            r["stages_offset"].as_str().unwrap_or("?"),
            r["in_true_tube"],
            r["estimates"],
            r["wrong_unflagged"],
            r["needs_review"],
            f(&r["claw_error_mean_mm"]),
            f(&r["claw_error_max_mm"]),
            f(&r["body_error_mean_mm"]),
            r["guides_right"],
            r["cycles"],
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_runs_config_puts_the_controller_off_and_tells_the_stages_the_clocks_agree() {
        let out = std::env::temp_dir().join(format!("sgloc-clocks-{}", std::process::id()));
        std::fs::create_dir_all(&out).unwrap();
        let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
        for (configured, name) in [(Some(0.0), "told"), (None, "estimating")] {
            let path =
                pipeline_for(&repo.join("pipeline.toml"), 50.0, configured, &out, name).unwrap();
            let config = sgloc_runtime::PipelineConfig::load(&path).unwrap();
            let stage = |s: &str| &config.stages[s].params;
            assert_eq!(stage("robot")["clock_offset_ms"].as_float(), Some(50.0));
            assert_eq!(
                stage("capture")["rate_hz"].as_float(),
                Some(0.0),
                "the world in real time"
            );
            for s in ["extrinsics", "fuse"] {
                assert_eq!(
                    stage(s)["controller"]
                        .get("clock_offset_ms")
                        .and_then(|v| v.as_float()),
                    configured,
                    "{s}"
                );
            }
            // Paths point back at the repository's files.
            let source = stage("capture")["source"].as_str().unwrap();
            assert!(
                config
                    .resolve(source.strip_prefix("sim:").unwrap())
                    .is_file(),
                "{source}"
            );
            assert!(config
                .resolve(stage("extrinsics")["camera"].as_str().unwrap())
                .is_file());
            assert_eq!(
                config.recordings_dir(),
                std::fs::canonicalize(&out).unwrap()
            );
        }
        std::fs::remove_dir_all(&out).unwrap();
    }
}
