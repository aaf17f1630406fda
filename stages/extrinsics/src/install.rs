//! The install entry checked against the second witness: each claw's tube as the sheet stage's
//! `camera_from_world` and the claw's marker put it, beside the tube the operator entered. An
//! entry the sheet contradicts is refused before anything is installed, naming each claw with
//! both tubes; a whole pattern moved by one step is named as such. The entry is also held to
//! the robot's claw pattern, which needs neither the sheet nor the markers: a claw whose marker
//! the camera cannot see at install is still checked.

use nalgebra::{Point2, Vector2};
use sgloc_geometry::claw::claw_from_marker_plane;
use sgloc_geometry::consistency::{self, SnappedClaw};
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::{CameraModel, Pose, TubeId, TubeSheet};
use sgloc_msgs::{
    InstallCheck, InstallCheckClaw, InstallVerdict, SheetState, INSTALL_CLAW_AGREES,
    INSTALL_CLAW_DISAGREES, INSTALL_CLAW_ENTERED, INSTALL_CLAW_OFF_PATTERN,
    INSTALL_CLAW_PATTERN_PLACED, INSTALL_CLAW_PLACED, INSTALL_CLAW_SEEN, INSTALL_CLAW_WORST_FIT,
    MAX_CLAWS,
};

/// The sheet stage's latest placement of the camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SheetFix {
    pub camera_from_world: Pose,
    pub state: SheetState,
    /// The openings fit the camera's projection of the lattice: the pose is the camera's (up
    /// to the placement when relative).
    pub fits: bool,
    /// The frame it was found on, and that frame's exposure time.
    pub sequence: u64,
    pub capture_time_ns: u64,
}

/// What the operator gave.
#[derive(Debug, Clone, PartialEq)]
pub enum PendingInstall {
    /// Each claw's tube, as counted.
    Entry(Vec<(u32, TubeId)>),
    /// No count: the claws' tubes from the sheet. `dry_run`: only say which they are.
    FromSheet { dry_run: bool },
}

impl PendingInstall {
    pub fn entered(&self) -> &[(u32, TubeId)] {
        match self {
            PendingInstall::Entry(claws) => claws,
            PendingInstall::FromSheet { .. } => &[],
        }
    }
}

/// One claw at the check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClawCheck {
    pub claw: u32,
    pub entered: Option<TubeId>,
    /// Where the sheet's extrinsics and the claw's marker put it (`None`: marker not seen or
    /// no absolute registration).
    pub sheet: Option<TubeId>,
    /// Its marker was seen in the frame.
    pub seen: bool,
    pub marker_rms_px: f64,
    pub worst_fit: bool,
    /// Its entered tube is off the claw pattern the other entered claws hold.
    pub off_pattern: bool,
    /// The tube the other entered claws' pattern puts it in (one claw off, three agreeing).
    pub pattern: Option<TubeId>,
}

/// An entry against the sheet.
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub claws: Vec<ClawCheck>,
    pub sheet_state: SheetState,
    /// Every claw the sheet placed is off its entry by this (entry minus sheet), and there are
    /// at least two.
    pub pattern_shift: Option<(i32, i32)>,
}

impl Check {
    pub fn disagreeing(&self) -> impl Iterator<Item = &ClawCheck> {
        self.claws
            .iter()
            .filter(|c| matches!((c.entered, c.sheet), (Some(e), Some(s)) if e != s))
    }

    pub fn sheet_tubes(&self) -> Vec<(u32, TubeId)> {
        self.claws
            .iter()
            .filter_map(|c| c.sheet.map(|t| (c.claw, t)))
            .collect()
    }
}

