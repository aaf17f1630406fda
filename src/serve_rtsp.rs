//! `sgloc serve-rtsp`: a simulated IP camera. The scenario's session is rendered (or read from
//! the cache), encoded once as H.264 (an IDR every `gop` frames, as a camera's encoder sends
//! them), and served live from GStreamer's RTSP server at the scenario's frame interval: frame
//! `k` is exposed at `epoch + k * interval` whether or not anyone watches, as a camera's are.
//! The world clock (epoch, interval) goes to a file the controller (`examples/controller.py
//! --world-clock`) plays its joint readings on. The server is Python (`python3-gi` and
//! `gir1.2-gst-rtsp-server-1.0`, Debian 12's packages): GStreamer's RTSP server is the one a
//! camera vendor's reference stack uses, and it needs nothing outside Debian.

use crate::progress;
use anyhow::{anyhow, bail, Context as _, Result};
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

const SERVER_PY: &str = include_str!("../sim/chamber/rtsp/rtsp_server.py");

pub struct ServeOptions {
    pub scenario: PathBuf,
    pub port: u16,
    pub address: String,
    /// Frames between two IDRs (0: two seconds' worth).
    pub gop: u32,
    pub bitrate_kbps: u32,
    pub clock: PathBuf,
    /// Keep the epoch already in `clock` (a camera back from a reboot).
    pub resume: bool,
}

/// A Python that has GStreamer's RTSP server through `gi`: `SGLOC_GI_PYTHON`, else Debian's
/// own (a `python3` earlier on the PATH, such as pyenv's, often lacks `gi`).
fn gi_python() -> Result<String> {
    let candidates: Vec<String> = match std::env::var("SGLOC_GI_PYTHON") {
        Ok(p) => vec![p],
        Err(_) => vec!["/usr/bin/python3".into(), "python3".into()],
    };
    let probe = "import gi; gi.require_version('GstRtspServer', '1.0'); from gi.repository import GstRtspServer";
    for python in &candidates {
        let ok = Command::new(python)
            .args(["-c", probe])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            return Ok(python.clone());
        }
    }
    bail!(
        "no Python with GStreamer's RTSP server among {candidates:?}: apt install python3-gi gir1.2-gst-rtsp-server-1.0 \
         gstreamer1.0-plugins-base gstreamer1.0-plugins-good gstreamer1.0-plugins-ugly (or set SGLOC_GI_PYTHON)"
    )
}

/// The server script, written out for Python and removed however `serve` ends (an error on the
/// way included).
struct Script(PathBuf);

impl Script {
    fn write() -> Result<Self> {
        let path =
            std::env::temp_dir().join(format!("sgloc-rtsp-server-{}.py", std::process::id()));
        std::fs::write(&path, SERVER_PY)
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(Self(path))
    }
}

