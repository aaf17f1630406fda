//! The inspection record, `<run>/positions.jsonl`: one line per completed crawl cycle, what
//! the plant keeps and the eddy-current team reads (a contract: its fields are in docs/design.md).
//!
//! The fuse stage writes it, on a plant pipeline as on a simulated one. On a simulated source
//! the score stage writes the truth of the same cycles beside it, in
//! `<run>/positions.truth.jsonl`, so the plant's record never holds simulator fields.
//!
//! Each line is written whole with one `write` on a file opened for appending, so a stage
//! killed mid-session loses no line it wrote, and a restarted one appends after them.

use serde::{Deserialize, Serialize};
use sgloc_geometry::numbering::TubeNames;
use sgloc_geometry::{TubeId, TubeSheet};
use sgloc_msgs::{
    PoseSource, RobotPose, SnappedClaws, Verdict, CLAW_AMBIGUOUS, CLAW_ANCHORED, CLAW_CORRECTED,
    CLAW_FROM_KINEMATICS, CLAW_FROM_VISION, CLAW_MARKER_OFFSET, CLAW_NEEDS_REVIEW, CLAW_OFF_CENTRE,
    CLAW_OFF_TUBE, CLAW_SHEET_PLACED, CLAW_SNAPPED,
};
use std::io::Write;
use std::path::{Path, PathBuf};

pub const POSITIONS_FILE: &str = "positions.jsonl";
pub const TRUTH_FILE: &str = "positions.truth.jsonl";
/// Every line of `positions.jsonl` says its form; a reader refuses any other.
pub const POSITIONS_SCHEMA: &str = "sgloc/positions/v2";

/// A tube as `[row, col]`.
pub type Tube = [i32; 2];

/// Where a claw's tube comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClawSource {
    /// Its marker, estimated and snapped at this cycle.
    Vision,
    /// The legs' kinematics from a tube seen before (its marker not seen at this cycle).
    Kinematics,
    /// Not known: not seen and not placed.
    None,
}

/// What a person must look at in a claw's tube.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Review {
    /// The four-claw check moved the claw to the tube the pattern puts it in.
    Corrected,
    /// The claw's tube is in doubt (corrected, in a disagreement, or the sheet sees it elsewhere).
    NeedsReview,
    /// Claws disagreed with no majority of three: none corrected.
    Ambiguous,
    /// The estimate is nearer no usable tube than half a pitch.
    OffTube,
    /// The estimate is in its tube but further off its centre than the snapping trusts.
    OffCentre,
    /// No frame showed the cycle: the tube is not known.
    NoCheck,
    /// Its marker was found off its claw (knocked on its mount): the claw is estimated through
    /// that offset, learned where it stood in a known tube; check the marker's mount.
    MarkerOffset,
}

