//! Datasets (a contract other tools read; see docs/design.md, "The dataset") and the render cache.
//!
//! A dataset directory holds `frames/NNNNNN.png` (8-bit grey, lossless), `truth.jsonl` (one
//! `TruthRecord` per frame), `events.jsonl` (the gait events), `camera_true.yml` (the true
//! intrinsics, OpenCV FileStorage), `calibration/NN.png` (chessboard views, 9x6 inner corners,
//! 25 mm squares), `scenario.toml` and `preview.jpg` (one frame, downscaled).
//!
//! The cache keeps rendered frames by scenario (`Simulator::cache_key`) under
//! `$SGLOC_CACHE_DIR` (default `$XDG_CACHE_HOME/sgloc` or `~/.cache/sgloc`), so a session is
//! rendered once per machine and every later run or test reads it back. It keeps them as
//! binary PGM (`encode_pgm`): the sensor noise leaves a lossless coder little to find, so a PNG
//! halved the bytes but its coding cost as much as the render, and its decoding the capture a
//! core's share.

use crate::render::Frame;
use crate::truth::TruthRecord;
use crate::Simulator;
use anyhow::{anyhow, Context as _, Result};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Where rendered sessions are cached.
pub fn cache_root() -> PathBuf {
    if let Some(dir) = std::env::var_os("SGLOC_CACHE_DIR") {
        return PathBuf::from(dir);
    }
    if let Some(dir) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(dir).join("sgloc");
    }
    match std::env::var_os("HOME") {
        Some(home) => PathBuf::from(home).join(".cache/sgloc"),
        None => std::env::temp_dir().join("sgloc-cache"),
    }
}

/// A dataset's frame file.
pub fn frame_name(index: u32) -> String {
    format!("{index:06}.png")
}

/// The render cache's frame file.
fn cached_frame_name(index: u32) -> String {
    format!("{index:06}.pgm")
}

/// Writes `bytes` to `path` so that a reader never sees half a file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .ok_or_else(|| anyhow!("{} has no directory", path.display()))?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("file"),
        std::process::id()
    ));
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot move {} into place", path.display()))?;
    Ok(())
}

/// A simulator with its frames cached on disk.
pub struct CachedSession {
    pub sim: Simulator,
    pub dir: PathBuf,
}

impl CachedSession {
    pub fn new(sim: Simulator) -> Self {
        let dir = cache_root().join("sim").join(sim.cache_key());
        Self { sim, dir }
    }

    pub fn frame_path(&self, index: u32) -> PathBuf {
        self.dir.join("frames").join(cached_frame_name(index))
    }

    /// Frame `index` as an encoded image (binary PGM, which OpenCV's `imdecode` reads) and its
    /// truth: from the cache, or rendered and cached. The third value says whether it had to
    /// be rendered.
    pub fn frame_image(&self, index: u32) -> Result<(Vec<u8>, TruthRecord, bool)> {
        let path = self.frame_path(index);
        if let Ok(bytes) = std::fs::read(&path) {
            return Ok((bytes, self.sim.truth(index)?, false));
        }
        let (frame, truth) = self.sim.render(index)?;
        let pgm = crate::encode_pgm(&frame);
        // The cache is an optimisation: a full disk must not stop the session.
        if let Err(e) = write_atomic(&path, &pgm) {
            eprintln!("sgloc-sim: not cached: {e:#}");
        }
        Ok((pgm, truth, true))
    }

    /// Renders every frame the cache lacks, the writing of one frame on a thread of its own
    /// while the next one renders; how many it rendered. `progress(done)` follows each frame.
    pub fn render_missing(&self, progress: &mut dyn FnMut(u32)) -> Result<u32> {
        let missing: Vec<u32> = (0..self.sim.frame_count())
            .filter(|&i| !self.frame_path(i).is_file())
            .collect();
        let (frames, to_write) = std::sync::mpsc::sync_channel::<(u32, Frame)>(1);
        std::thread::scope(|scope| {
            let writer = scope.spawn(move || -> Result<()> {
                for (index, frame) in to_write {
                    // The cache is an optimisation: a full disk must not stop the session.
                    if let Err(e) =
                        write_atomic(&self.frame_path(index), &crate::encode_pgm(&frame))
                    {
                        eprintln!("sgloc-sim: not cached: {e:#}");
                    }
                }
                Ok(())
            });
            let rendered = missing.iter().enumerate().try_for_each(|(done, &index)| {
                let (frame, _) = self
                    .sim
                    .render(index)
                    .with_context(|| format!("simulated frame {index}"))?;
                // A writer that stopped says why below.
                if frames.send((index, frame)).is_ok() {
                    progress(done as u32 + 1);
                }
                anyhow::Ok(())
            });
            drop(frames);
            let written = writer
                .join()
                .map_err(|_| anyhow!("the frame writer panicked"))?;
            rendered.and(written)
        })?;
        Ok(missing.len() as u32)
    }

