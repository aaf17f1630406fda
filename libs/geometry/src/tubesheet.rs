//! The tube sheet: tube centres with (row, column) numbering, either a regular lattice
//! (triangular or square pitch) bounded by the sheet's outline, or a plant's tube map from CSV.
//! Snapping finds the nearest usable tube and the margin to the second nearest.
//!
//! Coordinates are tube-sheet millimetres in the world frame: x, y in the sheet's plane,
//! z = 0 on the sheet, pointing into the tubes (away from the camera).

use crate::GeometryError;
use nalgebra::{Point2, Rotation2, Vector2};
use serde::Deserialize;
use std::collections::{HashMap, HashSet};

/// A tube's (row, column) number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Deserialize)]
pub struct TubeId {
    pub row: i32,
    pub col: i32,
}

impl std::fmt::Display for TubeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "R{}C{}", self.row, self.col)
    }
}

/// The nearest usable tube to a point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snap {
    pub tube: TubeId,
    pub centre_mm: Point2<f64>,
    /// From the point to the tube centre.
    pub distance_mm: f64,
    /// From the point to the second-nearest usable tube (infinite if there is none).
    pub second_distance_mm: f64,
}

impl Snap {
    /// How much closer the chosen tube is than the runner-up.
    pub fn margin_mm(&self) -> f64 {
        self.second_distance_mm - self.distance_mm
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PitchKind {
    /// Columns √3/2·pitch apart, tubes one pitch apart along a column, odd columns shifted by
    /// half a pitch (the Hualong One sheet).
    #[default]
    Triangular,
    Square,
}

/// The tube sheet's boundary: a circle, minus the divider lane between the hot and cold halves.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Outline {
    pub centre_mm: [f64; 2],
    /// Tube centres must lie within this radius (the outer tube limit, not the shell).
    pub radius_mm: f64,
    /// The divider lane is the band |y − lane_y| < lane_half_width (no tubes in it).
    pub lane_y_mm: f64,
    pub lane_half_width_mm: f64,
}

impl Outline {
    pub fn contains(&self, p: &Point2<f64>) -> bool {
        let c = Point2::new(self.centre_mm[0], self.centre_mm[1]);
        (p - c).norm() <= self.radius_mm && (p.y - self.lane_y_mm).abs() >= self.lane_half_width_mm
    }
}

/// Farther than this from a lattice's origin, along either axis, no point has a tube.
const MAX_EXTENT_MM: f64 = 1.0e6;

/// A regular tube lattice.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lattice {
    #[serde(default)]
    pub kind: PitchKind,
    /// Distance between nearest tubes.
    pub pitch_mm: f64,
    /// Centre of tube (row first_row, col first_col).
    pub origin_mm: [f64; 2],
    /// Rotation of the columns' axis from the world y axis, counter-clockwise.
    #[serde(default)]
    pub orientation_deg: f64,
    #[serde(default)]
    pub first_row: i32,
    #[serde(default)]
    pub first_col: i32,
    pub outline: Option<Outline>,
    /// Plugged or otherwise unusable tubes: never snapped to.
    #[serde(default)]
    pub excluded: HashSet<TubeId>,
}

/// The Hualong One tube sheet as sgloc models it.
///
/// * Lattice: fitted so that every claw position of the paper's Table 1 is a tube centre (to
///   0.008 mm, the table's rounding): triangular, 25 mm pitch, columns 21.65 mm apart, column 8
///   at x = 6.6844 mm, tubes of even columns at y = 25·k and of odd columns at y = 12.5 + 25·k.
/// * Numbering: rows count 25 mm steps from the divider lane's centre line (y = 0); columns are
///   numbered so the outermost column of the tube field is column 1 (Table 1's claws stand in
///   columns 37 to 107, rows 22 to 41).
/// * Outline: a tube field of radius 1550 mm about (1400, 0) with a divider lane of ±60 mm.
///   These are estimates, not the plant's drawing: the centre is the middle of Table 1's
///   x range (634.56..2150.09 mm) and the radius the smallest that holds every position of the
///   paper's path with the robot's body; they give 6,600 tube ends in each chamber, inside the
///   5,000–10,000 tubes of sheets of this class. The lane half width is the innermost U-bend's
///   leg spacing of such sheets (about 120 mm). Load the plant's tube map for real use.
pub fn hualong_one() -> Lattice {
    Lattice {
        kind: PitchKind::Triangular,
        pitch_mm: 25.0,
        origin_mm: [6.6844, 0.0],
        orientation_deg: 0.0,
        first_row: 0,
        first_col: 8,
        outline: Some(Outline {
            centre_mm: [1400.0, 0.0],
            radius_mm: 1550.0,
            lane_y_mm: 0.0,
            lane_half_width_mm: 60.0,
        }),
        excluded: HashSet::new(),
    }
}

