//! Detect stage: ArUco markers in each frame, read in place from shared memory. Robot markers
//! (the configured ids) are published; other ids of the dictionary are logged and kept apart.

pub mod detector;

use anyhow::{anyhow, Result};
use detector::{Detector, DetectorSettings, Found};
use opencv::core::Mat;
use serde::Deserialize;
use sgloc_msgs::{MarkerDetection, MarkerDetections, PixelFormat, MAX_MARKERS};
use sgloc_runtime::{Context, PipelineConfig, PortSpec, Received, Stage};
use std::time::Instant;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectParams {
    /// Marker ids on the robot (one per claw); other ids are foreign.
    pub robot_marker_ids: Vec<u32>,
    pub aruco: DetectorSettings,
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

pub struct Detect {
    params: DetectParams,
    detector: Detector,
}

impl Stage for Detect {
    type Params = DetectParams;
    const INPUTS: &'static [PortSpec] = &[PortSpec::frames("frames")];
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
        let w = p.aruco.corner_refinement_win_size;
        if !(1..=50).contains(&w) {
            return Err(("aruco.corner_refinement_win_size".into(), "must be 1..=50".into()));
        }
        Ok(())
    }

    fn new(params: DetectParams, ctx: &mut Context) -> Result<Self> {
        let detector = Detector::new(&params.aruco)?;
        ctx.info(&format!(
            "dictionary {:?}, refinement {:?}, aruco3 {}, robot ids {:?}",
            params.aruco.dictionary, params.aruco.corner_refinement, params.aruco.aruco3, params.robot_marker_ids
        ));
        Ok(Self { params, detector })
    }

    fn on_input(&mut self, ctx: &mut Context, _input: usize, sample: Received<'_>) -> Result<()> {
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
        let started = Instant::now();
        let found = self.detector.detect(&image)?;
        let duration_ns = started.elapsed().as_nanos() as u64;
        let (robot, foreign) = partition(found, &self.params.robot_marker_ids);
        let msg = to_message(&robot, foreign.len(), header.sequence, header.capture_time_ns, header.camera_id, duration_ns);
        ctx.send(0, &msg)?;
        log_frame(ctx, &robot, &foreign, duration_ns, self.detector.rejected_count())?;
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
