//! The controller's joint state and gait events joined to a stage's frames, written once for
//! every stage that takes them (extrinsics, fuse): the readings and events onto the host's
//! clock, the frames held until the state at their exposure is known (or waited long enough),
//! and what the clock map noticed in the stage's log and recording, the same in every stage.

use crate::controller::{ClockNote, ControllerParams, ControllerTrack, Released, Waiting};
use sgloc_msgs::{GaitEvent, JointState, MarkerDetections, SnappedClaws};
use sgloc_runtime::stats::published_realtime_ns;
use sgloc_runtime::Context;

/// A frame a stage holds for the controller: its capture sequence (the stats' key).
pub trait HeldFrame {
    fn sequence(&self) -> u64;
}

impl HeldFrame for MarkerDetections {
    fn sequence(&self) -> u64 {
        self.sequence
    }
}

impl HeldFrame for SnappedClaws {
    fn sequence(&self) -> u64 {
        self.sequence
    }
}

/// The join of one stage: the controller's track and the frames waiting on it.
pub struct ControllerJoin<T> {
    track: ControllerTrack,
    waiting: Waiting<T>,
}

impl<T: HeldFrame> ControllerJoin<T> {
    /// `events_connected`: the stage takes the gait events too, so a frame also waits for the
    /// events published before its reading. Says in the log how the clock is mapped.
    pub fn new(ctx: &Context, params: ControllerParams, events_connected: bool) -> Self {
        ctx.info(&describe(&params));
        Self {
            track: ControllerTrack::with_events(params, events_connected),
            waiting: Waiting::default(),
        }
    }

    pub fn track(&self) -> &ControllerTrack {
        &self.track
    }

    /// A frame to hand on once the controller's state at `exposure_ns` is known.
    pub fn push(&mut self, frame: T, exposure_ns: u64) {
        self.waiting.push(frame, exposure_ns);
    }

    /// A joint-state reading, published at `published_ns` (the sample header's monotonic
    /// stamp); what the clock map noticed goes to the log and the recording.
    pub fn reading(&mut self, ctx: &Context, j: &JointState, published_ns: u64) {
        let notes = self.track.reading(j, published_realtime_ns(published_ns));
        for note in &notes {
            match note {
                ClockNote::Locked { offset_ms } => {
                    ctx.info(&format!("controller clock: host = controller {offset_ms:+.3} ms"))
                }
                ClockNote::Jumped { by_ms, offset_ms } => ctx.warn(&format!(
                    "controller clock stepped by {by_ms:+.1} ms: host = controller {offset_ms:+.3} ms from now on"
                )),
                ClockNote::Restarted => {
                    ctx.warn("the controller restarted (its reading counter went back)")
                }
            }
        }
        if !notes.is_empty() {
            if let Some(t) = self.track.covered_until_ns() {
                let _ = ctx.rec.log(
                    "controller/offset_ms",
                    &rerun::Scalars::single(
                        self.track.clock.offset_ns(t).unwrap_or(f64::NAN) / 1e6,
                    ),
                );
            }
        }
    }

    /// A gait event, published at `published_ns`.
    pub fn event(&mut self, e: &GaitEvent, published_ns: u64) {
        self.track.event(e, published_realtime_ns(published_ns));
    }

    /// The frames whose state is known (or that waited long enough), in order; every one at
    /// the end of the stream (`all`). How long each waited is in the stats
    /// (`controller_wait`).
    pub fn ready(&mut self, ctx: &mut Context, all: bool) -> Vec<Released<T>> {
        let released = self.waiting.ready(&mut self.track, all);
        for r in &released {
            ctx.measure("controller_wait", r.frame.sequence(), r.waited_ns);
        }
        released
    }

    /// The events no frame took, at the end of the stream.
    pub fn take_remaining_events(&mut self) -> Vec<GaitEvent> {
        self.track.take_remaining_events()
    }

    /// The clock map as the session left it, in the log.
    pub fn log_end(&self, ctx: &Context) {
        let c = &self.track;
        if let Some(offset) = c.covered_until_ns().and_then(|t| c.clock.offset_ns(t)) {
            let drift = c
                .clock
                .drift_ppm()
                .map_or(String::new(), |d| format!(", drift {d:+.1} ppm"));
            ctx.info(&format!(
                "controller clock at the end: host = controller {:+.3} ms{drift}",
                offset / 1e6
            ));
        }
    }
}

/// The controller settings in a log line.
pub fn describe(p: &ControllerParams) -> String {
    let clock = match p.clock_offset_ms {
        Some(ms) => format!("offset {ms} ms (configured)"),
        None => "offset estimated from the messages' arrival".to_owned(),
    };
    format!(
        "controller clock: {clock}; a frame waits at most {} ms for its reading",
        p.max_wait_ms
    )
}
