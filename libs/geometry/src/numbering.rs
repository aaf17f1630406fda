//! The plant's tube numbering: how a person writes a tube (`R41C37`, `R3C60 HL`, `45-112`).
//!
//! The sheet numbers its cells one way (a lattice's rows and columns, or the tube map's own
//! numbers): that is the tube's identity inside sgloc and on every message. The plant's
//! numbering is a view of it, declared in `[site] numbering`: which of the sheet's axes is
//! the plant's row, where row 1 and column 1 are and which way they count, the leg of each
//! side of the divider lane, and the text a tube is written as. Every output a person reads
//! writes tubes through [`TubeNames`], and every tube a person types is read back through it.

use crate::tubesheet::{TubeId, TubeSheet, TubeStatus};
use crate::GeometryError;
use serde::Deserialize;
use std::collections::HashMap;

/// How the plant counts one axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Count {
    /// The sheet's own numbers (a lattice's rows or columns, or the map's).
    #[default]
    Sheet,
    /// `first` is the field's lowest sheet number on this axis, counting up with it.
    Ascending,
    /// `first` is the field's highest sheet number on this axis, counting down with it.
    Descending,
    /// Rows only: `first` is each column's tube nearest the divider lane, on each leg,
    /// counting away from the lane (the two ends of a U-tube share their row and column).
    FromLane,
}

/// Which of the sheet's numbers is the plant's row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RowAxis {
    /// The plant's row is the sheet's row (Hualong One's: along a column, across the lane).
    #[default]
    Row,
    /// The plant's row is the sheet's column, and its column the sheet's row.
    Column,
}

/// The names of the two legs: the side of the divider lane towards the sheet's +y, and the
/// other side.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Legs {
    pub above_lane: String,
    pub below_lane: String,
}

/// `[site] numbering`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Numbering {
    /// The text of a tube: `{row}`, `{col}` and `{leg}` are replaced (`R{row}C{col} {leg}`).
    pub format: String,
    pub row_axis: RowAxis,
    pub rows: Count,
    pub first_row: i32,
    pub columns: Count,
    pub first_col: i32,
    /// Names of the legs (needed by `{leg}` and by `rows = "from_lane"`).
    pub legs: Option<Legs>,
}

impl Default for Numbering {
    /// The sheet's own numbers, written `R{row}C{col}` (how sgloc wrote every tube before a
    /// site could say otherwise, and Hualong One's numbering).
    fn default() -> Self {
        Self {
            format: "R{row}C{col}".into(),
            row_axis: RowAxis::Row,
            rows: Count::Sheet,
            first_row: 1,
            columns: Count::Sheet,
            first_col: 1,
            legs: None,
        }
    }
}

/// A tube as the plant writes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlantTube {
    pub row: i32,
    pub col: i32,
    /// Empty when the site names no legs.
    pub leg: String,
    pub text: String,
}

/// Every tube of a sheet under a plant's numbering, both ways.
#[derive(Debug, Clone)]
pub struct TubeNames {
    numbering: Numbering,
    by_id: HashMap<TubeId, PlantTube>,
    /// Normalised text (see [`normalise`]) to the sheet's tube.
    by_text: HashMap<String, TubeId>,
}

/// Case and spacing do not matter when a person types a tube (`r3c60 hl` is `R3C60 HL`).
fn normalise(text: &str) -> String {
    text.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_ascii_uppercase()
}

impl TubeNames {
    /// The sheet's numbers as they are, written `R{row}C{col}`.
    pub fn sheet_numbers(sheet: &TubeSheet) -> Self {
        Self::new(sheet, &Numbering::default()).expect("the sheet's own numbers are one to a tube")
    }

