//! Detect stage: ArUco markers in each frame, read in place from shared memory. Robot markers
//! (the configured ids) are published; other ids of the dictionary are logged and kept apart.

pub mod detector;
pub mod edges;
pub mod grey;
pub mod marker_fit;
pub mod pattern;
pub mod tracker;

use anyhow::{anyhow, Result};
use detector::{Detector, DetectorSettings, Found};
use edges::track_edges;
use marker_fit::{PoorFit, Start};
use opencv::core::Mat;
use opencv::prelude::*;
use pattern::MarkerPattern;
use serde::Deserialize;
use sgloc_domain::site::load_camera;
use sgloc_geometry::CameraModel;
use sgloc_msgs::{
    CameraExtrinsics, ExtrinsicsReason, MarkerDetection, MarkerDetections, PixelFormat, MAX_MARKERS,
};
use sgloc_runtime::stage_api::{
    Context, FieldError, Filter, Frame, FramesIn, Input, Output, PipelineConfig, PortSpec,
    Received, Sender, Stage,
};
use std::time::Instant;
use tracker::{FullReason, Plan, Region, Tracker, TrackingSettings};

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
    /// The camera's calibration (OpenCV or ROS YAML), optional: with it, the whole-marker fit
    /// (`aruco.corner_refinement = "marker"`) draws each marker through the lens's distortion,
    /// so a large marker near the frame's edge is fitted as the plane it is.
    #[serde(default)]
    pub camera: Option<String>,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum DetectMode {
    Full,
    #[default]
    Tracked,
}

/// What one frame's search covered.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Searched {
    /// Why the whole frame was scanned (`None`: it was not).
    pub full: Option<FullReason>,
    /// The full scan ran on a reduced image (`tracking.multiscale`).
    pub multiscale: bool,
    /// Markers followed by their edges from the last frame, without a search.
    pub followed: Vec<u32>,
    /// Regions searched as OpenCV searches a frame (around markers not followed).
    pub regions: Vec<Region>,
    /// Wide regions around the last sightings of markers missing after a full scan.
    pub missing_regions: Vec<Region>,
    /// Markers whose start had not moved since their last fit, which stood.
    pub fits_kept: usize,
}

impl Searched {
    /// The measurement name of the frame's search: the whole frame (`detection_full`, whatever
    /// else ran first), regions (`detection_regions`), or markers followed alone.
    pub fn path(&self) -> &'static str {
        if self.full.is_some() {
            "detection_full"
        } else if !self.regions.is_empty() || !self.missing_regions.is_empty() {
            "detection_regions"
        } else {
            "detection_followed"
        }
    }
}

/// One frame's detection: the markers found (OpenCV's order for a search, followed markers
/// first) and what was searched. Reused from frame to frame, so its buffers are too.
#[derive(Debug, Clone, Default)]
pub struct FrameDetection {
    pub found: Vec<Found>,
    pub searched: Searched,
}

impl FrameDetection {
    fn clear(&mut self) {
        self.found.clear();
        self.searched.full = None;
        self.searched.multiscale = false;
        self.searched.followed.clear();
        self.searched.regions.clear();
        self.searched.missing_regions.clear();
        self.searched.fits_kept = 0;
    }
}

/// Detection in the configured mode. `full`: every frame searched whole at full resolution.
/// `tracked`: markers followed by their edges, regions searched around those that were not,
/// and the full frame (reduced) when the tracker asks for it (see `tracker`).
pub struct Detection {
    detector: Detector,
    tracker: Option<Tracker>,
    patterns: Vec<MarkerPattern>,
    robot_ids: Vec<u32>,
    lost: Vec<u32>,
    boxes: Vec<Region>,
}

impl Detection {
    /// `lens`: the camera's calibration, for the whole-marker fit (optional).
    pub fn new(params: &DetectParams, lens: Option<CameraModel>) -> Result<Self> {
        let mut detector = Detector::new(&params.aruco)?;
        detector.set_lens(lens);
        let tracked = params.mode == DetectMode::Tracked;
        let patterns = if tracked && params.tracking.follow_edges && detector.refines_edges() {
            detector.patterns(&params.robot_marker_ids)?
        } else {
            Vec::new()
        };
        let tracker =
            tracked.then(|| Tracker::new(params.tracking.clone(), params.robot_marker_ids.clone()));
        let robot_ids = params.robot_marker_ids.clone();
        Ok(Self {
            detector,
            tracker,
            patterns,
            lost: Vec::with_capacity(robot_ids.len()),
            robot_ids,
            boxes: Vec::new(),
        })
    }

