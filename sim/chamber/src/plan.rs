//! The crawl session: every frame's true state (body, claws, joints, camera) and the gait
//! events, planned from a scenario the way the paper's robot crawls. A cycle: the body moves by
//! the step while all four claws hold; then each leg in turn releases and retracts its claw,
//! swings it by the same step, and re-anchors it. Joint angles come from inverse kinematics of
//! the robot as built.

use crate::rng::Rng;
use crate::scenario::{Fault, Scenario};
use crate::world::World;
use anyhow::{anyhow, bail, Result};
use nalgebra::{Point2, Point3, Rotation2, Rotation3, Vector2, Vector3};
use sgloc_geometry::pose::Pose;
use sgloc_geometry::robot::{two_link_ik, BodyPose};
use sgloc_geometry::tubesheet::TubeId;
use sgloc_msgs::{CrawlPhase, GaitEventKind};

/// One claw's true state at a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClawState {
    pub claw: u32,
    /// The tube the claw is in, or the one it left while in the air.
    pub tube: TubeId,
    pub anchored: bool,
    /// Claw axis on the sheet, mm.
    pub position_mm: Point2<f64>,
    /// How far the claw is retracted below its anchored height, mm.
    pub lift_mm: f64,
}

/// Everything true at one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameState {
    pub index: u32,
    pub session_time_ns: u64,
    pub cycle: u32,
    pub phase: CrawlPhase,
    /// The claw that is stepping (0: none).
    pub active_claw: u32,
    pub body: BodyPose,
    /// Claws 1..4 in order.
    pub claws: Vec<ClawState>,
    pub leg_joints_rad: Vec<[f64; 2]>,
    pub arm_joints_rad: [f64; 3],
    /// The tubes the probe guides face (nearest to each guide's axis).
    pub guide_tubes: [TubeId; 2],
    /// Where the pan/tilt head really is, rad.
    pub head_rad: [f64; 2],
    pub camera_from_world: Pose,
    /// The current cycle's commanded body step, mm.
    pub step_mm: [f64; 2],
}

/// A gait event as the controller reports it, on the first frame at or after it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannedEvent {
    pub frame: u32,
    pub kind: GaitEventKind,
    pub cycle: u32,
    pub claw: u32,
    pub step_mm: [f64; 2],
}

/// Where a marker is at a frame: its centre and axes in the world (x along its top edge, y
/// towards its top, normal out of its face, towards the camera).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerPlacement {
    pub claw: u32,
    pub marker_id: u32,
    pub centre: Point3<f64>,
    pub x: Vector3<f64>,
    pub y: Vector3<f64>,
    pub normal: Vector3<f64>,
    pub size_mm: f64,
}

impl MarkerPlacement {
    /// TL, TR, BR, BL of the marker's black square (OpenCV's order).
    pub fn corners(&self) -> [Point3<f64>; 4] {
        let h = self.size_mm / 2.0;
        [(-h, h), (h, h), (h, -h), (-h, -h)].map(|(a, b)| self.centre + self.x * a + self.y * b)
    }
}

/// A hose lying between the camera and a marker: a capsule from `a` to `b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hose {
    pub a: Point3<f64>,
    pub b: Point3<f64>,
    pub radius_mm: f64,
}

#[derive(Debug, Clone)]
pub struct Session {
    pub scenario: Scenario,
    pub world: World,
    pub frames: Vec<FrameState>,
    pub events: Vec<PlannedEvent>,
}

/// Hose cross-section of the simulated umbilical, mm.
pub const HOSE_RADIUS_MM: f64 = 25.0;
/// How far below a covered marker the sagging hose passes, mm.
pub const HOSE_DROP_MM: f64 = 400.0;

impl Session {
    pub fn plan(scenario: &Scenario) -> Result<Self> {
        let world = World::new(scenario)?;
        let mut planner = Planner::new(scenario, &world)?;
        planner.run()?;
        let frames = planner.frames;
        let events = derive_events(&frames);
        Ok(Self {
            scenario: scenario.clone(),
            world,
            frames,
            events,
        })
    }

