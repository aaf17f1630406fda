//! Does a stage's recording grow its memory each time it moves on to a new segment file?
//! Logs at 30 frames/s what the snap stage logs per frame (a scalar, four points, a text line),
//! batched as the stages batch (`record_flush_ms` 1000), moves to a new file every `FRAMES`
//! frames (as `run.segment_minutes` does, only sooner) and prints the resident and anonymous
//! memory after each move. The soak's small stages grew by ~0.5 MB over their first segments.
//!
//! Run: `cargo run --release -p sgloc-runtime --example segment_memory -- FRAMES SEGMENTS DIR`
//! (e.g. `300 60 /tmp/segments`: 60 segments of 10 s; the old files are removed as it goes).

use std::path::PathBuf;
use std::time::{Duration, Instant};

fn memory_mb() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kb = |key: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (kb("VmRSS:") / 1024.0, kb("RssAnon:") / 1024.0)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [frames, segments, dir] = args.as_slice() else {
        anyhow::bail!("usage: segment_memory FRAMES SEGMENTS DIR");
    };
    let (frames, segments): (u64, u32) = (frames.parse()?, segments.parse()?);
    let dir = PathBuf::from(dir);
    // As every stage does (`memory`).
    sgloc_runtime::memory::keep_freed_memory();
    std::fs::create_dir_all(&dir)?;
    let path =
        |segment: u32| sgloc_runtime::recording::segment_path(&dir, "segment_memory", 0, segment);
    let rec = rerun::RecordingStreamBuilder::new("segment_memory")
        .batcher_config(rerun::log::ChunkBatcherConfig {
            flush_tick: Duration::from_millis(1000),
            ..rerun::log::ChunkBatcherConfig::DEFAULT
        })
        .set_sinks((sgloc_runtime::recording::open_segment(&path(0))?,))?;
    let period = Duration::from_secs_f64(1.0 / 30.0);
    let mut frame = 0u64;
    println!("segment frames rss_mb anon_mb");
    for segment in 1..=segments {
        for _ in 0..frames {
            let started = Instant::now();
            rec.set_time_sequence("frame", frame as i64);
            rec.log(
                "snap/error_mm",
                &rerun::Scalars::single(frame as f64 * 1e-3),
            )?;
            rec.log(
                "snap/claws",
                &rerun::Points3D::new([
                    (1.0, 2.0, 0.0),
                    (4.0, 5.0, 0.0),
                    (7.0, 8.0, 0.0),
                    (1.0, 1.0, 0.0),
                ]),
            )?;
            rec.log(
                "logs/snap",
                &rerun::TextLog::new(format!("frame {frame}: 4 claws snapped")),
            )?;
            frame += 1;
            std::thread::sleep(period.saturating_sub(started.elapsed()));
        }
        rec.set_sink(Box::new(sgloc_runtime::recording::open_segment(&path(
            segment,
        ))?));
        let _ = std::fs::remove_file(path(segment - 1));
        let (rss, anon) = memory_mb();
        println!("{segment} {frame} {rss:.2} {anon:.2}");
    }
    Ok(())
}
