//! Tracked detection (`sgloc-detect`, `mode = "tracked"`) against full-frame detection on the
//! same rendered frames: the same robot markers on every frame of the default session, corners
//! within 0.02 px, and a marker found again on the frame it comes out from behind a cable.

use sgloc_detect::detect_frame;
use sgloc_detect::detector::{Detector, DetectorSettings, Found};
use sgloc_detect::tracker::{Tracker, TrackingSettings};
use sgloc_sim::dataset::CachedSession;
use sgloc_sim::Simulator;
use std::path::Path;

const ROBOT: [u32; 4] = [0, 1, 2, 3];

/// The detector as `pipeline.toml` configures it.
fn detector() -> Detector {
    let settings: DetectorSettings =
        toml::from_str("dictionary = \"DICT_4X4_50\"\ncorner_refinement = \"edges\"\ncorner_refinement_win_size = 3").unwrap();
    Detector::new(&settings).unwrap()
}

fn decode(png: &[u8]) -> opencv::core::Mat {
    opencv::imgcodecs::imdecode(&opencv::core::Vector::<u8>::from_slice(png), opencv::imgcodecs::IMREAD_GRAYSCALE).unwrap()
}

fn robot(found: &[Found]) -> Vec<&Found> {
    let mut r: Vec<&Found> = found.iter().filter(|f| ROBOT.contains(&f.id)).collect();
    r.sort_by_key(|f| f.id);
    r
}

/// Runs both modes over every frame; returns (frames searched by regions alone, worst corner
/// difference px, per frame the robot ids tracked mode found).
fn compare(cached: &CachedSession) -> (u32, f64, Vec<Vec<u32>>) {
    let (mut full, mut tracked_detector) = (detector(), detector());
    let mut tracker = Tracker::new(TrackingSettings::default(), ROBOT.to_vec());
    let (mut regions_only, mut worst) = (0u32, 0.0f64);
    let mut ids = Vec::new();
    for index in 0..cached.sim.frame_count() {
        let (png, _, _) = cached.frame_png(index).unwrap();
        let image = decode(&png);
        let reference = full.detect(&image).unwrap();
        let (found, searched) = detect_frame(&mut tracked_detector, Some(&mut tracker), &image, &ROBOT).unwrap();
        let (a, b) = (robot(&reference), robot(&found));
        let id_list = |v: &[&Found]| v.iter().map(|f| f.id).collect::<Vec<_>>();
        assert_eq!(id_list(&a), id_list(&b), "frame {index}: full-frame and tracked detection found different robot markers ({searched:?})");
        for (f, t) in a.iter().zip(&b) {
            for k in 0..4 {
                let d = (f.corners_px[k][0] - t.corners_px[k][0]).hypot(f.corners_px[k][1] - t.corners_px[k][1]);
                worst = worst.max(d);
            }
        }
        regions_only += u32::from(searched.full.is_none());
        ids.push(id_list(&b));
    }
    (regions_only, worst, ids)
}

#[test]
fn tracked_mode_finds_what_full_frame_detection_finds_on_the_default_session() {
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/paper.toml");
    let cached = CachedSession::new(Simulator::load(&scenario).unwrap());
    let (regions_only, worst, _) = compare(&cached);
    let frames = cached.sim.frame_count();
    eprintln!("tracked: {regions_only} of {frames} frames searched in regions alone; corners within {worst:.4} px of full-frame");
    assert!(worst <= 0.02, "corners {worst} px from full-frame detection");
    // It does track: most frames are searched in the markers' regions alone.
    assert!(regions_only * 2 > frames, "only {regions_only} of {frames} frames tracked");
}

#[test]
fn a_marker_is_found_again_on_the_frame_it_leaves_the_cable() {
    // The localization tests' cable session: a hose over all four markers in cycle 2.
    let text = "name = \"loc-cable\"\n[[path]]\ncols = 4\ncycles = 3\n[[faults]]\nkind = \"cable\"\nclaws = [1, 2, 3, 4]\ncycles = [2]\n";
    let cached = CachedSession::new(Simulator::new(text, "loc-cable").unwrap());
    let (_, worst, ids) = compare(&cached);
    assert!(worst <= 0.02, "{worst}");
    let mut hidden_then_seen = 0;
    for index in 0..cached.sim.frame_count() {
        let truth = cached.sim.truth(index).unwrap();
        for m in truth.markers.iter().filter(|m| ROBOT.contains(&m.id)) {
            if m.visible && m.visible_fraction >= 0.999 {
                assert!(ids[index as usize].contains(&m.id), "frame {index}: visible marker {} not found", m.id);
                let before = index.checked_sub(1).map(|p| cached.sim.truth(p).unwrap());
                if before.is_some_and(|b| b.markers.iter().any(|o| o.id == m.id && !o.visible)) {
                    hidden_then_seen += 1;
                }
            }
        }
    }
    assert!(hidden_then_seen >= 1, "the session has no marker coming out from behind the cable");
}
