//! Rendered frames through OpenCV's real ArUco detector: every marker the truth calls visible
//! is found, with corners where the truth puts them (0.3 px with noise and blur off, 1 px with
//! the default noise), and a hidden one is not reported.

use sgloc_detect::detector::{Detector, DetectorSettings};
use sgloc_sim::dataset::CachedSession;
use sgloc_sim::truth::TruthRecord;
use sgloc_sim::Simulator;

/// The detector as the simulated pipelines configure it (`pipeline.toml`): sgloc's edge fit
/// started from OpenCV's `cornerSubPix` with a window inside one marker cell.
fn detector() -> Detector {
    let settings: DetectorSettings =
        toml::from_str("dictionary = \"DICT_4X4_50\"\ncorner_refinement = \"edges\"\ncorner_refinement_win_size = 3").unwrap();
    Detector::new(&settings).unwrap()
}

/// Worst corner error of the visible markers; panics if one is missed or a hidden one found.
fn check(encoded: &[u8], truth: &TruthRecord, detector: &mut Detector) -> f64 {
    let image = opencv::imgcodecs::imdecode(
        &opencv::core::Vector::<u8>::from_slice(encoded),
        opencv::imgcodecs::IMREAD_GRAYSCALE,
    )
    .unwrap();
    let found = detector.detect(&image).unwrap();
    let mut worst: f64 = 0.0;
    for m in &truth.markers {
        let hit = found.iter().find(|f| f.id == m.id);
        match (m.visible, hit) {
            (true, None) => panic!(
                "frame {}: visible marker {} not detected",
                truth.frame, m.id
            ),
            (false, Some(_)) if m.visible_fraction < 0.5 => {
                panic!("frame {}: hidden marker {} reported", truth.frame, m.id)
            }
            (true, Some(f)) => {
                for k in 0..4 {
                    let e = (f.corners_px[k][0] - m.corners_px[k][0])
                        .hypot(f.corners_px[k][1] - m.corners_px[k][1]);
                    worst = worst.max(e);
                }
            }
            _ => {}
        }
    }
    assert!(
        found
            .iter()
            .all(|f| truth.markers.iter().any(|m| m.id == f.id)),
        "frame {}: a foreign id {found:?}",
        truth.frame
    );
    worst
}

/// A short session (install and one cycle, every phase rendered) at 2560x1440.
fn session(render: &str) -> CachedSession {
    let text = format!(
        "name = \"aruco-test\"\n[[path]]\ncols = 4\n[gait]\nleg_release_frames = 1\nleg_anchor_frames = 1\nleg_order = [1, 4, 2, 3]\n[render]\n{render}\n"
    );
    CachedSession::new(Simulator::new(&text, "aruco-test").unwrap())
}

#[test]
fn corners_match_the_truth_without_noise() {
    let cached = session("ideal = true");
    let mut detector = detector();
    let mut worst: f64 = 0.0;
    for index in (0..cached.sim.frame_count()).step_by(3) {
        let (encoded, truth, _) = cached.frame_image(index).unwrap();
        assert!(
            truth.markers.iter().all(|m| m.visible),
            "frame {index}: nothing covers the markers here"
        );
        worst = worst.max(check(&encoded, &truth, &mut detector));
    }
    eprintln!("worst corner error without noise: {worst:.3} px");
    assert!(worst < 0.3, "{worst}");
}

#[test]
fn corners_match_the_truth_with_default_noise() {
    let cached = session("");
    let mut detector = detector();
    let mut worst: f64 = 0.0;
    for index in (1..cached.sim.frame_count()).step_by(3) {
        let (encoded, truth, _) = cached.frame_image(index).unwrap();
        worst = worst.max(check(&encoded, &truth, &mut detector));
    }
    eprintln!("worst corner error with default noise: {worst:.3} px");
    assert!(worst < 1.0, "{worst}");
}

