//! `sgloc-fuse`: the robot on the tube sheet from the snapped claws and the controller's joint
//! angles: body centre and heading, the tubes the two probe guides face, and whether the arm
//! stays inside the tube field.
//!
//! Inputs: `snapped` (SnappedClaws) and `joint_state` (JointState), joined by frame, and
//! `gait_events` (GaitEvent, optional). Output: `robot_pose` (RobotPose), one per frame, for
//! other robot processes.
//!
//! A claw seen at this frame stands in its snapped tube. A hidden claw that stayed anchored
//! keeps its tube; a hidden claw that anchored somewhere new is placed by the kinematics (body
//! pose from the other claws plus its leg's joints) and snapped. With no marker seen the pose
//! is kinematics-only and says so. A step is known from the gait events since the last frame
//! handled, not only from the anchored mask at this one: a claw can lift and anchor again
//! between two frames handled (a slow scan makes detect skip frames), and its old tube would
//! then be kept.

use anyhow::{anyhow, Result};
use nalgebra::Point2;
use serde::Deserialize;
use sgloc_domain::controller_join::ControllerJoin;
use sgloc_domain::site::site_of;
use sgloc_geometry::robot::{BodyPose, RobotModel};
use sgloc_geometry::{TubeId, TubeSheet};
use sgloc_msgs::{
    GaitEvent, GaitEventKind, GuideTube, JointState, PoseClaw, PoseSource, RobotPose, SnappedClaws,
    CLAW_ANCHORED, CLAW_FROM_KINEMATICS, CLAW_FROM_VISION, CLAW_NEEDS_REVIEW, CLAW_SNAPPED,
    MAX_LEGS,
};
use sgloc_runtime::stage_api::{
    Context, FieldError, Filter, Input, Output, PipelineConfig, PortSpec, Received, Sender, Stage,
};
use std::collections::BTreeMap;