impl Review {
    pub const ALL: [Review; 7] = [
        Review::Corrected,
        Review::NeedsReview,
        Review::Ambiguous,
        Review::OffTube,
        Review::OffCentre,
        Review::NoCheck,
        Review::MarkerOffset,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Review::Corrected => "corrected",
            Review::NeedsReview => "needs_review",
            Review::Ambiguous => "ambiguous",
            Review::OffTube => "off_tube",
            Review::OffCentre => "off_centre",
            Review::NoCheck => "no_check",
            Review::MarkerOffset => "marker_offset",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClawPosition {
    pub claw: u32,
    /// The tube the claw stands in; `null` when it is not known (not seen and not placed).
    pub tube: Option<Tube>,
    pub source: ClawSource,
    /// What a person must look at; empty when nothing.
    pub review: Vec<Review>,
    /// Whether the controller has the claw anchored; `null` when its state did not cover the
    /// frame.
    pub anchored: Option<bool>,
    /// The tube the sheet's witness puts the claw in (its marker through the sheet stage's
    /// extrinsics); `null` when the sheet did not place it.
    pub sheet_tube: Option<Tube>,
    /// `tube` and `sheet_tube` as the plant writes them (`[site] numbering`); `null` with them.
    pub label: Option<String>,
    pub sheet_label: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Body {
    pub x_mm: f64,
    pub y_mm: f64,
    pub heading_rad: f64,
}

/// One line of `positions.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Position {
    /// [`POSITIONS_SCHEMA`].
    pub schema: String,
    pub cycle: u32,
    /// The capture frame at which the cycle completed, and its exposure time (ns since the
    /// Unix epoch, the run's clock).
    pub sequence: u64,
    pub time_ns: u64,
    pub claws: Vec<ClawPosition>,
    /// Whether the controller's joint state covered the frame (false on a cycle no frame
    /// showed).
    pub kinematics: bool,
    /// `null` when there is no pose (`pose_source` `none`).
    pub body: Option<Body>,
    /// The tubes the two probe guides face; `null` when they are not known.
    pub guide_tubes: Option<[Tube; 2]>,
    /// `vision`, `vision+kinematics`, `kinematics_only` or `none`.
    pub pose_source: String,
    /// The four-claw check at this cycle: `consistent`, `corrected`, `ambiguous`, `too_few`,
    /// or `not_checked` (no frame showed the cycle).
    pub check: String,
    /// Whether the arm and both guides stay inside the tube field (false when not known).
    pub arm_inside_field: bool,
    /// The second witness: `sheet` when the sheet puts every claw placed in the tube the
    /// markers do, `disagree` when it puts one elsewhere (`disagreeing` names them; each is
    /// `needs_review`), `unverified` when it could not say for every claw (no absolute
    /// registration, a claw placed from the kinematics).
    pub verified: String,
    pub disagreeing: Vec<u32>,
    /// `guide_tubes` as the plant writes them, and what each is (`in_service`, `plugged`,
    /// `sleeved`, `tie_rod`, `unusable`; a guide facing a plugged or sleeved tube is said so).
    pub guide_labels: Option<[String; 2]>,
    pub guide_status: Option<[String; 2]>,
}

/// The snapping's and the four-claw check's flags of `flags` by name (`summary.json` names
/// them so).
pub fn review_flag_names(flags: u32) -> Vec<String> {
    reviews(flags).iter().map(|r| r.name().to_owned()).collect()
}

/// The snapping's and the four-claw check's flags of `flags`.
pub fn reviews(flags: u32) -> Vec<Review> {
    [
        (CLAW_CORRECTED, Review::Corrected),
        (CLAW_NEEDS_REVIEW, Review::NeedsReview),
        (CLAW_AMBIGUOUS, Review::Ambiguous),
        (CLAW_OFF_TUBE, Review::OffTube),
        (CLAW_OFF_CENTRE, Review::OffCentre),
        (CLAW_MARKER_OFFSET, Review::MarkerOffset),
    ]
    .into_iter()
    .filter(|(bit, _)| flags & bit != 0)
    .map(|(_, review)| review)
    .collect()
}

pub fn check_name(verdict: u32) -> &'static str {
    match Verdict::from_u32(verdict) {
        Some(Verdict::Consistent) => "consistent",
        Some(Verdict::Corrected) => "corrected",
        Some(Verdict::Ambiguous) => "ambiguous",
        Some(Verdict::TooFew) => "too_few",
        Some(Verdict::NotChecked) | None => "not_checked",
    }
}

impl Position {
    /// The record of the frame at which a cycle completed: its fused pose, and the snapped
    /// claws the pose came from (for their flags and the check's verdict).
    pub fn of(pose: &RobotPose, snapped: &SnappedClaws) -> Self {
        let source = PoseSource::from_u32(pose.pose_source).unwrap_or(PoseSource::None);
        let has_pose = source != PoseSource::None;
        let kinematics = pose.flags & sgloc_msgs::POSE_FLAG_NO_KINEMATICS == 0;
        let claws = pose.claws[..(pose.claw_count as usize).min(pose.claws.len())]
            .iter()
            .map(|c| {
                let s = snapped.claws().iter().find(|s| s.claw == c.claw);
                let snapped_flags = s.map_or(0, |s| s.claw_flags);
                let known = c.claw_flags & CLAW_SNAPPED != 0;
                let source = if !known {
                    ClawSource::None
                } else if c.claw_flags & CLAW_FROM_VISION != 0 {
                    ClawSource::Vision
                } else if c.claw_flags & CLAW_FROM_KINEMATICS != 0 {
                    ClawSource::Kinematics
                } else {
                    ClawSource::None
                };
                ClawPosition {
                    claw: c.claw,
                    tube: known.then_some([c.tube_row, c.tube_col]),
                    source,
                    review: reviews(snapped_flags | c.claw_flags),
                    anchored: kinematics.then_some(c.claw_flags & CLAW_ANCHORED != 0),
                    sheet_tube: s
                        .filter(|s| s.claw_flags & CLAW_SHEET_PLACED != 0)
                        .map(|s| [s.sheet_tube_row, s.sheet_tube_col]),
                    label: None,
                    sheet_label: None,
                }
            })
            .collect::<Vec<_>>();
        let disagreeing: Vec<u32> = claws
            .iter()
            .filter(|c| c.sheet_tube.is_some_and(|t| c.tube.is_some_and(|k| k != t)))
            .map(|c| c.claw)
            .collect();
        let placed: Vec<&ClawPosition> = claws.iter().filter(|c| c.tube.is_some()).collect();
        let verified = if !disagreeing.is_empty() {
            "disagree"
        } else if !placed.is_empty() && placed.iter().all(|c| c.sheet_tube == c.tube) {
            "sheet"
        } else {
            "unverified"
        };
        Self {
            schema: POSITIONS_SCHEMA.to_owned(),
            cycle: pose.cycle,
            sequence: pose.sequence,
            time_ns: pose.capture_time_ns,
            claws,
            kinematics,
            body: has_pose.then_some(Body {
                x_mm: pose.body_x_mm,
                y_mm: pose.body_y_mm,
                heading_rad: pose.body_heading_rad,
            }),
            guide_tubes: (has_pose && pose.guides_valid != 0).then(|| {
                [
                    [pose.guides[0].tube_row, pose.guides[0].tube_col],
                    [pose.guides[1].tube_row, pose.guides[1].tube_col],
                ]
            }),
            pose_source: source.name().to_owned(),
            check: check_name(snapped.verdict).to_owned(),
            arm_inside_field: pose.arm_inside_field != 0,
            verified: verified.to_owned(),
            disagreeing,
            guide_labels: None,
            guide_status: None,
        }
    }

