//! The tube-sheet map the operator reads: every tube coloured by what happened to it, the
//! robot's claws and probe guides now, and the path it took. One model, logged live by the
//! fuse stage and drawn into the session's report (`sgloc report`).
//!
//! **Seen from below**, as the operator and the chamber's camera see the sheet: the sheet's
//! +y axis points up the page and its +x axis to the *left* (the top view mirrored). Rows run
//! up the page, columns right to left. [`from_below`] is that projection; everything on the
//! map goes through it.
//!
//! A tube's category, the first that applies: `doubt` (a claw stood there with a review flag,
//! or a guide faced it from such a position; a claw the two witnesses put in different tubes
//! is flagged so), `faced` (a probe guide faced it), `visited` (a claw stood in it at a
//! completed cycle and the tube sheet's witness put it there too), `unwitnessed` (a claw stood
//! in it, and the sheet could not say), `plugged` (the tube map says so), `in_service`.

use crate::positions::{Position, Tube};
use sgloc_geometry::csv;
use sgloc_geometry::numbering::{Numbering, PlantTube, TubeNames};
use sgloc_geometry::tubesheet::TubeStatus;
use sgloc_geometry::{TubeId, TubeSheet};
use std::collections::{BTreeMap, BTreeSet, HashMap};

/// Map coordinates (mm) of a sheet point `(x, y)`: the sheet seen from below.
pub fn from_below(x_mm: f64, y_mm: f64) -> [f64; 2] {
    [-x_mm, y_mm]
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Category {
    InService,
    Plugged,
    Sleeved,
    TieRod,
    Unwitnessed,
    Visited,
    Faced,
    Doubt,
}

impl Category {
    pub const ALL: [Category; 8] = [
        Category::InService,
        Category::Plugged,
        Category::Sleeved,
        Category::TieRod,
        Category::Unwitnessed,
        Category::Visited,
        Category::Faced,
        Category::Doubt,
    ];

    /// The categories a sheet's cells have before any cycle (drawn once).
    pub const STATIC: [Category; 4] = [
        Category::InService,
        Category::Plugged,
        Category::Sleeved,
        Category::TieRod,
    ];

    fn of_status(status: TubeStatus) -> Category {
        match status {
            TubeStatus::InService => Category::InService,
            TubeStatus::Plugged | TubeStatus::Unusable => Category::Plugged,
            TubeStatus::Sleeved => Category::Sleeved,
            // Not drawn (the map leaves them out); a rod's colour if one is asked for.
            TubeStatus::TieRod | TubeStatus::NoTube => Category::TieRod,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Category::InService => "in_service",
            Category::Plugged => "plugged",
            Category::Sleeved => "sleeved",
            Category::TieRod => "tie_rod",
            Category::Unwitnessed => "unwitnessed",
            Category::Visited => "visited",
            Category::Faced => "faced",
            Category::Doubt => "doubt",
        }
    }

    /// What the legend says.
    pub fn label(self) -> &'static str {
        match self {
            Category::InService => "in service",
            Category::Plugged => "plugged (or not to be used)",
            Category::Sleeved => "sleeved",
            Category::TieRod => "tie rod or stay rod",
            Category::Unwitnessed => "a claw stood in it (the sheet could not confirm)",
            Category::Visited => "a claw stood in it, confirmed by the sheet",
            Category::Faced => "a probe guide faced it",
            Category::Doubt => "in doubt (flagged for review)",
        }
    }

    /// RGB, the same in the viewer and the report.
    pub fn rgb(self) -> [u8; 3] {
        match self {
            Category::InService => [205, 208, 214],
            Category::Plugged => [40, 40, 40],
            Category::Sleeved => [120, 200, 215],
            Category::TieRod => [150, 95, 45],
            Category::Unwitnessed => [150, 110, 200],
            Category::Visited => [60, 120, 225],
            Category::Faced => [30, 160, 70],
            Category::Doubt => [225, 60, 40],
        }
    }
}

