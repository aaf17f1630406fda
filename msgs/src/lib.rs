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
    /// Samples a subscriber may hold at once (sgloc's stages hold one while handling it, and a
    /// newest-only reader one more: the newest, until what follows it is known).
    pub subscriber_borrowed: usize,
    /// A full subscriber buffer drops the oldest sample (live data) rather than blocking.
    pub safe_overflow: bool,
    /// `max_subscribers` is the pipeline's readers of the topic plus a few spare (a viewer, a
    /// tap) instead: each reader costs `subscriber_buffer + subscriber_borrowed` samples of
    /// the publisher's pool, which for frames is megabytes each.
    pub sized_to_readers: bool,
    /// A stream of one sample per frame, numbered by the frame (`sequence` rising): a reader
    /// restarted after a crash takes up, from the history, the samples its previous attempt
    /// had not finished and drops any it is handed twice (see the runtime's `resume`).
    pub resumable: bool,
}

/// Small per-frame messages: a deep buffer keeps every frame's value for a slow reader. Two
/// publishers: a restarted stage may briefly overlap its dead predecessor. The last 16 stay in
/// the history: a reader restarted after a crash takes up those it had not finished (what it
/// held when it died, and what it was waiting to join with the controller's state).
pub const PER_FRAME_QOS: TopicQos = TopicQos {
    history_size: 16,
    subscriber_buffer: 64,
    max_publishers: 2,
    max_subscribers: 8,
    subscriber_borrowed: 2,
    safe_overflow: true,
    sized_to_readers: false,
    resumable: true,
};

/// QoS of the controller's topics: readings at up to 1000 Hz, so a reader busy with one frame
/// (an extrinsics solve, say) finds a quarter of a second of them still queued.
pub const CONTROLLER_QOS: TopicQos = TopicQos {
    history_size: 0,
    subscriber_buffer: 256,
    max_publishers: 2,
    max_subscribers: 8,
    subscriber_borrowed: 2,
    safe_overflow: true,
    sized_to_readers: false,
    resumable: false,
};

/// User header of every message topic: when the publisher sent the sample, so a reader can
/// time the hop. Frames carry the same in `FrameHeader::published_ns`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("sgloc/SampleStamp/v1")]
pub struct SampleStamp {
    /// CLOCK_MONOTONIC of the host, ns (`monotonic_ns`): comparable between the processes of
    /// one machine, never stepped by NTP.
    pub published_ns: u64,
}

/// The clock of `published_ns`: CLOCK_MONOTONIC, ns.
pub fn monotonic_ns() -> u64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // Safety: a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// What the runtime needs to know of every payload: its QoS and the frame it belongs to.
///
/// `FrameHeader` is the one slice payload (a header over the pixel bytes); every other message
/// is a fixed-size value.
pub trait Message: ZeroCopySend + Copy + core::fmt::Debug + Send + Sync + 'static {
    /// Short name of the kind, used in errors and docs ("marker_detections").
    const KIND: &'static str;
    const QOS: TopicQos;
    /// Whose clock `sequence` and `capture_time_ns` are on.
    const CLOCK: MessageClock = MessageClock::Frame;
    fn sequence(&self) -> u64;
    fn capture_time_ns(&self) -> u64;
    fn flags(&self) -> u32;
    fn is_end_of_stream(&self) -> bool {
        self.flags() & FRAME_FLAG_END_OF_STREAM != 0
    }
    /// The message that tells readers the stream is over.
    fn end_of_stream(sequence: u64, capture_time_ns: u64) -> Self;
    /// Whether the message is well formed: every count within its array's capacity. Readers
    /// skip (and log) one that is not, rather than read its arrays clamped.
    fn check(&self) -> Result<(), OverCapacity> {
        Ok(())
    }
}

/// A message whose count says more entries than its array holds (`Message::check`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OverCapacity {
    /// The count field (`marker_count`).
    pub field: &'static str,
    pub count: u64,
    pub capacity: usize,
}

impl core::fmt::Display for OverCapacity {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "{} = {} is over its capacity {}",
            self.field, self.count, self.capacity
        )
    }
}

impl std::error::Error for OverCapacity {}

