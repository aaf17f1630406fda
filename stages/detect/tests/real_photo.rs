//! The detector core on the real ArUco photo from OpenCV contrib 4.6.0 against its test's
//! published gold corners (|dx|, |dy| <= 1 px).

use opencv::imgcodecs;
use serde_json::Value;
use sgloc_detect::detector::{CornerRefinement, Detector, DetectorSettings, DictionaryName};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/aruco");

fn settings(refinement: CornerRefinement, aruco3: bool) -> DetectorSettings {
    toml::from_str::<DetectorSettings>("dictionary = \"DICT_6X6_250\"")
        .map(|s| DetectorSettings {
            corner_refinement: refinement,
            aruco3,
            ..s
        })
        .unwrap()
}

fn gold() -> Vec<(u32, Vec<f64>)> {
    let v: Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{DATA}/gold_reference.json")).unwrap(),
    )
    .unwrap();
    v["tests"]["can_find_singlemarkersoriginal"]["markers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            (
                m["id"].as_u64().unwrap() as u32,
                m["corners"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|c| c.as_f64().unwrap())
                    .collect(),
            )
        })
        .collect()
}

fn image() -> opencv::core::Mat {
    imgcodecs::imread(
        format!("{DATA}/singlemarkersoriginal.jpg").as_str(),
        imgcodecs::IMREAD_GRAYSCALE,
    )
    .unwrap()
}

/// The contrib test's own condition: default detector parameters (no corner refinement).
#[test]
fn finds_gold_markers_within_one_pixel() {
    let mut detector = Detector::new(&settings(CornerRefinement::None, false)).unwrap();
    let found = detector.detect(&image()).unwrap();
    let gold = gold();
    assert_eq!(found.len(), gold.len(), "{found:?}");
    for (id, corners) in gold {
        let f = found
            .iter()
            .find(|f| f.id == id)
            .unwrap_or_else(|| panic!("marker {id} missing"));
        for k in 0..4 {
            let (dx, dy) = (
                f.corners_px[k][0] - corners[2 * k],
                f.corners_px[k][1] - corners[2 * k + 1],
            );
            assert!(
                dx.abs() <= 1.0 && dy.abs() <= 1.0,
                "marker {id} corner {k}: ({dx}, {dy})"
            );
        }
    }
}

/// Sub-pixel refinement as configured reaches OpenCV 4.6's own result (Python build,
/// `make_subpix_reference.py`): the settings reach the detector unchanged.
#[test]
fn subpix_corners_match_opencv_python() {
    let v: Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{DATA}/subpix_opencv46.json")).unwrap(),
    )
    .unwrap();
    let mut detector = Detector::new(&settings(CornerRefinement::Subpix, false)).unwrap();
    let found = detector.detect(&image()).unwrap();
    let reference = v["markers"].as_array().unwrap();
    assert_eq!(found.len(), reference.len());
    for m in reference {
        let id = m["id"].as_u64().unwrap() as u32;
        let f = found.iter().find(|f| f.id == id).unwrap();
        for k in 0..8 {
            let want = m["corners"][k].as_f64().unwrap();
            assert!(
                (f.corners_px[k / 2][k % 2] - want).abs() < 1e-3,
                "marker {id} value {k}: {} vs {want}",
                f.corners_px[k / 2][k % 2]
            );
        }
    }
}

/// ArUco3 fast mode, as OpenCV 4.6's Python build behaves on this 640x480 photo: with its
/// default canonical side (32 px) the ~40 px markers are lost; 16 px finds all six.
#[test]
fn aruco3_mode_behaves_as_opencv() {
    let ids = |side: i32| {
        let s = DetectorSettings {
            aruco3_min_side_length_canonical_px: side,
            ..settings(CornerRefinement::Subpix, true)
        };
        let mut ids: Vec<u32> = Detector::new(&s)
            .unwrap()
            .detect(&image())
            .unwrap()
            .iter()
            .map(|f| f.id)
            .collect();
        ids.sort();
        ids
    };
    assert_eq!(ids(32), Vec::<u32>::new());
    assert_eq!(ids(16), vec![23, 40, 62, 98, 124, 203]);
}

#[test]
fn dictionary_ids_follow_opencv() {
    assert_eq!(
        DictionaryName::DICT_6X6_250.opencv_id(),
        opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_6X6_250 as i32
    );
    assert_eq!(
        DictionaryName::DICT_APRILTAG_36h11.opencv_id(),
        opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_APRILTAG_36h11 as i32
    );
    assert_eq!(
        DictionaryName::DICT_ARUCO_ORIGINAL.opencv_id(),
        opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_ARUCO_ORIGINAL as i32
    );
}

const APRILTAG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/apriltag");
const APRILTAG_PHOTOS: [&str; 3] = [
    "33369213973_9d9bb4cc96_c",
    "34085369442_304b6bafd9_c",
    "34139872896_defdb2f8d9_c",
];

