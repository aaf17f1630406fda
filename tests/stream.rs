//! The plant procedure through real parts: GStreamer's RTSP server (`sgloc serve-rtsp`) streams
//! a rendered video-rate session as H.264, `pipeline.camera.toml` reads it with `rtsp://`, the
//! robot's controller is another process in another language (`examples/controller.py`) on its
//! own clock, and the operator enters the install with `sgloc calibrate`. Scored afterwards
//! against the simulator's truth, and against the same frames played in lockstep; what the
//! H.264 encoding costs the marker corners comes from `sgloc serve-rtsp`'s own report.

mod common;

use common::{drain_stderr, exe, scratch, stage_pid, REPO};
use sgloc_domain::positions::Position;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SCENARIO: &str = "scenarios/stream.toml";
/// The scenario's install tubes, as the operator reads them off the robot.
const INSTALL: [&str; 4] = ["1=41,43", "2=41,25", "3=36,25", "4=36,43"];

struct Server {
    child: Child,
    url: String,
    /// What the encoding costs (`compression.json` beside the encoded session).
    compression: serde_json::Value,
}

impl Server {
    fn start(clock: &Path, port: u16, resume: bool) -> Self {
        let mut cmd = Command::new(exe("sgloc"));
        cmd.args([
            "serve-rtsp",
            "--scenario",
            &format!("{REPO}/{SCENARIO}"),
            "--port",
            &port.to_string(),
            "--clock",
        ])
        .arg(clock);
        if resume {
            cmd.arg("--resume");
        }
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Its log goes on to the test's, the line naming the compression report is kept.
        let (report_tx, report_rx) = std::sync::mpsc::channel();
        let err = BufReader::new(child.stderr.take().unwrap());
        std::thread::spawn(move || {
            for line in err.lines().map_while(Result::ok) {
                if line.contains("H.264 at") {
                    let _ = report_tx.send(line.rsplit("; ").next().unwrap_or_default().to_owned());
                }
                eprintln!("{line}");
            }
        });
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let url = lines.next().and_then(Result::ok).unwrap_or_default();
        assert!(
            url.starts_with("rtsp://"),
            "sgloc serve-rtsp printed `{url}` first, not its URL"
        );
        std::thread::spawn(move || {
            lines
                .map_while(Result::ok)
                .for_each(|l| eprintln!("serve-rtsp: {l}"))
        });
        let report = report_rx
            .recv_timeout(Duration::from_secs(10))
            .expect("sgloc serve-rtsp names its compression report");
        let compression = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        Self {
            child,
            url,
            compression,
        }
    }

