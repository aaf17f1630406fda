//! The tracked detect stage's scans on drawn frames: which scan a frame gets when markers go
//! missing and legs swing, and what each scan finds.

use opencv::core::{Mat, Rect, Scalar, Size, CV_8UC1};
use opencv::prelude::*;
use opencv::{aruco, imgproc};
use sgloc_detect::tracker::FullReason;
use sgloc_detect::{DetectParams, Detection, FrameDetection};

const SIDE: i32 = 96;

/// A 1920x1080 grey frame with DICT_4X4_50 markers `SIDE` px a side, each `(id, top-left)`,
/// in a white margin, slightly blurred as a lens would.
fn frame(markers: &[(u32, [i32; 2])]) -> Mat {
    let dictionary =
        aruco::get_predefined_dictionary(aruco::PREDEFINED_DICTIONARY_NAME::DICT_4X4_50).unwrap();
    let mut image =
        Mat::new_rows_cols_with_default(1080, 1920, CV_8UC1, Scalar::all(150.0)).unwrap();
    for (id, [x, y]) in markers {
        let margin = SIDE / 6;
        let mut quiet = Mat::roi_mut(
            &mut image,
            Rect::new(x - margin, y - margin, SIDE + 2 * margin, SIDE + 2 * margin),
        )
        .unwrap();
        quiet
            .set_to(&Scalar::all(230.0), &opencv::core::no_array())
            .unwrap();
        let mut drawn = Mat::default();
        aruco::draw_marker(&dictionary, *id as i32, SIDE, &mut drawn, 1).unwrap();
        let mut place = Mat::roi_mut(&mut image, Rect::new(*x, *y, SIDE, SIDE)).unwrap();
        drawn.copy_to(&mut place).unwrap();
    }
    let mut blurred = Mat::default();
    imgproc::gaussian_blur(
        &image,
        &mut blurred,
        Size::new(0, 0),
        0.8,
        0.0,
        opencv::core::BORDER_REPLICATE,
    )
    .unwrap();
    blurred
}

fn ids(d: &FrameDetection) -> Vec<u32> {
    let mut ids: Vec<u32> = d.found.iter().map(|f| f.id).collect();
    ids.sort();
    ids
}

/// Where marker `id` was found: its top-left corner's distance from `at`, px.
fn off(d: &FrameDetection, id: u32, at: [i32; 2]) -> f64 {
    let f = d.found.iter().find(|f| f.id == id).expect("found");
    f.corners_px
        .iter()
        .map(|c| (c[0] - at[0] as f64 + 0.5).hypot(c[1] - at[1] as f64 + 0.5))
        .fold(f64::MAX, f64::min)
}

/// A marker behind a hose (a full-resolution scan missed it) is not scanned for at full
/// resolution again when a swinging leg's marker leaves its region: the recovery scan is
/// reduced and finds the swinging one, and the hidden one's last sighting is searched at full
/// resolution. It comes back where it was seen and is found at once.
#[test]
fn a_region_miss_beside_a_hidden_marker_scans_reduced() {
    let params: DetectParams =
        toml::from_str("robot_marker_ids = [0, 1, 2, 3]\n[aruco]\ndictionary = \"DICT_4X4_50\"\n")
            .unwrap();
    let mut detection = Detection::new(&params, None).unwrap();
    let at = [
        (0, [300, 300]),
        (1, [1400, 300]),
        (2, [300, 700]),
        (3, [1400, 700]),
    ];
    let mut d = FrameDetection::default();

    detection.detect(&frame(&at), &mut d).unwrap();
    assert_eq!(d.searched.full, Some(FullReason::First));
    assert_eq!(ids(&d), [0, 1, 2, 3]);

    // Marker 1 covered: its region misses, and the whole frame at full resolution too.
    let hidden = [at[0], at[2], at[3]];
    detection.detect(&frame(&hidden), &mut d).unwrap();
    assert_eq!(d.searched.full, Some(FullReason::RegionMiss));
    assert!(
        !d.searched.multiscale,
        "a marker missing from a reduced scan is looked for at full resolution"
    );
    assert_eq!(ids(&d), [0, 2, 3]);

    // Still covered, and marker 2's leg swings 300 px, out of its region.
    let swung = [at[0], (2, [600, 700]), at[3]];
    detection.detect(&frame(&swung), &mut d).unwrap();
    assert_eq!(d.searched.full, Some(FullReason::RegionMiss));
    assert!(
        d.searched.multiscale,
        "the hidden marker does not force a full-resolution scan"
    );
    assert!(
        !d.searched.missing_regions.is_empty(),
        "the hidden marker's last sighting is searched"
    );
    assert_eq!(ids(&d), [0, 2, 3]);
    assert!(
        off(&d, 2, [600, 700]) < 0.5,
        "marker 2 at {:.2} px",
        off(&d, 2, [600, 700])
    );

    // Marker 1 back where it was while marker 3's leg swings: both found on this frame.
    let back = [at[0], at[1], (2, [600, 700]), (3, [1100, 700])];
    detection.detect(&frame(&back), &mut d).unwrap();
    assert_eq!(d.searched.full, Some(FullReason::RegionMiss));
    assert_eq!(ids(&d), [0, 1, 2, 3]);
    assert!(off(&d, 1, [1400, 300]) < 0.5 && off(&d, 3, [1100, 700]) < 0.5);
}
