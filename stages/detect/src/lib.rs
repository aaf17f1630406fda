//! Detect stage: ArUco markers in each frame, read in place from shared memory. Robot markers
//! (the configured ids) are published; other ids of the dictionary are logged and kept apart.

pub mod detector;
pub mod tracker;

use anyhow::{anyhow, Result};
use detector::{Detector, DetectorSettings, Found};
use opencv::core::Mat;
use opencv::prelude::*;
use serde::Deserialize;
use sgloc_msgs::{CameraExtrinsics, ExtrinsicsReason, MarkerDetection, MarkerDetections, PixelFormat, MAX_MARKERS};
use tracker::{FullReason, Plan, Region, Tracker, TrackingSettings};
use sgloc_runtime::{Context, PipelineConfig, PortSpec, Received, Stage};
use std::time::Instant;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectParams {
    /// Marker ids on the robot (one per claw); other ids are foreign.
    pub robot_marker_ids: Vec<u32>,
    pub aruco: DetectorSettings,
    /// Threads OpenCV may use in this process (0: one per core, OpenCV's default).
    #[serde(default)]
    pub opencv_threads: u32,
    /// `tracked` (default): search around each robot marker's last corners, the full frame when
    /// needed (see `tracker`); `full`: every frame whole.
    #[serde(default)]
    pub mode: DetectMode,
    #[serde(default)]
    pub tracking: TrackingSettings,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum DetectMode {
    Full,
    #[default]
    Tracked,
}

/// What one frame's search covered.
#[derive(Debug, Clone, PartialEq)]
pub struct Searched {
    /// Why the whole frame was scanned (`None`: the regions were enough).
    pub full: Option<FullReason>,
    /// The regions searched first (empty when the plan was a full scan).
    pub regions: Vec<Region>,
}

/// One frame's detection in the configured mode: the markers found and what was searched.
pub fn detect_frame(detector: &mut Detector, tracker: Option<&mut Tracker>, image: &Mat, robot_ids: &[u32]) -> Result<(Vec<Found>, Searched)> {
    let Some(tracker) = tracker else {
        return Ok((detector.detect(image)?, Searched { full: Some(FullReason::Mode), regions: Vec::new() }));
    };
    let (found, searched) = match tracker.plan(image.cols(), image.rows()) {
        Plan::Full(reason) => (detector.detect(image)?, Searched { full: Some(reason), regions: Vec::new() }),
        Plan::Regions(regions) => {
            let window = tracker.settings().region_threshold_window_px;
            let mut found = detector.detect_regions(image, &regions, window)?;
            let complete = |found: &[Found]| tracker.regions_complete(&found.iter().map(|f| f.id).collect::<Vec<_>>());
            if !complete(&found) && window > 0 {
                // One threshold window lost a marker (a smaller one, other lighting): the
                // regions again with every window before the whole frame.
                found = detector.detect_regions(image, &regions, 0)?;
            }
            if complete(&found) {
                (found, Searched { full: None, regions })
            } else {
                // A marker left its region (or went behind something): look everywhere now.
                (detector.detect(image)?, Searched { full: Some(FullReason::RegionMiss), regions })
            }
        }
    };
    let robot: Vec<(u32, [[f64; 2]; 4])> =
        found.iter().filter(|f| robot_ids.contains(&f.id)).map(|f| (f.id, f.corners_px)).collect();
    tracker.observe(&robot, searched.full.is_some());
    Ok((found, searched))
}

/// Splits detections into robot markers and foreign ones.
pub fn partition(found: Vec<Found>, robot_ids: &[u32]) -> (Vec<Found>, Vec<Found>) {
    found.into_iter().partition(|f| robot_ids.contains(&f.id))
}

/// Builds the outgoing message for one frame (at most `MAX_MARKERS` robot markers).
pub fn to_message(robot: &[Found], foreign: usize, sequence: u64, capture_time_ns: u64, camera_id: u32, duration_ns: u64) -> MarkerDetections {
    let mut msg = MarkerDetections {
        sequence,
        capture_time_ns,
        camera_id,
        detect_duration_ns: duration_ns,
        foreign_marker_count: foreign as u32,
        ..Default::default()
    };
    for (slot, f) in msg.markers.iter_mut().zip(robot) {
        *slot = MarkerDetection { marker_id: f.id, reserved: 0, corners_px: f.corners_px };
    }
    msg.marker_count = robot.len().min(MAX_MARKERS) as u32;
    msg
}

/// Full-frame scans on a worker thread, over a copy of the frame (tracked mode's periodic scan,
/// which only looks for markers entering the view and so need not hold the frame's results).
pub struct BackgroundScan {
    to_worker: Option<std::sync::mpsc::SyncSender<(u64, Mat)>>,
    from_worker: std::sync::mpsc::Receiver<ScanResult>,
    worker: Option<std::thread::JoinHandle<()>>,
    busy: bool,
    /// The frame copy's buffer, back from the worker for the next scan (no per-scan allocation).
    spare: Mat,
}

pub struct ScanResult {
    pub sequence: u64,
    pub found: Result<Vec<Found>, String>,
    pub duration_ns: u64,
    buffer: Mat,
}

impl BackgroundScan {
    pub fn start(settings: &DetectorSettings) -> Result<Self> {
        let (to_worker, jobs) = std::sync::mpsc::sync_channel::<(u64, Mat)>(1);
        let (results, from_worker) = std::sync::mpsc::channel();
        let mut detector = Detector::new(settings)?;
        let worker = std::thread::Builder::new().name("full-scan".into()).spawn(move || {
            // Below the stage's own thread and the light stages: the scan takes what the frame
            // path leaves. (Linux: nice is per thread.) Failing to lower it is harmless.
            unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 10) };
            for (sequence, frame) in jobs {
                let started = Instant::now();
                let found = detector.detect(&frame).map_err(|e| format!("{e:#}"));
                let duration_ns = started.elapsed().as_nanos() as u64;
                if results.send(ScanResult { sequence, found, duration_ns, buffer: frame }).is_err() {
                    break;
                }
            }
        })?;
        Ok(Self { to_worker: Some(to_worker), from_worker, worker: Some(worker), busy: false, spare: Mat::default() })
    }

    /// Starts a scan of `image` unless one is running; true if it started.
    pub fn offer(&mut self, sequence: u64, image: &Mat) -> Result<bool> {
        if self.busy {
            return Ok(false);
        }
        let mut buffer = std::mem::take(&mut self.spare);
        image.copy_to(&mut buffer)?;
        let sender = self.to_worker.as_ref().ok_or_else(|| anyhow!("the scan worker is stopped"))?;
        sender.send((sequence, buffer)).map_err(|_| anyhow!("the full-scan worker stopped"))?;
        self.busy = true;
        Ok(true)
    }

    /// The finished scan, if one finished.
    pub fn poll(&mut self) -> Option<ScanResult> {
        let mut result = self.from_worker.try_recv().ok()?;
        self.busy = false;
        self.spare = std::mem::take(&mut result.buffer);
        Some(result)
    }
}

