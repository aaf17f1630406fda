//! Joins a stage's per-frame inputs by the capture frame's sequence number. Inputs arrive on
//! separate topics in any order; a frame is handed on once all its parts are in, and frames
//! always leave in sequence order. A part that never comes (its producer restarted) cannot
//! hold the stream: once a newer frame is complete, older ones leave with what they have.

use std::collections::BTreeMap;

pub struct FrameJoin<T> {
    pending: BTreeMap<u64, T>,
    /// Frames at or before this have left; their late parts are refused.
    last_emitted: Option<u64>,
    max_pending: usize,
}

/// A frame leaving the join.
#[derive(Debug)]
pub struct Joined<T> {
    pub sequence: u64,
    pub parts: T,
    /// False when it left before all its parts were in.
    pub complete: bool,
}

impl<T: Default> FrameJoin<T> {
    /// `max_pending`: most frames held waiting (the oldest leave incomplete beyond it).
    pub fn new(max_pending: usize) -> Self {
        Self {
            pending: BTreeMap::new(),
            last_emitted: None,
            max_pending: max_pending.max(1),
        }
    }

    /// The parts of frame `sequence`, or `None` if that frame has already left (a late part).
    pub fn entry(&mut self, sequence: u64) -> Option<&mut T> {
        if self.last_emitted.is_some_and(|last| sequence <= last) {
            return None;
        }
        Some(self.pending.entry(sequence).or_default())
    }

    /// Frames ready to go, in order: every complete frame and every frame older than one.
    pub fn take_ready(&mut self, complete: impl Fn(&T) -> bool) -> Vec<Joined<T>> {
        let newest_complete = self
            .pending
            .iter()
            .rev()
            .find(|(_, p)| complete(p))
            .map(|(s, _)| *s);
        let mut out = Vec::new();
        while let Some((&sequence, parts)) = self.pending.iter().next() {
            let is_complete = complete(parts);
            let overfull = self.pending.len() > self.max_pending;
            if !(is_complete || newest_complete.is_some_and(|n| sequence < n) || overfull) {
                break;
            }
            let parts = self.pending.remove(&sequence).expect("present");
            self.last_emitted = Some(sequence);
            out.push(Joined {
                sequence,
                parts,
                complete: is_complete,
            });
        }
        out
    }

    /// Everything still waiting, in order (at the end of the stream).
    pub fn drain(&mut self, complete: impl Fn(&T) -> bool) -> Vec<Joined<T>> {
        let pending = std::mem::take(&mut self.pending);
        if let Some((&last, _)) = pending.iter().next_back() {
            self.last_emitted = Some(last);
        }
        pending
            .into_iter()
            .map(|(sequence, parts)| Joined {
                complete: complete(&parts),
                sequence,
                parts,
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Default, Debug)]
    struct Parts {
        a: bool,
        b: bool,
    }

    fn done(p: &Parts) -> bool {
        p.a && p.b
    }

    #[test]
    fn frames_leave_in_order_when_complete() {
        let mut join = FrameJoin::<Parts>::new(8);
        join.entry(2).unwrap().a = true;
        join.entry(1).unwrap().b = true;
        assert!(join.take_ready(done).is_empty());
        join.entry(1).unwrap().a = true;
        let out = join.take_ready(done);
        assert_eq!(out.iter().map(|j| j.sequence).collect::<Vec<_>>(), vec![1]);
        // Frame 3 completes before 2: 2 leaves first, incomplete.
        join.entry(3).unwrap().a = true;
        join.entry(3).unwrap().b = true;
        let out = join.take_ready(done);
        assert_eq!(
            out.iter()
                .map(|j| (j.sequence, j.complete))
                .collect::<Vec<_>>(),
            vec![(2, false), (3, true)]
        );
        // A late part of a frame that left is refused.
        assert!(join.entry(2).is_none());
    }

    #[test]
    fn an_overfull_join_lets_the_oldest_go() {
        let mut join = FrameJoin::<Parts>::new(2);
        for s in 0..3 {
            join.entry(s).unwrap().a = true;
        }
        let out = join.take_ready(done);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].sequence, 0);
        assert_eq!(join.drain(done).len(), 2);
    }
}
