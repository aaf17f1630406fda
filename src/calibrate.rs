//! `sgloc calibrate RUN --claw N=TUBE ...`: the operator's install entry for a running
//! pipeline. It is published on the extrinsics stage's `install` topic of that run, and the
//! command waits for the extrinsics the stage solves from it (or says which claws' markers the
//! stage is still waiting for).

use anyhow::{anyhow, bail, Context as _, Result};
use sgloc_domain::site::site_of;
use sgloc_geometry::numbering::{Numbering, TubeNames};
use sgloc_geometry::TubeId;
use sgloc_msgs::{
    CameraExtrinsics, ExtrinsicsReason, InstallCheck, InstallClaw, InstallEntry, InstallVerdict,
    INSTALL_CLAW_DISAGREES, INSTALL_CLAW_ENTERED, INSTALL_CLAW_OFF_PATTERN,
    INSTALL_CLAW_PATTERN_PLACED, INSTALL_CLAW_PLACED, INSTALL_CLAW_SEEN, INSTALL_CLAW_WORST_FIT,
    INSTALL_DRY_RUN, INSTALL_FROM_SHEET, MAX_CLAWS,
};
use sgloc_runtime::ports::{create_node, InputPort, MessageInput, MessageOutput, OutputPort};
use sgloc_runtime::{run_config, FieldError, PipelineConfig};
use std::path::Path;
use std::process::ExitCode;
use std::time::{Duration, Instant};

/// `CLAW=TUBE`, the tube as the plant writes it (`1=R41C43`, `2=R3C60 HL`); where the site
/// keeps the sheet's own numbers, `CLAW=ROW,COL` too. A tube the plant's numbering does not
/// have is refused, never read some other way.
pub fn parse_claw(text: &str, names: &TubeNames) -> Result<InstallClaw> {
    let example = names
        .numbering()
        .format
        .replace("{row}", "41")
        .replace("{col}", "43")
        .replace("{leg}", "HL");
    let bad = || anyhow!("--claw {text}: expected CLAW=TUBE, e.g. 1={example}");
    let (claw, tube) = text.split_once('=').ok_or_else(bad)?;
    let claw: u32 = claw.trim().parse().map_err(|_| bad())?;
    let sheet_numbers = || {
        let (row, col) = tube.split_once(',')?;
        Some(TubeId {
            row: row.trim().parse().ok()?,
            col: col.trim().parse().ok()?,
        })
    };
    let id = match names.parse(tube) {
        Ok(id) => id,
        Err(_) if *names.numbering() == Numbering::default() && sheet_numbers().is_some() => {
            sheet_numbers().expect("checked")
        }
        Err(e) => bail!("--claw {text}: {e}"),
    };
    Ok(InstallClaw {
        claw,
        reserved: 0,
        tube_row: id.row,
        tube_col: id.col,
    })
}

