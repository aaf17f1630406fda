//! `sgloc bench` through the real pipeline, in its shortest form: one small frame size, one
//! rate, one play of the bench session. It checks the report's contract and what the figures
//! must satisfy whatever the machine: every frame reached `RobotPose`, no frame byte was copied
//! between processes, the frame pool is sized to its readers, every stage measured itself.
//! The figures themselves are for `sgloc bench` at its defaults (docs/results.md).

mod common;

use serde_json::Value;
use std::path::{Path, PathBuf};

/// `sgloc bench` with `args` in a directory of its own (`name`); its table and its report.
fn bench(name: &str, args: &[&str]) -> (String, Value, PathBuf) {
    let dir = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let args: Vec<&str> = std::iter::once("bench")
        .chain(args.iter().copied())
        .collect();
    let (stdout, report) = common::sgloc_report(&args, &dir);
    (stdout, report, dir)
}

#[test]
fn bench_streams_frames_through_every_stage_without_copying_them() {
    let python = std::env::var("SGLOC_REF_PYTHON")
        .unwrap_or_else(|_| "/var/tmp/sgloc-venv-ref/bin/python".into());
    assert!(
        Path::new(&python).is_file(),
        "{python} missing: run .ci/setup (a venv with reference/requirements.txt)"
    );
    let (stdout, report, dir) = bench(
        "sgloc-bench",
        &[
            "--resolutions",
            "1280x720",
            "--rates",
            "20",
            "--seconds",
            "2",
            "--python",
            &python,
        ],
    );
    assert!(
        stdout.contains("1280x720") && stdout.contains("end to end"),
        "{stdout}"
    );
    assert!(report["machine"]["cpus"].as_u64().unwrap() >= 1);
    assert!(report["machine"]["cpu_model"].is_string());
    assert_eq!(report["detect_mode"], "tracked");
    let r = &report["resolutions"]["1280x720"];
    // One play of the round trip at video rate: install (2 frames) and 2 cycles of 126 frames.
    let frames = r["frames"].as_u64().unwrap();
    assert_eq!(frames, 254, "{r}");
    assert_eq!(r["dropped"], 0, "{r}");
    // The first frame's whole-frame scan (at full resolution when the reduced one misses a
    // marker: at 1280x720 it does) and OpenCV's first use outlast a frame period or two while
    // the other test shares the cores: the frames skipped meanwhile are within the start, are
    // counted, and `max_fps_no_drop`, which counts the start, says so. (How many is a figure of
    // the bench, not a bound of this test.)
    let at_start = r["dropped_at_start"].as_u64().unwrap();
    assert!(at_start < r["warmup_frames"].as_u64().unwrap(), "{r}");
    assert_eq!(r["warmup_frames"], 20, "{r}");
    assert_eq!(
        r["max_fps_no_drop"],
        if at_start == 0 { 20.0 } else { 0.0 },
        "{r}"
    );
    assert_eq!(r["max_fps_sustained_after_start"], 20.0, "{r}");
    // The detect stage's own measure of detection alone, within its handler's time.
    let detection = &r["measures_ms"]["detect.detection"];
    assert!(
        detection["p50"].as_f64().unwrap() > 0.0,
        "{}",
        r["measures_ms"]
    );
    assert!(
        detection["p50"].as_f64() <= r["stages_ms"]["detect"]["p50"].as_f64(),
        "{r}"
    );
    let stages = ["capture", "robot", "detect", "extrinsics", "snap", "fuse"];
    for stage in stages {
        let q = &r["stages_ms"][stage];
        let (p50, p99) = (q["p50"].as_f64().unwrap(), q["p99"].as_f64().unwrap());
        assert!(p50 >= 0.0 && p99 >= p50, "{stage}: {q}");
        assert!(
            r["rss_mb"][stage].as_f64().unwrap() > 1.0,
            "{stage}: {}",
            r["rss_mb"]
        );
    }
    assert!(
        r["stages_ms"].get("score").is_none(),
        "the bench runs no scoring: {}",
        r["stages_ms"]
    );
    for key in ["after_detect_ms", "hop_us", "end_to_end_ms"] {
        let q = &r[key];
        assert!(
            q["p50"].as_f64().unwrap() > 0.0
                && q["p99"].as_f64().unwrap() >= q["p50"].as_f64().unwrap(),
            "{key}: {q}"
        );
    }
    // The whole chain takes longer than detection alone, and detection is in it.
    assert!(r["end_to_end_ms"]["p50"].as_f64() > r["stages_ms"]["detect"]["p50"].as_f64());
    // Zero copy: the frame reader (detect; the controller reads none) reads every frame in place.
    assert_eq!(
        r["frame_bytes_received"].as_u64().unwrap(),
        (frames - at_start) * 1280 * 720,
        "{r}"
    );
    assert_eq!(r["frame_bytes_copied_between_processes"], 0, "{r}");
    // Every frame handled but the one the start may skip, and that one counted.
    let skipped: u64 = r["frames_skipped"]
        .as_object()
        .unwrap()
        .values()
        .map(|n| n.as_u64().unwrap())
        .sum();
    assert_eq!(skipped, at_start, "{}", r["frames_skipped"]);
    assert!(
        at_start > 0 || stdout.contains("no stage skipped a frame"),
        "{stdout}"
    );
    // The frame pool: (1 reader + 1 spare) x (3 buffered + 1 held) + 1 loaned = 9 frames.
    let shm = r["shm_mb"].as_f64().unwrap();
    let frame_mb = 1280.0 * 720.0 / 1048576.0;
    assert!(
        shm > 9.0 * frame_mb && shm < 9.0 * frame_mb + 8.0,
        "shared memory {shm} MB"
    );
    assert!(
        report["python_reference_ms_per_frame"]["1280x720"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    assert!(report["speedup_vs_python"]["1280x720"].as_f64().unwrap() > 0.0);
    assert!(
        report["machine"]["wakeup_floor_us"]["p50"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    // The frame path alone, and the sheet witness's core timed on 16 of the session's frames.
    assert_eq!(report["sheet_beside_chain"], false);
    let sheet = &r["sheet"];
    assert_eq!(sheet["frames"], 16, "{sheet}");
    let states: u64 = sheet["states"]
        .as_object()
        .unwrap()
        .values()
        .map(|n| n.as_u64().unwrap())
        .sum();
    assert_eq!(states, 16, "{sheet}");
    assert!(sheet["frame_ms"]["p50"].as_f64().unwrap() > 0.0, "{sheet}");
    for step in ["openings", "lattice", "cells", "search"] {
        assert!(
            sheet["steps_ms"][step]["p50"].is_number(),
            "{step}: {sheet}"
        );
    }
    assert!(
        stdout.contains("sheet witness (off the frame path)"),
        "{stdout}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A detect stage slower than the frames (full-frame search, 10 ms or more a frame, at 240
/// frames/s) skips to the newest frame: the bench reports the frames it skipped and counts them
/// as dropped, so the rate does not pass.
#[test]
fn frames_the_detect_stage_skipped_count_as_dropped() {
    let (stdout, report, dir) = bench(
        "sgloc-bench-behind",
        &[
            "--resolutions",
            "1280x720",
            "--rates",
            "240",
            "--seconds",
            "1.5",
            "--detect-mode",
            "full",
        ],
    );
    let r = &report["resolutions"]["1280x720"];
    let detected = r["measures_ms"]["detect.detection"]["count"]
        .as_u64()
        .unwrap();
    let frames = r["frames"].as_u64().unwrap();
    assert!(
        detected < frames,
        "the detect stage kept up at 240 frames/s? {r}"
    );
    let skipped = r["frames_skipped"]["detect.frames"].as_u64().unwrap_or(0);
    assert!(skipped > 0 && skipped < frames, "{}", r["frames_skipped"]);
    assert!(
        stdout.contains("frames skipped by detect.frames"),
        "{stdout}"
    );
    assert!(
        r["dropped"].as_u64().unwrap() + r["dropped_at_start"].as_u64().unwrap() > 0,
        "{r}"
    );
    assert_eq!(r["max_fps_no_drop"], 0.0, "{r}");
    let _ = std::fs::remove_dir_all(&dir);
}
