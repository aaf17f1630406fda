//! The install: the operator's entry or the sheet's tubes, checked against the sheet and the
//! robot's claw pattern, solved, installed or refused.

use super::{Change, ExtrinsicsCore, FrameInput, KnownTube};
use crate::install::{self, PendingInstall};
use sgloc_geometry::extrinsics::{AnchoredMarker, CycleSighting};
use sgloc_geometry::TubeId;
use sgloc_msgs::{ExtrinsicsReason, InstallCheck, InstallVerdict, SheetState};
use std::collections::VecDeque;

/// Why an install entry is refused as soon as it is given, before any frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EntryRefused {
    #[error("claw {0} is not one of the robot's claws")]
    UnknownClaw(u32),
    /// The cell cannot take a claw: its status (`None` off the sheet).
    #[error("claw {claw}: tube {tube} {}", match cell {
        Some(status) => format!("is {} (no claw anchors there)", status.name().replace('_', " ")),
        None => "is not a tube of the sheet".to_owned(),
    })]
    NoAnchor {
        claw: u32,
        tube: String,
        cell: Option<sgloc_geometry::tubesheet::TubeStatus>,
    },
    #[error("{0} claws given: the install entry needs at least 3")]
    TooFew(usize),
}

impl ExtrinsicsCore {
    /// The operator's entry: each claw's tube. It replaces any extrinsics at the next frame
    /// with three of its claws' markers.
    pub fn set_install(&mut self, claws: Vec<(u32, TubeId)>) -> Result<(), EntryRefused> {
        for (claw, tube) in &claws {
            if self.robot.claw(*claw).is_none() {
                return Err(EntryRefused::UnknownClaw(*claw));
            }
            if self.sheet.centre(*tube).is_none() {
                return Err(EntryRefused::NoAnchor {
                    claw: *claw,
                    tube: self.names.label(*tube),
                    cell: self.sheet.status(*tube),
                });
            }
        }
        if claws.len() < 3 {
            return Err(EntryRefused::TooFew(claws.len()));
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

    /// The pending install on this frame: checked against the sheet and the claw pattern,
    /// solved, and refused when the sheet sees a claw elsewhere, the entry does not hold the
    /// robot's claw pattern, or the markers do not fit the entry.
    pub(super) fn try_install(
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
                // A claw the sheet puts off the robot's claw pattern (its marker knocked off
                // its claw, say) is not installed from the sheet, nor proposed.
                let verdict = install::pattern_check(&self.robot, &self.sheet, &seen);
                if let Some(off) = install::OffPattern::of(&verdict) {
                    check.apply_pattern(&off);
                    let message = install::pattern_refusal(&off, &seen, &self.names, true);
                    return Some(self.refuse_by_pattern(
                        input,
                        &check,
                        message,
                        InstallVerdict::SheetCannotSay,
                        changes,
                    ));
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
            if let Some(off) = install::OffPattern::of(&verdict) {
                check.apply_pattern(&off);
                let message = install::pattern_refusal(&off, entered, &self.names, false);
                return Some(self.refuse_by_pattern(
                    input,
                    &check,
                    message,
                    InstallVerdict::RefusedByPattern,
                    changes,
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
        let message = format!(
            "install from {source}: extrinsics from {} markers, RMS {:.3} px{}; {witness}",
            found.len(),
            s.rms_px,
            if missing.is_empty() {
                String::new()
            } else {
                format!(" (claws {missing:?} not seen)")
            }
        );
        changes.push(Change {
            missing_claws: missing,
            ..Change::solved(current, sequence, time, message)
        });
        Some(install::message(&check, verdict, s.rms_px, sequence, time))
    }

    /// The install refused because its tubes (entered, or the sheet's) do not hold the robot's
    /// claw pattern: nothing installed, the claws off the pattern named in the change.
    fn refuse_by_pattern(
        &mut self,
        input: &FrameInput,
        check: &install::Check,
        message: String,
        verdict: InstallVerdict,
        changes: &mut Vec<Change>,
    ) -> InstallCheck {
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
        install::message(check, verdict, 0.0, input.sequence, input.capture_time_ns)
    }

    pub(super) fn waiting(&self, input: &FrameInput, missing: Vec<u32>, message: String) -> Change {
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
}