/// Whose clock a message's `sequence` and time are on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MessageClock {
    /// A capture frame's sequence and exposure time (the run's clock).
    Frame,
    /// The robot controller's own counter and clock (`JointState`, `GaitEvent`).
    Controller,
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
        $crate::impl_message!($ty, $kind, $qos, counts {});
    };
    ($ty:ty, $kind:literal, $qos:expr, counts { $($count:ident <= $cap:expr),* $(,)? }) => {
        $crate::impl_message!(@with $ty, $kind, $qos, capture_time_ns, Frame, { $($count <= $cap),* });
    };
    (@with $ty:ty, $kind:literal, $qos:expr, $time:ident, $clock:ident, { $($count:ident <= $cap:expr),* }) => {
        impl $crate::Message for $ty {
            const KIND: &'static str = $kind;
            const QOS: $crate::TopicQos = $qos;
            const CLOCK: $crate::MessageClock = $crate::MessageClock::$clock;
            fn sequence(&self) -> u64 {
                self.sequence
            }
            fn capture_time_ns(&self) -> u64 {
                self.$time
            }
            fn flags(&self) -> u32 {
                self.flags
            }
            fn end_of_stream(sequence: u64, time_ns: u64) -> Self {
                Self { sequence, $time: time_ns, flags: $crate::FRAME_FLAG_END_OF_STREAM, ..Default::default() }
            }
            fn check(&self) -> Result<(), $crate::OverCapacity> {
                $(
                    if self.$count as usize > $cap {
                        return Err($crate::OverCapacity {
                            field: stringify!($count),
                            count: self.$count as u64,
                            capacity: $cap,
                        });
                    }
                )*
                Ok(())
            }
        }
    };
}

/// Implements [`Message`] for a controller message: `sequence` is the controller's own counter
/// and `controller_time_ns` its clock (no capture frame); `capture_time_ns()` returns that clock.
#[macro_export]
macro_rules! impl_controller_message {
    ($ty:ty, $kind:literal, $qos:expr) => {
        $crate::impl_controller_message!($ty, $kind, $qos, counts {});
    };
    ($ty:ty, $kind:literal, $qos:expr, counts { $($count:ident <= $cap:expr),* $(,)? }) => {
        $crate::impl_message!(@with $ty, $kind, $qos, controller_time_ns, Controller, { $($count <= $cap),* });
    };
}

// ---------------------------------------------------------------------------------------------
// Frames