    pub fn tracker_mut(&mut self) -> Option<&mut Tracker> {
        self.tracker.as_mut()
    }

    /// Cells a side of the dictionary's markers, border included.
    pub fn marker_cells(&self) -> u32 {
        self.detector.marker_cells()
    }

    /// Candidates OpenCV rejected in its last search.
    pub fn rejected_count(&self) -> usize {
        self.detector.rejected_count()
    }

    /// Markers dropped for a poor fit since the last call, and why.
    pub fn take_poor_fits(&mut self, into: &mut Vec<(u32, PoorFit)>) {
        self.detector.take_poor_fits(into);
    }

    /// One frame, into `out` (cleared first).
    pub fn detect(&mut self, image: &Mat, out: &mut FrameDetection) -> Result<()> {
        out.clear();
        let Some(tracker) = self.tracker.as_mut() else {
            out.searched.full = Some(FullReason::Mode);
            return self.detector.detect_appending(image, &mut out.found);
        };
        let plan = tracker.plan();
        match plan {
            Plan::Full(reason) => out.searched.full = Some(reason),
            Plan::Track => {
                self.lost.clear();
                if self.patterns.is_empty() {
                    self.lost.extend(tracker.predicted().map(|(id, _, _)| id));
                } else {
                    let max_move = tracker.settings().follow_max_move_px;
                    let fits = self.detector.fits_markers();
                    let lens = self.detector.lens().cloned();
                    let mut cache = std::mem::take(self.detector.fit_cache());
                    let view = self.detector.grey(image)?;
                    for (id, moved, last) in tracker.predicted() {
                        let Some(pattern) = self.patterns.iter().find(|p| p.id == id) else {
                            continue;
                        };
                        // At its speed first; a marker that just stopped is where it was; one
                        // that started or stopped within the frame is where its cells read
                        // best, between the two.
                        let followed = track_edges(&view, &moved, pattern, max_move)
                            .or_else(|| track_edges(&view, &last, pattern, max_move))
                            .or_else(|| {
                                let velocity = [moved[0][0] - last[0][0], moved[0][1] - last[0][1]];
                                let shift = pattern.best_shift(&view, &last, velocity, max_move)?;
                                let shifted = last.map(|c| [c[0] + shift[0], c[1] + shift[1]]);
                                track_edges(&view, &shifted, pattern, max_move)
                            })
                            // The fit as a search's corners get it: a poor one is searched for.
                            .and_then(|edges| {
                                if !fits {
                                    return Some(edges);
                                }
                                cache
                                    .fitted_corners(
                                        id,
                                        &view,
                                        pattern,
                                        &Start::Settled(edges),
                                        &edges,
                                        lens.as_ref(),
                                    )
                                    .ok()
                            });
                        match followed {
                            Some(corners_px) => {
                                out.found.push(Found { id, corners_px });
                                out.searched.followed.push(id);
                            }
                            None => self.lost.push(id),
                        }
                    }
                    *self.detector.fit_cache() = cache;
                }
                if !self.lost.is_empty() {
                    tracker.regions_of(
                        &self.lost,
                        image.cols(),
                        image.rows(),
                        &mut out.searched.regions,
                    );
                    let window = tracker.settings().region_threshold_window_px;
                    let from = out.found.len();
                    self.detector.detect_regions_appending(
                        image,
                        &out.searched.regions,
                        window,
                        &mut out.found,
                    )?;
                    let lost = &self.lost;
                    let complete =
                        |found: &[Found]| lost.iter().all(|id| found.iter().any(|f| f.id == *id));
                    if !complete(&out.found[from..]) && window > 0 {
                        // One threshold window lost a marker (a smaller one, other lighting): the
                        // regions again with every window before the whole frame.
                        out.found.truncate(from);
                        self.detector.detect_regions_appending(
                            image,
                            &out.searched.regions,
                            0,
                            &mut out.found,
                        )?;
                    }
                    if !complete(&out.found[from..]) {
                        // A marker left its region (or went behind something): look everywhere now.
                        out.searched.full = Some(FullReason::RegionMiss);
                    }
                }
                if out.searched.full.is_none() && tracker.missing_search_due() {
                    search_missing_boxes(tracker, &mut self.detector, &mut self.boxes, image, out)?;
                }
            }
        }
        if let Some(reason) = out.searched.full {
            out.found.clear();
            // A reduced image loses markers a full scan finds (small or oblique ones, a partly
            // covered one). A scan for a marker missing is at full resolution; the first scan,
            // the one after a camera move and the one after a region lost its marker run
            // reduced and again at full resolution when an expected marker is not among what
            // they found (a pan moves every marker out of its region at once: at 3840x2160 a
            // full-resolution scan would take 0.4 s and skip the frames that show the move);
            // only the periodic look for markers entering the view stays reduced.
            let reduced = matches!(
                reason,
                FullReason::Periodic
                    | FullReason::First
                    | FullReason::CameraMoved
                    | FullReason::RegionMiss
            );
            let scale = if reduced {
                tracker.scan_scale(self.detector.marker_cells())
            } else {
                1.0
            };
            self.detector
                .detect_reduced(image, scale, true, &mut out.found)?;
            out.searched.multiscale = scale < 1.0;
            // A marker a full-resolution scan already missed (behind a hose) is not what a
            // region miss looks for: a swinging leg's marker is. Its last sighting's wide box
            // is searched at full resolution, as on a tracked frame, and the worker scans the
            // rest: a whole-frame rescan on every swing skipped frames (docs/results.md,
            // "Measurements behind choices in the code").
            let hidden: Vec<u32> =
                if reason == FullReason::RegionMiss && tracker.missing_search_due() {
                    tracker.missing().collect()
                } else {
                    Vec::new()
                };
            let robot_ids = &self.robot_ids;
            let complete = |found: &[Found]| {
                robot_ids
                    .iter()
                    .filter(|id| !hidden.contains(id))
                    .all(|id| found.iter().any(|f| f.id == *id))
            };
            if scale < 1.0 && reason != FullReason::Periodic && !complete(&out.found) {
                out.found.clear();
                self.detector
                    .detect_reduced(image, 1.0, true, &mut out.found)?;
                out.searched.multiscale = false;
            }
            if out.searched.multiscale
                && hidden
                    .iter()
                    .any(|id| !out.found.iter().any(|f| f.id == *id))
            {
                search_missing_boxes(tracker, &mut self.detector, &mut self.boxes, image, out)?;
            }
        }
        out.searched.fits_kept = self.detector.fit_cache().take_kept();
        let (found, robot_ids) = (&out.found, &self.robot_ids);
        tracker.observe_with(
            |id| {
                found
                    .iter()
                    .find(|f| f.id == id && robot_ids.contains(&id))
                    .map(|f| f.corners_px)
            },
            out.searched.full.is_some(),
        );
        Ok(())
    }
}

