//! `pipeline.toml`: the graph of stages, their ports and their parameters.
//!
//! The launcher validates the whole file before it starts anything; each stage process reads
//! its own section again with the same code. Every error names the file, the stage and the
//! field.
//!
//! A pipeline may be an overlay: `base = "pipeline.toml"` takes that file, `remove = [...]`
//! drops entries of it by dotted path (`"stages.score"`, `"stages.capture.outputs.truth"`), and
//! whatever the overlay sets is merged in (tables key by key, any other value replaces the
//! base's). Relative paths, in the base and the overlay alike, are relative to the directory of
//! the first base (the installation's), so an overlay can live anywhere.

use serde::de::DeserializeOwned;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

/// A configuration error: where it is (file, stage, field) and what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    pub file: PathBuf,
    /// `None` for errors outside any stage section.
    pub stage: Option<String>,
    /// Dotted path of the offending field inside the section, when known.
    pub field: Option<String>,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(stage) = &self.stage {
            write!(f, ": stage `{stage}`")?;
        }
        if let Some(field) = &self.field {
            write!(f, ": field `{field}`")?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for ConfigError {}

/// A parameter a stage refused (its `validate`, or loading what a field names): the field's
/// dotted path (`rate_hz`, `install.tubes`; `site.sheet` for the run's `[site]`) and why. The
/// launcher places it in its file and stage as a [`ConfigError`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }
}

impl ConfigError {
    /// One JSON line: how a stage's `--check-config` hands its error to the launcher.
    pub fn to_json(&self) -> String {
        serde_json::json!({
            "config_error": {
                "file": self.file.to_string_lossy(),
                "stage": self.stage,
                "field": self.field,
                "message": self.message,
            }
        })
        .to_string()
    }

    pub fn from_json(line: &str) -> Option<Self> {
        let value: serde_json::Value = serde_json::from_str(line).ok()?;
        let e = value.get("config_error")?;
        let text = |key: &str| e.get(key).and_then(|v| v.as_str()).map(str::to_owned);
        Some(Self {
            file: PathBuf::from(text("file")?),
            stage: text("stage"),
            field: text("field"),
            message: text("message")?,
        })
    }

    pub fn new(
        file: &Path,
        stage: Option<&str>,
        field: Option<&str>,
        message: impl Into<String>,
    ) -> Self {
        Self {
            file: file.to_path_buf(),
            stage: stage.map(str::to_owned),
            field: field.map(str::to_owned),
            message: message.into(),
        }
    }
}

fn default_recordings_dir() -> PathBuf {
    PathBuf::from("recordings")
}
fn default_application_id() -> String {
    "sgloc".to_owned()
}
fn default_upstream_timeout_ms() -> u64 {
    5_000
}
fn default_shutdown_grace_ms() -> u64 {
    5_000
}

