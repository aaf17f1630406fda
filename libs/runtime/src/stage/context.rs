//! What a stage's hooks can use (`Context`: its outputs, its recording, its logs) and the
//! housekeeping the loops do through it: the heartbeat, the recording's segments, the vitals,
//! resident shared memory and the restart state.

use crate::config::PipelineConfig;
use crate::handles::{FrameSender, Port, Sender};
use crate::ports::OutputPort;
use crate::stats::StageStats;
use anyhow::{anyhow, Result};
use serde::de::DeserializeOwned;
use sgloc_msgs::{FrameHeader, Message, MessageClock};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::{Duration, Instant};

/// Where a stage's recording starts: `<recordings>/<run>/<stage>.rrd`, and for the n-th restart
/// `<stage>.restart<n>.rrd`, so a crash never overwrites what was already recorded (later
/// segments: `recording::segment_path`).
pub fn recording_path(run_dir: &Path, stage: &str, attempt: u32) -> PathBuf {
    crate::recording::segment_path(run_dir, stage, attempt, 0)
}

/// What a stage keeps across its restarts, in `<run>/<stage>.state.json`: `Context::keep_state`
/// saves it when its key changes (what a restarted attempt needs, not the bookkeeping that
/// changes every frame beside it), `Context::resume_state` reads it back.
pub trait RestartState: serde::Serialize + DeserializeOwned {
    type Key: PartialEq + 'static;
    /// The part of the state whose change makes it worth saving again.
    fn key(&self) -> Self::Key;
}

/// Most skipped frames of one gap marked in the recording one by one (a stream that jumped).
const MAX_SKIPS_MARKED: usize = 256;

/// What a stage's hooks can use.
pub struct Context {
    pub stage: String,
    pub run_id: String,
    pub config: PipelineConfig,
    pub rec: rerun::RecordingStream,
    /// `<recordings>/<run>/`: where this run's files go (a stage may keep its resume state here).
    pub run_dir: PathBuf,
    /// 0 for the first start, n for the n-th restart.
    pub attempt: u32,
    /// One entry per declared output, `None` where an optional port is not connected (the
    /// stage sends through its `Outputs`, resolved from these). Shared so a WaitSet can watch
    /// the outputs' listeners while the stage sends.
    pub(super) outputs: Rc<[Option<Rc<dyn OutputPort>>]>,
    /// Sequence number and capture time of the last sample a source sent.
    pub last_sent: Option<(u64, u64)>,
    pub(super) log_entity: String,
    /// What the stage loop measures (see `stats`).
    pub(crate) stats: StageStats,
    /// The stage loop's proof of life for the launcher (see `heartbeat_path`).
    pub(super) heartbeat: Option<Heartbeat>,
    /// When the recording moves on to its next file (`run.segment_minutes`).
    pub(super) segments: Option<Segments>,
    /// Where and when the stage's `stats::Vitals` go.
    pub(super) vitals: Option<VitalsLog>,
    /// The run's shared memory this process has made resident (see `memory`), and when to
    /// look for newly mapped segments next.
    pub(super) populated: crate::memory::Populated,
    pub(super) populate_at: Instant,
    /// What this attempt was done with, for the next one (a filter stage's; see `resume`).
    pub(super) resume: Option<crate::resume::ResumeLog>,
    /// The `RestartState::key` of the state last saved or resumed (`keep_state`).
    pub(super) kept_key: Option<Box<dyn std::any::Any>>,
    /// Faults on cue (`SGLOC_FAULT_INJECT`; see `fault`).
    pub(super) faults: crate::fault::FaultPlan,
}

pub(super) struct VitalsLog {
    pub(super) file: std::fs::File,
    pub(super) started: Instant,
    pub(super) last: Instant,
}

/// The recording's current segment (see `recording`).
pub(super) struct Segments {
    pub(super) every: Duration,
    pub(super) started: Instant,
    pub(super) index: u32,
    /// The live viewer stream beside the file, reconnected with each new file.
    pub(super) viewer: Option<rerun::external::re_uri::ProxyUri>,
}

/// A file whose modification time the stage loop moves on, at most every `HEARTBEAT_EVERY`:
/// a stage stopped (`SIGSTOP`), hung or deadlocked in a handler stops moving it, and the
/// launcher restarts it once it is older than `run.liveness_timeout_ms`.
pub(super) struct Heartbeat {
    pub(super) file: std::fs::File,
    pub(super) path: PathBuf,
    pub(super) last: Instant,
}

pub(super) const HEARTBEAT_EVERY: Duration = Duration::from_millis(100);
/// How often a stage looks for shared memory it maps but has not made resident.
pub(super) const POPULATE_EVERY: Duration = Duration::from_secs(10);

