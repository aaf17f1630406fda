//! The extrinsics stage's pure core: no IPC, no logging. It holds `camera_from_world`, solves
//! it from the install entry, re-solves it after each crawl cycle from the snapped claws
//! (the paper's dynamic update) and after a camera move, and estimates every seen claw.

use crate::install::{PendingInstall, SheetFix};
use nalgebra::{Point2, Vector2};
use serde::{Deserialize, Serialize};
use sgloc_geometry::claw::{claw_from_marker_plane, claw_from_marker_pose, ClawEstimate};
use sgloc_geometry::extrinsics::{
    marker_centre_px, solve_extrinsics, AnchoredMarker, CycleSighting, ExtrinsicsSolution,
};
use sgloc_geometry::numbering::TubeNames;
use sgloc_geometry::registration::SheetGrid;
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::{CameraModel, Pose, TubeId, TubeSheet};
use sgloc_msgs::{
    ClawEstimates, ClawMethod, ClawObservation, ExtrinsicsReason, GaitEvent, GaitEventKind,
    CLAW_ANCHORED, CLAW_MARKER_OFFSET, CLAW_SEEN, EVENT_CYCLE_COMPLETE, EVENT_CYCLE_STARTED,
    MAX_CLAWS,
};
use sgloc_msgs::{InstallCheck, CLAW_SHEET_PLACED};
use std::collections::{BTreeMap, VecDeque};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The paper's: each marker's own pose (PnP) taken into the world.
    MarkerPose,
    /// Rays through the corners intersected with the known marker plane.
    Plane,
}

impl Method {
    pub fn wire(self) -> ClawMethod {
        match self {
            Method::MarkerPose => ClawMethod::MarkerPose,
            Method::Plane => ClawMethod::Plane,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    pub method: Method,
    pub dynamic_update: bool,
    /// Corner noise the covariances are propagated from, px.
    pub corner_sigma_px: f64,
    /// Median shift of the anchored claws' marker centres that means the camera moved, px
    /// (0: not watched).
    pub camera_move_threshold_px: f64,
    /// Consecutive frames the shift must last.
    pub camera_move_frames: u32,
    /// An install solve with a larger RMS corner error is refused, px (the markers do not
    /// stand where the entry puts their claws).
    pub max_install_rms_px: f64,
    /// A sheet stage feeds this one: an install waits for its answer and is checked by it.
    pub sheet_connected: bool,
    /// How far the sheet's view may shift against the extrinsics in force before the camera is
    /// taken to have moved and is re-solved from the sheet, px (0: the sheet does not watch).
    pub sheet_move_threshold_px: f64,
    /// A claw standing in a known tube whose estimate sits farther than this off its centre,
    /// while the other claws sit on theirs, has its marker off its claw: the offset is learned
    /// and taken off its estimates, mm (0: not watched).
    pub marker_offset_mm: f64,
}

/// The sheet's placement of the camera on a frame, beside the extrinsics in force then: a later
/// placement says how the camera moved since, and the extrinsics move with it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct SheetAnchor {
    sheet_camera_from_world: Pose,
    camera_from_world: Pose,
    sequence: u64,
    /// The version of the extrinsics it was paired with.
    version: u32,
    /// The sheet's registration was absolute (else its placement is one of the lattice's own).
    absolute: bool,
}

/// The sheet's placement of an anchored claw, from a frame the sheet registered and that
/// frame's own markers: it stands for the claw while the claw stays in that tube, whatever the
/// camera did since (a view of another frame applied to this frame's markers would carry any
/// move of the camera between the two into the claw).
#[derive(Debug, Clone, Copy, PartialEq)]
struct SheetClaw {
    position_mm: Point2<f64>,
    /// The anchoring it was placed in: the first frame the claw was seen anchored in it.
    anchored_since: u64,
    /// The sheet's frame.
    sequence: u64,
}

/// Extrinsics adopted: the frame they were solved on, the pose and its version.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Adopted {
    sequence: u64,
    camera_from_world: Pose,
    version: u32,
    /// Adopted for a camera move (seen on frame `sequence`).
    moved: bool,
}

/// A frame handled, kept for its snapped claws' return and for the sheet's answer about it.
#[derive(Debug, Clone)]
struct RecentFrame {
    sequence: u64,
    capture_time_ns: u64,
    markers: Vec<(u32, [Point2<f64>; 4])>,
    /// (claw, the first frame of its anchoring) of the claws anchored in it.
    anchorings: Vec<(u32, u64)>,
    /// The version of the extrinsics its claws were estimated with.
    extrinsics_version: u32,
}

