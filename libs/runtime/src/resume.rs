//! Where a restarted filter stage takes up its inputs: `<run>/<stage>.resume`.
//!
//! A stage killed mid-frame dies holding a sample (the settled frame of a cycle, say), and a
//! stage that joins frames with the controller's state holds a few more it has taken but not
//! yet sent on. The per-frame topics keep their last samples in the publisher's history
//! (`TopicQos::resumable`), so a restarted attempt is handed them again on connecting. This
//! record says which of them the previous attempt had finished, so the new one hands on those
//! it had not, and none twice:
//!
//! * `taken[i]`: the newest sample of declared input `i` the stage was done with (handled, or
//!   passed over for a newer one);
//! * `sent`: the newest frame it sent on a per-frame output.
//!
//! A stage with per-frame outputs finished every frame up to the last it sent on (one it took
//! and sent nothing for, passed over say, is handed on again: at least once); a sink finished
//! what it took. The record is written at every per-frame send and after every sample handled,
//! with one `pwrite` over the same bytes (as `cursor`), so a stage killed once it sent a frame
//! on is not given that frame again.

use anyhow::{anyhow, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The record's width (a stage of up to 16 inputs fits).
const WIDTH: usize = 512;

/// What the previous attempt was done with.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResumeState {
    /// The newest frame sent on a per-frame output.
    pub sent: Option<u64>,
    /// Per declared input, the newest sample taken.
    pub taken: Vec<Option<u64>>,
}

impl ResumeState {
    /// The newest sample of input `index` the previous attempt finished: the restarted attempt
    /// hands on every later one it is given. `sends_frames`: the stage has a per-frame output
    /// connected (what it finished is what it sent on; a sink finished what it took).
    pub fn finished(&self, index: usize, sends_frames: bool) -> Option<u64> {
        if sends_frames {
            self.sent
        } else {
            self.taken.get(index).copied().flatten()
        }
    }

    pub fn note_taken(&mut self, index: usize, sequence: u64) {
        if self.taken.len() <= index {
            self.taken.resize(index + 1, None);
        }
        let slot = &mut self.taken[index];
        *slot = Some(slot.map_or(sequence, |s| s.max(sequence)));
    }

    pub fn note_sent(&mut self, sequence: u64) {
        self.sent = Some(self.sent.map_or(sequence, |s| s.max(sequence)));
    }
}

/// Where stage `stage` of a run keeps its resume record.
pub fn resume_path(run_dir: &Path, stage: &str) -> PathBuf {
    run_dir.join(format!("{stage}.resume"))
}

/// The writer's side: the file stays open, every write covers the same bytes.
pub struct ResumeLog {
    file: std::fs::File,
    path: PathBuf,
    pub state: ResumeState,
    written: ResumeState,
    record: Vec<u8>,
}

impl ResumeLog {
    /// Opens (or creates) the record at `path`, starting from `state` (what the previous
    /// attempt left, so a restart that dies before finishing anything keeps it).
    pub fn open(path: &Path, state: ResumeState) -> Result<Self> {
        let file = crate::cursor::open_in_place(path)?;
        Ok(Self {
            file,
            path: path.to_owned(),
            written: state.clone(),
            state,
            record: Vec::with_capacity(WIDTH),
        })
    }

    /// Writes the record if it changed since the last write.
    pub fn flush(&mut self) -> Result<()> {
        if self.state == self.written {
            return Ok(());
        }
        self.record.clear();
        serde_json::to_writer(&mut self.record, &self.state)?;
        if self.record.len() >= WIDTH {
            return Err(anyhow!(
                "{}: a record of {} inputs does not fit",
                self.path.display(),
                self.state.taken.len()
            ));
        }
        crate::cursor::write_in_place(&self.file, &mut self.record, WIDTH, &self.path)?;
        self.written = self.state.clone();
        Ok(())
    }
}

/// The record at `path`: `None` when there is none; one that cannot be read is an error naming
/// the file.
pub fn read(path: &Path) -> Result<Option<ResumeState>> {
    match std::fs::read_to_string(path) {
        Ok(text) if text.trim().is_empty() => Ok(None),
        Ok(text) => serde_json::from_str(text.trim_end())
            .map(Some)
            .map_err(|e| anyhow!("{}: not a resume record: {e}", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(anyhow!("cannot read {}: {e}", path.display())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_is_finished_once_sent_on_and_a_sinks_sample_once_taken() {
        let mut s = ResumeState::default();
        assert_eq!(
            s.finished(0, true),
            None,
            "nothing sent: hand on everything"
        );
        // Died holding 97: taken off the queue, its frame not sent on.
        s.note_taken(0, 97);
        s.note_sent(96);
        assert_eq!(s.finished(0, true), Some(96));
        // A sink has nothing to send on: taken is finished.
        assert_eq!(s.finished(0, false), Some(97));
        // Died once 98 was sent on, before it was noted taken: not handed on again.
        s.note_sent(98);
        assert_eq!(s.finished(0, true), Some(98));
        // Inputs are apart, and numbers never go back.
        s.note_taken(2, 5);
        s.note_taken(2, 3);
        assert_eq!(s.taken, vec![Some(97), None, Some(5)]);
        assert_eq!(s.finished(1, false), None);
        s.note_sent(10);
        assert_eq!(s.sent, Some(98));
    }

    #[test]
    fn a_record_reads_back_whole_over_a_longer_one_and_a_bad_one_is_named() {
        let dir = std::env::temp_dir().join(format!("sgloc-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = resume_path(&dir, "detect");
        let _ = std::fs::remove_file(&path);
        assert_eq!(read(&path).unwrap(), None);
        let mut log = ResumeLog::open(&path, ResumeState::default()).unwrap();
        log.state.note_taken(5, u64::MAX);
        log.state.note_sent(u64::MAX);
        log.flush().unwrap();
        assert_eq!(read(&path).unwrap().as_ref(), Some(&log.state));
        let mut short = ResumeLog::open(&path, ResumeState::default()).unwrap();
        short.state.note_taken(0, 7);
        short.flush().unwrap();
        assert_eq!(
            read(&path).unwrap(),
            Some(ResumeState {
                sent: None,
                taken: vec![Some(7)]
            })
        );
        assert_eq!(std::fs::metadata(&path).unwrap().len(), WIDTH as u64);
        std::fs::write(&path, "{\"sent\": \"x\"}").unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(
            e.contains("detect.resume") && e.contains("not a resume record"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