/// Searches the wide boxes where the markers a full scan missed were last seen, at full
/// resolution and every threshold window, as a full scan would (the worker scans the rest of
/// the frame), appending to `out` the missing markers found there, once each.
fn search_missing_boxes(
    tracker: &Tracker,
    detector: &mut Detector,
    boxes: &mut Vec<Region>,
    image: &Mat,
    out: &mut FrameDetection,
) -> Result<()> {
    tracker.missing_regions(image.cols(), image.rows(), boxes);
    let from = out.found.len();
    detector.detect_regions_appending(image, boxes, 0, &mut out.found)?;
    // A wide box may hold a marker found already: only missing ones not yet found count.
    let mut k = from;
    while k < out.found.len() {
        let id = out.found[k].id;
        if tracker.missing().any(|m| m == id) && !out.found[..k].iter().any(|f| f.id == id) {
            k += 1;
        } else {
            out.found.remove(k);
        }
    }
    out.searched.missing_regions.extend_from_slice(boxes);
    Ok(())
}

/// Splits detections into robot markers and foreign ones.
pub fn partition(found: Vec<Found>, robot_ids: &[u32]) -> (Vec<Found>, Vec<Found>) {
    found.into_iter().partition(|f| robot_ids.contains(&f.id))
}

/// Builds the outgoing message for one frame (at most `MAX_MARKERS` robot markers).
pub fn to_message<'a>(
    robot: impl IntoIterator<Item = &'a Found>,
    foreign: usize,
    sequence: u64,
    capture_time_ns: u64,
    camera_id: u32,
    duration_ns: u64,
) -> MarkerDetections {
    let mut msg = MarkerDetections {
        sequence,
        capture_time_ns,
        camera_id,
        detect_duration_ns: duration_ns,
        foreign_marker_count: foreign as u32,
        ..Default::default()
    };
    let mut count = 0;
    for (slot, f) in msg.markers.iter_mut().zip(robot) {
        *slot = MarkerDetection {
            marker_id: f.id,
            reserved: 0,
            corners_px: f.corners_px,
        };
        count += 1;
    }
    msg.marker_count = count;
    msg
}