impl Drop for Script {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// The child dies with this process (a `kill -9` of `sgloc serve-rtsp` leaves no server).
fn die_with_parent(cmd: &mut Command) {
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
}

/// Frames between two whose markers are measured (every frame is decoded and timed).
const MEASURE_EVERY: u32 = 5;

/// What the encoding costs: every access unit decoded as a client's FFmpeg decodes it (timed),
/// and on every `MEASURE_EVERY`-th frame the markers of anchored claws found by sgloc's
/// detector (edge refinement, whole frame) in the decoded and in the lossless frame, each
/// corner against the truth. Written beside the units (`compression.json`) and read back while they stay.
fn compression(
    cached: &sgloc_sim::dataset::CachedSession,
    units: &Path,
    count: u32,
) -> Result<serde_json::Value> {
    use opencv::prelude::*;
    let path = units.join("compression.json");
    if let Some(v) = std::fs::read(&path)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
    {
        return Ok(v);
    }
    let stream = units.join("session.h264");
    let mut bytes = Vec::new();
    for k in 0..count {
        bytes.extend(std::fs::read(units.join(format!("{k:06}.h264")))?);
    }
    sgloc_sim::dataset::write_atomic(&stream, &bytes)?;
    let mut capture =
        opencv::videoio::VideoCapture::from_file(&stream, opencv::videoio::CAP_FFMPEG)?;
    if !capture.is_opened()? {
        bail!("OpenCV cannot open {}", stream.display());
    }
    let settings: sgloc_detect::detector::DetectorSettings = toml::from_str(&format!(
        "dictionary = \"{}\"\ncorner_refinement = \"edges\"",
        cached.sim.scenario().robot.dictionary
    ))?;
    let mut detector = sgloc_detect::detector::Detector::new(&settings)?;
    let (mut decode_ns, mut errors_h264, mut errors_png) = (Vec::new(), Vec::new(), Vec::new());
    let (mut visible, mut found_h264, mut found_png) = (0u32, 0u32, 0u32);
    // The markers the localisation measures: on anchored claws (a swinging claw's is not).
    let anchored_and_visible = |t: &sgloc_sim::truth::TruthRecord,
                                m: &sgloc_sim::truth::MarkerTruth| {
        m.visible && t.claws.iter().any(|c| c.marker_id == m.id && c.anchored)
    };
    let mut errors = |image: &opencv::core::Mat,
                      truth: &sgloc_sim::truth::TruthRecord,
                      out: &mut Vec<f64>|
     -> Result<u32> {
        let found = detector.detect(image)?;
        let mut n = 0;
        for m in truth
            .markers
            .iter()
            .filter(|m| anchored_and_visible(truth, m))
        {
            if let Some(f) = found.iter().find(|f| f.id == m.id) {
                n += 1;
                out.extend((0..4).map(|c| {
                    (f.corners_px[c][0] - m.corners_px[c][0])
                        .hypot(f.corners_px[c][1] - m.corners_px[c][1])
                }));
            }
        }
        Ok(n)
    };
    for k in 0..count {
        let mut frame = opencv::core::Mat::default();
        let started = std::time::Instant::now();
        if !capture.read(&mut frame)? || frame.empty() {
            bail!("{}: frame {k} does not decode", stream.display());
        }
        decode_ns.push(started.elapsed().as_nanos() as u64);
        if k % MEASURE_EVERY != 0 {
            continue;
        }
        let mut grey = opencv::core::Mat::default();
        opencv::imgproc::cvt_color_def(&frame, &mut grey, opencv::imgproc::COLOR_BGR2GRAY)?;
        let truth = cached.sim.truth(k)?;
        visible += truth
            .markers
            .iter()
            .filter(|m| anchored_and_visible(&truth, m))
            .count() as u32;
        found_h264 += errors(&grey, &truth, &mut errors_h264)?;
        let (png, _, _) = cached.frame_image(k)?;
        let lossless = opencv::imgcodecs::imdecode(
            &opencv::core::Vector::<u8>::from_slice(&png),
            opencv::imgcodecs::IMREAD_GRAYSCALE,
        )?;
        found_png += errors(&lossless, &truth, &mut errors_png)?;
    }
    let _ = std::fs::remove_file(&stream);
    let summary = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let q = |q| sgloc_runtime::stats::nearest_rank(v, q);
        serde_json::json!({ "corners": v.len(), "mean_px": v.iter().sum::<f64>() / v.len().max(1) as f64,
            "p50_px": q(0.5), "p99_px": q(0.99), "max_px": v.last() })
    };
    decode_ns.sort_unstable();
    let report = serde_json::json!({
        "frames_decoded": count,
        "decode_ms": { "p50": sgloc_runtime::stats::nearest_rank(&decode_ns, 0.5).map(|n| n as f64 / 1e6),
                        "p99": sgloc_runtime::stats::nearest_rank(&decode_ns, 0.99).map(|n| n as f64 / 1e6) },
        "frames_measured": count.div_ceil(MEASURE_EVERY),
        "markers_visible": visible,
        "markers_found": { "h264": found_h264, "lossless": found_png },
        "corner_error": { "h264": summary(&mut errors_h264), "lossless": summary(&mut errors_png) },
    });
    sgloc_sim::dataset::write_atomic(&path, &serde_json::to_vec_pretty(&report)?)?;
    Ok(report)
}