/// Colours of what is drawn over the tubes.
pub const PATH_RGB: [u8; 3] = [250, 150, 20];
pub const CLAW_RGB: [u8; 3] = [20, 60, 170];
pub const GUIDE_RGB: [u8; 3] = [240, 200, 0];

pub struct SheetMap {
    pub pitch_mm: f64,
    /// Every cell with a tube or a rod: (tube, centre on the sheet, status).
    pub tubes: Vec<(Tube, [f64; 2], TubeStatus)>,
    /// The plant's names of the tubes.
    pub names: TubeNames,
    centres: HashMap<Tube, [f64; 2]>,
    statuses: HashMap<Tube, TubeStatus>,
    visited: BTreeSet<Tube>,
    /// Tubes a claw stood in that the sheet's witness put it in too.
    witnessed: BTreeSet<Tube>,
    /// The cycles at which a guide faced the tube.
    faced: BTreeMap<Tube, Vec<u32>>,
    doubt: BTreeSet<Tube>,
    /// The body's centre at each completed cycle (sheet mm).
    pub path_mm: Vec<[f64; 2]>,
    /// The last cycle's record.
    pub last: Option<Position>,
    pub cycles: usize,
}

impl SheetMap {
    /// The map with the sheet's own numbers.
    pub fn new(sheet: &TubeSheet) -> Self {
        Self::named(sheet, TubeNames::sheet_numbers(sheet))
    }

    /// The map with the plant's names of the tubes.
    pub fn named(sheet: &TubeSheet, names: TubeNames) -> Self {
        let tubes: Vec<(Tube, [f64; 2], TubeStatus)> = sheet
            .tubes()
            .into_iter()
            .filter(|t| t.status != TubeStatus::NoTube)
            .map(|t| {
                (
                    [t.id.row, t.id.col],
                    [t.centre_mm.x, t.centre_mm.y],
                    t.status,
                )
            })
            .collect();
        let centres = tubes.iter().map(|(id, c, _)| (*id, *c)).collect();
        let statuses = tubes.iter().map(|(id, _, s)| (*id, *s)).collect();
        Self {
            statuses,
            pitch_mm: sheet.pitch_mm(),
            tubes,
            names,
            centres,
            visited: BTreeSet::new(),
            witnessed: BTreeSet::new(),
            faced: BTreeMap::new(),
            doubt: BTreeSet::new(),
            path_mm: Vec::new(),
            last: None,
            cycles: 0,
        }
    }

    /// A completed cycle's record.
    pub fn add(&mut self, p: &Position) {
        let doubtful = p.claws.iter().any(|c| !c.review.is_empty());
        for c in &p.claws {
            if let Some(tube) = c.tube {
                self.visited.insert(tube);
                if c.sheet_tube == Some(tube) {
                    self.witnessed.insert(tube);
                }
                if !c.review.is_empty() {
                    self.doubt.insert(tube);
                }
            }
        }
        if let Some(guides) = p.guide_tubes {
            for tube in guides {
                self.faced.entry(tube).or_default().push(p.cycle);
                if doubtful {
                    self.doubt.insert(tube);
                }
            }
        }
        if let Some(b) = &p.body {
            self.path_mm.push([b.x_mm, b.y_mm]);
        }
        self.cycles += 1;
        self.last = Some(p.clone());
    }

    /// How a person reads a tube of the map.
    pub fn label(&self, tube: &Tube) -> String {
        self.names.label(TubeId {
            row: tube[0],
            col: tube[1],
        })
    }

    pub fn category(&self, tube: &Tube, status: TubeStatus) -> Category {
        if self.doubt.contains(tube) {
            Category::Doubt
        } else if self.faced.contains_key(tube) {
            Category::Faced
        } else if self.witnessed.contains(tube) {
            Category::Visited
        } else if self.visited.contains(tube) {
            Category::Unwitnessed
        } else {
            Category::of_status(status)
        }
    }

