//! The stage loop, written once for every stage.
//!
//! A stage binary's `main` is `sgloc_runtime::run_stage::<MyStage>()`. The runtime parses the
//! command line the launcher passes, loads the stage's section of `pipeline.toml`, opens the
//! iceoryx2 node and ports under the run's prefix and the Rerun recording, and then waits on
//! the input listeners (or a source's pacing) in a WaitSet until the stream ends or SIGTERM /
//! SIGINT arrives. It returns normally in every case, so the `.rrd` footer is written.

use crate::config::{ConfigError, PipelineConfig, StageSection};
use crate::ports::{
    create_node, drain_wakeups, run_config, Delivery, FrameInput, FrameOutput, InputPort, Ipc, MessageInput,
    MessageOutput, OutputPort, Received, Taken, DEFAULT_MAX_FRAME_BYTES,
};
use anyhow::{anyhow, bail, Result};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use serde::de::DeserializeOwned;
use crate::stats::StageStats;
use sgloc_msgs::{monotonic_ns, type_name_of, FrameHeader, Message, MessageClock};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

/// (node, port, topic, the pipeline's readers of the topic).
type OpenInput = fn(&Node<Ipc>, &str, &str, usize) -> Result<Box<dyn InputPort>>;
/// (node, topic, largest frame, the pipeline's readers of the topic).
type OpenOutput = fn(&Node<Ipc>, &str, usize, usize) -> Result<Box<dyn OutputPort>>;

/// A port a stage declares: its name in `pipeline.toml` and what it carries. Built with
/// `PortSpec::message::<M>(name)` for any message or `PortSpec::frames(name)`.
#[derive(Clone, Copy)]
pub struct PortSpec {
    pub name: &'static str,
    /// The message kind (`M::KIND`).
    pub kind: &'static str,
    /// An optional port may be left unconnected in `pipeline.toml`.
    pub optional: bool,
    /// A side input (feedback from downstream, operator commands): it may stay silent, and
    /// the stage ends without waiting for its end of stream.
    pub side: bool,
    /// A side input carrying downstream's answer to this stage's own output, frame by frame:
    /// at the end of stream the stage waits (at most `FEEDBACK_GRACE`) for the answer to the
    /// last frame, so the last frame's feedback is handled like every other's.
    pub feedback: bool,
    /// Which waiting samples the stage handles when it falls behind: the newest frame only
    /// (frames' default), or every sample in order (messages' default).
    pub delivery: Delivery,
    /// Whose clock the port's `sequence` and time are on: a capture frame's, or the robot
    /// controller's (its samples do not move the stage's frame timeline).
    pub clock: MessageClock,
    type_name: fn() -> &'static str,
    open_input: OpenInput,
    open_output: OpenOutput,
}

impl std::fmt::Debug for PortSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PortSpec")
            .field("name", &self.name)
            .field("type", &(self.type_name)())
            .field("optional", &self.optional)
            .field("delivery", &self.delivery)
            .finish()
    }
}

fn open_message_input<M: Message>(node: &Node<Ipc>, port: &str, topic: &str, _readers: usize) -> Result<Box<dyn InputPort>> {
    Ok(Box::new(MessageInput::<M>::open(node, port, topic)?))
}

fn open_message_output<M: Message>(
    node: &Node<Ipc>,
    topic: &str,
    _max_frame_bytes: usize,
    _readers: usize,
) -> Result<Box<dyn OutputPort>> {
    Ok(Box::new(MessageOutput::<M>::open(node, topic)?))
}

fn open_frame_input(node: &Node<Ipc>, port: &str, topic: &str, readers: usize) -> Result<Box<dyn InputPort>> {
    Ok(Box::new(FrameInput::open(node, port, topic, readers)?))
}

fn open_frame_output(node: &Node<Ipc>, topic: &str, max_frame_bytes: usize, readers: usize) -> Result<Box<dyn OutputPort>> {
    Ok(Box::new(FrameOutput::open(node, topic, max_frame_bytes, readers)?))
}

impl PortSpec {
    /// A port carrying fixed-size messages `M`.
    pub const fn message<M: Message>(name: &'static str) -> Self {
        Self {
            name,
            kind: M::KIND,
            optional: false,
            side: false,
            feedback: false,
            delivery: Delivery::Every,
            clock: M::CLOCK,
            type_name: type_name_of::<M>,
            open_input: open_message_input::<M>,
            open_output: open_message_output::<M>,
        }
    }

    /// A port carrying frames (`FrameHeader` over pixel bytes). As an input it takes the newest
    /// frame waiting (`Delivery::Newest`): a stage slower than the camera skips to it.
    pub const fn frames(name: &'static str) -> Self {
        Self {
            name,
            kind: <FrameHeader as Message>::KIND,
            optional: false,
            side: false,
            feedback: false,
            delivery: Delivery::Newest,
            clock: MessageClock::Frame,
            type_name: type_name_of::<FrameHeader>,
            open_input: open_frame_input,
            open_output: open_frame_output,
        }
    }

    /// The same port, allowed to stay unconnected.
    pub const fn optional(self) -> Self {
        Self { optional: true, ..self }
    }

    /// The same port as a side input (see `side`); side inputs are optional.
    pub const fn side(self) -> Self {
        Self { side: true, optional: true, ..self }
    }

    /// The same port as a feedback input (see `feedback`): a side input the end waits for.
    pub const fn feedback(self) -> Self {
        Self { side: true, optional: true, feedback: true, ..self }
    }

    /// The same input, handling every sample in order however far behind it falls.
    pub const fn every_sample(self) -> Self {
        Self { delivery: Delivery::Every, ..self }
    }

    /// The same input, handling only the newest sample waiting (older ones are passed over and
    /// counted in the stage's `frames_skipped`).
    pub const fn newest_only(self) -> Self {
        Self { delivery: Delivery::Newest, ..self }
    }

    /// The versioned type name the port carries.
    pub fn type_name(&self) -> &'static str {
        (self.type_name)()
    }
}

/// A port as `--describe` reports it: what another process must write or read on its topic.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PortDescription {
    pub port: String,
    /// The versioned type name on the topic (`sgloc/MarkerDetections/v2`).
    pub message_type: String,
    /// `message` or `frames`.
    pub kind: String,
    pub optional: bool,
}

/// A stage binary's ports, as `STAGE --describe` prints them (JSON): the launcher checks that
/// every topic's writer and readers agree on its type before anything starts. A foreign stage
/// binary answers the same way.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct StageDescription {
    pub inputs: Vec<PortDescription>,
    pub outputs: Vec<PortDescription>,
}

