//! The robot's state at a camera frame, from a controller that runs on its own clock and at its
//! own rate: its `JointState` readings and `GaitEvent`s are mapped to the host's clock and
//! looked up at each frame's exposure time.
//!
//! - **Clock.** The controller's clock maps to the host's by a configured offset (the plant
//!   keeps the two in step with PTP or chrony), or by an estimate from the messages' arrival:
//!   the smallest arrival delay over a sliding window is the transport's floor, its trend the
//!   drift. A step of the controller's clock (a jump of more than `jump_ms`, held by
//!   [`JUMP_CONFIRM`] readings in a row) is detected and taken up: the offset is re-based.
//! - **Lookup.** A frame's joint angles are interpolated between the two readings around its
//!   exposure (readings more than `max_gap_ms` apart are not interpolated: the controller was
//!   silent, and the nearer reading serves only if it is within half of that); the anchored
//!   mask is that of the reading at or before it, with the gait events it did not count yet
//!   applied up to the exposure (after a silence that reading is old, the events are exact);
//!   its gait events are those at or before it not yet given to an earlier frame. A frame is
//!   ready once a reading at or after its exposure is in and every gait event published before
//!   that reading has arrived (`gait_events_published`); a frame not covered within
//!   `max_wait_ms` goes on without the robot's state, never holding the stream.

use serde::Deserialize;
use sgloc_msgs::{GaitEvent, JointState, MAX_LEGS, MAX_LEG_JOINTS};
use sgloc_runtime::config::FieldError;
use std::collections::VecDeque;

/// Readings held (a few seconds at 1000 Hz).
const HELD_READINGS: usize = 4096;
/// Readings in a row that must show a clock step before it is taken as one (a single late
/// message is the network, not the clock).
pub const JUMP_CONFIRM: usize = 8;
/// The estimate's window buckets: the floor of each second's delays, over the last 30.
const BUCKET_NS: i64 = 1_000_000_000;
const BUCKETS: usize = 30;

fn default_max_wait_ms() -> f64 {
    100.0
}
fn default_jump_ms() -> f64 {
    250.0
}
fn default_max_gap_ms() -> f64 {
    250.0
}

/// How a stage maps the controller's clock (`controller = { ... }` in its params).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerParams {
    /// host time = controller time + this, ms; unset: estimated from the messages' arrival.
    pub clock_offset_ms: Option<f64>,
    /// How long a frame not yet covered by a controller reading waits, ms; then it goes on
    /// without the robot's state.
    #[serde(default = "default_max_wait_ms")]
    pub max_wait_ms: f64,
    /// A change of the controller clock's offset beyond this is a clock step, ms.
    #[serde(default = "default_jump_ms")]
    pub jump_ms: f64,
    /// The controller latches its encoders this long before the reading's time stamp, ms
    /// (usually 0).
    #[serde(default)]
    pub latch_lead_ms: f64,
    /// Two readings further apart than this are not interpolated between, ms: the controller
    /// was silent (a controller at 100 Hz or more reads every 10 ms; a busy host delays a
    /// reading by tens of ms, which interpolation bridges; the legs move a step in a second).
    #[serde(default = "default_max_gap_ms")]
    pub max_gap_ms: f64,
}

impl Default for ControllerParams {
    fn default() -> Self {
        Self {
            clock_offset_ms: None,
            max_wait_ms: default_max_wait_ms(),
            jump_ms: default_jump_ms(),
            latch_lead_ms: 0.0,
            max_gap_ms: default_max_gap_ms(),
        }
    }
}

impl ControllerParams {
    /// The field and why, for a setting out of range.
    pub fn check(&self) -> Result<(), FieldError> {
        let finite = |v: f64| v.is_finite();
        if !self.clock_offset_ms.is_none_or(finite) {
            return Err(FieldError::new(
                "controller.clock_offset_ms",
                "must be a finite number of ms",
            ));
        }
        if !(finite(self.max_wait_ms) && (0.0..=10_000.0).contains(&self.max_wait_ms)) {
            return Err(FieldError::new(
                "controller.max_wait_ms",
                format!("{}: 0 to 10000 ms", self.max_wait_ms),
            ));
        }
        if !(finite(self.jump_ms) && self.jump_ms > 0.0) {
            return Err(FieldError::new(
                "controller.jump_ms",
                format!("{}: must be > 0 ms", self.jump_ms),
            ));
        }
        if !(finite(self.max_gap_ms) && self.max_gap_ms > 0.0 && self.max_gap_ms <= 10_000.0) {
            return Err(FieldError::new(
                "controller.max_gap_ms",
                format!("{}: more than 0, at most 10000 ms", self.max_gap_ms),
            ));
        }
        if !(finite(self.latch_lead_ms) && self.latch_lead_ms.abs() <= 1000.0) {
            return Err(FieldError::new(
                "controller.latch_lead_ms",
                format!("{}: -1000 to 1000 ms", self.latch_lead_ms),
            ));
        }
        Ok(())
    }
}

