//! The dynamic update: after each crawl cycle the extrinsics are solved again from the snapped
//! claws (the paper's update), when they agree with the markers.

use super::{Change, ExtrinsicsCore, KnownTube, WINDOW_CYCLES};
use nalgebra::Point3;
use sgloc_geometry::extrinsics::{solve_about_centre, CycleSighting};
use sgloc_geometry::TubeId;
use sgloc_msgs::{
    ExtrinsicsReason, SnappedClaws, CLAW_AMBIGUOUS, CLAW_ANCHORED, CLAW_CORRECTED,
    CLAW_NEEDS_REVIEW, CLAW_SNAPPED, EVENT_CYCLE_COMPLETE,
};

impl ExtrinsicsCore {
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
            });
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
                Some(Change::solved(
                    current,
                    sequence,
                    time,
                    format!(
                        "cycle {}: dynamic update from {} snapped claws{how}, RMS {:.3} px",
                        snapped.cycle,
                        found.len(),
                        rms_px
                    ),
                ))
            }
            Err(e) => Some(self.kept(snapped, format!("the solve failed: {e}"))),
        }
    }

    pub(super) fn kept(&self, snapped: &SnappedClaws, why: String) -> Change {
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
}
