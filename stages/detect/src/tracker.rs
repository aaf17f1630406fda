//! Tracked detection: where to look for the robot's markers in the next frame. Pure: it sees
//! the markers found and the frame's size, never pixels.
//!
//! The robot moves a few pixels a frame at video rate and its four markers are where they were
//! a frame ago, so most frames are searched only in a padded box around each marker's last
//! corners. The full frame is scanned on the first frame, every `full_every_n` frames (a
//! marker that enters the view is found), after a camera move, on the same frame when a region
//! did not give back its marker, and when an expected marker is missing.
//!
//! A marker that stays missing (behind a cable for a cycle) is not scanned for in the whole of
//! every frame: at 3840x2160 a full-resolution scan takes 300–500 ms, and scanning each frame
//! skipped two of every three frames, so whole crawl cycles went without a frame of their
//! claws standing. Once a full scan has missed it, the frame path searches a wide box around
//! where it was last seen (it reappears from behind the cable there, and is found on that
//! frame), and the worker thread scans whole frames at full resolution, one after another, for
//! it anywhere else. Without `background_scan` every frame is scanned whole while it is missing.
//! A swinging leg's marker that leaves its region meanwhile is scanned for in a reduced frame,
//! not a full-resolution one for the hidden marker's sake (`Detection::detect`).

use serde::Deserialize;
use sgloc_runtime::FieldError;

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
    /// the view), and the scans for a marker a full scan missed; a marker going missing or a
    /// camera move still scans the frame itself, at once.
    #[serde(default = "default_background_scan")]
    pub background_scan: bool,
    /// Margin around a missing marker's last sighting, in marker sides, for the frame path's
    /// search while the worker scans whole frames for it (with `background_scan`): where a
    /// claw's marker reappears from behind a cable, the leg's step included.
    #[serde(default = "default_missing_pad_sides")]
    pub missing_pad_sides: f64,
    /// One adaptive-threshold window (px, odd) for the region searches, where the markers'
    /// scale is known: about two of their cells (OpenCV's default tries 3, 13 and 23 px, each a
    /// pass over the image). 0: the full scan's windows.
    #[serde(default = "default_region_window")]
    pub region_threshold_window_px: i32,
    /// Follow each marker from where it is predicted by its edges alone, no search (when the
    /// corners are edge-refined, so a followed marker gets the corners a search gives it); its
    /// cells must read as its id. A marker not followed is searched for in its region.
    #[serde(default = "yes")]
    pub follow_edges: bool,
    /// How far a followed marker's corners may end from the prediction, px.
    #[serde(default = "default_follow_max_move")]
    pub follow_max_move_px: f64,
    /// Full scans on a reduced image: candidates found where the smallest marker a scan must
    /// find has cells of `multiscale_cell_px`, corners refined on the full-resolution frame.
    #[serde(default = "yes")]
    pub multiscale: bool,
    #[serde(default = "default_cell_px")]
    pub multiscale_cell_px: f64,
    /// The smallest marker side a full scan must find, frame px, before any marker was seen
    /// (after, 0.8 of the smallest robot marker's last side).
    #[serde(default = "default_min_side")]
    pub multiscale_min_marker_side_px: f64,
}

fn default_missing_pad_sides() -> f64 {
    4.0
}
fn yes() -> bool {
    true
}
fn default_follow_max_move() -> f64 {
    8.0
}
fn default_cell_px() -> f64 {
    3.0
}
fn default_min_side() -> f64 {
    32.0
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
            missing_pad_sides: default_missing_pad_sides(),
            region_threshold_window_px: default_region_window(),
            follow_edges: true,
            follow_max_move_px: default_follow_max_move(),
            multiscale: true,
            multiscale_cell_px: default_cell_px(),
            multiscale_min_marker_side_px: default_min_side(),
        }
    }
}

