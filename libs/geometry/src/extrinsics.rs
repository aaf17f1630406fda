//! The camera's extrinsics from the robot's markers: `camera_from_world` given, for at least
//! three claws, the tube each claw stands in (from the operator's install entry, or snapped
//! after a crawl cycle) and the four detected corners of its marker.
//!
//! A marker's yaw on the sheet is not known at install: it follows the leg's distal link, and
//! deriving it from the joint angles would need the body heading (which the extrinsics are
//! there to find) and the legs' as-built link lengths. So each marker's yaw is solved with the
//! camera pose: one Levenberg–Marquardt problem over the pose (6) and one yaw per marker on
//! the reprojection error of every corner (the paper's equation 1, with 8 residuals and one
//! unknown more per marker). The start is closed form: each marker's own PnP puts its centre
//! in the camera frame, and the centres' 3D–3D fit to their world positions (Kabsch) gives
//! the pose; the yaws then follow from each marker's PnP rotation.

use crate::camera::CameraModel;
use crate::claw::marker_corners;
use crate::lm::{self, Loss, Options, Problem, Report};
use crate::pose::{pixel_on_plane, skew, solve_pnp, PnpOptions, Pose};
use crate::robot::ClawSpec;
use crate::GeometryError;
use faer::Mat;
use nalgebra::{Matrix3, Point2, Point3, Rotation3, Vector2, Vector3};

/// One claw whose tube is known, with its marker's detected corners.
#[derive(Debug, Clone, PartialEq)]
pub struct AnchoredMarker {
    pub claw: ClawSpec,
    /// The claw axis on the sheet (the tube centre), world mm.
    pub claw_mm: Point2<f64>,
    pub corners_px: [Point2<f64>; 4],
}

/// Where a marker's corners are in the world for a yaw: the marker faces the camera, so its
/// (x, y) map to world (x, −y) before turning by the yaw (see `claw::flip`).
fn corner_world(
    claw: &ClawSpec,
    claw_mm: &Point2<f64>,
    corner: &Point3<f64>,
    yaw: f64,
) -> (Point3<f64>, Vector3<f64>) {
    let local = Vector2::new(
        corner.x - claw.marker_offset_mm[0],
        -(corner.y - claw.marker_offset_mm[1]),
    );
    let (s, c) = yaw.sin_cos();
    let turned = Vector2::new(c * local.x - s * local.y, s * local.x + c * local.y);
    let d_yaw = Vector3::new(-s * local.x - c * local.y, c * local.x - s * local.y, 0.0);
    (
        Point3::new(
            claw_mm.x + turned.x,
            claw_mm.y + turned.y,
            -claw.marker_depth_mm,
        ),
        d_yaw,
    )
}

/// The extrinsics with every marker's yaw.
#[derive(Debug, Clone)]
pub struct ExtrinsicsSolution {
    pub camera_from_world: Pose,
    /// One per marker, in the input's order, radians.
    pub yaws_rad: Vec<f64>,
    /// RMS corner reprojection error, px.
    pub rms_px: f64,
    /// Per marker: RMS reprojection error of its corners, px.
    pub marker_rms_px: Vec<f64>,
    pub report: Report,
}

struct MarkerExtrinsics<'a> {
    camera: &'a CameraModel,
    markers: &'a [AnchoredMarker],
    corners: [Point3<f64>; 4],
}

#[derive(Clone)]
struct PoseAndYaws {
    pose: Pose,
    yaws: Vec<f64>,
}