impl Lattice {
    /// (column spacing, row spacing, shift of odd columns along the column).
    fn spacing(&self) -> (f64, f64, f64) {
        match self.kind {
            PitchKind::Triangular => (
                self.pitch_mm * 3f64.sqrt() / 2.0,
                self.pitch_mm,
                self.pitch_mm / 2.0,
            ),
            PitchKind::Square => (self.pitch_mm, self.pitch_mm, 0.0),
        }
    }

    fn rotation(&self) -> Rotation2<f64> {
        Rotation2::new(self.orientation_deg.to_radians())
    }

    /// Centre of a tube, whether or not it exists on the sheet.
    pub fn lattice_centre(&self, id: TubeId) -> Point2<f64> {
        let (dx, dy, shift) = self.spacing();
        // In i64: an id from a damaged message may be anywhere in i32.
        let (r, c) = (
            i64::from(id.row) - i64::from(self.first_row),
            i64::from(id.col) - i64::from(self.first_col),
        );
        let local = Vector2::new(
            c as f64 * dx,
            r as f64 * dy + c.rem_euclid(2) as f64 * shift,
        );
        Point2::new(self.origin_mm[0], self.origin_mm[1]) + self.rotation() * local
    }

    /// Every tube of the sheet (inside the outline), excluded ones as plugged. Without an
    /// outline a lattice has no edge: the 200 x 200 tubes about its first tube.
    pub fn tubes(&self) -> Vec<Tube> {
        let (dx, dy, _) = self.spacing();
        let (cols, rows) = match &self.outline {
            Some(o) => {
                // The outline's box in lattice steps from the origin, whatever the rotation.
                let inverse = self.rotation().inverse();
                let (mut c, mut r) = (
                    (f64::INFINITY, f64::NEG_INFINITY),
                    (f64::INFINITY, f64::NEG_INFINITY),
                );
                for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
                    let corner = Vector2::new(
                        o.centre_mm[0] + sx * o.radius_mm - self.origin_mm[0],
                        o.centre_mm[1] + sy * o.radius_mm - self.origin_mm[1],
                    );
                    let local = inverse * corner;
                    c = (c.0.min(local.x / dx), c.1.max(local.x / dx));
                    r = (r.0.min(local.y / dy), r.1.max(local.y / dy));
                }
                let span = |(lo, hi): (f64, f64), first: i32| {
                    (first + lo.floor() as i32 - 1, first + hi.ceil() as i32 + 1)
                };
                (span(c, self.first_col), span(r, self.first_row))
            }
            None => (
                (self.first_col - 100, self.first_col + 100),
                (self.first_row - 100, self.first_row + 100),
            ),
        };
        let mut out = Vec::new();
        for col in cols.0..=cols.1 {
            for row in rows.0..=rows.1 {
                let id = TubeId { row, col };
                let centre = self.lattice_centre(id);
                if self.outline.is_none_or(|o| o.contains(&centre)) {
                    let status = if self.excluded.contains(&id) {
                        TubeStatus::Plugged
                    } else {
                        TubeStatus::InService
                    };
                    out.push(Tube {
                        id,
                        centre_mm: centre,
                        status,
                    });
                }
            }
        }
        out
    }

    /// The same lattice with every tube inside the outline usable (its exclusions are plugged
    /// tubes, which still exist).
    pub fn without_exclusions(&self) -> Lattice {
        let Lattice {
            kind,
            pitch_mm,
            origin_mm,
            orientation_deg,
            first_row,
            first_col,
            outline,
            excluded: _,
        } = self;
        Lattice {
            kind: *kind,
            pitch_mm: *pitch_mm,
            origin_mm: *origin_mm,
            orientation_deg: *orientation_deg,
            first_row: *first_row,
            first_col: *first_col,
            outline: *outline,
            excluded: HashSet::new(),
        }
    }

    /// A tube that exists (inside the outline) and may be used.
    pub fn is_usable(&self, id: TubeId) -> bool {
        self.usable_at(id, &self.lattice_centre(id))
    }

    fn usable_at(&self, id: TubeId, centre: &Point2<f64>) -> bool {
        self.outline.is_none_or(|o| o.contains(centre)) && !self.excluded.contains(&id)
    }

    /// Nearest usable tube in constant time: the candidates are the 3x3 lattice neighbourhood
    /// of the point's cell, widened ring by ring only where tubes are missing.
    pub fn snap(&self, p: &Point2<f64>) -> Option<Snap> {
        let (dx, dy, shift) = self.spacing();
        let local =
            self.rotation().inverse() * (p - Point2::new(self.origin_mm[0], self.origin_mm[1]));
        // A point a kilometre off the sheet (a damaged estimate) has no tube, and its cell
        // index would overflow.
        if !(local.x.abs() <= MAX_EXTENT_MM && local.y.abs() <= MAX_EXTENT_MM) {
            return None;
        }
        let c0 = (local.x / dx).round() as i32;
        const MAX_REACH: i32 = 6;
        for reach in 2..=MAX_REACH {
            let mut best: Option<(f64, TubeId)> = None;
            let mut second = f64::INFINITY;
            for c in (c0 - reach)..=(c0 + reach) {
                let r0 = ((local.y - c.rem_euclid(2) as f64 * shift) / dy).round() as i32;
                for r in (r0 - reach)..=(r0 + reach) {
                    let id = TubeId {
                        row: r + self.first_row,
                        col: c + self.first_col,
                    };
                    let centre = self.lattice_centre(id);
                    if !self.usable_at(id, &centre) {
                        continue;
                    }
                    let d = (centre - p).norm();
                    match best {
                        Some((bd, _)) if d >= bd => second = second.min(d),
                        Some((bd, _)) => {
                            second = bd;
                            best = Some((d, id));
                        }
                        None => best = Some((d, id)),
                    }
                }
            }
            // The window of `reach` cells holds every tube within (reach − ½)·spacing, so
            // both the nearest and the runner-up are final once the runner-up is that close.
            let covered = (reach as f64 - 0.5) * dx.min(dy);
            if let Some((d, id)) = best {
                if second <= covered || reach == MAX_REACH {
                    return Some(Snap {
                        tube: id,
                        centre_mm: self.lattice_centre(id),
                        distance_mm: d,
                        second_distance_mm: second,
                    });
                }
            }
        }
        None
    }
}