/// A camera move the sheet saw, taken up on the next frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct SheetMove {
    camera_from_world: Pose,
    /// How far the extrinsics in force are from the sheet's view, px.
    shift_px: f64,
    /// The sheet's frame and its exposure time, and the frame its view is compared with.
    sequence: u64,
    capture_time_ns: u64,
    since: u64,
}

/// A claw whose tube is known and which has stayed anchored since.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KnownTube {
    pub claw: u32,
    pub row: i32,
    pub col: i32,
}

impl KnownTube {
    pub fn tube(&self) -> TubeId {
        TubeId {
            row: self.row,
            col: self.col,
        }
    }
}

/// A claw anchored since it was first seen under the extrinsics in force: where its marker
/// was in the image then, and where that put the claw. Its tube need not be known: the
/// camera-move watch needs only that it has not moved, and a re-solve after a move takes the
/// claw where the old extrinsics saw it (a pan can come when no cycle's tubes are known,
/// for example after a cycle no frame showed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StandingClaw {
    pub claw: u32,
    pub reference_corners_px: [Point2<f64>; 4],
    pub position_mm: Point2<f64>,
}

impl StandingClaw {
    /// Where its marker's centre was in the image, px.
    pub fn reference_px(&self) -> Point2<f64> {
        marker_centre_px(&self.reference_corners_px)
    }
}

/// The extrinsics in force.
#[derive(Debug, Clone, PartialEq)]
pub struct Current {
    pub camera_from_world: Pose,
    pub version: u32,
    pub reason: ExtrinsicsReason,
    pub rms_px: f64,
    pub points_used: u32,
    pub sequence: u64,
    pub capture_time_ns: u64,
}

/// What changed, to publish.
#[derive(Debug, Clone, PartialEq)]
pub struct Change {
    pub current: Option<Current>,
    /// While waiting for the install: the install claws whose markers the frame lacked.
    pub missing_claws: Vec<u32>,
    pub reason: ExtrinsicsReason,
    pub sequence: u64,
    pub capture_time_ns: u64,
    pub message: String,
    /// The operator's entry was refused (logged as an error, not a wait).
    pub refused: bool,
}

impl Change {
    /// New extrinsics in force, said on the frame `sequence` (exposed at `capture_time_ns`).
    fn solved(current: Current, sequence: u64, capture_time_ns: u64, message: String) -> Self {
        Self {
            reason: current.reason,
            current: Some(current),
            missing_claws: Vec::new(),
            sequence,
            capture_time_ns,
            message,
            refused: false,
        }
    }
}

/// One frame's inputs, joined.
#[derive(Debug, Clone, Default)]
pub struct FrameInput {
    pub sequence: u64,
    pub capture_time_ns: u64,
    /// (marker id, corners) of the robot markers seen.
    pub markers: Vec<(u32, [Point2<f64>; 4])>,
    /// Bit `leg`: claw `leg + 1` anchored; `None` when the frame's joint state was lost.
    pub anchored_mask: Option<u32>,
    pub gait: Vec<GaitEvent>,
}

/// What one frame gave.
#[derive(Debug, Clone)]
pub struct FrameOutput {
    pub estimates: ClawEstimates,
    pub changes: Vec<Change>,
    /// Per seen claw: its estimate (for logging).
    pub claws: Vec<(u32, ClawEstimate)>,
    /// The camera-move watch's median shift this frame, px.
    pub shift_px: Option<f64>,
    /// How long each claw estimate took, ns (the paper reports 0.02 s per claw).
    pub claw_estimate_ns: Vec<u64>,
    /// Cycles completed and a claw released again before this frame: no frame showed the
    /// claws in the tubes they left them in, so they have no check.
    pub unchecked_cycles: Vec<u32>,
    /// The answer to an install entry handled on this frame.
    pub install_check: Option<InstallCheck>,
    /// What a person must look at again (logged as `REVIEW`).
    pub reviews: Vec<String>,
}

/// What a restarted stage takes up (`<run>/extrinsics.state.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedState {
    pub version: u32,
    pub reason: String,
    pub sequence: u64,
    pub capture_time_ns: u64,
    pub rvec: [f64; 3],
    pub tvec_mm: [f64; 3],
    pub rms_px: f64,
    pub points_used: u32,
    pub cycle: u32,
    pub known: Vec<KnownTube>,
    pub install: Option<Vec<(u32, i32, i32)>>,
}

