//! Tracked detection: where to look for the robot's markers in the next frame. Pure: it sees
//! the markers found and the frame's size, never pixels.
//!
//! The robot moves a few pixels a frame at video rate and its four markers are where they were
//! a frame ago, so most frames are searched only in a padded box around each marker's last
//! corners. The full frame is scanned on the first frame, every `full_every_n` frames (a
//! marker that enters the view is found), whenever an expected marker was missing in the last
//! frame (a marker reappearing from behind a cable is found on the frame it reappears), after a
//! camera move, and on the same frame when a region did not give back its marker.

use serde::Deserialize;
use std::collections::BTreeMap;

fn default_full_every_n() -> u32 {
    30
}
fn default_pad_sides() -> f64 {
    1.5
}
fn default_min_pad_px() -> f64 {
    24.0
}

/// `[stages.detect.params.tracking]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrackingSettings {
    /// A full-frame scan at least this often, frames.
    #[serde(default = "default_full_every_n")]
    pub full_every_n: u32,
    /// Margin around a marker's last corners, in marker sides (covers its motion to the next
    /// frame: a swinging leg's marker moves well under a side per frame at video rate).
    #[serde(default = "default_pad_sides")]
    pub pad_sides: f64,
    /// The margin is at least this, px.
    #[serde(default = "default_min_pad_px")]
    pub min_pad_px: f64,
    /// The periodic full-frame scan runs on a worker thread over a copy of the frame, off the
    /// frame's path, while every robot marker is tracked (it is there to find markers entering
    /// the view); a missing marker or a camera move still scans the frame itself, at once.
    #[serde(default = "default_background_scan")]
    pub background_scan: bool,
    /// One adaptive-threshold window (px, odd) for the region searches, where the markers'
    /// scale is known: about two of their cells (OpenCV's default tries 3, 13 and 23 px, each a
    /// pass over the image). 0: the full scan's windows.
    #[serde(default = "default_region_window")]
    pub region_threshold_window_px: i32,
}

fn default_region_window() -> i32 {
    13
}

fn default_background_scan() -> bool {
    true
}

impl Default for TrackingSettings {
    fn default() -> Self {
        Self {
            full_every_n: default_full_every_n(),
            pad_sides: default_pad_sides(),
            min_pad_px: default_min_pad_px(),
            background_scan: default_background_scan(),
            region_threshold_window_px: default_region_window(),
        }
    }
}

impl TrackingSettings {
    pub fn validate(&self) -> Result<(), (String, String)> {
        if self.full_every_n == 0 {
            return Err(("tracking.full_every_n".into(), "must be >= 1".into()));
        }
        if !(self.pad_sides.is_finite() && (0.25..=20.0).contains(&self.pad_sides)) {
            return Err(("tracking.pad_sides".into(), "must be 0.25..=20".into()));
        }
        let w = self.region_threshold_window_px;
        if w != 0 && !((3..=255).contains(&w) && w % 2 == 1) {
            return Err(("tracking.region_threshold_window_px".into(), "0, or an odd number of pixels 3..=255".into()));
        }
        if !(self.min_pad_px.is_finite() && (4.0..=2000.0).contains(&self.min_pad_px)) {
            return Err(("tracking.min_pad_px".into(), "must be 4..=2000".into()));
        }
        Ok(())
    }
}

/// A pixel rectangle: x, y of its top-left corner, width, height.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    pub x: i32,
    pub y: i32,
    pub width: i32,
    pub height: i32,
}

impl Region {
    fn overlaps(&self, o: &Region) -> bool {
        self.x < o.x + o.width && o.x < self.x + self.width && self.y < o.y + o.height && o.y < self.y + self.height
    }

    fn union(&self, o: &Region) -> Region {
        let (x0, y0) = (self.x.min(o.x), self.y.min(o.y));
        let (x1, y1) = ((self.x + self.width).max(o.x + o.width), (self.y + self.height).max(o.y + o.height));
        Region { x: x0, y: y0, width: x1 - x0, height: y1 - y0 }
    }

    pub fn area(&self) -> i64 {
        self.width as i64 * self.height as i64
    }
}

/// Why a frame is scanned whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FullReason {
    /// The stage runs in `full` mode.
    Mode,
    /// Nothing tracked yet.
    First,
    Periodic,
    /// An expected marker was not found in the last frame.
    Missing,
    CameraMoved,
    /// A region did not give back its marker this frame.
    RegionMiss,
}

