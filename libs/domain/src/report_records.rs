//! The report's CSV records, `<run>/report/cycles.csv` and `<run>/report/guide_tubes.csv`: one
//! type per line, written by `sgloc report` and read back by this module wherever a Rust
//! program reads them. The header line is the contract (docs/design.md lists its columns); a
//! reader refuses any other header, and any line it cannot read, naming the file, the line and
//! the column. Tube names are the plant's text, quoted where they hold a comma or a quote.

use crate::positions::{ClawSource, Review, Tube};
use sgloc_geometry::csv;
use sgloc_geometry::tubesheet::TubeStatus;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub const CYCLES_FILE: &str = "cycles.csv";
pub const GUIDE_TUBES_FILE: &str = "guide_tubes.csv";

/// `guide_tubes.csv`'s columns: a tube-list tool's `row,column,cycle,guide,time_utc,flags`,
/// then the plant's name of the tube and what it is.
pub const GUIDE_TUBES_HEADER: [&str; 8] = [
    "row", "column", "cycle", "guide", "time_utc", "flags", "tube", "status",
];

/// `cycles.csv`'s columns before the claws' (then `claw{k}_tube,claw{k}_source,claw{k}_review`
/// for each claw, then [`CYCLES_TAIL`]).
pub const CYCLES_HEAD: [&str; 8] = [
    "cycle",
    "frame",
    "time_utc",
    "body_x_mm",
    "body_y_mm",
    "heading_deg",
    "pose_source",
    "check",
];
pub const CYCLES_TAIL: [&str; 5] = [
    "guide1_tube",
    "guide2_tube",
    "arm_inside_field",
    "verified",
    "sheet_disagreeing",
];

/// A line of a record that could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: line {line}: {message}", path.display())]
pub struct RecordError {
    pub path: PathBuf,
    pub line: usize,
    pub message: String,
}

/// One line of `guide_tubes.csv`: a tube a probe guide faced at a cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct GuideTubeRow {
    /// The sheet's own row and column.
    pub tube: Tube,
    pub cycle: u32,
    /// 1 or 2.
    pub guide: u8,
    pub time_utc: String,
    /// The cycle's review flags and what its pose lacked (`;`-separated in the file).
    pub flags: Vec<String>,
    /// The plant's name of the tube.
    pub label: String,
    /// What the guide faced; `None` is a cell off the sheet (`off_sheet`).
    pub status: Option<TubeStatus>,
}

/// A claw's three columns of `cycles.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleClaw {
    /// The plant's name of its tube; empty when the tube is not known.
    pub tube: String,
    pub source: ClawSource,
    pub review: Vec<Review>,
}

/// The body's pose in the sheet's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleBody {
    pub x_mm: f64,
    pub y_mm: f64,
    pub heading_deg: f64,
}

/// One line of `cycles.csv`: a completed crawl cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleRow {
    pub cycle: u32,
    /// The capture frame at which the cycle completed.
    pub frame: u64,
    pub time_utc: String,
    pub body: Option<CycleBody>,
    pub pose_source: String,
    pub check: String,
    /// One per claw column group; `None` where the cycle had fewer claws than the file.
    pub claws: Vec<Option<CycleClaw>>,
    /// The plant's names of the tubes the guides faced; empty when not known.
    pub guide_tubes: [String; 2],
    pub arm_inside_field: bool,
    pub verified: String,
    pub sheet_disagreeing: Vec<u32>,
}

fn claw_source_name(source: ClawSource) -> &'static str {
    match source {
        ClawSource::Vision => "vision",
        ClawSource::Kinematics => "kinematics",
        ClawSource::None => "none",
    }
}

fn list(items: impl IntoIterator<Item = impl AsRef<str>>) -> String {
    items
        .into_iter()
        .map(|s| s.as_ref().to_owned())
        .collect::<Vec<_>>()
        .join(";")
}

fn unlist(cell: &str) -> Vec<&str> {
    cell.split(';').filter(|s| !s.is_empty()).collect()
}

