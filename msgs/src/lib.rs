//! The message contract between sgloc stages.
//!
//! Every payload here is `#[repr(C)]`, fixed size and free of pointers, so it can live in
//! iceoryx2 shared memory and be read in place by processes written in other languages
//! (`include/sgloc_msgs.h` is generated from this file; a test fails when it is stale).
//!
//! Conventions:
//! * every message carries the capture frame's `sequence` and `capture_time_ns`, so all stages'
//!   logs line up on one timeline, and `flags` (`FRAME_FLAG_*`: end of stream travels in it);
//! * units are in field names (`_px`, `_ns`, `_mm`, `_rad`, `_bytes`);
//! * type names are versioned (`sgloc/<Name>/v<N>`): a layout change bumps the version so a
//!   stale peer fails to connect instead of misreading memory.
//!
//! Adding a message: define it here with `#[repr(C)]`, `ZeroCopySend` and a `#[type_name]`,
//! implement [`Message`] for it (`impl_message!`), list it in `cbindgen.toml` and regenerate the
//! header. The runtime carries any `Message` without change.

use iceoryx2::prelude::ZeroCopySend;

/// Pixel layout of a frame's payload bytes.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// One byte per pixel.
    Gray8 = 1,
    /// Three bytes per pixel, OpenCV's blue, green, red order.
    Bgr8 = 2,
}

impl PixelFormat {
    pub fn from_u32(value: u32) -> Option<Self> {
        match value {
            1 => Some(Self::Gray8),
            2 => Some(Self::Bgr8),
            _ => None,
        }
    }

    pub fn bytes_per_pixel(self) -> u32 {
        match self {
            Self::Gray8 => 1,
            Self::Bgr8 => 3,
        }
    }
}

/// `flags` bit of every message: the source has no more data. An end-of-stream message carries
/// nothing else (a frame has `width_px == height_px == 0`); each stage passes it on downstream
/// and then exits.
pub const FRAME_FLAG_END_OF_STREAM: u32 = 1;

/// Quality of service of one kind of topic, the same for every publisher and subscriber.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicQos {
    /// Samples a late subscriber receives on connecting.
    pub history_size: usize,
    /// Samples a subscriber may hold unread.
    pub subscriber_buffer: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// A full subscriber buffer drops the oldest sample (live data) rather than blocking.
    pub safe_overflow: bool,
}

/// Small per-frame messages: a deep buffer keeps every frame's value for a slow reader. Two
/// publishers: a restarted stage may briefly overlap its dead predecessor.
pub const PER_FRAME_QOS: TopicQos =
    TopicQos { history_size: 0, subscriber_buffer: 64, max_publishers: 2, max_subscribers: 8, safe_overflow: true };

/// What the runtime needs to know of every payload: its QoS and the frame it belongs to.
///
/// `FrameHeader` is the one slice payload (a header over the pixel bytes); every other message
/// is a fixed-size value.
pub trait Message: ZeroCopySend + Copy + core::fmt::Debug + Send + Sync + 'static {
    /// Short name of the kind, used in errors and docs ("marker_detections").
    const KIND: &'static str;
    const QOS: TopicQos;
    fn sequence(&self) -> u64;
    fn capture_time_ns(&self) -> u64;
    fn flags(&self) -> u32;
    fn is_end_of_stream(&self) -> bool {
        self.flags() & FRAME_FLAG_END_OF_STREAM != 0
    }
    /// The message that tells readers the stream is over.
    fn end_of_stream(sequence: u64, capture_time_ns: u64) -> Self;
}

/// The versioned type name iceoryx2 checks when a port connects.
pub fn type_name_of<M: ZeroCopySend>() -> &'static str {
    // Safety: `type_name` is unsafe only because implementors promise layout facts; reading
    // the name has no precondition.
    unsafe { <M as ZeroCopySend>::type_name() }
}

