//! The planar ambiguity on a rendered frame: the default camera looks straight up at the sheet,
//! so the robot's markers are seen nearly face-on, where a marker's corners fit two poses
//! tilted either way about the line of sight. The paper's method (`marker_pose`) keeps both
//! (IPPE), takes the one whose face agrees with the known marker plane, and reports the other
//! (`alternative_mm`) for the stage to flag a claw the two put in different tubes. Checked on
//! the default session's first frame (rendered, or read from the render cache), detected as the
//! pipeline detects it, against the simulator's truth.

use opencv::core::Vector;
use opencv::prelude::*;
use sgloc_geometry::claw::claw_from_marker_pose;
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::{CameraModel, Pose};
use std::path::Path;

const REPO: &str = env!("CARGO_MANIFEST_DIR");

#[test]
fn face_on_markers_keep_both_poses_and_the_one_facing_the_camera_is_the_claw() {
    let sim = sgloc_sim::Simulator::load(&Path::new(REPO).join("scenarios/paper.toml")).unwrap();
    let cached = sgloc_sim::dataset::CachedSession::new(sim);
    let (encoded, truth, _) = cached.frame_image(0).unwrap();
    let image = opencv::imgcodecs::imdecode(
        &Vector::<u8>::from_slice(&encoded),
        opencv::imgcodecs::IMREAD_GRAYSCALE,
    )
    .unwrap();
    assert!(image.cols() > 0);
    // Detected as the default pipeline detects it.
    let params: sgloc_detect::DetectParams = toml::from_str(
        "robot_marker_ids = [0, 1, 2, 3]\nmode = \"full\"\n[aruco]\ndictionary = \"DICT_4X4_50\"\ncorner_refinement = \"edges\"\n",
    )
    .unwrap();
    let mut detection = sgloc_detect::Detection::new(&params, None).unwrap();
    let mut out = sgloc_detect::FrameDetection::default();
    detection.detect(&image, &mut out).unwrap();
    // The pipeline's calibrated camera; the true extrinsics (this checks the claw method, not
    // the extrinsics solve).
    let camera = CameraModel::load(&Path::new(REPO).join("scenarios/paper.camera.yml")).unwrap();
    let c = &truth.camera_from_world;
    let camera_from_world = Pose::from_rvec_tvec(c.rvec.into(), c.tvec.into());
    let robot = RobotModel::paper_default();
    let mut both = 0;
    for found in &out.found {
        let Some(spec) = robot.claw_for_marker(found.id) else {
            continue;
        };
        let true_claw = truth
            .claws
            .iter()
            .find(|t| t.marker_id == found.id)
            .unwrap();
        let corners = found.corners_px.map(|p| nalgebra::Point2::new(p[0], p[1]));
        let e = claw_from_marker_pose(
            &camera,
            &camera_from_world,
            spec,
            robot.marker_size_mm,
            &corners,
            0.1,
        )
        .unwrap();
        let at = nalgebra::Point2::new(true_claw.x_mm, true_claw.y_mm);
        let error = (e.position_mm - at).norm();
        eprintln!(
            "claw {}: {error:.2} mm from the truth; the other pose {}",
            spec.claw,
            e.alternative_mm.map_or("does not fit".into(), |o| format!(
                "{:.2} mm from it",
                (o - at).norm()
            ))
        );
        // The pose taken is the claw (the paper's method is good to a few mm here).
        assert!(error < 6.0, "claw {}: {error} mm", spec.claw);
        if let Some(other) = e.alternative_mm {
            both += 1;
            assert!((other - at).norm() > 0.0);
        }
    }
    assert!(
        out.found.len() >= 4,
        "the install frame shows the four markers: {:?}",
        out.found
    );
    assert!(
        both >= 1,
        "seen nearly face-on, some marker's corners fit both poses"
    );
}