impl Drop for BackgroundScan {
    fn drop(&mut self) {
        self.to_worker = None; // ends the worker's loop
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

pub struct Detect {
    params: DetectParams,
    detector: Detector,
    tracker: Option<Tracker>,
    background: Option<BackgroundScan>,
}

const IN_FRAMES: usize = 0;
const IN_EXTRINSICS: usize = 1;

impl Stage for Detect {
    type Params = DetectParams;
    // `extrinsics` (optional): a camera move the extrinsics stage saw makes the next frame a
    // full scan.
    const INPUTS: &'static [PortSpec] =
        &[PortSpec::frames("frames"), PortSpec::message::<CameraExtrinsics>("extrinsics").optional().side()];
    const OUTPUTS: &'static [PortSpec] = &[PortSpec::message::<MarkerDetections>("detections")];

    fn validate(p: &DetectParams, _config: &PipelineConfig) -> Result<(), (String, String)> {
        if p.robot_marker_ids.is_empty() {
            return Err(("robot_marker_ids".into(), "list the robot's marker ids".into()));
        }
        if p.robot_marker_ids.len() > MAX_MARKERS {
            return Err(("robot_marker_ids".into(), format!("at most {MAX_MARKERS} ids")));
        }
        let size = p.aruco.dictionary.size();
        if let Some(id) = p.robot_marker_ids.iter().find(|&&id| id >= size) {
            return Err((
                "robot_marker_ids".into(),
                format!("id {id} is not in {:?} (ids 0..{size})", p.aruco.dictionary),
            ));
        }
        p.tracking.validate()?;
        if p.opencv_threads > 64 {
            return Err(("opencv_threads".into(), "0 (one per core) to 64".into()));
        }
        let w = p.aruco.corner_refinement_win_size;
        if !(1..=50).contains(&w) {
            return Err(("aruco.corner_refinement_win_size".into(), "must be 1..=50".into()));
        }
        Ok(())
    }

    fn new(params: DetectParams, ctx: &mut Context) -> Result<Self> {
        if params.opencv_threads > 0 {
            opencv::core::set_num_threads(params.opencv_threads as i32)?;
        }
        let detector = Detector::new(&params.aruco)?;
        let tracker = (params.mode == DetectMode::Tracked)
            .then(|| Tracker::new(params.tracking.clone(), params.robot_marker_ids.clone()));
        ctx.info(&format!(
            "mode {:?} ({:?}), dictionary {:?}, refinement {:?}, aruco3 {}, robot ids {:?}, OpenCV threads {}",
            params.mode,
            params.tracking,
            params.aruco.dictionary,
            params.aruco.corner_refinement,
            params.aruco.aruco3,
            params.robot_marker_ids,
            opencv::core::get_num_threads()?
        ));
        let background = match &tracker {
            Some(_) if params.tracking.background_scan => Some(BackgroundScan::start(&params.aruco)?),
            _ => None,
        };
        Ok(Self { params, detector, tracker, background })
    }

    fn on_input(&mut self, ctx: &mut Context, input: usize, sample: Received<'_>) -> Result<()> {
        if input == IN_EXTRINSICS {
            let e = sample.message::<CameraExtrinsics>()?;
            if ExtrinsicsReason::from_u32(e.reason) == Some(ExtrinsicsReason::CameraMoved) {
                if let Some(t) = &mut self.tracker {
                    t.camera_moved();
                    ctx.info(&format!("the camera moved (frame {}): the next frame is scanned whole", e.sequence));
                }
            }
            return Ok(());
        }
        if input != IN_FRAMES {
            return Err(anyhow!("no input {input}"));
        }
        let (header, pixels) = sample.frame()?;
        let typ = match PixelFormat::from_u32(header.pixel_format) {
            Some(PixelFormat::Gray8) => opencv::core::CV_8UC1,
            Some(PixelFormat::Bgr8) => opencv::core::CV_8UC3,
            None => return Err(anyhow!("unknown pixel format {}", header.pixel_format)),
        };
        // A read-only Mat header over the sample in shared memory: no copy.
        let image = unsafe {
            Mat::new_rows_cols_with_data_unsafe(
                header.height_px as i32,
                header.width_px as i32,
                typ,
                pixels.as_ptr() as *mut _,
                header.stride_bytes as usize,
            )?
        };
        self.take_background_scan(ctx)?;
        let started = Instant::now();
        let (found, searched) =
            detect_frame(&mut self.detector, self.tracker.as_mut(), &image, &self.params.robot_marker_ids)?;
        let duration_ns = started.elapsed().as_nanos() as u64;
        if let (Some(tracker), Some(background)) = (self.tracker.as_mut(), self.background.as_mut()) {
            if searched.full.is_none() && tracker.periodic_due() && background.offer(header.sequence, &image)? {
                tracker.background_scan_started();
            }
        }
        let (robot, foreign) = partition(found, &self.params.robot_marker_ids);
        let msg = to_message(&robot, foreign.len(), header.sequence, header.capture_time_ns, header.camera_id, duration_ns);
        ctx.send(0, &msg)?;
        log_frame(ctx, &robot, &foreign, duration_ns, self.detector.rejected_count())?;
        if self.tracker.is_some() {
            log_search(ctx, &searched, f64::from(header.width_px) * f64::from(header.height_px))?;
        }
        Ok(())
    }
}

fn outline(f: &Found) -> Vec<[f32; 2]> {
    let c = f.corners_px;
    [c[0], c[1], c[2], c[3], c[0]].iter().map(|p| [p[0] as f32, p[1] as f32]).collect()
}

fn log_frame(ctx: &Context, robot: &[Found], foreign: &[Found], duration_ns: u64, rejected: usize) -> Result<()> {
    let rec = &ctx.rec;
    // All robot corners in one entity per frame, class id = marker id, so nothing stale lingers.
    let corners: Vec<[f32; 2]> = robot.iter().flat_map(|f| f.corners_px.map(|p| [p[0] as f32, p[1] as f32])).collect();
    let ids: Vec<u16> = robot.iter().flat_map(|f| [f.id as u16; 4]).collect();
    rec.log("camera/image/marker_corners", &rerun::Points2D::new(corners).with_class_ids(ids).with_radii([2.0]))?;
    rec.log(
        "camera/image/markers",
        &rerun::LineStrips2D::new(robot.iter().map(outline))
            .with_labels(robot.iter().map(|f| format!("id {}", f.id)))
            .with_colors([rerun::Color::from_rgb(0, 220, 0)]),
    )?;
    rec.log(
        "camera/image/foreign_markers",
        &rerun::LineStrips2D::new(foreign.iter().map(outline))
            .with_labels(foreign.iter().map(|f| format!("foreign id {}", f.id)))
            .with_colors([rerun::Color::from_rgb(160, 160, 160)]),
    )?;
    rec.log("detect/time_ms", &rerun::Scalars::single(duration_ns as f64 / 1e6))?;
    rec.log("detect/robot_markers", &rerun::Scalars::single(robot.len() as f64))?;
    rec.log("detect/rejected_candidates", &rerun::Scalars::single(rejected as f64))?;
    if !foreign.is_empty() {
        let ids: Vec<u32> = foreign.iter().map(|f| f.id).collect();
        rec.log("detect/foreign", &rerun::TextLog::new(format!("foreign marker ids {ids:?}")).with_level(rerun::TextLogLevel::DEBUG))?;
    }
    Ok(())
}

impl Detect {
    /// A finished background scan: its robot markers join the tracker; it is logged.
    fn take_background_scan(&mut self, ctx: &Context) -> Result<()> {
        let Some(result) = self.background.as_mut().and_then(BackgroundScan::poll) else { return Ok(()) };
        let found = match result.found {
            Ok(found) => found,
            Err(e) => {
                ctx.warn(&format!("background full-frame scan of frame {} failed: {e}", result.sequence));
                return Ok(());
            }
        };
        let (robot, foreign) = partition(found, &self.params.robot_marker_ids);
        if let Some(t) = &mut self.tracker {
            t.merge_background(&robot.iter().map(|f| (f.id, f.corners_px)).collect::<Vec<_>>());
        }
        ctx.rec.log("detect/background_scan_ms", &rerun::Scalars::single(result.duration_ns as f64 / 1e6))?;
        if !foreign.is_empty() {
            let ids: Vec<u32> = foreign.iter().map(|f| f.id).collect();
            let text = format!("background scan of frame {}: foreign marker ids {ids:?}", result.sequence);
            ctx.rec.log("detect/foreign", &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::DEBUG))?;
        }
        Ok(())
    }
}

/// Which search ran this frame, the regions searched, and the share of the frame they cover.
fn log_search(ctx: &Context, searched: &Searched, frame_px: f64) -> Result<()> {
    let rec = &ctx.rec;
    let regions = &searched.regions;
    rec.log(
        "camera/image/search_regions",
        &rerun::Boxes2D::from_mins_and_sizes(
            regions.iter().map(|r| [r.x as f32, r.y as f32]),
            regions.iter().map(|r| [r.width as f32, r.height as f32]),
        )
        .with_colors([rerun::Color::from_rgb(0, 160, 255)]),
    )?;
    let region_px: f64 = regions.iter().map(|r| r.area() as f64).sum();
    let searched_px = if searched.full.is_some() { frame_px } else { region_px };
    rec.log("detect/searched_fraction", &rerun::Scalars::single(searched_px / frame_px.max(1.0)))?;
    rec.log("detect/full_scan", &rerun::Scalars::single(f64::from(u8::from(searched.full.is_some()))))?;
    if let Some(reason) = searched.full {
        let text = format!("full-frame scan: {}", reason.name());
        rec.log("detect/search", &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::DEBUG))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partition_keeps_foreign_apart() {
        let f = |id| Found { id, corners_px: [[0.0; 2]; 4] };
        let (robot, foreign) = partition(vec![f(1), f(7), f(2)], &[1, 2]);
        assert_eq!(robot.iter().map(|f| f.id).collect::<Vec<_>>(), vec![1, 2]);
        assert_eq!(foreign.len(), 1);
        let msg = to_message(&robot, foreign.len(), 5, 9, 0, 1);
        assert_eq!(msg.markers().len(), 2);
        assert_eq!(msg.foreign_marker_count, 1);
        assert_eq!(msg.sequence, 5);
    }
}
