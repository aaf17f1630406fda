//! Tracked detection (`sgloc-detect`, `mode = "tracked"`) against full-frame detection on the
//! same rendered frames: the same robot markers on every frame of the default session, corners
//! within 0.02 px, still markers followed by their edges, a marker found again on the frame it
//! comes out from behind a cable, and a followed frame without a heap allocation.

use sgloc_detect::detector::{Detector, DetectorSettings, Found};
use sgloc_detect::{DetectParams, Detection, FrameDetection};
use sgloc_sim::dataset::CachedSession;
use sgloc_sim::Simulator;
use std::path::Path;

const ROBOT: [u32; 4] = [0, 1, 2, 3];

/// Counts this thread's heap allocations (the allocation-free test reads it around one call).
struct Counting;

thread_local! {
    static ALLOCATIONS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

unsafe impl std::alloc::GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        ALLOCATIONS.with(|a| a.set(a.get() + 1));
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|a| a.set(a.get() + 1));
        unsafe { std::alloc::System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static COUNTING: Counting = Counting;

/// The detector as `pipeline.toml` configures it.
fn detector() -> Detector {
    let settings: DetectorSettings =
        toml::from_str("dictionary = \"DICT_4X4_50\"\ncorner_refinement = \"edges\"\ncorner_refinement_win_size = 3").unwrap();
    Detector::new(&settings).unwrap()
}

fn decode(encoded: &[u8]) -> opencv::core::Mat {
    opencv::imgcodecs::imdecode(
        &opencv::core::Vector::<u8>::from_slice(encoded),
        opencv::imgcodecs::IMREAD_GRAYSCALE,
    )
    .unwrap()
}

fn robot(found: &[Found]) -> Vec<&Found> {
    let mut r: Vec<&Found> = found.iter().filter(|f| ROBOT.contains(&f.id)).collect();
    r.sort_by_key(|f| f.id);
    r
}

/// The detect stage's tracked mode as `pipeline.toml` configures it.
fn tracked() -> Detection {
    let params: DetectParams = toml::from_str(
        "robot_marker_ids = [0, 1, 2, 3]\nmode = \"tracked\"\n[aruco]\ndictionary = \"DICT_4X4_50\"\ncorner_refinement = \"edges\"\ncorner_refinement_win_size = 3",
    )
    .unwrap();
    Detection::new(&params, None).unwrap()
}

/// What tracked mode did over a session.
#[derive(Debug, Default)]
struct Tally {
    /// Frames with no full scan.
    without_full_scan: u32,
    /// Markers followed by their edges, and markers found by a region search.
    followed: u32,
    region_found: u32,
    /// Markers that moved less than a pixel since the last frame, and those of them a region
    /// search found (following missed them).
    still: u32,
    still_not_followed: u32,
    /// The worst corner difference from full-frame detection, px.
    worst_px: f64,
}

/// Runs both modes over every frame; returns what tracked mode did and, per frame, the robot
/// ids it found.
fn compare(cached: &CachedSession) -> (Tally, Vec<Vec<u32>>) {
    let (mut full, mut detection, mut frame) = (detector(), tracked(), FrameDetection::default());
    let mut tally = Tally::default();
    let mut ids = Vec::new();
    let mut prev: Vec<Found> = Vec::new(); // tracked mode's robot markers in the last frame
    for index in 0..cached.sim.frame_count() {
        let (encoded, _, _) = cached.frame_image(index).unwrap();
        let image = decode(&encoded);
        let reference = full.detect(&image).unwrap();
        detection.detect(&image, &mut frame).unwrap();
        let searched = &frame.searched;
        let (a, b) = (robot(&reference), robot(&frame.found));
        let id_list = |v: &[&Found]| v.iter().map(|f| f.id).collect::<Vec<_>>();
        assert_eq!(id_list(&a), id_list(&b), "frame {index}: full-frame and tracked detection found different robot markers ({searched:?})");
        for (f, t) in a.iter().zip(&b) {
            for k in 0..4 {
                let d = (f.corners_px[k][0] - t.corners_px[k][0])
                    .hypot(f.corners_px[k][1] - t.corners_px[k][1]);
                tally.worst_px = tally.worst_px.max(d);
            }
        }
        if searched.full.is_none() {
            for t in &b {
                let moved = prev.iter().find(|p| p.id == t.id).map(|p| {
                    (0..4)
                        .map(|k| {
                            (p.corners_px[k][0] - t.corners_px[k][0])
                                .hypot(p.corners_px[k][1] - t.corners_px[k][1])
                        })
                        .fold(0.0, f64::max)
                });
                if moved.is_some_and(|m| m < 1.0) {
                    tally.still += 1;
                    tally.still_not_followed += u32::from(!searched.followed.contains(&t.id));
                }
            }
            tally.without_full_scan += 1;
            tally.followed += searched.followed.len() as u32;
            tally.region_found += (b.len() - searched.followed.len()) as u32;
        }
        ids.push(id_list(&b));
        prev = b.iter().map(|f| (*f).clone()).collect();
    }
    (tally, ids)
}

#[test]
fn tracked_mode_finds_what_full_frame_detection_finds_on_the_default_session() {
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/paper.toml");
    let cached = CachedSession::new(Simulator::load(&scenario).unwrap());
    let (tally, _) = compare(&cached);
    let frames = cached.sim.frame_count();
    eprintln!("tracked on {frames} frames: {tally:?}");
    assert!(
        tally.worst_px <= 0.02,
        "corners {} px from full-frame detection",
        tally.worst_px
    );
    // It does track: most frames need no full scan, and a marker that stood still is followed
    // by its edges (this session's frames are 0.5 s apart: a moving leg's marker is 8-75 px
    // from where it was, and is found by a region search).
    assert!(
        tally.without_full_scan * 2 > frames,
        "only {} of {frames} frames tracked",
        tally.without_full_scan
    );
    assert!(
        tally.still > 0 && tally.still_not_followed == 0,
        "{tally:?}"
    );
}

#[test]
fn a_marker_is_found_again_on_the_frame_it_leaves_the_cable() {
    // The localization tests' cable session: a hose over all four markers in cycle 2.
    let text = "name = \"loc-cable\"\n[[path]]\ncols = 4\ncycles = 3\n[[faults]]\nkind = \"cable\"\nclaws = [1, 2, 3, 4]\ncycles = [2]\n";
    let cached = CachedSession::new(Simulator::new(text, "loc-cable").unwrap());
    let (tally, ids) = compare(&cached);
    assert!(tally.worst_px <= 0.02, "{tally:?}");
    let mut hidden_then_seen = 0;
    for index in 0..cached.sim.frame_count() {
        let truth = cached.sim.truth(index).unwrap();
        for m in truth.markers.iter().filter(|m| ROBOT.contains(&m.id)) {
            if m.visible && m.visible_fraction >= 0.999 {
                assert!(
                    ids[index as usize].contains(&m.id),
                    "frame {index}: visible marker {} not found",
                    m.id
                );
                let before = index.checked_sub(1).map(|p| cached.sim.truth(p).unwrap());
                if before.is_some_and(|b| b.markers.iter().any(|o| o.id == m.id && !o.visible)) {
                    hidden_then_seen += 1;
                }
            }
        }
    }
    assert!(
        hidden_then_seen >= 1,
        "the session has no marker coming out from behind the cable"
    );
}

/// The frame path of tracked mode allocates nothing: a frame whose markers are all followed by
/// their edges (the session's two install frames show the robot standing) makes no heap
/// allocation and calls no OpenCV search.
#[test]
fn following_markers_allocates_nothing() {
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/paper.toml");
    let cached = CachedSession::new(Simulator::load(&scenario).unwrap());
    let (first, second) = (
        decode(&cached.frame_image(0).unwrap().0),
        decode(&cached.frame_image(1).unwrap().0),
    );
    let (mut detection, mut frame) = (tracked(), FrameDetection::default());
    detection.detect(&first, &mut frame).unwrap();
    detection.detect(&second, &mut frame).unwrap(); // the buffers reach their size
    let before = ALLOCATIONS.with(|a| a.get());
    detection.detect(&second, &mut frame).unwrap();
    let allocations = ALLOCATIONS.with(|a| a.get()) - before;
    assert_eq!(frame.searched.followed.len(), 4, "{:?}", frame.searched);
    assert!(frame.searched.regions.is_empty() && frame.searched.full.is_none());
    assert_eq!(allocations, 0, "heap allocations in one tracked frame");
}
