//! `sgloc-snap`: snaps each anchored, seen claw to the nearest usable tube, with its margin, and
//! runs the four-claw consistency check when a crawl cycle completes.
//!
//! Input: `claw_estimates` (ClawEstimates). Output: `snapped` (SnappedClaws, one per frame).
//! A claw checked at a cycle's completion keeps its checked tube while it stays anchored; a
//! claw in the air is in no tube.

use anyhow::Result;
use nalgebra::{Matrix2, Point2, Vector2};
use serde::Deserialize;
use sgloc_domain::site::site_of;
use sgloc_geometry::consistency::{self, Verdict as CheckVerdict};
use sgloc_geometry::numbering::TubeNames;
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::{TubeId, TubeSheet};
use sgloc_msgs::{
    ClawEstimates, SnappedClaw, SnappedClaws, Verdict, CLAW_AMBIGUOUS, CLAW_ANCHORED,
    CLAW_CORRECTED, CLAW_MARKER_OFFSET, CLAW_NEEDS_REVIEW, CLAW_OFF_CENTRE, CLAW_OFF_TUBE,
    CLAW_SEEN, CLAW_SHEET_AGREES, CLAW_SHEET_DISAGREES, CLAW_SHEET_PLACED, CLAW_SNAPPED,
    EVENT_CYCLE_COMPLETE, MAX_CLAWS,
};
use sgloc_runtime::stage_api::{
    Context, FieldError, Filter, Input, Output, PipelineConfig, PortSpec, Received, Sender, Stage,
};
use std::collections::BTreeMap;

fn default_sigmas() -> f64 {
    3.0
}

fn default_off_centre() -> f64 {
    3.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SnapParams {
    /// A snap is ambiguous when the margin to the second-nearest tube is below this many
    /// standard deviations of the estimate.
    #[serde(default = "default_sigmas")]
    pub ambiguity_sigmas: f64,
    /// A claw whose estimate is farther than this from its tube's centre, though nearest it, is
    /// flagged for review (`off_centre`): a seated claw is within the drilling tolerance of its
    /// tube, and the default method's error stays under 1 mm, so an estimate this far off says
    /// its marker is off its claw (knocked on its mount) or the extrinsics are off, and a few mm
    /// more would be the wrong tube, unflagged. 0: off (the paper's method, whose errors reach
    /// 6 mm, flags only what its consistency check does).
    #[serde(default = "default_off_centre")]
    pub off_centre_mm: f64,
}

/// What the consistency check said, for the log.
#[derive(Debug, Clone, PartialEq)]
pub struct Review {
    pub claw: u32,
    pub message: String,
}

pub struct SnapCore {
    robot: RobotModel,
    sheet: TubeSheet,
    /// How the REVIEW lines write a tube (the plant's numbering).
    names: TubeNames,
    ambiguity_sigmas: f64,
    /// `SnapParams::off_centre_mm` (0: off).
    off_centre_mm: f64,
    /// Tubes checked when the last cycle completed, with their flags, while still anchored.
    checked: BTreeMap<u32, (TubeId, u32)>,
    /// The last frame processed: frames missing after it (a stage upstream restarting) may
    /// hide a step, so the checked tubes are not kept across them.
    last_sequence: Option<u64>,
}

/// What a restarted snap stage resumes from.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SnapState {
    pub last_sequence: Option<u64>,
    /// (claw, row, col, flags) of the claws checked at the last cycle's completion.
    pub checked: Vec<(u32, i32, i32, u32)>,
}

/// Saved when the checked claws change; the frame it was saved at tells the restarted stage
/// whether frames went missing since.
impl sgloc_runtime::RestartState for SnapState {
    type Key = Vec<(u32, i32, i32, u32)>;
    fn key(&self) -> Self::Key {
        self.checked.clone()
    }
}

impl SnapCore {
    pub fn new(robot: RobotModel, sheet: TubeSheet, ambiguity_sigmas: f64) -> Self {
        let names = TubeNames::sheet_numbers(&sheet);
        Self {
            robot,
            sheet,
            names,
            ambiguity_sigmas,
            off_centre_mm: 0.0,
            checked: BTreeMap::new(),
            last_sequence: None,
        }
    }

