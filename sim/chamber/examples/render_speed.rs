//! How long a session's frames take to render over static views against traced whole, and how
//! far apart the two are: `cargo run --release -p sgloc-sim --example render_speed -- [SCENARIO]
//! [FRAMES]` (default `scenarios/paper.toml`, its first 24 frames). Nothing is cached; frames
//! the render cache already holds (an earlier build's, `RENDER_VERSION` unchanged) are compared
//! with these too.

use opencv::prelude::*;
use sgloc_sim::Simulator;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let scenario = args.next().unwrap_or_else(|| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/paper.toml").into()
    });
    let frames: u32 = args.next().map(|n| n.parse()).transpose()?.unwrap_or(24);
    let sim = Simulator::load(std::path::Path::new(&scenario))?;
    let frames = frames.min(sim.frame_count());
    // The ray grid is built at the first render; keep it out of both timings.
    let _ = sim.render_whole(0)?;
    let (mut over_s, mut whole_s) = (Vec::new(), Vec::new());
    let mut diffs: Vec<u8> = Vec::new();
    let mut identical = 0;
    let cached =
        sgloc_sim::dataset::CachedSession::new(Simulator::load(std::path::Path::new(&scenario))?);
    let (mut compared, mut same_as_cached) = (0, 0);
    for index in 0..frames {
        let started = Instant::now();
        let (over, _) = sim.render(index)?;
        over_s.push(started.elapsed().as_secs_f64());
        let started = Instant::now();
        let whole = sim.render_whole(index)?;
        whole_s.push(started.elapsed().as_secs_f64());
        let before = diffs.len();
        diffs.extend(
            over.pixels
                .iter()
                .zip(&whole.pixels)
                .map(|(a, b)| a.abs_diff(*b)),
        );
        identical += u32::from(diffs[before..].iter().all(|&d| d == 0));
        if let Ok(encoded) = std::fs::read(cached.frame_path(index)) {
            let image = opencv::imgcodecs::imdecode(
                &opencv::core::Vector::<u8>::from_slice(&encoded),
                opencv::imgcodecs::IMREAD_GRAYSCALE,
            )?;
            compared += 1;
            same_as_cached += u32::from(image.data_bytes()? == over.pixels.as_slice());
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let total = diffs.len() as f64;
    let mean_diff = diffs.iter().map(|&d| f64::from(d)).sum::<f64>() / total;
    let differing = diffs.iter().filter(|&&d| d > 0).count() as f64 / total;
    diffs.sort_unstable();
    let at = |q: f64| diffs[((q * total) as usize).min(diffs.len() - 1)];
    println!(
        "{} ({}x{}), {frames} frames: {:.3} s a frame over static views, {:.3} s traced whole ({:.1}x); \
         {identical} frames identical; pixels differing {:.2} %, mean {:.3} DN, p99 {} DN, p99.9 {} DN, max {} DN",
        sim.scenario().name,
        sim.scenario().camera.width_px,
        sim.scenario().camera.height_px,
        mean(&over_s),
        mean(&whole_s),
        mean(&whole_s) / mean(&over_s),
        differing * 100.0,
        mean_diff,
        at(0.99),
        at(0.999),
        diffs.last().copied().unwrap_or(0)
    );
    if compared > 0 {
        println!(
            "{same_as_cached} of {compared} frames the same as in the render cache ({})",
            cached.dir.display()
        );
    }
    Ok(())
}
