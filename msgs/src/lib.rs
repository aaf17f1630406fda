//! The message contract between sgloc stages.
//!
//! Every payload here is `#[repr(C)]`, fixed size and free of pointers, so it can live in
//! iceoryx2 shared memory and be read in place by processes written in other languages
//! (`include/sgloc_msgs.h` is generated from this file; a test fails when it is stale).
//!
//! Conventions:
//! * every message carries the capture frame's `sequence` and `capture_time_ns`, so all stages'
//!   logs line up on one timeline;
//! * units are in field names (`_px`, `_ns`, `_mm`, `_bytes`);
//! * type names are versioned (`sgloc/<Name>/v<N>`): a layout change bumps the version so a
//!   stale peer fails to connect instead of misreading memory.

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

/// `FrameHeader::flags` bit: the source has no more frames. A frame with this flag carries no
/// pixels (`width_px == height_px == 0`); each stage passes it on downstream and then exits.
pub const FRAME_FLAG_END_OF_STREAM: u32 = 1;

/// User header of the `frames` topic; the payload is the pixel bytes as a `[u8]` slice of
/// `stride_bytes * height_px` bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("sgloc/FrameHeader/v1")]
pub struct FrameHeader {
    /// Frame number assigned by the capture stage, starting at 0, one per frame read.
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
    pub fn is_end_of_stream(&self) -> bool {
        self.flags & FRAME_FLAG_END_OF_STREAM != 0
    }

    /// Number of payload bytes a frame with this header must carry.
    pub fn payload_len_bytes(&self) -> usize {
        self.stride_bytes as usize * self.height_px as usize
    }
}

/// Most markers one `MarkerDetections` message carries.
pub const MAX_MARKERS: usize = 16;

/// One detected robot marker.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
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
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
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
    pub const fn empty() -> Self {
        Self {
            sequence: 0,
            capture_time_ns: 0,
            detect_duration_ns: 0,
            camera_id: 0,
            flags: 0,
            marker_count: 0,
            foreign_marker_count: 0,
            markers: [MarkerDetection { marker_id: 0, reserved: 0, corners_px: [[0.0; 2]; 4] };
                MAX_MARKERS],
        }
    }

    pub fn markers(&self) -> &[MarkerDetection] {
        &self.markers[..(self.marker_count as usize).min(MAX_MARKERS)]
    }

    pub fn is_end_of_stream(&self) -> bool {
        self.flags & FRAME_FLAG_END_OF_STREAM != 0
    }
}

/// What a topic carries; the runtime checks a stage's ports against it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PayloadKind {
    /// `FrameHeader` user header over a `[u8]` pixel slice.
    Frame,
    /// A `MarkerDetections` value.
    MarkerDetections,
}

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

/// A topic kind: its payload and QoS. The service name comes from `pipeline.toml`, so two
/// pipelines (or two cameras) can run side by side; the event service that wakes readers is
/// the same name with `EVENT_SUFFIX`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicKind {
    pub name: &'static str,
    pub payload: PayloadKind,
    pub qos: TopicQos,
}

/// Frames: a few in flight, old ones overwritten so a slow reader sees the newest image.
/// Two publishers: a restarted capture may briefly overlap its dead predecessor.
pub const FRAMES: TopicKind = TopicKind {
    name: "frames",
    payload: PayloadKind::Frame,
    qos: TopicQos {
        history_size: 0,
        subscriber_buffer: 4,
        max_publishers: 2,
        max_subscribers: 8,
        safe_overflow: true,
    },
};

/// Marker detections: small, so a deeper buffer keeps every frame's result.
pub const MARKER_DETECTIONS: TopicKind = TopicKind {
    name: "marker_detections",
    payload: PayloadKind::MarkerDetections,
    qos: TopicQos {
        history_size: 0,
        subscriber_buffer: 64,
        max_publishers: 2,
        max_subscribers: 8,
        safe_overflow: true,
    },
};

/// Every topic kind, for lookup by the name used in `pipeline.toml`.
pub const TOPIC_KINDS: &[TopicKind] = &[FRAMES, MARKER_DETECTIONS];

pub fn topic_kind(name: &str) -> Option<&'static TopicKind> {
    TOPIC_KINDS.iter().find(|kind| kind.name == name)
}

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
    fn type_names_are_versioned() {
        unsafe {
            assert_eq!(<FrameHeader as ZeroCopySend>::type_name(), "sgloc/FrameHeader/v1");
            assert_eq!(
                <MarkerDetections as ZeroCopySend>::type_name(),
                "sgloc/MarkerDetections/v1"
            );
        }
    }

    #[test]
    fn markers_slice_is_bounded_by_capacity() {
        let mut detections = MarkerDetections::empty();
        detections.marker_count = 99; // a corrupt count from a foreign writer
        assert_eq!(detections.markers().len(), MAX_MARKERS);
    }

    #[test]
    fn topic_lookup() {
        assert_eq!(topic_kind("frames"), Some(&FRAMES));
        assert_eq!(topic_kind("nope"), None);
        assert_eq!(PixelFormat::from_u32(2), Some(PixelFormat::Bgr8));
        assert_eq!(PixelFormat::from_u32(7), None);
    }
}