/// Full-frame scans on a worker thread, over a copy of the frame (tracked mode's periodic scan,
/// which only looks for markers entering the view and so need not hold the frame's results).
/// It keeps the reduced image's corners: a marker it finds is searched for at full resolution
/// in its region on the next frame.
pub struct BackgroundScan {
    to_worker: Option<std::sync::mpsc::SyncSender<(u64, Mat, f64)>>,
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
        let (to_worker, jobs) = std::sync::mpsc::sync_channel::<(u64, Mat, f64)>(1);
        let (results, from_worker) = std::sync::mpsc::channel();
        let mut detector = Detector::new(settings)?;
        let worker = std::thread::Builder::new()
            .name("full-scan".into())
            .spawn(move || {
                // Below every frame-path thread: the scan takes what the frame path leaves.
                sgloc_runtime::background::lower_this_thread();
                for (sequence, frame, scale) in jobs {
                    let started = Instant::now();
                    let mut found = Vec::new();
                    let found = detector
                        .detect_reduced(&frame, scale, false, &mut found)
                        .map(|()| found)
                        .map_err(|e| format!("{e:#}"));
                    let duration_ns = started.elapsed().as_nanos() as u64;
                    if results
                        .send(ScanResult {
                            sequence,
                            found,
                            duration_ns,
                            buffer: frame,
                        })
                        .is_err()
                    {
                        break;
                    }
                }
            })?;
        Ok(Self {
            to_worker: Some(to_worker),
            from_worker,
            worker: Some(worker),
            busy: false,
            spare: Mat::default(),
        })
    }

    /// Starts a scan of `image` (reduced by `scale`) unless one is running; true if it started.
    pub fn offer(&mut self, sequence: u64, image: &Mat, scale: f64) -> Result<bool> {
        if self.busy {
            return Ok(false);
        }
        let mut buffer = std::mem::take(&mut self.spare);
        image.copy_to(&mut buffer)?;
        let sender = self
            .to_worker
            .as_ref()
            .ok_or_else(|| anyhow!("the scan worker is stopped"))?;
        sender
            .send((sequence, buffer, scale))
            .map_err(|_| anyhow!("the full-scan worker stopped"))?;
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
    detection: Detection,
    /// This frame's detection (its buffers kept for the next frame).
    frame: FrameDetection,
    background: Option<BackgroundScan>,
}

const FRAMES: FramesIn = FramesIn::new("frames");
const EXTRINSICS: Input<CameraExtrinsics> = Input::new("extrinsics");
const DETECTIONS: Output<MarkerDetections> = Output::new("detections");

sgloc_runtime::outputs! {
    pub struct DetectOut {
        detections(DETECTIONS): Sender<MarkerDetections>,
    }
}

impl Stage for Detect {
    type Params = DetectParams;
    type Outputs = DetectOut;
    // `extrinsics` (optional): a camera move the extrinsics stage saw makes the next frame a
    // full scan.
    const INPUTS: &'static [PortSpec] = &[FRAMES.spec(), EXTRINSICS.spec().optional().side()];
    const OUTPUTS: &'static [PortSpec] = &[DETECTIONS.spec()];

