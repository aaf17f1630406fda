//! Capture stage: reads frames from a source and publishes each one, written once into a
//! loaned iceoryx2 sample, on the `frames` output. Frames also go to Rerun as JPEG.
//!
//! The stage is generic over its simulation: the plant's `sgloc-capture` is
//! `Capture<NoSimulation>` (cameras, streams, files; no simulator linked), and the simulator's
//! camera (`sgloc-sim-camera`, in `sim/`) is the same stage with a `sim:` source, which also
//! publishes each frame's `GroundTruth` on the optional `truth` output that only scoring sinks
//! read.
//!
//! Sequence numbers never repeat within a run: a file, video or `sim:` source numbers each
//! frame by its place in the play order, and a restarted capture resumes after the last frame
//! it published (kept in `<run>/<stage>.cursor`); a camera continues from that number.

pub mod source;
pub mod stream_clock;

use anyhow::{anyhow, Context as _, Result};
use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use serde::Deserialize;
use sgloc_msgs::{FrameHeader, GroundTruth, PixelFormat};
use sgloc_runtime::cursor::{Cursor, CursorState};
use sgloc_runtime::stage_api::{
    Context, FieldError, FrameSender, FramesOut, Output, Outputs, Pacing, PipelineConfig, PortSpec,
    Produced, Sender, Source, Stage,
};

