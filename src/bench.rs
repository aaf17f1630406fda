//! `sgloc bench`: latency, throughput and memory of the real multi-process pipeline on this
//! machine, per frame size.
//!
//! For each resolution it renders a short round-trip crawl (the robot ends where it started, so
//! the session can be played again and again), calibrates the camera on its chessboard views as
//! an operator would, and streams the frames, preloaded into the capture's memory, through the
//! default pipeline (`pipeline.toml` without its scoring sink) at a ladder of frame rates. Every
//! figure comes from the stages' own measurements (`<run>/stats/`, see
//! `sgloc_runtime::stats`) and from `/dev/shm` while the run is up. The highest rate at which
//! every frame was detected and reached `RobotPose` and the capture kept its rate is `max_fps_no_drop`; the
//! latencies reported are those of that run (its first second left out). The highest rate at
//! which no frame was dropped after the first second is `max_fps_sustained_after_start`. The Python reference of the paper's method runs on
//! the same frames for comparison.

use crate::launcher::{self, RunEnd, RunOptions};
use anyhow::{bail, Context as _, Result};
use serde_json::{json, Value};
use sgloc_runtime::stats::StageStats;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

pub struct BenchOptions {
    pub resolutions: Vec<(u32, u32)>,
    /// Frame rates tried, ascending; the ladder stops at the first that drops frames.
    pub rates_hz: Vec<f64>,
    /// Length of each trial.
    pub seconds: f64,
    /// The detect stage's `mode`: `full` or `tracked`.
    pub detect_mode: String,
    /// The start of each trial left out of the latencies (its drops are reported apart).
    pub warmup_seconds: f64,
    pub json: Option<PathBuf>,
    pub out: PathBuf,
    /// Directory holding `pipeline.toml` (and `reference/`).
    pub pipelines: PathBuf,
    /// A Python with `reference/requirements.txt`: time the Python reference on the same frames.
    pub python: Option<PathBuf>,
    /// `run.realtime_priority` of the runs (`None`: the pipeline's).
    pub realtime_priority: Option<u32>,
    /// `run.cpu_dma_latency_us` of the runs (`None`: the pipeline's).
    pub cpu_dma_latency_us: Option<u32>,
    /// Processes that spin on the CPUs beside every trial, in the normal class (what a
    /// newcomer's build or another robot process does to the machine).
    pub busy: u32,
    /// The sheet witness runs beside the chain in every trial (as a plant runs it), instead of
    /// the frame path alone.
    pub with_sheet: bool,
}

/// `n` processes spinning at the normal priority while it lives; stopped when dropped.
struct Busy(Vec<std::process::Child>);

