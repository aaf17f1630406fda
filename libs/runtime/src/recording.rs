//! A stage's Rerun recording on disk: its segment files, and giving each closed segment the
//! footer its stage does not write (`finalize`), whole messages kept when a kill tore it.
//!
//! A stage attempt records into `<stage>.rrd`, then `<stage>.seg1.rrd`, `<stage>.seg2.rrd`, ...
//! (a restart into `<stage>.restart<n>.rrd`, `<stage>.restart<n>.seg1.rrd`, ...), a new file every
//! `run.segment_minutes`. Every file is a whole `.rrd` with the run's recording id, so the
//! viewer opens any set of them as one recording. A finished segment is never written again:
//! a crash loses at most the messages of the segment being written that were not yet on disk.
//!
//! A stage writes its segments without the `.rrd` footer (the index of the file's chunks): the
//! footer's index is kept in memory until the file closes, so a stage that wrote it would grow
//! by every chunk it logged. The launcher gives each closed segment its footer (`finalize`) on
//! a thread below the pipeline's, and every remaining one when the run ends; `sgloc view`
//! finalizes what a run that could not (a killed launcher) left.

use anyhow::{anyhow, Context as _, Result};
use rerun::external::re_log_encoding::{CrateVersion, DecoderApp, Encoder, EncodingOptions};
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

/// A stage's sink for one segment: written as it goes, without the footer (see the module).
pub fn open_segment(path: &Path) -> Result<rerun::sink::FileSink, rerun::sink::FileSinkError> {
    rerun::sink::FileSink::with_options(
        path,
        rerun::sink::FileSinkOptions {
            write_footer: false,
        },
    )
}

/// The file of segment `segment` of attempt `attempt` of stage `stage`.
pub fn segment_path(run_dir: &Path, stage: &str, attempt: u32, segment: u32) -> PathBuf {
    let attempt_part = if attempt == 0 {
        String::new()
    } else {
        format!(".restart{attempt}")
    };
    let segment_part = if segment == 0 {
        String::new()
    } else {
        format!(".seg{segment}")
    };
    run_dir.join(format!("{stage}{attempt_part}{segment_part}.rrd"))
}

/// Which attempt and segment a file name of `stage` is (`None`: not one of its recordings).
pub fn parse_segment_name(file_name: &str, stage: &str) -> Option<(u32, u32)> {
    let rest = file_name.strip_prefix(stage)?.strip_suffix(".rrd")?;
    let mut attempt = 0;
    let mut segment = 0;
    let mut parts = rest.split('.').peekable();
    // `rest` starts with '.' unless empty, so the first part is "".
    if !parts.next()?.is_empty() {
        return None;
    }
    if let Some(n) = parts.peek().and_then(|p| p.strip_prefix("restart")) {
        attempt = n.parse().ok().filter(|&a| a > 0)?;
        parts.next();
    }
    if let Some(n) = parts.peek().and_then(|p| p.strip_prefix("seg")) {
        segment = n.parse().ok().filter(|&s| s > 0)?;
        parts.next();
    }
    parts.next().is_none().then_some((attempt, segment))
}

/// Every recording file of a run directory, sorted by stage, attempt and segment.
pub fn run_recordings(run_dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(run_dir)
        .with_context(|| format!("cannot list {}", run_dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "rrd") && p.is_file())
        .collect();
    files.sort_by_key(|p| {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let stage = name.split('.').next().unwrap_or_default().to_owned();
        let order = parse_segment_name(&name, &stage).unwrap_or((u32::MAX, u32::MAX));
        (stage, order, name)
    });
    Ok(files)
}

/// What `finalize` found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Finalized {
    /// The file was whole (its writer ended cleanly).
    Complete,
    /// The file had no footer (a stage writes none; a killed one may also leave a torn last
    /// message): it was rewritten with every whole message, and a footer. `dropped_bytes` is
    /// the torn tail that was not a message.
    Repaired { messages: u64, dropped_bytes: u64 },
    /// The file held no data (its stage was killed as it opened it): it was removed.
    Empty,
}