    /// The same core writing tubes in the plant's numbering.
    pub fn with_names(self, names: TubeNames) -> Self {
        Self { names, ..self }
    }

    pub fn label(&self, row: i32, col: i32) -> String {
        self.names.label(TubeId { row, col })
    }

    /// The same core flagging claws farther than `mm` from their tube's centre (0: off).
    pub fn with_off_centre_mm(self, mm: f64) -> Self {
        Self {
            off_centre_mm: mm,
            ..self
        }
    }

    /// What a restarted stage resumes from.
    pub fn state(&self) -> SnapState {
        SnapState {
            last_sequence: self.last_sequence,
            checked: self
                .checked
                .iter()
                .map(|(claw, (tube, flags))| (*claw, tube.row, tube.col, *flags))
                .collect(),
        }
    }

    pub fn resume(&mut self, state: &SnapState) {
        self.last_sequence = state.last_sequence;
        self.checked = state
            .checked
            .iter()
            .map(|&(claw, row, col, flags)| (claw, (TubeId { row, col }, flags)))
            .collect();
    }

    /// One frame's estimates to snapped claws, and the reviews the check raised.
    pub fn process(&mut self, est: &ClawEstimates) -> (SnappedClaws, Vec<Review>) {
        // A claw "still anchored" across frames that never came may have stepped meanwhile.
        if self
            .last_sequence
            .is_some_and(|last| est.sequence > last + 1)
        {
            self.checked.clear();
        }
        self.last_sequence = Some(est.sequence);
        let mut out = SnappedClaws {
            sequence: est.sequence,
            capture_time_ns: est.capture_time_ns,
            cycle: est.cycle,
            events: est.events,
            ..Default::default()
        };
        let half_pitch = self.sheet.pitch_mm() / 2.0;
        for (slot, obs) in est.claws().iter().enumerate().take(MAX_CLAWS) {
            let mut s = SnappedClaw {
                claw: obs.claw,
                claw_flags: obs.claw_flags & (CLAW_SEEN | CLAW_ANCHORED),
                ..Default::default()
            };
            // Extrinsics found the marker's two poses in different tubes (the planar ambiguity).
            if obs.claw_flags & CLAW_AMBIGUOUS != 0 && obs.claw_flags & CLAW_ANCHORED != 0 {
                s.claw_flags |= CLAW_AMBIGUOUS | CLAW_NEEDS_REVIEW;
            }
            let anchored = obs.claw_flags & CLAW_ANCHORED != 0;
            // Extrinsics found its marker off its claw and took the offset off its estimate.
            if obs.claw_flags & CLAW_MARKER_OFFSET != 0 && anchored {
                s.claw_flags |= CLAW_MARKER_OFFSET | CLAW_NEEDS_REVIEW;
            }
            if !anchored {
                self.checked.remove(&obs.claw);
            }
            let finite = obs
                .position_mm
                .iter()
                .chain(&obs.covariance_mm2)
                .all(|v| v.is_finite());
            if anchored && obs.claw_flags & CLAW_SEEN != 0 && finite {
                let p = Point2::new(obs.position_mm[0], obs.position_mm[1]);
                s.measured_mm = obs.position_mm;
                let c = obs.covariance_mm2;
                s.sigma_mm = Matrix2::new(c[0], c[1], c[1], c[2])
                    .symmetric_eigenvalues()
                    .max()
                    .max(0.0)
                    .sqrt();
                if let Some(snap) = self.sheet.snap(&p) {
                    s.claw_flags |= CLAW_SNAPPED;
                    s.tube_row = snap.tube.row;
                    s.tube_col = snap.tube.col;
                    s.snapped_mm = [snap.centre_mm.x, snap.centre_mm.y];
                    s.distance_mm = snap.distance_mm;
                    s.margin_mm = snap.margin_mm();
                    if snap.distance_mm >= half_pitch {
                        s.claw_flags |= CLAW_OFF_TUBE | CLAW_NEEDS_REVIEW;
                    } else if self.off_centre_mm > 0.0 && snap.distance_mm > self.off_centre_mm {
                        s.claw_flags |= CLAW_OFF_CENTRE | CLAW_NEEDS_REVIEW;
                    }
                    if s.margin_mm < self.ambiguity_sigmas * s.sigma_mm {
                        s.claw_flags |= CLAW_AMBIGUOUS | CLAW_NEEDS_REVIEW;
                    }
                }
            }
            out.claws[slot] = s;
            out.claw_count = slot as u32 + 1;
        }

        let mut reviews = Vec::new();
        let check_frame = est.events & EVENT_CYCLE_COMPLETE != 0;
        if check_frame {
            out.verdict = self.check(&mut out, &mut reviews) as u32;
        } else {
            // Claws checked at the cycle's end keep their tube while anchored.
            for s in out.claws.iter_mut().take(out.claw_count as usize) {
                if let Some((tube, flags)) = self.checked.get(&s.claw) {
                    if s.claw_flags & CLAW_SNAPPED != 0 {
                        self.set_tube(s, *tube);
                        s.claw_flags |= flags & (CLAW_CORRECTED | CLAW_NEEDS_REVIEW);
                    }
                }
            }
        }
        self.witness(est, &mut out, check_frame, &mut reviews);
        (out, reviews)
    }