impl Problem for MarkerExtrinsics<'_> {
    type Params = PoseAndYaws;

    fn dof(&self) -> usize {
        6 + self.markers.len()
    }
    fn residual_count(&self) -> usize {
        8 * self.markers.len()
    }
    fn block_size(&self) -> usize {
        2
    }

    fn evaluate(
        &self,
        x: &PoseAndYaws,
        r: &mut [f64],
        mut jacobian: Option<&mut Mat<f64>>,
    ) -> bool {
        for (i, m) in self.markers.iter().enumerate() {
            for (k, corner) in self.corners.iter().enumerate() {
                let (w, d_yaw) = corner_world(&m.claw, &m.claw_mm, corner, x.yaws[i]);
                let rx = x.pose.rotation * w.coords;
                let Ok((px, jp)) = self
                    .camera
                    .project_with_jacobian(&(rx + x.pose.translation))
                else {
                    return false;
                };
                let row = 8 * i + 2 * k;
                r[row] = px.x - m.corners_px[k].x;
                r[row + 1] = px.y - m.corners_px[k].y;
                if let Some(j) = jacobian.as_deref_mut() {
                    let jw = jp * (-skew(&rx));
                    let jy = jp * (x.pose.rotation * d_yaw);
                    for a in 0..2 {
                        for c in 0..3 {
                            j[(row + a, c)] = jw[(a, c)];
                            j[(row + a, 3 + c)] = jp[(a, c)];
                        }
                        j[(row + a, 6 + i)] = jy[a];
                    }
                }
            }
        }
        true
    }

    fn retract(&self, x: &PoseAndYaws, delta: &[f64]) -> PoseAndYaws {
        PoseAndYaws {
            pose: x.pose.retract(&delta[..6]),
            yaws: x.yaws.iter().zip(&delta[6..]).map(|(y, d)| y + d).collect(),
        }
    }
}