/// Makes `path` a whole `.rrd` file: one whose writer was killed (no footer, maybe a torn last
/// message) is rewritten, through a temporary file and a rename, with every whole message and
/// a footer, so `rerun rrd verify` and every reader accept it. A whole file is left as it is.
pub fn finalize(path: &Path) -> Result<Finalized> {
    let open = || {
        std::fs::File::open(path)
            .with_context(|| format!("cannot open recording {}", path.display()))
    };
    let size = open()?.metadata().map(|m| m.len()).unwrap_or(0);
    // First pass: is it whole? (Reads the file once; holds one message at a time.)
    let mut decoder = DecoderApp::decode_lazy(BufReader::new(open()?));
    let mut torn = false;
    let mut chunks = 0u64;
    for message in decoder.by_ref() {
        match message {
            Ok(rerun::log::LogMsg::ArrowMsg(..)) => chunks += 1,
            Ok(_) => {}
            Err(_) => {
                torn = true;
                break;
            }
        }
    }
    let whole_bytes = decoder.num_bytes_processed().min(size);
    if !torn && decoder.rrd_manifests().is_ok_and(|m| !m.is_empty()) {
        return Ok(Finalized::Complete);
    }
    drop(decoder);
    if chunks == 0 {
        // A stage killed as it opened the segment: nothing was recorded in it (at most the
        // recording's name), and an .rrd without data cannot have a footer.
        std::fs::remove_file(path)
            .with_context(|| format!("cannot remove the empty segment {}", path.display()))?;
        return Ok(Finalized::Empty);
    }
    // Second pass: every whole message into a new file, streamed, then the footer.
    let tmp = path.with_extension("rrd.finalizing");
    let out =
        std::fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let written = (|| -> Result<u64> {
        let mut encoder = Encoder::new_eager(
            CrateVersion::LOCAL,
            EncodingOptions::PROTOBUF_COMPRESSED,
            BufWriter::new(out),
        )
        .map_err(|e| anyhow!("{e}"))?;
        let mut messages = 0;
        for message in DecoderApp::decode_lazy(BufReader::new(open()?)) {
            let Ok(message) = message else { break };
            encoder.append(&message).map_err(|e| anyhow!("{e}"))?;
            messages += 1;
        }
        encoder.finish().map_err(|e| anyhow!("{e}"))?;
        let file = encoder
            .into_inner()
            .map_err(|e| anyhow!("{e}"))?
            .into_inner()
            .map_err(|e| anyhow!("{e}"))?;
        file.sync_all()?;
        Ok(messages)
    })();
    let messages = match written {
        Ok(n) => n,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e.context(format!("cannot rewrite recording {}", path.display())));
        }
    };
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot replace {} with its finalized copy", path.display()))?;
    Ok(Finalized::Repaired {
        messages,
        dropped_bytes: size - whole_bytes,
    })
}

/// Written in a run directory once every segment of the run has its footer.
pub fn whole_marker(run_dir: &Path) -> PathBuf {
    run_dir.join("recordings.whole")
}

/// Finalizes every recording of a run that has ended (its launcher killed before it could),
/// and marks the run whole. Returns how many files were rewritten or removed.
pub fn finalize_ended_run(run_dir: &Path) -> Result<usize> {
    if whole_marker(run_dir).exists() {
        return Ok(0);
    }
    let mut changed = 0;
    for path in closed_segments(run_dir, &[], &Default::default()) {
        if finalize(&path)? != Finalized::Complete {
            changed += 1;
        }
    }
    std::fs::write(whole_marker(run_dir), b"")
        .with_context(|| format!("cannot write {}", whole_marker(run_dir).display()))?;
    Ok(changed)
}

/// Where a running stage attempt says which segment it writes (written once the previous one
/// is closed, so every segment below it is whole on disk).
pub fn writing_marker(run_dir: &Path, stage: &str, attempt: u32) -> PathBuf {
    run_dir
        .join("live")
        .join(format!("{stage}.{attempt}.segment"))
}