/// Where stage `stage`'s attempt `attempt` of a run keeps its heartbeat (while its loop runs).
pub fn heartbeat_path(run_dir: &Path, stage: &str, attempt: u32) -> PathBuf {
    run_dir.join("live").join(format!("{stage}.{attempt}"))
}

impl Context {
    /// The stage loop is alive: moves the heartbeat on (cheaply; at most every 100 ms), and
    /// starts the recording's next segment when it is time.
    pub(super) fn beat(&mut self) {
        if let Some(h) = &mut self.heartbeat {
            if h.last.elapsed() >= HEARTBEAT_EVERY {
                h.last = Instant::now();
                let _ = h.file.set_modified(std::time::SystemTime::now());
                if self
                    .segments
                    .as_ref()
                    .is_some_and(|s| s.started.elapsed() >= s.every)
                {
                    self.next_segment();
                }
                if Instant::now() >= self.populate_at {
                    self.populate_shared_memory();
                }
                if self
                    .vitals
                    .as_ref()
                    .is_some_and(|v| v.last.elapsed() >= crate::stats::VITALS_EVERY)
                {
                    self.write_vitals();
                }
            }
        }
    }

    /// The run's shared memory this process maps, made resident now rather than page by page
    /// on the frame path (`memory`). Looked for at the start (outputs), a second later (inputs
    /// connect as their first samples arrive), then every `POPULATE_EVERY` (an upstream
    /// restart's new segments).
    pub(super) fn populate_shared_memory(&mut self) {
        let starting = self.heartbeat.is_none();
        self.populate_at = Instant::now()
            + if starting {
                Duration::from_secs(1)
            } else {
                POPULATE_EVERY
            };
        match self.populated.run_mappings(&self.run_id) {
            Ok(0) => {}
            Ok(bytes) => self.info(&format!(
                "{} kB of the run's shared memory made resident",
                bytes / 1000
            )),
            Err(e) => self.warn(&format!(
                "cannot make the run's shared memory resident: {e}"
            )),
        }
    }

    /// One line of vitals to the stage's file and to the recording.
    pub(super) fn write_vitals(&mut self) {
        let Some(log) = self.vitals.as_mut() else {
            return;
        };
        log.last = Instant::now();
        let v = self.stats.vitals(log.started.elapsed());
        if let Ok(mut line) = serde_json::to_vec(&v) {
            line.push(b'\n');
            use std::io::Write as _;
            let _ = log.file.write_all(&line);
        }
        let base = format!("vitals/{}", self.stage);
        let scalar = |name: &str, value: f64| {
            let _ = self
                .rec
                .log(format!("{base}/{name}"), &rerun::Scalars::single(value));
        };
        scalar("rss_mb", v.memory.rss_mb);
        scalar("anon_mb", v.memory.anon_mb);
        scalar("open_files", v.open_files as f64);
        scalar("threads", v.threads as f64);
        if let Some(w) = v.process_ms {
            scalar("process_p99_ms", w.p99);
        }
        for (topic, w) in &v.since_capture_ms {
            scalar(
                &format!("since_capture_p99_ms/{}", topic.replace('/', "_")),
                w.p99,
            );
        }
        for (port, n) in &v.frames_skipped {
            scalar(&format!("frames_skipped/{port}"), *n as f64);
        }
        for (port, w) in &v.age_ms {
            scalar(&format!("frame_age_p99_ms/{port}"), w.p99);
        }
    }

    /// Closes the recording's current file (the launcher gives it its footer) and goes on in
    /// the next. Every thread's next log goes to the new file: the sink is swapped under all.
    pub(super) fn next_segment(&mut self) {
        let Some(segments) = self.segments.as_mut() else {
            return;
        };
        let next = segments.index + 1;
        let path = crate::recording::segment_path(&self.run_dir, &self.stage, self.attempt, next);
        let file = match crate::recording::open_segment(&path) {
            Ok(file) => file,
            Err(e) => {
                // Recording on in the current file beats losing it; retried next segment time.
                segments.started = Instant::now();
                self.warn(&format!(
                    "cannot open the next recording segment {}: {e}; the current one goes on",
                    path.display()
                ));
                return;
            }
        };
        segments.index = next;
        segments.started = Instant::now();
        match segments.viewer.clone() {
            None => self.rec.set_sink(Box::new(file)),
            Some(uri) => self.rec.set_sinks((file, rerun::sink::GrpcSink::new(uri))),
        }
        // The swap has flushed and closed the previous file: the launcher may finalize it.
        let marker = crate::recording::writing_marker(&self.run_dir, &self.stage, self.attempt);
        if let Err(e) = crate::write_atomic(&marker, next.to_string().as_bytes()) {
            self.warn(&format!("cannot write {}: {e}", marker.display()));
        }
        self.info(&format!("recording segment {next}: {}", path.display()));
    }