impl StageDescription {
    pub fn of<S: Stage>() -> Self {
        let ports = |specs: &[PortSpec]| {
            specs
                .iter()
                .map(|p| PortDescription { port: p.name.to_owned(), message_type: p.type_name().to_owned(), kind: p.kind.to_owned(), optional: p.optional })
                .collect()
        };
        Self { inputs: ports(S::INPUTS), outputs: ports(S::OUTPUTS) }
    }
}

/// How a source stage (no inputs) is driven.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// One `produce` call per period.
    Interval(Duration),
    /// Next `produce` once every reader acknowledged the last sample ("as fast as downstream
    /// takes them"); a reader silent for the upstream timeout is given up on for that sample.
    Downstream,
}

/// What a source's `produce` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Produced {
    /// A sample went out.
    Sent,
    /// Nothing this time (a camera hiccup, a skipped file); try again at the next wake-up.
    Nothing,
    /// The source has no more data: the runtime sends end-of-stream and the stage exits.
    Exhausted,
}

/// A stage: a pure core behind these hooks. Handlers get samples borrowed from shared memory.
pub trait Stage: Sized {
    /// The stage's `params` table (use `#[serde(deny_unknown_fields)]`).
    type Params: DeserializeOwned;

    const INPUTS: &'static [PortSpec];
    const OUTPUTS: &'static [PortSpec];

    /// Checks the parameters beyond their types (files exist, names are known), so the
    /// launcher can refuse a bad config before any process starts. Return the field and why.
    fn validate(params: &Self::Params, config: &PipelineConfig) -> Result<(), (String, String)>;

    fn new(params: Self::Params, ctx: &mut Context) -> Result<Self>;

    /// Called once the outputs are open, before the first input: a stage may publish its
    /// state here (a restarted stage's last extrinsics, say).
    fn on_start(&mut self, ctx: &mut Context) -> Result<()> {
        let _ = ctx;
        Ok(())
    }

    /// One input sample; `sample.get(&PORT)?` (a typed handle, see `handles`) says whether it
    /// came in on that port. An error is logged and the sample skipped; the stage goes on.
    fn on_input(&mut self, ctx: &mut Context, sample: Received<'_>) -> Result<()> {
        let _ = ctx;
        bail!("this stage takes no input (got one on port `{}`)", sample.port)
    }

    /// Called once every main input ended, before the stage waits for the feedback on its last
    /// frame: hand on what waits for inputs that will not come.
    fn on_inputs_ended(&mut self, ctx: &mut Context) -> Result<()> {
        let _ = ctx;
        Ok(())
    }

    /// Called when every input ended or a source is exhausted (before end of stream goes
    /// downstream), or a stop was requested: flush what is held, write reports.
    fn on_end(&mut self, ctx: &mut Context) -> Result<()> {
        let _ = ctx;
        Ok(())
    }

    /// Sources only.
    fn pacing(&self) -> Pacing {
        Pacing::Downstream
    }

    /// Sources only: read and publish the next sample.
    fn produce(&mut self, ctx: &mut Context) -> Result<Produced> {
        let _ = ctx;
        Ok(Produced::Exhausted)
    }

    /// Largest frame an output publisher should preallocate for.
    fn max_frame_bytes(&self) -> usize {
        DEFAULT_MAX_FRAME_BYTES
    }
}

/// Validates a stage's section in `config` (ports and parameters) and returns its parameters
/// (used by the launcher, `--check-config` and the stage itself).
pub fn validate_stage<S: Stage>(config: &PipelineConfig, stage: &str) -> Result<S::Params, ConfigError> {
    let section = config.stage(stage)?;
    check_ports(config, stage, section, S::INPUTS, S::OUTPUTS)?;
    let params: S::Params = config.stage_params(stage)?;
    S::validate(&params, config).map_err(|(field, message)| {
        // The run's `[site]` is no stage's params (the stage that refused it is still named).
        let field = if field.starts_with("site.") { field } else { format!("params.{field}") };
        ConfigError::new(&config.path, Some(stage), Some(&field), message)
    })?;
    Ok(params)
}

fn check_ports(
    config: &PipelineConfig,
    stage: &str,
    section: &StageSection,
    inputs: &[PortSpec],
    outputs: &[PortSpec],
) -> Result<(), ConfigError> {
    for (what, declared, given) in
        [("inputs", inputs, &section.inputs), ("outputs", outputs, &section.outputs)]
    {
        for port in given.keys() {
            if !declared.iter().any(|p| p.name == port) {
                let known: Vec<_> = declared.iter().map(|p| p.name).collect();
                return Err(ConfigError::new(
                    &config.path,
                    Some(stage),
                    Some(&format!("{what}.{port}")),
                    format!("this stage has no such port (it has: {})", known.join(", ")),
                ));
            }
        }
        for port in declared {
            if !port.optional && !given.contains_key(port.name) {
                return Err(ConfigError::new(
                    &config.path,
                    Some(stage),
                    Some(&format!("{what}.{}", port.name)),
                    "port is not connected to a topic",
                ));
            }
        }
    }
    Ok(())
}

/// What the launcher passes to every stage process.
#[derive(Debug, Clone, PartialEq)]
pub struct StageArgs {
    pub config: PathBuf,
    pub stage: String,
    pub run_id: String,
    /// 0 for the first start, n for the n-th restart (its recording goes to a file of its own).
    pub attempt: u32,
    /// Only validate the stage's section and exit.
    pub check_config: bool,
    /// Also stream the recording to this Rerun viewer / server (a `rerun+http://` URL).
    pub viewer: Option<String>,
}

impl StageArgs {
    pub const USAGE: &'static str =
        "usage: STAGE --config FILE --stage NAME [--run-id ID] [--attempt N] [--viewer URL] [--check-config]\n       STAGE --describe   (its ports and their message types, JSON)";

    pub fn parse(args: impl IntoIterator<Item = String>) -> Result<Self> {
        let mut config = None;
        let mut stage = None;
        let mut run_id = None;
        let mut attempt = 0;
        let mut check_config = false;
        let mut viewer = None;
        let mut args = args.into_iter();
        while let Some(arg) = args.next() {
            let mut value = |name: &str| args.next().ok_or_else(|| anyhow!("{name} needs a value"));
            match arg.as_str() {
                "--config" => config = Some(PathBuf::from(value("--config")?)),
                "--stage" => stage = Some(value("--stage")?),
                "--run-id" => run_id = Some(value("--run-id")?),
                "--attempt" => {
                    attempt = value("--attempt")?.parse().map_err(|e| anyhow!("--attempt: {e}"))?
                }
                "--check-config" => check_config = true,
                "--viewer" => viewer = Some(value("--viewer")?),
                other => bail!("unknown argument `{other}`\n{}", Self::USAGE),
            }
        }
        Ok(Self {
            config: config.ok_or_else(|| anyhow!("--config is required\n{}", Self::USAGE))?,
            stage: stage.ok_or_else(|| anyhow!("--stage is required\n{}", Self::USAGE))?,
            run_id: run_id.unwrap_or_else(crate::new_run_id),
            attempt,
            check_config,
            viewer,
        })
    }
}

