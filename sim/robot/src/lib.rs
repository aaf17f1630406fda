//! `sgloc-robot-sim`: the robot's controller during a simulated crawl session, as a plant
//! controller is: it latches its joint encoders at its own rate on its own clock and publishes
//! each reading (`JointState`) and each gait event (`GaitEvent`) as it happens. It knows nothing
//! of camera frames.
//!
//! It plans the same session as the capture stage's `sim:` source from the same scenario file
//! (planning is deterministic) and follows the simulated world's clock the capture starts
//! (`<run>/sim_clock.json`): the robot is where the session has it at that moment, its joints
//! between two frames' states, its gait events half a frame before the frame that first shows
//! them. Its own clock runs off the host's by `clock_offset_ms`, `drift_ppm`, a random
//! `jitter_ms` on each stamp and an optional `clock_step` (a controller whose clock is set
//! mid-session): the stages must map it. It never reads the truth topic.

use anyhow::{anyhow, Result};
use serde::Deserialize;
use sgloc_msgs::{
    encoder_counts_to_rad, rad_to_encoder_counts, GaitEvent, GaitEventKind, JointState, MAX_LEGS,
    MAX_LEG_JOINTS,
};
use sgloc_runtime::stage_api::{
    Context, FieldError, Output, Pacing, PipelineConfig, PortSpec, Produced, Sender, Source, Stage,
};

const JOINTS: Output<JointState> = Output::new("joint_state");
const GAIT: Output<GaitEvent> = Output::new("gait_events");

sgloc_runtime::outputs! {
    pub struct RobotOut {
        joints(JOINTS): Sender<JointState>,
        gait(GAIT): Sender<GaitEvent>,
    }
}
use sgloc_runtime::world_clock::WorldClock;
use sgloc_sim::plan::{FrameState, PlannedEvent, Session};
use sgloc_sim::scenario::Scenario;
use std::path::Path;
use std::time::Duration;

fn default_rate_hz() -> f64 {
    200.0
}

/// The controller's clock stepped (set by hand, or by a time server) `at_s` into the session.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ClockStep {
    pub at_s: f64,
    pub by_ms: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSimParams {
    /// The scenario the capture stage's `sim:` source plays (relative to `pipeline.toml`).
    pub scenario: String,
    /// Readings a second (a plant controller: 100 to 1000).
    #[serde(default = "default_rate_hz")]
    pub rate_hz: f64,
    /// The controller's clock minus the host's, ms.
    #[serde(default)]
    pub clock_offset_ms: f64,
    /// How fast the controller's clock gains on the host's, parts per million.
    #[serde(default)]
    pub drift_ppm: f64,
    /// Standard deviation of each stamp's error, ms.
    #[serde(default)]
    pub jitter_ms: f64,
    #[serde(default)]
    pub clock_step: Option<ClockStep>,
}

/// What a restarted controller resumes from: the world time up to which its events went out.
#[derive(Debug, Clone, Copy, serde::Serialize, Deserialize)]
struct EventLog {
    published_until_frames: f64,
}

pub struct RobotSim {
    session: Session,
    params: RobotSimParams,
    world: WorldClock,
    /// Readings and events published since this process started (a restarted controller
    /// counts from 0 again).
    readings: u64,
    events: u64,
    /// Where the world was at the last reading, frames since its epoch.
    last_frames: f64,
    /// When the last reading was taken (host clock, ns).
    last_reading_ns: Option<u64>,
    noise: u64,
}

/// Most readings a starved controller process sends at once to cover the time it missed.
const MAX_CATCH_UP: u64 = 64;

/// The true joint angles `w` of the way from frame `a` to frame `b`, with `b`'s anchored claws
/// where `anchored_b` (the events between them happened), read as 17-bit encoders.
pub fn joint_state(a: &FrameState, b: &FrameState, w: f64, anchored: &[bool]) -> JointState {
    let mut msg = JointState {
        leg_count: a.claws.len().min(MAX_LEGS) as u32,
        joints_per_leg: 2,
        ..Default::default()
    };
    let lerp = |x: f64, y: f64| x + w * (y - x);
    for leg in 0..a.claws.len().min(MAX_LEGS) {
        if anchored.get(leg).copied().unwrap_or(false) {
            msg.anchored_mask |= 1 << leg;
        }
        for j in 0..a.leg_joints_rad[leg].len().min(MAX_LEG_JOINTS) {
            let counts =
                rad_to_encoder_counts(lerp(a.leg_joints_rad[leg][j], b.leg_joints_rad[leg][j]));
            msg.leg_encoder_counts[leg][j] = counts;
            msg.leg_joints_rad[leg][j] = encoder_counts_to_rad(counts);
        }
    }
    for j in 0..a.arm_joints_rad.len() {
        let counts = rad_to_encoder_counts(lerp(a.arm_joints_rad[j], b.arm_joints_rad[j]));
        msg.arm_encoder_counts[j] = counts;
        msg.arm_joints_rad[j] = encoder_counts_to_rad(counts);
    }
    msg
}