/// Something about the clock worth a log line.
#[derive(Debug, Clone, PartialEq)]
pub enum ClockNote {
    /// The first estimate (or the configured offset confirmed), ms.
    Locked { offset_ms: f64 },
    /// The controller's clock stepped by `by_ms` (positive: forward); the offset is re-based.
    Jumped { by_ms: f64, offset_ms: f64 },
    /// The controller restarted (its counters went back to 0).
    Restarted,
}

/// What a reading told of the clock.
#[derive(Debug, Clone, PartialEq)]
pub enum Observed {
    Normal(Option<ClockNote>),
    /// Off the map by more than a jump: a step, if it holds.
    Suspect,
    /// A step, confirmed: the map is re-based.
    Jumped(ClockNote),
}

/// The controller's clock on the host's.
#[derive(Debug, Clone)]
pub struct ClockMap {
    configured_ns: Option<f64>,
    jump_ns: f64,
    /// Per second of controller time: the smallest (arrival − controller time) seen.
    floors: VecDeque<(i64, f64)>,
    /// Re-basing after a confirmed step (configured mode: added to the configured offset).
    rebase_ns: f64,
    /// Readings in a row off the current map by more than a jump, and their mean offset.
    off_run: Vec<f64>,
    locked: bool,
}

impl ClockMap {
    pub fn new(params: &ControllerParams) -> Self {
        Self {
            configured_ns: params.clock_offset_ms.map(|ms| ms * 1e6),
            jump_ns: params.jump_ms * 1e6,
            floors: VecDeque::new(),
            rebase_ns: 0.0,
            off_run: Vec::new(),
            locked: false,
        }
    }

    /// Host time minus controller time at `controller_ns`, ns; `None` before any reading in
    /// estimate mode.
    pub fn offset_ns(&self, controller_ns: u64) -> Option<f64> {
        if let Some(c) = self.configured_ns {
            return Some(c + self.rebase_ns);
        }
        let (last_t, last_floor) = *self.floors.back()?;
        // The drift: the floors' slope over the window (least squares), when it spans 10 s.
        let n = self.floors.len() as f64;
        let span = last_t - self.floors.front()?.0;
        if self.floors.len() < 10 || span < 10 * BUCKET_NS {
            return Some(last_floor);
        }
        let mean_t = self
            .floors
            .iter()
            .map(|(t, _)| (*t - last_t) as f64)
            .sum::<f64>()
            / n;
        let mean_f = self.floors.iter().map(|(_, f)| *f).sum::<f64>() / n;
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for (t, f) in &self.floors {
            let x = (*t - last_t) as f64 - mean_t;
            sxy += x * (f - mean_f);
            sxx += x * x;
        }
        let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
        Some(mean_f + slope * ((controller_ns as i64 - last_t) as f64 - mean_t))
    }

    /// The drift of the controller's clock against the host's, parts per million (estimate
    /// mode, once the window spans 10 s).
    pub fn drift_ppm(&self) -> Option<f64> {
        let a = self.offset_ns(self.floors.front()?.0 as u64)?;
        let b = self.offset_ns(self.floors.back()?.0 as u64)?;
        let span = (self.floors.back()?.0 - self.floors.front()?.0) as f64;
        (self.configured_ns.is_none() && span >= 10.0 * BUCKET_NS as f64)
            .then(|| (b - a) / span * 1e6)
    }

    pub fn to_host(&self, controller_ns: u64) -> Option<u64> {
        self.offset_ns(controller_ns)
            .map(|o| (controller_ns as f64 + o).max(0.0) as u64)
    }

