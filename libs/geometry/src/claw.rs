//! Claw localisation from one detected marker, two ways, each with a covariance propagated
//! from corner noise:
//! (a) the paper's: the marker's own pose (PnP on its four corners) taken into the world with
//!     the extrinsics;
//! (b) with the known marker plane: back-project the corners, intersect the rays with the
//!     plane the marker moves in, fit the square.

use crate::camera::CameraModel;
use crate::pose::{pixel_on_plane, solve_planar_pnp_both, PnpOptions, Pose, PoseSolution};
use crate::robot::ClawSpec;
use crate::GeometryError;
use nalgebra::{Matrix2, Point2, Point3, Rotation2, Vector2, Vector3};

/// Marker corners in the marker frame, OpenCV's order (TL, TR, BR, BL), z out of the face.
pub fn marker_corners(size_mm: f64) -> [Point3<f64>; 4] {
    let h = size_mm / 2.0;
    [
        Point3::new(-h, h, 0.0),
        Point3::new(h, h, 0.0),
        Point3::new(h, -h, 0.0),
        Point3::new(-h, -h, 0.0),
    ]
}

/// A claw position on the tube sheet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClawEstimate {
    pub position_mm: Point2<f64>,
    /// 2x2 covariance of `position_mm` for the given corner noise, mm².
    pub covariance_mm2: Matrix2<f64>,
    /// Marker yaw on the sheet (its top edge's direction from world x), radians.
    pub yaw_rad: f64,
    /// RMS reprojection error of the marker's corners, px.
    pub rms_px: f64,
    /// Where the other pose of a marker seen nearly face-on puts the claw, when that pose fits
    /// the corners about as well (the planar ambiguity); `None` when there is no such pose.
    pub alternative_mm: Option<Point2<f64>>,
}

impl ClawEstimate {
    /// Standard deviation along the worst direction, mm.
    pub fn sigma_max_mm(&self) -> f64 {
        self.covariance_mm2
            .symmetric_eigenvalues()
            .max()
            .max(0.0)
            .sqrt()
    }
}

/// (a) The paper's way: PnP on the marker, then into the world. A marker seen nearly face-on
/// has two poses that fit its corners (the planar ambiguity): both are solved (IPPE), the one
/// whose face agrees with the known marker plane (facing the camera, along −z of the world) is
/// taken, and the other, where it fits the corners about as well, is kept as
/// `alternative_mm`, for the caller to flag a claw the two put in different tubes.
pub fn claw_from_marker_pose(
    camera: &CameraModel,
    camera_from_world: &Pose,
    claw: &ClawSpec,
    marker_size_mm: f64,
    corners_px: &[Point2<f64>; 4],
    sigma_px: f64,
) -> Result<ClawEstimate, GeometryError> {
    let plane: Vec<Point2<f64>> = marker_corners(marker_size_mm)
        .iter()
        .map(|p| Point2::new(p.x, p.y))
        .collect();
    let (best, other) = solve_planar_pnp_both(camera, &plane, corners_px, &PnpOptions::default())?;
    let world_from_camera = camera_from_world.inverse();
    // How far the marker's face is from facing the camera along −z of the world.
    let facing = |s: &PoseSolution| {
        -(world_from_camera.rotation * (s.camera_from_world.rotation * Vector3::z())).z
    };
    // The other pose counts only where it fits the corners about as well as the best.
    let fits = |o: &PoseSolution| {
        o.report.rms_block_norm <= 2.0 * best.report.rms_block_norm + 3.0 * sigma_px
    };
    let (chosen, rejected) = match other {
        Some(o) if fits(&o) && facing(&o) > facing(&best) => (o, Some(best)),
        Some(o) if fits(&o) => (best, Some(o)),
        _ => (best, None),
    };
    let mut estimate = claw_from_solution(&world_from_camera, claw, &chosen, sigma_px)?;
    if let Some(r) = rejected {
        estimate.alternative_mm = claw_from_solution(&world_from_camera, claw, &r, sigma_px)
            .ok()
            .map(|e| e.position_mm);
    }
    Ok(estimate)
}