    /// A rendered calibration view (binary PGM), cached like the frames.
    pub fn calibration_image(&self, k: u32) -> Result<Vec<u8>> {
        let path = self
            .dir
            .join(format!("calibration-v{}", crate::CALIBRATION_VERSION))
            .join(format!("{k:02}.pgm"));
        if let Ok(bytes) = std::fs::read(&path) {
            return Ok(bytes);
        }
        let pgm = crate::encode_pgm(&self.sim.calibration_view(k)?);
        if let Err(e) = write_atomic(&path, &pgm) {
            eprintln!("sgloc-sim: not cached: {e:#}");
        }
        Ok(pgm)
    }
}

#[derive(Serialize)]
struct EventRecord {
    frame: u32,
    kind: &'static str,
    cycle: u32,
    claw: u32,
    step_mm: [f64; 2],
}

/// What `write_dataset` wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSummary {
    pub frames: u32,
    pub rendered: u32,
    pub calibration_views: u32,
    pub bytes: u64,
}

/// Writes the session as a dataset into `out`, reusing and filling the cache.
/// `progress(done, total)` is called after every image.
pub fn write_dataset(
    cached: &CachedSession,
    out: &Path,
    progress: &mut dyn FnMut(u32, u32),
) -> Result<DatasetSummary> {
    let sim = &cached.sim;
    std::fs::create_dir_all(out.join("frames"))
        .with_context(|| format!("cannot create {}", out.display()))?;
    let views = sim.scenario().calibration.views;
    let total = sim.frame_count() + views;
    let mut bytes = 0u64;
    let mut rendered = cached.render_missing(&mut |done| progress(done, total))?;
    let mut truth = std::io::BufWriter::new(
        std::fs::File::create(out.join("truth.jsonl"))
            .with_context(|| format!("cannot write {}/truth.jsonl", out.display()))?,
    );
    // The dataset's frames are PNG (the cache's PGM coded again, on every core).
    let to_png = |path: &Path, pgm: &[u8]| -> Result<u64> {
        let png = crate::encode_png(
            &crate::decode_pgm(pgm)
                .with_context(|| format!("the cached image for {}", path.display()))?,
        )?;
        write_atomic(path, &png)?;
        Ok(png.len() as u64)
    };
    use rayon::prelude::*;
    // A few frames at a time across the cores, the progress told between them.
    let indices: Vec<u32> = (0..sim.frame_count()).collect();
    for chunk in indices.chunks(8) {
        let frames: Vec<(TruthRecord, bool, u64)> = chunk
            .par_iter()
            .map(|&index| {
                let (pgm, record, fresh) = cached.frame_image(index)?;
                Ok((
                    record,
                    fresh,
                    to_png(&out.join("frames").join(frame_name(index)), &pgm)?,
                ))
            })
            .collect::<Result<_>>()?;
        for (record, fresh, size) in &frames {
            rendered += u32::from(*fresh);
            bytes += size;
            serde_json::to_writer(&mut truth, record)?;
            truth.write_all(b"\n")?;
        }
        progress(chunk[chunk.len() - 1] + 1, total);
    }
    truth.flush()?;
    for k in 0..views {
        bytes += to_png(
            &out.join("calibration").join(format!("{k:02}.png")),
            &cached.calibration_image(k)?,
        )?;
        progress(sim.frame_count() + k + 1, total);
    }
    write_events(sim, out)?;
    let camera = &sim.session.world.camera.model;
    write_atomic(
        &out.join("camera_true.yml"),
        camera
            .to_opencv_yaml(&[(
                "sgloc_note",
                "\"the simulator's true camera: for scoring only\"".into(),
            )])
            .as_bytes(),
    )?;
    write_atomic(&out.join("scenario.toml"), sim.scenario_text.as_bytes())?;
    write_atomic(&out.join("preview.jpg"), &preview(cached)?)?;
    Ok(DatasetSummary {
        frames: sim.frame_count(),
        rendered,
        calibration_views: views,
        bytes,
    })
}

