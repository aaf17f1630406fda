//! The site: the robot, the tube sheet and the plant's numbering, as `[site]` declares them in
//! a pipeline file and in a scenario alike, so the pipeline, the simulator, the report and the
//! map read one sheet the same way.
//!
//! ```toml
//! [site]
//! robot = "paper_default"            # or a robot TOML file
//! sheet = "hualong_one"              # or a tube-map CSV (with sheet_pitch_mm), or a table:
//! # sheet = { lattice = { kind = "square", pitch_mm = 24.89, origin_mm = [0, 0], outline = { ... } },
//! #           map = "tubes.csv" }    # the map is checked against the lattice it was drilled on
//! numbering = { format = "R{row}C{col} {leg}", rows = "from_lane", legs = { above_lane = "HL", below_lane = "CL" } }
//! ```

use crate::numbering::{Numbering, TubeNames};
use crate::robot::RobotModel;
use crate::tubesheet::{hualong_one, Lattice, TubeMap, TubeSheet};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The sheet as `[site] sheet` gives it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum SheetSource {
    /// `"hualong_one"` or a tube-map CSV's path.
    Named(String),
    /// `{ lattice = { ... }, map = "tubes.csv" }`: a lattice (square or triangular, its outline
    /// and divider lane) and optionally the plant's map of its cells.
    Described(SheetDescription),
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SheetDescription {
    pub lattice: Lattice,
    /// The plant's tube map (`row,col,x_mm,y_mm,status`), its numbers the lattice's.
    #[serde(default)]
    pub map: Option<String>,
}

impl Default for SheetSource {
    fn default() -> Self {
        SheetSource::Named("hualong_one".into())
    }
}

impl std::fmt::Display for SheetSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SheetSource::Named(name) => write!(f, "{name}"),
            SheetSource::Described(d) => {
                write!(
                    f,
                    "a {:?} lattice of pitch {} mm",
                    d.lattice.kind, d.lattice.pitch_mm
                )?;
                d.map
                    .as_ref()
                    .map_or(Ok(()), |m| write!(f, " mapped by {m}"))
            }
        }
    }
}

/// `[site]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteSpec {
    /// `"paper_default"` (the paper's robot as sgloc models it) or a robot TOML file
    /// (`RobotModel`'s fields).
    #[serde(default = "SiteSpec::default_robot")]
    pub robot: String,
    #[serde(default)]
    pub sheet: SheetSource,
    /// Pitch of a tube-map CSV given alone (`sheet = "tubes.csv"`), mm.
    #[serde(default = "SiteSpec::default_pitch")]
    pub sheet_pitch_mm: f64,
    #[serde(default)]
    pub numbering: Numbering,
}

impl SiteSpec {
    pub fn default_robot() -> String {
        "paper_default".into()
    }
    pub fn default_pitch() -> f64 {
        25.0
    }
}

impl Default for SiteSpec {
    fn default() -> Self {
        Self {
            robot: Self::default_robot(),
            sheet: SheetSource::default(),
            sheet_pitch_mm: Self::default_pitch(),
            numbering: Numbering::default(),
        }
    }
}

/// A site's error: the field (`site.robot`, `site.sheet`, `site.numbering`) and what is wrong,
/// with the file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct SiteError {
    pub field: String,
    pub message: String,
}

fn site_error(field: &str, message: impl std::fmt::Display) -> SiteError {
    SiteError {
        field: field.to_owned(),
        message: message.to_string(),
    }
}

/// A site read and checked.
#[derive(Debug, Clone)]
pub struct Site {
    pub robot: RobotModel,
    pub sheet: TubeSheet,
    pub names: TubeNames,
}

impl SiteSpec {
    /// `resolve` turns a path of the file into one to open (relative to the file declaring it).
    pub fn robot_from(&self, resolve: &dyn Fn(&str) -> PathBuf) -> Result<RobotModel, SiteError> {
        let robot = if self.robot == "paper_default" {
            RobotModel::paper_default()
        } else {
            let path = resolve(&self.robot);
            let text = std::fs::read_to_string(&path)
                .map_err(|e| site_error("site.robot", format!("{}: {e}", path.display())))?;
            toml::from_str::<RobotModel>(&text)
                .map_err(|e| site_error("site.robot", format!("{}: {e}", path.display())))?
        };
        robot
            .validate()
            .map_err(|e| site_error("site.robot", format!("{}: {e}", self.robot)))?;
        Ok(robot)
    }