/// A claw from one marker pose: the marker's offset to the claw axis, into the world.
fn claw_from_solution(
    world_from_camera: &Pose,
    claw: &ClawSpec,
    solution: &PoseSolution,
    sigma_px: f64,
) -> Result<ClawEstimate, GeometryError> {
    let camera_from_marker = solution.camera_from_world;
    let offset = Vector3::new(claw.marker_offset_mm[0], claw.marker_offset_mm[1], 0.0);
    let rotated = camera_from_marker.rotation * offset;
    let in_camera = rotated + camera_from_marker.translation;
    let in_world = world_from_camera.rotation * in_camera + world_from_camera.translation;
    // d(world xy)/d(ω, v) of the marker pose, for its left-multiplied update.
    let r_wc = world_from_camera.rotation.matrix();
    let skew = crate::pose::skew(&rotated);
    let d_rot = r_wc * (-skew);
    let mut j = nalgebra::Matrix2x6::<f64>::zeros();
    for row in 0..2 {
        for c in 0..3 {
            j[(row, c)] = d_rot[(row, c)];
            j[(row, 3 + c)] = r_wc[(row, c)];
        }
    }
    let cov6 = solution
        .covariance(sigma_px)
        .ok_or_else(|| GeometryError::Numerical("marker pose covariance is singular".into()))?;
    let marker_x_world = world_from_camera.rotation * (camera_from_marker.rotation * Vector3::x());
    Ok(ClawEstimate {
        position_mm: Point2::new(in_world.x, in_world.y),
        covariance_mm2: j * cov6 * j.transpose(),
        yaw_rad: marker_x_world.y.atan2(marker_x_world.x),
        rms_px: solution.report.rms_block_norm,
        alternative_mm: None,
    })
}

/// (b) With the known marker plane z = −depth (world): ray–plane intersections, square fit.
pub fn claw_from_marker_plane(
    camera: &CameraModel,
    camera_from_world: &Pose,
    claw: &ClawSpec,
    marker_size_mm: f64,
    corners_px: &[Point2<f64>; 4],
    sigma_px: f64,
) -> Result<ClawEstimate, GeometryError> {
    let (position, yaw) = plane_fit(camera, camera_from_world, claw, marker_size_mm, corners_px)?;
    // First-order propagation by central differences over the 8 corner coordinates.
    let h = 1e-3;
    let mut j = nalgebra::Matrix2xX::<f64>::zeros(8);
    for k in 0..8 {
        let mut plus = *corners_px;
        let mut minus = *corners_px;
        plus[k / 2][k % 2] += h;
        minus[k / 2][k % 2] -= h;
        let (p, _) = plane_fit(camera, camera_from_world, claw, marker_size_mm, &plus)?;
        let (m, _) = plane_fit(camera, camera_from_world, claw, marker_size_mm, &minus)?;
        j.set_column(k, &((p - m) / (2.0 * h)));
    }
    let covariance = j.clone() * j.transpose() * (sigma_px * sigma_px);
    // Reprojection of the fitted square, as a quality figure.
    let depth = -claw.marker_depth_mm;
    let centre = position
        - Rotation2::new(yaw)
            * flip(&Vector2::new(
                claw.marker_offset_mm[0],
                claw.marker_offset_mm[1],
            ));
    let mut sum = 0.0;
    for (m, px) in marker_corners(marker_size_mm).iter().zip(corners_px) {
        let w = centre + Rotation2::new(yaw) * flip(&Vector2::new(m.x, m.y));
        let projected =
            camera.project(&camera_from_world.transform(&Point3::new(w.x, w.y, depth)))?;
        sum += (projected - px).norm_squared();
    }
    Ok(ClawEstimate {
        position_mm: Point2::from(position),
        covariance_mm2: Matrix2::new(
            covariance[(0, 0)],
            covariance[(0, 1)],
            covariance[(1, 0)],
            covariance[(1, 1)],
        ),
        yaw_rad: yaw,
        rms_px: (sum / 4.0).sqrt(),
        // The plane leaves one square: no second pose.
        alternative_mm: None,
    })
}

