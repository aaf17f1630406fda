//! A live stream's frames on the host's clock. A stream stamps each frame on its own clock (an
//! RTP stream's presentation time, a V4L2 buffer's timestamp, read through OpenCV as the
//! frame's position in ms). The fastest frame of a window is the one least delayed by the
//! network and the decoder, so the smallest `arrival - stream time` over the window is the
//! offset between the two clocks plus the transport's floor; `latency_ms` (the camera's own
//! exposure-to-send latency, which no receiver can see) is taken off. A frame's stamp so has
//! the stream's spacing, not the jitter of its arrival.
//!
//! Right after connecting, a receiver reads a backlog (FFmpeg probes a second of stream before
//! its first frame): those frames come faster than the stream's spacing, each later than it
//! was exposed by an amount not known until the backlog is read. They are the connection's
//! `Backlog` until a frame is about as late as the one before it (the live edge).

use std::collections::VecDeque;

/// Frames the floor is taken over (10 s at 25 frames/s): long enough to hold a quick frame,
/// short enough to follow the drift of the camera's clock.
const WINDOW: usize = 250;
/// A stream time that goes back further than this, or forward further than `JUMP_FORWARD_NS`,
/// is a new stream (the camera restarted): the estimate starts again.
const JUMP_BACK_NS: i64 = 1_000_000_000;
const JUMP_FORWARD_NS: i64 = 10_000_000_000;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stamp {
    /// From the stream's clock.
    Stream(u64),
    /// The frame has no stream time: stamped at its arrival.
    Arrival(u64),
    /// The frame's stream time does not move on from the last one's (a frame delivered again,
    /// or out of order): not to be sent, as its exposure is an earlier frame's at best.
    Repeated,
    /// Read from the backlog after connecting: its exposure is not known (not to be sent).
    Backlog,
}

impl Stamp {
    pub fn ns(self) -> u64 {
        match self {
            Stamp::Stream(t) | Stamp::Arrival(t) => t,
            Stamp::Backlog | Stamp::Repeated => 0,
        }
    }
}

pub struct StreamClock {
    latency_ns: i64,
    /// (index, arrival - stream time), increasing in the second: the window's minimum first.
    floor: VecDeque<(u64, i64)>,
    index: u64,
    last_stream_ns: Option<i64>,
    /// The live edge reached since the last (re)connection.
    live: bool,
    /// New streams seen (reconnections, camera restarts).
    pub restarts: u64,
}

impl StreamClock {
    pub fn new(latency_ms: f64) -> Self {
        Self {
            latency_ns: (latency_ms * 1e6) as i64,
            floor: VecDeque::new(),
            index: 0,
            last_stream_ns: None,
            live: false,
            restarts: 0,
        }
    }

    /// The stream was (re)opened: its clock starts anew.
    pub fn reset(&mut self) {
        self.floor.clear();
        self.last_stream_ns = None;
        self.live = false;
    }

