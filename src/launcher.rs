//! `sgloc run`: validates the whole pipeline, starts one OS process per stage, reaps and
//! restarts them by policy, and stops them all on Ctrl-C or when the source is exhausted.

use anyhow::{anyhow, bail, Context as _, Result};
use sgloc_runtime::stage::{heartbeat_path, StageDescription};
use sgloc_runtime::{ConfigError, PipelineConfig, RestartMode, StageSection};
use std::collections::BTreeMap;
use std::io::Read;
use std::os::unix::net::UnixStream;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

/// A line on stderr in one write: the stages write to the same stderr, and `eprintln!`
/// writes its pieces apart, so a stage's line could land inside one of the launcher's.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let line = format!("{}\n", format_args!($($arg)*));
        let _ = std::io::stderr().lock().write_all(line.as_bytes());
    }};
}

/// Validates every stage's section the one way any stage is checked: its executable is run with
/// `--check-config` (the contract every stage binary honours), so a built-in stage is swapped
/// exactly as a user's own is. The stages are checked in parallel.
pub fn validate(config: &PipelineConfig) -> Result<(), ConfigError> {
    // The run's site once, before any stage reads it.
    sgloc_domain::site::site_of(config)
        .map_err(|e| ConfigError::new(&config.path, None, Some(&e.field), e.message))?;
    let results: Vec<Result<Option<StageDescription>, ConfigError>> = std::thread::scope(|scope| {
        let checks: Vec<_> = config
            .stages
            .iter()
            .map(|(name, section)| {
                scope.spawn(move || {
                    check_stage(config, name, section)?;
                    Ok(describe_stage(config, name, section))
                })
            })
            .collect();
        checks
            .into_iter()
            .map(|c| c.join().expect("config check thread"))
            .collect()
    });
    let mut described = BTreeMap::new();
    for (name, result) in config.stages.keys().zip(results) {
        if let Some(d) = result? {
            described.insert(name.as_str(), d);
        }
    }
    check_topic_types(config, &described)
}

/// The stage's ports from `EXE --describe`; `None` (with a warning) for a binary that does not
/// answer it: its topics' types are then not checked.
fn describe_stage(
    config: &PipelineConfig,
    name: &str,
    section: &StageSection,
) -> Option<StageDescription> {
    let exe = resolve_exe(config, &section.exe).ok()?;
    let out = Command::new(&exe).arg("--describe").output().ok();
    match out
        .filter(|o| o.status.success())
        .and_then(|o| serde_json::from_slice::<StageDescription>(&o.stdout).ok())
    {
        Some(d) => Some(d),
        None => {
            say!("sgloc: WARN: stage `{name}` ({}) does not answer --describe: the types on its topics are not checked", exe.display());
            None
        }
    }
}

/// Every topic's writer and readers carry the same message type, or the pipeline is refused,
/// naming both stages, the topic and the two types.
fn check_topic_types(
    config: &PipelineConfig,
    described: &BTreeMap<&str, StageDescription>,
) -> Result<(), ConfigError> {
    let port_type = |d: &StageDescription, port: &str, output: bool| {
        let ports = if output { &d.outputs } else { &d.inputs };
        ports
            .iter()
            .find(|p| p.port == port)
            .map(|p| p.message_type.clone())
    };
    let mut writers: BTreeMap<&str, (&str, &str, String)> = BTreeMap::new();
    for (name, section) in &config.stages {
        let Some(d) = described.get(name.as_str()) else {
            continue;
        };
        for (port, topic) in &section.outputs {
            if let Some(t) = port_type(d, port, true) {
                writers.insert(topic.as_str(), (name.as_str(), port.as_str(), t));
            }
        }
    }
    for (name, section) in &config.stages {
        let Some(d) = described.get(name.as_str()) else {
            continue;
        };
        for (port, topic) in &section.inputs {
            let (Some(read), Some((writer, writer_port, written))) =
                (port_type(d, port, false), writers.get(topic.as_str()))
            else {
                continue;
            };
            if read != *written {
                return Err(ConfigError::new(
                    &config.path,
                    Some(name),
                    Some(&format!("inputs.{port}")),
                    format!(
                        "topic `{topic}`: stage `{writer}` writes `{written}` (port `{writer_port}`), stage `{name}` reads `{read}` (port `{port}`)"
                    ),
                ));
            }
        }
    }
    Ok(())
}

