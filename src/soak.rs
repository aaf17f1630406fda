//! `sgloc soak`: the real multi-process pipeline for hours on the bench session played again
//! and again (frames repeat; sequence numbers never do), with the recording at its defaults,
//! then a report of each stage's memory, open files and threads over time, the latency over
//! time, and the size of the recording per hour.
//!
//! Everything comes from the stages' own vitals (`<run>/stats/<stage>.<attempt>.vitals.jsonl`,
//! one line every `stats::VITALS_EVERY`, see `sgloc_runtime::stats`), the stages' final
//! measurements and the run's files. Memory growth is measured from the first vitals after
//! `warmup_minutes` (the first frames allocate the stages' buffers) to the largest value after
//! it, for the resident set and for the process's own part of it (less the pages of the run's
//! shared memory it has touched, which a fixed frame pool bounds); latency drift compares the
//! first and the last `window_minutes` after the warm-up.

use crate::launcher::{self, RunEnd, RunOptions};
use anyhow::{bail, Context as _, Result};
use serde_json::{json, Value};
use sgloc_runtime::stats::{StageStats, Vitals};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub struct SoakOptions {
    pub hours: f64,
    pub rate_hz: f64,
    pub resolution: (u32, u32),
    pub detect_mode: String,
    pub warmup_minutes: f64,
    pub window_minutes: f64,
    /// `run.segment_minutes` of the soaked run (`None`: the default).
    pub segment_minutes: Option<f64>,
    pub json: Option<PathBuf>,
    pub out: PathBuf,
    pub pipelines: PathBuf,
}

const POSE: &str = "sgloc/robot/pose";
const FRAMES: &str = "sgloc/camera0/frames";