/// Each robot claw whose marker is seen (and, for a claw not in the entry, anchored), with its
/// tube by the sheet when the sheet's registration is absolute.
#[allow(clippy::too_many_arguments)]
pub fn check(
    camera: &CameraModel,
    robot: &RobotModel,
    sheet: &TubeSheet,
    fix: Option<&SheetFix>,
    pending: &PendingInstall,
    markers: &[(u32, [Point2<f64>; 4])],
    anchored: &dyn Fn(u32) -> bool,
    corner_sigma_px: f64,
) -> Check {
    let sheet_state = fix.map_or(SheetState::NotInView, |f| f.state);
    let absolute = fix.filter(|f| f.state == SheetState::Absolute);
    let entered = pending.entered();
    let mut claws = Vec::new();
    for spec in &robot.claws {
        let entry = entered
            .iter()
            .find(|(c, _)| *c == spec.claw)
            .map(|(_, t)| *t);
        if entry.is_none() && (!entered.is_empty() || !anchored(spec.claw)) {
            continue;
        }
        let Some((_, corners)) = markers.iter().find(|(id, _)| *id == spec.marker_id) else {
            if entry.is_some() {
                claws.push(ClawCheck {
                    claw: spec.claw,
                    entered: entry,
                    sheet: None,
                    seen: false,
                    marker_rms_px: 0.0,
                    worst_fit: false,
                    off_pattern: false,
                    pattern: None,
                });
            }
            continue;
        };
        let seen = absolute.and_then(|f| {
            let e = claw_from_marker_plane(
                camera,
                &f.camera_from_world,
                spec,
                robot.marker_size_mm,
                corners,
                corner_sigma_px,
            )
            .ok()?;
            sheet.snap(&e.position_mm).map(|s| s.tube)
        });
        claws.push(ClawCheck {
            claw: spec.claw,
            entered: entry,
            sheet: seen,
            seen: true,
            marker_rms_px: 0.0,
            worst_fit: false,
            off_pattern: false,
            pattern: None,
        });
    }
    let offsets: Vec<(i32, i32)> = claws
        .iter()
        .filter_map(|c| Some((c.entered?, c.sheet?)))
        .map(|(e, s)| (e.row - s.row, e.col - s.col))
        .collect();
    let pattern_shift =
        (offsets.len() >= 2 && offsets[0] != (0, 0) && offsets.iter().all(|o| *o == offsets[0]))
            .then(|| offsets[0]);
    Check {
        claws,
        sheet_state,
        pattern_shift,
    }
}

/// The entered tubes against the robot's claw pattern: the robot stands in its pattern at
/// install, so each entered claw puts the pattern's origin somewhere, and they must agree
/// (the same check the snap stage makes after every crawl cycle). Every entered claw must be
/// one of the robot's and a usable tube (`set_install` holds that).
pub fn pattern_check(
    robot: &RobotModel,
    sheet: &TubeSheet,
    entered: &[(u32, TubeId)],
) -> consistency::Verdict {
    let claws: Vec<SnappedClaw> = entered
        .iter()
        .filter_map(|&(claw, tube)| {
            let spec = robot.claw(claw)?;
            Some(SnappedClaw {
                claw,
                tube,
                centre_mm: sheet.centre(tube)?,
                pattern_mm: Vector2::new(spec.pattern_mm[0], spec.pattern_mm[1]),
            })
        })
        .collect();
    consistency::check(&claws, sheet)
}

impl Check {
    /// Marks the claws off the claw pattern, and where the pattern puts the one it places.
    pub fn apply_pattern(&mut self, off: &OffPattern) {
        match off {
            OffPattern::One { claw, expected } => {
                for c in self.claws.iter_mut().filter(|c| c.claw == *claw) {
                    c.off_pattern = true;
                    c.pattern = Some(*expected);
                }
            }
            OffPattern::NoMajority { disagreeing, .. } => {
                for c in self
                    .claws
                    .iter_mut()
                    .filter(|c| disagreeing.contains(&c.claw))
                {
                    c.off_pattern = true;
                }
            }
        }
    }
}

/// Tubes that do not hold the robot's claw pattern: the claw pattern's verdicts that refuse an
/// install.
pub enum OffPattern<'a> {
    /// One claw off, three agreeing on where it belongs.
    One { claw: u32, expected: TubeId },
    /// Claws off with no three agreeing to say which.
    NoMajority {
        disagreeing: &'a [u32],
        unconfirmed: &'a [u32],
    },
}

impl<'a> OffPattern<'a> {
    /// `None` where the tubes hold the pattern (or are too few to hold it to).
    pub fn of(verdict: &'a consistency::Verdict) -> Option<Self> {
        match verdict {
            consistency::Verdict::Consistent | consistency::Verdict::TooFew => None,
            consistency::Verdict::Corrected { claw, expected, .. } => Some(OffPattern::One {
                claw: *claw,
                expected: *expected,
            }),
            consistency::Verdict::Ambiguous {
                disagreeing,
                unconfirmed,
                ..
            } => Some(OffPattern::NoMajority {
                disagreeing,
                unconfirmed,
            }),
        }
    }
}