fn check_stage(
    config: &PipelineConfig,
    name: &str,
    section: &StageSection,
) -> Result<(), ConfigError> {
    let err = |msg: String| ConfigError::new(&config.path, Some(name), Some("exe"), msg);
    let exe = resolve_exe(config, &section.exe).map_err(|e| err(format!("{e:#}")))?;
    let out = Command::new(&exe)
        .args([
            "--config",
            &config.path.to_string_lossy(),
            "--stage",
            name,
            "--check-config",
        ])
        .output()
        .map_err(|e| err(format!("cannot run {} --check-config: {e}", exe.display())))?;
    if !out.status.success() {
        // A stage reports its own error (file, stage, field) as JSON on stdout; a stage that
        // does not is reported by its stderr.
        let stdout = String::from_utf8_lossy(&out.stdout);
        if let Some(e) = stdout.lines().find_map(ConfigError::from_json) {
            return Err(e);
        }
        return Err(err(format!(
            "{} --check-config refused the section: {}",
            exe.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        )));
    }
    Ok(())
}

/// A bare name is looked up beside the `sgloc` executable, then on PATH; a path is taken
/// relative to the config file.
pub fn resolve_exe(config: &PipelineConfig, exe: &str) -> Result<PathBuf> {
    if exe.contains('/') {
        let path = config.resolve(exe);
        return if path.is_file() {
            Ok(path)
        } else {
            Err(anyhow!("{} does not exist", path.display()))
        };
    }
    let beside = std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(|d| d.join(exe)));
    let on_path = std::env::var_os("PATH")
        .into_iter()
        .flat_map(|paths| std::env::split_paths(&paths).collect::<Vec<_>>())
        .map(|dir| dir.join(exe));
    beside
        .into_iter()
        .chain(on_path)
        .find(|p| p.is_file())
        .ok_or_else(|| anyhow!("executable `{exe}` is neither beside sgloc nor on PATH"))
}

struct StageProcess {
    exe: PathBuf,
    restart: sgloc_runtime::config::RestartPolicy,
    /// Attempts started after the first (the current attempt's number).
    restarts: u32,
    /// When each restart happened, since the run started (for the restart window).
    restarted_at: Vec<Duration>,
    child: Option<Child>,
    finished: bool,
    is_source: bool,
    /// When the current attempt's predecessor died, until the new one's loop beats.
    restarting_since: Option<Instant>,
    /// Silent this long, its loop is taken for hung (zero: never).
    liveness: Duration,
}

pub struct RunOptions {
    pub config_path: PathBuf,
    pub run_id: Option<String>,
    /// Also stream every stage to a Rerun viewer: `Some(None)` spawns one, `Some(Some(url))`
    /// connects to one already running. Nothing listens on the network otherwise.
    pub viewer: Option<Option<String>>,
    /// Show a finite source's progress on stderr.
    pub progress: bool,
    /// Print the per-cycle table of the run's summary at the end.
    pub report: bool,
    /// Send the stages' stderr (their logs) to this file instead of the launcher's stderr.
    pub stage_log: Option<PathBuf>,
}

/// The viewer URL for the stages: the given one, or a viewer spawned now.
fn viewer_url(viewer: &Option<Option<String>>) -> Result<Option<String>> {
    match viewer {
        None => Ok(None),
        Some(Some(url)) => Ok(Some(url.clone())),
        Some(None) => {
            let opts = sgloc_runtime::rerun::SpawnOptions::default();
            sgloc_runtime::rerun::spawn(&opts)
                .map_err(|e| anyhow!("cannot spawn the Rerun viewer: {e}"))?;
            Ok(Some(format!("rerun+http://127.0.0.1:{}/proxy", opts.port)))
        }
    }
}

/// Frames so far (from the capture's cursor) and what the score has summed up.
fn progress_line(run_dir: &Path) -> Option<(u32, u32, String)> {
    let cursor = std::fs::read_dir(run_dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "cursor"))?;
    let c = sgloc_runtime::cursor::read(&cursor).ok()??;
    let done = c.next_sequence as u32;
    let total = c.total_frames? as u32;
    // The progress line reads the summary as it is being written: one it cannot read yet is
    // left out of this line.
    let extra = sgloc_score::Summary::read_run(run_dir)
        .ok()
        .map(|s| {
            format!(
                "cycles {}, claws in true tube {}/{}, review flags {}",
                s.claws.positions, s.claws.in_true_tube, s.claws.snapped, s.claws.needs_review
            )
        })
        .unwrap_or_default();
    Some((done, total, extra))
}