    /// A reading stamped `controller_ns` arrived at `arrival_ns` (host clock).
    pub fn observe(&mut self, controller_ns: u64, arrival_ns: u64) -> Observed {
        let delay = arrival_ns as f64 - controller_ns as f64;
        if let Some(current) = self.offset_ns(controller_ns) {
            // A delay this far off the map is a clock step or a stall; a stall does not last
            // `JUMP_CONFIRM` readings at the controller's rate.
            if (delay - current).abs() > self.jump_ns {
                self.off_run.push(delay);
                if self.off_run.len() < JUMP_CONFIRM {
                    return Observed::Suspect;
                }
                // The new offset: the smallest delay of the run (the floor, as before).
                let new = self.off_run.iter().copied().fold(f64::INFINITY, f64::min);
                let by_ms = (current - new) / 1e6;
                self.off_run.clear();
                self.floors.clear();
                match self.configured_ns {
                    Some(c) => self.rebase_ns = new - c,
                    None => self
                        .floors
                        .push_back((controller_ns as i64 / BUCKET_NS * BUCKET_NS, new)),
                }
                return Observed::Jumped(ClockNote::Jumped {
                    by_ms,
                    offset_ms: new / 1e6,
                });
            }
            self.off_run.clear();
        }
        if self.configured_ns.is_none() {
            let bucket = controller_ns as i64 / BUCKET_NS * BUCKET_NS;
            match self.floors.back_mut() {
                Some((t, floor)) if *t == bucket => *floor = floor.min(delay),
                _ => {
                    self.floors.push_back((bucket, delay));
                    while self.floors.len() > BUCKETS {
                        self.floors.pop_front();
                    }
                }
            }
        }
        if !self.locked {
            self.locked = true;
            return Observed::Normal(Some(ClockNote::Locked {
                offset_ms: self.offset_ns(controller_ns).unwrap_or(delay) / 1e6,
            }));
        }
        Observed::Normal(None)
    }

    /// The controller restarted: its clock may have, too.
    pub fn reset(&mut self) {
        self.floors.clear();
        self.off_run.clear();
        self.rebase_ns = 0.0;
        self.locked = false;
    }
}

/// The robot's state at one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotAt {
    /// The readings interpolated to the exposure (angles), the anchored mask and counts of
    /// the reading at or before it.
    pub joints: JointState,
    /// Gait events at or before the exposure that no earlier frame took, in order.
    pub events: Vec<GaitEvent>,
    /// How far the reading used for the mask is from the exposure, ns.
    pub reading_age_ns: u64,
    /// Whether `joints`' angles are the robot's at the exposure: false when the controller was
    /// silent around it (no reading within half of `max_gap_ms`); the mask is still exact.
    pub angles_known: bool,
}

/// What a lookup found.
// Returned by value once a frame: boxing `Ready` would allocate on the frame path.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Lookup {
    Ready(RobotAt),
    /// No reading at or after the exposure yet (or a gait event still on its way): wait.
    NotYet,
    /// Not covered within the wait (the controller is down or late), or the exposure is older
    /// than every reading held: go on without the robot's state.
    Missing {
        why: &'static str,
    },
}

/// The cycles among a frame's gait events (those since the frame before, in order) that
/// completed and had a claw released again before this frame: no frame showed their claws in
/// the tubes they left them in, so they have no check (extrinsics warns, fuse records them
/// as `not_checked`).
pub fn cycles_without_a_frame(events: &[GaitEvent]) -> Vec<u32> {
    use sgloc_msgs::GaitEventKind;
    let mut completed = None;
    let mut unchecked = Vec::new();
    for e in events {
        match GaitEventKind::from_u32(e.kind) {
            Some(GaitEventKind::CycleComplete) => completed = Some(e.cycle),
            Some(GaitEventKind::LegReleased) => unchecked.extend(completed.take()),
            _ => {}
        }
    }
    unchecked
}

/// The controller's readings and events on the host's clock.
pub struct ControllerTrack {
    params: ControllerParams,
    pub clock: ClockMap,
    /// (host time of the latch, reading), oldest first.
    readings: VecDeque<(u64, JointState)>,
    /// (host time, event) not yet given to a frame, oldest first.
    events: VecDeque<(u64, GaitEvent)>,
    /// (host time, event) of the last seconds, given or not: what changes the anchored mask
    /// after a reading.
    history: VecDeque<(u64, GaitEvent)>,
    /// Events received since the controller (re)started: the next expected `sequence`.
    events_received: u64,
    last_reading_sequence: Option<u64>,
    last_event_sequence: Option<u64>,
    /// Readings and events that came while a clock step was suspected, mapped once it is
    /// confirmed or dismissed.
    held: Vec<Held>,
    /// Whether the stage takes the gait events (a frame then waits for those published
    /// before its reading); a stage that reads only the joints does not wait for them.
    takes_events: bool,
}

#[derive(Debug, Clone, Copy)]
enum Held {
    Reading(JointState),
    /// With its arrival time.
    Event(GaitEvent, u64),
}

impl ControllerTrack {
    /// A track of the readings and the gait events.
    pub fn new(params: ControllerParams) -> Self {
        Self::with_events(params, true)
    }

