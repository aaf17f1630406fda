//! `sgloc-robot-sim`: what the robot's controller would publish during a simulated crawl
//! session, in step with the camera's frames: each frame's joint encoder readings
//! (`JointState`) and the gait events (`GaitEvent`) that happened by it.
//!
//! It plans the same session as the capture stage's `sim:` source from the same scenario file
//! (planning is deterministic) and reads the frames topic only for the frames' sequence numbers
//! and times, so it stays in step with the camera; it never reads the truth topic.

use anyhow::{anyhow, Result};
use serde::Deserialize;
use sgloc_msgs::{
    encoder_counts_to_rad, rad_to_encoder_counts, GaitEvent, GaitEventKind, JointState, MAX_LEGS, MAX_LEG_JOINTS,
};
use sgloc_runtime::{Context, PipelineConfig, PortSpec, Received, Stage};
use sgloc_sim::plan::{FrameState, PlannedEvent, Session};
use sgloc_sim::scenario::Scenario;
use std::path::Path;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSimParams {
    /// The scenario the capture stage's `sim:` source plays (relative to `pipeline.toml`).
    pub scenario: String,
}

pub struct RobotSim {
    session: Session,
}

/// The controller's joint reading of a frame: the true angles as 17-bit encoders read them.
pub fn joint_state(f: &FrameState, sequence: u64, capture_time_ns: u64) -> JointState {
    let mut msg = JointState {
        sequence,
        capture_time_ns,
        controller_time_ns: capture_time_ns,
        leg_count: f.claws.len().min(MAX_LEGS) as u32,
        joints_per_leg: 2,
        ..Default::default()
    };
    for (leg, claw) in f.claws.iter().enumerate().take(MAX_LEGS) {
        if claw.anchored {
            msg.anchored_mask |= 1 << leg;
        }
        for (j, angle) in f.leg_joints_rad[leg].iter().enumerate().take(MAX_LEG_JOINTS) {
            let counts = rad_to_encoder_counts(*angle);
            msg.leg_encoder_counts[leg][j] = counts;
            msg.leg_joints_rad[leg][j] = encoder_counts_to_rad(counts);
        }
    }
    for (j, angle) in f.arm_joints_rad.iter().enumerate() {
        let counts = rad_to_encoder_counts(*angle);
        msg.arm_encoder_counts[j] = counts;
        msg.arm_joints_rad[j] = encoder_counts_to_rad(counts);
    }
    msg
}

pub fn gait_event(e: &PlannedEvent, sequence: u64, capture_time_ns: u64) -> GaitEvent {
    GaitEvent {
        sequence,
        capture_time_ns,
        controller_time_ns: capture_time_ns,
        kind: e.kind as u32,
        cycle: e.cycle,
        claw: e.claw,
        commanded_body_step_mm: e.step_mm,
        ..Default::default()
    }
}

fn describe(e: &PlannedEvent) -> String {
    match e.kind {
        GaitEventKind::CycleStarted => format!("cycle {} started, body step {:.2?} mm", e.cycle, e.step_mm),
        GaitEventKind::LegReleased => format!("cycle {}: claw {} released", e.cycle, e.claw),
        GaitEventKind::LegAnchored => format!("cycle {}: claw {} anchored", e.cycle, e.claw),
        GaitEventKind::CycleComplete => format!("cycle {} complete", e.cycle),
    }
}

impl Stage for RobotSim {
    type Params = RobotSimParams;
    // Every frame: the controller's stand-in answers each frame with its joint state, however
    // far behind it runs.
    const INPUTS: &'static [PortSpec] = &[PortSpec::frames("frames").every_sample()];
    const OUTPUTS: &'static [PortSpec] =
        &[PortSpec::message::<JointState>("joint_state"), PortSpec::message::<GaitEvent>("gait_events")];

    fn validate(p: &RobotSimParams, config: &PipelineConfig) -> Result<(), (String, String)> {
        let path = config.resolve(&p.scenario);
        let scenario = Scenario::load(&path).map_err(|e| ("scenario".to_owned(), format!("{e:#}")))?;
        Session::plan(&scenario).map_err(|e| ("scenario".to_owned(), format!("{}: {e:#}", path.display())))?;
        Ok(())
    }

    fn new(params: RobotSimParams, ctx: &mut Context) -> Result<Self> {
        let path = ctx.config.resolve(&params.scenario);
        let scenario = Scenario::load(Path::new(&path))?;
        let session = Session::plan(&scenario).map_err(|e| anyhow!("{}: {e}", path.display()))?;
        ctx.info(&format!(
            "scenario {} ({}): {} frames, {} cycles, {} gait events",
            scenario.name,
            path.display(),
            session.frame_count(),
            scenario.cycles(),
            session.events.len()
        ));
        Ok(Self { session })
    }

    fn on_input(&mut self, ctx: &mut Context, _input: usize, sample: Received<'_>) -> Result<()> {
        let (header, _) = sample.frame()?;
        let count = self.session.frame_count() as u64;
        // A repeated session plays the same crawl again: frame `sequence` is its place in plays.
        let index = (header.sequence % count) as u32;
        let f = &self.session.frames[index as usize];
        let mut events = 0;
        // Events first: the joint state says how many went out for its frame.
        for e in self.session.events.iter().filter(|e| e.frame == index) {
            ctx.send(1, &gait_event(e, header.sequence, header.capture_time_ns))?;
            events += 1;
            let _ = ctx.rec.log("robot/gait", &rerun::TextLog::new(describe(e)).with_level(rerun::TextLogLevel::INFO));
        }
        let mut joints = joint_state(f, header.sequence, header.capture_time_ns);
        joints.gait_event_count = events;
        ctx.send(0, &joints)?;
        for leg in 0..joints.leg_count as usize {
            for j in 0..joints.joints_per_leg as usize {
                let _ = ctx.rec.log(
                    format!("robot/joints/claw{}/joint{j}_rad", leg + 1),
                    &rerun::Scalars::single(joints.leg_joints_rad[leg][j]),
                );
            }
        }
        let _ = ctx.rec.log("robot/anchored_claws", &rerun::Scalars::single(joints.anchored_mask.count_ones() as f64));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoders_read_the_true_angles_to_a_count() {
        let scenario = Scenario::parse("[[path]]\ncols = 4\n", "t").unwrap();
        let session = Session::plan(&scenario).unwrap();
        let step = std::f64::consts::TAU / sgloc_msgs::ENCODER_COUNTS_PER_TURN as f64;
        for f in &session.frames {
            let msg = joint_state(f, 7, 9);
            assert_eq!(msg.leg_count, 4);
            assert_eq!(msg.anchored_mask.count_ones() as usize, f.claws.iter().filter(|c| c.anchored).count());
            for leg in 0..4 {
                for j in 0..2 {
                    assert!((msg.leg_joints_rad[leg][j] - f.leg_joints_rad[leg][j]).abs() <= step / 2.0 + 1e-12);
                    assert_eq!(msg.leg_encoder_counts[leg][j] >> sgloc_msgs::ENCODER_BITS, 0);
                }
            }
        }
    }
}