/// The `[run]` section: settings shared by every stage of a run.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Where `<run-id>/<stage>.rrd` files go; relative paths are relative to the config file.
    #[serde(default = "default_recordings_dir")]
    pub recordings_dir: PathBuf,
    /// Rerun application id shared by all stages, `[A-Za-z0-9_-]` only.
    #[serde(default = "default_application_id")]
    pub application_id: String,
    /// An input silent for this long is reported (logged once per silence), not fatal.
    #[serde(default = "default_upstream_timeout_ms")]
    pub upstream_timeout_ms: u64,
    /// How long the launcher waits after SIGTERM before it kills a stage.
    #[serde(default = "default_shutdown_grace_ms")]
    pub shutdown_grace_ms: u64,
    /// Topics published by processes outside this file (the robot's controller,
    /// `sgloc calibrate`): stages may read them though no stage here publishes them.
    #[serde(default)]
    pub external_topics: Vec<String>,
    /// A stage whose loop shows no sign of life for this long (stopped, hung, deadlocked in a
    /// library) is killed and restarted like a crashed one; 0: never.
    #[serde(default = "default_liveness_timeout_ms")]
    pub liveness_timeout_ms: u64,
    /// Each stage's recording is cut into files of this many minutes (`<stage>.rrd`, then
    /// `<stage>.seg1.rrd`, ...), so a crash loses no finished segment and no file grows
    /// without bound; 0: one file per stage attempt.
    #[serde(default = "default_segment_minutes")]
    pub segment_minutes: f64,
    /// How long a stage's Rerun logs are gathered into one chunk before they go to the file.
    /// Longer: a smaller recording (each chunk carries its schema) and less footer memory;
    /// shorter: a livelier viewer stream, and less lost when a stage is killed.
    #[serde(default = "default_record_flush_ms")]
    pub record_flush_ms: u64,
    /// A group whose members may also read and write the run's shared memory (another robot
    /// process under its own user); unset, the run's user only. The run's user must be in it.
    #[serde(default)]
    pub shm_group: Option<String>,
    /// 1 to 99: each stage's frame-path thread runs in Linux's `SCHED_FIFO` class at this
    /// priority (its other threads stay in the normal class), so a frame wakes it at once
    /// however loaded the cores are; 0: the normal class. Needs `CAP_SYS_NICE` or an
    /// `RLIMIT_RTPRIO` of at least this.
    #[serde(default)]
    pub realtime_priority: u32,
    /// Set: for the whole run, no idle core may take longer than this to wake (Linux's
    /// `/dev/cpu_dma_latency`; 0: idle cores poll). Cuts every hop's wake-up, above all on a
    /// virtual machine, for power. Needs write access to the device (root by default).
    #[serde(default)]
    pub cpu_dma_latency_us: Option<u32>,
}

fn default_record_flush_ms() -> u64 {
    1000
}

fn default_segment_minutes() -> f64 {
    10.0
}

fn default_liveness_timeout_ms() -> u64 {
    10_000
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            recordings_dir: default_recordings_dir(),
            application_id: default_application_id(),
            upstream_timeout_ms: default_upstream_timeout_ms(),
            shutdown_grace_ms: default_shutdown_grace_ms(),
            external_topics: Vec::new(),
            liveness_timeout_ms: default_liveness_timeout_ms(),
            segment_minutes: default_segment_minutes(),
            record_flush_ms: default_record_flush_ms(),
            shm_group: None,
            realtime_priority: 0,
            cpu_dma_latency_us: None,
        }
    }
}

/// When the launcher restarts a stage whose process ended.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RestartMode {
    /// Never restart; a crash stops the whole run.
    Never,
    /// Restart after a crash or a non-zero exit (the default).
    #[default]
    OnFailure,
}

fn default_max_restarts() -> u32 {
    3
}

fn default_restart_window_s() -> f64 {
    600.0
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RestartPolicy {
    #[serde(default)]
    pub mode: RestartMode,
    /// Restarts allowed within any `window_s`; one more crash inside it stops the run (a crash
    /// loop), while crashes spread over an hours-long session each get their restart.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// The restart window, seconds (as dora's `restart_window`); 0 counts over the whole run.
    #[serde(default = "default_restart_window_s")]
    pub window_s: f64,
}

impl Default for RestartPolicy {
    fn default() -> Self {
        Self {
            mode: RestartMode::OnFailure,
            max_restarts: default_max_restarts(),
            window_s: default_restart_window_s(),
        }
    }
}

impl RestartPolicy {
    /// Whether a stage that restarted at `restarted` (oldest first, as long ago as the
    /// run) may restart again `now`.
    pub fn allows(&self, restarted: &[std::time::Duration], now: std::time::Duration) -> bool {
        if self.mode == RestartMode::Never {
            return false;
        }
        let window = std::time::Duration::from_secs_f64(self.window_s);
        let recent = restarted
            .iter()
            .filter(|at| self.window_s == 0.0 || now.saturating_sub(**at) < window)
            .count();
        recent < self.max_restarts as usize
    }
}

/// One `[stages.<name>]` section.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StageSection {
    /// Executable: a bare name is looked up beside the `sgloc` binary, then on `PATH`.
    pub exe: String,
    /// Input port name -> topic (iceoryx2 service name).
    #[serde(default)]
    pub inputs: BTreeMap<String, String>,
    /// Output port name -> topic.
    #[serde(default)]
    pub outputs: BTreeMap<String, String>,
    #[serde(default)]
    pub restart: RestartPolicy,
    /// This stage's frame-path thread's `SCHED_FIFO` priority in place of
    /// `run.realtime_priority` (0: the normal class); unset, the run's.
    #[serde(default)]
    pub realtime_priority: Option<u32>,
    /// This stage's liveness deadline in place of `run.liveness_timeout_ms`, ms (a stage one of
    /// whose calls can take seconds on a loaded machine, the sheet's registration of a frame:
    /// slow is not hung); unset, the run's.
    #[serde(default)]
    pub liveness_timeout_ms: Option<u64>,
    /// Stage-specific parameters, parsed by the stage itself (`deny_unknown_fields`).
    #[serde(default)]
    pub params: toml::Table,
}