fn write_events(sim: &crate::Simulator, out: &Path) -> Result<()> {
    let mut events = String::new();
    for e in &sim.session.events {
        let kind = match e.kind {
            sgloc_msgs::GaitEventKind::CycleStarted => "cycle_started",
            sgloc_msgs::GaitEventKind::LegReleased => "leg_released",
            sgloc_msgs::GaitEventKind::LegAnchored => "leg_anchored",
            sgloc_msgs::GaitEventKind::CycleComplete => "cycle_complete",
        };
        events += &serde_json::to_string(&EventRecord {
            frame: e.frame,
            kind,
            cycle: e.cycle,
            claw: e.claw,
            step_mm: e.step_mm,
        })?;
        events.push('\n');
    }
    write_atomic(&out.join("events.jsonl"), events.as_bytes())
}

/// The session's truth without its images: `truth.jsonl`, `events.jsonl` and `scenario.toml`
/// of the dataset, planned in a moment (what a stand-in controller in another language plays).
pub fn write_truth(sim: &crate::Simulator, out: &Path) -> Result<u32> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut truth = Vec::new();
    for index in 0..sim.frame_count() {
        serde_json::to_writer(&mut truth, &sim.truth(index)?)?;
        truth.push(b'\n');
    }
    write_atomic(&out.join("truth.jsonl"), &truth)?;
    write_events(sim, out)?;
    write_atomic(&out.join("scenario.toml"), sim.scenario_text.as_bytes())?;
    Ok(sim.frame_count())
}

/// A frame with a leg in the air (the first swing, or the last frame), downscaled to 1280 px
/// wide, as JPEG: a look at the session without opening 2560x1440 PNGs.
pub fn preview(cached: &CachedSession) -> Result<Vec<u8>> {
    use opencv::prelude::*;
    let frames = &cached.sim.session.frames;
    let index = frames
        .iter()
        .find(|f| f.phase == sgloc_msgs::CrawlPhase::LegSwing)
        .map_or(frames.len() as u32 - 1, |f| f.index);
    let (pgm, _, _) = cached.frame_image(index)?;
    let image = opencv::imgcodecs::imdecode(
        &opencv::core::Vector::<u8>::from_slice(&pgm),
        opencv::imgcodecs::IMREAD_GRAYSCALE,
    )?;
    let scale = 1280.0 / image.cols().max(1) as f64;
    let mut small = opencv::core::Mat::default();
    opencv::imgproc::resize(
        &image,
        &mut small,
        opencv::core::Size::default(),
        scale,
        scale,
        opencv::imgproc::INTER_AREA,
    )?;
    let mut jpeg = opencv::core::Vector::<u8>::new();
    opencv::imgcodecs::imencode(
        ".jpg",
        &small,
        &mut jpeg,
        &opencv::core::Vector::from_slice(&[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, 88]),
    )?;
    Ok(jpeg.to_vec())
}

/// Reads a dataset's `truth.jsonl`; errors name the line.
pub fn read_truth(dir: &Path) -> Result<Vec<TruthRecord>> {
    let path = dir.join("truth.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| anyhow!("{}: line {}: {e}", path.display(), i + 1))
        })
        .collect()
}

/// Frame `f` of the dataset as a grey image (for tools and tests).
pub fn read_frame(dir: &Path, index: u32) -> Result<Frame> {
    let path = dir.join("frames").join(frame_name(index));
    let mat = opencv::imgcodecs::imread(
        path.to_string_lossy().as_ref(),
        opencv::imgcodecs::IMREAD_GRAYSCALE,
    )?;
    use opencv::prelude::*;
    if mat.empty() {
        return Err(anyhow!("{} is not a readable image", path.display()));
    }
    Ok(Frame {
        width: mat.cols() as usize,
        height: mat.rows() as usize,
        pixels: mat.data_bytes()?.to_vec(),
    })
}
