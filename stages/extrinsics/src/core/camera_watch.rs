//! The camera-move watch: the sheet's fixes and the standing claws' markers each say when the
//! camera has turned, and the extrinsics are solved again from what stood still.

use super::{
    median_shift, Adopted, Change, ExtrinsicsCore, FrameInput, SheetAnchor, SheetClaw, SheetMove,
    StandingClaw, StandingSighting, ABSOLUTE_FIXES_KEPT, MAX_RELATIVE_MOVE_PITCHES,
    MAX_TURN_RMS_PX, STILL_CAMERA_PX, UPDATE_AGREES_PX,
};
use crate::install::SheetFix;
use nalgebra::{Point2, Vector2};
use sgloc_geometry::claw::claw_from_marker_plane;
use sgloc_geometry::extrinsics::{camera_turn, marker_centre_px, sheet_shift_px, AnchoredMarker};
use sgloc_geometry::registration::nearest_placement;
use sgloc_geometry::Pose;
use sgloc_msgs::{ExtrinsicsReason, SheetState};
use std::collections::BTreeMap;

impl ExtrinsicsCore {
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
    pub(super) fn place_claws_by_sheet(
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
    pub(super) fn adopted_for(&self, sequence: u64) -> Option<Adopted> {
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
    pub(super) fn watch_sheet(&mut self, fix: &SheetFix) -> Option<f64> {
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
    pub(super) fn take_sheet_move(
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
        let seen = self.claw_corners(&input.markers, |_| true);
        self.reference_standing_at(&seen);
        // This frame's markers are the references now: the markers' watch compares with them.
        self.last_frame.clear();
        changes.push(Change::solved(
            current,
            input.sequence,
            input.capture_time_ns,
            format!(
                "camera moved (the sheet's view of frame {} is {:.1} px from the extrinsics in force): re-solved from the sheet, by the camera's move since frame {}",
                m.sequence, m.shift_px, m.since
            ),
        ));
    }

    /// The sheet's absolute `camera_from_world` of an earlier frame, for this frame's markers:
    /// only when the camera is shown not to have moved since (`still_since`).
    pub(super) fn sheet_pose_while_still(&self, input: &FrameInput) -> Option<Pose> {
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
    pub(super) fn still_chain(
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

    /// The camera moved if the standing claws' marker centres all shifted in the image (their
    /// tubes did not move). Then re-solve from where the old extrinsics put those claws.
    pub(super) fn watch_camera(
        &mut self,
        input: &FrameInput,
        changes: &mut Vec<Change>,
    ) -> Option<f64> {
        if self.settings.camera_move_threshold_px <= 0.0
            || self.current.is_none()
            || self.install.is_some()
        {
            return None;
        }
        let mut seen: Vec<StandingSighting> = Vec::new();
        for k in self.standing.values() {
            let Some(spec) = self.robot.claw(k.claw) else {
                continue;
            };
            if let Some((_, corners)) = input.markers.iter().find(|(id, _)| *id == spec.marker_id) {
                let now = marker_centre_px(corners);
                let reference = k.reference_px();
                seen.push(StandingSighting {
                    standing: *k,
                    corners_px: *corners,
                    shift_px: (now.x - reference.x).hypot(now.y - reference.y),
                });
            }
        }
        // Three or more claws anchored through the last two frames whose markers jumped as one
        // turn of the camera moves them are a move between them (one leg swings at a time, and
        // a step is no turn): their last frame's places are the references. (A pan about the
        // sheet's normal turns the image about a point: near it, a marker shifts little.)
        let threshold = self.settings.camera_move_threshold_px;
        let mut jumps: Vec<StandingSighting> = Vec::new();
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
                jumps.push(StandingSighting {
                    standing: reference,
                    corners_px: *corners,
                    shift_px: (a - b).norm(),
                });
            }
        }
        let jumped = jumps.len() >= 3 && median_shift(&jumps).is_some_and(|m| m > threshold) && {
            let before: Vec<Point2<f64>> =
                jumps.iter().map(|s| s.standing.reference_px()).collect();
            let after: Vec<Point2<f64>> = jumps.iter().map(|s| s.centre_px()).collect();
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
            let all_shifted = seen.len() >= 3 && seen.iter().all(|s| s.shift_px > threshold);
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
            let stood: Vec<&StandingSighting> = seen
                .iter()
                .filter(|s| from_jumps || s.shift_px > threshold)
                .collect();
            let claws: Vec<u32> = stood.iter().map(|s| s.standing.claw).collect();
            // A pan-tilt head turns the camera about its centre: the turn follows from the
            // markers' centres before and after, from two claws on (not their corners: a
            // standing claw's marker turns with its leg as the body moves). Else (the camera
            // was moved or knocked) a full solve from where the old extrinsics put three or
            // more claws.
            let mut solved = None;
            if stood.len() >= 2 {
                let before: Vec<Point2<f64>> =
                    stood.iter().map(|s| s.standing.reference_px()).collect();
                let after: Vec<Point2<f64>> = stood.iter().map(|s| s.centre_px()).collect();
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
                    .filter_map(|s| {
                        let spec = self.robot.claw(s.standing.claw)?.clone();
                        Some(AnchoredMarker {
                            claw: spec,
                            claw_mm: s.standing.position_mm,
                            corners_px: s.corners_px,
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
                let now: BTreeMap<u32, [Point2<f64>; 4]> = seen
                    .iter()
                    .map(|s| (s.standing.claw, s.corners_px))
                    .collect();
                self.reference_standing_at(&now);
                changes.push(Change::solved(
                    current,
                    input.sequence,
                    input.capture_time_ns,
                    format!(
                        "camera moved (anchored markers shifted {:.1} px): {how}, RMS {rms_px:.3} px",
                        median_shift(&seen).unwrap_or(0.0)
                    ),
                ));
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
}