impl StageSection {
    /// The `SCHED_FIFO` priority this stage's frame path runs at (0: the normal class).
    pub fn realtime_priority(&self, run: &RunSection) -> u32 {
        self.realtime_priority.unwrap_or(run.realtime_priority)
    }

    /// How long this stage's loop may show no sign of life before it is taken for hung, ms
    /// (0: never).
    pub fn liveness_timeout_ms(&self, run: &RunSection) -> u64 {
        self.liveness_timeout_ms.unwrap_or(run.liveness_timeout_ms)
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PipelineFile {
    #[serde(default)]
    run: RunSection,
    #[serde(default)]
    site: toml::Table,
    stages: BTreeMap<String, StageSection>,
}

/// A parsed `pipeline.toml` (an overlay resolved on its base).
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    /// The file it came from (as given).
    pub path: PathBuf,
    /// Where relative paths start: the directory of the file, or of an overlay's first base.
    pub dir: PathBuf,
    pub run: RunSection,
    /// The run's `[site]` table as written (the robot model, the tube sheet, the plant's
    /// numbering, declared once for the run); `sgloc_domain::site` reads it.
    pub site: toml::Table,
    pub stages: BTreeMap<String, StageSection>,
    /// The whole pipeline as the stages read it, an overlay merged into its base.
    pub resolved: toml::Table,
    /// Whether the file is an overlay on a base.
    pub overlay: bool,
}

/// Longest chain of overlays (a loop of bases is refused before this).
const MAX_BASES: usize = 8;

impl PipelineConfig {
    /// Reads and checks the graph (not the stages' own parameters: see `stage_params`).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = read(path)?;
        let table: toml::Table = toml::from_str(&text).map_err(|e| toml_error(path, &text, &e))?;
        if !table.contains_key("base") {
            // One file: parsed from its text, so an error gives its line.
            return Self::parse(path, &text);
        }
        let (resolved, dir) = resolve_overlay(path, table, &mut Vec::new())?;
        let file: PipelineFile = serde_path_to_error::deserialize(toml::Value::Table(
            resolved.clone(),
        ))
        .map_err(|e| {
            let field = e.path().to_string();
            let stage = field
                .strip_prefix("stages.")
                .and_then(|rest| rest.split('.').next())
                .map(str::to_owned);
            let field = match &stage {
                Some(name) => field
                    .strip_prefix(&format!("stages.{name}."))
                    .unwrap_or(&field)
                    .to_owned(),
                None => field,
            };
            ConfigError::new(
                path,
                stage.as_deref(),
                Some(&field),
                format!(
                    "{} (after merging the overlay into its base)",
                    e.into_inner().message()
                ),
            )
        })?;
        Self::checked(path, dir, file, resolved, true)
    }

    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let file: PipelineFile = toml::from_str(text).map_err(|e| toml_error(path, text, &e))?;
        let resolved = toml::from_str(text).map_err(|e| toml_error(path, text, &e))?;
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        Self::checked(path, dir, file, resolved, false)
    }

    fn checked(
        path: &Path,
        dir: PathBuf,
        file: PipelineFile,
        resolved: toml::Table,
        overlay: bool,
    ) -> Result<Self, ConfigError> {
        let config = Self {
            path: path.to_path_buf(),
            dir,
            run: file.run,
            site: file.site,
            stages: file.stages,
            resolved,
            overlay,
        };
        config.check_graph()?;
        Ok(config)
    }

    /// The resolved pipeline as TOML (what `sgloc run --check` prints).
    pub fn resolved_toml(&self) -> String {
        toml::to_string(&self.resolved).unwrap_or_default()
    }

    fn check_graph(&self) -> Result<(), ConfigError> {
        let err = |stage: Option<&str>, field: Option<&str>, msg: String| {
            Err(ConfigError::new(&self.path, stage, field, msg))
        };
        if !self
            .run
            .application_id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
            || self.run.application_id.is_empty()
        {
            return err(
                None,
                Some("run.application_id"),
                "use only [A-Za-z0-9_-]".into(),
            );
        }
        let minutes = self.run.segment_minutes;
        if !(minutes == 0.0 || (minutes.is_finite() && (0.01..=1440.0).contains(&minutes))) {
            return err(
                None,
                Some("run.segment_minutes"),
                format!("{minutes}: 0 (one file) or 0.01 to 1440 minutes"),
            );
        }
        if !(1..=60_000).contains(&self.run.record_flush_ms) {
            return err(
                None,
                Some("run.record_flush_ms"),
                format!("{}: 1 to 60000 ms", self.run.record_flush_ms),
            );
        }
        if let Some(group) = &self.run.shm_group {
            if let Err(e) = crate::shm::group_id(group) {
                return err(None, Some("run.shm_group"), format!("{e:#}"));
            }
        }
        if self.run.realtime_priority > 99 {
            return err(
                None,
                Some("run.realtime_priority"),
                format!("{}: 0 (off) or 1 to 99", self.run.realtime_priority),
            );
        }
        if let Some(us @ 1_000_001..) = self.run.cpu_dma_latency_us {
            return err(
                None,
                Some("run.cpu_dma_latency_us"),
                format!("{us}: 0 (idle cores poll) to 1000000 us"),
            );
        }
        if self.stages.is_empty() {
            return err(None, Some("stages"), "no stage is declared".into());
        }
        let mut producers: BTreeMap<&str, &str> = BTreeMap::new();
        for (name, stage) in &self.stages {
            if !is_plain_name(name) {
                return err(
                    Some(name),
                    None,
                    "stage names use only [A-Za-z0-9_-]".into(),
                );
            }
            if stage.exe.trim().is_empty() {
                return err(Some(name), Some("exe"), "must name an executable".into());
            }
            let window = stage.restart.window_s;
            if !(window.is_finite() && (0.0..=86_400.0).contains(&window)) {
                return err(
                    Some(name),
                    Some("restart.window_s"),
                    format!("{window}: 0 (the whole run) or up to 86400 s"),
                );
            }
            if let Some(p @ 100..) = stage.realtime_priority {
                return err(
                    Some(name),
                    Some("realtime_priority"),
                    format!("{p}: 0 (the normal class) or 1 to 99"),
                );
            }
            for (port, topic) in stage.inputs.iter().chain(&stage.outputs) {
                if !is_topic_name(topic) {
                    return err(
                        Some(name),
                        Some(port),
                        format!("topic `{topic}`: use only [A-Za-z0-9_/-], not starting with /"),
                    );
                }
            }
            for (port, topic) in &stage.outputs {
                if let Some(other) = producers.insert(topic, name) {
                    return err(
                        Some(name),
                        Some(&format!("outputs.{port}")),
                        format!("topic `{topic}` is already published by stage `{other}`"),
                    );
                }
            }
        }
        for (name, stage) in &self.stages {
            for (port, topic) in &stage.inputs {
                if !producers.contains_key(topic.as_str())
                    && !self.run.external_topics.contains(topic)
                {
                    return err(
                        Some(name),
                        Some(&format!("inputs.{port}")),
                        format!("no stage publishes topic `{topic}` (list it in run.external_topics if another process does)"),
                    );
                }
            }
        }
        Ok(())
    }

    pub fn stage(&self, name: &str) -> Result<&StageSection, ConfigError> {
        self.stages.get(name).ok_or_else(|| {
            ConfigError::new(&self.path, Some(name), None, "no such stage in this file")
        })
    }

    /// Parses a stage's `params` table into its parameter type, naming the offending field.
    pub fn stage_params<P: DeserializeOwned>(&self, stage: &str) -> Result<P, ConfigError> {
        let section = self.stage(stage)?;
        if section.params.contains_key("site") {
            return Err(ConfigError::new(
                &self.path,
                Some(stage),
                Some("params.site"),
                "the site (robot model, tube sheet) is declared once for the run, in the top-level [site] table",
            ));
        }
        let value = toml::Value::Table(section.params.clone());
        serde_path_to_error::deserialize::<_, P>(value).map_err(|e| {
            let path = e.path().to_string();
            let field = if path == "." {
                "params".to_owned()
            } else {
                format!("params.{path}")
            };
            ConfigError::new(
                &self.path,
                Some(stage),
                Some(&field),
                e.into_inner().message().to_owned(),
            )
        })
    }

    /// Number of stages that read `topic`: a source waits for them before its first frame.
    pub fn consumers_of(&self, topic: &str) -> usize {
        self.stages
            .values()
            .filter(|s| s.inputs.values().any(|t| t == topic))
            .count()
    }

    /// The recordings directory, resolved against the config's directory.
    pub fn recordings_dir(&self) -> PathBuf {
        self.resolve(&self.run.recordings_dir)
    }

    /// A path given in the pipeline, resolved against its directory (`dir`).
    pub fn resolve(&self, path: impl AsRef<Path>) -> PathBuf {
        let path = path.as_ref();
        if path.is_absolute() {
            path.to_path_buf()
        } else {
            self.dir.join(path)
        }
    }
}

