//! What a stage measures of itself, kept by the stage loop and written to
//! `<run>/stats/<stage>.<attempt>.json` when the stage stops (`sgloc bench` reads it):
//!
//! * `process`: each handler call (`on_input` per sample, a source's `produce` per frame sent),
//! * `hops`: per input, publish to this process's wake-up, for samples published while it
//!   waited (a sample that queued behind a busy handler measures the handler, not the hop),
//! * `since_capture`: per output, capture time to publish (the capture clock is REALTIME),
//! * `custom`: what a stage times of its own work (the extrinsics solve, each claw estimate),
//! * `age`: per newest-only input (frames), capture to the start of the frame's handling,
//! * `frames_skipped`: per newest-only input, the frames of its stream the stage did not
//!   handle because it was busy (passed over for a newer one, or overwritten in its queue),
//! * counts, frame bytes received and those not read in place from shared memory, and the
//!   process's resident memory.
//!
//! Records keep their frame's sequence so runs can be joined frame by frame; each series keeps
//! the most recent `MAX_RECORDS` (18 minutes at 30 frames/s) in memory laid out at its first
//! record, and counts the older ones it let go, so an hours-long session's stage does not grow.
//!
//! Every `VITALS_EVERY` the stage loop also appends one line of `Vitals` (memory, open files,
//! threads, counts, the latencies of the last interval) to `<run>/stats/<stage>.<attempt>.vitals.jsonl`
//! and logs it to the recording: a long session's health over time (`sgloc soak` reads it).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const MAX_RECORDS: usize = 1 << 15;
/// Values a series keeps for the current vitals interval (beyond: counted, not kept).
const WINDOW: usize = 4096;

/// (sequence, nanoseconds) records of one measured quantity.
#[derive(Debug, Default, Clone, Serialize, Deserialize)]
pub struct Series {
    /// Oldest first (in memory, a ring once full; `in_order` before reading).
    pub records: Vec<(u64, u64)>,
    /// Older records let go to keep `MAX_RECORDS`.
    pub left_out: u64,
    /// Where the ring writes next once full.
    #[serde(skip)]
    next: usize,
    /// Values since the last `Vitals`.
    #[serde(skip)]
    window: Vec<u64>,
    #[serde(skip)]
    window_count: u64,
}

impl Series {
    pub fn push(&mut self, sequence: u64, ns: u64) {
        if self.records.capacity() == 0 {
            self.lay_out();
        }
        if self.records.len() < MAX_RECORDS {
            self.records.push((sequence, ns));
        } else {
            self.records[self.next] = (sequence, ns);
            self.next = (self.next + 1) % MAX_RECORDS;
            self.left_out += 1;
        }
        if self.window.len() < WINDOW {
            self.window.push(ns);
        }
        self.window_count += 1;
    }

    /// All the memory the series will use, taken and touched now: its resident size does not
    /// creep up over the first minutes of a session (which a soak would read as a leak).
    fn lay_out(&mut self) {
        self.records.reserve_exact(MAX_RECORDS);
        self.window.reserve_exact(WINDOW);
        let page = 4096 / std::mem::size_of::<(u64, u64)>();
        for slot in self.records.spare_capacity_mut().iter_mut().step_by(page) {
            slot.write((0, 0));
        }
        for slot in self.window.spare_capacity_mut().iter_mut().step_by(page) {
            slot.write(0);
        }
    }

    /// Puts the records oldest first (the ring's start at index 0).
    pub fn in_order(&mut self) {
        self.records.rotate_left(self.next);
        self.next = 0;
    }

    /// The values since the last call, summed up, and the window emptied.
    pub fn take_window(&mut self, scale: f64) -> Option<Window> {
        if self.window_count == 0 {
            return None;
        }
        self.window.sort_unstable();
        let v = &self.window;
        let at = |q: f64| nearest_rank(v, q).map_or(0.0, |x| x as f64 * scale);
        let w = Window {
            count: self.window_count,
            p50: at(0.5),
            p99: at(0.99),
            max: at(1.0),
        };
        self.window.clear();
        self.window_count = 0;
        Some(w)
    }
}

/// One interval's values of a series: count, and p50 / p99 / max of those kept.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Window {
    pub count: u64,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

/// How often a stage writes its `Vitals`.
pub const VITALS_EVERY: std::time::Duration = std::time::Duration::from_secs(10);

/// A stage's health at one moment, and its latencies over the interval before it (ms).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Vitals {
    pub realtime_ns: u64,
    pub uptime_s: f64,
    pub memory: Memory,
    pub open_files: u64,
    pub threads: u64,
    pub received: BTreeMap<String, u64>,
    pub sent: BTreeMap<String, u64>,
    pub skipped: u64,
    #[serde(default)]
    pub frames_skipped: BTreeMap<String, u64>,
    pub process_ms: Option<Window>,
    pub since_capture_ms: BTreeMap<String, Window>,
    pub custom_ms: BTreeMap<String, Window>,
    #[serde(default)]
    pub age_ms: BTreeMap<String, Window>,
}