mod ledger;
pub use ledger::CycleLedger;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FuseParams {
    /// How the controller's clock maps to the host's, and how long a frame waits for it.
    #[serde(default)]
    pub controller: sgloc_domain::controller::ControllerParams,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct ClawTube {
    tube: TubeId,
    centre: Point2<f64>,
    from_vision: bool,
    review: bool,
}

pub struct FuseCore {
    robot: RobotModel,
    sheet: TubeSheet,
    tubes: BTreeMap<u32, ClawTube>,
    last_pose: Option<BodyPose>,
}

impl FuseCore {
    pub fn new(robot: RobotModel, sheet: TubeSheet) -> Self {
        Self {
            robot,
            sheet,
            tubes: BTreeMap::new(),
            last_pose: None,
        }
    }

    fn leg_joints(joints: &JointState, leg: usize) -> Vec<f64> {
        let n = (joints.joints_per_leg as usize).min(sgloc_msgs::MAX_LEG_JOINTS);
        joints.leg_joints_rad[leg][..n].to_vec()
    }

    /// Body pose fitted to the claws in known tubes (two or more); with one, the last heading.
    fn body_pose(&self, joints: &JointState) -> Option<(BodyPose, f64)> {
        let anchored: Vec<(u32, Point2<f64>, Vec<f64>)> = self
            .tubes
            .iter()
            .filter_map(|(claw, t)| {
                let leg = (*claw as usize).checked_sub(1).filter(|l| *l < MAX_LEGS)?;
                Some((*claw, t.centre, Self::leg_joints(joints, leg)))
            })
            .collect();
        if anchored.len() >= 2 {
            return self.robot.body_pose(&anchored).ok();
        }
        let (claw, centre, q) = anchored.first()?;
        let heading = self.last_pose?.heading_rad;
        let leg = self.robot.legs.iter().find(|l| l.claw == *claw)?;
        let in_body = leg.forward(q).ok()?;
        let centre = centre - nalgebra::Rotation2::new(heading) * in_body.coords;
        Some((
            BodyPose {
                centre_mm: centre,
                heading_rad: heading,
            },
            0.0,
        ))
    }

    /// A frame without the controller's joint state: each claw seen in its snapped tube, no
    /// body, no guides, `POSE_FLAG_NO_KINEMATICS` set. The tubes known are forgotten (a claw
    /// may have stepped meanwhile).
    pub fn without_kinematics(&mut self, snapped: &SnappedClaws) -> RobotPose {
        self.tubes.clear();
        let mut pose = RobotPose {
            sequence: snapped.sequence,
            capture_time_ns: snapped.capture_time_ns,
            cycle: snapped.cycle,
            flags: sgloc_msgs::POSE_FLAG_NO_KINEMATICS,
            pose_source: PoseSource::None as u32,
            ..Default::default()
        };
        for (slot, s) in snapped.claws().iter().take(MAX_LEGS).enumerate() {
            let mut c = PoseClaw {
                claw: s.claw,
                ..Default::default()
            };
            if s.claw_flags & CLAW_SNAPPED != 0 {
                c.claw_flags = CLAW_SNAPPED | CLAW_FROM_VISION | (s.claw_flags & CLAW_NEEDS_REVIEW);
                c.tube_row = s.tube_row;
                c.tube_col = s.tube_col;
                c.x_mm = s.snapped_mm[0];
                c.y_mm = s.snapped_mm[1];
                pose.vision_claws += 1;
                if s.claw_flags & CLAW_NEEDS_REVIEW != 0 {
                    pose.review_mask |= 1 << (s.claw - 1).min(31);
                }
            }
            pose.claws[slot] = c;
            pose.claw_count = slot as u32 + 1;
        }
        pose
    }

    /// The pose at a frame from its snapped claws, the joints at its exposure and the gait
    /// events since the last frame handled (a claw released among them left its tube, whatever
    /// the mask says now).
    pub fn process(
        &mut self,
        snapped: &SnappedClaws,
        joints: &JointState,
        events: &[GaitEvent],
    ) -> RobotPose {
        let mut pose = RobotPose {
            sequence: snapped.sequence,
            capture_time_ns: snapped.capture_time_ns,
            cycle: snapped.cycle,
            ..Default::default()
        };
        let legs = (joints.leg_count as usize).min(MAX_LEGS);
        let anchored = |claw: u32| {
            claw >= 1 && (claw as usize) <= legs && joints.is_anchored(claw as usize - 1)
        };
        // A claw that stepped since the last frame, or is in the air, has left its tube.
        for e in events
            .iter()
            .filter(|e| GaitEventKind::from_u32(e.kind) == Some(GaitEventKind::LegReleased))
        {
            self.tubes.remove(&e.claw);
        }
        self.tubes.retain(|claw, _| anchored(*claw));
        let mut vision = 0;
        for s in snapped.claws() {
            if s.claw_flags & CLAW_SNAPPED != 0 && anchored(s.claw) {
                let tube = TubeId {
                    row: s.tube_row,
                    col: s.tube_col,
                };
                let centre = Point2::new(s.snapped_mm[0], s.snapped_mm[1]);
                self.tubes.insert(
                    s.claw,
                    ClawTube {
                        tube,
                        centre,
                        from_vision: true,
                        review: s.claw_flags & CLAW_NEEDS_REVIEW != 0,
                    },
                );
                vision += 1;
            }
        }
        let seen: Vec<u32> = snapped
            .claws()
            .iter()
            .filter(|s| s.claw_flags & CLAW_SNAPPED != 0 && anchored(s.claw))
            .map(|s| s.claw)
            .collect();
        for t in self.tubes.iter_mut().filter(|(c, _)| !seen.contains(c)) {
            t.1.from_vision = false;
        }
        // Hidden claws that anchored in a tube not yet known: placed by the kinematics.
        let mut body = self.body_pose(joints);
        if let Some((b, _)) = body {
            let mut placed = false;
            for spec in &self.robot.claws {
                if !anchored(spec.claw) || self.tubes.contains_key(&spec.claw) {
                    continue;
                }
                let Some(leg) = self.robot.legs.iter().find(|l| l.claw == spec.claw) else {
                    continue;
                };
                let Ok(in_body) = leg.forward(&Self::leg_joints(joints, spec.claw as usize - 1))
                else {
                    continue;
                };
                if let Some(snap) = self.sheet.snap(&b.to_world(&in_body)) {
                    if snap.distance_mm < self.sheet.pitch_mm() / 2.0 {
                        self.tubes.insert(
                            spec.claw,
                            ClawTube {
                                tube: snap.tube,
                                centre: snap.centre_mm,
                                from_vision: false,
                                review: false,
                            },
                        );
                        placed = true;
                    }
                }
            }
            if placed {
                body = self.body_pose(joints);
            }
        }
        pose.vision_claws = vision;
        let Some((b, rms)) = body else {
            pose.pose_source = PoseSource::None as u32;
            return pose;
        };
        self.last_pose = Some(b);
        let anchored_count = (1..=legs as u32).filter(|c| anchored(*c)).count() as u32;
        pose.pose_source = if vision == 0 {
            PoseSource::KinematicsOnly
        } else if vision >= anchored_count {
            PoseSource::Vision
        } else {
            PoseSource::VisionAndKinematics
        } as u32;
        pose.body_x_mm = b.centre_mm.x;
        pose.body_y_mm = b.centre_mm.y;
        pose.body_heading_rad = b.heading_rad;
        pose.fit_rms_mm = rms;
        for (slot, spec) in self.robot.claws.iter().take(MAX_LEGS).enumerate() {
            let mut c = PoseClaw {
                claw: spec.claw,
                ..Default::default()
            };
            if let Some(t) = self.tubes.get(&spec.claw) {
                c.claw_flags = CLAW_ANCHORED
                    | CLAW_SNAPPED
                    | if t.from_vision {
                        CLAW_FROM_VISION
                    } else {
                        CLAW_FROM_KINEMATICS
                    };
                if t.review {
                    c.claw_flags |= CLAW_NEEDS_REVIEW;
                    pose.review_mask |= 1 << (spec.claw - 1).min(31);
                }
                c.tube_row = t.tube.row;
                c.tube_col = t.tube.col;
                c.x_mm = t.centre.x;
                c.y_mm = t.centre.y;
            } else if let Some(leg) = self.robot.legs.iter().find(|l| l.claw == spec.claw) {
                // In the air (or unplaced): where the leg puts it.
                if let Ok(p) = leg.forward(&Self::leg_joints(joints, slot)) {
                    let w = b.to_world(&p);
                    c.claw_flags = CLAW_FROM_KINEMATICS
                        | if anchored(spec.claw) {
                            CLAW_ANCHORED
                        } else {
                            0
                        };
                    c.x_mm = w.x;
                    c.y_mm = w.y;
                }
            }
            pose.claws[slot] = c;
            pose.claw_count = slot as u32 + 1;
        }
        if let Some(arm) = &self.robot.arm {
            let q = joints.arm_joints_rad;
            let guides = arm.guides(q);
            let mut valid = true;
            for (g, out) in guides.iter().zip(pose.guides.iter_mut()) {
                let w = b.to_world(g);
                out.x_mm = w.x;
                out.y_mm = w.y;
                // The tube straight ahead, plugged or not (a snap would name the next usable one).
                match self.sheet.facing(&w) {
                    Some(s) => {
                        out.tube_row = s.tube.row;
                        out.tube_col = s.tube.col;
                        out.misalignment_mm = s.distance_mm;
                    }
                    None => valid = false,
                }
            }
            pose.guides_valid = valid as u32;
            pose.arm_inside_field = self.arm_inside(&b, arm, q, &pose.guides) as u32;
        }
        pose
    }

    /// The elbow, the wrist and both guides over the tube field (a guide facing no tube within
    /// half a pitch is outside it).
    fn arm_inside(
        &self,
        b: &BodyPose,
        arm: &sgloc_geometry::robot::ArmSpec,
        q: [f64; 3],
        guides: &[GuideTube; 2],
    ) -> bool {
        let base = Point2::new(arm.base_mm[0], arm.base_mm[1]);
        let elbow = base + nalgebra::Vector2::new(q[0].cos(), q[0].sin()) * arm.link_lengths_mm[0];
        let points = [b.to_world(&elbow)];
        let half = self.sheet.pitch_mm() / 2.0;
        let over_field = |p: &Point2<f64>| match &self.sheet {
            TubeSheet::Lattice(l) => l.outline.as_ref().is_none_or(|o| {
                (p - Point2::new(o.centre_mm[0], o.centre_mm[1])).norm() <= o.radius_mm
            }),
            TubeSheet::Map(_) => self
                .sheet
                .snap(p)
                .is_some_and(|s| s.distance_mm < 2.0 * self.sheet.pitch_mm()),
        };
        points.iter().all(over_field)
            && guides
                .iter()
                .all(|g| g.misalignment_mm < half && over_field(&Point2::new(g.x_mm, g.y_mm)))
    }
}

pub struct FuseStage {
    core: FuseCore,
    /// Frames whose joint state is not known yet.
    controller: ControllerJoin<SnappedClaws>,
    last_source: Option<u32>,
    /// The inspection record: a line per completed crawl cycle.
    positions: sgloc_domain::positions::JsonLines,
    /// The tube-sheet map, logged live at each completed cycle.
    map: sgloc_domain::sheet_map::SheetMap,
    /// Which cycles the record holds and which the controller shows over (a line each).
    ledger: CycleLedger,
    /// The last pose sent (what a cycle found over at the end is recorded with).
    last_pose: Option<RobotPose>,
}

/// What a restarted fuse stage takes up: where the session's cycles began.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, Deserialize)]
struct FuseResume {
    first_cycle: Option<u32>,
}

impl sgloc_runtime::RestartState for FuseResume {
    type Key = Option<u32>;
    fn key(&self) -> Option<u32> {
        self.first_cycle
    }
}

const SNAPPED: Input<SnappedClaws> = Input::new("snapped");
const JOINTS: Input<JointState> = Input::new("joint_state");
const GAIT: Input<GaitEvent> = Input::new("gait_events");
const POSE: Output<RobotPose> = Output::new("robot_pose");

sgloc_runtime::outputs! {
    pub struct FuseOut {
        pose(POSE): Sender<RobotPose>,
    }
}

impl Stage for FuseStage {
    type Params = FuseParams;
    type Outputs = FuseOut;
    const INPUTS: &'static [PortSpec] = &[SNAPPED.spec(), JOINTS.spec(), GAIT.spec().optional()];
    const OUTPUTS: &'static [PortSpec] = &[POSE.spec()];

    fn validate(p: &FuseParams, config: &PipelineConfig) -> Result<(), FieldError> {
        let site = site_of(config)?;
        let robot = site.robot(config)?;
        if robot.legs.is_empty() {
            return Err(FieldError::new(
                "site.robot",
                "the robot model has no legs: the kinematics need them",
            ));
        }
        let sheet = site.sheet(config)?;
        site.names(&sheet)?;
        p.controller.check()?;
        Ok(())
    }

    fn new(p: FuseParams, ctx: &mut Context) -> Result<Self> {
        let site = site_of(&ctx.config)?;
        let robot = site.robot(&ctx.config)?;
        let sheet = site.sheet(&ctx.config)?;
        let names = site.names(&sheet)?;
        ctx.info(&format!(
            "{} legs, arm {}",
            robot.legs.len(),
            if robot.arm.is_some() {
                "modelled"
            } else {
                "not modelled"
            }
        ));
        let positions = sgloc_domain::positions::JsonLines::open(
            &ctx.run_dir,
            sgloc_domain::positions::POSITIONS_FILE,
        )
        .map_err(|e| {
            anyhow!(
                "cannot open the inspection record in {}: {e}",
                ctx.run_dir.display()
            )
        })?;
        let sheet_csv = ctx.run_dir.join(sgloc_domain::sheet_map::SHEET_FILE);
        if let Err(e) = sgloc_domain::sheet_map::write_sheet_csv(&sheet, &names, &sheet_csv) {
            ctx.warn(&format!("cannot write {}: {e}", sheet_csv.display()));
        }
        let mut map = sgloc_domain::sheet_map::SheetMap::named(&sheet, names);
        // A restarted fuse stage draws the cycles its record already holds.
        let earlier = match sgloc_domain::positions::Position::read(positions.path()) {
            Ok(lines) => lines,
            Err(e) if positions.path().metadata().is_ok_and(|m| m.len() > 0) => {
                ctx.warn(&format!(
                    "the record's earlier lines are not drawn on the map: {e:#}"
                ));
                Vec::new()
            }
            Err(_) => Vec::new(),
        };
        for p in &earlier {
            map.add(p);
        }
        map.log_static(&ctx.rec)?;
        if !earlier.is_empty() {
            map.log_cycle(&ctx.rec)?;
        }
        let saved: Option<FuseResume> = ctx.resume_state()?;
        let ledger = CycleLedger::new(
            earlier.iter().map(|p| p.cycle),
            saved.and_then(|s| s.first_cycle),
        );
        let events_connected = ctx.has_input(&GAIT);
        if !events_connected {
            ctx.warn("gait_events is not connected: a hidden claw that steps between two frames handled keeps its old tube");
        }
        Ok(Self {
            map,
            core: FuseCore::new(robot, sheet),
            // With the gait events, a frame waits for those published before its reading.
            controller: ControllerJoin::new(ctx, p.controller, events_connected),
            last_source: None,
            positions,
            ledger,
            last_pose: None,
        })
    }

    fn on_end(&mut self, ctx: &mut Context, out: &FuseOut) -> Result<()> {
        self.release(ctx, out, true)?;
        // The session's last cycle completed, and no frame came to check it (its events came
        // with no frame after them).
        let pose = self.last_pose.unwrap_or_default();
        self.controller.log_end(ctx);
        let events = self.controller.take_remaining_events();
        for cycle in self.ledger.events(&events) {
            self.not_checked(
                ctx,
                cycle,
                &pose,
                "its claws left their tubes before a frame showed it",
            );
        }
        for cycle in self.ledger.ended() {
            self.not_checked(
                ctx,
                cycle,
                &pose,
                "the stream ended before a frame showed it",
            );
        }
        Ok(())
    }
}

sgloc_runtime::inputs! {
    pub enum FuseInput<'a> {
        Snapped(SNAPPED: &'a SnappedClaws),
        Joints(JOINTS: &'a JointState),
        Gait(GAIT: &'a GaitEvent),
    }
}

impl Filter for FuseStage {
    type Input<'a> = FuseInput<'a>;

    fn on_input<'s>(
        &mut self,
        ctx: &mut Context,
        out: &FuseOut,
        input: FuseInput<'s>,
        sample: &Received<'s>,
    ) -> Result<()> {
        match input {
            FuseInput::Snapped(s) => self.controller.push(*s, s.capture_time_ns),
            FuseInput::Joints(j) => self.controller.reading(ctx, j, sample.published_ns),
            FuseInput::Gait(e) => self.controller.event(e, sample.published_ns),
        }
        self.release(ctx, out, false)
    }
}

impl FuseStage {
    /// Hands on every waiting frame whose joint state is known (or waited long enough).
    fn release(&mut self, ctx: &mut Context, out: &FuseOut, all: bool) -> Result<()> {
        for r in self.controller.ready(ctx, all) {
            self.process(ctx, out, r.frame, r.robot.ok().filter(|at| at.angles_known))?;
        }
        Ok(())
    }

    fn process(
        &mut self,
        ctx: &mut Context,
        out: &FuseOut,
        snapped: SnappedClaws,
        robot: Option<sgloc_domain::controller::RobotAt>,
    ) -> Result<()> {
        let sequence = snapped.sequence;
        ctx.set_frame_time(sequence, snapped.capture_time_ns);
        let pose = match &robot {
            Some(at) => self.core.process(&snapped, &at.joints, &at.events),
            // Without the joints there are no kinematics: the claws' tubes as seen, no body.
            None => self.core.without_kinematics(&snapped),
        };
        // The record before the pose: a stage killed between the two takes the frame up again
        // after its restart, and the ledger keeps it from writing the line twice.
        if snapped.events & sgloc_msgs::EVENT_CYCLE_COMPLETE != 0 {
            let (over, own) = self.ledger.checked(pose.cycle);
            for cycle in over {
                self.not_checked(
                    ctx,
                    cycle,
                    &pose,
                    &format!("no frame showed it before cycle {}'s check", pose.cycle),
                );
            }
            if own {
                // Every completed cycle is in the record, with or without the kinematics (its
                // flags say which).
                let record = sgloc_domain::positions::Position::of(&pose, &snapped)
                    .named(&self.map.names, &self.core.sheet);
                if let Err(e) = self.positions.append(&record) {
                    ctx.error(&format!(
                        "frame {sequence}: cycle {} not written to {}: {e}",
                        pose.cycle,
                        self.positions.path().display()
                    ));
                }
                self.ledger.recorded(pose.cycle);
                self.map.add(&record);
                self.map.log_cycle(&ctx.rec)?;
            } else {
                ctx.warn(&format!(
                    "frame {sequence}: cycle {} is in the record already: not written again",
                    pose.cycle
                ));
            }
        }
        // A cycle no frame showed still took place: its line says nothing was seen of it.
        let events = robot.as_ref().map_or(&[][..], |at| at.events.as_slice());
        for cycle in self.ledger.events(events) {
            self.not_checked(
                ctx,
                cycle,
                &pose,
                "its claws left their tubes before a frame showed it",
            );
        }
        let first = self.ledger.first();
        if first.is_some() {
            ctx.keep_state(&FuseResume { first_cycle: first })?;
        }
        ctx.send(&out.pose, &pose)?;
        self.last_pose = Some(pose);
        let source = if robot.is_none() {
            u32::MAX
        } else {
            pose.pose_source
        };
        if self.last_source != Some(source) {
            let name = PoseSource::from_u32(pose.pose_source).map_or("?", PoseSource::name);
            match PoseSource::from_u32(source) {
                None => ctx.warn(&format!("frame {sequence}: no joint state from the controller at this frame: the pose has no kinematics")),
                Some(PoseSource::KinematicsOnly) => {
                    ctx.warn(&format!("no marker seen: the vision fix is missing, pose from the kinematics alone ({name})"))
                }
                _ => ctx.info(&format!("pose source: {name}")),
            }
            self.last_source = Some(source);
        }
        sgloc_domain::sheet_map::log_robot(&ctx.rec, &pose, self.map.pitch_mm, &self.map.names)?;
        log_pose(ctx, &pose, &self.map.names)
    }
}

impl FuseStage {
    /// Cycle `cycle`'s line, with nothing seen of it.
    fn not_checked(&mut self, ctx: &mut Context, cycle: u32, pose: &RobotPose, why: &str) {
        let record = sgloc_domain::positions::Position::without_a_check(cycle, pose)
            .named(&self.map.names, &self.core.sheet);
        ctx.warn(&format!(
            "frame {}: cycle {cycle} recorded as `not_checked`: {why}",
            pose.sequence
        ));
        if let Err(e) = self.positions.append(&record) {
            ctx.error(&format!(
                "frame {}: cycle {cycle} not written to {}: {e}",
                pose.sequence,
                self.positions.path().display()
            ));
        }
        self.ledger.recorded(cycle);
    }
}

fn log_pose(
    ctx: &Context,
    pose: &RobotPose,
    names: &sgloc_geometry::numbering::TubeNames,
) -> Result<()> {
    if pose.pose_source == PoseSource::None as u32 {
        return Ok(());
    }
    let rec = &ctx.rec;
    let claws = &pose.claws[..(pose.claw_count as usize).min(MAX_LEGS)];
    let (x, y) = (pose.body_x_mm as f32, pose.body_y_mm as f32);
    // The body: lines from its centre to each claw; the guides and the tubes they face.
    rec.log(
        "world/robot/legs",
        &rerun::LineStrips3D::new(
            claws
                .iter()
                .map(|c| vec![[x, y, -40.0], [c.x_mm as f32, c.y_mm as f32, 0.0]]),
        )
        .with_colors([rerun::Color::from_rgb(80, 160, 255)]),
    )?;
    rec.log(
        "world/robot/body",
        &rerun::Points3D::new([[x, y, -40.0]])
            .with_radii([12.0f32])
            .with_labels([format!("cycle {}", pose.cycle)]),
    )?;
    rec.log(
        "world/robot/guides",
        &rerun::Points3D::new(
            pose.guides
                .iter()
                .map(|g| [g.x_mm as f32, g.y_mm as f32, 0.0]),
        )
        .with_labels(pose.guides.iter().map(|g| {
            format!(
                "{} ({:.1} mm)",
                names.label(sgloc_geometry::TubeId {
                    row: g.tube_row,
                    col: g.tube_col
                }),
                g.misalignment_mm
            )
        }))
        .with_radii([5.0f32])
        .with_colors([rerun::Color::from_rgb(250, 230, 60)]),
    )?;
    rec.log("fuse/body_x_mm", &rerun::Scalars::single(pose.body_x_mm))?;
    rec.log("fuse/body_y_mm", &rerun::Scalars::single(pose.body_y_mm))?;
    rec.log("fuse/fit_rms_mm", &rerun::Scalars::single(pose.fit_rms_mm))?;
    rec.log(
        "fuse/vision_claws",
        &rerun::Scalars::single(pose.vision_claws as f64),
    )?;
    rec.log(
        "fuse/arm_inside_field",
        &rerun::Scalars::single(pose.arm_inside_field as f64),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use sgloc_geometry::robot::two_link_ik;
    use sgloc_geometry::tubesheet::hualong_one;
    use sgloc_msgs::SnappedClaw;

    fn sheet() -> TubeSheet {
        TubeSheet::Lattice(hualong_one())
    }

    /// The robot standing with claw 3 in `origin`, body at the pattern's centre: joints by IK.
    /// Each claw's (number, tube, tube centre).
    type Placed = Vec<(u32, TubeId, Point2<f64>)>;

    fn standing(origin: TubeId) -> (Placed, JointState, BodyPose) {
        let robot = RobotModel::paper_default();
        let o = sheet().centre(origin).unwrap();
        let body = BodyPose {
            centre_mm: o + robot.pattern_centre_mm().coords,
            heading_rad: 0.0,
        };
        let mut joints = JointState {
            leg_count: 4,
            joints_per_leg: 2,
            anchored_mask: 15,
            ..Default::default()
        };
        let mut claws = Vec::new();
        for (i, c) in robot.claws.iter().enumerate() {
            let w = o + nalgebra::Vector2::new(c.pattern_mm[0], c.pattern_mm[1]);
            let s = sheet().snap(&w).unwrap();
            claws.push((c.claw, s.tube, s.centre_mm));
            reach(&mut joints, &body, i, s.centre_mm);
        }
        // The arm aims its guides at two tubes of one column, 150 mm ahead of the body.
        let a = sheet()
            .snap(&(body.centre_mm + nalgebra::Vector2::new(150.0, 0.0)))
            .unwrap()
            .centre_mm;
        let mid = a + nalgebra::Vector2::new(0.0, 12.5) - body.centre_mm;
        let q = two_link_ik(Point2::origin(), 0.0, [110.0, 90.0], Point2::from(mid), 1.0).unwrap();
        joints.arm_joints_rad = [q[0], q[1], std::f64::consts::FRAC_PI_2 - q[0] - q[1]];
        (claws, joints, body)
    }

    /// Leg `i`'s joints that put its claw at `w` (world) with the body at `body`.
    fn reach(joints: &mut JointState, body: &BodyPose, i: usize, w: Point2<f64>) {
        let leg = &RobotModel::paper_default().legs[i];
        let local = nalgebra::Rotation2::new(-body.heading_rad) * (w - body.centre_mm);
        let q = two_link_ik(
            Point2::new(leg.base_mm[0], leg.base_mm[1]),
            leg.base_angle_deg.to_radians(),
            [80.0, 80.0],
            Point2::from(local),
            1.0,
        )
        .unwrap();
        joints.leg_joints_rad[i][..2].copy_from_slice(&q);
    }

    fn gait(steps: &[(u32, GaitEventKind)]) -> Vec<GaitEvent> {
        steps
            .iter()
            .map(|(claw, kind)| GaitEvent {
                claw: *claw,
                kind: *kind as u32,
                ..Default::default()
            })
            .collect()
    }

    fn snapped(claws: &[(u32, TubeId, Point2<f64>)], seen: &[u32]) -> SnappedClaws {
        let mut s = SnappedClaws {
            claw_count: claws.len() as u32,
            ..Default::default()
        };
        for (i, (claw, tube, c)) in claws.iter().enumerate() {
            s.claws[i] = SnappedClaw {
                claw: *claw,
                ..Default::default()
            };
            if seen.contains(claw) {
                s.claws[i].claw_flags = CLAW_SNAPPED | CLAW_ANCHORED;
                s.claws[i].tube_row = tube.row;
                s.claws[i].tube_col = tube.col;
                s.claws[i].snapped_mm = [c.x, c.y];
            }
        }
        s
    }

    #[test]
    fn body_and_guides_from_four_seen_claws() {
        let (claws, joints, body) = standing(TubeId { row: 22, col: 37 });
        let mut core = FuseCore::new(RobotModel::paper_default(), sheet());
        let pose = core.process(&snapped(&claws, &[1, 2, 3, 4]), &joints, &[]);
        assert_eq!(pose.pose_source, PoseSource::Vision as u32);
        assert!((Point2::new(pose.body_x_mm, pose.body_y_mm) - body.centre_mm).norm() < 1e-3);
        assert!(pose.fit_rms_mm < 1e-3);
        assert_eq!(pose.guides_valid, 1);
        assert!(
            pose.guides.iter().all(|g| g.misalignment_mm < 1e-6),
            "{:?}",
            pose.guides
        );
        assert_eq!(pose.arm_inside_field, 1);
    }

    #[test]
    fn hidden_claws_come_from_kinematics_and_none_seen_says_so() {
        let (claws, joints, body) = standing(TubeId { row: 22, col: 37 });
        let mut core = FuseCore::new(RobotModel::paper_default(), sheet());
        let pose = core.process(&snapped(&claws, &[1, 3]), &joints, &[]);
        assert_eq!(pose.pose_source, PoseSource::VisionAndKinematics as u32);
        // Claws 2 and 4 placed by the kinematics in their true tubes.
        for (slot, (_, tube, _)) in claws.iter().enumerate() {
            assert_eq!(
                (pose.claws[slot].tube_row, pose.claws[slot].tube_col),
                (tube.row, tube.col)
            );
        }
        assert_ne!(pose.claws[1].claw_flags & CLAW_FROM_KINEMATICS, 0);
        let pose = core.process(&snapped(&claws, &[]), &joints, &[]);
        assert_eq!(pose.pose_source, PoseSource::KinematicsOnly as u32);
        assert_eq!(pose.vision_claws, 0);
        assert!((Point2::new(pose.body_x_mm, pose.body_y_mm) - body.centre_mm).norm() < 1e-3);
        // Nothing known at all: no pose.
        let mut fresh = FuseCore::new(RobotModel::paper_default(), sheet());
        assert_eq!(
            fresh
                .process(&snapped(&claws, &[]), &joints, &[])
                .pose_source,
            PoseSource::None as u32
        );
    }

    /// Every marker hidden while the robot crawls two columns and no frame handled shows a claw
    /// in the air (detect skipped them): the gait events say which claws stepped, the
    /// kinematics place them, and the body follows. Without the events the old tubes stay.
    #[test]
    fn a_claw_that_stepped_between_frames_handled_leaves_its_old_tube() {
        let origin = TubeId { row: 22, col: 37 };
        let ahead = TubeId { row: 22, col: 39 };
        let (before, joints0, body0) = standing(origin);
        let (after, joints2, body2) = standing(ahead);
        // Claws 1 and 2 moved ahead, the body still where it was.
        let mut joints1 = joints0;
        for i in [0, 1] {
            reach(&mut joints1, &body0, i, after[i].2);
        }
        let front = gait(&[
            (1, GaitEventKind::LegReleased),
            (1, GaitEventKind::LegAnchored),
            (2, GaitEventKind::LegReleased),
            (2, GaitEventKind::LegAnchored),
        ]);
        let rear = gait(&[
            (3, GaitEventKind::LegReleased),
            (3, GaitEventKind::LegAnchored),
            (4, GaitEventKind::LegReleased),
            (4, GaitEventKind::LegAnchored),
        ]);
        let tubes = |p: &RobotPose| {
            p.claws[..4]
                .iter()
                .map(|c| TubeId {
                    row: c.tube_row,
                    col: c.tube_col,
                })
                .collect::<Vec<_>>()
        };
        let ahead_tubes: Vec<TubeId> = after.iter().map(|c| c.1).collect();

        let mut core = FuseCore::new(RobotModel::paper_default(), sheet());
        core.process(&snapped(&before, &[1, 2, 3, 4]), &joints0, &[]);
        let pose = core.process(&snapped(&before, &[]), &joints1, &front);
        assert_eq!(tubes(&pose)[..2], ahead_tubes[..2], "{pose:?}");
        assert_eq!(
            tubes(&pose)[2..],
            before.iter().map(|c| c.1).collect::<Vec<_>>()[2..]
        );
        let pose = core.process(&snapped(&before, &[]), &joints2, &rear);
        assert_eq!(pose.pose_source, PoseSource::KinematicsOnly as u32);
        assert_eq!(tubes(&pose), ahead_tubes, "{pose:?}");
        assert!(
            (Point2::new(pose.body_x_mm, pose.body_y_mm) - body2.centre_mm).norm() < 1e-3,
            "{pose:?}"
        );

        let mut blind = FuseCore::new(RobotModel::paper_default(), sheet());
        blind.process(&snapped(&before, &[1, 2, 3, 4]), &joints0, &[]);
        blind.process(&snapped(&before, &[]), &joints1, &[]);
        let pose = blind.process(&snapped(&before, &[]), &joints2, &[]);
        assert_ne!(
            tubes(&pose),
            ahead_tubes,
            "without the events the claws stay in their old tubes"
        );
    }
}
