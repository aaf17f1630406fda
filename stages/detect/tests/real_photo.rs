//! The detector core on the real ArUco photo from OpenCV contrib 4.6.0 against its test's
//! published gold corners (|dx|, |dy| <= 1 px).

use opencv::imgcodecs;
use serde_json::Value;
use sgloc_detect::detector::{CornerRefinement, Detector, DetectorSettings, DictionaryName};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/aruco");

fn settings(refinement: CornerRefinement, aruco3: bool) -> DetectorSettings {
    toml::from_str::<DetectorSettings>("dictionary = \"DICT_6X6_250\"")
        .map(|s| DetectorSettings { corner_refinement: refinement, aruco3, ..s })
        .unwrap()
}

fn gold() -> Vec<(u32, Vec<f64>)> {
    let v: Value = serde_json::from_str(&std::fs::read_to_string(format!("{DATA}/gold_reference.json")).unwrap()).unwrap();
    v["tests"]["can_find_singlemarkersoriginal"]["markers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| (m["id"].as_u64().unwrap() as u32, m["corners"].as_array().unwrap().iter().map(|c| c.as_f64().unwrap()).collect()))
        .collect()
}

fn image() -> opencv::core::Mat {
    imgcodecs::imread(format!("{DATA}/singlemarkersoriginal.jpg").as_str(), imgcodecs::IMREAD_GRAYSCALE).unwrap()
}

/// The contrib test's own condition: default detector parameters (no corner refinement).
#[test]
fn finds_gold_markers_within_one_pixel() {
    let mut detector = Detector::new(&settings(CornerRefinement::None, false)).unwrap();
    let found = detector.detect(&image()).unwrap();
    let gold = gold();
    assert_eq!(found.len(), gold.len(), "{found:?}");
    for (id, corners) in gold {
        let f = found.iter().find(|f| f.id == id).unwrap_or_else(|| panic!("marker {id} missing"));
        for k in 0..4 {
            let (dx, dy) = (f.corners_px[k][0] - corners[2 * k], f.corners_px[k][1] - corners[2 * k + 1]);
            assert!(dx.abs() <= 1.0 && dy.abs() <= 1.0, "marker {id} corner {k}: ({dx}, {dy})");
        }
    }
}

/// Sub-pixel refinement as configured reaches OpenCV 4.6's own result (Python build,
/// `make_subpix_reference.py`): the settings reach the detector unchanged.
#[test]
fn subpix_corners_match_opencv_python() {
    let v: Value = serde_json::from_str(&std::fs::read_to_string(format!("{DATA}/subpix_opencv46.json")).unwrap()).unwrap();
    let mut detector = Detector::new(&settings(CornerRefinement::Subpix, false)).unwrap();
    let found = detector.detect(&image()).unwrap();
    let reference = v["markers"].as_array().unwrap();
    assert_eq!(found.len(), reference.len());
    for m in reference {
        let id = m["id"].as_u64().unwrap() as u32;
        let f = found.iter().find(|f| f.id == id).unwrap();
        for k in 0..8 {
            let want = m["corners"][k].as_f64().unwrap();
            assert!((f.corners_px[k / 2][k % 2] - want).abs() < 1e-3, "marker {id} value {k}: {} vs {want}", f.corners_px[k / 2][k % 2]);
        }
    }
}

/// ArUco3 fast mode, as OpenCV 4.6's Python build behaves on this 640x480 photo: with its
/// default canonical side (32 px) the ~40 px markers are lost; 16 px finds all six.
#[test]
fn aruco3_mode_behaves_as_opencv() {
    let ids = |side: i32| {
        let s = DetectorSettings { aruco3_min_side_length_canonical_px: side, ..settings(CornerRefinement::Subpix, true) };
        let mut ids: Vec<u32> = Detector::new(&s).unwrap().detect(&image()).unwrap().iter().map(|f| f.id).collect();
        ids.sort();
        ids
    };
    assert_eq!(ids(32), Vec::<u32>::new());
    assert_eq!(ids(16), vec![23, 40, 62, 98, 124, 203]);
}

#[test]
fn dictionary_ids_follow_opencv() {
    assert_eq!(DictionaryName::DICT_6X6_250.opencv_id(), opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_6X6_250 as i32);
    assert_eq!(DictionaryName::DICT_APRILTAG_36h11.opencv_id(), opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_APRILTAG_36h11 as i32);
    assert_eq!(DictionaryName::DICT_ARUCO_ORIGINAL.opencv_id(), opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_ARUCO_ORIGINAL as i32);
}