    pub fn frame_count(&self) -> u32 {
        self.frames.len() as u32
    }

    /// The marker of `claw` at frame `f`, with any marker-shift fault applied.
    pub fn marker(&self, f: &FrameState, claw: u32) -> MarkerPlacement {
        let state = &f.claws[(claw - 1) as usize];
        let mount = self.world.mount(claw);
        let leg = &self.world.robot.legs[(claw - 1) as usize];
        let joints = f.leg_joints_rad[(claw - 1) as usize];
        let link = f.body.heading_rad + leg.base_angle_deg.to_radians() + joints[0] + joints[1];
        let yaw = link + mount.yaw_rad;
        let mut centre = state.position_mm
            + Rotation2::new(link) * Vector2::new(mount.offset_mm[0], mount.offset_mm[1]);
        for fault in &self.scenario.faults {
            if let Fault::MarkerShift {
                claw: c,
                offset_mm,
                cycles,
            } = fault
            {
                // The plate stays on its mount: its offset turns with the link it is on.
                if *c == claw && cycles.contains(&f.cycle) {
                    centre += Rotation2::new(link) * Vector2::new(offset_mm[0], offset_mm[1]);
                }
            }
        }
        let tilt = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), mount.tilt_rad[0])
            * Rotation3::from_axis_angle(&Vector3::y_axis(), mount.tilt_rad[1]);
        // Facing the camera (normal −z): x along the yaw, y = normal × x.
        let x = tilt * Vector3::x();
        let normal = tilt * -Vector3::z();
        let y = normal.cross(&x);
        MarkerPlacement {
            claw,
            marker_id: mount.marker_id,
            centre: Point3::new(centre.x, centre.y, -(mount.depth_mm + state.lift_mm)),
            x,
            y,
            normal,
            size_mm: self.world.robot.marker_size_mm,
        }
    }

    pub fn markers(&self, f: &FrameState) -> Vec<MarkerPlacement> {
        f.claws.iter().map(|c| self.marker(f, c.claw)).collect()
    }

    /// Hoses sagging over markers at frame `f` (cable faults).
    pub fn hoses(&self, f: &FrameState) -> Vec<Hose> {
        let camera = self.world.camera.position_mm;
        let mut hoses = Vec::new();
        for claw in 1..=f.claws.len() as u32 {
            if !self
                .scenario
                .faults
                .iter()
                .any(|fault| fault.cable_over(claw, f.cycle))
            {
                continue;
            }
            let m = self.marker(f, claw);
            // The hose sags from the leg's hip to a loop that crosses the marker's line of sight
            // HOSE_DROP_MM below it and runs on outwards, away from the other markers.
            let sight = (camera - m.centre).normalize();
            let s = HOSE_DROP_MM / sight.z.abs().max(0.2);
            let low = m.centre + sight * s;
            let out = m.centre.coords.xy() - f.body.centre_mm.coords;
            let out = Vector3::new(out.x, out.y, 0.0)
                .try_normalize(1e-9)
                .unwrap_or(Vector3::x());
            let (a, b) = (low - out * 40.0, low + out * 220.0);
            let leg = &self.world.robot.legs[(claw - 1) as usize];
            let hip = f
                .body
                .to_world(&Point2::new(leg.base_mm[0], leg.base_mm[1]));
            let hip = Point3::new(hip.x, hip.y, -50.0);
            hoses.push(Hose {
                a,
                b,
                radius_mm: HOSE_RADIUS_MM,
            });
            hoses.push(Hose {
                a: hip,
                b: a,
                radius_mm: HOSE_RADIUS_MM,
            });
        }
        hoses
    }
}

