//! Geometry core timings beside the paper's (Python on an i7-10700K): extrinsic calibration
//! 50 ms, one claw estimate 20 ms. Run: `cargo bench -p sgloc-geometry`.

use nalgebra::{Point2, Point3, Rotation3, Vector3};
use sgloc_geometry::camera::{CameraModel, Distortion};
use sgloc_geometry::claw::{claw_from_marker_plane, claw_from_marker_pose, marker_corners};
use sgloc_geometry::pose::{solve_pnp, PnpOptions, Pose};
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::tubesheet::{hualong_one, Lattice, TubeId, TubeMap};

fn main() {
    divan::main();
}

fn camera() -> CameraModel {
    CameraModel::new(
        1400.0,
        1400.0,
        960.0,
        540.0,
        Distortion::Polynomial(sgloc_geometry::Polynomial {
            k1: -0.1,
            k2: 0.03,
            p1: 0.0005,
            p2: -0.0003,
            k3: 0.0,
            ..Default::default()
        }),
        1920,
        1080,
    )
}

/// A camera 2.5 m below the sheet, looking up at the robot.
fn camera_from_world() -> Pose {
    let rotation = Rotation3::from_scaled_axis(Vector3::new(0.05, -0.03, 0.02))
        * Rotation3::from_scaled_axis(Vector3::new(std::f64::consts::PI, 0.0, 0.0));
    let centre = Vector3::new(1200.0, 700.0, 0.0);
    Pose {
        rotation,
        translation: Vector3::new(0.0, 0.0, 2500.0) - rotation * centre,
    }
}

/// The 16 corners of the four claws' markers at Table 1's Fig. 6c position, with noise.
fn four_markers() -> (Vec<Point3<f64>>, Vec<Point2<f64>>) {
    let (camera, pose, robot) = (camera(), camera_from_world(), RobotModel::paper_default());
    let mut world = Vec::new();
    let mut pixels = Vec::new();
    let mut k = 0.0f64;
    for claw in &robot.claws {
        let at = (1413.98 + claw.pattern_mm[0], 562.5 + claw.pattern_mm[1]);
        for m in marker_corners(robot.marker_size_mm) {
            let w = Point3::new(at.0 + m.x, at.1 - m.y, -claw.marker_depth_mm);
            let p = camera.project(&pose.transform(&w)).unwrap();
            k += 1.0;
            pixels.push(Point2::new(
                p.x + 0.2 * (k * 1.7).sin(),
                p.y + 0.2 * (k * 2.3).cos(),
            ));
            world.push(w);
        }
    }
    (world, pixels)
}

#[divan::bench]
fn extrinsics_from_4_markers_16_points(bencher: divan::Bencher) {
    let (world, pixels) = four_markers();
    let camera = camera();
    bencher.bench(|| {
        solve_pnp(
            &camera,
            divan::black_box(&world),
            divan::black_box(&pixels),
            &PnpOptions::default(),
        )
        .unwrap()
    });
}

fn one_marker() -> [Point2<f64>; 4] {
    let (_, pixels) = four_markers();
    [pixels[0], pixels[1], pixels[2], pixels[3]]
}

#[divan::bench]
fn claw_estimate_marker_pose(bencher: divan::Bencher) {
    let (camera, pose, robot) = (camera(), camera_from_world(), RobotModel::paper_default());
    let corners = one_marker();
    bencher.bench(|| {
        claw_from_marker_pose(
            &camera,
            &pose,
            &robot.claws[0],
            45.0,
            divan::black_box(&corners),
            0.2,
        )
        .unwrap()
    });
}

#[divan::bench]
fn claw_estimate_marker_plane(bencher: divan::Bencher) {
    let (camera, pose, robot) = (camera(), camera_from_world(), RobotModel::paper_default());
    let corners = one_marker();
    bencher.bench(|| {
        claw_from_marker_plane(
            &camera,
            &pose,
            &robot.claws[0],
            45.0,
            divan::black_box(&corners),
            0.2,
        )
        .unwrap()
    });
}

/// 10,000 tubes (100 columns x 100 rows) of the Hualong lattice as a CSV map.
fn map_10000() -> TubeMap {
    let lattice = Lattice {
        outline: None,
        ..hualong_one()
    };
    let mut csv = String::from("row,col,x_mm,y_mm,status\n");
    for col in 0..100 {
        for row in 0..100 {
            let c = lattice.lattice_centre(TubeId { row, col });
            csv += &format!("{row},{col},{:.4},{:.4},ok\n", c.x, c.y);
        }
    }
    TubeMap::from_csv(&csv, 25.0).unwrap()
}

fn probe_points() -> Vec<Point2<f64>> {
    (0..1024)
        .map(|i| {
            Point2::new(
                20.0 + (i as f64 * 37.77) % 2100.0,
                10.0 + (i as f64 * 53.13) % 2450.0,
            )
        })
        .collect()
}

#[divan::bench]
fn snap_csv_map_10000_tubes(bencher: divan::Bencher) {
    let map = map_10000();
    assert_eq!(map.tubes().len(), 10_000);
    let points = probe_points();
    let mut i = 0;
    bencher.bench_local(|| {
        i = (i + 1) % points.len();
        map.snap(divan::black_box(&points[i])).unwrap()
    });
}

#[divan::bench]
fn snap_lattice(bencher: divan::Bencher) {
    let lattice = hualong_one();
    let points = probe_points();
    let mut i = 0;
    bencher.bench_local(|| {
        i = (i + 1) % points.len();
        lattice.snap(divan::black_box(&points[i]))
    });
}