    /// The sheet's witness beside the markers' tube: each claw the sheet placed agrees or
    /// disagrees; a disagreement is for review, and at a cycle's check says both tubes (and
    /// names a whole pattern moved by one step).
    fn witness(
        &self,
        est: &ClawEstimates,
        out: &mut SnappedClaws,
        check_frame: bool,
        reviews: &mut Vec<Review>,
    ) {
        let mut disagreeing = Vec::new();
        for (obs, s) in est.claws().iter().zip(out.claws.iter_mut()) {
            if obs.claw_flags & CLAW_SHEET_PLACED == 0
                || s.claw_flags & CLAW_SNAPPED == 0
                || !obs.sheet_position_mm.iter().all(|v| v.is_finite())
            {
                continue;
            }
            let Some(seen) = self.sheet.snap(&Point2::new(
                obs.sheet_position_mm[0],
                obs.sheet_position_mm[1],
            )) else {
                continue;
            };
            s.claw_flags |= CLAW_SHEET_PLACED;
            (s.sheet_tube_row, s.sheet_tube_col) = (seen.tube.row, seen.tube.col);
            let tube = TubeId {
                row: s.tube_row,
                col: s.tube_col,
            };
            if seen.tube == tube {
                s.claw_flags |= CLAW_SHEET_AGREES;
            } else {
                s.claw_flags |= CLAW_SHEET_DISAGREES | CLAW_NEEDS_REVIEW;
                disagreeing.push((s.claw, tube, seen.tube));
            }
        }
        if !check_frame || disagreeing.is_empty() {
            return;
        }
        let offsets: Vec<(i32, i32)> = disagreeing
            .iter()
            .map(|(_, t, w)| (t.row - w.row, t.col - w.col))
            .collect();
        let placed = out
            .claws()
            .iter()
            .filter(|c| c.claw_flags & CLAW_SHEET_PLACED != 0)
            .count();
        let pattern = (disagreeing.len() >= 2
            && disagreeing.len() == placed
            && offsets.iter().all(|o| *o == offsets[0]))
        .then(|| offsets[0]);
        for (claw, tube, seen) in &disagreeing {
            let (tube, seen) = (self.names.label(*tube), self.names.label(*seen));
            let whole = pattern.map_or(String::new(), |(r, c)| {
                format!(
                    " (the whole pattern is moved by {r:+} rows and {c:+} columns of the sheet)"
                )
            });
            reviews.push(Review {
                claw: *claw,
                message: format!("cycle {}: claw {claw}: the markers put it in {tube}, the sheet sees it in {seen}{whole}: review it", out.cycle),
            });
        }
    }

    fn set_tube(&self, s: &mut SnappedClaw, tube: TubeId) {
        s.tube_row = tube.row;
        s.tube_col = tube.col;
        if let Some(c) = self.sheet.centre(tube) {
            s.snapped_mm = [c.x, c.y];
        }
    }