/// Implements [`Message`] for a struct with `sequence`, `capture_time_ns` and `flags` fields and
/// a `Default`.
#[macro_export]
macro_rules! impl_message {
    ($ty:ty, $kind:literal, $qos:expr) => {
        impl $crate::Message for $ty {
            const KIND: &'static str = $kind;
            const QOS: $crate::TopicQos = $qos;
            fn sequence(&self) -> u64 {
                self.sequence
            }
            fn capture_time_ns(&self) -> u64 {
                self.capture_time_ns
            }
            fn flags(&self) -> u32 {
                self.flags
            }
            fn end_of_stream(sequence: u64, capture_time_ns: u64) -> Self {
                Self { sequence, capture_time_ns, flags: $crate::FRAME_FLAG_END_OF_STREAM, ..Default::default() }
            }
        }
    };
}

// ---------------------------------------------------------------------------------------------
// Frames

/// User header of the `frames` topic; the payload is the pixel bytes as a `[u8]` slice of
/// `stride_bytes * height_px` bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("sgloc/FrameHeader/v1")]
pub struct FrameHeader {
    /// Frame number assigned by the capture stage. It never repeats within a run: a restarted
    /// capture continues after the last frame it published.
    pub sequence: u64,
    /// Capture time, nanoseconds since the Unix epoch (CLOCK_REALTIME of the capture host).
    pub capture_time_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    /// Bytes from the start of one row to the next.
    pub stride_bytes: u32,
    /// A `PixelFormat` value.
    pub pixel_format: u32,
    /// Which camera took the frame (from the capture stage's configuration).
    pub camera_id: u32,
    /// `FRAME_FLAG_*` bits.
    pub flags: u32,
}

impl FrameHeader {
    /// Number of payload bytes a frame with this header must carry.
    pub fn payload_len_bytes(&self) -> usize {
        self.stride_bytes as usize * self.height_px as usize
    }
}

// Frames: a few in flight, old ones overwritten so a slow reader sees the newest image.
impl_message!(
    FrameHeader,
    "frames",
    TopicQos { history_size: 0, subscriber_buffer: 4, max_publishers: 2, max_subscribers: 8, safe_overflow: true }
);

// ---------------------------------------------------------------------------------------------
// Marker detections

/// Most markers one `MarkerDetections` message carries.
pub const MAX_MARKERS: usize = 16;

/// One detected robot marker.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/MarkerDetection/v1")]
pub struct MarkerDetection {
    /// ArUco id in the configured dictionary.
    pub marker_id: u32,
    pub reserved: u32,
    /// Sub-pixel corners (x, y) in OpenCV's order: top-left, top-right, bottom-right,
    /// bottom-left of the marker as printed, clockwise in the image.
    pub corners_px: [[f64; 2]; 4],
}

/// Robot markers found in one frame (the `detections` topic).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/MarkerDetections/v1")]
pub struct MarkerDetections {
    pub sequence: u64,
    pub capture_time_ns: u64,
    /// Wall time the detector spent on this frame.
    pub detect_duration_ns: u64,
    pub camera_id: u32,
    /// `FRAME_FLAG_*` bits copied from the frame (end of stream is passed on).
    pub flags: u32,
    /// Valid entries in `markers`.
    pub marker_count: u32,
    /// Markers of the dictionary seen in the frame that are not robot markers (not passed on).
    pub foreign_marker_count: u32,
    pub markers: [MarkerDetection; MAX_MARKERS],
}

impl MarkerDetections {
    pub fn markers(&self) -> &[MarkerDetection] {
        &self.markers[..(self.marker_count as usize).min(MAX_MARKERS)]
    }
}

impl_message!(MarkerDetections, "marker_detections", PER_FRAME_QOS);

// ---------------------------------------------------------------------------------------------
// Robot controller: joint state and gait events

/// Legs of the robot (one claw each) that a `JointState` can carry.
pub const MAX_LEGS: usize = 4;
/// Revolute joints per leg that a `JointState` can carry.
pub const MAX_LEG_JOINTS: usize = 3;
/// Joints of the inspection arm (shoulder, elbow, wrist turning the pair of guide tubes).
pub const ARM_JOINTS: usize = 3;
/// Resolution of the robot's absolute joint encoders (the paper's robot: 17 bit).
pub const ENCODER_BITS: u32 = 17;

