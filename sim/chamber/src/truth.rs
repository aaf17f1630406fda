//! The truth of one frame: the dataset's `truth.jsonl` record and the `GroundTruth` message.

use crate::plan::{FrameState, Session};
use crate::scene::{class_of, object_of, Scene, MARKER_CLASS};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use sgloc_msgs::{CrawlPhase, GroundTruth, TruthClaw, TruthMarker, MAX_LEGS, MAX_TRUTH_CLAWS};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraTruth {
    pub rvec: [f64; 3],
    /// mm.
    pub tvec: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BodyTruth {
    pub x_mm: f64,
    pub y_mm: f64,
    pub heading_rad: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClawTruth {
    pub claw: u32,
    pub marker_id: u32,
    pub anchored: bool,
    /// `[row, col]`: the tube it is in, or the one it left.
    pub tube: [i32; 2],
    pub x_mm: f64,
    pub y_mm: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MarkerTruth {
    pub id: u32,
    /// TL, TR, BR, BL through the true camera.
    pub corners_px: [[f64; 2]; 4],
    /// The whole marker is in the image, faces the camera and nothing covers it.
    pub visible: bool,
    pub visible_fraction: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointsTruth {
    /// Per leg (claw 1..4), base to claw.
    pub legs: Vec<Vec<f64>>,
    pub arm: Vec<f64>,
}

/// One line of `truth.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthRecord {
    pub frame: u64,
    /// Session time, ns from the session's start.
    pub time_ns: u64,
    pub cycle: u32,
    pub phase: String,
    pub camera_from_world: CameraTruth,
    pub body: BodyTruth,
    pub claws: Vec<ClawTruth>,
    pub markers: Vec<MarkerTruth>,
    pub joints_rad: JointsTruth,
    /// `[row, col]` of the tubes the two probe guides face.
    pub guide_tubes: [[i32; 2]; 2],
}

/// Samples per side of the marker face when deciding what the camera sees of it.
const VISIBILITY_GRID: usize = 9;

/// The truth of frame `f` in `scene` (the frame's rendered scene).
pub fn truth_record(session: &Session, f: &FrameState, scene: &Scene) -> TruthRecord {
    let camera = &session.world.camera;
    let model = &camera.model;
    let pose = f.camera_from_world;
    let origin = Point3::from(pose.inverse().translation);
    let inside = |p: &nalgebra::Point2<f64>| {
        p.x >= 0.0
            && p.y >= 0.0
            && p.x <= model.width_px as f64 - 1.0
            && p.y <= model.height_px as f64 - 1.0
    };
    let markers = session
        .markers(f)
        .iter()
        .map(|m| {
            let corners = m.corners();
            let project = |p: &Point3<f64>| model.project(&pose.transform(p)).ok();
            let corners_px = corners.map(|c| project(&c).map_or([f64::NAN; 2], |p| [p.x, p.y]));
            let facing = m.normal.dot(&(origin - m.centre)) > 0.0;
            let mut seen = 0;
            let n = VISIBILITY_GRID;
            // Just inside the edges, so a sample is on the marker and not its quiet zone.
            let h = m.size_mm / 2.0 - 0.05;
            for j in 0..n {
                for i in 0..n {
                    let (a, b) = (
                        -h + 2.0 * h * i as f64 / (n - 1) as f64,
                        -h + 2.0 * h * j as f64 / (n - 1) as f64,
                    );
                    let p = m.centre + m.x * a + m.y * b;
                    let Some(px) = project(&p) else { continue };
                    if !facing || !inside(&px) {
                        continue;
                    }
                    let hit = scene.trace(&origin, &(p - origin));
                    if class_of(hit.id) & MARKER_CLASS != 0
                        && object_of(hit.id) == m.marker_id as u64
                    {
                        seen += 1;
                    }
                }
            }
            let fraction = seen as f64 / (n * n) as f64;
            MarkerTruth {
                id: m.marker_id,
                corners_px,
                visible: seen == n * n,
                visible_fraction: fraction,
            }
        })
        .collect();
    let rvec = pose.rvec();
    TruthRecord {
        frame: f.index as u64,
        time_ns: f.session_time_ns,
        cycle: f.cycle,
        phase: f.phase.name().to_owned(),
        camera_from_world: CameraTruth {
            rvec: [rvec.x, rvec.y, rvec.z],
            tvec: [pose.translation.x, pose.translation.y, pose.translation.z],
        },
        body: BodyTruth {
            x_mm: f.body.centre_mm.x,
            y_mm: f.body.centre_mm.y,
            heading_rad: f.body.heading_rad,
        },
        claws: f
            .claws
            .iter()
            .map(|c| ClawTruth {
                claw: c.claw,
                marker_id: session.world.mount(c.claw).marker_id,
                anchored: c.anchored,
                tube: [c.tube.row, c.tube.col],
                x_mm: c.position_mm.x,
                y_mm: c.position_mm.y,
            })
            .collect(),
        markers,
        joints_rad: JointsTruth {
            legs: f.leg_joints_rad.iter().map(|j| j.to_vec()).collect(),
            arm: f.arm_joints_rad.to_vec(),
        },
        guide_tubes: f.guide_tubes.map(|t| [t.row, t.col]),
    }
}

impl TruthRecord {
    /// The `GroundTruth` message of this record for the frame published as `sequence`.
    pub fn to_message(&self, sequence: u64, capture_time_ns: u64) -> GroundTruth {
        let phase = CrawlPhase::from_name(&self.phase).unwrap_or(CrawlPhase::Install) as u32;
        let mut msg = GroundTruth {
            sequence,
            capture_time_ns,
            session_time_ns: self.time_ns,
            cycle: self.cycle,
            phase,
            claw_count: self.claws.len().min(MAX_TRUTH_CLAWS) as u32,
            camera_rvec: self.camera_from_world.rvec,
            camera_tvec_mm: self.camera_from_world.tvec,
            body_x_mm: self.body.x_mm,
            body_y_mm: self.body.y_mm,
            body_heading_rad: self.body.heading_rad,
            guide_tubes: self.guide_tubes,
            ..Default::default()
        };
        for (slot, c) in msg.claws.iter_mut().zip(&self.claws) {
            *slot = TruthClaw {
                claw: c.claw,
                marker_id: c.marker_id,
                anchored: u32::from(c.anchored),
                reserved: 0,
                tube_row: c.tube[0],
                tube_col: c.tube[1],
                x_mm: c.x_mm,
                y_mm: c.y_mm,
            };
        }
        for (slot, m) in msg.markers.iter_mut().zip(&self.markers) {
            *slot = TruthMarker {
                marker_id: m.id,
                visible: u32::from(m.visible),
                corners_px: m.corners_px,
                visible_fraction: m.visible_fraction,
            };
        }
        for (leg, joints) in msg
            .leg_joints_rad
            .iter_mut()
            .zip(self.joints_rad.legs.iter().take(MAX_LEGS))
        {
            for (slot, j) in leg.iter_mut().zip(joints) {
                *slot = *j;
            }
        }
        for (slot, j) in msg.arm_joints_rad.iter_mut().zip(&self.joints_rad.arm) {
            *slot = *j;
        }
        msg
    }
}