    /// The smallest distance between two columns' centres along the sheet's x (√3/2 of the
    /// pitch on a triangular lattice), from the tubes themselves.
    pub fn column_spacing_mm(&self) -> f64 {
        let mut xs: BTreeMap<i32, f64> = BTreeMap::new();
        for ([_, col], c, _) in &self.tubes {
            xs.entry(*col).or_insert(c[0]);
        }
        let spacing = xs
            .values()
            .zip(xs.values().skip(1))
            .map(|(a, b)| (b - a).abs())
            .filter(|d| *d > 1e-6)
            .fold(f64::INFINITY, f64::min);
        if spacing.is_finite() {
            spacing
        } else {
            self.pitch_mm
        }
    }

    /// What the sheet has at a tube (`None`: no tube of the sheet).
    pub fn status(&self, tube: &Tube) -> Option<TubeStatus> {
        self.statuses.get(tube).copied()
    }

    pub fn centre(&self, tube: &Tube) -> Option<[f64; 2]> {
        self.centres.get(tube).copied()
    }

    /// The tubes of each category, in the sheet's order.
    pub fn by_category(&self) -> BTreeMap<Category, Vec<(Tube, [f64; 2])>> {
        let mut out: BTreeMap<Category, Vec<(Tube, [f64; 2])>> = BTreeMap::new();
        for (tube, centre, status) in &self.tubes {
            out.entry(self.category(tube, *status))
                .or_default()
                .push((*tube, *centre));
        }
        out
    }

    pub fn count(&self, category: Category) -> usize {
        self.tubes
            .iter()
            .filter(|(t, _, p)| self.category(t, *p) == category)
            .count()
    }

    /// Row and column labels in the plant's numbering: (text, sheet point) every `every` rows
    /// and columns, rows at the sheet's right edge as seen from below (its smallest x), with
    /// their leg where the plant names legs, columns below the lowest tube.
    pub fn labels(&self, every: i32) -> Vec<(String, [f64; 2])> {
        let mut rows: BTreeMap<(i32, String), [f64; 2]> = BTreeMap::new();
        let mut cols: BTreeMap<i32, [f64; 2]> = BTreeMap::new();
        for (tube, c, _) in &self.tubes {
            let Some(PlantTube { row, col, leg, .. }) = self.names.plant(TubeId {
                row: tube[0],
                col: tube[1],
            }) else {
                continue;
            };
            if row.rem_euclid(every) == 0 {
                let e = rows.entry((*row, leg.clone())).or_insert(*c);
                if c[0] < e[0] {
                    *e = *c;
                }
            }
            if col.rem_euclid(every) == 0 {
                let e = cols.entry(*col).or_insert(*c);
                if c[1] < e[1] {
                    *e = *c;
                }
            }
        }
        let off = 1.5 * self.pitch_mm;
        rows.into_iter()
            .map(|((r, leg), c)| {
                (
                    if leg.is_empty() {
                        format!("R{r}")
                    } else {
                        format!("R{r} {leg}")
                    },
                    [c[0] - off, c[1]],
                )
            })
            .chain(
                cols.into_iter()
                    .map(|(k, c)| (format!("C{k}"), [c[0], c[1] - off])),
            )
            .collect()
    }

    /// The map's tubes and labels, once (static in the recording).
    pub fn log_static(&self, rec: &rerun::RecordingStream) -> rerun::RecordingStreamResult<()> {
        let radius = (0.4 * self.pitch_mm) as f32;
        for category in Category::STATIC {
            let points: Vec<[f32; 2]> = self
                .tubes
                .iter()
                .filter(|(_, _, s)| Category::of_status(*s) == category)
                .map(|(_, c, _)| point(*c))
                .collect();
            rec.log_static(
                format!("map/tubes/{}", category.name()),
                &points2d(points, radius, category.rgb()),
            )?;
        }
        let labels = self.labels(5);
        rec.log_static(
            "map/labels",
            &rerun::Points2D::new(labels.iter().map(|(_, c)| point(*c)))
                .with_radii([0.1f32])
                .with_labels(labels.iter().map(|(t, _)| t.clone()))
                .with_colors([rerun::Color::from_rgb(90, 90, 90)])
                .with_show_labels(true),
        )?;
        Ok(())
    }

