//! What a stage declares: its ports (`PortSpec`, from `handles`), how a source is paced, the
//! `Stage` trait with its hooks, and the check of a stage's section.

use super::context::Context;
use crate::config::{ConfigError, FieldError, PipelineConfig, StageSection};
use crate::handles::{Inputs, Outputs, PortSpec};
use crate::ports::{Received, DEFAULT_MAX_FRAME_BYTES};
use anyhow::Result;
use serde::de::DeserializeOwned;
use std::time::Duration;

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
/// memory, and the stage's outputs (`out`) resolved once at its start.
pub trait Stage: Sized {
    /// The stage's `params` table (use `#[serde(deny_unknown_fields)]`).
    type Params: DeserializeOwned;
    /// The stage's outputs, a field per port of `OUTPUTS` (declared with `outputs!`, or `()`
    /// for a stage that sends nothing; a stage whose struct names other ports does not build).
    type Outputs: Outputs;

    const INPUTS: &'static [PortSpec];
    const OUTPUTS: &'static [PortSpec];

    /// Checks the parameters beyond their types (files exist, names are known), so the
    /// launcher can refuse a bad config before any process starts. Return the field and why.
    fn validate(params: &Self::Params, config: &PipelineConfig) -> Result<(), FieldError>;

    fn new(params: Self::Params, ctx: &mut Context) -> Result<Self>;

    /// Called once the outputs are open, before the first input: a stage may publish its
    /// state here (a restarted stage's last extrinsics, say).
    fn on_start(&mut self, ctx: &mut Context, out: &Self::Outputs) -> Result<()> {
        let _ = (ctx, out);
        Ok(())
    }

    /// Called when every input ended or a source is exhausted (before end of stream goes
    /// downstream), or a stop was requested: flush what is held, write reports.
    fn on_end(&mut self, ctx: &mut Context, out: &Self::Outputs) -> Result<()> {
        let _ = (ctx, out);
        Ok(())
    }
}

/// A stage driven by its inputs (`run_filter_stage`): the filter loop hands it each sample.
pub trait Filter: Stage {
    /// The stage's inputs, a variant per port of `INPUTS` (declared with `inputs!`; a stage
    /// whose enum names other ports than `INPUTS` does not build).
    type Input<'a>: Inputs<'a>;

    /// One input sample, as its port's variant; `sample` has its sequence, times and port. An
    /// error is logged and the sample skipped; the stage goes on.
    fn on_input<'s>(
        &mut self,
        ctx: &mut Context,
        out: &Self::Outputs,
        input: Self::Input<'s>,
        sample: &Received<'s>,
    ) -> Result<()>;

    /// Called once every main input ended, before the stage waits for the feedback on its last
    /// frame: hand on what waits for inputs that will not come.
    fn on_inputs_ended(&mut self, ctx: &mut Context, out: &Self::Outputs) -> Result<()> {
        let _ = (ctx, out);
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
    fn produce(&mut self, ctx: &mut Context, out: &Self::Outputs) -> Result<Produced>;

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

fn check_ports(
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