    /// The exposure of a frame that arrived at `arrival_ns` (host, ns since the Unix epoch)
    /// with stream time `stream_ms` (None: the source has none).
    pub fn stamp(&mut self, stream_ms: Option<f64>, arrival_ns: u64) -> Stamp {
        let Some(ms) = stream_ms.filter(|ms| ms.is_finite()) else {
            return Stamp::Arrival(arrival_ns);
        };
        let t = (ms * 1e6).round() as i64;
        if let Some(last) = self.last_stream_ns {
            if t <= last - JUMP_BACK_NS || t > last + JUMP_FORWARD_NS {
                self.reset();
                self.restarts += 1;
            } else if t <= last {
                // Stamped at its arrival it would go out later than it was exposed, and its
                // markers joined to the robot's state of another moment.
                return Stamp::Repeated;
            }
        }
        let offset = arrival_ns as i64 - t;
        // In a backlog each frame is less late than the last (it is read faster than the
        // stream's spacing); at the live edge the lateness stops falling. A decode's own time
        // cannot pass for that, as a gap between arrivals could.
        if let (false, Some(last), Some((_, floor))) =
            (self.live, self.last_stream_ns, self.floor.front())
        {
            self.live = offset >= floor - (t - last) / 4;
        }
        self.last_stream_ns = Some(t);
        self.index += 1;
        while self.floor.back().is_some_and(|(_, o)| *o >= offset) {
            self.floor.pop_back();
        }
        self.floor.push_back((self.index, offset));
        while self
            .floor
            .front()
            .is_some_and(|(i, _)| *i + (WINDOW as u64) <= self.index)
        {
            self.floor.pop_front();
        }
        if !self.live {
            return Stamp::Backlog;
        }
        let floor = self.floor.front().expect("just pushed").1;
        Stamp::Stream((t + floor - self.latency_ns).max(0) as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// Frames 40 ms apart on the stream's clock, arriving 20-60 ms late with jitter (one
    /// quick frame among them): stamped at the stream's spacing, the quick frame's delay off.
    #[test]
    fn stamps_follow_the_stream_spacing_not_the_arrival_jitter() {
        let mut clock = StreamClock::new(5.0);
        let epoch = 1_700_000_000_000 * MS;
        let delays_ms = [30, 35, 20, 50, 41, 58, 33, 47];
        let mut stamps = Vec::new();
        for (k, d) in delays_ms.iter().enumerate() {
            let exposure = epoch + k as u64 * 40 * MS;
            // The stream's clock starts at 123 s of its own.
            stamps.push(clock.stamp(Some(123_000.0 + k as f64 * 40.0), exposure + d * MS));
        }
        // From the quickest frame on (the third), each stamp is its exposure plus the floor
        // (20 ms) less the latency (5 ms).
        assert_eq!(stamps[0], Stamp::Backlog, "the first frame of a connection");
        for (k, s) in stamps.iter().enumerate().skip(2) {
            assert_eq!(
                *s,
                Stamp::Stream(epoch + k as u64 * 40 * MS + 15 * MS),
                "frame {k}"
            );
        }
        // Before it, the floor was not known yet: later, never earlier.
        assert_eq!(stamps[1], Stamp::Stream(epoch + 40 * MS + 25 * MS));
    }

    /// A second of stream read at once after connecting, then frames at the stream's rate:
    /// the backlog is not stamped, the first live frame is, at its exposure.
    #[test]
    fn the_backlog_after_connecting_is_not_stamped() {
        let mut clock = StreamClock::new(0.0);
        let e0 = 10_000 * MS;
        for k in 0..29u64 {
            // Exposed at k * 40 ms; frames 0..27 read 4 ms apart a second after the stream
            // began, frame 28 at 5 ms after its exposure but only 17 ms after frame 27.
            let arrival = if k < 28 {
                e0 + 1000 * MS + k * 4 * MS
            } else {
                e0 + k * 40 * MS + 5 * MS
            };
            assert_eq!(
                clock.stamp(Some(k as f64 * 40.0), arrival),
                Stamp::Backlog,
                "frame {k}"
            );
        }
        let live = clock.stamp(Some(29.0 * 40.0), e0 + 29 * 40 * MS + 5 * MS);
        assert_eq!(live, Stamp::Stream(e0 + 29 * 40 * MS + 5 * MS));
    }

    #[test]
    fn a_repeated_frame_is_not_sent_and_a_new_stream_starts_over() {
        let mut clock = StreamClock::new(0.0);
        assert_eq!(clock.stamp(Some(1000.0), 10_000 * MS), Stamp::Backlog);
        assert!(matches!(
            clock.stamp(Some(1040.0), 10_040 * MS),
            Stamp::Stream(_)
        ));
        assert_eq!(clock.stamp(Some(1040.0), 10_050 * MS), Stamp::Repeated);
        assert_eq!(
            clock.stamp(Some(1020.0), 10_055 * MS),
            Stamp::Repeated,
            "out of order"
        );
        assert_eq!(clock.stamp(None, 10_060 * MS), Stamp::Arrival(10_060 * MS));
        // The camera restarted: its clock from 0 again, and a new floor.
        assert_eq!(clock.stamp(Some(0.0), 20_000 * MS), Stamp::Backlog);
        assert_eq!(clock.restarts, 1);
        assert_eq!(
            clock.stamp(Some(40.0), 20_030 * MS),
            Stamp::Stream(20_030 * MS)
        );
    }

    #[test]
    fn the_floor_forgets_a_quick_frame_once_it_leaves_the_window() {
        let mut clock = StreamClock::new(0.0);
        clock.stamp(Some(-40.0), 0);
        clock.stamp(Some(0.0), 5 * MS);
        for k in 1..=WINDOW as u64 {
            clock.stamp(Some(k as f64 * 40.0), k * 40 * MS + 30 * MS);
        }
        let k = WINDOW as u64 + 1;
        assert_eq!(
            clock.stamp(Some(k as f64 * 40.0), k * 40 * MS + 30 * MS),
            Stamp::Stream(k * 40 * MS + 30 * MS)
        );
    }
}