pub struct ExtrinsicsCore {
    camera: CameraModel,
    robot: RobotModel,
    sheet: TubeSheet,
    /// How refusals write a tube (the plant's numbering).
    names: TubeNames,
    /// The sheet's lattice, to take a relative view onto the placement nearest the last
    /// (`None`: a sheet whose tubes are off a lattice; its relative views are not compared).
    grid: Option<SheetGrid>,
    settings: Settings,
    current: Option<Current>,
    /// The operator's entry, until it is solved (or refused).
    install: Option<PendingInstall>,
    /// The sheet stage's latest placement of the camera.
    sheet_fix: Option<SheetFix>,
    /// Its latest absolute placements, oldest first: the sheet takes the newest frame at its
    /// own pace, often one this stage has not reached yet.
    absolute_fixes: VecDeque<SheetFix>,
    /// The frame the last camera move was seen on: a sheet fix from before it is stale.
    moved_at: Option<u64>,
    /// The sheet's view paired with the extrinsics, for the sheet's camera-move watch.
    sheet_anchor: Option<SheetAnchor>,
    /// A move the sheet saw, not yet taken up.
    sheet_move: Option<SheetMove>,
    /// The extrinsics adopted lately, oldest first: a sheet view is compared with those in
    /// force on its own frame (the sheet answers frames late, and an update may come between).
    adopted: VecDeque<Adopted>,
    /// Each anchored claw's anchoring: the first frame it was seen anchored in it.
    anchored_since: BTreeMap<u32, u64>,
    /// The sheet's placement of each anchored claw in its present anchoring.
    sheet_claws: BTreeMap<u32, SheetClaw>,
    /// The camera has been still since this frame, and how far the view has drifted since, px:
    /// each frame after it showed two or more claws anchored in it and in the one before, and
    /// their markers' drift stays within `STILL_CAMERA_PX`.
    still_since: Option<(u64, Vector2<f64>)>,
    /// Recent cycles' check frames: (frame, cycle).
    checks: VecDeque<(u64, u32)>,
    /// Claws in known tubes.
    known: BTreeMap<u32, KnownTube>,
    /// Claws anchored since they were referenced, for the camera-move watch.
    standing: BTreeMap<u32, StandingClaw>,
    /// Anchored claws not yet referenced: their marker's centre in the last frame, px, and how
    /// many frames in a row it has stood still.
    settling: BTreeMap<u32, (Point2<f64>, u32)>,
    /// The anchored claws' markers in the last frame handled: a camera turned between two
    /// frames shifts them all at once, whether or not they are referenced yet (with one
    /// leg swinging per frame, a claw stands only a few frames and may never be).
    last_frame: BTreeMap<u32, [Point2<f64>; 4]>,
    cycle: u32,
    /// Recent frames' markers, for re-solving when their snapped claws come back.
    recent: VecDeque<RecentFrame>,
    move_frames: u32,
    camera_moved: bool,
    last_missing: Option<Vec<u32>>,
    /// The trusted claws of each cycle since the install or the camera last moved (at most
    /// `WINDOW_CYCLES`): an update that sees fewer than every claw solves the camera's centre
    /// from them all and its turn at each.
    window: VecDeque<CycleSighting>,
    /// How long each extrinsics solve took, ns, until `take_solve_ns`.
    solve_ns: Vec<u64>,
    /// Markers found off their claws.
    offset_watch: OffsetWatch,
}

/// Cycles whose claws hold the camera's centre in an update that sees fewer than every claw.
const WINDOW_CYCLES: usize = 16;

const RECENT_FRAMES: usize = 64;

/// A relative view is compared with the paired one only when the camera's centre moved less
/// than this many pitches between them (past it, which of the lattice's placements is the
/// camera's is not clear).
const MAX_RELATIVE_MOVE_PITCHES: f64 = 0.25;

/// Cycles' check frames kept, to name those a late-seen camera move puts in doubt.
const RECENT_CHECKS: usize = 16;

/// An update from the claws and the sheet's view of the same frame agree within this, px (the
/// markers' watch calls 4 px a move; a tube is tens of px).
const UPDATE_AGREES_PX: f64 = 4.0;

/// The sheet's absolute placements kept for the frames they are of or follow.
const ABSOLUTE_FIXES_KEPT: usize = 8;

/// Extrinsics kept for the sheet's late views (a few seconds of updates and moves).
const ADOPTED_KEPT: usize = 32;

/// Frames a sheet fix stands for: the sheet stage takes the newest frame at its own pace (a
/// few frames a second), and the camera-move watch voids a fix from before a move.
const SHEET_FIX_FRAMES: u64 = 30;

/// The largest RMS error, px, at which the markers' move is taken for a turn of the camera
/// about its centre (corner noise is a few tenths; a knocked marker or a camera moved along
/// its axis is tens).
const MAX_TURN_RMS_PX: f64 = 1.5;