/// Every vitals line of a run, per stage (restarts appended in attempt order).
pub fn read_vitals(run_dir: &Path) -> Result<BTreeMap<String, Vec<Vitals>>> {
    let dir = run_dir.join("stats");
    let mut files: Vec<(String, u32, PathBuf)> = Vec::new();
    for entry in
        std::fs::read_dir(&dir).with_context(|| format!("no vitals in {}", dir.display()))?
    {
        let path = entry?.path();
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let Some(stem) = name.strip_suffix(".vitals.jsonl") else {
            continue;
        };
        let Some((stage, attempt)) = stem.rsplit_once('.') else {
            continue;
        };
        let Ok(attempt) = attempt.parse::<u32>() else {
            continue;
        };
        files.push((stage.to_owned(), attempt, path));
    }
    files.sort();
    let mut out: BTreeMap<String, Vec<Vitals>> = BTreeMap::new();
    for (stage, _, path) in files {
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        for (n, line) in text.lines().enumerate() {
            // A stage killed mid-write leaves a torn last line; it is the only one skipped.
            match serde_json::from_str::<Vitals>(line) {
                Ok(v) => out.entry(stage.clone()).or_default().push(v),
                Err(e) if n + 1 == text.lines().count() => {
                    eprintln!("sgloc: {}: last line torn ({e}), skipped", path.display())
                }
                Err(e) => bail!("{}: line {}: {e}", path.display(), n + 1),
            }
        }
    }
    Ok(out)
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// Least-squares slope of `y` over `x`.
fn slope(points: &[(f64, f64)]) -> Option<f64> {
    let n = points.len() as f64;
    if points.len() < 3 {
        return None;
    }
    let (mx, my) = (
        points.iter().map(|p| p.0).sum::<f64>() / n,
        points.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

/// The report of a soaked run, from its files.
pub fn report(run_dir: &Path, warmup_minutes: f64, window_minutes: f64) -> Result<Value> {
    let vitals = read_vitals(run_dir)?;
    let start_ns = vitals
        .values()
        .flatten()
        .map(|v| v.realtime_ns.saturating_sub((v.uptime_s * 1e9) as u64))
        .min()
        .context("the run wrote no vitals")?;
    let minutes = |v: &Vitals| (v.realtime_ns.saturating_sub(start_ns)) as f64 / 60e9;
    let end_minutes = vitals.values().flatten().map(minutes).fold(0.0, f64::max);
    if end_minutes <= warmup_minutes + window_minutes {
        bail!("the run lasted {end_minutes:.1} min: too short for a {warmup_minutes} min warm-up and {window_minutes} min windows");
    }
    let mut stages = serde_json::Map::new();
    let mut worst_growth: f64 = 0.0;
    let mut worst_trend: f64 = 0.0;
    let mut worst_own_growth: f64 = 0.0;
    let mut worst_own_trend: f64 = 0.0;
    for (stage, lines) in &vitals {
        let after: Vec<&Vitals> = lines
            .iter()
            .filter(|v| minutes(v) >= warmup_minutes)
            .collect();
        let (Some(first), Some(last)) = (after.first(), after.last()) else {
            continue;
        };
        // The first and the last whole window after the warm-up: their typical (median) level
        // is the trend; the peak over the value at the warm-up bounds what the stage ever took.
        let in_window =
            |v: &&&Vitals, from: f64| (from..from + window_minutes).contains(&minutes(v));
        let last_from = warmup_minutes
            + ((end_minutes - warmup_minutes) / window_minutes)
                .floor()
                .max(1.0)
                * window_minutes
            - window_minutes;
        let growth = |pick: &dyn Fn(&Vitals) -> f64| -> Value {
            let base = pick(first);
            let max = after.iter().map(|v| pick(v)).fold(f64::MIN, f64::max);
            let pct = |x: f64, of: f64| if of > 0.0 { (x - of) / of * 100.0 } else { 0.0 };
            let mut early: Vec<f64> = after
                .iter()
                .filter(|v| in_window(v, warmup_minutes))
                .map(|v| pick(v))
                .collect();
            let mut late: Vec<f64> = after
                .iter()
                .filter(|v| in_window(v, last_from))
                .map(|v| pick(v))
                .collect();
            let (early, late) = (median(&mut early), median(&mut late));
            json!({
                "at_warmup": base,
                "max": max,
                "last": pick(last),
                "max_growth_pct": pct(max, base),
                "first_window_median": early,
                "last_window_median": late,
                "trend_pct": match (early, late) { (Some(e), Some(l)) => json!(pct(l, e)), _ => Value::Null },
            })
        };
        let rss = growth(&|v| v.memory.rss_mb);
        worst_growth = worst_growth.max(rss["max_growth_pct"].as_f64().unwrap_or(0.0));
        worst_trend = worst_trend.max(rss["trend_pct"].as_f64().unwrap_or(0.0));
        // RSS counts the pages of the run's shared memory (the frame pool, every topic's
        // samples) this process has touched so far; a reader touches more of a fixed pool as
        // more frames are in flight at once (the machine loaded), which is not growth. What
        // the process holds of its own is the rest.
        let own = growth(&|v| v.memory.rss_mb - v.memory.shared_mb);
        worst_own_trend = worst_own_trend.max(own["trend_pct"].as_f64().unwrap_or(0.0));
        worst_own_growth = worst_own_growth.max(own["max_growth_pct"].as_f64().unwrap_or(0.0));
        let restarts = lines
            .windows(2)
            .filter(|w| w[1].uptime_s < w[0].uptime_s)
            .count();
        stages.insert(
            stage.clone(),
            json!({
                "rss_mb": rss,
                "own_mb": own,
                "shared_mb": growth(&|v| v.memory.shared_mb),
                "anon_mb": growth(&|v| v.memory.anon_mb),
                "open_files": growth(&|v| v.open_files as f64),
                "threads": growth(&|v| v.threads as f64),
                "restarts": restarts,
                "skipped": last.skipped,
                "frames_skipped": last.frames_skipped,
                "vitals_lines": lines.len(),
            }),
        );
    }
    // Latency over time: the fuse stage's capture-to-RobotPose of each vitals interval.
    let intervals: Vec<(f64, f64, f64)> = vitals
        .get("fuse")
        .into_iter()
        .flatten()
        .filter_map(|v| {
            v.since_capture_ms
                .get(POSE)
                .map(|w| (minutes(v), w.p50, w.p99))
        })
        .filter(|(m, _, _)| *m >= warmup_minutes)
        .collect();
    let bucket_of = |m: f64| ((m - warmup_minutes) / window_minutes).floor() as u64;
    let mut buckets: BTreeMap<u64, Vec<(f64, f64)>> = BTreeMap::new();
    for (m, p50, p99) in &intervals {
        buckets.entry(bucket_of(*m)).or_default().push((*p50, *p99));
    }
    // The last bucket counts only if it is whole.
    let whole_buckets = ((end_minutes - warmup_minutes) / window_minutes).floor() as u64;
    let over_time: Vec<Value> = buckets
        .iter()
        .filter(|(b, _)| **b < whole_buckets)
        .map(|(b, v)| {
            let mut p50: Vec<f64> = v.iter().map(|x| x.0).collect();
            let mut p99: Vec<f64> = v.iter().map(|x| x.1).collect();
            let worst = p99.iter().cloned().fold(0.0, f64::max);
            json!({
                "from_minute": warmup_minutes + *b as f64 * window_minutes,
                "intervals": v.len(),
                "p50_ms": median(&mut p50),
                "p99_ms_median_interval": median(&mut p99),
                "p99_ms_worst_interval": worst,
            })
        })
        .collect();
    let drift = match (over_time.first(), over_time.last()) {
        (Some(a), Some(b)) if over_time.len() >= 2 => {
            let rel = |k: &str| -> Value {
                match (a[k].as_f64(), b[k].as_f64()) {
                    (Some(x), Some(y)) if x > 0.0 => json!((y - x) / x * 100.0),
                    _ => Value::Null,
                }
            };
            json!({"p50_pct": rel("p50_ms"), "p99_pct": rel("p99_ms_median_interval")})
        }
        _ => Value::Null,
    };
    let hours = end_minutes / 60.0;
    let p99_points: Vec<(f64, f64)> = intervals
        .iter()
        .map(|(m, _, p99)| (m / 60.0, *p99))
        .collect();
    let p50_points: Vec<(f64, f64)> = intervals
        .iter()
        .map(|(m, p50, _)| (m / 60.0, *p50))
        .collect();
    // Frames: what the capture sent and what reached RobotPose (final counts of each attempt).
    let final_count = |stage: &str, topic: &str| -> u64 {
        let lines = vitals.get(stage).map(|v| v.as_slice()).unwrap_or(&[]);
        // Per attempt the counts grow; an attempt ends where uptime falls.
        let mut total = 0;
        for (i, v) in lines.iter().enumerate() {
            let ends = lines.get(i + 1).is_none_or(|n| n.uptime_s < v.uptime_s);
            if ends {
                total += v.sent.get(topic).copied().unwrap_or(0);
            }
        }
        total
    };
    let stats = StageStats::read_run(run_dir).ok().filter(|s| !s.is_empty());
    let sent_total = |stage: &str, topic: &str| -> Option<u64> {
        stats.as_ref().map(|s| {
            s.get(stage)
                .into_iter()
                .flatten()
                .filter_map(|x| x.sent.get(topic))
                .sum()
        })
    };
    let frames = sent_total("capture", FRAMES).unwrap_or_else(|| final_count("capture", FRAMES));
    let poses = sent_total("fuse", POSE).unwrap_or_else(|| final_count("fuse", POSE));
    let mut rrd_bytes: BTreeMap<String, u64> = BTreeMap::new();
    let files = sgloc_runtime::recording::run_recordings(run_dir)?;
    for f in &files {
        let name = f
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let stage = name.split('.').next().unwrap_or_default().to_owned();
        *rrd_bytes.entry(stage).or_default() += std::fs::metadata(f).map(|m| m.len()).unwrap_or(0);
    }
    let total_rrd: u64 = rrd_bytes.values().sum();
    let largest = files
        .iter()
        .filter_map(|f| std::fs::metadata(f).ok().map(|m| m.len()))
        .max()
        .unwrap_or(0);
    Ok(json!({
        "run": run_dir.to_string_lossy(),
        "hours": hours,
        "warmup_minutes": warmup_minutes,
        "window_minutes": window_minutes,
        "frames_sent": frames,
        "poses": poses,
        "frames_without_pose": frames.saturating_sub(poses),
        "stages": stages,
        "worst_rss_growth_pct": worst_growth,
        "worst_rss_trend_pct": worst_trend,
        "worst_own_growth_pct": worst_own_growth,
        "worst_own_trend_pct": worst_own_trend,
        "end_to_end_ms_over_time": over_time,
        "end_to_end_drift": drift,
        "end_to_end_p50_slope_ms_per_hour": slope(&p50_points),
        "end_to_end_p99_slope_ms_per_hour": slope(&p99_points),
        "recording": {
            "files": files.len(),
            "largest_file_mb": largest as f64 / 1e6,
            "mb_by_stage": rrd_bytes.iter().map(|(k, v)| (k.clone(), json!(*v as f64 / 1e6))).collect::<serde_json::Map<_, _>>(),
            "total_mb": total_rrd as f64 / 1e6,
            "mb_per_hour": if hours > 0.0 { total_rrd as f64 / 1e6 / hours } else { 0.0 },
        },
    }))
}

pub fn run(options: &SoakOptions) -> Result<Value> {
    if !(options.hours.is_finite() && options.hours > 0.0) {
        bail!("--hours must be > 0");
    }
    if !(options.rate_hz.is_finite() && options.rate_hz > 0.0) {
        bail!("--rate must be > 0");
    }
    if !(options.warmup_minutes >= 0.0 && options.window_minutes > 0.0) {
        bail!("--warmup-minutes >= 0 and --window-minutes > 0");
    }
    if !matches!(options.detect_mode.as_str(), "full" | "tracked") {
        bail!(
            "--detect-mode: full or tracked, not `{}`",
            options.detect_mode
        );
    }
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("cannot create {}", options.out.display()))?;
    let (w, h) = options.resolution;
    let (scenario, camera, play_length) = crate::harness::bench_session(&options.out, w, h)?;
    let frames = (options.hours * 3600.0 * options.rate_hz).ceil() as u64;
    let plays = u32::try_from(frames.div_ceil(play_length)).context("--hours: too many plays")?;
    let name = format!("soak-{w}x{h}-{}hz", options.rate_hz).replace('.', "_");
    let config = crate::bench::pipeline_for(
        &options.pipelines,
        &scenario,
        &camera,
        options.rate_hz,
        plays,
        &options.detect_mode,
        false,
        &options.out,
        &name,
    )?;
    // The recording as a plant session keeps it: the image rate and segments at their defaults.
    let text = std::fs::read_to_string(&config)?;
    let mut table: toml::Table = toml::from_str(&text)?;
    if let Some(params) = table
        .get_mut("stages")
        .and_then(|s| s.get_mut("capture"))
        .and_then(|c| c.get_mut("params"))
        .and_then(toml::Value::as_table_mut)
    {
        params.remove("log_every_n");
        params.remove("log_image_max_hz");
    }
    if let Some(run) = table.get_mut("run").and_then(toml::Value::as_table_mut) {
        run.remove("segment_minutes");
        if let Some(minutes) = options.segment_minutes {
            run.insert("segment_minutes".into(), toml::Value::Float(minutes));
        }
    }
    std::fs::write(&config, toml::to_string(&table)?)?;
    let run_id = format!("{name}-{}", std::process::id());
    let run_dir = options.out.join(&run_id);
    eprintln!(
        "sgloc soak: {} h at {} frames/s, {w}x{h}: {plays} plays of {play_length} frames; run {}",
        options.hours,
        options.rate_hz,
        run_dir.display()
    );
    let stage_log = options.out.join(format!("{run_id}.stages.log"));
    let launcher = {
        let config = config.clone();
        let run_id = run_id.clone();
        std::thread::spawn(move || {
            launcher::run(RunOptions {
                config_path: config,
                run_id: Some(run_id),
                viewer: None,
                progress: false,
                report: false,
                stage_log: Some(stage_log),
            })
        })
    };
    // A line a minute while it runs: where the session is and how it is doing.
    let started = std::time::Instant::now();
    let mut next_line = started + std::time::Duration::from_secs(60);
    while !launcher.is_finished() {
        std::thread::sleep(std::time::Duration::from_secs(1));
        if std::time::Instant::now() < next_line {
            continue;
        }
        next_line += std::time::Duration::from_secs(60);
        if let Ok(vitals) = read_vitals(&run_dir) {
            let last = |stage: &str| vitals.get(stage).and_then(|v| v.last());
            let rss: Vec<String> = vitals
                .iter()
                .filter_map(|(s, v)| v.last().map(|x| format!("{s} {:.0}", x.memory.rss_mb)))
                .collect();
            eprintln!(
                "sgloc soak: {:.0} min, frames {}, end to end p99 {:.2} ms, RSS MB: {}",
                started.elapsed().as_secs_f64() / 60.0,
                last("capture")
                    .and_then(|v| v.sent.get(FRAMES))
                    .copied()
                    .unwrap_or(0),
                last("fuse")
                    .and_then(|v| v.since_capture_ms.get(POSE))
                    .map_or(f64::NAN, |w| w.p99),
                rss.join(", ")
            );
        }
    }
    let end = launcher
        .join()
        .map_err(|_| anyhow::anyhow!("the launcher thread panicked"))??;
    let mut report = report(&run_dir, options.warmup_minutes, options.window_minutes)?;
    report["end"] = json!(format!("{end:?}"));
    report["rate_hz"] = json!(options.rate_hz);
    report["resolution"] = json!(format!("{w}x{h}"));
    report["detect_mode"] = json!(options.detect_mode);
    report["shm_files_left"] = json!(std::fs::read_dir("/dev/shm")
        .map(|d| d
            .flatten()
            .filter(|e| e
                .file_name()
                .to_string_lossy()
                .starts_with(&format!("sgloc_{run_id}_")))
            .count())
        .unwrap_or(0));
    if let Some(path) = &options.json {
        std::fs::write(path, serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if end != RunEnd::Completed && end != RunEnd::Interrupted {
        bail!(
            "the soak run ended with {end:?}; report: {}",
            serde_json::to_string(&report)?
        );
    }
    Ok(report)
}

/// The report as a table for the terminal.
pub fn table(report: &Value) -> String {
    let n = |v: &Value, d: usize| v.as_f64().map_or("-".to_owned(), |x| format!("{x:.d$}"));
    let mut out = format!(
        "soak: {} h, {} at {} frames/s ({}), {} frames, {} without a pose, run {}\n",
        n(&report["hours"], 2),
        report["resolution"].as_str().unwrap_or("?"),
        report["rate_hz"],
        report["end"].as_str().unwrap_or("?"),
        report["frames_sent"],
        report["frames_without_pose"],
        report["run"].as_str().unwrap_or("?"),
    );
    out.push_str(&format!(
        "stage        RSS MB at {} min -> max (growth %)  first -> last window median (trend %)   own MB first -> last window (trend %)   shared MB -> max   open files -> max   threads   restarts\n",
        report["warmup_minutes"]
    ));
    for (stage, s) in report["stages"].as_object().into_iter().flatten() {
        out.push_str(&format!(
            "{stage:<12} {:>7} -> {:>7} ({:>5})  {:>7} -> {:>7} ({:>5})        {:>7} -> {:>7} ({:>5})        {:>6} -> {:>6}      {:>4} -> {:>4}        {:>3}       {}\n",
            n(&s["rss_mb"]["at_warmup"], 1),
            n(&s["rss_mb"]["max"], 1),
            n(&s["rss_mb"]["max_growth_pct"], 2),
            n(&s["rss_mb"]["first_window_median"], 1),
            n(&s["rss_mb"]["last_window_median"], 1),
            n(&s["rss_mb"]["trend_pct"], 2),
            n(&s["own_mb"]["first_window_median"], 1),
            n(&s["own_mb"]["last_window_median"], 1),
            n(&s["own_mb"]["trend_pct"], 2),
            n(&s["shared_mb"]["at_warmup"], 1),
            n(&s["shared_mb"]["max"], 1),
            n(&s["open_files"]["at_warmup"], 0),
            n(&s["open_files"]["max"], 0),
            n(&s["threads"]["max"], 0),
            s["restarts"],
        ));
    }
    out.push_str("end to end (capture -> RobotPose), per window: from minute, p50 ms, p99 ms (median interval / worst interval)\n");
    for w in report["end_to_end_ms_over_time"]
        .as_array()
        .into_iter()
        .flatten()
    {
        out.push_str(&format!(
            "  {:>6}  {:>6}  {:>6} / {:>6}\n",
            n(&w["from_minute"], 1),
            n(&w["p50_ms"], 2),
            n(&w["p99_ms_median_interval"], 2),
            n(&w["p99_ms_worst_interval"], 2)
        ));
    }
    out.push_str(&format!(
        "drift first -> last window: p50 {} %, p99 {} %; slope p50 {} ms/h, p99 {} ms/h\n",
        n(&report["end_to_end_drift"]["p50_pct"], 1),
        n(&report["end_to_end_drift"]["p99_pct"], 1),
        n(&report["end_to_end_p50_slope_ms_per_hour"], 3),
        n(&report["end_to_end_p99_slope_ms_per_hour"], 3),
    ));
    out.push_str(&format!(
        "memory, worst stage: RSS growth {} %, trend {} %; own (RSS less shared memory) growth {} %, trend {} %\n",
        n(&report["worst_rss_growth_pct"], 2),
        n(&report["worst_rss_trend_pct"], 2),
        n(&report["worst_own_growth_pct"], 2),
        n(&report["worst_own_trend_pct"], 2),
    ));
    let r = &report["recording"];
    out.push_str(&format!(
        "recording: {} files, {} MB ({} MB per hour), largest file {} MB\n",
        r["files"],
        n(&r["total_mb"], 0),
        n(&r["mb_per_hour"], 0),
        n(&r["largest_file_mb"], 0)
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slope_and_median() {
        assert_eq!(slope(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)]), Some(2.0));
        assert_eq!(slope(&[(0.0, 1.0), (1.0, 3.0)]), None);
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut []), None);
    }
}