impl Busy {
    fn start(n: u32) -> Result<Self> {
        let spin = || {
            std::process::Command::new("sh")
                .args(["-c", "while :; do :; done"])
                .spawn()
        };
        (0..n)
            .map(|_| spin().context("cannot start a busy process (sh)"))
            .collect::<Result<Vec<_>>>()
            .map(Self)
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        for child in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

pub fn parse_resolution(text: &str) -> Result<(u32, u32)> {
    let (w, h) = text
        .split_once('x')
        .with_context(|| format!("resolution `{text}`: write WIDTHxHEIGHT"))?;
    let (w, h) = (w.trim().parse::<u32>(), h.trim().parse::<u32>());
    match (w, h) {
        (Ok(w), Ok(h)) if (320..=8192).contains(&w) && (240..=8192).contains(&h) => Ok((w, h)),
        _ => bail!("resolution `{text}`: WIDTHxHEIGHT, 320x240 to 8192x8192"),
    }
}

/// Topics of the default pipeline the report is made of.
const FRAMES: &str = "sgloc/camera0/frames";
const DETECTIONS: &str = "sgloc/camera0/marker_detections";
const POSE: &str = "sgloc/robot/pose";

/// `pipeline.toml` streaming the bench session at `rate_hz`, `plays` times, without scoring.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pipeline_for(
    pipelines: &Path,
    scenario: &Path,
    camera: &Path,
    rate_hz: f64,
    plays: u32,
    detect_mode: &str,
    with_sheet: bool,
    out: &Path,
    name: &str,
) -> Result<PathBuf> {
    let mut variant = crate::harness::Variant::of(&pipelines.join("pipeline.toml"))?;
    variant
        .unscored()
        .session(scenario, camera)?
        .set("stages.capture.params.rate_hz", rate_hz)
        .set("stages.capture.params.repeat", plays as i64)
        .set("stages.capture.params.preload", true)
        // One image a second in the recording, as a long session would keep (every frame is
        // still published and processed).
        .set(
            "stages.capture.params.log_every_n",
            rate_hz.round().max(1.0) as i64,
        )
        .set("stages.detect.params.mode", detect_mode);
    if !with_sheet {
        // The frame path alone: the sheet witness takes frames off it, at its own pace.
        variant
            .remove("stages.sheet")
            .remove("stages.extrinsics.inputs.sheet");
    }
    variant.write(out, name)
}

/// Samples the size of this run's shared-memory files until stopped; the peak, bytes.
struct ShmWatch {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<u64>,
}

impl ShmWatch {
    fn start(run_id: &str) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let prefix = format!("sgloc_{run_id}_");
        let flag = Arc::clone(&stop);
        let thread = std::thread::spawn(move || {
            let mut peak = 0u64;
            while !flag.load(Ordering::Relaxed) {
                peak = peak.max(shm_bytes(&prefix));
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
            peak
        });
        Self { stop, thread }
    }

    fn peak_bytes(self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().unwrap_or(0)
    }
}

/// Bytes of `/dev/shm` files whose names start with `prefix` (the run's iceoryx2 prefix).
pub fn shm_bytes(prefix: &str) -> u64 {
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return 0;
    };
    dir.filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .filter_map(|e| e.metadata().ok())
        .map(|m| m.len())
        .sum()
}

/// The runs' `run` settings that shape latency: the stages' SCHED_FIFO priority (0: the normal
/// class) and the CPU wake-up latency request, as the options or `pipeline.toml` give them.
fn run_settings(options: &BenchOptions) -> Result<(u32, Option<u32>)> {
    let path = options.pipelines.join("pipeline.toml");
    let run = sgloc_runtime::PipelineConfig::load(&path)
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .run;
    Ok((
        options.realtime_priority.unwrap_or(run.realtime_priority),
        options.cpu_dma_latency_us.or(run.cpu_dma_latency_us),
    ))
}