    fn validate(p: &DetectParams, config: &PipelineConfig) -> Result<(), FieldError> {
        if p.robot_marker_ids.is_empty() {
            return Err(FieldError::new(
                "robot_marker_ids",
                "list the robot's marker ids",
            ));
        }
        if p.robot_marker_ids.len() > MAX_MARKERS {
            return Err(FieldError::new(
                "robot_marker_ids",
                format!("at most {MAX_MARKERS} ids"),
            ));
        }
        let size = p.aruco.dictionary.size();
        if let Some(id) = p.robot_marker_ids.iter().find(|&&id| id >= size) {
            return Err(FieldError::new(
                "robot_marker_ids",
                format!("id {id} is not in {:?} (ids 0..{size})", p.aruco.dictionary),
            ));
        }
        p.tracking.validate()?;
        if let Some(path) = &p.camera {
            load_camera(config, "camera", path)?;
        }
        if p.opencv_threads > 64 {
            return Err(FieldError::new("opencv_threads", "0 (one per core) to 64"));
        }
        let w = p.aruco.corner_refinement_win_size;
        if !(1..=50).contains(&w) {
            return Err(FieldError::new(
                "aruco.corner_refinement_win_size",
                "must be 1..=50",
            ));
        }
        Ok(())
    }

    fn new(params: DetectParams, ctx: &mut Context) -> Result<Self> {
        if params.opencv_threads > 0 {
            opencv::core::set_num_threads(params.opencv_threads as i32)?;
        }
        let lens = match &params.camera {
            Some(path) => Some(load_camera(&ctx.config, "camera", path)?),
            None => None,
        };
        let detection = Detection::new(&params, lens)?;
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
        let background = if params.mode == DetectMode::Tracked && params.tracking.background_scan {
            Some(BackgroundScan::start(&params.aruco)?)
        } else {
            None
        };
        Ok(Self {
            params,
            detection,
            frame: FrameDetection::default(),
            background,
        })
    }
}

sgloc_runtime::inputs! {
    pub enum DetectInput<'a> {
        Frames(FRAMES: Frame<'a>),
        Extrinsics(EXTRINSICS: &'a CameraExtrinsics),
    }
}

impl Filter for Detect {
    type Input<'a> = DetectInput<'a>;

    fn on_input<'s>(
        &mut self,
        ctx: &mut Context,
        out: &DetectOut,
        input: DetectInput<'s>,
        _sample: &Received<'s>,
    ) -> Result<()> {
        let (header, pixels) = match input {
            DetectInput::Extrinsics(e) => {
                if ExtrinsicsReason::from_u32(e.reason) == Some(ExtrinsicsReason::CameraMoved) {
                    if let Some(t) = self.detection.tracker_mut() {
                        t.camera_moved();
                        ctx.info(&format!(
                            "the camera moved (frame {}): the next frame is scanned whole",
                            e.sequence
                        ));
                    }
                }
                return Ok(());
            }
            DetectInput::Frames(frame) => frame,
        };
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
        self.detection.detect(&image, &mut self.frame)?;
        let duration_ns = started.elapsed().as_nanos() as u64;
        ctx.measure("detection", header.sequence, duration_ns);
        // Each search path apart: which of them makes the tail.
        ctx.measure(self.frame.searched.path(), header.sequence, duration_ns);
        let robot_ids = &self.params.robot_marker_ids;
        let msg = to_message(
            self.frame
                .found
                .iter()
                .filter(|f| robot_ids.contains(&f.id)),
            self.frame
                .found
                .iter()
                .filter(|f| !robot_ids.contains(&f.id))
                .count(),
            header.sequence,
            header.capture_time_ns,
            header.camera_id,
            duration_ns,
        );
        ctx.send(&out.detections, &msg)?;
        // The periodic scan's copy of the frame (0.6 ms at 2560x1440) after the detections
        // went out, not before.
        let full = self.frame.searched.full.is_some();
        let cells = self.detection.marker_cells();
        if let (Some(tracker), Some(background)) =
            (self.detection.tracker_mut(), self.background.as_mut())
        {
            // A missing marker is looked for at full resolution, frame after frame.
            let missing = tracker.missing_search_due();
            let scale = if missing {
                1.0
            } else {
                tracker.scan_scale(cells)
            };
            if !full
                && (missing || tracker.periodic_due())
                && background.offer(header.sequence, &image, scale)?
            {
                tracker.background_scan_started();
            }
        }
        let (robot, foreign) = partition(self.frame.found.clone(), robot_ids);
        log_frame(
            ctx,
            &robot,
            &foreign,
            duration_ns,
            self.detection.rejected_count(),
        )?;
        let mut poor = Vec::new();
        self.detection.take_poor_fits(&mut poor);
        log_poor_fits(ctx, header.sequence, &poor, robot_ids)?;
        if self.params.mode == DetectMode::Tracked {
            log_search(
                ctx,
                &self.frame.searched,
                &self.frame.found,
                f64::from(header.width_px) * f64::from(header.height_px),
            )?;
        }
        Ok(())
    }
}