/// Rigid fit `b ≈ R a + t` of matched 3D points (Kabsch), at least three not collinear.
pub fn kabsch(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Result<Pose, GeometryError> {
    if a.len() != b.len() || a.len() < 3 {
        return Err(GeometryError::Invalid(format!(
            "{} and {} points: a rigid fit needs 3 pairs",
            a.len(),
            b.len()
        )));
    }
    let n = a.len() as f64;
    let ca = a.iter().sum::<Vector3<f64>>() / n;
    let cb = b.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (p, q) in a.iter().zip(b) {
        h += (p - ca) * (q - cb).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let s = &svd.singular_values;
    if s.min() < 1e-9 * s.max().max(1e-300) && s.iter().filter(|v| **v > 1e-9 * s.max()).count() < 2
    {
        return Err(GeometryError::Invalid("the points are collinear".into()));
    }
    let d = (v_t.transpose() * u.transpose()).determinant().signum();
    let r = v_t.transpose() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rotation = Rotation3::from_matrix_unchecked(r);
    Ok(Pose {
        rotation,
        translation: cb - rotation * ca,
    })
}

/// `camera_from_world` from three or more claws in known tubes (see the module comment).
/// Each marker is one claw at one frame (the same claw seen in two tubes at two frames is two
/// markers, each with its own yaw); `start` (the last extrinsics) skips the closed-form start.
pub fn solve_extrinsics(
    camera: &CameraModel,
    marker_size_mm: f64,
    markers: &[AnchoredMarker],
    start: Option<&Pose>,
) -> Result<ExtrinsicsSolution, GeometryError> {
    if markers.len() < 3 {
        return Err(GeometryError::Invalid(format!(
            "{} marker(s) of claws in known tubes: the extrinsics need at least 3",
            markers.len()
        )));
    }
    let corners = marker_corners(marker_size_mm);
    // Each marker's own pose: its centre in the camera frame and its rotation.
    let mut in_camera = Vec::new();
    let mut rotations = Vec::new();
    for m in markers {
        let s = solve_pnp(camera, &corners, &m.corners_px, &PnpOptions::default())?;
        let offset = Vector3::new(m.claw.marker_offset_mm[0], m.claw.marker_offset_mm[1], 0.0);
        // The claw axis at marker depth, in the camera frame.
        in_camera.push(s.camera_from_world.rotation * (-offset) + s.camera_from_world.translation);
        rotations.push(s.camera_from_world.rotation);
    }
    let pose0 = match start {
        Some(p) => *p,
        None => {
            let world: Vec<Vector3<f64>> = markers
                .iter()
                .map(|m| Vector3::new(m.claw_mm.x, m.claw_mm.y, -m.claw.marker_depth_mm))
                .collect();
            kabsch(&world, &in_camera)?
        }
    };
    // Yaw from the marker's x axis taken into the world.
    let yaws0: Vec<f64> = rotations
        .iter()
        .map(|r| {
            let x = pose0.rotation.inverse() * (r * Vector3::x());
            x.y.atan2(x.x)
        })
        .collect();
    let problem = MarkerExtrinsics {
        camera,
        markers,
        corners,
    };
    let options = Options {
        loss: Loss::Squared,
        ..Options::default()
    };
    let (x, report) = lm::solve(
        &problem,
        PoseAndYaws {
            pose: pose0,
            yaws: yaws0,
        },
        &options,
    )?;
    let mut residuals = vec![0.0; problem.residual_count()];
    problem.evaluate(&x, &mut residuals, None);
    let marker_rms_px = residuals
        .chunks(8)
        .map(|c| (c.iter().map(|v| v * v).sum::<f64>() / 4.0).sqrt())
        .collect();
    Ok(ExtrinsicsSolution {
        camera_from_world: x.pose,
        yaws_rad: x.yaws,
        rms_px: report.rms_block_norm,
        marker_rms_px,
        report,
    })
}

/// One crawl cycle's claws in known tubes, with where to start that cycle's camera rotation.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleSighting {
    pub markers: Vec<AnchoredMarker>,
    /// `camera_from_world`'s rotation to start from (the extrinsics in force then).
    pub start_rotation: Rotation3<f64>,
}

/// The camera on a pan-tilt head, over several crawl cycles: one centre, one rotation a cycle.
#[derive(Debug, Clone)]
pub struct CentredSolution {
    /// The camera's centre in the world, mm.
    pub centre_mm: Point3<f64>,
    /// `camera_from_world` at each cycle, in the input's order.
    pub camera_from_world: Vec<Pose>,
    /// RMS corner reprojection error over every marker, px.
    pub rms_px: f64,
    pub report: Report,
}

/// The cycles' camera rotations about one centre, and (`centre_free`) that centre, from their
/// claws in known tubes. A head that creeps as the robot steps turns the camera between
/// cycles and does not move it. So a cycle that sees only three claws needs only its turn:
/// three unknowns with six equations to spare, where a full pose from three claws has none,
/// and the centre comes from every cycle since the camera last moved, whose claws stood
/// across a wider part of the sheet than one cycle's four. Each cycle needs two markers.
pub fn solve_about_centre(
    camera: &CameraModel,
    marker_size_mm: f64,
    cycles: &[CycleSighting],
    centre_mm: &Point3<f64>,
    centre_free: bool,
) -> Result<CentredSolution, GeometryError> {
    if cycles.is_empty() {
        return Err(GeometryError::Invalid(
            "no cycle to solve the camera's turn from".into(),
        ));
    }
    if let Some((k, c)) = cycles.iter().enumerate().find(|(_, c)| c.markers.len() < 2) {
        return Err(GeometryError::Invalid(format!(
            "cycle {k} of {}: {} marker(s) of claws in known tubes, the camera's turn needs at least 2",
            cycles.len(),
            c.markers.len()
        )));
    }
    let corners = marker_corners(marker_size_mm);
    let mut yaws0 = Vec::new();
    for c in cycles {
        for m in &c.markers {
            let s = solve_pnp(camera, &corners, &m.corners_px, &PnpOptions::default())?;
            let x = c.start_rotation.inverse() * (s.camera_from_world.rotation * Vector3::x());
            yaws0.push(x.y.atan2(x.x));
        }
    }
    let problem = AboutCentre {
        camera,
        cycles,
        corners,
        centre_free,
    };
    let x0 = Centred {
        centre: centre_mm.coords,
        rotations: cycles.iter().map(|c| c.start_rotation).collect(),
        yaws: yaws0,
    };
    let options = Options {
        loss: Loss::Squared,
        ..Options::default()
    };
    let (x, report) = lm::solve(&problem, x0, &options)?;
    Ok(CentredSolution {
        centre_mm: Point3::from(x.centre),
        camera_from_world: x
            .rotations
            .iter()
            .map(|r| Pose {
                rotation: *r,
                translation: -(r * x.centre),
            })
            .collect(),
        rms_px: report.rms_block_norm,
        report,
    })
}

struct AboutCentre<'a> {
    camera: &'a CameraModel,
    cycles: &'a [CycleSighting],
    corners: [Point3<f64>; 4],
    centre_free: bool,
}

