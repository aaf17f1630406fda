//! `sgloc-score`: a sink for pipelines with a simulated source. It compares every output with
//! the simulator's `GroundTruth`, logs the errors as time series, and writes
//! `recordings/<run>/summary.json` (the contract in docs/design.md) and, as text, `summary.txt`
//! (what `sgloc run` prints at its end). It is the only stage that
//! reads the truth, and nothing reads what it writes during the run.
//!
//! Claw estimates are scored where each crawl cycle completes (the truth's first settled frame
//! of a cycle), as the paper does: 4 claws x 40 positions on the default session. If no claw
//! was snapped there, on the next settled frame with one or the frame the pipeline checked the
//! cycle on, against the truth of that frame.

pub mod summary;
pub mod table;

pub use summary::{Summary, SUMMARY_FILE, SUMMARY_SCHEMA};

use anyhow::{Context as _, Result};
use serde::{Deserialize, Serialize};
use sgloc_msgs::{
    CameraExtrinsics, ClawEstimates, ClawObservation, CrawlPhase, ExtrinsicsReason, GroundTruth,
    PoseSource, RobotPose, SheetRegistration, SheetState, SnappedClaws, TruthClaw, CLAW_SEEN,
    CLAW_SNAPPED, EVENT_CYCLE_COMPLETE,
};
use sgloc_runtime::stage_api::{
    Context, FieldError, Filter, Input, PipelineConfig, PortSpec, Received, Stage,
};
use sgloc_runtime::FrameJoin;
use std::collections::BTreeMap;

