//! `sgloc calibrate RUN --claw N=ROW,COL ...`: the operator's install entry for a running
//! pipeline. It is published on the extrinsics stage's `install` topic of that run, and the
//! command waits for the extrinsics the stage solves from it (or says which claws' markers the
//! stage is still waiting for).

use anyhow::{anyhow, bail, Context as _, Result};
use sgloc_msgs::{CameraExtrinsics, ExtrinsicsReason, InstallClaw, InstallEntry, MAX_CLAWS};
use sgloc_runtime::ports::{create_node, InputPort, MessageInput, MessageOutput, OutputPort};
use sgloc_runtime::{run_config, PipelineConfig};
use std::path::Path;
use std::process::ExitCode;
use std::time::{Duration, Instant};

/// `CLAW=ROW,COL`.
pub fn parse_claw(text: &str) -> Result<InstallClaw> {
    let bad = || anyhow!("--claw {text}: expected CLAW=ROW,COL, e.g. 1=41,43");
    let (claw, tube) = text.split_once('=').ok_or_else(bad)?;
    let (row, col) = tube.split_once(',').ok_or_else(bad)?;
    Ok(InstallClaw {
        claw: claw.trim().parse().map_err(|_| bad())?,
        reserved: 0,
        tube_row: row.trim().parse().map_err(|_| bad())?,
        tube_col: col.trim().parse().map_err(|_| bad())?,
    })
}

pub fn entry(claws: &[String]) -> Result<InstallEntry> {
    if claws.len() > MAX_CLAWS {
        bail!("at most {MAX_CLAWS} claws");
    }
    let mut entry = InstallEntry { claw_count: claws.len() as u32, capture_time_ns: now_ns(), ..Default::default() };
    for (slot, text) in entry.claws.iter_mut().zip(claws) {
        *slot = parse_claw(text)?;
    }
    let mut numbers: Vec<u32> = entry.claws().iter().map(|c| c.claw).collect();
    numbers.sort();
    numbers.dedup();
    if numbers.len() != claws.len() {
        bail!("a claw is given twice");
    }
    Ok(entry)
}

fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

/// The `install` input and `extrinsics` output topics of the extrinsics stage `stage`.
fn topics(config_path: &Path, stage: &str) -> Result<(String, String)> {
    let config = PipelineConfig::load(config_path)?;
    let section = config.stages.get(stage).ok_or_else(|| anyhow!("{}: no stage `{stage}`", config_path.display()))?;
    let port = |ports: &std::collections::BTreeMap<String, String>, name: &str, what: &str| {
        ports
            .get(name)
            .cloned()
            .ok_or_else(|| anyhow!("{}: stage `{stage}` has no `{name}` {what}", config_path.display()))
    };
    Ok((port(&section.inputs, "install", "input")?, port(&section.outputs, "extrinsics", "output")?))
}

fn latest(results: &MessageInput<CameraExtrinsics>) -> Result<Option<CameraExtrinsics>> {
    let mut last = None;
    results.receive_each(&mut |s| {
        if let Ok(e) = s.and_then(|s| s.message::<CameraExtrinsics>().copied().map_err(|e| e.to_string())) {
            last = Some(e);
        }
    })?;
    Ok(last)
}

fn describe(e: &CameraExtrinsics) -> String {
    format!(
        "extrinsics version {} ({}) from frame {}: {} markers, RMS {:.3} px, camera at ({:.1}, {:.1}, {:.1}) mm, rvec {:?}, tvec_mm {:?}",
        e.version,
        ExtrinsicsReason::from_u32(e.reason).map_or("?", ExtrinsicsReason::name),
        e.sequence,
        e.points_used,
        e.rms_px,
        e.camera_position_mm[0],
        e.camera_position_mm[1],
        e.camera_position_mm[2],
        e.camera_rvec,
        e.camera_tvec_mm
    )
}

