//! Real data: OpenCV's chessboard set (`tests/data/chessboard_left`) against OpenCV's published
//! `left_intrinsics.yml` (camera matrix, distortion, average reprojection error and the 13
//! per-view extrinsics).
//!
//! `corners_opencv46.json` holds the corners the published recipe yields with the OpenCV build
//! that reproduces the file (opencv-contrib-python-headless 4.6.0.66). Debian 12's OpenCV 4.6
//! finds the same boards, but its cornerSubPix lands up to 0.008 px away on left12.jpg; the
//! tests from the images themselves bound that difference rather than hide it.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use sgloc_geometry::camera::yaml::Doc;
use std::path::PathBuf;
use std::process::Command;

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/chessboard_left");

fn images() -> Vec<PathBuf> {
    let reference: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{DATA}/reference.json")).unwrap())
            .unwrap();
    reference["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| PathBuf::from(DATA).join(n.as_str().unwrap()))
        .collect()
}

struct Published {
    k: Vec<f64>,
    d: Vec<f64>,
    avg: f64,
    extrinsics: Vec<f64>,
}

fn published() -> Published {
    let text = std::fs::read_to_string(format!("{DATA}/left_intrinsics.yml")).unwrap();
    let doc = Doc::parse(&text).unwrap();
    Published {
        k: doc.matrix("camera_matrix").unwrap(),
        d: doc.matrix("distortion_coefficients").unwrap(),
        avg: doc
            .scalar("avg_reprojection_error")
            .unwrap()
            .parse()
            .unwrap(),
        extrinsics: doc.matrix("extrinsic_parameters").unwrap(),
    }
}

fn sgloc(args: &[&str], extra: &[PathBuf]) -> (String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sgloc"))
        .args(args)
        .args(extra)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(out.status.success(), "sgloc {args:?} failed: {stderr}");
    (stdout, stderr)
}

/// (image, rvec, tvec, rms) from `sgloc pose` lines.
fn parse_pose(stdout: &str) -> Vec<(String, Vector3<f64>, Vector3<f64>, f64)> {
    stdout
        .lines()
        .map(|line| {
            let f: Vec<&str> = line.split_whitespace().collect();
            assert_eq!((f[1], f[5], f[9]), ("rvec", "tvec", "rms_px"), "{line}");
            let v = |i: usize| f[i].parse::<f64>().unwrap();
            // At least 9 significant digits per number.
            for i in [2, 3, 4, 6, 7, 8, 10] {
                let digits = f[i]
                    .split(['e', 'E'])
                    .next()
                    .unwrap()
                    .chars()
                    .filter(|c| c.is_ascii_digit())
                    .count();
                assert!(digits >= 9, "{}: {digits} digits", f[i]);
            }
            (
                f[0].to_owned(),
                Vector3::new(v(2), v(3), v(4)),
                Vector3::new(v(6), v(7), v(8)),
                v(10),
            )
        })
        .collect()
}

/// Largest rotation (rad) and translation (m) difference from the published rows.
fn pose_errors(
    poses: &[(String, Vector3<f64>, Vector3<f64>, f64)],
    p: &Published,
) -> Vec<(String, f64, f64)> {
    poses
        .iter()
        .enumerate()
        .map(|(i, (name, r, t, _))| {
            let row = &p.extrinsics[6 * i..6 * i + 6];
            let r_pub = Rotation3::from_scaled_axis(Vector3::new(row[0], row[1], row[2]));
            let dr = UnitQuaternion::from_rotation_matrix(
                &(Rotation3::from_scaled_axis(*r) * r_pub.inverse()),
            )
            .angle();
            let dt = (t - Vector3::new(row[3], row[4], row[5])).norm();
            (name.clone(), dr, dt)
        })
        .collect()
}

const CAMERA: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/data/chessboard_left/left_intrinsics.yml"
);
const CORNERS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/data/chessboard_left/corners_opencv46.json"
);

#[test]
fn pose_reproduces_published_extrinsics_from_the_recipe_corners() {
    let (stdout, _) = sgloc(
        &[
            "pose",
            "--camera",
            CAMERA,
            "--chessboard",
            "9x6",
            "--square",
            "0.025",
            "--corners",
            CORNERS,
        ],
        &images(),
    );
    let poses = parse_pose(&stdout);
    assert_eq!(poses.len(), 13);
    for (name, dr, dt) in pose_errors(&poses, &published()) {
        assert!(dr < 1e-6 && dt < 1e-6, "{name}: {dr:e} rad, {dt:e} m");
    }
}

#[test]
fn pose_from_the_images_with_this_opencv_build() {
    let (stdout, _) = sgloc(
        &[
            "pose",
            "--camera",
            CAMERA,
            "--chessboard",
            "9x6",
            "--square",
            "0.025",
        ],
        &images(),
    );
    let poses = parse_pose(&stdout);
    assert_eq!(poses.len(), 13);
    let errors = pose_errors(&poses, &published());
    // Measured: 12 views within 5e-8 rad, left12.jpg 6.7e-6 rad (its corners are 0.008 px off).
    for (name, dr, dt) in &errors {
        assert!(*dr < 2e-5 && *dt < 2e-6, "{name}: {dr:e} rad, {dt:e} m");
    }
    let within = errors
        .iter()
        .filter(|(_, dr, dt)| *dr < 1e-6 && *dt < 1e-6)
        .count();
    assert!(within >= 12, "{errors:?}");
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-300)
}