fn default_out() -> String {
    SUMMARY_FILE.into()
}
fn default_estimator() -> String {
    "extrinsics".into()
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScoreParams {
    /// File in the run's directory.
    #[serde(default = "default_out")]
    pub out: String,
    /// The scenario's name for the summary (a label; the truth comes from the topic).
    #[serde(default)]
    pub scenario: String,
    /// The stage whose `method` and `dynamic_update` the summary reports.
    #[serde(default = "default_estimator")]
    pub estimator_stage: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ClawScore {
    pub claw: u32,
    /// [row, col] after snapping and any correction; null when the claw was not seen.
    pub tube: Option<[i32; 2]>,
    pub true_tube: [i32; 2],
    /// Estimate (before snapping) to the true claw axis, mm; null when not seen.
    pub error_mm: Option<f64>,
    /// The estimate itself (before snapping), mm.
    pub estimate_mm: Option<[f64; 2]>,
    pub flags: Vec<String>,
    /// The tube the sheet's witness puts the claw in; null when the sheet did not place it.
    #[serde(default)]
    pub sheet_tube: Option<[i32; 2]>,
    /// The sheet's witness (the same marker through the sheet's extrinsics) to the true claw
    /// axis, mm; null when the sheet did not place it.
    #[serde(default)]
    pub sheet_error_mm: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CycleScore {
    pub cycle: u32,
    pub frame: u64,
    pub claws: Vec<ClawScore>,
    pub body_error_mm: Option<f64>,
    /// The fused body centre, mm (what `RobotPose` said at this frame).
    pub body_mm: Option<[f64; 2]>,
    pub pose_source: String,
    /// The tubes the probe guides face, [row, col] each, and the truth's.
    pub guide_tubes: Option<[[i32; 2]; 2]>,
    pub true_guide_tubes: [[i32; 2]; 2],
    pub guides_right: Option<bool>,
}

#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Stats {
    pub mean: Option<f64>,
    pub max: Option<f64>,
    pub p95: Option<f64>,
}

impl Stats {
    pub fn of(values: &[f64]) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        Self {
            mean: Some(v.iter().sum::<f64>() / v.len() as f64),
            max: v.last().copied(),
            p95: sgloc_runtime::stats::nearest_rank(&v, 0.95),
        }
    }
}

/// Accumulates the scores of a run (saved as the stage's resume state: a restarted score
/// stage goes on from what it had summed up).
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct Scorer {
    pub cycles: Vec<CycleScore>,
    /// Per-frame errors of every seen anchored claw (all frames).
    pub frame_claw_errors_mm: Vec<f64>,
    pub extrinsics_changes: BTreeMap<String, u32>,
    pub camera_position_errors_mm: Vec<f64>,
    /// The sheet stage's camera centre against the truth of its frame, mm (absolute ones).
    #[serde(default)]
    pub sheet_camera_errors_mm: Vec<f64>,
    /// How long each frame took the sheet stage, ms, and how many frames it registered so.
    #[serde(default)]
    pub sheet_frame_ms: Vec<f64>,
    #[serde(default)]
    pub sheet_states: BTreeMap<String, u32>,
    last_cycle_scored: Option<u32>,
    /// What the frame the last cycle was scored on showed; whether a later frame may score it
    /// again.
    #[serde(default)]
    last_cycle_scored_on: ScoredOn,
    pub frames: u64,
}

/// What the frame a cycle was scored on showed.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
enum ScoredOn {
    /// A claw snapped there: final.
    #[default]
    Seen,
    /// The pipeline gave that frame no pose (a stage behind passed over it, or restarting):
    /// the cycle is scored again on the next frame it did give one for.
    Unprocessed,
    /// The pipeline's frame, with every marker hidden in the truth (a hose over them all):
    /// seeing nothing was right there, final.
    Hidden,
    /// The pipeline's frame, a marker in view and no claw snapped (the pipeline missed it):
    /// scored again on a frame with a claw snapped.
    Missed,
}

impl ScoredOn {
    fn of(p: &Parts, truth: &GroundTruth, any_snapped: bool) -> Self {
        if p.pose.is_none() {
            Self::Unprocessed
        } else if any_snapped {
            Self::Seen
        } else if truth.markers().iter().all(|m| m.visible == 0) {
            Self::Hidden
        } else {
            Self::Missed
        }
    }

    /// Whether a frame that showed `any_snapped` and has a pose or not scores the cycle again.
    fn rescored_by(self, any_snapped: bool, has_pose: bool) -> bool {
        match self {
            Self::Seen | Self::Hidden => false,
            Self::Unprocessed => has_pose,
            Self::Missed => any_snapped,
        }
    }
}

/// From a claw's estimate (before snapping) to its true axis, mm.
fn claw_error_mm(o: &ClawObservation, t: &TruthClaw) -> f64 {
    (o.position_mm[0] - t.x_mm).hypot(o.position_mm[1] - t.y_mm)
}

/// The sheet's witness of a claw against the truth, when it placed the claw.
fn sheet_claw_error_mm(o: &ClawObservation, t: &TruthClaw) -> Option<f64> {
    (o.claw_flags & sgloc_msgs::CLAW_SHEET_PLACED != 0)
        .then(|| (o.sheet_position_mm[0] - t.x_mm).hypot(o.sheet_position_mm[1] - t.y_mm))
}

/// A frame's parts.
#[derive(Default)]
pub struct Parts {
    pub truth: Option<GroundTruth>,
    pub estimates: Option<ClawEstimates>,
    pub snapped: Option<SnappedClaws>,
    pub pose: Option<RobotPose>,
}

impl Parts {
    pub fn complete(&self) -> bool {
        self.truth.is_some()
            && self.estimates.is_some()
            && self.snapped.is_some()
            && self.pose.is_some()
    }
}

/// Per-frame errors for the time series: (claw, error mm) and the body error.
pub struct FrameErrors {
    pub claws: Vec<(u32, f64)>,
    pub body_mm: Option<f64>,
    pub scored_cycle: Option<u32>,
}

impl Scorer {
    pub fn frame(&mut self, sequence: u64, p: &Parts) -> FrameErrors {
        self.frames += 1;
        let mut errors = FrameErrors {
            claws: Vec::new(),
            body_mm: None,
            scored_cycle: None,
        };
        let Some(truth) = &p.truth else { return errors };
        let truth_claw = |claw: u32| truth.claws().iter().find(|c| c.claw == claw).copied();
        if let Some(est) = &p.estimates {
            for o in est.claws().iter().filter(|o| o.claw_flags & CLAW_SEEN != 0) {
                if let Some(t) = truth_claw(o.claw).filter(|t| t.anchored == 1) {
                    let e = claw_error_mm(o, &t);
                    errors.claws.push((o.claw, e));
                    self.frame_claw_errors_mm.push(e);
                }
            }
        }
        let pose_valid = p
            .pose
            .as_ref()
            .filter(|q| q.pose_source != PoseSource::None as u32);
        if let Some(q) = pose_valid {
            errors.body_mm =
                Some((q.body_x_mm - truth.body_x_mm).hypot(q.body_y_mm - truth.body_y_mm));
        }
        // Where the cycle completes: the cycle's first settled frame, or, if no claw was
        // snapped on it (the view covered, a stage restarting or behind and skipping it), the
        // next settled frame that has one, or the frame the pipeline checked the cycle on (its
        // `EVENT_CYCLE_COMPLETE`; the body may be moving on by then, its claws still in their
        // tubes), scored against the truth of that frame.
        let settled = truth.phase == CrawlPhase::Settled as u32 && truth.cycle > 0;
        let any_snapped = p
            .snapped
            .as_ref()
            .is_some_and(|s| s.claws().iter().any(|c| c.claw_flags & CLAW_SNAPPED != 0));
        // The last cycle scored, if the frame it was scored on did not settle it (see
        // `ScoredOn`) and this one does.
        let open_last = |cycle: u32| {
            self.cycles.last().is_some_and(|c| c.cycle == cycle)
                && self
                    .last_cycle_scored_on
                    .rescored_by(any_snapped, p.pose.is_some())
        };
        let checked = p
            .snapped
            .as_ref()
            .filter(|s| s.events & EVENT_CYCLE_COMPLETE != 0)
            .map(|s| s.cycle);
        let rescore = [settled.then_some(truth.cycle), checked]
            .into_iter()
            .flatten()
            .find(|c| open_last(*c));
        if rescore.is_some() {
            self.cycles.pop();
        }
        let scored = if settled && self.last_cycle_scored != Some(truth.cycle) {
            Some(truth.cycle)
        } else {
            rescore
        };
        if let Some(cycle) = scored {
            self.last_cycle_scored = Some(cycle);
            self.last_cycle_scored_on = ScoredOn::of(p, truth, any_snapped);
            errors.scored_cycle = Some(cycle);
            let mut claws = Vec::new();
            for t in truth.claws() {
                // A claw in the air on a frame scored late is not placed there.
                let est = p
                    .estimates
                    .as_ref()
                    .and_then(|e| {
                        e.claws()
                            .iter()
                            .find(|o| o.claw == t.claw && o.claw_flags & CLAW_SEEN != 0)
                            .copied()
                    })
                    .filter(|_| t.anchored == 1);
                let snap = p
                    .snapped
                    .as_ref()
                    .and_then(|s| {
                        s.claws()
                            .iter()
                            .find(|c| c.claw == t.claw && c.claw_flags & CLAW_SNAPPED != 0)
                            .copied()
                    })
                    .filter(|_| t.anchored == 1);
                claws.push(ClawScore {
                    claw: t.claw,
                    tube: snap.map(|s| [s.tube_row, s.tube_col]),
                    true_tube: [t.tube_row, t.tube_col],
                    error_mm: est.map(|o| claw_error_mm(&o, t)),
                    estimate_mm: est.map(|o| o.position_mm),
                    flags: snap
                        .map(|s| sgloc_domain::positions::review_flag_names(s.claw_flags))
                        .unwrap_or_default(),
                    sheet_tube: snap
                        .filter(|s| s.claw_flags & sgloc_msgs::CLAW_SHEET_PLACED != 0)
                        .map(|s| [s.sheet_tube_row, s.sheet_tube_col]),
                    sheet_error_mm: est.and_then(|o| sheet_claw_error_mm(&o, t)),
                });
            }
            let guides_right = pose_valid.filter(|q| q.guides_valid == 1).map(|q| {
                let mut got: Vec<[i32; 2]> =
                    q.guides.iter().map(|g| [g.tube_row, g.tube_col]).collect();
                let mut want = truth.guide_tubes.to_vec();
                got.sort();
                want.sort();
                got == want
            });
            self.cycles.push(CycleScore {
                cycle,
                frame: sequence,
                claws,
                body_error_mm: errors.body_mm,
                body_mm: pose_valid.map(|q| [q.body_x_mm, q.body_y_mm]),
                guide_tubes: pose_valid
                    .filter(|q| q.guides_valid == 1)
                    .map(|q| q.guides.map(|g| [g.tube_row, g.tube_col])),
                true_guide_tubes: truth.guide_tubes,
                pose_source: p
                    .pose
                    .as_ref()
                    .and_then(|q| PoseSource::from_u32(q.pose_source))
                    .map_or("missing", PoseSource::name)
                    .to_owned(),
                guides_right,
            });
        }
        errors
    }

    pub fn extrinsics(&mut self, e: &CameraExtrinsics, truth: Option<&GroundTruth>) -> Option<f64> {
        let name = ExtrinsicsReason::from_u32(e.reason).map_or("unknown", ExtrinsicsReason::name);
        *self.extrinsics_changes.entry(name.to_owned()).or_default() += 1;
        let (truth, true) = (truth?, e.version > 0) else {
            return None;
        };
        // The true camera centre: −Rᵀ t of the truth's rvec / tvec.
        let r = nalgebra::Rotation3::from_scaled_axis(nalgebra::Vector3::from(truth.camera_rvec));
        let centre = -(r.inverse() * nalgebra::Vector3::from(truth.camera_tvec_mm));
        let err = (nalgebra::Vector3::from(e.camera_position_mm) - centre).norm();
        self.camera_position_errors_mm.push(err);
        Some(err)
    }

    /// An absolute sheet registration against the truth of its frame: the camera centre's
    /// error, mm.
    pub fn sheet(&mut self, r: &SheetRegistration, truth: Option<&GroundTruth>) -> Option<f64> {
        if !sgloc_msgs::Message::is_end_of_stream(r) {
            self.sheet_frame_ms.push(r.duration_ns as f64 / 1e6);
            *self
                .sheet_states
                .entry(
                    SheetState::from_u32(r.state)
                        .map_or("unknown", SheetState::name)
                        .to_owned(),
                )
                .or_default() += 1;
        }
        if SheetState::from_u32(r.state) != Some(SheetState::Absolute) {
            return None;
        }
        let truth = truth.filter(|t| t.sequence == r.sequence)?;
        let rotation =
            nalgebra::Rotation3::from_scaled_axis(nalgebra::Vector3::from(truth.camera_rvec));
        let centre = -(rotation.inverse() * nalgebra::Vector3::from(truth.camera_tvec_mm));
        let err = (nalgebra::Vector3::from(r.camera_position_mm) - centre).norm();
        self.sheet_camera_errors_mm.push(err);
        Some(err)
    }

    pub fn summary(
        &self,
        run_id: &str,
        scenario: &str,
        method: &str,
        dynamic_update: Option<bool>,
    ) -> Summary {
        let all: Vec<&ClawScore> = self.cycles.iter().flat_map(|c| &c.claws).collect();
        let estimated: Vec<&&ClawScore> = all.iter().filter(|c| c.error_mm.is_some()).collect();
        let errors: Vec<f64> = estimated.iter().filter_map(|c| c.error_mm).collect();
        let has = |c: &ClawScore, f: &str| c.flags.iter().any(|x| x == f);
        let snapped: Vec<&&ClawScore> = all.iter().filter(|c| c.tube.is_some()).collect();
        let in_true = snapped
            .iter()
            .filter(|c| c.tube == Some(c.true_tube))
            .count();
        let wrong_unflagged = snapped
            .iter()
            .filter(|c| c.tube != Some(c.true_tube) && !has(c, "needs_review"))
            .count();
        let body: Vec<f64> = self.cycles.iter().filter_map(|c| c.body_error_mm).collect();
        let guide_cycles = self
            .cycles
            .iter()
            .filter(|c| c.guides_right.is_some())
            .count();
        let guides_right = self
            .cycles
            .iter()
            .filter(|c| c.guides_right == Some(true))
            .count();
        let body_stats = Stats::of(&body);
        let flagged = |f: &str| tally(snapped.iter().filter(|c| has(c, f)).count());
        Summary {
            schema: SUMMARY_SCHEMA.to_owned(),
            run_id: run_id.to_owned(),
            scenario: scenario.to_owned(),
            method: method.to_owned(),
            dynamic_update,
            frames: self.frames,
            claws: summary::ClawCounts {
                positions: tally(self.cycles.len()),
                estimates: tally(estimated.len()),
                snapped: tally(snapped.len()),
                missing: tally(all.len() - estimated.len()),
                in_true_tube: tally(in_true),
                corrected: flagged("corrected"),
                needs_review: flagged("needs_review"),
                ambiguous: flagged("ambiguous"),
                wrong_unflagged: tally(wrong_unflagged),
            },
            claw_error_mm: Stats::of(&errors),
            claw_error_all_frames_mm: Stats::of(&self.frame_claw_errors_mm),
            probe_guides: summary::GuideCounts {
                cycles: tally(guide_cycles),
                right_tubes: tally(guides_right),
            },
            body_error_mm: summary::BodyError {
                mean: body_stats.mean,
                max: body_stats.max,
            },
            extrinsics: summary::ExtrinsicsSummary {
                changes: self.extrinsics_changes.clone(),
                camera_position_error_mm: Stats::of(&self.camera_position_errors_mm),
            },
            sheet: self.sheet_summary(&snapped),
            cycles: self.cycles.clone(),
        }
    }
}

impl Scorer {
    /// The second witness: how many claws the sheet placed, agreed or disagreed on (and which
    /// was right), and the cycles it verified; its camera against the truth.
    fn sheet_summary(&self, snapped: &[&&ClawScore]) -> summary::SheetSummary {
        let placed: Vec<&&&ClawScore> = snapped.iter().filter(|c| c.sheet_tube.is_some()).collect();
        let disagree: Vec<&&&ClawScore> = placed
            .iter()
            .copied()
            .filter(|c| c.sheet_tube != c.tube)
            .collect();
        let cycle_state = |c: &CycleScore| {
            let placed: Vec<&ClawScore> = c.claws.iter().filter(|k| k.tube.is_some()).collect();
            if placed
                .iter()
                .any(|k| k.sheet_tube.is_some_and(|t| Some(t) != k.tube))
            {
                "disagree"
            } else if !placed.is_empty() && placed.iter().all(|k| k.sheet_tube == k.tube) {
                "sheet"
            } else {
                "unverified"
            }
        };
        let count = |state: &str| {
            self.cycles
                .iter()
                .filter(|c| cycle_state(c) == state)
                .count() as u64
        };
        // Side by side on the claws both witnesses placed: the marker chain's error and the
        // sheet's (the same marker through the sheet's extrinsics).
        let both: Vec<(f64, f64)> = snapped
            .iter()
            .filter_map(|c| Some((c.error_mm?, c.sheet_error_mm?)))
            .collect();
        let quantiles = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            let q = |p: f64| sgloc_runtime::stats::nearest_rank(&v, p);
            summary::Quantiles {
                p50: q(0.5),
                p99: q(0.99),
                max: v.last().copied(),
            }
        };
        let frame_ms = {
            let mut v = self.sheet_frame_ms.clone();
            v.sort_by(f64::total_cmp);
            summary::FrameTimes {
                p50: sgloc_runtime::stats::nearest_rank(&v, 0.5),
                p95: sgloc_runtime::stats::nearest_rank(&v, 0.95),
                max: v.last().copied(),
            }
        };
        summary::SheetSummary {
            claws_both_placed: tally(both.len()),
            claw_error_mm: quantiles(both.iter().map(|b| b.1).collect()),
            marker_claw_error_mm: quantiles(both.iter().map(|b| b.0).collect()),
            claws_placed: tally(placed.len()),
            claws_agree: tally(placed.len() - disagree.len()),
            claws_disagree: tally(disagree.len()),
            disagree_sheet_right: tally(
                disagree
                    .iter()
                    .filter(|c| c.sheet_tube == Some(c.true_tube))
                    .count(),
            ),
            sheet_wrong: tally(
                placed
                    .iter()
                    .filter(|c| c.sheet_tube != Some(c.true_tube))
                    .count(),
            ),
            cycles_verified: count("sheet"),
            cycles_unverified: count("unverified"),
            cycles_disagree: count("disagree"),
            camera_position_error_mm: Stats::of(&self.sheet_camera_errors_mm),
            frames: self.sheet_states.clone(),
            frame_ms,
        }
    }
}