/// Encoder counts per turn.
pub const ENCODER_COUNTS_PER_TURN: u32 = 1 << ENCODER_BITS;

/// A joint angle from its encoder reading, in (−π, π].
pub fn encoder_counts_to_rad(counts: u32) -> f64 {
    let counts = counts % ENCODER_COUNTS_PER_TURN;
    let turn = counts as f64 / ENCODER_COUNTS_PER_TURN as f64;
    let rad = turn * core::f64::consts::TAU;
    if rad > core::f64::consts::PI {
        rad - core::f64::consts::TAU
    } else {
        rad
    }
}

/// What an absolute encoder reads at `angle_rad` (nearest count).
pub fn rad_to_encoder_counts(angle_rad: f64) -> u32 {
    let turn = (angle_rad / core::f64::consts::TAU).rem_euclid(1.0);
    ((turn * ENCODER_COUNTS_PER_TURN as f64).round() as u64 % ENCODER_COUNTS_PER_TURN as u64) as u32
}

/// The robot controller's joint readings for one camera frame (the `joint_state` topic).
///
/// Leg `k` carries claw `k + 1`. Angles are decoded from the encoder counts beside them.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/JointState/v1")]
pub struct JointState {
    /// The camera frame these readings go with.
    pub sequence: u64,
    pub capture_time_ns: u64,
    /// Controller clock when the encoders were latched, ns since the Unix epoch.
    pub controller_time_ns: u64,
    pub flags: u32,
    /// Valid legs in the arrays below.
    pub leg_count: u32,
    /// Valid joints per leg.
    pub joints_per_leg: u32,
    /// Bit `k`: the claw of leg `k` is anchored in a tube (its pneumatic lock confirmed).
    pub anchored_mask: u32,
    /// Raw absolute encoder readings, `ENCODER_BITS` bits each.
    pub leg_encoder_counts: [[u32; MAX_LEG_JOINTS]; MAX_LEGS],
    pub arm_encoder_counts: [u32; ARM_JOINTS],
    pub reserved: u32,
    /// Joint angles, rad, from base to claw.
    pub leg_joints_rad: [[f64; MAX_LEG_JOINTS]; MAX_LEGS],
    pub arm_joints_rad: [f64; ARM_JOINTS],
}

impl JointState {
    pub fn is_anchored(&self, leg: usize) -> bool {
        leg < MAX_LEGS && self.anchored_mask & (1 << leg) != 0
    }
}

impl_message!(JointState, "joint_state", PER_FRAME_QOS);

/// What a `GaitEvent` reports.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GaitEventKind {
    /// Crawl cycle `cycle` began: the body is about to move by the commanded step.
    CycleStarted = 1,
    /// The claw of `claw` let go of its tube and retracted.
    LegReleased = 2,
    /// The claw of `claw` is inserted and locked in its new tube.
    LegAnchored = 3,
    /// Every claw is anchored again: the robot stands at its new position.
    CycleComplete = 4,
}

impl GaitEventKind {
    pub fn from_u32(value: u32) -> Option<Self> {
        match value {
            1 => Some(Self::CycleStarted),
            2 => Some(Self::LegReleased),
            3 => Some(Self::LegAnchored),
            4 => Some(Self::CycleComplete),
            _ => None,
        }
    }
}

/// A step of the robot's gait (the `gait_events` topic). `sequence` is the first camera frame
/// taken at or after the event.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/GaitEvent/v1")]
pub struct GaitEvent {
    pub sequence: u64,
    pub capture_time_ns: u64,
    /// Controller clock at the event, ns since the Unix epoch.
    pub controller_time_ns: u64,
    pub flags: u32,
    /// A `GaitEventKind` value.
    pub kind: u32,
    /// Crawl cycle number, 1 for the first cycle after install.
    pub cycle: u32,
    /// Claw number (1-based) for leg events, 0 otherwise.
    pub claw: u32,
    /// The cycle's commanded body translation on the tube sheet, mm.
    pub commanded_body_step_mm: [f64; 2],
}

impl_message!(GaitEvent, "gait_events", PER_FRAME_QOS);

