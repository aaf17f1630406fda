//! The simulator's outlets through the real binaries: `sgloc sim` datasets (the full default
//! session, and the calibration views against the true camera), and a simulated pipeline whose
//! new message types (joint states, gait events, ground truth) travel between processes.
//!
//! Rendered sessions are cached by scenario outside the checkout (`$SGLOC_CACHE_DIR`), so only
//! the first run on a machine renders them.

mod common;
use common::{exe, scratch, stage_pid, REPO};

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn sim(scenario: &Path, out: &Path) -> String {
    let output = Command::new(exe("sgloc"))
        .args(["sim", "--scenario"])
        .arg(scenario)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "sgloc sim failed: {stderr}");
    String::from_utf8_lossy(&output.stdout).into_owned()
}

fn truth(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("truth.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| {
            if e.path().is_dir() {
                dir_bytes(&e.path())
            } else {
                e.metadata().unwrap().len()
            }
        })
        .sum()
}

/// The full default session: install plus 40 positions, Table 1's true claw positions among the
/// anchored claws, under 1 GB on disk.
#[test]
fn default_session_is_the_papers_experiment() {
    let dir = scratch("it", "paper-dataset");
    let started = Instant::now();
    let stdout = sim(
        &Path::new(REPO).join("scenarios/paper.toml"),
        &dir.join("ds"),
    );
    eprintln!(
        "sgloc sim (default scenario): {:.1} s: {stdout}",
        started.elapsed().as_secs_f64()
    );
    let ds = dir.join("ds");
    let records = truth(&ds);
    let frames = std::fs::read_dir(ds.join("frames")).unwrap().count();
    assert_eq!(records.len(), frames);
    // Positions: the install and every completed cycle.
    let mut positions: Vec<u64> = records
        .iter()
        .filter(|r| r["phase"] == "settled" || r["phase"] == "install")
        .map(|r| r["cycle"].as_u64().unwrap())
        .collect();
    positions.dedup();
    assert_eq!(positions, (0..=40).collect::<Vec<_>>());
    let events = std::fs::read_to_string(ds.join("events.jsonl")).unwrap();
    assert_eq!(
        events
            .lines()
            .filter(|l| l.contains("\"cycle_complete\""))
            .count(),
        40
    );

    // Table 1 (tests/data/table1_claw_positions.csv): every true claw position is an anchored
    // claw's true position in the session (to the drilling tolerance and the table's rounding).
    let table =
        std::fs::read_to_string(format!("{REPO}/tests/data/table1_claw_positions.csv")).unwrap();
    let rows: Vec<(u64, f64, f64)> = table
        .lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("figure"))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                f[1].parse().unwrap(),
                f[4].parse().unwrap(),
                f[5].parse().unwrap(),
            )
        })
        .collect();
    assert_eq!(rows.len(), 16);
    for (claw, x, y) in rows {
        let near = records.iter().any(|r| {
            r["claws"].as_array().unwrap().iter().any(|c| {
                c["claw"].as_u64() == Some(claw)
                    && c["anchored"] == true
                    && (c["x_mm"].as_f64().unwrap() - x).hypot(c["y_mm"].as_f64().unwrap() - y)
                        < 0.2
            })
        });
        assert!(
            near,
            "Table 1: claw {claw} at ({x}, {y}) is not a true claw position of the session"
        );
    }
    // Every marker of every frame is visible in the paper's experiment (no faults).
    assert!(records.iter().all(|r| r["markers"]
        .as_array()
        .unwrap()
        .iter()
        .all(|m| m["visible"] == true)));
    let bytes = dir_bytes(&ds);
    eprintln!("dataset: {frames} frames, {:.0} MB", bytes as f64 / 1e6);
    assert!(bytes < 1_000_000_000, "{bytes} bytes");
    assert_eq!(
        std::fs::read_dir(ds.join("calibration")).unwrap().count(),
        15
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn yaml_matrix(text: &str, key: &str) -> Vec<f64> {
    let start = text
        .find(&format!("{key}:"))
        .unwrap_or_else(|| panic!("{key} missing"));
    let data = &text[start..];
    let open = data.find('[').unwrap();
    let close = data.find(']').unwrap();
    data[open + 1..close]
        .split(',')
        .map(|v| v.trim().parse().unwrap())
        .collect()
}

/// `sgloc calibrate-intrinsics` on the rendered chessboard views recovers the true camera.
#[test]
fn calibration_views_recover_the_true_intrinsics() {
    let dir = scratch("it", "calibration");
    let scenario = dir.join("calib.toml");
    std::fs::write(&scenario, "name = \"calib-test\"\n[[path]]\ncols = 4\n").unwrap();
    sim(&scenario, &dir.join("ds"));
    let ds = dir.join("ds");
    let mut views: Vec<PathBuf> = std::fs::read_dir(ds.join("calibration"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    views.sort();
    let out = Command::new(exe("sgloc"))
        .args([
            "calibrate-intrinsics",
            "--chessboard",
            "9x6",
            "--square",
            "25",
            "-o",
        ])
        .arg(dir.join("camera.yml"))
        .args(&views)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The sector-based search finds the board in every view (the sample's search alone missed
    // a strongly foreshortened one).
    let rejected = String::from_utf8_lossy(&out.stderr)
        .matches("rejected")
        .count();
    assert_eq!(rejected, 0, "{}", String::from_utf8_lossy(&out.stderr));
    let value = |key: &str| -> f64 {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(key))
            .unwrap_or_else(|| panic!("{key}: {stdout}"));
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    };
    let truth = std::fs::read_to_string(ds.join("camera_true.yml")).unwrap();
    let k = yaml_matrix(&truth, "camera_matrix");
    // The pipelines' camera file is this calibration of the default camera's views (same
    // camera, seed and views as scenarios/paper.toml): regenerate it when the renderer changes.
    let committed = std::fs::read_to_string(format!("{REPO}/scenarios/paper.camera.yml")).unwrap();
    let ours = std::fs::read_to_string(dir.join("camera.yml")).unwrap();
    for key in ["camera_matrix", "distortion_coefficients"] {
        for (a, b) in yaml_matrix(&committed, key)
            .iter()
            .zip(yaml_matrix(&ours, key))
        {
            assert!(
                (a - b).abs() <= 1e-6 * a.abs().max(1e-3),
                "scenarios/paper.camera.yml is stale: {key} {a} vs {b}"
            );
        }
    }
    let fx_line = stdout.lines().find(|l| l.starts_with("fx ")).unwrap();
    let got: Vec<f64> = fx_line
        .split_whitespace()
        .skip(1)
        .step_by(2)
        .map(|v| v.parse().unwrap())
        .collect();
    for ((name, got), want) in ["fx", "fy", "cx", "cy"]
        .iter()
        .zip(&got)
        .zip([k[0], k[4], k[2], k[5]])
    {
        let rel = (got - want).abs() / want;
        eprintln!(
            "{name}: calibrated {got:.3}, true {want:.3} ({:.4} %)",
            rel * 100.0
        );
        assert!(rel < 0.005, "{name}: {got} vs {want}");
    }
    let rms = value("avg_reprojection_error_px");
    eprintln!("reprojection RMS {rms:.4} px");
    assert!(rms < 0.3, "{rms}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `sgloc calibrate-intrinsics` on the views of a lens a plant would mount picks the model the
/// views support by the views it holds out, and writes it where OpenCV and sgloc read it: a
/// common wide CCTV lens (98 degrees, k1 -0.26, JPEG views) is a pinhole model's; a
/// 140-degree fisheye, which the standard model fits on the views it was solved on but fails
/// to predict on the others, is calibrated as a fisheye.
#[test]
fn each_lens_is_calibrated_under_the_model_its_views_support() {
    use sgloc_geometry::LensModel;
    let dir = scratch("it", "lenses");
    let lenses = [
        ("cctv", "hfov_deg = 98.0\ndistortion = [-0.26, 0.05, 0.0004, -0.0003, 0.0]\n[render]\njpeg_quality = 80\n", &["standard", "rational", "thin_prism"][..]),
        ("fisheye", "lens = \"fisheye\"\nhfov_deg = 140.0\ndistortion = [0.03, -0.01, 0.0, 0.0]\n", &["fisheye"][..]),
    ];
    for (name, lens, models) in lenses {
        let scenario = dir.join(format!("{name}.toml"));
        std::fs::write(&scenario, format!("name = \"lens-{name}\"\n[camera]\nwidth_px = 1280\nheight_px = 720\nprincipal_offset_px = [6.0, -4.0]\n{lens}[calibration]\nviews = 25\n[[path]]\ncols = 2\n")).unwrap();
        let ds = dir.join(format!("ds-{name}"));
        sim(&scenario, &ds);
        let mut views: Vec<PathBuf> = std::fs::read_dir(ds.join("calibration"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        views.sort();
        let file = dir.join(format!("{name}.yml"));
        let out = Command::new(exe("sgloc"))
            .args([
                "calibrate-intrinsics",
                "--chessboard",
                "9x6",
                "--square",
                "25",
                "-o",
            ])
            .arg(&file)
            .args(&views)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{name}: {stdout}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let line = |key: &str| {
            stdout
                .lines()
                .find_map(|l| l.strip_prefix(key))
                .unwrap_or_else(|| panic!("{key}: {stdout}"))
                .trim()
                .to_owned()
        };
        eprintln!("{name}: {} ({})", line("lens_model"), line("models_tried"));
        assert!(
            models.contains(&line("lens_model").as_str()),
            "{name}: {stdout}"
        );
        let rms: f64 = line("avg_reprojection_error_px").parse().unwrap();
        assert!(rms < 0.3, "{name}: {rms} px");
        let ours = sgloc_geometry::CameraModel::load(&file).unwrap();
        let truth = sgloc_geometry::CameraModel::load(&ds.join("camera_true.yml")).unwrap();
        assert_eq!(
            ours.distortion.model() == LensModel::Fisheye,
            truth.distortion.model() == LensModel::Fisheye,
            "{name}"
        );
        assert!(
            (ours.fx / truth.fx - 1.0).abs() < 0.005 && (ours.cx - truth.cx).abs() < 3.0,
            "{name}: {ours:?} vs {truth:?}"
        );
        // Across the image the calibrated camera images the true camera's rays to within 2 px
        // (measured: the CCTV lens to 0.8 px, the fisheye to 1.6 px three quarters across; the
        // image's far corners, past the boards, are `sgloc lenses`'s to measure).
        for (u, v) in [(0.125, 0.125), (0.5, 0.5), (0.875, 0.2), (0.3, 0.85)] {
            let px = nalgebra::Point2::new(u * 1280.0, v * 720.0);
            let back = ours.project(&truth.back_project(&px).unwrap()).unwrap();
            eprintln!("{name}: {px} comes back {:.2} px off", (back - px).norm());
            assert!(
                (back - px).norm() < 2.0,
                "{name}: {px} comes back at {back}"
            );
        }
        if name == "fisheye" {
            // The standard model does not predict the views it left out: at half the fisheye's
            // accuracy at best, or its fold's camera cannot image them at all.
            let held = |model: &str| -> Option<f64> {
                let tried = line("models_tried");
                let at = tried
                    .find(&format!("{model} "))
                    .unwrap_or_else(|| panic!("{tried}"));
                tried[at + model.len() + 1..]
                    .split_whitespace()
                    .next()
                    .unwrap()
                    .parse()
                    .ok()
            };
            let fisheye = held("fisheye").unwrap();
            assert!(
                held("standard").is_none_or(|standard| standard > 2.0 * fisheye),
                "{}",
                line("models_tried")
            );
            assert!(std::fs::read_to_string(&file)
                .unwrap()
                .contains("distortion_model: equidistant"));
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A simulated pipeline at 1920x1080: capture (sim, with truth), the controller stand-in,
/// detection, and a user's own stage (`examples/message_probe`) reading the new messages.
fn sim_pipeline(dir: &Path, scenario: &str, rate_hz: f64) -> PathBuf {
    let scenario_path = dir.join("scenario.toml");
    std::fs::write(&scenario_path, scenario).unwrap();
    let probe = exe("examples/message_probe");
    let text = format!(
        r#"
[run]
upstream_timeout_ms = 4000
shutdown_grace_ms = 3000

[stages.capture]
exe = "sgloc-sim-camera"
outputs = {{ frames = "it/frames", truth = "it/truth" }}
restart = {{ mode = "on-failure", max_restarts = 2 }}
[stages.capture.params]
source = "sim:scenario.toml"
rate_hz = {rate_hz}
log_image = "off"

[stages.robot]
exe = "sgloc-robot-sim"
outputs = {{ joint_state = "it/joints", gait_events = "it/gait" }}
[stages.robot.params]
scenario = "scenario.toml"

[stages.detect]
exe = "sgloc-detect"
inputs = {{ frames = "it/frames" }}
outputs = {{ detections = "it/detections" }}
[stages.detect.params]
robot_marker_ids = [0, 1, 2, 3]
[stages.detect.params.aruco]
dictionary = "DICT_4X4_50"
corner_refinement = "edges"
corner_refinement_win_size = 3

[stages.probe]
exe = "{}"
inputs = {{ joint_state = "it/joints", gait_events = "it/gait", truth = "it/truth", detections = "it/detections" }}
[stages.probe.params]
out = "probe.jsonl"
"#,
        probe.display()
    );
    let path = dir.join("pipeline.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The probe's lines so far: only whole ones (read while it runs, its last line may be half
/// written).
fn probe_lines(dir: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(dir.join("probe.jsonl")).unwrap_or_default();
    let whole = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    whole
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn by_port<'a>(lines: &'a [Value], port: &str) -> Vec<&'a Value> {
    lines.iter().filter(|l| l["port"] == port).collect()
}

const SMALL: &str = "name = \"pipeline-test\"\n[camera]\nwidth_px = 1920\nheight_px = 1080\n[[path]]\ncols = 4\ncycles = 2\n";

#[test]
fn new_messages_travel_between_processes_in_step_with_the_frames() {
    let dir = scratch("it", "sim-pipeline");
    let config = sim_pipeline(&dir, SMALL, 0.0);
    let out = Command::new(exe("sgloc"))
        .args(["run", "--run-id", "simit", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "sgloc run failed: {stderr}");
    let lines = probe_lines(&dir);
    // 2 install frames + 2 cycles of 6.
    let frames = 14u64;
    let sequences = |port: &str| {
        by_port(&lines, port)
            .iter()
            .map(|l| l["sequence"].as_u64().unwrap())
            .collect::<Vec<_>>()
    };
    assert_eq!(
        sequences("truth"),
        (0..frames).collect::<Vec<_>>(),
        "{stderr}"
    );
    assert_eq!(sequences("detections"), (0..frames).collect::<Vec<_>>());
    // The controller's readings: its own counter, at its own rate (200 Hz) on its own clock
    // (here the host's), over the whole session (a frame every 0.5 s).
    let readings = by_port(&lines, "joint_state");
    let time = |l: &Value, key: &str| l[key].as_u64().unwrap();
    assert_eq!(
        sequences("joint_state"),
        (0..readings.len() as u64).collect::<Vec<_>>()
    );
    let span_s = (time(readings.last().unwrap(), "controller_time_ns")
        - time(readings[0], "controller_time_ns")) as f64
        / 1e9;
    let rate = readings.len() as f64 / span_s;
    assert!(
        (150.0..=210.0).contains(&rate),
        "{} readings over {span_s:.2} s: {rate:.0} a second",
        readings.len()
    );
    let truth = by_port(&lines, "truth");
    let exposure = |seq: u64| time(truth[seq as usize], "capture_time_ns");
    // The controller starts with the world (its first frame): it covers every frame after it.
    assert!(
        time(readings[0], "controller_time_ns") <= exposure(1),
        "first reading {} after frame 1",
        time(readings[0], "controller_time_ns")
    );
    assert!(time(readings.last().unwrap(), "controller_time_ns") >= exposure(frames - 1));
    // The frames are exposed on the world's schedule: 0.5 s apart.
    assert!((1..frames).all(|s| exposure(s) - exposure(s - 1) == 500_000_000));
    // Gait events: per cycle, started, four releases and anchorings, complete; each half a
    // frame before the frame that first shows it.
    let gait = by_port(&lines, "gait_events");
    assert_eq!(gait.len(), 2 * 10, "{gait:?}");
    assert_eq!(sequences("gait_events"), (0..20).collect::<Vec<_>>());
    let complete: Vec<u64> = gait
        .iter()
        .filter(|g| g["kind"] == 4)
        .map(|g| time(g, "controller_time_ns"))
        .collect();
    for (at, frame) in complete.iter().zip([7u64, 13]) {
        assert!(
            exposure(frame - 1) < *at && *at <= exposure(frame),
            "cycle complete at {at}, frame {frame} at {}",
            exposure(frame)
        );
    }
    let truth_at = |seq: u64| {
        by_port(&lines, "truth")
            .into_iter()
            .find(|t| t["sequence"] == seq)
            .unwrap()
            .clone()
    };
    assert_eq!(
        truth_at(7)["phase"],
        5,
        "the cycle completes on a settled frame"
    );
    // The controller reports a claw in the air: during a leg swing three claws hold.
    let reading_at = |t: u64| {
        readings
            .iter()
            .min_by_key(|r| time(r, "controller_time_ns").abs_diff(t))
            .unwrap()
    };
    assert_eq!(
        reading_at(exposure(3))["anchored_mask"]
            .as_u64()
            .unwrap()
            .count_ones(),
        3
    );
    assert_eq!(reading_at(exposure(7))["anchored_mask"], 15);
    // Each reading counts the events published before it.
    let last = readings.last().unwrap();
    assert_eq!(last["gait_events_published"], 20);
    // The detector found every marker the truth calls visible.
    for d in by_port(&lines, "detections") {
        let seq = d["sequence"].as_u64().unwrap();
        let mut found: Vec<u64> = d["marker_ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        found.sort();
        let visible: Vec<u64> = truth_at(seq)["visible_markers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(found, visible, "frame {seq}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A capture killed mid-session restarts after the last frame it published: no frame number
/// is used twice on the run's timeline, and the session still reaches its end.
#[test]
fn a_restarted_sim_capture_resumes_after_its_last_frame() {
    let dir = scratch("it", "sim-resume");
    let config = sim_pipeline(&dir, SMALL, 8.0);
    let run_id = format!("resume-{}", std::process::id());
    let mut child = Command::new(exe("sgloc"))
        .args(["run", "--run-id", &run_id, "--config"])
        .arg(&config)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    // Kill the capture once the probe has seen a few frames.
    loop {
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "the session never started"
        );
        if by_port(&probe_lines(&dir), "truth").len() >= 5 {
            if let Some(pid) = stage_pid(&run_id, "capture", Some(0)) {
                unsafe { libc::kill(pid, libc::SIGKILL) };
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(
            start.elapsed() < Duration::from_secs(600),
            "the run did not finish"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{stderr}");
    assert!(stderr.contains("restarting `capture`"), "{stderr}");
    assert!(
        stderr.contains("resuming the source after frame"),
        "{stderr}"
    );
    let lines = probe_lines(&dir);
    let seen: Vec<u64> = by_port(&lines, "truth")
        .iter()
        .map(|l| l["sequence"].as_u64().unwrap())
        .collect();
    assert!(
        seen.windows(2).all(|w| w[0] < w[1]),
        "frame numbers repeat or go back: {seen:?}"
    );
    assert_eq!(
        seen.last(),
        Some(&13),
        "the session reaches its last frame: {seen:?}"
    );
    // The world went on while the capture was down, as a camera does: the frames exposed
    // meanwhile are lost, one run of them, no more than the restart took (well under a
    // second, 8 frames).
    let gaps: Vec<(u64, u64)> = seen
        .windows(2)
        .filter(|w| w[1] > w[0] + 1)
        .map(|w| (w[0], w[1]))
        .collect();
    assert!(
        gaps.len() <= 1 && gaps.iter().all(|(a, b)| b - a <= 9),
        "{seen:?}"
    );
    // Each frame keeps its place on the world's schedule.
    let exposures: Vec<u64> = by_port(&lines, "truth")
        .iter()
        .map(|l| l["capture_time_ns"].as_u64().unwrap())
        .collect();
    for (s, t) in seen.iter().zip(&exposures) {
        assert_eq!(t - exposures[0], (s - seen[0]) * 125_000_000, "frame {s}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
