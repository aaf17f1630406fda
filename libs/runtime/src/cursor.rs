//! A source stage's cursor, `<run>/<stage>.cursor`: the number of the next frame it would
//! publish (a restarted capture resumes there, never sending a number twice) and, for a finite
//! source, the frames of the whole run (the launcher's progress line).
//!
//! It is written before every frame goes out, so it must be cheap: one `pwrite` of a
//! fixed-width record over the same bytes of an open file (no rename, no new inode). A temporary
//! file and a rename, the usual atomic replace, makes ext4 write the old file's data back on
//! every rename over it, a large share of a frame's latency (docs/results.md, "Measurements
//! behind choices in the code").
//!
//! A `pwrite` is not atomic for a reader racing it (the page is copied into without a lock
//! readers take), so the record holds the number twice and a reader takes it only when both
//! agree: a torn read (the first copy new, the second old or half-written) is refused and read
//! again. A killed writer leaves a whole record: the copy of 100 bytes into one page finishes
//! before the kill is delivered.

use anyhow::{anyhow, Result};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

/// The record's width: room for three 20-digit numbers and the JSON around them (122 bytes).
const WIDTH: usize = 128;

/// What a cursor file says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CursorState {
    pub next_sequence: u64,
    /// A finite source's frames over all its plays.
    pub total_frames: Option<u64>,
}

/// Where source stage `stage` of a run keeps its cursor.
pub fn cursor_path(run_dir: &Path, stage: &str) -> PathBuf {
    run_dir.join(format!("{stage}.cursor"))
}

/// The writer's side: the file stays open, and every write covers the same bytes.
pub struct Cursor {
    file: std::fs::File,
    path: PathBuf,
    record: Vec<u8>,
}

impl Cursor {
    /// Opens (or creates) the cursor at `path`, keeping what it says until the first write.
    pub fn open(path: &Path) -> Result<Self> {
        Ok(Self {
            file: open_in_place(path)?,
            path: path.to_owned(),
            record: Vec::with_capacity(WIDTH),
        })
    }

    pub fn write(&mut self, state: CursorState) -> Result<()> {
        use std::io::Write as _;
        let n = state.next_sequence;
        // Written into the kept buffer: nothing allocated per frame.
        self.record.clear();
        write!(self.record, "{{\"next_sequence\": {n}, \"total_frames\": ")?;
        match state.total_frames {
            Some(total) => write!(self.record, "{total}")?,
            None => self.record.extend_from_slice(b"null"),
        }
        write!(self.record, ", \"next_sequence_check\": {n}}}")?;
        debug_assert!(self.record.len() < WIDTH, "the widest record fits");
        write_in_place(&self.file, &mut self.record, WIDTH, &self.path)
    }
}

/// Opens (or creates) a fixed-width record file written in place, keeping what it holds.
pub(crate) fn open_in_place(path: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(|e| anyhow!("cannot open {}: {e}", path.display()))
}

/// Writes `record` over the first `width` bytes of `file` with one `pwrite`, padded to the
/// width so a shorter record never leaves the tail of a longer one.
pub(crate) fn write_in_place(
    file: &std::fs::File,
    record: &mut Vec<u8>,
    width: usize,
    path: &Path,
) -> Result<()> {
    record.resize(width - 1, b' ');
    record.push(b'\n');
    file.write_all_at(record, 0)
        .map_err(|e| anyhow!("cannot write {}: {e}", path.display()))
}

/// Parses a cursor record; `None` when it is not a whole one (torn by a racing write, or not a
/// cursor at all).
pub fn parse(text: &str) -> Option<CursorState> {
    let value: serde_json::Value = serde_json::from_str(text.trim_end()).ok()?;
    let next_sequence = value["next_sequence"].as_u64()?;
    // Files of earlier versions, written by rename, have no check.
    if let Some(check) = value.get("next_sequence_check") {
        if check.as_u64()? != next_sequence {
            return None;
        }
    }
    Some(CursorState {
        next_sequence,
        total_frames: value["total_frames"].as_u64(),
    })
}

/// The cursor at `path`, `None` if there is none yet. A torn read is read again; a file that
/// stays unreadable is an error naming it.
pub fn read(path: &Path) -> Result<Option<CursorState>> {
    let mut last = String::new();
    for _ in 0..100 {
        match std::fs::read_to_string(path) {
            Ok(text) => match parse(&text) {
                Some(state) => return Ok(Some(state)),
                None => last = text,
            },
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(anyhow!("cannot read {}: {e}", path.display())),
        }
        std::thread::sleep(std::time::Duration::from_micros(100));
    }
    Err(anyhow!(
        "{}: not a cursor record: {:?}",
        path.display(),
        last.trim_end()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir() -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "sgloc-cursor-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_cursor_reads_back_what_was_written_last_whatever_the_lengths() {
        let path = dir().join("capture.cursor");
        assert_eq!(
            read(&path).unwrap(),
            None,
            "no cursor before the first write"
        );
        let mut c = Cursor::open(&path).unwrap();
        let long = CursorState {
            next_sequence: u64::MAX,
            total_frames: Some(u64::MAX),
        };
        c.write(long).unwrap();
        assert_eq!(read(&path).unwrap(), Some(long));
        // A shorter record over a longer one leaves nothing of it behind.
        let short = CursorState {
            next_sequence: 7,
            total_frames: None,
        };
        c.write(short).unwrap();
        assert_eq!(read(&path).unwrap(), Some(short));
        assert_eq!(std::fs::metadata(&path).unwrap().len(), WIDTH as u64);
        // A restarted writer opens the same file and goes on over it.
        drop(c);
        let mut c = Cursor::open(&path).unwrap();
        assert_eq!(
            read(&path).unwrap(),
            Some(short),
            "opening keeps the record"
        );
        c.write(CursorState {
            next_sequence: 8,
            total_frames: Some(254),
        })
        .unwrap();
        assert_eq!(
            read(&path).unwrap(),
            Some(CursorState {
                next_sequence: 8,
                total_frames: Some(254)
            })
        );
    }

    #[test]
    fn a_torn_record_is_refused() {
        let whole = "{\"next_sequence\": 200, \"total_frames\": 254, \"next_sequence_check\": 200}";
        assert_eq!(
            parse(whole),
            Some(CursorState {
                next_sequence: 200,
                total_frames: Some(254)
            })
        );
        // The first copy written, the second still the old number: refused.
        assert_eq!(
            parse("{\"next_sequence\": 200, \"total_frames\": 254, \"next_sequence_check\": 199}"),
            None
        );
        // Cut in the middle of the second copy.
        assert_eq!(
            parse("{\"next_sequence\": 200, \"total_frames\": 254, \"next_sequence_check\": 2"),
            None
        );
        // An earlier version's record (no check) is still read.
        assert_eq!(
            parse("{\"next_sequence\": 5, \"total_frames\": null}\n"),
            Some(CursorState {
                next_sequence: 5,
                total_frames: None
            })
        );
    }

    #[test]
    fn an_unreadable_cursor_is_an_error_naming_the_file() {
        let path = dir().join("bad.cursor");
        std::fs::write(&path, "not a cursor").unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(
            e.contains("bad.cursor") && e.contains("not a cursor record"),
            "{e}"
        );
    }
}
