//! End-to-end tests: `sgloc run` starting real stage processes over iceoryx2, checked through
//! the recordings with Rerun's own reader (`tests/rrd_query.py`, rerun-sdk 0.36.3).
//!
//! The stage binaries must be built beside `sgloc` (`cargo build --release --workspace --bins`).

mod common;
use common::{exe, scratch, stage_pid, REPO};

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn sgloc() -> Command {
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_sgloc"));
    for stage in ["sgloc-capture", "sgloc-detect", "sgloc-robot-sim"] {
        assert!(
            exe.with_file_name(stage).is_file(),
            "{stage} is not built beside {}: run `cargo build --release --workspace --bins` first",
            exe.display()
        );
    }
    Command::new(exe)
}

fn pipeline(dir: &Path, source: &str, rate_hz: f64, repeat: u32, refinement: &str) -> PathBuf {
    let text = format!(
        r#"
[run]
recordings_dir = "recordings"
upstream_timeout_ms = 3000
shutdown_grace_ms = 3000

[stages.capture]
exe = "sgloc-capture"
outputs = {{ frames = "it/frames" }}
restart = {{ mode = "on-failure", max_restarts = 2 }}

[stages.capture.params]
source = "{source}"
rate_hz = {rate_hz}
repeat = {repeat}
log_image = "jpeg"
log_image_max_hz = 0.0

[stages.detect]
exe = "sgloc-detect"
inputs = {{ frames = "it/frames" }}
outputs = {{ detections = "it/detections" }}
restart = {{ mode = "on-failure", max_restarts = 2 }}

[stages.detect.params]
robot_marker_ids = [40, 98, 62, 23, 124, 203]

[stages.detect.params.aruco]
dictionary = "DICT_6X6_250"
corner_refinement = "{refinement}"
"#
    );
    let path = dir.join("pipeline.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// `config` with `overlay` (pipeline TOML) on top: an overlay file beside it, as a user would
/// write one.
fn with_overlay(config: &Path, overlay: &str) -> PathBuf {
    let path = config.with_extension("overlay.toml");
    std::fs::write(
        &path,
        format!("base = \"{}\"\n{overlay}\n", config.display()),
    )
    .unwrap();
    path
}

fn aruco_dir() -> String {
    format!("dir:{REPO}/tests/data/aruco")
}

fn wait_with_timeout(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            panic!("sgloc run did not finish within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn rrd_query(files: &[PathBuf]) -> Value {
    let out = Command::new("python3")
        .arg(format!("{REPO}/tests/rrd_query.py"))
        .args(files)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "rrd_query.py failed (pip install rerun-sdk==0.36.3): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn rerun_verify(file: &Path) {
    let out = Command::new("rerun")
        .args(["rrd", "verify"])
        .arg(file)
        .output()
        .expect("rerun CLI");
    assert!(
        out.status.success(),
        "rerun rrd verify {}: {}{}",
        file.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The frames a detect stage marked as skipped (it fell behind and took a newer one) in `files`.
fn skipped_marks(files: &[PathBuf]) -> Vec<u64> {
    let out = Command::new("python3")
        .arg(format!("{REPO}/tests/rrd_entities.py"))
        .arg("/inputs/frames/skipped")
        .args(files)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "rrd_entities.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let marks: Value = serde_json::from_slice(&out.stdout).unwrap();
    marks["/inputs/frames/skipped"]["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_u64().unwrap())
        .collect()
}

fn frames_of(q: &Value, file: &Path) -> Vec<u64> {
    q["files"][file.to_str().unwrap()]["markers"]
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.parse().unwrap())
        .collect()
}

#[test]
fn real_photo_markers_match_published_gold_corners() {
    let dir = scratch("it", "gold");
    // The contrib test's condition: default detector parameters, no corner refinement.
    let config = pipeline(&dir, &aruco_dir(), 0.0, 1, "none");
    let out = sgloc()
        .args(["run", "--run-id", "gold", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "sgloc run failed: {stderr}");
    assert!(stderr.contains("recording:"), "{stderr}");

    let run = dir.join("recordings/gold");
    let detect = run.join("detect.rrd");
    rerun_verify(&detect);
    rerun_verify(&run.join("capture.rrd"));
    let q = rrd_query(&[detect.clone(), run.join("capture.rrd")]);
    let file = &q["files"][detect.to_str().unwrap()];
    assert_eq!(file["application_id"].as_str(), Some("sgloc"), "{file}");
    assert_eq!(file["recording_id"].as_str(), Some("gold"), "{file}");
    let markers = file["markers"]["0"]
        .as_array()
        .expect("frame 0 has markers");

    let gold: Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{REPO}/tests/data/aruco/gold_reference.json")).unwrap(),
    )
    .unwrap();
    let gold = gold["tests"]["can_find_singlemarkersoriginal"]["markers"]
        .as_array()
        .unwrap();
    assert_eq!(
        markers.len(),
        4 * gold.len(),
        "four corners per gold marker: {markers:?}"
    );
    for g in gold {
        let id = g["id"].as_u64().unwrap();
        let want: Vec<f64> = g["corners"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let got: Vec<(f64, f64)> = markers
            .iter()
            .filter(|m| m[0].as_u64() == Some(id))
            .map(|m| (m[1].as_f64().unwrap(), m[2].as_f64().unwrap()))
            .collect();
        assert_eq!(got.len(), 4, "marker {id} in the recording");
        for (k, (x, y)) in got.iter().enumerate() {
            let (gx, gy) = (want[2 * k], want[2 * k + 1]);
            assert!(
                (x - gx).abs() <= 1.0 && (y - gy).abs() <= 1.0,
                "marker {id} corner {k}: ({x}, {y}) vs gold ({gx}, {gy})"
            );
        }
    }
    // The capture stage logged the frame image on the same timeline.
    let capture = &q["files"][run.join("capture.rrd").to_str().unwrap()];
    assert_eq!(capture["frames"], serde_json::json!([0]));
}

/// Runs `config` as `run_id`, sends `signal` to its detect stage once it has handled frames
/// for 1.5 s (from its first heartbeat: on a loaded machine its start alone may take that),
/// and returns the launcher's stderr once the run completed (which it must).
fn signal_detect_during_run(config: &Path, run_id: &str, signal: i32) -> String {
    let mut child = sgloc()
        .args(["run", "--run-id", run_id, "--config"])
        .arg(config)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let beat = sgloc_runtime::stage::heartbeat_path(
        &config.parent().unwrap().join("recordings").join(run_id),
        "detect",
        0,
    );
    let start = Instant::now();
    let mut beating_since: Option<Instant> = None;
    let pid = loop {
        if let Some(pid) = stage_pid(run_id, "detect", None) {
            if beat.exists()
                && beating_since.get_or_insert_with(Instant::now).elapsed()
                    > Duration::from_millis(1500)
            {
                break pid;
            }
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "detect never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    unsafe { libc::kill(pid, signal) };
    let status = wait_with_timeout(&mut child, Duration::from_secs(60));
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "run did not complete: {stderr}");
    stderr
}

#[test]
fn killed_detect_is_restarted_and_nothing_recorded_is_lost() {
    let dir = scratch("it", "kill");
    // 300 frames at 60 Hz: five seconds of run, killed after about one and a half; each
    // stage's recording cut into segments of 0.6 s, so the kill lands in a run of segments,
    // and its logs written every 0.1 s (a kill loses at most the last `record_flush_ms`).
    let config = pipeline(&dir, &aruco_dir(), 60.0, 300, "subpix");
    let config = with_overlay(
        &config,
        "[run]\nsegment_minutes = 0.01\nrecord_flush_ms = 100",
    );
    let run_id = format!("kill-{}", std::process::id());
    let run = dir.join("recordings").join(&run_id);
    let stderr = signal_detect_during_run(&config, &run_id, libc::SIGKILL);
    assert!(stderr.contains("restarting `detect`"), "{stderr}");
    // A source's `on_end` runs too: the capture flushed its image log, every frame's image.
    assert!(
        stderr.contains("[capture] INFO: the image log recorded 300 images"),
        "{stderr}"
    );

    // Every file of the run is whole, the killed attempt's last segment too.
    let files = sgloc_runtime::recording::run_recordings(&run).unwrap();
    let out = Command::new("rerun")
        .args(["rrd", "verify"])
        .args(&files)
        .output()
        .expect("rerun CLI");
    assert!(
        out.status.success(),
        "rerun rrd verify: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let of = |stage: &str, attempt: u32| -> Vec<PathBuf> {
        files
            .iter()
            .filter(|f| {
                let name = f.file_name().unwrap().to_string_lossy().into_owned();
                sgloc_runtime::recording::parse_segment_name(&name, stage)
                    .is_some_and(|(a, _)| a == attempt)
            })
            .cloned()
            .collect()
    };
    let (before, after, capture) = (of("detect", 0), of("detect", 1), of("capture", 0));
    assert!(
        before.len() >= 2 && after.len() >= 2 && capture.len() >= 3,
        "segments: {files:?}"
    );
    let q = rrd_query(&files);
    // Frames in a stage's files, each once: no frame number repeats on its timeline.
    let frames = |segments: &[PathBuf], pick: &dyn Fn(&Value, &Path) -> Vec<u64>| -> Vec<u64> {
        let mut all: Vec<u64> = segments.iter().flat_map(|f| pick(&q, f)).collect();
        let n = all.len();
        all.sort_unstable();
        all.dedup();
        assert_eq!(all.len(), n, "a frame repeats across {segments:?}");
        all
    };
    let images = |q: &Value, f: &Path| -> Vec<u64> {
        q["files"][f.to_str().unwrap()]["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect()
    };
    let frames_before = frames(&before, &frames_of);
    let frames_after = frames(&after, &frames_of);
    assert!(
        frames_before.len() >= 20,
        "detections before the kill: {}",
        frames_before.len()
    );
    assert!(
        frames_after.len() >= 20,
        "detections after the restart: {}",
        frames_after.len()
    );
    let last_before = *frames_before.last().unwrap();
    let first_after = *frames_after.first().unwrap();
    assert!(
        first_after > last_before,
        "restart continues the timeline: {last_before} then {first_after}"
    );
    // What the killed attempt recorded is there without a gap up to its last frame, but for
    // the frames it marked as skipped (it fell behind: its first frame takes longest).
    let skipped = skipped_marks(&before);
    let mut accounted: Vec<u64> = frames_before
        .iter()
        .chain(&skipped)
        .copied()
        .filter(|f| *f <= last_before)
        .collect();
    accounted.sort_unstable();
    assert_eq!(
        accounted.len() as u64,
        last_before - accounted[0] + 1,
        "a gap before the kill: {frames_before:?}, skipped {skipped:?}"
    );
    assert_eq!(
        frames(&capture, &images),
        (0..300).collect::<Vec<u64>>(),
        "capture logged every frame, once"
    );
    // A run with a killed stage leaves nothing in /dev/shm.
    let prefix = format!("sgloc_{run_id}_");
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "left in /dev/shm: {left:?}");
}

fn run_bad(name: &str, edit: impl Fn(String) -> String) -> (Output, PathBuf) {
    let dir = scratch("it", name);
    let config = pipeline(&dir, &aruco_dir(), 0.0, 1, "subpix");
    let text = edit(std::fs::read_to_string(&config).unwrap());
    std::fs::write(&config, text).unwrap();
    let out = sgloc()
        .args(["run", "--run-id", "bad", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    (out, dir)
}

fn assert_refused(name: &str, edit: impl Fn(String) -> String, must_mention: &[&str]) {
    let (out, dir) = run_bad(name, edit);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{name}: a bad config must fail");
    for needle in must_mention {
        assert!(
            stderr.contains(needle),
            "{name}: error should mention `{needle}`: {stderr}"
        );
    }
    assert!(
        stderr.contains("pipeline.toml"),
        "{name}: error names the file: {stderr}"
    );
    // Nothing started: no run directory, no recording.
    assert!(
        !dir.join("recordings/bad").exists(),
        "{name}: a stage was started"
    );
}

#[test]
fn bad_config_is_refused_before_any_process_starts() {
    assert_refused(
        "unknown-field",
        |t| t.replace("rate_hz =", "rate_hzz ="),
        &["stage `capture`", "rate_hzz"],
    );
    assert_refused(
        "wrong-type",
        |t| t.replace("repeat = 1", "repeat = \"once\""),
        &["stage `capture`", "params.repeat"],
    );
    assert_refused(
        "missing-dir",
        |t| t.replace("/tests/data/aruco", "/tests/data/no-such-dir"),
        &["stage `capture`", "params.source", "no-such-dir"],
    );
    assert_refused(
        "unknown-dictionary",
        |t| t.replace("DICT_6X6_250", "DICT_6X6_251"),
        &["stage `detect`", "params.aruco.dictionary", "DICT_6X6_251"],
    );
    // A topic's writer and reader disagree on its type (from the binaries' `--describe`).
    assert_refused(
        "type-mismatch",
        |t| {
            format!("{t}\n[stages.snap]\nexe = \"sgloc-snap\"\ninputs = {{ claw_estimates = \"it/detections\" }}\noutputs = {{ snapped = \"it/snapped\" }}\n")
        },
        &[
            "topic `it/detections`",
            "stage `detect` writes `sgloc/MarkerDetections/v1` (port `detections`)",
            "stage `snap` reads `sgloc/ClawEstimates/v2` (port `claw_estimates`)",
            "inputs.claw_estimates",
        ],
    );
    let (out, _) = run_bad("missing-file", |t| t);
    assert!(
        out.status.success(),
        "control run must pass: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = sgloc()
        .args(["run", "--config", "/nonexistent/pipeline.toml"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/pipeline.toml"));
}

#[test]
fn stages_end_when_the_launcher_dies() {
    let dir = scratch("it", "orphans");
    let config = pipeline(&dir, &aruco_dir(), 20.0, 1000, "subpix");
    let run_id = format!("orphans-{}", std::process::id());
    let mut child = sgloc()
        .args(["run", "--run-id", &run_id, "--config"])
        .arg(&config)
        .spawn()
        .unwrap();
    let start = Instant::now();
    let detect_rrd = dir.join("recordings").join(&run_id).join("detect.rrd");
    while stage_pid(&run_id, "detect", None).is_none()
        || stage_pid(&run_id, "capture", None).is_none()
        || !detect_rrd.exists()
    {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "stages never started"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
    child.wait().unwrap();
    let start = Instant::now();
    while stage_pid(&run_id, "detect", None).is_some()
        || stage_pid(&run_id, "capture", None).is_some()
    {
        assert!(
            start.elapsed() < Duration::from_secs(15),
            "stages outlived the launcher"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // The killed launcher could neither clean its shared memory nor give its stages' last
    // segments their footers: the next run does both, and cleans its own at its end.
    let files_of = |run: &str| -> Vec<String> {
        let prefix = format!("sgloc_{run}_");
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
            .filter(|n| n.starts_with(&prefix))
            .collect()
    };
    assert!(
        !files_of(&run_id).is_empty(),
        "the killed run left no shared memory: nothing to show"
    );
    let next_id = format!("orphans-next-{}", std::process::id());
    let next = pipeline(&dir, &aruco_dir(), 0.0, 1, "subpix");
    let out = sgloc()
        .args(["run", "--run-id", &next_id, "--config"])
        .arg(&next)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        String::from_utf8_lossy(&out.stderr).contains(&run_id),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        files_of(&run_id),
        Vec::<String>::new(),
        "the stale run's files"
    );
    assert_eq!(
        files_of(&next_id),
        Vec::<String>::new(),
        "the next run's own files"
    );
    rerun_verify(&detect_rrd);
    assert!(
        sgloc_runtime::recording::whole_marker(detect_rrd.parent().unwrap()).exists(),
        "the stale run is marked whole"
    );
}

#[test]
fn a_crash_beyond_the_restart_limit_stops_the_run() {
    let dir = scratch("it", "limit");
    let config = pipeline(&dir, &aruco_dir(), 30.0, 1000, "subpix");
    let config = with_overlay(
        &config,
        "[stages.capture]\nrestart = { mode = \"on-failure\", max_restarts = 0 }\n[stages.detect]\nrestart = { mode = \"on-failure\", max_restarts = 0 }",
    );
    let run_id = format!("limit-{}", std::process::id());
    let mut child = sgloc()
        .args(["run", "--run-id", &run_id, "--config"])
        .arg(&config)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run = dir.join("recordings").join(&run_id);
    let start = Instant::now();
    let pid = loop {
        match stage_pid(&run_id, "detect", None) {
            Some(pid) if run.join("detect.rrd").exists() => break pid,
            _ => {}
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "detect never started"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    std::thread::sleep(Duration::from_millis(500));
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let status = wait_with_timeout(&mut child, Duration::from_secs(30));
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("stage `detect` was killed by signal 9 and may not restart (0 restarts"),
        "{stderr}"
    );
    // The surviving stage was stopped cleanly and the run's recordings stay readable.
    assert!(stage_pid(&run_id, "capture", None).is_none());
    rerun_verify(&run.join("capture.rrd"));
    assert!(stderr.contains("recording:"), "{stderr}");
}

/// The pid of detect's attempt `attempt` once its loop beats.
fn beating_detect(run_id: &str, run: &Path, attempt: u32) -> i32 {
    let beat = sgloc_runtime::stage::heartbeat_path(run, "detect", attempt);
    let start = Instant::now();
    loop {
        if let Some(pid) = stage_pid(run_id, "detect", Some(attempt)) {
            if beat.exists() {
                return pid;
            }
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "detect attempt {attempt} never beat"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// An hours-long session keeps its restarts: crashes spread wider than the restart window each
/// get one, more of them than `max_restarts`; two crashes inside the window (a crash loop)
/// still stop the run.
#[test]
fn crashes_spread_over_the_restart_window_each_restart_and_a_crash_loop_stops_the_run() {
    let dir = scratch("it", "window");
    let config = pipeline(&dir, &aruco_dir(), 30.0, 3000, "subpix");
    let config = with_overlay(
        &config,
        "[stages.detect]\nrestart = { mode = \"on-failure\", max_restarts = 1, window_s = 4 }",
    );
    let run_id = format!("window-{}", std::process::id());
    let run = dir.join("recordings").join(&run_id);
    let mut child = sgloc()
        .args(["run", "--run-id", &run_id, "--config"])
        .arg(&config)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let reader = common::drain_stderr(&mut child);
    // Three crashes, each more than the window after the one before: one more than
    // `max_restarts`, and each restarts.
    for attempt in 0..3 {
        let pid = beating_detect(&run_id, &run, attempt);
        std::thread::sleep(Duration::from_millis(if attempt == 0 { 500 } else { 4200 }));
        unsafe { libc::kill(pid, libc::SIGKILL) };
    }
    // Then two within the window: the second stops the run.
    let pid = beating_detect(&run_id, &run, 3);
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let status = wait_with_timeout(&mut child, Duration::from_secs(60));
    let stderr = reader.join().unwrap();
    assert_eq!(
        status.code(),
        Some(1),
        "the crash loop did not stop the run: {stderr}"
    );
    for attempt in 1..=3 {
        assert!(
            stderr.contains(&format!("attempt {attempt})")),
            "no restart to attempt {attempt}: {stderr}"
        );
    }
    assert!(
        stderr.contains("may not restart (1 restarts within 4 s already: a crash loop)"),
        "{stderr}"
    );
    assert!(
        !run.join("stats/detect.4.json").exists() && stage_pid(&run_id, "detect", None).is_none()
    );
    // The attempts that lived seconds left whole files (the last, killed as it started, may
    // have flushed nothing: an empty recording is removed).
    for attempt in ["detect.restart1.rrd", "detect.restart2.rrd"] {
        rerun_verify(&run.join(attempt));
    }
}

#[test]
fn view_names_a_missing_run() {
    let out = sgloc()
        .args(["view", "/nonexistent/run-dir-xyz"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("run-dir-xyz"));
}

/// Every process of run `run_id` (the launcher and its stages).
fn run_pids(run_id: &str) -> Vec<i32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
        if args
            .windows(2)
            .any(|w| w[0] == b"--run-id" && w[1] == run_id.as_bytes())
        {
            pids.push(pid);
        }
    }
    pids
}

/// The socket inodes listed in `/proc/net/<table>` (column 10 of each row).
fn socket_inodes(table: &str) -> Vec<u64> {
    let text = std::fs::read_to_string(format!("/proc/net/{table}")).unwrap_or_default();
    let column = if table == "unix" { 6 } else { 9 };
    text.lines()
        .skip(1)
        .filter_map(|l| l.split_whitespace().nth(column)?.parse().ok())
        .collect()
}

/// Whether `script` (`sh -c`, the file as `$0`) succeeds, as user `uid` if given.
fn sh_as(uid: Option<u32>, script: &str, file: &Path) -> bool {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new("sh");
    cmd.args(["-c", script])
        .arg(file)
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    if let Some(uid) = uid {
        cmd.uid(uid).gid(uid);
    }
    cmd.status().unwrap().success()
}

/// Starts run `run_id` of `config` and returns it live, frames flowing, every port open (and
/// the launcher's access pass done), with its shared-memory files.
fn live_run(dir: &Path, config: &Path, run_id: &str) -> (Child, Vec<PathBuf>) {
    let child = sgloc()
        .args(["run", "--run-id", run_id, "--config"])
        .arg(config)
        .spawn()
        .unwrap();
    let start = Instant::now();
    let detect_rrd = dir.join("recordings").join(run_id).join("detect.rrd");
    while stage_pid(run_id, "detect", None).is_none()
        || stage_pid(run_id, "capture", None).is_none()
        || !detect_rrd.exists()
    {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "stages never started"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(800));
    let prefix = format!("sgloc_{run_id}_");
    let files: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect();
    assert!(files.len() >= 5, "the run's shared memory: {files:?}");
    (child, files)
}

/// Who may touch a run: its shared memory is its user's only (another user can neither read a
/// frame nor write a message), and no process of it opens a network socket.
#[test]
fn a_run_is_its_users_only_and_opens_no_network_socket() {
    let dir = scratch("it", "sockets");
    let config = pipeline(&dir, &aruco_dir(), 20.0, 1000, "subpix");
    let run_id = format!("sockets-{}", std::process::id());
    let (mut child, files) = live_run(&dir, &config, &run_id);
    let network: Vec<u64> = ["tcp", "tcp6", "udp", "udp6", "raw", "raw6"]
        .iter()
        .flat_map(|t| socket_inodes(t))
        .collect();
    let unix = socket_inodes("unix");
    let (mut sockets, mut seen) = (0, Vec::new());
    for pid in run_pids(&run_id) {
        let Ok(fds) = std::fs::read_dir(format!("/proc/{pid}/fd")) else {
            continue;
        };
        for fd in fds.flatten() {
            let Ok(target) = std::fs::read_link(fd.path()) else {
                continue;
            };
            let target = target.to_string_lossy().into_owned();
            let Some(inode) = target
                .strip_prefix("socket:[")
                .and_then(|t| t.strip_suffix(']'))
                .and_then(|t| t.parse::<u64>().ok())
            else {
                continue;
            };
            sockets += 1;
            assert!(
                !network.contains(&inode),
                "process {pid} of the run has a network socket ({target})"
            );
            seen.push(unix.contains(&inode));
        }
    }
    // Shared memory: owner-only modes, and (as root, which can become another user) another
    // user's reads and writes refused where the run's user's own succeed.
    use std::os::unix::fs::PermissionsExt;
    let frames = files
        .iter()
        .filter(|f| f.extension().is_some_and(|e| e == "data"))
        .max_by_key(|f| f.metadata().unwrap().len())
        .unwrap();
    assert!(
        frames.metadata().unwrap().len() >= 3 * 640 * 480,
        "the frames' segment: {frames:?}"
    );
    let root = unsafe { libc::geteuid() } == 0;
    for file in &files {
        let mode = file.metadata().unwrap().permissions().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{} is mode {mode:o}", file.display());
        if root {
            let (read, write) = ("cat \"$0\" > /dev/null", ": >> \"$0\"");
            assert!(
                sh_as(None, read, file) && sh_as(None, write, file),
                "the run's user reads and writes {}",
                file.display()
            );
            assert!(
                !sh_as(Some(65534), read, file),
                "another user read {}",
                file.display()
            );
            assert!(
                !sh_as(Some(65534), write, file),
                "another user wrote {}",
                file.display()
            );
        }
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let status = wait_with_timeout(&mut child, Duration::from_secs(30));
    assert!(status.success() || status.code().is_some(), "{status:?}");
    // The check saw the run's sockets (iceoryx2's events and the launcher's signal pipe are
    // Unix sockets), so it would have seen a network one.
    assert!(
        sockets >= 2 && seen.iter().any(|&u| u),
        "{sockets} sockets seen"
    );
}

/// `run.shm_group`: the run's shared memory is also its group's (another robot process under
/// its own user), and still nobody else's.
#[test]
fn a_configured_group_shares_the_run_and_nobody_else_does() {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let dir = scratch("it", "group");
    let config = pipeline(&dir, &aruco_dir(), 20.0, 1000, "subpix");
    let config = with_overlay(&config, "[run]\nshm_group = \"nogroup\"");
    let gid = sgloc_runtime::shm::group_id("nogroup").expect("Debian's `nogroup`");
    let run_id = format!("group-{}", std::process::id());
    let (mut child, files) = live_run(&dir, &config, &run_id);
    let root = unsafe { libc::geteuid() } == 0;
    for file in &files {
        let meta = file.metadata().unwrap();
        let mode = meta.permissions().mode() & 0o777;
        assert_eq!(
            (meta.gid(), mode & 0o007, (mode >> 3) & 0o7),
            (gid, 0, (mode >> 6) & 0o7),
            "{} is mode {mode:o}, group {}",
            file.display(),
            meta.gid()
        );
        if root {
            let (read, write) = ("cat \"$0\" > /dev/null", ": >> \"$0\"");
            // nobody's group is nogroup; 65533 is in neither.
            assert!(
                sh_as(Some(65534), read, file) && sh_as(Some(65534), write, file),
                "the group reads and writes {}",
                file.display()
            );
            assert!(
                !sh_as(Some(65533), read, file),
                "another user read {}",
                file.display()
            );
            assert!(
                !sh_as(Some(65533), write, file),
                "another user wrote {}",
                file.display()
            );
        }
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let status = wait_with_timeout(&mut child, Duration::from_secs(30));
    assert!(status.code().is_some(), "{status:?}");
}

/// An unknown group is refused before the run starts, naming the field.
#[test]
fn an_unknown_shm_group_is_refused() {
    let dir = scratch("it", "nogroupname");
    let config = pipeline(&dir, &aruco_dir(), 20.0, 1, "subpix");
    let config = with_overlay(&config, "[run]\nshm_group = \"no-such-group-xyz\"");
    let out = sgloc()
        .args(["run", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("run.shm_group") && err.contains("no-such-group-xyz"),
        "{err}"
    );
}

/// Liveness: a stage stopped with SIGSTOP (as a hang or a deadlock would stop it) is noticed
/// within `liveness_timeout_ms`, killed and restarted like a crashed one, and the restart
/// comes back.
#[test]
fn a_stopped_stage_is_noticed_and_restarted() {
    let dir = scratch("it", "stopped");
    let config = pipeline(&dir, &aruco_dir(), 30.0, 300, "subpix");
    let config = with_overlay(&config, "[run]\nliveness_timeout_ms = 1000");
    let run_id = format!("stopped-{}", std::process::id());
    let run = dir.join("recordings").join(&run_id);
    let stderr = signal_detect_during_run(&config, &run_id, libc::SIGSTOP);
    assert!(
        stderr.contains("stage `detect` showed no sign of life"),
        "{stderr}"
    );
    assert!(stderr.contains("restarting `detect`"), "{stderr}");
    let back_ms: u64 = stderr
        .lines()
        .find_map(|l| {
            l.split("`detect` is back, ")
                .nth(1)?
                .split(" ms")
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no restart time: {stderr}"));
    // How fast is the fault matrix's report; this only catches a restart that never comes.
    assert!(back_ms < 10_000, "the restart took {back_ms} ms");
    let after = run.join("detect.restart1.rrd");
    rerun_verify(&after);
    let q = rrd_query(std::slice::from_ref(&after));
    assert!(
        frames_of(&q, &after).len() >= 20,
        "detections after the restart"
    );
}

/// A 2560x1440 grey frame made of the real ArUco photo (scaled 3x, centred on grey), in `dir`.
fn large_frame(dir: &Path) -> PathBuf {
    use opencv::core::{Mat, Scalar, Size, Vector, BORDER_CONSTANT};
    use opencv::prelude::*;
    use opencv::{imgcodecs, imgproc};
    let photo = imgcodecs::imread(
        format!("{REPO}/tests/data/aruco/singlemarkersoriginal.jpg"),
        imgcodecs::IMREAD_GRAYSCALE,
    )
    .unwrap();
    let mut scaled = Mat::default();
    imgproc::resize(
        &photo,
        &mut scaled,
        Size::new(1920, 1440),
        0.0,
        0.0,
        imgproc::INTER_LINEAR,
    )
    .unwrap();
    let mut frame = Mat::default();
    opencv::core::copy_make_border(
        &scaled,
        &mut frame,
        0,
        0,
        320,
        320,
        BORDER_CONSTANT,
        Scalar::all(128.0),
    )
    .unwrap();
    assert_eq!((frame.cols(), frame.rows()), (2560, 1440));
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let path = frames.join("large.png");
    assert!(imgcodecs::imwrite(path.to_str().unwrap(), &frame, &Vector::new()).unwrap());
    path
}

/// The shortest of eight full-frame detections of `frame` in this process, with the detect
/// stage's settings below: what the stage can keep up with on this machine, now (the stage,
/// warm, takes about that).
fn full_detection_seconds(frame: &Path) -> f64 {
    use opencv::prelude::*;
    let params: sgloc_detect::DetectParams = toml::from_str(
        "robot_marker_ids = [40, 98, 62, 23, 124, 203]\nmode = \"full\"\n[aruco]\ndictionary = \"DICT_6X6_250\"\ncorner_refinement = \"subpix\"\n",
    )
    .unwrap();
    let image =
        opencv::imgcodecs::imread(frame.to_str().unwrap(), opencv::imgcodecs::IMREAD_GRAYSCALE)
            .unwrap();
    assert!(image.cols() > 0);
    let mut detection = sgloc_detect::Detection::new(&params, None).unwrap();
    let mut out = sgloc_detect::FrameDetection::default();
    let shortest = (0..8)
        .map(|_| {
            let started = Instant::now();
            detection.detect(&image, &mut out).unwrap();
            started.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    assert!(
        out.found.len() >= 4,
        "the large frame shows its markers: {:?}",
        out.found
    );
    shortest
}

/// Overload: a full-frame detect fed two to four times the frames it can handle (a 2560x1440
/// frame), for 60 s (`SGLOC_OVERLOAD_SECONDS`). It must not be taken for hung: it handles the
/// newest frame each time, counts the frames it skipped, handles none twice and keeps their
/// order, and the frame it takes has waited about a frame period, not a queue's worth.
#[test]
fn a_detect_stage_slower_than_its_camera_skips_to_the_newest_frame_and_lives() {
    let dir = scratch("it", "overload");
    let frame = large_frame(&dir);
    let detection_s = full_detection_seconds(&frame);
    // At least 200 frames/s: this process's own timing is inflated when the other tests share
    // the cores (36 ms measured here against 11.7 ms p50 in the stage, on a 2-core EPYC whose
    // full scan of a 2560x1440 frame is the fastest seen, gave 120 frames/s, 1.6 times what it takes).
    let rate_hz = (4.0 / detection_s).clamp(200.0, 400.0).round();
    let seconds = common::env_u64("SGLOC_OVERLOAD_SECONDS", 60) as f64;
    let frames = (rate_hz * seconds).ceil() as u32;
    let config = pipeline(
        &dir,
        &format!("dir:{}", frame.parent().unwrap().display()),
        rate_hz,
        frames,
        "subpix",
    );
    let config = with_overlay(
        &config,
        "[run]\nliveness_timeout_ms = 3000\n[stages.capture.params]\nlog_image = \"off\"\npreload = true\n[stages.detect.params]\nmode = \"full\"",
    );
    let run_id = format!("overload-{}", std::process::id());
    let mut child = sgloc()
        .args(["run", "--run-id", &run_id, "--config"])
        .arg(&config)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let reader = common::drain_stderr(&mut child);
    let status = wait_with_timeout(&mut child, Duration::from_secs_f64(seconds * 2.0 + 60.0));
    let stderr = reader.join().unwrap();
    assert!(status.success(), "run did not complete: {stderr}");
    assert!(
        !stderr.contains("showed no sign of life") && !stderr.contains("restarting"),
        "{stderr}"
    );

    let run = dir.join("recordings").join(&run_id);
    let stats = |name: &str| -> sgloc_runtime::stats::StageStats {
        let path = run.join("stats").join(name);
        serde_json::from_slice(
            &std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
        )
        .unwrap()
    };
    assert!(
        !run.join("stats/detect.1.json").exists(),
        "detect was restarted: {stderr}"
    );
    let (capture, detect) = (stats("capture.0.json"), stats("detect.0.json"));
    let sent = capture.sent["it/frames"];
    let handled = detect.received["frames"];
    let skipped = detect.frames_skipped.get("frames").copied().unwrap_or(0);
    let handling_ms = |q: f64| {
        let mut v: Vec<u64> = detect.process.records.iter().map(|r| r.1).collect();
        v.sort_unstable();
        v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1] as f64 / 1e6
    };
    let summary = format!(
        "detection {:.1} ms in this process, {:.1} ms p50 in the stage; {rate_hz} frames/s for {seconds} s: {sent} sent, {handled} handled, {skipped} skipped",
        detection_s * 1e3,
        handling_ms(0.5)
    );
    eprintln!("{summary}");
    assert_eq!(u64::from(frames), sent, "{summary}");
    // Overloaded: at least a third of the frames skipped.
    assert!(
        sent as f64 >= 1.5 * handled as f64,
        "not overloaded: {summary}"
    );
    // Every frame was handled or counted as skipped; only those that came before the stage's
    // first (at most its queue of 3) go uncounted.
    assert!(
        handled + skipped <= sent && handled + skipped + 3 >= sent,
        "{summary}"
    );
    // Nothing handled twice, and in order.
    let sequences: Vec<u64> = detect.process.records.iter().map(|r| r.0).collect();
    assert_eq!(sequences.len() as u64, handled, "{summary}");
    assert!(
        sequences.windows(2).all(|w| w[0] < w[1]),
        "frames out of order or twice: {sequences:?}"
    );
    // The newest frame each time: a frame taken as the newest arrived at most one frame period
    // before it was taken (the oldest of a 3-deep queue would be three periods old), whatever
    // the handling takes. The median, so a busy machine's late wake-ups do not decide it.
    assert_eq!(
        detect.age["frames"].records.len() as u64,
        handled,
        "each handled frame's age is measured"
    );
    let mut waits: Vec<u64> = detect.age["frames"].records.iter().map(|r| r.1).collect();
    waits.sort_unstable();
    let wait_p50_ms = waits[waits.len() / 2] as f64 / 1e6;
    let period_ms = 1e3 / rate_hz;
    assert!(wait_p50_ms < 2.0 * period_ms, "frames waited {wait_p50_ms:.1} ms p50 before handling, the period is {period_ms:.1} ms: {summary}");
    let mut ages: Vec<u64> = detect.since_capture["it/detections"]
        .records
        .iter()
        .map(|r| r.1)
        .collect();
    ages.sort_unstable();
    let age_ms =
        ages[((0.99 * ages.len() as f64).ceil() as usize).clamp(1, ages.len()) - 1] as f64 / 1e6;
    eprintln!("waited {wait_p50_ms:.1} ms p50 before handling (period {period_ms:.1} ms); capture to detections p99 {age_ms:.1} ms");
    // The stage's vitals (every 10 s) carry the count as it grows.
    let vitals = std::fs::read_to_string(run.join("stats/detect.0.vitals.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(vitals.lines().last().unwrap()).unwrap();
    assert!(
        last["frames_skipped"]["frames"].as_u64().unwrap_or(0) > 0,
        "vitals: {last}"
    );
    assert!(
        stderr.contains("input `frames` fell behind its stream"),
        "{stderr}"
    );
    // Each skipped frame is marked on its own frame in the recording, none of them handled.
    let marked = skipped_marks(&[run.join("detect.rrd")]);
    assert_eq!(
        marked.len() as u64,
        skipped,
        "frames marked skipped in detect.rrd"
    );
    assert!(
        marked.iter().all(|f| sequences.binary_search(f).is_err()),
        "a frame both handled and skipped"
    );
}

/// Every stage binary answers `--describe` with its ports and their message types, as JSON,
/// without a pipeline file: what the launcher checks the topics with.
#[test]
fn stage_binaries_describe_their_ports() {
    let describe = |exe_name: &str| -> Value {
        let out = Command::new(exe(exe_name))
            .arg("--describe")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{exe_name} --describe: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout)
            .unwrap_or_else(|e| panic!("{exe_name}: {e}: {}", String::from_utf8_lossy(&out.stdout)))
    };
    let port = |d: &Value, side: &str, name: &str| -> Value {
        d[side]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["port"] == name)
            .cloned()
            .unwrap_or_else(|| panic!("no {side} port {name}: {d}"))
    };
    let detect = describe("sgloc-detect");
    assert_eq!(
        port(&detect, "inputs", "frames")["message_type"],
        "sgloc/FrameHeader/v2"
    );
    assert_eq!(port(&detect, "inputs", "frames")["kind"], "frames");
    assert_eq!(
        port(&detect, "outputs", "detections")["message_type"],
        "sgloc/MarkerDetections/v1"
    );
    let fuse = describe("sgloc-fuse");
    assert_eq!(
        port(&fuse, "inputs", "joint_state")["message_type"],
        "sgloc/JointState/v3"
    );
    assert_eq!(
        port(&fuse, "outputs", "robot_pose")["message_type"],
        "sgloc/RobotPose/v1"
    );
    // The plant's capture has no truth port; the simulator's camera adds it.
    assert!(describe("sgloc-capture")["outputs"]
        .as_array()
        .unwrap()
        .iter()
        .all(|p| p["port"] != "truth"));
    assert_eq!(
        port(&describe("sgloc-sim-camera"), "outputs", "truth")["message_type"],
        "sgloc/GroundTruth/v1"
    );
    for stage in [
        "sgloc-capture",
        "sgloc-sim-camera",
        "sgloc-robot-sim",
        "sgloc-extrinsics",
        "sgloc-snap",
        "sgloc-score",
    ] {
        let d = describe(stage);
        assert!(
            !d["inputs"].as_array().unwrap().is_empty()
                || !d["outputs"].as_array().unwrap().is_empty(),
            "{stage}: {d}"
        );
    }
}