/// Where a stage's recording starts: `<recordings>/<run>/<stage>.rrd`, and for the n-th restart
/// `<stage>.restart<n>.rrd`, so a crash never overwrites what was already recorded (later
/// segments: `recording::segment_path`).
pub fn recording_path(run_dir: &Path, stage: &str, attempt: u32) -> PathBuf {
    crate::recording::segment_path(run_dir, stage, attempt, 0)
}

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
    /// One entry per declared output, `None` where an optional port is not connected. Shared so
    /// a WaitSet can watch the outputs' listeners while the stage sends.
    pub outputs: std::rc::Rc<[Option<Box<dyn OutputPort>>]>,
    /// The declared outputs' names, in `outputs`' order (what `send_to` finds its port by).
    output_names: Vec<&'static str>,
    /// Sequence number and capture time of the last sample a source sent.
    pub last_sent: Option<(u64, u64)>,
    log_entity: String,
    /// What the stage loop measures (see `stats`).
    pub(crate) stats: StageStats,
    /// The stage loop's proof of life for the launcher (see `heartbeat_path`).
    heartbeat: Option<Heartbeat>,
    /// When the recording moves on to its next file (`run.segment_minutes`).
    segments: Option<Segments>,
    /// Where and when the stage's `stats::Vitals` go.
    vitals: Option<VitalsLog>,
    /// The run's shared memory this process has made resident (see `memory`), and when to
    /// look for newly mapped segments next.
    populated: crate::memory::Populated,
    populate_at: Instant,
}

struct VitalsLog {
    file: std::fs::File,
    started: Instant,
    last: Instant,
}

/// The recording's current segment (see `recording`).
struct Segments {
    every: Duration,
    started: Instant,
    index: u32,
    /// The live viewer stream beside the file, reconnected with each new file.
    viewer: Option<rerun::external::re_uri::ProxyUri>,
}

/// A file whose modification time the stage loop moves on, at most every `HEARTBEAT_EVERY`:
/// a stage stopped (`SIGSTOP`), hung or deadlocked in a handler stops moving it, and the
/// launcher restarts it once it is older than `run.liveness_timeout_ms`.
struct Heartbeat {
    file: std::fs::File,
    path: PathBuf,
    last: Instant,
}

const HEARTBEAT_EVERY: Duration = Duration::from_millis(100);
/// How often a stage looks for shared memory it maps but has not made resident.
const POPULATE_EVERY: Duration = Duration::from_secs(10);

/// Where stage `stage`'s attempt `attempt` of a run keeps its heartbeat (while its loop runs).
pub fn heartbeat_path(run_dir: &Path, stage: &str, attempt: u32) -> PathBuf {
    run_dir.join("live").join(format!("{stage}.{attempt}"))
}

impl Context {
    /// The stage loop is alive: moves the heartbeat on (cheaply; at most every 100 ms), and
    /// starts the recording's next segment when it is time.
    fn beat(&mut self) {
        if let Some(h) = &mut self.heartbeat {
            if h.last.elapsed() >= HEARTBEAT_EVERY {
                h.last = Instant::now();
                let _ = h.file.set_modified(std::time::SystemTime::now());
                if self.segments.as_ref().is_some_and(|s| s.started.elapsed() >= s.every) {
                    self.next_segment();
                }
                if Instant::now() >= self.populate_at {
                    self.populate_shared_memory();
                }
                if self.vitals.as_ref().is_some_and(|v| v.last.elapsed() >= crate::stats::VITALS_EVERY) {
                    self.write_vitals();
                }
            }
        }
    }

    /// The run's shared memory this process maps, made resident now rather than page by page
    /// on the frame path (`memory`). Looked for at the start (outputs), a second later (inputs
    /// connect as their first samples arrive), then every `POPULATE_EVERY` (an upstream
    /// restart's new segments).
    fn populate_shared_memory(&mut self) {
        let starting = self.heartbeat.is_none();
        self.populate_at = Instant::now() + if starting { Duration::from_secs(1) } else { POPULATE_EVERY };
        match self.populated.run_mappings(&self.run_id) {
            Ok(0) => {}
            Ok(bytes) => self.info(&format!("{} kB of the run's shared memory made resident", bytes / 1000)),
            Err(e) => self.warn(&format!("cannot make the run's shared memory resident: {e}")),
        }
    }