impl TrackingSettings {
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.full_every_n == 0 {
            return Err(FieldError::new("tracking.full_every_n", "must be >= 1"));
        }
        if !(self.pad_sides.is_finite() && (0.25..=20.0).contains(&self.pad_sides)) {
            return Err(FieldError::new("tracking.pad_sides", "must be 0.25..=20"));
        }
        if !(self.missing_pad_sides.is_finite() && (0.25..=50.0).contains(&self.missing_pad_sides))
        {
            return Err(FieldError::new(
                "tracking.missing_pad_sides",
                "must be 0.25..=50",
            ));
        }
        let w = self.region_threshold_window_px;
        if w != 0 && !((3..=255).contains(&w) && w % 2 == 1) {
            return Err(FieldError::new(
                "tracking.region_threshold_window_px",
                "0, or an odd number of pixels 3..=255",
            ));
        }
        if !(self.follow_max_move_px.is_finite()
            && (0.5..=100.0).contains(&self.follow_max_move_px))
        {
            return Err(FieldError::new(
                "tracking.follow_max_move_px",
                "must be 0.5..=100",
            ));
        }
        if !(self.multiscale_cell_px.is_finite() && (1.5..=50.0).contains(&self.multiscale_cell_px))
        {
            return Err(FieldError::new(
                "tracking.multiscale_cell_px",
                "must be 1.5..=50",
            ));
        }
        if !(self.multiscale_min_marker_side_px.is_finite()
            && (8.0..=4000.0).contains(&self.multiscale_min_marker_side_px))
        {
            return Err(FieldError::new(
                "tracking.multiscale_min_marker_side_px",
                "must be 8..=4000",
            ));
        }
        if !(self.min_pad_px.is_finite() && (4.0..=2000.0).contains(&self.min_pad_px)) {
            return Err(FieldError::new("tracking.min_pad_px", "must be 4..=2000"));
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
        self.x < o.x + o.width
            && o.x < self.x + self.width
            && self.y < o.y + o.height
            && o.y < self.y + self.height
    }