/// What a cell of a plant's tube map holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TubeStatus {
    InService,
    Plugged,
    /// Repaired with a sleeve: open and inspected (with a sleeve probe), but no claw expands in
    /// it (the sleeve's joint is not to be loaded).
    Sleeved,
    /// A tie rod or stay rod's cell: no opening on the primary face.
    TieRod,
    /// A lattice cell the plant drilled no tube in.
    NoTube,
    /// Any other reason not to anchor or inspect there (blocked, damaged).
    Unusable,
}

impl TubeStatus {
    pub const ALL: [TubeStatus; 6] = [
        Self::InService,
        Self::Plugged,
        Self::Sleeved,
        Self::TieRod,
        Self::NoTube,
        Self::Unusable,
    ];

    /// What a tube map's `status` column may say for each.
    pub fn parse(text: &str) -> Option<Self> {
        match text
            .trim()
            .to_ascii_lowercase()
            .replace(['-', ' '], "_")
            .as_str()
        {
            "" | "ok" | "active" | "in_service" | "open" => Some(Self::InService),
            "plugged" => Some(Self::Plugged),
            "sleeved" => Some(Self::Sleeved),
            "tie_rod" | "stay_rod" | "tierod" | "stayrod" => Some(Self::TieRod),
            "no_tube" | "none" | "empty" => Some(Self::NoTube),
            "unusable" | "blocked" | "damaged" => Some(Self::Unusable),
            _ => None,
        }
    }