/// The view drifted less than this since a frame: the camera is still since it, px (a tube is
/// tens of px in the image; the markers' watch calls 4 px a move).
const STILL_CAMERA_PX: f64 = 3.0;

/// A marker whose centre moved less than this between frames stood still, px (a standing
/// marker's centre wanders a few tenths of a pixel on an H.264 stream).
const STILL_PX: f64 = 1.0;

/// Frames in a row a newly anchored claw's marker must stand still before it is referenced:
/// a stream's frame times are estimates, and a `LegAnchored` placed a frame early would take
/// the reference from the landing's last frames, which move the marker 4-5 px at 2560x1440.
const SETTLED_FRAMES: u32 = 2;

impl ExtrinsicsCore {
    /// The same core writing tubes in the plant's numbering.
    pub fn with_names(self, names: TubeNames) -> Self {
        Self { names, ..self }
    }

    pub fn names(&self) -> &TubeNames {
        &self.names
    }

    pub fn new(
        camera: CameraModel,
        robot: RobotModel,
        sheet: TubeSheet,
        settings: Settings,
    ) -> Self {
        let grid = SheetGrid::new(&sheet).ok();
        let names = TubeNames::sheet_numbers(&sheet);
        Self {
            camera,
            robot,
            sheet,
            names,
            grid,
            settings,
            current: None,
            install: None,
            sheet_fix: None,
            absolute_fixes: VecDeque::new(),
            moved_at: None,
            sheet_anchor: None,
            sheet_move: None,
            adopted: VecDeque::new(),
            anchored_since: BTreeMap::new(),
            sheet_claws: BTreeMap::new(),
            still_since: None,
            checks: VecDeque::new(),
            known: BTreeMap::new(),
            standing: BTreeMap::new(),
            settling: BTreeMap::new(),
            last_frame: BTreeMap::new(),
            cycle: 0,
            recent: VecDeque::new(),
            move_frames: 0,
            camera_moved: false,
            last_missing: None,
            window: VecDeque::new(),
            solve_ns: Vec::new(),
            offset_watch: OffsetWatch::default(),
        }
    }

    pub fn robot(&self) -> &RobotModel {
        &self.robot
    }

    pub fn current(&self) -> Option<&Current> {
        self.current.as_ref()
    }

    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    pub fn known_tubes(&self) -> impl Iterator<Item = &KnownTube> {
        self.known.values()
    }

    /// The known tubes as an install entry: each claw and its tube.
    pub fn known_install(&self) -> Vec<(u32, TubeId)> {
        self.known_tubes().map(|k| (k.claw, k.tube())).collect()
    }

    /// The corners of the robot's markers among `markers`, by claw, for the claws `keep` takes.
    fn claw_corners(
        &self,
        markers: &[(u32, [Point2<f64>; 4])],
        keep: impl Fn(u32) -> bool,
    ) -> BTreeMap<u32, [Point2<f64>; 4]> {
        self.robot
            .claws
            .iter()
            .filter(|c| keep(c.claw))
            .filter_map(|c| {
                markers
                    .iter()
                    .find(|(id, _)| *id == c.marker_id)
                    .map(|(_, corners)| (c.claw, *corners))
            })
            .collect()
    }

    pub fn sheet_fix(&self) -> Option<&SheetFix> {
        self.sheet_fix.as_ref()
    }

    fn anchored_markers(
        &self,
        tubes: &[(u32, TubeId)],
        markers: &[(u32, [Point2<f64>; 4])],
    ) -> (Vec<AnchoredMarker>, Vec<u32>) {
        let mut found = Vec::new();
        let mut missing = Vec::new();
        for (claw, tube) in tubes {
            let spec = self.robot.claw(*claw).expect("checked claw");
            let centre = self.sheet.centre(*tube);
            match (markers.iter().find(|(id, _)| *id == spec.marker_id), centre) {
                (Some((_, corners)), Some(c)) => found.push(AnchoredMarker {
                    claw: spec.clone(),
                    claw_mm: c,
                    corners_px: *corners,
                }),
                _ => missing.push(*claw),
            }
        }
        (found, missing)
    }

    fn solve(
        &mut self,
        markers: &[AnchoredMarker],
    ) -> Result<ExtrinsicsSolution, sgloc_geometry::GeometryError> {
        let started = std::time::Instant::now();
        let start = self.current.as_ref().map(|c| c.camera_from_world);
        // From the last extrinsics when there are some; a bad start falls back to closed form.
        let solved = solve_extrinsics(
            &self.camera,
            self.robot.marker_size_mm,
            markers,
            start.as_ref(),
        )
        .or_else(|_| solve_extrinsics(&self.camera, self.robot.marker_size_mm, markers, None));
        self.solve_ns.push(started.elapsed().as_nanos() as u64);
        solved
    }

