//! Markers off their claws. A marker plate knocked on its mount moves its claw's estimate by as
//! much, a few mm: the claw still lands in its tube (the four-claw check sees to that), but its
//! position is its marker's. While a claw stands in a tube whose number is known, its estimate
//! sits on that tube's centre (a seated claw is within the drilling tolerance); one that sits
//! off it frame after frame, while the other claws sit on theirs, has its marker off its claw.
//! The offset is learned in the marker's own axes (the plate is fixed to the claw's link and
//! turns with it) and taken off the claw's estimates, wherever the claw steps, until its marker
//! is seen back on its axis. Every estimate taken through an offset is flagged for review: the
//! offset rests on the tube the claw stood in.

use super::ExtrinsicsCore;
use nalgebra::{Rotation2, Vector2};
use sgloc_geometry::claw::ClawEstimate;
use std::collections::{BTreeMap, BTreeSet};

/// A marker found off its claw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerOffset {
    /// From the claw's axis to where its marker puts the claw, in the marker's axes (x along
    /// its top edge), mm.
    pub offset_marker_mm: Vector2<f64>,
    /// The frame it was learned on.
    pub since: u64,
}

impl MarkerOffset {
    /// The offset on the sheet, for the marker seen turned by `yaw_rad`, mm.
    pub fn on_sheet_mm(&self, yaw_rad: f64) -> Vector2<f64> {
        Rotation2::new(yaw_rad) * self.offset_marker_mm
    }
}

/// The markers' offsets learned.
#[derive(Debug, Default)]
pub(super) struct OffsetWatch {
    offsets: BTreeMap<u32, MarkerOffset>,
    /// Claws said to sit farther off than a marker can be knocked, in this anchoring.
    said_too_far: BTreeSet<u32>,
}

impl ExtrinsicsCore {
    /// The markers found off their claws, by claw.
    pub fn marker_offsets(&self) -> &BTreeMap<u32, MarkerOffset> {
        &self.offset_watch.offsets
    }

    /// Learns and forgets markers' offsets from this frame's estimates through the markers as
    /// seen (`raw`: claw, estimate), and says each change in `reviews`. One frame teaches: the
    /// robot may show a claw standing in a known tube on one frame only before it steps (the
    /// simulated gait's first leg does), and the estimates of markers of 24 px and more wander
    /// a few tenths of a mm, not 3.
    pub(super) fn watch_marker_offsets(
        &mut self,
        sequence: u64,
        raw: &[(u32, ClawEstimate)],
        anchored: impl Fn(u32) -> bool,
        reviews: &mut Vec<String>,
    ) {
        let limit = self.settings.marker_offset_mm;
        let known = &self.known;
        self.offset_watch
            .said_too_far
            .retain(|claw| known.contains_key(claw));
        if limit <= 0.0 {
            return;
        }
        self.check_landings(sequence, raw, &anchored, reviews);
        // While a camera move is being confirmed or taken up every claw sits off its tube.
        if self.camera_moved || self.move_frames > 0 {
            return;
        }
        // Per claw in a known tube: how far it sits off beyond the offset in force, and its
        // whole offset in the marker's axes.
        let mut sitting = Vec::new();
        for (claw, e) in raw {
            let Some(tube) = self.known.get(claw).map(|k| k.tube()) else {
                continue;
            };
            let Some(centre) = self.sheet.centre(tube) else {
                continue;
            };
            let whole = e.position_mm - centre;
            let in_force = self
                .offset_watch
                .offsets
                .get(claw)
                .map_or_else(Vector2::zeros, |o| o.on_sheet_mm(e.yaw_rad));
            let marker_axes = Rotation2::new(-e.yaw_rad) * whole;
            sitting.push((*claw, tube, (whole - in_force).norm(), marker_axes));
        }
        let off = sitting.iter().filter(|s| s.2 > limit).count();
        // A minority sitting off says their markers are off their claws; most or all of them
        // off says the extrinsics are (the camera-move watch's and the update's business).
        if sitting.len() < 3 || 2 * off >= sitting.len() {
            return;
        }
        let too_far_mm = self.sheet.pitch_mm();
        for (claw, tube, beyond_mm, marker_axes) in sitting {
            if beyond_mm <= limit {
                continue;
            }
            let label = self.names.label(tube);
            let mm = marker_axes.norm();
            if mm <= limit {
                if self.offset_watch.offsets.remove(&claw).is_some() {
                    reviews.push(format!(
                        "frame {sequence}: claw {claw}'s marker is back on its claw ({mm:.1} mm from the centre of tube {label}, where the claw stands): its estimates are its marker's again"
                    ));
                }
            } else if mm > too_far_mm {
                // Farther than a plate can be knocked and still be read: more likely the tube
                // it stands in is not the one known. Nothing is learned from it.
                if self.offset_watch.said_too_far.insert(claw) {
                    reviews.push(format!(
                        "frame {sequence}: claw {claw}'s marker puts it {mm:.1} mm from the centre of tube {label}, where it is known to stand: more than a pitch, so not taken for its marker knocked on its mount; check claw {claw}'s tube and its marker"
                    ));
                }
            } else {
                self.offset_watch.offsets.insert(
                    claw,
                    MarkerOffset {
                        offset_marker_mm: marker_axes,
                        since: sequence,
                    },
                );
                reviews.push(format!(
                    "frame {sequence}: claw {claw}'s marker is off its claw: it puts the claw {mm:.1} mm from the centre of tube {label}, where the claw stands, while the other claws sit on theirs; check the marker's mount. Until it is seen back, the claw's estimates are taken through that offset and flagged `marker_offset`"
                ));
            }
        }
    }

    /// A claw with an offset, anchored where no tube is known yet (it has just landed): through
    /// the offset it must sit on a tube's centre as a seated claw does; if it does not, the
    /// offset was not its marker's and is dropped.
    fn check_landings(
        &mut self,
        sequence: u64,
        raw: &[(u32, ClawEstimate)],
        anchored: &impl Fn(u32) -> bool,
        reviews: &mut Vec<String>,
    ) {
        let limit = self.settings.marker_offset_mm;
        for (claw, e) in raw {
            if !anchored(*claw) || self.known.contains_key(claw) {
                continue;
            }
            let Some(o) = self.offset_watch.offsets.get(claw) else {
                continue;
            };
            let through = e.position_mm - o.on_sheet_mm(e.yaw_rad);
            let Some(snap) = self.sheet.snap(&through) else {
                continue;
            };
            if snap.distance_mm > limit {
                self.offset_watch.offsets.remove(claw);
                reviews.push(format!(
                    "frame {sequence}: claw {claw} landed {:.1} mm from the centre of tube {} through its marker's offset, as no seated claw is: the offset is dropped and the claw estimated from its marker as seen",
                    snap.distance_mm,
                    self.names.label(snap.tube)
                ));
            }
        }
    }

    /// `e` with the offset of `claw`'s marker taken off, and whether there was one.
    pub(super) fn through_marker_offset(
        &self,
        claw: u32,
        mut e: ClawEstimate,
    ) -> (ClawEstimate, bool) {
        let Some(o) = self.offset_watch.offsets.get(&claw) else {
            return (e, false);
        };
        let by = o.on_sheet_mm(e.yaw_rad);
        e.position_mm -= by;
        e.alternative_mm = e.alternative_mm.map(|a| a - by);
        (e, true)
    }
}