/// A count as the summary writes it.
fn tally(n: usize) -> u64 {
    n as u64
}

pub struct ScoreStage {
    scorer: Scorer,
    join: FrameJoin<Parts>,
    out: std::path::PathBuf,
    scenario: String,
    method: String,
    dynamic_update: Option<bool>,
    last_truth: Option<GroundTruth>,
    /// The last frames' truth, for the sheet's registrations (it runs a few frames behind).
    recent_truth: std::collections::VecDeque<GroundTruth>,
    /// The truth of each cycle the pipeline recorded, beside its `positions.jsonl`.
    truth_positions: sgloc_domain::positions::JsonLines,
    /// How `summary.txt` writes a tube (the plant's numbering of the run's site).
    names: sgloc_geometry::numbering::TubeNames,
}

const TRUTH: Input<GroundTruth> = Input::new("truth");
const ESTIMATES: Input<ClawEstimates> = Input::new("claw_estimates");
const SNAPPED: Input<SnappedClaws> = Input::new("snapped");
const POSE: Input<RobotPose> = Input::new("robot_pose");
const EXTRINSICS: Input<CameraExtrinsics> = Input::new("extrinsics");
const SHEET: Input<SheetRegistration> = Input::new("sheet");

impl Stage for ScoreStage {
    type Params = ScoreParams;
    type Outputs = ();
    const INPUTS: &'static [PortSpec] = &[
        TRUTH.spec(),
        ESTIMATES.spec(),
        SNAPPED.spec(),
        POSE.spec(),
        EXTRINSICS.spec().side(),
        SHEET.spec().side(),
    ];
    const OUTPUTS: &'static [PortSpec] = &[];

    fn validate(p: &ScoreParams, _config: &PipelineConfig) -> Result<(), FieldError> {
        if p.out.is_empty() || p.out.contains('/') {
            return Err(FieldError::new("out", "a file name in the run's directory"));
        }
        Ok(())
    }

    fn new(p: ScoreParams, ctx: &mut Context) -> Result<Self> {
        let (method, dynamic_update) = match ctx.config.stages.get(&p.estimator_stage) {
            Some(s) => (
                s.params
                    .get("method")
                    .and_then(|v| v.as_str())
                    .unwrap_or("unknown")
                    .to_owned(),
                Some(
                    s.params
                        .get("dynamic_update")
                        .and_then(|v| v.as_bool())
                        .unwrap_or(true),
                ),
            ),
            None => ("unknown".to_owned(), None),
        };
        let scorer = match ctx.load_state::<Scorer>()? {
            Some(resumed) => {
                ctx.info(&format!(
                    "restarted: resuming from {} with {} cycles scored over {} frames",
                    ctx.state_path().display(),
                    resumed.cycles.len(),
                    resumed.frames
                ));
                resumed
            }
            None => Scorer::default(),
        };
        let site = sgloc_domain::site::site_of(&ctx.config)?;
        let sheet = site.sheet(&ctx.config)?;
        let names = site.names(&sheet)?;
        Ok(Self {
            names,
            scorer,
            join: FrameJoin::new(64),
            out: ctx.run_dir.join(&p.out),
            scenario: p.scenario,
            method,
            dynamic_update,
            last_truth: None,
            recent_truth: Default::default(),
            truth_positions: sgloc_domain::positions::JsonLines::open(
                &ctx.run_dir,
                sgloc_domain::positions::TRUTH_FILE,
            )
            .with_context(|| {
                format!(
                    "cannot open {} in {}",
                    sgloc_domain::positions::TRUTH_FILE,
                    ctx.run_dir.display()
                )
            })?,
        })
    }

    fn on_end(&mut self, ctx: &mut Context, _: &()) -> Result<()> {
        for joined in self.join.drain(Parts::complete) {
            self.score(ctx, joined.sequence, &joined.parts)?;
        }
        self.write(ctx)?;
        ctx.info(&format!("summary: {}", self.out.display()));
        Ok(())
    }
}