    /// One line of vitals to the stage's file and to the recording.
    fn write_vitals(&mut self) {
        let Some(log) = self.vitals.as_mut() else { return };
        log.last = Instant::now();
        let v = self.stats.vitals(log.started.elapsed());
        if let Ok(mut line) = serde_json::to_vec(&v) {
            line.push(b'\n');
            use std::io::Write as _;
            let _ = log.file.write_all(&line);
        }
        let base = format!("vitals/{}", self.stage);
        let scalar = |name: &str, value: f64| {
            let _ = self.rec.log(format!("{base}/{name}"), &rerun::Scalars::single(value));
        };
        scalar("rss_mb", v.memory.rss_mb);
        scalar("anon_mb", v.memory.anon_mb);
        scalar("open_files", v.open_files as f64);
        scalar("threads", v.threads as f64);
        if let Some(w) = v.process_ms {
            scalar("process_p99_ms", w.p99);
        }
        for (topic, w) in &v.since_capture_ms {
            scalar(&format!("since_capture_p99_ms/{}", topic.replace('/', "_")), w.p99);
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
    fn next_segment(&mut self) {
        let Some(segments) = self.segments.as_mut() else { return };
        let next = segments.index + 1;
        let path = crate::recording::segment_path(&self.run_dir, &self.stage, self.attempt, next);
        let file = match crate::recording::open_segment(&path) {
            Ok(file) => file,
            Err(e) => {
                // Recording on in the current file beats losing it; retried next segment time.
                segments.started = Instant::now();
                self.warn(&format!("cannot open the next recording segment {}: {e}; the current one goes on", path.display()));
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
    fn start_heartbeat(&mut self) -> Result<()> {
        let path = heartbeat_path(&self.run_dir, &self.stage, self.attempt);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
        }
        let file = std::fs::File::create(&path).map_err(|e| anyhow!("cannot create {}: {e}", path.display()))?;
        self.heartbeat = Some(Heartbeat { file, path, last: Instant::now() });
        let vitals = crate::stats::Vitals::path(&self.run_dir, &self.stage, self.attempt);
        if let Some(dir) = vitals.parent() {
            std::fs::create_dir_all(dir).map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&vitals)
            .map_err(|e| anyhow!("cannot open {}: {e}", vitals.display()))?;
        self.vitals = Some(VitalsLog { file, started: Instant::now(), last: Instant::now() });
        Ok(())
    }

    /// The stage is ending (its last waits for readers are not a hang): no more heartbeat.
    fn stop_heartbeat(&mut self) {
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

    /// A restarted attempt's resume state (`None` on a first start or when none was saved); an
    /// unreadable one is an error naming the file.
    pub fn load_state<T: serde::de::DeserializeOwned>(&self) -> Result<Option<T>> {
        let path = self.state_path();
        if self.attempt == 0 || !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read(&path).map_err(|e| anyhow!("cannot read {}: {e}", path.display()))?;
        serde_json::from_slice(&text).map(Some).map_err(|e| anyhow!("{}: not a resume state of `{}`: {e}", path.display(), self.stage))
    }

    /// Puts everything logged next on the capture frame's timelines.
    pub fn set_frame_time(&self, sequence: u64, capture_time_ns: u64) {
        self.rec.set_time_sequence("frame", sequence as i64);
        self.rec.set_timestamp_nanos_since_epoch("capture_time", capture_time_ns as i64);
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
    fn log(&self, level: &str, message: &str) {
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

    /// Whether output `index` is connected (optional ports may not be).
    fn is_connected(&self, index: usize) -> bool {
        self.outputs.get(index).is_some_and(Option::is_some)
    }

    fn output_index(&self, name: &str) -> Result<usize> {
        self.output_names.iter().position(|n| *n == name).ok_or_else(|| anyhow!("the stage declares no output `{name}`"))
    }

    /// Whether the output is connected in `pipeline.toml` (optional ports may not be).
    pub fn has_output(&self, name: &str) -> bool {
        self.output_index(name).is_ok_and(|i| self.is_connected(i))
    }

    /// Publishes `value` on `port`; remembers it for end-of-stream.
    pub fn send_to<M: Message>(&mut self, port: &crate::handles::Output<M>, value: &M) -> Result<()> {
        let index = self.output_index(port.name)?;
        self.send(index, value)
    }

    /// A frame on `port`: see `FrameOutput::send_frame`; remembered for end-of-stream.
    pub fn send_frame_to(
        &mut self,
        port: &crate::handles::FramesOut,
        header: FrameHeader,
        len: usize,
        fill: impl FnOnce(&mut [core::mem::MaybeUninit<u8>]) -> Result<()>,
    ) -> Result<()> {
        let index = self.output_index(port.name)?;
        self.send_frame(index, header, len, fill)
    }

    fn port(&self, index: usize) -> Result<&dyn OutputPort> {
        match self.outputs.get(index) {
            Some(Some(port)) => Ok(port.as_ref()),
            Some(None) => bail!("output {index} is not connected"),
            None => bail!("the stage has no output {index}"),
        }
    }

    /// Publishes `value` on output `index`, which must carry `M`; remembers it for
    /// end-of-stream.
    fn send<M: Message>(&mut self, index: usize, value: &M) -> Result<()> {
        let port = self.port(index)?;
        let output = port.as_any().downcast_ref::<MessageOutput<M>>().ok_or_else(|| {
            anyhow!("output `{}` carries {}, not {}", port.topic(), port.type_name(), type_name_of::<M>())
        })?;
        output.send(value)?;
        self.last_sent = Some((value.sequence(), value.capture_time_ns()));
        // A controller's message has no capture time to measure from.
        let captured = (M::CLOCK == MessageClock::Frame).then(|| value.capture_time_ns());
        self.count_sent(index, value.sequence(), captured);
        Ok(())
    }

    /// A frame on output `index`: see `FrameOutput::send_frame`; remembered for end-of-stream.
    fn send_frame(
        &mut self,
        index: usize,
        header: FrameHeader,
        len: usize,
        fill: impl FnOnce(&mut [core::mem::MaybeUninit<u8>]) -> Result<()>,
    ) -> Result<()> {
        let port = self.port(index)?;
        let output = port
            .as_any()
            .downcast_ref::<FrameOutput>()
            .ok_or_else(|| anyhow!("output `{}` carries {}, not frames", port.topic(), port.type_name()))?;
        output.send_frame(header, len, fill)?;
        self.last_sent = Some((header.sequence, header.capture_time_ns));
        self.count_sent(index, header.sequence, Some(header.capture_time_ns));
        Ok(())
    }

    /// Frames `frames` of input `port` passed over or overwritten unhandled (a newest-only
    /// input that fell behind): counted, each marked on its own frame in the recording
    /// (`inputs/<port>/skipped`, so a frame missing from the stage's log is told from one it
    /// lost), and the first time, the stage says so.
    fn frames_skipped(&mut self, port: &str, frames: std::ops::Range<u64>) {
        let count = self.stats.frames_skipped.entry(port.to_owned()).or_default();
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
            self.warn(&format!("input `{port}`: frames {}..{} skipped, the first {MAX_SKIPS_MARKED} marked", frames.start, frames.end));
        }
    }

    /// Adds a measurement of the stage's own work (ns) to its measurements file.
    pub fn measure(&mut self, name: &str, sequence: u64, ns: u64) {
        self.stats.custom.entry(name.to_owned()).or_default().push(sequence, ns);
    }

    fn count_sent(&mut self, index: usize, sequence: u64, capture_time_ns: Option<u64>) {
        let Some(Some(port)) = self.outputs.get(index) else { return };
        let topic = port.topic();
        *self.stats.sent.entry(topic.to_owned()).or_default() += 1;
        let now = crate::stats::realtime_ns();
        self.stats.first_sent_ns.get_or_insert(now);
        self.stats.last_sent_ns = Some(now);
        if let Some(captured) = capture_time_ns {
            let since = now.saturating_sub(captured);
            self.stats.since_capture.entry(topic.to_owned()).or_default().push(sequence, since);
        }
    }

    /// The connected outputs.
    fn connected(&self) -> impl Iterator<Item = &dyn OutputPort> {
        self.outputs.iter().filter_map(|o| o.as_deref())
    }
}

/// A fresh run id: UTC time and pid, usable in file names and iceoryx2 prefixes.
pub fn new_run_id() -> String {
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    let secs = now.as_secs();
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_from_days(days as i64);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}-{}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60,
        std::process::id()
    )
}

// Howard Hinnant's days-to-civil algorithm (proleptic Gregorian, UTC).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// `main` of every stage binary.
pub fn run_stage<S: Stage>() -> ExitCode {
    // Install iceoryx2's SIGTERM/SIGINT handler now (it is lazy): a stop request during start-up
    // must end the stage by returning, with its recording's footer, not by the default action.
    let _ = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
    if std::env::args().skip(1).eq(["--describe".to_owned()]) {
        match serde_json::to_string(&StageDescription::of::<S>()) {
            Ok(json) => {
                println!("{json}");
                return ExitCode::SUCCESS;
            }
            Err(e) => {
                eprintln!("--describe: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    let args = match StageArgs::parse(std::env::args().skip(1)) {
        Ok(args) => args,
        Err(e) => {
            eprintln!("{e:#}");
            return ExitCode::from(2);
        }
    };
    let (config, params) = match PipelineConfig::load(&args.config)
        .and_then(|c| validate_stage::<S>(&c, &args.stage).map(|p| (c, p)))
    {
        Ok(loaded) => loaded,
        Err(e) => {
            eprintln!("[{}] config error: {e}", args.stage);
            if args.check_config {
                println!("{}", e.to_json());
            }
            return ExitCode::from(2);
        }
    };
    if args.check_config {
        return ExitCode::SUCCESS;
    }
    match run_loaded::<S>(&args, config, params) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("[{}] fatal: {e:#}", args.stage);
            ExitCode::FAILURE
        }
    }
}

fn run_loaded<S: Stage>(args: &StageArgs, config: PipelineConfig, params: S::Params) -> Result<()> {
    crate::memory::keep_freed_memory();
    let section = config.stage(&args.stage)?.clone();
    let run_dir = config.recordings_dir().join(&args.run_id);
    std::fs::create_dir_all(&run_dir)
        .map_err(|e| anyhow!("cannot create recordings directory {}: {e}", run_dir.display()))?;
    let rrd = recording_path(&run_dir, &args.stage, args.attempt);
    let builder = rerun::RecordingStreamBuilder::new(
        rerun::ApplicationId::try_from(config.run.application_id.clone())
            .map_err(|e| anyhow!("run.application_id: {e}"))?,
    )
    .recording_id(args.run_id.as_str())
    .batcher_config(rerun::log::ChunkBatcherConfig {
        flush_tick: Duration::from_millis(config.run.record_flush_ms),
        ..rerun::log::ChunkBatcherConfig::DEFAULT
    });
    let viewer = args
        .viewer
        .as_ref()
        .map(|url| url.parse::<rerun::external::re_uri::ProxyUri>().map_err(|e| anyhow!("--viewer {url}: {e}")))
        .transpose()?;
    let file = crate::recording::open_segment(&rrd).map_err(|e| anyhow!("cannot open recording {}: {e}", rrd.display()))?;
    let rec = match &viewer {
        None => builder.set_sinks((file,)),
        // The file as always, and the live stream beside it.
        Some(uri) => builder.set_sinks((file, rerun::sink::GrpcSink::new(uri.clone()))),
    }
    .map_err(|e| anyhow!("cannot open recording {}: {e}", rrd.display()))?;
    let segment_minutes = config.run.segment_minutes;
    let segments = (segment_minutes > 0.0).then(|| Segments {
        every: Duration::from_secs_f64(segment_minutes * 60.0),
        started: Instant::now(),
        index: 0,
        viewer,
    });
    let iox_config = run_config(&args.run_id)?;
    let node = create_node(&args.stage, &iox_config)?;
    let upstream_timeout = Duration::from_millis(config.run.upstream_timeout_ms.max(1));

    let mut ctx = Context {
        stage: args.stage.clone(),
        run_id: args.run_id.clone(),
        config,
        rec,
        run_dir: run_dir.clone(),
        attempt: args.attempt,
        outputs: std::rc::Rc::from(Vec::new()),
        output_names: S::OUTPUTS.iter().map(|spec| spec.name).collect(),
        last_sent: None,
        log_entity: format!("logs/{}", args.stage),
        stats: StageStats::new(&args.stage, args.attempt),
        heartbeat: None,
        segments,
        vitals: None,
        populated: Default::default(),
        populate_at: Instant::now(),
    };
    ctx.info(&format!(
        "stage `{}` ({}) attempt {} of run {}, recording to {}",
        args.stage,
        section.exe,
        args.attempt,
        args.run_id,
        rrd.display()
    ));
    let mut stage = S::new(params, &mut ctx)?;
    let mut outputs = Vec::new();
    for spec in S::OUTPUTS {
        outputs.push(match section.outputs.get(spec.name) {
            Some(topic) => {
                Some((spec.open_output)(&node, topic, stage.max_frame_bytes(), ctx.config.consumers_of(topic))?)
            }
            None => None,
        });
    }
    ctx.outputs = outputs.into();
    stage.on_start(&mut ctx)?;
    // Inputs keep their declared index, so `on_input` knows which port a sample came from.
    let mut inputs: Vec<Input> = Vec::new();
    for (index, spec) in S::INPUTS.iter().enumerate() {
        if let Some(topic) = section.inputs.get(spec.name) {
            inputs.push(Input {
                index,
                port: (spec.open_input)(&node, spec.name, topic, ctx.config.consumers_of(topic))?,
                side: spec.side,
                feedback: spec.feedback,
                delivery: spec.delivery,
                clock: spec.clock,
            });
        }
    }
    ctx.populate_shared_memory();
    ctx.start_heartbeat()?;

    let outcome = if S::INPUTS.is_empty() {
        run_source(&mut stage, &mut ctx, upstream_timeout)
    } else {
        run_filter(&mut stage, &mut ctx, &inputs, upstream_timeout)
    };
    match &outcome {
        Ok(Ending::EndOfStream) => ctx.info("end of stream: finished"),
        Ok(Ending::Signal) => ctx.info("termination requested: stopping"),
        Err(e) => ctx.error(&format!("stopping on error: {e:#}")),
    }
    drop(stage);
    if let Err(e) = ctx.stats.write(&run_dir) {
        ctx.warn(&format!("cannot write the stage's measurements under {}: {e:#}", run_dir.display()));
    }
    // The footer is written when the stream is dropped; flush first so nothing is lost.
    let _ = ctx.rec.flush_blocking();
    outcome.map(|_| ())
}

enum Ending {
    EndOfStream,
    Signal,
}

fn waitset() -> Result<WaitSet<Ipc>> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .map_err(|e| anyhow!("cannot create WaitSet: {e:?}"))
}

fn is_signal(result: &WaitSetRunResult) -> bool {
    match result {
        WaitSetRunResult::TerminationRequest => true,
        // Any signal interrupts the wait (a SIGCONT after a SIGSTOP, say): only SIGTERM or
        // SIGINT stop the stage. A stage that took SIGCONT for a stop ended mid-session.
        WaitSetRunResult::Interrupt => iceoryx2_bb_posix::signal::SignalHandler::termination_requested(),
        _ => false,
    }
}

/// One connected input of a filter stage, as declared.
struct Input {
    /// The port's place in `S::INPUTS` (what `on_input` is told).
    index: usize,
    port: Box<dyn InputPort>,
    /// Side inputs never hold the stage open.
    side: bool,
    feedback: bool,
    delivery: Delivery,
    clock: MessageClock,
}

/// What the filter loop keeps of one input's stream.
struct InputProgress {
    ended: bool,
    /// Warned about as silent (and not heard from since).
    silent: bool,
    last_sample: Instant,
    /// The newest frame it delivered.
    newest: Option<u64>,
    skips: SkipCount,
}

/// Counts the frames of a newest-only input's stream the stage does not handle, from their
/// sequence numbers (a frame stream numbers its frames one by one).
#[derive(Debug, Default)]
struct SkipCount {
    /// The last sequence taken off the queue, handled or passed over.
    last_taken: Option<u64>,
}

impl SkipCount {
    /// The frames not handled, found as `sequence` is taken: those between it and the last one
    /// taken (overwritten in the queue while the stage was busy), and itself when it is passed
    /// over. End of stream repeats the last frame's sequence, so there only the frames after
    /// the last one taken count.
    fn at(&mut self, sequence: u64, passed_over: bool, end_of_stream: bool) -> std::ops::Range<u64> {
        let skipped = match self.last_taken {
            Some(last) if sequence > last => last + 1..sequence + u64::from(passed_over || end_of_stream),
            None if passed_over => sequence..sequence + 1,
            _ => 0..0,
        };
        self.last_taken = Some(self.last_taken.map_or(sequence, |last| last.max(sequence)));
        skipped
    }
}

/// Most skipped frames of one gap marked in the recording one by one (a stream that jumped).
const MAX_SKIPS_MARKED: usize = 256;

/// Most samples of one every-sample input handled before the loop looks at its other inputs,
/// its heartbeat and stop requests again.
const EVERY_PER_PASS: usize = 16;

fn run_filter<S: Stage>(
    stage: &mut S,
    ctx: &mut Context,
    inputs: &[Input],
    upstream_timeout: Duration,
) -> Result<Ending> {
    let ws = waitset()?;
    let _guards = inputs
        .iter()
        .map(|input| {
            ws.attach_notification(input.port.listener())
                .map_err(|e| anyhow!("cannot wait on `{}`: {e:?}", input.port.topic()))
        })
        .collect::<Result<Vec<_>>>()?;
    let _tick = ws.attach_interval(SAFETY_TICK).map_err(|e| anyhow!("cannot attach interval: {e:?}"))?;
    let mut progress: Vec<InputProgress> = inputs
        .iter()
        .map(|input| InputProgress {
            ended: input.side,
            silent: false,
            last_sample: Instant::now(),
            newest: None,
            skips: SkipCount::default(),
        })
        .collect();
    let mut last = (0u64, 0u64);
    // When the main inputs all ended, and whether the last pass left samples waiting.
    let mut main_ended_at: Option<Instant> = None;
    let mut more = false;
    loop {
        let idle_since = monotonic_ns();
        // Samples left waiting: look for stop requests and go on at once.
        let timeout = if more { Duration::ZERO } else { Duration::MAX };
        let result = ws
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map_err(|e| anyhow!("WaitSet failed: {e:?}"))?;
        let woke = monotonic_ns();
        ctx.beat();
        if is_signal(&result) {
            ctx.stop_heartbeat();
            end_stage(stage, ctx);
            return Ok(Ending::Signal);
        }
        for output in ctx.connected() {
            output.refresh();
        }
        more = false;
        // Every wake-up (a sample or the safety tick) reads every input: a sample whose
        // wake-up was lost is taken at the latest on the next tick.
        for (input, progress) in inputs.iter().zip(progress.iter_mut()) {
            drain_wakeups(input.port.as_ref());
            let (index, feedback, newest_only) = (input.index, input.feedback, input.delivery == Delivery::Newest);
            // A controller's samples carry its own counter and clock, not a frame's.
            let on_frame_clock = input.clock == MessageClock::Frame;
            let port = input.port.as_ref();
            let name = port.port();
            let (ended, newest, skips) = (&mut progress.ended, &mut progress.newest, &mut progress.skips);
            let receipt = port.take(input.delivery, EVERY_PER_PASS, &mut |taken| {
                let mut skipped = |ctx: &mut Context, sequence, passed_over, end_of_stream| {
                    if newest_only {
                        let frames = skips.at(sequence, passed_over, end_of_stream);
                        if !frames.is_empty() {
                            ctx.frames_skipped(name, frames);
                        }
                    }
                };
                match taken {
                    Taken::Bad(why) => {
                        ctx.stats.skipped += 1;
                        ctx.error(&format!("input `{name}`: skipped a bad sample: {why}"));
                    }
                    Taken::PassedOver { sequence } => skipped(ctx, sequence, true, false),
                    Taken::Sample(sample) if sample.end_of_stream => {
                        skipped(ctx, sample.sequence, false, true);
                        *ended = true;
                        last = (sample.sequence, sample.capture_time_ns);
                    }
                    Taken::Sample(sample) => {
                        let sequence = sample.sequence;
                        skipped(ctx, sequence, false, false);
                        *newest = (*newest).max(Some(sequence));
                        if !feedback && on_frame_clock {
                            last = (sequence, sample.capture_time_ns);
                        }
                        ctx.stats.count_received(name, &sample, idle_since, woke);
                        if newest_only {
                            // How old the frame is when its handling starts (both clocks REALTIME).
                            let age = crate::stats::realtime_ns().saturating_sub(sample.capture_time_ns);
                            ctx.stats.push_age(name, sequence, age);
                        }
                        if on_frame_clock {
                            ctx.set_frame_time(sequence, sample.capture_time_ns);
                        }
                        let started = monotonic_ns();
                        let mut sample = sample;
                        sample.port = S::INPUTS[index].name;
                        let handled = stage.on_input(ctx, sample);
                        ctx.stats.process.push(sequence, monotonic_ns() - started);
                        if let Err(e) = handled {
                            ctx.stats.skipped += 1;
                            ctx.error(&format!("input `{name}`, frame {sequence}: skipped: {e:#}"));
                        }
                        // Busy is alive: the heartbeat goes on between handler calls, so only a
                        // single call longer than the liveness timeout reads as hung.
                        ctx.beat();
                    }
                }
            })?;
            more |= receipt.more;
            if receipt.received > 0 {
                progress.last_sample = Instant::now();
                if progress.silent {
                    progress.silent = false;
                    ctx.info(&format!("input `{name}` is back"));
                }
            } else if !progress.ended
                && !input.side
                && !progress.silent
                && progress.last_sample.elapsed() >= upstream_timeout
            {
                progress.silent = true;
                ctx.warn(&format!("input `{name}` (topic `{}`) silent for {upstream_timeout:?}", port.topic()));
            }
        }
        if progress.iter().all(|p| p.ended) {
            if main_ended_at.is_none() {
                // What waits for inputs that will not come goes on now, so the feedback on it
                // can come back.
                if let Err(e) = stage.on_inputs_ended(ctx) {
                    ctx.error(&format!("at the end of the inputs: {e:#}"));
                }
            }
            // Feedback on the last frame may still be on its way back: wait for it, briefly.
            let since = *main_ended_at.get_or_insert_with(Instant::now);
            let streams = || inputs.iter().zip(progress.iter());
            // The last frame: a controller's counter is not one.
            let main_last = streams().filter(|(i, _)| !i.side && i.clock == MessageClock::Frame).filter_map(|(_, p)| p.newest).max();
            let waiting: Vec<&str> = streams()
                .filter(|(i, p)| i.feedback && main_last.is_some_and(|m| p.newest.is_none_or(|n| n < m)))
                .map(|(i, _)| i.port.port())
                .collect();
            if waiting.is_empty() || since.elapsed() >= FEEDBACK_GRACE {
                if !waiting.is_empty() {
                    ctx.warn(&format!("ending without the feedback on the last frame from {waiting:?} ({FEEDBACK_GRACE:?})"));
                }
                ctx.stop_heartbeat();
                end_stage(stage, ctx);
                finish_outputs(ctx, last, upstream_timeout)?;
                return Ok(Ending::EndOfStream);
            }
        }
    }
}

/// How long a stage whose inputs ended waits for feedback on its last frame.
pub const FEEDBACK_GRACE: Duration = Duration::from_secs(2);

fn end_stage<S: Stage>(stage: &mut S, ctx: &mut Context) {
    if let Err(e) = stage.on_end(ctx) {
        ctx.error(&format!("at the end: {e:#}"));
    }
}

/// Sends end-of-stream on every output and waits (bounded) until readers took it, so the
/// last samples are not lost with this process's shared memory.
fn finish_outputs(ctx: &Context, (sequence, time_ns): (u64, u64), timeout: Duration) -> Result<()> {
    for output in ctx.connected() {
        let readers = output.subscriber_count();
        drain_acks(output);
        output.send_end_of_stream(sequence, time_ns)?;
        wait_for_acks(output, readers, timeout)?;
    }
    Ok(())
}

fn drain_acks(output: &dyn OutputPort) -> u64 {
    crate::ports::drain_notifications(output.consumed_listener())
}

/// How often a stage polls its ports even when no wake-up arrived (a lost iceoryx2 wake-up,
/// see `ports::drain_notifications`, costs at most this).
const SAFETY_TICK: Duration = Duration::from_millis(20);

/// Waits until `readers` acknowledgements arrived or `timeout` passed; false on timeout.
fn wait_for_acks(output: &dyn OutputPort, readers: usize, timeout: Duration) -> Result<bool> {
    let mut acks = 0u64;
    let deadline = Instant::now() + timeout;
    while acks < readers as u64 {
        // Every reader gone: nobody is left to acknowledge. (A feedback reader ends once it
        // has the answer to its last frame, without waiting for the end of this stream, so
        // it may leave without acknowledging it.)
        if output.subscriber_count() == 0 {
            return Ok(true);
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(false);
        }
        // In slices, draining after each: a lost wake-up (see `ports::drain_notifications`)
        // must not hold the end of the stream for the whole timeout.
        acks += output
            .consumed_listener()
            .timed_wait(|_| {}, left.min(SAFETY_TICK))
            .map_err(|e| anyhow!("waiting for readers of `{}`: {e:?}", output.topic()))?;
        acks += drain_acks(output);
    }
    Ok(true)
}

/// Waits (bounded) until every output has as many readers as the pipeline declares; true when
/// a termination signal arrived meanwhile.
fn wait_for_readers(ws: &WaitSet<Ipc>, ctx: &mut Context, timeout: Duration, what: &str) -> Result<bool> {
    let pending = |ctx: &Context| -> Vec<String> {
        ctx.connected()
            .filter(|o| o.subscriber_count() < ctx.config.consumers_of(o.topic()))
            .map(|o| o.topic().to_owned())
            .collect()
    };
    if pending(ctx).is_empty() {
        return Ok(false);
    }
    let _poll = ws
        .attach_interval(Duration::from_millis(20))
        .map_err(|e| anyhow!("cannot attach interval: {e:?}"))?;
    let started = Instant::now();
    loop {
        let missing = pending(ctx);
        if missing.is_empty() {
            return Ok(false);
        }
        ctx.beat(); // waiting for a restarting reader is progress
        if started.elapsed() > timeout {
            ctx.warn(&format!("{what} without all readers of {missing:?}"));
            return Ok(false);
        }
        let result = ws
            .wait_and_process_once(|_| {
                // Stale acknowledgements would keep the listeners readable and spin this wait.
                for output in ctx.connected() {
                    drain_acks(output);
                }
                CallbackProgression::Continue
            })
            .map_err(|e| anyhow!("WaitSet failed: {e:?}"))?;
        if is_signal(&result) {
            return Ok(true);
        }
    }
}

fn run_source<S: Stage>(stage: &mut S, ctx: &mut Context, upstream_timeout: Duration) -> Result<Ending> {
    let ws = waitset()?;
    // Frames sent before every reader is connected would be lost (history 0): wait for them.
    if wait_for_readers(&ws, ctx, upstream_timeout, "starting")? {
        end_stage(stage, ctx);
        return Ok(Ending::Signal);
    }

    let mut last = (0u64, 0u64);
    let produce = |stage: &mut S, ctx: &mut Context| -> Result<Option<Produced>> {
        let started = monotonic_ns();
        match stage.produce(ctx) {
            Ok(produced) => {
                if let (Produced::Sent, Some((sequence, _))) = (produced, ctx.last_sent) {
                    ctx.stats.process.push(sequence, monotonic_ns() - started);
                }
                Ok(Some(produced))
            }
            Err(e) => {
                ctx.stats.skipped += 1;
                ctx.error(&format!("{e:#}"));
                Ok(None)
            }
        }
    };
    match stage.pacing() {
        Pacing::Interval(period) => {
            let _tick = ws.attach_interval(period).map_err(|e| anyhow!("cannot attach interval: {e:?}"))?;
            loop {
                let result = ws
                    .wait_and_process_once(|_| CallbackProgression::Continue)
                    .map_err(|e| anyhow!("WaitSet failed: {e:?}"))?;
                ctx.beat();
                if is_signal(&result) {
                    ctx.stop_heartbeat();
                    end_stage(stage, ctx);
                    return Ok(Ending::Signal);
                }
                if let Some(Produced::Exhausted) = produce(stage, ctx)? {
                    break;
                }
                last = ctx.last_sent.unwrap_or(last);
            }
        }
        Pacing::Downstream => {
            let all_outputs = std::rc::Rc::clone(&ctx.outputs);
            let outputs: Vec<&dyn OutputPort> = all_outputs.iter().filter_map(|o| o.as_deref()).collect();
            let _guards = outputs
                .iter()
                .map(|o| {
                    ws.attach_notification(o.consumed_listener())
                        .map_err(|e| anyhow!("cannot wait on readers of `{}`: {e:?}", o.topic()))
                })
                .collect::<Result<Vec<_>>>()?;
            // Wakes the loop when nothing else does: a source with nothing to give (a camera
            // reconnecting) retries, and a reader that died is noticed by its count.
            let _tick = ws
                .attach_interval(SAFETY_TICK)
                .map_err(|e| anyhow!("cannot attach interval: {e:?}"))?;
            // Per output: acknowledgements still owed for the sample in flight.
            let mut owed: Vec<u64> = vec![0; outputs.len()];
            // When the sample in flight was sent or a reader last acknowledged it; the time
            // is ours, not a WaitSet deadline's (a lost wake-up would fake a silent reader).
            let mut progress = Instant::now();
            loop {
                if owed.iter().all(|&n| n == 0) {
                    // A reader that is restarting would miss what is sent now: wait for it.
                    if wait_for_readers(&ws, ctx, upstream_timeout, "going on")? {
                        end_stage(stage, ctx);
                        return Ok(Ending::Signal);
                    }
                    let readers: Vec<u64> = outputs.iter().map(|o| o.subscriber_count() as u64).collect();
                    let produced = produce(stage, ctx)?;
                    last = ctx.last_sent.unwrap_or(last);
                    match produced {
                        Some(Produced::Exhausted) => break,
                        Some(Produced::Sent) => {
                            owed = readers;
                            progress = Instant::now();
                            if owed.iter().all(|&n| n == 0) {
                                continue; // nobody reads this topic: nothing to wait for
                            }
                        }
                        Some(Produced::Nothing) | None => {} // wait for the next tick
                    }
                }
                let result = ws
                    .wait_and_process_once(|_| CallbackProgression::Continue)
                    .map_err(|e| anyhow!("WaitSet failed: {e:?}"))?;
                ctx.beat();
                if is_signal(&result) {
                    ctx.stop_heartbeat();
                    end_stage(stage, ctx);
                    return Ok(Ending::Signal);
                }
                // Whatever woke the loop, take every acknowledgement that arrived.
                for (n, output) in owed.iter_mut().zip(outputs.iter()) {
                    let acks = drain_acks(*output);
                    if acks > 0 {
                        progress = Instant::now();
                    }
                    *n = n.saturating_sub(acks);
                }
                // A reader that died owes nothing.
                for (n, output) in owed.iter_mut().zip(outputs.iter()) {
                    *n = (*n).min(output.subscriber_count() as u64);
                }
                if owed.iter().any(|&n| n > 0) && progress.elapsed() >= upstream_timeout {
                    ctx.warn(&format!("a reader did not take frame {} within {upstream_timeout:?}; going on", last.0));
                    owed.iter_mut().for_each(|n| *n = 0);
                }
            }
        }
    }
    ctx.stop_heartbeat();
    // A source flushes what it holds (its image log) before end of stream goes downstream,
    // as a filter does.
    end_stage(stage, ctx);
    finish_outputs(ctx, last, upstream_timeout)?;
    Ok(Ending::EndOfStream)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn args_parse() {
        let a = StageArgs::parse(
            ["--config", "p.toml", "--stage", "detect", "--run-id", "r1", "--attempt", "2"]
                .map(String::from),
        )
        .unwrap();
        assert_eq!(a.stage, "detect");
        assert_eq!(a.attempt, 2);
        assert!(!a.check_config);
        assert!(StageArgs::parse(["--stage", "x"].map(String::from)).is_err());
        assert!(StageArgs::parse(["--bogus"].map(String::from)).is_err());
    }

    #[test]
    fn skipped_frames_are_the_gaps_and_the_passed_over() {
        let mut skips = SkipCount::default();
        // The first frame taken: nothing before it is counted (a restart starts mid-stream).
        assert!(skips.at(5, false, false).is_empty());
        assert!(skips.at(6, false, false).is_empty());
        // 7 and 8 were overwritten in the queue, 9 is passed over for 10.
        assert_eq!(skips.at(9, true, false), 7..10);
        assert!(skips.at(10, false, false).is_empty());
        // End of stream repeats the last frame's sequence: 11 and 12 never came out.
        assert_eq!(skips.at(12, false, true), 11..13);
        let mut all_taken = SkipCount::default();
        for (sequence, end) in [(0, false), (1, false), (1, true)] {
            assert!(all_taken.at(sequence, false, end).is_empty());
        }
        // A sequence that goes back (it cannot on one stream) counts nothing, and the count
        // goes on from the newest.
        assert!(all_taken.at(0, false, false).is_empty());
        assert_eq!(all_taken.at(3, false, false), 2..3);
        // The very first frame passed over counts.
        assert_eq!(SkipCount::default().at(4, true, false), 4..5);
    }

    #[test]
    fn ports_declare_their_delivery() {
        assert_eq!(PortSpec::frames("frames").delivery, Delivery::Newest);
        assert_eq!(PortSpec::frames("frames").every_sample().delivery, Delivery::Every);
        let message = PortSpec::message::<sgloc_msgs::MarkerDetections>("detections");
        assert_eq!(message.delivery, Delivery::Every);
        assert_eq!(message.newest_only().side().delivery, Delivery::Newest);
    }

    #[test]
    fn restart_recordings_do_not_overwrite() {
        let dir = Path::new("rec/run1");
        assert_eq!(recording_path(dir, "detect", 0), dir.join("detect.rrd"));
        assert_eq!(recording_path(dir, "detect", 1), dir.join("detect.restart1.rrd"));
    }

    #[test]
    fn run_ids_are_dated() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(20_801), (2026, 12, 14));
        let id = new_run_id();
        assert!(id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-'), "{id}");
    }
}