    /// Refused, naming the field, when the numbering cannot be applied to this sheet (legs
    /// without a divider lane, a format without `{row}` or `{col}`) or writes two cells the
    /// same.
    pub fn new(sheet: &TubeSheet, numbering: &Numbering) -> Result<Self, GeometryError> {
        let invalid =
            |field: &str, msg: String| GeometryError::Invalid(format!("numbering.{field}: {msg}"));
        for needed in ["{row}", "{col}"] {
            if !numbering.format.contains(needed) {
                return Err(invalid(
                    "format",
                    format!("`{}` has no {needed}", numbering.format),
                ));
            }
        }
        // A name is one field of the run's CSV records and one line of a REVIEW message.
        let texts = std::iter::once(("format", &numbering.format)).chain(
            numbering.legs.iter().flat_map(|l| {
                [
                    ("legs.above_lane", &l.above_lane),
                    ("legs.below_lane", &l.below_lane),
                ]
            }),
        );
        for (field, text) in texts {
            if text.chars().any(char::is_control) {
                return Err(invalid(
                    field,
                    format!("{text:?} holds a line break or control character"),
                ));
            }
        }
        if numbering.columns == Count::FromLane {
            return Err(invalid("columns", "`from_lane` counts rows only".into()));
        }
        let needs_legs = numbering.format.contains("{leg}") || numbering.rows == Count::FromLane;
        let lane_y_mm = sheet
            .lattice()
            .and_then(|l| l.outline)
            .filter(|o| o.lane_half_width_mm > 0.0)
            .map(|o| o.lane_y_mm);
        let legs = match (&numbering.legs, needs_legs) {
            (Some(legs), _) => {
                if lane_y_mm.is_none() {
                    return Err(invalid("legs", "the sheet has no divider lane to tell its legs apart (give its lattice's outline)".into()));
                }
                Some(legs)
            }
            (None, true) => {
                return Err(invalid(
                    "legs",
                    "`{leg}` and `rows = \"from_lane\"` need the legs' names".into(),
                ))
            }
            (None, false) => None,
        };
        let tubes: Vec<_> = sheet
            .tubes()
            .into_iter()
            .filter(|t| t.status != TubeStatus::NoTube)
            .collect();
        // (row, column) on the plant's axes, before counting, and the side of the lane.
        let axes = |id: TubeId| match numbering.row_axis {
            RowAxis::Row => (id.row, id.col),
            RowAxis::Column => (id.col, id.row),
        };
        let above = |y: f64| lane_y_mm.is_none_or(|lane| y >= lane);
        let (mut row_range, mut col_range) = ((i32::MAX, i32::MIN), (i32::MAX, i32::MIN));
        // The sheet row nearest the lane in each (side, column).
        let mut nearest: HashMap<(bool, i32), (f64, i32)> = HashMap::new();
        for t in &tubes {
            let (r, c) = axes(t.id);
            row_range = (row_range.0.min(r), row_range.1.max(r));
            col_range = (col_range.0.min(c), col_range.1.max(c));
            if let Some(lane) = lane_y_mm {
                let d = (t.centre_mm.y - lane).abs();
                let e = nearest.entry((above(t.centre_mm.y), c)).or_insert((d, r));
                if d < e.0 {
                    *e = (d, r);
                }
            }
        }
        let count = |rule: Count, n: i32, first: i32, range: (i32, i32)| match rule {
            Count::Sheet => n,
            Count::Ascending => first + (n - range.0),
            Count::Descending => first + (range.1 - n),
            Count::FromLane => unreachable!("handled with the lane"),
        };
        let mut by_id = HashMap::with_capacity(tubes.len());
        let mut by_text: HashMap<String, TubeId> = HashMap::with_capacity(tubes.len());
        for t in &tubes {
            let (r, c) = axes(t.id);
            let side = above(t.centre_mm.y);
            let row = match numbering.rows {
                Count::FromLane => numbering.first_row + (r - nearest[&(side, c)].1).abs(),
                rule => count(rule, r, numbering.first_row, row_range),
            };
            let col = count(numbering.columns, c, numbering.first_col, col_range);
            let leg = legs.map_or(String::new(), |l| {
                if side {
                    l.above_lane.clone()
                } else {
                    l.below_lane.clone()
                }
            });
            let text = numbering
                .format
                .replace("{row}", &row.to_string())
                .replace("{col}", &col.to_string())
                .replace("{leg}", &leg);
            let text = text.trim().to_owned();
            if let Some(other) = by_text.insert(normalise(&text), t.id) {
                return Err(GeometryError::Invalid(format!(
                    "numbering: cells {other} and {} of the sheet would both be written `{text}` (does the format need {{leg}}?)",
                    t.id
                )));
            }
            by_id.insert(
                t.id,
                PlantTube {
                    row,
                    col,
                    leg,
                    text,
                },
            );
        }
        Ok(Self {
            numbering: numbering.clone(),
            by_id,
            by_text,
        })
    }