/// One trial: the pipeline at one rate, for `seconds` (at least one play of the session).
fn trial(
    options: &BenchOptions,
    res: (u32, u32),
    scenario: &Path,
    camera: &Path,
    rate: f64,
    play_length: u64,
) -> Result<Value> {
    let frames_wanted = ((rate * options.seconds).ceil() as u64).max(play_length);
    let plays = frames_wanted.div_ceil(play_length) as u32;
    let name = format!("bench-{}x{}-{}-{rate}hz", res.0, res.1, options.detect_mode);
    let config = pipeline_for(
        &options.pipelines,
        scenario,
        camera,
        rate,
        plays,
        &options.detect_mode,
        options.with_sheet,
        &options.out,
        &name,
    )?;
    let run_settings = [
        ("realtime_priority", options.realtime_priority),
        ("cpu_dma_latency_us", options.cpu_dma_latency_us),
    ];
    if run_settings.iter().any(|(_, v)| v.is_some()) {
        let mut table: toml::Table = toml::from_str(&std::fs::read_to_string(&config)?)?;
        if let Some(run) = table.get_mut("run").and_then(toml::Value::as_table_mut) {
            for (key, value) in run_settings {
                if let Some(v) = value {
                    run.insert(key.into(), toml::Value::Integer(v.into()));
                }
            }
        }
        std::fs::write(&config, toml::to_string(&table)?)?;
    }
    let run_id = format!("{name}-{}", std::process::id()).replace('.', "_");
    let run_dir = options.out.join(&run_id);
    let _ = std::fs::remove_dir_all(&run_dir);
    let watch = ShmWatch::start(&run_id);
    let end = launcher::run(RunOptions {
        config_path: config,
        run_id: Some(run_id.clone()),
        viewer: None,
        progress: false,
        report: false,
        stage_log: Some(options.out.join("stages.log")),
    });
    let shm_peak = watch.peak_bytes();
    if end? != RunEnd::Completed {
        bail!(
            "bench run {run_id} did not complete; stage logs in {}",
            options.out.join("stages.log").display()
        );
    }
    let stats = StageStats::read_run(&run_dir)?;
    let all = |stage: &str| stats.get(stage).map(|v| v.as_slice()).unwrap_or(&[]);
    let series = |stage: &str, pick: &dyn Fn(&StageStats) -> Vec<(u64, u64)>| -> Vec<(u64, u64)> {
        all(stage).iter().flat_map(pick).collect()
    };
    let capture = all("capture");
    let sent: u64 = capture.iter().filter_map(|s| s.sent.get(FRAMES)).sum();
    let first = capture.iter().filter_map(|s| s.first_sent_ns).min();
    let last = capture.iter().filter_map(|s| s.last_sent_ns).max();
    let achieved_hz = match (first, last) {
        (Some(a), Some(b)) if b > a && sent > 1 => (sent - 1) as f64 * 1e9 / (b - a) as f64,
        _ => 0.0,
    };
    // The first second is the start: the first frame is scanned whole and the frames behind it
    // queue. Its frames count for drops (reported apart) but not for the latencies.
    let warmup = (rate * options.warmup_seconds).ceil() as u64;
    let steady = |q: u64| q >= warmup;
    let frame_sequences: BTreeSet<u64> = series("capture", &|s| {
        s.since_capture
            .get(FRAMES)
            .map(|x| x.records.clone())
            .unwrap_or_default()
    })
    .iter()
    .map(|r| r.0)
    .collect();
    let detected: BTreeMap<u64, u64> = series("detect", &|s| {
        s.since_capture
            .get(DETECTIONS)
            .map(|x| x.records.clone())
            .unwrap_or_default()
    })
    .into_iter()
    .collect();
    // A frame counts when it was detected and reached RobotPose: a detect stage that falls
    // behind skips frames while the robot's joint state still poses them, so poses alone
    // would count a slow detect as keeping up.
    let all_poses: Vec<(u64, u64)> = series("fuse", &|s| {
        s.since_capture
            .get(POSE)
            .map(|x| x.records.clone())
            .unwrap_or_default()
    })
    .into_iter()
    .filter(|(q, _)| detected.contains_key(q))
    .collect();
    let posed: BTreeSet<u64> = all_poses.iter().map(|(q, _)| *q).collect();
    let dropped = frame_sequences.difference(&posed).count() as u64;
    let dropped_at_start = frame_sequences
        .difference(&posed)
        .filter(|q| !steady(**q))
        .count() as u64;
    let poses: Vec<(u64, u64)> = all_poses.into_iter().filter(|r| steady(r.0)).collect();
    // Per frame, from its detections to the first pose after them: a pose the fuse published
    // for the frame from the joint state alone while detection was behind (a busy machine)
    // came before them and is no part of this.
    let mut first_pose_after: BTreeMap<u64, u64> = BTreeMap::new();
    for (q, pose) in &poses {
        if let Some(d) = detected.get(q).filter(|d| pose >= *d) {
            let since = first_pose_after.entry(*q).or_insert(u64::MAX);
            *since = (*since).min(pose - d);
        }
    }
    let after_detect: Vec<u64> = first_pose_after.into_values().collect();
    let mut stages_ms = serde_json::Map::new();
    let mut measures_ms = serde_json::Map::new();
    let mut rss_mb = serde_json::Map::new();
    let mut hops = Vec::new();
    let mut hop_by_input = serde_json::Map::new();
    let (mut frame_bytes, mut copied) = (0u64, 0u64);
    // Per stage input that takes the newest frame: frames it skipped to keep up.
    let mut frames_skipped: BTreeMap<String, u64> = BTreeMap::new();
    for (stage, runs) in &stats {
        // Per frame: every handler call the frame caused (its detections, joint state, gait
        // events and the feedback of its snapped claws all carry its sequence).
        let mut per_frame: BTreeMap<u64, u64> = BTreeMap::new();
        for r in runs
            .iter()
            .flat_map(|s| &s.process.records)
            .filter(|r| steady(r.0))
        {
            *per_frame.entry(r.0).or_default() += r.1;
        }
        stages_ms.insert(
            stage.clone(),
            crate::harness::quantiles(&per_frame.into_values().collect::<Vec<_>>(), 1e-6),
        );
        // The stage's own measurements of parts of its work (detection alone, a solve).
        let mut custom: BTreeMap<&str, Vec<u64>> = BTreeMap::new();
        for s in runs {
            for (name, m) in &s.custom {
                custom
                    .entry(name)
                    .or_default()
                    .extend(m.records.iter().filter(|r| steady(r.0)).map(|r| r.1));
            }
        }
        for (name, v) in custom {
            measures_ms.insert(
                format!("{stage}.{name}"),
                crate::harness::quantiles(&v, 1e-6),
            );
        }
        rss_mb.insert(
            stage.clone(),
            json!(runs
                .iter()
                .map(|s| s.memory.peak_rss_mb)
                .fold(0.0, f64::max)),
        );
        for s in runs {
            for (port, h) in &s.hops {
                let v: Vec<u64> = h
                    .records
                    .iter()
                    .filter(|r| steady(r.0))
                    .map(|r| r.1)
                    .collect();
                hops.extend(&v);
                hop_by_input.insert(
                    format!("{stage}.{port}"),
                    crate::harness::quantiles(&v, 1e-3),
                );
            }
            frame_bytes += s.frame_bytes_received;
            copied += s.frame_bytes_copied;
            for (port, n) in &s.frames_skipped {
                *frames_skipped.entry(format!("{stage}.{port}")).or_default() += n;
            }
        }
    }
    let e2e: Vec<u64> = poses.iter().map(|r| r.1).collect();
    // Sustained: after the start, every frame was detected and reached RobotPose, and the capture kept its rate.
    let sustained = dropped == dropped_at_start && sent > 0 && achieved_hz >= 0.95 * rate;
    Ok(json!({
        "rate_hz": rate,
        "achieved_hz": achieved_hz,
        "sustained": sustained,
        "frames": sent,
        "dropped": dropped - dropped_at_start,
        "dropped_at_start": dropped_at_start,
        "warmup_frames": warmup,
        "stages_ms": stages_ms,
        "measures_ms": measures_ms,
        "after_detect_ms": crate::harness::quantiles(&after_detect, 1e-6),
        "hop_us": crate::harness::quantiles(&hops, 1e-3),
        "hop_us_by_input": hop_by_input,
        "end_to_end_ms": crate::harness::quantiles(&e2e, 1e-6),
        "rss_mb": rss_mb,
        "shm_mb": shm_peak as f64 / (1 << 20) as f64,
        "frame_bytes_received": frame_bytes,
        "frame_bytes_copied_between_processes": copied,
        "frames_skipped": frames_skipped,
        "run": run_dir.to_string_lossy(),
    }))
}

