//! What a stage measures of itself, kept by the stage loop and written to
//! `<run>/stats/<stage>.<attempt>.json` when the stage stops (`sgloc bench` reads it):
//!
//! * `process`: each handler call (`on_input` per sample, a source's `produce` per frame sent),
//! * `hops`: per input, publish to this process's wake-up, for samples published while it
//!   waited (a sample that queued behind a busy handler measures the handler, not the hop),
//! * `since_capture`: per output, capture time to publish (the capture clock is REALTIME),
//! * `custom`: what a stage times of its own work (the extrinsics solve, each claw estimate),
//! * counts, frame bytes received and those not read in place from shared memory, and the
//!   process's resident memory.
//!
//! Records keep their frame's sequence so runs can be joined frame by frame; each series keeps
//! at most `MAX_RECORDS` (about 9 hours at 30 frames/s) and counts what it left out.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const MAX_RECORDS: usize = 1 << 20;

/// (sequence, nanoseconds) records of one measured quantity.
#[derive(Debug, Default, Clone, Serialize, Deserialize)]
pub struct Series {
    pub records: Vec<(u64, u64)>,
    pub left_out: u64,
}

impl Series {
    pub fn push(&mut self, sequence: u64, ns: u64) {
        if self.records.len() < MAX_RECORDS {
            self.records.push((sequence, ns));
        } else {
            self.left_out += 1;
        }
    }
}

#[derive(Debug, Default, Serialize, Deserialize)]
pub struct StageStats {
    pub stage: String,
    pub attempt: u32,
    pub pid: u32,
    pub process: Series,
    pub hops: BTreeMap<String, Series>,
    pub since_capture: BTreeMap<String, Series>,
    /// What the stage measures of its own work (`Context::measure`), ns.
    pub custom: BTreeMap<String, Series>,
    pub received: BTreeMap<String, u64>,
    pub sent: BTreeMap<String, u64>,
    /// Realtime (ns since the Unix epoch) of the first and the last sample sent.
    pub first_sent_ns: Option<u64>,
    pub last_sent_ns: Option<u64>,
    pub skipped: u64,
    pub frame_bytes_received: u64,
    pub frame_bytes_copied: u64,
    pub memory: Memory,
}

/// From `/proc/self/status`, MB. Resident memory counts the shared-memory pages this process
/// touched; `anon_mb` is its private memory alone.
#[derive(Debug, Default, Clone, Copy, Serialize, Deserialize)]
pub struct Memory {
    pub rss_mb: f64,
    pub peak_rss_mb: f64,
    pub anon_mb: f64,
    pub shared_mb: f64,
}

impl Memory {
    pub fn of_this_process() -> Self {
        Self::parse(&std::fs::read_to_string("/proc/self/status").unwrap_or_default())
    }

    pub fn parse(status: &str) -> Self {
        let kb = |key: &str| -> f64 {
            status
                .lines()
                .find_map(|l| l.strip_prefix(key)?.trim().strip_suffix("kB")?.trim().parse::<f64>().ok())
                .unwrap_or(0.0)
        };
        Self {
            rss_mb: kb("VmRSS:") / 1024.0,
            peak_rss_mb: kb("VmHWM:") / 1024.0,
            anon_mb: kb("RssAnon:") / 1024.0,
            shared_mb: kb("RssShmem:") / 1024.0,
        }
    }
}

impl StageStats {
    pub fn new(stage: &str, attempt: u32) -> Self {
        Self { stage: stage.into(), attempt, pid: std::process::id(), ..Default::default() }
    }

    /// A sample the stage loop took from input `port`, woken at `woke` after waiting since
    /// `idle_since` (both `sgloc_msgs::monotonic_ns`).
    pub fn count_received(&mut self, port: &str, sample: &crate::ports::Received<'_>, idle_since: u64, woke: u64) {
        *self.received.entry(port.to_owned()).or_default() += 1;
        if sample.published_ns >= idle_since && sample.published_ns <= woke {
            self.hops.entry(port.to_owned()).or_default().push(sample.sequence, woke - sample.published_ns);
        }
        self.frame_bytes_received += sample.frame_bytes() as u64;
        self.frame_bytes_copied += sample.frame_bytes_copied() as u64;
    }

    pub fn path(run_dir: &Path, stage: &str, attempt: u32) -> PathBuf {
        run_dir.join("stats").join(format!("{stage}.{attempt}.json"))
    }

    /// Writes the file (taking the memory reading now); a failure is reported, not fatal.
    pub fn write(&mut self, run_dir: &Path) -> anyhow::Result<PathBuf> {
        self.memory = Memory::of_this_process();
        let path = Self::path(run_dir, &self.stage, self.attempt);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec(self)?)?;
        std::fs::rename(&tmp, &path)?;
        Ok(path)
    }
}

/// Nanoseconds since the Unix epoch (the clock of `capture_time_ns`).
pub fn realtime_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_is_read_from_proc_status() {
        let m = Memory::parse("Name:\tx\nVmHWM:\t  20480 kB\nVmRSS:\t   10240 kB\nRssAnon:\t    2048 kB\nRssShmem:\t 4096 kB\n");
        assert_eq!((m.rss_mb, m.peak_rss_mb, m.anon_mb, m.shared_mb), (10.0, 20.0, 2.0, 4.0));
        assert!(Memory::of_this_process().rss_mb > 0.0);
    }

    #[test]
    fn series_are_bounded() {
        let mut s = Series::default();
        for i in 0..(MAX_RECORDS as u64 + 3) {
            s.push(i, i);
        }
        assert_eq!((s.records.len(), s.left_out), (MAX_RECORDS, 3));
    }

    #[test]
    fn stats_are_written_where_bench_reads_them() {
        let dir = std::env::temp_dir().join(format!("sgloc-stats-{}", std::process::id()));
        let mut stats = StageStats::new("detect", 1);
        stats.process.push(7, 1_500);
        let path = stats.write(&dir).unwrap();
        assert_eq!(path, dir.join("stats/detect.1.json"));
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        assert_eq!(v["process"]["records"][0], serde_json::json!([7, 1500]));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