/// User header of the `frames` topic; the payload is the pixel bytes as a `[u8]` slice of
/// `stride_bytes * height_px` bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("sgloc/FrameHeader/v2")]
pub struct FrameHeader {
    /// Frame number assigned by the capture stage. It never repeats within a run: a restarted
    /// capture continues after the last frame it published.
    pub sequence: u64,
    /// Capture time, nanoseconds since the Unix epoch (CLOCK_REALTIME of the capture host).
    pub capture_time_ns: u64,
    /// When the frame was published, CLOCK_MONOTONIC ns (`monotonic_ns`; set by the runtime).
    pub published_ns: u64,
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

// Frames: three queued per reader (100 ms at 30 frames/s: a full-frame scan's worth), old ones
// overwritten so a slow reader sees the newest image; two held by a reader (the newest one
// waits for what follows it: a stream's last frame is not passed over for its end); the last
// two kept in the history, so a reader restarted after a crash takes up the frame it died
// holding; the pool is sized to the pipeline's readers (2560x1440 grey, 2 readers: 18 frames,
// 66 MB).
impl_message!(
    FrameHeader,
    "frames",
    TopicQos {
        history_size: 2,
        subscriber_buffer: 3,
        max_publishers: 2,
        max_subscribers: 16,
        subscriber_borrowed: 2,
        safe_overflow: true,
        sized_to_readers: true,
        resumable: true,
    }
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

impl_message!(MarkerDetections, "marker_detections", PER_FRAME_QOS, counts { marker_count <= MAX_MARKERS });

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

/// The robot controller's joint readings (the `joint_state` topic), on the controller's own
/// clock and at its own rate (100 to 1000 Hz): no camera frame is named. A stage that needs the
/// robot's state at a frame maps the controller's clock to the host's and interpolates between
/// the readings around the frame's exposure.
///
/// Leg `k` carries claw `k + 1`. Angles are decoded from the encoder counts beside them.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/JointState/v3")]
pub struct JointState {
    /// The controller's own reading counter (0, 1, ...; from 0 again when it restarts).
    pub sequence: u64,
    /// The controller's clock when the encoders were latched, ns (its own epoch; the stages
    /// map it to the host's by `controller.clock_offset_ms` or by estimating it).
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
    /// Gait events this controller published before this reading (a running count from its
    /// start): a reader knows whether it has every event up to this reading.
    pub gait_events_published: u32,
    /// Joint angles, rad, from base to claw.
    pub leg_joints_rad: [[f64; MAX_LEG_JOINTS]; MAX_LEGS],
    pub arm_joints_rad: [f64; ARM_JOINTS],
}

impl JointState {
    pub fn is_anchored(&self, leg: usize) -> bool {
        leg < MAX_LEGS && self.anchored_mask & (1 << leg) != 0
    }
}

impl_controller_message!(JointState, "joint_state", CONTROLLER_QOS, counts { leg_count <= MAX_LEGS, joints_per_leg <= MAX_LEG_JOINTS });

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

/// A step of the robot's gait (the `gait_events` topic), published by the controller as it
/// happens, on its own clock.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/GaitEvent/v2")]
pub struct GaitEvent {
    /// The event's place in the controller's stream of events (0, 1, ...; from 0 again when it
    /// restarts): `JointState::gait_events_published` counts them.
    pub sequence: u64,
    /// The controller's clock at the event, ns (its own epoch, as `JointState`'s).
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

impl_controller_message!(GaitEvent, "gait_events", CONTROLLER_QOS);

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
    pub const ALL: [CrawlPhase; 6] = [
        Self::Install,
        Self::BodyMove,
        Self::LegRelease,
        Self::LegSwing,
        Self::LegAnchor,
        Self::Settled,
    ];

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

impl_message!(GroundTruth, "ground_truth", PER_FRAME_QOS, counts { claw_count <= MAX_TRUTH_CLAWS });

// ---------------------------------------------------------------------------------------------
// Localisation: claw estimates, extrinsics, snapped claws, robot pose, install entry

/// Claws a localisation message can carry.
pub const MAX_CLAWS: usize = 8;

/// Latched state: a reader that connects late (or restarts) gets the last value at once.
pub const LATCHED_QOS: TopicQos = TopicQos {
    history_size: 1,
    subscriber_buffer: 16,
    max_publishers: 2,
    max_subscribers: 8,
    subscriber_borrowed: 2,
    safe_overflow: true,
    sized_to_readers: false,
    resumable: false,
};

/// `ClawObservation::claw_flags` and `SnappedClaw::claw_flags` bits.
pub const CLAW_SEEN: u32 = 1;
/// The controller reports the claw locked in a tube (a claw in the air is in no tube).
pub const CLAW_ANCHORED: u32 = 2;
/// `SnappedClaw`: a tube was assigned. `PoseClaw`: the claw's tube is known (its
/// `tube_row`/`tube_col` are valid).
pub const CLAW_SNAPPED: u32 = 4;
/// The consistency check moved the claw to the tube the other claws' pattern puts it in.
pub const CLAW_CORRECTED: u32 = 8;
/// An operator must confirm this claw's tube.
pub const CLAW_NEEDS_REVIEW: u32 = 16;
/// The margin to the second-nearest tube is too small for the estimate's covariance, or
/// (`ClawObservation`, the marker-pose method) the marker's two poses, seen nearly face-on, put
/// the claw in different tubes.
pub const CLAW_AMBIGUOUS: u32 = 32;
/// The estimate is farther than half a pitch from any usable tube.
pub const CLAW_OFF_TUBE: u32 = 64;
/// `RobotPose`: the claw's tube comes from vision (snapped) at this frame.
pub const CLAW_FROM_VISION: u32 = 128;
/// `RobotPose`: the claw's tube comes from the kinematics (its marker is hidden).
pub const CLAW_FROM_KINEMATICS: u32 = 256;
/// The estimate is nearest this tube but farther from its centre than a seated claw can be
/// (`off_centre_mm`): its marker may be off its claw, or the extrinsics off.
pub const CLAW_OFF_CENTRE: u32 = 512;
/// The sheet's witness placed the claw (`sheet_position_mm`; in a snapped claw, `sheet_tube_*`):
/// an absolute registration of the sheet stood for the frame.
pub const CLAW_SHEET_PLACED: u32 = 1024;
/// The sheet's witness puts the claw in the tube the markers do.
pub const CLAW_SHEET_AGREES: u32 = 2048;
/// The sheet's witness puts the claw in another tube: review it.
pub const CLAW_SHEET_DISAGREES: u32 = 4096;
/// Its marker was found off its claw (knocked on its mount) while the claw stood in a known
/// tube: the estimate is taken through that offset, and the claw is for review.
pub const CLAW_MARKER_OFFSET: u32 = 8192;

/// `ClawEstimates::events` and `SnappedClaws::events` bits.
pub const EVENT_CYCLE_COMPLETE: u32 = 1;
pub const EVENT_CYCLE_STARTED: u32 = 2;

/// How a claw's position was estimated (`ClawEstimates::method`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClawMethod {
    /// The paper's: the marker's own pose (PnP) taken into the world.
    MarkerPose = 1,
    /// Rays through the corners intersected with the known marker plane.
    Plane = 2,
}

/// One claw's position on the tube sheet at one frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/ClawObservation/v2")]
pub struct ClawObservation {
    pub claw: u32,
    pub marker_id: u32,
    /// `CLAW_SEEN`, `CLAW_ANCHORED`.
    pub claw_flags: u32,
    pub reserved: u32,
    /// Claw axis on the tube sheet, mm (valid when `CLAW_SEEN`).
    pub position_mm: [f64; 2],
    /// Covariance of `position_mm`: xx, xy, yy, mm².
    pub covariance_mm2: [f64; 3],
    /// Marker yaw on the sheet, rad.
    pub yaw_rad: f64,
    /// RMS reprojection error of the marker's corners, px.
    pub rms_px: f64,
    /// The claw axis as the sheet stage's `camera_from_world` and the same marker put it, mm
    /// (valid with `CLAW_SHEET_PLACED`): the second witness, independent of the install entry.
    pub sheet_position_mm: [f64; 2],
}

/// Every claw's position at one frame (the `claw_estimates` topic), one message per frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/ClawEstimates/v2")]
pub struct ClawEstimates {
    pub sequence: u64,
    pub capture_time_ns: u64,
    pub flags: u32,
    /// Crawl cycle (0: install).
    pub cycle: u32,
    /// `EVENT_*` bits of this frame.
    pub events: u32,
    /// A `ClawMethod` value.
    pub method: u32,
    /// `CameraExtrinsics::version` the estimates were made with (0: none yet, no estimates).
    pub extrinsics_version: u32,
    pub claw_count: u32,
    pub claws: [ClawObservation; MAX_CLAWS],
}

impl ClawEstimates {
    pub fn claws(&self) -> &[ClawObservation] {
        &self.claws[..(self.claw_count as usize).min(MAX_CLAWS)]
    }
}

impl_message!(ClawEstimates, "claw_estimates", PER_FRAME_QOS, counts { claw_count <= MAX_CLAWS });

/// Why the extrinsics changed (`CameraExtrinsics::reason`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExtrinsicsReason {
    /// No extrinsics yet: waiting for the install entry or for three of its claws' markers.
    Waiting = 0,
    /// Solved from the operator's install entry.
    Install = 1,
    /// Re-solved from the snapped claws when a cycle completed.
    DynamicUpdate = 2,
    /// The camera moved while the robot stood: re-solved from the last snapped claws.
    CameraMoved = 3,
    /// A restarted stage took up its last published extrinsics.
    Resumed = 4,
}

impl ExtrinsicsReason {
    pub fn from_u32(value: u32) -> Option<Self> {
        [
            Self::Waiting,
            Self::Install,
            Self::DynamicUpdate,
            Self::CameraMoved,
            Self::Resumed,
        ]
        .into_iter()
        .find(|r| *r as u32 == value)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Waiting => "waiting",
            Self::Install => "install",
            Self::DynamicUpdate => "dynamic_update",
            Self::CameraMoved => "camera_moved",
            Self::Resumed => "resumed",
        }
    }
}

