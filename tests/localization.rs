//! The localisation chain end to end through real processes: `sgloc run` on simulated crawl
//! sessions (sim capture, robot-sim, detect, extrinsics, snap, fuse, score), checked through
//! each run's `summary.json` (written by the score sink, the only reader of the truth) and its
//! recordings.
//!
//! Each test runs the smallest session that makes its point (rendered sessions are cached in
//! `$SGLOC_CACHE_DIR` by scenario); the default 40-position session runs in the first test.
//! The stage binaries must be built beside `sgloc` (`cargo build --release --workspace --bins`).

mod common;
use common::{exe, scratch, stage_pid, REPO};

use serde_json::Value;
use sgloc_domain::positions::{Position, Review, TruePosition};
use sgloc_domain::report_records::{read_cycles, read_guide_tubes, CYCLES_FILE, GUIDE_TUBES_FILE};
use sgloc_geometry::tubesheet::TubeStatus;
use sgloc_score::{ClawScore, CycleScore, Summary};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The repository's `pipeline.toml` (or `pipeline.paper.toml`) pointed at `scenario` (TOML
/// text, or `None` for the default session), with `overlay` (pipeline TOML) on top.
fn pipeline(dir: &Path, base: &str, scenario: Option<&str>, overlay: &str) -> PathBuf {
    let scenario_path = match scenario {
        Some(s) => {
            let p = dir.join("scenario.toml");
            std::fs::write(&p, s).unwrap();
            p
        }
        None => Path::new(REPO).join("scenarios/paper.toml"),
    };
    common::repo_pipeline(dir, base, &scenario_path, overlay)
}

fn start(config: &Path, run_id: &str) -> Child {
    Command::new(exe("sgloc"))
        .args(["run", "--quiet", "--run-id", run_id, "--config"])
        .arg(config)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

struct Finished {
    stdout: String,
    stderr: String,
}

fn finish(mut child: Child, limit: Duration) -> Finished {
    let started = Instant::now();
    // Drain the pipes while waiting: a full pipe would stall the launcher.
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let reader_out = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut out, &mut s).ok();
        s
    });
    let reader_err = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut err, &mut s).ok();
        s
    });
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            panic!("sgloc run did not finish within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let f = Finished {
        stdout: reader_out.join().unwrap(),
        stderr: reader_err.join().unwrap(),
    };
    assert!(
        status.success(),
        "sgloc run failed ({status}):\n{}",
        f.stderr
    );
    f
}

fn run(config: &Path, run_id: &str) -> Finished {
    finish(start(config, run_id), Duration::from_secs(1200))
}

fn summary(dir: &Path, run_id: &str) -> Summary {
    Summary::read_run(&dir.join("recordings").join(run_id)).unwrap_or_else(|e| panic!("{e:#}"))
}

fn cycle(s: &Summary, n: u32) -> &CycleScore {
    s.cycles
        .iter()
        .find(|c| c.cycle == n)
        .unwrap_or_else(|| panic!("no cycle {n}"))
}

fn claw(c: &CycleScore, n: u32) -> &ClawScore {
    c.claws.iter().find(|k| k.claw == n).unwrap()
}