    /// The record with its tubes written as the plant writes them, and what the guides face.
    pub fn named(mut self, names: &TubeNames, sheet: &TubeSheet) -> Self {
        let label = |t: Tube| {
            names.label(TubeId {
                row: t[0],
                col: t[1],
            })
        };
        for c in &mut self.claws {
            c.label = c.tube.map(label);
            c.sheet_label = c.sheet_tube.map(label);
        }
        self.guide_labels = self.guide_tubes.map(|g| g.map(label));
        self.guide_status = self.guide_tubes.map(|g| {
            g.map(|t| {
                sheet
                    .status(TubeId {
                        row: t[0],
                        col: t[1],
                    })
                    .map_or("off_sheet", |s| s.name())
                    .to_owned()
            })
        });
        self
    }

    /// The record of a cycle that completed with no frame showing its claws in the tubes they
    /// left them in (the camera or the controller away until a claw stepped again): it took
    /// place, nothing of it was seen. `pose` is the first frame after it (its sequence and
    /// time, and the claws it knows); every claw `no_check`, check `not_checked`.
    pub fn without_a_check(cycle: u32, pose: &RobotPose) -> Self {
        let claws = pose.claws[..(pose.claw_count as usize).min(pose.claws.len())]
            .iter()
            .map(|c| ClawPosition {
                claw: c.claw,
                tube: None,
                source: ClawSource::None,
                review: vec![Review::NoCheck],
                anchored: None,
                sheet_tube: None,
                label: None,
                sheet_label: None,
            })
            .collect();
        Self {
            schema: POSITIONS_SCHEMA.to_owned(),
            cycle,
            sequence: pose.sequence,
            time_ns: pose.capture_time_ns,
            claws,
            kinematics: false,
            body: None,
            guide_tubes: None,
            pose_source: PoseSource::None.name().to_owned(),
            check: check_name(Verdict::NotChecked as u32).to_owned(),
            arm_inside_field: false,
            verified: "unverified".to_owned(),
            disagreeing: Vec::new(),
            guide_labels: None,
            guide_status: None,
        }
    }
}

impl Position {
    /// Reads a run's `positions.jsonl` (or any file of its lines). A line of another form is
    /// refused naming the file and the line: the first form (no `schema`, each claw's review
    /// and source in one `flags` list) is told as such, a field missing, renamed or of another
    /// type by its path.
    pub fn read(path: &Path) -> anyhow::Result<Vec<Self>> {
        use anyhow::Context as _;
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        text.lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| Self::parse(l).with_context(|| format!("{}:{}", path.display(), i + 1)))
            .collect()
    }

    /// Reads the record in the run directory `run_dir` ([`POSITIONS_FILE`]).
    pub fn read_run(run_dir: &Path) -> anyhow::Result<Vec<Self>> {
        Self::read(&run_dir.join(POSITIONS_FILE))
    }

    /// Parses one line (see [`Position::read`]).
    pub fn parse(line: &str) -> anyhow::Result<Self> {
        sgloc_runtime::contract::parse(
            line,
            POSITIONS_SCHEMA,
            &format!(
                "a record of the first form of positions.jsonl (each claw's review and source in \
                 one `flags` list): this sgloc reads {POSITIONS_SCHEMA} (`review` and `source` \
                 apart). Play the run again, or read it with the sgloc that wrote it"
            ),
        )
    }
}