    fn union(&self, o: &Region) -> Region {
        let (x0, y0) = (self.x.min(o.x), self.y.min(o.y));
        let (x1, y1) = (
            (self.x + self.width).max(o.x + o.width),
            (self.y + self.height).max(o.y + o.height),
        );
        Region {
            x: x0,
            y: y0,
            width: x1 - x0,
            height: y1 - y0,
        }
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

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plan {
    Full(FullReason),
    /// Every expected marker was found in the last frame: follow them (`predicted`), search
    /// their regions for those not followed.
    Track,
}

/// One expected marker's last two sightings (consecutive frames), corners in frame pixels.
#[derive(Debug, Clone, Copy)]
struct Track {
    id: u32,
    last: Option<[[f64; 2]; 4]>,
    before: Option<[[f64; 2]; 4]>,
    /// Its last sighting, however long ago.
    seen: Option<[[f64; 2]; 4]>,
}

pub struct Tracker {
    settings: TrackingSettings,
    /// One per expected marker, in the configured order (fixed: no per-frame allocation).
    tracks: Vec<Track>,
    since_full: u32,
    camera_moved: bool,
    /// A full-resolution scan of the frame path missed an expected marker, which is missing
    /// still: it is searched near its last sighting and by the worker.
    missing_scanned: bool,
}

impl Tracker {
    pub fn new(settings: TrackingSettings, expected: Vec<u32>) -> Self {
        let tracks = expected
            .iter()
            .map(|&id| Track {
                id,
                last: None,
                before: None,
                seen: None,
            })
            .collect();
        Self {
            settings,
            tracks,
            since_full: 0,
            camera_moved: false,
            missing_scanned: false,
        }
    }

    /// The markers found in the last frame, with where each should be in the next: moved on
    /// as it moved between the last two frames (constant velocity), and where it was.
    pub fn predicted(&self) -> impl Iterator<Item = (u32, [[f64; 2]; 4], [[f64; 2]; 4])> + '_ {
        self.tracks.iter().filter_map(|t| {
            let last = t.last?;
            let moved = match t.before {
                Some(before) => std::array::from_fn(|k| {
                    [
                        2.0 * last[k][0] - before[k][0],
                        2.0 * last[k][1] - before[k][1],
                    ]
                }),
                None => last,
            };
            Some((t.id, moved, last))
        })
    }

    /// The scale of a full scan's reduced image for markers of `cells` cells a side (border
    /// included): the smallest marker it must find gets `multiscale_cell_px` cells; 1 when
    /// `multiscale` is off or the markers are too small to reduce.
    pub fn scan_scale(&self, cells: u32) -> f64 {
        if !self.settings.multiscale {
            return 1.0;
        }
        let smallest_seen = self
            .tracks
            .iter()
            .filter_map(|t| t.last.as_ref())
            .map(shortest_side)
            .fold(f64::MAX, f64::min);
        let min_side = if smallest_seen < f64::MAX {
            0.8 * smallest_seen
        } else {
            self.settings.multiscale_min_marker_side_px
        };
        (f64::from(cells) * self.settings.multiscale_cell_px / min_side).clamp(0.25, 1.0)
    }

    /// Padded boxes around the last corners of `ids` (clipped, overlapping ones merged) into
    /// `out`, which is cleared first.
    pub fn regions_of(&self, ids: &[u32], width: i32, height: i32, out: &mut Vec<Region>) {
        let corners = self
            .tracks
            .iter()
            .filter(|t| ids.contains(&t.id))
            .filter_map(|t| t.last.as_ref());
        self.boxes_into(corners, self.settings.pad_sides, width, height, out);
    }

    pub fn settings(&self) -> &TrackingSettings {
        &self.settings
    }

    /// The next frame is scanned whole (a camera move was reported).
    pub fn camera_moved(&mut self) {
        self.camera_moved = true;
    }

    /// Where to look in the next frame of `width` x `height` px.
    pub fn plan(&self) -> Plan {
        if self.tracks.iter().all(|t| t.last.is_none()) {
            return Plan::Full(FullReason::First);
        }
        if self.camera_moved {
            return Plan::Full(FullReason::CameraMoved);
        }
        if self.tracks.iter().any(|t| t.last.is_none()) && !self.missing_search_due() {
            return Plan::Full(FullReason::Missing);
        }
        if self.periodic_due() && !self.settings.background_scan {
            return Plan::Full(FullReason::Periodic);
        }
        Plan::Track
    }

    /// An expected marker a full scan missed is missing still: search its last sighting's
    /// wide box (`missing_regions`) and give the worker a whole frame at full resolution.
    pub fn missing_search_due(&self) -> bool {
        self.settings.background_scan
            && self.missing_scanned
            && self.tracks.iter().any(|t| t.last.is_none())
    }

    /// The ids of the expected markers missing in the last frame.
    pub fn missing(&self) -> impl Iterator<Item = u32> + '_ {
        self.tracks
            .iter()
            .filter(|t| t.last.is_none())
            .map(|t| t.id)
    }

    /// Wide boxes around the last sightings of the missing markers (clipped, overlapping ones
    /// merged) into `out`, which is cleared first.
    pub fn missing_regions(&self, width: i32, height: i32, out: &mut Vec<Region>) {
        let corners = self
            .tracks
            .iter()
            .filter(|t| t.last.is_none())
            .filter_map(|t| t.seen.as_ref());
        self.boxes_into(corners, self.settings.missing_pad_sides, width, height, out);
    }