/// A marker facing the camera (its z towards −z of the world) is mirrored in the sheet's
/// x–y axes: marker (x, y) maps to world (x, −y) before the yaw.
fn flip(v: &Vector2<f64>) -> Vector2<f64> {
    Vector2::new(v.x, -v.y)
}

fn plane_fit(
    camera: &CameraModel,
    camera_from_world: &Pose,
    claw: &ClawSpec,
    marker_size_mm: f64,
    corners_px: &[Point2<f64>; 4],
) -> Result<(Vector2<f64>, f64), GeometryError> {
    let mut hits = [Vector2::zeros(); 4];
    for (hit, px) in hits.iter_mut().zip(corners_px) {
        let p = pixel_on_plane(camera, camera_from_world, px, -claw.marker_depth_mm)?;
        *hit = Vector2::new(p.x, p.y);
    }
    // Rigid 2-d fit of the (mirrored) model square to the four hits.
    let model: Vec<Vector2<f64>> = marker_corners(marker_size_mm)
        .iter()
        .map(|m| flip(&Vector2::new(m.x, m.y)))
        .collect();
    let centre = hits.iter().sum::<Vector2<f64>>() / 4.0;
    let (mut dot, mut cross) = (0.0, 0.0);
    for (m, q) in model.iter().zip(&hits) {
        let q = q - centre;
        dot += m.dot(&q);
        cross += m.x * q.y - m.y * q.x;
    }
    let yaw = cross.atan2(dot);
    let offset = flip(&Vector2::new(
        claw.marker_offset_mm[0],
        claw.marker_offset_mm[1],
    ));
    Ok((centre + Rotation2::new(yaw) * offset, yaw))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::tests::{gauss, random_pose, test_camera};
    use crate::robot::RobotModel;

    fn render(
        camera: &CameraModel,
        pose: &Pose,
        claw: &ClawSpec,
        size: f64,
        at: Point2<f64>,
        yaw: f64,
    ) -> [Point2<f64>; 4] {
        let offset = flip(&Vector2::new(
            claw.marker_offset_mm[0],
            claw.marker_offset_mm[1],
        ));
        let centre = at.coords - Rotation2::new(yaw) * offset;
        let c = marker_corners(size);
        let mut out = [Point2::origin(); 4];
        for (o, m) in out.iter_mut().zip(c.iter()) {
            let w = centre + Rotation2::new(yaw) * flip(&Vector2::new(m.x, m.y));
            *o = camera
                .project(&pose.transform(&Point3::new(w.x, w.y, -claw.marker_depth_mm)))
                .unwrap();
        }
        out
    }

    #[test]
    fn both_methods_recover_the_claw_from_noiseless_corners() {
        let camera = test_camera();
        let robot = RobotModel::paper_default();
        let mut claw = robot.claws[0].clone();
        claw.marker_offset_mm = [6.0, -4.0];
        let mut seed = 21;
        for _ in 0..50 {
            let pose = random_pose(&mut seed);
            let at = Point2::new(
                1300.0 + 200.0 * gauss(&mut seed),
                800.0 + 100.0 * gauss(&mut seed),
            );
            let yaw = 0.4 * gauss(&mut seed);
            let corners = render(&camera, &pose, &claw, 45.0, at, yaw);
            let a = claw_from_marker_pose(&camera, &pose, &claw, 45.0, &corners, 0.2).unwrap();
            let b = claw_from_marker_plane(&camera, &pose, &claw, 45.0, &corners, 0.2).unwrap();
            assert!(
                (a.position_mm - at).norm() < 1e-6,
                "pose method off by {}",
                (a.position_mm - at).norm()
            );
            assert!(
                (b.position_mm - at).norm() < 1e-6,
                "plane method off by {}",
                (b.position_mm - at).norm()
            );
            assert!(
                (b.yaw_rad - yaw).abs() < 1e-9 && (a.yaw_rad - yaw).abs() < 1e-6,
                "yaw {} {} vs {yaw}",
                a.yaw_rad,
                b.yaw_rad
            );
            // The known plane constrains depth, so its estimate is far tighter.
            assert!(
                b.sigma_max_mm() < a.sigma_max_mm(),
                "{} vs {}",
                b.sigma_max_mm(),
                a.sigma_max_mm()
            );
        }
    }

    #[test]
    fn a_face_on_marker_keeps_both_poses_and_takes_the_one_facing_the_camera() {
        let camera = test_camera();
        let robot = RobotModel::paper_default();
        let claw = robot.claws[0].clone();
        // The camera 2 m straight below the marker, looking up at it: face-on.
        let at = Point2::new(1300.0, 800.0);
        let rotation =
            nalgebra::Rotation3::from_scaled_axis(Vector3::new(std::f64::consts::PI, 0.0, 0.0));
        let below = Vector3::new(at.x, at.y, -claw.marker_depth_mm);
        let pose = Pose {
            rotation,
            translation: Vector3::new(0.0, 0.0, 2000.0) - rotation * below,
        };
        let mut seed = 3;
        let mut alternatives = 0;
        for _ in 0..40 {
            let mut corners = render(&camera, &pose, &claw, 45.0, at, 0.3);
            for p in corners.iter_mut() {
                p.x += 0.2 * gauss(&mut seed);
                p.y += 0.2 * gauss(&mut seed);
            }
            let e = claw_from_marker_pose(&camera, &pose, &claw, 45.0, &corners, 0.2).unwrap();
            // The pose facing the camera is the near-truth one, whichever fits a hair better.
            assert!(
                (e.position_mm - at).norm() < 3.0,
                "taken {} mm from the claw",
                (e.position_mm - at).norm()
            );
            if let Some(other) = e.alternative_mm {
                alternatives += 1;
                assert!((other - e.position_mm).norm() > 0.0);
            }
        }
        assert!(
            alternatives >= 30,
            "face-on, the mirrored pose fits too: {alternatives} of 40"
        );
    }

    #[test]
    fn covariance_matches_monte_carlo_spread() {
        let camera = test_camera();
        let robot = RobotModel::paper_default();
        let claw = robot.claws[2].clone();
        let mut seed = 77;
        let pose = random_pose(&mut seed);
        let at = Point2::new(1250.0, 780.0);
        let clean = render(&camera, &pose, &claw, 45.0, at, 0.1);
        let sigma = 0.25;
        type Method = fn(
            &CameraModel,
            &Pose,
            &ClawSpec,
            f64,
            &[Point2<f64>; 4],
            f64,
        ) -> Result<ClawEstimate, GeometryError>;
        let methods: [(&str, Method); 2] = [
            ("pose", claw_from_marker_pose),
            ("plane", claw_from_marker_plane),
        ];
        for (name, method) in methods {
            let predicted = method(&camera, &pose, &claw, 45.0, &clean, sigma)
                .unwrap()
                .covariance_mm2;
            let inv = predicted.try_inverse().unwrap();
            let trials = 400;
            let mut total = 0.0;
            for _ in 0..trials {
                let mut noisy = clean;
                for p in noisy.iter_mut() {
                    p.x += sigma * gauss(&mut seed);
                    p.y += sigma * gauss(&mut seed);
                }
                let e = method(&camera, &pose, &claw, 45.0, &noisy, sigma)
                    .unwrap()
                    .position_mm
                    - at;
                total += (e.transpose() * inv * e)[(0, 0)];
            }
            let mean = total / trials as f64;
            assert!(
                (1.6..2.4).contains(&mean),
                "{name}: mean Mahalanobis² {mean}, expected 2"
            );
        }
    }
}