    /// The name the records and the map write.
    pub fn name(self) -> &'static str {
        match self {
            Self::InService => "in_service",
            Self::Plugged => "plugged",
            Self::Sleeved => "sleeved",
            Self::TieRod => "tie_rod",
            Self::NoTube => "no_tube",
            Self::Unusable => "unusable",
        }
    }

    /// A claw may anchor only in a tube in service.
    pub fn takes_claw(self) -> bool {
        self == Self::InService
    }

    /// A tube end (what a probe guide faces and a person inspects): not a rod's or an empty cell.
    pub fn is_tube(self) -> bool {
        !matches!(self, Self::TieRod | Self::NoTube)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tube {
    pub id: TubeId,
    pub centre_mm: Point2<f64>,
    pub status: TubeStatus,
}

/// A plant's tube map, with a 2-d tree over the usable tubes for O(log n) snapping.
#[derive(Debug, Clone)]
pub struct TubeMap {
    pub pitch_mm: f64,
    tubes: Vec<Tube>,
    /// The file's line of each tube (for errors that name it).
    lines: Vec<usize>,
    by_id: HashMap<TubeId, usize>,
    /// Indices into `tubes` of the tubes a claw may anchor in, arranged as an implicit k-d tree.
    tree: Vec<usize>,
    /// The same over every cell a guide can face (all but `no_tube`).
    tree_all: Vec<usize>,
    /// The lattice the map was checked against (`with_lattice`): its outline and lane.
    pub lattice: Option<Lattice>,
}

impl TubeMap {
    /// Parses `row,col,x_mm,y_mm,status` lines; a header line, blank lines and `#` comments
    /// are skipped, and so are columns after the status (a run's `tube_sheet.csv` adds the
    /// plant's names there). Errors name the line.
    pub fn from_csv(text: &str, pitch_mm: f64) -> Result<Self, GeometryError> {
        let mut tubes = Vec::new();
        let mut lines = Vec::new();
        let mut by_id = HashMap::new();
        for (index, raw) in text.lines().enumerate() {
            let line_no = index + 1;
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let err =
                |msg: String| GeometryError::Invalid(format!("line {line_no}: {msg}: `{line}`"));
            let fields = crate::csv::split(line).map_err(|e| err(e.to_string()))?;
            if fields[0].eq_ignore_ascii_case("row") {
                continue;
            }
            if fields.len() < 4 {
                return Err(err(format!(
                    "{} fields, expected row,col,x_mm,y_mm[,status]",
                    fields.len()
                )));
            }
            let int = |i: usize, name: &str| {
                fields[i]
                    .parse::<i32>()
                    .map_err(|e| err(format!("{name}: {e}")))
            };
            let num = |i: usize, name: &str| {
                fields[i]
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| err(format!("{name} is not a number")))
            };
            let id = TubeId {
                row: int(0, "row")?,
                col: int(1, "col")?,
            };
            let centre_mm = Point2::new(num(2, "x_mm")?, num(3, "y_mm")?);
            let status = TubeStatus::parse(fields.get(4).map_or("", String::as_str))
                .ok_or_else(|| err(format!("status `{}` (use ok, plugged, sleeved, tie_rod, stay_rod, no_tube or unusable)", fields[4])))?;
            if by_id.insert(id, tubes.len()).is_some() {
                return Err(err(format!("tube {id} is listed twice")));
            }
            tubes.push(Tube {
                id,
                centre_mm,
                status,
            });
            lines.push(line_no);
        }
        if tubes.is_empty() {
            return Err(GeometryError::Invalid("the tube map lists no tubes".into()));
        }
        let mut tree: Vec<usize> = (0..tubes.len())
            .filter(|&i| tubes[i].status.takes_claw())
            .collect();
        build_tree(&tubes, &mut tree, 0);
        let mut tree_all: Vec<usize> = (0..tubes.len())
            .filter(|&i| tubes[i].status != TubeStatus::NoTube)
            .collect();
        build_tree(&tubes, &mut tree_all, 0);
        Ok(Self {
            pitch_mm,
            tubes,
            lines,
            by_id,
            tree,
            tree_all,
            lattice: None,
        })
    }

    /// The map checked against the lattice the plant drilled: every cell it lists at its own
    /// lattice place (within 1 mm, a map's rounding, or a tenth of a fine pitch) and inside the
    /// lattice's outline. Errors name
    /// the line and the cell: a tube off its place, two tubes in one cell, a tube outside the
    /// field. The map then keeps the lattice for its outline and lane.
    pub fn with_lattice(mut self, lattice: &Lattice) -> Result<Self, GeometryError> {
        if (lattice.pitch_mm - self.pitch_mm).abs() > 1e-6 {
            return Err(GeometryError::Invalid(format!(
                "the map's pitch ({} mm) is not its lattice's ({} mm)",
                self.pitch_mm, lattice.pitch_mm
            )));
        }
        let open = Lattice {
            outline: None,
            ..lattice.without_exclusions()
        };
        let tolerance = (0.1 * lattice.pitch_mm).min(1.0);
        for (k, tube) in self.tubes.iter().enumerate() {
            let line = self.lines[k];
            let at = |id: TubeId| open.lattice_centre(id);
            let off = (at(tube.id) - tube.centre_mm).norm();
            if off > tolerance {
                let cell = open.snap(&tube.centre_mm).map(|s| s.tube);
                let other = cell
                    .filter(|c| *c != tube.id)
                    .and_then(|c| self.by_id.get(&c).map(|&j| (c, self.lines[j])));
                return Err(GeometryError::Invalid(match other {
                    Some((c, other_line)) => format!(
                        "line {line}: tube {} at ({:.2}, {:.2}) mm stands in cell {c} of the lattice, which line {other_line} gives to tube {c}: two tubes in one cell",
                        tube.id, tube.centre_mm.x, tube.centre_mm.y
                    ),
                    None => format!(
                        "line {line}: tube {} at ({:.2}, {:.2}) mm is {off:.2} mm off its lattice place ({:.2}, {:.2}) mm{}",
                        tube.id,
                        tube.centre_mm.x,
                        tube.centre_mm.y,
                        at(tube.id).x,
                        at(tube.id).y,
                        cell.filter(|c| *c != tube.id).map_or(String::new(), |c| format!(" (it stands in cell {c})"))
                    ),
                }));
            }
            if tube.status != TubeStatus::NoTube
                && lattice
                    .outline
                    .is_some_and(|o| !o.contains(&tube.centre_mm))
            {
                return Err(GeometryError::Invalid(format!(
                    "line {line}: tube {} at ({:.2}, {:.2}) mm is outside the lattice's tube field (its outline or divider lane)",
                    tube.id, tube.centre_mm.x, tube.centre_mm.y
                )));
            }
        }
        self.lattice = Some(lattice.clone());
        Ok(self)
    }

    pub fn load(path: &std::path::Path, pitch_mm: f64) -> Result<Self, GeometryError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| GeometryError::Invalid(format!("{}: {e}", path.display())))?;
        Self::from_csv(&text, pitch_mm)
            .map_err(|e| GeometryError::Invalid(format!("{}: {e}", path.display())))
    }

    /// `load`, then `with_lattice`; errors name the file.
    pub fn load_on(path: &std::path::Path, lattice: &Lattice) -> Result<Self, GeometryError> {
        Self::load(path, lattice.pitch_mm)?
            .with_lattice(lattice)
            .map_err(|e| GeometryError::Invalid(format!("{}: {e}", path.display())))
    }

    pub fn tubes(&self) -> &[Tube] {
        &self.tubes
    }

    pub fn get(&self, id: TubeId) -> Option<&Tube> {
        self.by_id.get(&id).map(|&i| &self.tubes[i])
    }

    pub fn snap(&self, p: &Point2<f64>) -> Option<Snap> {
        self.nearest_in(&self.tree, p)
    }

    /// The tube of any status nearest to `p` (what a probe guide faces, plugged or not).
    pub fn facing(&self, p: &Point2<f64>) -> Option<Snap> {
        self.nearest_in(&self.tree_all, p)
    }

    fn nearest_in(&self, tree: &[usize], p: &Point2<f64>) -> Option<Snap> {
        let mut best = [(f64::INFINITY, usize::MAX); 2];
        nearest_two(&self.tubes, tree, 0, p, &mut best);
        let (d, i) = best[0];
        (i != usize::MAX).then(|| Snap {
            tube: self.tubes[i].id,
            centre_mm: self.tubes[i].centre_mm,
            distance_mm: d,
            second_distance_mm: best[1].0,
        })
    }
}