    /// Boxes `pad_sides` marker sides around each of `corners`, clipped, overlapping ones
    /// merged, into `out` (cleared first).
    fn boxes_into<'a>(
        &self,
        corners: impl Iterator<Item = &'a [[f64; 2]; 4]>,
        pad_sides: f64,
        width: i32,
        height: i32,
        out: &mut Vec<Region>,
    ) {
        out.clear();
        out.extend(corners.filter_map(|c| self.padded_by(c, pad_sides, width, height)));
        merge_overlapping(out);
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
            if let Some(t) = self
                .tracks
                .iter_mut()
                .find(|t| t.id == *id && t.last.is_none())
            {
                t.last = Some(*corners);
            }
        }
    }

    /// The padded boxes around every tracked marker's last corners, clipped to the frame,
    /// overlapping ones merged.
    pub fn regions(&self, width: i32, height: i32) -> Vec<Region> {
        let ids: Vec<u32> = self.tracks.iter().map(|t| t.id).collect();
        let mut boxes = Vec::with_capacity(ids.len());
        self.regions_of(&ids, width, height, &mut boxes);
        boxes
    }

    /// The box `pad_sides` marker sides around `corners`, clipped to the frame (`None` if
    /// outside it).
    fn padded_by(
        &self,
        corners: &[[f64; 2]; 4],
        pad_sides: f64,
        width: i32,
        height: i32,
    ) -> Option<Region> {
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
        let pad = (side * pad_sides).max(self.settings.min_pad_px);
        let (rx0, ry0) = (
            ((x0 - pad).floor() as i32).max(0),
            ((y0 - pad).floor() as i32).max(0),
        );
        let (rx1, ry1) = (
            ((x1 + pad).ceil() as i32).min(width),
            ((y1 + pad).ceil() as i32).min(height),
        );
        (rx1 > rx0 && ry1 > ry0).then_some(Region {
            x: rx0,
            y: ry0,
            width: rx1 - rx0,
            height: ry1 - ry0,
        })
    }

    /// Whether a region search found every marker it was looking for.
    pub fn regions_complete(&self, found_ids: &[u32]) -> bool {
        self.tracks
            .iter()
            .filter(|t| t.last.is_some())
            .all(|t| found_ids.contains(&t.id))
    }

    /// What this frame's search found (robot markers), `full` if the whole frame was scanned.
    pub fn observe(&mut self, found: &[(u32, [[f64; 2]; 4])], full: bool) {
        self.observe_with(
            |id| found.iter().find(|(i, _)| *i == id).map(|(_, c)| *c),
            full,
        );
    }

    /// `observe`, each expected marker's corners looked up by id (`None`: not found).
    pub fn observe_with(&mut self, found: impl Fn(u32) -> Option<[[f64; 2]; 4]>, full: bool) {
        for t in &mut self.tracks {
            let now = found(t.id);
            t.before = if now.is_some() { t.last } else { None };
            t.last = now;
            t.seen = now.or(t.seen);
        }
        let missing = self.tracks.iter().any(|t| t.last.is_none());
        // Every full scan of the frame path that misses a marker is at full resolution (see
        // `Detection::detect`).
        self.missing_scanned = missing && (full || self.missing_scanned);
        if full {
            self.since_full = 0;
            self.camera_moved = false;
        } else {
            self.since_full += 1;
        }
    }
}

pub(crate) fn shortest_side(corners: &[[f64; 2]; 4]) -> f64 {
    (0..4)
        .map(|k| {
            (corners[k][0] - corners[(k + 1) % 4][0]).hypot(corners[k][1] - corners[(k + 1) % 4][1])
        })
        .fold(f64::MAX, f64::min)
}