/// One line of `positions.truth.jsonl`: where the robot really was at that frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruePosition {
    pub cycle: u32,
    pub sequence: u64,
    pub time_ns: u64,
    /// Each claw's true tube (`null` while it is in the air).
    pub claws: Vec<TrueClaw>,
    pub body: Body,
    pub guide_tubes: [Tube; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrueClaw {
    pub claw: u32,
    pub tube: Option<Tube>,
}

/// Appends JSON lines to a run's file, each with one `write`.
pub struct JsonLines {
    path: PathBuf,
    file: std::fs::File,
    line: Vec<u8>,
}

impl JsonLines {
    pub fn open(run_dir: &Path, name: &str) -> std::io::Result<Self> {
        let path = run_dir.join(name);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)?;
        Ok(Self {
            path,
            file,
            line: Vec::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn append<T: Serialize>(&mut self, value: &T) -> std::io::Result<()> {
        self.line.clear();
        serde_json::to_writer(&mut self.line, value)?;
        self.line.push(b'\n');
        self.file.write_all(&self.line)
    }
}

/// Reads a JSON-lines file; an unreadable line names the file and its line number.
pub fn read_lines<T: for<'de> Deserialize<'de>>(path: &Path) -> anyhow::Result<Vec<T>> {
    use anyhow::Context as _;
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{}:{}: not a record", path.display(), i + 1))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use sgloc_msgs::{GuideTube, PoseClaw, SnappedClaw};

    #[test]
    fn a_cycle_no_frame_showed_has_a_line_that_says_so() {
        let mut pose = RobotPose {
            sequence: 41,
            capture_time_ns: 7,
            claw_count: 4,
            ..Default::default()
        };
        for (k, c) in pose.claws.iter_mut().enumerate() {
            c.claw = k as u32 + 1;
        }
        let line = Position::without_a_check(6, &pose);
        assert_eq!((line.cycle, line.sequence, line.time_ns), (6, 41, 7));
        assert_eq!(
            line.claws.iter().map(|c| c.claw).collect::<Vec<_>>(),
            vec![1, 2, 3, 4]
        );
        assert!(line
            .claws
            .iter()
            .all(|c| c.tube.is_none() && c.review == [Review::NoCheck]));
        assert_eq!(
            (
                line.check.as_str(),
                line.pose_source.as_str(),
                line.body,
                line.guide_tubes
            ),
            ("not_checked", "none", None, None)
        );
        let text = serde_json::to_string(&line).unwrap();
        assert_eq!(serde_json::from_str::<Position>(&text).unwrap(), line);
    }

    #[test]
    fn a_cycle_released_again_before_a_frame_has_no_frame() {
        use sgloc_msgs::{GaitEvent, GaitEventKind};
        let e = |kind: GaitEventKind, cycle: u32| GaitEvent {
            kind: kind as u32,
            cycle,
            ..Default::default()
        };
        let events = [
            e(GaitEventKind::CycleComplete, 4),
            e(GaitEventKind::CycleStarted, 5),
            e(GaitEventKind::LegReleased, 5),
            e(GaitEventKind::CycleComplete, 5),
        ];
        assert_eq!(
            crate::controller::cycles_without_a_frame(&events),
            vec![4],
            "cycle 5's claws still stand: this frame checks it"
        );
        assert!(crate::controller::cycles_without_a_frame(&events[..1]).is_empty());
    }

    fn pose() -> RobotPose {
        let mut p = RobotPose {
            sequence: 120,
            capture_time_ns: 1_700_000_000_000_000_000,
            cycle: 3,
            pose_source: PoseSource::VisionAndKinematics as u32,
            guides_valid: 1,
            arm_inside_field: 1,
            claw_count: 4,
            body_x_mm: 12.5,
            body_y_mm: -40.0,
            body_heading_rad: 0.1,
            ..Default::default()
        };
        for claw in 1..=4u32 {
            let from = if claw == 4 {
                CLAW_FROM_KINEMATICS
            } else {
                CLAW_FROM_VISION
            };
            p.claws[claw as usize - 1] = PoseClaw {
                claw,
                claw_flags: CLAW_ANCHORED | CLAW_SNAPPED | from,
                tube_row: 10,
                tube_col: claw as i32,
                ..Default::default()
            };
        }
        p.claws[1].claw_flags |= CLAW_NEEDS_REVIEW;
        p.guides = [
            GuideTube {
                tube_row: 11,
                tube_col: 2,
                ..Default::default()
            },
            GuideTube {
                tube_row: 11,
                tube_col: 4,
                ..Default::default()
            },
        ];
        p
    }

    #[test]
    fn a_cycle_record_holds_each_claws_tube_and_flags_and_the_guides() {
        let mut snapped = SnappedClaws {
            cycle: 3,
            sequence: 120,
            verdict: Verdict::Corrected as u32,
            claw_count: 3,
            ..Default::default()
        };
        for claw in 1..=3u32 {
            snapped.claws[claw as usize - 1] = SnappedClaw {
                claw,
                claw_flags: CLAW_SNAPPED,
                ..Default::default()
            };
        }
        snapped.claws[1].claw_flags |= CLAW_CORRECTED | CLAW_NEEDS_REVIEW;
        let record = Position::of(&pose(), &snapped);
        assert_eq!(record.cycle, 3);
        assert_eq!(record.claws.len(), 4);
        assert_eq!(record.claws[1].tube, Some([10, 2]));
        assert_eq!(
            record.claws[1].review,
            [Review::Corrected, Review::NeedsReview]
        );
        assert_eq!(record.claws[1].source, ClawSource::Vision);
        assert!(record.claws[3].review.is_empty());
        assert_eq!(record.claws[3].source, ClawSource::Kinematics);
        assert_eq!(record.claws[3].anchored, Some(true));
        assert_eq!(record.guide_tubes, Some([[11, 2], [11, 4]]));
        assert_eq!(
            (record.pose_source.as_str(), record.check.as_str()),
            ("vision+kinematics", "corrected")
        );
        let line = serde_json::to_string(&record).unwrap();
        assert!(
            line.contains(r#""tube":[10,2]"#)
                && line.contains(r#""body":{"x_mm":12.5"#)
                && line.contains(r#""source":"vision","review":["corrected","needs_review"]"#)
                && line.starts_with(r#"{"schema":"sgloc/positions/v2""#),
            "{line}"
        );
        assert_eq!(Position::parse(&line).unwrap(), record);
    }

    #[test]
    fn no_pose_means_no_body_no_guides_and_unknown_tubes() {
        let mut p = pose();
        p.pose_source = PoseSource::None as u32;
        for c in &mut p.claws {
            c.claw_flags = 0;
        }
        let record = Position::of(&p, &SnappedClaws::default());
        assert_eq!((record.body, record.guide_tubes), (None, None));
        assert!(record.claws.iter().all(|c| c.tube.is_none()
            && c.review.is_empty()
            && c.source == ClawSource::None
            && c.anchored == Some(false)));
        assert_eq!(record.pose_source, "none");
    }

    #[test]
    fn lines_survive_a_reopen_and_a_bad_line_names_its_place() {
        let dir = std::env::temp_dir().join(format!("sgloc-positions-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let _ = std::fs::remove_file(dir.join(POSITIONS_FILE));
        let record = Position::of(&pose(), &SnappedClaws::default());
        JsonLines::open(&dir, POSITIONS_FILE)
            .unwrap()
            .append(&record)
            .unwrap();
        // A restarted stage appends after what was there.
        JsonLines::open(&dir, POSITIONS_FILE)
            .unwrap()
            .append(&record)
            .unwrap();
        let back = Position::read_run(&dir).unwrap();
        assert_eq!(back, [record.clone(), record.clone()]);
        let path = dir.join(POSITIONS_FILE);
        let refused = |text: &str| {
            std::fs::write(&path, text).unwrap();
            format!("{:#}", Position::read(&path).unwrap_err())
        };
        let good = serde_json::to_string(&record).unwrap();
        // A line without its form, the second line of the file.
        let e = refused(&format!("{good}\n{{\"cycle\": 1}}\n"));
        assert!(
            e.contains("positions.jsonl:2") && e.contains("schema"),
            "{e}"
        );
        // The first form: told as such, not read as a record without reviews.
        let first = r#"{"cycle":1,"sequence":6,"time_ns":0,"claws":[{"claw":1,"tube":[1,2],"flags":["from_vision"]}],"body":null,"guide_tubes":null,"pose_source":"vision","check":"consistent","arm_inside_field":true}"#;
        let e = refused(&format!("{first}\n"));
        assert!(
            e.contains("positions.jsonl:1") && e.contains("first form"),
            "{e}"
        );
        // A renamed field, by its path.
        let e = refused(&format!(
            "{}\n",
            good.replacen("\"review\"", "\"reviews\"", 1)
        ));
        assert!(e.contains("field claws[0]"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