    /// Names read back from a record that wrote them (a run's `tube_sheet.csv`), one per cell.
    pub fn from_plant(
        numbering: Numbering,
        tubes: impl IntoIterator<Item = (TubeId, PlantTube)>,
    ) -> Result<Self, GeometryError> {
        let mut by_id = HashMap::new();
        let mut by_text = HashMap::new();
        for (id, plant) in tubes {
            if let Some(other) = by_text.insert(normalise(&plant.text), id) {
                return Err(GeometryError::Invalid(format!(
                    "cells {other} and {id} are both written `{}`",
                    plant.text
                )));
            }
            by_id.insert(id, plant);
        }
        Ok(Self {
            numbering,
            by_id,
            by_text,
        })
    }

    pub fn numbering(&self) -> &Numbering {
        &self.numbering
    }

    /// The plant's name of a cell of the sheet, `None` for one off the sheet.
    pub fn plant(&self, id: TubeId) -> Option<&PlantTube> {
        self.by_id.get(&id)
    }

    /// How a person reads the tube: the plant's text, or for a cell off the sheet (a damaged
    /// estimate) the sheet's numbers with a mark that it is not a tube.
    pub fn label(&self, id: TubeId) -> String {
        self.by_id
            .get(&id)
            .map_or_else(|| format!("{id} (off the sheet)"), |p| p.text.clone())
    }