pub fn entry(claws: &[String], names: &TubeNames) -> Result<InstallEntry> {
    if claws.len() > MAX_CLAWS {
        bail!("at most {MAX_CLAWS} claws");
    }
    let mut entry = InstallEntry {
        claw_count: claws.len() as u32,
        capture_time_ns: now_ns(),
        ..Default::default()
    };
    for (slot, text) in entry.claws.iter_mut().zip(claws) {
        *slot = parse_claw(text, names)?;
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
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The `install` input and `extrinsics` output topics of the extrinsics stage `stage`.
fn topics(config_path: &Path, stage: &str) -> Result<(String, String)> {
    let config = PipelineConfig::load(config_path)?;
    let section = config
        .stages
        .get(stage)
        .ok_or_else(|| anyhow!("{}: no stage `{stage}`", config_path.display()))?;
    let port = |ports: &std::collections::BTreeMap<String, String>, name: &str, what: &str| {
        ports.get(name).cloned().ok_or_else(|| {
            anyhow!(
                "{}: stage `{stage}` has no `{name}` {what}",
                config_path.display()
            )
        })
    };
    Ok((
        port(&section.inputs, "install", "input")?,
        port(&section.outputs, "extrinsics", "output")?,
    ))
}

/// The newest message waiting on a latched topic (its history brings the last one at once).
fn latest<M: sgloc_msgs::Message>(input: &MessageInput<M>) -> Result<Option<M>> {
    let mut last = None;
    input.receive_each(&mut |s| {
        if let Ok(m) = s.and_then(|s| s.message::<M>().copied().map_err(|e| e.to_string())) {
            last = Some(m);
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
    let node = create_node(
        &format!("calibrate-{}", std::process::id()),
        &run_config(run_id)?,
    )?;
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

/// What the operator asks of the running pipeline.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Install these claws' tubes (`CLAW=ROW,COL`), checked against the sheet.
    Entry(Vec<String>),
    /// Print the tubes the sheet sees the claws in; install nothing.
    AskSheet,
    /// Install the tubes the sheet sees the claws in.
    FromSheet,
}

/// The extrinsics stage's `install_check` output topic, when the pipeline has one.
fn check_topic(config_path: &Path, stage: &str) -> Result<Option<String>> {
    let config = PipelineConfig::load(config_path)?;
    Ok(config
        .stages
        .get(stage)
        .and_then(|s| s.outputs.get("install_check").cloned()))
}

/// Each claw of a check, a line each: entered, seen, agreement.
pub fn describe_check(c: &InstallCheck, names: &TubeNames) -> Vec<String> {
    let tube = |row: i32, col: i32| names.label(TubeId { row, col });
    c.claws()
        .iter()
        .map(|k| {
            let entered =
                (k.flags & INSTALL_CLAW_ENTERED != 0).then(|| tube(k.entered_row, k.entered_col));
            let seen = (k.flags & INSTALL_CLAW_PLACED != 0).then(|| tube(k.sheet_row, k.sheet_col));
            let mut line = format!("claw {}:", k.claw);
            if let Some(e) = &entered {
                line += &format!(" entered {e},");
            }
            line += &match (&seen, k.flags & INSTALL_CLAW_SEEN != 0) {
                (Some(s), _) => format!(" the sheet sees it in {s}"),
                (None, true) => " the sheet cannot place it".to_owned(),
                (None, false) => " its marker is not seen".to_owned(),
            };
            if k.flags & INSTALL_CLAW_DISAGREES != 0 {
                line += "  <-- DISAGREES";
            }
            if k.flags & INSTALL_CLAW_PATTERN_PLACED != 0 {
                line += &format!(
                    "; the claw pattern of the others puts it in {}",
                    tube(k.pattern_row, k.pattern_col)
                );
            }
            if k.flags & INSTALL_CLAW_OFF_PATTERN != 0 {
                line += "  <-- OFF THE CLAW PATTERN";
            }
            if k.marker_rms_px > 0.0 {
                line += &format!(" (marker fits to {:.2} px)", k.marker_rms_px);
            }
            if k.flags & INSTALL_CLAW_WORST_FIT != 0 {
                line += "  <-- FITS WORST";
            }
            line
        })
        .collect()
}

/// The plant's names of the tubes of the pipeline's site.
fn site_names(config_path: &Path) -> Result<TubeNames> {
    let config = PipelineConfig::load(config_path)?;
    let field = |e: FieldError| anyhow!("{}: {e}", config_path.display());
    let site = site_of(&config).map_err(field)?;
    let sheet = site.sheet(&config).map_err(field)?;
    site.names(&sheet).map_err(field)
}

pub fn run(
    run_id: &str,
    request: &Request,
    config_path: &Path,
    stage: &str,
    timeout: Duration,
) -> Result<ExitCode> {
    let names = site_names(config_path)?;
    let entry = match request {
        Request::Entry(claws) => entry(claws, &names)?,
        Request::AskSheet | Request::FromSheet => {
            let dry = if *request == Request::AskSheet {
                INSTALL_DRY_RUN
            } else {
                0
            };
            InstallEntry {
                flags: INSTALL_FROM_SHEET | dry,
                capture_time_ns: now_ns(),
                ..Default::default()
            }
        }
    };
    let (install_topic, extrinsics_topic) = topics(config_path, stage)?;
    let check_topic = check_topic(config_path, stage)?;
    if check_topic.is_none() && !matches!(request, Request::Entry(_)) {
        bail!("{}: stage `{stage}` has no `install_check` output: the sheet's tubes cannot be read back", config_path.display());
    }
    let iox = run_config(run_id)?;
    require_live(run_id)?;
    let node = create_node(&format!("calibrate-{}", std::process::id()), &iox)?;
    let results = MessageInput::<CameraExtrinsics>::open(&node, "extrinsics", &extrinsics_topic)?;
    let checks = check_topic
        .as_deref()
        .map(|t| MessageInput::<InstallCheck>::open(&node, "install_check", t))
        .transpose()?;
    let output = MessageOutput::<InstallEntry>::open(&node, &install_topic)?;
    let started = Instant::now();
    // The stage must be up and listening: a pipeline that is not running has no reader.
    while output.subscriber_count() == 0 {
        if started.elapsed() > Duration::from_secs(5) {
            bail!("run `{run_id}` has no running `{stage}` stage reading `{install_topic}` (is the pipeline running?)");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // What the stage had before (latched): the answer to this entry is newer.
    std::thread::sleep(Duration::from_millis(100));
    let before = latest(&results)?.map_or(0, |e| e.version);
    let check_before = match &checks {
        Some(c) => latest(c)?,
        None => None,
    };
    output
        .send(&entry)
        .context("cannot send the install entry")?;
    match request {
        Request::Entry(_) => {
            let text: Vec<String> = entry
                .claws()
                .iter()
                .map(|c| {
                    format!(
                        "claw {} {}",
                        c.claw,
                        names.label(TubeId {
                            row: c.tube_row,
                            col: c.tube_col
                        })
                    )
                })
                .collect();
            eprintln!("sgloc calibrate: sent to run {run_id}: {}", text.join(", "));
        }
        Request::AskSheet => {
            eprintln!("sgloc calibrate: asked run {run_id} which tubes the sheet sees the claws in")
        }
        Request::FromSheet => {
            eprintln!("sgloc calibrate: asked run {run_id} to install the tubes the sheet sees")
        }
    }
    let mut last_missing = None;
    let mut answer: Option<InstallCheck> = None;
    while started.elapsed() < timeout {
        if let Some(c) = &checks {
            if let Some(check) = latest(c)? {
                if check_before.is_none_or(|b| b != check) {
                    answer = Some(check);
                }
            }
        }
        if let Some(check) = &answer {
            let verdict = InstallVerdict::from_u32(check.verdict);
            match verdict {
                Some(InstallVerdict::Proposed) => {
                    println!("the sheet sees the claws in these tubes (nothing installed):");
                    for line in describe_check(check, &names) {
                        println!("  {line}");
                    }
                    println!("install them: sgloc calibrate {run_id} --confirm");
                    return Ok(ExitCode::SUCCESS);
                }
                Some(
                    InstallVerdict::RefusedBySheet
                    | InstallVerdict::RefusedResidual
                    | InstallVerdict::RefusedByPattern
                    | InstallVerdict::SheetCannotSay,
                )
                | None => {
                    let name = verdict.map_or("unknown verdict", InstallVerdict::name);
                    eprintln!("sgloc calibrate: REFUSED ({name}); nothing is installed:");
                    for line in describe_check(check, &names) {
                        eprintln!("  {line}");
                    }
                    if check.pattern_shifted != 0 {
                        eprintln!(
                            "  the whole pattern is moved by {:+} rows and {:+} columns: the count is off, not one claw",
                            check.shift_rows, check.shift_cols
                        );
                    }
                    if check.rms_px > 0.0 {
                        eprintln!("  the solve from the entry left {:.2} px RMS", check.rms_px);
                    }
                    return Ok(ExitCode::from(3));
                }
                Some(InstallVerdict::Verified | InstallVerdict::Unverified) => {
                    if let Some(e) = latest(&results)?.filter(|e| e.version > before) {
                        for line in describe_check(check, &names) {
                            println!("  {line}");
                        }
                        if verdict == Some(InstallVerdict::Unverified) {
                            eprintln!("sgloc calibrate: UNVERIFIED: the sheet could not confirm these tubes; they rest on the entry alone");
                        }
                        println!("{}", describe(&e));
                        return Ok(ExitCode::SUCCESS);
                    }
                }
            }
        } else if let Some(e) = latest(&results)? {
            match ExtrinsicsReason::from_u32(e.reason) {
                // A pipeline without an install check says only this.
                Some(ExtrinsicsReason::Install) if e.version > before && checks.is_none() => {
                    println!("{}", describe(&e));
                    return Ok(ExitCode::SUCCESS);
                }
                Some(ExtrinsicsReason::Waiting) if last_missing != Some(e.missing_claws_mask) => {
                    last_missing = Some(e.missing_claws_mask);
                    let missing: Vec<u32> = (0..32)
                        .filter(|b| e.missing_claws_mask & (1 << b) != 0)
                        .map(|b| b + 1)
                        .collect();
                    if !missing.is_empty() {
                        eprintln!("sgloc calibrate: waiting: the markers of claws {missing:?} are not seen (three are needed)");
                    }
                }
                _ => {}
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    bail!("no answer to the install entry within {timeout:?}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn claw_entries_parse_and_bad_ones_are_named() {
        let sheet = sgloc_geometry::TubeSheet::Lattice(sgloc_geometry::tubesheet::hualong_one());
        let names = TubeNames::sheet_numbers(&sheet);
        let c = parse_claw("2=41,25", &names).unwrap();
        assert_eq!((c.claw, c.tube_row, c.tube_col), (2, 41, 25));
        let c = parse_claw("2=r41c25", &names).unwrap();
        assert_eq!((c.claw, c.tube_row, c.tube_col), (2, 41, 25));
        assert!(parse_claw("2:41,25", &names)
            .unwrap_err()
            .to_string()
            .contains("2:41,25"));
        assert!(entry(&["1=1,1".into(), "1=2,2".into()], &names).is_err());
        assert_eq!(
            entry(&["1=1,1".into(), "3=2,2".into()], &names)
                .unwrap()
                .claw_count,
            2
        );
    }

    /// Under a plant's numbering a tube is read only as the plant writes it: the sheet's
    /// `ROW,COL` (which the plant's row and column may look like) is refused, not guessed at.
    #[test]
    fn a_plants_numbering_reads_its_own_tubes_and_refuses_the_sheets() {
        use sgloc_geometry::numbering::{Count, Legs};
        let sheet = sgloc_geometry::TubeSheet::Lattice(sgloc_geometry::tubesheet::hualong_one());
        let numbering = Numbering {
            format: "R{row}C{col} {leg}".into(),
            rows: Count::FromLane,
            legs: Some(Legs {
                above_lane: "HL".into(),
                below_lane: "CL".into(),
            }),
            ..Numbering::default()
        };
        let names = TubeNames::new(&sheet, &numbering).unwrap();
        let id = TubeId { row: 41, col: 37 };
        let text = names.label(id);
        let c = parse_claw(&format!("1={}", text.to_lowercase()), &names).unwrap();
        assert_eq!((c.tube_row, c.tube_col), (41, 37));
        let e = parse_claw("1=41,37", &names).unwrap_err().to_string();
        assert!(
            e.contains("no tube of this sheet") && e.contains("R{row}C{col} {leg}"),
            "{e}"
        );
        // The same row and column on the other leg is the other end of the U-tube.
        let other = text.replace("HL", "CL");
        let c = parse_claw(&format!("1={other}"), &names).unwrap();
        assert!(c.tube_row < 0, "{other} is below the lane");
    }
}