pub fn serve(o: &ServeOptions) -> Result<()> {
    let cached = sgloc_sim::dataset::CachedSession::new(sgloc_sim::Simulator::load(&o.scenario)?);
    let interval_ms = cached.sim.scenario().gait.frame_interval_ms;
    if interval_ms == 0 || 1000 % interval_ms != 0 {
        bail!("{}: gait.frame_interval_ms = {interval_ms}: a stream needs a whole number of frames a second (1000 / it)", o.scenario.display());
    }
    let fps = (1000 / interval_ms) as u32;
    let gop = if o.gop == 0 { 2 * fps } else { o.gop };
    let count = cached.sim.frame_count();
    let python = gi_python()?;
    let script = Script::write()?;
    let script = &script.0;
    let mut bar = progress::Bar::new("rendering");
    let rendered = cached.render_missing(&mut |done| bar.update(done, count))?;
    bar.finish();
    let units = cached.dir.join(format!("h264-g{gop}-b{}", o.bitrate_kbps));
    let complete = |dir: &Path| (0..count).all(|k| dir.join(format!("{k:06}.h264")).is_file());
    if !complete(&units) {
        let _ = std::fs::remove_dir_all(&units);
        eprintln!(
            "sgloc serve-rtsp: encoding {count} frames as H.264 ({} kbit/s, an IDR every {gop})",
            o.bitrate_kbps
        );
        let status = Command::new(&python)
            .arg(script)
            .args(["encode", "--frames"])
            .arg(cached.dir.join("frames"))
            .args([
                "--count",
                &count.to_string(),
                "--fps",
                &fps.to_string(),
                "--gop",
                &gop.to_string(),
            ])
            .args(["--bitrate", &o.bitrate_kbps.to_string(), "--out"])
            .arg(&units)
            .status()
            .context("cannot start the encoder")?;
        if !status.success() || !complete(&units) {
            bail!(
                "encoding {} as H.264 failed ({status})",
                cached.dir.join("frames").display()
            );
        }
    }
    let c = compression(&cached, &units, count)?;
    let e = &c["corner_error"];
    eprintln!(
        "sgloc serve-rtsp: H.264 at {} kbit/s: decode p50 {:.1} ms, p99 {:.1} ms; markers found {} (lossless {}) of {}; \
         corner error against the truth p50 {:.3} px, p99 {:.3} px, max {:.3} px (lossless {:.3} / {:.3} / {:.3}); {}",
        o.bitrate_kbps,
        c["decode_ms"]["p50"].as_f64().unwrap_or(f64::NAN),
        c["decode_ms"]["p99"].as_f64().unwrap_or(f64::NAN),
        c["markers_found"]["h264"],
        c["markers_found"]["lossless"],
        c["markers_visible"],
        e["h264"]["p50_px"].as_f64().unwrap_or(f64::NAN),
        e["h264"]["p99_px"].as_f64().unwrap_or(f64::NAN),
        e["h264"]["max_px"].as_f64().unwrap_or(f64::NAN),
        e["lossless"]["p50_px"].as_f64().unwrap_or(f64::NAN),
        e["lossless"]["p99_px"].as_f64().unwrap_or(f64::NAN),
        e["lossless"]["max_px"].as_f64().unwrap_or(f64::NAN),
        units.join("compression.json").display()
    );
    let mut cmd = Command::new(&python);
    cmd.arg(script)
        .args(["serve", "--units"])
        .arg(&units)
        .args([
            "--count",
            &count.to_string(),
            "--fps",
            &fps.to_string(),
            "--gop",
            &gop.to_string(),
        ])
        .args([
            "--address",
            &o.address,
            "--port",
            &o.port.to_string(),
            "--clock",
        ])
        .arg(&o.clock)
        .stdout(Stdio::piped());
    if o.resume {
        cmd.arg("--resume");
    }
    die_with_parent(&mut cmd);
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [libc::SIGINT, libc::SIGTERM] {
        signal_hook::flag::register(signal, stop.clone())?;
    }
    let mut child = cmd
        .spawn()
        .context("cannot start GStreamer's RTSP server")?;
    let stdout = child.stdout.take().expect("piped");
    let mut lines = BufReader::new(stdout).lines();
    let ready = lines.next().transpose()?.unwrap_or_default();
    let Some(url) = ready.strip_prefix("ready ") else {
        let status = child.wait()?;
        bail!("the RTSP server did not start ({status})");
    };
    // The first line is the URL (scripts read it).
    println!("{url}");
    eprintln!(
        "sgloc serve-rtsp: {} frames of {}x{} at {fps} frames/s ({} rendered now), world clock {}",
        count,
        cached.sim.scenario().camera.width_px,
        cached.sim.scenario().camera.height_px,
        rendered,
        o.clock.display()
    );
    std::thread::spawn(move || lines.map_while(Result::ok).for_each(|l| println!("{l}")));
    loop {
        if let Some(status) = child.try_wait()? {
            return if status.success() {
                Ok(())
            } else {
                Err(anyhow!("the RTSP server ended: {status}"))
            };
        }
        if stop.load(Ordering::Relaxed) {
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            let _ = child.wait();
            return Ok(());
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}