/// Outcome of a run, for the exit code.
#[derive(Debug, PartialEq, Eq)]
pub enum RunEnd {
    /// Every stage finished on its own (the source was exhausted).
    Completed,
    /// Ctrl-C / SIGTERM.
    Interrupted,
    /// A stage failed beyond its restart policy.
    Failed(String),
}

/// Runs `config` as `run_id` for a tool (no progress line, no report, the stages' logs
/// appended to `stage_log`), to its end: an error naming the log unless it completed.
pub fn run_to_end(config: PathBuf, run_id: &str, stage_log: &Path) -> Result<()> {
    let end = run(RunOptions {
        config_path: config,
        run_id: Some(run_id.to_owned()),
        viewer: None,
        progress: false,
        report: false,
        stage_log: Some(stage_log.to_path_buf()),
    })?;
    if end != RunEnd::Completed {
        bail!(
            "run {run_id} did not complete ({end:?}); stage logs in {}",
            stage_log.display()
        );
    }
    Ok(())
}

/// The pipeline as its stages read it: a single file as written (with its comments), an
/// overlay merged into its base, headed by where it came from.
pub fn resolved_text(config: &PipelineConfig) -> String {
    match std::fs::read_to_string(&config.path) {
        Ok(text) if !config.overlay => text,
        _ => format!(
            "# {} resolved on its base; relative paths are relative to {}\n{}",
            config.path.display(),
            config.dir.display(),
            config.resolved_toml()
        ),
    }
}