/// A run that is not live is refused before anything is opened under its name (an iceoryx2
/// node would leave its files in /dev/shm); a launcher that is starting it gets 5 s.
fn require_live(run_id: &str) -> Result<()> {
    if !sgloc_runtime::shm::wait_until_live(run_id, Duration::from_secs(5)) {
        bail!("run `{run_id}` is not running (no live `sgloc run` holds its lock)");
    }
    Ok(())
}

/// Prints the extrinsics a running pipeline holds (the topic is latched: they arrive at once).
pub fn show(run_id: &str, config_path: &Path, stage: &str, timeout: Duration) -> Result<ExitCode> {
    let (_, extrinsics_topic) = topics(config_path, stage)?;
    require_live(run_id)?;
    let node = create_node(&format!("calibrate-{}", std::process::id()), &run_config(run_id)?)?;
    let results = MessageInput::<CameraExtrinsics>::open(&node, "extrinsics", &extrinsics_topic)?;
    let started = Instant::now();
    while started.elapsed() < timeout.min(Duration::from_secs(5)) {
        if let Some(e) = latest(&results)? {
            if e.version == 0 {
                println!("no extrinsics yet (waiting for the install entry)");
            } else {
                println!("{}", describe(&e));
            }
            return Ok(ExitCode::SUCCESS);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    bail!("run `{run_id}`: nothing on `{extrinsics_topic}` (is the pipeline running?)")
}

pub fn run(run_id: &str, claws: &[String], config_path: &Path, stage: &str, timeout: Duration) -> Result<ExitCode> {
    let entry = entry(claws)?;
    let (install_topic, extrinsics_topic) = topics(config_path, stage)?;
    let iox = run_config(run_id)?;
    require_live(run_id)?;
    let node = create_node(&format!("calibrate-{}", std::process::id()), &iox)?;
    let results = MessageInput::<CameraExtrinsics>::open(&node, "extrinsics", &extrinsics_topic)?;
    let output = MessageOutput::<InstallEntry>::open(&node, &install_topic)?;
    let started = Instant::now();
    // The stage must be up and listening: a pipeline that is not running has no reader.
    while output.subscriber_count() == 0 {
        if started.elapsed() > Duration::from_secs(5) {
            bail!("run `{run_id}` has no running `{stage}` stage reading `{install_topic}` (is the pipeline running?)");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // What the stage had before (latched): the answer to this entry is a newer version.
    std::thread::sleep(Duration::from_millis(100));
    let before = latest(&results)?.map_or(0, |e| e.version);
    output.send(&entry).context("cannot send the install entry")?;
    let text: Vec<String> = entry.claws().iter().map(|c| format!("claw {} R{}C{}", c.claw, c.tube_row, c.tube_col)).collect();
    eprintln!("sgloc calibrate: sent to run {run_id}: {}", text.join(", "));
    let mut last_missing = None;
    while started.elapsed() < timeout {
        if let Some(e) = latest(&results)? {
            match ExtrinsicsReason::from_u32(e.reason) {
                Some(ExtrinsicsReason::Install) if e.version > before => {
                    println!("{}", describe(&e));
                    return Ok(ExitCode::SUCCESS);
                }
                Some(ExtrinsicsReason::Waiting) if last_missing != Some(e.missing_claws_mask) => {
                    last_missing = Some(e.missing_claws_mask);
                    let missing: Vec<u32> = (0..32).filter(|b| e.missing_claws_mask & (1 << b) != 0).map(|b| b + 1).collect();
                    eprintln!("sgloc calibrate: waiting: the markers of claws {missing:?} are not seen (three are needed)");
                }
                _ => {}
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    bail!("no extrinsics from the install entry within {timeout:?}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn claw_entries_parse_and_bad_ones_are_named() {
        let c = parse_claw("2=41,25").unwrap();
        assert_eq!((c.claw, c.tube_row, c.tube_col), (2, 41, 25));
        assert!(parse_claw("2:41,25").unwrap_err().to_string().contains("2:41,25"));
        assert!(entry(&["1=1,1".into(), "1=2,2".into()]).is_err());
        assert_eq!(entry(&["1=1,1".into(), "3=2,2".into()]).unwrap().claw_count, 2);
    }
}