struct Planner<'a> {
    scenario: &'a Scenario,
    world: &'a World,
    frames: Vec<FrameState>,
    tubes: Vec<TubeId>,
    head_commanded: [f64; 2],
    head_actual: [f64; 2],
    /// How far the head has crept, rad; a commanded move does not undo it.
    head_creep: [f64; 2],
    head_rng: Rng,
}

impl<'a> Planner<'a> {
    fn new(scenario: &'a Scenario, world: &'a World) -> Result<Self> {
        let tubes: Vec<TubeId> = scenario
            .install
            .tubes
            .iter()
            .map(|t| TubeId {
                row: t[0],
                col: t[1],
            })
            .collect();
        let planner = Self {
            scenario,
            world,
            frames: Vec::new(),
            tubes,
            head_commanded: [0.0; 2],
            head_actual: [0.0; 2],
            head_creep: [0.0; 2],
            head_rng: Rng::new(scenario.seed, "pan-tilt"),
        };
        planner.check_pattern(&planner.tubes, 0)?;
        Ok(planner)
    }

    /// The claws' tubes must hold the robot's fixed pattern and exist on the sheet.
    fn check_pattern(&self, tubes: &[TubeId], cycle: u32) -> Result<()> {
        let lattice = &self.world.sheet.lattice;
        let model = &self.world.robot.nominal;
        let origin = lattice.lattice_centre(tubes[2]);
        for (k, (tube, claw)) in tubes.iter().zip(&model.claws).enumerate() {
            let what = if cycle == 0 {
                "install.tubes".to_owned()
            } else {
                format!("path (cycle {cycle})")
            };
            if !lattice.is_usable(*tube) {
                bail!("field `{what}`: claw {} would be in tube {tube}, which is not on the tube sheet", k + 1);
            }
            let expected = origin
                + Vector2::new(
                    claw.pattern_mm[0] - model.claws[2].pattern_mm[0],
                    claw.pattern_mm[1] - model.claws[2].pattern_mm[1],
                );
            let off = (lattice.lattice_centre(*tube) - expected).norm();
            if off > 0.5 {
                bail!(
                    "field `{what}`: claw {} in tube {tube} is {off:.1} mm off the robot's claw pattern (its place from claw 3 in the robot's drawing)",
                    k + 1
                );
            }
        }
        Ok(())
    }

    fn body_at(&self, tubes: &[TubeId]) -> Point2<f64> {
        let model = &self.world.robot.nominal;
        let claw3 = self.world.sheet.lattice.lattice_centre(tubes[2]);
        claw3
            + (model.pattern_centre_mm()
                - Point2::new(model.claws[2].pattern_mm[0], model.claws[2].pattern_mm[1]))
    }