/// The camera's extrinsics (the `extrinsics` topic, latched): sent on every change.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/CameraExtrinsics/v1")]
pub struct CameraExtrinsics {
    /// The frame whose markers gave this solution.
    pub sequence: u64,
    pub capture_time_ns: u64,
    pub flags: u32,
    /// Increases with every new solution; 0 while there is none.
    pub version: u32,
    /// An `ExtrinsicsReason` value.
    pub reason: u32,
    /// Markers (claws) the solution used.
    pub points_used: u32,
    /// While waiting: bit `claw - 1` for each install claw whose marker the frame lacked.
    pub missing_claws_mask: u32,
    pub reserved: u32,
    /// RMS corner reprojection error of the solution, px.
    pub rms_px: f64,
    /// `camera_from_world` as OpenCV rvec / tvec (world: tube sheet, mm).
    pub camera_rvec: [f64; 3],
    pub camera_tvec_mm: [f64; 3],
    /// The camera centre in the world, mm.
    pub camera_position_mm: [f64; 3],
}

impl_message!(CameraExtrinsics, "extrinsics", LATCHED_QOS);

/// Outcome of the four-claw consistency check (`SnappedClaws::verdict`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Not checked at this frame (no cycle completed).
    NotChecked = 0,
    Consistent = 1,
    /// One claw disagreed with three that agree: corrected and flagged for review.
    Corrected = 2,
    /// Disagreement without a majority of three: flagged, nothing corrected.
    Ambiguous = 3,
    /// Fewer than two claws seen: nothing to compare.
    TooFew = 4,
}

impl Verdict {
    pub fn from_u32(value: u32) -> Option<Self> {
        [
            Self::NotChecked,
            Self::Consistent,
            Self::Corrected,
            Self::Ambiguous,
            Self::TooFew,
        ]
        .into_iter()
        .find(|v| *v as u32 == value)
    }
}

/// One claw after snapping.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/SnappedClaw/v2")]
pub struct SnappedClaw {
    pub claw: u32,
    /// `CLAW_*` bits.
    pub claw_flags: u32,
    /// The tube (valid with `CLAW_SNAPPED`), after any correction.
    pub tube_row: i32,
    pub tube_col: i32,
    /// The estimate before snapping, mm.
    pub measured_mm: [f64; 2],
    /// Centre of `tube_row`, `tube_col`, mm.
    pub snapped_mm: [f64; 2],
    /// From the estimate to the nearest tube centre (before any correction), mm.
    pub distance_mm: f64,
    /// How much closer the nearest tube is than the second nearest, mm.
    pub margin_mm: f64,
    /// The estimate's standard deviation along its worst direction, mm.
    pub sigma_mm: f64,
    /// The tube the sheet's witness puts the claw in (valid with `CLAW_SHEET_PLACED`).
    pub sheet_tube_row: i32,
    pub sheet_tube_col: i32,
}