    fn check(&mut self, out: &mut SnappedClaws, reviews: &mut Vec<Review>) -> Verdict {
        let n = out.claw_count as usize;
        let mut placed = Vec::new();
        for s in out.claws[..n]
            .iter()
            .filter(|s| s.claw_flags & CLAW_SNAPPED != 0)
        {
            let Some(spec) = self.robot.claw(s.claw) else {
                continue;
            };
            placed.push(consistency::SnappedClaw {
                claw: s.claw,
                tube: TubeId {
                    row: s.tube_row,
                    col: s.tube_col,
                },
                centre_mm: Point2::new(s.snapped_mm[0], s.snapped_mm[1]),
                pattern_mm: Vector2::new(spec.pattern_mm[0], spec.pattern_mm[1]),
            });
        }
        let verdict = consistency::check(&placed, &self.sheet);
        let wire = match &verdict {
            CheckVerdict::Consistent => Verdict::Consistent,
            CheckVerdict::TooFew => Verdict::TooFew,
            CheckVerdict::Corrected {
                claw,
                observed,
                expected,
                ..
            } => {
                if let Some(s) = out.claws[..n].iter_mut().find(|s| s.claw == *claw) {
                    let tube = *expected;
                    self.set_tube(s, tube);
                    s.claw_flags |= CLAW_CORRECTED | CLAW_NEEDS_REVIEW;
                }
                let (observed, expected) =
                    (self.names.label(*observed), self.names.label(*expected));
                reviews.push(Review {
                    claw: *claw,
                    message: format!(
                        "cycle {}: claw {claw} snapped to {observed} but the other claws put it in {expected}: corrected, review it",
                        out.cycle
                    ),
                });
                Verdict::Corrected
            }
            CheckVerdict::Ambiguous {
                disagreeing,
                unconfirmed,
                reason,
            } => {
                for s in out.claws[..n]
                    .iter_mut()
                    .filter(|s| disagreeing.contains(&s.claw) || unconfirmed.contains(&s.claw))
                {
                    s.claw_flags |= CLAW_NEEDS_REVIEW;
                }
                for claw in disagreeing {
                    reviews.push(Review {
                        claw: *claw,
                        message: format!("cycle {}: claw {claw} disagrees with the others, not corrected ({reason}): review it", out.cycle),
                    });
                }
                for claw in unconfirmed {
                    reviews.push(Review {
                        claw: *claw,
                        message: format!("cycle {}: claw {claw} agrees with too few of the others to be confirmed ({reason}): review it", out.cycle),
                    });
                }
                Verdict::Ambiguous
            }
        };
        for s in out.claws[..n]
            .iter()
            .filter(|s| s.claw_flags & (CLAW_AMBIGUOUS | CLAW_OFF_TUBE) != 0)
        {
            reviews.push(Review {
                claw: s.claw,
                message: format!(
                    "cycle {}: claw {} at {:.1} mm from {}, margin {:.1} mm for sigma {:.1} mm: review it",
                    out.cycle,
                    s.claw,
                    s.distance_mm,
                    self.label(s.tube_row, s.tube_col),
                    s.margin_mm,
                    s.sigma_mm
                ),
            });
        }
        for s in out.claws[..n]
            .iter()
            .filter(|s| s.claw_flags & CLAW_OFF_CENTRE != 0)
        {
            reviews.push(Review {
                claw: s.claw,
                message: format!(
                    "cycle {}: claw {} at {:.1} mm from the centre of {}, more than a seated claw can be ({:.1} mm): its marker may be off its claw, review it",
                    out.cycle,
                    s.claw,
                    s.distance_mm,
                    self.label(s.tube_row, s.tube_col),
                    self.off_centre_mm
                ),
            });
        }
        for s in out.claws[..n]
            .iter()
            .filter(|s| s.claw_flags & CLAW_MARKER_OFFSET != 0 && s.claw_flags & CLAW_SNAPPED != 0)
        {
            reviews.push(Review {
                claw: s.claw,
                message: format!(
                    "cycle {}: claw {} in {}, estimated through its marker's offset (the marker was found off its claw): check the marker's mount and the tube",
                    out.cycle,
                    s.claw,
                    self.label(s.tube_row, s.tube_col),
                ),
            });
        }
        self.checked = out.claws[..n]
            .iter()
            .filter(|s| s.claw_flags & CLAW_SNAPPED != 0)
            .map(|s| {
                (
                    s.claw,
                    (
                        TubeId {
                            row: s.tube_row,
                            col: s.tube_col,
                        },
                        s.claw_flags,
                    ),
                )
            })
            .collect();
        wire
    }
}