    fn run(&mut self) -> Result<()> {
        let g = self.scenario.gait.clone();
        if g.leg_release_frames + g.leg_swing_frames + g.leg_anchor_frames == 0 {
            bail!("field `gait`: a leg step needs at least one frame (leg_release, leg_swing or leg_anchor)");
        }
        let retract = self.scenario.robot.retract_mm;
        let standing = |tubes: &[TubeId], sheet: &crate::world::TrueSheet| -> Vec<ClawState> {
            tubes
                .iter()
                .enumerate()
                .map(|(k, t)| ClawState {
                    claw: k as u32 + 1,
                    tube: *t,
                    anchored: true,
                    position_mm: sheet.true_centre(*t),
                    lift_mm: 0.0,
                })
                .collect()
        };
        let tubes = self.tubes.clone();
        let body = self.body_at(&tubes);
        for _ in 0..g.install_frames {
            let claws = standing(&tubes, &self.world.sheet);
            self.push(0, CrawlPhase::Install, 0, body, claws, [0.0; 2])?;
        }
        for cycle in 1..=self.scenario.cycles() {
            for fault in &self.scenario.faults {
                if let Fault::CameraPan {
                    before_cycle,
                    pan_deg,
                    tilt_deg,
                } = fault
                {
                    if *before_cycle == cycle {
                        self.move_head(*pan_deg, *tilt_deg);
                        let claws = standing(&self.tubes, &self.world.sheet);
                        let body = self.body_at(&self.tubes.clone());
                        for _ in 0..g.settled_frames {
                            self.push(
                                cycle - 1,
                                CrawlPhase::Settled,
                                0,
                                body,
                                claws.clone(),
                                [0.0; 2],
                            )?;
                        }
                    }
                }
            }
            // The head creeps while the robot's body moves; it is not commanded, so it does
            // not move `head_commanded`.
            let creep = self.scenario.camera.pan_tilt_creep_deg_per_cycle;
            for (axis, deg) in creep.iter().enumerate() {
                self.head_creep[axis] += deg.to_radians();
                self.head_actual[axis] += deg.to_radians();
            }
            let (rows, cols) = self.scenario.step(cycle).expect("cycle within the path");
            let old = self.tubes.clone();
            let new: Vec<TubeId> = old
                .iter()
                .map(|t| TubeId {
                    row: t.row + rows,
                    col: t.col + cols,
                })
                .collect();
            self.check_pattern(&new, cycle)?;
            let (body_old, body_new) = (self.body_at(&old), self.body_at(&new));
            let step = body_new - body_old;
            let step_mm = [step.x, step.y];
            let mut claws = standing(&old, &self.world.sheet);
            for f in 1..=g.body_move_frames {
                let body = body_old + step * (f as f64 / (g.body_move_frames + 1) as f64);
                self.push(cycle, CrawlPhase::BodyMove, 0, body, claws.clone(), step_mm)?;
            }
            for &claw in &g.leg_order {
                let k = (claw - 1) as usize;
                let from = claws[k].position_mm;
                let to = self.world.sheet.true_centre(new[k]);
                claws[k].anchored = false;
                for f in 1..=g.leg_release_frames {
                    claws[k].lift_mm = retract * f as f64 / g.leg_release_frames as f64;
                    self.push(
                        cycle,
                        CrawlPhase::LegRelease,
                        claw,
                        body_new,
                        claws.clone(),
                        step_mm,
                    )?;
                }
                claws[k].lift_mm = retract;
                for f in 1..=g.leg_swing_frames {
                    claws[k].position_mm =
                        from + (to - from) * (f as f64 / (g.leg_swing_frames + 1) as f64);
                    self.push(
                        cycle,
                        CrawlPhase::LegSwing,
                        claw,
                        body_new,
                        claws.clone(),
                        step_mm,
                    )?;
                }
                claws[k].position_mm = to;
                claws[k].tube = new[k];
                for f in 1..=g.leg_anchor_frames {
                    claws[k].lift_mm =
                        retract * (1.0 - f as f64 / (g.leg_anchor_frames + 1) as f64);
                    self.push(
                        cycle,
                        CrawlPhase::LegAnchor,
                        claw,
                        body_new,
                        claws.clone(),
                        step_mm,
                    )?;
                }
                claws[k].lift_mm = 0.0;
                claws[k].anchored = true;
            }
            self.tubes = new;
            for _ in 0..g.settled_frames {
                self.push(
                    cycle,
                    CrawlPhase::Settled,
                    0,
                    body_new,
                    claws.clone(),
                    step_mm,
                )?;
            }
        }
        Ok(())
    }

    fn move_head(&mut self, pan_deg: f64, tilt_deg: f64) {
        let sigma = self.scenario.camera.pan_tilt_repeatability_deg.to_radians();
        self.head_commanded[0] += pan_deg.to_radians();
        self.head_commanded[1] += tilt_deg.to_radians();
        self.head_actual = [
            self.head_commanded[0] + self.head_creep[0] + sigma * self.head_rng.gauss(),
            self.head_commanded[1] + self.head_creep[1] + sigma * self.head_rng.gauss(),
        ];
    }