/// `guide_tubes.csv`'s text.
pub fn write_guide_tubes(rows: &[GuideTubeRow]) -> String {
    let mut out = csv::line(&GUIDE_TUBES_HEADER);
    out.push('\n');
    for r in rows {
        let status = r.status.map_or("off_sheet", TubeStatus::name);
        let fields = [
            r.tube[0].to_string(),
            r.tube[1].to_string(),
            r.cycle.to_string(),
            r.guide.to_string(),
            r.time_utc.clone(),
            list(&r.flags),
            r.label.clone(),
            status.to_owned(),
        ];
        let _ = writeln!(out, "{}", csv::line(&fields));
    }
    out
}

/// `cycles.csv`'s text, with as many claw column groups as the cycle with the most claws.
pub fn write_cycles(rows: &[CycleRow]) -> String {
    let claws = rows.iter().map(|r| r.claws.len()).max().unwrap_or(4).max(1);
    let mut out = csv::line(&cycles_header(claws));
    out.push('\n');
    for r in rows {
        let mut fields: Vec<String> =
            vec![r.cycle.to_string(), r.frame.to_string(), r.time_utc.clone()];
        match r.body {
            Some(b) => fields.extend([
                format!("{:.2}", b.x_mm),
                format!("{:.2}", b.y_mm),
                format!("{:.3}", b.heading_deg),
            ]),
            None => fields.extend([String::new(), String::new(), String::new()]),
        }
        fields.extend([r.pose_source.clone(), r.check.clone()]);
        for k in 0..claws {
            match r.claws.get(k).and_then(Option::as_ref) {
                Some(c) => fields.extend([
                    c.tube.clone(),
                    claw_source_name(c.source).to_owned(),
                    list(c.review.iter().map(|r| r.name())),
                ]),
                None => fields.extend([String::new(), String::new(), String::new()]),
            }
        }
        fields.extend([
            r.guide_tubes[0].clone(),
            r.guide_tubes[1].clone(),
            r.arm_inside_field.to_string(),
            r.verified.clone(),
            list(r.sheet_disagreeing.iter().map(u32::to_string)),
        ]);
        let _ = writeln!(out, "{}", csv::line(&fields));
    }
    out
}

fn cycles_header(claws: usize) -> Vec<String> {
    let mut header: Vec<String> = CYCLES_HEAD.iter().map(|s| (*s).to_owned()).collect();
    for k in 1..=claws {
        header.extend([
            format!("claw{k}_tube"),
            format!("claw{k}_source"),
            format!("claw{k}_review"),
        ]);
    }
    header.extend(CYCLES_TAIL.iter().map(|s| (*s).to_owned()));
    header
}

/// The lines of a record after its header (checked by `header_ok`), each split into fields
/// and read by `row` (given the header and the fields); a refusal names the line.
fn read_rows<T>(
    path: &Path,
    header_ok: impl FnOnce(&[String]) -> Result<(), String>,
    row: impl Fn(&[String], &[String]) -> Result<T, String>,
) -> Result<Vec<T>, RecordError> {
    let error = |line: usize, message: String| RecordError {
        path: path.to_owned(),
        line,
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| error(0, format!("cannot read: {e}")))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, first) = lines
        .next()
        .ok_or_else(|| error(1, "empty: no header line".into()))?;
    let header = csv::split(first).map_err(|e| error(1, e.to_string()))?;
    header_ok(&header).map_err(|e| error(1, e))?;
    let mut rows = Vec::new();
    for (k, line) in lines {
        let fields = csv::split(line).map_err(|e| error(k + 1, e.to_string()))?;
        if fields.len() != header.len() {
            return Err(error(
                k + 1,
                format!("{} fields, the header has {}", fields.len(), header.len()),
            ));
        }
        rows.push(row(&header, &fields).map_err(|e| error(k + 1, e))?);
    }
    Ok(rows)
}

fn wrong_header(expected: &[String], found: &[String]) -> String {
    format!(
        "the header is `{}`, this sgloc reads `{}` (a record of another version?)",
        found.join(","),
        expected.join(",")
    )
}

/// A field of a line, parsed, or the column named in the error.
fn parse<T: std::str::FromStr>(
    fields: &[String],
    header: &[String],
    i: usize,
) -> Result<T, String> {
    fields[i]
        .parse()
        .map_err(|_| format!("{}: `{}` cannot be read", header[i], fields[i]))
}

fn by_name<T: Copy>(
    all: &[T],
    name: impl Fn(T) -> &'static str,
    cell: &str,
    column: &str,
) -> Result<T, String> {
    all.iter()
        .copied()
        .find(|v| name(*v) == cell)
        .ok_or_else(|| {
            let names: Vec<&str> = all.iter().map(|v| name(*v)).collect();
            format!("{column}: `{cell}` is none of {}", names.join(", "))
        })
}