    /// A track of the readings only (`takes_events` false): no frame waits for an event.
    pub fn with_events(params: ControllerParams, takes_events: bool) -> Self {
        Self {
            takes_events,
            clock: ClockMap::new(&params),
            params,
            readings: VecDeque::new(),
            events: VecDeque::new(),
            history: VecDeque::new(),
            events_received: 0,
            last_reading_sequence: None,
            last_event_sequence: None,
            held: Vec::new(),
        }
    }

    pub fn params(&self) -> &ControllerParams {
        &self.params
    }

    /// A reading arrived at `arrival_ns` (host clock).
    pub fn reading(&mut self, j: &JointState, arrival_ns: u64) -> Vec<ClockNote> {
        let mut notes = Vec::new();
        if self
            .last_reading_sequence
            .is_some_and(|last| j.sequence < last)
        {
            notes.push(self.restarted());
        }
        self.last_reading_sequence = Some(j.sequence);
        let stepped = match self.clock.observe(j.controller_time_ns, arrival_ns) {
            Observed::Suspect => {
                self.held.push(Held::Reading(*j));
                return notes;
            }
            Observed::Normal(note) => {
                notes.extend(note);
                false
            }
            Observed::Jumped(note) => {
                notes.push(note);
                true
            }
        };
        // What came during a suspected step: on a step, its readings go on the new map; else
        // they were off the map (a stall, or a damaged stamp) and are dropped, the readings
        // around them bridge the gap. Events always go on (on the map as it now is).
        for held in std::mem::take(&mut self.held) {
            match held {
                Held::Reading(r) if stepped => self.push_reading(&r),
                Held::Reading(_) => {}
                Held::Event(e, arrival) => self.push_event(&e, arrival),
            }
        }
        self.push_reading(j);
        notes
    }

    fn push_reading(&mut self, j: &JointState) {
        let Some(host) = self.clock.to_host(j.controller_time_ns) else {
            return;
        };
        let host = (host as i64 - (self.params.latch_lead_ms * 1e6) as i64).max(0) as u64;
        // Out of order (an older reading late): dropped, the lookups need them sorted.
        if self.readings.back().is_some_and(|(t, _)| *t > host) {
            return;
        }
        self.readings.push_back((host, *j));
        while self.readings.len() > HELD_READINGS {
            self.readings.pop_front();
        }
    }

    fn push_event(&mut self, e: &GaitEvent, arrival_ns: u64) {
        // An event is published as it happens: a stamp the map puts in the future (a damaged
        // one, or no map yet) counts from its arrival.
        let jump = (self.params.jump_ms * 1e6) as u64;
        let host = self
            .clock
            .to_host(e.controller_time_ns)
            .filter(|h| *h <= arrival_ns + jump)
            .unwrap_or(arrival_ns);
        let at = self
            .events
            .iter()
            .rposition(|(t, _)| *t <= host)
            .map_or(0, |i| i + 1);
        self.events.insert(at, (host, *e));
        let at = self
            .history
            .iter()
            .rposition(|(t, _)| *t <= host)
            .map_or(0, |i| i + 1);
        self.history.insert(at, (host, *e));
    }

    fn restarted(&mut self) -> ClockNote {
        self.clock.reset();
        self.readings.clear();
        self.history.clear();
        self.held.clear();
        // The events' count restarts with the controller's first event (see `event`).
        ClockNote::Restarted
    }

    /// A gait event arrived at `arrival_ns` (host clock).
    pub fn event(&mut self, e: &GaitEvent, arrival_ns: u64) {
        if self
            .last_event_sequence
            .is_some_and(|last| e.sequence < last)
        {
            // Counted from 0 again: the controller restarted (its readings say so too).
            self.events_received = 0;
        }
        self.last_event_sequence = Some(e.sequence);
        self.events_received = self.events_received.max(e.sequence + 1);
        if self.held.is_empty() {
            self.push_event(e, arrival_ns);
        } else {
            self.held.push(Held::Event(*e, arrival_ns));
        }
    }

    /// The events no frame was given (the stream ended before a frame after them), in order.
    pub fn take_remaining_events(&mut self) -> Vec<GaitEvent> {
        for held in std::mem::take(&mut self.held) {
            match held {
                Held::Event(e, arrival) => self.push_event(&e, arrival),
                // A reading no frame will look up again.
                Held::Reading(_) => {}
            }
        }
        self.events.drain(..).map(|(_, e)| e).collect()
    }

    /// The newest reading's host time.
    pub fn covered_until_ns(&self) -> Option<u64> {
        self.readings.back().map(|(t, _)| *t)
    }

