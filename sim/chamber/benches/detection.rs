//! Detection timings on rendered 2560x1440 frames of the default session (`scenarios/paper.toml`,
//! from the render cache): the full frame as the paper searches it, tracked mode's reduced full
//! scan, its regions (the padded boxes around the four markers' corners) and its following of
//! the four markers by their edges.
//! Run: `cargo bench -p sgloc-sim --bench detection`.

use opencv::core::Mat;
use opencv::prelude::*;
use sgloc_detect::detector::{Detector, DetectorSettings};
use sgloc_detect::edges::track_edges;
use sgloc_detect::grey::GreyView;
use sgloc_detect::tracker::{Region, Tracker, TrackingSettings};
use sgloc_sim::dataset::CachedSession;
use sgloc_sim::Simulator;
use std::path::Path;
use std::sync::OnceLock;

const ROBOT: [u32; 4] = [0, 1, 2, 3];

fn main() {
    divan::main();
}

/// A few frames of the session across its path, with their tracked regions.
fn frames() -> &'static Vec<(Mat, Vec<Region>)> {
    static FRAMES: OnceLock<Vec<(Mat, Vec<Region>)>> = OnceLock::new();
    FRAMES.get_or_init(|| {
        let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/paper.toml");
        let cached = CachedSession::new(Simulator::load(&scenario).expect("scenario"));
        let mut detector = detector("");
        (0..cached.sim.frame_count())
            .step_by(24)
            .map(|i| {
                let (encoded, _, _) = cached.frame_image(i).expect("frame");
                let image = opencv::imgcodecs::imdecode(
                    &opencv::core::Vector::<u8>::from_slice(&encoded),
                    opencv::imgcodecs::IMREAD_GRAYSCALE,
                )
                .expect("decode");
                let found = detector.detect(&image).expect("detect");
                let mut tracker = Tracker::new(TrackingSettings::default(), ROBOT.to_vec());
                let robot: Vec<_> = found
                    .iter()
                    .filter(|f| ROBOT.contains(&f.id))
                    .map(|f| (f.id, f.corners_px))
                    .collect();
                tracker.observe(&robot, true);
                let regions = tracker.regions(image.cols(), image.rows());
                (image, regions)
            })
            .collect()
    })
}

/// `pipeline.toml`'s detector, plus `extra` settings.
fn detector(extra: &str) -> Detector {
    let text = format!("dictionary = \"DICT_4X4_50\"\ncorner_refinement = \"edges\"\ncorner_refinement_win_size = 3\n{extra}");
    let settings: DetectorSettings = toml::from_str(&text).expect("settings");
    Detector::new(&settings).expect("detector")
}

#[divan::bench(sample_count = 10)]
fn full_frame(b: divan::Bencher) {
    let (frames, mut d) = (frames(), detector(""));
    b.bench_local(|| {
        for (image, _) in frames {
            divan::black_box(d.detect(image).unwrap());
        }
    });
}

/// Tracked mode's full scan: candidates on the frame reduced so the smallest marker (0.8 of
/// the 37 px ones here) has 3 px cells, each found again at full resolution in its box.
#[divan::bench(sample_count = 10)]
fn full_frame_reduced(b: divan::Bencher) {
    let (frames, mut d) = (frames(), detector(""));
    let scale = 6.0 * 3.0 / (0.8 * 37.0);
    let mut found = Vec::new();
    b.bench_local(|| {
        for (image, _) in frames {
            found.clear();
            d.detect_reduced(image, scale, true, &mut found).unwrap();
            divan::black_box(&found);
        }
    });
}

/// Tracked mode's usual frame: the four markers followed by their edges from where they were
/// (the frame itself: they stand still), their cells checked against their ids.
#[divan::bench(sample_count = 20)]
fn followed_by_edges(b: divan::Bencher) {
    let frames = frames();
    let d = detector("");
    let patterns = d.patterns(&ROBOT).unwrap();
    let corners: Vec<Vec<(usize, [[f64; 2]; 4])>> = frames
        .iter()
        .map(|(image, _)| {
            let found = detector("").detect(image).unwrap();
            found
                .iter()
                .filter_map(|f| {
                    patterns
                        .iter()
                        .position(|p| p.id == f.id)
                        .map(|k| (k, f.corners_px))
                })
                .collect()
        })
        .collect();
    b.bench_local(|| {
        for ((image, _), markers) in frames.iter().zip(&corners) {
            let view = GreyView::new(image).unwrap();
            for (k, c) in markers {
                divan::black_box(track_edges(&view, c, &patterns[*k], 8.0));
            }
        }
    });
}

#[divan::bench(sample_count = 20)]
fn tracked_regions(b: divan::Bencher) {
    let (frames, mut d) = (frames(), detector(""));
    b.bench_local(|| {
        for (image, regions) in frames {
            divan::black_box(d.detect_regions(image, regions, 0).unwrap());
        }
    });
}

/// The default pipeline's: one threshold window (13 px) in the regions.
#[divan::bench(sample_count = 20)]
fn tracked_regions_one_threshold_window(b: divan::Bencher) {
    let (frames, mut d) = (frames(), detector(""));
    b.bench_local(|| {
        for (image, regions) in frames {
            divan::black_box(d.detect_regions(image, regions, 13).unwrap());
        }
    });
}
