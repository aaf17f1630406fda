//! One line per crawl cycle in the inspection record, whatever was lost on the way.
//!
//! A cycle's line is written at its check frame (the snapped claws of the first frame after it
//! completed). A stage that died holding that frame, an outage, or this stage's own restart can
//! leave a cycle with no check frame; the controller's gait events still say it took place.
//! The ledger keeps which cycles the record holds and which the events show over, and names
//! each cycle that is over without a line, to be recorded `not_checked`. A cycle is over once
//! a claw is released after it completed, or a later cycle completed or released a claw, or
//! the stream ended after it completed; its check frame cannot come after that (frames reach
//! this stage in order, with the events before their exposure).

use sgloc_msgs::{GaitEvent, GaitEventKind};
use std::collections::BTreeSet;

#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CycleLedger {
    /// Cycles with a line in the record.
    recorded: BTreeSet<u32>,
    /// Cycles seen complete, not yet over.
    completed: BTreeSet<u32>,
    /// The first cycle of the session this stage saw (the record starts there: a pipeline
    /// started amid a controller's session does not invent the cycles before it).
    first: Option<u32>,
    /// Every cycle up to this one is over (recorded, or named to be).
    over_through: Option<u32>,
}

/// The most cycles one event may end at once (a real session's gap is a few cycles).
pub const MAX_CYCLE_JUMP: u32 = 1000;

impl CycleLedger {
    /// The ledger of a record that already holds `recorded` (a restarted stage's).
    pub fn new(recorded: impl IntoIterator<Item = u32>, first: Option<u32>) -> Self {
        let recorded: BTreeSet<u32> = recorded.into_iter().collect();
        let first = first.into_iter().chain(recorded.first().copied()).min();
        Self {
            recorded,
            completed: BTreeSet::new(),
            first,
            over_through: None,
        }
    }

    pub fn first(&self) -> Option<u32> {
        self.first
    }

    fn seen(&mut self, cycle: u32) {
        if cycle >= 1 {
            self.first = Some(self.first.map_or(cycle, |f| f.min(cycle)));
        }
    }

    /// Every cycle before `cycle` is over: those without a line. Only cycles after the newest
    /// already over are looked at, and a number more than `MAX_CYCLE_JUMP` past it is no
    /// controller's count (a damaged message): it ends nothing.
    fn over_before(&mut self, cycle: u32, out: &mut Vec<u32>) {
        let Some(first) = self.first else { return };
        let from = self
            .over_through
            .map_or(first, |c| c.saturating_add(1))
            .max(first);
        if cycle <= from || cycle - from > MAX_CYCLE_JUMP {
            return;
        }
        for c in from..cycle {
            if !self.recorded.contains(&c) && !out.contains(&c) {
                out.push(c);
            }
        }
        self.over_through = Some(cycle - 1);
        self.completed.retain(|c| *c >= cycle);
    }

    /// Whether `cycle` can be the controller's count: not more than `MAX_CYCLE_JUMP` past
    /// what is known.
    fn plausible(&self, cycle: u32) -> bool {
        self.over_through
            .or(self.first)
            .is_none_or(|known| cycle <= known.saturating_add(MAX_CYCLE_JUMP))
    }

    /// Takes a frame's gait events; returns the cycles now over without a line (to record as
    /// `not_checked`, which the caller then notes with `recorded`).
    pub fn events(&mut self, events: &[GaitEvent]) -> Vec<u32> {
        let mut over = Vec::new();
        for e in events {
            if !self.plausible(e.cycle) {
                // A damaged number: a release still ends the cycles seen complete.
                if GaitEventKind::from_u32(e.kind) == Some(GaitEventKind::LegReleased) {
                    let known = GaitEvent { cycle: 0, ..*e };
                    over.extend(self.events(&[known]));
                }
                continue;
            }
            match GaitEventKind::from_u32(e.kind) {
                Some(GaitEventKind::CycleComplete) => {
                    self.seen(e.cycle);
                    self.over_before(e.cycle, &mut over);
                    if !self.recorded.contains(&e.cycle) {
                        self.completed.insert(e.cycle);
                    }
                }
                Some(GaitEventKind::LegReleased) => {
                    // Every completed cycle's claws are leaving their tubes.
                    for c in std::mem::take(&mut self.completed) {
                        if !self.recorded.contains(&c) && !over.contains(&c) {
                            over.push(c);
                        }
                    }
                    self.seen(e.cycle);
                    self.over_before(e.cycle, &mut over);
                }
                Some(GaitEventKind::CycleStarted) => self.seen(e.cycle),
                Some(GaitEventKind::LegAnchored) | None => {}
            }
        }
        over.sort_unstable();
        over
    }

    /// A cycle's check frame: the cycles before it are over. Returns those without a line, and
    /// whether this cycle still needs its own (false: it has one, this is a repeat).
    pub fn checked(&mut self, cycle: u32) -> (Vec<u32>, bool) {
        if !self.plausible(cycle) {
            return (Vec::new(), !self.recorded.contains(&cycle));
        }
        let mut over = Vec::new();
        self.seen(cycle);
        self.over_before(cycle, &mut over);
        (over, !self.recorded.contains(&cycle))
    }