    /// The loop starts beating (the stage is set up: a long start is not a hang).
    pub(super) fn start_heartbeat(&mut self) -> Result<()> {
        let path = heartbeat_path(&self.run_dir, &self.stage, self.attempt);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
        }
        let file = std::fs::File::create(&path)
            .map_err(|e| anyhow!("cannot create {}: {e}", path.display()))?;
        self.heartbeat = Some(Heartbeat {
            file,
            path,
            last: Instant::now(),
        });
        let vitals = crate::stats::Vitals::path(&self.run_dir, &self.stage, self.attempt);
        if let Some(dir) = vitals.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&vitals)
            .map_err(|e| anyhow!("cannot open {}: {e}", vitals.display()))?;
        self.vitals = Some(VitalsLog {
            file,
            started: Instant::now(),
            last: Instant::now(),
        });
        Ok(())
    }

    /// The stage is ending (its last waits for readers are not a hang): no more heartbeat.
    pub(super) fn stop_heartbeat(&mut self) {
        if let Some(h) = self.heartbeat.take() {
            let _ = std::fs::remove_file(&h.path);
        }
    }

    /// Where this stage keeps what a restarted attempt resumes from: `<run>/<stage>.state.json`.
    pub fn state_path(&self) -> PathBuf {
        self.run_dir.join(format!("{}.state.json", self.stage))
    }

    /// Saves the stage's resume state (written whole, then renamed: a kill leaves the old one).
    pub fn save_state<T: serde::Serialize>(&self, state: &T) -> Result<()> {
        let path = self.state_path();
        crate::write_atomic(&path, &serde_json::to_vec(state)?)
            .map_err(|e| anyhow!("cannot save the resume state {}: {e}", path.display()))
    }

    /// Saves `state` when its key changed since it was last saved or resumed; whether it did.
    /// A stage hands its state here after every sample and keeps no copy to see changes.
    pub fn keep_state<T: RestartState>(&mut self, state: &T) -> Result<bool> {
        let key = state.key();
        let same = self
            .kept_key
            .as_ref()
            .and_then(|k| k.downcast_ref::<T::Key>())
            .is_some_and(|k| *k == key);
        if same {
            return Ok(false);
        }
        self.save_state(state)?;
        self.kept_key = Some(Box::new(key));
        Ok(true)
    }

    /// A restarted attempt's `RestartState` (`None` on a first start or when none was saved),
    /// remembered as kept: `keep_state` saves again only once it changes.
    pub fn resume_state<T: RestartState>(&mut self) -> Result<Option<T>> {
        let state: Option<T> = self.load_state()?;
        if let Some(s) = &state {
            self.kept_key = Some(Box::new(s.key()));
        }
        Ok(state)
    }

    /// A restarted attempt's resume state (`None` on a first start or when none was saved); an
    /// unreadable one is an error naming the file.
    pub fn load_state<T: serde::de::DeserializeOwned>(&self) -> Result<Option<T>> {
        let path = self.state_path();
        if self.attempt == 0 || !path.exists() {
            return Ok(None);
        }
        let text =
            std::fs::read(&path).map_err(|e| anyhow!("cannot read {}: {e}", path.display()))?;
        serde_json::from_slice(&text).map(Some).map_err(|e| {
            anyhow!(
                "{}: not a resume state of `{}`: {e}",
                path.display(),
                self.stage
            )
        })
    }

    /// Puts everything logged next on the capture frame's timelines.
    pub fn set_frame_time(&self, sequence: u64, capture_time_ns: u64) {
        self.rec.set_time_sequence("frame", sequence as i64);
        self.rec
            .set_timestamp_nanos_since_epoch("capture_time", capture_time_ns as i64);
    }

    /// Whether this stage's section connects `port` (an optional input may be left out).
    pub fn has_input(&self, port: &impl Port) -> bool {
        self.config
            .stage(&self.stage)
            .is_ok_and(|s| s.inputs.contains_key(port.name()))
    }

    pub fn info(&self, message: &str) {
        self.log(rerun::TextLogLevel::INFO, message);
    }

    pub fn warn(&self, message: &str) {
        self.log(rerun::TextLogLevel::WARN, message);
    }

    pub fn error(&self, message: &str) {
        self.log(rerun::TextLogLevel::ERROR, message);
    }

    /// To stderr (the launcher's terminal) and to the Rerun text log.
    pub(super) fn log(&self, level: &str, message: &str) {
        // One write per line: the stages share the launcher's stderr, and a line written in
        // pieces can interleave with another stage's (a pipe keeps writes of up to 4 kB whole).
        {
            use std::io::Write as _;
            let line = format!("[{}] {level}: {message}\n", self.stage);
            let _ = std::io::stderr().lock().write_all(line.as_bytes());
        }
        let _ = self.rec.log(
            self.log_entity.as_str(),
            &rerun::TextLog::new(message).with_level(level),
        );
    }

    /// Publishes `value` through `sender` (a field of the stage's outputs); remembers it for
    /// end-of-stream.
    pub fn send<M: Message>(&mut self, sender: &Sender<M>, value: &M) -> Result<()> {
        sender.port.send(value)?;
        if sender.port.resumable() {
            self.note_sent(value.sequence());
        }
        self.last_sent = Some((value.sequence(), value.capture_time_ns()));
        // A controller's message has no capture time to measure from.
        let captured = (M::CLOCK == MessageClock::Frame).then(|| value.capture_time_ns());
        self.count_sent(sender.index, value.sequence(), captured);
        Ok(())
    }

    /// A frame through `sender`: see `FrameOutput::send_frame`; remembered for end-of-stream.
    pub fn send_frame(
        &mut self,
        sender: &FrameSender,
        header: FrameHeader,
        len: usize,
        fill: impl FnOnce(&mut [core::mem::MaybeUninit<u8>]) -> Result<()>,
    ) -> Result<()> {
        sender.port.send_frame(header, len, fill)?;
        self.note_sent(header.sequence);
        self.last_sent = Some((header.sequence, header.capture_time_ns));
        self.count_sent(sender.index, header.sequence, Some(header.capture_time_ns));
        Ok(())
    }

    /// A frame sent on a per-frame output: recorded at once, so a restart after a kill does
    /// not send it again (see `resume`).
    fn note_sent(&mut self, sequence: u64) {
        let failed = self.resume.as_mut().and_then(|r| {
            r.state.note_sent(sequence);
            r.flush().err()
        });
        if let Some(e) = failed {
            self.warn(&format!("{e:#}"));
        }
    }

    /// Frames `frames` of input `port` passed over or overwritten unhandled (a newest-only
    /// input that fell behind): counted, each marked on its own frame in the recording
    /// (`inputs/<port>/skipped`, so a frame missing from the stage's log is told from one it
    /// lost), and the first time, the stage says so.
    pub(super) fn frames_skipped(&mut self, port: &str, frames: std::ops::Range<u64>) {
        let count = self
            .stats
            .frames_skipped
            .entry(port.to_owned())
            .or_default();
        let first = *count == 0;
        *count += frames.end - frames.start;
        if first {
            self.warn(&format!(
                "input `{port}` fell behind its stream: handling the newest frame, the ones before it are skipped (counted in frames_skipped)"
            ));
        }
        let entity = format!("inputs/{port}/skipped");
        for sequence in frames.clone().take(MAX_SKIPS_MARKED) {
            self.rec.set_time_sequence("frame", sequence as i64);
            let _ = self.rec.log(entity.as_str(), &rerun::Scalars::single(1.0));
        }
        if frames.end - frames.start > MAX_SKIPS_MARKED as u64 {
            self.warn(&format!(
                "input `{port}`: frames {}..{} skipped, the first {MAX_SKIPS_MARKED} marked",
                frames.start, frames.end
            ));
        }
    }

    /// Adds a measurement of the stage's own work (ns) to its measurements file.
    pub fn measure(&mut self, name: &str, sequence: u64, ns: u64) {
        self.stats
            .custom
            .entry(name.to_owned())
            .or_default()
            .push(sequence, ns);
    }

    pub(super) fn count_sent(&mut self, index: usize, sequence: u64, capture_time_ns: Option<u64>) {
        let Some(Some(port)) = self.outputs.get(index) else {
            return;
        };
        let topic = port.topic();
        *self.stats.sent.entry(topic.to_owned()).or_default() += 1;
        let now = crate::stats::realtime_ns();
        self.stats.first_sent_ns.get_or_insert(now);
        self.stats.last_sent_ns = Some(now);
        if let Some(captured) = capture_time_ns {
            let since = now.saturating_sub(captured);
            self.stats
                .since_capture
                .entry(topic.to_owned())
                .or_default()
                .push(sequence, since);
        }
    }

    /// The connected outputs.
    pub(super) fn connected(&self) -> impl Iterator<Item = &dyn OutputPort> {
        self.outputs.iter().filter_map(|o| o.as_deref())
    }
}