    fn push(
        &mut self,
        cycle: u32,
        phase: CrawlPhase,
        active_claw: u32,
        body_centre: Point2<f64>,
        claws: Vec<ClawState>,
        step_mm: [f64; 2],
    ) -> Result<()> {
        let index = self.frames.len() as u32;
        let body = BodyPose {
            centre_mm: body_centre,
            heading_rad: 0.0,
        };
        let robot = &self.world.robot;
        let to_body = |p: &Point2<f64>| {
            Point2::from(Rotation2::new(-body.heading_rad) * (p - body.centre_mm))
        };
        let mut leg_joints_rad = Vec::new();
        for (claw, leg) in claws.iter().zip(&robot.legs) {
            let base = Point2::new(leg.base_mm[0], leg.base_mm[1]);
            let elbow = -(leg.base_mm[0].signum() * leg.base_mm[1].signum());
            let lengths = [leg.link_lengths_mm[0], leg.link_lengths_mm[1]];
            let joints = two_link_ik(
                base,
                leg.base_angle_deg.to_radians(),
                lengths,
                to_body(&claw.position_mm),
                elbow,
            )
            .ok_or_else(|| {
                anyhow!(
                    "cycle {cycle}: claw {} at {:.1?} is out of its leg's reach",
                    claw.claw,
                    claw.position_mm
                )
            })?;
            leg_joints_rad.push(joints);
        }
        // The arm aims its guide pair at the tube nearest a point ahead of the body centre and
        // the next tube along its column, both drilled (a pair with a stay's cell in it is
        // passed over for the nearest without).
        let sheet = &self.world.sheet;
        let aim = body.to_world(&Point2::new(60.0, 0.0));
        let next = |t: TubeId| TubeId {
            row: t.row + 1,
            col: t.col,
        };
        let nearest = sheet
            .nearest(&aim)
            .ok_or_else(|| anyhow!("cycle {cycle}: no tube near the arm"))?;
        let t1 = if sheet.drilled(next(nearest)).is_some() {
            nearest
        } else {
            sheet
                .lattice
                .tubes()
                .into_iter()
                .filter(|t| {
                    sheet.lattice.is_usable(t.id)
                        && sheet.drilled(next(t.id)).is_some()
                        && (t.centre_mm - aim).norm() < 3.0 * sheet.lattice.pitch_mm
                })
                .min_by(|a, b| {
                    (a.centre_mm - aim)
                        .norm()
                        .total_cmp(&(b.centre_mm - aim).norm())
                })
                .map_or(nearest, |t| t.id)
        };
        let t2 = next(t1);
        let (c1, c2) = (sheet.true_centre(t1), sheet.true_centre(t2));
        let wrist = to_body(&Point2::from((c1.coords + c2.coords) / 2.0));
        let arm = &robot.arm;
        let [a1, a2] = two_link_ik(
            Point2::new(arm.base_mm[0], arm.base_mm[1]),
            0.0,
            arm.link_lengths_mm,
            wrist,
            1.0,
        )
        .ok_or_else(|| anyhow!("cycle {cycle}: the arm cannot reach tubes {t1}, {t2}"))?;
        let dir = c2 - c1;
        let a3 = dir.y.atan2(dir.x) - body.heading_rad - a1 - a2;
        let arm_joints_rad = [a1, a2, a3];
        let guides = arm.guides(arm_joints_rad).map(|g| body.to_world(&g));
        let guide_tubes = guides.map(|g| sheet.facing(&g).unwrap_or(t1));
        let camera_from_world = self
            .world
            .camera
            .camera_from_world(self.head_actual[0], self.head_actual[1]);
        self.frames.push(FrameState {
            index,
            session_time_ns: index as u64 * self.scenario.gait.frame_interval_ms * 1_000_000,
            cycle,
            phase,
            active_claw,
            body,
            claws,
            leg_joints_rad,
            arm_joints_rad,
            guide_tubes,
            head_rad: self.head_actual,
            camera_from_world,
            step_mm,
        });
        Ok(())
    }
}