    /// The durations of the solves since the last call, ns.
    pub fn take_solve_ns(&mut self) -> Vec<u64> {
        std::mem::take(&mut self.solve_ns)
    }

    fn adopt(
        &mut self,
        s: &ExtrinsicsSolution,
        reason: ExtrinsicsReason,
        n: usize,
        sequence: u64,
        time: u64,
    ) -> Current {
        self.adopt_pose(s.camera_from_world, s.rms_px, reason, n, sequence, time)
    }

    fn adopt_pose(
        &mut self,
        camera_from_world: Pose,
        rms_px: f64,
        reason: ExtrinsicsReason,
        n: usize,
        sequence: u64,
        time: u64,
    ) -> Current {
        let version = self.current.as_ref().map_or(0, |c| c.version) + 1;
        let current = Current {
            camera_from_world,
            version,
            reason,
            rms_px,
            points_used: n as u32,
            sequence,
            capture_time_ns: time,
        };
        self.current = Some(current.clone());
        self.adopted.push_back(Adopted {
            sequence,
            camera_from_world,
            version,
            moved: reason == ExtrinsicsReason::CameraMoved,
        });
        while self.adopted.len() > ADOPTED_KEPT {
            self.adopted.pop_front();
        }
        match reason {
            ExtrinsicsReason::CameraMoved => self.moved_at = Some(sequence),
            // A new install: nothing from before it is a reference.
            ExtrinsicsReason::Install => {
                self.sheet_anchor = None;
                self.sheet_move = None;
            }
            // Solved afresh from the claws: the sheet's pair stands (its next view checks these),
            // and a move it saw on an earlier frame is void (the next view says if it stands).
            ExtrinsicsReason::DynamicUpdate
            | ExtrinsicsReason::Resumed
            | ExtrinsicsReason::Waiting => {
                if self.sheet_move.is_some_and(|m| m.sequence <= sequence) {
                    self.sheet_move = None;
                }
            }
        }
        self.move_frames = 0;
        self.camera_moved = false;
        current
    }

    /// The sheet's latest registration when it is of a frame at most `SHEET_FIX_FRAMES` from
    /// frame `sequence` and not from before the last camera move: what checks that frame (its
    /// claws, an install on it).
    fn fresh_sheet_fix(&self, sequence: u64) -> Option<&SheetFix> {
        self.sheet_fix
            .as_ref()
            .filter(|f| self.is_fresh(f, sequence))
    }

    /// A sheet fix stands for frame `sequence`: at most `SHEET_FIX_FRAMES` from it, and not from
    /// before the last camera move.
    fn is_fresh(&self, fix: &SheetFix, sequence: u64) -> bool {
        fix.sequence.abs_diff(sequence) <= SHEET_FIX_FRAMES
            && self.moved_at.is_none_or(|m| fix.sequence >= m)
    }

    /// Where the extrinsics in force put the claw of a marker, mm.
    fn estimate_claw(&self, claw: u32, corners: &[Point2<f64>; 4]) -> Option<ClawEstimate> {
        let (current, spec) = (self.current.as_ref()?, self.robot.claw(claw)?);
        let estimate_claw = match self.settings.method {
            Method::MarkerPose => claw_from_marker_pose,
            Method::Plane => claw_from_marker_plane,
        };
        estimate_claw(
            &self.camera,
            &current.camera_from_world,
            spec,
            self.robot.marker_size_mm,
            corners,
            self.settings.corner_sigma_px,
        )
        .ok()
    }

    /// After a camera move: the standing claws seen in this frame (`now`, claw to corners) are
    /// referenced at their corners here under the new extrinsics; the others stop standing.
    fn reference_standing_at(&mut self, now: &BTreeMap<u32, [Point2<f64>; 4]>) {
        self.standing.retain(|claw, _| now.contains_key(claw));
        for (claw, corners) in now {
            if let Some(k) = self.standing.get_mut(claw) {
                k.reference_corners_px = *corners;
            }
        }
        self.rereference();
    }

    /// Takes the standing claws' references where the extrinsics now in force put them (after
    /// an install or an update: the camera stood still, so their image places stand).
    fn rereference(&mut self) {
        let standing: Vec<StandingClaw> = self.standing.values().copied().collect();
        for mut k in standing {
            match self.estimate_claw(k.claw, &k.reference_corners_px) {
                Some(e) => {
                    k.position_mm = e.position_mm;
                    self.standing.insert(k.claw, k);
                }
                None => {
                    self.standing.remove(&k.claw);
                }
            }
        }
    }

