//! What a stage declares: its ports (`PortSpec`, typed by the message they carry), how a
//! source is paced, the `Stage` trait with its hooks, and the check of a stage's section.

use super::*;
use crate::config::FieldError;

/// (node, port, topic, the pipeline's readers of the topic).
pub(super) type OpenInput = fn(&Node<Ipc>, &str, &str, usize) -> Result<Box<dyn InputPort>>;
/// (node, topic, largest frame, the pipeline's readers of the topic).
pub(super) type OpenOutput = fn(&Node<Ipc>, &str, usize, usize) -> Result<Box<dyn OutputPort>>;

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
    pub(super) type_name: fn() -> &'static str,
    pub(super) open_input: OpenInput,
    pub(super) open_output: OpenOutput,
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

pub(super) fn open_message_input<M: Message>(
    node: &Node<Ipc>,
    port: &str,
    topic: &str,
    _readers: usize,
) -> Result<Box<dyn InputPort>> {
    Ok(Box::new(MessageInput::<M>::open(node, port, topic)?))
}

pub(super) fn open_message_output<M: Message>(
    node: &Node<Ipc>,
    topic: &str,
    _max_frame_bytes: usize,
    _readers: usize,
) -> Result<Box<dyn OutputPort>> {
    Ok(Box::new(MessageOutput::<M>::open(node, topic)?))
}

pub(super) fn open_frame_input(
    node: &Node<Ipc>,
    port: &str,
    topic: &str,
    readers: usize,
) -> Result<Box<dyn InputPort>> {
    Ok(Box::new(FrameInput::open(node, port, topic, readers)?))
}

pub(super) fn open_frame_output(
    node: &Node<Ipc>,
    topic: &str,
    max_frame_bytes: usize,
    readers: usize,
) -> Result<Box<dyn OutputPort>> {
    Ok(Box::new(FrameOutput::open(
        node,
        topic,
        max_frame_bytes,
        readers,
    )?))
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
        Self {
            optional: true,
            ..self
        }
    }

    /// The same port as a side input (see `side`); side inputs are optional.
    pub const fn side(self) -> Self {
        Self {
            side: true,
            optional: true,
            ..self
        }
    }

    /// The same port as a feedback input (see `feedback`): a side input the end waits for.
    pub const fn feedback(self) -> Self {
        Self {
            side: true,
            optional: true,
            feedback: true,
            ..self
        }
    }

    /// The same input, handling every sample in order however far behind it falls.
    pub const fn every_sample(self) -> Self {
        Self {
            delivery: Delivery::Every,
            ..self
        }
    }

    /// The same input, handling only the newest sample waiting (older ones are passed over and
    /// counted in the stage's `frames_skipped`).
    pub const fn newest_only(self) -> Self {
        Self {
            delivery: Delivery::Newest,
            ..self
        }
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
                .map(|p| PortDescription {
                    port: p.name.to_owned(),
                    message_type: p.type_name().to_owned(),
                    kind: p.kind.to_owned(),
                    optional: p.optional,
                })
                .collect()
        };
        Self {
            inputs: ports(S::INPUTS),
            outputs: ports(S::OUTPUTS),
        }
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

/// A stage: a pure core behind these hooks, and those of the loop that drives it (`Filter`, a
/// stage with inputs, or `Source`, one without). Handlers get samples borrowed from shared
/// memory.
pub trait Stage: Sized {
    /// The stage's `params` table (use `#[serde(deny_unknown_fields)]`).
    type Params: DeserializeOwned;

    const INPUTS: &'static [PortSpec];
    const OUTPUTS: &'static [PortSpec];

    /// Checks the parameters beyond their types (files exist, names are known), so the
    /// launcher can refuse a bad config before any process starts. Return the field and why.
    fn validate(params: &Self::Params, config: &PipelineConfig) -> Result<(), FieldError>;

    fn new(params: Self::Params, ctx: &mut Context) -> Result<Self>;

    /// Called once the outputs are open, before the first input: a stage may publish its
    /// state here (a restarted stage's last extrinsics, say).
    fn on_start(&mut self, ctx: &mut Context) -> Result<()> {
        let _ = ctx;
        Ok(())
    }

    /// Called when every input ended or a source is exhausted (before end of stream goes
    /// downstream), or a stop was requested: flush what is held, write reports.
    fn on_end(&mut self, ctx: &mut Context) -> Result<()> {
        let _ = ctx;
        Ok(())
    }
}

/// What a stage keeps across its restarts, in `<run>/<stage>.state.json`: `Context::keep_state`
/// saves it when its key changes (what a restarted attempt needs, not the bookkeeping that
/// changes every frame beside it), `Context::resume_state` reads it back.
pub trait RestartState: serde::Serialize + DeserializeOwned {
    type Key: PartialEq + 'static;
    /// The part of the state whose change makes it worth saving again.
    fn key(&self) -> Self::Key;
}

/// A stage driven by its inputs (`run_filter_stage`): the filter loop hands it each sample.
pub trait Filter: Stage {
    /// The stage's inputs, a variant per port of `INPUTS` (declared with `inputs!`; a stage
    /// whose enum names other ports than `INPUTS` does not build).
    type Input<'a>: crate::handles::Inputs<'a>;

    /// One input sample, as its port's variant; `sample` has its sequence, times and port. An
    /// error is logged and the sample skipped; the stage goes on.
    fn on_input<'s>(
        &mut self,
        ctx: &mut Context,
        input: Self::Input<'s>,
        sample: &Received<'s>,
    ) -> Result<()>;

    /// Called once every main input ended, before the stage waits for the feedback on its last
    /// frame: hand on what waits for inputs that will not come.
    fn on_inputs_ended(&mut self, ctx: &mut Context) -> Result<()> {
        let _ = ctx;
        Ok(())
    }
}

/// A stage without inputs (`run_source_stage`): the source loop asks it for the next sample
/// at its pacing, once its readers are there.
pub trait Source: Stage {
    /// How often `produce` is called.
    fn pacing(&self) -> Pacing {
        Pacing::Downstream
    }

    /// Read and publish the next sample.
    fn produce(&mut self, ctx: &mut Context) -> Result<Produced>;

    /// Largest frame an output publisher should preallocate for (a filter's outputs carry
    /// messages, or frames of the default size).
    fn max_frame_bytes(&self) -> usize {
        DEFAULT_MAX_FRAME_BYTES
    }
}

/// Validates a stage's section in `config` (ports and parameters) and returns its parameters
/// (used by the launcher, `--check-config` and the stage itself).
pub fn validate_stage<S: Stage>(
    config: &PipelineConfig,
    stage: &str,
) -> Result<S::Params, ConfigError> {
    let section = config.stage(stage)?;
    check_ports(config, stage, section, S::INPUTS, S::OUTPUTS)?;
    let params: S::Params = config.stage_params(stage)?;
    S::validate(&params, config).map_err(|FieldError { field, message }| {
        // The run's `[site]` is no stage's params (the stage that refused it is still named).
        let field = if field == "site" || field.starts_with("site.") {
            field
        } else {
            format!("params.{field}")
        };
        ConfigError::new(&config.path, Some(stage), Some(&field), message)
    })?;
    Ok(params)
}

pub(super) fn check_ports(
    config: &PipelineConfig,
    stage: &str,
    section: &StageSection,
    inputs: &[PortSpec],
    outputs: &[PortSpec],
) -> Result<(), ConfigError> {
    for (what, declared, given) in [
        ("inputs", inputs, &section.inputs),
        ("outputs", outputs, &section.outputs),
    ] {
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
