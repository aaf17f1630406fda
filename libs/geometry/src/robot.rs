//! The robot model: claws and their markers, the fixed claw pattern after a crawl cycle,
//! planar leg kinematics, the 3-DOF inspection arm with its two probe guide tubes, and the
//! body pose that best fits the anchored claws.

use crate::GeometryError;
use nalgebra::{Point2, Rotation2, Vector2};
use serde::Deserialize;

/// One claw and the marker on its leg.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClawSpec {
    /// Claw number as the operator names it (1..=4 on the paper's robot).
    pub claw: u32,
    /// ArUco id of the marker on this claw's leg.
    pub marker_id: u32,
    /// Marker centre relative to the claw axis, in the marker's own frame (x along the
    /// marker's top edge, y towards its top), mm. Zero when the marker is centred on the axis.
    #[serde(default)]
    pub marker_offset_mm: [f64; 2],
    /// Marker face below the tube-sheet plane (towards the camera), mm.
    pub marker_depth_mm: f64,
    /// This claw's place in the fixed crawl pattern, tube-sheet axes, mm.
    pub pattern_mm: [f64; 2],
}

/// A planar leg: revolute joints from the body to the claw.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LegSpec {
    pub claw: u32,
    /// First joint's position in the body frame, mm.
    pub base_mm: [f64; 2],
    /// Direction of the first link at zero joint angle, body frame, degrees.
    #[serde(default)]
    pub base_angle_deg: f64,
    /// Link lengths from joint to joint, the last ending at the claw axis, mm.
    pub link_lengths_mm: Vec<f64>,
}

impl LegSpec {
    /// Claw axis in the body frame for the given joint angles (radians).
    pub fn forward(&self, joints_rad: &[f64]) -> Result<Point2<f64>, GeometryError> {
        if joints_rad.len() != self.link_lengths_mm.len() {
            return Err(GeometryError::Invalid(format!(
                "leg of claw {}: {} joint angles for {} links",
                self.claw,
                joints_rad.len(),
                self.link_lengths_mm.len()
            )));
        }
        let mut angle = self.base_angle_deg.to_radians();
        let mut p = Point2::new(self.base_mm[0], self.base_mm[1]);
        for (theta, length) in joints_rad.iter().zip(&self.link_lengths_mm) {
            angle += theta;
            p += Vector2::new(angle.cos(), angle.sin()) * *length;
        }
        Ok(p)
    }
}

/// Joint angles (θ1, θ2) of a two-link planar chain from `base` (first link at `base_angle`
/// when θ1 = 0) that put its end at `target`; `elbow` (+1 or −1) picks the bend. `None` when
/// the target is out of reach.
pub fn two_link_ik(
    base: Point2<f64>,
    base_angle_rad: f64,
    lengths: [f64; 2],
    target: Point2<f64>,
    elbow: f64,
) -> Option<[f64; 2]> {
    let d = target - base;
    let r2 = d.norm_squared();
    let [l1, l2] = lengths;
    let c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
    if !(-1.0..=1.0).contains(&c2) {
        return None;
    }
    let t2 = elbow.signum() * c2.acos();
    let t1 = d.y.atan2(d.x) - (l2 * t2.sin()).atan2(l1 + l2 * t2.cos()) - base_angle_rad;
    let wrap = |a: f64| {
        (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
    };
    Some([wrap(t1), wrap(t2)])
}

/// The 3-DOF inspection arm: two links and a wrist that turns the pair of guide tubes.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmSpec {
    pub base_mm: [f64; 2],
    pub link_lengths_mm: [f64; 2],
    /// Distance between the two guide tubes (one pitch), mm.
    pub guide_spacing_mm: f64,
}

impl ArmSpec {
    /// The two guide tubes' axes in the body frame for joint angles (θ1, θ2, θ3), radians.
    pub fn guides(&self, joints_rad: [f64; 3]) -> [Point2<f64>; 2] {
        let a1 = joints_rad[0];
        let a2 = a1 + joints_rad[1];
        let wrist = a2 + joints_rad[2];
        let end = Point2::new(self.base_mm[0], self.base_mm[1])
            + Vector2::new(a1.cos(), a1.sin()) * self.link_lengths_mm[0]
            + Vector2::new(a2.cos(), a2.sin()) * self.link_lengths_mm[1];
        let half = Vector2::new(wrist.cos(), wrist.sin()) * (self.guide_spacing_mm / 2.0);
        [end - half, end + half]
    }
}