    /// References the claws `anchored` says stand, are seen and have no reference yet.
    /// `settled`: the frame shows the robot standing (the install's), so no claw waits.
    fn reference_new(
        &mut self,
        markers: &[(u32, [Point2<f64>; 4])],
        anchored: impl Fn(u32) -> bool,
        settled: bool,
    ) {
        let claws: Vec<u32> = self.robot.claws.iter().map(|c| c.claw).collect();
        for claw in claws {
            if self.standing.contains_key(&claw) || !anchored(claw) {
                self.settling.remove(&claw);
                continue;
            }
            let Some(spec) = self.robot.claw(claw) else {
                continue;
            };
            let Some((_, corners)) = markers.iter().find(|(id, _)| *id == spec.marker_id) else {
                self.settling.remove(&claw);
                continue;
            };
            let c = marker_centre_px(corners);
            let still = match self.settling.get(&claw) {
                Some((p, n)) if (c.x - p.x).hypot(c.y - p.y) < STILL_PX => n + 1,
                _ => 0,
            };
            self.settling.insert(claw, (c, still));
            if still < SETTLED_FRAMES && !settled {
                continue;
            }
            self.settling.remove(&claw);
            if let Some(e) = self.estimate_claw(claw, corners) {
                self.standing.insert(
                    claw,
                    StandingClaw {
                        claw,
                        reference_corners_px: *corners,
                        position_mm: e.position_mm,
                    },
                );
            }
        }
    }