pub fn read_guide_tubes(path: &Path) -> Result<Vec<GuideTubeRow>, RecordError> {
    let expected: Vec<String> = GUIDE_TUBES_HEADER.iter().map(|s| (*s).to_owned()).collect();
    read_rows(
        path,
        |h| {
            (h == expected.as_slice())
                .then_some(())
                .ok_or_else(|| wrong_header(&expected, h))
        },
        |header, f| {
            let status = match f[7].as_str() {
                "off_sheet" => None,
                cell => Some(by_name(&TubeStatus::ALL, TubeStatus::name, cell, "status")?),
            };
            Ok(GuideTubeRow {
                tube: [parse(f, header, 0)?, parse(f, header, 1)?],
                cycle: parse(f, header, 2)?,
                guide: parse(f, header, 3)?,
                time_utc: f[4].clone(),
                flags: unlist(&f[5]).into_iter().map(str::to_owned).collect(),
                label: f[6].clone(),
                status,
            })
        },
    )
}

pub fn read_cycles(path: &Path) -> Result<Vec<CycleRow>, RecordError> {
    let sources = [ClawSource::Vision, ClawSource::Kinematics, ClawSource::None];
    let claw_columns = |h: &[String]| {
        h.len()
            .saturating_sub(CYCLES_HEAD.len() + CYCLES_TAIL.len())
    };
    read_rows(
        path,
        |h| {
            let groups = claw_columns(h);
            let expected = cycles_header((groups / 3).max(1));
            (groups % 3 == 0 && h == expected.as_slice())
                .then_some(())
                .ok_or_else(|| wrong_header(&expected, h))
        },
        |header, f| {
            let claws = claw_columns(header) / 3;
            let body = if f[3].is_empty() && f[4].is_empty() && f[5].is_empty() {
                None
            } else {
                Some(CycleBody {
                    x_mm: parse(f, header, 3)?,
                    y_mm: parse(f, header, 4)?,
                    heading_deg: parse(f, header, 5)?,
                })
            };
            let mut claw_cells = Vec::with_capacity(claws);
            for k in 0..claws {
                let i = CYCLES_HEAD.len() + 3 * k;
                if f[i].is_empty() && f[i + 1].is_empty() && f[i + 2].is_empty() {
                    claw_cells.push(None);
                    continue;
                }
                let review = unlist(&f[i + 2])
                    .into_iter()
                    .map(|cell| by_name(&Review::ALL, Review::name, cell, &header[i + 2]))
                    .collect::<Result<_, _>>()?;
                claw_cells.push(Some(CycleClaw {
                    tube: f[i].clone(),
                    source: by_name(&sources, claw_source_name, &f[i + 1], &header[i + 1])?,
                    review,
                }));
            }
            let t = CYCLES_HEAD.len() + 3 * claws;
            let disagreeing = unlist(&f[t + 4])
                .into_iter()
                .map(|c| {
                    c.parse()
                        .map_err(|_| format!("{}: `{c}` is not a claw", header[t + 4]))
                })
                .collect::<Result<_, _>>()?;
            Ok(CycleRow {
                cycle: parse(f, header, 0)?,
                frame: parse(f, header, 1)?,
                time_utc: f[2].clone(),
                body,
                pose_source: f[6].clone(),
                check: f[7].clone(),
                claws: claw_cells,
                guide_tubes: [f[t].clone(), f[t + 1].clone()],
                arm_inside_field: parse(f, header, t + 2)?,
                verified: f[t + 3].clone(),
                sheet_disagreeing: disagreeing,
            })
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str, text: &str) -> PathBuf {
        let path = std::env::temp_dir().join(format!("sgloc-{name}-{}.csv", std::process::id()));
        std::fs::write(&path, text).unwrap();
        path
    }

    fn cycle(claws: usize) -> CycleRow {
        CycleRow {
            cycle: 3,
            frame: 412,
            time_utc: "2026-12-17T16:39:43.250Z".into(),
            body: Some(CycleBody {
                x_mm: 1012.25,
                y_mm: -37.5,
                heading_deg: 0.125,
            }),
            pose_source: "vision+kinematics".into(),
            check: "corrected".into(),
            claws: (0..claws)
                .map(|k| {
                    (k != 2).then(|| CycleClaw {
                        tube: format!("R{k}, C60 \"HL\""),
                        source: if k == 1 {
                            ClawSource::Kinematics
                        } else {
                            ClawSource::Vision
                        },
                        review: if k == 0 {
                            vec![Review::Corrected, Review::NeedsReview]
                        } else {
                            Vec::new()
                        },
                    })
                })
                .collect(),
            guide_tubes: ["R38C40 HL".into(), String::new()],
            arm_inside_field: true,
            verified: "disagree".into(),
            sheet_disagreeing: vec![1, 4],
        }
    }

    #[test]
    fn cycles_read_back_as_written_names_with_commas_too() {
        let rows = vec![
            cycle(4),
            CycleRow {
                body: None,
                ..cycle(3)
            },
        ];
        let text = write_cycles(&rows);
        assert!(text.starts_with("cycle,frame,time_utc,body_x_mm,body_y_mm,heading_deg,pose_source,check,claw1_tube,claw1_source,claw1_review,"), "{text}");
        let path = scratch("cycles", &text);
        let back = read_cycles(&path);
        let _ = std::fs::remove_file(&path);
        let mut expected = rows;
        // The shorter cycle reads back with the file's four claw groups, the last empty.
        expected[1].claws.push(None);
        assert_eq!(back.unwrap(), expected);
    }

    #[test]
    fn guide_tubes_read_back_as_written() {
        let rows = vec![
            GuideTubeRow {
                tube: [38, 40],
                cycle: 2,
                guide: 1,
                time_utc: "2026-12-17T16:39:43.250Z".into(),
                flags: vec!["corrected".into(), "needs_review".into()],
                label: "38,40 \"CL\"".into(),
                status: Some(TubeStatus::Plugged),
            },
            GuideTubeRow {
                tube: [-1, 500],
                cycle: 2,
                guide: 2,
                time_utc: "2026-12-17T16:39:43.250Z".into(),
                flags: Vec::new(),
                label: "R-1C500 (off the sheet)".into(),
                status: None,
            },
        ];
        let text = write_guide_tubes(&rows);
        assert!(text.starts_with("row,column,cycle,guide,time_utc,flags,tube,status\n"));
        let path = scratch("guides", &text);
        let back = read_guide_tubes(&path);
        let _ = std::fs::remove_file(&path);
        assert_eq!(back.unwrap(), rows);
    }

    #[test]
    fn another_header_or_a_bad_cell_is_refused_by_file_line_and_column() {
        for (text, line, words) in [
            ("row,column,cycle,guide,time_utc,flags\n1,2,3,1,t,\n", 1, "the header is"),
            (
                "row,column,cycle,guide,time_utc,flags,tube,status\n1,2,3,1,t,,R1C2,melted\n",
                2,
                "status: `melted` is none of in_service",
            ),
            (
                "row,column,cycle,guide,time_utc,flags,tube,status\n1,2,3,1,t,,R1C2,plugged\nx,2,3,1,t,,R1C2,plugged\n",
                3,
                "row: `x`",
            ),
            (
                "row,column,cycle,guide,time_utc,flags,tube,status\n1,2,3,1,t,\"R1C2,plugged\n",
                2,
                "never closes",
            ),
            (
                "row,column,cycle,guide,time_utc,flags,tube,status\n1,2,3,1,t,R1C2,plugged\n",
                2,
                "7 fields, the header has 8",
            ),
        ] {
            let path = scratch("bad-guides", text);
            let e = read_guide_tubes(&path).unwrap_err();
            let _ = std::fs::remove_file(&path);
            assert_eq!((e.path.clone(), e.line), (path.clone(), line), "{e}");
            assert!(e.to_string().contains(words), "{e}");
            assert!(e.to_string().contains(&*path.to_string_lossy()), "{e}");
        }
        let mut text = write_cycles(&[cycle(4)]);
        text = text.replacen(",kinematics,", ",legs,", 1);
        let path = scratch("bad-cycles", &text);
        let e = read_cycles(&path).unwrap_err();
        let _ = std::fs::remove_file(&path);
        assert!(
            e.line == 2
                && e.to_string()
                    .contains("claw2_source: `legs` is none of vision"),
            "{e}"
        );
    }
}