    /// What changed at a completed cycle: the visited, faced and doubtful tubes, the path.
    pub fn log_cycle(&self, rec: &rerun::RecordingStream) -> rerun::RecordingStreamResult<()> {
        let radius = (0.4 * self.pitch_mm) as f32;
        let by = self.by_category();
        for category in [
            Category::Unwitnessed,
            Category::Visited,
            Category::Faced,
            Category::Doubt,
        ] {
            let points: Vec<[f32; 2]> = by
                .get(&category)
                .map_or(Vec::new(), |v| v.iter().map(|(_, c)| point(*c)).collect());
            rec.log(
                format!("map/tubes/{}", category.name()),
                &points2d(points, radius, category.rgb()),
            )?;
        }
        if self.path_mm.len() >= 2 {
            rec.log(
                "map/path",
                &rerun::LineStrips2D::new([self
                    .path_mm
                    .iter()
                    .map(|p| point(*p))
                    .collect::<Vec<_>>()])
                .with_colors([rgb(PATH_RGB)])
                .with_radii([(0.15 * self.pitch_mm) as f32]),
            )?;
        }
        Ok(())
    }
}

/// The sheet a run used, as a tube-map CSV (`row,col,x_mm,y_mm,status`, what `site.sheet`
/// loads), with its pitch in a comment: the fuse stage writes it into the run so the report
/// and the eddy-current team's tools read the same tubes.
pub const SHEET_FILE: &str = "tube_sheet.csv";

/// Beside each tube, the plant's name of it (`tube`, and its row, column and leg).
pub fn write_sheet_csv(
    sheet: &TubeSheet,
    names: &TubeNames,
    path: &std::path::Path,
) -> std::io::Result<()> {
    use std::fmt::Write as _;
    let mut text = format!("# pitch_mm = {}\n# numbering = {}\nrow,col,x_mm,y_mm,status,tube,plant_row,plant_col,leg\n", sheet.pitch_mm(), names.numbering().format);
    for t in sheet.tubes() {
        let status = match t.status {
            TubeStatus::InService => "ok",
            other => other.name(),
        };
        let plant = names.plant(t.id).map_or(",,,".to_owned(), |p| {
            format!(
                "{},{},{},{}",
                csv::field(&p.text),
                p.row,
                p.col,
                csv::field(&p.leg)
            )
        });
        let _ = writeln!(
            text,
            "{},{},{:.4},{:.4},{status},{plant}",
            t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
        );
    }
    // Whole or not at all: written beside, then renamed.
    let partial = path.with_extension("csv.partial");
    std::fs::write(&partial, text)?;
    std::fs::rename(&partial, path)
}

/// Reads a run's `tube_sheet.csv` back, with the plant's names where it has them (a file of
/// an older run has none: the sheet's own numbers).
pub fn read_sheet_csv(path: &std::path::Path) -> anyhow::Result<(TubeSheet, TubeNames)> {
    use anyhow::Context as _;
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let pitch = text
        .lines()
        .find_map(|l| l.strip_prefix("# pitch_mm = "))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .with_context(|| format!("{}: no `# pitch_mm = ` line", path.display()))?;
    let map = sgloc_geometry::tubesheet::TubeMap::from_csv(&text, pitch)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let sheet = TubeSheet::Map(map);
    let format = text
        .lines()
        .find_map(|l| l.strip_prefix("# numbering = "))
        .map(str::trim);
    let Some(format) = format else {
        let names = TubeNames::sheet_numbers(&sheet);
        return Ok((sheet, names));
    };
    let mut plant = Vec::new();
    for (k, line) in text.lines().enumerate() {
        if line.starts_with('#') {
            continue;
        }
        let f = csv::split(line)
            .map_err(|e| anyhow::anyhow!("{}: line {}: {e}", path.display(), k + 1))?;
        if f.len() < 9 || f[0] == "row" || f[5].is_empty() {
            continue;
        }
        let bad = || {
            anyhow::anyhow!(
                "{}: line {}: the plant's row or column is not a number: `{line}`",
                path.display(),
                k + 1
            )
        };
        let id = TubeId {
            row: f[0].parse().map_err(|_| bad())?,
            col: f[1].parse().map_err(|_| bad())?,
        };
        let tube = PlantTube {
            row: f[6].parse().map_err(|_| bad())?,
            col: f[7].parse().map_err(|_| bad())?,
            leg: f[8].clone(),
            text: f[5].clone(),
        };
        plant.push((id, tube));
    }
    let numbering = Numbering {
        format: format.to_owned(),
        ..Numbering::default()
    };
    let names = TubeNames::from_plant(numbering, plant)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok((sheet, names))
}