pub fn run(options: RunOptions) -> Result<RunEnd> {
    let config = PipelineConfig::load(&options.config_path)?;
    validate(&config)?;
    // Stages get an absolute config path: they do not share the launcher's directory.
    let config_abs = std::fs::canonicalize(&config.path)
        .with_context(|| format!("cannot resolve {}", config.path.display()))?;
    let run_id = options.run_id.unwrap_or_else(sgloc_runtime::new_run_id);
    if run_id.is_empty()
        || !run_id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        bail!("run id `{run_id}`: use only [A-Za-z0-9_-]");
    }
    // Runs that ended without cleaning their shared memory (a killed launcher) are cleaned
    // now; this one holds its lock until it ends.
    match sgloc_runtime::shm::clean_stale_runs() {
        Ok((runs, files)) if !runs.is_empty() => {
            say!("sgloc: removed {files} shared-memory files of runs that ended without cleaning up: {runs:?}");
            // Their recordings here lack the footers their launcher would have given them.
            for stale in &runs {
                let dir = config.recordings_dir().join(stale);
                if dir.is_dir() {
                    match sgloc_runtime::recording::finalize_ended_run(&dir) {
                        Ok(n) => {
                            say!("sgloc: finalized {n} recording files of {}", dir.display())
                        }
                        Err(e) => say!("sgloc: {e:#}"),
                    }
                }
            }
        }
        Ok(_) => {}
        Err(e) => say!("sgloc: cleaning runs that ended without cleaning up: {e:#}"),
    }
    let _run_lock = sgloc_runtime::shm::RunLock::acquire(&run_id)?;
    let run_dir = config.recordings_dir().join(&run_id);
    if run_dir.join("pipeline.toml").exists() {
        bail!(
            "run `{run_id}` already exists in {}: choose another --run-id",
            run_dir.display()
        );
    }
    std::fs::create_dir_all(&run_dir)
        .with_context(|| format!("cannot create {}", run_dir.display()))?;
    // The configuration travels with its recording (an overlay resolved on its base).
    std::fs::write(run_dir.join("pipeline.toml"), resolved_text(&config))
        .context("cannot write the config into the run")?;

    let mut stages = BTreeMap::new();
    for (name, section) in &config.stages {
        stages.insert(
            name.clone(),
            StageProcess {
                exe: resolve_exe(&config, &section.exe)?,
                restart: section.restart,
                restarts: 0,
                restarted_at: Vec::new(),
                child: None,
                finished: false,
                is_source: section.inputs.is_empty(),
                restarting_since: None,
                liveness: Duration::from_millis(section.liveness_timeout_ms(&config.run)),
            },
        );
    }

    // Signals arrive on a socket so the supervisor can wait on them with a timeout.
    let (mut wake_rx, wake_tx) = UnixStream::pair()?;
    for signal in [libc::SIGCHLD, libc::SIGINT, libc::SIGTERM] {
        signal_hook::low_level::pipe::register(signal, wake_tx.try_clone()?)?;
    }
    let interrupted = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for signal in [libc::SIGINT, libc::SIGTERM] {
        signal_hook::flag::register(signal, interrupted.clone())?;
    }
    let iox_config = sgloc_runtime::run_config(&run_id)?;
    // The launcher's node creates the run's iceoryx2 management files before any stage does,
    // so they are made owner-only before anything else can open them.
    let _launcher_node = sgloc_runtime::ports::create_node("launcher", &iox_config)?;
    let access = match &config.run.shm_group {
        Some(group) => sgloc_runtime::shm::Access::Group(sgloc_runtime::shm::group_id(group)?),
        None => sgloc_runtime::shm::Access::User,
    };
    sgloc_runtime::shm::restrict_run_files(&run_id, access)?;
    let mut restricted_at = Instant::now();

    let viewer = viewer_url(&options.viewer)?;
    say!(
        "sgloc: run {run_id}: {} stages, recording to {}",
        stages.len(),
        run_dir.display()
    );
    if let Some(url) = &viewer {
        say!("sgloc: streaming every stage to the Rerun viewer at {url}");
    }
    let viewer = viewer.as_deref();
    // The viewer's layout, once per run: in the run's files and on the live viewer.
    if let Err(e) =
        sgloc_runtime::layout::write(&run_dir, &config.run.application_id, &run_id, viewer)
    {
        say!("sgloc: WARN: the viewer layout was not written: {e:#}");
    }
    let log = options
        .stage_log
        .as_ref()
        .map(|p| {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .with_context(|| format!("cannot open {}", p.display()))
        })
        .transpose()?;
    // The highest any stage asks for: allowed that, the user is allowed every lower one.
    let realtime = config
        .stages
        .values()
        .map(|s| s.realtime_priority(&config.run))
        .max()
        .unwrap_or(0);
    if realtime > 0 {
        sgloc_runtime::background::may_raise(realtime).map_err(|e| {
            anyhow!(
                "{}: realtime_priority = {realtime}: this user may not run SCHED_FIFO threads at that priority ({e}); \
                 give it CAP_SYS_NICE or an RLIMIT_RTPRIO of {realtime}, or set 0",
                config.path.display()
            )
        })?;
    }
    // Held until the run ends (and dropped with the launcher however it ends).
    let _cpu_latency = config
        .run
        .cpu_dma_latency_us
        .map(|us| {
            sgloc_runtime::pm_qos::request_cpu_latency(us).map_err(|e| {
                anyhow!(
                    "{}: run.cpu_dma_latency_us = {us}: cannot hold {} ({e}); run as a user who may write it, or unset it",
                    config.path.display(),
                    sgloc_runtime::pm_qos::DEVICE
                )
            })
        })
        .transpose()?;
    let spawn = |exe: &Path, name: &str, attempt: u32| -> Result<Child> {
        let stderr = log.as_ref().map(|f| f.try_clone()).transpose()?;
        let realtime = config
            .stages
            .get(name)
            .map_or(0, |s| s.realtime_priority(&config.run));
        spawn(
            exe,
            &config_abs,
            name,
            &run_id,
            attempt,
            viewer,
            stderr,
            realtime,
        )
    };
    for (name, stage) in stages.iter_mut() {
        stage.child = Some(spawn(&stage.exe, name, 0)?);
    }
    let run_started = Instant::now();
    let mut bar = options
        .progress
        .then(|| crate::progress::Bar::new("frames"));
    let mut finalizer = Finalizer::start();
    let mut finalized_at = Instant::now();

    let grace = Duration::from_millis(config.run.shutdown_grace_ms);
    let watched = stages.values().any(|s| s.liveness > Duration::ZERO);
    let mut drain_deadline: Option<Instant> = None;
    let end = loop {
        if interrupted.load(std::sync::atomic::Ordering::SeqCst) {
            break RunEnd::Interrupted;
        }
        let mut failure = None;
        for (name, stage) in stages.iter_mut() {
            let Some(child) = stage.child.as_mut() else {
                continue;
            };
            let Some(status) = child.try_wait()? else {
                continue;
            };
            let died = Instant::now();
            stage.child = None;
            if status.success() {
                // A restart that came back after the stream ended finishes before the launcher
                // sees it beat: it was back by the time it finished.
                if let Some(since) = stage.restarting_since.take() {
                    say!("sgloc: `{name}` is back, {} ms after it died (and finished: its stream had ended)", since.elapsed().as_millis());
                }
                say!("sgloc: stage `{name}` finished");
                stage.finished = true;
                continue;
            }
            say!("sgloc: stage `{name}` {}", describe(status));
            // What the dead process held in shared memory must go before its successor opens.
            sgloc_runtime::ports::remove_dead_nodes(&iox_config);

            let since_start = died.duration_since(run_started);
            if stage.restart.allows(&stage.restarted_at, since_start) {
                stage.restarts += 1;
                stage.restarted_at.push(since_start);
                let window = match stage.restart.window_s {
                    0.0 => "in this run".to_owned(),
                    w => format!("within {w} s"),
                };
                let recent = stage
                    .restarted_at
                    .iter()
                    .filter(|at| {
                        stage.restart.window_s == 0.0
                            || since_start.saturating_sub(**at).as_secs_f64()
                                < stage.restart.window_s
                    })
                    .count();
                say!(
                    "sgloc: restarting `{name}` (restart {recent} of {} {window}; attempt {})",
                    stage.restart.max_restarts,
                    stage.restarts
                );
                stage.child = Some(spawn(&stage.exe, name, stage.restarts)?);
                stage.restarting_since = Some(died);
            } else {
                let why = match stage.restart.mode {
                    RestartMode::Never => "may not restart (restart mode never)".to_owned(),
                    RestartMode::OnFailure if stage.restart.window_s == 0.0 => {
                        format!(
                            "may not restart ({} restarts in this run already)",
                            stage.restart.max_restarts
                        )
                    }
                    RestartMode::OnFailure => {
                        format!(
                            "may not restart ({} restarts within {} s already: a crash loop)",
                            stage.restart.max_restarts, stage.restart.window_s
                        )
                    }
                };
                failure = Some(format!("stage `{name}` {} and {why}", describe(status)));
            }
        }
        if let Some(why) = failure {
            break RunEnd::Failed(why);
        }
        // Liveness: a stage whose loop stopped beating is killed; the next pass restarts it.
        if watched {
            for (name, stage) in stages.iter_mut() {
                let Some(child) = stage
                    .child
                    .as_ref()
                    .filter(|_| stage.liveness > Duration::ZERO)
                else {
                    continue;
                };
                let liveness = stage.liveness;
                let beat = heartbeat_path(&run_dir, name, stage.restarts);
                let Ok(modified) = std::fs::metadata(&beat).and_then(|m| m.modified()) else {
                    continue;
                };
                let silent = modified.elapsed().unwrap_or_default();
                if silent >= liveness {
                    say!("sgloc: stage `{name}` showed no sign of life for {silent:.1?} (stopped or hung): killing it");
                    let _ = std::fs::remove_file(&beat);
                    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
                }
            }
        }
        // A restarted stage is back once its loop beats: how long the restart took.
        for (name, stage) in stages.iter_mut() {
            let Some(since) = stage.restarting_since else {
                continue;
            };
            if heartbeat_path(&run_dir, name, stage.restarts).exists() {
                stage.restarting_since = None;
                say!(
                    "sgloc: `{name}` is back, {} ms after it died",
                    since.elapsed().as_millis()
                );
            }
        }
        // Files the stages opened since (their ports, a restart's) get the run's access.
        if restricted_at.elapsed() >= ACCESS_EVERY {
            restricted_at = Instant::now();
            if let Err(e) = sgloc_runtime::shm::restrict_run_files(&run_id, access) {
                say!("sgloc: {e:#}");
            }
        }
        // Closed segments get their footer while the run goes on.
        if finalized_at.elapsed() >= FINALIZE_EVERY {
            finalized_at = Instant::now();
            finalizer.closed(&run_dir, &live_attempts(&stages));
        }
        if stages.values().all(|s| s.finished) {
            break RunEnd::Completed;
        }
        // Once the sources are done the rest drain; whoever is still up after the grace
        // period is stopped.
        if drain_deadline.is_none() && stages.values().filter(|s| s.is_source).all(|s| s.finished) {
            drain_deadline = Some(Instant::now() + grace);
        }
        if drain_deadline.is_some_and(|d| Instant::now() >= d) {
            say!("sgloc: source finished; stopping stages still running after {grace:?}");
            break RunEnd::Completed;
        }
        let mut timeout = drain_deadline.map(|d| d.saturating_duration_since(Instant::now()));
        if let Some(bar) = bar.as_mut() {
            if let Some((done, total, extra)) = progress_line(&run_dir) {
                bar.update_with(done, total, &extra);
            }
            timeout = Some(timeout.map_or(PROGRESS_TICK, |t| t.min(PROGRESS_TICK)));
        }
        if watched || stages.values().any(|s| s.restarting_since.is_some()) {
            timeout = Some(timeout.map_or(LIVENESS_TICK, |t| t.min(LIVENESS_TICK)));
        }
        timeout = Some(timeout.map_or(ACCESS_EVERY, |t| t.min(ACCESS_EVERY)));
        wait_readable(&mut wake_rx, timeout)?;
    };
    if let Some(bar) = &bar {
        bar.finish();
    }

    stop_all(&mut stages, grace);
    sgloc_runtime::ports::remove_dead_nodes(&iox_config);
    // Every stage is gone: every segment is closed and gets its footer now.
    finalizer.closed(&run_dir, &[]);
    finalizer.finish();
    if let Err(e) = std::fs::write(sgloc_runtime::recording::whole_marker(&run_dir), b"") {
        say!("sgloc: cannot mark the run's recordings whole: {e}");
    }
    // Every stage is reaped: nothing of this run may stay in /dev/shm (iceoryx2 keeps its
    // management file, and a killed stage's services, after the last node is gone).
    if let Err(e) = sgloc_runtime::shm::remove_run_files(&run_id) {
        say!("sgloc: {e:#}");
    }
    // What a scoring sink summed up, as it wrote it (the launcher knows no summary's format).
    let summary_path = run_dir.join("summary.json");
    if let (true, Ok(text)) = (
        options.report,
        std::fs::read_to_string(run_dir.join("summary.txt")),
    ) {
        println!("{text}");
        println!("summary: {}", summary_path.display());
    }
    // The session's report, from what the run recorded (`sgloc report` writes it again).
    if options.report
        && run_dir
            .join(sgloc_domain::positions::POSITIONS_FILE)
            .is_file()
    {
        match crate::report::write(&run_dir) {
            Ok(r) => println!("report: {}", r.dir.join("index.html").display()),
            Err(e) => say!("sgloc: the session report was not written: {e:#}"),
        }
    }
    say!(
        "sgloc: recording: {}  (view: sgloc view {run_id})",
        run_dir.display()
    );
    Ok(end)
}

fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exited with code {code}"),
        (None, Some(sig)) => format!("was killed by signal {sig}"),
        _ => "ended".into(),
    }
}

/// How often the progress line is redrawn.
const PROGRESS_TICK: Duration = Duration::from_millis(500);
/// How often the launcher looks at the stages' heartbeats.
const LIVENESS_TICK: Duration = Duration::from_millis(100);
/// How often the run's shared-memory files get its access (`restrict_run_files`).
const ACCESS_EVERY: Duration = Duration::from_millis(250);

#[allow(clippy::too_many_arguments)] // one process's command line and its place in the machine
fn spawn(
    exe: &Path,
    config: &Path,
    stage: &str,
    run_id: &str,
    attempt: u32,
    viewer: Option<&str>,
    stderr: Option<std::fs::File>,
    realtime_priority: u32,
) -> Result<Child> {
    let mut command = Command::new(exe);
    if let Some(file) = stderr {
        command.stderr(file);
    }
    command.args([
        "--config",
        &config.to_string_lossy(),
        "--stage",
        stage,
        "--run-id",
        run_id,
        "--attempt",
        &attempt.to_string(),
    ]);
    if let Some(url) = viewer {
        command.args(["--viewer", url]);
    }
    // Stages must not outlive the launcher, however it dies.
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The stage's main thread is its frame path; the threads it starts are not.
            if realtime_priority > 0 {
                sgloc_runtime::background::raise_this_thread(realtime_priority)?;
            }
            Ok(())
        });
    }
    command
        .spawn()
        .with_context(|| format!("cannot start stage `{stage}` ({})", exe.display()))
}