/// The words of a refusal by the claw pattern, of the operator's entry or (`from_sheet`) of
/// the tubes the sheet sees the claws in.
pub fn pattern_refusal(
    off: &OffPattern,
    tubes: &[(u32, TubeId)],
    names: &sgloc_geometry::numbering::TubeNames,
    from_sheet: bool,
) -> String {
    let tube_of = |claw: u32| {
        tubes
            .iter()
            .find(|(c, _)| *c == claw)
            .map_or_else(|| "?".to_owned(), |(_, t)| names.label(*t))
    };
    let listed = |claws: &[u32]| {
        claws
            .iter()
            .map(|c| format!("claw {c} {}", tube_of(*c)))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let (what, whose) = if from_sheet {
        ("install from the sheet refused", "the tubes the sheet sees")
    } else {
        ("install entry refused", "the entered tubes")
    };
    let body = match off {
        OffPattern::One { claw, expected } => {
            let placed = if from_sheet {
                format!("the sheet sees claw {claw} in {}", tube_of(*claw))
            } else {
                format!("claw {claw} entered {}", tube_of(*claw))
            };
            format!(
                "{placed}, but the robot's claw pattern puts it in {} from the other claws' tubes",
                names.label(*expected)
            )
        }
        OffPattern::NoMajority {
            disagreeing,
            unconfirmed,
        } => format!(
            "{whose} do not hold the robot's claw pattern ({} against {}), and no three claws agree to say which is off",
            listed(unconfirmed),
            listed(disagreeing)
        ),
    };
    let next = if from_sheet {
        "a claw's marker may be off its claw: enter the claws' tubes (`sgloc calibrate RUN --claw ...`)"
    } else {
        "check the claws' tubes, or install from the sheet (`sgloc calibrate RUN --confirm`)"
    };
    format!("{what}: {body}. Nothing is installed: {next}")
}

/// The refusal's words: each disagreeing claw with both tubes, and the pattern's move.
pub fn refusal(check: &Check, names: &sgloc_geometry::numbering::TubeNames) -> String {
    let claws: Vec<String> = check
        .disagreeing()
        .map(|c| {
            let (entered, seen) = (
                names.label(c.entered.expect("entered")),
                names.label(c.sheet.expect("seen")),
            );
            format!(
                "claw {} entered {entered}, the sheet sees it in {seen}",
                c.claw
            )
        })
        .collect();
    let mut text = format!("install entry refused: {}", claws.join("; "));
    if let Some((rows, cols)) = check.pattern_shift {
        text += &format!(
            ". The whole pattern is moved by {rows:+} rows and {cols:+} columns of the sheet: the count is off, not one claw"
        );
    }
    text + ". Nothing is installed: count the tubes again, or install from the sheet (`sgloc calibrate RUN --confirm`)"
}

/// The `install_check` message.
pub fn message(
    check: &Check,
    verdict: InstallVerdict,
    rms_px: f64,
    sequence: u64,
    capture_time_ns: u64,
) -> InstallCheck {
    let mut msg = InstallCheck {
        sequence,
        capture_time_ns,
        verdict: verdict as u32,
        sheet_state: check.sheet_state as u32,
        rms_px,
        ..Default::default()
    };
    if let Some((rows, cols)) = check.pattern_shift {
        (msg.pattern_shifted, msg.shift_rows, msg.shift_cols) = (1, rows, cols);
    }
    for (slot, c) in msg.claws.iter_mut().zip(check.claws.iter().take(MAX_CLAWS)) {
        let mut flags = 0;
        if c.seen {
            flags |= INSTALL_CLAW_SEEN;
        }
        if c.entered.is_some() {
            flags |= INSTALL_CLAW_ENTERED;
        }
        if c.sheet.is_some() {
            flags |= INSTALL_CLAW_PLACED;
        }
        match (c.entered, c.sheet) {
            (Some(e), Some(s)) if e == s => flags |= INSTALL_CLAW_AGREES,
            (Some(_), Some(_)) => flags |= INSTALL_CLAW_DISAGREES,
            (None, Some(_)) | (_, None) => {}
        }
        if c.worst_fit {
            flags |= INSTALL_CLAW_WORST_FIT;
        }
        if c.off_pattern {
            flags |= INSTALL_CLAW_OFF_PATTERN;
        }
        if c.pattern.is_some() {
            flags |= INSTALL_CLAW_PATTERN_PLACED;
        }
        let entered = c.entered.unwrap_or(TubeId { row: 0, col: 0 });
        let seen = c.sheet.unwrap_or(TubeId { row: 0, col: 0 });
        let pattern = c.pattern.unwrap_or(TubeId { row: 0, col: 0 });
        *slot = InstallCheckClaw {
            claw: c.claw,
            flags,
            entered_row: entered.row,
            entered_col: entered.col,
            sheet_row: seen.row,
            sheet_col: seen.col,
            pattern_row: pattern.row,
            pattern_col: pattern.col,
            marker_rms_px: c.marker_rms_px,
        };
    }
    msg.claw_count = check.claws.len().min(MAX_CLAWS) as u32;
    msg
}