impl Vitals {
    pub fn path(run_dir: &Path, stage: &str, attempt: u32) -> PathBuf {
        run_dir
            .join("stats")
            .join(format!("{stage}.{attempt}.vitals.jsonl"))
    }
}

/// Open file descriptors and threads of this process.
fn open_files_and_threads() -> (u64, u64) {
    let fds = std::fs::read_dir("/proc/self/fd")
        .map(|d| d.count() as u64)
        .unwrap_or(0);
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let threads = status
        .lines()
        .find_map(|l| l.strip_prefix("Threads:")?.trim().parse().ok())
        .unwrap_or(0);
    // read_dir's own descriptor is among those it listed.
    (fds.saturating_sub(1), threads)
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
    /// Per newest-only input: capture to the start of the frame's handling, ns.
    #[serde(default)]
    pub age: BTreeMap<String, Series>,
    /// Per input: samples handled (end of stream and bad samples not counted).
    pub received: BTreeMap<String, u64>,
    pub sent: BTreeMap<String, u64>,
    /// Realtime (ns since the Unix epoch) of the first and the last sample sent.
    pub first_sent_ns: Option<u64>,
    pub last_sent_ns: Option<u64>,
    /// Bad samples and handler calls that failed.
    pub skipped: u64,
    /// Per newest-only input: frames of its stream not handled because the stage was busy.
    #[serde(default)]
    pub frames_skipped: BTreeMap<String, u64>,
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
                .find_map(|l| {
                    l.strip_prefix(key)?
                        .trim()
                        .strip_suffix("kB")?
                        .trim()
                        .parse::<f64>()
                        .ok()
                })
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
        Self {
            stage: stage.into(),
            attempt,
            pid: std::process::id(),
            ..Default::default()
        }
    }

    /// A sample the stage loop took from input `port`, woken at `woke` after waiting since
    /// `idle_since` (both `sgloc_msgs::monotonic_ns`).
    pub fn count_received(
        &mut self,
        port: &str,
        sample: &crate::ports::Received<'_>,
        idle_since: u64,
        woke: u64,
    ) {
        *self.received.entry(port.to_owned()).or_default() += 1;
        if sample.published_ns >= idle_since && sample.published_ns <= woke {
            self.hops
                .entry(port.to_owned())
                .or_default()
                .push(sample.sequence, woke - sample.published_ns);
        }
        self.frame_bytes_received += sample.frame_bytes() as u64;
        self.frame_bytes_copied += sample.frame_bytes_copied() as u64;
    }

    /// Frame `sequence` of input `port` was `ns` old when its handling started (the port's
    /// name is copied once, not per frame).
    pub fn push_age(&mut self, port: &str, sequence: u64, ns: u64) {
        match self.age.get_mut(port) {
            Some(series) => series.push(sequence, ns),
            None => self
                .age
                .entry(port.to_owned())
                .or_default()
                .push(sequence, ns),
        }
    }

    pub fn path(run_dir: &Path, stage: &str, attempt: u32) -> PathBuf {
        run_dir
            .join("stats")
            .join(format!("{stage}.{attempt}.json"))
    }

    fn all_series(&mut self) -> impl Iterator<Item = &mut Series> {
        std::iter::once(&mut self.process)
            .chain(self.hops.values_mut())
            .chain(self.since_capture.values_mut())
            .chain(self.custom.values_mut())
            .chain(self.age.values_mut())
    }

    /// The stage's vitals now, over the interval since the last call.
    pub fn vitals(&mut self, uptime: std::time::Duration) -> Vitals {
        let (open_files, threads) = open_files_and_threads();
        let windows = |m: &mut BTreeMap<String, Series>| -> BTreeMap<String, Window> {
            m.iter_mut()
                .filter_map(|(k, s)| Some((k.clone(), s.take_window(1e-6)?)))
                .collect()
        };
        // Hops are not summed up per interval; their windows are emptied all the same.
        for s in self.hops.values_mut() {
            s.take_window(1.0);
        }
        Vitals {
            realtime_ns: realtime_ns(),
            uptime_s: uptime.as_secs_f64(),
            memory: Memory::of_this_process(),
            open_files,
            threads,
            received: self.received.clone(),
            sent: self.sent.clone(),
            skipped: self.skipped,
            frames_skipped: self.frames_skipped.clone(),
            process_ms: self.process.take_window(1e-6),
            since_capture_ms: windows(&mut self.since_capture),
            custom_ms: windows(&mut self.custom),
            age_ms: windows(&mut self.age),
        }
    }

    /// Every stage's measurements of a run, as `write` left them (restarts merged into their
    /// stage, one entry per attempt).
    pub fn read_run(run_dir: &Path) -> anyhow::Result<BTreeMap<String, Vec<StageStats>>> {
        use anyhow::Context as _;
        let dir = run_dir.join("stats");
        let mut out: BTreeMap<String, Vec<StageStats>> = BTreeMap::new();
        for entry in std::fs::read_dir(&dir)
            .with_context(|| format!("no measurements in {}", dir.display()))?
        {
            let path = entry?.path();
            if path.extension().is_some_and(|e| e == "json") {
                let s: StageStats = serde_json::from_slice(&std::fs::read(&path)?)
                    .with_context(|| format!("{}", path.display()))?;
                out.entry(s.stage.clone()).or_default().push(s);
            }
        }
        Ok(out)
    }

    /// Writes the file (taking the memory reading now); a failure is reported, not fatal.
    pub fn write(&mut self, run_dir: &Path) -> anyhow::Result<PathBuf> {
        self.memory = Memory::of_this_process();
        for series in self.all_series() {
            series.in_order();
        }
        let path = Self::path(run_dir, &self.stage, self.attempt);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        crate::write_atomic(&path, &serde_json::to_vec(self)?)?;
        Ok(path)
    }
}