fn build_tree(tubes: &[Tube], slice: &mut [usize], depth: usize) {
    if slice.len() <= 1 {
        return;
    }
    let axis = depth % 2;
    let mid = slice.len() / 2;
    slice.select_nth_unstable_by(mid, |&a, &b| {
        tubes[a].centre_mm[axis].total_cmp(&tubes[b].centre_mm[axis])
    });
    let (left, rest) = slice.split_at_mut(mid);
    build_tree(tubes, left, depth + 1);
    build_tree(tubes, &mut rest[1..], depth + 1);
}

fn nearest_two(
    tubes: &[Tube],
    slice: &[usize],
    depth: usize,
    p: &Point2<f64>,
    best: &mut [(f64, usize); 2],
) {
    if slice.is_empty() {
        return;
    }
    let axis = depth % 2;
    let mid = slice.len() / 2;
    let i = slice[mid];
    let d = (tubes[i].centre_mm - p).norm();
    if d < best[0].0 {
        best[1] = best[0];
        best[0] = (d, i);
    } else if d < best[1].0 {
        best[1] = (d, i);
    }
    let diff = p[axis] - tubes[i].centre_mm[axis];
    let (near, far) = if diff < 0.0 {
        (&slice[..mid], &slice[mid + 1..])
    } else {
        (&slice[mid + 1..], &slice[..mid])
    };
    nearest_two(tubes, near, depth + 1, p, best);
    if diff.abs() < best[1].0 {
        nearest_two(tubes, far, depth + 1, p, best);
    }
}

