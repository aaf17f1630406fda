//! `summary.json`, the score stage's record of a simulated run: one type that the stage writes
//! and every reader (the launcher, `sgloc eval`, `sgloc report`, `sgloc clocks`, the tests)
//! reads, so a renamed or missing field is an error where it is read, never a quiet zero.
//! Versioned by `schema`: a change that is not an added `Option` is a new version.

use crate::{CycleScore, Stats};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The contract's name and version, written as `schema`.
pub const SUMMARY_SCHEMA: &str = "sgloc/summary/v1";

/// The summary's file in a run's directory (the score stage's default `out`).
pub const SUMMARY_FILE: &str = "summary.json";

/// A run's scores against the simulator's truth.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Summary {
    /// [`SUMMARY_SCHEMA`].
    pub schema: String,
    pub run_id: String,
    /// The scenario's name (a label).
    pub scenario: String,
    /// The estimator stage's `method`.
    pub method: String,
    /// The estimator stage's `dynamic_update`, when it has one.
    pub dynamic_update: Option<bool>,
    /// Frames scored.
    pub frames: u64,
    pub claws: ClawCounts,
    /// Each scored claw's estimate (before snapping) to its true axis.
    pub claw_error_mm: Stats,
    /// The same on every frame each anchored claw was seen on.
    pub claw_error_all_frames_mm: Stats,
    pub probe_guides: GuideCounts,
    pub body_error_mm: BodyError,
    pub extrinsics: ExtrinsicsSummary,
    pub sheet: SheetSummary,
    /// A line per scored cycle.
    pub cycles: Vec<CycleScore>,
}

/// The scored claws: one per claw and cycle.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(deny_unknown_fields)]
pub struct ClawCounts {
    /// Cycles scored.
    pub positions: u64,
    /// Claws with an estimate.
    pub estimates: u64,
    /// Claws snapped to a tube.
    pub snapped: u64,
    /// Claws without an estimate.
    pub missing: u64,
    /// Snapped claws in their true tube.
    pub in_true_tube: u64,
    pub corrected: u64,
    pub needs_review: u64,
    pub ambiguous: u64,
    /// Snapped into a wrong tube and not flagged for review: the count that must be 0.
    pub wrong_unflagged: u64,
}

/// The cycles the probe guides' tubes were scored on, and how many were right.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(deny_unknown_fields)]
pub struct GuideCounts {
    pub cycles: u64,
    pub right_tubes: u64,
}

/// The fused body centre against the truth, mm.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct BodyError {
    pub mean: Option<f64>,
    pub max: Option<f64>,
}

/// The extrinsics' changes by reason and the camera centre they put against the truth.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct ExtrinsicsSummary {
    /// Changes by `ExtrinsicsReason` (snake case).
    pub changes: BTreeMap<String, u32>,
    pub camera_position_error_mm: Stats,
}

/// p50, p99 and max of a set of errors, mm; null when the set is empty.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct Quantiles {
    pub p50: Option<f64>,
    pub p99: Option<f64>,
    pub max: Option<f64>,
}

/// p50, p95 and max of the sheet stage's time a frame, ms.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct FrameTimes {
    pub p50: Option<f64>,
    pub p95: Option<f64>,
    pub max: Option<f64>,
}

/// The second witness: the claws the sheet placed, where it agreed and who was right, the
/// cycles it verified, its camera against the truth.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct SheetSummary {
    /// Claws both witnesses placed.
    pub claws_both_placed: u64,
    /// On those, the sheet's claw (the same marker through the sheet's extrinsics) to the truth.
    pub claw_error_mm: Quantiles,
    /// On those, the marker chain's claw to the truth.
    pub marker_claw_error_mm: Quantiles,
    pub claws_placed: u64,
    pub claws_agree: u64,
    pub claws_disagree: u64,
    /// Of the disagreements, those where the sheet's tube was the true one.
    pub disagree_sheet_right: u64,
    /// Claws the sheet put in a wrong tube.
    pub sheet_wrong: u64,
    pub cycles_verified: u64,
    pub cycles_unverified: u64,
    pub cycles_disagree: u64,
    pub camera_position_error_mm: Stats,
    /// The sheet's frames by `SheetState` (snake case).
    pub frames: BTreeMap<String, u32>,
    pub frame_ms: FrameTimes,
}