#[derive(Clone)]
struct Centred {
    centre: Vector3<f64>,
    rotations: Vec<Rotation3<f64>>,
    /// One per marker, cycle after cycle.
    yaws: Vec<f64>,
}

impl AboutCentre<'_> {
    /// Unknowns: the centre (if free), 3 a cycle for its turn, then one yaw a marker.
    fn centre_dof(&self) -> usize {
        if self.centre_free {
            3
        } else {
            0
        }
    }
    fn markers(&self) -> usize {
        self.cycles.iter().map(|c| c.markers.len()).sum()
    }
}

impl Problem for AboutCentre<'_> {
    type Params = Centred;

    fn dof(&self) -> usize {
        self.centre_dof() + 3 * self.cycles.len() + self.markers()
    }
    fn residual_count(&self) -> usize {
        8 * self.markers()
    }
    fn block_size(&self) -> usize {
        2
    }

    fn evaluate(&self, x: &Centred, r: &mut [f64], mut jacobian: Option<&mut Mat<f64>>) -> bool {
        let yaw_col0 = self.centre_dof() + 3 * self.cycles.len();
        let mut i = 0;
        for (k, cycle) in self.cycles.iter().enumerate() {
            let rotation = x.rotations[k];
            for m in &cycle.markers {
                for (n, corner) in self.corners.iter().enumerate() {
                    let (w, d_yaw) = corner_world(&m.claw, &m.claw_mm, corner, x.yaws[i]);
                    // Camera coordinates R (w − c): a turn about the centre turns them whole.
                    let in_camera = rotation * (w.coords - x.centre);
                    let Ok((px, jp)) = self.camera.project_with_jacobian(&in_camera) else {
                        return false;
                    };
                    let row = 8 * i + 2 * n;
                    r[row] = px.x - m.corners_px[n].x;
                    r[row + 1] = px.y - m.corners_px[n].y;
                    if let Some(j) = jacobian.as_deref_mut() {
                        let j_turn = jp * (-skew(&in_camera));
                        let j_centre = jp * (-*rotation.matrix());
                        let j_yaw = jp * (rotation * d_yaw);
                        for a in 0..2 {
                            for c in 0..3 {
                                if self.centre_free {
                                    j[(row + a, c)] = j_centre[(a, c)];
                                }
                                j[(row + a, self.centre_dof() + 3 * k + c)] = j_turn[(a, c)];
                            }
                            j[(row + a, yaw_col0 + i)] = j_yaw[a];
                        }
                    }
                }
                i += 1;
            }
        }
        true
    }

    fn retract(&self, x: &Centred, delta: &[f64]) -> Centred {
        let c0 = self.centre_dof();
        let centre = if self.centre_free {
            x.centre + Vector3::new(delta[0], delta[1], delta[2])
        } else {
            x.centre
        };
        let rotations = x
            .rotations
            .iter()
            .enumerate()
            .map(|(k, r)| {
                let d = &delta[c0 + 3 * k..c0 + 3 * k + 3];
                let mut turned = Rotation3::from_scaled_axis(Vector3::new(d[0], d[1], d[2])) * r;
                turned.renormalize();
                turned
            })
            .collect();
        let yaws = x
            .yaws
            .iter()
            .zip(&delta[c0 + 3 * self.cycles.len()..])
            .map(|(y, d)| y + d)
            .collect();
        Centred {
            centre,
            rotations,
            yaws,
        }
    }
}