pub fn gait_event(e: &PlannedEvent) -> GaitEvent {
    GaitEvent {
        kind: e.kind as u32,
        cycle: e.cycle,
        claw: e.claw,
        commanded_body_step_mm: e.step_mm,
        ..Default::default()
    }
}

fn describe(e: &PlannedEvent) -> String {
    match e.kind {
        GaitEventKind::CycleStarted => {
            format!("cycle {} started, body step {:.2?} mm", e.cycle, e.step_mm)
        }
        GaitEventKind::LegReleased => format!("cycle {}: claw {} released", e.cycle, e.claw),
        GaitEventKind::LegAnchored => format!("cycle {}: claw {} anchored", e.cycle, e.claw),
        GaitEventKind::CycleComplete => format!("cycle {} complete", e.cycle),
    }
}

/// Frames since the world's epoch at which a planned event happens: half a frame before the
/// frame that first shows it (between the two frames' states).
pub fn event_frames(play: u64, frames_per_play: u32, e: &PlannedEvent) -> f64 {
    (play * frames_per_play as u64) as f64 + e.frame as f64 - 0.5
}

impl RobotSim {
    /// The robot at `frames` since the world's epoch: the state between the two frames around
    /// it, the claws anchored as the events up to then left them.
    pub fn state_at(&self, frames: f64) -> JointState {
        let n = self.session.frames.len();
        let in_play = frames.max(0.0) % n as f64;
        let play_ended = frames >= self.world.total_frames() as f64 - 1.0;
        let (i, w) = if play_ended {
            (n - 1, 0.0)
        } else {
            (in_play.floor() as usize, in_play.fract())
        };
        let (a, b) = (
            &self.session.frames[i],
            &self.session.frames[(i + 1).min(n - 1)],
        );
        // The anchored claws change at the events, half way to the next frame.
        let anchored: Vec<bool> = if w >= 0.5 && i + 1 < n { b } else { a }
            .claws
            .iter()
            .map(|c| c.anchored)
            .collect();
        joint_state(a, b, w, &anchored)
    }

    /// The controller's clock at host time `host_ns`.
    fn controller_ns(&mut self, host_ns: u64) -> u64 {
        let p = &self.params;
        let since_s = (host_ns as f64 - self.world.epoch_ns as f64) / 1e9;
        let step = p
            .clock_step
            .filter(|s| since_s >= s.at_s)
            .map_or(0.0, |s| s.by_ms);
        let jitter = if p.jitter_ms > 0.0 {
            p.jitter_ms * gauss(&mut self.noise)
        } else {
            0.0
        };
        let ms = p.clock_offset_ms + p.drift_ppm * 1e-6 * since_s * 1e3 + step + jitter;
        (host_ns as f64 + ms * 1e6).max(0.0) as u64
    }
}

fn gauss(seed: &mut u64) -> f64 {
    let mut u = || {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64 / (1u64 << 53) as f64).max(1e-300)
    };
    let (a, b) = (u(), u());
    (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
}