sgloc_runtime::inputs! {
    pub enum ScoreInput<'a> {
        Truth(TRUTH: &'a GroundTruth),
        Estimates(ESTIMATES: &'a ClawEstimates),
        Snapped(SNAPPED: &'a SnappedClaws),
        Pose(POSE: &'a RobotPose),
        Extrinsics(EXTRINSICS: &'a CameraExtrinsics),
        Sheet(SHEET: &'a SheetRegistration),
    }
}

impl Filter for ScoreStage {
    type Input<'a> = ScoreInput<'a>;

    fn on_input<'s>(
        &mut self,
        ctx: &mut Context,
        _: &(),
        input: ScoreInput<'s>,
        sample: &Received<'s>,
    ) -> Result<()> {
        let seq = sample.sequence;
        match input {
            ScoreInput::Extrinsics(e) => {
                if let Some(err) = self.scorer.extrinsics(e, self.last_truth.as_ref()) {
                    ctx.rec.log(
                        "score/camera_position_error_mm",
                        &rerun::Scalars::single(err),
                    )?;
                }
                return Ok(());
            }
            ScoreInput::Sheet(r) => {
                let truth = self
                    .recent_truth
                    .iter()
                    .rev()
                    .find(|t| t.sequence == r.sequence)
                    .copied();
                if let Some(err) = self.scorer.sheet(r, truth.as_ref()) {
                    ctx.set_frame_time(r.sequence, r.capture_time_ns);
                    ctx.rec.log(
                        "score/sheet_camera_position_error_mm",
                        &rerun::Scalars::single(err),
                    )?;
                }
                return Ok(());
            }
            ScoreInput::Truth(t) => {
                self.recent_truth.push_back(*t);
                while self.recent_truth.len() > 64 {
                    self.recent_truth.pop_front();
                }
                self.last_truth = Some(*t);
                if let Some(p) = self.join.entry(seq) {
                    p.truth = Some(*t);
                }
            }
            ScoreInput::Estimates(m) => {
                if let Some(p) = self.join.entry(seq) {
                    p.estimates = Some(*m);
                }
            }
            ScoreInput::Snapped(m) => {
                if let Some(p) = self.join.entry(seq) {
                    p.snapped = Some(*m);
                }
            }
            ScoreInput::Pose(m) => {
                if let Some(p) = self.join.entry(seq) {
                    p.pose = Some(*m);
                }
            }
        }
        for joined in self.join.take_ready(Parts::complete) {
            self.score(ctx, joined.sequence, &joined.parts)?;
        }
        Ok(())
    }
}

impl ScoreStage {
    fn score(&mut self, ctx: &mut Context, sequence: u64, parts: &Parts) -> Result<()> {
        if let Some(t) = &parts.truth {
            ctx.set_frame_time(sequence, t.capture_time_ns);
        }
        let errors = self.scorer.frame(sequence, parts);
        if let (Some(t), Some(snapped)) = (&parts.truth, &parts.snapped) {
            if snapped.events & EVENT_CYCLE_COMPLETE != 0 {
                let line = true_position(snapped.cycle, t);
                if let Err(e) = self.truth_positions.append(&line) {
                    ctx.error(&format!(
                        "frame {sequence}: cannot write {}: {e}",
                        self.truth_positions.path().display()
                    ));
                }
            }
        }
        for (claw, e) in &errors.claws {
            ctx.rec.log(
                format!("score/claw{claw}/error_mm"),
                &rerun::Scalars::single(*e),
            )?;
        }
        if let Some(b) = errors.body_mm {
            ctx.rec
                .log("score/body_error_mm", &rerun::Scalars::single(b))?;
        }
        if let Some(cycle) = errors.scored_cycle {
            let c = self.scorer.cycles.last().expect("just scored");
            let text: Vec<String> = c
                .claws
                .iter()
                .map(|s| match (s.tube, s.error_mm) {
                    (Some(t), Some(e)) => format!(
                        "{}:{}{} {e:.2}mm",
                        s.claw,
                        self.names.label(sgloc_geometry::TubeId {
                            row: t[0],
                            col: t[1]
                        }),
                        if t == s.true_tube { "" } else { "(WRONG)" }
                    ),
                    _ => format!("{}:unseen", s.claw),
                })
                .collect();
            ctx.info(&format!("cycle {cycle}: {}", text.join("  ")));
            let wrong = c
                .claws
                .iter()
                .filter(|s| s.tube.is_some_and(|t| t != s.true_tube))
                .count();
            ctx.rec
                .log("score/wrong_tubes", &rerun::Scalars::single(wrong as f64))?;
            // A run cut short still leaves its summary so far, and a restarted stage its sums.
            self.write(ctx)?;
            ctx.save_state(&self.scorer)?;
        }
        Ok(())
    }

    fn write(&self, ctx: &Context) -> Result<()> {
        let summary = self.scorer.summary(
            &ctx.run_id,
            &self.scenario,
            &self.method,
            self.dynamic_update,
        );
        let text = self.out.with_extension("txt");
        for (path, bytes) in [
            (&self.out, serde_json::to_vec_pretty(&summary)?),
            (
                &text,
                table::cycle_table(&summary, &self.names).into_bytes(),
            ),
        ] {
            sgloc_runtime::write_atomic(path, &bytes)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        Ok(())
    }
}

/// Where the robot really was at the frame on which the pipeline recorded cycle `cycle`.
pub fn true_position(cycle: u32, t: &GroundTruth) -> sgloc_domain::positions::TruePosition {
    use sgloc_domain::positions::{Body, TrueClaw, TruePosition};
    TruePosition {
        cycle,
        sequence: t.sequence,
        time_ns: t.capture_time_ns,
        claws: t
            .claws()
            .iter()
            .map(|c| TrueClaw {
                claw: c.claw,
                tube: (c.anchored != 0).then_some([c.tube_row, c.tube_col]),
            })
            .collect(),
        body: Body {
            x_mm: t.body_x_mm,
            y_mm: t.body_y_mm,
            heading_rad: t.body_heading_rad,
        },
        guide_tubes: t.guide_tubes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sgloc_msgs::{
        ClawObservation, SnappedClaw, TruthClaw, TruthMarker, CLAW_ANCHORED, CLAW_NEEDS_REVIEW,
    };

    fn parts(cycle: u32, phase: CrawlPhase, est_x: f64, tube_col: i32, flags: u32) -> Parts {
        let mut truth = GroundTruth {
            cycle,
            phase: phase as u32,
            claw_count: 1,
            ..Default::default()
        };
        truth.claws[0] = TruthClaw {
            claw: 1,
            anchored: 1,
            tube_row: 5,
            tube_col: 9,
            x_mm: 100.0,
            y_mm: 50.0,
            ..Default::default()
        };
        let mut est = ClawEstimates {
            claw_count: 1,
            ..Default::default()
        };
        est.claws[0] = ClawObservation {
            claw: 1,
            claw_flags: CLAW_SEEN | CLAW_ANCHORED,
            position_mm: [est_x, 50.0],
            ..Default::default()
        };
        let mut snapped = SnappedClaws {
            claw_count: 1,
            ..Default::default()
        };
        snapped.claws[0] = SnappedClaw {
            claw: 1,
            claw_flags: CLAW_SNAPPED | flags,
            tube_row: 5,
            tube_col,
            ..Default::default()
        };
        truth.markers[0] = TruthMarker {
            marker_id: 1,
            visible: 1,
            visible_fraction: 1.0,
            ..Default::default()
        };
        Parts {
            truth: Some(truth),
            estimates: Some(est),
            snapped: Some(snapped),
            pose: Some(RobotPose::default()),
        }
    }

    #[test]
    fn claws_are_scored_once_per_cycle_and_wrong_tubes_count_unless_flagged() {
        let mut s = Scorer::default();
        s.frame(0, &parts(1, CrawlPhase::BodyMove, 103.0, 9, 0));
        s.frame(1, &parts(1, CrawlPhase::Settled, 102.0, 9, 0));
        s.frame(2, &parts(1, CrawlPhase::Settled, 101.0, 9, 0)); // same cycle: not again
        s.frame(3, &parts(2, CrawlPhase::Settled, 104.0, 10, 0)); // wrong, unflagged
        s.frame(
            4,
            &parts(3, CrawlPhase::Settled, 100.5, 11, CLAW_NEEDS_REVIEW),
        ); // wrong, flagged
        let j = s.summary("r", "t", "plane", Some(true));
        assert_eq!(j.claws.estimates, 3);
        assert_eq!(j.claws.in_true_tube, 1);
        assert_eq!(j.claws.wrong_unflagged, 1);
        assert_eq!(j.claws.needs_review, 1);
        assert_eq!(j.claw_error_mm.max, Some(4.0));
        assert!((j.claw_error_mm.mean.unwrap() - 6.5 / 3.0).abs() < 1e-12);
        assert_eq!(j.cycles.len(), 3);
        assert_eq!(j.cycles[0].claws[0].tube, Some([5, 9]));
        assert_eq!(Stats::of(&[1.0, 2.0, 3.0, 4.0]).p95, Some(4.0));
    }

    /// Cycle 1's settled frame with its claw seen but not snapped.
    fn unseen_settled() -> Parts {
        let mut unseen = parts(1, CrawlPhase::Settled, 102.0, 9, 0);
        unseen.snapped.as_mut().unwrap().claws[0].claw_flags = 0;
        unseen
    }

    #[test]
    fn a_cycle_unseen_on_its_first_standing_frame_is_scored_on_the_next_seen_one() {
        let mut s = Scorer::default();
        s.frame(0, &unseen_settled());
        assert_eq!(s.cycles.len(), 1);
        assert!(s.cycles[0].claws[0].tube.is_none());
        s.frame(1, &parts(1, CrawlPhase::Settled, 101.0, 9, 0));
        s.frame(2, &parts(1, CrawlPhase::Settled, 103.0, 10, 0)); // scored already: not again
        assert_eq!(s.cycles.len(), 1);
        assert_eq!(
            (s.cycles[0].frame, s.cycles[0].claws[0].tube),
            (1, Some([5, 9]))
        );
    }

    /// A cycle whose only settled frame showed no claw (skipped by a stage behind) is scored
    /// on the frame the pipeline checked it, the body moving on, against the truth there; the
    /// next cycle is scored on its own settled frame. A claw in the air then is not placed.
    #[test]
    fn a_cycle_checked_after_its_settled_frame_is_scored_where_it_was_checked() {
        let mut s = Scorer::default();
        s.frame(0, &unseen_settled());
        let mut moving_on = parts(2, CrawlPhase::BodyMove, 100.2, 9, 0);
        moving_on.snapped.as_mut().unwrap().events = EVENT_CYCLE_COMPLETE;
        moving_on.snapped.as_mut().unwrap().cycle = 1;
        s.frame(1, &moving_on);
        s.frame(2, &moving_on); // checked already: not again
        assert_eq!(s.cycles.len(), 1);
        assert_eq!(
            (
                s.cycles[0].cycle,
                s.cycles[0].frame,
                s.cycles[0].claws[0].tube
            ),
            (1, 1, Some([5, 9]))
        );
        assert!((s.cycles[0].claws[0].error_mm.unwrap() - 0.2).abs() < 1e-9);
        s.frame(3, &parts(2, CrawlPhase::Settled, 101.0, 9, 0));
        assert_eq!(
            s.cycles
                .iter()
                .map(|c| (c.cycle, c.frame))
                .collect::<Vec<_>>(),
            [(1, 1), (2, 3)]
        );

        let mut s = Scorer::default();
        s.frame(0, &unseen_settled());
        moving_on.truth.as_mut().unwrap().claws[0].anchored = 0;
        s.frame(1, &moving_on);
        assert_eq!(
            (s.cycles[0].claws[0].tube, s.cycles[0].claws[0].error_mm),
            (None, None)
        );
    }

    /// A cycle whose settled frame showed no marker at all (a hose over every one) saw nothing
    /// rightly: the frame the pipeline checked it on, the hose gone, does not score it again.
    #[test]
    fn a_cycle_every_marker_was_hidden_on_is_not_scored_again_when_they_show() {
        let mut s = Scorer::default();
        let mut covered = unseen_settled();
        covered.truth.as_mut().unwrap().markers[0].visible = 0;
        s.frame(0, &covered);
        let mut moving_on = parts(2, CrawlPhase::BodyMove, 100.2, 9, 0);
        moving_on.snapped.as_mut().unwrap().events = EVENT_CYCLE_COMPLETE;
        moving_on.snapped.as_mut().unwrap().cycle = 1;
        s.frame(1, &moving_on);
        assert_eq!(
            s.cycles
                .iter()
                .map(|c| (c.cycle, c.frame, c.claws[0].tube))
                .collect::<Vec<_>>(),
            [(1, 0, None)]
        );
        // The same frames with the marker in view: missed, so scored where it was checked.
        let mut s = Scorer::default();
        s.frame(0, &unseen_settled());
        s.frame(1, &moving_on);
        assert_eq!(
            s.cycles
                .iter()
                .map(|c| (c.cycle, c.frame, c.claws[0].tube))
                .collect::<Vec<_>>(),
            [(1, 1, Some([5, 9]))]
        );
    }

    /// A covered cycle's settled frame the pipeline passed over (a stage behind: no pose for
    /// it) is scored again on the next frame it processed, still covered: nothing snapped and
    /// the kinematics' pose, not "missing"; the hose gone on the checked frame changes nothing.
    #[test]
    fn a_covered_cycle_on_a_frame_the_pipeline_passed_over_is_scored_on_the_next_it_processed() {
        let mut s = Scorer::default();
        let mut covered = unseen_settled();
        covered.truth.as_mut().unwrap().markers[0].visible = 0;
        let passed_over = Parts {
            truth: covered.truth,
            ..Default::default()
        };
        s.frame(0, &passed_over);
        assert_eq!(
            (s.cycles.len(), s.cycles[0].pose_source.as_str()),
            (1, "missing")
        );
        covered.pose.as_mut().unwrap().pose_source = PoseSource::KinematicsOnly as u32;
        s.frame(1, &covered);
        let mut moving_on = parts(2, CrawlPhase::BodyMove, 100.2, 9, 0);
        moving_on.snapped.as_mut().unwrap().events = EVENT_CYCLE_COMPLETE;
        moving_on.snapped.as_mut().unwrap().cycle = 1;
        s.frame(2, &moving_on);
        let scored: Vec<_> = s
            .cycles
            .iter()
            .map(|c| (c.cycle, c.frame, c.claws[0].tube, c.pose_source.as_str()))
            .collect();
        assert_eq!(scored, [(1, 1, None, "kinematics_only")]);
    }
}