/// Every anchored, seen claw's tube at one frame (the `snapped_claws` topic), one per frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/SnappedClaws/v2")]
pub struct SnappedClaws {
    pub sequence: u64,
    pub capture_time_ns: u64,
    pub flags: u32,
    pub cycle: u32,
    /// `EVENT_*` bits of this frame.
    pub events: u32,
    /// A `Verdict` value (checked when a cycle completes).
    pub verdict: u32,
    pub claw_count: u32,
    pub reserved: u32,
    pub claws: [SnappedClaw; MAX_CLAWS],
}

impl SnappedClaws {
    pub fn claws(&self) -> &[SnappedClaw] {
        &self.claws[..(self.claw_count as usize).min(MAX_CLAWS)]
    }
}

impl_message!(SnappedClaws, "snapped_claws", PER_FRAME_QOS, counts { claw_count <= MAX_CLAWS });

/// Where the robot's pose comes from (`RobotPose::pose_source`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseSource {
    /// No pose yet (no extrinsics, nothing known).
    None = 0,
    /// Every anchored claw's tube seen at this frame.
    Vision = 1,
    /// Some claws seen, the others from the kinematics.
    VisionAndKinematics = 2,
    /// No marker seen: the vision fix is missing; the pose comes from the kinematics alone.
    KinematicsOnly = 3,
}

impl PoseSource {
    pub fn from_u32(value: u32) -> Option<Self> {
        [
            Self::None,
            Self::Vision,
            Self::VisionAndKinematics,
            Self::KinematicsOnly,
        ]
        .into_iter()
        .find(|v| *v as u32 == value)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Vision => "vision",
            Self::VisionAndKinematics => "vision+kinematics",
            Self::KinematicsOnly => "kinematics_only",
        }
    }
}

/// One claw in the fused pose.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/PoseClaw/v1")]
pub struct PoseClaw {
    pub claw: u32,
    /// `CLAW_ANCHORED`, `CLAW_SNAPPED` (tube known), `CLAW_FROM_VISION`,
    /// `CLAW_FROM_KINEMATICS`, `CLAW_NEEDS_REVIEW`.
    pub claw_flags: u32,
    /// The tube the claw stands in (valid with `CLAW_SNAPPED`).
    pub tube_row: i32,
    pub tube_col: i32,
    /// The claw axis, mm.
    pub x_mm: f64,
    pub y_mm: f64,
}

/// A probe guide tube and the tube it faces.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/GuideTube/v1")]
pub struct GuideTube {
    pub tube_row: i32,
    pub tube_col: i32,
    /// The guide's axis on the sheet, mm.
    pub x_mm: f64,
    pub y_mm: f64,
    /// From the guide's axis to the centre of the tube it faces, mm.
    pub misalignment_mm: f64,
}

/// `RobotPose::flags`: the controller's joint state did not cover this frame (it is down or
/// late): no kinematics, so no body, guides or claws placed by them; the claws seen are in
/// their snapped tubes.
pub const POSE_FLAG_NO_KINEMATICS: u32 = 2;

/// The robot on the tube sheet at one frame (the `robot_pose` topic): for other robot processes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/RobotPose/v1")]
pub struct RobotPose {
    pub sequence: u64,
    pub capture_time_ns: u64,
    pub flags: u32,
    pub cycle: u32,
    /// A `PoseSource` value.
    pub pose_source: u32,
    /// Claws whose tube was seen at this frame.
    pub vision_claws: u32,
    /// Bit `claw - 1`: the claw's tube awaits an operator's review.
    pub review_mask: u32,
    /// 1 when the arm and both guides stay inside the tube field.
    pub arm_inside_field: u32,
    /// 1 when the guides' tubes are valid.
    pub guides_valid: u32,
    pub claw_count: u32,
    /// Body centre on the sheet, mm, and heading (body x from world x), rad.
    pub body_x_mm: f64,
    pub body_y_mm: f64,
    pub body_heading_rad: f64,
    /// RMS misfit of the legs' kinematics to the anchored claws' tubes, mm.
    pub fit_rms_mm: f64,
    pub claws: [PoseClaw; MAX_LEGS],
    pub guides: [GuideTube; 2],
}

impl_message!(RobotPose, "robot_pose", PER_FRAME_QOS, counts { claw_count <= MAX_LEGS });

/// One claw's tube as the operator counted it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/InstallClaw/v1")]
pub struct InstallClaw {
    pub claw: u32,
    pub reserved: u32,
    pub tube_row: i32,
    pub tube_col: i32,
}

/// The operator's install entry (the `install` topic): each claw's tube, sent by
/// `sgloc calibrate RUN --claw N=ROW,COL ...`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/InstallEntry/v1")]
pub struct InstallEntry {
    /// Not a frame: 0.
    pub sequence: u64,
    /// When the entry was made, ns since the Unix epoch.
    pub capture_time_ns: u64,
    pub flags: u32,
    pub claw_count: u32,
    pub claws: [InstallClaw; MAX_CLAWS],
}

impl InstallEntry {
    pub fn claws(&self) -> &[InstallClaw] {
        &self.claws[..(self.claw_count as usize).min(MAX_CLAWS)]
    }
}