/// The AprilTag 3 library's detections of a photo (`id, (x y), (x y), (x y), (x y)` a line).
fn apriltag_reference(name: &str) -> Vec<(u32, [[f64; 2]; 4])> {
    let text = std::fs::read_to_string(format!("{APRILTAG}/{name}.txt")).unwrap();
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|line| {
            let numbers: Vec<f64> = line
                .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
                .filter(|s| !s.is_empty())
                .map(|s| s.parse().unwrap())
                .collect();
            assert_eq!(numbers.len(), 9, "{name}.txt: `{line}`");
            (
                numbers[0] as u32,
                std::array::from_fn(|k| [numbers[1 + 2 * k], numbers[2 + 2 * k]]),
            )
        })
        .collect()
}

/// Whether two detections are one marker: every corner of `a` within `tol` px of a corner of
/// `b` (libraries start the corners at different places).
fn same_marker(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4], tol: f64) -> bool {
    a.iter()
        .all(|p| b.iter().any(|q| (p[0] - q[0]).hypot(p[1] - q[1]) <= tol))
}

/// The detect stage's first scan with its built-in defaults (tracked, multi-scale) finds every
/// marker a full-resolution scan finds, on real photographs of small, oblique AprilTag 36h11
/// tags (a reduced first scan found 2 of them), with the same corners. The AprilTag 3 library
/// finds 47 there (OpenCV's detector 22); most of what OpenCV finds is where AprilTag 3 puts a
/// tag, corners within a few px of its (neither is the truth on 25 px tags in a JPEG).
#[test]
fn the_first_scan_finds_every_small_tag_a_full_resolution_scan_finds() {
    let params: sgloc_detect::DetectParams = toml::from_str(
        "robot_marker_ids = [0, 1, 2, 3]\n[aruco]\ndictionary = \"DICT_APRILTAG_36h11\"\n",
    )
    .unwrap();
    assert_eq!(
        params.mode,
        sgloc_detect::DetectMode::Tracked,
        "the built-in default"
    );
    let (mut staged, mut full_resolution, mut reference_total) = (0, 0, 0);
    let mut offsets: Vec<f64> = Vec::new();
    for name in APRILTAG_PHOTOS {
        let image = imgcodecs::imread(
            format!("{APRILTAG}/{name}.jpg").as_str(),
            imgcodecs::IMREAD_GRAYSCALE,
        )
        .unwrap();
        let reference = apriltag_reference(name);
        let full = Detector::new(&params.aruco)
            .unwrap()
            .detect(&image)
            .unwrap();
        let mut detection = sgloc_detect::Detection::new(&params, None).unwrap();
        let mut first = sgloc_detect::FrameDetection::default();
        detection.detect(&image, &mut first).unwrap();
        assert!(
            first.searched.full.is_some() && !first.searched.multiscale,
            "{name}: the first scan is whole, at full resolution"
        );
        for f in &full {
            assert!(
                first
                    .found
                    .iter()
                    .any(|g| g.id == f.id && same_marker(&g.corners_px, &f.corners_px, 0.01)),
                "{name}: the first scan lost marker {} at {:?}",
                f.id,
                f.corners_px
            );
        }
        assert_eq!(first.found.len(), full.len(), "{name}");
        for f in &first.found {
            // The reference tag nearest to this one, and how far its farthest corner is.
            let off = reference
                .iter()
                .filter(|(id, _)| *id == f.id)
                .map(|(_, r)| {
                    f.corners_px
                        .iter()
                        .map(|p| {
                            r.iter()
                                .map(|q| (p[0] - q[0]).hypot(p[1] - q[1]))
                                .fold(f64::MAX, f64::min)
                        })
                        .fold(0.0, f64::max)
                })
                .fold(f64::MAX, f64::min);
            offsets.push(off);
        }
        eprintln!(
            "{name}: first scan {}, full resolution {}, AprilTag 3 {}",
            first.found.len(),
            full.len(),
            reference.len()
        );
        (staged, full_resolution, reference_total) = (
            staged + first.found.len(),
            full_resolution + full.len(),
            reference_total + reference.len(),
        );
    }
    offsets.sort_by(f64::total_cmp);
    eprintln!("all three: first scan {staged}, OpenCV full resolution {full_resolution}, AprilTag 3 {reference_total}; farthest corner from AprilTag 3's: {offsets:.2?}");
    assert_eq!(reference_total, 47);
    assert!(
        staged >= 20,
        "the first scans found {staged} of the 47 tags"
    );
    let near = offsets.iter().filter(|&&d| d <= 6.0).count();
    assert!(
        near * 10 >= staged * 8,
        "{near} of {staged} within 6 px of AprilTag 3's corners"
    );
}
