//! The runtime every sgloc stage is built on: `pipeline.toml` loading, iceoryx2 ports paired
//! with event services, the event-driven stage loop, and the stage's Rerun recording.

pub mod align;
pub mod background;
pub mod config;
pub mod contract;
pub mod cursor;
pub mod fault;
pub mod handles;
pub mod layout;
pub mod memory;
pub mod pm_qos;
pub mod ports;
pub mod recording;
pub mod resume;
pub mod shm;
pub mod stage;
pub mod stats;
pub mod world_clock;

pub use align::{FrameJoin, Joined};
pub use config::{
    ConfigError, FieldError, PipelineConfig, RestartMode, RestartPolicy, RunSection, StageSection,
};
pub use ports::{run_config, Delivery, FrameOutput, MessageOutput, OutputPort, Received};
pub use stage::{
    new_run_id, recording_path, run_filter_stage, run_source_stage, validate_stage, Context,
    Filter, Pacing, PortSpec, Produced, RestartState, Source, Stage, StageArgs,
};
pub use {anyhow, rerun};

/// Writes `bytes` to `path` through a temporary file beside it and a rename, so a reader (or a
/// restarted stage) never sees half a file, even when the writer is killed.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

/// The guide to writing a stage (`docs/writing-a-stage.md`); its example stage is compiled
/// with the crate's doctests.
#[doc = include_str!("../../../docs/writing-a-stage.md")]
pub mod writing_a_stage {}

/// Everything a stage's code uses, in one place: `use sgloc_runtime::stage_api::*` or name
/// what it takes (see [`writing_a_stage`]).
pub mod stage_api {
    pub use crate::config::{FieldError, PipelineConfig};
    pub use crate::handles::{
        Frame, FrameSender, FramesIn, FramesOut, Input, Inputs, Output, Outputs, Sender,
    };
    pub use crate::ports::{Received, DEFAULT_MAX_FRAME_BYTES};
    pub use crate::stage::{
        run_filter_stage, run_source_stage, Context, Filter, Pacing, PortSpec, Produced,
        RestartState, Source, Stage,
    };
    pub use crate::{inputs, outputs};
}