fn read(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path)
        .map_err(|e| ConfigError::new(path, None, None, format!("cannot read: {e}")))
}

/// An overlay's table merged into its base's (recursively), and the first base's directory.
fn resolve_overlay(
    path: &Path,
    mut overlay: toml::Table,
    chain: &mut Vec<PathBuf>,
) -> Result<(toml::Table, PathBuf), ConfigError> {
    let err = |field: &str, message: String| ConfigError::new(path, None, Some(field), message);
    let here = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    if chain.contains(&here) {
        return Err(err(
            "base",
            format!(
                "the bases form a loop: {}",
                chain
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(" -> ")
            ),
        ));
    }
    if chain.len() >= MAX_BASES {
        return Err(err("base", format!("more than {MAX_BASES} overlays deep")));
    }
    chain.push(here);
    let dir_of = |p: &Path| {
        p.parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf()
    };
    let Some(base) = overlay.remove("base") else {
        if overlay.contains_key("remove") {
            return Err(err(
                "remove",
                "removes entries of a base: give `base` too".into(),
            ));
        }
        return Ok((overlay, dir_of(path)));
    };
    let toml::Value::String(base) = base else {
        return Err(err(
            "base",
            "the path of the pipeline this one changes (a string)".into(),
        ));
    };
    let removals = match overlay.remove("remove") {
        None => Vec::new(),
        Some(toml::Value::Array(entries)) => entries
            .into_iter()
            .map(|e| {
                e.as_str()
                    .map(str::to_owned)
                    .ok_or_else(|| err("remove", "a list of dotted paths (strings)".into()))
            })
            .collect::<Result<Vec<_>, _>>()?,
        Some(_) => {
            return Err(err(
                "remove",
                "a list of dotted paths, e.g. [\"stages.score\"]".into(),
            ))
        }
    };
    let base_path = if Path::new(&base).is_absolute() {
        PathBuf::from(&base)
    } else {
        dir_of(path).join(&base)
    };
    let text = read(&base_path).map_err(|e| err("base", e.to_string()))?;
    let table: toml::Table =
        toml::from_str(&text).map_err(|e| toml_error(&base_path, &text, &e))?;
    let (mut merged, dir) = resolve_overlay(&base_path, table, chain)?;
    for entry in &removals {
        if !remove_entry(&mut merged, entry) {
            return Err(err(
                "remove",
                format!("`{entry}` is not in the base {}", base_path.display()),
            ));
        }
    }
    merge(&mut merged, overlay);
    Ok((merged, dir))
}