impl FullReason {
    pub fn name(self) -> &'static str {
        match self {
            Self::Mode => "mode_full",
            Self::First => "first",
            Self::Periodic => "periodic",
            Self::Missing => "missing",
            Self::CameraMoved => "camera_moved",
            Self::RegionMiss => "region_miss",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Plan {
    Full(FullReason),
    Regions(Vec<Region>),
}

pub struct Tracker {
    settings: TrackingSettings,
    expected: Vec<u32>,
    /// Each robot marker's corners where it was last found (last frame only).
    last: BTreeMap<u32, [[f64; 2]; 4]>,
    since_full: u32,
    camera_moved: bool,
}

impl Tracker {
    pub fn new(settings: TrackingSettings, expected: Vec<u32>) -> Self {
        Self { settings, expected, last: BTreeMap::new(), since_full: 0, camera_moved: false }
    }

    pub fn settings(&self) -> &TrackingSettings {
        &self.settings
    }

    /// The next frame is scanned whole (a camera move was reported).
    pub fn camera_moved(&mut self) {
        self.camera_moved = true;
    }

    /// Where to look in the next frame of `width` x `height` px.
    pub fn plan(&self, width: i32, height: i32) -> Plan {
        if self.last.is_empty() {
            return Plan::Full(FullReason::First);
        }
        if self.camera_moved {
            return Plan::Full(FullReason::CameraMoved);
        }
        if self.expected.iter().any(|id| !self.last.contains_key(id)) {
            return Plan::Full(FullReason::Missing);
        }
        if self.periodic_due() && !self.settings.background_scan {
            return Plan::Full(FullReason::Periodic);
        }
        Plan::Regions(self.regions(width, height))
    }

    /// A periodic full-frame scan is due (run it in the background when `background_scan`).
    pub fn periodic_due(&self) -> bool {
        self.since_full + 1 >= self.settings.full_every_n
    }

    /// A background scan of the current frame started: the period restarts.
    pub fn background_scan_started(&mut self) {
        self.since_full = 0;
    }

    /// What a background scan of an earlier frame found: expected markers not tracked now are
    /// searched from there on (their region is padded, and a miss scans the frame whole).
    pub fn merge_background(&mut self, found: &[(u32, [[f64; 2]; 4])]) {
        for (id, corners) in found {
            if self.expected.contains(id) {
                self.last.entry(*id).or_insert(*corners);
            }
        }
    }

    /// The padded boxes around the last corners, clipped to the frame, overlapping ones merged.
    pub fn regions(&self, width: i32, height: i32) -> Vec<Region> {
        let mut boxes: Vec<Region> = Vec::with_capacity(self.last.len());
        for corners in self.last.values() {
            let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
            for [x, y] in corners {
                x0 = x0.min(*x);
                y0 = y0.min(*y);
                x1 = x1.max(*x);
                y1 = y1.max(*y);
            }
            let side = (0..4)
                .map(|k| {
                    let (a, b) = (corners[k], corners[(k + 1) % 4]);
                    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
                })
                .fold(0.0, f64::max);
            let pad = (side * self.settings.pad_sides).max(self.settings.min_pad_px);
            let (rx0, ry0) = (((x0 - pad).floor() as i32).max(0), ((y0 - pad).floor() as i32).max(0));
            let (rx1, ry1) = (((x1 + pad).ceil() as i32).min(width), ((y1 + pad).ceil() as i32).min(height));
            if rx1 > rx0 && ry1 > ry0 {
                boxes.push(Region { x: rx0, y: ry0, width: rx1 - rx0, height: ry1 - ry0 });
            }
        }
        // Merge until no two overlap: a marker is searched once, whole.
        let mut merged = true;
        while merged {
            merged = false;
            'outer: for i in 0..boxes.len() {
                for j in i + 1..boxes.len() {
                    if boxes[i].overlaps(&boxes[j]) {
                        boxes[i] = boxes[i].union(&boxes[j]);
                        boxes.swap_remove(j);
                        merged = true;
                        break 'outer;
                    }
                }
            }
        }
        boxes
    }

    /// Whether a region search found every marker it was looking for.
    pub fn regions_complete(&self, found_ids: &[u32]) -> bool {
        self.last.keys().all(|id| found_ids.contains(id))
    }

    /// What this frame's search found (robot markers), `full` if the whole frame was scanned.
    pub fn observe(&mut self, found: &[(u32, [[f64; 2]; 4])], full: bool) {
        self.last = found.iter().filter(|(id, _)| self.expected.contains(id)).cloned().collect();
        if full {
            self.since_full = 0;
            self.camera_moved = false;
        } else {
            self.since_full += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x: f64, y: f64, side: f64) -> [[f64; 2]; 4] {
        [[x, y], [x + side, y], [x + side, y + side], [x, y + side]]
    }

    #[test]
    fn full_scans_first_then_regions_until_the_period() {
        let s = TrackingSettings { full_every_n: 3, background_scan: false, ..Default::default() };
        let mut t = Tracker::new(s, vec![0, 1]);
        assert_eq!(t.plan(1000, 800), Plan::Full(FullReason::First));
        t.observe(&[(0, square(100.0, 100.0, 40.0)), (1, square(600.0, 500.0, 40.0)), (7, square(10.0, 10.0, 40.0))], true);
        let Plan::Regions(r) = t.plan(1000, 800) else { panic!("regions expected") };
        // Pad 1.5 sides = 60 px around each 40 px marker; the foreign marker 7 is not tracked.
        assert_eq!(r, vec![Region { x: 40, y: 40, width: 160, height: 160 }, Region { x: 540, y: 440, width: 160, height: 160 }]);
        t.observe(&[(0, square(102.0, 100.0, 40.0)), (1, square(600.0, 503.0, 40.0))], false);
        assert!(matches!(t.plan(1000, 800), Plan::Regions(_)));
        t.observe(&[(0, square(104.0, 100.0, 40.0)), (1, square(600.0, 506.0, 40.0))], false);
        assert_eq!(t.plan(1000, 800), Plan::Full(FullReason::Periodic));
    }

    #[test]
    fn background_scans_leave_the_frame_to_the_regions() {
        let s = TrackingSettings { full_every_n: 2, background_scan: true, ..Default::default() };
        let mut t = Tracker::new(s, vec![0, 1]);
        let (a, b) = (square(100.0, 100.0, 40.0), square(600.0, 500.0, 40.0));
        t.observe(&[(0, a), (1, b)], true);
        assert!(!t.periodic_due());
        t.observe(&[(0, a), (1, b)], false);
        assert!(t.periodic_due());
        assert!(matches!(t.plan(1000, 800), Plan::Regions(_)), "the periodic scan is in the background");
        t.background_scan_started();
        assert!(!t.periodic_due());
        // A background scan's find is tracked from then on; a foreign id is not.
        let mut u = Tracker::new(TrackingSettings::default(), vec![0, 1]);
        u.observe(&[(0, a)], true);
        assert_eq!(u.plan(1000, 800), Plan::Full(FullReason::Missing));
        u.merge_background(&[(1, b), (9, square(0.0, 0.0, 40.0))]);
        let Plan::Regions(r) = u.plan(1000, 800) else { panic!("regions expected") };
        assert_eq!(r.len(), 2, "{r:?}");
    }

    #[test]
    fn a_missing_marker_or_a_camera_move_scans_the_whole_frame() {
        let mut t = Tracker::new(TrackingSettings::default(), vec![0, 1]);
        t.observe(&[(0, square(100.0, 100.0, 40.0))], true);
        assert_eq!(t.plan(1000, 800), Plan::Full(FullReason::Missing));
        t.observe(&[(0, square(100.0, 100.0, 40.0)), (1, square(600.0, 500.0, 40.0))], true);
        assert!(matches!(t.plan(1000, 800), Plan::Regions(_)));
        assert!(t.regions_complete(&[1, 0]) && !t.regions_complete(&[0]));
        t.camera_moved();
        assert_eq!(t.plan(1000, 800), Plan::Full(FullReason::CameraMoved));
        t.observe(&[(0, square(100.0, 100.0, 40.0)), (1, square(600.0, 500.0, 40.0))], true);
        assert!(matches!(t.plan(1000, 800), Plan::Regions(_)));
    }

    #[test]
    fn regions_are_clipped_and_overlapping_ones_merged() {
        let mut t = Tracker::new(TrackingSettings::default(), vec![0, 1, 2]);
        t.observe(&[(0, square(5.0, 5.0, 40.0)), (1, square(70.0, 20.0, 40.0)), (2, square(900.0, 700.0, 40.0))], true);
        let r = t.regions(960, 760);
        assert_eq!(r.len(), 2, "{r:?}");
        assert!(r.contains(&Region { x: 0, y: 0, width: 170, height: 120 }), "{r:?}");
        assert!(r.contains(&Region { x: 840, y: 640, width: 120, height: 120 }), "{r:?}");
    }

    #[test]
    fn bad_settings_name_the_field() {
        let s = TrackingSettings { full_every_n: 0, ..Default::default() };
        assert_eq!(s.validate().unwrap_err().0, "tracking.full_every_n");
        let s = TrackingSettings { pad_sides: f64::NAN, ..Default::default() };
        assert_eq!(s.validate().unwrap_err().0, "tracking.pad_sides");
    }
}
