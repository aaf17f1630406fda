//! The runtime every sgloc stage is built on: `pipeline.toml` loading, iceoryx2 ports paired
//! with event services, the event-driven stage loop, and the stage's Rerun recording.

pub mod align;
pub mod background;
pub mod config;
pub mod ports;
pub mod recording;
pub mod shm;
pub mod site;
pub mod stage;
pub mod stats;

pub use align::{FrameJoin, Joined};
pub use config::{ConfigError, PipelineConfig, RestartMode, RestartPolicy, RunSection, StageSection};
pub use ports::{run_config, FrameOutput, MessageOutput, OutputPort, Received};
pub use stage::{
    new_run_id, recording_path, run_stage, validate_stage, Context, Pacing, PortSpec, Produced,
    Stage, StageArgs,
};
pub use {anyhow, rerun};