    /// One frame: gait events, the install entry, the camera-move watch, the claw estimates.
    pub fn frame(&mut self, input: &FrameInput) -> FrameOutput {
        let mut changes = Vec::new();
        let mut events = 0;
        // A frame is a cycle's check only if the claws still stand in the tubes that cycle
        // left them in (the body may have begun the next step: the claws stay until one is
        // released). After an outage the events of several cycles come with one frame; a
        // cycle whose claws were released again had no frame of its own (it goes unchecked).
        let mut completed = None;
        let unchecked_cycles = sgloc_domain::controller::cycles_without_a_frame(&input.gait);
        for e in &input.gait {
            match GaitEventKind::from_u32(e.kind) {
                Some(GaitEventKind::CycleStarted) => {
                    self.cycle = e.cycle;
                    events |= EVENT_CYCLE_STARTED;
                }
                Some(GaitEventKind::LegReleased) => {
                    completed = None;
                    self.known.remove(&e.claw);
                    self.standing.remove(&e.claw);
                    self.last_frame.remove(&e.claw);
                    // Its anchoring ends: it begins a new one when it is next anchored.
                    self.anchored_since.remove(&e.claw);
                }
                Some(GaitEventKind::CycleComplete) => {
                    self.cycle = e.cycle;
                    completed = Some(e.cycle);
                }
                Some(GaitEventKind::LegAnchored) | None => {}
            }
        }
        if completed.is_some() {
            events |= EVENT_CYCLE_COMPLETE;
        }
        let anchored = |claw: u32| {
            input
                .anchored_mask
                .is_none_or(|m| claw >= 1 && m & (1 << (claw - 1)) != 0)
        };
        // The operator counted the tubes where the robot stood: once it moves, the entry is void.
        let moved = input.gait.iter().any(|e| {
            matches!(
                GaitEventKind::from_u32(e.kind),
                Some(GaitEventKind::CycleStarted | GaitEventKind::LegReleased)
            )
        });
        if moved && self.install.is_some() {
            self.install = None;
            self.last_missing = None;
            changes.push(self.waiting(
                input,
                Vec::new(),
                "install entry dropped: the robot moved before three of its claws' markers were seen; count the tubes again and re-enter it".into(),
            ));
        }
        // A claw the controller reports in the air has left its tube, whatever events were lost.
        self.known.retain(|claw, _| anchored(*claw));
        self.standing.retain(|claw, _| anchored(*claw));
        self.last_frame.retain(|claw, _| anchored(*claw));
        // Each claw's anchoring: a claw released (by its event above or the controller's mask)
        // begins a new one when it is next anchored; the sheet's placement of it stands within one.
        for spec in &self.robot.claws {
            if anchored(spec.claw) {
                self.anchored_since
                    .entry(spec.claw)
                    .or_insert(input.sequence);
            } else {
                self.anchored_since.remove(&spec.claw);
            }
        }
        let anchored_since = &self.anchored_since;
        self.sheet_claws
            .retain(|claw, w| anchored_since.get(claw) == Some(&w.anchored_since));
        let anchorings: Vec<(u32, u64)> =
            self.anchored_since.iter().map(|(c, s)| (*c, *s)).collect();
        if let Some(fix) = self
            .absolute_fixes
            .iter()
            .find(|f| f.sequence == input.sequence)
            .copied()
        {
            self.place_claws_by_sheet(&fix, &input.markers, &anchorings);
        }

        let mut install_check = None;
        if let Some(pending) = self.install.clone() {
            install_check = self.try_install(input, &pending, &anchored, &mut changes);
        }

        let mut reviews = Vec::new();
        self.take_sheet_move(input, &mut changes, &mut reviews);
        self.still_since = self.still_chain(input, &anchored);
        let shift_px = self.watch_camera(input, &mut changes);
        if !self.camera_moved {
            self.reference_new(&input.markers, anchored, false);
        }
        self.last_frame = self.claw_corners(&input.markers, anchored);

        let mut estimates = ClawEstimates {
            sequence: input.sequence,
            capture_time_ns: input.capture_time_ns,
            // A check frame is its cycle's, though the next cycle's start came with it.
            cycle: completed.unwrap_or(self.cycle),
            events,
            method: self.settings.method.wire() as u32,
            extrinsics_version: self.current.as_ref().map_or(0, |c| c.version),
            ..Default::default()
        };
        let mut claws = Vec::new();
        let mut claw_estimate_ns = Vec::new();
        let still_sheet_pose = self.sheet_pose_while_still(input);
        let still_sheet_pose = still_sheet_pose.as_ref();
        // Each seen claw through its marker as seen; a marker found off its claw is learned
        // from them before its claw's estimate is taken through it.
        let mut raw = Vec::new();
        if self.current.is_some() {
            for spec in self.robot.claws.iter().take(MAX_CLAWS) {
                if let Some((_, corners)) =
                    input.markers.iter().find(|(id, _)| *id == spec.marker_id)
                {
                    let started = std::time::Instant::now();
                    let estimate = self.estimate_claw(spec.claw, corners);
                    claw_estimate_ns.push(started.elapsed().as_nanos() as u64);
                    if let Some(e) = estimate {
                        raw.push((spec.claw, e));
                    }
                }
            }
        }
        // Only the controller says a claw stands: without its joint state nothing is learned.
        if input.anchored_mask.is_some() {
            self.watch_marker_offsets(input.sequence, &raw, anchored, &mut reviews);
        }
        for (slot, spec) in self.robot.claws.iter().take(MAX_CLAWS).enumerate() {
            let mut obs = ClawObservation {
                claw: spec.claw,
                marker_id: spec.marker_id,
                ..Default::default()
            };
            if anchored(spec.claw) && input.anchored_mask.is_some() {
                obs.claw_flags |= CLAW_ANCHORED;
            }
            if let (Some((_, e)), Some((_, corners))) = (
                raw.iter().find(|(claw, _)| *claw == spec.claw),
                input.markers.iter().find(|(id, _)| *id == spec.marker_id),
            ) {
                let (e, offset) = self.through_marker_offset(spec.claw, *e);
                if offset {
                    obs.claw_flags |= CLAW_MARKER_OFFSET;
                }
                obs.claw_flags |= CLAW_SEEN;
                // A marker seen nearly face-on whose two poses put its claw in different
                // tubes: which tube depends on the plane prior alone; snap flags it.
                if let Some(other) = e.alternative_mm {
                    let tube = |p: &nalgebra::Point2<f64>| self.sheet.snap(p).map(|s| s.tube);
                    if tube(&e.position_mm) != tube(&other) {
                        obs.claw_flags |= sgloc_msgs::CLAW_AMBIGUOUS;
                    }
                }
                obs.position_mm = [e.position_mm.x, e.position_mm.y];
                let c = e.covariance_mm2;
                obs.covariance_mm2 = [c[(0, 0)], c[(0, 1)], c[(1, 1)]];
                obs.yaw_rad = e.yaw_rad;
                obs.rms_px = e.rms_px;
                // The second witness: the sheet's placement of the claw in this anchoring, from
                // a frame the sheet registered; else this marker through the sheet's view of an
                // earlier frame, when the frames since show the camera still.
                let witness = self
                    .sheet_claws
                    .get(&spec.claw)
                    .map(|w| w.position_mm)
                    .or_else(|| {
                        let pose = still_sheet_pose?;
                        let spec = self.robot.claw(spec.claw)?;
                        claw_from_marker_plane(
                            &self.camera,
                            pose,
                            spec,
                            self.robot.marker_size_mm,
                            corners,
                            self.settings.corner_sigma_px,
                        )
                        .ok()
                        .map(|w| w.position_mm)
                    });
                if let Some(w) = witness {
                    obs.claw_flags |= CLAW_SHEET_PLACED;
                    obs.sheet_position_mm = [w.x, w.y];
                }
                claws.push((spec.claw, e));
            }
            estimates.claws[slot] = obs;
            estimates.claw_count = slot as u32 + 1;
        }

        self.recent.push_back(RecentFrame {
            sequence: input.sequence,
            capture_time_ns: input.capture_time_ns,
            markers: input.markers.clone(),
            anchorings,
            extrinsics_version: estimates.extrinsics_version,
        });
        while self.recent.len() > RECENT_FRAMES {
            self.recent.pop_front();
        }
        if let Some(cycle) = completed {
            self.checks.push_back((input.sequence, cycle));
            while self.checks.len() > RECENT_CHECKS {
                self.checks.pop_front();
            }
        }
        FrameOutput {
            estimates,
            changes,
            claws,
            shift_px,
            claw_estimate_ns,
            unchecked_cycles,
            install_check,
            reviews,
        }
    }