impl_message!(InstallEntry, "install_entry", LATCHED_QOS, counts { claw_count <= MAX_CLAWS });

// ---------------------------------------------------------------------------------------------
// The tube sheet as a second witness

/// How far the sheet stage could place the camera (`SheetRegistration::state`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SheetState {
    /// No lattice of tube openings in view (or too few openings to fit one).
    NotInView = 0,
    /// The lattice is fitted but its place on the sheet is not unique: the view holds no
    /// outline, lane, plug or missing tube that tells one placement from another.
    Relative = 1,
    /// The lattice is registered on the site's sheet: one placement explains the view clearly
    /// better than any other.
    Absolute = 2,
}

impl SheetState {
    pub fn from_u32(value: u32) -> Option<Self> {
        [Self::NotInView, Self::Relative, Self::Absolute]
            .into_iter()
            .find(|s| *s as u32 == value)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::NotInView => "not_in_view",
            Self::Relative => "relative",
            Self::Absolute => "absolute",
        }
    }
}

/// `SheetRegistration::margin_cells` when no other placement fits at all.
pub const SHEET_MARGIN_UNBOUNDED: u32 = u32::MAX;

/// `SheetRegistration::flags`: the openings fit the camera's projection of the lattice (within
/// the stage's `max_fit_rms_px`), so the pose is the camera's, up to the placement when only
/// relative. Without it the pose is not to be used (another camera's calibration, a bad lens
/// model).
pub const SHEET_FLAG_FITS: u32 = 2;

/// The camera placed on the tube sheet from the tube openings it sees (the `sheet` topic,
/// latched): the sheet stage's answer for one frame, independent of the markers and of the
/// operator's install entry.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/SheetRegistration/v1")]
pub struct SheetRegistration {
    /// The frame the openings were found in.
    pub sequence: u64,
    pub capture_time_ns: u64,
    pub flags: u32,
    /// A `SheetState` value.
    pub state: u32,
    /// Dark, round blobs the size of a tube opening.
    pub openings_found: u32,
    /// Openings on the fitted lattice (the points of the pose fit).
    pub openings_matched: u32,
    /// Cells seen without an opening (cladding or a plug): what tells placements apart.
    pub informative_cells: u32,
    /// Cells the registered placement does not explain.
    pub unexplained_cells: u32,
    /// How many more cells the runner-up placement fails to explain
    /// (`SHEET_MARGIN_UNBOUNDED`: no other placement fits).
    pub margin_cells: u32,
    /// The lattice's turn on the sheet, in steps of 60° (triangular) or 90° (square).
    pub lattice_turn: u32,
    /// RMS reprojection error of the matched openings, px.
    pub rms_px: f64,
    /// `camera_from_world` as OpenCV rvec / tvec (world: tube sheet, mm); valid when `state`
    /// is `Absolute`. When `Relative` (with `SHEET_FLAG_FITS`) it places the camera on the best
    /// placement, which is one of several.
    pub camera_rvec: [f64; 3],
    pub camera_tvec_mm: [f64; 3],
    /// The camera centre in the world, mm.
    pub camera_position_mm: [f64; 3],
    /// Covariance of `camera_from_world`'s update (ω rad, v mm; left-composed as the LM's),
    /// the upper triangle of the 6x6 row by row (21 values), for the matched openings' fit
    /// residual.
    pub covariance: [f64; 21],
    /// How long the frame took the sheet stage, ns.
    pub duration_ns: u64,
}

impl_message!(SheetRegistration, "sheet_registration", LATCHED_QOS);

/// `InstallEntry::flags`: take each claw's tube from the sheet's registration (the entry lists
/// no claws).
pub const INSTALL_FROM_SHEET: u32 = 2;
/// `InstallEntry::flags`: only say what the entry would install (an `InstallCheck` comes
/// back); nothing is installed.
pub const INSTALL_DRY_RUN: u32 = 4;

/// What became of an install entry (`InstallCheck::verdict`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InstallVerdict {
    /// Installed, every claw's tube confirmed by the sheet.
    Verified = 1,
    /// Installed, but the sheet could not confirm it (its registration only relative, or no
    /// sheet stage): the run's tubes rest on the entry alone.
    Unverified = 2,
    /// Refused: a claw's entered tube is not the tube the sheet sees it in.
    RefusedBySheet = 3,
    /// Refused: the markers do not fit the entered tubes (a solve residual far above the
    /// corner noise).
    RefusedResidual = 4,
    /// A dry run: the tubes the sheet sees the claws in (nothing installed).
    Proposed = 5,
    /// An install from the sheet that the sheet cannot give (its registration is not absolute,
    /// or too few claws' markers are seen): nothing installed.
    SheetCannotSay = 6,
    /// Refused: the entered tubes do not hold the robot's claw pattern (a claw off the tube
    /// the others put it in, or no three that agree). Needs neither the sheet nor the markers.
    RefusedByPattern = 7,
}