/// Gait events from the changes between frames, as a controller would report them.
fn derive_events(frames: &[FrameState]) -> Vec<PlannedEvent> {
    let mut events = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let prev = i.checked_sub(1).map(|p| &frames[p]);
        let event = |kind, claw| PlannedEvent {
            frame: f.index,
            kind,
            cycle: f.cycle,
            claw,
            step_mm: f.step_mm,
        };
        if f.cycle > 0 && prev.is_none_or(|p| p.cycle != f.cycle) {
            events.push(event(GaitEventKind::CycleStarted, 0));
        }
        if let Some(p) = prev {
            // A leg that anchored did so before the next one let go.
            for (now, before) in f.claws.iter().zip(&p.claws) {
                if !before.anchored && now.anchored {
                    events.push(event(GaitEventKind::LegAnchored, now.claw));
                }
            }
            for (now, before) in f.claws.iter().zip(&p.claws) {
                if before.anchored && !now.anchored {
                    events.push(event(GaitEventKind::LegReleased, now.claw));
                }
            }
        }
        if f.cycle > 0
            && f.phase == CrawlPhase::Settled
            && prev.is_some_and(|p| p.phase != CrawlPhase::Settled)
        {
            events.push(event(GaitEventKind::CycleComplete, 0));
        }
    }
    events
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> Scenario {
        Scenario::parse(
            "[[path]]\ncols = 4\ncycles = 2\n[[path]]\nrows = -2\ncycles = 1\n",
            "small",
        )
        .unwrap()
    }

    #[test]
    fn a_cycle_moves_every_claw_by_the_step_and_reports_it() {
        let s = Session::plan(&small()).unwrap();
        let last = s.frames.last().unwrap();
        assert_eq!(last.cycle, 3);
        assert_eq!(last.claws[2].tube, TubeId { row: 34, col: 33 });
        // Per cycle: body move, four leg swings, settled.
        assert_eq!(s.frame_count(), 2 + 3 * 6);
        let kinds: Vec<_> = s
            .events
            .iter()
            .filter(|e| e.cycle == 1)
            .map(|e| (e.kind, e.claw))
            .collect();
        use GaitEventKind::*;
        assert_eq!(
            kinds,
            vec![
                (CycleStarted, 0),
                (LegReleased, 1),
                (LegAnchored, 1),
                (LegReleased, 4),
                (LegAnchored, 4),
                (LegReleased, 2),
                (LegAnchored, 2),
                (LegReleased, 3),
                (LegAnchored, 3),
                (CycleComplete, 0)
            ]
        );
        let complete = s
            .events
            .iter()
            .find(|e| e.kind == CycleComplete && e.cycle == 1)
            .unwrap();
        assert_eq!(s.frames[complete.frame as usize].phase, CrawlPhase::Settled);
        assert!(
            (complete.step_mm[0] - 4.0 * 25.0 * 3f64.sqrt() / 2.0).abs() < 1e-9
                && complete.step_mm[1] == 0.0
        );
    }

    #[test]
    fn joints_put_the_true_claws_on_their_true_tubes() {
        let s = Session::plan(&small()).unwrap();
        for f in &s.frames {
            for (k, claw) in f.claws.iter().enumerate() {
                let leg = &s.world.robot.legs[k];
                let p = f.body.to_world(&leg.forward(&f.leg_joints_rad[k]).unwrap());
                assert!((p - claw.position_mm).norm() < 1e-9);
                if claw.anchored {
                    assert!(
                        (claw.position_mm - s.world.sheet.true_centre(claw.tube)).norm() < 1e-12
                    );
                }
            }
            let [g1, g2] = f.guide_tubes;
            assert_eq!(
                (g2.row - g1.row, g2.col - g1.col),
                (1, 0),
                "frame {}",
                f.index
            );
        }
    }

    #[test]
    fn the_paper_path_passes_fig6_positions() {
        let s = Session::plan(&Scenario::default()).unwrap();
        assert_eq!(s.frames.iter().map(|f| f.cycle).max(), Some(40));
        let settled = |cycle: u32| {
            s.frames
                .iter()
                .find(|f| f.cycle == cycle && f.phase == CrawlPhase::Settled)
                .unwrap()
        };
        // Fig. 6a after cycle 3: claw 3 at (634.56, 912.5) (Table 1).
        let p = settled(3).claws[2].position_mm;
        assert!((p - Point2::new(634.56, 912.5)).norm() < 0.2, "{p}");
        let p = settled(23).claws[0].position_mm;
        assert!((p - Point2::new(2150.09, 687.5)).norm() < 0.2, "{p}");
    }

    #[test]
    fn camera_pan_adds_standing_frames_and_moves_the_camera() {
        let mut scenario = small();
        scenario.faults.push(Fault::CameraPan {
            before_cycle: 2,
            pan_deg: 3.0,
            tilt_deg: -1.0,
        });
        let s = Session::plan(&scenario).unwrap();
        assert_eq!(s.frame_count(), 2 + 3 * 6 + 1);
        let before = &s.frames[7];
        let after = &s.frames[8];
        assert_eq!(
            (before.cycle, after.cycle, after.phase),
            (1, 1, CrawlPhase::Settled)
        );
        assert!((after.head_rad[0] - 3f64.to_radians()).abs() < 0.3f64.to_radians());
        assert_ne!(before.camera_from_world, after.camera_from_world);
        // The extra standing frames do not complete the cycle again.
        assert_eq!(
            s.events
                .iter()
                .filter(|e| e.kind == GaitEventKind::CycleComplete)
                .count(),
            3
        );
    }

    #[test]
    fn the_head_creeps_each_cycle_and_a_commanded_move_keeps_the_creep() {
        let mut scenario = small();
        scenario.camera.pan_tilt_repeatability_deg = 0.0;
        scenario.camera.pan_tilt_creep_deg_per_cycle = [0.01, -0.02];
        scenario.faults.push(Fault::CameraPan {
            before_cycle: 3,
            pan_deg: 1.0,
            tilt_deg: 0.0,
        });
        let s = Session::plan(&scenario).unwrap();
        let head = |cycle: u32| {
            s.frames
                .iter()
                .find(|f| f.cycle == cycle && f.phase == CrawlPhase::Settled)
                .unwrap()
                .head_rad
        };
        let deg = |v: f64| v.to_radians();
        assert_eq!(
            s.frames[0].head_rad,
            [0.0, 0.0],
            "no creep before the first cycle"
        );
        assert!(
            (head(2)[0] - deg(0.02)).abs() < 1e-12 && (head(2)[1] - deg(-0.04)).abs() < 1e-12,
            "{:?}",
            head(2)
        );
        assert!(
            (head(3)[0] - deg(1.03)).abs() < 1e-12 && (head(3)[1] - deg(-0.06)).abs() < 1e-12,
            "{:?}",
            head(3)
        );
    }

    #[test]
    fn a_path_off_the_sheet_is_refused_naming_the_cycle() {
        let s = Scenario::parse(
            "[[path]]\ncols = 4\n[[path]]\nrows = 12\ncycles = 3\n",
            "off",
        )
        .unwrap();
        let e = Session::plan(&s).unwrap_err().to_string();
        assert!(
            e.contains("cycle 2") && e.contains("not on the tube sheet"),
            "{e}"
        );
        let s = Scenario::parse(
            "[install]\ntubes = [[41, 43], [41, 25], [36, 25], [36, 45]]\n",
            "bad",
        )
        .unwrap();
        let e = Session::plan(&s).unwrap_err().to_string();
        assert!(e.contains("install.tubes") && e.contains("claw 4"), "{e}");
    }
}