    fn stop(mut self) {
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `pipeline.camera.toml` on `url`, with the scenario camera's calibration: an overlay on it,
/// as a site would write its own. `SGLOC_STREAM_REALTIME=P` runs the stages' frame path in
/// `SCHED_FIFO` at priority P (`run.realtime_priority`).
fn camera_pipeline(dir: &Path, url: &str) -> PathBuf {
    let realtime = std::env::var("SGLOC_STREAM_REALTIME")
        .map_or(String::new(), |p| format!("realtime_priority = {p}\n"));
    let overlay = format!(
        "base = \"{REPO}/pipeline.camera.toml\"\n\
         [run]\n{realtime}recordings_dir = \"{}\"\n\
         [stages.capture.params]\nsource = \"{url}\"\n\
         [stages.detect.params]\ncamera = \"{REPO}/scenarios/paper.camera.yml\"\n\
         [stages.extrinsics.params]\ncamera = \"{REPO}/scenarios/paper.camera.yml\"\n\
         [stages.sheet.params]\ncamera = \"{REPO}/scenarios/paper.camera.yml\"\n",
        dir.join("recordings").display()
    );
    let path = dir.join("pipeline.camera.toml");
    std::fs::write(&path, overlay).unwrap();
    path
}

fn world_frame(clock: &Path) -> f64 {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(clock).unwrap()).unwrap();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as f64;
    (now - v["epoch_ns"].as_f64().unwrap()) / v["period_ns"].as_f64().unwrap()
}

/// Processes spinning beside a session, stopped with it (a failed test too).
struct Session {
    positions: Vec<Position>,
    stderr: String,
    run_dir: PathBuf,
    compression: serde_json::Value,
}

/// The camera pipeline on the stream, the Python controller, the operator's install entry;
/// `outage_s`: the RTSP server stopped that long after the install entry, while the robot
/// stands (it is back during cycle 2).
fn session(dir: &Path, name: &str, outage_s: Option<f64>) -> Session {
    let clock = dir.join(format!("{name}.clock.json"));
    // `SGLOC_STREAM_BUSY=N`: N processes spinning in the normal class beside the session, as
    // other robot processes on the plant computer's cores.
    let _busy = common::Busy::from_env("SGLOC_STREAM_BUSY");
    let port = free_port();
    // The pipeline first, as on a plant whose camera may come up after it: the capture
    // connects once the stream is there, and the install window (the scenario's first 4 s)
    // is not spent starting the stages on a busy machine.
    let url = format!("rtsp://127.0.0.1:{port}/sgloc");
    let config = camera_pipeline(dir, &url);
    let run_id = format!("{name}-{}", std::process::id());
    let run_dir = dir.join("recordings").join(&run_id);
    let mut run = Command::new(exe("sgloc"))
        .args(["run", "--quiet", "--run-id", &run_id, "--config"])
        .arg(&config)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run_err = drain_stderr(&mut run);
    while stage_pid(&run_id, "capture", None).is_none() {
        // A pipeline refused at its check never starts a stage: say why rather than wait.
        if let Ok(Some(status)) = run.try_wait() {
            let stderr = run_err.join().unwrap_or_default();
            panic!("`sgloc run` ended ({status}) before its capture stage started: {stderr}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut server = Server::start(&clock, port, false);
    assert_eq!(server.url, url);
    let mut controller = Command::new("python3")
        .arg(format!("{REPO}/examples/controller.py"))
        .args([
            "--scenario",
            &format!("{REPO}/{SCENARIO}"),
            "--run-id",
            &run_id,
            "--clock-offset-ms",
            "23",
        ])
        .arg("--world-clock")
        .arg(&clock)
        .arg("--sgloc")
        .arg(exe("sgloc"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let controller_err = drain_stderr(&mut controller);
    // The operator enters the install once the camera's first frames are in.
    let started = Instant::now();
    loop {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "no frame from {} within 2 min",
            server.url
        );
        let at = sgloc_runtime::cursor::read(&run_dir.join("capture.cursor"))
            .ok()
            .flatten()
            .map_or(0, |c| c.next_sequence);
        if at >= 5 {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut calibrate = Command::new(exe("sgloc"));
    calibrate
        .args(["calibrate", &run_id, "--timeout", "30", "--config"])
        .arg(&config);
    for claw in INSTALL {
        calibrate.args(["--claw", claw]);
    }
    let out = calibrate.output().unwrap();
    assert!(
        out.status.success(),
        "sgloc calibrate: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        world_frame(&clock) < 100.0,
        "the install entry came after the robot started to crawl"
    );
    if let Some(seconds) = outage_s {
        // A second after the install entry, the camera reboots.
        while world_frame(&clock) < 30.0 {
            std::thread::sleep(Duration::from_millis(10));
        }
        server.stop();
        std::thread::sleep(Duration::from_secs_f64(seconds));
        server = Server::start(&clock, port, true);
    }
    let started = Instant::now();
    let status = loop {
        if let Some(s) = controller.try_wait().unwrap() {
            break s;
        }
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "the controller did not finish"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let controller_err = controller_err.join().unwrap();
    assert!(
        status.success() && controller_err.contains("the session is over"),
        "controller.py: {controller_err}"
    );
    // The last frames through the chain, then the operator stops the run.
    std::thread::sleep(Duration::from_millis(1500));
    unsafe { libc::kill(run.id() as i32, libc::SIGINT) };
    let started = Instant::now();
    while run.try_wait().unwrap().is_none() {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "sgloc run did not stop on SIGINT"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let compression = server.compression.clone();
    server.stop();
    let stderr = run_err.join().unwrap();
    let positions = Position::read_run(&run_dir).unwrap_or_default();
    Session {
        positions,
        stderr,
        run_dir,
        compression,
    }
}

#[derive(Debug, Default)]
struct Score {
    cycles: Vec<u32>,
    claws: usize,
    in_true_tube: usize,
    wrong_unflagged: usize,
    body_error_mm: Vec<f64>,
}

/// Each recorded cycle against the truth once the robot settled in it.
fn score(positions: &[Position]) -> Score {
    let sim = sgloc_sim::Simulator::load(Path::new(&format!("{REPO}/{SCENARIO}"))).unwrap();
    let truth: Vec<_> = (0..sim.frame_count())
        .map(|k| sim.truth(k).unwrap())
        .collect();
    let mut s = Score::default();
    for p in positions {
        let t = truth
            .iter()
            .rev()
            .find(|t| t.cycle == p.cycle)
            .expect("a recorded cycle is in the session");
        s.cycles.push(p.cycle);
        for c in &p.claws {
            let Some(tube) = c.tube else { continue };
            s.claws += 1;
            let true_tube = t.claws.iter().find(|k| k.claw == c.claw).unwrap().tube;
            if tube == true_tube {
                s.in_true_tube += 1;
            } else if c.review.is_empty() {
                s.wrong_unflagged += 1;
            }
        }
        if let Some(b) = &p.body {
            s.body_error_mm
                .push(((b.x_mm - t.body.x_mm).powi(2) + (b.y_mm - t.body.y_mm).powi(2)).sqrt());
        }
    }
    s
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The same frames played in lockstep from the cache (`sim:` source at 25 frames/s).
fn lockstep(dir: &Path) -> Score {
    let scenario = PathBuf::from(format!("{REPO}/{SCENARIO}"));
    let config = common::repo_pipeline(
        dir,
        "pipeline.toml",
        &scenario,
        "[stages.capture.params]\nrate_hz = 25.0",
    );
    let run_id = format!("lockstep-{}", std::process::id());
    let out = Command::new(exe("sgloc"))
        .args(["run", "--quiet", "--run-id", &run_id, "--config"])
        .arg(&config)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "lockstep run: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    score(&Position::read_run(&dir.join("recordings").join(&run_id)).unwrap())
}

/// Capture to RobotPose, ms (the frame's exposure stamp to the pose sent), p50 and p99.
fn pose_latency_ms(run_dir: &Path) -> (f64, f64) {
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("stats/fuse.0.json")).unwrap())
            .unwrap();
    let mut ms: Vec<f64> = stats["since_capture"]["sgloc/robot/pose"]["records"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r[1].as_f64().unwrap() / 1e6)
        .collect();
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| sgloc_runtime::stats::nearest_rank(&ms, q).expect("poses were sent");
    (at(0.5), at(0.99))
}

/// Frames of a live session: exposed by the camera (the world clock's; the pipeline starts
/// after the camera, so the first are never read), sent by the capture, skipped by detect (it
/// fell behind and took the newest), and posed (a `RobotPose` sent).
fn frame_counts(run_dir: &Path, clock: &Path) -> [u64; 4] {
    let clock: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(clock).unwrap()).unwrap();
    let stats = sgloc_runtime::stats::StageStats::read_run(run_dir).unwrap();
    let exposed = clock["frames_per_play"].as_u64().unwrap() * clock["plays"].as_u64().unwrap_or(1);
    let total = |stage: &str, pick: &dyn Fn(&sgloc_runtime::stats::StageStats) -> u64| {
        stats
            .get(stage)
            .map_or(0, |a| a.iter().map(pick).sum::<u64>())
    };
    let sent = total("capture", &|s| s.sent.values().sum());
    let skipped = total("detect", &|s| s.frames_skipped.values().sum());
    let posed = total("fuse", &|s| s.sent.values().sum());
    [exposed, sent, skipped, posed]
}

/// A real RTSP stream, a Python controller 23 ms off the host's clock, the operator's install:
/// every claw of every cycle in its true tube, and the body within 20 % of the lockstep run's
/// error on the same frames. Then the camera reboots mid-session (server stopped 5 s): the
/// capture reconnects, numbering goes on, the extrinsics stay, identification is unchanged.
#[test]
fn the_camera_pipeline_on_a_real_rtsp_stream_and_a_python_controller() {
    let dir = scratch("stream", "rtsp");
    let live = session(&dir, "rtsp", None);
    let s = score(&live.positions);
    assert_eq!(
        s.cycles,
        vec![1, 2, 3],
        "every cycle recorded: {:?}\n{}",
        live.positions,
        live.stderr
    );
    assert_eq!(s.claws, 12, "{s:?}\n{}", live.stderr);
    assert_eq!(s.in_true_tube, 12, "{s:?}\n{}", live.stderr);
    assert_eq!(s.wrong_unflagged, 0);
    // The camera stood still: the stream's estimated frame times put a landing's last frames
    // among the anchored, and that must not pass for a camera move.
    assert!(
        !live.stderr.contains("camera moved"),
        "the camera did not move:\n{}",
        live.stderr
    );
    // The stream's H.264 loses no marker of an anchored claw a lossless frame shows, and
    // costs its corners less than a quarter pixel at the median.
    let c = &live.compression;
    assert_eq!(
        c["markers_found"]["h264"], c["markers_found"]["lossless"],
        "{c}"
    );
    assert!(c["markers_found"]["h264"].as_u64().unwrap() > 0, "{c}");
    assert!(
        c["corner_error"]["h264"]["p50_px"].as_f64().unwrap() < 0.25,
        "{c}"
    );
    let (p50, p99) = pose_latency_ms(&live.run_dir);
    let [exposed, sent, skipped, posed] = frame_counts(&live.run_dir, &dir.join("rtsp.clock.json"));
    assert!(
        posed > 0 && posed <= sent,
        "exposed {exposed}, sent {sent}, posed {posed}"
    );
    let reference = lockstep(&dir);
    assert_eq!(reference.in_true_tube, 12, "{reference:?}");
    eprintln!(
        "stream: body error mean {:.3} mm (lockstep {:.3} mm); capture to RobotPose p50 {p50:.1} ms, p99 {p99:.1} ms; \
         frames: {exposed} exposed, {sent} sent by the capture, {skipped} skipped by detect, {posed} posed ({} of those sent not posed); \
         {} warnings of repeated stream times",
        mean(&s.body_error_mm),
        mean(&reference.body_error_mm),
        sent - posed,
        live.stderr.matches("repeats the last one's").count()
    );
    assert!(
        mean(&s.body_error_mm) <= 1.2 * mean(&reference.body_error_mm) + 0.01,
        "stream {:?} vs lockstep {:?}",
        s.body_error_mm,
        reference.body_error_mm
    );

    let rebooted = session(&dir, "reboot", Some(5.0));
    let connected = rebooted
        .stderr
        .matches("connected; its first frame")
        .count();
    assert!(
        connected >= 2,
        "the capture did not reconnect:\n{}",
        rebooted.stderr
    );
    assert!(
        !rebooted.stderr.contains("camera moved"),
        "a reboot is not a camera move:\n{}",
        rebooted.stderr
    );
    let s = score(&rebooted.positions);
    assert_eq!(s.wrong_unflagged, 0, "{s:?}");
    assert_eq!(s.in_true_tube, s.claws, "{s:?}");
    // Every cycle has its line, the one the outage hid too (`not_checked`, at the first frame
    // after it).
    assert_eq!(
        s.cycles,
        vec![1, 2, 3],
        "the session went on to its end, every cycle recorded: {s:?}"
    );
    let sequences: Vec<u64> = rebooted
        .positions
        .iter()
        .filter(|p| p.check != "not_checked")
        .map(|p| p.sequence)
        .collect();
    assert!(
        sequences.windows(2).all(|w| w[0] < w[1]),
        "sequence numbers go on: {sequences:?}"
    );
    eprintln!(
        "reboot: {} of 3 cycles not checked",
        rebooted
            .positions
            .iter()
            .filter(|p| p.check == "not_checked")
            .count()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