pub struct SnapStage {
    core: SnapCore,
}

const ESTIMATES: Input<ClawEstimates> = Input::new("claw_estimates");
const SNAPPED: Output<SnappedClaws> = Output::new("snapped");

sgloc_runtime::outputs! {
    pub struct SnapOut {
        snapped(SNAPPED): Sender<SnappedClaws>,
    }
}

impl Stage for SnapStage {
    type Params = SnapParams;
    type Outputs = SnapOut;
    const INPUTS: &'static [PortSpec] = &[ESTIMATES.spec()];
    const OUTPUTS: &'static [PortSpec] = &[SNAPPED.spec()];

    fn validate(p: &SnapParams, config: &PipelineConfig) -> Result<(), FieldError> {
        if p.ambiguity_sigmas.is_nan() || p.ambiguity_sigmas < 0.0 {
            return Err(FieldError::new("ambiguity_sigmas", "must be >= 0"));
        }
        if !(p.off_centre_mm.is_finite() && p.off_centre_mm >= 0.0) {
            return Err(FieldError::new(
                "off_centre_mm",
                "must be a finite number >= 0 (0: off)",
            ));
        }
        let site = site_of(config)?;
        site.robot(config)?;
        let sheet = site.sheet(config)?;
        site.names(&sheet)?;
        Ok(())
    }

    fn new(p: SnapParams, ctx: &mut Context) -> Result<Self> {
        let site = site_of(&ctx.config)?;
        let robot = site.robot(&ctx.config)?;
        let sheet = site.sheet(&ctx.config)?;
        let names = site.names(&sheet)?;
        ctx.info(&format!(
            "snapping to {} (pitch {} mm, tubes written `{}`), ambiguous below {} sigma",
            site.sheet,
            sheet.pitch_mm(),
            names.numbering().format,
            p.ambiguity_sigmas
        ));
        let mut core = SnapCore::new(robot, sheet, p.ambiguity_sigmas)
            .with_off_centre_mm(p.off_centre_mm)
            .with_names(names);
        if let Some(state) = ctx.resume_state::<SnapState>()? {
            ctx.info(&format!(
                "restarted: resuming after frame {:?} with {} checked claws from {}",
                state.last_sequence,
                state.checked.len(),
                ctx.state_path().display()
            ));
            core.resume(&state);
        }
        Ok(Self { core })
    }
}

sgloc_runtime::inputs! {
    pub enum SnapInput<'a> {
        Estimates(ESTIMATES: &'a ClawEstimates),
    }
}

impl Filter for SnapStage {
    type Input<'a> = SnapInput<'a>;