/// A hose over one marker, then over all four: the truth marks them hidden and the detector
/// reports none of them; the markers it does not cover are still found.
#[test]
fn hoses_hide_markers_from_the_truth_and_the_detector() {
    let text = "name = \"cable-test\"\n[[path]]\ncols = 4\ncycles = 2\n\
                [[faults]]\nkind = \"cable\"\nclaws = [2]\ncycles = [1]\n\
                [[faults]]\nkind = \"cable\"\nclaws = [1, 2, 3, 4]\ncycles = [2]\n";
    let cached = CachedSession::new(Simulator::new(text, "cable-test").unwrap());
    let mut detector = detector();
    let settled = |cycle: u32| {
        cached
            .sim
            .session
            .frames
            .iter()
            .find(|f| f.cycle == cycle && f.phase == sgloc_msgs::CrawlPhase::Settled)
            .unwrap()
            .index
    };
    for (cycle, hidden) in [(1, vec![1u32]), (2, vec![0, 1, 2, 3])] {
        let (encoded, truth, _) = cached.frame_image(settled(cycle)).unwrap();
        let image = opencv::imgcodecs::imdecode(
            &opencv::core::Vector::<u8>::from_slice(&encoded),
            opencv::imgcodecs::IMREAD_GRAYSCALE,
        )
        .unwrap();
        let found: Vec<u32> = detector
            .detect(&image)
            .unwrap()
            .iter()
            .map(|f| f.id)
            .collect();
        for m in &truth.markers {
            let covered = hidden.contains(&m.id);
            assert_eq!(
                m.visible, !covered,
                "cycle {cycle}: marker {} visible in the truth",
                m.id
            );
            if covered {
                assert!(
                    m.visible_fraction < 0.05,
                    "cycle {cycle}: marker {} {}",
                    m.id,
                    m.visible_fraction
                );
            }
            assert_eq!(
                found.contains(&m.id),
                !covered,
                "cycle {cycle}: marker {} detected: {found:?}",
                m.id
            );
        }
    }
}

/// `scenarios/paper.toml` spells out the built-in defaults.
#[test]
fn the_paper_scenario_file_is_the_default() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/paper.toml");
    let file = sgloc_sim::scenario::Scenario::load(std::path::Path::new(path)).unwrap();
    assert_eq!(file, sgloc_sim::scenario::Scenario::default());
}

/// Small markers seen obliquely at any roll, rendered alone (`marker_views`) through a wide
/// lens with noise and blur, detected by OpenCV and fitted whole (`corner_refinement =
/// "marker"`, with the lens): every corner within 0.3 px of the truth, none dropped.
#[test]
fn the_whole_marker_fit_puts_small_oblique_markers_corners_at_the_pixels_limit() {
    use sgloc_geometry::{CameraModel, Distortion};
    use sgloc_sim::marker_views::{render_marker, MarkerView};
    let camera = CameraModel::new(
        400.0,
        400.0,
        319.5,
        239.5,
        Distortion::Polynomial(sgloc_geometry::Polynomial {
            k1: -0.1,
            ..Default::default()
        }),
        640,
        480,
    );
    let grid = sgloc_sim::render::RayGrid::new(&camera).unwrap();
    let spec = sgloc_sim::scenario::RenderSpec {
        read_noise_dn: 4.0,
        defocus_sigma_px: 0.6,
        ..Default::default()
    };
    let settings: DetectorSettings =
        toml::from_str("dictionary = \"DICT_4X4_50\"\ncorner_refinement = \"marker\"\ncorner_refinement_win_size = 3").unwrap();
    let mut detector = Detector::new(&settings).unwrap();
    detector.set_lens(Some(camera.clone()));
    let dictionary = opencv::aruco::get_predefined_dictionary(
        opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_4X4_50,
    )
    .unwrap();
    let texture = sgloc_sim::marker_cells(&dictionary, 3).unwrap();
    let (mut worst, mut found) = (0.0f64, 0);
    for k in 0..8 {
        let view = MarkerView {
            side_px: [20.0, 24.0][k % 2],
            roll_deg: 17.0 + 41.0 * k as f64,
            obliquity_deg: 50.0 + (k % 3) as f64 * 5.0,
            tilt_axis_deg: 29.0 * k as f64,
            centre_px: [120.0 + 55.0 * k as f64, 140.0 + 25.0 * k as f64],
            white_level: 0.7,
        };
        let rendered =
            render_marker(&camera, &grid, &spec, &texture, 45.0, &view, k as u64).unwrap();
        let image = opencv::core::Mat::new_rows_cols_with_data(480, 640, &rendered.frame.pixels)
            .unwrap()
            .clone_pointee();
        let hit = detector
            .detect(&image)
            .unwrap()
            .into_iter()
            .find(|f| f.id == 3);
        let mut poor = Vec::new();
        detector.take_poor_fits(&mut poor);
        assert!(poor.is_empty(), "view {k}: {poor:?}");
        let Some(hit) = hit else { continue };
        found += 1;
        for (c, t) in hit.corners_px.iter().zip(&rendered.corners_px) {
            worst = worst.max((c[0] - t[0]).hypot(c[1] - t[1]));
        }
    }
    eprintln!("{found} of 8 small oblique markers found; worst corner {worst:.3} px");
    assert!(found >= 6, "OpenCV found {found} of 8");
    assert!(worst <= 0.3, "worst corner {worst:.3} px");
}