impl InstallVerdict {
    pub fn from_u32(value: u32) -> Option<Self> {
        [
            Self::Verified,
            Self::Unverified,
            Self::RefusedBySheet,
            Self::RefusedResidual,
            Self::Proposed,
            Self::SheetCannotSay,
            Self::RefusedByPattern,
        ]
        .into_iter()
        .find(|v| *v as u32 == value)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Verified => "verified",
            Self::Unverified => "unverified",
            Self::RefusedBySheet => "refused_by_sheet",
            Self::RefusedResidual => "refused_residual",
            Self::Proposed => "proposed",
            Self::SheetCannotSay => "sheet_cannot_say",
            Self::RefusedByPattern => "refused_by_pattern",
        }
    }

    /// Whether the entry was installed.
    pub fn installed(self) -> bool {
        matches!(self, Self::Verified | Self::Unverified)
    }
}

/// `InstallCheckClaw::flags`: the claw's marker was seen in the install frame.
pub const INSTALL_CLAW_SEEN: u32 = 1;
/// The sheet sees the claw in its entered tube.
pub const INSTALL_CLAW_AGREES: u32 = 2;
/// The sheet sees the claw in another tube (`sheet_row`, `sheet_col`).
pub const INSTALL_CLAW_DISAGREES: u32 = 4;
/// The claw whose marker fits the entry worst.
pub const INSTALL_CLAW_WORST_FIT: u32 = 8;
/// The entry gave this claw a tube (`entered_row`, `entered_col`).
pub const INSTALL_CLAW_ENTERED: u32 = 16;
/// The sheet places the claw in `sheet_row`, `sheet_col`.
pub const INSTALL_CLAW_PLACED: u32 = 32;
/// The entered tube is off the robot's claw pattern as the other entered claws place it.
pub const INSTALL_CLAW_OFF_PATTERN: u32 = 64;
/// The other entered claws' pattern puts this claw in `pattern_row`, `pattern_col`.
pub const INSTALL_CLAW_PATTERN_PLACED: u32 = 128;

/// One claw of an install check: the tube entered and the tube the sheet sees it in.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/InstallCheckClaw/v2")]
pub struct InstallCheckClaw {
    pub claw: u32,
    /// `INSTALL_CLAW_*` bits.
    pub flags: u32,
    pub entered_row: i32,
    pub entered_col: i32,
    /// Valid with `INSTALL_CLAW_PLACED`.
    pub sheet_row: i32,
    pub sheet_col: i32,
    /// Valid with `INSTALL_CLAW_PATTERN_PLACED`.
    pub pattern_row: i32,
    pub pattern_col: i32,
    /// RMS reprojection error of the claw's marker under the solve from the entry, px (0 when
    /// not solved).
    pub marker_rms_px: f64,
}

/// The extrinsics stage's answer to an install entry (the `install_check` topic, latched):
/// installed or refused, and each claw's entered and seen tube.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("sgloc/InstallCheck/v2")]
pub struct InstallCheck {
    /// The frame the entry was checked on.
    pub sequence: u64,
    pub capture_time_ns: u64,
    pub flags: u32,
    /// An `InstallVerdict` value.
    pub verdict: u32,
    pub claw_count: u32,
    /// The sheet's `SheetState` at the check.
    pub sheet_state: u32,
    /// 1 when every claw seen is off by the same step: the whole pattern moved (`shift_rows`,
    /// `shift_cols`: the entry minus the sheet).
    pub pattern_shifted: u32,
    pub shift_rows: i32,
    pub shift_cols: i32,
    pub reserved: u32,
    /// RMS corner reprojection error of the solve from the entry, px (0 when not solved).
    pub rms_px: f64,
    pub claws: [InstallCheckClaw; MAX_CLAWS],
}

impl InstallCheck {
    pub fn claws(&self) -> &[InstallCheckClaw] {
        &self.claws[..(self.claw_count as usize).min(MAX_CLAWS)]
    }
}

impl_message!(InstallCheck, "install_check", LATCHED_QOS, counts { claw_count <= MAX_CLAWS });