    /// The robot at a frame exposed at `exposure_ns` (host clock), which has waited
    /// `waited_ms` for it.
    pub fn at(&mut self, exposure_ns: u64, waited_ms: f64) -> Lookup {
        let give_up = waited_ms >= self.params.max_wait_ms;
        let after = self.readings.iter().position(|(t, _)| *t >= exposure_ns);
        let Some(after) = after else {
            return if give_up {
                Lookup::Missing {
                    why: "no controller reading covers this frame's exposure",
                }
            } else {
                Lookup::NotYet
            };
        };
        if after == 0 && self.readings[0].0 > exposure_ns {
            // Older than every reading: the controller was not there yet (or restarted).
            return Lookup::Missing {
                why: "the frame is older than the controller's first reading",
            };
        }
        let (t1, r1) = self.readings[after];
        if self.takes_events && (self.events_received as u32) < r1.gait_events_published && !give_up
        {
            return Lookup::NotYet;
        }
        let (t0, r0) = if after > 0 {
            self.readings[after - 1]
        } else {
            (t1, r1)
        };
        let (at_or_before, before) = if t1 == exposure_ns || after == 0 {
            (t1, r1)
        } else {
            (t0, r0)
        };
        let mut joints = before;
        let max_gap_ns = (self.params.max_gap_ms * 1e6) as u64;
        let angles_known = if t1 - t0 <= max_gap_ns {
            if t1 > t0 {
                let w = (exposure_ns.saturating_sub(t0)) as f64 / (t1 - t0) as f64;
                let lerp = |a: f64, b: f64| a + w * wrap(b - a);
                for leg in 0..MAX_LEGS {
                    for k in 0..MAX_LEG_JOINTS {
                        joints.leg_joints_rad[leg][k] =
                            lerp(r0.leg_joints_rad[leg][k], r1.leg_joints_rad[leg][k]);
                    }
                }
                for k in 0..joints.arm_joints_rad.len() {
                    joints.arm_joints_rad[k] = lerp(r0.arm_joints_rad[k], r1.arm_joints_rad[k]);
                }
            }
            true
        } else {
            // A silence around the exposure: the legs may have moved in it, so no
            // interpolation; the nearer reading serves if it is close enough.
            let (near_t, near) = if exposure_ns - t0 <= t1 - exposure_ns {
                (t0, r0)
            } else {
                (t1, r1)
            };
            joints.leg_joints_rad = near.leg_joints_rad;
            joints.arm_joints_rad = near.arm_joints_rad;
            near_t.abs_diff(exposure_ns) <= max_gap_ns / 2
        };
        if self.takes_events {
            // The events the reading had not counted, up to the exposure, change its mask.
            for (_, e) in self.history.iter().filter(|(t, e)| {
                *t <= exposure_ns && e.sequence >= u64::from(before.gait_events_published)
            }) {
                let bit = if (1..=32).contains(&e.claw) {
                    1u32 << (e.claw - 1)
                } else {
                    0
                };
                match sgloc_msgs::GaitEventKind::from_u32(e.kind) {
                    Some(sgloc_msgs::GaitEventKind::LegReleased) => joints.anchored_mask &= !bit,
                    Some(sgloc_msgs::GaitEventKind::LegAnchored) => joints.anchored_mask |= bit,
                    _ => {}
                }
            }
        }
        let mut events = Vec::new();
        while self.events.front().is_some_and(|(t, _)| *t <= exposure_ns) {
            events.push(self.events.pop_front().expect("present").1);
        }
        // Readings and events long before this frame are not needed again (frames come in order).
        let horizon = exposure_ns.saturating_sub(2_000_000_000);
        while self.readings.len() > 2 && self.readings[1].0 < horizon {
            self.readings.pop_front();
        }
        let oldest_reading = self.readings.front().map_or(0, |(t, _)| *t);
        while self
            .history
            .front()
            .is_some_and(|(t, _)| *t < horizon.min(oldest_reading))
        {
            self.history.pop_front();
        }
        Lookup::Ready(RobotAt {
            joints,
            events,
            reading_age_ns: exposure_ns.saturating_sub(at_or_before),
            angles_known,
        })
    }
}

/// Frames waiting for the controller's state at their exposure, oldest first: what extrinsics
/// and fuse hold between a frame's arrival and its reading.
pub struct Waiting<T> {
    frames: VecDeque<(T, u64, std::time::Instant)>,
}

impl<T> Default for Waiting<T> {
    fn default() -> Self {
        Self {
            frames: VecDeque::new(),
        }
    }
}

/// A frame handed on: the robot's state at it, or why it is not known; and how long it waited.
pub struct Released<T> {
    pub frame: T,
    pub robot: Result<RobotAt, &'static str>,
    pub waited_ns: u64,
}