    /// The stream ended: every completed cycle without a line is over.
    pub fn ended(&mut self) -> Vec<u32> {
        std::mem::take(&mut self.completed)
            .into_iter()
            .filter(|c| !self.recorded.contains(c))
            .collect()
    }

    /// Cycle `cycle` has its line now.
    pub fn recorded(&mut self, cycle: u32) {
        self.seen(cycle);
        self.recorded.insert(cycle);
        self.completed.remove(&cycle);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(kind: GaitEventKind, cycle: u32) -> GaitEvent {
        GaitEvent {
            kind: kind as u32,
            cycle,
            claw: 1,
            ..Default::default()
        }
    }
    use GaitEventKind::*;

    /// Records what the ledger says as the stage would: its check lines and the `not_checked`.
    fn record(l: &mut CycleLedger, lines: &mut Vec<(u32, bool)>, over: Vec<u32>) {
        for c in over {
            l.recorded(c);
            lines.push((c, false));
        }
    }

    #[test]
    fn a_cycle_whose_check_frame_was_lost_gets_its_line_when_its_claws_leave() {
        let mut l = CycleLedger::default();
        let mut lines = Vec::new();
        // Cycle 1 checked on its frame.
        assert!(l
            .events(&[event(CycleStarted, 1), event(LegReleased, 1)])
            .is_empty());
        assert!(l.events(&[event(CycleComplete, 1)]).is_empty());
        let (over, own) = l.checked(1);
        assert!(over.is_empty() && own);
        l.recorded(1);
        lines.push((1, true));
        // Cycle 2 completes; its settled frame dies with a stage. The next frame that comes
        // carries the next cycle's start (claws still standing: no line yet), then a release.
        assert!(l
            .events(&[
                event(CycleStarted, 2),
                event(LegReleased, 2),
                event(CycleComplete, 2)
            ])
            .is_empty());
        assert!(
            l.events(&[event(CycleStarted, 3)]).is_empty(),
            "the claws still stand: its check may come"
        );
        let over = l.events(&[event(LegReleased, 3)]);
        assert_eq!(over, vec![2]);
        record(&mut l, &mut lines, over);
        // Cycle 3 checked; a repeat of its check frame writes no second line.
        assert!(l.events(&[event(CycleComplete, 3)]).is_empty());
        assert_eq!(l.checked(3), (vec![], true));
        l.recorded(3);
        assert_eq!(l.checked(3), (vec![], false));
        assert!(l.ended().is_empty());
        assert_eq!(lines, vec![(1, true), (2, false)]);
    }

    #[test]
    fn cycles_this_stage_never_heard_of_are_over_once_a_later_one_is() {
        // A restarted stage whose record holds cycles 1-2 hears first of cycle 5's check.
        let mut l = CycleLedger::new([1, 2], None);
        assert_eq!(l.checked(5), (vec![3, 4], true));
        // A release of cycle 8 (the events of 6 and 7 lost) ends 5-7 but 5 was checked.
        l.recorded(3);
        l.recorded(4);
        l.recorded(5);
        assert_eq!(l.events(&[event(LegReleased, 8)]), vec![6, 7]);
        // The session's last cycle completed and the stream ended before its check.
        l.recorded(6);
        l.recorded(7);
        assert!(l.events(&[event(CycleComplete, 8)]).is_empty());
        assert_eq!(l.ended(), vec![8]);
    }

    #[test]
    fn a_damaged_cycle_number_ends_nothing_and_costs_nothing() {
        let mut l = CycleLedger::new([1], None);
        let started = std::time::Instant::now();
        assert!(l
            .events(&[
                event(CycleComplete, u32::MAX),
                event(LegReleased, u32::MAX - 1)
            ])
            .is_empty());
        assert_eq!(l.checked(u32::MAX), (vec![], true));
        assert!(
            started.elapsed() < std::time::Duration::from_secs(5),
            "no loop over the numbers"
        );
        // The real count goes on.
        assert_eq!(l.events(&[event(LegReleased, 3)]), vec![2]);
    }

    #[test]
    fn a_pipeline_started_amid_a_session_records_from_the_first_cycle_it_saw() {
        let mut l = CycleLedger::default();
        assert!(l
            .events(&[event(CycleStarted, 57), event(LegReleased, 57)])
            .is_empty());
        assert_eq!(l.first(), Some(57));
        assert!(l.events(&[event(CycleComplete, 57)]).is_empty());
        assert_eq!(
            l.events(&[event(CycleStarted, 58), event(LegReleased, 58)]),
            vec![57]
        );
        // Saved and taken up by a restart with an empty record, the start is kept.
        assert_eq!(
            CycleLedger::new([], l.first()).checked(60),
            (vec![57, 58, 59], true)
        );
        // A release whose cycle the controller does not say (0) ends only the completed ones.
        let mut l = CycleLedger::new([], Some(1));
        assert!(l.events(&[event(CycleComplete, 1)]).is_empty());
        assert_eq!(l.events(&[event(LegReleased, 0)]), vec![1]);
    }
}