/// The Python reference's time per processed frame on the bench session's frames.
/// Frames of the bench session the sheet witness is timed on.
const SHEET_FRAMES: u32 = 16;

/// The sheet witness's core on frames of the bench session (`pipeline.toml`'s sheet settings and
/// site, the session's calibrated camera), one after another in this process: its time per
/// frame and per step, and what it made of them. `None` when the pipeline has no sheet stage.
/// The stage itself runs beside the chain at a lower priority, off the frame path.
fn sheet_timing(
    options: &BenchOptions,
    scenario: &Path,
    camera: &Path,
    play_length: u64,
) -> Result<Option<Value>> {
    let config = sgloc_runtime::PipelineConfig::load(&options.pipelines.join("pipeline.toml"))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    if !config.stages.contains_key("sheet") {
        return Ok(None);
    }
    let model = sgloc_geometry::CameraModel::load(camera)
        .map_err(|e| anyhow::anyhow!("{}: {e}", camera.display()))?;
    let core = sgloc_sheet::core_from_config(&config, model)?;
    let cached = sgloc_sim::dataset::CachedSession::new(sgloc_sim::Simulator::load(scenario)?);
    let (mut total, mut steps) = (Vec::new(), [Vec::new(), Vec::new(), Vec::new(), Vec::new()]);
    let mut states: BTreeMap<String, u32> = BTreeMap::new();
    let frames = (SHEET_FRAMES as u64).min(play_length).max(1);
    for k in 0..frames {
        let index = (k * play_length / frames) as u32;
        let (pgm, _, _) = cached.frame_image(index)?;
        let image = opencv::imgcodecs::imdecode(
            &opencv::core::Vector::<u8>::from_slice(&pgm),
            opencv::imgcodecs::IMREAD_GRAYSCALE,
        )
        .with_context(|| format!("bench frame {index} does not decode"))?;
        let clock = std::time::Instant::now();
        let outcome = core.frame(&image)?;
        total.push(clock.elapsed().as_nanos() as u64);
        let t = outcome.timings;
        for (v, ns) in steps
            .iter_mut()
            .zip([t.openings_ns, t.lattice_ns, t.cells_ns, t.search_ns])
        {
            v.push(ns);
        }
        *states.entry(outcome.state.name().to_owned()).or_default() += 1;
    }
    let [openings, lattice, cells, search] = steps.map(|v| crate::harness::quantiles(&v, 1e-6));
    Ok(Some(json!({
        "frames": frames,
        "frame_ms": crate::harness::quantiles(&total, 1e-6),
        "steps_ms": { "openings": openings, "lattice": lattice, "cells": cells, "search": search },
        "states": states,
    })))
}