    fn on_input<'s>(
        &mut self,
        ctx: &mut Context,
        out: &SnapOut,
        input: SnapInput<'s>,
        _sample: &Received<'s>,
    ) -> Result<()> {
        let SnapInput::Estimates(est) = input;
        let (msg, reviews) = self.core.process(est);
        ctx.send(&out.snapped, &msg)?;
        // The consistency check's memory survives a restart.
        ctx.keep_state(&self.core.state())?;
        for r in &reviews {
            ctx.warn(&format!("REVIEW {}", r.message));
        }
        if msg.events & EVENT_CYCLE_COMPLETE != 0 {
            let tubes: Vec<String> = msg
                .claws()
                .iter()
                .map(|s| {
                    if s.claw_flags & CLAW_SNAPPED != 0 {
                        format!("{}:{}", s.claw, self.core.label(s.tube_row, s.tube_col))
                    } else {
                        format!("{}:-", s.claw)
                    }
                })
                .collect();
            ctx.info(&format!(
                "cycle {} complete: {} ({:?})",
                msg.cycle,
                tubes.join(" "),
                Verdict::from_u32(msg.verdict)
            ));
        }
        let snapped: Vec<&SnappedClaw> = msg
            .claws()
            .iter()
            .filter(|s| s.claw_flags & CLAW_SNAPPED != 0)
            .collect();
        ctx.rec.log(
            "world/claws/snapped",
            &rerun::Points3D::new(
                snapped
                    .iter()
                    .map(|s| [s.snapped_mm[0] as f32, s.snapped_mm[1] as f32, 0.0]),
            )
            .with_labels(snapped.iter().map(|s| {
                format!(
                    "claw {} {}",
                    s.claw,
                    self.core.label(s.tube_row, s.tube_col)
                )
            }))
            .with_radii([8.0f32])
            .with_colors(snapped.iter().map(|s| {
                if s.claw_flags & CLAW_NEEDS_REVIEW != 0 {
                    rerun::Color::from_rgb(230, 40, 40)
                } else {
                    rerun::Color::from_rgb(40, 200, 80)
                }
            })),
        )?;
        for s in &snapped {
            ctx.rec.log(
                format!("snap/claw{}/distance_mm", s.claw),
                &rerun::Scalars::single(s.distance_mm),
            )?;
            ctx.rec.log(
                format!("snap/claw{}/margin_mm", s.claw),
                &rerun::Scalars::single(s.margin_mm),
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sgloc_geometry::tubesheet::hualong_one;
    use sgloc_msgs::ClawObservation;

    fn sheet() -> TubeSheet {
        TubeSheet::Lattice(hualong_one())
    }

    /// Estimates of the four claws standing with claw 3 in `origin`, each `offset` mm off.
    fn estimates(
        origin: TubeId,
        offsets: [[f64; 2]; 4],
        events: u32,
        anchored: u32,
    ) -> ClawEstimates {
        let robot = RobotModel::paper_default();
        let o = sheet().centre(origin).unwrap();
        let mut e = ClawEstimates {
            sequence: 9,
            events,
            cycle: 2,
            claw_count: 4,
            ..Default::default()
        };
        for (i, c) in robot.claws.iter().enumerate() {
            let p = o
                + Vector2::new(c.pattern_mm[0], c.pattern_mm[1])
                + Vector2::new(offsets[i][0], offsets[i][1]);
            let flags = CLAW_SEEN
                | if anchored & (1 << i) != 0 {
                    CLAW_ANCHORED
                } else {
                    0
                };
            e.claws[i] = ClawObservation {
                claw: c.claw,
                marker_id: c.marker_id,
                claw_flags: flags,
                position_mm: [p.x, p.y],
                covariance_mm2: [0.25, 0.0, 0.25],
                ..Default::default()
            };
        }
        e
    }

    #[test]
    fn claws_snap_with_margins_and_a_claw_in_the_air_is_in_no_tube() {
        let mut core = SnapCore::new(RobotModel::paper_default(), sheet(), 3.0);
        let (out, reviews) = core.process(&estimates(
            TubeId { row: 22, col: 37 },
            [[2.0, -1.0]; 4],
            0,
            0b1011,
        ));
        assert!(reviews.is_empty());
        let claws = out.claws();
        assert_eq!(
            claws[2].claw_flags & CLAW_SNAPPED,
            0,
            "claw 3 is in the air"
        );
        assert_eq!((claws[2].tube_row, claws[2].tube_col), (0, 0));
        assert_eq!((claws[0].tube_row, claws[0].tube_col), (27, 55));
        assert!((claws[0].distance_mm - 5f64.sqrt()).abs() < 1e-3);
        assert!(claws[0].margin_mm > 15.0);
        assert_eq!(out.verdict, Verdict::NotChecked as u32);
    }

    #[test]
    fn a_claw_off_by_a_tube_is_corrected_and_kept_while_anchored() {
        let mut core = SnapCore::new(RobotModel::paper_default(), sheet(), 3.0);
        // Claw 2's estimate lands 20 mm off: nearer the next tube.
        let (out, reviews) = core.process(&estimates(
            TubeId { row: 22, col: 37 },
            [[0.0, 0.0], [0.0, 20.0], [0.0; 2], [0.0; 2]],
            EVENT_CYCLE_COMPLETE,
            15,
        ));
        assert_eq!(out.verdict, Verdict::Corrected as u32);
        let c2 = out.claws()[1];
        assert_eq!(
            c2.claw_flags & (CLAW_CORRECTED | CLAW_NEEDS_REVIEW),
            CLAW_CORRECTED | CLAW_NEEDS_REVIEW
        );
        assert_eq!((c2.tube_row, c2.tube_col), (27, 37));
        assert_eq!(reviews.len(), 1);
        assert!(reviews[0].message.contains("claw 2"));
        // The next standing frame keeps the checked tube.
        let (out, _) = core.process(&estimates(
            TubeId { row: 22, col: 37 },
            [[0.0, 0.0], [0.0, 20.0], [0.0; 2], [0.0; 2]],
            0,
            15,
        ));
        assert_eq!((out.claws()[1].tube_row, out.claws()[1].tube_col), (27, 37));
        assert_ne!(out.claws()[1].claw_flags & CLAW_CORRECTED, 0);
    }

    /// Two claws against two: the pair that agrees is no surer than the other, so all four
    /// are for review (after a camera pan, the seated-looking pair was the wrong one).
    /// The sheet's witness beside the markers': agreeing claws say so; a whole pattern the sheet
    /// puts one tube along is flagged for review with both tubes and named as a pattern move.
    #[test]
    fn the_sheet_witness_agrees_or_names_both_tubes() {
        let mut core = SnapCore::new(RobotModel::paper_default(), sheet(), 3.0);
        let mut est = estimates(
            TubeId { row: 22, col: 37 },
            [[0.0; 2]; 4],
            EVENT_CYCLE_COMPLETE,
            15,
        );
        for c in est.claws.iter_mut().take(4) {
            c.claw_flags |= CLAW_SHEET_PLACED;
            c.sheet_position_mm = [c.position_mm[0] + 1.0, c.position_mm[1]];
        }
        let (out, reviews) = core.process(&est);
        assert!(reviews.is_empty(), "{reviews:?}");
        assert!(out.claws().iter().all(
            |c| c.claw_flags & CLAW_SHEET_AGREES != 0 && c.claw_flags & CLAW_NEEDS_REVIEW == 0
        ));
        // The sheet sees every claw one row on (25 mm along y): the markers' count is off.
        for c in est.claws.iter_mut().take(4) {
            c.sheet_position_mm = [c.position_mm[0], c.position_mm[1] + 25.0];
        }
        let mut core = SnapCore::new(RobotModel::paper_default(), sheet(), 3.0);
        let (out, reviews) = core.process(&est);
        assert_eq!(reviews.len(), 4, "{reviews:?}");
        for (c, r) in out.claws().iter().zip(&reviews) {
            assert_eq!(
                c.claw_flags & (CLAW_SHEET_DISAGREES | CLAW_NEEDS_REVIEW),
                CLAW_SHEET_DISAGREES | CLAW_NEEDS_REVIEW
            );
            assert_eq!(
                (c.sheet_tube_row, c.sheet_tube_col),
                (c.tube_row + 1, c.tube_col)
            );
            let both = format!(
                "the markers put it in R{}C{}, the sheet sees it in R{}C{}",
                c.tube_row,
                c.tube_col,
                c.tube_row + 1,
                c.tube_col
            );
            assert!(
                r.message.contains(&both)
                    && r.message.contains("whole pattern is moved by -1 rows"),
                "{}",
                r.message
            );
        }
    }

    #[test]
    fn two_against_two_puts_every_claw_up_for_review() {
        let mut core = SnapCore::new(RobotModel::paper_default(), sheet(), 0.0);
        let (out, reviews) = core.process(&estimates(
            TubeId { row: 22, col: 37 },
            [[0.0, 0.0], [0.0, 20.0], [0.0, 20.0], [0.0; 2]],
            EVENT_CYCLE_COMPLETE,
            15,
        ));
        assert_eq!(out.verdict, Verdict::Ambiguous as u32);
        for c in out.claws() {
            assert_eq!(
                c.claw_flags & CLAW_NEEDS_REVIEW,
                CLAW_NEEDS_REVIEW,
                "claw {}",
                c.claw
            );
            assert_eq!(c.claw_flags & CLAW_CORRECTED, 0, "claw {}", c.claw);
        }
        assert_eq!(reviews.len(), 4, "{reviews:?}");
    }

    #[test]
    fn checked_tubes_are_not_kept_across_missing_frames() {
        let mut core = SnapCore::new(RobotModel::paper_default(), sheet(), 3.0);
        let offsets = [[0.0, 0.0], [0.0, 20.0], [0.0; 2], [0.0; 2]];
        let (out, _) = core.process(&estimates(
            TubeId { row: 22, col: 37 },
            offsets,
            EVENT_CYCLE_COMPLETE,
            15,
        ));
        assert_eq!(out.claws()[1].claw_flags & CLAW_CORRECTED, CLAW_CORRECTED);
        let state = core.state();
        assert_eq!((state.last_sequence, state.checked.len()), (Some(9), 4));
        // Frame 10 never came (a stage upstream restarting): the robot may have stepped.
        let mut later = estimates(TubeId { row: 22, col: 37 }, offsets, 0, 15);
        later.sequence = 11;
        let (out, _) = core.process(&later);
        let c2 = out.claws()[1];
        assert_eq!(
            c2.claw_flags & CLAW_CORRECTED,
            0,
            "not held in its checked tube"
        );
        assert_ne!((c2.tube_row, c2.tube_col), (27, 37));
        // A restarted stage resumes the state it saved.
        let mut other = SnapCore::new(RobotModel::paper_default(), sheet(), 3.0);
        other.resume(&state);
        assert_eq!(other.state(), state);
    }

    /// A claw 7 mm from its tube's centre (a marker knocked on its mount) still snaps to its
    /// tube, and is flagged for review with `off_centre_mm` set; 2 mm off is not; 0 is off.
    #[test]
    fn a_claw_too_far_from_its_tube_centre_is_flagged() {
        let offsets = [[0.0, 7.0], [2.0, 0.0], [0.0; 2], [0.0; 2]];
        let mut core =
            SnapCore::new(RobotModel::paper_default(), sheet(), 3.0).with_off_centre_mm(3.0);
        let (out, reviews) = core.process(&estimates(
            TubeId { row: 22, col: 37 },
            offsets,
            EVENT_CYCLE_COMPLETE,
            15,
        ));
        let (c1, c2) = (out.claws()[0], out.claws()[1]);
        assert_eq!((c1.tube_row, c1.tube_col), (27, 55), "still its tube");
        assert_eq!(
            c1.claw_flags & (CLAW_OFF_CENTRE | CLAW_NEEDS_REVIEW),
            CLAW_OFF_CENTRE | CLAW_NEEDS_REVIEW
        );
        assert_eq!(
            c2.claw_flags & (CLAW_OFF_CENTRE | CLAW_NEEDS_REVIEW),
            0,
            "2 mm is a seated claw's error"
        );
        assert!(
            reviews
                .iter()
                .any(|r| r.claw == 1 && r.message.contains("7.0 mm from the centre of R27C55")),
            "{reviews:?}"
        );
        let mut off = SnapCore::new(RobotModel::paper_default(), sheet(), 3.0);
        let (out, _) = off.process(&estimates(
            TubeId { row: 22, col: 37 },
            offsets,
            EVENT_CYCLE_COMPLETE,
            15,
        ));
        assert_eq!(
            out.claws()[0].claw_flags & (CLAW_OFF_CENTRE | CLAW_NEEDS_REVIEW),
            0
        );
    }

    #[test]
    fn a_snap_between_two_tubes_is_ambiguous() {
        let mut core = SnapCore::new(RobotModel::paper_default(), sheet(), 3.0);
        let (out, reviews) = core.process(&estimates(
            TubeId { row: 22, col: 37 },
            [[0.0, 12.0], [0.0; 2], [0.0; 2], [0.0; 2]],
            EVENT_CYCLE_COMPLETE,
            15,
        ));
        assert_ne!(out.claws()[0].claw_flags & CLAW_AMBIGUOUS, 0);
        assert!(reviews.iter().any(|r| r.claw == 1));
    }
}