impl<T> Waiting<T> {
    pub fn push(&mut self, frame: T, exposure_ns: u64) {
        self.frames
            .push_back((frame, exposure_ns, std::time::Instant::now()));
    }

    /// The frames whose state is known, or that waited `max_wait_ms` (every one, `all`: the
    /// stream ended), in order; the first still waiting and those behind it stay.
    pub fn ready(&mut self, track: &mut ControllerTrack, all: bool) -> Vec<Released<T>> {
        let mut out = Vec::new();
        while let Some((_, exposure_ns, arrived)) = self.frames.front() {
            let waited_ms = if all {
                f64::INFINITY
            } else {
                arrived.elapsed().as_secs_f64() * 1e3
            };
            let robot = match track.at(*exposure_ns, waited_ms) {
                Lookup::NotYet => break,
                Lookup::Ready(r) => Ok(r),
                Lookup::Missing { why } => Err(why),
            };
            let (frame, _, arrived) = self.frames.pop_front().expect("present");
            out.push(Released {
                frame,
                robot,
                waited_ns: arrived.elapsed().as_nanos() as u64,
            });
        }
        out
    }
}

/// An angle difference in (−π, π].
fn wrap(d: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let r = d.rem_euclid(tau);
    if r > std::f64::consts::PI {
        r - tau
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sgloc_msgs::GaitEventKind;

    const MS: u64 = 1_000_000;

    fn reading(
        sequence: u64,
        controller_ms: u64,
        angle: f64,
        mask: u32,
        events: u32,
    ) -> JointState {
        let mut j = JointState {
            sequence,
            controller_time_ns: controller_ms * MS,
            leg_count: 4,
            joints_per_leg: 2,
            anchored_mask: mask,
            gait_events_published: events,
            ..Default::default()
        };
        j.leg_joints_rad[0][0] = angle;
        j.arm_joints_rad[2] = angle;
        j
    }

    fn event(sequence: u64, controller_ms: u64, kind: GaitEventKind) -> GaitEvent {
        GaitEvent {
            sequence,
            controller_time_ns: controller_ms * MS,
            kind: kind as u32,
            cycle: 1,
            ..Default::default()
        }
    }

    fn configured(offset_ms: f64) -> ControllerParams {
        ControllerParams {
            clock_offset_ms: Some(offset_ms),
            ..Default::default()
        }
    }

    #[test]
    fn joint_angles_are_interpolated_at_the_exposure_and_the_mask_is_the_reading_before() {
        let mut track = ControllerTrack::new(configured(1000.0));
        // Readings every 5 ms of controller time, the host 1 s ahead.
        track.reading(&reading(0, 10_000, 0.0, 0b1111, 0), 11_000 * MS + 300_000);
        track.reading(&reading(1, 10_005, 0.5, 0b1110, 0), 11_005 * MS + 300_000);
        match track.at(11_002 * MS, 0.0) {
            Lookup::Ready(r) => {
                assert!(
                    (r.joints.leg_joints_rad[0][0] - 0.2).abs() < 1e-12,
                    "{}",
                    r.joints.leg_joints_rad[0][0]
                );
                assert!((r.joints.arm_joints_rad[2] - 0.2).abs() < 1e-12);
                assert_eq!(
                    r.joints.anchored_mask, 0b1111,
                    "the mask of the reading at or before it"
                );
                assert_eq!(r.reading_age_ns, 2 * MS);
            }
            other => panic!("{other:?}"),
        }
        // Past the newest reading: wait, then go on without.
        assert_eq!(track.at(11_006 * MS, 0.0), Lookup::NotYet);
        assert!(matches!(
            track.at(11_006 * MS, 100.0),
            Lookup::Missing { .. }
        ));
    }

    #[test]
    fn after_a_silence_the_mask_follows_the_events_and_the_angles_are_not_interpolated_across_it() {
        let mut track = ControllerTrack::new(configured(0.0));
        let claw = |mut e: GaitEvent, c: u32| {
            e.claw = c;
            e
        };
        track.reading(&reading(0, 100, 0.0, 0b1111, 0), 100 * MS);
        // Silent from 100 to 1600 ms, while claw 1 was released (500) and anchored again (1200).
        track.event(
            &claw(event(0, 500, GaitEventKind::LegReleased), 1),
            1600 * MS,
        );
        track.event(
            &claw(event(1, 1200, GaitEventKind::LegAnchored), 1),
            1600 * MS,
        );
        track.reading(&reading(1, 1600, 1.0, 0b1111, 2), 1600 * MS);
        let Lookup::Ready(r) = track.at(800 * MS, 0.0) else {
            panic!()
        };
        assert_eq!(
            r.joints.anchored_mask, 0b1110,
            "claw 1 was in the air at 800 ms"
        );
        assert!(!r.angles_known, "no reading within 125 ms of 800");
        let Lookup::Ready(r) = track.at(1590 * MS, 0.0) else {
            panic!()
        };
        assert_eq!(
            r.joints.anchored_mask, 0b1111,
            "claw 1 anchored again at 1200 ms"
        );
        assert!(r.angles_known);
        assert_eq!(
            r.joints.leg_joints_rad[0][0], 1.0,
            "the nearer reading's angles, not a blend across the silence"
        );
    }

    #[test]
    fn angles_interpolate_across_the_wrap() {
        let mut track = ControllerTrack::new(configured(0.0));
        track.reading(&reading(0, 0, 3.1, 0, 0), 0);
        track.reading(&reading(1, 10, -3.1, 0, 0), 10 * MS);
        let Lookup::Ready(r) = track.at(5 * MS, 0.0) else {
            panic!()
        };
        assert!(
            (wrap(r.joints.leg_joints_rad[0][0] - std::f64::consts::PI)).abs() < 1e-9,
            "{}",
            r.joints.leg_joints_rad[0][0]
        );
    }

    #[test]
    fn gait_events_go_to_the_first_frame_at_or_after_them_and_a_frame_waits_for_those_published() {
        let mut track = ControllerTrack::new(configured(0.0));
        track.reading(&reading(0, 100, 0.0, 0b1111, 0), 100 * MS);
        track.event(&event(0, 103, GaitEventKind::CycleStarted), 103 * MS);
        // The reading at 105 says one event went out before it; a second (at 104) has not
        // arrived: the frame at 104 waits for it.
        track.reading(&reading(1, 105, 0.0, 0b1111, 2), 105 * MS);
        assert_eq!(track.at(104 * MS, 0.0), Lookup::NotYet);
        track.event(&event(1, 104, GaitEventKind::LegReleased), 106 * MS);
        let Lookup::Ready(r) = track.at(104 * MS, 0.0) else {
            panic!()
        };
        assert_eq!(
            r.events.iter().map(|e| e.sequence).collect::<Vec<_>>(),
            [0, 1]
        );
        // Given once: the next frame has none.
        track.reading(&reading(2, 110, 0.0, 0b1111, 2), 110 * MS);
        let Lookup::Ready(r) = track.at(108 * MS, 0.0) else {
            panic!()
        };
        assert!(r.events.is_empty());
    }

    #[test]
    fn the_estimated_offset_is_the_floor_of_the_arrival_delays_and_its_drift_is_measured() {
        let mut track = ControllerTrack::new(ControllerParams::default());
        // Controller clock 50 ms behind the host and slow by 100 ppm; 0.2 to 2 ms of transport.
        let mut seed = 7u64;
        let mut jitter = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            200_000 + (seed >> 40) % 1_800_000
        };
        let mut notes = Vec::new();
        for i in 0..(20 * 200u64) {
            let host = 1_000_000 * MS + i * 5 * MS;
            let controller = (host as f64 - 50e6 - (host - 1_000_000 * MS) as f64 * 100e-6) as u64;
            let mut j = reading(i, 0, 0.0, 0, 0);
            j.controller_time_ns = controller;
            notes.extend(track.reading(&j, host + jitter()));
        }
        assert!(matches!(notes[0], ClockNote::Locked { .. }), "{notes:?}");
        assert_eq!(notes.len(), 1, "no step seen: {notes:?}");
        let last = track.readings.back().unwrap().1.controller_time_ns;
        let offset_ms = track.clock.offset_ns(last).unwrap() / 1e6;
        // The floor is the smallest transport delay (0.2 ms) above the true offset.
        let true_offset_ms = 50.0 + 20.0 * 0.1;
        assert!(
            (offset_ms - true_offset_ms).abs() < 0.5,
            "offset {offset_ms} ms, true {true_offset_ms}"
        );
        let drift = track.clock.drift_ppm().unwrap();
        assert!((drift - 100.0).abs() < 20.0, "drift {drift} ppm");
    }

    #[test]
    fn a_clock_step_is_detected_after_it_holds_and_the_lookups_follow_it() {
        for params in [ControllerParams::default(), configured(0.0)] {
            let mut track = ControllerTrack::new(params);
            let mut steps = Vec::new();
            for i in 0..400u64 {
                let host = 10_000 * MS + i * 5 * MS;
                // The controller's clock jumps a second ahead at reading 200.
                let controller = if i < 200 { host } else { host + 1000 * MS };
                let mut j = reading(i, 0, i as f64 * 1e-3, 0, 0);
                j.controller_time_ns = controller;
                steps.extend(
                    track
                        .reading(&j, host + MS)
                        .into_iter()
                        .filter(|n| matches!(n, ClockNote::Jumped { .. })),
                );
            }
            assert_eq!(steps.len(), 1, "{params:?}: {steps:?}");
            let ClockNote::Jumped { by_ms, .. } = steps[0] else {
                unreachable!()
            };
            assert!((by_ms - 1000.0).abs() < 2.0, "a step forward: {by_ms}");
            // After the step, a frame exposed at a host time finds the reading latched then.
            let Lookup::Ready(r) = track.at(10_000 * MS + 300 * 5 * MS + MS, 0.0) else {
                panic!("{params:?}")
            };
            assert!(
                (r.joints.leg_joints_rad[0][0] - 0.3).abs() < 1e-3,
                "{params:?}: {}",
                r.joints.leg_joints_rad[0][0]
            );
        }
    }

    #[test]
    fn one_late_message_is_not_a_clock_step() {
        let mut track = ControllerTrack::new(ControllerParams::default());
        let mut notes = Vec::new();
        for i in 0..100u64 {
            let host = 10_000 * MS + i * 5 * MS;
            let stall = if i == 50 { 400 * MS } else { 0 };
            let mut j = reading(i, 0, 0.0, 0, 0);
            j.controller_time_ns = host;
            notes.extend(track.reading(&j, host + MS + stall));
        }
        assert_eq!(notes.len(), 1, "{notes:?}");
    }

    #[test]
    fn a_restarted_controller_is_noticed_and_a_frame_before_its_first_reading_is_missing() {
        let mut track = ControllerTrack::new(configured(0.0));
        track.reading(&reading(500, 1000, 0.0, 0b1111, 0), 1000 * MS);
        let notes = track.reading(&reading(0, 3000, 0.0, 0b1111, 0), 3000 * MS);
        assert!(notes.contains(&ClockNote::Restarted), "{notes:?}");
        assert!(matches!(track.at(2000 * MS, 0.0), Lookup::Missing { .. }));
        track.reading(&reading(1, 3005, 0.0, 0b1111, 0), 3005 * MS);
        assert!(matches!(track.at(3002 * MS, 0.0), Lookup::Ready(_)));
    }

    #[test]
    fn a_track_of_the_joints_alone_does_not_wait_for_events() {
        let mut track = ControllerTrack::with_events(configured(0.0), false);
        track.reading(&reading(0, 100, 0.0, 0b1111, 0), 100 * MS);
        track.reading(&reading(1, 105, 0.0, 0b1111, 3), 105 * MS);
        assert!(matches!(track.at(104 * MS, 0.0), Lookup::Ready(_)));
    }

    #[test]
    fn waiting_frames_leave_in_order_once_covered_or_given_up_on() {
        let mut track = ControllerTrack::new(configured(0.0));
        let mut waiting = Waiting::default();
        track.reading(&reading(0, 100, 0.0, 0b1111, 0), 100 * MS);
        for (frame, at) in [(1u64, 101u64), (2, 103), (3, 107)] {
            waiting.push(frame, at * MS);
        }
        assert!(
            waiting.ready(&mut track, false).is_empty(),
            "no reading covers frame 1 yet"
        );
        track.reading(&reading(1, 105, 0.0, 0b1111, 0), 105 * MS);
        let out = waiting.ready(&mut track, false);
        assert_eq!(
            out.iter().map(|r| r.frame).collect::<Vec<_>>(),
            [1, 2],
            "frame 3 (107) still waits"
        );
        assert!(out.iter().all(|r| r.robot.is_ok()));
        // At the end of the stream the rest go, without a state.
        let out = waiting.ready(&mut track, true);
        assert_eq!(out.len(), 1);
        assert_eq!(
            (out[0].frame, out[0].robot.as_ref().err().copied()),
            (
                3,
                Some("no controller reading covers this frame's exposure")
            )
        );
    }

    #[test]
    fn settings_out_of_range_name_their_field() {
        let bad = ControllerParams {
            max_wait_ms: -1.0,
            ..Default::default()
        };
        assert_eq!(bad.check().unwrap_err().field, "controller.max_wait_ms");
        let bad = ControllerParams {
            clock_offset_ms: Some(f64::NAN),
            ..Default::default()
        };
        assert_eq!(bad.check().unwrap_err().field, "controller.clock_offset_ms");
    }
}