fn python_ms_per_frame(
    options: &BenchOptions,
    python: &Path,
    scenario: &Path,
    camera: &Path,
) -> Result<f64> {
    let report = crate::harness::run_python_reference(
        &options.pipelines,
        python,
        scenario,
        camera,
        &options.out,
    )?;
    report["ms_per_frame"]
        .as_f64()
        .context("the Python reference reported no ms_per_frame")
}

pub fn run(options: &BenchOptions) -> Result<Value> {
    if options.rates_hz.is_empty()
        || options
            .rates_hz
            .iter()
            .any(|r| !(r.is_finite() && *r > 0.0))
    {
        bail!("--rates: one or more frame rates > 0");
    }
    if !matches!(options.detect_mode.as_str(), "full" | "tracked") {
        bail!(
            "--detect-mode: full or tracked, not `{}`",
            options.detect_mode
        );
    }
    if !(options.warmup_seconds.is_finite()
        && options.warmup_seconds >= 0.0
        && options.warmup_seconds < options.seconds)
    {
        bail!("--warmup-seconds: 0 or more, less than --seconds");
    }
    if !(options.seconds.is_finite() && options.seconds > 0.0) {
        bail!("--seconds must be > 0");
    }
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("cannot create {}", options.out.display()))?;
    let mut resolutions = serde_json::Map::new();
    let busy = Busy::start(options.busy)?;
    let mut python_ms = serde_json::Map::new();
    let mut speedup = serde_json::Map::new();
    for &(w, h) in &options.resolutions {
        let key = format!("{w}x{h}");
        let (scenario, camera, play_length) = crate::harness::bench_session(&options.out, w, h)?;
        let mut trials = Vec::new();
        for &rate in &options.rates_hz {
            eprintln!(
                "sgloc bench {key}: {rate} frames/s for {} s",
                options.seconds
            );
            let t = trial(options, (w, h), &scenario, &camera, rate, play_length)?;
            let ok = t["sustained"].as_bool().unwrap_or(false);
            eprintln!(
                "  {} frames at {:.1}/s, {} dropped, {}, end to end p99 {:.2} ms",
                t["frames"],
                t["achieved_hz"].as_f64().unwrap_or(0.0),
                t["dropped"],
                skipped_text(&t["frames_skipped"]),
                t["end_to_end_ms"]["p99"].as_f64().unwrap_or(f64::NAN)
            );
            trials.push(t);
            if !ok {
                break;
            }
        }
        // No drop at all, the start included; the figures are those of that trial.
        let clean = |t: &&Value| {
            t["sustained"].as_bool() == Some(true) && t["dropped_at_start"].as_u64() == Some(0)
        };
        let best = trials
            .iter()
            .rev()
            .find(clean)
            .unwrap_or(&trials[0])
            .clone();
        let rate_of = |pick: &dyn Fn(&&Value) -> bool| {
            trials
                .iter()
                .filter(pick)
                .filter_map(|t| t["rate_hz"].as_f64())
                .fold(0.0, f64::max)
        };
        let max_fps = rate_of(&clean);
        let max_sustained = rate_of(&|t: &&Value| t["sustained"].as_bool() == Some(true));
        let mut entry = best.as_object().cloned().unwrap_or_default();
        entry.insert("max_fps_no_drop".into(), json!(max_fps));
        entry.insert("max_fps_sustained_after_start".into(), json!(max_sustained));
        entry.insert("measured_at_hz".into(), best["rate_hz"].clone());
        entry.insert("trials".into(), Value::Array(trials));
        eprintln!("sgloc bench {key}: the sheet witness on {SHEET_FRAMES} frames");
        entry.insert(
            "sheet".into(),
            sheet_timing(options, &scenario, &camera, play_length)?.unwrap_or(Value::Null),
        );
        if let Some(python) = &options.python {
            let ms = python_ms_per_frame(options, python, &scenario, &camera)?;
            python_ms.insert(key.clone(), json!(ms));
            if let Some(ours) = best["end_to_end_ms"]["p50"].as_f64() {
                speedup.insert(key.clone(), json!(ms / ours));
            }
        }
        resolutions.insert(key, Value::Object(entry));
    }
    drop(busy);
    let (realtime_priority, cpu_dma_latency_us) = run_settings(options)?;
    let mut machine = machine();
    {
        // The floor under the same CPU wake-up request the runs held.
        let _held = cpu_dma_latency_us
            .map(sgloc_runtime::pm_qos::request_cpu_latency)
            .transpose()?;
        machine["wakeup_floor_us"] = wakeup_floor_us()?;
    }
    let report = json!({
        "machine": machine,
        "detect_mode": options.detect_mode,
        "realtime_priority": realtime_priority,
        "cpu_dma_latency_us": cpu_dma_latency_us,
        "busy_processes": options.busy,
        "sheet_beside_chain": options.with_sheet,
        "seconds_per_trial": options.seconds,
        "resolutions": resolutions,
        "python_reference_ms_per_frame": python_ms,
        "speedup_vs_python": speedup,
        "speedup_basis": "the Python reference's time per frame over sgloc's end-to-end p50 (capture to RobotPose) at max_fps_no_drop",
    });
    if let Some(path) = &options.json {
        std::fs::write(path, serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(report)
}

/// This machine's floor under any wake-up hop: a thread blocked on a Unix datagram socket (what
/// iceoryx2's events use) woken by another, idle otherwise, µs.
fn wakeup_floor_us() -> Result<Value> {
    let (tx, rx) = std::os::unix::net::UnixDatagram::pair()?;
    let receiver = std::thread::spawn(move || -> Vec<u64> {
        let mut buf = [0u8; 8];
        let mut out = Vec::new();
        while let Ok(8) = rx.recv(&mut buf) {
            let sent = u64::from_le_bytes(buf);
            if sent == 0 {
                break;
            }
            out.push(sgloc_msgs::monotonic_ns().saturating_sub(sent));
        }
        out
    });
    for _ in 0..400 {
        // Long enough apart for the receiver's core to go idle, as a stage's does between frames.
        std::thread::sleep(std::time::Duration::from_millis(2));
        tx.send(&sgloc_msgs::monotonic_ns().to_le_bytes())?;
    }
    tx.send(&0u64.to_le_bytes())?;
    let samples = receiver
        .join()
        .map_err(|_| anyhow::anyhow!("wake-up probe thread failed"))?;
    Ok(crate::harness::quantiles(&samples, 1e-3))
}

fn machine() -> Value {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo.lines().find_map(|l| {
        l.strip_prefix("model name")?
            .split_once(':')
            .map(|(_, m)| m.trim().to_owned())
    });
    json!({
        "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "cpu_model": model,
        "cpuidle_driver": std::fs::read_to_string("/sys/devices/system/cpu/cpuidle/current_driver").ok().map(|s| s.trim().to_owned()),
    })
}

/// `detect.frames 12, ...`: the frames each stage input skipped, or that none did.
fn skipped_text(skipped: &Value) -> String {
    let parts: Vec<String> = skipped
        .as_object()
        .into_iter()
        .flatten()
        .filter(|(_, n)| n.as_u64().unwrap_or(0) > 0)
        .map(|(input, n)| format!("{input} {n}"))
        .collect();
    if parts.is_empty() {
        "no stage skipped a frame".to_owned()
    } else {
        format!("frames skipped by {}", parts.join(", "))
    }
}

/// The report as a table.
pub fn table(report: &Value) -> String {
    let n = |v: &Value, d: usize| v.as_f64().map_or("-".to_owned(), |x| format!("{x:.d$}"));
    let floor = &report["machine"]["wakeup_floor_us"];
    let mut out = format!(
        "sgloc bench on {} cpus ({}), detection {}, stages' SCHED_FIFO priority {}, {} busy processes beside, {}, CPU wake-up latency request {}; this machine wakes a blocked thread in {} us p50, {} us p99\n",
        report["machine"]["cpus"],
        report["machine"]["cpu_model"].as_str().unwrap_or("?"),
        report["detect_mode"].as_str().unwrap_or("?"),
        report["realtime_priority"],
        report["busy_processes"].as_u64().unwrap_or(0),
        if report["sheet_beside_chain"].as_bool() == Some(true) { "the sheet witness beside the chain" } else { "the frame path alone" },
        report["cpu_dma_latency_us"].as_u64().map_or("none".to_owned(), |us| format!("{us} us")),
        n(&floor["p50"], 1),
        n(&floor["p99"], 1),
    );
    for (key, r) in report["resolutions"].as_object().into_iter().flatten() {
        out.push_str(&format!(
            "\n{key}: {} frames/s with none dropped, {} frames/s sustained after the first second (figures at {} frames/s: {} frames, {} dropped; the first {} left out of the latencies)\n",
            n(&r["max_fps_no_drop"], 0),
            n(&r["max_fps_sustained_after_start"], 0),
            n(&r["measured_at_hz"], 0),
            r["frames"],
            r["dropped"].as_u64().unwrap_or(0) + r["dropped_at_start"].as_u64().unwrap_or(0),
            r["warmup_frames"]
        ));
        out.push_str(&format!("  {:<28} {:>10} {:>10}\n", "", "p50", "p99"));
        for (stage, q) in r["stages_ms"].as_object().into_iter().flatten() {
            out.push_str(&format!(
                "  {:<28} {:>7} ms {:>7} ms\n",
                format!("stage {stage}"),
                n(&q["p50"], 2),
                n(&q["p99"], 2)
            ));
        }
        for (name, q) in r["measures_ms"].as_object().into_iter().flatten() {
            out.push_str(&format!(
                "  {:<28} {:>7} ms {:>7} ms  ({} frames)\n",
                format!("  {}", name.replace('.', ": ")),
                n(&q["p50"], 2),
                n(&q["p99"], 2),
                q["count"]
            ));
        }
        for (what, k, unit, d) in [
            ("after detection", "after_detect_ms", "ms", 2),
            ("end to end", "end_to_end_ms", "ms", 2),
            ("iceoryx2 hop", "hop_us", "us", 1),
        ] {
            out.push_str(&format!(
                "  {what:<28} {:>7} {unit} {:>7} {unit}\n",
                n(&r[k]["p50"], d),
                n(&r[k]["p99"], d)
            ));
        }
        let rss: Vec<String> = r["rss_mb"]
            .as_object()
            .into_iter()
            .flatten()
            .map(|(s, v)| format!("{s} {}", n(v, 0)))
            .collect();
        out.push_str(&format!("  resident MB: {}\n", rss.join(", ")));
        out.push_str(&format!(
            "  shared memory {} MB; frame bytes copied between processes {} of {}\n",
            n(&r["shm_mb"], 1),
            r["frame_bytes_copied_between_processes"],
            r["frame_bytes_received"]
        ));
        out.push_str(&format!("  {}\n", skipped_text(&r["frames_skipped"])));
        for t in r["trials"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|t| t["rate_hz"] != r["measured_at_hz"])
        {
            out.push_str(&format!(
                "  at {} frames/s: {} of {} frames dropped, {}\n",
                n(&t["rate_hz"], 0),
                t["dropped"].as_u64().unwrap_or(0) + t["dropped_at_start"].as_u64().unwrap_or(0),
                t["frames"],
                skipped_text(&t["frames_skipped"])
            ));
        }
        let sheet = &r["sheet"];
        if !sheet.is_null() {
            let states: Vec<String> = sheet["states"]
                .as_object()
                .into_iter()
                .flatten()
                .map(|(s, n)| format!("{n} {s}"))
                .collect();
            out.push_str(&format!(
                "  sheet witness (off the frame path): {} ms p50, {} ms max a frame over {} frames ({}); openings {} ms, lattice {} ms, cells {} ms, search {} ms p50\n",
                n(&sheet["frame_ms"]["p50"], 0),
                n(&sheet["frame_ms"]["max"], 0),
                sheet["frames"],
                states.join(", "),
                n(&sheet["steps_ms"]["openings"]["p50"], 1),
                n(&sheet["steps_ms"]["lattice"]["p50"], 1),
                n(&sheet["steps_ms"]["cells"]["p50"], 1),
                n(&sheet["steps_ms"]["search"]["p50"], 1),
            ));
        }
        if let Some(ms) = report["python_reference_ms_per_frame"][key].as_f64() {
            out.push_str(&format!(
                "  Python reference {ms:.1} ms/frame: sgloc {}x faster (end-to-end p50)\n",
                n(&report["speedup_vs_python"][key], 1)
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank() {
        let v: Vec<u64> = (1..=100).collect();
        let q = crate::harness::quantiles(&v, 1.0);
        assert_eq!(
            (q["p50"].as_f64(), q["p99"].as_f64(), q["max"].as_f64()),
            (Some(50.0), Some(99.0), Some(100.0))
        );
        assert_eq!(crate::harness::quantiles(&[], 1.0)["p50"], Value::Null);
    }

    #[test]
    fn resolutions_parse_or_name_the_text() {
        assert_eq!(parse_resolution("2560x1440").unwrap(), (2560, 1440));
        assert!(parse_resolution("2560*1440")
            .unwrap_err()
            .to_string()
            .contains("2560*1440"));
        assert!(parse_resolution("10x10").is_err());
    }

    #[test]
    fn the_bench_session_returns_to_its_start() {
        let s = sgloc_sim::scenario::Scenario::parse(
            &crate::harness::bench_scenario_text(1920, 1080),
            "bench",
        )
        .unwrap();
        let total: (i32, i32) = (1..=s.cycles())
            .map(|c| s.step(c).unwrap())
            .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        assert_eq!(total, (0, 0));
        assert_eq!((s.camera.width_px, s.camera.height_px), (1920, 1080));
    }
}