/// Robot markers OpenCV found whose fit was poor (dropped): a warning each, and their count.
fn log_poor_fits(
    ctx: &Context,
    sequence: u64,
    poor: &[(u32, PoorFit)],
    robot_ids: &[u32],
) -> Result<()> {
    let mut robot = 0;
    for (id, why) in poor.iter().filter(|(id, _)| robot_ids.contains(id)) {
        robot += 1;
        let text = format!("frame {sequence}: marker {id} dropped, its fit is poor: {why}");
        ctx.rec.log(
            "detect/poor_fit",
            &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::WARN),
        )?;
    }
    ctx.rec.log(
        "detect/poor_fits",
        &rerun::Scalars::single(f64::from(robot)),
    )?;
    Ok(())
}

fn outline(f: &Found) -> Vec<[f32; 2]> {
    let c = f.corners_px;
    [c[0], c[1], c[2], c[3], c[0]]
        .iter()
        .map(|p| [p[0] as f32, p[1] as f32])
        .collect()
}

fn log_frame(
    ctx: &Context,
    robot: &[Found],
    foreign: &[Found],
    duration_ns: u64,
    rejected: usize,
) -> Result<()> {
    let rec = &ctx.rec;
    // All robot corners in one entity per frame, class id = marker id, so nothing stale lingers.
    let corners: Vec<[f32; 2]> = robot
        .iter()
        .flat_map(|f| f.corners_px.map(|p| [p[0] as f32, p[1] as f32]))
        .collect();
    let ids: Vec<u16> = robot.iter().flat_map(|f| [f.id as u16; 4]).collect();
    rec.log(
        "camera/image/marker_corners",
        &rerun::Points2D::new(corners)
            .with_class_ids(ids)
            .with_radii([2.0]),
    )?;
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
    rec.log(
        "detect/time_ms",
        &rerun::Scalars::single(duration_ns as f64 / 1e6),
    )?;
    rec.log(
        "detect/robot_markers",
        &rerun::Scalars::single(robot.len() as f64),
    )?;
    rec.log(
        "detect/rejected_candidates",
        &rerun::Scalars::single(rejected as f64),
    )?;
    if !foreign.is_empty() {
        let ids: Vec<u32> = foreign.iter().map(|f| f.id).collect();
        rec.log(
            "detect/foreign",
            &rerun::TextLog::new(format!("foreign marker ids {ids:?}"))
                .with_level(rerun::TextLogLevel::DEBUG),
        )?;
    }
    Ok(())
}

impl Detect {
    /// A finished background scan: its robot markers join the tracker; it is logged.
    fn take_background_scan(&mut self, ctx: &Context) -> Result<()> {
        let Some(result) = self.background.as_mut().and_then(BackgroundScan::poll) else {
            return Ok(());
        };
        let found = match result.found {
            Ok(found) => found,
            Err(e) => {
                ctx.warn(&format!(
                    "background full-frame scan of frame {} failed: {e}",
                    result.sequence
                ));
                return Ok(());
            }
        };
        let (robot, foreign) = partition(found, &self.params.robot_marker_ids);
        if let Some(t) = self.detection.tracker_mut() {
            t.merge_background(
                &robot
                    .iter()
                    .map(|f| (f.id, f.corners_px))
                    .collect::<Vec<_>>(),
            );
        }
        ctx.rec.log(
            "detect/background_scan_ms",
            &rerun::Scalars::single(result.duration_ns as f64 / 1e6),
        )?;
        if !foreign.is_empty() {
            let ids: Vec<u32> = foreign.iter().map(|f| f.id).collect();
            let text = format!(
                "background scan of frame {}: foreign marker ids {ids:?}",
                result.sequence
            );
            ctx.rec.log(
                "detect/foreign",
                &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::DEBUG),
            )?;
        }
        Ok(())
    }
}