/// A body pose on the tube sheet: position of the body centre and heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyPose {
    pub centre_mm: Point2<f64>,
    pub heading_rad: f64,
}

impl BodyPose {
    pub fn to_world(&self, body: &Point2<f64>) -> Point2<f64> {
        self.centre_mm + Rotation2::new(self.heading_rad) * body.coords
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotModel {
    /// Side of the square markers, mm (the paper: 45).
    pub marker_size_mm: f64,
    pub claws: Vec<ClawSpec>,
    #[serde(default)]
    pub legs: Vec<LegSpec>,
    pub arm: Option<ArmSpec>,
}

impl RobotModel {
    /// The paper's robot as sgloc models it. What comes from the paper: four 45 mm markers
    /// centred on the claw axes, and the claws' pattern of Table 1 (claw 1 at (+389.71, +125),
    /// 2 at (0, +125), 3 at (0, 0), 4 at (+389.71, 0) mm: 18 columns by 5 pitches). What is
    /// sized here, not taken from the robot's drawings (we have none): two-link planar legs of
    /// 80 + 80 mm from hips at (±150, ±40) mm about the body centre, the shortest that reach
    /// both ends of a crawl step of four columns (86.6 mm) or two pitches (50 mm); a 110 + 90 mm
    /// arm from the body centre whose wrist turns a pair of guide tubes one pitch apart; marker
    /// faces 60 mm below the sheet (a claw's expanding mandrel in the tube and its foot plate).
    /// Marker ids 0..3; each marker is fixed to its leg's distal link, so its yaw follows the
    /// leg's joints.
    pub fn paper_default() -> Self {
        let dx = 18.0 * 25.0 * 3f64.sqrt() / 2.0;
        let pattern = [[dx, 125.0], [0.0, 125.0], [0.0, 0.0], [dx, 0.0]];
        let claws = pattern
            .iter()
            .enumerate()
            .map(|(i, p)| ClawSpec {
                claw: i as u32 + 1,
                marker_id: i as u32,
                marker_offset_mm: [0.0, 0.0],
                marker_depth_mm: 60.0,
                pattern_mm: *p,
            })
            .collect();
        let centre = [dx / 2.0, 62.5];
        let legs = pattern
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let (sx, sy) = ((p[0] - centre[0]).signum(), (p[1] - centre[1]).signum());
                LegSpec {
                    claw: i as u32 + 1,
                    base_mm: [150.0 * sx, 40.0 * sy],
                    // First link pointing outwards along the body at zero angle.
                    base_angle_deg: if sx > 0.0 { 0.0 } else { 180.0 },
                    link_lengths_mm: vec![80.0, 80.0],
                }
            })
            .collect();
        Self {
            marker_size_mm: 45.0,
            claws,
            legs,
            arm: Some(ArmSpec {
                base_mm: [0.0, 0.0],
                link_lengths_mm: [110.0, 90.0],
                guide_spacing_mm: 25.0,
            }),
        }
    }

    /// The body centre in the claw pattern's frame (claw 3 at the origin): the pattern's middle.
    pub fn pattern_centre_mm(&self) -> Point2<f64> {
        let n = self.claws.len().max(1) as f64;
        let sum = self.claws.iter().fold(Vector2::zeros(), |a, c| {
            a + Vector2::new(c.pattern_mm[0], c.pattern_mm[1])
        });
        Point2::from(sum / n)
    }