    pub fn sheet_from(&self, resolve: &dyn Fn(&str) -> PathBuf) -> Result<TubeSheet, SiteError> {
        match &self.sheet {
            SheetSource::Named(name) if name == "hualong_one" => {
                Ok(TubeSheet::Lattice(hualong_one()))
            }
            SheetSource::Named(file) => {
                if self.sheet_pitch_mm.is_nan() || self.sheet_pitch_mm <= 0.0 {
                    return Err(site_error("site.sheet_pitch_mm", "must be > 0"));
                }
                TubeMap::load(&resolve(file), self.sheet_pitch_mm)
                    .map(TubeSheet::Map)
                    .map_err(|e| site_error("site.sheet", e))
            }
            SheetSource::Described(d) => {
                check_lattice(&d.lattice)?;
                match &d.map {
                    None => Ok(TubeSheet::Lattice(d.lattice.clone())),
                    Some(file) => TubeMap::load_on(&resolve(file), &d.lattice)
                        .map(TubeSheet::Map)
                        .map_err(|e| site_error("site.sheet.map", e)),
                }
            }
        }
    }

    /// The drilled lattice of the sheet (what the simulator draws); a map alone has none.
    pub fn lattice(&self) -> Option<Lattice> {
        match &self.sheet {
            SheetSource::Named(name) if name == "hualong_one" => Some(hualong_one()),
            SheetSource::Named(_) => None,
            SheetSource::Described(d) => Some(d.lattice.clone()),
        }
    }

    pub fn names_for(&self, sheet: &TubeSheet) -> Result<TubeNames, SiteError> {
        TubeNames::new(sheet, &self.numbering).map_err(|e| site_error("site", e))
    }

    pub fn load(&self, resolve: &dyn Fn(&str) -> PathBuf) -> Result<Site, SiteError> {
        let robot = self.robot_from(resolve)?;
        let sheet = self.sheet_from(resolve)?;
        let names = self.names_for(&sheet)?;
        Ok(Site {
            robot,
            sheet,
            names,
        })
    }

    /// Paths relative to `dir` (the declaring file's folder).
    pub fn resolver(dir: &Path) -> impl Fn(&str) -> PathBuf + '_ {
        move |p: &str| {
            if Path::new(p).is_absolute() {
                PathBuf::from(p)
            } else {
                dir.join(p)
            }
        }
    }
}

