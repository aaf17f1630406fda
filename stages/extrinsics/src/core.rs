//! The extrinsics stage's pure core: no IPC, no logging. It holds `camera_from_world`, solves
//! it from the install entry, re-solves it after each crawl cycle from the snapped claws
//! (the paper's dynamic update) and after a camera move, and estimates every seen claw.

use crate::install::{self, PendingInstall, SheetFix};
use nalgebra::{Point2, Point3, Vector2};
use serde::{Deserialize, Serialize};
use sgloc_geometry::claw::{claw_from_marker_plane, claw_from_marker_pose, ClawEstimate};
use sgloc_geometry::extrinsics::{
    camera_turn, marker_centre_px, sheet_shift_px, solve_about_centre, solve_extrinsics,
    AnchoredMarker, CycleSighting, ExtrinsicsSolution,
};
use sgloc_geometry::numbering::TubeNames;
use sgloc_geometry::registration::{nearest_placement, SheetGrid};
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::{CameraModel, Pose, TubeId, TubeSheet};
use sgloc_msgs::{
    ClawEstimates, ClawMethod, ClawObservation, ExtrinsicsReason, GaitEvent, GaitEventKind,
    SnappedClaws, CLAW_AMBIGUOUS, CLAW_ANCHORED, CLAW_CORRECTED, CLAW_NEEDS_REVIEW, CLAW_SEEN,
    CLAW_SNAPPED, EVENT_CYCLE_COMPLETE, EVENT_CYCLE_STARTED, MAX_CLAWS,
};
use sgloc_msgs::{InstallCheck, InstallVerdict, SheetState, CLAW_SHEET_PLACED};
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

    /// The operator's entry: each claw's tube. It replaces any extrinsics at the next frame
    /// with three of its claws' markers.
    pub fn set_install(&mut self, claws: Vec<(u32, TubeId)>) -> Result<(), String> {
        for (claw, tube) in &claws {
            if self.robot.claw(*claw).is_none() {
                return Err(format!("claw {claw} is not one of the robot's claws"));
            }
            if self.sheet.centre(*tube).is_none() {
                let what = match self.sheet.status(*tube) {
                    Some(status) => format!(
                        "is {} (no claw anchors there)",
                        status.name().replace('_', " ")
                    ),
                    None => "is not a tube of the sheet".to_owned(),
                };
                return Err(format!(
                    "claw {claw}: tube {} {what}",
                    self.names.label(*tube)
                ));
            }
        }
        if claws.len() < 3 {
            return Err(format!(
                "{} claws given: the install entry needs at least 3",
                claws.len()
            ));
        }
        self.install = Some(PendingInstall::Entry(claws));
        self.last_missing = None;
        Ok(())
    }

    /// An install with no count: each claw's tube from the sheet's registration (`dry_run`:
    /// only say which, as an `InstallCheck` with the verdict `Proposed`).
    pub fn set_install_from_sheet(&mut self, dry_run: bool) {
        self.install = Some(PendingInstall::FromSheet { dry_run });
        self.last_missing = None;
    }

    /// The sheet stage's latest placement of the camera. Returns how far its view has shifted
    /// against the extrinsics in force on its frame, px, when it watches for camera moves.
    pub fn set_sheet(&mut self, fix: SheetFix) -> Option<f64> {
        self.sheet_fix = Some(fix);
        if fix.state == SheetState::Absolute {
            self.absolute_fixes.push_back(fix);
            while self.absolute_fixes.len() > ABSOLUTE_FIXES_KEPT {
                self.absolute_fixes.pop_front();
            }
        }
        if let Some(frame) = self
            .recent
            .iter()
            .find(|f| f.sequence == fix.sequence)
            .cloned()
        {
            self.place_claws_by_sheet(&fix, &frame.markers, &frame.anchorings);
        }
        self.watch_sheet(&fix)
    }

    /// The sheet's placement of each claw anchored and seen on the fix's own frame, with that
    /// frame's markers (absolute fixes only: a relative one may be any of several placements).
    fn place_claws_by_sheet(
        &mut self,
        fix: &SheetFix,
        markers: &[(u32, [Point2<f64>; 4])],
        anchorings: &[(u32, u64)],
    ) {
        if fix.state != SheetState::Absolute {
            return;
        }
        for &(claw, anchored_since) in anchorings {
            let Some(spec) = self.robot.claw(claw) else {
                continue;
            };
            let Some((_, corners)) = markers.iter().find(|(id, _)| *id == spec.marker_id) else {
                continue;
            };
            if self
                .sheet_claws
                .get(&claw)
                .is_some_and(|w| w.anchored_since == anchored_since && w.sequence >= fix.sequence)
            {
                continue;
            }
            if let Ok(w) = claw_from_marker_plane(
                &self.camera,
                &fix.camera_from_world,
                spec,
                self.robot.marker_size_mm,
                corners,
                self.settings.corner_sigma_px,
            ) {
                self.sheet_claws.insert(
                    claw,
                    SheetClaw {
                        position_mm: w.position_mm,
                        anchored_since,
                        sequence: fix.sequence,
                    },
                );
            }
        }
    }

    /// The extrinsics that stood for frame `sequence`: the latest adopted that were solved on
    /// it or before it (`None`: older than those kept).
    fn adopted_for(&self, sequence: u64) -> Option<Adopted> {
        self.adopted
            .iter()
            .rev()
            .find(|a| a.sequence <= sequence)
            .copied()
    }

    /// The sheet's camera-move watch. A placement is paired with the extrinsics that stood for
    /// its own frame; a later one says how the camera moved since, and the extrinsics that stood
    /// for its frame must have moved as much. If they are further off than the threshold, the
    /// camera moved and they did not follow: they are moved by the camera's move between the
    /// two placements, on the next frame (thousands of openings fix it, where the markers'
    /// watch has two to four claws, and it needs no claw to stand). The extrinsics stay the
    /// markers': the sheet's own placement of the camera is a few mm off along the view, an
    /// error that cancels between two placements. When the claws re-solved the extrinsics
    /// between two views and the sheet agrees with them, the pair is taken afresh.
    ///
    /// A relative placement is right up to one of the lattice's own symmetries: it is taken
    /// onto the placement nearest the paired one, and compared only when that is clear (the
    /// camera's centre moved under a quarter pitch between them; a pan turns the camera about
    /// it). So a view that cannot say which tubes are where still sees the camera move.
    fn watch_sheet(&mut self, fix: &SheetFix) -> Option<f64> {
        let threshold = self.settings.sheet_move_threshold_px;
        let absolute = match fix.state {
            SheetState::Absolute => true,
            SheetState::Relative if fix.fits => false,
            SheetState::Relative | SheetState::NotInView => return None,
        };
        if threshold <= 0.0 || self.install.is_some() || self.current.is_none() {
            return None;
        }
        let then = self.adopted_for(fix.sequence)?;
        let Some(anchor) = self.sheet_anchor else {
            self.sheet_anchor = Some(SheetAnchor {
                sheet_camera_from_world: fix.camera_from_world,
                camera_from_world: then.camera_from_world,
                sequence: fix.sequence,
                version: then.version,
                absolute,
            });
            return Some(0.0);
        };
        // A view from before the pair is no check of what came after it.
        if fix.sequence < anchor.sequence {
            return None;
        }
        let sheet_camera_from_world = if absolute && anchor.absolute {
            fix.camera_from_world
        } else {
            let (placed, off_mm) = nearest_placement(
                self.grid.as_ref()?,
                &fix.camera_from_world,
                &anchor.sheet_camera_from_world,
            );
            if off_mm > MAX_RELATIVE_MOVE_PITCHES * self.sheet.pitch_mm() {
                return None;
            }
            placed
        };
        let pair = |camera_from_world: Pose, version: u32| SheetAnchor {
            sheet_camera_from_world,
            camera_from_world,
            sequence: fix.sequence,
            version,
            absolute,
        };
        let now_from_then = sheet_camera_from_world * anchor.sheet_camera_from_world.inverse();
        let moved = now_from_then * anchor.camera_from_world;
        let shift_px = sheet_shift_px(&self.camera, &then.camera_from_world, &moved)?;
        // Re-solved from the claws since the pair: their update is news of the camera too, and
        // differs from the sheet's by its noise; only a move the markers' watch would call one
        // overrules it (a pan before the update, which it did not see).
        let limit = if then.version == anchor.version {
            threshold
        } else {
            threshold.max(UPDATE_AGREES_PX)
        };
        if shift_px > limit {
            self.sheet_move = Some(SheetMove {
                camera_from_world: moved,
                shift_px,
                sequence: fix.sequence,
                capture_time_ns: fix.capture_time_ns,
                since: anchor.sequence,
            });
            self.sheet_anchor = Some(pair(moved, anchor.version));
        } else if then.version != anchor.version || absolute != anchor.absolute {
            self.sheet_anchor = Some(pair(then.camera_from_world, then.version));
        }
        Some(shift_px)
    }

    /// Takes up a move the sheet saw: the extrinsics it gives, and every standing claw
    /// referenced in this frame under them (their old references are from before the move).
    fn take_sheet_move(
        &mut self,
        input: &FrameInput,
        changes: &mut Vec<Change>,
        reviews: &mut Vec<String>,
    ) {
        let Some(m) = self.sheet_move.take() else {
            return;
        };
        if self.install.is_some() || self.current.is_none() {
            return;
        }
        // The sheet answers frames late: the cycles checked since its last view that agreed were
        // placed under the extrinsics from before the move. A move the markers' watch would call
        // one can put a claw in the next tube: those cycles are for review.
        let stale: Vec<u32> = self
            .checks
            .iter()
            .filter(|(sequence, _)| *sequence > m.since)
            .map(|(_, cycle)| *cycle)
            .collect();
        if m.shift_px > self.settings.camera_move_threshold_px.max(STILL_CAMERA_PX)
            && !stale.is_empty()
        {
            reviews.push(format!(
                "cycles {stale:?}: checked after frame {} under the extrinsics from before the camera move the sheet saw on frame {} ({:.1} px): their claws' tubes may be off by the move; review them",
                m.since, m.sequence, m.shift_px
            ));
        }
        let rms_px = self.current.as_ref().map_or(0.0, |c| c.rms_px);
        self.window.clear();
        let current = self.adopt_pose(
            m.camera_from_world,
            rms_px,
            ExtrinsicsReason::CameraMoved,
            0,
            m.sequence,
            m.capture_time_ns,
        );
        if let Some(anchor) = &mut self.sheet_anchor {
            anchor.version = current.version;
        }
        let seen: BTreeMap<u32, [Point2<f64>; 4]> = self
            .robot
            .claws
            .iter()
            .filter_map(|c| {
                input
                    .markers
                    .iter()
                    .find(|(id, _)| *id == c.marker_id)
                    .map(|(_, corners)| (c.claw, *corners))
            })
            .collect();
        self.reference_standing_at(&seen);
        // This frame's markers are the references now: the markers' watch compares with them.
        self.last_frame.clear();
        changes.push(Change {
            message: format!(
                "camera moved (the sheet's view of frame {} is {:.1} px from the extrinsics in force): re-solved from the sheet, by the camera's move since frame {}",
                m.sequence, m.shift_px, m.since
            ),
            current: Some(current),
            missing_claws: Vec::new(),
            reason: ExtrinsicsReason::CameraMoved,
            sequence: input.sequence,
            capture_time_ns: input.capture_time_ns,
            refused: false,
        });
    }

    pub fn sheet_fix(&self) -> Option<&SheetFix> {
        self.sheet_fix.as_ref()
    }

    /// Whether a frame must wait for the sheet's answer before it is handled: an install is
    /// pending, a sheet stage feeds this one and it has not yet answered for this frame or a
    /// later one (the sheet takes frames at its own pace; the install is checked on a frame
    /// the sheet saw).
    pub fn install_waits_for_sheet(&self, sequence: u64) -> bool {
        self.install.is_some()
            && self.settings.sheet_connected
            && self.sheet_fix.is_none_or(|f| f.sequence < sequence)
    }

    pub fn install_pending(&self) -> bool {
        self.install.is_some()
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

    fn solve(&mut self, markers: &[AnchoredMarker]) -> Result<ExtrinsicsSolution, String> {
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
        solved.map_err(|e| e.to_string())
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

    /// The sheet's absolute `camera_from_world` of an earlier frame, for this frame's markers:
    /// only when the camera is shown not to have moved since (`still_since`).
    fn sheet_pose_while_still(&self, input: &FrameInput) -> Option<Pose> {
        let since = self.still_since.map_or(input.sequence, |(since, _)| since);
        self.absolute_fixes
            .iter()
            .rev()
            .find(|f| {
                self.is_fresh(f, input.sequence)
                    && f.sequence <= input.sequence
                    && (f.sequence == input.sequence || since <= f.sequence)
            })
            .map(|f| f.camera_from_world)
    }

    /// Whether the camera stayed still from the last frame to this one, carried on from the
    /// frames before: two or more claws anchored in both frames are compared (one leg swings at
    /// a time, so the chain goes on as the legs take turns). The drift is the median claw's
    /// move summed over the frames (a landing claw's marker still moving a few px is not it); a
    /// pan moves them all. A chain broken starts again at this frame.
    fn still_chain(
        &self,
        input: &FrameInput,
        anchored: &dyn Fn(u32) -> bool,
    ) -> Option<(u64, Vector2<f64>)> {
        let mut moves: Vec<Vector2<f64>> = self
            .robot
            .claws
            .iter()
            .filter(|c| anchored(c.claw))
            .filter_map(|c| {
                let before = self.last_frame.get(&c.claw)?;
                let (_, now) = input.markers.iter().find(|(id, _)| *id == c.marker_id)?;
                Some(marker_centre_px(now) - marker_centre_px(before))
            })
            .collect();
        let restart = Some((input.sequence, Vector2::zeros()));
        if moves.len() < 2 {
            return restart;
        }
        moves.sort_by(|a, b| a.norm().total_cmp(&b.norm()));
        // Of two, the smaller (as the markers' watch takes them).
        let median = moves[(moves.len() - 1) / 2];
        match self.still_since {
            Some((since, drift)) if (drift + median).norm() <= STILL_CAMERA_PX => {
                Some((since, drift + median))
            }
            _ => restart,
        }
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
        let unchecked_cycles = sgloc_runtime::controller::cycles_without_a_frame(&input.gait);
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
        self.last_frame = self
            .robot
            .claws
            .iter()
            .filter(|c| anchored(c.claw))
            .filter_map(|c| {
                input
                    .markers
                    .iter()
                    .find(|(id, _)| *id == c.marker_id)
                    .map(|(_, corners)| (c.claw, *corners))
            })
            .collect();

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
        for (slot, spec) in self.robot.claws.iter().take(MAX_CLAWS).enumerate() {
            let mut obs = ClawObservation {
                claw: spec.claw,
                marker_id: spec.marker_id,
                ..Default::default()
            };
            if anchored(spec.claw) && input.anchored_mask.is_some() {
                obs.claw_flags |= CLAW_ANCHORED;
            }
            if let (Some(_), Some((_, corners))) = (
                &self.current,
                input.markers.iter().find(|(id, _)| *id == spec.marker_id),
            ) {
                let started = std::time::Instant::now();
                let estimate = self.estimate_claw(spec.claw, corners);
                claw_estimate_ns.push(started.elapsed().as_nanos() as u64);
                if let Some(e) = estimate {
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

    /// The pending install on this frame: checked against the sheet and the claw pattern,
    /// solved, and refused when the sheet sees a claw elsewhere, the entry does not hold the
    /// robot's claw pattern, or the markers do not fit the entry.
    fn try_install(
        &mut self,
        input: &FrameInput,
        pending: &PendingInstall,
        anchored: &dyn Fn(u32) -> bool,
        changes: &mut Vec<Change>,
    ) -> Option<InstallCheck> {
        let (sequence, time) = (input.sequence, input.capture_time_ns);
        let mut check = install::check(
            &self.camera,
            &self.robot,
            &self.sheet,
            self.fresh_sheet_fix(sequence),
            pending,
            &input.markers,
            anchored,
            self.settings.corner_sigma_px,
        );
        let state = check.sheet_state;
        let tubes = match pending {
            PendingInstall::Entry(claws) => claws.clone(),
            PendingInstall::FromSheet { dry_run } => {
                let seen = check.sheet_tubes();
                let listed: Vec<String> =
                    seen.iter().map(|(c, t)| format!("claw {c} {t}")).collect();
                let missing: Vec<u32> = self
                    .robot
                    .claws
                    .iter()
                    .map(|c| c.claw)
                    .filter(|c| !seen.iter().any(|(s, _)| s == c))
                    .collect();
                if state != SheetState::Absolute {
                    // The sheet cannot say: a dry run is answered; an install waits for it
                    // (the robot may uncover the outline), said once.
                    if *dry_run {
                        self.install = None;
                    }
                    if *dry_run || self.last_missing.as_ref() != Some(&missing) {
                        self.last_missing = Some(missing.clone());
                        let message = format!(
                            "install from the sheet: the sheet's registration is {}; the claws' tubes need it absolute",
                            state.name()
                        );
                        changes.push(self.waiting(input, missing, message));
                        return Some(install::message(
                            &check,
                            InstallVerdict::SheetCannotSay,
                            0.0,
                            sequence,
                            time,
                        ));
                    }
                    return None;
                }
                if seen.len() < 3 {
                    if self.last_missing.as_ref() != Some(&missing) {
                        self.last_missing = Some(missing.clone());
                        let message = format!("install from the sheet waits for three claws' markers in one frame: the markers of claws {missing:?} are not seen");
                        changes.push(self.waiting(input, missing, message));
                    }
                    return None;
                }
                if *dry_run {
                    self.install = None;
                    self.last_missing = None;
                    changes.push(self.waiting(
                        input,
                        missing,
                        format!(
                            "the sheet sees {} (nothing installed: confirm to install)",
                            listed.join(", ")
                        ),
                    ));
                    return Some(install::message(
                        &check,
                        InstallVerdict::Proposed,
                        0.0,
                        sequence,
                        time,
                    ));
                }
                seen
            }
        };
        let disagreeing: Vec<u32> = check.disagreeing().map(|c| c.claw).collect();
        if !disagreeing.is_empty() {
            self.install = None;
            self.last_missing = None;
            changes.push(Change {
                refused: true,
                ..self.waiting(input, disagreeing, install::refusal(&check, &self.names))
            });
            return Some(install::message(
                &check,
                InstallVerdict::RefusedBySheet,
                0.0,
                sequence,
                time,
            ));
        }
        // The sheet checks only the claws whose markers it sees; the pattern holds every
        // entered claw, seen or not.
        if let PendingInstall::Entry(entered) = pending {
            let verdict = install::pattern_check(&self.robot, &self.sheet, entered);
            if check.apply_pattern(&verdict) {
                let message = install::pattern_refusal(&verdict, entered, &self.names);
                let off: Vec<u32> = check
                    .claws
                    .iter()
                    .filter(|c| c.off_pattern)
                    .map(|c| c.claw)
                    .collect();
                self.install = None;
                self.last_missing = None;
                changes.push(Change {
                    refused: true,
                    ..self.waiting(input, off, message)
                });
                return Some(install::message(
                    &check,
                    InstallVerdict::RefusedByPattern,
                    0.0,
                    sequence,
                    time,
                ));
            }
        }
        let (found, missing) = self.anchored_markers(&tubes, &input.markers);
        if found.len() < 3 {
            if self.last_missing.as_ref() != Some(&missing) {
                self.last_missing = Some(missing.clone());
                let message = format!(
                    "install entry waits for three of its claws' markers in one frame: the markers of claws {missing:?} are not seen"
                );
                changes.push(self.waiting(input, missing, message));
            }
            return None;
        }
        let s = match self.solve(&found) {
            Ok(s) => s,
            Err(e) => {
                changes.push(self.waiting(
                    input,
                    missing,
                    format!("install: the solve failed: {e}"),
                ));
                return None;
            }
        };
        for (m, rms) in found.iter().zip(&s.marker_rms_px) {
            if let Some(c) = check.claws.iter_mut().find(|c| c.claw == m.claw.claw) {
                c.marker_rms_px = *rms;
            }
        }
        if s.rms_px > self.settings.max_install_rms_px {
            // The claw that does not fit: the one whose leaving out lets the others fit (the
            // solve spreads one wrong tube over every marker, so the largest residual need not
            // be its own); failing that, the largest residual.
            let limit = self.settings.max_install_rms_px;
            let left_out = (found.len() >= 4)
                .then(|| {
                    (0..found.len())
                        .filter_map(|k| {
                            let others: Vec<AnchoredMarker> = found
                                .iter()
                                .enumerate()
                                .filter(|(i, _)| *i != k)
                                .map(|(_, m)| m.clone())
                                .collect();
                            self.solve(&others).ok().map(|o| (k, o.rms_px))
                        })
                        .min_by(|a, b| a.1.total_cmp(&b.1))
                        .filter(|(_, rms)| *rms <= limit)
                })
                .flatten();
            let (worst, how) = match left_out {
                Some((k, rms)) => (
                    found[k].claw.claw,
                    format!("the other claws fit to {rms:.2} px without it"),
                ),
                None => {
                    let (m, r) = found
                        .iter()
                        .zip(&s.marker_rms_px)
                        .max_by(|a, b| a.1.total_cmp(b.1))
                        .expect("three markers");
                    (
                        m.claw.claw,
                        format!("its marker fits worst ({r:.2} px); more than one claw may be off"),
                    )
                }
            };
            if let Some(c) = check.claws.iter_mut().find(|c| c.claw == worst) {
                c.worst_fit = true;
            }
            let tube = tubes
                .iter()
                .find(|(c, _)| *c == worst)
                .map(|(_, t)| *t)
                .expect("an entered claw");
            self.install = None;
            self.last_missing = None;
            let message = format!(
                "install entry refused: the markers do not fit the entered tubes (RMS {:.2} px, over the {limit:.2} px an entry may leave): claw {worst} does not fit ({how}); check claw {worst}'s tube {}. Nothing is installed",
                s.rms_px,
                self.names.label(tube)
            );
            changes.push(Change {
                refused: true,
                ..self.waiting(input, vec![worst], message)
            });
            return Some(install::message(
                &check,
                InstallVerdict::RefusedResidual,
                s.rms_px,
                sequence,
                time,
            ));
        }
        let verified = state == SheetState::Absolute
            && found.iter().all(|m| {
                check
                    .claws
                    .iter()
                    .any(|c| c.claw == m.claw.claw && c.sheet.is_some())
            });
        let verdict = if verified {
            InstallVerdict::Verified
        } else {
            InstallVerdict::Unverified
        };
        let current = self.adopt(&s, ExtrinsicsReason::Install, found.len(), sequence, time);
        self.window = VecDeque::from([CycleSighting {
            markers: found.clone(),
            start_rotation: s.camera_from_world.rotation,
        }]);
        self.known = tubes
            .iter()
            .map(|(claw, t)| {
                (
                    *claw,
                    KnownTube {
                        claw: *claw,
                        row: t.row,
                        col: t.col,
                    },
                )
            })
            .collect();
        self.rereference();
        self.standing.clear();
        self.reference_new(&input.markers, anchored, true);
        self.install = None;
        let source = match pending {
            PendingInstall::Entry(_) => "the entry",
            PendingInstall::FromSheet { .. } => "the sheet",
        };
        let witness = if verified {
            "every claw's tube confirmed by the sheet".to_owned()
        } else {
            format!(
                "UNVERIFIED: the sheet's registration is {}, so the tubes rest on the entry alone",
                state.name()
            )
        };
        changes.push(Change {
            message: format!(
                "install from {source}: extrinsics from {} markers, RMS {:.3} px{}; {witness}",
                found.len(),
                s.rms_px,
                if missing.is_empty() {
                    String::new()
                } else {
                    format!(" (claws {missing:?} not seen)")
                }
            ),
            current: Some(current),
            missing_claws: missing,
            reason: ExtrinsicsReason::Install,
            sequence,
            capture_time_ns: time,
            refused: false,
        });
        Some(install::message(&check, verdict, s.rms_px, sequence, time))
    }

    fn waiting(&self, input: &FrameInput, missing: Vec<u32>, message: String) -> Change {
        Change {
            current: self.current.clone(),
            missing_claws: missing,
            reason: ExtrinsicsReason::Waiting,
            sequence: input.sequence,
            capture_time_ns: input.capture_time_ns,
            message,
            refused: false,
        }
    }

    /// The camera moved if the standing claws' marker centres all shifted in the image (their
    /// tubes did not move). Then re-solve from where the old extrinsics put those claws.
    fn watch_camera(&mut self, input: &FrameInput, changes: &mut Vec<Change>) -> Option<f64> {
        if self.settings.camera_move_threshold_px <= 0.0
            || self.current.is_none()
            || self.install.is_some()
        {
            return None;
        }
        // (standing claw, its marker's corners now, its shift px)
        let mut seen: Vec<(StandingClaw, [Point2<f64>; 4], f64)> = Vec::new();
        for k in self.standing.values() {
            let Some(spec) = self.robot.claw(k.claw) else {
                continue;
            };
            if let Some((_, corners)) = input.markers.iter().find(|(id, _)| *id == spec.marker_id) {
                let now = marker_centre_px(corners);
                let reference = k.reference_px();
                seen.push((
                    *k,
                    *corners,
                    (now.x - reference.x).hypot(now.y - reference.y),
                ));
            }
        }
        // Three or more claws anchored through the last two frames whose markers jumped as one
        // turn of the camera moves them are a move between them (one leg swings at a time, and
        // a step is no turn): their last frame's places are the references. (A pan about the
        // sheet's normal turns the image about a point: near it, a marker shifts little.)
        let threshold = self.settings.camera_move_threshold_px;
        let mut jumps: Vec<(StandingClaw, [Point2<f64>; 4], f64)> = Vec::new();
        if !self.camera_moved {
            for (claw, before) in &self.last_frame {
                let Some(spec) = self.robot.claw(*claw) else {
                    continue;
                };
                let Some((_, corners)) = input.markers.iter().find(|(id, _)| *id == spec.marker_id)
                else {
                    continue;
                };
                let (b, a) = (marker_centre_px(before), marker_centre_px(corners));
                let Some(e) = self.estimate_claw(*claw, before) else {
                    continue;
                };
                let reference = StandingClaw {
                    claw: *claw,
                    reference_corners_px: *before,
                    position_mm: e.position_mm,
                };
                jumps.push((reference, *corners, (a - b).norm()));
            }
        }
        let jumped = jumps.len() >= 3 && median_shift(&jumps).is_some_and(|m| m > threshold) && {
            let before: Vec<Point2<f64>> = jumps.iter().map(|(k, _, _)| k.reference_px()).collect();
            let after: Vec<Point2<f64>> =
                jumps.iter().map(|(_, c, _)| marker_centre_px(c)).collect();
            camera_turn(&self.camera, &before, &after)
                .is_ok_and(|(_, rms_px)| rms_px <= MAX_TURN_RMS_PX)
        };
        let mut from_jumps = false;
        let median = median_shift(&seen);
        if !self.camera_moved {
            match median {
                Some(m) if m > self.settings.camera_move_threshold_px => self.move_frames += 1,
                Some(_) => self.move_frames = 0,
                None => {}
            }
            // Three or more standing claws all shifted is a move on the frame itself: no one
            // bad corner does that, and the next frames may show a leg or two stepping (the
            // claws that stood through the move are those that tell it).
            let all_shifted =
                seen.len() >= 3 && seen.iter().all(|(_, _, shift)| *shift > threshold);
            let by_standing =
                self.move_frames >= self.settings.camera_move_frames.max(1) || all_shifted;
            if by_standing || jumped {
                self.camera_moved = true;
                self.move_frames = self
                    .move_frames
                    .max(self.settings.camera_move_frames.max(1));
            }
            if !by_standing && jumped {
                seen = jumps;
                from_jumps = true;
            }
        }
        if self.camera_moved {
            // A claw referenced after the move (it landed meanwhile) did not shift, and the old
            // extrinsics put it in the wrong place: only the claws that shifted say where they
            // are. (The jumps' references are all from the frame before the move.)
            let stood: Vec<&(StandingClaw, [Point2<f64>; 4], f64)> = seen
                .iter()
                .filter(|(_, _, shift)| from_jumps || *shift > threshold)
                .collect();
            let claws: Vec<u32> = stood.iter().map(|(k, _, _)| k.claw).collect();
            // A pan-tilt head turns the camera about its centre: the turn follows from the
            // markers' centres before and after, from two claws on (not their corners: a
            // standing claw's marker turns with its leg as the body moves). Else (the camera
            // was moved or knocked) a full solve from where the old extrinsics put three or
            // more claws.
            let mut solved = None;
            if stood.len() >= 2 {
                let before: Vec<Point2<f64>> =
                    stood.iter().map(|(k, _, _)| k.reference_px()).collect();
                let after: Vec<Point2<f64>> =
                    stood.iter().map(|(_, c, _)| marker_centre_px(c)).collect();
                if let Ok((turn, rms_px)) = camera_turn(&self.camera, &before, &after) {
                    if rms_px <= MAX_TURN_RMS_PX {
                        let old = self
                            .current
                            .as_ref()
                            .expect("watched with extrinsics")
                            .camera_from_world;
                        let turned = Pose {
                            rotation: turn * old.rotation,
                            translation: turn * old.translation,
                        };
                        solved = Some((
                            turned,
                            rms_px,
                            format!("turned about its centre, from claws {claws:?}"),
                        ));
                    }
                }
            }
            if solved.is_none() && stood.len() >= 3 {
                let found: Vec<AnchoredMarker> = stood
                    .iter()
                    .filter_map(|(k, corners, _)| {
                        let spec = self.robot.claw(k.claw)?.clone();
                        Some(AnchoredMarker {
                            claw: spec,
                            claw_mm: k.position_mm,
                            corners_px: *corners,
                        })
                    })
                    .collect();
                if let Ok(s) = self.solve(&found) {
                    solved = Some((
                        s.camera_from_world,
                        s.rms_px,
                        format!("re-solved from claws {claws:?} where the old extrinsics saw them"),
                    ));
                }
            }
            if let Some((camera_from_world, rms_px, how)) = solved {
                self.window.clear();
                let current = self.adopt_pose(
                    camera_from_world,
                    rms_px,
                    ExtrinsicsReason::CameraMoved,
                    stood.len(),
                    input.sequence,
                    input.capture_time_ns,
                );
                // Every standing claw is referenced in this frame, under the new extrinsics.
                let now: BTreeMap<u32, [Point2<f64>; 4]> =
                    seen.iter().map(|(k, c, _)| (k.claw, *c)).collect();
                self.reference_standing_at(&now);
                changes.push(Change {
                    message: format!(
                        "camera moved (anchored markers shifted {:.1} px): {how}, RMS {rms_px:.3} px",
                        median_shift(&seen).unwrap_or(0.0)
                    ),
                    current: Some(current),
                    missing_claws: Vec::new(),
                    reason: ExtrinsicsReason::CameraMoved,
                    sequence: input.sequence,
                    capture_time_ns: input.capture_time_ns,
                    refused: false,
                });
            } else if self.move_frames == self.settings.camera_move_frames.max(1) {
                self.move_frames += 1; // say it once
                let missing: Vec<u32> = self
                    .robot
                    .claws
                    .iter()
                    .map(|c| c.claw)
                    .filter(|c| !claws.contains(c))
                    .collect();
                changes.push(self.waiting(
                    input,
                    missing,
                    format!(
                        "camera moved, but the {} claws seen that stood through it ({claws:?}) fit no turn of the camera, and a full solve needs three: keeping the extrinsics",
                        claws.len()
                    ),
                ));
            }
        }
        median
    }

    /// The snap stage's result for a frame. When a cycle completed there, the snapped claws'
    /// tubes become known, and with the dynamic update on, the extrinsics are re-solved from
    /// them (with at least three).
    pub fn snapped(&mut self, snapped: &SnappedClaws) -> Option<Change> {
        if snapped.events & EVENT_CYCLE_COMPLETE == 0 || self.current.is_none() {
            return None;
        }
        let usable: Vec<(u32, TubeId)> = snapped
            .claws()
            .iter()
            .filter(|c| c.claw_flags & CLAW_SNAPPED != 0 && c.claw_flags & CLAW_AMBIGUOUS == 0)
            .filter(|c| c.claw_flags & CLAW_ANCHORED != 0)
            .map(|c| {
                (
                    c.claw,
                    TubeId {
                        row: c.tube_row,
                        col: c.tube_col,
                    },
                )
            })
            .filter(|(claw, _)| self.robot.claw(*claw).is_some())
            .collect();
        let frame = self
            .recent
            .iter()
            .find(|f| f.sequence == snapped.sequence)
            .cloned();
        // A move seen late (the sheet answers frames late) on this frame or before it, taken up
        // after the frame's claws were estimated: they were placed under the extrinsics from
        // before the move, and their tubes may be off by the move. They are not taken (an
        // update from them would undo the move).
        if let Some(m) = frame.as_ref().and_then(|f| {
            self.adopted.iter().find(|a| {
                a.moved && a.version > f.extrinsics_version && a.sequence <= snapped.sequence
            })
        }) {
            let why = format!("its claws were placed under the extrinsics from before the camera move seen on frame {}: their tubes are not taken", m.sequence);
            return Some(self.kept(snapped, why));
        }
        let frame = frame.map(|f| (f.sequence, f.capture_time_ns, f.markers));
        for (claw, tube) in &usable {
            self.known.insert(
                *claw,
                KnownTube {
                    claw: *claw,
                    row: tube.row,
                    col: tube.col,
                },
            );
        }
        if !self.settings.dynamic_update {
            return None;
        }
        let Some((sequence, time, markers)) = frame else {
            return Some(self.kept(snapped, "its frame's markers are no longer held".into()));
        };
        // A claw the check corrected (or flagged) disagreed for a reason, often its marker
        // knocked off the axis: its tube stands, but its marker must not pull the camera.
        let trusted: Vec<(u32, TubeId)> = usable
            .iter()
            .copied()
            .filter(|(claw, _)| {
                snapped.claws().iter().any(|c| {
                    c.claw == *claw && c.claw_flags & (CLAW_CORRECTED | CLAW_NEEDS_REVIEW) == 0
                })
            })
            .collect();
        let (found, _) = self.anchored_markers(&trusted, &markers);
        if found.len() < 3 {
            return Some(self.kept(
                snapped,
                format!("{} snapped claws seen, the update needs 3", found.len()),
            ));
        }
        // With a claw unseen, a full pose from three claws has no equation to spare, and their
        // as-built markers go straight into it (at 1080p, 31-39 px markers, the fourth claw
        // came back 1-2 mm off). The camera's head creeps as the robot steps: it turns, and
        // stays where it is mounted. So the update solves one centre over the cycles since the
        // camera last moved, and this cycle's turn about it.
        let about = self
            .current
            .as_ref()
            .expect("checked above")
            .camera_from_world;
        self.window.push_back(CycleSighting {
            markers: found.clone(),
            start_rotation: about.rotation,
        });
        if self.window.len() > WINDOW_CYCLES {
            self.window.pop_front();
        }
        let partial = found.len() < self.robot.claws.len();
        let solved = if partial {
            let started = std::time::Instant::now();
            let cycles: Vec<CycleSighting> = self.window.iter().cloned().collect();
            let centre = Point3::from(about.inverse().translation);
            let s = solve_about_centre(
                &self.camera,
                self.robot.marker_size_mm,
                &cycles,
                &centre,
                cycles.len() > 1,
            )
            .map(|s| {
                (
                    *s.camera_from_world.last().expect("one pose a cycle"),
                    s.rms_px,
                )
            })
            .map_err(|e| e.to_string());
            self.solve_ns.push(started.elapsed().as_nanos() as u64);
            s
        } else {
            self.solve(&found).map(|s| (s.camera_from_world, s.rms_px))
        };
        match solved {
            Ok((camera_from_world, rms_px)) => {
                let current = self.adopt_pose(
                    camera_from_world,
                    rms_px,
                    ExtrinsicsReason::DynamicUpdate,
                    found.len(),
                    sequence,
                    time,
                );
                self.rereference();
                let how = if partial {
                    format!(
                        " of {}: the camera's turn, about its centre from {} cycles",
                        self.robot.claws.len(),
                        self.window.len()
                    )
                } else {
                    String::new()
                };
                Some(Change {
                    message: format!(
                        "cycle {}: dynamic update from {} snapped claws{how}, RMS {:.3} px",
                        snapped.cycle,
                        found.len(),
                        rms_px
                    ),
                    current: Some(current),
                    missing_claws: Vec::new(),
                    reason: ExtrinsicsReason::DynamicUpdate,
                    sequence,
                    capture_time_ns: time,
                    refused: false,
                })
            }
            Err(e) => Some(self.kept(snapped, format!("the solve failed: {e}"))),
        }
    }

    fn kept(&self, snapped: &SnappedClaws, why: String) -> Change {
        Change {
            current: self.current.clone(),
            missing_claws: Vec::new(),
            reason: ExtrinsicsReason::Waiting,
            sequence: snapped.sequence,
            capture_time_ns: snapped.capture_time_ns,
            message: format!("cycle {}: extrinsics kept ({why})", snapped.cycle),
            refused: false,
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

/// The median of the claws' shifts, px; of two, the smaller (the mean of two would take one
/// knocked marker for a camera move).
fn median_shift(seen: &[(StandingClaw, [Point2<f64>; 4], f64)]) -> Option<f64> {
    let mut shifts: Vec<f64> = seen.iter().map(|s| s.2).collect();
    shifts.sort_by(f64::total_cmp);
    let n = shifts.len();
    match n {
        0 | 1 => None,
        2 => Some(shifts[0]),
        _ if n % 2 == 1 => Some(shifts[n / 2]),
        _ => Some(0.5 * (shifts[n / 2 - 1] + shifts[n / 2])),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector2, Vector3};
    use sgloc_geometry::claw::marker_corners;
    use sgloc_geometry::tubesheet::hualong_one;
    use sgloc_msgs::{
        SnappedClaw, INSTALL_CLAW_OFF_PATTERN, INSTALL_CLAW_PATTERN_PLACED, INSTALL_CLAW_WORST_FIT,
    };

    fn camera() -> CameraModel {
        CameraModel::new(
            1300.0,
            1300.0,
            1280.0,
            720.0,
            Default::default(),
            2560,
            1440,
        )
    }

    fn truth_pose(pan: f64) -> Pose {
        let r = Rotation3::from_euler_angles(0.01, pan, 0.02);
        Pose {
            rotation: r,
            translation: -(r * Vector3::new(1400.0, 800.0, -1450.0)),
        }
    }

    fn sheet() -> TubeSheet {
        TubeSheet::Lattice(hualong_one())
    }

    const INSTALL: [(u32, TubeId); 4] = [
        (1, TubeId { row: 41, col: 43 }),
        (2, TubeId { row: 41, col: 25 }),
        (3, TubeId { row: 36, col: 25 }),
        (4, TubeId { row: 36, col: 43 }),
    ];

    /// Markers of claws standing in `tubes`, seen by `pose`, each at its own yaw.
    fn markers(pose: &Pose, tubes: &[(u32, TubeId)]) -> Vec<(u32, [Point2<f64>; 4])> {
        markers_turned(pose, tubes, 0.0)
    }

    /// `markers`, each turned `turn` rad more about its claw (its leg turned as the body moved).
    fn markers_turned(
        pose: &Pose,
        tubes: &[(u32, TubeId)],
        turn: f64,
    ) -> Vec<(u32, [Point2<f64>; 4])> {
        let robot = RobotModel::paper_default();
        tubes
            .iter()
            .map(|(claw, tube)| {
                let spec = robot.claw(*claw).unwrap();
                let c = sheet().centre(*tube).unwrap();
                let yaw = 0.3 * *claw as f64 - 0.5 + turn;
                let mut px = [Point2::origin(); 4];
                for (o, m) in px.iter_mut().zip(marker_corners(45.0).iter()) {
                    let local = Vector2::new(m.x, -m.y);
                    let turned = nalgebra::Rotation2::new(yaw) * local;
                    let w = nalgebra::Point3::new(
                        c.x + turned.x,
                        c.y + turned.y,
                        -spec.marker_depth_mm,
                    );
                    *o = camera().project(&pose.transform(&w)).unwrap();
                }
                (spec.marker_id, px)
            })
            .collect()
    }

    fn core(dynamic: bool) -> ExtrinsicsCore {
        ExtrinsicsCore::new(
            camera(),
            RobotModel::paper_default(),
            sheet(),
            Settings {
                method: Method::Plane,
                dynamic_update: dynamic,
                corner_sigma_px: 0.1,
                camera_move_threshold_px: 4.0,
                camera_move_frames: 2,
                max_install_rms_px: 2.0,
                sheet_connected: false,
                sheet_move_threshold_px: 1.0,
            },
        )
    }

    fn input(
        sequence: u64,
        markers: Vec<(u32, [Point2<f64>; 4])>,
        gait: Vec<GaitEvent>,
    ) -> FrameInput {
        FrameInput {
            sequence,
            capture_time_ns: sequence * 10,
            markers,
            anchored_mask: Some(0b1111),
            gait,
        }
    }

    #[test]
    fn install_needs_three_markers_and_names_the_missing_claws() {
        let mut core = core(true);
        core.set_install(INSTALL.to_vec()).unwrap();
        let out = core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL[..2]), vec![]));
        assert_eq!(out.changes.len(), 1);
        assert_eq!(out.changes[0].reason, ExtrinsicsReason::Waiting);
        assert_eq!(out.changes[0].missing_claws, vec![3, 4]);
        assert!(out.changes[0].message.contains("[3, 4]"));
        assert_eq!(out.estimates.extrinsics_version, 0);
        // The same frame again says nothing new.
        assert!(core
            .frame(&input(1, markers(&truth_pose(0.0), &INSTALL[..2]), vec![]))
            .changes
            .is_empty());
        let out = core.frame(&input(2, markers(&truth_pose(0.0), &INSTALL[..3]), vec![]));
        assert_eq!(out.changes[0].reason, ExtrinsicsReason::Install);
        let got = out.changes[0].current.as_ref().unwrap().camera_from_world;
        assert!((got.inverse().translation - truth_pose(0.0).inverse().translation).norm() < 1e-4);
        // Every seen claw is estimated at its tube.
        for (claw, e) in &out.claws {
            let tube = INSTALL.iter().find(|(c, _)| c == claw).unwrap().1;
            assert!((e.position_mm - sheet().centre(tube).unwrap()).norm() < 1e-4);
        }
        assert!(core
            .set_install(vec![(9, TubeId { row: 1, col: 1 })])
            .is_err());
    }

    /// An entry naming a cell no claw anchors in is refused saying what the cell is, in the
    /// plant's numbering: a sleeved tube, a tie rod's cell, a cell off the sheet.
    #[test]
    fn an_entry_in_a_cell_that_takes_no_claw_says_what_the_cell_is() {
        use sgloc_geometry::numbering::{Numbering, TubeNames};
        use sgloc_geometry::tubesheet::TubeMap;
        let (sleeved, rod) = (INSTALL[0].1, INSTALL[1].1);
        let mut csv = String::from("row,col,x_mm,y_mm,status\n");
        for t in hualong_one().tubes() {
            let status = if t.id == sleeved {
                "sleeved"
            } else if t.id == rod {
                "tie_rod"
            } else {
                "ok"
            };
            csv += &format!(
                "{},{},{:.4},{:.4},{status}\n",
                t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
            );
        }
        let sheet = TubeSheet::Map(
            TubeMap::from_csv(&csv, 25.0)
                .unwrap()
                .with_lattice(&hualong_one())
                .unwrap(),
        );
        let numbering = Numbering {
            format: "T{row}/{col}".into(),
            ..Numbering::default()
        };
        let names = TubeNames::new(&sheet, &numbering).unwrap();
        let mut core = ExtrinsicsCore {
            sheet,
            ..core(true)
        }
        .with_names(names);
        let e = core.set_install(INSTALL.to_vec()).unwrap_err();
        assert!(
            e.contains("claw 1: tube T41/43 is sleeved (no claw anchors there)"),
            "{e}"
        );
        let e = core.set_install(INSTALL[1..].to_vec()).unwrap_err();
        assert!(e.contains("claw 2: tube T41/25 is tie rod"), "{e}");
        let e = core
            .set_install(vec![
                (1, TubeId { row: 900, col: 1 }),
                INSTALL[2],
                INSTALL[3],
            ])
            .unwrap_err();
        assert!(e.contains("is not a tube of the sheet"), "{e}");
    }

    fn snapped_at(sequence: u64, tubes: &[(u32, TubeId)]) -> SnappedClaws {
        let mut s = SnappedClaws {
            sequence,
            events: EVENT_CYCLE_COMPLETE,
            cycle: 1,
            ..Default::default()
        };
        for (i, (claw, t)) in tubes.iter().enumerate() {
            s.claws[i] = SnappedClaw {
                claw: *claw,
                claw_flags: CLAW_SEEN | CLAW_ANCHORED | CLAW_SNAPPED,
                tube_row: t.row,
                tube_col: t.col,
                ..Default::default()
            };
        }
        s.claw_count = tubes.len() as u32;
        s
    }

    /// After an outage one frame brings the events of cycles it did not see: a cycle whose
    /// claws were released again is unchecked, and the frame is no cycle's check; a frame
    /// with a completion and no release after it is that cycle's check.
    #[test]
    fn a_frame_after_an_outage_is_no_check_of_the_cycles_it_missed() {
        let mut core = core(true);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
        let event = |kind: GaitEventKind, cycle: u32| GaitEvent {
            kind: kind as u32,
            cycle,
            ..Default::default()
        };
        let released = GaitEvent {
            kind: GaitEventKind::LegReleased as u32,
            cycle: 0,
            claw: 1,
            ..Default::default()
        };
        let mut missed = Vec::new();
        for cycle in 1..=2 {
            missed.extend([
                event(GaitEventKind::CycleStarted, cycle),
                released,
                event(GaitEventKind::CycleComplete, cycle),
            ]);
        }
        missed.extend([event(GaitEventKind::CycleStarted, 3), released]);
        let out = core.frame(&input(40, vec![], missed));
        assert_eq!(
            out.estimates.events & EVENT_CYCLE_COMPLETE,
            0,
            "mid-cycle 3, a claw in the air: no check"
        );
        assert_eq!(out.estimates.cycle, 3);
        assert_eq!(out.unchecked_cycles, vec![1, 2]);
        // Cycle 3 completes; the frame of its completion is skipped, and the next one comes
        // as the body starts cycle 4 (no claw released yet): it is cycle 3's check.
        let out = core.frame(&input(
            41,
            vec![],
            vec![
                event(GaitEventKind::CycleComplete, 3),
                event(GaitEventKind::CycleStarted, 4),
            ],
        ));
        assert_eq!(
            out.estimates.events & EVENT_CYCLE_COMPLETE,
            EVENT_CYCLE_COMPLETE
        );
        assert_eq!(out.estimates.cycle, 3);
        assert!(out.unchecked_cycles.is_empty());
        let out = core.frame(&input(42, vec![], vec![]));
        assert_eq!(out.estimates.cycle, 4);
    }

    fn sheet_fix(pose: Pose, state: SheetState) -> SheetFix {
        SheetFix {
            camera_from_world: pose,
            state,
            fits: true,
            sequence: 0,
            capture_time_ns: 0,
        }
    }

    fn moved(tubes: &[(u32, TubeId)], rows: i32, cols: i32) -> Vec<(u32, TubeId)> {
        tubes
            .iter()
            .map(|(c, t)| {
                (
                    *c,
                    TubeId {
                        row: t.row + rows,
                        col: t.col + cols,
                    },
                )
            })
            .collect()
    }

    /// An entry the sheet contradicts is refused before anything is installed, naming each
    /// claw with its entered tube and the sheet's: the whole pattern moved a step each way, and
    /// one claw mistyped; the true entry is installed and verified.
    #[test]
    fn an_install_the_sheet_contradicts_is_refused_naming_both_tubes() {
        let seen = jittered(markers(&truth_pose(0.0), &INSTALL), 0.2, 3);
        let fix = sheet_fix(truth_pose(0.0), SheetState::Absolute);
        // The pattern one step along the rows, the columns, the diagonal, and each claw alone.
        // Each wrong entry, with the step the whole pattern was moved by (none: one claw).
        type Entry = Vec<(u32, TubeId)>;
        let mut wrong: Vec<(Entry, Option<(i32, i32)>)> =
            [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1)]
                .iter()
                .map(|&(r, c)| (moved(&INSTALL, r, c), Some((r, c))))
                .collect();
        for k in 0..INSTALL.len() {
            let mut one = INSTALL.to_vec();
            one[k].1.col += 1;
            wrong.push((one, None));
        }
        for (entry, shift) in wrong {
            let mut ext = core(true);
            ext.set_sheet(fix);
            ext.set_install(entry.clone()).unwrap();
            let out = ext.frame(&input(0, seen.clone(), vec![]));
            let check = out.install_check.expect("an answer");
            assert_eq!(
                InstallVerdict::from_u32(check.verdict),
                Some(InstallVerdict::RefusedBySheet),
                "{entry:?}"
            );
            assert!(
                ext.current().is_none() && !ext.install_pending(),
                "nothing installed from {entry:?}"
            );
            assert_eq!(
                out.estimates
                    .claws()
                    .iter()
                    .filter(|c| c.claw_flags & CLAW_SEEN != 0)
                    .count(),
                0,
                "no claw placed"
            );
            let message = &out.changes.last().unwrap().message;
            for ((claw, entered), (_, truth)) in entry.iter().zip(INSTALL.iter()) {
                if entered != truth {
                    assert!(
                        message.contains(&format!(
                            "claw {claw} entered {entered}, the sheet sees it in {truth}"
                        )),
                        "{message}"
                    );
                }
            }
            assert_eq!(check.pattern_shifted != 0, shift.is_some(), "{message}");
            if let Some((r, c)) = shift {
                assert_eq!((check.shift_rows, check.shift_cols), (r, c));
                assert!(message.contains("whole pattern"), "{message}");
            }
        }
        let mut ext = core(true);
        ext.set_sheet(fix);
        ext.set_install(INSTALL.to_vec()).unwrap();
        let out = ext.frame(&input(0, seen.clone(), vec![]));
        assert_eq!(
            out.install_check.map(|c| c.verdict),
            Some(InstallVerdict::Verified as u32)
        );
        assert!(ext.current().is_some());
        // A registration of a frame long before the install's is no check of it (the stage
        // waits for the sheet's view of the install's frame): the entry stands, unverified.
        let mut ext = core(true);
        ext.set_sheet(fix);
        ext.set_install(moved(&INSTALL, 1, 0)).unwrap();
        let out = ext.frame(&input(SHEET_FIX_FRAMES + 10, seen.clone(), vec![]));
        assert_eq!(
            out.install_check.map(|c| c.verdict),
            Some(InstallVerdict::Unverified as u32)
        );
        // Only relative: the entry stands, unverified.
        let mut ext = core(true);
        ext.set_sheet(sheet_fix(truth_pose(0.0), SheetState::Relative));
        ext.set_install(moved(&INSTALL, 1, 0)).unwrap();
        let out = ext.frame(&input(0, seen, vec![]));
        assert_eq!(
            out.install_check.map(|c| c.verdict),
            Some(InstallVerdict::Unverified as u32)
        );
        assert!(out.changes.last().unwrap().message.contains("UNVERIFIED"));
    }

    /// Without a sheet, markers that do not fit an entry holding the claw pattern (claw k's
    /// leg stands a tube off the pattern, the entry says it does not) leave the solve far above
    /// the corner noise: refused, naming that claw. The true entry at the same noise is
    /// installed.
    #[test]
    fn an_install_the_markers_do_not_fit_is_refused_naming_the_claw() {
        for k in 0..INSTALL.len() {
            let mut standing = INSTALL.to_vec();
            standing[k].1.row += 1;
            let seen = jittered(markers(&truth_pose(0.0), &standing), 0.3, 5);
            let mut ext = core(true);
            ext.set_install(INSTALL.to_vec()).unwrap();
            let out = ext.frame(&input(0, seen.clone(), vec![]));
            let check = out.install_check.expect("an answer");
            assert_eq!(
                InstallVerdict::from_u32(check.verdict),
                Some(InstallVerdict::RefusedResidual),
                "claw {}",
                INSTALL[k].0
            );
            assert!(ext.current().is_none());
            let worst = check
                .claws()
                .iter()
                .find(|c| c.flags & INSTALL_CLAW_WORST_FIT != 0)
                .map(|c| c.claw);
            assert_eq!(worst, Some(INSTALL[k].0), "rms {}", check.rms_px);
            assert!(out.changes.last().unwrap().message.contains(&format!(
                "check claw {}'s tube {}",
                INSTALL[k].0, INSTALL[k].1
            )));
        }
        let seen = jittered(markers(&truth_pose(0.0), &INSTALL), 0.3, 5);
        let mut ext = core(true);
        ext.set_install(INSTALL.to_vec()).unwrap();
        let out = ext.frame(&input(0, seen, vec![]));
        assert_eq!(
            out.install_check.map(|c| c.verdict),
            Some(InstallVerdict::Unverified as u32)
        );
    }

    /// An entry off the robot's claw pattern is refused whether or not the camera sees the
    /// claw's marker or the sheet can place it: one claw of four a tube off is named with the
    /// tube the other three put it in (with and without its marker, with an absolute sheet and
    /// with none); one of three is named with the two it disagrees with. Nothing is installed.
    #[test]
    fn an_install_off_the_claw_pattern_is_refused_naming_the_claw() {
        let all = jittered(markers(&truth_pose(0.0), &INSTALL), 0.2, 7);
        let fix = sheet_fix(truth_pose(0.0), SheetState::Absolute);
        for k in 0..INSTALL.len() {
            for (dr, dc) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let mut entry = INSTALL.to_vec();
                entry[k].1.row += dr;
                entry[k].1.col += dc;
                let claw = entry[k].0;
                let spec = RobotModel::paper_default().claw(claw).unwrap().clone();
                // Its marker unseen: neither the sheet nor the solve can check it.
                let unseen: Vec<_> = all
                    .iter()
                    .filter(|(id, _)| *id != spec.marker_id)
                    .cloned()
                    .collect();
                for (sheet, seen) in [
                    (Some(fix), unseen.clone()),
                    (None, unseen),
                    (None, all.clone()),
                ] {
                    let mut ext = core(true);
                    if let Some(f) = sheet {
                        ext.set_sheet(f);
                    }
                    ext.set_install(entry.clone()).unwrap();
                    let out = ext.frame(&input(0, seen, vec![]));
                    let check = out.install_check.expect("an answer");
                    assert_eq!(
                        InstallVerdict::from_u32(check.verdict),
                        Some(InstallVerdict::RefusedByPattern),
                        "{entry:?}"
                    );
                    assert!(ext.current().is_none() && !ext.install_pending());
                    let named = check
                        .claws()
                        .iter()
                        .find(|c| c.flags & INSTALL_CLAW_OFF_PATTERN != 0)
                        .expect("the claw off the pattern");
                    assert_eq!(named.claw, claw);
                    assert!(named.flags & INSTALL_CLAW_PATTERN_PLACED != 0);
                    assert_eq!(
                        (named.pattern_row, named.pattern_col),
                        (INSTALL[k].1.row, INSTALL[k].1.col)
                    );
                    let change = out.changes.last().unwrap();
                    assert!(change.refused);
                    assert!(
                        change.message.contains(&format!(
                            "claw {claw} entered {}, but the robot's claw pattern puts it in {}",
                            entry[k].1, INSTALL[k].1
                        )),
                        "{}",
                        change.message
                    );
                }
            }
        }
        // Three claws entered, one off: two against one, so no claw is named as the one off.
        let mut three = INSTALL[..3].to_vec();
        three[0].1.col += 1;
        let mut ext = core(true);
        ext.set_install(three).unwrap();
        let out = ext.frame(&input(0, all.clone(), vec![]));
        let check = out.install_check.expect("an answer");
        assert_eq!(check.verdict, InstallVerdict::RefusedByPattern as u32);
        let message = &out.changes.last().unwrap().message;
        assert!(message.contains("no three claws agree"), "{message}");
        assert!(check
            .claws()
            .iter()
            .all(|c| c.flags & INSTALL_CLAW_PATTERN_PLACED == 0));
        // The true entry holds the pattern with a claw's marker unseen: installed.
        let mut ext = core(true);
        ext.set_install(INSTALL.to_vec()).unwrap();
        let out = ext.frame(&input(0, all[1..].to_vec(), vec![]));
        assert_eq!(
            out.install_check.map(|c| c.verdict),
            Some(InstallVerdict::Unverified as u32)
        );
    }

    /// No count: the sheet's tubes are proposed (a dry run installs nothing), then installed.
    #[test]
    fn an_install_from_the_sheet_needs_an_absolute_registration() {
        let seen = markers(&truth_pose(0.0), &INSTALL);
        let mut ext = core(true);
        ext.set_sheet(sheet_fix(truth_pose(0.0), SheetState::Relative));
        ext.set_install_from_sheet(false);
        let out = ext.frame(&input(0, seen.clone(), vec![]));
        assert_eq!(
            out.install_check.map(|c| c.verdict),
            Some(InstallVerdict::SheetCannotSay as u32)
        );
        assert!(ext.current().is_none() && ext.install_pending());
        ext.set_sheet(sheet_fix(truth_pose(0.0), SheetState::Absolute));
        ext.set_install_from_sheet(true);
        let out = ext.frame(&input(1, seen.clone(), vec![]));
        let check = out.install_check.unwrap();
        assert_eq!(check.verdict, InstallVerdict::Proposed as u32);
        let proposed: Vec<(u32, TubeId)> = check
            .claws()
            .iter()
            .map(|c| {
                (
                    c.claw,
                    TubeId {
                        row: c.sheet_row,
                        col: c.sheet_col,
                    },
                )
            })
            .collect();
        assert_eq!(proposed, INSTALL.to_vec());
        assert!(ext.current().is_none() && !ext.install_pending());
        ext.set_install_from_sheet(false);
        let out = ext.frame(&input(2, seen, vec![]));
        assert_eq!(
            out.install_check.map(|c| c.verdict),
            Some(InstallVerdict::Verified as u32)
        );
        let known: Vec<(u32, TubeId)> = ext
            .known_tubes()
            .map(|k| {
                (
                    k.claw,
                    TubeId {
                        row: k.row,
                        col: k.col,
                    },
                )
            })
            .collect();
        assert_eq!(known, INSTALL.to_vec());
    }

    /// Corners off by a fixed pseudo-random pattern of up to `px`.
    fn jittered(
        mut m: Vec<(u32, [Point2<f64>; 4])>,
        px: f64,
        seed: u64,
    ) -> Vec<(u32, [Point2<f64>; 4])> {
        let mut state = seed;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 2.0 * px
        };
        for (_, corners) in &mut m {
            for c in corners.iter_mut() {
                *c += Vector2::new(next(), next());
            }
        }
        m
    }

    /// Every claw stepped four columns on from its install tube (released and anchored again in
    /// cycle 1): their tubes, and the gait events.
    fn every_claw_stepped() -> (Vec<(u32, TubeId)>, Vec<GaitEvent>) {
        every_claw_stepped_on(&INSTALL, 1)
    }

    /// Every claw stepped four columns on from `tubes` in `cycle`.
    fn every_claw_stepped_on(
        tubes: &[(u32, TubeId)],
        cycle: u32,
    ) -> (Vec<(u32, TubeId)>, Vec<GaitEvent>) {
        let moved: Vec<(u32, TubeId)> = tubes
            .iter()
            .map(|(c, t)| {
                (
                    *c,
                    TubeId {
                        row: t.row,
                        col: t.col + 4,
                    },
                )
            })
            .collect();
        let gait = moved
            .iter()
            .flat_map(|(claw, _)| {
                [GaitEventKind::LegReleased, GaitEventKind::LegAnchored].map(|kind| GaitEvent {
                    kind: kind as u32,
                    cycle,
                    claw: *claw,
                    ..Default::default()
                })
            })
            .collect();
        (moved, gait)
    }

    /// An update that sees three claws solves the camera's turn about its centre: the head
    /// crept between cycles, and the claw unseen comes back where the turned camera sees it,
    /// nearer than a full pose solved from the three alone puts it.
    #[test]
    fn an_update_from_three_claws_solves_the_cameras_turn() {
        let mut core = core(true);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(
            0,
            jittered(markers(&truth_pose(0.0), &INSTALL), 0.3, 1),
            vec![],
        ));
        let robot = RobotModel::paper_default();
        let claw1 = robot.claw(1).unwrap().clone();
        // Where a pose sees claw 1's marker centre in a tube, against where the truth does.
        let miss = |pose: &Pose, crept: &Pose, tube: TubeId| {
            let at = sheet().centre(tube).unwrap();
            let px = |p: &Pose| {
                sgloc_geometry::extrinsics::project_claw_marker(&camera(), p, &claw1, &at).unwrap()
            };
            (px(pose) - px(crept)).norm()
        };
        let mut tubes = INSTALL.to_vec();
        for cycle in 1..=2u32 {
            // The head creeps 0.5 mrad a cycle; claw 1 is under a hose.
            let crept = truth_pose(0.0005 * cycle as f64);
            let (moved, mut gait) = every_claw_stepped_on(&tubes, cycle);
            gait.push(GaitEvent {
                kind: GaitEventKind::CycleComplete as u32,
                cycle,
                ..Default::default()
            });
            let sequence = 5 * cycle as u64;
            let seen = jittered(markers(&crept, &moved[1..]), 0.3, 2 + cycle as u64);
            core.frame(&input(sequence, seen.clone(), gait));
            let change = core.snapped(&snapped_at(sequence, &moved[1..])).unwrap();
            assert_eq!(change.reason, ExtrinsicsReason::DynamicUpdate);
            let how = format!(
                "3 snapped claws of 4: the camera's turn, about its centre from {} cycles, RMS",
                cycle + 1
            );
            assert!(change.message.contains(&how), "{}", change.message);
            let three: Vec<AnchoredMarker> = moved[1..]
                .iter()
                .zip(&seen)
                .map(|((claw, tube), (_, corners))| AnchoredMarker {
                    claw: robot.claw(*claw).unwrap().clone(),
                    claw_mm: sheet().centre(*tube).unwrap(),
                    corners_px: *corners,
                })
                .collect();
            let alone = solve_extrinsics(&camera(), 45.0, &three, None)
                .unwrap()
                .camera_from_world;
            let turned = core.current().unwrap().camera_from_world;
            let (turned_px, alone_px) = (
                miss(&turned, &crept, moved[0].1),
                miss(&alone, &crept, moved[0].1),
            );
            assert!(turned_px < 0.5 && turned_px < alone_px, "cycle {cycle}: claw 1 {turned_px:.2} px off turned, {alone_px:.2} px from three alone");
            tubes = moved;
        }
        // All four seen again: a full solve, the centre free.
        let (moved, mut gait) = every_claw_stepped_on(&tubes, 3);
        gait.push(GaitEvent {
            kind: GaitEventKind::CycleComplete as u32,
            cycle: 3,
            ..Default::default()
        });
        core.frame(&input(
            15,
            jittered(markers(&truth_pose(0.0015), &moved), 0.3, 9),
            gait,
        ));
        let change = core.snapped(&snapped_at(15, &moved)).unwrap();
        assert!(
            change.message.contains("from 4 snapped claws, RMS"),
            "{}",
            change.message
        );
    }

    #[test]
    fn dynamic_update_resolves_from_snapped_claws_only_when_on() {
        for dynamic in [true, false] {
            let mut core = core(dynamic);
            core.set_install(INSTALL.to_vec()).unwrap();
            core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
            // Each leg stepped (frames not shown), and the cycle completed.
            let (moved, mut gait) = every_claw_stepped();
            gait.push(GaitEvent {
                kind: GaitEventKind::CycleComplete as u32,
                cycle: 1,
                ..Default::default()
            });
            let out = core.frame(&input(5, markers(&truth_pose(0.0), &moved), gait));
            assert_eq!(
                out.estimates.events & EVENT_CYCLE_COMPLETE,
                EVENT_CYCLE_COMPLETE
            );
            let change = core.snapped(&snapped_at(5, &moved));
            if dynamic {
                let c = change.unwrap();
                assert_eq!(c.reason, ExtrinsicsReason::DynamicUpdate);
                assert_eq!(c.current.unwrap().version, 2);
            } else {
                assert!(change.is_none());
                assert_eq!(core.current().unwrap().version, 1);
            }
            // Two snapped claws are not enough: the extrinsics stay.
            if dynamic {
                let c = core.snapped(&snapped_at(5, &moved[..2])).unwrap();
                assert_eq!(c.reason, ExtrinsicsReason::Waiting);
                assert_eq!(core.current().unwrap().version, 2);
            }
        }
    }

    #[test]
    fn a_camera_pan_while_standing_is_noticed_and_resolved() {
        let mut core = core(false);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
        assert!(core
            .frame(&input(1, markers(&truth_pose(0.0), &INSTALL), vec![]))
            .changes
            .is_empty());
        let panned = truth_pose(0.03);
        // Four standing claws all shifted: the frame itself tells the move.
        let out = core.frame(&input(2, markers(&panned, &INSTALL), vec![]));
        assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
        assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
        let got = core.current().unwrap().camera_from_world;
        assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-3);
        // Back to quiet.
        assert!(core
            .frame(&input(3, markers(&panned, &INSTALL), vec![]))
            .changes
            .is_empty());
        // One claw's marker shifted alone (knocked) is no camera move.
        assert_quiet(
            &mut core,
            4..8,
            &knocked(markers(&panned, &INSTALL), 1, Vector2::new(30.0, 0.0)),
            0b1111,
        );
    }

    /// The sheet sees a pan the markers cannot (no claw in view): the extrinsics move with the
    /// sheet's view at the next frame, and the sheet's own few-mm error along its view (the
    /// same in both of its placements) does not come into them. A view within the threshold,
    /// and one from before the extrinsics in force, move nothing.
    #[test]
    fn a_camera_pan_the_sheet_sees_is_resolved_from_it_with_no_marker_in_view() {
        let mut core = core(false);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
        let installed = core.current().unwrap().camera_from_world;
        // The sheet's placement of the camera: 3 mm off along its view.
        let sheet_error = Pose {
            rotation: Rotation3::identity(),
            translation: Vector3::new(0.4, -0.3, 3.0),
        };
        let fix = |pose: Pose, sequence: u64| SheetFix {
            camera_from_world: sheet_error * pose,
            state: SheetState::Absolute,
            fits: true,
            sequence,
            capture_time_ns: sequence * 10,
        };
        assert_eq!(core.set_sheet(fix(truth_pose(0.0), 0)), Some(0.0));
        // Still: its next view is no move.
        let still = core.set_sheet(fix(truth_pose(0.0), 1)).unwrap();
        assert!(still < 1e-6, "{still} px");
        assert!(core.frame(&input(1, vec![], vec![])).changes.is_empty());
        // Panned, with every marker hidden: only the sheet sees it.
        let panned = truth_pose(0.03);
        let shift = core.set_sheet(fix(panned, 2)).unwrap();
        assert!(shift > 20.0, "{shift} px");
        let out = core.frame(&input(3, vec![], vec![]));
        assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
        assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
        assert!(
            out.changes[0].message.contains("re-solved from the sheet"),
            "{}",
            out.changes[0].message
        );
        let got = core.current().unwrap();
        assert_eq!(got.sequence, 2, "the extrinsics are the sheet's frame's");
        let expected = fix(panned, 2).camera_from_world
            * fix(truth_pose(0.0), 0).camera_from_world.inverse()
            * installed;
        assert!(sheet_shift_px(&camera(), &got.camera_from_world, &expected).unwrap() < 1e-6);
        // The sheet's 3 mm error cancels in the move: the camera lands where the pan put it.
        let off_mm =
            (got.camera_from_world.inverse().translation - panned.inverse().translation).norm();
        assert!(off_mm < 0.2, "{off_mm} mm");
        assert!(sheet_shift_px(&camera(), &got.camera_from_world, &panned).unwrap() < 0.1);
        // A late view from before the pan moves nothing back; the next view of the panned
        // camera agrees.
        assert!(core.set_sheet(fix(truth_pose(0.0), 1)).is_none());
        assert!(core.set_sheet(fix(panned, 4)).unwrap() < 1e-6);
        assert!(core
            .frame(&input(4, markers(&panned, &INSTALL), vec![]))
            .changes
            .is_empty());
        // The markers' watch takes its references from the frame after the sheet's move:
        // quiet on.
        assert_quiet(&mut core, 5..8, &markers(&panned, &INSTALL), 0b1111);
    }

    /// Every claw steps one column through frames 2-3 while the camera pans 0.03 rad (43 mm at
    /// the sheet, more than a tube): no claw stands through the pan, so no marker shows it.
    /// Returns the tubes they stand in and the panned camera.
    fn step_through_an_unseen_pan(core: &mut ExtrinsicsCore) -> (Vec<(u32, TubeId)>, Pose) {
        let event = |kind: GaitEventKind, claw: u32| GaitEvent {
            kind: kind as u32,
            cycle: 1,
            claw,
            ..Default::default()
        };
        let stepped = moved(&INSTALL, 0, 1);
        let panned = truth_pose(0.03);
        let mut released = input(
            2,
            vec![],
            (1..=4)
                .map(|c| event(GaitEventKind::LegReleased, c))
                .collect(),
        );
        released.anchored_mask = Some(0);
        assert!(core.frame(&released).changes.is_empty());
        let out = core.frame(&input(
            3,
            markers(&panned, &stepped),
            (1..=4)
                .map(|c| event(GaitEventKind::LegAnchored, c))
                .collect(),
        ));
        assert!(
            out.changes.is_empty(),
            "no watch saw the pan: {:?}",
            out.changes
        );
        (stepped, panned)
    }

    fn absolute_fix(pose: Pose, sequence: u64) -> SheetFix {
        SheetFix {
            camera_from_world: pose,
            state: SheetState::Absolute,
            fits: true,
            sequence,
            capture_time_ns: sequence * 10,
        }
    }

    /// The sheet's witness of a claw is its view of a frame on which the claw stood in the same
    /// tube, with that frame's markers. Its view of a frame before a pan no watch saw verifies
    /// no claw placed after it (it would have put each claw where the stale extrinsics do, a
    /// tube or two off); its view of the panned camera places every claw in its true tube,
    /// where the stale extrinsics do not.
    #[test]
    fn a_sheet_view_from_before_an_unseen_pan_verifies_no_claw_placed_after_it() {
        let mut core = core(false);
        core.settings.sheet_move_threshold_px = 0.0;
        core.set_install(INSTALL.to_vec()).unwrap();
        let still = truth_pose(0.0);
        core.frame(&input(0, markers(&still, &INSTALL), vec![]));
        core.set_sheet(absolute_fix(still, 0));
        let placed = |out: &FrameOutput| -> Vec<(u32, Point2<f64>, Point2<f64>)> {
            out.estimates
                .claws()
                .iter()
                .filter(|c| c.claw_flags & CLAW_SHEET_PLACED != 0)
                .map(|c| {
                    (
                        c.claw,
                        Point2::from(c.position_mm),
                        Point2::from(c.sheet_position_mm),
                    )
                })
                .collect()
        };
        // Standing and unmoved: both witnesses on every claw, agreeing.
        let out = core.frame(&input(1, markers(&still, &INSTALL), vec![]));
        assert_eq!(placed(&out).len(), 4);
        assert!(placed(&out)
            .iter()
            .all(|(_, markers, sheet)| (markers - sheet).norm() < 0.1));
        let (stepped, panned) = step_through_an_unseen_pan(&mut core);
        let out = core.frame(&input(4, markers(&panned, &stepped), vec![]));
        for (claw, e) in &out.claws {
            let tube = stepped.iter().find(|(c, _)| c == claw).unwrap().1;
            assert!(
                (e.position_mm - sheet().centre(tube).unwrap()).norm() > 20.0,
                "the stale extrinsics put claw {claw} off its tube"
            );
        }
        assert!(
            placed(&out).is_empty(),
            "no sheet view of a frame since the pan: {:?}",
            placed(&out)
        );
        // The sheet's view of frame 3 comes: each claw in its true tube, the markers' far from it.
        core.set_sheet(absolute_fix(panned, 3));
        let out = core.frame(&input(5, markers(&panned, &stepped), vec![]));
        assert_eq!(placed(&out).len(), 4);
        for (claw, markers, sheet_mm) in placed(&out) {
            let tube = sheet()
                .centre(stepped.iter().find(|(c, _)| *c == claw).unwrap().1)
                .unwrap();
            assert!(
                (sheet_mm - tube).norm() < 0.1,
                "claw {claw}: the sheet {sheet_mm} mm, its tube {tube} mm"
            );
            assert!((markers - tube).norm() > 20.0, "claw {claw}");
        }
        // Claw 1 steps two columns, the camera still: the claws anchored through each frame
        // show it still, so the view of frame 3 places claw 1 in its new tube too.
        let event = |kind: GaitEventKind| GaitEvent {
            kind: kind as u32,
            cycle: 2,
            claw: 1,
            ..Default::default()
        };
        let mut after = stepped.clone();
        after[0].1.col += 2;
        let mut released = input(
            6,
            markers(&panned, &stepped[1..]),
            vec![event(GaitEventKind::LegReleased)],
        );
        released.anchored_mask = Some(0b1110);
        core.frame(&released);
        core.frame(&input(
            7,
            markers(&panned, &after),
            vec![event(GaitEventKind::LegAnchored)],
        ));
        let out = core.frame(&input(8, markers(&panned, &after), vec![]));
        assert_eq!(placed(&out).len(), 4, "{:?}", placed(&out));
        let (_, _, sheet_mm) = placed(&out)[0];
        assert!(
            (sheet_mm - sheet().centre(after[0].1).unwrap()).norm() < 0.1,
            "claw 1 at {sheet_mm} mm"
        );
    }

    /// The sheet answers frames late: its view of a frame is checked against the extrinsics that
    /// stood for that frame, not those in force when it comes. After a pan no marker showed,
    /// the claws' update from their stale tubes on frame 5, then the sheet's view of frame 4:
    /// the move is seen and taken up, every claw is placed in its true tube, the cycle checked
    /// meanwhile is for review, and tubes snapped under the stale extrinsics move nothing back.
    #[test]
    fn a_late_sheet_view_is_checked_against_the_extrinsics_of_its_own_frame() {
        let mut core = core(true);
        core.set_install(INSTALL.to_vec()).unwrap();
        let still = truth_pose(0.0);
        core.frame(&input(0, markers(&still, &INSTALL), vec![]));
        assert_eq!(core.set_sheet(absolute_fix(still, 0)), Some(0.0));
        let (stepped, panned) = step_through_an_unseen_pan(&mut core);
        core.frame(&input(4, markers(&panned, &stepped), vec![]));
        let complete = GaitEvent {
            kind: GaitEventKind::CycleComplete as u32,
            cycle: 1,
            ..Default::default()
        };
        let out = core.frame(&input(5, markers(&panned, &stepped), vec![complete]));
        // The tubes the snap stage gives under the stale extrinsics, and the update from them.
        let stale: Vec<(u32, TubeId)> = out
            .claws
            .iter()
            .map(|(c, e)| (*c, sheet().snap(&e.position_mm).unwrap().tube))
            .collect();
        assert_ne!(stale, stepped);
        let update = core.snapped(&snapped_at(5, &stale)).unwrap();
        assert_eq!(
            update.reason,
            ExtrinsicsReason::DynamicUpdate,
            "{}",
            update.message
        );
        let shift = core
            .set_sheet(absolute_fix(panned, 4))
            .expect("the view of frame 4 is checked");
        assert!(shift > 20.0, "{shift} px");
        let out = core.frame(&input(6, markers(&panned, &stepped), vec![]));
        assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
        assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
        // Cycle 1 was checked on frame 5, before the sheet's view of the move came: for review.
        assert_eq!(out.reviews.len(), 1, "{:?}", out.reviews);
        assert!(
            out.reviews[0].starts_with("cycles [1]: checked after frame 0"),
            "{}",
            out.reviews[0]
        );
        for (claw, e) in &out.claws {
            let tube = stepped.iter().find(|(c, _)| c == claw).unwrap().1;
            assert!(
                (e.position_mm - sheet().centre(tube).unwrap()).norm() < 1e-3,
                "claw {claw}"
            );
        }
        // The snap stage's answer for a frame estimated before the move was taken up comes
        // late: its tubes are the stale ones, and they move nothing back.
        let before = core.current().unwrap().clone();
        let kept = core.snapped(&snapped_at(5, &stale)).unwrap();
        assert_eq!(kept.reason, ExtrinsicsReason::Waiting);
        assert!(
            kept.message
                .contains("before the camera move seen on frame 4"),
            "{}",
            kept.message
        );
        assert_eq!(core.current().unwrap(), &before);
    }

    /// A relative placement is one of the lattice's own: taken onto the one nearest the last
    /// view, it sees a pan as an absolute one does (the camera turns about its centre). A view
    /// whose lattice the camera model does not fit moves nothing, and neither does one whose
    /// camera centre is half a pitch from the last (which placement is the camera's is not clear).
    #[test]
    fn a_relative_sheet_placement_sees_a_pan_on_the_lattice_placement_nearest_the_last() {
        // A symmetry of the sheet's lattice: 60° about claw 1's tube and two steps along it.
        let tube = sheet().centre(INSTALL[0].1).unwrap();
        let step = sheet()
            .tubes()
            .iter()
            .map(|t| t.centre_mm - tube)
            .find(|d| (d.norm() - sheet().pitch_mm()).abs() < 1e-6)
            .unwrap();
        let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_3);
        let about = Vector3::new(tube.x, tube.y, 0.0);
        let symmetry = Pose {
            rotation: turn,
            translation: about - turn * about + Vector3::new(2.0 * step.x, 2.0 * step.y, 0.0),
        };
        let relative = |pose: Pose, sequence: u64, fits: bool| SheetFix {
            camera_from_world: pose * symmetry,
            state: SheetState::Relative,
            fits,
            sequence,
            capture_time_ns: sequence * 10,
        };
        let installed = || {
            let mut core = core(false);
            core.set_install(INSTALL.to_vec()).unwrap();
            core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
            assert_eq!(
                core.set_sheet(relative(truth_pose(0.0), 0, true)),
                Some(0.0)
            );
            core
        };
        let panned = truth_pose(0.03);
        let mut core = installed();
        assert!(
            core.set_sheet(relative(truth_pose(0.0), 1, true)).unwrap() < 1e-6,
            "still"
        );
        assert!(core.set_sheet(relative(panned, 2, true)).unwrap() > 20.0);
        let out = core.frame(&input(3, vec![], vec![]));
        assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
        assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
        let got = core.current().unwrap().camera_from_world;
        assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-6);
        assert!(sheet_shift_px(&camera(), &got, &panned).unwrap() < 1e-6);
        // No claw is placed from a relative view.
        let out = core.frame(&input(4, markers(&panned, &INSTALL), vec![]));
        assert!(out
            .estimates
            .claws()
            .iter()
            .all(|c| c.claw_flags & CLAW_SHEET_PLACED == 0));

        let mut core = installed();
        assert!(
            core.set_sheet(relative(panned, 1, false)).is_none(),
            "a lattice the camera model does not fit"
        );
        let half_pitch = Pose {
            rotation: Rotation3::identity(),
            translation: Vector3::new(0.5 * sheet().pitch_mm(), 0.0, 0.0),
        } * panned;
        assert!(
            core.set_sheet(relative(half_pitch, 2, true)).is_none(),
            "half a pitch"
        );
        assert!(core.frame(&input(3, vec![], vec![])).changes.is_empty());
    }

    /// `m` with the first `n` markers moved by `by` px (knocked on their mounts).
    fn knocked(
        mut m: Vec<(u32, [Point2<f64>; 4])>,
        n: usize,
        by: Vector2<f64>,
    ) -> Vec<(u32, [Point2<f64>; 4])> {
        for marker in &mut m[..n] {
            marker.1 = marker.1.map(|p| p + by);
        }
        m
    }

    /// Frames `sequences` showing `markers`, the claws in `anchored_mask` anchored, change nothing.
    fn assert_quiet(
        core: &mut ExtrinsicsCore,
        sequences: std::ops::Range<u64>,
        markers: &[(u32, [Point2<f64>; 4])],
        anchored_mask: u32,
    ) {
        for seq in sequences {
            let mut frame = input(seq, markers.to_vec(), vec![]);
            frame.anchored_mask = Some(anchored_mask);
            assert!(core.frame(&frame).changes.is_empty(), "frame {seq}");
        }
    }

    /// A cycle no frame checked leaves no claw in a known tube; a pan after it is still
    /// noticed from the claws that stood through it (on the frame itself, three of them
    /// shifted), and a claw that lands after it is placed under the new extrinsics.
    #[test]
    fn a_camera_pan_with_no_tube_known_is_resolved_from_the_claws_that_stood() {
        let mut core = core(true);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
        let event = |kind: GaitEventKind, cycle: u32, claw: u32| GaitEvent {
            kind: kind as u32,
            cycle,
            claw,
            ..Default::default()
        };
        // Cycle 1: every claw steps four columns; no frame shows them all standing, and no
        // snapped claws come back, so no tube is known.
        let stepped: Vec<(u32, TubeId)> = INSTALL
            .iter()
            .map(|(c, t)| {
                (
                    *c,
                    TubeId {
                        row: t.row,
                        col: t.col + 4,
                    },
                )
            })
            .collect();
        let mut seq = 1;
        for (i, (claw, _)) in stepped.iter().enumerate() {
            let mut gait = vec![
                event(GaitEventKind::LegReleased, 1, *claw),
                event(GaitEventKind::LegAnchored, 1, *claw),
            ];
            if i == 0 {
                gait.insert(0, event(GaitEventKind::CycleStarted, 1, 0));
            }
            let tubes: Vec<(u32, TubeId)> = INSTALL
                .iter()
                .zip(&stepped)
                .enumerate()
                .map(|(j, (old, new))| if j <= i { *new } else { *old })
                .collect();
            core.frame(&input(seq, markers(&truth_pose(0.0), &tubes), gait));
            seq += 1;
        }
        // The claws stand still for two frames (a newly anchored claw is referenced once settled).
        for _ in 0..SETTLED_FRAMES {
            core.frame(&input(seq, markers(&truth_pose(0.0), &stepped), vec![]));
            seq += 1;
        }
        assert_eq!(core.known_tubes().count(), 0);
        // Claw 1 is released as the camera pans, and lands again two frames later.
        let panned = truth_pose(0.03);
        let release = event(GaitEventKind::LegReleased, 2, 1);
        let mut frame = input(
            seq,
            markers(&panned, &stepped[1..]),
            vec![event(GaitEventKind::CycleStarted, 2, 0), release],
        );
        frame.anchored_mask = Some(0b1110);
        let out = core.frame(&frame);
        assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
        assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
        assert!(
            out.changes[0].message.contains("[2, 3, 4]"),
            "{}",
            out.changes[0].message
        );
        let got = core.current().unwrap().camera_from_world;
        assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-3);
        let landed = (
            1,
            TubeId {
                row: stepped[0].1.row,
                col: stepped[0].1.col + 4,
            },
        );
        let mut after: Vec<(u32, TubeId)> = vec![landed];
        after.extend_from_slice(&stepped[1..]);
        let out = core.frame(&input(
            seq + 1,
            markers(&panned, &after),
            vec![event(GaitEventKind::LegAnchored, 2, 1)],
        ));
        assert!(out.changes.is_empty(), "{:?}", out.changes);
        // Every claw, the one that landed too, is where it stands.
        let out = core.frame(&input(seq + 2, markers(&panned, &after), vec![]));
        assert!(out.changes.is_empty(), "{:?}", out.changes);
        for (claw, e) in &out.claws {
            let tube = after.iter().find(|(c, _)| c == claw).unwrap().1;
            assert!(
                (e.position_mm - sheet().centre(tube).unwrap()).norm() < 1e-3,
                "claw {claw}"
            );
        }
    }

    /// With a leg swinging in every frame, as few as two claws stand through a pan: the
    /// camera's turn follows from their corners alone.
    #[test]
    fn a_pan_seen_by_two_standing_claws_is_taken_as_a_turn() {
        let mut core = core(false);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
        let released = |claw| GaitEvent {
            kind: GaitEventKind::LegReleased as u32,
            cycle: 1,
            claw,
            ..Default::default()
        };
        let mut frame = input(
            1,
            markers(&truth_pose(0.0), &INSTALL[2..]),
            vec![released(1), released(2)],
        );
        frame.anchored_mask = Some(0b1100);
        core.frame(&frame);
        let panned = truth_pose(-0.04);
        for seq in 2..4 {
            // The body moved on meanwhile: the standing legs turned their markers.
            let mut frame = input(seq, markers_turned(&panned, &INSTALL[2..], 0.1), vec![]);
            frame.anchored_mask = Some(0b1100);
            let out = core.frame(&frame);
            assert_eq!(
                out.changes.len(),
                (seq == 3) as usize,
                "frame {seq}: {:?}",
                out.changes
            );
        }
        assert_eq!(
            core.current().unwrap().reason,
            ExtrinsicsReason::CameraMoved
        );
        let got = core.current().unwrap().camera_from_world;
        assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-3);
        assert!((got.rotation.matrix() - panned.rotation.matrix()).norm() < 1e-6);
        // Of two standing claws, one marker knocked is no camera move.
        assert_quiet(
            &mut core,
            4..8,
            &knocked(
                markers_turned(&panned, &INSTALL[2..], 0.1),
                1,
                Vector2::new(0.0, 25.0),
            ),
            0b1100,
        );
    }

    /// With one leg swinging per frame a claw stands only a few frames: at a pan, the claws
    /// may all have landed too lately to be referenced. Three or more anchored through the
    /// two frames around it, all jumping at once, tell it; two jumping are no camera move.
    #[test]
    fn a_pan_just_after_every_claw_landed_is_told_by_their_jump() {
        let (stepped, landing) = every_claw_stepped();
        let landed = |c: &mut ExtrinsicsCore| {
            c.set_install(INSTALL.to_vec()).unwrap();
            c.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
            assert!(c
                .frame(&input(
                    1,
                    markers(&truth_pose(0.0), &stepped),
                    landing.clone()
                ))
                .changes
                .is_empty());
        };

        let mut c = core(false);
        landed(&mut c);
        let panned = truth_pose(0.03);
        let out = c.frame(&input(2, markers(&panned, &stepped), vec![]));
        assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
        assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
        assert!(
            out.changes[0].message.contains("[1, 2, 3, 4]"),
            "{}",
            out.changes[0].message
        );
        let got = c.current().unwrap().camera_from_world;
        assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-3);
        let out = c.frame(&input(3, markers(&panned, &stepped), vec![]));
        assert!(out.changes.is_empty(), "{:?}", out.changes);
        for (claw, e) in &out.claws {
            let tube = stepped.iter().find(|(c, _)| c == claw).unwrap().1;
            assert!(
                (e.position_mm - sheet().centre(tube).unwrap()).norm() < 1e-3,
                "claw {claw}"
            );
        }

        // A turn about the ray to claw 4's marker (a pan about the sheet's normal turns the
        // image about a point) leaves it in place, and claw 1 beside it shifts under the
        // threshold: the others' jumps and the turn that fits all four still tell the move.
        let mut c = core(false);
        landed(&mut c);
        let before = truth_pose(0.0);
        let seen_before = markers(&before, &stepped);
        let axis = camera()
            .back_project(&marker_centre_px(&seen_before[3].1))
            .unwrap();
        let turn = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), 0.03);
        let panned = Pose {
            rotation: turn * before.rotation,
            translation: turn * before.translation,
        };
        let seen_after = markers(&panned, &stepped);
        let shift = |i: usize| {
            (marker_centre_px(&seen_after[i].1) - marker_centre_px(&seen_before[i].1)).norm()
        };
        assert!(
            shift(3) < 0.1 && shift(0) < 4.0 && shift(1) > 4.0 && shift(2) > 4.0,
            "{:?}",
            (0..4).map(shift).collect::<Vec<_>>()
        );
        let out = c.frame(&input(2, seen_after, vec![]));
        assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
        assert!(
            out.changes[0].message.contains("[1, 2, 3, 4]"),
            "{}",
            out.changes[0].message
        );
        let got = c.current().unwrap().camera_from_world;
        assert!((got.rotation.matrix() - panned.rotation.matrix()).norm() < 1e-6);

        // Two markers jumping (the others still) are no camera move, and fit no turn.
        let mut c = core(false);
        landed(&mut c);
        assert_quiet(
            &mut c,
            2..6,
            &knocked(
                markers(&truth_pose(0.0), &stepped),
                2,
                Vector2::new(30.0, 0.0),
            ),
            0b1111,
        );
    }

    #[test]
    fn an_install_entry_is_dropped_when_the_robot_moves_first() {
        let mut core = core(true);
        core.set_install(INSTALL.to_vec()).unwrap();
        let started = GaitEvent {
            kind: GaitEventKind::CycleStarted as u32,
            cycle: 1,
            ..Default::default()
        };
        let out = core.frame(&input(
            0,
            markers(&truth_pose(0.0), &INSTALL[..2]),
            vec![started],
        ));
        assert!(
            out.changes.iter().any(|c| c.message.contains("dropped")),
            "{:?}",
            out.changes
        );
        assert!(!core.install_pending());
        // Markers seen later are not taken for the old entry.
        assert!(core
            .frame(&input(1, markers(&truth_pose(0.0), &INSTALL), vec![]))
            .changes
            .is_empty());
        assert!(core.current().is_none());
    }

    #[test]
    fn a_released_claw_leaves_its_tube_and_state_round_trips() {
        let mut core = core(true);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
        let release = GaitEvent {
            kind: GaitEventKind::LegReleased as u32,
            cycle: 1,
            claw: 2,
            ..Default::default()
        };
        core.frame(&input(
            1,
            markers(&truth_pose(0.0), &INSTALL),
            vec![release],
        ));
        assert_eq!(
            core.known_tubes().map(|k| k.claw).collect::<Vec<_>>(),
            vec![1, 3, 4]
        );
        let saved = core.save().unwrap();
        let mut other = self::core(true);
        other.resume(&saved);
        assert_eq!(other.current().unwrap().version, 1);
        assert_eq!(other.current().unwrap().reason, ExtrinsicsReason::Resumed);
        assert_eq!(
            other.known_tubes().count(),
            0,
            "tubes are not taken up over a restart"
        );
        // The robot stepped while the stage was down: its markers shifted by four columns is
        // not a camera move to the resumed stage.
        let stepped: Vec<(u32, TubeId)> = INSTALL
            .iter()
            .map(|(c, t)| {
                (
                    *c,
                    TubeId {
                        row: t.row,
                        col: t.col + 4,
                    },
                )
            })
            .collect();
        for seq in 2..6 {
            let out = other.frame(&input(seq, markers(&truth_pose(0.0), &stepped), vec![]));
            assert!(out.changes.is_empty(), "frame {seq}: {:?}", out.changes);
        }
        assert_eq!(other.current().unwrap().version, 1);
        let json = serde_json::to_string(&saved).unwrap();
        let back = serde_json::from_str::<SavedState>(&json).unwrap();
        let tubes = |s: &SavedState| {
            s.known
                .iter()
                .map(|k| (k.claw, k.row, k.col))
                .collect::<Vec<_>>()
        };
        assert_eq!(
            (back.version, tubes(&back), back.install.is_none()),
            (saved.version, tubes(&saved), true)
        );
        assert!(back
            .tvec_mm
            .iter()
            .zip(&saved.tvec_mm)
            .all(|(a, b)| (a - b).abs() < 1e-9));
    }
}