fn calibrate(extra: &[&str]) -> (String, String, PathBuf) {
    let out = std::env::temp_dir().join(format!(
        "sgloc-calib-{}-{}.yml",
        std::process::id(),
        extra.len()
    ));
    let mut args = vec![
        "calibrate-intrinsics",
        "--chessboard",
        "9x6",
        "--square",
        "0.025",
        "--fix-aspect-ratio",
        "-o",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (stdout, stderr) = sgloc(&args, &images());
    (stdout, stderr, out)
}

#[test]
fn calibration_reproduces_published_intrinsics_from_the_recipe_corners() {
    let (stdout, _, file) = calibrate(&["--corners", CORNERS]);
    let p = published();
    let text = std::fs::read_to_string(&file).unwrap();
    let camera = sgloc_geometry::CameraModel::from_yaml(&text).unwrap();
    let k = camera.matrix();
    for i in [0, 2, 4, 5] {
        assert!(rel(k[i], p.k[i]) <= 1e-6, "K[{i}]: {} vs {}", k[i], p.k[i]);
    }
    for (i, (a, b)) in camera.distortion.to_vec().iter().zip(&p.d).enumerate() {
        assert!(rel(*a, *b) <= 1e-6, "D[{i}]: {a} vs {b}");
    }
    let avg: f64 = Doc::parse(&text)
        .unwrap()
        .scalar("avg_reprojection_error")
        .unwrap()
        .parse()
        .unwrap();
    assert!((avg - p.avg).abs() < 1e-6, "{avg} vs {}", p.avg);
    let printed: f64 = stdout
        .lines()
        .find_map(|l| l.strip_prefix("avg_reprojection_error_px "))
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(format!("{printed:.6}"), "0.392591", "{stdout}");
    assert_eq!(
        stdout.lines().filter(|l| l.starts_with("view ")).count(),
        13
    );
}

#[test]
fn calibration_from_the_images_with_this_opencv_build() {
    let (stdout, _, file) = calibrate(&[]);
    let p = published();
    let camera = sgloc_geometry::CameraModel::load(&file).unwrap();
    let k = camera.matrix();
    // Measured here: K within 2e-6 relative, k3 3e-4, average error 5e-6 px high: the corner
    // difference of Debian's cornerSubPix, not the calibration (see the test above).
    for i in [0, 2, 4, 5] {
        assert!(rel(k[i], p.k[i]) <= 1e-5, "K[{i}]: {} vs {}", k[i], p.k[i]);
    }
    let avg: f64 = stdout
        .lines()
        .find_map(|l| l.strip_prefix("avg_reprojection_error_px "))
        .unwrap()
        .parse()
        .unwrap();
    assert!((avg - p.avg).abs() < 2e-5, "{avg} vs {}", p.avg);
}

#[test]
fn calibration_names_rejected_views() {
    let out = std::env::temp_dir().join(format!("sgloc-calib-reject-{}.yml", std::process::id()));
    let mut files = images();
    files.insert(
        3,
        PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/data/aruco/singlemarkersoriginal.jpg"
        )),
    );
    let (stdout, stderr) = sgloc(
        &[
            "calibrate-intrinsics",
            "--chessboard",
            "9x6",
            "--square",
            "0.025",
            "--fix-aspect-ratio",
            "-o",
            out.to_str().unwrap(),
        ],
        &files,
    );
    assert!(
        stderr.contains("rejected:") && stderr.contains("singlemarkersoriginal.jpg"),
        "{stderr}"
    );
    assert_eq!(
        stdout.lines().filter(|l| l.starts_with("view ")).count(),
        13
    );
}

/// Corners that do not fit one camera (one view's jittered by up to 8 px, as a board found
/// wrongly would be) give no camera file: the error says so and names that view.
#[test]
fn views_that_fit_no_camera_are_refused_naming_the_worst() {
    let text = std::fs::read_to_string(CORNERS).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    let view = &mut doc["views"][4];
    let name = view["image"].as_str().unwrap().to_owned();
    for (k, c) in view["corners"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .enumerate()
    {
        // A fixed, irregular jitter: no homography takes it back.
        let (dx, dy) = (
            8.0 * ((k * 37 % 17) as f64 / 8.0 - 1.0),
            8.0 * ((k * 53 % 13) as f64 / 6.0 - 1.0),
        );
        c[0] = (c[0].as_f64().unwrap() + dx).into();
        c[1] = (c[1].as_f64().unwrap() + dy).into();
    }
    let corners =
        std::env::temp_dir().join(format!("sgloc-calib-jitter-{}.json", std::process::id()));
    std::fs::write(&corners, doc.to_string()).unwrap();
    let out = std::env::temp_dir().join(format!("sgloc-calib-jitter-{}.yml", std::process::id()));
    let output = Command::new(env!("CARGO_BIN_EXE_sgloc"))
        .args([
            "calibrate-intrinsics",
            "--chessboard",
            "9x6",
            "--square",
            "0.025",
            "--fix-aspect-ratio",
            "-o",
            out.to_str().unwrap(),
        ])
        .args(["--corners", corners.to_str().unwrap()])
        .args(images())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success(),
        "a calibration was given out: {stderr}"
    );
    assert!(
        stderr.contains("do not fit one camera") && stderr.contains(&name),
        "{stderr}"
    );
    // It names the models tried and what to change (OpenCV's left set is 13 JPEG views).
    assert!(
        stderr.contains("models tried: standard") && stderr.contains("rational"),
        "{stderr}"
    );
    assert!(
        stderr.contains("To calibrate:")
            && stderr.contains("13 of 13 are JPEG")
            && stderr.contains("more views"),
        "{stderr}"
    );
    assert!(!out.exists(), "{} was written", out.display());
    let _ = std::fs::remove_file(&corners);
}