    pub fn save(&self) -> Option<SavedState> {
        let c = self.current.as_ref()?;
        let rvec = c.camera_from_world.rvec();
        let t = c.camera_from_world.translation;
        Some(SavedState {
            version: c.version,
            reason: c.reason.name().into(),
            sequence: c.sequence,
            capture_time_ns: c.capture_time_ns,
            rvec: [rvec.x, rvec.y, rvec.z],
            tvec_mm: [t.x, t.y, t.z],
            rms_px: c.rms_px,
            points_used: c.points_used,
            cycle: self.cycle,
            known: self.known.values().copied().collect(),
            install: match &self.install {
                Some(PendingInstall::Entry(v)) => {
                    Some(v.iter().map(|(c, t)| (*c, t.row, t.col)).collect())
                }
                Some(PendingInstall::FromSheet { .. }) | None => None,
            },
        })
    }

    /// Takes up a saved state: the extrinsics in force, the cycle and any pending install entry.
    pub fn resume(&mut self, s: &SavedState) {
        let pose = Pose::from_rvec_tvec(s.rvec.into(), s.tvec_mm.into());
        self.current = Some(Current {
            camera_from_world: pose,
            version: s.version,
            reason: ExtrinsicsReason::Resumed,
            rms_px: s.rms_px,
            points_used: s.points_used,
            sequence: s.sequence,
            capture_time_ns: s.capture_time_ns,
        });
        self.adopted = VecDeque::from([Adopted {
            sequence: s.sequence,
            camera_from_world: pose,
            version: s.version,
            moved: false,
        }]);
        self.cycle = s.cycle;
        // The claws' tubes are not taken up: the robot may have stepped while the stage was
        // down (the state is saved at extrinsics changes, not at every step), and a claw held
        // in its old tube would make the step read as a camera move. The extrinsics stand;
        // the tubes come back with the next cycle's snapped claws (until then the camera-move
        // watch has nothing to compare).
        self.known.clear();
        self.standing.clear();
        self.install = s.install.as_ref().map(|v| {
            PendingInstall::Entry(
                v.iter()
                    .map(|(c, r, k)| (*c, TubeId { row: *r, col: *k }))
                    .collect(),
            )
        });
    }
}

/// A standing claw's marker on this frame, against its reference.
#[derive(Debug, Clone, Copy)]
struct StandingSighting {
    standing: StandingClaw,
    corners_px: [Point2<f64>; 4],
    /// How far its marker's centre is from the reference, px.
    shift_px: f64,
}

impl StandingSighting {
    fn centre_px(&self) -> Point2<f64> {
        marker_centre_px(&self.corners_px)
    }
}

/// The median of the claws' shifts, px; of two, the smaller (the mean of two would take one
/// knocked marker for a camera move).
fn median_shift(seen: &[StandingSighting]) -> Option<f64> {
    let mut shifts: Vec<f64> = seen.iter().map(|s| s.shift_px).collect();
    shifts.sort_by(f64::total_cmp);
    let n = shifts.len();
    match n {
        0 | 1 => None,
        2 => Some(shifts[0]),
        _ if n % 2 == 1 => Some(shifts[n / 2]),
        _ => Some(0.5 * (shifts[n / 2 - 1] + shifts[n / 2])),
    }
}

mod camera_watch;
mod installing;
mod marker_offsets;
mod update;

pub use marker_offsets::MarkerOffset;
use marker_offsets::OffsetWatch;

#[cfg(test)]
mod tests;