pub const FRAMES: FramesOut = FramesOut::new("frames");
/// What only the simulator knows, for the scoring sink (a `sim:` source only).
pub const TRUTH: Output<GroundTruth> = Output::new("truth");
use source::{FrameSource, Next, OpenSession, SourceSpec};
use std::path::Path;
use std::time::Duration;

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum PixelFormatParam {
    #[default]
    Gray,
    Bgr,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum ImageLogMode {
    /// JPEG-encoded (small recordings).
    #[default]
    Jpeg,
    /// Uncompressed pixels.
    Raw,
    Off,
}

fn default_log_image_max_hz() -> f64 {
    0.4
}

fn default_repeat() -> u32 {
    1
}
fn default_quality() -> i32 {
    85
}
fn default_every() -> u64 {
    1
}
fn default_preload_max_mb() -> usize {
    4096
}
fn default_retry_ms() -> u64 {
    1_000
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureParams {
    /// `dir:PATH`, `dir:GLOB`, `video:FILE`, `sim:SCENARIO.toml`, `camera:N`,
    /// `camera:/dev/videoN`, or a stream URL.
    pub source: String,
    /// Frames per second; 0 sends each frame as soon as every reader took the last one. A
    /// `sim:` source always runs on its world's clock: at this rate (the simulated world runs
    /// faster or slower than real time to match), or at 0 at the scenario's own frame interval.
    #[serde(default)]
    pub rate_hz: f64,
    #[serde(default)]
    pub pixel_format: PixelFormatParam,
    /// Plays of a finite source (dir, video).
    #[serde(default = "default_repeat")]
    pub repeat: u32,
    #[serde(default)]
    pub camera_id: u32,
    #[serde(default)]
    pub log_image: ImageLogMode,
    #[serde(default = "default_quality")]
    pub log_jpeg_quality: i32,
    /// Log every n-th frame's image (all frames are published regardless).
    #[serde(default = "default_every")]
    pub log_every_n: u64,
    /// At most this many images a second into the recording, by capture time (0: no limit).
    /// The default keeps a 30 frames/s 2560x1440 session's recording under 2 GB an hour (a
    /// 2560x1440 JPEG at quality 85 of the simulated frames is about 0.9 MB).
    #[serde(default = "default_log_image_max_hz")]
    pub log_image_max_hz: f64,
    /// Bytes of the largest frame the shared-memory pool is laid out for (larger ones grow
    /// it). Unset: the source's own frame size where it says (a sim scenario, a video, a
    /// preloaded play), else 2560x1440 grey.
    #[serde(default)]
    pub max_frame_bytes: Option<usize>,
    /// Decode one play of a finite source into memory before the first frame goes out, so
    /// frames can go out faster than they decode (`sgloc bench`, soaks).
    #[serde(default)]
    pub preload: bool,
    /// Largest preload, MB of pixels.
    #[serde(default = "default_preload_max_mb")]
    pub preload_max_mb: usize,
    /// Longest delay between attempts to reopen a vanished camera or stream; attempts start
    /// 100 ms apart and double up to it (1 s unless set).
    #[serde(default = "default_retry_ms")]
    pub reconnect_ms: u64,
    /// A live source's camera latency from exposure to sending the frame, ms: its frames are
    /// stamped on the stream's own clock, mapped to the host's by the quickest arrival, less
    /// this (see `stream_clock`). From the camera's data sheet or a measurement (film a clock).
    #[serde(default)]
    pub stream_latency_ms: f64,
    /// How an `rtsp://` stream is carried: `tcp` (no frame torn by a lost packet) or `udp`.
    /// `OPENCV_FFMPEG_CAPTURE_OPTIONS` in the environment, if set, is used instead.
    #[serde(default)]
    pub rtsp_transport: RtspTransport,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RtspTransport {
    #[default]
    Tcp,
    Udp,
}

/// What a capture binary can play besides cameras, streams and files.
pub trait Simulation: 'static {
    /// The stage's outputs (a simulation adds the truth).
    const OUTPUTS: &'static [PortSpec];
    /// The senders of `OUTPUTS`.
    type Outputs: CaptureOutputs;
    /// Opens a `sim:` scenario (`None`: this build has no simulator).
    const SESSIONS: Option<OpenSession>;
    /// Checks a `sim:` scenario before anything starts.
    fn check(scenario: &Path) -> Result<()>;
}

/// What a capture sends through: its frames, and a simulation's truth.
pub trait CaptureOutputs: Outputs {
    fn frames(&self) -> &FrameSender;
    /// `None`: no truth in this build, or nobody reads it.
    fn truth(&self) -> Option<&Sender<GroundTruth>>;
}

sgloc_runtime::outputs! {
    /// The plant's capture sends frames only.
    pub struct FramesOnly {
        frames(FRAMES): FrameSender,
    }
}

impl CaptureOutputs for FramesOnly {
    fn frames(&self) -> &FrameSender {
        &self.frames
    }
    fn truth(&self) -> Option<&Sender<GroundTruth>> {
        None
    }
}

/// The plant's capture: no simulator.
pub struct NoSimulation;

impl Simulation for NoSimulation {
    const OUTPUTS: &'static [PortSpec] = &[FRAMES.spec()];
    type Outputs = FramesOnly;
    const SESSIONS: Option<OpenSession> = None;
    fn check(_: &Path) -> Result<()> {
        Err(anyhow!(source::NO_SIMULATOR))
    }
}

pub struct Capture<W: Simulation = NoSimulation> {
    _simulation: std::marker::PhantomData<W>,
    params: CaptureParams,
    source: FrameSource,
    format: PixelFormat,
    /// Next sequence number of a live source (finite sources number by play position).
    live_sequence: u64,
    cursor: Cursor,
    /// BGR -> grey conversion target for video frames, reused between frames.
    converted: Mat,
    /// Encodes and records the logged images off the frame's path.
    image_log: Option<ImageLog>,
    /// A `sim:` source's world: frames are exposed on its schedule (see
    /// `sgloc_runtime::world_clock`); `epoch_ns` is 0 until the first frame goes out.
    world: Option<sgloc_runtime::world_clock::WorldClock>,
    /// Capture time of the last frame whose image went into the recording.
    last_image_ns: Option<u64>,
    /// A live source's frames on the host's clock.
    stream_clock: stream_clock::StreamClock,
    /// Live frames stamped at their arrival (no stream time).
    arrival_stamps: u64,
    /// Frames of the current connection's backlog not sent.
    backlog: u64,
    /// Live frames not sent because their stream time did not move on.
    repeated: u64,
}

/// The image log's worker: a logged frame is copied to it (into a buffer it hands back), and it
/// encodes and records the image on its own thread, at the background share, so a 20 ms
/// JPEG encode at 2560x1440 does not delay the frame. Up to `QUEUED` images wait for it; beyond
/// that the capture waits too (an image is never left out of the recording), and lifts the
/// worker to nice 0 while it waits (where the process may), so a machine busy with other work
/// holds the capture no longer than one encode at a normal share. Only the
/// capture's thread changes the worker's class, so a lift is never undone during its wait.
struct ImageLog {
    to_worker: Option<std::sync::mpsc::SyncSender<(u64, u64, Mat)>>,
    spare: std::sync::mpsc::Receiver<Mat>,
    worker: Option<std::thread::JoinHandle<Result<()>>>,
    /// The worker's thread id, once it runs (0 before).
    worker_tid: std::sync::Arc<std::sync::atomic::AtomicI32>,
    /// Times the capture waited for the worker (it was `QUEUED` images behind).
    waited: u64,
    /// Images handed to the worker.
    offered: u64,
}

const QUEUED: usize = 2;

impl ImageLog {
    fn start(
        rec: rerun::RecordingStream,
        mode: ImageLogMode,
        quality: i32,
        format: PixelFormat,
    ) -> Result<Self> {
        let (to_worker, jobs) = std::sync::mpsc::sync_channel::<(u64, u64, Mat)>(QUEUED);
        let (give_back, spare) = std::sync::mpsc::channel();
        let worker_tid = std::sync::Arc::new(std::sync::atomic::AtomicI32::new(0));
        let tid = worker_tid.clone();
        let worker =
            std::thread::Builder::new()
                .name("image-log".into())
                .spawn(move || -> Result<()> {
                    // Known before it is lowered: lowered first, it could be starved before the
                    // capture could ever lift it.
                    tid.store(
                        sgloc_runtime::background::this_thread_id(),
                        std::sync::atomic::Ordering::Release,
                    );
                    sgloc_runtime::background::lower_this_thread();
                    for (sequence, capture_time_ns, frame) in jobs {
                        // Rerun's time is per thread: this image on its frame's place on the timelines.
                        rec.set_time_sequence("frame", sequence as i64);
                        rec.set_timestamp_nanos_since_epoch("capture_time", capture_time_ns as i64);
                        log_image(&rec, mode, quality, format, &frame)?;
                        let _ = give_back.send(frame);
                    }
                    Ok(())
                })?;
        Ok(Self {
            to_worker: Some(to_worker),
            spare,
            worker: Some(worker),
            worker_tid,
            waited: 0,
            offered: 0,
        })
    }

    /// Hands a copy of `frame` to the worker (waiting if it is `QUEUED` images behind).
    fn offer(&mut self, sequence: u64, capture_time_ns: u64, frame: &Mat) -> Result<()> {
        let mut buffer = self.spare.try_recv().unwrap_or_default();
        frame.copy_to(&mut buffer)?;
        self.offered += 1;
        let sender = self
            .to_worker
            .as_ref()
            .ok_or_else(|| anyhow!("the image log is stopped"))?;
        let job = match sender.try_send((sequence, capture_time_ns, buffer)) {
            Ok(()) => return Ok(()),
            Err(std::sync::mpsc::TrySendError::Full(job)) => job,
            Err(std::sync::mpsc::TrySendError::Disconnected(_)) => return self.stop(),
        };
        self.waited += 1;
        let tid = self.worker_tid.load(std::sync::atomic::Ordering::Acquire);
        let lifted = tid != 0 && sgloc_runtime::background::lift(tid);
        let sent = sender.send(job);
        if lifted {
            sgloc_runtime::background::lower(tid);
        }
        if sent.is_err() {
            return self.stop();
        }
        Ok(())
    }

    /// Waits for the last image (the worker lifted for good); the worker's error, if it
    /// stopped on one.
    fn stop(&mut self) -> Result<()> {
        self.to_worker = None;
        let tid = self.worker_tid.load(std::sync::atomic::Ordering::Acquire);
        if tid != 0 && self.worker.is_some() {
            sgloc_runtime::background::lift(tid);
        }
        match self.worker.take().map(|w| w.join()) {
            Some(Ok(result)) => result.context("the image log failed"),
            Some(Err(_)) => Err(anyhow!("the image log's thread panicked")),
            None => Ok(()),
        }
    }
}

impl Drop for ImageLog {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

pub use sgloc_runtime::cursor::cursor_path;

/// The next sequence number a restarted capture must use (0 on a first start).
pub fn read_cursor(path: &Path) -> Result<u64> {
    Ok(sgloc_runtime::cursor::read(path)?.map_or(0, |c| c.next_sequence))
}

impl<W: Simulation> Stage for Capture<W> {
    type Params = CaptureParams;
    type Outputs = W::Outputs;
    const INPUTS: &'static [PortSpec] = &[];
    const OUTPUTS: &'static [PortSpec] = W::OUTPUTS;

    fn validate(p: &CaptureParams, config: &PipelineConfig) -> Result<(), FieldError> {
        let spec =
            SourceSpec::parse(&p.source).map_err(|e| FieldError::new("source", e.to_string()))?;
        match spec.resolved(&config.resolve("")) {
            SourceSpec::Dir(d) => {
                source::list_images(&d).map_err(|e| FieldError::new("source", format!("{e:#}")))?;
            }
            SourceSpec::Video(f) if !std::path::Path::new(&f).is_file() => {
                return Err(FieldError::new(
                    "source",
                    format!("video file {f} does not exist"),
                ));
            }
            SourceSpec::Sim(f) => {
                W::check(Path::new(&f)).map_err(|e| FieldError::new("source", format!("{e:#}")))?
            }
            _ => {}
        }
        if !(p.rate_hz >= 0.0 && p.rate_hz.is_finite()) {
            return Err(FieldError::new(
                "rate_hz",
                "must be a finite number >= 0 (0: as fast as readers take frames)",
            ));
        }
        if !(0..=100).contains(&p.log_jpeg_quality) {
            return Err(FieldError::new("log_jpeg_quality", "must be 0..=100"));
        }
        if p.log_every_n == 0 {
            return Err(FieldError::new("log_every_n", "must be >= 1"));
        }
        if !(p.log_image_max_hz.is_finite() && p.log_image_max_hz >= 0.0) {
            return Err(FieldError::new(
                "log_image_max_hz",
                "must be >= 0 (0: no limit)",
            ));
        }
        if p.max_frame_bytes == Some(0) {
            return Err(FieldError::new(
                "max_frame_bytes",
                "must be > 0 (or left out)",
            ));
        }
        if p.repeat == 0 {
            return Err(FieldError::new("repeat", "must be >= 1"));
        }
        Ok(())
    }

    fn on_end(&mut self, ctx: &mut Context, _: &W::Outputs) -> Result<()> {
        if let Some(mut log) = self.image_log.take() {
            log.stop()?;
            ctx.info(&format!(
                "the image log recorded {} images; the frame path waited for it {} times ({QUEUED} images behind)",
                log.offered, log.waited
            ));
        }
        Ok(())
    }

    fn new(params: CaptureParams, ctx: &mut Context) -> Result<Self> {
        let spec = SourceSpec::parse(&params.source)?.resolved(&ctx.config.resolve(""));
        let colour = params.pixel_format == PixelFormatParam::Bgr;
        if matches!(spec, SourceSpec::Url(_)) {
            const OPTIONS: &str = "OPENCV_FFMPEG_CAPTURE_OPTIONS";
            match std::env::var(OPTIONS) {
                Ok(v) => ctx.info(&format!("{OPTIONS}={v} from the environment")),
                // Read by OpenCV when the stream opens; set before any other thread reads it.
                Err(_) => std::env::set_var(
                    OPTIONS,
                    if params.rtsp_transport == RtspTransport::Tcp {
                        "rtsp_transport;tcp"
                    } else {
                        "rtsp_transport;udp"
                    },
                ),
            }
        }
        let mut source = FrameSource::open(
            &spec,
            colour,
            params.repeat,
            Duration::from_millis(params.reconnect_ms),
            W::SESSIONS,
        )?;
        let mut world = source.sim_frame_interval_ns().map(|interval_ns| {
            sgloc_runtime::world_clock::WorldClock {
                epoch_ns: 0,
                period_ns: if params.rate_hz > 0.0 {
                    (1e9 / params.rate_hz) as u64
                } else {
                    interval_ns
                },
                frames_per_play: source.play_length().unwrap_or(0) as u32,
                plays: params.repeat.max(1),
            }
        });
        if world.is_some() && !params.preload {
            // The world's clock cannot wait for a render: every frame is rendered (or found in
            // the cache) before the first one goes out.
            let started = std::time::Instant::now();
            ctx.info(
                "rendering the session's frames not in the cache before starting the world's clock",
            );
            let rendered = source.render_all()?;
            if rendered > 0 {
                ctx.info(&format!(
                    "rendered {rendered} frames in {:.1} s before starting the world's clock",
                    started.elapsed().as_secs_f64()
                ));
            }
        }
        if params.preload {
            let started = std::time::Instant::now();
            source.preload(params.preload_max_mb << 20)?;
            ctx.info(&format!(
                "preloaded {} frames in {:.1} s",
                source.play_length().unwrap_or(0),
                started.elapsed().as_secs_f64()
            ));
        }
        ctx.info(&format!(
            "source {spec:?}, {:?}, rate {} Hz",
            params.pixel_format, params.rate_hz
        ));
        let format = if colour {
            PixelFormat::Bgr8
        } else {
            PixelFormat::Gray8
        };
        let cursor_file = cursor_path(&ctx.run_dir, &ctx.stage);
        let next_sequence = if ctx.attempt > 0 {
            read_cursor(&cursor_file)?
        } else {
            0
        };
        let cursor = Cursor::open(&cursor_file)?;
        let mut next_sequence = next_sequence;
        if let Some(w) = world.as_mut() {
            if let Some(saved) = sgloc_runtime::world_clock::WorldClock::read(&ctx.run_dir)? {
                // Restarted: the world went on meanwhile, as a camera's would; the frames
                // exposed while the capture was down are lost.
                *w = saved;
                let now = w.next_frame_at(now_ns());
                if now > next_sequence {
                    ctx.warn(&format!("restarted: the simulated world is at frame {now}; frames {next_sequence}..{now} were exposed while the capture was down"));
                    next_sequence = now;
                }
            }
        }
        if next_sequence > 0 {
            if source.is_live() {
                ctx.info(&format!(
                    "restarted: the camera continues at frame {next_sequence}"
                ));
            } else if source.seek(next_sequence)? {
                ctx.info(&format!(
                    "restarted: resuming the source after frame {}",
                    next_sequence - 1
                ));
            } else {
                ctx.info(&format!(
                    "restarted: the source had already ended (next frame {next_sequence})"
                ));
            }
        }
        let image_log = match params.log_image {
            ImageLogMode::Off => None,
            mode => Some(ImageLog::start(
                ctx.rec.clone(),
                mode,
                params.log_jpeg_quality,
                format,
            )?),
        };
        let stream_clock = stream_clock::StreamClock::new(params.stream_latency_ms);
        Ok(Self {
            _simulation: std::marker::PhantomData,
            params,
            source,
            format,
            live_sequence: next_sequence,
            cursor,
            converted: Mat::default(),
            image_log,
            last_image_ns: None,
            world,
            stream_clock,
            arrival_stamps: 0,
            backlog: 0,
            repeated: 0,
        })
    }
}

impl<W: Simulation> Source for Capture<W> {
    fn pacing(&self) -> Pacing {
        if let Some(w) = &self.world {
            Pacing::Interval(Duration::from_nanos(w.period_ns))
        } else if self.params.rate_hz > 0.0 {
            Pacing::Interval(Duration::from_secs_f64(1.0 / self.params.rate_hz))
        } else {
            Pacing::Downstream
        }
    }

    fn max_frame_bytes(&self) -> usize {
        self.params
            .max_frame_bytes
            .or_else(|| self.source.frame_bytes_hint())
            .unwrap_or(sgloc_runtime::ports::DEFAULT_MAX_FRAME_BYTES)
    }

    fn produce(&mut self, ctx: &mut Context, out: &W::Outputs) -> Result<Produced> {
        let what = self.source.describe_next();
        let position = self.source.position();
        let frame = match self.source.next_frame() {
            Next::Frame(frame) => frame,
            Next::Waiting => return Ok(Produced::Nothing),
            Next::Exhausted => return Ok(Produced::Exhausted),
            Next::Failed(e) => {
                ctx.error(&format!("frame from {what} skipped: {e:#}"));
                return Ok(Produced::Nothing);
            }
        };
        let arrival_ns = now_ns();
        if self.source.first_after_open {
            self.stream_clock.reset();
            if matches!(self.source.spec(), Some(SourceSpec::Url(_))) {
                // FFmpeg's first frame after opening a stream was decoded while probing it,
                // before the stream's timing was known: its time is not its exposure's.
                ctx.info(&format!(
                    "{what}: connected; its first frame (probed, of unknown time) is not sent"
                ));
                return Ok(Produced::Nothing);
            }
        }
        // A live frame's exposure, from the stream's clock (a sim: source has its world's).
        let live_stamp = (self.source.is_live() && self.world.is_none()).then(|| {
            self.stream_clock
                .stamp(self.source.last_stream_ms, arrival_ns)
        });
        if live_stamp == Some(stream_clock::Stamp::Backlog) {
            self.backlog += 1;
            return Ok(Produced::Nothing);
        }
        if live_stamp == Some(stream_clock::Stamp::Repeated) {
            self.repeated += 1;
            let _ = ctx.rec.log(
                "capture/repeated_frames",
                &rerun::Scalars::single(self.repeated as f64),
            );
            if self.repeated.is_power_of_two() {
                ctx.warn(&format!("{what}: a frame whose stream time repeats the last one's is not sent ({} so far)", self.repeated));
            }
            return Ok(Produced::Nothing);
        }
        if live_stamp.is_some() && self.backlog > 0 {
            ctx.info(&format!("{what}: live; {} frames read from the connection's backlog not sent (their exposure is not known)", self.backlog));
            self.backlog = 0;
        }
        let frame = self.convert_format(frame)?;
        let sequence = if self.source.is_live() {
            self.live_sequence += 1;
            self.live_sequence - 1
        } else {
            position
        };
        let capture_time_ns = match self.world.as_mut() {
            Some(w) => {
                if w.epoch_ns == 0 {
                    // The world starts with its first frame, and the controller reads when.
                    w.epoch_ns = now_ns().saturating_sub(sequence * w.period_ns);
                    w.write(&ctx.run_dir)?;
                }
                // No camera delivers a frame before it is exposed. The pacing ticks from before
                // the first frame was read, so a frame read faster than the first one would go
                // out early and wait downstream for a controller reading of its future.
                let exposure = w.exposure_ns(sequence);
                let early_ns = exposure.saturating_sub(now_ns()).min(w.period_ns);
                if early_ns > 0 {
                    std::thread::sleep(Duration::from_nanos(early_ns));
                }
                exposure
            }
            None => match live_stamp {
                Some(stamp) => {
                    let _ = ctx.rec.log(
                        "capture/stream_delay_ms",
                        &rerun::Scalars::single((arrival_ns as f64 - stamp.ns() as f64) / 1e6),
                    );
                    if let stream_clock::Stamp::Arrival(_) = stamp {
                        self.arrival_stamps += 1;
                        if self.arrival_stamps.is_power_of_two() {
                            ctx.warn(&format!("frame {sequence}: no stream time: stamped at its arrival ({} frames so far)", self.arrival_stamps));
                        }
                    }
                    stamp.ns()
                }
                None => arrival_ns,
            },
        };
        let (rows, cols) = (frame.rows(), frame.cols());
        let stride = cols as usize * self.format.bytes_per_pixel() as usize;
        let header = FrameHeader {
            sequence,
            capture_time_ns,
            published_ns: 0, // the runtime stamps it as it sends
            width_px: cols as u32,
            height_px: rows as u32,
            stride_bytes: stride as u32,
            pixel_format: self.format as u32,
            camera_id: self.params.camera_id,
            flags: 0,
        };
        ctx.set_frame_time(sequence, capture_time_ns);
        // The number is claimed before anything goes out: a capture killed mid-send restarts
        // after it (at worst a gap on the timeline, never the same number twice).
        let total = self
            .source
            .play_length()
            .map(|n| n * self.params.repeat.max(1) as u64);
        self.cursor.write(CursorState {
            next_sequence: sequence + 1,
            total_frames: total,
        })?;
        // The truth goes out first, so a scoring sink has it when the frame's results arrive.
        if let (Some(truth), Some(truth_out)) = (self.source.last_truth.take(), out.truth()) {
            ctx.send(
                truth_out,
                &GroundTruth {
                    sequence,
                    capture_time_ns,
                    ..truth
                },
            )?;
        }
        ctx.send_frame(out.frames(), header, stride * rows as usize, |bytes| {
            // A Mat header over the loaned shared memory: copy_to writes every byte once.
            let mut target = unsafe {
                Mat::new_rows_cols_with_data_unsafe(
                    rows,
                    cols,
                    frame.typ(),
                    bytes.as_mut_ptr().cast(),
                    stride,
                )?
            };
            frame.copy_to(&mut target)?;
            Ok(())
        })?;
        let min_gap_ns = if self.params.log_image_max_hz > 0.0 {
            (1e9 / self.params.log_image_max_hz) as u64
        } else {
            0
        };
        let due = sequence.is_multiple_of(self.params.log_every_n)
            && self
                .last_image_ns
                .is_none_or(|last| capture_time_ns.saturating_sub(last) >= min_gap_ns);
        if let Some(log) = self.image_log.as_mut().filter(|_| due) {
            log.offer(sequence, capture_time_ns, &frame)?;
            self.last_image_ns = Some(capture_time_ns);
        }
        let _ = ctx.rec.log(
            "capture/source",
            &rerun::TextLog::new(what).with_level(rerun::TextLogLevel::DEBUG),
        );
        if self.source.rendered() > 0 {
            let _ = ctx.rec.log(
                "capture/sim_frames_rendered",
                &rerun::Scalars::single(self.source.rendered() as f64),
            );
        }
        Ok(Produced::Sent)
    }
}

impl<W: Simulation> Capture<W> {
    /// Brings a decoded or captured frame to the configured pixel format.
    fn convert_format(&mut self, frame: Mat) -> Result<Mat> {
        let wanted = if self.format == PixelFormat::Bgr8 {
            3
        } else {
            1
        };
        let code = match (frame.channels(), wanted) {
            (c, w) if c == w => return Ok(frame),
            (3, 1) => imgproc::COLOR_BGR2GRAY,
            (4, 1) => imgproc::COLOR_BGRA2GRAY,
            (1, 3) => imgproc::COLOR_GRAY2BGR,
            (4, 3) => imgproc::COLOR_BGRA2BGR,
            (c, _) => return Err(anyhow!("frame with {c} channels cannot be converted")),
        };
        imgproc::cvt_color_def(&frame, &mut self.converted, code)?;
        Ok(std::mem::take(&mut self.converted))
    }
}

/// One frame's image into the recording, as `log_image` says.
fn log_image(
    rec: &rerun::RecordingStream,
    mode: ImageLogMode,
    quality: i32,
    format: PixelFormat,
    frame: &Mat,
) -> Result<()> {
    match mode {
        ImageLogMode::Off => Ok(()),
        ImageLogMode::Jpeg => {
            let mut jpeg = Vector::<u8>::new();
            let quality = Vector::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, quality]);
            imgcodecs::imencode(".jpg", frame, &mut jpeg, &quality)?;
            rec.log(
                "camera/image",
                &rerun::EncodedImage::from_file_contents(jpeg.to_vec())
                    .with_media_type(rerun::MediaType::JPEG),
            )?;
            Ok(())
        }
        ImageLogMode::Raw => {
            let (w, h) = (frame.cols() as u32, frame.rows() as u32);
            let bytes = frame.data_bytes()?.to_vec();
            let image = if format == PixelFormat::Bgr8 {
                rerun::Image::from_color_model_and_bytes(
                    bytes,
                    [w, h],
                    rerun::ColorModel::BGR,
                    rerun::ChannelDatatype::U8,
                )
            } else {
                rerun::Image::from_l8(bytes, [w, h])
            };
            rec.log("camera/image", &image)?;
            Ok(())
        }
    }
}

pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    /// The image log's worker runs at the background share. When it is behind, the capture waits for
    /// it; a machine kept busy by other normal work must not hold the capture there (it would
    /// miss its heartbeat and be killed for a hang, again and again): it lifts the worker.
    #[test]
    fn a_busy_machine_does_not_hold_the_capture_behind_its_image_log() {
        // Every core busy with normal-class work (whatever class the test runs in).
        let stop = Arc::new(AtomicBool::new(false));
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        let hogs: Vec<_> = (0..cores)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    sgloc_runtime::background::lift(sgloc_runtime::background::this_thread_id());
                    let mut x = 0u64;
                    while !stop.load(Ordering::Relaxed) {
                        x = std::hint::black_box(
                            x.wrapping_mul(6364136223846793005).wrapping_add(1),
                        );
                    }
                })
            })
            .collect();
        let frame = Mat::new_rows_cols_with_default(
            1440,
            2560,
            opencv::core::CV_8UC1,
            opencv::core::Scalar::all(128.0),
        )
        .unwrap();
        let (done, finished) = std::sync::mpsc::channel();
        let capture = std::thread::spawn(move || {
            // A capture in the normal class (the test may run below it), whose threads (the
            // recording's, the worker before it lowers itself) start there too.
            sgloc_runtime::background::lift(sgloc_runtime::background::this_thread_id());
            let (rec, _storage) = rerun::RecordingStreamBuilder::new("capture-test")
                .memory()
                .unwrap();
            let mut log = ImageLog::start(rec, ImageLogMode::Jpeg, 85, PixelFormat::Gray8).unwrap();
            let mut longest = Duration::ZERO;
            for i in 0..(2 * QUEUED as u64 + 4) {
                let started = std::time::Instant::now();
                log.offer(i, i, &frame).unwrap();
                longest = longest.max(started.elapsed());
            }
            let waited = log.waited;
            log.stop().unwrap();
            let _ = done.send((waited, longest));
        });
        let result = finished.recv_timeout(Duration::from_secs(120));
        stop.store(true, Ordering::Relaxed);
        for h in hogs {
            h.join().unwrap();
        }
        let (waited, longest) =
            result.expect("the capture was held behind its image log for minutes");
        capture.join().unwrap();
        assert!(
            waited > 0,
            "the capture never got ahead of its image log: nothing was checked"
        );
        // A starved worker holds it for seconds an image (its class's share of a busy core);
        // lifted, one encode at a normal share. A second is the liveness deadline the fault
        // tests run with, far beyond an encode.
        assert!(
            longest < Duration::from_secs(1),
            "the capture waited {longest:?} for its image log"
        );
    }
}