/// Nanoseconds since the Unix epoch (the clock of `capture_time_ns`).
pub fn realtime_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// When a sample was published, on the REALTIME clock: its publisher's CLOCK_MONOTONIC stamp
/// (`SampleStamp::published_ns`) moved by this moment's difference of the two clocks. A reader
/// that was kept off the CPU handles a sample late; its arrival measured when handled would
/// take that delay for the sender's (a controller's clock offset estimated from arrivals would
/// be off by it). A stamp that is missing or ahead of now (a sender that does not set it) gives
/// the time it is handled.
pub fn published_realtime_ns(published_monotonic_ns: u64) -> u64 {
    let (real, monotonic) = (realtime_ns(), sgloc_msgs::monotonic_ns());
    if published_monotonic_ns == 0 || published_monotonic_ns > monotonic {
        return real;
    }
    real.saturating_sub(monotonic - published_monotonic_ns)
}

/// The nearest-rank quantile `q` (0..=1) of `sorted` (ascending); `None` when it is empty.
/// The one definition every report and summary uses.
pub fn nearest_rank<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len().max(1)) - 1;
    sorted.get(rank).copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_is_read_from_proc_status() {
        let m = Memory::parse("Name:\tx\nVmHWM:\t  20480 kB\nVmRSS:\t   10240 kB\nRssAnon:\t    2048 kB\nRssShmem:\t 4096 kB\n");
        assert_eq!(
            (m.rss_mb, m.peak_rss_mb, m.anon_mb, m.shared_mb),
            (10.0, 20.0, 2.0, 4.0)
        );
        assert!(Memory::of_this_process().rss_mb > 0.0);
    }

    #[test]
    fn series_keep_the_most_recent_records_in_fixed_memory() {
        let mut s = Series::default();
        s.push(0, 0);
        let (capacity, at) = (s.records.capacity(), s.records.as_ptr());
        for i in 1..(MAX_RECORDS as u64 + 3) {
            s.push(i, i);
        }
        assert_eq!((s.records.len(), s.left_out), (MAX_RECORDS, 3));
        assert_eq!(
            (s.records.capacity(), s.records.as_ptr()),
            (capacity, at),
            "no reallocation"
        );
        s.in_order();
        assert_eq!(
            s.records.first(),
            Some(&(3, 3)),
            "the oldest kept comes first"
        );
        assert_eq!(
            s.records.last(),
            Some(&(MAX_RECORDS as u64 + 2, MAX_RECORDS as u64 + 2))
        );
        assert!(s.records.windows(2).all(|w| w[0].0 + 1 == w[1].0));
    }

    #[test]
    fn vitals_sum_up_the_interval_and_start_the_next() {
        let mut stats = StageStats::new("fuse", 0);
        for (i, ms) in [1.0, 2.0, 3.0, 100.0].iter().enumerate() {
            stats
                .since_capture
                .entry("sgloc/robot/pose".into())
                .or_default()
                .push(i as u64, (ms * 1e6) as u64);
        }
        let v = stats.vitals(std::time::Duration::from_secs(10));
        let w = v.since_capture_ms["sgloc/robot/pose"];
        assert_eq!((w.count, w.p50, w.max), (4, 2.0, 100.0));
        assert!(v.open_files >= 3 && v.threads >= 1 && v.memory.rss_mb > 0.0);
        assert!(v.process_ms.is_none(), "nothing processed");
        let next = stats.vitals(std::time::Duration::from_secs(20));
        assert!(
            next.since_capture_ms.is_empty(),
            "the interval starts empty"
        );
        assert_eq!(
            stats.since_capture["sgloc/robot/pose"].records.len(),
            4,
            "the records stay"
        );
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