/// Either layout, behind one snapping interface.
#[derive(Debug, Clone)]
pub enum TubeSheet {
    Lattice(Lattice),
    Map(TubeMap),
}

impl TubeSheet {
    pub fn pitch_mm(&self) -> f64 {
        match self {
            TubeSheet::Lattice(l) => l.pitch_mm,
            TubeSheet::Map(m) => m.pitch_mm,
        }
    }

    pub fn snap(&self, p: &Point2<f64>) -> Option<Snap> {
        match self {
            TubeSheet::Lattice(l) => l.snap(p),
            TubeSheet::Map(m) => m.snap(p),
        }
    }

    /// The tube of any status nearest to `p` (what a probe guide faces: a plugged tube too,
    /// which a snap would pass over for the next usable one).
    pub fn facing(&self, p: &Point2<f64>) -> Option<Snap> {
        match self {
            TubeSheet::Lattice(l) => l.without_exclusions().snap(p),
            TubeSheet::Map(m) => m.facing(p),
        }
    }

    /// Every tube of the sheet with its status (what a map of the sheet draws).
    pub fn tubes(&self) -> Vec<Tube> {
        match self {
            TubeSheet::Lattice(l) => l.tubes(),
            TubeSheet::Map(m) => m.tubes().to_vec(),
        }
    }

    /// Centre of a usable tube.
    pub fn centre(&self, id: TubeId) -> Option<Point2<f64>> {
        match self {
            TubeSheet::Lattice(l) => l.is_usable(id).then(|| l.lattice_centre(id)),
            TubeSheet::Map(m) => m
                .get(id)
                .filter(|t| t.status.takes_claw())
                .map(|t| t.centre_mm),
        }
    }

    /// What the sheet has at a cell (`None`: no cell of the sheet).
    pub fn status(&self, id: TubeId) -> Option<TubeStatus> {
        match self {
            TubeSheet::Lattice(l) => {
                let inside = l.outline.is_none_or(|o| o.contains(&l.lattice_centre(id)));
                inside.then(|| {
                    if l.excluded.contains(&id) {
                        TubeStatus::Plugged
                    } else {
                        TubeStatus::InService
                    }
                })
            }
            TubeSheet::Map(m) => m.get(id).map(|t| t.status),
        }
    }