fn check_lattice(l: &Lattice) -> Result<(), SiteError> {
    let field = |name: &str, ok: bool, msg: &str| {
        if ok {
            Ok(())
        } else {
            Err(site_error(&format!("site.sheet.lattice.{name}"), msg))
        }
    };
    field(
        "pitch_mm",
        l.pitch_mm.is_finite() && l.pitch_mm > 1.0,
        "must be a pitch in mm (> 1)",
    )?;
    field(
        "origin_mm",
        l.origin_mm.iter().all(|v| v.is_finite()),
        "must be finite",
    )?;
    field(
        "orientation_deg",
        l.orientation_deg.is_finite(),
        "must be finite",
    )?;
    if let Some(o) = &l.outline {
        field(
            "outline.radius_mm",
            o.radius_mm.is_finite() && o.radius_mm > l.pitch_mm,
            "must be more than a pitch",
        )?;
        field(
            "outline.lane_half_width_mm",
            o.lane_half_width_mm.is_finite() && o.lane_half_width_mm >= 0.0,
            "must be >= 0",
        )?;
        field(
            "outline.centre_mm",
            o.centre_mm.iter().all(|v| v.is_finite()) && o.lane_y_mm.is_finite(),
            "must be finite",
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tubesheet::{TubeId, TubeStatus};

    fn dir() -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "sgloc-site-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    const SQUARE: &str = r#"
        [site]
        sheet = { lattice = { kind = "square", pitch_mm = 24.89, origin_mm = [0.0, 0.0], first_row = 0, first_col = 0,
                              outline = { centre_mm = [0.0, 0.0], radius_mm = 300.0, lane_y_mm = 0.0, lane_half_width_mm = 30.0 } },
                  map = "tubes.csv" }
        numbering = { format = "R{row}C{col} {leg}", rows = "from_lane", columns = "ascending", legs = { above_lane = "HL", below_lane = "CL" } }
    "#;

    fn spec(text: &str) -> SiteSpec {
        #[derive(Deserialize)]
        struct File {
            site: SiteSpec,
        }
        toml::from_str::<File>(text).unwrap().site
    }

    fn lattice_csv(spec: &SiteSpec, status: &dyn Fn(TubeId) -> &'static str) -> String {
        let lattice = spec.lattice().unwrap();
        let mut csv = String::from("row,col,x_mm,y_mm,status\n");
        for t in lattice.tubes() {
            csv += &format!(
                "{},{},{:.3},{:.3},{}\n",
                t.id.row,
                t.id.col,
                t.centre_mm.x,
                t.centre_mm.y,
                status(t.id)
            );
        }
        csv
    }

    #[test]
    fn a_square_site_with_its_map_reads_every_status_and_the_plants_names() {
        let d = dir();
        let spec = spec(SQUARE);
        let rod = TubeId { row: 4, col: 2 };
        let sleeved = TubeId { row: -5, col: 1 };
        let empty = TubeId { row: 6, col: -3 };
        let csv = lattice_csv(&spec, &|id| match id {
            _ if id == rod => "tie_rod",
            _ if id == sleeved => "sleeved",
            _ if id == empty => "no_tube",
            _ => "ok",
        });
        std::fs::write(d.join("tubes.csv"), csv).unwrap();
        let site = spec.load(&SiteSpec::resolver(&d)).unwrap();
        assert_eq!(site.sheet.status(rod), Some(TubeStatus::TieRod));
        assert_eq!(site.sheet.status(sleeved), Some(TubeStatus::Sleeved));
        // No claw is snapped into a rod's, a sleeved or an empty cell; a guide faces a rod.
        for id in [rod, sleeved, empty] {
            let at = site.sheet.lattice().unwrap().lattice_centre(id);
            assert_ne!(site.sheet.snap(&at).unwrap().tube, id);
            assert_eq!(
                site.sheet.facing(&at).unwrap().tube == id,
                id != empty,
                "{id}"
            );
        }
        // The lane is 30 mm either side of y = 0: sheet rows 2 and -2 are the nearest it.
        let p = site.names.plant(TubeId { row: 2, col: 0 }).unwrap();
        assert_eq!((p.row, p.leg.as_str()), (1, "HL"));
        let q = site.names.plant(TubeId { row: -2, col: 0 }).unwrap();
        assert_eq!((q.row, q.col, q.leg.as_str()), (1, p.col, "CL"));
        assert_eq!(
            site.names.parse(&q.text).unwrap(),
            TubeId { row: -2, col: 0 }
        );
    }

    /// A map that contradicts its lattice is refused naming the file, the line and the cell.
    #[test]
    fn a_map_off_its_lattice_is_refused_naming_file_line_and_cell() {
        let d = dir();
        let spec = spec(SQUARE);
        let good = lattice_csv(&spec, &|_| "ok");
        let lines: Vec<&str> = good.lines().collect();
        let edit = |k: usize, new: String| {
            let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
            l[k] = new;
            l.join("\n")
        };
        let f: Vec<&str> = lines[5].split(',').collect();
        let g: Vec<&str> = lines[6].split(',').collect();
        for (text, wanted) in [
            // Line 6's tube moved 4 mm: off its place.
            (
                edit(
                    5,
                    format!(
                        "{},{},{:.3},{},ok",
                        f[0],
                        f[1],
                        f[2].parse::<f64>().unwrap() + 4.0,
                        f[3]
                    ),
                ),
                vec!["tubes.csv", "line 6", "off its lattice place"],
            ),
            // Line 7's tube given line 6's place: two tubes in one cell.
            (
                edit(6, format!("{},{},{},{},ok", g[0], g[1], f[2], f[3])),
                vec!["tubes.csv", "line 7", "two tubes in one cell", "line 6"],
            ),
            // A tube in the divider lane.
            (
                format!("{good}0,0,0.0,0.0,ok\n"),
                vec!["tubes.csv", "outside the lattice's tube field"],
            ),
        ] {
            std::fs::write(d.join("tubes.csv"), &text).unwrap();
            let e = spec.load(&SiteSpec::resolver(&d)).unwrap_err();
            assert_eq!(e.field, "site.sheet.map");
            for w in wanted {
                assert!(e.message.contains(w), "`{w}` not in {e}");
            }
        }
    }

    #[test]
    fn the_default_site_is_hualong_one_with_its_own_numbers() {
        let site = SiteSpec::default()
            .load(&|p: &str| PathBuf::from(p))
            .unwrap();
        assert_eq!(site.names.label(TubeId { row: 41, col: 37 }), "R41C37");
        assert!(matches!(site.sheet, TubeSheet::Lattice(_)));
    }
}