/// Removes the entry at a dotted path (`"stages.score"`); false if there is none.
pub fn remove_entry(table: &mut toml::Table, dotted: &str) -> bool {
    match dotted.split_once('.') {
        None => table.remove(dotted).is_some(),
        Some((head, rest)) => match table.get_mut(head) {
            Some(toml::Value::Table(inner)) => remove_entry(inner, rest),
            _ => false,
        },
    }
}

/// Tables merge key by key; any other value of `from` replaces `into`'s.
fn merge(into: &mut toml::Table, from: toml::Table) {
    for (key, value) in from {
        match (into.get_mut(&key), value) {
            (Some(toml::Value::Table(mine)), toml::Value::Table(theirs)) => merge(mine, theirs),
            (_, value) => {
                into.insert(key, value);
            }
        }
    }
}

fn is_plain_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

fn is_topic_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('/')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '/'))
}

/// Turns a toml error into one naming the stage and field, from the error's span.
fn toml_error(path: &Path, text: &str, e: &toml::de::Error) -> ConfigError {
    let (line, stage) = match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            // The last `[stages.NAME...]` header above the error names the stage.
            let stage = before.lines().rev().find_map(|l| {
                let l = l.trim();
                l.strip_prefix("[stages.").map(|rest| {
                    rest.trim_end_matches(']')
                        .split('.')
                        .next()
                        .unwrap_or("")
                        .to_owned()
                })
            });
            (Some(line), stage)
        }
        None => (None, None),
    };
    let message = e.message().to_owned();
    // serde's messages quote the field: "unknown field `x`", "missing field `x`".
    let field = message.split('`').nth(1).map(str::to_owned);
    let located = match line {
        Some(line) => format!("line {line}: {message}"),
        None => message,
    };
    ConfigError {
        file: path.to_path_buf(),
        stage,
        field,
        message: located,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[run]
recordings_dir = "rec"

[stages.capture]
exe = "sgloc-capture"
outputs = { frames = "cam0/frames" }
params = { source = "dir:images" }

[stages.detect]
exe = "sgloc-detect"
inputs = { frames = "cam0/frames" }
outputs = { detections = "cam0/markers" }
restart = { mode = "on-failure", max_restarts = 2 }
"#;

    fn parse(text: &str) -> Result<PipelineConfig, ConfigError> {
        PipelineConfig::parse(Path::new("conf/pipeline.toml"), text)
    }

    #[test]
    fn parses_graph() {
        let config = parse(GOOD).unwrap();
        assert_eq!(config.stages.len(), 2);
        assert_eq!(config.consumers_of("cam0/frames"), 1);
        assert_eq!(config.stages["detect"].restart.max_restarts, 2);
        assert_eq!(config.recordings_dir(), PathBuf::from("conf/rec"));
    }

    #[test]
    fn unknown_field_names_stage_and_field() {
        let bad = GOOD.replace("restart = {", "retsart = {");
        let e = parse(&bad).unwrap_err();
        assert_eq!(e.stage.as_deref(), Some("detect"));
        assert_eq!(e.field.as_deref(), Some("retsart"));
        let text = e.to_string();
        assert!(
            text.contains("conf/pipeline.toml") && text.contains("retsart"),
            "{text}"
        );
    }

    #[test]
    fn wrong_type_names_field() {
        let bad = GOOD.replace("max_restarts = 2", "max_restarts = \"two\"");
        let e = parse(&bad).unwrap_err();
        assert_eq!(e.stage.as_deref(), Some("detect"));
        assert!(e.to_string().contains("line"), "{e}");
    }

    #[test]
    fn a_stage_may_have_its_own_liveness_deadline() {
        let text = GOOD
            .replace(
                "recordings_dir = \"rec\"",
                "recordings_dir = \"rec\"\nliveness_timeout_ms = 1000",
            )
            .replace(
                "exe = \"sgloc-detect\"",
                "exe = \"sgloc-detect\"\nliveness_timeout_ms = 30000",
            );
        let config = parse(&text).unwrap();
        assert_eq!(
            config.stages["capture"].liveness_timeout_ms(&config.run),
            1000,
            "unset: the run's"
        );
        assert_eq!(
            config.stages["detect"].liveness_timeout_ms(&config.run),
            30000
        );
    }

    #[test]
    fn a_stage_may_run_at_its_own_realtime_priority() {
        let text = GOOD
            .replace(
                "recordings_dir = \"rec\"",
                "recordings_dir = \"rec\"\nrealtime_priority = 50",
            )
            .replace(
                "exe = \"sgloc-detect\"",
                "exe = \"sgloc-detect\"\nrealtime_priority = 0",
            );
        let config = parse(&text).unwrap();
        assert_eq!(
            config.stages["capture"].realtime_priority(&config.run),
            50,
            "unset: the run's"
        );
        assert_eq!(
            config.stages["detect"].realtime_priority(&config.run),
            0,
            "its own, even the normal class"
        );
        let e =
            parse(&text.replace("realtime_priority = 0", "realtime_priority = 100")).unwrap_err();
        assert_eq!(
            (e.stage.as_deref(), e.field.as_deref()),
            (Some("detect"), Some("realtime_priority"))
        );
    }

    #[test]
    fn a_cpu_latency_request_out_of_range_names_the_field() {
        let ok = parse(&GOOD.replace(
            "recordings_dir = \"rec\"",
            "recordings_dir = \"rec\"\ncpu_dma_latency_us = 0",
        ))
        .unwrap();
        assert_eq!(ok.run.cpu_dma_latency_us, Some(0));
        assert_eq!(
            parse(GOOD).unwrap().run.cpu_dma_latency_us,
            None,
            "unset: no request"
        );
        let e = parse(&GOOD.replace(
            "recordings_dir = \"rec\"",
            "recordings_dir = \"rec\"\ncpu_dma_latency_us = 5000000",
        ))
        .unwrap_err();
        assert_eq!(e.field.as_deref(), Some("run.cpu_dma_latency_us"));
    }

    #[test]
    fn restarts_are_counted_within_their_window() {
        let config =
            parse(&GOOD.replace("max_restarts = 2 }", "max_restarts = 2, window_s = 60 }"))
                .unwrap();
        let policy = config.stages["detect"].restart;
        let s = std::time::Duration::from_secs;
        assert!(policy.allows(&[], s(0)));
        assert!(policy.allows(&[s(10)], s(20)));
        assert!(
            !policy.allows(&[s(10), s(30)], s(40)),
            "a third crash within 60 s stops the run"
        );
        assert!(
            policy.allows(&[s(10), s(30)], s(75)),
            "the first restart left the window"
        );
        assert!(
            policy.allows(&[s(0), s(100), s(200), s(300)], s(301)),
            "crashes spread over hours each restart"
        );
        let whole = RestartPolicy {
            window_s: 0.0,
            ..policy
        };
        assert!(
            !whole.allows(&[s(0), s(5000)], s(10_000)),
            "0: over the whole run"
        );
        let never = RestartPolicy {
            mode: RestartMode::Never,
            ..policy
        };
        assert!(!never.allows(&[], s(0)));
        assert_eq!(
            parse(GOOD).unwrap().stages["detect"].restart.window_s,
            600.0,
            "the default window"
        );
        let e = parse(&GOOD.replace("max_restarts = 2 }", "max_restarts = 2, window_s = -1 }"))
            .unwrap_err();
        assert_eq!(
            (e.stage.as_deref(), e.field.as_deref()),
            (Some("detect"), Some("restart.window_s"))
        );
    }

    #[test]
    fn dangling_input_is_rejected() {
        let bad = GOOD.replace(
            "inputs = { frames = \"cam0/frames\" }",
            "inputs = { frames = \"cam1/frames\" }",
        );
        let e = parse(&bad).unwrap_err();
        assert_eq!(e.stage.as_deref(), Some("detect"));
        assert_eq!(e.field.as_deref(), Some("inputs.frames"));
    }

    #[test]
    fn stage_params_errors_name_the_field() {
        #[derive(Debug, Deserialize)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct Params {
            source: String,
            #[serde(default)]
            rate_hz: f64,
        }
        let config = parse(GOOD).unwrap();
        let p: Params = config.stage_params("capture").unwrap();
        assert_eq!(p.source, "dir:images");
        let bad = parse(&GOOD.replace(
            "source = \"dir:images\"",
            "source = \"dir:images\", rate_hz = \"x\"",
        ))
        .unwrap();
        let e = bad.stage_params::<Params>("capture").unwrap_err();
        assert_eq!(e.field.as_deref(), Some("params.rate_hz"));
        assert_eq!(e.stage.as_deref(), Some("capture"));
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("sgloc-config-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// An overlay takes its base, drops what it removes and merges what it sets; its relative
    /// paths start at the base's directory wherever the overlay is.
    #[test]
    fn an_overlay_is_merged_into_its_base() {
        let base_dir = scratch("overlay-base");
        std::fs::write(
            base_dir.join("pipeline.toml"),
            format!("{GOOD}\n[site]\nsheet = \"map.csv\"\n"),
        )
        .unwrap();
        let elsewhere = scratch("overlay-site");
        let overlay = elsewhere.join("site.toml");
        std::fs::write(
            &overlay,
            format!(
                "base = \"{}\"\nremove = [\"stages.detect.restart\"]\n[stages.capture.params]\nrate_hz = 5.0\n[stages.detect]\nrealtime_priority = 10\n",
                base_dir.join("pipeline.toml").display()
            ),
        )
        .unwrap();
        let config = PipelineConfig::load(&overlay).unwrap();
        assert!(config.overlay);
        assert_eq!(config.path, overlay);
        assert_eq!(
            config.stages["capture"].params["source"].as_str(),
            Some("dir:images"),
            "kept from the base"
        );
        assert_eq!(
            config.stages["capture"].params["rate_hz"].as_float(),
            Some(5.0),
            "set by the overlay"
        );
        assert_eq!(
            config.stages["detect"].restart,
            RestartPolicy::default(),
            "removed: the default again"
        );
        assert_eq!(config.stages["detect"].realtime_priority, Some(10));
        assert_eq!(config.site["sheet"].as_str(), Some("map.csv"));
        assert_eq!(config.resolve("map.csv"), base_dir.join("map.csv"));
        assert_eq!(config.recordings_dir(), base_dir.join("rec"));
        let again: toml::Table = toml::from_str(&config.resolved_toml()).unwrap();
        assert_eq!(again, config.resolved);
    }

    #[test]
    fn a_bad_overlay_is_refused_naming_the_file_and_entry() {
        let dir = scratch("overlay-bad");
        std::fs::write(dir.join("pipeline.toml"), GOOD).unwrap();
        let load = |text: &str| {
            let path = dir.join("overlay.toml");
            std::fs::write(&path, text).unwrap();
            PipelineConfig::load(&path).unwrap_err()
        };
        let e = load("base = \"pipeline.toml\"\nremove = [\"stages.nope\"]\n");
        assert!(
            e.file.ends_with("overlay.toml")
                && e.field.as_deref() == Some("remove")
                && e.message.contains("stages.nope"),
            "{e}"
        );
        let e = load("base = \"missing.toml\"\n");
        assert!(
            e.field.as_deref() == Some("base") && e.message.contains("missing.toml"),
            "{e}"
        );
        let e = load("base = \"overlay.toml\"\n");
        assert!(e.message.contains("loop"), "{e}");
        let e =
            load("base = \"pipeline.toml\"\n[stages.detect]\nrestart = { mode = \"sometimes\" }\n");
        assert!(
            e.stage.as_deref() == Some("detect") && e.field.as_deref() == Some("restart.mode"),
            "{e}"
        );
    }

    /// The site is the run's: a stage section carrying its own is refused, not silently used.
    #[test]
    fn a_stage_site_is_refused() {
        let config = parse(&format!(
            "{GOOD}\n[stages.detect.params]\nsite = {{ sheet = \"x.csv\" }}\n"
        ))
        .unwrap();
        let e = config.stage_params::<toml::Table>("detect").unwrap_err();
        assert_eq!(e.field.as_deref(), Some("params.site"));
        assert!(e.message.contains("[site]"), "{e}");
    }
}