    /// A tube as a person typed it, in the plant's numbering. Refused, with an example of the
    /// format, when no tube of the sheet is written so.
    pub fn parse(&self, text: &str) -> Result<TubeId, GeometryError> {
        self.by_text.get(&normalise(text)).copied().ok_or_else(|| {
            let example = self.by_id.values().min_by_key(|p| (p.row, p.col, p.leg.clone())).map(|p| p.text.clone()).unwrap_or_default();
            GeometryError::Invalid(format!(
                "`{text}` is no tube of this sheet in the plant's numbering (`{}`, such as `{example}`)",
                self.numbering.format
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tubesheet::{hualong_one, Lattice, Outline, PitchKind};

    fn square() -> TubeSheet {
        TubeSheet::Lattice(Lattice {
            kind: PitchKind::Square,
            pitch_mm: 24.89,
            origin_mm: [0.0, 0.0],
            orientation_deg: 0.0,
            first_row: 0,
            first_col: 0,
            outline: Some(Outline {
                centre_mm: [0.0, 0.0],
                radius_mm: 500.0,
                lane_y_mm: 0.0,
                lane_half_width_mm: 30.0,
            }),
            excluded: Default::default(),
        })
    }

    fn legs() -> Option<Legs> {
        Some(Legs {
            above_lane: "HL".into(),
            below_lane: "CL".into(),
        })
    }

    #[test]
    fn the_default_writes_the_sheets_own_numbers() {
        let sheet = TubeSheet::Lattice(hualong_one());
        let names = TubeNames::sheet_numbers(&sheet);
        let id = TubeId { row: 41, col: 37 };
        assert_eq!(names.label(id), "R41C37");
        assert_eq!(names.parse(" r41c37 ").unwrap(), id);
        assert!(names
            .label(TubeId { row: 900, col: 2 })
            .contains("off the sheet"));
        let e = names.parse("R41 C37").unwrap_err().to_string();
        assert!(e.contains("R{row}C{col}") && e.contains("such as"), "{e}");
    }

    /// Rows from the lane on both legs: the U-tube's two ends share row and column and differ
    /// by leg, on a square sheet and on a triangular one (whose odd columns sit half a pitch
    /// off, so the rows nearest the lane differ from column to column).
    #[test]
    fn rows_from_the_lane_name_both_ends_of_a_u_tube_alike() {
        for sheet in [square(), TubeSheet::Lattice(hualong_one())] {
            let numbering = Numbering {
                format: "R{row}C{col} {leg}".into(),
                rows: Count::FromLane,
                columns: Count::Ascending,
                legs: legs(),
                ..Numbering::default()
            };
            let names = TubeNames::new(&sheet, &numbering).unwrap();
            let tubes = sheet.tubes();
            let mut checked = 0;
            for t in &tubes {
                let p = names.plant(t.id).unwrap();
                // Its mirror across the lane (y = 0 on both sheets) is the other end.
                let mirror = tubes.iter().find(|m| {
                    (m.centre_mm.x - t.centre_mm.x).abs() < 1e-6
                        && (m.centre_mm.y + t.centre_mm.y).abs() < 1e-6
                });
                if let Some(m) = mirror {
                    let q = names.plant(m.id).unwrap();
                    assert_eq!((p.row, p.col), (q.row, q.col), "{} and {}", p.text, q.text);
                    assert_ne!(p.leg, q.leg);
                    checked += 1;
                }
                assert!(p.row >= 1 && p.col >= 1, "{}", p.text);
                assert_eq!(names.parse(&p.text.to_lowercase()).unwrap(), t.id);
            }
            assert!(checked > tubes.len() / 2, "{checked} of {}", tubes.len());
            // Row 1 is next to the lane: its tubes are the nearest the lane of their column.
            let row1 = tubes
                .iter()
                .filter(|t| names.plant(t.id).unwrap().row == 1)
                .map(|t| t.centre_mm.y.abs())
                .fold(0.0, f64::max);
            let lane = sheet.lattice().unwrap().outline.unwrap().lane_half_width_mm;
            assert!(row1 < lane + sheet.pitch_mm(), "{row1}");
        }
    }

    #[test]
    fn descending_columns_and_swapped_axes_count_from_the_far_edge() {
        let sheet = square();
        let numbering = Numbering {
            format: "{row}-{col}".into(),
            row_axis: RowAxis::Column,
            rows: Count::Descending,
            columns: Count::Ascending,
            ..Numbering::default()
        };
        let names = TubeNames::new(&sheet, &numbering).unwrap();
        let tubes = sheet.tubes();
        let max_col = tubes.iter().map(|t| t.id.col).max().unwrap();
        let min_row = tubes.iter().map(|t| t.id.row).min().unwrap();
        let t = tubes.iter().find(|t| t.id.col == max_col).unwrap();
        let p = names.plant(t.id).unwrap();
        assert_eq!(
            p.row, 1,
            "the sheet's last column is the plant's row 1: {}",
            p.text
        );
        assert_eq!(p.col, 1 + t.id.row - min_row);
        assert_eq!(p.text, format!("{}-{}", p.row, p.col));
    }

    #[test]
    fn a_numbering_that_cannot_apply_is_refused_naming_its_field() {
        let hualong = TubeSheet::Lattice(hualong_one());
        let no_lane = TubeSheet::Lattice(Lattice {
            outline: None,
            ..hualong_one()
        });
        for (sheet, numbering, field) in [
            (
                &hualong,
                Numbering {
                    format: "R{row}".into(),
                    ..Numbering::default()
                },
                "numbering.format",
            ),
            (
                &hualong,
                Numbering {
                    format: "R{row}C{col} {leg}".into(),
                    ..Numbering::default()
                },
                "numbering.legs",
            ),
            (
                &no_lane,
                Numbering {
                    legs: legs(),
                    ..Numbering::default()
                },
                "numbering.legs",
            ),
            (
                &hualong,
                Numbering {
                    columns: Count::FromLane,
                    ..Numbering::default()
                },
                "numbering.columns",
            ),
            (
                &hualong,
                Numbering {
                    format: "R{row}\nC{col}".into(),
                    ..Numbering::default()
                },
                "numbering.format",
            ),
            (
                &hualong,
                Numbering {
                    format: "R{row}C{col} {leg}".into(),
                    legs: Some(Legs {
                        above_lane: "HL".into(),
                        below_lane: "C\tL".into(),
                    }),
                    ..Numbering::default()
                },
                "numbering.legs.below_lane",
            ),
            // Rows from the lane without the leg in the text: both ends written the same.
            (
                &hualong,
                Numbering {
                    rows: Count::FromLane,
                    legs: legs(),
                    ..Numbering::default()
                },
                "both be written",
            ),
        ] {
            let e = TubeNames::new(sheet, &numbering).unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
    }
}