/// Which search ran this frame: the regions searched, the boxes the followed markers' edges
/// were read in, and the share of the frame they cover.
fn log_search(ctx: &Context, searched: &Searched, found: &[Found], frame_px: f64) -> Result<()> {
    let rec = &ctx.rec;
    let boxes = |regions: &[Region], colour: rerun::Color| {
        rerun::Boxes2D::from_mins_and_sizes(
            regions.iter().map(|r| [r.x as f32, r.y as f32]),
            regions.iter().map(|r| [r.width as f32, r.height as f32]),
        )
        .with_colors([colour])
    };
    let (regions, missing) = (&searched.regions, &searched.missing_regions);
    rec.log(
        "camera/image/search_regions",
        &boxes(regions, rerun::Color::from_rgb(0, 160, 255)),
    )?;
    rec.log(
        "camera/image/missing_search_regions",
        &boxes(missing, rerun::Color::from_rgb(255, 90, 0)),
    )?;
    // A followed marker's edges are read within 4 px of its corners' box.
    let followed: Vec<[f32; 4]> = found
        .iter()
        .filter(|f| searched.followed.contains(&f.id))
        .map(|f| {
            let xs = f.corners_px.map(|c| c[0]);
            let ys = f.corners_px.map(|c| c[1]);
            let (x0, x1) = (
                xs.iter().cloned().fold(f64::MAX, f64::min) - 4.0,
                xs.iter().cloned().fold(f64::MIN, f64::max) + 4.0,
            );
            let (y0, y1) = (
                ys.iter().cloned().fold(f64::MAX, f64::min) - 4.0,
                ys.iter().cloned().fold(f64::MIN, f64::max) + 4.0,
            );
            [x0 as f32, y0 as f32, (x1 - x0) as f32, (y1 - y0) as f32]
        })
        .collect();
    rec.log(
        "camera/image/followed_markers",
        &rerun::Boxes2D::from_mins_and_sizes(
            followed.iter().map(|b| [b[0], b[1]]),
            followed.iter().map(|b| [b[2], b[3]]),
        )
        .with_colors([rerun::Color::from_rgb(255, 200, 0)]),
    )?;
    let region_px: f64 = regions
        .iter()
        .chain(missing)
        .map(|r| r.area() as f64)
        .sum::<f64>()
        + followed.iter().map(|b| f64::from(b[2] * b[3])).sum::<f64>();
    let searched_px = if searched.full.is_some() {
        frame_px
    } else {
        region_px
    };
    rec.log(
        "detect/searched_fraction",
        &rerun::Scalars::single(searched_px / frame_px.max(1.0)),
    )?;
    rec.log(
        "detect/full_scan",
        &rerun::Scalars::single(f64::from(u8::from(searched.full.is_some()))),
    )?;
    rec.log(
        "detect/followed_markers",
        &rerun::Scalars::single(searched.followed.len() as f64),
    )?;
    rec.log(
        "detect/fits_kept",
        &rerun::Scalars::single(searched.fits_kept as f64),
    )?;
    rec.log(
        "detect/region_searches",
        &rerun::Scalars::single(regions.len() as f64),
    )?;
    if let Some(reason) = searched.full {
        let scale = if searched.multiscale {
            "reduced image"
        } else {
            "full resolution"
        };
        let text = format!("full-frame scan ({scale}): {}", reason.name());
        rec.log(
            "detect/search",
            &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::DEBUG),
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partition_keeps_foreign_apart() {
        let f = |id| Found {
            id,
            corners_px: [[0.0; 2]; 4],
        };
        let (robot, foreign) = partition(vec![f(1), f(7), f(2)], &[1, 2]);
        assert_eq!(robot.iter().map(|f| f.id).collect::<Vec<_>>(), vec![1, 2]);
        assert_eq!(foreign.len(), 1);
        let msg = to_message(&robot, foreign.len(), 5, 9, 0, 1);
        assert_eq!(msg.markers().len(), 2);
        assert_eq!(msg.foreign_marker_count, 1);
        assert_eq!(msg.sequence, 5);
    }

    #[test]
    fn each_search_path_is_measured_apart() {
        let mut s = Searched::default();
        assert_eq!(s.path(), "detection_followed");
        s.regions.push(Region {
            x: 0,
            y: 0,
            width: 10,
            height: 10,
        });
        assert_eq!(s.path(), "detection_regions");
        // Regions that missed their marker end in a full scan: the frame is a full scan's.
        s.full = Some(FullReason::RegionMiss);
        assert_eq!(s.path(), "detection_full");
    }
}