/// Blocks until a signal arrives (or the timeout passes), then clears the wake-ups.
fn wait_readable(socket: &mut UnixStream, timeout: Option<Duration>) -> Result<()> {
    let mut fds = libc::pollfd {
        fd: std::os::fd::AsRawFd::as_raw_fd(socket),
        events: libc::POLLIN,
        revents: 0,
    };
    let ms = timeout.map_or(-1, |t| t.as_millis().min(i32::MAX as u128) as i32);
    let rc = unsafe { libc::poll(&mut fds, 1, ms) };
    if rc < 0 {
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e.into());
        }
    }
    if rc > 0 {
        socket.set_nonblocking(true)?;
        let mut buf = [0u8; 64];
        while let Ok(n) = socket.read(&mut buf) {
            if n == 0 {
                break;
            }
        }
        socket.set_nonblocking(false)?;
    }
    Ok(())
}

/// How often the launcher looks for closed recording segments.
const FINALIZE_EVERY: Duration = Duration::from_secs(2);

/// The stage attempts running now (their newest segment is still being written).
fn live_attempts(stages: &BTreeMap<String, StageProcess>) -> Vec<(String, u32)> {
    stages
        .iter()
        .filter(|(_, s)| s.child.is_some())
        .map(|(name, s)| (name.clone(), s.restarts))
        .collect()
}