/// The robot at a frame on the map: its claws (anchored ones labelled with their tube), the
/// probe guides with the tubes they face, the body's centre.
pub fn log_robot(
    rec: &rerun::RecordingStream,
    pose: &sgloc_msgs::RobotPose,
    pitch_mm: f64,
    names: &TubeNames,
) -> rerun::RecordingStreamResult<()> {
    use sgloc_msgs::{PoseSource, CLAW_ANCHORED, CLAW_SNAPPED};
    if pose.pose_source == PoseSource::None as u32 {
        return Ok(());
    }
    let claws = &pose.claws[..(pose.claw_count as usize).min(pose.claws.len())];
    let label = |c: &sgloc_msgs::PoseClaw| {
        if c.claw_flags & CLAW_ANCHORED != 0 && c.claw_flags & CLAW_SNAPPED != 0 {
            format!(
                "claw {} {}",
                c.claw,
                names.label(TubeId {
                    row: c.tube_row,
                    col: c.tube_col
                })
            )
        } else {
            format!("claw {} (moving)", c.claw)
        }
    };
    rec.log(
        "map/robot/claws",
        &rerun::Points2D::new(claws.iter().map(|c| point([c.x_mm, c.y_mm])))
            .with_radii([(0.6 * pitch_mm) as f32])
            .with_colors([rgb(CLAW_RGB)])
            .with_labels(claws.iter().map(label)),
    )?;
    if pose.guides_valid != 0 {
        rec.log(
            "map/robot/guides",
            &rerun::Points2D::new(pose.guides.iter().map(|g| point([g.x_mm, g.y_mm])))
                .with_radii([(0.55 * pitch_mm) as f32])
                .with_colors([rgb(GUIDE_RGB)])
                .with_labels(pose.guides.iter().map(|g| {
                    format!(
                        "guide {}",
                        names.label(TubeId {
                            row: g.tube_row,
                            col: g.tube_col
                        })
                    )
                })),
        )?;
    }
    if pose.body_x_mm.is_finite() && pose.body_y_mm.is_finite() {
        rec.log(
            "map/robot/body",
            &rerun::Points2D::new([point([pose.body_x_mm, pose.body_y_mm])])
                .with_radii([(0.3 * pitch_mm) as f32])
                .with_colors([rgb(PATH_RGB)]),
        )?;
    }
    Ok(())
}

fn point(sheet_mm: [f64; 2]) -> [f32; 2] {
    let [u, v] = from_below(sheet_mm[0], sheet_mm[1]);
    // Rerun's 2D views put +v down the page; the map puts the sheet's +y up.
    [u as f32, -v as f32]
}

fn rgb(c: [u8; 3]) -> rerun::Color {
    rerun::Color::from_rgb(c[0], c[1], c[2])
}