fn has_flag(claw: &ClawScore, flag: &str) -> bool {
    claw.flags.iter().any(|f| f == flag)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// A figure the summary has (null when there was nothing to sum).
fn mm(v: Option<f64>) -> f64 {
    v.unwrap_or_else(|| panic!("no figure"))
}

/// Three cycles of four columns: 2 install frames + 3 x 6.
const SMALL: &str = "name = \"loc-small\"\n[[path]]\ncols = 4\ncycles = 3\n";

/// The run's inspection record and, beside it, the truth of the same frames.
fn positions(run_dir: &Path) -> Vec<(Position, TruePosition)> {
    let record: Vec<Position> = Position::read_run(run_dir)
        .unwrap()
        .into_iter()
        .filter(|p| p.check != "not_checked")
        .collect();
    let truth: Vec<TruePosition> =
        sgloc_domain::positions::read_lines(&run_dir.join("positions.truth.jsonl")).unwrap();
    assert_eq!(record.len(), truth.len(), "a truth line per recorded cycle");
    record
        .into_iter()
        .zip(truth)
        .inspect(|(r, t)| assert_eq!((r.sequence, r.cycle), (t.sequence, t.cycle)))
        .collect()
}

#[test]
fn default_session_every_claw_in_its_true_tube_with_and_without_the_update() {
    let dir = scratch("loc", "default");
    let mut errors = Vec::new();
    for (dynamic, run_id) in [(true, "dyn-on"), (false, "dyn-off")] {
        let config = pipeline(
            &dir,
            "pipeline.toml",
            None,
            &format!("[stages.extrinsics.params]\ndynamic_update = {dynamic}"),
        );
        let out = run(&config, run_id);
        let s = summary(&dir, run_id);
        assert_eq!(s.dynamic_update, Some(dynamic));
        assert_eq!(s.method, "plane");
        assert_eq!(s.claws.positions, 40);
        assert_eq!(s.claws.estimates, 160, "{:?}", s.claws);
        assert_eq!(s.claws.wrong_unflagged, 0, "{:?}", s.claws);
        if dynamic {
            assert_eq!(s.claws.in_true_tube, 160, "{:?}", s.claws);
            assert_eq!(s.probe_guides.right_tubes, 40);
            assert_eq!(s.extrinsics.count("dynamic_update"), 40);
        } else {
            assert!(!s.extrinsics.changes.contains_key("dynamic_update"));
        }
        let mean = mm(s.claw_error_mm.mean);
        let max = mm(s.claw_error_mm.max);
        assert!(
            mean > 0.0 && max >= mean && max < 12.5,
            "{}",
            s.claw_error_mm
        );
        assert_eq!(s.cycles.len(), 40);
        // The end of the run prints each cycle's claws and the summary's path.
        assert!(out.stdout.contains("summary: "), "{}", out.stdout);
        assert!(
            out.stdout
                .lines()
                .any(|l| l.trim_start().starts_with("40 ")),
            "{}",
            out.stdout
        );
        eprintln!(
            "dynamic_update {dynamic}: claw error mean {mean:.3} max {max:.3} mm; {}",
            s.claws
        );
        // The inspection record: a line per completed cycle, in order, each claw in its true
        // tube and the guides facing theirs.
        let lines = positions(&dir.join("recordings").join(run_id));
        assert_eq!(lines.len(), 40, "one line per cycle");
        assert!(lines
            .windows(2)
            .all(|w| w[0].0.cycle < w[1].0.cycle && w[0].0.time_ns < w[1].0.time_ns));
        for (record, truth) in lines.iter().filter(|_| dynamic) {
            for (claw, true_claw) in record.claws.iter().zip(&truth.claws) {
                assert_eq!(
                    claw.tube, true_claw.tube,
                    "cycle {}: claw {}",
                    record.cycle, claw.claw
                );
            }
            assert_eq!(
                record.guide_tubes,
                Some(truth.guide_tubes),
                "cycle {}",
                record.cycle
            );
            let body = record.body.expect("a pose at every cycle");
            assert!(
                (body.x_mm - truth.body.x_mm).hypot(body.y_mm - truth.body.y_mm) < 2.0,
                "cycle {}: {body:?} against {:?}",
                record.cycle,
                truth.body
            );
            assert_eq!(record.check, "consistent", "cycle {}", record.cycle);
        }
        errors.push((mean, max));
    }
    // The recording of the main job: image with detections, 3D camera, sheet, claws, robot and
    // the error series, all on the frame timeline (the sheet is static).
    let run_dir = dir.join("recordings/dyn-on");
    let files: Vec<PathBuf> = ["capture", "detect", "extrinsics", "snap", "fuse", "score"]
        .iter()
        .map(|s| run_dir.join(format!("{s}.rrd")))
        .collect();
    let entities = [
        "/camera/image",
        "/camera/image/markers",
        "/world/camera",
        "/world/tube_sheet",
        "/world/claws/estimates",
        "/world/claws/snapped",
        "/world/robot/body",
        "/world/robot/guides",
        "/score/claw1/error_mm",
        "/score/body_error_mm",
    ];
    let out = Command::new("python3")
        .arg(format!("{REPO}/tests/rrd_entities.py"))
        .arg(entities.join(","))
        .args(&files)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "rrd_entities.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let q: Value = serde_json::from_slice(&out.stdout).unwrap();
    for e in entities {
        assert!(
            !q[e]["columns"].as_array().unwrap().is_empty(),
            "{e} is not recorded: {q}"
        );
        if e != "/world/tube_sheet" {
            assert!(
                f(&q[e]["frame_rows"]) >= 40.0,
                "{e} has few rows on the frame timeline: {}",
                q[e]
            );
        }
    }
    assert!(q["/world/camera"]["columns"]
        .as_array()
        .unwrap()
        .iter()
        .any(|c| c == "Pinhole:image_from_camera"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Claw 1's marker knocked 18 mm off its axis for cycle 2: farther than any point of a 25 mm
/// triangular lattice is from its nearest tube (14.4 mm), so it snaps to a neighbour.
fn shifted_marker_scenario() -> String {
    format!("{SMALL}[[faults]]\nkind = \"marker_shift\"\nclaw = 1\noffset_mm = [0.0, 18.0]\ncycles = [2]\n").replace("loc-small", "loc-shift")
}

/// Cycle 2's line of the run's inspection record, whose claw 1 is in its true tube for review
/// with `why` and `needs_review`.
fn claw_1_reviewed_in_its_true_tube(run_dir: &Path, why: Review) -> Position {
    let (record, truth) = positions(run_dir)
        .into_iter()
        .find(|(r, _)| r.cycle == 2)
        .expect("cycle 2 recorded");
    let c1 = &record.claws[0];
    assert!(
        c1.review.contains(&why) && c1.review.contains(&Review::NeedsReview),
        "{record:?}"
    );
    assert_eq!(c1.tube, truth.claws[0].tube);
    record
}

/// With the watch for markers off their claws turned off, the displaced claw's estimate is its
/// marker's: the four-claw check corrects it into its tube and flags it.
#[test]
fn a_displaced_marker_is_corrected_by_the_consistency_check_and_flagged() {
    let scenario = shifted_marker_scenario();
    let dir = scratch("loc", "shift");
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(&scenario),
        "[stages.extrinsics.params]\nmarker_offset_mm = 0.0\n",
    );
    let out = run(&config, "shift");
    let s = summary(&dir, "shift");
    let c1 = claw(cycle(&s, 2), 1);
    assert!(
        mm(c1.error_mm) > 12.5,
        "the displaced claw's estimate: {c1}"
    );
    assert!(
        has_flag(c1, "corrected") && has_flag(c1, "needs_review"),
        "{c1}"
    );
    assert_eq!(
        c1.tube,
        Some(c1.true_tube),
        "corrected into its true tube: {c1}"
    );
    for n in [1, 3] {
        assert!(claw(cycle(&s, n), 1).flags.is_empty(), "cycle {n}");
    }
    assert_eq!(s.claws.wrong_unflagged, 0);
    assert_eq!(s.claws.in_true_tube, 12, "{:?}", s.claws);
    assert!(
        out.stderr.contains("REVIEW cycle 2: claw 1"),
        "review flags go to stderr:\n{}",
        out.stderr
    );
    // The inspection record says so too, with the corrected tube.
    let record = claw_1_reviewed_in_its_true_tube(&dir.join("recordings/shift"), Review::Corrected);
    assert_eq!(record.check, "corrected");
    let _ = std::fs::remove_dir_all(&dir);
}

/// With `marker_offset_mm = 3`, the pipeline sees the marker leave its claw while the claw still stands in the tube
/// cycle 1 left it in: the offset is learned there and taken off the claw's estimate after it
/// steps, so the claw is placed within a millimetre, in its tube, flagged `marker_offset` for
/// review (not corrected); when the marker is back on its axis the next cycle, it is said and
/// the claw's estimates are its marker's again.
#[test]
#[ignore = "timing: the claw stands in its known tube on a few frames, and with another pipeline beside it the check's answer can come after them (run alone with --ignored)"]
fn a_marker_knocked_off_its_claw_is_learned_where_the_claw_stands_and_taken_off_its_estimate() {
    // Four frames of the body's move, as a camera at a few frames a second sees it: the claw
    // stands in its known tube on all of them (with one, the check's answer can come back
    // after it on a busy machine, and the claw falls back to the four-claw check's correction).
    let scenario = shifted_marker_scenario()
        .replace("[[faults]]", "[gait]\nbody_move_frames = 4\n[[faults]]")
        .replace("loc-shift", "loc-offset");
    let dir = scratch("loc", "offset");
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(&scenario),
        "[stages.extrinsics.params]\nmarker_offset_mm = 3.0\n",
    );
    let out = run(&config, "offset");
    let s = summary(&dir, "offset");
    let c1 = claw(cycle(&s, 2), 1);
    assert!(mm(c1.error_mm) < 1.0, "through its marker's offset: {c1}");
    assert!(
        has_flag(c1, "marker_offset") && has_flag(c1, "needs_review") && !has_flag(c1, "corrected"),
        "{c1}"
    );
    assert_eq!(c1.tube, Some(c1.true_tube), "{c1}");
    for n in [1, 3] {
        let c = claw(cycle(&s, n), 1);
        assert!(c.flags.is_empty() && mm(c.error_mm) < 1.0, "cycle {n}: {c}");
    }
    assert_eq!(s.claws.wrong_unflagged, 0);
    assert_eq!(s.claws.in_true_tube, 12, "{:?}", s.claws);
    for said in [
        "claw 1's marker is off its claw",
        "REVIEW cycle 2: claw 1",
        "claw 1's marker is back on its claw",
    ] {
        assert!(
            out.stderr.contains(said),
            "`{said}` on stderr:\n{}",
            out.stderr
        );
    }
    claw_1_reviewed_in_its_true_tube(&dir.join("recordings/offset"), Review::MarkerOffset);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_camera_pan_between_positions_is_noticed_and_identification_stays_right() {
    let scenario = "name = \"loc-pan\"\n[[path]]\ncols = 4\ncycles = 4\n[[faults]]\nkind = \"camera_pan\"\nbefore_cycle = 3\npan_deg = 3.0\ntilt_deg = -1.0\n";
    let dir = scratch("loc", "pan");
    let config = pipeline(&dir, "pipeline.toml", Some(scenario), "");
    let out = run(&config, "pan");
    let s = summary(&dir, "pan");
    assert!(
        s.extrinsics.count("camera_moved") >= 1,
        "{}\n{}",
        s.extrinsics,
        out.stderr
    );
    assert_eq!(s.claws.in_true_tube, 16, "{:?}", s.claws);
    assert_eq!(s.claws.wrong_unflagged, 0);
    assert!(mm(s.claw_error_mm.max) < 3.0, "{}", s.claw_error_mm);
    // Without either watch (the markers', the sheet's) the same pan puts claws in wrong tubes
    // (the test can fail).
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(scenario),
        "[stages.extrinsics.params]\ncamera_move_threshold_px = 0.0\nsheet_move_threshold_px = 0.0\ndynamic_update = false",
    );
    run(&config, "pan-unwatched");
    let s = summary(&dir, "pan-unwatched");
    assert!(
        s.claws.in_true_tube < 16,
        "a 3 degree pan must matter: {}",
        s.claws
    );
    // The sheet alone sees it (the markers' watch off, no update): re-solved from the sheet,
    // every claw in its true tube.
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(scenario),
        "[stages.extrinsics.params]\ncamera_move_threshold_px = 0.0\ndynamic_update = false",
    );
    let out = run(&config, "pan-sheet");
    let s = summary(&dir, "pan-sheet");
    assert!(
        out.stderr.contains("re-solved from the sheet"),
        "{}",
        out.stderr
    );
    assert!(s.extrinsics.count("camera_moved") >= 1, "{}", s.extrinsics);
    // The sheet stage runs off the frame path at nice 10: on a loaded machine it sees the pan a
    // cycle late, and that cycle's claws may be a tube off, flagged for review (beside two
    // spinning processes: 13 of 16, the other 3 flagged); idle, all 16.
    let in_true = s.claws.in_true_tube;
    assert!(in_true >= 12, "at most one cycle's claws off: {}", s.claws);
    assert_eq!(s.claws.wrong_unflagged, 0, "{:?}", s.claws);
    eprintln!("the sheet alone: {in_true} of 16 in their true tube");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn every_marker_covered_for_one_position_invents_nothing_and_the_next_recovers() {
    // Three settled frames: on a loaded machine detect may pass over the first (it takes the
    // newest frame), and the cycle is then checked on the next, under the hose too.
    let scenario = "name = \"loc-cable\"\n[gait]\nsettled_frames = 3\n[[path]]\ncols = 4\ncycles = 3\n[[faults]]\nkind = \"cable\"\nclaws = [1, 2, 3, 4]\ncycles = [2]\n";
    let dir = scratch("loc", "cable");
    let config = pipeline(&dir, "pipeline.toml", Some(scenario), "");
    run(&config, "cable");
    let s = summary(&dir, "cable");
    let covered = cycle(&s, 2);
    for k in &covered.claws {
        assert!(
            k.tube.is_none() && k.error_mm.is_none(),
            "no claw position is invented: {k}"
        );
    }
    // The kinematics kept the body within a fraction of a pitch. On a loaded machine the
    // controller's reading can miss the cycle's last settled frame (the fuse waits 100 ms for
    // it): that frame then has no pose at all ("none", or "missing" when the fuse, behind,
    // published none for it; nothing invented either), and the kinematics must have carried
    // the body on the frames before it.
    if matches!(covered.pose_source.as_str(), "none" | "missing") {
        let text = Command::new("python3")
            .arg(format!("{REPO}/tests/rrd_text.py"))
            .arg("/logs/fuse")
            .arg(dir.join("recordings/cable/fuse.rrd"))
            .output()
            .unwrap();
        assert!(
            String::from_utf8_lossy(&text.stdout).contains("pose from the kinematics alone"),
            "{covered:?}"
        );
    } else {
        assert_eq!(covered.pose_source, "kinematics_only", "{covered:?}");
        assert!(mm(covered.body_error_mm) < 5.0, "{covered:?}");
    }
    let next = cycle(&s, 3);
    assert_eq!(next.pose_source, "vision");
    for k in &next.claws {
        assert_eq!(k.tube, Some(k.true_tube), "{k}");
    }
    assert_eq!(s.claws.estimates, 8);
    assert_eq!(s.claws.missing, 4);
    assert_eq!(s.claws.wrong_unflagged, 0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_killed_extrinsics_stage_resumes_with_the_current_extrinsics() {
    let dir = scratch("loc", "kill");
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(SMALL),
        "[stages.capture.params]\nrate_hz = 5.0",
    );
    let run_id = format!("kill-{}", std::process::id());
    let child = start(&config, &run_id);
    let state = dir
        .join("recordings")
        .join(&run_id)
        .join("extrinsics.state.json");
    let started = Instant::now();
    // Kill it once the first dynamic update is saved (cycle 1 completes at frame 7).
    loop {
        assert!(
            started.elapsed() < Duration::from_secs(600),
            "no dynamic update was saved"
        );
        let version = std::fs::read_to_string(&state)
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .and_then(|v| v["version"].as_u64());
        if version >= Some(2) {
            let pid = stage_pid(&run_id, "extrinsics", Some(0)).expect("extrinsics is running");
            unsafe { libc::kill(pid, libc::SIGKILL) };
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = finish(child, Duration::from_secs(600));
    assert!(
        out.stderr.contains("restarting `extrinsics`"),
        "{}",
        out.stderr
    );
    assert!(out.stderr.contains("resuming from"), "{}", out.stderr);
    let s = summary(&dir, &run_id);
    assert!(s.extrinsics.count("resumed") >= 1, "{}", s.extrinsics);
    assert_eq!(
        s.extrinsics.count("install"),
        1,
        "not re-installed: {}",
        s.extrinsics
    );
    // At most the frames in flight at the kill lost their estimates; every scored claw is right.
    assert_eq!(s.claws.wrong_unflagged, 0);
    assert_eq!(s.claws.in_true_tube, s.claws.snapped);
    assert!(s.claws.snapped >= 8, "{}", s.claws);
    assert!(dir
        .join("recordings")
        .join(&run_id)
        .join("extrinsics.restart1.rrd")
        .is_file());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A controller written elsewhere drives the pipeline: `examples/controller.py` (Python,
/// iceoryx2's bindings, the C header's layouts) publishes the joint readings and gait events on
/// its own clock, 37 ms ahead of the host's, in place of `sgloc-robot-sim`; the stages estimate
/// the offset and every claw lands in its true tube.
#[test]
fn a_python_controller_on_its_own_clock_drives_the_pipeline() {
    let dir = scratch("loc", "py-controller");
    // No simulated controller: its topics come from outside the pipeline.
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(SMALL),
        "remove = [\"stages.robot\"]\n[run]\nexternal_topics = [\"sgloc/extrinsics/install\", \"sgloc/robot/joint_state\", \"sgloc/robot/gait_events\"]",
    );
    let run_id = format!("pyctl-{}", std::process::id());
    let child = start(&config, &run_id);
    let controller = Command::new("python3")
        .arg(format!("{REPO}/examples/controller.py"))
        .args([
            "--scenario",
            dir.join("scenario.toml").to_str().unwrap(),
            "--run-id",
            &run_id,
            "--clock-offset-ms",
            "37",
        ])
        .arg("--world-clock")
        .arg(dir.join("recordings").join(&run_id).join("sim_clock.json"))
        .arg("--sgloc")
        .arg(exe("sgloc"))
        .arg("--wait")
        .arg("600")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = finish(child, Duration::from_secs(900));
    let py = controller.wait_with_output().unwrap();
    let py_err = String::from_utf8_lossy(&py.stderr);
    assert!(py.status.success(), "controller.py: {py_err}");
    assert!(py_err.contains("the session is over"), "{py_err}");
    let s = summary(&dir, &run_id);
    assert_eq!(s.claws.estimates, 12, "{:?}", s.claws);
    assert_eq!(s.claws.in_true_tube, 12, "{:?}", s.claws);
    assert_eq!(s.claws.wrong_unflagged, 0);
    assert_eq!(s.probe_guides.right_tubes, 3, "{:?}", s.probe_guides);
    // The stages found the controller's clock 37 ms ahead (within the transport's floor, the
    // smallest delay of a second of readings).
    let offset: f64 = out
        .stderr
        .lines()
        .find_map(|l| {
            l.split("[extrinsics] INFO: controller clock at the end: host = controller ")
                .nth(1)?
                .split(" ms")
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no clock estimate logged: {}", out.stderr));
    assert!((offset + 37.0).abs() < 5.0, "estimated {offset} ms");
    assert_eq!(positions(&dir.join("recordings").join(&run_id)).len(), 3);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The controller's clock is set a second ahead mid-session: the stages notice the step (it
/// holds for more than a few readings), log it, re-base the clock, and the association goes
/// on: every claw in its true tube.
#[test]
fn a_controller_clock_stepped_by_a_second_is_detected_and_the_association_recovers() {
    let dir = scratch("loc", "clock-step");
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(SMALL),
        "[stages.robot.params]\njitter_ms = 0.2\nclock_step = { at_s = 1.3, by_ms = 1000.0 }",
    );
    let out = run(&config, "clock-step");
    let stepped = |stage: &str| -> f64 {
        out.stderr
            .lines()
            .find_map(|l| {
                l.split(&format!("[{stage}] WARN: controller clock stepped by "))
                    .nth(1)?
                    .split(" ms")
                    .next()?
                    .parse()
                    .ok()
            })
            .unwrap_or_else(|| panic!("{stage} did not notice the step: {}", out.stderr))
    };
    for stage in ["extrinsics", "fuse"] {
        let by = stepped(stage);
        assert!((by - 1000.0).abs() < 5.0, "{stage}: stepped by {by} ms");
    }
    let s = summary(&dir, "clock-step");
    assert_eq!(s.claws.in_true_tube, 12, "{:?}", s.claws);
    assert_eq!(s.claws.wrong_unflagged, 0);
    assert_eq!(s.probe_guides.right_tubes, 3, "{:?}", s.probe_guides);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The controller stops answering for 1.5 s mid-session (SIGSTOP, then SIGCONT; the liveness
/// deadline is longer): the frames go on without it, the poses say the kinematics are missing,
/// and once it is back (its missed gait events first) every claw is in its true tube.
#[test]
fn frames_go_on_while_the_controller_is_silent_and_the_pose_says_so() {
    let dir = scratch("loc", "controller-silent");
    // Standing 2 s at each position, so a standing frame follows the outage.
    let scenario =
        format!("{SMALL}[gait]\nsettled_frames = 8\n").replace("loc-small", "loc-silent");
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(&scenario),
        "[stages.capture.params]\nrate_hz = 4.0",
    );
    let run_id = format!("silent-{}", std::process::id());
    let child = start(&config, &run_id);
    let run = dir.join("recordings").join(&run_id);
    let started = Instant::now();
    // Once the capture is into the first cycle (frame 4 of 41 at 4 frames/s).
    let pid = loop {
        assert!(
            started.elapsed() < Duration::from_secs(600),
            "the session never started"
        );
        let at = sgloc_runtime::cursor::read(&run.join("capture.cursor"))
            .ok()
            .flatten()
            .map_or(0, |c| c.next_sequence);
        if at >= 4 {
            break stage_pid(&run_id, "robot", Some(0)).expect("the controller runs");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(1500));
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let out = finish(child, Duration::from_secs(600));
    assert!(!out.stderr.contains("restarting `robot`"), "{}", out.stderr);
    assert!(
        out.stderr.contains(
            "no joint state from the controller at this frame: the pose has no kinematics"
        ),
        "{}",
        out.stderr
    );
    assert!(
        out.stderr
            .contains("no controller reading covers this frame's exposure"),
        "{}",
        out.stderr
    );
    let s = summary(&dir, &run_id);
    assert_eq!(s.claws.wrong_unflagged, 0, "{:?}", s.claws);
    assert_eq!(s.claws.in_true_tube, s.claws.snapped, "{}", s.claws);
    // A cycle checked while the controller was stopped may leave out a claw whose anchoring
    // it had not reported yet (nothing is invented); every cycle checked with the controller
    // back has all four in their true tubes, the last ones among them.
    let with_state: Vec<&CycleScore> = s
        .cycles
        .iter()
        .filter(|c| c.pose_source == "vision")
        .collect();
    assert!(
        with_state.len() >= 2 && with_state.last().unwrap().cycle == 3,
        "{:?}",
        s.cycles
    );
    for c in with_state {
        for k in &c.claws {
            assert_eq!(k.tube, Some(k.true_tube), "cycle {}: {k}", c.cycle);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_python_example_reads_robot_poses_that_match_the_summary() {
    let dir = scratch("loc", "python");
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(SMALL),
        "[stages.capture.params]\nrate_hz = 5.0",
    );
    let run_id = format!("py-{}", std::process::id());
    let child = start(&config, &run_id);
    let python = Command::new("python3")
        .arg(format!("{REPO}/examples/robot_pose_subscriber.py"))
        .arg(&run_id)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    finish(child, Duration::from_secs(600));
    let out = python.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "the example failed (pip install iceoryx2==0.10.0): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let poses: Vec<Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // Each pose's age since its publication, from the topic's SampleStamp header (one clock).
    assert!(
        poses.iter().all(|p| (0.0..1e6).contains(&f(&p["age_us"]))),
        "{poses:?}"
    );
    let s = summary(&dir, &run_id);
    assert_eq!(s.cycles.len(), 3);
    for c in &s.cycles {
        let pose = poses
            .iter()
            .find(|p| p["sequence"] == c.frame)
            .unwrap_or_else(|| panic!("no pose of frame {}", c.frame));
        let body_mm = c.body_mm.unwrap_or_else(|| panic!("no body in {c}"));
        for k in 0..2 {
            assert!(
                (f(&pose["body_mm"][k]) - body_mm[k]).abs() < 1e-9,
                "{pose} vs {c}"
            );
        }
        assert_eq!(pose["guide_tubes"], serde_json::json!(c.guide_tubes));
        assert_eq!(pose["pose_source"], c.pose_source.as_str());
        for k in &c.claws {
            let p = pose["claws"]
                .as_array()
                .unwrap()
                .iter()
                .find(|p| p["claw"] == k.claw)
                .unwrap();
            assert_eq!(p["tube"], serde_json::json!(k.tube));
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_install_comes_from_sgloc_calibrate_checked_by_the_sheet_and_missing_markers_are_named() {
    // The robot stands 20 frames (10 s at 2 Hz) at install with claw 4's marker under a hose.
    let scenario = "name = \"loc-calibrate\"\n[gait]\ninstall_frames = 20\n[[path]]\ncols = 4\ncycles = 2\n[[faults]]\nkind = \"cable\"\nclaws = [4]\ncycles = [0]\n";
    let dir = scratch("loc", "calibrate");
    // Rendered beforehand, so the frames flow at the configured rate while the operator types.
    std::fs::write(dir.join("render.toml"), scenario).unwrap();
    let out = Command::new(exe("sgloc"))
        .args(["sim", "--scenario"])
        .arg(dir.join("render.toml"))
        .arg("--out")
        .arg(dir.join("ds"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = std::fs::remove_dir_all(dir.join("ds"));
    // No install entry in the file: the stage waits for the operator.
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(scenario),
        "remove = [\"stages.extrinsics.params.install\"]\n[stages.capture.params]\nrate_hz = 2.0",
    );
    let run_id = format!("cal-{}", std::process::id());
    let child = start(&config, &run_id);
    let calibrate = |claws: &[&str], timeout: &str| {
        let mut c = Command::new(exe("sgloc"));
        c.args(["calibrate", &run_id, "--config"])
            .arg(&config)
            .args(["--timeout", timeout]);
        for claw in claws {
            c.args(["--claw", claw]);
        }
        c.output().unwrap()
    };
    // No count: the tubes the sheet sees the claws in (claw 4's marker is under the hose),
    // and nothing installed.
    let out = calibrate(&[], "30");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for line in [
        "claw 1: the sheet sees it in R41C43",
        "claw 2: the sheet sees it in R41C25",
        "claw 3: the sheet sees it in R36C25",
    ] {
        assert!(stdout.contains(line), "{stdout}");
    }
    assert!(
        stdout.contains("--confirm") && !stdout.contains("extrinsics version"),
        "{stdout}"
    );
    // The whole pattern one tube along the rows: refused before anything is installed, each
    // claw named with its entered tube and the sheet's.
    let out = calibrate(&["1=41,45", "2=41,27", "3=36,27", "4=36,45"], "30");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    for line in [
        "claw 1: entered R41C45, the sheet sees it in R41C43",
        "claw 3: entered R36C27, the sheet sees it in R36C25",
    ] {
        assert!(stderr.contains(line), "{stderr}");
    }
    assert!(
        stderr.contains("REFUSED")
            && stderr.contains("whole pattern is moved by +0 rows and +2 columns"),
        "{stderr}"
    );
    // Claw 4 a column off while its marker is under the hose: neither the sheet nor the solve
    // can see it, the robot's claw pattern does.
    let out = calibrate(&["1=41,43", "2=41,25", "3=36,25", "4=36,44"], "30");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{stderr}");
    assert!(
        stderr.contains("REFUSED (refused_by_pattern)")
            && stderr.contains("claw 4: entered R36C44, its marker is not seen; the claw pattern of the others puts it in R36C43  <-- OFF THE CLAW PATTERN"),
        "{stderr}"
    );
    // Claws 1, 2 and 4: only two of their markers are seen, and the answer says which is not.
    let out = calibrate(&["1=41,43", "2=41,25", "4=36,43"], "3");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("claws [4]"), "{stderr}");
    // The sheet's tubes, confirmed: three claws' markers are enough.
    let out = Command::new(exe("sgloc"))
        .args([
            "calibrate",
            &run_id,
            "--confirm",
            "--timeout",
            "30",
            "--config",
        ])
        .arg(&config)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("extrinsics version 1") && stdout.contains("3 markers"),
        "{stdout}"
    );
    // Latched: a late reader gets the extrinsics in force at once.
    let out = Command::new(exe("sgloc"))
        .args(["calibrate", &run_id, "--show", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    let shown = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && shown.contains("extrinsics version 1 (install)"),
        "{shown}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = finish(child, Duration::from_secs(900));
    assert!(
        out.stderr
            .contains("install entry refused: claw 1 entered R41C45"),
        "{}",
        out.stderr
    );
    assert!(
        out.stderr
            .contains("install from the sheet: extrinsics from 3 markers")
            && out.stderr.contains("confirmed by the sheet"),
        "{}",
        out.stderr
    );
    let s = summary(&dir, &run_id);
    assert_eq!(s.claws.wrong_unflagged, 0);
    assert_eq!(s.claws.in_true_tube, 8, "{:?}", s.claws);
    // A run that is not there is named.
    let out = Command::new(exe("sgloc"))
        .args([
            "calibrate",
            "no-such-run",
            "--claw",
            "1=1,1",
            "--claw",
            "2=1,2",
            "--claw",
            "3=2,2",
            "--config",
        ])
        .arg(&config)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no-such-run"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.starts_with("sgloc_no-such-run_"))
        .collect();
    assert!(
        left.is_empty(),
        "calibrating a run that is not there left {left:?} in /dev/shm"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// An install entry in the pipeline file is checked by the sheet as `sgloc calibrate`'s is:
/// the whole pattern one row off is refused (on the launcher's stderr and in the recording,
/// naming each claw with both tubes) and no claw is placed from it; `from = "sheet"` installs
/// every claw in its true tube without a count.
#[test]
fn an_install_entry_the_sheet_contradicts_places_no_claw_and_one_from_the_sheet_needs_no_count() {
    // Four frames at install (the default two): frame 0 comes before the controller's first
    // reading (no claw known anchored), and on a loaded machine the detect stage's first full
    // scan can take longer than a frame, so frame 1 was skipped and the install never ran. A
    // robot stands still at install for as long as the operator takes; this test is about the
    // sheet's answer.
    let scenario =
        "name = \"loc-entry\"\n[gait]\ninstall_frames = 4\n[[path]]\ncols = 4\ncycles = 2\n";
    for (name, entry) in [
        (
            "shifted",
            "tubes = [[42, 43], [42, 25], [37, 25], [37, 43]]",
        ),
        ("sheet", "from = \"sheet\""),
    ] {
        let dir = scratch("loc", &format!("entry-{name}"));
        // The install waits for the sheet's answer on its frame: on a loaded machine the sheet
        // stage (nice 10) took over the default 3 s, and this test is about the answer.
        let config = pipeline(
            &dir,
            "pipeline.toml",
            Some(scenario),
            &format!(
                "remove = [\"stages.extrinsics.params.install.scenario\"]\n[stages.extrinsics.params]\nsheet_wait_ms = 60000.0\n[stages.extrinsics.params.install]\n{entry}"
            ),
        );
        let run_id = format!("entry-{name}-{}", std::process::id());
        let out = finish(start(&config, &run_id), Duration::from_secs(600));
        let s = summary(&dir, &run_id);
        assert_eq!(s.claws.wrong_unflagged, 0, "{:?}", s.claws);
        let run = dir.join("recordings").join(&run_id);
        let positions = std::fs::read_to_string(run.join("positions.jsonl")).unwrap();
        if name == "shifted" {
            for claw in 1..=4 {
                let (row, col) = [(41, 43), (41, 25), (36, 25), (36, 43)][claw - 1];
                let named = format!(
                    "claw {claw} entered R{}C{col}, the sheet sees it in R{row}C{col}",
                    row + 1
                );
                assert!(out.stderr.contains(&named), "{}", out.stderr);
            }
            assert!(
                out.stderr
                    .contains("whole pattern is moved by +1 rows and +0 columns"),
                "{}",
                out.stderr
            );
            assert_eq!(s.claws.estimates, 0, "{:?}", s.claws);
            assert!(
                !positions.is_empty() && !positions.contains("\"tube\":["),
                "a claw placed from a refused entry: {positions}"
            );
            let text = Command::new("python3")
                .arg(format!("{REPO}/tests/rrd_text.py"))
                .arg("/logs/extrinsics")
                .arg(run.join("extrinsics.rrd"))
                .output()
                .unwrap();
            assert!(
                text.status.success(),
                "rrd_text.py: {}",
                String::from_utf8_lossy(&text.stderr)
            );
            let texts = String::from_utf8_lossy(&text.stdout);
            assert!(
                texts.contains(
                    "install entry refused: claw 1 entered R42C43, the sheet sees it in R41C43"
                ),
                "{texts}"
            );
        } else {
            assert!(
                out.stderr
                    .contains("install from the sheet: extrinsics from 4 markers")
                    && out.stderr.contains("confirmed by the sheet"),
                "{}",
                out.stderr
            );
            assert!(s.claws.estimates >= 8, "{:?}", s.claws);
            assert_eq!(s.claws.in_true_tube, s.claws.estimates, "{}", s.claws);
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn viewer_streams_every_stage_live_beside_the_files() {
    // A Rerun gRPC server that saves what it receives stands in for an operator's viewer.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let dir = scratch("loc", "viewer");
    let saved = dir.join("viewer.rrd");
    let mut server = Command::new("rerun");
    server
        .args(["--port", &port.to_string(), "--save"])
        .arg(&saved)
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    // A test run started in the background of a shell ignores SIGINT, and so would the server
    // (it then installs no handler of its own): it stops on SIGINT as under a terminal.
    // Safety: only async-signal-safe calls between fork and exec.
    unsafe {
        std::os::unix::process::CommandExt::pre_exec(&mut server, || {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    let mut server = server
        .spawn()
        .expect("the rerun CLI (pip install rerun-sdk==0.36.3)");
    let started = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "rerun did not listen on {port}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let config = pipeline(&dir, "pipeline.toml", Some(SMALL), "");
    let child = Command::new(exe("sgloc"))
        .args([
            "run",
            "--quiet",
            "--run-id",
            "viewer",
            "--viewer",
            &format!("rerun+http://127.0.0.1:{port}/proxy"),
            "--config",
        ])
        .arg(&config)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = finish(child, Duration::from_secs(600));
    assert!(
        out.stderr
            .contains("streaming every stage to the Rerun viewer"),
        "{}",
        out.stderr
    );
    unsafe { libc::kill(server.id() as i32, libc::SIGINT) };
    let asked = Instant::now();
    while server.try_wait().unwrap().is_none() {
        if asked.elapsed() > Duration::from_secs(60) {
            let _ = server.kill();
            panic!("the rerun server did not stop within 60 s of SIGINT");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    // The files are written as before, and the viewer got every stage's data.
    assert_eq!(summary(&dir, "viewer").claws.in_true_tube, 12);
    let entities = [
        "/camera/image",
        "/world/claws/estimates",
        "/world/claws/snapped",
        "/world/robot/body",
        "/score/claw1/error_mm",
    ];
    let q = Command::new("python3")
        .arg(format!("{REPO}/tests/rrd_entities.py"))
        .arg(entities.join(","))
        .arg(&saved)
        .output()
        .unwrap();
    assert!(q.status.success(), "{}", String::from_utf8_lossy(&q.stderr));
    let q: Value = serde_json::from_slice(&q.stdout).unwrap();
    for e in entities {
        assert!(
            f(&q[e]["frame_rows"]) >= 10.0,
            "{e} did not reach the viewer: {q}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// What a headless Chromium shows of a page: its DOM after load, and a screenshot.
fn browse(page: &Path, shot: &Path) -> String {
    let url = format!("file://{}", page.canonicalize().unwrap().display());
    let base = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
    ];
    let dom = Command::new("chromium")
        .args(base)
        .args(["--dump-dom", &url])
        .output()
        .expect("chromium (apt install chromium)");
    assert!(
        dom.status.success(),
        "chromium --dump-dom: {}",
        String::from_utf8_lossy(&dom.stderr)
    );
    let screenshot = Command::new("chromium")
        .args(base)
        .args([
            "--window-size=1400,2400",
            &format!("--screenshot={}", shot.display()),
            &url,
        ])
        .output()
        .unwrap();
    assert!(
        screenshot.status.success() && shot.is_file(),
        "chromium --screenshot: {}",
        String::from_utf8_lossy(&screenshot.stderr)
    );
    String::from_utf8(dom.stdout).unwrap()
}

/// Pixels of a screenshot within 12 of `rgb` on every channel.
fn pixels_of(shot: &Path, rgb: [u8; 3]) -> usize {
    use opencv::prelude::*;
    let img =
        opencv::imgcodecs::imread(shot.to_str().unwrap(), opencv::imgcodecs::IMREAD_COLOR).unwrap();
    let bytes = img.data_bytes().unwrap();
    bytes
        .chunks_exact(3)
        .filter(|p| (0..3).all(|k| (i32::from(p[2 - k]) - i32::from(rgb[k])).abs() <= 12))
        .count()
}

/// The session's report (`sgloc run` writes it at the end) as a browser shows it: the maps with
/// the corrected claw's tube in doubt, a table row per recorded cycle, the figures; and the
/// viewer layout in the run's recordings, read back with the Rerun SDK.
#[test]
fn the_session_report_shows_the_map_and_the_flags_in_a_browser_and_the_layout_reads_back() {
    use sgloc_domain::sheet_map::Category;
    let dir = scratch("loc", "report");
    // The watch for markers off their claws off: the four-claw check corrects the claw, and
    // the report shows a corrected claw.
    let config = pipeline(
        &dir,
        "pipeline.toml",
        Some(&shifted_marker_scenario()),
        "[stages.extrinsics.params]\nmarker_offset_mm = 0.0\n",
    );
    let out = run(&config, "report");
    let run_dir = dir.join("recordings/report");
    let index = run_dir.join("report/index.html");
    assert!(
        out.stdout.contains("report: ") && index.is_file(),
        "{}",
        out.stdout
    );
    let records = positions(&run_dir);
    assert_eq!(records.len(), 3);

    // The CSVs: a line per cycle; a line per guide and cycle with the record's tubes.
    let report = run_dir.join("report");
    let cycles = read_cycles(&report.join(CYCLES_FILE)).unwrap();
    assert_eq!(cycles.len(), records.len(), "{cycles:?}");
    let guides = read_guide_tubes(&report.join(GUIDE_TUBES_FILE)).unwrap();
    assert_eq!(guides.len(), 2 * records.len(), "{guides:?}");
    for (r, _) in &records {
        let c = cycles.iter().find(|c| c.cycle == r.cycle).unwrap();
        assert_eq!(c.frame, r.sequence);
        assert_eq!(c.claws.len(), r.claws.len());
        for (cell, claw) in c.claws.iter().zip(&r.claws) {
            let cell = cell
                .as_ref()
                .expect("every claw of the record has its columns");
            assert_eq!((cell.source, &cell.review), (claw.source, &claw.review));
            assert_eq!(cell.tube, claw.label.clone().unwrap_or_default());
        }
        let g = r.guide_tubes.expect("guides known at every cycle");
        for (k, tube) in g.iter().enumerate() {
            let row = guides
                .iter()
                .find(|f| f.cycle == r.cycle && usize::from(f.guide) == k + 1)
                .unwrap();
            assert_eq!(row.tube, *tube);
            assert_eq!(
                row.flags.iter().any(|f| f == "corrected"),
                r.cycle == 2,
                "{row:?}"
            );
            // The plant's name (the default site keeps the sheet's numbers) and what it is.
            assert_eq!(row.label, format!("R{}C{}", tube[0], tube[1]), "{row:?}");
            assert_eq!(c.guide_tubes[k], row.label);
            assert_eq!(row.status, Some(TubeStatus::InService), "{row:?}");
        }
    }

    // The page as Chromium shows it.
    let shot = dir.join("report.png");
    let dom = browse(&index, &shot);
    assert!(dom.contains("<span id=\"run\">report</span>"), "{dom}");
    assert_eq!(
        dom.matches("<tr data-cycle=").count(),
        records.len(),
        "a table row per cycle"
    );
    let flagged = dom
        .split("<tr data-cycle=\"2\">")
        .nth(1)
        .and_then(|r| r.split("</tr>").next())
        .expect("cycle 2's row");
    assert!(
        flagged.contains("class=\"flag\"")
            && flagged.contains("corrected")
            && flagged.contains("needs_review"),
        "{flagged}"
    );
    for (key, value) in [
        ("cycles", "3"),
        ("corrected", "1"),
        ("needs_review", "1"),
        ("doubt", "3"),
        ("faced", "6"),
    ] {
        assert!(
            dom.contains(&format!("<tr data-key=\"{key}\"><th>")),
            "{key}"
        );
        let row = dom
            .split(&format!("<tr data-key=\"{key}\">"))
            .nth(1)
            .unwrap()
            .split("</tr>")
            .next()
            .unwrap();
        assert!(row.ends_with(&format!("<td>{value}</td>")), "{key}: {row}");
    }
    assert!(dom.contains("<tr data-key=\"in_true_tube\"><th>claws in their true tube / estimated</th><td>12 / 12</td>"), "{dom}");
    // The maps are on the screen: the faced tubes' green and the doubtful tubes' red fill far
    // more than their legend dots (about 200 pixels each).
    let faced = pixels_of(&shot, Category::Faced.rgb());
    let doubt = pixels_of(&shot, Category::Doubt.rgb());
    let visited = pixels_of(&shot, Category::Visited.rgb());
    assert!(
        faced > 2000 && doubt > 1500 && visited > 2000,
        "faced {faced}, doubt {doubt}, visited {visited} pixels"
    );

    // The viewer layout: one blueprint in the run's files, the views of the table.
    let files = sgloc_runtime::recording::run_recordings(&run_dir).unwrap();
    let read = Command::new("python3")
        .arg(format!("{REPO}/tests/rrd_blueprint.py"))
        .args(&files)
        .output()
        .unwrap();
    assert!(
        read.status.success(),
        "rrd_blueprint.py: {}",
        String::from_utf8_lossy(&read.stderr)
    );
    let layouts: Value = serde_json::from_slice(&read.stdout).unwrap();
    let layouts = layouts["blueprints"].as_array().unwrap();
    assert_eq!(layouts.len(), 1, "one layout per run: {layouts:?}");
    let layout = &layouts[0];
    assert_eq!(
        layout["application_id"], "sgloc",
        "the stages' application id (run.application_id)"
    );
    assert_eq!(layout["auto_views"], false);
    let views = layout["views"].as_array().unwrap();
    assert_eq!(views.len(), sgloc_runtime::layout::VIEWS.len());
    for spec in sgloc_runtime::layout::VIEWS {
        let v = views
            .iter()
            .find(|v| v["name"] == spec.name)
            .unwrap_or_else(|| panic!("no view {}: {views:?}", spec.name));
        assert_eq!(
            (v["class"].as_str().unwrap(), v["origin"].as_str().unwrap()),
            (spec.kind.class(), spec.origin),
            "{}",
            spec.name
        );
        assert_eq!(
            v["contents"],
            serde_json::json!(spec.contents),
            "{}",
            spec.name
        );
    }
    // Every view hangs under the root container.
    let containers = layout["containers"].as_array().unwrap();
    let mut reached = vec![format!("/container/{}", layout["root"].as_str().unwrap())];
    let mut i = 0;
    while i < reached.len() {
        if let Some(c) = containers
            .iter()
            .find(|c| format!("/container/{}", c["id"].as_str().unwrap()) == reached[i])
        {
            reached.extend(
                c["children"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_str().unwrap().to_owned()),
            );
        }
        i += 1;
    }
    for v in views {
        assert!(
            reached.contains(&format!("/view/{}", v["id"].as_str().unwrap())),
            "{} is not in the layout",
            v["name"]
        );
    }
    // And what the views show is in the recordings: the map, the camera, the plots.
    let entities = [
        "/map/tubes/in_service",
        "/map/tubes/visited",
        "/map/tubes/faced",
        "/map/tubes/doubt",
        "/map/path",
        "/map/robot/claws",
        "/map/robot/guides",
        "/map/robot/body",
        "/map/labels",
        "/camera/image",
        "/camera/image/snapped_tubes",
        "/score/claw1/error_mm",
        "/snap/claw1/margin_mm",
        "/extrinsics/rms_px",
        "/world/robot/body",
        // The second witness: the sheet's plots, its openings over the image, the shift of its view.
        "/sheet/openings_matched",
        "/sheet/runner_up_margin_cells",
        "/camera/image/sheet/openings",
        "/extrinsics/sheet_shift_px",
    ];
    let read = Command::new("python3")
        .arg(format!("{REPO}/tests/rrd_entities.py"))
        .arg(entities.join(","))
        .args(&files)
        .output()
        .unwrap();
    assert!(
        read.status.success(),
        "rrd_entities.py: {}",
        String::from_utf8_lossy(&read.stderr)
    );
    let q: Value = serde_json::from_slice(&read.stdout).unwrap();
    for e in entities {
        assert!(
            !q[e]["columns"].as_array().unwrap().is_empty(),
            "{e} is not recorded: {}",
            q[e]
        );
    }
    assert_eq!(
        q["/map/tubes/doubt"]["frame_rows"].as_u64(),
        Some(3),
        "logged at each cycle: {}",
        q["/map/tubes/doubt"]
    );
    // The robot on the map and the snapped tubes in the image: at every frame with a pose.
    for e in ["/map/robot/claws", "/camera/image/snapped_tubes"] {
        assert!(q[e]["frame_rows"].as_u64().unwrap() >= 15, "{e}: {}", q[e]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `sgloc run --check --config CONFIG`: whether the pipeline file is refused, and the words.
fn check(config: &Path) -> (bool, String) {
    let out = Command::new(exe("sgloc"))
        .args(["run", "--check", "--config"])
        .arg(config)
        .output()
        .unwrap();
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

/// Another steam generator: a square-pitch sheet (24.89 mm) with its own robot (16 columns by
/// 5 rows) and the plant's numbering (`R{row}C{col} {leg}`, rows counted from the divider lane
/// on both legs), as `pipeline.square.toml` plays it. The whole pipeline: every claw in its
/// true tube and the sheet the second witness on that sheet; the record, the report and the
/// summary write each tube as the plant does. An install entry in the plant's numbering with
/// the pattern one row off is refused naming both tubes the plant's way; one in the sheet's
/// own numbers, and a tube map that contradicts its lattice, are refused naming the field, the
/// file, the line and the cell.
#[test]
fn a_square_sheet_runs_with_its_robot_and_every_tube_is_written_as_the_plant_numbers_it() {
    let dir = scratch("loc", "square");
    let square = Path::new(REPO).join("pipeline.square.toml");
    let config = sgloc_runtime::PipelineConfig::load(&square).unwrap();
    let site = sgloc_domain::site::site_of(&config).unwrap();
    let sheet = site.sheet(&config).unwrap();
    let names = site.names(&sheet).unwrap();
    let overlay = |name: &str, extra: &str| {
        let path = dir.join(format!("{name}.toml"));
        let text = format!(
            "base = \"{}\"\n{extra}\n[run]\nrecordings_dir = \"{}\"\n",
            square.display(),
            dir.join("recordings").display()
        );
        std::fs::write(&path, text).unwrap();
        path
    };
    let run_id = format!("square-{}", std::process::id());
    let out = finish(
        start(&overlay("plays", ""), &run_id),
        Duration::from_secs(900),
    );
    let s = summary(&dir, &run_id);
    assert_eq!(s.claws.estimates, 32, "{:?}", s.claws);
    assert_eq!(s.claws.in_true_tube, 32, "{}\n{}", s.claws, out.stderr);
    let run = dir.join("recordings").join(&run_id);
    let mut witnessed = 0;
    for (p, t) in positions(&run) {
        assert_ne!(p.verified, "disagree", "cycle {}: {p:?}", p.cycle);
        witnessed += usize::from(p.verified == "sheet");
        for (c, truth) in p.claws.iter().zip(&t.claws) {
            let tube = c.tube.expect("placed");
            assert_eq!(Some(tube), truth.tube);
            let label = c.label.as_deref().expect("a placed claw's tube is named");
            assert_eq!(
                label,
                names.label(sgloc_geometry::TubeId {
                    row: tube[0],
                    col: tube[1]
                })
            );
            let (front, leg) = label.split_once(' ').expect("`R{row}C{col} {leg}`");
            assert!(
                front.starts_with('R') && front.contains('C') && leg == "HL",
                "{label}"
            );
        }
        assert_eq!(
            p.guide_status.clone(),
            Some(["in_service".to_owned(), "in_service".to_owned()]),
            "{p:?}"
        );
    }
    assert!(witnessed >= 4, "the sheet verified {witnessed} of 8 cycles");
    let guides = read_guide_tubes(&run.join("report").join(GUIDE_TUBES_FILE)).unwrap();
    assert!(
        !guides.is_empty()
            && guides
                .iter()
                .all(|g| g.label.ends_with(" HL") && g.status == Some(TubeStatus::InService)),
        "{guides:?}"
    );
    let table = std::fs::read_to_string(run.join("summary.txt")).unwrap();
    assert!(table.contains(" HL 0."), "{table}");

    // The pattern one row off, in the plant's numbering: refused, in the plant's words.
    let install: Vec<sgloc_geometry::TubeId> = [[33, 56], [33, 40], [28, 40], [28, 56]]
        .iter()
        .map(|t| sgloc_geometry::TubeId {
            row: t[0],
            col: t[1],
        })
        .collect();
    let off: Vec<String> = install
        .iter()
        .map(|t| {
            names.label(sgloc_geometry::TubeId {
                row: t.row + 1,
                col: t.col,
            })
        })
        .collect();
    let entry = format!(
        "remove = [\"stages.extrinsics.params.install.scenario\"]\n[stages.extrinsics.params]\nsheet_wait_ms = 60000.0\n[stages.extrinsics.params.install]\ntubes = [{}]\n",
        off.iter().map(|t| format!("\"{t}\"")).collect::<Vec<_>>().join(", ")
    );
    let run_id = format!("square-off-{}", std::process::id());
    let out = finish(
        start(&overlay("off", &entry), &run_id),
        Duration::from_secs(900),
    );
    let s = summary(&dir, &run_id);
    assert_eq!(
        s.claws.estimates, 0,
        "a claw placed from a refused entry: {}",
        s.claws
    );
    for (claw, (t, typed)) in install.iter().zip(&off).enumerate() {
        let named = format!(
            "claw {} entered {typed}, the sheet sees it in {}",
            claw + 1,
            names.label(*t)
        );
        assert!(
            out.stderr.contains(&named),
            "`{named}` not in {}",
            out.stderr
        );
    }

    // One claw a column off the robot's pattern in the pipeline file: refused before any
    // process starts, naming the claw and the tube the other three put it in.
    let mut one_off: Vec<String> = install.iter().map(|t| names.label(*t)).collect();
    one_off[0] = names.label(sgloc_geometry::TubeId {
        row: install[0].row,
        col: install[0].col + 1,
    });
    let entry = format!(
        "remove = [\"stages.extrinsics.params.install.scenario\"]\n[stages.extrinsics.params.install]\ntubes = [{}]\n",
        one_off.iter().map(|t| format!("\"{t}\"")).collect::<Vec<_>>().join(", ")
    );
    let (ok, words) = check(&overlay("one-off", &entry));
    let named = format!(
        "claw 1 entered {}, but the robot's claw pattern puts it in {}",
        one_off[0],
        names.label(install[0])
    );
    assert!(!ok && words.contains(&named), "`{named}` not in {words}");

    // The sheet's own numbers where the plant numbers its tubes otherwise: not guessed at.
    let numbers = "remove = [\"stages.extrinsics.params.install.scenario\"]\n[stages.extrinsics.params.install]\ntubes = [[33, 56], [33, 40], [28, 40], [28, 56]]\n";
    let (ok, words) = check(&overlay("numbers", numbers));
    assert!(
        !ok && words.contains("install.tubes[0]") && words.contains("R{row}C{col} {leg}"),
        "{words}"
    );

    // A tube map whose line puts a tube in another's cell.
    let mut csv = String::from("row,col,x_mm,y_mm,status\n");
    let lattice = sheet.lattice().unwrap();
    for t in lattice.tubes() {
        csv += &format!(
            "{},{},{:.3},{:.3},ok\n",
            t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
        );
    }
    let lines: Vec<&str> = csv.lines().collect();
    let (a, b): (Vec<&str>, Vec<&str>) = (
        lines[40].split(',').collect(),
        lines[41].split(',').collect(),
    );
    let bad = csv.replacen(
        lines[41],
        &format!("{},{},{},{},ok", b[0], b[1], a[2], a[3]),
        1,
    );
    std::fs::write(dir.join("tubes.csv"), bad).unwrap();
    let map = format!(
        "[site.sheet]\nmap = \"{}\"\n",
        dir.join("tubes.csv").display()
    );
    let (ok, words) = check(&overlay("map", &map));
    assert!(
        !ok && words.contains("tubes.csv")
            && words.contains("line 42")
            && words.contains("two tubes in one cell"),
        "{words}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
