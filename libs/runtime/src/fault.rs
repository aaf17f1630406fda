//! Faults on cue, for the fault matrix: `SGLOC_FAULT_INJECT` makes a stage's first attempt
//! kill itself (`SIGKILL`, as `kill -9` from outside) at a chosen frame and phase, which a
//! signal sent from outside cannot hit: a frame is handled in a millisecond or two.
//!
//! `SGLOC_FAULT_INJECT=detect:97:holding,fuse:41:handled`:
//! * `holding`: the stage has taken frame 97 off its input and dies before handling it (a
//!   source: before producing it);
//! * `handled`: it dies once its handler returned (its outputs for the frame sent), before the
//!   runtime notes the frame done (a source: right after sending it).
//!
//! Only attempt 0 faults, so the restarted stage carries on. Unset, nothing is looked at again.

use anyhow::{anyhow, bail, Result};

pub const FAULT_ENV: &str = "SGLOC_FAULT_INJECT";

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Holding,
    Handled,
}

/// The faults one stage attempt is to suffer.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FaultPlan {
    at: Vec<(u64, Phase)>,
}

impl FaultPlan {
    /// The plan of `stage`'s attempt `attempt` from the variable's value (`None`: unset).
    pub fn parse(value: Option<&str>, stage: &str, attempt: u32) -> Result<Self> {
        let Some(value) = value.filter(|v| !v.trim().is_empty()) else {
            return Ok(Self::default());
        };
        let mut at = Vec::new();
        for item in value.split(',').map(str::trim) {
            let parts: Vec<&str> = item.split(':').collect();
            let [name, frame, phase] = parts[..] else {
                bail!("{FAULT_ENV}: `{item}` is not STAGE:FRAME:PHASE");
            };
            let frame: u64 = frame
                .parse()
                .map_err(|_| anyhow!("{FAULT_ENV}: `{item}`: frame `{frame}` is not a number"))?;
            let phase = match phase {
                "holding" => Phase::Holding,
                "handled" => Phase::Handled,
                other => {
                    bail!("{FAULT_ENV}: `{item}`: phase `{other}` is not `holding` or `handled`")
                }
            };
            if name == stage && attempt == 0 {
                at.push((frame, phase));
            }
        }
        Ok(Self { at })
    }

    pub fn from_env(stage: &str, attempt: u32) -> Result<Self> {
        Self::parse(std::env::var(FAULT_ENV).ok().as_deref(), stage, attempt)
    }

    pub fn is_empty(&self) -> bool {
        self.at.is_empty()
    }

    /// Kills the process if frame `sequence` at `phase` is in the plan.
    pub fn at(&self, sequence: u64, phase: Phase, stage: &str) {
        if self.at.contains(&(sequence, phase)) {
            use std::io::Write as _;
            let _ = writeln!(
                std::io::stderr().lock(),
                "[{stage}] fault injection: killed at frame {sequence} ({phase:?})"
            );
            // Safety: sending a signal to ourselves.
            unsafe { libc::kill(libc::getpid(), libc::SIGKILL) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plan_names_stage_frame_and_phase_and_only_the_first_attempt_faults() {
        let v = Some("detect:97:holding, fuse:41:handled,detect:3:handled");
        let p = FaultPlan::parse(v, "detect", 0).unwrap();
        assert_eq!(p.at, vec![(97, Phase::Holding), (3, Phase::Handled)]);
        assert!(
            FaultPlan::parse(v, "detect", 1).unwrap().is_empty(),
            "the restart carries on"
        );
        assert!(FaultPlan::parse(v, "snap", 0).unwrap().is_empty());
        assert!(FaultPlan::parse(None, "detect", 0).unwrap().is_empty());
        for (bad, says) in [
            ("detect:97", "STAGE:FRAME:PHASE"),
            ("detect:x:holding", "frame `x`"),
            ("detect:1:later", "phase `later`"),
        ] {
            let e = FaultPlan::parse(Some(bad), "detect", 0)
                .unwrap_err()
                .to_string();
            assert!(e.contains(FAULT_ENV) && e.contains(says), "{bad}: {e}");
        }
    }
}
