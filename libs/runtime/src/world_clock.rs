//! The simulated world's clock: when each rendered frame is exposed on the host's clock, so the
//! simulated camera and the simulated controller (`sgloc-robot-sim`), two processes that never
//! talk, see the same crawl at the same moment, as a real camera and a real controller see one
//! robot.
//!
//! The capture's `sim:` source starts the world when its first frame goes out and writes it to
//! `<run>/sim_clock.json`; frame `n` (its place in the play order) is exposed at
//! `epoch_ns + n * period_ns`. The controller reads the file and plays the session's joints
//! on the same schedule. Nothing but the two simulator stand-ins reads it.

use anyhow::{Context as _, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FILE: &str = "sim_clock.json";

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WorldClock {
    /// Exposure of frame 0, ns since the Unix epoch (the host's REALTIME clock).
    pub epoch_ns: u64,
    /// Between two frames' exposures, ns.
    pub period_ns: u64,
    /// Frames of one play of the session, and the plays.
    pub frames_per_play: u32,
    pub plays: u32,
}

impl WorldClock {
    pub fn path(run_dir: &Path) -> PathBuf {
        run_dir.join(FILE)
    }

    /// Frame `sequence`'s exposure.
    pub fn exposure_ns(&self, sequence: u64) -> u64 {
        self.epoch_ns + sequence * self.period_ns
    }

    /// Where the world is at host time `now_ns`, in frames since the epoch (fractional).
    pub fn frames_at(&self, now_ns: u64) -> f64 {
        (now_ns as f64 - self.epoch_ns as f64) / self.period_ns as f64
    }

    /// The first frame exposed at or after `now_ns`.
    pub fn next_frame_at(&self, now_ns: u64) -> u64 {
        self.frames_at(now_ns).ceil().max(0.0) as u64
    }

    pub fn total_frames(&self) -> u64 {
        self.frames_per_play as u64 * self.plays.max(1) as u64
    }

    pub fn write(&self, run_dir: &Path) -> Result<()> {
        Ok(crate::write_atomic(
            &Self::path(run_dir),
            &serde_json::to_vec_pretty(self)?,
        )?)
    }

    pub fn read(run_dir: &Path) -> Result<Option<Self>> {
        let path = Self::path(run_dir);
        match std::fs::read(&path) {
            Ok(bytes) => {
                Ok(Some(serde_json::from_slice(&bytes).with_context(|| {
                    format!("{}: not a world clock", path.display())
                })?))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_exposed_on_the_schedule_and_a_restart_finds_its_place() {
        let clock = WorldClock {
            epoch_ns: 1_000_000_000,
            period_ns: 125_000_000,
            frames_per_play: 10,
            plays: 2,
        };
        assert_eq!(clock.exposure_ns(4), 1_500_000_000);
        assert_eq!(clock.next_frame_at(1_500_000_000), 4);
        assert_eq!(clock.next_frame_at(1_500_000_001), 5);
        assert_eq!(clock.next_frame_at(0), 0);
        assert_eq!(clock.total_frames(), 20);
        let dir = std::env::temp_dir().join(format!("sgloc-world-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(WorldClock::read(&dir).unwrap(), None);
        clock.write(&dir).unwrap();
        assert_eq!(WorldClock::read(&dir).unwrap(), Some(clock));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