    pub fn validate(&self) -> Result<(), GeometryError> {
        if self.marker_size_mm.is_nan() || self.marker_size_mm <= 0.0 {
            return Err(GeometryError::Invalid("marker_size_mm must be > 0".into()));
        }
        if self.claws.is_empty() {
            return Err(GeometryError::Invalid(
                "claws: the robot needs at least one claw".into(),
            ));
        }
        for (i, a) in self.claws.iter().enumerate() {
            for b in &self.claws[i + 1..] {
                if a.claw == b.claw || a.marker_id == b.marker_id {
                    return Err(GeometryError::Invalid(format!(
                        "claws {} and {}: claw numbers and marker ids must be distinct",
                        a.claw, b.claw
                    )));
                }
            }
        }
        for leg in &self.legs {
            if self.claw(leg.claw).is_none() {
                return Err(GeometryError::Invalid(format!(
                    "legs: claw {} is not among the claws",
                    leg.claw
                )));
            }
        }
        Ok(())
    }

    pub fn claw(&self, claw: u32) -> Option<&ClawSpec> {
        self.claws.iter().find(|c| c.claw == claw)
    }

    pub fn claw_for_marker(&self, marker_id: u32) -> Option<&ClawSpec> {
        self.claws.iter().find(|c| c.marker_id == marker_id)
    }

    /// Body pose that best fits the anchored claws' tube centres (world) given the legs'
    /// joint angles (2-d Procrustes, closed form). Returns the pose and the RMS misfit, which
    /// exposes an encoder or anchoring fault. Needs two claws.
    pub fn body_pose(
        &self,
        anchored: &[(u32, Point2<f64>, Vec<f64>)],
    ) -> Result<(BodyPose, f64), GeometryError> {
        let mut body_pts = Vec::new();
        let mut world_pts = Vec::new();
        for (claw, world, joints) in anchored {
            let leg = self.legs.iter().find(|l| l.claw == *claw).ok_or_else(|| {
                GeometryError::Invalid(format!("no leg is modelled for claw {claw}"))
            })?;
            body_pts.push(leg.forward(joints)?);
            world_pts.push(*world);
        }
        if body_pts.len() < 2 {
            return Err(GeometryError::Invalid(
                "the body pose needs at least two anchored claws".into(),
            ));
        }
        let n = body_pts.len() as f64;
        let cb = body_pts.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / n;
        let cw = world_pts.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / n;
        let (mut dot, mut cross) = (0.0, 0.0);
        for (b, w) in body_pts.iter().zip(&world_pts) {
            let (b, w) = (b.coords - cb, w.coords - cw);
            dot += b.dot(&w);
            cross += b.x * w.y - b.y * w.x;
        }
        let heading = cross.atan2(dot);
        let centre = Point2::from(cw - Rotation2::new(heading) * cb);
        let pose = BodyPose {
            centre_mm: centre,
            heading_rad: heading,
        };
        let rms = (body_pts
            .iter()
            .zip(&world_pts)
            .map(|(b, w)| (pose.to_world(b) - w).norm_squared())
            .sum::<f64>()
            / n)
            .sqrt();
        Ok((pose, rms))
    }
}

/// The install position: each claw's tube, as the operator counted it (a scenario's
/// `[install]` table; the default is the paper's experiment's).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Install {
    /// `[row, col]` of claws 1, 2, 3, 4.
    pub tubes: Vec<[i32; 2]>,
}