/// A camera turned about its own centre (a pan-tilt head) sees every still point along a ray
/// turned by the same rotation, whatever its depth: so the turn follows from image points
/// before and after alone, with no world positions (Wahba's problem, solved by SVD). Returns
/// `turned_from_before` (camera frame before to after) and the RMS reprojection error of the
/// points turned, px; a large error says the camera did more than turn, or a point moved (two
/// points fix the turn, and their error checks only the angle between them).
pub fn camera_turn(
    camera: &CameraModel,
    before_px: &[Point2<f64>],
    after_px: &[Point2<f64>],
) -> Result<(Rotation3<f64>, f64), GeometryError> {
    if before_px.len() != after_px.len() || before_px.len() < 2 {
        return Err(GeometryError::Invalid(format!(
            "{} and {} image points: a camera turn needs 2 pairs",
            before_px.len(),
            after_px.len()
        )));
    }
    let mut h = Matrix3::zeros();
    let mut rays = Vec::with_capacity(before_px.len());
    for (b, a) in before_px.iter().zip(after_px) {
        let (rb, ra) = (camera.back_project(b)?, camera.back_project(a)?);
        h += rb * ra.transpose();
        rays.push(rb);
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let d = (v_t.transpose() * u.transpose()).determinant().signum();
    let turn = Rotation3::from_matrix_unchecked(
        v_t.transpose() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose(),
    );
    let mut sum = 0.0;
    for (ray, a) in rays.iter().zip(after_px) {
        sum += (camera.project(&(turn * ray))? - a).norm_squared();
    }
    Ok((turn, (sum / rays.len() as f64).sqrt()))
}

/// Where the image of a marker's centre is, given its claw's tube (yaw-free: the centre of a
/// marker centred on the claw axis does not move as the leg turns).
pub fn project_claw_marker(
    camera: &CameraModel,
    camera_from_world: &Pose,
    claw: &ClawSpec,
    claw_mm: &Point2<f64>,
) -> Result<Point2<f64>, GeometryError> {
    camera.project(&camera_from_world.transform(&Point3::new(
        claw_mm.x,
        claw_mm.y,
        -claw.marker_depth_mm,
    )))
}

/// The image of a square's centre: the intersection of its projected diagonals (exact under
/// perspective, before distortion; distortion moves it by far less than a pixel at marker size).
pub fn marker_centre_px(corners: &[Point2<f64>; 4]) -> Point2<f64> {
    let (p, r) = (corners[0], corners[2] - corners[0]);
    let (q, s) = (corners[1], corners[3] - corners[1]);
    let denom = r.x * s.y - r.y * s.x;
    if denom.abs() < 1e-12 {
        return Point2::from(
            (corners[0].coords + corners[1].coords + corners[2].coords + corners[3].coords) / 4.0,
        );
    }
    let t = ((q - p).x * s.y - (q - p).y * s.x) / denom;
    p + r * t
}

/// How far a change of `camera_from_world` moves the tube sheet in the image, px: the median,
/// over a 5x5 grid of pixels across the image, of how far the sheet's point seen there under
/// `before` moves under `after` (the sheet's face is z = 0). `None` when the sheet is in view
/// at fewer than 3 of the pixels. A move of the camera shifts what it sees; this measures the
/// shift where the sheet is, in the units the watch's thresholds are in.
pub fn sheet_shift_px(camera: &CameraModel, before: &Pose, after: &Pose) -> Option<f64> {
    let mut shifts = Vec::with_capacity(25);
    for i in 0..5 {
        for j in 0..5 {
            let px = Point2::new(
                (i as f64 + 0.5) * camera.width_px as f64 / 5.0,
                (j as f64 + 0.5) * camera.height_px as f64 / 5.0,
            );
            let Ok(on_sheet) = pixel_on_plane(camera, before, &px, 0.0) else {
                continue;
            };
            let Ok(moved) = camera.project(&after.transform(&on_sheet)) else {
                continue;
            };
            shifts.push((moved - px).norm());
        }
    }
    if shifts.len() < 3 {
        return None;
    }
    shifts.sort_by(f64::total_cmp);
    Some(shifts[shifts.len() / 2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::tests::{gauss, test_camera};
    use crate::robot::RobotModel;

    #[test]
    fn a_turn_of_the_camera_shifts_the_sheet_by_its_angle_times_the_focal_length() {
        let camera = test_camera();
        let before = looking_up(Vector3::new(1400.0, 800.0, -1450.0), 0.05);
        assert!(sheet_shift_px(&camera, &before, &before).unwrap() < 1e-9);
        let turn = Rotation3::from_euler_angles(0.0, 0.002, 0.0);
        let after = Pose {
            rotation: turn * before.rotation,
            translation: turn * before.translation,
        };
        let shift = sheet_shift_px(&camera, &before, &after).unwrap();
        // Near the image centre a small turn shifts the view by about f times the angle.
        assert!(
            (shift - camera.fx * 0.002).abs() < 0.2 * camera.fx * 0.002,
            "{shift} px"
        );
        // Looking away from the sheet it is not in view.
        let rotation =
            Rotation3::from_euler_angles(std::f64::consts::PI, 0.0, 0.0) * before.rotation;
        let away = Pose {
            rotation,
            translation: -(rotation * before.inverse().translation),
        };
        assert!(sheet_shift_px(&camera, &away, &before).is_none());
    }

    #[test]
    fn a_turn_about_the_camera_centre_is_found_from_image_points_alone() {
        let camera = test_camera();
        let before = looking_up(Vector3::new(1400.0, 800.0, -1450.0), 0.05);
        let turned_from_before = Rotation3::from_euler_angles(0.02, -0.03, 0.01);
        let after = Pose {
            rotation: turned_from_before * before.rotation,
            translation: turned_from_before * before.translation,
        };
        let mut seed = 3;
        let world = [
            Point3::new(1300.0, 700.0, -60.0),
            Point3::new(1500.0, 720.0, -60.0),
            Point3::new(1420.0, 950.0, -75.0),
        ];
        let see = |pose: &Pose, seed: &mut u64| -> Vec<Point2<f64>> {
            world
                .iter()
                .map(|p| {
                    camera.project(&pose.transform(p)).unwrap()
                        + Vector2::new(gauss(seed), gauss(seed)) * 0.1
                })
                .collect()
        };
        let (b, a) = (see(&before, &mut seed), see(&after, &mut seed));
        let (turn, rms) = camera_turn(&camera, &b, &a).unwrap();
        assert!(
            turn.angle_to(&turned_from_before) < 1.5e-3,
            "{}",
            turn.angle_to(&turned_from_before)
        );
        assert!(rms < 0.3, "{rms}");
        // A point of the sheet far from those seen lands within a pixel of where it is.
        let far = Point3::new(1900.0, 400.0, 0.0);
        let turned = Pose {
            rotation: turn * before.rotation,
            translation: turn * before.translation,
        };
        let miss = (camera.project(&turned.transform(&far)).unwrap()
            - camera.project(&after.transform(&far)).unwrap())
        .norm();
        assert!(miss < 1.0, "{miss}");
        // A camera that also came 100 mm nearer is no turn. (A small sideways shift passes
        // for one: over a near-planar scene it looks like a turn, and the turn fitted puts
        // the points seen where they are.)
        let mut shifted = after;
        shifted.translation -= Vector3::new(0.0, 0.0, 100.0);
        let (_, rms) = camera_turn(&camera, &b, &see(&shifted, &mut seed)).unwrap();
        assert!(rms > 1.0, "{rms}");
    }

    fn looking_up(at: Vector3<f64>, tilt: f64) -> Pose {
        // Camera below the sheet looking up (+z world), image x near world x.
        let r = Rotation3::from_euler_angles(tilt, 0.02, 0.1);
        let camera_centre = at;
        Pose {
            rotation: r,
            translation: -(r * camera_centre),
        }
    }

    fn observe(
        camera: &CameraModel,
        pose: &Pose,
        claw: &ClawSpec,
        at: Point2<f64>,
        yaw: f64,
        noise: f64,
        seed: &mut u64,
    ) -> [Point2<f64>; 4] {
        let mut out = [Point2::origin(); 4];
        for (o, c) in out.iter_mut().zip(marker_corners(45.0).iter()) {
            let (w, _) = corner_world(claw, &at, c, yaw);
            let mut px = camera.project(&pose.transform(&w)).unwrap();
            px.x += noise * gauss(seed);
            px.y += noise * gauss(seed);
            *o = px;
        }
        out
    }

    #[test]
    fn recovers_pose_and_yaws_from_three_or_four_markers() {
        let camera = test_camera();
        let robot = RobotModel::paper_default();
        let mut seed = 5;
        for n in [3usize, 4] {
            for trial in 0..10 {
                let truth = looking_up(
                    Vector3::new(1400.0 + 30.0 * gauss(&mut seed), 800.0, -1450.0),
                    0.05 * gauss(&mut seed),
                );
                let base = Point2::new(
                    1300.0 + 100.0 * gauss(&mut seed),
                    780.0 + 60.0 * gauss(&mut seed),
                );
                let mut markers = Vec::new();
                let mut yaws = Vec::new();
                for claw in robot.claws.iter().take(n) {
                    let at = base + Vector2::new(claw.pattern_mm[0], claw.pattern_mm[1]);
                    let yaw = 0.9 * gauss(&mut seed);
                    let corners = observe(&camera, &truth, claw, at, yaw, 0.0, &mut seed);
                    markers.push(AnchoredMarker {
                        claw: claw.clone(),
                        claw_mm: at,
                        corners_px: corners,
                    });
                    yaws.push(yaw);
                }
                let s = solve_extrinsics(&camera, 45.0, &markers, None).unwrap();
                let centre_err = (s.camera_from_world.inverse().translation
                    - truth.inverse().translation)
                    .norm();
                assert!(
                    centre_err < 1e-5,
                    "n {n} trial {trial}: camera centre off by {centre_err} mm"
                );
                for (got, want) in s.yaws_rad.iter().zip(&yaws) {
                    let d = (got - want + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                        - std::f64::consts::PI;
                    assert!(d.abs() < 1e-8, "yaw {got} vs {want}");
                }
                assert!(s.rms_px < 1e-6);
            }
        }
    }

    #[test]
    fn noisy_corners_give_a_bounded_error_and_two_markers_are_refused() {
        let camera = test_camera();
        let robot = RobotModel::paper_default();
        let mut seed = 9;
        let truth = looking_up(Vector3::new(1400.0, 800.0, -1450.0), 0.0);
        let base = Point2::new(1250.0, 760.0);
        let markers: Vec<AnchoredMarker> = robot
            .claws
            .iter()
            .map(|claw| {
                let at = base + Vector2::new(claw.pattern_mm[0], claw.pattern_mm[1]);
                let corners = observe(&camera, &truth, claw, at, 0.3, 0.1, &mut seed);
                AnchoredMarker {
                    claw: claw.clone(),
                    claw_mm: at,
                    corners_px: corners,
                }
            })
            .collect();
        let s = solve_extrinsics(&camera, 45.0, &markers, None).unwrap();
        // A point on the sheet between the claws lands where it should, to a fraction of a mm.
        let probe = Point3::new(1450.0, 820.0, 0.0);
        let want = camera.project(&truth.transform(&probe)).unwrap();
        let got = camera
            .project(&s.camera_from_world.transform(&probe))
            .unwrap();
        assert!((got - want).norm() < 0.5, "{}", (got - want).norm());
        assert!((0.03..0.2).contains(&s.rms_px), "rms {}", s.rms_px);
        assert!(solve_extrinsics(&camera, 45.0, &markers[..2], None).is_err());
    }

    /// A creeping head over cycles: one centre and a turn a cycle. Exact data give both back;
    /// with noisy corners, a cycle of three claws puts the fourth nearer where it is than a
    /// full pose from the three alone does.
    #[test]
    fn turns_about_one_centre_over_cycles() {
        let camera = test_camera();
        let robot = RobotModel::paper_default();
        let centre = Vector3::new(1400.0, 800.0, -1450.0);
        let install = looking_up(centre, 0.05);
        let crept = |k: usize| {
            let turn = Rotation3::from_euler_angles(
                0.0004 * k as f64,
                -0.0003 * k as f64,
                0.0002 * k as f64,
            );
            Pose {
                rotation: turn * install.rotation,
                translation: turn * install.translation,
            }
        };
        let mut seed = 11;
        let sightings = |noise: f64, seed: &mut u64| -> (Vec<CycleSighting>, Vec<Pose>) {
            let mut cycles = Vec::new();
            let mut truths = Vec::new();
            for k in 0..5 {
                let truth = crept(k);
                let base = Point2::new(1200.0 + 50.0 * k as f64, 760.0);
                // The last cycle sees three claws.
                let n = if k == 4 { 3 } else { 4 };
                let markers = robot
                    .claws
                    .iter()
                    .skip(4 - n)
                    .map(|claw| {
                        let at = base + Vector2::new(claw.pattern_mm[0], claw.pattern_mm[1]);
                        let corners = observe(
                            &camera,
                            &truth,
                            claw,
                            at,
                            0.3 * claw.claw as f64,
                            noise,
                            seed,
                        );
                        AnchoredMarker {
                            claw: claw.clone(),
                            claw_mm: at,
                            corners_px: corners,
                        }
                    })
                    .collect();
                cycles.push(CycleSighting {
                    markers,
                    start_rotation: install.rotation,
                });
                truths.push(truth);
            }
            (cycles, truths)
        };
        let start = Point3::from(centre + Vector3::new(15.0, -10.0, 20.0));
        let (exact, truths) = sightings(0.0, &mut seed);
        let s = solve_about_centre(&camera, 45.0, &exact, &start, true).unwrap();
        assert!(
            (s.centre_mm.coords - centre).norm() < 1e-5,
            "centre {:?}",
            s.centre_mm
        );
        for (got, want) in s.camera_from_world.iter().zip(&truths) {
            assert!((got.rotation.matrix() - want.rotation.matrix()).norm() < 1e-8);
        }
        assert!(s.rms_px < 1e-6);
        // Held at a wrong centre, the turns cannot fit every cycle.
        let held = solve_about_centre(&camera, 45.0, &exact, &start, false).unwrap();
        assert!(held.rms_px > 0.05, "{}", held.rms_px);

        let claw1 = &robot.claws[0];
        let at =
            Point2::new(1400.0, 760.0) + Vector2::new(claw1.pattern_mm[0], claw1.pattern_mm[1]);
        let (mut turned_sum, mut alone_sum) = (0.0, 0.0);
        for _ in 0..10 {
            let (noisy, truths) = sightings(0.3, &mut seed);
            let truth = truths.last().unwrap();
            let want = project_claw_marker(&camera, truth, claw1, &at).unwrap();
            let turned = *solve_about_centre(&camera, 45.0, &noisy, &Point3::from(centre), true)
                .unwrap()
                .camera_from_world
                .last()
                .unwrap();
            let alone = solve_extrinsics(&camera, 45.0, &noisy.last().unwrap().markers, None)
                .unwrap()
                .camera_from_world;
            turned_sum +=
                (project_claw_marker(&camera, &turned, claw1, &at).unwrap() - want).norm();
            alone_sum += (project_claw_marker(&camera, &alone, claw1, &at).unwrap() - want).norm();
        }
        assert!(
            turned_sum < 0.5 * alone_sum,
            "claw 1 off by {:.3} px turned, {:.3} px alone (mean)",
            turned_sum / 10.0,
            alone_sum / 10.0
        );
        let mut short = exact.clone();
        short[2].markers.truncate(1);
        let e = solve_about_centre(&camera, 45.0, &short, &start, true)
            .unwrap_err()
            .to_string();
        assert!(e.contains("cycle 2 of 5: 1 marker"), "{e}");
    }

    #[test]
    fn diagonal_intersection_is_the_projected_centre() {
        let camera = CameraModel::new(1000.0, 1000.0, 640.0, 360.0, Default::default(), 1280, 720);
        let robot = RobotModel::paper_default();
        let pose = looking_up(Vector3::new(1300.0, 700.0, -1400.0), 0.2);
        let mut seed = 1;
        let at = Point2::new(1200.0, 650.0);
        let corners = observe(&camera, &pose, &robot.claws[0], at, 0.7, 0.0, &mut seed);
        let want = project_claw_marker(&camera, &pose, &robot.claws[0], &at).unwrap();
        assert!((marker_centre_px(&corners) - want).norm() < 1e-9);
        let k = kabsch(
            &[Vector3::x(), Vector3::y(), Vector3::z()],
            &[Vector3::x(), Vector3::y(), Vector3::z()],
        )
        .unwrap();
        assert!((k.rotation.matrix() - Matrix3::identity()).norm() < 1e-12);
    }
}