// ---------------------------------------------------------------------------------------------
// Ground truth (simulated sources only; read by scoring sinks, never by estimating stages)

/// Claws and markers a `GroundTruth` can carry.
pub const MAX_TRUTH_CLAWS: usize = 8;

/// Where the crawl cycle stands at a frame.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CrawlPhase {
    /// Standing at the install position, before the first cycle.
    Install = 0,
    /// The body moves while every claw holds.
    BodyMove = 1,
    /// One claw retracts from its tube.
    LegRelease = 2,
    /// The released claw swings to its new tube.
    LegSwing = 3,
    /// The claw rises into its new tube and locks.
    LegAnchor = 4,
    /// Every claw anchored: the frame where the cycle completes.
    Settled = 5,
}

impl CrawlPhase {
    pub const ALL: [CrawlPhase; 6] =
        [Self::Install, Self::BodyMove, Self::LegRelease, Self::LegSwing, Self::LegAnchor, Self::Settled];

    pub fn from_u32(value: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|p| *p as u32 == value)
    }

    /// The phase named as `name()` gives it (the dataset's `phase` field).
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Install => "install",
            Self::BodyMove => "body_move",
            Self::LegRelease => "leg_release",
            Self::LegSwing => "leg_swing",
            Self::LegAnchor => "leg_anchor",
            Self::Settled => "settled",
        }
    }
}

/// One claw's true state.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/TruthClaw/v1")]
pub struct TruthClaw {
    pub claw: u32,
    pub marker_id: u32,
    /// 1 when the claw is inserted in `tube_row`, `tube_col`; 0 in the air.
    pub anchored: u32,
    pub reserved: u32,
    pub tube_row: i32,
    pub tube_col: i32,
    /// Claw axis on the tube-sheet plane, mm.
    pub x_mm: f64,
    pub y_mm: f64,
}

/// One marker's true image.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/TruthMarker/v1")]
pub struct TruthMarker {
    pub marker_id: u32,
    /// 1 when the whole marker is in the image, facing the camera and not covered.
    pub visible: u32,
    /// Its four corners projected through the true camera, OpenCV order, px.
    pub corners_px: [[f64; 2]; 4],
    /// Share of the marker's face that the camera sees (0..1).
    pub visible_fraction: f64,
}

/// The simulator's truth for one frame (the `truth` topic), the dataset's `truth.jsonl` record.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/GroundTruth/v1")]
pub struct GroundTruth {
    pub sequence: u64,
    pub capture_time_ns: u64,
    /// Simulated session time of the frame, ns from the session's start.
    pub session_time_ns: u64,
    pub flags: u32,
    /// Crawl cycle (0: install).
    pub cycle: u32,
    /// A `CrawlPhase` value.
    pub phase: u32,
    pub claw_count: u32,
    /// The true camera: world (tube sheet, mm) to camera, as OpenCV rvec / tvec.
    pub camera_rvec: [f64; 3],
    pub camera_tvec_mm: [f64; 3],
    pub body_x_mm: f64,
    pub body_y_mm: f64,
    pub body_heading_rad: f64,
    /// The tubes the two probe guides face, (row, col) each.
    pub guide_tubes: [[i32; 2]; 2],
    pub claws: [TruthClaw; MAX_TRUTH_CLAWS],
    pub markers: [TruthMarker; MAX_TRUTH_CLAWS],
    pub leg_joints_rad: [[f64; MAX_LEG_JOINTS]; MAX_LEGS],
    pub arm_joints_rad: [f64; ARM_JOINTS],
}

impl GroundTruth {
    pub fn claws(&self) -> &[TruthClaw] {
        &self.claws[..(self.claw_count as usize).min(MAX_TRUTH_CLAWS)]
    }

    pub fn markers(&self) -> &[TruthMarker] {
        &self.markers[..(self.claw_count as usize).min(MAX_TRUTH_CLAWS)]
    }
}

impl_message!(GroundTruth, "ground_truth", PER_FRAME_QOS);