/// Merges boxes until no two overlap: a marker is searched once, whole.
pub(crate) fn merge_overlapping(boxes: &mut Vec<Region>) {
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
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x: f64, y: f64, side: f64) -> [[f64; 2]; 4] {
        [[x, y], [x + side, y], [x + side, y + side], [x, y + side]]
    }

    #[test]
    fn full_scans_first_then_regions_until_the_period() {
        let s = TrackingSettings {
            full_every_n: 3,
            background_scan: false,
            ..Default::default()
        };
        let mut t = Tracker::new(s, vec![0, 1]);
        assert_eq!(t.plan(), Plan::Full(FullReason::First));
        t.observe(
            &[
                (0, square(100.0, 100.0, 40.0)),
                (1, square(600.0, 500.0, 40.0)),
                (7, square(10.0, 10.0, 40.0)),
            ],
            true,
        );
        assert_eq!(t.plan(), Plan::Track);
        let r = t.regions(1000, 800);
        // Pad 1.5 sides = 60 px around each 40 px marker; the foreign marker 7 is not tracked.
        assert_eq!(
            r,
            vec![
                Region {
                    x: 40,
                    y: 40,
                    width: 160,
                    height: 160
                },
                Region {
                    x: 540,
                    y: 440,
                    width: 160,
                    height: 160
                }
            ]
        );
        t.observe(
            &[
                (0, square(102.0, 100.0, 40.0)),
                (1, square(600.0, 503.0, 40.0)),
            ],
            false,
        );
        assert_eq!(t.plan(), Plan::Track);
        t.observe(
            &[
                (0, square(104.0, 100.0, 40.0)),
                (1, square(600.0, 506.0, 40.0)),
            ],
            false,
        );
        assert_eq!(t.plan(), Plan::Full(FullReason::Periodic));
    }

    #[test]
    fn background_scans_leave_the_frame_to_the_regions() {
        let s = TrackingSettings {
            full_every_n: 2,
            background_scan: true,
            ..Default::default()
        };
        let mut t = Tracker::new(s, vec![0, 1]);
        let (a, b) = (square(100.0, 100.0, 40.0), square(600.0, 500.0, 40.0));
        t.observe(&[(0, a), (1, b)], true);
        assert!(!t.periodic_due());
        t.observe(&[(0, a), (1, b)], false);
        assert!(t.periodic_due());
        assert_eq!(
            t.plan(),
            Plan::Track,
            "the periodic scan is in the background"
        );
        t.background_scan_started();
        assert!(!t.periodic_due());
        // A background scan's find is tracked from then on; a foreign id is not.
        let mut u = Tracker::new(TrackingSettings::default(), vec![0, 1]);
        u.observe(&[(0, a)], true);
        assert!(u.missing_search_due());
        u.merge_background(&[(1, b), (9, square(0.0, 0.0, 40.0))]);
        assert_eq!(u.plan(), Plan::Track);
        assert!(!u.missing_search_due());
        assert_eq!(u.regions(1000, 800).len(), 2);
    }

    #[test]
    fn a_missing_marker_or_a_camera_move_scans_the_whole_frame() {
        let on_the_path = TrackingSettings {
            background_scan: false,
            ..TrackingSettings::default()
        };
        let mut t = Tracker::new(on_the_path, vec![0, 1]);
        t.observe(&[(0, square(100.0, 100.0, 40.0))], true);
        assert_eq!(t.plan(), Plan::Full(FullReason::Missing));
        t.observe(&[(0, square(100.0, 100.0, 40.0))], true);
        assert_eq!(
            t.plan(),
            Plan::Full(FullReason::Missing),
            "every frame while it is missing"
        );
        t.observe(
            &[
                (0, square(100.0, 100.0, 40.0)),
                (1, square(600.0, 500.0, 40.0)),
            ],
            true,
        );
        assert_eq!(t.plan(), Plan::Track);
        assert!(t.regions_complete(&[1, 0]) && !t.regions_complete(&[0]));
        t.camera_moved();
        assert_eq!(t.plan(), Plan::Full(FullReason::CameraMoved));
        t.observe(
            &[
                (0, square(100.0, 100.0, 40.0)),
                (1, square(600.0, 500.0, 40.0)),
            ],
            true,
        );
        assert_eq!(t.plan(), Plan::Track);
    }

    /// With the worker, a marker a full scan missed is searched near where it was last seen
    /// on the frame path, and in whole frames by the worker, until it is back.
    #[test]
    fn a_marker_that_stays_missing_is_searched_near_its_last_sighting_and_by_the_worker() {
        let mut t = Tracker::new(TrackingSettings::default(), vec![0, 1]);
        let both = [
            (0, square(100.0, 100.0, 40.0)),
            (1, square(600.0, 500.0, 40.0)),
        ];
        t.observe(&both, true);
        assert!(!t.missing_search_due());
        // Marker 1 goes behind a cable: its region misses, and the frame is scanned whole.
        t.observe(&both[..1], false);
        assert_eq!(
            t.plan(),
            Plan::Full(FullReason::Missing),
            "no full scan has missed it yet"
        );
        t.observe(&both[..1], true);
        assert_eq!(t.plan(), Plan::Track);
        assert!(t.missing_search_due());
        assert_eq!(t.missing().collect::<Vec<_>>(), vec![1]);
        let mut boxes = Vec::new();
        t.missing_regions(2000, 2000, &mut boxes);
        // 40 px marker, 4 sides a side: 600-160 .. 640+160.
        assert_eq!(
            boxes,
            vec![Region {
                x: 440,
                y: 340,
                width: 360,
                height: 360
            }]
        );
        t.observe(&both[..1], false);
        assert!(t.missing_search_due(), "still missing: still searched");
        t.observe(&both, false);
        assert!(!t.missing_search_due());
        assert_eq!(t.plan(), Plan::Track);
        // Missing again: a full scan first.
        t.observe(&both[..1], false);
        assert_eq!(t.plan(), Plan::Full(FullReason::Missing));
    }

    #[test]
    fn regions_are_clipped_and_overlapping_ones_merged() {
        let mut t = Tracker::new(TrackingSettings::default(), vec![0, 1, 2]);
        t.observe(
            &[
                (0, square(5.0, 5.0, 40.0)),
                (1, square(70.0, 20.0, 40.0)),
                (2, square(900.0, 700.0, 40.0)),
            ],
            true,
        );
        let r = t.regions(960, 760);
        assert_eq!(r.len(), 2, "{r:?}");
        assert!(
            r.contains(&Region {
                x: 0,
                y: 0,
                width: 170,
                height: 120
            }),
            "{r:?}"
        );
        assert!(
            r.contains(&Region {
                x: 840,
                y: 640,
                width: 120,
                height: 120
            }),
            "{r:?}"
        );
    }

    #[test]
    fn a_marker_is_predicted_on_at_the_speed_it_moved() {
        let mut t = Tracker::new(TrackingSettings::default(), vec![0, 1]);
        t.observe(
            &[
                (0, square(100.0, 100.0, 40.0)),
                (1, square(600.0, 500.0, 40.0)),
            ],
            true,
        );
        t.observe(
            &[
                (0, square(103.0, 98.0, 40.0)),
                (1, square(600.0, 500.0, 40.0)),
            ],
            false,
        );
        let p: Vec<_> = t.predicted().collect();
        assert_eq!(
            p[0],
            (0, square(106.0, 96.0, 40.0), square(103.0, 98.0, 40.0))
        );
        assert_eq!(p[1].1, square(600.0, 500.0, 40.0));
        // Lost for a frame: no speed from before it.
        t.observe(&[(1, square(600.0, 500.0, 40.0))], false);
        t.observe(
            &[
                (0, square(110.0, 90.0, 40.0)),
                (1, square(600.0, 500.0, 40.0)),
            ],
            true,
        );
        assert_eq!(t.predicted().next().unwrap().1, square(110.0, 90.0, 40.0));
        let mut only = Vec::new();
        t.regions_of(&[1], 1000, 800, &mut only);
        assert_eq!(
            only,
            vec![Region {
                x: 540,
                y: 440,
                width: 160,
                height: 160
            }]
        );
        // 6-cell markers of 40 px (the smallest, 0.8 of it: 32 px) at 3 px a cell: 18 / 32.
        assert!((t.scan_scale(6) - 18.0 / 32.0).abs() < 1e-9);
        let fresh = Tracker::new(
            TrackingSettings {
                multiscale_min_marker_side_px: 12.0,
                ..Default::default()
            },
            vec![0],
        );
        assert_eq!(fresh.scan_scale(6), 1.0, "too small to reduce");
    }

    #[test]
    fn bad_settings_name_the_field() {
        let s = TrackingSettings {
            full_every_n: 0,
            ..Default::default()
        };
        assert_eq!(s.validate().unwrap_err().field, "tracking.full_every_n");
        let s = TrackingSettings {
            pad_sides: f64::NAN,
            ..Default::default()
        };
        assert_eq!(s.validate().unwrap_err().field, "tracking.pad_sides");
    }
}