fn points2d(points: Vec<[f32; 2]>, radius: f32, colour: [u8; 3]) -> rerun::Points2D {
    rerun::Points2D::new(points)
        .with_radii([radius])
        .with_colors([rgb(colour)])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::positions::{Body, ClawPosition, ClawSource, Review};

    fn position(cycle: u32, claws: [(Tube, &[Review]); 4], guides: [Tube; 2]) -> Position {
        Position {
            schema: crate::positions::POSITIONS_SCHEMA.to_owned(),
            cycle,
            sequence: u64::from(cycle) * 6,
            time_ns: 0,
            kinematics: true,
            claws: claws
                .iter()
                .enumerate()
                .map(|(i, (t, f))| ClawPosition {
                    claw: i as u32 + 1,
                    tube: Some(*t),
                    source: ClawSource::Vision,
                    review: f.to_vec(),
                    anchored: Some(true),
                    sheet_tube: Some(*t),
                    label: None,
                    sheet_label: None,
                })
                .collect(),
            body: Some(Body {
                x_mm: 800.0 + f64::from(cycle) * 86.6,
                y_mm: 700.0,
                heading_rad: 0.0,
            }),
            guide_tubes: Some(guides),
            pose_source: "vision".into(),
            check: "consistent".into(),
            arm_inside_field: true,
            verified: "sheet".into(),
            disagreeing: Vec::new(),
            guide_labels: None,
            guide_status: None,
        }
    }

    #[test]
    fn the_sheet_csv_reads_back_to_the_same_tubes_plugged_ones_too() {
        let mut lattice = sgloc_geometry::tubesheet::hualong_one();
        lattice
            .excluded
            .insert(sgloc_geometry::TubeId { row: 12, col: 30 });
        let sheet = TubeSheet::Lattice(lattice);
        let path = std::env::temp_dir().join(format!("sgloc-sheet-{}.csv", std::process::id()));
        write_sheet_csv(&sheet, &TubeNames::sheet_numbers(&sheet), &path).unwrap();
        let (back, names) = read_sheet_csv(&path).unwrap();
        let _ = std::fs::remove_file(&path);
        let (a, b) = (SheetMap::new(&sheet), SheetMap::named(&back, names));
        assert_eq!(a.tubes.len(), b.tubes.len());
        assert_eq!(b.label(&[41, 37]), "R41C37");
        let plugged: Vec<Tube> = b
            .tubes
            .iter()
            .filter(|t| t.2 != TubeStatus::InService)
            .map(|t| t.0)
            .collect();
        assert_eq!(plugged, vec![[12, 30]]);
        let p = nalgebra::Point2::new(1000.0, 700.0);
        assert_eq!(sheet.snap(&p).unwrap().tube, back.snap(&p).unwrap().tube);
    }

    /// A plant whose names hold commas and quotes: the run's sheet file quotes them and
    /// reads them back as the plant wrote them.
    #[test]
    fn plant_names_with_commas_and_quotes_read_back_whole() {
        use sgloc_geometry::numbering::{Count, Legs};
        let sheet = TubeSheet::Lattice(sgloc_geometry::tubesheet::hualong_one());
        let numbering = Numbering {
            format: "R{row}, C{col} \"{leg}\"".into(),
            rows: Count::FromLane,
            legs: Some(Legs {
                above_lane: "HL, hot".into(),
                below_lane: "CL".into(),
            }),
            ..Numbering::default()
        };
        let names = TubeNames::new(&sheet, &numbering).unwrap();
        let path =
            std::env::temp_dir().join(format!("sgloc-sheet-names-{}.csv", std::process::id()));
        write_sheet_csv(&sheet, &names, &path).unwrap();
        let read = read_sheet_csv(&path);
        let _ = std::fs::remove_file(&path);
        let (_, back) = read.unwrap();
        let mut compared = 0;
        for t in sheet.tubes() {
            if let Some(p) = names.plant(t.id) {
                assert_eq!(back.plant(t.id), Some(p));
                compared += 1;
            }
        }
        assert!(compared > 1000, "{compared}");
        assert!(back
            .plant(sgloc_geometry::TubeId { row: 41, col: 37 })
            .is_some_and(|p| p.text.contains(", C") && p.text.contains('"')));
    }

    #[test]
    fn categories_follow_the_records_and_doubt_wins() {
        let mut sheet = sgloc_geometry::tubesheet::hualong_one();
        sheet
            .excluded
            .insert(sgloc_geometry::TubeId { row: 10, col: 40 });
        let mut map = SheetMap::new(&TubeSheet::Lattice(sheet));
        map.add(&position(
            1,
            [
                ([41, 47], &[]),
                ([41, 29], &[]),
                ([36, 29], &[]),
                ([36, 47], &[]),
            ],
            [[38, 40], [39, 40]],
        ));
        map.add(&position(
            2,
            [
                ([41, 51], &[]),
                ([41, 33], &[Review::NeedsReview, Review::Corrected]),
                ([36, 33], &[]),
                ([36, 51], &[]),
            ],
            [[38, 44], [39, 44]],
        ));
        assert_eq!(
            map.category(&[41, 47], TubeStatus::InService),
            Category::Visited
        );
        assert_eq!(
            map.category(&[38, 40], TubeStatus::InService),
            Category::Faced
        );
        assert_eq!(
            map.category(&[41, 33], TubeStatus::InService),
            Category::Doubt,
            "a corrected claw's tube"
        );
        assert_eq!(
            map.category(&[38, 44], TubeStatus::InService),
            Category::Doubt,
            "faced from a position in doubt"
        );
        assert_eq!(map.count(Category::Plugged), 1);
        assert_eq!(
            map.count(Category::Visited),
            7,
            "8 claw tubes, one in doubt"
        );
        assert_eq!(map.count(Category::Faced), 2);
        assert_eq!(map.count(Category::Doubt), 3);
        assert_eq!(map.path_mm.len(), 2);
        assert_eq!(map.cycles, 2);
        // A cycle the sheet could not verify: its claws' tubes are visited, not witnessed.
        let mut unverified = position(
            3,
            [
                ([41, 55], &[]),
                ([41, 37], &[]),
                ([36, 37], &[]),
                ([36, 55], &[]),
            ],
            [[38, 48], [39, 48]],
        );
        for c in &mut unverified.claws {
            c.sheet_tube = None;
        }
        unverified.verified = "unverified".into();
        map.add(&unverified);
        assert_eq!(
            map.category(&[41, 55], TubeStatus::InService),
            Category::Unwitnessed
        );
        assert_eq!(map.count(Category::Unwitnessed), 4);
        assert_eq!(
            map.count(Category::Visited),
            7,
            "the first two cycles' tubes stay witnessed"
        );
    }

    #[test]
    fn seen_from_below_the_sheet_is_mirrored_left_to_right_and_labels_sit_outside_it() {
        // +x goes left on the page, +y up.
        assert_eq!(from_below(100.0, 50.0), [-100.0, 50.0]);
        let map = SheetMap::new(&TubeSheet::Lattice(sgloc_geometry::tubesheet::hualong_one()));
        let labels = map.labels(10);
        let (rows, cols): (Vec<_>, Vec<_>) = labels.iter().partition(|(t, _)| t.starts_with('R'));
        assert!(
            rows.iter().any(|(t, _)| t == "R40") && cols.iter().any(|(t, _)| t == "C50"),
            "{labels:?}"
        );
        // A row's label beyond its smallest-x tube (right of the row on the page), a column's
        // below its lowest tube.
        for (text, at) in &labels {
            let n: i32 = text[1..].parse().unwrap();
            let of_it = map.tubes.iter().filter(|([r, c], _, _)| {
                if text.starts_with('R') {
                    *r == n
                } else {
                    *c == n
                }
            });
            if text.starts_with('R') {
                assert!(of_it.into_iter().all(|(_, c, _)| at[0] < c[0]), "{text}");
            } else {
                assert!(of_it.into_iter().all(|(_, c, _)| at[1] < c[1]), "{text}");
            }
        }
    }
}