/// Gives closed recording segments their footer (`recording::finalize`), one at a time on a
/// thread below the pipeline's, so neither a restart nor a frame waits for it.
struct Finalizer {
    queue: Option<std::sync::mpsc::Sender<PathBuf>>,
    worker: std::thread::JoinHandle<()>,
    /// The worker's thread id (lifted when the launcher waits for it at the end).
    worker_tid: std::sync::mpsc::Receiver<i32>,
    queued: std::collections::HashSet<PathBuf>,
}

impl Finalizer {
    fn start() -> Self {
        let (queue, jobs) = std::sync::mpsc::channel::<PathBuf>();
        let (tid, worker_tid) = std::sync::mpsc::channel();
        let worker = std::thread::spawn(move || {
            let _ = tid.send(sgloc_runtime::background::this_thread_id());
            sgloc_runtime::background::lower_this_thread();
            for path in jobs {
                match sgloc_runtime::recording::finalize(&path) {
                    Ok(sgloc_runtime::recording::Finalized::Repaired { dropped_bytes, .. }) if dropped_bytes > 0 => say!(
                        "sgloc: {} ended in a torn message (its stage was killed): kept every whole message, dropped the last {dropped_bytes} bytes",
                        path.display()
                    ),
                    Ok(_) => {}
                    Err(e) => say!("sgloc: {e:#}"),
                }
            }
        });
        Self {
            queue: Some(queue),
            worker,
            worker_tid,
            queued: Default::default(),
        }
    }

    /// Queues every segment of the run that no live attempt writes any more.
    fn closed(&mut self, run_dir: &Path, live: &[(String, u32)]) {
        for path in sgloc_runtime::recording::closed_segments(run_dir, live, &self.queued) {
            if let Some(queue) = &self.queue {
                let _ = queue.send(path.clone());
            }
            self.queued.insert(path);
        }
    }

    /// Waits until every queued segment is finalized (the run's files are whole when `sgloc
    /// run` returns).
    fn finish(mut self) {
        self.queue = None;
        // Waited for now: in the normal class, or a busy machine would hold `sgloc run` open.
        if let Ok(tid) = self.worker_tid.recv() {
            sgloc_runtime::background::lift(tid);
        }
        let _ = self.worker.join();
    }
}

/// SIGTERM to every running stage, SIGKILL to any still up after the grace period; all reaped.
fn stop_all(stages: &mut BTreeMap<String, StageProcess>, grace: Duration) {
    for stage in stages.values_mut() {
        if let Some(child) = &stage.child {
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        }
    }
    let deadline = Instant::now() + grace;
    for (name, stage) in stages.iter_mut() {
        let Some(mut child) = stage.child.take() else {
            continue;
        };
        loop {
            match child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(10))
                }
                _ => {
                    say!("sgloc: stage `{name}` ignored SIGTERM for {grace:?}; killing it");
                    let _ = child.kill();
                    let _ = child.wait();
                    break;
                }
            }
        }
    }
}