impl Default for Install {
    fn default() -> Self {
        // Fig. 6a's position moved back three cycles of four columns.
        Self {
            tubes: vec![[41, 43], [41, 25], [36, 25], [36, 43]],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_pattern_is_18_columns_by_5_pitches() {
        let robot = RobotModel::paper_default();
        robot.validate().unwrap();
        let c1 = robot.claw(1).unwrap().pattern_mm;
        assert!((c1[0] - 389.71).abs() < 0.01 && c1[1] == 125.0);
        assert_eq!(robot.claw_for_marker(2).unwrap().claw, 3);
    }

    #[test]
    fn body_pose_recovers_a_known_placement() {
        let robot = RobotModel::paper_default();
        let truth = BodyPose {
            centre_mm: Point2::new(1200.0, 800.0),
            heading_rad: 0.2,
        };
        let anchored: Vec<(u32, Point2<f64>, Vec<f64>)> = robot
            .legs
            .iter()
            .enumerate()
            .map(|(i, leg)| {
                let joints = vec![0.3 * i as f64 - 0.4, 0.5 - 0.2 * i as f64];
                (
                    leg.claw,
                    truth.to_world(&leg.forward(&joints).unwrap()),
                    joints,
                )
            })
            .collect();
        let (pose, rms) = robot.body_pose(&anchored).unwrap();
        assert!(
            (pose.centre_mm - truth.centre_mm).norm() < 1e-9
                && (pose.heading_rad - 0.2).abs() < 1e-12
        );
        assert!(rms < 1e-9);
        // A wrong encoder reading shows up as misfit.
        let mut bad = anchored.clone();
        bad[0].2[0] += 0.1;
        assert!(robot.body_pose(&bad).unwrap().1 > 1.0);
    }

    #[test]
    fn arm_guides_are_one_pitch_apart() {
        let arm = RobotModel::paper_default().arm.unwrap();
        let [a, b] = arm.guides([0.3, -0.8, 1.1]);
        assert!(((a - b).norm() - 25.0).abs() < 1e-12);
        let [a, _] = arm.guides([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        assert!((a - Point2::new(200.0, -12.5)).norm() < 1e-9, "{a}");
    }

    #[test]
    fn leg_ik_inverts_forward_kinematics() {
        let robot = RobotModel::paper_default();
        for leg in &robot.legs {
            let base = Point2::new(leg.base_mm[0], leg.base_mm[1]);
            let lengths = [leg.link_lengths_mm[0], leg.link_lengths_mm[1]];
            for target in [
                base + Vector2::new(60.0, 30.0),
                base + Vector2::new(-100.0, -50.0),
                base + Vector2::new(0.0, 150.0),
            ] {
                for elbow in [1.0, -1.0] {
                    let joints = two_link_ik(
                        base,
                        leg.base_angle_deg.to_radians(),
                        lengths,
                        target,
                        elbow,
                    )
                    .unwrap();
                    assert!((leg.forward(&joints).unwrap() - target).norm() < 1e-9);
                    assert!(joints[1] * elbow >= 0.0);
                }
            }
            assert!(
                two_link_ik(base, 0.0, lengths, base + Vector2::new(170.0, 0.0), 1.0).is_none()
            );
        }
        // Every claw of the pattern is in reach at its nominal stance.
        let centre = robot.pattern_centre_mm();
        for (leg, claw) in robot.legs.iter().zip(&robot.claws) {
            let target = Point2::new(claw.pattern_mm[0], claw.pattern_mm[1]) - centre.coords;
            assert!(two_link_ik(
                Point2::new(leg.base_mm[0], leg.base_mm[1]),
                0.0,
                [80.0, 80.0],
                target,
                1.0
            )
            .is_some());
        }
    }

    #[test]
    fn robot_model_reads_from_config() {
        let text = r#"
marker_size_mm = 45.0
arm = { base_mm = [0.0, 0.0], link_lengths_mm = [120.0, 100.0], guide_spacing_mm = 25.0 }
[[claws]]
claw = 1
marker_id = 7
marker_depth_mm = 55.0
pattern_mm = [389.71, 125.0]
[[claws]]
claw = 2
marker_id = 8
marker_offset_mm = [3.0, -2.0]
marker_depth_mm = 55.0
pattern_mm = [0.0, 125.0]
[[legs]]
claw = 1
base_mm = [100.0, 50.0]
link_lengths_mm = [60.0, 60.0]
"#;
        let robot: RobotModel = toml::from_str(text).unwrap();
        robot.validate().unwrap();
        assert_eq!(
            robot.claw_for_marker(8).unwrap().marker_offset_mm,
            [3.0, -2.0]
        );
        let typo = text.replace(
            "marker_depth_mm = 55.0\npattern_mm = [0.0",
            "marker_dept_mm = 55.0\npattern_mm = [0.0",
        );
        let e = toml::from_str::<RobotModel>(&typo).unwrap_err().to_string();
        assert!(e.contains("marker_dept_mm"), "{e}");
        let duplicate = text.replace("marker_id = 8", "marker_id = 7");
        assert!(toml::from_str::<RobotModel>(&duplicate)
            .unwrap()
            .validate()
            .is_err());
    }

    #[test]
    fn leg_joint_count_is_checked() {
        let leg = &RobotModel::paper_default().legs[0];
        assert!(leg.forward(&[0.1]).is_err());
    }
}