/// Suffix of the event service paired with each pub/sub service.
pub const EVENT_SUFFIX: &str = "/event";

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    // The C header and other-language readers depend on these exact layouts.
    #[test]
    fn frame_header_layout_is_stable() {
        assert_eq!(size_of::<FrameHeader>(), 48);
        assert_eq!(size_of::<SampleStamp>(), 8);
        assert_eq!(align_of::<FrameHeader>(), 8);
        assert_eq!(offset_of!(FrameHeader, capture_time_ns), 8);
        assert_eq!(offset_of!(FrameHeader, published_ns), 16);
        assert_eq!(offset_of!(FrameHeader, width_px), 24);
        assert_eq!(offset_of!(FrameHeader, flags), 44);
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
        assert_eq!(
            size_of::<JointState>(),
            8 * 2 + 4 * 4 + 4 * 12 + 4 * 3 + 4 + 8 * 12 + 8 * 3
        );
        assert_eq!(offset_of!(JointState, leg_joints_rad) % 8, 0);
        assert_eq!(size_of::<GaitEvent>(), 8 * 2 + 4 * 4 + 16);
        assert_eq!(size_of::<TruthClaw>(), 4 * 6 + 16);
        assert_eq!(size_of::<TruthMarker>(), 8 + 64 + 8);
        assert_eq!(offset_of!(GroundTruth, camera_rvec), 40);
    }

    #[test]
    fn localisation_messages_have_no_padding_holes() {
        assert_eq!(size_of::<ClawObservation>(), 16 + 8 * 9);
        assert_eq!(size_of::<ClawEstimates>(), 40 + 88 * MAX_CLAWS);
        assert_eq!(size_of::<CameraExtrinsics>(), 40 + 8 + 72);
        assert_eq!(size_of::<SnappedClaw>(), 16 + 8 * 8);
        assert_eq!(size_of::<SnappedClaws>(), 40 + 80 * MAX_CLAWS);
        assert_eq!(size_of::<PoseClaw>(), 32);
        assert_eq!(size_of::<GuideTube>(), 32);
        assert_eq!(size_of::<RobotPose>(), 48 + 32 + 32 * MAX_LEGS + 64);
        assert_eq!(size_of::<InstallEntry>(), 24 + 16 * MAX_CLAWS);
        assert_eq!(size_of::<SheetRegistration>(), 48 + 8 + 72 + 8 * 21 + 8);
        assert_eq!(SheetState::from_u32(2), Some(SheetState::Absolute));
        assert_eq!(size_of::<InstallCheckClaw>(), 4 * 8 + 8);
        assert_eq!(size_of::<InstallCheck>(), 48 + 8 + 40 * MAX_CLAWS);
        assert_eq!(
            InstallVerdict::from_u32(7),
            Some(InstallVerdict::RefusedByPattern)
        );
        assert_eq!(
            InstallVerdict::from_u32(3),
            Some(InstallVerdict::RefusedBySheet)
        );
        assert_eq!(
            ExtrinsicsReason::from_u32(3),
            Some(ExtrinsicsReason::CameraMoved)
        );
        assert_eq!(Verdict::from_u32(2), Some(Verdict::Corrected));
        assert_eq!(
            PoseSource::from_u32(3).map(PoseSource::name),
            Some("kinematics_only")
        );
    }

    #[test]
    fn type_names_are_versioned() {
        assert_eq!(type_name_of::<FrameHeader>(), "sgloc/FrameHeader/v2");
        assert_eq!(type_name_of::<SampleStamp>(), "sgloc/SampleStamp/v1");
        assert_eq!(
            type_name_of::<MarkerDetections>(),
            "sgloc/MarkerDetections/v1"
        );
        assert_eq!(type_name_of::<JointState>(), "sgloc/JointState/v3");
        assert_eq!(type_name_of::<RobotPose>(), "sgloc/RobotPose/v1");
        assert_eq!(type_name_of::<GaitEvent>(), "sgloc/GaitEvent/v2");
        assert_eq!(type_name_of::<GroundTruth>(), "sgloc/GroundTruth/v1");
        assert_eq!(
            type_name_of::<SheetRegistration>(),
            "sgloc/SheetRegistration/v1"
        );
    }

    #[test]
    fn markers_slice_is_bounded_by_capacity() {
        // Corrupt counts from a foreign writer.
        let detections = MarkerDetections {
            marker_count: 99,
            ..Default::default()
        };
        assert_eq!(detections.markers().len(), MAX_MARKERS);
        let truth = GroundTruth {
            claw_count: 1000,
            ..Default::default()
        };
        assert_eq!(truth.claws().len(), MAX_TRUTH_CLAWS);
        // ... and such a message is refused by its readers.
        assert_eq!(
            detections.check(),
            Err(OverCapacity {
                field: "marker_count",
                count: 99,
                capacity: MAX_MARKERS
            })
        );
        assert!(detections
            .check()
            .unwrap_err()
            .to_string()
            .contains("marker_count = 99"));
        assert!(truth.check().is_err());
        assert!(JointState {
            joints_per_leg: 4,
            ..Default::default()
        }
        .check()
        .is_err());
        assert!(MarkerDetections {
            marker_count: MAX_MARKERS as u32,
            ..Default::default()
        }
        .check()
        .is_ok());
        assert!(GaitEvent::default().check().is_ok());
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
            assert!(
                (back - angle).abs() <= step / 2.0 + 1e-12,
                "{angle} -> {back}"
            );
        }
        assert_eq!(rad_to_encoder_counts(-step), ENCODER_COUNTS_PER_TURN - 1);
        assert_eq!(
            GaitEventKind::from_u32(4),
            Some(GaitEventKind::CycleComplete)
        );
        assert_eq!(
            CrawlPhase::from_u32(5).map(CrawlPhase::name),
            Some("settled")
        );
        assert!(CrawlPhase::ALL
            .iter()
            .all(|p| CrawlPhase::from_name(p.name()) == Some(*p)));
    }
}
