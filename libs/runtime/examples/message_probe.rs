//! A stage of your own, built on the runtime like the built-in ones: it subscribes to any of
//! the robot controller's and the simulator's topics that `pipeline.toml` connects and writes
//! every message it receives as a JSON line to `params.out`. It shows what a user's stage needs
//! (`Stage` and `Filter` impls and `run_filter_stage` in `main`), and the tests use it to check that new message
//! types travel between processes.
//!
//! Swap it in with `exe = "target/release/examples/message_probe"` (a path, relative to the
//! pipeline file) and connect any of the inputs `joint_state`, `gait_events`, `truth`,
//! `detections`.

use anyhow::Result;
use serde::Deserialize;
use serde_json::json;
use sgloc_msgs::{GaitEvent, GroundTruth, JointState, MarkerDetections};
use sgloc_runtime::stage_api::{
    Context, FieldError, Filter, Input, PipelineConfig, PortSpec, Received, Stage,
};
use std::io::Write;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Params {
    /// JSON-lines file to append to.
    out: String,
}

struct Probe {
    out: std::fs::File,
}

// Each port declared once, with its type; the handler asks which one a sample came in on.
const JOINTS: Input<JointState> = Input::new("joint_state");
const GAIT: Input<GaitEvent> = Input::new("gait_events");
const TRUTH: Input<GroundTruth> = Input::new("truth");
const DETECTIONS: Input<MarkerDetections> = Input::new("detections");

impl Stage for Probe {
    type Params = Params;
    type Outputs = ();
    const INPUTS: &'static [PortSpec] = &[
        JOINTS.spec().optional(),
        GAIT.spec().optional(),
        TRUTH.spec().optional(),
        DETECTIONS.spec().optional(),
    ];
    const OUTPUTS: &'static [PortSpec] = &[];

    fn validate(_: &Params, _: &PipelineConfig) -> Result<(), FieldError> {
        Ok(())
    }

    fn new(params: Params, ctx: &mut Context) -> Result<Self> {
        let path = ctx.config.resolve(&params.out);
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)?;
        Ok(Self { out })
    }
}

sgloc_runtime::inputs! {
    enum ProbeInput<'a> {
        Joints(JOINTS: &'a JointState),
        Gait(GAIT: &'a GaitEvent),
        Truth(TRUTH: &'a GroundTruth),
        Detections(DETECTIONS: &'a MarkerDetections),
    }
}

impl Filter for Probe {
    type Input<'a> = ProbeInput<'a>;

    fn on_input<'s>(
        &mut self,
        _ctx: &mut Context,
        _: &(),
        input: ProbeInput<'s>,
        _sample: &Received<'s>,
    ) -> Result<()> {
        let line = match input {
            ProbeInput::Joints(m) => {
                json!({"port": "joint_state", "sequence": m.sequence, "controller_time_ns": m.controller_time_ns,
                   "anchored_mask": m.anchored_mask, "gait_events_published": m.gait_events_published,
                   "leg_joints_rad": m.leg_joints_rad, "leg_encoder_counts": m.leg_encoder_counts})
            }
            ProbeInput::Gait(m) => {
                json!({"port": "gait_events", "sequence": m.sequence, "controller_time_ns": m.controller_time_ns,
                   "kind": m.kind, "cycle": m.cycle, "claw": m.claw, "step_mm": m.commanded_body_step_mm})
            }
            ProbeInput::Truth(m) => {
                let visible: Vec<u32> = m
                    .markers()
                    .iter()
                    .filter(|t| t.visible == 1)
                    .map(|t| t.marker_id)
                    .collect();
                json!({"port": "truth", "sequence": m.sequence, "capture_time_ns": m.capture_time_ns, "cycle": m.cycle, "phase": m.phase,
                   "body_x_mm": m.body_x_mm, "visible_markers": visible})
            }
            ProbeInput::Detections(m) => {
                let ids: Vec<u32> = m.markers().iter().map(|d| d.marker_id).collect();
                json!({"port": "detections", "sequence": m.sequence, "marker_ids": ids})
            }
        };
        writeln!(self.out, "{line}")?;
        Ok(())
    }
}

fn main() -> std::process::ExitCode {
    sgloc_runtime::run_filter_stage::<Probe>()
}