/// Suffix of the event service paired with each pub/sub service.
pub const EVENT_SUFFIX: &str = "/event";

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    // The C header and other-language readers depend on these exact layouts.
    #[test]
    fn frame_header_layout_is_stable() {
        assert_eq!(size_of::<FrameHeader>(), 40);
        assert_eq!(align_of::<FrameHeader>(), 8);
        assert_eq!(offset_of!(FrameHeader, capture_time_ns), 8);
        assert_eq!(offset_of!(FrameHeader, width_px), 16);
        assert_eq!(offset_of!(FrameHeader, flags), 36);
    }

    #[test]
    fn detections_layout_is_stable() {
        assert_eq!(size_of::<MarkerDetection>(), 72);
        assert_eq!(offset_of!(MarkerDetection, corners_px), 8);
        assert_eq!(offset_of!(MarkerDetections, markers), 40);
        assert_eq!(size_of::<MarkerDetections>(), 40 + 72 * MAX_MARKERS);
    }

    #[test]
    fn robot_messages_have_no_padding_holes() {
        // Sum of field sizes == struct size: nothing a C reader could misplace.
        assert_eq!(size_of::<JointState>(), 8 * 3 + 4 * 4 + 4 * 12 + 4 * 3 + 4 + 8 * 12 + 8 * 3);
        assert_eq!(offset_of!(JointState, leg_joints_rad) % 8, 0);
        assert_eq!(size_of::<GaitEvent>(), 8 * 3 + 4 * 4 + 16);
        assert_eq!(size_of::<TruthClaw>(), 4 * 6 + 16);
        assert_eq!(size_of::<TruthMarker>(), 8 + 64 + 8);
        assert_eq!(offset_of!(GroundTruth, camera_rvec), 40);
    }

    #[test]
    fn type_names_are_versioned() {
        assert_eq!(type_name_of::<FrameHeader>(), "sgloc/FrameHeader/v1");
        assert_eq!(type_name_of::<MarkerDetections>(), "sgloc/MarkerDetections/v1");
        assert_eq!(type_name_of::<JointState>(), "sgloc/JointState/v1");
        assert_eq!(type_name_of::<GaitEvent>(), "sgloc/GaitEvent/v1");
        assert_eq!(type_name_of::<GroundTruth>(), "sgloc/GroundTruth/v1");
    }

    #[test]
    fn markers_slice_is_bounded_by_capacity() {
        // Corrupt counts from a foreign writer.
        let detections = MarkerDetections { marker_count: 99, ..Default::default() };
        assert_eq!(detections.markers().len(), MAX_MARKERS);
        let truth = GroundTruth { claw_count: 1000, ..Default::default() };
        assert_eq!(truth.claws().len(), MAX_TRUTH_CLAWS);
    }

    #[test]
    fn end_of_stream_is_generic() {
        let eos = JointState::end_of_stream(7, 9);
        assert!(eos.is_end_of_stream() && eos.sequence() == 7 && eos.capture_time_ns() == 9);
        assert!(!GaitEvent::default().is_end_of_stream());
        assert!(FrameHeader::end_of_stream(1, 2).payload_len_bytes() == 0);
        assert_eq!(PixelFormat::from_u32(2), Some(PixelFormat::Bgr8));
        assert_eq!(PixelFormat::from_u32(7), None);
    }

    #[test]
    fn encoders_round_trip_to_a_count() {
        let step = core::f64::consts::TAU / ENCODER_COUNTS_PER_TURN as f64;
        for angle in [-3.1, -1.0, -1e-6, 0.0, 0.5, 2.0, 3.1] {
            let back = encoder_counts_to_rad(rad_to_encoder_counts(angle));
            assert!((back - angle).abs() <= step / 2.0 + 1e-12, "{angle} -> {back}");
        }
        assert_eq!(rad_to_encoder_counts(-step), ENCODER_COUNTS_PER_TURN - 1);
        assert_eq!(GaitEventKind::from_u32(4), Some(GaitEventKind::CycleComplete));
        assert_eq!(CrawlPhase::from_u32(5).map(CrawlPhase::name), Some("settled"));
        assert!(CrawlPhase::ALL.iter().all(|p| CrawlPhase::from_name(p.name()) == Some(*p)));
    }
}