/// The segments of a run to finalize now: every recording of an attempt not in `live`, and of
/// a live one those below the segment it writes, skipping those in `done`.
pub fn closed_segments(
    run_dir: &Path,
    live: &[(String, u32)],
    done: &std::collections::HashSet<PathBuf>,
) -> Vec<PathBuf> {
    let Ok(files) = run_recordings(run_dir) else {
        return Vec::new();
    };
    // Each live attempt's marker, read once.
    let writing: Vec<(&str, u32, u32)> = live
        .iter()
        .map(|(stage, attempt)| {
            let marker = std::fs::read_to_string(writing_marker(run_dir, stage, *attempt));
            (
                stage.as_str(),
                *attempt,
                marker.ok().and_then(|t| t.trim().parse().ok()).unwrap_or(0),
            )
        })
        .collect();
    files
        .into_iter()
        .filter(|f| !done.contains(f))
        .filter(|f| {
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            !writing.iter().any(|&(stage, attempt, current)| {
                parse_segment_name(&name, stage)
                    .is_some_and(|(a, segment)| a == attempt && segment >= current)
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_names_round_trip() {
        let dir = Path::new("/r");
        for (attempt, segment, name) in [
            (0, 0, "detect.rrd"),
            (0, 3, "detect.seg3.rrd"),
            (2, 0, "detect.restart2.rrd"),
            (2, 1, "detect.restart2.seg1.rrd"),
        ] {
            assert_eq!(
                segment_path(dir, "detect", attempt, segment),
                dir.join(name)
            );
            assert_eq!(
                parse_segment_name(name, "detect"),
                Some((attempt, segment)),
                "{name}"
            );
        }
        for other in [
            "detector.rrd",
            "detect.seg0.rrd",
            "detect.restart0.rrd",
            "detect.x.rrd",
            "detect.rrd.finalizing",
            "capture.rrd",
        ] {
            assert_eq!(parse_segment_name(other, "detect"), None, "{other}");
        }
    }

    fn write_recording(path: &Path, points: usize) {
        let rec = rerun::RecordingStreamBuilder::new("sgloc-test")
            .recording_id("finalize-test")
            .save(path)
            .unwrap();
        for i in 0..points {
            rec.set_time_sequence("frame", i as i64);
            rec.log("points", &rerun::Points2D::new([(i as f32, 1.0)]))
                .unwrap();
        }
        rec.flush_blocking().unwrap();
    }

    fn read_messages(path: &Path) -> usize {
        let mut n = 0;
        for message in DecoderApp::decode_lazy(BufReader::new(std::fs::File::open(path).unwrap())) {
            let _ = message.unwrap();
            n += 1;
        }
        n
    }

    #[test]
    fn a_whole_file_is_left_alone_and_a_torn_one_repaired() {
        let dir = std::env::temp_dir().join(format!("sgloc-finalize-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let whole = dir.join("whole.rrd");
        write_recording(&whole, 50);
        let bytes = std::fs::read(&whole).unwrap();
        assert_eq!(finalize(&whole).unwrap(), Finalized::Complete);
        assert_eq!(
            std::fs::read(&whole).unwrap(),
            bytes,
            "a whole file is not rewritten"
        );

        // As a kill leaves it: cut inside the last messages, no footer.
        let torn = dir.join("torn.rrd");
        std::fs::write(&torn, &bytes[..bytes.len() * 3 / 4]).unwrap();
        let messages_before =
            DecoderApp::decode_lazy(BufReader::new(std::fs::File::open(&torn).unwrap()))
                .take_while(Result::is_ok)
                .count();
        assert!(messages_before > 1, "the cut file still holds messages");
        match finalize(&torn).unwrap() {
            Finalized::Repaired {
                messages,
                dropped_bytes,
            } => {
                assert_eq!(messages as usize, messages_before);
                assert!(dropped_bytes > 0, "the cut tore a message");
            }
            other => panic!("a torn file must be repaired, got {other:?}"),
        }
        assert_eq!(
            read_messages(&torn),
            messages_before,
            "every whole message is kept"
        );
        assert_eq!(
            finalize(&torn).unwrap(),
            Finalized::Complete,
            "the repair has a footer"
        );
        assert!(!dir.join("torn.rrd.finalizing").exists());
        // Killed as it opened a segment: the recording's name only, no data.
        let empty = dir.join("empty.rrd");
        let first_message_end = {
            let mut d =
                DecoderApp::decode_lazy(BufReader::new(std::fs::File::open(&whole).unwrap()));
            let _ = d.next().unwrap().unwrap();
            d.num_bytes_processed() as usize
        };
        std::fs::write(&empty, &bytes[..first_message_end]).unwrap();
        assert_eq!(read_messages(&empty), 1);
        assert_eq!(finalize(&empty).unwrap(), Finalized::Empty);
        assert!(!empty.exists(), "an empty segment is removed");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_stage_segment_gets_its_footer() {
        let dir = std::env::temp_dir().join(format!("sgloc-segment-footer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("fuse.rrd");
        let rec = rerun::RecordingStreamBuilder::new("sgloc-test")
            .set_sinks((open_segment(&path).unwrap(),))
            .unwrap();
        for i in 0..20 {
            rec.set_time_sequence("frame", i);
            rec.log("points", &rerun::Points2D::new([(i as f32, 1.0)]))
                .unwrap();
        }
        rec.flush_blocking().unwrap();
        drop(rec);
        let messages = read_messages(&path);
        match finalize(&path).unwrap() {
            Finalized::Repaired {
                messages: kept,
                dropped_bytes: 0,
            } => assert_eq!(kept as usize, messages),
            other => panic!("a segment without a footer is finalized whole, got {other:?}"),
        }
        assert_eq!(finalize(&path).unwrap(), Finalized::Complete);
        assert_eq!(read_messages(&path), messages);
        let live = [("fuse".to_owned(), 0)];
        let none = std::collections::HashSet::new();
        assert!(
            closed_segments(&dir, &live, &none).is_empty(),
            "the segment a live attempt writes is left alone"
        );
        assert_eq!(closed_segments(&dir, &[], &none), vec![path.clone()]);
        std::fs::create_dir_all(dir.join("live")).unwrap();
        std::fs::write(writing_marker(&dir, "fuse", 0), "1").unwrap();
        assert_eq!(
            closed_segments(&dir, &live, &none),
            vec![path.clone()],
            "below the one it writes: closed"
        );
        assert!(
            closed_segments(&dir, &live, &[path].into_iter().collect()).is_empty(),
            "done once"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn recordings_sort_by_stage_attempt_and_segment() {
        let dir = std::env::temp_dir().join(format!("sgloc-segments-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for name in [
            "snap.rrd",
            "detect.seg10.rrd",
            "detect.restart1.rrd",
            "detect.seg2.rrd",
            "detect.rrd",
            "notes.txt",
        ] {
            std::fs::write(dir.join(name), b"").unwrap();
        }
        let names: Vec<String> = run_recordings(&dir)
            .unwrap()
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            [
                "detect.rrd",
                "detect.seg2.rrd",
                "detect.seg10.rrd",
                "detect.restart1.rrd",
                "snap.rrd"
            ]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