/// Each part of a summary prints as its JSON (what test and log messages show).
macro_rules! display_as_json {
    ($($t:ty),*) => {$(
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(&serde_json::to_string(self).map_err(|_| std::fmt::Error)?)
            }
        }
    )*};
}
display_as_json!(
    Summary,
    ClawCounts,
    GuideCounts,
    BodyError,
    ExtrinsicsSummary,
    Quantiles,
    FrameTimes,
    SheetSummary,
    Stats,
    crate::ClawScore,
    crate::CycleScore
);

impl ExtrinsicsSummary {
    /// The changes for `reason` (an `ExtrinsicsReason` in snake case), 0 when there were none.
    pub fn count(&self, reason: &str) -> u32 {
        self.changes.get(reason).copied().unwrap_or(0)
    }
}

impl Default for Summary {
    /// An empty summary of this schema.
    fn default() -> Self {
        Self {
            schema: SUMMARY_SCHEMA.to_owned(),
            run_id: String::new(),
            scenario: String::new(),
            method: String::new(),
            dynamic_update: None,
            frames: 0,
            claws: ClawCounts::default(),
            claw_error_mm: Stats::default(),
            claw_error_all_frames_mm: Stats::default(),
            probe_guides: GuideCounts::default(),
            body_error_mm: BodyError::default(),
            extrinsics: ExtrinsicsSummary::default(),
            sheet: SheetSummary::default(),
            cycles: Vec::new(),
        }
    }
}

impl Summary {
    /// Reads `path`, refusing a file of another contract or version by name and a field that
    /// does not fit by its path (`claws.in_true_tube: invalid type ...`).
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("{}: cannot read the summary: {e}", path.display()))?;
        Self::parse(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// Reads the summary in the run directory `run_dir` ([`SUMMARY_FILE`]).
    pub fn read_run(run_dir: &Path) -> anyhow::Result<Self> {
        Self::read(&run_dir.join(SUMMARY_FILE))
    }

    /// Parses a summary's text (see [`Summary::read`]).
    pub fn parse(text: &str) -> anyhow::Result<Self> {
        sgloc_runtime::contract::parse(
            text,
            SUMMARY_SCHEMA,
            &format!(
                "a summary written before {SUMMARY_SCHEMA} (play the run again with this sgloc to \
                 score it anew)"
            ),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_summary_reads_back_as_written_and_a_renamed_or_old_one_is_refused_by_field() {
        let mut written = Summary {
            run_id: "r".into(),
            frames: 3,
            ..Default::default()
        };
        written.claws.in_true_tube = 2;
        written.extrinsics.changes.insert("install".into(), 1);
        let text = serde_json::to_string_pretty(&written).unwrap();
        assert_eq!(Summary::parse(&text).unwrap(), written);

        let renamed = text.replace("\"in_true_tube\"", "\"in_the_true_tube\"");
        let e = Summary::parse(&renamed).unwrap_err().to_string();
        assert!(
            e.starts_with("field claws") && e.contains("in_the_true_tube"),
            "{e}"
        );

        let mut old: serde_json::Value = serde_json::from_str(&text).unwrap();
        old.as_object_mut().unwrap().remove("schema");
        let e = Summary::parse(&old.to_string()).unwrap_err().to_string();
        assert!(e.contains("field schema: missing"), "{e}");
        let e = Summary::parse(&text.replace(SUMMARY_SCHEMA, "sgloc/summary/v0"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"sgloc/summary/v0\" is not"), "{e}");

        let path = std::env::temp_dir().join(format!("sgloc-summary-{}.json", std::process::id()));
        std::fs::write(&path, "{").unwrap();
        let e = Summary::read(&path).unwrap_err().to_string();
        assert!(
            e.starts_with(&path.display().to_string()) && e.contains("not JSON"),
            "{e}"
        );
        std::fs::remove_file(&path).ok();
    }
}