/// Waits (bounded) for the capture to start the simulated world.
fn wait_for_world(ctx: &mut Context) -> Result<WorldClock> {
    let started = std::time::Instant::now();
    let mut said = false;
    loop {
        if let Some(w) = WorldClock::read(&ctx.run_dir)? {
            return Ok(w);
        }
        if !said && started.elapsed() > Duration::from_secs(2) {
            ctx.info("waiting for the capture to start the simulated world (sim_clock.json)");
            said = true;
        }
        if started.elapsed() > Duration::from_secs(3600) {
            return Err(anyhow!("the simulated world did not start within an hour"));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

impl Stage for RobotSim {
    type Params = RobotSimParams;
    type Outputs = RobotOut;
    const INPUTS: &'static [PortSpec] = &[];
    const OUTPUTS: &'static [PortSpec] = &[JOINTS.spec(), GAIT.spec()];

    fn validate(p: &RobotSimParams, config: &PipelineConfig) -> Result<(), FieldError> {
        let path = config.resolve(&p.scenario);
        let scenario =
            Scenario::load(&path).map_err(|e| FieldError::new("scenario", format!("{e:#}")))?;
        Session::plan(&scenario)
            .map_err(|e| FieldError::new("scenario", format!("{}: {e:#}", path.display())))?;
        if !(p.rate_hz.is_finite() && (1.0..=10_000.0).contains(&p.rate_hz)) {
            return Err(FieldError::new(
                "rate_hz",
                format!("{}: 1 to 10000 readings a second", p.rate_hz),
            ));
        }
        for (field, v) in [
            ("clock_offset_ms", p.clock_offset_ms),
            ("drift_ppm", p.drift_ppm),
            ("jitter_ms", p.jitter_ms),
        ] {
            if !v.is_finite() {
                return Err(FieldError::new(field, "must be a finite number"));
            }
        }
        if p.jitter_ms < 0.0 {
            return Err(FieldError::new("jitter_ms", "must be >= 0"));
        }
        Ok(())
    }

    fn new(params: RobotSimParams, ctx: &mut Context) -> Result<Self> {
        let path = ctx.config.resolve(&params.scenario);
        let scenario = Scenario::load(Path::new(&path))?;
        let session = Session::plan(&scenario).map_err(|e| anyhow!("{}: {e}", path.display()))?;
        ctx.info(&format!(
            "scenario {} ({}): {} frames, {} cycles, {} gait events; readings at {} Hz, clock offset {} ms, drift {} ppm, jitter {} ms{}",
            scenario.name,
            path.display(),
            session.frame_count(),
            scenario.cycles(),
            session.events.len(),
            params.rate_hz,
            params.clock_offset_ms,
            params.drift_ppm,
            params.jitter_ms,
            params.clock_step.map_or(String::new(), |s| format!(", clock step of {} ms at {} s", s.by_ms, s.at_s)),
        ));
        let world = wait_for_world(ctx)?;
        if world.frames_per_play != session.frame_count() {
            return Err(anyhow!(
                "the capture plays {} frames a play, this scenario plans {}: not the same session",
                world.frames_per_play,
                session.frame_count()
            ));
        }
        let now = world.frames_at(sgloc_runtime::stats::realtime_ns());
        // A restarted controller keeps its gait log: the events it had not published before it
        // went down go out first, each stamped when it happened (its readings of that time are
        // lost).
        let last_frames = match ctx.load_state::<EventLog>()? {
            Some(log) => {
                ctx.warn(&format!(
                    "restarted: the world is at frame {now:.1}; the gait events since frame {:.1} go out now, stamped when they happened",
                    log.published_until_frames
                ));
                log.published_until_frames
            }
            None => now,
        };
        let noise = 0x5eed ^ u64::from(ctx.attempt);
        Ok(Self {
            session,
            params,
            world,
            readings: 0,
            events: 0,
            last_frames,
            last_reading_ns: None,
            noise,
        })
    }
}

impl Source for RobotSim {
    fn pacing(&self) -> Pacing {
        Pacing::Interval(Duration::from_secs_f64(1.0 / self.params.rate_hz))
    }

    fn produce(&mut self, ctx: &mut Context, out: &RobotOut) -> Result<Produced> {
        let now = sgloc_runtime::stats::realtime_ns();
        // The session is over once its last frame is covered by a reading after it.
        if self.world.frames_at(now) > self.world.total_frames() as f64 + 1.0 {
            return Ok(Produced::Exhausted);
        }
        // A plant controller samples on its own machine whatever this one is doing: the
        // readings it would have taken while this process was starved of the CPU go out now,
        // each stamped when it was taken (late, as over a busy link), not one reading spanning
        // the gap (which the pipeline would interpolate across a step of the body).
        let period = (1e9 / self.params.rate_hz) as u64;
        let mut at = match self.last_reading_ns {
            Some(last) if now > last + 2 * period => {
                (last + period).max(now - MAX_CATCH_UP * period)
            }
            _ => now,
        };
        loop {
            self.publish_at(ctx, out, at)?;
            if at + period / 2 >= now {
                break;
            }
            at = (at + period).min(now);
        }
        self.last_reading_ns = Some(now);
        Ok(Produced::Sent)
    }
}

impl RobotSim {
    /// The gait events due by host time `host`, then the reading taken then.
    fn publish_at(&mut self, ctx: &mut Context, out: &RobotOut, host: u64) -> Result<()> {
        let frames = self.world.frames_at(host);
        // Events since the last reading, in order, each stamped when it happened.
        let per_play = self.world.frames_per_play;
        let first_play = (self.last_frames.max(0.0) / per_play as f64).floor() as u64;
        let last_play = (frames.max(0.0) / per_play as f64).floor() as u64;
        let mut due = Vec::new();
        for play in first_play..=last_play.min(self.world.plays.max(1) as u64 - 1) {
            for e in &self.session.events {
                let at = event_frames(play, per_play, e);
                if at > self.last_frames && at <= frames {
                    due.push((at, *e));
                }
            }
        }
        let published = !due.is_empty();
        for (at, e) in due {
            let at_host = self.world.epoch_ns as f64 + at * self.world.period_ns as f64;
            let mut msg = gait_event(&e);
            msg.sequence = self.events;
            msg.controller_time_ns = self.controller_ns(at_host as u64);
            ctx.send(&out.gait, &msg)?;
            self.events += 1;
            let _ = ctx.rec.log(
                "robot/gait",
                &rerun::TextLog::new(describe(&e)).with_level(rerun::TextLogLevel::INFO),
            );
        }
        self.last_frames = self.last_frames.max(frames);
        if published {
            ctx.save_state(&EventLog {
                published_until_frames: self.last_frames,
            })?;
        }
        let mut joints = self.state_at(frames);
        joints.sequence = self.readings;
        joints.controller_time_ns = self.controller_ns(host);
        joints.gait_events_published = self.events as u32;
        ctx.send(&out.joints, &joints)?;
        self.readings += 1;
        // The readings at a tenth of their rate into the recording: enough to plot them.
        if self.readings % 10 == 1 {
            ctx.rec
                .set_timestamp_nanos_since_epoch("capture_time", host as i64);
            for leg in 0..joints.leg_count as usize {
                for j in 0..joints.joints_per_leg as usize {
                    let _ = ctx.rec.log(
                        format!("robot/joints/claw{}/joint{j}_rad", leg + 1),
                        &rerun::Scalars::single(joints.leg_joints_rad[leg][j]),
                    );
                }
            }
            let _ = ctx.rec.log(
                "robot/anchored_claws",
                &rerun::Scalars::single(joints.anchored_mask.count_ones() as f64),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sim(text: &str) -> RobotSim {
        let scenario = Scenario::parse(text, "t").unwrap();
        let session = Session::plan(&scenario).unwrap();
        let world = WorldClock {
            epoch_ns: 1_000_000_000_000,
            period_ns: 100_000_000,
            frames_per_play: session.frame_count(),
            plays: 1,
        };
        let params = RobotSimParams {
            scenario: String::new(),
            rate_hz: 200.0,
            clock_offset_ms: 0.0,
            drift_ppm: 0.0,
            jitter_ms: 0.0,
            clock_step: None,
        };
        RobotSim {
            session,
            params,
            world,
            readings: 0,
            events: 0,
            last_frames: 0.0,
            last_reading_ns: None,
            noise: 1,
        }
    }

    #[test]
    fn at_each_frame_the_encoders_read_that_frames_true_angles_to_a_count() {
        let s = sim("[[path]]\ncols = 4\n");
        let step = std::f64::consts::TAU / sgloc_msgs::ENCODER_COUNTS_PER_TURN as f64;
        for f in &s.session.frames {
            let msg = s.state_at(f.index as f64);
            assert_eq!(msg.leg_count, 4);
            assert_eq!(
                msg.anchored_mask.count_ones() as usize,
                f.claws.iter().filter(|c| c.anchored).count(),
                "frame {}",
                f.index
            );
            for leg in 0..4 {
                for j in 0..2 {
                    assert!(
                        (msg.leg_joints_rad[leg][j] - f.leg_joints_rad[leg][j]).abs()
                            <= step / 2.0 + 1e-12
                    );
                    assert_eq!(
                        msg.leg_encoder_counts[leg][j] >> sgloc_msgs::ENCODER_BITS,
                        0
                    );
                }
            }
        }
    }

    #[test]
    fn between_frames_the_joints_move_and_the_claws_change_at_the_events() {
        let s = sim("[[path]]\ncols = 4\n");
        let released = s
            .session
            .events
            .iter()
            .find(|e| e.kind == GaitEventKind::LegReleased)
            .unwrap();
        let leg = (released.claw - 1) as usize;
        let at = event_frames(0, s.world.frames_per_play, released);
        assert!(s.state_at(at - 0.01).is_anchored(leg) && !s.state_at(at + 0.01).is_anchored(leg));
        // Half way between two frames, the joints are half way.
        let (a, b) = (
            &s.session.frames[released.frame as usize - 1],
            &s.session.frames[released.frame as usize],
        );
        let mid = s.state_at(at);
        let want = 0.5 * (a.leg_joints_rad[leg][0] + b.leg_joints_rad[leg][0]);
        assert!(
            (mid.leg_joints_rad[leg][0] - want).abs() < 1e-4,
            "{} vs {want}",
            mid.leg_joints_rad[leg][0]
        );
    }

    #[test]
    fn the_controller_clock_runs_off_the_hosts_as_configured() {
        let mut s = sim("[[path]]\ncols = 4\n");
        s.params.clock_offset_ms = 50.0;
        s.params.drift_ppm = 100.0;
        s.params.clock_step = Some(ClockStep {
            at_s: 5.0,
            by_ms: 1000.0,
        });
        let epoch = s.world.epoch_ns;
        assert_eq!(s.controller_ns(epoch), epoch + 50_000_000);
        // 10 s in: 50 ms + 1 ms of drift + the step.
        assert_eq!(
            s.controller_ns(epoch + 10_000_000_000),
            epoch + 10_000_000_000 + 1_051_000_000
        );
    }
}