    /// The lattice the sheet is drilled on, where the site gives one.
    pub fn lattice(&self) -> Option<&Lattice> {
        match self {
            TubeSheet::Lattice(l) => Some(l),
            TubeSheet::Map(m) => m.lattice.as_ref(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hualong_sheet_lists_every_tube_inside_its_outline_once() {
        let mut sheet = hualong_one();
        sheet.excluded.insert(TubeId { row: 30, col: 40 });
        let tubes = sheet.tubes();
        // The outline's estimate holds about 6,600 tube ends a chamber (both halves here).
        assert!(
            (12_000..14_500).contains(&tubes.len()),
            "{} tubes",
            tubes.len()
        );
        let ids: HashSet<TubeId> = tubes.iter().map(|t| t.id).collect();
        assert_eq!(ids.len(), tubes.len());
        assert!(tubes
            .iter()
            .all(|t| sheet.is_usable(t.id) || t.status == TubeStatus::Plugged));
        assert_eq!(
            tubes
                .iter()
                .filter(|t| t.status == TubeStatus::Plugged)
                .count(),
            1
        );
        // None missed: a tube just inside the edge of the field is there.
        let inside_edge = (0..400)
            .map(|c| TubeId { row: 5, col: c })
            .filter(|&id| sheet.is_usable(id));
        assert!(inside_edge.clone().count() > 50);
        assert!(inside_edge.into_iter().all(|id| ids.contains(&id)));
    }

    #[test]
    fn a_point_far_off_the_sheet_or_not_a_number_has_no_tube() {
        let sheet = hualong_one();
        for p in [
            [1e300, 0.0],
            [0.0, -1e300],
            [f64::MAX, f64::MAX],
            [f64::NAN, 10.0],
            [f64::INFINITY, 0.0],
            [2.0e6, 0.0],
        ] {
            assert!(sheet.snap(&Point2::new(p[0], p[1])).is_none(), "{p:?}");
        }
        assert!(sheet.snap(&Point2::new(100.0, 100.0)).is_some());
        // Any id has a centre (far off the sheet) and is not usable.
        for id in [
            TubeId {
                row: i32::MIN,
                col: i32::MAX,
            },
            TubeId {
                row: i32::MAX,
                col: i32::MIN,
            },
        ] {
            assert!(
                sheet.lattice_centre(id).x.is_finite() && !sheet.is_usable(id),
                "{id:?}"
            );
        }
    }

    const TABLE1_X: [f64; 6] = [634.56, 1024.26, 1413.98, 1760.39, 1803.68, 2150.09];
    const TABLE1_Y: [f64; 4] = [562.5, 687.5, 912.5, 1037.5];

    #[test]
    fn hualong_lattice_holds_table1_claw_positions() {
        let sheet = hualong_one();
        for x in TABLE1_X {
            for y in TABLE1_Y {
                let s = sheet.snap(&Point2::new(x, y)).unwrap();
                assert!(
                    s.distance_mm < 0.01,
                    "({x}, {y}) is {} mm from {}",
                    s.distance_mm,
                    s.tube
                );
            }
        }
        // All Table 1 columns are an even number of columns apart; their tubes sit at 12.5 + 25k.
        let cols: Vec<i32> = TABLE1_X
            .iter()
            .map(|&x| sheet.snap(&Point2::new(x, 562.5)).unwrap().tube.col)
            .collect();
        assert!(cols.iter().all(|c| (c - cols[0]) % 2 == 0), "{cols:?}");
        assert_eq!(cols[1] - cols[0], 18);
        let s = sheet.snap(&Point2::new(634.56, 562.5)).unwrap();
        assert!((s.centre_mm.y - (12.5 + 25.0 * 22.0)).abs() < 1e-9);
    }

    #[test]
    fn hualong_outline_holds_a_chamber_of_this_class() {
        let sheet = hualong_one();
        let mut upper = 0;
        let mut first_col = i32::MAX;
        for col in -20..200 {
            for row in -80..80 {
                let id = TubeId { row, col };
                if sheet.is_usable(id) {
                    first_col = first_col.min(col);
                    upper += usize::from(sheet.lattice_centre(id).y > 0.0);
                }
            }
        }
        assert_eq!(first_col, 1);
        assert!(
            (6_000..7_200).contains(&upper),
            "{upper} tube ends in one chamber"
        );
        let s = sheet.snap(&Point2::new(634.56, 1037.5)).unwrap();
        assert_eq!(s.tube, TubeId { row: 41, col: 37 });
    }

    #[test]
    fn triangular_nearest_neighbours_are_one_pitch_apart() {
        let sheet = Lattice {
            outline: None,
            ..hualong_one()
        };
        let a = sheet.lattice_centre(TubeId { row: 10, col: 10 });
        for (dr, dc) in [(1, 0), (0, 1), (-1, 1), (0, -1), (-1, -1), (-1, 0)] {
            let b = sheet.lattice_centre(TubeId {
                row: 10 + dr,
                col: 10 + dc,
            });
            assert!(
                ((a - b).norm() - 25.0).abs() < 1e-9,
                "{dr},{dc}: {}",
                (a - b).norm()
            );
        }
    }

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    fn random_offset(seed: &mut u64, max: f64) -> Vector2<f64> {
        let r = max * lcg(seed).sqrt();
        let a = 2.0 * std::f64::consts::PI * lcg(seed);
        Vector2::new(r * a.cos(), r * a.sin())
    }

    #[test]
    fn lattice_snap_returns_true_tube_within_12_49_mm() {
        for lattice in [
            hualong_one(),
            Lattice {
                kind: PitchKind::Square,
                orientation_deg: 30.0,
                first_row: 1,
                first_col: 1,
                outline: None,
                ..hualong_one()
            },
        ] {
            let mut seed = 3;
            for _ in 0..20_000 {
                let id = TubeId {
                    row: 5 + (lcg(&mut seed) * 40.0) as i32,
                    col: 3 + (lcg(&mut seed) * 100.0) as i32,
                };
                if !lattice.is_usable(id) {
                    continue;
                }
                let p = lattice.lattice_centre(id) + random_offset(&mut seed, 12.49);
                let s = lattice.snap(&p).unwrap();
                assert_eq!(s.tube, id, "{p}");
                assert!(s.second_distance_mm >= s.distance_mm);
            }
        }
    }

    #[test]
    fn excluded_and_outside_tubes_are_never_snapped_to() {
        let mut lattice = hualong_one();
        let plugged = TubeId { row: 22, col: 29 };
        lattice.excluded.insert(plugged);
        let s = lattice.snap(&lattice.lattice_centre(plugged)).unwrap();
        assert_ne!(s.tube, plugged);
        assert!((s.distance_mm - 25.0).abs() < 1e-9);
        // Inside the divider lane the nearest tube is off the lane.
        let s = lattice.snap(&Point2::new(500.0, 0.0)).unwrap();
        assert!(s.centre_mm.y.abs() >= 10.0);
    }

    fn map_csv(lattice: &Lattice, plugged: &[TubeId]) -> String {
        let mut csv = String::from("row,col,x_mm,y_mm,status\n");
        for col in 0..150 {
            for row in 0..66 {
                let id = TubeId { row, col };
                if lattice.is_usable(id) {
                    let c = lattice.lattice_centre(id);
                    let status = if plugged.contains(&id) {
                        "plugged"
                    } else {
                        "ok"
                    };
                    csv += &format!("{row},{col},{:.4},{:.4},{status}\n", c.x, c.y);
                }
            }
        }
        csv
    }

    #[test]
    fn csv_map_snaps_like_the_lattice() {
        let lattice = hualong_one();
        let plugged = [TubeId { row: 30, col: 40 }];
        let map = TubeMap::from_csv(&map_csv(&lattice, &plugged), 25.0).unwrap();
        let with_plugged = Lattice {
            excluded: plugged.iter().copied().collect(),
            ..lattice.clone()
        };
        assert!(map.tubes().len() > 6_000, "{}", map.tubes().len());
        let mut seed = 9;
        for _ in 0..20_000 {
            // Interior tubes, so the runner-up is on the map too.
            let id = TubeId {
                row: 2 + (lcg(&mut seed) * 62.0) as i32,
                col: 2 + (lcg(&mut seed) * 146.0) as i32,
            };
            let Some(t) = map.get(id) else { continue };
            let p = t.centre_mm + random_offset(&mut seed, 12.49);
            let s = map.snap(&p).unwrap();
            if t.status == TubeStatus::Plugged {
                assert_ne!(s.tube, id);
            } else {
                assert_eq!(s.tube, id, "{p}");
                let l = with_plugged.snap(&p).unwrap();
                assert!(
                    (l.second_distance_mm - s.second_distance_mm).abs() < 1e-3,
                    "{p}: {l:?} vs {s:?}"
                );
            }
        }
    }

    /// A probe guide over a plugged tube faces that tube: `facing` names it on a map and on a
    /// lattice that excludes it, where a snap names the next usable one.
    #[test]
    fn a_guide_over_a_plugged_tube_faces_it() {
        let lattice = hualong_one();
        let plugged = TubeId { row: 30, col: 40 };
        let over = lattice.lattice_centre(plugged) + Vector2::new(1.0, 0.5);
        let map = TubeSheet::Map(TubeMap::from_csv(&map_csv(&lattice, &[plugged]), 25.0).unwrap());
        let excluding = TubeSheet::Lattice(Lattice {
            excluded: [plugged].into_iter().collect(),
            ..lattice.clone()
        });
        for sheet in [map, excluding] {
            assert_eq!(sheet.facing(&over).unwrap().tube, plugged);
            assert_ne!(sheet.snap(&over).unwrap().tube, plugged);
        }
    }

    #[test]
    fn malformed_csv_rows_are_reported_by_line() {
        for (text, line, what) in [
            (
                "row,col,x_mm,y_mm,status\n1,2,3.0,4.0,ok\n1,x,3,4,ok\n",
                "line 3",
                "col",
            ),
            ("1,2,3.0\n", "line 1", "fields"),
            ("1,2,3,4,ok\n\n1,2,5,6,ok\n", "line 3", "twice"),
            ("1,2,3,nan,ok\n", "line 1", "y_mm"),
            ("1,2,3,4,melted\n", "line 1", "melted"),
            ("1,2,3,4,\"ok\n", "line 1", "never closes"),
        ] {
            let e = TubeMap::from_csv(text, 25.0).unwrap_err().to_string();
            assert!(e.contains(line) && e.contains(what), "{e}");
        }
    }

    /// A spreadsheet's export: quoted fields, spaces, and a status written in words.
    #[test]
    fn a_quoted_csv_reads_like_a_plain_one() {
        let text = "\"row\",\"col\",\"x_mm\",\"y_mm\",\"status\"\n\"1\", \"2\" ,3.5,4,\"In service\"\n1,3,28.5,4,\"Plugged\"\n";
        let map = TubeMap::from_csv(text, 25.0).unwrap();
        let statuses: Vec<TubeStatus> = map.tubes.iter().map(|t| t.status).collect();
        assert_eq!(statuses, [TubeStatus::InService, TubeStatus::Plugged]);
        assert_eq!(map.tubes[0].id, TubeId { row: 1, col: 2 });
    }
}
